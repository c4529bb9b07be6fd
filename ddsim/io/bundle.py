"""The measurement bundle: one measured experiment (forces + geometry + boundary conditions).

A bundle is a folder holding `bundle.json` (metadata, SI units) and `arrays.npz`
(numeric arrays, no pickle). See docs/formats.md. This module holds the in-memory
form; reading, writing and validation live beside it in ddsim.io.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

UNITS = {"length": "m", "force": "N", "time": "s", "mass": "kg"}


@dataclass
class Clip:
    """A clip clamps `vertices` of the rest mesh; `poses[f]` (4x4) maps their rest placement to frame f."""
    name: str
    vertices: np.ndarray            # (n,) int, indices into the bundle's rest mesh
    poses: np.ndarray               # (T, 4, 4) rigid transforms, world <- rest placement
    shape: str = "bar"              # "bar" (long clip along an edge) or "round" (small clip)
    mass_kg: float = 0.0


@dataclass
class Cord:
    """A cord pulls clip `clip` with force tension[f] * direction[f] (N)."""
    name: str
    clip: str
    tension_N: np.ndarray           # (T,) load-cell reading
    direction: np.ndarray           # (T, 3) unit vectors, from clip towards the actuator/pulley

    @property
    def force_N(self) -> np.ndarray:
        return self.tension_N[:, None] * self.direction


@dataclass
class Probe:
    """A contact probe (solid specimens): a rigid disc of `radius_m` at the tip of a shaft.

    tip[f] is the disc centre and axis[f] the unit shaft axis pointing into the specimen, both
    from the two shaft markers; force_N[f] is the calibrated axial force on the specimen (N),
    from the raw sensor reading `reading[f]` through the calibration table (reading -> N)."""
    name: str
    radius_m: float
    tip: np.ndarray                 # (T, 3) m
    axis: np.ndarray                # (T, 3) unit, into the specimen
    force_N: np.ndarray             # (T,) N, along axis
    reading: np.ndarray | None = None           # (T,) raw sensor reading (sensor units, see meta)
    calibration: np.ndarray | None = None       # (K, 2) rows (reading, force N), increasing
    shaft_markers: np.ndarray | None = None     # (T, 2, 3) the two observed shaft markers (m)
    info: dict = field(default_factory=dict)    # reading_units, shaft_marker_offsets_m (m behind the tip)


@dataclass
class Support:
    """A rigid plane the specimen rests on; `edge_point`/`edge_normal` bound it (a table edge)."""
    type: str                       # "plane"
    point: np.ndarray               # (3,)
    normal: np.ndarray              # (3,) unit, pointing out of the support
    edge_point: np.ndarray | None = None   # support exists where (x - edge_point) . edge_normal <= 0
    edge_normal: np.ndarray | None = None
    mode: str = "contact"           # "contact" (one-sided), "sliding" (bilateral, frictionless), "fixed" (glued)


@dataclass
class Tracked:
    """Per-frame vertex positions of a tracked mesh with constant connectivity (the rest mesh)."""
    positions: np.ndarray           # (T, V, 3); NaN where a vertex was not reconstructed
    confidence: np.ndarray          # (T, V) in [0, 1]


@dataclass
class Markers:
    """Sparse markers: rest position on the specimen, observed 3D (or 2D in a known plane) per frame."""
    rest_uv: np.ndarray             # (M, 2) material coordinates (m)
    observed: np.ndarray            # (T, M, 3) or (T, M, 2); NaN where a marker was missed
    names: list[str] = field(default_factory=list)
    plane_origin: np.ndarray | None = None   # (3,) for 2D observations
    plane_axes: np.ndarray | None = None     # (2, 3) orthonormal rows for 2D observations
    rest_xyz: np.ndarray | None = None       # (M, 3) rest positions in the world (solids; cloth uses rest_uv)


@dataclass
class Bundle:
    specimen: dict                  # name, kind ("cloth"|"solid"), warp_angle_rad, areal_density_kg_m2, thickness_m
    experiment: dict                # name, type, role ("fit"|"validation"), direction, description
    rest_uv: np.ndarray | None      # (V, 2) material coordinates (m); warp at warp_angle_rad from u (cloth; None for solids)
    rest_xyz: np.ndarray            # (V, 3) rest placement in the world at mounting (m)
    triangles: np.ndarray           # (F, 3) int
    time_s: np.ndarray              # (T,)
    gravity: np.ndarray             # (3,) m/s^2
    noise: dict                     # position_m, force_rel, force_offset_N
    clips: list[Clip] = field(default_factory=list)
    cords: list[Cord] = field(default_factory=list)
    supports: list[Support] = field(default_factory=list)
    tracked: Tracked | None = None
    markers: Markers | None = None
    probes: list[Probe] = field(default_factory=list)   # solids: force probes
    tetrahedra: np.ndarray | None = None    # (E, 4) int, optional volume mesh over rest_xyz (solids)
    frame_labels: list[str] | None = None   # optional per-frame tags, e.g. "load"/"unload"
    units: dict = field(default_factory=lambda: dict(UNITS))
    meta: dict = field(default_factory=dict)  # free-form provenance (source, software version)

    @property
    def n_frames(self) -> int:
        return int(len(self.time_s))

    def clip(self, name: str) -> Clip:
        for c in self.clips:
            if c.name == name:
                return c
        raise KeyError(name)
