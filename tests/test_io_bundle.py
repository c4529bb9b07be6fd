"""Measurement bundle folder format: round trips, and each malformation named by file and field."""
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ddsim.io import (Bundle, BundleError, Clip, Cord, Markers, Support, Tracked, read_bundle,
                      validate_bundle, write_bundle)
from ddsim.io.atomic import atomic_dir

ROOT = Path(__file__).resolve().parents[1]
T, N = 4, 5                      # frames; grid of N x N vertices


def grid(n=N, size=0.1):
    u, v = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n), indexing="xy")
    uv = np.column_stack([u.ravel(), v.ravel()])
    tris = []
    for j in range(n - 1):
        for i in range(n - 1):
            a = j * n + i
            tris += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return uv, np.array(tris)


def translation(x):
    P = np.eye(4)
    P[:3, 3] = x
    return P


def make_bundle(markers=False) -> Bundle:
    uv, tris = grid()
    xyz = np.column_stack([uv, np.zeros(len(uv))])
    stretch = np.linspace(0, 0.01, T)
    clip = Clip("right", np.arange(N - 1, N * N, N),
                np.stack([translation([s, 0, 0]) for s in stretch]), "bar", 0.002)
    cord = Cord("right", "right", np.linspace(0, 1.5, T), np.tile([1.0, 0, 0], (T, 1)))
    b = Bundle(
        specimen={"name": "gray-interlock", "kind": "cloth", "warp_angle_rad": 0.0,
                  "areal_density_kg_m2": 0.2, "thickness_m": 5e-4},
        experiment={"name": "stretch_warp", "type": "stretch", "role": "fit", "direction": "warp"},
        rest_uv=uv, rest_xyz=xyz, triangles=tris, time_s=np.arange(T) * 0.5,
        gravity=np.array([0, 0, -9.81]), noise={"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005},
        clips=[clip], cords=[cord],
        supports=[Support("plane", np.zeros(3), np.array([0, 0, 1.0]), np.array([0.1, 0, 0]), np.array([1.0, 0, 0]))],
        frame_labels=["load"] * (T - 1) + ["unload"], meta={"source": "test"},
    )
    if markers:
        obs = np.random.default_rng(0).uniform(0, 0.1, (T, 3, 2))
        obs[1, 2] = np.nan
        b.markers = Markers(uv[[0, 12, 24]], obs, ["a", "b", "c"], np.zeros(3), np.eye(3)[:2])
    else:
        pos = np.stack([xyz + [s, 0, 0] * uv[:, :1] / 0.1 for s in stretch])
        conf = np.ones((T, N * N))
        pos[2, 7], conf[2, 7] = np.nan, 0.0
        b.tracked = Tracked(pos, conf)
    return b


def assert_same(a, b):
    """Field-by-field equality of two dataclass trees holding arrays (NaN == NaN)."""
    if dataclasses.is_dataclass(a):
        assert type(a) is type(b)
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name))
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            assert_same(x, y)
    elif isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        np.testing.assert_array_equal(np.asarray(a, float), np.asarray(b, float))
    else:
        assert a == b


@pytest.fixture
def folder(tmp_path):
    path = tmp_path / "measured" / "stretch_warp"
    write_bundle(path, make_bundle())
    return path


def edit_json(folder, change):
    doc = json.loads((folder / "bundle.json").read_text())
    change(doc)
    (folder / "bundle.json").write_text(json.dumps(doc))


def edit_npz(folder, change):
    with np.load(folder / "arrays.npz") as z:
        arrays = dict(z)
    change(arrays)
    np.savez(folder / "arrays.npz", **arrays)


def fails(folder, *fragments):
    with pytest.raises(BundleError) as e:
        validate_bundle(folder)
    for fragment in fragments:
        assert fragment in str(e.value), str(e.value)
    return e.value


# --- round trips ---------------------------------------------------------------

def test_tracked_round_trip(folder):
    assert sorted(p.name for p in folder.iterdir()) == ["arrays.npz", "bundle.json"]
    assert_same(read_bundle(folder), make_bundle())


def test_markers_round_trip_with_missing_markers(tmp_path):
    b = make_bundle(markers=True)
    write_bundle(tmp_path / "m", b)
    back = read_bundle(tmp_path / "m")
    assert back.tracked is None and back.markers.observed.shape == (T, 3, 2)
    assert np.isnan(back.markers.observed[1, 2]).all()
    assert_same(back, b)


def test_rewrite_is_byte_identical_and_replaces(folder):
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    write_bundle(folder, make_bundle())
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert sorted(p.name for p in folder.parent.iterdir()) == ["stretch_warp"]   # no temp leftovers


def test_write_validates_first(tmp_path):
    b = make_bundle()
    b.cords[0].clip = "left"
    with pytest.raises(BundleError, match=r"bundle.json: cords\[0\].clip: 'left' names no clip"):
        write_bundle(tmp_path / "x", b)
    assert not (tmp_path / "x").exists()


# --- malformations ---------------------------------------------------------------

def test_missing_field(folder):
    edit_json(folder, lambda d: d["noise"].pop("force_rel"))
    e = fails(folder, "bundle.json: noise.force_rel: missing field")
    assert e.field == "noise.force_rel" and e.path.endswith("bundle.json")


def test_schema_bound_names_field_path(folder):
    edit_json(folder, lambda d: d["noise"].update(position_m=-0.1))
    fails(folder, "bundle.json: noise.position_m: -0.1 is less than the minimum of 0")


def test_cloth_needs_positive_density(folder):
    edit_json(folder, lambda d: d["specimen"].update(areal_density_kg_m2=0))
    fails(folder, "bundle.json: specimen.areal_density_kg_m2:")


def test_wrong_shape(folder):
    edit_npz(folder, lambda a: a.update(tracked_positions=a["tracked_positions"][:, :, :2]))
    fails(folder, "arrays.npz: tracked_positions: shape (4, 25, 2), expected (T, V, 3) "
                  "with T=4 (time_s), V=25 (rest_uv)")


def test_nan_where_confidence_positive(folder):
    def change(a):
        a["tracked_positions"][1, 3, 0] = np.nan
    edit_npz(folder, change)
    fails(folder, "arrays.npz: tracked_positions: NaN at frame 1, vertex 3 where tracked_confidence is 1")


def test_nan_elsewhere(folder):
    def change(a):
        a["rest_xyz"][2, 1] = np.nan
    edit_npz(folder, change)
    fails(folder, "arrays.npz: rest_xyz: nan at index (2, 1)")


def test_wrong_units(folder):
    edit_json(folder, lambda d: d["units"].update(length="mm"))
    fails(folder, "bundle.json: units.length: wrong units: units.length is 'mm', expected 'm'")


def test_millimetre_rest_uv(folder):
    edit_npz(folder, lambda a: a.update(rest_uv=a["rest_uv"] * 1000))
    fails(folder, "arrays.npz: rest_uv:", "looks like millimetres")


def test_tiny_rest_uv(folder):
    edit_npz(folder, lambda a: a.update(rest_uv=a["rest_uv"] / 1000))
    fails(folder, "arrays.npz: rest_uv:", "below 1 mm")


def test_truncated_bundle_json(folder):
    text = (folder / "bundle.json").read_text()
    (folder / "bundle.json").write_text(text[: len(text) // 2])
    fails(folder, "bundle.json: not valid JSON", "truncated")


@pytest.mark.parametrize("damage", ["truncate", "garble"])
def test_corrupt_arrays_npz(folder, damage):
    data = bytearray((folder / "arrays.npz").read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    else:
        mid = len(data) // 2
        data[mid:mid + 64] = b"\xff" * 64
    (folder / "arrays.npz").write_bytes(bytes(data))
    fails(folder, "arrays.npz: cannot read")


def test_missing_files(folder):
    (folder / "arrays.npz").unlink()
    fails(folder, "arrays.npz: missing file")
    fails(folder / "nowhere", "not a bundle folder")


def test_cord_names_missing_clip(folder):
    edit_json(folder, lambda d: d["cords"][0].update(clip="left"))
    fails(folder, "bundle.json: cords[0].clip: 'left' names no clip (clips: right)")


def test_non_rigid_clip_pose(folder):
    def change(a):
        a["clip/right/poses"][2, 0, 0] = 1.01
    edit_npz(folder, change)
    fails(folder, "arrays.npz: clip/right/poses: frame 2: not rigid")


def test_reflected_clip_pose(folder):
    def change(a):
        a["clip/right/poses"][1, 2, 2] = -1.0
    edit_npz(folder, change)
    fails(folder, "arrays.npz: clip/right/poses: frame 1: not rigid, rotation determinant is -1")


def test_non_unit_direction(folder):
    def change(a):
        a["cord/right/direction"][3] = [1.0, 0.1, 0.0]
    edit_npz(folder, change)
    fails(folder, "arrays.npz: cord/right/direction: frame 3: length 1.00498756, expected unit length")


def test_non_increasing_time(folder):
    edit_npz(folder, lambda a: a.update(time_s=np.array([0.0, 0.5, 0.5, 1.0])))
    fails(folder, "arrays.npz: time_s: not strictly increasing at index 2")


def test_triangle_and_clip_index_range(folder):
    def change(a):
        a["triangles"][0, 0] = 25
    edit_npz(folder, change)
    fails(folder, "arrays.npz: triangles: vertex index 25 out of range [0, 25)")


def test_clip_vertex_range(folder):
    edit_npz(folder, lambda a: a.update({"clip/right/vertices": np.array([4, 30])}))
    fails(folder, "arrays.npz: clip/right/vertices: vertex index 30 out of range [0, 25)")


def test_non_unit_support_normal(folder):
    edit_json(folder, lambda d: d["supports"][0].update(normal=[0, 0, 2]))
    fails(folder, "bundle.json: supports[0].normal: length 2")


def test_unexpected_array(folder):
    edit_npz(folder, lambda a: a.update({"clip/left/poses": a["clip/right/poses"]}))
    fails(folder, "arrays.npz: clip/left/poses: unexpected array")


def test_no_pickle(folder):
    edit_npz(folder, lambda a: a.update(time_s=np.array([0.0, "x", None, 1], dtype=object)))
    fails(folder, "arrays.npz: cannot read", "allow_pickle")


# --- atomic writes -----------------------------------------------------------------

def test_atomic_dir_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "bundle.json").write_text("{}")
            raise RuntimeError("killed midway")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_keeps_old_folder_on_error(folder):
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    with pytest.raises(RuntimeError):
        with atomic_dir(folder) as tmp:
            (tmp / "bundle.json").write_text("{}")
            raise RuntimeError("killed midway")
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert [p.name for p in folder.parent.iterdir()] == ["stretch_warp"]


def test_write_bundle_failing_midway_keeps_old(folder, monkeypatch):
    import ddsim.io.bundle_io as bio

    def boom(path, **arrays):
        raise OSError("disk full")
    monkeypatch.setattr(bio, "atomic_savez", boom)
    with pytest.raises(OSError):
        write_bundle(folder, make_bundle())
    validate_bundle(folder)
    assert [p.name for p in folder.parent.iterdir()] == ["stretch_warp"]


# --- command line -----------------------------------------------------------------

def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "ddsim.io", "validate", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)})


def test_cli_ok_and_failure(folder, tmp_path):
    r = run_cli(folder)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"{folder}: ok (experiment stretch_warp, 4 frames, 25 vertices, tracked)"

    bad = tmp_path / "measured" / "shear"
    write_bundle(bad, make_bundle())
    edit_json(bad, lambda d: d["units"].update(length="mm"))
    r = run_cli(folder, bad)
    assert r.returncode == 1
    assert f"{folder}: ok" in r.stdout
    assert "shear/bundle.json: units.length: wrong units" in r.stderr

    r = run_cli(tmp_path / "measured")        # a measured: folder stands for its bundles
    assert r.returncode == 1 and "stretch_warp: ok" in r.stdout
