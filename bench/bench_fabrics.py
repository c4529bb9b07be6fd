"""Held-out corner-pull error on virtual-rig data from each of the five real fabrics (Wang et al. 2011
tables as the world's truth): fit each model on the five fitting experiments, validate on the two
corner pulls, print mean vertex error (mm) per fabric and model, and the best model's.
The notes report 0.89-3.24 mm for Wang et al.'s model on real cloth.
Usage: python bench/bench_fabrics.py [model ...]   (default: stvk soft_constraints spring)"""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import sys
import tempfile
import time
from pathlib import Path

import yaml

from ddsim.fit import run as fit
from ddsim.io import read_validation
from ddsim.validate import run as validate
from rig.virtual import capture

REPO = Path(__file__).resolve().parents[1]
FABRICS = ["ivory-rib-knit", "camel-ponte-roma", "gray-interlock", "11oz-black-denim", "white-swim-solid"]

if __name__ == "__main__":
    models = sys.argv[1:] or ["stvk", "soft_constraints", "spring"]
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    base = cfg["specimens"]["gray-interlock"]["world"]
    summary = []
    for fabric in FABRICS:
        tmp = Path(tempfile.mkdtemp())
        world = {**base, "truth": fabric}
        paths, t0 = [], time.perf_counter()
        for name, e in cfg["cloth_experiments"].items():
            capture({"name": fabric, "kind": "cloth", "world": world, "experiment": {"name": name, **e}},
                    tmp / name, progress=False)
            paths.append(tmp / name)
        fits = []
        for m in models:
            fit([p for p in paths if "corner" not in p.name], m, {**cfg["fit"], "seed": 1},
                tmp / f"{m}.json", tmp / f"{m}.npz", tmp / "plots")
            fits.append(tmp / f"{m}.json")
        validate(fits, paths, tmp / "validation.json", tmp / "plots")
        v = read_validation(tmp / "validation.json")
        held = {}
        for r in v["rows"]:
            if r["held_out"] and r["mean_vertex_error_mm"] is not None:
                held.setdefault(r["model"], []).append(r["mean_vertex_error_mm"])
        line = ", ".join(f"{m} {sum(h) / len(h):.2f} mm" for m, h in held.items())
        best = v["best_model"]
        summary.append((fabric, best, sum(held[best]) / len(held[best])))
        print(f"{fabric}: held-out corner-pull mean vertex error: {line}; best {best} "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print("per fabric, best model, held-out error (mm):")
    for f, b, e in summary:
        print(f"  {f:18s} {b:18s} {e:.2f}")
