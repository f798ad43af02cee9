"""The hybrid blendshape rig of Eq. 1-2: blendshapes plus a 6-DOF jaw joint.

The paper (Bao et al. 2019, Sec. 3) writes the face surface as

    x(b, j) = T(j) (n + B b),                                            (Eq. 1-2)

where ``n`` is the neutral mesh, ``B`` the blendshape deltas, ``b`` the blendshape weights and
``T(j)`` the linear-blend-skinning transform of a jaw joint with six degrees of freedom ``j``.
Every vertex ``v`` carries a jaw skinning weight ``w_v`` in [0, 1]; the cranium does not move, so
with ``y = n + B b`` the skinned position is the blend of the identity and the jaw's rigid motion:

    x_v = (1 - w_v) y_v + w_v (R (y_v - p) + p + t).

Notation and conventions
------------------------
``V`` vertices, ``K`` blendshapes.

* ``n``: neutral, shape ``(V, 3)``.  ``B``: blendshape deltas, shape ``(K, V, 3)``, so that
  ``n + B b = n + einsum('k,kvd->vd', b, B)``.
* ``j = (omega_x, omega_y, omega_z, t_x, t_y, t_z)``: ``omega`` is an axis-angle vector
  (exponential map, ``R = exp([omega]_x)``, the rotation by angle ``|omega|`` radians about the
  axis ``omega / |omega|``) about the pivot ``p``; ``t`` is a translation applied after the
  rotation.  The map is exact (no singularity) at ``omega = 0``, where ``dR/domega_i = [e_i]_x``.
  For the default face, ``omega_x > 0`` opens the mouth.
* Flattened positions are row-major, ``x.reshape(-1)``: vertex ``v``, axis ``d`` is entry
  ``3 v + d``.  So the Jacobian ``dx/d(b, j)`` has shape ``(3V, K + 6)``: the first ``K`` columns
  are the blendshape weights, the last six the jaw parameters in the order above.

References
----------
Bao, Cong, Grabli, Fedkiw. High-Quality Face Capture Using Anatomical Muscles. CVPR 2019.
Gallego, Yezzi. A compact formula for the derivative of a 3-D rotation in exponential
coordinates. J. Math. Imaging Vis. 51, 2015 (the derivative below is an equivalent form).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InputError, UnknownNameError, as_array
from .geometry import skew

__all__ = [
    "hat",
    "rotation_from_axis_angle",
    "rotation_derivative",
    "jaw_transform",
    "jaw_transform_derivative",
    "Rig",
]

N_JAW = 6  # three axis-angle rotation parameters, then three translations


# the cross-product matrix [omega]_x of the rotation formulas (written once, in reference.geometry)
hat = skew


def _rodrigues_coefficients(theta: float) -> tuple[float, float, float, float]:
    """Coefficients of Rodrigues' formula and of their derivatives, safe at theta = 0.

    With ``K = [omega]_x`` (not normalised) and ``theta = |omega|``,
    ``R = I + A K + Bc K^2`` where ``A = sin(theta)/theta`` and
    ``Bc = (1 - cos(theta))/theta^2``.  Their derivatives along ``omega`` are
    ``dA/domega_i = C omega_i`` and ``dBc/domega_i = D omega_i`` with
    ``C = (theta cos(theta) - sin(theta))/theta^3`` and
    ``D = (theta sin(theta) - 2 (1 - cos(theta)))/theta^4``.
    Below ``theta = 1e-3`` the Taylor series (three terms, error < 1e-19) replaces the
    quotients, which would otherwise lose all their digits to cancellation.
    """
    t2 = theta * theta
    if theta < 1e-3:
        A = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        Bc = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        C = -1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0
        D = -1.0 / 12.0 + t2 / 180.0 - t2 * t2 / 6720.0
    else:
        s, c = np.sin(theta), np.cos(theta)
        A = s / theta
        Bc = (1.0 - c) / t2
        C = (theta * c - s) / (t2 * theta)
        D = (theta * s - 2.0 * (1.0 - c)) / (t2 * t2)
    return A, Bc, C, D


def rotation_from_axis_angle(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix ``R = exp([omega]_x)`` by Rodrigues' formula.

    Parameters
    ----------
    omega : ndarray, shape (3,)
        Axis-angle vector (radians).

    Returns
    -------
    R : ndarray, shape (3, 3)
        Proper rotation (orthonormal, det 1).
    """
    omega = _as_vector(omega, 3, "omega")
    A, Bc, _, _ = _rodrigues_coefficients(float(np.linalg.norm(omega)))
    K = hat(omega)
    return np.eye(3) + A * K + Bc * (K @ K)


def rotation_derivative(omega: np.ndarray) -> np.ndarray:
    """Derivative of ``R = exp([omega]_x)`` with respect to ``omega``.

    Differentiating ``R = I + A K + Bc K^2`` term by term, with ``E_i = [e_i]_x``:

        dR/domega_i = C omega_i K + A E_i + D omega_i K^2 + Bc (E_i K + K E_i).

    Parameters
    ----------
    omega : ndarray, shape (3,)

    Returns
    -------
    dR : ndarray, shape (3, 3, 3)
        ``dR[i] = dR/domega_i``.
    """
    omega = _as_vector(omega, 3, "omega")
    A, Bc, C, D = _rodrigues_coefficients(float(np.linalg.norm(omega)))
    K = hat(omega)
    K2 = K @ K
    E = hat(np.eye(3))  # (3, 3, 3): E[i] = [e_i]_x
    EK = np.einsum("iab,bc->iac", E, K)  # (3, 3, 3)
    KE = np.einsum("ab,ibc->iac", K, E)  # (3, 3, 3)
    return (
        C * omega[:, None, None] * K
        + A * E
        + D * omega[:, None, None] * K2
        + Bc * (EK + KE)
    )


def jaw_transform(j: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The jaw's rigid motion ``T(j) y = R y + t_total`` about a pivot.

    ``T(j) y = R (y - p) + p + t`` with ``R = exp([omega]_x)``, ``omega = j[:3]``, ``t = j[3:]``;
    so ``t_total = p - R p + t``.

    Parameters
    ----------
    j : ndarray, shape (6,)
        Jaw parameters (axis-angle radians, then translation in model units).
    pivot : ndarray, shape (3,)
        Pivot ``p`` (the temporomandibular joint).

    Returns
    -------
    R : ndarray, shape (3, 3)
    t_total : ndarray, shape (3,)
    """
    j = _as_vector(j, N_JAW, "j")
    p = _as_vector(pivot, 3, "pivot")
    R = rotation_from_axis_angle(j[:3])
    return R, p - R @ p + j[3:]


def jaw_transform_derivative(j: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`jaw_transform` with respect to the six jaw parameters.

    Returns
    -------
    dR : ndarray, shape (6, 3, 3)
        ``dR[k] = dR/dj_k``; zero for the translations ``k = 3, 4, 5``.
    dt_total : ndarray, shape (6, 3)
        ``dt_total[k] = d t_total / dj_k = -dR[k] p`` for rotations, ``e_{k-3}`` for translations.
    """
    j = _as_vector(j, N_JAW, "j")
    p = _as_vector(pivot, 3, "pivot")
    dR = np.zeros((N_JAW, 3, 3))
    dR[:3] = rotation_derivative(j[:3])
    dt = np.zeros((N_JAW, 3))
    dt[:3] = -np.einsum("kab,b->ka", dR[:3], p)
    dt[3:] = np.eye(3)
    return dR, dt


@dataclass(frozen=True)
class Rig:
    """Hybrid blendshape rig ``x(b, j) = T(j)(n + B b)`` (Eq. 1-2).

    Parameters
    ----------
    neutral : ndarray, shape (V, 3)
        ``n``.
    deltas : ndarray, shape (K, V, 3)
        ``B``: blendshape ``k`` moves vertex ``v`` by ``deltas[k, v]`` at weight 1.
    jaw_pivot : ndarray, shape (3,)
        Pivot ``p`` of the jaw joint.
    jaw_weights : ndarray, shape (V,)
        Linear-blend-skinning weight of the jaw per vertex, in [0, 1] (0: cranium).
    names : tuple of str, length K, optional
        Blendshape names, for :meth:`weights`.
    """

    neutral: np.ndarray
    deltas: np.ndarray
    jaw_pivot: np.ndarray
    jaw_weights: np.ndarray
    names: tuple[str, ...] = ()

    def __post_init__(self):
        n = np.asarray(self.neutral, dtype=float)
        if n.ndim != 2 or n.shape[1] != 3:
            raise InputError(f"Rig: neutral must have shape (V, 3), got {n.shape}")
        V = n.shape[0]
        B = np.asarray(self.deltas, dtype=float)
        if B.ndim != 3 or B.shape[1:] != (V, 3):
            raise InputError(f"Rig: deltas must have shape (K, V, 3) = (K, {V}, 3), got {B.shape}")
        w = np.asarray(self.jaw_weights, dtype=float)
        if w.shape != (V,):
            raise InputError(f"Rig: jaw_weights must have shape (V,) = ({V},), got {w.shape}")
        if np.any(w < 0) or np.any(w > 1):
            raise InputError("Rig: jaw_weights must lie in [0, 1]")
        p = _as_vector(self.jaw_pivot, 3, "jaw_pivot")
        names = tuple(str(s) for s in self.names)
        if names and len(names) != B.shape[0]:
            raise InputError(f"Rig: {len(names)} names for {B.shape[0]} blendshapes")
        for a in (n, B, w, p):
            if not np.all(np.isfinite(a)):
                raise InputError("Rig: neutral, deltas, jaw_pivot and jaw_weights must be finite")
        object.__setattr__(self, "neutral", n)
        object.__setattr__(self, "deltas", B)
        object.__setattr__(self, "jaw_weights", w)
        object.__setattr__(self, "jaw_pivot", p)
        object.__setattr__(self, "names", names)

    @classmethod
    def from_model(cls, model) -> "Rig":
        """The rig of a loaded model file (:class:`reference.io.FaceModel`)."""
        return cls(model.neutral, model.blendshape_deltas, model.jaw_pivot, model.jaw_weights,
                   tuple(str(n) for n in model.blendshape_names))

    @property
    def n_vertices(self) -> int:
        return self.neutral.shape[0]

    @property
    def n_shapes(self) -> int:
        """``K``, the number of blendshapes."""
        return self.deltas.shape[0]

    @property
    def n_controls(self) -> int:
        """``K + 6``: blendshape weights then jaw parameters."""
        return self.n_shapes + N_JAW

    def weights(self, **named: float) -> np.ndarray:
        """A weight vector ``b`` (shape ``(K,)``) from blendshape names, others zero."""
        b = np.zeros(self.n_shapes)
        for name, value in named.items():
            if name not in self.names:
                raise UnknownNameError(f"unknown blendshape {name!r}; the rig has {', '.join(self.names)}")
            b[self.names.index(name)] = value
        return b

    def shape(self, b: np.ndarray) -> np.ndarray:
        """The unskinned blendshape mesh ``y = n + B b``, shape ``(V, 3)``."""
        b = _as_vector(b, self.n_shapes, "b")
        return self.neutral + np.einsum("k,kvd->vd", b, self.deltas)

    def evaluate(self, b: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Surface positions ``x(b, j)``, shape ``(V, 3)``.

        ``x_v = y_v + w_v (R y_v + t_total - y_v)`` with ``y = n + B b`` (Eq. 1-2).
        """
        y = self.shape(b)
        R, t_total = jaw_transform(j, self.jaw_pivot)
        jaw = y @ R.T + t_total  # (V, 3): T(j) applied rigidly to every vertex
        return y + self.jaw_weights[:, None] * (jaw - y)

    def jacobian(self, b: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Dense Jacobian ``dx/d(b, j)``, shape ``(3V, K + 6)``, rows ``3 v + axis``.

        Notes
        -----
        With ``S_v = (1 - w_v) I + w_v R`` the per-vertex blend of the two transforms,
        ``dx_v/db_k = S_v B_kv``.  For jaw parameter ``k``,
        ``dx_v/dj_k = w_v (dR/dj_k y_v + dt_total/dj_k)``, which is ``w_v e_{k-3}`` for a
        translation.
        """
        y = self.shape(b)
        R, _ = jaw_transform(j, self.jaw_pivot)
        dR, dt = jaw_transform_derivative(j, self.jaw_pivot)
        w = self.jaw_weights
        V, K = self.n_vertices, self.n_shapes
        # S_v B_kv = B_kv + w_v (R - I) B_kv
        RB = np.einsum("ab,kvb->vak", R - np.eye(3), self.deltas)  # (V, 3, K)
        J_b = np.transpose(self.deltas, (1, 2, 0)) + w[:, None, None] * RB  # (V, 3, K)
        J_j = w[:, None, None] * (np.einsum("kab,vb->vak", dR, y) + dt.T[None])  # (V, 3, 6)
        return np.concatenate([J_b, J_j], axis=2).reshape(3 * V, K + N_JAW)


# Jaw parameters beyond these are not a jaw pose but a bad input (a full turn, a metre)
JAW_LIMITS = np.array([np.pi, np.pi, np.pi, 100.0, 100.0, 100.0])


def _as_vector(a, n: int, name: str) -> np.ndarray:
    """``a`` as a finite real vector of length ``n``, or an InputError naming it."""
    v = as_array(name, a, (n,))
    if name == "j" and np.any(np.abs(v) > JAW_LIMITS):
        raise InputError(f"j: jaw rotations must lie within +-pi rad and translations within +-100 cm, got "
                         f"{v.tolist()}")
    return v
