"""rig.virtual: the virtual cloth rig, a simulated physical world that the pipeline measures.

    capture(spec, out_dir)     simulate one experiment on a virtual specimen and write the
                               measurement bundle the real rig would produce (ddsim.io)
    truth_curves(spec_world)   the truth's effective stiffness curves, probed on the world's
                               own material and mesh (for tests only: the fitter never sees it)

spec = {"name", "kind": "cloth", "world": {truth, divisions, seed, noise, protocol, effects,
        glitches}, "experiment": {"name", "type", "direction", "role", ...}}. The bundle never
carries the truth material, its parameters or the hidden effects (rig/virtual/effects.py).
"""
from __future__ import annotations

import sys
import time
import zlib

import numpy as np

from ddsim.io import write_bundle
from ddsim.io.bundle import Bundle, Clip, Cord, Support, Tracked

from . import effects as fx
from . import protocols, sensors
from .materials import load_truth
from .world import GRAVITY, WorldMesh, bending_per_area, curve_ratio, jittered_mesh, simulate

THICKNESS_M = 0.0005
NOISE_KEYS = ("position_m", "force_rel", "force_offset_N")
EFFECTS = fx.RANGES              # cause -> (lo, hi, default) of its magnitude


def streams(seed: int, name: str, n: int = 5) -> list[np.random.Generator]:
    """Independent generators seeded by (world.seed, a stable hash of the experiment name):
    mesh, tracked geometry, clip poses, load cells/cords, and one spare for effects."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode("utf-8"))])
    return [np.random.default_rng(s) for s in ss.spawn(n)]


def apply_effects(effects, material, noise, mesh=None, seed: int = 0):
    """The world's material with the hidden material effects of `effects` (world.effects; a
    heterogeneity patch needs the world mesh, without one it is left out), and the noise
    configuration (the sensor effects act in measure())."""
    return fx.wrap_material(material, fx.parse_effects(effects, seed), mesh), noise


def world_mesh(world: dict, material, name: str, rng=None, lines=()) -> WorldMesh:
    """The world's jittered mesh of experiment `name`; `lines`: straight lines it keeps (jittered_mesh)."""
    rng = rng if rng is not None else streams(world.get("seed", 0), name)[0]
    uv, tri = jittered_mesh(int(world.get("divisions", 24)), rng, lines=lines)
    return WorldMesh(uv, tri, material.density)


def _progress(name):
    def report(f, n):
        print(f"rig.virtual {name}: frame {f + 1}/{n}", file=sys.stderr, flush=True)
    return report


def capture(spec: dict, out_dir, progress=True) -> None:
    """Simulate spec["experiment"] in the world spec["world"] and write its measurement bundle
    to the folder out_dir (nothing is written if a frame fails to converge)."""
    if spec.get("kind") == "solid":          # the tissue rig: disc probes on a solid specimen
        from .tissue import capture as capture_solid
        return capture_solid(spec, out_dir)
    if spec["experiment"].get("type") in ("biaxial", "drape"):   # Wang et al. 2011 (wang_protocol.py)
        from .wang_protocol import capture as capture_wang
        capture_wang(spec, out_dir, progress)
        return None
    world, exp = spec["world"], dict(spec["experiment"])
    name = exp["name"]
    material = load_truth(world["truth"])
    fx.parse_glitches(world.get("glitches"))
    rng_mesh, rng_geo, rng_clip, rng_cord, _ = streams(world.get("seed", 0), name)
    mesh = world_mesh(world, material, name, rng_mesh, protocols.straight_lines(exp))
    material, noise_cfg = apply_effects(world.get("effects"), material, dict(world.get("noise", {})),
                                        mesh, world.get("seed", 0))
    proto = protocols.build(exp, world.get("protocol", {}), mesh, material)
    t0 = time.perf_counter()
    path = proto.path if proto.path is not None else proto.loads
    states = simulate(proto.scene, path, label=f"rig.virtual {name}",
                      progress=_progress(name) if progress else None)
    if proto.path_frames is not None:
        states = [states[i] for i in proto.path_frames]
    if progress:
        print(f"rig.virtual {name}: {len(states)} frames in {time.perf_counter() - t0:.1f} s",
              file=sys.stderr, flush=True)
    bundle = measure(spec, world, material, mesh, proto, states, noise_cfg, (rng_geo, rng_clip, rng_cord))
    write_bundle(out_dir, bundle)


def measure(spec, world, material, mesh, proto, states, noise_cfg, rngs) -> Bundle:
    """What the rig's sensors report of the simulated frames (sensors.py), as a Bundle."""
    rng_geo, rng_clip, rng_cord = rngs
    scene = proto.scene
    noise = {k: float(noise_cfg.get(k, 0.0)) for k in NOISE_KEYS}
    effects = fx.parse_effects(world.get("effects"), world.get("seed", 0))
    glitches = fx.resolve_glitches(fx.parse_glitches(world.get("glitches")), world.get("seed", 0),
                                   spec["experiment"]["name"], len(states), [c.name for c in scene.cords])
    x = np.stack([s.x for s in states])                       # (T, V, 3)
    t = np.stack([s.t for s in states])                       # (T, C, 3)
    occluded = np.zeros(mesh.n, bool)
    for clip in scene.clips:
        occluded[clip.vertices] = True
    pos, conf = sensors.tracked(x, occluded, noise["position_m"], rng_geo)
    pos, conf = fx.lose_markers(glitches, mesh.uv, pos, conf)
    clips = [Clip(c.name, c.vertices.astype(np.int64),
                  _poses(scene, states, i, t, noise["position_m"] / 3, rng_clip), c.shape, c.mass)
             for i, c in enumerate(scene.clips)]
    cords = []
    sigma_deg = sensors.direction_sigma_deg(noise_cfg)
    for i, cord in enumerate(scene.cords):
        d = cord.pulley - scene.cord_points(i, states)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        tension = fx.true_tension(effects, proto, i)
        reading = sensors.load_cell(tension, noise["force_rel"], noise["force_offset_N"], rng_cord)
        bias = fx.cell_bias(effects, cord.name, [c.name for c in scene.cords])
        reading = fx.drop_readings(glitches, cord.name, reading + bias if bias else reading)
        cords.append(Cord(cord.name, scene.clips[cord.clip].name, reading,
                          sensors.cord_direction(d, sigma_deg, rng_cord)))
    return Bundle(
        specimen={"name": spec["name"], "kind": spec.get("kind", "cloth"), "warp_angle_rad": 0.0,
                  "areal_density_kg_m2": material.density, "thickness_m": THICKNESS_M},
        experiment={**spec["experiment"], **_frame_entry(scene)}, rest_uv=mesh.uv, rest_xyz=scene.X,
        triangles=mesh.tris,
        time_s=proto.time_s, gravity=GRAVITY.copy(), noise=noise, clips=clips, cords=cords,
        supports=[Support(**s) for s in proto.supports], tracked=Tracked(pos, conf),
        frame_labels=proto.labels,
        meta={"source": "rig.virtual", "world_divisions": int(world.get("divisions", 24))},
    )


def _poses(scene, states, i, t, sigma, rng):
    """Measured poses of clip i: a frame's bars and a cantilever's clamp rotate, and their tracked
    pose is off by about sigma over the bar's half length in angle too."""
    if scene.frame is None and all(s.R is None for s in states):
        return sensors.clip_poses(t[:, i], sigma, rng)
    R = np.stack([s.R[i] if s.R is not None else np.eye(3) for s in states])
    X = scene.X[scene.clips[i].vertices]
    half = 0.5 * np.linalg.norm(np.ptp(X, axis=0))
    return sensors.clip_poses(t[:, i], sigma, rng, R, X.mean(0), sigma / half)


def _frame_entry(scene) -> dict:
    """experiment.frame of a picture-frame bundle: the bars in pin order and the pins' rest
    placement (docs/formats.md)."""
    if scene.frame is None:
        return {}
    return {"frame": {"bars": [scene.clips[c].name for c in scene.frame.bars],
                      "pins_m": [[float(v) for v in p] for p in scene.frame.pins]}}


def membrane_curve(material, i: int):
    """K(s) = S_i / s along e = s e_i: (dW/dG) / G of the probe (the stress is dW/dG along it,
    for a secant material too); the tangent dS_i/de_i at s = 0."""
    def K(strains):
        s = np.atleast_1d(np.asarray(strains, dtype=float))
        e = np.zeros((len(s), 3))
        e[:, i] = s
        _, S, D = material.membrane(e)
        small = np.abs(s) < 1e-12
        return np.where(small, D[:, i, i], S[:, i] / np.where(small, 1.0, s))
    return K


def truth_curves(spec_world: dict) -> dict:
    """name -> K(strains) of the truth, probed on the world's own material and mesh (the same
    definitions as ddsim.cloth.probes on the fitting side): stretch_warp, stretch_weft under
    F = diag(sqrt(1 + 2G), 1) (or along v), shear under pure shear (G_uu = G_vv = 0, 2 G_uv =
    gamma), all N/m; bend_warp, bend_weft: B(kappa) = (dW/dkappa) / kappa (N m) of a world mesh
    rolled onto a cylinder along u (or v), interior hinges per the rest area they cover."""
    material = load_truth(spec_world["truth"])
    mesh = world_mesh(spec_world, material, "truth_curves")
    material, _ = apply_effects(spec_world.get("effects"), material, {}, None, spec_world.get("seed", 0))

    def bending(along):
        W = lambda k: bending_per_area(mesh, material, float(k), along)   # noqa: E731
        return lambda kappas: curve_ratio(W, np.atleast_1d(kappas), floor=1.0)

    return {"stretch_warp": membrane_curve(material, 0), "stretch_weft": membrane_curve(material, 1),
            "shear": membrane_curve(material, 2), "bend_warp": bending("u"), "bend_weft": bending("v")}
