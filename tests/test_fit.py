"""The cloth fit on virtual-rig data (a finer, jittered world mesh; the fitter never sees the truth):
in-family recovery on noise-free data, the credible band on noisy data, and posterior coverage."""
import json

import numpy as np
import pytest

from ddsim.cloth.probes import probe
from ddsim.fit import model_from_fit, run
from ddsim.io import read_fit, read_posterior
from rig.virtual import capture, truth_curves

STRETCH = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
           "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"}}


def world(truth, seed, noise=True, divisions=10, cycles=1, frames=4):
    n = {"position_m": 3e-4, "force_rel": 0.01, "force_offset_N": 0.005} if noise else \
        {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0}
    return {"truth": truth, "divisions": divisions, "seed": seed, "noise": n,
            "protocol": {"max_force_N": 1.5, "cycles": cycles, "frames_per_ramp": frames}, "effects": []}


def capture_all(tmp, w, experiments=STRETCH):
    paths = []
    for name, e in experiments.items():
        out = tmp / name
        capture({"name": "spec", "kind": "cloth", "world": w, "experiment": {"name": name, **e}}, out, progress=False)
        paths.append(str(out))
    return paths


def fit(tmp, paths, model="stvk", **cfg):
    c = {"divisions": 6, "max_knots": 3, "max_iter": 30, "seed": 5,
         "posterior": {"walkers": 24, "steps": 400, "burn": 150}, **cfg}
    out, post = tmp / f"{model}.json", tmp / f"{model}.npz"
    run(paths, model, c, out, post, tmp / "plots")
    return read_fit(out), read_posterior(post)


def fitted_K(fitdoc, curve, strain):
    from ddsim.cloth.curves import StiffnessCurve
    p = fitdoc["parameters"]
    curves = {c: StiffnessCurve(p[c]["knots"]) for c in p}
    values = {c: np.asarray(p[c]["values"]) for c in p}
    return probe(fitdoc["model"], curves, values, curve, strain)


@pytest.mark.slow
def test_noise_free_in_family_curve_recovered_within_5_percent(tmp_path):
    w = world({"synthetic": "stvk_nonlinear"}, seed=21, noise=False, divisions=12, frames=5)
    doc, _ = fit(tmp_path, capture_all(tmp_path, w), max_knots=3)
    truth = truth_curves(w)
    for curve in ("stretch_warp", "stretch_weft"):
        top = 2 * doc["reference"][curve]["at"]           # the reference is half the measured range
        for s in np.linspace(0.15, 0.95, 5) * top:
            k, t = fitted_K(doc, curve, s), float(truth[curve](np.array([s]))[0])
            print(f"{curve} G={s:.4f}: fitted {k:.1f} truth {t:.1f} N/m")
            assert abs(k - t) <= 0.05 * t


@pytest.mark.slow
def test_noisy_fit_truth_inside_credible_band(tmp_path):
    w = world({"synthetic": "stvk_linear"}, seed=4)
    doc, post = fit(tmp_path, capture_all(tmp_path, w), max_knots=1)
    truth = truth_curves(w)
    for curve in ("stretch_warp", "stretch_weft"):
        ref = doc["reference"][curve]
        t = float(truth[curve](np.array([ref["at"]]))[0])
        j = post["names"].index(f"log_{curve}_0")
        k = np.exp(post["samples"][:, j])                 # one control point: K = k
        lo, hi = np.percentile(k, [0.5, 99.5])
        print(f"{curve}: truth {t:.2f}, fit {ref['value']:.2f}, 90% {ref['ci90']}, 99% [{lo:.2f}, {hi:.2f}]")
        assert lo <= t <= hi
        assert ref["ci90"][0] < ref["ci90"][1]


@pytest.mark.slow
def test_posterior_coverage_over_20_seeded_datasets(tmp_path):
    """In-family truth (linear St.VK on the world's finer jittered mesh), 20 seeded noisy datasets:
    the 90% credible interval of each fitted stiffness at its reference strain contains the truth
    at least 15 times. Small specimens (stretch stage only); bench/bench_coverage.py runs all stages."""
    hits = {"stretch_warp": 0, "stretch_weft": 0}
    for seed in range(20):
        d = tmp_path / f"s{seed}"
        w = world({"synthetic": "stvk_linear", "warp": 250.0 + 10 * seed, "weft": 150.0 + 5 * seed},
                  seed=1000 + seed, divisions=8, frames=3)
        doc, _ = fit(d, capture_all(d, w), max_knots=1, divisions=5, seed=seed,
                     posterior={"walkers": 20, "steps": 300, "burn": 100})
        truth = truth_curves(w)
        for c in hits:
            r = doc["reference"][c]
            t = float(truth[c](np.array([r["at"]]))[0])
            hits[c] += r["ci90"][0] <= t <= r["ci90"][1]
            print(f"seed {seed} {c}: truth {t:.1f} fit {r['value']:.1f} 90% [{r['ci90'][0]:.1f}, {r['ci90'][1]:.1f}]")
    print("coverage:", hits)
    assert all(h >= 15 for h in hits.values()), hits


def test_fit_from_sparse_markers_with_gaps(tmp_path):
    """The same fit from 3D markers (a few dozen points, some missed in some frames) instead of a
    tracked mesh: the geometry seam a marker-based capture (or a user's markers) plugs into."""
    from ddsim.io import Markers, read_bundle, write_bundle
    w = world({"synthetic": "stvk_linear"}, seed=8, noise=False, divisions=10)
    paths = []
    rng = np.random.default_rng(0)
    for p in capture_all(tmp_path / "tracked", w):
        b = read_bundle(p)
        ok = np.flatnonzero(b.tracked.confidence.min(0) > 0)
        pick = rng.choice(ok, size=40, replace=False)
        obs = b.tracked.positions[:, pick].copy()
        obs[rng.random(obs.shape[:2]) < 0.15] = np.nan          # markers missed in some frames
        b.tracked, b.markers = None, Markers(b.rest_uv[pick], obs, [f"m{i}" for i in range(40)])
        out = tmp_path / "markers" / b.experiment["name"]
        write_bundle(out, b)
        paths.append(str(out))
    doc, _ = fit(tmp_path, paths, max_knots=1, posterior={"walkers": 16, "steps": 100, "burn": 50})
    truth = truth_curves(w)
    for c in ("stretch_warp", "stretch_weft"):
        r = doc["reference"][c]
        t = float(truth[c](np.array([r["at"]]))[0])
        print(f"{c}: fit {r['fit']:.1f} truth {t:.1f}")
        assert abs(r["fit"] - t) <= 0.02 * t


def test_threads_and_multilevel(tmp_path):
    """Experiments simulated in two worker processes give the serial residuals and Jacobian bit for bit,
    and the same warm starts and offsets; the
    multilevel fit (incremental on a coarse grid, refined on the fitting grid) ends at the fine
    grid's optimum: its cost is no worse than the direct fit's and its curve agrees within 2%."""
    from ddsim.fit import Problem, fit_model
    from ddsim.io import read_bundle
    w = world({"synthetic": "stvk_nonlinear"}, seed=23, divisions=12, frames=3)
    bundles = [read_bundle(p) for p in capture_all(tmp_path, w)]
    direct, exps, cache = fit_model(bundles, "stvk", divisions=8, max_knots=2, progress=False)
    from ddsim.cloth.curves import StiffnessCurve
    curves = {c: StiffnessCurve(v["knots"]) for c, v in direct["parameters"].items()}
    values = {c: np.asarray(v["values"]) for c, v in direct["parameters"].items()}
    sel = [e for e in exps if e.type == "stretch"]
    one = Problem(sel, curves, values, ("stretch_warp", "stretch_weft"), dict(cache))
    two = Problem(sel, curves, values, ("stretch_warp", "stretch_weft"), dict(cache), threads=2)
    q = one.pack() + 0.05
    offsets = [np.copy(e.offset) for e in sel]        # the evaluation moves them (variable projection)
    r1, J1 = one.evaluate(q)
    after = [np.copy(e.offset) for e in sel]
    for e, o in zip(sel, offsets):
        e.offset = o
    r2, J2 = two.evaluate(q)
    two.close()
    assert np.array_equal(r1, r2) and np.array_equal(J1, J2)
    assert all(np.array_equal(a, e.offset) for a, e in zip(after, sel))
    assert all(np.array_equal(one.cache[k], two.cache[k]) for k in one.cache)
    multi, _, _ = fit_model(bundles, "stvk", divisions=8, max_knots=2, progress=False, coarse=4, threads=2)
    assert multi["meta"]["multilevel"]["coarse_divisions"] == 4
    c_direct, c_multi = direct["stages"][0]["cost"], multi["stages"][0]["cost"]
    print(f"stretch cost: direct {c_direct:.5g}, multilevel {c_multi:.5g}")
    assert c_multi <= 1.02 * c_direct
    for c in ("stretch_warp", "stretch_weft"):
        for s in (0.01, 0.03):
            kd, km = fitted_K(direct, c, s), fitted_K(multi, c, s)
            assert abs(km - kd) <= 0.02 * kd, (c, s, kd, km)


def test_grid_error_shift_is_the_least_squares_step():
    """The discretization-error term (ddsim/posterior.py with_grid_error): a grid error delta that a
    stiffness change explains exactly (delta = G k) moves q by -k per unit c, the load-cell biases
    not at all, and the samples' c follow the prior N(1, 1)."""
    from ddsim.posterior import LinearPosterior, with_grid_error
    rng = np.random.default_rng(0)
    k = np.array([0.3, -0.1])
    frames = []
    for f in range(4):
        G, U = rng.standard_normal((30, 2)), rng.standard_normal((30, 2))
        frames.append({"exp": 0, "r": 1e-3 * rng.standard_normal(30), "G": G, "U": U, "T": np.ones(2), "D": G @ k})
    post = LinearPosterior(frames, 1, np.zeros(2), (np.full(2, -5.0), np.full(2, 5.0)), 0.01, 0.005)
    S = post.grid_shift(np.log([1e-3]))
    assert np.allclose(S[:2, 0], -k, atol=1e-8) and np.allclose(S[2:, 0], 0.0, atol=1e-8)
    chain = np.zeros((4000, post.ndim))
    out, _ = with_grid_error(post, chain, seed=1)
    assert out.shape == (4000, post.ndim + 1)
    assert abs(np.median(out[:, -1]) - 1.0) < 0.1 and abs(np.std(out[:, -1]) - 1.0) < 0.1
    assert np.allclose(out[:, :2], -out[:, -1:] * k[None], atol=1e-8)


def test_clamp_lines_marginalized_exactly():
    """The clamp-line shifts (ddsim/posterior.py: prior N(0, E_sd^2), shared by an experiment's frames),
    with clamp="marginal", are marginalized exactly: the log posterior equals the dense Gaussian log likelihood with
    Sigma = blockdiag(s2 I + W W^T) + E S E^T (up to a constant), and grid_shift is the dense GLS step."""
    from ddsim.posterior import LinearPosterior
    rng = np.random.default_rng(3)
    sd, frames = np.array([2e-3, 1e-3]), []
    for f in range(5):
        ei = f % 2
        E = np.zeros((12, 2))
        E[:, ei] = 0.05 * rng.standard_normal(12)
        frames.append({"exp": ei, "r": 1e-3 * rng.standard_normal(12), "G": rng.standard_normal((12, 2)) * 1e-3,
                       "U": rng.standard_normal((12, 2)) * 1e-3, "T": np.array([1.0, 2.0]),
                       "D": 1e-4 * rng.standard_normal(12), "E": E, "E_sd": sd})
    post = LinearPosterior(frames, 2, np.zeros(2), (np.full(2, -5.0), np.full(2, 5.0)), 0.01, 0.005, clamp="marginal")

    def dense(theta):
        q, ls, b = post.split(theta)
        d = np.concatenate([q, b])
        r = np.concatenate([fr["r"] + np.hstack([fr["G"], fr["U"]]) @ d for fr in frames])
        blocks = [np.exp(2 * ls[fr["exp"]]) * np.eye(12) + (fr["U"] * 0.01 * fr["T"]) @ (fr["U"] * 0.01 * fr["T"]).T
                  for fr in frames]
        E = np.vstack([fr["E"] for fr in frames])
        from scipy.linalg import block_diag
        S = block_diag(*blocks) + E @ np.diag(sd ** 2) @ E.T
        return -0.5 * (r @ np.linalg.solve(S, r) + np.linalg.slogdet(S)[1]) - 0.5 * b @ b / 0.005 ** 2, S
    thetas = [np.concatenate([0.1 * rng.standard_normal(2), np.log([1e-3, 2e-3]) + 0.1 * rng.standard_normal(2),
                              0.003 * rng.standard_normal(2)]) for _ in range(3)]
    diffs = [post(t) - dense(t)[0] for t in thetas]
    assert np.ptp(diffs) < 1e-6 * abs(dense(thetas[0])[0]), diffs
    ls = thetas[0][2:4]
    _, S = dense(np.concatenate([np.zeros(2), ls, np.zeros(2)]))
    Gx = np.vstack([np.hstack([fr["G"], fr["U"]]) for fr in frames])
    Dx = np.zeros((len(Gx), 2))
    for i, fr in enumerate(frames):
        Dx[12 * i:12 * i + 12, fr["exp"]] = fr["D"]
    A = Gx.T @ np.linalg.solve(S, Gx)
    A[2:, 2:] += np.eye(2) / 0.005 ** 2
    step = -np.linalg.solve(A, Gx.T @ np.linalg.solve(S, Dx))
    assert np.allclose(post.grid_shift(ls), step, rtol=1e-6, atol=1e-12)


def test_clamp_lines_propagated():
    """By default the clamp lines are propagated, not learned: the likelihood ignores E, and each
    sample's (q, b) moves by the dense least-squares step per unit clamp shift times its own draw
    delta ~ N(0, E_sd^2)."""
    from ddsim.posterior import LinearPosterior, with_grid_error
    rng = np.random.default_rng(4)
    frames = []
    for f in range(4):
        G = rng.standard_normal((20, 2))
        E = np.zeros((20, 1))
        E[:, 0] = G @ np.array([0.5, 0.0]) + 0.01 * rng.standard_normal(20)   # mostly a change of q_0
        frames.append({"exp": 0, "r": 1e-3 * rng.standard_normal(20), "G": G, "U": np.zeros((20, 1)),
                       "T": np.zeros(1), "D": np.zeros(20), "E": E, "E_sd": np.array([2e-3])})
    post = LinearPosterior(frames, 1, np.zeros(2), (np.full(2, -5.0), np.full(2, 5.0)), 0.01, 0.0)
    plain = LinearPosterior(frames, 1, np.zeros(2), (np.full(2, -5.0), np.full(2, 5.0)), 0.01, 0.0, clamp="none")
    theta = np.array([0.01, -0.02, np.log(1e-3)])
    assert post(theta) == plain(theta)
    S = post.clamp_shift(np.log([1e-3]))
    Gx, E = np.vstack([fr["G"] for fr in frames]), np.vstack([fr["E"] for fr in frames])
    assert np.allclose(S, -np.linalg.lstsq(Gx, E, rcond=None)[0], rtol=1e-6)
    chain = np.tile([0.0, 0.0, np.log(1e-3)], (4000, 1))
    out, _ = with_grid_error(post, chain, seed=2)
    assert out.shape == chain.shape
    assert abs(np.std(out[:, 0]) - 2e-3 * abs(S[0, 0])) < 0.05 * 2e-3 * abs(S[0, 0])
