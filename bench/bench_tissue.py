"""Soft-tissue benchmarks (printed figures, not timed tests): per-example fit time at ~1,805
elements (the notes: ~20 min per example), one data-driven nonlinear static solve at ~1,805 and
~8,261 elements (goal: < 50 ms at 1,805), one linear solve, peak memory, and with --bundle the
tetrahedralize stage on a rig bundle's rest surface.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_tissue.py [--large] [--bundle results/pillow/measured/poke_01]
        [--no-continuation]
    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_tissue.py --coverage 20 [--world-elements 6000]
        [--no-depth-stiffening] [--depths 0.002 0.004 0.006] [--frames 3] [--seed0 1]

--coverage N: N seeded virtual-rig datasets (rig.virtual.tissue: its own mesh, the foam pillow's
stiffening neo-Hookean truth with its stiff inclusion, sensor noise), each fitted with the
specimen-level region model (ddsim.tissue.regions, the inclusion's ellipsoid as the user's region)
and its emcee posterior (the stage's defaults: three 30 mm pokes to 2, 4, 6 mm, the region model on
the three frames with its stiffening-with-depth term); prints how often the 90 % interval holds the truth (the truth's small-strain
E averaged over the region and over the rest, on the same quadrature) for E_rest, E_lump and the ratio.

The meshes are boxes split into tets (a 120 x 120 x 60 mm pillow on a fixed plate); observations
are synthetic (a stiff inclusion, 0.3 mm marker noise) - this measures speed, not accuracy.
"""
from __future__ import annotations

from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import resource
import time

import numpy as np

from ddsim.io.bundle import Support
from ddsim.tissue import bc, linear, models, nonlinear as nl, scene
from ddsim.tissue import fem
from ddsim.tissue.fem import box_mesh


def setup(div):
    X, T = box_mesh((0.12, 0.12, 0.06), div)
    body = scene.body(X, T)
    g = np.linspace(0.01, 0.11, 8)
    mr = np.array([[x, y, 0.06] for x in g for y in g])
    base = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="fixed")], 1e-6)
    cent = X[body.mesh.tets].mean(1)
    E = np.where(np.linalg.norm(cent - [0.06, 0.06, 0.04], axis=1) < 0.025, 1e5, 2e4)
    rng = np.random.default_rng(0)
    exps = []
    for i, (cx, cy) in enumerate([(0.06, 0.06), (0.045, 0.07), (0.075, 0.05)]):
        frs = []
        for j, d in enumerate((3e-3, 6e-3)):
            disc = bc.Disc(np.array([cx, cy, 0.06 - d]), np.array([0, 0, -1.0]), 0.015)
            fr = scene.Frame(j, [disc], [disc.candidates(X, body.normals, body.boundary)], np.zeros(1), mr.copy(),
                             np.ones(len(mr), bool), d)
            frs.append(fr)
        e = scene.Experiment(f"poke{i}", "fit", "probe", frs, scene.embed(body.mesh, mr), mr, base, 3e-4, 0.01, 0.01)
        for fr in frs:
            s = linear.forward(body, e, fr, E * (1 + 40 * fr.depth), 0.4)
            fr.obs = e.predict(s.u) + rng.normal(0, 3e-4, mr.shape)
            fr.force = s.force * (1 + 0.01 * rng.normal())
        exps.append(e)
    return body, exps


REPEATS = 3         # passes over the cold solves


def bench(div, fit=True, solve_kw=None):
    body, exps = setup(div)
    n = body.mesh.n_elements
    print(f"--- {n} elements, {body.mesh.n_vertices} vertices")
    t = time.perf_counter()
    q_h, _, _, _ = models.fit_homogeneous(body, exps, "linear")
    print(f"homogeneous linear fit (IPOPT, {sum(len(e.frames) for e in exps)} frames): {time.perf_counter() - t:.2f} s")
    q_ref = np.concatenate([np.full(n, q_h[0]), np.full(n, q_h[1])])
    examples = [(e, [fr]) for e in exps for fr in e.frames]
    fits = models.fit_examples(body, examples, q_ref, 1.0, 10.0, progress=False)
    secs = [r.seconds for r in fits]
    print(f"per-example LM fit: mean {np.mean(secs):.2f} s, max {np.max(secs):.2f} s over {len(secs)} examples "
          f"(iterations {[r.iterations for r in fits]})")
    strains = models.example_strains(body, fits)
    E0, nu0 = linear.params(q_ref, n)
    e = exps[0]
    act = linear.forward(body, e, e.frames[-1], E0, nu0).active
    t = time.perf_counter()
    reps = 5
    for _ in range(reps):
        linear.forward(body, e, e.frames[-1], E0, nu0, active=act)
    print(f"one linear static solve: {(time.perf_counter() - t) / reps * 1e3:.1f} ms")
    from ddsim.tissue.stage import DEFAULTS
    H = np.array([r.resolution[:n] for r in fits])
    print(f"effective log E parameters per example (model resolution): {np.round(H.sum(1), 1).tolist()}")
    mr_default = DEFAULTS["min_resolution"]
    for polynomial, mr in (("none", mr_default), ("none", 0.0), ("constant", mr_default)):
        model = models.build_rbf(strains, [r.q for r in fits], n, 2e-3, polynomial, H, mr, q_h)
        # the linear start as stage.Simulator's: the model's own small-strain material, its K once per model
        E0, nu0 = nl.start_parameters(model, n)
        K0 = body.mesh.stiffness(E0, nu0)
        # every example frame, cold from the linear state (Newton, whole load), REPEATS times: each
        # frame's time is its median over the passes (this VM's speed drifts by up to 30 % within
        # a minute; a pass is the same computation, the first one also fills the model's caches)
        passes = []
        for _ in range(REPEATS):
            cold = []
            for e in exps:
                for fr_ in e.frames:
                    t = time.perf_counter()
                    lsol = linear.forward(body, e, fr_, E0, nu0, K=K0, analysed=True)     # as stage.Simulator.frame
                    sol = nl.solve_data_driven(body, e, fr_, model, lsol.active, u0=lsol.u, linear=lsol,
                                               **(solve_kw or {}))
                    cold.append((time.perf_counter() - t, sol, fr_))
            passes.append([c[0] for c in cold])
        ms = np.median(np.array(passes), axis=0) * 1e3
        first = np.median(passes[0]) * 1e3
        ferr = np.array([abs(c[1].force[0] - c[2].force[0]) / c[2].force[0] for c in cold])
        tag = " (the default)" if polynomial == DEFAULTS["rbf_polynomial"] and mr == mr_default else ""
        print(f"data-driven nonlinear static solve, RBF polynomial {polynomial!r}, min_resolution {mr:g}{tag}, cold (linear start, whole load) on the "
              f"{len(cold)} example frames: median {np.median(ms):.0f} ms, max {ms.max():.0f} ms incl. the linear start "
              f"(each frame's median over {REPEATS} passes; the first pass alone: median {first:.0f} ms); "
              f"Newton iterations (tangents) {[c[1].iterations for c in cold]}, Anderson start steps "
              f"{[c[1].extra.get('start_steps', 0) for c in cold]}, converged {sum(c[1].extra['converged'] for c in cold)}"
              f"/{len(cold)}; |force - measured| / measured at the examples' own loads: median {np.median(ferr):.1%}, "
              f"max {ferr.max():.1%}")
        seq = poke_sequence(body, exps, model, E0, nu0, K0, solve_kw=solve_kw)
        print(f"  interactive: a poke pushed 0.25 -> 6 mm in 0.25 mm steps at each of the 3 sites, each frame warm-"
              f"started from the last: median {np.median(seq[:, 0]):.0f} ms per frame, 90th percentile "
              f"{np.percentile(seq[:, 0], 90):.0f} ms, max {seq[:, 0].max():.0f} ms (Newton iterations median "
              f"{np.median(seq[:, 2]):.0f}, max {seq[:, 2].max():.0f}); {int((seq[:, 1] == 0).sum())} of "
              f"{len(seq)} frames not converged")
    print(f"peak memory so far: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


def poke_sequence(body, exps, model, E0, nu0, K0, step=0.25e-3, depth=6e-3, solve_kw=None):
    """(frames, 3) [ms, converged, Newton iterations] of each frame of a slow poke at every experiment's site, each
    solve warm-started from the previous frame's (the interactive use of the model); the time
    includes the linear solve that gives the frame's contact set."""
    rows = []
    for e in exps:
        fr0 = e.frames[0]
        d0 = fr0.discs[0]
        surface = d0.tip - d0.axis * fr0.depth
        u = None
        for dep in np.arange(step, depth + 1e-9, step):
            disc = bc.Disc(surface + d0.axis * dep, d0.axis, d0.radius)
            fr = scene.Frame(0, [disc], [disc.candidates(body.X, body.normals, body.boundary)], np.zeros(1),
                             fr0.obs, fr0.mask, dep)
            t = time.perf_counter()
            lsol = linear.forward(body, e, fr, E0, nu0, K=K0, analysed=True)
            sol = nl.solve_data_driven(body, e, fr, model, lsol.active, u0=lsol.u if u is None else u, linear=lsol,
                                       **(solve_kw or {}))
            rows.append(((time.perf_counter() - t) * 1e3, sol.extra["converged"], sol.iterations))
            u = sol.u
    return np.array(rows, float)


def bench_tets(bundle_path, targets, epsilon_rel):
    """Stage tetrahedralize's time (fTetWild, with its element-count search) on a bundle's rest surface."""
    from ddsim.io import read_bundle
    from ddsim.tetrahedralize import quality, tetrahedralize
    b = read_bundle(bundle_path)
    for n in targets:
        t = time.perf_counter()
        pts, tets, info = tetrahedralize(b.rest_xyz, b.triangles, n, epsilon_rel=epsilon_rel)
        q = quality(pts, tets)
        print(f"tetrahedralize {bundle_path} to {n} (epsilon_rel {epsilon_rel:g}): {len(tets)} tets in "
              f"{time.perf_counter() - t:.1f} s over {len(info['tries'])} fTetWild runs, min dihedral "
              f"{q['min_dihedral_deg']:.1f} deg")


COVERAGE_POKES = [("poke_01", [0.018, -0.015], 0.03), ("poke_02", [-0.02, 0.02], 0.03), ("poke_03", [0.02, 0.02], 0.03)]


def coverage_dataset(seed, folder, world_elements=6000, tet_elements=1500, depths=(0.002, 0.004, 0.006), epsilon_rel=1e-3,
                     posterior=(16, 400, 150), frames=3, truth="foam_pillow", refine=True, per_frame=True, stiffening=True):
    """One seeded dataset through capture -> tetrahedralize -> homogeneous fit -> region posterior:
    {quantity: (ci90, median, fit, truth)} and timings; stiffening: the region model's depth
    stiffening term (regions.region_posterior)."""
    from ddsim.io import read_bundle
    from ddsim.tetrahedralize import tetrahedralize
    from ddsim.tissue import regions, stage
    from rig.virtual.tissue import capture, truth_field
    world = {"shape": "pillow", "elements": world_elements, "seed": seed, "plate": "contact", "markers": 40,
             "truth": truth, "noise": {"position_m": 3e-4, "force_rel": 0.02, "force_offset_N": 0.01}}
    t0 = time.perf_counter()
    paths = []
    for name, site, dia in COVERAGE_POKES:
        spec = {"name": "pillow", "kind": "solid", "world": world,
                "experiment": {"name": name, "type": "probe", "role": "fit", "probe_diameter_m": dia,
                               "site_m": site, "depths_m": list(depths)}}
        capture(spec, f"{folder}/{name}", plot=False)
        paths.append(f"{folder}/{name}")
    t_cap = time.perf_counter() - t0
    bundles = [read_bundle(p) for p in paths]
    pts, tets, _ = tetrahedralize(bundles[0].rest_xyz, bundles[0].triangles, tet_elements, epsilon_rel=epsilon_rel,
                                  tolerance_rel=0.5)
    body = scene.body(pts, tets)
    s = stage.settings({"tissue": {"region_frames": frames}})
    exps = stage.build(bundles, body, s, frames="shallow")
    q_h, _, _, _ = models.fit_homogeneous(body, exps, "linear")
    inc = truth_field(world, np.zeros((1, 3)))["inclusion"]
    regs = regions.check_regions({"lump": {"center": inc["center_m"], "radii": inc["radii_m"]}})
    frac = regions.fractions(body.X, body.mesh.tets, regs)
    fr = [(e, f) for e in exps for f in e.frames]
    refined = None
    if refine:
        body_r = scene.body(*fem.subdivide(body.X, body.mesh.tets))
        refined = (body_r, [(e, f) for e in stage.build(bundles, body_r, s, frames="shallow") for f in e.frames],
                   np.tile(frac, (1, 8)))
    rf, chain, _, acc, qs, _ = regions.region_posterior(body, fr, frac, ["lump"], q_h, seed, *posterior, refined=refined,
                                                        per_frame=per_frame, stiffening=stiffening)
    c, r = regs["lump"]
    E_at = lambda P: truth_field(world, P)["youngs_modulus_Pa"]          # noqa: E731
    t_in = regions.truth_average(body.X, body.mesh.tets, c, r, E_at)
    t_out = regions.truth_average(body.X, body.mesh.tets, c, r, E_at, outside=True)
    truth_q = {"E_rest": t_out, "E_lump": t_in, "ratio_lump_to_rest": t_in / t_out}
    fit_q = regions.quantities(rf.theta[None], ["lump"])
    out = {k: (np.percentile(v, [5, 95]), float(np.median(v)), float(fit_q[k][0]), truth_q[k]) for k, v in qs.items()}
    return out, {"capture_s": t_cap, "total_s": time.perf_counter() - t0, "elements": len(tets),
                 "noise_scale": np.exp(np.median(chain[:, -2:], axis=0)), "acceptance": acc}


def bench_coverage(n, seed0=1, **kw):
    import tempfile
    hits = {}
    for seed in range(seed0, seed0 + n):
        with tempfile.TemporaryDirectory() as d:
            out, info = coverage_dataset(seed, d, **kw)
        row = []
        for k, (ci, med, fit_v, tv) in out.items():
            ok = bool(ci[0] <= tv <= ci[1])
            hits[k] = hits.get(k, 0) + ok
            row.append(f"{k} [{ci[0]:.4g}, {ci[1]:.4g}] truth {tv:.4g} (median/truth {med / tv:.3f}) {'in' if ok else 'OUT'}")
        print(f"seed {seed} ({info['elements']} tets, noise scales markers {info['noise_scale'][0]:.2f} force "
              f"{info['noise_scale'][1]:.2f}, {info['total_s']:.0f} s): " + "; ".join(row), flush=True)
    print(f"coverage over {n} seeded datasets (90 % intervals): "
          + ", ".join(f"{k} {v}/{n}" for k, v in hits.items()))
    return hits


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", action="store_true", help="also the ~8,261-element mesh")
    ap.add_argument("--bundle", help="a solid bundle folder: also time stage tetrahedralize on its rest surface")
    ap.add_argument("--epsilon-rel", type=float, default=1e-3)
    ap.add_argument("--coverage", type=int, default=0, help="only the coverage study over this many seeded datasets")
    ap.add_argument("--world-elements", type=int, default=6000,
                    help="coverage: the world's tet mesh (finer than the fitter's; 1,500 is ~1.37x stiffer than the split fit)")
    ap.add_argument("--tet-elements", type=int, default=1500)
    ap.add_argument("--no-refine", action="store_true", help="coverage: no discretization error term")
    ap.add_argument("--no-depth-stiffening", action="store_true",
                    help="coverage: without the region model's secant-stiffening-with-depth term (fit.tissue.region_stiffening)")
    ap.add_argument("--depths", type=float, nargs="+", default=[0.002, 0.004, 0.006], help="coverage: the pokes' depths, m")
    ap.add_argument("--frames", type=int, default=3, help="coverage: fit.tissue.region_frames (shallowest frames per poke)")
    ap.add_argument("--seed0", type=int, default=1, help="coverage: the first seed")
    ap.add_argument("--no-continuation", action="store_true",
                    help="data-driven solves without the fallback continuation from the constant-form interpolant")
    a = ap.parse_args()
    if a.coverage:
        bench_coverage(a.coverage, world_elements=a.world_elements, tet_elements=a.tet_elements, refine=not a.no_refine,
                       stiffening=not a.no_depth_stiffening, depths=tuple(a.depths), frames=a.frames, seed0=a.seed0)
        raise SystemExit(0)
    kw = {"continuation": ()} if a.no_continuation else {}
    bench((10, 10, 3), solve_kw=kw)            # 1,800 elements
    if a.large:
        bench((15, 15, 6), solve_kw=kw)        # 8,100 elements
    if a.bundle:
        bench_tets(a.bundle, [1805, 8261] if a.large else [1805], a.epsilon_rel)
