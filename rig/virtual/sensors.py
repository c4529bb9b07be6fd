"""What the rig's sensors report of the world: noisy tracked geometry (occluded under clips),
noisy clip poses, load cells with per-frame noise and a constant bias, and cord directions
reconstructed with a small angular error.

Every draw is made whatever the noise level (then scaled), so a noise-free capture and a
noisy one consume their random streams identically and differ only by the noise.
"""
from __future__ import annotations

import numpy as np

DIRECTION_DEG = 0.3             # std of the cord-direction error when the force sensors are noisy


def tracked(positions: np.ndarray, occluded: np.ndarray, sigma: float, rng: np.random.Generator):
    """(positions + N(0, sigma) per coordinate, confidence); NaN and confidence 0 where occluded."""
    pos = positions + sigma * rng.standard_normal(positions.shape)
    conf = np.ones(positions.shape[:2])
    pos[:, occluded] = np.nan
    conf[:, occluded] = 0.0
    return pos, conf


def clip_poses(translation: np.ndarray, sigma: float, rng: np.random.Generator, rotation=None,
               anchor=None, sigma_rad: float = 0.0) -> np.ndarray:
    """Rigid (T, 4, 4) poses: identity rotation, translation + N(0, sigma) per coordinate. A
    rotating clip (`rotation` (T, 3, 3), its rest `anchor` (3,)) is also turned about its current
    anchor by N(0, sigma_rad) about each axis (drawn after the translations)."""
    T = len(translation)
    poses = np.broadcast_to(np.eye(4), (T, 4, 4)).copy()
    poses[:, :3, 3] = translation + sigma * rng.standard_normal((T, 3))
    if rotation is None:
        return poses
    w = sigma_rad * rng.standard_normal((T, 3))
    for f in range(T):
        a = rotation[f] @ anchor + translation[f]           # where the anchor is in frame f
        angle = np.linalg.norm(w[f])
        K = np.array([[0.0, -w[f, 2], w[f, 1]], [w[f, 2], 0.0, -w[f, 0]], [-w[f, 1], w[f, 0], 0.0]])
        dR = np.eye(3) if angle == 0 else (np.eye(3) + np.sin(angle) / angle * K
                                           + (1 - np.cos(angle)) / angle ** 2 * (K @ K))
        poses[f, :3, :3] = dR @ rotation[f]
        poses[f, :3, 3] = a + dR @ (translation[f] - a) + (poses[f, :3, 3] - translation[f])
    return poses


def load_cell(tension: np.ndarray, force_rel: float, offset_N: float, rng: np.random.Generator):
    """Reading T (1 + force_rel n_f) + b: n_f ~ N(0, 1) per frame, bias b ~ N(0, offset_N) once."""
    b = offset_N * rng.standard_normal()
    return tension * (1.0 + force_rel * rng.standard_normal(len(tension))) + b


def cord_direction(direction: np.ndarray, sigma_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Unit directions turned by N(0, sigma_deg) about a random axis perpendicular to each."""
    T = len(direction)
    r = rng.standard_normal((T, 3))
    angle = np.deg2rad(sigma_deg) * rng.standard_normal(T)
    axis = r - np.einsum("ti,ti->t", r, direction)[:, None] * direction
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    out = np.cos(angle)[:, None] * direction + np.sin(angle)[:, None] * np.cross(axis, direction)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def direction_sigma_deg(noise: dict) -> float:
    """Cord directions are exact in noise-free mode; otherwise DIRECTION_DEG unless configured."""
    if "direction_deg" in noise:
        return float(noise["direction_deg"])
    noisy = any(float(noise.get(k, 0.0)) > 0 for k in ("position_m", "force_rel", "force_offset_N"))
    return DIRECTION_DEG if noisy else 0.0
