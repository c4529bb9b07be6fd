"""Stage `fit --model wang`: the table entries of the Wang et al. 2011 model (ddsim.cloth.wang) from
any cloth specimen's bundles (Wang protocol: the 105 biaxial tests + bending drapes; or Miguel's),
with a linearized posterior and a report of which entries the data determine (notes ch. 5).

Two stages, as the data separate: the membrane table (C_uu, C_uv, C_vv, C_ss on the (eps_max, phi)
grid) from every non-bending experiment, then the bending curves (one per fold-line angle) from the
drapes. Per stage, IPOPT (ddsim.fit.optimize) over the log entries with the adjoint gradient and the
Gauss-Newton Hessian of ddsim.fit.Problem - exact, since the energy is linear in the entries - plus
two kinds of extra residual rows:
- a weak smoothness prior (notes ch. 4-5: gamma |L p|^2): neighbouring grid entries (in strain and
  in angle) differ by N(0, PRIOR_SD^2) in log, and every entry lies within N(log start, RIDGE_SD^2);
  it fills the entries no test reaches and makes the posterior proper;
- stability: the membrane tangent is linear in the table (wang.stability), and the smallest
  eigenvalue over tension states up to `stability_strain` is kept >= 0 by a penalty, so that the fit
  never returns a table whose energy has no stable equilibria.
The posterior (ddsim.posterior's linearized likelihood, tension noise marginalized, cord biases)
gets the same prior; each entry's posterior width against its prior width says how much the data
determined it, and the Fisher information's eigen-directions which combinations they determine.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from ddsim.cloth import wang as W
from ddsim.cloth.experiment import build_experiment
from ddsim.fit import Problem, _frame_step, optimize, scale_search, strain_range

PRIOR_SD = 0.7            # log: neighbouring entries differ by about a factor 2
RIDGE_SD = 3.0            # log: every entry within a factor 20 of the start (makes the prior proper)
STABILITY_WEIGHT = 10.0   # residual per N/m of negative tangent eigenvalue
DETERMINED_SD = 0.1       # log: an entry the data determine to about 10 %
BENDING_TYPES = ("bend", "drape")   # Miguel's table-edge bend, Wang's drape
PROBES = ("stretch_warp", "stretch_weft", "shear", "bend_warp", "bend_weft")


def log(msg):
    print(f"[fit wang] {msg}", file=sys.stderr, flush=True)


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
        return np.concatenate(rs), (np.vstack(Js) if jacobian else None)

    def evaluate(self, q, jacobian=True):
        r, J = super().evaluate(q, jacobian)
        re, Je = self.extra(q, jacobian)
        return np.concatenate([r, re]), (np.vstack([J, Je]) if jacobian else None)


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


def fit_wang(bundles, cfg, curves=None, progress=True):
    """Fit the wang table to the fitting bundles: (result dict, experiments, cache, problems)."""
    t0 = time.time()
    curves = dict(curves) if curves else W.default_curves()
    start = W.default_values(curves)
    values = {k: np.asarray(v, float) for k, v in start.items()}
    divisions = int(cfg.get("divisions", 10))
    factory = lambda mesh, warp: W.build_wang(mesh, warp, curves, values)  # noqa: E731
    exps = [build_experiment(b, factory, divisions, _frame_step(cfg, bundles)) for b in bundles
            if b.experiment.get("role", "fit") == "fit"]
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
                            states=states if stage == "membrane" else None)
            factor = scale_search(p)[0] if prev is None else 1.0
            # later levels start at the previous optimum: one box about it is enough (a coupling going
            # to its physical floor would otherwise re-centre the box again and again)
            q, cost, st = optimize(p, int(cfg.get("max_iter", 40)), recentre=3 if prev is None else 1,
                                   budget=int(cfg.get("budget", 40)))
            values = p.values
            if last:
                p.evaluate(p.pack(), jacobian=False)  # leave the cache at the fitted entries
            else:
                p.forget()                             # the subsampled frames are not needed again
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
             "divisions": divisions}, exps, cache, problems)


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

def _posterior_class():
    from ddsim.posterior import LinearPosterior

    class PriorPosterior(LinearPosterior):
        """ddsim.posterior's linearized likelihood times the Gaussian prior rows A q - b."""
        def __init__(self, frames, n_exp, q_fit, bounds, force_rel, offset_sd, A, b):
            super().__init__(frames, n_exp, q_fit, bounds, force_rel, offset_sd)
            self.A, self.b, self.na = A, b, A.shape[1]

        def __call__(self, theta):
            lp = super().__call__(theta)
            if not np.isfinite(lp):
                return lp
            r = self.A @ theta[:self.na] - self.b
            return lp - 0.5 * float(r @ r)

        def start(self, rng, nwalkers, sigma0):
            H = self.GG.sum(0) / np.mean(sigma0) ** 2
            H[:self.na, :self.na] += self.A.T @ self.A
            if self.nb:
                H[self.nq:, self.nq:] += np.eye(self.nb) / self.offset_sd ** 2
            sd = np.sqrt(np.clip(np.diag(np.linalg.pinv(H)), 1e-12, 1.0))
            centre = np.concatenate([self.q_fit, np.log(sigma0), np.zeros(self.nb)])
            scale = np.concatenate([sd[:self.nq], np.full(self.ne, 0.05), sd[self.nq:]])
            return centre + 0.5 * scale * rng.standard_normal((nwalkers, self.ndim))
    return PriorPosterior


def identifiability(frames, sigma, exp_of, A, nq, labels, samples_q):
    """Per entry: linearized posterior and prior sd (log), the share of prior variance the data removed,
    the sampled sd; and the Fisher information's eigen-directions (data only)."""
    F = np.zeros((nq, nq))
    for fr in frames:
        G = fr["G"][:, :nq] / sigma[exp_of[fr["exp"]]]
        F += G.T @ G
    P = A.T @ A
    post = np.linalg.inv(F + P)
    prior = np.linalg.inv(P)
    sd_post, sd_prior = np.sqrt(np.diag(post)), np.sqrt(np.diag(prior))
    sd_chain = samples_q.std(0)
    w, V = np.linalg.eigh(F)
    order = np.argsort(w)[::-1]
    dirs = []
    for k in order[:min(8, nq)]:
        v = V[:, k]
        top = np.argsort(np.abs(v))[::-1][:3]
        dirs.append({"eigenvalue": float(w[k]), "sd_log": float(1 / np.sqrt(max(w[k], 1e-300))),
                     "entries": {labels[i]: float(v[i]) for i in top}})
    entries = {}
    for i, lab in enumerate(labels):
        entries[lab] = {"sd_log_linear": float(sd_post[i]), "sd_log_prior": float(sd_prior[i]),
                        "data_share": float(1 - post[i, i] / prior[i, i]), "sd_log_samples": float(sd_chain[i]),
                        "determined": bool(sd_chain[i] <= DETERMINED_SD and sd_post[i] <= DETERMINED_SD)}
    return entries, dirs


def run(bundle_paths, model_name, cfg, out, posterior_out, plots_dir):
    """`ddsim fit --model wang`: fit, posterior, identifiability, fit json, posterior npz, plots."""
    from ddsim.cloth.errors import experiment_errors
    from ddsim.io import read_bundle, write_fit, write_posterior
    from ddsim.posterior import linearize, sample

    if model_name != "wang":
        raise ValueError(f"ddsim.wang_fit fits the wang model, not {model_name!r}")
    bundles = [read_bundle(p) for p in bundle_paths]
    fitb = [b for b in bundles if b.experiment.get("role", "fit") == "fit"]
    if not fitb:
        raise ValueError(f"no fitting experiment among {', '.join(map(str, bundle_paths))} (experiment.role 'fit')")
    result, exps, cache, problems = fit_wang(fitb, cfg)
    curves, values = curves_from_fit(result)
    t_post = time.time()
    pc = cfg.get("posterior", {})
    noise = {k: max(float(b.noise.get(k, 0.0)) for b in fitb) for k in ("position_m", "force_rel", "force_offset_N")}
    Post = _posterior_class()
    chains, logps, names, slices, ident, col, accs = [], [], [], {}, {}, 0, []
    for si, (stage, p) in enumerate(problems.items()):
        p.values = values
        frames, cords, shifted = linearize(p)
        nq = len(p.pack())
        A, b = p.prior
        q_fit = np.concatenate([p.pack(), np.zeros(3 * len(shifted))])
        from ddsim.fit import _bounds
        lb, ub = _bounds(p, p.pack(), np.log(20.0))
        lb = np.concatenate([lb, np.full(3 * len(shifted), -0.01)])
        ub = np.concatenate([ub, np.full(3 * len(shifted), 0.01)])
        sel = p.experiments
        sig0 = np.array([max(float(np.sqrt(np.mean(np.concatenate([fr["r"] for fr in frames if fr["exp"] == ei]) ** 2))), 1e-7)
                         for ei in range(len(sel))])
        post = Post(frames, len(sel), q_fit, (lb, ub), noise["force_rel"], noise["force_offset_N"], A, b)
        log(f"sampling the {stage} posterior ({post.ndim} parameters)")
        chain, lp, acc = sample(post, sig0, int(cfg.get("seed", 0)) + si, pc.get("walkers", 32),
                                pc.get("steps", 1200), pc.get("burn", 400))
        chains.append(chain)
        logps.append(lp)
        accs.append(acc)
        labels = entry_labels(curves, p.free)
        ent, dirs = identifiability(frames, sig0, list(range(len(sel))), A, nq, labels, chain[:, :nq])
        for lab, i in zip(labels, range(nq)):
            v = np.exp(chain[:, i])
            ent[lab].update({"value": float(np.median(v)), "fit": float(np.exp(q_fit[i])),
                             "ci90": [float(np.percentile(v, 5)), float(np.percentile(v, 95))]})
        nd = sum(e["determined"] for e in ent.values())
        log(f"  {stage}: {nd} of {nq} entries determined to {DETERMINED_SD:.0%} (acceptance {acc:.2f})")
        ident[stage] = {"entries": ent, "fisher_directions": dirs, "determined": nd, "of": nq}
        i = 0
        for c in p.free:
            slices[c] = slice(col + i, col + i + curves[c].n)
            i += curves[c].n
        col += chain.shape[1]
        names += ([f"log_{lab}" for lab in labels] + [f"offset_{m}_{a}" for m in shifted for a in "xyz"]
                  + [f"log_sigma_{stage}_{e.name}" for e in sel]
                  + [f"bias_{sel[ei].name}_{k}_{c}" for ei, k, c in cords][:post.nb])
    n = min(len(c) for c in chains) if chains else 0
    chain = np.hstack([c[:n] for c in chains]) if chains else np.zeros((1, 1))
    logp = np.sum([lp[:n] for lp in logps], axis=0) if chains else np.zeros(1)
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
                   "posterior": {"method": "emcee on the forward model linearized at the fit, with the smoothness prior",
                                 "blocks": "one per stage (membrane, bend)", "acceptance": float(np.mean(accs)) if accs else 0.0,
                                 "samples": int(len(chain)), "seconds": time.time() - t_post}})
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
                ax.text(j, i, f"±{100 * e['sd_log_samples']:.0f}%", ha="center", va="center", fontsize=7,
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
