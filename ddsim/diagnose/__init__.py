"""Stage `diagnose`: what the simulation gets wrong, why, the extended model and its gain.

1. Fit the baseline (robust loss: Huber, samples it down-weights are reported; force-stream
   spikes are repaired and reported, never taken for a cause).
2. Residuals of the baseline on every experiment, against time, loading phase, strain and
   place on the specimen (plots).
3. For each candidate cause (ddsim.diagnose.candidates) not covered by the model: a score
   (Lagrange multiplier) statistic of its extension on the residuals; the candidates above the
   threshold are fitted and compared by held-out error, cross-validated over blocks of frames
   (cycles, overhangs) that the fit did not see, and by BIC. A cause is kept only when the
   held-out gain is significant against the noise; the loop repeats greedily.
4. Held-out error before and after (mm; N where cords measure force), with a bootstrap
   interval, and the fit cost of each extension.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ddsim.cloth.experiment import build_experiment
from ddsim.cloth.models import build_model
from ddsim.cloth import wang
from ddsim.diagnose import candidates as cand
from ddsim.diagnose import model as xmodel
from ddsim.diagnose.fitting import Data, Evaluation, evaluate, levenberg_marquardt, log, score_statistic
from ddsim.diagnose.model import (TRIAL_NEWTON_BUDGET, WANG_TABLE, Spec, baseline_spec, patch_field, scaled_model,
                                  sigma, streams_for)
from ddsim.solve import factorize

STAGES = (("stretch", ("stretch_warp", "stretch_weft"), ("stretch",)),
          ("shear", ("shear",), ("shear",)),
          ("bend", ("bend_warp", "bend_weft"), ("bend",)))
# the Wang baseline's: the uniaxial tests see C_uu, C_vv and (through the contraction) C_uv
TABLE_STAGES = (("stretch", ("C_uu", "C_uv", "C_vv"), ("stretch",)),
                ("shear", ("C_ss",), ("shear",)),
                ("bend", None, ("bend",)))             # None: every bend_<deg> curve

DEFAULTS = {
    "baseline": {"model": "stvk", "isotropic": True, "bending_isotropic": True, "table": {}},
    "divisions": 8, "frames_per_experiment": 0, "folds": 3, "alpha": 1e-3, "min_gain": 0.15, "z": 2.5,
    "max_findings": 3, "max_candidates": 3, "patch_radius_m": [0.02, 0.03], "patch_grid": 9,
    "max_iter": 10, "bootstrap": 400, "seed": 0,
}


def settings(cfg):
    out = dict(DEFAULTS)
    out.update({k: v for k, v in (cfg or {}).items() if k != "baseline"})
    out["baseline"] = {**DEFAULTS["baseline"], **(cfg or {}).get("baseline", {})}
    return out


# --- data ---------------------------------------------------------------------------------------

def frame_choice(n_frames, wanted):
    """`wanted` frames spread evenly over the experiment, first and last included. A fixed step
    (every 2nd of 15) keeps only 8 and misses every peak and one hold frame of the rate protocol:
    the load levels that tell stiffening from a linear curve and creep from friction."""
    if not wanted or wanted >= n_frames:
        return np.arange(n_frames)
    return np.unique(np.round(np.linspace(0, n_frames - 1, max(int(wanted), 2))).astype(int))


def take_frames(e, fids):
    """The experiment `e` restricted to its frames `fids` (indices into e's frames)."""
    from dataclasses import replace
    cords = {k: [(t[fids], d[fids]) for t, d in v] for k, v in e.cords.items()}
    return replace(e, frames=[e.frames[i] for i in fids], obs=e.obs[fids], weight=e.weight[fids],
                   time=e.time[fids], labels=[e.labels[i] for i in fids], cords=cords,
                   frame_ids=np.asarray(e.frame_ids)[fids])


def initial_spec(opts):
    """The baseline's Spec before fitting, from the `baseline` settings."""
    b = opts["baseline"]
    return baseline_spec(b["model"], b["isotropic"], b["bending_isotropic"], table=b.get("table"))


def prepare(bundles, opts):
    base = opts["baseline"]["model"]
    spec = initial_spec(opts)              # a table model is built on the baseline's grid
    curves, values = (spec.curves, spec.values) if base == "wang" else (None, None)
    repairs, exps, streams = [], [], {}
    for b in bundles:
        if b.experiment.get("role", "fit") != "fit":
            continue
        e = build_experiment(b, lambda mesh, warp: build_model(base, mesh, warp, curves, values), opts["divisions"], 1)
        e = take_frames(e, frame_choice(e.n_frames, opts["frames_per_experiment"]))
        exps.append(e)
        streams[e.name] = streams_for(e, b)
    return Data(exps, streams), repairs


def folds(data, k):
    """Fold of each frame: contiguous blocks (a stretch experiment's cycles, a bend's overhangs)."""
    out = {}
    for e in data.exps:
        n = e.n_frames
        out[e.name] = np.minimum((np.arange(n) * k) // max(n, 1), k - 1)
    return out


# --- fitting ------------------------------------------------------------------------------------

def _subset(data, types):
    return Data([e for e in data.exps if e.type in types], data.streams, data.cache)


def _indices(spec, curves):
    idx, i = [], 0
    for kind, key, n in spec.layout():
        if kind == "curve" and key in curves:
            idx += list(range(i, i + n))
        i += n
    return idx


def fit_baseline(data, spec, opts):
    """Stage by stage (stretch, shear, bending; notes ch. 5), each from a coarse scale search,
    then all parameters together, with the Huber loss. Strain-dependent tables: the stages on
    constant tables (fit_table)."""
    fine = spec
    if _strain_tables(spec):
        spec = xmodel.coarse_table(spec, 0.0)
    for stage, curves, types in (TABLE_STAGES if spec.base == "wang" else STAGES):
        sub = _subset(data, types)
        curves = [c for c in spec.curves if c.startswith("bend_")] if curves is None else curves
        free = [c for c in curves if c in spec.free_curves]
        if not sub.exps or not free:
            continue
        idx = _indices(spec, free)
        fixed = [i for i in range(len(spec.pack())) if i not in idx]
        q0 = spec.pack()
        best = (np.inf, 0.0)
        for f in (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0):
            q = q0.copy()
            q[idx] += np.log(f)
            sub.cache.clear()
            ev = evaluate(sub, spec.unpack(q), sub.masks(), jacobian=False)
            if ev is not None:
                best = min(best, (float(ev.r @ ev.r), np.log(f)))
        q0[idx] += best[1]
        sub.cache.clear()
        spec, cost, _, _, it = levenberg_marquardt(sub, spec.unpack(q0), sub.masks(), max_iter=opts["max_iter"],
                                                   fixed=fixed)
        log(f"baseline {stage}: cost {cost:.4g} after {it} iterations")
    if spec is not fine and _strain_tables(fine):
        spec = xmodel.refine_table(spec, fine)
    return refit(data, spec, data.masks(), opts)


def refit(data, spec, masks, opts, weights=None, robust=True):
    if _strain_tables(spec):
        return fit_table(data, spec, masks, opts, weights, robust)
    spec, cost, w, ev, it = levenberg_marquardt(data, spec, masks, weights=weights, max_iter=opts["max_iter"],
                                                robust=robust)
    return spec, cost, w, ev


def _strain_tables(spec):
    return spec.base == "wang" and len(spec.curves[wang.COMPONENTS[0]].strain) > 1


def fit_table(data, spec, masks, opts, weights=None, robust=True):
    """Coarse to fine for the Wang tables: fit constant tables (the secant entries at the strain
    reached, see coarse_table) with the spec's effects, then every entry from there. Straight from
    a strain-dependent table, the fit of an effect stays in the basin the table found without it:
    on hidden hysteresis the baseline's tables mimic the loop by stiffening (entry 0.01 N/m at zero
    strain, 270 at 0.18) and the friction fit from them ends at a cost 1.8x the one from constant
    tables (13,250 against 7,425, friction 1.2 N/m against 5.6)."""
    ev0 = evaluate(data, spec, masks, weights, jacobian=False)
    level = cand.strain_level(data, spec, ev0) if ev0 is not None else 0.0
    c, _, w, _, _ = levenberg_marquardt(data, xmodel.coarse_table(spec, level), masks, weights=weights,
                                        max_iter=opts["max_iter"], robust=robust)
    fine, cost, w, ev, _ = levenberg_marquardt(data, xmodel.refine_table(c, spec), masks, weights=w if robust else weights,
                                               max_iter=opts["max_iter"], robust=robust)
    return fine, cost, w, ev


# --- screening ----------------------------------------------------------------------------------

def patch_scan(data, spec, ev, weights, opts):
    """Score statistic of a stiffer/softer disc at each centre of a grid over the specimen and each
    radius: one Jacobian column per centre from the fitted frames (one factorization per frame)."""
    e0 = data.exps[0]
    lo, hi = e0.scene.model.mesh.uv.min(0), e0.scene.model.mesh.uv.max(0)
    g = int(opts["patch_grid"])
    cu, cv = np.meshgrid(np.linspace(lo[0], hi[0], g), np.linspace(lo[1], hi[1], g), indexing="ij")
    centres = np.column_stack([cu.ravel(), cv.ravel()])
    radii = [float(r) for r in np.atleast_1d(opts["patch_radius_m"])]
    blocks = []
    for e in data.exps:
        sim = ev.sims[e.name]
        W = np.where(e.weight > 0, e.weight, 0.0) / sigma(e) ** 2 * weights[e.name]
        m = scaled_model(e.scene.model, spec)
        for f, x in enumerate(sim.xs):
            bc = e.frames[f]
            from ddsim.diagnose.model import Extended, frame_bc
            st = data.streams[e.name]
            bcf = frame_bc(e, st, f, spec)
            lu = factorize(e.scene.reduced_hessian(x, bcf, Extended(m, spec)))
            if hasattr(m, "gradient_columns"):         # every disc's column from one stress evaluation
                G = m.gradient_columns(x, lambda uv: np.column_stack(
                    [patch_field(uv, c, r) for r in radii for c in centres]))
            else:
                G = np.column_stack([m.reweighted(lambda uv: patch_field(uv, c, r)).energy(x, hessian=False)[1]
                                     for r in radii for c in centres])
            C = -(e.scene.Bt @ G)
            dy = lu.solve(C)
            dx = np.asarray(e.scene.B @ dy).reshape(len(x), -1)
            dp = (e.S @ dx).reshape(e.S.shape[0], 3, -1)
            if e.proj is not None:
                dp = np.einsum("dk,pkq->pdq", e.proj[1], dp)
            sw = np.sqrt(W[f])[:, None, None]
            blocks.append((np.where((e.weight[f] > 0)[:, None, None], dp, 0.0) * sw).reshape(-1, dp.shape[-1]))
            del bc
    Jp = np.concatenate(blocks)
    Jb = ev.J
    Qb, _ = np.linalg.qr(Jb)
    P = Jp - Qb @ (Qb.T @ Jp)
    r = ev.r - Qb @ (Qb.T @ ev.r)
    s2 = float(r @ r) / max(len(r) - Jb.shape[1], 1)
    num = (P.T @ r) ** 2
    den = np.maximum(np.einsum("ij,ij->j", P, P), 1e-300)
    lm = num / den / s2
    k = int(np.argmax(lm))
    ri, ci = divmod(k, len(centres))
    return {"statistic": float(lm[k]), "center": centres[ci].tolist(), "radius": radii[ri], "n_tests": int(len(lm)),
            "map": lm.reshape(len(radii), g, g).tolist()}


def screen(data, spec, ev_cur, weights, opts, done, joint=True):
    """Score statistic, dof and p-value of every applicable candidate not yet in the model. With
    `joint`, the candidates that only add parameters are screened on one simulation of their union
    (candidates.union) instead of one each."""
    rows, exts, pending = [], {}, []
    covered = set(cand.covers(spec))
    for cause in cand.CAUSES:
        if cause in covered or cause in done:
            continue
        if cause == "heterogeneity":
            scan = patch_scan(data, spec, ev_cur, weights, opts)
            p = min(1.0, stats.chi2.sf(scan["statistic"], 1) * scan["n_tests"])     # Bonferroni over the scan
            ext = spec.copy(patch={"amp": 0.0, "center": np.asarray(scan["center"]), "radius": scan["radius"]})
            rows.append({"cause": cause, "statistic": scan["statistic"], "dof": 1, "p_value": float(p),
                         "center_m": scan["center"], "radius_m": scan["radius"]})
            exts[cause] = ext
            continue
        ext = cand.extend(cause, spec, data, ev_cur)
        if ext is not None:
            exts[cause] = ext
            pending.append(cause)
    cols = {}
    if joint and ev_cur.J is not None:
        union, added = cand.union(spec, {c: exts[c] for c in pending})
        if len(added) > 1:
            ev_u = evaluate(data, union, data.masks(), weights)
            if ev_u is not None and ev_u.J is not None:
                at, i = {}, 0
                for kind, key, n in union.layout():
                    at[(kind, key)] = range(i, i + n)
                    i += n
                for c, entries in added.items():
                    cols[c] = ev_u.J[:, [j for e in entries for j in at[e]]]
    for cause in pending:
        if cause in cols:
            ev = Evaluation(ev_cur.r, np.hstack([ev_cur.J, cols[cause]]), {}, {}, [])
        else:
            ev = evaluate(data, exts[cause], data.masks(), weights)
        lm, k = (score_statistic_sets(ev, ev_cur)[:2] if ev is not None and ev.J is not None else (0.0, 0))
        if k == 0:
            exts.pop(cause)
            continue
        rows.append({"cause": cause, "statistic": lm, "dof": k, "p_value": float(stats.chi2.sf(lm, k))})
    rows.sort(key=lambda r: r["p_value"] if r["p_value"] > 0 else -r["statistic"] / r["dof"])
    return rows, exts


def score_statistic_sets(ev_ext, ev_cur):
    """Score statistic of the extended model's extra directions beyond the current model's."""
    Jc, Je, r = ev_cur.J, ev_ext.J, ev_cur.r
    if Jc is None or Jc.shape[1] == 0:
        return score_statistic(ev_ext, list(range(Je.shape[1])), 0)
    Qc, _ = np.linalg.qr(Jc)
    Pe = Je - Qc @ (Qc.T @ Je)
    u, sv, _ = np.linalg.svd(Pe, full_matrices=False)
    keep = sv > 1e-6 * max(np.linalg.norm(Je, axis=0).max(), 1e-300)
    pr = r - Qc @ (Qc.T @ r)
    s2 = float(pr @ pr) / max(len(r) - Jc.shape[1], 1)
    proj = u[:, keep].T @ pr
    return float(proj @ proj) / max(s2, 1e-300), int(keep.sum()), s2


# --- cross-validation ---------------------------------------------------------------------------

def heldout(data, spec, opts, weights, fold_of, label):
    """Leave one block of frames out, for every block: the model refitted without it (one
    Gauss-Newton step from the full-data fit `spec` on the other blocks' rows, a linearized refit)
    and simulated to predict it. Returns per held-out frame the weighted whitened SSE, the raw
    errors (m) of the points the robust fit kept, and the time."""
    t0 = time.time()
    ev = evaluate(data, spec, data.masks(), weights, jacobian=True)
    if ev is None or ev.J is None:
        return None
    q = spec.pack()
    from ddsim.diagnose.fitting import _bounds
    lo, hi = _bounds(spec)
    fold_rows = np.array([fold_of[data.exps[i].name][f] for i, f in zip(ev.row_exp, ev.row_frame)])
    K = int(opts["folds"])
    per_frame, dists, forces = [], {}, {}
    for k in range(K):
        tr = fold_rows != k
        J, r = ev.J[tr], ev.r[tr]
        A = J.T @ J
        D = np.diag(np.maximum(np.diag(A), 1e-12 * max(np.max(np.diag(A), initial=0.0), 1e-30)))
        step = -np.linalg.solve(A + 1e-6 * D, J.T @ r)
        train = {n: fold_of[n] != k for n in fold_of}
        test = {n: fold_of[n] == k for n in fold_of}
        cost0 = float(r @ r)
        evt = None
        # the step must lower the training cost (one simulation gives the training residuals and the
        # held-out predictions); else halve it, and at last keep the full-data fit. A step that does
        # not simulate is given up like a Levenberg-Marquardt trial (TRIAL_NEWTON_BUDGET), and the
        # frames it did solve leave the start cache: from them the full-data fit itself failed once
        cache = dict(data.cache)
        for t in (1.0, 0.5, 0.25, 0.0):
            fitted = spec.unpack(np.clip(q + t * step, lo, hi))
            data.cache.clear()
            data.cache.update(cache)
            evt = evaluate(data, fitted, train, weights, jacobian=False, budget=TRIAL_NEWTON_BUDGET if t else None)
            if evt is not None and (t == 0.0 or float(evt.r @ evt.r) <= cost0):
                break
        if evt is None:
            log(f"  {label} fold {k}: the refitted model does not simulate")
            return None
        for e in data.exps:
            R = evt.per_exp[e.name]
            W = np.where(e.weight > 0, e.weight, 0.0) * weights[e.name]
            for f in np.flatnonzero(test[e.name]):
                z = np.nan_to_num(R[f]) / sigma(e) * np.sqrt(W[f])[:, None]
                C = swing_columns(data, fitted, evt, e, f)
                k = 0
                if C is not None:
                    C = (C * (np.sqrt(W[f])[:, None] / sigma(e))[..., None]).reshape(z.size, -1)
                    u, sv, _ = np.linalg.svd(C, full_matrices=False)
                    u = u[:, sv > 1e-9 * max(sv.max(initial=0.0), 1e-300)]
                    z = z.ravel() - u @ (u.T @ z.ravel())
                    k = u.shape[1]
                # (sse, its expectation from the noise alone: sum of weights x coordinates, less the
                # swing directions projected out)
                per_frame.append((e.name, int(f), float(np.sum(z ** 2)), float(np.sum(W[f]) * R.shape[-1] - k)))
                keep = W[f] >= 0.5
                d = np.linalg.norm(np.nan_to_num(R[f]), axis=-1)[keep & (e.weight[f] > 0)]
                dists.setdefault(e.name, []).append(d)
        for n, v in force_errors(data, fitted, evt, test).items():
            forces.setdefault(n, []).extend(v)
    return {"frames": per_frame, "dist": {n: np.concatenate(v) for n, v in dists.items()},
            "force": {n: np.asarray(v) for n, v in forces.items()}, "seconds": time.time() - t0}


def swing_columns(data, spec, ev, e, f):
    """(P, d, 2 per cord) response of the observed points to a unit force across each cord at frame
    f (linearized at the simulated state). A cord's direction is a measured input, off by a
    fraction of a degree per frame that the bundle does not state; out of its plane the sample
    hangs like a pendulum (stiffness ~ tension / length), so that error swings the whole sample
    (0.5 mm at the clip for 0.3 degrees on a 10 cm strip) and no cause explains it. The held-out
    error is taken orthogonal to these directions, frame by frame. None without force-driven clips."""
    from ddsim.diagnose.model import Extended, frame_bc
    sc = e.scene
    if not sc.translating or e.name not in ev.sims:
        return None
    st = data.streams[e.name]
    x = ev.sims[e.name].xs[f]
    bc = frame_bc(e, st, f, spec)
    lu = factorize(sc.reduced_hessian(x, bc, Extended(scaled_model(sc.model, spec), spec)))
    cols = []
    for k in sc.translating:
        F = np.asarray(bc.forces[k], float)
        if np.linalg.norm(F) <= 0 or k not in e.cords or (sc.frame is not None and k == sc.frame.loaded):
            continue                    # (a picture frame's loaded bar moves along its pin path only)
        u, _, _ = np.linalg.svd(np.eye(3) - np.outer(F, F) / (F @ F))
        dx = np.asarray(sc.B @ lu.solve(sc.force_columns(k) @ u[:, :2])).reshape(len(x), -1)
        dp = (e.S @ dx).reshape(e.S.shape[0], 3, -1)
        cols.append(np.einsum("dk,pkq->pdq", e.proj[1], dp) if e.proj is not None else dp)
    return np.concatenate(cols, -1) if cols else None


def force_errors(data, spec, ev, test):
    """Per held-out frame of an experiment with force-driven clips: the cord-force error (N) that
    puts the simulated clip where it was measured along the cord, dF = d.(t_sim - t_meas) / d.C.d,
    with C the clip's compliance from the frame's tangent stiffness (linearized; history terms
    left out of C)."""
    from ddsim.diagnose.model import Extended, frame_bc
    out = {}
    for e in data.exps:
        sc = e.scene
        if not sc.translating or e.name not in ev.sims:
            continue
        st = data.streams[e.name]
        base = scaled_model(sc.model, spec)
        for f in np.flatnonzero(test[e.name]):
            x = ev.sims[e.name].xs[f]
            bc = frame_bc(e, st, f, spec)
            y = sc.to_y(x, bc)
            lu = factorize(sc.reduced_hessian(x, bc, Extended(base, spec)))
            for j, k in enumerate(sc.translating):
                i0 = 3 * len(sc.free) + 3 * j
                F = np.asarray(bc.forces[k], float)
                if np.linalg.norm(F) <= 0:
                    continue
                d = F / np.linalg.norm(F)
                C = lu.solve(sc.force_columns(k))[i0:i0 + 3]
                dt = y[i0:i0 + 3] - np.asarray(bc.poses[k])[:3, 3]
                # along the cord only: across it the clip hangs like a pendulum (compliance ~ 1/0)
                out.setdefault(e.name, []).append(float(abs(d @ dt) / max(d @ C @ d, 1e-12)))
    return out


def _rms(dist, names):
    d = np.concatenate([dist[n] for n in names if n in dist] or [np.zeros(0)])
    return float(np.sqrt(np.mean(d ** 2))) if d.size else 0.0


def _excess_gain(a, b, noise):
    """1 - (model error after) / (model error before), model error = sqrt(SSE - noise expectation)."""
    ea, eb = float(np.sum(a - noise)), float(np.sum(b - noise))
    return float(1.0 - np.sqrt(max(eb, 0.0) / ea)) if ea > 0 else 0.0


def compare(before, after, opts, rng):
    """Held-out gain of `after` over `before` on the experiments whose held-out error it changes:
    the fraction of the model error (the held-out error beyond what the position noise alone
    gives) that it removes, with a bootstrap interval over frames; the plain RMS ratio beside it;
    the paired z of the per-frame improvement."""
    a = np.array([f[2] for f in before["frames"]])
    b = np.array([f[2] for f in after["frames"]])
    noise = np.array([f[3] for f in before["frames"]])
    d = a - b
    n = len(d)
    z = float(d.mean() / (d.std(ddof=1) / np.sqrt(n))) if n > 1 and d.std() > 0 else 0.0
    names = sorted({f[0] for f in before["frames"]})
    change = {m: abs(sum(x[2] for x in before["frames"] if x[0] == m) - sum(x[2] for x in after["frames"] if x[0] == m))
              for m in names}
    top = max(change.values(), default=0.0)
    affected = [m for m in names if change[m] >= 0.1 * top] if top > 0 else names
    sel = np.array([f[0] in affected for f in before["frames"]])
    rms_a, rms_b = _rms(before["dist"], affected), _rms(after["dist"], affected)
    all_a, all_b = _rms(before["dist"], names), _rms(after["dist"], names)
    gain = _excess_gain(a[sel], b[sel], noise[sel])
    idx = np.flatnonzero(sel)
    boots = [_excess_gain(a[i], b[i], noise[i]) for i in
             (rng.choice(idx, len(idx)) for _ in range(int(opts["bootstrap"])))] if len(idx) else []
    lo, hi = np.percentile(boots, [5, 95]) if boots else (gain, gain)
    frac = float(np.sum(a[sel]) / max(np.sum(noise[sel]), 1e-300))
    fa, fb = _rms(before.get("force", {}), affected), _rms(after.get("force", {}), affected)
    has_force = any(m in before.get("force", {}) for m in affected)
    return {"gain": gain, "z": z, "gain_ci90": [float(lo), float(hi)], "experiments": affected,
            "before_mm": rms_a * 1e3, "after_mm": rms_b * 1e3,
            "before_N": fa if has_force else None, "after_N": fb if has_force else None,
            "gain_rms": float(1.0 - rms_b / rms_a) if rms_a > 0 else 0.0,
            "before_over_noise": frac,
            "gain_all_experiments": float(1.0 - all_b / all_a) if all_a > 0 else 0.0,
            "before_all_mm": all_a * 1e3, "after_all_mm": all_b * 1e3,
            "per_experiment_mm": {m: [_rms(before["dist"], [m]) * 1e3, _rms(after["dist"], [m]) * 1e3] for m in names},
            "before_whitened_sse": float(a.sum()), "after_whitened_sse": float(b.sum()),
            "noise_whitened_sse": float(noise.sum())}


def bic(cost, n_obs, k):
    return float(n_obs * np.log(max(cost, 1e-300) / n_obs) + k * np.log(n_obs))


# --- the loop -----------------------------------------------------------------------------------

def run_round(ctx, spec, current_cv, done):
    """One round: screen every cause not in the model, fit the significant ones (best first, at most
    max_candidates) and compare them held out. Returns the screening rows, per tested cause
    (gain if kept else -inf, cause, fitted spec, its held-out result, row), and why the round
    screened nothing (None when it ran)."""
    data, opts, weights, fold_of, rng, n_obs = ctx
    ev_cur = evaluate(data, spec, data.masks(), weights)
    if ev_cur is None:
        why = ("the current model does not simulate every fitting frame from a cold start (a static solve "
               "failed to converge), so it cannot be screened; nothing further is named")
        log(f"screen: stopped: {why}")
        return [], [], why
    rows, exts = screen(data, spec, ev_cur, weights, opts, done)
    alpha = float(opts["alpha"])
    tested = [r for r in rows if r["p_value"] < alpha][: int(opts["max_candidates"])]
    log("screen: " + ", ".join(f"{r['cause']} {r['statistic']:.1f}/{r['dof']} (p={r['p_value']:.2g})" for r in rows))
    results = []
    for r in tested:
        res = test_candidate(ctx, spec, ev_cur, current_cv, exts[r["cause"]], r)
        if res is not None:
            results.append(res)
    return rows, results, None


def test_candidate(ctx, spec, ev_cur, current_cv, ext, r):
    """Fit the extension `ext` of `spec`, cross-validate it and decide whether the cause is kept
    (gain, z, BIC); the evidence goes into the screening row `r`."""
    data, opts, weights, fold_of, rng, n_obs = ctx
    cause, t0 = r["cause"], time.time()
    try:
        fitted, cost_ext, _, _ = refit(data, ext, data.masks(), opts, weights=weights, robust=False)
    except RuntimeError as err:
        log(f"  {cause}: fit failed ({err})")
        return None
    cv = heldout(data, fitted, opts, weights, fold_of, cause)
    if cv is None or current_cv is None:
        return None
    cmp = compare(current_cv, cv, opts, rng)
    cost_cur = float(ev_cur.r @ ev_cur.r)
    ev_bic = {"bic_before": bic(cost_cur, n_obs, len(spec.pack())),
              "bic_after": bic(cost_ext, n_obs, len(fitted.pack()))}
    ok = _kept(cmp, ev_bic, opts)
    r.update({"tested": True, "heldout": cmp, **ev_bic, "significant": bool(ok), "threshold_p": float(opts["alpha"]),
              "fit_seconds": time.time() - t0})
    log(f"  {cause}: held-out {cmp['before_mm']:.3f} -> {cmp['after_mm']:.3f} mm (gain {cmp['gain']:.1%} of the "
        f"model error, {cmp['gain_rms']:.1%} RMS, z {cmp['z']:.1f}), BIC {ev_bic['bic_before']:.1f} -> "
        f"{ev_bic['bic_after']:.1f}: {'kept' if ok else 'rejected'}")
    return (cmp["gain"] if ok else -np.inf, cause, fitted, cv, r)


def _kept(cmp, ev_bic, opts):
    return bool(cmp["gain"] >= float(opts["min_gain"]) and cmp["z"] >= float(opts["z"])
                and ev_bic["bic_after"] < ev_bic["bic_before"])


def look_ahead(ctx, spec, current_cv, done, good, results):
    """Greedy choice checked one step ahead, when a round keeps several causes of similar gain. Two
    effects at once make the greedy myopic: with the isotropic curve also wrong, a viscous loop fits
    a friction loop about as well (and the anisotropy alone gains little while the loop dominates
    the error). For each of the two best kept causes A, the next round is run on A's model; its
    best kept cause C makes the pair (A, C) a candidate if A in turn stays kept given C (A's gain
    over the model with C alone; else A only stood in for C). Of the pairs, the one with the
    largest held-out gain over the current model is taken (both become findings); with none, the
    best single cause.
    Returns ([((gain, cause, spec, cv, row), cv before)], note for the round, next round's rows)."""
    data, opts, weights, fold_of, rng, n_obs = ctx
    alone = {x[1]: x for x in results}
    best, note, extra = None, [], None
    for a in good[:2]:
        rows_a, res_a, _ = run_round(ctx, a[2], a[3], done | {a[1]})
        kept_a = sorted((x for x in res_a if np.isfinite(x[0])), key=lambda x: -x[0])
        if not kept_a:
            note.append({"first": a[1], "second": None})
            continue
        c = kept_a[0]
        c_alone = alone.get(c[1])
        if c_alone is None:                       # C was not fitted on its own this round: fit it now
            ev_cur = evaluate(data, spec, data.masks(), weights)
            if ev_cur is None:
                continue
            ext = cand.extend(c[1], spec, data, ev_cur) if c[1] != "heterogeneity" else \
                spec.copy(patch={**c[2].patch, "amp": 0.0})
            row = {"cause": c[1], "statistic": float("nan"), "dof": 0, "p_value": float("nan")}
            c_alone = test_candidate(ctx, spec, ev_cur, current_cv, ext, row) if ext is not None else None
        if c_alone is None:
            continue
        back = compare(c_alone[3], c[3], opts, rng)            # A given C
        pair = compare(current_cv, c[3], opts, rng)
        cost = [float(ev.r @ ev.r) for ev in (evaluate(data, m, data.masks(), weights, jacobian=False)
                                              for m in (c_alone[2], c[2]))]
        bics = {"bic_before": bic(cost[0], n_obs, len(c_alone[2].pack())),
                "bic_after": bic(cost[1], n_obs, len(c[2].pack()))}
        ok = _kept(back, bics, opts)
        note.append({"first": a[1], "second": c[1], "pair_gain": pair["gain"],
                     "first_given_second_gain": back["gain"], "first_given_second_z": back["z"], "accepted": ok})
        log(f"  look-ahead {a[1]} + {c[1]}: pair gain {pair['gain']:.1%}, {a[1]} given {c[1]} gain "
            f"{back['gain']:.1%} z {back['z']:.1f}: {'accepted' if ok else 'rejected'}")
        if ok and (best is None or pair["gain"] > best[0]):
            best = (pair["gain"], a, c, rows_a)
    if best is None:
        return [(good[0], current_cv)], note, None
    _, a, c, rows_a = best
    return [(a, current_cv), (c, a[3])], note, rows_a


@dataclass
class Finding:
    cause: str
    spec: Spec
    evidence: dict
    before: dict
    after: dict


def _baseline_options(b):
    if b["model"] == "wang":
        return {"table": {**WANG_TABLE, **(b.get("table") or {})}, "linear": False}
    return {"isotropic": b["isotropic"], "bending_isotropic": b["bending_isotropic"], "linear": True}


def diagnose(bundles, cfg=None, progress=True):
    """Run the diagnosis on measurement bundles; returns the diagnosis dict (docs/formats.md)."""
    opts = settings(cfg)
    t_start = time.time()
    data, repairs = prepare(bundles, opts)
    if not data.exps:
        raise ValueError("diagnose: no fitting experiment (role: fit) among the bundles")
    b = opts["baseline"]
    spec = initial_spec(opts)
    if all(e.type == "bend" for e in data.exps):
        # bend tests do not determine the membrane: fitted to them, its stiffness ran to the lower
        # bound (0.01 N/m), the sample stretched to twice its length and frame solves failed
        spec = spec.copy(held=tuple(cand.membrane_of(spec)))
        log(f"no membrane test: {', '.join(cand.membrane_of(spec))} held at the baseline's values")
    if spec.base == "wang" and "bend" not in {e.type for e in data.exps}:
        # bending entries no test sees: left free on stretch tests they ran to their bound (0)
        # (the shear entries are not held: the stretch tests' clamps shear the strip, C_ss matters)
        untested = [c for c in spec.curves if c.startswith("bend_")]
        if untested:
            spec = spec.copy(held=tuple(dict.fromkeys(spec.held + tuple(untested))))
            log(f"no test of {', '.join(untested)}: held at the baseline's values")
    baseline_covers = cand.covers(spec)
    log(f"baseline {b['model']} (covers: {', '.join(baseline_covers) or 'nothing'}) on "
        f"{', '.join(e.name for e in data.exps)}")
    t0 = time.time()
    spec, cost, weights, ev = fit_baseline(data, spec, opts)
    baseline_seconds = time.time() - t0
    baseline_spec_json = spec.to_json()
    baseline_ev = ev
    downweighted = []
    for e in data.exps:
        for f in np.flatnonzero(np.all(weights[e.name][:, e.weight.any(0)] == 0, axis=1) & e.weight.any(1)):
            repairs.append({"experiment": e.name, "frame": int(e.frame_ids[f]),
                            "reason": "every point far from the model: the frame's force reading is inconsistent "
                                      "with its geometry (glitch); excluded"})
        for f, p in zip(*np.nonzero((weights[e.name] < 0.5) & (e.weight > 0))):
            downweighted.append({"experiment": e.name, "frame": int(e.frame_ids[f]), "point": int(p),
                                 "weight": float(weights[e.name][f, p])})
    fold_of = folds(data, int(opts["folds"]))
    rng = np.random.default_rng(int(opts["seed"]))
    n_obs = len(ev.r)
    findings, rounds, done = [], [], set()
    current_cv = heldout(data, spec, opts, weights, fold_of, "baseline")
    if current_cv is None:
        raise RuntimeError(f"diagnose: the fitted baseline {b['model']} cannot be cross-validated: its refit on "
                           "part of the frames does not simulate every frame (a static solve failed; log above)")
    first_cv = current_cv
    ctx = (data, opts, weights, fold_of, rng, n_obs)
    while len(findings) < int(opts["max_findings"]):
        rows, results, stopped = run_round(ctx, spec, current_cv, done)
        rounds.append({"round": len(rounds) + 1, "candidates": rows, "alpha": float(opts["alpha"])})
        if stopped:
            rounds[-1]["stopped"] = stopped
        good = sorted((x for x in results if np.isfinite(x[0])), key=lambda x: -x[0])
        if not good:
            break
        picks = [(good[0], current_cv)]
        # look ahead only when the ranking of the two best is uncertain (the runner-up's 90% interval
        # reaches the best's gain): a clearly weaker runner-up is no stand-in, and a round costs minutes
        if (len(good) >= 2 and len(findings) + 2 <= int(opts["max_findings"])
                and good[1][4]["heldout"]["gain_ci90"][1] >= good[0][0]):
            picks, note, extra = look_ahead(ctx, spec, current_cv, done, good, results)
            rounds[-1]["look_ahead"] = note
            if extra is not None:
                rounds.append({"round": len(rounds) + 1, "candidates": extra, "alpha": float(opts["alpha"])})
        for (_, cause, fitted, cv, r), before in picks:
            findings.append(Finding(cause, fitted, r, before, cv))
            done.add(cause)
            spec, current_cv = fitted, cv
    final_ev = evaluate(data, spec, data.masks(), weights, jacobian=False) or baseline_ev
    out = {
        "specimen": bundles[0].specimen.get("name", ""),
        "baseline": {"model": b["model"], "options": _baseline_options(b),
                     "covers": baseline_covers, "parameters": baseline_spec_json, "fit_seconds": baseline_seconds},
        "experiments": [e.name for e in data.exps],
        "divisions": int(opts["divisions"]), "folds": int(opts["folds"]),
        "robust": {"loss": "huber", "threshold_sigma": 3.0, "downweighted": downweighted[:500],
                   "n_downweighted": len(downweighted), "force_repairs": repairs},
        "findings": [_finding_json(f, data) for f in findings],
        "result": "none" if not findings else [f.cause for f in findings],
        "rounds": rounds,
        "final_model": {"extends": [f.cause for f in findings], "parameters": spec.to_json()},
        "heldout_error_mm": {"baseline": _rms(first_cv["dist"], list(first_cv["dist"])) * 1e3,
                             "final": _rms(current_cv["dist"], list(current_cv["dist"])) * 1e3},
        "seconds": time.time() - t_start,
    }
    return out, {"data": data, "baseline_ev": baseline_ev, "final_ev": final_ev, "weights": weights,
                 "baseline_spec": baseline_spec_json, "spec": spec, "findings": findings}


def _finding_json(f: Finding, data):
    ev = f.evidence
    cmp = ev["heldout"]
    out = {"cause": f.cause,
           "evidence": {"statistic": ev["statistic"], "dof": ev["dof"], "p_value": ev["p_value"],
                        "threshold_p": ev["threshold_p"], "z": cmp["z"], "bic_before": ev["bic_before"],
                        "bic_after": ev["bic_after"], "heldout_whitened_sse_before": cmp["before_whitened_sse"],
                        "heldout_whitened_sse_after": cmp["after_whitened_sse"]},
           "extended_model": {"adds": cand.DESCRIPTIONS[f.cause], "parameters": f.spec.to_json()},
           "heldout_error_before": {"mm": cmp["before_mm"], "N": cmp["before_N"]},
           "heldout_error_after": {"mm": cmp["after_mm"], "N": cmp["after_N"]},
           "gain": cmp["gain"], "gain_ci90": cmp["gain_ci90"], "gain_rms": cmp["gain_rms"],
           "gain_experiments": cmp["experiments"], "fit_seconds": ev["fit_seconds"]}
    s = f.spec
    if f.cause == "heterogeneity":
        out["location"] = {"center_m": [float(c) for c in s.patch["center"]], "radius_m": float(s.patch["radius"]),
                           "stiffness_factor": 1.0 + float(s.patch["amp"])}
    if f.cause == "time_offset":
        out["offset"] = {"seconds": float(s.time_offset)}
    if f.cause == "force_sensor_offset":
        out["offset"] = {"newton": {k: float(v) for k, v in s.bias.items()}}
    return out


def run(bundle_paths, cfg, out_json, out_md, plots_dir, tet_path=None):
    """Stage entry: bundles in; diagnosis json, markdown and plots out (ddsim diagnose). Solid
    bundles (specimen kind solid) go to ddsim.diagnose.solid, on the tet mesh at `tet_path`."""
    from ddsim.diagnose.report import candidates_plot, markdown, residual_plots
    from ddsim.io import read_bundle
    from ddsim.io.diagnosis import write_diagnosis, write_text
    bundles = [read_bundle(p) for p in bundle_paths]
    kinds = {b.specimen.get("kind", "cloth") for b in bundles}
    if len(kinds) > 1:
        raise ValueError(f"diagnose: the bundles mix specimen kinds {sorted(kinds)} (specimen.kind)")
    if kinds == {"solid"}:
        from ddsim.diagnose import solid
        return solid.run(bundles, cfg, out_json, out_md, plots_dir, tet_path)
    doc, ctx = diagnose(bundles, cfg)
    plots = residual_plots(plots_dir, doc["specimen"], ctx) + candidates_plot(plots_dir, doc["specimen"], doc)
    doc["plots"] = plots
    write_diagnosis(out_json, doc)
    write_text(out_md, markdown(doc, plots))
    log(f"wrote {out_json}: {doc['result'] if doc['result'] == 'none' else ', '.join(doc['result'])} "
        f"in {doc['seconds']:.0f} s")
    return doc
