"""Energies of the three cloth models: gradients and Hessians against finite differences,
the nonlinear stiffness curves, and the effective-stiffness probes."""
import numpy as np
import pytest

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.mesh import grid_mesh, interpolation_matrix
from ddsim.cloth.models import CURVES, MODELS, build_model
from ddsim.cloth.probes import probe
from ddsim import geometry as geo

KNOTS = {c: StiffnessCurve([0.0, 0.03, 0.08]) for c in CURVES}
KNOTS.update({c: StiffnessCurve([0.0, 10.0, 30.0]) for c in ("bend_warp", "bend_weft")})
VALUES = {"stretch_warp": [120.0, 260.0, 500.0], "stretch_weft": [80.0, 90.0, 200.0], "shear": [20.0, 35.0, 30.0],
          "bend_warp": [3e-6, 5e-6, 9e-6], "bend_weft": [2e-6, 2e-6, 4e-6]}


def deformed(mesh, seed=0, amp=0.004):
    rng = np.random.default_rng(seed)
    x = np.column_stack([mesh.uv * [1.06, 0.97], np.zeros(len(mesh.uv))])
    return x + amp * rng.standard_normal(x.shape)


@pytest.mark.parametrize("name", MODELS)
def test_gradient_and_hessian_match_finite_differences(name):
    mesh = grid_mesh(0.04, 0.03, 4, 3)
    model = build_model(name, mesh, curves=KNOTS, values=VALUES)
    x = deformed(mesh)
    E, g, H = model.energy(x)
    rng = np.random.default_rng(1)
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        h = 1e-7
        Ep, gp, _ = model.energy(x + h * d)
        Em, gm, _ = model.energy(x - h * d)
        fd_E = (Ep - Em) / (2 * h)
        assert np.isclose(fd_E, g @ d.ravel(), rtol=1e-5, atol=1e-12 * abs(E))
        fd_g = (gp - gm) / (2 * h)
        Hd = H @ d.ravel()
        assert np.linalg.norm(fd_g - Hd) <= 1e-4 * np.linalg.norm(Hd) + 1e-12
    assert abs(H - H.T).max() <= 1e-8 * abs(H).max()


@pytest.mark.parametrize("name", MODELS)
def test_energy_is_linear_in_control_points(name):
    mesh = grid_mesh(0.04, 0.04, 4, 4)
    model = build_model(name, mesh, curves=KNOTS, values=VALUES)
    x = deformed(mesh, 2)
    cols = model.basis_gradients(x)
    for c in CURVES:
        for j in range(KNOTS[c].n):
            v2 = {k: np.array(v, float) for k, v in VALUES.items()}
            v2[c][j] += 1.0
            g1 = model.energy(x, hessian=False)[1]
            g2 = model.with_values(v2).energy(x, hessian=False)[1]
            assert np.allclose(g2 - g1, cols[c][:, j], rtol=1e-6, atol=1e-12)


def test_stiffness_curve_interpolates_and_integrates():
    cur = StiffnessCurve([0.0, 0.05, 0.1])
    vals = np.array([100.0, 300.0, 200.0])
    assert np.allclose(cur.stiffness(vals, cur.knots), vals)
    assert np.isclose(cur.stiffness(vals, 0.025), 200.0)
    assert np.isclose(cur.stiffness(vals, 0.5), 200.0)          # constant beyond the last knot
    e = np.linspace(-0.15, 0.15, 31)
    psi, d1, d2 = cur.basis(e)
    h = 1e-7
    pp, _, _ = cur.basis(e + h)
    pm, _, _ = cur.basis(e - h)
    assert np.allclose((pp - pm) / (2 * h) @ vals, d1 @ vals, rtol=1e-6, atol=1e-9)
    # stress = k(|e|) e
    assert np.allclose(d1 @ vals, cur.stiffness(vals, np.abs(e)) * e)
    assert np.allclose(psi @ vals, psi[::-1] @ vals)             # symmetric in compression


def test_dihedral_angle_gradient_and_sign():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((4, 3))
    h = np.array([[0, 1, 2, 3]])
    th, g, H = geo.dihedral(x, h)
    fd = np.zeros(12)
    for m in range(12):
        y = x.ravel().copy()
        y[m] += 1e-6
        a = geo.dihedral_angle(y.reshape(4, 3), h)[0][0]
        y[m] -= 2e-6
        b = geo.dihedral_angle(y.reshape(4, 3), h)[0][0]
        fd[m] = (a - b) / 2e-6
    assert np.allclose(fd, g[0], atol=1e-7)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0.0]])
    assert abs(geo.dihedral_angle(flat, h)[0][0]) < 1e-12


def test_stvk_probe_returns_its_curve():
    for c, at in (("stretch_warp", 0.02), ("stretch_weft", 0.06), ("shear", 0.05)):
        k = probe("stvk", KNOTS, VALUES, c, at)
        assert np.isclose(k, KNOTS[c].stiffness(VALUES[c], at), rtol=1e-4)


def test_probe_bending_is_resolution_consistent():
    """Discrete shells' effective rigidity on a cylinder does not drift with the mesh resolution."""
    ks = [probe("stvk", KNOTS, VALUES, "bend_warp", 10.0, divisions=n) for n in (8, 16)]
    assert abs(ks[0] - ks[1]) < 0.05 * ks[1]


def test_interpolation_matrix_reproduces_linear_fields():
    mesh = grid_mesh(0.1, 0.1, 5, 5)
    pts = np.random.default_rng(0).uniform(0, 0.1, (40, 2))
    S = interpolation_matrix(mesh, pts)
    f = mesh.uv @ np.array([2.0, -1.0]) + 0.3
    assert np.allclose(S @ f, pts @ np.array([2.0, -1.0]) + 0.3)


@pytest.mark.parametrize("flat", [False, True])
def test_dihedral_hessian_is_the_derivative_of_its_gradient(flat):
    """The analytic dihedral Hessian against central differences of the analytic gradient, on
    random hinges and on nearly flat ones (the cloth's usual state, theta ~ 0)."""
    rng = np.random.default_rng(7)
    n = 20
    if flat:
        base = np.array([[0, 0, 0], [1, 0, 0], [0.4, 0.8, 0], [0.6, -0.9, 0.0]]) * 0.01
        x = (base[None] + 1e-5 * rng.standard_normal((n, 4, 3))).reshape(-1, 3)
    else:
        x = 0.01 * rng.standard_normal((4 * n, 3))
    hinges = np.arange(4 * n).reshape(n, 4)
    th, g, H = geo.dihedral(x, hinges)
    th0, g0 = geo.dihedral_angle(x, hinges)
    assert np.allclose(th, th0, atol=1e-13) and np.allclose(g, g0, rtol=1e-10, atol=1e-10 * np.abs(g0).max())
    assert np.abs(H - H.transpose(0, 2, 1)).max() <= 1e-12 * np.abs(H).max()
    loc = x[hinges].reshape(n, 12)
    step = 1e-7 * 0.01
    fd = np.zeros_like(H)
    for m in range(12):
        p, q = loc.copy(), loc.copy()
        p[:, m] += step
        q[:, m] -= step
        fd[:, :, m] = (geo.dihedral_angle(p.reshape(-1, 3), hinges)[1]
                       - geo.dihedral_angle(q.reshape(-1, 3), hinges)[1]) / (2 * step)
    scale = np.abs(fd).max(axis=(1, 2))[:, None, None]
    assert np.abs(H - fd).max() <= 1e-6 * scale.max()
    assert np.all(np.abs(H - fd) <= 1e-5 * scale)


@pytest.mark.parametrize("name", MODELS)
def test_hessian_assembly_matches_a_plain_sparse_sum(name):
    """The fixed CSR pattern with precomputed slots gives the same matrix and gradient as summing
    every element's local blocks (COO), for every model."""
    import scipy.sparse as sp
    mesh = grid_mesh(0.05, 0.04, 7, 5)
    model = build_model(name, mesh, curves=KNOTS, values=VALUES)
    x = deformed(mesh, 4, amp=0.002)
    E, g, H = model.energy(x)
    rows, cols, data, g2 = [], [], [], np.zeros(model.n_dof)
    for t, eps, ge, he in model._groups(x):
        _, d1, d2 = model.curves[t.curve].basis(eps)
        c = np.asarray(VALUES[t.curve])
        s1, s2 = t.weight * (d1 @ c), t.weight * (d2 @ c)
        r, cc, dof = model._scatter(t.elems, None)
        np.add.at(g2, dof.ravel(), (s1[:, None] * ge).ravel())
        rows.append(r), cols.append(cc)
        data.append((s2[:, None, None] * np.einsum("ni,nj->nij", ge, ge) + s1[:, None, None] * he).ravel())
    H2 = sp.coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=H.shape).tocsr()
    H.check_format(full_check=True)
    assert abs(H - H2).max() <= 1e-12 * abs(H2).max()
    assert np.allclose(g, g2, rtol=1e-12, atol=1e-12 * np.abs(g2).max())
    assert np.isclose(model.energy(x, hessian=False)[0], E) and np.allclose(model.energy(x, hessian=False)[1], g)


def test_chord_newton_reaches_the_plain_newton_equilibrium():
    """Scene.solve's Newton (Hessian-free line search, chord steps on the last factorization) and
    the plain one (a Hessian and a factorization per step) converge to the same equilibrium."""
    from ddsim.cloth.statics import ClipBC, FrameBC, Scene
    from ddsim.solve import newton
    mesh = grid_mesh(0.1, 0.1, 10, 10)
    model = build_model("stvk", mesh, curves=KNOTS, values=VALUES)
    X = np.column_stack([mesh.uv[:, 1] - 0.05, np.zeros(len(mesh.uv)), -mesh.uv[:, 0]])
    top, bot = np.flatnonzero(mesh.uv[:, 0] < 1e-9), np.flatnonzero(mesh.uv[:, 0] > 0.1 - 1e-9)
    sc = Scene(model, X, 0.2 * mesh.vertex_areas(), [ClipBC(top, False), ClipBC(bot, True, 0.01)])
    bc = FrameBC([np.eye(4), np.eye(4)], [None, np.array([0.3, 0.0, -1.5])], np.array([0, 0, -9.81]))
    x, info = sc.solve(bc, X.copy(), tol=1e-10)
    off = sc.offsets(bc)
    y, plain = newton(lambda y: sc.reduced(y, bc, None, off), sc.to_y(X, bc), tol=1e-10, max_step=0.02)
    assert info.converged and plain.converged
    assert np.abs(sc.to_x(y, bc, off) - x).max() < 1e-9
    # re-solving from the solution keeps Newton's Hessian there for the sensitivities: the same as
    # one assembled afresh
    x2, again = sc.solve(bc, x, tol=1e-10)
    assert again.iterations == 0 and sc._solved is not None
    H1 = sc.reduced_hessian(x2, bc)
    sc._solved = None
    H2 = sc.reduced_hessian(x2, bc)
    assert abs(H1 - H2).max() <= 1e-12 * abs(H2).max()
