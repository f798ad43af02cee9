"""Penalty contact: the lips against each other, the mouth's flesh against the teeth (Eq. 3).

Lips.  Every skin vertex ``p`` of one lip is tested against the skin of the other.  At
:meth:`LipContact.update` each vertex gets a *contact plane*: among the other lip's triangles
within ``reach`` whose plane it projects into, the nearest one (``|s|`` smallest, ``s > -depth``),
with that triangle's outward unit normal ``n`` (the skin is wound counter-clockwise seen from
outside) and the barycentric coordinates ``beta`` of the projection.  Until the next update the
plane is held fixed (lagged contact normals) and moves with the triangle's vertices through
``beta``:

    s = n . (p - sum_i beta_i x_i),     E = k / 2 (delta - s)^2  where s < delta,

negative ``s`` meaning ``p`` has gone through the other lip's skin; ``delta`` is a small contact
thickness.  ``s`` is linear in the 12 coordinates (``ds/dp = n``, ``ds/dx_i = -beta_i n``), so the
energy is C1 and piecewise quadratic, its Hessian ``k (ds)(ds)^T`` on the active pairs; the
forces on ``p`` and on the triangle's vertices balance (Newton's third law).  At a converged
state the planes are those of the current geometry (they are refreshed every Newton
iteration), so the contact there is the true vertex-triangle one; derivatives are those of the
frozen planes, a stated approximation.

Teeth.  Each set of teeth is a smooth proxy, an ellipsoid carried by its bone (upper teeth:
cranium, lower teeth: jaw).  In the bone's rest frame ``y = R^T (x - t)`` (``(R, t)`` the bone's
transform), ``phi(x) = 1 - |A (y - c)|^2`` is positive inside; a flesh vertex inside pays
``k / 2 phi^2``.

When pairs are found.  Candidate triangles come from a k-d tree of triangle centroids, queried
at :meth:`LipContact.update` (within ``reach`` of each vertex).  The quasistatic solver calls
``update`` once per Newton iteration, before the residual, and keeps the planes fixed during the
line search, so that the energy it backtracks on is one smooth function; which pairs are
*active* (``s < delta``) is decided at every evaluation.  The teeth need no pairs.

Shapes: ``X (N, 3)`` flesh positions (skin vertices first); forces ``(N, 3)``; Hessians
``(3N, 3N)`` sparse.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .rig import jaw_transform, jaw_transform_derivative

__all__ = ["LipContact", "TeethProxy", "Contacts", "lip_triangles"]

def lip_triangles(triangles: np.ndarray, group: np.ndarray) -> np.ndarray:
    """The triangles whose three vertices all belong to ``group`` (indices of a lip's vertices)."""
    inside = np.zeros(int(max(triangles.max(), np.max(group))) + 1, bool)
    inside[group] = True
    return triangles[inside[triangles].all(axis=1)]


def signed_distance(p, x0, x1, x2):
    """Signed distances of points to triangle planes.

    Parameters
    ----------
    p, x0, x1, x2 : ndarray, shape (P, 3)

    Returns
    -------
    s : (P,)
        ``(p - x0) . n^`` with ``n = (x1 - x0) x (x2 - x0)``.
    bary : (P, 3)
        Barycentric coordinates of the projection of ``p`` onto the plane.
    n_hat : (P, 3)
        Unit normals.
    """
    u, e1, e2 = p - x0, x1 - x0, x2 - x0
    n = np.cross(e1, e2)
    nn = np.einsum("pd,pd->p", n, n)
    nh = n / np.sqrt(nn)[:, None]
    s = np.einsum("pd,pd->p", u, nh)
    # (u x e2) . n = b1 |n|^2 and (e1 x u) . n = b2 |n|^2: the normal part of u drops out
    b1 = np.einsum("pd,pd->p", np.cross(u, e2), n) / nn
    b2 = np.einsum("pd,pd->p", np.cross(e1, u), n) / nn
    return s, np.stack([1.0 - b1 - b2, b1, b2], axis=1), nh


class LipContact:
    """Penalty between the two lips' skins (vertex of one lip against the other's surface).

    Parameters
    ----------
    triangles_upper, triangles_lower : ndarray (F_u, 3), (F_l, 3)
        Skin triangles of each lip (vertex indices = flesh indices of the skin).
    stiffness : float
        ``k`` (kPa cm, like the tracks; the energy is ``k/2 (delta - s)^2``).
    delta : float
        Contact thickness (cm): lips are pushed apart to at least about this distance.
    depth : float
        Planes further behind a vertex than this (cm) are ignored (the other side of the mouth).
    reach : float
        Radius (cm) of the candidate search around each vertex.
    """

    def __init__(self, triangles_upper, triangles_lower, stiffness: float = 200.0, delta: float = 0.01,
                 depth: float = 0.4, reach: float = 1.0):
        self.tri = (np.asarray(triangles_upper, np.int64), np.asarray(triangles_lower, np.int64))
        self.verts = (np.unique(self.tri[0]), np.unique(self.tri[1]))
        self.k, self.delta, self.depth, self.reach = float(stiffness), float(delta), float(depth), float(reach)
        self.pairs = np.zeros((0, 4), np.int64)  # rows (p, x0, x1, x2)
        self.beta = np.zeros((0, 3))
        self.normal = np.zeros((0, 3))

    def update(self, X: np.ndarray) -> None:
        """Choose each lip vertex's contact plane at ``X`` (see the module docstring)."""
        pairs = []
        for side in (0, 1):
            verts, tri = self.verts[side], self.tri[1 - side]
            if not len(verts) or not len(tri):
                continue
            found = cKDTree(X[tri].mean(axis=1)).query_ball_point(X[verts], self.reach)
            pairs += [(v, *tri[t]) for v, ts in zip(verts, found) for t in ts]
        P = np.array(pairs, dtype=np.int64).reshape(-1, 4)
        if not len(P):
            self.pairs, self.beta, self.normal = P, np.zeros((0, 3)), np.zeros((0, 3))
            return
        s, bary, n = signed_distance(*(X[P[:, i]] for i in range(4)))
        ok = np.all(bary >= -1e-9, axis=1) & (s > -self.depth)
        # hysteresis: a vertex keeps its previous triangle while it still projects (nearly) into
        # it, so that a vertex over a shared edge does not flip between two planes from one
        # Newton iteration to the next
        old = {tuple(r) for r in self.pairs.tolist()}
        kept = np.array([tuple(r) in old for r in P.tolist()], bool) & np.all(bary >= -0.05, axis=1) & (s > -self.depth)
        ok |= kept
        # per vertex, a kept plane first, else the valid plane nearest to it
        order = np.lexsort((np.abs(s), ~kept, P[:, 0]))
        order = order[ok[order]]
        first = np.unique(P[order, 0], return_index=True)[1]
        keep = order[first]
        self.pairs = P[keep]
        self.beta = np.clip(bary[keep], 0.0, None) / np.clip(bary[keep], 0.0, None).sum(axis=1, keepdims=True)
        # (a kept plane slightly outside its triangle is pinned to the triangle's edge)
        self.normal = n[keep]

    def distances(self, X) -> np.ndarray:
        """``s = n . (p - sum_i beta_i x_i)`` for every pair, shape (P,)."""
        p = X[self.pairs[:, 0]]
        foot = np.einsum("pi,pid->pd", self.beta, X[self.pairs[:, 1:]])
        return np.einsum("pd,pd->p", self.normal, p - foot)

    def _grad(self):
        """``ds/dz`` for ``z = (p, x0, x1, x2)``: shape (P, 4, 3), constant between updates."""
        w = np.concatenate([np.ones((len(self.pairs), 1)), -self.beta], axis=1)  # (P, 4)
        return w[:, :, None] * self.normal[:, None, :]

    def active_pairs(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Pairs in contact at ``X`` and their distances: ``(pairs (A, 4), s (A,))``."""
        s = self.distances(X)
        on = s < self.delta
        return self.pairs[on], s[on]

    def energy(self, X) -> float:
        s = self.distances(X)
        return float(0.5 * self.k * np.sum(np.maximum(self.delta - s, 0.0) ** 2))

    def forces(self, X) -> np.ndarray:
        f = np.zeros_like(X)
        push = self.k * np.maximum(self.delta - self.distances(X), 0.0)  # (P,)
        np.add.at(f, self.pairs, push[:, None, None] * self._grad())  # -dE/dz = k (delta - s) ds/dz
        return f

    def hessian(self, X, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2``; positive semi-definite already (``psd`` changes nothing)."""
        n = 3 * len(X)
        on = self.distances(X) < self.delta
        if not on.any():
            return sp.csr_matrix((n, n))
        g = self._grad()[on].reshape(-1, 12)
        Ke = self.k * np.einsum("pi,pj->pij", g, g)  # (A, 12, 12)
        dof = (3 * self.pairs[on][:, :, None] + np.arange(3)).reshape(-1, 12)
        rows = np.repeat(dof, 12, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 12)).reshape(-1)
        return sp.csr_matrix((Ke.reshape(-1), (rows, cols)), shape=(n, n))


class TeethProxy:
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
        rows = 3 * self.vertices[:, None] + np.arange(3)  # (n, 3)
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
        dof = 3 * v[:, None] + np.arange(3)
        rows = np.repeat(dof, 3, axis=1).reshape(-1)
        cols = np.tile(dof, (1, 3)).reshape(-1)
        return sp.csr_matrix((blocks.reshape(-1), (rows, cols)), shape=(n, n))


class Contacts:
    """Several contact terms summed, with one ``update`` and ``set_jaw`` for all."""

    def __init__(self, *terms):
        self.terms = list(terms)

    def update(self, X) -> None:
        for t in self.terms:
            if hasattr(t, "update"):
                t.update(X)

    def set_jaw(self, j) -> None:
        for t in self.terms:
            if hasattr(t, "set_jaw"):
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
            if hasattr(t, "jaw_force_derivative"):
                out += t.jaw_force_derivative(X)
        return out
