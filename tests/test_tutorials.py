"""Every tutorial runs as a script (on the tiny face) and leaves its picture."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

TUTORIALS = sorted((Path(__file__).resolve().parents[1] / "tutorials").glob("[0-9][0-9]_*.py"))


def test_tutorials_exist():
    assert TUTORIALS, "no tutorials found"


def non_background_fraction(png):
    from skimage import io as skio

    img = skio.imread(png)[..., :3].astype(float)
    return float(np.mean(np.abs(img - 255).sum(axis=2) > 30))


@pytest.mark.parametrize("script", TUTORIALS, ids=[t.stem for t in TUTORIALS])
def test_tutorial_runs(script, tmp_path):
    env = dict(os.environ, REFERENCE_SMOKE="1", REFERENCE_OUT=str(tmp_path))
    if "real_rig" in script.name:
        from conftest import ICT_PATH

        if not ICT_PATH.exists():
            pytest.skip(f"the ICT face rig is not at {ICT_PATH}")
        env["REFERENCE_ICT"] = str(ICT_PATH)
    proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    pictures = list(tmp_path.glob("*.png"))
    assert pictures, "the tutorial left no picture"
    for png in pictures:
        assert non_background_fraction(png) > 0.05, f"{png.name} is blank"
