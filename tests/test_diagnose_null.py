"""Effect-free datasets report nothing (issue 3): at most 1 of 10 seeded worlds with no hidden effect
names a cause, and the glitches of real measurements (a force misread as zero for a frame, a marker
lost for a while) are down-weighted and reported, never named. The same small specimens, settings
and Snakemake run as tests/test_diagnose.py, in a file of their own so that the suite's two workers
share the diagnoses (each null takes ~15 s: the screening finds nothing to fit)."""
import os

import pytest

from test_diagnose import MEMBRANE, ONLY, catalog, diagnose_all, world

N_NULL = int(os.environ.get("DDSIM_TEST_NULL", "10"))
# DDSIM_TEST_ALL=1 makes every other null a table-edge bend specimen
ALL = os.environ.get("DDSIM_TEST_ALL") == "1"
BENDING = ["bend_warp", "bend_weft"]


def specimens():
    out = {}
    for k in range(N_NULL):
        exps = MEMBRANE if (k % 2 == 0 or not ALL) else BENDING
        out[f"null-{k}"] = ({"kind": "cloth", "world": world(200 + k, []), "experiments": exps, "diagnose": {}}, [])
    if not ONLY:
        glitchy = [{"type": "force_dropout"}, {"type": "marker_loss"}]
        out["null-glitches"] = ({"kind": "cloth", "world": world(400, [], glitchy), "experiments": MEMBRANE,
                                 "diagnose": {}}, [])
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    specs = specimens()
    if not specs:
        pytest.skip("DDSIM_TEST_NULL=0 with DDSIM_TEST_ONLY: no effect-free dataset in the run (a developer option)")
    return diagnose_all(tmp_path_factory.mktemp("diagnose_null"), specs, catalog())


@pytest.mark.slow
def test_null_datasets_report_nothing(run):
    _, specs, docs = run
    flagged = [s for s in docs if s.startswith("null") and docs[s]["findings"]]
    assert len(flagged) <= max(0, N_NULL // 10), {s: docs[s]["result"] for s in flagged}


@pytest.mark.slow
def test_glitches_are_down_weighted_not_named(run):
    _, _, docs = run
    if "null-glitches" not in docs:
        pytest.skip("DDSIM_TEST_ONLY names other causes: this specimen is not in the run (a developer option; CI runs all)")
    d = docs["null-glitches"]
    assert not d["findings"], d["result"]
    assert d["robust"]["force_repairs"], "the misread force frame is not reported"
