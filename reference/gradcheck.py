"""Finite-difference checks of derivatives: every derivative test of the project uses these.

Three tools:

* :func:`numerical_jacobian`: central differences, ``(f(x + h e_i) - f(x - h e_i)) / 2h``,
  error ``O(h^2)``; the default step ``h_i = eps^(1/3) max(1, |x_i|)`` balances truncation
  against round-off (as scipy's ``_numdiff`` does for 3-point differences).
* :func:`check_jacobian`: compares an analytic Jacobian (or its products with a few directions)
  with central differences over a sweep of steps and keeps the best, so that neither an unlucky
  step nor round-off decides the verdict.  The arrays are compared by the rule
  ``max |a - b| <= tol * max(max |a|, max |b|)``: relative to their scale, whatever it is (a
  floor of 1 in the denominator would make the test absolute below 1, and looser than it reads
  on small quantities).
* :func:`taylor_test`: the remainder ``r(eps) = |f(x + eps dx) - f(x) - eps J dx|`` shrinks as
  ``eps^2`` exactly when ``J`` is the derivative; the observed order is the fitted slope of
  ``log r`` against ``log eps`` (after pyadjoint's ``taylor_to_dict``).  A wrong ``J`` leaves a
  first-order term, so the slope falls towards 1.

Functions ``f`` take a float vector of shape ``(n,)`` and return an array of any shape, which is
flattened (row-major) to ``(m,)``; Jacobians are ``(m, n)``.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError

__all__ = [
    "numerical_jacobian",
    "relative_error",
    "allclose",
    "check_jacobian",
    "GradCheckResult",
    "taylor_test",
    "TaylorResult",
    "LessonChecks",
]

EPS = np.finfo(float).eps
DEFAULT_STEPS = tuple(10.0 ** -k for k in range(2, 9))  # 1e-2 ... 1e-8, relative to max(1, |x|)


def _flat(f: Callable, x: np.ndarray) -> np.ndarray:
    return np.asarray(f(x), dtype=float).reshape(-1)


def numerical_jacobian(f: Callable, x: np.ndarray, step: float | None = None) -> np.ndarray:
    """Central-difference Jacobian of ``f`` at ``x``.

    Parameters
    ----------
    f : callable, ``(n,) -> array`` (flattened to ``(m,)``)
    x : ndarray, shape (n,)
    step : float, optional
        Relative step; coordinate ``i`` uses ``h_i = step * max(1, |x_i|)``.
        Default ``eps^(1/3)``, about 6e-6.

    Returns
    -------
    J : ndarray, shape (m, n)
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    step = EPS ** (1.0 / 3.0) if step is None else float(step)
    h = step * np.maximum(1.0, np.abs(x))
    columns = []
    for i in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp[i] += h[i]
        xm[i] -= h[i]
        # the step actually taken, after rounding x + h to a float
        columns.append((_flat(f, xp) - _flat(f, xm)) / (xp[i] - xm[i]))
    return np.stack(columns, axis=1)


def numerical_directional(f: Callable, x: np.ndarray, directions: np.ndarray,
                          step: float | None = None) -> np.ndarray:
    """Central differences of ``f`` along the rows of ``directions``.

    Parameters
    ----------
    directions : ndarray, shape (r, n)

    Returns
    -------
    ndarray, shape (m, r)
        Column ``i`` approximates ``J @ directions[i]``.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    step = EPS ** (1.0 / 3.0) if step is None else float(step)
    D = np.atleast_2d(np.asarray(directions, dtype=float))
    columns = []
    for d in D:
        h = step * max(1.0, float(np.max(np.abs(x)))) / max(float(np.max(np.abs(d))), 1e-300)
        columns.append((_flat(f, x + h * d) - _flat(f, x - h * d)) / (2.0 * h))
    return np.stack(columns, axis=1)


def relative_error(a: np.ndarray, b: np.ndarray, floor: float = 0.0) -> float:
    """``max |a - b| / max(max |a|, max |b|, floor)``: the largest difference relative to the
    arrays' scale (so it reads the same for a Jacobian of size 1e-3 as of size 1e3; an entry
    much smaller than the largest is compared at the largest's scale, where finite differences
    are accurate).  ``floor`` (default 0) is an absolute scale below which a difference counts
    as zero-level noise (for quantities that vanish); 0 for empty or all-zero arrays."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise InputError(f"relative_error: shapes differ, {a.shape} vs {b.shape}")
    if a.size == 0:
        return 0.0
    diff = float(np.max(np.abs(a - b)))
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))), float(floor))
    return diff / scale if scale > 0 else diff


def allclose(a: np.ndarray, b: np.ndarray, tol: float, floor: float = 0.0) -> bool:
    """The comparison rule of the project: ``max |a - b| <= tol * max(max |a|, max |b|, floor)``."""
    return relative_error(a, b, floor) <= tol


@dataclass
class GradCheckResult:
    """Outcome of :func:`check_jacobian`.

    Attributes
    ----------
    ok : bool
        The best error is within ``tol``.
    error : float
        Best relative error over the step sweep (see :func:`relative_error`).
    step : float
        The relative step that gave it.
    errors : dict
        Relative error for every step tried.
    tol : float
    """

    ok: bool
    error: float
    step: float
    errors: dict = field(default_factory=dict)
    tol: float = 0.0

    def __bool__(self) -> bool:
        return self.ok

    def __str__(self) -> str:
        sweep = ", ".join(f"{h:.0e}: {e:.2e}" for h, e in self.errors.items())
        verdict = "ok" if self.ok else "FAILED"
        return (f"gradient check {verdict}: best relative error {self.error:.3e} at step "
                f"{self.step:.0e} (tol {self.tol:.0e}); sweep {sweep}")


def check_jacobian(f: Callable, jac, x: np.ndarray, tol: float = 1e-6,
                   steps=DEFAULT_STEPS, directions: np.ndarray | None = None) -> GradCheckResult:
    """Compare an analytic Jacobian with central differences over a sweep of steps.

    Parameters
    ----------
    f : callable, ``(n,) -> array``
    jac : ndarray, shape (m, n), or callable ``x -> (m, n)``
        The analytic Jacobian at ``x`` (a sparse matrix is accepted).
    x : ndarray, shape (n,)
    tol : float
        Pass when the best relative error (:func:`relative_error`) is at most ``tol``.
    steps : sequence of float
        Relative steps to sweep; the best error is kept.
    directions : ndarray, shape (r, n), optional
        Compare ``J @ d`` for these directions instead of the full Jacobian (for large ``n``).

    Returns
    -------
    GradCheckResult
        Truthy when it passed; ``str()`` gives the whole sweep.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    J = jac(x) if callable(jac) else jac
    if directions is None or not hasattr(J, "toarray"):  # a sparse J stays sparse for J @ d
        J = J.toarray() if hasattr(J, "toarray") else np.asarray(J, dtype=float)
    m = _flat(f, x).size
    if J.shape != (m, x.size):
        raise InputError(f"check_jacobian: Jacobian has shape {J.shape}, expected {(m, x.size)}")
    if directions is not None:
        D = np.atleast_2d(np.asarray(directions, dtype=float))
        expected = J @ D.T
    errors = {}
    for h in steps:
        if directions is None:
            approx = numerical_jacobian(f, x, h)
            errors[h] = relative_error(J, approx)
        else:
            errors[h] = relative_error(expected, numerical_directional(f, x, D, h))
    best = min(errors, key=lambda h: errors[h] if np.isfinite(errors[h]) else np.inf)  # a step past a
    # singularity (a barrier's pole) gives NaN: it is one of the sweep's steps, not the answer
    return GradCheckResult(errors[best] <= tol, errors[best], best, errors, tol)


@dataclass
class TaylorResult:
    """Outcome of :func:`taylor_test`.

    Attributes
    ----------
    order : float
        Fitted slope of ``log r1`` against ``log eps`` (about 2 for a correct derivative).
    eps : ndarray, shape (n,)
    r0 : ndarray, shape (n,)
        ``|f(x + eps dx) - f(x)|`` (shrinks at rate 1).
    r1 : ndarray, shape (n,)
        ``|f(x + eps dx) - f(x) - eps J dx|`` (shrinks at rate 2).
    rates : ndarray, shape (n - 1,)
        Local rates ``log(r1[i] / r1[i+1]) / log(eps[i] / eps[i+1])``.
    roundoff : bool
        Some remainders were at round-off level and left out of the fit.
    """

    order: float
    eps: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    rates: np.ndarray
    roundoff: bool

    def __str__(self) -> str:
        rows = "\n".join(f"  eps {e:.3e}  r0 {a:.3e}  r1 {b:.3e}"
                         for e, a, b in zip(self.eps, self.r0, self.r1))
        return f"Taylor test: observed order {self.order:.3f}\n{rows}"


def taylor_test(f: Callable, jac, x: np.ndarray, dx: np.ndarray | None = None,
                eps0: float = 1e-3, n: int = 6, seed: int = 0,
                jvp: Callable | None = None) -> TaylorResult:
    """Taylor-remainder test of a derivative along one direction.

    Parameters
    ----------
    f : callable, ``(n,) -> array``
    jac : ndarray (m, n), callable ``x -> (m, n)``, or None
        The Jacobian at ``x`` (a sparse matrix is accepted); None when ``jvp`` is given.
    x : ndarray, shape (n,)
    dx : ndarray, shape (n,), optional
        Direction; by default a seeded random unit vector scaled by ``max(1, |x|)``.
    eps0 : float
        Largest step; the step is halved ``n - 1`` times.
    n : int
        Number of steps.
    jvp : callable ``(x, dx) -> array``, optional
        The directional derivative ``J dx``, for chains whose Jacobian is never formed.

    Returns
    -------
    TaylorResult
        ``order`` is about 2 for a correct derivative, about 1 for a wrong one.
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    if dx is None:
        dx = np.random.default_rng(seed).standard_normal(x.size)
        dx *= max(1.0, float(np.max(np.abs(x)))) / np.linalg.norm(dx)
    dx = np.asarray(dx, dtype=float).reshape(-1)
    if jvp is not None:
        Jdx = np.asarray(jvp(x, dx), dtype=float).reshape(-1)
    else:
        J = jac(x) if callable(jac) else jac
        Jdx = np.asarray(J @ dx, dtype=float).reshape(-1)
    f0 = _flat(f, x)
    eps = eps0 * 0.5 ** np.arange(n)
    r0, r1 = np.empty(n), np.empty(n)
    for i, e in enumerate(eps):
        fe = _flat(f, x + e * dx)
        r0[i] = np.linalg.norm(fe - f0)
        r1[i] = np.linalg.norm(fe - f0 - e * Jdx)
    # remainders below ~1000 ulps of |f| are round-off, not Taylor remainder
    floor = 1e3 * EPS * max(np.linalg.norm(f0), 1.0)
    usable = r1 > floor
    roundoff = not bool(np.all(usable))
    if roundoff:
        warnings.warn("taylor_test: some remainders reached round-off level; "
                      "they were left out of the fit (increase eps0)", RuntimeWarning, stacklevel=2)
    with np.errstate(divide="ignore", invalid="ignore"):
        rates = np.log(r1[:-1] / r1[1:]) / np.log(eps[:-1] / eps[1:])
    if usable.sum() >= 2:
        order = float(np.polyfit(np.log(eps[usable]), np.log(r1[usable]), 1)[0])
    else:
        order = np.inf  # remainder vanished: f is linear along dx and J is exact
    return TaylorResult(order, eps, r0, r1, rates, roundoff)


class LessonChecks(dict):
    """The numbers a lesson prints as its checks, by name; :meth:`save` writes them as JSON
    (``OUT/NN_checks.json``) so that the test suite holds every lesson to stated values, the way
    it runs them (scikit-fem's habit: each example imported by a test with its golden numbers)."""

    def save(self, path) -> None:
        clean = {k: (float(v) if isinstance(v, (float, np.floating, int, np.integer)) else v) for k, v in self.items()}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(clean, indent=1, sort_keys=True) + "\n")
