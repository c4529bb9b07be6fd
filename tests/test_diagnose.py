"""Hidden effects, found blind. The virtual rig injects one effect (or two) at a magnitude
drawn from the seed inside the effect's stated range (rig.virtual.effects.RANGES); the test writes
it into the specimen's world: block, which only rig/virtual reads, and runs the pipeline through
Snakemake (one DAG, all specimens, two cores). Each specimen measures the same experiments
whatever is hidden in it; the diagnosis sees only the bundles.

Small specimens (a 10-division world, a 6-division fit, two load cycles, 10 of the 15 frames per
test, all 15 for two effects at once; the bending causes on clamped cantilevers, a 40-division world
and a 10-division fit; one hidden cause: the diagnosis stops at its first finding);
bench/bench_diagnose.py runs more seeds, every round, and prints the rates. The effect-free datasets
are tests/test_diagnose_null.py's (a Snakemake run of their own, so that the suite's two workers
share the diagnoses)."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from rig.virtual.effects import draw_effect

from conftest import run_snakemake

REPO = Path(__file__).resolve().parents[1]
SEED = int(os.environ.get("DDSIM_TEST_SEED", "2012"))

MEMBRANE = ["stretch_warp", "stretch_weft"]
# the bending causes are hidden in cantilevers from a tilting clamp (support: clamp) of a stiff
# fabric, whose bending length (B / w)^(1/3) = 4.7 cm spans several cells, on a 40-division world
# fitted at 10 divisions: over a table edge, or on the 6-division grid, the in-family bending misfit
# hides them (docs/diagnose.md, Known limits). On a 20-division world the Delaunay triangles bend
# unlike the fitter's squares by enough that a disc or an anisotropy fits some of it (z 2.4 for the
# hidden nonlinearity here). Their magnitudes come from their own stream.
CLAMPED = ["bend_clamp_warp", "bend_clamp_weft"]
CLAMP_CATALOG = {f"bend_clamp_{d}": {"type": "bend", "direction": d, "support": "clamp", "role": "fit"}
                 for d in ("warp", "weft")}
STIFF = {"synthetic": "stvk_isotropic", "bend_warp": 2e-4, "bend_weft": 2e-4}
BEND_CAUSES = ("bending_nonlinearity", "bending_anisotropy")
CAUSES = {"hysteresis": MEMBRANE, "strain_stiffening": MEMBRANE, "anisotropy": MEMBRANE,
          "poisson_coupling": MEMBRANE, "rate_dependence": MEMBRANE, "heterogeneity": MEMBRANE + ["shear"],
          "force_sensor_offset": MEMBRANE, "time_offset": MEMBRANE}
# DDSIM_TEST_ONLY=cause,cause (with DDSIM_TEST_NULL=0) runs just those hidden causes, for development
# (the seeds and magnitudes stay those of the whole run)
ONLY = [c for c in os.environ.get("DDSIM_TEST_ONLY", "").split(",") if c]
RUN = [c for c in (*CAUSES, *BEND_CAUSES) if not ONLY or c in ONLY]
# one hidden cause: the test checks the first finding, so the diagnosis stops there (a further round
# costs 1-3 minutes a specimen); bench/bench_diagnose.py runs every round and counts second findings
ONE = {"max_findings": 1}


def world(seed, effects, glitches=(), truth=None):
    return {"truth": truth or {"synthetic": "stvk_isotropic"}, "divisions": 10, "seed": int(seed),
            "noise": {"position_m": 3.0e-4, "force_rel": 0.01, "force_offset_N": 0.005},
            "protocol": {"max_force_N": 1.5, "cycles": 2, "frames_per_ramp": 3, "hold_frames": 2,
                         "rate_factors": [1, 3]},
            "effects": list(effects), "glitches": list(glitches)}


def specimens():
    """The hidden-effect specimens (the nulls: tests/test_diagnose_null.py) and their experiments."""
    rng = np.random.default_rng(SEED)
    out = {}
    for i, (cause, exps) in enumerate(CAUSES.items()):
        eff = draw_effect(cause, int(rng.integers(1 << 30)))
        if cause not in RUN:
            continue
        out[f"hide-{cause}"] = ({"kind": "cloth", "world": world(100 + i, [eff]), "experiments": exps,
                                 "diagnose": ONE}, [eff])
    two = [draw_effect("anisotropy", int(rng.integers(1 << 30))), draw_effect("hysteresis", int(rng.integers(1 << 30)))]
    if not ONLY:
        # every frame (15 per test): on 10 of them, the anisotropy given the fitted friction gained
        # 23% at z 1.9 (z 2.1 refitted), below the 2.5 bar; on all 15, 36% at z 3.9 (docs/diagnose.md).
        # The two best-screened candidates a round are fitted (a third, strain stiffening on the
        # friction model, took a minute and gained nothing); bench_diagnose fits three
        out["two-effects"] = ({"kind": "cloth", "world": world(300, two), "experiments": MEMBRANE,
                               "diagnose": {"frames_per_experiment": 0, "max_findings": 2,
                                            "max_candidates": 2}}, two)
        # the Wang tables as the baseline, on a measured anisotropic table (warp and weft differ)
        # with hidden hysteresis: the tables cover the anisotropy, the friction is named. Only the
        # best-screened candidate is fitted (each table fit with its cross-validation takes 1-3
        # minutes); the friction against its rivals (viscosity, time offset) is hide-hysteresis's test
        hyst = [draw_effect("hysteresis", int(rng.integers(1 << 30)))]
        out["wang-hysteresis"] = ({"kind": "cloth", "world": world(500, hyst, truth={"table": "11oz-black-denim"}),
                                   "experiments": MEMBRANE,
                                   "diagnose": {"baseline": {"model": "wang"}, "max_findings": 1,
                                                "max_candidates": 1}}, hyst)
    bend_rng = np.random.default_rng([SEED, 1])
    for i, cause in enumerate(BEND_CAUSES):
        eff = draw_effect(cause, int(bend_rng.integers(1 << 30)))
        if cause in RUN:
            out[f"hide-{cause}"] = ({"kind": "cloth", "world": {**world(600 + i, [eff], truth=STIFF), "divisions": 40},
                                     "experiments": CLAMPED, "diagnose": {**ONE, "divisions": 10}}, [eff])
    return out, catalog()


def catalog():
    """The experiments the specimens name: the default config's and the tilting-clamp cantilevers."""
    base = yaml.safe_load((REPO / "config" / "config.yaml").read_text())["cloth_experiments"]
    return {**base, **CLAMP_CATALOG}


def diagnose_all(tmp, specs, catalog, first=()):
    """Every specimen's diagnosis through one Snakemake run on `tmp` (the specimens named in
    `first` start first); returns (tmp, specs, {specimen: diagnosis.json})."""
    cfg = {"seed": 1, "models": ["stvk"], "cloth_experiments": catalog,
           "diagnose": {"divisions": 6, "frames_per_experiment": 10},
           "specimens": {k: v[0] for k, v in specs.items()}}
    (tmp / "config.yaml").write_text(yaml.safe_dump(cfg))
    targets = [f"results/{s}/diagnosis.json" for s in specs]
    r = run_snakemake(tmp, *targets, timeout=3000, first=[f"results/{s}/diagnosis.json" for s in first])
    assert r.returncode == 0, r.stderr[-5000:]
    docs = {s: json.loads((tmp / "results" / s / "diagnosis.json").read_text()) for s in specs}
    for s, d in docs.items():
        hidden = [e["cause"] for e in specs[s][1]]
        found = [(f["cause"], round(f["gain"], 3)) for f in d["findings"]]
        print(f"{s}: hidden {hidden} ({[round(e['magnitude'], 3) for e in specs[s][1]]}) -> found {found} "
              f"in {d['seconds']:.0f} s")
    return tmp, specs, docs


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    specs, cat = specimens()
    # the two longest diagnoses (~3 min each) start first
    return diagnose_all(tmp_path_factory.mktemp("diagnose"), specs, cat,
                        first=[s for s in ("two-effects", "wang-hysteresis") if s in specs])


# cause -> reason, for a cause known to fall short (issue 3 stays open)
WEAK = {}


@pytest.mark.slow
@pytest.mark.parametrize("cause", [pytest.param(c, marks=pytest.mark.xfail(reason=WEAK[c], strict=False))
                                   if c in WEAK else c for c in RUN])
def test_hidden_cause_is_named_first_with_a_30_percent_gain(run, cause):
    _, specs, docs = run
    d = docs[f"hide-{cause}"]
    assert d["findings"], f"{cause} hidden, nothing found: {d['rounds'][0]['candidates']}"
    first = d["findings"][0]
    assert first["cause"] == cause, [f["cause"] for f in d["findings"]]
    assert first["gain"] >= 0.30
    assert first["heldout_error_after"]["mm"] < first["heldout_error_before"]["mm"]
    if cause == "heterogeneity":
        eff = specs["hide-heterogeneity"][1][0]
        from rig.virtual.effects import parse_effects      # the truth, for the check only
        centre = np.asarray(parse_effects([eff], seed=specs["hide-heterogeneity"][0]["world"]["seed"])[0]["center_m"])
        got = np.asarray(first["location"]["center_m"])
        print("patch centre true", centre, "found", got)
        assert np.linalg.norm(got - centre) <= 0.015
    if cause == "time_offset":
        assert first["offset"]["seconds"] == pytest.approx(specs["hide-time_offset"][1][0]["magnitude"], rel=0.3)


@pytest.mark.slow
def test_two_effects_are_both_found(run):
    _, specs, docs = run
    if "two-effects" not in docs:
        pytest.skip("DDSIM_TEST_ONLY names other causes: this specimen is not in the run (a developer option; CI runs all)")
    found = {f["cause"] for f in docs["two-effects"]["findings"]}
    assert {"anisotropy", "hysteresis"} <= found, found


@pytest.mark.slow
def test_the_wang_tables_as_baseline_name_the_hidden_friction(run):
    """The Wang et al. 2011 tables as the baseline (issue 4): they cover the denim's anisotropy, and
    the extension they lack, friction, is named first with a held-out gain of 30% or more."""
    _, specs, docs = run
    if "wang-hysteresis" not in docs:
        pytest.skip("DDSIM_TEST_ONLY names other causes: this specimen is not in the run (a developer option; CI runs all)")
    d = docs["wang-hysteresis"]
    assert d["baseline"]["model"] == "wang"
    assert {"anisotropy", "strain_stiffening", "poisson_coupling"} <= set(d["baseline"]["covers"])
    assert d["findings"] and d["findings"][0]["cause"] == "hysteresis", d["result"]
    assert d["findings"][0]["gain"] >= 0.3
    assert d["final_model"]["parameters"]["friction"] > 0
    assert "C_uu" in d["final_model"]["parameters"]["curves"]


@pytest.mark.slow
def test_diagnose_on_the_bundles_alone_gives_the_same_answer(run, tmp_path):
    """The stage reads nothing but the bundles: copied into an empty folder, `ddsim diagnose` gives
    the same findings as the Snakemake run."""
    tmp, specs, docs = run
    s = "hide-force_sensor_offset"      # a finding with an offset, and the quickest (~40 s): it runs last
    if s not in specs:
        pytest.skip("DDSIM_TEST_ONLY names other causes: this specimen is not in the run (a developer option; CI runs all)")
    alone = tmp_path / "alone"
    for e in specs[s][0]["experiments"]:
        shutil.copytree(tmp / "results" / s / "measured" / e, alone / e)
    cfg = json.dumps({"divisions": 6, "frames_per_experiment": 10, "seed": 1, **specs[s][0]["diagnose"]})
    exe = Path(sys.executable).with_name("ddsim")
    r = subprocess.run([str(exe), "diagnose", "--config", cfg, "--out", str(tmp_path / "d.json"), "--md",
                        str(tmp_path / "d.md"), "--plots", str(tmp_path / "plots"),
                        *[str(alone / e) for e in specs[s][0]["experiments"]]],
                       capture_output=True, text=True, cwd=tmp_path, timeout=1200)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads((tmp_path / "d.json").read_text())
    assert [f["cause"] for f in got["findings"]] == [f["cause"] for f in docs[s]["findings"]]
    assert [round(f["gain"], 6) for f in got["findings"]] == [round(f["gain"], 6) for f in docs[s]["findings"]]
    offsets = lambda d: [v for f in d["findings"] for v in f.get("offset", {}).get("newton", {}).values()]  # noqa: E731
    assert offsets(docs[s]) and offsets(got) == pytest.approx(offsets(docs[s]), rel=1e-6)
    assert (tmp_path / "d.md").read_text().startswith("# Diagnosis")
    assert any(p.name == "diagnose_residuals.png" for p in (tmp_path / "plots").iterdir())
