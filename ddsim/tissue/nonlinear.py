"""Nonlinear static solves: the data-driven model (strain-dependent per-element linear materials,
notes ch. 4) and the homogeneous compressible Neo-Hookean baseline, both under incremental loading
with the same supports and disc contact as the linear fit (the contact set is the linear solve's).

The data-driven model's parameters are secant ones: each example was fitted as x = K(p)^-1 F + x0
from rest, so a state u is in equilibrium when K(p(eps(u))) u = F with p(eps) the strain-space
interpolant; at the examples' own strains this reproduces them. It is solved by Newton with the
exact (non-symmetric) tangent, which includes the RBF's strain derivatives, and a line search on
the residual; where that and load bisection stall (the bare interpolant folds), by continuation
from the constant-form interpolant of the same samples. From the linear start, Newton is preceded
by an Anderson-accelerated fixed point on the linear start's own factorization, which usually
leaves Newton one tangent to confirm convergence.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ddsim import sparse
from ddsim.solve import factorize, newton
from ddsim.tissue import bc, neohookean as nh, rbf
from ddsim.tissue.linear import parameter_vectors_of, params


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


def _stacked_operators(mesh):
    """[Bf_e; K^G_e; K^H_e] (n, 30, 12), so that a state's strain and both stiffness products with
    u_e are one batched matmul (cached)."""
    S = getattr(mesh, "_BKGH", None)
    if S is None:
        S = mesh._BKGH = np.concatenate([_feature_matrix(mesh), mesh.KG, mesh.KH], axis=1)
    return S


def _strain_products(mesh, u):
    """(eps_e, K^G_e u_e, K^H_e u_e) per element, (n, 6), (n, 12), (n, 12): one batched matmul."""
    BKu = (_stacked_operators(mesh) @ mesh.element_vectors(u)[:, :, None])[:, :, 0]
    return BKu[:, :6], BKu[:, 6:18], BKu[:, 18:]


class DataDrivenState:
    """The data-driven model at a displacement u: internal forces K(p(eps(u))) u (notes ch. 4: each
    element's linear material looked up at its current strain) and the exact tangent
    d/du = K + sum_e (dK_e u_e / dp_e)(dp_e / deps_e)(deps_e / du_e) as an operator (not symmetric)."""

    def __init__(self, mesh, model: rbf.RBFModel, u):
        n = mesh.n_elements
        self.mesh, self.model, self.u = mesh, model, np.asarray(u, float).ravel()
        # f = sum_e K_e u_e element by element: the line search's trial states need f alone, so the
        # global K (and the RBF's strain gradient) wait until a tangent is asked for
        self.eps, self._KGu, self._KHu = _strain_products(mesh, self.u)
        self._dist = rbf.distances(model, self.eps)          # kept for the gradient if a tangent is asked for
        q = rbf.evaluate(model, self.eps, self._dist)                       # (n, 2)
        self.E, self.nu = params(q.T.ravel(), n)
        self._c = self.E / ((1 + self.nu) * (1 - 2 * self.nu))
        self.f = self._forces(self._KGu, self._KHu)
        self._parts = None
        self._K = None

    def _forces(self, KGw, KHw):
        """sum_e K_e w_e at this state's parameters from K^G_e w_e and K^H_e w_e."""
        return np.bincount(self.mesh.dofs.ravel(), (self._c[:, None] * (KGw + self.nu[:, None] * KHw)).ravel(),
                           minlength=3 * self.mesh.n_vertices)

    @property
    def K(self):
        if self._K is None:
            self._K = self.mesh.stiffness(self.E, self.nu)
        return self._K

    def _tangent_parts(self):
        """(vE, vN, gE, gN): dK_e u_e / dp_e and dp_e / du_e per element (only when a tangent is needed:
        the line search's trial states need the forces alone)."""
        if self._parts is None:
            _, dq = rbf.evaluate_gradient(self.model, self.eps, self._dist)  # (n, 2, 6)
            Bf = _feature_matrix(self.mesh)
            vE, vN = parameter_vectors_of(self._KGu, self._KHu, self.E, self.nu)
            g = dq @ Bf                                                         # (n, 2, 12)
            self._parts = (vE, vN, g[:, 0], g[:, 1])
        return self._parts

    def tangent_apply(self, w):
        """(d f / d u) w for w (3V,)."""
        mesh = self.mesh
        vE, vN, gE, gN = self._tangent_parts()
        we = np.asarray(w).reshape(-1)[mesh.dofs]
        extra = vE * np.einsum("nk,nk->n", gE, we)[:, None] + vN * np.einsum("nk,nk->n", gN, we)[:, None]
        # K w element by element unless K is assembled already: a few products (the Krylov step's) cost
        # less than the assembly
        Kw = self._K @ w if self._K is not None else self._forces(*_strain_products(mesh, w)[1:])
        return Kw + np.bincount(mesh.dofs.ravel(), extra.ravel(), minlength=3 * mesh.n_vertices)

    def tangent_matrix(self):
        vE, vN, gE, gN = self._tangent_parts()
        T = self.mesh.assemble(np.stack([vE, vN], axis=2) @ np.stack([gE, gN], axis=1))    # (n, 12, 2) @ (n, 2, 12)
        T.data += self.K.data           # the same pattern (TetMesh.pattern): no sparse addition
        return T


def _tangent_solve(T, r, red):
    """(R_f^T T R_f)^-1 r, and the factorization's solve for other right-hand sides (the chord check
    of `_newton_increment`). The reduced pattern is the same at every iteration, so it is analysed
    at the reduction's first tangent (`red.pattern`) and each tangent costs a numeric factorization
    only (ddsim.sparse). A pivot too small for the diagonal order (perturbed, or no finite answer)
    falls back to SuperLU with partial pivoting, whose failure (singular) raises RuntimeError, as
    does a tangent with non-finite entries. (Sharing the analysis with the linear start's K was
    tried: it made every linear solve ~2 ms dearer, the linear model's and the fits' included.)"""
    A = red.RfT @ T @ red.Rf
    if not np.all(np.isfinite(A.data)):     # a diverged trial state; SuperLU would pivot on NaN
        raise RuntimeError("the tangent has non-finite entries")
    try:
        if getattr(red, "pattern", None) is None:
            red.pattern = sparse.Pattern(red.structure(T), slots=1, symmetric=True)
        fac = red.pattern.factor(A, red.pattern.slots - 1)      # the linear start's K keeps slot 0
        x = fac.solve(r)
        if fac.perturbed == 0 and np.all(np.isfinite(x)):
            return x, fac.solve
    except RuntimeError:        # PARDISO's own failure: the pivoting LU below decides
        pass
    lu = spla.splu(sp.csc_matrix(A))
    return lu.solve(r), lu.solve


CHORD_RANGE = 30.0      # the chord check starts once the last Newton step is within this many tol


def _chord_step(mesh, model, red, u, y, r, solve, tol):
    """Near the solution the last tangent's factorization gives the next Newton step to first order
    (a chord step: one back-substitution). When that step is already below `tol` and lowers the
    residual it is taken as the last one, which saves the tangent and factorization that would
    only confirm convergence. Returns (u, state, step_rel) after the step, or None."""
    dc = -solve(r)
    step_rel = float(np.abs(red.Rf @ dc).max()) / max(float(np.abs(u).max()), 1e-12)
    if step_rel > tol:
        return None
    uc = red.u_g + red.Rf @ (y + dc)
    sc = DataDrivenState(mesh, model, uc)
    if np.linalg.norm(red.RfT @ sc.f) > (1 - 1e-4) * np.linalg.norm(r):
        return None
    return uc, sc, step_rel


ANDERSON_DEPTH = 5      # the start's Anderson mixing keeps this many past steps
ANDERSON_MIX = 0.5      # ... and takes this share of each chord step: the data-driven stiffness is
                        # above K0's where it stiffens, so a full chord step overshoots there
ANDERSON_STEPS = 30
ANDERSON_STALL = 3      # ... and stops after this many steps without a lower residual
ANDERSON_TOL = 0.1      # ... or once its step is below this fraction of the Newton tolerance
STALLED_NEWTON = 2      # Newton iterations allowed after a stalled start before the plain start
KRYLOV_ITER = 10        # GMRES iterations allowed for the inexact Newton step after a converged start
KRYLOV_FORCING = 0.1    # ... whose preconditioned linearized residual must fall to this share


def _anderson_start(mesh, model, red, y, st, r, solve, tol, stats):
    """The fixed point y = y - A0^-1 r(y) on the linear start's factorization A0 (K at the
    small-strain parameters, already factored), accelerated by Anderson mixing (type II, the last
    ANDERSON_DEPTH steps, damped by ANDERSON_MIX): each step costs one state and one
    back-substitution, against a tangent's assembly and factorization. It brings a cold start near
    the solution, where Newton then confirms convergence in one tangent; it stops when its step is
    below ANDERSON_TOL * tol of the largest displacement (done: its last state), or stalls (the
    lowest residual seen). Returns (y, u, state, r, done)."""
    Rf, RfT = red.Rf, red.RfT
    u = red.u_g + Rf @ y
    best = (float(np.linalg.norm(r)), y, u, st, r)
    g = -solve(r)
    dY, dG = [], []
    stall = 0
    for _ in range(ANDERSON_STEPS):
        if float(np.abs(Rf @ g).max()) <= ANDERSON_TOL * tol * max(float(np.abs(u).max()), 1e-12):
            return y, u, st, r, True
        yn = y + ANDERSON_MIX * g
        if dG:
            Gm, Ym = np.array(dG).T, np.array(dY).T
            gamma = np.linalg.lstsq(Gm, g, rcond=None)[0]
            yn = yn - (Ym + ANDERSON_MIX * Gm) @ gamma
        un = red.u_g + Rf @ yn
        sn = DataDrivenState(mesh, model, un)
        rn = RfT @ sn.f
        gn = -solve(rn)
        if not np.all(np.isfinite(gn)):
            break
        dY.append(yn - y)
        dG.append(gn - g)
        if len(dY) > ANDERSON_DEPTH:
            dY.pop(0)
            dG.pop(0)
        y, u, st, r, g = yn, un, sn, rn, gn
        stats["start_steps"] += 1
        norm = float(np.linalg.norm(r))
        if norm < best[0]:
            best, stall = (norm, y, u, st, r), 0
        else:
            stall += 1
            if stall >= ANDERSON_STALL:
                break
    return (*best[1:], False)


def _gmres(apply, solve, r, rtol, max_iter):
    """dy with ||A0^-1 (r + T dy)|| <= rtol ||A0^-1 r|| by GMRES on the left-preconditioned system
    A0^-1 T dy = -A0^-1 r (Saad and Schultz 1986), T = `apply`, A0^-1 = `solve`: the residual in
    displacement (the step's own units), where scipy's gmres tests forces. Returns (dy, iterations)
    or (None, iterations) when max_iter did not reach rtol."""
    b = -solve(r)
    beta = float(np.linalg.norm(b))
    if beta == 0.0:
        return np.zeros_like(r), 0
    V = [b / beta]
    H = np.zeros((max_iter + 1, max_iter))
    for k in range(max_iter):
        w = solve(apply(V[k]))
        for i, v in enumerate(V):            # modified Gram-Schmidt
            H[i, k] = v @ w
            w = w - H[i, k] * v
        H[k + 1, k] = np.linalg.norm(w)
        e1 = np.zeros(k + 2)
        e1[0] = beta
        z = np.linalg.lstsq(H[:k + 2, :k + 1], e1, rcond=None)[0]
        res = float(np.linalg.norm(H[:k + 2, :k + 1] @ z - e1))
        if res <= rtol * beta or H[k + 1, k] <= 1e-14 * beta:
            return np.array(V[:k + 1]).T @ z, k + 1
        V.append(w / H[k + 1, k])
    return None, max_iter


def _krylov_step(mesh, model, red, u, y, st, r, solve, tol, stats):
    """The Newton step after a converged start as an inexact Newton step (Dembo, Eisenstat and
    Steihaug 1982): `_gmres` on the matrix-free tangent, preconditioned by the start's
    factorization A0, to KRYLOV_FORCING. A0^-1 T is not the identity there (on the bench box the
    Newton step is 2-4x the chord step A0^-1 r), but GMRES needs 2-4 tangent products and
    back-substitutions, against the tangent's assembly and factorization. The step is taken, as
    Newton's, when it is below `tol` and lowers the residual. Returns (u, state) after it, or None
    (Newton with the factored tangent decides)."""
    Rf, RfT = red.Rf, red.RfT
    dy, it = _gmres(lambda v: RfT @ st.tangent_apply(Rf @ v), solve, r, KRYLOV_FORCING, KRYLOV_ITER)
    stats["krylov_iterations"] += it
    if dy is None or not np.all(np.isfinite(dy)):
        return None
    step_rel = float(np.abs(Rf @ dy).max()) / max(float(np.abs(u).max()), 1e-12)
    if step_rel > tol:
        return None
    un = red.u_g + Rf @ (y + dy)
    sn = DataDrivenState(mesh, model, un)
    if np.linalg.norm(RfT @ sn.f) > (1 - 1e-4) * np.linalg.norm(r):
        return None
    stats["last_step_rel"] = step_rel
    stats["krylov_steps"] += 1
    return un, sn


def _newton_increment(mesh, model, red, u, tol, max_iter, max_halvings, stats, start_solve=None):
    """Newton on one load level (the rows of `red`) from u, backtracking on the residual norm;
    `start_solve`: the linear start's factorization on the same reduction, for `_anderson_start`.
    Returns (u, state, converged)."""
    Rf, RfT = red.Rf, red.RfT
    y = RfT @ u
    u = red.u_g + Rf @ y
    st = DataDrivenState(mesh, model, u)
    r = RfT @ st.f
    if start_solve is not None and ANDERSON_STEPS > 0:
        y, u, st, r, done = _anderson_start(mesh, model, red, y, st, r, start_solve, tol, stats)
        if done and KRYLOV_ITER > 0:
            step = _krylov_step(mesh, model, red, u, y, st, r, start_solve, tol, stats)
            if step is not None:
                return step[0], step[1], True
        if not done:
            stats["start_stalled"] += 1
            # it stalled, often beside a kink of the interpolant where Newton's line search crawls:
            # a short Newton from there, else the caller's Newton from the linear start
            max_iter = min(max_iter, STALLED_NEWTON)
    solve, step_rel = None, np.inf
    for _ in range(max_iter):
        # a chord step below tol needs the last step to have been near it (convergence is linear)
        if solve is not None and step_rel <= CHORD_RANGE * tol:
            chord = _chord_step(mesh, model, red, u, y, r, solve, tol)
            if chord is not None:
                stats["chord_steps"] += 1
                stats["last_step_rel"] = chord[2]
                return chord[0], chord[1], True
        stats["iterations"] += 1
        try:        # not symmetric, but its pivots are those of a stiffness
            dy, solve = _tangent_solve(st.tangent_matrix(), r, red)
            dy = -dy
        except RuntimeError:
            return u, st, False
        step_rel = float(np.abs(Rf @ dy).max()) / max(float(np.abs(u).max()), 1e-12)
        stats["last_step_rel"] = step_rel
        rn = float(np.linalg.norm(r))
        alpha = 1.0
        for _ in range(max_halvings + 1):
            yn = y + alpha * dy
            un = red.u_g + Rf @ yn
            sn = DataDrivenState(mesh, model, un)
            rnew = RfT @ sn.f
            if np.linalg.norm(rnew) <= (1 - 1e-4 * alpha) * rn:
                break
            alpha *= 0.5
            stats["halvings"] += 1
        else:
            return u, st, step_rel <= tol          # no decrease along the Newton direction: stalled
        y, u, st, r = yn, un, sn, rnew
        if step_rel <= tol and alpha == 1.0:
            return u, st, True
    return u, st, False


def _load_bisection(mesh, model, red_at, tol, max_iter, max_halvings, min_increment, budget, stats, dlam):
    """Incremental loading from rest in increments `dlam`: a stalled increment is halved (down to
    `min_increment`) and retried from the last converged level, a converged one lets the next
    grow. Returns (u, state, converged) of the last increment tried."""
    lam = 0.0
    u_ok = np.zeros(3 * mesh.n_vertices)
    u, st = u_ok, None
    while lam < 1.0 and stats["iterations"] < budget:
        target = min(1.0, lam + dlam)
        u, st, ok = _newton_increment(mesh, model, red_at(target), u_ok, tol, max_iter, max_halvings, stats)
        if ok:
            lam, u_ok = target, u
            dlam = min(2 * dlam, 1.0)
        else:
            stats["cutbacks"] += 1
            # half of the increment that failed: after a doubled dlam overshot the full load, halving
            # dlam itself would retry the very same target
            dlam = 0.5 * (target - lam)
            if dlam < min_increment:
                break
    return u, st, lam >= 1.0


def _solve_form(mesh, model, red_at, u0, n_steps, tol, max_iter, max_halvings, min_increment, budget, stats,
                start_solve=None):
    """One interpolant's equilibrium: Newton on the whole load from u0 (when given), else or when it
    stalls the load bisection. Returns (u, state, converged); u is the full-load Newton's last
    iterate when neither converged (its residual only went down from u0)."""
    converged, u_full = False, None
    if u0 is not None:
        started = stats["start_steps"]
        u, st, converged = _newton_increment(mesh, model, red_at(1.0), u0, tol, max_iter, max_halvings, stats,
                                             start_solve)
        if not converged and stats["start_steps"] > started:
            # the accelerated start can end where Newton's line search stalls (a kink of the interpolant
            # between it and the solution): Newton from u0 itself before the load bisection
            u, st, converged = _newton_increment(mesh, model, red_at(1.0), u0, tol, max_iter, max_halvings, stats)
        u_full = u
    if not converged:
        dlam = 1.0 / max(1, n_steps if u0 is None else 2)
        u, st, converged = _load_bisection(mesh, model, red_at, tol, max_iter, max_halvings, min_increment, budget,
                                           stats, dlam)
        if not converged and u_full is not None:
            u, st = u_full, None
    return u, st, converged


def _continuation(mesh, model, red_at, u0, n_steps, tol, max_iter, max_halvings, min_increment, stats,
                  levels, level_budget):
    """Equilibrium of `model` reached through the interpolants blend(constant form, model, t) at
    t = levels: each level solved (`_solve_form`, at most `level_budget` iterations) from the last
    level's state, converged or not, so that a fold of the branch in t is jumped over. The
    constant form has no fold below the samples and each level interpolates the same samples, so
    the states of neighbouring levels are near. Returns (u, state, converged) of the last level."""
    const = rbf.constant_form(model)
    u, st, ok = u0, None, False
    for t in levels:
        m = model if t >= 1.0 else rbf.blend(const, model, t)
        u, st, ok = _solve_form(mesh, m, red_at, u, n_steps, tol, max_iter, max_halvings, min_increment,
                                stats["iterations"] + level_budget, stats)
    return u, st, ok


CONTINUATION_LEVELS = tuple(np.linspace(0.0, 1.0, 11))


def start_parameters(model: rbf.RBFModel, n):
    """(E, nu) per element of the model at zero strain: the linear start's material (stage.Simulator),
    whose factorization the Anderson start and the Krylov step reuse."""
    return params(rbf.evaluate(model, np.zeros((n, 6))).T.ravel(), n)


def solve_data_driven(body, exp, fr, model: rbf.RBFModel, active, n_steps=1, max_iter=25, tol=1e-3,
                      u0=None, max_halvings=6, min_increment=1 / 64, budget=200,
                      continuation=CONTINUATION_LEVELS, level_budget=60, linear=None):
    """Equilibrium K(p(eps(u))) u = F of the data-driven model (notes ch. 4) under the disc's
    prescribed displacement, by Newton on the reduced coordinates with the exact tangent (the RBF's
    strain derivatives) and a backtracking line search on the residual norm. Incremental loading:
    first the whole load from `u0` (e.g. the linear solve at the small-strain parameters) when
    given, else `n_steps` increments; an increment whose Newton stalls is halved (down to
    `min_increment` of the load) and retried from the last converged level, a converged one lets
    the next grow again. The interpolant is only piecewise smooth (kinks at the samples and where
    the clip to the samples' range starts) and a secant law can fold, hence the line search and
    the bisection. If both stall and the model is the bare form, the solve is repeated along
    `continuation`, from the constant-form interpolant of the same samples (t = 0) to the model
    (t = 1), each level from the last (`_continuation`; () turns it off). Converged when the full
    Newton step of the model itself is below `tol` times the largest displacement; otherwise the
    first full-load Newton's last iterate (of the attempt from `u0`, else of the last increment
    tried) is returned with `converged` False. `linear`: the bc.LinearSolution of the same active
    set (as `u0` usually is): the full load's Newton reuses its reduction, and with `u0` starts
    from the Anderson-accelerated fixed point on its factorization (`_anderson_start`; a stalled
    start gets STALLED_NEWTON iterations, then Newton from `u0` itself); a converged start's
    confirming Newton step is the inexact one of `_krylov_step` on the same factorization, the
    factored tangent's where that fails."""
    mesh = body.mesh
    V = mesh.n_vertices
    stats = {"iterations": 0, "halvings": 0, "last_step_rel": 0.0, "cutbacks": 0, "continuation": False,
             "chord_steps": 0, "start_steps": 0, "start_stalled": 0,
             "krylov_steps": 0, "krylov_iterations": 0}
    reds = {}
    start_solve = None
    if linear is not None:
        red = linear.reduction
        red.RfT = red.Rf.T.tocsr()
        reds[1.0] = red
        if u0 is not None:
            start_solve = linear.lu.solve

    def red_at(lam):
        if lam not in reds:
            red = bc.reduction(V, _rows(body.X, exp, fr, active, lam))
            red.RfT = red.Rf.T.tocsr()
            reds[lam] = red
        return reds[lam]

    u0 = None if u0 is None else np.asarray(u0, float).ravel()
    args = (tol, max_iter, max_halvings, min_increment)
    u, st, converged = _solve_form(mesh, model, red_at, u0, n_steps, *args, budget, stats, start_solve)
    if not converged and len(continuation) and model.const is None and rbf.constant_form(model) is not None:
        last_step = stats["last_step_rel"]
        uc, stc, converged = _continuation(mesh, model, red_at, u0, n_steps, *args, stats, continuation, level_budget)
        stats["continuation"] = True
        if converged:
            u, st = uc, stc
        else:       # the iterate returned is the first attempt's: so is its last step
            stats["last_step_rel"] = last_step
    if st is None or not converged:
        st = DataDrivenState(mesh, model, u)
    red = red_at(1.0) if converged else None
    residual = float(np.linalg.norm(red.RfT @ st.f)) if red is not None else float("nan")
    return Solution(u.reshape(-1, 3), contact_force(st.f, fr, active), stats["iterations"],
                    {"converged": bool(converged), "residual_N": residual, **stats})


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
