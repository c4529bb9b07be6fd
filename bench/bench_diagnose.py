"""Diagnosis benchmark: time of a full diagnosis of one cloth specimen (goal: under 10 minutes on
2 cores) and how it splits across the baseline and the candidates; with --causes, the detection
rate over seeds for each hidden cause (and the null). --baselines stvk,wang runs each dataset
from each baseline (wang: the Wang et al. 2011 tables, docs/diagnose.md); --truth names the world's
material (a shipped table such as 11oz-black-denim, or stvk_isotropic).

    .venv/bin/python bench/bench_diagnose.py [--causes all|hysteresis,...] [--seeds 3] [--null 10] [--two 3]
        [--baselines stvk,wang] [--truth 11oz-black-denim] [--no-full] [--full-exps stretch_warp,...]
        [--bend clamp|table_edge] [--bend-world 40] [--bend-divisions 10] [--bend-B 2e-4]

The bending causes and every other null are bend datasets: by default the tests' cantilevers from a
tilting clamp of a stiff fabric (B 2e-4 N m) on a 40-division world fitted at 10 divisions (on a
20-division world 2 of 14 bend-only nulls named a heterogeneity; docs/diagnose.md).
"""
from __future__ import annotations

from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ddsim.diagnose import diagnose  # noqa: E402
from ddsim.diagnose.candidates import CAUSES  # noqa: E402
from ddsim.io import read_bundle  # noqa: E402
from rig.virtual import capture  # noqa: E402
from rig.virtual.effects import draw_effect  # noqa: E402

EXPS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
        "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
        "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
        "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"},
        "bend_clamp_warp": {"type": "bend", "direction": "warp", "support": "clamp", "role": "fit"},
        "bend_clamp_weft": {"type": "bend", "direction": "weft", "support": "clamp", "role": "fit"}}
BENDING = ("bending_nonlinearity", "bending_anisotropy")
# the full diagnosis: membrane and bend tests together, the bend tests those the bending causes are
# found on (a tilting clamp, stiff fabric, 40-division world fitted at 10). With the table-edge
# bends beside them (all of EXPS) on the default fabric at 16/8, the baseline misfits those bends
# in-family, its shear runs to 6.7 N/m (truth 75) and the stretch tests' friction column becomes a
# wrinkling mode: even fitted, the friction gained 0.5% (docs/diagnose.md, Time)
FULL = ["stretch_warp", "stretch_weft", "bend_clamp_warp", "bend_clamp_weft"]


def dataset(tmp, seed, effects, names, divisions, truth="stvk_isotropic", bend_B=None):
    w = {"truth": ({"synthetic": truth} if bend_B is None else {"synthetic": truth, "bend_warp": bend_B, "bend_weft": bend_B})
         if truth == "stvk_isotropic" else {"table": truth},
         "divisions": divisions, "seed": seed,
         "noise": {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005},
         "protocol": {"max_force_N": 1.5, "cycles": 3, "frames_per_ramp": 3, "hold_frames": 3,
                      "rate_factors": [1, 3, 1]}, "effects": effects}
    out = []
    for n in names:
        capture({"name": "bench", "kind": "cloth", "world": w, "experiment": {"name": n, **EXPS[n]}},
                tmp / n, progress=False)
        out.append(read_bundle(tmp / n))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--causes", default="", help="comma list or 'all': detection rate per cause")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--null", type=int, default=0, help="null datasets (no effect)")
    ap.add_argument("--two", type=int, default=0, help="datasets with anisotropy + hysteresis hidden together")
    ap.add_argument("--divisions", type=int, default=8, help="fitting grid")
    ap.add_argument("--world", type=int, default=16, help="world mesh divisions")
    ap.add_argument("--baselines", default="stvk", help="comma list of baseline models (stvk, wang, ...)")
    ap.add_argument("--truth", default="stvk_isotropic", help="the world's material: stvk_isotropic or a table")
    ap.add_argument("--no-full", action="store_true", help="skip the timed full diagnosis")
    ap.add_argument("--full-exps", default=",".join(FULL), help="experiments of the full diagnosis (names of EXPS)")
    ap.add_argument("--full-world", type=int, default=40, help="world divisions of the full diagnosis")
    ap.add_argument("--full-divisions", type=int, default=10, help="fitting grid of the full diagnosis")
    ap.add_argument("--bend", default="clamp", choices=["clamp", "table_edge"],
                    help="the bend tests of the bending causes and bend nulls (clamp: the tests' tilting clamp)")
    ap.add_argument("--bend-world", type=int, default=40, help="world divisions of the bend datasets")
    ap.add_argument("--bend-divisions", type=int, default=10, help="fitting grid of the bend datasets")
    ap.add_argument("--bend-B", type=float, default=2e-4,
                    help="the stvk_isotropic truth's bending stiffness B (N m) on bend datasets (the tests': 2e-4)")
    a = ap.parse_args()
    bend_names = ["bend_clamp_warp", "bend_clamp_weft"] if a.bend == "clamp" else ["bend_warp", "bend_weft"]
    bases = [b for b in a.baselines.split(",") if b]
    cfgs = {b: {"divisions": a.divisions, "baseline": {"model": b}} for b in bases}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        full = {}
        if not a.no_full:
            # one full diagnosis, stretch and bend tests, with a hidden hysteresis
            t0 = time.time()
            fexps = [n for n in a.full_exps.split(",") if n]
            has_bend = any(EXPS[n]["type"] == "bend" for n in fexps)
            bundles = dataset(tmp / "full", 1, [draw_effect("hysteresis", 1)], fexps, a.full_world, a.truth,
                              a.bend_B if has_bend else None)
            t_rig = time.time() - t0
            for b in bases:
                doc, _ = diagnose(bundles, {**cfgs[b], "divisions": a.full_divisions})
                full[b] = doc["seconds"]
                print(f"full diagnosis from {b} ({', '.join(fexps)}; world {a.full_world} div, fit {a.full_divisions} "
                      f"div{f', B {a.bend_B:g} N m' if has_bend else ''}): {doc['seconds']:.1f} s (rig {t_rig:.1f} s); "
                      "goal < 600 s")
                print(f"  baseline fit {doc['baseline']['fit_seconds']:.1f} s")
                for rd in doc["rounds"]:
                    for r in rd["candidates"]:
                        if r.get("tested"):
                            print(f"  round {rd['round']} {r['cause']:22s} fit+CV {r['fit_seconds']:.1f} s, "
                                  f"gain {r['heldout']['gain']:.1%}, {'kept' if r['significant'] else 'rejected'}")
                    for n in rd.get("look_ahead") or []:
                        print(f"  look-ahead after round {rd['round']}: {n['first']} + {n['second']}"
                              + (f": pair gain {n['pair_gain']:.1%}, {n['first']} given {n['second']} "
                                 f"{n['first_given_second_gain']:.1%}, {'accepted' if n['accepted'] else 'rejected'}"
                                 if n["second"] else ""))
                print(f"  result: {doc['result']} (hidden: hysteresis); "
                      + ", ".join(f"{f['cause']} gain {f['gain']:.1%}" for f in doc["findings"]))
        causes = list(CAUSES) if a.causes == "all" else [c for c in a.causes.split(",") if c]
        hits = {(c, b): 0 for c in causes + ["null", "two"] for b in bases}
        extra = {(c, b): 0 for c in causes for b in bases}     # a further finding beside the one hidden
        secs = {b: [] for b in bases}

        def run(label, bundles, bend=False):
            out = {}
            for b in bases:
                d, _ = diagnose(bundles, {**cfgs[b], "divisions": a.bend_divisions} if bend else cfgs[b])
                secs[b].append(d["seconds"])
                print(f"  {label} from {b}: covers {d['baseline']['covers']}, found "
                      f"{[(f['cause'], round(f['gain'], 2)) for f in d['findings']]}, held-out "
                      f"{d['heldout_error_mm']['baseline']:.3f} -> {d['heldout_error_mm']['final']:.3f} mm "
                      f"in {d['seconds']:.0f} s")
                out[b] = d
            return out

        for cause in causes:
            for s in range(a.seeds):
                eff = draw_effect(cause, 1000 + s)
                bend = cause in BENDING
                names = bend_names if bend else ["stretch_warp", "stretch_weft"]
                docs = run(f"{cause} seed {s} magnitude {eff['magnitude']:.3g}",
                           dataset(tmp / f"{cause}{s}", 50 + s, [eff], names, a.bend_world if bend else a.world,
                                   a.truth, a.bend_B if bend else None), bend)
                for b, d in docs.items():
                    first = d["findings"][0] if d["findings"] else None
                    hits[(cause, b)] += bool(first and first["cause"] == cause and first["gain"] >= 0.3)
                    extra[(cause, b)] += any(f["cause"] != cause for f in d["findings"])
        for s in range(a.null):
            bend = s % 2 == 1
            names = bend_names if bend else ["stretch_warp", "stretch_weft"]
            docs = run(f"null seed {s}{' (bend)' if bend else ''}",
                       dataset(tmp / f"null{s}", 500 + s, [], names, a.bend_world if bend else a.world, a.truth,
                               a.bend_B if bend else None), bend)
            for b, d in docs.items():
                hits[("null", b)] += bool(d["findings"])
        for s in range(a.two):
            effs = [draw_effect("anisotropy", 2000 + s), draw_effect("hysteresis", 3000 + s)]
            docs = run(f"two effects seed {s} ({[round(e['magnitude'], 3) for e in effs]})",
                       dataset(tmp / f"two{s}", 700 + s, effs, ["stretch_warp", "stretch_weft"], a.world, a.truth))
            for b, d in docs.items():
                hits[("two", b)] += {"anisotropy", "hysteresis"} <= {f["cause"] for f in d["findings"]}
        print(f"\ntruth {a.truth}")
        print(f"{'cause':22s} " + " ".join(f"{b:>10s}" for b in bases) + "   (named first with gain >= 30%)")
        for cause in causes:
            print(f"{cause:22s} " + " ".join(f"{hits[(cause, b)]:>8d}/{a.seeds}" for b in bases)
                  + "   (another cause found too: " + ", ".join(f"{extra[(cause, b)]}/{a.seeds}" for b in bases) + ")")
        if a.two:
            print(f"{'aniso + hysteresis':22s} " + " ".join(f"{hits[('two', b)]:>8d}/{a.two}" for b in bases)
                  + "   (both found)")
        if a.null:
            print(f"{'null':22s} " + " ".join(f"{hits[('null', b)]:>8d}/{a.null}" for b in bases)
                  + "   (datasets with a finding; goal: at most 1 of 10)")
        for b in bases:
            if secs[b]:
                print(f"{b}: median diagnosis {np.median(secs[b]):.0f} s over {len(secs[b])}")
        print(json.dumps({"full_seconds": full}))


if __name__ == "__main__":
    main()
