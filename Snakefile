# ddsim: measurements (the virtual rig's, or your own bundles) -> fitted material
# models with posteriors -> validation against held-out experiments -> one report.
# Run with `make run`; see README.md and docs/.
import os
import sys
from pathlib import Path

from snakemake.utils import min_version

from ddsim.config import NAME, diagnosed, experiments, load_config, one_of

min_version("9.0")


configfile: "config/config.yaml"


# Validated first, so a wrong key stops the run before any job. Relative paths
# in a config (measured: folders, truth: tables) are relative to the config
# file given on the command line, or to the default one.
config.update(
    load_config(
        config,
        base_dir=Path((workflow.overwrite_configfiles or ["config/config.yaml"])[-1]).parent,
    )
)

# Measured specimens' experiments and roles are read from their bundle folders
# once, here, because the fit's inputs depend on them.
EXPERIMENTS = {s: experiments(config, s) for s in config["specimens"]}
VIRTUAL = [s for s, spec in config["specimens"].items() if "world" in spec]
MEASURED = [s for s, spec in config["specimens"].items() if "measured" in spec]

# Jobs call the `ddsim` beside this snakemake (the .venv) even when the venv is
# not activated; under --sdm conda the rule's environment comes first on PATH.
os.environ.update(PATH=os.pathsep.join([os.path.dirname(sys.executable), os.environ.get("PATH", "")]))


wildcard_constraints:
    specimen=NAME,
    experiment=NAME,
    model=NAME,


include: "rules/common.smk"
include: "rules/rig.smk"
include: "rules/tetrahedralize.smk"
include: "rules/measured.smk"
include: "rules/fit.smk"
include: "rules/validate.smk"
include: "rules/diagnose.smk"
include: "rules/report.smk"


rule all:
    default_target: True
    input:
        "results/report.html",
        expand("results/{specimen}/validation.json", specimen=config["specimens"]),
        expand("results/{specimen}/diagnosis.json", specimen=diagnosed(config)),
