"""Activation-length curves a_m(L): how contracted a muscle's centre line is (Sec. 5, 7).

The paper drives each muscle's active force by an activation read off its centre-line curve:
as the blendshape rig shortens the curve ``C_m(b, j)`` below its rest length, the muscle must
be contracting, so ``a_m = a_m(L(C_m(b, j)))``, independent of the simulated flesh ``X``.

With the rest length ``L0`` and the length ``L1 < L0`` at which the muscle is fully active, the
normalised shortening is ``s = (L0 - L) / (L0 - L1)``, and

* piecewise linear: ``a = clamp(s, 0, 1)``; kinks at ``L = L0`` and ``L = L1``; the slope is
  ``-1 / (L0 - L1)`` strictly between them and 0 outside (at a kink, the outer side's 0);
* C1-smooth: ``a = 3 s^2 - 2 s^3`` on [0, 1], clamped outside; slope ``-6 s (1 - s) / (L0 - L1)``,
  continuous everywhere.

Both are in [0, 1], 0 at rest and beyond (a stretched muscle is not activated), 1 when the
curve has shortened to ``L1``.  The per-muscle parameters ``L0`` and ``L1`` live in the model file
(``muscle_rest_length``, ``muscle_full_length``).

What the activations mean: ``a`` reads the *fraction* of the full shortening a curve has made,
so two muscles that pull the same point by the same distance read differently when their rest
lengths differ.  In the smile (``AU12_L = AU12_R = 1``, ``AU6 = 0.5``) on the small face, the lip
corner moves up and back; zygomaticus major (rest length 4.48 cm) shortens by 0.52 cm and
risorius (2.28 cm) by 0.31 cm; with ``L1 = 0.75 L0`` for both (the builder's default
``contraction``), that is 47% and 54% of their full shortening, so ``a`` = 0.45 and 0.56 (the
smooth curve): risorius reads more active although zygomaticus moves the corner further.  That is
what the curves and the shapes imply, not an error; an animator's reading (zygomaticus first in a
smile) needs per-muscle ``L1`` fitted to each muscle's largest shortening over the rig's shapes,
as the paper's per-muscle activation curves do.

Shapes: every function takes ``L``, ``L0``, ``L1`` of shape ``(M,)`` (or broadcastable).
"""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["KINDS", "activation", "activation_slope"]

KINDS = ("linear", "smooth")


def _shortening(L, L0, L1):
    L, L0, L1 = (np.asarray(a, dtype=float) for a in (L, L0, L1))
    if np.any(L1 >= L0):
        raise InputError("activation curves need full-activation length L1 < rest length L0")
    span = L0 - L1
    return (L0 - L) / span, span


def activation(L, L0, L1, kind: str = "smooth") -> np.ndarray:
    """Activation ``a(L)`` in [0, 1].

    Parameters
    ----------
    L : ndarray, shape (M,)
        Current curve lengths.
    L0, L1 : ndarray, shape (M,)
        Rest length and the length at full activation (``L1 < L0``).
    kind : {"linear", "smooth"}

    Returns
    -------
    a : ndarray, shape (M,)
    """
    s, _ = _shortening(L, L0, L1)
    s = np.clip(s, 0.0, 1.0)
    if kind == "linear":
        return s
    if kind == "smooth":
        return s * s * (3.0 - 2.0 * s)
    raise InputError(f"unknown activation curve kind {kind!r}; choose one of {KINDS}")


def activation_slope(L, L0, L1, kind: str = "smooth") -> np.ndarray:
    """``da/dL``, shape (M,): non-positive (shortening raises the activation)."""
    s, span = _shortening(L, L0, L1)
    inside = (s > 0.0) & (s < 1.0)
    if kind == "linear":
        return np.where(inside, -1.0 / span, 0.0)
    if kind == "smooth":
        return np.where(inside, -6.0 * s * (1.0 - s) / span, 0.0)
    raise InputError(f"unknown activation curve kind {kind!r}; choose one of {KINDS}")
