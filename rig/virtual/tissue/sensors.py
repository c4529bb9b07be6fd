"""What the tissue rig's sensors report (Bickel et al. 2009, notes sec. 3.4): a force-sensing
resistor behind the probe disc read by a 10-bit interface, its calibration run with known
weights, two markers on the probe shaft, and surface markers seen in 3D by the cameras.

Every draw is made whatever the noise level (then scaled), so a noise-free capture and a noisy
one consume their random streams identically and differ only by the noise.
"""
from __future__ import annotations

import numpy as np
from scipy.interpolate import PchipInterpolator

FULL_SCALE = 1000.0             # interface counts (Phidget-style 0..1000)
R_MEASURE = 3300.0              # ohm, the divider's fixed resistor
R_1N = 6000.0                   # ohm, FSR resistance at 1 N
GAMMA = 0.9                     # FSR conductance ~ F^GAMMA (power law)
CAL_WEIGHTS_N = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 3.0, 5.0, 8.0, 12.0, 18.0, 25.0, 35.0)
CAL_SAMPLES = 8                 # readings averaged per calibration weight
SHAFT_OFFSETS_M = (0.06, 0.16)  # shaft markers behind the disc centre
READING_UNITS = "counts (0-1000) of a 10-bit interface reading a force-sensing resistor divider"


def fsr_counts(force_N) -> np.ndarray:
    """Ideal reading of the FSR divider: FULL_SCALE R_m / (R_m + R_fsr), R_fsr = R_1N F^-GAMMA."""
    F = np.maximum(np.asarray(force_N, float), 0.0)
    conductance = np.power(F, GAMMA) / R_1N                    # 1 / R_fsr, 0 at no load
    return FULL_SCALE * R_MEASURE * conductance / (1.0 + R_MEASURE * conductance)


def read(force_N, force_rel, offset, counts_sd, rng) -> np.ndarray:
    """Raw readings of true axial forces: gain noise (1 + force_rel n) and a constant bias on the
    force the sensor feels, then reading noise and quantization, clipped to the range."""
    F = np.asarray(force_N, float)
    felt = F * (1.0 + force_rel * rng.standard_normal(F.shape)) + offset
    raw = fsr_counts(felt) + counts_sd * rng.standard_normal(F.shape)
    return np.clip(np.round(raw), 0.0, FULL_SCALE)


def calibration_run(force_rel, counts_sd, rng) -> np.ndarray:
    """(K, 2) table (reading, force N) from loading the sensor with known weights, each reading
    the mean of CAL_SAMPLES noisy samples; rows kept strictly increasing in both columns."""
    W = np.array(CAL_WEIGHTS_N)
    gain = 1.0 + force_rel * rng.standard_normal((len(W), CAL_SAMPLES)) / 4   # the rig's own, steadier
    raw = fsr_counts(W[:, None] * gain) + counts_sd * rng.standard_normal((len(W), CAL_SAMPLES))
    mean = np.clip(np.round(raw), 0, FULL_SCALE).mean(axis=1)
    table = [(0.0, 0.0)]
    for r, w in zip(mean, W):
        if r > table[-1][0] + 1e-9:
            table.append((float(r), float(w)))
    return np.array(table)


def apply_calibration(reading, table) -> np.ndarray:
    """Force (N) of raw readings through the calibration table: monotone cubic (PCHIP) through the
    rows, extended linearly past the last row; readings below the first row give its force."""
    table = np.asarray(table, float)
    r = np.asarray(reading, float)
    f = PchipInterpolator(table[:, 0], table[:, 1], extrapolate=False)(np.clip(r, table[0, 0], table[-1, 0]))
    slope = (table[-1, 1] - table[-2, 1]) / (table[-1, 0] - table[-2, 0])
    return np.where(r > table[-1, 0], table[-1, 1] + slope * (r - table[-1, 0]), f)


def shaft_markers(tip, axis, sigma, rng) -> np.ndarray:
    """(T, 2, 3) observed shaft markers at SHAFT_OFFSETS_M behind the disc centre, + N(0, sigma)."""
    off = np.array(SHAFT_OFFSETS_M)
    m = tip[:, None, :] - off[None, :, None] * axis[:, None, :]
    return m + sigma * rng.standard_normal(m.shape)


def probe_pose(markers) -> tuple[np.ndarray, np.ndarray]:
    """(tip, unit axis) reconstructed from the two shaft markers (the line through them)."""
    a, b = markers[:, 0], markers[:, 1]
    axis = a - b
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return a + SHAFT_OFFSETS_M[0] * axis, axis


def surface_markers(positions, occluded, sigma, miss_rate, rng) -> np.ndarray:
    """(T, M, 3) observed markers: + N(0, sigma); NaN where occluded or randomly missed."""
    obs = positions + sigma * rng.standard_normal(positions.shape)
    missed = occluded | (rng.random(positions.shape[:2]) < miss_rate)
    obs[missed] = np.nan
    return obs
