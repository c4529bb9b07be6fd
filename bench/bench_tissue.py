"""Soft-tissue benchmarks (printed figures, not timed tests): per-example fit time at ~1,805
elements (the notes: ~20 min per example), one data-driven nonlinear static solve at ~1,805 and
~8,261 elements (goal: < 50 ms at 1,805), one linear solve, peak memory, and with --bundle the
tetrahedralize stage on a rig bundle's rest surface.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_tissue.py [--large] [--bundle results/pillow/measured/poke_01]

The meshes are boxes split into tets (a 120 x 120 x 60 mm pillow on a fixed plate); observations
are synthetic (a stiff inclusion, 0.3 mm marker noise) - this measures speed, not accuracy.
"""
from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from ddsim.io.bundle import Support
from ddsim.tissue import bc, linear, models, nonlinear as nl, scene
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


def bench(div, fit=True):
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
    model = models.build_rbf(models.example_strains(body, fits), [r.q for r in fits], n, 2e-3)
    e, fr = exps[0], exps[0].frames[-1]
    E0, nu0 = linear.params(q_ref, n)
    act = linear.forward(body, e, fr, E0, nu0).active
    t = time.perf_counter()
    reps = 5
    for _ in range(reps):
        linear.forward(body, e, fr, E0, nu0, active=act)
    print(f"one linear static solve: {(time.perf_counter() - t) / reps * 1e3:.1f} ms")
    for steps in (1, 2, 4):
        times = []
        for fr_ in e.frames:
            t = time.perf_counter()
            lsol = linear.forward(body, e, fr_, E0, nu0)
            t_lin = time.perf_counter() - t
            sol = nl.solve_data_driven(body, e, fr_, model, lsol.active, n_steps=steps,
                                       u0=lsol.u if steps == 1 else None)
            times.append(time.perf_counter() - t)
            print(f"data-driven nonlinear static solve, {steps} increment(s), depth {fr_.depth * 1e3:.0f} mm: "
                  f"{times[-1] * 1e3:.1f} ms incl. the {t_lin * 1e3:.0f} ms linear start ({sol.iterations} Newton iterations, {sol.extra['halvings']} "
                  f"line-search halvings, converged {sol.extra['converged']}, last step "
                  f"{sol.extra['last_step_rel']:.1e} of max |u|)")
    print(f"peak memory so far: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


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


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--large", action="store_true", help="also the ~8,261-element mesh")
    ap.add_argument("--bundle", help="a solid bundle folder: also time stage tetrahedralize on its rest surface")
    ap.add_argument("--epsilon-rel", type=float, default=1e-3)
    a = ap.parse_args()
    bench((10, 10, 3))            # 1,800 elements
    if a.large:
        bench((15, 15, 6))        # 8,100 elements
    if a.bundle:
        bench_tets(a.bundle, [1805, 8261] if a.large else [1805], a.epsilon_rel)
