"""Follow-up pokes for a localized cause the held-out test did not confirm (docs/diagnose.md,
"Follow-up pokes"): the sites where one more poke's predicted markers and force separate the
current model from the fitted extension the most, against the rig's noise and its depth error.

Under Gaussian noise the expected log-likelihood ratio of one more frame between two models is
half its whitened squared separation |L (r_ext - r_cur)|^2 (L: the depth-noise whitening of
ddsim.diagnose.solid.depth_whitening), so that is the score of a site. The design's predictions
are linear (the extension's ball on the linear part of the current model): it is the ball's place
that decides where to poke, and a linear solve per trial keeps a scan of sites cheap.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from ddsim.tissue import bc, linear as lin
from ddsim.tissue.scene import Frame

SEPARATE = 0.7         # a new site at least this many grid spacings from every other poke's site
MIN_HELD = 3           # surface vertices a suggested disc must hold on the fitting mesh


def programs(experiments):
    """Distinct (probe_diameter_m, depths_m) of the fitting pokes' experiment blocks: the probes and
    depth schedules the rig already runs."""
    out = []
    for x in experiments:
        p = (float(x["probe_diameter_m"]), tuple(float(d) for d in x["depths_m"]))
        if p not in out:
            out.append(p)
    return out


def poke_frame(body, template, site, radius, depth, stick=False, margin=0.0, index=0):
    """A frame of a hypothetical poke as the rig makes one: above `site` (x, y), the disc's axis
    into the surface along its inward normal there, pushed `depth` past the first surface point
    it meets; every marker observed. None when the footprint holds fewer than MIN_HELD surface
    vertices (a disc on one or two vertices is a point load whose prediction is the mesh's)."""
    X = body.X
    up = body.boundary & (body.normals[:, 2] > 0.5)
    lat = np.linalg.norm(X[:, :2] - np.asarray(site, float)[None], axis=1)
    near = up & (lat <= max(radius, body.edge))
    if not near.any():
        return None
    axis = -body.normals[near].mean(0)
    axis /= np.linalg.norm(axis)
    i = np.flatnonzero(near)[np.argmin(lat[near])]
    p0 = np.array([site[0], site[1], X[i, 2]])
    r = X - p0
    lateral = np.linalg.norm(r - np.outer(r @ axis, axis), axis=1)
    under = body.boundary & (lateral <= radius) & (body.normals @ axis < -0.2)
    if not under.any():
        return None
    first = float(np.min(r[under] @ axis))            # the disc plane where it meets the surface
    disc = bc.Disc(p0 + (first + depth) * axis, axis, radius, stick, margin)
    cand = disc.candidates(X, body.normals, body.boundary)
    if len(cand) < MIN_HELD:
        return None
    M = len(template.marker_rest)
    return Frame(index, [disc], [cand], np.zeros(1), template.marker_rest.copy(), np.ones(M, bool), depth)


def _linear(spec):
    """The spec's linear part (its ball kept): what the design predicts with."""
    from ddsim.diagnose.solid import Spec
    keep = [i for i, c in enumerate(spec.causes) if c == "heterogeneity"]
    theta = np.concatenate([spec.theta[:2], spec.theta[[2 + i for i in keep]]])
    return Spec(theta, tuple(spec.causes[i] for i in keep), spec.ball, "linear")


def separation(body, e, fr, cur, ext, depth_sigma):
    """Whitened squared separation |L (r_ext - r_cur)|^2 of one frame between two specs (eq. of the
    module docstring), with the frame's depth noise (sd depth_sigma) marginalized as in the fit."""
    from ddsim.diagnose.solid import depth_direction, frame_reduction, solve_frame
    E, nu = lin.params(cur.theta[:2], 1)
    act = lin.forward(body, e, fr, E[0], nu[0]).active
    red = frame_reduction(body, e, fr, act)
    s0 = solve_frame(body, e, fr, cur, act, red=red)
    fr = replace(fr, force=np.asarray(s0.force, float))         # the force's noise sd at the prediction
    r0 = lin.residual(e, fr, s0)
    d = lin.residual(e, fr, solve_frame(body, e, fr, ext, act, red=red)) - r0
    w = depth_direction(body, e, fr, cur, act, depth_sigma, r0) if depth_sigma > 0 else None
    if w is not None:
        n, beta = w
        d = d - beta * n * (n @ d)
    return float(d @ d)


def followup(body, exps, experiments, cur, ext, opts, depth_sigma):
    """Up to opts["followup_pokes"] new pokes, greedily the best-separating site and program on a
    grid followup_spacing_m apart, none within SEPARATE spacings of an existing or chosen site:
    dict with `pokes` (experiment blocks for the rig, each with its predicted `separation` over
    its depths) and `map` (the best separation per scanned site at its program's deepest depth)."""
    t0 = time.process_time()
    cur, ext = _linear(cur), _linear(ext)
    template = exps[0]
    d0 = template.frames[0].discs[0]
    progs = programs(experiments)
    h = float(opts["followup_spacing_m"])
    X = body.X
    lo, hi = X[:, :2].min(0), X[:, :2].max(0)
    rmax = 0.5 * max(p[0] for p in progs)
    xs = np.arange(lo[0] + rmax, hi[0] - rmax + 1e-9, h)
    ys = np.arange(lo[1] + rmax, hi[1] - rmax + 1e-9, h)
    xs += 0.5 * (hi[0] - rmax - xs[-1] - (lo[0] + rmax - xs[0]))         # centre the grid
    ys += 0.5 * (hi[1] - rmax - ys[-1] - (lo[1] + rmax - ys[0]))
    trials = []                                      # (separation at the deepest depth, site, program)
    for x in xs:
        for y in ys:
            for p in progs:
                fr = poke_frame(body, template, (x, y), 0.5 * p[0], max(p[1]), d0.stick, d0.margin)
                if fr is not None:
                    trials.append((separation(body, template, fr, cur, ext, depth_sigma), (float(x), float(y)), p))
    taken = [np.asarray(x["site_m"], float) for x in experiments]
    first = 1 + sum(str(x.get("name", "")).startswith("followup_") for x in experiments)
    chosen = []
    for s, site, p in sorted(trials, key=lambda t: -t[0]):
        if len(chosen) >= int(opts["followup_pokes"]):
            break
        if any(np.linalg.norm(np.asarray(site) - t) < SEPARATE * h for t in taken):     # the next grid site is allowed
            continue
        taken.append(np.asarray(site))
        total = sum(separation(body, template, fr, cur, ext, depth_sigma)
                    for fr in (poke_frame(body, template, site, 0.5 * p[0], d, d0.stick, d0.margin) for d in p[1])
                    if fr is not None)
        chosen.append({"name": f"followup_{first + len(chosen):02d}", "probe_diameter_m": p[0], "site_m": list(site),
                       "depths_m": list(p[1]), "role": "fit", "separation": float(total)})
    best = {}
    for s, site, p in trials:
        if s > best.get(site, (-1.0,))[0]:
            best[site] = (s, p[0])
    return {"pokes": chosen, "map": [{"site_m": list(k), "separation": v[0], "probe_diameter_m": v[1]}
                                     for k, v in best.items()],
            "spacing_m": h, "trials": len(trials), "seconds": time.process_time() - t0}


def experiments(doc):
    """The follow-up pokes of a diagnosis (its `followup` block) as tissue experiments for the rig."""
    keys = ("name", "probe_diameter_m", "site_m", "depths_m", "role")
    return [{"type": "probe", **{k: p[k] for k in keys}} for p in (doc.get("followup") or {}).get("pokes", [])]
