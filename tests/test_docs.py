"""The documentation site (docs/conf.py): its sources name every lesson and every module; built
(without running the lessons) with warnings as errors, every page opens in a headless Chromium
with every picture loaded, every internal link and anchor resolving and a silent console."""

import importlib.util
import re
import shutil
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))
import reference_docs  # noqa: E402  (the site's docstring and lesson bridges; imports no Sphinx)


def _toctree_entries(page: Path) -> set[str]:
    entries = set()
    for block in re.findall(r"```\{toctree\}\n(.*?)```", page.read_text(), flags=re.S):
        entries |= {line.strip() for line in block.splitlines() if line.strip() and not line.startswith(":")}
    return entries


def test_the_site_names_every_lesson():
    lessons = {f"/tutorials/{p.stem}" for p in ROOT.glob(reference_docs.LESSONS)}
    named = {e for e in _toctree_entries(DOCS / "index.md") if e.startswith("/tutorials/")}
    assert lessons, "no lesson found"
    assert named == lessons, (f"the Lessons toctree of docs/index.md: missing {sorted(lessons - named)}, "
                              f"unknown {sorted(named - lessons)}")


def test_the_site_documents_every_module():
    modules = {"reference"} | {f"reference.{p.stem}" for p in (ROOT / "reference").glob("*.py") if p.stem != "__init__"}
    pages = {p.stem: p.read_text() for p in (DOCS / "api").glob("*.rst")}
    documented = {m for text in pages.values() for m in re.findall(r"^\.\. automodule:: (\S+)$", text, flags=re.M)}
    assert documented == modules, (f"docs/api/: no page for {sorted(modules - documented)} (add "
                                   "docs/api/reference.NAME.rst, three lines like its neighbours', and list it "
                                   f"in docs/api/index.md); pages of no module {sorted(documented - modules)}")
    assert _toctree_entries(DOCS / "api" / "index.md") == set(pages), "docs/api/index.md lists every page of docs/api/"


def test_an_equation_after_a_paragraph_is_shown_as_written():
    lines = ["The force,", "", "    f = K (M - I X),     |x| its norm", "", "Parameters", "----------",
             "x : ndarray", "    The positions.", "", "    A second paragraph of x's description.",
             "", "* a list", "", "      not an equation: a list's continuation", "", "Done::", "", "    code"]
    out = reference_docs.equations_as_written(lines)
    assert out[:5] == ["The force,", "", ".. code-block:: text", "", "    f = K (M - I X),     |x| its norm"]
    assert out[5:] == lines[3:], "a description's second paragraph, a list and a literal block are left alone"


def _site_tools():
    for module in ("sphinx", "myst_nb", "furo", "jupytext", "playwright"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[docs]')")
    if importlib.util.find_spec("sphinx-mathjax-offline") is None:
        pytest.skip("sphinx-mathjax-offline is not installed (pip install -e '.[docs]')")
    browser = next((shutil.which(b) for b in ("chromium", "chromium-browser") if shutil.which(b)), None)
    if browser is None:
        pytest.skip("no Chromium on PATH (Debian: apt-get install chromium)")
    return browser


# what each page reports once loaded and typeset: its pictures, links, anchors and maths errors
_PAGE_REPORT = """async () => {
  if (window.MathJax && MathJax.startup && MathJax.startup.promise) { await MathJax.startup.promise; }
  const images = Array.from(document.images);
  images.forEach(i => { i.loading = "eager"; });
  await Promise.all(images.map(i => i.decode().catch(() => null)));
  return {
    images: images.map(i => [i.currentSrc || i.src, i.complete && i.naturalWidth > 0]),
    links: Array.from(document.querySelectorAll("a[href]"), a => a.href),
    ids: Array.from(document.querySelectorAll("[id]"), e => e.id),
    math_errors: Array.from(document.querySelectorAll(".math"))  // left as source, an error, an unknown macro
      .filter(e => !e.querySelector("mjx-container") || e.querySelector("mjx-merror, [mathcolor=red]"))
      .map(e => e.textContent.slice(0, 80)),
    math: document.querySelectorAll("mjx-container").length,
  };
}"""


def browse(html: Path, browser: str) -> tuple[list[str], int]:
    """Open every page under ``html`` in headless Chromium: what is wrong (pictures not loaded,
    links to missing files or anchors, console and script errors, failed loads, maths errors),
    and how many formulas MathJax typeset."""
    from playwright.sync_api import sync_playwright

    problems, ids, anchors, math = [], {}, [], 0
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=browser)
        page = chromium.new_page()
        here = {"page": None}
        page.on("console", lambda m: m.type == "error" and problems.append(f"{here['page']}: console: {m.text}"))
        page.on("pageerror", lambda e: problems.append(f"{here['page']}: script error: {e}"))
        page.on("requestfailed", lambda r: problems.append(f"{here['page']}: failed to load {r.url}"))
        for path in sorted(html.rglob("*.html")):
            here["page"] = name = path.relative_to(html).as_posix()
            page.goto(path.as_uri(), wait_until="load")
            report = page.evaluate(_PAGE_REPORT)
            ids[path.resolve()] = set(report["ids"])
            math += report["math"]
            problems += [f"{name}: picture not loaded: {src}" for src, ok in report["images"] if not ok]
            problems += [f"{name}: maths error: {e}" for e in report["math_errors"]]
            for href in report["links"]:
                url = urlsplit(href)
                if url.scheme != "file":
                    continue
                target = Path(unquote(url.path))
                if not target.is_file():
                    problems.append(f"{name}: link to a missing file {target}")
                elif url.fragment and target.suffix == ".html":
                    anchors.append((name, target.resolve(), unquote(url.fragment)))
        chromium.close()
    problems += [f"{name}: no anchor #{frag} in {target.name}" for name, target, frag in anchors
                 if target in ids and frag not in ids[target]]
    return list(dict.fromkeys(problems)), math


@pytest.mark.slow
def test_the_site_builds_and_every_page_loads_in_a_browser(tmp_path):
    browser = _site_tools()
    html = tmp_path / "html"
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-b", "html", "-c", "docs",
                           "-d", str(tmp_path / "doctrees"), "-D", f"nb_execution_cache_path={tmp_path / 'cache'}",
                           ".", str(html)], cwd=ROOT, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]

    pages = sorted(html.rglob("*.html"))
    assert {f"tutorials/{p.stem}.html" for p in ROOT.glob(reference_docs.LESSONS)} <= {
        p.relative_to(html).as_posix() for p in pages}
    problems, math = browse(html, browser)
    assert not problems, "\n".join(problems[:40])
    assert math > 0, "no page typeset any maths (the lessons' equations)"
