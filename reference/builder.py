"""Building the volumetric face from a surface rig: the prism flesh and the muscle table (Sec. 4, 8.1).

The paper morphs a template anatomy (skull, jaw, flesh, muscles) onto the subject [13]; this
module is the stand-in.  From a surface rig alone (neutral, triangles, jaw weights, named
landmarks and lip contours) :func:`build` makes an :class:`reference.anatomy.Anatomy`:

* **the flesh**: ``layers`` layers of prisms extruded inward from the skin along heavily smoothed
  normals, each prism cut into three tets.  The cut follows a vertex-index rule: a side quad
  with surface vertices ``u < w`` is split along the diagonal from ``u`` on the inner layer to
  ``w`` on the outer one, so the two prisms sharing the quad agree and the mesh is conforming.
  The thickness is ``thickness * (0.8 + 0.4 w_jaw)`` (thicker over the jaw), clamped to
  ``0.4 / kappa`` where the extrusion directions converge at rate ``kappa`` (so layers cannot
  fold on the nose or the lips), smoothed, and shrunk further wherever a tet would still come out
  inverted.  The first ``V`` flesh vertices *are* the skin vertices, in order: the surface is the
  linear embedding ``x = E X`` with ``E = [I_V 0]``;
* **the constrained vertices** ``X_C``: the innermost layer, except under the lips (within
  ``lip_free_radius`` of the mouth's inner contours, where no bone is) and where the skin's jaw
  weight is between ``0.2`` and ``0.8`` (the cheek between the two bones), each attached to the
  jaw when its skin vertex has jaw weight >= 0.8 and to the cranium when it is <= 0.2, so that
  ``X_C(j) = T_bone(j) X_C^0``;
* **the volume skinning weights** of the jaw: a Laplace solve with the surface jaw weights as
  Dirichlet values on the skin and natural conditions elsewhere (Sec. 8.1);
* **the muscles** (:data:`MUSCLES`): each a centre-line curve from its origin (deep, near bone)
  to its insertion (near the skin), placed from landmarks: anchor points are affine combinations
  of landmarks, the polyline between them is projected onto the skin and pushed into the flesh
  to a depth fraction that goes from ``depth[0]`` at the origin to ``depth[1]`` at the insertion;
  the curve points are embedded barycentrically in the tets (``C_m^0``).  A muscle's tets are
  those whose centroid lies within ``radius`` of its curve, with the fibre direction of the
  nearest curve segment; its vertices ``I_m`` are the free flesh vertices within ``radius``.
  Muscles may overlap.

Shapes: flesh vertices ``X (N, 3)``, tets ``(T, 4)``; ragged per-muscle lists are stored CSR
style (``*_offsets (M + 1,)``), as in :mod:`reference.io`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from . import io
from .anatomy import Anatomy, MuscleData, locate_points
from .errors import InputError, UnknownNameError, as_positive
from .geometry import closest_on_polyline, vertex_adjacency, vertex_normals

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["MuscleSpec", "MUSCLES", "FLOOR_OF_MOUTH", "WITH_FLOOR_OF_MOUTH", "build"]


# ----------------------------------------------------------------------------- muscle specs
@dataclass(frozen=True)
class MuscleSpec:
    """Where a muscle lies, in terms of landmarks.

    Attributes
    ----------
    name : str
        Anatomical name, ``_L`` / ``_R`` for the subject's left / right.
    anchors : tuple of dict
        Two or more points, origin first, insertion last; each an affine combination of
        landmarks ``{name: weight}`` (weights summing to 1; negative weights extrapolate).
    depth : (float, float)
        Depth fraction in the flesh (0 skin, 1 bone) at the origin and at the insertion.
    radius : float
        Muscle radius around the curve (cm).
    contraction : float
        Shortening of the curve, as a fraction of its rest length, at full activation.
    samples : int
        Number of curve points.
    """

    name: str
    anchors: tuple
    depth: tuple = (0.8, 0.35)
    radius: float = 0.6
    contraction: float = 0.25
    samples: int = 9


def _sided(side: str) -> list[MuscleSpec]:
    s = side
    bi, bo, ei, eo, mc = f"brow_inner_{s}", f"brow_outer_{s}", f"eye_inner_{s}", f"eye_outer_{s}", f"mouth_corner_{s}"
    return [
        # forehead: from the galea above the brow down to the brow skin
        MuscleSpec(f"frontalis_{s}", ({bi: 1.25, bo: 1.25, ei: -0.75, eo: -0.75}, {bi: 0.5, bo: 0.5}),
                   depth=(0.7, 0.3), radius=0.8),
        MuscleSpec(f"corrugator_supercilii_{s}", ({"nasion": 0.5, bi: 0.5}, {bi: 0.75, bo: 0.25}),
                   depth=(0.85, 0.35), radius=0.5),
        # from the zygomatic bone (below and beyond the outer eye corner) to the mouth corner
        MuscleSpec(f"zygomaticus_major_{s}", ({eo: 1.05, mc: 0.45, ei: -0.5}, {mc: 1.1, "upper_lip_mid": -0.1}),
                   depth=(0.85, 0.4), radius=0.6),
        MuscleSpec(f"levator_labii_superioris_{s}", ({ei: 0.425, eo: 0.425, mc: 0.15}, {"upper_lip_top": 0.5, mc: 0.5}),
                   depth=(0.85, 0.4), radius=0.5),
        MuscleSpec(f"risorius_{s}", ({mc: 2.0, "upper_lip_mid": -1.0}, {mc: 1.0}), depth=(0.6, 0.35), radius=0.5),
        MuscleSpec(f"depressor_anguli_oris_{s}", ({mc: 1.25, "chin": 1.0, "lower_lip_mid": -1.25}, {mc: 1.0}),
                   depth=(0.85, 0.35), radius=0.55),
        MuscleSpec(f"depressor_labii_inferioris_{s}", ({mc: 0.35, "chin": 0.65}, {"lower_lip_bottom": 0.6, mc: 0.4}),
                   depth=(0.85, 0.4), radius=0.45),
    ]


MUSCLES: dict[str, MuscleSpec] = {m.name: m for m in _sided("L") + _sided("R") + [
    # the lip sphincter, corner to corner through the middle of each lip (no bony origin)
    MuscleSpec("orbicularis_oris_upper", ({"mouth_corner_R": 1.0}, {"upper_lip_top": 0.5, "upper_lip_mid": 0.5},
                                          {"mouth_corner_L": 1.0}), depth=(0.45, 0.45), radius=0.5, contraction=0.2),
    MuscleSpec("orbicularis_oris_lower", ({"mouth_corner_R": 1.0}, {"lower_lip_bottom": 0.5, "lower_lip_mid": 0.5},
                                          {"mouth_corner_L": 1.0}), depth=(0.45, 0.45), radius=0.5, contraction=0.2),
    MuscleSpec("mentalis", ({"lower_lip_bottom": 0.5, "chin": 0.5}, {"chin": 1.0}), depth=(0.9, 0.3), radius=0.6),
]}


def _floor_of_mouth(side: str) -> MuscleSpec:
    """The floor of the mouth on one side (mylohyoid and anterior digastric together): from the
    hyoid, about 4.5 cm behind and 2 cm below the chin, forward to the inside of the mandible
    behind the chin, a third of the mouth's width off the midline.  No landmark lies under the
    chin, so the origin extrapolates: the chin less 1.42 times its height below the lower lip
    (downwards) plus 4.06 times the nose tip's reach in front of the subnasale (backwards); the
    coefficients put it at that place on the ICT rig, and scale with any face."""
    s = 1.0 if side == "L" else -1.0
    lateral = {"mouth_corner_L": 0.3 * s, "mouth_corner_R": -0.3 * s}  # 0.6 of half the mouth's width
    origin = {"chin": -0.42, "lower_lip_bottom": 1.42, "subnasale": 4.06, "nose_tip": -4.06, **lateral}
    insertion = {"chin": 1.0, **lateral}
    return MuscleSpec(f"floor_of_mouth_{side}", (origin, insertion), depth=(0.5, 0.5), radius=1.2)


# Muscles a rig with a neck can add: the tissue under the chin, which the rig's open jaw sculpts
# into a bulge that passive flesh does not make; their tracks carry it (docs/real_rig.md, "The
# volumetric flesh").  Not in :data:`MUSCLES`: the stylised faces have no neck.
FLOOR_OF_MOUTH: dict[str, MuscleSpec] = {m.name: m for m in (_floor_of_mouth("L"), _floor_of_mouth("R"))}
# The real rig's muscle names (``build(..., muscles=WITH_FLOOR_OF_MOUTH)``; ``heldout.make_heldout``'s
# ``floor_muscles``): the 17 and the floor's two.
WITH_FLOOR_OF_MOUTH: tuple[str, ...] = (*MUSCLES, *FLOOR_OF_MOUTH)


# ----------------------------------------------------------------------------- building
SLIVER = 1e-4  # smallest accepted volume / (longest edge)^3 of a flesh tet


def _check_surface(model: io.FaceModel) -> None:
    io.validate(model.arrays, source=model.source)
    tri = model.triangles
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    uniq, counts = np.unique(e, axis=0, return_counts=True)
    if np.any(counts > 1):
        a, b = uniq[np.argmax(counts > 1)]
        raise InputError(f"{model.source}: inconsistent winding: the directed edge ({a}, {b}) is used by "
                         "two triangles (a neighbour is flipped); fix the triangle orientation first")
    x = model.neutral
    n = 0.5 * np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])  # area vectors
    area = np.linalg.norm(n, axis=1)
    flat = np.flatnonzero(area <= 1e-12 * max(area.max(), 1e-300))
    if flat.size:
        raise InputError(f"{model.source}: {flat.size} triangle(s) of zero area, first {flat[:5].tolist()}; "
                         "remove or repair them first")
    centre = x[tri].mean(axis=1)
    middle = (area[:, None] * centre).sum(axis=0) / area.sum()
    if float(np.einsum("ti,ti->", n, centre - middle)) < 0:
        raise InputError(f"{model.source}: the triangles face inward (their normals point into the head); "
                         "the winding must be counter-clockwise seen from outside: reverse every triangle")


def _smoothed_normals(X, tri, A, iterations):
    vn = vertex_normals(X, tri)
    S = A + sp.eye(A.shape[0])
    for _ in range(iterations):
        vn = S @ vn
        vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    return vn


def _extrusion_directions(x, tri, A, iterations, min_cos=0.3):
    """Smoothed vertex normals, pushed until they make an angle below ~73 degrees with the
    normal of every triangle around the vertex (``d . n_f >= min_cos``).

    Smoothing keeps neighbouring extrusion directions nearly parallel (so thick layers do not
    fold), but at sharp features (a rolled lip, an eye corner) it can point a direction out of
    the skin; there each offending face normal is added until the direction is under every
    face, which is what a prism needs to have positive volume at any thickness.
    """
    d = _smoothed_normals(x, tri, A, iterations)
    n = np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    corner = tri.reshape(-1)  # (3F,): vertex of each (face, corner)
    nf = np.repeat(n, 3, axis=0)  # (3F, 3)
    for _ in range(100):
        low = np.einsum("cd,cd->c", d[corner], nf) < min_cos
        if not low.any():
            break
        push = np.zeros_like(d)
        np.add.at(push, corner[low], nf[low])
        d = d + 0.5 * push
        d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d


def _prism_tets(tri: np.ndarray, V: int, layers: int) -> np.ndarray:
    """Three tets per prism, split by the vertex-index rule (see the module docstring)."""
    order = np.argsort(tri, axis=1)
    s = np.take_along_axis(tri, order, axis=1)  # sorted a < b < c
    # parity of the sorting permutation: odd flips the orientation of the tets below
    odd = ((order[:, 0] > order[:, 1]).astype(int) + (order[:, 0] > order[:, 2]) + (order[:, 1] > order[:, 2])) % 2 == 1
    out = []
    for layer in range(layers):
        a, b, c = (s[:, i] + layer * V for i in range(3))
        a2, b2, c2 = a + V, b + V, c + V  # one layer deeper
        t = np.stack([np.stack([a, b, c, a2], 1), np.stack([b, c, a2, b2], 1), np.stack([c, a2, b2, c2], 1)], 1)
        out.append(t)  # (F, 3, 4)
    tets = np.stack(out, 0)  # (layers, F, 3, 4)
    # outward-facing surface triangles + inward extrusion: even permutations give negative volume
    flip = ~odd
    tets[:, flip] = tets[:, flip][..., [0, 2, 1, 3]]
    return tets.reshape(-1, 4)


def _clamped_thickness(x, A, d, h):
    """The wanted thickness ``h (V,)`` clamped to ``0.4 / kappa`` where the extrusion directions
    converge at rate ``kappa`` (so that layers cannot fold on the nose or the lips), then
    smoothed three times keeping the clamp."""
    rows, cols = A.nonzero()
    rate = np.linalg.norm(d[rows] - d[cols], axis=1) / np.linalg.norm(x[rows] - x[cols], axis=1)
    kappa = np.zeros(len(x))
    np.maximum.at(kappa, rows, rate)
    h = np.minimum(h, 0.4 / np.maximum(kappa, 1e-12))
    deg = np.asarray(A.sum(axis=1)).ravel()
    for _ in range(3):  # smooth, then keep the clamp
        h = np.minimum(h, (h + A @ h) / (1.0 + deg))
    return h


def _settle_thickness(x, tri, A, d, h, prisms, layers):
    """Shrink the thickness where a prism tet would come out inverted or flat.

    A tet is acceptable when its volume is at least 5% of its share of a nominal prism
    (triangle area times the smallest layer thickness at its corners / 3): a test of orientation
    and shape that does not depend on the thickness.  Where the layer folds, the thickness
    shrinks, down to 5% of its first value.  What is still bad after that sits at a crease of the
    skin (a lip rolled into the mouth, an eye corner) where no direction lies under every face.

    Returns ``h (V,)``, the layered vertices ``X ((layers + 1) V, 3)``, the prism tets' volumes
    and the mask of the bad ones.
    """
    V = len(x)
    deg = np.asarray(A.sum(axis=1)).ravel()
    area = 0.5 * np.linalg.norm(np.cross(x[tri[:, 1]] - x[tri[:, 0]], x[tri[:, 2]] - x[tri[:, 0]]), axis=1)
    nominal = np.tile(np.repeat(area, 3), layers) / (3.0 * layers)
    h = h.copy()
    h_floor = 0.05 * h
    for attempt in range(60):
        X = np.concatenate([x - (layer / layers) * h[:, None] * d for layer in range(layers + 1)])
        vol = np.linalg.det(X[prisms[:, 1:]] - X[prisms[:, :1]]) / 6.0
        bad = vol <= 0.05 * nominal * np.tile(np.repeat(h[tri].min(axis=1), 3), layers)
        shrink = np.unique(prisms[bad] % V)
        shrink = shrink[h[shrink] > h_floor[shrink]]
        if shrink.size == 0:
            break
        h[shrink] = np.maximum(0.8 * h[shrink], h_floor[shrink])
        h = np.maximum(np.minimum(h, (h + A @ h) / (1.0 + deg)), h_floor)  # vary gently
    return h, X, vol, bad


def build(model: io.FaceModel, layers: int = 2, thickness: float = 1.0, muscles=None,
          lip_free_radius: float = 1.0, bone_margin: float = 0.3, normal_smoothing: int = 10,
          ) -> Anatomy:
    """Build the volumetric model of a surface rig (see the module docstring).

    Parameters
    ----------
    model : reference.io.FaceModel
        The surface rig (validated again here).
    layers : int
        Prism layers through the flesh.
    thickness : float
        Nominal flesh thickness (cm), before the clamps.
    muscles : sequence of str or MuscleSpec, optional
        Default: all of :data:`MUSCLES`.
    lip_free_radius : float
        Inner-layer vertices whose skin vertex is within this distance (cm) of the mouth's inner
        contours stay free (the lips have no bone behind them).
    bone_margin : float
        Inner-layer vertices are bone only where the skin's jaw weight is at most
        ``0.5 - bone_margin`` (cranium) or at least ``0.5 + bone_margin`` (jaw).

    Raises
    ------
    ValueError, KeyError, reference.io.ModelFormatError
        Inconsistent winding, NaN, out-of-range indices (via the model validation), an unknown
        muscle or landmark, a flesh layer that cannot be made without inverted tets.
    """
    _check_build_inputs(model, layers, thickness)
    specs = _muscle_specs(muscles, model)
    log.info("extruding the flesh layers")
    X, tets, prism_tets, h, d, used, dropped = _extrude(model, layers, thickness, normal_smoothing)
    log.info("constraining the inner layer to cranium and jaw")
    constrained, bone = _constrain(model, used, layers, lip_free_radius, bone_margin)
    anatomy = Anatomy(X, tets, len(model.neutral), constrained, bone, np.zeros(len(X)),
                      np.asarray(model.jaw_pivot, float), None, layers)
    log.info("volume skinning weights (Laplace solve from the skin, Sec. 8.1)")
    anatomy.jaw_weights = np.clip(anatomy.poisson_solver.solve(model.jaw_weights), 0.0, 1.0)
    log.info(f"placing {len(specs)} muscles from landmarks")
    anatomy.dropped_tets = dropped
    anatomy.muscles = _place_muscles(specs, model, anatomy, h, d, prism_tets)
    return anatomy


def _check_build_inputs(model, layers, thickness) -> None:
    """The surface (winding, orientation, areas) and the arguments of :func:`build`."""
    _check_surface(model)
    if isinstance(layers, bool) or not isinstance(layers, (int, np.integer)) or layers < 1:
        raise InputError(f"layers: expected a whole number of prism layers >= 1, got {layers!r}")
    extent = float(np.ptp(model.neutral, axis=0).max())
    thickness = as_positive("thickness", thickness)
    if not 0.01 * extent <= thickness <= 0.5 * extent:
        raise InputError(f"thickness: expected a flesh thickness between 1% and 50% of the face's size "
                         f"({0.01 * extent:.3g} to {0.5 * extent:.3g} cm), got {thickness:g} cm")
    missing = [c for c in ("lip_upper_inner", "lip_lower_inner") if c not in model.curves]
    if missing:
        raise InputError(f"{model.source}: the flesh needs the inner lip curves {missing} (where the lips "
                         "have no bone behind them); add them to the model's curves")


def _extrude(model, layers: int, thickness: float, normal_smoothing: int):
    """The prism flesh: ``(X, tets, prism_tets, h, d, used, dropped)`` with the rest vertices
    (skin first, exactly), the tets, each prism's three tets (-1 where dropped), the thickness and
    the extrusion direction per skin vertex, which of the ``(layers + 1) V`` candidate vertices are
    used, and how many tets were dropped as inverted or slivers."""
    x, tri, V = model.neutral, model.triangles, len(model.neutral)
    A = vertex_adjacency(tri, V)
    d = _extrusion_directions(x, tri, A, normal_smoothing)  # outward unit directions
    h = _clamped_thickness(x, A, d, thickness * (0.8 + 0.4 * model.jaw_weights))
    prisms = _prism_tets(tri, V, layers)  # (layers F 3, 4), vertex ids layer V + v
    h, X, vol, bad = _settle_thickness(x, tri, A, d, h, prisms, layers)
    # and, once the thickness is settled, slivers: volume below 1e-4 of the longest edge cubed
    # (a regular tet has 0.118), which would make the elastic stiffness needlessly ill-conditioned
    P = X[prisms]
    longest = np.linalg.norm(P[:, [0, 0, 0, 1, 1, 2]] - P[:, [1, 2, 3, 2, 3, 3]], axis=2).max(axis=1)
    bad |= vol < SLIVER * longest ** 3
    if bad.mean() > 0.005:
        raise InputError(f"could not extrude the flesh: {bad.sum()} tets stay inverted or flat "
                         f"({100 * bad.mean():.1f}%); try a smaller thickness or fewer layers")
    keep = ~bad
    used = np.zeros((layers + 1) * V, bool)
    used[prisms[keep].reshape(-1)] = True
    if not used[:V].all():
        orphan = np.flatnonzero(~used[:V])
        raise InputError(f"{orphan.size} skin vertices lie under no valid flesh tet, first {orphan[:5].tolist()}")
    new_id = np.cumsum(used) - 1
    tets = new_id[prisms[keep]]  # skin vertices keep their ids 0..V-1
    prism_tets = np.where(keep, np.cumsum(keep) - 1, -1).reshape(layers * len(tri), 3)
    X = X[used]
    X[:V] = x  # exactly the skin
    return X, tets, prism_tets, h, d, used, int(bad.sum())


def _constrain(model, used, layers: int, lip_free_radius: float, bone_margin: float):
    """The constrained flesh vertices (on the innermost layer) and their bone (0 cranium, 1 jaw)."""
    x, V = model.neutral, len(model.neutral)
    column = np.flatnonzero(used) % V  # skin vertex above each flesh vertex
    layer_of = np.flatnonzero(used) // V
    mouth = np.concatenate([model.curves[c] for c in ("lip_upper_inner", "lip_lower_inner")])
    near_mouth = cKDTree(x[mouth]).query(x, k=1)[0] < lip_free_radius
    # bone where the skin clearly follows one of them; where the jaw weight is in between (the
    # cheek between maxilla and mandible) the flesh stays free, or opening the jaw would tear
    # the tets that span a cranium-bound and a jaw-bound vertex
    w_col = model.jaw_weights[column]
    on_bone = (w_col <= 0.5 - bone_margin) | (w_col >= 0.5 + bone_margin)
    constrained = np.flatnonzero((layer_of == layers) & ~near_mouth[column] & on_bone)
    return constrained, (w_col[constrained] >= 0.5).astype(np.int64)


def _muscle_specs(muscles, model) -> list[MuscleSpec]:
    if muscles is None:
        muscles = list(MUSCLES)
    specs = []
    for m in muscles:
        if isinstance(m, MuscleSpec):
            specs.append(m)
        elif m in MUSCLES or m in FLOOR_OF_MOUTH:
            specs.append(MUSCLES.get(m) or FLOOR_OF_MOUTH[m])
        else:
            raise UnknownNameError(f"unknown muscle {m!r}; known muscles: {', '.join(WITH_FLOOR_OF_MOUTH)}")
    lm = model.landmarks
    for s in specs:
        for anchor in s.anchors:
            missing = [k for k in anchor if k not in lm]
            if missing:
                raise UnknownNameError(f"muscle {s.name!r} needs landmark(s) {missing} that the model lacks")
            if abs(sum(anchor.values()) - 1.0) > 1e-9:
                raise InputError(f"muscle {s.name!r}: anchor weights must sum to 1, got {anchor}")
        if len(s.anchors) < 2 or s.samples < 2:
            raise InputError(f"muscle {s.name!r} needs at least two anchors and two samples")
    return specs


@dataclass(frozen=True)
class _MuscleBed:
    """What placing a muscle reads: the skin (positions ``x (V, 3)``, triangles, the trimesh of
    them, landmarks), the flesh (rest vertices ``X (N, 3)``, tets, their centroids, which vertices
    are free, prism layers), the full-depth extrusion ``h d (V, 3)`` of each skin vertex, and each
    prism's three tets (``None`` for a general tet mesh)."""

    x: np.ndarray
    tri: np.ndarray
    surface: object
    landmarks: dict
    X: np.ndarray
    tets: np.ndarray
    centroids: np.ndarray
    free: np.ndarray
    layers: int
    extrusion: np.ndarray
    prism_tets: np.ndarray | None


@dataclass(frozen=True)
class _PlacedMuscle:
    """One muscle in the flesh: its tets and their fibre directions, its free vertices ``I_m``, its
    curve points' tets and barycentric coordinates (``C_m^0``), and the curve's rest length."""

    tets: np.ndarray
    fibres: np.ndarray
    vertices: np.ndarray
    curve_tets: np.ndarray
    curve_bary: np.ndarray
    length: float


def _place_muscles(specs, model, anatomy: Anatomy, h, d, prism_tets) -> dict:
    """The muscle fields of ``anatomy`` (:func:`_muscle_table`) for the muscles ``specs`` placed
    from the landmarks of the surface rig ``model``, with the extrusion thickness ``h (V,)`` and
    direction ``d (V, 3)`` and each prism's tets ``prism_tets`` (``None``: a general tet mesh)."""
    bed = _muscle_bed(model, anatomy, h, d, prism_tets)
    placed = [_place_muscle(s, bed) for s in specs]
    return _muscle_table(specs, placed)


def _muscle_bed(model, anatomy: Anatomy, h, d, prism_tets) -> _MuscleBed:
    """The skin and flesh that the muscles are placed in, with the extrusion ``h d``."""
    import trimesh

    x, tri = model.neutral, model.triangles
    free = np.ones(len(anatomy.X), bool)
    free[anatomy.constrained] = False
    return _MuscleBed(x=x, tri=tri, surface=trimesh.Trimesh(x, tri, process=False), landmarks=model.landmarks,
                      X=anatomy.X, tets=anatomy.tets, centroids=anatomy.X[anatomy.tets].mean(axis=1), free=free,
                      layers=anatomy.layers, extrusion=h[:, None] * d, prism_tets=prism_tets)


def _place_muscle(s: MuscleSpec, bed: _MuscleBed) -> _PlacedMuscle:
    """Muscle ``s`` in the flesh: its curve embedded in the tets, the tets within its radius of
    the curve (and the curve's own) with the direction of the nearest curve segment, and its
    free vertices within the radius."""
    ct, cb = _embedded_curve(s, bed)
    C = np.einsum("pa,pad->pd", cb, bed.X[bed.tets[ct]])  # the embedded curve C_m^0
    mt, fibres = _muscle_tets(s, bed, C, ct)
    mv = _muscle_vertices(s, bed, C, mt)
    length = float(np.linalg.norm(np.diff(C, axis=0), axis=1).sum())
    return _PlacedMuscle(tets=mt, fibres=fibres, vertices=mv, curve_tets=ct, curve_bary=cb, length=length)


def _embedded_curve(s: MuscleSpec, bed: _MuscleBed):
    """The tets ``(S,)`` and barycentric coordinates ``(S, 4)`` of muscle ``s``'s curve points:
    the polyline through its anchors sampled evenly by arc length, projected onto the skin and
    pushed into the flesh along the extrusion to the spec's depth fraction."""
    x, lm = bed.x, bed.landmarks
    anchors = np.array([sum(w * x[lm[k]] for k, w in a.items()) for a in s.anchors])  # (A, 3)
    seg = np.linalg.norm(np.diff(anchors, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, arc[-1], s.samples)
    pts = np.stack([np.interp(u, arc, anchors[:, k]) for k in range(3)], axis=1)
    depth = np.interp(u, [0.0, arc[-1]], s.depth)
    inside, tid = _into_the_flesh(bed, pts, depth)
    cand = _candidate_tets(s, bed, depth, tid)
    return locate_points(bed.X, bed.tets, inside, candidates=cand, tol=np.inf)


def _into_the_flesh(bed: _MuscleBed, pts, depth):
    """The points ``pts (S, 3)`` moved onto the skin, then into the flesh by the fraction
    ``depth (S,)`` of the extrusion interpolated over their skin triangle; with those triangles."""
    import trimesh

    closest, _, tid = trimesh.proximity.closest_point(bed.surface, pts)
    beta = trimesh.triangles.points_to_barycentric(bed.surface.triangles[tid], closest)  # (S, 3)
    ext = bed.extrusion[bed.tri[tid]]  # (S, 3, 3) full-depth extrusion at the triangle corners
    return closest - depth[:, None] * np.einsum("sa,sad->sd", beta, ext), tid


def _candidate_tets(s: MuscleSpec, bed: _MuscleBed, depth, tid):
    """The tets to look for each curve point in, ``(S, 3)``: the three tets of the prism at its
    depth in the column of its skin triangle ``tid`` (a collapsed one replaced by another of the
    three; a point a little outside them, where the prism's side quads are warped, moves onto the
    nearest of them); ``None`` for a general tet mesh (the tets with the nearest centroids)."""
    if bed.prism_tets is None:
        return None
    layer = np.minimum((depth * bed.layers).astype(int), bed.layers - 1)
    cand = bed.prism_tets[layer * len(bed.tri) + tid]  # (S, 3), -1 where a tet collapsed
    if np.any(cand.max(axis=1) < 0):
        raise InputError(f"muscle {s.name!r} runs under a part of the skin with no flesh")
    return np.where(cand < 0, cand.max(axis=1, keepdims=True), cand)


def _muscle_tets(s: MuscleSpec, bed: _MuscleBed, C, ct):
    """The muscle's tets, those whose centroid is within its radius of the curve ``C`` and the
    curve points' tets ``ct``, and their fibre directions (the unit tangent of the nearest curve
    segment), ``(T_m,)`` and ``(T_m, 3)``."""
    _, _, dist = closest_on_polyline(bed.centroids, C)
    mt = np.union1d(np.flatnonzero(dist <= s.radius), ct)
    nearest_seg, _, _ = closest_on_polyline(bed.centroids[mt], C)
    tangent = C[1:] - C[:-1]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return mt, tangent[nearest_seg]


def _muscle_vertices(s: MuscleSpec, bed: _MuscleBed, C, mt):
    """The muscle's vertices ``I_m``: the free flesh vertices within its radius of the curve ``C``,
    or on a coarse mesh where there are none, the free vertices of its tets ``mt``."""
    _, _, vd = closest_on_polyline(bed.X, C)
    mv = np.flatnonzero(bed.free & (vd <= s.radius))
    if mv.size == 0:  # a coarse mesh: take the free vertices of the muscle's tets
        mv = np.intersect1d(np.unique(bed.tets[mt]), np.flatnonzero(bed.free))
    if mv.size == 0:
        raise InputError(f"muscle {s.name!r} has no free flesh vertex; increase its radius")
    return mv


def _muscle_table(specs, placed: list[_PlacedMuscle]) -> dict:
    """The muscle fields of an anatomy, ragged lists CSR style: names, tets and fibres, vertices,
    curve tets and barycentric coordinates, the rest length and the length at full contraction."""
    def offsets(parts):
        return np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)

    def stack(parts, shape, dtype=float):
        return np.concatenate(parts).astype(dtype) if parts else np.zeros((0,) + shape, dtype)

    part = {k: [getattr(p, k) for p in placed] for k in ("tets", "fibres", "vertices", "curve_tets", "curve_bary")}
    return MuscleData(
        names=np.array([s.name for s in specs], dtype=str),
        tet_offsets=offsets(part["tets"]),
        tets=stack(part["tets"], (), np.int64),
        fibres=stack(part["fibres"], (3,)),
        vertex_offsets=offsets(part["vertices"]),
        vertices=stack(part["vertices"], (), np.int64),
        curve_offsets=offsets(part["curve_tets"]),
        curve_tets=stack(part["curve_tets"], (), np.int64),
        curve_bary=stack(part["curve_bary"], (4,)),
        rest_length=np.array([p.length for p in placed], dtype=float),
        full_length=np.array([(1.0 - s.contraction) * p.length for s, p in zip(specs, placed)], dtype=float),
    )
