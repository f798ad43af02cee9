"""Skin bending: the skin surface as a thin plate (the dermis), an energy on the flesh's skin vertices.

The paper's flesh is one solid under the skin.  On a tet mesh as coarse as its skin (the ICT
face: skin edges of 2.8 mm, the tets under them as large) a solid that is pushed together has
no length scale of its own to fold at (Biot 1963) and creases at the scale of its tets; the skin
of a real face folds smoothly because its dermis resists bending.  This term gives the skin that
resistance, the linear thin-plate energy of variational surface modelling (Terzopoulos, Platt,
Barr, Fleischer 1987; Botsch and Sorkine 2008, Eq. 4):

    E_bend = D / 2  int_S |Delta u|^2 dA  ~=  D / 2  sum_axes  u_a^T L^T M^-1 L u_a,
    u = x - x_ref(j),

with ``x`` the skin vertices (the first ``V`` flesh vertices), ``L`` the cotangent Laplacian of
the rest skin (Pinkall and Polthier 1993: ``(L u)_i = sum_j (cot a_ij + cot b_ij) / 2 (u_j -
u_i)``), ``M`` its lumped vertex areas (a third of each adjacent triangle's), and ``D`` the
bending stiffness (kPa cm^3; a plate of Young's modulus ``E`` and thickness ``h`` has ``D = E
h^3 / 12 (1 - nu^2)``).  ``x_ref(j)`` is the rest skin carried by the bones: the rig's jaw
transform blended by its skinning weights (Eq. 1-2 at ``b = 0``),

    x_ref,v = s_v + w_v (R s_v + t - s_v),

so a rigid motion of the cranium or the jaw costs nothing; what costs is bending relative to
them (a rigid *rotation* of part of the skin, a lip that rolls, does cost: the energy is the
linearised plate's, exact to first order in the rotation; ``x`` itself is free).

With ``K = L^T M^-1 L`` (symmetric, positive semi-definite, ``K 1 = 0``):

    f_v = -D (K u)_v,   d^2 E / dX^2 = D K (x) I_3  (constant),
    df/dj_k = D K dx_ref/dj_k,   dx_ref,v/dj_k = w_v (dR/dj_k s_v + dt/dj_k).

It is a term of the energy (:class:`reference.energy.EnergyTerm`: energy, forces, Hessian, and
the force's derivative with respect to the jaw ``q.j`` it follows), so the quasistatic solve and
the sensitivities of :mod:`reference.sensitivities` take it as one more term; it has no pairs.

References
----------
Biot. Surface instability of rubber in compression. Appl. Sci. Res. A 12, 1963.
Terzopoulos, Platt, Barr, Fleischer. Elastically deformable models. SIGGRAPH 1987.
Pinkall, Polthier. Computing discrete minimal surfaces and their conjugates. Exp. Math. 2(1), 1993.
Botsch, Sorkine. On linear variational surface deformation methods. IEEE TVCG 14(1), 2008.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .energy import EnergyTerm, Inputs
from .errors import InputError, as_array, as_positive
from .rig import Rig

__all__ = ["cotangent_laplacian", "SkinBending"]


def cotangent_laplacian(x, triangles) -> tuple[sp.csr_matrix, np.ndarray]:
    """The cotangent Laplacian ``L`` (V, V) of a triangle mesh, negative semi-definite with
    ``(L u)_i = sum_j w_ij (u_j - u_i)``, and the lumped vertex areas ``M`` (V,) (a third of each
    triangle's area at each of its corners).  Raises :class:`InputError` for a triangle of zero
    area (its cotangents are infinite)."""
    x = as_array("x", x, (None, 3))
    t = np.asarray(triangles, dtype=np.int64)
    if t.ndim != 2 or t.shape[1] != 3 or (t.size and (t.min() < 0 or t.max() >= len(x))):
        raise InputError(f"triangles: expected (F, 3) indices into {len(x)} vertices, got shape {t.shape}")
    double_area = np.linalg.norm(np.cross(x[t[:, 1]] - x[t[:, 0]], x[t[:, 2]] - x[t[:, 0]]), axis=1)
    bad = np.flatnonzero(double_area <= 1e-12 * max(np.ptp(x), 1e-300) ** 2)
    if len(bad):
        raise InputError(f"cotangent_laplacian: {len(bad)} triangle(s) of zero area (the first: {bad[0]})")
    rows, cols, vals = [], [], []
    for k in range(3):  # the corner o opposite edge (i, j): cot = (u . v) / |u x v|
        i, j, o = t[:, k], t[:, (k + 1) % 3], t[:, (k + 2) % 3]
        u, v = x[i] - x[o], x[j] - x[o]
        half_cot = 0.5 * np.einsum("fd,fd->f", u, v) / double_area
        rows += [i, j]
        cols += [j, i]
        vals += [half_cot, half_cot]
    V = len(x)
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V, V))
    L = (W - sp.diags(np.asarray(W.sum(axis=1)).ravel())).tocsr()
    area = np.zeros(V)
    np.add.at(area, t.reshape(-1), np.repeat(double_area / 6.0, 3))
    return L, area


class SkinBending(EnergyTerm):
    """The thin-plate bending energy of the skin (module docstring).

    Parameters
    ----------
    rest : ndarray, shape (V, 3)
        The rest skin ``s`` (the flesh's first ``V`` vertices at rest).
    triangles : ndarray, shape (F, 3)
        The skin's triangles.
    stiffness : float
        ``D`` (kPa cm^3), > 0.
    n_vertices : int
        ``N``, the number of flesh vertices (forces and Hessian are of all of them).
    jaw_weights : ndarray, shape (V,)
        The rig's skinning weights ``w_v`` of the jaw.
    pivot : ndarray, shape (3,)
        The rig's jaw pivot.
    """

    def __init__(self, rest, triangles, stiffness: float, n_vertices: int, jaw_weights, pivot):
        self.rest = as_array("rest", rest, (None, 3))
        V = len(self.rest)
        self.D = as_positive("skin bending stiffness", stiffness)
        if isinstance(n_vertices, bool) or not isinstance(n_vertices, (int, np.integer)) or n_vertices < V:
            raise InputError(f"n_vertices: expected a whole number >= {V} (the skin's vertices come first), "
                             f"got {n_vertices!r}")
        self.N = int(n_vertices)
        # the rest skin as a rig with no blendshapes: x_ref(j) and its jaw Jacobian are the rig's (Eq. 1-2)
        self.bones = Rig(self.rest, np.zeros((0, V, 3)), as_array("pivot", pivot, (3,)),
                         as_array("jaw_weights", jaw_weights, (V,)))
        L, area = cotangent_laplacian(self.rest, triangles)
        used = area > 0  # a vertex in no triangle has no plate: its row of K stays empty
        self.K = (L.T @ sp.diags(np.where(used, 1.0 / np.where(used, area, 1.0), 0.0)) @ L).tocsr()
        K_all = sp.block_diag([self.K, sp.csr_matrix((self.N - V, self.N - V))], format="csr")
        self._H = (self.D * sp.kron(K_all, sp.eye(3), format="csr")).tocsr()

    def reference(self, j) -> np.ndarray:
        """``x_ref(j)``, shape (V, 3): the rest skin carried by the bones at the jaw ``j``."""
        return self.bones.evaluate(np.zeros(0), as_array("j", j, (6,)))

    def _displacement(self, X, j) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        if X.shape != (self.N, 3):
            raise InputError(f"X: expected shape ({self.N}, 3), got {X.shape}")
        return X[:len(self.rest)] - self.reference(j)

    def energy(self, X, q: Inputs) -> float:
        u = self._displacement(X, q.j)
        return float(0.5 * self.D * np.sum(u * (self.K @ u)))

    def forces(self, X, q: Inputs) -> np.ndarray:
        f = np.zeros((self.N, 3))
        f[:len(self.rest)] = -self.D * (self.K @ self._displacement(X, q.j))
        return f

    def hessian(self, X=None, q: Inputs = None, psd: bool = False) -> sp.csr_matrix:
        """``D K (x) I_3``, shape (3N, 3N): constant and positive semi-definite (``X``, ``q`` and
        ``psd`` are taken for the protocol).  A copy: the caller may change it without changing
        this term."""
        return self._H.copy()

    def force_derivatives(self, X, q: Inputs) -> dict:
        return {"j": self.jaw_force_derivative(X, q.j)}

    def jaw_force_derivative(self, X, j) -> np.ndarray:
        """``df/dj`` at fixed ``X``, shape (3N, 6): ``D K dx_ref/dj`` on the skin rows."""
        V = len(self.rest)
        dref = self.bones.jacobian(np.zeros(0), as_array("j", j, (6,))).reshape(V, 3 * 6)  # rows v, (axis, j_k)
        out = np.zeros((3 * self.N, 6))
        out[:3 * V] = (self.D * (self.K @ dref)).reshape(3 * V, 6)
        return out
