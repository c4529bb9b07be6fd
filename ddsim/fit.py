"""Stage `fit`: estimate a cloth model's nonlinear stiffness curves from measured experiments
(Miguel et al. 2012, notes ch. 5): incremental (stretch, then shear, then bending), objective on
positions simulated under the measured forces, CasADi/IPOPT with adjoint gradients and a
Gauss-Newton Hessian, control points inserted where the error stays high."""
from __future__ import annotations

import os
import sys
import time
import multiprocessing
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.experiment import build_experiment, fitting_grid, initial_positions
from ddsim.cloth.models import CURVES, MEASURES, UNITS, UNITS_SPRING_BEND, build_model, default_values
from ddsim.solve import SolveError

# (stage name, curves it fits, experiment types it uses). The Wang et al. 2011 protocol (notes
# sec. 3.5) has no test of near-isolated strain: its biaxial tests fit the three membrane curves
# together (stage "membrane"), its drapes the bending curves.
STAGES = (("stretch", ("stretch_warp", "stretch_weft"), ("stretch",)),
          ("shear", ("shear",), ("shear",)),
          ("membrane", ("stretch_warp", "stretch_weft", "shear"), ("biaxial",)),
          ("bend", ("bend_warp", "bend_weft"), ("bend", "drape")))
LOG_BOUNDS = {"membrane": (np.log(1e-2), np.log(1e6)), "bending": (np.log(1e-12), np.log(1e2))}
POSITION_FLOOR = 1e-4      # m: residual scale when a bundle states no position noise
PREDICT_MAX_LOG_STEP = 1.0  # largest log-parameter step over which a solve starts from the first-order prediction


def log(msg):
    print(f"[fit] {msg}", file=sys.stderr, flush=True)


@dataclass
class Problem:
    """The experiments of one stage and the curves it fits; evaluates residuals and Jacobians."""
    experiments: list
    curves: dict                      # all curves (StiffnessCurve)
    values: dict                      # all values (current)
    free: tuple                       # curve names being fitted
    cache: dict = field(default_factory=dict)
    n_evals: int = 0
    # per frame: (signature, q) of the cached solution, and (signature, dx/dq) of the last Jacobian,
    # for a first-order prediction of the next solve's start (fewer Newton iterations)
    _at: dict = field(default_factory=dict, repr=False)
    _tangent: dict = field(default_factory=dict, repr=False)
    threads: int = 1                  # experiments simulated concurrently (worker processes)
    _pool: object = field(default=None, repr=False, compare=False)

    def forget(self):
        """Drop this problem's cached frames (the cache may hold other stages' too)."""
        for e in self.experiments:
            for f in range(e.n_frames):
                self.cache.pop((e.name, f), None)

    def snapshot(self):
        """The cached solutions and their predictors (solves replace arrays, never mutate them)."""
        return dict(self.cache), dict(self._at), dict(self._tangent)

    def restore(self, snap):
        """Back to a snapshot: a rejected trial's equilibria must not be the next solve's start. Near
        the table edge a drape has neighbouring equilibria, and a start from a rejected point's
        lands on another one (measured on a 31-division bending trial knot: the same parameters
        cost 0.3% more after a rejected step), so the accepted point's cost was no longer the one
        the next trial is compared with."""
        for d, saved in zip((self.cache, self._at, self._tangent), snap):
            d.clear()
            d.update(saved)

    def unpack(self, q):
        vals, i = dict(self.values), 0
        for c in self.free:
            n = self.curves[c].n
            vals[c] = np.exp(q[i:i + n])
            i += n
        return vals

    def pack(self, values=None):
        v = self.values if values is None else values
        return np.concatenate([np.log(np.asarray(v[c], float)) for c in self.free])

    def _signature(self):
        return tuple((c, tuple(self.curves[c].knots)) for c in self.free)

    def _start(self, key, x0, q, sig):
        """The cached solution moved along its last sensitivity dx/dq to q (a first-order
        prediction), when both belong to this parameterization and the step is moderate."""
        at, tg = self._at.get(key), self._tangent.get(key)
        if at is None or tg is None or at[0] != sig or tg[0] != sig or len(at[1]) != len(q):
            return x0
        dq = q - at[1]
        if not np.any(dq) or np.abs(dq).max() > PREDICT_MAX_LOG_STEP:
            return x0
        return x0 + (tg[1] @ dq).reshape(x0.shape)

    def evaluate(self, q, jacobian=True):
        """Stacked weighted residuals r (N,) and, if asked, J = dr/dq (N, nq)."""
        vals = self.unpack(q)
        self.n_evals += 1
        sig = self._signature()
        run = lambda e: self._experiment(e, q, vals, sig, jacobian)  # noqa: E731
        if self.threads > 1:
            parts = self._in_processes(q, vals, sig, jacobian)
        else:
            parts = [run(e) for e in self.experiments]
        r = np.concatenate([p[0] for p in parts])
        if not jacobian:
            return r, None
        return r, np.concatenate([p[1] for p in parts])

    def _in_processes(self, q, vals, sig, jacobian):
        """The experiments' evaluations in forked worker processes: experiments are independent (own
        scene, frames and cache keys), but threads gained only 1.17x (numpy's assembly holds the
        GIL). A worker holds the experiments as they were at the fork and gets with each call
        what changes: the parameters, the frames' warm starts and predictors, the translation.
        An experiment whose every frame has a cached solution starts each frame from its own, so
        its frames are independent too and go out in `threads` runs of consecutive frames (three
        biaxial samples on two workers would otherwise leave one idle a third of the time); one
        without is solved in order, each frame from the previous. The projection and weighting are
        done here on the gathered frames: the same arithmetic as in one process, so the same bits."""
        global _WORKER_EXPERIMENTS
        if self._pool is None:
            _WORKER_EXPERIMENTS = self.experiments
            self._pool = multiprocessing.get_context("fork").Pool(self.threads)
        tasks, owner = [], []
        for i, e in enumerate(self.experiments):
            keys = [(e.name, f) for f in range(e.n_frames)]
            warm = all(k in self.cache for k in keys)
            n = min(self.threads, e.n_frames) if warm else 1
            for frames in np.array_split(np.arange(e.n_frames), n):
                ks = [keys[f] for f in frames]
                part = [{k: d[k] for k in ks if k in d} for d in (self.cache, self._at, self._tangent)]
                tasks.append((i, self.curves, self.free, q, vals, sig, jacobian, frames.tolist(), *part, e.offset))
                owner.append(i)
        # the longest runs first (a frame's cost is about the same within an experiment)
        order = sorted(range(len(tasks)), key=lambda t: -len(tasks[t][7]))
        done = dict(zip(order, self._pool.map(_worker_frames, [tasks[t] for t in order], chunksize=1)))
        gathered = {i: ([], []) for i in range(len(self.experiments))}
        for t in range(len(tasks)):
            R, Jf, cache, at, tangent = done[t]
            self.cache.update(cache)
            self._at.update(at)
            self._tangent.update(tangent)
            gathered[owner[t]][0].extend(R)
            gathered[owner[t]][1].extend(Jf)
        return [self._combine(e, *gathered[i], jacobian) for i, e in enumerate(self.experiments)]

    def close(self):
        """Stop the worker processes (if any)."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None

    def _experiment(self, e, q, vals, sig, jacobian):
        """One experiment's weighted residuals (and Jacobian rows), its frames solved in order."""
        R, Jf = self._frames(e, q, vals, sig, jacobian, range(e.n_frames))
        return self._combine(e, R, Jf, jacobian)

    def _frames(self, e, q, vals, sig, jacobian, frames):
        """Residuals (and Jacobian rows) of these frames of e, in order; a frame without a cached
        solution starts from the previous frame's (which must then be among `frames`)."""
        model = e.scene.model.with_curves(self.curves, vals)
        x_prev = bc_prev = None
        R, Jf = [], []
        for f in frames:
            bc = e.frames[f]
            key = (e.name, f)
            x0 = self.cache.get(key)
            if x0 is None:
                x0 = initial_positions(e, f, x_prev, bc_prev)
            else:
                x0 = self._start(key, x0, q, sig)
            x, info = e.scene.solve(bc, x0, model, label=f"{e.name} frame {f}")
            self.cache[key] = x
            self._at[key] = (sig, np.array(q, float))
            x_prev, bc_prev = x, bc
            R.append(e.residual(f, x))
            if jacobian:
                dp, dx = self._frame_jacobian(e, model, bc, x, vals, return_dx=True)
                self._tangent[key] = (sig, np.asarray(dx))
                Jf.append(dp)
        return R, Jf

    def _combine(self, e, R, Jf, jacobian):
        """An experiment's frames' residuals weighted (and translated, variable projection)."""
        sigma = max(e.noise.get("position_m", 0.0), POSITION_FLOOR)
        R = np.asarray(R)
        W = e.weight / sigma ** 2
        if e.translation_invariant:
            # variable projection: the best translation for these parameters, in closed form
            m = np.einsum("fp,fpd->d", W, R) / W.sum()
            e.offset = e.offset - m
            R = np.where(e.weight[..., None] > 0, R - m, 0.0)
            if jacobian:
                Jf = np.asarray(Jf)
                mJ = np.einsum("fp,fpdq->dq", W, Jf) / W.sum()
                Jf = np.where(e.weight[..., None, None] > 0, Jf - mJ, 0.0)
        sw = np.sqrt(W)[..., None]
        r = (R * sw).ravel()
        if not jacobian:
            return r, None
        return r, (np.asarray(Jf) * sw[..., None]).reshape(-1, np.asarray(Jf).shape[-1])

    def _frame_jacobian(self, e, model, bc, x, vals, return_dx=False):
        cols = model.basis_gradients(x, curves=self.free)
        C = np.hstack([cols[c] * vals[c][None, :] for c in self.free])   # d g / d q (log values)
        dx, _ = e.scene.sensitivities(x, bc, model, C)
        V = len(x)
        dp = e.S @ np.asarray(dx).reshape(V, 3 * C.shape[1])
        dp = dp.reshape(dp.shape[0], 3, C.shape[1])
        if e.proj is not None:
            dp = np.einsum("dk,pkq->pdq", e.proj[1], dp)
        return (dp, dx) if return_dx else dp


_WORKER_EXPERIMENTS = None      # a worker's copy of the experiments (set before the fork)


def _worker_frames(task):
    """Some frames of one experiment in a worker: (R, Jf, their cache, predictors)."""
    i, curves, free, q, vals, sig, jacobian, frames, cache, at, tangent, offset = task
    e = _WORKER_EXPERIMENTS[i]
    e.offset = offset
    p = Problem([e], curves, vals, free, cache, _at=at, _tangent=tangent)
    R, Jf = p._frames(e, q, vals, sig, jacobian, frames)
    return R, Jf, p.cache, p._at, p._tangent


class BudgetExceeded(RuntimeError):
    pass


class _Memo:
    """One simulation per parameter vector, shared by IPOPT's f, gradient and Hessian calls; keeps
    the best point seen and stops the optimizer when the simulation budget is spent."""
    def __init__(self, problem, budget=None):
        self.p, self.key, self.r, self.J = problem, None, None, None
        self.budget, self.used = budget, 0
        self.best = (np.inf, None)

    def get(self, q, jac):
        k = q.tobytes()
        if k != self.key or (jac and self.J is None):
            # IPOPT is stopped between iterations once the budget is spent (_StopWhenSpent); an
            # iteration's line search may overrun it, but not by twice
            if self.budget is not None and self.used >= 2 * self.budget:
                raise BudgetExceeded(f"simulation budget of {self.budget} spent twice over")
            self.used += 1
            try:
                r, J = self.p.evaluate(q, jacobian=jac)
            except SolveError as err:
                log(f"simulation failed at q={np.round(q, 3)}: {err}")
                r, J = None, None
            self.key, self.r, self.J = k, r, J
            if r is not None and float(r @ r) < self.best[0]:
                self.best = (float(r @ r), q.copy())
        return self.r, self.J


def _callbacks(memo, n):
    """CasADi callbacks: objective 1/2|r|^2, its gradient J^T r, and Gauss-Newton Hessian J^T J."""
    dense = ca.Sparsity.dense

    class Hess(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.construct("gn_hessian", {})
        def get_n_in(self): return 3
        def get_n_out(self): return 2
        def get_sparsity_in(self, i): return [dense(n, 1), dense(1, 1), dense(1, n)][i]
        def get_sparsity_out(self, i): return dense(n, n) if i == 0 else ca.Sparsity(n, 1)
        def eval(self, arg):
            r, J = memo.get(np.asarray(arg[0]).ravel(), True)
            H = np.eye(n) * 1e-12 if J is None else J.T @ J
            return [H, ca.DM(n, 1)]

    class Grad(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.h = Hess()
            self.construct("gradient", {})
        def get_n_in(self): return 2
        def get_n_out(self): return 1
        def get_sparsity_in(self, i): return dense(n, 1) if i == 0 else dense(1, 1)
        def get_sparsity_out(self, i): return dense(1, n)
        def eval(self, arg):
            r, J = memo.get(np.asarray(arg[0]).ravel(), True)
            g = np.full(n, np.nan) if J is None else J.T @ r
            return [g.reshape(1, -1)]
        def has_jacobian(self): return True
        def get_jacobian(self, *a): return self.h

    class Obj(ca.Callback):
        def __init__(self):
            ca.Callback.__init__(self)
            self.g = Grad()
            self.construct("objective", {})
        def get_n_in(self): return 1
        def get_n_out(self): return 1
        def get_sparsity_in(self, i): return dense(n, 1)
        def get_sparsity_out(self, i): return dense(1, 1)
        def eval(self, arg):
            r, _ = memo.get(np.asarray(arg[0]).ravel(), False)
            return [np.inf if r is None else 0.5 * float(r @ r)]
        def has_jacobian(self): return True
        def get_jacobian(self, *a): return self.g

    return Obj()


class _StopWhenSpent(ca.Callback):
    """IPOPT iteration callback: a nonzero return stops IPOPT (User_Requested_Stop) cleanly, where an
    exception raised in an evaluation would only make it retry (and print each failure)."""
    def __init__(self, memo, n):
        ca.Callback.__init__(self)
        self.memo, self.n = memo, n
        self.construct("stop_when_spent", {})
    def get_n_in(self): return ca.nlpsol_n_out()
    def get_n_out(self): return 1
    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        return ca.Sparsity.dense(self.n, 1) if name in ("x", "lam_x") else \
            ca.Sparsity.dense(1, 1) if name == "f" else ca.Sparsity(0, 1)
    def eval(self, arg):
        m = self.memo
        return [1 if m.budget is not None and m.used >= m.budget else 0]


def _bounds(problem, q0, span):
    """Box around the start (a factor exp(span) either way) inside the physical bounds: trial points
    far from the data's basin only cost failed simulations."""
    kind = lambda c: "bending" if c.startswith("bend") else "membrane"  # noqa: E731
    lo = np.concatenate([np.full(problem.curves[c].n, LOG_BOUNDS[kind(c)][0]) for c in problem.free])
    hi = np.concatenate([np.full(problem.curves[c].n, LOG_BOUNDS[kind(c)][1]) for c in problem.free])
    return np.maximum(lo, q0 - span), np.minimum(hi, q0 + span)


def optimize(problem: Problem, max_iter=40, span=np.log(20.0), recentre=3, budget=150, wall_time=120.0):
    """Minimize 1/2 |r(q)|^2 over log control-point values with IPOPT (CasADi nlpsol), within
    `budget` simulations and `wall_time` seconds per IPOPT run (then the best point seen is kept)."""
    for _ in range(recentre):
        q0 = problem.pack()
        lb, ub = _bounds(problem, q0, span)
        qs, cost, st = _ipopt(problem, q0, lb, ub, max_iter, budget, wall_time)
        at_bound = np.any((np.isclose(qs, lb, atol=1e-3) & (lb > q0 - span - 1e-9) & (lb > -np.inf))
                          | np.isclose(qs, ub, atol=1e-3))
        if not at_bound:
            break
    return qs, cost, st


def _ipopt(problem, q0, lb, ub, max_iter, budget=None, wall_time=120.0):
    n = len(q0)
    memo = _Memo(problem, budget)
    obj = _callbacks(memo, n)
    stop = _StopWhenSpent(memo, n)
    n0 = problem.n_evals
    q = ca.MX.sym("q", n)
    solver = ca.nlpsol("fit", "ipopt", {"x": q, "f": obj(q)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": int(max_iter),
                        "ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-3, "ipopt.acceptable_iter": 2,
                        "ipopt.acceptable_obj_change_tol": 1e-6, "ipopt.mu_strategy": "adaptive",
                        "ipopt.hessian_approximation": "exact", "ipopt.sb": "yes",
                        "ipopt.max_wall_time": float(wall_time), "iteration_callback": stop})
    try:
        sol = solver(x0=q0, lbx=lb, ubx=ub)
        qs = np.asarray(sol["x"]).ravel()
        stats = dict(solver.stats())
        if stats.get("return_status") == "User_Requested_Stop":
            stats["return_status"] = "Simulation_Budget_Spent"
    except RuntimeError:
        if memo.best[1] is None or memo.used < (budget or 0):
            raise
        qs, stats = memo.best[1], {"return_status": "Simulation_Budget_Spent", "iter_count": -1}
    memo.budget = None                     # the final evaluation is always allowed
    r, _ = memo.get(qs, False)
    if memo.best[1] is not None and (r is None or memo.best[0] < float(r @ r)):
        qs = memo.best[1]                  # IPOPT's last iterate can be worse than a point it visited
        r, _ = memo.get(qs, False)
    if r is None:
        raise SolveError("the fitted parameters do not give a converged simulation")
    problem.values = problem.unpack(qs)
    log(f"    ipopt {stats.get('return_status')}: {stats.get('iter_count')} it, {problem.n_evals - n0} simulations")
    return qs, float(r @ r), {"status": stats.get("return_status"), "iterations": int(stats.get("iter_count", 0))}


def scale_search(problem: Problem, factors=(0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)):
    """Coarse search of one common factor on the free curves: a safe start for Newton and IPOPT.
    The cost is unimodal in the factor, so the grid is walked from the factor nearest 1 towards the
    side that improves, and the walk stops where the cost rises again (the same minimum as the
    whole grid, with far fewer simulations and none at the extreme factors, the costliest to solve)."""
    base = problem.pack()
    best = (np.inf, 0.0)
    factors = sorted(factors)
    costs, solved = {}, {}
    keys = [(e.name, f) for e in problem.experiments for f in range(e.n_frames)]

    def cost(i):
        if i not in costs:
            problem.forget()
            # start from the solutions at the nearest factor evaluated (a neighbour on the grid):
            # far fewer Newton iterations than from the rest shape
            near = min(solved, key=lambda j: abs(j - i), default=None)
            if near is not None:
                problem.cache.update(solved[near])
            try:
                r, _ = problem.evaluate(base + np.log(factors[i]), jacobian=False)
                costs[i] = float(r @ r)
                solved[i] = {k: problem.cache[k] for k in keys}
            except SolveError:
                costs[i] = np.inf
        return costs[i]

    i0 = int(np.argmin(np.abs(np.log(factors))))
    for step in (1, -1):
        i = i0
        while 0 <= i + step < len(factors) and cost(i + step) < cost(i):
            i += step
        if i != i0:
            break             # improved on this side: the other side rises (unimodal)
    for i, c in costs.items():
        if np.isfinite(c):
            best = min(best, (c, np.log(factors[i])))
    problem.forget()
    problem.values = problem.unpack(base + best[1])
    return float(np.exp(best[1])), best[0]


def curve_strains(problem: Problem, curve):
    """Typical strain magnitude of `curve`'s elements per frame (90th percentile), at the current fit."""
    if any((e.name, f) not in problem.cache for e in problem.experiments for f in range(e.n_frames)):
        problem.evaluate(problem.pack(), jacobian=False)
    out = []
    for e in problem.experiments:
        model = e.scene.model.with_curves(problem.curves, problem.values)
        for f in range(e.n_frames):
            x = problem.cache[(e.name, f)]
            s = [np.abs(eps)[t.weight > 0] for t, eps, _, _ in model._groups(x) if t.curve == curve]
            out.append(np.percentile(np.concatenate(s), 90) if s else 0.0)
    return np.asarray(out)


def significant(cost_old, cost_new, n_obs, extra=1):
    """BIC test for one more control point: n ln(cost_old / cost_new) > extra * ln(n)."""
    return np.isfinite(cost_new) and n_obs * np.log(cost_old / cost_new) > extra * np.log(n_obs)


def fit_stage(problem: Problem, max_knots=3, max_iter=40):
    """Fit the free curves with a constant stiffness, then insert control points while the gain is
    significant (BIC) - the notes' control-point insertion where the error stays high."""
    factor, _ = scale_search(problem)
    q, cost, st = optimize(problem, max_iter)
    n_obs = int(sum(np.count_nonzero(e.weight) * (3 if e.proj is None else 2) for e in problem.experiments))
    history = [{"knots": {c: problem.curves[c].knots.tolist() for c in problem.free}, "cost": cost, **st,
                "start_factor": factor}]
    log(f"  constant stiffness: cost {cost:.4g} ({st['status']}, {st['iterations']} it)")
    improved = True
    while improved:
        improved = False
        for c in problem.free:
            curve = problem.curves[c]
            if curve.n >= max_knots:
                continue
            s = curve_strains(problem, c)
            s_max = float(np.max(s))
            if s_max <= 1e-9:
                continue
            # the first new knot at the largest strain reached, later ones between existing knots
            cand = s_max if curve.n == 1 else float(np.mean(curve.knots[-2:]) if curve.knots[-1] >= s_max
                                                    else (curve.knots[-1] + s_max) / 2)
            if np.min(np.abs(curve.knots - cand)) < 0.15 * s_max:
                continue
            old = (dict(problem.curves), dict(problem.values), cost)
            new = curve.with_knot(cand)
            problem.values = dict(problem.values)
            problem.values[c] = curve.stiffness(problem.values[c], new.knots)
            problem.curves = dict(problem.curves)
            problem.curves[c] = new
            try:
                # from the current optimum (the new knot changes nothing yet) a local problem:
                # Levenberg-Marquardt needs few simulations, IPOPT spent its budget of 40 on
                # rejected line-search trials (Error_In_Step_Computation on bending)
                q, cost_new, st = gauss_newton(problem, max(10, max_iter // 2), budget=KNOT_BUDGET)
            except SolveError:
                cost_new = np.inf
            if significant(cost, cost_new, n_obs):
                cost = cost_new
                improved = True
                history.append({"inserted": {c: cand}, "cost": cost, **st})
                log(f"  knot at {cand:.4g} in {c}: cost {cost:.4g}")
            else:
                problem.curves, problem.values, cost = old
                problem.forget()
    return cost, history


KNOT_BUDGET = 15           # simulations per trial control point


def gauss_newton(p, max_iter=30, budget=40, max_step=1.0, tol=1e-5):
    """Levenberg-Marquardt on the stacked residuals of problem p (Problem, WangProblem: pack, unpack,
    evaluate) in its log parameters, inside _bounds' box: one simulation with its adjoint Jacobian
    per trial. IPOPT's line search spent most of its simulations on rejected trial points (the
    Wang tables, the trial knots, hitting its wall time or Error_In_Step_Computation); a damped
    Gauss-Newton step accepted or rejected whole converges in a few steps from a close start."""
    q = p.pack()
    lb, ub = _bounds(p, q, np.log(20.0))
    r, J = p.evaluate(q, True)
    keep = getattr(p, "snapshot", lambda: None)
    snap = keep()
    cost, used, lam, status, it = float(r @ r), 1, 1e-3, "max_iter", 0
    for it in range(1, max_iter + 1):
        if used >= budget:
            status = "budget"
            break
        A, g = J.T @ J, J.T @ r
        D = np.diag(np.diag(A)) + 1e-12 * np.trace(A) / len(A) * np.eye(len(A))
        d = -np.linalg.solve(A + lam * D, g)
        d *= min(1.0, max_step / max(np.abs(d).max(), 1e-300))
        qn = np.clip(q + d, lb, ub)
        used += 1
        try:
            rn, Jn = p.evaluate(qn, True)
            cn = float(rn @ rn)
        except SolveError:
            cn = np.inf
        if cn < cost:
            done = (cost - cn) < tol * cost or np.abs(qn - q).max() < 1e-4
            q, r, J, cost = qn, rn, Jn, cn
            snap = keep()
            lam = max(lam / 3.0, 1e-9)
            if done:
                status = "converged"
                break
        else:
            if snap is not None:
                p.restore(snap)
            lam *= 10.0
            if lam > 1e8:
                status = "stalled"
                break
    p.values = p.unpack(q)
    p.evaluate(q, False)                       # leave the cache at the accepted point
    log(f"    gauss-newton {status}: {it} steps, {used + 1} simulations, cost {cost:.6g}")
    return q, cost, {"status": status, "iterations": it}


def refine_stage(problem: Problem, max_iter=40, budget=20):
    """The coarse grid's fit (knots and values) polished on the fitting grid: the knots stay, the
    values move by the discretization difference (a few % in stretch, ~10% in bending). From that
    close a start, Levenberg-Marquardt converges in a few simulations; IPOPT spent 120 on the
    bending stage (most on rejected line-search trials) for the same cost."""
    q, cost, st = gauss_newton(problem, max_iter, budget)
    log(f"  refined on the fitting grid: cost {cost:.4g} ({st['status']}, {st['iterations']} it)")
    return cost, [{"knots": {c: problem.curves[c].knots.tolist() for c in problem.free}, "cost": cost, **st,
                   "refined": True}]


def coarse_divisions(divisions, setting=None):
    """Grid of the multilevel fit's first level (0: none). Default: half the fitting grid's divisions
    from 20 up (~1/4 of the vertices: the incremental search, with its scale search and trial
    knots, costs ~1/4 as much there, and only the polish runs on the fine grid)."""
    if setting is None:
        return divisions // 2 if divisions >= 20 else 0
    setting = int(setting)
    if setting < 0 or (setting and setting >= divisions):
        raise ValueError(f"fit.coarse_divisions: {setting} must be 0 (off) or below fit.divisions ({divisions})")
    return setting


# stages whose incremental search may run on a coarser grid (multilevel): the membrane strains are
# nearly uniform, their curves barely depend on the grid. Bending does (the draping boundary layer
# at the table edge): a 15-division grid's search ends at curves that a 31-division grid cannot
# even simulate (a bending stiffness falling 270x between control points), so it runs on the fitting grid.
MULTILEVEL_STAGES = ("stretch", "shear", "membrane")


def fit_model(bundles, model_name, divisions=12, max_knots=3, max_iter=40, frame_step=1, progress=True,
              coarse=None, threads=1, only=None):
    """Incremental fit of `model_name` to the fitting bundles; returns (result dict, experiments).
    With `coarse` divisions (see coarse_divisions) the incremental search of MULTILEVEL_STAGES runs
    on that grid first and is then refined on the fitting grid. `only`: the stages to fit (the
    others keep their curves)."""
    t0 = time.time()
    level = coarse_divisions(divisions, coarse)
    pre = None
    if level:
        log(f"{model_name}: incremental fit on a {level}-division grid, refined on {divisions} divisions")
        pre, coarse_exps, coarse_cache = fit_model(bundles, model_name, level, max_knots, max_iter, frame_step,
                                                   progress, coarse=0, threads=threads, only=MULTILEVEL_STAGES)
    factory = lambda mesh, warp: build_model(model_name, mesh, warp)  # noqa: E731
    exps = []
    for b in bundles:
        if b.experiment.get("role", "fit") == "fit":
            div, conform = fitting_grid(b.experiment.get("type"), divisions)
            exps.append(build_experiment(b, factory, div, frame_step, conform_round=conform))
    curves = {c: StiffnessCurve([0.0]) for c in CURVES}
    values = {k: np.asarray(v, float) for k, v in default_values(model_name).items()}
    if pre is not None:
        curves = {c: StiffnessCurve(pre["parameters"][c]["knots"]) for c in CURVES}
        values = {c: np.asarray(pre["parameters"][c]["values"], float) for c in CURVES}
    stages = []
    cache = {}                      # converged frames, shared so that later solves start from them
    if pre is not None:
        cache = _prolonged(coarse_exps, coarse_cache, exps)
    for stage, free, types in STAGES:
        sel = [e for e in exps if e.type in types] if only is None or stage in only else []
        if not sel:
            log(f"{model_name}: no {stage} experiment; {', '.join(free)} kept at defaults")
            stages.append({"stage": stage, "experiments": [], "skipped": True})
            continue
        log(f"{model_name}: stage {stage} on {', '.join(e.name for e in sel)}")
        p = Problem(sel, curves, values, free, cache, threads=threads)
        cost = None
        try:
            if pre is not None and stage in MULTILEVEL_STAGES:
                try:
                    cost, hist = refine_stage(p, max_iter)
                except SolveError as err:   # the coarse values do not simulate here: the whole search
                    log(f"  refinement failed ({err}); incremental fit on the fitting grid")
                    p.forget()
                    p.curves, p.values = dict(curves), dict(values)
            if cost is None:
                cost, hist = fit_stage(p, max_knots, max_iter)
            p.evaluate(p.pack(), jacobian=False)      # leave the cache at the fitted parameters
        finally:
            p.close()                                 # the worker processes, also when a stage fails
        curves, values = p.curves, p.values
        stages.append({"stage": stage, "experiments": [e.name for e in sel], "cost": cost,
                       "evaluations": p.n_evals, "history": hist})
    seconds = time.time() - t0
    params = {c: {"measure": MEASURES[model_name][c], "knots": curves[c].knots.tolist(),
                  "values": np.asarray(values[c]).tolist(),
                  "units": UNITS_SPRING_BEND if (model_name == "spring" and c.startswith("bend")) else UNITS[c]}
              for c in CURVES}
    return {"model": model_name, "parameters": params, "fit_seconds": seconds, "stages": stages,
            "divisions": divisions, "meta": {"bend_divisions": fitting_grid("drape", divisions)[0],
                                             **({"multilevel": _multilevel(pre)} if pre else {})}}, exps, cache


def _prolonged(coarse_exps, coarse_cache, exps):
    """The coarse level's converged frames interpolated (linearly, in material coordinates) onto the
    fitting grid: starts a few Newton steps from equilibrium, where the rest shape may not converge."""
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
    by_name = {e.name: e for e in coarse_exps}
    out = {}
    for e in exps:
        c = by_name.get(e.name)
        if c is None or c.n_frames != e.n_frames:
            continue
        uv_c, uv = c.scene.model.mesh.uv, e.scene.model.mesh.uv
        for f in range(e.n_frames):
            x = coarse_cache.get((e.name, f))
            if x is None:
                continue
            y = LinearNDInterpolator(uv_c, x)(uv)
            out_of_hull = np.isnan(y).any(axis=1)
            if out_of_hull.any():
                y[out_of_hull] = NearestNDInterpolator(uv_c, x)(uv[out_of_hull])
            out[(e.name, f)] = y
        e.offset = np.array(c.offset, float)
    return out


def _multilevel(pre):
    """What the coarse level of a multilevel fit did (for the fit json's meta)."""
    return {"coarse_divisions": pre["divisions"], "coarse_seconds": pre["fit_seconds"],
            "coarse_stages": [{k: s[k] for k in ("stage", "cost", "evaluations") if k in s} for s in pre["stages"]]}


def model_from_fit(fit, mesh, warp_angle=0.0):
    """Rebuild a fitted model on a mesh from a fit json's parameters."""
    if fit["model"] == "wang":          # tables, not curves (ddsim.wang_fit)
        from ddsim.wang_fit import model_from_fit as wang_model
        return wang_model(fit, mesh, warp_angle)
    p = fit["parameters"]
    curves = {c: StiffnessCurve(p[c]["knots"]) for c in CURVES}
    values = {c: np.asarray(p[c]["values"], float) for c in CURVES}
    return build_model(fit["model"], mesh, warp_angle, curves=curves, values=values)


# --- the stage: fit, posterior, references, plots ---------------------------------------------

def strain_range(problem, curve):
    """95th percentile of the strain (probe measure) the fitting experiments reached for `curve`."""
    from ddsim import geometry as geo
    from ddsim.cloth.models import _warp_frame
    vals = []
    for e in problem.experiments:
        mesh = e.scene.model.mesh
        for f in range(e.n_frames):
            x = problem.cache.get((e.name, f))
            if x is None:
                continue
            if curve in ("stretch_warp", "stretch_weft", "shear"):
                beta = geo.shape_coefficients(_warp_frame(mesh.uv, e.scene.model.warp_angle), mesh.triangles)
                s = (geo.green_shear(x, mesh.triangles, beta)[0] if curve == "shear"
                     else geo.green_diag(x, mesh.triangles, beta, 0 if curve == "stretch_warp" else 1)[0])
            else:
                h = mesh.hinges()
                th = geo.dihedral_angle(x, h)[0]
                e_uv = _warp_frame(mesh.uv[h[:, 1]] - mesh.uv[h[:, 0]], e.scene.model.warp_angle)
                sel = (np.abs(e_uv[:, 1]) > np.abs(e_uv[:, 0])) == (curve == "bend_warp")
                le = np.linalg.norm(e_uv, axis=1)
                d = np.abs(mesh.areas()).mean() * 2 / le * (2.0 / 3.0)   # centroid distance across the edge
                s = (th / d)[sel]
            vals.append(np.abs(s))
    return float(np.percentile(np.concatenate(vals), 95)) if vals else 0.0


def references(model_name, problem, chain_q, q_slices, exps_by_curve):
    """Effective stiffness (probe) at a reference strain inside the measured range, with 90% CI."""
    from ddsim.cloth.probes import probe_rows
    ref, bands = {}, {}
    for c in CURVES:
        sub = exps_by_curve.get(c)
        if not sub:
            continue
        smax = strain_range(sub, c)
        if smax <= 0:
            continue
        at = 0.5 * smax
        units = UNITS[c]           # probes are continuum quantities, whatever the model's own units
        grid = np.linspace(0.05 * smax, 1.1 * smax, 24)
        rows_at = probe_rows(model_name, problem.curves, c, at)
        def K(rows, vals):
            return sum(rows[k] @ vals[k] for k in rows)
        samples = np.exp(chain_q)
        def per_sample(rows):
            out = np.zeros(len(samples))
            for k in rows:       # curves outside the posterior (not fitted) stay at their values
                out = out + (samples[:, q_slices[k]] @ rows[k] if k in q_slices else rows[k] @ problem.values[k])
            return out
        ks = per_sample(rows_at)
        # the value is the posterior median; the least-squares point (`fit`) is where the posterior
        # was linearized, and differs from it where noise weighting or an unfinished fit moved it
        ref[c] = {"value": float(np.median(ks)), "fit": float(K(rows_at, problem.values)), "units": units, "at": at,
                  "measure": "Green strain" if c.startswith("stretch") else
                  ("engineering shear strain" if c == "shear" else "curvature (1/m)"),
                  "ci90": [float(np.percentile(ks, 5)), float(np.percentile(ks, 95))]}
        med, lo, hi, lsq = [], [], [], []
        for s in grid:
            rows = probe_rows(model_name, problem.curves, c, s)
            v = per_sample(rows)
            med.append(np.median(v)), lo.append(np.percentile(v, 5)), hi.append(np.percentile(v, 95))
            lsq.append(K(rows, problem.values))
        bands[c] = {"strain": grid, "median": np.array(med), "lo": np.array(lo), "hi": np.array(hi),
                    "lsq": np.array(lsq),
                    "units": units, "at": at, "measure": ref[c]["measure"]}
    return ref, bands


def run(bundle_paths, model_name, cfg, out, posterior_out, plots_dir, threads=1):
    """`ddsim fit`: fit, sample the posterior, write the fit json, the posterior npz and plots."""
    from ddsim import plots
    from ddsim.cloth.errors import experiment_errors
    from ddsim.io import read_bundle, write_fit, write_posterior
    from ddsim.posterior import LinearPosterior, linearize, sample, with_grid_error

    bundles = [read_bundle(p) for p in bundle_paths]
    fitb = [b for b in bundles if b.experiment.get("role", "fit") == "fit"]
    if not fitb:
        raise ValueError(f"no fitting experiment among {', '.join(map(str, bundle_paths))} (experiment.role 'fit')")
    specimen = fitb[0].specimen["name"]
    result, exps, cache = fit_model(fitb, model_name, cfg.get("divisions", 12), cfg.get("max_knots", 3),
                             cfg.get("max_iter", 40), _frame_step(cfg, fitb), coarse=cfg.get("coarse_divisions"),
                                    threads=threads)
    t_post = time.time()
    curves = {c: StiffnessCurve(result["parameters"][c]["knots"]) for c in CURVES}
    values = {c: np.asarray(result["parameters"][c]["values"]) for c in CURVES}
    noise = {k: max(float(b.noise.get(k, 0.0)) for b in fitb) for k in ("position_m", "force_rel", "force_offset_N")}
    pc = cfg.get("posterior", {})
    # one posterior block per stage, as the fit is incremental: a stage's model error (coarse-grid
    # bending, say) must not move the curves another stage determined
    grid = pc.get("grid_error", {})      # discretization-error term (ddsim/posterior.py); refine 0: off
    grid_seconds, grid_rms = 0.0, {}
    chains_q, chains, logps, names, slices, by_curve, sig_all, accs = [], [], [], [], {}, {}, {}, []
    col = 0
    for si, (stage, free, types) in enumerate(STAGES):
        sel = [e for e in exps if e.type in types]
        if not sel or result["stages"][si].get("skipped"):
            continue
        prob = Problem(sel, curves, values, free, cache)
        t_grid = time.time()        # the linearization, mostly the refined grid's solves
        refined, rcache = _refined(fitb, sel, model_name, result["divisions"], _frame_step(cfg, fitb),
                                   cache, int(grid.get("refine", 2)))
        frames, cords, shifted = linearize(prob, refined, rcache)
        grid_seconds += time.time() - t_grid
        nq = len(prob.pack())
        q_fit = np.concatenate([prob.pack(), np.zeros(3 * len(shifted))])   # + translations (m)
        lb, ub = _bounds(prob, prob.pack(), np.inf)
        lb = np.concatenate([lb, np.full(3 * len(shifted), -0.01)])
        ub = np.concatenate([ub, np.full(3 * len(shifted), 0.01)])
        sig0 = [max(float(np.sqrt(np.mean(np.concatenate([fr["r"] for fr in frames if fr["exp"] == ei]) ** 2))), 1e-7)
                for ei in range(len(sel))]
        post = LinearPosterior(frames, len(sel), q_fit, (lb, ub), noise["force_rel"], noise["force_offset_N"])
        log(f"{model_name}: sampling the {stage} posterior ({post.ndim} parameters)")
        chain, lp, acc = sample(post, np.asarray(sig0), int(cfg.get("seed", 0)) + si, pc.get("walkers", 32),
                                pc.get("steps", 1200), pc.get("burn", 400))
        chain, _ = with_grid_error(post, chain, int(cfg.get("seed", 0)) + si,
                                       float(grid.get("mean", 1.0)), float(grid.get("sd", 1.0)))
        chains.append(chain)
        chains_q.append(chain[:, :nq])
        logps.append(lp)
        accs.append(acc)
        i = 0
        for c in free:
            slices[c] = slice(col + i, col + i + curves[c].n)
            by_curve[c] = Problem(sel, curves, values, (c,), cache)
            i += curves[c].n
        col += nq
        names += ([f"log_{c}_{j}" for c in free for j in range(curves[c].n)]
                  + [f"offset_{m}_{a}" for m in shifted for a in "xyz"]
                  + [f"log_sigma_{e.name}" for e in sel]
                  + [f"bias_{sel[ei].name}_{k}_{c}" for ei, k, c in cords][:post.nb]
                  + [f"grid_{sel[ei].name}" for ei in post.grid_exps])
        grid_rms.update({sel[ei].name: float(np.sqrt(np.mean(np.concatenate(
            [fr["D"] for fr in frames if fr["exp"] == ei]) ** 2))) for ei in range(len(sel))})
        sig_all.update({e.name: s for e, s in zip(sel, sig0)})
        _band_plots(plots_dir, model_name, sel, frames, chain[:, :nq], q_fit[:nq])
    # blocks with more parameters ran more walkers: keep the common number of samples
    n = min(len(c) for c in chains)
    chain_q = np.hstack([c[:n] for c in chains_q])
    chain = np.hstack([c[:n] for c in chains])
    logp = np.sum([lp[:n] for lp in logps], axis=0)
    prob = Problem(exps, curves, values, tuple(slices), cache)
    ref, bands = references(model_name, prob, chain_q, slices, by_curve)
    # errors on the fitting experiments at the fit
    errors = {}
    for e in exps:
        model = e.scene.model.with_curves(curves, values)
        errors[e.name], _ = experiment_errors(e, model, prob.cache)
    result.update({"specimen": specimen, "reference": ref, "errors": errors,
                   "posterior": {"method": "emcee on the forward model linearized at the fit",
                                 "blocks": "one per stage (stretch, shear, bend)",
                                 "acceptance": float(np.mean(accs)), "samples": int(len(chain)),
                                 "seconds": time.time() - t_post, "sigma_fit_m": sig_all,
                                 "grid_error": {"refine": int(grid.get("refine", 2)),
                                                "prior": [float(grid.get("mean", 1.0)), float(grid.get("sd", 1.0))],
                                                "delta_rms_m": grid_rms, "seconds": grid_seconds}},
                   "noise": noise})
    plots.stiffness_curves(os.path.join(plots_dir, f"{model_name}_stiffness.png"), model_name, bands)
    result["offsets_m"] = {e.name: e.offset.tolist() for e in exps if e.translation_invariant}
    write_posterior(posterior_out, chain, names, logp)
    write_fit(out, result)
    log(f"{model_name}: done in {result['fit_seconds']:.1f} s fit + {time.time() - t_post:.1f} s posterior")
    return result


def _refined(bundles, sel, model_name, divisions, frame_step, cache, refine):
    """The experiments `sel` rebuilt on `refine` x their fitting grid's divisions ({name: exp}), and
    their starting frames (the fit's converged frames interpolated there); ({}, {}) if refine < 2."""
    if refine < 2:
        return {}, {}
    factory = lambda mesh, warp: build_model(model_name, mesh, warp)  # noqa: E731
    by_name = {b.experiment["name"]: b for b in bundles}
    fine = []
    for e in sel:
        div, conform = fitting_grid(e.type, divisions)
        fine.append(build_experiment(by_name[e.name], factory, refine * div, frame_step, conform_round=conform))
    return {f.name: f for f in fine}, _prolonged(sel, cache, fine)


def _frame_step(cfg, bundles):
    n = int(cfg.get("frames_per_experiment", 0) or 0)
    if n <= 0:
        return 1
    return max(1, int(np.ceil(max(b.n_frames for b in bundles) / n)))


def _band_plots(plots_dir, model_name, exps, frames, chain_q, q_fit):
    """Force-displacement of each force-driven fitting experiment, with the 90% credible band."""
    from ddsim import plots
    rng = np.random.default_rng(0)
    pick = chain_q[rng.choice(len(chain_q), size=min(400, len(chain_q)), replace=False)] - q_fit
    for ei, e in enumerate(exps):
        fr = [f for f in frames if f["exp"] == ei and f["disp"] is not None]
        if not fr or e.type not in ("stretch", "shear"):
            continue
        k = e.scene.driven[0]
        F = np.array([np.linalg.norm(e.frames[f["frame"]].forces[k]) for f in fr])
        axis = np.array([e.frames[f["frame"]].forces[k] for f in fr]).sum(0)
        axis = axis / (np.linalg.norm(axis) + 1e-30)
        sim = np.array([f["disp"] @ axis for f in fr]) * 1e3
        d_s = np.array([pick @ (f["ddisp"].T @ axis) for f in fr]).T * 1e3 + sim   # (S, T)
        meas = []
        c = e.scene.rest_xyz[e.scene.clips[k].vertices].mean(0)
        for f in fr:                   # the measured displacement of the clip's centroid (it may turn)
            T = np.asarray(e.frames[f["frame"]].poses[k])
            meas.append((T[:3, :3] @ c + T[:3, 3] - c) @ axis * 1e3)
        plots.force_displacement(os.path.join(plots_dir, f"{model_name}_{e.name}_force.png"),
                                 f"{e.name}: {model_name} fit", [
            {"label": "measured", "disp_mm": np.array(meas), "force_N": F, "style": "k.-"},
            {"label": f"{model_name} (90% band)", "disp_mm": sim, "force_N": F, "style": "-", "color": "C0",
             "band": (np.percentile(d_s, 5, axis=0), np.percentile(d_s, 95, axis=0))}])
