"""Robust least squares over an extended model (ddsim.diagnose.model): Levenberg-Marquardt with
exact sensitivities, Huber weights by iterative reweighting, and frame masks for cross-validation."""
from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from ddsim.diagnose.model import POISSON_RATIO_MAX, TRIAL_NEWTON_BUDGET, Spec, safe_simulate, sigma

FRAME_OUTLIER = 6.0        # a frame this many times the median frame residual is a glitch, not data
HUBER = 3.0                # whitened residual beyond which a sample is down-weighted (Huber loss)
# the friction element's stick strain: from a slider that slips at once to one that sticks over
# a strain no stretch protocol here reaches
STICK_BOUNDS = (1e-5, 0.05)
LOG_BOUNDS = {"membrane": (np.log(1e-2), np.log(1e6)), "bending": (np.log(1e-12), np.log(1e2))}


def log(msg):
    print(f"[diagnose] {msg}", file=sys.stderr, flush=True)


@dataclass
class Data:
    """The experiments of a diagnosis with their effect streams, and a shared frame cache."""
    exps: list
    streams: dict                               # name -> Streams
    cache: dict = field(default_factory=dict)
    n_sims: int = 0

    def masks(self, which=None):
        """Per experiment a boolean (T,) of the frames in use (all by default)."""
        return {e.name: np.ones(e.n_frames, bool) if which is None else which[e.name] for e in self.exps}


@dataclass
class Evaluation:
    r: np.ndarray                 # whitened residuals (stacked, masked frames, zero where unobserved)
    J: np.ndarray | None
    per_exp: dict                 # name -> (T, P, d) raw residual (m), NaN where unobserved
    sims: dict                    # name -> Sim
    index: list                   # (exp name, frame, point) for each point block of r
    row_exp: np.ndarray = None    # per entry of r: experiment index and frame
    row_frame: np.ndarray = None


def evaluate(data: Data, spec: Spec, masks, weights=None, jacobian=True, budget=None):
    """Residuals of `spec` on the masked frames (all frames are simulated: history matters).
    weights: robust weights {name: (T, P)}; budget: Hessian assemblies per frame solve (None: no
    limit); returns None if a simulation fails."""
    rs, Js, per, sims, index, rexp, rfr = [], [], {}, {}, [], [], []
    for ie, e in enumerate(data.exps):
        data.n_sims += 1
        sim = safe_simulate(e, data.streams[e.name], spec, data.cache, jacobian, budget=budget)
        if isinstance(sim, Exception):
            log(f"  simulation failed for {e.name}: {sim}")
            return None
        sims[e.name] = sim
        R = sim.pred - e.obs                                 # (T, P, d)
        obs = e.weight > 0
        W = np.where(obs, e.weight, 0.0) / sigma(e) ** 2
        if weights is not None:
            W = W * weights[e.name]
        m = masks[e.name]
        Wm = W * m[:, None]
        J = sim.J
        if e.translation_invariant and Wm.sum() > 0:
            # variable projection of the unknown clip translation (ddsim.fit.Problem)
            R0 = np.where(obs[..., None], R, 0.0)
            shift = np.einsum("fp,fpd->d", Wm, R0) / Wm.sum()
            R = R - shift
            if J is not None:
                J0 = np.where(obs[..., None, None], J, 0.0)
                J = J - np.einsum("fp,fpdq->dq", Wm, J0) / Wm.sum()
        per[e.name] = np.where(obs[..., None], R, np.nan)
        sw = np.sqrt(Wm)[..., None]
        Rz = np.where(obs[..., None], R, 0.0) * sw
        rs.append(Rz[m].ravel())
        fr = np.broadcast_to(np.arange(len(m))[:, None, None], Rz.shape)[m].ravel()
        rfr.append(fr)
        rexp.append(np.full(len(fr), ie))
        if J is not None:
            Jz = np.where(obs[..., None, None], J, 0.0) * sw[..., None]
            Js.append(Jz[m].reshape(-1, J.shape[-1]))
        for f in np.flatnonzero(m):
            index.extend((e.name, int(f), p) for p in range(R.shape[1]))
    r = np.concatenate(rs)
    Jall = np.concatenate(Js) if (jacobian and Js) else None
    return Evaluation(r, Jall, per, sims, index, np.concatenate(rexp), np.concatenate(rfr))


def huber_weights(data: Data, per: dict, c=HUBER):
    """IRLS weights of the Huber loss on each point's whitened residual norm; a frame whose whole
    residual is far outside the experiment's others (a misread force moves every point) gets 0."""
    out = {}
    for e in data.exps:
        z = np.linalg.norm(np.nan_to_num(per[e.name]), axis=-1) / sigma(e)
        d = per[e.name].shape[-1]
        z = z / np.sqrt(d)                            # per-coordinate scale
        w = np.where(z <= c, 1.0, c / np.maximum(z, 1e-12))
        w[outlier_frames(z, e.weight > 0)] = 0.0
        out[e.name] = w
    return out


def outlier_frames(z, observed, factor=FRAME_OUTLIER):
    """Frames whose median point residual is `factor` times the experiment's median frame."""
    zf = np.array([np.median(zz[o]) if o.any() else 0.0 for zz, o in zip(z, observed)])
    if len(zf) < 4:
        return np.zeros(len(zf), bool)
    med = np.median(zf)
    return zf > factor * max(med, 1.0)


def _bounds(spec: Spec):
    lo, hi = [], []
    for kind, key, n in spec.layout():
        if kind == "curve":
            b = LOG_BOUNDS["bending" if key.startswith("bend") else "membrane"]
            lo += [b[0]] * n
            hi += [b[1]] * n
        elif kind == "patch":
            lo.append(-0.9)
            hi.append(20.0)
        elif kind in ("friction", "viscosity"):      # dissipation is never negative
            lo.append(0.0)
            hi.append(np.inf)
        elif kind == "friction_strain":
            lo.append(np.log(STICK_BOUNDS[0]))
            hi.append(np.log(STICK_BOUNDS[1]))
        elif kind == "poisson":                       # k^2 < k_uu k_vv, with a margin (model.POISSON_RATIO_MAX)
            lo.append(-POISSON_RATIO_MAX)
            hi.append(POISSON_RATIO_MAX)
        else:
            lo.append(-np.inf)
            hi.append(np.inf)
    return np.asarray(lo), np.asarray(hi)


def _stability_limited(spec: Spec):
    """Per packed parameter: whether its bound is a stability limit (the coupling's |rho| < 1, see
    model.POISSON_RATIO_MAX) rather than a physical floor like friction >= 0. A trial step past it
    is not clipped onto the bound but declined unsimulated: the clipped point is a near-singular
    model (a CI trial there took 5 s for a cost 3x the current one), and until the damping has
    shortened the step, every try would land on that same point."""
    flags = [np.full(n, kind == "poisson") for kind, _, n in spec.layout()]
    return np.concatenate(flags) if flags else np.zeros(0, bool)


def _damped_step(A, g, D, mu, inside, tries=40):
    """Levenberg-Marquardt step -(A + mu D)^-1 g, mu raised until the system solves (x10) and
    inside(step) holds (x4): (step, mu), step None if no mu within `tries` gives one. Costs no
    simulation."""
    for _ in range(tries):
        try:
            step = -np.linalg.solve(A + mu * D, g)
        except np.linalg.LinAlgError:
            mu *= 10
            continue
        if inside(step):
            return step, mu
        mu *= 4
    return None, mu


def levenberg_marquardt(data: Data, spec: Spec, masks, weights=None, max_iter=20, tol=1e-5, robust=True,
                        fixed=None):
    """Minimize the (Huber-)weighted whitened squared residual over spec.pack(); parameters whose
    index is in `fixed` are held. Returns (spec, cost, weights, evaluation, iterations)."""
    q = spec.pack()
    lo, hi = _bounds(spec)
    free = np.ones(len(q), bool)
    if fixed is not None:
        free[list(fixed)] = False
    limited = _stability_limited(spec)[free]
    ev = evaluate(data, spec, masks, weights)
    if ev is None:
        raise RuntimeError("the starting model does not simulate")
    if robust:
        weights = huber_weights(data, ev.per_exp)
        ev = evaluate(data, spec, masks, weights)
    cost = float(ev.r @ ev.r)
    mu, it = 1e-3, 0
    for it in range(1, max_iter + 1):
        J = ev.J[:, free] if ev.J is not None else np.zeros((len(ev.r), 0))
        if J.shape[1] == 0:
            break
        A = J.T @ J
        g = J.T @ ev.r
        D = np.diag(np.maximum(np.diag(A), 1e-12 * max(np.max(np.diag(A)), 1e-30)))
        accepted = False
        qf, lf, hf = q[free], lo[free], hi[free]

        def inside(step):
            t = qf + step
            return bool(np.all(~limited | ((t >= lf) & (t <= hf))))

        for _ in range(8):
            step, mu = _damped_step(A, g, D, mu, inside)
            if step is None:
                break
            qn = q.copy()
            qn[free] = np.clip(q[free] + step, lo[free], hi[free])
            trial = spec.unpack(qn)
            cache_backup = dict(data.cache)
            # a trial that does not simulate is rejected like one that does not descend: cap its solves
            evn = evaluate(data, trial, masks, weights, jacobian=False, budget=TRIAL_NEWTON_BUDGET)
            cn = np.inf if evn is None else float(evn.r @ evn.r)
            if cn < cost:
                accepted = True
                break
            data.cache.clear()
            data.cache.update(cache_backup)
            mu *= 4
        if not accepted:
            break
        rel = (cost - cn) / max(cost, 1e-30)
        q, spec, cost = qn, trial, cn
        mu = max(mu / 3, 1e-7)
        ev = evaluate(data, spec, masks, weights)
        if ev is None:
            raise RuntimeError("an accepted step stopped simulating")
        if robust:
            w_new = huber_weights(data, ev.per_exp)
            if any(not np.allclose(w_new[k], weights[k], atol=1e-3) for k in weights):
                weights = w_new
                ev = evaluate(data, spec, masks, weights)
                cost = float(ev.r @ ev.r)
                continue
        if rel < tol:
            break
    return spec, cost, weights, ev, it


def score_statistic(ev: Evaluation, cols, n_base):
    """Lagrange-multiplier (score) test of extra parameters at their neutral value: the part of the
    residual that the extra columns explain beyond the baseline's own, in units of the residual
    variance: LM = r' P Jx (Jx' P Jx)^-1 Jx' P r / s^2, ~ chi2(k) under the null."""
    J = ev.J
    Jb, Jx = J[:, :n_base], J[:, cols]
    r = ev.r
    n = len(r)
    # project out the baseline directions
    if Jb.shape[1]:
        Qb, _ = np.linalg.qr(Jb)
        Px = Jx - Qb @ (Qb.T @ Jx)
        pr = r - Qb @ (Qb.T @ r)
    else:
        Px, pr = Jx, r
    s2 = float(pr @ pr) / max(n - Jb.shape[1], 1)
    u, sv, vt = np.linalg.svd(Px, full_matrices=False)
    keep = sv > 1e-9 * max(sv.max(initial=0.0), 1e-300)
    proj = u[:, keep].T @ pr
    lm = float(proj @ proj) / max(s2, 1e-300)
    return lm, int(keep.sum()), s2
