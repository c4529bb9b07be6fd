"""Stage `report`: one HTML page over every specimen's fits, validation table and plots."""
from __future__ import annotations

import html
import os
from pathlib import Path

from ddsim.io.atomic import atomic_write_text


def _fmt(v, nd=2):
    return "—" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else html.escape(str(v)))


def run(specimen_dirs, out):
    from ddsim.io import read_fit, read_validation
    outdir = Path(out).resolve().parent
    parts = ["<!doctype html><meta charset='utf-8'><title>ddsim report</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}img{max-width:100%;margin:4px}</style>",
             "<h1>ddsim report</h1>"]
    summary = []
    for d in map(Path, specimen_dirs):
        v = read_validation(d / "validation.json")
        name = v["specimen"]
        parts.append(f"<h2 id='{html.escape(name)}'>{html.escape(name)}</h2>")
        models = sorted({r["model"] for r in v["rows"]})
        exps = list(dict.fromkeys(r["experiment"] for r in v["rows"]))
        cell = {(r["model"], r["experiment"]): r for r in v["rows"]}
        parts.append("<h3>Validation: mean (max) vertex error, mm; force RMS, N</h3><table><tr><th>experiment</th>"
                     + "".join(f"<th>{m}</th>" for m in models) + "</tr>")
        for e in exps:
            ho = cell[(models[0], e)]["held_out"]
            parts.append(f"<tr><td>{html.escape(e)}{' <b>(held out)</b>' if ho else ''}</td>" + "".join(
                f"<td>{_fmt(cell[(m, e)]['mean_vertex_error_mm'])} ({_fmt(cell[(m, e)]['max_vertex_error_mm'])})"
                f"; {_fmt(cell[(m, e)]['force_rms_N'], 3)}</td>" for m in models) + "</tr>")
        parts.append("</table>")
        best = v.get("best_model")
        held = [cell[(best, e)]["mean_vertex_error_mm"] for e in exps if best and cell[(best, e)]["held_out"]]
        summary.append((name, best, sum(held) / len(held) if held else None))
        parts.append(f"<p>Best model on held-out experiments: <b>{html.escape(str(best))}</b></p>")
        parts.append("<h3>Fits</h3><table><tr><th>model</th><th>fit time (s)</th><th>stiffness at reference strain"
                     " (90% credible interval)</th></tr>")
        for m in models:
            f = d / "fit" / f"{m}.json"
            if not f.exists():
                continue
            fit = read_fit(f)
            refs = "<br>".join(f"{html.escape(k)}: {r['value']:.4g} {html.escape(r['units'])} at {r['at']:.3g}"
                               + (f" [{r['ci90'][0]:.4g}, {r['ci90'][1]:.4g}]" if r.get("ci90") else "")
                               for k, r in fit.get("reference", {}).items())
            parts.append(f"<tr><td>{m}</td><td>{fit['fit_seconds']:.1f}</td><td>{refs}</td></tr>")
        parts.append("</table>")
        pics = sorted((d / "plots").glob("*.png")) if (d / "plots").exists() else []
        parts.append("<h3>Plots</h3>" + "".join(
            f"<a href='{os.path.relpath(p, outdir)}'><img src='{os.path.relpath(p, outdir)}' width='380' "
            f"title='{html.escape(p.name)}'></a>" for p in pics))
    head = ["<h2>Summary: held-out error of the best model</h2><table><tr><th>specimen</th><th>best model</th>"
            "<th>mean held-out vertex error (mm)</th></tr>"]
    head += [f"<tr><td><a href='#{html.escape(n)}'>{html.escape(n)}</a></td><td>{_fmt(b)}</td><td>{_fmt(e)}</td></tr>"
             for n, b, e in summary]
    head.append("</table><p>Published errors of Wang et al. 2011 on real cloth: 0.89-3.24 mm.</p>")
    parts[3:3] = head
    atomic_write_text(out, "\n".join(parts))
