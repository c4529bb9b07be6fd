"""Stage `fit --model wang`: the table entries of the Wang et al. 2011 model (ddsim.cloth.wang) from
any cloth specimen's bundles (Wang protocol: the 105 biaxial tests + bending drapes; or Miguel's),
with a linearized posterior and a report of which entries the data determine (notes ch. 5).

Two stages, as the data separate: the membrane table (C_uu, C_uv, C_vv, C_ss on the (eps_max, phi)
grid) from every non-bending experiment, then the bending curves (one per fold-line angle) from the
drapes. Per stage, coarse to fine, damped Gauss-Newton (`ddsim.fit.gauss_newton`; or IPOPT, ddsim.fit.optimize)
over the log entries with the adjoint Jacobian of ddsim.fit.Problem - J^T J is the exact Gauss-Newton
Hessian, since the energy is linear in the entries - plus two kinds of extra residual rows:
- a weak smoothness prior (notes ch. 4-5: gamma |L p|^2): neighbouring grid entries (in strain and
  in angle) differ by N(0, PRIOR_SD^2) in log, and every entry lies within N(log start, RIDGE_SD^2);
  it fills the entries no test reaches and makes the posterior proper;
- stability: the membrane tangent is linear in the table (wang.stability), and the smallest
  eigenvalue over tension states up to `stability_strain` is kept >= 0 by a penalty, so that the fit
  never returns a table whose energy has no stable equilibria.
The posterior is the Gaussian of the model linearized at the fit refitted under that posterior's
noise model (`noise_model_refit`; `gaussian_posterior`: tension noise marginalized, cord biases, the
same prior rows), with the residual RMS as noise and a per-test
cluster-robust sandwich covariance for model discrepancy; each entry's posterior width against its
prior width says how much the data determined it, and the information's eigen-directions which
combinations they determine.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from ddsim.cloth import wang as W
from ddsim.cloth.experiment import build_experiment, fitting_grid, mesh_seed
from ddsim.fit import Problem, _bounds, _frame_step, gauss_newton, optimize, scale_search, strain_range
from ddsim.solve import SolveError

PRIOR_SD = 0.7            # log: neighbouring entries differ by about a factor 2
RIDGE_SD = 3.0            # log: every entry within a factor 20 of the start (makes the prior proper)
STABILITY_WEIGHT = 10.0   # residual per N/m of negative tangent eigenvalue
MOMENT_WEIGHT = 100.0     # residual per unit of negative bending tangent, relative to the curve's mean
DETERMINED_SD = 0.1       # log: an entry the data determine to about 10 %
# the posterior's centre: the least-squares fit, its linearized posterior mean, or the fit refitted
# under the posterior's noise model (noise_model_refit, the default)
CENTRES = ("noise_model", "fit", "linear")
BENDING_TYPES = ("bend", "drape")   # Miguel's table-edge bend, Wang's drape
PROBES = ("stretch_warp", "stretch_weft", "shear", "bend_warp", "bend_weft")


def log(msg):
    print(f"[fit wang] {msg}", file=sys.stderr, flush=True)


def grid_divisions(exp_type, divisions, bend_divisions):
    """Fitting-grid divisions of an experiment type (the wang fit conforms every grid to round clips)."""
    return fitting_grid(exp_type, divisions, bend_divisions)[0]


def drape_jitter(meta, bundle, realization=0):
    """The jitter seed of a bundle's fitting mesh in a wang fit (None: the grid). The drapes are
    fitted on jittered meshes (`drape_mesh: jittered`, the default): on a grid every hinge of a fold
    along a grid line lies on that line, so a drape there bends with one row of the table, while on
    the world's (or any) irregular mesh all directions take part; fitted on the 24-division grid
    the kappa-60 entries of a convex table came out 12-20 % high against a 30-division world, and
    finer grids (36, 48) did not close it (docs/cloth.md)."""
    if bundle.experiment.get("type") != "drape" or meta.get("drape_mesh", "grid") != "jittered":
        return None
    return mesh_seed(int(meta.get("mesh_seed", 0)), bundle.experiment["name"], realization)


def entry_labels(curves, names):
    """Human-readable names of the entries of curves `names`, in the parameter order."""
    out = []
    for c in names:
        g = curves[c]
        if isinstance(g, W.TableGrid):
            for s, a in g.nodes():
                out.append(f"{c}[eps=0]" if np.isnan(a) else f"{c}[eps={s:.3g},phi={np.degrees(a):g}]")
        else:
            out += [f"{c}[kappa={k:g}]" for k in g.knots]
    return out


def prior_rows(curves, free, q_ref):
    """A q - b: the smoothness (neighbour differences) and ridge rows of the free curves' log entries."""
    offs, i = {}, 0
    for c in free:
        offs[c] = i
        i += curves[c].n
    nq = i
    pairs = []
    mem = [c for c in free if isinstance(curves[c], W.TableGrid)]
    for c in mem:
        g, o = curves[c], offs[c]
        J, I = len(g.angle), len(g.strain)
        idx = lambda i, j: o if i == 0 else o + 1 + (i - 1) * J + j  # noqa: E731
        for i in range(1, I):
            for j in range(J):
                pairs.append((idx(i - 1, j), idx(i, j)))
                if j + 1 < J:
                    pairs.append((idx(i, j), idx(i, j + 1)))
    bends = [c for c in free if c.startswith("bend_")]
    bends.sort(key=lambda c: float(c.split("_", 1)[1]))
    for c in bends:
        o, n = offs[c], curves[c].n
        pairs += [(o + k, o + k + 1) for k in range(n - 1)]
    for a, b in zip(bends[:-1], bends[1:]):
        if curves[a].n == curves[b].n:
            pairs += [(offs[a] + k, offs[b] + k) for k in range(curves[a].n)]
    A = np.zeros((len(pairs) + nq, nq))
    for r, (a, b) in enumerate(pairs):
        A[r, a], A[r, b] = 1.0 / PRIOR_SD, -1.0 / PRIOR_SD
    A[len(pairs):] = np.eye(nq) / RIDGE_SD
    rhs = np.concatenate([np.zeros(len(pairs)), q_ref / RIDGE_SD])
    return A, rhs


@dataclass
class WangProblem(Problem):
    """ddsim.fit.Problem with the prior and stability rows appended to the residuals."""
    prior: tuple = None                   # (A, b)
    states: np.ndarray = None             # stability states (membrane stage)
    monotone: bool = False                # bending stage: penalize a moment falling with the curvature

    def extra(self, q, jacobian):
        A, b = self.prior
        rs, Js = [A @ q - b], [A]
        if self.states is not None:
            vals = self.unpack(q)
            grid = self.curves[W.COMPONENTS[0]]
            T = np.stack([vals[c] for c in W.COMPONENTS])
            lam, dlam = W.stability(grid, T, self.states)
            s = np.sqrt(STABILITY_WEIGHT)
            bad = lam < 0
            rs.append(s * np.where(bad, -lam, 0.0))
            # columns in the order of self.free (the four components, each its grid's entries)
            d = np.concatenate([(dlam[:, k] * T[k][None]) for k in range(4)], axis=1)    # d lam / d log T
            Js.append(-s * np.where(bad[:, None], d, 0.0))
        elif self.monotone and any(self.curves[c].n > 1 for c in self.free):   # bending: monotone moments
            vals, col = self.unpack(q), 0
            for c in self.free:
                k, n = vals[c], self.curves[c].n
                M = moment_tangent(self.curves[c].knots)
                if len(M):
                    t = M @ k
                    w = np.sqrt(MOMENT_WEIGHT) / float(np.mean(k))     # scale held constant in the Jacobian
                    bad = t < 0
                    rs.append(w * np.where(bad, -t, 0.0))
                    Jc = np.zeros((len(M), len(q)))
                    Jc[:, col:col + n] = -w * np.where(bad[:, None], M * k[None, :], 0.0)
                    Js.append(Jc)
                col += n
        return np.concatenate(rs), (np.vstack(Js) if jacobian else None)

    def evaluate(self, q, jacobian=True):
        r, J = super().evaluate(q, jacobian)
        re, Je = self.extra(q, jacobian)
        return np.concatenate([r, re]), (np.vstack([J, Je]) if jacobian else None)


def moment_tangent(knots):
    """M (2(n-1), n) with M k = d(k(kappa) kappa)/dkappa at both ends of every knot interval, for a
    curve k piecewise linear in the curvature (constant beyond the last knot, where the tangent is
    k_n > 0): the bending tangent is linear in the entries, and >= 0 everywhere iff M k >= 0.
    A negative one (a moment falling with the curvature) makes the hinge energy non-convex: two
    equilibria for one load, and a fit on one branch that a validation from rest does not reach."""
    kn = np.asarray(knots, float)
    rows = []
    for j in range(len(kn) - 1):
        d = kn[j + 1] - kn[j]
        for at in (kn[j], kn[j + 1]):        # k_j + (k_j+1 - k_j) / d * (at - kn_j) + at * slope
            r = np.zeros(len(kn))
            r[j] = 1.0 - (at - kn[j]) / d - at / d
            r[j + 1] = (at - kn[j]) / d + at / d
            rows.append(r)
    return np.array(rows).reshape(-1, len(kn))


def stages_of(exps, curves):
    bends = tuple(c for c in curves if c.startswith("bend_"))
    return (("membrane", W.COMPONENTS, [e for e in exps if e.type not in BENDING_TYPES]),
            ("bend", bends, [e for e in exps if e.type in BENDING_TYPES]))


def levels(curves, free):
    """Coarse-to-fine parameterizations of the free curves (a low-dimensional basis first): the
    membrane table constant, then varying in strain only, then the full table; each bending curve
    constant in curvature, then the full curves. A 24-entry table fitted from a constant start sends
    IPOPT's trial points into unstable tables; each level starts the next at its own optimum."""
    from ddsim.cloth.curves import StiffnessCurve
    out = []
    if all(c in W.COMPONENTS for c in free):
        g = curves[free[0]]
        for grid in (W.TableGrid((0.0,), (0.0,)), W.TableGrid(g.strain, (0.0,)), g):
            if not out or grid.n > out[-1][free[0]].n:
                out.append({c: grid for c in free})
    else:
        out.append({c: StiffnessCurve([0.0]) for c in free})
        if any(curves[c].n > 1 for c in free):
            out.append({c: curves[c] for c in free})
    return out


def refine(coarse, values, fine):
    """The coarse level's values at the fine level's entries (the same stiffness field)."""
    if isinstance(fine, W.TableGrid):
        v = np.asarray(values, float)
        k0 = np.interp([s for s, _ in fine.nodes()], coarse.strain, np.arange(len(coarse.strain)))
        J = len(coarse.angle)
        out = []
        for (s, a), kk in zip(fine.nodes(), k0):
            # coarse entries at this strain node index (interpolated in strain, angle by nearest node:
            # the levels refine angle only from a single angle node)
            def at(i):
                return v[0] if i == 0 else v[1 + (i - 1) * J + (0 if J == 1 else int(np.argmin(np.abs(np.asarray(coarse.angle) - (0 if np.isnan(a) else a)))))]
            i0 = int(np.floor(kk))
            i1 = min(i0 + 1, len(coarse.strain) - 1)
            f = kk - i0
            out.append((1 - f) * at(i0) + f * at(i1))
        return np.array(out)
    return coarse.stiffness(values, fine.knots)


def subsample(e, n):
    """Experiment e with at most n of its frames (evenly spaced, the last kept), named apart so that
    its converged frames do not mix with the full experiment's in the shared cache."""
    from dataclasses import replace
    if e.n_frames <= n:
        return e
    idx = np.unique(np.round(np.linspace(0, e.n_frames - 1, n)).astype(int))
    cords = {k: [(T[idx], D[idx]) for T, D in v] for k, v in e.cords.items()}
    return replace(e, name=f"{e.name}@{n}", frames=[e.frames[i] for i in idx], obs=e.obs[idx], weight=e.weight[idx],
                   time=e.time[idx], labels=[e.labels[i] for i in idx], cords=cords,
                   frame_ids=None if e.frame_ids is None else e.frame_ids[idx])


# frames per experiment at each level of the coarse-to-fine fit (the last level uses them all): the
# low-dimensional levels only need to bring the next one close, at a fraction of the cost
LEVEL_FRAMES = (6, 12)


def fit_wang(bundles, cfg, curves=None, progress=True, threads=1):
    """Fit the wang table to the fitting bundles: (result dict, experiments, cache, problems). With
    `threads` > 1 a stage's experiments are simulated in worker processes (ddsim.fit.Problem); the
    last level's problems keep theirs for the posterior (close them: `close_problems`)."""
    t0 = time.time()
    curves = dict(curves) if curves else W.default_curves()
    start = W.default_values(curves)
    values = {k: np.asarray(v, float) for k, v in start.items()}
    divisions = int(cfg.get("divisions", 10))
    factory = lambda mesh, warp: W.build_wang(mesh, warp, curves, values)  # noqa: E731
    # the grid conforms to the small clips (a vertex at each clip's centre: a coarse grid would move
    # their loads by up to half a cell)
    # and the 200 mm drape strips a finer grid (default twice as fine): a drape's curvature varies over
    # the first few cm of overhang, where a cell of the membrane grid would be one hinge. The grids are
    # those of the Miguel fitter (ddsim.cloth.experiment.fitting_grid; Miguel's 100 mm bend sample
    # keeps `divisions`), but the drapes' are jittered off it by default (drape_jitter)
    bend_div = fitting_grid("drape", divisions, cfg.get("bend_divisions"))[0]
    mesh_meta = mesh_config(cfg)
    exps = [build_experiment(b, factory, grid_divisions(b.experiment.get("type"), divisions, bend_div),
                             _frame_step(cfg, bundles), conform_round=True, jitter_seed=drape_jitter(mesh_meta, b))
            for b in bundles if b.experiment.get("role", "fit") == "fit"]
    states = W.stability_states(float(cfg.get("stability_strain", 0.1)))
    cache, stages, problems = {}, [], {}
    cur = dict(curves)
    for stage, free, sel in stages_of(exps, curves):
        if not sel:
            log(f"no {stage} experiment: {', '.join(free)} kept at the start")
            stages.append({"stage": stage, "experiments": [], "skipped": True})
            continue
        log(f"stage {stage} on {len(sel)} experiments ({sum(e.n_frames for e in sel)} frames)")
        hist = []
        prev = None
        lvls = levels(curves, free)
        for li, lev in enumerate(lvls):
            last = li == len(lvls) - 1
            use = sel if last else [subsample(e, LEVEL_FRAMES[min(li, len(LEVEL_FRAMES) - 1)]) for e in sel]
            if prev is None:
                vals = {c: np.full(lev[c].n, float(np.exp(np.mean(np.log(start[c]))))) for c in free}
            else:
                vals = {c: refine(prev[c], values[c], lev[c]) for c in free}
            cur.update(lev)
            values = {**values, **vals}
            for e in exps:                         # one model per level (no rebuild per evaluation)
                e.scene.model = e.scene.model.with_curves(cur, values)
            q_ref = np.concatenate([np.log(np.full(lev[c].n, float(np.exp(np.mean(np.log(start[c])))))) for c in free])
            p = WangProblem(use, dict(cur), values, free, cache, prior=prior_rows(cur, free, q_ref),
                            states=states if stage == "membrane" else None,
                            monotone=bool(cfg.get("monotone_bending", False)), threads=threads)
            # later levels start at the previous optimum: one box about it is enough (a coupling going
            # to its physical floor would otherwise re-centre the box again and again)
            try:
                factor = scale_search(p)[0] if prev is None else 1.0
                if cfg.get("wang_optimizer", "gauss-newton") == "ipopt":    # (fit.optimizer is the Miguel fits')
                    q, cost, st = optimize(p, int(cfg.get("max_iter", 40)), recentre=3 if prev is None else 1,
                                           budget=int(cfg.get("budget", 40)), wall_time=float(cfg.get("wall_time_s", 600.0)))
                else:
                    q, cost, st = gauss_newton(p, int(cfg.get("max_iter", 40)), int(cfg.get("budget", 40)))
                values = p.values
                if last:
                    p.evaluate(p.pack(), jacobian=False)  # leave the cache at the fitted entries
                else:
                    p.forget()                             # the subsampled frames are not needed again
            except BaseException:
                p.close()
                close_problems(problems)
                raise
            if not last:
                p.close()      # the next level's experiments carry new models: new workers
            hist.append({"entries": int(sum(lev[c].n for c in free)), "cost": cost, "start_factor": factor,
                         "frames": int(sum(e.n_frames for e in use)), "evaluations": p.n_evals, **st})
            log(f"  {hist[-1]['entries']} entries: cost {cost:.4g} ({st['status']}, {p.n_evals} simulations)")
            prev = lev
        problems[stage] = p
        lam = W.stability(cur[W.COMPONENTS[0]], np.stack([values[c] for c in W.COMPONENTS]), states)[0].min()
        stages.append({"stage": stage, "experiments": [e.name for e in sel], "cost": cost, "levels": hist,
                       "min_tangent_eigenvalue_N_m": float(lam)})
    params = parameters(cur, values)
    return ({"model": "wang", "parameters": params, "fit_seconds": time.time() - t0, "stages": stages,
             "divisions": divisions,
             "meta": {"bend_divisions": bend_div, "monotone_bending": bool(cfg.get("monotone_bending", False)),
                      **mesh_meta}},
            exps, cache, problems)


def mesh_config(cfg):
    """The fit's drape-mesh choice, as its meta records it (validation rebuilds the same meshes)."""
    kind = cfg.get("drape_mesh", "jittered")
    if kind not in ("jittered", "grid"):
        raise ValueError(f"fit config: drape_mesh must be 'jittered' or 'grid', found {kind!r}")
    return {"drape_mesh": kind, "mesh_seed": int(cfg.get("seed", 0))}


def close_problems(problems):
    """Stop the worker processes of fit_wang's problems (if any)."""
    for p in problems.values():
        p.close()


def parameters(curves, values):
    out = {}
    for c, g in curves.items():
        v = np.asarray(values[c], float).tolist()
        if isinstance(g, W.TableGrid):
            out[c] = {"measure": "table over max principal Green strain x its angle from u (ARCSim t)",
                      "knots": list(g.strain), "values": v, "units": "N/m",
                      "grid": {"strain": list(g.strain), "angle_deg": np.degrees(g.angle).tolist()}}
        else:
            out[c] = {"measure": f"hinge curvature theta/d (1/m), fold line at {c.split('_', 1)[1]} deg from u",
                      "knots": g.knots.tolist(), "values": v, "units": "N m"}
    return out


def curves_from_fit(fit):
    p = fit["parameters"]
    curves, values = {}, {}
    from ddsim.cloth.curves import StiffnessCurve
    for c, d in p.items():
        if "grid" in d:
            curves[c] = W.TableGrid(tuple(float(s) for s in d["grid"]["strain"]),
                                    tuple(float(np.radians(a)) for a in d["grid"]["angle_deg"]))
        else:
            curves[c] = StiffnessCurve(d["knots"])
        values[c] = np.asarray(d["values"], float)
    return curves, values


def model_from_fit(fit, mesh, warp_angle=0.0):
    """Rebuild a fitted wang model on a mesh from a fit json."""
    curves, values = curves_from_fit(fit)
    return W.build_wang(mesh, warp_angle, curves, values)


# --- probes: the effective stiffness other models report, on the wang model -------------------

def probe_rows(curves, probe, strain, divisions=12, size=0.05, rel=1e-4):
    """Rows a_c with K(strain) = sum_c a_c . values_c (ddsim.cloth.probes' homogeneous maps)."""
    from ddsim.cloth.mesh import grid_mesh
    from ddsim.cloth.probes import _bend_map, _hinge_area, _membrane_map
    mesh = grid_mesh(size, size, divisions, divisions)
    model = W.build_wang(mesh, 0.0, curves, {k: np.ones(g.n) for k, g in curves.items()})
    bending = probe.startswith("bend")
    area = _hinge_area(mesh) if bending else float(np.abs(mesh.areas()).sum())
    members = [c for c in curves if c.startswith("bend_") == bending]
    h = rel * max(abs(strain), 1e-3)

    def rows(e):
        x = (_bend_map if bending else _membrane_map)(probe, e, mesh.uv)
        return {k: np.asarray(v) / area for k, v in model.basis_energies(x, curves=members).items()}
    up, dn = rows(strain + h), rows(strain - h)
    return {k: (up[k] - dn[k]) / (2 * h) / strain for k in up}


# --- posterior with the prior, identifiability ------------------------------------------------

def _tension_whitener(fr, force_rel, s2):
    """X -> (s2 I + W W^T)^-1 X for test fr (W: its cords' responses to a force_rel error of their
    tensions, marginalized), by Woodbury."""
    Wf = fr["U"] * (force_rel * fr["T"])[None, :]
    M = s2 * np.eye(Wf.shape[1]) + Wf.T @ Wf
    return lambda X: (X - Wf @ np.linalg.solve(M, Wf.T @ X)) / s2


def residual_sigma(frames, n_exp):
    """Residual RMS (m) of each experiment's tests: the posterior's noise per experiment."""
    return np.array([max(float(np.sqrt(np.mean(np.concatenate([fr["r"] for fr in frames if fr["exp"] == ei]) ** 2))),
                         1e-7) for ei in range(n_exp)])


def gaussian_posterior(frames, n_exp, nq, force_rel, offset_sd, extra, sigma, at_step=False, bias=None):
    """Linearized posterior N(mean, cov) over theta = (log entries + translations (nq), cord biases):
    the likelihood of ddsim.posterior (r_f + G_f d + U_f b, tension noise marginalized: covariance
    sigma_e^2 I + W_f W_f^T) times the prior and stability rows `extra` = (r, J) of the fit's
    objective; the exact posterior of the linearized model (no sampling needed). `bias`: the cord
    biases b the residuals are taken at (default 0; the step is from them).

    Model discrepancy: sigma_e is the residual RMS of experiment e (not the stated noise), and the
    covariance is the cluster-robust sandwich H^-1 (sum_f s_f s_f^T + P) H^-1 (clusters = tests, s_f the
    score of test f at the mean): the residual of a model that misses a deformation is correlated
    over a test's markers, which an i.i.d. error model counts as hundreds of independent
    observations. Returns a dict with mean step, cov (sandwich), cov_model (H^-1), F (data
    information, q block), the objective's value at the start (`cost`) and the per-test scores. The
    sandwich's scores are taken at the start, or at the linearized posterior mean (`at_step`)."""
    re, Je = extra
    ncord = frames[0]["U"].shape[1] if frames else 0
    nb = ncord if offset_sd > 0 else 0
    b0 = np.zeros(nb) if bias is None or not nb else np.asarray(bias, float)
    ntot = frames[0]["G"].shape[1] if frames else nq
    p = ntot + nb
    H = np.zeros((p, p))
    g = np.zeros(p)
    cost = float(re @ re)
    Fs, ss = [], []
    for fr in frames:
        sinv = _tension_whitener(fr, force_rel, sigma[fr["exp"]] ** 2)
        Gx = np.hstack([fr["G"], fr["U"][:, :nb]])
        r = fr["r"] + fr["U"][:, :nb] @ b0
        SG = sinv(Gx)
        F = Gx.T @ SG
        sc = SG.T @ r
        cost += float(r @ sinv(r))
        Fs.append(F)
        ss.append(sc)
        H += F
        g += sc
    P = np.zeros((p, p))
    P[:nq, :nq] = Je[:, :nq].T @ Je[:, :nq]
    g[:nq] += Je[:, :nq].T @ re
    if ntot > nq:                                    # translations: a weak prior of 10 mm
        P[nq:ntot, nq:ntot] = np.eye(ntot - nq) / 0.01 ** 2
    if nb:
        P[ntot:, ntot:] = np.eye(nb) / offset_sd ** 2
        g[ntot:] += P[ntot:, ntot:] @ b0
        cost += float(b0 @ P[ntot:, ntot:] @ b0)
    H += P
    Hi = np.linalg.inv(H)
    step = -Hi @ g
    G = len(frames)
    meat = P.copy()
    for F, sc in zip(Fs, ss):
        s1 = sc + F @ step if at_step else sc         # the test's score at the centre
        meat += np.outer(s1, s1) * (G / max(G - 1, 1))
    cov = Hi @ meat @ Hi
    cov = 0.5 * (cov + cov.T)
    Fq = sum(F[:nq, :nq] for F in Fs) if Fs else np.zeros((nq, nq))
    return {"step": step, "cov": cov, "cov_model": Hi, "F": Fq, "P": P, "nb": nb, "ntot": ntot, "cost": cost,
            "bias": b0, "H": H, "g": g}


def _model_minimum(post, p, q0, b0, ridge, lo, hi, iters=30):
    """The minimum of the noise model's objective with its data part quadratic (post's Gauss-Newton
    model at q0, biases b0) and the fit's prior and stability rows exact, plus ridge |dq|^2: the
    stability penalty becomes active along a step, which the linearization does not see (denim's
    full step raised those rows from 11 to 1e8). Gauss-Newton on rows that cost no simulation, with
    backtracking, then Marquardt damping when that finds no decrease: a centre the penalty holds has
    rows just above zero that the Gauss-Newton model omits and any step along it crosses (wang_noisy:
    +0.7 at a thousandth of the step). Returns (q1, b1, stalled): stalled when the last iteration
    found no decrease while the model predicted one, which is also what a minimum on a penalty's
    kink (a row at zero that every step enters) looks like: reported, not acted on."""
    nq, nb = len(q0), len(b0)
    P, H, g = post["P"], post["H"], post["g"]
    re0, Je0 = p.extra(q0, True)
    Pb = P[nq:, nq:]
    Hd = H - P                                          # the data's part of the model
    gd = g.copy()
    gd[:nq] -= Je0.T @ re0
    gd[nq:] -= Pb @ b0

    def value(x, re):
        db = x[nq:]
        return float(2 * gd @ x + x @ Hd @ x + re @ re + (b0 + db) @ Pb @ (b0 + db) + ridge * x[:nq] @ x[:nq])

    def trial(x, d):
        xn = x + d
        xn[:nq] = np.clip(q0 + xn[:nq], lo, hi) - q0
        ren, Jen = p.extra(q0 + xn[:nq], True)
        return xn, ren, Jen, value(xn, ren)

    x = np.zeros(nq + nb)
    re, Je = re0, Je0
    v = value(x, re)
    stalled = False
    for _ in range(iters):
        A = Hd.copy()
        A[:nq, :nq] += Je.T @ Je + ridge * np.eye(nq)
        A[nq:, nq:] += Pb
        rhs = gd + Hd @ x
        rhs[:nq] += Je.T @ re + ridge * x[:nq]
        rhs[nq:] += Pb @ (b0 + x[nq:])
        d = -np.linalg.solve(A, rhs)

        def tries():
            yield from (t * d for t in 0.5 ** np.arange(4))
            D = np.diag(np.maximum(np.diag(A), 1e-12 * np.abs(np.diag(A)).max()))
            yield from (-np.linalg.solve(A + mu * D, rhs) for mu in 10.0 ** np.arange(-2, 9))
        moved = False
        for dx in tries():
            xn, ren, Jen, vn = trial(x, dx)
            if vn < v:
                moved = np.abs(xn - x).max() > 1e-6
                x, re, Je, v = xn, ren, Jen, vn
                break
        if not moved:
            # no decrease, or steps below 1e-6: a minimum unless the gradient says otherwise
            stalled = bool(abs(float(rhs @ d)) > 1e-6 * max(abs(v), 1.0))
            break
    return q0 + x[:nq], b0 + x[nq:], stalled


def noise_model_refit(p, frames, noise, max_steps=3, tol_sd=0.25):
    """The centre under the posterior's own noise model: Levenberg-Marquardt on gaussian_posterior's
    objective (tension noise marginalized per test, cord biases, the residual RMS per experiment as
    found at the least-squares fit, the same prior rows) from the fit, which takes each weight's
    tension as exact. Each step is checked on the next linearization (the exact objective there) and
    the last accepted linearization is returned for the posterior; a step is the minimum of that
    objective with the data's part linearized and the prior and stability rows exact
    (_model_minimum). A rejected step is retried with a ridge lam on the entries, first
    1 / DETERMINED_SD^2 (entries the data do not determine barely move), then 100x that.
    The two objectives differ most on the high-strain row, which the heaviest weights determine
    (ivory-rib-knit: C_vv (0.18, 0 deg) -26 % at the fit, -1 % here; docs/cloth.md).
    Only for a stage with cords and no translation columns (its biaxial tests); stops when the step
    is below `tol_sd` model sds in every entry. Returns (frames, b, history)."""
    from ddsim.posterior import linearize
    nq = len(p.pack())
    if not frames or not frames[0]["U"].shape[1] or frames[0]["G"].shape[1] != nq:
        return frames, None, []
    sig = residual_sigma(frames, len(p.experiments))
    args = (len(p.experiments), nq, noise["force_rel"], noise["force_offset_N"])
    post = gaussian_posterior(frames, *args, p.extra(p.pack(), True), sig)
    b, hist = post["bias"], []
    lo, hi = _bounds(p, p.pack(), np.log(20.0))
    ridges = (0.0, DETERMINED_SD ** -2, 100.0 * DETERMINED_SD ** -2)
    k = 0                                              # the ridge to start from: the last one accepted
    for _ in range(max_steps):
        sd = np.sqrt(np.diag(post["cov_model"])[:nq])
        q0, snap, done = p.pack(), p.snapshot(), False
        for k in range(k, len(ridges)):
            q1, b1, stalled = _model_minimum(post, p, q0, b, ridges[k], lo, hi)
            move = float(np.max(np.abs(q1 - q0) / sd))
            if move < tol_sd:
                if stalled:
                    log(f"  noise-model step, ridge {ridges[k]:g}: no decrease of the objective found (stalled)")
                return frames, b, hist
            p.values = p.unpack(q1)
            try:
                f1, _, _ = linearize(p)
            except SolveError as err:
                f1 = None
                log(f"  noise-model step, ridge {ridges[k]:g}: does not simulate ({err})")
            if f1 is not None:
                p1 = gaussian_posterior(f1, *args, p.extra(q1, True), sig, bias=b1)
                log(f"  noise-model step, ridge {ridges[k]:g} (up to {np.abs(q1 - q0).max():.3f} in log, "
                    f"{move:.1f} sd): objective {post['cost']:.6g} -> {p1['cost']:.6g}")
                if p1["cost"] < post["cost"]:
                    hist.append({"cost_before": post["cost"], "cost_after": p1["cost"], "ridge": ridges[k],
                                 "max_step_log": float(np.abs(q1 - q0).max()), "max_step_sd": move})
                    frames, post, b, done = f1, p1, b1, True
                    break
            p.values = p.unpack(q0)
            p.restore(snap)
        if not done:
            break
    return frames, b, hist


def identifiability(post, nq, labels, q_mean):
    """Per entry: posterior sd (log; sandwich and model-based), prior sd, the share of the prior
    variance the data removed, `determined`; and the eigen-directions of the data's information,
    each with its posterior sd (the combinations of entries the tests determine)."""
    C, Cm, F = post["cov"][:nq, :nq], post["cov_model"][:nq, :nq], post["F"]
    prior = np.linalg.pinv(post["P"][:nq, :nq])      # the prior / stability rows alone
    sd, sdm, sdp = np.sqrt(np.diag(C)), np.sqrt(np.diag(Cm)), np.sqrt(np.abs(np.diag(prior)))
    w, V = np.linalg.eigh(F)
    dirs = []
    for k in np.argsort(w)[::-1][:min(12, nq)]:
        v = V[:, k]
        top = np.argsort(np.abs(v))[::-1][:3]
        dirs.append({"eigenvalue": float(w[k]), "sd_log": float(np.sqrt(max(v @ C @ v, 0.0))),
                     "sd_log_data_only": float(1 / np.sqrt(max(w[k], 1e-300))),
                     "entries": {labels[i]: float(v[i]) for i in top}})
    entries = {}
    z = 1.6448536269514722                          # 90 % two-sided
    for i, lab in enumerate(labels):
        entries[lab] = {"sd_log": float(sd[i]), "sd_log_model": float(sdm[i]), "sd_log_prior": float(sdp[i]),
                        "inflation": float(sd[i] / max(sdm[i], 1e-300)),
                        "data_share": float(max(0.0, 1 - sd[i] ** 2 / max(sdp[i] ** 2, 1e-300))),
                        "determined": bool(sd[i] <= DETERMINED_SD),
                        "value": float(np.exp(q_mean[i])),
                        "ci90": [float(np.exp(q_mean[i] - z * sd[i])), float(np.exp(q_mean[i] + z * sd[i]))]}
    return entries, dirs


def discretization_shift(p, bundles, cfg, divisions, factor=1.5, threads=1, base=None):
    """The shift (log entries) of the fit from refining the fitting grid: one Gauss-Newton step of
    the same objective on a grid `factor` times finer, from the fit, extrapolated as the O(h^2) error
    of linear triangles (Richardson: shift / (1 - factor^-2)). A bias common to every test, which
    neither the residual RMS nor the per-test sandwich sees; the posterior adds it as a systematic
    term (its outer product) to the covariance. A jittered drape is refined on another realization.
    `base`: (J^T J, J^T r) on the fitting grid, where the centre is not the objective's minimum."""
    return _shift(p, bundles, cfg, {k: int(round(factor * d)) for k, d in divisions.items()}, 1, threads, base) \
        / (1.0 - factor ** -2)


def realization_spread(p, bundles, cfg, divisions, draws=2, threads=1):
    """Covariance (log entries) of the fit over the jittered drape meshes: one Gauss-Newton step from
    the fit on each of `draws` other realizations at the same divisions gives d_k = q_k - q, whose
    mean outer product is twice the covariance of a fit's mesh error (two independent meshes).
    Measured on white-swim-solid's drapes: fits on three 24-division realizations scatter by 4-11 %
    in the kappa-60 entries (docs/cloth.md). None when the stage has no jittered mesh."""
    meta = mesh_config(cfg)
    by_name = {b.experiment["name"]: b for b in bundles}
    if not any(drape_jitter(meta, by_name[e.name]) is not None for e in p.experiments):
        return None, []
    d = [_shift(p, bundles, cfg, divisions, 1 + k, threads) for k in range(1, draws + 1)]
    return sum(np.outer(x, x) for x in d) / (2.0 * len(d)), d


def _shift(p, bundles, cfg, divisions, realization, threads, base=None):
    """One Gauss-Newton step from the fit of the stage's objective on other fitting meshes; with
    `base` = (J^T J, J^T r) of the fitting meshes at the same point, where the objective is not at
    its minimum, the step's change from refinement: -(J^T J)^-1 (g_other - g)."""
    from ddsim.fit import _frame_step
    by_name = {b.experiment["name"]: b for b in bundles}
    curves, values = dict(p.curves), dict(p.values)
    meta = mesh_config(cfg)
    factory = lambda mesh, warp: W.build_wang(mesh, warp, curves, values)  # noqa: E731
    other = [build_experiment(by_name[e.name], factory, int(divisions[e.name]), _frame_step(cfg, bundles),
                              conform_round=True, jitter_seed=drape_jitter(meta, by_name[e.name], realization))
             for e in p.experiments]
    pf = WangProblem(other, curves, values, p.free, {}, prior=p.prior, states=p.states, monotone=p.monotone,
                     threads=threads)
    try:
        r, J = pf.evaluate(p.pack(), True)
    finally:
        pf.close()
    # away from the objective's minimum: the change of its gradient through one matrix, the fitting
    # grid's (not two steps on their own matrices). Either depends on the point more than it should:
    # camel's C_ss at eps 0 gets 0.066 (0.088 as two steps) at the refitted centre, 0.004 at the fit
    A, g = (J.T @ J, 0.0) if base is None else base
    return -np.linalg.solve(A + 1e-12 * np.trace(A) / len(A) * np.eye(len(A)), J.T @ r - g)


def run(bundle_paths, model_name, cfg, out, posterior_out, plots_dir, threads=1):
    """`ddsim fit --model wang`: fit, posterior, identifiability, fit json, posterior npz, plots;
    `threads`: a stage's experiments simulated in that many worker processes (the same bits)."""
    from ddsim.io import read_bundle

    if model_name != "wang":
        raise ValueError(f"ddsim.wang_fit fits the wang model, not {model_name!r}")
    bundles = [read_bundle(p) for p in bundle_paths]
    fitb = [b for b in bundles if b.experiment.get("role", "fit") == "fit"]
    if not fitb:
        raise ValueError(f"no fitting experiment among {', '.join(map(str, bundle_paths))} (experiment.role 'fit')")
    result, exps, cache, problems = fit_wang(fitb, cfg, threads=threads)
    try:
        return _posterior_and_write(result, exps, cache, problems, fitb, cfg, out, posterior_out, plots_dir, threads)
    finally:
        close_problems(problems)


def _posterior_and_write(result, exps, cache, problems, fitb, cfg, out, posterior_out, plots_dir, threads):
    """run's second half: the posterior per stage (linearized at the fit), the outputs."""
    from ddsim.cloth.errors import experiment_errors
    from ddsim.io import write_fit, write_posterior
    from ddsim.posterior import linearize
    curves, values = curves_from_fit(result)
    t_post = time.time()
    pc = cfg.get("posterior", {})
    n_samples = int(pc.get("samples", 4000))
    noise = {k: max(float(b.noise.get(k, 0.0)) for b in fitb) for k in ("position_m", "force_rel", "force_offset_N")}
    rng = np.random.default_rng(int(cfg.get("seed", 0)))
    chains, names, slices, ident, col, ratios = [], [], {}, {}, 0, {}
    for si, (stage, p) in enumerate(problems.items()):
        p.values = values
        log(f"linearizing the {stage} stage ({sum(e.n_frames for e in p.experiments)} tests)")
        frames, cords, shifted = linearize(p)
        nq = len(p.pack())
        sel = p.experiments
        centre = pc.get("centre", "noise_model")
        if centre not in CENTRES:
            raise ValueError(f"fit.posterior.centre: {centre!r} is not one of {', '.join(CENTRES)}")
        bias_b, refit, base = None, [], None
        if centre == "noise_model":
            q_ls = p.pack()
            frames, bias_b, refit = noise_model_refit(p, frames, noise)
            if refit:
                values = dict(p.values)
                moved = np.abs(p.pack() - q_ls)
                log(f"  {stage}: refitted under the noise model in {len(refit)} step(s): objective "
                    f"{refit[0]['cost_before']:.6g} -> {refit[-1]['cost_after']:.6g}, entries moved by up to "
                    f"{moved.max():.3f} (log)")
                # the grid term below is a Gauss-Newton step of the fit's objective, which is no
                # longer stationary here: it is taken from the gradient change on this grid
                if pc.get("discretization_check", True):
                    r_c, J_c = p.evaluate(p.pack(), True)
                    base = (J_c.T @ J_c, J_c.T @ r_c)
                next(x for x in result["stages"] if x["stage"] == stage)["noise_model_refit"] = {
                    "steps": refit, "max_move_log": float(moved.max())}
        q0 = p.pack()
        sig = residual_sigma(frames, len(sel))
        for e, sg in zip(sel, sig):
            ratios[e.name] = float(sg / max(e.noise.get("position_m", 0.0), 1e-12))
        linear = centre == "linear"
        post = gaussian_posterior(frames, len(sel), nq, noise["force_rel"], noise["force_offset_N"],
                                  p.extra(q0, True), sig, at_step=linear, bias=bias_b)
        if refit:
            # the centre's dependence on the noise model, a systematic term as the grid's: the two
            # estimates of a well-specified model differ by about the sd; model error that the
            # weighting moves (camel-ponte-roma: C_uu (0.18, 45 deg) by 4 sd) is uncertainty too
            shift = q0 - q_ls
            post["cov"][:nq, :nq] += np.outer(shift, shift)
            post["noise_model_log"] = shift
        skipped = None
        if pc.get("discretization_check", True):
            divs = {e.name: grid_divisions(e.type, result["divisions"], result["meta"]["bend_divisions"])
                    for e in sel}
            try:
                bias = discretization_shift(p, fitb, cfg, divs, threads=threads, base=base)
            except SolveError as err:
                # the check is a refinement of the posterior; the fit stands without it
                bias, skipped = None, f"skipped: the refined grid does not simulate ({err})"
                log(f"  {stage}: grid refinement check {skipped}")
            if bias is not None:
                post["cov"][:nq, :nq] += np.outer(bias, bias)
                post["discretization_log"] = bias
                log(f"  {stage}: grid refinement shifts the entries by up to {np.abs(bias).max():.3f} (log, extrapolated)")
            try:
                # (a refitted stage has cords: biaxial tests, never a jittered drape, so no base here)
                spread, _ = realization_spread(p, fitb, cfg, divs, int(pc.get("mesh_draws", 2)), threads=threads)
            except SolveError as err:
                spread = None
                log(f"  {stage}: mesh realization check skipped: another drape mesh does not simulate ({err})")
            if spread is not None:
                post["cov"][:nq, :nq] += spread
                post["mesh_sd_log"] = np.sqrt(np.diag(spread))
                log(f"  {stage}: the drape mesh's realization moves the entries by up to "
                    f"{post['mesh_sd_log'].max():.3f} (log, sd)")
        step = post["step"]
        sd_all = np.sqrt(np.diag(post["cov"])[:nq])
        lin_big = float(np.abs(step[:nq]).max())
        lin_nsd = float(np.max(np.abs(step[:nq]) / sd_all))
        if bias_b is not None:
            # the step left at a refitted centre is the one the refit takes (the prior and stability
            # rows exact): the plain linear step can cross the stability penalty (denim: 2.8 sd)
            q1, _, stalled = _model_minimum(post, p, q0, post["bias"], 0.0, *_bounds(p, q0, np.log(20.0)))
            left = q1 - q0
            if stalled:
                log(f"  {stage}: the step left found no decrease of the noise model's objective (stalled)")
        else:
            left, stalled = step[:nq], False
        big = float(np.abs(left).max())
        # Centre (posterior.centre): by default the fit refitted under this posterior's noise model
        # (above). The least-squares fit ("fit") takes the weights' tensions as exact, and the
        # linearized posterior's mean is one Gauss-Newton step of the noise model's objective from it
        # ("linear"): on the full protocol up to 0.3 in log on determined entries, and measured to move
        # them to the truth on the five tables (docs/cloth.md). The step left is reported (in sd units).
        nsd = float(np.max(np.abs(left) / sd_all))
        if nsd > 2:
            log(f"  {stage}: the noise model's minimum is {big:.2f} (log), {nsd:.1f} sd, from the centre")
        theta = np.concatenate([q0, np.zeros(post["ntot"] - nq), post["bias"]])
        if linear:
            theta = theta + step
        L = np.linalg.cholesky(post["cov"] + 1e-14 * np.eye(len(theta)))
        draws = theta + rng.standard_normal((n_samples, len(theta))) @ L.T
        # the chain's layout as ddsim.posterior's: (q, translations), log sigma per experiment, biases
        chain = np.hstack([draws[:, :post["ntot"]], np.tile(np.log(sig), (n_samples, 1)), draws[:, post["ntot"]:]])
        chains.append(chain)
        labels = entry_labels(curves, p.free)
        ent, dirs = identifiability(post, nq, labels, theta[:nq])
        for lab, i in zip(labels, range(nq)):
            ent[lab]["fit"] = float(np.exp(q0[i]))
            if "discretization_log" in post:
                ent[lab]["discretization_log"] = float(post["discretization_log"][i])
            if "mesh_sd_log" in post:
                ent[lab]["mesh_sd_log"] = float(post["mesh_sd_log"][i])
            if "noise_model_log" in post:
                ent[lab]["noise_model_log"] = float(post["noise_model_log"][i])
        nd = sum(e["determined"] for e in ent.values())
        infl = np.median([e["inflation"] for e in ent.values()])
        log(f"  {stage}: {nd} of {nq} entries determined to {DETERMINED_SD:.0%} (residual / noise "
            f"{', '.join(f'{r:.2f}' for r in sig / max(noise['position_m'], 1e-12))}; sandwich inflation {infl:.2f}, "
            f"mean step {big:.3f})")
        ident[stage] = {"entries": ent, "fisher_directions": dirs, "determined": nd, "of": nq,
                        "posterior_step_log": big, "posterior_step_sd": nsd, "centre": centre,
                        "linear_step_log": lin_big, "linear_step_sd": lin_nsd, "step_left_stalled": stalled,
                        "residual_sigma_m": {e.name: float(s) for e, s in zip(sel, sig)}}
        if skipped:
            ident[stage]["discretization_check"] = skipped
        i = 0
        for c in p.free:
            slices[c] = slice(col + i, col + i + curves[c].n)
            i += curves[c].n
        col += chain.shape[1]
        names += ([f"log_{lab}" for lab in labels] + [f"offset_{m}_{a}" for m in shifted for a in "xyz"]
                  + [f"log_sigma_{stage}_{e.name}" for e in sel]
                  + [f"bias_{sel[ei].name}_{k}_{c}" for ei, k, c in cords][:post["nb"]])
    result["parameters"] = parameters(curves, values)      # refitted under the noise model, if it moved
    chain = np.hstack(chains) if chains else np.zeros((1, 1))
    logp = np.zeros(len(chain))
    if not names:
        names = ["none"]
    result["reference"], bands = references(curves, values, chain, slices, exps, cache)
    errors = {}
    for e in exps:
        model = e.scene.model.with_curves(curves, values)
        err, _ = experiment_errors(e, model, cache)
        errors[e.name] = err
    result.update({"specimen": fitb[0].specimen["name"], "errors": errors, "noise": noise,
                   "identifiability": ident,
                   "posterior": {"method": "Gaussian posterior of the forward model linearized at the fit, with the "
                                           "smoothness prior and stability rows; residual-RMS noise per experiment and "
                                           "a cluster-robust (per test) sandwich covariance for model discrepancy",
                                 "blocks": "one per stage (membrane, bend)", "samples": int(len(chain)),
                                 "noise_ratio": ratios, "seconds": time.time() - t_post}})
    result["offsets_m"] = {e.name: e.offset.tolist() for e in exps if e.translation_invariant}
    plot_tables(os.path.join(plots_dir, "wang_table.png"), curves, values, ident)
    if bands:
        from ddsim import plots
        plots.stiffness_curves(os.path.join(plots_dir, "wang_stiffness.png"), "wang", bands)
    write_posterior(posterior_out, chain, names, logp)
    write_fit(out, result)
    log(f"done in {result['fit_seconds']:.1f} s fit + {time.time() - t_post:.1f} s posterior")
    return result


def references(curves, values, chain, slices, exps, cache):
    """Effective stiffness (probes) at half the 95th percentile of the strain reached, with 90% CI."""
    ref, bands = {}, {}
    types = {"stretch_warp": None, "stretch_weft": None, "shear": None, "bend_warp": "bend", "bend_weft": "bend"}
    for c in PROBES:
        sub = [e for e in exps if (e.type in BENDING_TYPES) == (types[c] == "bend")]
        if not sub:
            continue

        class _P:                                   # what strain_range reads
            experiments = sub
        _P.cache = cache
        smax = strain_range(_P, c)
        if smax <= 0:
            continue
        at = 0.5 * smax
        grid = np.linspace(0.05 * smax, 1.1 * smax, 12)

        def per_sample(rows):
            out = np.zeros(len(chain))
            for k in rows:
                out = out + (np.exp(chain[:, slices[k]]) @ rows[k] if k in slices else rows[k] @ values[k])
            return out
        rows_at = probe_rows(curves, c, at)
        ks = per_sample(rows_at)
        fit_v = float(sum(rows_at[k] @ values[k] for k in rows_at))
        units = "N m" if c.startswith("bend") else "N/m"
        measure = "Green strain" if c.startswith("stretch") else ("engineering shear strain" if c == "shear"
                                                                  else "curvature (1/m)")
        ref[c] = {"value": float(np.median(ks)), "fit": fit_v, "units": units, "at": at, "measure": measure,
                  "ci90": [float(np.percentile(ks, 5)), float(np.percentile(ks, 95))]}
        med, lo, hi, lsq = [], [], [], []
        for s in grid:
            rows = probe_rows(curves, c, s)
            v = per_sample(rows)
            med.append(np.median(v)), lo.append(np.percentile(v, 5)), hi.append(np.percentile(v, 95))
            lsq.append(sum(rows[k] @ values[k] for k in rows))
        bands[c] = {"strain": grid, "median": np.array(med), "lo": np.array(lo), "hi": np.array(hi),
                    "lsq": np.array(lsq), "units": units, "at": at, "measure": measure}
    return ref, bands


def plot_tables(path, curves, values, ident):
    """The fitted membrane table (rows: strain nodes, columns: angle) and bending curves, each entry
    annotated with its posterior relative width; grey where the data did not determine it."""
    from ddsim import plots
    plt = plots.plt
    fig, axes = plt.subplots(1, 5, figsize=(17, 3.2))
    ent = {**ident.get("membrane", {}).get("entries", {}), **ident.get("bend", {}).get("entries", {})}
    for ax, c in zip(axes[:4], W.COMPONENTS):
        g = curves[c]
        labels = entry_labels(curves, [c])
        v = np.asarray(values[c])
        J = len(g.angle)
        M = np.full((len(g.strain), J), np.nan)
        M[0, :] = v[0]
        M[1:] = v[1:].reshape(-1, J)
        im = ax.imshow(M, aspect="auto", cmap="viridis", origin="lower")
        fig.colorbar(im, ax=ax, label="t (N/m)")
        for i in range(len(g.strain)):
            for j in range(J):
                lab = labels[0] if i == 0 else labels[1 + (i - 1) * J + j]
                e = ent.get(lab)
                if e is None:
                    continue
                ax.text(j, i, f"±{100 * e['sd_log']:.0f}%", ha="center", va="center", fontsize=7,
                        color="w" if e["determined"] else "0.6")
        ax.set_xticks(range(J), [f"{np.degrees(a):g}" for a in g.angle], fontsize=7)
        ax.set_yticks(range(len(g.strain)), [f"{s:.3g}" for s in g.strain], fontsize=7)
        ax.set_xlabel("angle of eps_max (deg)", fontsize=8)
        ax.set_ylabel("eps_max (Green)", fontsize=8)
        ax.set_title(c, fontsize=9)
    ax = axes[4]
    for c in [k for k in curves if k.startswith("bend_")]:
        ax.plot(curves[c].knots, values[c], "o-", label=c)
    ax.set_xlabel("curvature (1/m)", fontsize=8)
    ax.set_ylabel("N m", fontsize=8)
    ax.legend(fontsize=7)
    ax.set_title("bending", fontsize=9)
    fig.suptitle("wang: fitted table (labels: posterior sd; white = determined to 10%)", fontsize=10)
    plots.save(fig, path)
