"""Boundary conditions of a solid: supports (plate plane, glued skull) and the rigid disc probe.

A condition is a set of rows d . u_v = g on vertex displacements u_v (d unit). They are
eliminated exactly: per constrained vertex an orthonormal frame splits u_v into the prescribed
part (along the rows) and free tangential coordinates, u = u_g + R_f y, and the reduced system
R_f^T K R_f y = R_f^T (f - K u_g) is solved (eq. (4) with F_other the support reactions).

The probe is the measured rigid disc (tip = disc centre, axis into the specimen): outer-surface
vertices under its footprint that would cross the disc plane are put on it (u . a = (tip - X) . a,
unilateral: a vertex the disc would pull is released; tangentially frictionless or stuck). The
FSR force is then a prediction, sum of the contact reactions along the axis, compared with the
reading in the fit's residual: the positions alone cannot tell the stiffness scale.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ddsim import sparse
from ddsim.solve import factorize


@dataclass
class Rows:
    """Constraint rows d . u_v = g."""
    vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    directions: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __add__(self, other):
        return Rows(np.concatenate([self.vertices, other.vertices]),
                    np.concatenate([self.directions, other.directions]),
                    np.concatenate([self.values, other.values]))


@dataclass
class Reduction:
    """u = u_g + Rf @ y: the prescribed part and the free coordinates' basis (3V x nf, orthonormal columns)."""
    u_g: np.ndarray
    Rf: sp.csr_matrix
    constrained: np.ndarray         # (V,) bool, vertex has at least one row

    def structure(self, K):
        """The pattern of R_f^T K R_f from K's pattern alone (ones; |R_f|): what the values of any
        matrix on K's pattern reduce into. The product of the values drops an entry that sums to
        exactly zero (a regular mesh's K has such entries where a tangent has none). Symmetric with
        its diagonal when K's pattern is."""
        ones = sp.csr_matrix((np.ones(len(K.indices)), K.indices, K.indptr), shape=K.shape)
        R = abs(self.Rf)
        return R.T @ ones @ R

    def reduce(self, K, f=None, fmt="csc"):
        """Reduced matrix (in `fmt`: SuperLU's csc, PARDISO's csr) and right-hand side R_f^T K R_f,
        R_f^T (f - K u_g)."""
        A = (self.Rf.T @ K @ self.Rf).asformat(fmt)
        rhs = -(self.Rf.T @ (K @ self.u_g))
        if f is not None:
            rhs = rhs + self.Rf.T @ f
        return A, rhs


def reduction(n_vertices, rows: Rows) -> Reduction:
    """Exact elimination of the rows; on a vertex, rows dependent on earlier ones are dropped."""
    V = n_vertices
    D = np.zeros((V, 3, 3))
    g = np.zeros((V, 3))
    count = np.zeros(V, np.int64)
    vs = np.asarray(rows.vertices, np.int64)
    dirs = np.asarray(rows.directions, float).reshape(-1, 3)
    vals = np.asarray(rows.values, float)
    # the j-th row of every vertex at once (vertices are independent; a vertex's rows keep their
    # order): Gram-Schmidt against its rows so far (D's unset rows are 0, so they drop out)
    order = np.argsort(vs, kind="stable")
    sv = vs[order]
    start = np.searchsorted(sv, sv, side="left")
    rank = np.empty(len(vs), np.int64)
    rank[order] = np.arange(len(vs)) - start
    for j in range(int(rank.max(initial=-1)) + 1):
        i = np.nonzero(rank == j)[0]
        v, d = vs[i], dirs[i]
        ok = count[v] < 3
        v, d, val = v[ok], d[ok], vals[i][ok]
        proj = np.einsum("vki,vi->vk", D[v], d)
        r = d - np.einsum("vk,vki->vi", proj, D[v])
        nr = np.linalg.norm(r, axis=1)
        dep = nr >= 1e-6                              # dependent on the vertex's earlier rows: dropped
        v, r, nr, proj, val = v[dep], r[dep], nr[dep], proj[dep], val[dep]
        k = count[v]
        D[v, k] = r / nr[:, None]
        # the prescribed value along the orthonormalized row keeps d . u = val
        g[v, k] = (val - np.einsum("vk,vk->v", proj, g[v])) / nr
        count[v] = k + 1
    u_g = np.einsum("vk,vki->vi", g, D).reshape(-1)
    # free directions: the orthogonal complement of each vertex's rows (the identity when none)
    free = np.zeros((V, 3, 3))
    mask = np.zeros((V, 3), bool)
    free[count == 0] = np.eye(3)
    mask[count == 0] = True
    for k in (1, 2):
        sel = np.nonzero(count == k)[0]
        if len(sel):
            P = np.eye(3)[None] - np.einsum("vri,vrj->vij", D[sel, :k], D[sel, :k])
            _, U = np.linalg.eigh(P)                  # eigenvalues 0 (k times), then 1: the complement
            free[sel, :3 - k] = np.swapaxes(U[:, :, k:], 1, 2)
            mask[sel, :3 - k] = True
    vi, ki = np.nonzero(mask)
    data = free[vi, ki]                               # (nf, 3)
    # without the exact zeros (a free vertex's identity has two per column), which every product
    # with R_f would carry: the reduced K and the tangents' reductions cost a third less
    c, i = np.nonzero(data)
    Rf = sp.csr_matrix((data[c, i], (3 * vi[c] + i, c)), shape=(3 * V, len(vi)))
    return Reduction(u_g, Rf, count > 0)


# --- supports ---------------------------------------------------------------------------------

def support_rows(X, supports, tol, glued=None):
    """Rows of the plane supports (vertices within `tol` of the plane, inside its edge) and of glued
    vertices: `fixed`, `contact` (one-sided in the rig, but the base does not slip and lift-off is
    not modelled here) and glued vertices hold all three components, `sliding` the normal one, plus,
    when nothing is held in all three components, the in-plane pins of `pin_in_plane`."""
    out = Rows()
    held = False
    slide = None
    for s in supports:
        n = np.asarray(s.normal, float)
        d = (X - np.asarray(s.point, float)) @ n
        on = np.abs(d) <= tol
        if s.edge_point is not None:
            on &= (X - np.asarray(s.edge_point)) @ np.asarray(s.edge_normal) <= 0
        v = np.nonzero(on)[0]
        if s.mode in ("fixed", "contact"):     # contact: no slip in-plane (the rig's static friction), no lift-off
            out = out + _fixed(v)
            held = held or len(v) > 0
        else:
            out = out + Rows(v, np.tile(n, (len(v), 1)), np.zeros(len(v)))
            if slide is None and len(v) >= 2:
                slide = (v, n)
    if glued is not None and len(glued):
        out = out + _fixed(np.asarray(glued, np.int64))
        held = True
    if not held and slide is not None:
        out = out + pin_in_plane(X, *slide)
    return out


def pin_in_plane(X, v, n):
    """Rows removing the rigid slide and spin of a body on a frictionless plane (normal n): the base
    vertex nearest the base's centroid held in-plane, the one farthest from it held across the line
    between them (the rig pins two base nodes the same way; the reactions of these rows are zero
    in exact equilibrium, so they only fix the null space)."""
    P = X[v]
    a = v[np.argmin(np.linalg.norm(P - P.mean(0), axis=1))]
    b = v[np.argmax(np.linalg.norm(P - X[a], axis=1))]
    t1, t2 = _tangents(np.asarray(n, float))
    e = X[b] - X[a]
    e = e - (e @ n) * n
    across = np.cross(n, e / np.linalg.norm(e))
    return Rows(np.array([a, a, b]), np.array([t1, t2, across]), np.zeros(3))


def _fixed(v, values=None):
    v = np.asarray(v, np.int64)
    g = np.zeros((len(v), 3)) if values is None else np.asarray(values).reshape(len(v), 3)
    return Rows(np.repeat(v, 3), np.tile(np.eye(3), (len(v), 1)), g.ravel())


# --- the disc probe ---------------------------------------------------------------------------

def _tangents(a):
    t = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    t /= np.linalg.norm(t)
    return t, np.cross(a, t)


@dataclass
class Disc:
    """The rigid disc at one frame: centre `tip`, unit `axis` into the specimen, `radius`."""
    tip: np.ndarray
    axis: np.ndarray
    radius: float
    stick: bool = False
    margin: float = 0.0             # m: vertices this far beyond the rim still count as under the disc

    def candidates(self, X, normals, boundary):
        """Outer-surface vertices under the footprint (widened by `margin`), facing the probe."""
        r = X - self.tip
        lateral = np.linalg.norm(r - np.outer(r @ self.axis, self.axis), axis=1)
        return np.nonzero(boundary & (lateral <= self.radius + self.margin) & (normals @ self.axis < -0.2))[0]

    def gap(self, x):
        """Signed penetration (tip - x) . a of positions x (> 0: on the probe's side of the disc plane)."""
        return (self.tip - x) @ self.axis

    def rows(self, X, active):
        v = np.asarray(active, np.int64)
        a = self.axis
        rows = Rows(v, np.tile(a, (len(v), 1)), -(X[v] - self.tip) @ a)
        if self.stick:
            for t in _tangents(a):
                rows = rows + Rows(v, np.tile(t, (len(v), 1)), np.zeros(len(v)))
        return rows


def disc_force(f, active, axis):
    """Axial force of the disc on the specimen: the sum of the contact reactions along the axis (N)."""
    return float(np.sum(f.reshape(-1, 3)[np.asarray(active, np.int64)] @ axis))


@dataclass
class LinearSolution:
    u: np.ndarray                   # (V, 3)
    active: list                    # per disc, active vertex indices
    force: np.ndarray               # per disc, axial force (N)
    reduction: Reduction
    lu: object                      # factorization of the reduced matrix
    iterations: int = 1


def _factor_analysed(red, K, A):
    """A = R_f^T K R_f factored on the reduction's analysed pattern (ddsim.sparse, slot 0; the
    nonlinear solve's tangents on the same reduction take the last slot and skip the analysis),
    or by SuperLU where PARDISO perturbs a pivot or fails."""
    red.pattern = sparse.Pattern(red.structure(K), slots=2, symmetric=True)
    try:
        fac = red.pattern.factor(A, 0)
        if fac.perturbed == 0:
            return fac
    except RuntimeError:
        pass
    return factorize(A)


def solve_linear(K, X, base: Rows, discs, candidates, active=None, max_active=12, tol=1e-9, analysed=False):
    """Quasi-static linear solve x = K^-1 (F_ext + F_other) + x0 (eq. 4), with the unilateral discs
    found by an active-set loop (start: the vertices beyond the disc plane at rest). `analysed`:
    each reduction's pattern is analysed for the nonlinear solve that starts from this one
    (`_factor_analysed`); linear solves alone keep SuperLU, cheaper without the analysis."""
    V = len(X)
    if active is None:
        active = [c[d.gap(X[c]) > 0] for d, c in zip(discs, candidates)]
        fixed_set = False
    else:
        fixed_set = True
    for it in range(1, max_active + 1):
        rows = base
        for d, a in zip(discs, active):
            rows = rows + d.rows(X, a)
        red = reduction(V, rows)
        A, rhs = red.reduce(K, fmt="csr" if analysed else "csc")
        lu = _factor_analysed(red, K, A) if analysed else factorize(A)
        u = red.u_g + red.Rf @ lu.solve(rhs)
        if analysed and not np.all(np.isfinite(u)):
            lu = factorize(A)
            u = red.u_g + red.Rf @ lu.solve(rhs)
        if fixed_set:
            break
        f = K @ u
        x = X + u.reshape(-1, 3)
        changed = False
        new = []
        for d, a, c in zip(discs, active, candidates):
            fa = f.reshape(-1, 3)[a] @ d.axis
            keep = a[fa >= -1e-12 * max(1.0, np.abs(fa).max(initial=0))]
            if len(keep) < len(a):          # release the most pulling vertex first? all at once is stable here
                changed = True
            free = np.setdiff1d(c, keep)
            add = free[d.gap(x[free]) > tol * max(1.0, d.radius)]
            if len(add):
                changed = True
            new.append(np.union1d(keep, add).astype(np.int64))
        if not changed or it == max_active:     # active stays the set that u, red and lu are of
            break
        active = new
    f = K @ u
    force = np.array([disc_force(f, a, d.axis) for d, a in zip(discs, active)])
    return LinearSolution(u.reshape(-1, 3), active, force, red, lu, it)
