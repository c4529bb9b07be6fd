"""Stage `report`: one HTML page over every specimen's fits, validation table and plots."""
from __future__ import annotations

import html
import os
from pathlib import Path

from ddsim.io.atomic import atomic_write_text


def _g(v, nd):
    """A number in %g form; other reference values (a solid fit's region names) as text."""
    return f"{v:.{nd}g}" if isinstance(v, (int, float)) else html.escape(str(v))


def _fmt(v, nd=2):
    return "—" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else html.escape(str(v)))


def diagnosis_section(path):
    """What the baseline gets wrong, the named causes, the extended model and the held-out gain."""
    from ddsim.io.diagnosis import read_diagnosis
    doc = read_diagnosis(path)
    b = doc["baseline"]
    out = [f"<h3>Diagnosis (baseline {html.escape(b['model'])}, covers: "
           f"{html.escape(', '.join(b['covers']) or 'nothing')})</h3>",
           f"<p>Held-out position error (cross-validated): baseline {doc['heldout_error_mm']['baseline']:.3f} mm, "
           f"final model {doc['heldout_error_mm']['final']:.3f} mm. "
           f"Robust fit: {doc['robust']['n_downweighted']} samples down-weighted, "
           f"{len(doc['robust'].get('force_repairs', []))} frames excluded as glitches.</p>"]
    if not doc["findings"]:
        out.append("<p><b>Result: none</b> (no candidate cause gives a significant held-out gain).</p>")
        return out + followup_section(doc.get("followup")) + followup_rounds_section(path)
    out.append("<table><tr><th>#</th><th>cause</th><th>score statistic (dof), p</th><th>held-out before (mm)</th>"
               "<th>after (mm)</th><th>gain (90% CI)</th><th>where / offset</th><th>extended model</th></tr>")
    for i, f in enumerate(doc["findings"], 1):
        ev, ci = f["evidence"], f.get("gain_ci90", [f["gain"]] * 2)
        where = ""
        if "location" in f:
            c = f["location"]["center_m"]
            where = f"({c[0] * 1e3:.1f}, {c[1] * 1e3:.1f}) mm, r {f['location']['radius_m'] * 1e3:.0f} mm"
        elif "offset" in f:
            where = html.escape(", ".join(f"{k} {v}" for k, v in f["offset"].items()))
        out.append(f"<tr><td>{i}</td><td><b>{html.escape(f['cause'])}</b></td><td>{ev['statistic']:.1f} ({ev['dof']}), "
                   f"{ev['p_value']:.2g}</td><td>{f['heldout_error_before']['mm']:.3f}</td>"
                   f"<td>{f['heldout_error_after']['mm']:.3f}</td><td>{f['gain']:.0%} ({ci[0]:.0%}..{ci[1]:.0%})</td>"
                   f"<td>{where}</td><td>{html.escape(f['extended_model']['adds'])}</td></tr>")
    out.append("</table>")
    return out + followup_section(doc.get("followup")) + followup_rounds_section(path)


def _heterogeneity(doc):
    """The localized cause's first held-out test in a solid diagnosis: (gain, z, BIC drop) or None."""
    for r in doc["rounds"]:
        for c in r["candidates"]:
            if c["cause"] == "heterogeneity" and c.get("heldout"):
                return c["heldout"]["gain"], c["heldout"]["z"], c["bic_before"] - c["bic_after"]
    return None


def followup_rounds_section(path):
    """The diagnoses before each round of follow-up pokes the DAG captured (followup/diagnosis_*.json)
    and the final one: what the added pokes changed."""
    from ddsim.io.diagnosis import read_diagnosis
    path = Path(path)
    rounds = sorted(path.parent.glob("followup/diagnosis_*.json"), key=lambda p: int(p.stem.split("_")[1]))
    if not rounds:
        return []
    out = ["<h4>Follow-up rounds</h4><p>Each round the virtual rig captured the pokes the previous diagnosis "
           "suggested, and the specimen was diagnosed again (docs/diagnose.md, Follow-up pokes).</p>"
           "<table><tr><th>diagnosis</th><th>fitting pokes</th><th>added</th><th>heterogeneity first tested: "
           "held-out gain, z, BIC drop</th><th>result</th><th>held-out error baseline / final (mm; N)</th></tr>"]
    seen = None
    for label, p in [(f"before round {int(q.stem.split('_')[1]) + 1}", q) for q in rounds] + [("final", path)]:
        doc = read_diagnosis(p)
        new = [] if seen is None else [e for e in doc["experiments"] if e not in seen]
        seen = list(doc["experiments"])
        h = _heterogeneity(doc)
        res = doc["result"] if isinstance(doc["result"], str) else ", ".join(doc["result"])
        mm, n = doc["heldout_error_mm"], doc.get("heldout_error_N", {})
        out.append(f"<tr><td>{label}</td><td>{len(doc['experiments'])}</td>"
                   f"<td>{html.escape(', '.join(new))}</td>"
                   f"<td>{'—' if h is None else f'{h[0]:.1%}, {h[1]:.1f}, {h[2]:.0f}'}</td><td><b>{html.escape(res)}</b></td>"
                   f"<td>{mm['baseline']:.3f} / {mm['final']:.3f}"
                   + (f"; {n['baseline']:.2f} / {n['final']:.2f}" if n else "") + "</td></tr>")
    out.append("</table>")
    return out


def followup_section(fu):
    """A solid diagnosis's follow-up pokes for a cause it could not confirm held out."""
    if not fu:
        return []
    out = [f"<p><b>Not confirmed: {html.escape(fu['cause'])}</b> (BIC {fu['bic_before']:.1f} -> {fu['bic_after']:.1f} "
           f"on all pokes, held-out gain {fu['heldout_gain']:.0%} against min_gain {fu['min_gain']:g}). "
           "Poke next (the sites that separate it from the current model the most; docs/diagnose.md, Follow-up pokes):</p>",
           "<table><tr><th>poke</th><th>site (mm)</th><th>disc (mm)</th><th>depths (mm)</th><th>separation</th></tr>"]
    for q in fu["pokes"]:
        out.append(f"<tr><td>{html.escape(q['name'])}</td><td>({q['site_m'][0] * 1e3:.0f}, {q['site_m'][1] * 1e3:.0f})</td>"
                   f"<td>{q['probe_diameter_m'] * 1e3:.0f}</td><td>{', '.join(f'{d * 1e3:g}' for d in q['depths_m'])}</td>"
                   f"<td>{q['separation']:.0f}</td></tr>")
    out.append("</table>")
    return out


def cross_model_section(cross):
    """Every model family on every kind of data: per cloth specimen (its protocol), each model's mean
    vertex error over its fitting / held-out experiments (validation.json meta.summary)."""
    models = sorted({m for _, _, s in cross for m in s})
    if not cross or "wang" not in models:
        return []
    out = ["<h2>Cross-model: mean vertex error, mm (fitting / held out)</h2><p>Miguel et al. 2012 "
           "(spring, soft_constraints, stvk) and Wang et al. 2011 (wang) on both protocols; see docs/cloth.md."
           "</p><table><tr><th>specimen</th><th>protocol</th>" + "".join(f"<th>{m}</th>" for m in models) + "</tr>"]
    for name, protocol, s in cross:
        out.append(f"<tr><td>{html.escape(name)}</td><td>{html.escape(protocol)}</td>" + "".join(
            f"<td>{_fmt(s[m]['fit_mm'])} / {_fmt(s[m]['held_out_mm'])}</td>" if m in s else "<td>—</td>"
            for m in models) + "</tr>")
    out.append("</table>")
    return out


def run(specimen_dirs, out):
    from ddsim.io import read_fit, read_validation
    outdir = Path(out).resolve().parent
    parts = ["<!doctype html><meta charset='utf-8'><title>ddsim report</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse}"
             "td,th{border:1px solid #ccc;padding:3px 8px;font-size:13px}img{max-width:100%;margin:4px}</style>",
             "<h1>ddsim report</h1>"]
    summary, cross = [], []
    for d in map(Path, specimen_dirs):
        v = read_validation(d / "validation.json")
        name = v["specimen"]
        if "summary" in v.get("meta", {}):
            cross.append((name, v["meta"].get("protocol", ""), v["meta"]["summary"]))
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
        summary.append((name, best, sum(held) / len(held) if held and None not in held else None))
        parts.append(f"<p>Best model on held-out experiments: <b>{html.escape(str(best))}</b></p>")
        parts.append("<h3>Fits</h3><table><tr><th>model</th><th>fit time (s)</th><th>stiffness at reference strain"
                     " (90% credible interval)</th></tr>")
        for m in models:
            f = d / "fit" / f"{m}.json"
            if not f.exists():
                continue
            fit = read_fit(f)
            refs = "<br>".join(f"{html.escape(k)}: {_g(r.get('value'), 4)} {html.escape(str(r.get('units', '')))}"
                               f" at {_g(r.get('at'), 3)}"
                               + (f" [{_g(r['ci90'][0], 4)}, {_g(r['ci90'][1], 4)}]" if r.get("ci90") else "")
                               for k, r in fit.get("reference", {}).items())
            parts.append(f"<tr><td>{m}</td><td>{fit['fit_seconds']:.1f}</td><td>{refs}</td></tr>")
        parts.append("</table>")
        if (d / "diagnosis.json").exists():
            parts += diagnosis_section(d / "diagnosis.json")
        pics = sorted((d / "plots").glob("*.png")) if (d / "plots").exists() else []
        parts.append("<h3>Plots</h3>" + "".join(
            f"<a href='{os.path.relpath(p, outdir)}'><img src='{os.path.relpath(p, outdir)}' width='380' "
            f"title='{html.escape(p.name)}'></a>" for p in pics))
    head = ["<h2>Summary: held-out error of the best model</h2><table><tr><th>specimen</th><th>best model</th>"
            "<th>mean held-out vertex error (mm)</th></tr>"]
    head += [f"<tr><td><a href='#{html.escape(n)}'>{html.escape(n)}</a></td><td>{_fmt(b)}</td><td>{_fmt(e)}</td></tr>"
             for n, b, e in summary]
    head.append("</table><p>Published errors of Wang et al. 2011 on real cloth: 0.89-3.24 mm.</p>")
    head += cross_model_section(cross)
    parts[3:3] = head
    atomic_write_text(out, "\n".join(parts))
