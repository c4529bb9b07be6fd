"""End to end through Snakemake on a small specimen: the virtual rig, a user's own bundles
(`measured:`), fit with posterior, validation and the report; and a single-stage rerun."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rig.virtual import capture

REPO = Path(__file__).resolve().parents[1]
WORLD = {"truth": {"synthetic": "stvk_linear"}, "divisions": 8, "seed": 3,
         "noise": {"position_m": 3.0e-4, "force_rel": 0.01, "force_offset_N": 0.005},
         "protocol": {"max_force_N": 1.0, "cycles": 1, "frames_per_ramp": 2}, "effects": []}


def snakemake(workdir, *args):
    exe = Path(sys.executable).with_name("snakemake")
    cmd = [str(exe), "-s", str(REPO / "Snakefile"), "-d", str(workdir), "--configfile",
           str(workdir / "config.yaml"), "--replace-workflow-config", "-c2", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=1500)


@pytest.mark.slow
def test_pipeline_end_to_end(tmp_path):
    base = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    exps = {k: v for k, v in base["cloth_experiments"].items() if k in ("stretch_warp", "stretch_weft", "corner_pull_1")}
    own = tmp_path / "mydata"
    for name, e in exps.items():     # a user's own measurements: bundles in a folder
        capture({"name": "mine", "kind": "cloth", "world": {**WORLD, "seed": 9},
                 "experiment": {"name": name, **e}}, own / name, progress=False)
    cfg = {"seed": 1, "models": ["stvk", "spring"], "cloth_experiments": exps,
           "fit": {"divisions": 5, "max_knots": 1, "max_iter": 15, "frames_per_experiment": 0,
                   "posterior": {"walkers": 16, "steps": 120, "burn": 40}},
           "specimens": {"virt": {"kind": "cloth", "world": WORLD},
                         "mine": {"kind": "cloth", "measured": "mydata"}}}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    r = snakemake(tmp_path)
    assert r.returncode == 0, r.stderr[-4000:]
    for s in ("virt", "mine"):
        v = json.loads((tmp_path / "results" / s / "validation.json").read_text())
        assert {row["model"] for row in v["rows"]} == {"stvk", "spring"}
        held = [row for row in v["rows"] if row["held_out"]]
        assert held and all(row["mean_vertex_error_mm"] is not None for row in held)
        print(s, [(row["model"], row["experiment"], round(row["mean_vertex_error_mm"], 2)) for row in v["rows"]])
        assert (tmp_path / "results" / s / "plots" / "validation_table.png").stat().st_size > 1000
        assert (tmp_path / "results" / s / "fit" / "stvk.posterior.npz").exists()
    assert "virt" in (tmp_path / "results" / "report.html").read_text()
    # rerun of one stage gives the same fit
    fit = tmp_path / "results" / "virt" / "fit" / "stvk.json"
    before = json.loads(fit.read_text())
    r = snakemake(tmp_path, str(fit.relative_to(tmp_path)), "--forcerun", "fit")
    assert r.returncode == 0, r.stderr[-3000:]
    after = json.loads(fit.read_text())
    assert after["parameters"] == before["parameters"] and after["reference"] == before["reference"]
