"""Extended cloth models for the diagnosis: a baseline cloth model (ddsim.cloth.models) plus the
effect terms that candidate causes add, and a least-squares problem over their parameters with
exact first-order sensitivities (dx/dtheta = -H^-1 dg/dtheta, as in ddsim.fit).

Each extension is zero at its neutral value, so the baseline is the extended model at theta = 0
and a score test on the baseline's residuals needs only the Jacobian columns there.

- ties: a curve tied to another (isotropic baseline: weft = warp) shares its parameters;
  untying it is the `anisotropy` / `bending_anisotropy` extension.
- knots: an inserted control point (`strain_stiffening`, `bending_nonlinearity`).
- friction s (N/m), stick strain e_s: internal friction of the membrane, a Jenkins element per
  element and strain component (a spring s / e_s in series with a slider of yield stress s, in
  parallel with the elastic stress). Its normalized state u in [-1, 1] is a play operator of the
  element's own strain, u = clip(u_prev + (eps - eps_prev) / e_s, -1, 1), and the stress s u is the
  gradient of the convex incremental potential s e_s Phi(u_prev + (eps - eps_prev) / e_s),
  Phi(y) = y^2 / 2 inside |y| <= 1, |y| - 1/2 beyond (return mapping, backward Euler). The
  stress is linear in s at fixed u: the score test at s = 0 sees the play operator along the
  current model's strains. The state starts at rest (u = 0, eps = 0) before the first frame.
- viscosity eta (N s/m): Kelvin-Voigt stress eta d eps/dt, backward Euler between frames:
  energy eta / (2 dt) sum A (eps - eps_prev)^2 (the previous frame's simulated strain).
- poisson k (N/m): the warp-weft coupling k G_uu G_vv the diagonalized St.VK leaves out, fitted
  as rho = k / sqrt(k_uu(0) k_vv(0)) (like a Poisson ratio; the virtual rig's own measure) with
  |rho| <= POISSON_RATIO_MAX: the membrane energy's Hessian in (G_uu, G_vv), [[k_uu, k], [k, k_vv]],
  is positive definite only while k^2 < k_uu k_vv (Cauchy-Schwarz); past that the energy is
  indefinite and the frames' Newton solves fail.
- patch a: membrane and bending stiffness times 1 + a b(u), b a smooth disc of given centre and radius.
- bias b (N) per load cell: the cord pulls with (reading - b).
- time_offset d (s): the force reading at time t is the force at t + d.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp

from ddsim.cloth import wang
from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.experiment import initial_positions
from ddsim.cloth.models import BENDING, MEMBRANE, ClothModel
from ddsim.cloth.statics import FrameBC
from ddsim.solve import SolveError, factorize

# initial stick strain e_s of the friction element: the strain over which a reversed element
# sticks before it slips (fitted with s; the fit's bounds are fitting.STICK_BOUNDS)
STICK_STRAIN = 2e-3
POSITION_FLOOR = 1e-4      # m: residual scale when a bundle states no position noise
PATCH_EDGE = 0.25          # smooth edge of the patch, as a fraction of its radius
# bound on |rho| = |k| / sqrt(k_uu(0) k_vv(0)), a margin below 1: with k_uu = k_vv the softest
# membrane mode (G_uu = -G_vv) keeps 10% of its stiffness
POISSON_RATIO_MAX = 0.9
COUPLED = ("stretch_warp", "stretch_weft")   # the curves of G_uu and G_vv that the coupling joins
# Hessian assemblies a Levenberg-Marquardt trial's frame solve may take (fitting.levenberg_marquardt):
# the trial solves of the CI poisson specimen took at most 124 (43 once no trial sits on the bound),
# one that fails ~1050 (Scene.solve's 200 chord iterations, then 200 plain ones; ddsim.solve.newton).
# Friction trials whose stress makes the flat sheet a saddle (gradient 1e-6, then it buckles) took
# 27-143 when they converged; at 300 the ones that never did cost a third of a friction fit (4-5 s
# each); at 150 the CI diagnoses name the same causes with the same gains (+-1%)
TRIAL_NEWTON_BUDGET = 150


class NewtonBudget(SolveError):
    """A frame solve used up its budget of Hessian assemblies (Extended.budget)."""


# --- specification --------------------------------------------------------------------------

@dataclass
class Spec:
    """A model: curves and values, ties, and effect parameters (neutral = baseline)."""
    base: str
    curves: dict
    values: dict
    ties: dict = field(default_factory=dict)         # slave curve -> master curve
    friction: float | None = None                    # None: the term is absent
    friction_strain: float = STICK_STRAIN            # stick strain e_s of the friction element (fitted with friction)
    viscosity: float | None = None
    poisson: float | None = None
    patch: dict | None = None                        # {"amp", "center" (2,), "radius"}
    bias: dict | None = None                         # load-cell (cord name) -> N
    time_offset: float | None = None
    held: tuple = ()                                 # curves kept at their values: no experiment tests them

    def copy(self, **kw):
        out = replace(self, curves=dict(self.curves), values={k: np.array(v, float) for k, v in self.values.items()},
                      ties=dict(self.ties), patch=None if self.patch is None else dict(self.patch),
                      bias=None if self.bias is None else dict(self.bias))
        for k, v in kw.items():
            setattr(out, k, v)
        return out

    def resolved_values(self):
        vals = {k: np.asarray(v, float) for k, v in self.values.items()}
        for s, m in self.ties.items():
            vals[s] = vals[m].copy()
        return vals

    def resolved_curves(self):
        cur = dict(self.curves)
        for s, m in self.ties.items():
            cur[s] = cur[m]
        return cur

    @property
    def free_curves(self):
        return [c for c in self.curves if c not in self.ties and c not in self.held]

    # parameter vector: log curve values, then linear effect parameters
    def layout(self):
        out = [("curve", c, self.curves[c].n) for c in self.free_curves]
        for name in ("friction", "viscosity", "poisson", "time_offset"):
            if getattr(self, name) is not None:
                out.append((name, None, 1))
        if self.friction is not None:
            out.append(("friction_strain", None, 1))
        if self.patch is not None:
            out.append(("patch", None, 1))
        if self.bias is not None:
            for k in sorted(self.bias):
                out.append(("bias", k, 1))
        return out

    def pack(self):
        q = []
        for kind, key, n in self.layout():
            if kind == "curve":
                q.append(np.log(np.asarray(self.values[key], float)))
            elif kind == "patch":
                q.append([self.patch["amp"]])
            elif kind == "bias":
                q.append([self.bias[key]])
            elif kind == "friction_strain":
                q.append([np.log(self.friction_strain)])
            elif kind == "poisson":
                q.append([self.poisson / poisson_scale(self)[0]])
            else:
                q.append([getattr(self, kind)])
        return np.concatenate(q) if q else np.zeros(0)

    def unpack(self, q):
        out, i, rho = self.copy(), 0, None
        for kind, key, n in self.layout():
            v = q[i:i + n]
            if kind == "curve":
                out.values[key] = np.exp(v)
            elif kind == "patch":
                out.patch["amp"] = float(v[0])
            elif kind == "bias":
                out.bias[key] = float(v[0])
            elif kind == "friction_strain":
                out.friction_strain = float(np.exp(v[0]))
            elif kind == "poisson":
                rho = float(v[0])
            else:
                setattr(out, kind, float(v[0]))
            i += n
        if rho is not None:                    # relative to the unpacked curves
            out.poisson = rho * poisson_scale(out)[0]
        return out

    def names(self):
        out = []
        for kind, key, n in self.layout():
            if kind == "curve":
                out += [f"log {key}[{j}]" for j in range(n)]
            elif kind == "bias":
                out.append(f"bias {key} (N)")
            elif kind == "friction_strain":
                out.append("log friction_strain")
            elif kind == "poisson":
                out.append("poisson ratio")
            else:
                out.append(kind)
        return out

    def to_json(self):
        d = {"base": self.base, "ties": dict(self.ties),
             "curves": {c: _curve_json(self.curves[c], self.values[c]) for c in self.free_curves}}
        if self.held:
            d["held"] = {c: _curve_json(self.curves[c], self.values[c]) for c in self.held if c not in self.ties}
        for name in ("friction", "viscosity", "poisson", "time_offset"):
            if getattr(self, name) is not None:
                d[name] = float(getattr(self, name))
        if self.friction is not None:
            d["friction_strain"] = float(self.friction_strain)
        if self.poisson is not None:
            d["poisson_ratio"] = float(self.poisson / poisson_scale(self)[0])
        if self.patch is not None:
            d["patch"] = {"amp": float(self.patch["amp"]), "center_m": [float(c) for c in self.patch["center"]],
                          "radius_m": float(self.patch["radius"])}
        if self.bias is not None:
            d["bias_N"] = {k: float(v) for k, v in self.bias.items()}
        return d


def _curve_json(curve, values):
    """knots (strain or curvature) and values; a Wang table grid adds its angle nodes (deg), the
    values then in its order: [node 0, (node 1, every angle), ...] (ddsim.cloth.wang.TableGrid)."""
    d = {"knots": np.asarray(curve.knots, float).tolist(), "values": np.asarray(values, float).tolist()}
    if hasattr(curve, "angle"):
        d["angles_deg"] = np.degrees(curve.angle).tolist()
    return d


def poisson_scale(spec: Spec):
    """sqrt(k_uu(0) k_vv(0)) (N/m), the scale of the coupling's stability bound |k| < sqrt(k_uu k_vv),
    from the stretch curves at zero strain; and its derivative by the log control values of each
    free curve, {curve: (n,)} (a tied weft adds into its master). One scale per model: a
    strain-dependent one would make k a function of the positions. On a stiffening curve the
    strain's own stiffness Psi'' = k + k' s is larger, so zero strain is where the bound is tightest."""
    vals, cur = spec.resolved_values(), spec.resolved_curves()
    k0, dlog = {}, {}
    for c in COUPLED:
        phi = cur[c].hat(np.zeros(1))[0][0]            # k(0) = phi(0) . values
        k0[c] = float(phi @ vals[c])
        m = spec.ties.get(c, c)
        # d log sqrt(k_uu k_vv) / d log v_j = phi_j v_j / (2 k(0))
        dlog[m] = dlog.get(m, 0.0) + 0.5 * phi * vals[c] / k0[c]
    s = float(np.sqrt(k0[COUPLED[0]] * k0[COUPLED[1]]))
    return s, {m: s * d for m, d in dlog.items()}


# The Wang et al. 2011 baseline's tables (ddsim.cloth.wang), sized for the diagnosis' tests (warp
# and weft strips, warp and weft bends): one angle node (the entries do not vary with the strain's
# angle: C_uu, C_vv, C_uv, C_ss apart, so orthotropic), strain nodes at 0 and ARCSim's last row
# (Green 0.18), fold lines at 0 and 90 deg over three curvature knots (1/m). Entries no test
# determines wreck the held-out refits: with the notes' five angle nodes, the baseline's held-out
# error on a hysteresis dataset was 0.997 mm and the friction candidate's 18.8 mm (against 0.911
# and 0.601 mm on one node). A protocol with bias tests can name more angles (diagnose.baseline.table).
WANG_TABLE = {"angles_deg": [0.0], "strain": [0.0, wang.STRAIN_SAT], "bend_angles_deg": [0.0, 90.0],
              "kappa": [0.0, 20.0, 40.0]}


def coarse_table(spec: Spec, level: float) -> Spec:
    """The spec on constant tables (one strain node: no strain or angle dependence, a linear
    orthotropic membrane), each component at the mean over angles of its entry interpolated at
    Green strain `level`; the effects kept. Where a table fit starts (fit_table)."""
    out = spec.copy()
    for c in wang.COMPONENTS:
        g, v = spec.curves[c], np.asarray(spec.values[c], float)
        if len(g.strain) == 1:
            continue
        A = len(g.angle)
        rows = np.vstack([np.full(A, v[0]), v[1:].reshape(-1, A)])            # (strain nodes, angles)
        at = [np.interp(level, g.strain, rows[:, a]) for a in range(A)]
        out.curves[c] = wang.TableGrid((0.0,), g.angle)
        out.values[c] = np.array([float(np.mean(at))])
    return out


def refine_table(coarse: Spec, fine: Spec) -> Spec:
    """`fine`'s table grids with every entry at `coarse`'s constant value, and `coarse`'s effects."""
    out = coarse.copy()
    for c in wang.COMPONENTS:
        out.curves[c] = fine.curves[c]
        out.values[c] = np.full(fine.curves[c].n, float(np.mean(coarse.values[c])))
    return out


def baseline_spec(base, isotropic=True, bending_isotropic=True, values=None, table=None):
    """The baseline's Spec: one control point per curve (ties for an isotropic one), or for
    base "wang" the tables of `table` (keys of WANG_TABLE; no ties: the tables are anisotropic)."""
    if base == "wang":
        t = {**WANG_TABLE, **(table or {})}
        curves = wang.default_curves(tuple(t["angles_deg"]), tuple(t["bend_angles_deg"]), tuple(t["kappa"]))
        grid = wang.default_grid(tuple(t["angles_deg"]), tuple(t["strain"]))
        curves.update({c: grid for c in wang.COMPONENTS})
        vals = values or wang.default_values(curves)
        return Spec(base, curves, {k: np.asarray(v, float) for k, v in vals.items()})
    curves = {c: StiffnessCurve([0.0]) for c in MEMBRANE + BENDING}
    vals = values or {"stretch_warp": [200.0], "stretch_weft": [200.0], "shear": [30.0],
                      "bend_warp": [2e-6], "bend_weft": [2e-6]}
    ties = {}
    if isotropic:
        ties["stretch_weft"] = "stretch_warp"
    if bending_isotropic:
        ties["bend_weft"] = "bend_warp"
    return Spec(base, curves, {k: np.asarray(v, float) for k, v in vals.items()}, ties)


# --- experiment extras ----------------------------------------------------------------------

@dataclass
class Streams:
    """What the effect terms need of an experiment beyond ddsim.cloth.experiment: the cords by
    name with their full-rate tension streams and the frame times."""
    cords: list                  # (clip index, name, t (T,), tension (T,), direction (Tf, 3) at frames)
    times: np.ndarray            # (Tf,) frame times
    tension_rate: list           # per cord: dT/dt at the frames
    fids: np.ndarray = None


def play(u_prev, de, width):
    """The friction element's normalized state after a strain step de: the play operator
    clip(u_prev + de / width, -1, 1), and where it sticks (|y| <= 1; the Jenkins return mapping)."""
    y = u_prev + de / width
    return np.clip(y, -1.0, 1.0), np.abs(y) <= 1.0


def streams_for(exp, bundle):
    names = [c.name for c in bundle.clips]
    fids = exp.frame_ids
    t = np.asarray(bundle.time_s, float)
    cords, rates = [], []
    for cord in bundle.cords:
        k = names.index(cord.clip)
        T = np.asarray(cord.tension_N, float)
        cords.append((k, cord.name, t, T, np.asarray(cord.direction, float)[fids]))
        rates.append(np.gradient(T, t)[fids] if len(t) > 1 else np.zeros(len(fids)))
    return Streams(cords, t[fids], rates, np.asarray(fids))


def frame_bc(exp, st: Streams, f, spec: Spec):
    """The frame's boundary conditions with the load-cell bias and time offset applied."""
    bc = exp.frames[f]
    if not st.cords or (spec.bias is None and spec.time_offset is None):
        return bc
    forces = [np.zeros(3) if k not in exp.cords else None for k in range(len(bc.forces))]
    for (k, name, t, T, d), _ in zip(st.cords, st.tension_rate):
        tf = st.times[f]
        if spec.time_offset is not None:
            tension = float(np.interp(tf - spec.time_offset, t, T))
        else:
            tension = float(np.interp(tf, t, T))
        if spec.bias is not None:
            tension -= spec.bias.get(name, 0.0)
        forces[k] = (forces[k] if forces[k] is not None else 0.0) + tension * d[f]
    forces = [np.zeros(3) if F is None else F for F in forces]
    return FrameBC(bc.poses, forces, bc.gravity)


def interp_slope(tq, t, T):
    """Slope of the piecewise-linear interpolant of (t, T) at tq (0 outside the samples)."""
    if len(t) < 2 or tq < t[0] or tq > t[-1]:
        return 0.0
    slopes = np.diff(T) / np.diff(t)
    j = int(np.argmin(np.abs(t - tq)))
    if abs(t[j] - tq) <= 1e-9 * max(1.0, abs(tq)):       # on a sample: the mean of the two sides
        return float(np.mean(slopes[max(j - 1, 0):j + 1]))
    return float(slopes[int(np.searchsorted(t, tq, side="right") - 1)])


def force_jacobian(exp, st: Streams, f, spec: Spec):
    """d(force on each driven clip)/d(effect parameter): {param key: [(clip index, (3,))]}."""
    out = {}
    if not st.cords:
        return out
    for (k, name, t, T, d), rate in zip(st.cords, st.tension_rate):
        if spec.time_offset is not None:
            r = interp_slope(st.times[f] - spec.time_offset, t, T)
            out.setdefault(("time_offset", None), []).append((k, -r * d[f]))
        if spec.bias is not None and name in spec.bias:
            out.setdefault(("bias", name), []).append((k, -d[f]))
    return out


# --- the extended energy ----------------------------------------------------------------------

def patch_field(uv, center, radius):
    """Smooth disc indicator b(u) in [0, 1]: 1 inside radius - edge, 0 beyond radius + edge."""
    r = np.linalg.norm(uv - np.asarray(center), axis=1)
    w = PATCH_EDGE * radius
    return 0.5 * (1.0 - np.tanh((r - radius) / (0.5 * w)))


def scaled_model(model: ClothModel, spec: Spec) -> ClothModel:
    """The baseline model with the spec's values and, for a patch, its weights times 1 + a b."""
    m = model.with_curves(spec.resolved_curves(), spec.resolved_values())
    if spec.patch is None or spec.patch["amp"] == 0.0:
        return m
    a, c, r = spec.patch["amp"], spec.patch["center"], spec.patch["radius"]
    return m.reweighted(lambda uv: 1.0 + a * patch_field(uv, c, r))


class Extended:
    """Energy of a frame: the (scaled) cloth model plus friction, viscosity and Poisson terms.
    prev: the previous frame's strains per membrane term ({id(term): eps - rest}); stick: the
    friction elements' states there ({id(term): u}); dstick: their sensitivities (n, nq)."""

    def __init__(self, model: ClothModel, spec: Spec, dt=None, prev=None, stick=None, dstick=None, budget=None):
        self.m, self.spec, self.dt, self.prev, self.stick, self.dstick = model, spec, dt, prev, stick, dstick
        self.membrane = model.membrane_terms()
        # Scene.solve takes no iteration limit: the energy refuses Hessians beyond `budget` per solve
        # instead (None: no limit), which ends the Newton solve (a SolveError) and the trial with it
        self.budget, self.spent = budget, 0

    @property
    def _friction_on(self):
        return bool(self.spec.friction) and self.prev is not None and self.stick is not None

    def _charge(self):
        self.spent += 1
        if self.budget is not None and self.spent > self.budget:
            raise NewtonBudget(f"no equilibrium within {self.budget} Hessian assemblies")

    def _strains(self, x):
        cache = {}
        for t in self.membrane:
            k = id(t.measure)
            if k not in cache:
                cache[k] = t.measure(x)
        return cache

    def _history_density(self, fr, vi):
        """(term, eps) -> the friction s e_s Phi(u_prev + (eps - eps_prev) / e_s) and viscous
        eta/(2 dt) (eps - eps_prev)^2 densities (weighted: energy, first and second derivative in
        eps) of a membrane term."""
        ids = {id(t) for t in self.membrane}
        fr = fr if self._friction_on else 0.0
        es = self.spec.friction_strain

        def density(t, eps):
            if id(t) not in ids:
                return None
            w, e_add, d1, d2 = t.weight, 0.0, 0.0, 0.0
            if fr != 0.0:
                y = self.stick[id(t)] + (eps - self.prev[id(t)]) / es
                u, el = np.clip(y, -1.0, 1.0), np.abs(y) <= 1.0
                phi = np.where(el, 0.5 * y * y, np.abs(y) - 0.5)
                e_add += fr * es * float(w @ phi)
                d1 = d1 + fr * w * u
                d2 = d2 + (fr / es) * w * el
            if vi != 0.0:
                de = eps - self.prev[id(t)]
                e_add += 0.5 * vi / self.dt * float(w @ de ** 2)
                d1 = d1 + vi / self.dt * w * de
                d2 = d2 + vi / self.dt * w
            return e_add, d1, d2
        return density

    def energy(self, x, values=None, hessian=True):
        if hessian:
            self._charge()
        s = self.spec
        fr = s.friction if s.friction is not None else 0.0
        vi = s.viscosity if (s.viscosity is not None and self.dt and self.prev is not None) else 0.0
        po = s.poisson if s.poisson is not None else 0.0
        history = (fr != 0.0 and self._friction_on) or vi != 0.0     # friction or viscosity acts
        if history and po == 0.0 and isinstance(self.m, ClothModel):
            # friction and viscosity are densities of the membrane strains: assembled with the
            # model's own (one Hessian; a separate sparse sum cost as much again)
            return self.m.energy(x, hessian=hessian, extra=self._history_density(fr, vi))
        E, g, H = self.m.energy(x, hessian=hessian)
        if not history and po == 0.0:
            return E, g, H
        M = self._strains(x)
        add_E, blocks = 0.0, []
        density = self._history_density(fr, vi)
        for t in self.membrane if history else ():
            eps, ge, he = M[id(t.measure)]
            e_add, d1, d2 = density(t, eps - t.rest)
            add_E += e_add
            d1, d2 = (np.broadcast_to(np.asarray(d, float), t.weight.shape) for d in (d1, d2))
            blocks.append((t.elems, d1[:, None] * ge,
                           (d2[:, None, None] * np.einsum("ni,nj->nij", ge, ge) + d1[:, None, None] * he)
                           if hessian else None))
        if po != 0.0:
            tu = next((t for t in self.membrane if t.curve == "stretch_warp"), None)
            tv = next((t for t in self.membrane if t.curve == "stretch_weft"), None)
            if tu is not None and tv is not None and tu.elems is tv.elems:
                eu, gu, hu = M[id(tu.measure)]
                ev, gv, hv = M[id(tv.measure)]
                w = tu.weight
                add_E += po * float(w @ (eu * ev))
                gl = po * w[:, None] * (ev[:, None] * gu + eu[:, None] * gv)
                Hl = (po * w[:, None, None] * (np.einsum("ni,nj->nij", gu, gv) + np.einsum("ni,nj->nij", gv, gu)
                                              + ev[:, None, None] * hu + eu[:, None, None] * hv)) if hessian else None
                blocks.append((tu.elems, gl, Hl))
        g = g.copy()
        rows, cols, data = [], [], []
        for elems, gl, Hl in blocks:
            r, c, dof = self.m._scatter(elems, None)
            np.add.at(g, dof.ravel(), gl.ravel())
            if hessian:
                rows.append(r), cols.append(c), data.append(Hl.ravel())
        if hessian and data:
            H = H + sp.coo_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                                  shape=H.shape).tocsr()
        return E + add_E, g, H

    def strain_snapshot(self, x):
        M = self._strains(x)
        return {id(t): M[id(t.measure)][0] - t.rest for t in self.membrane}

    def strain_gradients(self, x):
        M = self._strains(x)
        return {id(t): M[id(t.measure)][1] for t in self.membrane}

    def _stick(self, t, eps):
        """The friction element's (state u, sticking mask, strain step) at strain eps of term t."""
        de = eps - self.prev[id(t)]
        u, el = play(self.stick[id(t)], de, self.spec.friction_strain)
        return u, el, de

    def stick_state(self, x):
        """The friction elements' states after this frame, at its solution x (the return mapping)."""
        M = self._strains(x)
        return {id(t): self._stick(t, M[id(t.measure)][0] - t.rest)[0] for t in self.membrane}

    def stick_sensitivity(self, x, dx, prev_grads, dx_prev, j_strain):
        """du/dtheta (n, nq) of each friction element after this frame: sticking, du_prev + (deps -
        deps_prev) / e_s - de / e_s dlog e_s; slipping, 0 (u = +-1). dx (3V, nq): this frame's
        sensitivities; j_strain: the packed index of log e_s."""
        M = self._strains(x)
        es, out = self.spec.friction_strain, {}
        for t in self.membrane:
            eps, ge, _ = M[id(t.measure)]
            _, el, de = self._stick(t, eps - t.rest)
            _, _, dof = self.m._scatter(t.elems, None)
            d = np.einsum("nk,nkq->nq", ge, dx[dof])
            if dx_prev is not None and prev_grads is not None:
                d = d - np.einsum("nk,nkq->nq", prev_grads[id(t)], dx_prev[dof])
            d = self.dstick[id(t)] + d / es
            d[:, j_strain] -= de / es
            out[id(t)] = el[:, None] * d
        return out

    def history_columns(self, x, prev_grads, dx_prev):
        """(d g / d history) d history / dtheta (3V, nq): the viscous and friction terms' dependence on
        the previous frame's strains (-eta/dt sum_e w_e ge_e deps_prev_e) and on the friction
        states (sum_e w_e s [stick] (du_prev - deps_prev / e_s) ge_e)."""
        s = self.spec
        out = np.zeros((self.m.n_dof, dx_prev.shape[1]))
        vi = s.viscosity / self.dt if (s.viscosity and self.dt) else 0.0
        fr = s.friction if (self._friction_on and self.dstick is not None) else 0.0
        if (vi == 0.0 and fr == 0.0) or self.prev is None or prev_grads is None:
            return out
        M = self._strains(x)
        for t in self.membrane:
            eps, ge, _ = M[id(t.measure)]
            _, _, dof = self.m._scatter(t.elems, None)
            a = np.einsum("nk,nkq->nq", prev_grads[id(t)], dx_prev[dof])        # deps_prev / dtheta
            rate = -vi * a                    # d(eta/dt (eps - eps_prev)) at fixed eps
            if fr:                            # d(s u) through u_prev and eps_prev
                _, el, _ = self._stick(t, eps - t.rest)
                rate = rate + (fr * el)[:, None] * (self.dstick[id(t)] - a / s.friction_strain)
            contrib = (t.weight[:, None] * rate)[:, None, :] * ge[:, :, None]
            np.add.at(out, dof.ravel(), contrib.reshape(-1, dx_prev.shape[1]))
        return out

    def effect_columns(self, x):
        """dg/d(effect parameter) (3V,) for friction, viscosity, poisson, patch amplitude."""
        s, out = self.spec, {}
        M = self._strains(x)
        V3 = self.m.n_dof

        def col(pairs):
            g = np.zeros(V3)
            for elems, gl in pairs:
                _, _, dof = self.m._scatter(elems, None)
                np.add.at(g, dof.ravel(), gl.ravel())
            return g

        if s.friction is not None:
            pairs, wpairs = [], []
            if self.prev is not None and self.stick is not None:     # also at s = 0: the screening's column
                for t in self.membrane:
                    eps, ge, _ = M[id(t.measure)]
                    u, el, de = self._stick(t, eps - t.rest)
                    pairs.append((t.elems, (t.weight * u)[:, None] * ge))                 # d(s u)/ds
                    wpairs.append((t.elems, (t.weight * s.friction * el * -de / s.friction_strain)[:, None] * ge))
            out["friction"] = col(pairs)
            out["friction_strain"] = col(wpairs)
        if s.viscosity is not None:
            pairs = []
            if self.dt and self.prev is not None:
                for t in self.membrane:
                    eps, ge, _ = M[id(t.measure)]
                    de = eps - t.rest - self.prev[id(t)]
                    pairs.append((t.elems, (t.weight * de / self.dt)[:, None] * ge))
            out["viscosity"] = col(pairs)
        if s.poisson is not None:
            tu = next((t for t in self.membrane if t.curve == "stretch_warp"), None)
            tv = next((t for t in self.membrane if t.curve == "stretch_weft"), None)
            pairs = []
            if tu is not None and tv is not None and tu.elems is tv.elems:
                eu, gu, _ = M[id(tu.measure)]
                ev, gv, _ = M[id(tv.measure)]
                pairs.append((tu.elems, tu.weight[:, None] * (ev[:, None] * gu + eu[:, None] * gv)))
            out["poisson"] = col(pairs)
        if s.patch is not None:
            # d/da of sum w (1 + a b) Psi(eps): the energy gradient with weights w b
            a, c, r = s.patch["amp"], s.patch["center"], s.patch["radius"]
            bm = self.m.reweighted(lambda uv: patch_field(uv, c, r) / (1.0 + a * patch_field(uv, c, r)))
            out["patch"] = bm.energy(x, hessian=False)[1]
        return out


# --- simulation with sensitivities ----------------------------------------------------------

@dataclass
class Sim:
    """Simulated frames of one experiment: predicted observations and their Jacobians."""
    xs: list
    pred: np.ndarray             # (T, P, d)
    J: np.ndarray | None         # (T, P, d, nq)


def curve_columns(model, spec: Spec, x):
    """dg/dq for the log control values of each free curve, tied curves summed into their master."""
    cols = model.basis_gradients(x)
    vals = spec.resolved_values()
    out = {}
    for c in spec.curves:
        if c not in cols:
            continue
        master = spec.ties.get(c, c)
        block = cols[c] * vals[c][None, :]
        out[master] = out.get(master, 0.0) + block
    return out


def simulate(exp, st: Streams, spec: Spec, cache=None, jacobian=True, tol=1e-9, budget=None):
    """Simulate every frame in order (history terms need the previous one); first-order
    sensitivities of the observations with respect to spec.pack() if `jacobian`. `budget`: Hessian
    assemblies per frame solve (Extended), None for no limit."""
    base = scaled_model(exp.scene.model, spec)
    layout = spec.layout()
    nq = sum(n for _, _, n in layout)
    sc = exp.scene
    xs, preds, Js = [], [], []
    x_prev = bc_prev = None
    prev_strain = prev_grads = dx_prev = stick = dstick = None
    fric = spec.friction is not None
    if fric:                                # the friction elements start at rest, unstrained
        terms = base.membrane_terms()
        prev_strain = {id(t): np.zeros(len(t.weight)) for t in terms}
        stick = {id(t): np.zeros(len(t.weight)) for t in terms}
        dstick = {id(t): np.zeros((len(t.weight), nq)) for t in terms}
        offsets = np.cumsum([0] + [n for _, _, n in layout])
        j_strain = int(offsets[[k for k, _, _ in layout].index("friction_strain")])
    for f in range(exp.n_frames):
        bc = frame_bc(exp, st, f, spec)
        dt = float(st.times[f] - st.times[f - 1]) if f > 0 else None
        model = Extended(base, spec, dt=dt if dt and dt > 0 else None, prev=prev_strain, stick=stick,
                         dstick=dstick, budget=budget)
        x0 = cache.get((exp.name, f)) if cache is not None else None
        fresh = initial_positions(exp, f, x_prev, bc_prev)
        try:
            x, _ = sc.solve(bc, fresh if x0 is None else x0, model, tol=tol, label=f"{exp.name} frame {f}")
        except SolveError:
            if x0 is None:
                raise
            # a cached start from another model can sit in another basin: start from the previous frame
            model.spent = 0                     # (a solve of its own, with its own budget)
            x, _ = sc.solve(bc, fresh, model, tol=tol, label=f"{exp.name} frame {f}")
        if cache is not None:
            cache[(exp.name, f)] = x
        xs.append(x)
        preds.append(exp.predict(x))
        if jacobian and nq:
            dp, dx = _frame_jacobian(exp, st, f, spec, model, bc, x, layout, prev_grads, dx_prev)
            Js.append(dp)
            if fric:
                dstick = model.stick_sensitivity(x, dx, prev_grads, dx_prev, j_strain)
            dx_prev = dx
            prev_grads = model.strain_gradients(x) if (spec.viscosity or fric) else None
        if fric:
            stick = model.stick_state(x)
        prev_strain = model.strain_snapshot(x)
        x_prev, bc_prev = x, bc
    J = np.asarray(Js) if (jacobian and nq) else None
    return Sim(xs, np.asarray(preds), J)


def _frame_jacobian(exp, st, f, spec, model, bc, x, layout, prev_grads=None, dx_prev=None):
    sc = exp.scene
    ccols = curve_columns(model.m, spec, x)
    ecols = model.effect_columns(x)
    fjac = force_jacobian(exp, st, f, spec)
    R = np.zeros((sc.n_dof, sum(n for _, _, n in layout)))     # right-hand sides: dy = H^-1 R
    dk = poisson_chain(spec)
    i = 0
    for kind, key, n in layout:
        if kind == "curve":
            if key in ccols:
                R[:, i:i + n] = -(sc.Bt @ ccols[key])
            if key in dk:                   # k = rho sqrt(k_uu(0) k_vv(0)) moves with the curve
                R[:, i:i + n] -= np.outer(sc.Bt @ ecols["poisson"], dk[key])
        elif kind == "poisson":
            R[:, i] = -(sc.Bt @ ecols[kind]) * dk["rho"]
        elif kind in ("friction", "friction_strain", "viscosity", "patch"):
            R[:, i] = -(sc.Bt @ ecols[kind])
        else:
            for k, dF in fjac.get((kind, key), []):
                if k in sc.driven:
                    R[:, i] += sc.force_columns(k) @ dF
        i += n
    if dx_prev is not None and prev_grads is not None:
        R -= sc.Bt @ model.history_columns(x, prev_grads, dx_prev)
    lu = factorize(sc.reduced_hessian(x, bc, model))
    dy = lu.solve(R)
    dx_flat = np.asarray(sc.B @ dy)
    dx = dx_flat.reshape(len(x), 3, -1)
    dp = np.einsum("pv,vdq->pdq", exp.S.toarray() if sp.issparse(exp.S) else exp.S, dx) \
        if not sp.issparse(exp.S) else (exp.S @ dx.reshape(len(x), -1)).reshape(-1, 3, dx.shape[-1])
    if exp.proj is not None:
        dp = np.einsum("dk,pkq->pdq", exp.proj[1], dp)
    return dp, dx_flat


def poisson_chain(spec: Spec):
    """dk/d(packed parameter) of the coupling k = rho s (s = poisson_scale): {"rho": s} and, at
    fixed rho, {curve: rho ds/dlog v (n,)}; empty without the term."""
    if spec.poisson is None:
        return {}
    s, ds = poisson_scale(spec)
    rho = spec.poisson / s
    return {"rho": s, **{c: rho * d for c, d in ds.items()}}


def sigma(exp):
    return max(float(exp.noise.get("position_m", 0.0)), POSITION_FLOOR)


def safe_simulate(*a, **kw):
    try:
        return simulate(*a, **kw)
    except (SolveError, np.linalg.LinAlgError, RuntimeError) as err:
        return err
