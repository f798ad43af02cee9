"""Geometry that several rooms need, written once; imports nothing of the package but its errors.

The small helpers of every mesh module:

* :func:`skew`: the cross-product matrix ``[v]_x`` (batched);
* :func:`tet_gradients`: the gradients of a tet's barycentric (hat) functions, and its volume;
* :func:`mesh_edges`, :func:`vertex_adjacency`: the edges and the vertex graph of a triangle mesh;
* :func:`vertex_normals`: area-weighted unit vertex normals;
* :func:`closest_on_polyline`: the closest point of a polyline (any dimension);
* :class:`CSRPattern`: a sparse pattern built once, filled by one ``bincount`` per assembly;
* :class:`ElementBlockPattern`: the same for a matrix of ``d x d`` vertex blocks assembled from
  elements (the stiffness), built from the element's vertex pairs, not its scalar entries;

and the surface tools of the volumetric builder:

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

__all__ = ["skew", "vertex_dofs", "tet_gradients", "mesh_edges", "vertex_adjacency", "graph_laplacian", "summed_face_normals",
           "vertex_normals", "closest_on_polyline",
           "CSRPattern", "ElementBlockPattern", "segments_cross_triangles", "self_intersections", "untangle",
           "boundary_edges", "boundary_loops"]

# ----------------------------------------------------------------------------- small helpers
def skew(v) -> np.ndarray:
    """The cross-product matrix ``[v]_x`` with ``[v]_x w = v x w``, shape ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def vertex_dofs(vertices) -> np.ndarray:
    """The degrees of freedom of ``vertices`` in a flattened ``(N, 3)`` array: ``3 v + axis``, in
    vertex order, shape ``(3 len(vertices),)`` (the row index convention of every Hessian here)."""
    v = np.asarray(vertices, dtype=np.int64).reshape(-1)
    return (3 * v[:, None] + np.arange(3)).reshape(-1)


def tet_gradients(X: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gradients of the four barycentric (hat) functions of every tet, and the volumes.

    With the edge matrix ``D`` whose rows are ``x_i - x_0`` (i = 1, 2, 3), the hat functions
    satisfy ``D grad phi_i = e_i``, so ``grad phi_1..3`` are the columns of ``D^-1`` and
    ``grad phi_0 = -(grad phi_1 + grad phi_2 + grad phi_3)``.

    Parameters
    ----------
    X : ndarray, shape (N, 3)
    tets : ndarray, shape (T, 4)

    Returns
    -------
    G : ndarray, shape (T, 4, 3)
        ``G[t, a] = grad phi_a`` on tet ``t``.
    vol : ndarray, shape (T,)
        Signed volumes ``det(D) / 6``.

    Raises
    ------
    InputError
        If a tet has non-positive volume (inverted or degenerate), naming the first ones.
    """
    X = np.asarray(X, dtype=float)
    tets = np.asarray(tets, dtype=np.int64)
    D = X[tets[:, 1:]] - X[tets[:, :1]]  # (T, 3, 3): row i is x_{i+1} - x_0
    vol = np.linalg.det(D) / 6.0
    scale = np.max(np.abs(D), axis=(1, 2)) ** 3
    bad = np.flatnonzero(vol <= 1e-14 * scale)
    if bad.size:
        raise InputError(f"{bad.size} tet(s) with non-positive volume (inverted or degenerate), "
                         f"first {bad[:5].tolist()} with volumes {vol[bad[:5]].tolist()}")
    Dinv = np.linalg.inv(D)  # (T, 3, 3): column i is grad phi_{i+1}
    G = np.empty((len(tets), 4, 3))
    G[:, 1:] = np.transpose(Dinv, (0, 2, 1))
    G[:, 0] = -G[:, 1:].sum(axis=1)
    return G, vol


def mesh_edges(triangles) -> np.ndarray:
    """The unique undirected edges ``(E, 2)`` of a triangle mesh, each as ``(i, k)`` with ``i < k``."""
    tri = np.asarray(triangles)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def vertex_adjacency(triangles, n_vertices: int) -> sp.csr_matrix:
    """The vertex graph ``A (V, V)`` of a triangle mesh: 1 where two vertices share an edge."""
    e = mesh_edges(triangles)
    A = sp.csr_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n_vertices, n_vertices))
    return A


def graph_laplacian(triangles, n_vertices: int) -> sp.csr_matrix:
    """The graph Laplacian ``L = D - A`` (V, V) of a triangle mesh's edges: ``A`` the vertex
    adjacency (:func:`vertex_adjacency`), ``D`` its degrees, so ``u^T L u = sum_edges (u_i - u_k)^2``
    and ``(L u)_i / D_ii`` is ``u_i`` minus the mean of its neighbours."""
    A = vertex_adjacency(triangles, n_vertices)
    return (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()


def summed_face_normals(x, triangles) -> np.ndarray:
    """Per vertex the sum of its faces' twice-area normals ``c_f = (x_1 - x_0) x (x_2 - x_0)``,
    ``(V, 3)`` (unnormalised; the renderer differentiates it, :mod:`reference.render`)."""
    x, tri = np.asarray(x, dtype=float), np.asarray(triangles, dtype=np.int64)
    c = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])
    weights = np.broadcast_to(c[:, None, :], tri.shape + (3,)).reshape(-1)  # c_f at each corner
    return np.bincount(vertex_dofs(tri), weights=weights, minlength=x.size).reshape(-1, 3)


def vertex_normals(x, triangles) -> np.ndarray:
    """Unit vertex normals: the normalised sums of the adjacent faces' area-weighted normals
    (:func:`summed_face_normals`), shape (V, 3) (zero rows for vertices in no triangle)."""
    n = summed_face_normals(x, triangles)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(norm > 0, norm, 1.0)


def closest_on_polyline(points, polyline) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point ``(P, d)`` the closest point of the polyline ``(n, d)`` (any dimension ``d``):
    its segment ``k (P,)``, the parameter ``s (P,)`` in [0, 1] of the point
    ``(1 - s) polyline[k] + s polyline[k + 1]``, and the distance ``(P,)``."""
    points, poly = np.asarray(points, dtype=float), np.asarray(polyline, dtype=float)
    a, d = poly[:-1], poly[1:] - poly[:-1]  # (S, d)
    s = np.einsum("psi,si->ps", points[:, None, :] - a[None], d) / np.maximum(np.einsum("si,si->s", d, d), 1e-300)
    s = np.clip(s, 0.0, 1.0)  # (P, S)
    dist2 = np.sum((points[:, None, :] - (a[None] + s[..., None] * d[None])) ** 2, axis=2)
    # ties (a point nearest to the vertex two segments share) go to the first segment, also when
    # rounding makes one of the equal distances a bit smaller: the answer must not depend on
    # the last bit of a product, which differs between numpy builds
    best = dist2.min(axis=1, keepdims=True)
    k = np.argmax(dist2 <= best * (1.0 + 1e-12) + 1e-300, axis=1)
    rows = np.arange(len(points))
    return k, s[rows, k], np.sqrt(dist2[rows, k])


class CSRPattern:
    """A CSR sparsity pattern built once from (row, col) pairs, repeats allowed: ``matrix(values)``
    sums the values of repeated pairs into it (one ``bincount``, no new COO matrix per assembly).

    ``slot[i]`` is the position in ``data`` that pair ``i`` adds to."""

    def __init__(self, rows, cols, shape):
        key = np.asarray(rows, dtype=np.int64) * shape[1] + np.asarray(cols, dtype=np.int64)
        unique, self.slot = np.unique(key, return_inverse=True)
        r, c = np.divmod(unique, shape[1])
        # the index dtype SciPy keeps (int32 while it fits), so every matrix shares these arrays
        index = np.int32 if max(len(unique), *shape) < 2 ** 31 - 1 else np.int64
        self.indptr = np.searchsorted(r, np.arange(shape[0] + 1)).astype(index)
        self.indices = c.astype(index)
        self.shape = tuple(shape)
        self.nnz = len(unique)

    def matrix(self, values, slot=None) -> sp.csr_matrix:
        """The matrix with ``values`` added at the pairs (or at ``slot`` given in their order)."""
        data = np.bincount(self.slot if slot is None else slot, weights=np.asarray(values).reshape(-1),
                           minlength=self.nnz)
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)


class ElementBlockPattern:
    """The CSR pattern of a matrix assembled from dense element blocks, built once.

    Element ``e`` with vertices ``v_0 .. v_{m-1}`` (a row of ``elements (E, m)``) adds its
    ``(m d) x (m d)`` block at rows ``d v_a + i`` and columns ``d v_b + k``.  The same pattern
    as :class:`CSRPattern` of those ``E (m d)^2`` pairs, found from the ``E m^2`` vertex pairs
    instead: at the paper's scale (1.47M tets, ``d = 3``) that is 24M keys to sort instead of
    212M (the scalar path needed 13.9 GB there).  In the matrix every vertex block ``(v, w)`` is
    present as a whole, so the place of entry ``(d v + i, d w + k)`` in CSR ``data`` is

        9 s_v + 3 n_v i + 3 r_vw + k        (d = 3; in general d^2 s_v + d n_v i + d r_vw + k)

    with ``s_v`` the number of blocks in the block rows before ``v``, ``n_v`` the blocks in
    row ``v`` and ``r_vw`` the rank of ``w`` among them.

    ``slot`` sends each element entry, in the order ``(e, i, k, a, b)``, to its place;
    :meth:`matrix` sums values given in that order.  ``elements`` may also be a list of element
    arrays of their own widths (the union pattern of a problem's terms: the flesh's tets and the
    tracks' vertices), ``slots`` one per array and :meth:`matrix` a list of their values.
    """

    def __init__(self, elements, n_vertices: int, dim: int = 3):
        # one element array, or several of their own widths (a problem's terms: tets, track vertices)
        groups = [np.asarray(e, dtype=np.int64) for e in (elements if isinstance(elements, (list, tuple))
                                                          else [elements])]
        N, d = int(n_vertices), int(dim)
        keys = [np.repeat(el, el.shape[1], axis=1).reshape(-1) * N + np.tile(el, (1, el.shape[1])).reshape(-1)
                for el in groups]  # (E m m,) each, in (e, a, b)
        unique, block = np.unique(np.concatenate(keys), return_inverse=True)  # blocks sorted by (row, column)
        row_v, col_v = np.divmod(unique, N)
        start = np.searchsorted(row_v, np.arange(N + 1))  # first block of each block row
        count = np.diff(start)
        rank = np.arange(len(unique)) - start[row_v]
        base, step = d * d * start[row_v] + d * rank, d * count[row_v]  # per block: its (i=0, k=0) place, row step
        nnz = d * d * len(unique)
        index = np.int32 if max(nnz, d * N) < 2 ** 31 - 1 else np.int64
        ik = np.arange(d)
        self.indptr = (d * d * start[:-1, None] + d * count[:, None] * ik).reshape(-1)
        self.indptr = np.append(self.indptr, nnz).astype(index)
        self.indices = np.empty(nnz, index)
        self.indices[(base[:, None, None] + step[:, None, None] * ik[:, None] + ik).reshape(-1)] = \
            np.broadcast_to(d * col_v[:, None, None] + ik, (len(unique), d, d)).reshape(-1)
        self.slots, first = [], 0
        for el in groups:
            E, m = el.shape
            B = block[first:first + E * m * m].reshape(E, m, m)
            first += E * m * m
            base_e, step_e = base[B], step[B]  # (E, m, m)
            slot = np.empty((E, d, d, m, m), np.int64)
            for i in range(d):  # d^2 fills (not a loop over elements): one (E, m, m) array at a time
                for k in range(d):
                    np.multiply(step_e, i, out=slot[:, i, k])
                    slot[:, i, k] += base_e + k
            self.slots.append(slot.reshape(-1))
        self.slot = self.slots[0]
        self.shape, self.nnz = (d * N, d * N), nnz
        self._keys = None  # the sorted (row, column) keys of the pattern, made by the first add()

    def matrix(self, values) -> sp.csr_matrix:
        """The matrix with the element entries ``values`` (order ``(e, i, k, a, b)``) summed in;
        for a pattern of several element arrays, a list of their values in the same order."""
        parts = values if isinstance(values, (list, tuple)) else [values]
        if len(parts) != len(self.slots):
            raise InputError(f"ElementBlockPattern.matrix: expected values of {len(self.slots)} element array(s), "
                             f"got {len(parts)}")
        data = np.bincount(self.slots[0], weights=np.asarray(parts[0]).reshape(-1), minlength=self.nnz)
        for slot, v in zip(self.slots[1:], parts[1:]):
            data += np.bincount(slot, weights=np.asarray(v).reshape(-1), minlength=self.nnz)
        return sp.csr_matrix((data, self.indices, self.indptr), shape=self.shape)

    def add(self, A: sp.csr_matrix, B) -> sp.csr_matrix:
        """``A + B`` for ``A`` on this pattern (a :meth:`matrix`) and a sparse ``B`` with few
        entries (tracks, contacts): ``B``'s entries that fall on the pattern are added into
        ``A.data`` in place (``A`` is changed), the others by SciPy's sum.  The same matrix as
        ``A + B`` without a merge of the whole pattern, which cost 0.46 of a 3.3 s stiffness at
        150k tets."""
        B = sp.coo_matrix(B)
        if B.nnz == 0:
            return A
        if self._keys is None:
            rows = np.repeat(np.arange(self.shape[0], dtype=np.int64), np.diff(self.indptr))
            self._keys = rows * self.shape[1] + self.indices
        key = B.row.astype(np.int64) * self.shape[1] + B.col
        pos = np.minimum(np.searchsorted(self._keys, key), self.nnz - 1)
        on = self._keys[pos] == key
        A.data += np.bincount(pos[on], weights=B.data[on], minlength=self.nnz)
        if on.all():
            return A
        off = ~on
        return (A + sp.csr_matrix((B.data[off], (B.row[off], B.col[off])), shape=self.shape)).tocsr()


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
    A = vertex_adjacency(f, len(x))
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
