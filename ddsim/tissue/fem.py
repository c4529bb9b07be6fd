"""Elastostatic FEM on linear tetrahedra (Bickel et al. 2009, notes sec. 2.2 and ch. 4).

Voigt strain vectors use engineering shears [exx, eyy, ezz, 2exy, 2exz, 2eyz] inside the
stiffness (so that Hooke's matrix has the notes' form); the strain *feature* the strain-space
interpolation uses is the notes' tensor vector [exx, eyy, ezz, exy, exz, eyz] (`strain`).
Per-element parameters p = (E, nu) enter K linearly through c = E / ((1+nu)(1-2nu)) and c nu:
K = sum_e c_e K^G_e + c_e nu_e K^H_e, which makes the parameter Jacobian element-local.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

# Hooke's law E = E/((1+nu)(1-2nu)) (G + nu H) (notes ch. 4), engineering shear strains
G_HOOKE = np.diag([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])
H_HOOKE = np.block([[np.ones((3, 3)) - 2 * np.eye(3), np.zeros((3, 3))],
                    [np.zeros((3, 3)), -np.eye(3)]])


def hooke(E, nu):
    """Hooke's matrix E/((1+nu)(1-2nu)) (G + nu H) per element (notes ch. 4); (n, 6, 6)."""
    E, nu = np.broadcast_arrays(np.asarray(E, float), np.asarray(nu, float))
    c = E / ((1 + nu) * (1 - 2 * nu))
    return c[..., None, None] * (G_HOOKE + nu[..., None, None] * H_HOOKE)


def lame(E, nu):
    """Lame parameters (mu, lambda) of (E, nu)."""
    return E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))


def shape_gradients(X, tets):
    """grad N_a (n, 4, 3) of the four linear shape functions of each tet, and rest volumes (n,)."""
    P = X[tets]                                            # (n, 4, 3)
    Dm = np.stack([P[:, 1] - P[:, 0], P[:, 2] - P[:, 0], P[:, 3] - P[:, 0]], axis=-1)  # columns = edges
    det = np.linalg.det(Dm)
    if np.any(det <= 0):
        bad = int(np.argmin(det))
        raise ValueError(f"tetrahedron {bad} is inverted or degenerate (6 V = {det[bad]:.3e}); "
                         "tets must be positively oriented")
    Dinv = np.linalg.inv(Dm)                               # (n, 3, 3); rows = grad of N_1..N_3
    g = np.concatenate([-Dinv.sum(1, keepdims=True), Dinv], axis=1)
    return g, det / 6.0


def strain_matrix(grads):
    """B (n, 6, 12): Voigt strain [exx, eyy, ezz, 2exy, 2exz, 2eyz] = B u_e (Cauchy's linear strain)."""
    n = len(grads)
    B = np.zeros((n, 6, 4, 3))
    gx, gy, gz = grads[..., 0], grads[..., 1], grads[..., 2]
    B[:, 0, :, 0] = gx
    B[:, 1, :, 1] = gy
    B[:, 2, :, 2] = gz
    B[:, 3, :, 0], B[:, 3, :, 1] = gy, gx
    B[:, 4, :, 0], B[:, 4, :, 2] = gz, gx
    B[:, 5, :, 1], B[:, 5, :, 2] = gz, gy
    return B.reshape(n, 6, 12)


def strain(u, tets, B):
    """Cauchy's linear strain eps = (grad u + grad u^T)/2 per element (notes ch. 4) as the notes'
    vector [exx, eyy, ezz, exy, exz, eyz]; u is (V, 3)."""
    v = np.einsum("nij,nj->ni", B, u[tets].reshape(len(tets), 12))
    v[:, 3:] *= 0.5
    return v


@dataclass
class TetMesh:
    """A tet mesh with everything the linear FEM precomputes (shape gradients, K^G_e, K^H_e, pattern)."""
    X: np.ndarray           # (V, 3) rest positions (m)
    tets: np.ndarray        # (n, 4) int, positively oriented
    grads: np.ndarray       # (n, 4, 3)
    vol: np.ndarray         # (n,)
    B: np.ndarray           # (n, 6, 12)
    KG: np.ndarray          # (n, 12, 12) vol B^T G B
    KH: np.ndarray          # (n, 12, 12) vol B^T H B
    dofs: np.ndarray        # (n, 12) global dof of each element dof
    pattern: sp.csr_matrix  # the stiffness's sparsity pattern (data = 0)
    slot: np.ndarray        # (n*144,) position of each element entry in pattern.data

    @property
    def n_vertices(self):
        return len(self.X)

    @property
    def n_elements(self):
        return len(self.tets)

    def assemble(self, values):
        """Sum element matrices values (n, 12, 12) into the sparse global matrix (pattern reused)."""
        data = np.bincount(self.slot, weights=np.asarray(values).ravel(), minlength=self.pattern.nnz)
        K = self.pattern.copy()
        K.data = data
        return K

    def element_stiffness(self, E, nu):
        """K_e = vol B^T Hooke(E, nu) B = c (K^G + nu K^H), c = E/((1+nu)(1-2nu)) (eq. 3's K per element)."""
        E = np.broadcast_to(np.asarray(E, float), (self.n_elements,))
        nu = np.broadcast_to(np.asarray(nu, float), (self.n_elements,))
        c = E / ((1 + nu) * (1 - 2 * nu))
        return c[:, None, None] * (self.KG + nu[:, None, None] * self.KH)

    def stiffness(self, E, nu):
        """Global stiffness K(E, nu) of eq. (3), F = -K (x - x0): K.data = P_G c + P_H (c nu) with
        the element-to-pattern maps P (K is linear in c = E/((1+nu)(1-2nu)) and c nu)."""
        E = np.broadcast_to(np.asarray(E, float), (self.n_elements,))
        nu = np.broadcast_to(np.asarray(nu, float), (self.n_elements,))
        c = E / ((1 + nu) * (1 - 2 * nu))
        PG, PH = self._coefficient_maps()
        K = self.pattern.copy()
        K.data = PG @ c + PH @ (c * nu)
        return K

    def _coefficient_maps(self):
        maps = getattr(self, "_maps", None)
        if maps is None:
            n = self.n_elements
            cols = np.repeat(np.arange(n), 144)
            shape = (self.pattern.nnz, n)
            maps = tuple(sp.csr_matrix((M.reshape(-1), (self.slot, cols)), shape=shape) for M in (self.KG, self.KH))
            self._maps = maps
        return maps

    def element_vectors(self, u):
        """u (V, 3) gathered per element (n, 12)."""
        return np.asarray(u).reshape(-1)[self.dofs]

    def strain(self, u):
        return strain(np.asarray(u).reshape(-1, 3), self.tets, self.B)


def tet_mesh(X, tets) -> TetMesh:
    """Precompute the linear FEM on (X, tets); tets are re-oriented to positive volume."""
    X = np.asarray(X, float)
    tets = np.asarray(tets, np.int64).copy()
    P = X[tets]
    det = np.einsum("ni,ni->n", np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), P[:, 3] - P[:, 0])
    flip = det < 0
    tets[flip, 2], tets[flip, 3] = tets[flip, 3].copy(), tets[flip, 2].copy()
    grads, vol = shape_gradients(X, tets)
    B = strain_matrix(grads)
    KG = vol[:, None, None] * np.einsum("nki,kl,nlj->nij", B, G_HOOKE, B)
    KH = vol[:, None, None] * np.einsum("nki,kl,nlj->nij", B, H_HOOKE, B)
    dofs = (3 * tets[:, :, None] + np.arange(3)).reshape(len(tets), 12)
    rows = np.repeat(dofs, 12, axis=1).ravel()
    cols = np.tile(dofs, (1, 12)).ravel()
    N = 3 * len(X)
    key = rows * N + cols
    uniq, slot = np.unique(key, return_inverse=True)
    pattern = sp.csr_matrix((np.zeros(len(uniq)), (uniq // N, uniq % N)), shape=(N, N))
    pattern.sort_indices()
    # csr data order of (row, col) sorted equals the sorted order of row * N + col
    return TetMesh(X, tets, grads, vol, B, KG, KH, dofs, pattern, slot.astype(np.int64))


def linear_energy(mesh: TetMesh, E, nu, u):
    """Strain energy 1/2 sum_e vol eps^T Hooke eps of the linear model (K's energy)."""
    ue = mesh.element_vectors(u)
    eps = np.einsum("nij,nj->ni", mesh.B, ue)
    D = hooke(np.broadcast_to(E, (mesh.n_elements,)), np.broadcast_to(nu, (mesh.n_elements,)))
    return 0.5 * float(np.sum(mesh.vol * np.einsum("ni,nij,nj->n", eps, D, eps)))


# --- element topology -------------------------------------------------------------------------

_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])   # outward for positive tets


def boundary_faces(tets):
    """Boundary triangles (f, 3) oriented outward, and the element each belongs to."""
    F = tets[:, _FACES].reshape(-1, 3)
    key = np.sort(F, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    once = counts[inv.ravel()] == 1
    return F[once], np.repeat(np.arange(len(tets)), 4)[once]


def element_adjacency(tets):
    """Pairs (i, j), i < j, of elements sharing a face."""
    key = np.sort(tets[:, _FACES].reshape(-1, 3), axis=1)
    elem = np.repeat(np.arange(len(tets)), 4)
    order = np.lexsort(key.T[::-1])
    k, e = key[order], elem[order]
    same = np.all(k[1:] == k[:-1], axis=1)
    a, b = e[:-1][same], e[1:][same]
    return np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1)


def element_laplacian(tets):
    """Graph Laplacian L (n x n) over face-adjacent elements: the regularizer gamma ||L p||^2 (notes ch. 4)."""
    n = len(tets)
    pairs = element_adjacency(tets)
    W = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    W = (W + W.T).tocsr()
    return (sp.diags(np.asarray(W.sum(1)).ravel()) - W).tocsr()


def vertex_normals(X, faces):
    """Area-weighted outward normals of the boundary vertices (zero elsewhere)."""
    n = np.cross(X[faces[:, 1]] - X[faces[:, 0]], X[faces[:, 2]] - X[faces[:, 0]])
    N = np.zeros_like(X)
    for k in range(3):
        np.add.at(N, faces[:, k], n)
    L = np.linalg.norm(N, axis=1)
    return np.where(L[:, None] > 0, N / np.maximum(L, 1e-300)[:, None], 0.0)


def box_mesh(size=(1.0, 1.0, 1.0), divisions=(2, 2, 2), origin=(0.0, 0.0, 0.0)):
    """A box split into tets (6 per cube, consistent diagonals): small meshes for tests and examples."""
    nx, ny, nz = divisions
    xs = [np.linspace(o, o + s, d + 1) for o, s, d in zip(origin, size, divisions)]
    X = np.stack(np.meshgrid(*xs, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.arange(len(X)).reshape(nx + 1, ny + 1, nz + 1)
    c = np.stack([idx[:-1, :-1, :-1], idx[1:, :-1, :-1], idx[1:, 1:, :-1], idx[:-1, 1:, :-1],
                  idx[:-1, :-1, 1:], idx[1:, :-1, 1:], idx[1:, 1:, 1:], idx[:-1, 1:, 1:]], axis=-1).reshape(-1, 8)
    # Kuhn subdivision along the 0-6 diagonal
    paths = [[0, 1, 2, 6], [0, 2, 3, 6], [0, 3, 7, 6], [0, 7, 4, 6], [0, 4, 5, 6], [0, 5, 1, 6]]
    tets = np.concatenate([c[:, p] for p in paths])
    return X, tets


def subdivide(X, tets):
    """Each tet split into 8 at its edge midpoints (4 corner tets + the octahedron cut along one
    diagonal): the same geometry at half the edge length, for discretization-error estimates."""
    X = np.asarray(X, float)
    tets = np.asarray(tets, np.int64)
    pairs = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
    e = np.sort(tets[:, pairs].reshape(-1, 2), axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    mid = len(X) + inv.reshape(-1, 6)                       # m01 m02 m03 m12 m13 m23
    Xn = np.vstack([X, 0.5 * (X[uniq[:, 0]] + X[uniq[:, 1]])])
    v0, v1, v2, v3 = tets.T
    m01, m02, m03, m12, m13, m23 = mid.T
    out = [np.stack(t, axis=1) for t in (
        (v0, m01, m02, m03), (m01, v1, m12, m13), (m02, m12, v2, m23), (m03, m13, m23, v3),
        (m01, m02, m03, m13), (m01, m02, m12, m13), (m02, m03, m13, m23), (m02, m12, m13, m23))]
    return Xn, np.concatenate(out)
