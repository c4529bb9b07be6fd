"""Nonlinear static solves: the data-driven model (strain-dependent per-element linear materials,
notes ch. 4) and the homogeneous compressible Neo-Hookean baseline, both under incremental loading
with the same supports and disc contact as the linear fit (the contact set is the linear solve's).

The data-driven model's parameters are secant ones: each example was fitted as x = K(p)^-1 F + x0
from rest, so a state u is in equilibrium when K(p(eps(u))) u = F with p(eps) the strain-space
interpolant; at the examples' own strains this reproduces them. It is solved by Newton with the
exact (non-symmetric) tangent, which includes the RBF's strain derivatives, and a line search on
the residual.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg as spla

from ddsim.solve import SolveError, factorize, newton
from ddsim.tissue import bc, neohookean as nh, rbf
from ddsim.tissue.linear import parameter_vectors, params


@dataclass
class Solution:
    u: np.ndarray           # (V, 3)
    force: np.ndarray       # per disc (N)
    iterations: int
    extra: dict


def _rows(X, exp, fr, active, scale=1.0):
    """Supports plus the disc rows with their prescribed displacements scaled (one load increment)."""
    rows = exp.base
    for d, a in zip(fr.discs, active):
        r = d.rows(X, a)
        rows = rows + bc.Rows(r.vertices, r.directions, r.values * scale)
    return rows


def contact_force(f, fr, active):
    return np.array([bc.disc_force(f, a, d.axis) for d, a in zip(fr.discs, active)])


def _feature_matrix(mesh):
    """Bf (n, 6, 12): the notes' strain vector [exx, eyy, ezz, exy, exz, eyz] = Bf u_e (cached)."""
    Bf = getattr(mesh, "_Bf", None)
    if Bf is None:
        Bf = mesh.B.copy()
        Bf[:, 3:] *= 0.5
        mesh._Bf = Bf
    return Bf


class DataDrivenState:
    """The data-driven model at a displacement u: internal forces K(p(eps(u))) u (notes ch. 4: each
    element's linear material looked up at its current strain) and the exact tangent
    d/du = K + sum_e (dK_e u_e / dp_e)(dp_e / deps_e)(deps_e / du_e) as an operator (not symmetric)."""

    def __init__(self, mesh, model: rbf.RBFModel, u):
        n = mesh.n_elements
        self.mesh = mesh
        q, dq = rbf.evaluate_gradient(model, mesh.strain(u))          # (n, 2), (n, 2, 6)
        E, nu = params(q.T.ravel(), n)
        self.E, self.nu = E, nu
        self.K = mesh.stiffness(E, nu)
        vE, vN = parameter_vectors(mesh, E, nu, u)
        self.f = np.bincount(mesh.dofs.ravel(), vE.ravel(), minlength=3 * mesh.n_vertices)   # K_e u_e = vE
        Bf = _feature_matrix(mesh)
        self.vE, self.vN = vE, vN
        self.gE = np.einsum("nj,njk->nk", dq[:, 0], Bf)
        self.gN = np.einsum("nj,njk->nk", dq[:, 1], Bf)

    def tangent_apply(self, w):
        """(d f / d u) w for w (3V,)."""
        mesh = self.mesh
        we = np.asarray(w).reshape(-1)[mesh.dofs]
        extra = self.vE * np.einsum("nk,nk->n", self.gE, we)[:, None] + self.vN * np.einsum("nk,nk->n", self.gN, we)[:, None]
        return self.K @ w + np.bincount(mesh.dofs.ravel(), extra.ravel(), minlength=3 * mesh.n_vertices)

    def tangent_matrix(self):
        Ke = self.mesh.element_stiffness(self.E, self.nu)
        Te = Ke + self.vE[:, :, None] * self.gE[:, None, :] + self.vN[:, :, None] * self.gN[:, None, :]
        return self.mesh.assemble(Te)


def solve_data_driven(body, exp, fr, model: rbf.RBFModel, active, n_steps=1, max_iter=40, tol=1e-3,
                      u0=None, max_halvings=10):
    """Equilibrium K(p(eps(u))) u = F of the data-driven model (notes ch. 4) with the disc's
    prescribed displacement applied in `n_steps` increments, each solved by Newton on the reduced
    coordinates with the exact tangent (the RBF's strain derivatives) and a backtracking line
    search on the residual norm (the interpolant is only piecewise smooth: kinks at the samples and
    where the clip to the samples' range starts, so convergence is superlinear only at the end).
    Start: `u0`, e.g. the linear solve at the small-strain parameters. Converged when the Newton
    step is below `tol` times the largest displacement; otherwise the last iterate is returned with
    `converged` False.
    """
    mesh = body.mesh
    V = mesh.n_vertices
    u = np.zeros(3 * V) if u0 is None else np.asarray(u0, float).ravel().copy()
    total = halvings = direct = 0
    converged = True
    step_rel = 0.0
    st = None
    history = []
    for k in range(1, n_steps + 1):
        red = bc.reduction(V, _rows(body.X, exp, fr, active, k / n_steps))
        Rf, RfT = red.Rf, red.Rf.T.tocsr()
        y = RfT @ u
        u = red.u_g + Rf @ y
        st = DataDrivenState(mesh, model, u)
        r = RfT @ st.f
        done = False
        for it in range(max_iter):
            total += 1
            try:        # the tangent is not symmetric, but its pivots are those of a stiffness
                dy = -factorize((RfT @ st.tangent_matrix() @ Rf).tocsc()).solve(r)
            except RuntimeError as err:
                raise SolveError(f"{exp.name} frame {fr.index}: singular data-driven tangent ({err})")
            if not np.all(np.isfinite(dy)):
                dy = -spla.splu((RfT @ st.tangent_matrix() @ Rf).tocsc()).solve(r)
                direct += 1
            step_rel = float(np.abs(Rf @ dy).max()) / max(float(np.abs(u).max()), 1e-12)
            rn = float(np.linalg.norm(r))
            alpha, accepted = 1.0, False
            for _ in range(max_halvings + 1):
                yn = y + alpha * dy
                un = red.u_g + Rf @ yn
                sn = DataDrivenState(mesh, model, un)
                rnew = RfT @ sn.f
                if np.linalg.norm(rnew) <= (1 - 1e-4 * alpha) * rn or alpha * step_rel <= tol:
                    accepted = True
                    break
                alpha *= 0.5
                halvings += 1
            history.append((rn, alpha, step_rel))
            if not accepted:
                break
            y, u, st, r = yn, un, sn, rnew
            if step_rel <= tol:
                done = True
                break
        converged &= done
    return Solution(u.reshape(-1, 3), contact_force(st.f, fr, active), total,
                    {"converged": bool(converged), "last_step_rel": step_rel, "halvings": halvings,
                     "pivoted_solves": direct, "residual_N": float(np.linalg.norm(RfT @ st.f)), "history": history})


def solve_neohookean(body, exp, fr, mu, lam, active, n_steps=4, u0=None, tol_rel=1e-9):
    """Incremental loading with Newton (ddsim.solve.newton) on the reduced coordinates."""
    mesh = body.mesh
    V = mesh.n_vertices
    X = body.X.ravel()
    u = np.zeros(3 * V) if u0 is None else np.asarray(u0, float).ravel().copy()
    scale = max(abs(mu), abs(lam)) * float(mesh.vol.sum()) ** (1 / 3) * 1e-3
    its = 0
    for k in range(1, n_steps + 1):
        red = bc.reduction(V, _rows(body.X, exp, fr, active, k / n_steps))
        Rf = red.Rf

        def fun(y, red=red, Rf=Rf):
            x = X + red.u_g + Rf @ y
            E, g, H = nh.energy_grad_hess(mesh, mu, lam, x)
            if not np.isfinite(E):
                return np.inf, np.zeros(len(y)), None
            return E, Rf.T @ g, (Rf.T @ H @ Rf).tocsc()

        y0 = Rf.T @ u
        y, info = newton(fun, y0, tol=tol_rel * scale + 1e-10, max_iter=60, max_step=0.2 * body.size,
                         label=f"{exp.name} frame {fr.index}")
        u = red.u_g + Rf @ y
        its += info.iterations
    x = X + u
    _, g, H = nh.energy_grad_hess(mesh, mu, lam, x)
    return Solution(u.reshape(-1, 3), contact_force(g, fr, active), its,
                    {"reduction": red, "g": g, "H": H})


def neohookean_jacobian(body, exp, fr, sol, mu, lam, active, markers=None):
    """d residual / d (log mu, log lambda) by direct sensitivities (two solves)."""
    mesh = body.mesh
    red, H = sol.extra["reduction"], sol.extra["H"]
    x = body.X.ravel() + sol.u.ravel()
    gmu, glam = nh.parameter_gradients(mesh, x)
    C = np.stack([mu * gmu, lam * glam], axis=1)             # dg/dlog(theta)
    lu = factorize((red.Rf.T @ H @ red.Rf).tocsc())
    du = -(red.Rf @ lu.solve(red.Rf.T @ C))                  # (3V, 2)
    sel = fr.mask if markers is None else (fr.mask & markers)
    rows = (3 * np.nonzero(sel)[0][:, None] + np.arange(3)).ravel()
    dm = exp.project_rows(exp.S[rows] @ du, sel) / exp.sigma_x
    dF = []
    for d, a, sF in zip(fr.discs, active, exp.sigma_force(fr.force)):
        ac = np.zeros(3 * mesh.n_vertices)
        ac.reshape(-1, 3)[a] = d.axis
        dF.append((ac @ (C + H @ du)) / sF)
    return np.vstack([dm, np.array(dF).reshape(-1, 2)])
