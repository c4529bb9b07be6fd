"""The plots a person looks at (matplotlib, Agg backend, PNG)."""
from __future__ import annotations

import io
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ddsim.io.atomic import atomic_write_bytes  # noqa: E402


def save(fig, path):
    """Write a figure atomically (a half-written PNG is never left behind)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def stiffness_curves(path, model, curves):
    """curves: name -> dict(strain, median, lo, hi, units, at, measure)."""
    names = list(curves)
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.0))
    for ax, n in zip(np.atleast_1d(axes), names):
        c = curves[n]
        ax.fill_between(c["strain"], c["lo"], c["hi"], color="C0", alpha=0.3, label="90% credible")
        ax.plot(c["strain"], c["median"], "C0-", label="posterior median")
        if c.get("lsq") is not None:
            ax.plot(c["strain"], c["lsq"], "C3:", lw=1, label="least squares")
        if c.get("truth") is not None:
            ax.plot(c["strain"], c["truth"], "k--", label="truth")
        ax.axvline(c["at"], color="0.5", lw=0.8, ls=":")
        ax.set_title(n, fontsize=9)
        ax.set_xlabel(c["measure"], fontsize=8)
        ax.set_ylabel(c["units"], fontsize=8)
        ax.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.suptitle(f"{model}: effective stiffness (probe) with 90% credible band", fontsize=10)
    save(fig, path)


def _series(path, title, series, x, y, xlabel, ylabel):
    """Measured and simulated series on one axis; a series may carry a band (lo, hi) along x."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for s in series:
        kw = {"color": s["color"]} if s.get("color") else {}
        if s.get("band") is not None:
            ax.fill_betweenx(s[y], s["band"][0], s["band"][1], alpha=0.25, **kw)
        ax.plot(s[x], s[y], s.get("style", "-"), label=s["label"], ms=3, **kw)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    save(fig, path)


def force_displacement(path, title, series):
    """series: list of dict(label, disp_mm, force_N, style, color, band=(lo, hi) in mm or None)."""
    _series(path, title, series, "disp_mm", "force_N", "clip displacement (mm)", "cord force (N)")


def shear_plot(path, title, series):
    """Aggregate torque (N m) against effective shear angle (deg)."""
    _series(path, title, series, "angle_deg", "torque_Nm", "effective shear angle (deg)", "aggregate torque (N m)")


def profiles(path, title, series):
    """Side-view profiles (x, z) in mm; series: list of dict(label, curves [(x, z)...], style)."""
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for s in series:
        kw = {"color": s["color"]} if s.get("color") else {}
        for i, (x, z) in enumerate(s["curves"]):
            ax.plot(x, z, s.get("style", "-"), ms=2, lw=1, label=s["label"] if i == 0 else None, **kw)
    ax.axhline(0, color="0.6", lw=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    save(fig, path)


def error_map(path, title, uv, tris, err_mm_by_model):
    """Per-vertex error (mm) over the specimen's rest (material) coordinates, one panel per model."""
    names = list(err_mm_by_model)
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.2))
    vmax = max(np.nanmax(v) for v in err_mm_by_model.values())
    for ax, n in zip(np.atleast_1d(axes), names):
        e = np.nan_to_num(err_mm_by_model[n], nan=0.0)
        t = ax.tripcolor(uv[:, 0] * 1e3, uv[:, 1] * 1e3, tris, e, vmin=0, vmax=vmax, shading="gouraud", cmap="magma")
        ax.set_aspect("equal")
        ax.set_title(f"{n} (mean {np.nanmean(err_mm_by_model[n]):.2f} mm)", fontsize=8)
        ax.set_xlabel("u (mm)", fontsize=7)
        ax.tick_params(labelsize=6)
    fig.colorbar(t, ax=axes, label="vertex error (mm)")
    fig.suptitle(title, fontsize=10)
    save(fig, path)


def table(path, title, header, rows):
    fig, ax = plt.subplots(figsize=(1.6 * len(header) + 1.2, 0.45 * (len(rows) + 2)))
    ax.axis("off")
    first = 0.34
    widths = [first] + [(1 - first) / (len(header) - 1)] * (len(header) - 1)
    tb = ax.table(cellText=rows, colLabels=header, loc="center", cellLoc="center", colWidths=widths)
    tb.auto_set_font_size(False)
    tb.set_fontsize(8)
    tb.scale(1, 1.3)
    ax.set_title(title, fontsize=10)
    save(fig, path)
