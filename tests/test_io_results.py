"""Results formats: fit json, validation json, posterior npz."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ddsim.io import (FormatError, best_model, read_fit, read_posterior, read_validation, write_fit,
                      write_posterior, write_validation)

ROOT = Path(__file__).resolve().parents[1]


def fit_doc():
    return {
        "specimen": "gray-interlock", "model": "stvk",
        "parameters": {"k_warp": {"measure": "green_strain_uu", "knots": [0.0, 0.05, 0.1],
                                  "values": [10.0, 12.5, np.float64(30.0)], "units": "N/m"}},
        "reference": {"k_warp_at_5pct": {"value": 12.5, "units": "N/m", "at": "strain 0.05", "ci90": [11.0, 14.0]}},
        "errors": {"stretch_warp": {"mean_vertex_error_mm": 0.4, "max_vertex_error_mm": 1.2, "force_rms_N": 0.01},
                   "bend_warp": {"mean_vertex_error_mm": 2.0, "max_vertex_error_mm": 5.0, "force_rms_N": None}},
        "fit_seconds": np.float32(12.5), "stages": [{"name": "lbfgs", "iterations": np.int64(40)}],
        "downweighted": ["shear"], "meta": {"ddsim": "0.1"},
    }


def validation_doc():
    row = dict(mean_vertex_error_mm=1.0, max_vertex_error_mm=3.0, force_rms_N=0.02, fit_seconds=10.0)
    return {
        "specimen": "gray-interlock", "kind": "cloth",
        "rows": [
            {"model": "spring", "experiment": "stretch_warp", "held_out": False, **row},
            {"model": "spring", "experiment": "corner_pull_1", "held_out": True, **row, "mean_vertex_error_mm": 2.5},
            {"model": "stvk", "experiment": "corner_pull_1", "held_out": True, **row, "mean_vertex_error_mm": 1.5},
            {"model": "stvk", "experiment": "bend_warp", "held_out": True, **row, "force_rms_N": None},
        ],
    }


def test_fit_round_trip(tmp_path):
    path = tmp_path / "fit" / "stvk.json"
    write_fit(path, fit_doc())
    doc = read_fit(path)
    assert doc["format"] == "ddsim.fit" and doc["version"] == 1
    assert doc["parameters"]["k_warp"]["values"] == [10.0, 12.5, 30.0]
    assert doc["stages"] == [{"name": "lbfgs", "iterations": 40}]
    assert doc["errors"]["bend_warp"]["force_rms_N"] is None
    text = path.read_text()
    write_fit(path, doc)                     # canonical text: rewriting changes nothing
    assert path.read_text() == text and list(path.parent.iterdir()) == [path]


@pytest.mark.parametrize("change, fragment", [
    (lambda d: d.pop("errors"), "stvk.json: errors: missing field"),
    (lambda d: d["errors"]["stretch_warp"].update(force_rms_N=-1), "errors.stretch_warp.force_rms_N: -1 is less than"),
    (lambda d: d["parameters"]["k_warp"].update(values=[1.0]), "parameters.k_warp.values: 1 values for 3 knots"),
    (lambda d: d["parameters"]["k_warp"].update(knots=[0, 0.1, 0.05]), "parameters.k_warp.knots: not strictly"),
    (lambda d: d["reference"]["k_warp_at_5pct"].update(ci90=[2, 1]), "reference.k_warp_at_5pct.ci90: lower bound"),
    (lambda d: d["errors"]["bend_warp"].update(max_vertex_error_mm=1.0), "errors.bend_warp.max_vertex_error_mm: 1.0 is below"),
    (lambda d: d.update(fit_seconds="fast"), "fit_seconds: 'fast' is not of type 'number'"),
    (lambda d: d.update(format="ddsim.validation"), "format: 'ddsim.validation', expected 'ddsim.fit'"),
    (lambda d: d.update(colour="red"), "colour: unknown field"),
])
def test_fit_schema_failures(tmp_path, change, fragment):
    path = tmp_path / "stvk.json"
    doc = fit_doc()
    doc["format"], doc["version"] = "ddsim.fit", 1
    change(doc)
    with pytest.raises(FormatError, match="stvk.json"):
        write_fit(path, doc)
    assert not path.exists()
    path.write_text(json.dumps(doc, default=float))
    with pytest.raises(FormatError) as e:
        read_fit(path)
    assert fragment in str(e.value)


def test_fit_nan_and_truncation(tmp_path):
    doc = fit_doc()
    doc["reference"]["k_warp_at_5pct"]["value"] = float("nan")
    with pytest.raises(FormatError, match=r"reference.k_warp_at_5pct.value: not a finite number"):
        write_fit(tmp_path / "f.json", doc)
    write_fit(tmp_path / "f.json", fit_doc())
    text = (tmp_path / "f.json").read_text()
    (tmp_path / "f.json").write_text(text[:100])
    with pytest.raises(FormatError, match=r"f.json: not valid JSON .*truncated"):
        read_fit(tmp_path / "f.json")


def test_validation_round_trip_and_best_model(tmp_path):
    path = tmp_path / "validation.json"
    write_validation(path, validation_doc())
    doc = read_validation(path)
    assert doc["best_model"] == "stvk" == best_model(doc["rows"])
    assert doc["rows"][3]["force_rms_N"] is None and doc["rows"][0]["held_out"] is False


def test_validation_row_of_a_failed_simulation(tmp_path):
    """A model whose simulation of a held-out experiment failed is written (errors null, `failed`
    says why) and is never the best model; null errors without `failed` are refused."""
    doc = validation_doc()
    doc["rows"][2].update(mean_vertex_error_mm=None, max_vertex_error_mm=None, force_rms_N=None,
                          failed="corner_pull_1 frame 3: Newton did not converge")
    write_validation(tmp_path / "validation.json", doc)
    back = read_validation(tmp_path / "validation.json")
    assert back["best_model"] == "spring" and back["rows"][2]["failed"].startswith("corner_pull_1")
    del doc["rows"][2]["failed"]
    with pytest.raises(FormatError) as e:
        write_validation(tmp_path / "v2.json", doc)
    assert "rows[2].mean_vertex_error_mm" in str(e.value)


@pytest.mark.parametrize("change, fragment", [
    (lambda d: d["rows"][0].update(held_out="yes"), "rows[0].held_out: 'yes' is not of type 'boolean'"),
    (lambda d: d["rows"][1].pop("fit_seconds"), "rows[1].fit_seconds: missing field"),
    (lambda d: d.update(best_model="spring"), "best_model: 'spring', but the lowest held-out mean vertex error"),
    (lambda d: d["rows"].append(dict(d["rows"][0])), "rows[4]: second row for model 'spring'"),
    (lambda d: d.update(kind="gas"), "kind: 'gas' is not one of"),
])
def test_validation_schema_failures(tmp_path, change, fragment):
    doc = validation_doc()
    doc["best_model"] = "stvk"
    change(doc)
    with pytest.raises(FormatError) as e:
        write_validation(tmp_path / "validation.json", doc)
    assert f"validation.json: {fragment}" in str(e.value)
    assert not (tmp_path / "validation.json").exists()


def test_posterior_round_trip_without_pickle(tmp_path):
    rng = np.random.default_rng(1)
    samples, log_prob = rng.normal(size=(50, 3)), rng.normal(size=50)
    path = tmp_path / "stvk.posterior.npz"
    write_posterior(path, samples, ["k_warp", "k_weft", "k_shear"], log_prob, acceptance=np.full(8, 0.3))
    back = read_posterior(path)
    np.testing.assert_array_equal(back["samples"], samples)
    np.testing.assert_array_equal(back["log_prob"], log_prob)
    assert back["names"] == ["k_warp", "k_weft", "k_shear"]
    np.testing.assert_array_equal(back["acceptance"], np.full(8, 0.3))
    with np.load(path, allow_pickle=False) as z:          # plain npz, names as fixed-width unicode
        assert z["names"].dtype.kind == "U"
    again = tmp_path / "again.npz"           # same inputs, same bytes (no timestamps in the zip)
    write_posterior(again, samples, ["k_warp", "k_weft", "k_shear"], log_prob, acceptance=np.full(8, 0.3))
    assert again.read_bytes() == path.read_bytes()


def test_posterior_failures(tmp_path):
    s, lp = np.zeros((4, 2)), np.zeros(4)
    with pytest.raises(FormatError, match="names: .*expected P=2"):
        write_posterior(tmp_path / "p.npz", s, ["a"], lp)
    with pytest.raises(FormatError, match="log_prob: shape"):
        write_posterior(tmp_path / "p.npz", s, ["a", "b"], lp[:3])
    with pytest.raises(FormatError, match="samples: values must be finite"):
        write_posterior(tmp_path / "p.npz", s + np.nan, ["a", "b"], lp)
    with pytest.raises(FormatError, match="extra: object arrays"):
        write_posterior(tmp_path / "p.npz", s, ["a", "b"], lp, extra=np.array([None]))
    assert not (tmp_path / "p.npz").exists()
    np.savez(tmp_path / "p.npz", samples=s, log_prob=lp)
    with pytest.raises(FormatError, match="p.npz: format: missing array"):
        read_posterior(tmp_path / "p.npz")
    (tmp_path / "p.npz").write_bytes(b"PK\x03\x04garbage")
    with pytest.raises(FormatError, match="p.npz: cannot read"):
        read_posterior(tmp_path / "p.npz")


def test_cli_results(tmp_path):
    write_fit(tmp_path / "stvk.json", fit_doc())
    write_validation(tmp_path / "validation.json", validation_doc())
    run = lambda kind, *paths: subprocess.run(
        [sys.executable, "-m", "ddsim.io", "validate", "--kind", kind, *map(str, paths)],
        cwd=ROOT, capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)})
    r = run("fit", tmp_path / "stvk.json")
    assert r.returncode == 0 and "stvk.json: ok (fit of model stvk" in r.stdout
    r = run("validation", tmp_path / "validation.json")
    assert r.returncode == 0 and "best model stvk" in r.stdout
    r = run("fit", tmp_path / "validation.json")
    assert r.returncode == 1 and "validation.json: format: 'ddsim.validation', expected 'ddsim.fit'" in r.stderr
