"""Differential geometry of deformed triangle meshes: deformation gradients, dihedral angles.

Each function returns a strain-like measure per element with its gradient and
Hessian with respect to the element's vertex positions (flattened, 3 per vertex),
so that any energy sum_e w_e Psi(eps_e) gets exact forces and stiffness matrices.
"""
from __future__ import annotations

import numpy as np

I3 = np.eye(3)


def shape_coefficients(uv: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """beta (F, 3, 2) with F_col = sum_a x_a beta[a, col]: the deformation gradient F = X Dm^-1."""
    a, b, c = (uv[tris[:, k]] for k in range(3))
    Dm = np.stack([b - a, c - a], axis=-1)                 # (F, 2, 2), columns are edges
    Dinv = np.linalg.inv(Dm)
    S = np.array([[-1.0, -1.0], [1.0, 0.0], [0.0, 1.0]])   # vertex -> edge
    return np.einsum("ak,fkc->fac", S, Dinv)


def deformation_gradient(x: np.ndarray, tris: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """F (n, 3, 2) of each triangle: columns F_u = dx/du, F_v = dx/dv."""
    return np.einsum("fai,fac->fic", x[tris], beta)


def _outer_blocks(wa: np.ndarray, wb: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Hessian blocks H[a, b] = wa[a] wb[b] M (M (n,3,3)), flattened to (n, 3k, 3k)."""
    n, k = wa.shape
    H = np.einsum("na,nb,nij->naibj", wa, wb, M)
    return H.reshape(n, 3 * k, 3 * k)


def green_diag(x, tris, beta, col: int):
    """Green strain G_cc = (F_c . F_c - 1) / 2 (c = 0: uu, 1: vv), notes ch. 5 (St.VK)."""
    F = deformation_gradient(x, tris, beta)
    Fc = F[:, :, col]
    b = beta[:, :, col]                                     # (n, 3)
    eps = 0.5 * (np.einsum("ni,ni->n", Fc, Fc) - 1.0)
    grad = (b[:, :, None] * Fc[:, None, :]).reshape(len(b), 9)
    hess = _outer_blocks(b, b, np.broadcast_to(I3, (len(b), 3, 3)))
    return eps, grad, hess


def green_shear(x, tris, beta):
    """Engineering shear strain gamma = 2 G_uv = F_u . F_v (also Baraff-Witkin's shear condition)."""
    F = deformation_gradient(x, tris, beta)
    Fu, Fv = F[:, :, 0], F[:, :, 1]
    bu, bv = beta[:, :, 0], beta[:, :, 1]
    eps = np.einsum("ni,ni->n", Fu, Fv)
    grad = (bu[:, :, None] * Fv[:, None, :] + bv[:, :, None] * Fu[:, None, :]).reshape(len(bu), 9)
    I = np.broadcast_to(I3, (len(bu), 3, 3))
    hess = _outer_blocks(bu, bv, I) + _outer_blocks(bv, bu, I)
    return eps, grad, hess


def column_stretch(x, tris, beta, col: int):
    """Baraff-Witkin stretch condition C = |F_c| - 1."""
    F = deformation_gradient(x, tris, beta)
    Fc = F[:, :, col]
    b = beta[:, :, col]
    L = np.linalg.norm(Fc, axis=1)
    n = Fc / L[:, None]
    eps = L - 1.0
    grad = (b[:, :, None] * n[:, None, :]).reshape(len(b), 9)
    P = (I3[None] - np.einsum("ni,nj->nij", n, n)) / L[:, None, None]
    hess = _outer_blocks(b, b, P)
    return eps, grad, hess


def spring_strain(x, pairs, rest_length):
    """Spring strain eps = l / l0 - 1 (notes ch. 5: k (|xi - xj| - l0) (xi - xj)/|xi - xj|)."""
    d = x[pairs[:, 1]] - x[pairs[:, 0]]
    L = np.linalg.norm(d, axis=1)
    n = d / L[:, None]
    eps = L / rest_length - 1.0
    g1 = n / rest_length[:, None]
    grad = np.concatenate([-g1, g1], axis=1)
    P = (I3[None] - np.einsum("ni,nj->nij", n, n)) / (L * rest_length)[:, None, None]
    w = np.tile(np.array([-1.0, 1.0]), (len(d), 1))
    hess = _outer_blocks(w, w, P)
    return eps, grad, hess


def dihedral_angle(x, hinges):
    """Signed dihedral angle theta and its gradient (Bridson et al. 2003) for hinges (i, j, k, l).

    Edge e = x_j - x_i; k lies in triangle (i, j, k), l in (j, i, l). theta = 0 for a flat pair.
    """
    xi, xj, xk, xl = (x[hinges[:, c]] for c in range(4))
    e = xj - xi
    n1 = np.cross(e, xk - xi)          # normal of (i, j, k)
    n2 = np.cross(xl - xi, e)          # normal of (i, l, j), consistent orientation
    le = np.linalg.norm(e, axis=1)
    a1, a2 = np.einsum("ni,ni->n", n1, n1), np.einsum("ni,ni->n", n2, n2)
    m1, m2 = n1 / np.sqrt(a1)[:, None], n2 / np.sqrt(a2)[:, None]
    cos = np.einsum("ni,ni->n", m1, m2)
    sin = np.einsum("ni,ni->n", np.cross(m1, m2), e) / le
    theta = np.arctan2(sin, cos)
    gk = le[:, None] * n1 / a1[:, None]
    gl = le[:, None] * n2 / a2[:, None]
    # derivatives along the edge (Bridson et al. 2003, eq. for u3, u4)
    gi = (np.einsum("ni,ni->n", xk - xj, e)[:, None] * n1 / a1[:, None]
          + np.einsum("ni,ni->n", xl - xj, e)[:, None] * n2 / a2[:, None]) / le[:, None]
    gj = -(np.einsum("ni,ni->n", xk - xi, e)[:, None] * n1 / a1[:, None]
           + np.einsum("ni,ni->n", xl - xi, e)[:, None] * n2 / a2[:, None]) / le[:, None]
    grad = np.concatenate([gi, gj, gk, gl], axis=1)
    return theta, -grad


def dihedral(x, hinges, h: float | None = None):
    """theta, grad (n, 12) and Hessian (n, 12, 12); the Hessian by forward differences of the
    analytic gradient (step h, relative to the edge length), symmetrized."""
    theta, grad = dihedral_angle(x, hinges)
    n = len(hinges)
    le = np.linalg.norm(x[hinges[:, 1]] - x[hinges[:, 0]], axis=1)
    step = (h if h is not None else 1e-7) * le
    loc = x[hinges].reshape(n, 12)
    # the 12 perturbed copies of every hinge in one vectorized call (forward differences of the
    # analytic gradient: error ~ h, far below what Newton's convergence needs)
    pert = np.repeat(loc[None], 12, axis=0)                     # (12, n, 12)
    m = np.arange(12)
    pert[m, :, m] += step
    pts = pert.reshape(-1, 3)
    g = dihedral_angle(pts, np.arange(len(pts)).reshape(-1, 4))[1].reshape(12, n, 12)
    hess = ((g - grad[None]) / step[None, :, None]).transpose(1, 0, 2)
    hess = 0.5 * (hess + hess.transpose(0, 2, 1))
    return theta, grad, hess
