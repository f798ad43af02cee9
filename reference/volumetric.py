"""The volumetric flesh: a bone surface at soft-tissue depths and a tet mesh of the volume between.

The prism builder of :mod:`reference.anatomy` extrudes thin layers under the skin; a real
expression pushes the skin through them (the lips are two thin shells with a gap between, the
mouth corners crack tips).  This builder makes the soft tissue the paper models instead: the
volume between the skin and the bones, with solid lips.

1. **Soft-tissue depth** ``h`` at anatomical landmarks, from the forensic tables of facial
   soft-tissue thickness (De Greef et al. 2006, mean values of adults, rounded; see
   :data:`SOFT_TISSUE_DEPTH`): forehead and brows about 5-6 mm, nasion 6.5 mm, the nose
   3 mm, lips 11-13 mm, chin about 11 mm, cheeks 15-20 mm; harmonic interpolation over the skin
   (a graph Laplace solve with those values fixed) in between.
2. **The bone surface** ``B``: the skin moved inward by ``h`` along smoothed normals, with the
   clamps of the prism builder (no fold where the directions converge, shrunk where a prism
   between skin and bone would invert), everywhere except on **the lips** (the ``lip_upper`` /
   ``lip_lower`` groups, up to the mouth opening), which have no bone behind them.
3. **A closed surface**: the skin, ``B`` (facing inward), a wall along every boundary loop of
   the skin (neck, eyes) down to ``B``, and at the mouth a wall from the skin's mouth opening
   to the rim of ``B``'s hole behind the lips (two loops of different lengths zipped by their
   angle about the mouth's centre), so that each lip is a solid volume from its outer skin to
   its inner skin, closed behind by that wall (the gum side).
4. **TetGen** (Si 2015) tetrahedralises it as a piecewise linear complex with its quality
   bounds (radius-edge ratio, minimum dihedral angle) and a maximum tet volume (the resolution),
   preserving the input surface (``-Y``): the first ``V`` flesh vertices are the skin vertices in
   order, as everywhere in the project, and no Steiner point lands on the skin.  Why TetGen: it
   keeps the skin's vertices and triangles exactly (fTetWild, the robust alternative, remeshes
   the surface), it is fast (the ICT flesh in seconds) and reports self-intersections instead of
   meshing them.  Its licence is the AGPL (the Python wrapper ``tetgen`` is MIT): an optional
   dependency here, installed by the ``volumetric`` extra, never bundled.
5. **Bones and muscles** as in the prism builder: ``B``'s vertices are constrained to the cranium
   or the jaw by the skin's jaw weight (free in the cheek band between, except below the chin,
   the floor of the mouth, where they follow a blend of the two bones), the volume jaw weights
   come from a Laplace solve, the muscles are placed from landmarks at depth fractions of ``h``.

References
----------
De Greef, Claes, Vandermeulen, Mollemans, Suetens, Willems. Large-scale in-vivo Caucasian facial
soft tissue thickness database for craniofacial reconstruction. Forensic Sci. Int. 159S, 2006.
Si. TetGen, a Delaunay-based quality tetrahedral mesh generator. ACM TOMS 41(2), 2015.
"""

from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass

import numpy as np

from . import io
from .anatomy import Anatomy
from .builder import (
    _check_surface,
    _clamped_thickness,
    _extrusion_directions,
    _muscle_specs,
    _place_muscles,
    _prism_tets,
    _settle_thickness,
)
from .errors import InputError, UnknownNameError, as_positive
from .geometry import boundary_loops, graph_laplacian, self_intersections, vertex_adjacency
from .poisson import DirichletSolver

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["SOFT_TISSUE_DEPTH", "soft_tissue_depth", "VolumetricOptions", "build_volumetric", "require_tetgen",
           "INSTALL"]

INSTALL = 'pip install -e ".[volumetric]"'
"""The command that installs the optional extra this module needs (TetGen's Python wrapper)."""


def require_tetgen():
    """TetGen's Python wrapper (the ``tetgen`` package, the ``volumetric`` extra), imported.

    Raises
    ------
    ImportError
        Without it: one line that names the install command (a lesson or the command line
        shows that line, not a traceback)."""
    try:
        import tetgen
    except ImportError as err:
        raise ImportError(f"the volumetric flesh needs TetGen's Python wrapper, an optional extra: {INSTALL} "
                          "(or pip install tetgen)") from err
    return tetgen

# Soft-tissue depth (cm) at points given as affine combinations of the project's named
# landmarks, after the adult means of De Greef et al. 2006 (rounded; the paper reports 52
# points by sex, age and BMI): supraorbital 6 mm, glabella/nasion 6.5, mid-nasal 3 (the nose
# here is flesh over cartilage), mid-philtrum 12, labrale superius 12, labrale inferius 13,
# chin (pogonion) 11, menton 8, infraorbital 7, lateral orbit 6, zygomatic 8, cheek (supra-M2,
# mid-masseter) 18-20, mental eminence 11, gonion 14, mid-mandible 11, forehead 5.5.
SOFT_TISSUE_DEPTH = {
    "forehead_L": ({"brow_inner_L": 1.7, "eye_inner_L": -0.7}, 0.55),
    "forehead_R": ({"brow_inner_R": 1.7, "eye_inner_R": -0.7}, 0.55),
    "brow_inner_L": ({"brow_inner_L": 1.0}, 0.6), "brow_inner_R": ({"brow_inner_R": 1.0}, 0.6),
    "brow_outer_L": ({"brow_outer_L": 1.0}, 0.6), "brow_outer_R": ({"brow_outer_R": 1.0}, 0.6),
    "nasion": ({"nasion": 1.0}, 0.65),
    "nose_tip": ({"nose_tip": 1.0}, 0.3),
    "subnasale": ({"subnasale": 1.0}, 1.2),
    "eye_outer_L": ({"eye_outer_L": 1.0}, 0.6), "eye_outer_R": ({"eye_outer_R": 1.0}, 0.6),
    "infraorbital_L": ({"eye_inner_L": 0.5, "eye_outer_L": 0.5, "mouth_corner_L": 0.25, "nose_tip": -0.25}, 0.7),
    "infraorbital_R": ({"eye_inner_R": 0.5, "eye_outer_R": 0.5, "mouth_corner_R": 0.25, "nose_tip": -0.25}, 0.7),
    "cheek_L": ({"eye_outer_L": 0.7, "mouth_corner_L": 0.6, "nose_tip": -0.3}, 1.8),
    "cheek_R": ({"eye_outer_R": 0.7, "mouth_corner_R": 0.6, "nose_tip": -0.3}, 1.8),
    "upper_lip_top": ({"upper_lip_top": 1.0}, 1.2),
    "lower_lip_bottom": ({"lower_lip_bottom": 1.0}, 1.3),
    "mouth_corner_L": ({"mouth_corner_L": 1.0}, 1.2), "mouth_corner_R": ({"mouth_corner_R": 1.0}, 1.2),
    "chin": ({"chin": 1.0}, 1.1),
    "mental_L": ({"chin": 0.6, "mouth_corner_L": 0.4}, 1.1), "mental_R": ({"chin": 0.6, "mouth_corner_R": 0.4}, 1.1),
}


def soft_tissue_depth(model: io.FaceModel, table: dict = SOFT_TISSUE_DEPTH) -> np.ndarray:
    """The soft-tissue depth (cm) under every skin vertex, shape (V,): the table's values at the
    skin vertices nearest its points, interpolated harmonically over the skin's edge graph."""
    x, tri, V = model.neutral, model.triangles, len(model.neutral)
    lm = model.landmarks
    fixed, values = [], []
    for name, (anchor, depth) in table.items():
        missing = [k for k in anchor if k not in lm]
        if missing:
            raise UnknownNameError(f"soft-tissue depth point {name!r} needs landmark(s) {missing} that the model lacks")
        p = sum(w * x[lm[k]] for k, w in anchor.items())
        fixed.append(int(np.argmin(np.linalg.norm(x - p, axis=1))))
        values.append(depth)
    fixed, first = np.unique(fixed, return_index=True)
    values = np.asarray(values)[first]
    return DirichletSolver(graph_laplacian(tri, V), fixed).solve(values)  # harmonic between the points


def _zip_loops(a: np.ndarray, b: np.ndarray, xa: np.ndarray, xb: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Triangles of the strip between two closed loops (vertex ids ``a``, ``b`` at ``xa``, ``xb``),
    both star-shaped about ``centre`` seen from the front: each is made anticlockwise in the
    xy-plane, its vertices get their angle about the centre, and the strip steps along whichever
    loop's next vertex comes first in angle (a merge of the two sorted angle lists)."""
    def anticlockwise(loop, xl):
        area = np.sum(xl[:, 0] * np.roll(xl[:, 1], -1) - np.roll(xl[:, 0], -1) * xl[:, 1])
        return (loop, xl) if area > 0 else (loop[::-1], xl[::-1])

    a, xa = anticlockwise(a, xa)
    b, xb = anticlockwise(b, xb)
    angle = lambda xl: np.arctan2(xl[:, 1] - centre[1], xl[:, 0] - centre[0])
    a0 = angle(xa)[0]
    k0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (angle(xb) - a0))))))
    b, xb = np.roll(b, -k0), np.roll(xb, -k0, axis=0)
    ta = (angle(xa) - a0) % (2 * np.pi)
    tb = (angle(xb) - a0) % (2 * np.pi)
    tb[0] = tb[0] - 2 * np.pi if tb[0] > np.pi else tb[0]
    na, nb = len(a), len(b)
    pos = np.concatenate([np.append(ta[1:], 2 * np.pi), np.append(tb[1:], tb[0] + 2 * np.pi)])
    step_a = np.concatenate([np.ones(na, bool), np.zeros(nb, bool)])[np.argsort(pos, kind="stable")]
    i = np.concatenate([[0], np.cumsum(step_a)])[:-1]  # position on each loop before each step
    j = np.concatenate([[0], np.cumsum(~step_a)])[:-1]
    return np.where(step_a[:, None],
                    np.stack([a[i % na], a[(i + 1) % na], b[j % nb]], axis=1),
                    np.stack([a[i % na], b[(j + 1) % nb], b[j % nb]], axis=1))


def _clear_of_the_skin(x, tri, bone_tri, A, d, h, rounds: int = 30) -> np.ndarray:
    """Shrink the depth where the bone surface ``x - h d`` cuts the skin or itself.

    Offsets of a folded skin (nostrils, eye corners) can pass through the skin's other side or
    through each other; the triangle pairs that intersect (:func:`reference.geometry.self_intersections`
    on the skin and the bone surface together) are found, and the depth at the bone triangles'
    vertices and their neighbours shrinks by 30%, until none is left.
    """
    V = len(x)
    faces = np.concatenate([tri, bone_tri + V])
    h = h.copy()
    for k in range(rounds):
        i, j = self_intersections(np.concatenate([x, x - h[:, None] * d]), faces)
        pair = np.concatenate([i, j])
        bone = pair[pair >= len(tri)] - len(tri)
        if bone.size == 0:
            return h
        v = np.unique(bone_tri[bone])
        v = np.unique(np.concatenate([v, A[v].indices]))  # and their neighbours
        h[v] *= 0.7
        log.info(f"  the bone surface cuts the skin or itself at {np.unique(bone).size} triangles: "
            f"depth shrunk at {v.size} vertices")
    raise InputError(f"the bone surface still cuts the skin or itself after {rounds} rounds of shrinking the depth")


@dataclass(frozen=True, kw_only=True)
class VolumetricOptions:
    """How :func:`build_volumetric` meshes the flesh and holds its bone surface: TetGen's
    switches, the depths, the bone's margins and the floor of the mouth, checked once when made.

    Attributes
    ----------
    max_volume : float
        The resolution: TetGen's largest tet volume (cm^3) inside the flesh, a finite number
        > 0 (TetGen reads another value as an unknown switch and meshes with no bound).
    radius_edge, min_dihedral : float
        TetGen's quality bounds for the tets it makes (the tets at the preserved skin may be
        worse: the result's ``quality`` reports what was reached); finite numbers > 0.
    max_dihedral : float
        The largest dihedral angle (degrees) TetGen's mesh optimisation aims below (its ``-o/``
        switch; TetGen's own default is 177), a finite number > 0.  Flat tets ("slivers") have
        dihedral angles near 0 and 180 degrees; at 160 the ICT flesh has 109 tets with an angle
        under 3 degrees instead of 1045, which are the tets that flatten first at the mouth corners.
    depth_scale : float
        Multiplies the soft-tissue depths; a finite number > 0 (at 0 the bone surface would lie on
        the skin, with no volume between to mesh).
    bone_margin : float
        The bone surface is constrained to the cranium where the skin's jaw weight above it is at
        most ``0.5 - bone_margin``, to the jaw where it is at least ``0.5 + bone_margin``, and
        left free in the band between (the cheeks beside the mouth, whose inside slides over the
        teeth), except for the floor (``hung_floor``); a finite number >= 0.
    normal_smoothing : int
        The smoothing iterations of the skin's vertex normals, along which the bone surface lies
        under the skin; an integer >= 0.
    hung_floor : bool
        Below the chin (lower than the ``chin`` landmark, +y up), the band's bone surface is the
        floor of the mouth, which hangs from the mandible to the hyoid and moves partly with the
        jaw: there each bone vertex is carried by both bones, its share of the jaw's motion the
        skin's jaw weight above it (:attr:`reference.anatomy.Anatomy.bone`).  False leaves it
        free like the rest of the band (the skin under the chin then hangs between the two bones
        when the jaw opens).
    """

    max_volume: float = 0.05
    radius_edge: float = 1.6
    min_dihedral: float = 10.0
    max_dihedral: float = 160.0
    depth_scale: float = 1.0
    bone_margin: float = 0.3
    normal_smoothing: int = 10
    hung_floor: bool = True

    def __post_init__(self):
        for name in ("max_volume", "radius_edge", "min_dihedral", "max_dihedral", "depth_scale"):
            as_positive(f"VolumetricOptions.{name}", getattr(self, name))
        as_positive("VolumetricOptions.bone_margin", self.bone_margin, allow_zero=True)
        n = self.normal_smoothing
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise InputError(f"VolumetricOptions.normal_smoothing: expected an integer >= 0, got {n!r}")
        if not isinstance(self.hung_floor, (bool, np.bool_)):
            raise InputError(f"VolumetricOptions.hung_floor: expected True or False, got {self.hung_floor!r}")


def build_volumetric(model: io.FaceModel, options: VolumetricOptions | None = None, muscles=None) -> Anatomy:
    """Build the volumetric anatomy of a surface rig (see the module docstring).

    Parameters
    ----------
    model : reference.io.FaceModel
        A surface rig with ``lip_upper`` / ``lip_lower`` vertex groups and the landmarks of
        :data:`SOFT_TISSUE_DEPTH`.
    options : VolumetricOptions, optional
        TetGen's resolution and quality bounds, the depths, the bone's margins and the floor of
        the mouth (default ``VolumetricOptions()``).
    muscles : sequence of str or MuscleSpec, optional
        The muscles to place (:func:`reference.builder.build`'s; default: all of
        :data:`reference.builder.MUSCLES`).

    Raises
    ------
    ImportError
        Without the optional ``tetgen`` package (:func:`require_tetgen`).
    ValueError
        A surface that TetGen cannot mesh (it names the reason, such as self-intersections), or
        ``options`` that are not a :class:`VolumetricOptions` (refused before any work; a bad
        field is refused when the record is made).
    """
    o = VolumetricOptions() if options is None else options
    if not isinstance(o, VolumetricOptions):
        raise InputError(f"options: expected a VolumetricOptions, got {type(o).__name__}")
    max_volume, depth_scale = float(o.max_volume), float(o.depth_scale)
    tetgen = require_tetgen()
    _check_surface(model)
    specs = _muscle_specs(muscles, model)
    _check_skin(model)
    log.info("soft-tissue depths from the forensic table, and the bone surface")
    bone = _bone_surface(model, depth_scale, o.normal_smoothing)
    points, faces = _closed_surface(model, bone)
    switches = f"pq{o.radius_edge}/{o.min_dihedral}a{max_volume}o/{o.max_dihedral}YQ"
    X, tets = _tetrahedralise(tetgen, model, points, faces, switches)
    log.info("constraining the bone surface to cranium and jaw")
    constrained, carried = _constrain_bone(model, bone, o.bone_margin, o.hung_floor)
    anatomy = Anatomy(X, tets, len(model.neutral), constrained, carried, np.zeros(len(X)),
                      np.asarray(model.jaw_pivot, float), None, 0)
    log.info("volume skinning weights (Laplace solve from the skin, Sec. 8.1)")
    anatomy.jaw_weights = np.clip(anatomy.poisson_solver.solve(model.jaw_weights), 0.0, 1.0)
    log.info(f"placing {len(specs)} muscles from landmarks")
    h_lips = np.where(bone.lips, bone.wanted, bone.h)  # the lips have no bone: their muscles sit at the wanted depth
    anatomy.muscles = _place_muscles(specs, model, anatomy, h_lips, bone.d, None)
    return anatomy


@dataclass(frozen=True)
class _BoneSurface:
    """The bone surface under the skin: the extrusion direction ``d (V, 3)`` of each skin vertex,
    the wanted depth (the clamped table's) and the depth reached ``h`` (settled, clear of the
    skin), both ``(V,)``, the lip vertices (no bone behind them), the skin vertices with a bone
    vertex below, the bone triangles (in skin vertex ids), each skin vertex's bone vertex id
    (``V + k``, -1 for none) and the bone vertices ``x - h d`` of those that have one."""

    d: np.ndarray
    wanted: np.ndarray
    h: np.ndarray
    lips: np.ndarray
    on_bone: np.ndarray
    tri: np.ndarray
    id: np.ndarray
    Y: np.ndarray


def _check_skin(model: io.FaceModel) -> None:
    """That the skin has the lip groups and does not cut itself (a volume cannot be meshed inside)."""
    if not {"lip_upper", "lip_lower"} <= set(model.groups):
        raise InputError(f"{model.source}: the volumetric flesh needs the 'lip_upper' and 'lip_lower' vertex groups")
    x, tri = model.neutral, model.triangles
    i, _ = self_intersections(x, tri)
    if i.size:
        where = np.round(x[tri[i[0]]].mean(axis=0), 2).tolist()
        raise InputError(f"{model.source}: the skin cuts itself at {i.size} pairs of triangles, first near {where} "
                         "cm (lips pressed into each other?); a volume cannot be meshed inside it: repair it "
                         "first, for example with reference.geometry.untangle")


def _bone_surface(model: io.FaceModel, depth_scale: float, normal_smoothing: int) -> _BoneSurface:
    """The bone surface: every skin triangle with no lip vertex, moved inward along the extrusion
    directions by the soft-tissue depth (times ``depth_scale``), clamped, settled so that no prism
    between skin and bone inverts, and shrunk until it cuts neither the skin nor itself."""
    x, tri, V = model.neutral, model.triangles, len(model.neutral)
    A = vertex_adjacency(tri, V)
    d = _extrusion_directions(x, tri, A, normal_smoothing)
    wanted = _clamped_thickness(x, A, d, depth_scale * soft_tissue_depth(model))
    h, _, _, _ = _settle_thickness(x, tri, A, d, wanted, _prism_tets(tri, V, 1), 1)
    lips = np.zeros(V, bool)
    lips[np.concatenate([model.groups["lip_upper"], model.groups["lip_lower"]])] = True
    on_bone = np.zeros(V, bool)
    bone_tri = tri[~lips[tri].any(axis=1)]
    on_bone[bone_tri.reshape(-1)] = True
    bone_id = np.full(V, -1)
    bone_id[on_bone] = V + np.arange(on_bone.sum())
    h = _clear_of_the_skin(x, tri, bone_tri, A, d, h)
    return _BoneSurface(d=d, wanted=wanted, h=h, lips=lips, on_bone=on_bone, tri=bone_tri, id=bone_id,
                        Y=(x - h[:, None] * d)[on_bone])


def _closed_surface(model: io.FaceModel, bone: _BoneSurface):
    """The boundary of the flesh, ``(points, faces)``: the skin and the bone vertices, and the
    skin's triangles, the bone's (reversed), a wall down to the bone along every boundary loop of
    the skin but the mouth's, and the mouth's wall behind the lips; checked not to cut itself."""
    x, tri = model.neutral, model.triangles
    skin_loops = boundary_loops(tri)
    mouth_centre = x[bone.lips].mean(axis=0)
    mouth = min(range(len(skin_loops)), key=lambda k: np.linalg.norm(x[skin_loops[k]] - mouth_centre, axis=1).min())
    walls = [loop for k, loop in enumerate(skin_loops) if k != mouth]
    faces = np.concatenate([tri, bone.id[bone.tri[:, ::-1]], *_loop_walls(model, bone, walls),
                            _mouth_wall(model, bone, walls, skin_loops[mouth], mouth_centre)])
    points = np.concatenate([x, bone.Y])
    _check_closed_surface(model, bone, points, faces)
    return points, faces


def _loop_walls(model: io.FaceModel, bone: _BoneSurface, walls: list) -> list:
    """The triangles of the wall from each skin boundary loop in ``walls`` down to the bone
    surface, two per loop edge, directed as in the skin triangles."""
    faces = []
    for loop in walls:
        if not bone.on_bone[loop].all():
            raise InputError(f"{model.source}: a boundary loop of the skin touches the lips; the volumetric "
                             "flesh needs the lips to end at the mouth opening")
        a, b = loop, np.roll(loop, -1)  # directed as in the skin triangles
        faces += [np.stack([b, a, bone.id[a]], 1), np.stack([b, bone.id[a], bone.id[b]], 1)]
    return faces


def _mouth_wall(model: io.FaceModel, bone: _BoneSurface, walls: list, m_loop, mouth_centre) -> np.ndarray:
    """The triangles of the wall from the skin's mouth opening ``m_loop`` to the rim of the bone
    surface's hole behind the lips (its boundary loop that is none of the skin ``walls``' bottoms)."""
    x = model.neutral
    skin_walls = {frozenset(bone.id[l].tolist()) for l in walls}
    holes = [l for l in boundary_loops(bone.tri) if frozenset(bone.id[l].tolist()) not in skin_walls]
    if len(holes) != 1:
        raise InputError(f"{model.source}: expected one hole in the bone surface behind the lips, found {len(holes)}")
    rim = holes[0]
    return _zip_loops(m_loop, bone.id[rim], x[m_loop], x[rim], mouth_centre)


def _check_closed_surface(model: io.FaceModel, bone: _BoneSurface, points, faces) -> None:
    """That the flesh's boundary (``points``, ``faces``: skin, bone, walls) does not cut itself."""
    i, j = self_intersections(points, faces)
    if i.size:
        n_skin, n_bone = len(model.triangles), len(bone.tri)
        part = np.where(i < n_skin, "skin", np.where(i < n_skin + n_bone, "bone surface", "walls"))
        kinds, counts = np.unique(part, return_counts=True)
        where = np.round(points[faces[i[0]]].mean(axis=0), 2).tolist()
        raise InputError(f"{model.source}: the flesh's boundary cuts itself at {i.size} pairs of triangles "
                         f"({', '.join(f'{n} on the {k}' for k, n in zip(kinds, counts))}), first near {where} cm; "
                         "try a smaller depth_scale")


def _tetrahedralise(tetgen, model: io.FaceModel, points, faces, switches: str):
    """TetGen's tets of the volume inside ``faces``, ``(X, tets)``: its nodes (the surface
    ``points`` first, unmoved) and its tets, each wound to a positive volume."""
    log.info(f"TetGen: {len(points)} surface points, {len(faces)} triangles")
    try:
        nodes, elems = tetgen.TetGen(points, faces).tetrahedralize(switches=switches)[:2]
    except RuntimeError as err:
        raise InputError(f"{model.source}: TetGen could not mesh the flesh ({err})") from err
    if len(nodes) < len(points) or np.abs(nodes[:len(points)] - points).max() > 1e-9:
        raise InputError("TetGen moved or dropped surface points; the skin embedding would break")
    tets = np.asarray(elems, dtype=np.int64)
    D = nodes[tets[:, 1:]] - nodes[tets[:, :1]]
    neg = np.linalg.det(D) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return np.asarray(nodes, dtype=float), tets


def _constrain_bone(model: io.FaceModel, bone: _BoneSurface, bone_margin: float, hung_floor: bool):
    """The constrained flesh vertices (bone vertices where the skin's jaw weight above is at most
    ``0.5 - bone_margin`` or at least ``0.5 + bone_margin``, and with ``hung_floor`` those of the
    band below the chin) and their bone (0 cranium, 1 jaw; the floor's: the skin's jaw weight)."""
    x, w = model.neutral, model.jaw_weights
    column = np.flatnonzero(bone.on_bone)  # skin vertex above each bone vertex
    bone_ok = (w[column] <= 0.5 - bone_margin) | (w[column] >= 0.5 + bone_margin)
    carried = (w[column] >= 0.5).astype(float)
    if hung_floor:
        floor = ~bone_ok & (x[column, 1] < x[model.landmarks["chin"], 1])
        carried[floor] = w[column[floor]]
        bone_ok |= floor
        log.info(f"  the floor of the mouth: {floor.sum()} bone vertices below the chin carried by both bones")
    return bone.id[column[bone_ok]], carried[bone_ok]
