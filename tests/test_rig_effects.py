"""rig.virtual hidden effects and glitches (issue 3): each changes the bundles the way its
physics says, glitches appear exactly as configured, `effects: []` changes nothing."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

import rig.virtual as rv
from ddsim.io import read_bundle
from rig.virtual import effects as fx
from rig.virtual import world as W

QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
NOISE = {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005}
ISO = {"synthetic": "stvk_isotropic"}
EXPERIMENTS = {
    "stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
    "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
    "shear": {"type": "shear", "role": "fit"},
    "bend_warp": {"type": "bend", "direction": "warp", "role": "fit"},
    "bend_weft": {"type": "bend", "direction": "weft", "role": "fit"},
    "corner_pull_1": {"type": "corner_pull", "variant": 1, "role": "validation"},
    "corner_pull_2": {"type": "corner_pull", "variant": 2, "role": "validation"},
}


def spec(experiment="stretch_warp", effects=(), truth=ISO, divisions=8, noise=QUIET, seed=5,
         protocol=None, **world):
    return {"name": "specimen-a", "kind": "cloth",
            "world": {"truth": truth, "divisions": divisions, "seed": seed, "noise": dict(noise),
                      "protocol": protocol or {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 3},
                      "effects": [dict(e) for e in effects], **world},
            "experiment": {"name": experiment, **EXPERIMENTS[experiment]}}


def run(tmp_path, name, **kw):
    out = tmp_path / name
    rv.capture(spec(**kw), out, progress=False)
    return read_bundle(out)


def bottom_z(b):
    return b.clip("bottom").poses[:, 2, 3]


def digest(b, decimals=None) -> str:
    """Checksum of the measured arrays and metadata (not of the file encoding, which ddsim.io owns).
    `decimals` rounds the floats first, so that a solver's roundoff (1e-15 m) does not count."""
    h = hashlib.sha256()
    def put(a):
        a = np.ascontiguousarray(a)
        if decimals is not None and a.dtype.kind == "f":
            a = np.round(a, decimals) + 0.0                      # + 0.0: -0.0 and 0.0 hash alike
        h.update(a.tobytes())
    for a in [b.time_s, b.rest_uv, b.rest_xyz, b.triangles, b.tracked.positions, b.tracked.confidence]:
        put(a)
    for c in b.clips:
        h.update(c.name.encode()), put(c.vertices), put(c.poses)
    for c in b.cords:
        h.update(c.name.encode()), put(c.tension_N), put(c.direction)
    h.update(json.dumps([b.frame_labels, b.specimen, b.experiment, b.noise, b.meta], sort_keys=True).encode())
    return h.hexdigest()[:16]


# --- no effect: nothing changes ---------------------------------------------------------

# Recorded from the rig BEFORE effects existed (same worlds: divisions 8, seed 11, cycles 1,
# frames_per_ramp 2, default noise, effects []): effects must leave these worlds bit for bit.
# Floats are rounded to 1e-9 (m, N) first: a solver change that moves the answer by roundoff
# (the fit-speed work did, by 4e-15 m) is not a change of the world. Re-record only for an
# intended change of the world's numerics. (The shear experiment is not
# pinned: it became a picture frame, rig/virtual/wang_protocol.py, at the same time.)
BEFORE_EFFECTS = {
    ("stretch_warp", "syn"): "2dd39a9f77ce8952",
    ("stretch_warp", "gray-interlock"): "c3d9fc26b296c777",
    ("bend_weft", "syn"): "7bb848cff1979478",     # re-recorded: the stiff world table (world.TABLE_SAG 5e-7)
    ("corner_pull_2", "gray-interlock"): "0302427125910088",
}


@pytest.mark.parametrize("experiment, truth", list(BEFORE_EFFECTS))
def test_empty_effects_give_the_bundles_of_before(monkeypatch, experiment, truth):
    got = []
    monkeypatch.setattr(rv, "write_bundle", lambda out, b: got.append(b))
    s = spec(experiment, truth={"synthetic": "stvk_nonlinear"} if truth == "syn" else truth, seed=11,
             noise=NOISE, protocol={"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 2})
    rv.capture(s, None, progress=False)
    del s["world"]["effects"]
    s["world"]["glitches"] = []
    rv.capture(s, None, progress=False)
    assert digest(got[0], decimals=9) == BEFORE_EFFECTS[(experiment, truth)]
    assert digest(got[1]) == digest(got[0])


# --- material effects -------------------------------------------------------------------

def test_hysteresis_unloading_branch_lies_beyond_loading_at_equal_force(tmp_path):
    kw = dict(experiment="corner_pull_1", protocol={"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 3})
    m = fx.RANGES["hysteresis"][0]
    base = run(tmp_path, "base", **kw)
    hys = run(tmp_path, "hys", effects=[{"cause": "hysteresis", "magnitude": m}], **kw)
    T = hys.cords[0].tension_N
    def pull(b):                                                 # how far the corner clip has moved (m)
        t = b.clip("corner").poses[:, :3, 3]
        return np.linalg.norm(t - t[0], axis=1)
    x, xb = pull(hys), pull(base)
    labels = hys.frame_labels
    pairs = [(i, j) for i in range(len(T)) for j in range(i + 1, len(T))
             if labels[i] == "load" and labels[j] == "unload" and T[i] == pytest.approx(T[j]) and 0 < T[i] < T.max()]
    assert len(pairs) == 2
    for i, j in pairs:
        assert abs(xb[j] - xb[i]) < 1e-5                         # elastic: the same shape
        assert x[j] - x[i] > 1e-3                                # friction holds it stretched on the way back
        assert x[i] < xb[i]                                      # friction resists loading
    i, j = pairs[0]                                              # low force: the friction has reversed
    assert x[j] > xb[j]
    assert x[-1] > 5e-4                                          # unloaded, it stays stretched
    # rate independent, exact for strain monotone over a step: substeps change it by < 1 um
    sub = run(tmp_path, "sub", effects=[{"cause": "hysteresis", "magnitude": m, "substeps": 2}], **kw)
    np.testing.assert_allclose(sub.tracked.positions, hys.tracked.positions, atol=1e-6)


def test_rate_dependence_creeps_under_a_held_load_and_a_faster_cycle_is_stiffer(tmp_path):
    P = {"max_force_N": 1.5, "cycles": 2, "frames_per_ramp": 2, "hold_frames": 3, "rate_factors": [1, 4]}
    base = run(tmp_path, "base", protocol=P)
    tau = 2.0
    rate = run(tmp_path, "rate", protocol=P, effects=[{"cause": "rate_dependence", "magnitude": tau}])
    labels = rate.frame_labels
    assert labels == ["load"] * 3 + ["hold"] * 3 + ["unload"] * 2 + ["load"] * 2 + ["unload"] * 2
    np.testing.assert_allclose(np.diff(rate.time_s), [2, 2, 2, 2, 2, 2, 2, .5, .5, .5, .5])
    z, zb = bottom_z(rate), bottom_z(base)
    hold = [2, 3, 4, 5]                                          # the peak and the frames held there
    assert np.ptp(zb[hold]) < 1e-7                               # elastic: nothing moves under a held load
    creep = -np.diff(z[hold])
    assert np.all(creep > 0) and creep[0] > 3e-4                 # it keeps stretching, ever slower
    assert np.all(np.diff(creep) < 0)
    assert z[5] - zb[5] < 0.2 * (z[2] - zb[2])                   # ... towards the elastic equilibrium
    # the peak reached at 4x the rate is further from the elastic peak than the slow one
    slow_lag, fast_lag = z[2] - zb[2], z[9] - zb[9]
    assert slow_lag > 1e-3 and fast_lag > slow_lag + 5e-4
    # backward Euler in substeps: halving the substep moves nothing by more than 1/10 of the noise
    half = run(tmp_path, "half", protocol=P, effects=[{"cause": "rate_dependence", "magnitude": tau,
                                                       "substep_s": tau / fx.SUBSTEP_PER_TAU / 2}])
    assert np.nanmax(np.abs(half.tracked.positions - rate.tracked.positions)) < 3e-5


def test_strain_stiffening_raises_the_secant_stiffness_at_high_strain(tmp_path):
    base = run(tmp_path, "base")
    stiff = run(tmp_path, "stiff",
                effects=[{"cause": "strain_stiffening", "magnitude": fx.RANGES["strain_stiffening"][0]}])
    T = base.cords[0].tension_N
    low, peak = 1, 3                                             # 0.5 N and 1.5 N
    assert T[low] == pytest.approx(T[peak] / 3)
    ext = lambda b: bottom_z(b)[0] - bottom_z(b)               # noqa: E731  (extension, m)
    ratio = lambda b, f: T[f] / ext(b)[f]                       # noqa: E731  secant stiffness, N/m
    gain_low, gain_high = ratio(stiff, low) / ratio(base, low), ratio(stiff, peak) / ratio(base, peak)
    assert gain_low > 1.0 and gain_high > gain_low + 0.1


def test_anisotropy_makes_weft_stiffer_than_warp(tmp_path):
    m = fx.RANGES["anisotropy"][0]
    peak = {}
    for name, eff in (("base", []), ("aniso", [{"cause": "anisotropy", "magnitude": m}])):
        warp = run(tmp_path, name + "-warp", experiment="stretch_warp", effects=eff)
        weft = run(tmp_path, name + "-weft", experiment="stretch_weft", effects=eff)
        peak[name] = [bottom_z(b)[0] - bottom_z(b)[3] for b in (warp, weft)]
    (bw, bf), (aw, af) = peak["base"], peak["aniso"]
    assert abs(bf / bw - 1) < 0.03                               # the base is isotropic
    assert aw == pytest.approx(bw, rel=1e-6)                     # warp unchanged
    assert af / aw < 1 - 0.5 * m / (1 + m)                       # weft stretches markedly less
    curves = rv.truth_curves(spec(effects=[{"cause": "anisotropy", "magnitude": m}])["world"])
    s = np.array([0.0, 0.05])
    np.testing.assert_allclose(curves["stretch_weft"](s), (1 + m) * curves["stretch_warp"](s), rtol=1e-9)
    np.testing.assert_allclose(curves["shear"](s), (1 + m) * 75.0, rtol=1e-9)


def width_at_mid_height(b):
    """Lateral extent (m) of the tracked vertices near the middle of the hanging sample."""
    uv, x = b.rest_uv, b.tracked.positions
    mid = np.abs(uv[:, 0] - 0.05) < 0.008
    return np.nanmax(x[:, mid, 0], axis=1) - np.nanmin(x[:, mid, 0], axis=1)


def test_poisson_coupling_contracts_the_stretched_sample_laterally(tmp_path):
    base = run(tmp_path, "base", divisions=10)
    nu = run(tmp_path, "nu", divisions=10,
             effects=[{"cause": "poisson_coupling", "magnitude": fx.RANGES["poisson_coupling"][0]}])
    wb, wn = width_at_mid_height(base), width_at_mid_height(nu)
    assert abs(wb[3] - wb[0]) < 1e-3                             # no coupling: hardly any necking
    assert wn[0] - wn[3] > 2e-3                                  # coupling: the middle narrows under load
    assert abs(wn[0] - wb[0]) < 0.25 * (wn[0] - wn[3])           # (hanging under its weight alone: hardly)


def triangle_strain(b, f):
    """G_uu per triangle of frame f from the tracked positions (NaN where a vertex is hidden)."""
    mesh = W.WorldMesh(b.rest_uv, b.triangles, 1.0)
    return W.strains(mesh, b.tracked.positions[f])[:, 0]


def test_heterogeneity_lowers_the_local_strain_inside_a_stiff_patch(tmp_path):
    patch = {"cause": "heterogeneity", "magnitude": fx.RANGES["heterogeneity"][0],
             "center_m": [0.05, 0.045], "radius_m": 0.025}
    base = run(tmp_path, "base", divisions=10)
    het = run(tmp_path, "het", divisions=10, effects=[patch])
    centroid = het.rest_uv[het.triangles].mean(axis=1)
    r = np.linalg.norm(centroid - patch["center_m"], axis=1)
    inside, outside = r < 0.018, (r > 0.032) & (centroid[:, 0] > 0.012) & (centroid[:, 0] < 0.088)
    gb, gh = triangle_strain(base, 3), triangle_strain(het, 3)
    assert np.nanmean(gb[inside]) == pytest.approx(np.nanmean(gb[outside]), rel=0.1)
    assert np.nanmean(gh[inside]) < 0.6 * np.nanmean(gh[outside])
    # seeded centre: from world.seed (the same patch in every experiment), inside the sample
    a = fx.parse_effects([{"cause": "heterogeneity"}], seed=5)[0]
    b = fx.parse_effects([{"cause": "heterogeneity"}], seed=6)[0]
    assert a["center_m"] != b["center_m"]
    lo = a["radius_m"] + fx.PATCH_MARGIN
    assert all(lo <= c <= 0.1 - lo for c in a["center_m"])
    assert fx.PATCH_RADIUS_M[0] <= a["radius_m"] <= fx.PATCH_RADIUS_M[1]


def tip(b):
    return np.nanmin(b.tracked.positions[..., 2], axis=1)        # lowest point of each frame (m)


def test_bending_effects_change_the_sag_profiles(tmp_path):
    bw, bf = run(tmp_path, "bw", experiment="bend_warp"), run(tmp_path, "bf", experiment="bend_weft")
    assert abs(tip(bw)[-1] - tip(bf)[-1]) < 2e-3                 # isotropic base: the same droop
    nl = run(tmp_path, "nl", experiment="bend_warp",
             effects=[{"cause": "bending_nonlinearity", "magnitude": fx.RANGES["bending_nonlinearity"][0]}])
    gain = tip(nl) - tip(bw)                                     # stiffer where it curves more: less droop
    assert np.all(gain > 0) and gain.max() > 1.5e-3
    m = fx.RANGES["bending_anisotropy"][0]
    aw = run(tmp_path, "aw", experiment="bend_warp", effects=[{"cause": "bending_anisotropy", "magnitude": m}])
    af = run(tmp_path, "af", experiment="bend_weft", effects=[{"cause": "bending_anisotropy", "magnitude": m}])
    assert np.abs(tip(aw) - tip(bw)).max() < 5e-4                # warp bending unchanged
    assert np.all(tip(af) >= tip(bf)) and (tip(af) - tip(bf)).max() > 2e-3   # weft stiffer: droops less
    curves = rv.truth_curves({"truth": ISO, "divisions": 16, "seed": 3,
                              "effects": [{"cause": "bending_anisotropy", "magnitude": m}]})
    k = np.array([5.0])
    assert curves["bend_weft"](k)[0] / curves["bend_warp"](k)[0] == pytest.approx(1 + m, rel=0.03)


# --- sensor effects ---------------------------------------------------------------------

def test_force_sensor_offset_shifts_the_readings(tmp_path):
    base = run(tmp_path, "base", experiment="corner_pull_2")
    all_ = run(tmp_path, "all", experiment="corner_pull_2",
               effects=[{"cause": "force_sensor_offset", "magnitude": 0.04}])
    one = run(tmp_path, "one", experiment="corner_pull_2",
              effects=[{"cause": "force_sensor_offset", "magnitude": -0.05, "cord": "right"}])
    for b, a, o in zip(base.cords, all_.cords, one.cords):
        np.testing.assert_allclose(a.tension_N - b.tension_N, 0.04, atol=1e-12)
        np.testing.assert_allclose(o.tension_N - b.tension_N, -0.05 if b.name == "right" else 0.0, atol=1e-12)
    np.testing.assert_array_equal(all_.tracked.positions, base.tracked.positions)
    with pytest.raises(fx.EffectError, match=r"force_sensor_offset\.cord: 'middle'"):
        run(tmp_path, "bad", experiment="corner_pull_2",
            effects=[{"cause": "force_sensor_offset", "magnitude": 0.05, "cord": "middle"}])


@pytest.mark.parametrize("offset", [0.7, -0.7])
def test_time_offset_reads_the_force_at_t_plus_offset(tmp_path, offset):
    P = {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 3}
    base = run(tmp_path, "base", protocol=P)
    late = run(tmp_path, "late", protocol=P, effects=[{"cause": "time_offset", "magnitude": offset}])
    t, T = base.time_s, base.cords[0].tension_N
    np.testing.assert_allclose(late.cords[0].tension_N, np.interp(t + offset, t, T), atol=1e-12)
    np.testing.assert_array_equal(late.tracked.positions, base.tracked.positions)   # geometry stays at t
    rate = 1.5 / (3 * 2.0)                                       # N/s on the ramps
    load = [f for f in range(1, len(t) - 1) if base.frame_labels[f] == "load" and 0 < T[f] < T.max()]
    np.testing.assert_allclose(late.cords[0].tension_N[load] - T[load], rate * offset, rtol=1e-9)


# --- glitches and protocol options ------------------------------------------------------

def test_glitches_appear_exactly_as_configured(tmp_path):
    g = [{"type": "force_dropout", "cord": "left", "frame": 2},
         {"type": "marker_loss", "first_frame": 1, "n_frames": 2, "center_m": [0.05, 0.05], "radius_m": 0.02}]
    base = run(tmp_path, "base", experiment="corner_pull_2", noise=NOISE)
    gl = run(tmp_path, "gl", experiment="corner_pull_2", noise=NOISE, glitches=g)
    left = gl.cords[0]
    assert left.name == "left" and left.tension_N[2] == 0.0
    keep = np.arange(len(left.tension_N)) != 2
    np.testing.assert_array_equal(left.tension_N[keep], base.cords[0].tension_N[keep])
    np.testing.assert_array_equal(gl.cords[1].tension_N, base.cords[1].tension_N)
    lost = np.linalg.norm(gl.rest_uv - [0.05, 0.05], axis=1) <= 0.02
    assert lost.sum() >= 3
    for f in range(gl.n_frames):
        gone = lost if f in (1, 2) else np.zeros_like(lost)
        assert np.all(np.isnan(gl.tracked.positions[f, gone])) and np.all(gl.tracked.confidence[f, gone] == 0)
        same = ~gone
        np.testing.assert_array_equal(gl.tracked.positions[f, same], base.tracked.positions[f, same])
    # seeded defaults: one dropout frame on one cord, one lost disc over a quarter of the frames
    sd = run(tmp_path, "sd", experiment="corner_pull_2", noise=NOISE,
             glitches=[{"type": "force_dropout"}, {"type": "marker_loss"}])
    changed = [(i, f) for i, (c, b) in enumerate(zip(sd.cords, base.cords))
               for f in np.flatnonzero(c.tension_N != b.tension_N)]
    assert len(changed) == 1 and sd.cords[changed[0][0]].tension_N[changed[0][1]] == 0.0
    newly = np.isnan(sd.tracked.positions[..., 0]) & ~np.isnan(base.tracked.positions[..., 0])
    frames = np.flatnonzero(newly.any(axis=1))
    assert len(frames) == max(1, sd.n_frames // 4) and np.all(np.diff(frames) == 1)
    other = run(tmp_path, "other", experiment="corner_pull_2", noise=NOISE,
                glitches=[{"type": "force_dropout", "experiment": "shear"}])     # another experiment's glitch
    assert digest(other) == digest(base)


def test_step_and_hold_loading_holds_each_level(tmp_path):
    base = run(tmp_path, "base")
    step = run(tmp_path, "step", protocol={"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 3,
                                           "loading": "step", "step_frames": 2})
    T, Ts = base.cords[0].tension_N, step.cords[0].tension_N
    assert step.n_frames == 1 + 2 * (base.n_frames - 1)
    np.testing.assert_array_equal(Ts, np.concatenate([T[:1], np.repeat(T[1:], 2)]))
    np.testing.assert_allclose(np.diff(step.time_s), 2.0)
    # elastic world: a held level changes nothing, and the levels are the ramp's frames
    np.testing.assert_allclose(step.tracked.positions[1::2], step.tracked.positions[2::2], atol=1e-9)
    np.testing.assert_allclose(step.tracked.positions[2::2], base.tracked.positions[1:], atol=1e-9)


def test_same_seed_same_bytes_with_effects_and_glitches(tmp_path):
    kw = dict(experiment="stretch_warp", noise=NOISE, seed=9,
              effects=[{"cause": "hysteresis"}, {"cause": "heterogeneity"}, {"cause": "time_offset"}],
              glitches=[{"type": "force_dropout"}, {"type": "marker_loss"}])
    for name in ("a", "b"):
        rv.capture(spec(**kw), tmp_path / name, progress=False)
    for f in ("bundle.json", "arrays.npz"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    text = (tmp_path / "a" / "bundle.json").read_text()
    for needle in ("hysteresis", "heterogeneity", "time_offset", "glitch", "dropout", "effect"):
        assert needle not in text, needle


# --- configuration ----------------------------------------------------------------------

@pytest.mark.parametrize("world, match", [
    ({"effects": [{"cause": "gremlins"}]}, r"world\.effects\[0\]\.cause: 'gremlins' is not one of"),
    ({"effects": [{"magnitude": 1.0}]}, r"world\.effects\[0\]\.cause: missing"),
    ({"effects": [{"cause": "hysteresis", "magnitude": "big"}]},
     r"world\.effects\[0\]\.magnitude: expected a finite number"),
    ({"effects": [{"cause": "hysteresis", "radius_m": 0.01}]},
     r"world\.effects\[0\]\.radius_m: unknown key for cause hysteresis"),
    ({"effects": [{"cause": "time_offset"}, {"cause": "poisson_coupling", "magnitude": 1.2}]},
     r"world\.effects\[1\]\.magnitude: 1\.2 out of bounds"),
    ({"effects": [{"cause": "heterogeneity", "center_m": [0.05, 0.3]}]},
     r"world\.effects\[0\]\.center_m: expected \[u, v\]"),
    ({"effects": [{"cause": "heterogeneity", "bending": "yes"}]},
     r"world\.effects\[0\]\.bending: expected true or false"),
    ({"effects": [{"cause": "anisotropy"}, {"cause": "anisotropy"}]},
     r"world\.effects\[1\]\.cause: anisotropy is given twice"),
    ({"effects": [{"cause": "rate_dependence", "substep_s": 0}]}, r"world\.effects\[0\]\.substep_s: must be > 0"),
    ({"glitches": [{"type": "hiccup"}]}, r"world\.glitches\[0\]\.type: 'hiccup' is not one of"),
    ({"glitches": [{"type": "force_dropout", "frame": 99}]}, r"world\.glitches\[0\]\.frame: 99 is beyond"),
    ({"glitches": [{"type": "marker_loss", "n_frames": 0}]}, r"world\.glitches\[0\]\.n_frames: expected >= 1"),
    ({"protocol": {"cycles": 2, "rate_factors": [1.0]}}, r"world\.protocol\.rate_factors: expected 2 positive numbers"),
    ({"protocol": {"hold_frames": -1}}, r"world\.protocol\.hold_frames: expected an integer >= 0"),
    ({"protocol": {"loading": "jerky"}}, r"world\.protocol\.loading: 'jerky'"),
], ids=["cause", "no cause", "magnitude type", "extra key", "poisson bound", "centre", "bending flag",
        "twice", "substep", "glitch type", "glitch frame", "glitch frames", "rate factors", "hold", "loading"])
def test_bad_effect_config_names_the_key(tmp_path, world, match):
    s = spec(experiment="corner_pull_1")
    s["world"].update(world)
    with pytest.raises(ValueError, match=match):
        rv.capture(s, tmp_path / "b", progress=False)
    assert not (tmp_path / "b").exists()


def test_draw_effect_is_seeded_inside_the_stated_range():
    assert set(fx.RANGES) == set(fx.MEANING) == set(fx.EXTRA)
    for cause, (lo, hi, default) in fx.RANGES.items():
        draws = [fx.draw_effect(cause, s)["magnitude"] for s in range(20)]
        assert all(lo <= d <= hi for d in draws) and lo <= default <= hi
        assert fx.draw_effect(cause, 3) == fx.draw_effect(cause, 3) and len(set(draws)) == 20
        assert fx.parse_effects([fx.draw_effect(cause, 1)])[0]["cause"] == cause
    with pytest.raises(fx.EffectError, match="cause: 'nope'"):
        fx.draw_effect("nope", 0)
