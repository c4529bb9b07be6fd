"""Posterior over a fitted cloth model's stiffness control points and noise levels (emcee).

The forward model is linearized at the fitted parameters: each frame's predicted
observations are r_f(theta) = r_f + G_f (q - q_fit) + U_f b, with q the log control-point
values and b the load-cell biases (one per cord, prior N(0, force_offset_N^2)). The
tension noise of each frame (force_rel * T) is marginalized exactly: the frame's
residual covariance is sigma_e^2 I + W_f W_f^T with W_f = U_f diag(force_rel T_f)
(Woodbury), sigma_e the position noise of experiment e, a free parameter. The
linearization keeps each likelihood evaluation at O(frames * p^2), so the sampler can
afford thousands of steps; its validity is checked by the coverage test.
"""
from __future__ import annotations

import numpy as np

from ddsim.cloth.experiment import initial_positions
from ddsim.solve import factorize


def linearize(problem):
    """Per-frame blocks at the current fit: residual r, Jacobian G (dq), cord columns U, tensions."""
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
            frames.append({"exp": ei, "frame": f, "r": r.ravel(), "G": G.reshape(-1, G.shape[-1]),
                           "U": U.reshape(r.size, ncord), "T": T, "disp": disp, "ddisp": ddisp})
    return frames, cords_all, [problem.experiments[i].name for i in inv]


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
