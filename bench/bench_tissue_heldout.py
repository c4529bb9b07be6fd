"""Held-out prediction of the data-driven tissue model against the linear baseline, by the RBF's
sample selection (`fit.tissue.min_resolution`; docs/tissue.md, Strain-space interpolation).

Runs the pipeline (Snakemake, two cores) on an example config up to the data-driven and linear fits
when --workdir has none, then, for each min_resolution, simulates with the data-driven model
  - every bundle with all fitting samples (fitting bundles in sample, validation bundles held out);
  - leave-one-poke-out: each fitting bundle with its own examples' samples removed from the RBF
    (the per-example fits do not depend on one another, so this is exact without refitting);
and prints mean marker error (mm) and force RMS (N) beside the linear baseline's on the same frames
(its fit used every fitting bundle, so on the left-out pokes it is in sample: a bar for the
data-driven model that is harder than a held-out one), and the time of one data-driven static
solve on the rig's frames (cold: each frame from its linear state, as `ddsim validate` does).

    .venv/bin/python bench/bench_tissue_heldout.py --config config/examples/face.yaml --workdir /tmp/face
        [--min-resolution 0 0.1 0.2 0.3] [--no-lopo]
"""
from __future__ import annotations

from ddsim.cli import one_blas_thread

one_blas_thread()

import argparse
import glob
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from ddsim.io import read_bundle, read_fit
from ddsim.io.results import read_fit_field
from ddsim.tissue import linear as lin, stage

REPO = Path(__file__).resolve().parent.parent


def run_pipeline(config, workdir, specimen):
    """The specimen's data-driven and linear fits through Snakemake (skipped when present)."""
    fits = [workdir / "results" / specimen / "fit" / f"{m}.json" for m in ("data_driven", "linear")]
    if all(f.exists() for f in fits):
        return
    workdir.mkdir(parents=True, exist_ok=True)
    shutil.copy(config, workdir / "config.yaml")
    exe = Path(sys.executable).with_name("snakemake")
    cmd = [str(exe), "-s", str(REPO / "Snakefile"), "-d", str(workdir), "--configfile", str(workdir / "config.yaml"),
           "--replace-workflow-config", "-c2", *[str(f.relative_to(workdir)) for f in fits]]
    print("running:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def resolution_at_fit(body, exps, fit, fld, q_ref, s):
    """lin.resolution of every example at its stored fit (for fits made before it was stored)."""
    n = body.mesh.n_elements
    A = lin.regularizer(body.L, fit["field"]["gamma"], fit["field"]["gamma_nu"], s["ridge"], n)
    byname = {e.name: e for e in exps}
    out = []
    for i, ex in enumerate(fit["field"]["examples"]):
        e = byname[ex["experiment"]]
        fr = next(f for f in e.frames if f.index == ex["frame"])
        q = np.concatenate([fld["log_E"][i], fld["logit_2nu"][i]])
        act = lin.forward(body, e, fr, *lin.params(q_ref, n)).active
        E, nu = lin.params(q, n)
        sol = lin.forward(body, e, fr, E, nu, active=act)
        out.append(lin.resolution(A, lin.jacobian(body, e, fr, sol, E, nu))[:n])
    return np.array(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=REPO / "config" / "examples" / "face.yaml")
    ap.add_argument("--workdir", type=Path, required=True)
    ap.add_argument("--specimen", default=None, help="default: the config's only solid specimen")
    ap.add_argument("--min-resolution", type=float, nargs="+", default=[0.0, 0.1, 0.2, 0.3])
    ap.add_argument("--no-lopo", action="store_true")
    a = ap.parse_args()
    import yaml
    cfg = yaml.safe_load(open(a.config))
    specimen = a.specimen or next(k for k, v in cfg["specimens"].items() if v.get("kind") == "solid")
    run_pipeline(a.config, a.workdir, specimen)
    root = a.workdir / "results" / specimen
    s = stage.settings(cfg.get("fit") or {})
    bundles = [read_bundle(p) for p in sorted(glob.glob(str(root / "measured" / "*")))]
    body = stage.load_body(root / "tet.vtu", bundles)
    exps = stage.build(bundles, body, s, frames="all")
    path = root / "fit" / "data_driven.json"
    fit = read_fit(path)
    lf = read_fit(root / "fit" / "linear.json")
    n = body.mesh.n_elements
    fld = read_fit_field(path, fit)
    q_ref = np.asarray(fit["field"].get("reference_q") or
                       lin.q_of(lf["parameters"]["E"]["values"][0], lf["parameters"]["nu"]["values"][0], 1), float)
    q_ref_full = np.concatenate([np.full(n, q_ref[0]), np.full(n, q_ref[1])])
    if "resolution" not in fld:
        t0 = time.time()
        fld["resolution"] = resolution_at_fit(body, exps, fit, fld, q_ref_full, s)
        print(f"resolution computed at the stored fits in {time.time() - t0:.1f} s", flush=True)
    H = fld["resolution"]
    print(f"{specimen}: {n} elements, {len(H)} examples; effective log E parameters per example "
          f"{np.round(H.sum(1), 1).tolist()}; largest element share per example {np.round(H.max(1), 3).tolist()}", flush=True)
    names = [ex["experiment"] for ex in fit["field"]["examples"]]
    lsim = stage.Simulator(lf, body, s)
    base = {e.name: stage.simulate_experiment(lsim, e)[0] for e in exps}

    def simulator(min_res, drop=None):
        keep = np.array([nm != drop for nm in names])
        sub = {k: v[keep] for k, v in fld.items()}
        doc = {**fit, "field": {**fit["field"], "min_resolution": min_res, "reference_q": list(q_ref),
                                "examples": [ex for ex, k in zip(fit["field"]["examples"], keep) if k]}}
        return stage.Simulator(doc, body, s, field=sub)

    print(f"{'min_resolution':>14} {'set':>10} {'pokes':>5} | {'dd mm':>7} {'dd N':>7} | {'linear mm':>9} {'linear N':>8} "
          f"| dd N per poke", flush=True)
    for mr in a.min_resolution:
        t0 = time.time()
        sim = simulator(mr)
        frame, times = sim.frame, []

        def timed(*args, **kw):
            t = time.perf_counter()
            out = frame(*args, **kw)
            times.append(time.perf_counter() - t)
            return out
        sim.frame = timed
        rows = {"in sample": [], "held out": [], "left out": []}
        unconverged = 0
        for e in exps:
            err, _ = stage.simulate_experiment(sim, e)
            rows["in sample" if e.role == "fit" else "held out"].append((e.name, err))
            if e.role == "fit" and not a.no_lopo:
                s2 = simulator(mr, drop=e.name)
                err2, _ = stage.simulate_experiment(s2, e)
                rows["left out"].append((e.name, err2))
                unconverged += len(s2.unconverged)
        unconverged += len(sim.unconverged)
        for key, rr in rows.items():
            if not rr:
                continue
            dd = np.array([[r["mean_vertex_error_mm"], r["force_rms_N"]] for _, r in rr], float)
            li = np.array([[base[nm]["mean_vertex_error_mm"], base[nm]["force_rms_N"]] for nm, _ in rr], float)
            rms = lambda x: float(np.sqrt(np.mean(x ** 2)))
            print(f"{mr:14g} {key:>10} {len(rr):5d} | {dd[:, 0].mean():7.4f} {rms(dd[:, 1]):7.3f} | {li[:, 0].mean():9.4f} "
                  f"{rms(li[:, 1]):8.3f} | {np.round(dd[:, 1], 2).tolist()}", flush=True)
        ms = np.array(times) * 1e3
        its = np.array(sim.newton_iterations)
        print(f"{mr:14g} data-driven frames not converged: {unconverged}; one static solve (every frame, each from "
              f"its linear state, incl. that linear solve): median {np.median(ms):.0f} ms, 90th percentile "
              f"{np.percentile(ms, 90):.0f} ms, max {ms.max():.0f} ms over {len(ms)} frames; Newton iterations median "
              f"{np.median(its):.0f}, 90th percentile {np.percentile(its, 90):.0f}, max {its.max()}; "
              f"{time.time() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
