"""The diagnosis json (results/{specimen}/diagnosis.json): reader and writer (docs/formats.md)."""
from __future__ import annotations

from .atomic import atomic_write_json, atomic_write_text, to_jsonable
from .bundle_io import FormatError, check_document, load_json


def check_diagnosis(doc, label) -> None:
    check_document(doc, "ddsim.diagnosis", "diagnosis.schema.json", label)
    causes = [f["cause"] for f in doc["findings"]]
    if len(set(causes)) != len(causes):
        raise FormatError(label, "findings", f"a cause appears twice: {causes}")
    expected = "none" if not causes else causes
    if doc["result"] != expected:
        raise FormatError(label, "result", f"{doc['result']!r} does not match the findings {causes}")
    for i, f in enumerate(doc["findings"]):
        if f["cause"] == "heterogeneity" and "location" not in f:
            raise FormatError(label, f"findings[{i}].location", "a heterogeneity finding must say where")
        if f["cause"] in ("time_offset", "force_sensor_offset") and "offset" not in f:
            raise FormatError(label, f"findings[{i}].offset", f"a {f['cause']} finding must give the offset")


def write_diagnosis(path, doc: dict) -> None:
    doc = to_jsonable({"format": "ddsim.diagnosis", "version": 1, **doc})
    check_diagnosis(doc, path)
    atomic_write_json(path, doc)


def read_diagnosis(path) -> dict:
    doc = load_json(path)
    check_diagnosis(doc, path)
    return doc


def write_text(path, text: str) -> None:
    atomic_write_text(path, text)
