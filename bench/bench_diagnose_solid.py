"""Rates of the solid diagnosis over seeds (docs/diagnose.md, "Solid specimens"): for each seed an
effect-free world and one world per hidden cause (magnitude drawn in SOLID_RANGES), the same pokes
as tests/test_diagnose_solid.py (a 3 x 3 grid), captured, tetrahedralized and diagnosed in-process.

    .venv/bin/python bench/bench_diagnose_solid.py --seeds 3 --out /tmp/bench_solid [--baseline neo_hookean]
        [--world-elements 10000 --fit-elements 5000 --min-gain 0.3] [--grid 4 --spacing 0.02 --depths 0.002 0.004]
        [--causes null heterogeneity strain_stiffening] [--skip 3 (with --seeds 6: seeds 3-5 only)]
(the test's world has 3,000 elements, its fit mesh asks for 2,500 (~1,500); a 10,000-element world
costs ~160 s CPU to capture against ~17 s; bench/measure_solid_null_mesh.py measures the null's
excess against both.) Prints per dataset the finding, gain, z, location error and CPU seconds, then the rates."""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_diagnose_solid import POKES, TET, world  # noqa: E402

from rig.virtual.effects import draw_effect  # noqa: E402


def poke_grid(n, spacing_m, depths_m):
    """n x n poke sites spacing_m apart about the pillow's middle (20 mm disc), every one a fit poke."""
    c = (np.arange(n) - 0.5 * (n - 1)) * spacing_m
    return {f"poke_{i + 1:02d}": {"probe_diameter_m": 0.02, "site_m": [float(x), float(y)], "depths_m": list(depths_m),
                                  "role": "fit"} for i, (y, x) in enumerate((y, x) for y in c for x in c)}


def dataset(root, seed, effects, world_elements=None, fit_elements=None, pokes=None):
    from ddsim.tetrahedralize import run as tet_run
    from rig.virtual.tissue import capture
    paths = []
    for name, exp in (pokes or POKES).items():
        w = world(seed, effects)
        spec = {"name": root.name, "kind": "solid", "world": {**w, "elements": world_elements or w["elements"]},
                "experiment": {"name": name, "type": "probe", **exp}}
        capture(spec, str(root / "measured" / name), plot=False)
        paths.append(str(root / "measured" / name))
    tet_run(paths, {**TET, "elements": fit_elements or TET["elements"]}, str(root / "tet.vtu"), str(root / "q.json"), str(root / "tet.png"))
    return paths


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", default="/tmp/bench_diagnose_solid")
    p.add_argument("--baseline", default="linear", choices=["linear", "neo_hookean"], help="diagnose.solid.baseline")
    p.add_argument("--world-elements", type=int, default=None, help="the world's elements (default the test's 3,000)")
    p.add_argument("--fit-elements", type=int, default=None, help="tetrahedralize.elements (default the test's 2,500)")
    p.add_argument("--min-gain", type=float, default=None, help="diagnose.min_gain (default the solid one)")
    p.add_argument("--grid", type=int, default=None, help="n: an n x n grid of 20 mm pokes instead of the test's 3 x 3 at 30 mm")
    p.add_argument("--spacing", type=float, default=0.03, help="the grid's spacing, m")
    p.add_argument("--depths", type=float, nargs="+", default=[0.002, 0.004, 0.006], help="the grid pokes' depths, m")
    p.add_argument("--causes", nargs="+", default=["null", "heterogeneity", "strain_stiffening"])
    p.add_argument("--skip", type=int, default=0, help="draw but do not run the first SKIP seeds (to extend a run)")
    a = p.parse_args()
    pokes = poke_grid(a.grid, a.spacing, a.depths) if a.grid else None
    from ddsim.diagnose.solid import run
    from rig.virtual.tissue import true_truth
    rows = []
    rng = np.random.default_rng(2012)
    for k in range(a.seeds):
        for cause in [None if c == "null" else c for c in a.causes]:
            eff = [draw_effect(cause, int(rng.integers(1 << 30)), kind="solid")] if cause else []
            seed = 800 + 10 * k + (0 if cause is None else 1 if cause == "heterogeneity" else 2)
            if k < a.skip:
                continue
            root = Path(a.out) / f"{cause or 'null'}-{k}"
            paths = dataset(root, seed, eff, a.world_elements, a.fit_elements, pokes)
            from ddsim.io import read_bundle
            t = time.process_time()
            doc = run([read_bundle(q) for q in paths], {"solid": {"baseline": a.baseline}, "min_gain": a.min_gain}, str(root / "d.json"), str(root / "d.md"), str(root / "plots"),
                      str(root / "tet.vtu"))
            first = doc["findings"][0] if doc["findings"] else None
            err = None
            if first and first["cause"] == "heterogeneity" and cause == "heterogeneity":
                c = np.asarray(true_truth(world(seed, eff))["inclusion"]["center_m"])   # the centre is the seed's
                err = float(np.linalg.norm(np.asarray(first["location"]["center_m"]) - c))
            rows.append({"hidden": cause, "magnitude": eff[0]["magnitude"] if eff else None,
                         "found": first["cause"] if first else "none", "gain": first["gain"] if first else None,
                         "z": first["evidence"]["z"] if first else None, "location_error_m": err,
                         "z_paired": first["evidence"].get("z_paired") if first else None,
                         "candidates": [(c["cause"], round(c["heldout"]["gain"], 3), round(c["heldout"]["z"], 2),
                                         c["heldout"]["z_statistic"], round(c["heldout"]["z_paired"], 2),
                                         round(c["heldout"]["z_noise"], 2))
                                        for c in doc["rounds"][0]["candidates"] if c.get("tested")],
                         "cpu_s": time.process_time() - t})
            print(json.dumps(rows[-1]), flush=True)
    for cause in [None if c == "null" else c for c in a.causes]:
        sel = [r for r in rows if r["hidden"] == cause]
        ok = sum(r["found"] == (cause or "none") for r in sel)
        print(f"{cause or 'null'}: {ok}/{len(sel)} right, CPU {np.mean([r['cpu_s'] for r in sel]):.0f} s per diagnosis")


if __name__ == "__main__":
    main()
