"""The README's main job: `python -m reference demo` writes pictures and meshes."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from test_tutorials import non_background_fraction

from reference import io
from reference.__main__ import main


def test_demo_writes_pictures_and_meshes(tmp_path, tiny):
    from conftest import ICT_PATH
    from test_atomic_writes import Poller

    with Poller(tmp_path) as reader:  # reads every file as it appears: none is ever half written
        proc = subprocess.run([sys.executable, "-m", "reference", "demo", "--model", "tiny", "--out", str(tmp_path)],
                              capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert not reader.unreadable and reader.partial() == [], reader.unreadable
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary left behind
    total = 15 if ICT_PATH.exists() else 12
    assert f"[{total}/{total}" in proc.stdout  # progress lines
    names = ["face_neutral", "face_blendshapes", "blendshape_regions", "face_jaw", "jaw_weights",
             "face_muscles_jaw", "face_muscles_expressions", "face_simulated", "face_simulated_activations",
             "face_render", "fit_pucker", "fit_pucker_error", "fit_pucker_controls", "fit_pucker_muscles",
             "fit_image", "fit_image_error"]
    if ICT_PATH.exists():
        names += ["ict_muscles_jaw", "ict_muscles_expressions"]
        # drawn as the real-rig path builds it: the volumetric flesh and the floor of the mouth's muscles
        assert "ict: building the volumetric flesh (TetGen), the bones and 19 muscles" in proc.stdout
    for name in names:
        png = tmp_path / f"{name}.png"
        assert png.exists() and non_background_fraction(png) > 0.05, name
    assert "pucker    orbicularis_oris" in proc.stdout  # the pucker activates the lip sphincter
    summary = proc.stdout.split("summary of the experiments")[1]
    assert "muscle, shading" in summary and "activations" in summary
    pressed = next(line for line in proc.stdout.splitlines() if line.strip().startswith("lips pressed"))
    gap = pressed.split()[6]  # the lips' closest distance, "0.04mm" (">0.5mm" where none is within dhat)
    assert gap.endswith("mm") and not gap.startswith(">") and float(gap[:-2]) < 0.5  # the lips are in contact
    import pyvista as pv

    flesh = pv.read(tmp_path / "face_flesh.vtu")
    assert flesh.n_cells == len(tiny.flesh_tets) and "muscle" in flesh.cell_data
    mesh = trimesh.load(tmp_path / "face_neutral.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, tiny.neutral, atol=1e-5)
    opened = trimesh.load(tmp_path / "face_jaw_open.ply", process=False)
    assert opened.vertices[:, 1].min() < tiny.neutral[:, 1].min() - 0.5  # the chin went down


def test_the_real_rigs_drawing_says_when_tetgen_is_missing(tiny, tmp_path, monkeypatch, capsys):
    # without the optional TetGen wrapper the demo's drawing of a real rig announces the prism
    # builder's flesh with the install command, not a TetGen step it then skips; the build is
    # stopped at its call (what it would draw is another test's)
    from reference import builder
    from reference.__main__ import anatomy_pictures

    class Built(Exception):
        pass

    def stop(model, *args, **kwargs):
        raise Built

    surface = io.FaceModel({k: v for k, v in tiny.arrays.items() if k not in {f.name for f in io.VOLUME_SCHEMA}})
    assert not surface.has_volume
    monkeypatch.setitem(sys.modules, "tetgen", None)  # `import tetgen` raises ImportError
    monkeypatch.setattr(builder, "build", stop)
    said = []
    with pytest.raises(Built):
        anatomy_pictures(surface, tmp_path, "ict", said.append, real_rig=True)
    assert len(said) == 1 and "prism builder" in said[0] and 'pip install -e ".[volumetric]"' in said[0]
    assert "TetGen)" not in said[0]  # the step announced is the one taken


def test_info_and_bad_file(tmp_path, capsys):
    assert main(["info", "tiny"]) == 0
    assert "20 blendshapes" in capsys.readouterr().out
    bad = tmp_path / "bad.npz"
    np.savez(bad, format=np.array(io.FORMAT), format_version=np.array(1))
    assert main(["info", str(bad)]) == 2
    assert "missing required field" in capsys.readouterr().err


def test_ict_demo_refuses_a_missing_rig_and_an_unknown_target(tmp_path, capsys, ict_path):
    assert main(["demo", "--model", f"ict:{tmp_path / 'nowhere.npz'}", "--out", str(tmp_path)]) == 2
    assert "no ICT rig file at" in capsys.readouterr().err
    assert main(["demo", "--model", f"ict:{ict_path}", "--target", "mouthPucker", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not an ICT expression" in err and "mouthSmile_L" in err
    assert main(["demo", "--model", f"ict:{ict_path}", "--skin-stiffness", "0", "--out", str(tmp_path)]) == 2
    assert "--skin-stiffness: expected a finite number > 0, got 0" in capsys.readouterr().err
    assert main(["demo", "--model", f"ict:{ict_path}", "--skin-bending", "-1", "--out", str(tmp_path)]) == 2
    assert "--skin-bending: expected a finite number >= 0, got -1" in capsys.readouterr().err


def test_the_ict_demos_skin_plate_is_the_held_out_default(capsys):
    import pytest

    from reference import heldout

    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    words = " ".join(capsys.readouterr().out.split())  # argparse wraps the help's lines
    assert f"default {heldout.SKIN_BENDING:g}, reference.heldout.SKIN_BENDING" in words
