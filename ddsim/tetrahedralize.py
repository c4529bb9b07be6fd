"""Stage tetrahedralize: the fitting tet mesh of a solid specimen from its rest surface.

fTetWild (pytetwild) remeshes the closed rest surface of the measurement bundles into
tetrahedra; the ideal edge length is tuned so the mesh has about the configured number of
elements (Bickel et al. 2009 fit the pillow with 1,805 elements and the face with 8,261;
notes ch. 4). The result is put in a canonical order (vertices sorted, tetrahedra positively
oriented and sorted), so the same mesh always gives the same bytes, and its SHA-256 is kept.

fTetWild itself is not deterministic (wildmeshing/fTetWild issue #72): it seeds its shuffles
from std::random_device. ddsim.fetwild_seed gives it the seed of the tetrahedralize: block
instead, and each run happens in a forked child, so the same surface and config give the same
bytes; the quality report says whether this build could be seeded (`reproducible`) and records
the mesh's checksum. See docs/tissue.md.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
import time

import numpy as np

from ddsim import fetwild_seed

MIN_DIHEDRAL_DEG = 1.0          # below this a tetrahedron is a sliver the FEM cannot use
MAX_TRIES = 8
# a run is accepted only at these (the stated bounds of the stage): one run in several comes out of
# fTetWild's optimization with a radius-ratio mean ~0.55, and is redone at a slightly longer edge
QUALITY_BOUNDS = {"min_dihedral_deg": 5.0, "radius_ratio_mean": 0.6}


def log(msg):
    print(f"ddsim tetrahedralize: {msg}", file=sys.stderr, flush=True)


# --- geometry of tetrahedra -----------------------------------------------------------

def volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    x = points[tets]
    return np.einsum("ni,ni->n", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0])) / 6.0


def orient(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Tetrahedra with positive volume (two vertices swapped where negative)."""
    tets = np.asarray(tets, np.int64)
    neg = volumes(points, tets) < 0
    return np.where(neg[:, None], tets[:, [0, 2, 1, 3]], tets)


def dihedral_angles(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E, 6) interior dihedral angles (rad) at the six edges of each tetrahedron."""
    x = points[tets]
    faces = [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)]           # opposite vertex i, outward
    n = np.stack([np.cross(x[:, b] - x[:, a], x[:, c] - x[:, a]) for a, b, c in faces], axis=1)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    cos = np.stack([np.einsum("ni,ni->n", n[:, i], n[:, j]) for i, j in pairs], axis=1)
    return np.pi - np.arccos(np.clip(cos, -1.0, 1.0))


def radius_ratio(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """3 r_in / r_circ per tetrahedron: 1 for the regular tetrahedron, -> 0 for slivers."""
    x = points[tets]
    a, b, c = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]
    six_v = np.einsum("ni,ni->n", a, np.cross(b, c))
    area = sum(0.5 * np.linalg.norm(np.cross(x[:, q] - x[:, p], x[:, r] - x[:, p]), axis=1)
               for p, q, r in [(1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)])
    r_in = 0.5 * np.abs(six_v) / area                                   # 3 V / A
    centre = (np.einsum("ni,ni->n", a, a)[:, None] * np.cross(b, c)
              + np.einsum("ni,ni->n", b, b)[:, None] * np.cross(c, a)
              + np.einsum("ni,ni->n", c, c)[:, None] * np.cross(a, b)) / (2 * six_v[:, None])
    return 3 * r_in / np.linalg.norm(centre, axis=1)


def quality(points: np.ndarray, tets: np.ndarray) -> dict:
    """Element count, volume, min dihedral angle and radius-ratio statistics of a tet mesh."""
    dih = np.degrees(dihedral_angles(points, tets))
    rr = radius_ratio(points, tets)
    mind = dih.min(axis=1)
    return {"elements": int(len(tets)), "vertices": int(len(points)),
            "volume_m3": float(volumes(points, tets).sum()),
            "min_dihedral_deg": float(mind.min()), "max_dihedral_deg": float(dih.max()),
            "dihedral_deg_p1": float(np.percentile(mind, 1)),
            "radius_ratio_min": float(rr.min()), "radius_ratio_mean": float(rr.mean()),
            "radius_ratio_p1": float(np.percentile(rr, 1)), "radius_ratio_median": float(np.median(rr))}


def canonical(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same mesh in one order: unused points dropped, points sorted by (x, y, z), each
    tetrahedron positively oriented and started at its smallest index (even permutations keep
    the orientation), tetrahedra sorted."""
    tets = orient(points, tets)
    used = np.unique(tets)
    p = points[used]
    order = np.lexsort((p[:, 2], p[:, 1], p[:, 0]))
    renum = np.empty(len(points), np.int64)
    renum[used[order]] = np.arange(len(used))
    t = renum[tets]
    # the double transposition that brings the smallest index first, then the cyclic turn of the
    # other three that brings their smallest second: both even, so the orientation is kept
    first = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])[np.argmin(t, axis=1)]
    t = np.take_along_axis(t, first, axis=1)
    turn = np.array([[0, 1, 2, 3], [0, 2, 3, 1], [0, 3, 1, 2]])[np.argmin(t[:, 1:], axis=1)]
    pick = np.take_along_axis(t, turn, axis=1)
    t = pick[np.lexsort(tuple(pick[:, k] for k in (3, 2, 1, 0)))]
    return p[order], t


def checksum(points: np.ndarray, tets: np.ndarray) -> str:
    """SHA-256 of the canonical mesh (float64 points, int64 tets, little endian)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(points, "<f8").tobytes())
    h.update(np.ascontiguousarray(tets, "<i8").tobytes())
    return h.hexdigest()


# --- meshing --------------------------------------------------------------------------

def enclosed_volume(xyz: np.ndarray, tris: np.ndarray) -> float:
    """Volume inside a closed, outward-oriented triangle surface (divergence theorem)."""
    a, b, c = xyz[tris[:, 0]], xyz[tris[:, 1]], xyz[tris[:, 2]]
    return float(np.einsum("ni,ni->n", a, np.cross(b, c)).sum() / 6.0)


def in_child(fn, *args):
    """fn(*args) in a forked child: its result (or exception) comes back pickled, and what fn does
    to the process (fTetWild's static state, a crash) stays in the child."""
    import pickle              # only over a pipe to our own fork: nothing is stored, nothing foreign read
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                     # the child: never returns
        code = 0
        try:
            os.close(r)
            try:
                payload = pickle.dumps((True, fn(*args)))
            except BaseException as e:               # noqa: BLE001 - handed to the parent
                payload = pickle.dumps((False, e))
            with os.fdopen(w, "wb") as f:
                f.write(payload)
        except BaseException:                        # noqa: BLE001
            code = 1
        finally:
            os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        payload = f.read()
    _, status = os.waitpid(pid, 0)
    if not payload:
        raise RuntimeError(f"{getattr(fn, '__name__', fn)} died in its child process "
                           f"(wait status {status}, signal {os.WTERMSIG(status) if os.WIFSIGNALED(status) else 0})")
    ok, value = pickle.loads(payload)
    if not ok:
        raise value
    return value


def _fetwild_here(xyz, tris, edge_length, epsilon_rel, coarsen, seed):
    import pytetwild
    fetwild_seed.seed(seed)
    cwd = os.getcwd()
    # fTetWild leaves __tracked_surface.stl in the working directory: keep it out of the repo
    with tempfile.TemporaryDirectory(prefix="ddsim-ftetwild-") as tmp:
        os.chdir(tmp)
        try:
            pts, tets = pytetwild.tetrahedralize(np.asarray(xyz, np.float64), np.asarray(tris, np.int32),
                                                 edge_length_abs=float(edge_length), epsilon=float(epsilon_rel),
                                                 num_threads=1, quiet=True, optimize=True, simplify=True,
                                                 stop_energy=10.0, num_opt_iter=80, coarsen=bool(coarsen))
        finally:
            os.chdir(cwd)
    return np.asarray(pts, np.float64), np.asarray(tets, np.int64)


def fetwild(xyz, tris, edge_length, epsilon_rel, coarsen=False, seed=0):
    """One seeded fTetWild run with fixed parameters on one thread, in a forked child so that every
    run starts from the same library state (fetwild_seed); returns oriented (points, tets)."""
    fetwild_seed.check()          # finds the slot here, once: the children inherit it
    pts, tets = in_child(_fetwild_here, xyz, tris, edge_length, epsilon_rel, coarsen, seed)
    return pts, orient(pts, tets)


def tetrahedralize(xyz: np.ndarray, tris: np.ndarray, elements: int, tolerance_rel: float = 0.1,
                   epsilon_rel: float = 1e-3, mesher=fetwild, max_tries: int = MAX_TRIES, seed: int = 0):
    """(points, tets, info): a tet mesh of the closed surface (xyz, tris) with about `elements`
    tetrahedra. The ideal edge length starts from the volume (a regular tetrahedron of edge L
    has volume L^3 / (6 sqrt 2)) and is rescaled by (n / elements)^(1/3) after each run until
    the count is within tolerance_rel and the quality within QUALITY_BOUNDS (a run below them is
    redone at nearly the same length); the closest good run is kept if none is. Past some length
    fTetWild stops coarsening (it keeps the surface within the envelope): when a longer edge
    gives no fewer elements, the search restarts with fTetWild's coarsening pass on."""
    vol = enclosed_volume(xyz, tris)
    if vol <= 0:
        raise ValueError(f"rest surface: enclosed volume {vol:.3g} m^3 is not positive (open or inward surface?)")
    L = (6 * np.sqrt(2) * vol / elements) ** (1 / 3) * 1.3          # fTetWild's tets come out smaller than ideal
    L0, coarsen, prev, below, above = L, False, None, None, None
    tries, best = [], None
    for _ in range(max_tries):
        t0 = time.perf_counter()
        pts, tets = mesher(xyz, tris, L, epsilon_rel, coarsen, seed=seed)
        n = len(tets)
        tries.append({"edge_length_m": float(L), "coarsen": coarsen, "elements": int(n),
                      "seconds": round(time.perf_counter() - t0, 3)})
        q = quality(pts, tets) if n else {}
        good = bool(n) and all(q[k] > v for k, v in QUALITY_BOUNDS.items())
        tries[-1].update({k: round(q[k], 4) for k in QUALITY_BOUNDS if k in q}, quality_ok=good)
        log(f"edge length {L * 1e3:.3f} mm{' (coarsen)' if coarsen else ''} -> {n} tetrahedra (target {elements})"
            + ("" if good else f", quality below bounds {q and {k: round(q[k], 3) for k in QUALITY_BOUNDS}}"))
        rank = (not good, abs(n - elements))
        if best is None or rank < best[4]:
            best = (pts, tets, L, coarsen, rank)
        if abs(n - elements) <= tolerance_rel * elements:
            if good:
                break
            L *= 1.01                # the count is right, the run is not: another run, nearly the same
            continue
        if not coarsen and prev is not None and n > elements and L > prev[0] and n >= prev[1]:
            L, coarsen, prev, below, above = L0, True, None, None, None
            continue
        prev = (L, n)
        if n > elements:
            below = (L, n) if below is None or L > below[0] else below      # longest edge still too fine
        else:
            above = (L, n) if above is None or L < above[0] else above      # shortest edge too coarse
        if below and above and below[0] < above[0]:
            # bracketed: the log-log secant between the two (the count falls steeply and noisily)
            s_ = np.log(above[1] / below[1]) / np.log(above[0] / below[0])
            L = below[0] * (elements / below[1]) ** (1 / s_) if s_ < 0 else np.sqrt(below[0] * above[0])
            L = float(np.clip(L, below[0] + 0.1 * (above[0] - below[0]), above[0] - 0.1 * (above[0] - below[0])))
        else:
            L *= (n / elements) ** (1 / 3)
    pts, tets, L, coarsen, rank = best
    pts, tets = canonical(pts, tets)
    info = {"target_elements": int(elements), "tolerance_rel": float(tolerance_rel),
            "within_tolerance": bool(abs(len(tets) - elements) <= tolerance_rel * elements),
            "quality_ok": not rank[0], "quality_bounds": dict(QUALITY_BOUNDS),
            "edge_length_m": float(L), "coarsen": bool(coarsen), "epsilon_rel": float(epsilon_rel), "seed": int(seed),
            "tries": tries,
            "surface_volume_m3": vol}
    return pts, tets, info


def rest_surface(bundles) -> tuple[np.ndarray, np.ndarray]:
    """The rest surface shared by a specimen's bundles (they must agree)."""
    from ddsim.io import BundleError
    first = bundles[0]
    for i, b in enumerate(bundles[1:], 1):
        same = (b.rest_xyz.shape == first.rest_xyz.shape and np.array_equal(b.triangles, first.triangles)
                and np.allclose(b.rest_xyz, first.rest_xyz, atol=1e-9))
        if not same:
            raise BundleError(b.experiment.get("name", f"bundle {i}"), "rest_xyz",
                              f"rest surface differs from that of {first.experiment['name']}; "
                              "one specimen has one rest surface")
    return first.rest_xyz, first.triangles


def run(bundle_paths, cfg: dict, out, quality_path, plot_path) -> dict:
    """The stage: read the bundles, mesh their rest surface, write tet.vtu, the report and the plot."""
    import pytetwild

    from ddsim.io import read_bundle, read_tet, write_tet
    from ddsim.io.atomic import atomic_write_json
    bundles = [read_bundle(p) for p in bundle_paths]
    kinds = {b.specimen["kind"] for b in bundles}
    if kinds != {"solid"}:
        raise ValueError(f"{bundle_paths[0]}: specimen.kind: {sorted(kinds)}; tetrahedralize needs solid bundles")
    xyz, tris = rest_surface(bundles)
    unseeded = fetwild_seed.check()
    if unseeded:
        log(f"fTetWild cannot be seeded ({unseeded}): a rerun gives a different mesh")
    t0 = time.perf_counter()
    pts, tets, info = tetrahedralize(xyz, tris, int(cfg.get("elements", 1805)), float(cfg.get("tolerance_rel", 0.1)),
                                     float(cfg.get("epsilon_rel", 1e-3)), seed=int(cfg.get("seed", 0)))
    write_tet(out, pts, tets)
    m = read_tet(out)                        # what the fitter will read
    q = quality(m.points, m.tets)
    if q["min_dihedral_deg"] < MIN_DIHEDRAL_DEG:
        raise ValueError(f"{out}: Cells: a tetrahedron has a dihedral angle of {q['min_dihedral_deg']:.3g} deg "
                         f"(< {MIN_DIHEDRAL_DEG} deg)")
    report = {"format": "ddsim.tet_quality", "version": 1, "specimen": bundles[0].specimen["name"],
              **q, **info, "checksum_sha256": checksum(m.points, m.tets), "reproducible": unseeded is None,
              "mesher": f"pytetwild {getattr(pytetwild, '__version__', '?')} (fTetWild), 1 thread, "
                        + ("seeded" if unseeded is None else f"not seeded: {unseeded}"),
              "seconds": round(time.perf_counter() - t0, 3)}
    atomic_write_json(quality_path, report)
    tet_plot(plot_path, m.points, m.tets, q, report["specimen"])
    log(f"{len(m.tets)} tetrahedra, min dihedral {q['min_dihedral_deg']:.1f} deg, "
        f"radius ratio mean {q['radius_ratio_mean']:.2f}; {json.dumps(info['tries'])}")
    return report


def tet_plot(path, points, tets, q: dict, title: str) -> None:
    """The boundary of the mesh in 3D, and histograms of its element quality."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from ddsim.plots import plt, save
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    _, inv, cnt = np.unique(np.sort(faces, axis=1), axis=0, return_inverse=True, return_counts=True)
    bnd = faces[cnt[inv.ravel()] == 1]
    fig = plt.figure(figsize=(12, 4))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    ax.add_collection3d(Poly3DCollection(points[bnd] * 1e3, facecolor="0.8", edgecolor="0.3", linewidth=0.2))
    lo, hi = points.min(axis=0) * 1e3, points.max(axis=0) * 1e3
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_title(f"{title}: {q['elements']} tetrahedra, {q['vertices']} vertices", fontsize=9)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax = fig.add_subplot(1, 3, 2)
    ax.hist(np.degrees(dihedral_angles(points, tets)).min(axis=1), bins=40, color="tab:blue")
    ax.set_xlabel("smallest dihedral angle per element (deg)")
    ax.set_title(f"min {q['min_dihedral_deg']:.1f} deg")
    ax = fig.add_subplot(1, 3, 3)
    ax.hist(radius_ratio(points, tets), bins=40, color="tab:green", range=(0, 1))
    ax.set_xlabel("radius ratio 3 r_in / r_circ (1 = regular)")
    ax.set_title(f"mean {q['radius_ratio_mean']:.2f}, min {q['radius_ratio_min']:.2f}")
    fig.subplots_adjust(wspace=0.4)
    save(fig, path)
