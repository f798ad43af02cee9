"""Powell's dogleg for nonlinear least squares, and a bounded path through nlopt (Sec. 8).

The paper's fits minimise sums of squares ``F(x) = 1/2 |r(x)|^2`` with Chumpy's dogleg.  Here,
after Lourakis and Argyros (2005, "Is Levenberg-Marquardt the most efficient optimization
algorithm for implementing bundle adjustment?", Sec. 3) and Madsen, Nielsen and Tingleff (2004,
"Methods for non-linear least squares problems", Sec. 3.3): with the Jacobian ``J``, the
gradient ``g = J^T r``,

* the Gauss-Newton step ``h_gn`` minimises ``|r + J h|`` (a least-squares solve);
* the steepest-descent step is ``h_sd = -alpha g`` with ``alpha = |g|^2 / |J g|^2``, the
  minimiser of the linear model along ``-g``;
* the dogleg step inside the trust region of radius ``Delta``: ``h_gn`` if it fits; else
  ``-(Delta / |g|) g`` if even ``h_sd`` does not fit; else ``h_sd + beta (h_gn - h_sd)`` with
  ``beta`` putting it on the boundary;
* the gain ratio ``rho = (F(x) - F(x + h)) / (L(0) - L(h))``, ``L(h) = 1/2 |r + J h|^2``, with
  the predicted reduction written without cancellation, ``L(0) - L(h) = -r.Jh - |Jh|^2 / 2``:
  the step is taken when ``rho > 0``; ``Delta`` grows to ``max(Delta, 3 |h|)`` when
  ``rho > 0.75`` and shrinks to half of ``min(Delta, |h|)`` when ``rho < 0.25`` (below the step
  just tried, so that a rejected Gauss-Newton step is not tried again);
* it stops when ``|g|_inf <= gtol``; when ``|h| <= xtol (|x| + xtol)`` (the step, or the radius,
  has become negligible); when ``|r|^2 <= ftol``; when the predicted reduction of the next step,
  or the actual reduction of the last one taken, is below ``ftol_rel F(x)`` (a relative rule,
  which a fit of any size reaches: the cost has stopped changing at the precision that matters,
  and a step predicted to gain nothing is not worth a model evaluation); or after ``max_iter``
  iterations.  A ``KeyboardInterrupt`` during a long fit stops it too, returning the best point
  so far (status -1); ``callback(x, cost)`` sees every accepted point.

With bounds ``lower <= x <= upper`` (controls an animator would accept, weights in [0, 1]) the
trust region is measured in the max norm, so that it and the bounds together are one box, and
the step minimises the linear model ``|r + J h|`` exactly over that box (a bounded linear least
squares problem, SciPy's BVLS); the gain ratio and the radius rules are those above, the
gradient test uses the projected gradient (zero at a bounded minimiser).  This is the
"rectangular trust region" of Voglis and Lagaris (2004, "A rectangular trust region dogleg
approach for unconstrained and bound constrained nonlinear optimization"), with the exact
box-constrained model minimiser in place of their dogleg path: the fits have tens of unknowns,
so the exact subproblem costs little next to one model evaluation, once it is posed on ``n``
rows: :func:`reduced_model` turns a tall ``(J, r)`` (an image fit's pyramid has ``m`` in the
tens of thousands) into the ``(R, c)`` of the same linear model, one QR factorisation per
accepted point, where BVLS would otherwise solve a tall least-squares problem for every change
of its active set (on the tiny face's shading fit at 160 x 120, 76,800 rows and 32 unknowns:
0.37 s a step, 0.13 s for the factorisation).

Shapes: ``x (n,)``, residuals ``r (m,)``, ``J (m, n)`` dense (the fits have tens of unknowns).

:func:`minimize_bounded` is the bounded path: nlopt's L-BFGS (or MMA) on ``F`` with the gradient
``J^T r`` supplied by the caller, so that a face model can give it by one adjoint solve.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields, replace
from typing import Callable

import numpy as np
from scipy.optimize import OptimizeResult, lsq_linear

from .errors import InputError, as_positive

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["dogleg_step", "box_step", "reduced_model", "projected_gradient", "dogleg", "DoglegOptions", "minimize_bounded"]


def dogleg_step(J: np.ndarray, r: np.ndarray, g: np.ndarray, radius: float) -> tuple[np.ndarray, str]:
    """The dogleg step inside the trust region of ``radius`` (module docstring), and its kind:
    ``"gauss-newton"``, ``"steepest"`` or ``"dogleg"``."""
    h_gn = np.linalg.lstsq(J, -r, rcond=None)[0]
    if np.linalg.norm(h_gn) <= radius:
        return h_gn, "gauss-newton"
    Jg = J @ g
    alpha = (g @ g) / max(Jg @ Jg, np.finfo(float).tiny)
    h_sd = -alpha * g
    if np.linalg.norm(h_sd) >= radius:
        return -(radius / np.linalg.norm(g)) * g, "steepest"
    # beta >= 0 solves |h_sd + beta d| = radius, d = h_gn - h_sd
    d = h_gn - h_sd
    a, b, c = d @ d, 2 * (h_sd @ d), h_sd @ h_sd - radius ** 2
    beta = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
    return h_sd + beta * d, "dogleg"


def box_step(J: np.ndarray, r: np.ndarray, x: np.ndarray, lower: np.ndarray, upper: np.ndarray,
             radius: float) -> tuple[np.ndarray, str]:
    """The bounded step (module docstring): ``min |r + J h|`` over the box
    ``max(lower - x, -radius) <= h <= min(upper - x, radius)``, solved exactly by SciPy's
    bounded-variable least squares (BVLS); controls pinned at a bound by both limits stay put.
    The kind is ``"gauss-newton"`` when no limit is active at the solution, else ``"box"``."""
    lo, hi = np.maximum(lower - x, -radius), np.minimum(upper - x, radius)
    h = np.zeros_like(x)
    free = hi > lo
    if free.any():
        h[free] = lsq_linear(J[:, free], -r, bounds=(lo[free], hi[free]), method="bvls").x
    h = np.clip(h, lo, hi)
    tight = 1e-12 * max(1.0, radius)
    at_limit = (h <= lo + tight) | (h >= hi - tight)
    return h, ("box" if at_limit.any() else "gauss-newton")


def reduced_model(J: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R (n, n), c (n,))`` with ``|r + J h|^2 = |c + R h|^2 + const`` for every ``h``: the same
    linear model on ``n`` rows, for :func:`box_step` on a tall ``J (m, n)``.  The rows where ``J``
    is zero only add to the constant and are left out; then ``[J r] = Q [[R, c], [0, rho]]`` (QR
    of the augmented matrix, ``R`` only).  ``(J, r)`` itself when ``m <= 2 n``."""
    m, n = J.shape
    if m <= 2 * n:
        return J, r
    rows = np.flatnonzero(np.any(J != 0, axis=1))
    if len(rows) <= 2 * n:
        return J[rows], r[rows]
    Rc = np.linalg.qr(np.column_stack([J[rows], r[rows]]), mode="r")  # (n + 1, n + 1)
    return Rc[:n, :n], Rc[:n, n]


def projected_gradient(g: np.ndarray, x: np.ndarray, lower, upper) -> np.ndarray:
    """``g`` without the components that push ``x`` out through a bound it sits on (its norm is
    zero at a minimiser of the bounded problem, the first-order (KKT) condition)."""
    if lower is None:
        return g
    g = g.copy()
    g[(x <= lower) & (g > 0)] = 0.0
    g[(x >= upper) & (g < 0)] = 0.0
    return g


@dataclass(frozen=True)
class DoglegOptions:
    """The settings of one :func:`dogleg` run, checked when made.

    Attributes
    ----------
    radius : float, optional
        Initial trust radius (default ``max(1, |x0|)``).
    gtol, xtol, ftol : float
        Stopping thresholds on ``|g|_inf``, the relative step and ``|r|^2``.
    ftol_rel : float
        The relative rule: stop when a step is predicted to reduce, or the last taken step did
        reduce, the cost by less than ``ftol_rel`` times the cost (1e-14: about fifty units in the
        last place of the cost, below which a change is round-off).
    max_iter : int
        Iterations at most.
    reject : tuple of exception types
        What ``fun`` may raise at a trial point (a simulation that does not converge there): the
        step is rejected and the radius halved, as for a cost increase.
    """

    radius: float | None = None
    gtol: float = 1e-10
    xtol: float = 1e-12
    ftol: float = 0.0
    ftol_rel: float = 1e-14
    max_iter: int = 100
    reject: tuple = (RuntimeError,)

    def __post_init__(self):
        if self.radius is not None:
            object.__setattr__(self, "radius", as_positive("radius", self.radius))
        for name in ("gtol", "xtol", "ftol", "ftol_rel"):
            object.__setattr__(self, name, as_positive(name, getattr(self, name), allow_zero=True))
        if isinstance(self.max_iter, bool) or not isinstance(self.max_iter, (int, np.integer)) or self.max_iter < 0:
            raise InputError(f"max_iter: expected a whole number of iterations >= 0, got {self.max_iter!r}")
        reject = self.reject if isinstance(self.reject, tuple) else (self.reject,)
        if not all(isinstance(e, type) and issubclass(e, BaseException) for e in reject):
            raise InputError(f"reject: expected exception types, got {self.reject!r}")
        object.__setattr__(self, "reject", reject)


def dogleg(fun: Callable, jac: Callable, x0, bounds=None, domain=None, callback: Callable | None = None,
           options: DoglegOptions | None = None, **settings) -> OptimizeResult:
    """Minimise ``1/2 |fun(x)|^2`` by Powell's dogleg (module docstring), optionally within bounds.

    Parameters
    ----------
    fun : callable ``x (n,) -> r (m,)``
    jac : callable ``x (n,) -> J (m, n)`` (called after ``fun`` at the same ``x``, so a model
        may reuse work)
    x0 : (n,) start
    options : DoglegOptions, optional
        The tolerances, the iteration limit, the initial radius and the rejected exceptions.
    settings :
        Fields of :class:`DoglegOptions` by name (``max_iter=30``), over ``options``; an unknown
        name is refused.
    callback : callable ``(x, cost)``, optional
        Called at the start and after every accepted step (to save the best point of a long fit).
    bounds : ``(lower, upper)``, optional
        Keep ``lower <= x <= upper`` (``x0`` is clipped into them): the trust region becomes the
        box ``|h|_inf <= radius`` and each step is :func:`box_step`; ``gtol`` then applies to
        :func:`projected_gradient`.
    domain : ``(lower, upper)``, optional
        Where ``fun`` is defined (a rig refuses a jaw rotation beyond +-pi), as distinct from
        ``bounds``, a constraint the caller chose: ``x0`` is not moved into it (``fun`` judges a
        start outside), and no trial point leaves it.  With ``bounds`` the two boxes are
        intersected.  Without, a dogleg step that would leave the domain is replaced by
        :func:`box_step` over the domain and the max-norm trust box: the exact minimiser of the
        linear model there, so its predicted reduction is never negative, and positive unless
        ``x`` is stationary within the domain (projecting the dogleg step onto the domain can
        raise the model; shortening it stalls on the boundary).  Steps that stay inside are the
        plain dogleg's, to the bit.

    Returns
    -------
    scipy.optimize.OptimizeResult
        ``x``, ``fun`` (residuals), ``cost`` (``1/2 |r|^2``), ``jac``, ``grad``, ``nit``,
        ``nfev``, ``njev``, ``status`` (0: max_iter, 1: gradient, 2: step, 3: residual,
        4: relative cost change, -1: interrupted), ``message``, ``success``, ``history`` (cost
        per iteration), ``rejected`` (trial points whose cost did not decrease or whose model
        evaluation failed), ``failed`` (those whose model evaluation failed).
    """
    opt = _options(options, settings)
    gtol, xtol, ftol, ftol_rel, reject = opt.gtol, opt.xtol, opt.ftol, opt.ftol_rel, opt.reject
    x, box = _bounded_start(np.array(x0, dtype=float), bounds)
    r = np.asarray(fun(x), dtype=float)
    if not np.all(np.isfinite(r)):
        raise InputError("dogleg: the residual at the start is not finite")
    _add_domain(box, x, domain)
    J = np.asarray(jac(x), dtype=float)
    if J.shape != (r.size, x.size):
        raise InputError(f"dogleg: the Jacobian has shape {J.shape}, expected {(r.size, x.size)}")
    nfev = njev = 1
    cost, g = 0.5 * r @ r, J.T @ r
    radius = opt.radius if opt.radius is not None else max(1.0, np.linalg.norm(x))
    history, rejected, failed = [cost], 0, 0
    status, message = 0, "maximum number of iterations reached"
    if callback is not None:
        callback(x.copy(), cost)
    k, model = 0, None  # model: the box steps' reduced linear model at x (reduced_model), made when first needed
    try:
        for k in range(1, opt.max_iter + 1):
            if np.abs(projected_gradient(g, x, box.g_lo, box.g_hi)).max(initial=0.0) <= gtol:
                status, message = 1, "gradient below gtol"
                break
            if 2 * cost <= ftol:
                status, message = 3, "residual below ftol"
                break
            h, kind, h_norm, model = _trial_step(J, r, g, x, radius, box, model)
            if h_norm <= xtol * (np.linalg.norm(x) + xtol):
                status, message = 2, "step below xtol"
                break
            Jh = J @ h
            predicted = -(r @ Jh) - 0.5 * (Jh @ Jh)  # L(0) - L(h), without cancellation
            if predicted <= ftol_rel * cost:
                status, message = 4, "predicted reduction below ftol_rel * cost"
                break
            x_new = box.clip(x + h)
            nfev += 1
            r_new, cost_new, broke = _evaluate(fun, x_new, reject, k)
            failed += broke
            rho, reduction = (cost - cost_new) / predicted, cost - cost_new
            if rho > 0:
                x, r, cost = x_new, r_new, cost_new
                J, model = np.asarray(jac(x), dtype=float), None
                njev += 1
                g = J.T @ r
                if callback is not None:
                    callback(x.copy(), cost)
            else:
                rejected += 1
            radius = _new_radius(radius, rho, h_norm)
            history.append(cost)
            pg = np.abs(projected_gradient(g, x, box.g_lo, box.g_hi)).max()
            log.info(f"dogleg {k:3d}: cost {cost:.6e}  |g| {pg:.1e}  step {h_norm:.1e} ({kind})"
                     f"  radius {radius:.1e}  {'taken' if rho > 0 else 'rejected'}")
            if rho > 0 and reduction <= ftol_rel * cost:
                status, message = 4, "cost change below ftol_rel * cost"
                break
            if radius <= xtol * (np.linalg.norm(x) + xtol):
                status, message = 2, "trust radius below xtol"
                break
    except KeyboardInterrupt:
        status, message = -1, "interrupted: the best point so far"
    return OptimizeResult(x=x, fun=r, cost=cost, jac=J, grad=g, nit=k, nfev=nfev, njev=njev,
                          status=status, message=message, success=status > 0, history=np.array(history),
                          rejected=rejected, failed=failed)


def _options(options: DoglegOptions | None, settings: dict) -> DoglegOptions:
    """``options`` (default :class:`DoglegOptions`) with the named ``settings`` over it."""
    options = DoglegOptions() if options is None else options
    if not isinstance(options, DoglegOptions):
        raise InputError(f"options: expected an optimize.DoglegOptions, got {type(options).__name__}")
    unknown = sorted(set(settings) - {f.name for f in fields(DoglegOptions)})
    if unknown:
        raise InputError(f"dogleg: unknown setting(s) {unknown}; DoglegOptions has "
                         f"{[f.name for f in fields(DoglegOptions)]}")
    return replace(options, **settings) if settings else options


@dataclass
class _Box:
    """The boxes of a :func:`dogleg` run: ``lower``/``upper`` the bounds (intersected with the
    domain), ``dom_lo``/``dom_hi`` the domain where there are no bounds, and ``g_lo``/``g_hi`` the
    box the projected gradient is taken in (the bounds, else the domain); None where absent."""

    lower: np.ndarray = None
    upper: np.ndarray = None
    dom_lo: np.ndarray = None
    dom_hi: np.ndarray = None

    @property
    def g_lo(self):
        return self.lower if self.lower is not None else self.dom_lo

    @property
    def g_hi(self):
        return self.upper if self.upper is not None else self.dom_hi

    def clip(self, x):
        """A trial point kept in the bounds, else in the domain."""
        if self.lower is not None:
            return np.clip(x, self.lower, self.upper)
        if self.dom_lo is not None:
            return np.clip(x, self.dom_lo, self.dom_hi)
        return x


def _shaped(pair, x) -> list:
    return [np.broadcast_to(np.asarray(b, dtype=float), x.shape).copy() for b in pair]


def _bounded_start(x, bounds) -> tuple[np.ndarray, _Box]:
    """The start clipped into the bounds (checked to be in order), and the run's boxes so far."""
    box = _Box()
    if bounds is not None:
        box.lower, box.upper = _shaped(bounds, x)
        if np.any(box.lower > box.upper):
            raise InputError(f"dogleg: lower bound above upper bound at entries "
                             f"{np.flatnonzero(box.lower > box.upper)}")
        x = np.clip(x, box.lower, box.upper)
    return x, box


def _add_domain(box: _Box, x, domain) -> None:
    """The domain into the run's boxes: intersected with the bounds where there are some, kept
    apart otherwise; a start outside it is refused (after ``fun`` has judged it first)."""
    if domain is None:
        return
    lo, hi = _shaped(domain, x)
    outside = np.flatnonzero((x < lo) | (x > hi))
    if outside.size:
        raise InputError(f"dogleg: the start lies outside the domain at entries {outside.tolist()}")
    if box.lower is not None:  # the bounded step keeps to both
        box.lower, box.upper = np.maximum(box.lower, lo), np.minimum(box.upper, hi)
    else:
        box.dom_lo, box.dom_hi = lo, hi


def _trial_step(J, r, g, x, radius, box: _Box, model):
    """The step of one iteration, its kind, its length in the trust region's norm, and the reduced
    model (made here when a box step first needs it): :func:`box_step` within bounds; otherwise
    :func:`dogleg_step`, replaced by a box step over the domain where it would leave it."""
    if box.lower is not None:
        model = model or reduced_model(J, r)
        h, kind = box_step(*model, x, box.lower, box.upper, radius)
        return h, kind, np.abs(h).max(initial=0.0), model
    h, kind = dogleg_step(J, r, g, radius)
    if box.dom_lo is not None and np.any((x + h < box.dom_lo) | (x + h > box.dom_hi)):
        model = model or reduced_model(J, r)
        h, kind = box_step(*model, x, box.dom_lo, box.dom_hi, radius)
        return h, "domain " + kind, np.abs(h).max(initial=0.0), model
    return h, kind, np.linalg.norm(h), model


def _evaluate(fun, x, reject, k) -> tuple:
    """``(r, cost, failed)`` at a trial point: the cost is ``inf`` where the residual is not finite,
    and where ``fun`` raises one of ``reject`` (``r`` None, ``failed`` 1)."""
    try:
        r = np.asarray(fun(x), dtype=float)
    except reject as err:
        log.info(f"dogleg {k:3d}: the model failed at the trial point: {err}; step rejected")
        return None, np.inf, 1
    return r, (0.5 * r @ r if np.all(np.isfinite(r)) else np.inf), 0


def _new_radius(radius: float, rho: float, h_norm: float) -> float:
    """The trust radius after a step of length ``h_norm`` whose actual reduction was ``rho`` times
    the predicted one: tripled past the step on a good fit (``rho > 0.75``), halved below it on a
    poor one (``rho < 0.25``)."""
    if rho > 0.75:
        return max(radius, 3 * h_norm)
    if rho < 0.25:
        return 0.5 * min(radius, h_norm)
    return radius


def minimize_bounded(fun_and_grad: Callable, x0, lower, upper, algorithm: str = "LD_LBFGS",
                     ftol_rel: float = 1e-12, xtol_rel: float = 1e-10, max_eval: int = 500) -> OptimizeResult:
    """Minimise a smooth ``F(x)`` within ``lower <= x <= upper`` with nlopt.

    Parameters
    ----------
    fun_and_grad : callable ``x -> (F, dF/dx (n,))`` (for a fit, ``F = 1/2 |r|^2`` and
        ``dF/dx = J^T r``, which a face model gives by one adjoint solve)
    x0, lower, upper : (n,); ``x0`` is clipped into the bounds
    algorithm : an nlopt gradient algorithm that handles bounds (``"LD_LBFGS"``, ``"LD_MMA"``,
        ``"LD_SLSQP"``)

    Returns
    -------
    scipy.optimize.OptimizeResult with ``x``, ``fun`` (F), ``jac`` (the gradient), ``nfev``,
    ``status`` (nlopt's code), ``message``, ``success``.
    """
    import nlopt

    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    if not (lower.shape == upper.shape == x0.shape):
        raise InputError(f"bounds {lower.shape}, {upper.shape} and start {x0.shape} must have the same shape")
    if np.any(lower > upper):
        raise InputError(f"lower bound above upper bound at entries {np.flatnonzero(lower > upper)}")
    opt = nlopt.opt(getattr(nlopt, algorithm), x0.size)
    opt.set_lower_bounds(lower)
    opt.set_upper_bounds(upper)
    opt.set_ftol_rel(ftol_rel)
    opt.set_xtol_rel(xtol_rel)
    opt.set_maxeval(max_eval)
    count = {"n": 0, "best": np.inf, "x": None, "grad": None}

    def objective(x, grad):
        F, dF = fun_and_grad(np.array(x))
        count["n"] += 1
        if grad.size:
            grad[:] = dF
        if F < count["best"]:
            count.update(best=F, x=np.array(x), grad=np.array(dF))
        log.info(f"nlopt {count['n']:3d}: F {F:.6e}")
        return float(F)

    opt.set_min_objective(objective)
    try:
        x = opt.optimize(np.clip(x0, lower, upper))
        status, message = opt.last_optimize_result(), "nlopt finished"
    except nlopt.RoundoffLimited:
        x, status, message = count["x"], nlopt.ROUNDOFF_LIMITED, "nlopt stopped by round-off (best point returned)"
    F = count["best"]
    return OptimizeResult(x=np.asarray(x), fun=F, jac=count["grad"], nfev=count["n"], status=status,
                          message=message, success=status > 0 or status == nlopt.ROUNDOFF_LIMITED)
