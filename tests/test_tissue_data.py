"""Soft-tissue fits on the virtual tissue rig's own bundles (rig.virtual.tissue: its own finer,
differently built tet mesh, a strain-stiffening neo-Hookean truth with a stiff inclusion, marker
and force-sensor noise); nothing here makes data with ddsim's FEM. The truth is read only through
rig.virtual.tissue.truth_field, for the checks. Small on purpose: a 3,000-element world, a
~1,500-element fitting mesh, three fitting pokes and one held-out poke of two depths each."""
import json
import os

import numpy as np
import pytest

from rig.virtual.tissue import capture, truth_field

WORLD = {"shape": "pillow", "elements": 3000, "seed": 21, "plate": "contact", "markers": 40}
NOISE = {"position_m": 3e-4, "force_rel": 0.02, "force_offset_N": 0.01}
QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0, "reading_counts": 0.0, "miss_rate": 0.0,
         "tilt_rad": 0.0}
POKES = [("poke_01", [-0.02, -0.02], 0.03, "fit"), ("poke_02", [0.02, -0.015], 0.03, "fit"),
         ("poke_03", [0.0, 0.025], 0.03, "fit"), ("poke_04", [0.015, 0.005], 0.02, "validation")]
TET = {"elements": 2500, "epsilon_rel": 5e-3, "tolerance_rel": 0.5}     # fTetWild gives ~1,500 here
FIT = {"seed": 3, "tissue": {"gamma_grid": [1.0, 10.0], "cv_examples": 1, "cv_folds": 2, "load_steps": 1,
                             "posterior": {"walkers": 12, "steps": 300, "burn": 100}}}


def rig(folder, world, pokes, depths):
    paths = []
    for name, site, diameter, role in pokes:
        spec = {"name": "pillow", "kind": "solid", "world": world,
                "experiment": {"name": name, "type": "probe", "role": role, "probe_diameter_m": diameter,
                               "site_m": site, "depths_m": depths}}
        capture(spec, str(folder / name))
        paths.append(str(folder / name))
    return paths


def cli(*args):
    import sys
    import time
    from ddsim.cli import main
    t = time.perf_counter()
    assert main([str(a) for a in args]) == 0
    print(f"[test] ddsim {args[0]} {args[2] if len(args) > 2 else ''}: {time.perf_counter() - t:.1f} s",
          file=sys.stderr)


@pytest.fixture(scope="module")
def foam(tmp_path_factory):
    """The default foam pillow (stiffening, inclusion of ratio 4), noisy, through the stages' CLI."""
    root = tmp_path_factory.mktemp("foam")
    world = {**WORLD, "truth": "foam_pillow", "noise": NOISE}
    bundles = rig(root / "measured", world, POKES, [0.003, 0.006])
    cli("tetrahedralize", "--tet-config", json.dumps(TET), "--out", root / "tet.vtu",
        "--quality", root / "tet.quality.json", "--plot", root / "plots" / "tet.png", *bundles)
    fits = []
    for model in ("linear", "neo_hookean", "data_driven"):
        fits.append(root / "fit" / f"{model}.json")
        cli("fit", "--model", model, "--fit-config", json.dumps(FIT), "--out", fits[-1],
            "--posterior", root / "fit" / f"{model}.posterior.npz", "--plots", root / "plots",
            "--tets", root / "tet.vtu", *[b for b, p in zip(bundles, POKES) if p[3] == "fit"])
    cli("validate", "--fits", *fits, "--out", root / "validation.json", "--fit-config", json.dumps(FIT),
        "--plots", root / "plots", "--tets", root / "tet.vtu", *bundles)
    return {"root": root, "world": world, "fits": fits}


def test_held_out_marker_error_data_driven_below_both_baselines(foam):
    from ddsim.io import read_validation
    doc = read_validation(foam["root"] / "validation.json")
    assert doc["kind"] == "solid"
    held = {r["model"]: r["mean_vertex_error_mm"] for r in doc["rows"] if r["held_out"]}
    assert set(held) == {"data_driven", "linear", "neo_hookean"}
    assert held["data_driven"] < held["linear"] and held["data_driven"] < held["neo_hookean"], held
    assert doc["best_model"] == "data_driven"
    # at most one frame where the data-driven Newton stalls: it depends on fTetWild's mesh, which
    # differs between runs (a fresh-clone run had poke_03:1; docs/tissue.md, Known limits)
    assert len(doc["meta"]["unconverged_frames"]["data_driven"]) <= 1, doc["meta"]["unconverged_frames"]
    for png in ("validation_table.png", "poke_04_error_map.png", "poke_04_force_depth.png",
                "data_driven_youngs_modulus.png"):
        assert os.path.getsize(foam["root"] / "plots" / png) > 1000


def test_fit_json_is_small_and_the_field_sits_in_the_posterior_npz(foam):
    from ddsim.io import read_fit, read_posterior, read_tet
    from ddsim.io.results import read_fit_field
    path = foam["root"] / "fit" / "data_driven.json"
    doc = read_fit(path)
    assert os.path.getsize(path) < 50_000
    assert doc["field"]["arrays"] == "data_driven.posterior.npz"
    fld = read_fit_field(path, doc)
    n = len(read_tet(foam["root"] / "tet.vtu").tets)
    assert fld["log_E"].shape == (len(doc["field"]["examples"]), n) and fld["strain"].shape[1:] == (n, 6)
    post = read_posterior(foam["root"] / "fit" / "data_driven.posterior.npz")
    assert "field_log_E" in post and post["samples"].shape[1] == len(post["names"])
    # the region model's stage: its parameters (kappa among them by default), then one depth offset per frame
    st = next(s for s in doc["stages"] if s["stage"].startswith("region model"))
    assert "depth_stiffening_kappa" in st["theta"] and len(st["depth_offsets_m"]) == len(st["frames"])


def test_fitted_field_puts_the_inclusion_where_it_is(foam):
    """The per-element fit's mean log E is higher inside the truth's inclusion than outside, by a
    ratio in a stated band (the truth's small-strain ratio is 4; the fit smooths it with gamma and
    sees only surface markers and one force, so it is expected well below 4: measured 1.1-1.2)."""
    from ddsim.io import read_fit, read_tet
    from ddsim.io.results import read_fit_field
    path = foam["root"] / "fit" / "data_driven.json"
    mesh = read_tet(foam["root"] / "tet.vtu")
    logE = read_fit_field(path, read_fit(path))["log_E"].mean(0)
    cent = mesh.points[mesh.tets].mean(1)
    truth = truth_field(foam["world"], cent)
    rel = truth["youngs_modulus_Pa"] / truth["youngs_modulus_Pa"].min()
    inside, outside = rel > 0.5 * (1 + truth["stiffness_ratio"]), rel < 1.05
    assert inside.sum() >= 5 and outside.sum() >= 50
    ratio = float(np.exp(logE[inside].mean() - logE[outside].mean()))
    assert 1.05 < ratio < 6.0, ratio
    # over all elements, the fitted stiffness ranks with the truth's (measured: Spearman ~0.25)
    from scipy.stats import spearmanr
    rho = spearmanr(logE, truth["youngs_modulus_Pa"]).correlation
    assert rho > 0.1, rho


def test_homogeneous_linear_fit_recovers_a_linear_ish_truth(tmp_path):
    """Noise-free pokes (2 and 4 mm) of a homogeneous, non-stiffening truth: the linear baseline's
    indentation modulus E / (1 - nu^2) against the truth's. Indentation determines that
    combination; E and nu alone trade along it (nu wanders over 0.01-0.48 between fTetWild's
    meshes, E over 0.75-1.31 x the truth), so they are not checked apart. The band is wide because
    both meshes are coarse (the fitting mesh's surface edges are ~15 mm under a 30 mm disc, and the
    3,000-element world is itself stiffer than the continuum): measured 0.91-1.24 x over six
    meshes of one surface."""
    from ddsim.io import read_bundle
    from ddsim.tetrahedralize import tetrahedralize
    from ddsim.tissue import models, scene, stage
    world = {**WORLD, "truth": {"preset": "foam_pillow", "stiffening": {"alpha": 0.0},
                                "inclusion": {"stiffness_ratio": 1.0}}, "noise": QUIET}
    paths = rig(tmp_path, world, POKES[:2], [0.002, 0.004])
    bundles = [read_bundle(p) for p in paths]
    pts, tets, _ = tetrahedralize(bundles[0].rest_xyz, bundles[0].triangles, **TET)
    body = scene.body(pts, tets)
    exps = stage.build(bundles, body, stage.settings({}))
    q, _, _, prob = models.fit_homogeneous(body, exps, "linear")
    E, nu = (float(np.ravel(v)[0]) for v in prob.linear_equivalent(q))
    t = truth_field(world, np.zeros((1, 3)))
    Et, nut = float(np.ravel(t["youngs_modulus_Pa"])[0]), float(np.ravel(t["poisson_ratio"])[0])
    ratio = (E / (1 - nu ** 2)) / (Et / (1 - nut ** 2))
    assert 0.8 < ratio < 1.45, (E, nu)
