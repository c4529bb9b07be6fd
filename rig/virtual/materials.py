"""Truth materials of the virtual world: the Wang et al. 2011 tables and synthetic St.VK curves.

A material gives the world:
- `membrane(e)`: energy density per rest area psi and its first and second derivatives with
  respect to the strain vector e = (G_uu, G_vv, gamma = 2 G_uv), one row per element;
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

FD_STEP = 1e-5                   # strain step of the numerical derivatives of psi


# --- numerical derivatives of an energy density --------------------------------------

_EYE = np.eye(3)
_PAIRS = [(0, 1), (0, 2), (1, 2)]


def numeric_derivs(psi, e: np.ndarray, h: float = FD_STEP, extra=None):
    """psi(e), d psi / de (n, 3), d2 psi / de2 (n, 3, 3) by central differences (19 evaluations
    per row, one vectorized call psi(e19, extra19), `extra` per-row data passed along).
    The world is defined by its energy; derivatives to ~1e-8."""
    n = len(e)
    pts = [e]
    for i in range(3):
        pts += [e + h * _EYE[i], e - h * _EYE[i]]
    for i, j in _PAIRS:
        a, b = h * _EYE[i], h * _EYE[j]
        pts += [e + a + b, e + a - b, e - a + b, e - a - b]
    if extra is None:
        f = psi(np.concatenate(pts))
    else:
        f = psi(np.concatenate(pts), np.concatenate([extra] * len(pts)))
    f = f.reshape(len(pts), n)
    f0 = f[0]
    grad = np.empty((n, 3))
    hess = np.empty((n, 3, 3))
    for i in range(3):
        fp, fm = f[1 + 2 * i], f[2 + 2 * i]
        grad[:, i] = (fp - fm) / (2 * h)
        hess[:, i, i] = (fp - 2 * f0 + fm) / h ** 2
    for m, (i, j) in enumerate(_PAIRS):
        pp, pm, mp, mm = f[7 + 4 * m: 11 + 4 * m]
        hess[:, i, j] = hess[:, j, i] = (pp - pm - mp + mm) / (4 * h * h)
    return f0, grad, hess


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
        j = np.searchsorted(self.knots, s, side="right")
        take = lambda M: np.take_along_axis(np.broadcast_to(M, np.shape(s) + M.shape[-1:]), j[..., None], -1)[..., 0]  # noqa: E731
        return take(self.A), take(self.B)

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

W_MAX = 7.0 / 6.0                # principal stretch of rows 1..5
SIGMA_MAX = (W_MAX ** 2 - 1) / 2 # the Green strain where s = clamp(6 (w - 1), 0, 1) reaches 1
EPS_ISO = 0.01                   # eigenvalue gap of C below which the angle dependence fades
EPS_CONE = 1e-3                  # rounds the cone of the largest eigenvalue of G at isotropy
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


def phi_ray(g):
    """Phi(g) = int_0^g sigma s(sigma) d sigma, s(sigma) = clamp(6 (sqrt(1 + 2 sigma) - 1), 0, 1):
    closed form, and its Taylor series where the closed form would cancel."""
    g = np.maximum(np.asarray(g, dtype=float), 0.0)
    F = lambda u: 1.5 * (0.4 * u ** 2.5 - 0.5 * u * u - (2.0 / 3.0) * u ** 1.5 + u)   # noqa: E731
    top = np.minimum(g, SIGMA_MAX)
    closed = F(1 + 2 * top) - F(1.0) + 0.5 * (g * g - top * top)
    # series: 6 sigma (sqrt(1 + 2 sigma) - 1) = 6 sum_n binom(1/2, n) 2^n sigma^(n+1), n >= 1
    series, c = np.zeros_like(g), 1.0
    for n in range(1, 16):
        c *= (0.5 - (n - 1)) / n                      # binom(1/2, n)
        series += 6 * c * 2 ** n * g ** (n + 2) / (n + 2)
    return np.where(g < 0.05, series, closed)


def ray_mean(g, alpha, beta):
    """int_0^1 tau f(s(tau g)) d tau for f(s) = max(0, alpha + (beta - alpha) s): the mean of a
    clamped, s-interpolated table component along the ray tau G, g the largest eigenvalue of G.
    Closed form: the piecewise-linear f is positive on one interval of s."""
    g = np.asarray(g, dtype=float)[:, None]
    alpha, beta = np.broadcast_arrays(alpha, beta)
    with np.errstate(divide="ignore", invalid="ignore"):
        s_star = np.clip(alpha / (alpha - beta), 0.0, 1.0)
    sigma_star = ((1 + s_star / 6) ** 2 - 1) / 2
    rising, falling = (alpha < 0) & (beta > 0), (alpha >= 0) & (beta < 0)
    gp = np.maximum(g, 0.0)
    lo = np.where(rising, np.minimum(sigma_star, gp), 0.0)
    hi = np.where(falling, np.minimum(sigma_star, gp), gp)
    hi = np.where((alpha < 0) & (beta <= 0), lo, hi)
    P = alpha * (hi * hi - lo * lo) / 2 + (beta - alpha) * (phi_ray(hi) - phi_ray(lo))
    small = g <= 1e-12
    return np.where(small, 0.5 * np.maximum(alpha, 0.0), P / np.where(small, 1.0, g * g))


def angle_spline(stretching: np.ndarray) -> CubicSpline:
    """Rows 1..5 (0, 22.5, 45, 67.5, 90 deg) extended evenly to [-90, 90] deg, periodic C2 spline."""
    nodes = np.linspace(-np.pi / 2, np.pi / 2, 9)
    return CubicSpline(nodes, stretching[1:][[4, 3, 2, 1, 0, 1, 2, 3, 4]], bc_type="periodic")


def principal_stretch(e: np.ndarray):
    """w = sqrt(largest eigenvalue of C = I + 2G) and its direction folded into [0, pi/2]."""
    a, b, c = 1 + 2 * e[:, 0], 1 + 2 * e[:, 1], e[:, 2]        # C = [[a, c], [c, b]]
    lam = 0.5 * (a + b) + np.sqrt(0.25 * (a - b) ** 2 + c * c)
    phi = np.abs(0.5 * np.arctan2(2 * c, a - b))
    return np.sqrt(np.maximum(lam, 0.0)), phi


class WangMaterial:
    """The Wang et al. 2011 table (README interpretation) as a conservative energy.

    ARCSim's force is the secant stress S = M(t(G)) G with t(G) the table lookup held constant
    (not a gradient). The literal energy 1/2 G.M(t(G)).G has a stress *drop* where s saturates
    at w = 7/6 (30 % for gray-interlock) and loses stability there. The world uses instead the
    energy whose gradient is the secant stress along every ray tau G (proportional loading):
        psi(G) = int_0^1 S(tau G) . G d tau = 1/2 k_uu G_uu^2 + k_uv G_uu G_vv + 1/2 k_vv G_vv^2
                 + k_s G_uv^2,   k = 4 int_0^1 tau t(tau G) d tau   (= 2 t for constant t).
    So uniaxial probes return exactly K(G) = 2 t_uu(s(G), 0) etc. Along a ray the principal
    direction is fixed and w(tau G) = sqrt(1 + 2 tau g1), g1 the largest eigenvalue of G, which
    gives the closed form of `ray_mean`. Smoothing, all documented here:
    - the angle: the periodic C2 cubic spline through the five rows (exact at the nodes; a
      bilinear kink at the 0 and 90 deg nodes, where uniaxial tests sit, stalls Newton);
    - near isotropic strain, where the principal direction is undefined, the angle dependence
      fades into its mean over angles (EPS_ISO), and the cone of g1 is rounded (EPS_CONE);
    - t_s >= SHEAR_FLOOR x row 0's t_s: rows with t_s < 0 (ARCSim clamps them to 0) leave a
      stretched cloth with no shear stiffness, and the angle-dependent coupling then makes it
      collapse in a zig-zag shear pattern (no equilibrium under 0.5 N at divisions 10).
    psi is differentiated numerically (numeric_derivs)."""

    kind = "wang2011"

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

    def directions(self, e: np.ndarray) -> np.ndarray:
        """The angle-interpolated rows t1 (n, 4) at the principal direction of each strain,
        faded into their mean over angles near isotropy."""
        guu, gvv, gam = e[:, 0], e[:, 1], e[:, 2]
        theta = 0.5 * np.arctan2(gam, guu - gvv)                  # max principal direction, from u
        gap2 = (guu - gvv) ** 2 + gam ** 2                       # (eigenvalue gap of C / 2)^2
        mu = (4 * gap2 / (4 * gap2 + EPS_ISO ** 2))[:, None]
        return mu * self.spline(theta) + (1 - mu) * self.mean_row

    def t_along_ray(self, e: np.ndarray, rows=None) -> np.ndarray:
        """int_0^1 tau t(tau G) d tau (n, 4) for the strains e, with the angle rows frozen at
        `rows` (the directions of another configuration) or taken from e itself."""
        guu, gvv, gam = e[:, 0], e[:, 1], e[:, 2]
        dev = np.sqrt(0.25 * (guu - gvv) ** 2 + 0.25 * gam ** 2)   # half the eigenvalue gap of G
        g1 = 0.5 * (guu + gvv) + np.sqrt(dev ** 2 + EPS_CONE ** 2) - EPS_CONE
        rows = self.directions(e) if rows is None else rows
        c0 = self.floor
        return c0 / 2 + ray_mean(g1, self.stretching[0] - c0, rows - c0)

    def psi(self, e: np.ndarray, rows=None) -> np.ndarray:
        k = 4.0 * self.t_along_ray(e, rows)
        guu, gvv, guv = e[:, 0], e[:, 1], 0.5 * e[:, 2]
        return (0.5 * k[:, 0] * guu ** 2 + k[:, 1] * guu * gvv + 0.5 * k[:, 2] * gvv ** 2
                + k[:, 3] * guv ** 2)

    def membrane(self, e, frozen=None):
        return numeric_derivs(self.psi, e, extra=frozen)

    def hinge(self, alpha, kappa):
        """Psi, Psi', Psi'' of the secant bending energy: the moment is ARCSim's ke(kappa) theta
        force exactly (the literal ke(kappa) theta^2 energy would drop at kappa / 2 = 20 1/m)."""
        return bend_curves(self.bending, alpha).derivs(kappa)

    def bend_ke(self, alpha, kappa):
        return wang_bend_ke(self.bending, alpha, kappa)


# --- synthetic St.VK with nonlinear curves --------------------------------------------

STVK_DEFAULTS = {
    "stvk_nonlinear": {"warp": {"knots": [0.0, 0.04, 0.08], "values": [150.0, 300.0, 600.0]},
                       "weft": {"knots": [0.0, 0.04, 0.08], "values": [100.0, 180.0, 320.0]},
                       "shear": {"knots": [0.0, 0.1], "values": [15.0, 30.0]}},
    "stvk_linear": {"warp": {"knots": [0.0], "values": [300.0]},
                    "weft": {"knots": [0.0], "values": [180.0]},
                    "shear": {"knots": [0.0], "values": [20.0]}},
}
BEND_DEFAULTS = {"bend_warp": 8e-6, "bend_weft": 4e-6}


def bend_ke_from_B(B_warp: float, B_weft: float) -> tuple[float, float]:
    """Hinge stiffnesses (ke_w, ke_f) whose cylinder probes on the world mesh are (B_warp, B_weft)."""
    a, b = BEND_CAL_A, BEND_CAL_B
    det = a * a - b * b
    return (a * B_warp - b * B_weft) / det, (a * B_weft - b * B_warp) / det


class StvkMaterial:
    """psi = P_u(G_uu) + P_v(G_vv) + P_s(2 G_uv): diagonal, no Poisson coupling (analytic
    derivatives). Bending ke(alpha) = ke_w sin^2 alpha + ke_f cos^2 alpha (alpha between the
    hinge edge and u: a fold line along v bends the warp), constant in curvature."""

    def __init__(self, kind: str, curves: dict, bend_warp: float, bend_weft: float, density: float):
        self.kind, self.name = kind, kind
        self.curves = curves
        self.B = (float(bend_warp), float(bend_weft))
        self.ke = bend_ke_from_B(*self.B)
        self.density = float(density)

    def psi(self, e):
        return sum(self.curves[c].derivs(e[:, i])[0] for i, c in enumerate(("warp", "weft", "shear")))

    def directions(self, e):
        return None                       # no direction dependence: nothing to freeze

    def membrane(self, e, frozen=None):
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
    bend = {k: float(spec.get(k, BEND_DEFAULTS[k])) for k in BEND_DEFAULTS}
    return StvkMaterial(kind, curves, bend["bend_warp"], bend["bend_weft"],
                        spec.get("density", SYNTHETIC_DENSITY))


def load_truth(truth):
    """The world's material from `world.truth`: a shipped table name, a path to a table .json
    (relative to the current directory), or {"synthetic": "stvk_nonlinear" | "stvk_linear", ...}."""
    if isinstance(truth, dict):
        if "synthetic" not in truth:
            raise ValueError("world.truth: a dict must name a synthetic material ({'synthetic': 'stvk_nonlinear'})")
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
