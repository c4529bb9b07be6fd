"""The project's plumbing: pins agree, rules keep the house style, the DAG is what the config says."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
SNAKEMAKE = str(Path(sys.executable).parent / "snakemake")


def norm(name):
    return re.sub(r"[-_.]+", "-", name).lower()


def pins(lines, where):
    out = {}
    for line in lines:
        line = line.split(";")[0].strip()          # an environment marker (mkl: x86-64 only)
        name, sep, version = line.partition("==")
        assert sep and version and not re.search(r"[<>=!~;\s]", version), f"{where}: {line!r} is not an exact pin"
        out[norm(name)] = version
    return out


def requirement_pins():
    lines = [ln.strip() for ln in (ROOT / "requirements.txt").read_text().splitlines()]
    return pins([ln for ln in lines if ln and not ln.startswith("#")], "requirements.txt")


def test_requirements_pin_the_whole_stack():
    locked = requirement_pins()
    for package in ["snakemake", "numpy", "scipy", "pycolmap", "opencv-contrib-python-headless", "open3d",
                    "pytetwild", "casadi", "emcee", "pyvista", "pyserial", "matplotlib", "pyyaml",
                    "jsonschema", "pytest", "pytest-xdist", "psutil"]:
        assert package in locked, f"requirements.txt does not pin {package}"


@pytest.mark.parametrize("env", sorted((ROOT / "envs").glob("*.yaml")), ids=lambda p: p.name)
def test_env_pins_agree_with_requirements(env):
    deps = yaml.safe_load(env.read_text())["dependencies"]
    assert "python=3.11" in deps
    pip = next(d["pip"] for d in deps if isinstance(d, dict) and "pip" in d)
    env_pins = pins([p for p in pip if not p.startswith("-e ")], env.name)
    locked = requirement_pins()
    for name, version in env_pins.items():
        assert locked.get(name) == version, f"{env.name}: {name}=={version}, requirements.txt has {locked.get(name)}"


def rule_blocks():
    """(file, rule, body) of every rule; the body is the indented lines under `rule NAME:`."""
    for smk in sorted((ROOT / "rules").glob("*.smk")):
        for m in re.finditer(r"^rule (\w+):\n((?:[ \t]+.*\n|\n)*)", smk.read_text(), flags=re.M):
            yield smk.name, m.group(1), m.group(2)


def test_rules_keep_the_house_style():
    seen = set()
    for smk, rule, block in rule_blocks():
        seen.add(rule)
        for directive in ("log", "threads", "resources", "conda", "shell"):
            assert re.search(rf"^\s+{directive}:", block, flags=re.M), f"{smk}: rule {rule} has no {directive}:"
        assert not re.search(r"^\s+run:", block, flags=re.M), f"{smk}: rule {rule} has a run: block"
        assert re.search(r'"ddsim [a-z_]+ ', block), f"{smk}: rule {rule} does not call `ddsim <subcommand>`"
    assert {"rig", "import_measured", "fit", "validate", "report"} <= seen


def snakemake(*args, check=True):
    proc = subprocess.run([SNAKEMAKE, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if check:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout + proc.stderr


def job_counts(output):
    stats = output.split("Job stats:", 1)[1]
    return {m.group(1): int(m.group(2)) for m in re.finditer(r"^(\w+)\s+(\d+)$", stats, flags=re.M)}


def test_lint_is_clean():
    out = snakemake("--lint", check=False)
    assert "Congratulations, your workflow is in a good condition!" in out, out


def test_dry_run_of_the_default_config():
    from ddsim.config import experiments, followup_rounds, load_config
    cfg = load_config(yaml.safe_load((ROOT / "config" / "config.yaml").read_text()))
    specimens = cfg["specimens"]
    solid = [n for n, s in specimens.items() if s["kind"] == "solid"]
    rounds = sum(followup_rounds(cfg, n) for n in specimens)      # a diagnosis and a capture each
    assert rounds > 0                   # make run's pillow runs its follow-up rounds
    counts = job_counts(snakemake("-n", "--forceall", "--nolock", "--configfile", "config/config.yaml"))
    expected_solid = {"tetrahedralize": len(solid)} if solid else {}
    assert counts == {
        "rig": sum(len(experiments(cfg, n)) for n, s in specimens.items() if "world" in s),
        "fit": sum(len(s.get("models", cfg["models"] if s["kind"] == "cloth" else [1, 2, 3])) for s in specimens.values()),
        **expected_solid,
        "validate": len(specimens),
        "diagnose": sum("diagnose" in s for s in specimens.values()),
        "diagnose_round": rounds,
        "followup": rounds,
        "report": 1,
        "all": 1,
        "total": counts["total"],
    }


def test_dry_run_of_a_measured_specimen(tmp_path):
    roles = {"pull_a": "fit", "pull_b": "fit", "hold": "validation"}
    for name, role in roles.items():
        (tmp_path / "data" / name).mkdir(parents=True)
        (tmp_path / "data" / name / "bundle.json").write_text(json.dumps({"experiment": {"role": role}}))
    config = tmp_path / "mine.yaml"
    config.write_text(yaml.safe_dump({"models": ["stvk"], "specimens": {"mine": {"kind": "cloth", "measured": "data"}}}))
    out = snakemake("-n", "-p", "--forceall", "--nolock", "--configfile", str(config), "--replace-workflow-config")
    assert job_counts(out) == {"import_measured": 3, "fit": 1, "validate": 1, "report": 1, "all": 1, "total": 7}
    fit = next(line for line in out.splitlines() if "ddsim fit " in line)
    assert "results/mine/measured/pull_a results/mine/measured/pull_b " in fit and "/hold" not in fit


def test_one_stage_can_be_rerun_and_the_profile_works():
    specimen = next(iter(yaml.safe_load((ROOT / "config" / "config.yaml").read_text())["specimens"]))
    # the target goes before --forcerun, which would take it for one more rule to force
    out = snakemake("-n", "--nolock", "--profile", "config/profiles/local",
                    f"results/{specimen}/fit/stvk.json", "--forcerun", "fit")
    assert job_counts(out)["fit"] == 1
    assert "ddsim fit --model stvk" in out   # printshellcmds from the profile


def test_ci_runs_what_the_readme_says():
    ci = (ROOT / ".ci" / "run").read_text()
    assert os.access(ROOT / ".ci" / "run", os.X_OK)
    assert "set -euo pipefail" in ci and "make test" in ci
    readme = (ROOT / "README.md").read_text()
    assert "make run" in readme and "make test" in readme


def test_ddsim_processes_run_one_blas_thread_whatever_snakemake_exports():
    """Snakemake exports OMP_NUM_THREADS = the rule's threads; a `ddsim` process pins its BLAS to
    one thread (small dense matrices: threads only spin), unless DDSIM_BLAS_THREADS says otherwise."""
    code = ("import sys; from ddsim.cli import one_blas_thread; one_blas_thread(); import os; "
            "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['OMP_NUM_THREADS'])")
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    env.pop("DDSIM_BLAS_THREADS", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "2"]
    env["DDSIM_BLAS_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["2", "2"]
