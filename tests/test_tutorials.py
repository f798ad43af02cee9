"""Every lesson runs as a notebook (converted by jupytext, executed by nbclient, the way a learner
opens it), on the tiny face, and leaves its picture and its checks; a slow test runs each one as
a script exactly as the README says.  The numbers each lesson checks (``OUT/NN_checks.json``)
are held to the stated ranges below, the same in both modes."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

TUTORIALS = sorted((Path(__file__).resolve().parents[1] / "tutorials").glob("[0-9][0-9]_*.py"))

# per lesson: check-name pattern -> (low, high); every pattern must match at least one check
EXPECTED = {
    "01": {"mouth opening \\(cm\\)": (1.0, 4.0), "rig Jacobian vs differences": (0, 1e-7),
           "Taylor order": (1.9, 2.1), "Taylor order, Jacobian 0.1% wrong": (0.9, 1.6)},
    "02": {"P1 exactness": (0, 1e-10)},
    "03": {"smile: zygomaticus L": (0.3, 1.0), "smile: zygomaticus R": (0, 0.3),
           ".* Jacobian vs differences": (0, 1e-6)},
    "04": {"P vs differences": (0, 1e-7), "dP/dF vs differences": (0, 1e-6), "eigen-system vs dP/dF": (0, 1e-10),
           "active stress at rest \\(kPa\\)": (29.999999, 30.000001)},
    "05": {"forces vs differences": (0, 1e-6), "stiffness vs differences": (0, 1e-6), ".*: Newton steps": (1, 60),
           ".*: residual": (0, 1e-7), "lips pressed: closest \\(mm\\)": (1e-6, 0.5),
           "lips pressed, barrier: crossings": (0, 0), "lips pressed, the rig: crossings": (1, 10_000),
           "plane penalty's jump": (1e-6, 1e3)},
    "06": {"dX/d.* vs solves": (0, 1e-6), ".*Face Jacobian vs differences": (0, 3e-5)},
    "07": {"depth vs trimesh \\(cm\\)": (0, 1e-9), "dI/dw vs differences": (0, 1e-6)},
    "08": {"Rosenbrock error": (0, 1e-8), ".*Face fit error": (0, 1e-6), "pucker: muscle controls": (1, 17),
           "pucker: blendshape controls": (1, 200)},
    "09": {".*: 3D error RMS \\(mm\\)": (0.05, 1.5)},
    "10": {".* reproduced \\(cm\\)": (0, 1e-9), "jaw: least explained": (0.5, 1.0),
           "stored flesh round trip \\(cm\\)": (0, 0),
           "floor of the mouth: vertices carried by both bones": (20, 5000),
           "mouthClose alone: lower lip above the upper \\(cm\\)": (1, 10),
           "mouthClose alone: lower lip in front \\(cm\\)": (0.3, 5),
           "mouthClose \\+ jawOpen: lower lip in front \\(cm\\)": (-2, -0.1)},
    "11": {"simulated: residual": (0, 1e-7), "simulated: Newton steps": (0, 60),
           "simulated vs rig, largest \\(mm\\)": (0, 20), "skin layer: residual": (0, 1e-7),
           "skin plate: residual": (0, 1e-7), "crease.*\\(mm\\)": (0, 2), "dX/da vs a solve": (0, 1e-3),
           "one muscle's reach at the mouth: largest \\(mm per unit\\)": (0.01, 20),
           "lips pressed, barrier: crossings": (0, 0), "lips pressed, barrier: residual": (0, 1e-7)},
    "12": {"broken SH: relative error": (0.1, 10.0)},
    "13": {"OBJ round trip \\(cm\\)": (0, 1e-5), "bad landmark refused": (1, 1),
           "stored anatomy round trip \\(cm\\)": (0, 1e-12), "smile: residual": (0, 1e-7),
           ".*: fit RMS \\(mm\\)": (0.05, 1.2), "neutral RMS \\(mm\\)": (1.5, 3.0)},
    "14": {"frames made": (8, 8), "light: image RMS": (0, 0.05), "frames captured": (2, 8),
           "mouth RMS over the neutral's": (0, 0.9), "controls used \\(median\\)": (1, 20),
           "serial vs 2 workers: largest control difference": (0, 1e-10)},
}


def test_tutorials_exist():
    assert TUTORIALS, "no tutorials found"
    assert {t.name[:2] for t in TUTORIALS} == set(EXPECTED)


def test_the_readme_lists_every_lesson_and_no_other():
    """The README's list of lessons names each script in tutorials/, and no script that is not there."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    listed = set(re.findall(r"`(\d\d_[a-z_]+\.py)`", readme))
    assert listed == {t.name for t in TUTORIALS}


def non_background_fraction(png):
    from skimage import io as skio

    img = skio.imread(png)[..., :3].astype(float)
    return float(np.mean(np.abs(img - 255).sum(axis=2) > 30))


def _environment(script, out, smoke):
    env = {"REFERENCE_OUT": str(out), "REFERENCE_SMOKE": "1" if smoke else "0"}
    if "real_rig" in script.name:
        from conftest import ICT_PATH

        if not ICT_PATH.exists():
            pytest.skip(f"the ICT face rig is not at {ICT_PATH}")
        env["REFERENCE_ICT"] = str(ICT_PATH)
    return env


def _out(script, tmp_path, tmp_path_factory, mode):
    """Where a lesson writes: its own folder, except that the two ICT lessons share one per mode,
    as they do for a learner (lesson 11 reads the flesh lesson 10 stored; run alone, it builds it)."""
    if "real_rig" not in script.name:
        return tmp_path / "out"
    shared = tmp_path_factory.getbasetemp() / f"real_rig_{mode}"
    shared.mkdir(exist_ok=True)
    return shared


def _check_outputs(script, out):
    pictures = list(out.glob("*.png"))
    assert pictures, "the lesson left no picture"
    for png in pictures:
        assert non_background_fraction(png) > 0.05, f"{png.name} is blank"
    nn = script.name[:2]
    checks = json.loads((out / f"{nn}_checks.json").read_text())
    for pattern, (lo, hi) in EXPECTED[nn].items():
        hits = {k: v for k, v in checks.items() if re.fullmatch(pattern, k)}
        assert hits, f"lesson {nn} printed no check matching {pattern!r}; it has {sorted(checks)}"
        for k, v in hits.items():
            assert lo <= v <= hi, f"lesson {nn}: {k} = {v:.3g}, expected in [{lo:g}, {hi:g}]"


def test_the_lessons_and_docs_hold_no_control_characters():
    """A backslash escape lost in writing (``\\t`` of ``\\text`` read as a tab, ``\\f`` of ``\\frac``
    as a form feed) breaks a formula silently: no character below U+0020 but the newline."""
    root = Path(__file__).resolve().parents[1]
    files = [*TUTORIALS, root / "README.md", *(root / "docs").rglob("*.md"), *(root / "reference").glob("*.py")]
    bad = {f.name: sorted({hex(ord(c)) for c in f.read_text() if ord(c) < 32 and c != "\n"}) for f in files}
    assert not {k: v for k, v in bad.items() if v}


@pytest.mark.parametrize("script", TUTORIALS, ids=[t.stem for t in TUTORIALS])
def test_lesson_runs_as_a_notebook(script, tmp_path, tmp_path_factory, monkeypatch):
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    out = _out(script, tmp_path, tmp_path_factory, "notebook")
    for k, v in _environment(script, out, smoke=True).items():
        monkeypatch.setenv(k, v)
    nb = jupytext.read(script)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    _check_outputs(script, out)
    assert _inline_pictures(nb) >= 1, "the notebook shows no picture under its cells (viz.show)"


def _inline_pictures(nb) -> int:
    """How many pictures an executed notebook shows in its cells' outputs."""
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


def test_a_notebook_writes_beside_where_it_runs_and_shows_its_picture(tmp_path, monkeypatch):
    """Without REFERENCE_OUT a lesson opened as a notebook writes to ``out/`` in the notebook's
    folder (the kernel's working folder), and shows the picture it wrote under its cell."""
    jupytext = pytest.importorskip("jupytext")
    nbclient = pytest.importorskip("nbclient")
    script = next(t for t in TUTORIALS if t.name.startswith("04_"))  # a second or two: no mesh
    monkeypatch.delenv("REFERENCE_OUT", raising=False)
    nb = jupytext.read(script)
    nbclient.NotebookClient(nb, timeout=600, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}}).execute()
    assert (tmp_path / "out" / "04_material.png").is_file() and (tmp_path / "out" / "04_checks.json").is_file()
    assert _inline_pictures(nb) == 1


def test_the_volumetric_extra_is_refused_in_one_line_naming_its_install(monkeypatch):
    from reference import volumetric

    monkeypatch.setitem(sys.modules, "tetgen", None)  # `import tetgen` raises ImportError
    with pytest.raises(ImportError) as err:
        volumetric.require_tetgen()
    assert 'pip install -e ".[volumetric]"' in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("nn", ["10", "11"])
def test_a_lesson_that_needs_tetgen_says_so_in_one_line(nn, tmp_path):
    """Lessons 10-11 mesh the flesh with TetGen (lesson 11 when lesson 10's file is not there):
    without the extra, run as the README says, they stop with one line naming the install
    command, not a traceback."""
    script = next(t for t in TUTORIALS if t.name.startswith(f"{nn}_"))
    env = dict(os.environ, **_environment(script, tmp_path / "out", smoke=True))
    run = f"import runpy, sys; sys.modules['tetgen'] = None; runpy.run_path({str(script)!r}, run_name='__main__')"
    proc = subprocess.run([sys.executable, "-c", run], env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'pip install -e ".[volumetric]"' in lines[0] and lines[0].startswith(f"lesson {nn}")


@pytest.mark.slow
@pytest.mark.parametrize("script", TUTORIALS, ids=[t.stem for t in TUTORIALS])
def test_lesson_runs_as_the_readme_says(script, tmp_path, tmp_path_factory):
    """``python tutorials/NN_name.py`` from the repository root, at its default size (no SMOKE)."""
    out = _out(script, tmp_path, tmp_path_factory, "script")
    env = dict(os.environ, **_environment(script, out, smoke=False))
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=1800,
                          cwd=script.parents[1])
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    _check_outputs(script, out)
