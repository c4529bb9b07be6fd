"""Follow-up pokes (docs/diagnose.md, "Follow-up pokes"): a solid specimen's pokes captured on its
virtual world and diagnosed; then, for `--rounds` rounds, the pokes the diagnosis suggests for an
unconfirmed localized cause are captured on the same world, added as fitting pokes, and the
specimen is diagnosed again on the same fitting tet mesh. Prints per round the heterogeneity's
held-out gain and z in each screening round, the ball's distance from the truth's inclusion and
the result. Default: make run's pillow (config/config.yaml).

    .venv/bin/python bench/bench_followup.py --out /tmp/bench_followup [--config config/config.yaml
        --specimen pillow] [--rounds 1] [--world-elements 9450]
"""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def capture_all(world, name, pokes, out):
    from rig.virtual.tissue import capture
    paths = []
    for pname, exp in pokes.items():
        path = out / "measured" / pname
        if not (path / "bundle.json").exists():
            capture({"name": name, "kind": "solid", "world": world, "experiment": {"name": pname, "type": "probe", **exp}},
                    str(path), plot=False)
        paths.append(str(path))
    return paths


def summary(doc, truth_centre):
    rows = []
    for r in doc["rounds"]:
        for c in r["candidates"]:
            h = c.get("heldout")
            if c["cause"] == "heterogeneity" and h:
                ball = np.asarray(c["parameters"]["center_m"])
                rows.append({"round": r["round"], "gain": round(h["gain"], 3), "z": round(h["z"], 2),
                             "bic_drop": round(c["bic_before"] - c["bic_after"], 1), "kept": bool(c["significant"]),
                             "stiffness_factor": round(c["parameters"]["stiffness_factor"], 2),
                             "ball_from_truth_mm": None if truth_centre is None else
                             round(float(np.linalg.norm(ball - truth_centre)) * 1e3, 1)})
    return rows


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--config", default=str(Path(__file__).resolve().parents[1] / "config" / "config.yaml"))
    p.add_argument("--specimen", default="pillow")
    p.add_argument("--out", default="/tmp/bench_followup")
    p.add_argument("--rounds", type=int, default=1, help="rounds of follow-up pokes")
    p.add_argument("--world-elements", type=int, default=None, help="the world's elements (default the config's)")
    p.add_argument("--world-json", default=None, help="a world block (JSON) instead of the specimen's, e.g. a "
                   "bench/bench_diagnose_solid.py world; with --test-pokes its pokes are the test's 3 x 3 grid")
    p.add_argument("--test-pokes", action="store_true", help="tests/test_diagnose_solid.py's 3 x 3 grid of pokes")
    a = p.parse_args()
    from ddsim.diagnose.design import experiments
    from ddsim.diagnose.solid import run
    from ddsim.io import read_bundle
    from ddsim.tetrahedralize import run as tet_run
    from rig.virtual.tissue import true_truth
    cfg = yaml.safe_load(open(a.config))
    spec = cfg["specimens"][a.specimen]
    world = json.loads(a.world_json) if a.world_json else spec["world"]
    world = dict(world, **({"elements": a.world_elements} if a.world_elements else {}))
    out = Path(a.out)
    if a.test_pokes:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
        from test_diagnose_solid import POKES, TET
        pokes, spec = POKES, {"tetrahedralize": TET, "diagnose": {}}
    else:
        pokes = {k: v for k, v in cfg["tissue_experiments"].items() if v.get("role", "fit") == "fit"}
    inc = true_truth(world).get("inclusion")
    centre = np.asarray(inc["center_m"]) if inc else None
    t = time.perf_counter()
    paths = capture_all(world, a.specimen, pokes, out)
    tet = out / "tet.vtu"
    if not tet.exists():
        tet_run(paths, spec.get("tetrahedralize", {}), str(tet), str(out / "tet.quality.json"), str(out / "tet.png"))
    print(f"captured {len(paths)} pokes and the fitting mesh in {time.perf_counter() - t:.0f} s"
          + (f"; truth's inclusion at {np.round(centre * 1e3, 1).tolist()} mm" if centre is not None else ""), flush=True)
    for k in range(a.rounds + 1):
        t = time.process_time()
        doc = run([read_bundle(q) for q in paths], spec.get("diagnose") or {}, str(out / f"d{k}.json"),
                  str(out / f"d{k}.md"), str(out / f"plots{k}"), str(tet))
        print(json.dumps({"followup_round": k, "fitting_pokes": len(paths), "result": doc["result"],
                          "heterogeneity": summary(doc, centre), "cpu_s": round(time.process_time() - t)}), flush=True)
        fu = doc.get("followup")
        if k == a.rounds or not fu:
            break
        print("  suggested: " + ", ".join(f"{q['name']} {np.round(np.asarray(q['site_m']) * 1e3).tolist()} mm, "
                                          f"{q['probe_diameter_m'] * 1e3:.0f} mm disc (separation {q['separation']:.0f})"
                                          for q in fu["pokes"]), flush=True)
        paths += capture_all(world, a.specimen, {e["name"]: e for e in experiments(doc)}, out)


if __name__ == "__main__":
    main()
