"""The package's map (docs/MAP.md) against the code: every module has a row, and a module imports
only modules in rows above its own, the lazy imports inside functions included."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "reference"


def rows(text: str) -> dict[str, int]:
    """``{module: its row in the map's table}``, from rows ``| layer | `a`, `b` | ... |``."""
    out = {}
    for row, m in enumerate(re.finditer(r"^\| (\d+) \| (.+?) \|", text, re.M)):
        for name in re.findall(r"`(\w+)`", m.group(2)):
            out[name] = row
    return out


def imports(source: str) -> set[str]:
    """The package's modules that ``source`` imports, at the top or inside a function."""
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            out.update([node.module.split(".")[0]] if node.module else [a.name for a in node.names])
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("reference."):
            out.add(node.module.split(".")[1])
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == "reference":
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name.split(".")[1] for a in node.names if a.name.startswith("reference."))
    return out


def violations(text: str, sources: dict[str, str]) -> list[str]:
    where = rows(text)
    out = [f"{m}: no row in the map" for m in sorted(sources) if m not in where]
    for m, src in sorted(sources.items()):
        for d in sorted(imports(src) & set(sources)):
            if d != m and m in where and d in where and where[d] >= where[m]:
                out.append(f"{m} (row {where[m]}) imports {d} (row {where[d]}), which is not above it")
    return out


def test_every_module_is_on_the_map_and_imports_only_rows_above_it():
    sources = {p.stem: p.read_text() for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    assert len(sources) > 30
    assert violations((ROOT / "docs" / "MAP.md").read_text(), sources) == []


@pytest.mark.parametrize("source, expected", [
    ("def f():\n    from .top import x\n", "bottom (row 0) imports top (row 1), which is not above it"),
    ("from reference import top\n", "bottom (row 0) imports top (row 1), which is not above it"),
    ("import reference.top\n", "bottom (row 0) imports top (row 1), which is not above it"),
])
def test_an_import_up_the_map_is_found(source, expected):
    """The check can fail: a lazy import, a package import and a plain import of a room below."""
    text = "| 0 | `bottom` | x | |\n| 1 | `top` | y | |\n"
    assert violations(text, {"bottom": source, "top": "from . import bottom\n"}) == [expected]
    assert violations(text, {"bottom": "", "top": "", "lost": ""}) == ["lost: no row in the map"]


def test_every_library_function_reads_in_about_one_screen():
    """No function of the package runs past about 60 lines after its docstring (issue 36: a
    function reads as its steps); the check can fail (a long function is caught)."""
    def too_long(source: str, limit: int = 65) -> list[str]:
        out = []
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                body = node.body
                has_doc = isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str) and len(body) > 1
                first = body[1].lineno if has_doc else body[0].lineno
                if node.end_lineno - first + 1 > limit:
                    out.append(f"{node.name}: {node.end_lineno - first + 1} lines")
        return out

    long = {p.stem: too_long(p.read_text()) for p in PACKAGE.glob("*.py")}
    assert {k: v for k, v in long.items() if v} == {}
    assert too_long("def f():\n    '''doc'''\n" + "    x = 1\n" * 70) == ["f: 70 lines"]


def _long_signatures(sources: dict, limit: int = 8) -> list[str]:
    """Functions with more than ``limit`` named parameters (not ``self``/``cls``, ``*args`` or
    ``**kwargs``, nor one annotated with a record: a frozen dataclass of the package, such as
    an options record)."""
    records = set()
    for source in sources.values():
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, ast.ClassDef) and any(
                    isinstance(d, ast.Call) and getattr(d.func, "id", "") == "dataclass"
                    and any(k.arg == "frozen" and getattr(k.value, "value", False) for k in d.keywords)
                    for d in node.decorator_list):
                records.add(node.name)

    def is_record(arg) -> bool:
        text = ast.unparse(arg.annotation) if arg.annotation is not None else ""
        return any(part.strip().strip("'\"") in records for part in text.split("|"))

    out = []
    for module, source in sources.items():
        for node in ast.walk(ast.parse(source)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                named = [x for x in a.posonlyargs + a.args + a.kwonlyargs
                         if x.arg not in ("self", "cls") and not is_record(x)]
                if len(named) > limit:
                    out.append(f"{module}.{node.name}: {len(named)} parameters")
    return out


def test_no_library_function_takes_more_than_about_eight_parameters():
    """Long signatures become records (issue 36): a function takes at most 8 named parameters
    besides its options records; the check can fail (a long one is caught, a record is not
    counted)."""
    sources = {p.stem: p.read_text() for p in PACKAGE.glob("*.py")}
    assert _long_signatures(sources) == []
    nine = "def f(a, b, c, d, e, f, g, h, i):\n    pass\n"
    assert _long_signatures({"m": nine}) == ["m.f: 9 parameters"]
    record = "@dataclass(frozen=True)\nclass FOptions:\n    x: int = 1\n"
    assert _long_signatures({"m": record + nine.replace("i)", "i: FOptions | None = None)")}) == []
