"""The pictures' helpers: what they draw can be checked in their pixels."""

import numpy as np
import pytest
from skimage import io as skio

from reference import viz
from reference.errors import InputError


def _pixels(path):
    return skio.imread(path)[..., :3].astype(float)


def test_a_scalar_map_gets_a_colour_bar_a_colour_image_does_not(tmp_path):
    img = np.linspace(0, 1, 40 * 30).reshape(30, 40)
    scalar = _pixels(viz.image_grid(tmp_path / "a.png", [img], ["depth"], bar_titles=["camera depth Z (cm)"]))
    colour = _pixels(viz.image_grid(tmp_path / "b.png", [np.stack([img] * 3, axis=2)], ["depth"]))
    inked = lambda rgb: int(np.sum((np.abs(rgb - 255).sum(axis=2) > 30).any(axis=1)))  # noqa: E731
    assert scalar.shape == colour.shape
    assert inked(scalar) > inked(colour) + 10  # the bar, its ticks and its label below the map


def test_scalar_tiles_share_one_scale(tmp_path, tiny):
    n = tiny.neutral
    a, b = np.zeros(len(n)), np.full(len(n), 2.0)
    path = viz.render_faces(tmp_path / "f.png", [n, n], tiny.triangles, scalars=[a, b], cmap="magma",
                            scalar_title="displacement (cm)")
    rgb = _pixels(path)
    left, right = rgb[:, : rgb.shape[1] // 2], rgb[:, rgb.shape[1] // 2:]
    # one scale: the tile of zeros is drawn dark (magma's low end), the tile of twos bright
    face = lambda t: t[(np.abs(t - 255).sum(axis=2) > 30)]  # noqa: E731
    assert face(left).mean() < face(right).mean() - 40


def test_a_title_with_a_bar_character_is_refused(tmp_path, tiny):
    with pytest.raises(InputError, match="no '\\|'"):
        viz.render_faces(tmp_path / "g.png", [tiny.neutral], tiny.triangles, titles=["|x - target|"])
    assert not (tmp_path / "g.png").exists()


def test_the_control_charts_explain_their_colours(tmp_path):
    path = viz.bar_charts(tmp_path / "c.png", [{"a": 0.5, "b": 0.3, "c": 0.0}], ["weights"], threshold=0.02)
    rgb = _pixels(path)
    red = (rgb[..., 0] > 180) & (rgb[..., 1] < 90) & (rgb[..., 2] < 90)
    assert red.sum() > 20  # no bar is negative: the red is the key's ("negative")


def test_an_open_mouth_shows_a_mouth_interior_not_the_background(tmp_path, tiny):
    from reference import rig

    r = rig.Rig.from_model(tiny)
    x = r.evaluate(r.weights(), np.array([0.3, 0, 0, 0, 0, 0]))  # the jaw open
    loop = viz.mouth_loop(tiny)
    assert loop[0] == tiny.curves["lip_upper_inner"][0] and len(np.unique(loop)) == len(loop)
    plain = _pixels(viz.render_faces(tmp_path / "a.png", [x], tiny.triangles, zoom=1.5))
    inside = _pixels(viz.render_faces(tmp_path / "b.png", [x], tiny.triangles, zoom=1.5, mouth=loop))
    white = lambda rgb: int(np.sum(rgb.min(axis=2) > 250))  # noqa: E731
    dark_red = lambda rgb: int(np.sum((rgb[..., 0] < 90) & (rgb[..., 0] > rgb[..., 2] + 5)))  # noqa: E731
    assert white(plain) - white(inside) > 200  # the hole in the face is filled
    assert dark_red(inside) > 200 and dark_red(plain) < 20
    assert viz.mouth_loop(object()) is None


def test_lip_profiles_put_the_lips_where_they_are(tmp_path, tiny):
    # the lower lip lifted 1.5 cm: in its tile the blue (lower lip) marks are above the red ones
    lo = tiny.groups["lip_lower"]
    lifted = tiny.neutral.copy()
    lifted[lo, 1] += 1.5
    rgb = _pixels(viz.lip_profiles(tmp_path / "p.png", [tiny.neutral, lifted], tiny.triangles, tiny,
                                   titles=["neutral", "lifted"]))

    def rows(tile, colour):  # mean image row of the pixels near a matplotlib colour
        near = np.abs(tile - np.array(colour)).sum(axis=2) < 60
        assert near.sum() > 20
        return np.nonzero(near)[0].mean()
    red, blue = (214, 39, 40), (31, 119, 180)  # tab:red, tab:blue
    half = rgb.shape[1] // 2
    assert rows(rgb[:, :half], blue) > rows(rgb[:, :half], red)  # rest: the lower lip below
    assert rows(rgb[:, half:], blue) < rows(rgb[:, half:], red)  # lifted above the upper lip
    bare = type(tiny)({k: v for k, v in tiny.arrays.items() if not k.startswith("group_")})
    with pytest.raises(InputError, match="no lip_upper / lip_lower"):
        viz.lip_profiles(tmp_path / "q.png", [tiny.neutral], tiny.triangles, bare)


def test_muscle_colours_pair_the_sides_and_tell_the_pairs_apart():
    from reference import builder, viz

    names = builder.WITH_FLOOR_OF_MOUTH  # 11 pairs and singles
    colours = viz.muscle_colours(names)
    by_pair = {}
    for n, c in zip(names, colours):
        by_pair.setdefault(n.removesuffix("_L").removesuffix("_R"), set()).add(c)
    assert all(len(c) == 1 for c in by_pair.values())  # a pair shares its colour
    assert len({next(iter(c)) for c in by_pair.values()}) == len(by_pair) > 10  # and no two pairs share one
