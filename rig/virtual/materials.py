"""Truth materials of the virtual world: the Wang et al. 2011 tables and synthetic St.VK curves.

A material gives the world:
- `membrane(e)`: per element (rows of e = (G_uu, G_vv, gamma = 2 G_uv)) the energy density per
  rest area psi, the stress S = d psi / de and the tangent D = dS/de. `conservative` says
  whether psi exists: the Wang cloth is ARCSim's secant model (psi None, D non-symmetric);
- `hinge(alpha, kappa)`: Psi(kappa) = int_0^|kappa| ke(k) k dk with Psi' and Psi'', where ke
  (N m) is the hinge stiffness for fold-line angle alpha (rad, [0, pi/2] from u) and curvature
  kappa = theta l / (A0 + A1); the hinge energy is (A0 + A1) / 4 Psi(kappa), which is ARCSim's
  ke l^2 / (2 (A0 + A1)) theta^2 / 4 for constant ke;
- `density` (kg/m^2).

Nothing here is shared with the fitting code (ddsim.cloth): the world has its own curves.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

TABLE_DIR = Path(__file__).parent / "materials"
SHIPPED = ("gray-interlock", "ivory-rib-knit", "camel-ponte-roma", "11oz-black-denim", "white-swim-solid")
SYNTHETIC_DENSITY = 0.2          # kg/m^2

# Cylinder-probe calibration of the synthetic bending (see world.calibrate_bending): on the
# world's jittered Delaunay mesh, the probe B_warp of hinge stiffnesses ke(alpha) =
# ke_w sin^2 alpha + ke_f cos^2 alpha is  a ke_w + b ke_f  (and B_weft = b ke_w + a ke_f by the
# u <-> v symmetry of the mesh statistics). Diagonal hinges make b > 0, so one scalar factor
# cannot return both B_warp and B_weft of an anisotropic cloth; we invert the 2x2 instead.
# Measured once with world.calibrate_bending(24, range(16)): a = 0.22702 (spread 0.7 % between
# meshes), b = 0.02205 (spread 7 %); isotropic ke gives B = (a + b) ke = ke / 4.01. Coarser
# meshes probe lower (a = 0.2227 at divisions 10, 0.2204 at 8: boundary hinges weigh more).
BEND_CAL_A = 0.22702
BEND_CAL_B = 0.02205

FD_STEP = 1e-6                   # strain step of the numerical tangent of the Wang stress


_EYE = np.eye(3)


# --- piecewise-linear stiffness curves and their secant energies -----------------------

class PL:
    """Stiffness k(s) piecewise linear through (knots, values[..., j]), constant outside, and
    P(s) = int_0^|s| k(t) t dt, whose derivative P' = k(|s|) s is the secant stress k s
    (notes ch. 5; Miguel et al. 2012). values may carry leading dimensions (one curve per row)."""

    def __init__(self, knots, values):
        knots = np.asarray(knots, dtype=float)
        values = np.asarray(values, dtype=float)
        order = np.argsort(knots)
        knots, values = knots[order], values[..., order]
        if knots.size == 0 or knots.size != values.shape[-1] or np.any(knots < 0):
            raise ValueError("a curve needs as many values as non-negative knots (at least one)")
        self.knots, self.values = knots, values
        m = np.diff(values, axis=-1) / np.diff(knots)
        lead = values.shape[:-1]
        zero = np.zeros(lead + (1,))
        # k = A + B t on segment j = [lo_j, hi_j]: below the first knot, between knots, beyond
        self.lo = np.concatenate([[0.0], knots])
        self.hi = np.concatenate([knots, [np.inf]])
        self.B = np.concatenate([zero, m, zero], axis=-1)
        self.A = np.concatenate([values[..., :1], values[..., :-1] - m * knots[:-1], values[..., -1:]], axis=-1)

    def _seg(self, s):
        """A, B of the segment holding each s >= 0."""
        j = np.searchsorted(self.knots, s, side="right")[..., None]
        shape = np.shape(s) + self.A.shape[-1:]
        return (np.take_along_axis(np.broadcast_to(self.A, shape), j, -1)[..., 0],
                np.take_along_axis(np.broadcast_to(self.B, shape), j, -1)[..., 0])

    def k(self, s):
        A, B = self._seg(np.abs(s))
        return A + B * np.abs(s)

    def derivs(self, s):
        """P(s), P'(s) = k(|s|) s, P''(s) = k(|s|) + k'(|s|) |s|."""
        a = np.abs(s)
        top = np.clip(a[..., None], self.lo, self.hi)
        F = lambda t: self.A * t * t / 2 + self.B * t ** 3 / 3   # noqa: E731
        P = (F(top) - F(np.broadcast_to(self.lo, top.shape))).sum(-1)
        A, B = self._seg(a)
        return P, (A + B * a) * s, A + 2 * B * a


# --- Wang et al. 2011 tables (README interpretation, ARCSim's reading) ------------------

ROUND_S = 0.02                   # the clamps of s round off within this much of 0 and 1
ROUND_T = 0.5                    # N/m, band of the t >= 0 and t_s >= floor clamps
EPS_ISO = 0.01                   # eigenvalue gap of C below which the angle dependence fades
EPS_CONE = 1e-3                  # rounds the cone of the largest eigenvalue of C at isotropy
SHEAR_FLOOR = 0.5                # t_s never drops below this fraction of row 0's (see WangMaterial)


def wang_stretch_t(stretching: np.ndarray, w: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """t = (t_uu, t_uv, t_vv, t_s) (n, 4), bilinear in s = clamp(6 (w - 1), 0, 1) and the angle
    phi (rad, folded into [0, pi/2]) of the maximum principal stretch; rows 1..5 at 0, 22.5,
    45, 67.5, 90 deg; each component clamped >= 0 (the table lookup as ARCSim reads it)."""
    s = np.clip(6.0 * (w - 1.0), 0.0, 1.0)[:, None]
    a = np.clip(np.asarray(phi) / (np.pi / 8), 0.0, 4.0)
    i = np.clip(np.floor(a).astype(int), 0, 3)
    f = (a - i)[:, None]
    rows = stretching[1:]
    t1 = rows[i] * (1 - f) + rows[i + 1] * f
    return np.maximum((1 - s) * stretching[0] + s * t1, 0.0)


def wang_bend_ke(bending: np.ndarray, alpha: np.ndarray, kappa: np.ndarray) -> np.ndarray:
    """ke, bilinear in the fold-line angle alpha (rows 0, 45, 90 deg) and kappa / 2 (columns
    0, 5, 10, 15, 20 1/m), constant beyond, clamped >= 0."""
    return bend_curves(bending, alpha).k(kappa)


def bend_curves(bending: np.ndarray, alpha) -> PL:
    """One ke(kappa) curve per hinge: rows interpolated linearly in alpha, nodes at kappa =
    0, 10, 20, 30, 40 1/m (kappa / 2 = 0..20), clamped >= 0 at the nodes."""
    a = np.clip(np.asarray(alpha, dtype=float) / (np.pi / 4), 0.0, 2.0)
    i = np.clip(np.floor(a).astype(int), 0, 1)
    fa = (a - i)[..., None]
    rows = (1 - fa) * bending[i] + fa * bending[i + 1]
    return PL(2.0 * 5.0 * np.arange(5), np.maximum(rows, 0.0))


def ramp(y, d: float):
    """max(y, 0) with the corner rounded over |y| < d (C2 quartic d (t+1)^3 (3-t) / 16)."""
    t = np.clip(y / d, -1.0, 1.0)
    return np.where(y >= d, y, np.where(y <= -d, 0.0, d * (t + 1) ** 3 * (3 - t) / 16))


def clamp01(y, d: float):
    """clamp(y, 0, 1), C2, exact outside (0, 2d) and (1 - 2d, 1): the corners are rounded
    inside the interval (quintic 6 t^3 - 8 t^4 + 3 t^5), so s = 0 at w <= 1 and s = 1 at
    w >= 7/6 stay exact and the table nodes are reproduced."""
    def up(z):                     # 0 for z <= 0, z for z >= 2d
        t = np.clip(z / (2 * d), 0.0, 1.0)
        return np.where(z >= 2 * d, z, 2 * d * t ** 3 * (6 - 8 * t + 3 * t * t))
    y = np.clip(y, -1.0, 2.0)
    return np.where(y <= 0.5, up(y), 1.0 - up(1.0 - y))


def quadratic(k: np.ndarray, e: np.ndarray):
    """psi = 1/2 k_uu G_uu^2 + k_uv G_uu G_vv + 1/2 k_vv G_vv^2 + k_s G_uv^2 for constant k (n, 4):
    value, gradient and Hessian in e = (G_uu, G_vv, gamma)."""
    n = len(e)
    M = np.zeros((n, 3, 3))
    M[:, 0, 0], M[:, 1, 1], M[:, 2, 2] = k[:, 0], k[:, 2], 0.5 * k[:, 3]
    M[:, 0, 1] = M[:, 1, 0] = k[:, 1]
    S = np.einsum("nij,nj->ni", M, e)
    return 0.5 * np.einsum("ni,ni->n", S, e), S, M


def angle_spline(stretching: np.ndarray) -> CubicSpline:
    """Rows 1..5 (0, 22.5, 45, 67.5, 90 deg) extended evenly to [-90, 90] deg, periodic C2 spline."""
    nodes = np.linspace(-np.pi / 2, np.pi / 2, 9)
    return CubicSpline(nodes, stretching[1:][[4, 3, 2, 1, 0, 1, 2, 3, 4]], bc_type="periodic")


class WangMaterial:
    """The Wang et al. 2011 table as ARCSim uses it: the secant stress S = M(t(G)) G, i.e. the
    gradient of 1/2 k_uu G_uu^2 + k_uv G_uu G_vv + 1/2 k_vv G_vv^2 + k_s G_uv^2 with k = 2 t(G)
    held constant while differentiating (README). This force field is not a gradient; the world
    solves F(x) = 0 for it (Newton on the residual with the consistent, non-symmetric tangent).

    Why not an energy: the literal energy 1/2 G.M(t(G)).G has a stress drop where s saturates
    at w = 7/6 (30 % for gray-interlock) and, through the principal-direction dependence of the
    coupling k_uv, rotating the strain lowers it under lateral contraction: a stretched sample
    collapses into zig-zag shear (no equilibrium under 0.5 N at divisions 10). The radial
    integral of the secant stress (an energy equal to it along proportional paths) keeps the
    second instability. The secant model has neither, and its uniaxial and pure-shear probes
    are exactly the table: K = 2 t_uu(s, 0 deg) with w = sqrt(1 + 2G), 2 t_vv(s, 90 deg), and
    t_s(s, 45 deg) with w = sqrt(1 + gamma) in pure shear.

    Smoothing and safeguards, all here:
    - the clamps of s: rounded inside [0, 1] (clamp01), exact at w = 1 and w = 7/6;
    - the clamps t >= 0 and t_s >= floor: rounded over ROUND_T;
    - the angle: the periodic C2 cubic spline through the five rows (exact at the nodes; a
      bilinear kink at the 0 and 90 deg nodes, where uniaxial tests sit, stalls Newton);
    - near isotropic strain, where the principal direction is undefined, the angle dependence
      fades into its mean over angles (EPS_ISO), and the cone of w is rounded (EPS_CONE);
    - t_s >= SHEAR_FLOOR x row 0's t_s: rows with t_s < 0 (ARCSim clamps them to 0) would
      leave a stretched cloth with no shear stiffness at all (a singular tangent)."""

    kind = "wang2011"
    conservative = False

    def __init__(self, table: dict, name: str = "table"):
        self.name = name
        self.density = float(table["density"])
        self.stretching = np.asarray(table["stretching"], dtype=float)
        self.bending = np.asarray(table["bending"], dtype=float)
        if self.stretching.shape != (6, 4) or self.bending.shape != (3, 5):
            raise ValueError(f"{name}: expected stretching 6x4 and bending 3x5, found "
                             f"{self.stretching.shape} and {self.bending.shape}")
        self.spline = angle_spline(self.stretching)
        self.mean_row = self.spline.integrate(-np.pi / 2, np.pi / 2) / np.pi
        self.floor = np.array([0.0, 0.0, 0.0, SHEAR_FLOOR * max(self.stretching[0, 3], 0.0)])

    def t(self, e: np.ndarray) -> np.ndarray:
        """t(G) (n, 4): the world's table lookup (wang_stretch_t with the smoothing above)."""
        guu, gvv, gam = e[:, 0], e[:, 1], e[:, 2]
        dev2 = 0.25 * (guu - gvv) ** 2 + 0.25 * gam ** 2           # (half the eigenvalue gap of G)^2
        lam = 1 + guu + gvv + 2 * (np.sqrt(dev2 + EPS_CONE ** 2) - EPS_CONE)   # largest of C
        s = clamp01(6.0 * (np.sqrt(np.maximum(lam, 1e-12)) - 1.0), ROUND_S)[:, None]
        theta = 0.5 * np.arctan2(gam, guu - gvv)                   # max principal direction, from u
        mu = (16 * dev2 / (16 * dev2 + EPS_ISO ** 2))[:, None]      # gap of C = 4 sqrt(dev2)
        rows = mu * self.spline(theta) + (1 - mu) * self.mean_row
        t = ramp((1 - s) * self.stretching[0] + s * rows, ROUND_T)
        return self.floor + ramp(t - self.floor, ROUND_T)

    def stress(self, e: np.ndarray) -> np.ndarray:
        """Secant stress S = d psi / de at frozen k = 2 t(e), conjugate to e = (G_uu, G_vv, gamma)."""
        return quadratic(2.0 * self.t(e), e)[1]

    def membrane(self, e, frozen=None):
        """(None, S (n, 3), D = dS/de (n, 3, 3), non-symmetric, by central differences); with
        `frozen` t (n, 4), the quadratic energy q_t(e) of that stiffness and its derivatives."""
        if frozen is not None:
            return quadratic(2.0 * frozen, e)
        h = FD_STEP
        n = len(e)
        pts = [e] + [e + sg * h * _EYE[j] for j in range(3) for sg in (1.0, -1.0)]
        S = self.stress(np.concatenate(pts)).reshape(7, n, 3)
        D = np.stack([(S[1 + 2 * j] - S[2 + 2 * j]) / (2 * h) for j in range(3)], axis=-1)
        return None, S[0], D

    def hinge(self, alpha, kappa):
        """Psi, Psi', Psi'' of the secant bending energy: its moment is ARCSim's force
        ke(kappa) theta exactly (in 1-D the secant force is a gradient)."""
        return bend_curves(self.bending, alpha).derivs(kappa)

    def bend_ke(self, alpha, kappa):
        return wang_bend_ke(self.bending, alpha, kappa)


# --- the Wang table read as a conservative energy (the fitter's `wang` family) -----------

E_SAT = ((7.0 / 6.0) ** 2 - 1.0) / 2.0     # row 1..5 strain (w = 7/6) as a Green strain
CONE_D, RAMP_D, ISO_D, ISO_K2 = 2e-4, 1e-3, 1e-3, 0.5
_GL_T, _GL_W = np.polynomial.legendre.leggauss(3)


def _smooth_abs(rho, d):
    """|r| from r^2, C2 quartic in r^2 inside |r| < d: value and d/d(r^2)."""
    z = rho / (d * d)
    r = np.sqrt(np.maximum(rho, d * d))
    return (np.where(z < 1, d * (0.375 + 0.75 * z - 0.125 * z * z), r),
            np.where(z < 1, (0.75 - 0.25 * z) / d, 0.5 / r))


def _up(y, d):
    """max(y, 0) rounded inside (0, 2d) (quintic): value and slope."""
    t = np.clip(y / (2 * d), 0.0, 1.0)
    inner = (y > 0) & (y < 2 * d)
    return (np.where(y >= 2 * d, y, np.where(inner, 2 * d * t ** 3 * (6 - 8 * t + 3 * t * t), 0.0)),
            np.where(y >= 2 * d, 1.0, np.where(inner, t * t * (18 - 32 * t + 15 * t * t), 0.0)))


def _radial(m, knot):
    """R_k(m) = int_0^1 t h_k(t m) dt for the two hats of nodes (0, knot) and dR_k/dm, by Gauss
    quadrature split where t m crosses the knot (exact: the integrands are polynomial per piece)."""
    ts = np.minimum(1.0, knot / np.maximum(m, 1e-300))
    R, dR = np.zeros((len(m), 2)), np.zeros((len(m), 2))
    for a, b in ((np.zeros_like(m), ts), (ts, np.ones_like(m))):
        half = 0.5 * (b - a)
        for x, w in zip(_GL_T, _GL_W):
            t = a + half * (x + 1)
            s = t * m
            below = s < knot
            h1 = np.where(below, s / knot, 1.0)
            dh1 = np.where(below, 1.0 / knot, 0.0)
            R[:, 0] += half * w * t * (1 - h1)
            R[:, 1] += half * w * t * h1
            dR[:, 0] -= half * w * t * t * dh1
            dR[:, 1] += half * w * t * t * dh1
    return R, dR


class WangEnergyMaterial:
    """The Wang et al. 2011 table as the conservative energy of the fitter's `wang` model
    (docs/cloth.md): psi(e) = 2 sum_k R_k(m) q(e; t_k), the radial integral of the secant stress, with
    R_k(m) = int_0^1 t h_k(t m) dt over the strain nodes (0, w = 7/6), m the (rounded) maximum
    principal Green strain, t_0 = row 0 and t_1 the periodic spline of rows 1..5 at the principal
    angle, faded into its angular mean towards isotropic strain; q = t_uu G_uu^2 + 2 t_uv G_uu G_vv +
    t_vv G_vv^2 + t_s gamma^2 / 2 (ARCSim's force shear term, in energy and force alike).

    The world's own implementation (quadrature for R_k, the stress by the chain rule, the tangent by
    central differences of the stress), independent of ddsim.cloth.wang. Entries are clamped at
    >= 0 (as ARCSim clamps its lookups); `angle_scale` scales the rows' deviation from their angular
    mean (1: the table). A table whose angle dependence makes the membrane energy non-convex over the
    states a test reaches has no stable equilibria there (docs/cloth.md): the constructor checks
    the smallest eigenvalue of the tangent over tension states and refuses such a table."""

    kind = "wang2011-energy"
    conservative = True

    def __init__(self, table: dict, name: str = "table", angle_scale: float = 1.0, check_strain: float = 0.1):
        self.name = name
        self.density = float(table["density"])
        st = np.maximum(np.asarray(table["stretching"], dtype=float), 0.0)
        self.bending = np.asarray(table["bending"], dtype=float)
        if st.shape != (6, 4) or self.bending.shape != (3, 5):
            raise ValueError(f"{name}: expected stretching 6x4 and bending 3x5, found {st.shape} and {self.bending.shape}")
        mean = st[1:].mean(0)
        st[1:] = mean + float(angle_scale) * (st[1:] - mean)
        self.stretching = st
        self.spline = angle_spline(st)
        self.dspline = self.spline.derivative()
        self.mean_row = self.spline.integrate(-np.pi / 2, np.pi / 2) / np.pi
        if check_strain:
            lo = self.margin(check_strain)
            if lo < 0:
                raise ValueError(f"world.truth: table {name!r} read as an energy is not stable up to Green strain "
                                 f"{check_strain:g} (tangent eigenvalue {lo:.3g} N/m); lower world.truth.angle_scale")

    def _parts(self, e):
        """m, grad m; the angle row t_1 (n, 4) and its gradient (n, 4, 3)."""
        guu, gvv, gam = e[:, 0], e[:, 1], e[:, 2]
        d, g = 0.5 * (guu - gvv), 0.5 * gam
        rho = d * d + g * g
        drho = np.column_stack([d, -d, g])                       # d rho / de
        R, dR = _smooth_abs(rho, CONE_D)
        m0 = 0.5 * (guu + gvv) + R
        m, dm = _up(m0, RAMP_D)
        gm = dm[:, None] * (np.array([0.5, 0.5, 0.0]) + dR[:, None] * drho)
        tmean = 0.5 * (guu + gvv)
        den = ISO_K2 * (tmean * tmean + rho) + ISO_D ** 2
        z = rho / den
        gz = (drho * den[:, None] - rho[:, None] * ISO_K2 * (np.outer(tmean, [1.0, 1.0, 0.0]) + drho)) / (den ** 2)[:, None]
        zc = np.clip(z, 0.0, 1.0)
        mu = zc ** 3 * (10 - 15 * zc + 6 * zc * zc)
        gmu = np.where(z < 1, 30 * zc * zc * (1 - zc) ** 2, 0.0)[:, None] * gz
        theta = 0.5 * np.arctan2(g, d)
        live = rho > 1e-6 * ISO_D ** 2
        safe = np.where(live, rho, 1.0)
        gth = np.where(live[:, None], np.column_stack([-g * 0.5, g * 0.5, 0.5 * d]) / (2 * safe)[:, None], 0.0)
        row = self.spline(theta)
        t1 = self.mean_row + mu[:, None] * (row - self.mean_row)
        gt1 = (row - self.mean_row)[:, :, None] * gmu[:, None, :] + (mu[:, None] * self.dspline(theta))[:, :, None] * gth[:, None, :]
        return m, gm, t1, gt1

    @staticmethod
    def _q(t, e):
        """q(e; t) and its gradient in e for rows t (n, 4)."""
        u, v, s = e[:, 0], e[:, 1], e[:, 2]
        q = t[:, 0] * u * u + 2 * t[:, 1] * u * v + t[:, 2] * v * v + 0.5 * t[:, 3] * s * s
        dq = np.column_stack([2 * t[:, 0] * u + 2 * t[:, 1] * v, 2 * t[:, 1] * u + 2 * t[:, 2] * v, t[:, 3] * s])
        return q, dq

    def energy_stress(self, e):
        m, gm, t1, gt1 = self._parts(e)
        Rk, dRk = _radial(m, E_SAT)
        t0 = np.broadcast_to(self.stretching[0], t1.shape)
        q0, dq0 = self._q(t0, e)
        q1, dq1 = self._q(t1, e)
        u, v, s = e[:, 0], e[:, 1], e[:, 2]
        basis = np.column_stack([u * u, 2 * u * v, v * v, 0.5 * s * s])     # dq/dt
        psi = 2 * (Rk[:, 0] * q0 + Rk[:, 1] * q1)
        S = 2 * ((dRk[:, 0] * q0 + dRk[:, 1] * q1)[:, None] * gm + Rk[:, :1] * dq0 + Rk[:, 1:] * dq1
                 + Rk[:, 1:] * np.einsum("nc,nci->ni", basis, gt1))
        return psi, S

    def membrane(self, e, frozen=None):
        """psi, S = dpsi/de and D = dS/de (central differences of the analytic stress, symmetrized)."""
        h = FD_STEP
        n = len(e)
        psi, S = self.energy_stress(e)
        pts = np.concatenate([e + sg * h * _EYE[j] for j in range(3) for sg in (1.0, -1.0)])
        Sp = self.energy_stress(pts)[1].reshape(6, n, 3)
        D = np.stack([(Sp[2 * j] - Sp[2 * j + 1]) / (2 * h) for j in range(3)], axis=-1)
        return psi, S, 0.5 * (D + D.transpose(0, 2, 1))

    def margin(self, strain_max: float) -> float:
        """Smallest tangent eigenvalue (N/m) over states of principal strains (m, r m), r in [-0.5, 0.5],
        m up to strain_max, at principal angles 0..90 deg."""
        e = []
        for m in np.linspace(0.1, 1.0, 6) * strain_max:
            for r in (-0.5, -0.25, 0.0, 0.25, 0.5):
                for a in np.radians(np.arange(0.0, 90.1, 7.5)):
                    c, s = np.cos(a), np.sin(a)
                    G = np.array([[c, -s], [s, c]]) @ np.diag([m, r * m]) @ np.array([[c, s], [-s, c]])
                    e.append([G[0, 0], G[1, 1], 2 * G[0, 1]])
        D = self.membrane(np.array(e))[2]
        return float(np.linalg.eigvalsh(D)[:, 0].min())

    def hinge(self, alpha, kappa):
        return bend_curves(self.bending, alpha).derivs(kappa)

    def bend_ke(self, alpha, kappa):
        return wang_bend_ke(self.bending, alpha, kappa)


def _table_path(truth: str) -> Path:
    if truth in SHIPPED:
        return TABLE_DIR / f"{truth}.json"
    path = Path(truth)
    if not path.is_file():
        raise ValueError(f"world.truth: {truth!r} is neither a shipped table "
                         f"({', '.join(SHIPPED)}) nor an existing file")
    return path


def table_truth(spec: dict):
    """{table: name-or-path, form: energy | secant, angle_scale, check_strain} -> the material."""
    known = {"table", "form", "angle_scale", "check_strain"}
    extra = sorted(set(spec) - known)
    if extra:
        raise ValueError(f"world.truth: unknown field {extra[0]!r} (known: {', '.join(sorted(known))})")
    form = spec.get("form", "secant")
    path = _table_path(str(spec["table"]))
    table = json.loads(path.read_text(encoding="utf-8"))
    if form == "secant":
        return WangMaterial(table, name=path.stem)
    if form != "energy":
        raise ValueError(f"world.truth.form: {form!r}, expected 'energy' or 'secant'")
    return WangEnergyMaterial(table, path.stem, float(spec.get("angle_scale", 1.0)), float(spec.get("check_strain", 0.1)))


# --- synthetic St.VK with nonlinear curves --------------------------------------------

STVK_DEFAULTS = {
    "stvk_nonlinear": {"warp": {"knots": [0.0, 0.04, 0.08], "values": [150.0, 300.0, 600.0]},
                       "weft": {"knots": [0.0, 0.04, 0.08], "values": [100.0, 180.0, 320.0]},
                       "shear": {"knots": [0.0, 0.1], "values": [15.0, 30.0]}},
    "stvk_linear": {"warp": {"knots": [0.0], "values": [300.0]},
                    "weft": {"knots": [0.0], "values": [180.0]},
                    "shear": {"knots": [0.0], "values": [20.0]}},
    # the base truth of the discrepancy tests: isotropic (rotation invariant, no Poisson
    # coupling: psi = mu |G|^2, so shear = warp / 2), linear, equal bending
    "stvk_isotropic": {"warp": {"knots": [0.0], "values": [150.0]},
                       "weft": {"knots": [0.0], "values": [150.0]},
                       "shear": {"knots": [0.0], "values": [75.0]}},
}
BEND_DEFAULTS = {"bend_warp": 8e-6, "bend_weft": 4e-6}
BEND_DEFAULTS_OF = {"stvk_isotropic": {"bend_warp": 6e-6, "bend_weft": 6e-6}}


def bend_ke_from_B(B_warp: float, B_weft: float) -> tuple[float, float]:
    """Hinge stiffnesses (ke_w, ke_f) whose cylinder probes on the world mesh are (B_warp, B_weft)."""
    a, b = BEND_CAL_A, BEND_CAL_B
    det = a * a - b * b
    return (a * B_warp - b * B_weft) / det, (a * B_weft - b * B_warp) / det


class StvkMaterial:
    """psi = P_u(G_uu) + P_v(G_vv) + P_s(2 G_uv): diagonal, no Poisson coupling (analytic
    derivatives). Bending ke(alpha) = ke_w sin^2 alpha + ke_f cos^2 alpha (alpha between the
    hinge edge and u: a fold line along v bends the warp), constant in curvature."""

    conservative = True

    def __init__(self, kind: str, curves: dict, bend_warp: float, bend_weft: float, density: float):
        self.kind, self.name = kind, kind
        self.curves = curves
        self.B = (float(bend_warp), float(bend_weft))
        self.ke = bend_ke_from_B(*self.B)
        self.density = float(density)

    def membrane(self, e, frozen=None):
        """psi, S, D (diagonal); `frozen` is for secant materials and does not apply."""
        n = len(e)
        psi, grad, hess = np.zeros(n), np.empty((n, 3)), np.zeros((n, 3, 3))
        for i, c in enumerate(("warp", "weft", "shear")):
            p, d1, d2 = self.curves[c].derivs(e[:, i])
            psi += p
            grad[:, i], hess[:, i, i] = d1, d2
        return psi, grad, hess

    def bend_ke(self, alpha, kappa):
        s2 = np.sin(alpha) ** 2
        return self.ke[0] * s2 + self.ke[1] * (1 - s2) + 0 * kappa

    def hinge(self, alpha, kappa):
        ke = self.bend_ke(alpha, kappa)
        return 0.5 * ke * kappa * kappa, ke * kappa, ke


def _curve_spec(name: str, value) -> PL:
    """A curve from a number (constant k) or {"knots": [...], "values": [...]}."""
    if isinstance(value, (int, float)):
        return PL([0.0], [float(value)])
    values = list(value["values"])
    knots = value.get("knots", [0.0] if len(values) == 1 else None)
    if knots is None:
        raise ValueError(f"world.truth.{name}: several values need knots")
    return PL(knots, values)


def synthetic(spec: dict) -> StvkMaterial:
    kind = spec["synthetic"]
    if kind not in STVK_DEFAULTS:
        raise ValueError(f"world.truth.synthetic: {kind!r} is not one of {', '.join(STVK_DEFAULTS)}")
    known = {"synthetic", "warp", "weft", "shear", "bend_warp", "bend_weft", "density"}
    extra = sorted(set(spec) - known)
    if extra:
        raise ValueError(f"world.truth: unknown field {extra[0]!r} (known: {', '.join(sorted(known))})")
    curves = {c: _curve_spec(c, spec.get(c, STVK_DEFAULTS[kind][c])) for c in ("warp", "weft", "shear")}
    bend = {k: float(spec.get(k, BEND_DEFAULTS_OF.get(kind, BEND_DEFAULTS)[k])) for k in BEND_DEFAULTS}
    return StvkMaterial(kind, curves, bend["bend_warp"], bend["bend_weft"],
                        spec.get("density", SYNTHETIC_DENSITY))


def load_truth(truth):
    """The world's material from `world.truth`: a shipped table name, a path to a table .json
    (relative to the current directory), or {"synthetic": "stvk_nonlinear" | "stvk_linear" |
    "stvk_isotropic", ...}."""
    if isinstance(truth, dict):
        if "table" in truth:             # {table: name-or-path, form: energy | secant, angle_scale}
            return table_truth(truth)
        if "synthetic" not in truth:
            raise ValueError("world.truth: a dict must name a synthetic material ({'synthetic': 'stvk_nonlinear'}) "
                             "or a table ({'table': 'gray-interlock', 'form': 'energy'})")
        return synthetic(truth)
    if not isinstance(truth, str):
        raise ValueError(f"world.truth: expected a table name, a path or a dict, found {type(truth).__name__}")
    if truth in SHIPPED:
        path = TABLE_DIR / f"{truth}.json"
    else:
        path = Path(truth)
        if not path.is_file():
            raise ValueError(f"world.truth: {truth!r} is neither a shipped table "
                             f"({', '.join(SHIPPED)}) nor an existing file")
    return WangMaterial(json.loads(path.read_text(encoding="utf-8")), name=path.stem)
