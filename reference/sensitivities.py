"""The simulated face as a differentiable function of the rig controls (Sec. 7).

At a converged quasistatic state the total force on the free vertices vanishes,
``f_U(X_U, X_C(p); a(p), M(p)) = 0``, for the controls ``p = (b, j)`` (K blendshape weights,
6 jaw parameters).  Differentiating,

    (df_T/dX_U) dX_U/dp = -(df_fvm/da)(da/dL)(dL/dC)(dC/dp) - (df_tracks/dM)(dM/dp)
                          - (df/dX_C)(dX_C/dp) - (df_teeth/dj)(dj/dp),

with ``df_T/dX_U = -H_UU`` (the exact Hessian of the total energy on the free degrees of
freedom, tracks and contact included: Sec. 7's quasistatic Jacobian), so

    dX_U/dp = H_UU^-1 g_p,    g_p = (df/da)(da/dp) + (df/dM)(dM/dp) - H_UC (dX_C/dp) + (df_teeth/dj)(dj/dp),

each term's ``df/dq`` of an input ``q = (a, M, j)`` coming from the term itself
(:meth:`reference.energy.EnergyTerm.force_derivatives`) and ``dq/dp`` from the simulation
(:meth:`reference.quasistatics.MuscleSimulation.input_jacobians`), so that a new term needs no
change here; one factorisation of ``H_UU`` and all ``K + 6`` right-hand sides in one block (:meth:`Sensitivity.dX_dp`).
For a scalar ``phi(X)`` the adjoint needs one solve instead, ``H_UU lambda = dphi/dX_U``, and
``dphi/dp = lambda^T g_p + dphi/dX_C dX_C/dp`` (:meth:`Sensitivity.adjoint`) (``H_UU`` is
symmetric).  The contact's barrier (:mod:`reference.contact`) is a function of the positions
alone, so its Hessian enters ``H_UU`` as the flesh's does, and its obstacles on the jaw add their
``df/dj``: nothing is held from the solve but the answer ``X``.

Shapes: ``dX/dp (3N, K + 6)``, rows ``3 v + axis``; controls ``p = (b, j)``.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError, as_array
from .geometry import vertex_dofs
from .linalg import SPDSolver
from .quasistatics import MuscleSimulation, QuasistaticResult

__all__ = ["Sensitivity"]


class Sensitivity:
    """Derivatives of a converged simulation with respect to ``p = (b, j)``.

    Parameters
    ----------
    sim : reference.quasistatics.MuscleSimulation
    result : QuasistaticResult
        A converged solve of ``sim`` at ``(b, j)`` (anything else is refused); when it kept its
        factorisation (``keep_factorisation=True``), that one is used.
    b, j : ndarray, shapes (K,), (6,)
    """

    def __init__(self, sim: MuscleSimulation, result: QuasistaticResult, b, j):
        result.require_converged()
        self.sim, self.result = sim, result
        self.b = as_array("b", b, (sim.rig.n_shapes,))
        self.j = as_array("j", j, (6,))
        if result.controls is not None and not (np.array_equal(result.controls[0], self.b)
                                                and np.array_equal(result.controls[1], self.j)):
            raise InputError("result: it was solved at other controls than (b, j); derivatives there would be "
                             "wrong: solve at (b, j) first")
        if result.extra_activation is not None:
            raise InputError("result: it was solved with extra_activation, which the derivatives do not include")
        if result.X.shape != (sim.problem.N, 3):
            raise InputError(f"result: its X has shape {result.X.shape}, the simulation has ({sim.problem.N}, 3)")
        prob = sim.problem
        self.inputs = sim.inputs(self.b, self.j)  # a value: the simulation is not changed
        X = result.X
        U = prob.free_dofs
        C = vertex_dofs(prob.constrained)
        if result.factorisation is not None:  # kept by the solve: no new factorisation
            H, self.solver = result.hessian, result.factorisation
        else:
            H = prob.hessian(X, self.inputs, psd=False)  # exact: derivatives need the true Jacobian
            self.solver = SPDSolver(H[U][:, U])
        self.H_UC = H[U][:, C]
        self.U, self.C = U, C
        self._g = None
        self._dq = None

    @property
    def n_controls(self) -> int:
        return self.sim.rig.n_controls

    def input_jacobians(self) -> dict:
        """``dq/dp`` of the solve's inputs (:meth:`reference.quasistatics.MuscleSimulation.input_jacobians`)."""
        if self._dq is None:
            self._dq = self.sim.input_jacobians(self.b, self.j)
        return self._dq

    def force_derivative(self) -> np.ndarray:
        """``g_p = df_U/dp`` at fixed ``X_U``, shape (3 n_U, K + 6) (see the module docstring):
        each term's ``df/dq`` (:meth:`reference.energy.EnergyTerm.force_derivatives`) chained
        with ``dq/dp``, and the bones' motion through ``-H_UC dX_C/dp``."""
        if self._g is not None:
            return self._g
        dq = self.input_jacobians()
        # summed in place: each term is a (3 n_U, K + 6) block, 0.96 GB at the paper's scale
        g = -np.asarray(self.H_UC @ dq["X_C"], dtype=float)
        for name, dfdq in self.sim.problem.force_derivatives(self.result.X, self.inputs).items():
            g += np.asarray(dfdq[self.U] @ dq[name])
        self._g = g
        return self._g

    def dXC_dp(self) -> np.ndarray:
        """``dX_C/dp``, shape (3 NX, K + 6): zero for the blendshapes, the bones' motion for j."""
        return self.input_jacobians()["X_C"]

    def dX_dp(self, block: int = 80) -> np.ndarray:
        """``dX/dp`` for all controls, shape (3N, K + 6): one factorisation, the right-hand sides
        solved ``block`` columns at a time (the solver's work arrays are a block's size: at the
        paper's scale, 152 columns of 787k unknowns, the whole block set the run's peak memory)."""
        out = np.zeros((3 * self.sim.problem.N, self.n_controls))
        g = self.force_derivative()
        n = g.shape[1]
        width = -(-n // -(-n // block))  # as few blocks as the limit allows, of about equal width
        for lo in range(0, n, width):
            out[self.U, lo:lo + width] = self.solver.solve(g[:, lo:lo + width])
        out[self.C] = self.dXC_dp()
        return out

    def dX_da(self) -> np.ndarray:
        """``dX/da`` at fixed controls, shape (3N, M): how the equilibrium moves when muscle ``m``'s
        activation alone changes, ``H_UU^-1 f_a,m`` (its active fibre forces, Eq. 5) on the free
        rows, zero on the constrained ones.  The paper's model has no such control (its
        activations are ``a(w)``); this is the building block of ``dX/dw``'s activation part
        (``dX/da da/dp``) and of the question "what could direct activations add to a fit"
        (``benchmarks/bench_reach.py``).  One block solve with this state's factorisation."""
        out = np.zeros((3 * self.sim.problem.N, self.sim.fvm.n_muscles))
        dfda = self.sim.fvm.active_forces(self.result.X)[self.U]
        out[self.U] = self.solver.solve(dfda)
        return out

    def jvp(self, dp: np.ndarray) -> np.ndarray:
        """``(dX/dp) dp``, shape (3N,), with one solve."""
        dp = as_array("dp", dp, (self.n_controls,))
        out = np.zeros(3 * self.sim.problem.N)
        out[self.U] = self.solver.solve(self.force_derivative() @ dp)
        out[self.C] = self.dXC_dp() @ dp
        return out

    def adjoint(self, dphi_dX: np.ndarray) -> np.ndarray:
        """``dphi/dp`` for a scalar ``phi(X)`` from its gradient ``dphi/dX`` (3N,), one solve."""
        dphi_dX = as_array("dphi_dX", np.asarray(dphi_dX).reshape(-1), (3 * self.sim.problem.N,))
        lam = self.solver.solve(dphi_dX[self.U])
        return lam @ self.force_derivative() + dphi_dX[self.C] @ self.dXC_dp()

    def adjoint_state(self, dphi_dX: np.ndarray) -> np.ndarray:
        """``lambda = H_UU^-1 dphi/dX_U`` (for the forward-adjoint dot-product test)."""
        return self.solver.solve(np.asarray(dphi_dX, dtype=float).reshape(-1)[self.U])
