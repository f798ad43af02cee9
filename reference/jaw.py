"""The jaw of a rig that has none: a 6-DOF joint estimated from the rig's jaw blendshapes.

Many production rigs (ARKit-style ones such as the ICT face) move the jaw only through
blendshapes (``jawOpen``, ``jawLeft``, ``jawRight``, ``jawForward``).  The paper's hybrid rig
(Eq. 1-2) wants a jaw *joint* ``T(j)`` with per-vertex skinning weights and blendshapes on top,

    x(b, j) = T(j) (n + B b),   T(j) y = y + w_v (R (y - p) + p + t - y),

because the simulation's mandible is a rigid bone that moves with ``j``.  :func:`estimate_jaw`
turns the jaw shapes into that form:

1. **the rigid part**: the vertices that move most in ``jawOpen`` (the chin) seed a rigid fit
   (Kabsch); the vertices whose motion the fit explains to 10% are the mandible's rigid set, and
   the fit is repeated on them until the set settles (while fewer than ten are explained, the
   better-explained half of the set is kept instead).  Every jaw shape ``k`` then gets its rigid motion
   ``y -> R_k y + c_k`` fitted on that set;
2. **the pivot** ``p``: ``jawOpen`` is a rotation about it, ``c = (I - R) p``; least squares,
   with the component along the rotation axis (which that equation cannot see) taken from the
   rigid set's centroid (so the pivot lies on the face's mid-plane for a symmetric face);
3. **the poses** ``j_k = (omega_k, t_k)``: ``omega_k`` the axis-angle vector of ``R_k`` and
   ``t_k = c_k - (I - R_k) p``;
4. **the skinning weights**: each vertex's displacements over the jaw shapes, fitted by a
   multiple ``w_v`` of the rigid motion ``u_vk = R_k n_v + c_k - n_v`` (least squares over ``k``,
   clipped to [0, 1]);
5. **the residual blendshapes**: ``r_k`` such that ``x(e_k, j_k) = n + d_k`` exactly: per
   vertex ``T(j_k)`` is the affine map ``y -> A_v y + w_v c_k`` with ``A_v = (1 - w_v) I + w_v R_k``,
   so ``r_k = A_v^-1 (n + d_k - w_v c_k) - n``.

So the shape ``k`` of the original rig is the pose ``(b = e_k, j = j_k)`` of the hybrid one, to
round-off; how much of it the joint carries is :attr:`JawEstimate.explained`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import InputError, as_array
from .rig import jaw_transform

__all__ = ["JAW_SHAPES", "JawEstimate", "rigid_fit", "estimate_jaw"]

JAW_SHAPES = ("jawOpen", "jawLeft", "jawRight", "jawForward")


def rigid_fit(P: np.ndarray, Q: np.ndarray, weights: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The rotation ``R`` and translation ``c`` minimising ``sum_i w_i |R P_i + c - Q_i|^2``
    (weighted Kabsch: the SVD of the weighted cross-covariance, with the reflection removed).

    Parameters
    ----------
    P, Q : ndarray, shape (n, 3)
    weights : ndarray, shape (n,), optional

    Returns
    -------
    R : ndarray, shape (3, 3), a rotation
    c : ndarray, shape (3,)
    """
    P, Q = np.asarray(P, float), np.asarray(Q, float)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    p0, q0 = w @ P, w @ Q
    H = ((P - p0) * w[:, None]).T @ (Q - q0)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, q0 - R @ p0


@dataclass
class JawEstimate:
    """What :func:`estimate_jaw` found.

    Attributes
    ----------
    pivot : ndarray, shape (3,)
    weights : ndarray, shape (V,)
        Jaw skinning weight per vertex, in [0, 1].
    poses : dict of str -> ndarray (6,)
        The jaw parameters ``j_k`` of each jaw shape.
    residuals : dict of str -> ndarray (V, 3)
        The residual blendshapes ``r_k`` that go with them.
    rigid_set : ndarray of int
        The vertices found to move rigidly with the mandible.
    explained : dict of str -> float
        ``1 - |r_k| / |d_k|`` (Frobenius norms): the share of the shape that the joint carries.
    """

    pivot: np.ndarray
    weights: np.ndarray
    poses: dict
    residuals: dict
    rigid_set: np.ndarray
    explained: dict

    def __str__(self) -> str:
        rows = [f"jaw pivot {np.round(self.pivot, 3).tolist()} cm, rigid set {self.rigid_set.size} vertices, "
                f"{(self.weights > 0.5).sum()} vertices with weight > 0.5"]
        for name, j in self.poses.items():
            rows.append(f"  {name:10s}: rotation {np.degrees(np.linalg.norm(j[:3])):5.2f} deg, "
                        f"translation {np.linalg.norm(j[3:]):.3f} cm, joint carries "
                        f"{100 * self.explained[name]:.0f}% of the shape")
        return "\n".join(rows)


def estimate_jaw(neutral: np.ndarray, deltas: np.ndarray, names, jaw_shapes=JAW_SHAPES,
                 rigid_tol: float = 0.1) -> JawEstimate:
    """Estimate a jaw joint, skinning weights and residual shapes from a rig's jaw shapes.

    Parameters
    ----------
    neutral : ndarray, shape (V, 3)
    deltas : ndarray, shape (K, V, 3)
    names : sequence of str, length K
    jaw_shapes : sequence of str
        The jaw shapes present in ``names``; the first is the opening (a rotation about the pivot).
    rigid_tol : float
        A vertex is in the rigid set when the rigid fit explains its ``jawOpen`` motion to this
        fraction.

    Raises
    ------
    InputError
        When ``neutral``, ``deltas`` and ``names`` disagree in shape (one ``(V, 3)`` delta per
        name), a position is not finite (the message names the blendshape), a jaw shape is missing or
        the opening does not move anything.
    """
    n = as_array("estimate_jaw: neutral", neutral, (None, 3))
    if isinstance(names, (str, bytes)):
        raise InputError(f"estimate_jaw: names: expected a sequence of shape names, got the string {names!r}")
    names = [str(s) for s in names]
    deltas = as_array("estimate_jaw: deltas", deltas, finite=False)
    if deltas.shape != (len(names), len(n), 3):
        raise InputError(f"estimate_jaw: deltas has shape {deltas.shape}, expected (K, V, 3) = "
                         f"({len(names)}, {len(n)}, 3): one (V, 3) delta per entry of names (K = {len(names)}) "
                         f"over the vertices of neutral (V = {len(n)})")
    bad = ~np.isfinite(deltas).all(axis=(1, 2))
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        count = int(np.sum(~np.isfinite(deltas[k])))
        raise InputError(f"estimate_jaw: deltas: blendshape {names[k]!r} (index {k}) has {count} NaN or inf values"
                         + (f"; {int(bad.sum()) - 1} other shape(s) too" if bad.sum() > 1 else ""))
    missing = [s for s in jaw_shapes if s not in names]
    if missing:
        raise InputError(f"estimate_jaw: the rig has no shape(s) {missing}; it has {', '.join(names)}")
    D = {s: np.asarray(deltas[names.index(s)], float) for s in jaw_shapes}
    d_open = D[jaw_shapes[0]]
    mag = np.linalg.norm(d_open, axis=1)
    if mag.max() <= 0:
        raise InputError(f"estimate_jaw: {jaw_shapes[0]!r} moves no vertex")
    rigid = np.flatnonzero(mag > 0.5 * mag.max())  # seed: the chin
    for _ in range(30):
        R, c = rigid_fit(n[rigid], n[rigid] + d_open[rigid])
        u = n @ R.T + c - n  # the rigid motion of every vertex
        umag = np.linalg.norm(u, axis=1)
        rel = np.linalg.norm(d_open - u, axis=1) / np.maximum(umag, 1e-300)
        new = np.flatnonzero((rel <= rigid_tol) & (umag > 0.3 * umag.max()))
        if new.size < 10:  # too few explained yet (the fit is still biased): keep the better half
            new = rigid[rel[rigid] <= np.median(rel[rigid])]
        if new.size < 10 or np.array_equal(new, rigid):
            break
        rigid = new
    motions = {s: rigid_fit(n[rigid], n[rigid] + D[s][rigid]) for s in jaw_shapes}
    # the pivot: (I - R) p = c for the opening, least squares; the axis direction from the centroid
    R, c = motions[jaw_shapes[0]]
    p_ref = n[rigid].mean(axis=0)
    p = p_ref + np.linalg.lstsq(np.eye(3) - R, c - (np.eye(3) - R) @ p_ref, rcond=1e-3)[0]
    poses = {}
    for s, (Rk, ck) in motions.items():
        poses[s] = np.concatenate([Rotation.from_matrix(Rk).as_rotvec(), ck - (p - Rk @ p)])
    # skinning weights: the multiple of the rigid motion that fits each vertex over all shapes
    num, den = np.zeros(len(n)), np.zeros(len(n))
    for s in jaw_shapes:
        Rk, tk = jaw_transform(poses[s], p)
        u = n @ Rk.T + tk - n
        num += np.einsum("vd,vd->v", D[s], u)
        den += np.einsum("vd,vd->v", u, u)
    weights = np.clip(num / np.maximum(den, 1e-12 * den.max()), 0.0, 1.0)
    residuals, explained = {}, {}
    for s in jaw_shapes:
        Rk, tk = jaw_transform(poses[s], p)
        A = (1.0 - weights)[:, None, None] * np.eye(3) + weights[:, None, None] * Rk  # (V, 3, 3)
        y = np.linalg.solve(A, (n + D[s] - weights[:, None] * tk)[..., None])[..., 0]
        residuals[s] = y - n
        explained[s] = 1.0 - np.linalg.norm(residuals[s]) / np.linalg.norm(D[s])
    return JawEstimate(p, weights, poses, residuals, rigid, explained)
