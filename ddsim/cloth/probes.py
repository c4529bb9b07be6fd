"""Model-agnostic effective stiffness of a cloth model, by deforming a patch of its own mesh
homogeneously and differentiating the energy per rest area:

- stretch_warp / stretch_weft: K(G) = (dW/dG) / G under F = diag(sqrt(1 + 2G), 1) (or along v);
- shear: K(gamma) = (dW/dgamma) / gamma under F = [[c, s], [s, c]], 2cs = gamma, c^2 + s^2 = 1
  (so G_uu = G_vv = 0 and 2 G_uv = gamma);
- bend_warp / bend_weft: B(kappa) = (dW/dkappa) / kappa on the patch rolled onto a cylinder
  of curvature kappa along u (or v); bending terms only.

Because the energy is linear in the control-point values c, each probe is a linear
map K = a . c, returned as the row a (so posterior samples map to K cheaply).
The virtual rig computes the same probes on the truth (rig/virtual truth_curves).
"""
from __future__ import annotations

import numpy as np

from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import BENDING, MEMBRANE, build_model


def _membrane_map(curve, e, uv):
    if curve == "shear":
        s = np.sqrt((1 - np.sqrt(1 - e * e)) / 2)
        c = np.sqrt(1 - s * s)
        F = np.array([[c, s], [s, c]])
    else:
        F = np.eye(2)
        i = 0 if curve == "stretch_warp" else 1
        F[i, i] = np.sqrt(1 + 2 * e)
    xy = uv @ F.T
    return np.column_stack([xy, np.zeros(len(uv))])


def _bend_map(curve, kappa, uv):
    u, v = (uv[:, 0], uv[:, 1]) if curve == "bend_warp" else (uv[:, 1], uv[:, 0])
    a = np.sin(kappa * u) / kappa, v, (1 - np.cos(kappa * u)) / kappa
    x = np.column_stack(a if curve == "bend_warp" else (a[1], a[0], a[2]))
    return x


def _hinge_area(mesh):
    """Rest area the hinges stand for: a third of each of a hinge's two triangles."""
    a = np.abs(mesh.areas())
    e = np.sort(mesh.triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, inv, cnt = np.unique(e, axis=0, return_inverse=True, return_counts=True)
    interior = (cnt[inv.ravel()] == 2).reshape(-1, 3).sum(1)
    return float((a * interior).sum() / 3.0)


def probe_rows(model_name, curves, curve, strain, divisions=12, size=0.05, warp_angle=0.0, rel=1e-4):
    """Row a with K(strain) = a . c for `curve` of model `model_name` with StiffnessCurves `curves`."""
    mesh = grid_mesh(size, size, divisions, divisions)
    model = build_model(model_name, mesh, warp_angle, curves={k: curves[k] for k in curves},
                        values={k: np.ones(curves[k].n) for k in curves})
    area = np.abs(mesh.areas()).sum()
    if curve in BENDING:
        # hinges cover a third of each of their two triangles: the boundary strip has none
        area = _hinge_area(mesh)
    members = MEMBRANE if curve in MEMBRANE else BENDING
    h = rel * max(abs(strain), 1e-3)

    def energy_rows(e):
        x = (_membrane_map if curve in MEMBRANE else _bend_map)(curve, e, mesh.uv)
        parts = model.basis_energies(x, curves=members)
        return {k: np.asarray(v) / area for k, v in parts.items()}

    up, dn = energy_rows(strain + h), energy_rows(strain - h)
    return {k: (up[k] - dn[k]) / (2 * h) / strain for k in up}


def probe(model_name, curves, values, curve, strain, **kw):
    """K(strain) for the model with control-point values `values`."""
    rows = probe_rows(model_name, curves, curve, strain, **kw)
    return float(sum(rows[k] @ np.asarray(values[k]) for k in rows))
