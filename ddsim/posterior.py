"""Posterior over a fitted cloth model's stiffness control points and noise levels (emcee).

The forward model is linearized at the fitted parameters: each frame's predicted
observations are r_f(theta) = r_f + G_f (q - q_fit) + U_f b, with q the log control-point
values and b the load-cell biases (one per cord, prior N(0, force_offset_N^2)). The
tension noise of each frame (force_rel * T) is marginalized exactly: the frame's
residual covariance is sigma_e^2 I + W_f W_f^T with W_f = U_f diag(force_rel T_f)
(Woodbury), sigma_e the position noise of experiment e, a free parameter. The
linearization keeps each likelihood evaluation at O(frames * p^2), so the sampler can
afford thousands of steps; its validity is checked by the coverage test.

Discretization error (model error the i.i.d. residuals do not see): each experiment is also
solved at the fit on a refined grid (`refined`, 2x the divisions); the refined minus the coarse
predictions, delta_f, estimate the coarse grid's error. The predictions become
r_f(theta) + c_e delta_f, one c_e per experiment, prior N(mean, sd^2), propagated rather than
learned (with_grid_error): c = 1 is the refined grid, and (Richardson) the error beyond it is of
the order of delta again, so the default N(1, 1) spans the coarse grid (0), the refined one and the
converged limit (4/3 for a second-order, 2 for a first-order error). Where delta looks like a
stiffness change (bending) the median moves and the interval widens accordingly.
"""
from __future__ import annotations

import numpy as np

from ddsim.cloth.experiment import initial_positions
from ddsim.solve import factorize


def linearize(problem, refined=None, refined_cache=None):
    """Per-frame blocks at the current fit: residual r, Jacobian G (dq), cord columns U, tensions;
    with `refined` ({name: the experiment on a refined grid}, started from `refined_cache`), also
    D: the refined minus the coarse predictions (the coarse grid's discretization error)."""
    vals = problem.values
    frames, cords_all = [], []
    for ei, e in enumerate(problem.experiments):
        for k in sorted(e.cords):
            for c in range(len(e.cords[k])):
                cords_all.append((ei, k, c))
    ncord = len(cords_all)
    inv = [ei for ei, e in enumerate(problem.experiments) if e.translation_invariant]
    for ei, e in enumerate(problem.experiments):
        model = e.scene.model.with_curves(problem.curves, vals)
        x_prev = bc_prev = None
        for f in range(e.n_frames):
            bc = e.frames[f]
            x0 = problem.cache.get((e.name, f))
            if x0 is None:
                x0 = initial_positions(e, f, x_prev, bc_prev)
            x, _ = e.scene.solve(bc, x0, model)
            problem.cache[(e.name, f)] = x
            x_prev, bc_prev = x, bc
            mask = (e.weight[f] > 0)
            r = e.residual(f, x)[mask]
            Gfull, dx = problem._frame_jacobian(e, model, bc, x, vals, return_dx=True)
            G = Gfull[mask]
            # the translation of a translation-invariant experiment (see Experiment.offset)
            off = np.zeros(G.shape[:2] + (3 * len(inv),))
            if ei in inv:
                j = inv.index(ei)
                off[:, :, 3 * j:3 * j + 3] = np.eye(3)[None]
            G = np.concatenate([G, off], axis=-1)
            # sensitivity of the observations to each cord's tension (along its direction)
            U = np.zeros(r.shape + (ncord,))
            T = np.zeros(ncord)
            if e.cords:
                lu = factorize(e.scene.reduced_hessian(x, bc, model))
                for j, (ej, k, c) in enumerate(cords_all):
                    if ej != ei:
                        continue
                    tension, direction = e.cords[k][c]
                    col = e.scene.force_columns(k) @ direction[f]
                    dxc = e.scene.B @ lu.solve(col)
                    dp = e.predict_delta(dxc.reshape(-1, 3))[mask]
                    U[..., j] = dp
                    T[j] = tension[f]
            # driven-clip displacement (for force-displacement bands) and its Jacobian
            disp, ddisp = clip_displacement(e, x, dx)
            D = np.zeros(r.size)
            if refined and e.name in refined:
                D = refined_delta(e, refined[e.name], refined_cache, f, x, vals, problem.curves)[mask].ravel()
            frames.append({"exp": ei, "frame": f, "r": r.ravel(), "G": G.reshape(-1, G.shape[-1]),
                           "U": U.reshape(r.size, ncord), "T": T, "disp": disp, "ddisp": ddisp, "D": D})
    return frames, cords_all, [problem.experiments[i].name for i in inv]


def refined_delta(e, fine, cache, f, x, vals, curves):
    """Refined minus coarse predictions (P, d) of frame f at the fit; zero if the refined grid does
    not solve (then that frame carries no grid-error term)."""
    from ddsim.solve import SolveError
    model = fine.scene.model.with_curves(curves, vals)
    prev = cache.get((fine.name, f - 1)) if f else None
    x0 = cache.get((fine.name, f))
    if x0 is None:
        x0 = initial_positions(fine, f, prev, fine.frames[f - 1] if prev is not None else None)
    try:
        xf, _ = fine.scene.solve(fine.frames[f], x0, model)
    except SolveError:
        return np.zeros_like(e.residual(f, x))
    cache[(fine.name, f)] = xf
    return np.where(e.weight[f][:, None] > 0, fine.predict(xf) - e.predict(x), 0.0)


def clip_displacement(e, x, dx):
    """Translation (3,) of the first driven clip from its rest placement, and d/dq (3, nq)."""
    sc = e.scene
    if not sc.driven:
        return None, None
    v = sc.clips[sc.driven[0]].vertices
    nq = dx.shape[1]
    d = x[v].mean(0) - sc.rest_xyz[v].mean(0)
    dd = np.asarray(dx).reshape(len(x), 3, nq)[v].mean(0)
    return d, dd


class LinearPosterior:
    """log p(theta) for theta = (q, log sigma_e per experiment, b per cord)."""

    def __init__(self, frames, n_exp, q_fit, q_bounds, force_rel, offset_sd):
        self.nq, self.ne = len(q_fit), n_exp
        self.q_fit, self.lo, self.hi = q_fit, q_bounds[0], q_bounds[1]
        ncord = frames[0]["U"].shape[1] if frames else 0
        self.nb = ncord if offset_sd > 0 else 0
        self.offset_sd = offset_sd
        F = len(frames)
        p = self.nq + self.nb
        self.n = np.array([len(fr["r"]) for fr in frames], float)
        self.exp = np.array([fr["exp"] for fr in frames])
        Gx = [np.hstack([fr["G"], fr["U"][:, :self.nb]]) for fr in frames]
        W = [fr["U"] * (force_rel * fr["T"])[None, :] for fr in frames]
        self.rr = np.array([fr["r"] @ fr["r"] for fr in frames])
        self.Gr = np.array([g.T @ fr["r"] for g, fr in zip(Gx, frames)]).reshape(F, p)
        self.GG = np.array([g.T @ g for g in Gx]).reshape(F, p, p)
        self.Wr = np.array([w.T @ fr["r"] for w, fr in zip(W, frames)]).reshape(F, -1)
        self.WG = np.array([w.T @ g for w, g in zip(W, Gx)]).reshape(F, self.Wr.shape[1], p)
        self.WW = np.array([w.T @ w for w in W]).reshape(F, self.Wr.shape[1], self.Wr.shape[1])
        self.ndim = self.nq + self.ne + self.nb
        # discretization-error columns D (one per experiment whose refined grid moved its predictions):
        # not sampled, propagated afterwards (grid_shift, with_grid_error)
        D = [fr.get("D", np.zeros(len(fr["r"]))) for fr in frames]
        self.grid_exps = [ei for ei in range(n_exp) if any(np.any(d != 0) for d, e in zip(D, self.exp) if e == ei)]
        Dx = [np.outer(d, np.equal(self.grid_exps, e)) for d, e in zip(D, self.exp)]       # (n_f, nc)
        nc = len(self.grid_exps)
        self.GD = np.array([g.T @ d for g, d in zip(Gx, Dx)]).reshape(F, p, nc)
        self.WD = np.array([w.T @ d for w, d in zip(W, Dx)]).reshape(F, self.Wr.shape[1], nc)

    def split(self, theta):
        q = theta[:self.nq]
        ls = theta[self.nq:self.nq + self.ne]
        b = theta[self.nq + self.ne:]
        return q, ls, b

    def __call__(self, theta):
        q, ls, b = self.split(theta)
        if np.any(q < self.lo) or np.any(q > self.hi) or np.any(np.abs(ls) > 30):
            return -np.inf
        d = np.concatenate([q - self.q_fit, b])
        s2 = np.exp(2 * ls)[self.exp]                                   # (F,)
        rr = self.rr + 2 * self.Gr @ d + np.einsum("fij,i,j->f", self.GG, d, d)
        wr = self.Wr + self.WG @ d                                      # (F, m)
        m = self.WW.shape[1]
        M = s2[:, None, None] * np.eye(m)[None] + self.WW               # sigma^2 I + W^T W
        sol = np.linalg.solve(M, wr[..., None])[..., 0]
        quad = (rr - np.einsum("fi,fi->f", wr, sol)) / s2
        _, logdet_m = np.linalg.slogdet(M)
        logdet = (self.n - m) * np.log(s2) + logdet_m                   # log|s2 I + W W^T|
        lp = -0.5 * float(np.sum(quad + logdet))
        if self.nb:
            lp -= 0.5 * float(b @ b) / self.offset_sd ** 2
        return lp

    def grid_shift(self, ls):
        """(nq + nb, nc): the change of the conditional posterior mean of (q, b) per unit weight c_e
        of each experiment's grid-error column, at log noise levels ls (the generalized
        least-squares step -A^-1 Gx^T Sigma^-1 D, with Sigma_f = s2 I + W W^T by Woodbury)."""
        s2 = np.exp(2 * np.asarray(ls))[self.exp]
        m = self.WW.shape[1]
        M = s2[:, None, None] * np.eye(m)[None] + self.WW
        MiWG = np.linalg.solve(M, self.WG)                              # (F, m, p)
        MiWD = np.linalg.solve(M, self.WD)                              # (F, m, nc)
        A = np.einsum("fij,f->ij", self.GG - np.einsum("fmi,fmj->fij", self.WG, MiWG), 1 / s2)
        g = np.einsum("fij,f->ij", self.GD - np.einsum("fmi,fmj->fij", self.WG, MiWD), 1 / s2)
        if self.nb:
            A[self.nq:, self.nq:] += np.eye(self.nb) / self.offset_sd ** 2
        A += 1e-12 * np.trace(A) / len(A) * np.eye(len(A))             # unidentified directions stay put
        return -np.linalg.solve(A, g)

    def start(self, rng, nwalkers, sigma0):
        """Walkers around the fit: q from the Gauss-Newton covariance, sigma from the residuals."""
        H = self.GG.sum(0) / np.mean(sigma0) ** 2
        if self.nb:
            H[self.nq:, self.nq:] += np.eye(self.nb) / self.offset_sd ** 2
        cov = np.linalg.pinv(H + 1e-12 * np.eye(len(H)))
        sd = np.sqrt(np.clip(np.diag(cov), 1e-12, 1.0))
        centre = np.concatenate([self.q_fit, np.log(sigma0), np.zeros(self.nb)])
        scale = np.concatenate([sd[:self.nq], np.full(self.ne, 0.05), sd[self.nq:]])
        return centre + 0.5 * scale * rng.standard_normal((nwalkers, self.ndim))


def sample(post: LinearPosterior, sigma0, seed, walkers=32, steps=1200, burn=400, progress=False):
    import emcee
    rng = np.random.default_rng(seed)
    nw = max(walkers, 2 * post.ndim + 2)
    p0 = post.start(rng, nw, sigma0)
    sampler = emcee.EnsembleSampler(nw, post.ndim, post)
    sampler.random_state = np.random.RandomState(seed).get_state()   # emcee's own generator, seeded
    sampler.run_mcmc(p0, steps, progress=progress)
    chain = sampler.get_chain(discard=burn, flat=True)
    logp = sampler.get_log_prob(discard=burn, flat=True)
    acc = float(np.mean(sampler.acceptance_fraction))
    return chain, logp, acc


def with_grid_error(post: LinearPosterior, chain, seed, mean=1.0, sd=1.0):
    """The chain (sampled with c = 0, the fitting grid) with each sample's (q, b) moved by
    grid_shift * c, c ~ N(mean, sd^2) per grid-error experiment drawn independently of the data: the
    data would pin c (to +-1% on the bending test) although they cannot tell the grid's error from
    the remaining model error, and the linear model's conditional posterior of (q, b) given c is the
    c = 0 one shifted. Returns (chain with the c columns appended, the shift (nq + nb, nc))."""
    nc = len(post.grid_exps)
    if nc == 0:
        return chain, np.zeros((post.nq + post.nb, 0))
    ls = np.median(chain[:, post.nq:post.nq + post.ne], axis=0)
    S = post.grid_shift(ls)
    c = mean + sd * np.random.default_rng(seed).standard_normal((len(chain), nc))
    out = chain.copy()
    out[:, :post.nq] += c @ S[:post.nq].T
    out[:, post.nq + post.ne:] += c @ S[post.nq:].T
    out[:, :post.nq] = np.clip(out[:, :post.nq], post.lo, post.hi)
    return np.hstack([out, c]), S
