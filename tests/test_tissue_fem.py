"""Linear tet FEM and the Neo-Hookean baseline: patch test, FD checks, symmetry, rigid null space,
boundary conditions (exact elimination, disc contact) and the strain-space RBF."""
import numpy as np
import pytest

from ddsim.tissue import bc, fem, neohookean as nh, rbf


@pytest.fixture(scope="module")
def box():
    X, T = fem.box_mesh((0.03, 0.02, 0.025), (3, 3, 3))
    rng = np.random.default_rng(1)
    X = X + rng.normal(0, 5e-4, X.shape) * (np.ptp(X, 0) > 0)   # irregular tets, same box topology
    return fem.tet_mesh(X, T)


def boundary_vertices(mesh):
    faces, _ = fem.boundary_faces(mesh.tets)
    return np.unique(faces)


def test_pattern_and_symmetry(box):
    rng = np.random.default_rng(2)
    E = np.exp(rng.normal(np.log(3e4), 0.5, box.n_elements))
    nu = rng.uniform(0.2, 0.45, box.n_elements)
    K = box.stiffness(E, nu)
    assert K.nnz == box.pattern.nnz
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()
    # same matrix as a dense sum of the element matrices
    Kd = np.zeros(K.shape)
    Ke = box.element_stiffness(E, nu)
    for e in range(box.n_elements):
        Kd[np.ix_(box.dofs[e], box.dofs[e])] += Ke[e]
    assert np.allclose(K.toarray(), Kd, rtol=0, atol=1e-12 * abs(Kd).max())
    # positive semi-definite with the 6 rigid modes as null space, heterogeneous or not
    w = np.linalg.eigvalsh(Kd)
    assert w[:6].max() < 1e-9 * w[-1] and w[6] > 1e-6 * w[-1]
    X = box.X
    c = X.mean(0)
    for k in range(3):
        t = np.zeros_like(X)
        t[:, k] = 1
        assert np.abs(K @ t.ravel()).max() < 1e-9 * abs(Kd).max() * 1e-2
        axis = np.eye(3)[k]
        r = np.cross(axis, X - c)                 # infinitesimal rotation
        assert np.abs(K @ r.ravel()).max() < 1e-9 * abs(Kd).max() * 1e-2


def test_hooke_matches_lame():
    E, nu = 5e4, 0.3
    mu, lam = fem.lame(E, nu)
    D = fem.hooke(E, nu)
    ref = np.zeros((6, 6))
    ref[:3, :3] = lam
    ref[range(3), range(3)] += 2 * mu
    ref[range(3, 6), range(3, 6)] = mu
    assert np.allclose(D, ref)


def test_patch_test_linear_field(box):
    """A linear displacement prescribed on the boundary is reproduced exactly inside."""
    A = np.array([[0.02, -0.01, 0.005], [0.003, -0.015, 0.01], [0.0, 0.007, 0.012]])
    b = np.array([1e-4, -2e-4, 3e-4])
    u_exact = box.X @ A.T + b
    bd = boundary_vertices(box)
    inner = np.setdiff1d(np.arange(box.n_vertices), bd)
    assert len(inner) > 0
    rows = bc._fixed(bd, u_exact[bd])
    red = bc.reduction(box.n_vertices, rows)
    K = box.stiffness(3e4, 0.4)
    Ar, rhs = red.reduce(K)
    u = (red.u_g + red.Rf @ np.linalg.solve(Ar.toarray(), rhs)).reshape(-1, 3)
    assert np.abs(u - u_exact).max() < 1e-12
    eps = box.strain(u)
    S = 0.5 * (A + A.T)
    assert np.allclose(eps, [S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]], atol=1e-12)


def test_stiffness_is_energy_hessian(box):
    rng = np.random.default_rng(3)
    E = np.exp(rng.normal(np.log(3e4), 0.3, box.n_elements))
    nu = rng.uniform(0.1, 0.45, box.n_elements)
    K = box.stiffness(E, nu)
    u = rng.normal(0, 1e-4, box.X.shape)
    assert np.isclose(fem.linear_energy(box, E, nu, u), 0.5 * u.ravel() @ (K @ u.ravel()), rtol=1e-12)
    h = 1e-7
    g = K @ u.ravel()
    for i in rng.choice(u.size, 8, replace=False):
        d = np.zeros(u.size)
        d[i] = h
        fd = (fem.linear_energy(box, E, nu, u.ravel() + d) - fem.linear_energy(box, E, nu, u.ravel() - d)) / (2 * h)
        assert np.isclose(fd, g[i], rtol=1e-6, atol=1e-9 * np.abs(g).max())


def test_neohookean_fd_and_linear_limit(box):
    rng = np.random.default_rng(4)
    mu, lam = 1.2e4, 4e4
    x = box.X + rng.normal(0, 3e-4, box.X.shape)
    E0, g, H = nh.energy_grad_hess(box, mu, lam, x.ravel())
    assert np.isclose(E0, nh.energy(box, mu, lam, x.ravel()))
    h = 1e-8
    for i in rng.choice(x.size, 6, replace=False):
        d = np.zeros(x.size)
        d[i] = h
        fd = (nh.energy(box, mu, lam, x.ravel() + d) - nh.energy(box, mu, lam, x.ravel() - d)) / (2 * h)
        assert np.isclose(fd, g[i], rtol=1e-5, atol=1e-7 * np.abs(g).max())
        gp = nh.energy_grad_hess(box, mu, lam, x.ravel() + d, hessian=False)[1]
        gm = nh.energy_grad_hess(box, mu, lam, x.ravel() - d, hessian=False)[1]
        assert np.allclose((gp - gm) / (2 * h), H[:, i].toarray().ravel(), rtol=1e-4, atol=1e-6 * abs(H).max())
    # at rest the Neo-Hookean Hessian is the linear stiffness with the same Lame parameters
    E = mu * (3 * lam + 2 * mu) / (lam + mu)
    nu = lam / (2 * (lam + mu))
    _, g0, H0 = nh.energy_grad_hess(box, mu, lam, box.X.ravel())
    assert np.abs(g0).max() < 1e-9
    K = box.stiffness(E, nu)
    assert abs(H0 - K).max() < 1e-9 * abs(K).max()
    gmu, glam = nh.parameter_gradients(box, x.ravel())
    assert np.allclose(mu * gmu + lam * glam, g)


def test_reduction_is_exact_and_orthonormal():
    X, T = fem.box_mesh((0.02, 0.02, 0.01), (2, 2, 1))
    rng = np.random.default_rng(5)
    n = rng.normal(size=3)
    n /= np.linalg.norm(n)
    rows = bc.Rows(np.array([0, 0, 3]), np.array([n, [0, 0, 1.0], [1.0, 0, 0]]), np.array([1e-3, -2e-3, 5e-4]))
    red = bc.reduction(len(X), rows)
    Rf = red.Rf.toarray()
    assert np.allclose(Rf.T @ Rf, np.eye(Rf.shape[1]))
    assert Rf.shape[1] == 3 * len(X) - 3
    for y in rng.normal(size=(3, Rf.shape[1])):
        u = (red.u_g + Rf @ y).reshape(-1, 3)
        assert np.allclose([u[0] @ n, u[0, 2], u[3, 0]], [1e-3, -2e-3, 5e-4])


def _reduction_rowwise(V, rows):
    """The reference: each row in turn, Gram-Schmidt against its vertex's earlier rows."""
    D, g, count = np.zeros((V, 3, 3)), np.zeros((V, 3)), np.zeros(V, np.int64)
    for v, d, val in zip(rows.vertices, rows.directions, rows.values):
        k = count[v]
        if k >= 3:
            continue
        proj = D[v, :k] @ d
        r = d - D[v, :k].T @ proj
        if np.linalg.norm(r) < 1e-6:
            continue
        D[v, k] = r / np.linalg.norm(r)
        g[v, k] = (val - proj @ g[v, :k]) / np.linalg.norm(r)
        count[v] = k + 1
    return np.einsum("vk,vki->vi", g, D).reshape(-1), count


def test_reduction_vectorized_matches_row_by_row():
    """Many rows per vertex, in any order, some dependent (repeated, or a fourth): the vectorized
    elimination gives the row-by-row one's prescribed part and the same free space."""
    rng = np.random.default_rng(11)
    V, m = 30, 120
    v = rng.integers(0, 12, m)
    d = rng.normal(size=(m, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    d[7], v[7] = d[3], v[3]                               # the same row twice
    d[9], v[9] = (d[3] + d[4]) / np.linalg.norm(d[3] + d[4]), v[3]
    rows = bc.Rows(v, d, rng.normal(0, 1e-3, m))
    red = bc.reduction(V, rows)
    u_g, count = _reduction_rowwise(V, rows)
    assert np.allclose(red.u_g, u_g, atol=1e-15)
    assert np.array_equal(red.constrained, count > 0)
    assert red.Rf.shape[1] == 3 * V - count.sum()
    Rf = red.Rf.toarray()
    assert np.allclose(Rf.T @ Rf, np.eye(Rf.shape[1]))
    # every row, kept or dropped as dependent, is orthogonal to its vertex's free directions
    assert np.abs(np.einsum("mi,mif->mf", d, Rf.reshape(V, 3, -1)[v])).max() < 1e-12


def test_disc_contact_pillow_like():
    """A rigid disc pressed into a block on a sliding plate: contact reactions push (unilateral),
    the force grows linearly with depth, and the stiffer block needs proportionally more force."""
    X, T = fem.box_mesh((0.06, 0.06, 0.03), (6, 6, 3))
    mesh = fem.tet_mesh(X, T)
    faces, _ = fem.boundary_faces(mesh.tets)
    normals = fem.vertex_normals(X, faces)
    boundary = np.zeros(len(X), bool)
    boundary[np.unique(faces)] = True
    from ddsim.io.bundle import Support
    base = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="sliding")], 1e-6)
    base = base + bc._fixed([0])                         # pin the plate's rigid in-plane motion
    base = base + bc.Rows(np.array([6]), np.array([[0, 1.0, 0]]), np.zeros(1))
    forces = []
    for E, depth in ((2e4, 2e-3), (2e4, 4e-3), (4e4, 2e-3)):
        disc = bc.Disc(np.array([0.03, 0.03, 0.03 - depth]), np.array([0, 0, -1.0]), 0.012)
        cand = disc.candidates(X, normals, boundary)
        sol = bc.solve_linear(mesh.stiffness(E, 0.3), X, base, [disc], [cand])
        f = (mesh.stiffness(E, 0.3) @ sol.u.ravel()).reshape(-1, 3)
        assert np.all(f[sol.active[0]] @ disc.axis >= -1e-9)
        x = X + sol.u
        assert np.all(disc.gap(x[cand]) <= 1e-9)           # nothing crosses the disc
        forces.append(sol.force[0])
    assert forces[0] > 0
    assert np.isclose(forces[1], 2 * forces[0], rtol=1e-6)
    assert np.isclose(forces[2], 2 * forces[0], rtol=1e-6)


@pytest.mark.parametrize("polynomial", rbf.POLYNOMIALS)
def test_rbf_exact_at_samples_and_clipped(polynomial):
    rng = np.random.default_rng(6)
    n_el, M = 7, 9
    eps = rng.normal(0, 0.05, (M, n_el, 6))
    vals = rng.normal(0, 1, (M, n_el, 2))
    model = rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial=polynomial)
    assert np.allclose(rbf.evaluate(model, eps[3]), vals[3], atol=1e-9)
    for i in range(M):
        assert np.allclose(rbf.evaluate(model, eps[i]), vals[i], atol=1e-9)
    far = rbf.evaluate(model, eps[0] * 50)
    assert np.all(far <= vals.max(0) + 1e-12) and np.all(far >= vals.min(0) - 1e-12)
    # samples closer than the merge radius are averaged, the rest stay exact
    eps2 = np.concatenate([eps, eps[:1] + 1e-6])
    vals2 = np.concatenate([vals, vals[:1] + 0.2])
    m2 = rbf.fit_rbf(eps2, vals2, merge_radius=1e-4, polynomial=polynomial)
    assert np.allclose(rbf.evaluate(m2, eps[0]), vals[0] + 0.1, atol=1e-3)
    assert np.allclose(rbf.evaluate(m2, eps[5]), vals[5], atol=1e-9)
    # one sample only: the constant
    one = rbf.fit_rbf(eps[:1], vals[:1], merge_radius=0.0, polynomial=polynomial)
    assert np.allclose(rbf.evaluate(one, eps[4]), vals[0], atol=1e-12)


def test_rbf_constant_term_interpolates_between_two_samples_without_the_V():
    """With the constant (phi = r's standard form) two samples are joined linearly and held flat
    beyond them; the notes' bare M x M system instead rises (slope (p1 + p2)/d) below the smaller
    strain, up to the clip: the secant stress E(eps) eps of such a law folds there."""
    e1, e2, p1, p2 = 0.01, 0.03, 1.0, 1.2
    eps = np.zeros((2, 1, 6))
    eps[:, 0, 0] = [e1, e2]
    vals = np.array([[[p1, 0.0]], [[p2, 0.0]]])
    line = np.zeros((5, 6))
    line[:, 0] = [0.0, 0.005, 0.02, 0.04, 0.06]
    at = lambda m: np.array([rbf.evaluate(m, x[None])[0, 0] for x in line])      # noqa: E731
    const = at(rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial="constant"))
    assert np.allclose(const, [p1, p1, 0.5 * (p1 + p2), p2, p2], atol=1e-12)
    bare = at(rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial="none"))
    assert bare[1] > p1 + 0.05 and bare[0] == pytest.approx(p2)          # the V, clipped at the range
    with pytest.raises(ValueError, match="polynomial"):
        rbf.fit_rbf(eps, vals, polynomial="linear")


def test_preconditioned_gmres_meets_its_tolerance_in_the_steps_units():
    """nonlinear._gmres: the step with ||A0^-1 (r + T dy)|| <= rtol ||A0^-1 r||, exact at n
    iterations, and None when max_iter cannot reach rtol."""
    from ddsim.tissue import nonlinear as nl
    rng = np.random.default_rng(3)
    n = 40
    T = np.eye(n) * 4 + rng.normal(0, 0.4, (n, n))                  # not symmetric
    A0 = T + np.diag(rng.uniform(-1.5, 1.5, n))                     # a rough preconditioner
    solve = lambda v: np.linalg.solve(A0, v)
    r = rng.normal(size=n)
    for rtol in (0.3, 0.1, 1e-3):
        dy, it = nl._gmres(lambda v: T @ v, solve, r, rtol, n)
        assert 1 <= it <= n
        assert np.linalg.norm(solve(r + T @ dy)) <= rtol * np.linalg.norm(solve(r)) * (1 + 1e-9)
    dy, it = nl._gmres(lambda v: T @ v, solve, r, 1e-12, n)
    assert np.allclose(dy, -np.linalg.solve(T, r), rtol=1e-8, atol=1e-10)
    assert nl._gmres(lambda v: T @ v, solve, r, 1e-12, 2) == (None, 2)


@pytest.mark.parametrize("polynomial", rbf.POLYNOMIALS)
def test_data_driven_tangent_matches_finite_differences(box, polynomial):
    """The Newton tangent of K(p(eps(u))) u includes the RBF's strain derivatives exactly."""
    from ddsim.tissue import nonlinear as nl
    rng = np.random.default_rng(7)
    n = box.n_elements
    eps = rng.normal(0, 0.02, (5, n, 6))
    vals = np.stack([rng.normal(np.log(3e4), 0.3, (5, n)), rng.normal(0.5, 0.3, (5, n))], axis=-1)
    model = rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial=polynomial)
    model.lo[:], model.hi[:] = -np.inf, np.inf          # no clip: the map is smooth away from the samples
    u = rng.normal(0, 3e-4, 3 * box.n_vertices)
    st = nl.DataDrivenState(box, model, u)
    assert np.allclose(st.f, box.stiffness(st.E, st.nu) @ u)
    w = rng.normal(0, 1e-4, u.size)
    h = 1e-6
    fd = (nl.DataDrivenState(box, model, u + h * w).f - nl.DataDrivenState(box, model, u - h * w).f) / (2 * h)
    assert np.abs(st.tangent_apply(w) - fd).max() < 1e-6 * np.abs(fd).max()
    assert np.allclose(st.tangent_matrix() @ w, st.tangent_apply(w), rtol=1e-12, atol=1e-12 * np.abs(fd).max())
    # the gradient of the interpolant itself, and zero where the value is clipped
    p, g = rbf.evaluate_gradient(model, eps[0] + 0.01)
    d = rng.normal(size=(n, 6))
    fdp = (rbf.evaluate(model, eps[0] + 0.01 + h * d) - rbf.evaluate(model, eps[0] + 0.01 - h * d)) / (2 * h)
    assert np.allclose(np.einsum("nkj,nj->nk", g, d), fdp, rtol=1e-5, atol=1e-6)
    clipped = rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial=polynomial)
    _, g2 = rbf.evaluate_gradient(clipped, eps[0] * 40)
    p2 = rbf.evaluate(clipped, eps[0] * 40)
    at_bound = (p2 == clipped.lo) | (p2 == clipped.hi)
    assert at_bound.any() and np.all(g2[at_bound] == 0)


@pytest.mark.parametrize("polynomial", rbf.POLYNOMIALS)
def test_rbf_with_selected_samples_exact_and_its_gradient(polynomial):
    """Elements keeping 0 (the fallback), 1 or several of the samples: exact at the kept ones, the
    fallback constant where none is kept, and the gradient that of the value (finite differences)."""
    rng = np.random.default_rng(12)
    M, n = 6, 30
    eps = rng.normal(0, 0.02, (M, n, 6))
    vals = rng.normal(0, 1, (M, n, 2))
    keep = rng.random((M, n)) < 0.5
    keep[:, 0] = False
    keep[:, 1] = [True] + [False] * (M - 1)
    model = rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial=polynomial, keep=keep, fallback=[3.0, -1.0])
    for i in range(M):
        assert np.allclose(rbf.evaluate(model, eps[i])[keep[i]], vals[i][keep[i]], atol=1e-9)
    x = eps[0] * 0.7 + 0.003
    assert np.allclose(rbf.evaluate(model, x)[0], [3.0, -1.0]) and np.allclose(rbf.evaluate(model, x)[1], vals[0, 1])
    assert np.all(rbf.evaluate_gradient(model, x)[1][:2] == 0)         # one value: a constant
    model.lo[:], model.hi[:] = -np.inf, np.inf
    p, g = rbf.evaluate_gradient(model, x)
    assert np.allclose(p, rbf.evaluate(model, x))
    d, h = rng.normal(size=(n, 6)), 1e-6
    fd = (rbf.evaluate(model, x + h * d) - rbf.evaluate(model, x - h * d)) / (2 * h)
    assert np.allclose(np.einsum("nkj,nj->nk", g, d), fd, rtol=1e-5, atol=1e-6)


def test_contact_plate_holds_the_base_and_sliding_pins_it():
    from ddsim.io.bundle import Support
    X, T = fem.box_mesh((0.04, 0.04, 0.02), (4, 4, 2))
    base = np.nonzero(np.abs(X[:, 2]) < 1e-9)[0]
    contact = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="contact")], 1e-6)
    assert set(contact.vertices) == set(base) and len(contact.vertices) == 3 * len(base)
    sliding = bc.support_rows(X, [Support("plane", np.zeros(3), np.array([0, 0, 1.0]), mode="sliding")], 1e-6)
    assert len(sliding.vertices) == len(base) + 3                 # normal rows + the in-plane pins
    red = bc.reduction(len(X), sliding)
    K = fem.tet_mesh(X, T).stiffness(3e4, 0.3)
    A, _ = red.reduce(K)
    w = np.linalg.eigvalsh(A.toarray())
    assert w[0] > 1e-8 * w[-1]                                    # no rigid mode left


def test_rbf_constant_form_and_blend_interpolate_the_same_samples():
    rng = np.random.default_rng(8)
    eps = rng.normal(0, 0.05, (5, 4, 6))
    vals = rng.normal(0, 1, (5, 4, 2))
    bare = rbf.fit_rbf(eps, vals, merge_radius=0.0)
    const = rbf.constant_form(bare)
    ref = rbf.fit_rbf(eps, vals, merge_radius=0.0, polynomial="constant")
    assert np.allclose(const.weights, ref.weights) and np.allclose(const.const, ref.const)
    assert rbf.constant_form(bare) is const and rbf.constant_form(ref) is ref      # built once, kept
    for t in (0.0, 0.4, 1.0):
        m = rbf.blend(const, bare, t)
        assert np.allclose(rbf.evaluate(m, eps[2]), vals[2], atol=1e-9)
    x = eps[0] * 3
    assert np.allclose(rbf.evaluate(rbf.blend(const, bare, 1.0), x), rbf.evaluate(bare, x))
    assert np.allclose(rbf.evaluate(rbf.blend(const, bare, 0.0), x), rbf.evaluate(const, x))


def test_data_driven_continuation_converges_where_newton_stalls():
    """bench/bench_tissue.py's stiffening box at 882 elements, the examples LM-fitted from a fixed
    reference: the bare interpolant's Newton and load bisection stall on the 3 mm poke at the
    centre (a fold); the continuation from the constant form of the same samples reaches an
    equilibrium of the bare form (a found case: the stall is sensitive to the fits' details)."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
    from bench_tissue import setup
    from ddsim.tissue import linear, models, nonlinear as nl
    body, exps = setup((7, 7, 3))
    n = body.mesh.n_elements
    q_ref = linear.q_of(3e4, 0.4, n)
    fits = models.fit_examples(body, [(e, [fr]) for e in exps for fr in e.frames], q_ref, 1.0, 10.0, progress=False)
    model = models.build_rbf(models.example_strains(body, fits), [r.q for r in fits], n, 2e-3)
    e = exps[0]
    fr = e.frames[0]
    lsol = linear.forward(body, e, fr, *linear.params(q_ref, n))
    plain = nl.solve_data_driven(body, e, fr, model, lsol.active, u0=lsol.u, continuation=())
    assert not plain.extra["converged"]
    sol = nl.solve_data_driven(body, e, fr, model, lsol.active, u0=lsol.u)
    assert sol.extra["converged"] and sol.extra["continuation"]
    assert sol.extra["residual_N"] < 1e-3 * sol.force[0]
    # an equilibrium of the bare form itself: Newton from it stops at once
    again = nl.solve_data_driven(body, e, fr, model, lsol.active, u0=sol.u, continuation=())
    assert again.extra["converged"] and again.iterations <= 3
    assert np.abs(again.u - sol.u).max() <= 1e-3 * np.abs(sol.u).max()
