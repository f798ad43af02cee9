"""The package's exceptions, and the checks that raise them at the public boundary.

Every error the library raises on purpose is a :class:`FaceKitError`, so a caller (the CLI, a
fitting script, a backend's test suite) can catch the library's refusals without catching its
bugs.  Under it:

* :class:`InputError` (a ``ValueError``): an argument is wrong.  The message names the argument,
  what was expected and what was found (``"X0: expected shape (812, 3), got (812, 2)"``).
  :class:`UnknownNameError` (also a ``KeyError``) is the one for a name that is not in a list.
* :class:`ModelFormatError` (an ``InputError``): a model file that cannot be read or is
  inconsistent.
* :class:`InvertedElementError` (an ``InputError``): a deformation gradient or a rest tet with
  ``J <= 0`` where the formula needs ``J > 0``.
* :class:`NotConvergedError` and :class:`FaceEvaluationError` (``RuntimeError``\\ s): the inputs
  were fine but the simulation did not reach equilibrium; they carry the result and the cause.

The checks are cheap (one pass over an array) and are made where data enters a public function,
never inside a Newton or line-search loop.
"""

from __future__ import annotations

import numbers

import numpy as np

__all__ = ["FaceKitError", "InputError", "UnknownNameError", "ModelFormatError", "InvertedElementError",
           "NotConvergedError", "FaceEvaluationError", "as_array", "as_positive"]


class FaceKitError(Exception):
    """Base class of every error the library raises on purpose."""


class InputError(FaceKitError, ValueError):
    """An argument is wrong: its message names the argument, what was expected and what was found."""


class UnknownNameError(InputError, KeyError):
    """A name (muscle, blendshape, term, landmark, ...) that is not among the known ones."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0]) if self.args else ""


class ModelFormatError(InputError):
    """A model file that cannot be read, or whose arrays are missing or inconsistent."""


class InvertedElementError(InputError):
    """Elements with ``J = det F <= 0`` where a caller needs them upright (a rest mesh's quality,
    a formula that needs ``J > 0``); ``elements`` holds their indices, ``J`` their determinants
    (or signed volumes).  The energy itself is defined for inverted elements."""

    def __init__(self, elements, J):
        self.elements, self.J = np.asarray(elements), np.asarray(J)
        super().__init__(f"{self.elements.size} inverted element(s) (det F <= 0), first "
                         f"{self.elements[:5].tolist()} with det F = {self.J[:5].tolist()}")


class NotConvergedError(FaceKitError, RuntimeError):
    """A quasistatic solve did not converge; ``result`` holds its history."""

    def __init__(self, result):
        self.result = result
        super().__init__(f"quasistatic solve did not converge: {result.message} after {result.iterations} "
                         f"iterations, max |f_U| = {result.residual:.3e} (tol {result.tol:.1e})")


class FaceEvaluationError(FaceKitError, RuntimeError):
    """The face model could not be evaluated at these controls: the simulation did not converge,
    even along its continuation path.  ``.cause`` is the first failure (where the walk broke down),
    the message says where and why.  Optimisers treat it as a rejected step."""

    def __init__(self, message: str, cause=None):
        self.cause = cause
        super().__init__(message)


def _describe(value) -> str:
    a = np.asarray(value) if not isinstance(value, (str, bytes)) else None
    if a is None:
        return f"the string {value!r}"
    if a.ndim == 0:
        return repr(value)
    return f"an array of shape {a.shape} and dtype {a.dtype}"


def as_array(name: str, value, shape=None, finite: bool = True, dtype=float) -> np.ndarray:
    """``value`` as a float (or ``dtype``) array, checked.

    ``shape`` is a tuple of ints and ``None`` (any length) or None for any shape; ``finite``
    refuses NaN and inf.  Raises :class:`InputError` naming ``name``.
    """
    try:
        a = np.asarray(value)
    except Exception as err:  # noqa: BLE001 - ragged lists and the like
        raise InputError(f"{name}: expected a numeric array, got {type(value).__name__} ({err})") from None
    if dtype is float:
        if a.dtype.kind not in "biuf":
            raise InputError(f"{name}: expected real numbers, got {_describe(value)}")
        a = a.astype(float, copy=False)
    elif np.issubdtype(np.dtype(dtype), np.integer):
        if a.size and a.dtype.kind not in "iub":
            raise InputError(f"{name}: expected integers, got {_describe(value)}")
        a = a.astype(dtype, copy=False)
    if shape is not None:
        ok = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
        if not ok:
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")
            raise InputError(f"{name}: expected shape {want}, got {a.shape}")
    if finite and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        bad = int(np.size(a) - np.count_nonzero(np.isfinite(a)))
        raise InputError(f"{name}: expected finite values, got {bad} NaN or inf")
    return a


def as_positive(name: str, value, allow_zero: bool = False) -> float:
    """A finite real number ``> 0`` (or ``>= 0``), else :class:`InputError`."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise InputError(f"{name}: expected a real number, got {_describe(value)}")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"{name}: expected a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v
