"""Time to fit one model (St.VK) to one specimen's five fitting experiments at a fitting mesh of
about 1,000 vertices (goal: under 60 s on 2 cores), and peak memory. Usage: python bench/bench_fit.py [divisions]"""
import resource
import sys
import tempfile
import time
from pathlib import Path

import yaml

from ddsim.fit import run
from rig.virtual import capture

REPO = Path(__file__).resolve().parents[1]

if __name__ == "__main__":
    div = int(sys.argv[1]) if len(sys.argv) > 1 else 31
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    spec = {"name": "bench", "kind": "cloth", "world": cfg["specimens"]["synthetic-stvk"]["world"]}
    spec["world"]["divisions"] = max(2 * div, 24)
    tmp = Path(tempfile.mkdtemp())
    paths = []
    t = time.perf_counter()
    for name, e in cfg["cloth_experiments"].items():
        if e["role"] == "fit":
            capture({**spec, "experiment": {"name": name, **e}}, tmp / name, progress=False)
            paths.append(tmp / name)
    print(f"virtual rig: {time.perf_counter() - t:.1f} s for {len(paths)} experiments")
    fc = {**cfg["fit"], "divisions": div, "seed": 1}
    doc = run(paths, "stvk", fc, tmp / "fit.json", tmp / "post.npz", tmp / "plots")
    v = (div + 1) ** 2
    print(f"fit St.VK at {div} divisions (~{v} vertices): {doc['fit_seconds']:.1f} s fit "
          f"(goal 60 s: ratio {doc['fit_seconds'] / 60:.2f}), posterior {doc['posterior']['seconds']:.1f} s")
    print(f"peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
