"""The release: one version, stated once and agreed with by the CHANGELOG and CITATION.cff; a wheel
whose metadata carries the version, the licence, the paper's citation and the ``face-reference``
command; and that wheel, installed into a fresh virtual environment, running the demo outside the
source tree.

The fast tests ask setuptools for the wheel's metadata alone (the PEP 517 hook pip calls first); the
slow one builds the sdist and the wheel from a copy of the tree and installs the wheel.
"""

import email.parser
import fnmatch
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import pytest

import reference
from reference import io

REPO = Path(__file__).resolve().parents[1]
PAPER = "High-Quality Face Capture Using Anatomical Muscles"
# the demo's pictures with --experiments none and no ICT rig
PICTURES = ["face_neutral", "face_blendshapes", "blendshape_regions", "face_jaw", "jaw_weights", "face_render",
            "face_muscles_jaw", "face_muscles_expressions", "face_simulated", "face_simulated_activations"]
# what the installed wheel must not see of this environment: the source tree's own distribution (its
# editable install), the path files that would put the source tree back on sys.path, and the tools
# the fresh environment has its own copies of
NOT_SHARED = {"reference", "data_small", "pip", "setuptools", "pkg_resources", "_distutils_hack", "__pycache__"}


def changelog_releases():
    """The CHANGELOG's release headings, newest first: (version, date)."""
    text = (REPO / "CHANGELOG.md").read_text(encoding="utf-8")
    return re.findall(r"^## \[(\d+\.\d+\.\d+)\] - (\d{4}-\d{2}-\d{2})$", text, flags=re.MULTILINE)


def citation_field(name):
    match = re.search(rf"^{name}:\s*(\S+)\s*$", (REPO / "CITATION.cff").read_text(encoding="utf-8"), re.MULTILINE)
    assert match, f"CITATION.cff has no top-level {name}"
    return match.group(1)


@pytest.fixture(scope="module")
def wheel_metadata(tmp_path_factory):
    """The wheel's .dist-info as setuptools prepares it before a build (it writes nothing into the tree)."""
    out = tmp_path_factory.mktemp("metadata")
    proc = subprocess.run([sys.executable, "-c", "import sys; from setuptools import build_meta as b; "
                           "print(b.prepare_metadata_for_build_wheel(sys.argv[1]))", str(out)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out / proc.stdout.strip().splitlines()[-1]


def test_the_version_is_stated_once_and_the_changelog_and_citation_agree():
    assert re.fullmatch(r"\d+\.\d+\.\d+", reference.__version__)
    stated = [p for p in [*REPO.glob("reference/*.py"), *REPO.glob("data_small/*.py")]
              if re.search(r"^__version__\s*=", p.read_text(encoding="utf-8"), re.MULTILINE)]
    assert stated == [REPO / "reference" / "__init__.py"]
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    assert 'version = { attr = "reference.__version__" }' in pyproject  # pyproject reads it, states none
    assert not re.search(r"^version\s*=\s*\"", pyproject, re.MULTILINE)
    releases = changelog_releases()
    assert releases and releases[0][0] == reference.__version__, releases[:1]
    numbers = [tuple(map(int, v.split("."))) for v, _ in releases]
    assert numbers == sorted(set(numbers), reverse=True) and releases[-1][0] == "0.1.0"  # newest first, once each
    assert citation_field("version") == reference.__version__
    assert citation_field("date-released") == releases[0][1]


def test_the_wheels_metadata_has_the_version_the_licence_the_citation_and_the_command(wheel_metadata):
    meta = email.parser.Parser().parsestr((wheel_metadata / "METADATA").read_text(encoding="utf-8"))
    assert meta["Name"] == "reference" and meta["Version"] == reference.__version__
    assert meta["License-Expression"] == "MIT" and meta.get_all("License-File") == ["LICENSE"]
    assert (wheel_metadata / "licenses" / "LICENSE").read_text(encoding="utf-8").startswith("MIT License")
    # the long description (the README) carries the paper's BibTeX entry
    entry = re.search(r"@InProceedings\{[^@]*?\n\}", meta.get_payload())
    assert entry, "the README in the wheel's long description has no BibTeX entry"
    assert PAPER in entry.group(0) and "Bao" in entry.group(0) and "2019" in entry.group(0)
    scripts = (wheel_metadata / "entry_points.txt").read_text(encoding="utf-8")
    assert re.search(r"^face-reference = reference\.__main__:main$", scripts, re.MULTILINE), scripts
    from reference.__main__ import main

    assert callable(main)


def test_the_embedded_models_are_package_data():
    from setuptools.config.pyprojecttoml import read_configuration

    config = read_configuration(REPO / "pyproject.toml")["tool"]["setuptools"]
    assert "data_small" in config["packages"]
    patterns = config["package-data"]["data_small"]
    for name in io.DEFAULT_MODELS:
        path = io.default_model_path(name)
        assert path.exists() and any(fnmatch.fnmatch(path.name, p) for p in patterns), (path, patterns)


def _run(args, **kwargs):
    proc = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=600, **kwargs)
    assert proc.returncode == 0, f"{args}:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _fresh_venv(root, env):
    """A new virtual environment that sees this one's packages (the wheel's dependencies) through a path
    file, with no download: a folder of links to this environment's site-packages entries, less this
    project's own and the tools the new environment has itself (installing the dependencies from the index
    instead took about 100 s and 2 GB of disk here, for the same pip check)."""
    venv = root / "venv"
    _run([sys.executable, "-m", "venv", venv], env=env)
    python = venv / "bin" / "python"
    deps = root / "dependencies"
    deps.mkdir()
    for site in {Path(sysconfig.get_paths()[k]).resolve() for k in ("purelib", "platlib")}:
        for entry in site.iterdir():
            key = re.split(r"[-.]", entry.name)[0]
            if key in NOT_SHARED or key.startswith("__editable__") or entry.suffix == ".pth":
                continue
            if not (deps / entry.name).exists():
                (deps / entry.name).symlink_to(entry)
    own_site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         env=env).stdout.strip())
    (own_site / "release_test_dependencies.pth").write_text(f"{deps}\n")
    return venv


@pytest.mark.slow
def test_the_wheel_installs_in_a_fresh_environment_and_runs_the_demo_outside_the_tree(tmp_path):
    # build from a copy: what a fresh clone holds, without this checkout's environment and outputs
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "venv", "build", "dist", "_build",
                                                             "*.egg-info", "__pycache__", ".pytest_cache", "out", "*.png"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    _run([sys.executable, "-m", "build", "--no-isolation", "--outdir", tmp_path / "dist", src], env=env)
    wheels = list((tmp_path / "dist").glob("*.whl"))
    assert [w.name for w in wheels] == [f"reference-{reference.__version__}-py3-none-any.whl"]
    wheel = wheels[0]
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    dist_info = f"reference-{reference.__version__}.dist-info"
    assert {"data_small/face_tiny.npz", "data_small/face_small.npz", "reference/__main__.py",
            f"{dist_info}/licenses/LICENSE"} <= names
    assert not [n for n in names if n.startswith(("tests/", "tutorials/", "benchmarks/", "docs/"))]
    assert wheel.stat().st_size < 5e6  # the two embedded models and the code
    sdist = tmp_path / "dist" / f"reference-{reference.__version__}.tar.gz"
    with tarfile.open(sdist) as t:
        assert {f"reference-{reference.__version__}/{n}" for n in ("CHANGELOG.md", "CITATION.cff", "LICENSE")} \
            <= set(t.getnames())

    venv = _fresh_venv(tmp_path, env)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["VIRTUAL_ENV"] = str(venv)
    python = venv / "bin" / "python"
    _run([python, "-m", "pip", "install", "--no-deps", "--no-index", "--disable-pip-version-check", wheel], env=env)
    check = _run([python, "-m", "pip", "check", "--disable-pip-version-check"], env=env)
    assert "No broken requirements found" in check.stdout

    run = tmp_path / "run"  # a folder outside the source tree
    run.mkdir()
    where = json.loads(_run([python, "-c", "import importlib.metadata as m, json, reference, data_small; "
                             "from reference import io; print(json.dumps([reference.__file__, data_small.__file__, "
                             "str(io.default_model_path('tiny')), reference.__version__, m.version('reference')]))"],
                            cwd=run, env=env).stdout)
    for path in where[:3]:  # the wheel's files, in the fresh environment
        assert Path(path).resolve().is_relative_to(venv.resolve()), path
        assert not Path(path).resolve().is_relative_to(REPO), path
    assert where[3:] == [reference.__version__] * 2

    demo = _run([venv / "bin" / "face-reference", "demo", "--model", "tiny", "--experiments", "none", "--no-ict"],
                cwd=run, env=env)
    assert "wrote:" in demo.stdout
    import matplotlib.image

    for name in PICTURES:
        png = run / "out" / f"{name}.png"
        assert png.exists(), (name, demo.stdout[-2000:])
        assert matplotlib.image.imread(png)[..., :3].std() > 0.01, name  # a picture, not a blank page
