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
    scalar = _pixels(viz.image_grid(tmp_path / "a.png", [img], ["depth"],
                                    scales=[viz.MapScale(title="camera depth Z (cm)")]))
    colour = _pixels(viz.image_grid(tmp_path / "b.png", [np.stack([img] * 3, axis=2)], ["depth"]))
    inked = lambda rgb: int(np.sum((np.abs(rgb - 255).sum(axis=2) > 30).any(axis=1)))  # noqa: E731
    assert scalar.shape == colour.shape
    assert inked(scalar) > inked(colour) + 10  # the bar, its ticks and its label below the map


def test_scalar_tiles_share_one_scale(tmp_path, tiny):
    n = tiny.neutral
    a, b = np.zeros(len(n)), np.full(len(n), 2.0)
    path = viz.render_faces(tmp_path / "f.png", [n, n], tiny.triangles, scalars=[a, b],
                            scale=viz.ScalarScale(cmap="magma", title="displacement (cm)"))
    rgb = _pixels(path)[:420]  # the tiles (the colour bar is in a strip below them)
    left, right = rgb[:, : rgb.shape[1] // 2], rgb[:, rgb.shape[1] // 2:]
    # one scale: the tile of zeros is drawn dark (magma's low end), the tile of twos bright
    face = lambda t: t[(np.abs(t - 255).sum(axis=2) > 30)]  # noqa: E731
    assert face(left).mean() < face(right).mean() - 40


def _bands(rgb):
    """The runs of image rows that hold any ink, as (first, last) pairs, top to bottom."""
    inked = (np.abs(rgb - 255).sum(axis=2) > 30).any(axis=1)
    edges = np.flatnonzero(np.diff(np.r_[0, inked.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2] - 1))


def _face_band(rgb):
    """The tallest band: the face (titles, the colour bar and its labels are a line or two)."""
    return max(_bands(rgb), key=lambda b: b[1] - b[0])


def _bar_rows(rgb, cmap):
    """Rows of which half the pixels or more are colours of ``cmap``'s table, as rendered
    unshaded: the colour bar's (a lit face's pixels are not the table's colours)."""
    import matplotlib
    from scipy.spatial import cKDTree

    table = 255 * matplotlib.colormaps[cmap](np.linspace(0, 1, 256))[:, :3]
    d, _ = cKDTree(table).query(rgb.reshape(-1, 3))
    return np.flatnonzero((d.reshape(rgb.shape[:2]) < 4).mean(axis=1) > 0.5)


def test_the_colour_bar_and_the_titles_sit_outside_the_face(tmp_path, tiny):
    n = 3.0 * tiny.neutral  # a face that fills its tile, as a whole head does
    d = np.linalg.norm(n - n.mean(axis=0), axis=1)
    rgb = _pixels(viz.render_faces(tmp_path / "f.png", [n], tiny.triangles, scalars=[d],
                                   titles=["distance to the target\nRMS 0.42 mm, 3/17 activations"],
                                   scale=viz.ScalarScale(cmap="viridis", title="distance (cm)")))
    top, bottom = _face_band(rgb)
    bar = _bar_rows(rgb, "viridis")
    assert len(bar) >= 6  # the bar is there, a strip of the colour map's own colours
    assert bar.min() > bottom + 1  # below the face, with background rows between
    assert any(b[1] < top for b in _bands(rgb))  # the title: above the face, not over it


def test_no_head_is_clipped_whatever_its_size_or_place(tmp_path, tiny):
    # the face three times larger and 50 cm off the origin: each view frames its bounding box
    big = 3.0 * tiny.neutral + [50.0, 20.0, -10.0]
    views = ["front", "three_quarter", "side"]
    tile = (300, 340)
    for x in (tiny.neutral, big):
        rgb = _pixels(viz.render_faces(tmp_path / "v.png", [x] * 3, tiny.triangles,
                                       layout=viz.Layout(view=views, tile=tile)))
        assert rgb.shape[:2] == (tile[1], 3 * tile[0])
        for k in range(3):
            face = np.abs(rgb[:, k * tile[0]:(k + 1) * tile[0]] - 255).sum(axis=2) > 30
            assert face.mean() > 0.15  # framed, not a speck
            edge = np.r_[face[0], face[-1], face[:, 0], face[:, -1]]
            assert not edge.any(), f"{views[k]}: the face touches the tile's edge"


def test_an_unknown_view_is_refused_by_name(tmp_path, tiny):
    with pytest.raises(InputError, match="Layout.view 'top': expected one of front, three_quarter"):
        viz.render_faces(tmp_path / "t.png", [tiny.neutral], tiny.triangles, layout=viz.Layout(view="top"))
    assert not (tmp_path / "t.png").exists()
    with pytest.raises(InputError, match="Layout.view: 2 views for 1 tiles"):
        viz.render_faces(tmp_path / "t.png", [tiny.neutral], tiny.triangles, layout=viz.Layout(view=["front"] * 2))
    assert not (tmp_path / "t.png").exists()


@pytest.mark.parametrize("record, fields, message", [
    (viz.Layout, {"view": "top"}, "Layout.view 'top': expected one of front"),
    (viz.Layout, {"view": ["front", "bottom"]}, "Layout.view 'bottom'"),
    (viz.Layout, {"view": []}, "Layout.view: expected a view"),
    (viz.Layout, {"columns": 0}, "Layout.columns: expected a whole number >= 1, got 0"),
    (viz.Layout, {"columns": 2.5}, "Layout.columns"),
    (viz.Layout, {"tile": (0, 420)}, "Layout.tile: expected \\(width, height\\)"),
    (viz.Layout, {"tile": (360,)}, "Layout.tile"),
    (viz.Layout, {"tile": (360.5, 420)}, "Layout.tile"),
    (viz.Layout, {"zoom": 0.0}, "Layout.zoom: expected a finite number > 0, got 0.0"),
    (viz.Layout, {"zoom": -1}, "Layout.zoom"),
    (viz.Layout, {"zoom": float("nan")}, "Layout.zoom"),
    (viz.Layout, {"margin": -0.1}, "Layout.margin"),
    (viz.Layout, {"focus": (0.0, 1.0)}, "Layout.focus"),
    (viz.Layout, {"frame": [[1, 2]]}, "Layout.frame"),
    (viz.Layout, {"frame": [0.5, 1.5]}, "Layout.frame"),
    (viz.ScalarScale, {"extend": "top"}, "ScalarScale.extend 'top': expected one of neither, min, max, both"),
    (viz.ScalarScale, {"cmap": "no_such_map"}, "ScalarScale.cmap"),
    (viz.ScalarScale, {"clim": (1.0, 0.0)}, "ScalarScale.clim: expected \\(low, high\\)"),
    (viz.ScalarScale, {"clim": (0.0, float("inf"))}, "ScalarScale.clim"),
    (viz.ScalarScale, {"clim": 1.0}, "ScalarScale.clim"),
    (viz.ScalarScale, {"title": None}, "ScalarScale.title"),
    (viz.MapScale, {"limits": (2, 1)}, "MapScale.limits"),
    (viz.MapScale, {"symmetric": "yes"}, "MapScale.symmetric"),
    (viz.MapScale, {"title": 3}, "MapScale.title"),
    (viz.GridStyle, {"tile_inches": 0}, "GridStyle.tile_inches: expected a finite number > 0"),
    (viz.GridStyle, {"diverging": "no_such_map"}, "GridStyle.diverging"),
    (viz.GridStyle, {"sequential": 7}, "GridStyle.sequential"),
])
def test_the_options_records_refuse_a_bad_field_by_name(record, fields, message):
    with pytest.raises(InputError, match=message):
        record(**fields)


def test_the_options_records_keep_good_fields_and_their_defaults():
    assert viz.Layout(view=["front", "side"]).view == ("front", "side")  # a list kept as a tuple
    assert viz.Layout(tile=[300, 340]).tile == (300, 340)
    assert viz.Layout().filled("front", viz.FACE_TILE).tile == viz.FACE_TILE
    assert viz.Layout(view="side").filled("three_quarter", viz.ANATOMY_TILE).view == "side"
    assert viz.Layout(view="side").filled("front", viz.FACE_TILE).views(2) == ["side", "side"]
    assert viz.ScalarScale(clim=(0, 1)).clim == (0.0, 1.0)
    assert viz.ScalarScale(extend="max") == viz.ScalarScale(extend="max")
    assert viz.MapScale(limits=np.array([0, 2])).limits == (0.0, 2.0)
    with pytest.raises(AttributeError):  # frozen: a record is changed with dataclasses.replace
        viz.Layout().zoom = 2.0


def test_a_muscle_drawing_refuses_mismatched_arrays(tiny):
    from reference import anatomy

    anat = anatomy.Anatomy.from_model(tiny)
    drawing = viz.MuscleDrawing.of(anat, [anat.X] * 2)
    assert drawing.names == tuple(anat.muscle_names) and len(drawing.fleshes) == 2
    with pytest.raises(InputError, match="MuscleDrawing.muscle_tets: 1 muscles for"):
        viz.MuscleDrawing(fleshes=[anat.X], tets=anat.tets, muscle_tets=anat.muscle_tet_lists()[:1],
                          names=anat.muscle_names)
    with pytest.raises(InputError, match="MuscleDrawing.tets"):
        viz.MuscleDrawing(fleshes=[anat.X], tets=anat.tets[:, :3], muscle_tets=[], names=[])
    with pytest.raises(InputError, match="MuscleDrawing.curve_offsets: curves and curve_offsets go together"):
        viz.MuscleDrawing.of(anat, [anat.X], curves=[anat.X[:3]])
    with pytest.raises(InputError, match="MuscleDrawing.curves: 2 for 1 fleshes"):
        viz.MuscleDrawing.of(anat, [anat.X], curves=[anat.X[:3]] * 2, curve_offsets=[0, 3])
    with pytest.raises(InputError, match="muscles: 2 fleshes for 1 skins"):
        viz.render_anatomy("never.png", [anat.X[:anat.n_skin]], tiny.triangles, drawing)
    with pytest.raises(InputError, match="skin_opacity"):
        viz.render_anatomy("never.png", [anat.X[:anat.n_skin]] * 2, tiny.triangles, drawing, skin_opacity=1.5)


def test_an_image_grid_refuses_bad_scales_and_columns(tmp_path):
    img = np.zeros((4, 5))
    with pytest.raises(InputError, match="scales: expected one MapScale \\(or None\\) per image, 2, got 1"):
        viz.image_grid(tmp_path / "g.png", [img, img], scales=[None])
    with pytest.raises(InputError, match="scales"):
        viz.image_grid(tmp_path / "g.png", [img], scales=["depth (cm)"])
    with pytest.raises(InputError, match="columns: expected a whole number >= 1, got 0"):
        viz.image_grid(tmp_path / "g.png", [img], columns=0)
    assert not (tmp_path / "g.png").exists()


def test_a_field_past_its_scale_gets_an_extend_mark(tmp_path, tiny):
    n = tiny.neutral
    d = np.linalg.norm(n - n.mean(axis=0), axis=1)
    assert viz._extend([d], (0.0, d.max())) == "neither"
    assert viz._extend([d], (0.0, 0.8 * d.max())) == "max"
    assert viz._extend([np.array([-0.5, 1.0]), np.array([0.2, 3.0])], (0.0, 1.0)) == "both"
    assert viz._extend([np.array([-0.5, 1.0])], (0.0, 1.0)) == "min"

    def top_colour(clim):  # pixels of viridis's top colour in the strip below the face
        rgb = _pixels(viz.render_faces(tmp_path / "e.png", [n], tiny.triangles, scalars=[d],
                                       scale=viz.ScalarScale(cmap="viridis", clim=clim, title="distance (cm)")))
        strip = rgb[_face_band(rgb)[1] + 1:]
        return int(np.sum(np.abs(strip - [253, 231, 37]).sum(axis=-1) < 12))
    assert top_colour((0.0, 0.8 * d.max())) > top_colour((0.0, d.max())) + 30  # the triangle past the bar's end


def test_a_blank_cell_and_a_plain_tile_beside_a_coloured_one(tmp_path, tiny):
    n = tiny.neutral
    d = np.linalg.norm(n - n.mean(axis=0), axis=1)
    rgb = _pixels(viz.render_faces(tmp_path / "m.png", [n, None, n], tiny.triangles, tiny.albedo,
                                   scalars=[None, None, d],
                                   scale=viz.ScalarScale(cmap="viridis", title="distance (cm)"),
                                   layout=viz.Layout(columns=3, tile=(200, 240))))
    tiles = [rgb[:240, k * 200:(k + 1) * 200] for k in range(3)]
    ink = [np.abs(t - 255).sum(axis=2) > 30 for t in tiles]
    assert ink[0].mean() > 0.15 and ink[1].sum() == 0 and ink[2].mean() > 0.15
    skin = tiles[0][ink[0]].mean(axis=0)
    assert skin[0] > skin[2] + 30  # the albedo's skin tone, not the map's


def test_control_labels_put_the_facs_name_beside_the_code(tiny):
    labels = viz.control_labels(["AU12_L", "AU26", "mouthSmile_L"], tiny)
    assert labels[0] == "AU12_L lip corner puller, left"
    assert labels[1] == "AU26 jaw drop corrective"  # the remark in brackets left out
    assert labels[2] == "mouthSmile_L"  # a name the model does not describe, as it is
    assert viz.control_labels(["AU18"], tiny, sep="\n") == ["AU18\nlip pucker"]
    assert viz.control_labels(["AU18"]) == ["AU18"]  # no model, no names


def test_fit_titles_carry_their_numbers():
    from types import SimpleNamespace

    from reference import experiments, heldout

    assert viz.fit_title("muscle fit", 0.2134, 3, 17, "activations") == "muscle fit\nRMS 0.21 mm, 3/17 activations"
    table = {"target": {"rms_error": 0.0, "nonzero": 2, "of": 20},
             "blendshape": {"rms_error": 0.0421, "nonzero": 14, "of": 20},
             "muscle": {"rms_error": 0.0213, "nonzero": 3, "of": 17}}
    fits = {"blendshape": SimpleNamespace(report={"max_error": 0.15}),
            "muscle": SimpleNamespace(report={"max_error": 0.09})}
    titles = experiments.pucker_titles(SimpleNamespace(table=table, fits=fits))
    assert "RMS 0.42 mm, 14/20 weights" in titles["blendshape"]
    assert "RMS 0.21 mm, 3/17 activations" in titles["muscle"]
    assert "max 1.50 mm" in titles["blendshape error"]
    image = {("muscle", "shading"): {"image_rms": 0.0123, "shape_rms": 0.061, "nonzero": 4, "of": 17}}
    assert experiments.image_titles(SimpleNamespace(table=image))["muscle", "shading"] == \
        "muscle: shading (Eq. 16)\nRMS 0.61 mm, 4/17 activations\nimage RMS 0.012"
    row = heldout.Row(target="mouthStretch_R", strength=0.5, model="bounded", rms=0.05, max=0.2, mouth_rms=0.11, mouth_max=0.165, used=9,
                      of=53, outside=0, lip_volume_change=0.0, target_lip_volume_change=0.0, failed=0, iterations=3,
                      seconds=1.0)
    nan = float("nan")
    stuck = heldout.Row(target="mouthStretch_R", strength=0.5, model="muscle", rms=nan, max=nan, mouth_rms=nan,
                        mouth_max=nan, used=0, of=17, outside=0, lip_volume_change=0.0, target_lip_volume_change=0.0,
                        failed=0, iterations=0, seconds=0.0, message="the start crosses")
    titles = experiments.heldout_titles([row, stuck], {"bounded": "blendshapes, 0..1"})
    assert titles["bounded"] == "blendshapes, 0..1\nRMS 0.50 mm, 9/53 weights\nmouth RMS 1.10 mm, max 1.65 mm"
    assert "could not start" in titles["muscle"]


def test_show_displays_in_a_kernel_and_not_in_a_script(tmp_path, monkeypatch):
    IPython = pytest.importorskip("IPython")
    import IPython.display

    png = viz.bar_charts(tmp_path / "c.png", [{"a": 0.5}], ["weights"])
    shown = []
    monkeypatch.setattr(IPython.display, "display", lambda *objs: shown.extend(objs))
    monkeypatch.setattr(IPython, "get_ipython", lambda: None)  # a plain script
    viz.show(png)
    assert shown == []
    monkeypatch.setattr(IPython, "get_ipython", lambda: type("Terminal", (), {"kernel": None})())
    viz.show(png)
    assert shown == []  # IPython in a terminal: it could not show a picture
    monkeypatch.setattr(IPython, "get_ipython", lambda: type("Kernel", (), {"kernel": object()})())
    viz.show(png, png)
    assert len(shown) == 2 and isinstance(shown[0], IPython.display.Image)
    assert shown[0].data == png.read_bytes()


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
    plain = _pixels(viz.render_faces(tmp_path / "a.png", [x], tiny.triangles, layout=viz.Layout(zoom=1.5)))
    inside = _pixels(viz.render_faces(tmp_path / "b.png", [x], tiny.triangles, mouth=loop,
                                      layout=viz.Layout(zoom=1.5)))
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
