"""The sparse SPD solver's lifetime: PARDISO's factors are freed when a solver is dropped."""

import gc

import numpy as np
import pytest
import scipy.sparse as sp

from reference.linalg import BACKENDS, SPDSolver


def _laplacian_3d(n: int) -> sp.csr_matrix:
    I = sp.eye(n)
    D = sp.diags([-1.0, 2.0, -1.0], [-1, 0, 1], shape=(n, n))
    return (sp.kron(sp.kron(D, I), I) + sp.kron(sp.kron(I, D), I) + sp.kron(sp.kron(I, I), D)).tocsr()


def _resident_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


@pytest.mark.skipif("pardiso" not in BACKENDS, reason="pypardiso is not installed")
def test_dropped_pardiso_solvers_free_their_factors():
    # each factorisation of this 27000-unknown Laplacian holds ~45 MB in MKL's memory; kept
    # (the behaviour before the solver freed it) eight of them grew the process by ~360 MB
    A = _laplacian_3d(30)
    b = np.ones(A.shape[0])
    SPDSolver(A, "pardiso").solve(b)
    gc.collect()
    before = _resident_mb()
    for _ in range(8):
        s = SPDSolver(A, "pardiso")
        x = s.solve(b)
        del s
    growth = _resident_mb() - before
    assert np.abs(A @ x - b).max() < 1e-8
    assert growth < 40.0, f"resident memory grew by {growth:.0f} MB over 8 dropped factorisations"


@pytest.mark.parametrize("backend", BACKENDS)
def test_closed_solver_refuses_to_solve(backend):
    A = _laplacian_3d(6)
    with SPDSolver(A, backend) as s:
        x = s.solve(np.ones(A.shape[0]))
    assert np.abs(A @ x - 1.0).max() < 1e-10
    with pytest.raises(RuntimeError, match="closed"):
        s.solve(np.ones(A.shape[0]))
