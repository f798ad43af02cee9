"""The contact terms' interface, and the teeth as ellipsoids (Eq. 3's collision penalties).

Every term of the energy beside the flesh and the tracks (the lips' and teeth's barrier of
:mod:`reference.contact`, the skin's thin plate of :mod:`reference.bending`, the teeth proxies
below) has the interface of :class:`ContactTerm`, and :class:`Contacts` sums several.  A term is a
function of the positions alone: nothing is paired, chosen or frozen during a solve, so the
quasistatic solve's answer is a function of its inputs and its derivatives are the energy's own.

Teeth.  Each set of teeth can be a smooth proxy, an ellipsoid carried by its bone (upper teeth:
cranium, lower teeth: jaw).  In the bone's rest frame ``y = R^T (x - t)`` (``(R, t)`` the bone's
transform), ``phi(x) = 1 - |A (y - c)|^2`` is positive inside; a flesh vertex inside pays
``k / 2 phi^2``.  :func:`reference.quasistatics.default_contacts` places the proxies (backed off
until the rig's own shapes are clear of them) and hands their ellipsoids, triangulated, to the
barrier.

Shapes: ``X (N, 3)`` flesh positions (skin vertices first); forces ``(N, 3)``; Hessians
``(3N, 3N)`` sparse.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .errors import InputError
from .geometry import vertex_dofs
from .rig import jaw_transform, jaw_transform_derivative

__all__ = ["ContactTerm", "TeethProxy", "Contacts", "lip_triangles"]

def lip_triangles(triangles: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The triangles whose three vertices all belong to ``group`` (indices of a lip's vertices)."""
    inside = np.zeros(int(max(triangles.max(), np.max(group))) + 1, bool)
    inside[group] = True
    return triangles[inside[triangles].all(axis=1)]


class ContactTerm:
    """The interface of a term of the energy beside the flesh and the tracks, written once: every
    term (and their sum, :class:`Contacts`) has all of these, so the solver and the derivatives
    call them without asking which term it is.

    * ``energy(X) -> float``, ``forces(X) -> (N, 3)`` (``-dE/dX``), ``hessian(X, psd=False) ->
      (3N, 3N)`` sparse (``psd``: a positive semi-definite part for Newton steps);
    * ``set_jaw(j)``: move with the jaw; ``jaw_force_derivative(X) -> (3N, 6)``: ``df/dj`` at fixed ``X``;
    * ``max_step(X, dX) -> float``: the fraction of a step that crosses no surfaces;
      ``crossings(X) -> int``: the pairs of triangles that cut each other.

    The defaults here are those of a term that does not move with the jaw and does not look for
    crossings; ``stops_crossings`` is True for a term whose ``max_step`` keeps surfaces from
    crossing (:class:`reference.contact.BarrierContact`).  The skin's thin plate (:class:`reference.bending.SkinBending`) is not a contact
    but has this interface too, so that the solve and the derivatives take it as one more term.
    """

    stops_crossings = False

    def energy(self, X) -> float:
        raise NotImplementedError

    def forces(self, X) -> np.ndarray:
        raise NotImplementedError

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        raise NotImplementedError

    def set_jaw(self, j) -> None:
        pass

    def jaw_force_derivative(self, X) -> np.ndarray:
        return np.zeros((3 * len(X), 6))

    def max_step(self, X, dX) -> float:
        """The largest fraction of the step ``dX`` that crosses no surfaces (1: a term that does not
        prevent crossing; :class:`reference.contact.BarrierContact` answers by continuous collision
        detection)."""
        return 1.0

    def crossings(self, X) -> int:
        """How many pairs of this term's triangles cut each other at ``X`` (0: none, or a term that
        does not look)."""
        return 0


class TeethProxy(ContactTerm):
    """An ellipsoid carried by a bone that flesh vertices may not enter.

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
        self.j = np.zeros(6)

    def set_jaw(self, j) -> None:
        """Move the proxy with its bone (the cranium's never moves)."""
        self.j = np.asarray(j, dtype=float)

    def _frame(self):
        if self.bone == 0:
            return np.eye(3), np.zeros(3)
        return jaw_transform(self.j, self.pivot)

    def level(self, X):
        """``phi`` (positive inside), its gradient ``(n, 3)`` and Hessian ``(3, 3)`` at the vertices."""
        R, t = self._frame()
        y = (X[self.vertices] - t) @ R  # R^T (x - t), row-wise
        Ay = (y - self.c) @ self.A.T
        phi = 1.0 - np.einsum("nd,nd->n", Ay, Ay)
        M = R @ self.A.T @ self.A @ R.T  # (3, 3)
        grad = -2.0 * (y - self.c) @ self.A.T @ self.A @ R.T
        return phi, grad, -2.0 * M

    def energy(self, X) -> float:
        phi, _, _ = self.level(X)
        return float(0.5 * self.k * np.sum(np.maximum(phi, 0.0) ** 2))

    def forces(self, X) -> np.ndarray:
        phi, grad, _ = self.level(X)
        f = np.zeros_like(X)
        f[self.vertices] = -self.k * np.maximum(phi, 0.0)[:, None] * grad
        return f

    def jaw_force_derivative(self, X) -> np.ndarray:
        """``df/dj`` at fixed ``X``, shape (3N, 6): the teeth move with the jaw (zero on the cranium).

        With ``y = R^T (x - t)``, ``dy/dj_k = dR_k^T (x - t) - R^T dt_k``; ``phi = 1 - |A (y - c)|^2``
        and ``grad phi = -2 R A^T A (y - c)`` give
        ``df/dj_k = -k (dphi/dj_k grad phi + phi d(grad phi)/dj_k)`` inside.
        """
        out = np.zeros((3 * len(X), 6))
        if self.bone == 0:
            return out
        R, t = self._frame()
        dR, dt = jaw_transform_derivative(self.j, self.pivot)
        x = X[self.vertices]
        y = (x - t) @ R
        phi, grad, _ = self.level(X)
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

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2 = k (grad phi grad phi^T + phi d^2 phi)`` inside; the second part is
        negative (the ellipsoid is convex), so ``psd`` drops it (Gauss-Newton) for Newton steps."""
        phi, grad, H = self.level(X)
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


class Contacts(ContactTerm):
    """Several terms summed, with one ``set_jaw`` for all.  ``barrier`` is the term that keeps the
    surfaces from crossing (the lips' and teeth's :class:`reference.contact.BarrierContact`), or None, and ``teeth`` the teeth proxies
    among the terms, so that callers name the term they mean instead of indexing ``terms``."""

    def __init__(self, *terms):
        for t in terms:
            if not isinstance(t, ContactTerm):
                raise InputError(f"Contacts: expected contact terms (reference.collisions.ContactTerm), got "
                                 f"{type(t).__name__}")
        self.terms = list(terms)

    @property
    def barrier(self):
        return next((t for t in self.terms if t.stops_crossings), None)

    @property
    def teeth(self) -> list:
        return [t for t in self.terms if isinstance(t, TeethProxy)]

    def set_jaw(self, j) -> None:
        for t in self.terms:
            t.set_jaw(j)

    def energy(self, X) -> float:
        return sum(t.energy(X) for t in self.terms)

    def forces(self, X) -> np.ndarray:
        return sum(t.forces(X) for t in self.terms)

    def hessian(self, X, psd: bool = False):
        return sum(t.hessian(X, psd) for t in self.terms)

    def jaw_force_derivative(self, X) -> np.ndarray:
        """``df/dj`` at fixed ``X`` of the terms that move with the jaw, shape (3N, 6)."""
        out = np.zeros((3 * len(X), 6))
        for t in self.terms:
            out += t.jaw_force_derivative(X)
        return out

    def max_step(self, X, dX) -> float:
        return min((t.max_step(X, dX) for t in self.terms), default=1.0)

    def crossings(self, X) -> int:
        return sum(t.crossings(X) for t in self.terms)
