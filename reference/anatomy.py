"""The volumetric face as data: flesh tets, bone constraints, muscles, volume skinning (Sec. 4, 8.1).

:class:`Anatomy` is what the physics reads (a port reads this module, never the builders): the
rest flesh vertices ``X`` (the first ``V`` are the skin, in surface order, so the surface is the
linear embedding ``x = E X`` with ``E = [I_V 0]``), positively oriented tets, the constrained
vertices ``X_C`` (``X_C(j) = T_bone(j) X_C^0``, each on the cranium or the jaw), the volume
skinning weights of the jaw, and the muscles (tets with fibre directions, tracked vertices
``I_m``, centre-line curves embedded barycentrically in the tets, rest and fully active lengths),
with the Laplacian, the Poisson basis of Eq. 10-11 and the muscle model of Eq. 7-9 built from
them.  Also the mesh checks every builder uses: :func:`tet_quality`, :func:`locate_points`.

The builders: :mod:`reference.builder` (the prism flesh of the stylised faces, and the muscle
table every builder places) and :mod:`reference.volumetric` (the flesh of a real rig).

Shapes: flesh vertices ``X (N, 3)``, tets ``(T, 4)``; ragged per-muscle lists are stored CSR
style (``*_offsets (M + 1,)``), as in :mod:`reference.io`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import io
from .constitutive import InvertedElementError
from .errors import InputError, UnknownNameError
from .geometry import tet_gradients
from .muscles import MuscleModel, MusclePoints
from .poisson import DirichletSolver, blendshape_volume_basis, laplacian
from .rig import Rig, jaw_transform, jaw_transform_derivative

__all__ = ["Anatomy", "MuscleData", "TetQuality", "tet_quality", "locate_points"]


# ----------------------------------------------------------------------------- quality
@dataclass
class TetQuality:
    """Shape measures of a tet mesh (volumes in cm^3, angles in degrees).

    ``aspect`` is the radius ratio ``longest edge / (2 sqrt(6) inradius)``: 1 for a regular tet,
    large for slivers and needles.
    """

    n_tets: int
    min_volume: float
    max_volume: float
    min_dihedral: float
    max_dihedral: float
    max_aspect: float
    mean_aspect: float

    def __str__(self) -> str:
        return (f"{self.n_tets} tets: volume {self.min_volume:.3g} .. {self.max_volume:.3g} cm^3, "
                f"dihedral angles {self.min_dihedral:.1f} .. {self.max_dihedral:.1f} deg, "
                f"aspect (radius ratio) mean {self.mean_aspect:.2f}, max {self.max_aspect:.2f}")


def tet_quality(X: np.ndarray, tets: np.ndarray) -> TetQuality:
    """Volumes, dihedral angles and radius ratios of all tets.

    Raises :class:`reference.constitutive.InvertedElementError` naming the tets whose volume is
    zero or negative (the measures are meaningless for them)."""
    X, tets = np.asarray(X, dtype=float), np.asarray(tets)
    six_vol = np.linalg.det(X[tets[:, 1:]] - X[tets[:, :1]])
    bad = np.flatnonzero(six_vol <= 0)
    if bad.size:
        raise InvertedElementError(bad, six_vol[bad] / 6.0)
    G, vol = tet_gradients(X, tets)
    g = G / np.linalg.norm(G, axis=2, keepdims=True)  # inward unit normals of the opposite faces
    pairs = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
    cos = -np.einsum("tpd,tpd->tp", g[:, pairs[:, 0]], g[:, pairs[:, 1]])  # (T, 6)
    dihedral = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    P = X[tets]  # (T, 4, 3)
    edges = np.linalg.norm(P[:, pairs[:, 0]] - P[:, pairs[:, 1]], axis=2)  # (T, 6)
    # face opposite vertex a has area 1 / (2 |grad phi_a| ... ): area_a = 3 vol |grad phi_a|
    area = 3.0 * vol[:, None] * np.linalg.norm(G, axis=2)  # (T, 4)
    inradius = 3.0 * vol / area.sum(axis=1)
    aspect = edges.max(axis=1) / (2.0 * np.sqrt(6.0) * inradius)
    return TetQuality(len(tets), float(vol.min()), float(vol.max()), float(dihedral.min()),
                      float(dihedral.max()), float(aspect.max()), float(aspect.mean()))


def locate_points(X: np.ndarray, tets: np.ndarray, points: np.ndarray, candidates: np.ndarray | None = None,
                  k: int = 24, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """The tet holding each point and its barycentric coordinates.

    Candidates are the given tets per point, or the ``k`` tets with the nearest centroids; the
    one whose smallest barycentric coordinate is largest wins.  Coordinates slightly outside
    (above ``-tol``) are clamped and renormalised, so the returned embedding is always a convex
    combination of the tet's vertices.

    Parameters
    ----------
    points : ndarray, shape (P, 3)
    candidates : ndarray of int, shape (P, c), optional

    Returns
    -------
    tet : ndarray of int, shape (P,)
    bary : ndarray, shape (P, 4)
    """
    points = np.asarray(points, dtype=float)
    if candidates is None:
        k = min(k, len(tets))
        _, candidates = cKDTree(X[tets].mean(axis=1)).query(points, k=k)
    cand = np.asarray(candidates).reshape(len(points), -1)
    x0 = X[tets[cand, 0]]  # (P, c, 3)
    D = X[tets[cand, 1:]] - x0[:, :, None, :]  # (P, c, 3, 3): rows are edges from vertex 0
    lam = np.linalg.solve(np.swapaxes(D, -1, -2), (points[:, None, :] - x0)[..., None])[..., 0]
    bary = np.concatenate([1.0 - lam.sum(axis=2, keepdims=True), lam], axis=2)  # (P, c, 4)
    best = np.argmax(bary.min(axis=2), axis=1)
    rows = np.arange(len(points))
    b = bary[rows, best]
    if np.any(b.min(axis=1) < -tol):
        bad = np.flatnonzero(b.min(axis=1) < -tol)
        raise InputError(f"{bad.size} point(s) lie outside the tet mesh, first at {points[bad[0]].tolist()}")
    b = np.clip(b, 0.0, None)
    return cand[rows, best], b / b.sum(axis=1, keepdims=True)


# ----------------------------------------------------------------------------- the anatomy
@dataclass(frozen=True, kw_only=True)
class MuscleData:
    """The muscles of an anatomy, each a run of the stacked arrays given by its offsets (muscle
    ``m`` is ``tets[tet_offsets[m]:tet_offsets[m + 1]]``, and so on), as the model file stores
    them under the same names with ``muscle_`` before each (``reference.io.VOLUME_SCHEMA``).

    Attributes
    ----------
    names : (M,) str
    tet_offsets, tets, fibres : (M + 1,), (NMT,), (NMT, 3)
        Each muscle's tets and the unit fibre direction in each (muscles may overlap).
    vertex_offsets, vertices : (M + 1,), (NMV,)
        The free flesh vertices ``I_m`` each muscle's tracks pull (Eq. 5).
    curve_offsets, curve_tets, curve_bary : (M + 1,), (NCP,), (NCP, 4)
        The centre line's points, each by its tet and barycentric coordinates (Eq. 8).
    rest_length, full_length : (M,)
        ``L0`` and ``L1 < L0``, the centre line's length at rest and at full activation (cm).
    """

    names: np.ndarray
    tet_offsets: np.ndarray
    tets: np.ndarray
    fibres: np.ndarray
    vertex_offsets: np.ndarray
    vertices: np.ndarray
    curve_offsets: np.ndarray
    curve_tets: np.ndarray
    curve_bary: np.ndarray
    rest_length: np.ndarray
    full_length: np.ndarray

    @classmethod
    def from_arrays(cls, arrays) -> "MuscleData":
        """The muscles of a model file's arrays (``muscle_names``, ``muscle_tet_offsets``, ...)."""
        missing = [f"muscle_{f.name}" for f in fields(cls) if f"muscle_{f.name}" not in arrays]
        if missing:
            raise io.ModelFormatError(f"the muscle fields {missing} are missing")
        return cls(**{f.name: arrays[f"muscle_{f.name}"] for f in fields(cls)})

    def to_arrays(self) -> dict:
        """The model file's fields, in the schema's order."""
        return {f"muscle_{f.name}": getattr(self, f.name) for f in fields(self)}

    @property
    def tet_muscle(self) -> np.ndarray:
        """The muscle of each (muscle, tet) pair, (NMT,)."""
        counts = np.diff(self.tet_offsets)
        return np.repeat(np.arange(len(counts)), counts)


@dataclass
class Anatomy:
    """The volumetric model: flesh tets, constraints, volume skinning weights, muscles.

    Attributes
    ----------
    X : ndarray, shape (N, 3)
        Rest (neutral) flesh vertices; ``X[:n_skin]`` are the skin vertices in surface order.
    tets : ndarray, shape (T, 4)
        Positively oriented tets.
    n_skin : int
        ``V``, the number of surface vertices.
    constrained : ndarray of int, shape (NX,)
        Indices of ``X_C``.
    bone : ndarray, shape (NX,)
        The jaw's share of each constrained vertex's motion: 0 attached to the cranium, 1 to the
        jaw, a value between for a vertex carried by both bones (linear blend skinning of the
        two rigid motions, as the rig skins its surface: the volumetric flesh's floor of the mouth,
        ``hung_floor`` of :func:`reference.volumetric.build_volumetric`).
    jaw_weights : ndarray, shape (N,)
        Volume skinning weights of the jaw (Sec. 8.1).
    jaw_pivot : ndarray, shape (3,)
    muscles : MuscleData
        The muscles: tets, fibres, tracked vertices, centre lines, lengths.
    layers : int
    """

    X: np.ndarray
    tets: np.ndarray
    n_skin: int
    constrained: np.ndarray
    bone: np.ndarray
    jaw_weights: np.ndarray
    jaw_pivot: np.ndarray
    muscles: MuscleData = field(repr=False)
    layers: int = 2
    dropped_tets: int = 0  # tets left out at creases of the skin when it was built

    # ------------------------------------------------------------ conversions
    FIELDS = ("flesh_vertices", "flesh_tets", "flesh_layers", "flesh_constrained",
              "flesh_constrained_bone", "flesh_jaw_weights", "muscle_names", "muscle_tet_offsets",
              "muscle_tets", "muscle_fibres", "muscle_vertex_offsets", "muscle_vertices",
              "muscle_curve_offsets", "muscle_curve_tets", "muscle_curve_bary",
              "muscle_rest_length", "muscle_full_length")

    def to_arrays(self) -> dict:
        """The volume fields of the model file (see ``reference.io.VOLUME_SCHEMA``)."""
        return {
            "flesh_vertices": self.X, "flesh_tets": self.tets,
            "flesh_layers": np.array(self.layers, dtype=np.int64),
            "flesh_constrained": self.constrained, "flesh_constrained_bone": self.bone,
            "flesh_jaw_weights": self.jaw_weights, **self.muscles.to_arrays(),
        }

    @classmethod
    def from_model(cls, model: io.FaceModel) -> "Anatomy":
        """The anatomy stored in a model file (raises if the file has no volume part)."""
        a = model.arrays
        if "flesh_vertices" not in a:
            raise io.ModelFormatError(f"{model.source}: the model has no volumetric part; "
                                      "make one with reference.builder.build(model)")
        return cls(a["flesh_vertices"], a["flesh_tets"], len(a["neutral"]), a["flesh_constrained"],
                   a["flesh_constrained_bone"], a["flesh_jaw_weights"], a["jaw_pivot"],
                   MuscleData.from_arrays(a), int(a["flesh_layers"]))

    # ------------------------------------------------------------ derived quantities
    @property
    def n_vertices(self) -> int:
        return len(self.X)

    @cached_property
    def free(self) -> np.ndarray:
        """Indices of the unconstrained vertices ``X_U``."""
        mask = np.ones(len(self.X), bool)
        mask[self.constrained] = False
        return np.flatnonzero(mask)

    @property
    def muscle_names(self) -> list[str]:
        return [str(n) for n in self.muscles.names]

    def muscle(self, name: str) -> dict:
        """One muscle's tets, fibres, vertices ``I_m``, curve tets and barycentric coordinates."""
        names = self.muscle_names
        if name not in names:
            raise UnknownNameError(f"unknown muscle {name!r}; the model has {', '.join(names)}")
        m, d = names.index(name), self.muscles
        t0, t1 = d.tet_offsets[m:m + 2]
        v0, v1 = d.vertex_offsets[m:m + 2]
        c0, c1 = d.curve_offsets[m:m + 2]
        return {"tets": d.tets[t0:t1], "fibres": d.fibres[t0:t1], "vertices": d.vertices[v0:v1],
                "curve_tets": d.curve_tets[c0:c1], "curve_bary": d.curve_bary[c0:c1],
                "rest_length": float(d.rest_length[m]), "full_length": float(d.full_length[m])}

    def muscle_volume(self, X: np.ndarray, prefix: str = "orbicularis_oris") -> float:
        """Volume (cm^3) of the tets of the muscles whose names start with ``prefix`` (each tet
        once) in the flesh state ``X (N, 3)``: with the default, the lips' volume."""
        tets = np.unique(np.concatenate([self.muscle(n)["tets"] for n in self.muscle_names if n.startswith(prefix)]))
        P = np.asarray(X)[self.tets[tets]]  # (T, 4, 3)
        return float(np.sum(np.linalg.det(np.transpose(P[:, 1:] - P[:, :1], (0, 2, 1)))) / 6.0)

    def muscle_tet_lists(self) -> list[np.ndarray]:
        """The tets of every muscle, one array per muscle (in ``muscle_names`` order)."""
        o = self.muscles.tet_offsets
        return [self.muscles.tets[o[m]:o[m + 1]] for m in range(len(o) - 1)]

    def curve_points(self, X: np.ndarray | None = None) -> np.ndarray:
        """All muscles' curve points ``C = sum_a bary_a X[tet_a]``, shape (P, 3), for flesh ``X``."""
        X = self.X if X is None else X
        d = self.muscles
        return np.einsum("pa,pad->pd", d.curve_bary, X[self.tets[d.curve_tets]])

    def curve_embedding(self) -> sp.csr_matrix:
        """The sparse map ``C = W X`` of :meth:`curve_points`, shape (P, N)."""
        d = self.muscles
        P = len(d.curve_tets)
        rows = np.repeat(np.arange(P), 4)
        cols = self.tets[d.curve_tets].reshape(-1)
        return sp.csr_matrix((d.curve_bary.reshape(-1), (rows, cols)), shape=(P, len(self.X)))

    def surface_embedding(self) -> sp.csr_matrix:
        """``E = [I_V 0]``, shape (V, N): the skin is the first ``V`` flesh vertices."""
        V = self.n_skin
        return sp.csr_matrix((np.ones(V), (np.arange(V), np.arange(V))), shape=(V, len(self.X)))

    def quality(self) -> TetQuality:
        return tet_quality(self.X, self.tets)

    def skin_triangles(self) -> np.ndarray:
        """The skin as triangles of the tet mesh, shape (F, 3): the boundary faces (in one tet
        only) whose three corners are skin vertices (unoriented)."""
        faces = np.sort(self.tets[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]].reshape(-1, 3), axis=1)
        unique, count = np.unique(faces, axis=0, return_counts=True)
        boundary = unique[count == 1]
        return boundary[(boundary < self.n_skin).all(axis=1)]

    def skin_depth(self) -> np.ndarray:
        """Each tet's depth under the skin at rest: its centroid's distance (cm) from the skin
        triangles (:meth:`skin_triangles`), shape (T,)."""
        import trimesh

        skin = trimesh.Trimesh(self.X, self.skin_triangles(), process=False)
        _, depth, _ = trimesh.proximity.closest_point(skin, self.X[self.tets].mean(axis=1))
        return np.asarray(depth, dtype=float)

    def constrained_positions(self, j: np.ndarray) -> np.ndarray:
        """``X_C(j) = (1 - s) X_C^0 + s (R X_C^0 + t)``, shape (NX, 3), ``s`` = :attr:`bone`: a
        vertex with ``s`` = 0 or 1 moves rigidly with its bone (exactly), one between with the blend."""
        R, t = jaw_transform(j, self.jaw_pivot)
        X0 = self.X[self.constrained]
        s = np.asarray(self.bone, dtype=float)[:, None]
        return (1.0 - s) * X0 + s * (X0 @ R.T + t)

    def constrained_jacobian(self, j: np.ndarray) -> np.ndarray:
        """``dX_C/dj = s (dR X_C^0 + dt)``, shape (3 NX, 6), rows ``3 c + axis``."""
        dR, dt = jaw_transform_derivative(j, self.jaw_pivot)
        X0 = self.X[self.constrained]
        J = np.einsum("kab,cb->cak", dR, X0) + dt.T[None]  # (NX, 3, 6)
        return (J * np.asarray(self.bone, dtype=float)[:, None, None]).reshape(-1, 6)

    @cached_property
    def laplacian(self) -> sp.csr_matrix:
        return laplacian(self.X, self.tets)

    @cached_property
    def poisson_solver(self) -> DirichletSolver:
        """Harmonic extension from the skin (Eq. 10-11), factorised once and kept."""
        return DirichletSolver(self.laplacian, np.arange(self.n_skin))

    def volume_basis(self, deltas: np.ndarray) -> np.ndarray:
        """``dX_k`` for the surface blendshapes ``deltas (K, V, 3)``: shape (K, N, 3)."""
        return blendshape_volume_basis(self.poisson_solver, deltas)

    def volume_rig(self, rig, dX: np.ndarray | None = None) -> Rig:
        """Eq. 7 for every flesh vertex: ``X(b, j) = T^vol(j)(X^0 + sum_k dX_k b_k)``.

        The muscles' targets ``M_m`` are this map restricted to ``I_m``; on the skin it equals the
        surface rig.  Used for pictures and as a warm start of the simulation.
        """
        dX = self.volume_basis(rig.deltas) if dX is None else dX
        return Rig(self.X, dX, self.jaw_pivot, self.jaw_weights, rig.names)

    def muscle_model(self, rig) -> MuscleModel:
        """Eq. 7-9 for this anatomy and rig: the muscle and curve blendshapes from ``dX_k``."""
        dX = self.volume_basis(rig.deltas)  # (K, N, 3)
        d = self.muscles
        W = self.curve_embedding()  # (P, N)
        curve_basis = np.stack([W @ dX_k for dX_k in dX]) if len(dX) else np.zeros((0, W.shape[0], 3))
        verts = d.vertices
        return MuscleModel(
            names=self.muscle_names, pivot=self.jaw_pivot,
            vertices=MusclePoints(offsets=d.vertex_offsets, rest=self.X[verts], basis=dX[:, verts],
                                  weights=self.jaw_weights[verts]),
            curves=MusclePoints(offsets=d.curve_offsets, rest=W @ self.X, basis=curve_basis,
                                weights=W @ self.jaw_weights),
            rest_length=d.rest_length, full_length=d.full_length)
