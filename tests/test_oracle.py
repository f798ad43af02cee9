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
    """Here and in a fresh process (no memo of a solve shared): the same bytes."""
    a = oracle.dump(tmp_path / "a")
    subprocess.run([sys.executable, "-m", "reference", "oracle", "dump", str(tmp_path / "b")], check=True,
                   capture_output=True)
    b = tmp_path / "b"
    files = sorted(p.name for p in a.iterdir())
    assert len(files) == len(oracle.cases()) + 1 and "manifest.json" in files
    for name in files:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    with np.load(a / "sh_basis__tiny_normals.npz") as z:  # the file holds inputs and the answer
        np.testing.assert_array_equal(z["output"], oracle.reference_output(oracle.select("sh_basis*")[0]))


def test_every_contract_function_has_a_case():
    assert {c.function for c in oracle.cases()} == set(oracle.CONTRACT)


def test_the_reference_passes_its_own_cases_and_its_own_dump(tmp_path):
    refusals = {c.name for c in oracle.cases() if c.refuse}
    assert len(refusals) >= 2
    for golden in (None, oracle.dump(tmp_path)):
        rows = oracle.check(_Reference(), golden=golden)
        assert len(rows) == len(oracle.cases())
        for r in rows:
            assert r.status == "pass", oracle.format_rows([r])
            assert (r.case in refusals and r.note.startswith("refused")) or r.max_abs == 0.0, oracle.format_rows([r])


def test_the_cases_exercise_their_terms():
    """Each case reaches the part of its function it is there for (a case that did not would pass
    a backend that drops that part)."""
    out = {c.name: oracle.reference_output(c) for c in oracle.cases() if not c.refuse}
    for name in ("teeth_forces/cranium", "teeth_forces/jaw_30deg"):
        assert np.abs(out[name]).max() > 1.0, name  # vertices inside the ellipsoid
    exact = oracle.reference_output(oracle.select("first_piola_derivative/states_0")[0])
    clamped = out["projected_stiffness/states_0"]
    assert np.abs(clamped - exact).max() > 1.0  # some eigenvalues were negative and clamped
    case = oracle.select("quasistatic_solve*")[0]
    moved = np.abs(out[case.name] - case.inputs["X_rest"]).max()
    assert moved > 0.1 and np.abs(out["dX_da/tiny_jaw_open"]).max() > 0.1
    a = out["activations/every_band"]
    assert (a == 0).sum() >= 2 and (a == 1).sum() >= 2 and ((a > 0) & (a < 1)).sum() >= 4
    image = out["render_image/tiny_32x24"]
    covered = out["render_depth/tiny_32x24"] > 0
    assert 0.2 < covered.mean() < 0.9  # the face and a background around it (silhouette edges)
    assert np.abs(out["render_dI_dx/tiny_32x24"]).max() > 0.1 and image.max() > 0.1


def test_the_float32_rule():
    """A backend answering in float32 from float32 inputs is held to float32's epsilon: the
    reference rounded to float32 passes it and fails the float64 rule."""
    class Single:
        @staticmethod
        def energy_density(F, d, a, material):
            assert F.dtype == np.float32  # the inputs came in single precision
            return _Reference().energy_density(F.astype(float), d.astype(float), a.astype(float),
                                               material).astype(np.float32)

    rows = oracle.check(Single(), "energy_density/states_*", dtype="float32")
    assert rows and all(r.status == "pass" and r.max_abs > 0 for r in rows), oracle.format_rows(rows)
    assert all(r.tol == oracle.CONDITION["energy_density"] * oracle.EPS["float32"] for r in rows)
    with pytest.raises(AssertionError):  # at float64 the backend sees float64 inputs
        Single.energy_density(**oracle.select("energy_density/states_0")[0].inputs)


class _WithoutTheFace:
    """The JAX backend less its face solve (half a minute of autodiff Newton steps: the slow tier's)."""

    def __init__(self, backend):
        self._backend = backend

    def __getattr__(self, name):
        if name.startswith("face_"):
            raise AttributeError(name)
        return getattr(self._backend, name)


def test_the_jax_backend_passes_every_case():
    pytest.importorskip("jax")
    rows = oracle.check(_WithoutTheFace(oracle.load_backend(str(BACKENDS / "jax_backend.py"))))
    implemented = [r for r in rows if r.status != "skip"]
    assert all(r.status == "pass" for r in implemented), oracle.format_rows(rows)
    assert {r.case.split("/")[0] for r in rows if r.status == "skip"} <= {
        "render_image", "render_depth", "render_dI_dx", "render_dI_dalbedo", "render_dI_dgamma", "pyramid",
        "face_solve", "face_dX_da"}
    # autodiff of the energy agrees with the hand-derived P and dP/dF to round-off, not just within tol;
    # its own Newton solve and implicit derivatives agree with the reference's far below the solve's floor
    worst = {r.case.split("/")[0]: r.max_rel for r in implemented}
    assert worst["first_piola"] < 1e-14 and worst["first_piola_derivative"] < 1e-13 and worst["fvm_hessian"] < 1e-13
    assert worst["projected_stiffness"] < 1e-13 and worst["quasistatic_solve"] < 1e-12 and worst["dX_da"] < 1e-11


@pytest.mark.slow
def test_the_jax_backend_solves_the_face_with_contact():
    pytest.importorskip("jax")
    rows = oracle.check(oracle.load_backend(str(BACKENDS / "jax_backend.py")), "face*")
    assert len(rows) == 2 and all(r.status == "pass" for r in rows), oracle.format_rows(rows)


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
    assert main(["oracle", "check", "--backend", str(BACKENDS / "broken_backend.py"), "--golden", "/nonexistent"]) == 2
    assert "manifest.json" in capsys.readouterr().err


def test_the_command_line_against_golden_files_in_float32(tmp_path, capsys):
    assert main(["oracle", "dump", str(tmp_path)]) == 0
    capsys.readouterr()
    code = main(["oracle", "check", "--backend", str(BACKENDS / "broken_backend.py"), "--golden", str(tmp_path),
                 "--cases", "tracks_forces*", "--dtype", "float32"])
    out = capsys.readouterr().out
    assert code == 0 and "tracks_forces/tiny" in out and "1 pass" in out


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
    assert proc.returncode == 0 and "2 passed" in proc.stdout, proc.stdout + proc.stderr  # the two SH cases


def test_the_lip_case_crosses_every_band_of_the_penalty():
    from reference.collisions import signed_distance

    case = oracle.select("lip_forces*")[0]
    X, pairs, onset, delta = (case.inputs[k] for k in ("X", "pairs", "onset", "delta"))
    s, _ = signed_distance(*(X[pairs[:, i]] for i in range(4)))
    g = onset - s
    assert (g < 0).sum() >= 3 and ((g > 0) & (g < delta)).sum() >= 3 and (g > delta).sum() >= 3
    assert (onset < delta).sum() >= 3  # and pairs with a rest onset below delta


def test_a_backend_that_ignores_the_stiffness_per_tet_fails_those_cases():
    ref = oracle._reference_functions()

    class Ignores:  # the reference's own forces, with the skin layer's factors dropped
        @staticmethod
        def fvm_forces(stiffness=None, **inputs):
            return ref["fvm_forces"](**inputs)

    rows = {r.case: r for r in oracle.check(Ignores(), "fvm_forces/*")}
    assert rows["fvm_forces/tiny_deformed"].status == "pass"  # no factors there: the same answer
    assert rows["fvm_forces/tiny_stiffness_per_tet"].status == "FAIL"
