"""A real rig: the ICT Face Model Light as a hybrid rig of this project.

The ICT-FaceKit light model (USC ICT, MIT licence; ``../shared/ict_face/ict_face.npz`` holds its
face area) is an artist/scan-made FACS rig in ARKit's naming, with no jaw joint and no vertex
groups.  :func:`from_ict` converts it to a model of this project:

* **the jaw**: a 6-DOF joint, skinning weights and residual jaw shapes estimated from its
  ``jawOpen``, ``jawLeft``, ``jawRight`` and ``jawForward`` shapes (:mod:`reference.jaw`); each
  jaw shape ``k`` is then the pose ``(b = e_k, j = j_k)`` of the hybrid rig, and the poses are
  stored with the model (``blendshape_jaw``) so that :func:`controls` turns ICT weights into
  ``(b, j)``;
* **landmarks and contours** from its Multi-PIE 68 landmarks (:data:`MP68_NAMES`,
  :data:`MP68_CURVES`);
* **the lips** (the ``lip_upper`` / ``lip_lower`` vertex groups, for lip contact and the mouth
  region): :func:`lip_groups`, from the lip contours and the mouth's boundary loop;
* **held-out expressions**: ``hold_out`` leaves shapes out of the rig (a test of a model on
  expressions its basis does not contain); :func:`expression` gives the original shape of any
  of the 45, to use as a target.

Units: centimetres, +y up, +z out of the face (as the source).
"""

from __future__ import annotations

import difflib
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from . import geometry, io
from .errors import InputError, UnknownNameError
from .jaw import JAW_SHAPES, estimate_jaw

__all__ = ["MP68_NAMES", "MP68_CURVES", "SKIN_ALBEDO", "load_source", "from_ict", "expression", "controls", "jaw_range",
           "lip_groups", "read_obj", "convert_facekit"]

# Multi-PIE 68-point landmark indices -> the names this project uses (image left = subject right).
MP68_NAMES = {
    8: "chin", 17: "brow_outer_R", 21: "brow_inner_R", 22: "brow_inner_L", 26: "brow_outer_L",
    27: "nasion", 30: "nose_tip", 33: "subnasale", 36: "eye_outer_R", 39: "eye_inner_R",
    42: "eye_inner_L", 45: "eye_outer_L", 48: "mouth_corner_R", 51: "upper_lip_top",
    54: "mouth_corner_L", 57: "lower_lip_bottom", 62: "upper_lip_mid", 66: "lower_lip_mid",
}
MP68_CURVES = {
    "lip_upper_outer": range(48, 55), "lip_lower_outer": [54, 55, 56, 57, 58, 59, 48],
    "lip_upper_inner": [48, 60, 61, 62, 63, 64, 54], "lip_lower_inner": [54, 64, 65, 66, 67, 60, 48],
    "eye_upper_R": [36, 37, 38, 39], "eye_lower_R": [39, 40, 41, 36],
    "eye_upper_L": [42, 43, 44, 45], "eye_lower_L": [45, 46, 47, 42],
}
SKIN_ALBEDO = (0.80, 0.60, 0.50)
_FIELDS = ("neutral", "triangles", "uv", "expression_names", "deltas", "landmarks_multipie68")


def load_source(path) -> dict:
    """The arrays of an ICT npz file (checked for the fields the converter reads)."""
    path = Path(path)
    if not path.is_file():
        raise io.ModelFormatError(f"ICT model file {path} does not exist (pass the path of ict_face.npz)")
    try:
        with np.load(path, allow_pickle=False) as d:
            src = {k: d[k] for k in d.files}
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise io.ModelFormatError(f"{path}: not a readable npz file ({type(err).__name__}: {err})") from err
    missing = [k for k in _FIELDS if k not in src]
    if missing:
        raise io.ModelFormatError(f"{path}: ICT field(s) {missing} missing")
    _check_source(src, path)
    return src


def _check_source(src: dict, path) -> None:
    """The ICT fields' dtypes and shapes (a neutral of V vertices, one ``(V, 3)`` delta per
    expression name), indices in range and finite positions, so that a bad file is refused by
    file and field here, before the conversion's first use of it (the lip-corner untangling of
    a neutral with a NaN, the jaw estimate of an expression with one)."""
    def fail(msg):
        raise io.ModelFormatError(f"{path}: {msg}")

    def field(key, kinds, shape, spec):
        a = np.asarray(src[key])
        if a.dtype.kind not in kinds:
            want = {"U": "strings", "fiu": "numbers", "iu": "integer vertex indices"}[kinds]
            fail(f"field {key!r} has dtype {a.dtype}, expected {want}")
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
            fail(f"field {key!r} has shape {a.shape}, expected {spec}")
        return a

    neutral = field("neutral", "fiu", (None, 3), "(V, 3)")
    V = len(neutral)
    if V < 3:
        fail(f"field 'neutral' has {V} vertices; a face needs at least 3")
    names = field("expression_names", "U", (None,), "(K,)").tolist()
    K = len(names)
    field("triangles", "iu", (None, 3), "(F, 3)")
    field("uv", "fiu", (V, 2), f"(V, 2) with V = {V} from 'neutral'")
    deltas = field("deltas", "fiu", (K, V, 3),
                   f"(K, V, 3) with K = {K} from 'expression_names' and V = {V} from 'neutral'")
    field("landmarks_multipie68", "iu", (68,), "(68,)")
    for key in ("triangles", "landmarks_multipie68"):
        a = np.asarray(src[key])
        if a.size and (a.min() < 0 or a.max() >= V):
            fail(f"field {key!r} has vertex indices outside [0, {V}): min {a.min()}, max {a.max()}")
    unique, count = np.unique(np.asarray(names, dtype=str), return_counts=True)
    repeated = unique[count > 1].tolist()
    if repeated:
        fail(f"field 'expression_names' repeats {repeated}")
    for key in ("neutral", "uv", "upper_teeth", "lower_teeth"):
        if key not in src:
            continue
        a = field(key, "fiu", (None, 3), "(n, 3)") if key.endswith("teeth") else np.asarray(src[key])
        bad = np.argwhere(~np.isfinite(a))
        if bad.size:
            fail(f"field {key!r} has a non-finite value (NaN or inf) at vertex {int(bad[0, 0])}")
    bad = np.argwhere(~np.isfinite(deltas))
    if bad.size:
        k, v = int(bad[0, 0]), int(bad[0, 1])
        fail(f"field 'deltas' has a non-finite value (NaN or inf) in expression {names[k]!r} (index {k}), "
             f"at vertex {v}")


def read_obj(path) -> tuple[np.ndarray, list, np.ndarray, list]:
    """The vertices, polygons (vertex indices), texture coordinates and polygons' texture indices
    of a Wavefront OBJ file, in file order (no merging or reordering, unlike most mesh loaders:
    a rig's shapes are matched by vertex order)."""
    v, vt, faces, ftex = [], [], [], []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                v.append(line.split()[1:4])
            elif line.startswith("vt "):
                vt.append(line.split()[1:3])
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                faces.append([int(c[0]) - 1 for c in corners])
                ftex.append([int(c[1]) - 1 if len(c) > 1 and c[1] else -1 for c in corners])
    return np.array(v, dtype=float), faces, np.array(vt, dtype=float).reshape(-1, 2), ftex


def convert_facekit(folder, out, landmarks=None, face_vertices: int = 9409) -> Path:
    """Make an ``ict_face.npz`` (the file :func:`from_ict` reads) from the original ICT-FaceKit
    folder of OBJ files, for users who have it (it has more expressions than the shipped file,
    among them ``mouthPucker`` and ``mouthFunnel``).

    Parameters
    ----------
    folder : path
        ``FaceXModel/`` of ICT-FaceKit: ``generic_neutral_mesh.obj`` and one OBJ per expression
        (ARKit names); ``identity*.obj`` files are ignored.
    out : path
        Where to write the npz.
    landmarks : sequence of 68 ints, optional
        The Multi-PIE 68 landmark vertices; default those of the shipped file in
        ``../shared/ict_face`` (same topology), if it is there.
    face_vertices : int
        The face area is the first this many vertices (the polygons that use only them are kept,
        fan-triangulated).
    """
    folder, out = Path(folder), Path(out)
    neutral_path = folder / "generic_neutral_mesh.obj"
    if not neutral_path.is_file():
        raise io.ModelFormatError(f"{folder} has no generic_neutral_mesh.obj (is it ICT-FaceKit's FaceXModel folder?)")
    if landmarks is None:
        shipped = Path(__file__).resolve().parents[2] / "shared" / "ict_face" / "ict_face.npz"
        if not shipped.is_file():
            raise InputError("convert_facekit: pass the 68 landmark vertex indices (landmarks=...)")
        landmarks = load_source(shipped)["landmarks_multipie68"]
    landmarks = np.asarray(landmarks, dtype=np.int32)
    if landmarks.shape != (68,) or landmarks.min() < 0 or landmarks.max() >= face_vertices:
        raise InputError(f"landmarks must be 68 vertex indices below {face_vertices}, got shape {landmarks.shape}")
    v, faces, vt, ftex = read_obj(neutral_path)
    if len(v) < face_vertices:
        raise io.ModelFormatError(f"{neutral_path} has {len(v)} vertices, fewer than the face area's {face_vertices}")
    # fan-triangulate the polygons that use only face-area vertices, grouped by their length
    length = np.array([len(p) for p in faces])
    keep = np.array([max(p) < face_vertices for p in faces])
    tri = []
    for L in np.unique(length[keep]):  # a few lengths (triangles, quads)
        P = np.array([faces[i] for i in np.flatnonzero(keep & (length == L))])  # (n, L)
        tri.append(np.stack([np.repeat(P[:, :1], L - 2, 1), P[:, 1:-1], P[:, 2:]], axis=2).reshape(-1, 3))
    tri = np.concatenate(tri) if tri else np.zeros((0, 3), int)
    # texture coordinates: the first one seen for each vertex, in file order
    corners = np.concatenate([faces[i] for i in np.flatnonzero(keep)])
    tex = np.concatenate([ftex[i] for i in np.flatnonzero(keep)])
    corners, tex = corners[tex >= 0], tex[tex >= 0]
    uv = np.zeros((face_vertices, 2))
    first_vertex, first = np.unique(corners, return_index=True)
    uv[first_vertex] = vt[tex[first]]
    names, deltas = [], []
    for path in sorted(folder.glob("*.obj")):
        if path.name == neutral_path.name or path.stem.startswith("identity"):
            continue
        shape = read_obj(path)[0]
        if len(shape) != len(v):
            raise io.ModelFormatError(f"{path} has {len(shape)} vertices, the neutral {len(v)}")
        names.append(path.stem)
        deltas.append((shape - v)[:face_vertices])
    if not names:
        raise io.ModelFormatError(f"{folder} holds no expression OBJ files")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, neutral=v[:face_vertices], triangles=np.array(tri, dtype=np.int32), uv=uv,
                        expression_names=np.array(names), deltas=np.array(deltas, dtype=np.float32),
                        landmarks_multipie68=landmarks)
    return out


def finite_number(what: str, value) -> float:
    """``value`` as a float, or an :class:`InputError` naming ``what`` when it is not a finite
    real number (a NaN weight would otherwise reach every vertex of the surface)."""
    try:
        ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and np.isfinite(float(value))
    except OverflowError:  # an int beyond the floats
        ok = False
    if not ok:
        raise InputError(f"{what}: expected a finite number, got {value!r}")
    return float(value)


def some_names(known, name: str, count: int = 8) -> str:
    """A few of the ``known`` names to show beside the unknown ``name``: the ones nearest in
    spelling first (a typo's likely meaning), then others, and how many there are in all."""
    known = [str(k) for k in known]
    if not known:
        return "none"
    near = difflib.get_close_matches(str(name), known, n=3, cutoff=0.6)
    shown = near + [k for k in known if k not in near][:max(0, count - len(near))]
    return ", ".join(shown) + (f", ... ({len(known)} in all)" if len(known) > len(shown) else "")


def expression(path, name: str, weight: float = 1.0) -> np.ndarray:
    """The original ICT surface of one expression at ``weight``, shape (V, 3): the neutral plus
    ``weight`` times its delta (a target, whether or not the converted rig holds the shape).

    ``name`` may join expressions with ``+`` (``"mouthClose+jawOpen"``): the neutral plus
    ``weight`` times the sum of their deltas, as the ICT model combines them."""
    weight = finite_number(f"the weight of expression {name!r}", weight)
    src = load_source(path)
    names = [str(n) for n in src["expression_names"]]
    parts = str(name).split("+")
    unknown = [p for p in parts if p not in names]
    if unknown:
        raise UnknownNameError(f"ICT has no expression {', '.join(map(repr, unknown))} (in {name!r}); "
                               f"it has {some_names(names, unknown[0])}")
    delta = sum(src["deltas"][names.index(p)].astype(float) for p in parts)
    return src["neutral"].astype(float) + weight * delta


def controls(model: io.FaceModel, **weights: float) -> tuple[np.ndarray, np.ndarray]:
    """``(b, j)`` of the hybrid rig for ICT-style weights by name: ``b`` the weights, ``j`` the sum
    of each jaw shape's pose times its weight (exact for one jaw shape at weight 1; a rotation
    is not linear in its weight, so half a ``jawOpen`` differs from half the shape by the chord's
    sag, about 1.5 mm at the chin)."""
    names = [str(n) for n in model.blendshape_names]
    poses = model.arrays.get("blendshape_jaw", np.zeros((len(names), 6)))
    b = np.zeros(len(names))
    for name, value in weights.items():
        if name not in names:
            raise UnknownNameError(f"unknown blendshape {name!r}; the rig has {some_names(names, name)}")
        b[names.index(name)] = finite_number(f"the weight of blendshape {name!r}", value)
    return b, b @ poses


def jaw_range(model: io.FaceModel) -> tuple[np.ndarray, np.ndarray]:
    """The jaw's range of motion as the rig's author made it: per joint coordinate ``(omega, t)``,
    the interval from the rest pose (0) to the extremes of the jaw shapes' poses (``jawOpen``
    opens by 0.33 rad, ``jawLeft`` / ``jawRight`` slide by 2.9 mm, ``jawForward`` juts by 7 mm on
    ICT).  A fit whose jaw stays in this box stays in motions the rig's own jaw shapes make;
    without it the bounded blendshape fit of a one-sided smile slid the jaw 8 mm sideways, three
    times ``jawRight``, to move a mouth corner.  Shape (6,) each; a model without jaw poses
    (the ``"rule"`` jaw) gets +-0.5 rad and +-1 cm."""
    poses = model.arrays.get("blendshape_jaw")
    if poses is None or not np.any(poses):
        jaw = np.array([0.5, 0.5, 0.5, 1.0, 1.0, 1.0])
        return -jaw, jaw
    poses = np.asarray(poses, dtype=float)
    return np.minimum(poses.min(axis=0), 0.0), np.maximum(poses.max(axis=0), 0.0)


def lip_groups(neutral: np.ndarray, triangles: np.ndarray, curves: dict) -> dict[str, np.ndarray]:
    """The skin vertices of the upper and the lower lip, from the lip contours.

    The lips are the skin between the mouth's boundary loop (the hole of the surface nearest
    the inner lip contours) and the outer lip contours: the vertices whose distance to that loop
    along the mesh's edges is at most the outer contour's (Dijkstra), and that project inside
    the outer contour seen from the front (the xy-plane).  A vertex belongs to the lip of the
    mouth loop's half (above or below the line between the lip corners) nearer along the mesh.
    """
    x = np.asarray(neutral, float)
    V = len(x)
    need = ("lip_upper_outer", "lip_lower_outer", "lip_upper_inner", "lip_lower_inner")
    missing = [c for c in need if c not in curves]
    if missing:
        raise InputError(f"lip_groups: the model has no curve(s) {missing}")
    inner = np.concatenate([curves["lip_upper_inner"], curves["lip_lower_inner"]])
    loops = geometry.boundary_loops(triangles)
    if not loops:
        raise InputError("lip_groups: the surface has no boundary, so no mouth opening")
    centre = x[inner].mean(axis=0)
    mouth = min(loops, key=lambda l: np.linalg.norm(x[l] - centre, axis=1).min())
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    length = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
    G = sp.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(V, V))
    g = dijkstra(G.maximum(G.T), directed=False, indices=mouth, min_only=True)
    outer = np.concatenate([curves["lip_upper_outer"], curves["lip_lower_outer"]])
    ring = x[np.concatenate([curves["lip_upper_outer"], curves["lip_lower_outer"][1:]])][:, :2]  # closed, xy
    from matplotlib.path import Path as Polygon

    inside = Polygon(ring).contains_points(x[:, :2])
    lips = np.flatnonzero(inside & (g <= g[outer].max()))
    # the mouth loop splits at the corners into an upper and a lower half; a lip vertex belongs
    # to the half that is nearer along the surface
    corners = x[[curves["lip_upper_inner"][0], curves["lip_upper_inner"][-1]]]
    t = np.clip((x[mouth, 0] - corners[0, 0]) / (corners[1, 0] - corners[0, 0]), 0, 1)
    above = x[mouth, 1] > corners[0, 1] + t * (corners[1, 1] - corners[0, 1])
    if above.all() or not above.any():
        raise InputError("lip_groups: the mouth opening does not reach both sides of the lip corners")
    graph = G.maximum(G.T)
    g_up = dijkstra(graph, directed=False, indices=mouth[above], min_only=True)
    g_lo = dijkstra(graph, directed=False, indices=mouth[~above], min_only=True)
    upper = g_up[lips] <= g_lo[lips]
    return {"lip_upper": lips[upper], "lip_lower": lips[~upper]}


def midline_lips(model: io.FaceModel, x=None, band: float = 0.2) -> tuple[np.ndarray, np.ndarray, int, int]:
    """The lip vertices of a surface ``x`` (V, 3) of ``model`` (default its neutral) within
    ``band`` of the mouth's midline (the plane ``x = const`` through the neutral lips' centre),
    ``(upper, lower, top, bottom)``: the upper and the lower lip's, the lower lip's highest and
    the upper lip's lowest of them (a face looking along +z with y up, as ICT's)."""
    if "lip_upper" not in model.groups or "lip_lower" not in model.groups:
        raise InputError("the model has no lip_upper / lip_lower groups")
    x = model.neutral if x is None else np.asarray(x, dtype=float)
    if x.shape != model.neutral.shape:
        raise InputError(f"the surface has shape {x.shape}, the model's {model.neutral.shape}")
    up, lo = model.groups["lip_upper"], model.groups["lip_lower"]
    mid = model.neutral[np.concatenate([up, lo])].mean(axis=0)[0]
    a, b = up[np.abs(x[up, 0] - mid) < band], lo[np.abs(x[lo, 0] - mid) < band]
    if not len(a) or not len(b):
        raise InputError(f"no {'upper' if not len(a) else 'lower'} lip vertex within {band:g} of the midline "
                         f"x = {mid:.3g}")
    return a, b, int(b[np.argmax(x[b, 1])]), int(a[np.argmin(x[a, 1])])


def lip_midline(model: io.FaceModel, x=None, band: float = 0.2) -> tuple[float, float]:
    """Where the lower lip's top is against the upper lip's bottom at the mouth's midline
    (:func:`midline_lips`): ``(rise, ahead)`` in model units, how far the lower lip's highest
    vertex there is above the upper lip's lowest one and in front of it.

    Lips that meet: ``rise`` about 0.  A lower lip rolled or tucked behind the upper: ``rise > 0``
    with ``ahead < 0``.  A lower lip that has passed up *through* the upper one: ``rise > 0``
    with ``ahead > 0`` (ICT's mouthClose without its jawOpen: :data:`reference.heldout.POSED_ON`)."""
    x = model.neutral if x is None else np.asarray(x, dtype=float)
    _, _, top, bottom = midline_lips(model, x, band)
    return float(x[top, 1] - x[bottom, 1]), float(x[top, 2] - x[bottom, 2])


def from_ict(path, hold_out=(), jaw: str = "estimate", untangle: bool = True) -> io.FaceModel:
    """Convert the ICT Face Model Light to a hybrid rig (see the module docstring).

    Parameters
    ----------
    path : str or Path
        ``ict_face.npz``.
    hold_out : sequence of str
        Expressions to leave out of the rig (to fit them as unseen targets); not a string (one
        name is ``("mouthClose",)``), and not all of them.  The model keeps their names
        (``held_out_names``), so that a helper given a target's name can tell a held-out
        expression from a typo (:func:`reference.heldout.target_jaw`).
    jaw : {"estimate", "rule"}
        ``"estimate"``: the joint, weights and residual jaw shapes of :func:`reference.jaw.estimate_jaw`.
        ``"rule"``: the older rule (the pivot from the ``jawOpen`` motion seen as a small rotation
        about an x-parallel axis, weights the ``jawOpen`` displacement over its 98th percentile,
        the jaw shapes left as they are).
    untangle : bool
        The shipped neutral cuts itself where the lips press into each other at the mouth
        corners (124 pairs of triangles); a volume mesher needs a surface that does not, so the
        vertices there are smoothed apart (:func:`reference.geometry.untangle`: 90 vertices
        inside the corners, by at most 0.4 mm).  The deltas stay, so every shape moves the same.
    """
    path = Path(path)
    hold_out = _hold_out_names(hold_out)
    if jaw not in ("estimate", "rule"):
        raise InputError(f"jaw must be 'estimate' or 'rule', got {jaw!r}")
    src = load_source(path)
    names = [str(n) for n in src["expression_names"]]
    _check_hold_out(hold_out, names, path)
    neutral = src["neutral"].astype(float)
    if untangle:
        neutral = geometry.untangle(neutral, src["triangles"])
    deltas = src["deltas"].astype(float)
    joint = _rig_jaw(jaw, neutral, deltas, names, path)
    for s, residual in joint.residuals.items():  # a jaw shape's delta: what its pose leaves
        deltas[names.index(s)] = residual
    arrays = _rig_arrays(_Conversion(path, hold_out, untangle), src, neutral, names, deltas, joint)
    io.validate(arrays, source=str(path))
    return io.FaceModel(io._normalise(arrays), source=str(path))


@dataclass(frozen=True)
class _Conversion:
    """What :func:`from_ict` was asked: the source file, the expressions held out, and whether the
    lip corners were untangled."""

    path: Path
    hold_out: tuple
    untangle: bool


@dataclass(frozen=True)
class _RigJaw:
    """The jaw of the converted rig: the joint's pivot (3,), the skinning weights (V,), each
    expression's jaw pose (K, 6) (zero but for the jaw shapes), the residual delta (V, 3) of each
    jaw shape by name (none for the rule), and how the jaw was made, for the description."""

    pivot: np.ndarray
    weights: np.ndarray
    poses: np.ndarray
    residuals: dict
    how: str


def _hold_out_names(hold_out) -> tuple:
    """``hold_out`` as a tuple of names; a string (one name, not a sequence of them) is refused."""
    if isinstance(hold_out, (str, bytes)):
        raise InputError(f"hold_out: expected a sequence of expression names, got the string {hold_out!r} "
                         f"(one name is hold_out=({hold_out!r},))")
    try:
        return tuple(str(h) for h in hold_out)
    except TypeError:
        raise InputError(f"hold_out: expected a sequence of expression names, got {hold_out!r}") from None


def _check_hold_out(hold_out: tuple, names: list, path: Path) -> None:
    """That every held-out name is an expression of the source and that at least one is kept."""
    unknown = [h for h in hold_out if h not in names]
    if unknown:
        raise UnknownNameError(f"cannot hold out {unknown}: ICT has no such expression; it has "
                               f"{some_names(names, unknown[0])}")
    if set(names) <= set(hold_out):
        raise InputError(f"hold_out: holds out all {len(names)} expressions of {path.name}; the rig needs at "
                         "least one")


def _rig_jaw(jaw: str, neutral, deltas, names: list, path: Path) -> _RigJaw:
    """The jaw of the rig of ``neutral`` and ``deltas`` by the method ``jaw`` (:func:`from_ict`):
    estimated from its jaw shapes (:func:`reference.jaw.estimate_jaw`), or by the rule (the pivot
    from the ``jawOpen`` motion seen as a small rotation about an x-parallel axis, the weights its
    displacement over its 98th percentile, no jaw poses or residuals)."""
    poses = np.zeros((len(names), 6))
    if jaw == "estimate":
        est = estimate_jaw(neutral, deltas, names)
        for s in JAW_SHAPES:
            poses[names.index(s)] = est.poses[s]
        return _RigJaw(est.pivot, est.weights, poses, {s: est.residuals[s] for s in JAW_SHAPES},
                       "jaw joint estimated from its jaw shapes")
    if "jawOpen" not in names:
        raise io.ModelFormatError(f"{path}: ICT rig has no 'jawOpen' shape to estimate the jaw from")
    d = deltas[names.index("jawOpen")]
    mag = np.linalg.norm(d, axis=1)
    moving = mag > 0.2 * mag.max()
    rhs = np.einsum("nd,nd->n", d[moving][:, 1:], neutral[moving][:, 1:])
    p_yz = np.linalg.lstsq(d[moving][:, 1:], rhs, rcond=None)[0]
    return _RigJaw(np.array([0.0, p_yz[0], p_yz[1]]), np.clip(mag / np.percentile(mag, 98), 0.0, 1.0), poses, {},
                   "jaw by the simple rule")


def _rig_arrays(conv: _Conversion, src: dict, neutral, names: list, deltas, joint: _RigJaw) -> dict:
    """The model fields of the converted rig: the header and description, the skin (neutral,
    triangles, texture coordinates, albedo), the kept blendshapes with their jaw poses, the
    held-out names, the jaw, the landmarks and contours of the Multi-PIE 68, the lip groups and
    the teeth."""
    keep = [k for k, n in enumerate(names) if n not in conv.hold_out]
    lm68 = src["landmarks_multipie68"].astype(np.int64)
    landmarks = {f"mp68_{i:02d}": int(v) for i, v in enumerate(lm68)}
    landmarks.update({name: int(lm68[i]) for i, name in MP68_NAMES.items()})
    curves = {k: [int(lm68[i]) for i in idx] for k, idx in MP68_CURVES.items()}
    triangles = src["triangles"].astype(np.int64)
    groups = lip_groups(neutral, triangles, curves)
    held = f", holding out {', '.join(conv.hold_out)}" if conv.hold_out else ""
    held += ", lip corners untangled" if conv.untangle else ""
    arrays = {
        "format": np.array(io.FORMAT), "format_version": np.array(io.FORMAT_VERSION),
        "units": np.array("cm"),
        "description": np.array(f"ICT Face Model Light (face area), converted from {conv.path.name} "
                                f"({joint.how}{held})"),
        "neutral": neutral, "triangles": triangles,
        "uv": np.clip(src["uv"].astype(float), 0.0, 1.0),
        "albedo": np.tile(SKIN_ALBEDO, (len(neutral), 1)),
        "blendshape_names": np.array([names[k] for k in keep]), "blendshape_deltas": deltas[keep],
        "blendshape_jaw": joint.poses[keep], "held_out_names": np.array(conv.hold_out, dtype=str),
        "jaw_pivot": joint.pivot, "jaw_weights": joint.weights,
        "landmark_names": np.array(list(landmarks)),
        "landmark_vertices": np.array(list(landmarks.values()), dtype=np.int64),
        **io.pack_ragged("curve", curves),
        **io.pack_ragged("group", {k: v.tolist() for k, v in groups.items()}),
    }
    arrays.update(teeth_surfaces(src))
    return arrays


def teeth_surfaces(src: dict) -> dict:
    """The model fields of the teeth's surfaces (``teeth_vertices``, ``teeth_triangles``,
    ``teeth_bone``) from the rig's teeth points: each set's convex hull, wound outward (the ICT
    face ships the teeth's vertices, not their faces; the hull is the surface the lips and the
    cheeks meet: 216 and 202 points of 2208 and 2204 on it).  Empty when the file has no teeth."""
    from scipy.spatial import ConvexHull

    points, triangles, bone = [], [], []
    n = 0
    for b, key in ((0, "upper_teeth"), (1, "lower_teeth")):
        if key not in src:
            continue
        P = np.asarray(src[key], dtype=float)
        hull = ConvexHull(P)
        F = hull.simplices.copy()
        normal = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
        inward = np.einsum("fd,fd->f", normal, P[F].mean(axis=1) - P.mean(axis=0)) < 0
        F[inward] = F[inward][:, [0, 2, 1]]
        used = np.unique(F)
        local = np.full(len(P), -1)
        local[used] = np.arange(len(used))
        points.append(P[used])
        triangles.append(local[F] + n)
        bone.append(np.full(len(used), b))
        n += len(used)
    if not points:
        return {}
    return {"teeth_vertices": np.concatenate(points), "teeth_triangles": np.concatenate(triangles).astype(np.int64),
            "teeth_bone": np.concatenate(bone).astype(np.int64)}
