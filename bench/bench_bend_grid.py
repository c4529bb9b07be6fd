"""Bend-test drape error of the fitting grid: a noise-free virtual bend test (fine world) fitted
with the linear-bending baseline on coarse grids, with and without the grid's vertex rows on the
table edge (ddsim.cloth.experiment.edge_lines); prints the per-frame RMS 3-D error (mm) and the
fitted bending value. The error left is the fitting grid's (and the world's) discretization.

    .venv/bin/python bench/bench_bend_grid.py [--world 40] [--divisions 10,14,20]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import ddsim.cloth.experiment as ex  # noqa: E402
import ddsim.diagnose as dg  # noqa: E402
from ddsim.diagnose.candidates import MEMBRANE  # noqa: E402
from ddsim.diagnose.model import baseline_spec  # noqa: E402
from ddsim.io import read_bundle  # noqa: E402
from rig.virtual import capture  # noqa: E402


def fit_errors(bundles, divisions):
    """Per-frame RMS 3-D error (m) of the baseline fitted to the bend tests, and its bend value."""
    opts = dg.settings({"divisions": divisions})
    data, _ = dg.prepare(bundles, opts)
    spec = baseline_spec("stvk").copy(held=tuple(MEMBRANE))     # as diagnose() on bend tests alone
    spec, _, _, ev = dg.fit_baseline(data, spec, opts)
    rms = {e.name: np.sqrt(np.nanmean(np.sum(ev.per_exp[e.name] ** 2, -1), 1)) for e in data.exps}
    return rms, float(spec.resolved_values()["bend_warp"][0])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--world", type=int, default=40, help="world mesh divisions")
    ap.add_argument("--divisions", default="10,14,20", help="fitting grids")
    ap.add_argument("--seed", type=int, default=50)
    a = ap.parse_args()
    world = {"truth": {"synthetic": "stvk_isotropic"}, "divisions": a.world, "seed": a.seed,
             "noise": {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}}
    with_lines = ex.edge_lines
    with tempfile.TemporaryDirectory() as td:
        t0 = time.time()
        capture({"name": "bench", "kind": "cloth", "world": world,
                 "experiment": {"name": "bend_warp", "type": "bend", "direction": "warp", "role": "fit"}},
                Path(td) / "b", progress=False)
        bundles = [read_bundle(Path(td) / "b")]
        print(f"noise-free bend_warp, world {a.world} divisions ({time.time() - t0:.0f} s)")
        for div in (int(d) for d in a.divisions.split(",")):
            for label, lines in (("edge rows", with_lines), ("plain grid", lambda b: [])):
                ex.edge_lines = lines
                t = time.time()
                rms, bend = fit_errors(bundles, div)
                r = rms["bend_warp"] * 1e3
                print(f"  {div:3d} div, {label:10s}: per-frame RMS mm {np.array2string(r, precision=2)}, "
                      f"all frames {np.sqrt(np.mean(r ** 2)):.2f} mm, max {r.max():.2f}; bend {bend:.3g}; "
                      f"{time.time() - t:.0f} s", flush=True)
        ex.edge_lines = with_lines


if __name__ == "__main__":
    main()
