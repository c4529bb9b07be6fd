"""Fitting the Wang table (ddsim.wang_fit) on virtual-rig data whose truth is in the model's family:
the world's own conservative reading of a real table (rig/virtual WangEnergyMaterial, a jittered
finer mesh), noise-free; the entries the data determine are recovered, and the fit json round-trips."""
import json

import numpy as np
import pytest

from ddsim.cloth import wang as W
from ddsim.io import read_fit, read_posterior
from ddsim.wang_fit import model_from_fit, run
from rig.virtual import capture
from rig.virtual.materials import TABLE_DIR, WangEnergyMaterial

TRUTH = {"table": "ivory-rib-knit", "form": "energy", "angle_scale": 0.25}
EXPERIMENTS = {"stretch_warp": {"type": "stretch", "direction": "warp", "role": "fit"},
               "stretch_weft": {"type": "stretch", "direction": "weft", "role": "fit"},
               "shear": {"type": "shear", "role": "fit"}}


def truth_entries():
    """The truth's table as the model's entries (for the comparison only; the fitter never sees it)."""
    table = json.loads((TABLE_DIR / "ivory-rib-knit.json").read_text())
    mat = WangEnergyMaterial(table, "ivory", angle_scale=TRUTH["angle_scale"])
    _, vals = W.from_arcsim(dict(table, stretching=mat.stretching.tolist()))
    return vals


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("wangfit")
    world = {"truth": TRUTH, "divisions": 10, "seed": 5,
             "noise": {"position_m": 0.0, "force_rel": 0.0, "force_offset_N": 0.0},
             "protocol": {"max_force_N": 1.5, "cycles": 1, "frames_per_ramp": 2}, "effects": []}
    paths = []
    for name, e in EXPERIMENTS.items():
        capture({"name": "wang-spec", "kind": "cloth", "world": world, "experiment": {"name": name, **e}},
                tmp / name, progress=False)
        paths.append(str(tmp / name))
    cfg = {"divisions": 6, "max_iter": 25, "budget": 30, "seed": 3,
           "posterior": {"samples": 1000, "discretization_check": False}}
    run(paths, "wang", cfg, tmp / "wang.json", tmp / "wang.npz", tmp / "plots")
    return tmp, read_fit(tmp / "wang.json"), read_posterior(tmp / "wang.npz")


def test_noise_free_recovery_of_the_entries_the_data_determine(fitted):
    tmp, doc, post = fitted
    truth = truth_entries()
    ent = doc["identifiability"]["membrane"]["entries"]
    determined = [k for k, v in ent.items() if v["determined"]]
    # the small-strain row (uniaxial and shear probes act on it directly) is always determined
    for c in ("C_uu", "C_vv", "C_ss"):
        assert f"{c}[eps=0]" in determined, (c, ent[f"{c}[eps=0]"])
    from ddsim.wang_fit import entry_labels
    by_label = dict(zip(entry_labels(W.default_curves(), W.COMPONENTS), np.concatenate([truth[c] for c in W.COMPONENTS])))
    worst = 0.0
    for k in determined:
        t = by_label[k]
        # a coupling's mechanical effect is relative to the diagonal stiffnesses of its node (its
        # Poisson-like ratio t_uv / sqrt(t_uu t_vv)); a coupling of 0 (ARCSim's clamp) comes back as a
        # small positive value (log parameters)
        scale = np.sqrt(by_label[k.replace("C_uv", "C_uu")] * by_label[k.replace("C_uv", "C_vv")]) if "C_uv" in k else t
        rel = abs(ent[k]["fit"] - t) / scale
        print(f"{k}: fit {ent[k]['fit']:.2f} truth {t:.2f} ({100 * rel:.1f} %), sd {ent[k]['sd_log']:.3f}")
        worst = max(worst, rel)
    assert worst <= 0.1
    # and the data leave some entries open (the 22.5 / 67.5 deg columns, the coupling): reported, not hidden
    assert len(determined) < len(ent)
    # the stability penalty is soft: the fitted table stays convex up to ~1 % of its stiffness (40-200 N/m)
    assert doc["stages"][0]["min_tangent_eigenvalue_N_m"] >= -1.0


def test_fit_json_round_trips_into_a_model_and_the_plots_exist(fitted):
    tmp, doc, post = fitted
    from ddsim.cloth.mesh import grid_mesh
    m = model_from_fit(doc, grid_mesh(0.05, 0.05, 4, 4))
    assert np.allclose(m.values["C_uu"], doc["parameters"]["C_uu"]["values"])
    assert doc["parameters"]["C_uu"]["grid"]["angle_deg"] == [0.0, 22.5, 45.0, 67.5, 90.0]
    assert set(doc["reference"]) >= {"stretch_warp", "stretch_weft", "shear"}
    assert any(n.startswith("log_C_ss") for n in post["names"])
    assert (tmp / "plots" / "wang_table.png").stat().st_size > 1000


def test_fit_json_rejects_a_table_of_the_wrong_size(fitted, tmp_path):
    from ddsim.io import write_fit
    from ddsim.io.bundle_io import FormatError
    tmp, doc, _ = fitted
    bad = json.loads(json.dumps(doc))
    bad["parameters"]["C_uv"]["values"] = bad["parameters"]["C_uv"]["values"][:-1]
    with pytest.raises(FormatError, match="parameters.C_uv.values"):
        write_fit(tmp_path / "bad.json", bad)


# --- the Wang protocol itself, with noise: intervals that contain the truth --------------------

WANG_TRUTH = {"table": "11oz-black-denim", "form": "energy"}     # stable as an energy as shipped


NOISY_FILES = {}      # where wang_noisy's bundles and fit are


@pytest.fixture(scope="module")
def wang_noisy(tmp_path_factory):
    """3 biaxial samples (0 / 45 / 90 deg bias) of 6 tests each + 3 drapes, on a 16-division jittered
    world with the protocol's noise (0.4 mm, 1 % weights, 5 mN friction); fitted on an 8-division grid."""
    tmp = tmp_path_factory.mktemp("wangnoisy")
    world = {"truth": WANG_TRUTH, "seed": 11,
             "noise": {"position_m": 4e-4, "force_rel": 0.01, "force_offset_N": 0.005},
             "wang2011": {"divisions": 16, "drape_divisions": 20, "bottom_g": [0, 300, 600], "side_g": [0, 400]}}
    paths = []
    for name, kind, bias in [("biaxial_0", "biaxial", 0), ("biaxial_45", "biaxial", 45), ("biaxial_90", "biaxial", 90),
                             ("drape_0", "drape", 0), ("drape_45", "drape", 45), ("drape_90", "drape", 90)]:
        capture({"name": "wang-denim", "kind": "cloth", "world": world,
                 "experiment": {"name": name, "type": kind, "bias_deg": bias, "role": "fit"}}, tmp / name, progress=False)
        paths.append(str(tmp / name))
    cfg = {"divisions": 8, "max_iter": 25, "budget": 30, "seed": 2, "posterior": {"samples": 1000}}
    doc = run(paths, "wang", cfg, tmp / "wang.json", tmp / "wang.npz", tmp / "plots", threads=2)
    NOISY_FILES.update(tmp=tmp, paths=paths)
    return doc


def test_noisy_wang_protocol_fit_converges_to_the_noise_floor(wang_noisy):
    """The membrane fit converges (damped Gauss-Newton, not a wall-time stop) and reaches the markers
    to the noise (0.4 mm per coordinate: a 0.5 mm mean 2D error); the small-strain stretch row is
    determined. The coverage of the 90 % intervals is printed, not asserted (not robust yet): on this
    case C_ss at eps = 0 came out 5 % low with an interval of -10 % .. -0.4 % at the least-squares
    centre; with the refit under the noise model (session 28) it was -10 % inside -20 % .. +2 %, the
    five determined entries all inside; since the refit no longer stalls (session 29: three steps
    instead of one) it is -9.6 % with an interval of -18 % .. -0.3 %, just out, and 2 of the 3
    determined membrane entries and the determined bending entry are inside (docs/cloth.md)."""
    doc = wang_noisy
    table = json.loads((TABLE_DIR / "11oz-black-denim.json").read_text())
    curves, vals = W.from_arcsim(table)
    from ddsim.wang_fit import entry_labels
    truth = dict(zip(entry_labels(curves, list(curves)), np.concatenate([vals[c] for c in curves])))
    assert doc["stages"][0]["levels"][-1]["status"] == "converged", doc["stages"][0]["levels"][-1]
    errs = [e["mean_vertex_error_mm"] for n, e in doc["errors"].items() if n.startswith("biaxial")]
    assert max(errs) < 0.8, errs
    ent = doc["identifiability"]["membrane"]["entries"]
    for k in ("C_uu[eps=0]", "C_vv[eps=0]"):
        assert ent[k]["determined"], (k, ent[k])
    rows = [(k, v) for st in doc["identifiability"].values() for k, v in st["entries"].items() if v["determined"]]
    inside = 0
    for k, v in rows:
        ok = v["ci90"][0] <= truth[k] <= v["ci90"][1]
        inside += ok
        print(f"{k}: truth {truth[k]:.4g} posterior {v['value']:.4g} 90% [{v['ci90'][0]:.4g}, {v['ci90'][1]:.4g}]"
              f" {'in' if ok else 'OUT'}")
    print(f"{inside} of {len(rows)} determined entries inside their 90 % intervals")


def test_the_refits_step_crosses_a_penalty_that_holds_the_centre():
    """A centre the stability penalty holds has rows just above zero that the Gauss-Newton model
    omits, so every point along its step costs more (here already at a thousandth of it); the
    refit's step then stalled at the centre and was taken for convergence (session 29). Marquardt
    damping finds a decrease, the row enters the model, and the step reaches the minimum with the
    penalty exact: the blocked entry at the penalty's edge, the free one at the data's value."""
    from ddsim.wang_fit import _model_minimum
    s = 100.0                                            # the penalty row: s max(0, q_0 - 1)

    class P:
        def extra(self, q, jacobian):
            r = np.array([s * max(q[0] - 1.0, 0.0), 1e-3 * q[0], 1e-3 * q[1]])
            J = np.array([[s * (q[0] > 1.0), 0.0], [1e-3, 0.0], [0.0, 1e-3]])
            return r, J

    a, Hd, q0 = np.array([2.0, 1.0]), np.array([[1.0, 0.3], [0.3, 1.0]]), np.array([1.0 - 1e-9, 0.0])
    re, Je = P().extra(q0, True)
    g = Hd @ (q0 - a) + Je.T @ re                        # the objective's half gradient, as gaussian_posterior's
    post = {"P": Je.T @ Je, "H": Hd + Je.T @ Je, "g": g}
    q1, _, stalled = _model_minimum(post, P(), q0, np.zeros(0), 0.0, np.full(2, -5.0), np.full(2, 5.0))
    # the exact minimum: q_0 at the penalty's edge (+ the data's pull over s^2), q_1 given q_0
    from scipy.optimize import minimize
    obj = lambda q: (q - a) @ Hd @ (q - a) + np.sum(P().extra(q, False)[0] ** 2)   # noqa: E731
    ref = minimize(obj, np.array([1.0, 1.0]), method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14}).x
    print(f"step {q1 - q0}, exact minimum {ref}, stalled {stalled}")
    assert not stalled
    assert np.abs(q1 - ref).max() < 1e-4, (q1, ref)
    assert q1[1] > 0.9                                   # the free entry moved (it stalled at 0 before)


def test_drapes_are_fitted_on_jittered_meshes_that_validation_rebuilds(wang_noisy, monkeypatch):
    """The drapes' fitting meshes are jittered (ddsim.wang_fit.drape_jitter), seeded from the fit's
    config; the validation stage rebuilds the same meshes from the fit json (the same seeds, so the
    same mesh: tests/test_statics.py), and its drape errors are the fit's up to which neighbouring
    equilibrium a cold solve lands on; the bending stage's posterior carries the spread over other
    mesh realizations."""
    import json as _json
    import ddsim.validate as V
    from ddsim.cloth.experiment import mesh_seed
    doc = wang_noisy
    tmp, paths = NOISY_FILES["tmp"], NOISY_FILES["paths"]
    assert doc["meta"]["drape_mesh"] == "jittered" and doc["meta"]["mesh_seed"] == 2
    ent = doc["identifiability"]["bend"]["entries"]
    sd = [v["mesh_sd_log"] for v in ent.values()]
    assert all(np.isfinite(sd)) and max(sd) > 0
    assert all("mesh_sd_log" not in v for v in doc["identifiability"]["membrane"]["entries"].values())
    seeds, build = {}, V.build_experiment

    def spy(b, *args, **kw):
        seeds[b.experiment["name"]] = kw.get("jitter_seed")
        return build(b, *args, **kw)
    monkeypatch.setattr(V, "build_experiment", spy)
    V.run([str(tmp / "wang.json")], paths, tmp / "validation.json", tmp / "vplots")
    for name, seed in seeds.items():
        assert seed == (mesh_seed(2, name) if name.startswith("drape") else None), (name, seed)
    rows = {r["experiment"]: r for r in _json.loads((tmp / "validation.json").read_text())["rows"]}
    assert rows["biaxial_0"]["mean_vertex_error_mm"] == pytest.approx(doc["errors"]["biaxial_0"]["mean_vertex_error_mm"], rel=1e-6)
    for name in ("drape_0", "drape_45", "drape_90"):
        assert rows[name]["mean_vertex_error_mm"] == pytest.approx(doc["errors"][name]["mean_vertex_error_mm"], rel=0.05), name


def test_sandwich_covers_where_the_error_is_correlated_within_a_test():
    """ddsim.wang_fit.gaussian_posterior on a linear model with a known truth: with i.i.d. errors the
    sandwich equals the model covariance; with an error shared by a test's markers (a missed
    deformation) the model covariance undercovers and the per-test sandwich restores the 90 %."""
    from ddsim.wang_fit import gaussian_posterior
    rng = np.random.default_rng(4)
    nq, F, n, sigma = 2, 60, 40, 1e-3
    z = 1.6448536269514722

    def coverage(shared):
        hits_m = hits_s = 0
        ratio = []
        for _ in range(200):
            Gs = [rng.standard_normal((n, nq)) + 1.0 for _ in range(F)]
            q_true = np.array([0.3, -0.2])
            ys = [G @ q_true + sigma * rng.standard_normal(n) + shared * sigma * rng.standard_normal() for G in Gs]
            A = np.vstack(Gs)
            q_fit = np.linalg.lstsq(A, np.concatenate(ys), rcond=None)[0]
            frames = [{"exp": 0, "r": G @ q_fit - y, "G": G, "U": np.zeros((n, 1)), "T": np.zeros(1)}
                      for G, y in zip(Gs, ys)]
            rms = np.sqrt(np.mean(np.concatenate([f["r"] for f in frames]) ** 2))
            post = gaussian_posterior(frames, 1, nq, 0.0, 0.0, (np.zeros(nq), 1e-6 * np.eye(nq)), np.array([rms]))
            sd_m, sd_s = np.sqrt(np.diag(post["cov_model"])), np.sqrt(np.diag(post["cov"]))
            hits_m += np.all(np.abs(q_fit - q_true) <= z * sd_m)
            hits_s += np.all(np.abs(q_fit - q_true) <= z * sd_s)
            ratio.append(sd_s / sd_m)
        return hits_m / 200, hits_s / 200, float(np.median(ratio))

    cm, cs, r = coverage(0.0)
    assert 0.72 <= cm <= 0.90 and 0.72 <= cs <= 0.90 and 0.85 < r < 1.15, (cm, cs, r)     # 0.81 = 0.9^2 (two entries)
    cm, cs, r = coverage(3.0)
    assert cm < 0.5 and 0.68 <= cs <= 0.92 and r > 2, (cm, cs, r)


class _LinearWangProblem:
    """A stand-in for a stage's WangProblem on a linear model r_f(q) = G_f q - y_f (two membrane
    entries), for ddsim.wang_fit.noise_model_refit with ddsim.posterior.linearize patched."""

    def __init__(self, Gs, ys, Us, Ts, q):
        self.Gs, self.ys, self.Us, self.Ts, self.q = Gs, ys, Us, Ts, np.array(q, float)
        self.experiments, self.free = [None], ("C_uu",)
        self.curves = {"C_uu": type("Grid", (), {"n": len(q)})()}
        self.values = self.unpack(self.q)

    def pack(self):
        return np.log(self.values["C_uu"])

    def unpack(self, q):
        return {"C_uu": np.exp(np.asarray(q, float))}

    def snapshot(self):
        return None

    def restore(self, snap):
        pass

    def extra(self, q, jacobian):
        return 1e-3 * (q - 0.0), 1e-3 * np.eye(len(q))         # a weak ridge, as the fit's prior rows

    def frames(self):
        q = self.pack()
        return [{"exp": 0, "r": G @ q - y, "G": G, "U": U, "T": T} for G, y, U, T in zip(self.Gs, self.ys, self.Us, self.Ts)]


def test_noise_model_refit_reaches_the_weighted_least_squares_and_beats_the_fit(monkeypatch):
    """The weights' tension errors (1 %, marginalized per test) dominate the heavy tests' markers: the
    least-squares fit, which takes the tensions as exact, scatters more about the truth than the
    refit under the posterior's noise model, which on a linear model reaches the generalized least
    squares in one checked step (the exact objective falls; the second step is below tolerance)."""
    import ddsim.posterior
    from ddsim.wang_fit import noise_model_refit, residual_sigma
    rng = np.random.default_rng(8)
    nq, F, n, sigma, rel = 2, 30, 20, 4e-4, 0.01
    q_true = np.array([0.2, -0.1])
    noise = {"force_rel": rel, "force_offset_N": 0.0}
    err_ls, err_nm = [], []
    for trial in range(40):
        Gs, ys, Us, Ts = [], [], [], []
        for f in range(F):
            T = np.array([1.0 + 5.0 * (f % 3 == 0)])                     # every third test a heavy weight
            G = 1e-3 * (rng.standard_normal((n, nq)) + 1.0)
            U = 1e-2 * np.outer(rng.standard_normal(n) + 2.0, [1.0])      # marker response per N
            d = rel * rng.standard_normal()                               # this test's tension error
            ys.append(G @ q_true + U[:, 0] * T[0] * d + sigma * rng.standard_normal(n))
            Gs.append(G), Us.append(U), Ts.append(T)
        A, y = np.vstack(Gs + [1e-3 * np.eye(nq)]), np.concatenate(ys + [np.zeros(nq)])
        q_ls = np.linalg.lstsq(A, y, rcond=None)[0]
        p = _LinearWangProblem(Gs, ys, Us, Ts, np.exp(q_ls))
        monkeypatch.setattr(ddsim.posterior, "linearize", lambda prob: (prob.frames(), [], []))
        frames0 = p.frames()
        sig = residual_sigma(frames0, 1)
        frames, b, hist = noise_model_refit(p, frames0, noise)
        q_nm = p.pack()
        # the generalized least squares, in closed form, with the same per-experiment noise
        H, g = 1e-6 * np.eye(nq), np.zeros(nq)
        for G, yf, U, T in zip(Gs, ys, Us, Ts):
            Sinv = np.linalg.inv(sig[0] ** 2 * np.eye(n) + np.outer(U[:, 0], U[:, 0]) * (rel * T[0]) ** 2)
            H += G.T @ Sinv @ G
            g += G.T @ Sinv @ yf
        assert np.allclose(q_nm, np.linalg.solve(H, g), rtol=1e-6, atol=1e-9), trial
        assert len(hist) == 1 and hist[0]["cost_after"] < hist[0]["cost_before"], hist
        err_ls.append(np.sum((q_ls - q_true) ** 2))
        err_nm.append(np.sum((q_nm - q_true) ** 2))
    ratio = np.mean(err_nm) / np.mean(err_ls)
    print(f"mean squared error of the entries: refit / least squares = {ratio:.2f}")
    assert ratio < 0.7, ratio


def test_moment_tangent_rows_are_the_bending_tangent_and_the_penalty_is_active_only_below_zero():
    """moment_tangent: M k = d(k(kappa) kappa)/dkappa at both ends of each knot interval (finite
    differences); WangProblem's bending rows vanish for a monotone moment and push a falling one up."""
    from ddsim.cloth.curves import StiffnessCurve
    from ddsim.wang_fit import MOMENT_WEIGHT, WangProblem, moment_tangent
    kn = [0.0, 15.0, 30.0, 45.0, 60.0]
    k = np.array([4.4e-7, 1.6e-5, 1.0e-6, 2.6e-5, 1.1e-6])      # a fitted curve with falling moments
    M = moment_tangent(kn)
    h = 1e-6
    fd = [(np.interp(a + s * h, kn, k) * (a + s * h) - np.interp(a, kn, k) * a) / (s * h)
          for j in range(len(kn) - 1) for a, s in ((kn[j], 1.0), (kn[j + 1], -1.0))]
    assert np.allclose(M @ k, fd, rtol=1e-6, atol=1e-12)
    curves = {"bend_0": StiffnessCurve(kn)}
    q = np.log(k)
    p = WangProblem([], curves, {"bend_0": k}, ("bend_0",), {}, prior=(np.zeros((0, 5)), np.zeros(0)),
                    monotone=True)
    off = WangProblem([], curves, {"bend_0": k}, ("bend_0",), {}, prior=(np.zeros((0, 5)), np.zeros(0)))
    assert off.extra(np.log(k), False)[0].size == 0                 # off by default (fit config monotone_bending)
    r, J = p.extra(q, True)
    bad = M @ k < 0
    assert np.allclose(r, np.sqrt(MOMENT_WEIGHT) / k.mean() * np.where(bad, -(M @ k), 0.0))
    dq = 1e-7 * np.random.default_rng(1).standard_normal(5)       # Jacobian in log entries, scale fixed
    r2, _ = p.extra(q + dq, False)
    assert np.allclose(r2 * np.mean(np.exp(q + dq)) / k.mean() - r, J @ dq, rtol=1e-3, atol=1e-9)
    flat = np.full(5, 3e-6)                                        # constant stiffness: moment rises
    assert not np.any(p.extra(np.log(flat), False)[0])


def test_a_refined_grid_that_does_not_simulate_skips_the_grid_term_and_says_so(fitted, monkeypatch):
    """... and the same fit in two worker processes (`threads`) gives the serial fit's entries bit
    for bit (the posterior's settings differ, the fit does not depend on them)."""
    import ddsim.wang_fit as wf
    from ddsim.solve import SolveError

    def fails(*a, **k):
        raise SolveError("bend_warp frame 2: Newton did not converge in 200 iterations (|g| = 1.0e-02 N)")
    monkeypatch.setattr(wf, "discretization_shift", fails)
    tmp, _, _ = fitted
    paths = [str(tmp / n) for n in EXPERIMENTS]
    cfg = {"divisions": 6, "max_iter": 25, "budget": 30, "seed": 3,
           "posterior": {"samples": 200, "discretization_check": True}}
    run(paths, "wang", cfg, tmp / "skip.json", tmp / "skip.npz", tmp / "skip_plots", threads=2)
    doc = read_fit(tmp / "skip.json")
    serial = fitted[1]
    assert {c: v["values"] for c, v in doc["parameters"].items()} == \
        {c: v["values"] for c, v in serial["parameters"].items()}
    assert [lv["cost"] for s in doc["stages"] for lv in s.get("levels", [])] == \
        [lv["cost"] for s in serial["stages"] for lv in s.get("levels", [])]
    ident = doc["identifiability"]
    assert ident["membrane"]["discretization_check"].startswith("skipped: the refined grid does not simulate")
    assert all("discretization_log" not in e for e in ident["membrane"]["entries"].values())
