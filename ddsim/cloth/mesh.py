"""Triangle meshes of rectangular cloth samples in material coordinates, and their topology."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class ClothMesh:
    uv: np.ndarray          # (V, 2) material coordinates (m), u = warp
    triangles: np.ndarray   # (F, 3) counter-clockwise in uv
    shape: tuple | None = None   # (nu+1, nv+1) when built on a grid: vertex id = i * (nv+1) + j
    rigid: np.ndarray | None = None   # (F,) bool: triangles a clip holds rigidly (hinge_dual_areas)

    @property
    def n_vertices(self) -> int:
        return len(self.uv)

    def areas(self) -> np.ndarray:
        a, b, c = (self.uv[self.triangles[:, k]] for k in range(3))
        d1, d2 = b - a, c - a
        return 0.5 * (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])

    def vertex_areas(self) -> np.ndarray:
        """Lumped (one third of each incident triangle) rest area per vertex."""
        out = np.zeros(self.n_vertices)
        np.add.at(out, self.triangles.ravel(), np.repeat(self.areas() / 3.0, 3))
        return out

    def edges(self) -> np.ndarray:
        e = np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        return np.unique(e, axis=0)

    def hinges(self, with_triangles: bool = False):
        """Interior edges as (i, j, k, l): edge (i, j), opposite vertex k in one triangle, l in the other.
        With `with_triangles`, also the (n, 2) indices of those two triangles."""
        t = self.triangles
        half = np.concatenate([t[:, [0, 1, 2]], t[:, [1, 2, 0]], t[:, [2, 0, 1]]])
        owner = np.tile(np.arange(len(t)), 3)
        key = np.sort(half[:, :2], axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, half, owner = key[order], half[order], owner[order]
        same = np.all(key[1:] == key[:-1], axis=1)
        a, b = half[:-1][same], half[1:][same]
        h = np.column_stack([a[:, 0], a[:, 1], a[:, 2], b[:, 2]])
        if with_triangles:
            return h, np.column_stack([owner[:-1][same], owner[1:][same]])
        return h

    def boundary_vertices(self) -> np.ndarray:
        e = np.sort(self.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        u, cnt = np.unique(e, axis=0, return_counts=True)
        return np.unique(u[cnt == 1])


def rigid_triangles(triangles: np.ndarray, groups) -> np.ndarray:
    """(F,) bool: triangles whose three vertices are all in one of `groups` (the vertex ids each
    clip holds, which move with it as one rigid body)."""
    owner = np.full(int(triangles.max()) + 1, -1)
    for k, ids in enumerate(groups):
        owner[np.asarray(ids, dtype=np.int64)] = k
    o = owner[triangles]
    return (o[:, 0] >= 0) & (o[:, 0] == o[:, 1]) & (o[:, 1] == o[:, 2])


def hinge_dual_areas(areas: np.ndarray, pair: np.ndarray, rigid=None) -> np.ndarray:
    """A0 + A1 per hinge (its two triangles `pair`), except at a clamped edge (one triangle rigid,
    the other free): the bending lives on the free side only, so the free triangle's area. This is
    the half dual cell of a built-in end of a discrete elastica; with the full A0 + A1 the root
    hinge is twice as compliant and a cantilever's deflection converges only O(h) (36% too large
    at 17 segments, 0.85 bending lengths long)."""
    a = areas[pair]
    out = a.sum(1)
    if rigid is None:
        return out
    r = np.asarray(rigid, bool)[pair]
    return np.where(r[:, 0] & ~r[:, 1], a[:, 1], np.where(r[:, 1] & ~r[:, 0], a[:, 0], out))


def grid_mesh(width: float, height: float, nu: int, nv: int, pattern: str = "alternating",
              us=None, vs=None) -> ClothMesh:
    """Regular (nu+1) x (nv+1) grid over [0, width] x [0, height]; `pattern` picks the diagonals.

    "alternating" flips the diagonal in a checkerboard (less directional bias);
    "uniform" uses one diagonal direction everywhere. `us`, `vs` give the grid lines
    explicitly (a tensor-product grid that need not be uniform).
    """
    us = np.linspace(0.0, width, nu + 1) if us is None else np.asarray(us, float)
    vs = np.linspace(0.0, height, nv + 1) if vs is None else np.asarray(vs, float)
    nu, nv = len(us) - 1, len(vs) - 1
    U, V = np.meshgrid(us, vs, indexing="ij")
    uv = np.column_stack([U.ravel(), V.ravel()])
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a, b = i * (nv + 1) + j, (i + 1) * (nv + 1) + j
    c, d = b + 1, a + 1
    flip = ((i + j) % 2 == 1) if pattern == "alternating" else np.zeros_like(i, bool)
    t1 = np.where(flip[..., None], np.stack([a, b, d], -1), np.stack([a, b, c], -1))
    t2 = np.where(flip[..., None], np.stack([b, c, d], -1), np.stack([a, c, d], -1))
    tris = np.stack([t1, t2], axis=2).reshape(-1, 3)
    return ClothMesh(uv, tris.astype(np.int64), (nu + 1, nv + 1))


def conforming_lines(lo: float, hi: float, n: int, required, even: bool = False) -> np.ndarray:
    """Grid lines over [lo, hi] through the `required` coordinates (clip edges), h = (hi - lo) / n;
    required lines within 0.2 h of an end are dropped. By default n uniform lines with the required
    ones inserted, dropping uniform lines closer than 0.4 h to a required one. With `even`, each
    stretch between consecutive lines of [lo, required..., hi] is divided evenly into
    round(length / h) cells instead: the inserted lines leave thin columns (down to 0.4 h) beside a
    clamp's edge, where hinges bend with another stiffness than in square cells, and on a clamped
    cantilever fitted at 10 divisions an effect-free diagnosis named a heterogeneity (47% gain)
    there. Membrane fits keep the default: even cells moved the Wang biaxial grids and their
    grid-refinement check enough to leave C_vv at eps 0 undetermined (tests/test_wang_fit.py)."""
    h = (hi - lo) / n
    req = sorted(float(r) for r in required if lo + 0.2 * h < r < hi - 0.2 * h)
    if not even:
        base = np.linspace(lo, hi, n + 1)
        keep = [x for x in base if not req or np.min(np.abs(np.array(req) - x)) > 0.4 * h or x in (lo, hi)]
        return np.unique(np.concatenate([keep, req]))
    stops = [lo] + [r for i, r in enumerate(req) if i == 0 or r > req[i - 1]] + [hi]
    out = [np.array([lo])]
    for a, b in zip(stops[:-1], stops[1:]):
        out.append(np.linspace(a, b, max(1, int(np.floor((b - a) / h + 0.5))) + 1)[1:])
    return np.concatenate(out)


def jittered(grid: ClothMesh, rng: np.random.Generator, fixed=((), ()), amount: float = 0.25) -> ClothMesh:
    """The tensor grid `grid` with every vertex moved by up to `amount` of its neighbouring gaps per
    axis (boundary vertices only along their edge, vertices on a `fixed[axis]` line not across it),
    Delaunay-triangulated: a statistically isotropic mesh. On a grid the discrete-shells hinges of
    a fold along a grid line all lie on that line, so an edge-angle bending table acts as its one
    row there, while on an irregular mesh every direction takes part; the two disagree by 10-30 %
    in a drape's plateau stiffness and refining either does not close it (docs/cloth.md). The
    vertex order and `shape` are the grid's (a vertex keeps its grid id)."""
    from scipy.spatial import Delaunay
    nu, nv = grid.shape
    uv = grid.uv.reshape(nu, nv, 2)
    lines = (uv[:, 0, 0], uv[0, :, 1])
    step = np.zeros((nu, nv, 2))
    for k, n in ((0, nu), (1, nv)):
        g = np.diff(lines[k])
        gap = np.minimum(np.r_[g[0], g], np.r_[g, g[-1]])             # the smaller neighbouring gap
        free = ~np.isin(np.round(lines[k], 12), np.round(np.asarray(fixed[k], float), 12))
        free[[0, -1]] = False                                       # the boundary keeps its place across
        s = np.where(free, gap, 0.0)
        step[..., k] = s[:, None] if k == 0 else s[None, :]
    out = (uv + rng.uniform(-amount, amount, uv.shape) * step).reshape(-1, 2)
    tri = Delaunay(out).simplices.astype(np.int64)
    a, b, c = out[tri[:, 0]], out[tri[:, 1]], out[tri[:, 2]]
    area2 = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    tri = np.where((area2 < 0)[:, None], tri[:, [0, 2, 1]], tri)
    h2 = np.ptp(lines[0]) / (nu - 1) * np.ptp(lines[1]) / (nv - 1)
    tri = tri[np.abs(area2) > 1e-9 * h2]          # qhull may emit flat slivers on straight lines
    if np.unique(tri).size != len(out):
        raise ValueError("jittered mesh: a vertex is in no triangle")
    return ClothMesh(out, tri, grid.shape)


def locate(mesh: ClothMesh, points_uv: np.ndarray, chunk: int = 256):
    """Triangle index and barycentric coordinates of each uv point (nearest triangle if outside)."""
    a, b, c = (mesh.uv[mesh.triangles[:, k]] for k in range(3))
    Tinv = np.linalg.inv(np.stack([b - a, c - a], axis=-1))      # (F, 2, 2)
    tri = np.empty(len(points_uv), dtype=np.int64)
    w = np.empty((len(points_uv), 3))
    for s in range(0, len(points_uv), chunk):        # chunks bound the (P, F) work arrays
        p = points_uv[s:s + chunk]
        lam = np.einsum("fij,pfj->pfi", Tinv, p[:, None, :] - a[None])
        bary = np.concatenate([1 - lam.sum(-1, keepdims=True), lam], axis=-1)
        t = bary.min(-1).argmax(1)
        tri[s:s + chunk] = t
        w[s:s + chunk] = bary[np.arange(len(p)), t]
    w = np.clip(w, 0, None)
    w /= w.sum(1, keepdims=True)
    return tri, w


def interpolation_matrix(mesh: ClothMesh, points_uv: np.ndarray):
    """Sparse (P, V) matrix S with S @ x = positions of the uv points on the deformed mesh."""
    import scipy.sparse as sp
    tri, w = locate(mesh, points_uv)
    rows = np.repeat(np.arange(len(points_uv)), 3)
    cols = mesh.triangles[tri].ravel()
    return sp.csr_matrix((w.ravel(), (rows, cols)), shape=(len(points_uv), mesh.n_vertices))
