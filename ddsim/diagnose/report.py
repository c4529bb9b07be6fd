"""The diagnosis' plots (what the baseline gets wrong) and its markdown summary."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ddsim.diagnose.model import scaled_model  # noqa: E402


def _save(fig, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    tmp.replace(path)
    return path.name


def _frame_rms(R):
    d = np.linalg.norm(R, axis=-1)
    return np.sqrt(np.nanmean(d ** 2, axis=1)) * 1e3


def _strain(e, spec, xs):
    m = scaled_model(e.scene.model, spec)
    out = []
    for x in xs:
        s = [np.abs(t.measure(x, hessian=False)[0] - t.rest)[t.weight > 0] for t in m.membrane_terms()
             if t.curve in ("stretch_warp", "stretch_weft")]
        out.append(np.percentile(np.concatenate(s), 90) if s else 0.0)
    return np.asarray(out)


def residual_plots(plots_dir, specimen, ctx):
    """Per-frame residual RMS of the baseline and the final model against time, load (with the
    loading phase), strain and strain rate; the residual map over the specimen."""
    data, b_ev, f_ev = ctx["data"], ctx["baseline_ev"], ctx["final_ev"]
    names = []
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for e in data.exps:
        st = data.streams[e.name]
        rb, rf = _frame_rms(b_ev.per_exp[e.name]), _frame_rms(f_ev.per_exp[e.name])
        t = st.times
        axes[0, 0].plot(t, rb, "-o", ms=3, label=f"{e.name} baseline")
        axes[0, 0].plot(t, rf, "--", lw=1, label=f"{e.name} final")
        if st.cords:
            load = sum(np.interp(t, c[2], c[3]) for c in st.cords)
            phase = np.sign(np.gradient(load)) if len(load) > 1 else np.zeros_like(load)
            for ph, mk in ((1, "^"), (-1, "v"), (0, "o")):
                sel = phase == ph
                axes[0, 1].scatter(load[sel], rb[sel], marker=mk, s=18,
                                   label=f"{e.name} {'loading' if ph > 0 else 'unloading' if ph < 0 else 'hold'}")
        s = _strain(e, ctx["spec"], b_ev.sims[e.name].xs)
        axes[1, 0].scatter(s, rb, s=12, label=e.name)
        if len(t) > 1:
            rate = np.abs(np.gradient(s, t))
            axes[1, 1].scatter(rate, rb, s=12, label=e.name)
    axes[0, 0].set(xlabel="time (s)", ylabel="RMS position residual (mm)", title="residual over time")
    axes[0, 1].set(xlabel="cord tension (N)", ylabel="baseline residual (mm)",
                   title="against load: loading (^) / unloading (v)")
    axes[1, 0].set(xlabel="membrane strain (90th percentile)", ylabel="baseline residual (mm)", title="against strain")
    axes[1, 1].set(xlabel="strain rate (1/s)", ylabel="baseline residual (mm)", title="against strain rate")
    for a in axes.ravel():
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=6)
    fig.suptitle(f"{specimen}: what the baseline gets wrong")
    names.append(_save(fig, Path(plots_dir) / "diagnose_residuals.png"))

    # residual map: mean error per observed point at its place on the specimen, one row per kind of
    # test (a bend test's errors are of another size than a stretch's: each row has its own scale)
    groups = [(label, kinds) for label, kinds in (("stretch, shear", ("stretch", "shear")), ("bend", ("bend",)))
              if any(e.type in kinds for e in data.exps)] or [("stretch, shear", ("stretch", "shear"))]
    fig, axes = plt.subplots(len(groups), 2, figsize=(11, 5 * len(groups)), squeeze=False)
    spec = ctx["spec"]
    for row, (label, kinds) in zip(axes, groups):
        maps = []
        for ev in (b_ev, f_ev):
            pts, vals = [], []
            for e in data.exps:
                if e.type in kinds:
                    pts.append(e.S @ e.scene.model.mesh.uv)
                    d = np.linalg.norm(ev.per_exp[e.name], axis=-1)
                    seen = np.isfinite(d).sum(0)        # a point never observed (clipped) stays blank
                    vals.append(np.where(seen > 0, np.nansum(d, axis=0) / np.maximum(seen, 1), np.nan) * 1e3)
            maps.append((np.concatenate(pts), np.concatenate(vals)) if pts else None)
        top = max((np.nanmax(m[1]) for m in maps if m is not None), default=1.0)
        for ax, m, title in zip(row, maps, ("baseline", "final model")):
            if m is not None:
                sc = ax.scatter(m[0][:, 0] * 1e3, m[0][:, 1] * 1e3, c=m[1], s=14, cmap="viridis", vmin=0.0, vmax=top)
                fig.colorbar(sc, ax=ax, label="mean residual (mm)")
            if spec.patch is not None and title == "final model":
                c, r = np.asarray(spec.patch["center"]) * 1e3, spec.patch["radius"] * 1e3
                ax.add_patch(plt.Circle(c, r, fill=False, color="r", lw=2))
            ax.set(xlabel="u (mm)", ylabel="v (mm)", title=f"{title}: residual map ({label})", aspect="equal")
    names.append(_save(fig, Path(plots_dir) / "diagnose_residual_map.png"))

    # loading and unloading branches beside the simulated curves (stretch)
    st_exps = [e for e in data.exps if e.type == "stretch" and data.streams[e.name].cords]
    if st_exps:
        fig, axes = plt.subplots(1, len(st_exps), figsize=(5.5 * len(st_exps), 4.5), squeeze=False)
        for ax, e in zip(axes[0], st_exps):
            st = data.streams[e.name]
            load = sum(np.interp(st.times, c[2], c[3]) for c in st.cords)
            d = st.cords[0][4][0]
            obs = np.array([np.nanmean(o @ d) if o.shape[-1] == 3 else np.nan for o in e.obs])
            base = np.array([np.mean(p @ d) for p in b_ev.sims[e.name].pred])
            fin = np.array([np.mean(p @ d) for p in f_ev.sims[e.name].pred])
            ref = obs[0]
            phase = np.gradient(load) >= 0
            ax.plot((obs - ref) * 1e3, load, "k.", ms=4, label="measured")
            ax.plot(((obs - ref) * 1e3)[~phase], load[~phase], "o", mfc="none", color="k", ms=6, label="measured, unloading")
            ax.plot((base - ref) * 1e3, load, "-", color="tab:red", label="baseline")
            ax.plot((fin - ref) * 1e3, load, "--", color="tab:blue", label="final model")
            ax.set(xlabel="mean displacement along the pull (mm)", ylabel="tension (N)", title=e.name)
            ax.legend(fontsize=7)
        names.append(_save(fig, Path(plots_dir) / "diagnose_branches.png"))
    return names


def candidates_plot(plots_dir, specimen, doc):
    rounds = doc["rounds"]
    if not rounds:
        return []
    fig, axes = plt.subplots(1, len(rounds), figsize=(5 * len(rounds), 4), squeeze=False)
    for ax, rd in zip(axes[0], rounds):
        rows = rd["candidates"]
        names = [r["cause"] for r in rows]
        stat = [max(r["statistic"] / r["dof"], 1e-3) for r in rows]
        colors = ["tab:green" if r.get("significant") else ("tab:orange" if r.get("tested") else "tab:gray")
                  for r in rows]
        ax.barh(names, stat, color=colors)
        ax.set_xscale("log")
        ax.set(xlabel="score statistic / dof", title=f"round {rd['round']}: green kept, orange rejected")
    return [_save(fig, Path(plots_dir) / "diagnose_candidates.png")]


def markdown(doc, plots):
    b = doc["baseline"]
    lines = [f"# Diagnosis: {doc['specimen']}", "",
             f"Baseline: `{b['model']}` ({', '.join(f'{k}={v}' for k, v in b['options'].items())}); "
             f"covers: {', '.join(b['covers']) or 'nothing'}. Experiments: {', '.join(doc['experiments'])}.",
             f"Held-out position error (cross-validated over {doc['folds']} blocks of frames): baseline "
             f"{doc['heldout_error_mm']['baseline']:.3f} mm, final {doc['heldout_error_mm']['final']:.3f} mm.", ""]
    if not doc["findings"]:
        stop = next((rd["stopped"] for rd in doc["rounds"] if rd.get("stopped")), None)
        lines += ["**Result: none.** " + (f"Not screened: {stop}." if stop else
                                          "No candidate cause gives a significant held-out gain."), ""]
    else:
        lines += ["| # | cause | statistic (dof) | p | held-out before (mm) | after (mm) | gain (90% CI) | z | fit s | where |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for i, f in enumerate(doc["findings"], 1):
            ev = f["evidence"]
            where = ""
            if "location" in f:
                c = f["location"]["center_m"]
                where = f"centre ({c[0] * 1e3:.1f}, {c[1] * 1e3:.1f}) mm, r {f['location']['radius_m'] * 1e3:.0f} mm"
            if "offset" in f:
                where = ", ".join(f"{k}: {v}" for k, v in f["offset"].items())
            ci = f.get("gain_ci90", [f["gain"], f["gain"]])
            lines.append(f"| {i} | **{f['cause']}** | {ev['statistic']:.1f} ({ev['dof']}) | {ev['p_value']:.2g} | "
                         f"{f['heldout_error_before']['mm']:.3f} | {f['heldout_error_after']['mm']:.3f} | "
                         f"{f['gain']:.0%} ({ci[0]:.0%}..{ci[1]:.0%}) | {ev['z']:.1f} | {f['fit_seconds']:.0f} | {where} |")
        lines.append("")
        for f in doc["findings"]:
            lines.append(f"- **{f['cause']}**: the extended model adds {f['extended_model']['adds']}.")
        lines.append("")
    lines += ["## Candidates per round", ""]
    for rd in doc["rounds"]:
        lines.append(f"Round {rd['round']} (screen at p < {rd['alpha']:g}):")
        if rd.get("stopped"):
            lines.append(f"- screening stopped: {rd['stopped']}")
        for r in rd["candidates"]:
            extra = ""
            if r.get("tested"):
                h = r["heldout"]
                extra = (f"; held-out {h['before_mm']:.3f} -> {h['after_mm']:.3f} mm (gain {h['gain']:.0%}, z {h['z']:.1f}),"
                         f" {'kept' if r['significant'] else 'rejected'}")
            lines.append(f"- {r['cause']}: statistic {r['statistic']:.1f} ({r['dof']} dof), p {r['p_value']:.2g}{extra}")
        lines.append("")
    rb = doc["robust"]
    lines += ["## Robust fit", "",
              f"Huber loss at {rb['threshold_sigma']} sigma: {rb['n_downweighted']} samples down-weighted."]
    for r in rb.get("force_repairs", []):
        lines.append(f"- {r['experiment']} frame {r['frame']}: {r['reason']}")
    lines += ["", "## Plots", ""] + [f"![{p}](plots/{p})" for p in plots]
    return "\n".join(lines) + "\n"
