"""From a measurement bundle to what the fitter simulates: a scene on the fitting mesh,
per-frame boundary conditions, and the observations to compare against."""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np

from ddsim.cloth.mesh import ClothMesh, conforming_lines, grid_mesh, interpolation_matrix, jittered, locate, rigid_triangles
from ddsim.cloth.statics import ClipBC, FrameBC, PictureFrame, Scene, SupportPlane


@dataclass
class Experiment:
    name: str
    type: str
    role: str
    direction: str | None
    scene: Scene
    frames: list                       # FrameBC per frame
    S: object                          # sparse (P, V): fitting-mesh positions -> observed points
    obs: np.ndarray                    # (T, P, d) observed (NaN where missing)
    weight: np.ndarray                 # (T, P) confidence in [0, 1] (0 where missing)
    proj: tuple | None                 # (origin (3,), axes (2, 3)) for 2D markers
    time: np.ndarray
    labels: list
    cords: dict                        # clip index -> list of (tension (T,), direction (T, 3))
    noise: dict
    frame_ids: np.ndarray = field(default=None)
    # A sample held by one static clip and pulled by forces (no supports) is translation
    # invariant: an error in the measured clip position only translates it. The fit estimates
    # that translation (`offset`) with the parameters instead of trusting the measured pose.
    translation_invariant: bool = False
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    @property
    def n_frames(self):
        return len(self.frames)

    def predict(self, x):
        """Observed quantity predicted from fitting-mesh positions x (V, 3)."""
        p = self.S @ x + self.offset
        if self.proj is not None:
            o, A = self.proj
            p = (p - o) @ A.T
        return p

    def predict_delta(self, dx):
        """Change of the observed quantity for a change dx (V, 3) of the fitting-mesh positions."""
        p = self.S @ dx
        return p if self.proj is None else p @ self.proj[1].T

    def residual(self, f, x):
        """Position residual (P, d) of frame f; zero where unobserved."""
        r = self.predict(x) - self.obs[f]
        return np.where(self.weight[f][:, None] > 0, r, 0.0)


# the test types of the Wang et al. 2011 protocol (notes sec. 3.5; rig/virtual/wang_protocol.py)
WANG_TYPES = ("biaxial", "drape")


def fitting_grid(exp_type, divisions: int, drape_divisions: int | None = None, conform_round: bool = False):
    """(divisions, conform_round) of an experiment's fitting grid, the same for every model family: a
    Wang-protocol test conforms to its small round clips (a 40 mm cell would move their loads), and
    its 200 mm drape strip takes `drape_divisions` (default 2 x divisions: the cell of a 100 mm
    Miguel sample at `divisions`)."""
    if exp_type == "drape":
        return int(drape_divisions or 2 * divisions), True
    return int(divisions), conform_round or exp_type in WANG_TYPES


def mesh_seed(seed: int, name: str, realization: int = 0) -> int:
    """The jitter seed of an experiment's fitting mesh: from the fit's seed, the experiment's name and
    the realization (0 the fit's own mesh; others, the posterior's draws of the mesh)."""
    return (int(seed) * 1_000_003 + zlib.crc32(name.encode()) + 7919 * int(realization)) % 2 ** 32


def fitting_mesh(bundle, divisions: int, conform_round: bool = False, jitter_seed: int | None = None) -> ClothMesh:
    """A grid over the bounding box of the bundle's rest mesh, `divisions` on the longer side, with
    grid lines on the inner edges of the bar clips so that the clamped strip is the measured one, and
    (`conform_round`) through the centres of the round clips, so that a small clip's load acts at its
    measured place and not at the nearest vertex of a coarse grid (up to half a cell away). With
    `jitter_seed` the grid's vertices are jittered off those lines and re-triangulated
    (ddsim.cloth.mesh.jittered), the required lines kept straight."""
    lo, hi = bundle.rest_uv.min(0), bundle.rest_uv.max(0)
    size = hi - lo
    n = np.maximum(2, np.round(divisions * size / size.max()).astype(int))
    req = ([], [])
    for c in bundle.clips:
        if c.shape != "bar":
            continue
        uv = bundle.rest_uv[c.vertices]
        ext = np.ptp(uv, axis=0)
        a = int(np.argmin(ext / size))            # the clip's depth direction (across its edge)
        req[a].append(_clip_edge(bundle, c, a, uv[:, a].mean() < 0.5 * (lo[a] + hi[a])))
    if conform_round:
        ctr = np.array([bundle.rest_uv[c.vertices].mean(0) for c in bundle.clips if c.shape == "round"]).reshape(-1, 2)
        for k in (0, 1):
            # clips in a row (a jittered world mesh puts their centres a little apart) share one line
            h = size[k] / n[k]
            req[k].extend(_merged(ctr[:, k], 0.25 * h))
    edges = edge_lines(bundle)
    for k in (0, 1):
        # a static clip's noisy poses put its edge line a little apart in every frame: one line
        req[k].extend(_merged([x for a, x in edges if a == k], 0.25 * size[k] / n[k]))
    even = bundle.experiment.get("type") == "bend"       # hinges are what a bend test fits
    lines = [conforming_lines(lo[k], hi[k], int(n[k]), req[k], even) for k in (0, 1)]
    grid = grid_mesh(0, 0, 0, 0, us=lines[0], vs=lines[1])
    if jitter_seed is None:
        return grid
    return jittered(grid, np.random.default_rng(int(jitter_seed)), fixed=req)


def _merged(x, tol):
    """The coordinates x with runs closer than tol replaced by their mean, sorted."""
    x = np.sort(np.asarray(x, float))
    return [float(g.mean()) for g in np.split(x, np.flatnonzero(np.diff(x) > tol) + 1)] if x.size else []


def edge_lines(bundle):
    """(axis, coordinate) of the material lines that lie on a support's edge in some frame (a bend
    test pushes the sample over a table edge): the sample bends over the edge, and a grid that has
    no vertex row there supports it on the row nearest the edge instead, up to half a cell away
    (measured: 1-5 mm of drape error at 10-14 divisions against a rigid table). The sample is
    taken as carried rigidly by its moving bar clips (their measured translations)."""
    out = []
    X, uv = np.asarray(bundle.rest_xyz, float), np.asarray(bundle.rest_uv, float)
    A = np.column_stack([uv, np.ones(len(uv))])
    for s in bundle.supports:
        if s.edge_point is None:
            continue
        side = (X - np.asarray(s.edge_point, float)) @ np.asarray(s.edge_normal, float)
        coef, *_ = np.linalg.lstsq(A, side, rcond=None)
        a = int(np.argmax(np.abs(coef[:2])))
        if abs(coef[a]) < 0.99 * np.linalg.norm(coef[:2]):
            continue                           # the edge is not along a grid axis: no single line
        for c in bundle.clips:
            t = np.asarray(c.poses, float)[:, :3, 3]
            if c.shape != "bar" or np.ptp(t, axis=0).max() <= 0.0:
                continue
            shift = t @ np.asarray(s.edge_normal, float)
            out.extend((a, float(x)) for x in -(coef[2] + shift) / coef[a])
    return out


def _clip_edge(bundle, clip, a, near):
    """Inner edge of a bar clip along axis a. On a mesh whose clamped edge is jagged (part of a second
    row held), the deepest held vertex clamps too much (stiffness about 3% low at 16 world divisions)
    and the mean of the held vertices bordering free ones too little (3% high)."""
    held = np.zeros(len(bundle.rest_uv), bool)
    held[clip.vertices] = True
    tri = bundle.triangles
    mixed = tri[held[tri].any(1) & ~held[tri].all(1)]
    border = np.unique(mixed[held[mixed]])
    inside = bundle.rest_uv[clip.vertices, a]
    deepest = inside.max() if near else inside.min()
    if border.size == 0:
        return deepest
    # the held material ends between the mean border and the deepest held vertex (at a straight
    # edge both coincide); measured on jittered meshes, their midpoint gives the free length
    return float(0.5 * (bundle.rest_uv[border, a].mean() + deepest))


def _clip_vertices(mesh, bundle, clip, spacing, conformed=False):
    """Fitting-mesh vertices inside the clamped region of a bundle clip."""
    uv = bundle.rest_uv[clip.vertices]
    if clip.shape == "round":
        tol = 1e-3 * spacing if conformed else 0.5 * spacing   # conformed: a vertex sits at the centre
        c = uv.mean(0)
        r = np.linalg.norm(uv - c, axis=1).max() + tol
        inside = np.linalg.norm(mesh.uv - c, axis=1) <= r
    else:
        tol = 1e-3 * spacing          # the grid has lines on the clip's edges
        lo, hi = uv.min(0) - tol, uv.max(0) + tol
        a = int(np.argmin(np.ptp(uv, axis=0) / np.ptp(bundle.rest_uv, axis=0)))
        near = uv[:, a].mean() < bundle.rest_uv[:, a].mean()
        edge = _clip_edge(bundle, clip, a, near)
        if near:
            hi[a] = edge + tol
        else:
            lo[a] = edge - tol
        inside = np.all((mesh.uv >= lo) & (mesh.uv <= hi), axis=1)
    ids = np.flatnonzero(inside)
    if ids.size == 0:
        ids = np.array([np.argmin(np.linalg.norm(mesh.uv - uv.mean(0), axis=1))])
    return ids


def frame_spec(bundle):
    """(bar clip indices in pin order, pins (4, 3), loaded clip index) of a picture-frame bundle
    (`experiment.frame`, docs/formats.md), or None; errors name the field."""
    spec = bundle.experiment.get("frame")
    if spec is None:
        return None
    where = f"bundle {bundle.experiment.get('name')!r}: experiment.frame"
    names = [c.name for c in bundle.clips]
    if not isinstance(spec, dict) or set(spec) != {"bars", "pins_m"}:
        raise ValueError(f"{where}: expected {{bars, pins_m}}, found {spec!r}")
    bars = spec["bars"]
    if not isinstance(bars, list) or len(bars) != 4 or len(set(bars)) != 4 or not all(b in names for b in bars):
        raise ValueError(f"{where}.bars: expected 4 distinct clip names out of {names}, found {bars!r}")
    try:
        pins = np.asarray(spec["pins_m"], dtype=float)
    except (TypeError, ValueError):
        pins = np.zeros(0)
    if pins.shape != (4, 3) or not np.all(np.isfinite(pins)):
        raise ValueError(f"{where}.pins_m: expected 4 points of 3 coordinates (m), found {spec['pins_m']!r}")
    pulled = {c.clip for c in bundle.cords}
    idx = [names.index(b) for b in bars]
    if len(pulled) != 1 or names.index(next(iter(pulled))) not in idx[1:3]:
        raise ValueError(f"{where}: the cords must all pull one bar ending at pin 2 ({bars[1]} or {bars[2]}), "
                         f"found {sorted(pulled)}")
    try:
        PictureFrame(idx, pins, names.index(next(iter(pulled))))
    except ValueError as err:
        raise ValueError(f"{where}.pins_m: {err}") from None
    return idx, pins, names.index(next(iter(pulled)))


def _frame_bar_vertices(mesh, rest_xyz, pins, i, spacing):
    """Fitting-mesh vertices on the clamp line of frame bar i: the segment from pin i (included)
    to pin i+1 (excluded), in the rest placement."""
    a, b = pins[i], pins[(i + 1) % 4]
    d = b - a
    t = (rest_xyz - a) @ d / (d @ d)
    off = np.linalg.norm(rest_xyz - a - t[:, None] * d, axis=1)
    tol = 1e-3 * spacing
    return np.flatnonzero((off <= tol) & (t * np.linalg.norm(d) >= -tol) & ((1 - t) * np.linalg.norm(d) > tol))


def static_pose(poses, position_noise):
    """A clip that is held still is measured with noise in every frame: pinning the sample to each
    noisy pose biases the fit (a per-frame error in a boundary condition is not averaged out by the
    least-squares fit). When the measured translations scatter no more than the noise allows, the clip
    is static and its mean pose (noise reduced by sqrt(T)) is used in every frame."""
    t = poses[:, :3, 3]
    rot_spread = np.abs(poses[:, :3, :3] - poses[0, :3, :3]).max()
    if position_noise <= 0 or rot_spread > 1e-3 or np.ptp(t, axis=0).max() > 8 * position_noise:
        return poses
    mean = poses[0].copy()
    mean[:3, 3] = t.mean(0)
    return np.repeat(mean[None], len(poses), axis=0)


def build_experiment(bundle, model_factory, divisions: int, frame_step: int = 1,
                     conform_round: bool = False, jitter_seed: int | None = None) -> Experiment:
    """Map a bundle onto a fitting mesh (`jitter_seed`: jittered, see fitting_mesh);
    model_factory(mesh, warp_angle) builds the cloth model."""
    mesh = fitting_mesh(bundle, divisions, conform_round, jitter_seed)
    spacing = float(np.max(np.ptp(mesh.uv, axis=0)) / (max(mesh.shape) - 1))
    bmesh = ClothMesh(bundle.rest_uv, bundle.triangles)
    tri, w = locate(bmesh, mesh.uv)
    rest_xyz = np.einsum("pk,pkd->pd", w, bundle.rest_xyz[bundle.triangles[tri]])
    mass = bundle.specimen["areal_density_kg_m2"] * mesh.vertex_areas()

    driven_names = {c.clip for c in bundle.cords}
    fspec = frame_spec(bundle)
    on_bar = {}
    if fspec is not None:             # a frame's clamp lines run through its pins
        for i, k in enumerate(fspec[0]):
            on_bar[k] = _frame_bar_vertices(mesh, rest_xyz, fspec[1], i, spacing)
    clips, taken = [], np.zeros(mesh.n_vertices, bool)
    for k, c in enumerate(bundle.clips):
        ids = _clip_vertices(mesh, bundle, c, spacing, conform_round)
        if k in on_bar:               # its clamp line, and the strip it holds, but not another bar's line
            others = np.concatenate([v for j, v in on_bar.items() if j != k])
            ids = np.setdiff1d(np.union1d(on_bar[k], ids), others)
        ids = ids[~taken[ids]]
        taken[ids] = True
        clips.append(ClipBC(ids, c.name in driven_names, float(c.mass_kg)))
    supports = [SupportPlane(np.asarray(s.point, float), np.asarray(s.normal, float),
                             None if s.edge_point is None else np.asarray(s.edge_point, float),
                             None if s.edge_normal is None else np.asarray(s.edge_normal, float))
                for s in bundle.supports]
    # a clip's held triangles are rigid: the hinges on its edge are built-in ends (hinge_dual_areas)
    mesh.rigid = rigid_triangles(mesh.triangles, [c.vertices for c in clips])
    model = model_factory(mesh, float(bundle.specimen.get("warp_angle_rad", 0.0)))
    frame = None if fspec is None else PictureFrame(fspec[0], fspec[1], fspec[2])
    for k in (fspec[0] if fspec else []):
        if len(clips[k].vertices) < 2:
            raise ValueError(f"bundle {bundle.experiment.get('name')!r}: experiment.frame: bar "
                             f"{bundle.clips[k].name!r} holds {len(clips[k].vertices)} fitting-mesh vertices "
                             f"(pins_m off the sample's edge?)")
    scene = Scene(model, rest_xyz, mass, clips, supports, frame)

    T = bundle.n_frames
    fids = np.arange(0, T, max(1, frame_step))
    if fids[-1] != T - 1:
        fids = np.append(fids, T - 1)
    names = [c.name for c in bundle.clips]
    cords = {}
    for cord in bundle.cords:
        cords.setdefault(names.index(cord.clip), []).append((cord.tension_N[fids], cord.direction[fids]))
    poses = [static_pose(c.poses, bundle.noise.get("position_m", 0.0)) if k in scene.dirichlet else c.poses
             for k, c in enumerate(bundle.clips)]
    frames = []
    for n, f in enumerate(fids):
        forces = [sum(t[n] * d[n] for t, d in cords.get(k, [])) if k in cords else np.zeros(3)
                  for k in range(len(clips))]
        frames.append(FrameBC([p[f] for p in poses], forces, np.asarray(bundle.gravity, float)))

    if bundle.tracked is not None:
        pts, obs = bundle.rest_uv, bundle.tracked.positions[fids]
        wt = np.where(np.isfinite(obs).all(-1), bundle.tracked.confidence[fids], 0.0)
        proj = None
    else:
        mk = bundle.markers
        pts, obs = mk.rest_uv, mk.observed[fids]
        wt = np.isfinite(obs).all(-1).astype(float)
        proj = None if obs.shape[-1] == 3 else (np.asarray(mk.plane_origin), np.asarray(mk.plane_axes))
    obs = np.where(wt[..., None] > 0, obs, np.nan)
    S = interpolation_matrix(mesh, pts)
    exp = bundle.experiment
    labels = [bundle.frame_labels[f] for f in fids] if bundle.frame_labels else [""] * len(fids)
    fixed = scene.dirichlet
    invariant = (len(fixed) == 1 and not supports and proj is None
                 and all(np.array_equal(p[0], p[-1]) for k, p in enumerate(poses) if k in fixed))
    return Experiment(exp["name"], exp.get("type", ""), exp.get("role", "fit"), exp.get("direction"),
                      scene, frames, S, obs, wt, proj, bundle.time_s[fids], labels, cords,
                      dict(bundle.noise), fids, invariant)


def initial_positions(exp: Experiment, f: int, previous=None, previous_bc=None):
    """Starting guess for frame f: the previous frame's solution (or the rest placement) moved
    rigidly with the first fixed clip, so that a clip pushed along (bending) carries the sample."""
    sc = exp.scene
    x = sc.rest_xyz.copy() if previous is None else previous.copy()
    ref = previous_bc.poses if previous_bc is not None else [np.eye(4)] * len(sc.clips)
    for k in sc.dirichlet[:1]:
        M = np.asarray(exp.frames[f].poses[k]) @ np.linalg.inv(np.asarray(ref[k]))
        x = x @ M[:3, :3].T + M[:3, 3]
    return x
