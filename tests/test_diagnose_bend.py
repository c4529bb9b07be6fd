"""A diagnosis of bend tests alone: the membrane, which no bend test determines, is held at the
baseline's values instead of fitted, so the sample keeps its length and every frame simulates.

Fitted to bend tests, the membrane stiffness used to run to its lower bound (0.01 N/m): the sample
then stretched to twice its length over the table edge and frame solves failed (docs/diagnose.md).
"""
from __future__ import annotations

import numpy as np

from ddsim.diagnose import diagnose
from ddsim.diagnose.model import baseline_spec
from ddsim.io import read_bundle
from rig.virtual import capture

WORLD = {"truth": {"synthetic": "stvk_isotropic"}, "divisions": 10, "seed": 50,
         "noise": {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005}, "effects": []}


def test_bend_only_diagnosis_holds_the_membrane_and_simulates_every_frame(tmp_path, capsys):
    bundles = []
    for d in ("warp", "weft"):
        name = f"bend_{d}"
        capture({"name": "bend_only", "kind": "cloth", "world": WORLD,
                 "experiment": {"name": name, "type": "bend", "direction": d, "role": "fit"}},
                tmp_path / name, progress=False)
        bundles.append(read_bundle(tmp_path / name))
    doc, _ = diagnose(bundles, {"divisions": 6, "max_findings": 1})
    out = capsys.readouterr()
    log = out.out + out.err
    assert "simulation failed" not in log and "does not simulate" not in log
    held = doc["baseline"]["parameters"]["held"]
    default = baseline_spec("stvk").values
    assert set(held) == {"stretch_warp", "shear"}          # the weft is tied to the warp
    for c, v in held.items():
        assert np.allclose(v["values"], default[c])
    assert set(doc["baseline"]["parameters"]["curves"]) == {"bend_warp"}
    assert set(doc["final_model"]["parameters"]["held"]) == set(held)
    # the bending stiffness is fitted (moved off the baseline's start) and the held-out error is finite
    assert doc["baseline"]["parameters"]["curves"]["bend_warp"]["values"][0] != default["bend_warp"][0]
    assert np.isfinite(doc["heldout_error_mm"]["baseline"])
