"""Stages `fit` and `validate` for solid specimens (soft tissue, Bickel et al. 2009, notes ch. 4).

fit: the homogeneous baselines (linear, Neo-Hookean) by IPOPT; the data-driven model by per-example
Levenberg-Marquardt fits of per-element (E, nu) with gamma chosen by held-out-marker cross-validation,
then the strain-space RBF over the examples. Posterior (emcee, on the forward model linearized at
the fit) over the quantities a user asks about: the homogeneous parameters, or (data-driven) the
small-strain stiffness of the user's regions and their ratio to the rest, from the specimen-level
region model of ddsim.tissue.regions fitted to the shallow frames of all fitting bundles.
validate: every model simulated on every frame of every bundle, marker errors and force residuals.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from ddsim.solve import SolveError
from ddsim.tissue import fem, linear as lin, models, nonlinear as nl, rbf, regions, scene

DEFAULTS = {
    "frames_per_bundle": 2,          # examples per fitting bundle: evenly spaced frames ending at the deepest
    "gamma_grid": [0.1, 1.0, 10.0, 100.0],
    "gamma_nu_factor": 10.0,         # nu is smoothed more: markers on the surface barely see it
    "cv_folds": 3,
    "cv_examples": 2,                # examples (the deepest ones) the cross-validation runs on
    "ridge": 1e-3,
    "merge_radius": 2e-3,            # strain distance under which two RBF samples of an element merge
    "rbf_polynomial": "none",        # the RBF's polynomial term: "none" (the notes' M x M) or "constant" (phi = r's standard form)
    "min_resolution": 0.1,           # RBF samples: only where the example's data set >= this x its best-resolved element's share of log E
    "load_steps": 4,                 # Neo-Hookean load increments
    "dd_load_steps": 1,              # data-driven load increments (Newton from the small-strain linear state)
    "dd_tol": 1e-3,                  # data-driven Newton: last step / largest displacement
    "stick": False,                  # disc contact: frictionless (False) or stuck (True) tangentially
    "contact_margin": 0.25,          # surface vertices within radius + this x the mean surface edge are under the disc (coarse meshes)
    "regions": None,                 # {name: {"center": [x, y, z], "radius": r | "radii": [a, b, c]}} (m); default: the stiff region
    "region_frames": 3,              # shallowest touching frames per fitting bundle the region model is fitted to
    "region_refine": True,           # region posterior: the mesh's discretization error from the once-split mesh
    "depth_sigma_factor": 1.0,       # region posterior: each frame's disc depth is uncertain by this x the position noise
    "region_stiffening": True,       # region posterior: moduli x exp(kappa depth/radius), E = the zero-depth limit
    "max_iter": 30,
    "posterior": {"walkers": 24, "steps": 600, "burn": 200},
}


def log(msg):
    print(f"[tissue] {msg}", file=sys.stderr, flush=True)


def settings(cfg):
    """The `fit.tissue` block over the defaults (the cloth keys of `fit:` do not apply)."""
    given = cfg.get("tissue") or {}
    unknown = sorted(set(given) - set(DEFAULTS))
    if unknown:     # the config schema stops these too; this is for --fit-config given by hand
        raise ValueError(f"fit.tissue.{unknown[0]}: unknown key (one of {', '.join(DEFAULTS)})")
    s = {**DEFAULTS, **given}
    if s["rbf_polynomial"] not in rbf.POLYNOMIALS:
        raise ValueError(f"fit.tissue.rbf_polynomial: {s['rbf_polynomial']!r} is not one of {', '.join(rbf.POLYNOMIALS)}")
    s["posterior"] = {**DEFAULTS["posterior"], **(cfg.get("posterior") or {}), **((cfg.get("tissue") or {}).get("posterior") or {})}
    s["seed"] = int(cfg.get("seed", 0))
    return s


def load_body(tet_path, bundles):
    """The fitter's tet mesh: results/{specimen}/tet.vtu (ddsim.io.read_tet, the tetrahedralize
    stage's fTetWild remesh of the rest surface), or a bundle's own tetrahedra."""
    if tet_path:
        from ddsim.io import read_tet
        mesh = read_tet(tet_path)
        return scene.body(mesh.points, mesh.tets)
    b = next((b for b in bundles if b.tetrahedra is not None), None)
    if b is None:
        raise ValueError("no tet mesh: give --tets results/{specimen}/tet.vtu or bundles with tetrahedra")
    return scene.body(b.rest_xyz, b.tetrahedra)


def pick_frames(bundle, count):
    """`count` evenly spaced probing frames ending at the deepest one (0: all)."""
    force = np.max([np.asarray(p.force_N) for p in bundle.probes], axis=0)
    order = np.nonzero(force > 0)[0]
    if len(order) == 0:
        return []
    deepest = int(order[np.argmax(force[order])])
    cand = order[order <= deepest]
    if count <= 0 or len(cand) <= count:
        return [int(f) for f in cand]
    idx = np.round(np.linspace(0, len(cand) - 1, count + 1)[1:]).astype(int)
    return sorted({int(cand[i]) for i in idx})


def glued_surface(bundle):
    """(rest_xyz, triangles) of the part of a solid bundle's surface its clips hold (the face's
    skull side: clip `skull` of shape `surface`), or None. The fitter holds it where it is, so a
    clip must not move (its poses must all equal the first)."""
    held = np.zeros(len(bundle.rest_xyz), bool)
    for c in bundle.clips:
        poses = np.asarray(c.poses, float)
        if len(poses) and np.abs(poses - poses[:1]).max() > 1e-9:
            raise ValueError(f"{bundle.experiment.get('name', '?')}: clips[{c.name}].poses: a moving clip "
                             "on a solid is not supported (glued vertices are held at rest)")
        held[np.asarray(c.vertices, np.int64)] = True
    if not held.any():
        return None
    tris = bundle.triangles[held[bundle.triangles].all(axis=1)]
    if len(tris) == 0:
        raise ValueError(f"{bundle.experiment.get('name', '?')}: clips: the held vertices span no surface triangle")
    return bundle.rest_xyz, tris


def build(bundles, body, s, frames="fit"):
    """Experiments on `body`: frames "fit" (pick_frames), "shallow" (the `region_frames` shallowest
    frames where the disc touches: the linear regime the region model assumes) or "all"."""
    exps = []
    for b in bundles:
        fr = pick_frames(b, s["frames_per_bundle"]) if frames == "fit" else None
        e = scene.experiment(b, body, fr, stick=s["stick"], glued=glued_surface(b), contact_margin=s["contact_margin"])
        if frames == "shallow":
            e.frames = sorted(e.frames, key=lambda f: f.depth)[:max(1, int(s["region_frames"]))]
        if e.frames:
            exps.append(e)
    return exps


# --- errors -----------------------------------------------------------------------------------

def frame_errors(e, fr, u):
    """Distances (m) between simulated and observed markers of one frame."""
    return np.linalg.norm(e.misfit(u, fr), axis=1)


def summarize(dists, forces):
    d = np.concatenate(dists) if dists else np.zeros(0)
    if not len(d):
        return {"mean_vertex_error_mm": 0.0, "max_vertex_error_mm": 0.0, "force_rms_N": None}
    fr = np.concatenate(forces) if forces else np.zeros(0)
    return {"mean_vertex_error_mm": float(d.mean() * 1e3), "max_vertex_error_mm": float(d.max() * 1e3),
            "force_rms_N": float(np.sqrt(np.mean(fr ** 2))) if len(fr) else None}


# --- simulation of a fitted model -------------------------------------------------------------

class Simulator:
    """Simulate frames with a fitted model (from its fit json)."""

    def __init__(self, fit, body, s, field=None, path=None):
        """`field`: the data-driven samples (ddsim.io.results.read_fit_field), else read from the
        fit json at `path`."""
        self.fit, self.body, self.s = fit, body, s
        self.name = fit["model"]
        self.unconverged = []
        self.newton_iterations = []         # per data-driven frame solved
        self._K = None
        p = fit["parameters"]
        n = body.mesh.n_elements
        if self.name == "linear":
            self.E, self.nu = p["E"]["values"][0], p["nu"]["values"][0]
        elif self.name == "neo_hookean":
            self.mu, self.lam = p["mu"]["values"][0], p["lambda"]["values"][0]
            self.E = self.mu * (3 * self.lam + 2 * self.mu) / (self.lam + self.mu)
            self.nu = self.lam / (2 * (self.lam + self.mu))
        elif self.name == "data_driven":
            fld = fit["field"]
            if fld["elements"] != n:
                raise ValueError(f"fit {self.name}: field.elements is {fld['elements']}, the tet mesh has {n}")
            if field is None:
                from ddsim.io.results import read_fit_field
                field = read_fit_field(path, fit)
            strains = field["strain"]
            qs = [np.concatenate([a, b]) for a, b in zip(field["log_E"], field["logit_2nu"])]
            # a field without `polynomial` predates the constant term: it was the bare M x M system;
            # one without `resolution` predates the sample selection: every sample is used
            self.model = models.build_rbf(strains, qs, n, fld["merge_radius"], fld.get("polynomial", "none"),
                                          field.get("resolution"), float(fld.get("min_resolution", 0.0)),
                                          fld.get("reference_q"))
            self.E, self.nu = nl.start_parameters(self.model, n)
        else:
            raise ValueError(f"fit: unknown solid model {self.name!r}")

    def frame(self, e, fr, u0=None):
        if self._K is None:         # the linear start's stiffness is the same for every frame
            self._K = self.body.mesh.stiffness(self.E, self.nu)
        lsol = lin.forward(self.body, e, fr, self.E, self.nu, K=self._K, analysed=self.name == "data_driven")
        act = lsol.active
        if self.name == "linear":
            return lsol.u, lsol.force
        if self.name == "neo_hookean":
            sol = nl.solve_neohookean(self.body, e, fr, self.mu, self.lam, act, self.s["load_steps"], u0=u0)
            return sol.u, sol.force
        steps = int(self.s["dd_load_steps"])
        sol = nl.solve_data_driven(self.body, e, fr, self.model, act, steps, tol=float(self.s["dd_tol"]),
                                   u0=lsol.u if steps == 1 else None, linear=lsol)
        self.newton_iterations.append(sol.iterations)
        if not sol.extra["converged"]:
            self.unconverged.append(f"{e.name}:{fr.index}")
            log(f"data_driven on {e.name} frame {fr.index}: fixed point not converged "
                f"(last Newton step {sol.extra['last_step_rel']:.1e} of the largest displacement); the last iterate is used")
        return sol.u, sol.force


def simulate_experiment(sim, e):
    """(errors dict, [(frame, u, force)])."""
    dists, fres, out = [], [], []
    u = None
    for fr in e.frames:
        try:
            u, F = sim.frame(e, fr, u)
        except SolveError as err:
            log(f"{sim.name} on {e.name} frame {fr.index}: {err}")
            return {"mean_vertex_error_mm": 0.0, "max_vertex_error_mm": 0.0, "force_rms_N": None,
                    "failed": str(err)}, out
        dists.append(frame_errors(e, fr, u))
        fres.append(F - fr.force)
        out.append((fr, u, F))
    return summarize(dists, fres), out


# --- posterior ---------------------------------------------------------------------------------

class GaussianLinearized:
    """log p(theta, log s) with r(theta) = r0 + J (theta - theta0), residual scale s free (the
    bundle's noise levels may be off); flat prior in the box."""

    def __init__(self, r0, J, theta0, lo, hi):
        self.rr = float(r0 @ r0)
        self.Jr = J.T @ r0
        self.JJ = J.T @ J
        self.N = len(r0)
        self.theta0, self.lo, self.hi = theta0, lo, hi
        self.ndim = len(theta0) + 1

    def __call__(self, x):
        th, ls = x[:-1], x[-1]
        if np.any(th < self.lo) or np.any(th > self.hi) or abs(ls) > 10:
            return -np.inf
        d = th - self.theta0
        q = self.rr + 2 * d @ self.Jr + d @ self.JJ @ d
        return -0.5 * q * np.exp(-2 * ls) - self.N * ls


def sample_posterior(post, theta_hat, seed, walkers, steps, burn):
    import emcee
    rng = np.random.default_rng(seed)
    nw = max(walkers, 2 * post.ndim + 2)
    cov = np.linalg.pinv(post.JJ + 1e-9 * np.eye(len(post.JJ)))
    sd = np.sqrt(np.clip(np.diag(cov), 1e-12, 1.0))
    s0 = np.log(np.sqrt(max(post.rr, 1e-12) / post.N))
    p0 = np.concatenate([theta_hat, [s0]]) + rng.standard_normal((nw, post.ndim)) * np.concatenate([0.3 * sd, [0.02]])
    p0[:, :-1] = np.clip(p0[:, :-1], post.lo + 1e-9, post.hi - 1e-9)
    sampler = emcee.EnsembleSampler(nw, post.ndim, post)
    sampler.random_state = np.random.RandomState(seed).get_state()
    sampler.run_mcmc(p0, steps, progress=False)
    return (sampler.get_chain(discard=burn, flat=True), sampler.get_log_prob(discard=burn, flat=True),
            float(np.mean(sampler.acceptance_fraction)))


def regions_of(body, s, logE_mean):
    """(names, volume fractions (k, n), how they were chosen) of the regions a user asks about
    (`fit.tissue.regions`: balls or ellipsoids); default `stiff` = the elements whose fitted log E
    is above the 90th percentile (a data-chosen region: no truth to compare it with)."""
    if s["regions"]:
        regs = regions.check_regions(s["regions"])
        return list(regs), regions.fractions(body.X, body.mesh.tets, regs), "fit.tissue.regions"
    m = logE_mean >= np.percentile(logE_mean, 90)
    return ["stiff"], m[None].astype(float), "top 10 % of the fitted field"


def ci(x):
    return [float(np.percentile(x, 5)), float(np.percentile(x, 95))]


# --- the fit stage --------------------------------------------------------------------------------

def run_fit(bundle_paths, model_name, cfg, out, posterior_out, plots_dir, tet_path=None):
    from ddsim.io import read_bundle, write_fit, write_posterior
    if model_name not in models.MODELS:
        raise ValueError(f"fit: {model_name!r} is not a solid model ({', '.join(models.MODELS)})")
    s = settings(cfg)
    bundles = [read_bundle(p) for p in bundle_paths]
    fitb = [b for b in bundles if b.experiment.get("role", "fit") == "fit"]
    if not fitb:
        raise ValueError(f"no fitting experiment among {', '.join(map(str, bundle_paths))} (experiment.role 'fit')")
    specimen = fitb[0].specimen["name"]
    body = load_body(tet_path, fitb)
    n = body.mesh.n_elements
    exps = build(fitb, body, s)
    log(f"{specimen}/{model_name}: {len(exps)} fitting experiments, "
        f"{sum(len(e.frames) for e in exps)} frames, {n} elements")
    t0 = time.time()
    # the homogeneous linear fit: the linear baseline, and the data-driven fit's start and reference
    kind = "neo_hookean" if model_name == "neo_hookean" else "linear"
    q_h, cost_h, st_h, prob = models.fit_homogeneous(body, exps, kind)
    stages = [{"stage": f"homogeneous {kind}", "cost": cost_h, **st_h}]
    result = {"specimen": specimen, "model": model_name, "stages": stages,
              "noise": {k: max(float(b.noise.get(k, 0.0)) for b in fitb) for k in ("position_m", "force_rel", "force_offset_N")}}
    pc = s["posterior"]
    rng_seed = s["seed"] + models.MODELS.index(model_name)
    if model_name in ("linear", "neo_hookean"):
        r0, J = prob.evaluate(q_h, jacobian=True)
        fit_seconds = time.time() - t0
        lo, hi = ((np.array([0.0, -4.0]), np.array([np.log(1e9), 4.0])) if kind == "linear"
                  else (np.log([0.3, 0.3]), np.log([1e9, 1e10])))
        post = GaussianLinearized(r0, J, q_h, lo, hi)
        chain, lp, acc = sample_posterior(post, q_h, rng_seed, pc["walkers"], pc["steps"], pc["burn"])
        if kind == "linear":
            E, nu = float(np.exp(q_h[0])), float(0.5 / (1 + np.exp(-q_h[1])))
            Es, nus = np.exp(chain[:, 0]), 0.5 / (1 + np.exp(-chain[:, 1]))
            result["parameters"] = {"E": _const(E, "Pa"), "nu": _const(nu, "1")}
            result["reference"] = {"E": _ref(E, Es, "Pa"), "nu": _ref(nu, nus, "1")}
            names = ["log_E", "logit_2nu", "log_noise_scale"]
        else:
            mu, lam = np.exp(q_h)
            mus, lams = np.exp(chain[:, 0]), np.exp(chain[:, 1])
            Es = mus * (3 * lams + 2 * mus) / (lams + mus)
            result["parameters"] = {"mu": _const(mu, "Pa"), "lambda": _const(lam, "Pa")}
            result["reference"] = {"mu": _ref(mu, mus, "Pa"), "lambda": _ref(lam, lams, "Pa"),
                                   "E_small_strain": _ref(float(mu * (3 * lam + 2 * mu) / (lam + mu)), Es, "Pa")}
            names = ["log_mu", "log_lambda", "log_noise_scale"]
        sims, extra = {}, {}
        sim = Simulator({**result, "model": model_name}, body, s)
    else:
        post_exps, split = build(fitb, body, s, frames="shallow"), None
        if s["region_refine"]:
            body_r = scene.body(*fem.subdivide(body.X, body.mesh.tets))
            split = (body_r, build(fitb, body_r, s, frames="shallow"))
        fit_seconds, chain, lp, acc, names, sims, sim, extra = _fit_data_driven(body, exps, q_h, s, result, rng_seed, pc, t0,
                                                                                post_exps, split)
        result["field"]["arrays"] = os.path.basename(str(posterior_out))
    result["fit_seconds"] = fit_seconds
    result["posterior"] = {"method": ("emcee on the forward model linearized at the fit" if model_name != "data_driven" else
                                      ("emcee on the specimen-level region model (ddsim.tissue.regions) linearized at its fit: per-frame "
                                       "disc depth offsets, the split mesh's discretization error, free marker and force noise scales")),
                           "acceptance": acc,
                           "samples": int(len(chain))}
    errors, curves = {}, {}
    for e in exps:
        errors[e.name], sims[e.name] = simulate_experiment(sim, e)
        errors[e.name].pop("failed", None)
    result["errors"] = errors
    _fit_plots(plots_dir, specimen, model_name, body, exps, sims, result, extra.get("field_log_E"))
    if "field" in result and os.path.dirname(os.path.abspath(str(posterior_out))) != os.path.dirname(os.path.abspath(str(out))):
        raise ValueError(f"{posterior_out}: the data-driven field is stored in the posterior npz, which must sit beside {out}")
    write_posterior(posterior_out, chain, names, lp, **extra)
    write_fit(out, result)
    log(f"{model_name}: done in {fit_seconds:.1f} s fit, {time.time() - t0:.1f} s in all")
    return result


def _const(v, units):
    return {"measure": "constant", "knots": [0.0], "values": [float(v)], "units": units}


def _ref(v, samples, units, at="homogeneous"):
    return {"value": float(np.median(samples)), "fit": float(v), "units": units, "at": at, "ci90": ci(samples)}


def _fit_data_driven(body, exps, q_h, s, result, seed, pc, t0, post_exps=None, split=None):
    """The per-example fits, the RBF, and the region posterior on `post_exps` (the shallow frames;
    `split` = (split body, its experiments) for the discretization error term)."""
    n = body.mesh.n_elements
    q_ref = np.concatenate([np.full(n, q_h[0]), np.full(n, q_h[1])])
    examples = [(e, [fr]) for e in exps for fr in e.frames]
    order = sorted(range(len(examples)), key=lambda i: -examples[i][1][0].depth)
    cv_ex = [examples[i] for i in order[:max(1, int(s["cv_examples"]))]]
    log(f"data_driven: cross-validating gamma on {len(cv_ex)} examples, {s['cv_folds']} marker folds")
    gamma, table = models.cross_validate_gamma(body, cv_ex, q_ref, s["gamma_grid"], s["cv_folds"], seed)
    log(f"data_driven: gamma = {gamma:g}; fitting {len(examples)} examples")
    gnu = s["gamma_nu_factor"] * gamma
    fits = models.fit_examples(body, examples, q_ref, gamma, gnu, ridge=s["ridge"], max_iter=s["max_iter"])
    strains = models.example_strains(body, fits)
    fit_seconds = time.time() - t0
    per_example = [r.seconds for r in fits]
    result["stages"].append({"stage": "cross-validation of gamma (held-out markers)", "table": table,
                             "gamma": gamma, "gamma_nu": gnu})
    result["stages"].append({"stage": "per-example Levenberg-Marquardt", "examples": len(fits),
                             "seconds_per_example": per_example,
                             "iterations": [r.iterations for r in fits], "costs": [r.cost for r in fits]})
    # the per-element samples go to the posterior npz (field.arrays): inline they made a 14 MB json
    result["field"] = {"elements": n, "merge_radius": float(s["merge_radius"]), "polynomial": s["rbf_polynomial"],
                       "gamma": gamma, "gamma_nu": gnu, "min_resolution": float(s["min_resolution"]),
                       "reference_q": [float(q_h[0]), float(q_h[1])],
                       "examples": [{"experiment": e.name, "frame": int(frs[0].index)} for e, frs in examples]}
    field_arrays = {"field_log_E": np.array([r.q[:n] for r in fits]), "field_logit_2nu": np.array([r.q[n:] for r in fits]),
                    "field_strain": np.asarray(strains, np.float64),
                    "field_resolution": np.array([r.resolution[:n] for r in fits])}
    H = field_arrays["field_resolution"]
    keep = models.informed(H, s["min_resolution"])
    log(f"data_driven: the examples' data set {', '.join(f'{h:.1f}' for h in H.sum(1))} effective log E parameters; "
        f"{keep.mean():.0%} of the samples kept (min_resolution {s['min_resolution']:g}), "
        f"{int((~keep.any(0)).sum())} of {n} elements without one take the homogeneous fit")
    logE = np.array([r.q[:n] for r in fits])
    logE_mean = logE.mean(0)
    names, frac, how = regions_of(body, s, logE_mean)
    # the specimen-level region model fitted to the shallow frames of every fitting bundle (not the
    # regularized field: its gamma ||L p||^2 smooths a stiff region into its surroundings)
    refined = None
    if split is not None:
        # fem.subdivide puts child j of element e at j n + e: the same region on both meshes
        refined = (split[0], [(e, fr) for e in split[1] for fr in e.frames], np.tile(frac, (1, 8)))
    frames = [(e, fr) for e in (post_exps or exps) for fr in e.frames]
    log(f"data_driven: region posterior ({', '.join(names)}) on {len(frames)} shallow frames"
        + (f", discretization error from the {refined[0].mesh.n_elements}-element split mesh" if refined else ""))
    rf, chain, lp, acc, qs, pnames = regions.region_posterior(
        body, frames, frac, names, q_h, seed, pc["walkers"], pc["steps"], pc["burn"], max_iter=s["max_iter"],
        refined=refined, depth_sigma_factor=float(s["depth_sigma_factor"]), stiffening=bool(s["region_stiffening"]))
    ref = {}
    fit_vals = regions.quantities(rf.theta[None], names)
    for key, smp in qs.items():
        units = "Pa" if key.startswith("E_") else "1"
        ref[key] = _ref(float(fit_vals[key][0]), smp, units,
                        at=f"specimen-level region model ({how}), small-strain Young's modulus")
    result["reference"] = ref
    n_model = len(names) + 2 + int(rf.stiffening)         # the moduli, nu [and kappa]; then one depth offset per frame
    result["stages"].append({"stage": "region model (Gauss-Newton, linear FEM, shallow frames)",
                             "frames": [{"experiment": e.name, "frame": int(fr.index)} for e, fr in frames],
                             "iterations": rf.iterations,
                             "theta": dict(zip(pnames, [float(v) for v in rf.theta[:n_model]])),
                             "depth_offsets_m": [float(v) for v in rf.theta[n_model:]],
                             "noise_scale_median": {"markers": float(np.exp(np.median(chain[:, -2]))),
                                                    "force": float(np.exp(np.median(chain[:, -1])))}})
    names_out = pnames
    result["regions"] = {nm: {"volume_m3": float(f @ body.mesh.vol), "elements_touched": int(np.count_nonzero(f))}
                         for nm, f in zip(names, frac)}
    result["parameters"] = {"E_median": _const(float(np.exp(np.median(logE))), "Pa")}
    names = names_out
    sim = Simulator({**result, "model": "data_driven"}, body, s, field={
        "log_E": field_arrays["field_log_E"], "logit_2nu": field_arrays["field_logit_2nu"], "strain": field_arrays["field_strain"],
        "resolution": field_arrays["field_resolution"]})
    log(f"data_driven: {np.mean(per_example):.2f} s per example, gamma {gamma:g}")
    return fit_seconds, chain, lp, acc, names, {}, sim, field_arrays


# --- plots ---------------------------------------------------------------------------------------

def _fit_plots(plots_dir, specimen, model_name, body, exps, sims, result, field_logE=None):
    from ddsim import plots as P
    series = _force_depth_series(exps, {model_name: sims})
    for name, ser in series.items():
        force_depth(os.path.join(plots_dir, f"{model_name}_{name}_force.png"),
                             f"{specimen} {name}: {model_name} fit", ser)
    if model_name == "data_driven":
        n = body.mesh.n_elements
        logE = np.mean(field_logE, axis=0)
        from ddsim.tissue import views
        views.field_cut(os.path.join(plots_dir, "data_driven_youngs_modulus.png"), body, np.exp(logE[:n]),
                        f"{specimen}: fitted Young's modulus (Pa), mean over examples, cut")


def force_depth(path, title, series):
    """Probe force against disc depth, measured and simulated (the cloth plots' series style)."""
    from ddsim import plots as P
    P._series(path, title, series, "disp_mm", "force_N", "disc depth below first contact (mm)", "probe force (N)")


def _force_depth_series(exps, sims_by_model):
    """Per experiment: measured force vs disc depth, and each model's simulated force."""
    out = {}
    colors = {"data_driven": "C0", "linear": "C1", "neo_hookean": "C2"}
    for e in exps:
        depth = np.array([fr.depth for fr in e.frames]) * 1e3
        F = np.array([fr.force.sum() for fr in e.frames])
        ser = [{"label": "measured", "disp_mm": depth, "force_N": F, "style": "k.-"}]
        for m, sims in sims_by_model.items():
            got = sims.get(e.name)
            if not got:
                continue
            d = np.array([fr.depth for fr, _, _ in got]) * 1e3
            ser.append({"label": m, "disp_mm": d, "force_N": np.array([Fs.sum() for _, _, Fs in got]),
                        "style": "-", "color": colors.get(m)})
        out[e.name] = ser
    return out


# --- the validate stage -----------------------------------------------------------------------

def run_validate(fit_paths, bundle_paths, out, plots_dir, tet_path=None, cfg=None):
    from ddsim import plots as P
    from ddsim.io import read_bundle, read_fit, write_validation
    from ddsim.tissue import views
    s = settings(cfg or {})
    fits = [read_fit(p) for p in fit_paths]
    bundles = [read_bundle(p) for p in bundle_paths]
    specimen = bundles[0].specimen["name"]
    body = load_body(tet_path, bundles)
    exps = build(bundles, body, s, frames="all")
    rows, sims, unconverged = [], {}, {}
    for path, fit in zip(fit_paths, fits):
        sim = Simulator(fit, body, s, path=path)
        unconverged[fit["model"]] = sim.unconverged
        sims[fit["model"]] = {}
        for e in exps:
            log(f"{fit['model']} on {e.name}")
            err, got = simulate_experiment(sim, e)
            sims[fit["model"]][e.name] = got
            row = {"model": fit["model"], "experiment": e.name, "held_out": e.role != "fit",
                   "fit_seconds": float(fit["fit_seconds"]), **{k: err[k] for k in
                   ("mean_vertex_error_mm", "max_vertex_error_mm", "force_rms_N")}}
            rows.append(row)
    doc = {"specimen": specimen, "kind": "solid", "rows": rows,
           "meta": {"unconverged_frames": unconverged, "errors_on": "markers"}}
    write_validation(out, doc)
    models_ = [f["model"] for f in fits]
    cell = {(r["model"], r["experiment"]): r for r in rows}
    table = [[e.name + (" (held out)" if cell[(models_[0], e.name)]["held_out"] else "")]
             + [f"{cell[(m, e.name)]['mean_vertex_error_mm']:.2f}" for m in models_] for e in exps]
    P.table(os.path.join(plots_dir, "validation_table.png"), f"{specimen}: mean marker error (mm)",
            ["experiment"] + models_, table)
    series = _force_depth_series(exps, sims)
    for e in exps:
        if e.role != "fit":
            force_depth(os.path.join(plots_dir, f"{e.name}_force_depth.png"),
                                 f"{specimen} {e.name} (held out): force vs depth", series[e.name])
            errs = {}
            for m in models_:
                got = sims[m].get(e.name)
                if got:
                    fr, u, _ = got[-1]
                    pe = np.full(len(e.marker_rest), np.nan)
                    pe[fr.mask] = frame_errors(e, fr, u) * 1e3
                    errs[m] = (e.predict(u), pe)
            if errs:
                views.error_map(os.path.join(plots_dir, f"{e.name}_error_map.png"), body, errs,
                                f"{specimen} {e.name}: marker error (mm) at the deepest frame")
    return doc
