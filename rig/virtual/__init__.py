"""rig.virtual: the virtual cloth rig, a simulated physical world that the pipeline measures.

    capture(spec, out_dir)     simulate one experiment on a virtual specimen and write the
                               measurement bundle the real rig would produce (ddsim.io)
    truth_curves(spec_world)   the truth's effective stiffness curves, probed on the world's
                               own material and mesh (for tests only: the fitter never sees it)

spec = {"name", "kind": "cloth", "world": {truth, divisions, seed, noise, protocol, effects},
        "experiment": {"name", "type", "direction", "role", ...}}. The bundle never carries the
truth material or its parameters.
"""
from __future__ import annotations

import sys
import time
import zlib

import numpy as np

from ddsim.io import write_bundle
from ddsim.io.bundle import Bundle, Clip, Cord, Support, Tracked

from . import protocols, sensors
from .materials import load_truth
from .world import GRAVITY, WorldMesh, bending_per_area, curve_ratio, jittered_mesh, simulate

THICKNESS_M = 0.0005
NOISE_KEYS = ("position_m", "force_rel", "force_offset_N")
EFFECTS: dict = {}               # name -> hook (material, sensor or world effect); a later issue


def streams(seed: int, name: str, n: int = 5) -> list[np.random.Generator]:
    """Independent generators seeded by (world.seed, a stable hash of the experiment name):
    mesh, tracked geometry, clip poses, load cells/cords, and one spare for effects."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(name.encode("utf-8"))])
    return [np.random.default_rng(s) for s in ss.spawn(n)]


def apply_effects(effects, material, noise):
    """Hook where hidden effects (hysteresis, offsets, heterogeneity, ...) will modify the world's
    material and sensors. None is implemented yet."""
    for effect in effects or []:
        name = effect if isinstance(effect, str) else (effect.get("name") if isinstance(effect, dict) else effect)
        if name not in EFFECTS:
            raise NotImplementedError(f"world.effects: effect {name!r} is not implemented in rig.virtual yet")
        material, noise = EFFECTS[name](effect, material, noise)
    return material, noise


def world_mesh(world: dict, material, name: str, rng=None) -> WorldMesh:
    rng = rng if rng is not None else streams(world.get("seed", 0), name)[0]
    uv, tri = jittered_mesh(int(world.get("divisions", 24)), rng)
    return WorldMesh(uv, tri, material.density)


def _progress(name):
    def report(f, n):
        print(f"rig.virtual {name}: frame {f + 1}/{n}", file=sys.stderr, flush=True)
    return report


def capture(spec: dict, out_dir, progress=True) -> None:
    """Simulate spec["experiment"] in the world spec["world"] and write its measurement bundle
    to the folder out_dir (nothing is written if a frame fails to converge)."""
    world, exp = spec["world"], dict(spec["experiment"])
    name = exp["name"]
    material = load_truth(world["truth"])
    material, noise_cfg = apply_effects(world.get("effects"), material, dict(world.get("noise", {})))
    rng_mesh, rng_geo, rng_clip, rng_cord, _ = streams(world.get("seed", 0), name)
    mesh = world_mesh(world, material, name, rng_mesh)
    proto = protocols.build(exp, world.get("protocol", {}), mesh, material)
    t0 = time.perf_counter()
    states = simulate(proto.scene, proto.loads, label=f"rig.virtual {name}",
                      progress=_progress(name) if progress else None)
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
    x = np.stack([s.x for s in states])                       # (T, V, 3)
    t = np.stack([s.t for s in states])                       # (T, C, 3)
    occluded = np.zeros(mesh.n, bool)
    for clip in scene.clips:
        occluded[clip.vertices] = True
    pos, conf = sensors.tracked(x, occluded, noise["position_m"], rng_geo)
    clips = [Clip(c.name, c.vertices.astype(np.int64), sensors.clip_poses(t[:, i], noise["position_m"] / 3, rng_clip),
                  c.shape, c.mass) for i, c in enumerate(scene.clips)]
    cords = []
    sigma_deg = sensors.direction_sigma_deg(noise_cfg)
    for i, cord in enumerate(scene.cords):
        d = cord.pulley - (scene.clip_anchor(cord.clip) + t[:, cord.clip])
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        tension = np.array([load.tension[i] for load in proto.loads])
        reading = sensors.load_cell(tension, noise["force_rel"], noise["force_offset_N"], rng_cord)
        cords.append(Cord(cord.name, scene.clips[cord.clip].name, reading,
                          sensors.cord_direction(d, sigma_deg, rng_cord)))
    return Bundle(
        specimen={"name": spec["name"], "kind": spec.get("kind", "cloth"), "warp_angle_rad": 0.0,
                  "areal_density_kg_m2": material.density, "thickness_m": THICKNESS_M},
        experiment=dict(spec["experiment"]), rest_uv=mesh.uv, rest_xyz=scene.X, triangles=mesh.tris,
        time_s=proto.time_s, gravity=GRAVITY.copy(), noise=noise, clips=clips, cords=cords,
        supports=[Support(**s) for s in proto.supports], tracked=Tracked(pos, conf),
        frame_labels=proto.labels,
        meta={"source": "rig.virtual", "world_divisions": int(world.get("divisions", 24))},
    )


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

    def bending(along):
        W = lambda k: bending_per_area(mesh, material, float(k), along)   # noqa: E731
        return lambda kappas: curve_ratio(W, np.atleast_1d(kappas), floor=1.0)

    return {"stretch_warp": membrane_curve(material, 0), "stretch_weft": membrane_curve(material, 1),
            "shear": membrane_curve(material, 2), "bend_warp": bending("u"), "bend_weft": bending("v")}
