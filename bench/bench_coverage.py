"""Posterior coverage: on N seeded virtual-rig datasets from an in-family truth (linear St.VK on a
finer, jittered mesh, with noise), how often the 90% credible interval of each fitted stiffness at
its reference strain contains the truth (goal: at least 15 of 20). Usage: python bench/bench_coverage.py [N]"""
import sys
import tempfile
from pathlib import Path

import numpy as np

from ddsim.fit import run
from ddsim.io import read_fit
from rig.virtual import capture, truth_curves

EXPS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
        "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
        "shear": {"type": "shear", "role": "fit"},
        "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
        "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"}}

if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 20
    hits = {}
    for seed in range(n):
        w = {"truth": {"synthetic": "stvk_linear"}, "divisions": 16, "seed": 100 + seed,
             "noise": {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005},
             "protocol": {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 4}, "effects": []}
        tmp = Path(tempfile.mkdtemp())
        paths = []
        for name, e in EXPS.items():
            capture({"name": "cov", "kind": "cloth", "world": w, "experiment": {"name": name, **e}}, tmp / name,
                    progress=False)
            paths.append(tmp / name)
        run(paths, "stvk", {"divisions": 8, "max_knots": 1, "max_iter": 30, "seed": seed,
                            "posterior": {"walkers": 32, "steps": 600, "burn": 200}},
            tmp / "f.json", tmp / "p.npz", tmp / "plots")
        doc, truth = read_fit(tmp / "f.json"), truth_curves(w)
        line = []
        for c, r in doc["reference"].items():
            t = float(truth[c](np.array([r["at"]]))[0])
            ok = r["ci90"][0] <= t <= r["ci90"][1]
            hits.setdefault(c, []).append(ok)
            line.append(f"{c} {r['value']:.4g} [{r['ci90'][0]:.4g}, {r['ci90'][1]:.4g}] truth {t:.4g}{'' if ok else ' MISS'}")
        print(f"seed {seed}: " + "; ".join(line), flush=True)
        g = doc["posterior"].get("grid_error", {})
        print(f"  posterior {doc['posterior']['seconds']:.1f} s (refined grid {g.get('seconds', 0):.1f} s); "
              "grid delta rms (um): " + ", ".join(f"{k} {1e6 * v:.0f}" for k, v in g.get("delta_rms_m", {}).items()),
              flush=True)
    for c, h in hits.items():
        print(f"coverage {c}: {sum(h)}/{len(h)} (goal >= {int(np.ceil(0.75 * len(h)))})")
