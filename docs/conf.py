"""Sphinx configuration of the documentation site: the lessons, the API reference, the guides.

Build it from the repository root (the source folder is the checkout, this folder holds only the
configuration, so that every link the Markdown pages make between files of the repository, as
``../benchmarks/README.md`` or ``tutorials/01_blendshape_rig.py``, resolves in the site too)::

    pip install -e ".[docs]"
    python -m sphinx -W --keep-going -b html -c docs . docs/_build/html

That build runs no lesson: each page shows the lesson's text and code, and the outputs (its
printed checks and pictures) of an executed run where ``docs/_build/.jupyter_cache`` holds one
for exactly this code.  Internal links are checked by the same build: MyST warns of a link to a
page or a section that does not exist, and ``-W`` makes that an error (tests/test_docs.py also
follows every link of the built pages in a browser).  The full build executes every lesson that
has no run of its current code, stores the runs in that cache and shows them (lessons 10-11 need
the ICT rig: ``REFERENCE_ICT=.../ict_face.npz``; ``REFERENCE_SMOKE=1`` runs on the tiny face, and
the cache keeps a run by its code alone, not by these variables)::

    python -m sphinx -W --keep-going -b html -c docs -D run_lessons=1 . docs/_build/html

Why Sphinx with myst-nb rather than sphinx-gallery or MkDocs:

* the lessons are jupytext ``py:percent`` files whose text cells are Markdown with ``$...$``
  maths; myst-nb (the engine of Jupyter Book) reads them as they are through jupytext, where
  sphinx-gallery wants a reStructuredText title docstring on top and reads its text blocks as
  reStructuredText, so each lesson would be converted into a gallery copy first;
* the docstrings are reStructuredText with numpy sections (````code````, ``:class:`` roles),
  which autodoc and napoleon render natively and a Markdown docstring renderer (mkdocstrings)
  shows half raw;
* the guides in ``docs/*.md`` are Markdown, which myst-nb's parser (MyST) reads too.

The maths is typeset by a MathJax copy shipped in the ``sphinx-mathjax-offline`` package, so a
page loads nothing from the network.
"""

import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # autodoc documents the checkout's package, installed or not
sys.path.insert(0, str(ROOT / "docs" / "_ext"))

import reference  # noqa: E402

project = "reference"
author = "the reference's authors"
release = version = reference.__version__
copyright = "the authors (MIT licence)"

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx-mathjax-offline",  # (a module name with hyphens: the package's own)
    "reference_docs",  # _ext/: the lessons' reader and the docstrings' equations
]

root_doc = "docs/index"
# the source is the checkout; the site is these files and nothing else of it
include_patterns = ["docs/**.md", "docs/**.rst", "tutorials/[0-9][0-9]_*.py", "benchmarks/README.md"]
exclude_patterns = ["docs/_build", ".venv", ".git", "**/__pycache__", "tutorials/out"]

html_theme = "furo"
html_title = f"reference {release}"

# the lessons: jupytext py:percent notebooks
nb_custom_formats = {".py": "reference_docs.read_lesson"}
nb_execution_mode = "cache"  # a lesson's run is kept for exactly its code; with run_lessons off
# (the quick build) the lessons without a run are shown, not run
nb_execution_cache_path = str(ROOT / "docs" / "_build" / ".jupyter_cache")
nb_execution_timeout = -1  # a lesson at its default size runs for minutes
# a run's pictures and files go under the build folder (lesson 11 reads the flesh lesson 10 stored)
os.environ.setdefault("REFERENCE_OUT", str(ROOT / "docs" / "_build" / "lessons_out"))
nb_execution_raise_on_error = True  # a lesson that fails fails the full build, with its traceback
nb_execution_show_tb = True
nb_merge_streams = True
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3  # links to a guide's section (``using.md#...``) resolve

# the API reference
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}
napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False

