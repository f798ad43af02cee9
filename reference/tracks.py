"""Muscle tracks: zero-length springs from the muscles' vertices to their targets (Eq. 5).

Each muscle ``m`` pulls its free vertices ``I_m X`` towards the targets ``M_m(b, j)`` (Eq. 7):

    E_tracks = sum_m K_m / 2 |M_m - I_m X|^2,
    f_tracks,m = K_m (M_m - I_m X),                                             (Eq. 5)

so ``df/dX = -sum_m K_m I_m^T I_m`` (a diagonal matrix) and ``df/dM = K`` at the matching rows.

Per-vertex springs make the tracks' total stiffness grow with the number of muscle vertices,
while the flesh's stays that of the continuum: refine the mesh and the tracks win.  On the
stylised face at 500k tets (16 times the small face's vertex density) a smile then drove the
tracks' targets' crack-tip singularity at the mouth corners into the flesh: 80 tets inverted
at the answer and 16 Newton steps; with each spring weighted by its vertex's share of the
flesh volume, ``w_i = V_i / V_ref``, the same smile took 6 steps and inverted none
(``benchmarks/bench_scale.py``).  ``weights`` sets the ``w_i``
(:class:`reference.quasistatics.MuscleSimulation` ``track_weighting="volume"`` computes
them); without it every spring has weight 1 (Eq. 5 as the paper writes it, for one mesh).
A vertex in several muscles feels each of their springs.  Shapes: ``X (N, 3)``; the targets of
all muscles stacked ``M (n, 3)``, muscle ``m`` being rows ``offsets[m]:offsets[m+1]`` (as in
:class:`reference.muscles.MuscleModel`), with ``vertices (n,)`` their flesh vertices.
Units: ``K_m`` in kPa cm (force per length), so energies are in kPa cm^3 like the flesh's.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .energy import EnergyTerm, Inputs
from .errors import InputError
from .geometry import vertex_dofs

__all__ = ["Tracks", "TrackTerm"]


class Tracks:
    """Zero-length springs of all muscles.

    Parameters
    ----------
    offsets : ndarray of int, shape (M + 1,)
    vertices : ndarray of int, shape (n,)
        ``I_m`` of all muscles, stacked.
    stiffness : float or ndarray, shape (M,)
        ``K_m``.
    n_vertices : int
        ``N``, the number of flesh vertices.
    weights : ndarray, shape (n,), optional
        A factor per spring (module docstring); default 1.
    """

    def __init__(self, offsets, vertices, stiffness, n_vertices: int, weights=None):
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.vertices = np.asarray(vertices, dtype=np.int64)
        M = len(self.offsets) - 1
        k = np.broadcast_to(np.asarray(stiffness, dtype=float), (M,))
        if np.any(k < 0):
            raise InputError("track stiffness must be non-negative")
        self.stiffness = k.copy()
        self.k_point = np.repeat(self.stiffness, np.diff(self.offsets))  # (n,)
        if weights is not None:
            w = np.asarray(weights, dtype=float)
            if w.shape != self.k_point.shape or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise InputError(f"track weights: expected {len(self.k_point)} finite values >= 0 (one per spring), "
                                 f"got shape {w.shape}")
            self.k_point = self.k_point * w
        self.N = int(n_vertices)

    def energy(self, X, M) -> float:
        r = np.asarray(M) - np.asarray(X)[self.vertices]  # (n, 3)
        return float(0.5 * np.sum(self.k_point * np.einsum("nd,nd->n", r, r)))

    def forces(self, X, M) -> np.ndarray:
        """``f_tracks``, shape (N, 3)."""
        f = np.zeros((self.N, 3))
        np.add.at(f, self.vertices, self.k_point[:, None] * (np.asarray(M) - np.asarray(X)[self.vertices]))
        return f

    def hessian(self, X=None, M=None, psd: bool = False) -> sp.csr_matrix:
        """``d^2 E/dX^2 = -df/dX``: diagonal, ``sum_m K_m`` on the three rows of each vertex.
        (Constant: ``X``, ``M`` and ``psd`` are taken for the signature every mesh-level term
        shares, ``hessian(X, inputs, psd)``, and do not change it.)"""
        k = np.bincount(self.vertices, weights=self.k_point, minlength=self.N)
        return sp.diags(np.repeat(k, 3)).tocsr()

    def force_target_jacobian(self) -> sp.csr_matrix:
        """``df/dM``, shape (3N, 3n): ``K_m`` from target row ``3 q + d`` to vertex row ``3 v + d``."""
        n = len(self.vertices)
        rows = vertex_dofs(self.vertices)
        cols = np.arange(3 * n)
        return sp.csr_matrix((np.repeat(self.k_point, 3), (rows, cols)), shape=(3 * self.N, 3 * n))


class TrackTerm(EnergyTerm):
    """The tracks as a term of Eq. 6 (:class:`reference.energy.EnergyTerm`): they read the targets
    ``q.M``; their stencil is the tracked vertices, one 3 x 3 block ``K_m I`` per spring."""

    def __init__(self, tracks: Tracks):
        if not isinstance(tracks, Tracks):
            raise InputError(f"TrackTerm: expected Tracks, got {type(tracks).__name__}")
        self.tracks = tracks
        self.stencil = tracks.vertices[:, None]
        self._blocks = tracks.k_point[:, None, None, None, None] * np.eye(3)[None, :, :, None, None]  # (n, 3, 3, 1, 1)
        self._blocks.setflags(write=False)

    def _targets(self, q: Inputs) -> np.ndarray:
        if q.M is None or q.M.shape != (len(self.tracks.vertices), 3):
            raise InputError(f"Inputs.M: the tracks need {len(self.tracks.vertices)} targets (n, 3), got "
                             f"{None if q.M is None else q.M.shape}")
        return q.M

    def energy(self, X, q: Inputs) -> float:
        return self.tracks.energy(X, self._targets(q))

    def forces(self, X, q: Inputs) -> np.ndarray:
        return self.tracks.forces(X, self._targets(q))

    def hessian(self, X, q: Inputs, psd: bool = False) -> np.ndarray:
        return self._blocks  # constant (Eq. 5 is quadratic in X)

    def force_derivatives(self, X, q: Inputs) -> dict:
        return {"M": self.tracks.force_target_jacobian()}
