"""Geometry that several rooms need, written once; imports nothing of the package.

* :func:`segments_cross_triangles`: which segments pass through which triangles (Moller and
  Trumbore 1997, vectorised over pairs);
* :func:`self_intersections`: the pairs of triangles of a surface that cut each other without
  sharing a vertex (candidates by a k-d tree of their bounding spheres);
* :func:`untangle`: a surface moved locally until it no longer cuts itself;
* :func:`boundary_edges`, :func:`boundary_loops`: the holes of an open surface, in order.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .errors import InputError

__all__ = ["segments_cross_triangles", "self_intersections", "untangle", "boundary_edges", "boundary_loops"]


def segments_cross_triangles(o: np.ndarray, e: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray,
                             eps: float = 1e-9) -> np.ndarray:
    """Whether segment ``k`` (``o_k + t e_k``, ``0 < t < 1``) passes through the interior of
    triangle ``k`` (``a_k, b_k, c_k``), shape (n,); touching within ``eps`` (in barycentric
    coordinates and ``t``) does not count.  All inputs (n, 3)."""
    e1, e2 = b - a, c - a
    pv = np.cross(e, e2)
    det = np.einsum("nd,nd->n", e1, pv)
    ok = np.abs(det) > 1e-300
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = o - a
    u = np.einsum("nd,nd->n", tv, pv) * inv
    qv = np.cross(tv, e1)
    v = np.einsum("nd,nd->n", e, qv) * inv
    t = np.einsum("nd,nd->n", e2, qv) * inv
    return ok & (u > eps) & (v > eps) & (u + v < 1 - eps) & (t > eps) & (t < 1 - eps)


def self_intersections(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pairs ``(i, j)`` of triangles that intersect and share no vertex.

    Two triangles intersect when an edge of one passes through the other (for triangles in
    general position); candidate pairs are those whose bounding spheres (about the centroids)
    overlap.
    """
    p, f = np.asarray(points, float), np.asarray(faces, np.int64)
    P = p[f]
    centre = P.mean(axis=1)
    radius = np.linalg.norm(P - centre[:, None], axis=2).max(axis=1)
    pairs = cKDTree(centre).query_pairs(2.0 * radius.max(), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    near = np.linalg.norm(centre[i] - centre[j], axis=1) <= radius[i] + radius[j]
    i, j = i[near], j[near]
    apart = ~(f[i][:, :, None] == f[j][:, None, :]).any(axis=(1, 2))
    i, j = i[apart], j[apart]
    hit = np.zeros(len(i), bool)
    for A, B in ((i, j), (j, i)):
        for k in range(3):
            o = p[f[A, k]]
            hit |= segments_cross_triangles(o, p[f[A, (k + 1) % 3]] - o, p[f[B, 0]], p[f[B, 1]], p[f[B, 2]])
    return i[hit], j[hit]


def untangle(points: np.ndarray, faces: np.ndarray, rounds: int = 30) -> np.ndarray:
    """Points moved so that the surface no longer cuts itself: the vertices of intersecting
    triangle pairs go halfway to the mean of their edge neighbours, until no pair is left.

    Returns the new points, shape (V, 3); raises ``ValueError`` if ``rounds`` do not suffice.
    """
    x = np.array(points, dtype=float)
    f = np.asarray(faces, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(len(x), len(x)))
    A = ((A + A.T) > 0).astype(float).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(rounds):
        i, j = self_intersections(x, f)
        if i.size == 0:
            return x
        v = np.unique(f[np.concatenate([i, j])])
        x[v] = 0.5 * x[v] + 0.5 * (A[v] @ x) / deg[v, None]
    raise InputError(f"the surface still cuts itself after {rounds} rounds of smoothing")


def _loop_order(edges: np.ndarray) -> np.ndarray:
    """The vertices of one closed loop in order, from its directed edges (each vertex once as a tail)."""
    nxt = dict(zip(edges[:, 0].tolist(), edges[:, 1].tolist()))
    start = int(edges[0, 0])
    order = [start]
    while len(order) <= len(edges):  # a walk along one loop (its length), not over elements
        v = nxt[order[-1]]
        if v == start:
            break
        order.append(v)
    if len(order) != len(edges):
        raise InputError("a boundary loop is not a simple cycle (the surface is not a manifold there)")
    return np.array(order)


def boundary_edges(triangles: np.ndarray) -> np.ndarray:
    """Directed edges used by one triangle, as they run in it."""
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    _, inv, counts = np.unique(np.sort(e, axis=1), axis=0, return_inverse=True, return_counts=True)
    return e[counts[inv.ravel()] == 1]


def boundary_loops(triangles: np.ndarray) -> list[np.ndarray]:
    """The boundary loops of a triangle surface, each an array of vertices in order (the
    direction of the edges in their triangles)."""
    edges = boundary_edges(triangles)
    if not len(edges):
        return []
    n = int(edges.max()) + 1
    G = sp.csr_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, label = connected_components(G + G.T, directed=False)
    lab = label[edges[:, 0]]
    return [_loop_order(edges[lab == k]) for k in np.unique(lab)]
