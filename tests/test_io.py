"""Model files: round trip, validation with errors that name the field, ICT rig, exports."""

import os

import numpy as np
import pytest

from reference import io, rig


@pytest.fixture
def arrays(tiny):
    return {k: v.copy() for k, v in tiny.arrays.items()}


def test_round_trip(tmp_path, tiny):
    path = io.save(tmp_path / "m.npz", tiny.arrays)
    back = io.load(path)
    assert set(back.arrays) == set(tiny.arrays)
    for k, v in tiny.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    assert back.neutral.dtype == np.float64 and back.triangles.dtype == np.int64


def test_load_by_name_and_accessors(tiny):
    assert tiny.neutral.shape == (len(tiny.albedo), 3)
    assert str(tiny.units) == "cm"
    assert tiny.curves["lip_upper_inner"].dtype == np.int64
    assert set(tiny.groups) == {"lip_upper", "lip_lower"}
    r = rig.Rig.from_model(tiny)
    assert r.n_shapes == len(tiny.blendshape_names) and r.names[0] == "AU1"
    assert "blendshape_jaw" not in tiny.arrays
    with pytest.raises(AttributeError, match="has no field 'blendshape_jaw'"):  # an optional field absent
        tiny.blendshape_jaw
    with pytest.raises(AttributeError, match="no attribute 'nonsense'"):
        tiny.nonsense
    with pytest.raises(ValueError, match="unknown default model 'huge'"):
        io.default_model_path("huge")


def write_raw(path, arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("key", ["jaw_weights", "neutral", "blendshape_names", "curve_offsets"])
def test_missing_key_is_named(tmp_path, arrays, key):
    del arrays[key]
    with pytest.raises(io.ModelFormatError, match=f"missing required field.*'{key}'"):
        io.load(write_raw(tmp_path / "m.npz", arrays))


def test_wrong_shape_is_named(tmp_path, arrays):
    V = len(arrays["neutral"])
    arrays["jaw_weights"] = arrays["jaw_weights"][:10]
    with pytest.raises(io.ModelFormatError,
                       match=rf"'jaw_weights' has shape \(10,\), expected \(V,\) \(V = {V} from 'neutral'\)"):
        io.load(write_raw(tmp_path / "m.npz", arrays))


def test_wrong_ndim_and_dtype_are_named(tmp_path, arrays):
    a = dict(arrays, blendshape_deltas=arrays["blendshape_deltas"][0])
    with pytest.raises(io.ModelFormatError, match=r"'blendshape_deltas' has shape .* expected \(K, V, 3\)"):
        io.validate(a)
    a = dict(arrays, triangles=arrays["triangles"].astype(float))
    with pytest.raises(io.ModelFormatError, match="'triangles' has dtype float64, expected integer"):
        io.validate(a)


def test_nan_is_named(tmp_path, arrays):
    arrays["neutral"][5, 1] = np.nan
    with pytest.raises(io.ModelFormatError, match=r"'neutral' has a non-finite value .* at index \(5, 1\)"):
        io.load(write_raw(tmp_path / "m.npz", arrays))


def test_semantic_checks(arrays):
    V = len(arrays["neutral"])
    bad = dict(arrays, triangles=arrays["triangles"].copy())
    bad["triangles"][0, 0] = V
    with pytest.raises(io.ModelFormatError, match=r"'triangles' has vertex indices outside \[0, "):
        io.validate(bad)
    bad = dict(arrays, jaw_weights=arrays["jaw_weights"] * 2)
    with pytest.raises(io.ModelFormatError, match=r"'jaw_weights' must lie in \[0, 1\]"):
        io.validate(bad)
    blended = dict(arrays, flesh_constrained_bone=np.where(arrays["flesh_constrained_bone"] == 1, 0.7, 0.0))
    io.validate(blended)  # a vertex carried by both bones is a share in [0, 1]
    bad = dict(arrays, flesh_constrained_bone=arrays["flesh_constrained_bone"] * 1.5)
    with pytest.raises(io.ModelFormatError, match=r"'flesh_constrained_bone' must lie in \[0, 1\].*max 1.5"):
        io.validate(bad)
    bad = dict(arrays, curve_offsets=arrays["curve_offsets"][::-1].copy())
    with pytest.raises(io.ModelFormatError, match="'curve_offsets' must start at 0"):
        io.validate(bad)
    bad = dict(arrays, triangles=arrays["triangles"].copy())
    bad["triangles"][3, 1] = bad["triangles"][3, 0]
    with pytest.raises(io.ModelFormatError, match="repeats a vertex"):
        io.validate(bad)


def test_format_and_version_checked(arrays):
    with pytest.raises(io.ModelFormatError, match="'format' is 'mesh'"):
        io.validate(dict(arrays, format=np.array("mesh")))
    with pytest.raises(io.ModelFormatError, match="reads version 1"):
        io.validate(dict(arrays, format_version=np.array(7)))
    with pytest.raises(io.ModelFormatError, match="'format' is missing"):
        io.validate({k: v for k, v in arrays.items() if k != "format"})


def test_unreadable_and_absent_files(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(io.ModelFormatError, match="not a readable npz"):
        io.load(junk)
    with pytest.raises(io.ModelFormatError, match="does not exist"):
        io.load(tmp_path / "absent.npz")


def test_failed_save_keeps_the_existing_file(tmp_path, arrays):
    path = io.save(tmp_path / "m.npz", arrays)
    before = path.read_bytes()
    broken = dict(arrays, neutral=arrays["neutral"][:, :2])
    with pytest.raises(io.ModelFormatError, match="'neutral' has shape"):
        io.save(path, broken)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]  # no temporary left behind


def test_ict_rig_fits_the_format(tmp_path, ict):
    assert len(ict.neutral) == 9409 and len(ict.blendshape_names) == 45
    path = io.save(tmp_path / "ict.npz", ict.arrays)
    back = io.load(path)
    r = rig.Rig.from_model(back)
    x = r.evaluate(r.weights(mouthSmile_L=1.0), np.array([0.2, 0, 0, 0, 0, 0]))
    assert np.all(np.isfinite(x))
    # the estimated pivot sits behind the face, between the mouth and the eyes in height
    lm = back.landmarks
    p = back.jaw_pivot
    assert p[2] < back.neutral[lm["mouth_corner_L"], 2] - 3
    assert back.neutral[lm["chin"], 1] < p[1] < back.neutral[lm["eye_outer_L"], 1]
    # jaw weights: chin follows the jaw, forehead does not
    assert back.jaw_weights[lm["chin"]] > 0.9 and back.jaw_weights[lm["nasion"]] < 0.1
    assert set(back.curves) >= {"lip_upper_inner", "lip_lower_inner", "eye_upper_L", "eye_lower_R"}


def test_export_obj_ply_vtu(tmp_path, tiny):
    import pyvista as pv
    import trimesh

    V, F = len(tiny.neutral), len(tiny.triangles)
    obj = io.export_surface(tmp_path / "face.obj", tiny.neutral, tiny.triangles, uv=tiny.uv)
    lines = obj.read_text().splitlines()
    assert sum(l.startswith("v ") for l in lines) == V
    assert sum(l.startswith("vt ") for l in lines) == V
    assert sum(l.startswith("f ") for l in lines) == F
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.obj"]  # no material.mtl or texture beside it
    assert not any(l.startswith(("mtllib", "usemtl")) for l in lines)
    back = trimesh.load(obj, process=False)
    np.testing.assert_allclose(back.vertices, tiny.neutral, atol=1e-7)
    np.testing.assert_allclose(back.visual.uv, tiny.uv, atol=1e-7)
    ply = io.export_surface(tmp_path / "face.ply", tiny.neutral, tiny.triangles, colors=tiny.albedo)
    mesh = trimesh.load(ply, process=False)
    np.testing.assert_allclose(mesh.vertices, tiny.neutral, atol=1e-6)
    np.testing.assert_array_equal(mesh.faces, tiny.triangles)
    np.testing.assert_allclose(mesh.visual.vertex_colors[:, :3] / 255, tiny.albedo, atol=0.5 / 255 + 1e-9)
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]])
    tets = np.array([[0, 1, 2, 3], [1, 2, 3, 4]])
    vtu = io.export_tets(tmp_path / "flesh.vtu", pts, tets, point_data={"w": np.arange(5.0)},
                         cell_data={"muscle": np.array([0, 1])})
    grid = pv.read(vtu)
    assert grid.n_cells == 2 and grid.n_points == 5
    np.testing.assert_array_equal(grid.cell_data["muscle"], [0, 1])
    with pytest.raises(ValueError, match=r"tets: expected shape \(any, 4\)"):
        io.export_tets(tmp_path / "x.vtu", pts, tets[:, :3])


def test_a_save_removes_the_temporaries_of_killed_saves(tmp_path, tiny):
    import subprocess
    import sys

    # a process that has exited: its pid is free (and not reused within this test)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f".m.npz.{int(dead.stdout)}.x1y2.tmp"
    stale.write_bytes(b"half a zip")
    live = tmp_path / f".m.npz.{os.getppid()}.a1b2.tmp"  # a running process's save in progress
    live.write_bytes(b"")
    other = tmp_path / f".other.npz.{int(dead.stdout)}.z.tmp"  # another file's: not ours to judge here
    other.write_bytes(b"")
    io.save(tmp_path / "m.npz", tiny.arrays)
    assert not stale.exists() and live.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, other.name, "m.npz"])
    io.load(tmp_path / "m.npz")
