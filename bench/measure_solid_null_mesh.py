"""The null excess of the solid diagnosis against the fit mesh's resolution (docs/diagnose.md,
"Solid specimens"): an effect-free world (the test's pokes), tetrahedralized at several element
counts, the linear baseline fitted, and the strain_stiffening extension always tested (alpha 1).
Prints per mesh: elements, in-sample whitened SSE / rows, held-out whitened SSE before/after,
stiffening gain and z, fitted E, CPU s.

    .venv/bin/python bench/measure_solid_null_mesh.py --seed 700 --world-elements 3000 --fit 2500 5000 10000"""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_diagnose_solid import POKES, TET, world  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=700)
    p.add_argument("--world-elements", type=int, default=3000)
    p.add_argument("--fit", type=int, nargs="+", default=[2500])
    p.add_argument("--diameter", type=float, default=0.02)
    p.add_argument("--depths", type=float, nargs="+", default=[0.002, 0.004, 0.006])
    p.add_argument("--out", default="/tmp/measure_solid_null_mesh")
    a = p.parse_args()
    from ddsim.diagnose.solid import diagnose
    from ddsim.io import read_bundle
    from ddsim.tetrahedralize import run as tet_run
    from rig.virtual.tissue import capture
    root = Path(a.out) / f"w{a.world_elements}-s{a.seed}-d{a.diameter}-{'_'.join(map(str, a.depths))}"
    w = {**world(a.seed, []), "elements": a.world_elements}
    t = time.process_time()
    paths = []
    for name, exp in POKES.items():
        exp = {**exp, "probe_diameter_m": a.diameter, "depths_m": a.depths}
        path = root / "measured" / name
        if not path.exists():
            capture({"name": "null", "kind": "solid", "world": w, "experiment": {"name": name, "type": "probe", **exp}},
                    str(path), plot=False)
        paths.append(str(path))
    cap = time.process_time() - t
    print(json.dumps({"world_elements": a.world_elements, "seed": a.seed, "capture_cpu_s": round(cap, 1)}), flush=True)
    for n in a.fit:
        d = root / f"fit{n}"
        d.mkdir(parents=True, exist_ok=True)
        if not (d / "tet.vtu").exists():
            tet_run(paths, {**TET, "elements": n}, str(d / "tet.vtu"), str(d / "q.json"), str(d / "tet.png"))
        t = time.process_time()
        doc, _ = diagnose([read_bundle(q) for q in paths],
                          {"alpha": 1.0, "max_findings": 1, "solid": {"candidates": ["strain_stiffening"]}},
                          str(d / "tet.vtu"))
        c = next(c for c in doc["rounds"][0]["candidates"] if c["cause"] == "strain_stiffening")
        h = c["heldout"]
        print(json.dumps({"world_elements": a.world_elements, "seed": a.seed, "fit_request": n,
                          "fit_elements": doc["elements"], "rows": doc["baseline"]["rows"],
                          "insample_sse": round(doc["baseline"]["whitened_sse"], 1),
                          "heldout_sse_before": round(h["before_whitened_sse"], 1),
                          "heldout_sse_after": round(h["after_whitened_sse"], 1),
                          "gain": round(h["gain"], 3), "z": round(h["z"], 2),
                          "E_Pa": round(doc["baseline"]["parameters"]["E_Pa"]), "nu": round(doc["baseline"]["parameters"]["nu"], 3),
                          "a": round(c["parameters"].get("stiffening_a", 0), 2),
                          "cpu_s": round(time.process_time() - t, 1)}), flush=True)


if __name__ == "__main__":
    main()
