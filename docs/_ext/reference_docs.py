"""The site's two bridges between the repository's sources and Sphinx (docs/conf.py loads it).

* The lessons are jupytext ``py:percent`` files without a kernel in their header; they are read
  as Python notebooks (:func:`read_lesson`), and the quick build shows a lesson's outputs only
  where the jupyter cache holds a run of exactly its code (``run_lessons``).
* The docstrings write an equation as an indented plain-text block after a paragraph, the way
  numpy's and scipy's do; reStructuredText would read it as a quotation, fold its lines and take
  ``|x|`` for a substitution.  Such a block is shown as written, in a literal block
  (:func:`equations_as_written`).
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
LESSONS = "tutorials/[0-9][0-9]_*.py"
KERNEL = {"name": "python3", "display_name": "Python 3", "language": "python"}


def read_lesson(text: str):
    """A lesson's text as a notebook that runs and highlights as Python (nbformat 4)."""
    import jupytext

    notebook = jupytext.reads(text, fmt="py:percent")
    notebook.metadata.setdefault("kernelspec", dict(KERNEL))
    return notebook


def lessons_without_a_run(cache_path: str) -> list[str]:
    """The lessons whose code has no executed run in the jupyter cache at ``cache_path``."""
    lessons = sorted(ROOT.glob(LESSONS))
    missing = [f"tutorials/{p.name}" for p in lessons]
    if not Path(cache_path).is_dir():
        return missing
    from jupyter_cache import get_cache

    cache = get_cache(cache_path)
    for path in lessons:
        try:
            cache.match_cache_notebook(read_lesson(path.read_text()))
            missing.remove(f"tutorials/{path.name}")
        except KeyError:
            pass
    return missing


_MARKUP = re.compile(r"\s*(\.\. |>>>|[-*+] |\d+\. |:)")  # directives, doctests, lists, fields


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip())


def equations_as_written(lines: list[str]) -> list[str]:
    """Show each block indented four or more columns past the paragraph before it (with a blank
    line between) as plain literal text, unless that paragraph already introduces one (``::``) or
    the block is markup of its own (a directive, a doctest, a list, a field)."""
    out: list[str] = []
    previous = None  # the last non-blank line before the current run of blank lines
    blank = False
    for line in lines:
        if not line.strip():
            blank = True
            out.append(line)
            continue
        if (blank and previous is not None and _indent(line) >= _indent(previous) + 4
                and not previous.rstrip().endswith("::") and not _MARKUP.match(line)
                and not _MARKUP.match(previous)):
            out += [" " * _indent(previous) + ".. code-block:: text", ""]
        out.append(line)
        previous, blank = line, False
    return out


def _process_docstring(app, what, name, obj, options, lines):
    lines[:] = equations_as_written(lines)


def _exclude_unexecuted(app, config):
    if not config.run_lessons:  # the quick build: a lesson without a run is shown, not run
        config.nb_execution_excludepatterns = lessons_without_a_run(config.nb_execution_cache_path)


def setup(app):
    app.add_config_value("run_lessons", False, "env", bool)
    app.connect("config-inited", _exclude_unexecuted, priority=900)
    app.connect("autodoc-process-docstring", _process_docstring, priority=100)  # before napoleon
    return {"parallel_read_safe": True, "parallel_write_safe": True}
