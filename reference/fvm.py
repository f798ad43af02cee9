"""Finite-volume forces of the flesh and their sparse Jacobian (Eq. 3-4).

Teran et al. 2003: in a linear tet the deformation gradient is constant, ``F = D_s D_m^-1``
(``D_s``, ``D_m``: the current and rest edge matrices), and the force that the tet puts on its
vertex ``a`` is the first Piola-Kirchhoff traction on the vertex's share of the surrounding
faces, in terms of the rest area-weighted normals,

    f_a = P b_a,     b_a = A_a N_a / 3,                                          (Eq. 3)

where ``A_a`` and ``N_a`` are the rest area and outward unit normal of the face opposite ``a``.
(This equals ``-dE/dx_a`` of the energy ``E = sum_t vol_t Psi(F_t)``: the FVM and FEM views
agree on linear tets, which a test checks.)  The paper splits the force into the passive part
and the active part of each muscle, linear in its activation,

    f(X; a) = f_p(X) + sum_m a_m f_a,m(X),                                       (Eq. 4)

so ``df/da_m = f_a,m``.  The stiffness ``H = d^2 E / dX^2 = -df/dX`` has the element blocks
``H_ab = vol sum_jl dP_ijkl G_aj G_bl`` (``G_a = grad phi_a`` at rest), assembled into a CSR
matrix whose pattern is computed once: each Newton step only refills its ``data`` array.

A tet's isotropic term may carry a factor ``s_t`` (``stiffness``): ``E = sum_t vol_t (s_t Psi_iso(F_t)
+ Psi_fibre(F_t))``, so its stress and its ``dP/dF`` scale with it too; a skin layer stiffer than
the flesh under it is such a factor (:class:`reference.quasistatics.MuscleSimulation`
``skin_stiffness``).

Fibres: a tet may lie in several muscles; each (muscle, tet) pair adds its own fibre term with
that muscle's direction and activation.  Shapes: ``X (N, 3)``, forces ``(N, 3)``, ``H (3N, 3N)``
with rows ``3 v + axis``; activations ``a (M,)``.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from . import constitutive
from .energy import EnergyTerm, Inputs
from .errors import InputError
from .geometry import ElementBlockPattern, tet_gradients, vertex_dofs

__all__ = ["FVMMesh", "FleshTerm"]


class FVMMesh:
    """Elastic energy, FVM forces and stiffness of a tet mesh with muscle fibres.

    Parameters
    ----------
    X_rest : ndarray, shape (N, 3)
    tets : ndarray, shape (T, 4)
    fibre_tets, fibre_dirs, fibre_muscle : ndarrays, shapes (P,), (P, 3), (P,), optional
        The (muscle, tet) pairs: tet index, unit fibre direction, muscle index.
    n_muscles : int
    material : constitutive.Material
    stiffness : ndarray, shape (T,), optional
        A factor per tet (> 0) on the isotropic term (module docstring); default 1 everywhere.
    """

    def __init__(self, X_rest, tets, fibre_tets=None, fibre_dirs=None, fibre_muscle=None,
                 n_muscles: int = 0, material: constitutive.Material = constitutive.Material(), stiffness=None):
        self.X_rest = np.asarray(X_rest, dtype=float)
        self.tets = np.asarray(tets, dtype=np.int64)
        self.material = material
        if self.X_rest.ndim != 2 or self.X_rest.shape[1] != 3 or self.tets.ndim != 2 or self.tets.shape[1] != 4:
            raise InputError(f"X_rest and tets: expected shapes (N, 3) and (T, 4), got {self.X_rest.shape} and "
                             f"{self.tets.shape}")
        if self.tets.size and (self.tets.min() < 0 or self.tets.max() >= len(self.X_rest)):
            raise InputError(f"tets: expected vertex indices in [0, {len(self.X_rest)}), got "
                             f"[{self.tets.min()}, {self.tets.max()}]")
        self.G, self.vol = tet_gradients(self.X_rest, self.tets)  # (T, 4, 3), (T,)
        self.stiffness = None  # None: 1 everywhere (no product to take)
        if stiffness is not None:
            s = np.asarray(stiffness, dtype=float)
            if s.shape != (len(self.tets),) or not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise InputError(f"stiffness: expected one finite factor > 0 per tet ({len(self.tets)}), got "
                                 f"shape {s.shape}" + (f", range [{s.min():g}, {s.max():g}]" if s.size else ""))
            self.stiffness = s
        # the isotropic term's weight per tet: its volume times its factor
        self._iso_vol = self.vol if self.stiffness is None else self.vol * self.stiffness
        self.b = self._area_weighted_normals()  # (T, 4, 3)
        P = 0 if fibre_tets is None else len(fibre_tets)
        self.fibre_tets = np.zeros(0, np.int64) if fibre_tets is None else np.asarray(fibre_tets, np.int64)
        self.fibre_dirs = np.zeros((0, 3)) if fibre_dirs is None else np.asarray(fibre_dirs, float)
        self.fibre_muscle = np.zeros(0, np.int64) if fibre_muscle is None else np.asarray(fibre_muscle, np.int64)
        self.n_muscles = int(n_muscles)
        if P and (self.fibre_dirs.shape != (P, 3) or self.fibre_muscle.shape != (P,)):
            raise InputError("fibre_tets, fibre_dirs and fibre_muscle must have P, (P, 3) and P rows")
        self.N = len(self.X_rest)
        if P:
            constitutive.check_inputs(np.broadcast_to(np.eye(3), (P, 3, 3)), self.fibre_dirs)  # unit fibres
            if self.fibre_muscle.min() < 0 or self.fibre_muscle.max() >= self.n_muscles:
                raise InputError(f"fibre_muscle: expected muscle indices in [0, {self.n_muscles})")
        # sums the (muscle, tet) pairs' fibre terms into their tets: (T, P), once
        self._pairs_to_tets = sp.csr_matrix((np.ones(P), (self.fibre_tets, np.arange(P))), shape=(len(self.tets), P))
        self._corner_dofs = vertex_dofs(self.tets)  # (T 4 3,)
        self._pattern = None  # the stiffness's CSR pattern, built at the first hessian()

    @classmethod
    def from_anatomy(cls, anatomy, material: constitutive.Material = constitutive.Material(),
                     stiffness=None) -> "FVMMesh":
        d = anatomy.muscles
        return cls(anatomy.X, anatomy.tets, d.tets, d.fibres, d.tet_muscle, len(d.names), material, stiffness)

    # ------------------------------------------------------------ set-up
    def vertex_volumes(self) -> np.ndarray:
        """Each vertex's share of the rest volume (a quarter of each tet it is in), shape (N,)."""
        return np.bincount(self.tets.reshape(-1), weights=np.repeat(self.vol / 4.0, 4), minlength=self.N)

    def _area_weighted_normals(self) -> np.ndarray:
        """``b_a = A_a N_a / 3`` at rest: area times outward normal of the face opposite ``a``."""
        P = self.X_rest[self.tets]  # (T, 4, 3)
        opposite = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # outward windings
        b = np.empty_like(P)
        for a, (i, j, k) in enumerate(opposite):
            b[:, a] = 0.5 * np.cross(P[:, j] - P[:, i], P[:, k] - P[:, i]) / 3.0
        return b

    @property
    def pattern(self) -> ElementBlockPattern:
        """CSR structure of the stiffness and, per element entry in the order ``(t, i, k, a, b)``
        that :meth:`element_hessians` computes them in, its slot in ``data`` (from the tets'
        vertex pairs: :class:`reference.geometry.ElementBlockPattern`), built once at first use
        (a simulation sums its terms in a pattern of its own and never builds this one)."""
        if self._pattern is None:
            self._pattern = ElementBlockPattern(self.tets, self.N, 3)
        return self._pattern

    @property
    def nnz(self) -> int:
        return self.pattern.nnz

    # ------------------------------------------------------------ kinematics
    def deformation_gradients(self, X: np.ndarray) -> np.ndarray:
        """``F_t = sum_a x_a (x) G_a``, shape (T, 3, 3)."""
        X = np.asarray(X, dtype=float)
        if X.shape != (self.N, 3):
            raise InputError(f"X: expected shape ({self.N}, 3), got {X.shape}")
        return np.einsum("tai,taj->tij", X[self.tets], self.G)

    def _fibre_activation(self, a):
        if self.n_muscles == 0:
            return np.zeros(0)
        a = np.zeros(self.n_muscles) if a is None else np.asarray(a, dtype=float)
        if a.shape != (self.n_muscles,):
            raise InputError(f"activations must have shape ({self.n_muscles},), got {a.shape}")
        if not np.all(np.isfinite(a)) or a.min() < 0 or a.max() > 1:
            raise InputError(f"activations: expected values in [0, 1], got {a[~((a >= 0) & (a <= 1))][:3].tolist()} "
                             f"among the {self.n_muscles}")
        return a[self.fibre_muscle]

    # ------------------------------------------------------------ energy, forces, stiffness
    def energy(self, X, a=None) -> float:
        """``E = sum_t vol_t Psi(F_t)`` with every (muscle, tet) fibre term (kPa cm^3)."""
        F = self.deformation_gradients(X)
        iso = constitutive.term_energy(constitutive.ISOTROPIC, F, material=self.material, check=False)
        total = (self._iso_vol * iso).sum()
        if len(self.fibre_tets):
            Ff, d, af = F[self.fibre_tets], self.fibre_dirs, self._fibre_activation(a)
            fibre = constitutive.term_energy(constitutive.FIBRE, Ff, d, af, material=self.material, check=False)
            total += (self.vol[self.fibre_tets] * fibre).sum()
        return float(total)

    def element_stress(self, X, a=None) -> np.ndarray:
        """Per-tet first Piola-Kirchhoff stress ``P_t`` (all terms), shape (T, 3, 3)."""
        F = self.deformation_gradients(X)
        P = constitutive.term_first_piola(constitutive.ISOTROPIC, F, material=self.material, check=False)
        if self.stiffness is not None:
            P *= self.stiffness[:, None, None]
        if len(self.fibre_tets):
            Ff, d, af = F[self.fibre_tets], self.fibre_dirs, self._fibre_activation(a)
            Pf = constitutive.term_first_piola(constitutive.FIBRE, Ff, d, af, material=self.material,
                                               check=False)  # (P, 3, 3)
            P = P + (self._pairs_to_tets @ Pf.reshape(-1, 9)).reshape(-1, 3, 3)
        return P

    def _scatter_forces(self, P: np.ndarray) -> np.ndarray:
        f_elem = np.einsum("tij,taj->tai", P, self.b)  # (T, 4, 3): f_a = P b_a  (Eq. 3)
        return np.bincount(self._corner_dofs, weights=f_elem.reshape(-1), minlength=3 * self.N).reshape(self.N, 3)

    def forces(self, X, a=None) -> np.ndarray:
        """FVM nodal forces ``f = f_p + sum_m a_m f_a,m`` (Eq. 3-4), shape (N, 3)."""
        return self._scatter_forces(self.element_stress(X, a))

    def active_forces(self, X) -> np.ndarray:
        """``df/da``: column ``m`` is ``f_a,m`` flattened, shape (3N, M)."""
        F = self.deformation_gradients(X)
        out = np.zeros((3 * self.N, self.n_muscles))
        if not len(self.fibre_tets):
            return out
        Pf = constitutive.term_first_piola("fibre_active", F[self.fibre_tets], self.fibre_dirs,
                                 np.ones(len(self.fibre_tets)), material=self.material, check=False)
        f_pair = np.einsum("pij,paj->pai", Pf, self.b[self.fibre_tets])  # (P, 4, 3)
        dof = vertex_dofs(self.tets[self.fibre_tets]).reshape(len(Pf), 12)
        np.add.at(out, (dof, np.repeat(self.fibre_muscle[:, None], 12, axis=1)), f_pair.reshape(-1, 12))
        return out

    def element_stress_derivative(self, X, a=None, psd: bool = False) -> np.ndarray:
        """Per-tet ``dP/dF`` (all terms), shape (T, 3, 3, 3, 3).

        ``psd=True`` clamps negative eigenvalues, term by term in closed form: the isotropic part
        of each tet through its analytic eigen-system, each (muscle, tet) fibre term on its own
        (:func:`reference.constitutive.isotropic_stiffness_psd`, ``fibre_stiffness_psd``).  A sum
        of PSD parts is PSD; it is not the projection of the sum (``constitutive.project_psd``,
        a 9 x 9 eigendecomposition per tet, twice as slow here), which only the Newton steps far
        from the answer use anyway.
        """
        F = self.deformation_gradients(X)
        # the regrouped closed forms; tests hold them to term_first_piola_derivative (the oracle)
        stiffness = constitutive.isotropic_stiffness_psd if psd else constitutive.isotropic_stiffness
        dP = stiffness(F, self.material)
        if self.stiffness is not None:  # a positive factor keeps the projected part PSD
            dP *= self.stiffness[:, None, None, None, None]
        if len(self.fibre_tets):
            Ff, d, af = F[self.fibre_tets], self.fibre_dirs, self._fibre_activation(a)
            stiffness = constitutive.fibre_stiffness_psd if psd else constitutive.fibre_stiffness
            fibre = stiffness(Ff, d, af, material=self.material)  # (P, 3, 3, 3, 3)
            dP += (self._pairs_to_tets @ fibre.reshape(-1, 81)).reshape(dP.shape)
        return dP

    def element_hessians(self, X, a=None, psd: bool = False) -> np.ndarray:
        """Each tet's block of ``d^2 E / dX^2``, shape (T, 3, 3, 4, 4): entry ``[t, i, k, a, b] =
        vol sum_jl dP_ijkl G_aj G_bl``, the derivative of corner ``a``'s force component ``i``
        with respect to corner ``b``'s position component ``k`` (negated).  ``psd`` projects each
        tet's ``dP/dF`` first (:meth:`element_stress_derivative`)."""
        dP = self.element_stress_derivative(X, a, psd)
        T = len(dP)
        # computed as two batched products in the order (t, i, k, a, b)
        A = np.transpose(dP, (0, 1, 3, 2, 4)).reshape(T, 9, 3, 3)  # (T, ik, j, l)
        K = self.G[:, None] @ (A @ np.transpose(self.G, (0, 2, 1))[:, None])  # (T, ik, a, b)
        K *= self.vol[:, None, None, None]
        return K.reshape(T, 3, 3, 4, 4)

    def hessian(self, X, a=None, psd: bool = False) -> sp.csr_matrix:
        """``H = d^2 E / dX^2 = -df/dX``, shape (3N, 3N), on the fixed pattern.

        ``psd=True`` projects each tet's ``dP/dF`` to positive semi-definite first (for Newton
        steps); the default is the exact Hessian, the one derivatives need.
        """
        return self.pattern.matrix(self.element_hessians(X, a, psd))

    def force_jacobian(self, X, a=None) -> sp.csr_matrix:
        """``df/dX = -H`` (exact)."""
        return -self.hessian(X, a)


class FleshTerm(EnergyTerm):
    """The flesh's elastic and active energy (Eq. 3-4) as a term of Eq. 6
    (:class:`reference.energy.EnergyTerm`): it reads the activations ``q.a``, its stencil is the
    tets, and it reports the tets' smallest ``det F`` and how many are flattened (below the
    material's ``j_min``, in the energy's extension) or inverted."""

    def __init__(self, mesh: FVMMesh):
        if not isinstance(mesh, FVMMesh):
            raise InputError(f"FleshTerm: expected an FVMMesh, got {type(mesh).__name__}")
        self.mesh = mesh
        self.stencil = mesh.tets

    def energy(self, X, q: Inputs) -> float:
        return self.mesh.energy(X, q.a)

    def forces(self, X, q: Inputs) -> np.ndarray:
        return self.mesh.forces(X, q.a)

    def hessian(self, X, q: Inputs, psd: bool = False) -> np.ndarray:
        return self.mesh.element_hessians(X, q.a, psd)

    def force_derivatives(self, X, q: Inputs) -> dict:
        return {"a": self.mesh.active_forces(X)}  # f is linear in a (Eq. 4)

    def report(self, X, q: Inputs) -> dict:
        J = np.linalg.det(self.mesh.deformation_gradients(X))
        return {"min_J": float(J.min()) if J.size else 1.0,
                "flattened": int((J < self.mesh.material.j_min).sum()), "inverted": int((J <= 0).sum())}
