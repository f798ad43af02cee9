"""The sparse SPD solver: many right-hand sides, both backends, the refined solver, the backend
choice, and its lifetime (PARDISO's factors are freed when a solver is dropped)."""

import gc
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from reference.linalg import BACKENDS, RHS_GROUP, SPDSolver

REPO = Path(__file__).resolve().parents[1]


def _laplacian_3d(n: int) -> sp.csr_matrix:
    I = sp.eye(n)
    D = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    return (sp.kron(sp.kron(D, I), I) + sp.kron(sp.kron(I, D), I) + sp.kron(sp.kron(I, I), D)).tocsr()


def _resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def _growth_over_dropped_solvers(A, n: int = 8) -> float:
    """Resident memory growth (MB) over ``n`` PARDISO solvers of ``A``, each solved once and
    dropped (no garbage collection in between: a dropped solver must free at once)."""
    b = np.ones(A.shape[0])
    gc.collect()
    before = _resident_mb()
    for _ in range(n):
        s = SPDSolver(A, "pardiso")
        x = s.solve(b)
        del s
    assert np.abs(A @ x - b).max() < 1e-8
    return _resident_mb() - before


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_dropped_pardiso_solvers_free_their_factors():
    # each factorisation of this 27000-unknown Laplacian holds ~45 MB in MKL's memory; kept
    # (the behaviour before the solver freed it) eight of them grew the process by ~360 MB
    A = _laplacian_3d(30)
    SPDSolver(A, "pardiso").solve(np.ones(A.shape[0]))
    growth = _growth_over_dropped_solvers(A)
    assert growth < 40.0, f"resident memory grew by {growth:.0f} MB over 8 dropped factorisations"


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_an_indefinite_matrix_leaves_no_failed_factorisation_behind():
    # PARDISO tries the SPD factorisation first; on an indefinite matrix (an exact Newton matrix
    # of pressed lips) it fails and the indefinite one takes over.  The failed attempt's memory
    # was never freed: a fit on the ICT face grew by 25 MB per Newton step until it was killed
    A = (_laplacian_3d(30) - 1.0 * sp.eye(27000)).tocsr()  # eigenvalues on both sides of 0
    s = SPDSolver(A, "pardiso")
    assert s.mtype == -2  # the indefinite factorisation was needed
    del s
    growth = _growth_over_dropped_solvers(A)
    assert growth < 40.0, f"resident memory grew by {growth:.0f} MB over 8 indefinite factorisations"


@pytest.mark.parametrize("backend", BACKENDS)
def test_closed_solver_refuses_to_solve(backend):
    A = _laplacian_3d(6)
    with SPDSolver(A, backend) as s:
        x = s.solve(np.ones(A.shape[0]))
    assert np.abs(A @ x - 1.0).max() < 1e-10
    with pytest.raises(RuntimeError, match="closed"):
        s.solve(np.ones(A.shape[0]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_spd_solver_many_right_hand_sides(backend):
    rng = np.random.default_rng(0)
    A = sp.random(60, 60, density=0.1, random_state=0)
    A = (A @ A.T + 5 * sp.eye(60)).tocsr()
    s = SPDSolver(A, backend)
    assert s.backend == backend
    B = rng.standard_normal((60, 7))
    np.testing.assert_allclose(A @ s.solve(B), B, atol=1e-10)
    np.testing.assert_allclose(A @ s.solve(B[:, 0]), B[:, 0], atol=1e-10)
    np.testing.assert_allclose(s.solve(B), SPDSolver(A, "splu").solve(B), atol=1e-12)  # the oracle agrees
    with pytest.raises(ValueError, match="expected 60"):
        s.solve(B[:5])


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_pardiso_takes_a_semi_definite_matrix():
    # a 1D Laplacian with one Dirichlet end, plus a zero row/column pair kept by a tiny diagonal
    n = 50
    A = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1]).tolil()
    A[n - 1, n - 1] = 1.0  # Neumann end: still positive definite
    s = SPDSolver(A.tocsr(), "pardiso")
    b = np.random.default_rng(0).standard_normal(n)
    np.testing.assert_allclose(A @ s.solve(b), b, atol=1e-9)


def test_refined_solver_reaches_the_direct_answer():
    """A factorisation of a nearby matrix, refined, gives the direct solve's answer; a far one
    falls back to factorising."""
    from reference.linalg import RefinedSolver

    rng = np.random.default_rng(1)
    A = sp.random(80, 80, density=0.08, random_state=1)
    A = (A @ A.T + 4 * sp.eye(80)).tocsr()
    near = (A + 1e-3 * sp.diags(rng.random(80))).tocsr()
    B = rng.standard_normal((80, 5))
    direct = SPDSolver(A).solve(B)
    r = RefinedSolver(A, SPDSolver(near))
    np.testing.assert_allclose(r.solve(B), direct, atol=1e-12)
    assert 1 <= r.sweeps <= 4 and not r.refactorised
    wide = RefinedSolver(A, SPDSolver(near), max_block=4)  # 5 columns: factorised, not refined
    np.testing.assert_allclose(wide.solve(B), direct, atol=1e-12)
    assert wide.refactorised and wide.P.closed  # the nearby factors freed
    np.testing.assert_allclose(wide.solve(B[:, 0]), direct[:, 0], atol=1e-12)  # and used from then on
    far = RefinedSolver(A, SPDSolver((A + 50 * sp.eye(80)).tocsr()), max_sweeps=3)
    np.testing.assert_allclose(far.solve(B), direct, atol=1e-12)
    assert far.refactorised
    with pytest.raises(ValueError, match="does not match"):
        RefinedSolver(A, SPDSolver(sp.eye(3).tocsr()))


def test_spd_solver_backend_choice():
    from reference import linalg

    assert SPDSolver(sp.eye(3).tocsr()).backend == "splu"  # small: SuperLU
    big = SPDSolver(sp.eye(linalg.PARDISO_MIN_SIZE).tocsr())
    assert big.backend == BACKENDS[0]
    with pytest.raises(ValueError, match="backend 'umfpack' is not available"):
        SPDSolver(sp.eye(3).tocsr(), "umfpack")
    if "cholmod" in BACKENDS:  # never chosen unless asked for
        assert big.backend != "cholmod" and SPDSolver(sp.eye(3).tocsr(), "cholmod").backend == "cholmod"


@pytest.mark.skipif("cholmod" not in BACKENDS, reason="scikit-sparse (CHOLMOD) is not installed")
def test_cholmod_reuses_its_analysis_and_takes_an_indefinite_matrix():
    A = _laplacian_3d(12)
    B = np.random.default_rng(2).standard_normal((A.shape[0], 4))
    first = SPDSolver(A, "cholmod")
    assert first.mtype == 2 and not first.reused
    second = SPDSolver((2.0 * A + sp.eye(A.shape[0])).tocsr(), "cholmod", reuse=first)  # same pattern
    assert second.reused and first.closed
    np.testing.assert_allclose(second.solve(B), SPDSolver((2.0 * A + sp.eye(A.shape[0])).tocsr(), "splu").solve(B),
                               atol=1e-12)
    other = SPDSolver((A + sp.eye(A.shape[0], k=5)).tocsr() + sp.eye(A.shape[0], k=-5), "cholmod", reuse=second)
    assert not other.reused  # another pattern: analysed afresh
    indefinite = (A - 1.0 * sp.eye(A.shape[0])).tocsr()  # eigenvalues on both sides of 0
    s = SPDSolver(indefinite, "cholmod")
    assert s.mtype == -2  # L D L^T
    np.testing.assert_allclose(indefinite @ s.solve(B), B, atol=1e-8)
    with pytest.raises(np.linalg.LinAlgError, match="CHOLMOD"):
        SPDSolver(indefinite, "cholmod", definite=True)


def test_pardiso_is_told_where_mkl_is():
    """pypardiso searches the disk for MKL at every solver it makes unless told (0.6-1 s each,
    once per Newton step); importing reference.linalg tells it, with the library it found."""
    import os
    from pathlib import Path

    pypardiso = pytest.importorskip("pypardiso")
    from reference import linalg  # noqa: F401

    path = os.environ.get("PYPARDISO_MKL_RT")
    assert path and Path(path).is_file() and "mkl_rt" in Path(path).name
    assert pypardiso.PyPardisoSolver(mtype=2).libmkl._name == path


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_pardiso_reuses_the_analysis_of_a_matrix_with_the_same_pattern():
    """A Newton step's matrix has the last one's pattern: the new solver takes over the old
    one's PARDISO handle and factorises with its analysis; the answer is a fresh solver's, the
    old solver is closed, and a different pattern or an indefinite matrix is analysed afresh."""
    A = _laplacian_3d(12)
    rng = np.random.default_rng(0)
    b = rng.standard_normal(A.shape[0])
    D = sp.diags(rng.uniform(0.5, 2.0, A.shape[0]))
    A2 = (D @ A @ D).tocsr()  # the same pattern, other values
    old = SPDSolver(A, "pardiso")
    new = SPDSolver(A2, "pardiso", reuse=old)
    assert new.reused and old.closed
    with pytest.raises(RuntimeError):
        old.solve(b)
    x = new.solve(b)
    assert np.abs(A2 @ x - b).max() < 1e-10 * np.abs(b).max()
    assert np.abs(x - SPDSolver(A2, "pardiso").solve(b)).max() < 1e-12 * np.abs(x).max()
    # a chain of reuses keeps working (one handle passed along)
    third = SPDSolver(A, "pardiso", reuse=new)
    assert third.reused and np.abs(A @ third.solve(b) - b).max() < 1e-10 * np.abs(b).max()
    # another pattern: no reuse, still right, and the old solver is closed all the same
    A3 = (A + sp.eye(A.shape[0], k=7) + sp.eye(A.shape[0], k=-7)).tocsr()
    fourth = SPDSolver(A3, "pardiso", reuse=third)
    assert not fourth.reused and third.closed
    assert np.abs(A3 @ fourth.solve(b) - b).max() < 1e-9 * np.abs(b).max()
    # the same pattern but indefinite: phase 22 refuses it, the fresh path (mtype -2) takes it
    fifth = SPDSolver(A3, "pardiso")
    A4 = (A3 - 3.0 * sp.eye(A3.shape[0])).tocsr()  # eigenvalues on both sides of 0, the same entries
    assert np.array_equal(A4.indices, A3.indices) and np.array_equal(A4.indptr, A3.indptr)
    sixth = SPDSolver(A4, "pardiso", reuse=fifth)
    assert fifth.closed and not sixth.reused and sixth.mtype == -2
    assert np.abs(A4 @ sixth.solve(b) - b).max() < 1e-8 * np.abs(b).max()


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_a_definite_solver_refuses_an_indefinite_matrix():
    A = (_laplacian_3d(8) - 3.0 * sp.eye(512)).tocsr()
    with pytest.raises(np.linalg.LinAlgError):
        SPDSolver(A, "pardiso", definite=True)
    assert SPDSolver(A, "pardiso").mtype == -2  # without it: the indefinite factorisation
    assert SPDSolver(_laplacian_3d(8), "pardiso", definite=True).mtype == 2


_THREADS_SCRIPT = """
import hashlib
import numpy as np
from reference import io, linalg, quasistatics as qs, sensitivities as sens
sim = qs.MuscleSimulation.from_model(io.load_default("tiny"))
b, j = sim.rig.weights(AU12_L=0.8, AU12_R=0.8, AU24=1.0, AU18=0.2), np.array([0.03, 0, 0, 0, 0, 0])
res = sim.solve(b, j, tol=1e-9)
S = sens.Sensitivity(sim, res, b, j)
D = S.dX_dp()
digest = lambda a: hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()
print(S.solver.backend, linalg._mkl_threads(), D.shape[1], digest(res.X), digest(D))
"""


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_one_thread_and_two_give_the_same_bits():
    """The tiny face's quasistatic answer and its dX/dp, in two processes on one and on two
    threads (MKL_DYNAMIC=FALSE: two even on one core), are the same bytes.  Its 26 columns are
    two shares of 13 on two threads, not whole groups of RHS_GROUP: unpadded, dX/dp differed."""
    procs = {}
    for threads in (1, 2):
        env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads),
                   OPENBLAS_NUM_THREADS=str(threads), MKL_DYNAMIC="FALSE")
        procs[threads] = subprocess.Popen([sys.executable, "-c", _THREADS_SCRIPT], env=env, cwd=REPO,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    runs = {}
    for threads, proc in procs.items():
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err
        runs[threads] = out.split()
    (backend1, threads1, columns, X1, D1), (backend2, threads2, _, X2, D2) = runs[1], runs[2]
    assert backend1 == backend2 == "pardiso" and (threads1, threads2) == ("1", "2")  # what was asked for
    assert (int(columns) // 2) % RHS_GROUP != 0  # a share that is not whole groups: the case padded
    assert X1 == X2, "the quasistatic answer differs between one thread and two"
    assert D1 == D2, "dX/dp differs between one thread and two"
