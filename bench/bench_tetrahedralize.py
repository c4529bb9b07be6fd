"""Benchmark of the tetrahedralize stage: fTetWild on the pillow's and the face's rest surfaces
at the element counts of Bickel et al. 2009 (1,805 and 8,261), three runs each: seed 0 twice (the
same checksum: ddsim.fetwild_seed) and seed 1 (the spread over seeds). Prints time, count,
quality, checksum.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_tetrahedralize.py
"""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import time

import numpy as np

from ddsim.tetrahedralize import canonical, checksum, quality, tetrahedralize
from rig.virtual.tissue.mesh import specimen_mesh


def surface(shape):
    """The rest surface the virtual rig writes for `shape` (its 12,000-element world's boundary)."""
    m = specimen_mesh(shape, 12000, np.random.default_rng(0))
    used = np.unique(m.faces)
    renum = np.full(m.n, -1)
    renum[used] = np.arange(len(used))
    return m.X[used], renum[m.faces]


def main():
    print(f"{'shape':7} {'target':>6} {'seed':>4} {'elements':>8} {'tries':>5} {'seconds':>8} "
          f"{'min dih':>7} {'rr mean':>7} {'rr min':>6}  checksum")
    for shape, target in (("pillow", 1805), ("face", 8261)):
        xyz, tris = surface(shape)
        for seed in (0, 0, 1):
            t0 = time.perf_counter()
            pts, tets, info = tetrahedralize(xyz, tris, target, seed=seed)
            dt = time.perf_counter() - t0
            q = quality(pts, tets)
            print(f"{shape:7} {target:6d} {seed:4d} {q['elements']:8d} {len(info['tries']):5d} {dt:8.1f} "
                  f"{q['min_dihedral_deg']:7.1f} {q['radius_ratio_mean']:7.2f} {q['radius_ratio_min']:6.2f}  "
                  f"{checksum(*canonical(pts, tets))[:12]}", flush=True)


if __name__ == "__main__":
    main()
