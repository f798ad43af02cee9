"""One interface for the two face models the paper compares (Sec. 3, 6, 7).

Both map the same controls ``w = (b, j)`` (K blendshape weights, then the 6 jaw parameters) to
surface vertex positions ``x(w)`` of shape ``(V, 3)``, with the Jacobian ``dx/dw`` of shape
``(3V, K + 6)`` (rows ``3 v + axis``):

* :class:`BlendshapeFace`: the hybrid blendshape rig itself, Eq. 1-2;
* :class:`MuscleFace`: the simulation, ``x = E X(w)`` with ``X(w)`` the quasistatic flesh
  (Eq. 6) and ``E = [I 0]`` the skin embedding; its Jacobian is ``E dX/dw`` from
  :class:`reference.sensitivities.Sensitivity`, the embedding applied to the right-hand sides'
  solution rows (Sec. 7: "pre-multiplied").  It warm-starts each solve from the last one and
  reuses the last factorisation for the Jacobian.  It also exposes the activations ``a(w)``,
  which the paper reads as the semantic output, and their Jacobian.

And the rigid head motion the fits solve for, ``x_R = R(theta) x + t`` with Euler angles
``theta`` (``R = Rz(theta_2) Ry(theta_1) Rx(theta_0)``, radians) and translation ``t``
(:func:`rigid_transform`, :func:`rigid_jacobian`).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .errors import FaceEvaluationError, InputError
from .rig import Rig
from .sensitivities import Sensitivity

log = logging.getLogger(__name__)  # one line per simulated evaluation (reference.log_progress() shows them)

__all__ = ["FaceEvaluationError", "BlendshapeFace", "MuscleFace", "euler_rotation", "euler_rotation_derivative",
           "rigid_transform", "rigid_jacobian"]


class BlendshapeFace:
    """The blendshape rig as a face model (Eq. 1-2).

    Parameters
    ----------
    rig : reference.rig.Rig
    """

    def __init__(self, rig: Rig):
        self.rig = rig

    @property
    def n_controls(self) -> int:
        return self.rig.n_controls

    @property
    def names(self) -> list[str]:
        return list(self.rig.names) + ["jaw_rx", "jaw_ry", "jaw_rz", "jaw_tx", "jaw_ty", "jaw_tz"]

    def split(self, w):
        w = np.asarray(w, dtype=float)
        if w.shape != (self.n_controls,):
            raise InputError(f"controls w must have shape ({self.n_controls},), got {w.shape}")
        K = self.rig.n_shapes
        return w[:K], w[K:]

    def evaluate(self, w) -> np.ndarray:
        """Surface positions, shape (V, 3)."""
        return self.rig.evaluate(*self.split(w))

    def jacobian(self, w) -> np.ndarray:
        """``dx/dw``, shape (3V, K + 6)."""
        return self.rig.jacobian(*self.split(w))

    def vjp(self, w, v) -> np.ndarray:
        """``(dx/dw)^T v`` for ``v (3V,)``: the gradient of a scalar of the surface, shape (K + 6,)."""
        return self.jacobian(w).T @ np.asarray(v, dtype=float).reshape(-1)


class MuscleFace(BlendshapeFace):
    """The simulated face (Eq. 6) as a face model, with its derivatives (Sec. 7).

    Parameters
    ----------
    simulation : reference.quasistatics.MuscleSimulation
    solve_options : dict, optional
        Passed to every solve (``tol``, ``max_iter``, ...).  The defaults: ``tol=1e-9``, a kept
        factorisation (for the Jacobian and the next start's tangent) and ``psd="adaptive"``
        (from a start next to the answer, 3-4 Newton steps instead of 6-9 on the small face:
        ``benchmarks/bench_resolve.py``).
    """

    def __init__(self, simulation, **solve_options):
        super().__init__(simulation.rig)
        self.sim = simulation
        self.options = {"tol": 1e-9, "keep_factorisation": True, "psd": "adaptive", **solve_options}
        self._w = None
        self._result = None
        self._sens = None

    def _solve(self, w):
        w = np.asarray(w, dtype=float)
        if self._w is not None and np.array_equal(w, self._w):
            return self._result
        b, j = self.split(w)
        # from the last converged state, carried by its tangent (the continuation predictor:
        # X + (dX/dp) dp, one solve with the kept factorisation) or by the rig; the simulation
        # walks there by continuation if needed
        starts = []
        last = self.sim.last
        if last is not None and last.factorisation is not None and last.controls is not None \
                and last.extra_activation is None:
            # the derivatives at the last state: those the Jacobian there already built, if any
            sens = self._sens if (self._sens is not None and self._result is last) else \
                Sensitivity(self.sim, last, *last.controls)
            dp = np.concatenate([b - last.controls[0], j - last.controls[1]])
            starts.append(last.X + sens.jvp(dp).reshape(-1, 3))
            # the last state's derivatives and factors have done their work (the predictor): freed
            # before the new solve builds its own (at 1.47M tets they are 4-5 GB: the fit's peak was
            # the solve's plus these).  Derivatives asked for there again are built afresh.
            del sens
            self._sens = None
            last.release()
        t0 = time.perf_counter()
        result = self.sim.solve(b, j, warm="last", raise_on_failure=False, starts=starts, **self.options)
        log.info(f"    simulated face: {result.message} in {result.iterations} Newton steps, "
                 f"{time.perf_counter() - t0:.1f} s")
        if not result.converged:
            raise FaceEvaluationError(f"the simulation did not converge at w = {np.round(w, 3).tolist()}: "
                                      f"{result.message}, residual {result.residual:.1e} after "
                                      f"{result.iterations} iterations", cause=result)
        self._result = result
        self._w, self._sens = w.copy(), None
        return self._result

    def release(self) -> None:
        """Free what the face keeps for its last controls: the solve's factorisation and the
        derivatives made with it (the face is their one owner while it holds them).  The next
        evaluation solves again, from the last state (no Newton step at the same controls)."""
        if self._result is not None:
            self._result.release()
        self._w = self._result = self._sens = None

    def state(self, w) -> np.ndarray:
        """Flesh positions ``X(w)``, shape (N, 3)."""
        return self._solve(w).X

    def evaluate(self, w) -> np.ndarray:
        """Surface positions ``E X(w)``, shape (V, 3)."""
        return self.state(w)[:self.sim.anatomy.n_skin]

    def sensitivity(self, w) -> Sensitivity:
        """The derivatives at ``w`` (one factorisation, kept until ``w`` changes)."""
        result = self._solve(w)
        if self._sens is None:
            self._sens = Sensitivity(self.sim, result, *self.split(w))
        return self._sens

    def jacobian(self, w) -> np.ndarray:
        """``E dX/dw``, shape (3V, K + 6)."""
        # a copy of the skin's rows, not a view that would keep the whole flesh's dX/dp alive
        return self.sensitivity(w).dX_dp()[: 3 * self.sim.anatomy.n_skin].copy()

    def vjp(self, w, v) -> np.ndarray:
        """``(E dX/dw)^T v`` by one adjoint solve with the kept factorisation (Sec. 7), shape (K + 6,)."""
        dphi_dX = np.zeros(3 * self.sim.problem.N)
        dphi_dX[: 3 * self.sim.anatomy.n_skin] = np.asarray(v, dtype=float).reshape(-1)
        return self.sensitivity(w).adjoint(dphi_dX)

    def activations(self, w) -> np.ndarray:
        """``a(w) = a(L(C(b, j)))``, shape (M,)."""
        return self.sim.muscles.activations(*self.split(w), self.sim.activation_kind)

    def activations_jacobian(self, w) -> np.ndarray:
        """``da/dw``, shape (M, K + 6)."""
        return self.sim.muscles.activations_jacobian(*self.split(w), self.sim.activation_kind)


# ----------------------------------------------------------------------------- rigid motion
def _axis_rotations(theta):
    c, s = np.cos(theta), np.sin(theta)
    Rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
    Ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
    Rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
    dRx = np.array([[0, 0, 0], [0, -s[0], -c[0]], [0, c[0], -s[0]]])
    dRy = np.array([[-s[1], 0, c[1]], [0, 0, 0], [-c[1], 0, -s[1]]])
    dRz = np.array([[-s[2], -c[2], 0], [c[2], -s[2], 0], [0, 0, 0]])
    return (Rx, Ry, Rz), (dRx, dRy, dRz)


def euler_rotation(theta) -> np.ndarray:
    """``R = Rz(theta_2) Ry(theta_1) Rx(theta_0)``, shape (3, 3)."""
    (Rx, Ry, Rz), _ = _axis_rotations(np.asarray(theta, dtype=float))
    return Rz @ Ry @ Rx


def euler_rotation_derivative(theta) -> np.ndarray:
    """``dR/dtheta_i``, shape (3, 3, 3)."""
    (Rx, Ry, Rz), (dRx, dRy, dRz) = _axis_rotations(np.asarray(theta, dtype=float))
    return np.stack([Rz @ Ry @ dRx, Rz @ dRy @ Rx, dRz @ Ry @ Rx])


def rigid_transform(x, theta, t) -> np.ndarray:
    """``x_R = R(theta) x + t`` row-wise, shape (V, 3)."""
    return np.asarray(x, dtype=float) @ euler_rotation(theta).T + np.asarray(t, dtype=float)


def rigid_jacobian(x, theta) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`rigid_transform`.

    Returns
    -------
    d_params : ndarray, shape (3V, 6)
        ``dx_R / d(theta, t)``.
    R : ndarray, shape (3, 3)
        ``dx_R,v / dx_v = R`` for every vertex (so ``dx_R/dw = (I_V (x) R) dx/dw``).
    """
    x = np.asarray(x, dtype=float)
    dR = euler_rotation_derivative(theta)
    d_theta = np.einsum("kab,vb->vak", dR, x)  # (V, 3, 3)
    d_t = np.broadcast_to(np.eye(3), (len(x), 3, 3))
    return np.concatenate([d_theta, d_t], axis=2).reshape(-1, 6), euler_rotation(theta)
