"""Fitting the Wang table (ddsim.wang_fit) on virtual-rig data whose truth is in the model's family:
the world's own conservative reading of a real table (rig/virtual WangEnergyMaterial, a jittered
finer mesh), noise-free; the entries the data determine are recovered, and the fit json round-trips."""
import json

import numpy as np
import pytest

from ddsim.cloth import wang as W
from ddsim.io import read_fit, read_posterior
from ddsim.wang_fit import model_from_fit, run
from rig.virtual import capture
from rig.virtual.materials import TABLE_DIR, WangEnergyMaterial

TRUTH = {"table": "ivory-rib-knit", "form": "energy", "angle_scale": 0.25}
EXPERIMENTS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
               "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
               "shear": {"type": "shear", "role": "fit"}}


def truth_entries():
    """The truth's table as the model's entries (for the comparison only; the fitter never sees it)."""
    table = json.loads((TABLE_DIR / "ivory-rib-knit.json").read_text())
    mat = WangEnergyMaterial(table, "ivory", angle_scale=TRUTH["angle_scale"])
    _, vals = W.from_arcsim(dict(table, stretching=mat.stretching.tolist()))
    return vals


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wangfit")
    world = {"truth": TRUTH, "divisions": 10, "seed": 5,
             "noise": {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0},
             "protocol": {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 2}, "effects": []}
    paths = []
    for name, e in EXPERIMENTS.items():
        capture({"name": "wang-spec", "kind": "cloth", "world": world, "experiment": {"name": name, **e}},
                tmp / name, progress=False)
        paths.append(str(tmp / name))
    cfg = {"divisions": 6, "max_iter": 25, "budget": 30, "seed": 3,
           "posterior": {"walkers": 16, "steps": 160, "burn": 60}}
    run(paths, "wang", cfg, tmp / "wang.json", tmp / "wang.npz", tmp / "plots")
    return tmp, read_fit(tmp / "wang.json"), read_posterior(tmp / "wang.npz")


def test_noise_free_recovery_of_the_entries_the_data_determine(fitted):
    tmp, doc, post = fitted
    truth = truth_entries()
    ent = doc["identifiability"]["membrane"]["entries"]
    determined = [k for k, v in ent.items() if v["determined"]]
    # the small-strain row (uniaxial and shear probes act on it directly) is always determined
    for c in ("C_uu", "C_vv", "C_ss"):
        assert f"{c}[eps=0]" in determined, (c, ent[f"{c}[eps=0]"])
    from ddsim.wang_fit import entry_labels
    by_label = dict(zip(entry_labels(W.default_curves(), W.COMPONENTS), np.concatenate([truth[c] for c in W.COMPONENTS])))
    worst = 0.0
    for k in determined:
        t = by_label[k]
        # a coupling's mechanical effect is relative to the diagonal stiffnesses of its node (its
        # Poisson-like ratio t_uv / sqrt(t_uu t_vv)); a coupling of 0 (ARCSim's clamp) comes back as a
        # small positive value (log parameters)
        scale = np.sqrt(by_label[k.replace("C_uv", "C_uu")] * by_label[k.replace("C_uv", "C_vv")]) if "C_uv" in k else t
        rel = abs(ent[k]["fit"] - t) / scale
        print(f"{k}: fit {ent[k]['fit']:.2f} truth {t:.2f} ({100 * rel:.1f} %), sd {ent[k]['sd_log_samples']:.3f}")
        worst = max(worst, rel)
    assert worst <= 0.1
    # and the data leave some entries open (the 22.5 / 67.5 deg columns, the coupling): reported, not hidden
    assert len(determined) < len(ent)
    # the stability penalty is soft: the fitted table stays convex up to ~1 % of its stiffness (40-200 N/m)
    assert doc["stages"][0]["min_tangent_eigenvalue_N_m"] >= -1.0


def test_fit_json_round_trips_into_a_model_and_the_plots_exist(fitted):
    tmp, doc, post = fitted
    from ddsim.cloth.mesh import grid_mesh
    m = model_from_fit(doc, grid_mesh(0.05, 0.05, 4, 4))
    assert np.allclose(m.values["C_uu"], doc["parameters"]["C_uu"]["values"])
    assert doc["parameters"]["C_uu"]["grid"]["angle_deg"] == [0.0, 22.5, 45.0, 67.5, 90.0]
    assert set(doc["reference"]) >= {"stretch_warp", "stretch_weft", "shear"}
    assert any(n.startswith("log_C_ss") for n in post["names"])
    assert (tmp / "plots" / "wang_table.png").stat().st_size > 1000


def test_fit_json_rejects_a_table_of_the_wrong_size(fitted, tmp_path):
    from ddsim.io import write_fit
    from ddsim.io.bundle_io import FormatError
    tmp, doc, _ = fitted
    bad = json.loads(json.dumps(doc))
    bad["parameters"]["C_uv"]["values"] = bad["parameters"]["C_uv"]["values"][:-1]
    with pytest.raises(FormatError, match="parameters.C_uv.values"):
        write_fit(tmp_path / "bad.json", bad)
