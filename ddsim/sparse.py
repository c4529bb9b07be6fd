"""Sparse LU of a sequence of matrices on one sparsity pattern (Newton's tangents on one reduction).

The pattern is analysed once (fill-reducing ordering and symbolic factorization) and each matrix
then costs a numeric factorization only. Backend: MKL PARDISO, sequential (so reruns are
bit-identical), loaded from the `mkl` wheel's libmkl_rt where it is installed (x86-64); elsewhere,
or with DDSIM_SPARSE=superlu, SuperLU with the first matrix's MMD ordering kept. On the pillow's
tangent (1,241 unknowns, timed alone) a numeric factorization takes 2.1-2.5 ms with PARDISO
against 4.4 ms with SuperLU on the kept ordering (5.7 ms with its own); the analysis ~3 ms.
docs/tissue.md has the solve's figures.

The analysed pattern is made structurally symmetric with its diagonal (PARDISO's type 1 reads it
so); a matrix whose entries lie in it is factored there, missing entries as zeros. Pivots are
taken on the diagonal (stiffnesses and their tangents): PARDISO perturbs a tiny pivot (and
refines the solution) and reports how many it perturbed in `Factor.perturbed`; a caller that
needs an exact solve of a nearly singular matrix checks it, or the solution's finiteness, and
falls back to a pivoting LU (scipy.sparse.linalg.splu).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

_MKL = None


def _mkl():
    """libmkl_rt with its threading layer set to sequential, or None (then SuperLU)."""
    global _MKL
    if _MKL is None:
        _MKL = False
        if os.environ.get("DDSIM_SPARSE", "pardiso").lower() != "superlu":
            names = [os.path.join(sys.prefix, "lib", "libmkl_rt.so.3"), os.path.join(sys.prefix, "lib", "libmkl_rt.so.2"),
                     ctypes.util.find_library("mkl_rt")]
            for name in names:
                if not name or (os.path.isabs(name) and not os.path.exists(name)):
                    continue
                try:
                    lib = ctypes.CDLL(name)
                except OSError:
                    continue
                lib.MKL_Set_Threading_Layer.argtypes = [ctypes.c_int]
                lib.MKL_Set_Threading_Layer(1)          # MKL_THREADING_SEQUENTIAL
                lib.pardiso.restype = None
                _MKL = lib
                break
    return _MKL or None


def backend():
    return "pardiso" if _mkl() is not None else "superlu"


def _int(v):
    return ctypes.byref(ctypes.c_int32(v))


def _ptr(a):
    return a.ctypes.data_as(ctypes.c_void_p)


def _release(lib, pt, n, ia, ja, slots):
    err = ctypes.c_int32(0)
    iparm = np.zeros(64, np.int32)
    iparm[0], iparm[34] = 1, 1
    a, b, x = np.zeros(len(ja)), np.zeros(n), np.zeros(n)
    lib.pardiso(_ptr(pt), _int(slots), _int(1), _int(1), _int(-1), _int(n), _ptr(a), _ptr(ia), _ptr(ja),
                None, _int(1), _ptr(iparm), _int(0), _ptr(b), _ptr(x), ctypes.byref(err))


def _csr(A):
    A = sp.csr_matrix(A, dtype=float)
    if not A.has_sorted_indices:
        A = A.copy()
        A.sort_indices()
    return A


def _keys(indptr, indices, n):
    """Row-major positions row * n + col of a sorted CSR pattern's entries (increasing)."""
    return np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr)) * n + indices


def _symmetric_structure(A):
    """A (sorted CSR) on the union of its pattern, its transpose's and the diagonal, the added
    entries explicit zeros: PARDISO's structurally symmetric type reads the pattern as symmetric,
    and a sparse product drops an entry that sums to exactly zero on one side only (a regular
    mesh's stiffness has exact zeros where the strain-dependent part of a tangent has none)."""
    ones = sp.csr_matrix((np.ones(A.nnz), A.indices, A.indptr), shape=A.shape)
    S = (ones + ones.T + sp.identity(A.shape[0], format="csr")).tocsr()
    S.sort_indices()
    if S.nnz == A.nnz:
        return A
    data = np.zeros(S.nnz)
    n = A.shape[0]
    data[np.searchsorted(_keys(S.indptr, S.indices, n), _keys(A.indptr, A.indices, n))] = A.data
    return sp.csr_matrix((data, S.indices, S.indptr), shape=A.shape)


class Factor:
    """The numeric factorization of one matrix: solve(b) for b (n,) or (n, k); trans="T" solves
    with the transpose. A Pattern slot holds one factorization, so refactoring the slot makes
    this one stale (solving with it then raises)."""

    def __init__(self, pattern, slot, generation, perturbed, lu=None, order=None):
        self._pattern, self._slot, self._gen, self.perturbed = pattern, slot, generation, perturbed
        self._lu, self._order = lu, order

    def solve(self, b, trans="N"):
        p = self._pattern
        if p._gen[self._slot] != self._gen:
            raise RuntimeError("sparse.Factor: its pattern slot was refactored since")
        b = np.asarray(b, float)
        if self._lu is not None:                     # SuperLU, on the kept ordering's permutation
            o = self._order
            if o is None:
                return self._lu.solve(b, trans=trans)
            x = np.empty_like(b)
            x[o] = self._lu.solve(np.ascontiguousarray(b[o]), trans=trans)
            return x
        return p._solve(self._slot, b, trans)

    __call__ = solve


class Pattern:
    """One analysis of A's sparsity pattern, `slots` factorizations on it at a time."""

    def __init__(self, A, slots=2, symmetric=False):
        """`symmetric`: A's pattern is known to be symmetric with its diagonal (bc.Reduction.structure)."""
        A = _csr(A) if symmetric else _symmetric_structure(_csr(A))
        self.n = A.shape[0]
        self.indptr, self.indices = A.indptr.copy(), A.indices.copy()
        self.slots = slots
        self._gen = [0] * slots
        self._data = [None] * slots
        self._lib = _mkl()
        if self._lib is None:           # SuperLU orders at the first factorization (a pattern of
            self._order = None          # ones, as from bc.Reduction.structure, is singular)
            return
        self._ia, self._ja = self.indptr.astype(np.int32), self.indices.astype(np.int32)
        self._pt = np.zeros(64, np.int64)
        self._iparm = np.zeros(64, np.int32)
        ip = self._iparm
        ip[0] = 1           # iparm given
        ip[1] = 0           # minimum degree: on the pillow, box and face tangents faster than METIS
                            # (face: analysis 13.0 / 17.8 ms, factorization 11.5 / 16.3 ms, the same fill)
        ip[9] = 13          # pivot perturbation 1e-13
        ip[34] = 1          # zero-based indices
        self._call(11, 1, A.data)
        weakref.finalize(self, _release, self._lib, self._pt, self.n, self._ia, self._ja, slots)

    def _call(self, phase, slot, a, b=None, x=None, nrhs=1):
        err = ctypes.c_int32(0)
        # full-size b and x in every phase: PARDISO may touch them outside the solve phase
        b = np.zeros(self.n) if b is None else b
        x = np.zeros(self.n) if x is None else x
        self._lib.pardiso(_ptr(self._pt), _int(self.slots), _int(slot), _int(1), _int(phase), _int(self.n), _ptr(a),
                          _ptr(self._ia), _ptr(self._ja), None, _int(nrhs), _ptr(self._iparm), _int(0), _ptr(b),
                          _ptr(x), ctypes.byref(err))
        if err.value != 0:
            raise RuntimeError(f"PARDISO phase {phase} failed with error {err.value}")

    def _data_on_pattern(self, A):
        """A's values on the analysed pattern (A sorted CSR), or None when A has an entry outside it."""
        if A.shape[0] == self.n and np.array_equal(A.indptr, self.indptr) and np.array_equal(A.indices, self.indices):
            return A.data
        if A.shape[0] != self.n:
            return None
        last = getattr(self, "_last_embedding", None)        # Newton's tangents drop the same entries
        if last is not None and np.array_equal(A.indptr, last[0]) and np.array_equal(A.indices, last[1]):
            pos = last[2]
        else:
            if getattr(self, "_pattern_keys", None) is None:
                self._pattern_keys = _keys(self.indptr, self.indices, self.n)
            K, k = self._pattern_keys, _keys(A.indptr, A.indices, self.n)
            pos = np.minimum(np.searchsorted(K, k), len(K) - 1)
            if np.any(K[pos] != k):
                return None
            self._last_embedding = (A.indptr.copy(), A.indices.copy(), pos)
        data = np.zeros(len(self.indices))
        data[pos] = A.data
        return data

    def factor(self, A, slot=0):
        """The factorization of A: on the analysed pattern when A's entries lie in it (an entry that
        summed to zero and was dropped is an explicit zero), else a one-off Pattern's."""
        A = _csr(A)
        values = self._data_on_pattern(A)
        if values is None:
            return Pattern(A, 1).factor(A)
        A = sp.csr_matrix((values, self.indices, self.indptr), shape=(self.n, self.n))
        self._gen[slot] += 1
        if self._lib is None:
            if self._order is None:     # MMD on the first matrix; later ones are factored in its order
                lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                               options={"SymmetricMode": True})
                self._order = o = np.argsort(lu.perm_c)
                # the permuted matrix's CSC data as a gather of A.data (the pattern is fixed)
                idx = sp.csr_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr), shape=A.shape)
                Ap = idx[o][:, o].tocsc()
                self._perm = (Ap.data.astype(np.int64) - 1, Ap.indices, Ap.indptr)
                return Factor(self, slot, self._gen[slot], 0, lu, None)
            gather, indices, indptr = self._perm
            Ap = sp.csc_matrix((A.data[gather], indices, indptr), shape=A.shape)
            lu = spla.splu(Ap, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
            return Factor(self, slot, self._gen[slot], 0, lu, self._order)
        data = np.ascontiguousarray(A.data)
        if not np.all(np.isfinite(data)):
            raise RuntimeError("sparse.Pattern.factor: the matrix has non-finite entries")
        self._data[slot] = data
        self._call(22, slot + 1, data)
        return Factor(self, slot, self._gen[slot], int(self._iparm[13]))

    def _solve(self, slot, b, trans):
        data = self._data[slot]
        nrhs = 1 if b.ndim == 1 else b.shape[1]
        bf = np.asfortranarray(b)
        x = np.zeros_like(bf, order="F")
        self._iparm[11] = 2 if trans == "T" else 0
        try:
            self._call(33, slot + 1, data, bf, x, nrhs)
        finally:
            self._iparm[11] = 0
        return np.ascontiguousarray(x)
