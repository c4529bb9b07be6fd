# Helpers shared by rules/*.smk: which result files a specimen has.
import shlex

from ddsim.config import models


def bundles(specimen, role=None):
    """The specimen's bundle folders; with `role`, those of experiments in that role."""
    return [
        f"results/{specimen}/measured/{e}"
        for e, spec in EXPERIMENTS[specimen].items()
        if role is None or spec["role"] == role
    ]


SOLID_MODELS = ["data_driven", "linear", "neo_hookean"]


def is_solid(specimen):
    return config["specimens"][specimen].get("kind") == "solid"


def specimen_models(specimen):
    """The specimen's models; a solid without its own `models:` gets the solid ones."""
    if is_solid(specimen) and "models" not in config["specimens"][specimen]:
        return SOLID_MODELS
    return models(config, specimen)


def fits(specimen):
    """The fits of every model of the specimen."""
    return [f"results/{specimen}/fit/{m}.json" for m in specimen_models(specimen)]


def posteriors(specimen):
    """The posterior npz of every model (a solid data-driven fit keeps its per-element samples there)."""
    return [f"results/{specimen}/fit/{m}.posterior.npz" for m in specimen_models(specimen)]


def tet_mesh(specimen):
    """The tet mesh a solid specimen's fit and validation use (nothing for cloth)."""
    return [f"results/{specimen}/tet.vtu"] if is_solid(specimen) else []


def tets_arg(specimen):
    """The `--tets` option of `ddsim fit` / `ddsim validate` for a solid specimen."""
    return f"--tets results/{specimen}/tet.vtu" if is_solid(specimen) else ""


def followup_dirs(specimen, rounds):
    """The folders of follow-up pokes captured in rounds 1..rounds (rule followup)."""
    return [f"results/{specimen}/followup/round_{k}" for k in range(1, rounds + 1)]


def followup_args(dirs):
    """`ddsim diagnose --followup-dir` once per round."""
    return " ".join(f"--followup-dir {shlex.quote(str(d))}" for d in dirs)
