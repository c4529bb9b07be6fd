"""The static solver: Newton with line search on the total energy, clips, cords, contact."""
import numpy as np
import pytest

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import CURVES, build_model
from ddsim.cloth.statics import ClipBC, FrameBC, PictureFrame, Scene, SupportPlane
from ddsim.solve import factorize

G = np.array([0.0, 0.0, -9.81])


def hanging(name="stvk", k=200.0, n=8):
    mesh = grid_mesh(0.1, 0.1, n, n)
    vals = {"stretch_warp": [k], "stretch_weft": [k], "shear": [30.0], "bend_warp": [1e-6], "bend_weft": [1e-6]}
    if name == "spring":
        vals["bend_warp"] = vals["bend_weft"] = [5.0]
    model = build_model(name, mesh, values=vals)
    X = np.column_stack([mesh.uv[:, 1] - 0.05, np.zeros(len(mesh.uv)), -mesh.uv[:, 0]])
    top = np.flatnonzero(mesh.uv[:, 0] < 1e-9)
    bot = np.flatnonzero(mesh.uv[:, 0] > 0.1 - 1e-9)
    scene = Scene(model, X, np.zeros(len(X)), [ClipBC(top, False), ClipBC(bot, True, 0.0)])
    return mesh, scene, bot


def test_uniaxial_stretch_matches_the_continuum_answer():
    """Diagonalized St.VK has no Poisson coupling: a pulled strip stretches uniformly, with
    traction F/w = k G sqrt(1 + 2G) (second Piola-Kirchhoff k G times the stretch)."""
    mesh, scene, bot = hanging()
    F = 1.5
    bc = FrameBC([np.eye(4), np.eye(4)], [None, np.array([0.0, 0.0, -F])], np.zeros(3))
    x, info = scene.solve(bc, scene.rest_xyz.copy())
    assert info.converged
    stretch = -(x[bot, 2].mean()) / 0.1
    Gs = 0.5 * (stretch ** 2 - 1)
    assert np.isclose(200.0 * Gs * stretch * 0.1, F, rtol=1e-6)


def test_equilibrium_and_sensitivities():
    mesh, scene, bot = hanging(n=6)
    bc = FrameBC([np.eye(4), np.eye(4)], [None, np.array([0.2, 0.0, -1.0])], G)
    scene.mass[:] = 0.2 * mesh.vertex_areas()
    x, _ = scene.solve(bc, scene.rest_xyz.copy())
    _, g, _ = scene.total(x, bc)
    assert np.abs(scene.Bt @ g).max() < 1e-8
    # dx/dc from the adjoint equals a finite difference of re-solved equilibria
    cols = scene.model.basis_gradients(x, curves=["stretch_warp"])["stretch_warp"]
    dx, _ = scene.sensitivities(x, bc, scene.model, cols)
    h = 1e-3
    m2 = scene.model.with_values({**scene.model.values, "stretch_warp": np.array([200.0 + h])})
    x2, _ = scene.solve(bc, x, m2)
    fd = (x2 - x).ravel() / h
    assert np.allclose(fd, np.asarray(dx)[:, 0], atol=1e-3 * np.abs(fd).max())


def test_table_contact_holds_the_sample():
    mesh = grid_mesh(0.1, 0.1, 6, 6)
    model = build_model("stvk", mesh)
    X = np.column_stack([mesh.uv[:, 0] - 0.05, mesh.uv[:, 1] - 0.05, np.zeros(len(mesh.uv))])
    back = np.flatnonzero(mesh.uv[:, 0] < 1e-9)
    table = SupportPlane(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0.0, 0.0]))
    scene = Scene(model, X, 0.2 * mesh.vertex_areas(), [ClipBC(back, False)], [table])
    x, info = scene.solve(FrameBC([np.eye(4)], [None], G), X.copy())
    on = X[:, 0] < -0.01
    assert info.converged
    assert np.all(x[on, 2] > -1e-4)               # resting on the table, barely penetrating
    assert x[~on, 2].min() < -0.005                # the overhang sags


def _corner_points(rng, n, band):
    """Points near a table corner (edge along y at x = 0, top z = 0), kept clear by `margin` of
    the contact's switches (the surfaces, the bisector side = depth, the band's limits)."""
    margin = 2e-5
    pts = []
    while len(pts) < n:
        p = rng.uniform([-4e-3, -0.01, -3e-3], [4e-3, 0.01, 1e-3])
        side, depth = -p[0], -p[2]
        if min(abs(side), abs(depth), abs(side - depth), abs(abs(side) - band)) > margin:
            pts.append(p)
    return np.array(pts)


def test_the_corner_contact_derivatives_match_finite_differences():
    """Fitter (Scene.contact with edge rows) and world (table_terms with on_edge): the gradient
    is the energy's and the 3x3 blocks the gradient's, inside the corner band and outside it."""
    from rig.virtual import world as Wd
    from ddsim.cloth.statics import CORNER_BAND
    rng = np.random.default_rng(4)
    mesh = grid_mesh(0.1, 0.1, 6, 6)
    V = mesh.n_vertices
    X = np.column_stack([mesh.uv - 0.05, np.zeros(V)])
    table = SupportPlane(np.zeros(3), np.array([0.0, 0.0, 1.0]), np.zeros(3), np.array([1.0, 0.0, 0.0]))
    scene = Scene(build_model("stvk", mesh), X, 0.2 * mesh.vertex_areas(), [ClipBC(np.arange(6), False)], [table])
    x = _corner_points(rng, V, CORNER_BAND)
    rows = rng.random(V) < 0.5
    k = scene.kc
    fitter = lambda x: scene.contact(x, [rows])
    world = lambda x: Wd.table_terms(x, k, rows)
    h = 1e-8
    for name, f in (("fitter", fitter), ("world", world)):
        E, g, B = f(x)
        B = B if B.ndim == 3 else np.einsum("vi,ij->vij", B, np.eye(3))   # the world's diagonal
        assert E > 0 and np.any(B[rows] != 0) and np.any(B[~rows] != 0), name
        for j in range(3):    # a sum over vertices: the blocks from one shift of all of them, the gradient per vertex
            d = np.zeros_like(x)
            d[:, j] = h
            Ep, gp, _ = f(x + d)
            Em, gm, _ = f(x - d)
            per = lambda y: np.array([f(np.where(np.arange(V)[:, None] == i, y, x))[0] for i in range(V)])
            dE = (per(x + d) - per(x - d)) / (2 * h)
            np.testing.assert_allclose(g[:, j], dE, rtol=1e-6, atol=1e-9 * k.max(), err_msg=f"{name} grad {j}")
            np.testing.assert_allclose((gp - gm) / (2 * h), B[:, :, j], rtol=1e-6, atol=1e-6 * k.max(),
                                       err_msg=f"{name} block {j}")
    # the held row rests on the top wherever it is within the band: beyond the face, too
    held = rows & (np.abs(x[:, 0]) < CORNER_BAND) & (x[:, 2] < 0)
    for f in (fitter, world):
        g = f(x)[1]
        assert np.all(g[held, 0] == 0) and np.all(g[held, 2] < 0)


def picture_frame(n=6, shear=75.0):
    """A 0.1 m square in a diamond in the x-z plane, its edges held by four hinged bars (pin 0 on
    top fixed, pin 2 below pulled by the cords of bar 1)."""
    mesh = grid_mesh(0.1, 0.1, n, n)
    vals = {"stretch_warp": [150.0], "stretch_weft": [120.0], "shear": [shear], "bend_warp": [6e-6],
            "bend_weft": [6e-6]}
    model = build_model("stvk", mesh, values=vals)

    def place(uv):
        return np.column_stack([(uv[:, 0] - uv[:, 1]) / np.sqrt(2), np.zeros(len(uv)),
                                -(uv[:, 0] + uv[:, 1]) / np.sqrt(2)])

    corners = np.array([[0.0, 0.0], [0.1, 0.0], [0.1, 0.1], [0.0, 0.1]])
    clips = []
    for i in range(4):
        a, d = corners[i], corners[(i + 1) % 4] - corners[i]
        t = (mesh.uv - a) @ d / (d @ d)
        off = np.abs((mesh.uv - a) @ np.array([-d[1], d[0]]))
        clips.append(ClipBC(np.flatnonzero((off < 1e-12) & (t > -1e-9) & (t < 1 - 1e-9)), i == 1, 0.01))
    frame = PictureFrame([0, 1, 2, 3], place(corners), 1)
    scene = Scene(model, place(mesh.uv), 0.2 * mesh.vertex_areas(), clips, [], frame)
    return mesh, scene


def frame_bc(F):
    return FrameBC([np.eye(4)] * 4, [np.zeros(3), np.asarray(F, float), np.zeros(3), np.zeros(3)], G)


def test_picture_frame_derivatives_match_finite_differences():
    """The frame angle as an unknown: reduced gradient and Hessian (with the second-order terms of the
    bars' rotation, their weights and the cord's work), the adjoint sensitivities and the force
    columns, each against central differences or re-solved equilibria."""
    mesh, sc = picture_frame()
    F = np.array([0.02, 0.003, -0.8])              # off-plane and sideways parts: taken by the guide
    bc = frame_bc(F)
    x, info = sc.solve(bc, sc.rest_xyz.copy())
    y = sc.to_y(x, bc)
    assert info.converged and 0.05 < y[-1] < 0.2   # the angle at pin 0 closes by a few degrees
    assert np.all(x[:, 1] == 0.0)                  # every load lies in the frame's plane
    # the bars follow the mechanism: pins stay pins, bar lengths kept
    p = sc.frame.pin_motion(y[-1])[0]
    for i, k in enumerate(sc.frame.bars):
        T = sc.frame.poses(y[-1])[i]
        np.testing.assert_allclose(x[sc.clips[k].vertices], sc.rest_xyz[sc.clips[k].vertices] @ T[:3, :3].T + T[:3, 3],
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.linalg.norm(p[(i + 1) % 4] - p[i]), 0.1, rtol=1e-12)
    rng = np.random.default_rng(0)
    y1 = y + 1e-3 * rng.standard_normal(len(y))
    y1[-1] += 0.05
    E, g, H = sc.reduced(y1, bc)
    H = H.toarray()
    h = 1e-6
    for j in (0, len(y) // 2, len(y) - 1):
        e = np.zeros(len(y))
        e[j] = h
        Ep, gp, _ = sc.reduced(y1 + e, bc)
        Em, gm, _ = sc.reduced(y1 - e, bc)
        assert abs((Ep - Em) / (2 * h) - g[j]) <= 1e-6 * max(abs(g[j]), 1e-3)
        np.testing.assert_allclose((gp - gm) / (2 * h), H[:, j], atol=1e-7 * np.abs(H[:, j]).max())
    # dx/dc of the shear control point against a re-solve
    cols = sc.model.basis_gradients(x, curves=["shear"])["shear"]
    dx, _ = sc.sensitivities(x, bc, sc.model, cols)
    c = 1e-3
    x2, _ = sc.solve(bc, x, sc.model.with_values({**sc.model.values, "shear": np.array([75.0 + c])}))
    fd = (x2 - x).ravel() / c
    np.testing.assert_allclose(np.asarray(dx)[:, 0], fd, atol=1e-4 * np.abs(fd).max())
    # dx/dF of the cord force along -z (the posterior's cord columns)
    sc.solve(bc, x)
    lu = factorize(sc.reduced_hessian(x, bc))
    dxF = sc.B @ lu.solve(sc.force_columns(1) @ np.array([0.0, 0.0, -1.0]))
    x3, _ = sc.solve(frame_bc(F + [0.0, 0.0, -1e-4]), x)
    fd = (x3 - x).ravel() / 1e-4
    np.testing.assert_allclose(dxF, fd, atol=1e-4 * np.abs(fd).max())


def test_picture_frame_pure_shear_balances_the_cord():
    """Without gravity the sample in the frame is in homogeneous pure shear (G_uu = G_vv = 0), so the
    cord's generalized force F . dp2/dtheta equals the shear stiffness' d/dtheta of
    A k gamma^2 / 2 with gamma = 2 G_uv = sin theta (notes' St.VK: sigma_uv = k eps_uv)."""
    mesh, sc = picture_frame(n=4, shear=60.0)
    bc = FrameBC([np.eye(4)] * 4, [np.zeros(3), np.array([0.0, 0.0, -0.5]), np.zeros(3), np.zeros(3)], np.zeros(3))
    x, _ = sc.solve(bc, sc.rest_xyz.copy())
    theta = sc.to_y(x, bc)[-1]
    A = 0.01
    work = bc.forces[1] @ sc.frame.pin_motion(theta)[1][2]
    assert work == pytest.approx(A * 60.0 * np.sin(theta) * np.cos(theta), rel=1e-8)


def test_a_bend_grid_has_a_vertex_row_on_the_table_edge_in_every_frame(tmp_path):
    """The sample bends over the table edge; without a row there the coarse grid supports it on
    the nearest row, up to half a cell away (1-4 mm of drape error at 10 divisions, docs/cloth.md)."""
    from ddsim.cloth.experiment import edge_lines, fitting_mesh
    from ddsim.io import read_bundle
    from rig.virtual import capture
    world = {"truth": {"synthetic": "stvk_isotropic"}, "divisions": 12, "seed": 3,
             "noise": {"position_m": 3e-4, "force_rel": 0.01}}
    capture({"name": "bend", "kind": "cloth", "world": world,
             "experiment": {"name": "bend_warp", "type": "bend", "direction": "warp", "role": "fit"}},
            tmp_path / "b", progress=False)
    b = read_bundle(tmp_path / "b")
    lines = edge_lines(b)
    assert len(lines) == b.n_frames and {a for a, _ in lines} == {0}
    mesh = fitting_mesh(b, 7)
    us = np.unique(mesh.uv[:, 0])
    s = b.supports[0]
    t = np.asarray(b.clips[0].poses)[:, :3, 3]
    # rest placement is flat along x = u + const: the row whose rest x plus the clip's measured
    # translation lies on the edge face
    X = np.asarray(b.rest_xyz)
    slope, off = np.polyfit(np.asarray(b.rest_uv)[:, 0], X[:, 0], 1)
    for f in range(b.n_frames):
        x_rows = slope * us + off + t[f, 0]
        assert np.min(np.abs(x_rows - s.edge_point[0])) < 1e-9
    # a regular 7-division grid (14.3 mm rows) has no row within a few mm of most of these
    plain = np.linspace(us.min(), us.max(), 8)
    assert max(np.min(np.abs(slope * plain + off + t[f, 0])) for f in range(b.n_frames)) > 3e-3


def test_a_drape_edge_row_stays_on_the_corner(tmp_path):
    """The row the clamp carries onto the table edge bears the overhang's weight: by the
    nearer-face rule alone it sank a hair, was nearer the edge face than the top and slid
    1-2.7 mm down the face (docs/cloth.md, "Why the drapes miss")."""
    import ddsim.cloth.experiment as ex
    from ddsim.cloth import wang as W
    from ddsim.cloth.errors import simulate
    from ddsim.io import read_bundle
    from rig.virtual import capture
    world = {"truth": {"table": "11oz-black-denim", "form": "energy"}, "seed": 3,
             "noise": {"position_m": 0.0, "force_rel": 0.0}, "wang2011": {"drape_divisions": 16}}
    capture({"name": "drape", "kind": "cloth", "world": world,
             "experiment": {"name": "drape_0", "type": "drape", "bias_deg": 0.0, "role": "fit"}},
            tmp_path / "d", progress=False)
    b = read_bundle(tmp_path / "d")
    curves = W.default_curves()
    values = W.default_values(curves)
    e = ex.build_experiment(b, lambda mesh, warp: W.build_wang(mesh, warp, curves, values), 16, conform_round=True)
    sc = e.scene
    xs = simulate(e, sc.model)
    for f, x in enumerate(xs):
        row = sc.edge_rows(e.frames[f])[0]
        assert row.sum() >= 3, f
        assert np.all(np.abs(x[row, 0] - b.supports[0].edge_point[0]) < 1e-3) and x[row, 2].min() > -1e-4, \
            (f, x[row, 0], x[row, 2])
    assert xs[-1][:, 2].min() < -2e-3                  # the overhang the row carries hangs


def test_edge_lines_closer_than_a_quarter_cell_merge_into_one_grid_line():
    """A static clip's noisy poses over a table edge must not put a sliver row per frame."""
    from types import SimpleNamespace
    import ddsim.cloth.experiment as ex
    from ddsim.cloth.mesh import grid_mesh as gm
    m = gm(0.1, 0.1, 10, 10)
    b = SimpleNamespace(rest_uv=m.uv, triangles=m.triangles, clips=[], experiment={"type": "bend"})
    orig = ex.edge_lines
    try:
        ex.edge_lines = lambda bundle: [(0, 0.0503), (0, 0.0501), (0, 0.0502), (0, 0.0801)]
        us = np.unique(ex.fitting_mesh(b, 10).uv[:, 0])
    finally:
        ex.edge_lines = orig
    assert np.any(np.isclose(us, 0.0502)) and np.any(np.isclose(us, 0.0801))
    assert np.min(np.diff(us)) > 0.004


def test_a_jittered_fitting_mesh_keeps_its_lines_straight_and_is_a_triangulation():
    """ddsim.cloth.mesh.jittered (the wang fit's drape meshes): vertex ids and shape are the grid's,
    the required lines and the boundary stay straight, every vertex moves by at most a quarter of
    its neighbouring gaps, the triangles tile the rectangle counter-clockwise, and the seed decides."""
    from ddsim.cloth.mesh import conforming_lines, jittered
    us = conforming_lines(0.0, 0.2, 16, [0.03, 0.13, 0.165])
    vs = np.linspace(0.0, 0.05, 5)
    g = grid_mesh(0, 0, 0, 0, us=us, vs=vs)
    m = jittered(g, np.random.default_rng(4), fixed=([0.03, 0.13, 0.165], []))
    assert m.shape == g.shape and m.uv.shape == g.uv.shape
    for u in (0.0, 0.03, 0.13, 0.165, 0.2):
        row = np.isclose(g.uv[:, 0], u)
        assert row.sum() == len(vs) and np.all(m.uv[row, 0] == g.uv[row, 0]), u
    for v in (0.0, 0.05):
        assert np.all(m.uv[np.isclose(g.uv[:, 1], v), 1] == v)
    moved = np.abs(m.uv - g.uv)
    gap_u = np.minimum(np.r_[np.diff(us)[0], np.diff(us)], np.r_[np.diff(us), np.diff(us)[-1]])
    assert np.all(moved[:, 0] <= 0.25 * np.repeat(gap_u, len(vs)) + 1e-15)
    assert moved[:, 0].max() > 0.1 * gap_u.min() and moved[:, 1].max() > 0.1 * (vs[1] - vs[0])
    assert np.all(m.areas() > 0) and m.areas().sum() == pytest.approx(0.2 * 0.05, rel=1e-12)
    assert not np.array_equal(m.triangles, g.triangles)
    again = jittered(g, np.random.default_rng(4), fixed=([0.03, 0.13, 0.165], []))
    assert np.array_equal(again.uv, m.uv) and np.array_equal(again.triangles, m.triangles)
    assert not np.array_equal(jittered(g, np.random.default_rng(5)).uv, m.uv)


def _cantilever_tip(n, built_in=True, depth=0.02, B=1e-3):
    """Tip droop (m) of a 0.1 m square held flat along its first `depth` of u, under gravity."""
    from ddsim.cloth.mesh import rigid_triangles
    mesh = grid_mesh(0.1, 0.1, n, n)
    held = np.flatnonzero(mesh.uv[:, 0] <= depth + 1e-9)
    if built_in:                 # as build_experiment marks a clip's triangles
        mesh.rigid = rigid_triangles(mesh.triangles, [held])
    vals = {"stretch_warp": [300.0], "stretch_weft": [300.0], "shear": [30.0], "bend_warp": [B], "bend_weft": [B]}
    model = build_model("stvk", mesh, values=vals)
    X = np.column_stack([mesh.uv, np.zeros(len(mesh.uv))])
    scene = Scene(model, X, 0.2 * mesh.vertex_areas(), [ClipBC(held, False)])
    x, info = scene.solve(FrameBC([np.eye(4)], [None], G), X.copy())
    assert info.converged
    return x[np.isclose(mesh.uv[:, 0], 0.1), 2].mean()


def test_a_clip_edge_is_a_built_in_end_and_the_cantilever_converges():
    """The fitter's hinges on a clip's edge bend on their free side only (mesh.rigid,
    hinge_dual_areas), as the world's do: the droop then converges with the grid; with the full
    A0 + A1 the root is too compliant by a cell's worth (O(h))."""
    t = [_cantilever_tip(n) for n in (10, 20, 40)]
    o = [_cantilever_tip(n, built_in=False) for n in (10, 20, 40)]
    assert abs(t[1] - t[2]) < 0.25 * abs(o[1] - o[2])
    assert abs(t[0] - t[2]) < 0.25 * abs(o[0] - o[2])
