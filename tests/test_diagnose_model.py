"""The diagnosis' extended models: energies and sensitivities by finite differences, the friction state,
the score statistic's null distribution, and the diagnosis json format."""
import json

import numpy as np
import pytest

from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import build_model
from ddsim.diagnose.fitting import Evaluation, outlier_frames, score_statistic
from ddsim.diagnose.model import Extended, baseline_spec, patch_field, play, scaled_model
from ddsim.io.bundle_io import FormatError
from ddsim.io.diagnosis import read_diagnosis, write_diagnosis


def _model(base="stvk"):
    mesh = grid_mesh(0.05, 0.05, 5, 5)
    if base == "wang":                    # the diagnosis' table baseline, on its own grid
        spec = baseline_spec("wang")
        return build_model("wang", mesh, 0.0, spec.curves, spec.values)
    return build_model("stvk", mesh, 0.0)


# the effect terms on each baseline family (no coupling term on the tables: C_uv is one of them)
TERMS = [("stvk", t) for t in ("friction", "viscosity", "poisson", "patch")] + \
        [("wang", t) for t in ("friction", "viscosity", "patch")]


def _x(model, rng, amp=2e-3):
    x = np.column_stack([model.mesh.uv, np.zeros(model.mesh.n_vertices)])
    x[:, 0] *= 1.05
    return x + amp * rng.standard_normal(x.shape)


def _prev(ext, x):
    return ext.strain_snapshot(x)


def _stick(ext, rng):
    """Friction states inside (-1, 1), some of them on the slip limits."""
    return {k: np.clip(rng.uniform(-1.3, 1.3, len(v)), -1, 1) for k, v in ext.strain_snapshot(
        np.column_stack([ext.m.mesh.uv, np.zeros(ext.m.mesh.n_vertices)])).items()}


@pytest.mark.parametrize("base,term", TERMS)
def test_extended_energy_gradient_and_hessian_match_finite_differences(base, term):
    rng = np.random.default_rng(1)
    m = _model(base)
    spec = baseline_spec(base)
    kw = {"friction": {"friction": 3.0}, "viscosity": {"viscosity": 50.0}, "poisson": {"poisson": 40.0},
          "patch": {"patch": {"amp": 1.5, "center": np.array([0.02, 0.03]), "radius": 0.015}}}[term]
    spec = spec.copy(**kw)
    x = _x(m, rng)
    base = scaled_model(m, spec)
    ext0 = Extended(base, spec)
    ext = Extended(base, spec, dt=0.5, prev=_prev(ext0, x + 1e-3 * rng.standard_normal(x.shape)), stick=_stick(ext0, rng))
    E, g, H = ext.energy(x)
    d = rng.standard_normal(x.shape)
    h = 1e-7
    Ep, gp, _ = ext.energy(x + h * d)
    Em, gm, _ = ext.energy(x - h * d)
    assert abs((Ep - Em) / (2 * h) - g @ d.ravel()) <= 1e-6 * max(1.0, abs(g @ d.ravel()))
    fd = (gp - gm) / (2 * h)
    assert np.linalg.norm(fd - H @ d.ravel()) <= 1e-5 * max(1.0, np.linalg.norm(fd))


def test_friction_and_viscosity_assembled_with_the_model_equal_the_separate_sum():
    """The fused path (the densities added to the St.VK terms' stresses) gives the separately
    assembled energy, gradient and Hessian of the same terms."""
    class Opaque:                   # not a ClothModel: Extended assembles the terms on their own
        def __init__(self, m):
            self._m = m

        def __getattr__(self, k):
            return getattr(self._m, k)

    rng = np.random.default_rng(3)
    m = _model("stvk")
    spec = baseline_spec("stvk").copy(friction=3.0, viscosity=50.0)
    x = _x(m, rng)
    sm = scaled_model(m, spec)
    prev = _prev(Extended(sm, spec), x + 1e-3 * rng.standard_normal(x.shape))
    stick = _stick(Extended(sm, spec), rng)
    fused = Extended(sm, spec, dt=0.5, prev=prev, stick=stick).energy(x)
    apart = Extended(Opaque(sm), spec, dt=0.5, prev=prev, stick=stick).energy(x)
    assert fused[0] == pytest.approx(apart[0], rel=1e-12)
    assert np.allclose(fused[1], apart[1], rtol=1e-10, atol=1e-12 * np.abs(apart[1]).max())
    assert abs(fused[2] - apart[2]).max() <= 1e-10 * abs(apart[2]).max()


@pytest.mark.parametrize("base,term", TERMS + [("stvk", "friction_strain"), ("wang", "friction_strain")])
def test_effect_columns_are_the_parameter_derivative_of_the_gradient(base, term):
    rng = np.random.default_rng(2)
    m = _model(base)
    x = _x(m, rng)
    prev_x = x + 1e-3 * rng.standard_normal(x.shape)

    def grad(v):
        kw = {"friction": {"friction": v}, "friction_strain": {"friction": 2.0, "friction_strain": 1e-3 * np.exp(v)},
              "viscosity": {"viscosity": v}, "poisson": {"poisson": v},
              "patch": {"patch": {"amp": v, "center": np.array([0.025, 0.02]), "radius": 0.02}}}[term]
        spec = baseline_spec(base).copy(**kw)
        sm = scaled_model(m, spec)
        ext0 = Extended(sm, spec)
        ext = Extended(sm, spec, dt=0.25, prev=ext0.strain_snapshot(prev_x), stick=_stick(ext0, np.random.default_rng(5)))
        return ext, ext.energy(x, hessian=False)[1]

    v, h = 0.8, 1e-5
    ext, _ = grad(v)
    col = ext.effect_columns(x)[term]
    fd = (grad(v + h)[1] - grad(v - h)[1]) / (2 * h)
    assert np.linalg.norm(col - fd) <= 1e-6 * max(1.0, np.linalg.norm(fd))


@pytest.mark.parametrize("base", ["stvk", "wang"])
def test_neutral_extensions_leave_the_baseline_energy_unchanged(base):
    rng = np.random.default_rng(3)
    m = _model(base)
    x = _x(m, rng)
    spec = baseline_spec(base)
    E0, g0, _ = Extended(scaled_model(m, spec), spec).energy(x)
    ext = spec.copy(friction=0.0, viscosity=0.0, poisson=0.0 if base == "stvk" else None,
                    patch={"amp": 0.0, "center": np.array([0.02, 0.02]), "radius": 0.01})
    e0 = Extended(m, ext)
    E1, g1, _ = Extended(scaled_model(m, ext), ext, dt=1.0, prev=e0.strain_snapshot(x), stick=_stick(e0, rng)).energy(x)
    assert E1 == pytest.approx(E0, rel=1e-12) and np.allclose(g1, g0, rtol=1e-12, atol=1e-15)


def test_friction_state_is_a_play_operator_of_the_strain():
    """Jenkins return mapping: it sticks over 2 e_s after a reversal, saturates at +-1 while the
    strain keeps going, holds where the strain holds, and reloading from -1 reaches +1 after 2 e_s."""
    es = 1e-3
    path = np.concatenate([np.linspace(0, 0.01, 21), np.linspace(0.01, 0, 21)[1:], np.linspace(0, 0.01, 21)[1:]])
    u, out = np.zeros(1), []
    for a, b in zip(path[:-1], path[1:]):
        u, el = play(u, np.array([b - a]), es)
        out.append(float(u[0]))
    out = np.array(out)
    assert np.all(np.abs(out) <= 1) and out[19] == 1.0 and out[39] == -1.0 and out[-1] == 1.0
    assert out[20] == pytest.approx(1 - 0.5e-3 / es)              # one step back: elastic, stuck
    held, el = play(np.array([0.3]), np.array([0.0]), es)
    assert held[0] == 0.3 and el[0]
    assert out[42] == pytest.approx(0.5) and out[43] == 1.0              # -1 -> 1 over 2 e_s = 4 steps


def test_gradient_columns_equal_the_reweighted_models_gradients():
    """The patch scan's columns from one stress evaluation: each equals the energy gradient of the
    model reweighted by its disc."""
    rng = np.random.default_rng(6)
    m = _model("stvk")
    x = _x(m, rng)
    discs = [((0.01, 0.02), 0.015), ((0.03, 0.03), 0.02), ((0.05, 0.0), 0.01)]
    G = m.gradient_columns(x, lambda uv: np.column_stack([patch_field(uv, c, r) for c, r in discs]))
    for j, (c, r) in enumerate(discs):
        ref = m.reweighted(lambda uv: patch_field(uv, c, r)).energy(x, hessian=False)[1]
        assert np.allclose(G[:, j], ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())


def test_patch_field_is_one_inside_zero_outside():
    uv = np.array([[0.05, 0.05], [0.05, 0.058], [0.05, 0.09]])
    b = patch_field(uv, [0.05, 0.05], 0.01)
    assert b[0] > 0.99 and 0.4 < b[1] < 1 and b[2] < 1e-6


def test_score_statistic_is_chi2_under_the_null():
    """The score test of columns unrelated to the residuals: mean ~ dof, rejection rate ~ alpha."""
    rng = np.random.default_rng(4)
    stats_, n = [], 400
    for _ in range(300):
        Jb = rng.standard_normal((n, 3))
        Jx = rng.standard_normal((n, 2))
        r = rng.standard_normal(n) * 0.7
        r -= Jb @ np.linalg.lstsq(Jb, r, rcond=None)[0]        # residual at the baseline's optimum
        ev = Evaluation(r, np.hstack([Jb, Jx]), {}, {}, [])
        lm, k, _ = score_statistic(ev, [3, 4], 3)
        assert k == 2
        stats_.append(lm)
    stats_ = np.asarray(stats_)
    assert 1.6 < stats_.mean() < 2.4
    assert np.mean(stats_ > 9.21) < 0.04                       # chi2(2) 99% quantile


def test_score_statistic_detects_a_real_direction():
    rng = np.random.default_rng(5)
    n = 400
    Jb, Jx = rng.standard_normal((n, 2)), rng.standard_normal((n, 1))
    r = 0.3 * Jx[:, 0] + rng.standard_normal(n)
    r -= Jb @ np.linalg.lstsq(Jb, r, rcond=None)[0]
    lm, _, _ = score_statistic(Evaluation(r, np.hstack([Jb, Jx]), {}, {}, []), [2], 2)
    assert lm > 20


def test_outlier_frames_flags_a_glitch_frame_only():
    rng = np.random.default_rng(6)
    z = np.abs(rng.standard_normal((10, 30)))
    z[4] *= 40
    obs = np.ones_like(z, bool)
    assert np.flatnonzero(outlier_frames(z, obs)).tolist() == [4]
    assert not outlier_frames(np.abs(rng.standard_normal((10, 30))), obs).any()


def _doc(**kw):
    f = {"cause": "heterogeneity", "evidence": {"statistic": 50.0, "dof": 1, "p_value": 1e-9, "threshold_p": 1e-3,
                                                "z": 5.0},
         "extended_model": {"adds": "patch", "parameters": {}}, "heldout_error_before": {"mm": 1.0},
         "heldout_error_after": {"mm": 0.5}, "gain": 0.5,
         "location": {"center_m": [0.05, 0.04], "radius_m": 0.02}}
    doc = {"specimen": "s", "baseline": {"model": "stvk", "covers": [], "parameters": {}}, "findings": [f],
           "result": ["heterogeneity"], "final_model": {"extends": ["heterogeneity"], "parameters": {}},
           "robust": {"loss": "huber", "n_downweighted": 0}, "heldout_error_mm": {"baseline": 1.0, "final": 0.5}}
    doc.update(kw)
    return doc


def test_diagnosis_json_round_trip(tmp_path):
    write_diagnosis(tmp_path / "d.json", _doc())
    assert read_diagnosis(tmp_path / "d.json")["findings"][0]["location"]["center_m"] == [0.05, 0.04]


@pytest.mark.parametrize("change, field", [
    ({"result": "none"}, "result"),
    ({"findings": [{"cause": "glitch"}]}, "findings"),
])
def test_bad_diagnosis_names_the_field(tmp_path, change, field):
    with pytest.raises(FormatError) as err:
        write_diagnosis(tmp_path / "d.json", _doc(**change))
    assert field in str(err.value)
    assert not (tmp_path / "d.json").exists()


def test_heterogeneity_without_location_is_rejected(tmp_path):
    doc = _doc()
    del doc["findings"][0]["location"]
    (tmp_path / "d.json").write_text(json.dumps({"format": "ddsim.diagnosis", "version": 1, **doc}))
    with pytest.raises(FormatError, match="location"):
        read_diagnosis(tmp_path / "d.json")


@pytest.fixture(scope="module")
def stretch_bundle(tmp_path_factory):
    """A small virtual stretch test (world finer than the fit)."""
    from ddsim.io import read_bundle
    from rig.virtual import capture
    out = tmp_path_factory.mktemp("stretch") / "stretch_warp"
    world = {"truth": {"synthetic": "stvk_isotropic"}, "divisions": 8, "seed": 4,
             "noise": {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005},
             "protocol": {"max_force_N": 1.0, "cycles": 1, "frames_per_ramp": 3}, "effects": []}
    capture({"name": "s", "kind": "cloth", "world": world,
             "experiment": {"name": "stretch_warp", "type": "stretch", "direction": "warp", "role": "fit"}},
            out, progress=False)
    return read_bundle(out)


@pytest.fixture(scope="module")
def stretch_data(stretch_bundle):
    """Its diagnosis experiment on the St.VK baseline."""
    from ddsim import diagnose as D
    data, _ = D.prepare([stretch_bundle], D.settings({"divisions": 4}))
    return data


@pytest.fixture(scope="module")
def stretch_data_wang(stretch_bundle):
    """Its diagnosis experiment on the Wang table baseline."""
    from ddsim import diagnose as D
    opts = D.settings({"divisions": 4, "baseline": {"model": "wang"}})
    data, _ = D.prepare([stretch_bundle], opts)
    return data, D.initial_spec(opts)


@pytest.mark.parametrize("extra", [{}, {"friction": 0.5}, {"friction": 0.5, "friction_strain": 5e-3}, {"viscosity": 20.0},
                                   {"poisson": 30.0},
                                   {"poisson": -30.0, "ties": {"bend_weft": "bend_warp"}},   # untied stretch
                                   {"time_offset": 0.3}, {"bias": {"pull": 0.02}},
                                   {"patch": {"amp": 0.5, "center": np.array([0.05, 0.05]), "radius": 0.02}}])
def test_simulated_observations_jacobian_matches_finite_differences(stretch_data, extra):
    """dx/dtheta = -H^-1 (dg/dtheta + dg/dx_prev dx_prev/dtheta) (and the force columns of the
    load-cell terms) against central differences of the simulated observations."""
    e = stretch_data.exps[0]
    spec = baseline_spec("stvk").copy(**extra)
    spec.values["stretch_warp"] = np.array([150.0])
    _jacobian_matches_fd(e, stretch_data.streams[e.name], spec,
                         lambda i, q: 1e-4 * max(1.0, abs(q[i])) if i >= 5 or extra.get("time_offset") else 1e-4)


@pytest.mark.parametrize("extra", [{}, {"friction": 0.5}, {"viscosity": 20.0},
                                   {"patch": {"amp": 0.5, "center": np.array([0.05, 0.05]), "radius": 0.02}}])
def test_wang_baseline_observations_jacobian_matches_finite_differences(stretch_data_wang, extra):
    """The same sensitivities with the Wang tables as the baseline (log table entries)."""
    data, spec = stretch_data_wang
    e = data.exps[0]
    spec = spec.copy(**extra)
    spec.values["C_uu"] = np.array([60.0, 90.0] + [80.0] * (len(spec.values["C_uu"]) - 2))
    names = spec.names()
    _jacobian_matches_fd(e, data.streams[e.name], spec,
                         lambda i, q: 1e-4 if names[i].startswith("log") else 1e-4 * max(1.0, abs(q[i])))


def _jacobian_matches_fd(e, st, spec, step, rel_tol=2e-3):
    """Every nonzero column of the simulated observations' Jacobian against central differences
    with step step(i, q) in packed parameter i."""
    from ddsim.diagnose.model import simulate
    q = spec.pack()
    cache = {}
    sim = simulate(e, st, spec, cache, jacobian=True, tol=1e-11)
    for i in range(len(q)):
        if np.abs(sim.J[..., i]).max() < 1e-12:
            continue
        h = step(i, q)
        qp, qm = q.copy(), q.copy()
        qp[i] += h
        qm[i] -= h
        fp = simulate(e, st, spec.unpack(qp), dict(cache), jacobian=False, tol=1e-11).pred
        fm = simulate(e, st, spec.unpack(qm), dict(cache), jacobian=False, tol=1e-11).pred
        fd = (fp - fm) / (2 * h)
        err = np.nanmax(np.abs(fd - sim.J[..., i]))
        assert err <= rel_tol * np.nanmax(np.abs(fd)) + 1e-7, (spec.names()[i], err, np.nanmax(np.abs(fd)))


def test_poisson_is_fitted_as_a_ratio_of_the_zero_strain_stiffnesses():
    """k = rho sqrt(k_uu(0) k_vv(0)): pack gives rho, unpack keeps rho with the new curves (k in N/m in
    the spec and the json), and the fit's bounds keep |rho| below 1 (energy positive definite)."""
    from ddsim.diagnose.fitting import _bounds
    from ddsim.diagnose.model import POISSON_RATIO_MAX, poisson_scale
    spec = baseline_spec("stvk", isotropic=False).copy(poisson=30.0)
    spec.values["stretch_warp"], spec.values["stretch_weft"] = np.array([150.0]), np.array([200.0])
    names, q = spec.names(), spec.pack()
    i, iw = names.index("poisson ratio"), names.index("log stretch_warp[0]")
    assert poisson_scale(spec)[0] == pytest.approx(np.sqrt(150.0 * 200.0))
    assert q[i] == pytest.approx(30.0 / np.sqrt(150.0 * 200.0))
    q[iw] += np.log(4.0)                                   # warp x 4: the scale, and k, x 2
    assert spec.unpack(q).poisson == pytest.approx(60.0)
    assert spec.unpack(spec.pack()).poisson == pytest.approx(30.0)
    d = spec.to_json()
    assert d["poisson"] == pytest.approx(30.0) and d["poisson_ratio"] == pytest.approx(30.0 / np.sqrt(3e4))
    lo, hi = _bounds(spec)
    assert -lo[i] == hi[i] == POISSON_RATIO_MAX < 1.0


def test_a_solve_over_its_hessian_budget_fails_at_once(stretch_data):
    """A trial model's frame solve stops at its budget of Hessian assemblies (NewtonBudget, a
    SolveError), not after the full Newton iteration count."""
    from ddsim.diagnose.model import NewtonBudget, safe_simulate, simulate
    e = stretch_data.exps[0]
    st = stretch_data.streams[e.name]
    spec = baseline_spec("stvk").copy(poisson=20.0)
    spec.values["stretch_warp"] = np.array([150.0])
    assert not isinstance(safe_simulate(e, st, spec, {}, jacobian=False), Exception)
    with pytest.raises(NewtonBudget):
        simulate(e, st, spec, {}, jacobian=False, budget=1)
    assert isinstance(safe_simulate(e, st, spec, {}, jacobian=False, budget=1), NewtonBudget)


def test_untying_after_a_knot_keeps_curves_and_values_consistent(stretch_data):
    """anisotropy after strain_stiffening: the untied weft curve takes the master's knots."""
    from ddsim.diagnose.candidates import extend
    from ddsim.diagnose.fitting import evaluate
    spec = baseline_spec("stvk")
    spec.values["stretch_warp"] = np.array([150.0])
    ev = evaluate(stretch_data, spec, stretch_data.masks(), jacobian=False)
    stiff = extend("strain_stiffening", spec, stretch_data, ev)
    aniso = extend("anisotropy", stiff, stretch_data, ev)
    assert aniso.curves["stretch_weft"].n == len(aniso.values["stretch_weft"]) == 3      # 0, level/2, level
    assert evaluate(stretch_data, aniso, stretch_data.masks(), jacobian=True) is not None


def test_a_round_whose_model_does_not_simulate_stops_with_its_reason(stretch_data, monkeypatch):
    """A current model that fails a cold-start static solve (seen on 10-division bend fits) ends the
    screening with the reason in the round, instead of a crash in the candidates' strain levels."""
    import ddsim.diagnose as D
    monkeypatch.setattr(D, "evaluate", lambda *a, **k: None)
    opts = D.settings({"divisions": 4})
    ctx = (stretch_data, opts, None, None, np.random.default_rng(0), 1)
    rows, results, stopped = D.run_round(ctx, baseline_spec("stvk"), None, set())
    assert rows == [] and results == [] and "does not simulate" in stopped
    from ddsim.diagnose.report import markdown
    doc = {"specimen": "s", "baseline": {"model": "stvk", "options": {}, "covers": []}, "experiments": ["stretch_warp"],
           "folds": 3, "heldout_error_mm": {"baseline": 1.0, "final": 1.0}, "findings": [],
           "rounds": [{"round": 1, "candidates": rows, "alpha": 0.01, "stopped": stopped}],
           "robust": {"threshold_sigma": 3.0, "n_downweighted": 0}}
    assert "Not screened: the current model does not simulate" in markdown(doc, [])


@pytest.mark.parametrize("extra", [{}, {"friction": 0.5}])
def test_screening_on_the_union_of_the_extensions_equals_one_simulation_each(stretch_data, extra):
    """The candidates that only add parameters, screened on one simulation of their union, get the
    statistics and dof that one simulation of each gives (also with a friction already fitted:
    its history columns see the other terms at zero)."""
    import ddsim.diagnose as D
    from ddsim.diagnose.candidates import union
    from ddsim.diagnose.fitting import evaluate
    opts = D.settings({"divisions": 4})
    spec = baseline_spec("stvk").copy(**extra)
    spec.values["stretch_warp"] = np.array([150.0])
    ev = evaluate(stretch_data, spec, stretch_data.masks())
    w = {e.name: np.ones(e.weight.shape) for e in stretch_data.exps}
    one, _ = D.screen(stretch_data, spec, ev, w, opts, set(), joint=False)
    joint, exts = D.screen(stretch_data, spec, ev, w, opts, set(), joint=True)
    _, added = union(spec, exts)
    assert len(added) >= 4 and "strain_stiffening" not in added          # a knot changes a current curve
    assert [r["cause"] for r in one] == [r["cause"] for r in joint]
    for a, b in zip(one, joint):
        assert a["dof"] == b["dof"] and a["statistic"] == pytest.approx(b["statistic"], rel=1e-6, abs=1e-8), a["cause"]
