"""The embedded stylised face: deterministic, shipped = regenerated, a sane mesh that is a face."""

import numpy as np
import pytest

from data_small import make_face as mf
from reference import io, rig


def mesh_edges(tri):
    """Directed edges (F*3, 2) of a triangle list."""
    return np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])


def boundary_loops(tri):
    """Number of boundary loops and the set of boundary edges (undirected)."""
    e = mesh_edges(tri)
    key = np.sort(e, axis=1)
    uniq, counts = np.unique(key, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    parent = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            a = parent[a]
        return a

    for a, b in boundary:
        parent[find(a)] = find(b)
    return len({find(a) for a in boundary.reshape(-1)}), {tuple(b) for b in boundary}


def test_generator_is_deterministic(tmp_path):
    a = io.save(tmp_path / "a.npz", mf.with_anatomy(mf.make_face(17)))
    b = io.save(tmp_path / "b.npz", mf.with_anatomy(mf.make_face(17)))
    assert a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize("name", list(mf.RESOLUTIONS))
def test_shipped_files_equal_fresh_generation(tmp_path, name):
    fresh = io.save(tmp_path / f"face_{name}.npz", mf.with_anatomy(mf.make_face(mf.RESOLUTIONS[name])))
    shipped = io.default_model_path(name)
    if fresh.read_bytes() != shipped.read_bytes():
        old, new = io.load(shipped).arrays, io.load(fresh).arrays
        diff = [k for k in new if k not in old or not np.array_equal(old[k], new[k])]
        pytest.fail(f"data_small/face_{name}.npz differs from a fresh generation in {diff}; "
                    "run `python -m data_small.make_face` and commit the result")


def test_resolution_parameter():
    big = mf.make_face(25)
    assert len(big["neutral"]) > len(mf.make_face(17)["neutral"])
    with pytest.raises(ValueError, match="odd number"):
        mf.make_face(20)


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_mesh_is_sane(name, request):
    m = request.getfixturevalue(name)
    X, tri = m.neutral, m.triangles
    n_vertices = {"tiny": (300, 1000), "small": (2000, 9000)}[name]
    assert n_vertices[0] <= len(X) <= n_vertices[1]
    # consistent winding: no directed edge twice (a flipped neighbour would repeat one)
    e = mesh_edges(tri)
    assert len(np.unique(e, axis=0)) == len(e)
    # manifold: an undirected edge has one or two triangles
    _, counts = np.unique(np.sort(e, axis=1), axis=0, return_counts=True)
    assert counts.max() == 2
    # no degenerate triangles; every normal has a +z part (the front view is an embedding,
    # so the surface neither folds nor flips)
    n = np.cross(X[tri[:, 1]] - X[tri[:, 0]], X[tri[:, 2]] - X[tri[:, 0]])
    area = 0.5 * np.linalg.norm(n, axis=1)
    assert area.min() > 0.1 * np.median(area)
    assert np.all(n[:, 2] > 0.05 * np.linalg.norm(n, axis=1))
    # a disc with one hole, the mouth: two boundary loops, Euler characteristic 0
    loops, _ = boundary_loops(tri)
    assert loops == 2
    n_edges = len(counts)
    assert len(X) - n_edges + len(tri) == 0
    # every vertex is used
    assert len(np.unique(tri)) == len(X)


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_lips_are_separate_surfaces(name, request):
    m = request.getfixturevalue(name)
    X, tri, c = m.neutral, m.triangles, m.curves
    up, lo = c["lip_upper_inner"], c["lip_lower_inner"]
    # the inner lip contours share only the mouth corners
    assert up[0] == lo[0] and up[-1] == lo[-1]
    assert not set(up[1:-1]) & set(lo[1:-1])
    assert {up[0], up[-1]} == {m.landmarks["mouth_corner_L"], m.landmarks["mouth_corner_R"]}
    # no triangle joins the two lips, and the slit edges are boundary edges
    inner_up, inner_lo = set(up[1:-1].tolist()), set(lo[1:-1].tolist())
    joins = [t for t in tri.tolist() if set(t) & inner_up and set(t) & inner_lo]
    assert not joins
    _, boundary = boundary_loops(tri)
    for seq in (up, lo):
        for a, b in zip(seq[:-1], seq[1:]):
            assert tuple(sorted((a, b))) in boundary
    # at rest the lips are apart by a small gap (0.6 mm) in the middle, never crossed
    gap = X[up, 1] - X[lo, 1]
    assert np.all(gap >= 0) and 0.03 < gap.max() < 0.1
    # lip groups are disjoint and lie on their side of the mouth
    g = m.groups
    assert not set(g["lip_upper"]) & set(g["lip_lower"])
    assert X[g["lip_upper"], 1].mean() > X[g["lip_lower"], 1].mean()


def test_jaw_opens_the_mouth_and_pressor_closes_it(small):
    r = rig.Rig.from_model(small)
    c = small.curves
    up, lo = c["lip_upper_inner"][1:-1], c["lip_lower_inner"][1:-1]
    opened = r.evaluate(r.weights(), np.array([0.3, 0, 0, 0, 0, 0]))
    assert (opened[up, 1] - opened[lo, 1]).max() > 1.0  # a centimetre and more
    pressed = r.evaluate(r.weights(AU24=1.0), np.zeros(6))
    assert (pressed[up, 1] - pressed[lo, 1]).min() < 0  # pressed into each other
    middle = np.abs(small.neutral[up, 0]) < 0.7 * small.neutral[c["lip_upper_inner"][-1], 0]
    assert r.jaw_weights[up[middle]].max() < 0.05 and r.jaw_weights[lo[middle]].min() > 0.95


def test_blendshapes_are_named_local_and_mirrored(small):
    names = list(small.blendshape_names)
    for au in ("AU1", "AU2_L", "AU4", "AU6", "AU10", "AU12_L", "AU12_R", "AU15_L", "AU15_R",
               "AU17", "AU18", "AU20", "AU22", "AU24", "AU26"):
        assert au in names
    assert len(names) >= 16
    B = small.blendshape_deltas
    mag = np.linalg.norm(B, axis=2)  # (K, V)
    for k, name in enumerate(names):
        assert 0.05 < mag[k].max() < 1.5, name  # a plausible size in cm
        assert np.mean(mag[k] > 0.1 * mag[k].max()) < 0.4, f"{name} is not local"
    # pairs _L/_R are mirror images across x = 0 (the grid is symmetric)
    X = small.neutral
    mirror = np.lexsort((X[:, 2], X[:, 1], X[:, 0]))
    ref = np.lexsort((X[:, 2], X[:, 1], -X[:, 0]))
    partner = np.empty(len(X), int)
    partner[mirror] = ref
    np.testing.assert_allclose(X[partner] * [-1, 1, 1], X, atol=1e-8)
    for left in [n for n in names if n.endswith("_L")]:
        L, R = B[names.index(left)], B[names.index(left[:-2] + "_R")]
        np.testing.assert_allclose(L[partner] * [-1, 1, 1], R, atol=1e-8)
        assert X[np.argmax(np.linalg.norm(L, axis=1)), 0] > 0  # _L acts on the subject's left, +x


def test_landmarks_and_albedo_look_like_a_face(small):
    X, lm, a = small.neutral, small.landmarks, small.albedo
    assert X[lm["nose_tip"], 2] > np.percentile(X[:, 2], 99)  # the nose sticks out
    heights = [X[lm[k], 1] for k in ("chin", "mouth_corner_L", "nose_tip", "eye_inner_L", "brow_inner_L")]
    assert np.all(np.diff(heights) > 0), heights  # chin < mouth corner < nose tip < eye < brow
    for s, sign in (("L", 1), ("R", -1)):
        for part in ("eye_outer", "mouth_corner", "brow_outer", "cheek"):
            assert sign * X[lm[f"{part}_{s}"], 0] > 0.5
    skin = a[lm["forehead"]]
    lips = a[small.groups["lip_upper"]].mean(axis=0)
    assert lips[0] - lips[1] > skin[0] - skin[1] + 0.1  # redder lips
    assert a[lm["brow_mid_L"]].sum() < 0.8 * skin.sum()  # darker brows
    for name in ("eye_upper_L", "eye_lower_R", "lip_upper_outer", "lip_lower_outer"):
        assert len(small.curves[name]) >= 3


@pytest.mark.parametrize("name", ["tiny", "small"])
def test_jaw_weights_are_smooth_away_from_the_slit(name, request):
    m = request.getfixturevalue(name)
    w, tri, X = m.jaw_weights, m.triangles, m.neutral
    e = np.unique(np.sort(mesh_edges(tri), axis=1), axis=0)
    # no edge crosses the slit, so the weights change gently along every edge: at most 0.8 per
    # cm (a transition spread over more than a centimetre) except next to the mouth corners,
    # where the weight goes from 0 (upper lip) to 1 (lower lip) around a single point
    slope = np.abs(w[e[:, 0]] - w[e[:, 1]]) / np.linalg.norm(X[e[:, 0]] - X[e[:, 1]], axis=1)
    corners = X[[m.landmarks["mouth_corner_L"], m.landmarks["mouth_corner_R"]]]
    near = np.linalg.norm(X[e[:, 0]][:, None] - corners[None], axis=2).min(axis=1) < 0.6
    assert near.mean() < 0.03
    assert slope[~near].max() < 0.8
    assert slope.max() < 1.5
    assert w[m.landmarks["chin"]] == pytest.approx(1.0)
    assert w[m.landmarks["forehead"]] == pytest.approx(0.0)
    assert 0.2 < w[m.landmarks["mouth_corner_L"]] < 0.8
