"""Each hidden effect of the virtual rig at the LOW end of its range (effects.RANGES): how much it
changes the bundles against the same world without it, relative to the sensor noise.

Noise-free captures of the isotropic base truth, with and without the effect, on the seven
experiments (divisions 16, 2 cycles of 4 frames per ramp, the rate protocol hold_frames 3,
rate_factors [1, 3] for every experiment so that it does not give the effect away). Printed per
effect and experiment: max and RMS over tracked vertices and frames of |dx| (mm), the RMS per
coordinate over the position noise sigma = 0.3 mm, the max change of the load-cell readings (N)
and their RMS change over the RMS force noise sqrt((1 % T)^2 + (5 mN)^2). The "best" ratio of an
effect is max over experiments of max(RMS |dx| / sigma, force ratio); note that RMS |dx| is a
3-D distance, sqrt(3) times the per-coordinate RMS (the noise's own RMS |dx| is 0.52 mm). The goal: at least one
experiment with RMS >= ~3x noise for every effect. Then the convergence of the two dissipative
elements (hysteresis substeps, rate substep halving), and a PNG of the ratios.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_effects.py [--out DIR] [--divisions N]
"""
from __future__ import annotations

from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import sys
import time
from pathlib import Path

import numpy as np

import rig.virtual as rv
from rig.virtual import effects as fx

SIGMA_POS = 3e-4
FORCE_REL, FORCE_OFFSET = 0.01, 0.005
QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
EXPERIMENTS = {
    "stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
    "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
    "shear": {"type": "shear", "role": "fit"},
    "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
    "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"},
    "corner_pull_1": {"type": "corner_pull", "variant": 1, "role": "validation"},
    "corner_pull_2": {"type": "corner_pull", "variant": 2, "role": "validation"},
}
PROTOCOL = {"max_force_N": 1.5, "cycles": 2, "frames_per_ramp": 4, "hold_frames": 3, "rate_factors": [1, 3]}


def capture(experiment, effects, divisions, seed=21):
    got = []
    spec = {"name": "bench", "kind": "cloth",
            "world": {"truth": {"synthetic": "stvk_isotropic"}, "divisions": divisions, "seed": seed,
                      "noise": QUIET, "protocol": PROTOCOL, "effects": effects},
            "experiment": {"name": experiment, **EXPERIMENTS[experiment]}}
    orig = rv.write_bundle
    rv.write_bundle = lambda out, b: got.append(b)
    try:
        rv.capture(spec, None, progress=False)
    finally:
        rv.write_bundle = orig
    return got[0]


def change(a, b):
    """max |dx|, RMS |dx| (mm), per-coordinate RMS / sigma, max |dF| (N), force RMS change / force noise."""
    d = a.tracked.positions - b.tracked.positions
    n = np.linalg.norm(d, axis=-1)
    ok = np.isfinite(n)
    coord = np.sqrt(np.nanmean(d ** 2)) / SIGMA_POS
    if a.cords:
        dF = np.concatenate([x.tension_N - y.tension_N for x, y in zip(a.cords, b.cords)])
        T = np.concatenate([y.tension_N for y in b.cords])
        f = np.sqrt(np.mean(dF ** 2)) / np.sqrt(np.mean((FORCE_REL * T) ** 2 + FORCE_OFFSET ** 2))
        fmax = np.abs(dF).max()
    else:
        f = fmax = np.nan
    return n[ok].max() * 1e3, np.sqrt(np.mean(n[ok] ** 2)) * 1e3, coord, fmax, f


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="/tmp/bench_effects")
    ap.add_argument("--divisions", type=int, default=16)
    ap.add_argument("--causes", default=",".join(fx.RANGES), help="comma-separated subset")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    base = {}
    causes = a.causes.split(",")
    for e in EXPERIMENTS:
        base[e] = capture(e, [], a.divisions)
        print(f"base {e}: {base[e].n_frames} frames", file=sys.stderr, flush=True)
    ratio = np.full((len(causes), len(EXPERIMENTS)), np.nan)
    print(f"\nEffects at the low end of their range, divisions {a.divisions}, protocol {PROTOCOL}")
    print(f"{'cause':22s} {'magnitude':>9s} {'experiment':14s} {'max mm':>7s} {'rms mm':>7s} "
          f"{'rms/sigma':>9s} {'max dF N':>8s} {'F rms/noise':>11s}")
    for i, cause in enumerate(causes):
        lo = fx.RANGES[cause][0]
        best = 0.0
        for j, e in enumerate(EXPERIMENTS):
            t = time.perf_counter()
            b = capture(e, [{"cause": cause, "magnitude": lo}], a.divisions)
            mx, rms, coord, fmax, f = change(b, base[e])
            # "noise units": the larger of the position ratio (|dx| RMS / sigma) and the force ratio
            ratio[i, j] = np.nanmax([rms * 1e-3 / SIGMA_POS, f])
            best = max(best, ratio[i, j])
            print(f"{cause:22s} {lo:9.3g} {e:14s} {mx:7.2f} {rms:7.2f} {coord:9.2f} {fmax:8.3f} {f:11.2f}"
                  f"   ({time.perf_counter() - t:.1f} s)", flush=True)
        print(f"{cause:22s} best: {best:.1f}x noise {'ok' if best >= 3 else 'BELOW 3x'}\n", flush=True)

    print("Convergence of the dissipative elements (max |dx| against a 4x finer step, mm):")
    sy = fx.RANGES["hysteresis"][0]
    for e in ("shear", "corner_pull_1"):
        ref = capture(e, [{"cause": "hysteresis", "magnitude": sy, "substeps": 4}], a.divisions)
        for n in (1, 2):
            b = capture(e, [{"cause": "hysteresis", "magnitude": sy, "substeps": n}], a.divisions)
            print(f"  hysteresis, {e}, substeps {n}: {change(b, ref)[0]:.5f}")
    tau = fx.RANGES["rate_dependence"][0]
    h = tau / fx.SUBSTEP_PER_TAU
    ref = capture("stretch_warp", [{"cause": "rate_dependence", "magnitude": tau, "substep_s": h / 4}], a.divisions)
    for k in (1, 2):
        b = capture("stretch_warp", [{"cause": "rate_dependence", "magnitude": tau, "substep_s": h / k}], a.divisions)
        print(f"  rate_dependence tau {tau:g} s, stretch_warp, substep {h / k:.3f} s: {change(b, ref)[0]:.5f}")

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 4.8))
    im = ax.imshow(np.log10(np.clip(ratio, 1e-2, None)), cmap="viridis", vmin=-1, vmax=1.5, aspect="auto")
    for (i, j), v in np.ndenumerate(ratio):
        ax.text(j, i, f"{v:.1f}", ha="center", va="center", color="w" if v < 3 else "k", fontsize=8)
    ax.set_xticks(range(len(EXPERIMENTS)), list(EXPERIMENTS), rotation=30, ha="right")
    ax.set_yticks(range(len(causes)), [f"{c} ({fx.RANGES[c][0]:g})" for c in causes])
    ax.set_title("change at the low end of each range, in noise units (RMS |dx| / 0.3 mm or force RMS / noise)")
    fig.colorbar(im, ax=ax, label="log10 ratio")
    fig.tight_layout()
    fig.savefig(out / "bench_effects.png", dpi=120)
    print(f"\n{out / 'bench_effects.png'}; {time.perf_counter() - t0:.0f} s in all")


if __name__ == "__main__":
    main()
