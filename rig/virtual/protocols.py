"""The seven cloth experiments of Miguel et al. 2012 (notes sec. 3.5) as world scenes + load
schedules: two uniaxial stretches, an approximate picture-frame shear, two cantilever bends
off a table edge, and two corner pulls for validation.

World frame: z up, metres. Material coordinates u (warp), v (weft) in [0, 0.1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import SIZE, ClipBody, CordSpec, Load, Scene, WorldMesh

FRAME_DT = 2.0                   # s per frame
BAR_DEPTH = 0.006                # m, a bar clip grips a strip this deep along a whole edge
ROUND_RADIUS = 0.005             # m, a round clip grips a disc of this radius...
ROUND_INSET = 0.004              # ...centred this far in from the corner along both axes
ROUND_MIN_VERTICES = 3           # a coarse world mesh may have no vertex in the disc
BAR_MASS, ROUND_MASS = 0.010, 0.003
OVERHANGS_MM = (10, 20, 35, 50, 65, 80)
PULL_PULLEY = np.array([0.0, 0.0, -0.6])


@dataclass
class Protocol:
    scene: Scene
    loads: list[Load]
    labels: list[str]
    time_s: np.ndarray
    supports: list[dict]         # bundle Support fields


# --- placements and clip regions -------------------------------------------------------

def hanging(uv: np.ndarray, direction: str) -> np.ndarray:
    """Hanging in the x-z plane with the `direction` axis vertical, top edge at z = 0."""
    a, b = (uv[:, 0], uv[:, 1]) if direction == "warp" else (uv[:, 1], uv[:, 0])
    return np.column_stack([b - SIZE / 2, np.zeros(len(uv)), -a])


def flat(uv: np.ndarray, direction: str) -> np.ndarray:
    """Flat on the table (x <= 0) with the `direction` axis along x, leading edge at x = 0."""
    a, b = (uv[:, 0], uv[:, 1]) if direction == "warp" else (uv[:, 1], uv[:, 0])
    return np.column_stack([a - SIZE, b - SIZE / 2, np.zeros(len(uv))])


def bar_vertices(uv: np.ndarray, axis: int, far: bool) -> np.ndarray:
    """Vertices of the strip BAR_DEPTH deep along the edge uv[axis] = 0 (or = SIZE if far)."""
    s = SIZE - uv[:, axis] if far else uv[:, axis]
    return np.flatnonzero(s <= BAR_DEPTH + 1e-12)


def round_vertices(uv: np.ndarray, corner) -> np.ndarray:
    """Vertices within ROUND_RADIUS of the point inset ROUND_INSET from `corner` (u, v); at
    least the ROUND_MIN_VERTICES nearest, so that a coarse mesh still holds the clip."""
    corner = np.asarray(corner, dtype=float)
    centre = corner + ROUND_INSET * np.where(corner > 0, -1.0, 1.0)
    d = np.linalg.norm(uv - centre, axis=1)
    inside = np.flatnonzero(d <= ROUND_RADIUS)
    if len(inside) >= ROUND_MIN_VERTICES:
        return inside
    return np.sort(np.argsort(d, kind="stable")[:ROUND_MIN_VERTICES])


def bar(name, uv, axis, far, fixed):
    return ClipBody(name, bar_vertices(uv, axis, far), "bar", BAR_MASS, fixed)


def round_clip(name, uv, corner):
    return ClipBody(name, round_vertices(uv, corner), "round", ROUND_MASS, False)


# --- load schedules --------------------------------------------------------------------

def triangle(cycles: int, frames_per_ramp: int, peak: float):
    """`cycles` triangular 0 -> peak -> 0 ramps: values and load/unload labels, 2 n r + 1 frames."""
    f = np.arange(2 * cycles * frames_per_ramp + 1)
    q = (f / frames_per_ramp) % 2.0
    values = peak * np.where(q <= 1.0, q, 2.0 - q)
    labels = ["load" if i == 0 or ((i - 1) // frames_per_ramp) % 2 == 0 else "unload" for i in f]
    return values, labels


def _loads(tensions: np.ndarray, n_clips: int, dirichlet=None) -> list[Load]:
    """One Load per frame from (T, n_cords) tensions and optional (T, n_clips, 3) translations."""
    T = len(tensions)
    dirichlet = np.zeros((T, n_clips, 3)) if dirichlet is None else dirichlet
    return [Load(tensions[f].astype(float), dirichlet[f], 1.0) for f in range(T)]


# --- the experiments -------------------------------------------------------------------

def stretch(mesh, material, direction, P):
    uv = mesh.uv
    axis = 0 if direction == "warp" else 1
    clips = [bar("top", uv, axis, False, True), bar("bottom", uv, axis, True, False)]
    cords = [CordSpec("pull", 1, PULL_PULLEY)]
    T, labels = triangle(P["cycles"], P["frames_per_ramp"], P["max_force_N"])
    scene = Scene(mesh, material, hanging(uv, direction), clips, cords)
    return scene, _loads(T[:, None], 2), labels, []


def shear(mesh, material, direction, P):
    uv = mesh.uv
    clips = [bar("top", uv, 0, False, True), bar("bottom", uv, 0, True, False)]
    cords = [CordSpec("pretension", 1, PULL_PULLEY), CordSpec("shear", 1, np.array([0.6, 0.0, -0.1]))]
    Ts, labels = triangle(max(1, P["cycles"] - 1), P["frames_per_ramp"], 0.5 * P["max_force_N"])
    Tp = np.full_like(Ts, 0.3 * P["max_force_N"])
    scene = Scene(mesh, material, hanging(uv, "warp"), clips, cords)
    return scene, _loads(np.column_stack([Tp, Ts]), 2), labels, []


def bend(mesh, material, direction, P):
    uv = mesh.uv
    axis = 0 if direction == "warp" else 1
    clips = [bar("pusher", uv, axis, False, True)]
    over = np.array(OVERHANGS_MM) * 1e-3
    dirichlet = np.zeros((len(over), 1, 3))
    dirichlet[:, 0, 0] = over
    table = {"type": "plane", "point": np.zeros(3), "normal": np.array([0.0, 0.0, 1.0]),
             "edge_point": np.zeros(3), "edge_normal": np.array([1.0, 0.0, 0.0])}
    scene = Scene(mesh, material, flat(uv, direction), clips, [], table=True)
    return scene, _loads(np.zeros((len(over), 0)), 1, dirichlet), ["load"] * len(over), [table]


def corner_pull(mesh, material, variant, P):
    uv = mesh.uv
    top = bar("top", uv, 0, False, True)
    Tm = P["max_force_N"]
    if variant == 1:
        clips = [top, round_clip("corner", uv, (SIZE, SIZE))]
        cords = [CordSpec("corner", 1, np.array([0.45, 0.0, -0.45]))]
        T, labels = triangle(1, P["frames_per_ramp"], 0.5 * Tm)
        tensions = T[:, None]
    elif variant == 2:
        clips = [top, round_clip("corner_left", uv, (SIZE, 0.0)), round_clip("corner_right", uv, (SIZE, SIZE))]
        cords = [CordSpec("left", 1, np.array([-0.45, 0.0, -0.5])),
                 CordSpec("right", 2, np.array([0.45, 0.0, -0.5]))]
        ramp, labels = triangle(1, P["frames_per_ramp"], 1.0)
        tensions = np.column_stack([0.4 * Tm * ramp, 0.6 * Tm * ramp])
    else:
        raise ValueError(f"experiment.variant: corner_pull has variants 1 and 2, not {variant!r}")
    scene = Scene(mesh, material, hanging(uv, "warp"), clips, cords)
    return scene, _loads(tensions, len(clips)), labels, []


def build(experiment: dict, protocol: dict, mesh: WorldMesh, material) -> Protocol:
    """Scene, per-frame loads, labels, times and supports of `experiment` ({type, direction,
    variant, ...}) under `protocol` ({max_force_N, cycles, frames_per_ramp})."""
    P = {"max_force_N": float(protocol.get("max_force_N", 1.5)), "cycles": int(protocol.get("cycles", 3)),
         "frames_per_ramp": int(protocol.get("frames_per_ramp", 6))}
    if P["cycles"] < 1 or P["frames_per_ramp"] < 1 or P["max_force_N"] <= 0:
        raise ValueError(f"world.protocol: cycles and frames_per_ramp must be >= 1 and max_force_N > 0, found {P}")
    kind = experiment.get("type")
    direction = experiment.get("direction", "warp")
    if direction not in ("warp", "weft"):
        raise ValueError(f"experiment.direction: {direction!r}, expected warp or weft")
    if kind == "stretch":
        parts = stretch(mesh, material, direction, P)
    elif kind == "shear":
        parts = shear(mesh, material, direction, P)
    elif kind == "bend":
        parts = bend(mesh, material, direction, P)
    elif kind == "corner_pull":
        parts = corner_pull(mesh, material, int(experiment.get("variant", 1)), P)
    else:
        raise ValueError(f"experiment.type: {kind!r} is not one of stretch, shear, bend, corner_pull")
    scene, loads, labels, supports = parts
    return Protocol(scene, loads, labels, FRAME_DT * np.arange(len(loads)), supports)
