"""The teeth as ellipsoids, and the sum of the contact terms (Eq. 3's collision penalties).

Every term of the energy implements :class:`reference.energy.EnergyTerm`; the contact terms (the
lips' and teeth's barrier of :mod:`reference.contact`, the teeth proxies below) and the skin's
thin plate (:mod:`reference.bending`) are summed in :class:`Contacts`, which names the one that
keeps surfaces from crossing (``barrier``).  A term is a function of the positions and of the
inputs ``q`` alone (the jaw ``q.j`` for the teeth): nothing is paired, chosen or frozen during a
solve, so the quasistatic solve's answer is a function of its inputs and its derivatives are the
energy's own.

Teeth.  Each set of teeth can be a smooth proxy, an ellipsoid carried by its bone (upper teeth:
cranium, lower teeth: jaw).  In the bone's rest frame ``y = R^T (x - t)`` (``(R, t)`` the bone's
transform at ``q.j``), ``phi(x) = 1 - |A (y - c)|^2`` is positive inside; a flesh vertex inside
pays ``k / 2 phi^2``.  :func:`reference.quasistatics.default_contacts` places the proxies (backed
off until the rig's own shapes are clear of them) and hands their ellipsoids, triangulated, to
the barrier.

Shapes: ``X (N, 3)`` flesh positions (skin vertices first); forces ``(N, 3)``; Hessians
``(3N, 3N)`` sparse.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .energy import EnergyTerm, Inputs, TermSum
from .errors import as_array
from .geometry import vertex_dofs
from .rig import jaw_transform, jaw_transform_derivative

__all__ = ["TeethProxy", "Contacts", "lip_triangles"]


def lip_triangles(triangles: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The triangles whose three vertices all belong to ``group`` (indices of a lip's vertices)."""
    inside = np.zeros(int(max(triangles.max(), np.max(group))) + 1, bool)
    inside[group] = True
    return triangles[inside[triangles].all(axis=1)]


class TeethProxy(EnergyTerm):
    """An ellipsoid carried by a bone that flesh vertices may not enter.

    :func:`reference.quasistatics.default_contacts` places two of them and hands their surfaces
    to the barrier; the penalty energy here is in no default.  It stays as the simplest contact
    term to read (a level set, its force and Hessian in a few lines) and as the oracle's smooth
    penalty cases (``teeth_forces``, ``teeth_hessian``), which a backend implements first.

    Parameters
    ----------
    centre : ndarray (3,), radii : ndarray (3,)
        The ellipsoid in the bone's rest frame (axis-aligned).
    vertices : ndarray of int
        The flesh vertices that are tested (those of the mouth region).
    bone : {0, 1}
        0: cranium (does not move), 1: jaw (moves with ``T(j)``).
    pivot : ndarray (3,)
    stiffness : float
    """

    def __init__(self, centre, radii, vertices, bone: int, pivot, stiffness: float = 200.0):
        self.c = np.asarray(centre, dtype=float)
        self.A = np.diag(1.0 / np.asarray(radii, dtype=float))
        self.vertices = np.asarray(vertices, dtype=np.int64)
        self.bone, self.pivot, self.k = int(bone), np.asarray(pivot, float), float(stiffness)

    def _frame(self, j):
        """The bone's transform ``(R, t)`` at the jaw ``j`` (the cranium's never moves)."""
        if self.bone == 0:
            return np.eye(3), np.zeros(3)
        return jaw_transform(as_array("j", j, (6,)), self.pivot)

    def level(self, X, j):
        """``phi`` (positive inside), its gradient ``(n, 3)`` and Hessian ``(3, 3)`` at the
        vertices, with the bone at the jaw ``j``."""
        R, t = self._frame(j)
        y = (X[self.vertices] - t) @ R  # R^T (x - t), row-wise
        Ay = (y - self.c) @ self.A.T
        phi = 1.0 - np.einsum("nd,nd->n", Ay, Ay)
        M = R @ self.A.T @ self.A @ R.T  # (3, 3)
        grad = -2.0 * (y - self.c) @ self.A.T @ self.A @ R.T
        return phi, grad, -2.0 * M

    def energy(self, X, q: Inputs) -> float:
        phi, _, _ = self.level(X, q.j)
        return float(0.5 * self.k * np.sum(np.maximum(phi, 0.0) ** 2))

    def forces(self, X, q: Inputs) -> np.ndarray:
        phi, grad, _ = self.level(X, q.j)
        f = np.zeros_like(X)
        f[self.vertices] = -self.k * np.maximum(phi, 0.0)[:, None] * grad
        return f

    def force_derivatives(self, X, q: Inputs) -> dict:
        """``{"j": df/dj}`` at fixed ``X`` (3N, 6) for the teeth on the jaw; nothing on the cranium."""
        return {} if self.bone == 0 else {"j": self.jaw_force_derivative(X, q.j)}

    def jaw_force_derivative(self, X, j) -> np.ndarray:
        """``df/dj`` at fixed ``X``, shape (3N, 6): the teeth move with the jaw (zero on the cranium).

        With ``y = R^T (x - t)``, ``dy/dj_k = dR_k^T (x - t) - R^T dt_k``; ``phi = 1 - |A (y - c)|^2``
        and ``grad phi = -2 R A^T A (y - c)`` give
        ``df/dj_k = -k (dphi/dj_k grad phi + phi d(grad phi)/dj_k)`` inside.
        """
        out = np.zeros((3 * len(X), 6))
        if self.bone == 0:
            return out
        R, t = self._frame(j)
        dR, dt = jaw_transform_derivative(np.asarray(j, dtype=float), self.pivot)
        x = X[self.vertices]
        y = (x - t) @ R
        phi, grad, _ = self.level(X, j)
        inside = phi > 0
        AtA = self.A.T @ self.A
        dy = np.einsum("kba,nb->nka", dR, x - t) - np.einsum("ba,kb->ka", R, dt)[None]  # (n, 6, 3)
        dphi = -2.0 * np.einsum("na,ab,nkb->nk", y - self.c, AtA, dy)  # (n, 6)
        dgrad = -2.0 * (np.einsum("kab,bc,nc->nka", dR, AtA, y - self.c)
                        + np.einsum("ab,bc,nkc->nka", R, AtA, dy))  # (n, 6, 3)
        df = -self.k * (dphi[:, :, None] * grad[:, None, :] + phi[:, None, None] * dgrad)  # (n, 6, 3)
        df[~inside] = 0.0
        rows = vertex_dofs(self.vertices).reshape(-1, 3)  # (n, 3)
        out[rows.reshape(-1)] = np.transpose(df, (0, 2, 1)).reshape(-1, 6)
        return out

    def hessian(self, X, q: Inputs, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2 = k (grad phi grad phi^T + phi d^2 phi)`` inside; the second part is
        negative (the ellipsoid is convex), so ``psd`` drops it (Gauss-Newton) for Newton steps."""
        phi, grad, H = self.level(X, q.j)
        if psd:
            H = np.zeros_like(H)
        inside = phi > 0
        n = 3 * len(X)
        v, g, ph = self.vertices[inside], grad[inside], phi[inside]
        blocks = self.k * (np.einsum("ni,nj->nij", g, g) + ph[:, None, None] * H[None])  # (n, 3, 3)
        dof = vertex_dofs(v).reshape(-1, 3)
        rows = np.repeat(dof, 3, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 3)).reshape(-1)
        return sp.csr_matrix((blocks.reshape(-1), (rows, cols)), shape=(n, n))


class Contacts(TermSum):
    """The contact terms (and the skin plate) summed (:class:`reference.energy.TermSum`).
    ``barrier`` is the term that keeps the surfaces from crossing (the lips' and teeth's
    :class:`reference.contact.BarrierContact`), or None, and ``teeth`` the teeth proxies among
    the terms, so that callers name the term they mean instead of indexing ``terms``."""

    @property
    def barrier(self):
        return next((t for t in self.terms if t.stops_crossings), None)

    @property
    def teeth(self) -> list:
        return [t for t in self.terms if isinstance(t, TeethProxy)]
