"""Cloth statics: a cloth model plus gravity, clips, cord forces and table contact, solved by Newton.

Clips come in two kinds. A clip without cords is a Dirichlet condition: its
vertices follow the measured clip pose. A clip pulled by cords is a rigid body
whose rotation is the measured one and whose translation is an unknown, loaded
by the measured cord forces and its weight (Miguel et al. 2012: simulate with the
measured forces, compare positions).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ddsim.solve import SolveError, factorize, newton

CONTACT_DEPTH = 2e-6   # m: penetration of a vertex resting on a support under its own weight


@dataclass
class ClipBC:
    vertices: np.ndarray            # (n,) fitting-mesh vertex ids
    driven: bool                    # True: unknown translation, loaded by forces
    mass: float = 0.0


@dataclass
class FrameBC:
    """Boundary conditions of one frame, per clip: pose (4x4) and applied force (3,)."""
    poses: list
    forces: list
    gravity: np.ndarray


@dataclass
class SupportPlane:
    point: np.ndarray
    normal: np.ndarray
    edge_point: np.ndarray | None = None
    edge_normal: np.ndarray | None = None


@dataclass
class Scene:
    model: object                   # ClothModel
    rest_xyz: np.ndarray            # (V, 3) rest placement of the fitting mesh
    mass: np.ndarray                # (V,) lumped vertex masses (kg)
    clips: list                     # ClipBC
    supports: list = field(default_factory=list)

    def __post_init__(self):
        V = len(self.rest_xyz)
        clamped = np.zeros(V, bool)
        self.owner = -np.ones(V, int)
        for k, c in enumerate(self.clips):
            if np.any(clamped[c.vertices]):
                raise ValueError("a vertex is clamped by two clips")
            clamped[c.vertices] = True
            self.owner[c.vertices] = k
        self.free = np.flatnonzero(~clamped)
        self.driven = [k for k, c in enumerate(self.clips) if c.driven]
        nf, nd = len(self.free), len(self.driven)
        self.n_dof = 3 * nf + 3 * nd
        rows, cols = [], []
        rows.append((3 * self.free[:, None] + np.arange(3)).ravel())
        cols.append(np.arange(3 * nf))
        for j, k in enumerate(self.driven):
            v = self.clips[k].vertices
            rows.append((3 * v[:, None] + np.arange(3)).ravel())
            cols.append(np.tile(3 * nf + 3 * j + np.arange(3), len(v)))
        r, c = np.concatenate(rows), np.concatenate(cols)
        self.B = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(3 * V, self.n_dof))
        self.Bt = self.B.T.tocsr()
        self.kc = np.maximum(self.mass * 9.81, 1e-9) / CONTACT_DEPTH

    # --- coordinates -------------------------------------------------------------------------
    def offsets(self, bc: FrameBC) -> np.ndarray:
        """x = offsets + B y: clamped vertices at their pose (driven clips: rotation only)."""
        c = np.zeros_like(self.rest_xyz)
        for k, clip in enumerate(self.clips):
            T = np.asarray(bc.poses[k])
            X = self.rest_xyz[clip.vertices]
            c[clip.vertices] = X @ T[:3, :3].T + (0.0 if clip.driven else T[:3, 3])
        return c

    def to_y(self, x: np.ndarray, bc: FrameBC) -> np.ndarray:
        y = [x[self.free].ravel()]
        c = self.offsets(bc)
        for k in self.driven:
            v = self.clips[k].vertices
            y.append((x[v] - c[v]).mean(0))
        return np.concatenate(y)

    def to_x(self, y: np.ndarray, bc: FrameBC, offsets=None) -> np.ndarray:
        c = self.offsets(bc) if offsets is None else offsets
        return c + (self.B @ y).reshape(-1, 3)

    # --- energy ------------------------------------------------------------------------------
    def external(self, x, bc: FrameBC):
        """Gravity, cord forces (applied to driven clips' translation) and support contact."""
        g = bc.gravity
        E = -float(self.mass @ (x @ g))
        grad = -np.outer(self.mass, g)
        for k, clip in enumerate(self.clips):
            if clip.driven:
                v = clip.vertices
                t = x[v].mean(0)
                f = np.asarray(bc.forces[k]) + clip.mass * g
                E -= float(f @ t)
                grad[v] -= f / len(v)
        Ec, gc, blocks = self.contact(x)
        return E + Ec, grad + gc, blocks

    def contact(self, x):
        """Supports are solids {d < 0, xi < 0} (table top d, edge face xi): a vertex inside is pushed
        out through the nearer face, penalty 1/2 k depth^2. The energy stays continuous across
        the edge, which a plane switched off beyond the edge is not."""
        E, grad = 0.0, np.zeros_like(x)
        blocks = np.zeros((len(x), 3, 3))
        for s in self.supports:
            depth = -((x - s.point) @ s.normal)
            normal = np.broadcast_to(s.normal, x.shape)
            if s.edge_point is not None:
                side = -((x - s.edge_point) @ s.edge_normal)
                use_edge = side < depth
                depth = np.minimum(depth, side)
                normal = np.where(use_edge[:, None], s.edge_normal, normal)
            pen = np.maximum(depth, 0.0)
            E += 0.5 * float(self.kc @ pen ** 2)
            grad -= (self.kc * pen)[:, None] * normal
            blocks += np.where(pen > 0, self.kc, 0.0)[:, None, None] * np.einsum("vi,vj->vij", normal, normal)
        return E, grad, blocks

    def total(self, x, bc, model=None, hessian=True):
        model = model or self.model
        E, g, H = model.energy(x, hessian=hessian)
        Ee, ge, blocks = self.external(x, bc)
        E += Ee
        g = g + ge.ravel()
        if hessian and np.any(blocks):
            V = len(x)
            r = (3 * np.arange(V)[:, None, None] + np.arange(3)[:, None]).repeat(3, 2)
            c = r.transpose(0, 2, 1)
            H = H + sp.csr_matrix((blocks.ravel(), (r.ravel(), c.ravel())), shape=H.shape)
        return E, g, H

    def solve(self, bc: FrameBC, x0: np.ndarray, model=None, tol=1e-9, label=""):
        """Static equilibrium of one frame starting from positions x0."""
        off = self.offsets(bc)

        def fun(y):
            x = self.to_x(y, bc, off)
            E, g, H = self.total(x, bc, model)
            return E, self.Bt @ g, (self.Bt @ H @ self.B).tocsr()

        y, info = newton(fun, self.to_y(x0, bc), tol=tol, max_step=0.02, label=label)
        if not info.converged:
            raise SolveError(f"{label}: Newton did not converge in {info.iterations} iterations "
                             f"(|g| = {info.grad_norm:.3e} N)")
        return self.to_x(y, bc, off), info

    def reduced_hessian(self, x, bc, model=None):
        _, _, H = self.total(x, bc, model)
        return (self.Bt @ H @ self.B).tocsc()

    def sensitivities(self, x, bc, model, columns):
        """dx/dp for internal-force derivatives `columns` (3V, m): dx = -B H_y^-1 B^T columns."""
        lu = factorize(self.reduced_hessian(x, bc, model))
        dy = -lu.solve(np.asarray(self.Bt @ columns))
        return (self.B @ dy), lu

    def force_columns(self, k):
        """d(-g_y)/dF for driven clip k: unit forces on its translation (n_dof, 3)."""
        j = self.driven.index(k)
        M = np.zeros((self.n_dof, 3))
        M[3 * len(self.free) + 3 * j + np.arange(3), np.arange(3)] = 1.0
        return M
