"""Specimen-level stiffness of user-given regions, with emcee (Bickel et al. 2009, notes ch. 4 and
sec. 2.2: "how stiff is this part of the specimen").

The per-element field of the data-driven fit is smoothed by gamma ||L p||^2, so averages of it are
biased towards the surroundings, and sampling scale factors of that field conditions on its shape.
Here the question is asked of the data directly: a model with few parameters,

    E_e = E_rest (1 + sum_r (ratio_r - 1) f_re),   nu homogeneous,

(f_re the volume fraction of element e inside region r) fitted by Gauss-Newton to the markers and
probe forces of all the (shallow: the linear regime) examples at once with the fitter's own linear
FEM (eq. (4), same supports and disc contact). Error terms: a depth offset of the disc per frame
(the rig locates it by shaft markers of the bundle's position noise), the mesh's discretization
error (the residual on the once-split mesh), free scales of the marker and force noise. emcee
samples them with the residual linearized at the fit. "Stiffness of a region" is its small-strain
Young's modulus E_rest ratio_r (Pa), taken as uniform inside the region (docs/tissue.md).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ddsim.tissue import linear as lin

QUAD_LEVEL = 3                      # barycentric lattice per tet: 20 points at level 3


def tet_points(level=QUAD_LEVEL):
    """Barycentric points (P, 4) of an equal-weight lattice strictly inside a tet ((level+3 choose 3) points)."""
    k = level + 4
    pts = [(i, j, m, k - i - j - m) for i in range(1, k) for j in range(1, k) for m in range(1, k)
           if 1 <= k - i - j - m]
    return np.array(pts, float) / k


def check_regions(regions):
    """name -> (center (3,), radii (3,)) of `fit.tissue.regions` entries {center, radius} (a ball)
    or {center, radii: [a, b, c]} (an axis-aligned ellipsoid), in m; a bad entry stops with its key."""
    out = {}
    for name, reg in (regions or {}).items():
        where = f"fit.tissue.regions.{name}"
        if not isinstance(reg, dict) or "center" not in reg or (("radius" in reg) == ("radii" in reg)):
            raise ValueError(f"{where}: give center and one of radius, radii (m)")
        extra = set(reg) - {"center", "radius", "radii"}
        if extra:
            raise ValueError(f"{where}.{sorted(extra)[0]}: unknown key (center, radius, radii)")
        c = np.asarray(reg["center"], float)
        r = np.full(3, float(reg["radius"])) if "radius" in reg else np.asarray(reg["radii"], float)
        if c.shape != (3,) or r.shape != (3,) or np.any(r <= 0):
            raise ValueError(f"{where}: center is [x, y, z] and radius/radii > 0 (m)")
        out[name] = (c, r)
    return out


def inside(points, center, radii):
    return np.linalg.norm((np.asarray(points) - center) / radii, axis=-1) <= 1.0


def quadrature(X, tets, level=QUAD_LEVEL):
    """Points (n, P, 3) and weights (n, P) (volume / P) of the lattice quadrature in each tet."""
    b = tet_points(level)
    P = np.einsum("pk,nkd->npd", b, X[tets])
    x = X[tets]
    vol = np.abs(np.einsum("ni,ni->n", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]))) / 6
    return P, np.repeat(vol[:, None] / len(b), len(b), axis=1)


def fractions(X, tets, regions, level=QUAD_LEVEL):
    """Volume fraction (k, n) of each element inside each region (regions: check_regions' dict);
    a region no quadrature point falls in stops with its name."""
    P, _ = quadrature(X, tets, level)
    out = []
    for name, (c, r) in regions.items():
        f = inside(P, c, r).mean(axis=1)
        if not f.any():
            raise ValueError(f"fit.tissue.regions.{name}: the region holds no part of the tet mesh")
        out.append(f)
    f = np.array(out).reshape(len(regions), len(tets))
    if np.any(f.sum(0) > 1 + 1e-9):
        raise ValueError(f"fit.tissue.regions: {', '.join(regions)} overlap (each point in one region at most)")
    return f


def modulus(theta, frac):
    """E_e = E_rest (1 + sum_r (ratio_r - 1) f_re) and dE_e/dtheta (n, k+1) for theta = (log E_rest,
    log ratio_1..k, ...)."""
    k = len(frac)
    Er, ratio = np.exp(theta[0]), np.exp(theta[1:1 + k])
    E = Er * (1 + (ratio - 1) @ frac)
    dE = np.column_stack([E] + [Er * ratio[r] * frac[r] for r in range(k)])
    return E, dE


@dataclass
class RegionFit:
    theta: np.ndarray           # (log E_rest, log ratio_r..., logit 2nu, [kappa,] tau_f...) at the fit
    r0: np.ndarray              # weighted residual at the fit (markers then forces per frame)
    J: np.ndarray               # d r / d theta at the fit
    force_rows: np.ndarray      # (N,) bool: a row of r is a force residual
    iterations: int
    delta: np.ndarray | None = None     # refined-mesh residual minus r0 at theta (discretization error)
    tau_sigma: np.ndarray | None = None  # (F,) prior sd of the per-frame disc depth offsets tau (m)
    stiffening: bool = False    # theta has kappa (secant stiffening with depth) after logit 2nu


def shifted(fr, tau):
    """The frame with its disc(s) moved by tau (m) along their axes (the measured tip's error)."""
    if tau == 0.0:
        return fr
    return replace(fr, discs=[replace(d, tip=d.tip + tau * d.axis) for d in fr.discs])


def relative_depth(fr):
    """The frame's rest penetration over the disc radius (delta / a), the covariate of the depth
    stiffening term."""
    return float(fr.depth) / float(fr.discs[0].radius)


def evaluate(body, frames, frac, theta, active=None, jacobian=True, stiffening=False):
    """(r, J, force_rows, active) over frames [(experiment, frame)] with the region model at theta =
    (log E_rest, log ratio_r..., logit 2nu, [kappa,] tau_f...): tau_f moves frame f's disc along its
    axis (the contact set found by the linear solve's active-set loop unless `active` is given). The
    response is linear in the disc's prescribed displacement at a fixed contact set, so d r / d tau_f
    is one more solve, exactly. With `stiffening`, frame f's moduli are the small-strain ones times
    exp(kappa delta_f / a) (secant stiffening with depth; E_rest is the zero-depth limit)."""
    n = body.mesh.n_elements
    k = len(frac)
    p = k + 2 + bool(stiffening)
    E0, dE0 = modulus(theta, frac)
    nu = np.full(n, 0.5 / (1 + np.exp(-theta[k + 1])))
    tau = theta[p:] if len(theta) > p else np.zeros(len(frames))
    rs, Js, fr_rows, acts = [], [], [], []
    for i, (e, fr0) in enumerate(frames):
        dr = relative_depth(fr0) if stiffening else 0.0
        g = np.exp(theta[k + 2] * dr) if stiffening else 1.0
        E, dE = E0 * g, dE0 * g
        fr = shifted(fr0, float(tau[i]))
        sol = lin.forward(body, e, fr, E, nu, active=None if active is None else active[i])
        acts.append(sol.active)
        r = lin.residual(e, fr, sol)
        rs.append(r)
        rows = np.zeros(len(r), bool)
        rows[len(r) - len(fr.force):] = True
        fr_rows.append(rows)
        if jacobian:
            Jq = lin.jacobian(body, e, fr, sol, E, nu)               # d r / d (log E_e, logit 2nu_e)
            JE = Jq[:, :n] / E                                         # d r / d E_e
            h = 1e-4
            rh = lin.residual(e, fr, lin.forward(body, e, shifted(fr, h), E, nu, active=sol.active))
            Jt = np.zeros((len(r), len(frames)))
            Jt[:, i] = (rh - r) / h
            JdE = JE @ dE
            Jk = [JdE[:, :1] * dr] if stiffening else []        # d r / d kappa = d r / d log E_rest x delta/a
            Js.append(np.column_stack([JdE, Jq[:, n:].sum(1)] + Jk + [Jt]))
    J = np.vstack(Js) if jacobian else None
    return np.concatenate(rs), J, np.concatenate(fr_rows), acts


def fit(body, frames, frac, theta0, max_iter=20, tol=1e-6, lo=None, hi=None, tau_sigma=None, stiffening=False):
    """Gauss-Newton with Levenberg damping on the k + 2 (+ kappa) parameters and the per-frame depth
    offsets (their Gaussian prior N(0, tau_sigma^2) as extra residual rows; the contact set re-found
    at each accepted step)."""
    k = len(frac)
    F = len(frames)
    p = k + 2 + bool(stiffening)
    ts = np.full(F, 1e-12) if tau_sigma is None else np.maximum(np.asarray(tau_sigma, float), 1e-12)
    lo, hi = bounds(k, ts, stiffening) if lo is None else (lo, hi)
    th = np.clip(np.concatenate([np.asarray(theta0, float)[:p], np.zeros(F)]), lo, hi)

    def full(th):
        r, J, rows, act = evaluate(body, frames, frac, th, stiffening=stiffening)
        P = np.zeros((F, len(th)))
        P[:, p:] = np.diag(1 / ts)
        return r, J, rows, act, np.concatenate([r, th[p:] / ts]), np.vstack([J, P])

    r, J, frows, act, ra, Ja = full(th)
    cost = float(ra @ ra)
    mu = 1e-6
    it = 0
    for it in range(1, max_iter + 1):
        A, g = Ja.T @ Ja, Ja.T @ ra
        step = None
        for _ in range(10):
            d = -np.linalg.solve(A + mu * np.diag(np.diag(A) + 1e-12), g)
            d[:p] = np.clip(d[:p], -1.0, 1.0)
            tn = np.clip(th + d, lo, hi)
            out = full(tn)
            if out[4] @ out[4] < cost:
                step = (tn,) + out
                mu = max(mu / 10, 1e-9)
                break
            mu *= 10
        if step is None:
            break
        rel = (cost - float(step[5] @ step[5])) / max(cost, 1e-300)
        th, r, J, frows, act, ra, Ja = step
        cost = float(ra @ ra)
        if rel < tol or np.abs(d[:p]).max() < 1e-5:
            break
    return RegionFit(th, r, J, frows, it, tau_sigma=ts, stiffening=bool(stiffening))


KAPPA_BOUND = 5.0       # |kappa|: the secant modulus changes at most by exp(5 delta / a) with depth


def bounds(k, tau_sigma, stiffening=False):
    """Box of (log E_rest, log ratio_r, logit 2nu, [kappa,] tau_f): E in (1 Pa, 1 GPa), ratios within
    1e3, the fitter's nu range, |kappa| <= KAPPA_BOUND, offsets within 10 prior sd."""
    kl, kh = ([-KAPPA_BOUND], [KAPPA_BOUND]) if stiffening else ([], [])
    lo = np.concatenate([[np.log(1.0)], np.full(k, -np.log(1e3)), [lin.Q_NU_BOUNDS[0]], kl, -10 * tau_sigma])
    hi = np.concatenate([[np.log(1e9)], np.full(k, np.log(1e3)), [lin.Q_NU_BOUNDS[1]], kh, 10 * tau_sigma])
    return lo, hi


class LinearizedPosterior:
    """log p(theta, c, log s_x, log s_F) with r = r0 + (1 + c) delta + J (theta - theta0): delta the
    discretization error of r0 estimated by one uniform refinement (`discretization_error`), c ~ N(0, 1)
    its unknown remainder (first-order convergence: the refined mesh is off by about as much again),
    separate free scales of the marker and force residuals (Jeffreys priors; the force scale s_F >= 1,
    i.e. at least the bundle's stated force noise), flat prior on the model
    parameters in [lo, hi], N(0, tau_sigma^2) on the frames' depth offsets. Without delta, c is left out."""

    def __init__(self, rf: RegionFit, lo, hi, per_frame=True):
        self.theta0, self.lo, self.hi = rf.theta, lo, hi
        self.use_c = rf.delta is not None and bool(np.any(rf.delta))
        # per frame, the force's discretization remainder also varies on its own (contact sets
        # differ between pokes): an independent N(0, delta_f^2) on each force residual
        self.per_frame = per_frame and self.use_c
        delta = rf.delta if self.use_c else np.zeros_like(rf.r0)
        self.parts = []
        for rows in (~rf.force_rows, rf.force_rows):
            a, J, dl = rf.r0[rows] + delta[rows], rf.J[rows], delta[rows]
            self.parts.append((float(a @ a), J.T @ a, J.T @ J, int(rows.sum()), float(dl @ a), J.T @ dl, float(dl @ dl)))
        f = rf.force_rows
        self.force = (rf.r0[f] + delta[f], rf.J[f], delta[f])
        self.ndim = len(rf.theta) + self.use_c + 2
        self.tau_sigma = rf.tau_sigma if rf.tau_sigma is not None else np.zeros(0)
        self.n_model = len(rf.theta) - len(self.tau_sigma)

    def __call__(self, x):
        p = len(self.theta0)
        th, ls = x[:p], x[-2:]
        c = x[p] if self.use_c else 0.0
        # the force scale only above the bundle's stated level: with a free offset per frame the few
        # force residuals could otherwise be fitted exactly and s_F -> 0 (an improper posterior)
        if (np.any(th < self.lo) or np.any(th > self.hi) or np.any(np.abs(ls) > 10) or ls[1] < 0
                or abs(c) > 10):
            return -np.inf
        d = th - self.theta0
        out = -0.5 * c * c - 0.5 * float(np.sum((th[self.n_model:] / self.tau_sigma) ** 2))
        for (aa, Ja, JJ, N, da, Jd, dd), s in zip(self.parts[:1], ls):
            q = aa + 2 * d @ Ja + d @ JJ @ d + 2 * c * (da + d @ Jd) + c * c * dd
            out += -0.5 * q * np.exp(-2 * s) - N * s
        a, J, dl = self.force
        rF = a + J @ d + c * dl
        var = np.exp(2 * ls[1]) + (dl * dl if self.per_frame else 0.0)
        return out - 0.5 * float(np.sum(rF * rF / var + np.log(var)))


def sample(post: LinearizedPosterior, seed, walkers, steps, burn):
    """emcee over (theta, [c,] log s_x, log s_F), started around the fit; (chain, log_prob, acceptance)."""
    import emcee
    rng = np.random.default_rng(seed)
    nw = max(int(walkers), 2 * post.ndim + 2)
    JJ = sum(p[2] for p in post.parts)
    nt = len(post.tau_sigma)
    if nt:
        JJ = JJ + np.diag(np.concatenate([np.zeros(post.n_model), post.tau_sigma ** -2.0]))
    sd = np.sqrt(np.clip(np.diag(np.linalg.pinv(JJ + 1e-9 * np.eye(len(JJ)))), 1e-12, 1.0))
    s0 = [0.5 * np.log(max(p[0], 1e-12) / max(p[3], 1)) for p in post.parts]
    s0[1] = max(s0[1], 0.1)
    c0 = [0.0] if post.use_c else []
    p0 = (np.concatenate([post.theta0, c0, s0])
          + rng.standard_normal((nw, post.ndim)) * np.concatenate([0.3 * sd, [0.3] * len(c0), [0.05, 0.05]]))
    p0[:, :len(post.theta0)] = np.clip(p0[:, :len(post.theta0)], post.lo + 1e-9, post.hi - 1e-9)
    p0[:, -1] = np.abs(p0[:, -1])                  # log s_F >= 0
    sampler = emcee.EnsembleSampler(nw, post.ndim, post)
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(p0, int(steps), progress=False)
    return (sampler.get_chain(discard=int(burn), flat=True), sampler.get_log_prob(discard=int(burn), flat=True),
            float(np.mean(sampler.acceptance_fraction)))


def quantities(chain, names):
    """Samples of the quantities a user asks about: E_rest, E_<region> (Pa), ratio_<region>_to_rest."""
    out = {"E_rest": np.exp(chain[:, 0])}
    for j, nm in enumerate(names):
        out[f"E_{nm}"] = np.exp(chain[:, 0] + chain[:, 1 + j])
        out[f"ratio_{nm}_to_rest"] = np.exp(chain[:, 1 + j])
    return out


def discretization_error(rf: RegionFit, refined):
    """delta = r_refined(theta^) - r(theta^): the same frames on the fitter's mesh split once
    (fem.subdivide; refined = (body, frames, frac) on it)."""
    body_r, frames_r, frac_r = refined
    r, _, rows, _ = evaluate(body_r, frames_r, frac_r, rf.theta, jacobian=False, stiffening=rf.stiffening)
    if len(r) != len(rf.r0) or np.any(rows != rf.force_rows):
        raise ValueError("region model: the refined mesh's frames do not match the fitter's")
    return r - rf.r0


def region_posterior(body, frames, frac, names, theta_h, seed, walkers, steps, burn, max_iter=20, refined=None,
                     depth_sigma_factor=1.0, per_frame=True, stiffening=False):
    """The specimen-level fit and its emcee samples: (RegionFit, chain, log_prob, acceptance,
    quantities, parameter names). frac (k, n): `fractions` of the regions `names`; theta_h =
    (log E, logit 2nu) of the homogeneous linear fit (the start); refined: (body, frames, frac) on
    the once-split mesh, for the discretization error term (None: no such term); the disc's depth in
    each frame is uncertain by depth_sigma_factor x the bundle's position noise (the rig locates the
    probe by shaft markers of that noise; 0: the measured depth is taken as exact); stiffening: a
    free kappa (flat in +-KAPPA_BOUND) with frame moduli x exp(kappa delta_f / a), so E_rest and the
    region moduli are the zero-depth (small-strain) limit and not the shallow frames' secant value."""
    k = len(names)
    s = int(bool(stiffening))
    tau_sigma = np.array([depth_sigma_factor * e.sigma_x for e, _ in frames]) if depth_sigma_factor > 0 else None
    th0 = np.concatenate([[theta_h[0]], np.zeros(k), [theta_h[1]], np.zeros(s)])
    rf = fit(body, frames, frac, th0, max_iter=max_iter, tau_sigma=tau_sigma, stiffening=bool(s))
    if tau_sigma is None:       # offsets pinned at 0: drop their columns
        rf.theta, rf.J, rf.tau_sigma = rf.theta[:k + 2 + s], rf.J[:, :k + 2 + s], None
    if refined is not None:
        rf.delta = discretization_error(rf, refined)
    lo, hi = bounds(k, rf.tau_sigma if rf.tau_sigma is not None else np.zeros(0), bool(s))
    post = LinearizedPosterior(rf, lo, hi, per_frame)
    chain, lp, acc = sample(post, seed, walkers, steps, burn)
    pnames = (["log_E_rest"] + [f"log_ratio_{nm}" for nm in names] + ["logit_2nu"]
              + (["depth_stiffening_kappa"] if s else [])
              + [f"depth_offset_m_{i}" for i in range(len(rf.theta) - k - 2 - s)]
              + (["discretization_error_factor"] if post.use_c else [])
              + ["log_noise_scale_markers", "log_noise_scale_force"])
    return rf, chain, lp, acc, quantities(chain, list(names)), pnames


def truth_average(X, tets, center, radii, modulus_at, level=QUAD_LEVEL, outside=False):
    """Volume mean of a modulus field `modulus_at(points) -> (m,)` over the region (or the rest of
    the mesh with `outside`), on the same quadrature as `fractions`: what the region's E means when
    the truth is not uniform there (for tests and benches that know the truth)."""
    P, w = quadrature(X, tets, level)
    P, w = P.reshape(-1, 3), w.ravel()
    m = inside(P, center, radii)
    m = ~m if outside else m
    return float(np.sum(w[m] * modulus_at(P[m])) / np.sum(w[m]))
