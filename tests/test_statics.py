"""The static solver: Newton with line search on the total energy, clips, cords, contact."""
import numpy as np

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import CURVES, build_model
from ddsim.cloth.statics import ClipBC, FrameBC, Scene, SupportPlane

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
