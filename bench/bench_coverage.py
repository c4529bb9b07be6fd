"""Posterior coverage: on N seeded virtual-rig datasets from an in-family truth (linear St.VK on a
finer, jittered mesh, with noise), how often the 90% credible interval of each fitted stiffness at
its reference strain contains the truth (goal: at least 15 of 20).

Usage: python bench/bench_coverage.py [N] [--variants full,no_gain,...] [--stretch-only] [--declare-direction]

Variants switch the rig's noise sources off one at a time (controlled runs for a bias): tracked
positions, clip poses, per-frame load-cell gain, per-cord load-cell offset, cord directions. The
world is the same in every variant (a noise-free and a noisy capture consume their random streams
identically, rig/virtual/sensors.py), so per seed the variants differ only by the noise switched
off. The truth is read here only, never by the fitter."""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from ddsim.fit import run
from ddsim.io import read_bundle, read_fit, write_bundle
from rig.virtual import capture, truth_curves
from rig.virtual.sensors import DIRECTION_DEG

EXPS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
        "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
        "shear": {"type": "shear", "role": "fit"},
        "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
        "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"}}
NOISE = {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005}
SOURCES = ("position", "clip", "gain", "offset", "direction")
# variant -> the noise sources it keeps
VARIANTS = {"full": SOURCES, "none": (),
            **{f"no_{s}": tuple(o for o in SOURCES if o != s) for s in SOURCES},
            **{f"only_{s}": (s,) for s in SOURCES}}


def world(seed, sources):
    """The world of one dataset with the noise `sources` on. Tracked positions and clip poses share
    position_m in the rig (clips get a third of it); each is switched off by copying it from a
    noise-free capture (compose), so position_m stays declared whenever either is on."""
    n = {"position_m": NOISE["position_m"] if {"position", "clip"} & set(sources) else 0.0,
         "force_rel": NOISE["force_rel"] if "gain" in sources else 0.0,
         "force_offset_N": NOISE["force_offset_N"] if "offset" in sources else 0.0,
         "direction_deg": DIRECTION_DEG if "direction" in sources else 0.0}
    return {"truth": {"synthetic": "stvk_linear"}, "divisions": 16, "seed": 100 + seed, "noise": n,
            "protocol": {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 4}, "effects": []}


def capture_variant(seed, sources, exps, tmp):
    """Bundle folders of one seeded dataset with only `sources` noisy."""
    w = world(seed, sources)
    clean = world(seed, ())
    paths = []
    for name, e in exps.items():
        spec = {"name": "cov", "kind": "cloth", "experiment": {"name": name, **e}}
        capture({**spec, "world": w}, tmp / name, progress=False)
        if w["noise"]["position_m"] > 0 and not {"position", "clip"} <= set(sources):
            capture({**spec, "world": clean}, tmp / f"{name}.clean", progress=False)
            b, c = read_bundle(tmp / name), read_bundle(tmp / f"{name}.clean")
            if "position" not in sources:
                b.tracked = c.tracked
            if "clip" not in sources:
                for cb, cc in zip(b.clips, c.clips):
                    cb.poses = cc.poses
            write_bundle(tmp / name, b)
        paths.append(tmp / name)
    return w, paths


def declare_direction(deg):
    """Prototype: the cord-direction noise stated to the posterior as a bundle would state it (the
    bundle schema has no such field yet: noise.direction_deg), by wrapping ddsim.posterior.linearize."""
    import ddsim.posterior as dp
    plain = getattr(dp.linearize, "plain", dp.linearize)

    def linearize(problem, *a, **k):
        for e in problem.experiments:
            e.noise["direction_deg"] = deg
        return plain(problem, *a, **k)
    linearize.plain = plain
    dp.linearize = linearize


def one(seed, sources, exps, posterior, declare=False):
    tmp = Path(tempfile.mkdtemp())
    w, paths = capture_variant(seed, sources, exps, tmp)
    if declare:
        declare_direction(w["noise"]["direction_deg"])
    t0 = time.process_time()
    run(paths, "stvk", {"divisions": 8, "max_knots": 1, "max_iter": 30, "seed": seed,
                        "posterior": {"walkers": 32, "steps": 600, "burn": 200, **posterior}},
        tmp / "f.json", tmp / "p.npz", tmp / "plots")
    cpu = time.process_time() - t0
    doc, truth = read_fit(tmp / "f.json"), truth_curves(w)
    rows = {}
    for c, r in doc["reference"].items():
        t = float(truth[c](np.array([r["at"]]))[0])
        rows[c] = {"truth": t, "value": r["value"], "fit": r["fit"], "ci90": r["ci90"],
                   "hit": r["ci90"][0] <= t <= r["ci90"][1]}
    return doc, rows, cpu


def summary(label, results):
    """Per curve: mean relative error (%) of the least-squares fit and of the posterior median,
    their sd over seeds, the median 90% half-width (%) and the coverage."""
    out = []
    for c in results[0]:
        fit = np.array([100 * (r[c]["fit"] / r[c]["truth"] - 1) for r in results])
        med = np.array([100 * (r[c]["value"] / r[c]["truth"] - 1) for r in results])
        hw = np.array([50 * (r[c]["ci90"][1] - r[c]["ci90"][0]) / r[c]["truth"] for r in results])
        hits = sum(r[c]["hit"] for r in results)
        out.append(f"{label:14s} {c:13s} fit {fit.mean():+6.2f}% (sd {fit.std(ddof=1) if len(fit) > 1 else 0:4.2f})"
                   f"  median {med.mean():+6.2f}% (sd {med.std(ddof=1) if len(med) > 1 else 0:4.2f})"
                   f"  half-width {np.median(hw):4.2f}%  coverage {hits}/{len(results)}")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("n", nargs="?", type=int, default=20, help="seeded datasets per variant")
    ap.add_argument("--variants", default="full", help=f"comma-separated, of {', '.join(VARIANTS)}")
    ap.add_argument("--stretch-only", action="store_true",
                    help="the stretch experiments only (its stage is fitted first, on them alone)")
    ap.add_argument("--declare-direction", action="store_true",
                    help="state the rig's cord-direction noise to the posterior (prototype, see declare_direction)")
    args = ap.parse_args()
    exps = {k: v for k, v in EXPS.items() if k.startswith("stretch")} if args.stretch_only else EXPS
    posterior = {}
    lines = []
    for v in args.variants.split(","):
        results, hits = [], {}
        for seed in range(args.n):
            doc, rows, cpu = one(seed, VARIANTS[v], exps, posterior, args.declare_direction)
            results.append(rows)
            print(f"[{v}] seed {seed}: " + "; ".join(
                f"{c} {r['value']:.4g} [{r['ci90'][0]:.4g}, {r['ci90'][1]:.4g}] truth {r['truth']:.4g}"
                f"{'' if r['hit'] else ' MISS'}" for c, r in rows.items()), flush=True)
            g = doc["posterior"].get("grid_error", {})
            print(f"  posterior {doc['posterior']['seconds']:.1f} s (refined grid {g.get('seconds', 0):.1f} s); "
                  f"fit + posterior {cpu:.1f} s CPU; grid delta rms (um): "
                  + ", ".join(f"{k} {1e6 * x:.0f}" for k, x in g.get("delta_rms_m", {}).items()), flush=True)
        for c in results[0]:
            h = [r[c]["hit"] for r in results]
            print(f"[{v}] coverage {c}: {sum(h)}/{len(h)} (goal >= {int(np.ceil(0.75 * len(h)))})", flush=True)
        lines += summary(v, results)
        print("\n".join(summary(v, results)), flush=True)
    print("\nsummary (relative errors against the truth at the reference strain):")
    print("\n".join(lines))
