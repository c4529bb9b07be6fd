"""Shared test specimens and helpers."""
import subprocess
import sys
from pathlib import Path

from ddsim.cli import one_blas_thread

one_blas_thread()       # as every `ddsim` process does; the tests call stages in-process too

import numpy as np  # noqa: E402  (after the BLAS thread count)
import pytest  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def run_snakemake(workdir, *targets, timeout=1800, first=()):
    """The pipeline on `workdir`/config.yaml (replacing the embedded config), two cores, as a user runs it;
    the targets `first` (the longest jobs) are scheduled first, so the short ones fill the other core."""
    exe = Path(sys.executable).with_name("snakemake")
    cmd = [str(exe), "-s", str(REPO / "Snakefile"), "-d", str(workdir), "--configfile", str(workdir / "config.yaml"),
           "--replace-workflow-config", *(["--prioritize", *first] if first else []), "-c2", *targets]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _box_pokes(depths):
    """A 60 x 60 x 30 mm box (5 x 5 x 3 cells) on a fixed plane, 25 markers on its top, one 12 mm
    disc poke per depth (m) at two sites: the tissue tests' small specimen (body, experiment)."""
    from ddsim.io.bundle import Support
    from ddsim.tissue import bc, fem, scene
    X, T = fem.box_mesh((0.06, 0.06, 0.03), (5, 5, 3))
    body = scene.body(X, T)
    g = np.linspace(0.008, 0.052, 5)
    mr = np.array([[x, y, 0.03] for x in g for y in g])
    base = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="fixed")], 1e-6)
    frames = []
    for i, ((cx, cy), d) in enumerate(zip([(0.03, 0.03), (0.022, 0.035)], depths)):
        disc = bc.Disc(np.array([cx, cy, 0.03 - d]), np.array([0, 0, -1.0]), 0.012)
        frames.append(scene.Frame(i, [disc], [disc.candidates(X, body.normals, body.boundary)], np.array([1.5]),
                                  mr + 1e-3, np.ones(len(mr), bool), d))
    exp = scene.Experiment("poke", "fit", "probe", frames, scene.embed(body.mesh, mr), mr, base, 3e-4, 0.02, 0.01)
    return body, exp


@pytest.fixture(scope="session")
def box_pokes():
    return _box_pokes
