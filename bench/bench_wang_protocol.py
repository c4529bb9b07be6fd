"""Benchmark of the Wang et al. 2011 protocol in the virtual rig (rig/virtual/wang_protocol.py).

    python bench/bench_wang_protocol.py                      # full protocol, every shipped fabric
    python bench/bench_wang_protocol.py --fabrics gray-interlock --divisions 48
    python bench/bench_wang_protocol.py --extreme            # only 0 g -> 600 g + 400 g per sample

Prints, per fabric, the capture CPU time (process time: the machine may be shared) of the three biaxial samples (7 x 5 = 35 tests each, 105 in
all) and of the three drape tests at the default resolution (or --divisions), the world's mesh
size, the largest bottom-edge drop and side bulge, and whether every equilibrium converged.
--extreme checks only the heaviest test (600 g at the bottom, 400 g on each side) reached from
rest through the lighter loads of its row and column, for every fabric and bias angle.
Run with OMP_NUM_THREADS=1; capture output goes to a temporary folder.
"""
from __future__ import annotations

from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rig.virtual import capture  # noqa: E402
from rig.virtual.materials import SHIPPED  # noqa: E402
from rig.virtual.wang_protocol import DEFAULTS  # noqa: E402
from rig.virtual.world import WorldError  # noqa: E402

NOISE = {"position_m": 4e-4, "force_rel": 0.01, "force_offset_N": 0.005}


def one(fabric, name, kind, bias, wang, out, seed=21):
    spec = {"name": f"bench-{fabric}", "kind": "cloth",
            "world": {"truth": fabric, "seed": seed, "noise": NOISE, "wang2011": wang},
            "experiment": {"name": name, "type": kind, "bias_deg": bias, "role": "fit"}}
    t0 = time.process_time()
    try:
        capture(spec, out / fabric / name, progress=False)
    except WorldError as err:
        return time.process_time() - t0, None, str(err)
    from ddsim.io import read_bundle
    return time.process_time() - t0, read_bundle(out / fabric / name), None


def summary(bundle) -> str:
    obs, uv = bundle.markers.observed, bundle.markers.rest_uv
    if bundle.experiment["type"] == "drape":
        return f"tip sag {-np.nanmin(obs[:, :, 1]) * 1e3:6.1f} mm"
    low = uv[:, 1] <= uv[:, 1].min() + 1e-9
    rest_z = uv[low, 1] - 0.4
    drop = np.nanmax(np.nanmean(rest_z - obs[:, low, 1], axis=1)) * 1e3
    left = uv[:, 0] <= uv[:, 0].min() + 1e-9
    bulge = np.nanmax(np.nanmean((uv[left, 0] - 0.2) - obs[:, left, 0], axis=1)) * 1e3
    return f"bottom drop {drop:6.1f} mm, left edge out {bulge:6.1f} mm"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--fabrics", default=",".join(SHIPPED))
    p.add_argument("--divisions", type=int, default=DEFAULTS["divisions"])
    p.add_argument("--biases", default="0,45,90")
    p.add_argument("--extreme", action="store_true")
    p.add_argument("--no-drape", action="store_true")
    a = p.parse_args()
    biases = [float(b) for b in a.biases.split(",")]
    wang = {"divisions": a.divisions}
    if a.extreme:
        wang.update(bottom_g=[0, 300, 600], side_g=[0, 200, 400])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for fabric in a.fabrics.split(","):
            total, ok = 0.0, True
            tests = 0
            for bias in biases:
                sec, b, err = one(fabric, f"biaxial_{bias:g}", "biaxial", bias, wang, out)
                total += sec
                ok &= err is None
                n = b.n_frames if b is not None else 0
                tests += n
                print(f"{fabric:18s} biaxial {bias:4g} deg: {sec:7.1f} s CPU, {n:2d} tests, "
                      + (summary(b) + f", {b.rest_uv.shape[0]} world vertices" if b is not None
                         else f"FAILED: {err}"), flush=True)
            if not a.no_drape and not a.extreme:
                for bias in biases:
                    sec, b, err = one(fabric, f"drape_{bias:g}", "drape", bias, wang, out)
                    total += sec
                    ok &= err is None
                    print(f"{fabric:18s} drape   {bias:4g} deg: {sec:7.1f} s CPU, "
                          + (summary(b) if b is not None else f"FAILED: {err}"), flush=True)
            print(f"{fabric:18s} total {total:7.1f} s CPU for {tests} biaxial tests"
                  f"{'' if a.no_drape or a.extreme else ' + drapes'}; {'all converged' if ok else 'FAILURES'}",
                  flush=True)


if __name__ == "__main__":
    main()
