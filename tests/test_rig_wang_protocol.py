"""rig.virtual.wang_protocol: the Wang et al. 2011 measurement protocol (coarse worlds, few tests)."""
from __future__ import annotations

import numpy as np
import pytest

from ddsim.config import experiments, load_config, rig_spec
from ddsim.io import read_bundle, validate_bundle
from rig.virtual import capture
from rig.virtual import wang_protocol as WP

NOISE = {"position_m": 4e-4, "force_rel": 0.01, "force_offset_N": 0.005}
QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
SOFT_BIAS = {"synthetic": "stvk_nonlinear"}      # warp 150, weft 100, shear 15 N/m: the bias is soft


def spec(kind="biaxial", bias=0.0, truth=None, noise=NOISE, seed=5, name=None, **wang):
    wang = {"divisions": 12, "drape_divisions": 16, **wang}
    return {"name": "wang-a", "kind": "cloth",
            "world": {"truth": truth if truth is not None else SOFT_BIAS, "seed": seed,
                      "noise": dict(noise), "wang2011": wang},
            "experiment": {"name": name or f"{kind}_{bias:g}", "type": kind, "bias_deg": bias, "role": "fit"}}


def run(tmp_path, folder, **kw):
    out = tmp_path / folder
    capture(spec(**kw), out, progress=False)
    return read_bundle(out), out


def lowest_row_drop(b):
    """Mean drop (m) of the lowest marker row in every frame."""
    uv = b.markers.rest_uv
    low = uv[:, 1] <= uv[:, 1].min() + 1e-9
    return np.nanmean((uv[low, 1] - WP.SAMPLE) - b.markers.observed[:, low, 1], axis=1)


def edge_x(b, left=True):
    """Mean x (m) of the leftmost (or rightmost) marker column in every frame."""
    uv = b.markers.rest_uv
    col = uv[:, 0] <= uv[:, 0].min() + 1e-9 if left else uv[:, 0] >= uv[:, 0].max() - 1e-9
    return np.nanmean(b.markers.observed[:, col, 0], axis=1)


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """The full 7 x 5 test grid on a coarse world, noise-free and noisy."""
    tmp = tmp_path_factory.mktemp("wang")
    quiet, _ = run(tmp, "quiet", noise=QUIET)
    noisy, path = run(tmp, "noisy")
    return quiet, noisy, path


def test_biaxial_bundle_validates_with_the_35_test_grid(grid):
    quiet, noisy, path = grid
    validate_bundle(path)
    assert (path / "plot.png").stat().st_size > 10_000
    assert noisy.n_frames == 35 and noisy.markers.observed.shape[-1] == 2
    order = list(zip(noisy.meta["bottom_g"], noisy.meta["side_g"]))
    assert sorted(order) == [(b, s) for b in range(0, 601, 100) for s in range(0, 401, 100)]
    # consecutive tests differ by one weight step (warm starts)
    steps = np.abs(np.diff(np.array(order), axis=0)).sum(1)
    assert np.all(steps == 100)
    assert noisy.frame_labels[0] == "bottom_0g_side_0g" and noisy.frame_labels[7] == "bottom_600g_side_100g"
    names = [c.name for c in noisy.clips]
    assert names[0] == "top" and noisy.clips[0].shape == "bar"
    assert sum(n.startswith("bottom_") for n in names) == 5
    assert sum(n.startswith("left_") for n in names) == sum(n.startswith("right_") for n in names) == 4
    np.testing.assert_array_equal(noisy.clips[0].poses, np.broadcast_to(np.eye(4), (35, 4, 4)))


def test_cord_tensions_are_the_weights_m_g(grid):
    _, b, _ = grid
    bottom, side = np.array(b.meta["bottom_g"]) * 1e-3, np.array(b.meta["side_g"]) * 1e-3
    total = {e: sum(c.tension_N for c in b.cords if c.name.startswith(e)) for e in ("bottom", "left", "right")}
    np.testing.assert_allclose(total["bottom"], bottom * 9.81, rtol=1e-12)
    np.testing.assert_allclose(total["left"], side * 9.81, rtol=1e-12)
    np.testing.assert_allclose(total["right"], side * 9.81, rtol=1e-12)
    for c in b.cords:
        np.testing.assert_allclose(np.linalg.norm(c.direction, axis=1), 1.0, atol=1e-9)
        assert c.clip == c.name
        if c.name.startswith("bottom"):
            np.testing.assert_array_equal(c.direction, np.broadcast_to([0.0, 0.0, -1.0], c.direction.shape))
        else:      # towards the pulley beside the board: nearly horizontal, outwards, in the plane
            sign = -1.0 if c.name.startswith("left") else 1.0
            assert np.all(sign * c.direction[:, 0] > 0.95)
            np.testing.assert_array_equal(c.direction[:, 1], 0.0)
    assert all(c.mass_kg == WP.CLIP_MASS for c in b.clips[1:])


def test_equilibria_heavier_bottom_longer_side_weights_widen(grid):
    quiet, _, _ = grid
    bottom, side = np.array(quiet.meta["bottom_g"]), np.array(quiet.meta["side_g"])
    drop, left, right = lowest_row_drop(quiet), edge_x(quiet), edge_x(quiet, left=False)
    for s in np.unique(side):
        sel = np.flatnonzero(side == s)
        sel = sel[np.argsort(bottom[sel])]
        assert np.all(np.diff(drop[sel]) > 1e-4), f"side {s} g: drop {drop[sel]}"
    for b in np.unique(bottom):
        sel = np.flatnonzero(bottom == b)
        sel = sel[np.argsort(side[sel])]
        assert np.all(np.diff(left[sel]) < -1e-4) and np.all(np.diff(right[sel]) > 1e-4), f"bottom {b} g"
    # the sample stays in the board's plane and the noise-free markers are complete away from clips
    assert np.isnan(quiet.markers.observed).any()
    heavy = int(np.argmax(bottom * 1000 + side))
    assert drop[heavy] > 0.005


def test_noise_and_misses(grid):
    quiet, noisy, _ = grid
    seen = np.isfinite(quiet.markers.observed[..., 0]) & np.isfinite(noisy.markers.observed[..., 0])
    r = (noisy.markers.observed - quiet.markers.observed)[seen]
    assert 3e-4 < r.std() < 5e-4                   # the same world, 0.4 mm noise
    hidden = np.isnan(noisy.markers.observed[..., 0]).all(0)
    assert 0 < hidden.sum() < 40                    # under the 13 small clips
    missed = np.isnan(noisy.markers.observed[:, ~hidden, 0]).mean()
    assert 0.005 < missed < 0.05                    # 2 % at random
    assert noisy.noise == NOISE


def test_bias_angles_in_warp_angle_and_bias_is_softer(tmp_path):
    few = {"bottom_g": [0, 600], "side_g": [0]}
    b0, _ = run(tmp_path, "b0", bias=0.0, noise=QUIET, **few)
    b45, _ = run(tmp_path, "b45", bias=45.0, noise=QUIET, **few)
    b90, _ = run(tmp_path, "b90", bias=90.0, noise=QUIET, **few)
    for b, deg in ((b0, 0), (b45, 45), (b90, 90)):
        assert b.specimen["warp_angle_rad"] == pytest.approx(np.deg2rad(deg))
        assert b.experiment["bias_deg"] == deg and b.experiment["protocol"] == "wang2011"
    d0, d45, d90 = (lowest_row_drop(b)[-1] for b in (b0, b45, b90))
    assert d45 > 1.5 * max(d0, d90)
    # bias 0: the weft (100 N/m) hangs vertically, bias 90: the warp (150 N/m)
    assert d0 > d90


def test_capture_is_deterministic(tmp_path):
    few = {"bottom_g": [0, 300], "side_g": [0, 200]}
    _, a = run(tmp_path, "a", bias=45.0, **few)
    _, b = run(tmp_path, "b", bias=45.0, **few)
    _, c = run(tmp_path, "c", bias=45.0, seed=6, **few)
    for f in ("bundle.json", "arrays.npz"):
        assert (a / f).read_bytes() == (b / f).read_bytes()
    assert (a / "arrays.npz").read_bytes() != (c / "arrays.npz").read_bytes()


def test_drape_more_overhang_more_sag(tmp_path):
    b, path = run(tmp_path, "drape", kind="drape", bias=45.0)
    validate_bundle(path)
    assert b.n_frames == len(WP.DEFAULTS["overhangs_mm"]) and len(b.supports) == 1
    assert b.specimen["warp_angle_rad"] == pytest.approx(np.pi / 4)
    over = np.array([p[0, 3] for p in b.clip("clamp").poses])
    np.testing.assert_allclose(over, np.array(WP.DEFAULTS["overhangs_mm"]) * 1e-3)
    z = b.markers.observed[..., 1]
    sag = -np.nanmin(z, axis=1)
    assert np.all(np.diff(sag) > 1e-3), sag
    np.testing.assert_allclose(b.markers.plane_origin, [0.0, -WP.STRIP[1] / 2, 0.0])
    # the part still on the table lies flat on it (within the noise)
    on_table = b.markers.observed[..., 0] < -0.02
    assert np.nanmax(np.abs(z[on_table])) < 5 * NOISE["position_m"]


def test_drape_rests_on_the_table_edge_and_does_not_sink_into_it(tmp_path, monkeypatch):
    """The world mesh has a straight vertex column on the table edge in every test and on the
    clamp's edge; that column, which carries the overhang, stays on the corner."""
    states = {}
    solve = WP.solve_tests

    def keep(scene, loads, *a, **k):
        states["x"] = solve(scene, loads, *a, **k)
        return states["x"]

    monkeypatch.setattr(WP, "solve_tests", keep)
    b, _ = run(tmp_path, "drape", kind="drape", bias=0.0, noise=QUIET)
    u = b.rest_uv[:, 0]
    over = np.array(WP.DEFAULTS["overhangs_mm"]) * 1e-3
    for line in WP.drape_lines(over):
        assert np.sum(np.isclose(u, line, atol=1e-12)) == np.sum(u == 0.0)     # a whole column
    assert u[b.clip("clamp").vertices].max() == pytest.approx(WP.PUSHER_DEPTH)
    for f, s in enumerate(states["x"]):
        edge = np.isclose(u, WP.STRIP[0] - over[f], atol=1e-12)
        x = s.x[edge]
        assert np.all(np.abs(x[:, 0]) < 1e-3) and np.all(x[:, 2] > -5e-5), (f, x[:, 0], x[:, 2])
    assert np.nanmin(states["x"][-1].x[:, 2]) < -2e-3      # the overhang the column carries hangs


def test_wang_table_truth_converges_at_the_heaviest_load(tmp_path):
    """The secant Wang table (ARCSim's reading) at 600 g bottom + 400 g per side, bias 45."""
    b, path = run(tmp_path, "gray", truth="gray-interlock", bias=45.0, noise=QUIET,
                  bottom_g=[0, 600], side_g=[0, 400])
    validate_bundle(path)
    drop = lowest_row_drop(b)
    assert drop[1] > drop[0] and np.isfinite(b.markers.observed).any()


def test_conservative_wang_truth_works_too(tmp_path):
    """wang-model's in-family energy form of a table ({table, form: energy}), bias 45 and a drape."""
    truth = {"table": "11oz-black-denim", "form": "energy"}
    b, path = run(tmp_path, "energy", truth=truth, bias=45.0, noise=QUIET, bottom_g=[0, 600], side_g=[0, 400])
    validate_bundle(path)
    drop, left = lowest_row_drop(b), edge_x(b)
    order = list(zip(b.meta["bottom_g"], b.meta["side_g"]))
    assert drop[order.index((600, 0))] > drop[order.index((0, 0))]
    assert left[order.index((0, 400))] < left[order.index((0, 0))]
    d, _ = run(tmp_path, "energy_drape", kind="drape", truth=truth, bias=0.0, noise=QUIET)
    assert np.all(np.diff(-np.nanmin(d.markers.observed[..., 1], axis=1)) > 0)


def test_bad_parameters_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="world.wang2011: unknown field 'sides_g'"):
        capture(spec(sides_g=[0]), tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="world.wang2011.bottom_g"):
        capture(spec(bottom_g=[100, 0]), tmp_path / "x", progress=False)
    assert not (tmp_path / "x").exists()


def test_config_selects_the_wang_catalog_and_leaves_miguel_specimens_alone():
    cfg = load_config({
        "cloth_experiments": {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"}},
        "wang_experiments": {"biaxial_45": {"type": "biaxial", "bias_deg": 45, "role": "fit"},
                             "drape_0": {"type": "drape", "bias_deg": 0, "role": "fit"}},
        "specimens": {
            "w": {"kind": "cloth", "protocol": "wang2011",
                  "world": {"truth": "gray-interlock", "wang2011": {"divisions": 40}}},
            "m": {"kind": "cloth", "world": {"truth": "gray-interlock"}}}})
    assert list(experiments(cfg, "w")) == ["biaxial_45", "drape_0"]
    assert list(experiments(cfg, "m")) == ["stretch_warp"]
    assert '"bias_deg": 45' in rig_spec(cfg, "w", "biaxial_45")
    with pytest.raises(ValueError, match="bias_deg"):
        load_config({"wang_experiments": {"b": {"type": "biaxial", "role": "fit"}},
                     "specimens": {"w": {"kind": "cloth", "protocol": "wang2011",
                                         "world": {"truth": "gray-interlock"}}}})
