"""The three membrane-bending combinations of Miguel et al. 2012 (notes ch. 5):

- "spring":           spring membrane (warp, weft, shear springs) + spring bending (skip springs)
- "soft_constraints": Baraff & Witkin stretch/shear conditions + discrete shells bending
- "stvk":             diagonalized St.VK (no Poisson coupling) + discrete shells bending

Every model has the same five stiffness curves, each interpolated from control
points (ddsim.cloth.curves), so the energy is E(x) = sum_curves sum_j c_j E_j(x).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ddsim import geometry as geo
from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.mesh import ClothMesh, hinge_dual_areas

CURVES = ("stretch_warp", "stretch_weft", "shear", "bend_warp", "bend_weft")
MODELS = ("spring", "soft_constraints", "stvk")
ALL_MODELS = MODELS + ("wang",)        # "wang": ddsim.cloth.wang (tabulated membrane, its own curves)
MEMBRANE = CURVES[:3]
BENDING = CURVES[3:]

# What each model's curves are functions of (documented in the fit json).
MEASURES = {
    "spring": {"stretch_warp": "spring strain l/l0-1", "stretch_weft": "spring strain l/l0-1",
               "shear": "diagonal spring strain l/l0-1", "bend_warp": "skip-spring strain l/l0-1",
               "bend_weft": "skip-spring strain l/l0-1"},
    "soft_constraints": {"stretch_warp": "stretch condition |F_u|-1", "stretch_weft": "stretch condition |F_v|-1",
                         "shear": "shear condition F_u.F_v", "bend_warp": "hinge curvature theta/d (1/m)",
                         "bend_weft": "hinge curvature theta/d (1/m)"},
    "stvk": {"stretch_warp": "Green strain G_uu", "stretch_weft": "Green strain G_vv",
             "shear": "engineering shear 2 G_uv", "bend_warp": "hinge curvature theta/d (1/m)",
             "bend_weft": "hinge curvature theta/d (1/m)"},
}
UNITS = {"stretch_warp": "N/m", "stretch_weft": "N/m", "shear": "N/m", "bend_warp": "N m", "bend_weft": "N m"}
UNITS_SPRING_BEND = "N/m"


@dataclass
class Term:
    """One energy term: sum_e weight_e Psi_curve(measure_e - rest_e) over elements `elems`."""
    curve: str
    elems: np.ndarray                  # (n, k) vertex ids; terms sharing this array are assembled together
    weight: np.ndarray                 # (n,)
    measure: object                    # x -> (eps, grad (n, 3k), hess (n, 3k, 3k))
    rest: np.ndarray | float = 0.0


@dataclass
class ClothModel:
    name: str
    mesh: ClothMesh
    terms: list
    curves: dict                       # curve -> StiffnessCurve
    values: dict                       # curve -> (n_knots,) control-point values
    warp_angle: float = 0.0
    _pattern: dict = field(default_factory=dict, repr=False)

    @property
    def n_dof(self) -> int:
        return 3 * self.mesh.n_vertices

    def _groups(self, x, hessian=True):
        """Evaluate every term once: yields (term, eps, grad, hess) with the element measures cached
        (hess None when not asked for and the measure can skip it)."""
        cache = {}
        for t in self.terms:
            key = id(t.measure)
            if key not in cache:
                lazy = not hessian and getattr(t.measure, "lazy_hessian", False)
                cache[key] = t.measure(x, hessian=False) if lazy else t.measure(x)
            eps, g, h = cache[key]
            yield t, eps - t.rest, g, h

    def _scatter(self, elems, H):
        return scatter_index(self._pattern, elems)

    def membrane_terms(self):
        """The membrane's strain terms (what the diagnosis' friction and viscosity act on)."""
        return [t for t in self.terms if t.curve in MEMBRANE]

    def reweighted(self, fn) -> "ClothModel":
        """The model with every element's weight times fn(uv centres of the elements (n, 2)) (n,)."""
        terms = [replace(t, weight=t.weight * fn(self.mesh.uv[t.elems].mean(1))) for t in self.terms]
        return ClothModel(self.name, self.mesh, terms, self.curves, self.values, self.warp_angle, self._pattern)

    def gradient_columns(self, x, fn):
        """Energy gradients (3V, m) of the m models whose element weights are times fn(uv centres
        (n, 2)) (n, m), column j for fn's column j: what reweighted(fn_j).energy(x)[1] gives, from
        one evaluation of the element stresses."""
        out = None
        for t, eps, g, _ in self._groups(x, hessian=False):
            _, d1, _ = self.curves[t.curve].basis(eps)
            s1 = t.weight * (d1 @ np.asarray(self.values[t.curve]))
            B = np.asarray(fn(self.mesh.uv[t.elems].mean(1)), float)
            dof = self._scatter(t.elems, None)[2].ravel()
            A = sp.csr_matrix((np.ones(len(dof)), (dof, np.arange(len(dof)))), shape=(self.n_dof, len(dof)))
            col = A @ ((s1[:, None] * B)[:, None, :] * g[:, :, None]).reshape(len(dof), B.shape[1])
            out = col if out is None else out + col
        return out

    def _csr_pattern(self, groups):
        """The CSR structure of the Hessian summed over element groups (built once per group set):
        (indptr, indices, slot, nnz), slot the CSR position of every local Hessian entry in the
        order of the groups' (n, 3k, 3k) blocks. Built from the vertex-pair pattern (3x3 blocks),
        whose rows are sorted, so no sort over the dof entries is needed."""
        key = ("csr",) + tuple(id(e) for e in groups)
        if key not in self._pattern:
            V = self.mesh.n_vertices
            pairs = [(e[:, :, None].astype(np.int64) * V + e[:, None, :]).ravel() for e in groups]
            uniq, inv = np.unique(np.concatenate(pairs), return_inverse=True)
            a, b = uniq // V, uniq % V
            deg = np.bincount(a, minlength=V)
            off = np.concatenate([[0], np.cumsum(deg)])            # first pair of each row vertex
            # rows 3a+i hold 3 deg[a] entries: columns 3b + j of a's neighbours b in order
            indptr = np.concatenate([[0], np.cumsum(np.repeat(3 * deg, 3))]).astype(np.int64)
            # expand the pair order (a, b) -> row-major dof order (a, i, b, j)
            rank = np.arange(len(uniq)) - off[a]
            i3, j3 = np.arange(3)[:, None], np.arange(3)[None, :]
            pos = 9 * off[a][:, None, None] + 3 * i3 * deg[a][:, None, None] + 3 * rank[:, None, None] + j3
            cols = np.empty(len(uniq) * 9, np.int64)
            cols[pos.ravel()] = np.broadcast_to(3 * b[:, None, None] + j3, pos.shape).ravel()
            slots, start = [], 0
            for e, p in zip(groups, pairs):
                k = e.shape[1]
                q = inv[start:start + len(p)].reshape(len(e), k, 1, k, 1)
                start += len(p)
                va = e[:, :, None, None, None]
                s = (9 * off[va] + 3 * np.arange(3)[None, None, :, None, None] * deg[va]
                     + 3 * (q - off[va]) + np.arange(3)[None, None, None, None, :])
                slots.append(s.reshape(-1))
            slot = np.concatenate(slots)
            nnz = 9 * len(uniq)
            itype = np.int32 if nnz < 2 ** 31 else np.int64
            self._pattern[key] = (indptr.astype(itype), cols.astype(itype), slot.astype(itype), nnz)
        return self._pattern[key]

    def energy(self, x, values=None, hessian=True, extra=None):
        """Internal energy, gradient (3V,) and sparse Hessian (3V, 3V) at positions x (V, 3).
        extra: optional (term, eps) -> None or (energy, dE/deps (n,), d2E/deps2 (n,)) of a further
        density of the term's strain (the diagnosis' friction and viscosity), assembled with it."""
        values = self.values if values is None else values
        E = 0.0
        # sum the stresses of terms sharing a measure first: one outer product per measure
        per = {}
        for t, eps, g, h in self._groups(x, hessian):
            psi, d1, d2 = self.curves[t.curve].basis(eps)
            c = np.asarray(values[t.curve])
            w = t.weight
            E += float(w @ (psi @ c))
            s1, s2 = w * (d1 @ c), (w * (d2 @ c) if hessian else 0.0)
            more = extra(t, eps) if extra is not None else None
            if more is not None:
                E += more[0]
                s1 = s1 + more[1]
                if hessian:
                    s2 = s2 + more[2]
            key = (id(t.elems), id(g))
            if key not in per:
                per[key] = [t.elems, g, h, 0.0, 0.0]
            per[key][3] = per[key][3] + s1
            if hessian:
                per[key][4] = per[key][4] + s2
        acc = {}
        for elems, g, h, s1, s2 in per.values():
            a = acc.setdefault(id(elems), [elems, 0.0, [], [], []])
            a[1] = a[1] + s1[:, None] * g
            if hessian:
                a[2].append(g), a[3].append(s2), a[4].append(s1[:, None, None] * h)
        for a in acc.values():
            if hessian:
                # sum_m s2_m g_m g_m^T as one batched product (n, 3k, M) @ (n, M, 3k)
                G = np.stack(a[2], axis=1)
                Hl = np.matmul((G * np.stack(a[3], axis=1)[:, :, None]).transpose(0, 2, 1), G)
                for hs in a[4]:
                    Hl += hs
                a[2] = Hl
        grad = np.zeros(self.n_dof)
        for elems, gl, *_ in acc.values():
            grad += np.bincount(self._scatter(elems, None)[2].ravel(), weights=gl.ravel(), minlength=self.n_dof)
        if not hessian:
            return E, grad, None
        groups = [a[0] for a in acc.values()]
        indptr, indices, slot, nnz = self._csr_pattern(groups)
        data, start = np.zeros(nnz), 0
        for a in acc.values():
            m = a[2].size
            data += np.bincount(slot[start:start + m], weights=a[2].ravel(), minlength=nnz)
            start += m
        H = sp.csr_matrix((data, indices, indptr), shape=(self.n_dof, self.n_dof))
        H.has_sorted_indices = True
        return E, grad, H

    def basis_gradients(self, x, curves=None):
        """dg/dc: for each curve, the (3V, n_knots) derivative of the internal force gradient
        with respect to its control-point values (E is linear in them)."""
        out = {}
        for t, eps, g, _ in self._groups(x, hessian=False):
            if curves is not None and t.curve not in curves:
                continue
            _, d1, _ = self.curves[t.curve].basis(eps)
            nk = self.curves[t.curve].n
            M = out.setdefault(t.curve, np.zeros((self.n_dof, nk)))
            dof = self._scatter(t.elems, None)[2].ravel()
            wd = t.weight[:, None] * d1
            for j in range(nk):
                M[:, j] += np.bincount(dof, weights=(wd[:, j:j + 1] * g).ravel(), minlength=self.n_dof)
        return out

    def basis_energies(self, x, curves=None):
        """E_j(x) per curve: the energy of each control point's basis (for probes)."""
        out = {}
        for t, eps, _, _ in self._groups(x, hessian=False):
            if curves is not None and t.curve not in curves:
                continue
            psi, _, _ = self.curves[t.curve].basis(eps)
            out[t.curve] = out.get(t.curve, 0.0) + t.weight @ psi
        return out

    def with_values(self, values) -> "ClothModel":
        return ClothModel(self.name, self.mesh, self.terms, self.curves, dict(values), self.warp_angle, self._pattern)

    def with_curves(self, curves, values) -> "ClothModel":
        return ClothModel(self.name, self.mesh, self.terms, dict(curves), dict(values), self.warp_angle, self._pattern)


def scatter_index(cache, elems):
    """(rows, cols, dof) of the local (3k, 3k) blocks of elements `elems` (n, k) in the 3V system,
    kept in `cache` under the array's id (element arrays are built once per model)."""
    key = id(elems)
    if key not in cache:
        dof = (3 * elems[:, :, None] + np.arange(3)).reshape(len(elems), -1)
        m = dof.shape[1]
        cache[key] = (np.repeat(dof, m, axis=1).ravel(), np.tile(dof, (1, m)).ravel(), dof)
    return cache[key]


def _warp_frame(uv, warp_angle):
    c, s = np.cos(warp_angle), np.sin(warp_angle)
    return uv @ np.array([[c, -s], [s, c]])       # rotate by -warp_angle: warp -> u


def _measure(fn, *args, constant_hessian=False):
    """x -> fn(x, *args) as a Term measure that can skip its Hessian (hessian=False); a Hessian that
    does not depend on x (Green strains are quadratic in x) is computed once and shared."""
    held = []

    def meas(x, hessian=True):
        if not hessian:
            return fn(x, *args, hessian=False)
        if not constant_hessian:
            return fn(x, *args)
        if not held:
            held.append(fn(x, *args)[2])
        eps, g, _ = fn(x, *args, hessian=False)
        return eps, g, held[0]
    meas.lazy_hessian = True
    return meas


def _hinge_terms(mesh, uvw, areas):
    """Discrete shells (Grinspun et al. 2003; notes ch. 5): W = sum_e k (theta_e - theta_e0)^2 |e| / h_e,
    h_e a third of the mean height of the edge's triangles. The stiffness curve is a function of the
    hinge curvature kappa_e = theta_e / d_e (d_e = 2 (A0 + A1) / (3 |e|), the distance between the
    triangles' centroids), which unlike theta does not change with the mesh resolution."""
    hinges, pair = mesh.hinges(with_triangles=True)
    e = uvw[hinges[:, 1]] - uvw[hinges[:, 0]]
    le2 = np.einsum("ni,ni->n", e, e)
    a01 = hinge_dual_areas(areas, pair, mesh.rigid)
    d = 2.0 * a01 / (3.0 * np.sqrt(le2))
    # constant k: k theta^2 |e|/h_e = 2 Psi(theta) * 3|e|^2/(A0+A1) = w Psi(kappa) with w below
    w = 2.0 * 3.0 * le2 / a01 * d ** 2
    beta = np.arctan2(e[:, 1], e[:, 0])

    def meas(x, hessian=True):
        if not hessian:
            th, g = geo.dihedral_angle(x, hinges)
            return th / d, g / d[:, None], None
        th, g, h = geo.dihedral(x, hinges)
        return th / d, g / d[:, None], h / d[:, None, None]
    meas.lazy_hessian = True
    return [Term("bend_warp", hinges, w * np.sin(beta) ** 2, meas),
            Term("bend_weft", hinges, w * np.cos(beta) ** 2, meas)]


def build_model(name: str, mesh: ClothMesh, warp_angle: float = 0.0, curves=None, values=None) -> ClothModel:
    """Assemble the energy terms of model `name` on `mesh` (uv in the sample frame)."""
    if name == "wang":              # Wang et al. 2011 tables (ddsim.cloth.wang): same interface
        from ddsim.cloth.wang import build_wang
        return build_wang(mesh, warp_angle, curves, values)
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; expected one of {MODELS + ('wang',)}")
    uvw = _warp_frame(mesh.uv, warp_angle)
    tris = mesh.triangles
    areas = np.abs(mesh.areas())
    terms = []

    if name in ("stvk", "soft_constraints"):
        beta = geo.shape_coefficients(uvw, tris)
        if name == "stvk":
            mu = _measure(geo.green_diag, tris, beta, 0, constant_hessian=True)
            mv = _measure(geo.green_diag, tris, beta, 1, constant_hessian=True)
        else:
            mu = _measure(geo.column_stretch, tris, beta, 0)
            mv = _measure(geo.column_stretch, tris, beta, 1)
        ms = _measure(geo.green_shear, tris, beta, constant_hessian=True)
        terms += [Term("stretch_warp", tris, areas, mu), Term("stretch_weft", tris, areas, mv),
                  Term("shear", tris, areas, ms)]
        terms += _hinge_terms(mesh, uvw, areas)
    else:
        terms += _spring_terms(mesh, warp_angle)

    curves = curves or {c: StiffnessCurve([0.0]) for c in CURVES}
    values = values or default_values(name)
    return ClothModel(name, mesh, terms, dict(curves), {k: np.asarray(v, float) for k, v in values.items()}, warp_angle)


def _spring_terms(mesh, warp_angle):
    if mesh.shape is None:
        raise ValueError("the spring model needs a grid mesh (ddsim.cloth.mesh.grid_mesh)")
    if not np.isclose(np.cos(2 * warp_angle) ** 2, 1.0):
        raise ValueError("the spring model needs the warp along a grid axis (warp_angle 0 or 90 deg)")
    swap = not np.isclose(np.cos(warp_angle) ** 2, 1.0)
    nu, nv = mesh.shape
    vid = np.arange(nu * nv).reshape(nu, nv)
    uv = mesh.uv
    us, vs = uv[vid[:, 0], 0], uv[vid[0, :], 1]

    def strip(c):
        """Width each grid line stands for: half the gaps to its neighbours."""
        g = np.diff(c)
        return np.concatenate([[g[0] / 2], (g[:-1] + g[1:]) / 2, [g[-1] / 2]])

    wu, wv = strip(us), strip(vs)

    def springs(a, b, share):
        pairs = np.column_stack([a.ravel(), b.ravel()])
        l0 = np.linalg.norm(uv[pairs[:, 1]] - uv[pairs[:, 0]], axis=1)
        meas = _measure(geo.spring_strain, pairs, l0)
        return pairs, share.ravel(), meas

    # each spring stands for the area of material it spans times the strip it carries
    du, dv = np.diff(us), np.diff(vs)
    pu, wu_, mu = springs(vid[:-1, :], vid[1:, :], du[:, None] * wv[None, :])
    pv, wv_, mv = springs(vid[:, :-1], vid[:, 1:], wu[:, None] * dv[None, :])
    cell = du[:, None] * dv[None, :]
    d1 = springs(vid[:-1, :-1], vid[1:, 1:], 0.5 * cell)
    d2 = springs(vid[1:, :-1], vid[:-1, 1:], 0.5 * cell)
    bu = springs(vid[:-2, :], vid[2:, :], 0.5 * (du[:-1] + du[1:])[:, None] * wv[None, :])
    bv = springs(vid[:, :-2], vid[:, 2:], wu[:, None] * 0.5 * (dv[:-1] + dv[1:])[None, :])
    names_u, names_v = ("stretch_weft", "stretch_warp") if swap else ("stretch_warp", "stretch_weft")
    bend_u, bend_v = ("bend_weft", "bend_warp") if swap else ("bend_warp", "bend_weft")
    return [Term(names_u, pu, wu_, mu), Term(names_v, pv, wv_, mv),
            Term("shear", d1[0], d1[1], d1[2]), Term("shear", d2[0], d2[1], d2[2]),
            Term(bend_u, bu[0], bu[1], bu[2]), Term(bend_v, bv[0], bv[1], bv[2])]


def default_values(name):
    """Starting control-point values: plausible cloth magnitudes, refined by the fit."""
    if name == "spring":
        return {"stretch_warp": [200.0], "stretch_weft": [200.0], "shear": [50.0],
                "bend_warp": [20.0], "bend_weft": [20.0]}
    return {"stretch_warp": [200.0], "stretch_weft": [200.0], "shear": [30.0],
            "bend_warp": [2e-6], "bend_weft": [2e-6]}
