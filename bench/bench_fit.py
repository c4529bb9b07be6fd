"""Time to fit one model to one specimen's five fitting experiments at a fitting mesh of about
1,000 vertices (31 divisions; goal: under 60 s on 2 cores), per model, against a virtual-rig world
of >= 4x the vertices, with the split of the fit time between static solves, sensitivities and
the rest (IPOPT, residuals, knot insertion), the number of simulations (parameter vectors
evaluated) and frame solves, and peak memory. Wall-clock and CPU seconds are both printed: on a
shared machine the CPU time is the reproducible figure.

Usage: python bench/bench_fit.py [divisions] [--world-divisions N] [--models stvk,spring,...]
                                 [--bundles DIR] [--posterior] [--threads 2] [--coarse N]
"""
from ddsim.cli import one_blas_thread

one_blas_thread()      # as in a `ddsim` process: BLAS on one thread (before numpy loads)

import argparse
import resource
import tempfile
import time
from pathlib import Path

import yaml

from ddsim import fit as F
from ddsim.cloth import statics
from rig.virtual import capture

REPO = Path(__file__).resolve().parents[1]


class Clock:
    """Wall and CPU seconds and call counts spent inside wrapped functions (outermost calls only)."""

    def __init__(self):
        self.t = {}
        self.newton = 0

    def wrap(self, owner, name, label):
        fn = getattr(owner, name)

        def timed(*a, **k):
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                out = fn(*a, **k)
                if label == "solve":
                    self.newton += out[1].iterations
                return out
            finally:
                w, c, n = self.t.get(label, (0.0, 0.0, 0))
                self.t[label] = (w + time.perf_counter() - w0, c + time.process_time() - c0, n + 1)
        setattr(owner, name, timed)

    def get(self, label):
        return self.t.get(label, (0.0, 0.0, 0))


def bundles(cfg, div, wdiv, out):
    spec = {"name": "bench", "kind": "cloth", "world": dict(cfg["specimens"]["synthetic-stvk"]["world"])}
    spec["world"]["divisions"] = wdiv
    paths = []
    t = time.perf_counter()
    for name, e in cfg["cloth_experiments"].items():
        if e["role"] == "fit":
            p = out / name
            if not p.exists():             # a kept bundle is reused (same config, same world)
                capture({**spec, "experiment": {"name": name, **e}}, p, progress=False)
            paths.append(p)
    print(f"virtual rig at {wdiv} divisions (~{(wdiv + 1) ** 2} vertices): {time.perf_counter() - t:.1f} s "
          f"for {len(paths)} experiments ({out})")
    return paths


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("divisions", nargs="?", type=int, default=31)
    ap.add_argument("--world-divisions", type=int, default=None, help="default 2 x divisions (4x the vertices)")
    ap.add_argument("--models", default="stvk,soft_constraints,spring")
    ap.add_argument("--bundles", default=None, help="directory to keep (and reuse) the captured bundles")
    ap.add_argument("--posterior", action="store_true", help="run the whole stage (fit + posterior) for the first model")
    ap.add_argument("--threads", type=int, default=2, help="experiments simulated concurrently (the fit rule's threads)")
    ap.add_argument("--coarse", type=int, default=None, help="multilevel coarse grid divisions (0: off; default: auto)")
    a = ap.parse_args()
    div = a.divisions
    wdiv = a.world_divisions or max(2 * div, 24)
    cfg = yaml.safe_load((REPO / "config" / "config.yaml").read_text())
    out = Path(a.bundles) if a.bundles else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    paths = bundles(cfg, div, wdiv, out)
    from ddsim.io import read_bundle
    fitb = [read_bundle(p) for p in paths]
    fc = {**cfg["fit"], "divisions": div, "seed": 1}
    step = F._frame_step(fc, fitb)

    clock = Clock()
    clock.wrap(statics.Scene, "solve", "solve")
    clock.wrap(statics.Scene, "sensitivities", "sensitivities")
    clock.wrap(F.Problem, "evaluate", "evaluate")
    from ddsim.cloth.models import ClothModel
    clock.wrap(ClothModel, "basis_gradients", "basis")
    rows = []
    for model in [m for m in a.models.split(",") if m]:
        clock.t.clear()
        clock.newton = 0
        kids = lambda: sum(resource.getrusage(resource.RUSAGE_CHILDREN)[:2])  # noqa: E731 (reaped workers)
        w0, c0, k0 = time.perf_counter(), time.process_time(), kids()
        res, exps, _ = F.fit_model(fitb, model, div, fc.get("max_knots", 3), fc.get("max_iter", 40), step,
                                   coarse=a.coarse, threads=a.threads)
        wall, cpu, workers = time.perf_counter() - w0, time.process_time() - c0, kids() - k0
        if workers > 0:
            # the worker processes' solves are not in the wrapped counters below (main process only)
            print(f"    {model}: main process {cpu:.1f} s CPU + worker processes {workers:.1f} s CPU")
            cpu += workers
        V = exps[0].scene.model.mesh.n_vertices
        ev, so, se, ba = clock.get("evaluate"), clock.get("solve"), clock.get("sensitivities"), clock.get("basis")
        sims = sum(s.get("evaluations", 0) for s in res["stages"])
        rows.append((model, wall, cpu))
        print(f"{model}: fit at {div} divisions ({V} vertices, {sum(e.n_frames for e in exps)} frames): "
              f"{wall:.1f} s wall, {cpu:.1f} s CPU (goal 60 s: ratio {wall / 60:.2f} wall, {cpu / 60:.2f} CPU)")
        print(f"    static solves {so[1]:.1f} s CPU ({so[2]} frame solves, {clock.newton} Newton iterations), "
              f"sensitivities {se[1] + ba[1]:.1f} s CPU ({se[2]} frames; dg/dc {ba[1]:.1f} s), "
              f"IPOPT + residuals + the rest {cpu - so[1] - se[1] - ba[1]:.1f} s CPU"
              f"{' (worker processes: the split covers the main process only)' if a.threads > 1 else ''}; "
              f"{sims} simulations (parameter vectors evaluated, {ev[2]} calls)")
        for s in res["stages"]:
            if not s.get("skipped"):
                print(f"    stage {s['stage']}: cost {s['cost']:.5g}, {s['evaluations']} simulations, knots "
                      + ", ".join(f"{c}: {len(res['parameters'][c]['knots'])}" for c in res['parameters']))
        ml = res.get("meta", {}).get("multilevel")
        if ml:
            print(f"    multilevel: incremental fit on {ml['coarse_divisions']} divisions in {ml['coarse_seconds']:.1f} s "
                  "wall (its costs: " + ", ".join(f"{s['stage']} {s['cost']:.5g}" for s in ml["coarse_stages"]
                                                  if "cost" in s) + "), then refined on the fitting grid")
    if a.posterior:
        doc = F.run(paths, a.models.split(",")[0], {**fc, "coarse_divisions": a.coarse} if a.coarse is not None
                    else fc, out / "fit.json", out / "post.npz", out / "plots", threads=a.threads)
        print(f"stage fit {a.models.split(',')[0]}: {doc['fit_seconds']:.1f} s fit, posterior {doc['posterior']['seconds']:.1f} s")
    print(f"peak memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")
