"""Solid measurement bundles (kind "solid"): round trips, and each malformation named by file and field."""
import dataclasses
import json

import numpy as np
import pytest

from ddsim.io import (Bundle, BundleError, Clip, Markers, Probe, Support, describe_bundle, read_bundle,
                      validate_bundle, write_bundle)
from ddsim.io.atomic import atomic_savez
from ddsim.io.bundle_io import load_npz

T, M = 4, 5


def box_surface(size=(0.12, 0.12, 0.06)):
    """The 8 corners and 12 outward triangles of a box on the plate z = 0 (m)."""
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float) * size
    c[:, :2] -= np.array(size[:2]) / 2
    tris = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return c, tris


def make_solid(glued=False) -> Bundle:
    xyz, tris = box_surface()
    rng = np.random.default_rng(1)
    rest = np.column_stack([rng.uniform(-0.05, 0.05, (M, 2)), np.full(M, 0.06)])
    obs = rest[None] + 3e-4 * rng.standard_normal((T, M, 3))
    obs[2, 1] = np.nan
    axis = np.tile([0.0, 0.0, -1.0], (T, 1))
    tip = np.array([0.0, 0.0, 0.065]) + np.linspace(0, 0.01, T)[:, None] * axis
    shaft = tip[:, None, :] - np.array([0.06, 0.16])[None, :, None] * axis[:, None, :]
    reading = np.array([0.0, 500.0, 700.0, 800.0])
    table = np.array([[0.0, 0.0], [300.0, 0.5], [600.0, 2.0], [900.0, 10.0]])
    probe = Probe("probe", 0.01, tip, axis, np.array([0.0, 1.1, 3.4, 6.0]), reading, table, shaft,
                  info={"reading_units": "counts", "shaft_marker_offsets_m": [0.06, 0.16]})
    b = Bundle(
        specimen={"name": "pillow", "kind": "solid", "thickness_m": 0.06, "density_kg_m3": 40.0},
        experiment={"name": "poke_01", "type": "probe", "role": "fit", "site_m": [0.0, 0.0]},
        rest_uv=None, rest_xyz=xyz, triangles=tris, time_s=np.arange(T) * 2.0,
        gravity=np.array([0, 0, -9.81]), noise={"position_m": 3e-4, "force_rel": 0.02, "force_offset_N": 0.01},
        markers=Markers(None, obs, [f"m{i}" for i in range(M)], rest_xyz=rest), probes=[probe],
        frame_labels=["rest", "d1", "d2", "d3"], meta={"source": "test"},
    )
    if glued:
        b.clips = [Clip("skull", np.array([0, 2, 4, 6]), np.broadcast_to(np.eye(4), (T, 4, 4)).copy(), "surface")]
    else:
        b.supports = [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="sliding")]
    return b


@pytest.mark.parametrize("glued", [False, True], ids=["plate", "skull"])
def test_solid_round_trip(tmp_path, glued):
    b = make_solid(glued)
    write_bundle(tmp_path / "poke_01", b)
    r = read_bundle(tmp_path / "poke_01")
    assert r.rest_uv is None and r.specimen["kind"] == "solid"
    np.testing.assert_array_equal(r.rest_xyz, b.rest_xyz)
    np.testing.assert_array_equal(r.markers.rest_xyz, b.markers.rest_xyz)
    assert r.markers.rest_uv is None and np.isnan(r.markers.observed[2, 1]).all()
    p, q = r.probes[0], b.probes[0]
    assert p.name == "probe" and p.radius_m == 0.01 and p.info == q.info
    for k in ("tip", "axis", "force_N", "reading", "calibration", "shaft_markers"):
        np.testing.assert_array_equal(getattr(p, k), getattr(q, k))
    if glued:
        assert r.clips[0].shape == "surface" and r.supports == []
    else:
        assert r.supports[0].mode == "sliding"
    assert describe_bundle(r) == "experiment poke_01, 4 frames, 8 vertices, 5 markers (3D), 1 probe"
    # the same content gives the same bytes
    write_bundle(tmp_path / "again", r)
    for f in ("bundle.json", "arrays.npz"):
        assert (tmp_path / "poke_01" / f).read_bytes() == (tmp_path / "again" / f).read_bytes()


def test_probe_without_optional_arrays_and_with_tetrahedra(tmp_path):
    b = make_solid()
    p = b.probes[0]
    b.probes = [Probe(p.name, p.radius_m, p.tip, p.axis, p.force_N)]
    b.tetrahedra = np.array([[0, 1, 2, 4], [1, 3, 2, 7]])
    write_bundle(tmp_path / "b", b)
    r = read_bundle(tmp_path / "b")
    assert r.probes[0].reading is None and r.probes[0].calibration is None
    np.testing.assert_array_equal(r.tetrahedra, b.tetrahedra)
    assert json.loads((tmp_path / "b" / "bundle.json").read_text())["probes"][0]["arrays"] == []


def written(tmp_path, b=None):
    path = tmp_path / "poke_01"
    write_bundle(path, b or make_solid())
    return path, json.loads((path / "bundle.json").read_text()), load_npz(path / "arrays.npz")


def rewrite(path, doc=None, arrays=None):
    if doc is not None:
        (path / "bundle.json").write_text(json.dumps(doc))
    if arrays is not None:
        (path / "arrays.npz").unlink()
        atomic_savez(path / "arrays.npz", **arrays)


def fails(path, file, field, *words):
    with pytest.raises(BundleError) as err:
        validate_bundle(path)
    msg = str(err.value)
    assert err.value.path.endswith(file) and err.value.field == field, msg
    assert msg.startswith(str(path / file)), msg
    for w in words:
        assert w in msg, msg
    return msg


def test_missing_probe_field(tmp_path):
    path, doc, _ = written(tmp_path)
    del doc["probes"][0]["radius_m"]
    rewrite(path, doc)
    fails(path, "bundle.json", "probes[0].radius_m", "missing field")


def test_missing_probe_array(tmp_path):
    path, _, arrays = written(tmp_path)
    del arrays["probe/probe/force_N"]
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/probe/force_N", "missing array")


def test_probe_array_of_wrong_shape(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["probe/probe/tip"] = arrays["probe/probe/tip"][:, :2]
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/probe/tip", "shape (4, 2)", "expected (T, 3)", "T=4")


def test_nan_in_force(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["probe/probe/force_N"][2] = np.nan
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/probe/force_N", "nan", "finite")


def test_non_unit_axis(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["probe/probe/axis"][1] *= 1.01
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/probe/axis", "frame 1", "unit length")


def test_rest_surface_in_millimetres(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["rest_xyz"] = arrays["rest_xyz"] * 1000
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "rest_xyz", "millimetres")


def test_probe_radius_in_millimetres(tmp_path):
    path, doc, _ = written(tmp_path)
    doc["probes"][0]["radius_m"] = 10.0
    rewrite(path, doc)
    fails(path, "bundle.json", "probes[0].radius_m", "millimetres")


def test_calibration_not_increasing(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["probe/probe/calibration"][2, 1] = 0.1
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/probe/calibration", "column 1", "row 2")


def test_reading_without_calibration(tmp_path):
    path, doc, _ = written(tmp_path)
    doc["probes"][0]["arrays"] = ["reading", "shaft_markers"]
    rewrite(path, doc)
    fails(path, "bundle.json", "probes[0].arrays", "calibration")


def test_undescribed_probe_array(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["probe/other/tip"] = arrays["probe/probe/tip"]
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "probe/other/tip", "unexpected array")


def test_solid_markers_need_rest_xyz(tmp_path):
    path, _, arrays = written(tmp_path)
    del arrays["markers_rest_xyz"]
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "markers_rest_xyz", "missing array")


def test_solid_has_no_rest_uv(tmp_path):
    path, _, arrays = written(tmp_path)
    arrays["rest_uv"] = arrays["rest_xyz"][:, :2]
    rewrite(path, arrays=arrays)
    fails(path, "arrays.npz", "rest_uv", "solid")


def test_bad_support_mode(tmp_path):
    path, doc, _ = written(tmp_path)
    doc["supports"][0]["mode"] = "glued"
    rewrite(path, doc)
    fails(path, "bundle.json", "supports[0].mode", "glued")


def test_probes_only_on_solids(tmp_path):
    path, doc, _ = written(tmp_path)
    doc["specimen"].update(kind="cloth", warp_angle_rad=0.0, areal_density_kg_m2=0.2)
    rewrite(path, doc)
    fails(path, "bundle.json", "probes[0]", "solid")


def test_tetrahedra_out_of_range(tmp_path):
    b = make_solid()
    b.tetrahedra = np.array([[0, 1, 2, 8]])
    with pytest.raises(BundleError) as err:
        write_bundle(tmp_path / "b", b)
    assert err.value.field == "tetrahedra" and "out of range" in str(err.value)
    assert not (tmp_path / "b").exists()


def test_writer_refuses_a_non_finite_tip(tmp_path):
    b = make_solid()
    tip = b.probes[0].tip.copy()
    tip[1, 2] = np.inf
    b.probes[0] = dataclasses.replace(b.probes[0], tip=tip)
    with pytest.raises(BundleError) as err:
        write_bundle(tmp_path / "b", b)
    assert err.value.field == "probe/probe/tip"
