"""The Wang et al. 2011 model (ddsim.cloth.wang): table interpolation, energy/force/Hessian
consistency, linearity in the entries, and static solves of a stretched and a sheared sample."""
import numpy as np
import pytest

from ddsim.cloth import wang as W
from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import build_model
from ddsim.cloth.statics import ClipBC, FrameBC, Scene

RNG = np.random.default_rng(7)
GRID = W.default_grid()
ANG = W.AngleBasis(GRID.angle)
# a table with a distinct value at every node (positive definite at every node)
T = np.stack([100 + 40 * RNG.random(GRID.n), 10 + 10 * RNG.random(GRID.n),
              160 + 60 * RNG.random(GRID.n), 20 + 10 * RNG.random(GRID.n)])


def rotated(m, ratio, phi):
    c, s = np.cos(phi), np.sin(phi)
    R = np.array([[c, -s], [s, c]])
    G = R @ np.diag([m, ratio * m]) @ R.T
    return np.array([G[0, 0], G[1, 1], 2 * G[0, 1]])


def secant_stiffness(e):
    """S(e).e / |e|^2 weighted per component: the radial secant stress of the model at e."""
    return W.membrane_density(GRID, ANG, T, e[None])[1][0]


def effective_t(e):
    """The table's stiffness C(eps_max, phi) the energy sees along the proportional path: with
    psi(t e) = int_0^t S(s e).e ds, d psi(t e)/dt at t = 1 is S(e).e = 2 q(e; C(e))."""
    h = 1e-6
    p = lambda t: W.membrane_density(GRID, ANG, T, (t * e)[None])[0][0]  # noqa: E731
    return (p(1 + h) - p(1 - h)) / (2 * h)


def test_uniaxial_and_shear_probes_return_the_table_at_the_grid_nodes():
    """Uniaxial along u (phi = 0), along v (phi = 90) and pure shear (phi = 45): the secant stiffness
    S_i / e_i is the table entry at the node (strain node 1 = ARCSim's w = 7/6) - exact, not fitted."""
    m = GRID.strain[1]
    S = secant_stiffness(np.array([m, 0.0, 0.0]))
    assert np.isclose(S[0] / m, 2 * T[0, 1 + 0], rtol=1e-9)               # 2 t_uu at (m, 0 deg)
    S = secant_stiffness(np.array([0.0, m, 0.0]))
    assert np.isclose(S[1] / m, 2 * T[2, 1 + 4], rtol=1e-9)               # 2 t_vv at (m, 90 deg)
    g = 2 * m                                                              # pure shear: eps_max = gamma / 2
    S = secant_stiffness(np.array([0.0, 0.0, g]))
    assert np.isclose(S[2] / g, T[3, 1 + 2], rtol=1e-6)                    # t_s at (m, 45 deg)
    # beyond the last node the stiffness is held (constant extrapolation) ...
    S = secant_stiffness(np.array([1.5 * m, 0.0, 0.0]))
    assert np.isclose(S[0] / (1.5 * m), 2 * T[0, 1], rtol=1e-9)
    # ... and at small strain it is row 0, for every angle
    for phi in np.radians([0, 30, 60, 90]):
        e = rotated(1e-4, 0.0, phi)
        assert np.isclose(effective_t(e), 2 * (T[0, 0] * e[0] ** 2 + 2 * T[1, 0] * e[0] * e[1] + T[2, 0] * e[1] ** 2)
                          + T[3, 0] * e[2] ** 2, rtol=2e-3)


def test_angle_basis_is_exact_at_nodes_symmetric_and_continuous():
    for j, a in enumerate(GRID.angle):
        e = rotated(0.1, 0.0, a)
        w, _, _ = ANG.weights(e[None])
        assert np.allclose(w[0], np.eye(5)[j], atol=1e-9)
    rng = np.random.default_rng(1)
    for _ in range(20):
        m, r, phi = rng.uniform(0.01, 0.2), rng.uniform(-0.5, 0.5), rng.uniform(0, np.pi / 2)
        a, b = rotated(m, r, phi), rotated(m, r, -phi)                  # phi -> -phi
        assert np.allclose(ANG.weights(a[None])[0], ANG.weights(b[None])[0], atol=1e-12)
        assert np.isclose(W.membrane_density(GRID, ANG, T, a[None])[0], W.membrane_density(GRID, ANG, T, a[None])[0])
    # continuity of the energy and the stress across the angle nodes, the 90 deg wrap and the strain node
    for e0 in (rotated(0.08, -0.3, 0.0), rotated(0.08, -0.3, np.pi / 2), rotated(GRID.strain[1], -0.2, 0.3),
               np.array([0.05, 0.05, 0.0])):                                    # isotropic: faded angle
        for d in np.eye(3):
            vals = [W.membrane_density(GRID, ANG, T, (e0 + s * d)[None]) for s in (-1e-7, 1e-7)]
            assert abs(vals[0][0][0] - vals[1][0][0]) < 1e-5 * abs(vals[0][0][0]) + 1e-12
            assert np.allclose(vals[0][1], vals[1][1], rtol=1e-4, atol=1e-4 * np.abs(vals[0][1]).max())


def test_energy_force_hessian_are_consistent_and_shear_term_is_not_doubled():
    """Finite differences of the energy give the force and of the force the Hessian - the mismatch of
    ARCSim (force shear term twice its energy's) would fail the first check by a factor 2 on gamma."""
    e = np.column_stack([RNG.uniform(-0.05, 0.2, 40), RNG.uniform(-0.1, 0.15, 40), RNG.uniform(-0.2, 0.2, 40)])
    # isotropic, pure shear, next to the strain node (the Hessian jumps at a node, as a hat's slope does)
    e[:3] = [[0.05, 0.05, 0.0], [0.0, 0.0, 0.1], [GRID.strain[1] - 1e-4, -0.02, 0.0]]
    psi, S, D = W.membrane_density(GRID, ANG, T, e)
    h = 1e-6
    for j in range(3):
        dp = np.zeros(3)
        dp[j] = h
        pp, Sp, _ = W.membrane_density(GRID, ANG, T, e + dp)
        pm, Sm, _ = W.membrane_density(GRID, ANG, T, e - dp)
        assert np.allclose((pp - pm) / (2 * h), S[:, j], rtol=1e-6, atol=1e-6 * np.abs(S).max())
        assert np.allclose((Sp - Sm) / (2 * h), D[:, :, j], rtol=1e-4, atol=1e-5 * np.abs(D).max())
    # at small strain the shear stress is t_s gamma (ARCSim's force), and so is the energy's gradient
    s = W.membrane_density(GRID, ANG, T, np.array([[0.0, 0.0, 1e-5]]))[1][0, 2]
    assert np.isclose(s, T[3, 0] * 1e-5, rtol=1e-3)

    mesh = grid_mesh(0.04, 0.03, 4, 3)
    curves = W.default_curves()
    values = {c: T[i] for i, c in enumerate(W.COMPONENTS)}
    values.update({b: 1e-6 * (1 + RNG.random(5)) for b in curves if b.startswith("bend")})
    model = build_model("wang", mesh, 0.3, curves, values)
    x = np.column_stack([mesh.uv * [1.06, 0.97], np.zeros(len(mesh.uv))]) + 0.003 * RNG.standard_normal((len(mesh.uv), 3))
    E, g, H = model.energy(x)
    for _ in range(3):
        d = RNG.standard_normal(x.shape)
        h = 1e-7
        Ep, gp, _ = model.energy(x + h * d)
        Em, gm, _ = model.energy(x - h * d)
        assert np.isclose((Ep - Em) / (2 * h), g @ d.ravel(), rtol=1e-6)
        Hd = H @ d.ravel()
        assert np.linalg.norm((gp - gm) / (2 * h) - Hd) <= 1e-5 * np.linalg.norm(Hd)
    assert abs(H - H.T).max() <= 1e-8 * abs(H).max()
    # linear in the entries: dg/dc equals the change of the force for a unit change of each entry
    cols = model.basis_gradients(x)
    g0 = model.energy(x, hessian=False)[1]
    for c in ("C_uv", "C_ss", "bend_45"):
        for j in (0, cols[c].shape[1] - 1):
            v2 = {k: np.array(v, float) for k, v in values.items()}
            v2[c][j] += 1.0 if c.startswith("C") else 1e-6
            dg = model.with_values(v2).energy(x, hessian=False)[1] - g0
            assert np.allclose(dg, cols[c][:, j] * (1.0 if c.startswith("C") else 1e-6), rtol=1e-6,
                               atol=1e-9 * np.abs(dg).max())


def test_stability_is_linear_in_the_table_and_flags_angle_dependence():
    stable = np.stack([np.full(GRID.n, 100.0), np.full(GRID.n, 20.0), np.full(GRID.n, 150.0), np.full(GRID.n, 30.0)])
    assert W.rotational_margin(GRID, stable) > 0
    wild = stable.copy()
    wild[1, 1:] = [20.0, 120.0, 20.0, 120.0, 20.0]          # coupling swinging with the angle
    wild[2, 1:] = [150.0, 20.0, 150.0, 20.0, 150.0]
    assert W.rotational_margin(GRID, wild) < 0
    # the smallest tangent eigenvalue's derivative in the entries (used by the fit's penalty)
    states = W.stability_states(0.1, n=2)
    lam, dlam = W.stability(GRID, T, states)
    d = RNG.standard_normal(T.shape)
    h = 1e-4
    fd = (W.stability(GRID, T + h * d, states)[0] - W.stability(GRID, T - h * d, states)[0]) / (2 * h)
    assert np.allclose(fd, np.einsum("kcb,cb->k", dlam, d), rtol=1e-4, atol=1e-6)


def test_world_conservative_truth_is_the_same_energy_implemented_independently():
    """rig/virtual's WangEnergyMaterial (quadrature, own chain rule) and this module agree: the world
    simulates the model's family, on its own mesh."""
    import json
    from pathlib import Path
    from rig.virtual.materials import WangEnergyMaterial
    table = json.loads((Path(__file__).parents[1] / "rig/virtual/materials/ivory-rib-knit.json").read_text())
    mat = WangEnergyMaterial(table, "ivory", angle_scale=0.25)
    scaled = dict(table, stretching=mat.stretching.tolist())
    curves, vals = W.from_arcsim(scaled)
    Tm = np.stack([vals[c] for c in W.COMPONENTS])
    e = np.column_stack([RNG.uniform(-0.05, 0.2, 60), RNG.uniform(-0.1, 0.15, 60), RNG.uniform(-0.2, 0.2, 60)])
    e[:3] = [[0.05, 0.05, 0.0], [0.0, 0.0, 0.1], [0.1, 0.05, 0.01]]
    pw, Sw, Dw = mat.membrane(e)
    pm, Sm, Dm = W.membrane_density(curves["C_uu"], W.AngleBasis(curves["C_uu"].angle), Tm, e)
    assert np.allclose(pw, pm, rtol=1e-10, atol=1e-14)
    assert np.allclose(Sw, Sm, rtol=1e-9, atol=1e-9 * np.abs(Sm).max())
    assert np.allclose(Dw, Dm, rtol=1e-4, atol=1e-5 * np.abs(Dm).max())
    with pytest.raises(ValueError, match="angle_scale"):
        WangEnergyMaterial(table, "ivory", angle_scale=1.0)


def _sample(n=8, warp=0.0, table=None):
    mesh = grid_mesh(0.1, 0.1, n, n)
    curves = W.default_curves()
    values = W.default_values(curves)
    if table is not None:
        values.update({c: table[i] for i, c in enumerate(W.COMPONENTS)})
    model = build_model("wang", mesh, warp, curves, values)
    X = np.column_stack([mesh.uv[:, 1] - 0.05, np.zeros(len(mesh.uv)), -mesh.uv[:, 0]])
    top = np.flatnonzero(mesh.uv[:, 0] < 1e-9)
    bot = np.flatnonzero(mesh.uv[:, 0] > 0.1 - 1e-9)
    return mesh, Scene(model, X, 0.2 * mesh.vertex_areas(), [ClipBC(top, False), ClipBC(bot, True, 0.0)]), bot


@pytest.mark.parametrize("warp", [0.0, np.pi / 4])
def test_static_solve_converges_stretched_and_sheared(warp):
    from ddsim.cloth.wang import from_arcsim
    import json
    from pathlib import Path
    table = json.loads((Path(__file__).parents[1] / "rig/virtual/materials/gray-interlock.json").read_text())
    _, vals = from_arcsim(table)
    mesh, scene, bot = _sample(8, warp, np.stack([vals[c] for c in W.COMPONENTS]))
    for force in ([0.0, 0.0, -2.0], [0.6, 0.0, -1.0]):             # stretched; sheared under pretension
        bc = FrameBC([np.eye(4), np.eye(4)], [None, np.array(force)], np.array([0.0, 0.0, -9.81]))
        x, info = scene.solve(bc, scene.rest_xyz.copy(), label=f"wang {force}")
        _, g, _ = scene.total(x, bc)
        assert info.converged and np.abs(scene.Bt @ g).max() < 1e-8
        assert x[bot, 2].mean() < -0.1 - 1e-3                       # it stretched
        if force[0]:
            assert x[bot, 0].mean() > 1e-3                          # and sheared sideways


def test_bending_is_the_discrete_shells_hinge_of_models_py():
    """Rows constant in curvature and sin^2/cos^2-consistent in the fold-line angle reproduce the
    St.VK model's discrete shells exactly (fold line along v bends the warp: bend_90 = bend_warp)."""
    from ddsim.cloth.curves import StiffnessCurve
    mesh = grid_mesh(0.04, 0.03, 4, 3)                       # square cells: diagonals at 45 deg
    x = np.column_stack([mesh.uv, np.zeros(len(mesh.uv))]) + 0.002 * RNG.standard_normal((len(mesh.uv), 3))
    curves = W.default_curves()
    vals = {c: np.zeros(GRID.n) for c in W.COMPONENTS}
    vals.update({"bend_0": np.full(5, 3e-6), "bend_45": np.full(5, 4e-6), "bend_90": np.full(5, 5e-6)})
    wang = build_model("wang", mesh, 0.0, curves, vals)
    K = {c: StiffnessCurve([0.0]) for c in ("stretch_warp", "stretch_weft", "shear", "bend_warp", "bend_weft")}
    stvk = build_model("stvk", mesh, curves=K, values={"stretch_warp": [0.0], "stretch_weft": [0.0], "shear": [0.0],
                                                      "bend_warp": [5e-6], "bend_weft": [3e-6]})
    Ew, gw, Hw = wang.energy(x)
    Es, gs, Hs = stvk.energy(x)
    assert np.isclose(Ew, Es, rtol=1e-12) and np.allclose(gw, gs, rtol=1e-10, atol=1e-14)
    assert abs(Hw - Hs).max() <= 1e-9 * abs(Hs).max()
