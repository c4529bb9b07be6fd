"""Strain-space interpolation of per-element material parameters (Bickel et al. 2009, notes ch. 4).

Per element, p(eps) = sum_i w_i phi(||eps - eps_i||) with the biharmonic kernel phi(r) = r
[Carr et al. 01], w from the notes' M x M system Phi w = p(eps_i) (`polynomial="none"`, the
default; the distance matrix of distinct points is nonsingular). phi(r) = r is conditionally
positive definite of order 1, and its standard form carries a constant c with sum_i w_i = 0, the
(M + 1) x (M + 1) system [[Phi, 1], [1^T, 0]] (`polynomial="constant"`). The two differ beyond the
samples: in 1-D with two samples the bare form's slope there is -(p_1 + p_2)/d (a V, up to the
clip at the largest sample), the constant form's 0. The V makes the secant stress E(eps) eps fold
below the smallest sample and the nonlinear solve cycle on a synthetic bench, but its rise towards
the stiffest sample predicted held-out pokes of the stiffening rig pillows better (docs/tissue.md).
Two practical guards, both documented in docs/tissue.md: samples of one element closer than
`merge_radius` in strain are averaged into one (examples that barely strain an element all sit
near eps = 0, and near-duplicate centres make Phi singular), and evaluations are clipped to the
range of the element's sample values (phi = r extrapolates linearly without bound).
`constant_form` and `blend` give the nonlinear solve a path from the constant form (no fold) to
the bare one through interpolants of the same samples (ddsim/tissue/nonlinear.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp


@dataclass
class RBFModel:
    centres: np.ndarray     # (n, M, 6) per element strain samples (padded)
    weights: np.ndarray     # (n, M, k)
    valid: np.ndarray       # (n, M) bool
    lo: np.ndarray          # (n, k) clip range
    hi: np.ndarray          # (n, k)
    const: np.ndarray | None = None     # (n, k) the constant term (None: polynomial "none")
    values: np.ndarray | None = None    # (n, M, k) the (merged) sample values, for `constant_form`

    @property
    def n_samples(self):
        return self.valid.sum(1)


def _merge(eps, vals, radius):
    """Greedy clustering of one element's samples within `radius`: cluster means."""
    M = len(eps)
    if radius <= 0 or M < 2:
        return eps, vals
    d = np.linalg.norm(eps[:, None] - eps[None], axis=-1)
    label = -np.ones(M, np.int64)
    k = 0
    for i in np.argsort(np.linalg.norm(eps, axis=1)):
        if label[i] >= 0:
            continue
        label[(d[i] <= radius) & (label < 0)] = k
        k += 1
    ce = np.array([eps[label == j].mean(0) for j in range(k)])
    cv = np.array([vals[label == j].mean(0) for j in range(k)])
    return ce, cv


POLYNOMIALS = ("constant", "none")


def fit_rbf(eps, values, merge_radius=1e-3, polynomial="none", keep=None, fallback=None):
    """Solve Phi w = p(eps_i) of every element (notes ch. 4): the bare M x M system, or with
    `polynomial="constant"` the constant term of phi(r) = r ([[Phi, 1], [1^T, 0]] [w; c] = [p; 0]).

    eps: (M, n, 6) strain of each element in each example; values: (M, n, k) fitted parameters;
    keep: (M, n) bool, the samples to use (default all); an element left without one takes the
    single sample (0, `fallback` (k,)), i.e. that constant."""
    if polynomial not in POLYNOMIALS:
        raise ValueError(f"rbf polynomial {polynomial!r}: expected one of {', '.join(POLYNOMIALS)}")
    eps = np.asarray(eps, float)
    values = np.asarray(values, float)
    M, n, _ = eps.shape
    k = values.shape[-1]
    keep = np.ones((M, n), bool) if keep is None else np.asarray(keep, bool)
    if fallback is None and not keep.any(axis=0).all():
        raise ValueError("fit_rbf: an element has no sample to keep and no fallback value")
    C = np.zeros((n, M, 6))
    P = np.zeros((n, M, k))
    valid = np.zeros((n, M), bool)
    for e in range(n):
        ke = keep[:, e]
        if ke.any():
            ce, cv = _merge(eps[ke, e], values[ke, e], merge_radius)
        else:
            ce, cv = np.zeros((1, 6)), np.asarray(fallback, float).reshape(1, k)
        m = len(ce)
        C[e, :m], P[e, :m], valid[e, :m] = ce, cv, True
    return _solve(C, P, valid, polynomial)


def _solve(C, P, valid, polynomial):
    """The RBFModel of merged, padded samples C (n, M, 6), P (n, M, k) in either form."""
    n, M, k = P.shape
    R = np.linalg.norm(C[:, :, None] - C[:, None], axis=-1)          # phi(r) = r
    both = valid[:, :, None] & valid[:, None, :]
    Phi = np.where(both, R, 0.0) + np.where(~valid, 1.0, 0.0)[:, :, None] * np.eye(M)[None]
    rhs = np.where(valid[..., None], P, 0.0)
    lo = np.min(np.where(valid[..., None], P, np.inf), axis=1)
    hi = np.max(np.where(valid[..., None], P, -np.inf), axis=1)
    if polynomial == "none":
        # one sample: phi(0) = 0 makes the 1 x 1 system singular; the clip range [p, p] gives the constant
        Phi[valid.sum(1) == 1, 0, 0] = 1.0
        return RBFModel(C, np.linalg.solve(Phi, rhs), valid, lo, hi, values=P)
    A = np.zeros((n, M + 1, M + 1))
    A[:, :M, :M] = Phi
    A[:, :M, M] = A[:, M, :M] = valid            # padding rows keep w = 0 out of the constraint
    sol = np.linalg.solve(A, np.concatenate([rhs, np.zeros((n, 1, k))], axis=1))
    return RBFModel(C, sol[:, :M], valid, lo, hi, sol[:, M], values=P)


def constant_form(model: RBFModel):
    """The constant-term interpolant of the same samples (the model itself if it has one; None
    without stored sample values), solved once per model and kept on it."""
    if model.const is not None:
        return model
    if model.values is None:
        return None
    if getattr(model, "_constant_form", None) is None:
        model._constant_form = _solve(model.centres, model.values, model.valid, "constant")
    return model._constant_form


def blend(a: RBFModel, b: RBFModel, t):
    """(1 - t) a + t b of two interpolants of the same samples (same centres): exact at the samples
    for every t, the path of the solver's continuation from one form to the other."""
    ca = a.const if a.const is not None else 0.0
    cb = b.const if b.const is not None else 0.0
    const = (1 - t) * ca + t * cb if (a.const is not None or b.const is not None) else None
    return RBFModel(a.centres, (1 - t) * a.weights + t * b.weights, a.valid, a.lo, a.hi, const, a.values)


def _flat(model: RBFModel):
    """The valid samples of all elements in one list (element index, centre (6,), weights (k,)) and
    the (n x samples) 0/1 matrix that sums per element: with the sample selection most elements
    keep one or two of the padded M, so the padded arrays would be mostly zeros (cached)."""
    fl = getattr(model, "_flat_cache", None)
    if fl is None:
        e, m = np.nonzero(model.valid)
        S = sp.csr_matrix((np.ones(len(e)), (e, np.arange(len(e)))), shape=(len(model.valid), len(e)))
        fl = model._flat_cache = (e, model.centres[e, m], model.weights[e, m], S)
    return fl


def distances(model: RBFModel, eps):
    """(eps - eps_i, ||eps - eps_i||) over the valid samples (`_flat`'s order): what `evaluate` and
    `evaluate_gradient` share."""
    e, C, _, _ = _flat(model)
    d = np.asarray(eps, float)[e] - C
    return d, np.sqrt(np.einsum("mk,mk->m", d, d))


def _values(model, r):
    _, _, W, S = _flat(model)
    p = S @ (r[:, None] * W)
    return p if model.const is None else p + model.const


def evaluate(model: RBFModel, eps, dist=None):
    """p(eps) = sum_i w_i phi(||eps - eps_i||) + c per element (notes ch. 4), clipped to the samples' range; eps (n, 6)."""
    p = _values(model, (dist or distances(model, eps))[1])
    return np.clip(p, model.lo, model.hi)


def evaluate_gradient(model: RBFModel, eps, dist=None):
    """p(eps) (n, k) and dp/deps (n, k, 6): sum_i w_i (eps - eps_i) / ||eps - eps_i|| (zero where
    the value is clipped, and the kink at a centre contributes nothing: a subgradient); `dist`
    the state's `distances` when already known."""
    d, r = dist or distances(model, eps)
    _, _, W, S = _flat(model)
    p = _values(model, r)
    live = r > 1e-14
    inv = np.where(live, 1.0 / np.where(live, r, 1.0), 0.0)
    g = (S @ ((W * inv[:, None])[:, :, None] * d[:, None, :]).reshape(len(r), -1)).reshape(len(p), W.shape[1], 6)
    inside = (p > model.lo) & (p < model.hi)
    return np.clip(p, model.lo, model.hi), g * inside[..., None]
