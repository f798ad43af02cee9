"""The tetrahedral Laplacian and the per-blendshape Poisson precompute (Eq. 10-11, Sec. 6).

The paper turns every surface blendshape ``B_k`` into a displacement field ``dX_k`` of the whole
flesh volume by a Poisson (here: Laplace) solve,

    L dX_k = 0 inside,   dX_k = B_k on the outer boundary (the skin),
    natural (Neumann) boundary conditions on the inner boundary,              (Eq. 10-11)

on the *pre-skinning* neutral mesh.  The muscle blendshapes ``M_m^k`` and curve blendshapes
``C_m^k`` of Eq. 7-8 are read off ``dX_k``.  The same solve with the surface jaw weights as
boundary values gives the volume skinning weights (Sec. 8.1).

The Laplacian is the P1 finite-element stiffness matrix, ``L_ab = sum_t vol_t grad phi_a .
grad phi_b`` over the tets ``t`` holding vertices ``a`` and ``b`` (the cotangent formula in 3D:
``L_ab = -(1/6) sum l_cd cot theta_cd`` over the edges ``cd`` opposite ``ab``).  It is symmetric
positive semi-definite, its rows sum to zero, and it scales linearly with the mesh size.

Shapes: vertices ``X (N, 3)``, tets ``(T, 4)``; ``dX (K, N, 3)``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .geometry import tet_gradients
from .linalg import SPDSolver

__all__ = ["laplacian", "DirichletSolver", "blendshape_volume_basis"]


def laplacian(X: np.ndarray, tets: np.ndarray) -> sp.csr_matrix:
    """The P1 (cotangent) stiffness matrix of a tet mesh.

    ``L = sum_t vol_t G_t G_t^T`` assembled over the tets: symmetric, positive semi-definite,
    rows summing to zero, ``L(s X) = s L(X)``.

    Returns
    -------
    L : scipy.sparse.csr_matrix, shape (N, N)
    """
    G, vol = tet_gradients(X, tets)
    Ke = vol[:, None, None] * np.einsum("tad,tbd->tab", G, G)  # (T, 4, 4)
    rows = np.repeat(tets, 4, axis=1)  # (T, 16): a of entry (a, b)
    cols = np.tile(tets, (1, 4))  # (T, 16): b of entry (a, b)
    N = len(X)
    L = sp.csr_matrix((Ke.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(N, N))
    L.sum_duplicates()
    return L


class DirichletSolver:
    """Harmonic extension: ``L u = 0`` off the fixed vertices, ``u = g`` on them.

    Vertices that are not fixed get natural (zero-flux Neumann) conditions where they lie on the
    boundary.  The block ``L_FF`` of the free vertices is factorised once in the constructor;
    :meth:`solve` then takes any number of boundary-value columns in one block solve.

    Parameters
    ----------
    L : sparse matrix, shape (N, N)
    fixed : ndarray of int, shape (B,)
        Vertices with Dirichlet values (every connected component needs one).
    """

    def __init__(self, L, fixed: np.ndarray):
        L = sp.csr_matrix(L)
        N = L.shape[0]
        fixed = np.asarray(fixed, dtype=np.int64)
        is_fixed = np.zeros(N, bool)
        is_fixed[fixed] = True
        self.N, self.fixed, self.free = N, fixed, np.flatnonzero(~is_fixed)
        self.L_FB = L[self.free][:, fixed]
        self.solver = SPDSolver(L[self.free][:, self.free])

    def solve(self, g: np.ndarray) -> np.ndarray:
        """Values on all vertices from the values ``g`` on the fixed ones.

        Parameters
        ----------
        g : ndarray, shape (B,) or (B, r)

        Returns
        -------
        u : ndarray, shape (N,) or (N, r)
        """
        g = np.asarray(g, dtype=float)
        u = np.zeros((self.N,) + g.shape[1:])
        u[self.fixed] = g
        u[self.free] = self.solver.solve(-(self.L_FB @ g))
        return u


def blendshape_volume_basis(solver: DirichletSolver, deltas: np.ndarray) -> np.ndarray:
    """``dX_k`` for every blendshape (Eq. 10-11): one factorisation, all shapes in one block.

    Parameters
    ----------
    solver : DirichletSolver
        Built on the neutral flesh mesh with the skin vertices fixed, in the order of the
        surface vertices (the identity correspondence: flesh vertex ``v`` is skin vertex ``v``).
    deltas : ndarray, shape (K, V, 3)
        Surface blendshapes ``B_k``.

    Returns
    -------
    dX : ndarray, shape (K, N, 3)
    """
    K, V, _ = deltas.shape
    if V != len(solver.fixed):
        raise InputError(f"deltas have {V} vertices, the solver fixes {len(solver.fixed)}")
    g = np.transpose(deltas, (1, 0, 2)).reshape(V, 3 * K)  # (V, 3K): column 3k + d
    u = solver.solve(g)  # (N, 3K)
    return np.transpose(u.reshape(solver.N, K, 3), (1, 0, 2))
