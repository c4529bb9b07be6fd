"""Hidden effects of the virtual world: physics and sensor faults the fitted models may lack
(issue 3, discrepancy discovery), and measurement glitches that are not causes.

A specimen's `world.effects` is a list of {cause, magnitude, ...extra keys}; RANGES gives, per
cause, the range the tests draw magnitudes from (draw_effect) and the default used when no
magnitude is given. docs/diagnose.md ("Hidden effects of the virtual rig") describes each one.

Material effects wrap the truth material (EffectMaterial): additive energy terms built from the
base material's own zero-strain stiffness k0 (so they apply to any truth, conservative or the
secant Wang tables), a stiffness patch bound to the world mesh, and two dissipative elements
whose internal variables the world carries from frame to frame (State.z):

- hysteresis: a Jenkins (Prandtl) element per triangle and strain component (a spring k_h in
  series with a Coulomb slider of yield stress sigma_y) in parallel with the elastic stress;
  the return mapping q = clip(q_old + k_h (e - e_old), -sigma_y, sigma_y) is the gradient of a
  convex incremental potential, exact for a strain path that is monotone over the step, so it
  is rate independent and substeps only matter where the strain reverses;
- rate_dependence: a Kelvin-Voigt dashpot eta de/dt in parallel, substepped to `substep_s`:
  de/dt by variable-step BDF2 (second order; backward Euler on the first step and where the
  step grows by more than 2x), a stress eta (a e - b) / dt that is the gradient of the convex
  incremental potential eta / (2 a dt) |a e - b|^2.

Sensor effects (force_sensor_offset, time_offset) and glitches change only the readings.
"""
from __future__ import annotations

import math
import zlib

import numpy as np

from .materials import BEND_CAL_A, BEND_CAL_B
from .world import SIZE

# cause -> (lo, hi, default) of `magnitude`; the meaning and units are in MEANING
RANGES = {
    "hysteresis": (3.0, 6.0, 4.0),
    "strain_stiffening": (0.5, 3.0, 1.5),
    "anisotropy": (0.5, 1.5, 0.8),
    "poisson_coupling": (0.5, 0.8, 0.65),
    "bending_nonlinearity": (0.25, 1.5, 0.6),
    "bending_anisotropy": (0.45, 2.0, 1.0),
    "rate_dependence": (1.5, 6.0, 3.0),
    "heterogeneity": (1.5, 4.0, 2.5),
    "force_sensor_offset": (0.08, 0.2, 0.12),   # raised by the lead: below 0.08 N the position effect is within the noise
    "time_offset": (0.3, 1.2, 0.6),
}
MEANING = {
    "hysteresis": "yield stress sigma_y of the friction element, N/m, per strain component",
    "strain_stiffening": "a in K(e) = K_base(e) + a k0 (e / strain_ref)^2 (dimensionless)",
    "anisotropy": "weft membrane stiffness x (1 + magnitude) (and shear x (1 + shear))",
    "poisson_coupling": "k_uv / sqrt(k0_uu k0_vv) of the coupling k_uv G_uu G_vv (like a Poisson ratio)",
    "bending_nonlinearity": "b in ke(kappa) = ke0 (1 + b |kappa| / curvature_ref) (dimensionless)",
    "bending_anisotropy": "weft bending stiffness x (1 + magnitude), warp unchanged",
    "rate_dependence": "retardation time tau = eta / k0 of the Kelvin-Voigt dashpot, s",
    "heterogeneity": "membrane stiffness x (1 + magnitude) inside the patch",
    "force_sensor_offset": "load-cell bias added to the reading, N",
    "time_offset": "the force stream reads the true force at t + magnitude, s",
}
# extra keys: cause -> {key: default} (None: computed, see parse_effects)
EXTRA = {
    "hysteresis": {"stiffness_ratio": 5.0, "substeps": 1},      # sticks up to sigma_y / (5 k0)
    "strain_stiffening": {"strain_ref": 0.05},
    "anisotropy": {"shear": None},
    "poisson_coupling": {},
    "bending_nonlinearity": {"curvature_ref": 20.0},
    "bending_anisotropy": {},
    "rate_dependence": {"substep_s": None},
    "heterogeneity": {"center_m": None, "radius_m": None, "edge_m": 0.004, "bending": True},
    "force_sensor_offset": {"cord": None},
    "time_offset": {},
}
MATERIAL_CAUSES = ("hysteresis", "strain_stiffening", "anisotropy", "poisson_coupling",
                   "bending_nonlinearity", "bending_anisotropy", "rate_dependence", "heterogeneity")
GLITCHES = {
    "force_dropout": {"cord": None, "frame": None, "experiment": None},
    "marker_loss": {"first_frame": None, "n_frames": None, "center_m": None, "radius_m": 0.02,
                    "experiment": None},
}
# Solid (soft-tissue) specimens, rig.virtual.tissue: cause -> (lo, hi, default) of `magnitude`,
# on an effect-free truth (world.truth: homogeneous_foam). Chosen so the effect is well above
# the rig's noise (0.3 mm markers, 2 % force) on 5 pokes of 2-6 mm with a 20 mm disc
# (bench/bench_diagnose_solid.py; docs/diagnose.md "Solid specimens").
SOLID_RANGES = {
    "heterogeneity": (3.0, 5.0, 4.0),
    "strain_stiffening": (3.0, 6.0, 4.0),     # alpha 3 (beta 4): held-out gain 45%, the null's 21%
}
SOLID_MEANING = {
    "heterogeneity": "a stiff ellipsoidal inclusion: mu and lambda x (1 + magnitude) inside it",
    "strain_stiffening": "alpha of psi += mu alpha / (2 beta) (exp(beta s) - 1 - beta s), s = I1 - 3 - 2 ln J",
}
# extra keys (None: computed from the seed, rig.virtual.tissue.apply_effects)
SOLID_EXTRA = {
    "heterogeneity": {"center_m": None, "radii_m": [0.025, 0.025, 0.014], "width_rel": 0.1, "seed": None},
    "strain_stiffening": {"beta": 4.0},
}
PATCH_MARGIN = 0.012             # m, a seeded patch stays this far inside the sample (off the clips)
PATCH_RADIUS_M = (0.02, 0.03)    # m, range of the seeded patch radius
SUBSTEP_PER_TAU = 16             # default rate substep: tau / this, at most MAX_SUBSTEP_S
MAX_SUBSTEP_S = 0.25


class EffectError(ValueError):
    """A bad world.effects / world.glitches entry; the message names the key."""


# --- configuration ---------------------------------------------------------------------

def _number(value, at):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise EffectError(f"{at}: expected a finite number, found {value!r}")
    return float(value)


def _point(value, at):
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(0.0 <= _number(v, at) <= SIZE for v in value)):
        raise EffectError(f"{at}: expected [u, v] in metres inside the {SIZE:g} m sample, found {value!r}")
    return [float(v) for v in value]


def _positive(value, at):
    v = _number(value, at)
    if v <= 0:
        raise EffectError(f"{at}: must be > 0, found {value!r}")
    return v


def _bound(at, v, ok, what):
    if not ok:
        raise EffectError(f"{at}: {v!r} out of bounds ({what})")


def parse_effects(effects, seed: int = 0, where: str = "world.effects") -> list[dict]:
    """Validated effects with defaults filled: [{cause, magnitude, **extra}]."""
    if effects is None:
        return []
    if not isinstance(effects, list):
        raise EffectError(f"{where}: expected a list of {{cause, magnitude}} objects, found {effects!r}")
    out, seen = [], set()
    for i, eff in enumerate(effects):
        at = f"{where}[{i}]"
        if isinstance(eff, str):
            raise NotImplementedError(f"{at}: the bare-name form {eff!r} is not implemented; write "
                                      f"{{cause: {eff}, magnitude: ...}}")
        if not isinstance(eff, dict):
            raise EffectError(f"{at}: expected an object {{cause, magnitude, ...}}, found {eff!r}")
        if "cause" not in eff:
            raise EffectError(f"{at}.cause: missing")
        cause = eff["cause"]
        if cause not in RANGES:
            raise EffectError(f"{at}.cause: {cause!r} is not one of {', '.join(RANGES)}")
        if cause in seen:
            raise EffectError(f"{at}.cause: {cause} is given twice")
        seen.add(cause)
        known = {"cause", "magnitude", *EXTRA[cause]}
        for k in eff:
            if k not in known:
                raise EffectError(f"{at}.{k}: unknown key for cause {cause} (known: {', '.join(sorted(known))})")
        m = _number(eff.get("magnitude", RANGES[cause][2]), f"{at}.magnitude")
        e = {"cause": cause, "magnitude": m}
        for k, default in EXTRA[cause].items():
            e[k] = eff.get(k, default)
        _check(e, at, seed)
        out.append(e)
    return out


def _check(e, at, seed):
    """Physical bounds of the magnitude and the extra keys; computed defaults filled in."""
    c, m, am = e["cause"], e["magnitude"], f"{at}.magnitude"
    if c in ("hysteresis", "strain_stiffening", "bending_nonlinearity", "rate_dependence"):
        _bound(am, m, m >= 0, "must be >= 0")
    if c in ("anisotropy", "heterogeneity"):
        _bound(am, m, m > -1, "stiffness x (1 + magnitude) must stay > 0")
    if c == "poisson_coupling":
        _bound(am, m, abs(m) < 0.95, "|k_uv| / sqrt(k_uu k_vv) < 0.95 keeps the energy positive definite")
    if c == "bending_anisotropy":
        _bound(am, m, -1 < m <= 5, "between -1 and 5: the warp hinge stiffness stays positive")
    if c == "hysteresis":
        e["stiffness_ratio"] = _positive(e["stiffness_ratio"], f"{at}.stiffness_ratio")
        n = e["substeps"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise EffectError(f"{at}.substeps: expected an integer >= 1, found {n!r}")
    if c == "strain_stiffening":
        e["strain_ref"] = _positive(e["strain_ref"], f"{at}.strain_ref")
    if c == "bending_nonlinearity":
        e["curvature_ref"] = _positive(e["curvature_ref"], f"{at}.curvature_ref")
    if c == "anisotropy":
        e["shear"] = m if e["shear"] is None else _number(e["shear"], f"{at}.shear")
        _bound(f"{at}.shear", e["shear"], e["shear"] > -1, "shear stiffness x (1 + shear) must stay > 0")
    if c == "rate_dependence":
        e["substep_s"] = (min(MAX_SUBSTEP_S, max(m, 1e-3) / SUBSTEP_PER_TAU) if e["substep_s"] is None
                          else _positive(e["substep_s"], f"{at}.substep_s"))
    if c == "heterogeneity":
        rng = np.random.default_rng([int(seed), zlib.crc32(b"heterogeneity")])
        r0, uv0 = rng.uniform(*PATCH_RADIUS_M), rng.uniform(0.0, 1.0, 2)   # both drawn: one stream
        r = r0 if e["radius_m"] is None else _positive(e["radius_m"], f"{at}.radius_m")
        _bound(f"{at}.radius_m", r, r < SIZE / 2, f"must be < {SIZE / 2:g} m")
        if e["center_m"] is None:
            lo = min(r + PATCH_MARGIN, SIZE / 2)
            e["center_m"] = list(lo + uv0 * (SIZE - 2 * lo))
        else:
            e["center_m"] = _point(e["center_m"], f"{at}.center_m")
        e["radius_m"] = r
        e["edge_m"] = _number(e["edge_m"], f"{at}.edge_m")
        _bound(f"{at}.edge_m", e["edge_m"], 0 <= e["edge_m"] < 2 * r, "between 0 and the diameter")
        if not isinstance(e["bending"], bool):
            raise EffectError(f"{at}.bending: expected true or false, found {e['bending']!r}")
    if c == "force_sensor_offset" and e["cord"] is not None and not isinstance(e["cord"], str):
        raise EffectError(f"{at}.cord: expected a cord name, found {e['cord']!r}")


def parse_glitches(glitches, where: str = "world.glitches") -> list[dict]:
    """Validated glitches with their keys (None: seeded per experiment at capture)."""
    if glitches is None:
        return []
    if not isinstance(glitches, list):
        raise EffectError(f"{where}: expected a list of {{type, ...}} objects, found {glitches!r}")
    out = []
    for i, g in enumerate(glitches):
        at = f"{where}[{i}]"
        if not isinstance(g, dict) or "type" not in g:
            raise EffectError(f"{at}.type: missing (one of {', '.join(GLITCHES)})")
        kind = g["type"]
        if kind not in GLITCHES:
            raise EffectError(f"{at}.type: {kind!r} is not one of {', '.join(GLITCHES)}")
        known = {"type", *GLITCHES[kind]}
        for k in g:
            if k not in known:
                raise EffectError(f"{at}.{k}: unknown key for {kind} (known: {', '.join(sorted(known))})")
        e = {"type": kind, **{k: g.get(k, d) for k, d in GLITCHES[kind].items()}}
        for k in ("frame", "first_frame", "n_frames"):
            if e.get(k) is not None and (isinstance(e[k], bool) or not isinstance(e[k], int) or e[k] < 0):
                raise EffectError(f"{at}.{k}: expected an integer >= 0, found {e[k]!r}")
        if kind == "marker_loss":
            if e["n_frames"] is not None and e["n_frames"] < 1:
                raise EffectError(f"{at}.n_frames: expected >= 1, found {e['n_frames']!r}")
            e["radius_m"] = _positive(e["radius_m"], f"{at}.radius_m")
            if e["center_m"] is not None:
                e["center_m"] = _point(e["center_m"], f"{at}.center_m")
        for k in ("cord", "experiment"):
            if e.get(k) is not None and not isinstance(e[k], str):
                raise EffectError(f"{at}.{k}: expected a name, found {e[k]!r}")
        out.append(e)
    return out


def draw_effect(cause: str, seed: int, kind: str = "cloth") -> dict:
    """{cause, magnitude}: the magnitude drawn uniformly in RANGES[cause] (SOLID_RANGES for
    kind "solid") from `seed`."""
    ranges = SOLID_RANGES if kind == "solid" else RANGES
    if cause not in ranges:
        raise EffectError(f"cause: {cause!r} is not one of {', '.join(ranges)}")
    lo, hi, _ = ranges[cause]
    rng = np.random.default_rng([int(seed), zlib.crc32(cause.encode("utf-8"))])
    return {"cause": cause, "magnitude": float(rng.uniform(lo, hi))}


# --- material effects ------------------------------------------------------------------

def smooth_disc(points: np.ndarray, center, radius: float, edge: float) -> np.ndarray:
    """1 inside the disc, 0 outside, a C1 smoothstep over `edge` (m) across the rim."""
    r = np.linalg.norm(points - np.asarray(center), axis=1)
    if edge <= 0:
        return (r <= radius).astype(float)
    t = np.clip((r - (radius - edge / 2)) / edge, 0.0, 1.0)
    return 1.0 - t * t * (3 - 2 * t)


class EffectMaterial:
    """The truth material with the world's material effects (module docstring). Any attribute
    it does not define (density, kind, t, bend_ke, ...) is the base material's."""

    def __init__(self, base, effects: list[dict], mesh=None):
        self.base = base
        self.fx = {e["cause"]: e for e in effects}
        self.conservative = getattr(base, "conservative", True)
        _, _, D0 = base.membrane(np.zeros((1, 3)))
        self.k0 = np.diag(D0[0]).copy()                   # zero-strain tangent, per component
        if np.any(self.k0 <= 0):
            raise EffectError(f"world.effects: the truth's zero-strain stiffness {self.k0} is not positive")
        self.patch_tri = self.patch_hinge = None
        het = self.fx.get("heterogeneity")
        if het is not None and mesh is not None:
            c, r, w = het["center_m"], het["radius_m"], het["edge_m"]
            centroid = mesh.uv[mesh.tris].mean(axis=1)
            self.patch_tri = het["magnitude"] * smooth_disc(centroid, c, r, w)
            if het["bending"]:
                mid = 0.5 * (mesh.uv[mesh.hinges[:, 0]] + mesh.uv[mesh.hinges[:, 1]])
                self.patch_hinge = het["magnitude"] * smooth_disc(mid, c, r, w)
        hys, rate = self.fx.get("hysteresis"), self.fx.get("rate_dependence")
        self.internal = hys is not None or rate is not None
        if hys is not None:
            self.sigma_y = hys["magnitude"]
            self.k_h = hys["stiffness_ratio"] * self.k0
        self.substeps = hys["substeps"] if hys is not None else 1
        if rate is not None:
            self.eta = rate["magnitude"] * self.k0
            self.max_dt = rate["substep_s"]
        else:
            self.max_dt = None

    def __getattr__(self, name):
        if name == "base":                                 # not yet set (copy, pickle)
            raise AttributeError(name)
        return getattr(self.base, name)

    # -- membrane ------------------------------------------------------------------------

    def membrane(self, e, frozen=None, history=None):
        """psi (None for a secant base), S, D of the base plus the effects' terms; with
        `history` (z, dt) also the dissipative elements' incremental potentials."""
        psi, S, D = self.base.membrane(e, frozen)
        psi = None if psi is None else psi.copy()
        S, D = S.copy(), D.copy()
        if self.patch_tri is not None:
            if len(e) != len(self.patch_tri):
                raise ValueError(f"heterogeneity: {len(e)} strain rows for {len(self.patch_tri)} triangles")
            f = 1.0 + self.patch_tri
            psi = None if psi is None else psi * f
            S *= f[:, None]
            D *= f[:, None, None]
        terms = []
        fx, k0 = self.fx, self.k0
        if "strain_stiffening" in fx:                  # K = K_base + a k0 (e / e_ref)^2
            a = fx["strain_stiffening"]["magnitude"] * k0 / fx["strain_stiffening"]["strain_ref"] ** 2
            terms.append(((a * e ** 4 / 4).sum(1), a * e ** 3, _diag(3 * a * e ** 2)))
        if "anisotropy" in fx:                         # the base's own weft (and shear) response, scaled
            an = fx["anisotropy"]
            for i, m in ((1, an["magnitude"]), (2, an["shear"])):
                one = np.zeros_like(e)
                one[:, i] = e[:, i]
                p, s, d = self.base.membrane(one, frozen)    # frozen: a Picard step of a secant base
                Si, Di = np.zeros_like(e), np.zeros_like(D)
                Si[:, i], Di[:, i, i] = m * s[:, i], m * d[:, i, i]
                terms.append((None if p is None else m * p, Si, Di))
        if "poisson_coupling" in fx:                   # k_uv G_uu G_vv
            kuv = fx["poisson_coupling"]["magnitude"] * math.sqrt(k0[0] * k0[1])
            Si = np.zeros_like(e)
            Si[:, 0], Si[:, 1] = kuv * e[:, 1], kuv * e[:, 0]
            Di = np.zeros_like(D)
            Di[:, 0, 1] = Di[:, 1, 0] = kuv
            terms.append((kuv * e[:, 0] * e[:, 1], Si, Di))
        if history is not None:
            terms += self._dissipative(e, *history)
        for p, s, d in terms:
            if psi is not None:
                psi = psi + p
            S += s
            D += d
        return psi, S, D

    def _dissipative(self, e, z, dt):
        out = []
        de = e - z["e"]
        if "hysteresis" in self.fx:                    # Jenkins element: return mapping, its potential
            sy, kh, q0 = self.sigma_y, self.k_h, z["q"]
            y = q0 + kh * de
            q = np.clip(y, -sy, sy)
            elastic = np.abs(y) <= sy
            # int_{e_old}^{e} q: elastic part up to the yield point, then sigma_y times the slip
            y_end = np.where(elastic, y, np.sign(y) * sy)
            phi = (y_end ** 2 - q0 ** 2) / (2 * kh) + np.where(elastic, 0.0, np.abs(y) - sy) * sy / kh
            out.append((phi.sum(1), q, _diag(np.where(elastic, kh, 0.0))))
        if "rate_dependence" in self.fx and dt > 0:    # Kelvin-Voigt: eta de/dt = eta (a e - b) / dt
            a, b = bdf2(z, dt)
            c = self.eta / dt
            r = a * e - b                               # potential a/2 |e - b/a|^2: small near the step
            out.append(((0.5 * c * r * r / a).sum(1), c * r, _diag(np.broadcast_to(a * c, e.shape))))
        return out

    def internal_init(self, n_tris: int) -> dict:
        """Rest: no strain, no friction stress."""
        z = {"e": np.zeros((n_tris, 3))}
        if "hysteresis" in self.fx:
            z["q"] = np.zeros((n_tris, 3))
        if "rate_dependence" in self.fx:
            z["e_prev"], z["dt_prev"] = z["e"], 0.0
        return z

    def internal_update(self, e, z, dt) -> dict:
        """The internal variables after an accepted step to strain e."""
        out = {"e": np.array(e, dtype=float, copy=True)}
        if "hysteresis" in self.fx:
            out["q"] = np.clip(z["q"] + self.k_h * (e - z["e"]), -self.sigma_y, self.sigma_y)
        if "rate_dependence" in self.fx:                # a zero-time step (mounting) starts afresh
            out["e_prev"], out["dt_prev"] = z["e"], max(float(dt), 0.0)
        return out

    # -- bending -------------------------------------------------------------------------

    def hinge(self, alpha, kappa):
        P, dP, d2P = self.base.hinge(alpha, kappa)
        if self.patch_hinge is not None:
            f = 1.0 + self.patch_hinge
            P, dP, d2P = P * f, dP * f, d2P * f
        fx = self.fx
        if "bending_nonlinearity" in fx or "bending_anisotropy" in fx:
            ke0 = self.base.hinge(alpha, np.zeros_like(kappa))[2]
            a = np.abs(kappa)
            if "bending_nonlinearity" in fx:           # ke = ke0 (1 + b |kappa| / kappa_ref)
                c = ke0 * fx["bending_nonlinearity"]["magnitude"] / fx["bending_nonlinearity"]["curvature_ref"]
                P, dP, d2P = P + c * a ** 3 / 3, dP + c * a * kappa, d2P + 2 * c * a
            if "bending_anisotropy" in fx:
                cw, cf = bend_anisotropy_factors(fx["bending_anisotropy"]["magnitude"])
                s2 = np.sin(alpha) ** 2
                c = ke0 * (cw * s2 + cf * (1 - s2))
                P, dP, d2P = P + 0.5 * c * kappa ** 2, dP + c * kappa, d2P + c
        return P, dP, d2P

    def bend_ke(self, alpha, kappa):
        """The hinge stiffness ke = Psi'(kappa) / kappa (Psi'' at 0)."""
        kappa = np.asarray(kappa, dtype=float)
        P, dP, d2P = self.hinge(alpha, kappa)
        small = np.abs(kappa) < 1e-12
        return np.where(small, d2P, dP / np.where(small, 1.0, kappa))


def bdf2(z: dict, dt: float):
    """(a, b) with de/dt ~ (a e - b) / dt at the end of a step dt from z: variable-step BDF2
    through e_prev, e_old (step ratio w = dt / dt_prev), backward Euler (a = 1, b = e_old) on
    a first step or where w > 2 (BDF2 is zero-stable only for w < 1 + sqrt 2)."""
    e0, dtp = z["e"], z["dt_prev"]
    if dtp <= 0 or dt > 2 * dtp:
        return 1.0, e0
    w = dt / dtp
    return (1 + 2 * w) / (1 + w), (1 + w) * e0 - w * w / (1 + w) * z["e_prev"]


def _diag(v: np.ndarray) -> np.ndarray:
    out = np.zeros(v.shape + (3,))
    idx = np.arange(3)
    out[:, idx, idx] = v
    return out


def bend_anisotropy_factors(m: float) -> tuple[float, float]:
    """(c_w, c_f): hinge stiffness ke0 (1 + c_w sin^2 + c_f cos^2) whose cylinder probes keep
    B_warp and scale B_weft by (1 + m) (the world's calibration: B_warp = a ke_w + b ke_f)."""
    a, b = BEND_CAL_A, BEND_CAL_B
    cf = m * a / (a - b)
    return -b * cf / a, cf


def wrap_material(base, effects: list[dict], mesh=None):
    """The truth with its material effects (parsed), or the base itself when there are none."""
    mat = [e for e in effects if e["cause"] in MATERIAL_CAUSES]
    return EffectMaterial(base, mat, mesh) if mat else base


# --- sensor effects and glitches -------------------------------------------------------

def path_tension(path, i: int, times: np.ndarray) -> np.ndarray:
    """Tension of cord i at `times` along the load path (piecewise linear between its loads,
    held before the first and after the last)."""
    tp = np.array([load.time for load in path])
    Tp = np.array([load.tension[i] for load in path])
    return np.interp(times, tp, Tp)


def true_tension(effects, proto, i: int) -> np.ndarray:
    """What the load cell of cord i senses at each frame: the frame's tension, or with a
    time_offset the tension at t + offset along the load path."""
    off = next((e["magnitude"] for e in effects if e["cause"] == "time_offset"), None)
    if off is None:
        return np.array([load.tension[i] for load in proto.loads])
    path = proto.path if proto.path is not None else proto.loads
    return path_tension(path, i, np.asarray(proto.time_s, dtype=float) + off)


def cell_bias(effects, cord: str, cords: list[str]) -> float:
    """The extra load-cell bias (N) of `cord`."""
    for e in effects:
        if e["cause"] == "force_sensor_offset":
            if e["cord"] is not None and e["cord"] not in cords and cords:
                raise EffectError(f"world.effects: force_sensor_offset.cord: {e['cord']!r} is not a cord of "
                                  f"this experiment ({', '.join(cords)})")
            if e["cord"] is None or e["cord"] == cord:
                return e["magnitude"]
    return 0.0


def glitch_rng(seed: int, experiment: str, i: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(experiment.encode("utf-8")), zlib.crc32(b"glitch"), i])


def resolve_glitches(glitches, seed: int, experiment: str, n_frames: int, cords: list[str]) -> list[dict]:
    """The glitches of this experiment with every seeded key drawn (frame ranges clipped)."""
    out = []
    for i, g in enumerate(glitches):
        if g["experiment"] is not None and g["experiment"] != experiment:
            continue
        rng = glitch_rng(seed, experiment, i)
        g = dict(g)
        at = f"world.glitches[{i}]"
        if g["type"] == "force_dropout":
            pick_cord, pick_frame = rng.integers(0, max(len(cords), 1)), rng.integers(1, max(n_frames, 2))
            if not cords:
                continue
            if g["cord"] is None:
                g["cord"] = cords[pick_cord]
            elif g["cord"] not in cords:
                raise EffectError(f"{at}.cord: {g['cord']!r} is not a cord of {experiment} ({', '.join(cords)})")
            g["frame"] = int(pick_frame) if g["frame"] is None else g["frame"]
            if g["frame"] >= n_frames:
                raise EffectError(f"{at}.frame: {g['frame']} is beyond the {n_frames} frames of {experiment}")
        else:
            n_pick = max(1, n_frames // 4)
            n = n_pick if g["n_frames"] is None else g["n_frames"]
            first = rng.integers(0, max(n_frames - n, 0) + 1)
            centre = rng.uniform(0.0, SIZE, 2)
            g["n_frames"] = n
            g["first_frame"] = int(first) if g["first_frame"] is None else g["first_frame"]
            if g["first_frame"] >= n_frames:
                raise EffectError(f"{at}.first_frame: {g['first_frame']} is beyond the {n_frames} frames "
                                  f"of {experiment}")
            g["center_m"] = list(centre) if g["center_m"] is None else g["center_m"]
        out.append(g)
    return out


def drop_readings(glitches, cord: str, reading: np.ndarray) -> np.ndarray:
    """force_dropout: the reading of that frame misread as exactly zero."""
    for g in glitches:
        if g["type"] == "force_dropout" and g["cord"] == cord:
            reading = reading.copy()
            reading[g["frame"]] = 0.0
    return reading


def lose_markers(glitches, rest_uv: np.ndarray, pos: np.ndarray, conf: np.ndarray):
    """marker_loss: the tracked vertices within radius_m of center_m lost (NaN, confidence 0)
    over frames first_frame .. first_frame + n_frames - 1."""
    for g in glitches:
        if g["type"] != "marker_loss":
            continue
        lost = np.linalg.norm(rest_uv - np.asarray(g["center_m"]), axis=1) <= g["radius_m"]
        f = slice(g["first_frame"], g["first_frame"] + g["n_frames"])
        pos, conf = pos.copy(), conf.copy()
        pos[f, lost] = np.nan
        conf[f, lost] = 0.0
    return pos, conf
