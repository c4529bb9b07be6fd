"""Validation errors of a cloth model on one experiment: vertex error (mm) and force error (N)."""
from __future__ import annotations

import numpy as np

from ddsim.cloth.experiment import initial_positions
from ddsim.cloth.statics import ClipBC, FrameBC, Scene
from ddsim.solve import SolveError


def simulate(exp, model, cache=None):
    """Positions (T, V, 3) of every frame under the measured forces (warm-started in sequence)."""
    xs, x_prev, bc_prev = [], None, None
    for f, bc in enumerate(exp.frames):
        x0 = cache.get((exp.name, f)) if cache else None
        if x0 is None:
            x0 = initial_positions(exp, f, x_prev, bc_prev)
        x, _ = exp.scene.solve(bc, x0, model, label=f"{exp.name} frame {f}")
        xs.append(x)
        x_prev, bc_prev = x, bc
    return np.asarray(xs)


def vertex_errors(exp, xs):
    """Distances (T, P) between simulated and observed points; NaN where unobserved."""
    d = np.stack([np.linalg.norm(exp.predict(x) - exp.obs[f], axis=-1) for f, x in enumerate(xs)])
    return np.where(exp.weight > 0, d, np.nan)


def predicted_cord_forces(exp, model, xs):
    """Force (T, 3) the cords must apply to the first driven clip to hold it at its measured pose:
    the cloth is solved with every clip as a Dirichlet condition, and the clip's equilibrium
    gives cord force = (force of the cloth on the clip) - clip weight."""
    sc = exp.scene
    if not sc.driven:
        return None
    if sc.frame is not None:
        return frame_cord_forces(exp, model, xs)
    k = sc.driven[0]
    fixed = Scene(model, sc.rest_xyz, sc.mass, [ClipBC(c.vertices, False, c.mass) for c in sc.clips], sc.supports)
    v = sc.clips[k].vertices
    out = []
    for f, bc in enumerate(exp.frames):
        x0 = xs[f]
        x, _ = fixed.solve(bc, x0, model, label=f"{exp.name} frame {f} (displacement control)")
        _, g, _ = fixed.total(x, bc, model, hessian=False)
        pull = g.reshape(-1, 3)[v].sum(0)            # dE/dx on the clamped vertices
        out.append(pull - sc.clips[k].mass * bc.gravity)
    return np.asarray(out)


def frame_cord_forces(exp, model, xs):
    """Force (T, 3) the cords of a picture frame must apply to hold it at its measured angle (the
    mean turn of the measured bar poses): the cloth is solved with the bars as Dirichlet conditions
    at that angle, and the force along the measured cord direction whose work along pin 2's path
    balances the cloth's and the bars' generalized force on the angle."""
    sc, fr = exp.scene, exp.scene.frame
    fixed = Scene(model, sc.rest_xyz, sc.mass, [ClipBC(c.vertices, False, c.mass) for c in sc.clips], sc.supports)
    out = []
    for f, bc in enumerate(exp.frames):
        theta = fr.angle_from_poses([bc.poses[k] for k in fr.bars])
        poses = list(bc.poses)
        for i, T in enumerate(fr.poses(theta)):
            poses[fr.bars[i]] = T
        free = FrameBC(poses, [np.zeros(3)] * len(sc.clips), bc.gravity)
        x, _ = fixed.solve(free, xs[f], model, label=f"{exp.name} frame {f} (frame angle held)")
        Q = sc.frame_torque(x, free, model)
        path = fr.pin_motion(theta)[1][2]
        F = np.asarray(bc.forces[fr.loaded], float)
        d = F / np.linalg.norm(F) if np.linalg.norm(F) > 1e-12 else path / np.linalg.norm(path)
        out.append(Q / float(d @ path) * d)
    return np.asarray(out)


def experiment_errors(exp, model, cache=None):
    """mean/max vertex error (mm) and force RMS (N) of `model` on `exp` (None where it fails)."""
    try:
        xs = simulate(exp, model, cache)
    except SolveError as err:
        return {"mean_vertex_error_mm": None, "max_vertex_error_mm": None, "force_rms_N": None,
                "failed": str(err)}, None
    d = vertex_errors(exp, xs)
    out = {"mean_vertex_error_mm": float(np.nanmean(d) * 1e3), "max_vertex_error_mm": float(np.nanmax(d) * 1e3)}
    try:
        F = predicted_cord_forces(exp, model, xs)
    except SolveError:
        F = None
    if F is None:
        out["force_rms_N"] = None
    else:
        k = exp.scene.driven[0]
        meas = np.array([bc.forces[k] for bc in exp.frames])
        out["force_rms_N"] = float(np.sqrt(np.mean(np.sum((F - meas) ** 2, axis=1))))
    return out, xs
