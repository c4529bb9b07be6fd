"""Diagnosis benchmark: time of a full diagnosis of one cloth specimen (goal: under 10 minutes on
2 cores) and how it splits across the baseline and the candidates; with --causes, the detection
rate over seeds for each hidden cause (and the null).

    .venv/bin/python bench/bench_diagnose.py [--causes all|hysteresis,...] [--seeds 3] [--null 10] [--two 3]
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ddsim.diagnose import diagnose  # noqa: E402
from ddsim.diagnose.candidates import CAUSES  # noqa: E402
from ddsim.io import read_bundle  # noqa: E402
from rig.virtual import capture  # noqa: E402
from rig.virtual.effects import draw_effect  # noqa: E402

EXPS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
        "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
        "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
        "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"}}
BENDING = ("bending_nonlinearity", "bending_anisotropy")


def dataset(tmp, seed, effects, names, divisions):
    w = {"truth": {"synthetic": "stvk_isotropic"}, "divisions": divisions, "seed": seed,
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
    a = ap.parse_args()
    cfg = {"divisions": a.divisions}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        # one full diagnosis, all four experiments, with a hidden hysteresis
        t0 = time.time()
        bundles = dataset(tmp / "full", 1, [draw_effect("hysteresis", 1)], list(EXPS), a.world)
        t_rig = time.time() - t0
        doc, _ = diagnose(bundles, cfg)
        print(f"full diagnosis (4 experiments, world {a.world} div, fit {a.divisions} div): "
              f"{doc['seconds']:.1f} s (rig {t_rig:.1f} s); goal < 600 s")
        print(f"  baseline fit {doc['baseline']['fit_seconds']:.1f} s")
        for rd in doc["rounds"]:
            for r in rd["candidates"]:
                if r.get("tested"):
                    print(f"  round {rd['round']} {r['cause']:22s} fit+CV {r['fit_seconds']:.1f} s, "
                          f"gain {r['heldout']['gain']:.1%}, {'kept' if r['significant'] else 'rejected'}")
        print(f"  result: {doc['result']}")
        causes = list(CAUSES) if a.causes == "all" else [c for c in a.causes.split(",") if c]
        rows = []
        for cause in causes:
            hits = 0
            for s in range(a.seeds):
                eff = draw_effect(cause, 1000 + s)
                names = ["bend_warp", "bend_weft"] if cause in BENDING else ["stretch_warp", "stretch_weft"]
                b = dataset(tmp / f"{cause}{s}", 50 + s, [eff], names, a.world)
                d, _ = diagnose(b, cfg)
                first = d["findings"][0] if d["findings"] else None
                ok = bool(first and first["cause"] == cause and first["gain"] >= 0.3)
                hits += ok
                print(f"  {cause} seed {s} magnitude {eff['magnitude']:.3g}: found "
                      f"{[(f['cause'], round(f['gain'], 2)) for f in d['findings']]} in {d['seconds']:.0f} s")
            rows.append((cause, hits))
        null_hits = 0
        for s in range(a.null):
            names = ["stretch_warp", "stretch_weft"] if s % 2 == 0 else ["bend_warp", "bend_weft"]
            d, _ = diagnose(dataset(tmp / f"null{s}", 500 + s, [], names, a.world), cfg)
            null_hits += bool(d["findings"])
            print(f"  null seed {s}: {d['result']}")
        two_hits = 0
        for s in range(a.two):
            effs = [draw_effect("anisotropy", 2000 + s), draw_effect("hysteresis", 3000 + s)]
            d, _ = diagnose(dataset(tmp / f"two{s}", 700 + s, effs, ["stretch_warp", "stretch_weft"], a.world), cfg)
            found = [(f["cause"], round(f["gain"], 2)) for f in d["findings"]]
            two_hits += {"anisotropy", "hysteresis"} <= {f[0] for f in found}
            print(f"  two effects seed {s} ({[round(e['magnitude'], 3) for e in effs]}): found {found}")
        print("\ncause                  named first with gain >= 30%")
        for cause, hits in rows:
            print(f"{cause:22s} {hits}/{a.seeds}")
        if a.two:
            print(f"anisotropy + hysteresis: both found in {two_hits}/{a.two}")
        if a.null:
            print(f"null: {null_hits}/{a.null} datasets report a finding (goal: at most 1 of 10)")
        print(json.dumps({"full_seconds": doc["seconds"]}))


if __name__ == "__main__":
    main()
