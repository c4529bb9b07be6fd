"""Read, write and validate measurement bundles (a folder: bundle.json + arrays.npz).

The folder format is documented in docs/formats.md; bundle.json follows
schemas/bundle.schema.json, and the arrays are checked here. One checker serves
reading and writing, so nothing is written that could not be read back.
"""
from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import jsonschema
import numpy as np

from .atomic import atomic_dir, atomic_savez, atomic_write_json, to_jsonable
from .bundle import UNITS, Bundle, Clip, Cord, Markers, Probe, Support, Tracked

SCHEMA_DIR = Path(__file__).parent / "schemas"
BUNDLE_JSON = "bundle.json"
ARRAYS_NPZ = "arrays.npz"
TOL = 1e-6                    # rigidity of clip poses, unit length of directions and normals
MIN_EXTENT_M, MAX_EXTENT_M = 1e-3, 10.0
MAX_PROBE_RADIUS_M = 0.5      # a disc radius above this is a probe measured in millimetres
PROBE_OPTIONAL = ("reading", "calibration", "shaft_markers")


class FormatError(ValueError):
    """A ddsim file that does not follow its format; str() names the file and the field."""

    def __init__(self, path, field: str, message: str):
        self.path, self.field, self.message = str(path), field, message
        super().__init__(f"{self.path}: {field}: {message}" if field else f"{self.path}: {message}")

    def __reduce__(self):     # keep it picklable across multiprocessing despite the 3-arg init
        return type(self), (self.path, self.field, self.message)


class BundleError(FormatError):
    """A measurement bundle that does not follow docs/formats.md."""


# --- JSON documents (shared with ddsim.io.results) ---------------------------------

def field_name(path) -> str:
    """'clips[0].mass_kg' from a path like ('clips', 0, 'mass_kg')."""
    out = ""
    for p in path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


@functools.lru_cache(maxsize=None)
def _validator(schema_name: str):
    schema = json.loads((SCHEMA_DIR / schema_name).read_text(encoding="utf-8"))
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _schema_error(err) -> tuple[str, str]:
    path = list(err.absolute_path)
    if err.validator == "required":
        missing = [k for k in err.validator_value if k not in err.instance]
        return field_name(path + missing[:1]), "missing field"
    if err.validator == "additionalProperties":
        known = set(err.schema.get("properties", {}))
        extra = sorted(k for k in err.instance if k not in known)
        return field_name(path + extra[:1]), "unknown field"
    if err.validator == "dependentRequired":
        for k, needs in err.validator_value.items():
            for n in needs:
                if k in err.instance and n not in err.instance:
                    return field_name(path + [n]), f"missing field (required with {k})"
    return field_name(path), err.message


def _nonfinite(obj, path=()):
    if isinstance(obj, float) and not math.isfinite(obj):
        return path
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        found = _nonfinite(v, path + (k,))
        if found is not None:
            return found
    return None


def check_document(doc, fmt: str, schema_name: str, label, error=FormatError) -> None:
    """Format/version tag, JSON Schema and finite numbers; raises `error(label, field, msg)`."""
    if not isinstance(doc, dict):
        raise error(label, "", f"expected a JSON object, found {type(doc).__name__}")
    if doc.get("format") != fmt:
        raise error(label, "format", f"{doc.get('format')!r}, expected {fmt!r}")
    if doc.get("version") != 1:
        raise error(label, "version", f"{doc.get('version')!r} is not supported (expected 1)")
    err = jsonschema.exceptions.best_match(_validator(schema_name).iter_errors(doc))
    if err is not None:
        raise error(label, *_schema_error(err))
    bad = _nonfinite(doc)
    if bad is not None:
        raise error(label, field_name(bad), "not a finite number")


def load_json(path, error=FormatError):
    """Parse a JSON file; a truncated or unreadable file raises `error` naming it."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(path, "", "missing file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(path, "", f"cannot read: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(path, "", f"not valid JSON ({e.msg} at line {e.lineno} column {e.colno}); "
                              "truncated file?") from None


def load_npz(path, error=FormatError) -> dict:
    """All arrays of an .npz, loaded eagerly without pickle; corruption raises `error`."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise error(path, "", "missing file") from None
    except Exception as e:  # zipfile, numpy and OS errors all mean the same to the user
        raise error(path, "", f"cannot read ({type(e).__name__}: {e}); truncated or corrupt file?") from None


# --- array checks -------------------------------------------------------------------

class _Arrays:
    """Shape/dtype/finiteness checks of arrays.npz; binds T, V, F, M as they are first seen."""

    def __init__(self, label, arrays: dict):
        self.label, self.arrays = label, arrays
        self.dims: dict[str, tuple[int, str]] = {}
        self.out: dict[str, np.ndarray] = {}

    def fail(self, key, message):
        raise BundleError(self.label, key, message)

    def get(self, key, spec, kind="real", nan_ok=False) -> np.ndarray:
        """Array `key` of shape `spec` (ints fixed, str symbols, None free), float64 or int64."""
        if key not in self.arrays:
            self.fail(key, "missing array")
        try:
            a = np.asarray(self.arrays[key])
        except ValueError as e:     # ragged nested lists handed to write_bundle
            self.fail(key, f"not an array: {e}")
        self._shape(key, a.shape, spec)
        if kind == "int":
            if not np.issubdtype(a.dtype, np.integer):
                self.fail(key, f"dtype {a.dtype}, expected integers")
            a = a.astype(np.int64)
        else:
            if a.dtype == bool or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
                self.fail(key, f"dtype {a.dtype}, expected real numbers")
            a = a.astype(np.float64)
            bad = np.isinf(a) if nan_ok else ~np.isfinite(a)
            if bad.any():
                idx = tuple(int(i) for i in np.argwhere(bad)[0])
                self.fail(key, f"{a[idx]} at index {idx}" + ("" if nan_ok else "; values must be finite"))
        self.out[key] = a
        return a

    def _shape(self, key, shape, spec):
        ok = len(shape) == len(spec)
        for sym, n in zip(spec, shape):
            if isinstance(sym, int):
                ok &= n == sym
            elif isinstance(sym, str) and sym in self.dims:
                ok &= n == self.dims[sym][0]
        if not ok:
            want = "(" + ", ".join("n" if s is None else str(s) for s in spec) + ("," if len(spec) == 1 else "") + ")"
            bound = [f"{s}={self.dims[s][0]} ({self.dims[s][1]})" for s in spec if isinstance(s, str) and s in self.dims]
            self.fail(key, f"shape {tuple(shape)}, expected {want}" + (" with " + ", ".join(bound) if bound else ""))
        for sym, n in zip(spec, shape):
            if isinstance(sym, str) and sym not in self.dims:
                self.dims[sym] = (int(n), key)


def _first_non_unit(v) -> tuple[int, float] | None:
    """(row, length) of the first row of `v` not of unit length within TOL, else None."""
    norm = np.linalg.norm(np.atleast_2d(v), axis=-1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > TOL)
    return (int(bad[0]), float(norm[bad[0]])) if bad.size else None


def _not_unit(length) -> str:
    return f"length {length:.9g}, expected unit length (within {TOL:g})"


def _rigid_error(poses) -> str | None:
    """Why the first non-rigid pose of (T, 4, 4) `poses` is not rigid, or None."""
    R = poses[:, :3, :3]
    last = np.abs(poses[:, 3, :] - [0.0, 0.0, 0.0, 1.0]).max(axis=1)
    ortho = np.abs(np.einsum("fki,fkj->fij", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    for f in range(len(poses)):
        if last[f] > TOL:
            return f"frame {f}: last row is {poses[f, 3].tolist()}, expected [0, 0, 0, 1]"
        if ortho[f] > TOL:
            return f"frame {f}: not rigid, rotation deviates from orthonormal by {ortho[f]:.3g} (tolerance {TOL:g})"
        if abs(det[f] - 1.0) > TOL:
            return f"frame {f}: not rigid, rotation determinant is {det[f]:.9g}, expected +1"
    return None


def _check_doc(doc, label):
    check_document(doc, "ddsim.bundle", "bundle.schema.json", label, BundleError)
    for k, want in UNITS.items():
        if doc["units"][k] != want:
            raise BundleError(label, f"units.{k}", f"wrong units: units.{k} is {doc['units'][k]!r}, expected {want!r}")
    for group in ("clips", "cords", "probes"):
        names = [c["name"] for c in doc.get(group, [])]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise BundleError(label, f"{group}[{i}].name", f"{n!r} is used twice")
    clips = [c["name"] for c in doc["clips"]]
    for i, cord in enumerate(doc["cords"]):
        if cord["clip"] not in clips:
            raise BundleError(label, f"cords[{i}].clip", f"{cord['clip']!r} names no clip (clips: {', '.join(clips) or 'none'})")
    for i, s in enumerate(doc["supports"]):
        for key in ("normal", "edge_normal"):
            bad = _first_non_unit(np.array(s[key])) if key in s else None
            if bad:
                raise BundleError(label, f"supports[{i}].{key}", _not_unit(bad[1]))
    solid = doc["specimen"]["kind"] == "solid"
    for i, probe in enumerate(doc.get("probes", [])):
        if not solid:
            raise BundleError(label, f"probes[{i}]", "probes are only for solid specimens (specimen.kind 'solid')")
        if probe["radius_m"] > MAX_PROBE_RADIUS_M:
            raise BundleError(label, f"probes[{i}].radius_m", f"{probe['radius_m']:g} m is above {MAX_PROBE_RADIUS_M:g} m; "
                              "looks like millimetres written as metres (lengths must be in m)")
        has = set(probe["arrays"])
        if ("reading" in has) != ("calibration" in has):
            missing = "calibration" if "reading" in has else "reading"
            raise BundleError(label, f"probes[{i}].arrays", f"lists {'reading' if missing == 'calibration' else 'calibration'} "
                              f"but not {missing} (a raw reading comes with its calibration table)")
        if ("shaft_marker_offsets_m" in probe) != ("shaft_markers" in has):
            raise BundleError(label, f"probes[{i}].shaft_marker_offsets_m",
                              "shaft_markers and shaft_marker_offsets_m go together")
    geometry, markers = doc["geometry"], doc.get("markers")
    if geometry == "markers" and markers is None:
        raise BundleError(label, "markers", "missing field (geometry is 'markers')")
    if geometry == "tracked" and markers is not None:
        raise BundleError(label, "markers", "present but geometry is 'tracked'")
    if solid and markers is not None and markers["dim"] != 3:
        raise BundleError(label, "markers.dim", f"{markers['dim']}, expected 3 for a solid specimen")
    if markers is not None and markers["dim"] == 3:
        for key in ("plane_origin", "plane_axes"):
            if key in markers:
                raise BundleError(label, f"markers.{key}", "only for 2D markers (dim 2)")
    if markers is not None and markers["dim"] == 2:
        axes = np.array(markers["plane_axes"])
        dev = np.abs(axes @ axes.T - np.eye(2)).max()
        if dev > TOL:
            raise BundleError(label, "markers.plane_axes", f"rows are not orthonormal (deviation {dev:.3g})")


def _check_arrays(doc, arrays, label) -> dict:
    A = _Arrays(label, arrays)
    t = A.get("time_s", ("T",))
    if len(t) == 0:
        A.fail("time_s", "no frames")
    steps = np.flatnonzero(np.diff(t) <= 0)
    if steps.size:
        i = int(steps[0]) + 1
        A.fail("time_s", f"not strictly increasing at index {i} ({t[i]:g} after {t[i - 1]:g})")
    solid = doc["specimen"]["kind"] == "solid"
    # cloth measures extents in material coordinates; a solid has none and uses its rest placement
    ref = "rest_xyz" if solid else "rest_uv"
    if solid and "rest_uv" in arrays:
        A.fail("rest_uv", "solid specimens have no material (u, v) coordinates; give rest_xyz only")
    if not solid:
        A.get("rest_uv", ("V", 2))
    xyz = A.get("rest_xyz", ("V", 3))
    if len(xyz) < 3:
        A.fail(ref, f"{len(xyz)} vertices, expected at least 3")
    extent = float(np.ptp(A.out[ref], axis=0).max())
    if extent > MAX_EXTENT_M:
        A.fail(ref, f"extent {extent:g} m is above {MAX_EXTENT_M:g} m; looks like millimetres "
                    "written as metres (lengths must be in m)")
    if extent < MIN_EXTENT_M:
        A.fail(ref, f"extent {extent:g} m is below 1 mm; looks like a unit error (lengths must be in m)")
    tri = A.get("triangles", ("F", 3), "int")
    V = len(xyz)
    if len(tri) == 0:
        A.fail("triangles", "no triangles")
    if tri.min() < 0 or tri.max() >= V:
        bad = int(tri.min()) if tri.min() < 0 else int(tri.max())
        A.fail("triangles", f"vertex index {bad} out of range [0, {V}) (V={V} from {ref})")
    degenerate = np.flatnonzero((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2]))
    if degenerate.size:
        A.fail("triangles", f"triangle {int(degenerate[0])} repeats a vertex: {tri[degenerate[0]].tolist()}")

    if doc["geometry"] == "tracked":
        conf = A.get("tracked_confidence", ("T", "V"))
        if conf.min() < 0 or conf.max() > 1:
            A.fail("tracked_confidence", f"values in [{conf.min():g}, {conf.max():g}], expected within [0, 1]")
        pos = A.get("tracked_positions", ("T", "V", 3), nan_ok=True)
        bad = np.isnan(pos).any(axis=2) & (conf > 0)
        if bad.any():
            f, v = (int(i) for i in np.argwhere(bad)[0])
            A.fail("tracked_positions", f"NaN at frame {f}, vertex {v} where tracked_confidence is {conf[f, v]:g} "
                                        "(NaN is allowed only where confidence is 0)")
    else:
        m = doc["markers"]
        rest = "markers_rest_xyz" if solid else "markers_rest_uv"
        A.get(rest, ("M", 3 if solid else 2))
        A.get("markers_observed", ("T", "M", m["dim"]), nan_ok=True)
        M = A.dims["M"][0]
        if len(m["names"]) != M:
            raise BundleError(Path(label).with_name(BUNDLE_JSON), "markers.names",
                              f"{len(m['names'])} names, expected M={M} ({rest})")

    if "tetrahedra" in arrays:
        if not solid:
            A.fail("tetrahedra", "only for solid specimens (specimen.kind 'solid')")
        tet = A.get("tetrahedra", (None, 4), "int")
        if len(tet) == 0:
            A.fail("tetrahedra", "no tetrahedra")
        if tet.min() < 0 or tet.max() >= V:
            bad = int(tet.min()) if tet.min() < 0 else int(tet.max())
            A.fail("tetrahedra", f"vertex index {bad} out of range [0, {V}) (V={V} from rest_xyz)")
        s = np.sort(tet, axis=1)
        dup = np.flatnonzero((s[:, 1:] == s[:, :-1]).any(axis=1))
        if dup.size:
            A.fail("tetrahedra", f"tetrahedron {int(dup[0])} repeats a vertex: {tet[dup[0]].tolist()}")

    for p in doc.get("probes", []):
        _check_probe(A, p)

    for c in doc["clips"]:
        key = f"clip/{c['name']}/vertices"
        idx = A.get(key, (None,), "int")
        if len(idx) == 0:
            A.fail(key, "no vertices")
        if idx.min() < 0 or idx.max() >= V:
            bad = int(idx.min()) if idx.min() < 0 else int(idx.max())
            A.fail(key, f"vertex index {bad} out of range [0, {V}) (V={V} from rest_uv)")
        if len(np.unique(idx)) != len(idx):
            A.fail(key, "repeats a vertex")
        key = f"clip/{c['name']}/poses"
        why = _rigid_error(A.get(key, ("T", 4, 4)))
        if why:
            A.fail(key, why)
    for c in doc["cords"]:
        A.get(f"cord/{c['name']}/tension_N", ("T",))
        key = f"cord/{c['name']}/direction"
        bad = _first_non_unit(A.get(key, ("T", 3)))
        if bad:
            A.fail(key, f"frame {bad[0]}: {_not_unit(bad[1])}")

    if "frame_labels" in doc and len(doc["frame_labels"]) != len(t):
        raise BundleError(Path(label).with_name(BUNDLE_JSON), "frame_labels",
                          f"{len(doc['frame_labels'])} labels, expected T={len(t)} (time_s)")
    extra = sorted(set(arrays) - set(A.out))
    if extra:
        A.fail(extra[0], "unexpected array (bundle.json describes no such clip, cord or geometry)")
    return A.out


def _check_probe(A: _Arrays, p: dict) -> None:
    """Arrays probe/<name>/...: tip, unit axis and calibrated force per frame, and the optional
    raw reading with its calibration table (increasing in both columns) and shaft markers."""
    key = f"probe/{p['name']}"
    A.get(f"{key}/tip", ("T", 3))
    bad = _first_non_unit(A.get(f"{key}/axis", ("T", 3)))
    if bad:
        A.fail(f"{key}/axis", f"frame {bad[0]}: {_not_unit(bad[1])}")
    A.get(f"{key}/force_N", ("T",))
    has = set(p["arrays"])
    if "reading" in has:
        A.get(f"{key}/reading", ("T",))
        cal = A.get(f"{key}/calibration", (None, 2))
        if len(cal) < 2:
            A.fail(f"{key}/calibration", f"{len(cal)} rows, expected at least 2 (reading, force N)")
        for col, what in ((0, "reading"), (1, "force")):
            step = np.flatnonzero(np.diff(cal[:, col]) <= 0)
            if step.size:
                i = int(step[0]) + 1
                A.fail(f"{key}/calibration", f"column {col} ({what}) not strictly increasing at row {i} "
                                            f"({cal[i, col]:g} after {cal[i - 1, col]:g})")
    if "shaft_markers" in has:
        A.get(f"{key}/shaft_markers", ("T", 2, 3))


def check_bundle(doc, arrays, folder) -> dict:
    """Validate a bundle given as (bundle.json document, arrays); return float64/int64 arrays."""
    folder = Path(folder)
    _check_doc(doc, folder / BUNDLE_JSON)
    return _check_arrays(doc, arrays, folder / ARRAYS_NPZ)


# --- conversion between the folder form and the dataclasses ------------------------

def _vec(x):
    return None if x is None else np.asarray(x, dtype=np.float64)


def bundle_to_doc(bundle: Bundle, folder="<bundle>") -> tuple[dict, dict]:
    """The (bundle.json document, arrays.npz arrays) of an in-memory Bundle, unchecked."""
    if (bundle.tracked is None) == (bundle.markers is None):
        raise BundleError(Path(folder) / BUNDLE_JSON, "geometry",
                          "a bundle holds exactly one of tracked or markers geometry")
    solid = bundle.specimen.get("kind") == "solid"
    doc = {
        "format": "ddsim.bundle", "version": 1, "units": dict(bundle.units),
        "specimen": dict(bundle.specimen), "experiment": dict(bundle.experiment),
        "gravity": bundle.gravity, "noise": dict(bundle.noise),
        "clips": [{"name": c.name, "shape": c.shape, "mass_kg": c.mass_kg} for c in bundle.clips],
        "cords": [{"name": c.name, "clip": c.clip} for c in bundle.cords],
        "supports": [_support_doc(s, solid) for s in bundle.supports],
        "geometry": "tracked" if bundle.tracked is not None else "markers",
    }
    arrays = {"rest_xyz": bundle.rest_xyz, "triangles": bundle.triangles, "time_s": bundle.time_s}
    if bundle.rest_uv is not None:
        arrays["rest_uv"] = bundle.rest_uv
    if bundle.tetrahedra is not None:
        arrays["tetrahedra"] = bundle.tetrahedra
    if bundle.probes:
        doc["probes"] = [_probe_doc(p) for p in bundle.probes]
    for p in bundle.probes:
        arrays.update({f"probe/{p.name}/{k}": v for k, v in _probe_arrays(p).items()})
    if bundle.tracked is not None:
        arrays["tracked_positions"] = bundle.tracked.positions
        arrays["tracked_confidence"] = bundle.tracked.confidence
    else:
        m = bundle.markers
        observed = np.asarray(m.observed)
        doc["markers"] = {"names": list(m.names), "dim": int(observed.shape[-1]) if observed.ndim else 0}
        if m.plane_origin is not None:
            doc["markers"]["plane_origin"] = m.plane_origin
        if m.plane_axes is not None:
            doc["markers"]["plane_axes"] = m.plane_axes
        arrays["markers_observed"] = observed
        if m.rest_uv is not None:
            arrays["markers_rest_uv"] = m.rest_uv
        if m.rest_xyz is not None:
            arrays["markers_rest_xyz"] = m.rest_xyz
    for c in bundle.clips:
        arrays[f"clip/{c.name}/vertices"], arrays[f"clip/{c.name}/poses"] = c.vertices, c.poses
    for c in bundle.cords:
        arrays[f"cord/{c.name}/tension_N"], arrays[f"cord/{c.name}/direction"] = c.tension_N, c.direction
    if bundle.frame_labels is not None:
        doc["frame_labels"] = list(bundle.frame_labels)
    if bundle.meta:
        doc["meta"] = bundle.meta
    return to_jsonable(doc), arrays


def _support_doc(s: Support, solid: bool) -> dict:
    """A support's JSON; `mode` is written for solids and whenever it is not the default."""
    out = {k: v for k, v in (("type", s.type), ("point", s.point), ("normal", s.normal),
                             ("edge_point", s.edge_point), ("edge_normal", s.edge_normal)) if v is not None}
    if solid or s.mode != "contact":
        out["mode"] = s.mode
    return out


def _probe_arrays(p: Probe) -> dict:
    out = {"tip": p.tip, "axis": p.axis, "force_N": p.force_N}
    for k in PROBE_OPTIONAL:
        if getattr(p, k) is not None:
            out[k] = getattr(p, k)
    return out


def _probe_doc(p: Probe) -> dict:
    doc = {"name": p.name, "radius_m": float(p.radius_m),
           "arrays": [k for k in PROBE_OPTIONAL if getattr(p, k) is not None]}
    doc.update(p.info)
    return doc


def bundle_from_doc(doc: dict, arrays: dict) -> Bundle:
    """The in-memory Bundle of a checked (document, arrays) pair."""
    tracked = markers = None
    if doc["geometry"] == "tracked":
        tracked = Tracked(arrays["tracked_positions"], arrays["tracked_confidence"])
    else:
        m = doc["markers"]
        markers = Markers(arrays.get("markers_rest_uv"), arrays["markers_observed"], list(m["names"]),
                          _vec(m.get("plane_origin")), _vec(m.get("plane_axes")), arrays.get("markers_rest_xyz"))
    probes = []
    for p in doc.get("probes", []):
        key = f"probe/{p['name']}/"
        info = {k: v for k, v in p.items() if k not in ("name", "radius_m", "arrays")}
        probes.append(Probe(p["name"], float(p["radius_m"]), arrays[key + "tip"], arrays[key + "axis"],
                            arrays[key + "force_N"], *(arrays.get(key + k) for k in PROBE_OPTIONAL), info=info))
    return Bundle(
        specimen=dict(doc["specimen"]), experiment=dict(doc["experiment"]),
        rest_uv=arrays.get("rest_uv"), rest_xyz=arrays["rest_xyz"], triangles=arrays["triangles"],
        time_s=arrays["time_s"], gravity=_vec(doc["gravity"]), noise=dict(doc["noise"]),
        clips=[Clip(c["name"], arrays[f"clip/{c['name']}/vertices"], arrays[f"clip/{c['name']}/poses"],
                    c["shape"], c["mass_kg"]) for c in doc["clips"]],
        cords=[Cord(c["name"], c["clip"], arrays[f"cord/{c['name']}/tension_N"],
                    arrays[f"cord/{c['name']}/direction"]) for c in doc["cords"]],
        supports=[Support(s["type"], _vec(s["point"]), _vec(s["normal"]), _vec(s.get("edge_point")),
                          _vec(s.get("edge_normal")), s.get("mode", "contact")) for s in doc["supports"]],
        tracked=tracked, markers=markers, probes=probes, tetrahedra=arrays.get("tetrahedra"),
        frame_labels=list(doc["frame_labels"]) if "frame_labels" in doc else None,
        units=dict(doc["units"]), meta=dict(doc.get("meta", {})),
    )


# --- public API ---------------------------------------------------------------------

def read_bundle(path) -> Bundle:
    """Read and validate the bundle folder `path`; raises BundleError naming file and field."""
    folder = Path(path)
    if not folder.is_dir():
        raise BundleError(path, "", "not a bundle folder (expected a directory holding "
                                    f"{BUNDLE_JSON} and {ARRAYS_NPZ})")
    doc = load_json(folder / BUNDLE_JSON, BundleError)
    _check_doc(doc, folder / BUNDLE_JSON)
    arrays = _check_arrays(doc, load_npz(folder / ARRAYS_NPZ, BundleError), folder / ARRAYS_NPZ)
    return bundle_from_doc(doc, arrays)


def validate_bundle(path) -> None:
    """Raise BundleError if the folder `path` is not a valid bundle."""
    read_bundle(path)


def write_bundle(path, bundle: Bundle) -> None:
    """Validate `bundle`, then write it as the folder `path` atomically (replacing an old one)."""
    doc, arrays = bundle_to_doc(bundle, path)
    arrays = check_bundle(doc, arrays, path)
    with atomic_dir(path) as tmp:
        atomic_write_json(tmp / BUNDLE_JSON, doc)
        atomic_savez(tmp / ARRAYS_NPZ, **arrays)


def find_bundles(folder) -> list[Path]:
    """The bundle subfolders (holding bundle.json) of a `measured:` folder, sorted by name."""
    return sorted(p.parent for p in Path(folder).glob(f"*/{BUNDLE_JSON}"))


def describe_bundle(bundle: Bundle) -> str:
    """One line for people: 'experiment stretch_warp, 40 frames, 625 vertices, tracked'."""
    geometry = "tracked"
    if bundle.markers is not None:
        geometry = f"{bundle.markers.observed.shape[1]} markers ({bundle.markers.observed.shape[-1]}D)"
    probes = f", {len(bundle.probes)} probe{'s' * (len(bundle.probes) != 1)}" if bundle.probes else ""
    return (f"experiment {bundle.experiment['name']}, {bundle.n_frames} frames, "
            f"{len(bundle.rest_xyz)} vertices, {geometry}{probes}")
