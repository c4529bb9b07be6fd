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

Clamp line (an error in the boundary condition's input): a clip holds whole vertices of the measured
mesh, so on a jittered mesh the line where the held strip ends is known only to within a cell; the
fitter puts it at a heuristic point of that cell (experiment._clip_edge). On the translation-invariant
stretch tests a clamp line off by delta moves every free point by -(F - F_rest) n delta (the
deformation field carried along the material, F the deformation gradient, n the clip's depth axis):
a translation that grows with the strain, which the fit absorbs as a stiffness change (the ~1% low
stretch estimates on noise-free virtual-rig data). delta, one per such clip, prior N(0, (h / sqrt 12)^2)
with h the measured mesh's spacing (uniform within a cell), is propagated like c (with_grid_error:
each sample shifted by the least-squares step per unit delta times its own draw), not learned: a
single shift does not describe a jagged clamp (the held cells make the strain non-uniform across
the width and down the strip), and learning it (clamp="marginal", exact by Woodbury) moved the
stiffness by -4% onto the strain gradient, the weaker and less faithful information.
"""
from __future__ import annotations

import numpy as np

from ddsim.cloth.experiment import initial_positions
from ddsim.cloth.mesh import locate
from ddsim.solve import factorize

BAR_MIN_SPAN = 0.5          # a static clip spanning at least this fraction of the sample's side is a bar


def clamp_axis(e):
    """(clip index, material depth axis, prior sd (m) of its clamp line, observed points' (uv, triangle))
    of the static bar clip of a translation-invariant experiment, else None. The points' material
    coordinates are S @ uv (S interpolates linearly); h = sqrt(area / points) of the measured mesh."""
    sc = e.scene
    if not e.translation_invariant or e.proj is not None or len(sc.dirichlet) != 1:
        return None
    k = sc.dirichlet[0]
    mesh = sc.model.mesh
    size = np.ptp(mesh.uv, axis=0)
    span = np.ptp(mesh.uv[sc.clips[k].vertices], axis=0) / size
    if span.max() < BAR_MIN_SPAN:
        return None
    pts = np.asarray(e.S @ mesh.uv)
    h = float(np.sqrt(np.prod(np.ptp(pts, axis=0)) / len(pts)))
    tri, _ = locate(mesh, pts)
    return k, int(np.argmin(span)), h / np.sqrt(12.0), (pts, tri)


def clamp_column(e, axis, x):
    """d(predictions)/d(clamp line along material `axis`) (P, 3) at positions x: -(F - F_rest) n at each
    observed point (the P1 deformation gradient of its fitting-mesh triangle)."""
    _, a, _, (pts, tri) = axis
    mesh = e.scene.model.mesh
    t = mesh.triangles[tri]
    duv = np.stack([mesh.uv[t[:, 1]] - mesh.uv[t[:, 0]], mesh.uv[t[:, 2]] - mesh.uv[t[:, 0]]], axis=-1)
    inv = np.linalg.inv(duv)                                          # (P, 2, 2)

    def grad(y):                                                      # (P, 3): dy/du_a
        dy = np.stack([y[t[:, 1]] - y[t[:, 0]], y[t[:, 2]] - y[t[:, 0]]], axis=-1)
        return (dy @ inv)[:, :, a]
    return -(grad(x) - grad(e.scene.rest_xyz))


def linearize(problem, refined=None, refined_cache=None, clamp=True):
    """Per-frame blocks at the current fit: residual r, Jacobian G (dq), cord columns U, tensions;
    with `refined` ({name: the experiment on a refined grid}, started from `refined_cache`), also
    D: the refined minus the coarse predictions (the coarse grid's discretization error); with
    `clamp`, E: the clamp-line columns (clamp_axis) and E_sd their prior sds."""
    vals = problem.values
    axes = [clamp_axis(e) if clamp else None for e in problem.experiments]
    kcol = np.cumsum([0] + [a is not None for a in axes])             # clamp column of each experiment
    E_sd = np.array([a[2] for a in axes if a is not None])
    # cord-direction noise: a turn by N(0, s) about a random perpendicular axis is N(0, s^2 / 2) along each
    dir_sd = [np.deg2rad(float(e.noise.get("direction_deg", 0.0))) / np.sqrt(2.0) for e in problem.experiments]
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
            # and to its direction (two perpendicular axes), where the bundle states a direction noise
            V, V_sd = np.zeros(r.shape + (2 * ncord,)), np.zeros(2 * ncord)
            if e.cords:
                lu = factorize(e.scene.reduced_hessian(x, bc, model))
                for j, (ej, k, c) in enumerate(cords_all):
                    if ej != ei:
                        continue
                    tension, direction = e.cords[k][c]
                    U[..., j] = cord_response(e, lu, k, direction[f], mask)
                    T[j] = tension[f]
                    if dir_sd[ei] > 0:
                        for i, p in enumerate(perpendiculars(direction[f])):
                            V[..., 2 * j + i] = cord_response(e, lu, k, p, mask)
                        V_sd[2 * j:2 * j + 2] = abs(tension[f]) * dir_sd[ei]
            # driven-clip displacement (for force-displacement bands) and its Jacobian
            disp, ddisp = clip_displacement(e, x, dx)
            D = np.zeros(r.size)
            if refined and e.name in refined:
                D = refined_delta(e, refined[e.name], refined_cache, f, x, vals, problem.curves)[mask].ravel()
            E = np.zeros((r.size, len(E_sd)))
            if axes[ei] is not None:
                E[:, kcol[ei]] = clamp_column(e, axes[ei], x)[mask].ravel()
            frames.append({"exp": ei, "frame": f, "r": r.ravel(), "G": G.reshape(-1, G.shape[-1]),
                           "U": U.reshape(r.size, ncord), "T": T, "disp": disp, "ddisp": ddisp, "D": D,
                           "E": E, "E_sd": E_sd, "V": V.reshape(r.size, 2 * ncord), "V_sd": V_sd})
    return frames, cords_all, [problem.experiments[i].name for i in inv]


def cord_response(e, lu, k, direction, mask):
    """Change of the observations (masked, (P, d)) per newton of force along `direction` on clip k."""
    dxc = e.scene.B @ lu.solve(e.scene.force_columns(k) @ direction)
    return e.predict_delta(dxc.reshape(-1, 3))[mask]


def perpendiculars(d):
    """Two unit vectors perpendicular to the unit vector d and to each other."""
    a = np.eye(3)[int(np.argmin(np.abs(d)))]
    p = np.cross(d, a)
    p /= np.linalg.norm(p)
    return p, np.cross(d, p)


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

    def __init__(self, frames, n_exp, q_fit, q_bounds, force_rel, offset_sd, clamp="propagate"):
        self.nq, self.ne = len(q_fit), n_exp
        self.clamp_marginal = clamp == "marginal"      # else propagated (with_grid_error) or none
        self.q_fit, self.lo, self.hi = q_fit, q_bounds[0], q_bounds[1]
        ncord = frames[0]["U"].shape[1] if frames else 0
        self.nb = ncord if offset_sd > 0 else 0
        self.offset_sd = offset_sd
        F = len(frames)
        p = self.nq + self.nb
        self.n = np.array([len(fr["r"]) for fr in frames], float)
        self.exp = np.array([fr["exp"] for fr in frames])
        Gx = [np.hstack([fr["G"], fr["U"][:, :self.nb]]) for fr in frames]
        # input noise of each frame, marginalized: tension gain (force_rel T) and, where stated, direction
        W = [np.hstack([fr["U"] * (force_rel * fr["T"])[None, :]]
                       + ([fr["V"] * fr["V_sd"][None, :]] if np.any(fr.get("V_sd", 0)) else [])) for fr in frames]
        m = max(w.shape[1] for w in W) if W else 0
        W = [np.hstack([w, np.zeros((len(w), m - w.shape[1]))]) for w in W]    # one width for all frames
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
        # clamp-line columns E (linearize), prior N(0, E_sd^2), propagated or marginalized; clamp="none": off
        E_sd = np.asarray(frames[0].get("E_sd", ()) if frames else (), float)
        self.nk = len(E_sd) if clamp in ("marginal", "propagate") else 0
        self.E_sd = E_sd[:self.nk]
        self.Sinv = 1.0 / self.E_sd ** 2
        E = [fr["E"] if self.nk else np.zeros((len(fr["r"]), 0)) for fr in frames]
        k, m = self.nk, self.Wr.shape[1]
        self.Er = np.array([e.T @ fr["r"] for e, fr in zip(E, frames)]).reshape(F, k)
        self.EG = np.array([e.T @ g for e, g in zip(E, Gx)]).reshape(F, k, p)
        self.EW = np.array([e.T @ w for e, w in zip(E, W)]).reshape(F, k, m)
        self.EE = np.array([e.T @ e for e in E]).reshape(F, k, k)
        self.ED = np.array([e.T @ d for e, d in zip(E, Dx)]).reshape(F, k, nc)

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
        if self.nk and self.clamp_marginal:
            z, C = self._clamp(M, s2, d, sol)
            _, logdet_c = np.linalg.slogdet(C)
            # Sigma = blockdiag(A_f) + E S E^T: r^T Sigma^-1 r and log|Sigma| less the block terms
            lp -= 0.5 * (logdet_c - float(np.sum(np.log(self.Sinv))) - float(z @ np.linalg.solve(C, z)))
        if self.nb:
            lp -= 0.5 * float(b @ b) / self.offset_sd ** 2
        return lp

    def _clamp(self, M, s2, d, sol):
        """z = E^T A^-1 r(d) and C = S^-1 + E^T A^-1 E, A_f^-1 = (I - W M^-1 W^T) / s2 (Woodbury)."""
        er = self.Er + self.EG @ d                                      # (F, k)
        MiWE = np.linalg.solve(M, np.swapaxes(self.EW, 1, 2))           # (F, m, k)
        z = np.einsum("fk,f->k", er - np.einsum("fkm,fm->fk", self.EW, sol), 1 / s2)
        K = np.einsum("fij,f->ij", self.EE - np.einsum("fim,fmj->fij", self.EW, MiWE), 1 / s2)
        return z, np.diag(self.Sinv) + K

    def clamp_lines(self, theta):
        """Conditional posterior mean and sd (m) of the clamp-line shifts given theta (diagnostics)."""
        if not self.nk:
            return np.zeros(0), np.zeros(0)
        q, ls, b = self.split(theta)
        d = np.concatenate([q - self.q_fit, b])
        s2 = np.exp(2 * ls)[self.exp]
        m = self.WW.shape[1]
        M = s2[:, None, None] * np.eye(m)[None] + self.WW
        sol = np.linalg.solve(M, (self.Wr + self.WG @ d)[..., None])[..., 0]
        z, C = self._clamp(M, s2, d, sol)
        return np.linalg.solve(C, z), np.sqrt(np.diag(np.linalg.inv(C)))

    def grid_shift(self, ls):
        """(nq + nb, nc): the change of the conditional posterior mean of (q, b) per unit weight c_e
        of each experiment's grid-error column, at log noise levels ls (the generalized
        least-squares step -A^-1 Gx^T Sigma^-1 D, with Sigma_f = s2 I + W W^T by Woodbury, plus the
        clamp lines' E S E^T across frames where they are marginalized)."""
        return self._gls_shift(ls, self.GD, self.WD, self.ED)

    def clamp_shift(self, ls):
        """(nq + nb, nk): the least-squares step of (q, b) per unit shift (m) of each clamp line."""
        return self._gls_shift(ls, np.swapaxes(self.EG, 1, 2), np.swapaxes(self.EW, 1, 2), self.EE)

    def _gls_shift(self, ls, GD, WD, ED):
        """-A^-1 Gx^T Sigma^-1 D for the columns D given by their projections Gx^T D, W^T D, E^T D."""
        s2 = np.exp(2 * np.asarray(ls))[self.exp]
        m = self.WW.shape[1]
        M = s2[:, None, None] * np.eye(m)[None] + self.WW
        MiWG = np.linalg.solve(M, self.WG)                              # (F, m, p)
        MiWD = np.linalg.solve(M, WD)                                   # (F, m, nc)
        A = np.einsum("fij,f->ij", self.GG - np.einsum("fmi,fmj->fij", self.WG, MiWG), 1 / s2)
        g = np.einsum("fij,f->ij", GD - np.einsum("fmi,fmj->fij", self.WG, MiWD), 1 / s2)
        if self.nk and self.clamp_marginal:                             # the clamp lines marginalized
            _, C = self._clamp(M, s2, np.zeros(A.shape[0]), np.zeros(self.Wr.shape))
            B = np.einsum("fkp,f->kp", self.EG - np.einsum("fkm,fmp->fkp", self.EW, MiWG), 1 / s2)
            Bd = np.einsum("fkc,f->kc", ED - np.einsum("fkm,fmc->fkc", self.EW, MiWD), 1 / s2)
            A -= B.T @ np.linalg.solve(C, B)
            g -= B.T @ np.linalg.solve(C, Bd)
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
    c = 0 one shifted. The clamp lines are propagated the same way (propagate_clamps; their draws are
    not kept: the chain's columns are named by the caller). Returns (chain with the c columns
    appended, the shift (nq + nb, nc))."""
    nc = len(post.grid_exps)
    if nc == 0:
        return propagate_clamps(post, chain, seed), np.zeros((post.nq + post.nb, 0))
    ls = np.median(chain[:, post.nq:post.nq + post.ne], axis=0)
    S = post.grid_shift(ls)
    c = mean + sd * np.random.default_rng(seed).standard_normal((len(chain), nc))
    out = propagate_clamps(post, chain, seed)
    out[:, :post.nq] += c @ S[:post.nq].T
    out[:, post.nq + post.ne:] += c @ S[post.nq:].T
    out[:, :post.nq] = np.clip(out[:, :post.nq], post.lo, post.hi)
    return np.hstack([out, c]), S


def propagate_clamps(post: LinearPosterior, chain, seed):
    """The chain (sampled with the clamp lines where the fit put them) with each sample's (q, b) moved
    by clamp_shift * delta, delta ~ N(0, E_sd^2) per clamp line, drawn independently of the data (a
    stream of its own); unchanged where the clamps are marginalized or absent."""
    out = chain.copy()
    if not post.nk or post.clamp_marginal:
        return out
    ls = np.median(chain[:, post.nq:post.nq + post.ne], axis=0)
    S = post.clamp_shift(ls)
    delta = post.E_sd * np.random.default_rng([seed, 1]).standard_normal((len(chain), post.nk))
    out[:, :post.nq] += delta @ S[:post.nq].T
    out[:, post.nq + post.ne:] += delta @ S[post.nq:].T
    out[:, :post.nq] = np.clip(out[:, :post.nq], post.lo, post.hi)
    return out
