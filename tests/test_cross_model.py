"""Cross-model: Miguel et al.'s models fitted to Wang et al. 2011 protocol bundles (biaxial weight
tests, drapes) and the Wang table fitted to Miguel's experiments (stretch, shear, bend), each
giving a fit json and a validation json that the readers of ddsim.io accept (tiny worlds and grids:
this checks the code path, not the accuracy; docs/cloth.md has the measured comparison)."""
import numpy as np
import pytest

from ddsim.fit import run as fit_miguel
from ddsim.io import read_fit, read_validation
from ddsim.validate import run as validate
from ddsim.wang_fit import run as fit_wang
from rig.virtual import capture

TRUTH = {"table": "11oz-black-denim", "form": "energy"}      # stable as an energy as shipped
NOISE = {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005}


def _capture(tmp, world, experiments):
    paths = []
    for name, e in experiments.items():
        capture({"name": "cross", "kind": "cloth", "world": world, "experiment": {"name": name, **e}},
                tmp / name, progress=False)
        paths.append(str(tmp / name))
    return paths


@pytest.fixture(scope="module")
def wang_bundles(tmp_path_factory):
    """One 45 deg biaxial sample (2 x 2 weights) to fit, one at 0 deg held out, one drape."""
    world = {"truth": TRUTH, "seed": 3, "noise": NOISE,
             "wang2011": {"divisions": 8, "drape_divisions": 10, "bottom_g": [0, 600], "side_g": [0, 400],
                          "overhangs_mm": [35, 70]}}
    return _capture(tmp_path_factory.mktemp("wangproto"), world, {
        "biaxial_45": {"type": "biaxial", "bias_deg": 45, "role": "fit"},
        "drape_0": {"type": "drape", "bias_deg": 0, "role": "fit"},
        "biaxial_0": {"type": "biaxial", "bias_deg": 0, "role": "validation"}})


@pytest.fixture(scope="module")
def miguel_bundles(tmp_path_factory):
    """Stretch, shear and bend to fit, a corner pull held out, on an 8-division world."""
    world = {"truth": TRUTH, "divisions": 8, "seed": 4, "noise": NOISE,
             "protocol": {"max_force_N": 1.0, "cycles": 1, "frames_per_ramp": 2}, "effects": []}
    return _capture(tmp_path_factory.mktemp("miguelproto"), world, {
        "stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
        "shear": {"type": "shear", "role": "fit"},
        "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
        "corner_pull_1": {"type": "corner_pull", "variant": 1, "role": "validation"}})


def _finite_rows(doc, n_exp):
    assert len(doc["rows"]) == n_exp
    for r in doc["rows"]:
        assert r["mean_vertex_error_mm"] is not None and np.isfinite(r["mean_vertex_error_mm"]), r
    assert doc["best_model"] is not None


def test_miguel_model_fits_and_validates_on_wang_protocol_bundles(wang_bundles, tmp_path):
    cfg = {"divisions": 4, "max_knots": 1, "max_iter": 8, "frames_per_experiment": 0, "seed": 1,
           "posterior": {"walkers": 8, "steps": 40, "burn": 10}}
    fit_miguel(wang_bundles, "stvk", cfg, tmp_path / "stvk.json", tmp_path / "stvk.npz", tmp_path / "plots")
    doc = read_fit(tmp_path / "stvk.json")
    ran = {s["stage"]: s for s in doc["stages"] if not s.get("skipped")}
    # the biaxial test fits warp, weft and shear together; the drape fits the bending curves
    assert set(ran) == {"membrane", "bend"}, doc["stages"]
    assert ran["membrane"]["experiments"] == ["biaxial_45"] and ran["bend"]["experiments"] == ["drape_0"]
    assert doc["meta"]["bend_divisions"] == 8
    validate([tmp_path / "stvk.json"], wang_bundles, tmp_path / "validation.json", tmp_path / "plots")
    v = read_validation(tmp_path / "validation.json")
    _finite_rows(v, 3)
    assert v["meta"]["protocol"] == "wang2011" and v["meta"]["summary"]["stvk"]["held_out_mm"] is not None
    assert (tmp_path / "plots" / "biaxial_0_error_map.png").exists()     # per marker, on their triangulation


def test_wang_model_fits_and_validates_on_miguel_bundles(miguel_bundles, tmp_path):
    cfg = {"divisions": 4, "max_iter": 6, "budget": 8, "seed": 2,
           "posterior": {"samples": 200, "discretization_check": False}}
    fit_wang(miguel_bundles, "wang", cfg, tmp_path / "wang.json", tmp_path / "wang.npz", tmp_path / "plots")
    doc = read_fit(tmp_path / "wang.json")
    ran = {s["stage"]: s for s in doc["stages"] if not s.get("skipped")}
    assert ran["membrane"]["experiments"] == ["stretch_warp", "shear"]
    assert ran["bend"]["experiments"] == ["bend_warp"]
    # Miguel's 100 mm bend sample on the membrane grid, as the Miguel fitter has it
    assert doc["meta"]["bend_divisions"] == 8 and doc["divisions"] == 4
    validate([tmp_path / "wang.json"], miguel_bundles, tmp_path / "validation.json", tmp_path / "plots")
    v = read_validation(tmp_path / "validation.json")
    _finite_rows(v, 4)
    assert [r["held_out"] for r in v["rows"]] == [False, False, False, True]
    assert v["meta"]["protocol"] == "miguel2012"
