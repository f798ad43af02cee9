"""The oracle (reference/oracle.py): reproducible golden files, the reference passing its own
cases, the JAX backend (autodiff of the energies) passing every case it implements, a broken
backend failing exactly its broken cases, malformed backends reported in rows; the harness of
``oracle check``: backends that exit, hang, crash, implement nothing or refuse with the wrong
error each give their case's row and the check goes on, and backends and golden folders that do
not load give one line naming the file."""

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


def test_a_backend_that_ignores_the_stiffness_per_tet_fails_those_cases():
    ref = oracle._reference_functions()

    class Ignores:  # the reference's own forces, with the skin layer's factors dropped
        @staticmethod
        def fvm_forces(stiffness=None, **inputs):
            return ref["fvm_forces"](**inputs)

    rows = {r.case: r for r in oracle.check(Ignores(), "fvm_forces/*")}
    assert rows["fvm_forces/tiny_deformed"].status == "pass"  # no factors there: the same answer
    assert rows["fvm_forces/tiny_stiffness_per_tet"].status == "FAIL"


# ----------------------------------------------------------------------------- the harness
# Backends written as files, each run by `oracle check` in its worker process on two cheap cases
# (or a refusal and a later case), so that each row shows what became of the broken case and
# that the check went on past it.
_LATER = "from reference.oracle import _reference_functions as _ref\nactivations = _ref()['activations']\n"
_REFUSAL_THEN_SH = "from reference.render import sh_basis\n"
BROKEN_BACKENDS = [  # (name, source, --cases, --timeout, {case: status}, exit status, phrase in its row)
    ("exits", _LATER + "def curve_lengths(C, offsets):\n    import sys\n    sys.exit(0)\n",
     "curve_lengths*,activations*", None,
     {"curve_lengths/three_curves": "exited", "activations/every_band": "pass"}, 1, "status 0"),
    ("hangs", _LATER + "def curve_lengths(C, offsets):\n    import time\n    time.sleep(3600)\n",
     "curve_lengths*,activations*", "2",
     {"curve_lengths/three_curves": "timeout", "activations/every_band": "pass"}, 1, "no answer in 2 s"),
    ("segfaults", _LATER + "def curve_lengths(C, offsets):\n    import os, signal\n"
                           "    os.kill(os.getpid(), signal.SIGSEGV)\n",
     "curve_lengths*,activations*", None,
     {"curve_lengths/three_curves": "crashed", "activations/every_band": "pass"}, 1, "SIGSEGV"),
    ("implements nothing", "def curve_length(C, offsets):  # not a name of the contract\n    return 0.0\n",
     "curve_lengths*,activations*", None,
     {"curve_lengths/three_curves": "skip", "activations/every_band": "skip"}, 1, "not implemented"),
    ("raises the wrong error on a refusal",
     _REFUSAL_THEN_SH + "def energy_density(F, d, a, material):\n    raise RuntimeError('no fibres today')\n",
     "energy_density/refuse*,sh_basis/small*", None,
     {"energy_density/refuse_fibre_not_unit": "FAIL", "sh_basis/small_normals": "pass"}, 1, "requires ValueError"),
    ("raises the right error on a refusal",
     _REFUSAL_THEN_SH + "def energy_density(F, d, a, material):\n    raise ValueError('not unit')\n",
     "energy_density/refuse*,sh_basis/small*", None,
     {"energy_density/refuse_fibre_not_unit": "pass", "sh_basis/small_normals": "pass"}, 0, "refused: ValueError"),
]


def _rows_of(out: str) -> dict:
    return {line.split()[0]: line for line in out.splitlines() if "/" in line.split(" ", 1)[0]}


@pytest.mark.parametrize("name, source, cases, timeout, statuses, code, phrase", BROKEN_BACKENDS,
                         ids=[row[0] for row in BROKEN_BACKENDS])
def test_a_broken_backend_is_its_cases_rows_and_the_check_goes_on(tmp_path, capfd, name, source, cases, timeout,
                                                                 statuses, code, phrase):
    path = tmp_path / "backend.py"
    path.write_text(source)
    argv = ["oracle", "check", "--backend", str(path), "--cases", cases] + (["--timeout", timeout] if timeout else [])
    assert main(argv) == code
    out = capfd.readouterr()
    rows = _rows_of(out.out)
    assert {case: row.split()[1] for case, row in rows.items()} == statuses, out.out
    broken = next(iter(statuses))  # the first case is the broken one (or the refusal)
    assert phrase in rows[broken], rows[broken]
    if code:  # why the exit status is not 0, in one line
        (why,) = out.err.strip().splitlines()
        assert why.startswith("oracle check: ") and ("no case passed" in why or "1 " in why), why
    assert "Traceback" not in out.out + out.err


BAD_LOADS = [  # (name, what to write, argv after "oracle check", the file named in the line)
    ("import raises RuntimeError", {"backend.py": "raise RuntimeError('no GPU here')\n"},
     ["--backend", "{t}/backend.py"], "backend.py"),
    ("syntax error", {"backend.py": "def sh_basis(n:\n    return n\n"}, ["--backend", "{t}/backend.py"],
     "backend.py, line 1"),
    ("missing file", {}, ["--backend", "{t}/none.py"], "none.py"),
    ("exits while imported", {"backend.py": "import sys\nsys.exit(3)\n"}, ["--backend", "{t}/backend.py"],
     "backend.py"),
    ("a timeout that is not positive", {"backend.py": ""}, ["--backend", "{t}/backend.py", "--timeout", "0"],
     "--timeout"),
]


@pytest.mark.parametrize("name, files, argv, named", BAD_LOADS, ids=[row[0] for row in BAD_LOADS])
def test_a_backend_that_does_not_load_is_one_line(tmp_path, capfd, name, files, argv, named):
    for file, text in files.items():
        (tmp_path / file).write_text(text)
    assert main(["oracle", "check", "--cases", "activations*"] + [a.format(t=tmp_path) for a in argv]) == 2
    out = capfd.readouterr()
    (line,) = out.err.strip().splitlines()
    assert line.startswith("error: ") and named in line, line
    assert "Traceback" not in out.out + out.err


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


BAD_GOLDEN = [  # (name, how the golden folder is spoilt, the file named in the line)
    ("truncated npz", lambda g: _truncate(g / "activations__every_band.npz"), "activations__every_band.npz"),
    ("missing npz", lambda g: (g / "activations__every_band.npz").unlink(), "activations__every_band.npz"),
    ("truncated manifest", lambda g: _truncate(g / "manifest.json"), "manifest.json"),
    ("malformed manifest", lambda g: (g / "manifest.json").write_text('{"cases": [{"case": 1}]}'), "manifest.json"),
    ("manifest not an object", lambda g: (g / "manifest.json").write_text("[]"), "manifest.json"),
]


@pytest.fixture(scope="module")
def golden_two_cases(tmp_path_factory):
    """A golden folder of two cheap cases and a backend that passes them (checked once, whole)."""
    folder = tmp_path_factory.mktemp("golden")
    golden = oracle.dump(folder / "golden", "curve_lengths*,activations*")
    (folder / "backend.py").write_text(_LATER + "from reference.muscles import curve_lengths\n")
    rows = oracle.check(str(folder / "backend.py"), golden=golden)
    assert [r.status for r in rows] == ["pass", "pass"], oracle.format_rows(rows)
    return golden, folder / "backend.py"


@pytest.mark.parametrize("name, spoil, named", BAD_GOLDEN, ids=[row[0] for row in BAD_GOLDEN])
def test_a_golden_folder_that_does_not_load_is_one_line(golden_two_cases, tmp_path, capfd, name, spoil, named):
    import shutil

    golden = shutil.copytree(golden_two_cases[0], tmp_path / "golden")
    argv = ["oracle", "check", "--backend", str(golden_two_cases[1]), "--golden", str(golden)]
    spoil(golden)
    assert main(argv) == 2
    out = capfd.readouterr()
    (line,) = out.err.strip().splitlines()
    assert line.startswith("error: ") and named in line, line
    assert "Traceback" not in out.out + out.err


def test_the_harness_answers_as_the_check_in_process():
    """The reference as a backend, in its worker and in this process: the same rows (a solve,
    a dense Hessian sent back as its non-zeros, a refusal)."""
    spec = str(BACKENDS / "reference_backend.py")
    chosen = "laplacian*,activations*,energy_density/refuse*"
    here, there = oracle.check(oracle.load_backend(spec), chosen), oracle.check(spec, chosen)
    assert [r.status for r in here] == [r.status for r in there] == ["pass"] * 3
    assert [r.max_abs for r in here[:2]] == [r.max_abs for r in there[:2]] == [0.0, 0.0]
    assert there[2].note.startswith("refused: InputError")
