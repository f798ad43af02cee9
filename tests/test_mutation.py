"""The quick rows of the mutation check (tests/mutation.py): a derivative scaled by 1 + 1e-3
must make its tests fail.  The whole table runs on demand: ``python tests/mutation.py``."""

import mutation
import pytest


@pytest.mark.parametrize("name", mutation.QUICK)
def test_a_wrong_derivative_is_caught(name):
    caught, _, last = mutation.run(name)
    assert caught, f"{name}: the tests passed with the derivative scaled by {mutation.SCALE} ({last})"


def test_the_unmutated_tests_pass():
    """The check means something only if the same tests pass without the mutation."""
    failed, _, last = mutation.run(None, mutation.MUTATIONS[mutation.QUICK[0]][3])
    assert not failed and "passed" in last, last


def test_every_row_names_a_real_derivative():
    import importlib

    for name, (module, path, how, files) in mutation.MUTATIONS.items():
        owner = importlib.import_module(module)
        for part in path.split("."):
            owner = getattr(owner, part)  # raises if the row names nothing
        assert callable(owner), name
        assert how.split(":")[0] in ("scale", "objective"), name
        for f in files:
            assert (mutation.HERE / f).is_file(), f"{name}: no test file {f}"


def test_no_row_is_written_twice():
    """A dict literal keeps the last of two equal keys without a word: a row written twice would
    silently drop the first one's test files."""
    import ast

    tree = ast.parse((mutation.HERE / "mutation.py").read_text())
    table = next(n.value for n in ast.walk(tree) if isinstance(n, ast.Assign)
                 and any(getattr(t, "id", None) == "MUTATIONS" for t in n.targets))
    keys = [k.value for k in table.keys]
    assert len(keys) > 20 and len(keys) == len(set(keys)), sorted({k for k in keys if keys.count(k) > 1})
