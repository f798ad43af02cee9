"""Muscle blendshapes, centre-line curves and their lengths, as functions of the rig (Eq. 7-9).

The paper's key step: the muscle-track targets and the activations become functions of the
rig controls ``(b, j)``.  With ``dX_k`` the volume displacement of blendshape ``k``
(:mod:`reference.poisson`), each muscle ``m`` gets

    M_m(b, j) = T^M_m(j) (M_m^0 + sum_k M_m^k b_k)                                       (Eq. 7)
    C_m(b, j) = T^C_m(j) (C_m^0 + sum_k C_m^k b_k)                                       (Eq. 8)
    L_m(b, j) = sum_i |C_m,i - C_m,i-1|,   a_m = a_m(L_m)                                (Eq. 9)

where ``M_m^0`` are the rest positions of its vertices ``I_m``, ``M_m^k = dX_k`` at those vertices,
``C_m^0`` its embedded curve points and ``C_m^k`` the same barycentric interpolation of ``dX_k``.
``T^M_m`` and ``T^C_m`` skin the points with the jaw by the *volume* skinning weights (Sec. 8.1),
exactly as the surface rig skins the skin: so both are a :class:`reference.rig.Rig` over the
stacked points of all muscles, and share its Jacobian code.

Shapes: all muscles' vertices are stacked, ``(n, 3)``, muscle ``m`` being rows
``vertex_offsets[m]:vertex_offsets[m+1]``; likewise the curve points ``(p, 3)`` by
``curve_offsets`` (each set a :class:`MusclePoints`).  Jacobians are ``(3n, K + 6)``,
``(3p, K + 6)`` and ``(M, K + 6)``, with the columns of :class:`reference.rig.Rig` (K blendshape
weights, then 6 jaw parameters).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .activation import activation, activation_slope
from .errors import InputError, UnknownNameError, as_array
from .rig import Rig

__all__ = ["curve_lengths", "curve_lengths_jacobian", "MusclePoints", "MuscleModel"]


def _segments(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i - 1, i) of consecutive points within each curve, and each pair's curve."""
    offsets = np.asarray(offsets, dtype=np.int64)
    counts = np.diff(offsets)
    curve = np.repeat(np.arange(len(counts)), counts)
    i = np.arange(offsets[-1])
    keep = i > offsets[curve]  # not the first point of its curve
    return i[keep], curve[keep]


def curve_lengths(C: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``L_m = sum_i |C_i - C_{i-1}|`` for every curve.

    Parameters
    ----------
    C : ndarray, shape (p, 3)
        Stacked curve points.
    offsets : ndarray of int, shape (M + 1,)

    Returns
    -------
    L : ndarray, shape (M,)
    """
    i, curve = _segments(offsets)
    seg = np.linalg.norm(C[i] - C[i - 1], axis=1)
    return np.bincount(curve, weights=seg, minlength=len(offsets) - 1)


def curve_lengths_jacobian(C: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``dL/dC``, shape (M, 3p): segment ``i`` adds its unit vector ``u_i`` to point ``i`` and
    ``-u_i`` to point ``i - 1``.  Columns follow ``C.reshape(-1)`` (point ``q``, axis ``d`` at
    ``3 q + d``)."""
    i, curve = _segments(offsets)
    u = C[i] - C[i - 1]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    J = np.zeros((len(offsets) - 1, len(C), 3))
    np.add.at(J, (curve, i), u)
    np.add.at(J, (curve, i - 1), -u)
    return J.reshape(len(offsets) - 1, -1)


@dataclass(frozen=True, kw_only=True)
class MusclePoints:
    """The stacked points of all muscles that one skinned map moves: the muscle vertices of Eq. 7
    or the curve points of Eq. 8, checked once when made.

    Attributes
    ----------
    offsets : ndarray of int, shape (M + 1,)
        Muscle ``m`` is rows ``offsets[m]:offsets[m+1]``; from 0, never decreasing, to ``n``.
    rest : ndarray, shape (n, 3)
        ``M^0`` (or ``C^0``): the rest positions.
    basis : ndarray, shape (K, n, 3)
        ``M^k`` (or ``C^k``): each blendshape's volume displacement at the points.
    weights : ndarray, shape (n,)
        The jaw's volume skinning weights at the points (clipped to [0, 1] by :class:`MuscleModel`).
    """

    offsets: np.ndarray
    rest: np.ndarray
    basis: np.ndarray
    weights: np.ndarray

    def __post_init__(self):
        o = as_array("MusclePoints.offsets", self.offsets, shape=(None,), dtype=np.int64)
        rest = as_array("MusclePoints.rest", self.rest, shape=(None, 3))
        n = len(rest)
        if len(o) < 1 or o[0] != 0 or o[-1] != n or np.any(np.diff(o) < 0):
            raise InputError(f"MusclePoints.offsets: expected offsets from 0, never decreasing, to the {n} points, "
                             f"got {o.tolist()[:5]}{' ...' if len(o) > 5 else ''}")
        as_array("MusclePoints.basis", self.basis, shape=(None, n, 3))
        as_array("MusclePoints.weights", self.weights, shape=(n,))


class MuscleModel:
    """Eq. 7-9 for all muscles at once.

    Parameters
    ----------
    names : list of str, length M
    pivot : ndarray, shape (3,)
    vertices : MusclePoints
        ``M^0``, ``M^k`` and the volume jaw weights of the stacked muscle vertices ``(n,)``.
    curves : MusclePoints
        ``C^0``, ``C^k`` and the interpolated jaw weights of the stacked curve points ``(p,)``.
    rest_length, full_length : ndarrays, shape (M,)
        Activation-curve parameters ``L0``, ``L1`` (:mod:`reference.activation`).
    """

    def __init__(self, names, pivot, vertices: MusclePoints, curves: MusclePoints, rest_length, full_length):
        for name, points in (("vertices", vertices), ("curves", curves)):
            if not isinstance(points, MusclePoints):
                raise InputError(f"MuscleModel: {name}: expected a MusclePoints, got {type(points).__name__}")
        self.names = list(names)
        self.vertex_offsets = np.asarray(vertices.offsets, dtype=np.int64)
        self.curve_offsets = np.asarray(curves.offsets, dtype=np.int64)
        self.targets_rig = Rig(vertices.rest, vertices.basis, pivot, np.clip(vertices.weights, 0, 1))
        self.curves_rig = Rig(curves.rest, curves.basis, pivot, np.clip(curves.weights, 0, 1))
        self.rest_length = np.asarray(rest_length, dtype=float)
        self.full_length = np.asarray(full_length, dtype=float)

    @property
    def n_muscles(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        if name not in self.names:
            raise UnknownNameError(f"unknown muscle {name!r}; the model has {', '.join(self.names)}")
        return self.names.index(name)

    def targets(self, b, j) -> np.ndarray:
        """``M_m(b, j)`` of all muscles stacked (Eq. 7), shape (n, 3)."""
        return self.targets_rig.evaluate(b, j)

    def targets_jacobian(self, b, j) -> np.ndarray:
        """``dM/d(b, j)``, shape (3n, K + 6)."""
        return self.targets_rig.jacobian(b, j)

    def curves(self, b, j) -> np.ndarray:
        """``C_m(b, j)`` of all muscles stacked (Eq. 8), shape (p, 3)."""
        return self.curves_rig.evaluate(b, j)

    def curves_jacobian(self, b, j) -> np.ndarray:
        """``dC/d(b, j)``, shape (3p, K + 6)."""
        return self.curves_rig.jacobian(b, j)

    def lengths(self, b, j) -> np.ndarray:
        """``L_m(C_m(b, j))``, shape (M,)."""
        return curve_lengths(self.curves(b, j), self.curve_offsets)

    def lengths_jacobian(self, b, j) -> np.ndarray:
        """``dL/d(b, j) = dL/dC dC/d(b, j)``, shape (M, K + 6)."""
        C = self.curves(b, j)
        return curve_lengths_jacobian(C, self.curve_offsets) @ self.curves_jacobian(b, j)

    def activations(self, b, j, kind: str = "smooth") -> np.ndarray:
        """``a_m(L_m(C_m(b, j)))`` in [0, 1], shape (M,) (Eq. 9)."""
        return activation(self.lengths(b, j), self.rest_length, self.full_length, kind)

    def activations_jacobian(self, b, j, kind: str = "smooth") -> np.ndarray:
        """``da/d(b, j) = diag(da/dL) dL/d(b, j)``, shape (M, K + 6)."""
        slope = activation_slope(self.lengths(b, j), self.rest_length, self.full_length, kind)
        return slope[:, None] * self.lengths_jacobian(b, j)
