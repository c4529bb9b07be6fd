"""The pipeline configuration: loading, validation against config/schema.yaml, and
the facts the Snakefile derives from it (experiments, roles, models, rule parameters).

    cfg = load_config("config/config.yaml")          # paths relative to config/
    cfg = load_config(config, base_dir="config")     # from a Snakefile
"""
from __future__ import annotations

import copy
import json
import os
import re
from pathlib import Path

import yaml
from jsonschema.exceptions import ValidationError, best_match
from snakemake.exceptions import WorkflowError
from snakemake.utils import validate

# Absolute, so validation does not depend on the caller: snakemake.utils.validate
# resolves a relative schema against the calling Snakefile, or the cwd elsewhere.
SCHEMA = Path(__file__).resolve().parent.parent / "config" / "schema.yaml"

# The schema's name pattern (specimens, experiments, models), for wildcard constraints.
NAME = yaml.safe_load(SCHEMA.read_text())["$defs"]["name"]["pattern"].strip("^$")


class ConfigError(ValueError):
    """A config that does not fit the schema or the files it names; the message names the key."""


def validate_config(cfg: dict) -> dict:
    """Return a validated copy of `cfg` with the schema's defaults filled in.

    Raises ConfigError("config: <key.path>: <what is wrong>").
    """
    cfg = copy.deepcopy(cfg)
    try:
        validate(cfg, str(SCHEMA), set_default=True)
    except WorkflowError as err:
        # WorkflowError flattens its arguments to text; the original is its context
        cause = err.__context__
        if not isinstance(cause, ValidationError):
            raise
        raise ConfigError(_describe(cause)) from None
    # Defaults are filled with the schema's own objects, shared between specimens:
    # a JSON round trip gives every specimen its own.
    return json.loads(json.dumps(cfg))


def _describe(err: ValidationError) -> str:
    what = err.message
    if err.validator in ("oneOf", "anyOf"):
        # A branch whose type does not fit is not what the user meant; if one branch
        # is left, its own error says more than "not valid under any of the given schemas".
        def branch(e):
            return e.relative_schema_path[0]
        wrong_type = {branch(e) for e in err.context if e.validator == "type" and not e.relative_path}
        meant = {branch(e) for e in err.context} - wrong_type
        if len(meant) == 1:
            return _describe(best_match(e for e in err.context if branch(e) in meant))
        if all("description" in b for b in err.validator_value):
            what = "needs exactly one of: " + " | ".join(b["description"] for b in err.validator_value)
    path = ".".join(str(p) for p in err.absolute_path)
    return f"config: {path}: {what}" if path else f"config: {what}"


def load_config(path_or_dict: str | os.PathLike | dict, base_dir: str | os.PathLike | None = None) -> dict:
    """Read (if a path), validate and complete a config; the input is not modified.

    Relative `measured:` folders and `truth:` table paths become absolute against
    `base_dir`, which defaults to the config file's folder (the cwd for a dict).
    """
    if isinstance(path_or_dict, dict):
        cfg = path_or_dict
    else:
        path = Path(path_or_dict)
        cfg = yaml.safe_load(path.read_text()) or {}
        base_dir = path.parent if base_dir is None else base_dir
    cfg = validate_config(cfg)
    base = Path(base_dir if base_dir is not None else ".").resolve()
    for spec in cfg["specimens"].values():
        if "measured" in spec:
            spec["measured"] = str(base / spec["measured"])
        world = spec.get("world")
        if world and isinstance(world["truth"], str) and world["truth"].endswith(".json"):
            world["truth"] = str(base / world["truth"])
    for name in cfg["specimens"]:
        followup_rounds(cfg, name)       # checked here: it shapes the DAG
    return cfg


def experiments(cfg: dict, specimen: str) -> dict[str, dict]:
    """The experiments of `specimen`: name -> spec with at least `role` ("fit"|"validation").

    A virtual specimen takes its specs from `cloth_experiments`; a measured one has one
    bundle subfolder per experiment, whose `bundle.json` gives `experiment.role`
    (read here, at parse time, because the fit's inputs depend on it).
    """
    spec = cfg["specimens"][specimen]
    key = f"specimens.{specimen}"
    if "measured" in spec:
        found = _measured_experiments(Path(spec["measured"]), key)
        where = spec["measured"]
    else:
        where = catalog(cfg, specimen)
        found = cfg[where]
    chosen = spec.get("experiments", list(found))
    unknown = [e for e in chosen if e not in found]
    if unknown:
        raise ConfigError(f"config: {key}.experiments: {unknown} not in {where} (has {sorted(found)})")
    result = {e: found[e] for e in chosen}
    if not any(x["role"] == "fit" for x in result.values()):
        raise ConfigError(f"config: {key}: no experiment with role 'fit' among {sorted(result)}")
    return result


def _measured_experiments(folder: Path, key: str) -> dict[str, dict]:
    if not folder.is_dir():
        raise ConfigError(f"config: {key}.measured: {folder} is not a folder")
    found = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if not re.fullmatch(NAME, sub.name):
            raise ConfigError(f"{sub}: an experiment folder's name must match {NAME}")
        meta = sub / "bundle.json"
        try:
            experiment = json.loads(meta.read_text())["experiment"]
            role = experiment["role"]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ConfigError(f"{meta}: experiment.role: cannot read it ({err!r})") from None
        if role not in ("fit", "validation"):
            raise ConfigError(f"{meta}: experiment.role: {role!r} is not one of 'fit', 'validation'")
        found[sub.name] = {**experiment, "source": str(sub)}
    if not found:
        raise ConfigError(f"config: {key}.measured: {folder} holds no bundle subfolders")
    return found


def catalog(cfg: dict, specimen: str) -> str:
    """The experiment catalog of a virtual specimen: tissue_experiments for solids, wang_experiments
    for cloth with `protocol: wang2011` (Wang et al. 2011), else cloth_experiments."""
    spec = cfg["specimens"][specimen]
    if spec["kind"] == "solid":
        return "tissue_experiments"
    return "wang_experiments" if spec.get("protocol") == "wang2011" else "cloth_experiments"


def tet_config(cfg: dict, specimen: str) -> str:
    """The JSON given to `ddsim tetrahedralize --tet-config`: the specimen's tetrahedralize: block."""
    return json.dumps(cfg["specimens"][specimen].get("tetrahedralize", {}), sort_keys=True)


def models(cfg: dict, specimen: str) -> list[str]:
    """The models fitted to `specimen`: its own `models:` or the top-level list."""
    return cfg["specimens"][specimen].get("models", cfg["models"])


def rig_spec(cfg: dict, specimen: str, experiment: str) -> str:
    """The JSON given to `ddsim rig --specimen-json`: {name, kind, world, experiment: {name, ...}}.

    Sorted keys so that the string, which Snakemake tracks as a parameter, is stable.
    """
    spec = cfg["specimens"][specimen]
    where = catalog(cfg, specimen)
    exp = cfg[where].get(experiment)
    if exp is None:
        raise ConfigError(f"config: {where}: no experiment {experiment!r}")
    return json.dumps({"name": specimen, "kind": spec["kind"], "world": spec["world"],
                       "experiment": {"name": experiment, **exp}}, sort_keys=True)


def fit_config(cfg: dict) -> str:
    """The JSON given to `ddsim fit --fit-config`: the `fit:` block plus the top-level `seed`."""
    return json.dumps({**cfg["fit"], "seed": cfg["seed"]}, sort_keys=True)


def diagnosed(cfg: dict) -> list[str]:
    """Specimens with a `diagnose:` block: the diagnose stage runs on them."""
    return [s for s, spec in cfg["specimens"].items() if "diagnose" in spec]


def diagnose_config(cfg: dict, specimen: str) -> str:
    """The JSON given to `ddsim diagnose --config`: the top-level diagnose block, the specimen's
    overrides (baseline merged key by key) and the top-level seed."""
    top, own = dict(cfg.get("diagnose") or {}), dict(cfg["specimens"][specimen].get("diagnose") or {})
    base = {**top.get("baseline", {}), **own.get("baseline", {})}
    out = {"seed": cfg["seed"], **top, **own}
    if base:
        out["baseline"] = base
    return json.dumps(out, sort_keys=True)


def followup_rounds(cfg: dict, specimen: str) -> int:
    """Rounds of follow-up pokes the virtual rig captures for a diagnosed solid specimen
    (diagnose.solid.followup_rounds, the specimen's block over the top-level one; docs/diagnose.md)."""
    spec = cfg["specimens"][specimen]
    if "diagnose" not in spec:
        return 0
    own = (spec["diagnose"].get("solid") or {}).get("followup_rounds")
    top = ((cfg.get("diagnose") or {}).get("solid") or {}).get("followup_rounds", 0)
    if own is None and spec.get("kind") != "solid":
        return 0                         # cloth ignores the solid: sub-block
    n = int(top if own is None else own)
    if n and (spec.get("kind") != "solid" or "world" not in spec):
        where = f"specimens.{specimen}.diagnose" if own is not None else "diagnose"
        raise ConfigError(f"config: {where}.solid.followup_rounds: {n} rounds need a virtual solid specimen "
                          f"(kind: solid with a world: block), and {specimen} is not one; capture the "
                          f"follow-up pokes that diagnosis.md lists and add them to tissue_experiments")
    return n


def world_spec(cfg: dict, specimen: str) -> str:
    """The JSON given to `ddsim followup --specimen-json`: {name, kind, world} (sorted keys)."""
    spec = cfg["specimens"][specimen]
    return json.dumps({"name": specimen, "kind": spec["kind"], "world": spec["world"]}, sort_keys=True)


def one_of(names) -> str:
    """A wildcard constraint matching exactly `names` (and nothing when there are none)."""
    return "|".join(re.escape(n) for n in names) or "(?!)"
