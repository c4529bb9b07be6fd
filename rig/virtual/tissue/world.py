"""The physics of the virtual tissue rig: a heterogeneous, strain-stiffening, compressible
neo-Hookean solid on the world's own tetrahedral mesh, pushed by rigid disc probes, held by a
plate or glued to a skull, under gravity; quasi-static Newton solves with line search.

Energy density (per unit rest volume), s = I1 - 3 - 2 ln J >= 0 (zero for rigid motions):

    psi(F) = mu/2 s + lambda/2 (ln J)^2 + mu alpha / (2 beta) (exp(beta s) - 1 - beta s)

The first two terms are the compressible neo-Hookean of Bonet & Wood (small-strain Lame
parameters mu, lambda, i.e. the E and nu a linear model fits at small strain, notes sec. 4
"Material Representation"); the third is O(s^2), so it leaves the small-strain stiffness alone
and stiffens the material at large strain (the nonlinearity the notes' per-strain E captures).
A stiff ellipsoidal inclusion multiplies mu and lambda (heterogeneity).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ddsim.solve import newton

from .mesh import SolidMesh

G_ABS = 9.81
EXP_CAP = 60.0                          # beta s is capped here so exp() never overflows

PRESETS = {
    "foam_pillow": {"youngs_modulus_Pa": 25e3, "poisson_ratio": 0.25, "density_kg_m3": 40.0,
                    "stiffening": {"alpha": 2.0, "beta": 4.0},
                    "inclusion": {"center_m": [0.018, -0.015, 0.032], "radii_m": [0.022, 0.026, 0.014],
                                  "stiffness_ratio": 4.0, "width_rel": 0.1}},
    # the effect-free base of the diagnosis tests (docs/diagnose.md, "Solid specimens"): the foam
    # without stiffening or inclusion; world.effects add them back at a seeded magnitude
    "homogeneous_foam": {"youngs_modulus_Pa": 25e3, "poisson_ratio": 0.25, "density_kg_m3": 40.0,
                         "stiffening": {"alpha": 0.0, "beta": 4.0}, "inclusion": None},
    "face_tissue": {"youngs_modulus_Pa": 8e3, "poisson_ratio": 0.45, "density_kg_m3": 1050.0,
                    "stiffening": {"alpha": 1.5, "beta": 6.0},
                    "inclusion": {"center_m": [0.03, -0.015, 0.03], "radii_m": [0.014, 0.012, 0.006],
                                  "stiffness_ratio": 5.0, "width_rel": 0.1}},
}


def load_truth(truth, shape: str) -> dict:
    """The truth's parameters: a preset name, or {preset: NAME, ...overrides} (nested dicts merge)."""
    if truth is None:
        truth = "foam_pillow" if shape == "pillow" else "face_tissue"
    if isinstance(truth, str):
        truth = {"preset": truth}
    name = truth.get("preset", "foam_pillow" if shape == "pillow" else "face_tissue")
    if name not in PRESETS:
        raise ValueError(f"world.truth.preset: {name!r} is not one of {sorted(PRESETS)}")
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in PRESETS[name].items()}
    for k, v in truth.items():
        if k == "preset":
            continue
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    nu = float(out["poisson_ratio"])
    if not (-1.0 < nu < 0.5) or out["youngs_modulus_Pa"] <= 0:
        raise ValueError(f"world.truth: youngs_modulus_Pa > 0 and -1 < poisson_ratio < 0.5 needed, got {out}")
    return out


def lame(E, nu):
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def inclusion_factor(truth: dict, points: np.ndarray) -> np.ndarray:
    """Stiffness multiplier at points: stiffness_ratio inside the ellipsoid, 1 outside, a smooth
    tanh step of relative width width_rel across its surface."""
    inc = truth.get("inclusion")
    if not inc:
        return np.ones(len(points))
    d = np.linalg.norm((np.asarray(points) - inc["center_m"]) / np.asarray(inc["radii_m"]), axis=1)
    step = 0.5 * (1 - np.tanh((d - 1) / float(inc.get("width_rel", 0.1))))
    return 1 + (float(inc["stiffness_ratio"]) - 1) * step


def element_parameters(truth: dict, mesh: SolidMesh):
    """(mu, lambda, alpha, beta) per element, the inclusion evaluated at the element centroid."""
    mu, lam = lame(float(truth["youngs_modulus_Pa"]), float(truth["poisson_ratio"]))
    f = inclusion_factor(truth, mesh.X[mesh.tets].mean(axis=1))
    st = truth.get("stiffening") or {"alpha": 0.0, "beta": 1.0}
    n = len(mesh.tets)
    return mu * f, lam * f, np.full(n, float(st["alpha"])), np.full(n, float(st["beta"]))


def psi_terms(F, mu, lam, alpha, beta, hessian=True):
    """psi (E,), P = dpsi/dF (E, 3, 3) and C = dP/dF (E, 3, 3, 3, 3) of the module's energy;
    psi is +inf (P, C zero) where J <= 0."""
    J = np.linalg.det(F)
    ok = J > 0
    Fs = np.where(ok[:, None, None], F, np.eye(3))
    Finv = np.linalg.inv(Fs)
    FinvT = np.swapaxes(Finv, 1, 2)
    lnJ = np.log(np.where(ok, J, 1.0))
    s = np.einsum("eij,eij->e", Fs, Fs) - 3 - 2 * lnJ
    bs = np.minimum(beta * s, EXP_CAP)
    ex = np.exp(bs)
    psi = 0.5 * mu * s + 0.5 * lam * lnJ ** 2 + mu * alpha / (2 * beta) * (ex - 1 - bs)
    g1 = 0.5 * mu * (1 + alpha * (ex - 1))                 # d psi / d s
    g2 = 0.5 * mu * alpha * beta * ex                      # d2 psi / d s2
    ds = 2 * Fs - 2 * FinvT
    P = g1[:, None, None] * ds + (lam * lnJ)[:, None, None] * FinvT
    psi = np.where(ok, psi, np.inf)
    P = np.where(ok[:, None, None], P, 0.0)
    if not hessian:
        return psi, P, None
    I = np.eye(3)
    cross = np.einsum("ejk,eli->eijkl", Finv, Finv)        # -d(F^-T)_ij / dF_kl
    C = (g2[:, None, None, None, None] * np.einsum("eij,ekl->eijkl", ds, ds)
         + g1[:, None, None, None, None] * (2 * np.einsum("ik,jl->ijkl", I, I)[None] + 2 * cross)
         + lam[:, None, None, None, None] * np.einsum("eij,ekl->eijkl", FinvT, FinvT)
         - (lam * lnJ)[:, None, None, None, None] * cross)
    C = np.where(ok[:, None, None, None, None], C, 0.0)
    return psi, P, C


def deformation_gradient(mesh: SolidMesh, x: np.ndarray) -> np.ndarray:
    """F = sum_a x_a G_a^T per tetrahedron (E, 3, 3)."""
    return np.einsum("eai,eaj->eij", x[mesh.tets], mesh.G)


class Elastic:
    """Elastic energy of the world mesh, its gradient and sparse Hessian (analytic)."""

    def __init__(self, mesh: SolidMesh, truth: dict):
        self.mesh = mesh
        self.params = element_parameters(truth, mesh)
        dofs = (3 * mesh.tets[:, :, None] + np.arange(3)).reshape(len(mesh.tets), 12)
        self.dofs = dofs
        self.rows = np.repeat(dofs, 12, axis=1).ravel()
        self.cols = np.tile(dofs, (1, 12)).ravel()

    def __call__(self, x: np.ndarray, hessian=True):
        m = self.mesh
        F = deformation_gradient(m, x)
        psi, P, C = psi_terms(F, *self.params, hessian=hessian)
        E = float(m.volume @ psi)
        if not np.isfinite(E):
            return np.inf, None, None
        f = m.volume[:, None, None] * np.einsum("eij,eaj->eai", P, m.G)   # (E, 4, 3)
        g = np.bincount(self.dofs.ravel(), f.ravel(), 3 * m.n)
        if not hessian:
            return E, g, None
        CG = np.einsum("eijkl,ebl->eijkb", C, m.G)
        K = m.volume[:, None, None, None, None] * np.einsum("eaj,eijkb->eaibk", m.G, CG)
        H = sp.csr_matrix((K.reshape(-1), (self.rows, self.cols)), shape=(3 * m.n, 3 * m.n))
        return E, g, H


# --- contact ------------------------------------------------------------------------

def disc_distance(p: np.ndarray, tip: np.ndarray, axis: np.ndarray, radius: float, rim: float,
                  hessian: bool = False):
    """Signed distance phi (n,) from points p to a rigid probe disc, its gradient (n, 3) and, with
    `hessian`, its Hessian (n, 3, 3).

    The probe is a cylinder of `radius` ending at the disc face through `tip` (normal `axis`,
    pointing into the specimen) with its front edge rounded to radius `rim`, extending back
    along -axis: the Minkowski sum of a core cylinder (radius - rim, face at -rim) and a ball.
    phi < 0 inside the probe; the gradient points out of it (frictionless contact normal).
    In (r, h) (radial, axial) phi = |(max(r - r0, 0), max(h + rim, 0))| - rim; by the fillet the
    Hessian is (I - u u^T - (r0 / r) P_theta) / dist, P_theta the projector on the hoop direction."""
    y = p - tip
    h = y @ axis
    q = y - h[:, None] * axis
    r = np.linalg.norm(q, axis=1)
    e_r = np.divide(q, r[:, None], out=np.zeros_like(q), where=r[:, None] > 1e-15)
    r0 = radius - rim
    dr, dh = np.maximum(r - r0, 0.0), np.maximum(h + rim, 0.0)
    out = (dr > 0) | (dh > 0)
    dist = np.hypot(dr, dh)
    safe = np.where(dist > 0, dist, 1.0)
    grad = np.where(out[:, None], (dr / safe)[:, None] * e_r + (dh / safe)[:, None] * axis, 0.0)
    # inside the core (deeper than the rim behind the face): out through the face, along the axis
    # (the material came in through the face; leaving by the side wall would wrap it round the disc)
    grad = np.where(out[:, None], grad, axis)
    sd = np.where(out, dist, h + rim)
    if not hessian:
        return sd - rim, grad
    rs = np.where(r > 1e-15, r, 1.0)
    P_theta = np.eye(3) - np.outer(axis, axis) - np.einsum("ni,nj->nij", e_r, e_r)
    fillet = (dr > 0) & (dh > 0)
    H = np.where(fillet[:, None, None],
                 (np.eye(3) - np.einsum("ni,nj->nij", grad, grad) - (r0 / rs)[:, None, None] * P_theta)
                 / safe[:, None, None], 0.0)
    wall = (dr > 0) & (dh == 0)                         # beside the cylinder: phi = r - radius
    H = np.where(wall[:, None, None], P_theta / rs[:, None, None], H)
    return sd - rim, grad, H


class SurfaceSamples:
    """Quadrature points on surface triangles (a barycentric lattice of `m` per edge): contact is
    integrated over the surface, finer than the nodes, so a 10 mm disc meets many points."""

    def __init__(self, X: np.ndarray, faces: np.ndarray, m: int = 4):
        ij = [(i, j) for i in range(m) for j in range(m - i)]
        bary = np.array([[(i + 1 / 3) / m, (j + 1 / 3) / m, 1 - (i + j + 2 / 3) / m] for i, j in ij])
        up = [(i, j) for i in range(m) for j in range(m - i - 1)]
        bary = np.vstack([bary, [[(i + 2 / 3) / m, (j + 2 / 3) / m, 1 - (i + j + 4 / 3) / m] for i, j in up]])
        a, b, c = X[faces[:, 0]], X[faces[:, 1]], X[faces[:, 2]]
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        self.faces = faces
        self.bary = bary                                          # (S, 3), m^2 sub-triangles
        self.weight = np.repeat(area / len(bary), len(bary))     # rest area per sample
        self.tri = np.repeat(np.arange(len(faces)), len(bary))
        self.b = np.tile(bary, (len(faces), 1))                  # (F*S, 3)

    def points(self, x: np.ndarray) -> np.ndarray:
        return np.einsum("sk,skd->sd", self.b, x[self.faces[self.tri]])


def smooth_square(t: np.ndarray, delta: float):
    """q(t) = max(0, t)^2 with its kink at 0 smoothed over [0, delta] (C2): t^3 / (3 delta) there,
    t^2 - delta t + delta^2 / 3 beyond; returns q, q', q''."""
    t = np.asarray(t, float)
    ramp = t < delta
    q = np.where(ramp, np.maximum(t, 0) ** 3 / (3 * delta), t * t - delta * t + delta * delta / 3)
    q1 = np.where(ramp, np.maximum(t, 0) ** 2 / delta, 2 * t - delta)
    q2 = np.where(ramp, 2 * np.maximum(t, 0) / delta, 2.0)
    return q, q1, q2


class Probe:
    """Frictionless unilateral contact of a rigid disc probe, augmented Lagrangian per surface
    sample: w/(2k) (q(lam - k phi) - lam^2), q = max(0, .)^2 smoothed over pressures below
    `delta` (so Newton sees a continuous Hessian), k in Pa/m, lam the sample's contact pressure
    (Pa) from the previous outer iteration (lam = 0: a penalty)."""

    def __init__(self, samples: SurfaceSamples, radius: float, rim: float, k: float, delta: float):
        self.s, self.radius, self.rim, self.k, self.delta = samples, radius, rim, k, delta
        self.tip = np.zeros(3)
        self.axis = np.array([0.0, 0.0, -1.0])
        self.lam = np.zeros(len(samples.weight))
        self.project = True
        self.curvature = True

    def gap(self, x: np.ndarray):
        return disc_distance(self.s.points(x), self.tip, self.axis, self.radius, self.rim)

    def pressure(self, x: np.ndarray) -> np.ndarray:
        phi, _ = self.gap(x)
        return 0.5 * smooth_square(self.lam - self.k * phi, self.delta)[1]

    def update_multipliers(self, x: np.ndarray) -> float:
        """lam <- the pressure at x; returns the largest penetration (m) at x."""
        phi, _ = self.gap(x)
        self.lam = 0.5 * smooth_square(self.lam - self.k * phi, self.delta)[1]
        return float(max(0.0, -phi.min()))

    def terms(self, x: np.ndarray, n_dof: int, hessian=True):
        s = self.s
        phi, grad = self.gap(x)
        t = self.lam - self.k * phi                                # trial pressure
        act = np.flatnonzero(t > 0)
        g = np.zeros(n_dof)
        w = s.weight
        E = float(-(w * self.lam ** 2).sum() / (2 * self.k))
        if act.size == 0:
            return E, g, (sp.csr_matrix((n_dof, n_dof)) if hessian else None), 0.0
        q, q1, q2 = smooth_square(t[act], self.delta)
        E += float((w[act] * q).sum() / (2 * self.k))
        fs = (0.5 * w[act] * q1)[:, None] * grad[act]             # force on the specimen at the sample
        nodes = s.faces[s.tri[act]]                                # (A, 3)
        b = s.b[act]
        dofs = (3 * nodes[:, :, None] + np.arange(3)).reshape(len(act), 9)
        g = np.bincount(dofs.ravel(), (-b[:, :, None] * fs[:, None, :]).ravel(), n_dof)
        axial = float(fs.sum(axis=0) @ self.axis)
        if not hessian:
            return E, g, None, axial
        # d2/dx2 of w q(lam - k phi) / (2k): (w k q'' / 2) grad grad^T - (w q' / 2) Hess(phi)
        nn = np.einsum("a,ai,aj->aij", 0.5 * self.k * w[act] * q2, grad[act], grad[act])
        if self.curvature:          # off: Gauss-Newton, slower near the end but never cycles at the rim
            _, _, Hphi = disc_distance(self.s.points(x)[act], self.tip, self.axis, self.radius, self.rim, True)
            nn = nn - (0.5 * w[act] * q1)[:, None, None] * Hphi
        if self.project:            # for Newton: each sample's 3x3 block made positive semi-definite
            lam_, vec = np.linalg.eigh(nn)
            nn = np.einsum("aij,aj,akj->aik", vec, np.maximum(lam_, 0.0), vec)
        blk = np.einsum("ak,al,aij->akilj", b, b, nn).reshape(len(act), 9, 9)
        H = sp.csr_matrix((blk.ravel(), (np.repeat(dofs, 9, axis=1).ravel(), np.tile(dofs, (1, 9)).ravel())),
                          shape=(n_dof, n_dof))
        return E, g, H, axial


def plate_terms(x: np.ndarray, nodes: np.ndarray, k: float, n_dof: int):
    """One-sided plate z >= 0: 1/2 k min(z, 0)^2 per node (k in N/m)."""
    z = x[nodes, 2]
    pen = np.minimum(z, 0.0)
    E = float(0.5 * k * (pen * pen).sum())
    g = np.zeros(n_dof)
    g[3 * nodes + 2] = k * pen
    d = np.zeros(n_dof)
    d[3 * nodes + 2] = np.where(z < 0, k, 0.0)
    return E, g, sp.diags(d)


class Scene:
    """The solid in its world: which dofs are held, the body force, the probe, the plate."""

    def __init__(self, mesh: SolidMesh, truth: dict, gravity: np.ndarray, support: str,
                 probe: Probe | None = None, plate_k: float | None = None):
        self.mesh, self.elastic, self.probe, self.support = mesh, Elastic(mesh, truth), probe, support
        n = mesh.n
        self.n_dof = 3 * n
        self.f_ext = np.outer(mesh.lumped_mass(float(truth["density_kg_m3"])), gravity).ravel()
        held = np.zeros((n, 3), bool)
        base = mesh.surface_nodes("bottom")
        self.plate_nodes = np.empty(0, np.int64)
        if support in ("fixed", "glued"):
            held[base] = True
        elif support == "contact":
            # one-sided along the plate's normal (the specimen may lift off); the base does not
            # slip (static friction; a frictionless base would slide away from an oblique poke)
            held[base, :2] = True
            self.plate_nodes = np.arange(n)
        elif support == "sliding":
            held[base, 2] = True
            # frictionless: pin the rigid motions in the plate's plane (two base nodes)
            X = mesh.X[base]
            c = base[np.argmin(np.linalg.norm(X[:, :2], axis=1))]
            e = base[np.argmin(np.linalg.norm(X[:, :2] - [X[:, 0].max(), 0.0], axis=1))]
            held[c, :2] = True
            held[e, 1] = True
        else:
            raise ValueError(f"world.plate: {support!r} is not one of 'contact', 'sliding', 'fixed'")
        self.free = np.flatnonzero(~held.ravel())
        E_mod = float(truth["youngs_modulus_Pa"])
        h = np.cbrt(mesh.volume.mean() * 6)
        self.plate_k = plate_k if plate_k is not None else 1e4 * E_mod * h

    def energy(self, x: np.ndarray, hessian=True):
        """Total energy (elastic - f_ext . u + contact penalties), gradient, Hessian, axial force."""
        E, g, H = self.elastic(x, hessian)
        if not np.isfinite(E):
            return np.inf, None, None, 0.0
        u = (x - self.mesh.X).ravel()
        E -= float(self.f_ext @ u)
        g = g - self.f_ext
        axial = 0.0
        if self.plate_nodes.size:
            Ep, gp, Hp = plate_terms(x, self.plate_nodes, self.plate_k, self.n_dof)
            E, g = E + Ep, g + gp
            H = H + Hp if hessian else H
        if self.probe is not None:
            Ec, gc, Hc, axial = self.probe.terms(x, self.n_dof, hessian)
            E, g = E + Ec, g + gc
            H = H + Hc if hessian else H
        return E, g, H, axial

    def solve(self, x0: np.ndarray, tol: float, label: str = "", max_iter: int = 40):
        """Equilibrium from x0 (held dofs stay where x0 has them): Newton with line search."""
        free = self.free
        base = x0.ravel().copy()

        def fun(y):
            x = base.copy()
            x[free] = y
            E, g, H, _ = self.energy(x.reshape(-1, 3))
            if not np.isfinite(E):
                return np.inf, np.zeros_like(y), None
            return E, g[free], H.tocsr()[free][:, free]

        y, info = newton(fun, base[free], tol=tol, max_iter=max_iter, max_step=2e-3, label=label)
        if not info.converged and self.probe is not None:
            # the rim's curvature makes the Hessian jump where a quadrature point crosses the edge of
            # the fillet, and Newton can cycle there: finish with the Gauss-Newton contact Hessian
            self.probe.curvature = False
            try:
                y, more = newton(fun, y, tol=tol, max_iter=4 * max_iter, max_step=2e-3, label=label)
            finally:
                self.probe.curvature = True
            more.iterations += info.iterations
            info = more
        x = base.copy()
        x[free] = y
        return x.reshape(-1, 3), info
