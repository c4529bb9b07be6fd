"""A measured solid experiment on the fitter's tet mesh: markers embedded in tets, supports, and
per frame the measured disc (tip, axis, radius), its force reading and the observed markers."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ddsim.tissue import bc, fem

FORCE_FLOOR_N = 1e-3        # N: force residual scale when a bundle states no force noise
POSITION_FLOOR_M = 5e-5     # m: position residual scale when a bundle states no position noise


@dataclass
class Body:
    """The fitter's discretization with its surface data."""
    mesh: fem.TetMesh
    faces: np.ndarray           # boundary triangles, outward
    normals: np.ndarray         # (V, 3) outward vertex normals (0 inside)
    boundary: np.ndarray        # (V,) bool
    L: sp.csr_matrix            # element Laplacian
    size: float                 # bounding-box diagonal (m)
    edge: float = 0.0           # mean boundary edge length (m)

    @property
    def X(self):
        return self.mesh.X


def body(X, tets) -> Body:
    mesh = fem.tet_mesh(X, tets)
    faces, _ = fem.boundary_faces(mesh.tets)
    boundary = np.zeros(len(X), bool)
    boundary[np.unique(faces)] = True
    P = mesh.X[faces]
    edge = float(np.mean(np.linalg.norm(P - np.roll(P, 1, axis=1), axis=-1)))
    return Body(mesh, faces, fem.vertex_normals(mesh.X, faces), boundary, fem.element_laplacian(mesh.tets),
                float(np.linalg.norm(np.ptp(mesh.X, axis=0))), edge)


def embed(mesh: fem.TetMesh, P, chunk=256):
    """Barycentric embedding of points P (M, 3) in the tet that contains them (or the nearest one,
    clipped to it): S (3M x 3V) with marker displacement = S u."""
    P = np.asarray(P, float)
    T = mesh.X[mesh.tets]
    Dm = np.stack([T[:, 1] - T[:, 0], T[:, 2] - T[:, 0], T[:, 3] - T[:, 0]], axis=-1)
    Dinv = np.linalg.inv(Dm)
    best_t = np.zeros(len(P), np.int64)
    best_b = np.zeros((len(P), 4))
    for s in range(0, len(P), chunk):
        p = P[s:s + chunk]
        l = np.einsum("nij,mnj->mni", Dinv, p[:, None, :] - T[None, :, 0])      # (m, n, 3)
        b = np.concatenate([1 - l.sum(-1, keepdims=True), l], axis=-1)         # (m, n, 4)
        score = b.min(-1)
        # outside every tet: rank by distance to the tet's centroid among those nearly containing it
        t = np.argmax(score, axis=1)
        best_t[s:s + chunk] = t
        best_b[s:s + chunk] = b[np.arange(len(p)), t]
    best_b = np.clip(best_b, 0, None)
    best_b /= best_b.sum(1, keepdims=True)
    M = len(P)
    rows = (3 * np.arange(M)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)   # (M, 4, 3)
    cols = 3 * mesh.tets[best_t][:, :, None] + np.arange(3)[None, None, :]
    vals = np.repeat(best_b[:, :, None], 3, axis=2)
    return sp.csr_matrix((vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * M, 3 * mesh.n_vertices))


@dataclass
class Frame:
    index: int
    discs: list                 # bc.Disc per probe
    candidates: list            # per probe, candidate contact vertices
    force: np.ndarray           # (n_probes,) measured axial force (N)
    obs: np.ndarray             # (M, 3) observed markers, NaN where missed
    mask: np.ndarray            # (M,) observed
    depth: float                # largest rest penetration of the disc (m), for plots and ordering


@dataclass
class Experiment:
    name: str
    role: str
    type: str
    frames: list
    S: sp.csr_matrix
    marker_rest: np.ndarray     # (M, 3)
    base: bc.Rows               # support rows
    sigma_x: float
    force_rel: float
    force_offset: float
    meta: dict = field(default_factory=dict)

    def sigma_force(self, F):
        return np.sqrt((self.force_rel * np.abs(F)) ** 2 + self.force_offset ** 2 + FORCE_FLOOR_N ** 2)

    slide: np.ndarray | None = None     # (M, 3, k) marker displacements of the free rigid modes, or None

    def predict(self, u):
        return self.marker_rest + (self.S @ np.asarray(u).ravel()).reshape(-1, 3)

    def _slide_projector(self, sel):
        G = self.slide[sel].reshape(-1, self.slide.shape[-1])          # (3m, k)
        return G, np.linalg.pinv(G)

    def misfit(self, u, fr, sel=None):
        """(m, 3) simulated minus observed markers over `sel` (default: the observed ones), with the
        specimen's free rigid slide on a frictionless plate removed by least squares on the same
        markers: no model predicts where a body that nothing holds in-plane slides to (the rig
        pins two base nodes the bundle does not name)."""
        sel = fr.mask if sel is None else sel
        d = (self.predict(u) - fr.obs)[sel]
        if self.slide is None or not sel.any():
            return d
        G, Gp = self._slide_projector(sel)
        v = d.ravel()
        return (v - G @ (Gp @ v)).reshape(-1, 3)

    def project_rows(self, Jm, sel):
        """Marker rows of a Jacobian (3m, p) with the same slide projection as `misfit`."""
        if self.slide is None or not sel.any():
            return Jm
        G, Gp = self._slide_projector(sel)
        return Jm - G @ (Gp @ Jm)


def glued_vertices(body_: Body, surface, tol):
    """Boundary tet vertices within `tol` of a bundle's glued surface `surface` = (points (V, 3),
    triangles (F, 3)): the triangles whose vertices are all glued, sampled every tol / 2 (the tet
    mesh is a remesh, its vertices are not the bundle's)."""
    from scipy.spatial import cKDTree
    if surface is None:
        return np.zeros(0, np.int64)
    P, F = surface
    if len(F) == 0:
        return np.zeros(0, np.int64)
    A, B, C = P[F[:, 0]], P[F[:, 1]], P[F[:, 2]]
    edge = max(float(np.max(np.linalg.norm(np.stack([B - A, C - B, A - C]), axis=-1))), tol)
    k = int(np.ceil(2 * edge / tol))
    i, j = np.meshgrid(np.arange(k + 1), np.arange(k + 1), indexing="ij")
    ok = i + j <= k
    a, b = i[ok] / k, j[ok] / k
    pts = (A[:, None] + a[None, :, None] * (B - A)[:, None] + b[None, :, None] * (C - A)[:, None]).reshape(-1, 3)
    cand = np.nonzero(body_.boundary)[0]
    d, _ = cKDTree(pts).query(body_.X[cand])
    return cand[d <= 1.2 * tol]


def slide_modes(X, supports, glued, markers, tol):
    """Marker displacement modes (M, 3, 3) of the rigid motions a `sliding` (frictionless) plate
    leaves free (in-plane translations, spin about the normal through the base's centroid), or None
    when something holds the body in-plane (a fixed or no-slip contact plate, a glued skull)."""
    plane = next((s for s in supports if s.mode == "sliding"), None)
    if plane is None or any(s.mode != "sliding" for s in supports) or len(glued):
        return None
    n = np.asarray(plane.normal, float)
    on = np.abs((X - np.asarray(plane.point, float)) @ n) <= tol
    c = X[on].mean(0)
    t1, t2 = bc._tangents(n)
    M = len(markers)
    return np.stack([np.tile(t1, (M, 1)), np.tile(t2, (M, 1)), np.cross(n, markers - c)], axis=-1)


def experiment(bundle, body_: Body, frames=None, stick=False, support_tol=None, glued=None, contact_margin=0.0):
    """Build an Experiment from a solid bundle on `body_`; `frames`: indices to keep (default all
    frames where a probe touches)."""
    name = bundle.experiment["name"]
    if bundle.markers is None or bundle.markers.rest_xyz is None:
        raise ValueError(f"{name}: a solid bundle needs markers with rest_xyz (markers.rest_xyz)")
    if not bundle.probes:
        raise ValueError(f"{name}: a solid bundle needs at least one probe (probes)")
    tol = support_tol if support_tol is not None else 2e-3 * body_.size
    held = glued_vertices(body_, glued, tol)
    base = bc.support_rows(body_.X, bundle.supports, tol, held)
    if len(base.vertices) == 0:
        raise ValueError(f"{name}: no tet vertex lies on a support (supports, tolerance {tol:.2e} m)")
    m = bundle.markers
    slide = slide_modes(body_.X, bundle.supports, held, np.asarray(m.rest_xyz, float), tol)
    S = embed(body_.mesh, m.rest_xyz)
    out = []
    for f in range(bundle.n_frames) if frames is None else frames:
        discs, cands, forces, depth = [], [], [], 0.0
        for p in bundle.probes:
            d = bc.Disc(np.asarray(p.tip[f], float), np.asarray(p.axis[f], float), float(p.radius_m), stick,
                        contact_margin * body_.edge)
            c = d.candidates(body_.X, body_.normals, body_.boundary)
            discs.append(d)
            cands.append(c)
            forces.append(float(p.force_N[f]))
            if len(c):
                depth = max(depth, float(np.max(d.gap(body_.X[c]))))
        obs = np.asarray(m.observed[f], float)
        out.append(Frame(f, discs, cands, np.asarray(forces), obs, np.all(np.isfinite(obs), axis=1), depth))
    if frames is None:
        out = [fr for fr in out if fr.depth > 0]
    noise = bundle.noise
    return Experiment(name, bundle.experiment.get("role", "fit"), bundle.experiment.get("type", "probe"), out, S,
                      np.asarray(m.rest_xyz, float), base,
                      max(float(noise.get("position_m", 0.0)), POSITION_FLOOR_M),
                      float(noise.get("force_rel", 0.0)), float(noise.get("force_offset_N", 0.0)), slide=slide)
