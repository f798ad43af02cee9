"""The paper's claims, reproduced loosely on the tiny face (a regression that breaks one fails)."""

import numpy as np
import pytest

from reference import experiments as ex


@pytest.fixture(scope="module")
def setup(tiny):
    return ex.make_setup(tiny)


def test_target_is_not_a_model_output(setup):
    """The target has extra activation, so the rig-driven simulation at its controls differs."""
    target = ex.make_target(setup, {"AU18": 0.8}, {"orbicularis_oris_upper": 0.3}, noise=0.0,
                            theta=(0, 0, 0), t=(0, 0, 0))
    plain = setup.muscle.evaluate(target.w)
    assert np.abs(plain - target.x).max() > 0.02


def test_pucker_experiment(setup):
    out = ex.pucker_experiment(setup)
    t, b, m = out.table["target"], out.table["blendshape"], out.table["muscle"]
    assert m["rms_error"] < b["rms_error"] < 0.1  # both fit (within 1 mm); the muscle model better
    # the muscle fit keeps the lips' volume closer to the target's than the blendshape fit
    assert abs(m["lip_volume_change"] - t["lip_volume_change"]) < abs(b["lip_volume_change"] - t["lip_volume_change"])
    assert t["lip_volume_change"] < -0.01  # the pucker does change the measured volume
    # sparsity: fewer muscles act than blendshape weights are used
    assert 0 < m["nonzero"] < b["nonzero"]
    assert any("pucker" in line for line in out.lines)


def test_image_experiment(setup):
    out = ex.image_experiment(setup)
    assert out.light["rms"] < 0.02  # light and albedo explain the neutral image
    for name in ("blendshape", "muscle"):
        curves, shading = out.table[name, "curves"], out.table[name, "shading"]
        assert curves["curve_rms_px"] < 0.5  # at the level of the drawing noise (0.3 px)
        assert shading["image_rms"] < curves["image_rms"]  # shading explains the image better
        assert shading["posed_rms"] < 0.1  # within 1 mm of the target in 3D
    # on this target (made by the muscle model) the muscle fit ends closer in the image and in 3D
    assert out.table["muscle", "shading"]["image_rms"] < out.table["blendshape", "shading"]["image_rms"]
    assert out.table["muscle", "shading"]["posed_rms"] < out.table["blendshape", "shading"]["posed_rms"]
    # the pictures' titles carry each fit's numbers: its shape error and the controls it uses
    row, titles = out.table["muscle", "shading"], ex.image_titles(out)
    assert 0 < row["nonzero"] <= row["of"] == setup.simulation.muscles.n_muscles
    assert f"RMS {10 * row['shape_rms']:.2f} mm, {row['nonzero']}/{row['of']} activations" in titles["muscle", "shading"]


def test_setup_of_a_surface_only_model_builds_its_anatomy(tiny):
    from reference import anatomy, io

    surface = io.FaceModel({k: v for k, v in tiny.arrays.items() if k not in {f.name for f in io.VOLUME_SCHEMA}},
                           source="surface only")
    assert not surface.has_volume
    setup = ex.make_setup(surface)
    assert setup.anatomy.n_skin == len(tiny.neutral) and len(setup.anatomy.tets) > 0
    given = anatomy.Anatomy.from_model(tiny)
    assert ex.make_setup(surface, given).anatomy is given
