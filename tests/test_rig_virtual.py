"""rig.virtual: the simulated world behind the virtual rig (small meshes, few frames)."""
from __future__ import annotations

import json
import shutil
import time

import numpy as np
import pytest

from ddsim.io import read_bundle
from rig.virtual import capture, truth_curves
from rig.virtual import materials as M
from rig.virtual import world as W

NOISE = {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005}
QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
EXPERIMENTS = {
    "stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
    "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
    "shear": {"type": "shear", "role": "fit"},
    "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
    "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"},
    "corner_pull_1": {"type": "corner_pull", "variant": 1, "role": "validation"},
    "corner_pull_2": {"type": "corner_pull", "variant": 2, "role": "validation"},
}
CLIPS = {"stretch_warp": ["top", "bottom"], "stretch_weft": ["top", "bottom"],
         "shear": ["upper_right", "lower_right", "lower_left", "upper_left"],
         "bend_warp": ["pusher"], "bend_weft": ["pusher"], "corner_pull_1": ["top", "corner"],
         "corner_pull_2": ["top", "corner_left", "corner_right"]}
CORDS = {"stretch_warp": ["pull"], "stretch_weft": ["pull"], "shear": ["shear"],
         "bend_warp": [], "bend_weft": [], "corner_pull_1": ["corner"], "corner_pull_2": ["left", "right"]}


def spec(experiment="stretch_warp", truth=None, divisions=8, noise=NOISE, cycles=1, frames=2, seed=11, **world):
    return {"name": "specimen-a", "kind": "cloth",
            "world": {"truth": truth if truth is not None else {"synthetic": "stvk_nonlinear"},
                      "divisions": divisions, "seed": seed, "noise": dict(noise),
                      "protocol": {"max_force_N": 1.5, "cycles": cycles, "frames_per_ramp": frames},
                      "effects": [], **world},
            "experiment": {"name": experiment, **EXPERIMENTS[experiment]}}


def run(tmp_path, name="b", **kw):
    out = tmp_path / name
    capture(spec(**kw), out, progress=False)
    return read_bundle(out), out


def arrays(bundle):
    out = {"positions": bundle.tracked.positions, "confidence": bundle.tracked.confidence,
           "rest_uv": bundle.rest_uv, "rest_xyz": bundle.rest_xyz, "triangles": bundle.triangles}
    out.update({f"clip/{c.name}": c.poses for c in bundle.clips})
    out.update({f"cord/{c.name}/T": c.tension_N for c in bundle.cords})
    out.update({f"cord/{c.name}/d": c.direction for c in bundle.cords})
    return out


# --- the bundle -------------------------------------------------------------------------

def test_capture_is_deterministic(tmp_path):
    a, pa = run(tmp_path, "a", experiment="shear")
    b, pb = run(tmp_path, "b", experiment="shear")
    A, B = arrays(a), arrays(b)
    assert A.keys() == B.keys()
    for k in A:
        np.testing.assert_array_equal(A[k], B[k], err_msg=k)
    assert (pa / "bundle.json").read_bytes() == (pb / "bundle.json").read_bytes()
    assert (pa / "arrays.npz").read_bytes() == (pb / "arrays.npz").read_bytes()


def test_seed_and_experiment_change_the_draws(tmp_path):
    a, _ = run(tmp_path, "a")
    b, _ = run(tmp_path, "b", seed=12)
    assert not np.array_equal(a.rest_uv, b.rest_uv)


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_seven_experiments_converge_with_the_expected_structure(tmp_path, name):
    bundle, _ = run(tmp_path, experiment=name, truth="gray-interlock")
    cycles = {"shear": 1, "corner_pull_1": 1, "corner_pull_2": 1}.get(name, 1)
    T = 6 if name.startswith("bend") else 2 * cycles * 2 + 1
    assert bundle.n_frames == T and len(bundle.frame_labels) == T
    np.testing.assert_allclose(np.diff(bundle.time_s), 2.0)
    assert [c.name for c in bundle.clips] == CLIPS[name]
    assert [c.name for c in bundle.cords] == CORDS[name]
    assert bundle.experiment["name"] == name
    assert bundle.specimen["warp_angle_rad"] == 0.0 and bundle.specimen["kind"] == "cloth"
    assert bundle.specimen["areal_density_kg_m2"] == pytest.approx(0.187)
    assert bundle.meta == {"source": "rig.virtual", "world_divisions": 8}
    # geometry: the world's own mesh; NaN exactly under the clips
    under = np.zeros(len(bundle.rest_uv), bool)
    for c in bundle.clips:
        assert len(c.vertices) >= 3
        under[c.vertices] = True
    assert np.all(np.isnan(bundle.tracked.positions[:, under]))
    assert np.all(np.isfinite(bundle.tracked.positions[:, ~under]))
    assert np.all(bundle.tracked.confidence[:, under] == 0) and np.all(bundle.tracked.confidence[:, ~under] == 1)
    if name.startswith("bend"):
        (s,) = bundle.supports
        np.testing.assert_array_equal(s.normal, [0, 0, 1])
        np.testing.assert_array_equal(s.edge_normal, [1, 0, 0])
        # the pusher moves the sample over the edge by the overhangs
        np.testing.assert_allclose(bundle.clip("pusher").poses[:, 0, 3], [0.01, 0.02, 0.035, 0.05, 0.065, 0.08],
                                   atol=5e-4)
    else:
        assert bundle.supports == []


def test_unconverged_frame_raises_with_experiment_and_frame(tmp_path, monkeypatch):
    monkeypatch.setattr(W, "MAX_ITER", 1)
    monkeypatch.setattr(W, "MIN_LOAD_STEP", 0.25)
    with pytest.raises(W.WorldError, match=r"stretch_warp frame \d+"):
        capture(spec(noise=QUIET), tmp_path / "b", progress=False)
    assert not (tmp_path / "b").exists()


def test_effects_are_not_implemented_yet(tmp_path):
    s = spec()
    s["world"]["effects"] = ["hysteresis"]
    with pytest.raises(NotImplementedError, match="hysteresis"):
        capture(s, tmp_path / "b", progress=False)


def test_relative_truth_path_resolves_against_the_current_directory(tmp_path, monkeypatch):
    shutil.copy(M.TABLE_DIR / "camel-ponte-roma.json", tmp_path / "mine.json")
    monkeypatch.chdir(tmp_path)
    bundle, _ = run(tmp_path, truth="mine.json", noise=QUIET)
    assert bundle.specimen["areal_density_kg_m2"] == pytest.approx(0.284)


def test_no_truth_parameter_in_bundle_json(tmp_path):
    truth = {"synthetic": "stvk_nonlinear", "warp": {"knots": [0.0, 0.0437], "values": [123.456, 234.567]},
             "bend_warp": 7.654e-6}
    _, out = run(tmp_path, "syn", truth=truth)
    text = (out / "bundle.json").read_text()
    for needle in ("synthetic", "stvk", "knots", "123.456", "234.567", "0.0437", "7.654", "truth"):
        assert needle not in text, needle
    _, out = run(tmp_path, "wang", truth="gray-interlock")
    text = (out / "bundle.json").read_text()
    table = json.loads((M.TABLE_DIR / "gray-interlock.json").read_text())
    numbers = [f"{v:.6g}" for row in table["stretching"] + table["bending"] for v in row]
    for needle in ["gray-interlock", "interlock", "wang"] + numbers:
        assert needle not in text, needle


# --- the physics ------------------------------------------------------------------------

@pytest.mark.parametrize("truth", [{"synthetic": "stvk_nonlinear"}, "gray-interlock"])
def test_stretch_grows_with_tension_and_unloading_retraces_loading(tmp_path, truth):
    bundle, _ = run(tmp_path, truth=truth, noise=QUIET, cycles=1, frames=3)
    T = bundle.cords[0].tension_N
    z = bundle.clip("bottom").poses[:, 2, 3]
    load = [i for i, l in enumerate(bundle.frame_labels) if l == "load"]
    assert np.all(np.diff(T[load]) > 0) and np.all(np.diff(z[load]) < 0)    # pulled down further
    for i in load:                                                          # same tension, same shape
        j = len(T) - 1 - i
        assert T[j] == pytest.approx(T[i])
        np.testing.assert_allclose(bundle.tracked.positions[j], bundle.tracked.positions[i], atol=1e-7)
    # the cord direction points from the clip to the pulley below
    assert np.all(bundle.cords[0].direction[:, 2] < -0.99)


def test_bend_sample_droops_over_the_edge_and_rests_on_the_table(tmp_path):
    bundle, _ = run(tmp_path, experiment="bend_warp", noise=QUIET)
    x = bundle.tracked.positions
    ok = np.isfinite(x[..., 0])
    depth = np.minimum(-x[..., 0], -x[..., 2])[ok & (x[..., 0] < 0) & (x[..., 2] < 0)]
    assert depth.max() < 2e-3      # the table block holds it: sag ~2e-5 m, ~1 mm at the edge that carries the overhang
    z = x[..., 2][ok & (x[..., 0] < -0.01)]
    assert np.median(np.abs(z)) < 1e-4                        # mostly flat on it (a small lift behind the edge)
    tip = np.nanmin(x[..., 2], axis=1)
    assert np.all(np.diff(tip) < 0) and tip[-1] < -0.03       # droops more as it is pushed out


def test_clamped_bend_turns_its_clamp_and_keeps_its_edge_straight(tmp_path):
    """support: clamp: no table; the clamp's measured pose turns by TILTS_DEG about its front line,
    its edge is a straight mesh row (the rest of the mesh is jittered as before), and the strip
    droops less as the clamp tilts up."""
    from rig.virtual import protocols as Pr
    EXPERIMENTS["clamp_weft"] = {"type": "bend", "direction": "weft", "support": "clamp", "role": "fit"}
    try:
        bundle, _ = run(tmp_path, experiment="clamp_weft", noise=QUIET, divisions=10,
                        truth={"synthetic": "stvk_isotropic", "bend_warp": 2e-4, "bend_weft": 2e-4})
        noisy, _ = run(tmp_path, "noisy", experiment="clamp_weft", divisions=10,
                       truth={"synthetic": "stvk_isotropic", "bend_warp": 2e-4, "bend_weft": 2e-4})
    finally:
        del EXPERIMENTS["clamp_weft"]
    assert bundle.supports == [] and [c.name for c in bundle.clips] == ["clamp"] and bundle.cords == []
    clamp = bundle.clips[0]
    held = bundle.rest_uv[clamp.vertices, 1]
    assert held.max() == pytest.approx(Pr.CLAMP_DEPTH, abs=1e-12)
    edge = np.isclose(bundle.rest_uv[:, 1], Pr.CLAMP_DEPTH, atol=1e-12)
    assert edge.sum() == 11 and set(np.flatnonzero(edge)) <= set(clamp.vertices)
    pivot = np.array([-W.SIZE + Pr.CLAMP_DEPTH, 0.0, 0.0])
    for f, tilt in enumerate(Pr.TILTS_DEG):
        T = clamp.poses[f]
        np.testing.assert_allclose(T[:3, :3], W.turn_y(np.radians(tilt)), atol=1e-12)
        np.testing.assert_allclose(T[:3, :3] @ pivot + T[:3, 3], pivot, atol=1e-12)   # it turns about its front line
        a = np.degrees(np.arctan2(-noisy.clips[0].poses[f][2, 0], noisy.clips[0].poses[f][0, 0]))
        assert abs(a - tilt) < 0.5                                       # 0.1 mm over its 50 mm half length: ~0.1 deg
    x = bundle.tracked.positions
    free = np.isfinite(x[0, :, 0])
    assert not free[clamp.vertices].any() and free.sum() == len(free) - len(clamp.vertices)
    tip = np.array([x[f, free, 2].min() for f in range(len(x))])
    assert np.all(np.diff(tip) > 0) and tip[0] < -0.05                   # tilting up, the tip rises
    # the clamp line moves its row only: the other experiments' meshes are those of before
    uv0, _ = W.jittered_mesh(10, np.random.default_rng(1))
    uv1, _ = W.jittered_mesh(10, np.random.default_rng(1), lines=[(1, Pr.CLAMP_DEPTH)])
    moved = np.any(uv0 != uv1, axis=1)
    assert moved.sum() == 11 and np.allclose(uv1[moved, 1], Pr.CLAMP_DEPTH)
    with pytest.raises(ValueError, match="experiment.support: 'rail'"):
        Pr.build({"type": "bend", "support": "rail"}, {}, W.WorldMesh(uv0, _, 0.2), M.load_truth({"synthetic": "stvk_isotropic"}))


def _clamped_tip(n):
    """Tip height (m) of the clamped cantilever's last frame (clamp 30 deg up) on an n x n grid."""
    from ddsim.cloth.mesh import grid_mesh
    from rig.virtual import protocols as Pr
    mat = M.load_truth({"synthetic": "stvk_isotropic", "bend_warp": 2e-4, "bend_weft": 2e-4})
    g = grid_mesh(W.SIZE, W.SIZE, n, n)
    mesh = W.WorldMesh(g.uv, g.triangles, mat.density)
    proto = Pr.build({"name": "c", "type": "bend", "direction": "warp", "support": "clamp"},
                     {"frames_per_ramp": 3}, mesh, mat)
    states = W.simulate(proto.scene, proto.path if proto.path is not None else proto.loads)
    return states[-1].x[np.isclose(mesh.uv[:, 0], W.SIZE), 2].mean()


def test_a_clamped_edge_is_a_built_in_end_and_the_cantilever_converges(monkeypatch):
    """The hinges on a clamp's edge bend on their free side only (hinge_dual_areas): with the
    full A0 + A1 the root is twice as compliant and the droop converges O(h) (8% between 20 and
    40 divisions); as a built-in end, under 1.5%."""
    t20, t40 = _clamped_tip(20), _clamped_tip(40)
    assert abs(t20 - t40) < 0.015 * abs(t40)
    solver_init = W.Solver.__init__

    def full_cells(self, scene, label=""):        # the clamp's edge hinges with A0 + A1, as before
        solver_init(self, scene, label)
        self.bend_area = None
    monkeypatch.setattr(W.Solver, "__init__", full_cells)
    o20 = _clamped_tip(20)
    assert abs(o20 - t40) > 0.1 * abs(t40) and o20 < t20           # the old root: softer, far off


def test_noise_levels(tmp_path):
    clean, _ = run(tmp_path, "clean", noise=QUIET, divisions=10, cycles=2, frames=3)
    noisy, _ = run(tmp_path, "noisy", noise=NOISE, divisions=10, cycles=2, frames=3)
    dx = noisy.tracked.positions - clean.tracked.positions
    assert np.nanstd(dx) == pytest.approx(3e-4, rel=0.2)
    assert np.all(np.isnan(dx) == np.isnan(clean.tracked.positions))
    dp = np.concatenate([n.poses[:, :3, 3] - c.poses[:, :3, 3] for n, c in zip(noisy.clips, clean.clips)])
    assert np.std(dp) == pytest.approx(1e-4, rel=0.2)
    np.testing.assert_allclose(noisy.clips[0].poses[:, :3, :3], np.broadcast_to(np.eye(3), (noisy.n_frames, 3, 3)))
    Tn, Tc = noisy.cords[0].tension_N, clean.cords[0].tension_N
    bias = Tn[0] - Tc[0]                                      # frame 0 has T = 0: the bias alone
    assert abs(bias) < 5 * 0.005
    rel = (Tn - Tc - bias)[Tc > 0] / Tc[Tc > 0]
    assert np.std(rel) < 0.03
    angle = np.degrees(np.arccos(np.clip(np.einsum("ti,ti->t", noisy.cords[0].direction,
                                                   clean.cords[0].direction), -1, 1)))
    assert 0.05 < np.sqrt(np.mean(angle ** 2)) < 1.0          # ~0.3 deg rms (0.42 for 2-D)
    np.testing.assert_allclose(np.linalg.norm(noisy.cords[0].direction, axis=1), 1.0)


def test_noise_free_mode_is_exact(tmp_path):
    bundle, _ = run(tmp_path, noise=QUIET)
    np.testing.assert_array_equal(bundle.cords[0].tension_N, [0.0, 0.75, 1.5, 0.75, 0.0])
    np.testing.assert_allclose(bundle.clip("top").poses, np.broadcast_to(np.eye(4), (5, 4, 4)))
    assert bundle.noise == QUIET


# --- truth materials and truth curves ---------------------------------------------------

def test_synthetic_truth_curves_return_the_configured_stiffness_at_the_knots():
    truth = {"synthetic": "stvk_nonlinear", "shear": {"knots": [0.0, 0.05, 0.2], "values": [10.0, 14.0, 40.0]}}
    curves = truth_curves({"truth": truth, "divisions": 8, "seed": 3})
    d = M.STVK_DEFAULTS["stvk_nonlinear"]
    for name, c in (("stretch_warp", d["warp"]), ("stretch_weft", d["weft"]), ("shear", truth["shear"])):
        np.testing.assert_allclose(curves[name](np.array(c["knots"])), c["values"], rtol=1e-5, err_msg=name)
    np.testing.assert_allclose(curves["stretch_warp"](np.array([0.02, 0.5])), [225.0, 600.0], rtol=1e-5)
    lin = truth_curves({"truth": {"synthetic": "stvk_linear", "warp": 250.0}, "divisions": 8})
    np.testing.assert_allclose(lin["stretch_warp"](np.array([0.0, 0.1])), 250.0, rtol=1e-5)


def test_bending_calibration_recovers_synthetic_B():
    truth = {"synthetic": "stvk_nonlinear", "bend_warp": 9e-6, "bend_weft": 3e-6}
    for seed in (11, 12):
        curves = truth_curves({"truth": truth, "divisions": 24, "seed": seed})
        kappa = np.array([0.0, 5.0, 40.0])
        np.testing.assert_allclose(curves["bend_warp"](kappa), 9e-6, rtol=0.02)
        np.testing.assert_allclose(curves["bend_weft"](kappa), 3e-6, rtol=0.02)


def test_wang_table_interpolation_equals_the_table_at_grid_nodes():
    table = json.loads((M.TABLE_DIR / "gray-interlock.json").read_text())
    S, Bt = np.array(table["stretching"]), np.array(table["bending"])
    angles = np.radians([0.0, 22.5, 45.0, 67.5, 90.0])
    w = np.full(5, 7.0 / 6.0)
    np.testing.assert_allclose(M.wang_stretch_t(S, w, angles), np.maximum(S[1:], 0.0), rtol=1e-12)
    np.testing.assert_allclose(M.wang_stretch_t(S, np.ones(5), angles), np.maximum(np.tile(S[0], (5, 1)), 0.0))
    np.testing.assert_allclose(M.wang_stretch_t(S, np.full(5, 1.5), angles), np.maximum(S[1:], 0.0))  # held beyond
    for i, alpha in enumerate(np.radians([0.0, 45.0, 90.0])):
        np.testing.assert_allclose(M.wang_bend_ke(Bt, np.full(5, alpha), 2 * np.array([0, 5, 10, 15, 20.0])),
                                   Bt[i], rtol=1e-12)
    # the world's own (smoothed) lookup reproduces the nodes its probes sit on
    mat = M.load_truth("gray-interlock")
    g1 = ((7 / 6) ** 2 - 1) / 2
    e = np.array([[g1, 0, 0], [0, g1, 0], [0, 0, 0]])
    t = mat.t(e)
    np.testing.assert_allclose(t[0, [0, 2]], S[1, [0, 2]], rtol=1e-3)
    np.testing.assert_allclose(t[1, [0, 2]], S[5, [0, 2]], rtol=1e-3)
    np.testing.assert_allclose(t[2, [0, 2, 3]], S[0, [0, 2, 3]], rtol=1e-9)
    curves = truth_curves({"truth": "gray-interlock", "divisions": 8})
    np.testing.assert_allclose(curves["stretch_warp"](np.array([0.0, g1])), 2 * S[[0, 1], 0], rtol=1e-3)
    np.testing.assert_allclose(curves["stretch_weft"](np.array([0.0, g1])), 2 * S[[0, 5], 2], rtol=1e-3)
    np.testing.assert_allclose(curves["shear"](np.array([0.0])), S[0, 3], rtol=1e-6)


def test_mesh_is_jittered_delaunay_with_boundary_on_the_boundary():
    uv, tri = W.jittered_mesh(10, np.random.default_rng(0))
    h = 0.01
    edge = np.isclose(uv, 0.0) | np.isclose(uv, 0.1)
    assert edge.any(axis=1).sum() == 40
    grid = np.round(uv / h) * h
    off = np.abs(uv - grid)
    assert off.max() <= 0.25 * h + 1e-15 and off[~edge].max() > 0.2 * h
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    area = 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
    assert np.all(area > 0) and area.sum() == pytest.approx(0.01)


def test_time_of_a_full_stretch_capture_at_divisions_24(tmp_path, capsys):
    s = spec(truth="gray-interlock", divisions=24, cycles=3, frames=6)
    t0 = time.perf_counter()
    capture(s, tmp_path / "b", progress=False)
    dt = time.perf_counter() - t0
    with capsys.disabled():
        print(f"\n[rig.virtual] stretch_warp, gray-interlock, divisions 24, 37 frames: {dt:.1f} s")
