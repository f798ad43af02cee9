"""The ICT rig as a hybrid rig: estimated jaw, lip groups, held-out expressions (skips without ../shared)."""

import numpy as np
import pytest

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
        assert np.abs(x - expression(ict_path, name)).max() < 1e-9, name
    # the jaw opens about a pivot above and behind the chin, by a rotation about x
    p, chin = ict.jaw_pivot, ict.neutral[ict.landmarks["chin"]]
    assert p[1] > chin[1] + 5 and p[2] < chin[2] - 5
    _, j = controls(ict, jawOpen=1.0)
    assert np.degrees(abs(j[0])) > 10 and np.abs(j[1:3]).max() < 0.05 * abs(j[0])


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


def test_rule_jaw_is_still_available(ict_path):
    m = from_ict(ict_path, jaw="rule")
    assert "simple rule" in str(m.description)
    with pytest.raises(ValueError, match="jaw must be"):
        from_ict(ict_path, jaw="guess")


def test_unreadable_source_is_reported(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(io.ModelFormatError, match="not a readable npz"):
        load_source(bad)
    with pytest.raises(io.ModelFormatError, match="does not exist"):
        load_source(tmp_path / "missing.npz")
