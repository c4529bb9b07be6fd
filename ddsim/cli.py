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


def cmd_import(a):
    from ddsim.io import read_bundle, write_bundle
    write_bundle(a.out, read_bundle(a.src))   # validated on read, atomic on write


def cmd_fit(a):
    from ddsim.fit import run
    cfg = _json_arg(a.fit_config, "--fit-config") if a.fit_config else {}
    run(a.bundles, a.model, cfg, a.out, a.posterior, a.plots)


def cmd_validate(a):
    from ddsim.validate import run
    run(a.fits, a.bundles, a.out, a.plots)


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

    s = sub.add_parser("fit", help="fit a cloth model to the fitting bundles, with posterior and plots")
    s.add_argument("--model", required=True, choices=["spring", "soft_constraints", "stvk"])
    s.add_argument("--fit-config", help="the config's fit: block as JSON (divisions, max_knots, posterior, seed ...)")
    s.add_argument("--out", required=True, help="fit json")
    s.add_argument("--posterior", required=True, help="posterior npz")
    s.add_argument("--plots", required=True, help="folder for the plots")
    s.add_argument("bundles", nargs="+", help="bundle folders")
    s.set_defaults(func=cmd_fit)

    s = sub.add_parser("validate", help="errors of every fitted model on every experiment; table and plots")
    s.add_argument("--fits", nargs="+", required=True)
    s.add_argument("--out", required=True, help="validation json")
    s.add_argument("--plots", required=True)
    s.add_argument("bundles", nargs="+")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("report", help="one HTML report over the specimens' results")
    s.add_argument("--out", required=True)
    s.add_argument("specimen_dirs", nargs="+")
    s.set_defaults(func=cmd_report)
    return p


def main(argv=None):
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
