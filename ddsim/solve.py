"""Newton's method with line search for static equilibrium (minimum of the total energy)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla


class SolveError(RuntimeError):
    pass


CHORD_TOL_FACTOR = 1e-3    # chord steps continue to this fraction of the tolerance (see _newton_chord)
CHORD_SLOW = 0.1           # a chord step that cuts the gradient by less than this factor is the last one


@dataclass
class NewtonInfo:
    iterations: int
    energy: float
    grad_norm: float
    converged: bool
    regularized: int = 0


def factorize(H):
    """Sparse LU of the (symmetric) Hessian; SuperLU with the symmetric-friendly ordering."""
    return spla.splu(sp.csc_matrix(H), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                     options={"SymmetricMode": True})


def _backtrack(fun, y, step, E, g, gn):
    """Armijo backtracking along `step`: (t, fun(y + t step)); t < 1e-10 when it fails."""
    t, slope = 1.0, float(step @ g)
    roundoff = 1e-13 * max(1.0, abs(E))
    while True:
        out = fun(y + t * step)
        En, gn_ = out[0], out[1]
        if En <= E + 1e-4 * t * slope:
            break
        # near the minimum the energy stops resolving progress: judge by the gradient then
        if abs(En - E) <= roundoff and np.abs(gn_).max() < gn:
            break
        t *= 0.5
        if t < 1e-10:
            break
    return t, out


def _descent_step(H, g, mu, gn, label):
    """Newton step -(H + mu D)^-1 g, mu raised (x4, from 1e-8) until the factor exists and the step
    descends: (step, its factorization, mu, regularizations added)."""
    diag = np.abs(H.diagonal()) + 1e-12
    for regs in range(30):
        try:
            fac = factorize(H if mu == 0 else H + sp.diags(mu * diag))
            d = -fac.solve(g)
            if np.all(np.isfinite(d)) and d @ g < -1e-14 * np.linalg.norm(d) * np.linalg.norm(g):
                return d, fac, mu, regs
        except RuntimeError:        # singular factor
            pass
        mu = max(4 * mu, 1e-8)
    raise SolveError(f"{label}: no descent direction found (|g| = {gn:.3e})")


def _cap(d, max_step):
    """d scaled down to a max-norm of max_step (m), if it is longer."""
    if max_step is not None:
        m = np.abs(d).max()
        if m > max_step:
            d = d * (max_step / m)
    return d


def newton(fun, y0, tol=1e-8, max_iter=200, max_step=None, label="", grad=None):
    """Minimize fun(y) -> (E, g, H). Newton steps, regularized (H + mu D) where H is not
    positive definite along the step, backtracking (Armijo) line search on E.

    tol: max-norm of the gradient (force units, N). max_step: cap on the max-norm of a step (m).
    grad: optional y -> (E, g) without the Hessian; with it the line search evaluates no Hessians
    and, once a Newton step was taken unregularized, the next steps reuse its factorization
    (chord steps) while each at least halves the gradient - near the solution that costs a
    gradient instead of a Hessian assembly and a factorization per step.
    """
    if grad is not None:
        # where the chord variant does not converge, the plain one from the same start decides
        try:
            y, info = _newton_chord(fun, grad, y0, tol, max_iter, max_step, label)
            if info.converged:
                return y, info
        except SolveError:
            pass
    y = np.array(y0, dtype=float)
    E, g, H = fun(y)
    reg_count, mu = 0, 0.0
    for it in range(max_iter):
        gn = float(np.abs(g).max()) if g.size else 0.0
        if gn < tol:
            return y, NewtonInfo(it, E, gn, True, reg_count)
        step, _, mu, regs = _descent_step(H, g, mu, gn, label)
        reg_count += regs
        step = _cap(step, max_step)
        t, (En, gn_, Hn) = _backtrack(fun, y, step, E, g, gn)
        if t < 1e-10:
            if gn < 100 * tol:
                return y, NewtonInfo(it, E, gn, True, reg_count)
            if mu == 0:
                mu = 1e-6
                continue
            raise SolveError(f"{label}: line search failed (|g| = {gn:.3e})")
        y, E, g, H = y + t * step, En, gn_, Hn
        mu = mu * 0.1 if mu > 1e-8 else 0.0
    gn = float(np.abs(g).max())
    return y, NewtonInfo(max_iter, E, gn, gn < tol, reg_count)


def _newton_chord(fun, grad, y0, tol, max_iter, max_step, label):
    """newton() with Hessian-free line searches and chord steps (see newton)."""
    y = np.array(y0, dtype=float)
    E, g, H = fun(y)
    reg_count, mu, lu = 0, 0.0, None
    chordal = False                         # y came from a chord step

    for it in range(max_iter):
        gn = float(np.abs(g).max()) if g.size else 0.0
        # a Newton step lands far below tol (quadratic convergence); chord steps converge linearly
        # and would stop just below it, so they go on to CHORD_TOL_FACTOR tol while they contract:
        # the solution (and a fit's objective through it) is as accurate as Newton's
        if gn < tol and (not chordal or gn < CHORD_TOL_FACTOR * tol):
            return y, NewtonInfo(it, E, gn, True, reg_count)
        if lu is not None:                  # chord step: the last factorization, if it still contracts
            d = _cap(-lu.solve(g), max_step)
            slope = float(d @ g)
            if np.all(np.isfinite(d)) and slope < 0:
                Ec, gc = grad(y + d)
                gcn = float(np.abs(gc).max())
                if (Ec <= E + 1e-4 * slope or abs(Ec - E) <= 1e-13 * max(1.0, abs(E))) and gcn <= 0.5 * gn:
                    y, E, g, H, chordal = y + d, Ec, gc, None, True
                    if gcn > CHORD_SLOW * gn:
                        # linear convergence at this rate takes many gradients where a fresh
                        # Newton step (quadratic) takes one Hessian: refresh it next
                        lu = None
                    continue
            lu = None
            if gn < tol:
                return y, NewtonInfo(it, E, gn, True, reg_count)
        if H is None:
            E, g, H = fun(y)
            gn = float(np.abs(g).max())
            if gn < tol and not chordal:
                return y, NewtonInfo(it, E, gn, True, reg_count)
        step, fac, mu, regs = _descent_step(H, g, mu, gn, label)
        reg_count += regs
        step = _cap(step, max_step)
        unregularized = mu == 0
        t, (En, gn_) = _backtrack(grad, y, step, E, g, gn)
        if t < 1e-10:
            if gn < 100 * tol:
                return y, NewtonInfo(it, E, gn, True, reg_count)
            if mu == 0:
                mu = 1e-6
                continue
            raise SolveError(f"{label}: line search failed (|g| = {gn:.3e})")
        y, E, g, H, chordal = y + t * step, En, gn_, None, False
        lu = fac if (unregularized and t == 1.0) else None
        mu = mu * 0.1 if mu > 1e-8 else 0.0
    gn = float(np.abs(g).max())
    return y, NewtonInfo(max_iter, E, gn, gn < tol, reg_count)
