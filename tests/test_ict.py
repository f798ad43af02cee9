"""The ICT rig as a hybrid rig: estimated jaw, lip groups, held-out expressions (skips without ../shared)."""

import numpy as np
import pytest

from helpers import ict_like_npz
from reference import ict as ict_rig
from reference import io
from reference.ict import controls, expression, from_ict, load_source
from reference.jaw import JAW_SHAPES
from reference.rig import Rig


def test_jaw_shapes_are_joint_poses_of_the_converted_rig(ict_path, ict):
    rig = Rig.from_model(ict)
    for name in JAW_SHAPES:
        b, j = controls(ict, **{name: 1.0})
        assert np.abs(j).max() > 1e-3, name  # the joint moves
        x = rig.evaluate(b, j)
        err = np.linalg.norm(x - expression(ict_path, name), axis=1)
        assert np.sort(err)[-91] < 1e-9, name  # exact but at the 90 untangled lip-corner vertices
        assert err.max() < 0.04, name
    # the jaw opens about a pivot above and behind the chin, by a rotation about x
    p, chin = ict.jaw_pivot, ict.neutral[ict.landmarks["chin"]]
    assert p[1] > chin[1] + 5 and p[2] < chin[2] - 5
    _, j = controls(ict, jawOpen=1.0)
    assert np.degrees(abs(j[0])) > 10 and np.abs(j[1:3]).max() < 0.05 * abs(j[0])


def test_jaw_range_is_the_box_of_the_jaw_shapes_poses(ict_path, ict):
    lo, hi = ict_rig.jaw_range(ict)
    poses = np.array([controls(ict, **{name: 1.0})[1] for name in JAW_SHAPES])
    np.testing.assert_array_equal(lo, np.minimum(poses.min(axis=0), 0))
    np.testing.assert_array_equal(hi, np.maximum(poses.max(axis=0), 0))
    assert np.all(lo <= 0) and np.all(hi >= 0) and np.all(hi - lo > 0)  # every joint coordinate can move
    assert hi[0] == pytest.approx(controls(ict, jawOpen=1.0)[1][0])  # opens as far as jawOpen
    assert np.abs(np.r_[lo[3:], hi[3:]]).max() < 1.0  # no slide of a centimetre, as +-1 cm allowed
    rule = from_ict(ict_path, jaw="rule")  # no jaw poses: the plain box
    np.testing.assert_array_equal(ict_rig.jaw_range(rule)[1], [0.5, 0.5, 0.5, 1.0, 1.0, 1.0])


def test_lip_groups_are_the_two_lips(ict):
    up, lo = ict.groups["lip_upper"], ict.groups["lip_lower"]
    assert len(up) > 200 and len(lo) > 200 and not np.intersect1d(up, lo).size
    x = ict.neutral
    assert x[up, 1].mean() > x[lo, 1].mean()
    mouth = np.concatenate([ict.curves["lip_upper_outer"], ict.curves["lip_lower_outer"]])
    width = np.ptp(x[mouth, 0])
    for g in (up, lo):
        assert np.ptp(x[g, 0]) < 1.1 * width  # not beyond the mouth corners
        assert np.abs(x[g, 1] - x[mouth, 1].mean()).max() < 0.6 * width


def test_held_out_expressions_leave_the_rig(ict_path):
    model = from_ict(ict_path, hold_out=("mouthRollLower", "mouthClose"))
    names = list(model.blendshape_names)
    assert len(names) == 43 and "mouthRollLower" not in names and "jawOpen" in names
    target = expression(ict_path, "mouthRollLower", 0.5)
    assert target.shape == model.neutral.shape
    with pytest.raises(KeyError, match="no such expression"):
        from_ict(ict_path, hold_out=("mouthPucker",))


def test_expressions_joined_by_plus_add_their_deltas(ict_path, ict):
    neutral = load_source(ict_path)["neutral"].astype(float)
    both = expression(ict_path, "mouthClose+jawOpen", 0.5)
    parts = expression(ict_path, "mouthClose", 0.5) + expression(ict_path, "jawOpen", 0.5) - neutral
    assert np.allclose(both, parts, atol=1e-12) and np.abs(both - neutral).max() > 0.5
    with pytest.raises(KeyError, match="'mouthShut'"):  # the unknown part is named
        expression(ict_path, "jawOpen+mouthShut")


def test_mouth_close_alone_crosses_the_lips_and_meets_them_on_the_open_jaw(ict_path, ict):
    # why reference.heldout fits mouthClose with jawOpen (heldout.POSED_ON): at the midline the
    # lone shape lifts the lower lip's top above the upper lip's lowest point and in front of it
    rise, ahead = ict_rig.lip_midline(ict)
    assert abs(rise) < 0.1 and ahead < 0  # the neutral's lips meet
    for w in (0.5, 1.0):
        rise, ahead = ict_rig.lip_midline(ict, expression(ict_path, "mouthClose", w))
        assert rise > 1.5 * w and ahead > 0.5 * w, w  # passed up through the upper lip
        rise, ahead = ict_rig.lip_midline(ict, expression(ict_path, "mouthClose+jawOpen", w))
        assert rise < 0.6 and ahead < -0.2, w  # tucked behind the upper lip, as lips close
    with pytest.raises(ValueError, match="no upper lip vertex within 0.2"):
        ict_rig.lip_midline(ict, ict.neutral + [5.0, 0.0, 0.0])  # the lips moved off the midline


def test_untangled_neutral_no_longer_cuts_itself(ict_path, ict):
    from reference.geometry import self_intersections

    src = load_source(ict_path)
    assert self_intersections(src["neutral"], src["triangles"])[0].size > 100  # the shipped lip corners
    assert self_intersections(ict.neutral, ict.triangles)[0].size == 0
    moved = np.linalg.norm(ict.neutral - src["neutral"], axis=1)
    assert 0 < (moved > 0).sum() <= 120 and moved.max() < 0.04
    assert np.abs(from_ict(ict_path, untangle=False).neutral - src["neutral"]).max() == 0


def test_rule_jaw_is_still_available(ict_path):
    m = from_ict(ict_path, jaw="rule")
    assert "simple rule" in str(m.description)
    with pytest.raises(ValueError, match="jaw must be"):
        from_ict(ict_path, jaw="guess")


def test_a_nan_in_the_neutral_is_named_by_file_and_field_before_untangling(tmp_path, tiny, monkeypatch):
    # a small file in the ICT layout (no need of the real one): the loader names the file, the
    # field and the vertex, and the lip-corner untangling never sees the NaN
    good = ict_like_npz(tmp_path / "good.npz", tiny)
    assert load_source(good)["neutral"].shape == tiny.neutral.shape  # the layout itself is accepted
    neutral = tiny.neutral.copy()
    neutral[7, 1] = np.nan
    bad = ict_like_npz(tmp_path / "bad.npz", tiny, neutral=neutral)

    def untangle(*args, **kwargs):
        raise AssertionError("untangle reached with a NaN neutral")

    monkeypatch.setattr(ict_rig.geometry, "untangle", untangle)
    with pytest.raises(io.ModelFormatError) as info:
        from_ict(bad)
    assert str(info.value).startswith(f"{bad}: field 'neutral'") and "at vertex 7" in str(info.value)


def test_the_rig_keeps_the_names_it_holds_out(ict_path):
    from reference import heldout

    model = from_ict(ict_path, hold_out=("mouthClose",))
    assert [str(n) for n in model.arrays["held_out_names"]] == ["mouthClose"]
    # the held-out target's jaw is its jawOpen part; a name neither held nor held out is refused
    assert np.array_equal(heldout.target_jaw(model, "mouthClose"), controls(model, jawOpen=1.0)[1])
    with pytest.raises(KeyError, match="'mouthClos'"):
        heldout.target_jaw(model, "mouthClos")
    assert [str(n) for n in from_ict(ict_path, untangle=False).arrays["held_out_names"]] == []


def test_unreadable_source_is_reported(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(io.ModelFormatError, match="not a readable npz"):
        load_source(bad)
    with pytest.raises(io.ModelFormatError, match="does not exist"):
        load_source(tmp_path / "missing.npz")


def _write_obj(path, v, tri, uv):
    with open(path, "w") as f:
        f.writelines(f"v {a} {b} {c}\n" for a, b, c in v)
        f.writelines(f"vt {a} {b}\n" for a, b in uv)
        f.writelines(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in tri)


def test_facekit_folder_converts_to_the_npz(tmp_path, ict_path):
    # a FaceXModel-like folder written from the shipped file (with extra head vertices and an
    # identity file to ignore) converts back to the same arrays
    src = load_source(ict_path)
    n, tri, uv = src["neutral"], src["triangles"], src["uv"]
    extra = n[:50] - [0, 0, 5.0]  # vertices beyond the face area, in a polygon that is dropped
    v = np.concatenate([n, extra])
    tri_all = np.concatenate([tri, [[len(n), len(n) + 1, len(n) + 2]]])
    uv_all = np.concatenate([uv, uv[:50]])
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    _write_obj(folder / "generic_neutral_mesh.obj", v, tri_all, uv_all)
    _write_obj(folder / "identity000.obj", v + 1.0, tri_all, uv_all)
    names = [str(s) for s in src["expression_names"][:3]]
    for k, name in enumerate(names):
        shape = v.copy()
        shape[: len(n)] += src["deltas"][k]
        _write_obj(folder / f"{name}.obj", shape, tri_all, uv_all)
    out = ict_rig.convert_facekit(folder, tmp_path / "ict.npz", landmarks=src["landmarks_multipie68"],
                                  face_vertices=len(n))
    got = load_source(out)
    assert sorted(str(s) for s in got["expression_names"]) == sorted(names)
    assert np.array_equal(got["triangles"], tri) and np.abs(got["neutral"] - n).max() < 1e-5
    assert np.abs(got["uv"] - uv).max() < 1e-5
    for k, name in enumerate(got["expression_names"]):
        assert np.abs(got["deltas"][k] - src["deltas"][names.index(str(name))]).max() < 1e-4
    with pytest.raises(io.ModelFormatError, match="generic_neutral_mesh"):
        ict_rig.convert_facekit(tmp_path, tmp_path / "x.npz", landmarks=src["landmarks_multipie68"])
