"""One sparse symmetric positive-definite solver: factor once, solve many right-hand sides.

Every linear solve of the project goes through :class:`SPDSolver`, so that a faster backend can be
swapped in at one place.  The fast path is Intel MKL's PARDISO through ``pypardiso`` (installed
with the project on x86-64 Linux and Windows), as a symmetric positive-definite matrix
(``mtype=2``, upper triangle), multi-threaded.  The plain path is SciPy's SuperLU (``splu``) with the
``MMD_AT_PLUS_A`` ordering (minimum degree on ``A + A^T``, the right ordering for a symmetric
pattern) *and* SuperLU's symmetric mode with diagonal pivots (``SymmetricMode=True``,
``diag_pivot_thresh=0``), which is safe for SPD matrices because their diagonal pivots never
vanish.  The symmetric mode matters more than the ordering: without it, partial pivoting
reorders rows away from the fill-reducing order; on the 18816-unknown Laplacian of the ICT
flesh it took 20 s instead of 0.14 s here (2.0 and 1.9 million factor entries).
Right-hand sides are solved as one block.  SuiteSparse's CHOLMOD (supernodal Cholesky, through
``scikit-sparse``, which needs SuiteSparse installed on the system) is a third backend when it
imports, chosen by name only: ``benchmarks/`` compares the three on the same matrices.

The solver's answers do not depend on the number of threads.  PARDISO runs in MKL's conditional
numerical reproducibility mode (``MKL_CBWR``, below), in which its factorisation and its solve of
one right-hand side come out the same to the bit on any number of threads.  A block of
right-hand sides needs one step more: PARDISO shares its columns out among the threads, and each
thread solves its share in groups of :data:`RHS_GROUP` columns, the last one to three columns of
a share with another kernel whose round-off differs.  Which columns fall in such a remainder
then depends on the thread count (the 26 columns of the small face's ``dX/dp``: 8 + 8 + 8 + 2
on one thread, two shares of 13 on two), and ``dX/dp`` differed at round-off between one thread
and two.  With :data:`THREAD_INVARIANT` (the default) :meth:`SPDSolver.solve` pads a block with
zero columns to a multiple of ``RHS_GROUP`` columns per thread, so that every column is solved
in a whole group: the same bits on any number of threads.  The padding is at most
``RHS_GROUP`` x threads - 1 columns of zeros per block (26 columns become 32 on two threads).
``python benchmarks/bench_threads.py --json benchmarks/results/threads_small.json`` decided it:
X and ``dX/dp`` of the small face in one process per thread count (``modes``: bitwise or by how
much they differ, with the padding, without it, and without MKL's mode), the groups PARDISO
solves in (``rhs_groups``), and the padding's cost (``padding``: dX/dp's block solve padded
against unpadded, and the extra seconds as a share of a solve and its dX/dp).
"""

from __future__ import annotations

import os
import weakref

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError

# MKL's conditional numerical reproducibility: without it PARDISO's threads may add the same
# numbers in a different order from one run to the next, and a solve on two cores gave answers
# that differ at round-off between two processes (and, now and then, between two factorisations
# of one matrix in one process), and between one thread and two.  "AUTO" fixes the code path for
# this CPU (bench_threads.py times it against MKL without it: mode "off").  It has to be set
# before MKL starts, so before pypardiso is imported (a user who wants another mode sets it
# first; an empty value turns it off).
os.environ.setdefault("MKL_CBWR", "AUTO")

try:  # the fast path, when it is installed
    import pypardiso
except ImportError:  # pragma: no cover - depends on the platform
    pypardiso = None

# MKL's library as pypardiso found it when it was imported (its default solver's)
_mkl = getattr(getattr(pypardiso, "ps", None), "libmkl", None) if pypardiso is not None else None
if _mkl is not None and "PYPARDISO_MKL_RT" not in os.environ:
    # Every new pypardiso solver looks for MKL's library again, by walking the directory tree
    # under sys.prefix: 0.5-1 s per factorisation here (a third of a Newton step on the 76k-tet
    # ICT flesh).  pypardiso reads the path from this variable first; give it the library it
    # found when it was imported.
    if getattr(_mkl, "_name", None):
        os.environ["PYPARDISO_MKL_RT"] = _mkl._name

try:  # SuiteSparse's CHOLMOD, optional: scikit-sparse needs SuiteSparse from the system
    from sksparse import cholmod
except ImportError:  # pragma: no cover - depends on the system
    cholmod = None

__all__ = ["SPDSolver", "RefinedSolver", "BACKENDS"]

# the order is the preference of "auto" above PARDISO_MIN_SIZE (the first); CHOLMOD is never
# chosen by "auto" (it is there to be compared, and for machines without MKL: ask for it)
BACKENDS = (("pardiso",) if pypardiso is not None else ()) + ("splu",) + (("cholmod",) if cholmod is not None else ())
# Below this many unknowns SuperLU in symmetric mode factorises faster here than PARDISO (whose
# threads cost more than they save on small matrices): on this 2-core machine a 3D Laplacian with
# 3 unknowns per node, 3000 unknowns: 18 ms and 21 ms, 6591: 58 and 44 ms, 12288: 225 and 103 ms;
# the small face's Newton matrix (17460 unknowns): 0.5-0.7 s and 0.14-0.19 s (0.10 s reusing the
# analysis).  (40000 before MKL's library was found once per process, see PYPARDISO_MKL_RT above.)
PARDISO_MIN_SIZE = 3_000

# Pad PARDISO's blocks of right-hand sides to full groups per thread (the module's notes): the
# answers are then the same on any number of threads.  False gives MKL's block unpadded (what
# bench_threads.py compares with).
THREAD_INVARIANT = True
# PARDISO's solve treats a thread's columns in groups of this many; a remainder of one to three
# columns is solved with other round-off (bench_threads.py records the groups: ``rhs_groups``).
RHS_GROUP = 4


class SPDSolver:
    """Factorisation of a sparse SPD matrix, reused for any number of right-hand sides.

    Parameters
    ----------
    A : sparse matrix, shape (n, n)
        Symmetric positive definite (only checked for shape and finiteness here; an indefinite
        matrix fails in the factorisation, raising ``numpy.linalg.LinAlgError``, or gives a
        solution that :meth:`solve` reports).
    backend : {"auto", "pardiso", "splu", "cholmod"}
        ``"auto"``: PARDISO when importable and ``n >= PARDISO_MIN_SIZE``, else SuperLU.
        ``"cholmod"``: SuiteSparse's supernodal Cholesky ``L L^T`` (scikit-sparse, optional);
        a matrix that is not positive definite is factorised as ``L D L^T`` without pivoting
        instead (CHOLMOD's simplicial mode: what SuperLU's symmetric mode with diagonal pivots
        does), unless ``definite``.
    definite : bool
        Refuse a matrix that is not positive definite (``LinAlgError``) instead of factorising
        it as symmetric indefinite (PARDISO's ``mtype=-2``, below); SuperLU's path is unchanged.
    reuse : SPDSolver, optional
        A solver that is no longer needed (it is closed here, its memory freed before this
        factorisation): when it is PARDISO's, positive definite, and its matrix has this
        matrix's pattern, its symbolic analysis is reused (:meth:`_refactor`; ``reused`` says
        whether it was).  The factors are the same either way.

    Attributes
    ----------
    backend : str
        Which factorisation is in use.
    n : int

    Memory: PARDISO keeps its factors in MKL's own memory, outside Python's reach, until told to
    free them.  They are freed when the solver is dropped (garbage-collected) or, at once, by
    :meth:`close` (also a context manager: ``with SPDSolver(A) as s: ...``).
    """

    def __init__(self, A, backend: str = "auto", reuse: "SPDSolver | None" = None, definite: bool = False):
        if A.shape[0] != A.shape[1]:
            raise InputError(f"SPDSolver: matrix must be square, got {A.shape}")
        if backend == "auto":
            backend = "pardiso" if "pardiso" in BACKENDS and A.shape[0] >= PARDISO_MIN_SIZE else "splu"
        if backend not in BACKENDS:
            raise InputError(f"SPDSolver: backend {backend!r} is not available; choose one of {BACKENDS}")
        self.n = A.shape[0]
        self.backend = backend
        if backend == "pardiso":
            self._A = sp.triu(sp.csr_matrix(A, dtype=float), format="csr")
            self._A.sort_indices()
            if not np.all(np.isfinite(self._A.data)):
                raise InputError("SPDSolver: matrix has non-finite entries")
            if reuse is not None and self._refactor(reuse):
                return
            # SPD (mtype 2) first; a matrix that is only semi-definite to round-off (a Newton
            # matrix after eigenvalue clamping) makes it fail with a zero pivot, and then the
            # symmetric indefinite factorisation with Bunch-Kaufman pivoting (mtype -2) takes it
            for mtype in ((2,) if definite else (2, -2)):
                self._pardiso = pypardiso.PyPardisoSolver(mtype=mtype)  # defaults: METIS ordering
                try:
                    self._pardiso.factorize(self._A)
                    break
                except pypardiso.pardiso_wrapper.PyPardisoError as err:
                    # the failed attempt holds MKL's analysis and part of a factor: freed now (a
                    # fit on the ICT face's pressed lips, its exact Newton matrices indefinite,
                    # grew by 25 MB per Newton step until the kernel killed it at 24 GB)
                    _free_pardiso(self._pardiso)
                    error = str(err)  # not the exception: its traceback holds this frame, and so
                    # self, in a cycle that only the garbage collector breaks (the factors with it)
            else:
                raise np.linalg.LinAlgError(f"SPDSolver: PARDISO could not factorise ({error})")
            self.mtype = mtype
            self._release = weakref.finalize(self, _free_pardiso, self._pardiso)
            return
        if backend == "cholmod":
            self._cholmod(A, reuse, definite)
            return
        if reuse is not None:  # SuperLU has no analysis to hand over: the old solver is only freed
            reuse.close()
        A = sp.csc_matrix(A, dtype=float)
        if not np.all(np.isfinite(A.data)):
            raise InputError("SPDSolver: matrix has non-finite entries")
        try:
            self._lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": True})
        except RuntimeError as err:  # SuperLU's "Factor is exactly singular": one error for both paths
            raise np.linalg.LinAlgError(f"SPDSolver: SuperLU could not factorise ({err})") from None

    def _refactor(self, old: "SPDSolver") -> bool:
        """Take over ``old``'s PARDISO handle and factorise this matrix with its symbolic
        analysis (the ordering and the factor's structure; MKL's phase 22 instead of 12), when
        both matrices have the same pattern: a Newton step's matrix has its predecessor's pattern
        unless the contacts changed, and the analysis is about a third of a factorisation.
        ``old`` is closed either way; False (nothing done) when its analysis does not apply."""
        handle = getattr(old, "_pardiso", None)
        usable = (not old.closed and old.backend == "pardiso" and getattr(old, "mtype", None) == 2
                  and handle is not None and old._A.shape == self._A.shape and old._A.nnz == self._A.nnz
                  and np.array_equal(old._A.indptr, self._A.indptr) and np.array_equal(old._A.indices, self._A.indices))
        if not usable:
            old.close()
            return False
        old._release.detach()  # the handle is ours now; old cannot solve any more
        old._pardiso, old.closed = None, True
        try:
            handle.set_phase(22)
            handle._call_pardiso(self._A, np.zeros((self.n, 1)))
        except pypardiso.pardiso_wrapper.PyPardisoError:  # not positive definite: analyse afresh
            _free_pardiso(handle)
            return False
        finally:
            handle.set_phase(13)
        # what pypardiso's factorize() records, so that its solve() knows the factors are this matrix's
        handle.factorized_A = (handle._hash_csr_matrix(self._A) if self._A.nnz > handle.size_limit_storage
                               else self._A.copy())
        self._pardiso, self.mtype, self.reused = handle, 2, True
        self._release = weakref.finalize(self, _free_pardiso, handle)
        return True

    def _cholmod(self, A, reuse: "SPDSolver | None", definite: bool) -> None:
        """CHOLMOD's factorisation of ``A`` (its lower triangle, CSC).  With ``reuse`` a CHOLMOD
        solver of a matrix with this pattern, its symbolic analysis (the fill-reducing ordering
        and the supernodes) is refactorised in place, as PARDISO's is in :meth:`_refactor`."""
        A = sp.csc_matrix(A, dtype=float)
        A.sort_indices()
        if not np.all(np.isfinite(A.data)):
            raise InputError("SPDSolver: matrix has non-finite entries")
        old = getattr(reuse, "_factor", None) if reuse is not None and not reuse.closed else None
        same = (old is not None and reuse.backend == "cholmod" and reuse.mtype == 2
                and np.array_equal(reuse._pattern[0], A.indptr) and np.array_equal(reuse._pattern[1], A.indices))
        if reuse is not None:
            reuse._factor, reuse.closed = None, True
        self._pattern = (A.indptr.copy(), A.indices.copy())
        try:
            if same:
                old.cholesky_inplace(A)
                self._factor, self.mtype, self.reused = old, 2, True
                return
            self._factor, self.mtype = cholmod.cholesky(A, mode="supernodal"), 2
        except cholmod.CholmodNotPositiveDefiniteError as err:
            if definite:
                raise np.linalg.LinAlgError(f"SPDSolver: CHOLMOD could not factorise ({err})") from None
            # L D L^T with D's signs free: no pivoting, so a zero leading minor still fails
            try:
                self._factor, self.mtype = cholmod.cholesky(A, mode="simplicial"), -2
            except cholmod.CholmodError as err2:
                raise np.linalg.LinAlgError(f"SPDSolver: CHOLMOD could not factorise ({err2})") from None

    reused = False  # whether the factorisation reused an earlier solver's analysis

    def close(self) -> None:
        """Free the factorisation now (PARDISO's memory); the solver cannot be used afterwards."""
        if self.backend == "pardiso":
            self._release()
        self._lu = self._factor = None
        self.closed = True

    def __enter__(self) -> "SPDSolver":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    closed = False

    def solve(self, B: np.ndarray) -> np.ndarray:
        """Solve ``A X = B``.

        Parameters
        ----------
        B : ndarray, shape (n,) or (n, r)

        Returns
        -------
        X : ndarray, same shape as ``B``
        """
        B = np.asarray(B, dtype=float)
        if B.shape[0] != self.n:
            raise InputError(f"SPDSolver.solve: right-hand side has {B.shape[0]} rows, expected {self.n}")
        if self.closed:
            raise RuntimeError("SPDSolver.solve: the solver was closed (its factorisation freed)")
        if self.backend == "pardiso":
            X = self._pardiso_solve(B)
        elif self.backend == "cholmod":
            X = self._factor(B)  # the permuted L L^T (or L D L^T) solve, all columns as one block
        else:
            X = self._lu.solve(B)
        if not np.all(np.isfinite(X)):
            raise np.linalg.LinAlgError("SPDSolver: solution is not finite (singular matrix?)")
        return X

    def _pardiso_solve(self, B: np.ndarray) -> np.ndarray:
        """PARDISO's solve of ``B``; a block of two or more columns is padded with zero columns
        to a multiple of :data:`RHS_GROUP` per MKL thread (:data:`THREAD_INVARIANT`), so that each
        thread's share is whole groups and no column's bits depend on the thread count.  One
        column is never padded: PARDISO's solve of one right-hand side is the same on any number
        of threads as it is (and padding it would multiply its cost)."""
        columns = 1 if B.ndim == 1 else B.shape[1]
        if columns <= 1 or not THREAD_INVARIANT:
            return self._pardiso.solve(self._A, B)
        group = RHS_GROUP * _mkl_threads()
        width = -(-columns // group) * group
        if width == columns:
            return self._pardiso.solve(self._A, B)
        padded = np.zeros((self.n, width), order="F")  # PARDISO's column-major layout: not copied again
        padded[:, :columns] = B
        return self._pardiso.solve(self._A, padded)[:, :columns]


def _mkl_threads() -> int:
    """The number of threads MKL gives its next call: ``MKL_NUM_THREADS`` or ``OMP_NUM_THREADS``,
    a limit set at run time (``mkl_set_num_threads``, threadpoolctl), at most the cores unless
    ``MKL_DYNAMIC=FALSE``; the number of cores when the MKL library does not say."""
    get = getattr(_mkl, "MKL_Get_Max_Threads", None)
    if get is None:  # pragma: no cover - every MKL since 10 has it
        return os.cpu_count() or 1
    return max(int(get()), 1)


def _free_pardiso(solver) -> None:
    """Release MKL's memory of one PARDISO handle (factors and internal work arrays)."""
    try:
        solver.free_memory(everything=True)
    except Exception:  # pragma: no cover - at interpreter exit MKL may already be gone
        pass


class RefinedSolver:
    """Solve ``A X = B`` with the factorisation of a nearby matrix, to round-off.

    Iterative refinement ``X <- X + P^-1 (B - A X)`` with ``P`` an :class:`SPDSolver` of a matrix
    close to ``A`` (the Newton matrix of the last iteration before convergence, for the exact
    Hessian at the answer): each sweep costs one sparse product and one solve with the old
    factors, and the error shrinks by about ``|P - A| / |A|`` per sweep.  It stops when every
    column's residual is below ``tol (|A| |X| + |B|)`` (max norms: the backward error of a direct
    solve); when that does not happen in ``max_sweeps``, ``A`` is factorised after all, so the
    answer is always as exact as a direct solve.

    A block of more than ``max_block`` right-hand sides is not refined: ``A`` is factorised
    for it (and for every solve after it), the nearby factors freed first.  Each sweep is a
    solve of the whole block, and a solve of many columns costs about as much as a
    factorisation: at 1.47M tets the 152 columns of ``dX/dp`` took 188 s of sweeps against a
    26 s factorisation, and the sweeps' residual blocks set the run's peak memory.  A few
    columns (the adjoint's one) are where refinement pays.

    Attributes
    ----------
    sweeps : int
        Refinement sweeps of the last :meth:`solve` (0 after falling back to a fresh factorisation).
    refactorised : bool
        Whether the fallback factorisation was needed.
    """

    def __init__(self, A, preconditioner: SPDSolver, tol: float = 1e-13, max_sweeps: int = 12, max_block: int = 8):
        if A.shape[0] != A.shape[1] or A.shape[0] != preconditioner.n:
            raise InputError(f"RefinedSolver: matrix {A.shape} does not match the factorisation ({preconditioner.n})")
        self.A = sp.csr_matrix(A)
        self.P = preconditioner
        self.n = A.shape[0]
        self.tol, self.max_sweeps, self.max_block = tol, max_sweeps, max_block
        self.backend = f"refined({preconditioner.backend})"
        self.sweeps, self.refactorised = 0, False
        self._direct = None
        self._norm = float(abs(self.A).sum(axis=1).max()) if self.A.nnz else 0.0

    def solve(self, B: np.ndarray) -> np.ndarray:
        B = np.asarray(B, dtype=float)
        if B.shape[0] != self.n:
            raise InputError(f"RefinedSolver.solve: right-hand side has {B.shape[0]} rows, expected {self.n}")
        if self._direct is None and B.ndim == 2 and B.shape[1] > self.max_block:
            self._factorise()
        if self._direct is not None:
            return self._direct.solve(B)
        X = self.P.solve(B)
        for sweep in range(1, self.max_sweeps + 1):
            R = B - self.A @ X
            scale = self._norm * np.abs(X).max(axis=0) + np.abs(B).max(axis=0)
            if np.all(np.abs(R).max(axis=0) <= self.tol * scale):
                self.sweeps = sweep - 1
                return X
            X = X + self.P.solve(R)
        self._factorise()
        return self._direct.solve(B)

    @property
    def closed(self) -> bool:
        """Whether no factorisation is held any more (neither the nearby one nor the fallback's)."""
        return self.P.closed and (self._direct is None or self._direct.closed)

    def close(self) -> None:
        """Free both factorisations (the nearby one and the fallback's, if made)."""
        self.P.close()
        if self._direct is not None:
            self._direct.close()

    def _factorise(self) -> None:
        """Factorise ``A`` itself (after freeing the nearby factors: one set in memory at a time)."""
        self.P.close()
        self._direct, self.refactorised, self.sweeps = SPDSolver(self.A), True, 0
