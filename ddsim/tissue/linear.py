"""Per-element linear elasticity fitted to one example deformation (Bickel et al. 2009, notes ch. 4):

    p^ = argmin_p sum_i ||x_i(p, F) - x_i||^2 + gamma ||L p||^2

over the observed markers (and the measured probe force, which sets the stiffness scale), with
p = (log E, logit 2 nu) per element. Gauss-Newton / Levenberg-Marquardt: the Jacobian comes from
the adjoint of the reduced system (one back-solve per observation, then element-local products
with dK_e/dp_e u_e), the normal equations are solved with the sparse regularizer factorized and
the low-rank data term by Woodbury, so an iteration costs a few sparse solves, not a dense
(2n x 2n) factorization.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ddsim.solve import factorize
from ddsim.tissue import bc

Q_NU_BOUNDS = (-4.0, 4.0)        # logit(2 nu): nu in (0.009, 0.49)
Q_E_SPAN = np.log(1000.0)        # log E stays within a factor 1000 of the start


def log(msg):
    print(f"[fit] {msg}", file=sys.stderr, flush=True)


def params(q, n):
    """(E, nu) per element from q = (log E, logit 2 nu)."""
    q = np.asarray(q, float)
    return np.exp(q[:n]), 0.5 / (1.0 + np.exp(-q[n:]))


def q_of(E, nu, n):
    E = np.broadcast_to(np.asarray(E, float), (n,))
    nu = np.broadcast_to(np.asarray(nu, float), (n,))
    return np.concatenate([np.log(E), np.log(2 * nu / (1 - 2 * nu))])


def forward(body, exp, fr, E, nu, active=None, K=None, analysed=False):
    """Linear solve of one frame: eq. (4) with the supports and the measured disc(s); `K`: the
    stiffness K(E, nu) when the caller has it (the same for every frame of a body); `analysed`:
    the start of a nonlinear solve (bc.solve_linear)."""
    K = body.mesh.stiffness(E, nu) if K is None else K
    sol = bc.solve_linear(K, body.X, exp.base, fr.discs, fr.candidates, active=active, analysed=analysed)
    sol.K = K
    return sol


def residual(exp, fr, sol, markers=None):
    """Weighted residual [markers (3 per observed marker) / sigma_x ; forces / sigma_F]."""
    sel = fr.mask if markers is None else (fr.mask & markers)
    d = exp.misfit(sol.u, fr, sel) / exp.sigma_x
    f = (sol.force - fr.force) / exp.sigma_force(fr.force)
    return np.concatenate([d.ravel(), f])


def parameter_vectors(mesh, E, nu, u):
    """d(K_e u_e)/d log E_e and d(K_e u_e)/d logit(2 nu_e) at fixed u, per element (n, 12) each."""
    ue = mesh.element_vectors(u)
    return parameter_vectors_of(np.einsum("nij,nj->ni", mesh.KG, ue), np.einsum("nij,nj->ni", mesh.KH, ue), E, nu)


def parameter_vectors_of(KGu, KHu, E, nu):
    """parameter_vectors from K^G_e u_e and K^H_e u_e (n, 12); vE = K_e u_e itself."""
    n = len(KGu)
    nu_ = np.asarray(nu, float)
    c = np.broadcast_to(E / ((1 + nu_) * (1 - 2 * nu_)), (n,))
    nu_ = np.broadcast_to(nu_, (n,))
    vE = c[:, None] * (KGu + nu_[:, None] * KHu)                    # dK_e/dlogE u_e = K_e u_e
    dc = c * (1 + 4 * nu_) / ((1 + nu_) * (1 - 2 * nu_))
    vN = (dc[:, None] * (KGu + nu_[:, None] * KHu) + c[:, None] * KHu) * (nu_ * (1 - 2 * nu_))[:, None]
    return vE, vN


def jacobian(body, exp, fr, sol, E, nu, markers=None, homogeneous=False):
    """d residual / d q (rows as `residual`), q = (log E, logit 2 nu) per element (or the two
    homogeneous values when `homogeneous`), by the adjoint of R_f^T K R_f y = rhs."""
    mesh = body.mesh
    n = mesh.n_elements
    sel = fr.mask if markers is None else (fr.mask & markers)
    red, lu, K = sol.reduction, sol.lu, sol.K
    rows = (3 * np.nonzero(sel)[0][:, None] + np.arange(3)).ravel()
    SR = (exp.S[rows] @ red.Rf).toarray()                          # (3m, nf)
    W = -(red.Rf @ lu.solve(SR.T)) / exp.sigma_x                    # du/dq_j = -Rf A^-1 Rf^T K_j u
    cols = [W]
    for d, a, sF in zip(fr.discs, sol.active, exp.sigma_force(fr.force)):
        ac = np.zeros(3 * mesh.n_vertices)
        ac.reshape(-1, 3)[a] = d.axis
        wF = ac - red.Rf @ lu.solve(red.Rf.T @ (K @ ac))            # dF/dq_j = wF^T K_j u
        cols.append((wF / sF)[:, None])
    Wall = np.hstack(cols)                                          # (3V, O)
    vE, vN = parameter_vectors(mesh, E, nu, sol.u)
    m3 = W.shape[1]
    if homogeneous:
        gE = np.bincount(mesh.dofs.ravel(), vE.ravel(), minlength=3 * mesh.n_vertices)
        gN = np.bincount(mesh.dofs.ravel(), vN.ravel(), minlength=3 * mesh.n_vertices)
        J = np.stack([Wall.T @ gE, Wall.T @ gN], axis=1)
    else:
        Wd = Wall[mesh.dofs]                                        # (n, 12, O)
        J = np.concatenate([np.einsum("nko,nk->on", Wd, vE), np.einsum("nko,nk->on", Wd, vN)], axis=1)
    J[:m3] = exp.project_rows(J[:m3], sel)
    return J


@dataclass
class LMResult:
    q: np.ndarray
    cost: float
    data_cost: float
    iterations: int
    seconds: float
    solutions: list            # per frame LinearSolution at q
    resolution: np.ndarray | None = None    # (2n,) diag of the data's share of q (`resolution`)


def resolution(A, J):
    """diag((A + J^T J)^-1 J^T J): the share of each fitted parameter that the data set, the rest
    being the regularizer's (the model resolution matrix; 1 = fully determined, 0 = prior only; with
    a non-diagonal A single entries can dip slightly below 0, the sum is the effective number of
    parameters the data determine).
    By Woodbury, R = A^-1 J^T (I + J A^-1 J^T)^-1 J, so only len(J) sparse solves with A."""
    X = factorize(sp.csc_matrix(A)).solve(J.T)                     # (2n, m)
    Y = np.linalg.solve(np.eye(len(J)) + J @ X, J)                 # (m, 2n)
    return np.einsum("km,mk->k", X, Y)


def regularizer(L, gamma, gamma_nu, ridge, n):
    """The sparse quadratic form of gamma ||L p||^2 (E and nu parts) plus a small ridge to q_ref."""
    LtL = (L.T @ L).tocsr()
    return sp.block_diag([gamma * LtL + ridge * sp.eye(n), gamma_nu * LtL + ridge * sp.eye(n)]).tocsc()


def fit_example(body, exp, frames, q0, q_ref, gamma, gamma_nu=None, ridge=1e-3, markers=None,
                max_iter=30, tol=1e-5, active=None, resolve=True):
    """Levenberg-Marquardt on one example (frames of one experiment sharing one parameter field);
    `resolve`: also the data's share of each parameter at the fit (`resolution`)."""
    t0 = time.time()
    n = body.mesh.n_elements
    gamma_nu = 10 * gamma if gamma_nu is None else gamma_nu
    A = regularizer(body.L, gamma, gamma_nu, ridge, n)
    lo = np.concatenate([q_ref[:n] - Q_E_SPAN, np.full(n, Q_NU_BOUNDS[0])])
    hi = np.concatenate([q_ref[:n] + Q_E_SPAN, np.full(n, Q_NU_BOUNDS[1])])
    if active is None:
        E, nu = params(q0, n)
        active = [forward(body, exp, fr, E, nu).active for fr in frames]

    def evaluate(q, jac):
        E, nu = params(q, n)
        sols, rs, Js = [], [], []
        for fr, act in zip(frames, active):
            s = forward(body, exp, fr, E, nu, active=act)
            sols.append(s)
            rs.append(residual(exp, fr, s, markers))
            if jac:
                Js.append(jacobian(body, exp, fr, s, E, nu, markers))
        r = np.concatenate(rs)
        dq = q - q_ref
        cost = 0.5 * float(r @ r) + 0.5 * float(dq @ (A @ dq))
        return cost, r, (np.vstack(Js) if jac else None), sols

    q = np.clip(np.asarray(q0, float), lo, hi)
    cost, r, J, sols = evaluate(q, True)
    mu = 1e-3 * max(1.0, float(np.mean(np.einsum("ij,ij->j", J, J))))
    it = 0
    for it in range(1, max_iter + 1):
        g = J.T @ r + A @ (q - q_ref)
        step = None
        for _ in range(12):
            B = (A + mu * sp.eye(2 * n)).tocsc()
            lu = factorize(B)
            Bg = lu.solve(g)
            BJt = lu.solve(J.T)
            C = np.eye(len(r)) + J @ BJt
            dq = -(Bg - BJt @ np.linalg.solve(C, J @ Bg))           # (B + J^T J)^-1 g by Woodbury
            qn = np.clip(q + dq, lo, hi)
            cn, rn, _, sn = evaluate(qn, False)
            if cn < cost:
                step = (qn, cn)
                mu = max(mu / 3.0, 1e-9)
                break
            mu *= 4.0
        if step is None:
            break
        rel = (cost - step[1]) / max(cost, 1e-300)
        q, cost = step
        cost, r, J, sols = evaluate(q, True)
        if rel < tol or np.abs(dq).max() < 1e-4:
            break
    return LMResult(q, cost, 0.5 * float(r @ r), it, time.time() - t0, sols,
                    resolution(A, J) if resolve else None)
