"""The virtual tissue rig: energy derivatives against finite differences, a patch test, contact
convergence, force against depth, the inclusion, sensors, determinism, and the bundles it writes."""
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from ddsim.config import ConfigError, experiments, load_config, rig_spec
from ddsim.io import read_bundle
from rig.virtual import capture
from rig.virtual.tissue import (GRAVITY, PEN_TOL_M, build_world, contact_samples, poke, probe_axis, sensors,
                                tolerance, truth_field)
from rig.virtual.tissue.mesh import locate_above, specimen_mesh, vertex_normals
from rig.virtual.tissue.world import (Elastic, Probe, Scene, SurfaceSamples, disc_distance, load_truth,
                                      psi_terms)

ROOT = Path(__file__).resolve().parents[1]
COARSE = 700                    # world elements in these tests (the example config uses 24,000)


def fd_check(fun, x, d, h=1e-7):
    """Central difference of fun along d."""
    return (fun(x + h * d) - fun(x - h * d)) / (2 * h)


@pytest.mark.parametrize("stiff", [0.0, 3.0])
def test_energy_density_derivatives(stiff):
    rng = np.random.default_rng(0)
    F = np.eye(3) + 0.25 * rng.standard_normal((6, 3, 3))
    F[np.linalg.det(F) < 0] *= -1
    mu, lam = np.full(6, 3e3), np.full(6, 8e3)
    alpha, beta = np.full(6, stiff), np.full(6, 4.0)
    psi, P, C = psi_terms(F, mu, lam, alpha, beta)
    dF = rng.standard_normal((6, 3, 3))
    num = fd_check(lambda G: psi_terms(G, mu, lam, alpha, beta)[0], F, dF, 1e-6)
    np.testing.assert_allclose(np.einsum("eij,eij->e", P, dF), num, rtol=1e-6, atol=1e-9)
    numP = fd_check(lambda G: psi_terms(G, mu, lam, alpha, beta)[1], F, dF, 1e-6)
    np.testing.assert_allclose(np.einsum("eijkl,ekl->eij", C, dF), numP, rtol=1e-5, atol=1e-6)
    # rigid rotation: no energy, no stress
    Q = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    Q *= np.sign(np.linalg.det(Q))
    p0, P0, _ = psi_terms(Q[None], mu[:1], lam[:1], alpha[:1], beta[:1])
    assert abs(p0[0]) < 1e-9 and np.abs(P0).max() < 1e-9


def test_world_gradient_and_hessian_against_finite_differences():
    rng = np.random.default_rng(1)
    mesh = specimen_mesh("pillow", 300, rng)
    truth = load_truth({"preset": "foam_pillow", "inclusion": {"center_m": [0, 0, 0.03], "radii_m": [0.04, 0.04, 0.03]}},
                       "pillow")
    el = Elastic(mesh, truth)
    # a large smooth strain (where the stiffening term matters) plus a little noise
    x = mesh.X @ (np.eye(3) + 0.2 * rng.standard_normal((3, 3))).T + 3e-4 * rng.standard_normal(mesh.X.shape)
    E, g, H = el(x)
    assert np.isfinite(E)
    d = rng.standard_normal(x.shape)
    np.testing.assert_allclose(g @ d.ravel(), fd_check(lambda y: el(y, False)[0], x, d, 1e-7), rtol=1e-6)
    np.testing.assert_allclose(H @ d.ravel(), fd_check(lambda y: el(y, False)[1], x, d, 1e-7), rtol=1e-5, atol=1e-6)
    # the disc contact: deep enough that the face and the rounded rim both touch
    top = mesh.faces[mesh.face_kind != "bottom"]
    probe = Probe(SurfaceSamples(mesh.X, top, m=3), 0.02, 0.004, 1e9, 500.0)
    probe.project = False
    probe.tip = np.array([0.005, 0.0, 0.057])
    probe.lam = np.where(rng.random(len(probe.lam)) < 0.5, 300.0, 0.0)
    n = 3 * mesh.n
    Ec, gc, Hc, axial = probe.terms(mesh.X, n)
    assert axial > 0 and Ec != 0
    d = rng.standard_normal(mesh.X.shape) * 1e-3
    np.testing.assert_allclose(gc @ d.ravel(), fd_check(lambda y: probe.terms(y, n, False)[0], mesh.X, d, 1e-6),
                               rtol=1e-5)
    np.testing.assert_allclose(Hc @ d.ravel(), fd_check(lambda y: probe.terms(y, n, False)[1], mesh.X, d, 1e-6),
                               rtol=1e-4, atol=1e-6 * np.abs(Hc @ d.ravel()).max())


def test_disc_distance():
    tip, axis = np.zeros(3), np.array([0.0, 0.0, -1.0])
    p = np.array([[0.0, 0.0, -0.001], [0.0, 0.0, 0.002], [0.012, 0.0, 0.003], [0.0101, 0.0, 0.0], [0.012, 0.0, -0.001]])
    phi, grad = disc_distance(p, tip, axis, 0.01, 0.001)
    np.testing.assert_allclose(phi[:2], [0.001, -0.002], atol=1e-15)     # in front of the face / inside
    np.testing.assert_allclose(grad[0], axis)
    np.testing.assert_allclose(phi[2], 0.002, atol=1e-15)                 # beside the side wall
    assert phi[3] > 0                                                     # outside the rounded rim
    np.testing.assert_allclose(phi[4], np.hypot(0.003, 0.002) - 0.001)    # diagonal to the rim


def test_patch_test_and_small_strain_stiffness():
    """A homogeneous stretch of a homogeneous mesh leaves interior nodes in equilibrium, and its
    energy is the uniaxial-stress one, E eps^2 / 2 per volume (E, nu the truth's small-strain pair)."""
    rng = np.random.default_rng(2)
    mesh = specimen_mesh("pillow", 400, rng)
    truth = load_truth({"preset": "foam_pillow", "stiffening": {"alpha": 0.0},
                        "inclusion": {"stiffness_ratio": 1.0}}, "pillow")
    el = Elastic(mesh, truth)
    E_mod, nu, eps = truth["youngs_modulus_Pa"], truth["poisson_ratio"], 1e-5
    F = np.diag([1 + eps, 1 - nu * eps, 1 - nu * eps])
    energy, g, _ = el(mesh.X @ F.T)
    interior = np.setdiff1d(np.arange(mesh.n), np.unique(mesh.faces))
    scale = E_mod * eps * np.cbrt(mesh.volume.mean()) ** 2
    assert np.abs(g.reshape(-1, 3)[interior]).max() < 1e-8 * scale
    np.testing.assert_allclose(energy, 0.5 * E_mod * eps ** 2 * mesh.volume.sum(), rtol=1e-4)
    np.testing.assert_allclose(truth_field({"shape": "pillow"}, [[0.018, -0.015, 0.032], [0.05, 0.05, 0.005]])
                               ["youngs_modulus_Pa"], [4 * 25e3, 25e3], rtol=1e-3)


@pytest.fixture(scope="module")
def coarse_world():
    world = {"shape": "pillow", "truth": None, "elements": COARSE, "seed": 5, "plate": "contact"}
    mesh, truth, support, _, _ = build_world(world)
    scene = Scene(mesh, truth, GRAVITY, support)
    tol = tolerance(mesh, truth)
    rest, _ = scene.solve(mesh.X.copy(), tol)
    return world, mesh, truth, scene, rest, tol


def poke_at(world_parts, site, depths, truth=None, diameter=0.03):
    world, mesh, truth0, scene0, rest, tol = world_parts
    truth = truth or truth0
    scene = Scene(mesh, truth, GRAVITY, "contact") if truth is not truth0 else scene0
    skin = mesh.faces[mesh.face_kind != "bottom"]
    h = np.cbrt(6 * mesh.volume.mean())
    scene.probe = Probe(SurfaceSamples(mesh.X, skin, m=contact_samples(mesh, skin, diameter / 2)), diameter / 2, 1e-3, 1e4 * truth["youngs_modulus_Pa"] / h,
                        0.02 * truth["youngs_modulus_Pa"])
    top = mesh.faces[mesh.face_kind == "top"]
    f, b = locate_above(rest, top, site)
    site_pt = b @ rest[top[f]]
    axis = probe_axis(b @ vertex_normals(rest, top)[top[f]], 0.0, np.random.default_rng(0))
    return poke(scene, rest, site_pt, axis, depths, tol, 1e-3, "test")


def test_contact_converges_and_force_grows_with_depth(coarse_world):
    states, forces, pens = poke_at(coarse_world, [0.0, 0.0], [0.002, 0.004, 0.006])
    assert (pens < PEN_TOL_M).all(), pens
    assert np.all(np.diff(forces) > 0) and forces[0] > 0, forces
    # stiffening: the secant stiffness F / d grows with depth
    assert forces[2] / 0.006 > forces[0] / 0.002
    scene = coarse_world[3]
    _, g, _, axial = scene.energy(states[-1], hessian=False)
    assert np.abs(g[scene.free]).max() < coarse_world[5] and np.isclose(axial, forces[-1])


def test_force_does_not_depend_on_the_loading_path(coarse_world):
    """One equilibrium per depth: reaching 3 and 6 mm in one go or through 1, 2, 4 mm gives the
    same force (a frictionless hyperelastic poke; nodes are never wrapped round the rim)."""
    _, fa, _ = poke_at(coarse_world, [-0.025, -0.025], [0.003, 0.006], diameter=0.02)
    _, fb, _ = poke_at(coarse_world, [-0.025, -0.025], [0.001, 0.002, 0.003, 0.004, 0.006], diameter=0.02)
    np.testing.assert_allclose(fb[[2, 4]], fa, rtol=2e-3)
    assert np.all(np.diff(fb) > 0)


def test_inclusion_makes_it_stiffer_there(coarse_world):
    world, mesh, truth = coarse_world[:3]
    site = truth["inclusion"]["center_m"][:2]
    soft = load_truth({"preset": "foam_pillow", "inclusion": {"stiffness_ratio": 1.0}}, "pillow")
    _, f_inc, _ = poke_at(coarse_world, site, [0.004])
    _, f_soft, _ = poke_at(coarse_world, site, [0.004], truth=soft)
    assert f_inc[0] > 1.15 * f_soft[0], (f_inc, f_soft)


def test_force_sensor_and_calibration():
    F = np.array([0.0, 0.1, 1.0, 5.0, 20.0])
    counts = sensors.fsr_counts(F)
    assert counts[0] == 0 and np.all(np.diff(counts) > 0) and counts[-1] < sensors.FULL_SCALE
    table = sensors.calibration_run(0.0, 0.0, np.random.default_rng(0))
    assert np.all(np.diff(table, axis=0) > 0)
    np.testing.assert_allclose(sensors.apply_calibration(counts, table), F, rtol=0.03, atol=0.02)
    noisy = sensors.calibration_run(0.02, 2.0, np.random.default_rng(1))
    assert np.all(np.diff(noisy, axis=0) > 0) and not np.array_equal(noisy, table)
    tip, axis = np.array([[0.0, 0, 0.07], [0.0, 0, 0.06]]), np.tile([0.0, 0.0, -1.0], (2, 1))
    t2, a2 = sensors.probe_pose(sensors.shaft_markers(tip, axis, 0.0, np.random.default_rng(0)))
    np.testing.assert_allclose(t2, tip, atol=1e-12)
    np.testing.assert_allclose(a2, axis, atol=1e-12)


def spec(shape, name="poke_01", role="fit", seed=7):
    return {"name": shape, "kind": "solid",
            "world": {"shape": shape, "truth": None, "elements": COARSE, "seed": seed, "markers": 12},
            "experiment": {"name": name, "type": "probe", "role": role, "probe_diameter_m": 0.02,
                           "site_m": [0.01, -0.01], "depths_m": [0.002, 0.004], "tilt_rad": 0.0}}


def test_pillow_capture_is_deterministic_and_hides_the_truth(tmp_path):
    s = spec("pillow", role="validation")
    capture(s, tmp_path / "a")
    capture(s, tmp_path / "b")
    for f in ("bundle.json", "arrays.npz"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
    assert (tmp_path / "a" / "capture.png").stat().st_size > 10_000
    b = read_bundle(tmp_path / "a")
    assert b.specimen["kind"] == "solid" and b.rest_uv is None and b.experiment["role"] == "validation"
    assert b.supports[0].mode == "contact" and b.n_frames == 3 and b.markers.observed.shape == (3, 12, 3)
    p = b.probes[0]
    assert p.radius_m == 0.01 and p.reading.shape == (3,) and np.all(np.diff(p.force_N) > 0)
    assert np.all(np.diff(p.calibration, axis=0) > 0)
    np.testing.assert_allclose(np.linalg.norm(p.axis, axis=1), 1.0, atol=1e-9)
    travel = (p.tip - p.tip[0]) @ p.axis[0]
    # frame 0 hovers 5 mm off; the shaft markers' noise is amplified at the tip
    np.testing.assert_allclose(np.diff(travel), [0.005 + 0.002, 0.002], atol=1.5e-3)
    text = (tmp_path / "a" / "bundle.json").read_text()
    for word in ("youngs", "poisson", "inclusion", "stiffening", "alpha", "foam_pillow"):
        assert word not in text
    assert set(np.load(tmp_path / "a" / "arrays.npz").files) >= {"rest_xyz", "markers_rest_xyz", "probe/probe/force_N"}
    # another poke of the same specimen: same surface, markers and calibration; different noise
    capture(spec("pillow", name="poke_02"), tmp_path / "c")
    c = read_bundle(tmp_path / "c")
    np.testing.assert_array_equal(c.rest_xyz, b.rest_xyz)
    np.testing.assert_array_equal(c.markers.rest_xyz, b.markers.rest_xyz)
    np.testing.assert_array_equal(c.probes[0].calibration, p.calibration)
    assert not np.array_equal(c.probes[0].shaft_markers, p.shaft_markers)


def test_face_capture_glues_the_skull(tmp_path):
    capture(spec("face"), tmp_path / "f")
    b = read_bundle(tmp_path / "f")
    skull = b.clip("skull")
    assert skull.shape == "surface" and b.supports == []
    np.testing.assert_array_equal(skull.poses, np.broadcast_to(np.eye(4), (b.n_frames, 4, 4)))
    z = b.rest_xyz[:, 2]
    assert z[skull.vertices].max() < z.max() - 0.008      # the glued side is the inner one
    assert 0.012 <= b.specimen["thickness_m"] <= 0.025
    assert np.all(np.diff(b.probes[0].force_N) > 0)


def test_example_config_and_its_errors(tmp_path):
    cfg = load_config(ROOT / "config" / "examples" / "pillow.yaml")
    exps = experiments(cfg, "pillow")
    assert len(exps) == 16 and sum(e["role"] == "validation" for e in exps.values()) == 4
    assert sum(len(e["depths_m"]) for e in exps.values()) == 48
    spec_json = json.loads(rig_spec(cfg, "pillow", "poke_01"))
    assert spec_json["kind"] == "solid" and spec_json["world"]["plate"] == "contact"
    assert cfg["specimens"]["pillow"]["tetrahedralize"]["elements"] == 1805
    raw = yaml.safe_load((ROOT / "config" / "examples" / "pillow.yaml").read_text())
    raw["specimens"]["pillow"]["world"]["shape"] = "cube"
    with pytest.raises(ConfigError, match=r"specimens\.pillow\.world\.shape: 'cube' is not one of"):
        load_config(raw)
    raw["specimens"]["pillow"]["world"]["shape"] = "pillow"
    raw["tissue_experiments"]["poke_01"]["depths_m"] = [4.0]
    with pytest.raises(ConfigError, match=r"tissue_experiments\.poke_01\.depths_m\.0"):
        load_config(raw)


def test_multiplier_update_under_relaxes_when_newton_fails(coarse_world, monkeypatch):
    """An augmented Lagrangian update under which Newton does not converge (the contact set
    chattering at the disc's rim: a 3,000-element world, seed 830, poke_06 at 4 mm, crashed the
    capture) is retried under-relaxed from the same state; when none converges, the error names
    the poke and the depth."""
    import dataclasses
    import rig.virtual.tissue as rt
    states, _, _ = poke_at(coarse_world, [0.0, 0.0], [0.004])
    scene, tol = coarse_world[3], coarse_world[5]
    orig, seen = scene.solve, []

    def flaky(x0, tol, label="", fail=1):
        seen.append(scene.probe.lam.copy())
        y, info = orig(x0, tol, label=label)
        return (y, dataclasses.replace(info, converged=False)) if len(seen) <= fail else (y, info)
    monkeypatch.setattr(scene, "solve", flaky)
    lam0 = scene.probe.lam.copy()
    y, info = rt._multiplier_update(scene, states[-1], tol, "test depth 4.0 mm")
    assert info.converged and len(seen) == 2
    np.testing.assert_allclose(seen[1], lam0 + 0.5 * (seen[0] - lam0))
    monkeypatch.setattr(scene, "solve", lambda x0, tol, label="": flaky(x0, tol, label, fail=10))
    scene.probe.lam = lam0
    with pytest.raises(rt.WorldError, match="test depth 4.0 mm: multiplier update did not converge, under-relaxed"):
        rt._multiplier_update(scene, states[-1], tol, "test depth 4.0 mm")
