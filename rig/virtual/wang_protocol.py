"""The low-cost measurement protocol of Wang et al. 2011 (notes sec. 3.5, Fig. 20) in the
virtual world: biaxial tensile tests with hanging weights on bias-cut samples, and drape
(cantilever) bending tests, observed by a single calibrated camera.

biaxial (one bundle per sample, 35 frames): a 400 mm square sample cut at bias angle
  `bias_deg` (the warp at that angle counter-clockwise from the sample's u edge; the bundle's
  specimen.warp_angle_rad). It hangs in the vertical x-z plane in front of the board (u along
  +x, v up, the top edge v = 400 mm at z = 0), its top edge held between slats (a fixed bar
  clip). Small clips along the bottom edge carry cords with the bottom weight (0-600 g in 7
  steps, shared equally by the clips, hanging straight down); small clips along each side edge
  carry cords over pulleys beside the board with the side weight (0-400 g in 5 steps, the same
  on both sides, shared equally, cords horizontal at rest). The 7 x 5 tests are frames of one
  bundle, in boustrophedon order (side weight outer, bottom weight up then down) so that every
  test differs from the previous one by one weight step: each static solve is warm-started
  from its neighbour, and a world with history effects sees the order the frames record.
drape (one bundle per bias angle): a 200 x 50 mm strip, long axis at the bias angle from the
  warp, clamped at its rear end and advanced over a table edge in steps; it drapes under its own
  weight. The side-view curve: labelled points along the near long edge, in 2D in the x-z plane.

Observation: a single view, back-projected into the known plane (`markers.plane_origin`,
`plane_axes`): a grid of labelled markers (biaxial) or edge points (drape), each coordinate
with N(0, noise.position_m), markers under a clip are never seen, others missed at random
(`miss_rate`). Forces are known, not sensed: each cord reports the nominal m g / n of its
weight share; the world hangs the true weights, m (1 + noise.force_rel n) per cord and weight
(one draw per physical weight, reused whenever it hangs again) plus a constant per-cord
offset N(0, noise.force_offset_N) for pulley friction when a weight hangs. Clip poses are the
clips seen in the image (in-plane noise); the side cords' directions run from the seen clip to
the known pulley. Every draw comes from rig.virtual.streams(world.seed, experiment name).
"""
from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np
from scipy.spatial import Delaunay

from ddsim.io import write_bundle
from ddsim.io.bundle import Bundle, Clip, Cord, Markers, Support

from .materials import load_truth
from .world import G_ABS, GRAVITY, ClipBody, CordSpec, Load, Scene, Solver, WorldError, WorldMesh, jittered_mesh

TYPES = ("biaxial", "drape")
THICKNESS_M = 0.0005
FRAME_DT = 60.0                   # s between tests (the weights are changed by hand)

SAMPLE = 0.4                      # m, side of the biaxial sample
TOP_DEPTH = 0.01                  # m, the slats grip this much of the top edge
CLIP_RADIUS = 0.008               # m, a small (binder) clip grips a disc of this radius...
CLIP_INSET = 0.012                # ...centred this far in from the edge
CLIP_MIN_VERTICES = 1
CLIP_MASS = 0.002                 # kg per small clip (with its cord hook)
CLIP_HIDES = 0.016                # m: the camera misses markers this close to a clip's centre
PULLEY_GAP = 0.3                  # m from the sample's side edge to the side pulleys
HANG = 1000.0                     # m: a weight hanging free pulls straight down (a far pulley)

STRIP = (0.2, 0.05)               # m, drape strip length (along u) x width (along v)
PUSHER_DEPTH = 0.01               # m, the clamp holds this much of the rear end
EDGE_POINT_SPACING = 0.01         # m between the labelled points of the side-view curve

DEFAULTS = {
    "divisions": 64,              # world mesh divisions per side of the 400 mm sample
    "drape_divisions": 40,        # along the strip's length (across: in proportion)
    "bottom_g": [0, 100, 200, 300, 400, 500, 600],
    "side_g": [0, 100, 200, 300, 400],
    "bottom_clips": 5,
    "side_clips": 4,              # per side
    "overhangs_mm": [10, 20, 35, 50, 70, 100],
    "marker_spacing_m": 0.025,
    "miss_rate": 0.02,
    "substeps": 1,                # load steps per test (more: smaller steps for the solver)
}


# --- parameters and meshes -------------------------------------------------------------

def parameters(world: dict) -> dict:
    """The protocol parameters of `world.wang2011` over DEFAULTS, checked."""
    given = dict(world.get("wang2011") or {})
    unknown = sorted(set(given) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"world.wang2011: unknown field {unknown[0]!r} (known: {', '.join(sorted(DEFAULTS))})")
    P = {**DEFAULTS, **given}
    for key in ("divisions", "drape_divisions", "bottom_clips", "side_clips", "substeps"):
        if int(P[key]) != P[key] or P[key] < (4 if "divisions" in key else 1):
            raise ValueError(f"world.wang2011.{key}: {P[key]!r} must be an integer >= "
                             f"{4 if 'divisions' in key else 1}")
    for key in ("bottom_g", "side_g", "overhangs_mm"):
        v = np.asarray(P[key], dtype=float)
        if v.ndim != 1 or v.size == 0 or np.any(v < 0) or np.any(np.diff(v) <= 0):
            raise ValueError(f"world.wang2011.{key}: {P[key]!r} must be a non-empty increasing list of numbers >= 0")
    if max(P["overhangs_mm"]) * 1e-3 > STRIP[0] - PUSHER_DEPTH - 0.02:
        raise ValueError(f"world.wang2011.overhangs_mm: at most {(STRIP[0] - PUSHER_DEPTH - 0.02) * 1e3:g} mm "
                         f"for the {STRIP[0] * 1e3:g} mm strip")
    if not 0 < P["marker_spacing_m"] <= SAMPLE / 4 or not 0 <= P["miss_rate"] < 1:
        raise ValueError("world.wang2011: marker_spacing_m must be in (0, 0.1] and miss_rate in [0, 1)")
    return P


def material_uv(uv: np.ndarray, bias: float) -> np.ndarray:
    """Sample coordinates -> warp/weft coordinates (the warp at `bias` rad from u): p . e_warp,
    p . e_weft, the frame in which the world's material measures strain."""
    c, s = np.cos(bias), np.sin(bias)
    return uv @ np.array([[c, -s], [s, c]])


def jittered_rect(nu: int, nv: int, size, rng: np.random.Generator, u_lines=()):
    """world.jittered_mesh on a size[0] x size[1] rectangle with nu x nv cells; `u_lines`: columns
    at these u kept straight (no jitter along u), replacing the grid columns within 0.3 cells."""
    h = np.array([size[0] / nu, size[1] / nv])
    gu = np.linspace(0.0, size[0], nu + 1)
    fixed = np.unique(np.asarray(u_lines, float))
    if fixed.size:
        gu = np.union1d(gu[np.min(np.abs(gu[:, None] - fixed[None]), axis=1) > 0.3 * h[0]], fixed)
    uv = np.stack(np.meshgrid(gu, np.linspace(0.0, size[1], nv + 1), indexing="ij"), -1).reshape(-1, 2)
    jitter = rng.uniform(-0.25, 0.25, uv.shape) * h
    jitter[(uv == 0.0) | (uv == np.asarray(size))] = 0.0
    jitter[np.isin(uv[:, 0], fixed), 0] = 0.0
    uv = uv + jitter
    tri = Delaunay(uv).simplices.astype(np.int64)
    a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
    area2 = (b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0]
    tri = np.where((area2 < 0)[:, None], tri[:, [0, 2, 1]], tri)
    tri = tri[np.abs(area2) > 1e-9 * h.prod()]
    if np.unique(tri).size != len(uv):
        raise WorldError("jittered mesh: a vertex is in no triangle")
    return uv, tri


def locate(uv: np.ndarray, tris: np.ndarray, points: np.ndarray):
    """(triangle, barycentric weights (P, 3)) of each point in the rest mesh (nearest if outside)."""
    a, b, c = (uv[tris[:, k]] for k in range(3))
    Tinv = np.linalg.inv(np.stack([b - a, c - a], axis=-1))
    tri, w = np.empty(len(points), np.int64), np.empty((len(points), 3))
    for s in range(0, len(points), 64):
        lam = np.einsum("fij,pfj->pfi", Tinv, points[s:s + 64, None, :] - a[None])
        bary = np.concatenate([1 - lam.sum(-1, keepdims=True), lam], axis=-1)
        t = bary.min(-1).argmax(1)
        tri[s:s + 64], w[s:s + 64] = t, bary[np.arange(len(t)), t]
    w = np.clip(w, 0.0, None)
    return tri, w / w.sum(1, keepdims=True)


def disc_vertices(uv: np.ndarray, centre, taken: np.ndarray) -> np.ndarray:
    """Vertices a small clip at `centre` grips that no other clip holds (at least the nearest
    free one, so that a coarse world mesh still holds every clip)."""
    d = np.linalg.norm(uv - np.asarray(centre, float), axis=1)
    d[taken] = np.inf
    inside = np.flatnonzero(d <= CLIP_RADIUS)
    return inside if len(inside) >= CLIP_MIN_VERTICES else np.sort(np.argsort(d, kind="stable")[:CLIP_MIN_VERTICES])


# --- the biaxial tensile test ----------------------------------------------------------

def test_order(bottom_g, side_g) -> list[tuple[float, float]]:
    """(bottom, side) grams of every test: side weight outer, bottom weight up, then down."""
    order = []
    for j, s in enumerate(side_g):
        order += [(b, s) for b in (bottom_g if j % 2 == 0 else bottom_g[::-1])]
    return order


def clip_centres(P) -> dict:
    """Sample (u, v) of every small clip, by name, and the edge it pulls: bottom, left, right."""
    nb, ns = int(P["bottom_clips"]), int(P["side_clips"])
    out = {f"bottom_{i}": ((i + 0.5) / nb * SAMPLE, CLIP_INSET, "bottom") for i in range(nb)}
    free = SAMPLE - TOP_DEPTH
    for side, u in (("left", CLIP_INSET), ("right", SAMPLE - CLIP_INSET)):
        out.update({f"{side}_{j}": (u, (j + 0.5) / ns * free, side) for j in range(ns)})
    return out


def hanging(uv: np.ndarray) -> np.ndarray:
    """Rest placement: the sample in the x-z plane, u along +x centred on x = 0, v up, top at z = 0."""
    return np.column_stack([uv[:, 0] - SAMPLE / 2, np.zeros(len(uv)), uv[:, 1] - SAMPLE])


def biaxial_scene(uv, mesh, material, P):
    """Scene of a sample with its slats, clips and cords; and the cord -> edge list."""
    X = hanging(uv)
    clips = [ClipBody("top", np.flatnonzero(uv[:, 1] >= SAMPLE - TOP_DEPTH - 1e-12), "bar", 0.0, True)]
    taken = np.zeros(len(uv), bool)
    taken[clips[0].vertices] = True
    cords, edges = [], []
    for name, (u, v, edge) in clip_centres(P).items():
        clips.append(ClipBody(name, disc_vertices(uv, (u, v), taken), "round", CLIP_MASS, False))
        taken[clips[-1].vertices] = True
        anchor = X[clips[-1].vertices].mean(0)
        if edge == "bottom":
            pulley = anchor + np.array([0.0, 0.0, -HANG])
        else:
            sign = -1.0 if edge == "left" else 1.0
            pulley = np.array([sign * (SAMPLE / 2 + PULLEY_GAP), 0.0, anchor[2]])
        cords.append(CordSpec(name, len(clips) - 1, pulley))
        edges.append(edge)
    return Scene(mesh, material, X, clips, cords), edges


def weight_tensions(order, edges, P, noise, rng):
    """(nominal, true) cord tensions (T, n_cords), N: each edge's weight m shared by its clips."""
    share = {"bottom": int(P["bottom_clips"]), "left": int(P["side_clips"]), "right": int(P["side_clips"])}
    masses = {"bottom": sorted({b for b, _ in order}), "left": sorted({s for _, s in order})}
    masses["right"] = masses["left"]
    # one relative error per physical weight (cord, nominal mass) and one friction offset per cord
    rel = {(i, m): float(rng.standard_normal()) for i, e in enumerate(edges) for m in masses[e]}
    off = rng.standard_normal(len(edges))
    nominal = np.zeros((len(order), len(edges)))
    true = np.zeros_like(nominal)
    for f, (b, s) in enumerate(order):
        for i, e in enumerate(edges):
            m = b if e == "bottom" else s
            nominal[f, i] = m * 1e-3 * G_ABS / share[e]
            if m > 0:
                true[f, i] = (nominal[f, i] * (1 + noise["force_rel"] * rel[(i, m)])
                              + noise["force_offset_N"] * off[i])
    return nominal, np.maximum(true, 0.0)


def marker_grid(P):
    """Names and sample (u, v) of the marker grid (none under the slats)."""
    h = float(P["marker_spacing_m"])
    us = np.arange(h, SAMPLE - 0.5 * h + 1e-9, h)
    vs = us[us < SAMPLE - TOP_DEPTH - 0.005]
    names, pts = [], []
    for r, v in enumerate(vs):
        for c, u in enumerate(us):
            names.append(f"m{r:02d}_{c:02d}")
            pts.append((u, v))
    return names, np.array(pts)


# --- the drape test --------------------------------------------------------------------

def drape_scene(uv, mesh, material):
    X = np.column_stack([uv[:, 0] - STRIP[0], uv[:, 1] - STRIP[1] / 2, np.zeros(len(uv))])
    pusher = ClipBody("clamp", np.flatnonzero(uv[:, 0] <= PUSHER_DEPTH + 1e-12), "bar", 0.0, True)
    return Scene(mesh, material, X, [pusher], [], table=True)


def drape_lines(overhangs_m):
    """Material lines u on the table edge in some test (the world's table rests on each such
    column: world.table_terms), and the clamp's edge. Without them a triangle across the edge cuts
    its corner, and the fold lies up to a cell from the edge (1-2 mm between 30 and 60 divisions)."""
    return [STRIP[0] - o for o in overhangs_m] + [PUSHER_DEPTH]


TABLE = {"type": "plane", "point": np.zeros(3), "normal": np.array([0.0, 0.0, 1.0]),
         "edge_point": np.zeros(3), "edge_normal": np.array([1.0, 0.0, 0.0])}


# --- solving: one warm-started static equilibrium per test ------------------------------

def predict(history, load: Load):
    """Warm start for `load`: the last solution plus the change between two earlier solutions
    whose loads differ by the same step (a secant predictor on the test grid), else the last one."""
    last_load, last = history[-1]
    step = np.concatenate([load.tension - last_load.tension, (load.dirichlet - last_load.dirichlet).ravel()])
    if not np.any(step):
        return last
    best, best_d = None, np.inf
    for j in range(len(history)):
        for k in range(len(history)):
            lj, lk = history[j][0], history[k][0]
            dj = np.concatenate([lj.tension - lk.tension, (lj.dirichlet - lk.dirichlet).ravel()])
            if j == k or not np.allclose(dj, step, atol=1e-12):
                continue
            dist = np.abs(lk.tension - last_load.tension).sum() + np.abs(lk.dirichlet - last_load.dirichlet).sum()
            if dist < best_d - 1e-12 or (dist <= best_d + 1e-12 and k > (best[1] if best else -1)):
                best, best_d = (j, k), dist
    if best is None:
        return last
    sj, sk = history[best[0]][1], history[best[1]][1]
    return dataclasses.replace(last, x=last.x + sj.x - sk.x, t=last.t + sj.t - sk.t)


def solve_tests(scene: Scene, loads: list[Load], substeps: int, label: str, progress=None):
    """Static equilibrium of every test in order (world.Solver, load continuation), each from
    a predicted warm start; `substeps` intermediate loads between consecutive tests."""
    solver = Solver(scene, label)
    state, prev = scene.rest_state(), scene.zero_load()
    history, out = [(prev, state)], []
    for f, load in enumerate(loads):
        guess = predict(history, load) if f > 0 else state
        for k in range(1, substeps):
            mid = prev.lerp(load, k / substeps)
            guess = solver.step(guess, prev, mid, f"{label} test {f}")
            prev = mid
        state = solver.step(guess, prev, load, f"{label} test {f}")
        history.append((load, state))
        out.append(state)
        prev = load
        if progress is not None:
            progress(f, len(loads))
    return out


# --- observation -----------------------------------------------------------------------

def observe(points, plane, miss, sigma, rng):
    """2D in-plane coordinates (T, M, 2) of world points (T, M, 3) with noise; NaN where missed."""
    origin, axes = plane
    obs = np.einsum("tmk,ak->tma", points - origin, axes)
    obs = obs + sigma * rng.standard_normal(obs.shape)
    obs[miss] = np.nan
    return obs


def seen_poses(t: np.ndarray, fixed: bool, axes, sigma, rng) -> np.ndarray:
    """(T, 4, 4) clip poses as the camera sees them: translation + in-plane noise (fixed: exact)."""
    T = len(t)
    poses = np.broadcast_to(np.eye(4), (T, 4, 4)).copy()
    noise = rng.standard_normal((T, 2)) @ axes
    poses[:, :3, 3] = t + (0.0 if fixed else sigma) * noise
    return poses


def _progress(name):
    def report(f, n):
        print(f"rig.virtual {name}: test {f + 1}/{n}", file=sys.stderr, flush=True)
    return report


def capture(spec: dict, out_dir, progress=True) -> Bundle:
    """Simulate one Wang-protocol experiment (type biaxial or drape, `bias_deg`) in the world
    spec["world"] and write its bundle (and plot.png) to out_dir."""
    from . import apply_effects, streams           # the package imports this module lazily

    world, exp = spec["world"], dict(spec["experiment"])
    name, kind = exp["name"], exp.get("type")
    if kind not in TYPES:
        raise ValueError(f"experiment.type: {kind!r} is not a Wang-protocol type ({', '.join(TYPES)})")
    bias_deg = float(exp.get("bias_deg", 0.0))
    if not -90.0 <= bias_deg <= 180.0:
        raise ValueError(f"experiment.bias_deg: {bias_deg!r} outside [-90, 180] degrees")
    bias = np.deg2rad(bias_deg)
    P = parameters(world)
    material = load_truth(world["truth"])
    seed = world.get("seed", 0)
    rng_mesh, rng_geo, rng_clip, rng_cord, rng_miss = streams(seed, name)
    if kind == "biaxial":
        uv, tris = jittered_mesh(int(P["divisions"]), rng_mesh, size=SAMPLE)
    else:
        nu = int(P["drape_divisions"])
        lines = drape_lines(np.asarray(P["overhangs_mm"], float) * 1e-3)
        uv, tris = jittered_rect(nu, max(2, int(round(nu * STRIP[1] / STRIP[0]))), STRIP, rng_mesh, lines)
    mesh = WorldMesh(material_uv(uv, bias), tris, material.density)
    material, noise_cfg = apply_effects(world.get("effects"), material, dict(world.get("noise", {})), mesh, seed)
    noise = {k: float(noise_cfg.get(k, 0.0)) for k in ("position_m", "force_rel", "force_offset_N")}
    t0 = time.perf_counter()
    report = _progress(name) if progress else None
    if kind == "biaxial":
        scene, edges = biaxial_scene(uv, mesh, material, P)
        order = test_order(list(P["bottom_g"]), list(P["side_g"]))
        nominal, true = weight_tensions(order, edges, P, noise, rng_cord)
        C = len(scene.clips)
        loads = [Load(true[f], np.zeros((C, 3)), 1.0, FRAME_DT * f) for f in range(len(order))]
        labels = [f"bottom_{b:g}g_side_{s:g}g" for b, s in order]
        names, mk_uv = marker_grid(P)
        plane = (np.zeros(3), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
        supports = []
    else:
        scene = drape_scene(uv, mesh, material)
        over = np.asarray(P["overhangs_mm"], float) * 1e-3
        loads = []
        for f, o in enumerate(over):
            d = np.zeros((1, 3))
            d[0, 0] = o
            loads.append(Load(np.zeros(0), d, 1.0, FRAME_DT * f))
        labels = [f"overhang_{o:g}mm" for o in P["overhangs_mm"]]
        u = np.arange(PUSHER_DEPTH + EDGE_POINT_SPACING, STRIP[0] + 1e-9, EDGE_POINT_SPACING)
        mk_uv = np.column_stack([u, np.zeros_like(u)])
        names = [f"e{k:02d}" for k in range(len(u))]
        plane = (np.array([0.0, -STRIP[1] / 2, 0.0]), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
        supports, edges, nominal = [dict(TABLE)], [], np.zeros((len(loads), 0))
    states = solve_tests(scene, loads, int(P["substeps"]), f"rig.virtual {name}", report)
    if progress:
        print(f"rig.virtual {name}: {len(states)} tests, {scene.mesh.n} world vertices, "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    x = np.stack([s.x for s in states])                      # (T, V, 3)
    tc = np.stack([s.t for s in states])                     # (T, C, 3)
    T = len(states)
    tri, w = locate(uv, tris, mk_uv)
    pts = np.einsum("mk,tmkd->tmd", w, x[:, tris[tri]])
    hidden = np.zeros(len(mk_uv), bool)
    if kind == "biaxial":
        for u, v, _ in clip_centres(P).values():
            hidden |= np.linalg.norm(mk_uv - (u, v), axis=1) <= CLIP_HIDES
    miss = (rng_miss.uniform(size=(T, len(mk_uv))) < P["miss_rate"]) | hidden[None]
    observed = observe(pts, plane, miss, noise["position_m"], rng_geo)

    clips = [Clip(c.name, c.vertices.astype(np.int64),
                  seen_poses(tc[:, i], c.fixed, plane[1], noise["position_m"], rng_clip), c.shape, c.mass)
             for i, c in enumerate(scene.clips)]
    cords = []
    for i, cord in enumerate(scene.cords):
        k = cord.clip
        seen = scene.clip_anchor(k) + np.array([p[:3, 3] for p in clips[k].poses])
        d = cord.pulley - seen
        if edges[i] == "bottom":
            d = np.broadcast_to(np.array([0.0, 0.0, -1.0]), d.shape).copy()   # a hanging weight
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        cords.append(Cord(cord.name, scene.clips[k].name, nominal[:, i].copy(), d))

    experiment = {**exp, "bias_deg": bias_deg, "protocol": "wang2011"}
    meta = {"source": "rig.virtual", "protocol": "wang2011 (notes sec. 3.5)",
            "world_vertices": int(scene.mesh.n)}
    if kind == "biaxial":
        meta.update(bottom_g=[b for b, _ in order], side_g=[s for _, s in order],
                    weights="cord tension_N = nominal m g / clips on that edge; bottom cords hang "
                            "straight down, side cords run to pulleys beside the board")
    else:
        meta.update(overhang_m=[float(o) for o in over])
    bundle = Bundle(
        specimen={"name": spec["name"], "kind": spec.get("kind", "cloth"), "warp_angle_rad": float(bias),
                  "areal_density_kg_m2": material.density, "thickness_m": THICKNESS_M},
        experiment=experiment, rest_uv=uv, rest_xyz=scene.X, triangles=tris,
        time_s=FRAME_DT * np.arange(T), gravity=GRAVITY.copy(), noise=noise, clips=clips, cords=cords,
        supports=[Support(**s) for s in supports],
        markers=Markers(mk_uv, observed, names, plane[0].copy(), plane[1].copy()),
        frame_labels=labels, meta=meta)
    write_bundle(out_dir, bundle)
    plot(bundle, f"{out_dir}/plot.png")
    return bundle


# --- the plot a person looks at --------------------------------------------------------

def plot(bundle: Bundle, path) -> None:
    """biaxial: the sample at rest and under the heaviest weights with its clips, cords and
    markers, and the bottom-edge drop per test; drape: the side-view curves over the table."""
    from ddsim.plots import plt, save

    mk = bundle.markers
    obs = mk.observed * 1e3
    exp = bundle.experiment
    title = f"{bundle.specimen['name']} {exp['name']}: {exp['type']} at bias {exp['bias_deg']:g} deg"
    if exp["type"] == "drape":
        fig, ax = plt.subplots(figsize=(6.5, 4.0))
        for f, lab in enumerate(bundle.frame_labels):
            ax.plot(obs[f, :, 0], obs[f, :, 1], ".-", ms=3, lw=1, label=lab.replace("overhang_", ""))
        ax.fill_between([-STRIP[0] * 1e3, 0], [-8, -8], [0, 0], color="0.8", label="table")
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("z (mm)")
        ax.legend(fontsize=7, title="overhang", title_fontsize=7, loc="lower left")
        ax.set_title(title, fontsize=9)
        save(fig, path)
        return
    bottom = np.array(bundle.meta["bottom_g"])
    side = np.array(bundle.meta["side_g"])
    heavy = int(np.argmax(bottom * 1e3 + side))
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 5))
    rest = np.column_stack([mk.rest_uv[:, 0] - SAMPLE / 2, mk.rest_uv[:, 1] - SAMPLE]) * 1e3
    a0.plot(rest[:, 0], rest[:, 1], "o", color="0.75", ms=2, label="markers at rest")
    a0.plot(obs[heavy, :, 0], obs[heavy, :, 1], "o", color="C0", ms=2,
            label=f"observed, {bundle.frame_labels[heavy]}")
    a0.axhspan(-TOP_DEPTH * 1e3, 5, color="0.4", alpha=0.6, label="slats (fixed)")
    for c, cord in zip(bundle.clips[1:], bundle.cords):
        p = c.poses[heavy, :3, 3] + bundle.rest_xyz[c.vertices].mean(0)
        a0.plot(p[0] * 1e3, p[2] * 1e3, "s", color="C3", ms=4)
        d = cord.direction[heavy] * 40
        a0.annotate("", (p[0] * 1e3 + d[0], p[2] * 1e3 + d[2]), (p[0] * 1e3, p[2] * 1e3),
                    arrowprops={"arrowstyle": "->", "color": "C3", "lw": 0.8})
    a0.set_aspect("equal")
    a0.set_xlabel("x (mm)")
    a0.set_ylabel("z (mm)")
    a0.legend(fontsize=7, loc="upper right")
    a0.set_title(f"clips (red) and cords, {bottom[heavy]:g} g bottom, {side[heavy]:g} g each side", fontsize=8)
    low = mk.rest_uv[:, 1] <= mk.rest_uv[:, 1].min() + 1e-9
    rest_z = rest[low, 1]
    for s in np.unique(side):
        sel = np.flatnonzero(side == s)
        sel = sel[np.argsort(bottom[sel])]
        drop = [np.nanmean(rest_z - obs[f, low, 1]) for f in sel]
        a1.plot(bottom[sel], drop, "o-", ms=3, label=f"side {s:g} g")
    a1.set_xlabel("bottom weight (g)")
    a1.set_ylabel("mean drop of the lowest marker row (mm)")
    a1.legend(fontsize=7)
    a1.set_title("35 tests", fontsize=8)
    fig.suptitle(title, fontsize=9)
    save(fig, path)
