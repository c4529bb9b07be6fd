"""Stage `fit`: estimate a cloth model's nonlinear stiffness curves from measured experiments
(Miguel et al. 2012, notes ch. 5): incremental (stretch, then shear, then bending), objective on
positions simulated under the measured forces, CasADi/IPOPT with adjoint gradients and a
Gauss-Newton Hessian, control points inserted where the error stays high."""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.experiment import build_experiment, initial_positions
from ddsim.cloth.models import CURVES, MEASURES, UNITS, UNITS_SPRING_BEND, build_model, default_values
from ddsim.solve import SolveError

# (stage name, curves it fits, experiment types it uses)
STAGES = (("stretch", ("stretch_warp", "stretch_weft"), ("stretch",)),
          ("shear", ("shear",), ("shear",)),
          ("bend", ("bend_warp", "bend_weft"), ("bend",)))
LOG_BOUNDS = {"membrane": (np.log(1e-2), np.log(1e6)), "bending": (np.log(1e-12), np.log(1e2))}
POSITION_FLOOR = 1e-4      # m: residual scale when a bundle states no position noise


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

    def evaluate(self, q, jacobian=True):
        """Stacked weighted residuals r (N,) and, if asked, J = dr/dq (N, nq)."""
        vals = self.unpack(q)
        rs, Js = [], []
        self.n_evals += 1
        for e in self.experiments:
            model = e.scene.model.with_curves(self.curves, vals)
            sigma = max(e.noise.get("position_m", 0.0), POSITION_FLOOR)
            x_prev = bc_prev = None
            for f in range(e.n_frames):
                bc = e.frames[f]
                x0 = self.cache.get((e.name, f))
                if x0 is None:
                    x0 = initial_positions(e, f, x_prev, bc_prev)
                x, info = e.scene.solve(bc, x0, model, label=f"{e.name} frame {f}")
                self.cache[(e.name, f)] = x
                x_prev, bc_prev = x, bc
                sw = np.sqrt(e.weight[f])[:, None] / sigma
                rs.append((e.residual(f, x) * sw).ravel())
                if jacobian:
                    Js.append(self._frame_jacobian(e, model, bc, x, vals) * sw[..., None])
        r = np.concatenate(rs)
        if not jacobian:
            return r, None
        return r, np.concatenate([J.reshape(-1, J.shape[-1]) for J in Js])

    def _frame_jacobian(self, e, model, bc, x, vals):
        cols = model.basis_gradients(x, curves=self.free)
        C = np.hstack([cols[c] * vals[c][None, :] for c in self.free])   # d g / d q (log values)
        dx, _ = e.scene.sensitivities(x, bc, model, C)
        V = len(x)
        dp = e.S @ np.asarray(dx).reshape(V, 3 * C.shape[1])
        dp = dp.reshape(dp.shape[0], 3, C.shape[1])
        if e.proj is not None:
            dp = np.einsum("dk,pkq->pdq", e.proj[1], dp)
        return dp


class _Memo:
    """One simulation per parameter vector, shared by IPOPT's f, gradient and Hessian calls."""
    def __init__(self, problem):
        self.p, self.key, self.r, self.J = problem, None, None, None

    def get(self, q, jac):
        k = q.tobytes()
        if k != self.key or (jac and self.J is None):
            try:
                r, J = self.p.evaluate(q, jacobian=jac)
            except SolveError as err:
                log(f"simulation failed at q={np.round(q, 3)}: {err}")
                r, J = None, None
            self.key, self.r, self.J = k, r, J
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


def optimize(problem: Problem, max_iter=40):
    """Minimize 1/2 |r(q)|^2 over log control-point values with IPOPT (CasADi nlpsol)."""
    q0 = problem.pack()
    n = len(q0)
    lb = np.concatenate([np.full(problem.curves[c].n, LOG_BOUNDS["bending" if c.startswith("bend") else "membrane"][0])
                         for c in problem.free])
    ub = np.concatenate([np.full(problem.curves[c].n, LOG_BOUNDS["bending" if c.startswith("bend") else "membrane"][1])
                         for c in problem.free])
    memo = _Memo(problem)
    obj = _callbacks(memo, n)
    q = ca.MX.sym("q", n)
    solver = ca.nlpsol("fit", "ipopt", {"x": q, "f": obj(q)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": int(max_iter),
                        "ipopt.tol": 1e-7, "ipopt.acceptable_tol": 1e-5, "ipopt.acceptable_iter": 3,
                        "ipopt.hessian_approximation": "exact", "ipopt.sb": "yes"})
    sol = solver(x0=q0, lbx=lb, ubx=ub)
    qs = np.asarray(sol["x"]).ravel()
    stats = solver.stats()
    r, _ = memo.get(qs, False)
    if r is None:
        raise SolveError("the fitted parameters do not give a converged simulation")
    problem.values = problem.unpack(qs)
    return qs, float(r @ r), {"status": stats.get("return_status"), "iterations": int(stats.get("iter_count", 0))}


def scale_search(problem: Problem, factors=(0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)):
    """Coarse search of one common factor on the free curves: a safe start for Newton and IPOPT."""
    base = problem.pack()
    best = (np.inf, 0.0)
    for f in factors:
        problem.cache.clear()
        try:
            r, _ = problem.evaluate(base + np.log(f), jacobian=False)
        except SolveError:
            continue
        best = min(best, (float(r @ r), np.log(f)))
    problem.cache.clear()
    problem.values = problem.unpack(base + best[1])
    return float(np.exp(best[1])), best[0]


def curve_strains(problem: Problem, curve):
    """Typical strain magnitude of `curve`'s elements per frame (90th percentile), at the current fit."""
    out = []
    for e in problem.experiments:
        model = e.scene.model.with_curves(problem.curves, problem.values)
        for f in range(e.n_frames):
            x = problem.cache[(e.name, f)]
            s = [np.abs(eps)[t.weight > 0] for t, eps, _, _ in model._groups(x) if t.curve == curve]
            out.append(np.percentile(np.concatenate(s), 90) if s else 0.0)
    return np.asarray(out)


def fit_stage(problem: Problem, max_knots=3, max_iter=40, min_gain=0.05):
    """Fit the free curves with a constant stiffness, then insert control points while they help."""
    factor, _ = scale_search(problem)
    q, cost, st = optimize(problem, max_iter)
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
                q, cost_new, st = optimize(problem, max_iter)
            except SolveError:
                cost_new = np.inf
            if cost_new < (1 - min_gain) * cost:
                cost = cost_new
                improved = True
                history.append({"inserted": {c: cand}, "cost": cost, **st})
                log(f"  knot at {cand:.4g} in {c}: cost {cost:.4g}")
            else:
                problem.curves, problem.values, cost = old
                problem.cache.clear()
    return cost, history


def fit_model(bundles, model_name, divisions=12, max_knots=3, max_iter=40, frame_step=1, progress=True):
    """Incremental fit of `model_name` to the fitting bundles; returns (result dict, experiments)."""
    t0 = time.time()
    factory = lambda mesh, warp: build_model(model_name, mesh, warp)  # noqa: E731
    exps = [build_experiment(b, factory, divisions, frame_step) for b in bundles if b.experiment.get("role", "fit") == "fit"]
    curves = {c: StiffnessCurve([0.0]) for c in CURVES}
    values = {k: np.asarray(v, float) for k, v in default_values(model_name).items()}
    stages = []
    for stage, free, types in STAGES:
        sel = [e for e in exps if e.type in types]
        if not sel:
            log(f"{model_name}: no {stage} experiment; {', '.join(free)} kept at defaults")
            stages.append({"stage": stage, "experiments": [], "skipped": True})
            continue
        log(f"{model_name}: stage {stage} on {', '.join(e.name for e in sel)}")
        p = Problem(sel, curves, values, free)
        cost, hist = fit_stage(p, max_knots, max_iter)
        curves, values = p.curves, p.values
        stages.append({"stage": stage, "experiments": [e.name for e in sel], "cost": cost,
                       "evaluations": p.n_evals, "history": hist})
    seconds = time.time() - t0
    params = {c: {"measure": MEASURES[model_name][c], "knots": curves[c].knots.tolist(),
                  "values": np.asarray(values[c]).tolist(),
                  "units": UNITS_SPRING_BEND if (model_name == "spring" and c.startswith("bend")) else UNITS[c]}
              for c in CURVES}
    return {"model": model_name, "parameters": params, "fit_seconds": seconds, "stages": stages,
            "divisions": divisions}, exps


def model_from_fit(fit, mesh, warp_angle=0.0):
    """Rebuild a fitted model on a mesh from a fit json's parameters."""
    p = fit["parameters"]
    curves = {c: StiffnessCurve(p[c]["knots"]) for c in CURVES}
    values = {c: np.asarray(p[c]["values"], float) for c in CURVES}
    return build_model(fit["model"], mesh, warp_angle, curves=curves, values=values)
