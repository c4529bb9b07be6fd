"""Cloth statics: a cloth model plus gravity, clips, cord forces and table contact, solved by Newton.

Clips come in three kinds. A clip without cords is a Dirichlet condition: its
vertices follow the measured clip pose. A clip pulled by cords is a rigid body
whose rotation is the measured one and whose translation is an unknown, loaded
by the measured cord forces and its weight (Miguel et al. 2012: simulate with the
measured forces, compare positions). The bar clips of a picture frame
(`PictureFrame`) follow a mechanism whose one unknown, the shear angle, is solved
with the cloth, loaded by the cords pulling the frame's free corner.

The reduced coordinates are y = (free vertices, driven-clip translations, frame angle);
x(y) is affine except for the frame's bars, so `B` (= dx/dy) is constant without a
frame and, with one, the Jacobian at the configuration of the last `solve`,
`reduced_hessian`, `sensitivities` or `jacobian` call.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ddsim.solve import SolveError, factorize, newton

CONTACT_DEPTH = 2e-6   # m: penetration of a vertex resting on a support under its own weight
# m: a vertex the moving clips carry onto a support's edge (the grid row of edge_lines) is pushed out
# through the top at any depth while this near the edge face. By the nearer-face rule alone that row,
# sinking a hair under the overhang, was nearer the face and slid 1-2.7 mm down it (docs/cloth.md,
# "Why the drapes miss"); a band for every vertex let Newton iterates leave it.
CORNER_BAND = 2e-3
ON_EDGE = 1e-6         # m: a row this close to the edge, carried rigidly by the clips, is on it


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


def axis_rotation(n: np.ndarray, phi: float) -> np.ndarray:
    """Rotation by phi about the unit axis n (Rodrigues): I + sin phi K + (1 - cos phi) K^2."""
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(phi) * K + (1.0 - np.cos(phi)) * (K @ K)


@dataclass
class PictureFrame:
    """Four bar clips hinged at the corners (the picture frame of notes sec. 3.5): bar i runs from
    pin i to pin i+1 of a parallelogram, pin 0 is fixed, cords pull pin 2. One unknown, the shear
    angle theta: the angle at pin 0 closes by theta, its two bars turning by +-theta/2 about the
    frame normal, the opposite bars staying parallel to them. A bar's weight acts at the midpoint
    of its pins; the cord forces on clip `loaded` act at pin 2, and only their component along
    pin 2's path does work (the frame's guide takes the rest)."""
    bars: list                      # 4 clip indices, in pin order
    pins: np.ndarray                # (4, 3) rest placement of the hinge axes (m)
    loaded: int                     # the clip index the cords name
    n: np.ndarray = field(init=False)
    K: np.ndarray = field(init=False)

    def __post_init__(self):
        P = self.pins = np.asarray(self.pins, float)
        a, b = P[1] - P[0], P[3] - P[0]
        m = np.cross(a, b)
        if np.linalg.norm(m) < 1e-9 * np.linalg.norm(a) * np.linalg.norm(b):
            raise ValueError("frame: the pins are collinear")
        if np.linalg.norm(P[2] - P[1] - b) > 1e-6 * max(np.linalg.norm(a), np.linalg.norm(b)):
            raise ValueError("frame: the pins are not a parallelogram (pin 2 != pin 1 + pin 3 - pin 0)")
        self.n = m / np.linalg.norm(m)
        n = self.n
        self.K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
        # bar i: x = c_i(theta) + R(s_i theta / 2) (X - A_i), A_i the pin it turns about
        self.sign = np.array([1.0, -1.0, 1.0, -1.0])
        self.anchor = np.array([0, 1, 3, 0])

    def _rot(self, theta):
        Rp, Rm = axis_rotation(self.n, 0.5 * theta), axis_rotation(self.n, -0.5 * theta)
        return Rp, Rm

    def pin_motion(self, theta):
        """Positions of the four pins and their first and second derivatives in theta, (3, 4, 3)."""
        P, K = self.pins, self.K
        Rp, Rm = self._rot(theta)
        a, b = Rp @ (P[1] - P[0]), Rm @ (P[3] - P[0])
        da, db = 0.5 * K @ a, -0.5 * K @ b
        dda, ddb = 0.25 * K @ K @ a, 0.25 * K @ K @ b
        z = np.zeros(3)
        p = np.stack([P[0], P[0] + a, P[0] + a + b, P[0] + b])
        dp = np.stack([z, da, da + db, db])
        ddp = np.stack([z, dda, dda + ddb, ddb])
        return p, dp, ddp

    def bar_motion(self, i, theta):
        """(R, t, dR, dt, ddR, ddt) of bar i: x = R X + t for its rest points X."""
        p, dp, ddp = self.pin_motion(theta)
        s, A = self.sign[i], self.anchor[i]
        R = axis_rotation(self.n, 0.5 * s * theta)
        dR = 0.5 * s * self.K @ R
        ddR = 0.25 * self.K @ self.K @ R
        PA = self.pins[A]
        return R, p[A] - R @ PA, dR, dp[A] - dR @ PA, ddR, ddp[A] - ddR @ PA

    def poses(self, theta):
        """4x4 pose (world <- rest) of each bar at theta."""
        out = []
        for i in range(4):
            R, t = self.bar_motion(i, theta)[:2]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            out.append(T)
        return out

    def angle(self, x, clips, rest):
        """theta of positions x whose bars moved rigidly: the turn of bars 0 and 3 about pin 0."""
        phis = []
        for i, s in ((0, 1.0), (3, -1.0)):
            v = clips[self.bars[i]].vertices
            c0, c1 = rest[v].mean(0) - self.pins[0], x[v].mean(0) - self.pins[0]
            c0, c1 = c0 - (c0 @ self.n) * self.n, c1 - (c1 @ self.n) * self.n
            if np.linalg.norm(c0) > 1e-9:
                phis.append(2 * s * np.arctan2(self.n @ np.cross(c0, c1), c0 @ c1))
        return float(np.mean(phis))

    def angle_from_poses(self, poses):
        """theta from measured bar poses (4x4 each): the mean of their turns about the normal."""
        out = []
        for i, T in enumerate(poses):
            R = np.asarray(T)[:3, :3]
            e = np.cross(self.n, [1.0, 0.0, 0.0])
            if np.linalg.norm(e) < 0.1:
                e = np.cross(self.n, [0.0, 1.0, 0.0])
            e /= np.linalg.norm(e)
            f = R @ e
            out.append(2 * self.sign[i] * np.arctan2(self.n @ np.cross(e, f), e @ f))
        return float(np.mean(out))


@dataclass
class Scene:
    model: object                   # ClothModel
    rest_xyz: np.ndarray            # (V, 3) rest placement of the fitting mesh
    mass: np.ndarray                # (V,) lumped vertex masses (kg)
    clips: list                     # ClipBC
    supports: list = field(default_factory=list)
    frame: PictureFrame | None = None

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
        bars = set(self.frame.bars) if self.frame is not None else set()
        # driven: the clips loaded by forces; translating: those whose translation is an unknown
        self.translating = [k for k, c in enumerate(self.clips) if c.driven and k not in bars]
        self.driven = [k for k, c in enumerate(self.clips)
                       if k in self.translating or (self.frame is not None and k == self.frame.loaded)]
        self.dirichlet = [k for k, c in enumerate(self.clips) if not c.driven and k not in bars]
        nf, nd = len(self.free), len(self.translating)
        self.n_dof = 3 * nf + 3 * nd + (1 if self.frame is not None else 0)
        rows, cols = [], []
        rows.append((3 * self.free[:, None] + np.arange(3)).ravel())
        cols.append(np.arange(3 * nf))
        for j, k in enumerate(self.translating):
            v = self.clips[k].vertices
            rows.append((3 * v[:, None] + np.arange(3)).ravel())
            cols.append(np.tile(3 * nf + 3 * j + np.arange(3), len(v)))
        r, c = np.concatenate(rows), np.concatenate(cols)
        self._B0 = sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(3 * V, self.n_dof))
        self._B0t = self._B0.T.tocsr()
        self._theta, self._Bq = None, None
        if self.frame is not None:
            self._bar_v = [np.asarray(self.clips[k].vertices) for k in self.frame.bars]
            self._bar_rows = np.concatenate([(3 * v[:, None] + np.arange(3)).ravel() for v in self._bar_v])
            self._set_theta(0.0)
        self.kc = np.maximum(self.mass * 9.81, 1e-9) / CONTACT_DEPTH

    # --- the frame mechanism -----------------------------------------------------------------
    def _frame_placement(self, theta):
        """Bar vertex positions and their first and second derivatives in theta (each (n, 3))."""
        X = self.rest_xyz
        out = [[], [], []]
        for i, v in enumerate(self._bar_v):
            R, t, dR, dt, ddR, ddt = self.frame.bar_motion(i, theta)
            out[0].append(X[v] @ R.T + t)
            out[1].append(X[v] @ dR.T + dt)
            out[2].append(X[v] @ ddR.T + ddt)
        return [np.concatenate(o) for o in out]

    def _set_theta(self, theta):
        theta = float(theta)
        if theta == self._theta:
            return
        _, d1, _ = self._frame_placement(theta)
        col = np.full(len(self._bar_rows), self.n_dof - 1)
        Bq = sp.csr_matrix((d1.ravel(), (self._bar_rows, col)), shape=self._B0.shape)
        self._theta, self._Bq = theta, Bq
        self._Bfull = (self._B0 + Bq).tocsr()
        self._Bfull_t = self._Bfull.T.tocsr()

    @property
    def B(self):
        """dx/dy (3V, n_dof): constant without a frame; with one, at the current frame angle."""
        return self._B0 if self.frame is None else self._Bfull

    @property
    def Bt(self):
        return self._B0t if self.frame is None else self._Bfull_t

    def jacobian(self, x, bc=None):
        """B at the configuration x (sets the frame angle that B and Bt refer to)."""
        if self.frame is not None:
            self._set_theta(self.frame.angle(x, self.clips, self.rest_xyz))
        return self.B

    def _frame_terms(self, theta, bc, g_full):
        """The frame's own potential (bar weights at their pin midpoints, the cords' work at pin 2)
        and the reduced energy's second-order terms in theta: (E, dE/dtheta, d2/dtheta2 of
        E + g_full . x_bars(theta)), g_full the gradient of the rest of the energy in x."""
        fr = self.frame
        p, dp, ddp = fr.pin_motion(theta)
        g = np.asarray(bc.gravity, float)
        E = d1 = d2 = 0.0
        for i, k in enumerate(fr.bars):
            j = (i + 1) % 4
            m = self.clips[k].mass
            E -= m * g @ (0.5 * (p[i] + p[j]))
            d1 -= m * g @ (0.5 * (dp[i] + dp[j]))
            d2 -= m * g @ (0.5 * (ddp[i] + ddp[j]))
        F = np.asarray(bc.forces[fr.loaded], float) if bc.forces[fr.loaded] is not None else np.zeros(3)
        E -= F @ p[2]
        d1 -= F @ dp[2]
        d2 -= F @ ddp[2]
        _, _, x2 = self._frame_placement(theta)
        d2 += float(g_full.reshape(-1, 3)[np.concatenate(self._bar_v)].ravel() @ x2.ravel())
        return E, d1, d2

    def frame_torque(self, x, bc, model=None):
        """d/dtheta (N m) of the energy without the cords' work, at positions x whose bars sit at
        the frame angle of x: the torque the cords must balance there."""
        theta = self.frame.angle(x, self.clips, self.rest_xyz)
        _, g, _ = self.total(x, bc, model, hessian=False)
        no_cords = FrameBC(bc.poses, [np.zeros(3)] * len(self.clips), bc.gravity)
        _, d1, _ = self._frame_terms(theta, no_cords, np.zeros_like(g))
        dxb = self._frame_placement(theta)[1]
        return float(g.reshape(-1, 3)[np.concatenate(self._bar_v)].ravel() @ dxb.ravel()) + d1

    def reduced(self, y, bc, model=None, off=None, hessian=True):
        """Total energy, gradient and Hessian in the reduced coordinates y (sets the frame angle)."""
        x = self.to_x(y, bc, off)
        E, g, H = self.total(x, bc, model, hessian=hessian)
        if self.frame is None:
            return E, self.Bt @ g, ((self.Bt @ H @ self.B).tocsr() if hessian else None)
        self._set_theta(y[-1])
        Ef, d1, d2 = self._frame_terms(y[-1], bc, g)
        gy = self.Bt @ g
        gy[-1] += d1
        Hy = None
        if hessian:
            n = self.n_dof - 1
            Hy = (self.Bt @ H @ self.B + sp.csr_matrix(([d2], ([n], [n])), shape=(n + 1, n + 1))).tocsr()
        return E + Ef, gy, Hy

    # --- coordinates -------------------------------------------------------------------------
    def offsets(self, bc: FrameBC) -> np.ndarray:
        """x = offsets + B y: clamped vertices at their pose (driven clips: rotation only); a
        frame's bars are placed by to_x from the frame angle (zero here)."""
        c = np.zeros_like(self.rest_xyz)
        bars = set(self.frame.bars) if self.frame is not None else set()
        for k, clip in enumerate(self.clips):
            if k in bars:
                continue
            T = np.asarray(bc.poses[k])
            X = self.rest_xyz[clip.vertices]
            c[clip.vertices] = X @ T[:3, :3].T + (0.0 if clip.driven else T[:3, 3])
        return c

    def to_y(self, x: np.ndarray, bc: FrameBC) -> np.ndarray:
        y = [x[self.free].ravel()]
        c = self.offsets(bc)
        for k in self.translating:
            v = self.clips[k].vertices
            y.append((x[v] - c[v]).mean(0))
        if self.frame is not None:
            y.append([self.frame.angle(x, self.clips, self.rest_xyz)])
        return np.concatenate(y)

    def to_x(self, y: np.ndarray, bc: FrameBC, offsets=None) -> np.ndarray:
        c = self.offsets(bc) if offsets is None else offsets
        x = c + (self._B0 @ y).reshape(-1, 3)
        if self.frame is not None:
            x[np.concatenate(self._bar_v)] = self._frame_placement(float(y[-1]))[0]
        return x

    # --- energy ------------------------------------------------------------------------------
    def external(self, x, bc: FrameBC):
        """Gravity, cord forces (applied to driven clips' translation) and support contact; a
        frame's bar weights and cords act on its angle (`_frame_terms`)."""
        g = bc.gravity
        E = -float(self.mass @ (x @ g))
        grad = -np.outer(self.mass, g)
        for k in self.translating:
            clip = self.clips[k]
            v = clip.vertices
            t = x[v].mean(0)
            f = np.asarray(bc.forces[k]) + clip.mass * g
            E -= float(f @ t)
            grad[v] -= f / len(v)
        Ec, gc, blocks = self.contact(x, self.edge_rows(bc))
        return E + Ec, grad + gc, blocks

    def edge_rows(self, bc: FrameBC) -> list:
        """Per support, the vertices that the frame's moving clips (their translations), carrying the
        sample rigidly, put on its edge (None for a support without an edge)."""
        out = []
        for s in self.supports:
            on = None
            if s.edge_point is not None:
                on = np.zeros(len(self.rest_xyz), bool)
                for k, clip in enumerate(self.clips):
                    t = np.asarray(bc.poses[k])[:3, 3]
                    if clip.driven or not np.any(t):
                        continue
                    on |= np.abs((self.rest_xyz + t - s.edge_point) @ s.edge_normal) < ON_EDGE
            out.append(on)
        return out

    def contact(self, x, rows=None):
        """Supports are solids {d < 0, xi < 0} (table top d, edge face xi): a vertex inside is pushed
        out through the nearer face, penalty 1/2 k depth^2. The energy stays continuous across
        the edge, which a plane switched off beyond the edge is not. `rows` (per support, from
        edge_rows): the row on the edge is pushed out through the top while within CORNER_BAND
        of the face, on either side (it rests on the corner)."""
        E, grad = 0.0, np.zeros_like(x)
        blocks = np.zeros((len(x), 3, 3))
        for i, s in enumerate(self.supports):
            depth = -((x - s.point) @ s.normal)
            normal = np.broadcast_to(s.normal, x.shape)
            if s.edge_point is not None:
                side = -((x - s.edge_point) @ s.edge_normal)
                row = rows[i] if rows is not None and rows[i] is not None else np.zeros(len(x), bool)
                held = row & (np.abs(side) < CORNER_BAND)
                use_edge = (side < depth) & ~held
                depth = np.where(held, depth, np.minimum(depth, side))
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
        last = {}

        def fun(y):
            out = self.reduced(y, bc, model, off)
            last["y"], last["H"] = y, out[2]
            return out

        def grad(y):
            return self.reduced(y, bc, model, off, hessian=False)[:2]

        y, info = newton(fun, self.to_y(x0, bc), tol=tol, max_step=0.02, label=label, grad=grad)
        if not info.converged:
            raise SolveError(f"{label}: Newton did not converge in {info.iterations} iterations "
                             f"(|g| = {info.grad_norm:.3e} N)")
        if self.frame is not None:
            self._set_theta(y[-1])
        x = self.to_x(y, bc, off)
        # Newton evaluated the reduced Hessian at its solution: keep it for the sensitivities there
        self._solved = ((x.copy(), bc, model or self.model, float(y[-1]) if self.frame is not None else None,
                         last["H"]) if last.get("y") is not None and np.array_equal(last["y"], y) else None)
        return x, info

    def reduced_hessian(self, x, bc, model=None):
        held = getattr(self, "_solved", None)
        if (held is not None and held[1] is bc and held[2] is (model or self.model)
                and np.array_equal(held[0], x)):
            if self.frame is not None:
                self._set_theta(held[3])
            return held[4].tocsc()
        if self.frame is None:
            _, _, H = self.total(x, bc, model)
            return (self.Bt @ H @ self.B).tocsc()
        return self.reduced(self.to_y(x, bc), bc, model)[2].tocsc()

    def sensitivities(self, x, bc, model, columns):
        """dx/dp for internal-force derivatives `columns` (3V, m): dx = -B H_y^-1 B^T columns."""
        lu = factorize(self.reduced_hessian(x, bc, model))
        dy = -lu.solve(np.asarray(self.Bt @ columns))
        return (self.B @ dy), lu

    def force_columns(self, k):
        """d(-g_y)/dF for driven clip k (n_dof, 3): unit forces on its translation, or for a
        frame's loaded clip the path of pin 2 (at the current frame angle)."""
        M = np.zeros((self.n_dof, 3))
        if self.frame is not None and k == self.frame.loaded:
            M[self.n_dof - 1] = self.frame.pin_motion(self._theta)[1][2]
            return M
        j = self.translating.index(k)
        M[3 * len(self.free) + 3 * j + np.arange(3), np.arange(3)] = 1.0
        return M
