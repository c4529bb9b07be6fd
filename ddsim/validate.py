"""Stage `validate`: every fitted model on every experiment (fitting and held-out), the
validation table of the notes (mean vertex error, mm) and the comparison plots."""
from __future__ import annotations

import os
import sys

import numpy as np

from ddsim import plots
from ddsim.cloth.errors import experiment_errors
from ddsim.cloth.experiment import WANG_TYPES, build_experiment, fitting_grid
from ddsim.fit import model_from_fit
from ddsim.wang_fit import drape_jitter

COLORS = {"spring": "C1", "soft_constraints": "C2", "stvk": "C0", "wang": "C3"}


def log(msg):
    print(f"[validate] {msg}", file=sys.stderr, flush=True)


def fit_grid(fit, exp_type):
    """(divisions, conform_round) of the grid the fit used for this experiment type (its fitter's
    fitting_grid; the wang fitter conforms every grid to round clips): a held-out test on another
    grid would add that discretization's error to the model's."""
    div, conform = fitting_grid(exp_type, int(fit.get("divisions", 12)), fit.get("meta", {}).get("bend_divisions"))
    return div, conform or fit["model"] == "wang"


def summary(rows):
    """Per model: mean of the mean vertex errors (mm) over its fitting and its held-out experiments
    (None where a simulation failed or there is no such experiment): the cross-model table."""
    out = {}
    for m in dict.fromkeys(r["model"] for r in rows):
        cell = {}
        for key, held in (("fit_mm", False), ("held_out_mm", True)):
            v = [r["mean_vertex_error_mm"] for r in rows if r["model"] == m and r["held_out"] == held]
            cell[key] = float(np.mean(v)) if v and None not in v else None
        out[m] = cell
    return out


def run(fit_paths, bundle_paths, out, plots_dir):
    from ddsim.io import read_bundle, read_fit, write_validation
    fits = [read_fit(p) for p in fit_paths]
    bundles = [read_bundle(p) for p in bundle_paths]
    specimen = bundles[0].specimen["name"]
    rows, sims = [], {}
    for fit in fits:
        for b in bundles:
            div, conform = fit_grid(fit, b.experiment.get("type"))
            exp = build_experiment(b, lambda mesh, warp, fit=fit: model_from_fit(fit, mesh, warp), div,
                                   conform_round=conform, jitter_seed=drape_jitter(fit.get("meta", {}), b))
            log(f"{fit['model']} on {exp.name}")
            err, xs = experiment_errors(exp, exp.scene.model)
            rows.append({"model": fit["model"], "experiment": exp.name, "held_out": exp.role != "fit",
                         "fit_seconds": float(fit["fit_seconds"]), **{k: err[k] for k in
                         ("mean_vertex_error_mm", "max_vertex_error_mm", "force_rms_N")}})
            if "failed" in err:
                rows[-1]["failed"] = err["failed"]
            sims[(fit["model"], exp.name)] = (exp, xs)
    types = {b.experiment.get("type") for b in bundles}
    doc = {"specimen": specimen, "kind": bundles[0].specimen.get("kind", "cloth"), "rows": rows,
           "meta": {"protocol": "wang2011" if types & set(WANG_TYPES) else "miguel2012", "summary": summary(rows)}}
    write_validation(out, doc)
    _plots(plots_dir, specimen, bundles, fits, rows, sims)
    return doc


def _plots(plots_dir, specimen, bundles, fits, rows, sims):
    models = [f["model"] for f in fits]
    exps = [b.experiment["name"] for b in bundles]
    cell = {(r["model"], r["experiment"]): r for r in rows}
    table = []
    for e in exps:
        line = [e + (" (held out)" if cell[(models[0], e)]["held_out"] else "")]
        for m in models:
            v = cell[(m, e)]["mean_vertex_error_mm"]
            line.append("failed" if v is None else f"{v:.2f}")
        table.append(line)
    plots.table(os.path.join(plots_dir, "validation_table.png"), f"{specimen}: mean vertex error (mm)",
                ["experiment"] + models, table)
    for b in bundles:
        name, kind = b.experiment["name"], b.experiment.get("type")
        got = {m: sims[(m, name)] for m in models if sims[(m, name)][1] is not None}
        if not got:
            continue
        exp0 = next(iter(got.values()))[0]
        if kind == "stretch":
            _stretch_plot(plots_dir, specimen, name, got)
        elif kind == "shear":
            _shear_plot(plots_dir, specimen, name, got)
        elif kind == "bend":
            _bend_plot(plots_dir, specimen, name, got, b)
        if exp0.role != "fit" or kind == "corner_pull":
            _error_map(plots_dir, specimen, name, got, b)


def _axis(exp, k):
    a = np.array([bc.forces[k] for bc in exp.frames]).sum(0)
    return a / (np.linalg.norm(a) + 1e-30)


def _stretch_plot(plots_dir, specimen, name, got):
    exp = next(iter(got.values()))[0]
    k = exp.scene.driven[0]
    ax = _axis(exp, k)
    v = exp.scene.clips[k].vertices
    F = np.array([np.linalg.norm(bc.forces[k]) for bc in exp.frames])
    meas = np.array([np.asarray(bc.poses[k])[:3, 3] @ ax for bc in exp.frames]) * 1e3
    series = [{"label": "measured (loading and unloading)", "disp_mm": meas, "force_N": F, "style": "k.-"}]
    for m, (e, xs) in got.items():
        d = (xs[:, v].mean(1) - e.scene.rest_xyz[v].mean(0)) @ ax * 1e3
        series.append({"label": m, "disp_mm": d, "force_N": F, "style": "-", "color": COLORS.get(m)})
    plots.force_displacement(os.path.join(plots_dir, f"{name}.png"), f"{specimen} {name}", series)


def _shear_plot(plots_dir, specimen, name, got):
    exp = next(iter(got.values()))[0]
    if exp.scene.frame is not None:
        return _frame_plot(plots_dir, specimen, name, got)
    k = exp.scene.driven[0]
    rest = exp.scene.rest_xyz
    H = rest[:, 2].max() - rest[:, 2].min()
    v = exp.scene.clips[k].vertices
    horiz = np.array([1.0, 0.0, 0.0])
    torque = np.array([bc.forces[k] @ horiz for bc in exp.frames]) * H
    meas = np.array([np.asarray(bc.poses[k])[:3, 3] @ horiz for bc in exp.frames])
    series = [{"label": "measured", "angle_deg": np.degrees(np.arctan2(meas, H)), "torque_Nm": torque, "style": "k.-"}]
    for m, (e, xs) in got.items():
        d = (xs[:, v].mean(1) - rest[v].mean(0)) @ horiz
        series.append({"label": m, "angle_deg": np.degrees(np.arctan2(d, H)), "torque_Nm": torque,
                       "color": COLORS.get(m)})
    plots.shear_plot(os.path.join(plots_dir, f"{name}.png"), f"{specimen} {name}", series)


def _frame_plot(plots_dir, specimen, name, got):
    """Picture frame: the cords' torque on the frame (their generalized force on the shear angle,
    N m) against the shear angle, measured from the bar poses and simulated."""
    exp = next(iter(got.values()))[0]
    fr = exp.scene.frame
    meas = np.array([fr.angle_from_poses([bc.poses[k] for k in fr.bars]) for bc in exp.frames])
    torque = np.array([np.asarray(bc.forces[fr.loaded]) @ fr.pin_motion(t)[1][2] for bc, t in zip(exp.frames, meas)])
    series = [{"label": "measured", "angle_deg": np.degrees(meas), "torque_Nm": torque, "style": "k.-"}]
    for m, (e, xs) in got.items():
        th = np.array([fr.angle(x, e.scene.clips, e.scene.rest_xyz) for x in xs])
        series.append({"label": m, "angle_deg": np.degrees(th), "torque_Nm": torque, "color": COLORS.get(m)})
    plots.shear_plot(os.path.join(plots_dir, f"{name}.png"), f"{specimen} {name} (picture frame)", series)


def _bend_plot(plots_dir, specimen, name, got, b):
    exp = next(iter(got.values()))[0]
    across = 1 if b.experiment.get("direction", "warp") == "warp" else 0
    mid = 0.5 * (b.rest_uv[:, across].min() + b.rest_uv[:, across].max())
    sel = np.abs(b.rest_uv[:, across] - mid) < 0.06 * np.ptp(b.rest_uv[:, across])
    order = np.argsort(b.rest_uv[sel, 1 - across])
    series = [{"label": "measured", "style": "k.", "curves": []}]
    for f in range(exp.n_frames):
        o = exp.obs[f][sel][order]
        series[0]["curves"].append((o[:, 0] * 1e3, o[:, 2] * 1e3))
    for m, (e, xs) in got.items():
        s = {"label": m, "color": COLORS.get(m), "curves": []}
        for f, x in enumerate(xs):
            p = (e.S @ x)[sel][order]
            s["curves"].append((p[:, 0] * 1e3, p[:, 2] * 1e3))
        series.append(s)
    plots.profiles(os.path.join(plots_dir, f"{name}.png"), f"{specimen} {name}: side profiles", series)


def _error_map(plots_dir, specimen, name, got, b):
    from ddsim.cloth.errors import vertex_errors
    exp = next(iter(got.values()))[0]
    k = exp.scene.driven[0] if exp.scene.driven else None
    f = int(np.argmax([np.linalg.norm(bc.forces[k]) for bc in exp.frames])) if k is not None else exp.n_frames - 1
    err = {m: vertex_errors(e, xs)[f] * 1e3 for m, (e, xs) in got.items()}
    uv, tris = b.rest_uv, b.triangles
    if b.tracked is None:            # 2D markers (Wang protocol): the errors are per marker
        from scipy.spatial import Delaunay
        uv = np.asarray(b.markers.rest_uv)
        tris = Delaunay(uv).simplices
    plots.error_map(os.path.join(plots_dir, f"{name}_error_map.png"),
                    f"{specimen} {name}: {'marker' if b.tracked is None else 'vertex'} error at the largest load",
                    uv, tris, err)
