"""ddsim.sparse: one analysis per pattern, numeric factorizations on it (PARDISO, else SuperLU)."""
import platform

import numpy as np
import pytest
import scipy.sparse as sp

from ddsim import sparse
from ddsim.tissue import bc, fem, nonlinear as nl


@pytest.fixture(params=["pardiso", "superlu"])
def backend(request, monkeypatch):
    if request.param == "superlu":
        monkeypatch.setattr(sparse, "_MKL", False)
    elif sparse.backend() != "pardiso":
        pytest.skip("no libmkl_rt on this machine (the mkl wheel is pinned for x86-64 only)")
    return request.param


def test_pardiso_is_what_the_pinned_stack_runs():
    if platform.machine() == "x86_64":
        assert sparse.backend() == "pardiso", "requirements.txt pins mkl on x86-64, but libmkl_rt did not load"


def tangent_like(seed=0, n_side=5):
    """A reduced stiffness of a small tet block plus a non-symmetric rank-structured part on the
    same pattern (as the data-driven tangent): (A, A2) two matrices on one pattern."""
    rng = np.random.default_rng(seed)
    X, tets = fem.box_mesh((0.05, 0.05, 0.05), (n_side,) * 3)
    mesh = fem.tet_mesh(X, tets)
    n = mesh.n_elements
    E = 1e4 * np.exp(0.3 * rng.normal(size=n))
    vals = mesh.element_stiffness(E, 0.4)
    vals = vals + 0.1 * vals.max() * rng.normal(size=(n, 12, 1)) * rng.normal(size=(n, 1, 12)) * 1e-2
    free = np.nonzero(X[:, 2] > 0)[0]
    dofs = (3 * free[:, None] + np.arange(3)).ravel()
    A = mesh.assemble(vals)[dofs][:, dofs].tocsr()
    A2 = A.copy()
    A2.data = A2.data * (1 + 0.2 * rng.random(A2.nnz))
    return A, A2


def identity_reduction(n):
    red = bc.Reduction(np.zeros(n), sp.identity(n, format="csr"), np.zeros(n, bool))
    red.RfT = red.Rf
    return red


def test_solves_match_a_dense_solve(backend):
    A, A2 = tangent_like()
    assert abs(A - A.T).max() > 1e-6 * abs(A).max()          # a non-symmetric matrix
    rng = np.random.default_rng(1)
    b, B = rng.normal(size=A.shape[0]), rng.normal(size=(A.shape[0], 4))
    P = sparse.Pattern(A)
    f = P.factor(A, 0)
    g = P.factor(A2, 1)                                        # the other slot keeps f valid
    D, D2 = A.toarray(), A2.toarray()
    rel = lambda x, y: np.abs(x - y).max() / np.abs(y).max()
    assert rel(f.solve(b), np.linalg.solve(D, b)) < 1e-10
    assert rel(f.solve(B), np.linalg.solve(D, B)) < 1e-10
    assert rel(f.solve(b, trans="T"), np.linalg.solve(D.T, b)) < 1e-10
    assert rel(g.solve(b), np.linalg.solve(D2, b)) < 1e-10
    assert f.perturbed == 0 and g.perturbed == 0
    print(f"{backend}: {A.shape[0]} unknowns, {A.nnz} nonzeros, relative error vs dense",
          f"{rel(f.solve(b), np.linalg.solve(D, b)):.1e}")
    x1 = P.factor(A2, 0).solve(b)
    x2 = P.factor(A2, 0).solve(b)
    assert np.array_equal(x1, x2)                              # reruns are bit-identical


def test_a_refactored_slot_makes_its_old_factor_stale(backend):
    A, A2 = tangent_like()
    P = sparse.Pattern(A)
    f = P.factor(A, 0)
    P.factor(A2, 0)
    with pytest.raises(RuntimeError, match="refactored"):
        f.solve(np.ones(A.shape[0]))


def test_another_pattern_gets_its_own_analysis(backend):
    A, _ = tangent_like()
    P = sparse.Pattern(A)
    B = A.tolil()
    B[0, 5], B[5, 0] = 1.0, 1.0                                # one more entry
    B = B.tocsr()
    b = np.arange(A.shape[0], dtype=float)
    x = P.factor(B).solve(b)
    assert np.abs(B @ x - b).max() < 1e-8 * np.abs(b).max()


def test_tangent_solve_falls_back_to_pivoting_on_a_zero_pivot(backend):
    """A non-singular matrix whose diagonal order meets a zero pivot: PARDISO perturbs it (and says
    so), SuperLU gives no finite answer; `_tangent_solve` then pivots and solves it exactly."""
    m = 20                                    # 2 x 2 blocks [[0, 1], [1, 1]] chained by weak couplings
    D = np.zeros((2 * m, 2 * m))
    for k in range(m):
        D[2 * k:2 * k + 2, 2 * k:2 * k + 2] = [[0.0, 1.0], [1.0, 1.0]]
        if k:
            D[2 * k, 2 * k - 1] = D[2 * k - 1, 2 * k] = 0.1
    mask = (D != 0) | np.eye(2 * m, dtype=bool)                # the zero diagonal is in the pattern
    rows, cols = np.nonzero(mask)
    A = sp.csr_matrix((D[rows, cols], (rows, cols)), shape=D.shape)
    A.data[A.data == 0] = 0.0
    assert A.nnz == mask.sum()
    r = np.arange(1.0, 2 * m + 1)
    x, solve = nl._tangent_solve(A, r, identity_reduction(2 * m))
    assert np.allclose(A.toarray() @ x, r, atol=1e-12)
    assert np.allclose(A.toarray() @ solve(r), r, atol=1e-12)


def test_a_non_finite_tangent_is_a_failed_solve_not_a_pivot_search(backend):
    """A diverged trial state gives NaN entries: the solve raises (Newton then reports the
    increment as failed) instead of handing NaN to a pivoting LU."""
    A, _ = tangent_like()
    A = A.copy()
    A.data[::9] = np.nan

    with pytest.raises(RuntimeError, match="non-finite"):
        nl._tangent_solve(A, np.ones(A.shape[0]), identity_reduction(A.shape[0]))
    if backend == "pardiso":
        with pytest.raises(RuntimeError, match="non-finite"):
            sparse.Pattern(A).factor(A)


def test_an_entry_dropped_on_one_side_keeps_the_pattern_symmetric(backend):
    """A sparse product drops an entry that sums to exactly zero, and a tangent's non-symmetric
    part can make that happen on one side only (a regular mesh's stiffness has exact zeros). The
    factorization reads the pattern as symmetric, so such a matrix is factored on the analysed
    pattern with the entry as an explicit zero, and a new one-sided pattern gets a symmetric
    analysis (this crashed PARDISO in bench_tissue.py's interactive poke before)."""
    A, _ = tangent_like()
    A = A.tolil()
    i, j = 3, int(A.rows[3][-1])
    A[i, j] = 0.0
    A = A.tocsr()
    A.eliminate_zeros()
    assert A[j, i] != 0 and (A != 0).sum() == A.nnz
    b = np.ones(A.shape[0])
    full, _ = tangent_like()
    for P in (sparse.Pattern(full), sparse.Pattern(A)):
        S = sp.csr_matrix((np.ones(len(P.indices)), P.indices, P.indptr), shape=A.shape)
        assert abs(S - S.T).nnz == 0                            # the analysed pattern is symmetric
        x = P.factor(A).solve(b)
        assert np.abs(A @ x - b).max() < 1e-9 * np.abs(b).max()


def test_the_tangent_solve_factors_on_the_reductions_structure(backend):
    """Newton's tangents are factored on the pattern analysed from the reduction's structure (a
    matrix of ones, singular as it stands), not by the pivoting fallback."""
    A, A2 = tangent_like()
    red = identity_reduction(A.shape[0])
    b = np.ones(A.shape[0])
    for M in (A, A2):
        x, solve = nl._tangent_solve(M, b, red)
        assert isinstance(solve.__self__, sparse.Factor)
        assert np.abs(M @ x - b).max() < 1e-9
    assert red.pattern is not None
