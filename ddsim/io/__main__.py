"""python -m ddsim.io validate [--kind bundle|fit|validation|posterior] PATH [PATH...]

Prints one line per PATH ("PATH: ok (...)" or the error naming file and field)
and exits with status 1 if any PATH fails.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .bundle_io import BUNDLE_JSON, FormatError, describe_bundle, find_bundles, read_bundle
from .results import read_fit, read_posterior, read_validation


def _bundle(path) -> str:
    return describe_bundle(read_bundle(path))


def _fit(path) -> str:
    doc = read_fit(path)
    return f"fit of model {doc['model']} to {doc['specimen']}, {len(doc['errors'])} experiments"


def _validation(path) -> str:
    doc = read_validation(path)
    return f"validation of {doc['specimen']}, {len(doc['rows'])} rows, best model {doc['best_model']}"


def _posterior(path) -> str:
    p = read_posterior(path)
    return f"posterior, {p['samples'].shape[0]} samples of {len(p['names'])} parameters"


CHECKS = {"bundle": _bundle, "fit": _fit, "validation": _validation, "posterior": _posterior}


def _expand(paths, kind):
    """A `measured:` folder (bundle subfolders, no bundle.json of its own) stands for its bundles."""
    for p in paths:
        if kind == "bundle" and Path(p).is_dir() and not (Path(p) / BUNDLE_JSON).exists() and find_bundles(p):
            yield from (str(b) for b in find_bundles(p))
        else:
            yield p


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ddsim.io", description="Validate ddsim files.")
    sub = parser.add_subparsers(dest="command", required=True)
    v = sub.add_parser("validate", help="validate bundles (folders) or results files")
    v.add_argument("--kind", choices=sorted(CHECKS), default="bundle")
    v.add_argument("paths", nargs="+", metavar="PATH")
    args = parser.parse_args(argv)
    failed = 0
    for path in _expand(args.paths, args.kind):
        try:
            print(f"{path}: ok ({CHECKS[args.kind](path)})")
        except FormatError as e:
            failed += 1
            print(e, file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
