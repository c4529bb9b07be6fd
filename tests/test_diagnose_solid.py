"""Hidden effects in soft-tissue (kind: solid) specimens, found blind (issue 5, Bickel et al. 2009).
The virtual tissue rig hides one effect at a magnitude drawn from the seed in
rig.virtual.effects.SOLID_RANGES on an effect-free truth (preset homogeneous_foam); the test writes
it into the specimen's world: block, which only rig/virtual reads, and runs the pipeline through
Snakemake (rig -> tetrahedralize -> diagnose, two cores). The diagnosis sees the bundles and the
tet mesh only; the truth is read here, for the location check.

Small: a 3,000-element world, a ~1,500-element fit mesh, nine pokes (a 3 x 3 grid, 20 mm disc) of three depths.
bench/bench_diagnose_solid.py runs more seeds and prints the rates."""
import json
import os

import numpy as np
import pytest
import yaml

from rig.virtual.effects import draw_effect

from conftest import run_snakemake

SEED = int(os.environ.get("DDSIM_TEST_SEED", "2012"))
# a 3 x 3 grid 30 mm apart over the middle, where the inclusion is seeded (+-30 mm): on five pokes
# leave-one-poke-out let effect-free worlds gain 21-30% (docs/diagnose.md, "Solid specimens")
POKES = {f"poke_0{3 * j + i + 1}": {"probe_diameter_m": 0.02, "site_m": [0.03 * (i - 1), 0.03 * (j - 1)],
                                    "depths_m": [0.002, 0.004, 0.006], "role": "fit"} for j in range(3) for i in range(3)}
TET = {"elements": 2500, "epsilon_rel": 5.0e-3, "tolerance_rel": 0.5}
LOCATION_TOL_M = 0.02           # the found ball's centre from the inclusion's (the scan's grid is 10 mm)
# cause -> reason, for a cause known to fall short (an xfail, run with DDSIM_TEST_ALL=1 only); none
# since the heterogeneity's held-out gain is weighed against the noise (ddsim.diagnose.solid.noise_z:
# the paired z over frames capped it at 2.0-2.55 on this design; docs/diagnose.md, "Solid specimens")
WEAK = {}
CAUSES = [c for c in ("heterogeneity", "strain_stiffening") if c not in WEAK or os.environ.get("DDSIM_TEST_ALL") == "1"]


def world(seed, effects):
    return {"shape": "pillow", "truth": "homogeneous_foam", "elements": 3000, "seed": int(seed), "plate": "contact",
            "markers": 40, "noise": {"position_m": 3.0e-4, "force_rel": 0.02, "force_offset_N": 0.01},
            "effects": list(effects)}


def specimens():
    rng = np.random.default_rng(SEED)
    out = {}
    for i, cause in enumerate(("heterogeneity", "strain_stiffening")):
        eff = draw_effect(cause, int(rng.integers(1 << 30)), kind="solid")
        if cause not in CAUSES:
            continue
        # the tests check the first finding: the diagnosis stops there (as the cloth's one-cause specimens)
        out[f"hide-{cause}"] = ({"kind": "solid", "world": world(600 + i, [eff]), "tetrahedralize": TET,
                                 "diagnose": {"max_findings": 1}}, [eff])
    # one round of follow-up pokes: the DAG captures what the first diagnosis suggests, then rediagnoses
    out["null-0"] = ({"kind": "solid", "world": world(700, []), "tetrahedralize": TET,
                      "diagnose": {"solid": {"followup_rounds": 1}}}, [])
    return out


def snakemake(workdir, *targets):
    return run_snakemake(workdir, *targets, timeout=1800)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("diagnose_solid")
    specs = specimens()
    cfg = {"seed": 1, "tissue_experiments": POKES, "specimens": {k: v[0] for k, v in specs.items()}}
    (tmp / "config.yaml").write_text(yaml.safe_dump(cfg))
    r = snakemake(tmp, *[f"results/{s}/diagnosis.json" for s in specs])
    assert r.returncode == 0, r.stderr[-5000:]
    docs = {s: json.loads((tmp / "results" / s / "diagnosis.json").read_text()) for s in specs}
    for s, d in docs.items():
        found = [(f["cause"], round(f["gain"], 3), round(f["evidence"]["z"], 2)) for f in d["findings"]]
        tested = [(c["cause"], round(c["heldout"]["gain"], 3), round(c["heldout"]["z"], 2))
                  for c in d["rounds"][0]["candidates"] if c.get("tested")]
        print(f"{s}: hidden {[(e['cause'], round(e['magnitude'], 2)) for e in specs[s][1]]} -> found {found} "
              f"(round 1 tested {tested}) in {d['seconds']:.0f} s CPU")
    return tmp, specs, docs


def test_null_specimen_reports_nothing(run):
    _, _, docs = run
    d = docs["null-0"]
    assert d["kind"] == "solid" and d["result"] == "none", [(f["cause"], f["gain"]) for f in d["findings"]]
    assert d["warnings"] == []          # nine pokes: not a design the diagnosis warns about
    assert d["heldout_error_mm"]["baseline"] > 0 and d["heldout_error_N"]["baseline"] > 0


@pytest.mark.parametrize("cause", [pytest.param(c, marks=pytest.mark.xfail(reason=WEAK[c], strict=False))
                                   if c in WEAK else c for c in CAUSES])
def test_hidden_cause_is_named_first(run, cause):
    from rig.virtual.tissue import true_truth      # the truth, for the check only
    _, specs, docs = run
    d = docs[f"hide-{cause}"]
    assert d["findings"], f"{cause} hidden, nothing found: {d['rounds'][0]['candidates']}"
    first = d["findings"][0]
    assert first["cause"] == cause, [f["cause"] for f in d["findings"]]
    assert first["heldout_error_after"]["N"] < first["heldout_error_before"]["N"]
    if cause == "heterogeneity":
        centre = np.asarray(true_truth(specs[f"hide-{cause}"][0]["world"])["inclusion"]["center_m"])
        got = np.asarray(first["location"]["center_m"])
        print("inclusion centre true", centre, "found", got)
        assert np.linalg.norm(got - centre) <= LOCATION_TOL_M
        assert first["location"]["stiffness_factor"] > 1.0


def test_outputs_a_person_reads(run):
    tmp, _, docs = run
    # the null's and the stiffening's heterogeneity fits gain BIC 27-29 and are rejected held out
    assert any(d.get("followup") for d in docs.values()), {s: d["result"] for s, d in docs.items()}
    for s in docs:
        md = (tmp / "results" / s / "diagnosis.md").read_text()
        assert md.startswith(f"# Diagnosis: {s} (solid)")
        for png in ("diagnose_residual_map.png", "diagnose_force_depth.png"):
            assert os.path.getsize(tmp / "results" / s / "plots" / png) > 1000
        fu = docs[s].get("followup")
        if fu:      # an unconfirmed localized cause: its follow-up pokes, in the report and its plot
            assert fu["cause"] == "heterogeneity" and "heterogeneity" not in docs[s]["result"]
            assert fu["bic_before"] - fu["bic_after"] >= 10.0 and len(fu["pokes"]) == 3
            first = fu["pokes"][0]["name"]
            assert f"## Follow-up pokes: {fu['cause']} not confirmed" in md and f"{first}: {{probe_diameter_m:" in md
            assert os.path.getsize(tmp / "results" / s / "plots" / "diagnose_followup.png") > 1000


def test_followup_round_captures_the_suggested_pokes_and_diagnoses_again(run):
    """followup_rounds 1 on the null: diagnosis_0 suggests pokes, the virtual rig captures them
    (ddsim followup), and diagnosis.json is the diagnosis of the nine pokes and those."""
    from ddsim.diagnose.design import experiments
    from ddsim.io import find_bundles, read_bundle
    tmp, _, docs = run
    here = tmp / "results" / "null-0" / "followup"
    d0 = json.loads((here / "diagnosis_0.json").read_text())
    assert d0["experiments"] == sorted(POKES) and d0["followup"], d0["result"]
    asked = experiments(d0)
    assert [e["name"] for e in asked] == ["followup_01", "followup_02", "followup_03"]
    got = json.loads((here / "round_1" / "followup.json").read_text())
    assert got["experiments"] == asked and got["cause"] == "heterogeneity"
    for b, e in zip(find_bundles(here / "round_1"), asked):
        bundle = read_bundle(b)
        assert bundle.experiment["name"] == e["name"] and bundle.n_frames == 1 + len(e["depths_m"])
        assert np.allclose(bundle.experiment["site_m"], e["site_m"])
    final = docs["null-0"]
    assert final["experiments"] == sorted(POKES) + [e["name"] for e in asked]
    if final.get("followup"):           # numbered after the captured ones
        assert final["followup"]["pokes"][0]["name"] == "followup_04"
    # the null's rejected ball of round 0 gets no support from the pokes placed to test it
    h0 = [c for c in d0["rounds"][0]["candidates"] if c["cause"] == "heterogeneity" and c.get("heldout")]
    h1 = [c for c in final["rounds"][0]["candidates"] if c["cause"] == "heterogeneity" and c.get("heldout")]
    print("null-0 heterogeneity gain: before", [round(c["heldout"]["gain"], 3) for c in h0],
          "after the follow-ups", [round(c["heldout"]["gain"], 3) for c in h1])
    assert all(not c["significant"] for c in h1)
    from ddsim.report import followup_rounds_section       # the report's table of the rounds
    table = "\n".join(followup_rounds_section(tmp / "results" / "null-0" / "diagnosis.json"))
    assert "<td>before round 1</td><td>9</td><td></td>" in table
    assert "<td>final</td><td>12</td><td>followup_01, followup_02, followup_03</td>" in table


def test_followup_rounds_need_a_virtual_solid(tmp_path):
    from ddsim.config import ConfigError, load_config
    cfg = {"seed": 1, "tissue_experiments": POKES,
           "specimens": {"s": {"kind": "solid", "measured": str(tmp_path), "diagnose": {"solid": {"followup_rounds": 2}}}}}
    with pytest.raises(ConfigError, match="specimens.s.diagnose.solid.followup_rounds: 2 rounds need a virtual solid"):
        load_config(cfg)


def test_effects_leave_effect_free_worlds_alone():
    """No effects: the truth is the preset's, bit for bit; a heterogeneity centre is seeded in the top half."""
    from rig.virtual.tissue import true_truth
    from rig.virtual.tissue.world import load_truth
    w = world(5, [])
    assert true_truth({**w, "truth": "foam_pillow"}) == load_truth("foam_pillow", "pillow")
    t = true_truth({**w, "effects": [{"cause": "heterogeneity", "magnitude": 3.0}]})
    assert t["inclusion"]["stiffness_ratio"] == 4.0 and t["inclusion"]["center_m"][2] >= 0.03
    assert true_truth({**w, "effects": [{"cause": "strain_stiffening", "magnitude": 2.5}]})["stiffening"]["alpha"] == 2.5
    from rig.virtual.effects import EffectError
    with pytest.raises(EffectError, match="world.effects\\[0\\]: the truth already has an inclusion"):
        true_truth({**w, "truth": "foam_pillow", "effects": [{"cause": "heterogeneity"}]})


def test_neohookean_stiffening_energy_derivatives():
    """ddsim.diagnose.solid.nh_state (the diagnosis's Neo-Hookean + a mu s^2/4 stiffening, per-element
    mu, lambda): gradient, Hessian and d f / d a against finite differences; a = 0 is
    ddsim.tissue.neohookean's energy."""
    from ddsim.diagnose import solid
    from ddsim.tissue import fem, neohookean as nh
    X, tets = fem.box_mesh((0.02, 0.02, 0.01), (2, 2, 1))
    m = fem.tet_mesh(X, tets)
    rng = np.random.default_rng(0)
    x = X.ravel() + 1e-3 * rng.standard_normal(X.size)
    mu, lam, a = 1e3 * (1 + rng.random(m.n_elements)), 3e3 * (1 + rng.random(m.n_elements)), 2.5
    st = solid.nh_state(m, mu, lam, a, x)
    d, h = 1e-4 * rng.standard_normal(X.size), 1e-4
    p, q = solid.nh_state(m, mu, lam, a, x + h * d), solid.nh_state(m, mu, lam, a, x - h * d)
    assert abs((p["psi"] - q["psi"]) / (2 * h) - st["f"] @ d) <= 1e-6 * abs(st["f"] @ d)
    Hd = st["H"] @ d
    assert np.abs((p["f"] - q["f"]) / (2 * h) - Hd).max() <= 1e-6 * np.abs(Hd).max()
    pa, qa = solid.nh_state(m, mu, lam, a + 1e-5, x), solid.nh_state(m, mu, lam, a - 1e-5, x)
    assert np.abs((pa["fe"] - qa["fe"]) / 2e-5 - st["fa"]).max() <= 1e-6 * np.abs(st["fa"]).max()
    E, g, H = nh.energy_grad_hess(m, mu, lam, x)
    s0 = solid.nh_state(m, mu, lam, 0.0, x)
    assert np.isclose(s0["psi"], E, rtol=1e-12) and np.allclose(s0["f"], g, rtol=0, atol=1e-12 * np.abs(g).max())
    assert abs(s0["H"] - H).max() <= 1e-12 * abs(H).max()


def test_solid_settings_baseline_and_min_gain():
    from ddsim.diagnose.solid import settings
    assert settings({})["solid"]["baseline"] == "linear" and settings({})["min_gain"] == 0.15
    assert settings({"solid": {"baseline": "neo_hookean"}})["min_gain"] == 0.15
    assert settings({"min_gain": 0.2, "solid": {"baseline": "neo_hookean"}})["min_gain"] == 0.2
    with pytest.raises(ValueError, match="diagnose.solid.baseline"):
        settings({"solid": {"baseline": "stvk"}})


def test_few_pokes_are_warned_about():
    from ddsim.diagnose.solid import design_warnings
    assert design_warnings(9) == [] and design_warnings(16) == []
    (w,) = design_warnings(5)
    assert w.startswith("5 fitting pokes") and "docs/diagnose.md" in w


def test_hidden_stiffening_ranks_first(run):
    """What holds on every fitting mesh so far: with stiffening hidden, its extension predicts the
    held-out pokes better than the baseline and better than any other candidate (round 1)."""
    _, _, docs = run
    tested = [c for c in docs["hide-strain_stiffening"]["rounds"][0]["candidates"] if c.get("tested")]
    best = max(tested, key=lambda c: c["heldout"]["gain"])
    assert best["cause"] == "strain_stiffening" and best["heldout"]["gain"] > 0.1, \
        [(c["cause"], c["heldout"]["gain"]) for c in tested]


def test_noise_z_is_calibrated_and_not_bounded_by_few_frames():
    """ddsim.diagnose.solid.noise_z on synthetic held-out residuals (27 frames of 130 whitened rows):
    a change that explains nothing stays under the bar at its normal rate, whatever the residual
    scale; a gain carried by 3 frames, which the paired z over frames caps at 1.8, is found."""
    from ddsim.diagnose import compare
    from ddsim.diagnose.solid import noise_z
    rng = np.random.default_rng(5)
    nf, m = 27, 130

    def cv(res):
        return {"frames": [(f"poke_{f // 3}", f % 3, float(r @ r), float(m)) for f, r in enumerate(res)],
                "dist": {}, "force": {}, "residuals": res}
    zs = []
    for _ in range(400):
        scale = rng.uniform(1.0, 1.3)                       # the whitening off by up to 30%
        rb = [scale * rng.standard_normal(m) for _ in range(nf)]
        delta = [0.01 * rng.standard_normal(m) for _ in range(nf)]     # a change unrelated to the data
        zs.append(noise_z(cv(rb), cv([b - d for b, d in zip(rb, delta)])))
    zs = np.array(zs)
    assert np.mean(zs > 2.5) < 0.02 and abs(np.std(zs) - 1) < 0.15 and np.mean(zs) < 0
    # three frames carry a systematic error of 3 noise sd per row over 20 rows, which the
    # extension removes; elsewhere it moves the prediction a little
    rb, ra = [], []
    for f in range(nf):
        e = rng.standard_normal(m)
        sig = np.zeros(m)
        if f < 3:
            sig[:20] = 3.0
        rb.append(e + sig)
        ra.append(e + 0.05 * rng.standard_normal(m))
    z = noise_z(cv(rb), cv(ra))
    zp = compare(cv(rb), cv(ra), {"bootstrap": 0}, rng)["z"]
    print(f"noise z {z:.1f}, paired z {zp:.2f}; unrelated changes: z mean {zs.mean():.2f}, sd {zs.std():.2f}, "
          f"> 2.5 in {np.mean(zs > 2.5):.1%}")
    assert zp < 2.5 < z


def test_stiffening_frame_solve_has_one_analysis_and_an_exact_jacobian(box_pokes, monkeypatch):
    """A stiffening frame's Newton factors its tangents on one analysis of the reduction
    (ddsim.sparse), and the factorization FrameSol keeps for the sensitivities gives d residual /
    d a equal to a finite difference of re-solved frames (the direct solve; the adjoint's
    transposed solves agree with it)."""
    from ddsim import sparse
    from ddsim.diagnose import solid
    from ddsim.tissue import linear as lin
    body, exp = box_pokes((4e-3, 3e-3))
    fr = exp.frames[0]
    act = lin.forward(body, exp, fr, 2e4, 0.35).active
    spec = solid.Spec(np.append(lin.q_of(2e4, 0.35, 1), 60.0), ("strain_stiffening",))
    analyses = []
    orig = sparse.Pattern.__init__
    monkeypatch.setattr(sparse.Pattern, "__init__", lambda self, *a, **k: (analyses.append(1), orig(self, *a, **k))[1])
    sol = solid.solve_frame(body, exp, fr, spec, act)
    assert sol.iterations >= 2 and len(analyses) == 1 and isinstance(sol.lu, sparse.Factor)

    def rows(s):
        return np.concatenate([exp.misfit(s.u, fr).ravel() / exp.sigma_x, (s.force - fr.force) / exp.sigma_force(fr.force)])
    dF = solid.parameter_forces(body, spec, sol)[:, 2:3]                  # the stiffening's column
    J = solid.response(body, exp, fr, sol, act, dF)[:, 0]
    h = 1.0
    up, dn = (solid.solve_frame(body, exp, fr, solid.Spec(np.append(spec.theta[:2], 60.0 + s * h), spec.causes), act)
              for s in (1, -1))
    fd = (rows(up) - rows(dn)) / (2 * h)
    assert np.abs(fd).max() > 1e-3                                        # a is seen by the data
    assert np.abs(J - fd).max() <= 1e-4 * np.abs(fd).max()
    W, sel = solid.adjoint(body, exp, fr, sol, act)
    assert np.abs(W.T @ dF[:, 0] - J).max() <= 1e-8 * np.abs(J).max()


def test_followup_pokes_go_where_the_ball_changes_the_measurements():
    """ddsim.diagnose.design: on a box with one poke at its centre, the follow-up scan for a stiff
    ball off to one side puts its first poke where the disc's footprint overlaps the ball's, finds
    nothing to separate 40 mm away, keeps the next poke a grid site away, numbers them after the
    follow-ups already taken, and finds no separation between a model and itself; the depth noise
    only discounts a separation; a disc on one vertex is not suggested."""
    from ddsim.diagnose import design, solid
    from ddsim.io.bundle import Support
    from ddsim.tissue import bc, fem, linear as lin, regions, scene
    X, T = fem.box_mesh((0.09, 0.09, 0.03), (9, 9, 3), origin=(-0.045, -0.045, 0.0))
    body = scene.body(X, T)
    g = np.linspace(-0.04, 0.04, 7)
    mr = np.array([[x, y, 0.03] for x in g for y in g])
    base = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="fixed")], 1e-6)
    disc = bc.Disc(np.array([0.0, 0.0, 0.026]), np.array([0, 0, -1.0]), 0.01)
    fr = scene.Frame(1, [disc], [disc.candidates(X, body.normals, body.boundary)], np.array([1.0]), mr.copy(),
                     np.ones(len(mr), bool), 0.004)
    exp = scene.Experiment("poke_01", "fit", "probe", [fr], scene.embed(body.mesh, mr), mr, base, 3e-4, 0.02, 0.01)
    blocks = [{"name": "poke_01", "probe_diameter_m": 0.03, "site_m": [0.0, 0.0], "depths_m": [0.002, 0.004]},
              {"name": "followup_01", "probe_diameter_m": 0.03, "site_m": [-0.03, -0.03], "depths_m": [0.002, 0.004]}]
    P, _ = regions.quadrature(X, body.mesh.tets, 2)
    centre = np.array([0.025, -0.02, 0.02])
    ball = (centre, 0.012, regions.inside(P, centre, np.full(3, 0.012)).mean(1))
    cur = solid.Spec(lin.q_of(2e4, 0.3, 1))
    ext = cur.extend("heterogeneity", np.log(5.0), ball)
    opts = {"followup_pokes": 2, "followup_spacing_m": 0.015}
    out = design.followup(body, [exp], blocks, cur, ext, opts, 3e-4)
    first, second = out["pokes"]
    assert [first["name"], second["name"]] == ["followup_02", "followup_03"]
    dist = {tuple(p["site_m"]): np.linalg.norm(np.asarray(p["site_m"]) - centre[:2]) for p in out["map"]}
    assert dist[tuple(first["site_m"])] <= 0.012 + 0.015, first         # the disc's footprint over the ball's
    assert np.linalg.norm(np.asarray(first["site_m"]) - second["site_m"]) >= 0.7 * 0.015 - 1e-9
    assert first["separation"] > 25.0 and out["trials"] >= 16
    top = max(p["separation"] for p in out["map"])
    assert all(p["separation"] < 0.01 * top for p in out["map"] if dist[tuple(p["site_m"])] > 0.04)
    fr1 = design.poke_frame(body, exp, first["site_m"], 0.015, 0.004)     # the depth noise only discounts
    assert 0 < design.separation(body, exp, fr1, cur, ext, 3e-4) < design.separation(body, exp, fr1, cur, ext, 0.0)
    assert np.allclose(fr1.discs[0].axis, [0, 0, -1]) and np.isclose(fr1.discs[0].tip[2], 0.026)
    assert design.separation(body, exp, fr1, ext, ext, 3e-4) == 0.0
    assert design.poke_frame(body, exp, first["site_m"], 0.002, 0.004) is None       # a disc on one vertex


def test_search_follows_both_orders_of_two_kept_causes(monkeypatch):
    """Two causes kept in one round: each order is followed to the end and the path whose final
    model predicts the held-out pokes best wins, although greedy on the gain would take the other
    (make run's pillow with six follow-ups: the stiffening gains more, the ball first ends lower)."""
    from ddsim.diagnose import solid
    # a path's held-out whitened SSE after each set of causes; gains as the pillow's
    sse = {(): 100.0, ("a",): 60.0, ("b",): 65.0, ("a", "b"): 58.0, ("b", "a"): 50.0}
    gain = {((), "a"): 0.30, ((), "b"): 0.24, (("a",), "b"): 0.05, (("b",), "a"): 0.16}

    def cv(causes):
        return {"frames": [(0, 0, sse[causes])]}

    def screen(data, spec, opts, done, balls):
        return [{"cause": c, "statistic": 10.0, "p_value": 1e-9} for c in ("a", "b") if c not in done], None

    def test_candidate(data, spec, cost, cur_cv, r, opts, cols, balls, rng, n_obs):
        causes = tuple(spec)
        g = gain[(causes, r["cause"])]
        kept = g >= 0.15
        return (g if kept else -np.inf, r["cause"], causes + (r["cause"],), 0.0,
                cv(causes + (r["cause"],)) if kept else None, dict(r))

    monkeypatch.setattr(solid, "screen", screen)
    monkeypatch.setattr(solid, "test_candidate", test_candidate)
    state = {"spec": (), "cost": 0.0, "cv": cv(()), "findings": [], "rounds": [], "done": set(), "unconfirmed": {}}
    out = solid.search((None, {"max_findings": 2, "alpha": 1e-3}, None, None, 0), state)
    assert [f["cause"] for f in out["findings"]] == ["b", "a"]
    assert out["alternatives"] == [{"path": ["a"], "heldout_whitened_sse": 60.0},
                                   {"path": ["b", "a"], "heldout_whitened_sse": 50.0}]
    assert [len(r["candidates"]) for r in out["rounds"]] == [2, 1]
    # one cause kept per round: no branching, greedy
    gain[((), "b")] = 0.1
    out = solid.search((None, {"max_findings": 2, "alpha": 1e-3}, None, None, 0), state)
    assert [f["cause"] for f in out["findings"]] == ["a"] and "alternatives" not in out
    # max_findings 1: the best gain, no second round to compare paths with
    gain[((), "b")] = 0.24
    out = solid.search((None, {"max_findings": 1, "alpha": 1e-3}, None, None, 0), state)
    assert [f["cause"] for f in out["findings"]] == ["a"] and "alternatives" not in out
