"""The specimen-level region model (ddsim.tissue.regions): region volume fractions, the split mesh,
its Jacobian against finite differences, the linearized posterior, and the `fit.tissue` config block
(defaults equal to the stage's, a wrong key named). Box meshes only: fast."""
import copy
from pathlib import Path

import numpy as np
import pytest
import yaml

from ddsim.tissue import fem, linear, regions, stage

CONFIG = Path(__file__).resolve().parent.parent / "config" / "config.yaml"


@pytest.fixture(scope="module")
def box(box_pokes):
    return box_pokes((2e-3, 3e-3))


def test_fractions_measure_the_region_and_the_split_keeps_the_volume():
    X, T = fem.box_mesh((0.1, 0.1, 0.1), (6, 6, 6))
    regs = regions.check_regions({"ball": {"center": [0.05, 0.05, 0.05], "radius": 0.03},
                                  "flat": {"center": [0.05, 0.05, 0.0], "radii": [0.04, 0.04, 0.01]}})
    f = regions.fractions(X, T, regs)
    vol = fem.tet_mesh(X, T).vol
    assert np.isclose(f[0] @ vol, 4 / 3 * np.pi * 0.03 ** 3, rtol=0.1)
    assert np.isclose(f[1] @ vol, 0.5 * 4 / 3 * np.pi * 0.04 * 0.04 * 0.01, rtol=0.2)      # half inside the box
    Xs, Ts = fem.subdivide(X, T)
    ms = fem.tet_mesh(Xs, Ts)
    assert len(Ts) == 8 * len(T) and np.isclose(ms.vol.sum(), vol.sum())
    # child j of element e is j n + e: it lies inside its parent
    c = ms.X[ms.tets].mean(1).reshape(8, len(T), 3)
    assert np.allclose(c.mean(0), X[T].mean(1))


@pytest.mark.parametrize("bad, key", [({"a": {"center": [0, 0, 0]}}, "regions.a"),
                                      ({"a": {"center": [0, 0, 0], "radius": 1, "colour": 2}}, "regions.a.colour"),
                                      ({"a": {"center": [0, 0], "radius": 1}}, "regions.a")])
def test_bad_regions_name_their_key(bad, key):
    with pytest.raises(ValueError, match=rf"fit\.tissue\.{key}"):
        regions.check_regions(bad)


@pytest.mark.parametrize("stiffening", [False, True])
def test_region_jacobian_matches_finite_differences(box, stiffening):
    body, exp = box
    cent = body.X[body.mesh.tets].mean(1)
    frac = (np.linalg.norm(cent - [0.03, 0.03, 0.015], axis=1) < 0.012)[None].astype(float)
    frames = [(exp, fr) for fr in exp.frames]
    # (log E_rest, log ratio, logit 2nu, [kappa,] the two frames' depth offsets (m))
    th = np.array([np.log(2e4), np.log(3.0), 0.3] + ([1.5] if stiffening else []) + [1e-4, -5e-5])
    p = len(th) - 2
    r, J, rows, act = regions.evaluate(body, frames, frac, th, stiffening=stiffening)
    assert J.shape == (len(r), len(th)) and rows.sum() == 2
    for j in range(len(th)):
        h = 1e-6 if j < p else 1e-6 * 1e-3
        d = np.zeros(len(th))
        d[j] = h
        rp = regions.evaluate(body, frames, frac, th + d, active=act, jacobian=False, stiffening=stiffening)[0]
        rm = regions.evaluate(body, frames, frac, th - d, active=act, jacobian=False, stiffening=stiffening)[0]
        assert np.allclose((rp - rm) / (2 * h), J[:, j], rtol=1e-4, atol=1e-6 * np.abs(J).max())


def test_region_fit_recovers_its_own_model_and_the_posterior_is_calibrated(box):
    """Data from the region model itself on the same mesh, noise at the stated level (and the disc's
    depth off by it): the fit
    returns the parameters and the emcee intervals have the width of the noise (a check of the
    sampler and the likelihood, not of truth recovery: see tests/test_tissue_data.py)."""
    body, exp = box
    cent = body.X[body.mesh.tets].mean(1)
    frac = (np.linalg.norm(cent - [0.03, 0.03, 0.015], axis=1) < 0.012)[None].astype(float)
    true = np.array([np.log(2e4), np.log(4.0), 0.3])
    rng = np.random.default_rng(5)
    frames = []
    E, _ = regions.modulus(true, frac)
    for fr in exp.frames:
        # the recorded disc is off its true depth by the position noise, as the rig's shaft markers make it
        sol = linear.forward(body, exp, regions.shifted(fr, exp.sigma_x * rng.normal()), E, 0.5 / (1 + np.exp(-true[2])))
        f = copy.copy(fr)
        f.obs = exp.predict(sol.u) + rng.normal(0, exp.sigma_x, fr.obs.shape)
        f.force = sol.force * (1 + exp.force_rel * rng.normal(size=1))
        frames.append((exp, f))
    rf, chain, lp, acc, qs, names = regions.region_posterior(body, frames, frac, ["lump"], np.array([np.log(1e4), 0.0]),
                                                             0, 16, 300, 100)
    assert names == ["log_E_rest", "log_ratio_lump", "logit_2nu", "depth_offset_m_0", "depth_offset_m_1",
                     "log_noise_scale_markers", "log_noise_scale_force"]
    assert abs(rf.theta[0] - true[0]) < 0.05 and 0.2 < acc < 0.8
    lo, hi = np.percentile(qs["E_rest"], [5, 95])
    assert lo < 2e4 < hi and hi / lo < 1.5
    assert np.isclose(np.exp(np.median(chain[:, -2])), 1.0, atol=0.2)        # the marker noise scale


def test_linearized_posterior_discretization_term():
    """delta moves the residual to the split mesh's, c ~ N(0, 1) scales it, and per frame the force
    residual's variance grows by delta_f^2."""
    J = np.array([[1.0], [1.0], [2.0]])
    rf = regions.RegionFit(np.zeros(1), np.zeros(3), J, np.array([False, False, True]), 1, delta=np.array([0.0, 0.0, 2.0]))
    lo, hi = np.array([-10.0]), np.array([10.0])
    shared = regions.LinearizedPosterior(rf, lo, hi, per_frame=False)
    assert shared.use_c and shared.ndim == 4
    # at theta = 0, c = -1 cancels delta: the force residual vanishes
    assert shared(np.array([0.0, -1.0, 0.0, 0.0])) > shared(np.zeros(4))
    assert shared(np.array([11.0, 0.0, 0.0, 0.0])) == -np.inf
    assert shared(np.array([0.0, 0.0, 0.0, -0.5])) == -np.inf          # force scale below the stated noise
    both = regions.LinearizedPosterior(rf, lo, hi)
    # c = 0, theta = 0: the force residual 0 + delta = 2 with variance 1 + 2^2
    assert np.isclose(both(np.zeros(4)), -0.5 * (4 / 5 + np.log(5)))


def test_fit_tissue_config_block():
    from ddsim.config import ConfigError, load_config
    raw = yaml.safe_load(CONFIG.read_text())
    got = load_config(copy.deepcopy(raw))["fit"]["tissue"]
    want = {k: v for k, v in stage.DEFAULTS.items() if k not in ("regions", "posterior")}
    assert got == want
    for bad, msg in [({"gamma_gird": [1.0]}, r"fit\.tissue: .*'gamma_gird' was unexpected"),
                     ({"regions": {"lump": {"center": [0, 0, 0]}}}, r"fit\.tissue\.regions\.lump: needs exactly one of"),
                     ({"posterior": {"walker": 3}}, r"fit\.tissue\.posterior: .*'walker'"),
                     ({"cv_folds": 1}, r"fit\.tissue\.cv_folds: 1 is less than the minimum of 2")]:
        r = copy.deepcopy(raw)
        r["fit"]["tissue"] = bad
        with pytest.raises(ConfigError, match=msg):
            load_config(r)
    with pytest.raises(ValueError, match=r"fit\.tissue\.gama: unknown key"):
        stage.settings({"tissue": {"gama": 1}})


def test_region_intervals_cover_the_truth_on_virtual_rig_data(tmp_path):
    """Coverage on small specimens: three seeded virtual-rig pillows (the rig's own 3,000-element mesh,
    finer than the ~1,000-tet fit; the foam truth with stiffening and its inclusion of ratio 4, sensor
    noise), three 30 mm pokes to 2, 4 and 6 mm each, the inclusion's ellipsoid as the user's region,
    the stage's defaults (the region model on the three frames, with its stiffening-with-depth term).
    The truth in the model's terms is the truth's small-strain E averaged over the region and over
    the rest (regions.truth_average). Three seeds cannot measure a 90 % coverage, so this guards
    against the old failures - the field-based ratio interval never held the truth, and E_rest's
    interval held it on 2-5 of 20 bench datasets when the stiffening between frames was read as
    linear - with bounds that hold at the bench's rates (bench/bench_tissue.py --coverage 20, the
    real count; docs/tissue.md): at least 2 of the 6 ratio and E_lump intervals hold the truth
    (seen 4), E_rest's at least 2 of 3 (seen 3) with its geometric centre within 0.8-1.25 x the
    truth (seen 0.95-1.06) and hi/lo below 2.5 (seen 1.9-2.0); the ratio's interval must say
    something (within a factor 30; seen 2.8-7.2)."""
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
    from bench_tissue import coverage_dataset
    hits, widths, rest = {}, [], []
    for seed in (1, 2, 3):
        out, info = coverage_dataset(seed, str(tmp_path / f"s{seed}"), world_elements=3000, tet_elements=900,
                                     posterior=(16, 300, 100))
        print(seed, info["elements"], {k: (np.round(ci, 3).tolist(), round(t, 3)) for k, (ci, _, _, t) in out.items()})
        for k, (ci, _, _, truth) in out.items():
            hits[k] = hits.get(k, 0) + int(ci[0] <= truth <= ci[1])
        widths.append(out["ratio_lump_to_rest"][0][1] / out["ratio_lump_to_rest"][0][0])
        ci, _, _, truth = out["E_rest"]
        rest.append((ci[0] / truth, ci[1] / truth))
    assert hits["ratio_lump_to_rest"] + hits["E_lump"] >= 2, hits
    assert hits["E_rest"] >= 2, hits
    assert max(widths) < 30, widths
    assert all(0.8 < np.sqrt(lo * hi) < 1.25 and hi / lo < 2.5 for lo, hi in rest), rest
