"""The world's own volume mesh of a solid specimen: a structured grid of hexahedra, each split
into six tetrahedra around its main diagonal (Kuhn / Freudenthal, so neighbouring hexes
conform), interior nodes jittered by a seeded amount, mapped onto the specimen's shape.

It is deliberately not the fitter's discretization (pytetwild's, in ddsim.tetrahedralize):
different element type layout, finer, and never read by the fitting code.

Shapes (lengths in m, the plate or skull is the world frame, z up):
- pillow: a 120 x 120 mm footprint, 60 mm thick in the middle, thinning to the edges
  (h(x, y) = H (1 - u^4 / 2)(1 - v^4 / 2), u = 2x / L), resting on a plate at z = 0.
- face: a tissue layer 12-25 mm thick with a nose and two cheek bumps over a dome-shaped
  rigid skull z_s(x, y); the inner (skull-side) surface is glued.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from itertools import permutations

import numpy as np

PILLOW = {"L": 0.12, "H": 0.06}
FACE = {"W": 0.10, "Hy": 0.12, "dome": 0.025, "ax": 0.08, "ay": 0.11, "t0": 0.012,
        "nose": (0.0125, 0.0, -0.005, 0.010, 0.022), "cheek": (0.006, 0.032, -0.015, 0.016, 0.018)}
JITTER = 0.2                    # of a cell, interior nodes only


@dataclass
class SolidMesh:
    """Nodes X (N, 3), tetrahedra (E, 4) with positive volume, and the grid they came from."""
    X: np.ndarray
    tets: np.ndarray
    grid: tuple                       # (nx, ny, nz) cells
    shape: str
    ijk: np.ndarray                   # (N, 3) grid index of each node
    Bm: np.ndarray = field(init=False)        # (E, 3, 3) inverse rest edge matrices
    G: np.ndarray = field(init=False)         # (E, 4, 3) shape gradients: F = sum_a x_a G_a^T
    volume: np.ndarray = field(init=False)    # (E,)
    faces: np.ndarray = field(init=False)     # (F, 3) boundary triangles, outward
    face_kind: np.ndarray = field(init=False)  # (F,) "top" (probe-able skin), "bottom" (plate/skull), "side"

    def __post_init__(self):
        Dm = edge_matrix(self.X, self.tets)
        self.volume = np.linalg.det(Dm) / 6.0
        if np.any(self.volume <= 0):
            raise ValueError("world mesh: a tetrahedron has non-positive volume")
        self.Bm = np.linalg.inv(Dm)
        G = np.zeros((len(self.tets), 4, 3))
        G[:, 1:, :] = self.Bm                  # F_ij = sum_k Ds_ik Bm_kj
        G[:, 0, :] = -self.Bm.sum(axis=1)
        self.G = G
        self.faces = boundary_faces(self.tets)
        k = self.ijk[self.faces][:, :, 2]
        nz = self.grid[2]
        kind = np.full(len(self.faces), "side", dtype=object)
        kind[(k == nz).all(axis=1)] = "top"
        kind[(k == 0).all(axis=1)] = "bottom"
        self.face_kind = kind.astype(str)

    @property
    def n(self) -> int:
        return len(self.X)

    def lumped_mass(self, density: float) -> np.ndarray:
        return density * np.bincount(self.tets.ravel(), np.repeat(self.volume / 4, 4), self.n)

    def surface_nodes(self, kind: str) -> np.ndarray:
        return np.unique(self.faces[self.face_kind == kind])


def edge_matrix(X, tets):
    """Ds = [x1 - x0, x2 - x0, x3 - x0] per tetrahedron (E, 3, 3), edges as columns."""
    x = X[tets]
    return np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to one tetrahedron only, oriented outward (tets of positive volume)."""
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.ravel()] == 1]


def grid_tets(nx: int, ny: int, nz: int):
    """(ijk (N, 3), tets (E, 4)): six tetrahedra per cell sharing the cell's (0,0,0)-(1,1,1) diagonal."""
    ijk = np.stack(np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), np.arange(nz + 1), indexing="ij"),
                   -1).reshape(-1, 3)
    index = lambda i, j, k: (i * (ny + 1) + j) * (nz + 1) + k        # noqa: E731
    c = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij"), -1).reshape(-1, 3)
    tets = []
    for p in permutations(range(3)):
        e0, e1 = np.eye(3, dtype=int)[p[0]], np.eye(3, dtype=int)[p[1]]
        corners = [np.zeros(3, int), e0, e0 + e1, np.ones(3, int)]
        tets.append(np.stack([index(*(c + q).T) for q in corners], axis=1))
    return ijk, np.concatenate(tets).astype(np.int64)


def pillow_height(x, y, L=PILLOW["L"], H=PILLOW["H"]):
    u, v = 2 * x / L, 2 * y / L
    return H * (1 - 0.5 * u ** 4) * (1 - 0.5 * v ** 4)


def skull_height(x, y, f=FACE):
    return f["dome"] * (1 - (x / f["ax"]) ** 2 - (y / f["ay"]) ** 2)


def face_thickness(x, y, f=FACE):
    """t0 plus a nose ridge and two cheek bumps (Gaussian), 12-25 mm."""
    a, x0, y0, sx, sy = f["nose"]
    t = f["t0"] + a * np.exp(-((x - x0) / sx) ** 2 - ((y - y0) / sy) ** 2)
    a, x0, y0, sx, sy = f["cheek"]
    return t + a * np.exp(-((np.abs(x) - x0) / sx) ** 2 - ((y - y0) / sy) ** 2)


def grid_size(shape: str, elements: int) -> tuple[int, int, int]:
    """Cells per axis giving about `elements` tetrahedra (6 per cell) with near-cubic cells."""
    cells = max(int(elements), 48) / 6.0
    if shape == "pillow":
        aspect = (1.0, 1.0, 0.5)          # 120 x 120 x 60 mm
    else:
        aspect = (1.0, FACE["Hy"] / FACE["W"], 0.2)
    s = (cells / np.prod(aspect)) ** (1 / 3)
    return tuple(max(2, int(round(a * s))) for a in aspect)


def specimen_mesh(shape: str, elements: int, rng: np.random.Generator) -> SolidMesh:
    """The world mesh of `shape` ("pillow" or "face") with about `elements` tetrahedra."""
    if shape not in ("pillow", "face"):
        raise ValueError(f"world.shape: {shape!r} is not one of 'pillow', 'face'")
    nx, ny, nz = grid_size(shape, elements)
    ijk, tets = grid_tets(nx, ny, nz)
    q = ijk / np.array([nx, ny, nz], float)
    interior = ((ijk > 0) & (ijk < [nx, ny, nz])).all(axis=1)
    jitter = rng.uniform(-JITTER, JITTER, q.shape) / np.array([nx, ny, nz])
    q = q + np.where(interior[:, None], jitter, 0.0)
    if shape == "pillow":
        L = PILLOW["L"]
        x, y = (q[:, 0] - 0.5) * L, (q[:, 1] - 0.5) * L
        z = q[:, 2] * pillow_height(x, y)
    else:
        x, y = (q[:, 0] - 0.5) * FACE["W"], (q[:, 1] - 0.5) * FACE["Hy"]
        z = skull_height(x, y) + q[:, 2] * face_thickness(x, y)
    X = np.column_stack([x, y, z])
    vol = np.linalg.det(edge_matrix(X, tets))
    tets = np.where((vol < 0)[:, None], tets[:, [0, 2, 1, 3]], tets)
    return SolidMesh(X, tets, (nx, ny, nz), shape, ijk)


def vertex_normals(X: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit normals of the surface `faces` at every node (zero off the surface)."""
    a, b, c = X[faces[:, 0]], X[faces[:, 1]], X[faces[:, 2]]
    fn = np.cross(b - a, c - a)
    n = np.zeros_like(X)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def locate_above(X: np.ndarray, faces: np.ndarray, xy) -> tuple[int, np.ndarray]:
    """(triangle, barycentric weights) of the height-field surface `faces` straight above (x, y)."""
    a, b, c = (X[faces[:, k], :2] for k in range(3))
    p = np.asarray(xy, float)
    d = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok = np.abs(d) > 1e-18
    d = np.where(ok, d, 1.0)
    l0 = ((b[:, 1] - c[:, 1]) * (p[0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (p[1] - c[:, 1])) / d
    l1 = ((c[:, 1] - a[:, 1]) * (p[0] - c[:, 0]) + (a[:, 0] - c[:, 0]) * (p[1] - c[:, 1])) / d
    bary = np.column_stack([l0, l1, 1 - l0 - l1])
    inside = ok & (bary.min(axis=1) >= -1e-9)
    if not inside.any():
        raise ValueError(f"site_m {list(map(float, xy))} is not above the specimen's top surface")
    f = int(np.flatnonzero(inside)[np.argmax(bary[inside].min(axis=1))])
    return f, np.clip(bary[f], 0.0, 1.0) / np.clip(bary[f], 0.0, 1.0).sum()
