"""Sec. 4, 8.1: the volumetric model built from a surface rig (stylised tiny/small and ICT)."""

import numpy as np
import pytest

from reference import anatomy, builder, geometry, io, rig
from reference import gradcheck as gc


@pytest.fixture(scope="module", params=["tiny", "small", "ict"])
def built(request):
    """(surface model, anatomy): the shipped anatomy of tiny and small, a fresh build of ICT."""
    if request.param == "ict":
        return request.getfixturevalue("ict"), request.getfixturevalue("ict_anatomy")
    model = request.getfixturevalue(request.param)
    return model, anatomy.Anatomy.from_model(model)


def faces_of(tets):
    """The four faces of every tet, oriented outward (as seen from outside the tet)."""
    return np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]], tets[:, [0, 2, 1]]])


def test_tets_positive_not_degenerate_and_conforming(built):
    model, a = built
    G, vol = geometry.tet_gradients(a.X, a.tets)  # raises on inverted tets
    P = a.X[a.tets]
    longest = np.linalg.norm(P[:, [0, 0, 0, 1, 1, 2]] - P[:, [1, 2, 3, 2, 3, 3]], axis=2).max(axis=1)
    assert np.all(vol >= builder.SLIVER * longest ** 3)
    # conforming: a face is shared by at most two tets, and then with opposite orientations
    f = faces_of(a.tets)
    key = np.sort(f, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    assert counts.max() <= 2
    assert len(np.unique(f, axis=0)) == len(f)  # an oriented face never appears twice
    # the skin: first V vertices, equal to the neutral, and every one of them in a tet
    V = len(model.neutral)
    np.testing.assert_array_equal(a.X[:V], model.neutral)
    np.testing.assert_array_equal(a.surface_embedding() @ a.X, model.neutral)
    assert len(np.unique(a.tets)) == len(a.X)
    q = a.quality()
    assert q.min_volume > 0 and 0 < q.min_dihedral < 90 < q.max_dihedral < 180 and q.mean_aspect < 5
    assert a.dropped_tets <= 0.005 * len(a.tets)


def test_quality_of_a_regular_tet():
    X = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1.0]])
    q = anatomy.tet_quality(X, np.array([[0, 1, 2, 3]]))
    assert q.max_aspect == pytest.approx(1.0)
    assert q.min_dihedral == pytest.approx(np.degrees(np.arccos(1 / 3)))
    assert q.max_volume == pytest.approx(8 / 3)


def test_muscles_have_tets_vertices_and_curves(built):
    model, a = built
    names = a.muscle_names
    assert len(names) >= 12
    for required in ("frontalis_L", "zygomaticus_major_L", "zygomaticus_major_R", "orbicularis_oris_upper",
                     "orbicularis_oris_lower", "mentalis", "depressor_anguli_oris_R"):
        assert required in names
    free = np.ones(len(a.X), bool)
    free[a.constrained] = False
    C = a.curve_points()
    o = a.muscles.curve_offsets
    for m, name in enumerate(names):
        mm = a.muscle(name)
        assert len(mm["tets"]) > 0 and len(mm["vertices"]) > 0, name
        assert np.all(free[mm["vertices"]]), f"{name}: I_m must be free vertices"
        np.testing.assert_allclose(np.linalg.norm(mm["fibres"], axis=1), 1.0, atol=1e-9)
        assert np.all(mm["curve_bary"] >= 0) and np.allclose(mm["curve_bary"].sum(axis=1), 1)
        assert set(mm["curve_tets"]) <= set(mm["tets"]), f"{name}: the curve runs inside the muscle"
        curve = C[o[m]:o[m + 1]]
        length = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
        assert length > 0.5 and length == pytest.approx(mm["rest_length"], rel=1e-6), name
        assert 0 < mm["full_length"] < mm["rest_length"]
    # left and right muscles lie on their sides of the face
    for name in names:
        if name.endswith(("_L", "_R")):
            sign = 1 if name.endswith("_L") else -1
            assert sign * a.X[a.muscle(name)["vertices"], 0].mean() > 0, name


def test_fibres_follow_the_curve(small):
    a = anatomy.Anatomy.from_model(small)
    mm = a.muscle("zygomaticus_major_L")
    C = a.curve_points()[a.muscles.curve_offsets[2]:a.muscles.curve_offsets[3]]
    axis = (C[-1] - C[0]) / np.linalg.norm(C[-1] - C[0])
    assert np.abs(mm["fibres"] @ axis).mean() > 0.9  # a nearly straight muscle


def test_constraints_are_rigid_with_their_bone(built):
    model, a = built
    V = len(model.neutral)
    assert np.all(a.constrained >= V)  # never a skin vertex
    j = np.array([0.25, 0.05, -0.03, 0.1, -0.2, 0.05])
    XC = a.constrained_positions(j)
    jaw, cranium = a.bone == 1, a.bone == 0
    assert jaw.sum() > 10 and cranium.sum() > 10
    np.testing.assert_array_equal(XC[cranium], a.X[a.constrained[cranium]])
    R, t = rig.jaw_transform(j, a.jaw_pivot)
    np.testing.assert_allclose(XC[jaw], a.X[a.constrained[jaw]] @ R.T + t, atol=1e-12)
    # the jaw-bound vertices are those whose skin vertex follows the jaw
    assert a.jaw_weights[a.constrained[jaw]].mean() > a.jaw_weights[a.constrained[cranium]].mean() + 0.5
    # the lips are free: no constrained vertex under the middle of the mouth
    mid = model.landmarks["upper_lip_mid"]
    d = np.linalg.norm(a.X[a.constrained] - model.neutral[mid], axis=1)
    assert d.min() > 0.5


def test_constrained_jacobian_fd(tiny):
    a = anatomy.Anatomy.from_model(tiny)
    j = np.array([0.3, -0.1, 0.05, 0.2, 0.0, -0.1])
    res = gc.check_jacobian(lambda jj: a.constrained_positions(jj), a.constrained_jacobian(j), j, tol=1e-8)
    assert res.ok, str(res)


def test_blended_bone_vertices_follow_both_bones_and_their_derivative(tiny):
    """A constrained vertex with the jaw's share ``s`` between 0 and 1 moves by the blend
    ``(1 - s) X + s (R X + t)``; its derivative in the jaw is ``s`` times the rigid one."""
    import dataclasses

    a = anatomy.Anatomy.from_model(tiny)
    s = np.random.default_rng(0).uniform(0.05, 0.95, len(a.constrained))
    s[:5], s[5:10] = 0.0, 1.0  # some rigid ones among them
    b = dataclasses.replace(a, bone=s)
    j = np.array([0.3, -0.1, 0.05, 0.2, 0.0, -0.1])
    R, t = rig.jaw_transform(j, a.jaw_pivot)
    X0 = a.X[a.constrained]
    XC = b.constrained_positions(j)
    np.testing.assert_allclose(XC, (1 - s[:, None]) * X0 + s[:, None] * (X0 @ R.T + t), atol=1e-12)
    np.testing.assert_array_equal(XC[:5], X0[:5])  # the cranium's exactly at rest
    np.testing.assert_array_equal(XC[5:10], X0[5:10] @ R.T + t)  # the jaw's exactly rigid
    assert np.linalg.norm(XC[10:] - X0[10:], axis=1).min() > 1e-4  # the blended ones move
    J = b.constrained_jacobian(j)
    res = gc.check_jacobian(lambda jj: b.constrained_positions(jj), J, j, tol=1e-8)
    assert res.ok, str(res)
    # the check can fail: the rigid rule's derivative (the blended share rounded to a bone) is wrong
    rounded = dataclasses.replace(a, bone=np.round(s)).constrained_jacobian(j)
    assert not gc.check_jacobian(lambda jj: b.constrained_positions(jj), rounded, j, tol=1e-8).ok


def test_volume_skinning_weights(built):
    model, a = built
    V = len(model.neutral)
    np.testing.assert_allclose(a.jaw_weights[:V], model.jaw_weights, atol=1e-9)
    assert a.jaw_weights.min() >= 0 and a.jaw_weights.max() <= 1
    # under the chin the flesh follows the jaw, under the forehead it does not
    below = a.X[:, None, :] - model.neutral[[model.landmarks["chin"], model.landmarks["nasion"]]][None]
    near = np.argmin(np.linalg.norm(below, axis=2)[V:], axis=0) + V  # nearest deep vertices
    assert a.jaw_weights[near[0]] > 0.8 and a.jaw_weights[near[1]] < 0.2


def test_volume_weights_are_harmonic(tiny):
    """The stored weights are the harmonic extension of the skin weights (Sec. 8.1), clamped to
    [0, 1] where the discrete maximum principle fails on non-Delaunay tets."""
    a = anatomy.Anatomy.from_model(tiny)
    V = a.n_skin
    u = a.poisson_solver.solve(tiny.jaw_weights)
    r = a.laplacian @ u
    assert np.abs(r[V:]).max() < 1e-10 * np.abs(a.laplacian).max()  # zero flux off the skin
    np.testing.assert_allclose(a.jaw_weights, np.clip(u, 0, 1), atol=1e-8)
    assert np.mean((u < -1e-6) | (u > 1 + 1e-6)) < 0.02  # the clamp touches only a few vertices


def test_ict_build_is_sensible(ict, ict_anatomy):
    a = ict_anatomy
    assert len(a.tets) > 50_000 and a.n_skin == len(ict.neutral)
    assert a.dropped_tets < 0.005 * len(a.tets)


def flipped(model, t=10):
    arrays = {k: v.copy() for k, v in model.arrays.items()}
    arrays["triangles"][t] = arrays["triangles"][t][[0, 2, 1]]
    return io.FaceModel(arrays, source="flipped")


def test_bad_input_is_named(tiny):
    with pytest.raises(ValueError, match="inconsistent winding"):
        builder.build(flipped(tiny))
    arrays = {k: v.copy() for k, v in tiny.arrays.items()}
    arrays["neutral"][3, 0] = np.nan
    with pytest.raises(io.ModelFormatError, match="'neutral' has a non-finite value"):
        builder.build(io.FaceModel(arrays))
    arrays = {k: v.copy() for k, v in tiny.arrays.items()}
    arrays["landmark_vertices"][0] = 10 ** 6
    with pytest.raises(io.ModelFormatError, match="'landmark_vertices' has vertex indices outside"):
        builder.build(io.FaceModel(arrays))
    with pytest.raises(KeyError, match="unknown muscle 'buccinator_X'"):
        builder.build(tiny, muscles=["mentalis", "buccinator_X"])
    spec = builder.MuscleSpec("nasalis", ({"nose_wing_L": 1.0}, {"nose_tip": 1.0}))
    with pytest.raises(KeyError, match="muscle 'nasalis' needs landmark"):
        builder.build(tiny, muscles=[spec])
    bad = builder.MuscleSpec("odd", ({"chin": 0.5}, {"nose_tip": 1.0}))
    with pytest.raises(ValueError, match="must sum to 1"):
        builder.build(tiny, muscles=[bad])


def test_model_without_volume_is_refused(tmp_path, tiny):
    surface = {k: v for k, v in tiny.arrays.items() if not k.startswith(("flesh_", "muscle_"))}
    m = io.load(io.save(tmp_path / "s.npz", surface))
    assert not m.has_volume and tiny.has_volume
    with pytest.raises(io.ModelFormatError, match="no volumetric part"):
        anatomy.Anatomy.from_model(m)


def test_volume_validation_names_the_field(tiny):
    a = {k: v.copy() for k, v in tiny.arrays.items()}
    a["flesh_tets"][0] = a["flesh_tets"][0][[0, 2, 1, 3]]
    with pytest.raises(io.ModelFormatError, match="'flesh_tets' has 1 inverted"):
        io.validate(a)
    a = {k: v.copy() for k, v in tiny.arrays.items()}
    a["muscle_fibres"][0] *= 2
    with pytest.raises(io.ModelFormatError, match="'muscle_fibres' must hold unit vectors"):
        io.validate(a)
    a = {k: v.copy() for k, v in tiny.arrays.items()}
    a["flesh_vertices"][0] += 1e-3
    with pytest.raises(io.ModelFormatError, match="must start with the V skin vertices"):
        io.validate(a)
    a = {k: v for k, v in tiny.arrays.items() if k != "muscle_curve_bary"}
    with pytest.raises(io.ModelFormatError, match="'muscle_curve_bary'.*all or nothing"):
        io.validate(a)
    a = {k: v.copy() for k, v in tiny.arrays.items()}
    a["muscle_full_length"][2] = a["muscle_rest_length"][2] * 1.1
    with pytest.raises(io.ModelFormatError, match="0 < L1 < L0"):
        io.validate(a)


def test_locate_points_round_trip(small):
    a = anatomy.Anatomy.from_model(small)
    rng = np.random.default_rng(0)
    t = rng.integers(0, len(a.tets), 50)
    w = rng.dirichlet(np.ones(4), 50)
    p = np.einsum("pa,pad->pd", w, a.X[a.tets[t]])
    tt, ww = anatomy.locate_points(a.X, a.tets, p)
    np.testing.assert_allclose(np.einsum("pa,pad->pd", ww, a.X[a.tets[tt]]), p, atol=1e-10)
    with pytest.raises(ValueError, match="outside the tet mesh"):
        anatomy.locate_points(a.X, a.tets, np.array([[0.0, 0.0, 100.0]]))


def test_muscle_volume_counts_each_tet_once_and_scales_as_a_volume(tiny):
    a = anatomy.Anatomy.from_model(tiny)
    lips = np.unique(np.concatenate([a.muscle(n)["tets"] for n in a.muscle_names if n.startswith("orbicularis_oris")]))
    P = a.X[a.tets[lips]]
    expected = np.sum(np.linalg.det(np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1)))) / 6.0
    assert a.muscle_volume(a.X) == pytest.approx(expected, rel=1e-12) and expected > 0
    assert a.muscle_volume(1.1 * a.X) == pytest.approx(1.331 * expected, rel=1e-12)
    both = a.muscle_volume(a.X, "orbicularis_oris_upper") + a.muscle_volume(a.X, "orbicularis_oris_lower")
    assert both >= a.muscle_volume(a.X) - 1e-12  # overlapping muscles are not counted twice in the union


def test_tet_quality_refuses_inverted_tets_naming_them(tiny):
    from reference.constitutive import InvertedElementError

    a = anatomy.Anatomy.from_model(tiny)
    tets = a.tets.copy()
    tets[[3, 7]] = tets[[3, 7]][:, [0, 2, 1, 3]]  # two tets turned inside out
    with pytest.raises(InvertedElementError, match=r"2 inverted element\(s\).*first \[3, 7\]") as err:
        anatomy.tet_quality(a.X, tets)
    assert err.value.elements.tolist() == [3, 7]
    assert anatomy.tet_quality(a.X, a.tets).min_volume > 0


def test_skin_triangles_and_depth(tiny):
    a = anatomy.Anatomy.from_model(tiny)
    tri = a.skin_triangles()
    # the skin of the tet mesh is the model's skin surface, triangle for triangle
    assert {tuple(t) for t in np.sort(tri, axis=1)} == {tuple(t) for t in np.sort(tiny.triangles, axis=1)}
    depth = a.skin_depth()
    assert depth.shape == (len(a.tets),) and depth.min() > 0
    on_skin = (a.tets < a.n_skin).sum(axis=1) == 3  # tets with a face on the skin
    assert depth[on_skin].max() < np.median(depth[~on_skin])
    # a centroid's depth is at most its distance to the nearest skin vertex
    from scipy.spatial import cKDTree
    nearest, _ = cKDTree(a.X[:a.n_skin]).query(a.X[a.tets].mean(axis=1))
    assert np.all(depth <= nearest + 1e-12) and np.any(depth < nearest - 1e-3)


@pytest.mark.parametrize("kw", [{"skin_stiffness": 0.0}, {"skin_stiffness": -2.0}, {"skin_thickness": 0.0},
                                {"skin_stiffness": float("inf")}, {"skin_stiffness": "stiff"}])
def test_bad_skin_layer_is_named(tiny, kw):
    from reference import quasistatics as qs
    from reference.rig import Rig
    with pytest.raises(ValueError, match=f"{next(iter(kw))}: expected a (finite|real) number"):
        qs.MuscleSimulation(anatomy.Anatomy.from_model(tiny), Rig.from_model(tiny), qs.SimulationOptions(**kw))
