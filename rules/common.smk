# Helpers shared by rules/*.smk: which result files a specimen has.
from ddsim.config import models


def bundles(specimen, role=None):
    """The specimen's bundle folders; with `role`, those of experiments in that role."""
    return [
        f"results/{specimen}/measured/{e}"
        for e, spec in EXPERIMENTS[specimen].items()
        if role is None or spec["role"] == role
    ]


def fits(specimen):
    """The fits of every model of the specimen."""
    return [f"results/{specimen}/fit/{m}.json" for m in models(config, specimen)]
