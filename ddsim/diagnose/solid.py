"""Stage `diagnose` for solid specimens (soft tissue, Bickel et al. 2009, notes ch. 4).

1. Baseline: homogeneous linear elasticity (E, nu), eq. (3)/(4), with the fitter's supports and
   disc contact (ddsim.tissue), fitted by Levenberg-Marquardt to the markers and probe forces of
   every touching frame of the fitting pokes (it covers no candidate cause). Option
   `solid.baseline: neo_hookean`: the homogeneous compressible Neo-Hookean instead (Newton per frame,
   contact sets held), with NH-based extensions (ball scaling mu, lambda; stiffening a mu s^2 / 4);
   measured not to lower the nulls' stiffening gain (docs/diagnose.md), so not the default.
2. Residuals per marker and per frame (plots: a map on the surface markers, force vs depth).
3. Candidates, each a real model change with one extra parameter, neutral at zero:
   - heterogeneity: E x k inside a ball (centre, radius from a scan), k free;
   - strain_stiffening: E_e = E (1 + a |eps_e|^2) per element from its current strain (a secant
     law, solved by Newton with its exact tangent), a >= 0 free;
   - force_sensor_offset: a constant bias b (N) on the probe force.
   Score statistic of each on the current residuals (the heterogeneity's over a scan of balls,
   Bonferroni-corrected); the significant ones are fitted and compared by held-out error, leave
   one poke out (the ball's place is chosen again in each fold from the training pokes), and by
   BIC; a cause is kept when its gain is significant against the noise (ddsim.diagnose.compare).
   Greedy, at most max_findings (where a round keeps two causes, both orders are followed and the
   better-predicting path is kept: search); `none` when nothing is kept.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy import stats

from ddsim import sparse
from ddsim.diagnose.fitting import log
from ddsim.solve import factorize
from ddsim.tissue import bc, linear as lin, nonlinear as nl, regions, stage

CANDIDATES = ("heterogeneity", "strain_stiffening", "force_sensor_offset")
DESCRIPTIONS = {
    "heterogeneity": "a ball of stiffness k E (centre, radius from a scan of the residuals), k free",
    "strain_stiffening": "E_e = E (1 + a |eps_e|^2) from each element's current linear strain (secant law), a >= 0 free",
    "force_sensor_offset": "a constant bias b (N) added to the simulated probe force",
}
# min_gain: the cloth's 0.15 on either baseline, for nine pokes or more (effect-free worlds gain
# 3-8% on a 3 x 3 grid, hidden stiffening 19-34%); on five pokes the nulls' stiffening gained
# 21-30% and the bar was 0.3 (docs/diagnose.md, "Poke design and thresholds")
BASELINES = ("linear", "neo_hookean")
MIN_GAIN = 0.15
LOCALIZED = {"heterogeneity"}       # causes whose held-out gain is weighed by noise_z
Z_NAMES = {"paired": "paired over frames", "noise": "against the noise"}
MAX_BRANCHES = 2                    # causes kept in one round whose orders are each followed (search)
FEW_POKES = 9                       # fewer fitting pokes than a 3 x 3 grid: leave-one-poke-out is weak
DEFAULTS = {"alpha": 1e-3, "min_gain": None, "z": 2.5, "max_findings": 2, "bootstrap": 400, "seed": 0,
            "solid": {"baseline": "linear", "scan_radius_m": [0.015, 0.025], "scan_spacing_m": 0.01, "max_iter": 12,
                      "cv_iter": 3, "top_balls": 2, "depth_sigma_factor": 1.0, "candidates": list(CANDIDATES),
                      "followup_pokes": 3, "followup_spacing_m": 0.015, "followup_min_bic_drop": 10.0,
                      "followup_rounds": 0}}   # followup_rounds: read by the DAG (ddsim.config.followup_rounds)
BOUNDS = {"log_E": (0.0, np.log(1e9)), "logit_2nu": lin.Q_NU_BOUNDS, "log_k": (np.log(0.2), np.log(30.0)),
          "a": (0.0, 1e4), "b_N": (-5.0, 5.0)}
PARAM = {"heterogeneity": "log_k", "strain_stiffening": "a", "force_sensor_offset": "b_N"}
VOIGT_W = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])   # |eps|_F^2 = sum w eps_v^2 (tensor shears)


def settings(cfg):
    """The diagnose block's shared keys and its `solid:` sub-block over DEFAULTS (cloth keys ignored)."""
    cfg = cfg or {}
    out = {k: cfg.get(k, v) for k, v in DEFAULTS.items() if k != "solid"}
    out["solid"] = {**DEFAULTS["solid"], **(cfg.get("solid") or {})}
    if out["solid"]["baseline"] not in BASELINES:
        raise ValueError(f"diagnose.solid.baseline: {out['solid']['baseline']!r} is not one of {', '.join(BASELINES)}")
    if out["min_gain"] is None:
        out["min_gain"] = MIN_GAIN
    unknown = sorted(set(out["solid"]["candidates"]) - set(CANDIDATES))
    if unknown:
        raise ValueError(f"diagnose.solid.candidates: {unknown[0]!r} is not one of {', '.join(CANDIDATES)}")
    return out


# --- the model ------------------------------------------------------------------------------------

@dataclass
class Spec:
    """theta = [log E, logit 2nu, one parameter per added cause in `causes` order]; `ball` =
    (centre (3,), radius, element fractions (n,)) of the heterogeneity."""
    theta: np.ndarray
    causes: tuple = ()
    ball: tuple | None = None
    model: str = "linear"               # the baseline material: "linear" or "neo_hookean"

    def names(self):
        return ["log_E", "logit_2nu"] + [PARAM[c] for c in self.causes]

    def get(self, cause, default=0.0):
        return float(self.theta[2 + self.causes.index(cause)]) if cause in self.causes else default

    def extend(self, cause, value=0.0, ball=None):
        return Spec(np.append(self.theta, value), self.causes + (cause,), ball if ball is not None else self.ball,
                    self.model)

    def bounds(self):
        b = np.array([BOUNDS[n] for n in self.names()], float)
        return b[:, 0], b[:, 1]

    def to_json(self):
        E, nu = lin.params(self.theta[:2], 1)
        out = {"E_Pa": float(E[0]), "nu": float(nu[0])}
        if self.model == "neo_hookean":
            mu, lam = lame(E[0], nu[0])
            out.update({"mu_Pa": float(mu), "lambda_Pa": float(lam)})
        if "heterogeneity" in self.causes:
            out.update({"stiffness_factor": float(np.exp(self.get("heterogeneity"))),
                        "center_m": [float(c) for c in self.ball[0]], "radius_m": float(self.ball[1])})
        if "strain_stiffening" in self.causes:
            out["stiffening_a"] = self.get("strain_stiffening")
        if "force_sensor_offset" in self.causes:
            out["force_offset_N"] = self.get("force_sensor_offset")
        return out


@dataclass
class FrameSol:
    u: np.ndarray           # (V, 3)
    force: np.ndarray       # per disc (N), the bias included
    red: bc.Reduction
    lu: object              # LU of the reduced tangent
    T: sp.csr_matrix        # full tangent d f / d u
    vE: np.ndarray          # (n, 12) d(f_e)/d log E_e
    vN: np.ndarray          # (n, 12) d(f_e)/d logit 2nu
    q: np.ndarray           # (n,) |eps_e|^2
    mult: np.ndarray        # (n,) 1 + a q_e
    va: np.ndarray          # (n, 12) d(f_e)/d a (the stiffening parameter)
    iterations: int = 0


def _state(mesh, E0, nu, a, u):
    """Internal forces f = sum_e E_e(u) K^_e u_e of the secant law E_e = E0_e (1 + a q_e(u)) and
    the pieces of its tangent."""
    # the strain and both stiffness products in one batched matmul (einsum took a tenth of a diagnosis)
    eps, KGu, KHu = nl._strain_products(mesh, u)
    q = np.einsum("nk,k,nk->n", eps, VOIGT_W, eps)
    mult = 1.0 + a * q
    E = E0 * mult
    vE, vN = lin.parameter_vectors_of(KGu, KHu, E, np.full(len(E), nu))
    f = np.bincount(mesh.dofs.ravel(), vE.ravel(), minlength=3 * mesh.n_vertices)
    return eps, q, mult, E, vE, vN, f


def _tangent(mesh, E, nu, a, mult, eps, vE):
    """K(E) + sum_e vE_e (d log E_e / d u_e): the secant law's exact tangent (not symmetric)."""
    K = mesh.stiffness(E, nu)
    if a == 0.0:
        return K
    g = (2 * a / mult)[:, None] * (eps * VOIGT_W)                      # d log E / d eps (n, 6)
    gE = np.einsum("nj,njk->nk", g, nl._feature_matrix(mesh))          # (n, 12)
    T = mesh.assemble(vE[:, :, None] * gE[:, None, :])
    T.data += K.data
    return T


def element_moduli(spec: Spec, n):
    E, nu = lin.params(spec.theta[:2], 1)
    E0 = np.full(n, float(E[0]))
    if "heterogeneity" in spec.causes:
        E0 = E0 * (1.0 + (np.exp(spec.get("heterogeneity")) - 1.0) * spec.ball[2])
    return E0, float(nu[0])


def _lu(A, symmetric):
    A = sp.csc_matrix(A)
    return factorize(A) if symmetric else spla.splu(A, permc_spec="MMD_AT_PLUS_A")


def _newton_factors(mesh, red, symmetric):
    """A factorization function for one Newton solve's reduced tangents, all on one analysis of the
    reduction's structure (ddsim.sparse: PARDISO's numeric factorization only; SuperLU, with
    partial pivoting when not symmetric, took a third of a stiffening diagnosis). Each solve gets
    its own Pattern: its last factorization stays in FrameSol for the adjoint while other solves
    use the same reduction. A perturbed pivot or a PARDISO failure falls back to `_lu`."""
    P = None

    def factor(A):
        nonlocal P
        try:
            if P is None:
                S = getattr(red, "_structure", None)
                if S is None:
                    S = red._structure = red.structure(mesh.pattern)
                P = sparse.Pattern(S, slots=1, symmetric=True)
            f = P.factor(A)
            if f.perturbed == 0:
                return f
        except RuntimeError:
            pass
        return _lu(A, symmetric)
    return factor


# --- the Neo-Hookean baseline ----------------------------------------------------------------------
#   psi = mu/2 (s + a s^2 / 2) + lambda/2 (ln J)^2,  s = I1 - 3 - 2 ln J  (>= 0, 0 at rest)
# a = 0: the compressible Neo-Hookean of ddsim.tissue.neohookean (mu/2 (I1 - 3) - mu ln J = mu/2 s);
# a > 0: a material stiffening on the same invariant (the quadratic term of any convex stiffening
# law g(s) with g(0) = g'(0) = 0, e.g. the exponential of Fung/Bickel); mu, lambda per element
# (the heterogeneity's ball scales both). The energy is linear in (mu, lambda) at fixed a.

def lame(E, nu):
    """(mu, lambda) of the small-strain (E, nu): the Neo-Hookean's linearization at rest."""
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def nh_state(mesh, mu, lam, a, x, hessian=True):
    """Energy, element forces and their parameter derivatives, and the Hessian at positions x
    (3V,): dict with psi (total), f (3V,), fe, fmu, flam, fa (n, 12: d f_e / d mu_e, / d lambda_e,
    / d a at the element's own mu), H (sparse, symmetric) or None; None when an element inverts."""
    from ddsim.tissue import neohookean as nh
    n = mesh.n_elements
    F = nh.deformation_gradient(mesh, x)
    J = np.linalg.det(F)
    if np.any(J <= 0):
        return None
    mu = np.broadcast_to(np.asarray(mu, float), (n,))
    lam = np.broadcast_to(np.asarray(lam, float), (n,))
    lnJ = np.log(J)
    Fi = np.linalg.inv(F)
    FiT = np.swapaxes(Fi, 1, 2)
    s = np.einsum("nij,nij->n", F, F) - 3.0 - 2.0 * lnJ
    psi = float(np.sum(mesh.vol * (0.5 * mu * (s + 0.5 * a * s ** 2) + 0.5 * lam * lnJ ** 2)))
    D = F - FiT                                                    # (1/2) ds/dF
    g1 = 1.0 + a * s

    def forces(P):
        return (mesh.vol[:, None, None] * np.einsum("nij,naj->nai", P, mesh.grads)).reshape(n, 12)

    fmu = forces(g1[:, None, None] * D)
    flam = forces(lnJ[:, None, None] * FiT)
    fa = forces((mu * s)[:, None, None] * D)
    fe = mu[:, None] * fmu + lam[:, None] * flam
    f = np.bincount(mesh.dofs.ravel(), fe.ravel(), minlength=3 * mesh.n_vertices)
    out = {"psi": psi, "f": f, "fe": fe, "fmu": fmu, "flam": flam, "fa": fa, "H": None}
    if hessian:
        # dP/dF = mu (1 + a s) (I + Fi_jk Fi_li) + 2 a mu D (x) D + lam (FiT (x) FiT - ln J Fi_jk Fi_li)
        FF = np.einsum("njk,nli->nijkl", Fi, Fi).reshape(n, 9, 9)
        Dv, Tv = D.reshape(n, 9), FiT.reshape(n, 9)
        c = mu * g1
        A = (c[:, None, None] * np.eye(9)[None] + (c - lam * lnJ)[:, None, None] * FF
             + (2 * a * mu)[:, None, None] * np.einsum("ni,nj->nij", Dv, Dv)
             + lam[:, None, None] * np.einsum("ni,nj->nij", Tv, Tv))
        G = nh._dF_dx(mesh)
        out["H"] = mesh.assemble(mesh.vol[:, None, None] * np.matmul(np.swapaxes(G, 1, 2), np.matmul(A, G)))
    return out


def element_lame(spec: Spec, n):
    E0, nu = element_moduli(spec, n)
    mu, lam = lame(E0, nu)
    return mu, lam, nu


def solve_frame_nh(body, e, fr, spec: Spec, active, u0, red, tol=1e-9, max_iter=30):
    """Equilibrium of one frame under the Neo-Hookean (+ stiffening) material with the frame's
    contact set held: Newton on the reduced coordinates with an Armijo line search on the energy,
    from u0 (else the linear state at the same small-strain moduli)."""
    mesh = body.mesh
    X = body.X.ravel()
    mu, lam, nu = element_lame(spec, mesh.n_elements)
    a = spec.get("strain_stiffening")
    Rf, RfT = red.Rf, red.RfT
    if u0 is None:
        E0, _ = element_moduli(spec, mesh.n_elements)
        A, rhs = red.reduce(mesh.stiffness(E0, nu))
        y = _lu(A, True).solve(rhs)
    else:
        y = RfT @ np.asarray(u0, float).ravel()
    u = red.u_g + Rf @ y
    st = nh_state(mesh, mu, lam, a, X + u)
    t_, it = 1.0, 0
    while st is None and t_ > 1e-3:             # the linear start inverted an element: scale it back
        t_ *= 0.5
        y = t_ * y
        u = red.u_g + Rf @ y
        st = nh_state(mesh, mu, lam, a, X + u)
    if st is None:
        raise RuntimeError(f"{e.name} frame {fr.index}: no non-inverted start")
    newton_lu = _newton_factors(mesh, red, True)
    while True:
        g = RfT @ st["f"]
        lu = newton_lu(RfT @ st["H"] @ Rf)
        if it >= max_iter:
            break
        dy = -lu.solve(g)
        step = float(np.abs(dy).max()) / max(float(np.abs(u).max()), 1e-12)
        if step < tol:
            break
        slope, t = float(g @ dy), 1.0
        for _ in range(30):
            yn = y + t * dy
            sn = nh_state(mesh, mu, lam, a, X + red.u_g + Rf @ yn, hessian=False)
            if sn is not None and (sn["psi"] <= st["psi"] + 1e-4 * t * slope
                                   or abs(sn["psi"] - st["psi"]) <= 1e-13 * abs(st["psi"])):
                break
            t *= 0.5
        y = yn
        u = red.u_g + Rf @ y
        st = nh_state(mesh, mu, lam, a, X + u)
        it += 1
        if step * t < tol:
            g = RfT @ st["f"]
            lu = newton_lu(RfT @ st["H"] @ Rf)
            break
    # d f_e / d logit 2nu at fixed E: nu = sigmoid(q) / 2, mu = E / (2 (1 + nu)), lambda = E nu / ((1 + nu)(1 - 2 nu))
    dnu = nu * (1 - 2 * nu)
    dlmu = -1.0 / (1 + nu)
    dllam = 1.0 / nu - 1.0 / (1 + nu) + 2.0 / (1 - 2 * nu)
    vN = dnu * (dlmu * mu[:, None] * st["fmu"] + dllam * lam[:, None] * st["flam"])
    force = nl.contact_force(st["f"], fr, active) + spec.get("force_sensor_offset")
    n = mesh.n_elements
    return FrameSol(u.reshape(-1, 3), force, red, lu, st["H"], st["fe"], vN, np.zeros(n), np.ones(n), st["fa"], it)

def frame_reduction(body, e, fr, active):
    """The reduction of one frame's support and disc rows, with R_f^T kept for the solves."""
    red = bc.reduction(body.mesh.n_vertices, nl._rows(body.X, e, fr, active, 1.0))
    red.RfT = red.Rf.T.tocsr()
    return red


def solve_frame(body, e, fr, spec: Spec, active, u0=None, red=None, tol=1e-10, max_iter=30):
    """Equilibrium of one frame under the spec's material with the frame's contact set held:
    linear (one solve) or the secant stiffening law by Newton from u0 (else the linear state)."""
    mesh = body.mesh
    E0, nu = element_moduli(spec, mesh.n_elements)
    a = spec.get("strain_stiffening")
    if red is None:
        red = frame_reduction(body, e, fr, active)
    if spec.model == "neo_hookean":
        return solve_frame_nh(body, e, fr, spec, active, u0, red, max_iter=max_iter)
    RfT = red.RfT
    u, newton_lu = None, None
    if u0 is not None and a != 0.0:
        u = red.u_g + red.Rf @ (RfT @ np.asarray(u0, float).ravel())
    it = 0
    while True:
        if u is None:                            # the linear state: K(E0) u = 0 with the rows
            K = mesh.stiffness(E0, nu)
            A, rhs = red.reduce(K)
            lu = _lu(A, True)
            u = red.u_g + red.Rf @ lu.solve(rhs)
            if a == 0.0:
                eps, q, mult, E, vE, vN, f = _state(mesh, E0, nu, a, u)
                T = K
                break
        eps, q, mult, E, vE, vN, f = _state(mesh, E0, nu, a, u)
        T = _tangent(mesh, E, nu, a, mult, eps, vE)
        newton_lu = newton_lu or _newton_factors(mesh, red, False)
        lu = newton_lu(RfT @ T @ red.Rf)
        if it >= max_iter:
            break
        r = RfT @ f
        dy = -lu.solve(r)
        step = float(np.abs(dy).max()) / max(float(np.abs(u).max()), 1e-12)
        t, rn = 1.0, float(np.linalg.norm(r))
        for _ in range(8):                       # backtracking on the residual norm
            un = u + t * (red.Rf @ dy)
            if np.linalg.norm(RfT @ _state(mesh, E0, nu, a, un)[-1]) <= (1 - 1e-4 * t) * rn or rn == 0:
                break
            t *= 0.5
        u = un
        it += 1
        if step * t < tol:
            eps, q, mult, E, vE, vN, f = _state(mesh, E0, nu, a, u)
            T = _tangent(mesh, E, nu, a, mult, eps, vE)
            lu = newton_lu(RfT @ T @ red.Rf)
            break
    force = nl.contact_force(f, fr, active) + spec.get("force_sensor_offset")
    return FrameSol(u.reshape(-1, 3), force, red, lu, T, vE, vN, q, mult, vE * (q / mult)[:, None], it)


def response(body, e, fr, sol: FrameSol, active, dF):
    """d residual / d p for parameters p whose direct internal-force derivatives are the columns
    of dF (3V, k): du = -Rf A^-1 Rf^T dF (implicit function theorem), markers S du / sigma_x,
    forces a^T (T du + dF) / sigma_F (a: the disc's active dofs along its axis)."""
    Rf = sol.red.Rf
    du = -(Rf @ sol.lu.solve(np.asarray(Rf.T @ dF)))
    rows = (3 * np.nonzero(fr.mask)[0][:, None] + np.arange(3)).ravel()
    dm = e.project_rows(np.asarray(e.S[rows] @ du), fr.mask) / e.sigma_x
    df = sol.T @ du + dF
    out = [dm]
    for d, act, sF in zip(fr.discs, active, e.sigma_force(fr.force)):
        ac = np.zeros(3 * body.mesh.n_vertices)
        ac.reshape(-1, 3)[act] = d.axis
        out.append((ac @ df)[None] / sF)
    return np.vstack(out)


def adjoint(body, e, fr, sol: FrameSol, active):
    """W (3V, O) with d residual / d p = W^T dF for any direct internal-force derivative dF: the
    adjoint of `response` (one transposed solve per observation row, not per parameter: the
    scan has hundreds of parameters, a frame ~100 rows)."""
    Rf = sol.red.Rf
    rows = (3 * np.nonzero(fr.mask)[0][:, None] + np.arange(3)).ravel()
    SR = np.asarray((e.S[rows] @ Rf).todense())                           # (3m, nf)
    cols = [-(Rf @ sol.lu.solve(np.ascontiguousarray(SR.T), trans="T")) / e.sigma_x]
    for d, act, sF in zip(fr.discs, active, e.sigma_force(fr.force)):
        ac = np.zeros(3 * body.mesh.n_vertices)
        ac.reshape(-1, 3)[act] = d.axis
        cols.append(((ac - Rf @ sol.lu.solve(Rf.T @ (sol.T.T @ ac), trans="T")) / sF)[:, None])
    return np.hstack(cols), fr.mask


def element_columns(body, e, fr, sol, active):
    """G (O, n): d residual / d log E_e per element at the state (marker rows slide-projected)."""
    W, sel = adjoint(body, e, fr, sol, active)
    G = np.einsum("nko,nk->on", W[body.mesh.dofs], sol.vE)
    m3 = 3 * int(sel.sum())
    G[:m3] = e.project_rows(G[:m3], sel)
    return G


def _scatter(mesh, v, weights):
    """sum_e v_e w_e (3V, k) for per-element vectors v (n, 12) and weights (n, k)."""
    k = weights.shape[1]
    M = sp.csr_matrix((v.ravel(), (mesh.dofs.ravel(), np.repeat(np.arange(mesh.n_elements), 12))),
                      shape=(3 * mesh.n_vertices, mesh.n_elements))
    return np.asarray(M @ weights).reshape(-1, k)


def parameter_forces(body, spec: Spec, sol: FrameSol):
    """Direct internal-force derivatives (3V, p) of the spec's parameters at the state (the
    offset's column is zero: it enters the force rows only, see evaluate)."""
    mesh = body.mesh
    n = mesh.n_elements
    w = [np.ones(n)]                                                    # log E scales every E_e
    for c in spec.causes:
        if c == "heterogeneity":
            k, frac = np.exp(spec.get("heterogeneity")), spec.ball[2]
            w.append(k * frac / (1.0 + (k - 1.0) * frac))                # d log E_e / d log k
        else:
            w.append(np.zeros(n))                                       # stiffening: below; offset: 0
    F = _scatter(mesh, sol.vE, np.column_stack(w))
    vN = np.bincount(mesh.dofs.ravel(), sol.vN.ravel(), minlength=3 * mesh.n_vertices)
    if "strain_stiffening" in spec.causes:
        j = 1 + spec.causes.index("strain_stiffening")
        F[:, j] = np.bincount(mesh.dofs.ravel(), sol.va.ravel(), minlength=3 * mesh.n_vertices)
    return np.hstack([F[:, :1], vN[:, None], F[:, 1:]])


# --- data ------------------------------------------------------------------------------------

@dataclass
class Data:
    body: object
    exps: list
    active: dict = field(default_factory=dict)      # (experiment, frame index) -> contact set
    cache: dict = field(default_factory=dict)       # (experiment, frame index) -> last u
    reds: dict = field(default_factory=dict)        # (experiment, frame index) -> reduction of its rows
    whiten: dict = field(default_factory=dict)      # (experiment, frame index) -> (n, beta): depth-noise whitening

    def frames(self, names=None):
        return [(e, fr) for e in self.exps if names is None or e.name in names for fr in e.frames]


def find_active(data, spec):
    """Contact sets of every frame from the linear solve's active-set loop at spec's (E, nu)."""
    E, nu = lin.params(spec.theta[:2], 1)
    for e, fr in data.frames():
        key = (e.name, fr.index)
        data.active[key] = act = lin.forward(data.body, e, fr, E[0], nu[0]).active
        data.reds[key] = frame_reduction(data.body, e, fr, act)


def depth_whitening(data, spec, factor):
    """Per frame (n, beta) of the whitening L = I - beta n n^T of the residual under the disc's
    depth noise: the rig locates the disc by shaft markers of the bundle's position noise, so
    each frame's depth is off by ~sigma_d = factor x sigma_x, independently per frame (0.3 mm:
    ~0.35 N at a 6 mm poke, 10-30x the force sensor's noise). Marginalizing a depth offset
    N(0, sigma_d^2) per frame gives the residual covariance I + c c^T (c: the whitened response
    to sigma_d of depth, at spec), whose inverse square root is L, beta = 1 - 1 / sqrt(1 + |c|^2)
    (the same error term as ddsim.tissue.regions' per-frame depth offsets, profiled out here)."""
    data.whiten.clear()
    if factor <= 0:
        return
    for e, fr in data.frames():
        key = (e.name, fr.index)
        r0 = lin.residual(e, fr, solve_frame(data.body, e, fr, spec, data.active[key], red=data.reds[key]))
        data.whiten[key] = depth_direction(data.body, e, fr, spec, data.active[key], factor * e.sigma_x, r0)


def depth_direction(body, e, fr, spec, act, sd, r0):
    """(n, beta) of L = I - beta n n^T for one frame (depth_whitening) from its residual r0 at spec:
    c the residual's change when the disc goes sd deeper; None when nothing changes."""
    moved = replace(fr, discs=[replace(d, tip=d.tip + sd * d.axis) for d in fr.discs])
    c = lin.residual(e, moved, solve_frame(body, e, moved, spec, act, red=frame_reduction(body, e, moved, act))) - r0
    cc = float(c @ c)
    return (c / np.sqrt(cc), 1.0 - 1.0 / np.sqrt(1.0 + cc)) if cc > 0 else None


def _whiten(data, key, r, J=None):
    w = data.whiten.get(key)
    if w is None:
        return r, J
    n, beta = w
    r = r - beta * n * (n @ r)
    if J is not None:
        J = J - beta * np.outer(n, n @ J)
    return r, J


@dataclass
class Eval:
    r: np.ndarray
    J: np.ndarray | None
    rows: list              # (experiment, frame index, row slice)
    sols: dict


def evaluate(data, spec, names=None, jacobian=True, extra=None):
    """Whitened residual [markers / sigma_x; forces / sigma_F] of every frame (of experiments
    `names`), its Jacobian in spec's parameters and, with `extra(sol) -> dF (3V, k)`, the
    response columns of those extra directions (appended to J)."""
    rs, Js, rows, sols, i = [], [], [], {}, 0
    for e, fr in data.frames(names):
        key = (e.name, fr.index)
        act = data.active[key]
        sol = solve_frame(data.body, e, fr, spec, act, u0=data.cache.get(key), red=data.reds[key])
        data.cache[key] = sol.u
        r = lin.residual(e, fr, sol)
        sols[key] = sol
        if not jacobian:
            r, _ = _whiten(data, key, r)
        rows.append((e.name, fr.index, slice(i, i + len(r))))
        i += len(r)
        if jacobian:
            J = response(data.body, e, fr, sol, act, parameter_forces(data.body, spec, sol))
            if "force_sensor_offset" in spec.causes:       # the bias enters the force rows only
                j = 2 + spec.causes.index("force_sensor_offset")
                J[-len(fr.discs):, j] = 1.0 / e.sigma_force(fr.force)
            if extra is not None:
                J = np.hstack([J, extra(e, fr, sol, act)])
            r, J = _whiten(data, key, r, J)
            Js.append(J)
        rs.append(r)
    return Eval(np.concatenate(rs), np.vstack(Js) if jacobian else None, rows, sols)


def lm_fit(data, spec, names=None, max_iter=12, tol=1e-6):
    """Levenberg-Marquardt in spec's few parameters, box-bounded; returns (spec, cost, Eval)."""
    lo, hi = spec.bounds()
    ev = evaluate(data, spec, names)
    cost = float(ev.r @ ev.r)
    mu = 1e-3
    for _ in range(max_iter):
        A, g = ev.J.T @ ev.J, ev.J.T @ ev.r
        D = np.diag(np.maximum(np.diag(A), 1e-12 * max(np.diag(A).max(), 1e-30)))
        done = False
        for _ in range(10):
            th = np.clip(spec.theta - np.linalg.solve(A + mu * D, g), lo, hi)
            trial = replace(spec, theta=th)
            evt = evaluate(data, trial, names)
            ct = float(evt.r @ evt.r)
            if ct < cost:
                rel = (cost - ct) / max(cost, 1e-300)
                spec, ev, cost, mu = trial, evt, ct, max(mu / 3, 1e-9)
                done = rel < tol
                break
            mu *= 4
        else:
            break
        if done:
            break
    return spec, cost, ev


def fit_baseline(data, depth_factor=1.0, model="linear"):
    """Homogeneous (E, nu) of the baseline material: a scale search for E and LM on the linear
    model, the contact sets there; the Neo-Hookean (same small-strain moduli) refitted from it by
    LM; then the depth-noise whitening at the fit and LM again."""
    th0 = lin.q_of(1e4, 0.3, 1)
    spec = Spec(th0, model="linear")
    find_active(data, spec)
    best = None
    for f in (0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0):
        s = Spec(th0 + np.array([np.log(f), 0.0]), model="linear")
        r = evaluate(data, s, jacobian=False).r
        if best is None or r @ r < best[0]:
            best = (float(r @ r), s)
    spec, cost, ev = lm_fit(data, best[1])
    find_active(data, spec)                 # the contact sets at the fitted nu
    data.cache.clear()
    if model != "linear":
        spec, cost, ev = lm_fit(data, replace(spec, model=model))
    depth_whitening(data, spec, depth_factor)
    return lm_fit(data, spec)


# --- screening --------------------------------------------------------------------------------

def scan_balls(body, opts):
    """Candidate balls (centre, radius, fractions): a grid of centres spacing apart over the top
    half of the body, each radius; kept when at least half the ball lies in the body."""
    X, tets = body.X, body.mesh.tets
    P, w = regions.quadrature(X, tets, 2)
    lo, hi = X.min(0), X.max(0)
    h = float(opts["scan_spacing_m"])
    out = []
    for r in opts["scan_radius_m"]:
        xs = np.arange(lo[0] + r, hi[0] - r + 1e-9, h)
        ys = np.arange(lo[1] + r, hi[1] - r + 1e-9, h)
        zs = np.arange(0.5 * (lo[2] + hi[2]), hi[2] - 0.5 * r + 1e-9, h)
        vol = 4 / 3 * np.pi * r ** 3
        for x in xs:
            for y in ys:
                for z in zs:
                    c = np.array([x, y, z])
                    f = regions.inside(P, c, np.full(3, r)).mean(1)
                    if f @ body.mesh.vol >= 0.5 * vol:
                        out.append((c, float(r), f))
    return out


def score(J_cur, r, cols, rows_sel=None):
    """Score (LM) statistic per column of `cols` against the current model (columns J_cur):
    (c_perp . r)^2 / (|c_perp|^2 s^2), s^2 the residual variance."""
    if rows_sel is not None:
        J_cur, r, cols = J_cur[rows_sel], r[rows_sel], cols[rows_sel]
    Q, _ = np.linalg.qr(J_cur)
    P = cols - Q @ (Q.T @ cols)
    pr = r - Q @ (Q.T @ r)
    s2 = float(pr @ pr) / max(len(r) - J_cur.shape[1], 1)
    return (P.T @ pr) ** 2 / np.maximum(np.einsum("ij,ij->j", P, P), 1e-300) / s2


def candidate_columns(data, spec, balls, causes):
    """Current J and r, and the response columns of every candidate direction at spec:
    {cause: (rows, k) columns} (heterogeneity: one per ball)."""
    mesh = data.body.mesh
    F = np.column_stack([b[2] for b in balls]) if balls else np.zeros((mesh.n_elements, 0))

    def extra(e, fr, sol, act):
        W, sel = adjoint(data.body, e, fr, sol, act)
        m3 = 3 * int(sel.sum())
        cols = []
        if "heterogeneity" in causes:
            G = np.einsum("nko,nk->on", W[mesh.dofs], sol.vE)
            G[:m3] = e.project_rows(G[:m3], sel)
            cols.append(G @ F)
        if "strain_stiffening" in causes:          # d r / d a at the current state
            c = np.einsum("nko,nk->o", W[mesh.dofs], sol.va)[:, None]
            c[:m3] = e.project_rows(c[:m3], sel)
            cols.append(c)
        if "force_sensor_offset" in causes:
            col = np.zeros((W.shape[-1], 1))       # (rows, 1); G exists only with heterogeneity
            col[-len(fr.discs):, 0] = 1.0 / e.sigma_force(fr.force)
            cols.append(col)
        return np.hstack(cols)

    ev = evaluate(data, spec, extra=extra)
    p = len(spec.theta)
    J, X = ev.J[:, :p], ev.J[:, p:]
    out, j = {}, 0
    for c in ("heterogeneity", "strain_stiffening", "force_sensor_offset"):
        if c not in causes:
            continue
        k = F.shape[1] if c == "heterogeneity" else 1
        out[c] = X[:, j:j + k].copy()
        j += k
    return ev, J, out


def screen(data, spec, opts, done, balls):
    """Rows {cause, statistic, dof, p_value, ...} of every candidate not yet in the model, and the
    columns for the per-fold ball choice."""
    causes = [c for c in opts["solid"]["candidates"] if c not in done and c not in spec.causes]
    if not causes:
        return [], None
    ev, J, cols = candidate_columns(data, spec, balls, causes)
    rows = []
    for c in causes:
        lm = score(J, ev.r, cols[c])
        k = int(np.argmax(lm))
        n_tests = len(lm)
        p = min(1.0, float(stats.chi2.sf(lm[k], 1)) * n_tests)          # Bonferroni over a scan
        row = {"cause": c, "statistic": float(lm[k]), "dof": 1, "p_value": p, "n_tests": n_tests}
        if c == "heterogeneity":
            row.update({"center_m": balls[k][0].tolist(), "radius_m": balls[k][1]})
        rows.append(row)
    rows.sort(key=lambda r: (r["p_value"], -r["statistic"]))
    return rows, (ev, J, cols)


def extend(spec, cause, ball=None):
    return spec.extend(cause, 0.0, ball)


# --- held out: leave one poke out -------------------------------------------------------------

def _frame_rows(ev, names):
    return np.concatenate([np.arange(s.start, s.stop) for n, _, s in ev.rows if n in names] or [np.zeros(0, int)])


def heldout(data, spec, opts, choose=None):
    """Leave one poke out: the model refitted (LM from the full-data fit, a few iterations) on
    the other pokes and simulated on the held-out one. `choose(train_names) -> spec` picks the
    extension's start for a fold (the heterogeneity ball from the training pokes' scores).
    Returns the per-frame records compare() takes: whitened SSE and its noise expectation (the
    number of rows), marker distances (m), force errors (N); beside them each frame's whitened
    residual (for noise_z)."""
    t0 = time.process_time()
    names = [e.name for e in data.exps]
    frames, residuals, dist, force = [], [], {}, {}
    for k in names:
        train = [n for n in names if n != k]
        s0 = choose(train) if choose is not None else spec
        fitted, _, _ = lm_fit(data, s0, train, max_iter=int(opts["solid"]["cv_iter"]))
        ev = evaluate(data, fitted, [k], jacobian=False)
        e = next(x for x in data.exps if x.name == k)
        for fr in e.frames:
            sl = next(s for n, i, s in ev.rows if n == k and i == fr.index)
            r = ev.r[sl]
            frames.append((k, int(fr.index), float(r @ r), float(len(r))))
            residuals.append(r)
            sol = ev.sols[(k, fr.index)]
            dist.setdefault(k, []).append(stage.frame_errors(e, fr, sol.u))
            force.setdefault(k, []).extend(np.abs(sol.force - fr.force).tolist())
    return {"frames": frames, "residuals": residuals, "dist": {n: np.concatenate(v) for n, v in dist.items()},
            "force": {n: np.asarray(v) for n, v in force.items()}, "seconds": time.process_time() - t0}


def noise_z(before, after):
    """The held-out improvement against what the noise alone gives it. A held-out frame's
    predictions do not depend on its noise, so with delta_f = r_before - r_after (whitened),
    d_f = |r_before|^2 - |r_after|^2 = 2 delta_f . r_before - |delta_f|^2 has, when the change
    explains nothing, mean -|delta_f|^2 and sd 2 sigma |delta_f|: z = sum d_f / (2 sigma
    sqrt(sum |delta_f|^2)), sigma^2 the before model's held-out SSE per row (at least 1: its model
    error counts as noise). Unlike the paired z over frames it is not bounded when a few frames
    carry the whole gain, which is what a localized cause gives."""
    rb, ra = before["residuals"], after["residuals"]
    d = sum(float(b @ b - a @ a) for b, a in zip(rb, ra))
    dd = sum(float((b - a) @ (b - a)) for b, a in zip(rb, ra))
    s2 = max(1.0, sum(float(b @ b) for b in rb) / max(sum(len(b) for b in rb), 1))
    return float(d / (2.0 * np.sqrt(s2 * dd))) if dd > 0 else 0.0


def ball_chooser(data, spec, cols_ev, balls, cause="heterogeneity"):
    """Per fold: the ball of largest score on the training pokes' rows (the place is chosen
    without the held-out poke), as the start of the fold's heterogeneity fit. (Fitting the
    top_balls starts per fold and keeping the lowest training cost, as the full data does, was
    measured and not kept: better on make run's pillow, worse on two finer worlds' inclusions;
    docs/diagnose.md, session 29.)"""
    ev, J, cols = cols_ev

    def choose(train):
        sel = _frame_rows(ev, set(train))
        k = int(np.argmax(score(J, ev.r, cols[cause], sel)))
        return extend(spec, cause, balls[k])
    return choose


# --- the loop -----------------------------------------------------------------------------------

def bic(cost, n_obs, k):
    return float(n_obs * np.log(max(cost, 1e-300) / n_obs) + k * np.log(n_obs))


def test_candidate(data, spec, cost_cur, cur_cv, row, opts, cols_ev, balls, rng, n_obs):
    """Fit one cause's extension on all pokes, cross-validate it, decide (gain, z, BIC)."""
    from ddsim.diagnose import _kept, compare
    cause, t0 = row["cause"], time.process_time()
    if cause == "heterogeneity":
        # the top few balls of the full-data scan are fitted; the lowest cost is the finding
        ev, J, cols = cols_ev
        lm = score(J, ev.r, cols[cause])
        best = None
        for k in np.argsort(-lm)[:int(opts["solid"]["top_balls"])]:
            fitted, cost, _ = lm_fit(data, extend(spec, cause, balls[k]), max_iter=int(opts["solid"]["max_iter"]))
            if best is None or cost < best[1]:
                best = (fitted, cost)
        fitted, cost = best
        choose = ball_chooser(data, spec, cols_ev, balls)
    else:
        fitted, cost, _ = lm_fit(data, extend(spec, cause), max_iter=int(opts["solid"]["max_iter"]))
        choose = None
    fit_seconds = time.process_time() - t0
    cv = heldout(data, fitted if choose is None else spec, opts, choose)
    cmp = compare(cur_cv, cv, opts, rng)
    # a localized cause's gain sits in the few pokes over it, where the paired z over frames is
    # bounded (sqrt(k (n - 1) / (n - k)) for k of n frames): it is weighed against the noise instead
    cmp["z_paired"], cmp["z_noise"] = cmp["z"], noise_z(cur_cv, cv)
    cmp["z_statistic"] = "noise" if cause in LOCALIZED else "paired"
    cmp["z"] = cmp["z_noise"] if cause in LOCALIZED else cmp["z_paired"]
    ev_bic = {"bic_before": bic(cost_cur, n_obs, len(spec.theta)), "bic_after": bic(cost, n_obs, len(fitted.theta))}
    ok = _kept(cmp, ev_bic, opts)
    row.update({"tested": True, "heldout": cmp, **ev_bic, "significant": bool(ok), "threshold_p": float(opts["alpha"]),
                "fit_seconds": fit_seconds, "cv_seconds": cv["seconds"], "parameters": fitted.to_json()})
    log(f"  {cause}: held-out {cmp['before_mm']:.3f} -> {cmp['after_mm']:.3f} mm, "
        f"{cmp['before_N'] or 0:.3f} -> {cmp['after_N'] or 0:.3f} N (gain {cmp['gain']:.1%}, z {cmp['z']:.1f}), "
        f"BIC {ev_bic['bic_before']:.1f} -> {ev_bic['bic_after']:.1f}: {'kept' if ok else 'rejected'} "
        f"({fitted.to_json()})")
    return (cmp["gain"] if ok else -np.inf, cause, fitted, cost, cv, row)


def _heldout_sse(cv):
    return float(sum(f[2] for f in cv["frames"]))


def search(ctx, state):
    """The rounds from `state` on: screen, fit and compare the candidates, keep the best gain, repeat
    (at most max_findings). Where a round keeps more than one cause, each of the first MAX_BRANCHES
    is followed to the end and the path whose final model predicts the held-out pokes best (the
    lowest held-out whitened SSE) is returned; its `alternatives` list the others. Greedy on the
    gain alone, two causes that explain the same pokes (make run's pillow: the stiffening and
    the inclusion) are decided by which is taken first (docs/diagnose.md)."""
    data, opts, balls, rng, n_obs = ctx
    while len(state["findings"]) < int(opts["max_findings"]):
        spec, cost, cur_cv, done = state["spec"], state["cost"], state["cv"], state["done"]
        rows, cols_ev = screen(data, spec, opts, done, balls)
        log("screen: " + ", ".join(f"{r['cause']} {r['statistic']:.1f} (p={r['p_value']:.2g})" for r in rows))
        rounds = state["rounds"] + [{"round": len(state["rounds"]) + 1, "candidates": rows, "alpha": float(opts["alpha"])}]
        results = [test_candidate(data, spec, cost, cur_cv, r, opts, cols_ev, balls, rng, n_obs)
                   for r in rows if r["p_value"] < float(opts["alpha"])]
        unconfirmed = dict(state["unconfirmed"])
        for x in results:        # the last rejected fit of a localized cause, with the model it extended
            if x[1] in LOCALIZED and not np.isfinite(x[0]):
                unconfirmed[x[1]] = (spec, x[2], x[5])
        state = {**state, "rounds": rounds, "unconfirmed": unconfirmed}
        good = sorted((x for x in results if np.isfinite(x[0])), key=lambda x: -x[0])
        if not good:
            break

        def take(x):
            _, cause, fitted, cost_f, cv, row = x
            return {**state, "spec": fitted, "cost": cost_f, "cv": cv, "done": done | {cause},
                    "findings": state["findings"] + [{"cause": cause, "spec": fitted, "row": row, "before": cur_cv,
                                                      "after": cv}]}
        if len(good) == 1 or len(state["findings"]) + 1 >= int(opts["max_findings"]):
            state = take(good[0])
            continue
        paths = []
        for x in good[:MAX_BRANCHES]:
            log(f"branch: {x[1]} first (of {', '.join(g[1] for g in good)}, kept in round {len(rounds)})")
            paths.append(search(ctx, take(x)))
        best = min(paths, key=lambda p: _heldout_sse(p["cv"]))
        alts = [{"path": [f["cause"] for f in p["findings"]], "heldout_whitened_sse": _heldout_sse(p["cv"])}
                for p in paths]
        log("paths: " + ", ".join(f"{'+'.join(a['path'])} {a['heldout_whitened_sse']:.0f}" for a in alts)
            + f": {'+'.join(f['cause'] for f in best['findings'])}")
        return {**best, "alternatives": best.get("alternatives", []) + alts}
    return state


def followup_pokes(data, fitb, exps, unconfirmed, done, opts):
    """Where to poke next to decide a localized cause that was fitted and rejected: the in-sample
    BIC favoured it by at least followup_min_bic_drop, the held-out test did not confirm it
    (ddsim.diagnose.design). None when nothing is unconfirmed."""
    from ddsim.diagnose import design
    so = opts["solid"]
    left = {c: v for c, v in unconfirmed.items() if c not in done
            and v[2]["bic_before"] - v[2]["bic_after"] >= float(so["followup_min_bic_drop"])}
    if not left or int(so["followup_pokes"]) <= 0:
        return None
    cause, (cur, ext, row) = max(left.items(), key=lambda kv: kv[1][2]["bic_before"] - kv[1][2]["bic_after"])
    named = {e.name for e in exps}
    blocks = [b.experiment for b in fitb if b.experiment.get("name") in named]
    sigma_d = float(so["depth_sigma_factor"]) * exps[0].sigma_x
    log(f"follow-up: {cause} unconfirmed (BIC {row['bic_before']:.1f} -> {row['bic_after']:.1f}, held-out gain "
        f"{row['heldout']['gain']:.1%}): scanning poke sites")
    # the ball alone on the current model: where its presence changes the measurements, not where the
    # extension's refitted outside material does (that is what the stiffening, say, also changes)
    ball = cur.extend(cause, ext.get(cause), ext.ball)
    out = design.followup(data.body, exps, blocks, cur, ball, so, sigma_d)
    out.update({"cause": cause, "extension": ext.to_json(), "bic_before": row["bic_before"],
                "bic_after": row["bic_after"], "heldout_gain": row["heldout"]["gain"],
                "heldout_z": row["heldout"]["z"], "min_gain": float(opts["min_gain"]),
                "why": "the in-sample fit favours it but the held-out poke(s) did not confirm it: these pokes "
                       "separate it from the current model the most (add them as fitting pokes and rerun)"})
    log("follow-up pokes: " + ", ".join(f"{p['name']} at {[round(c * 1e3) for c in p['site_m']]} mm "
                                        f"({p['probe_diameter_m'] * 1e3:.0f} mm disc, separation {p['separation']:.0f})"
                                        for p in out["pokes"]) + f" ({out['trials']} trials, {out['seconds']:.1f} s CPU)")
    return out


def design_warnings(n_pokes):
    """What the poke design leaves weak: leave-one-poke-out on fewer than FEW_POKES pokes."""
    if n_pokes >= FEW_POKES:
        return []
    return [f"{n_pokes} fitting pokes: with fewer than {FEW_POKES} (a 3 x 3 grid) a held-out poke has few neighbours "
            f"to be predicted from, and effect-free data gained 21-30% on five (min_gain {MIN_GAIN:g}; "
            "docs/diagnose.md, Solid specimens)"]


def diagnose(bundles, cfg=None, tet_path=None):
    """The solid diagnosis of fitting bundles on the tet mesh at `tet_path`; (doc, ctx)."""
    opts = settings(cfg)
    t_start = time.process_time()
    fitb = [b for b in bundles if b.experiment.get("role", "fit") == "fit"]
    if not fitb:
        raise ValueError("diagnose: no fitting experiment (role: fit) among the bundles")
    body = stage.load_body(tet_path, fitb)
    s = stage.settings({})
    exps = stage.build(fitb, body, s, frames="all")
    if len(exps) < 2:
        raise ValueError(f"diagnose: leave-one-poke-out needs at least two fitting pokes, found {len(exps)}")
    data = Data(body, exps)
    model = opts["solid"]["baseline"]
    warnings = design_warnings(len(exps))
    for w in warnings:
        log("warning: " + w)
    log(f"solid baseline: homogeneous {model} on {len(exps)} pokes, {len(data.frames())} frames, "
        f"{body.mesh.n_elements} elements")
    t0 = time.process_time()
    spec, cost, ev = fit_baseline(data, float(opts["solid"]["depth_sigma_factor"]), model)
    base_spec, base_ev, base_cost = spec, ev, cost
    baseline_seconds = time.process_time() - t0
    log(f"baseline: {spec.to_json()}, whitened SSE {cost:.1f} over {len(ev.r)} rows ({baseline_seconds:.1f} s CPU)")
    n_obs = len(ev.r)
    balls = scan_balls(body, opts["solid"]) if "heterogeneity" in opts["solid"]["candidates"] else []
    rng = np.random.default_rng(int(opts["seed"]))
    cur_cv = heldout(data, spec, opts)
    first_cv = cur_cv
    ctx = (data, opts, balls, rng, n_obs)
    path = search(ctx, {"spec": spec, "cost": cost, "cv": cur_cv, "findings": [], "rounds": [], "done": set(),
                        "unconfirmed": {}})
    spec, cur_cv, findings, rounds = path["spec"], path["cv"], path["findings"], path["rounds"]
    done, unconfirmed = path["done"], path["unconfirmed"]
    final_ev = evaluate(data, spec, jacobian=False)
    follow = followup_pokes(data, fitb, exps, unconfirmed, done, opts)
    doc = {
        "specimen": fitb[0].specimen.get("name", ""), "kind": "solid",
        "baseline": {"model": model, "options": {"homogeneous": True, "linear": model == "linear"}, "covers": [],
                     "parameters": base_spec.to_json(), "fit_seconds": baseline_seconds,
                     "whitened_sse": base_cost, "rows": n_obs},
        "experiments": [e.name for e in exps], "elements": int(body.mesh.n_elements),
        "folds": len(exps), "heldout_scheme": "leave one poke out", "min_gain": float(opts["min_gain"]),
        "robust": {"loss": "squares", "n_downweighted": 0, "downweighted": [], "force_repairs": []},
        "warnings": warnings,
        "findings": [_finding_json(f) for f in findings],
        "result": "none" if not findings else [f["cause"] for f in findings],
        "rounds": rounds,
        "final_model": {"extends": [f["cause"] for f in findings], "parameters": spec.to_json()},
        "followup": follow,
        "paths": path.get("alternatives", []),
        "heldout_error_mm": {"baseline": _rms_all(first_cv["dist"]) * 1e3, "final": _rms_all(cur_cv["dist"]) * 1e3},
        "heldout_error_N": {"baseline": _rms_all(first_cv["force"]), "final": _rms_all(cur_cv["force"])},
        "seconds": time.process_time() - t_start, "seconds_are": "CPU (time.process_time)",
    }
    return doc, {"data": data, "baseline_ev": base_ev, "final_ev": final_ev, "baseline_spec": base_spec,
                 "spec": spec, "findings": findings}


def _rms_all(d):
    v = np.concatenate([np.ravel(x) for x in d.values()]) if d else np.zeros(0)
    return float(np.sqrt(np.mean(v ** 2))) if v.size else 0.0


def _finding_json(f):
    row, cmp, s = f["row"], f["row"]["heldout"], f["spec"]
    out = {"cause": f["cause"],
           "evidence": {"statistic": row["statistic"], "dof": row["dof"], "p_value": row["p_value"],
                        "threshold_p": row["threshold_p"], "z": cmp["z"], "z_statistic": cmp["z_statistic"],
                        "z_paired": cmp["z_paired"], "z_noise": cmp["z_noise"], "bic_before": row["bic_before"],
                        "bic_after": row["bic_after"], "heldout_whitened_sse_before": cmp["before_whitened_sse"],
                        "heldout_whitened_sse_after": cmp["after_whitened_sse"], "n_tests": row["n_tests"]},
           "extended_model": {"adds": DESCRIPTIONS[f["cause"]], "parameters": s.to_json()},
           "heldout_error_before": {"mm": cmp["before_mm"], "N": cmp["before_N"]},
           "heldout_error_after": {"mm": cmp["after_mm"], "N": cmp["after_N"]},
           "gain": cmp["gain"], "gain_ci90": cmp["gain_ci90"], "gain_rms": cmp["gain_rms"],
           "gain_experiments": cmp["experiments"], "fit_seconds": row["fit_seconds"]}
    if f["cause"] == "heterogeneity":
        out["location"] = {"center_m": [float(c) for c in s.ball[0]], "radius_m": float(s.ball[1]),
                           "stiffness_factor": float(np.exp(s.get("heterogeneity")))}
    if f["cause"] == "force_sensor_offset":
        out["offset"] = {"newton": {"probe": s.get("force_sensor_offset")}}
    return out


# --- report ---------------------------------------------------------------------------------------

def plots(plots_dir, doc, ctx):
    """diagnose_residual_map.png (baseline marker error at each poke's deepest frame, top view,
    the finding's ball) and diagnose_force_depth.png (measured, baseline, final model)."""
    import os
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    os.makedirs(plots_dir, exist_ok=True)
    data = ctx["data"]
    base, final = ctx["baseline_ev"].sols, ctx["final_ev"].sols
    out = []
    n = len(data.exps)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4), squeeze=False)
    vmax = 0.0
    maps = []
    for e in data.exps:
        fr = max(e.frames, key=lambda f: f.depth)
        err = np.full(len(e.marker_rest), np.nan)
        err[fr.mask] = stage.frame_errors(e, fr, base[(e.name, fr.index)].u) * 1e3
        maps.append((e, fr, err))
        vmax = max(vmax, float(np.nanmax(err)) if np.isfinite(err).any() else 0.0)
    loc = next((f.get("location") for f in doc["findings"] if f["cause"] == "heterogeneity"), None)
    for ax, (e, fr, err) in zip(axes[0], maps):
        m = e.marker_rest
        sc = ax.scatter(m[:, 0] * 1e3, m[:, 1] * 1e3, c=err, cmap="viridis", vmin=0, vmax=vmax or 1, s=28)
        tip = fr.discs[0].tip
        ax.add_patch(plt.Circle((tip[0] * 1e3, tip[1] * 1e3), fr.discs[0].radius * 1e3, fill=False, color="r"))
        if loc:
            c = loc["center_m"]
            ax.add_patch(plt.Circle((c[0] * 1e3, c[1] * 1e3), loc["radius_m"] * 1e3, fill=False, color="k", ls="--"))
        ax.set_title(f"{e.name} ({fr.depth * 1e3:.1f} mm)", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("x (mm)")
    axes[0][0].set_ylabel("y (mm)")
    fig.colorbar(sc, ax=axes[0].tolist(), label="baseline marker error (mm)")
    fig.suptitle(f"{doc['specimen']}: baseline residual on the markers (red: disc, dashed: found inclusion)", fontsize=10)
    path = os.path.join(plots_dir, "diagnose_residual_map.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    out.append(path)
    fig, axes = plt.subplots(1, n, figsize=(3.0 * n, 3.0), squeeze=False, sharey=True)
    label = "+".join(doc["final_model"]["extends"]) or "(= baseline)"
    for ax, e in zip(axes[0], data.exps):
        d = np.array([fr.depth for fr in e.frames]) * 1e3
        ax.plot(d, [fr.force.sum() for fr in e.frames], "k.-", label="measured")
        ax.plot(d, [base[(e.name, fr.index)].force.sum() for fr in e.frames], "C1-", label=f"baseline {doc['baseline']['model']}")
        ax.plot(d, [final[(e.name, fr.index)].force.sum() for fr in e.frames], "C0--", label=f"final: {label}")
        ax.set_title(e.name, fontsize=9)
        ax.set_xlabel("depth (mm)")
    axes[0][0].set_ylabel("probe force (N)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{doc['specimen']}: force vs depth (fitted on all pokes)", fontsize=10)
    fig.tight_layout()
    path = os.path.join(plots_dir, "diagnose_force_depth.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    out.append(path)
    if doc.get("followup"):
        out.append(followup_plot(plots_dir, doc, data))
    return out


def followup_plot(plots_dir, doc, data):
    """diagnose_followup.png: the predicted separation of a new poke per site (top view), the
    existing pokes, the suggested ones and the unconfirmed extension's ball."""
    import os
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fu = doc["followup"]
    fig, ax = plt.subplots(figsize=(5.4, 4.6))
    m = np.array([p["site_m"] for p in fu["map"]]) * 1e3
    sep = np.array([p["separation"] for p in fu["map"]])
    sc = ax.scatter(m[:, 0], m[:, 1], c=np.sqrt(np.maximum(sep, 0)), cmap="magma", s=90, marker="s")
    fig.colorbar(sc, ax=ax, label="predicted separation at the deepest depth (noise sd)")
    for e in data.exps:
        d = max(e.frames, key=lambda f: f.depth).discs[0]
        ax.add_patch(plt.Circle((d.tip[0] * 1e3, d.tip[1] * 1e3), d.radius * 1e3, fill=False, color="0.6", lw=1.5))
        ax.plot(d.tip[0] * 1e3, d.tip[1] * 1e3, "x", color="0.6")
    for p in fu["pokes"]:
        c = np.asarray(p["site_m"]) * 1e3
        ax.add_patch(plt.Circle(c, p["probe_diameter_m"] * 500, fill=False, color="c", lw=2))
        ax.annotate(p["name"].replace("followup_", "#"), c, color="c", fontsize=9, ha="center", va="center")
    x = fu["extension"]
    if "center_m" in x:
        ax.add_patch(plt.Circle((x["center_m"][0] * 1e3, x["center_m"][1] * 1e3), x["radius_m"] * 1e3, fill=False,
                                color="lime", ls="--"))
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{doc['specimen']}: follow-up pokes for {fu['cause']}\n(grey: the fitting pokes, cyan: "
                 f"suggested, green: the unconfirmed ball)", fontsize=8)
    path = os.path.join(plots_dir, "diagnose_followup.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _ball_text(p):
    if "center_m" not in p:
        return str(p)
    return (f"a ball x {p['stiffness_factor']:.2f} at {[round(c * 1e3) for c in p['center_m']]} mm, r {p['radius_m'] * 1e3:.0f} mm, "
            f"outside E {p['E_Pa'] / 1e3:.1f} kPa")


def markdown(doc, plot_paths):
    """diagnosis.md of a solid specimen."""
    import os
    b = doc["baseline"]["parameters"]
    L = [f"# Diagnosis: {doc['specimen']} (solid)", "",
         f"Baseline: homogeneous {doc['baseline']['model']}, E = {b['E_Pa']:.4g} Pa, nu = {b['nu']:.3f} "
         f"(small-strain), min_gain {doc['min_gain']:g}, on {len(doc['experiments'])} pokes "
         f"({doc['elements']} elements); held out: {doc['heldout_scheme']}.", "",
         f"Result: **{doc['result'] if doc['result'] == 'none' else ', '.join(doc['result'])}**", "",
         f"Held-out error: {doc['heldout_error_mm']['baseline']:.3f} -> {doc['heldout_error_mm']['final']:.3f} mm, "
         f"{doc['heldout_error_N']['baseline']:.3f} -> {doc['heldout_error_N']['final']:.3f} N.", ""]
    L += [f"**Warning**: {w}." for w in doc.get("warnings", [])] + ([""] if doc.get("warnings") else [])
    for f in doc["findings"]:
        L += [f"## {f['cause']}", "", f"Extension: {f['extended_model']['adds']}.", "",
              f"- gain {f['gain']:.1%} of the model error (90% interval {f['gain_ci90'][0]:.1%} to {f['gain_ci90'][1]:.1%}), "
              f"z {f['evidence']['z']:.1f} ({Z_NAMES[f['evidence']['z_statistic']]}), "
              f"BIC {f['evidence']['bic_before']:.1f} -> {f['evidence']['bic_after']:.1f}",
              f"- held-out {f['heldout_error_before']['mm']:.3f} -> {f['heldout_error_after']['mm']:.3f} mm, "
              f"{f['heldout_error_before']['N'] or 0:.3f} -> {f['heldout_error_after']['N'] or 0:.3f} N",
              f"- score statistic {f['evidence']['statistic']:.1f} (p = {f['evidence']['p_value']:.2g}, "
              f"{f['evidence']['n_tests']} tests); fit {f['fit_seconds']:.1f} s CPU",
              f"- parameters: {f['extended_model']['parameters']}"]
        if "location" in f:
            loc = f["location"]
            L.append(f"- location: centre {[round(c * 1e3, 1) for c in loc['center_m']]} mm, radius "
                     f"{loc['radius_m'] * 1e3:.0f} mm, stiffness x {loc['stiffness_factor']:.2f}")
        L.append("")
    L += ["## Screening", "", "| round | cause | statistic | p | held-out gain | z (paired, noise) | kept |",
          "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in doc["rounds"]:
        for c in r["candidates"]:
            h = c.get("heldout") or {}
            L.append(f"| {r['round']} | {c['cause']} | {c['statistic']:.1f} | {c['p_value']:.2g} | "
                     f"{h['gain']:.1%} | {h['z']:.1f} ({h['z_paired']:.1f}, {h['z_noise']:.1f}) | "
                     f"{c.get('significant', False)} |" if h else
                     f"| {r['round']} | {c['cause']} | {c['statistic']:.1f} | {c['p_value']:.2g} | - | - | not fitted |")
    fu = doc.get("followup")
    if fu:
        L += ["", f"## Follow-up pokes: {fu['cause']} not confirmed", "",
              f"The fit on all pokes favours it (BIC {fu['bic_before']:.1f} -> {fu['bic_after']:.1f}; {_ball_text(fu['extension'])}), "
              f"the held-out test did not confirm it (gain {fu['heldout_gain']:.1%}, z {fu['heldout_z']:.1f}, "
              f"min_gain {fu['min_gain']:g}). These pokes separate its ball from the current model the most "
              "(whitened squared separation over their depths, the depth noise marginalized; chosen in this order "
              "by the deepest depth's); capture them as fitting pokes and rerun:", "", "```yaml"]
        for p in fu["pokes"]:
            L.append(f"{p['name']}: {{probe_diameter_m: {p['probe_diameter_m']:g}, site_m: "
                     f"[{p['site_m'][0]:.3f}, {p['site_m'][1]:.3f}], depths_m: [{', '.join(f'{d:g}' for d in p['depths_m'])}], "
                     f"role: fit}}   # separation {p['separation']:.0f}")
        L += ["```"]
    L += ["", *[f"![{os.path.basename(p)}](plots/{os.path.basename(p)})" for p in plot_paths], ""]
    return "\n".join(L)


def run(bundles, cfg, out_json, out_md, plots_dir, tet_path=None):
    """Stage entry for solid bundles (called by ddsim.diagnose.run)."""
    from ddsim.io.diagnosis import write_diagnosis, write_text
    doc, ctx = diagnose(bundles, cfg, tet_path)
    doc["plots"] = plots(plots_dir, doc, ctx)
    write_diagnosis(out_json, doc)
    write_text(out_md, markdown(doc, doc["plots"]))
    log(f"wrote {out_json}: {doc['result'] if doc['result'] == 'none' else ', '.join(doc['result'])} "
        f"in {doc['seconds']:.0f} s CPU")
    return doc
