"""The picture-frame shear experiment (notes sec. 3.5): the virtual rig's hinged four-bar frame and the
fitter's frame mechanism (the shear angle solved with the cloth, loaded by the measured cord force).
Data come from rig/virtual on its own jittered mesh, with noise; the fitter never sees the truth."""
import numpy as np
import pytest

from ddsim.cloth.curves import StiffnessCurve
from ddsim.cloth.errors import experiment_errors
from ddsim.cloth.experiment import build_experiment
from ddsim.cloth.models import build_model
from ddsim.cloth.probes import probe
from ddsim.fit import Problem, fit_model, strain_range
from ddsim.io import read_bundle
from rig.virtual import capture, truth_curves

SIGMA = 3e-4
NOISE = {"position_m": SIGMA, "force_rel": 0.01, "force_offset_N": 0.005}
QUIET = {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
ISOTROPIC = {"synthetic": "stvk_isotropic"}


def world(divisions, noise, seed=7, truth=ISOTROPIC):
    return {"truth": truth, "divisions": divisions, "seed": seed, "noise": dict(noise),
            "protocol": {"max_force_N": 1.5, "cycles": 2, "frames_per_ramp": 3}, "effects": []}


def shear_bundle(tmp_path, w, name="shear"):
    out = tmp_path / name
    capture({"name": "spec", "kind": "cloth", "world": w,
             "experiment": {"name": "shear", "type": "shear", "role": "fit"}}, out, progress=False)
    return read_bundle(out)


def rms_per_frame(exp, xs):
    """RMS over the observed vertices of the 3-D distance to the observation, per frame (m)."""
    out = []
    for f, x in enumerate(xs):
        r = exp.residual(f, x)[exp.weight[f] > 0]
        out.append(np.sqrt(np.mean(np.sum(r * r, axis=1))))
    return np.array(out)


def test_world_frame_is_a_planar_one_degree_of_freedom_mechanism(tmp_path):
    b = shear_bundle(tmp_path, world(10, QUIET))
    frame = b.experiment["frame"]
    assert frame["bars"] == ["upper_right", "lower_right", "lower_left", "upper_left"]
    assert [c.name for c in b.cords] == ["shear"] and b.cords[0].clip == "lower_right"
    P = np.array(frame["pins_m"])
    np.testing.assert_allclose(P[2] - P[1], P[3] - P[0], atol=1e-15)          # a parallelogram (a square)
    # every load lies in the plane of the frame: the sample stays exactly planar
    assert np.all(b.tracked.positions[..., 1][np.isfinite(b.tracked.positions[..., 1])] == 0.0)
    # the bars are hinged: adjacent bars carry their common pin to the same place in every frame
    pins = []
    for i in range(4):
        A, B = b.clip(frame["bars"][i - 1]).poses, b.clip(frame["bars"][i]).poses
        pa = np.einsum("fij,j->fi", A[:, :3, :3], P[i]) + A[:, :3, 3]
        pb = np.einsum("fij,j->fi", B[:, :3, :3], P[i]) + B[:, :3, 3]
        np.testing.assert_allclose(pa, pb, atol=1e-12)
        pins.append(pb)
    np.testing.assert_allclose(pins[0], np.broadcast_to(P[0], pins[0].shape), atol=1e-15)     # held
    np.testing.assert_allclose(pins[2][:, 0], 0.0, atol=1e-12)               # pulled straight down
    drop = P[2, 2] - pins[2][:, 2]
    T = b.cords[0].tension_N
    load = [i for i, lab in enumerate(b.frame_labels) if lab == "load"][:4]
    assert drop[0] > 0                                                        # gravity alone shears it
    assert np.all(np.diff(drop[load]) > 0) and np.all(np.diff(T[load]) > 0)
    for i in load:                                                            # unloading retraces loading
        np.testing.assert_allclose(drop[len(T) - 1 - i], drop[i], atol=1e-9)
    np.testing.assert_allclose(b.cords[0].direction, np.broadcast_to([0.0, 0.0, -1.0], (len(T), 3)), atol=1e-12)
    # the bars turn about the frame normal (y) by +-theta/2, in opposite senses for neighbours
    turn = np.array([np.arctan2(c.poses[:, 0, 2], c.poses[:, 0, 0]) for c in b.clips])
    np.testing.assert_allclose(turn[0], -turn[1], atol=1e-12)
    np.testing.assert_allclose(turn[0], turn[2], atol=1e-12)
    assert np.all(np.abs(turn[0]) > 0)


def test_fitter_frame_reproduces_the_world_at_the_truth(tmp_path):
    """In-family forward check: the fitter's frame (its own grid, the measured cord forces) at the
    truth's parameters reproduces the noise-free world, and the cord force it predicts at the
    measured frame angle is the measured one."""
    b = shear_bundle(tmp_path, world(12, QUIET))
    vals = {"stretch_warp": [150.0], "stretch_weft": [150.0], "shear": [75.0], "bend_warp": [6e-6],
            "bend_weft": [6e-6]}
    exp = build_experiment(b, lambda mesh, warp: build_model("stvk", mesh, warp, values=vals), 8)
    assert exp.scene.frame is not None and exp.scene.driven == [1] and exp.scene.dirichlet == []
    err, xs = experiment_errors(exp, exp.scene.model)
    assert err["max_vertex_error_mm"] < 0.01
    assert err["force_rms_N"] < 1e-3
    theta = [exp.scene.frame.angle(x, exp.scene.clips, exp.scene.rest_xyz) for x in xs]
    measured = [exp.scene.frame.angle_from_poses([bc.poses[k] for k in exp.scene.frame.bars]) for bc in exp.frames]
    np.testing.assert_allclose(theta, measured, atol=1e-5)
    assert 0.05 < max(theta) < 0.15                     # a few degrees of shear at the peak


@pytest.mark.parametrize("world_div, fit_div", [(14, 8), (16, 6)])
def test_shear_fit_at_the_noise_floor_and_within_3_percent(tmp_path, world_div, fit_div):
    """Isotropic linear St.VK truth on a 14-division jittered world, noisy; St.VK fit on an 8-division
    grid (shear stage alone: the frame keeps the edge lengths, so the stretch curves hardly matter).
    The residual per frame at the fitted shear stiffness is the noise's (RMS 3-D distance sqrt(3)
    sigma) and the fitted probe stiffness is within 3% of the truth's."""
    w = world(world_div, NOISE)
    b = shear_bundle(tmp_path, w)
    result, exps, cache = fit_model([b], "stvk", divisions=fit_div, max_knots=1, progress=False)
    p = result["parameters"]
    curves = {c: StiffnessCurve(p[c]["knots"]) for c in p}
    values = {c: np.asarray(p[c]["values"], float) for c in p}
    (exp,) = exps
    xs = [cache[(exp.name, f)] for f in range(exp.n_frames)]
    rms = rms_per_frame(exp, xs)
    print("shear RMS per frame (mm):", np.round(rms * 1e3, 3))
    assert np.all(rms < 1.15 * np.sqrt(3) * SIGMA)
    at = 0.5 * strain_range(Problem(exps, curves, values, ("shear",), cache), "shear")
    k_fit = probe("stvk", curves, values, "shear", at)
    k_true = float(truth_curves(w)["shear"](np.array([at]))[0])
    print(f"shear at gamma={at:.4f}: fitted {k_fit:.2f} N/m, truth {k_true:.2f} N/m")
    assert abs(k_fit - k_true) <= 0.03 * k_true


def test_bad_frame_description_names_the_field(tmp_path):
    b = shear_bundle(tmp_path, world(8, QUIET))
    factory = lambda mesh, warp: build_model("stvk", mesh, warp)  # noqa: E731
    good = dict(b.experiment["frame"])
    cases = [({**good, "bars": good["bars"][:3]}, r"experiment\.frame\.bars"),
             ({**good, "pins_m": good["pins_m"][:3]}, r"experiment\.frame\.pins_m"),
             ({**good, "pins_m": [good["pins_m"][0], good["pins_m"][1], [0.0, 0.0, -0.1], good["pins_m"][3]]},
              r"experiment\.frame\.pins_m: .*parallelogram"),
             ({**good, "bars": good["bars"][2:] + good["bars"][:2]}, r"experiment\.frame: the cords")]
    for frame, msg in cases:
        b.experiment["frame"] = frame
        with pytest.raises(ValueError, match=msg):
            build_experiment(b, factory, 6)
