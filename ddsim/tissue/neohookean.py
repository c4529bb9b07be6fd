"""Compressible Neo-Hookean tets: Psi = mu/2 (I1 - 3) - mu ln J + lambda/2 (ln J)^2 (the baseline).

The energy is linear in (mu, lambda), so d(gradient)/d(mu) is the gradient at (1, 0): the fit's
sensitivities cost one solve per parameter.
"""
from __future__ import annotations

import numpy as np

from ddsim.tissue.fem import TetMesh


def deformation_gradient(mesh: TetMesh, x):
    """F = sum_a x_a (grad N_a)^T per element, (n, 3, 3)."""
    return np.einsum("nai,naj->nij", np.asarray(x).reshape(-1, 3)[mesh.tets], mesh.grads)


def _parts(mesh, x):
    F = deformation_gradient(mesh, x)
    J = np.linalg.det(F)
    return F, J


def energy(mesh: TetMesh, mu, lam, x):
    """Total energy sum_e vol_e Psi(F_e); +inf when an element is inverted."""
    F, J = _parts(mesh, x)
    if np.any(J <= 0):
        return np.inf
    lnJ = np.log(J)
    I1 = np.einsum("nij,nij->n", F, F)
    mu = np.broadcast_to(mu, J.shape)
    lam = np.broadcast_to(lam, J.shape)
    return float(np.sum(mesh.vol * (0.5 * mu * (I1 - 3) - mu * lnJ + 0.5 * lam * lnJ ** 2)))


def energy_grad_hess(mesh: TetMesh, mu, lam, x, hessian=True):
    """(E, g (3V,), H sparse or None): P = mu (F - F^-T) + lam ln J F^-T, dP/dF assembled with the
    shape gradients."""
    F, J = _parts(mesh, x)
    n = mesh.n_elements
    if np.any(J <= 0):
        return np.inf, None, None
    mu = np.broadcast_to(np.asarray(mu, float), (n,))
    lam = np.broadcast_to(np.asarray(lam, float), (n,))
    lnJ = np.log(J)
    Fi = np.linalg.inv(F)
    FiT = np.swapaxes(Fi, 1, 2)
    I1 = np.einsum("nij,nij->n", F, F)
    E = float(np.sum(mesh.vol * (0.5 * mu * (I1 - 3) - mu * lnJ + 0.5 * lam * lnJ ** 2)))
    P = mu[:, None, None] * (F - FiT) + (lam * lnJ)[:, None, None] * FiT
    # nodal forces f_a,i = vol P_ij gradN_a,j
    fe = mesh.vol[:, None, None] * np.einsum("nij,naj->nai", P, mesh.grads)
    g = np.bincount(mesh.dofs.ravel(), weights=fe.reshape(-1), minlength=3 * mesh.n_vertices)
    if not hessian:
        return E, g, None
    # dP_ij/dF_kl = mu d_ik d_jl + (mu - lam lnJ) Fi_jk Fi_li + lam FiT_ij FiT_kl, as (n, 9, 9)
    c = mu - lam * lnJ
    A = (mu[:, None, None] * np.eye(9)[None]
         + c[:, None, None] * np.einsum("njk,nli->nijkl", Fi, Fi).reshape(n, 9, 9)
         + lam[:, None, None] * np.einsum("ni,nj->nij", FiT.reshape(n, 9), FiT.reshape(n, 9)))
    G = _dF_dx(mesh)                                      # (n, 9, 12)
    He = mesh.vol[:, None, None] * np.matmul(np.swapaxes(G, 1, 2), np.matmul(A, G))
    return E, g, mesh.assemble(He)


def _dF_dx(mesh: TetMesh):
    """dF_ij / dx_(a,k) = d_ik gradN_a,j, cached on the mesh."""
    G = getattr(mesh, "_dF_dx", None)
    if G is None:
        n = mesh.n_elements
        G = np.einsum("ik,naj->nijak", np.eye(3), mesh.grads).reshape(n, 9, 12)
        mesh._dF_dx = G
    return G


def parameter_gradients(mesh: TetMesh, x):
    """d g / d mu and d g / d lambda (3V,) each: the energy is linear in (mu, lambda)."""
    _, gmu, _ = energy_grad_hess(mesh, 1.0, 0.0, x, hessian=False)
    _, glam, _ = energy_grad_hess(mesh, 0.0, 1.0, x, hessian=False)
    return gmu, glam
