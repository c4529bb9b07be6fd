"""`ddsim`: one subcommand per pipeline stage, files in and files out (rules call these)."""
from __future__ import annotations

import argparse
import json
import os
import sys


def _json_arg(text, what):
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise SystemExit(f"ddsim: {what}: not valid JSON ({err})")


def cmd_rig(a):
    from rig.virtual import capture
    spec = _json_arg(a.specimen_json, "--specimen-json")
    if a.experiment and spec.get("experiment", {}).get("name", a.experiment) != a.experiment:
        raise SystemExit(f"ddsim rig: --experiment {a.experiment} differs from the spec's experiment.name")
    capture(spec, a.out)


def cmd_followup(a):
    """Capture a diagnosis's follow-up pokes on the virtual rig: one bundle folder each under --out,
    with followup.json naming them (none when the diagnosis suggested none)."""
    from pathlib import Path
    from ddsim.diagnose.design import experiments
    from ddsim.io.atomic import atomic_dir, atomic_write_json
    from ddsim.io.diagnosis import read_diagnosis
    from rig.virtual import capture
    spec = _json_arg(a.specimen_json, "--specimen-json")
    if "world" not in spec:
        raise SystemExit("ddsim followup: --specimen-json has no world: block (follow-ups are captured on the virtual rig)")
    doc = read_diagnosis(a.diagnosis)
    exps = experiments(doc)
    print(f"ddsim followup: {a.diagnosis} suggests {len(exps)} pokes"
          + (f" for an unconfirmed {doc['followup']['cause']}" if exps else ""), flush=True)
    with atomic_dir(a.out) as tmp:       # a failed capture leaves no partial round behind
        for i, e in enumerate(exps):
            capture({**spec, "experiment": e}, Path(tmp) / e["name"])
            print(f"ddsim followup: captured {e['name']} ({i + 1}/{len(exps)}) at "
                  f"{[round(v * 1e3, 1) for v in e['site_m']]} mm, {e['probe_diameter_m'] * 1e3:.0f} mm disc", flush=True)
        atomic_write_json(Path(tmp) / "followup.json",
                          {"format": "ddsim.followup", "version": 1, "diagnosis": str(a.diagnosis),
                           "cause": (doc.get("followup") or {}).get("cause"), "experiments": exps})


def cmd_import(a):
    from ddsim.io import read_bundle, write_bundle
    write_bundle(a.out, read_bundle(a.src))   # validated on read, atomic on write


def _specimen_kind(bundles):
    """specimen.kind of the bundles (cloth or solid), read from their bundle.json."""
    from ddsim.io.bundle_io import load_json
    kinds = {load_json(os.path.join(b, "bundle.json"))["specimen"].get("kind", "cloth") for b in bundles}
    if len(kinds) != 1:
        raise ValueError(f"bundles of both kinds {sorted(kinds)}: {', '.join(bundles)} (specimen.kind)")
    return kinds.pop()


def cmd_fit(a):
    cfg = _json_arg(a.fit_config, "--fit-config") if a.fit_config else {}
    if _specimen_kind(a.bundles) == "solid":
        from ddsim.tissue.stage import run_fit
        run_fit(a.bundles, a.model, cfg, a.out, a.posterior, a.plots, a.tets)
        return
    if a.model == "wang":
        from ddsim.wang_fit import run
        run(a.bundles, a.model, cfg, a.out, a.posterior, a.plots, threads=a.threads)
    else:
        from ddsim.fit import run
        run(a.bundles, a.model, cfg, a.out, a.posterior, a.plots, threads=a.threads)


def cmd_validate(a):
    if _specimen_kind(a.bundles) == "solid":
        from ddsim.tissue.stage import run_validate
        cfg = _json_arg(a.fit_config, "--fit-config") if a.fit_config else {}
        run_validate(a.fits, a.bundles, a.out, a.plots, a.tets, cfg)
        return
    from ddsim.validate import run
    run(a.fits, a.bundles, a.out, a.plots)


def cmd_diagnose(a):
    from ddsim.diagnose import run
    cfg = _json_arg(a.config, "--config") if a.config else {}
    from ddsim.io import find_bundles
    bundles = list(a.bundles)
    for folder in a.followup_dir or []:          # rounds of follow-up pokes (ddsim followup)
        if not os.path.isdir(folder):
            raise SystemExit(f"ddsim diagnose: --followup-dir {folder}: not a folder")
        bundles += [str(b) for b in find_bundles(folder)]
    run(bundles, cfg, a.out, a.md, a.plots, tet_path=a.tets)


def cmd_tetrahedralize(a):
    from ddsim.tetrahedralize import run
    cfg = _json_arg(a.tet_config, "--tet-config") if a.tet_config else {}
    run(a.bundles, cfg, a.out, a.quality, a.plot)


def cmd_report(a):
    from ddsim.report import run
    run(a.specimen_dirs, a.out)


def parser():
    p = argparse.ArgumentParser(prog="ddsim", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("rig", help="virtual rig: simulate one experiment and write its measurement bundle")
    s.add_argument("--specimen-json", required=True, help="the specimen's config block with name and experiment (JSON)")
    s.add_argument("--experiment", help="experiment name (checked against the spec)")
    s.add_argument("--out", required=True, help="bundle folder to write")
    s.set_defaults(func=cmd_rig)

    s = sub.add_parser("import", help="validate a bundle of your own and copy it into results/")
    s.add_argument("--src", required=True)
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("fit", help="fit a cloth or solid model to the fitting bundles, with posterior and plots")
    s.add_argument("--model", required=True, choices=["spring", "soft_constraints", "stvk", "wang",
                                                      "data_driven", "linear", "neo_hookean"])
    s.add_argument("--fit-config", help="the config's fit: block as JSON (divisions, max_knots, posterior, seed ...)")
    s.add_argument("--out", required=True, help="fit json")
    s.add_argument("--posterior", required=True, help="posterior npz")
    s.add_argument("--tets", help="solid specimens: the tet mesh (results/{specimen}/tet.vtu)")
    s.add_argument("--plots", required=True, help="folder for the plots")
    s.add_argument("--threads", type=int, default=1, help="cloth: experiments simulated concurrently, in worker processes (default 1)")
    s.add_argument("bundles", nargs="+", help="bundle folders")
    s.set_defaults(func=cmd_fit)

    s = sub.add_parser("validate", help="errors of every fitted model on every experiment; table and plots")
    s.add_argument("--fits", nargs="+", required=True)
    s.add_argument("--tets", help="solid specimens: the tet mesh (results/{specimen}/tet.vtu)")
    s.add_argument("--fit-config", help="solid specimens: the config's fit: block as JSON (simulation settings)")
    s.add_argument("--out", required=True, help="validation json")
    s.add_argument("--plots", required=True)
    s.add_argument("bundles", nargs="+")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("diagnose", help="what the baseline model gets wrong, the cause, the extended model "
                                        "and its held-out gain (diagnosis json + markdown + plots)")
    s.add_argument("--config", help="the config's diagnose: block as JSON (baseline, divisions, folds, alpha ...)")
    s.add_argument("--out", required=True, help="diagnosis json")
    s.add_argument("--md", required=True, help="diagnosis markdown")
    s.add_argument("--plots", required=True, help="folder for the plots")
    s.add_argument("--tets", help="a solid specimen's tet mesh (results/{specimen}/tet.vtu); default: the bundles' own")
    s.add_argument("--followup-dir", action="append", help="a folder of follow-up poke bundles (ddsim followup); "
                   "repeat it for each round")
    s.add_argument("bundles", nargs="+", help="bundle folders (the fitting experiments are used)")
    s.set_defaults(func=cmd_diagnose)

    s = sub.add_parser("followup", help="virtual rig: capture the follow-up pokes a solid diagnosis suggests "
                                        "(a folder of bundles, docs/diagnose.md 'Follow-up pokes')")
    s.add_argument("--diagnosis", required=True, help="the diagnosis json whose followup block gives the pokes")
    s.add_argument("--specimen-json", required=True, help="the specimen's name, kind and world block (JSON)")
    s.add_argument("--out", required=True, help="folder to write: one bundle folder per poke and followup.json")
    s.set_defaults(func=cmd_followup)

    s = sub.add_parser("tetrahedralize", help="tet mesh (fTetWild) of a solid specimen's rest surface, "
                       "with a quality report and a plot")
    s.add_argument("--tet-config", help="the specimen's tetrahedralize: block as JSON (elements, tolerance_rel, epsilon_rel, seed)")
    s.add_argument("--out", required=True, help="tet mesh to write (.vtu)")
    s.add_argument("--quality", required=True, help="quality report json (dihedral angles, radius ratios, count)")
    s.add_argument("--plot", required=True, help="PNG of the mesh and its quality")
    s.add_argument("bundles", nargs="+", help="the specimen's bundle folders (they share one rest surface)")
    s.set_defaults(func=cmd_tetrahedralize)

    s = sub.add_parser("report", help="one HTML report over the specimens' results")
    s.add_argument("--out", required=True)
    s.add_argument("specimen_dirs", nargs="+")
    s.set_defaults(func=cmd_report)
    return p


# BLAS libraries' own thread counts; OMP_NUM_THREADS is left to the stages whose OpenMP code scales
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


def one_blas_thread():
    """One BLAS thread per ddsim process (DDSIM_BLAS_THREADS overrides), set before numpy loads.
    Snakemake exports OMP_NUM_THREADS = the rule's threads, which OpenBLAS takes; ddsim's dense
    work is many small matrices, where BLAS threads spin instead of helping (make run's pillow
    data-driven fit: 39 s with one thread, 120 s wall / 175 s CPU with two on a 2-core machine,
    725 s when it was loaded), and its parallelism is worker processes (`ddsim fit --threads`)."""
    if "numpy" in sys.modules:          # in-process callers (tests) keep what they have
        return
    n = os.environ.get("DDSIM_BLAS_THREADS", "1")
    for k in BLAS_THREAD_VARS:
        os.environ[k] = n


def main(argv=None):
    one_blas_thread()
    args = parser().parse_args(argv)
    try:
        args.func(args)
    except ValueError as err:          # format and config errors name the file and field
        if os.environ.get("DDSIM_TRACEBACK"):
            raise
        print(f"ddsim {args.command}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
