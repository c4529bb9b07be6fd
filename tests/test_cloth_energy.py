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
