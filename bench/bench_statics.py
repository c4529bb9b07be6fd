"""One static solve (hanging sample pulled by a cord, St.VK) at about 1k, 4k and 16k vertices:
seconds (wall and CPU: on a shared machine the CPU time is the reproducible figure), Newton iterations,
and the growth exponent of the cost (goal: no faster than n^1.5). The first solve on a mesh includes
building the Hessian's sparsity pattern (once per mesh)."""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import time

import numpy as np

from ddsim.cloth.mesh import grid_mesh
from ddsim.cloth.models import build_model
from ddsim.cloth.statics import ClipBC, FrameBC, Scene


def solve(n):
    mesh = grid_mesh(0.1, 0.1, n, n)
    model = build_model("stvk", mesh)
    X = np.column_stack([mesh.uv[:, 1] - 0.05, np.zeros(len(mesh.uv)), -mesh.uv[:, 0]])
    top, bot = np.flatnonzero(mesh.uv[:, 0] < 1e-9), np.flatnonzero(mesh.uv[:, 0] > 0.1 - 1e-9)
    sc = Scene(model, X, 0.2 * mesh.vertex_areas(), [ClipBC(top, False), ClipBC(bot, True, 0.01)])
    bc = FrameBC([np.eye(4), np.eye(4)], [None, np.array([0.3, 0.0, -1.5])], np.array([0, 0, -9.81]))
    t, c = time.perf_counter(), time.process_time()
    _, info = sc.solve(bc, X.copy())
    return mesh.n_vertices, time.perf_counter() - t, info.iterations, time.process_time() - c


if __name__ == "__main__":
    rows = [solve(n) for n in (31, 63, 126)]
    for v, s, it, c in rows:
        print(f"static solve: {v:6d} vertices  {s:7.2f} s wall  {c:7.2f} s CPU  {it} Newton and chord steps")
    v = np.array([r[0] for r in rows], float)
    # per solve: the iterations include the chord steps (a gradient each, no Hessian or factorization)
    for k, what in ((1, "wall"), (3, "CPU")):
        s = np.array([r[k] for r in rows])
        print(f"cost ({what}) per static solve grows as n^{np.polyfit(np.log(v), np.log(s), 1)[0]:.2f} (goal <= 1.5)")
