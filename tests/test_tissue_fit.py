"""Tissue fitting numerics: adjoint Jacobians against finite differences, and the data-driven
simulation reproducing its own examples (secant consistency). Fits to the virtual tissue rig's
data are still to come (see docs/tissue.md)."""
import numpy as np
import pytest

from ddsim import sparse
from ddsim.tissue import linear, models, nonlinear as nl


@pytest.fixture(scope="module")
def pillow(box_pokes):
    return box_pokes((3e-3, 2e-3))


def test_linear_jacobian_matches_finite_differences(pillow):
    body, exp = pillow
    n = body.mesh.n_elements
    rng = np.random.default_rng(0)
    q = linear.q_of(np.exp(rng.normal(np.log(2e4), 0.3, n)), rng.uniform(0.2, 0.45, n), n)
    E, nu = linear.params(q, n)
    fr = exp.frames[0]
    sol = linear.forward(body, exp, fr, E, nu)
    assert len(sol.active[0]) > 0 and sol.force[0] > 0
    J = linear.jacobian(body, exp, fr, sol, E, nu)
    Jh = linear.jacobian(body, exp, fr, sol, E, nu, homogeneous=True)
    assert np.allclose(Jh, np.stack([J[:, :n].sum(1), J[:, n:].sum(1)], axis=1))
    h = 1e-6
    for j in rng.choice(2 * n, 6, replace=False):
        d = np.zeros(2 * n)
        d[j] = h
        rp = linear.residual(exp, fr, linear.forward(body, exp, fr, *linear.params(q + d, n), active=sol.active))
        rm = linear.residual(exp, fr, linear.forward(body, exp, fr, *linear.params(q - d, n), active=sol.active))
        assert np.allclose((rp - rm) / (2 * h), J[:, j], rtol=1e-4, atol=1e-6 * np.abs(J).max())


def test_neohookean_jacobian_matches_finite_differences(pillow):
    body, exp = pillow
    fr = exp.frames[0]
    q = np.log([8e3, 2.5e4])
    act = linear.forward(body, exp, fr, 2e4, 0.3).active
    sol = nl.solve_neohookean(body, exp, fr, *np.exp(q), act, n_steps=2)
    J = nl.neohookean_jacobian(body, exp, fr, sol, *np.exp(q), act)
    h = 1e-5
    for j in range(2):
        d = np.zeros(2)
        d[j] = h
        rp = linear.residual(exp, fr, nl.solve_neohookean(body, exp, fr, *np.exp(q + d), act, n_steps=2, u0=sol.u))
        rm = linear.residual(exp, fr, nl.solve_neohookean(body, exp, fr, *np.exp(q - d), act, n_steps=2, u0=sol.u))
        assert np.allclose((rp - rm) / (2 * h), J[:, j], rtol=1e-3, atol=1e-5 * np.abs(J).max())


def test_data_driven_reproduces_its_examples(pillow):
    """At an example's own loading and state the interpolated materials give back the example."""
    body, exp = pillow
    n = body.mesh.n_elements
    rng = np.random.default_rng(1)
    # two examples with different (arbitrary) fields: the property holds whatever was fitted
    qs = [linear.q_of(np.exp(rng.normal(np.log(2e4), 0.2, n)), 0.35, n) for _ in exp.frames]
    sols = [linear.forward(body, exp, fr, *linear.params(q, n)) for fr, q in zip(exp.frames, qs)]
    strains = np.array([body.mesh.strain(s.u) for s in sols])
    model = models.build_rbf(strains, qs, n, merge_radius=0.0)
    for fr, s in zip(exp.frames, sols):
        # the example's state is a fixed point of K(p(eps(u))) u = F (arbitrary fields can have
        # others, so the iteration starts there)
        out = nl.solve_data_driven(body, exp, fr, model, s.active, n_steps=1, max_iter=50, tol=1e-7, u0=s.u)
        assert out.extra["converged"]
        assert np.abs(out.u - s.u).max() < 1e-3 * np.abs(s.u).max()
        assert np.isclose(out.force[0], s.force[0], rtol=1e-3)
        # reusing the linear solve's reduction and ordering changes nothing but the cost
        again = nl.solve_data_driven(body, exp, fr, model, s.active, n_steps=1, max_iter=50, tol=1e-7, u0=s.u,
                                     linear=s)
        assert again.iterations == out.iterations
        assert np.abs(again.u - out.u).max() <= 1e-9 * np.abs(out.u).max()


def test_fit_field_inline_or_in_the_npz(tmp_path):
    """The data-driven samples are read from the posterior npz the fit json names, or inline (older
    files); a missing array or a wrong shape names the file and the field."""
    from ddsim.io import FormatError, write_fit, write_posterior
    from ddsim.io.results import read_fit_field
    rng = np.random.default_rng(3)
    M, n = 3, 11
    arr = {"field_log_E": rng.normal(10, 0.1, (M, n)), "field_logit_2nu": rng.normal(0, 0.1, (M, n)),
           "field_strain": rng.normal(0, 0.01, (M, n, 6))}
    doc = {"specimen": "pillow", "model": "data_driven", "fit_seconds": 1.0, "stages": [], "errors": {},
           "parameters": {"E_median": {"measure": "constant", "knots": [0.0], "values": [2e4], "units": "Pa"}},
           "reference": {},
           "field": {"elements": n, "merge_radius": 2e-3, "arrays": "data_driven.posterior.npz",
                     "examples": [{"experiment": "poke_01", "frame": f} for f in range(1, M + 1)]}}
    write_posterior(tmp_path / "data_driven.posterior.npz", rng.normal(size=(5, 2)), ["a", "b"], np.zeros(5), **arr)
    write_fit(tmp_path / "data_driven.json", doc)
    got = read_fit_field(tmp_path / "data_driven.json", doc)
    assert np.array_equal(got["strain"], arr["field_strain"]) and np.array_equal(got["log_E"], arr["field_log_E"])
    assert "resolution" not in got          # a fit from before the sample selection: every sample is used
    H = rng.uniform(0, 0.2, (M, n))
    write_posterior(tmp_path / "res.npz", rng.normal(size=(5, 2)), ["a", "b"], np.zeros(5), **arr, field_resolution=H)
    with_res = {**doc, "field": {**doc["field"], "arrays": "res.npz", "min_resolution": 0.2, "reference_q": [10.0, 0.5]}}
    write_fit(tmp_path / "with_res.json", with_res)
    assert np.array_equal(read_fit_field(tmp_path / "with_res.json", with_res)["resolution"], H)
    write_posterior(tmp_path / "res_short.npz", rng.normal(size=(5, 2)), ["a", "b"], np.zeros(5), **arr,
                    field_resolution=H[:, :4])
    with pytest.raises(FormatError, match="field_resolution"):
        read_fit_field(tmp_path / "with_res.json", {**with_res, "field": {**with_res["field"], "arrays": "res_short.npz"}})
    inline = {**doc, "field": {**{k: v for k, v in doc["field"].items() if k != "arrays"},
                               "examples": [{"experiment": "poke_01", "frame": f + 1, "log_E": arr["field_log_E"][f],
                                             "logit_2nu": arr["field_logit_2nu"][f], "strain": arr["field_strain"][f]}
                                            for f in range(M)]}}
    write_fit(tmp_path / "inline.json", inline)
    assert np.allclose(read_fit_field(tmp_path / "inline.json", inline)["log_E"], arr["field_log_E"])
    broken = {**doc, "field": {**doc["field"], "arrays": None}}
    broken["field"].pop("arrays")
    with pytest.raises(FormatError, match="field.examples.0..log_E"):
        write_fit(tmp_path / "broken.json", broken)
    write_posterior(tmp_path / "short.npz", rng.normal(size=(5, 2)), ["a", "b"], np.zeros(5),
                    **{**arr, "field_strain": arr["field_strain"][:, :5]})
    with pytest.raises(FormatError, match="field_strain"):
        read_fit_field(tmp_path / "data_driven.json", {**doc, "field": {**doc["field"], "arrays": "short.npz"}})


def test_resolution_is_the_datas_share_of_each_parameter():
    """diag((A + J^T J)^-1 J^T J) by Woodbury equals the dense formula; a parameter the data do not
    touch is the regularizer's alone (0), one the data pin far above the regularizer is ~1."""
    import scipy.sparse as sp
    rng = np.random.default_rng(4)
    k, m = 40, 12
    Lap = sp.diags([-np.ones(k - 1), 2 * np.ones(k), -np.ones(k - 1)], [-1, 0, 1])
    A = (0.5 * Lap + 1e-3 * sp.eye(k)).tocsc()
    J = rng.normal(size=(m, k))
    J[:, 30:] = 0.0                     # nothing observes parameters 30..39
    J[0, :] = 0.0
    J[0, 5] = 1e4                       # one row pins parameter 5 on its own
    h = linear.resolution(A, J)
    dense = np.diag(np.linalg.solve(A.toarray() + J.T @ J, J.T @ J))
    assert np.allclose(h, dense, atol=1e-10)
    assert np.abs(h[30:]).max() < 1e-12 and h[5] > 0.99
    assert h.sum() <= m + 1e-9          # the data determine at most as many parameters as they have rows


def test_rbf_keeps_only_the_informed_samples():
    """models.informed keeps a sample whose resolution reaches min_resolution x its example's best;
    a dropped sample is not interpolated, and an element left without samples is the fallback."""
    from ddsim.tissue import rbf
    H = np.array([[0.10, 0.05, 0.001], [0.02, 0.2, 0.0]])       # 2 examples, 3 elements
    keep = models.informed(H, 0.2)
    assert keep.tolist() == [[True, True, False], [False, True, False]]
    assert models.informed(H, 0.0).all()
    rng = np.random.default_rng(5)
    eps = rng.normal(0, 0.05, (2, 3, 6))
    vals = rng.normal(9.5, 0.5, (2, 3, 2))
    model = rbf.fit_rbf(eps, vals, 0.0, keep=keep, fallback=np.array([9.0, 0.3]))
    assert model.n_samples.tolist() == [1, 2, 1]
    at0, at1 = rbf.evaluate(model, eps[0]), rbf.evaluate(model, eps[1])
    assert np.allclose(at0[1], vals[0, 1]) and np.allclose(at1[1], vals[1, 1])     # both samples kept: exact
    assert np.allclose(at1[0], vals[0, 0])                      # its only kept sample, everywhere
    assert np.allclose(at0[2], [9.0, 0.3]) and np.allclose(at1[2], [9.0, 0.3])
    with pytest.raises(ValueError, match="fallback"):
        rbf.fit_rbf(eps, vals, 0.0, keep=keep)


def test_an_example_informs_the_elements_under_its_disc(box_pokes):
    """The per-example fit's resolution is largest under the example's disc and falls with the
    distance from it: the samples the RBF keeps (models.informed) sit closer than the mesh's average."""
    body, exp = box_pokes((3e-3, 2e-3))
    n = body.mesh.n_elements
    q_ref = linear.q_of(2e4, 0.35, n)
    for fr in exp.frames:       # the reference's markers, and 30 % more force: a stiffer patch is wanted somewhere
        sol = linear.forward(body, exp, fr, *linear.params(q_ref, n))
        fr.obs, fr.force = exp.predict(sol.u), sol.force * 1.3
    fits = models.fit_examples(body, [(exp, [fr]) for fr in exp.frames], q_ref, 1.0, progress=False, max_iter=10)
    H = np.array([r.resolution[:n] for r in fits])
    # with a non-diagonal regularizer single entries can dip below 0; their sum is the examples' rows at most
    assert H.max() <= 1 and np.all(H.sum(1) <= len(exp.marker_rest) * 3 + 1)
    keep = models.informed(H, 0.1)
    cent = body.X[body.mesh.tets].mean(1)
    for fr, k, h in zip(exp.frames, keep, H):
        d = np.linalg.norm(cent[:, :2] - fr.discs[0].tip[:2], axis=1)
        assert 0 < k.sum() < n
        assert d[k].mean() < d.mean(), (d[k].mean(), d.mean())
        # the best-resolved elements sit at the disc's rim (the strain gradient), the box's cells are 12 mm
        assert d[np.argmax(h)] < fr.discs[0].radius + 0.012
        assert np.corrcoef(h, d)[0, 1] < -0.2


def stiffening_model(body, exp):
    """Examples of a strain-stiffening secant law, E = E0 (1 + 30 |eps|) at each frame's linear
    strain (Newton from the homogeneous linear state takes steps): (the RBF model, the examples'
    linear solutions)."""
    n = body.mesh.n_elements
    qs = [linear.q_of(2e4 * (1 + 30 * np.linalg.norm(body.mesh.strain(linear.forward(body, exp, fr, 2e4, 0.35).u),
                                                     axis=1)), 0.35, n) for fr in exp.frames]
    sols = [linear.forward(body, exp, fr, *linear.params(q, n)) for fr, q in zip(exp.frames, qs)]
    return models.build_rbf(np.array([body.mesh.strain(s.u) for s in sols]), qs, n, merge_radius=0.0), sols


def test_chord_check_saves_the_confirming_factorization(pillow, monkeypatch):
    """Newton's last step may be a chord step (the last factorization, one back-substitution) when
    that step is already below tol: the same equilibrium to within tol, fewer factorizations."""
    body, exp = pillow
    model, _ = stiffening_model(body, exp)
    monkeypatch.setattr(nl, "ANDERSON_STEPS", 0)        # Newton from the linear start itself
    runs = {}
    for chord in (True, False):
        if not chord:
            monkeypatch.setattr(nl, "_chord_step", lambda *a, **k: None)
        runs[chord] = []
        for fr in exp.frames:
            lsol = linear.forward(body, exp, fr, 2e4, 0.35)
            out = nl.solve_data_driven(body, exp, fr, model, lsol.active, u0=lsol.u, linear=lsol, continuation=())
            assert out.extra["converged"]
            runs[chord].append(out)
    for a, b in zip(runs[True], runs[False]):
        assert a.extra["chord_steps"] == 1 and b.extra["chord_steps"] == 0
        assert a.iterations == b.iterations - 1
        assert np.abs(a.u - b.u).max() <= 2e-3 * np.abs(b.u).max()
        assert np.isclose(a.force[0], b.force[0], rtol=2e-3)
    print("factorizations with / without the chord check:", [a.iterations for a in runs[True]],
          [b.iterations for b in runs[False]])


def test_anderson_start_reaches_the_same_equilibrium_with_fewer_tangents(pillow, monkeypatch):
    """The cold start's Anderson-accelerated fixed point on the linear start's factorization
    (nonlinear._anderson_start) ends where one Newton step confirms convergence: the same
    equilibrium to within tol as Newton from the linear start, with fewer tangents (each a
    factorization). That step is an inexact Newton step by GMRES on the same factorization
    (nonlinear._krylov_step, no tangent at all) or, without it, a factored tangent's."""
    body, exp = pillow
    model, _ = stiffening_model(body, exp)
    runs = {}
    for name, steps, krylov in (("krylov", nl.ANDERSON_STEPS, nl.KRYLOV_ITER), ("tangent", nl.ANDERSON_STEPS, 0),
                                ("plain", 0, nl.KRYLOV_ITER)):
        monkeypatch.setattr(nl, "ANDERSON_STEPS", steps)
        monkeypatch.setattr(nl, "KRYLOV_ITER", krylov)
        runs[name] = []
        for fr in exp.frames:
            lsol = linear.forward(body, exp, fr, 2e4, 0.35, analysed=True)
            out = nl.solve_data_driven(body, exp, fr, model, lsol.active, u0=lsol.u, linear=lsol, continuation=())
            assert out.extra["converged"]
            runs[name].append(out)
    plain = runs["plain"]
    for name in ("krylov", "tangent"):
        for a, b in zip(runs[name], plain):
            assert a.extra["start_steps"] > 0 and b.extra["start_steps"] == 0 and b.extra["krylov_steps"] == 0
            assert np.abs(a.u - b.u).max() <= 2e-3 * np.abs(b.u).max()
            assert np.isclose(a.force[0], b.force[0], rtol=2e-3)
            if a.extra["start_stalled"]:        # bounded: a short Newton from it, then the plain one
                assert a.iterations <= b.iterations + nl.STALLED_NEWTON and a.extra["krylov_steps"] == 0
            elif a.extra["krylov_steps"]:       # the inexact Newton step confirmed: no tangent
                assert a.iterations == 0 and a.extra["krylov_iterations"] <= nl.KRYLOV_ITER
            else:                               # a factored tangent confirmed
                assert a.iterations == 1 < b.iterations
        assert not all(a.extra["start_stalled"] for a in runs[name])
    assert any(a.extra["krylov_steps"] for a in runs["krylov"])
    assert not any(a.extra["krylov_steps"] for a in runs["tangent"])
    print("factorizations with the Anderson start and the Krylov step / the tangent's / without either:",
          *([a.iterations for a in runs[k]] for k in ("krylov", "tangent", "plain")),
          "; GMRES iterations:", [a.extra["krylov_iterations"] for a in runs["krylov"]],
          "; start steps:", [a.extra["start_steps"] for a in runs["krylov"]],
          "stalled:", [a.extra["start_stalled"] for a in runs["krylov"]])


def test_the_analysed_linear_start_is_the_same_solve_with_one_analysis(pillow, monkeypatch):
    """The data-driven frame's linear start factors K on the reduction's analysed pattern
    (bc.solve_linear(analysed=True)) and Newton's tangents reuse that analysis: the same linear
    state and the same equilibrium as with SuperLU's start, and no second analysis."""
    body, exp = pillow
    model, sols = stiffening_model(body, exp)
    analyses = []
    orig = sparse.Pattern.__init__

    def counted(self, *a, **k):
        analyses.append(1)
        orig(self, *a, **k)
    monkeypatch.setattr(sparse.Pattern, "__init__", counted)
    assert all(np.all(s.reduction.Rf.data != 0) for s in sols)          # R_f carries no exact zeros
    for fr in exp.frames:
        plain = linear.forward(body, exp, fr, 2e4, 0.35)
        analyses.clear()
        lsol = linear.forward(body, exp, fr, 2e4, 0.35, analysed=True)
        assert len(analyses) == lsol.iterations                            # one per active set tried
        red = lsol.reduction
        assert isinstance(lsol.lu, sparse.Factor) and red.pattern.slots == 2
        assert [list(a) for a in lsol.active] == [list(a) for a in plain.active]
        assert np.abs(lsol.u - plain.u).max() <= 1e-10 * np.abs(plain.u).max()
        out = nl.solve_data_driven(body, exp, fr, model, lsol.active, u0=lsol.u, linear=lsol, continuation=())
        assert len(analyses) == lsol.iterations and red.pattern is lsol.reduction.pattern   # no new analysis
        ref = nl.solve_data_driven(body, exp, fr, model, plain.active, u0=plain.u, linear=plain, continuation=())
        assert out.extra["converged"] and ref.extra["converged"] and out.iterations == ref.iterations
        assert np.abs(out.u - ref.u).max() <= 1e-9 * np.abs(ref.u).max()
        # the linear start's factorization (slot 0) stays valid after the tangents (slot 1)
        b = np.ones(red.Rf.shape[1])
        A = (red.Rf.T @ lsol.K @ red.Rf).tocsr()
        assert np.abs(A @ lsol.lu.solve(b) - b).max() <= 1e-9
