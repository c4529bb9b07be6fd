"""rig.virtual.tissue: the virtual soft-tissue rig of Bickel et al. 2009 (notes sec. 3.4, ch. 4).

    capture(spec, out_dir)      poke a virtual solid specimen with a disc probe at one site to a
                                few depths and write the measurement bundle the real rig would
                                produce (markers in 3D, probe pose from its shaft markers, force
                                from a force-sensing resistor through its calibration table)
    truth_field(world, points)  the truth's small-strain Young's modulus at points and the
                                inclusion's stiffness ratio (for tests only: the fitter never sees it)

spec = {"name", "kind": "solid", "world": {shape, truth, elements, seed, plate, markers, noise,
        probe, effects}, "experiment": {"name", "type": "probe", "role", "probe_diameter_m",
        "site_m", "depths_m", "tilt_rad"?}}. The world's mesh, material and inclusion never reach
the bundle; it holds the rest surface, the markers, the probe and the support.
"""
from __future__ import annotations

import sys
import time
import zlib

import numpy as np

from ddsim.io import write_bundle
from ddsim.io.bundle import Bundle, Clip, Markers, Probe, Support

from . import sensors
from .mesh import FACE, PILLOW, SolidMesh, face_thickness, locate_above, specimen_mesh, vertex_normals
from .world import Probe as DiscProbe
from .world import Scene, SurfaceSamples, inclusion_factor, load_truth

GRAVITY = np.array([0.0, 0.0, -9.81])
NOISE = {"position_m": 3e-4, "force_rel": 0.02, "force_offset_N": 0.01, "reading_counts": 2.0,
         "miss_rate": 0.03, "tilt_rad": 0.02}
PROBE = {"rim_m": 1e-3, "max_step_m": 1e-3, "hover_m": 5e-3}
MARKER_SPACING_M = 0.008          # minimum distance between surface markers
PEN_TOL_M = 5e-6                  # contact converged: the disc penetrates the surface less than this
CONTACT_SPACING = 1 / 2          # contact quadrature points at most this fraction of the disc radius apart
CONTACT_K = 1e4                  # contact stiffness, E / h per metre of penetration (augmented Lagrangian)
CONTACT_SMOOTH = 0.02            # contact pressures below this fraction of E are smoothed (C2 penalty)
AL_ITER = 4                       # augmented Lagrangian updates per sub-step, at most
OCCLUSION_MARGIN_M = 0.002        # markers this close outside the disc are hidden by the probe
SPECIMEN_STREAM = 0x7155          # the specimen's own streams (mesh, markers, calibration): not per experiment


def log(msg):
    print(f"rig.virtual.tissue {msg}", file=sys.stderr, flush=True)


def specimen_streams(seed: int, n: int = 3):
    """mesh jitter, marker placement, sensor calibration: shared by all pokes of a specimen."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence([int(seed), SPECIMEN_STREAM]).spawn(n)]


def experiment_streams(seed: int, name: str, n: int = 4):
    """hand tilt, surface markers, shaft markers, force sensor: one set per poke."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode("utf-8"))])
    return [np.random.default_rng(s) for s in ss.spawn(n)]


def world_noise(world: dict) -> dict:
    return {**NOISE, **{k: float(v) for k, v in (world.get("noise") or {}).items()}}


def apply_effects(world: dict, truth: dict) -> dict:
    """The truth with world.effects applied (docs/diagnose.md, "Solid specimens"): `heterogeneity`
    puts a stiff ellipsoidal inclusion of stiffness factor 1 + magnitude (its centre drawn from
    the effect's `seed`, default the world's, inside the specimen's top half, or given), and
    `strain_stiffening` sets the stiffening alpha = magnitude. Only on a truth without that
    effect already (e.g. preset homogeneous_foam): a hidden effect must be the only one of its kind."""
    from rig.virtual.effects import SOLID_EXTRA, SOLID_RANGES, EffectError
    effects = world.get("effects") or []
    if not isinstance(effects, list):
        raise EffectError(f"world.effects: expected a list of {{cause, magnitude}} objects, found {effects!r}")
    if not effects:
        return truth
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in truth.items()}
    seen = set()
    for i, eff in enumerate(effects):
        at = f"world.effects[{i}]"
        if not isinstance(eff, dict) or "cause" not in eff:
            raise EffectError(f"{at}: expected {{cause, magnitude, ...}}, found {eff!r}")
        cause = eff["cause"]
        if cause not in SOLID_RANGES:
            raise EffectError(f"{at}.cause: {cause!r} is not a solid effect ({', '.join(SOLID_RANGES)})")
        if cause in seen:
            raise EffectError(f"{at}.cause: {cause} is given twice")
        seen.add(cause)
        unknown = sorted(set(eff) - {"cause", "magnitude", *SOLID_EXTRA[cause]})
        if unknown:
            raise EffectError(f"{at}.{unknown[0]}: unknown key for cause {cause} "
                              f"(known: magnitude, {', '.join(SOLID_EXTRA[cause])})")
        e = {**SOLID_EXTRA[cause], **eff}
        m = float(e.get("magnitude", SOLID_RANGES[cause][2]))
        if not np.isfinite(m) or m < 0:
            raise EffectError(f"{at}.magnitude: {m!r} out of bounds (must be >= 0)")
        if cause == "strain_stiffening":
            if float((truth.get("stiffening") or {}).get("alpha", 0.0)) != 0.0:
                raise EffectError(f"{at}: the truth already stiffens (world.truth stiffening.alpha != 0); "
                                  "use preset homogeneous_foam")
            out["stiffening"] = {"alpha": m, "beta": float(e["beta"])}
        else:
            inc = truth.get("inclusion")
            if inc and float(inc.get("stiffness_ratio", 1.0)) != 1.0:
                raise EffectError(f"{at}: the truth already has an inclusion (world.truth inclusion); "
                                  "use preset homogeneous_foam")
            radii = np.asarray(e["radii_m"], float)
            if radii.shape != (3,) or np.any(radii <= 0):
                raise EffectError(f"{at}.radii_m: expected three radii > 0 (m), found {e['radii_m']!r}")
            center = e["center_m"]
            if center is None:
                center = inclusion_centre(world, radii, int(world.get("seed", 0) if e["seed"] is None else e["seed"]))
            center = np.asarray(center, float)
            if center.shape != (3,):
                raise EffectError(f"{at}.center_m: expected [x, y, z] (m), found {e['center_m']!r}")
            out["inclusion"] = {"center_m": center.tolist(), "radii_m": radii.tolist(),
                                "stiffness_ratio": 1.0 + m, "width_rel": float(e["width_rel"])}
    return out


def inclusion_centre(world: dict, radii, seed: int) -> list:
    """A seeded inclusion centre in the pillow's top half: x, y within +-30 mm of the middle
    (under the pokes), z between mid-height and the surface less 4 mm and the z radius (the face
    needs center_m given: its layer has no simple top half)."""
    from rig.virtual.effects import EffectError
    from .mesh import pillow_height
    if world.get("shape", "pillow") != "pillow":
        raise EffectError("world.effects: heterogeneity on shape face needs center_m")
    u = np.random.default_rng([int(seed), zlib.crc32(b"solid-heterogeneity")]).uniform(0.0, 1.0, 3)
    xy = (u[:2] - 0.5) * 0.06
    lo = 0.5 * PILLOW["H"]
    top = float(pillow_height(xy[0], xy[1])) - 0.004 - float(radii[2])
    return [float(xy[0]), float(xy[1]), float(lo + u[2] * max(top - lo, 0.0))]


def true_truth(world: dict) -> dict:
    """The world's truth parameters with its effects applied (what the world simulates)."""
    shape = world.get("shape", "pillow")
    return apply_effects(world, load_truth(world.get("truth"), shape))


def build_world(world: dict):
    """(mesh, truth, support, rng_markers, rng_calibration) of a solid world block."""
    shape = world.get("shape", "pillow")
    truth = true_truth(world)
    rng_mesh, rng_markers, rng_cal = specimen_streams(world.get("seed", 0))
    mesh = specimen_mesh(shape, int(world.get("elements", 12000)), rng_mesh)
    support = world.get("plate", "contact") if shape == "pillow" else "glued"
    return mesh, truth, support, rng_markers, rng_cal


def contact_samples(mesh: SolidMesh, faces: np.ndarray, radius: float) -> int:
    """m (m^2 quadrature points per triangle) so the points are CONTACT_SPACING of the radius apart
    (the disc must meet several of them), at least 2, at most 8."""
    x = mesh.X[faces]
    edge = np.linalg.norm(x[:, 1] - x[:, 0], axis=1).mean()
    return int(np.clip(np.ceil(edge / (CONTACT_SPACING * radius)), 2, 8))


def tolerance(mesh: SolidMesh, truth: dict) -> float:
    """Equilibrium tolerance (max nodal force residual, N): 1e-7 of an element's force scale E h^2."""
    h = np.cbrt(6 * mesh.volume.mean())
    return 1e-7 * float(truth["youngs_modulus_Pa"]) * h * h


def place_markers(mesh: SolidMesh, x: np.ndarray, count: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """(face index (M,), barycentric (M, 3)) of `count` markers on the visible surface (not the
    plate or skull side), area-weighted, at least MARKER_SPACING_M apart (seeded)."""
    visible = np.flatnonzero(mesh.face_kind != "bottom")
    f = mesh.faces[visible]
    area = 0.5 * np.linalg.norm(np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]]), axis=1)
    faces, barys, pts = [], [], []
    for _ in range(200 * max(count, 1)):
        if len(faces) == count:
            break
        k = rng.choice(len(visible), p=area / area.sum())
        r1, r2 = rng.random(2)
        b = np.array([1 - np.sqrt(r1), np.sqrt(r1) * (1 - r2), np.sqrt(r1) * r2])
        p = b @ x[f[k]]
        if pts and np.min(np.linalg.norm(np.array(pts) - p, axis=1)) < MARKER_SPACING_M:
            continue
        faces.append(visible[k])
        barys.append(b)
        pts.append(p)
    if len(faces) < count:
        raise ValueError(f"world.markers: cannot place {count} markers {MARKER_SPACING_M * 1e3:g} mm apart")
    return np.array(faces), np.array(barys)


def probe_axis(normal: np.ndarray, tilt: float, rng) -> np.ndarray:
    """-normal turned by `tilt` about a random axis perpendicular to it (the hand's)."""
    n = -normal / np.linalg.norm(normal)
    r = rng.standard_normal(3)
    t = np.cross(n, r)
    t /= np.linalg.norm(t)
    out = np.cos(tilt) * n + np.sin(tilt) * np.cross(t, n)
    return out / np.linalg.norm(out)


class WorldError(RuntimeError):
    """A poke the world could not bring to equilibrium."""


def _predict(scene: Scene, x, x_prev, nodes):
    """Start of a sub-step: the last (equal) increment's motion again, then the surface nodes
    under the disc that would be behind its face carried forward onto it along the axis (never
    sideways: that would wrap them round the rim); held dofs stay put."""
    probe = scene.probe
    y = 2 * x - x_prev if x_prev is not None else x.copy()
    rel = y[nodes] - probe.tip
    h = rel @ probe.axis
    r = np.linalg.norm(rel - h[:, None] * probe.axis, axis=1)
    behind = (h < 0) & (r < probe.radius)
    y[nodes[behind]] -= h[behind, None] * probe.axis
    flat, held = y.ravel(), np.ones(y.size, bool)
    held[scene.free] = False
    flat[held] = x.ravel()[held]
    return flat.reshape(x.shape)


def _advance(scene: Scene, x, x_prev, tip_from, tip_to, tol, label, nodes, depth=0):
    """Equilibrium with the disc moved from tip_from to tip_to; a sub-step that does not converge
    is split in two (incremental loading), up to 4 times."""
    probe = scene.probe
    probe.tip = tip_to
    y, info = scene.solve(_predict(scene, x, x_prev, nodes), tol, label=label)
    if info.converged:
        return y, info
    if depth >= 4:
        raise WorldError(f"{label}: no equilibrium (residual {info.grad_norm:.3g} N after {info.iterations} "
                         "Newton iterations, four times halved)")
    mid = 0.5 * (tip_from + tip_to)
    y, i1 = _advance(scene, x, None, tip_from, mid, tol, label, nodes, depth + 1)
    y, i2 = _advance(scene, y, None, mid, tip_to, tol, label, nodes, depth + 1)
    i2.iterations += i1.iterations + info.iterations
    return y, i2


def _multiplier_update(scene: Scene, x, tol, label, damping=(1.0, 0.5, 0.25)):
    """One augmented Lagrangian update of the disc's pressures and the equilibrium under it. When
    Newton does not converge under the full update (the contact set chatters at the rim), the
    update is under-relaxed, lam_old + w (lam_new - lam_old) for w in `damping`, each from x; the
    next update goes on from there."""
    probe = scene.probe
    lam0 = probe.lam.copy()
    probe.update_multipliers(x)
    full = probe.lam.copy()
    for w in damping:
        probe.lam = lam0 + w * (full - lam0)
        y, info = scene.solve(x, tol, label=label)
        if info.converged:
            if w < 1.0:
                log(f"{label}: multiplier update under-relaxed to {w:g} to converge")
            return y, info
    raise WorldError(f"{label}: multiplier update did not converge, under-relaxed down to {damping[-1]:g} "
                     f"(residual {info.grad_norm:.3g} N)")


def poke(scene: Scene, rest: np.ndarray, tip0: np.ndarray, axis: np.ndarray, depths, tol: float,
         max_step: float, label: str, pen_tol: float = PEN_TOL_M):
    """States, true axial forces and penetrations at each depth beyond first contact
    (displacement control, sub-steps of at most max_step, each from the previous equilibrium;
    at each depth augmented Lagrangian updates until the disc penetrates the surface by less
    than pen_tol)."""
    probe = scene.probe
    probe.axis = axis
    x, x_prev, done, states, forces, pens = rest, None, 0.0, [], [], []
    nodes = np.unique(probe.s.faces)
    for d in depths:
        n_sub = max(1, int(np.ceil((d - done) / max_step - 1e-9)))
        its = 0
        for s in range(1, n_sub + 1):
            tip_from = tip0 + (done + (d - done) * (s - 1) / n_sub) * axis
            tip_to = tip0 + (done + (d - done) * s / n_sub) * axis
            y, info = _advance(scene, x, x_prev, tip_from, tip_to, tol, f"{label} depth {d * 1e3:.1f} mm", nodes)
            x_prev, x = (x if s < n_sub else None), y      # extrapolate only within equal sub-steps
            its += info.iterations
        for outer in range(AL_ITER):
            phi, _ = probe.gap(x)
            pen = float(max(0.0, -phi.min()))
            if pen < pen_tol:
                break
            x, info = _multiplier_update(scene, x, tol, f"{label} depth {d * 1e3:.1f} mm")
            its += info.iterations
        done = d
        _, _, _, axial = scene.energy(x, hessian=False)
        pens.append(pen)
        states.append(x)
        forces.append(axial)
        log(f"{label}: depth {d * 1e3:.1f} mm, force {axial:.3f} N, {its} Newton its, "
            f"residual {info.grad_norm:.2e} N, max penetration {pen * 1e6:.2f} um")
    return states, np.array(forces), np.array(pens)


def capture(spec: dict, out_dir, plot: bool = True) -> None:
    """Simulate the poke spec["experiment"] in the world spec["world"] and write its bundle to
    out_dir (frame 0: probe hovering, no load; frame k: disc pushed depths_m[k-1] past contact)."""
    world, exp = spec["world"], dict(spec["experiment"])
    name = exp["name"]
    noise = world_noise(world)
    probe_cfg = {**PROBE, **(world.get("probe") or {})}
    t0 = time.perf_counter()
    mesh, truth, support, rng_markers, rng_cal = build_world(world)
    rng_tilt, rng_obs, rng_shaft, rng_force = experiment_streams(world.get("seed", 0), name)
    log(f"{name}: world {mesh.shape}, {len(mesh.tets)} tetrahedra, {mesh.n} nodes, support {support}")
    tol = tolerance(mesh, truth)
    scene = Scene(mesh, truth, GRAVITY, support)
    rest, info = scene.solve(mesh.X.copy(), tol, label=f"{name} rest")
    if not info.converged:
        raise WorldError(f"{name}: rest state under gravity did not converge (residual {info.grad_norm:.3g} N)")
    log(f"{name}: rest state under gravity in {info.iterations} Newton its")

    radius = 0.5 * float(exp["probe_diameter_m"])
    skin = mesh.faces[mesh.face_kind != "bottom"]
    h = np.cbrt(6 * mesh.volume.mean())
    samples = SurfaceSamples(mesh.X, skin, m=contact_samples(mesh, skin, radius))
    k_contact = CONTACT_K * float(truth["youngs_modulus_Pa"]) / h
    scene.probe = DiscProbe(samples, radius, float(probe_cfg["rim_m"]), k_contact,
                            CONTACT_SMOOTH * float(truth["youngs_modulus_Pa"]))

    top = mesh.faces[mesh.face_kind == "top"]
    f, bary = locate_above(rest, top, exp["site_m"])
    site = bary @ rest[top[f]]
    normal = bary @ vertex_normals(rest, top)[top[f]]
    axis = probe_axis(normal, float(exp.get("tilt_rad", 0.0)) + noise["tilt_rad"] * rng_tilt.standard_normal(),
                      rng_tilt)
    pts = samples.points(rest)
    y = pts - site
    hh = y @ axis
    under = np.linalg.norm(y - hh[:, None] * axis, axis=1) < radius
    tip0 = site + min(0.0, float(hh[under].min()) if under.any() else 0.0) * axis

    depths = [float(d) for d in exp["depths_m"]]
    states, forces, pens = poke(scene, rest, tip0, axis, depths, tol, float(probe_cfg["max_step_m"]), name)
    x = np.stack([rest] + states)                                         # (T, N, 3)
    tips = np.stack([tip0 - float(probe_cfg["hover_m"]) * axis] + [tip0 + d * axis for d in depths])
    F_true = np.concatenate([[0.0], forces])
    T = len(x)

    # the specimen's markers and sensor calibration (the same for every poke of the specimen)
    mf, mb = place_markers(mesh, mesh.X, int(world.get("markers", 40)), rng_markers)
    table = sensors.calibration_run(noise["force_rel"], noise["reading_counts"], rng_cal)
    true_markers = np.einsum("mk,tmkd->tmd", mb, x[:, mesh.faces[mf]])
    y = true_markers[0] - tip0
    radial = np.linalg.norm(y - (y @ axis)[:, None] * axis, axis=1)
    occluded = np.broadcast_to(radial < radius + OCCLUSION_MARGIN_M, (T, len(mf)))
    observed = sensors.surface_markers(true_markers, occluded, noise["position_m"], noise["miss_rate"], rng_obs)
    shaft = sensors.shaft_markers(tips, np.broadcast_to(axis, tips.shape), noise["position_m"], rng_shaft)
    tip_obs, axis_obs = sensors.probe_pose(shaft)
    offset = noise["force_offset_N"] * rng_force.standard_normal()
    reading = sensors.read(F_true, noise["force_rel"], offset, noise["reading_counts"], rng_force)
    force = sensors.apply_calibration(reading, table)

    surf = np.unique(mesh.faces)
    renum = np.full(mesh.n, -1, np.int64)
    renum[surf] = np.arange(len(surf))
    clips, supports = [], []
    if support == "glued":
        skull = renum[mesh.surface_nodes("bottom")]
        clips.append(Clip("skull", skull, np.broadcast_to(np.eye(4), (T, 4, 4)).copy(), "surface", 0.0))
    else:
        supports.append(Support("plane", np.zeros(3), np.array([0.0, 0.0, 1.0]), mode=support))
    thickness = PILLOW["H"] if mesh.shape == "pillow" else float(face_thickness(
        *np.meshgrid(np.linspace(-FACE["W"] / 2, FACE["W"] / 2, 101), np.linspace(-FACE["Hy"] / 2, FACE["Hy"] / 2, 121))).max())
    bundle = Bundle(
        specimen={"name": spec["name"], "kind": "solid", "thickness_m": thickness,
                  "density_kg_m3": float(truth["density_kg_m3"]), "shape": mesh.shape},
        experiment=exp, rest_uv=None, rest_xyz=rest[surf], triangles=renum[mesh.faces],
        time_s=2.0 * np.arange(T), gravity=GRAVITY.copy(),
        noise={k: noise[k] for k in ("position_m", "force_rel", "force_offset_N")},
        clips=clips, supports=supports,
        markers=Markers(None, observed, [f"m{i:02d}" for i in range(len(mf))], rest_xyz=true_markers[0]),
        probes=[Probe("probe", radius, tip_obs, axis_obs, force, reading, table, shaft,
                      info={"reading_units": sensors.READING_UNITS,
                            "shaft_marker_offsets_m": list(sensors.SHAFT_OFFSETS_M)})],
        frame_labels=["rest"] + [f"depth_{d * 1e3:g}mm" for d in depths],
        meta={"source": "rig.virtual.tissue", "world_shape": mesh.shape, "world_elements": int(len(mesh.tets))},
    )
    write_bundle(out_dir, bundle)
    log(f"{name}: {T} frames, forces {np.round(F_true, 3).tolist()} N in {time.perf_counter() - t0:.1f} s")
    if plot:
        from .plot import capture_plot
        capture_plot(f"{out_dir}/capture.png", bundle, x[-1][surf])


def truth_field(world: dict, points) -> dict:
    """The truth at `points` (n, 3): small-strain Young's modulus (Pa) and Poisson ratio, and the
    inclusion's stiffness ratio. For tests only: nothing of it is in any bundle."""
    truth = true_truth(world)
    f = inclusion_factor(truth, np.atleast_2d(np.asarray(points, float)))
    inc = truth.get("inclusion") or {}
    return {"youngs_modulus_Pa": float(truth["youngs_modulus_Pa"]) * f,
            "poisson_ratio": float(truth["poisson_ratio"]),
            "stiffness_ratio": float(inc.get("stiffness_ratio", 1.0)),
            "inclusion": inc}
