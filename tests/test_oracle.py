"""The oracle (reference/oracle.py): reproducible golden files, the reference passing its own
cases, the JAX backend (autodiff of the energies) passing every case it implements, a broken
backend failing exactly its broken cases, malformed backends reported in rows."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from reference import oracle
from reference.__main__ import main

BACKENDS = Path(__file__).resolve().parents[1] / "backends"


class _Reference:
    """The reference itself as a backend."""

    def __init__(self):
        for name, fn in oracle._reference_functions().items():
            setattr(self, name, fn)


def test_the_dump_is_the_same_bytes_twice(tmp_path):
    a, b = oracle.dump(tmp_path / "a"), oracle.dump(tmp_path / "b")
    files = sorted(p.name for p in a.iterdir())
    assert len(files) == len(oracle.cases()) + 1 and "manifest.json" in files
    for name in files:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    with np.load(a / "sh_basis__tiny_normals.npz") as z:  # the file holds inputs and the answer
        np.testing.assert_array_equal(z["output"], oracle.reference_output(oracle.select("sh_basis*")[0]))


def test_every_contract_function_has_a_case():
    assert {c.function for c in oracle.cases()} == set(oracle.CONTRACT)


def test_the_reference_passes_its_own_cases():
    rows = oracle.check(_Reference())
    assert rows and all(r.status == "pass" and r.max_abs == 0.0 for r in rows), oracle.format_rows(rows)


def test_the_jax_backend_passes_every_case():
    pytest.importorskip("jax")
    rows = oracle.check(oracle.load_backend(str(BACKENDS / "jax_backend.py")))
    assert all(r.status == "pass" for r in rows), oracle.format_rows(rows)
    # autodiff of the energy agrees with the hand-derived P and dP/dF to round-off, not just within tol
    worst = {r.case.split("/")[0]: r.max_rel for r in rows}
    assert worst["first_piola"] < 1e-14 and worst["first_piola_derivative"] < 1e-13 and worst["fvm_hessian"] < 1e-13


def test_a_broken_backend_fails_exactly_its_cases():
    broken = oracle.load_backend(str(BACKENDS / "broken_backend.py"))
    rows = oracle.check(broken)
    by = {}
    for r in rows:
        by.setdefault(r.case.split("/")[0], set()).add(r.status)
    for fn in broken.BROKEN:
        assert by[fn] == {"FAIL"}, (fn, oracle.format_rows(rows))
    assert by["energy_density"] == {"pass"} and by["tracks_forces"] == {"pass"}
    assert by["fvm_hessian"] == {"skip"} and by["laplacian"] == {"skip"}  # not implemented: skipped, not passed


def test_a_malformed_backend_gets_clear_rows():
    class Bad:
        @staticmethod
        def sh_basis(n):
            return np.zeros((len(n), 8))  # wrong shape

        @staticmethod
        def laplacian(X, tets):
            raise RuntimeError("not today")

        @staticmethod
        def tracks_forces(X, vertices, M, k):
            return np.full(X.shape, np.nan)

        @staticmethod
        def rig_evaluate(**kw):
            return np.zeros((len(kw["neutral"]), 3), dtype=np.int64)

    rows = {r.case.split("/")[0]: r for r in oracle.check(Bad())}
    assert rows["sh_basis"].status == "FAIL" and "shape" in rows["sh_basis"].note
    assert rows["laplacian"].status == "error" and "not today" in rows["laplacian"].note
    assert rows["tracks_forces"].status == "FAIL" and "NaN" in rows["tracks_forces"].note
    assert rows["rig_evaluate"].status == "FAIL" and "dtype" in rows["rig_evaluate"].note
    assert rows["first_piola"].status == "skip"


def test_the_command_line(capsys):
    assert main(["oracle", "check", "--backend", str(BACKENDS / "broken_backend.py"), "--cases", "sh_basis*"]) == 1
    out = capsys.readouterr().out
    assert "sh_basis/tiny_normals" in out and "FAIL" in out
    assert main(["oracle", "check", "--backend", "no_such_backend_module"]) == 2
    assert "cannot import" in capsys.readouterr().err
    assert main(["oracle", "check", "--backend", str(BACKENDS / "broken_backend.py"), "--cases", "nothing*"]) == 2


def test_the_pytest_entry_from_outside_the_package(tmp_path):
    (tmp_path / "test_my_backend.py").write_text(
        "import numpy as np\n"
        "from reference import render\n"
        "from reference.oracle import pytest_check\n"
        "class MyBackend:\n"
        "    sh_basis = staticmethod(render.sh_basis)\n"
        "test_against_reference = pytest_check(MyBackend, 'sh_basis*')\n")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0 and "1 passed" in proc.stdout, proc.stdout + proc.stderr


def test_the_lip_case_crosses_every_band_of_the_penalty():
    from reference.collisions import signed_distance

    case = oracle.select("lip_forces*")[0]
    X, pairs, onset, delta = (case.inputs[k] for k in ("X", "pairs", "onset", "delta"))
    s, _ = signed_distance(*(X[pairs[:, i]] for i in range(4)))
    g = onset - s
    assert (g < 0).sum() >= 3 and ((g > 0) & (g < delta)).sum() >= 3 and (g > delta).sum() >= 3
    assert (onset < delta).sum() >= 3  # and pairs with a rest onset below delta
