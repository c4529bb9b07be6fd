"""The picture of one poke: the specimen from above with the markers and the probe disc, a side
view of the deepest frame, and the measured force against depth."""
from __future__ import annotations

import numpy as np

from ddsim.plots import plt, save


def capture_plot(path, bundle, deformed) -> None:
    xyz, tri = bundle.rest_xyz, bundle.triangles
    probe = bundle.probes[0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    ax = axes[0]
    up = tri[np.cross(xyz[tri[:, 1]] - xyz[tri[:, 0]], xyz[tri[:, 2]] - xyz[tri[:, 0]])[:, 2] > 0]   # seen from above
    im = ax.tripcolor(xyz[:, 0] * 1e3, xyz[:, 1] * 1e3, up, xyz[:, 2] * 1e3, shading="gouraud", cmap="Greys_r")
    fig.colorbar(im, ax=ax, label="rest height z (mm)", shrink=0.8)
    rest = bundle.markers.rest_xyz
    seen = ~np.isnan(bundle.markers.observed[:, :, 0]).all(axis=0)
    ax.plot(rest[seen, 0] * 1e3, rest[seen, 1] * 1e3, "o", ms=4, color="tab:blue", label="markers")
    ax.plot(rest[~seen, 0] * 1e3, rest[~seen, 1] * 1e3, "x", ms=5, color="tab:red", label="hidden")
    t = np.linspace(0, 2 * np.pi, 60)
    c = probe.tip[-1]
    ax.plot((c[0] + probe.radius_m * np.cos(t)) * 1e3, (c[1] + probe.radius_m * np.sin(t)) * 1e3, "-",
            color="tab:orange", label=f"disc {2e3 * probe.radius_m:g} mm")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{bundle.specimen['name']} / {bundle.experiment['name']} ({bundle.experiment['role']})")
    ax.legend(fontsize=7, loc="upper right")
    ax = axes[1]
    band = np.abs(deformed[:, 1] - c[1]) < 0.004
    ax.plot(xyz[band, 0] * 1e3, xyz[band, 2] * 1e3, "o", ms=3, color="0.6", label="rest")
    ax.plot(deformed[band, 0] * 1e3, deformed[band, 2] * 1e3, "o", ms=3, color="tab:blue", label="deepest frame")
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_title("slice through the site (|y - y_site| < 4 mm)")
    ax.legend(fontsize=7)
    ax = axes[2]
    depth = (probe.tip - probe.tip[0]) @ probe.axis[0]
    ax.plot(depth[1:] * 1e3, probe.force_N[1:], "o-", label="force_N (calibrated)")
    ax.set_xlabel("probe travel from frame 0 (mm, from the shaft markers)")
    ax.set_ylabel("axial force (N)")
    ax.set_title("probe force")
    ax.grid(alpha=0.3)
    fig.subplots_adjust(wspace=0.35)
    save(fig, path)
