"""The seven cloth experiments of Miguel et al. 2012 (notes sec. 3.5) as world scenes + load
schedules: two uniaxial stretches, an approximate picture-frame shear, two cantilever bends
off a table edge (or, `support: clamp`, from a tilting clamp), and two corner pulls for validation.

World frame: z up, metres. Material coordinates u (warp), v (weft) in [0, 0.1].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import SIZE, ClipBody, CordSpec, FrameSpec, Load, Scene, WorldMesh

FRAME_DT = 2.0                   # s per frame
STEP_RISE_S = 0.2                # s, a step of the step-and-hold protocol reaches its level in this time
BAR_DEPTH = 0.006                # m, a bar clip grips a strip this deep along a whole edge
ROUND_RADIUS = 0.005             # m, a round clip grips a disc of this radius...
ROUND_INSET = 0.004              # ...centred this far in from the corner along both axes
ROUND_MIN_VERTICES = 3           # a coarse world mesh may have no vertex in the disc
BAR_MASS, ROUND_MASS = 0.010, 0.003
OVERHANGS_MM = (10, 20, 35, 50, 65, 80)
CLAMP_DEPTH = 0.015              # m, the clamp of a clamped bend test grips this deep (its edge a straight mesh row)
TILTS_DEG = (45, 15, -15, -30)    # the clamp's tilt below the horizontal, per frame (negative: up)
PULL_PULLEY = np.array([0.0, 0.0, -0.6])
FRAME_BARS = ("upper_right", "lower_right", "lower_left", "upper_left")   # bar i: pin i -> pin i+1
FRAME_CORNERS = np.array([[0.0, 0.0], [SIZE, 0.0], [SIZE, SIZE], [0.0, SIZE]])   # pins (u, v)
FRAME_PULLEY_DROP = 0.5          # m, the shear cord runs from pin 2 straight down to its pulley


@dataclass
class Protocol:
    scene: Scene
    loads: list[Load]
    labels: list[str]
    time_s: np.ndarray
    supports: list[dict]         # bundle Support fields
    path: list[Load] | None = None   # the load history the world follows (the frames and the knots
                                     # between them, Load.time in s); None: the frame loads
    path_frames: np.ndarray | None = None   # index in `path` of each frame


# --- placements and clip regions -------------------------------------------------------

def hanging(uv: np.ndarray, direction: str) -> np.ndarray:
    """Hanging in the x-z plane with the `direction` axis vertical, top edge at z = 0."""
    a, b = (uv[:, 0], uv[:, 1]) if direction == "warp" else (uv[:, 1], uv[:, 0])
    return np.column_stack([b - SIZE / 2, np.zeros(len(uv)), -a])


def flat(uv: np.ndarray, direction: str) -> np.ndarray:
    """Flat on the table (x <= 0) with the `direction` axis along x, leading edge at x = 0."""
    a, b = (uv[:, 0], uv[:, 1]) if direction == "warp" else (uv[:, 1], uv[:, 0])
    return np.column_stack([a - SIZE, b - SIZE / 2, np.zeros(len(uv))])


def diamond(uv: np.ndarray) -> np.ndarray:
    """The picture frame's placement: in the x-z plane with the u+v diagonal vertical, corner
    (0, 0) (the held pin) at the origin on top, corner (SIZE, SIZE) (the pulled pin) below it."""
    return np.column_stack([(uv[:, 0] - uv[:, 1]) / np.sqrt(2), np.zeros(len(uv)),
                            -(uv[:, 0] + uv[:, 1]) / np.sqrt(2)])


def edge_vertices(uv: np.ndarray, a, b) -> np.ndarray:
    """Vertices on the boundary segment from corner a (included) to corner b (excluded)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    t = (uv - a) @ d / (d @ d)
    off = np.abs((uv - a) @ np.array([-d[1], d[0]])) / np.linalg.norm(d)
    return np.flatnonzero((off <= 1e-12) & (t >= -1e-12) & (t < 1.0 - 1e-9))


def bar_vertices(uv: np.ndarray, axis: int, far: bool, depth: float = BAR_DEPTH) -> np.ndarray:
    """Vertices of the strip `depth` deep along the edge uv[axis] = 0 (or = SIZE if far)."""
    s = SIZE - uv[:, axis] if far else uv[:, axis]
    return np.flatnonzero(s <= depth + 1e-12)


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


def timed_triangle(P):
    """triangle() with the rate protocol: cycle c's frames FRAME_DT / rate_factors[c] apart (so
    its load rate is max_force_N r_c / (frames_per_ramp FRAME_DT) N/s) and `hold_frames` frames
    held at the first peak ("hold"): values, labels and frame times (s)."""
    values, labels = triangle(P["cycles"], P["frames_per_ramp"], P["max_force_N"])
    rates, hold, r = P["rate_factors"], P["hold_frames"], P["frames_per_ramp"]
    if rates is None and hold == 0:
        return values, labels, FRAME_DT * np.arange(len(values))
    rates = rates or [1.0] * P["cycles"]
    dt = np.array([FRAME_DT / rates[(f - 1) // (2 * r)] for f in range(1, len(values))])
    if hold:
        values = np.concatenate([values[:r + 1], np.full(hold, values[r]), values[r + 1:]])
        labels = labels[:r + 1] + ["hold"] * hold + labels[r + 1:]
        dt = np.concatenate([dt[:r], np.full(hold, FRAME_DT), dt[r:]])
    return values, labels, np.concatenate([[0.0], np.cumsum(dt)])


def step_and_hold(loads, labels, times, per_level: int):
    """The step-and-hold protocol: each level after frame 0 reached in STEP_RISE_S and held
    for `per_level` frames (the interval of its original frame apart); the path gets a knot at
    the end of each rise. (frame loads, labels, frame times, path, path index of the frames)."""
    f_loads, f_labels, f_times, path, index = [loads[0]], [labels[0]], [times[0]], [loads[0]], [0]
    t = times[0]
    for k in range(1, len(loads)):
        dt = times[k] - times[k - 1]
        path.append(Load(loads[k].tension, loads[k].dirichlet, loads[k].gravity, t + min(STEP_RISE_S, dt / 2)))
        for _ in range(per_level):
            t += dt
            load = Load(loads[k].tension, loads[k].dirichlet, loads[k].gravity, t)
            f_loads.append(load), f_labels.append(labels[k]), f_times.append(t)
            index.append(len(path))
            path.append(load)
    return f_loads, f_labels, np.array(f_times), path, np.array(index)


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
    T, labels, times = timed_triangle(P)
    scene = Scene(mesh, material, hanging(uv, direction), clips, cords)
    return scene, _loads(T[:, None], 2), labels, [], times


def shear(mesh, material, direction, P):
    """The approximate picture frame (notes sec. 3.5): four bar clips hold the sample's edges and
    are hinged at its corners (their clamp lines meet at the pins), so the frame is a mechanism
    with one degree of freedom, the shear angle. The sample hangs in the vertical x-z plane from
    the held corner (0, 0); a cord pulls the opposite corner straight down (load and unload) and
    gravity (bars and cloth) acts along the same diagonal, so every load lies in the sample's plane."""
    uv = mesh.uv
    clips = [ClipBody(FRAME_BARS[i], edge_vertices(uv, FRAME_CORNERS[i], FRAME_CORNERS[(i + 1) % 4]),
                      "bar", BAR_MASS, False) for i in range(4)]
    pins = diamond(FRAME_CORNERS)
    cords = [CordSpec("shear", 1, pins[2] + np.array([0.0, 0.0, -FRAME_PULLEY_DROP]))]
    Ts, labels = triangle(max(1, P["cycles"] - 1), P["frames_per_ramp"], 0.5 * P["max_force_N"])
    scene = Scene(mesh, material, diamond(uv), clips, cords, frame=FrameSpec([0, 1, 2, 3], pins, 1))
    return scene, _loads(Ts[:, None], 4), labels, []


def bend(mesh, material, direction, P, support="table_edge"):
    """A cantilever bend (notes sec. 3.5). table_edge: a bar pushes the sample flat over a table
    edge in OVERHANGS_MM steps, so that it droops under its own weight. clamp: the sample's trailing
    CLAMP_DEPTH strip is held in a clamp that tilts about its front line by TILTS_DEG, the rest of
    it cantilevered with no table: no contact, and the clamp line is a vertex row of every mesh,
    while the tilt sweeps the curvature at the clamp (for a long strip, ~ sin of half the angle
    between the clamp and the vertical)."""
    if support == "clamp":
        return clamped(mesh, material, direction)
    if support != "table_edge":
        raise ValueError(f"experiment.support: {support!r}, expected table_edge or clamp")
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


def straight_lines(experiment: dict) -> list[tuple[int, float]]:
    """(axis, coordinate) of the lines the world mesh of `experiment` must keep straight: the edge
    of a clamped bend's clamp (a row of a jittered mesh would make it jagged)."""
    if experiment.get("type") == "bend" and experiment.get("support") == "clamp":
        return [(0 if experiment.get("direction", "warp") == "warp" else 1, CLAMP_DEPTH)]
    return []


def clamped(mesh, material, direction):
    uv = mesh.uv
    axis = 0 if direction == "warp" else 1
    X = flat(uv, direction)
    pivot = np.array([-SIZE + CLAMP_DEPTH, 0.0, 0.0])
    clamp = ClipBody("clamp", bar_vertices(uv, axis, False, CLAMP_DEPTH), "bar", BAR_MASS, True, pivot)
    turns = np.radians(TILTS_DEG)
    loads = [Load(np.zeros(0), np.zeros((1, 3)), 1.0, turn=np.array([a])) for a in turns]
    return Scene(mesh, material, X, [clamp], []), loads, ["load"] * len(turns), []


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
    variant, ...}) under `protocol` ({max_force_N, cycles, frames_per_ramp}, and the options
    hold_frames, rate_factors (stretch: see timed_triangle), loading: ramp | step, step_frames)."""
    P = {"max_force_N": float(protocol.get("max_force_N", 1.5)), "cycles": int(protocol.get("cycles", 3)),
         "frames_per_ramp": int(protocol.get("frames_per_ramp", 6))}
    if P["cycles"] < 1 or P["frames_per_ramp"] < 1 or P["max_force_N"] <= 0:
        raise ValueError(f"world.protocol: cycles and frames_per_ramp must be >= 1 and max_force_N > 0, found {P}")
    P.update(protocol_options(protocol, P["cycles"]))
    kind = experiment.get("type")
    direction = experiment.get("direction", "warp")
    if direction not in ("warp", "weft"):
        raise ValueError(f"experiment.direction: {direction!r}, expected warp or weft")
    if kind == "stretch":
        parts = stretch(mesh, material, direction, P)
    elif kind == "shear":
        parts = shear(mesh, material, direction, P)
    elif kind == "bend":
        parts = bend(mesh, material, direction, P, experiment.get("support", "table_edge"))
    elif kind == "corner_pull":
        parts = corner_pull(mesh, material, int(experiment.get("variant", 1)), P)
    else:
        raise ValueError(f"experiment.type: {kind!r} is not one of stretch, shear, bend, corner_pull")
    scene, loads, labels, supports = parts[:4]
    times = parts[4] if len(parts) > 4 else FRAME_DT * np.arange(len(loads))
    for load, t in zip(loads, times):
        load.time = float(t)
    if P["loading"] == "step":
        loads, labels, times, path, index = step_and_hold(loads, labels, times, P["step_frames"])
        return Protocol(scene, loads, labels, times, supports, path, index)
    return Protocol(scene, loads, labels, times, supports)


def protocol_options(protocol: dict, cycles: int) -> dict:
    """The optional protocol keys, checked (errors name the key); their defaults are today's protocol."""
    hold, rates = protocol.get("hold_frames", 0), protocol.get("rate_factors")
    loading, per_level = protocol.get("loading", "ramp"), protocol.get("step_frames", 2)
    if isinstance(hold, bool) or not isinstance(hold, int) or hold < 0:
        raise ValueError(f"world.protocol.hold_frames: expected an integer >= 0, found {hold!r}")
    if rates is not None:
        if (not isinstance(rates, list) or len(rates) != cycles
                or not all(isinstance(r, (int, float)) and not isinstance(r, bool) and r > 0 for r in rates)):
            raise ValueError(f"world.protocol.rate_factors: expected {cycles} positive numbers (one per "
                             f"cycle), found {rates!r}")
        rates = [float(r) for r in rates]
    if loading not in ("ramp", "step"):
        raise ValueError(f"world.protocol.loading: {loading!r}, expected ramp or step")
    if isinstance(per_level, bool) or not isinstance(per_level, int) or per_level < 1:
        raise ValueError(f"world.protocol.step_frames: expected an integer >= 1, found {per_level!r}")
    return {"hold_frames": hold, "rate_factors": rates, "loading": loading, "step_frames": per_level}
