"""Nonlinear stiffness interpolated from control points (Miguel et al. 2012, notes ch. 5).

The stiffness k(s) of one deformation mode is piecewise linear in the strain
magnitude s = |eps| between control points (knots), constant outside them. The
stress is k(|eps|) eps and the energy density its integral,
Psi(eps) = int_0^|eps| k(s) s ds. Psi is linear in the control-point values,
so each model's energy is sum_j c_j E_j(x): fitting needs dE/dc for free.
"""
from __future__ import annotations

import numpy as np


class StiffnessCurve:
    def __init__(self, knots):
        self.knots = np.asarray(sorted(float(k) for k in knots))
        if self.knots.size == 0 or np.any(self.knots < 0):
            raise ValueError("knots must be a non-empty list of non-negative strains")
        # segment edges: [0, k0], [k0, k1], ..., [k_{n-1}, inf)
        self._edges = np.concatenate([[0.0], self.knots, [np.inf]])

    @property
    def n(self) -> int:
        return self.knots.size

    def hat(self, s: np.ndarray):
        """Basis values phi_j(s) and slopes phi_j'(s), each (len(s), n)."""
        s = np.asarray(s, dtype=float)
        n, k = self.n, self.knots
        phi = np.zeros(s.shape + (n,))
        dphi = np.zeros_like(phi)
        if n == 1:
            phi[..., 0] = 1.0
            return phi, dphi
        idx = np.clip(np.searchsorted(k, s, side="right") - 1, 0, n - 2)
        h = k[idx + 1] - k[idx]
        t = np.clip((s - k[idx]) / h, 0.0, 1.0)
        inside = (s > k[0]) & (s < k[-1])
        np.put_along_axis(phi, idx[..., None], (1 - t)[..., None], -1)
        np.put_along_axis(phi, idx[..., None] + 1, t[..., None], -1)
        slope = np.where(inside, 1.0 / h, 0.0)
        np.put_along_axis(dphi, idx[..., None], -slope[..., None], -1)
        np.put_along_axis(dphi, idx[..., None] + 1, slope[..., None], -1)
        return phi, dphi

    def _segment_coeffs(self):
        """phi_j(s) = alpha + beta s on each segment: arrays (n_seg, n) of alpha, beta."""
        n, k = self.n, self.knots
        nseg = n + 1
        al, be = np.zeros((nseg, n)), np.zeros((nseg, n))
        al[0, 0] = 1.0                       # below the first knot: phi_0 = 1
        al[-1, -1] = 1.0                     # above the last knot: phi_{n-1} = 1
        for i in range(n - 1):               # segment i+1 = [k_i, k_{i+1}]
            h = k[i + 1] - k[i]
            al[i + 1, i], be[i + 1, i] = k[i + 1] / h, -1.0 / h
            al[i + 1, i + 1], be[i + 1, i + 1] = -k[i] / h, 1.0 / h
        if n == 1:
            al[:, 0] = 1.0
        return al, be

    def basis(self, eps: np.ndarray):
        """Psi_j(eps), Psi_j'(eps), Psi_j''(eps) for each basis j; each (len(eps), n)."""
        eps = np.asarray(eps, dtype=float)
        s = np.abs(eps)
        al, be = self._segment_coeffs()
        lo, hi = self._edges[:-1], self._edges[1:]
        # int over [lo, min(s, hi)] of (alpha t + beta t^2) dt, summed over segments
        top = np.clip(s[..., None], lo, hi)                  # (..., nseg)
        F = lambda t: al[None] * (t[..., None] ** 2 / 2) + be[None] * (t[..., None] ** 3 / 3)  # noqa: E731
        lo_f = np.where(np.isfinite(lo), lo, 0.0)
        psi = (F(top) - F(np.broadcast_to(lo_f, top.shape))).sum(-2)
        phi, dphi = self.hat(s)
        d1 = phi * eps[..., None]
        d2 = phi + dphi * s[..., None]
        return psi, d1, d2

    def stiffness(self, values, s):
        """k(s) for control-point values `values`."""
        phi, _ = self.hat(np.asarray(s, dtype=float))
        return phi @ np.asarray(values, dtype=float)

    def with_knot(self, knot: float) -> "StiffnessCurve":
        return StiffnessCurve(np.append(self.knots, knot))
