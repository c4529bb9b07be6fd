"""The solid stage's pictures (pyvista offscreen; written atomically as PNG)."""
from __future__ import annotations

import io
import os

import numpy as np

from ddsim.io.atomic import atomic_write_bytes


def _save_image(path, img):
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.asarray(img)).save(buf, format="PNG")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())


def _grid(body):
    import pyvista as pv
    n = body.mesh.n_elements
    cells = np.hstack([np.full((n, 1), 4), body.mesh.tets]).ravel()
    return pv.UnstructuredGrid(cells, np.full(n, pv.CellType.TETRA, dtype=np.uint8), body.X * 1e3)


def field_cut(path, body, E, title):
    """Young's modulus per element (Pa), on the mesh cut through its centre (normal y) and its outline."""
    import pyvista as pv
    g = _grid(body)
    g.cell_data["E (kPa)"] = np.asarray(E) / 1e3
    c = np.asarray(g.center)
    p = pv.Plotter(off_screen=True, window_size=(900, 600))
    cut = g.clip(normal=(0, 1, 0), origin=c, crinkle=True)
    p.add_mesh(cut, scalars="E (kPa)", cmap="viridis", show_edges=False, log_scale=True)
    p.add_mesh(g.extract_feature_edges(), color="k", line_width=1)
    p.add_text(title, font_size=10)
    p.view_xz()
    p.camera.azimuth = 25
    p.camera.elevation = 20
    _save_image(path, p.screenshot(return_img=True))
    p.close()


def error_map(path, body, by_model, title):
    """Per model: the deformed-surface markers coloured by their error (mm), over the rest surface."""
    import pyvista as pv
    names = list(by_model)
    p = pv.Plotter(off_screen=True, shape=(1, len(names)), window_size=(420 * len(names), 420))
    faces = np.hstack([np.full((len(body.faces), 1), 3), body.faces]).ravel()
    surf = pv.PolyData(body.X * 1e3, faces)
    vmax = max(float(np.nanmax(e)) for _, e in by_model.values())
    for i, m in enumerate(names):
        pts, err = by_model[m]
        p.subplot(0, i)
        p.add_mesh(surf, color="lightgray", opacity=0.5)
        ok = np.isfinite(err)
        cloud = pv.PolyData(np.asarray(pts)[ok] * 1e3)
        cloud.point_data["error (mm)"] = err[ok]
        p.add_mesh(cloud, scalars="error (mm)", clim=(0, vmax), cmap="magma", point_size=12,
                   render_points_as_spheres=True)
        p.add_text(f"{m}: mean {np.nanmean(err):.2f} mm", font_size=9)
        p.view_isometric()
    p.add_text(title, position="lower_left", font_size=8)
    _save_image(path, p.screenshot(return_img=True))
    p.close()
