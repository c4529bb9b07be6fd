"""Stage tetrahedralize: tet quality measures, canonical order and checksum, the edge-length
search, fTetWild on a closed surface (quality bounds, volume, element count, seeded reruns), the
tet.vtu reader/writer, and the CLI on solid bundles (a rerun writes the same bytes)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ddsim import fetwild_seed
from ddsim import tetrahedralize as tz
from ddsim.io import TetError, read_tet, write_bundle, write_tet
from ddsim.io.bundle import Bundle, Markers, Probe, Support

REGULAR = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) * 0.01


def box(n=6, size=(0.12, 0.12, 0.06)):
    """A closed, outward triangulated box surface (n x n quads per face side) on z = 0."""
    import pyvista as pv
    b = pv.Box(bounds=(-size[0] / 2, size[0] / 2, -size[1] / 2, size[1] / 2, 0, size[2]), level=n).triangulate()
    b = b.clean()
    tris = b.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    xyz = np.asarray(b.points, float)
    if tz.enclosed_volume(xyz, tris) < 0:
        tris = tris[:, [0, 2, 1]]
    return xyz, tris


def test_quality_of_regular_and_sliver_tetrahedra():
    t = tz.orient(REGULAR, np.array([[0, 1, 2, 3]]))
    assert tz.volumes(REGULAR, t)[0] > 0
    np.testing.assert_allclose(np.degrees(tz.dihedral_angles(REGULAR, t)), np.degrees(np.arccos(1 / 3)), atol=1e-9)
    np.testing.assert_allclose(tz.radius_ratio(REGULAR, t), 1.0, atol=1e-12)
    sliver = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-3]], float) * 0.01
    s = tz.orient(sliver, np.array([[0, 1, 2, 3]]))
    q = tz.quality(sliver, s)
    assert q["min_dihedral_deg"] < 1.0 and q["radius_ratio_min"] < 0.01


def test_canonical_order_is_independent_of_numbering():
    xyz, tris = box(2)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (30, 3))
    from scipy.spatial import Delaunay
    tets = tz.orient(pts, Delaunay(pts).simplices)
    p1, t1 = tz.canonical(pts, tets)
    perm = rng.permutation(len(pts))
    inv = np.argsort(perm)
    shuffled = inv[tets][rng.permutation(len(tets))]
    shuffled = shuffled[:, [1, 2, 0, 3]]                    # an even permutation: same orientation
    p2, t2 = tz.canonical(pts[perm], shuffled)
    assert tz.checksum(p1, t1) == tz.checksum(p2, t2)
    assert (tz.volumes(p1, t1) > 0).all() and (t1[:, 0] < t1[:, 1:].min(axis=1)).all()
    assert tz.checksum(p1, t1) != tz.checksum(p1 * (1 + 1e-12), t1)


def test_edge_length_search_reaches_the_target():
    """A deterministic stand-in mesher (count ~ volume / L^3, like fTetWild's) is tuned to the target."""
    xyz, tris = box(2)
    calls = []

    def mesher(x, t, L, eps, coarsen, seed=0):
        calls.append(L)
        n = int(round(0.5 * tz.enclosed_volume(x, t) * 6 * np.sqrt(2) / L ** 3))
        pts = np.vstack([REGULAR + [i * 0.03, 0, 0] for i in range(n)])
        return pts, np.arange(4 * n).reshape(n, 4)[:, [0, 1, 2, 3]]

    pts, tets, info = tz.tetrahedralize(xyz, tris, 500, tolerance_rel=0.02, mesher=mesher)
    assert info["within_tolerance"] and abs(len(tets) - 500) <= 10
    assert len(calls) <= 3 and info["tries"][-1]["elements"] == len(tets)


@pytest.fixture(scope="module")
def meshed():
    xyz, tris = box(3)
    return xyz, tris, [tz.tetrahedralize(xyz, tris, 1805, tolerance_rel=0.15) for _ in range(2)]


def test_fetwild_mesh_quality_volume_and_count(meshed):
    xyz, tris, runs = meshed
    for pts, tets, info in runs:
        q = tz.quality(pts, tets)
        assert info["within_tolerance"] and info["quality_ok"], info
        assert (tz.volumes(pts, tets) > 0).all()
        assert q["min_dihedral_deg"] > 5.0 and q["radius_ratio_mean"] > 0.6 and q["radius_ratio_min"] > 0.05, q
        np.testing.assert_allclose(q["volume_m3"], 0.12 * 0.12 * 0.06, rtol=5e-3)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        np.testing.assert_allclose(lo, xyz.min(axis=0), atol=2e-4)
        np.testing.assert_allclose(hi, xyz.max(axis=0), atol=2e-4)


def test_fetwild_reruns_give_the_same_bytes_and_the_seed_matters(meshed):
    """fTetWild seeds itself from std::random_device (its issue #72); seeded, and in a forked child,
    two runs in one process (after other fTetWild runs) give the same bytes, another seed another mesh."""
    assert fetwild_seed.check() is None          # this build (pytetwild 0.4.2) can be seeded
    xyz, tris, (a, b) = meshed
    assert tz.checksum(*a[:2]) == tz.checksum(*b[:2])
    untimed = [[{k: v for k, v in t.items() if k != "seconds"} for t in r[2]["tries"]] for r in (a, b)]
    assert untimed[0] == untimed[1]
    info = a[2]
    same = tz.canonical(*tz.fetwild(xyz, tris, info["edge_length_m"], info["epsilon_rel"], info["coarsen"], seed=0))
    other = tz.canonical(*tz.fetwild(xyz, tris, info["edge_length_m"], info["epsilon_rel"], info["coarsen"], seed=1))
    assert tz.checksum(*same) == tz.checksum(*a[:2])
    assert tz.checksum(*other) != tz.checksum(*a[:2])
    np.testing.assert_allclose(tz.volumes(*other).sum(), tz.volumes(*a[:2]).sum(), rtol=2e-3)


def _raises():
    raise KeyError("from the child")


def _segfaults():
    import faulthandler
    import signal
    faulthandler.disable()          # pytest's traceback of the child's crash is noise here
    os.kill(os.getpid(), signal.SIGSEGV)


def test_a_child_run_hands_back_results_errors_and_crashes():
    assert tz.in_child(np.arange, 3).tolist() == [0, 1, 2]
    with pytest.raises(KeyError, match="from the child"):
        tz.in_child(_raises)
    with pytest.raises(RuntimeError, match="_segfaults died in its child process .*signal 11"):
        tz.in_child(_segfaults)


def test_tet_file_round_trip_and_pyvista(tmp_path, meshed):
    import pyvista as pv
    pts, tets, _ = meshed[2][0]
    write_tet(tmp_path / "a.vtu", pts, tets, cell_data={"quality": tz.radius_ratio(pts, tets)})
    m = read_tet(tmp_path / "a.vtu")
    np.testing.assert_array_equal(m.points, pts)
    np.testing.assert_array_equal(m.tets, tets)
    write_tet(tmp_path / "b.vtu", m.points, m.tets, cell_data=m.cell_data)
    assert (tmp_path / "a.vtu").read_bytes() == (tmp_path / "b.vtu").read_bytes()
    g = pv.read(tmp_path / "a.vtu")
    assert g.n_cells == len(tets) and set(np.unique(g.celltypes)) == {10}
    np.testing.assert_allclose(g.volume, tz.volumes(pts, tets).sum(), rtol=1e-9)


@pytest.mark.parametrize("break_it,field,words", [
    (lambda t: t.replace("<Piece", "<Peace").replace("</Piece", "</Peace"), "Piece", ["0 pieces"]),
    (lambda t: t[: len(t) // 2], "", ["truncated"]),
    (lambda t: t.replace('Name="types" NumberOfComponents="1" format="ascii">\n10', 'Name="types" NumberOfComponents="1" format="ascii">\n12'),
     "Cells.types", ["cell 0", "type 12"]),
])
def test_bad_tet_files_name_file_and_field(tmp_path, break_it, field, words):
    t = tz.orient(REGULAR, np.array([[0, 1, 2, 3]]))
    write_tet(tmp_path / "m.vtu", REGULAR, t)
    (tmp_path / "m.vtu").write_text(break_it((tmp_path / "m.vtu").read_text()))
    with pytest.raises(TetError) as err:
        read_tet(tmp_path / "m.vtu")
    assert err.value.field == field and str(err.value).startswith(str(tmp_path / "m.vtu"))
    for w in words:
        assert w in str(err.value)


def test_writer_refuses_inverted_and_millimetre_meshes(tmp_path):
    with pytest.raises(TetError, match="Cells: tetrahedron 0 has volume"):
        write_tet(tmp_path / "m.vtu", REGULAR, np.array([[0, 2, 1, 3]]) if tz.volumes(REGULAR, np.array([[0, 1, 2, 3]]))[0] > 0
                  else np.array([[0, 1, 2, 3]]))
    with pytest.raises(TetError, match="Points: .*millimetres"):
        write_tet(tmp_path / "m.vtu", REGULAR * 1e5, tz.orient(REGULAR, np.array([[0, 1, 2, 3]])))
    assert not (tmp_path / "m.vtu").exists()


def solid_bundle(xyz, tris, name="poke_01"):
    T = 2
    axis = np.tile([0.0, 0.0, -1.0], (T, 1))
    tip = np.array([[0, 0, 0.065], [0, 0, 0.055]])
    return Bundle(
        specimen={"name": "box", "kind": "solid", "thickness_m": 0.06},
        experiment={"name": name, "type": "probe", "role": "fit"},
        rest_uv=None, rest_xyz=xyz, triangles=tris, time_s=np.arange(T, dtype=float),
        gravity=np.array([0, 0, -9.81]), noise={"position_m": 3e-4, "force_rel": 0.02, "force_offset_N": 0.0},
        supports=[Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="contact")],
        markers=Markers(None, np.tile(xyz[:3], (T, 1, 1)), ["a", "b", "c"], rest_xyz=xyz[:3]),
        probes=[Probe("probe", 0.01, tip, axis, np.array([0.0, 1.0]))])


def test_cli_on_solid_bundles(tmp_path):
    xyz, tris = box(3)
    for n in ("poke_01", "poke_02"):
        write_bundle(tmp_path / n, solid_bundle(xyz, tris, n))
    out = tmp_path / "res"
    cmd = [sys.executable, "-m", "ddsim", "tetrahedralize", "--tet-config", json.dumps({"elements": 1805, "tolerance_rel": 0.25}),
           "--out", str(out / "tet.vtu"), "--quality", str(out / "tet.quality.json"),
           "--plot", str(out / "plots" / "tet.png"), str(tmp_path / "poke_01"), str(tmp_path / "poke_02")]
    env = {"OMP_NUM_THREADS": "1", "PATH": "", "PYTHONPATH": str(Path(tz.__file__).parents[1])}
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert not list(tmp_path.glob("*.stl"))           # fTetWild's scratch file stays out of the cwd
    report = json.loads((out / "tet.quality.json").read_text())
    m = read_tet(out / "tet.vtu")
    assert report["elements"] == len(m.tets) and report["checksum_sha256"] == tz.checksum(m.points, m.tets)
    assert report["reproducible"] is True and report["seed"] == 0 and report["min_dihedral_deg"] > 5
    assert (out / "plots" / "tet.png").stat().st_size > 10_000
    first = (out / "tet.vtu").read_bytes()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path, env=env)
    assert proc.returncode == 0, proc.stderr
    assert (out / "tet.vtu").read_bytes() == first          # the stage rerun: the same mesh
    assert json.loads((out / "tet.quality.json").read_text())["checksum_sha256"] == report["checksum_sha256"]
    # bundles with different rest surfaces are refused, naming the field
    write_bundle(tmp_path / "poke_03", solid_bundle(xyz * 1.01, tris, "poke_03"))
    proc = subprocess.run(cmd[:-2] + [str(tmp_path / "poke_01"), str(tmp_path / "poke_03")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "rest_xyz" in proc.stderr and "poke_03" in proc.stderr
