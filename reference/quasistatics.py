"""The quasistatic solve: flesh forces, tracks (and contact) in balance (Eq. 6).

The paper finds the flesh positions by solving, for the unconstrained vertices ``X_U`` with the
constrained ones set by the bones, ``X_C = X_C(j)``,

    f_fvm(X; a) + f_collisions(X) + f_tracks(X; M) = 0.                         (Eq. 6)

All three forces are minus the gradient of one energy ``E = E_elastic + E_collisions +
E_tracks``, so this is the minimisation of ``E`` over ``X_U``; we use Newton-Raphson with a
backtracking (Armijo) line search on ``E``.  The Newton matrix is ``H_UU`` (the Hessian rows and
columns of the free degrees of freedom), with each tet's ``dP/dF`` projected to positive
semi-definite by default, so that every step is a descent direction.  The energy is defined for
inverted tets too (the C2 extension of :mod:`reference.constitutive` below ``J_min``), so any
start is a valid start (a warm start that inverts tets included) and the line search never has
to refuse a step; the result reports the tets still below ``J_min`` or inverted at the answer.
The activations ``a``, targets ``M``, bones ``X_C`` and jaw ``j`` are the solve's inputs ``q``
(:class:`reference.energy.Inputs`): in the paper they are functions of the rig controls only,
``a = a(L(C(b, j)))``, ``M = M(b, j)``, independent of ``X`` (see :class:`MuscleSimulation`).
Each force is a term of :mod:`reference.energy`'s protocol; :class:`QuasistaticProblem` sums
them without knowing which is which.

Convergence: the largest free nodal force ``max |f_U|`` (kPa cm^2; 1 kPa cm^2 = 0.1 N) falls
below ``tol``.  A solve that does not get there raises :class:`NotConvergedError` (or, with
``raise_on_failure=False``, returns a result with ``converged=False`` that refuses to be
differentiated: :meth:`QuasistaticResult.require_converged`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields, replace

import numpy as np
import scipy.sparse as sp

from .bending import SkinBending
from .collisions import Contacts
from .constitutive import Material
from .contact import DHAT, FORCE
from .energy import EnergyTerm, Inputs, TermSum
from .errors import InputError, NotConvergedError, as_array, as_positive
from .fvm import FleshTerm, FVMMesh
from .geometry import ElementBlockPattern, vertex_dofs
from .linalg import RefinedSolver, SPDSolver
from .tracks import Tracks, TrackTerm

log = logging.getLogger(__name__)  # Newton's residuals at DEBUG (reference.log_progress(logging.DEBUG))

__all__ = ["QuasistaticResult", "NotConvergedError", "NewtonOptions", "QuasistaticProblem", "SimulationOptions", "MuscleSimulation",
           "TRACK_REFERENCE_VOLUME",
           "default_contacts", "teeth_proxies"]


@dataclass
class QuasistaticResult:
    """What a solve did.

    Attributes
    ----------
    X : ndarray, shape (N, 3)
        Flesh positions (the last iterate).
    converged : bool
    iterations : int
        Newton steps taken.
    residuals : list of float
        ``max |f_U|`` before each step and at the end.
    energies : list of float
    message : str
    tol : float
    """

    X: np.ndarray
    converged: bool
    iterations: int
    residuals: list = field(default_factory=list)
    energies: list = field(default_factory=list)
    message: str = ""
    tol: float = 0.0
    factorisation: object = field(default=None, repr=False)  # of the exact H_UU at X, on request
    hessian: object = field(default=None, repr=False)  # the exact Hessian at X, on request
    min_J: float = 1.0  # the smallest det F of a tet at X
    flattened: int = 0  # tets at X with det F below Material.j_min (in the energy's extension)
    inverted: int = 0  # tets at X with det F <= 0
    controls: tuple = field(default=None, repr=False)  # (b, j) of a MuscleSimulation solve
    extra_activation: np.ndarray = field(default=None, repr=False)  # of that solve, if any
    crossings: int = 0  # pairs of contact triangles that cut each other at X (EnergyTerm.crossings)
    start_fraction: float = 1.0  # how much of the warm start a crossing-free start kept (1: all of it)

    @property
    def residual(self) -> float:
        return self.residuals[-1] if self.residuals else np.inf

    def release(self) -> None:
        """Free the kept factorisation and exact Hessian (the result is their one owner; a
        :class:`reference.sensitivities.Sensitivity` made from it afterwards builds them again:
        the same derivatives, one factorisation later)."""
        solver, self.factorisation, self.hessian = self.factorisation, None, None
        if solver is not None:
            solver.close()

    def require_converged(self) -> "QuasistaticResult":
        """Return self, or raise :class:`NotConvergedError` (before taking derivatives)."""
        if not self.converged:
            raise NotConvergedError(self)
        return self


@dataclass(frozen=True)
class NewtonOptions:
    """How :meth:`QuasistaticProblem.solve` runs Newton's method, checked when made.

    tol : float
        Converged when ``max |f_U| <= tol`` (kPa cm^2), or when ``max |f_U|`` is below the
        force's round-off ``eps max_i sum_j |H_ij| |X_j|`` at the last Newton matrix, where
        ``tol`` asks for more than the arithmetic can settle (the message says "at round-off").
    max_iter : int
        Newton steps.
    psd : bool, "auto" (default) or "adaptive"
        Which Newton matrix: each tet's ``dP/dF`` (and each contact pair's block) projected
        to positive semi-definite (True), exact (False), or switched.  ``"auto"`` projects
        while the force is above ``exact_below`` of its first value and for the step after
        an exact step cut below half, and uses the exact Hessian otherwise: projection is
        safe far from the answer, the exact matrix converges quadratically near it (a smile
        on the stylised face at 150k tets: 5 steps instead of 7 with ``exact_below=1e-3``).
        ``"adaptive"`` projects until a projected step is taken whole.  Either falls back
        to the projection for a step whose exact matrix is singular or not downhill.  The
        line search always uses the exact energy, so the answer does not depend on ``psd``.
        Where the exact matrix is singular or its step uphill at the force ``r``, it is not
        tried again until the force is below ``EXACT_HOLD r`` (:data:`EXACT_HOLD`).
    exact_below : float in (0, 1]
        The fraction of the first force below which ``psd="auto"`` uses the exact matrix.
    """

    tol: float = 1e-7
    max_iter: int = 50
    psd: bool | str = "auto"
    exact_below: float = 0.1

    def __post_init__(self):
        tol = self.tol
        if isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating)) or not tol >= 0 \
                or not np.isfinite(tol):
            raise InputError(f"tol: expected a force tolerance >= 0, got {tol!r}")
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)) or self.max_iter < 0:
            raise InputError(f"max_iter: expected a whole number >= 0, got {self.max_iter!r}")
        if not (isinstance(self.psd, (bool, np.bool_)) or self.psd in ("auto", "adaptive")):
            raise InputError(f"psd: expected True, False, 'auto' or 'adaptive', got {self.psd!r}")
        below = as_positive("exact_below", self.exact_below)
        if below > 1:
            raise InputError(f"exact_below: expected a fraction of the first force in (0, 1], got {below!r}")
        object.__setattr__(self, "tol", float(tol))
        object.__setattr__(self, "exact_below", below)

    @classmethod
    def merged(cls, options: "NewtonOptions | None", settings: dict) -> "NewtonOptions":
        """``options`` (default :class:`NewtonOptions`) with the named ``settings`` over it; an
        unknown name is refused."""
        options = cls() if options is None else options
        if not isinstance(options, cls):
            raise InputError(f"newton: expected a quasistatics.NewtonOptions, got {type(options).__name__}")
        names = [f.name for f in fields(cls)]
        unknown = sorted(set(settings) - set(names))
        if unknown:
            raise InputError(f"solve: unknown setting(s) {unknown}; NewtonOptions has {names}")
        return replace(options, **settings) if settings else options


class QuasistaticProblem(TermSum):
    """Eq. 6 on a flesh mesh: the sum of energy terms, with constrained vertices.

    Its energy, forces, input derivatives, collision-free step and crossings are those of
    :class:`reference.energy.TermSum`; it adds the Hessian's pattern and the Newton solve.

    Parameters
    ----------
    terms : sequence of reference.energy.EnergyTerm
        The terms of the energy (the flesh, the tracks, the contacts, ...), summed without being
        told which is which: each implements the protocol of :mod:`reference.energy`.
    constrained : ndarray of int, shape (NX,)
        The vertices set by the bones (``X_C``).
    rest : ndarray, shape (N, 3)
        The rest positions: the default start, and the last state to start from where a warm
        start crosses the contact surfaces.

    The Hessian's CSR pattern is built once, from the fixed stencils of the terms that have one
    (the flesh's tets, the tracks' vertices: :class:`reference.geometry.ElementBlockPattern`);
    each Newton step refills its values, and a term without a fixed stencil (the contacts, whose
    pairs come and go) adds its few entries into it.
    """

    def __init__(self, terms, constrained, rest):
        terms = list(terms)
        for t in terms:
            if not isinstance(t, EnergyTerm):
                raise InputError(f"terms: expected energy terms (reference.energy.EnergyTerm, e.g. "
                                 f"default_contacts(anatomy, model)), got {type(t).__name__}")
        super().__init__(*terms)
        self.rest = as_array("rest", rest, (None, 3))
        self.N = len(self.rest)
        self.constrained = np.asarray(constrained, dtype=np.int64)
        is_free = np.ones(self.N, bool)
        is_free[self.constrained] = False
        self.free = np.flatnonzero(is_free)
        self.free_dofs = vertex_dofs(self.free)
        self._fixed = [t for t in self.terms if t.stencil is not None]
        self._varying = [t for t in self.terms if t.stencil is None]
        self._pattern = ElementBlockPattern([t.stencil for t in self._fixed], self.N) if self._fixed else None

    def hessian(self, X, q: Inputs, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2 = -df/dX``, shape (3N, 3N), on the pattern built once; exact unless ``psd``."""
        n = 3 * self.N
        H = (self._pattern.matrix([t.hessian(X, q, psd) for t in self._fixed]) if self._pattern is not None
             else sp.csr_matrix((n, n)))
        for t in self._varying:
            other = t.hessian(X, q, psd)
            H = self._pattern.add(H, other) if self._pattern is not None else (H + other).tocsr()
        return H

    def _newton_direction(self, X, q, g, project: bool):
        """``p = -H_UU^-1 g``, or None when the matrix cannot be factorised or ``p`` is uphill.
        The factorisation is kept in ``_last_solver`` (with ``_last_exact``) for derivatives."""
        H = self.hessian(X, q, project)[self.free_dofs][:, self.free_dofs]
        # the force's round-off here: positions are known to eps |X|, so a force can be settled
        # no closer than about eps max_i sum_j |H_ij| |X_j| (a stiff term, such as the skin's
        # plate on tiny triangles, puts that above a tight tol; solve stops there, and says so)
        self._force_floor = float(EPS * (abs(H) @ np.abs(X.reshape(-1)[self.free_dofs])).max()) if H.shape[0] else 0.0
        previous, self._last_solver = self._last_solver, None
        try:  # the last step's solver is done with: its analysis is reused where the pattern allows
            # an exact matrix that is not positive definite is factorised as indefinite, and its
            # step taken if it points downhill: on the small face's pressed lips the exact matrix
            # stays slightly indefinite near the answer, and refusing it (projecting instead)
            # made Newton crawl linearly, 45 steps instead of 25
            solver = SPDSolver(H, reuse=previous)
            p = -solver.solve(g)
        except np.linalg.LinAlgError:  # singular or not factorisable (both solver paths say so)
            return None
        self._last_solver, self._last_exact = solver, not project
        return p if float(g @ p) < 0 else None

    def _gradient(self, X, q) -> tuple[np.ndarray, float]:
        """``dE/dX_U`` (flattened) and its largest entry, the residual ``max |f_U|``."""
        g = -self.forces(X, q).reshape(-1)[self.free_dofs]
        return g, float(np.abs(g).max()) if g.size else 0.0

    def _line_search(self, X, E, g, r, p, q):
        """Backtracking along ``p`` (``-g`` if ``p`` is not downhill) until the energy decreases
        enough (Armijo, ``c = 1e-4``), or, where the change is at round-off, the force does;
        ``(X, E, alpha)`` of the accepted step, or None after 40 halvings.  With a contact term that
        prevents crossing, the first trial is the collision-free fraction of the step
        (:meth:`max_step`), so no accepted state has two surfaces through each other."""
        slope = float(g @ p)
        if slope >= 0:  # not a descent direction: go downhill
            p, slope = -g, -float(g @ g)
        alpha = 1.0
        if self.stops_crossings:  # no step may carry two surfaces through each other
            dX = np.zeros_like(X)
            dX.reshape(-1)[self.free_dofs] = p
            alpha = min(1.0, self.max_step(X, dX, q))
            if alpha < 1.0:
                log.debug(f"         collision-free fraction of the step {alpha:.3g}")
        for _ in range(40):
            Xt = X.copy()
            Xt.reshape(-1)[self.free_dofs] += alpha * p
            Et = self._safe_energy(Xt, q)
            if Et <= E + 1e-4 * alpha * slope:
                return Xt, Et, alpha
            if np.isfinite(Et) and abs(Et - E) <= 1e-12 * max(abs(E), 1.0):
                # the energy change is at round-off: judge the step by the force instead
                if self._gradient(Xt, q)[1] < r:
                    return Xt, Et, alpha
            alpha *= 0.5
        return None

    def _safe_energy(self, X, q) -> float:
        """The energy, or ``inf`` where it overflows (a trial step far out of the flesh's range)."""
        with np.errstate(over="ignore", invalid="ignore"):
            e = self.energy(X, q)
        return e if np.isfinite(e) else np.inf

    def solve(self, q: Inputs, X0=None, anchor=None, newton: NewtonOptions | None = None,
              raise_on_failure: bool = True, keep_factorisation: bool = False, **settings) -> QuasistaticResult:
        """Minimise the total energy over the free positions ``X_U`` (Eq. 6): Newton-Raphson with an
        Armijo line search on ``E``, from ``X0``.  Every term is a function of the positions alone
        (nothing is paired or switched during the solve), so the answer is a function of the inputs
        and of the basin ``X0`` lies in.

        Parameters
        ----------
        q : reference.energy.Inputs
            What the controls hand to the terms: the constrained vertices' positions ``q.X_C``
            (NX, 3), the activations ``q.a``, the track targets ``q.M``, the jaw ``q.j``.
        X0 : ndarray, shape (N, 3), optional
            Warm start (its constrained rows are replaced by ``X_C``); default the rest shape.  A
            start whose contact surfaces cross is replaced by a crossing-free one
            (:meth:`_uncrossed`, from ``anchor``); ``result.start_fraction`` says how much of it
            was kept.
        newton : NewtonOptions, optional
            The force tolerance, the step limit and which Newton matrix (:class:`NewtonOptions`);
            ``settings`` name its fields directly (``tol=1e-9``, ``max_iter=100``), over it.
        keep_factorisation : bool
            At convergence, keep the exact Hessian and a solver of its ``H_UU`` in the result,
            for derivatives (:mod:`reference.sensitivities`): the last Newton factorisation
            refined to round-off (:class:`reference.linalg.RefinedSolver`), so it costs one
            Hessian assembly, not a factorisation.
        anchor : callable or sequence of callables, optional
            Each returns a state ``(N, 3)``; the first whose contact surfaces do not cross is
            started from when ``X0`` crosses them (:meth:`_uncrossed`), and after them the rest
            shape with the bones at ``X_C``.  Where none will do, the solve does not start (a
            result with ``converged`` False that says so).
        """
        opt = NewtonOptions.merged(newton, settings)
        tol, max_iter, psd, exact_below = opt.tol, opt.max_iter, opt.psd, opt.exact_below
        X = self._given_start(X0, q)
        start, kept, why = self._uncrossed(X, q, anchor)
        self._last_solver, self._last_exact, self._force_floor = None, False, 0.0
        if start is None:  # every state offered to start from crosses: nothing to solve from
            # a crossing state's contact energy is infinite: no force or energy to report
            return self._finish(self._receipt(X, q, 0, [np.inf], [np.inf], why, tol, False), 0.0, raise_on_failure)
        X = start
        E = self._safe_energy(X, q)
        if not np.isfinite(E):
            raise InputError("the energy at the starting positions (X0 with the constrained rows set to "
                             "X_C) is not finite; X0 or X_C holds NaN, inf or huge values")
        residuals, energies, message = [], [E], "max_iter reached"
        r_ref, trust_exact, shortened = None, False, False  # what psd="auto" / "adaptive" go by
        hold = np.inf  # the force above which the exact matrix is not tried again (EXACT_HOLD)
        for it in range(max_iter + 1):
            g, r = self._gradient(X, q)
            residuals.append(r)
            r_ref = r if r_ref is None else r_ref
            log.debug(f"newton {it:2d}: max|f_U| {r:.3e}  E {E:.6e}")
            if r <= tol:
                message = "converged"
                break
            if r <= self._force_floor:  # as close as the arithmetic can tell: tol is below the force's round-off
                message = (f"converged at round-off (max |f_U| {r:.2e} above tol {tol:.0e} but below the force's "
                           f"round-off eps max(|H_UU| |X_U|) = {self._force_floor:.2e})")
                break
            if it == max_iter:
                break
            project = self._project(psd, r, r_ref, exact_below, trust_exact, shortened) or r > hold
            p = self._newton_direction(X, q, g, project)
            if p is None and not project:  # the exact matrix failed: projected until the force falls tenfold
                hold, project, p = EXACT_HOLD * r, True, self._newton_direction(X, q, g, True)
            step = None if p is None else self._line_search(X, E, g, r, p, q)
            if step is None:
                message = "Newton matrix is singular" if p is None else "line search failed"
                break
            X, E, alpha = step
            energies.append(E)
            log.debug(f"         step {alpha:.3g} of the {'projected' if project else 'exact'} Newton direction")
            trust_exact = alpha == 1.0 if project else alpha >= 0.5  # for psd="adaptive"
            shortened = not project and alpha < 0.5
        if kept < 1.0:
            message += (f" (the warm start crossed the contact surfaces: it started {kept:.1%} of the way to it from "
                        f"a state that does not)")
        result = self._receipt(X, q, it, residuals, energies, message, tol, keep_factorisation)
        return self._finish(result, kept, raise_on_failure)

    def _given_start(self, X0, q) -> np.ndarray:
        """The start as given, ``X0`` (or the rest shape) with its constrained rows set to ``q.X_C``,
        after checking the arguments."""
        if not isinstance(q, Inputs):
            raise InputError(f"q: expected the solve's inputs (reference.energy.Inputs), got {type(q).__name__}")
        X = (self.rest if X0 is None else as_array("X0", X0, (self.N, 3))).copy()
        X[self.constrained] = as_array("X_C", np.zeros((0, 3)) if q.X_C is None else q.X_C, (len(self.constrained), 3))
        return X

    @staticmethod
    def _finish(result, kept: float, raise_on_failure: bool) -> QuasistaticResult:
        """The result with how much of the warm start it kept, raised as :class:`NotConvergedError`
        where it did not converge and ``raise_on_failure``."""
        result.start_fraction = kept
        if not result.converged and raise_on_failure:
            raise NotConvergedError(result)
        return result

    def _uncrossed(self, X0, q, anchor):
        """A start that crosses no contact surfaces, how much of ``X0`` it keeps, and why there is
        none: ``(X0, 1.0, "")`` where ``X0`` does not cross; otherwise the straight path towards
        ``X0`` from the first of ``anchor`` (where given), then the rest shape, that does not cross
        (each with the bones at ``X_C``), cut by continuous collision detection where it first
        touches (``t`` of the way, ``t < 1``).  ``(None, 0.0, why)`` where none will do.  The rest
        shape is passed over where moving its bones to ``X_C`` inverts a tet (a flesh term reports
        ``inverted``): with the ICT jaw open by 0.33 rad its flesh is torn, its energy 1e8 times
        the answer's, and collision detection over its first step stalls (``docs/design-notes.md``)."""
        if not self.stops_crossings or not self.crossings(X0, q):
            return X0, 1.0, ""
        anchors = [] if anchor is None else list((anchor,) if callable(anchor) else anchor)
        named = [(f"start {k}", make) for k, make in enumerate(anchors)] + [("the rest shape", lambda: self.rest)]
        tried = []
        for name, make in named:
            A = np.array(make(), dtype=float)
            A[self.constrained] = X0[self.constrained]
            n = self.crossings(A, q)
            if n:
                tried.append(f"{name} crosses at {n} triangle pair(s)")
                continue
            if name == "the rest shape":
                inverted = self.report(A, q).get("inverted", 0)
                if inverted:
                    tried.append(f"the rest shape with the bones at X_C inverts {inverted} tet(s)")
                    continue
            t = self.max_step(A, X0 - A, q)
            return A + t * (X0 - A), t, ""
        return None, 0.0, (f"not started: the warm start crosses the contact surfaces at {self.crossings(X0, q)} "
                           f"triangle pair(s), and no state to start from instead will do ({'; '.join(tried)})")

    @staticmethod
    def _project(psd, r, r0, exact_below, trust_exact, shortened=False) -> bool:
        """Whether this Newton step uses the projected (positive semi-definite) matrix: ``psd``
        itself when it is a bool; ``"auto"``: while the force is above ``exact_below`` of the
        reference ``r0``, or after an exact step cut below half (``shortened``); ``"adaptive"``:
        until a projected step was taken whole (``trust_exact``)."""
        if psd == "auto":
            return r > exact_below * r0 or shortened
        if psd == "adaptive":
            return not trust_exact
        return bool(psd)

    def _receipt(self, X, q, it, residuals, energies, message, tol, keep_factorisation) -> QuasistaticResult:
        """The result of a solve: where it stopped, its history, what the terms report (the tets
        it left flattened or inverted, the crossings), and on request the exact Hessian and a
        solver of ``H_UU`` at the answer."""
        converged = message.startswith("converged")
        said = self.report(X, q)
        result = QuasistaticResult(X, converged, it, residuals, energies, message, tol,
                                   **{k: said[k] for k in ("min_J", "flattened", "inverted") if k in said})
        result.crossings = int(self.crossings(X, q))
        if converged and keep_factorisation:
            # the exact H_UU at the answer; its solves reuse the last Newton factorisation (the
            # exact matrix one step earlier) by iterative refinement, to round-off, instead of
            # factorising again (a fresh factorisation if the last step was projected or none)
            result.hessian = self.hessian(X, q, psd=False)
            H_UU = result.hessian[self.free_dofs][:, self.free_dofs]
            if self._last_exact and self._last_solver is not None:
                result.factorisation = RefinedSolver(H_UU, self._last_solver)  # the result owns it now
                self._last_solver = None
            else:
                result.factorisation = SPDSolver(H_UU)
        if self._last_solver is not None:  # a factorisation no result keeps: freed now, not at the next solve
            self._last_solver.close()
            self._last_solver = None
        return result


EPS = float(np.finfo(float).eps)

# An exact Newton matrix refused (singular, or its step uphill) at the force r is not tried again
# until the force is below EXACT_HOLD r.  Near a saddle of the energy the exact matrix is refused
# again and again, each refusal a factorisation and a projected step besides: the ICT face's
# pressed lips under the barrier (lip vertices balanced on the other lip's edges) took 36 Newton
# steps without the rule and 26 with it, to the same answer; the ICT smile and mouthRollLower and
# the stylised faces' pressed lips took as many steps as without it or fewer (bench_contact.py)
EXACT_HOLD = 0.1

# cm^3: the mean flesh volume per muscle vertex of the shipped small face (30720 tets), so that
# track_weighting="volume" keeps the meaning of K_m at that density (a unit, not a fitted value)
TRACK_REFERENCE_VOLUME = 0.019


@dataclass(frozen=True, kw_only=True)
class SimulationOptions:
    """How a simulation is built from an anatomy and a rig: every choice of
    :class:`MuscleSimulation` in one record, checked once when it is made.

    Attributes
    ----------
    material : Material
        The flesh (Sec. 4).
    track_stiffness : float or tuple of float (M,)
        ``K_m`` (kPa cm), one for all muscles or one each.  20 is the value chosen on the ICT
        rig's development expressions (``benchmarks/bench_reach.py --held-out``).
    track_weighting : {"vertex", "volume"}
        ``"vertex"``: every muscle vertex's spring has stiffness ``K_m`` (Eq. 5 as written, for
        one mesh); ``"volume"``: ``K_m V_i / V_ref``, ``V_i`` the vertex's share of the flesh
        volume and ``V_ref = TRACK_REFERENCE_VOLUME``, so that the tracks, like the flesh, do not
        stiffen as the mesh is refined (:mod:`reference.tracks`; the size ladder of
        ``benchmarks/bench_scale.py`` uses it: with per-vertex springs a smile at 500k tets
        inverted 80 tets and took 16 Newton steps instead of 6).
    skin_stiffness, skin_thickness : float
        A skin layer: the isotropic term of every tet whose centroid lies within ``skin_thickness``
        cm of the skin (:meth:`reference.anatomy.Anatomy.skin_depth`) is ``skin_stiffness`` times
        stiffer (:class:`reference.fvm.FVMMesh` ``stiffness``).  The default 1 is the paper's one
        flesh.  It stays as the measured alternative to the plate below (lesson 11, ``demo
        --skin-stiffness``): the dermis is much stiffer than the fat under it, and a stiff film
        on a soft base wrinkles at a wavelength of its own, ``2 pi h (E_f / 3 E_s)^(1/3)`` (Cerda
        and Mahadevan 2003, Phys. Rev. Lett. 90, 074302), while a uniform compressed solid has no
        length scale to pick (Biot 1963, Appl. Sci. Res. A 12) and a mesh gives it its own; on
        the ICT face a layer of 2 mm, 30 times stiffer, lowers the held-out fits' crease
        (:func:`reference.heldout.crease`) by 2-20% and does not remove it.
    skin_bending : float
        ``D`` (kPa cm^3): the skin resists bending as a thin plate (:mod:`reference.bending`, an
        energy on the skin vertices relative to the rest skin carried by the bones).  The default
        0 is the paper's model; the held-out fits on the ICT rig use
        :data:`reference.heldout.SKIN_BENDING`.
    contacts : bool
        The lips' and teeth's barrier (:func:`default_contacts`) where the model names its two
        lips (``groups["lip_upper"]``, ``groups["lip_lower"]``); used by :meth:`MuscleSimulation.from_model`.
    teeth : {"proxies", "model"}
        The teeth of the contact (:func:`default_contacts`).
    dhat, force : float
        The barrier's activation distance (cm) and the force of one pair at ``dhat / 2``
        (kPa cm^2) (:class:`reference.contact.BarrierContact`).
    """

    material: Material = Material()
    track_stiffness: object = 20.0
    track_weighting: str = "vertex"
    skin_stiffness: float = 1.0
    skin_thickness: float = 0.2
    skin_bending: float = 0.0
    contacts: bool = True
    teeth: str = "proxies"
    dhat: float = DHAT
    force: float = FORCE

    def __post_init__(self):
        if not isinstance(self.material, Material):
            raise InputError(f"SimulationOptions.material: expected a Material, got {type(self.material).__name__}")
        k = as_array("SimulationOptions.track_stiffness", self.track_stiffness)
        if k.ndim > 1 or np.any(k < 0):
            raise InputError(f"SimulationOptions.track_stiffness: expected K_m >= 0 (one, or one per muscle), got "
                             f"{self.track_stiffness!r}")
        if self.track_weighting not in ("vertex", "volume"):
            raise InputError(f"SimulationOptions.track_weighting: expected 'vertex' or 'volume', got "
                             f"{self.track_weighting!r}")
        as_positive("SimulationOptions.skin_stiffness", self.skin_stiffness)
        as_positive("SimulationOptions.skin_thickness", self.skin_thickness)
        as_positive("SimulationOptions.skin_bending", self.skin_bending, allow_zero=True)
        if not isinstance(self.contacts, bool):
            raise InputError(f"SimulationOptions.contacts: expected True or False, got {self.contacts!r}")
        if self.teeth not in ("proxies", "model"):
            raise InputError(f"SimulationOptions.teeth: expected 'proxies' or 'model', got {self.teeth!r}")
        as_positive("SimulationOptions.dhat", self.dhat)
        as_positive("SimulationOptions.force", self.force)


class MuscleSimulation:
    """The simulated face of the paper: rig controls ``(b, j)`` to flesh positions ``X``.

    ``M = M(b, j)`` and ``a = a(L(C(b, j)))`` come from the muscle blendshapes (Eq. 7-9, with
    the smooth activation curve of :mod:`reference.activation`, whose slope the derivatives need
    to be continuous), ``X_C = X_C(j)`` from the bones, and :meth:`solve` balances Eq. 6.  Build
    one from a model with :meth:`from_model`.

    Parameters
    ----------
    anatomy : reference.anatomy.Anatomy
    rig : reference.rig.Rig
    options : SimulationOptions, optional
        The material, the tracks, the skin (its ``contacts``, ``teeth``, ``dhat`` and ``force``
        are :meth:`from_model`'s: here the contact terms are given as ``collisions``).
    collisions : reference.energy.EnergyTerm, optional
        The contact terms, for example :func:`default_contacts` ``(anatomy, model)`` (lips and
        teeth).  A skin plate among them is replaced by ``options.skin_bending``'s.

    Notes
    -----
    A solve's answer is a function of its arguments and of the basin its start lies in: every
    term of the energy is a function of the positions alone, and :meth:`solve` converges to the
    tolerance.  ``warm="last"`` only changes where Newton starts; where several balances exist
    (pressed lips: a lip vertex can settle on either side of a ridge of the other lip's facets),
    a start from another answer may find another one.
    """

    activation_kind = "smooth"

    def __init__(self, anatomy, rig, options: SimulationOptions | None = None, collisions=None):
        options = SimulationOptions() if options is None else options
        if not isinstance(options, SimulationOptions):
            raise InputError(f"options: expected SimulationOptions, got {type(options).__name__} (keywords go "
                             f"into the record: SimulationOptions(skin_bending=...))")
        self.options = options
        self.anatomy, self.rig = anatomy, rig
        self.muscles = anatomy.muscle_model(rig)
        stiffness = None
        if options.skin_stiffness != 1.0:  # the skin layer's tets (a factor on their isotropic term)
            stiffness = np.where(anatomy.skin_depth() < options.skin_thickness, options.skin_stiffness, 1.0)
        self.fvm = FVMMesh.from_anatomy(anatomy, options.material, stiffness)
        if isinstance(collisions, str):
            raise InputError("collisions: expected a contact model, got a string; build the default one with "
                             "default_contacts(anatomy, model)")
        if collisions is not None and not isinstance(collisions, EnergyTerm):
            raise InputError(f"collisions: expected a contact term (reference.energy.EnergyTerm, e.g. "
                             f"default_contacts(anatomy, model)), got {type(collisions).__name__}")
        collisions = self._with_plate(collisions, anatomy, rig, options.skin_bending)
        self.skin_bending = options.skin_bending
        d = anatomy.muscles
        weights = None
        if options.track_weighting == "volume":  # each spring by its vertex's share of the flesh (reference.tracks)
            weights = self.fvm.vertex_volumes()[d.vertices] / TRACK_REFERENCE_VOLUME
        self.tracks = Tracks(d.vertex_offsets, d.vertices, options.track_stiffness,
                             len(anatomy.X), weights)
        self.contacts = collisions  # the contact terms (and the skin plate), or None
        terms = [FleshTerm(self.fvm), TrackTerm(self.tracks)] + ([collisions] if collisions is not None else [])
        self.problem = QuasistaticProblem(terms, anatomy.constrained, anatomy.X)
        self.last = None  # the last converged result and its controls, for warm="last"
        self._last_controls = None
        self._interpolator = None
        self._filler = None  # the problem of elastic_fill, built at its first call

    @staticmethod
    def _with_plate(collisions, anatomy, rig, skin_bending):
        """The contact terms with this simulation's skin plate (:mod:`reference.bending`) among
        them when ``skin_bending > 0``.  A plate already among the given terms (another
        simulation's ``contacts``) is left out: the plate is ``skin_bending``'s alone."""
        terms = [] if collisions is None else list(getattr(collisions, "terms", [collisions]))
        others = [t for t in terms if not isinstance(t, SkinBending)]
        if skin_bending == 0 and len(others) == len(terms):
            return collisions  # nothing to add or take away: the caller's object itself
        if skin_bending > 0:  # the skin as a thin plate: one more term of the energy, beside the contacts
            others.append(SkinBending(anatomy.X[:anatomy.n_skin], anatomy.skin_triangles(), skin_bending,
                                      len(anatomy.X), rig.jaw_weights, rig.jaw_pivot))
        return Contacts(*others) if others else None

    @classmethod
    def from_model(cls, model, anatomy=None, options: SimulationOptions | None = None) -> "MuscleSimulation":
        """The simulation of a model (``reference.io.FaceModel``): its rig, the ``anatomy`` built
        for it (:func:`reference.builder.build`, :func:`reference.volumetric.build_volumetric`)
        or, by default, the volumetric part stored in the model file, and (``options.contacts``,
        where the model names both lips) the lips' and teeth's barrier of :func:`default_contacts`.
        The one way the library, its lessons and its scripts build a simulation."""
        from .anatomy import Anatomy
        from .rig import Rig

        options = SimulationOptions() if options is None else options
        if anatomy is None:
            if not getattr(model, "has_volume", False):
                raise InputError("from_model: the model file has no volumetric part; build its anatomy "
                                 "(reference.builder.build or reference.volumetric.build_volumetric) and pass it")
            anatomy = Anatomy.from_model(model)
        groups = getattr(model, "groups", None) or {}
        contacts = None
        if options.contacts and {"lip_upper", "lip_lower"} <= set(groups):
            contacts = default_contacts(anatomy, model, teeth=options.teeth,
                                        barrier={"dhat": options.dhat, "force": options.force})
        return cls(anatomy, Rig.from_model(model), options, contacts)

    def warm_start(self, b, j) -> np.ndarray:
        """A starting guess that honours both the rig's skin and the bones: the displacement of
        Eq. 7 on the skin and of ``X_C(j)`` on the constrained vertices, extended harmonically
        (Laplace, one factorisation kept) to the rest of the flesh."""
        return self.harmonic_fill(self.rig.evaluate(b, j), j)

    def harmonic_fill(self, skin, j) -> np.ndarray:
        """Flesh positions ``(N, 3)`` with the given skin ``(V, 3)`` and the bones at ``X_C(j)``,
        the displacement extended harmonically inside (how a surface-only model gets a volume)."""
        from .poisson import DirichletSolver

        a = self.anatomy
        skin = np.asarray(skin, dtype=float)
        if skin.shape != (a.n_skin, 3):
            raise InputError(f"the skin must have shape ({a.n_skin}, 3), got {skin.shape}")
        fixed = np.concatenate([np.arange(a.n_skin), a.constrained])
        if self._interpolator is None:
            self._interpolator = DirichletSolver(a.laplacian, fixed)
        bone = a.constrained_positions(j) - a.X[a.constrained]
        return a.X + self._interpolator.solve(np.concatenate([skin - a.X[:a.n_skin], bone]))

    def elastic_fill(self, skin, j, tol: float = 1e-7, max_iter: int = 40) -> QuasistaticResult:
        """The flesh behind a given skin ``(V, 3)``, the bones at ``X_C(j)``, as the passive flesh
        fills it: Eq. 6 with the skin and the bones held (no activation, no tracks, no contact),
        solved from :meth:`harmonic_fill`.  The harmonic extension knows nothing of the material;
        this one is the material's own answer (nearly incompressible, ``kappa``, as far as the held
        boundary lets it be), so a volume measured in it is the flesh's, not the interpolation's.
        (How a surface-only model's volume is judged: the lips' volume of :mod:`reference.heldout`;
        on the ICT held-out targets the two fills' lip volumes differ by at most ten points: the
        skin and the bones decide it.)  Returns the solve's result (``X``, ``converged``, ...)."""
        a = self.anatomy
        if self._filler is None:  # the skin and the bones held: one more problem on the same mesh
            passive = Tracks(self.tracks.offsets, self.tracks.vertices, 0.0, len(a.X))
            self._filler = QuasistaticProblem([FleshTerm(self.fvm), TrackTerm(passive)],
                                              np.concatenate([np.arange(a.n_skin), a.constrained]), a.X)
        X0 = self.harmonic_fill(skin, j)
        X_held = np.concatenate([np.asarray(skin, dtype=float), a.constrained_positions(j)])  # exactly as given
        q = Inputs(X_held, np.zeros(len(self.muscles.names)), a.X[self.tracks.vertices], j)
        return self._filler.solve(q, X0=X0, tol=tol, max_iter=max_iter, raise_on_failure=False)

    def inputs(self, b, j, extra_activation=None) -> Inputs:
        """``q = (X_C(j), a(b, j), M(b, j), j)``: everything Eq. 6 needs from the rig controls
        (:class:`reference.energy.Inputs`; the teeth on the jaw and the skin plate read ``j``).

        ``extra_activation`` (M,), optional, is added to ``a(L(C(b, j)))`` and the sum clipped to
        [0, 1]: a departure from the paper's model, used to make targets that the rig-driven
        simulation cannot reproduce exactly (``reference.experiments``)."""
        a = self.muscles.activations(b, j, self.activation_kind)
        if extra_activation is not None:
            a = np.clip(a + as_array("extra_activation", extra_activation, a.shape), 0.0, 1.0)
        return Inputs(self.anatomy.constrained_positions(j), a, self.muscles.targets(b, j), j)

    def input_jacobians(self, b, j) -> dict:
        """``{name: dq_name/dw}`` of :meth:`inputs` (no extra activation), each with ``K + 6``
        columns for the controls ``w = (b, j)``: ``"X_C"`` (3 NX, K + 6), zero for the
        blendshapes and the bones' motion for ``j``; ``"a"`` (M, K + 6) through the curves'
        lengths (Eq. 8-9); ``"M"`` (3n, K + 6) (Eq. 7); ``"j"`` (6, K + 6), ``[0 | I]``."""
        K = self.rig.n_shapes
        dXC = np.zeros((3 * len(self.anatomy.constrained), K + 6))
        dXC[:, K:] = self.anatomy.constrained_jacobian(j)
        dj = np.zeros((6, K + 6))
        dj[:, K:] = np.eye(6)
        return {"X_C": dXC, "a": self.muscles.activations_jacobian(b, j, self.activation_kind),
                "M": self.muscles.targets_jacobian(b, j), "j": dj}

    def _anchor(self, j, last=None):
        """States to start from when a warm start crosses the contact surfaces, in order (each made
        only when needed): where ``last = (X, b, j_last)`` is given (a continuation step's last
        answer), its skin carried by the rig's jaw from ``j_last`` to ``j`` and the flesh filled in
        behind it; then the rig's neutral skin with the jaw at ``j``, filled in the same way; then
        the rest skin itself with the bones at ``X_C(j)``, filled in (where the jaw closes, the
        rig's neutral carries one lip into the other: the small face's at 0.03 rad crosses at 64
        triangle pairs, and its rest shape with the bones moved inverts tets, so that no start
        was left without this one)."""
        def carried():
            X, b, j_last = last
            skin = X[:self.anatomy.n_skin] + self.rig.evaluate(b, j) - self.rig.evaluate(b, j_last)
            return self.harmonic_fill(skin, j)

        neutral = lambda: self.warm_start(np.zeros(self.rig.n_shapes), j)  # noqa: E731
        rest_skin = lambda: self.harmonic_fill(self.anatomy.X[:self.anatomy.n_skin], j)  # noqa: E731
        return (neutral, rest_skin) if last is None else (carried, neutral, rest_skin)

    def _predict(self, base, b, j, q, starts=()) -> np.ndarray:
        """The previous converged state carried to the controls ``(b, j)``: moved by the change
        of the rig warm start, or any of ``starts`` (for example the tangent predictor
        ``X + (dX/dp) dp`` of :class:`reference.face.MuscleFace`); whichever start has the lower
        energy at the new controls."""
        b0, j0 = self._last_controls
        candidates = [base.X + (self.warm_start(b, j) - self.warm_start(b0, j0))] + list(starts)
        return self._lowest_energy(candidates, q)

    def _lowest_energy(self, candidates, q) -> np.ndarray:
        """Of several starts, the one with the lowest energy at the inputs ``q`` (the first of
        equals), its constrained rows set to ``q.X_C``."""
        best, best_E = None, np.inf
        for X in candidates:
            X = np.array(X, dtype=float)
            X[self.problem.constrained] = q.X_C
            E = self.problem._safe_energy(X, q)
            if best is None or E < best_E:
                best, best_E = X, E
        return best

    def _walk(self, b, j, base, continuation, extra, kw, min_step: float = 1.0 / 64):
        """Walk to ``(b, j)`` from the last converged state (or rest) by continuation: controls
        ``p_0 + s (p - p_0)``, ``s`` growing by steps of ``1 / continuation``; each step starts
        from the state before, moved by the increment of the rig warm start or not moved,
        whichever has the lower energy.  A step that does not converge is halved and tried
        again from the last converged state, down to ``min_step``; then the controls are taken
        to be out of reach and the last result (not converged) is returned, its message naming
        where the walk stopped.  After a step that converges the step doubles again (up to
        ``1 / continuation``).  The whole walk may take ``max(2 max_iter, 50)`` Newton steps, so
        that a failure costs a bounded time (a fit's trial point out of reach is then one failed
        evaluation, not many minutes)."""
        b0, j0 = self._last_controls if base is not None else (np.zeros_like(b), np.zeros_like(j))
        X, W = (base.X if base is not None else self.fvm.X_rest), self.warm_start(b0, j0)
        s, ds, top = 0.0, 1.0 / continuation, 1.0 / continuation
        halvings, steps = 0, 0
        budget = max(2 * kw["newton"].max_iter, 50)  # Newton steps for the whole walk
        while True:
            t = min(1.0, s + ds)
            bs, js = b0 + t * (b - b0), j0 + t * (j - j0)
            q = self.inputs(bs, js, extra)
            W_next = self.warm_start(bs, js)
            X0 = self._lowest_energy([X + (W_next - W), X], q)
            anchor = self._anchor(js, (X, b0 + s * (b - b0), j0 + s * (j - j0)))
            result = self.problem.solve(q, X0=X0, raise_on_failure=False, anchor=anchor, **kw)
            steps += result.iterations
            if result.converged:
                if t >= 1.0:
                    if halvings:
                        result.message += f" (by continuation, {halvings} step(s) halved)"
                    return result
                X, W, s, ds = result.X, W_next, t, min(2 * ds, top)
                continue
            if ds / 2 < min_step:
                result.message += (f" (on the continuation path at s = {t:.3f}, after the step was halved to "
                                   f"{ds:.3g}: the controls look out of reach from s = {s:.3f})")
                return result
            if steps >= budget:
                result.message += (f" (on the continuation path at s = {t:.3f}: the walk used its {budget} Newton "
                                   f"steps and stopped at s = {s:.3f})")
                return result
            ds, halvings = ds / 2, halvings + 1
            log.debug(f"continuation: no convergence at s = {t:.3f}; step halved to {ds:.3g}")

    def solve(self, b, j, X0=None, warm: str = "rig", continuation: int = 4, extra_activation=None,
              starts=(), **kw) -> QuasistaticResult:
        """Solve Eq. 6 at ``(b, j)``.

        ``warm``: ``"rig"`` starts from :meth:`warm_start` (the rig's skin and the bones, filled in
        harmonically; it may invert tets, which the energy allows), ``"last"`` from the previous
        converged solution carried to the new controls (:meth:`_predict`; falling back to
        ``"rig"``), ``"rest"`` from the rest shape; ``X0`` overrides.

        If that solve does not converge, the solve walks there from the last converged state
        (or from rest) by continuation (:meth:`_walk`): controls ``p_0 + s (p - p_0)`` in steps
        of ``1 / continuation``, a step that fails halved until it converges; if that walk
        (from the last state) stops short, a second one walks from rest; only if a step below
        1/64 fails or a walk's Newton budget is spent does it fail (the controls are then out of
        reach, and the message says where the walks stopped).

        ``starts``: more candidate starts for ``warm="last"`` (:meth:`_predict`).

        ``extra_activation``: see :meth:`inputs` (the derivatives of
        :mod:`reference.sensitivities` do not include it, so they refuse such a result).

        ``kw``: ``newton`` (:class:`NewtonOptions`) or its fields by name, ``raise_on_failure``
        and ``keep_factorisation``, as for :meth:`QuasistaticProblem.solve`.
        """
        b = as_array("b", b, (self.rig.n_shapes,))
        j = as_array("j", j, (6,))
        if X0 is not None:
            X0 = as_array("X0", X0, (self.problem.N, 3))
        if warm not in ("rig", "last", "rest"):
            raise InputError(f"warm: expected 'rig', 'last' or 'rest', got {warm!r}")
        raise_on_failure = kw.pop("raise_on_failure", True)
        newton = {k: kw.pop(k) for k in [f.name for f in fields(NewtonOptions)] if k in kw}
        kw["newton"] = NewtonOptions.merged(kw.pop("newton", None), newton)  # checked once, before any solve
        extra = extra_activation
        q = self.inputs(b, j, extra)
        base = self.last if (self.last is not None and self.last.converged) else None
        if X0 is None:
            if warm == "last" and base is not None:
                X0 = self._predict(base, b, j, q, starts)
                if self.problem.crossings(X0, q):
                    # a carried start that crosses would be cut on its own path to a start that
                    # depends on the last state; the rig's (cut on the path from the neutral) does not,
                    # and pressed lips have more than one balance (two on the tiny face, 0.2 mm apart)
                    X0 = self.warm_start(b, j)
            elif warm in ("rig", "last"):
                X0 = self.warm_start(b, j)
        result = self.problem.solve(q, X0=X0, raise_on_failure=False, anchor=self._anchor(j), **kw)
        if not result.converged and continuation > 0:
            result = self._walk(b, j, base, continuation, extra, kw)
            if not result.converged and base is not None:
                # the last state can be a poor place to walk from (on the ICT face the walk from
                # a full mouthClose to half of it stopped 3/8 of the way): walk from rest
                first = result.message
                result = self._walk(b, j, None, continuation, extra, kw)
                if not result.converged:
                    result.message += f"; from the last state: {first}"
        result.controls = (b.copy(), j.copy())
        result.extra_activation = None if extra is None else np.array(extra, dtype=float)
        if result.converged:
            self.last, self._last_controls = result, (b.copy(), j.copy())
        elif raise_on_failure:
            raise NotConvergedError(result)
        return result


def default_contacts(anatomy, model, lip_groups=None, triangles=None, clear_rig_shapes: bool = True,
                     barrier=None, teeth: str = "proxies"):
    """The lips' and the teeth's contact: IPC's barrier on the true distances between the upper
    lip's skin, the lower lip's skin and the two sets of teeth (:class:`reference.contact.BarrierContact`).

    Parameters
    ----------
    anatomy : reference.anatomy.Anatomy
    model : reference.io.FaceModel
        The surface rig the anatomy was built from: its ``groups["lip_upper"]``,
        ``groups["lip_lower"]`` and ``triangles`` are used (one call: ``default_contacts(anatomy,
        model)``).  (Anything else, with ``lip_groups`` and ``triangles`` given.)
    lip_groups : (ndarray, ndarray), optional
        Skin vertices of the upper and of the lower lip, instead of the model's.
    triangles : ndarray (F, 3), optional
        The skin triangles, instead of the model's.
    clear_rig_shapes : bool
        Move the teeth back until the rig's own shapes are clear of them (below); False places
        them from the rest shape alone (``benchmarks/bench_ict_evaluation.py`` compares the two).
    barrier : dict, optional
        Keyword arguments of :class:`~reference.contact.BarrierContact` (``dhat``, ``force``).
    teeth : {"proxies", "model"}
        The teeth: the proxies' ellipsoids (below) triangulated, or the model's own surfaces where
        it has them (``teeth_vertices``: the ICT face's convex hulls).  The proxies stay the
        default: placed clear of the rig's own shapes, they let the ICT face's mouthRollLower
        converge in 11 Newton steps, where the hulls (which fill the dental arch the rolled lip
        reaches into) left it unconverged after 50 (``benchmarks/bench_contact.py``).

    The teeth proxies are ellipsoids behind the lips (upper: cranium, lower: jaw), across the
    mouth's width, pushed back until no flesh vertex is inside them at rest, and (for a model with
    blendshapes) until no skin vertex is inside them in any of the rig's shapes at weight 1 (with
    its jaw pose, ``blendshape_jaw``, where the model has one): the rig's skin is where the lips
    really go, so a proxy that the rig's own expressions enter is in the wrong place, and it would
    fight the muscle tracks (on the ICT face, whose lips roll back over the teeth in a smile, the
    proxies placed from the rest shape alone had 163 skin and flesh vertices inside at half a
    smile).  The flesh vertices within 2.5 cm of the mouth are tested while placing them.
    """
    from .collisions import lip_triangles
    from .contact import BarrierContact, ellipsoid_obstacle

    groups = getattr(model, "groups", None) or {}
    if lip_groups is None and "lip_upper" in groups and "lip_lower" in groups:
        lip_groups = (groups["lip_upper"], groups["lip_lower"])
    if triangles is None:
        triangles = getattr(model, "triangles", None)
    if lip_groups is None or triangles is None:
        raise InputError("default_contacts: the model names no 'lip_upper' / 'lip_lower' vertex groups (or has no "
                         "triangles); pass lip_groups and triangles")
    if teeth not in ("proxies", "model"):
        raise InputError(f"default_contacts: teeth must be 'proxies' or 'model', got {teeth!r}")
    up, lo = (np.asarray(g, np.int64) for g in lip_groups)
    proxies = [ellipsoid_obstacle(p.c, 1.0 / np.diag(p.A), p.bone)
               for p in teeth_proxies(anatomy, model, (up, lo), clear_rig_shapes)]
    obstacles = (_model_teeth(model) or proxies) if teeth == "model" else proxies
    lips = (lip_triangles(triangles, up), lip_triangles(triangles, lo))
    return Contacts(BarrierContact(lips, len(anatomy.X), anatomy.X, obstacles, anatomy.jaw_pivot, **(barrier or {})))


def teeth_proxies(anatomy, model, lip_groups, clear_rig_shapes: bool = True) -> list:
    """The two teeth proxies of :func:`default_contacts` (upper on the cranium, lower on the jaw),
    placed behind the lips ``lip_groups = (upper, lower)`` (skin vertex indices) and backed off
    until the rest shape (and, with ``clear_rig_shapes``, the rig's own shapes) is clear of them:
    :class:`reference.collisions.TeethProxy` each, at the jaw's rest pose."""
    from .collisions import TeethProxy

    X = anatomy.X
    mouth = np.concatenate([np.asarray(g, np.int64) for g in lip_groups])
    centre = X[mouth].mean(axis=0)
    width = np.ptp(X[mouth, 0])
    is_free = np.ones(len(X), bool)
    is_free[anatomy.constrained] = False
    near = np.flatnonzero(is_free & (np.linalg.norm(X - centre, axis=1) < 2.5))
    shapes = _rig_skins(model, anatomy, near) if clear_rig_shapes else None
    proxies = []
    for bone, dy in ((0, 0.45), (1, -0.45)):
        proxy = TeethProxy(centre + [0.0, dy, -1.2], np.array([0.55 * width, 0.45, 1.2]), near, bone,
                           anatomy.jaw_pivot)
        for _ in range(100):  # back it off until nothing is inside at rest, nor in the rig's shapes
            if proxy.level(X, np.zeros(6))[0].max() < -0.02 and _deepest(proxy, X, shapes) < -0.02:
                break
            proxy.c = proxy.c - [0.0, 0.0, 0.1]
        proxies.append(proxy)
    return proxies


def _model_teeth(model) -> list:
    """The teeth's surfaces of a model that has them (``teeth_vertices``, ``teeth_triangles``,
    ``teeth_bone``: the ICT face's), one obstacle per bone; an empty list otherwise."""
    from .contact import Obstacle

    arrays = getattr(model, "arrays", {}) or {}
    if "teeth_vertices" not in arrays:
        return []
    P, F, bone = (np.asarray(arrays[k]) for k in ("teeth_vertices", "teeth_triangles", "teeth_bone"))
    out = []
    for b in (0, 1):
        t = F[(bone[F] == b).all(axis=1)]
        if len(t):
            used = np.unique(t)
            local = np.full(len(P), -1)
            local[used] = np.arange(len(used))
            out.append(Obstacle(P[used].astype(float), local[t], b, "upper teeth" if b == 0 else "lower teeth"))
    return out


def _rig_skins(model, anatomy, near):
    """The rig's shapes at weight 1, each with its jaw pose: ``[(skin vertices among near (S,),
    their positions (K, S, 3), jaw poses (K, 6))]``, or None for a model without blendshapes."""
    deltas = getattr(model, "blendshape_deltas", None)
    if deltas is None or not len(deltas):
        return None
    from .rig import Rig

    rig = Rig.from_model(model)
    skin = near[near < anatomy.n_skin]
    poses = np.asarray(getattr(model, "arrays", {}).get("blendshape_jaw", np.zeros((rig.n_shapes, 6))), float)
    eye = np.eye(rig.n_shapes)
    positions = np.stack([rig.evaluate(eye[k], poses[k])[skin] for k in range(rig.n_shapes)])
    return skin, positions, poses


def _deepest(proxy, X, shapes) -> float:
    """The largest level value (positive inside) of the rig's skin in any of its shapes."""
    if shapes is None:
        return -np.inf
    skin, positions, poses = shapes
    rows = np.flatnonzero(np.isin(proxy.vertices, skin))
    deepest = -np.inf
    Y = X.copy()
    for k in range(len(positions)):  # one level evaluation per shape (tens of shapes)
        Y[skin] = positions[k]
        deepest = max(deepest, float(proxy.level(Y, poses[k])[0][rows].max(initial=-np.inf)))
    return deepest
