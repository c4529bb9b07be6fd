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


def green_diag(x, tris, beta, col: int, hessian=True):
    """Green strain G_cc = (F_c . F_c - 1) / 2 (c = 0: uu, 1: vv), notes ch. 5 (St.VK)."""
    F = deformation_gradient(x, tris, beta)
    Fc = F[:, :, col]
    b = beta[:, :, col]                                     # (n, 3)
    eps = 0.5 * (np.einsum("ni,ni->n", Fc, Fc) - 1.0)
    grad = (b[:, :, None] * Fc[:, None, :]).reshape(len(b), 9)
    if not hessian:
        return eps, grad, None
    hess = _outer_blocks(b, b, np.broadcast_to(I3, (len(b), 3, 3)))
    return eps, grad, hess


def green_shear(x, tris, beta, hessian=True):
    """Engineering shear strain gamma = 2 G_uv = F_u . F_v (also Baraff-Witkin's shear condition)."""
    F = deformation_gradient(x, tris, beta)
    Fu, Fv = F[:, :, 0], F[:, :, 1]
    bu, bv = beta[:, :, 0], beta[:, :, 1]
    eps = np.einsum("ni,ni->n", Fu, Fv)
    grad = (bu[:, :, None] * Fv[:, None, :] + bv[:, :, None] * Fu[:, None, :]).reshape(len(bu), 9)
    if not hessian:
        return eps, grad, None
    I = np.broadcast_to(I3, (len(bu), 3, 3))
    hess = _outer_blocks(bu, bv, I) + _outer_blocks(bv, bu, I)
    return eps, grad, hess


def column_stretch(x, tris, beta, col: int, hessian=True):
    """Baraff-Witkin stretch condition C = |F_c| - 1."""
    F = deformation_gradient(x, tris, beta)
    Fc = F[:, :, col]
    b = beta[:, :, col]
    L = np.linalg.norm(Fc, axis=1)
    n = Fc / L[:, None]
    eps = L - 1.0
    grad = (b[:, :, None] * n[:, None, :]).reshape(len(b), 9)
    if not hessian:
        return eps, grad, None
    P = (I3[None] - np.einsum("ni,nj->nij", n, n)) / L[:, None, None]
    hess = _outer_blocks(b, b, P)
    return eps, grad, hess


def spring_strain(x, pairs, rest_length, hessian=True):
    """Spring strain eps = l / l0 - 1 (notes ch. 5: k (|xi - xj| - l0) (xi - xj)/|xi - xj|)."""
    d = x[pairs[:, 1]] - x[pairs[:, 0]]
    L = np.linalg.norm(d, axis=1)
    n = d / L[:, None]
    eps = L / rest_length - 1.0
    g1 = n / rest_length[:, None]
    grad = np.concatenate([-g1, g1], axis=1)
    if not hessian:
        return eps, grad, None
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


def _cross_matrices(v):
    """[v]x (n, 3, 3) with [v]x w = v x w."""
    C = np.zeros((len(v), 3, 3))
    C[:, 0, 1], C[:, 0, 2], C[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    C[:, 1, 0], C[:, 2, 0], C[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return C


def dihedral(x, hinges, h: float | None = None):
    """theta, grad (n, 12) and analytic Hessian (n, 12, 12) of the signed dihedral angle of
    dihedral_angle. With e = x_j - x_i, a = x_k - x_i, b = x_l - x_i: theta = atan2(P, Q),
    P = -|e| e.(a x b), Q = (e x a).(b x e) = (e.b)(a.e) - (e.e)(a.b) (dihedral_angle's sine and
    cosine times |n1||n2|), so the Hessian follows exactly from these polynomials' derivatives.
    `h` is accepted for compatibility and ignored (the former finite-difference step)."""
    n = len(hinges)
    xi, xj, xk, xl = (x[hinges[:, c]] for c in range(4))
    e, a, b = xj - xi, xk - xi, xl - xi
    dot = lambda p, q: np.einsum("ni,ni->n", p, q)  # noqa: E731
    w = dot(e, e)
    le = np.sqrt(w)
    axb, bxe, exa = np.cross(a, b), np.cross(b, e), np.cross(e, a)
    T = dot(e, axb)
    u, v, z = dot(e, b), dot(a, e), dot(a, b)
    P, Q = -le * T, u * v - w * z
    r = P * P + Q * Q
    Zr = np.zeros((n, 3))

    def lift(ye, ya, yb):
        """A gradient in (e, a, b) as one in the 12 vertex coordinates (x_i, x_j, x_k, x_l)."""
        return np.concatenate([-(ye + ya + yb), ye, ya, yb], axis=1)

    ehat = e / le[:, None]
    gl = lift(ehat, Zr, Zr)                           # d|e|
    gT = lift(axb, bxe, exa)                          # d e.(a x b)
    gu, gv = lift(b, Zr, e), lift(a, e, Zr)           # d e.b, d a.e
    gw, gz = lift(2 * e, Zr, Zr), lift(Zr, b, a)      # d e.e, d a.b
    gP = -(T[:, None] * gl + le[:, None] * gT)
    gQ = v[:, None] * gu + u[:, None] * gv - z[:, None] * gw - w[:, None] * gz
    grad = (Q[:, None] * gP - P[:, None] * gQ) / r[:, None]
    # d2 theta = (Q d2P - P d2Q) / r - sym(grad, dr / r) / 2, dr = 2 (P dP + Q dQ) (the
    # antisymmetric dQ dP^T - dP dQ^T terms cancel); d2P = -(T d2|e| + sym(d|e|, dT) + |e| d2T),
    # d2Q = sym(du, dv) - sym(dz, dw) + v d2u + u d2v - z d2w - w d2z, sym(p, q) = p q^T + q p^T.
    # The rank-one parts as sum_k p_k q_k^T + its transpose ...
    qr, pr = Q / r, P / r
    dr = 2 * (pr[:, None] * gP + qr[:, None] * gQ)
    ed = lift(ehat, Zr, Zr)
    Pm = np.stack([-qr[:, None] * gl, -pr[:, None] * gu, pr[:, None] * gz, -0.5 * grad,
                   (0.5 * qr * T / le)[:, None] * ed], axis=1)          # (n, 5, 12)
    Qm = np.stack([gT, gv, gw, dr, ed], axis=1)
    Pt, Qt = Pm.transpose(0, 2, 1), Qm.transpose(0, 2, 1)
    H = Pt @ Qm + Qt @ Pm
    # ... and the constant-pattern 3x3 blocks S over (e, a, b), lifted by x_i = -(sum of the others)
    I = np.broadcast_to(I3, (n, 3, 3))
    Cb, Ca, Ce = _cross_matrices(b), _cross_matrices(a), _cross_matrices(e)
    ql = (qr * le)[:, None, None]
    s = lambda c: c[:, None, None] * I  # noqa: E731
    Z3 = np.zeros((n, 3, 3))
    S = [[s(-qr * T / le + 2 * pr * z), ql * Cb - s(pr * u), -ql * Ca - s(pr * v)],
         [-ql * Cb - s(pr * u), Z3, ql * Ce + s(pr * w)],
         [ql * Ca - s(pr * v), -ql * Ce + s(pr * w), Z3]]
    Hb = H.reshape(n, 4, 3, 4, 3)
    col = [S[0][t] + S[1][t] + S[2][t] for t in range(3)]
    for p in range(3):
        row = S[p][0] + S[p][1] + S[p][2]
        Hb[:, 1 + p, :, 0, :] -= row
        Hb[:, 0, :, 1 + p, :] -= col[p]
        for t in range(3):
            if p == t and p > 0:
                continue
            Hb[:, 1 + p, :, 1 + t, :] += S[p][t]
    Hb[:, 0, :, 0, :] += col[0] + col[1] + col[2]
    return np.arctan2(P, Q), grad, H


def dihedral_fd(x, hinges, h: float | None = None):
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
