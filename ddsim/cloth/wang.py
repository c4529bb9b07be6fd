"""The data-driven cloth model of Wang, Ramamoorthi & O'Brien 2011 (notes ch. 5, "Approach 2"),
in a conservative form whose energy is linear in the table entries.

Membrane. The notes' 2D parameterization: sigma = C(eps_max, phi) eps, with C_uu, C_uv, C_vv, C_ss
tabulated over the maximum principal Green strain eps_max and its angle phi from u (the table of
../shared/data/wang2011: row 0 at eps_max = 0 for every angle, then one row per angle node at each
further strain node). Entries are ARCSim's t (N/m); the secant stress conjugate to
e = (G_uu, G_vv, gamma = 2 G_uv) is S = M(t) e with M = [[2t_uu, 2t_uv, 0], [2t_uv, 2t_vv, 0], [0, 0, t_s]]
(the shear term k_s G_uv^2 of ARCSim's *force*, k = 2t: our energy and force use the same one).

The conservative energy is the radial integral of that secant stress (the work along the
proportional path 0 -> e, on which eps_max scales and phi stays put):

    psi(e) = int_0^1 S(t e) . e dt = 2 sum_i H_i(m) q(e; T_i(phi)),   H_i(m) = int_0^1 t h_i(t m) dt,

with h_i the hat functions of the strain nodes (constant beyond the last one), m = eps_max, and
q(e; t) = t_uu G_uu^2 + 2 t_uv G_uu G_vv + t_vv G_vv^2 + t_s gamma^2 / 2. Its gradient is the force
(by construction; tests compare it with finite differences), it is linear in the entries (the fit's
exact derivative path applies), and along any proportional path its stress work equals the secant
model's: the uniaxial probes along u and v and the pure-shear probe return the table exactly
(K = 2 t_uu(m, 0), 2 t_vv(m, 90 deg), t_s(gamma / 2, 45 deg)).

Smoothing (each part of the definition; rig/virtual/materials.py WangEnergyMaterial repeats it):
- m = (G_uu + G_vv)/2 + |r|, r the half eigenvalue gap of G, with |r| rounded for |r| < DELTA_CONE
  (the cone of eps_max at isotropic strain), then m <- ramp(m, DELTA_RAMP) (C2, 0 at m <= 0, exact
  at m >= 2 DELTA_RAMP): the kink of H at m = 0 (biaxial compression) is rounded. Both are exact
  away from their small bands, so the table is reproduced at its nodes;
- the angle: a periodic C2 cubic spline through the angle nodes extended evenly to [-90, 90] deg
  (symmetric in phi, exact at the nodes, no kink at 0 and 90 deg where uniaxial tests sit);
- towards isotropic strain the angle weights fade into their mean over angles: mu = smoothstep(z),
  z = r^2 / (ISO_RATIO^2 (t^2 + r^2) + DELTA_ISO^2) with t = (e1 + e2)/2 (scale-free; mu = 1, i.e. exactly
  the spline, for every state with e2 <= 0 - uniaxial tests, pure shear - and partial for biaxial
  stretch). A conservative energy that depends on the principal direction varies as 1/r^2 near
  isotropy, where the direction is undefined; the fading bounds that.

Instabilities of rig/virtual/materials.py, and this form:
- the stress drop where the strain saturates (literal energy 1/2 e.M(t(e)).e): absent, H_i is C1 in
  m, the stress is continuous everywhere and constant-stiffness beyond the last node;
- the undefined principal direction at isotropy: faded (above), the energy is C2 there;
- the rotational (zig-zag) instability: in any conservative form, a stiffness that depends on the
  principal direction becomes a force: rotating a stretched strain changes psi by the angular
  variation of the table (a term 2 H_i e.T_i''(phi).e / (4 (e1 - e2)^2) in the shear stiffness), and
  moving a biaxial state out of the isotropic fading changes it by mu'(z) q(e; T_i - mean). These are
  properties of the table, not of the discretization (a table without angle dependence is convex
  wherever its nodes are positive definite and do not soften sharply), and no form with
  phi-dependent stiffness removes them for every table. What this form offers instead: the membrane
  tangent D(e; T) is *linear in the entries*, so "psi convex over the states a test reaches" is a
  set of linear matrix inequalities - a convex set of tables. `stability` gives the smallest
  eigenvalue and its derivative in the entries; the fit (ddsim/wang_fit.py) keeps it positive with
  penalty residuals, and the world's conservative truth refuses a table outside it. Measured on
  the shipped tables (smallest eigenvalue up to eps_max 0.05 / 0.1, N/m): 11oz-black-denim +48 / +42
  (stable as is); gray-interlock -109 / -271, ivory-rib-knit -43 / -170, camel-ponte-roma -45 / -140,
  white-swim-solid -32 / -125 - stable only with their angle variation scaled down to about 1/4
  (world.truth.angle_scale); the worst states are biaxial (e2 = e1 / 2, in the fading band).

Bending: discrete-shells hinges exactly as ddsim/cloth/models.py (curvature kappa = theta / d_e), one
stiffness curve per fold-line angle node (0, 45, 90 deg from u by default), piecewise linear in the
curvature (Psi = int k(s) s ds, the moment k(kappa) kappa is the gradient), interpolated linearly
in the fold-line angle of the rest edge (a constant per hinge).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.interpolate import CubicSpline

from ddsim import geometry as geo
from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.mesh import ClothMesh, hinge_dual_areas

STRAIN_SAT = ((7.0 / 6.0) ** 2 - 1.0) / 2.0      # ARCSim's w = 7/6 row as a Green strain
DELTA_CONE = 2e-4
DELTA_RAMP = 1e-3
DELTA_ISO = 1e-3
ISO_RATIO = np.sqrt(0.5)          # see AngleBasis.weights
COMPONENTS = ("C_uu", "C_uv", "C_vv", "C_ss")
# ARCSim's bending columns kappa_A / 2 = 0..20 1/m with kappa_A = theta l / (A0 + A1) = (2/3) theta / d_e
ARCSIM_KAPPA = 2.0 * 5.0 * np.arange(5)
KAPPA_FROM_ARCSIM = 1.5
KE_FROM_ARCSIM = 1.0 / 24.0      # ke l^2/(2(A0+A1)) theta^2/4 = 3 c l^2 theta^2 / (A0+A1): c = ke / 24
DEFAULT_T = {"C_uu": 100.0, "C_uv": 20.0, "C_vv": 100.0, "C_ss": 30.0}
DEFAULT_BEND = 2e-6
UNITS = {c: "N/m" for c in COMPONENTS}


@dataclass(frozen=True)
class TableGrid:
    """The grid of one membrane component: strain nodes (Green eps_max, the first 0 and shared by
    all angles) x angle nodes (rad, in [0, pi/2]). Values: [node 0, (node 1, every angle), ...]."""
    strain: tuple
    angle: tuple

    def __post_init__(self):
        s, a = np.asarray(self.strain, float), np.asarray(self.angle, float)
        if s.size < 1 or s[0] != 0.0 or np.any(np.diff(s) <= 0):
            raise ValueError(f"table grid: strain nodes must start at 0 and increase, found {list(s)}")
        if a.size < 1 or np.any(np.diff(a) <= 0) or a[0] != 0.0 or (a.size > 1 and not np.isclose(a[-1], np.pi / 2)):
            raise ValueError(f"table grid: angle nodes must run from 0 to 90 deg, found {np.degrees(a).tolist()}")

    @property
    def n(self) -> int:
        return 1 + (len(self.strain) - 1) * len(self.angle)

    @property
    def knots(self) -> np.ndarray:
        return np.asarray(self.strain, float)

    def nodes(self):
        """(strain, angle) of every entry, in the values' order (angle NaN for node 0)."""
        out = [(0.0, np.nan)]
        for s in self.strain[1:]:
            out += [(s, a) for a in self.angle]
        return np.array(out)


def default_grid(angles_deg=(0.0, 22.5, 45.0, 67.5, 90.0), strain=(0.0, STRAIN_SAT)) -> TableGrid:
    return TableGrid(tuple(float(s) for s in strain), tuple(float(np.radians(a)) for a in angles_deg))


def bend_names(angles_deg) -> list:
    return [f"bend_{a:g}" for a in angles_deg]


# --- smooth scalar pieces: value, gradient (n, 3) and Hessian (n, 3, 3) in e ----------------

def ramp(y, d):
    """max(y, 0), C2, exact outside (0, 2d): the corner rounded inside (2d t^3 (6 - 8t + 3t^2), t = y/2d),
    so that the value is 0 at y <= 0 and y at y >= 2d; with its first two derivatives."""
    t = np.clip(y / (2 * d), 0.0, 1.0)
    inner = (y > 0) & (y < 2 * d)
    v = np.where(y >= 2 * d, y, np.where(inner, 2 * d * t ** 3 * (6 - 8 * t + 3 * t * t), 0.0))
    d1 = np.where(y >= 2 * d, 1.0, np.where(inner, t * t * (18 - 32 * t + 15 * t * t), 0.0))
    d2 = np.where(inner, (36 * t - 96 * t * t + 60 * t ** 3) / (2 * d), 0.0)
    return v, d1, d2


def round_abs(rho, d):
    """|r| from rho = r^2, C2, exact for |r| >= d: d (3/8 + 3/4 z - 1/8 z^2) with z = rho / d^2 inside
    (a polynomial in r^2, hence smooth in the strain); value, d/drho, d2/drho2."""
    z = rho / (d * d)
    inner = z < 1.0
    r = np.sqrt(np.maximum(rho, d * d))
    v = np.where(inner, d * (0.375 + 0.75 * z - 0.125 * z * z), r)
    d1 = np.where(inner, (0.75 - 0.25 * z) / d, 0.5 / r)
    d2 = np.where(inner, -0.25 / d ** 3, -0.25 / r ** 3)
    return v, d1, d2


_P = np.array([[0.5, -0.5, 0.0], [0.0, 0.0, 0.5]])     # e -> (d, g) = ((G_uu - G_vv)/2, G_uv)


def max_principal(e):
    """Smoothed eps_max = ramp((G_uu + G_vv)/2 + round_abs(r)) and its derivatives in e."""
    n = len(e)
    dg = e @ _P.T
    rho = np.einsum("ni,ni->n", dg, dg)
    R, R1, R2 = round_abs(rho, DELTA_CONE)
    m = 0.5 * (e[:, 0] + e[:, 1]) + R
    grho = 2 * dg @ _P                                  # (n, 3)
    Hrho = 2 * _P.T @ _P
    gm = np.tile([0.5, 0.5, 0.0], (n, 1)) + R1[:, None] * grho
    Hm = R2[:, None, None] * np.einsum("ni,nj->nij", grho, grho) + R1[:, None, None] * Hrho[None]
    v, d1, d2 = ramp(m, DELTA_RAMP)
    return v, d1[:, None] * gm, d2[:, None, None] * np.einsum("ni,nj->nij", gm, gm) + d1[:, None, None] * Hm


class AngleBasis:
    """Cardinal periodic cubic splines b_j(theta) through angle nodes extended evenly to [-90, 90] deg."""

    def __init__(self, angles):
        a = np.asarray(angles, float)
        self.J = len(a)
        if self.J == 1:
            return
        nodes = np.concatenate([-a[::-1], a[1:]])
        idx = np.concatenate([np.arange(self.J)[::-1], np.arange(1, self.J)])
        Y = np.eye(self.J)[idx]
        self.spline = CubicSpline(nodes, Y, bc_type="periodic")
        self.mean = self.spline.integrate(-np.pi / 2, np.pi / 2) / np.pi

    def weights(self, e):
        """a_j(e) (n, J) with gradient (n, J, 3) and Hessian (n, J, 3, 3): the spline at the principal
        angle theta = atan2(G_uv, (G_uu - G_vv)/2) / 2, faded to the mean near isotropy."""
        n = len(e)
        if self.J == 1:
            return np.ones((n, 1)), np.zeros((n, 1, 3)), np.zeros((n, 1, 3, 3))
        dg = e @ _P.T
        d, g = dg[:, 0], dg[:, 1]
        rho = d * d + g * g
        theta = 0.5 * np.arctan2(g, d)
        # where the fading weight is 0 the angle's derivatives are not needed (and not finite)
        live = rho > 1e-6 * DELTA_ISO ** 2
        safe = np.where(live, rho, 1.0)
        th_dg = np.where(live[:, None], 0.5 * np.column_stack([-g, d]) / safe[:, None], 0.0)
        th_H = np.where(live[:, None, None], 0.5 * np.stack([np.stack([2 * d * g, g * g - d * d], -1),
                                                            np.stack([g * g - d * d, -2 * d * g], -1)], -2)
                        / (safe ** 2)[:, None, None], 0.0)
        gth = th_dg @ _P
        Hth = np.einsum("ai,nab,bj->nij", _P, th_H, _P)
        # fading weight mu = smoothstep(z), z = r^2 / (ISO_RATIO^2 (t^2 + r^2) + DELTA_ISO^2), t the mean
        # principal strain: scale-free, so the angle counts where one principal strain dominates
        # (mu = 1 for every uniaxial state, e2 <= 0) and fades into the mean towards isotropy, where
        # an energy depending on the principal direction would vary as 1/r^2 (C2; O(z^3) at r = 0,
        # which cancels the 1/r of the angle's gradient)
        grho = 2 * dg @ _P
        Hrho = 2 * _P.T @ _P
        tm = 0.5 * (e[:, 0] + e[:, 1])
        gt = np.array([0.5, 0.5, 0.0])
        k2 = ISO_RATIO ** 2
        Dn = k2 * (tm * tm + rho) + DELTA_ISO ** 2
        gD = k2 * (2 * tm[:, None] * gt[None] + grho)
        HD = k2 * (2 * np.outer(gt, gt)[None] + Hrho[None])
        z = rho / Dn
        gz = grho / Dn[:, None] - (rho / Dn ** 2)[:, None] * gD
        o = np.einsum("ni,nj->nij", grho, gD)
        Hz = (Hrho[None] / Dn[:, None, None] - (o + o.transpose(0, 2, 1)) / (Dn ** 2)[:, None, None]
              - (rho / Dn ** 2)[:, None, None] * HD + (2 * rho / Dn ** 3)[:, None, None] * np.einsum("ni,nj->nij", gD, gD))
        zc = np.clip(z, 0.0, 1.0)
        mu = zc ** 3 * (10 - 15 * zc + 6 * zc * zc)
        s1 = np.where(z < 1, 30 * zc * zc * (1 - zc) ** 2, 0.0)
        s2 = np.where(z < 1, 60 * zc * (1 - zc) * (1 - 2 * zc), 0.0)
        gmu = s1[:, None] * gz
        Hmu = s2[:, None, None] * np.einsum("ni,nj->nij", gz, gz) + s1[:, None, None] * Hz
        b, b1, b2 = self.spline(theta), self.spline(theta, 1), self.spline(theta, 2)      # (n, J)
        dev = b - self.mean[None]
        a = self.mean[None] + mu[:, None] * dev
        ga = dev[:, :, None] * gmu[:, None, :] + (mu[:, None] * b1)[:, :, None] * gth[:, None, :]
        cross = np.einsum("ni,nj->nij", gmu, gth)
        Ha = (dev[:, :, None, None] * Hmu[:, None] + b1[:, :, None, None] * (cross + cross.transpose(0, 2, 1))[:, None]
              + (mu[:, None] * b2)[:, :, None, None] * np.einsum("ni,nj->nij", gth, gth)[:, None]
              + (mu[:, None] * b1)[:, :, None, None] * Hth[:, None])
        return a, ga, Ha


def radial_weights(knots, m):
    """H_i(m) = int_0^1 t h_i(t m) dt (n, I) and its first two derivatives, for m >= 0; h_i the hats of
    `knots` (constant outside). Polynomial on the first segment (no cancellation at m -> 0)."""
    k = np.asarray(knots, float)
    n, I = len(m), len(k)
    if I == 1:
        return np.full((n, 1), 0.5), np.zeros((n, 1)), np.zeros((n, 1))
    curve = StiffnessCurve(k)
    al, be = curve._segment_coeffs()
    first = m <= k[1]
    mm = np.where(first, k[1], m)
    psi, d1, d2 = curve.basis(mm)
    H = psi / mm[:, None] ** 2
    H1 = (d1 * mm[:, None] - 2 * psi) / mm[:, None] ** 3
    H2 = (d2 * mm[:, None] ** 2 - 4 * d1 * mm[:, None] + 6 * psi) / mm[:, None] ** 4
    a1, b1 = al[1][None], be[1][None]
    Hp = a1 / 2 + b1 * m[:, None] / 3
    f = first[:, None]
    return np.where(f, Hp, H), np.where(f, np.broadcast_to(b1 / 3, H.shape), H1), np.where(f, 0.0, H2)


def quad_basis(e):
    """2 q(e; unit t_c) for c = uu, uv, vv, ss (n, 4), gradients (n, 4, 3), Hessians (4, 3, 3)."""
    u, v, s = e[:, 0], e[:, 1], e[:, 2]
    q = np.column_stack([2 * u * u, 4 * u * v, 2 * v * v, s * s])
    z = np.zeros_like(u)
    dq = np.stack([np.column_stack([4 * u, z, z]), np.column_stack([4 * v, 4 * u, z]),
                   np.column_stack([z, 4 * v, z]), np.column_stack([z, z, 2 * s])], axis=1)
    Hq = np.zeros((4, 3, 3))
    Hq[0, 0, 0] = 4
    Hq[1, 0, 1] = Hq[1, 1, 0] = 4
    Hq[2, 1, 1] = 4
    Hq[3, 2, 2] = 2
    return q, dq, Hq


def table_weights(grid: TableGrid, angles: AngleBasis, e, hessian=True):
    """W_b(e) for the grid's entries b (n, B) with gradients (n, B, 3) and Hessians (n, B, 3, 3)."""
    m, gm, Hm = max_principal(e)
    H, H1, H2 = radial_weights(grid.knots, m)
    a, ga, Ha = angles.weights(e)
    n, J = a.shape
    I = H.shape[1]
    W = [H[:, :1]]
    gW = [(H1[:, 0, None] * gm)[:, None]]
    HW = [(H2[:, 0, None, None] * np.einsum("ni,nj->nij", gm, gm) + H1[:, 0, None, None] * Hm)[:, None]] if hessian else []
    for i in range(1, I):
        W.append(H[:, i, None] * a)
        gW.append(H1[:, i, None, None] * a[:, :, None] * gm[:, None] + H[:, i, None, None] * ga)
        if hessian:
            gg = np.einsum("ni,nj->nij", gm, gm)
            cr = np.einsum("ni,nbj->nbij", gm, ga)
            HW.append(a[:, :, None, None] * (H2[:, i, None, None] * gg + H1[:, i, None, None] * Hm)[:, None]
                      + H1[:, i, None, None, None] * (cr + cr.transpose(0, 1, 3, 2)) + H[:, i, None, None, None] * Ha)
    return (np.concatenate(W, 1), np.concatenate(gW, 1), np.concatenate(HW, 1) if hessian else None)


def membrane_density(grid, angles, T, e, hessian=True):
    """psi (n,), dpsi/de (n, 3), d2psi/de2 (n, 3, 3) for table values T (4, B) - the radial-integral
    energy of the secant stress C(eps_max, phi) e (notes ch. 5, Wang et al. 2011 2D parameterization)."""
    W, gW, HW = table_weights(grid, angles, e, hessian)
    q, dq, Hq = quad_basis(e)
    P = W @ T.T                                       # (n, 4): effective 2 t_c
    gP = np.einsum("nbi,cb->nci", gW, T)
    psi = np.einsum("nc,nc->n", P, q)
    grad = np.einsum("nci,nc->ni", gP, q) + np.einsum("nc,nci->ni", P, dq)
    if not hessian:
        return psi, grad, None
    HP = np.einsum("nbij,cb->ncij", HW, T)
    cr = np.einsum("nci,ncj->nij", gP, dq)
    hess = np.einsum("ncij,nc->nij", HP, q) + cr + cr.transpose(0, 2, 1) + np.einsum("nc,cij->nij", P, Hq)
    return psi, grad, hess


def membrane_basis_grad(grid, angles, e):
    """d(dpsi/de)/dT: (n, 4, B, 3), the stress of every entry's basis energy (the energy is linear)."""
    W, gW, _ = table_weights(grid, angles, e, hessian=False)
    q, dq, _ = quad_basis(e)
    return gW[:, None] * q[:, :, None, None] + W[:, None, :, None] * dq[:, :, None, :]


def stability_states(strain_max=0.1, n=6, ratios=(-0.5, -0.25, 0.0, 0.25, 0.5), step_deg=7.5):
    """Tension states e (K, 3): principal strains (m, ratio m), m up to strain_max, principal angles
    0..90 deg - where a cloth test's membrane is, and where its energy must be convex."""
    e = []
    for m in np.linspace(1.0 / n, 1.0, n) * strain_max:
        for r in ratios:
            for a in np.radians(np.arange(0.0, 90.0 + 1e-9, step_deg)):
                c, s = np.cos(a), np.sin(a)
                R = np.array([[c, -s], [s, c]])
                G = R @ np.diag([m, r * m]) @ R.T
                e.append([G[0, 0], G[1, 1], 2 * G[0, 1]])
    return np.array(e)


def basis_hessians(grid, angles, e):
    """d2(Phi_cb)/de2 (K, 4, B, 3, 3) of every entry's basis energy: the membrane tangent is linear in
    the table, D(e; T) = sum T_cb d2Phi_cb, so convexity at a state is a linear matrix inequality."""
    W, gW, HW = table_weights(grid, angles, e)
    q, dq, Hq = quad_basis(e)
    cr = np.einsum("nbi,ncj->ncbij", gW, dq)
    return (HW[:, None] * q[:, :, None, None, None] + cr + cr.transpose(0, 1, 2, 4, 3)
            + W[:, None, :, None, None] * Hq[None, :, None])


def stability(grid, T, states):
    """Smallest eigenvalue (K,) of the membrane tangent d2psi/de2 (N/m) at each state and its
    derivative (K, 4, B) with respect to the table entries (v^T d2Phi_cb v, v the eigenvector)."""
    Hb = basis_hessians(grid, AngleBasis(grid.angle), states)
    D = np.einsum("kcbij,cb->kij", Hb, np.asarray(T, float))
    w, V = np.linalg.eigh(D)
    v = V[:, :, 0]
    return w[:, 0], np.einsum("ki,kcbij,kj->kcb", v, Hb, v)


def rotational_margin(grid, T, strain_max=0.1):
    """Smallest membrane tangent eigenvalue (N/m) over stability_states(strain_max): negative where
    the table's angle dependence makes the energy non-convex (no stable equilibria there)."""
    return float(stability(grid, T, stability_states(strain_max))[0].min())


# --- the model -----------------------------------------------------------------------------

class WangModel:
    """Duck-types ddsim.cloth.models.ClothModel (energy, basis_gradients, basis_energies, with_values,
    with_curves) so that statics, the fit's adjoint and the posterior use it unchanged."""

    def __init__(self, mesh: ClothMesh, warp_angle, curves, values, bending):
        self.name = "wang"
        self.mesh, self.warp_angle = mesh, float(warp_angle)
        self.curves = dict(curves)
        self.values = {k: np.asarray(v, float) for k, v in values.items()}
        self.bending = bending                # HingeTable (curves bend_<deg>)
        self.grid = self.curves[COMPONENTS[0]]
        if any(self.curves[c] != self.grid for c in COMPONENTS):
            raise ValueError("wang model: the four membrane components must share one grid")
        for c in self.curves:
            if len(self.values[c]) != self.curves[c].n:
                raise ValueError(f"wang model: {c} has {len(self.values[c])} values for {self.curves[c].n} grid entries")
        self.angles = AngleBasis(self.grid.angle)
        uvw = _warp_frame(mesh.uv, self.warp_angle)
        self.tris = mesh.triangles
        self.beta = geo.shape_coefficients(uvw, self.tris)
        self.area = np.abs(mesh.areas())
        dof = (3 * self.tris[:, :, None] + np.arange(3)).reshape(len(self.tris), 9)
        self._dof = dof
        self._rc = (np.repeat(dof, 9, axis=1).ravel(), np.tile(dof, (1, 9)).ravel())
        self._pattern = {}
        self._terms = _strain_terms(self.tris, self.beta, self.area)

    @property
    def n_dof(self):
        return 3 * self.mesh.n_vertices

    def table(self, values=None):
        v = self.values if values is None else values
        return np.stack([np.asarray(v[c], float) for c in COMPONENTS])

    def strains(self, x, hessian=True):
        parts = [geo.green_diag(x, self.tris, self.beta, 0), geo.green_diag(x, self.tris, self.beta, 1),
                 geo.green_shear(x, self.tris, self.beta)]
        e = np.column_stack([p[0] for p in parts])
        J = np.stack([p[1] for p in parts], axis=1)
        Hs = np.stack([p[2] for p in parts], axis=1) if hessian else None
        return e, J, Hs

    def _membrane_local(self, x, values=None, hessian=True):
        e, J, Hs = self.strains(x, hessian)
        psi, S, D = membrane_density(self.grid, self.angles, self.table(values), e, hessian)
        A = self.area
        gl = A[:, None] * np.einsum("ni,nik->nk", S, J)
        Hl = (A[:, None, None] * (np.einsum("nij,nik,njl->nkl", D, J, J) + np.einsum("ni,nikl->nkl", S, Hs))
              if hessian else None)
        return float(A @ psi), gl, Hl

    def membrane(self, x, values=None, hessian=True):
        """Membrane energy, gradient (3V,) and sparse Hessian."""
        E, gl, Hl = self._membrane_local(x, values, hessian)
        grad = np.bincount(self._dof.ravel(), gl.ravel(), self.n_dof)
        if not hessian:
            return E, grad, None
        return E, grad, sp.coo_matrix((Hl.ravel(), self._rc), shape=(self.n_dof, self.n_dof)).tocsr()

    def energy(self, x, values=None, hessian=True):
        """Internal energy, gradient (3V,) and sparse Hessian at positions x (V, 3)."""
        values = self.values if values is None else values
        Em, gm, Hm = self._membrane_local(x, values, hessian)
        Eb, gb, Hb = self.bending.local(x, {k: values[k] for k in self.bending.names}, hessian)
        grad = (np.bincount(self._dof.ravel(), gm.ravel(), self.n_dof)
                + np.bincount(self.bending.dof.ravel(), gb.ravel(), self.n_dof))
        if not hessian:
            return Em + Eb, grad, None
        rows = np.concatenate([self._rc[0], self.bending.rc[0]])
        cols = np.concatenate([self._rc[1], self.bending.rc[1]])
        H = sp.coo_matrix((np.concatenate([Hm.ravel(), Hb.ravel()]), (rows, cols)),
                          shape=(self.n_dof, self.n_dof)).tocsr()
        return Em + Eb, grad, H

    def basis_gradients(self, x, curves=None):
        """dg/dc per curve: (3V, n) derivative of the internal force with respect to the entries."""
        want = list(self.curves) if curves is None else list(curves)
        out = {}
        mem = [c for c in want if c in COMPONENTS]
        if mem:
            e, J, _ = self.strains(x, hessian=False)
            dS = membrane_basis_grad(self.grid, self.angles, e)        # (n, 4, B, 3)
            loc = self.area[:, None, None, None] * np.einsum("ncbi,nik->nkcb", dS, J)
            for ci, c in enumerate(COMPONENTS):
                if c in mem:
                    M = np.zeros((self.n_dof, self.grid.n))
                    np.add.at(M, self._dof.ravel(), loc[:, :, ci, :].reshape(-1, self.grid.n))
                    out[c] = M
        bend = [c for c in want if c in self.bending.curves]
        if bend:
            out.update(self.bending.basis_gradients(x, bend))
        return out

    def basis_energies(self, x, curves=None):
        want = list(self.curves) if curves is None else list(curves)
        out = {}
        mem = [c for c in want if c in COMPONENTS]
        if mem:
            e, _, _ = self.strains(x, hessian=False)
            W, _, _ = table_weights(self.grid, self.angles, e, hessian=False)
            q, _, _ = quad_basis(e)
            for ci, c in enumerate(COMPONENTS):
                if c in mem:
                    out[c] = self.area @ (W * q[:, ci, None])
        bend = [c for c in want if c in self.bending.curves]
        if bend:
            out.update(self.bending.basis_energies(x, bend))
        return out

    def _scatter(self, elems, H=None):
        from ddsim.cloth.models import scatter_index
        return scatter_index(self._pattern, elems)

    def membrane_terms(self):
        """The Green strain components G_uu, G_vv, 2 G_uv per triangle (weight: area) as Terms,
        labelled with the St.VK curves they equal: what the diagnosis' friction and viscosity act on
        (they do not enter this model's own energy)."""
        return self._terms

    def reweighted(self, fn) -> "WangModel":
        """The model with every triangle's area and hinge's weight times fn(uv centres (n, 2)) (n,)."""
        from dataclasses import replace
        f = fn(self.mesh.uv[self.tris].mean(1))
        new = object.__new__(WangModel)
        new.__dict__.update(self.__dict__)
        new.area = self.area * f
        new._terms = [replace(t, weight=t.weight * f) for t in self._terms]
        new.bending = self.bending.reweighted(fn(self.mesh.uv[self.bending.hinges].mean(1)))
        return new

    def with_values(self, values) -> "WangModel":
        return self.with_curves(self.curves, values)

    def with_curves(self, curves, values) -> "WangModel":
        vals = {k: np.asarray(values[k], float) for k in self.curves}
        if any(not _same_grid(curves.get(k, self.curves[k]), self.curves[k]) for k in self.curves):
            return build_wang(self.mesh, self.warp_angle, {k: curves.get(k, self.curves[k]) for k in self.curves}, vals)
        new = object.__new__(WangModel)
        new.__dict__.update(self.__dict__)
        new.values = vals
        new.bending = self.bending.with_values({k: vals[k] for k in self.bending.curves})
        return new


def _warp_frame(uv, warp_angle):
    from ddsim.cloth.models import _warp_frame as wf
    return wf(uv, warp_angle)


def _same_grid(a, b):
    """Whether two grids or curves have the same nodes (a rebuilt one need not be the same object)."""
    if a is b:
        return True
    if isinstance(a, TableGrid) or isinstance(b, TableGrid):
        return a == b
    return type(a) is type(b) and np.array_equal(a.knots, b.knots)


def _strain_terms(tris, beta, area):
    from ddsim.cloth.models import Term, _measure
    return [Term("stretch_warp", tris, area, _measure(geo.green_diag, tris, beta, 0, constant_hessian=True)),
            Term("stretch_weft", tris, area, _measure(geo.green_diag, tris, beta, 1, constant_hessian=True)),
            Term("shear", tris, area, _measure(geo.green_shear, tris, beta, constant_hessian=True))]


class HingeTable:
    """Discrete-shells bending with a table over (fold-line angle, curvature): per hinge the energy
    w Psi(kappa) of ddsim.cloth.models._hinge_terms with Psi(kappa) = int_0^|kappa| k(s) s ds and
    k(s) = sum_a hat_a(alpha) k_a(s), alpha the rest edge's fold-line angle. One pass for all the
    angle curves (they share the curvature knots): the dihedral angles once, one Hessian block."""

    def __init__(self, mesh, warp_angle, curves, values):
        self.curves = dict(curves)
        self.values = {k: np.asarray(values[k], float) for k in curves}
        names = list(curves)
        knots = [tuple(curves[c].knots) for c in names]
        if len(set(knots)) != 1:
            raise ValueError(f"wang model: the bending curves {names} must share their curvature knots")
        self.names, self.curve = names, curves[names[0]]
        angles = np.radians([float(n.split("_", 1)[1]) for n in names])
        order = np.argsort(angles)
        uvw = _warp_frame(mesh.uv, warp_angle)
        areas = np.abs(mesh.areas())
        hinges, pair = mesh.hinges(with_triangles=True)
        ed = uvw[hinges[:, 1]] - uvw[hinges[:, 0]]
        le2 = np.einsum("ni,ni->n", ed, ed)
        a01 = hinge_dual_areas(areas, pair, mesh.rigid)
        self.d = 2.0 * a01 / (3.0 * np.sqrt(le2))
        self.w = 2.0 * 3.0 * le2 / a01 * self.d ** 2          # as models._hinge_terms
        alpha = np.arctan2(np.abs(ed[:, 1]), np.abs(ed[:, 0]))
        hat = np.ones((len(alpha), 1))
        if len(angles) > 1:
            hat = np.zeros((len(alpha), len(angles)))
            srt = angles[order]
            for j in range(len(srt)):
                hat[:, order[j]] = np.interp(alpha, srt, np.eye(len(srt))[j])
        self.hat = hat
        self.hinges = hinges
        self.dof = (3 * hinges[:, :, None] + np.arange(3)).reshape(len(hinges), 12)
        self.rc = (np.repeat(self.dof, 12, axis=1).ravel(), np.tile(self.dof, (1, 12)).ravel())
        self.n_dof = 3 * mesh.n_vertices

    def _measure(self, x, hessian=True):
        if hessian:
            th, g, h = geo.dihedral(x, self.hinges)
            return th / self.d, g / self.d[:, None], h / self.d[:, None, None]
        th, g = geo.dihedral_angle(x, self.hinges)
        return th / self.d, g / self.d[:, None], None

    def local(self, x, values=None, hessian=True):
        """Energy, local gradients (n, 12) and Hessian blocks (n, 12, 12)."""
        v = self.values if values is None else values
        B = np.stack([np.asarray(v[c], float) for c in self.names])             # (A, K)
        k, g, h = self._measure(x, hessian)
        psi, d1, d2 = self.curve.basis(k)
        C = self.hat @ B                                                          # (n, K) per hinge
        E = float(self.w @ np.einsum("nk,nk->n", psi, C))
        s1 = self.w * np.einsum("nk,nk->n", d1, C)
        gl = s1[:, None] * g
        if not hessian:
            return E, gl, None
        s2 = self.w * np.einsum("nk,nk->n", d2, C)
        return E, gl, s2[:, None, None] * np.einsum("ni,nj->nij", g, g) + s1[:, None, None] * h

    def basis_gradients(self, x, curves):
        k, g, _ = self._measure(x, hessian=False)
        _, d1, _ = self.curve.basis(k)
        out = {}
        for c in curves:
            a = self.names.index(c)
            loc = (self.w * self.hat[:, a])[:, None, None] * g[:, :, None] * d1[:, None, :]     # (n, 12, K)
            M = np.zeros((self.n_dof, self.curve.n))
            np.add.at(M, self.dof.ravel(), loc.reshape(-1, self.curve.n))
            out[c] = M
        return out

    def basis_energies(self, x, curves):
        k, _, _ = self._measure(x, hessian=False)
        psi, _, _ = self.curve.basis(k)
        return {c: (self.w * self.hat[:, self.names.index(c)]) @ psi for c in curves}

    def with_values(self, values):
        new = object.__new__(HingeTable)
        new.__dict__.update(self.__dict__)
        new.values = {k: np.asarray(values[k], float) for k in self.names}
        return new

    def reweighted(self, factor):
        """The table with every hinge's weight times `factor` (n,)."""
        new = object.__new__(HingeTable)
        new.__dict__.update(self.__dict__)
        new.w = self.w * factor
        return new


def _bending(mesh, warp_angle, curves, values):
    return HingeTable(mesh, warp_angle, curves, values)


def default_curves(angles_deg=(0.0, 22.5, 45.0, 67.5, 90.0), bend_angles_deg=(0.0, 45.0, 90.0),
                   kappa=tuple(KAPPA_FROM_ARCSIM * ARCSIM_KAPPA)):
    grid = default_grid(angles_deg)
    curves = {c: grid for c in COMPONENTS}
    curves.update({b: StiffnessCurve(kappa) for b in bend_names(bend_angles_deg)})
    return curves


def default_values(curves):
    out = {}
    for c, g in curves.items():
        out[c] = np.full(g.n, DEFAULT_T[c] if c in COMPONENTS else DEFAULT_BEND)
    return out


def build_wang(mesh: ClothMesh, warp_angle=0.0, curves=None, values=None) -> WangModel:
    """The wang model on `mesh` (uv in the sample frame, warp at `warp_angle` from u)."""
    curves = dict(curves) if curves else default_curves()
    missing = [c for c in COMPONENTS if c not in curves]
    if missing:
        raise ValueError(f"wang model: curves lack {missing}")
    bends = [c for c in curves if c.startswith("bend_")]
    if not bends:
        raise ValueError("wang model: no bending curve (bend_<deg>)")
    values = dict(values) if values else default_values(curves)
    values = {k: np.asarray(values[k], float) for k in curves}
    return WangModel(mesh, warp_angle, curves, values,
                     _bending(mesh, warp_angle, {b: curves[b] for b in bends}, {b: values[b] for b in bends}))


def from_arcsim(table: dict, clamp=True):
    """(curves, values) of an ARCSim/Wang table {density, stretching 6x4, bending 3x5}: stretching rows
    as entries (t, N/m; clamped >= 0 as ARCSim clamps its lookups when `clamp`), bending ke -> c =
    ke / 24 at curvatures 1.5 kappa_A (this model's hinge energy and curvature, see module doc)."""
    st = np.asarray(table["stretching"], float)
    bd = np.asarray(table["bending"], float)
    if st.shape != (6, 4) or bd.shape != (3, 5):
        raise ValueError(f"table: expected stretching 6x4 and bending 3x5, found {st.shape} and {bd.shape}")
    if clamp:
        st, bd = np.maximum(st, 0.0), np.maximum(bd, 0.0)
    curves = default_curves()
    values = {c: np.concatenate([[st[0, k]], st[1:, k]]) for k, c in enumerate(COMPONENTS)}
    for j, b in enumerate(bend_names((0.0, 45.0, 90.0))):
        values[b] = bd[j] * KE_FROM_ARCSIM
    return curves, values
