"""The face specimen end to end through Snakemake (issue 5): config/examples/face.yaml shrunk
to a 1,500-element world, a ~800-element fitting mesh and four of its pokes (one held out) of
two depths each, through the virtual tissue rig, tetrahedralize, the three solid fits and
validation. Checks the path works for the face shape (a layer glued on the skull, probes along
the skin's normal), not the fits' accuracy at this size (docs/tissue.md)."""
import json
import math
import time
from pathlib import Path

import pytest
import yaml

from conftest import run_snakemake

REPO = Path(__file__).resolve().parents[1]
POKES = ["face_02", "face_04", "face_05", "face_13"]        # brow, left cheek (held out), inclusion, side
FIT = {"tissue": {"gamma_grid": [1.0, 10.0], "cv_examples": 1, "cv_folds": 2, "load_steps": 1,
                  "region_refine": False, "posterior": {"walkers": 12, "steps": 200, "burn": 50}}}


def small_face_config() -> dict:
    full = yaml.safe_load((REPO / "config" / "examples" / "face.yaml").read_text())
    pokes = {k: {**full["tissue_experiments"][k], "depths_m": full["tissue_experiments"][k]["depths_m"][:2]}
             for k in POKES}
    spec = full["specimens"]["face"]
    spec = {**spec, "world": {**spec["world"], "elements": 1500, "markers": 40},
            "tetrahedralize": {"elements": 800, "epsilon_rel": 5.0e-3, "tolerance_rel": 0.5}}
    return {"seed": 3, "fit": FIT, "tissue_experiments": pokes, "specimens": {"face": spec}}


def test_face_example_config_has_48_examples_on_the_skin():
    """config/examples/face.yaml: the notes' sizes, and every disc lands on the face's skin."""
    import numpy as np
    from ddsim.config import experiments, load_config
    from rig.virtual.tissue.mesh import face_thickness, locate_above, specimen_mesh
    cfg = load_config(REPO / "config" / "examples" / "face.yaml")
    spec = cfg["specimens"]["face"]
    assert spec["world"]["shape"] == "face" and spec["tetrahedralize"]["elements"] == 8261
    exps = experiments(cfg, "face")
    assert len(exps) == 16 and sum(e["role"] == "validation" for e in exps.values()) == 4
    assert sum(len(e["depths_m"]) for e in exps.values()) == 48
    mesh = specimen_mesh("face", 3000, np.random.default_rng(0))
    top = mesh.faces[mesh.face_kind == "top"]
    for name, e in exps.items():
        r = 0.5 * e["probe_diameter_m"]
        for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):      # the disc and a 30 % margin
            locate_above(mesh.X, top, np.add(e["site_m"], 1.3 * r * np.array([np.cos(a), np.sin(a)])))
        assert max(e["depths_m"]) < 0.4 * face_thickness(*e["site_m"]), name


def snakemake(workdir, *targets):
    return run_snakemake(workdir, *targets, timeout=1500)


@pytest.mark.slow
def test_face_end_to_end(tmp_path):
    cfg = small_face_config()
    assert sum(p["role"] == "validation" for p in cfg["tissue_experiments"].values()) == 1
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    t0 = time.perf_counter()
    r = snakemake(tmp_path, "results/face/validation.json")
    assert r.returncode == 0, r.stderr[-5000:]
    print(f"face end to end: {time.perf_counter() - t0:.0f} s")
    res = tmp_path / "results" / "face"

    q = json.loads((res / "tet.quality.json").read_text())
    assert q["specimen"] == "face" and q["quality_ok"] and q["within_tolerance"]
    assert q["min_dihedral_deg"] > q["quality_bounds"]["min_dihedral_deg"]
    assert q["radius_ratio_mean"] > q["quality_bounds"]["radius_ratio_mean"]
    assert abs(q["volume_m3"] - q["surface_volume_m3"]) < 0.05 * q["surface_volume_m3"]

    v = json.loads((res / "validation.json").read_text())
    assert v["kind"] == "solid" and v["meta"]["errors_on"] == "markers"
    rows = {(row["model"], row["experiment"]): row for row in v["rows"]}
    for model in ("data_driven", "linear", "neo_hookean"):
        # on some meshes (other surfaces or seeds) the data-driven fixed point stalls on one deep frame
        # (seen with frames_per_bundle 1: face_13 frame 2, last step 2 % of the largest displacement)
        unconverged = v["meta"]["unconverged_frames"][model]
        assert len(unconverged) <= (1 if model == "data_driven" else 0), (model, unconverged)
        for poke in POKES:
            row = rows[(model, poke)]
            assert row["held_out"] == (cfg["tissue_experiments"][poke]["role"] == "validation")
            assert math.isfinite(row["mean_vertex_error_mm"]) and math.isfinite(row["force_rms_N"])
            # markers carry 0.3 mm noise (~0.48 mm mean 3-D error): a working fit sits near it
            assert row["mean_vertex_error_mm"] < 1.5, (model, poke, row)
        held = rows[(model, "face_04")]
        print(f"{model}: held-out face_04 mean marker error {held['mean_vertex_error_mm']:.3f} mm, "
              f"max {held['max_vertex_error_mm']:.3f} mm, force rms {held['force_rms_N']:.3f} N")
