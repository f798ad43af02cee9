"""The shared geometry: segment-triangle crossings, self-intersections, untangling."""

import numpy as np
import scipy.sparse as sp
import trimesh

from reference import geometry


def test_segment_crosses_a_triangle_only_through_its_interior():
    a, b, c = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])
    cross = geometry.segments_cross_triangles
    assert cross(np.array([[0.2, 0.2, -1.0]]), np.array([[0, 0, 2.0]]), a, b, c)[0]
    assert not cross(np.array([[0.2, 0.2, -1.0]]), np.array([[0, 0, 0.5]]), a, b, c)[0]  # stops short
    assert not cross(np.array([[0.8, 0.8, -1.0]]), np.array([[0, 0, 2.0]]), a, b, c)[0]  # beside it
    assert not cross(np.array([[0.0, 0.0, -1.0]]), np.array([[0, 0, 2.0]]), a, b, c)[0]  # through a corner


def test_self_intersections_of_a_sphere_pushed_through_itself():
    s = trimesh.creation.icosphere(subdivisions=2)
    x, f = np.array(s.vertices), np.array(s.faces)
    assert geometry.self_intersections(x, f)[0].size == 0
    top = np.argmax(x[:, 2])
    x[top] = [0.05, 0.02, -1.3]  # the north pole pushed out through the south (off-axis: in general position)
    i, j = geometry.self_intersections(x, f)
    assert i.size > 0
    touched = np.isin(f[np.concatenate([i, j])], top).any(axis=1)
    assert touched.any()  # the pairs involve the pushed vertex's triangles


def test_untangle_separates_a_small_fold():
    s = trimesh.creation.icosphere(subdivisions=3)
    x, f = np.array(s.vertices), np.array(s.faces)
    top = np.argmax(x[:, 2])
    ring = np.unique(f[np.any(f == top, axis=1)])
    ring = ring[ring != top]
    x[top] += 3.0 * (x[ring[0]] - x[top]) - [0.0, 0.0, 0.05]  # folded over its neighbours
    assert geometry.self_intersections(x, f)[0].size > 0
    y = geometry.untangle(x, f)
    assert geometry.self_intersections(y, f)[0].size == 0
    moved = np.linalg.norm(y - x, axis=1)
    assert moved.max() < 0.3 and 0 < (moved > 0).sum() < 20  # a local repair


def test_boundary_loops_of_a_sphere_with_two_holes():
    s = trimesh.creation.icosphere(subdivisions=2)
    x, f = np.array(s.vertices), np.array(s.faces)
    north, south = np.argmax(x[:, 2]), np.argmin(x[:, 2])
    open_f = f[~np.isin(f, [north, south]).any(axis=1)]  # two fans removed: two holes
    loops = geometry.boundary_loops(open_f)
    valence = sorted(int(np.any(f == v, axis=1).sum()) for v in (north, south))
    assert sorted(len(l) for l in loops) == valence
    edges = {tuple(e) for e in geometry.boundary_edges(open_f)}
    for loop in loops:  # consecutive vertices are boundary edges, in their triangles' direction
        assert all((a, b) in edges for a, b in zip(loop, np.roll(loop, -1)))
    assert geometry.boundary_loops(f) == []


def test_element_block_pattern_is_the_scalar_assembly_of_the_element_blocks():
    """The block pattern (built from vertex pairs) gives the matrix that a COO assembly of every
    scalar entry gives, in canonical CSR form (sorted, no duplicates), for tets and triangles."""
    from reference.geometry import ElementBlockPattern

    rng = np.random.default_rng(3)
    for m, d, N in ((4, 3, 40), (3, 2, 25)):
        el = np.array([rng.choice(N - 5, m, replace=False) for _ in range(70)])  # 5 vertices in no element
        vals = rng.standard_normal((len(el), d, d, m, m))
        pattern = ElementBlockPattern(el, N, d)
        A = pattern.matrix(vals)
        i = np.arange(d)
        rows = np.broadcast_to(d * el[:, None, None, :, None] + i[:, None, None, None], vals.shape)
        cols = np.broadcast_to(d * el[:, None, None, None, :] + i[:, None, None], vals.shape)
        ref = sp.coo_matrix((vals.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(d * N, d * N)).tocsr()
        A.check_format(full_check=True)
        assert A.has_canonical_format and A.shape == ref.shape
        assert A.nnz == ref.nnz == pattern.nnz
        assert abs(A - ref).max() < 1e-13


def test_element_block_pattern_adds_a_few_entries_in_place():
    """``pattern.add(A, B)`` is ``A + B``: entries on the pattern added into ``A.data``, the
    others (here a coupling of two vertices in no common element) by a sparse sum."""
    from reference.geometry import ElementBlockPattern

    rng = np.random.default_rng(5)
    el = np.array([[0, 1, 2, 3], [1, 2, 3, 4], [5, 6, 7, 8]])
    pattern = ElementBlockPattern(el, 9)
    vals = rng.standard_normal((3, 3, 3, 4, 4))
    B = sp.csr_matrix(([2.0, -1.0, 0.5, 4.0], ([0, 4, 14, 3], [0, 13, 14, 25])), shape=(27, 27))  # (1, 8) is off
    ref = (pattern.matrix(vals) + B).toarray()
    out = pattern.add(pattern.matrix(vals), B)
    assert np.abs(out.toarray() - ref).max() < 1e-14 and out.nnz == pattern.nnz + 1
    on = sp.csr_matrix(([2.0, 0.5], ([0, 14], [0, 14])), shape=(27, 27))
    out = pattern.add(pattern.matrix(vals), on)
    assert out.nnz == pattern.nnz and np.abs(out.toarray() - (pattern.matrix(vals) + on).toarray()).max() < 1e-14
