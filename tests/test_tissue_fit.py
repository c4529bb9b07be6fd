"""Tissue fitting numerics: adjoint Jacobians against finite differences, and the data-driven
simulation reproducing its own examples (secant consistency). Fits to the virtual tissue rig's
data are still to come (see docs/tissue.md)."""
import numpy as np
import pytest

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
