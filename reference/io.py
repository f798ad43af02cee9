"""Model files: a versioned npz format with a schema, validation, and mesh export.

The format
----------
A model file is a NumPy ``.npz`` archive (no pickles).  ``format`` names the kind of model and
``format_version`` its version; every other entry is described by :data:`SURFACE_SCHEMA`
(name, shape with symbolic sizes, dtype kind, units, meaning).  Symbolic sizes are bound by the
first field that has them, so ``V`` is the number of rows of ``neutral`` and every other field
sized ``V`` must agree.  Ragged lists (curves, vertex groups) are stored CSR style: names
``(C,)``, offsets ``(C + 1,)`` and the concatenated vertex indices; curve ``c`` is
``vertices[offsets[c]:offsets[c + 1]]``.

Units: lengths in centimetres (``units = "cm"``), angles in radians, colours and weights in
[0, 1].  Axes: +x the subject's left, +y up, +z out of the face.

Files are written atomically (a temporary file in the same folder, then a rename:
:func:`atomic_path`, which the pictures, meshes and JSON of the command line and the benchmark
scripts go through too) and model files byte-identically for the same content (fixed zip timestamps), so a
generator's output can be compared with the committed file.

Export: surfaces to OBJ (with UVs) and PLY (with vertex colours) through trimesh, which Blender
and MeshLab open; tetrahedral meshes to VTU through pyvista, which ParaView opens.
"""

from __future__ import annotations

import glob
import importlib.resources
import io as _io
import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import InputError, ModelFormatError, as_array

__all__ = [
    "ModelFormatError",
    "Field",
    "SURFACE_SCHEMA",
    "VOLUME_SCHEMA",
    "FaceModel",
    "save",
    "load",
    "validate",
    "default_model_path",
    "load_default",
    "pack_ragged",
    "export_surface",
    "export_tets",
    "atomic_path",
    "atomic_open",
    "write_atomic",
]

FORMAT = "reference-face-model"
FORMAT_VERSION = 1
DEFAULT_MODELS = ("tiny", "small")


@dataclass(frozen=True)
class Field:
    """One entry of the schema.

    ``shape`` holds ints, symbolic sizes (``"V"``) or ``"C+1"`` (one more than ``C``);
    ``kind`` is a NumPy dtype kind: ``"f"`` float, ``"i"`` integer, ``"U"`` string.
    """

    name: str
    shape: tuple
    kind: str
    units: str
    doc: str
    required: bool = True


SURFACE_SCHEMA = (
    Field("format", (), "U", "-", f"always {FORMAT!r}"),
    Field("format_version", (), "i", "-", f"format version, {FORMAT_VERSION}"),
    Field("units", (), "U", "-", "length unit of every position, 'cm'"),
    Field("description", (), "U", "-", "free text: where the model comes from", required=False),
    Field("neutral", ("V", 3), "f", "cm", "neutral surface n (Eq. 1)"),
    Field("triangles", ("F", 3), "i", "index", "triangles, counter-clockwise seen from outside"),
    Field("uv", ("V", 2), "f", "-", "texture coordinates in [0, 1]"),
    Field("albedo", ("V", 3), "f", "-", "per-vertex RGB reflectance in [0, 1]"),
    Field("blendshape_names", ("K",), "U", "-", "blendshape names (FACS-like)"),
    Field("blendshape_descriptions", ("K",), "U", "-", "what each blendshape does", required=False),
    Field("blendshape_deltas", ("K", "V", 3), "f", "cm", "blendshape deltas B (Eq. 1)"),
    Field("blendshape_jaw", ("K", 6), "f", "rad, cm", "jaw pose j_k that goes with blendshape k at weight 1 "
          "(rigs whose jaw was estimated from jaw shapes; zero rows elsewhere)", required=False),
    Field("jaw_pivot", (3,), "f", "cm", "pivot p of the jaw joint T(j) (Eq. 2)"),
    Field("jaw_weights", ("V",), "f", "-", "jaw skinning weight per vertex in [0, 1]"),
    Field("landmark_names", ("L",), "U", "-", "landmark names"),
    Field("landmark_vertices", ("L",), "i", "index", "vertex of each landmark"),
    Field("curve_names", ("C",), "U", "-", "contour names (lips, eyes), for rotoscoping"),
    Field("curve_offsets", ("C+1",), "i", "index", "curve c is curve_vertices[o[c]:o[c+1]]"),
    Field("curve_vertices", ("NC",), "i", "index", "vertex sequences of all curves"),
    Field("group_names", ("G",), "U", "-", "vertex group names (e.g. the two lips)", required=False),
    Field("group_offsets", ("G+1",), "i", "index", "group g is group_vertices[o[g]:o[g+1]]", required=False),
    Field("group_vertices", ("NG",), "i", "index", "vertex indices of all groups", required=False),
    Field("teeth_vertices", ("NTV", 3), "f", "cm", "the teeth's surfaces at rest (for contact)", required=False),
    Field("teeth_triangles", ("NTF", 3), "i", "index", "their triangles, into teeth_vertices, wound outward",
          required=False),
    Field("teeth_bone", ("NTV",), "i", "-", "the bone each teeth vertex moves with: 0 cranium, 1 jaw",
          required=False),
)

# The volumetric part (reference.anatomy): all of it or none.  Flesh vertex v < V is skin vertex v.
VOLUME_SCHEMA = (
    Field("flesh_vertices", ("N", 3), "f", "cm", "rest flesh vertices X; the first V are the skin"),
    Field("flesh_tets", ("T", 4), "i", "index", "positively oriented tets"),
    Field("flesh_layers", (), "i", "-", "prism layers through the flesh"),
    Field("flesh_constrained", ("NX",), "i", "index", "constrained vertices X_C"),
    Field("flesh_constrained_bone", ("NX",), "f", "-",
          "the jaw's share of the vertex's motion: 0 cranium, 1 jaw, between a blend of the two"),
    Field("flesh_jaw_weights", ("N",), "f", "-", "volume skinning weights of the jaw (Sec. 8.1)"),
    Field("muscle_names", ("M",), "U", "-", "anatomical muscle names"),
    Field("muscle_tet_offsets", ("M+1",), "i", "index", "muscle m is muscle_tets[o[m]:o[m+1]]"),
    Field("muscle_tets", ("NMT",), "i", "index", "tets of every muscle (muscles may overlap)"),
    Field("muscle_fibres", ("NMT", 3), "f", "-", "unit fibre direction per (muscle, tet)"),
    Field("muscle_vertex_offsets", ("M+1",), "i", "index", "muscle m is muscle_vertices[o[m]:o[m+1]]"),
    Field("muscle_vertices", ("NMV",), "i", "index", "free flesh vertices I_m inside each muscle"),
    Field("muscle_curve_offsets", ("M+1",), "i", "index", "curve points of muscle m"),
    Field("muscle_curve_tets", ("NCP",), "i", "index", "tet holding each centre-line point"),
    Field("muscle_curve_bary", ("NCP", 4), "f", "-", "barycentric coordinates of each point in its tet"),
    Field("muscle_rest_length", ("M",), "f", "cm", "rest length L0 of the centre line"),
    Field("muscle_full_length", ("M",), "f", "cm", "centre-line length L1 < L0 at full activation"),
)

# ----------------------------------------------------------------------------- writing
def save(path, arrays: dict) -> Path:
    """Validate ``arrays`` and write them as an npz model file, atomically and reproducibly.

    Parameters
    ----------
    path : str or Path
    arrays : dict of str -> array-like

    Returns
    -------
    Path of the written file.  Nothing is written when validation fails, and an existing file
    at ``path`` is only replaced once the new one is complete.
    """
    path = Path(path)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    validate(arrays, source=str(path))
    with atomic_open(path) as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            buf = _io.BytesIO()
            np.lib.format.write_array(buf, np.require(arrays[key], requirements='C'), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    return path


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary file name for a writer that wants a name (pyvista, trimesh, matplotlib), in
    ``path``'s folder and with its suffix (the writers pick the format from it); when the block
    ends the file is flushed to the disk (``fsync``) and renamed over ``path`` (``os.replace``).

    A reader of ``path`` sees the file that was there or the whole new one, never a part (a
    viewer, a notebook or a test polling the demo's folder): model files, the pictures of
    :mod:`reference.viz`, the exported meshes and the benchmarks' JSON go through here.  On an
    error in the block the temporary file is removed and ``path`` is left as it was.  The
    folder is made if missing.  The file gets mode 0o644, as a fresh file under the usual umask
    022 (and the same on every machine, for files compared byte for byte).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        fd = os.open(tmp, os.O_RDONLY)  # the writer closed its own handle: flush what it wrote
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _sync_folder(path.parent)


@contextmanager
def atomic_open(path, mode: str = "wb", **options) -> Iterator:
    """``open(path, mode)`` through :func:`atomic_path`: the file appears under ``path`` whole
    when the block ends, or not at all.  ``options`` go to :func:`open` (``encoding``, ...)."""
    if not mode.startswith("w"):
        raise InputError(f"atomic_open: mode must write a new file ('w', 'wb'), got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **options) as fh:
        yield fh


def write_atomic(path, data) -> Path:
    """Write ``data`` (``str``, as UTF-8, or ``bytes``) to ``path`` through :func:`atomic_path`."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def _sync_folder(folder: Path) -> None:
    """Flush a folder's entries (the rename) to the disk where the platform allows it."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # a file system or platform that cannot sync a folder
        pass
    finally:
        os.close(fd)


def _remove_stale_temporaries(path: Path) -> None:
    """Delete the temporary files of earlier writes to ``path`` whose process is gone (a write
    killed by a signal cannot clean up after itself; its file is named ``.NAME.PID.XXXX.tmp``,
    then ``path``'s suffix)."""
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp*"):
        pid = tmp.name[len(path.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and not _process_alive(int(pid)):
            try:
                tmp.unlink()
            except OSError:  # another process got there first
                pass


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):  # alive but not ours, or a platform without signals
        return True
    return True


# ----------------------------------------------------------------------------- reading
def load(path) -> "FaceModel":
    """Read and validate a model file.

    Parameters
    ----------
    path : str or Path
        An npz model file, or the name of an embedded model (``"tiny"``, ``"small"``).

    Raises
    ------
    ModelFormatError
        The file cannot be read, or a field is missing or malformed (the message names it).
    """
    if str(path) in DEFAULT_MODELS:
        path = default_model_path(str(path))
    path = Path(path)
    if not path.exists():
        raise ModelFormatError(f"model file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, EOFError, TypeError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        # np.load's own advice (allow_pickle) does not apply: a model file holds no objects
        reason = "it holds pickled objects" if "pickle" in str(err) else " ".join(str(err).split())
        raise ModelFormatError(f"{path}: not a readable npz model file ({type(err).__name__}: {reason})") from None
    validate(arrays, source=str(path))
    return FaceModel(_normalise(arrays), source=str(path))


def validate(arrays: dict, source: str = "model") -> dict:
    """Check ``arrays`` against :data:`SURFACE_SCHEMA`; return the bound sizes.

    Checks, in order: the format name and version; that every required field is present; each
    field's dtype kind, number of dimensions and sizes (symbolic sizes must agree across
    fields); that floats are finite; that indices are in range; that weights, colours and UVs
    lie in [0, 1]; that ragged offsets start at 0, never decrease and end at the list length.

    Raises
    ------
    ModelFormatError
        Naming the source, the field and what is wrong with it.
    """
    def fail(msg):
        raise ModelFormatError(f"{source}: {msg}")

    has_volume = _check_header(arrays, fail)
    sizes = _check_fields(arrays, fail)
    _check_contents(arrays, sizes, fail)
    if has_volume:
        _validate_volume(arrays, sizes, fail)
    return sizes


def _check_header(arrays: dict, fail) -> bool:
    """The format name and version, and that every required field is there; whether the file has
    the volumetric part."""
    fmt = arrays.get("format")
    if fmt is None:
        fail("field 'format' is missing (is this a model file of this project?)")
    if str(np.asarray(fmt)) != FORMAT:
        fail(f"field 'format' is {str(np.asarray(fmt))!r}, expected {FORMAT!r}")
    missing = [f.name for f in SURFACE_SCHEMA if f.required and f.name not in arrays]
    has_volume = any(f.name in arrays for f in VOLUME_SCHEMA)
    if has_volume:
        missing += [f.name for f in VOLUME_SCHEMA if f.name not in arrays]
    if missing:
        part = " (a volumetric part is all or nothing)" if has_volume else ""
        fail("missing required field(s) " + ", ".join(repr(m) for m in missing) + part)
    version = np.asarray(arrays["format_version"])
    if version.dtype.kind not in "iu" or version.shape != () or int(version) != FORMAT_VERSION:
        fail(f"field 'format_version' is {version!r}, this code reads version {FORMAT_VERSION}")
    return has_volume


def _check_fields(arrays: dict, fail) -> dict:
    """Each field's dtype kind, number of dimensions and sizes (symbolic sizes must agree across
    fields) and that floats are finite; returns the bound sizes."""
    sizes: dict[str, int] = {}
    bound_by: dict[str, str] = {}
    for f in SURFACE_SCHEMA + VOLUME_SCHEMA:
        if f.name not in arrays:
            continue
        a = np.asarray(arrays[f.name])
        kinds = {"f": "fiu", "i": "iu", "U": "U"}[f.kind]  # ints are accepted where floats are
        if a.dtype.kind not in kinds:
            want = {"f": "float", "i": "integer", "U": "string"}[f.kind]
            fail(f"field {f.name!r} has dtype {a.dtype}, expected {want}")
        if a.ndim != len(f.shape):
            fail(f"field {f.name!r} has shape {a.shape}, expected {_spec(f.shape)}")
        for axis, (dim, n) in enumerate(zip(f.shape, a.shape)):
            if isinstance(dim, int):
                expected = dim
            elif dim.endswith("+1"):
                expected = sizes[dim[:-2]] + 1 if dim[:-2] in sizes else None
            elif dim in sizes:
                expected = sizes[dim]
            else:
                sizes[dim], bound_by[dim] = n, f.name
                continue
            if expected is not None and n != expected:
                sym = dim if isinstance(dim, str) else ""
                head = sym.split('+')[0]
                origin = f" ({head} = {sizes[head]} from {bound_by[head]!r})" if sym else ""
                fail(f"field {f.name!r} has shape {a.shape}, expected {_spec(f.shape)}{origin}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
            fail(f"field {f.name!r} has a non-finite value (NaN or inf) at index {bad}")
    return sizes


def _check_contents(arrays: dict, sizes: dict, fail) -> None:
    """Units, the surface's size and scale, indices in range, weights and colours in [0, 1],
    ragged offsets, triangles that repeat no vertex."""
    units = str(np.asarray(arrays["units"]))
    if units != "cm":
        fail(f"field 'units' is {units!r}; this code works in centimetres ('cm'): convert the positions "
             "(x 100 from metres, x 0.1 from millimetres) and set units to 'cm'")
    V = sizes["V"]
    if V < 3 or sizes["F"] < 1:
        fail(f"the surface has {V} vertices and {sizes['F']} triangles; a face needs at least 3 and 1")
    extent = float(np.ptp(np.asarray(arrays["neutral"], dtype=float), axis=0).max())
    if not 2.0 <= extent <= 100.0:
        fail(f"the neutral surface is {extent:.3g} cm across; a face is 10-30 cm: is it at the wrong scale "
             "(metres or millimetres read as centimetres)?")
    for name in ("triangles", "landmark_vertices", "curve_vertices", "group_vertices"):
        if name in arrays:
            a = np.asarray(arrays[name])
            if a.size and (a.min() < 0 or a.max() >= V):
                fail(f"field {name!r} has vertex indices outside [0, {V}): min {a.min()}, max {a.max()}")
    for name in ("jaw_weights", "albedo", "uv"):
        a = np.asarray(arrays[name], dtype=float)
        if a.size and (a.min() < 0 or a.max() > 1):
            fail(f"field {name!r} must lie in [0, 1], has range [{a.min():g}, {a.max():g}]")
    for prefix in ("curve", "group"):
        if f"{prefix}_offsets" not in arrays:
            continue
        o = np.asarray(arrays[f"{prefix}_offsets"])
        n = len(np.asarray(arrays[f"{prefix}_vertices"]))
        if o[0] != 0 or np.any(np.diff(o) < 0) or o[-1] != n:
            fail(f"field '{prefix}_offsets' must start at 0, never decrease and end at "
                 f"len({prefix}_vertices) = {n}; got {o.tolist()}")
    tri = np.asarray(arrays["triangles"])
    if np.any((tri[:, 0] == tri[:, 1]) | (tri[:, 1] == tri[:, 2]) | (tri[:, 0] == tri[:, 2])):
        fail("field 'triangles' has a triangle that repeats a vertex")
    teeth = [k for k in ("teeth_vertices", "teeth_triangles", "teeth_bone") if k in arrays]
    if teeth and len(teeth) < 3:
        fail(f"the teeth's surfaces need teeth_vertices, teeth_triangles and teeth_bone together; got {teeth}")
    if teeth:
        t, n = np.asarray(arrays["teeth_triangles"]), len(np.asarray(arrays["teeth_vertices"]))
        if t.size and (t.min() < 0 or t.max() >= n):
            fail(f"field 'teeth_triangles' has indices outside [0, {n}): min {t.min()}, max {t.max()}")
        bone = np.asarray(arrays["teeth_bone"])
        if not np.isin(bone, (0, 1)).all():
            fail(f"field 'teeth_bone' must be 0 (cranium) or 1 (jaw), has {sorted(set(bone.tolist()) - {0, 1})}")


def _validate_volume(a: dict, sizes: dict, fail) -> None:
    """Semantic checks of the volumetric part (shapes are already checked)."""
    V, N, T = sizes["V"], sizes["N"], sizes["T"]
    X = np.asarray(a["flesh_vertices"], dtype=float)
    if N < V or not np.array_equal(X[:V], np.asarray(a["neutral"], dtype=float)):
        fail("field 'flesh_vertices' must start with the V skin vertices ('neutral'), in order")
    for name, n in (("flesh_tets", N), ("flesh_constrained", N), ("muscle_vertices", N),
                    ("muscle_tets", T), ("muscle_curve_tets", T)):
        idx = np.asarray(a[name])
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            fail(f"field {name!r} has indices outside [0, {n}): min {idx.min()}, max {idx.max()}")
    tets = np.asarray(a["flesh_tets"])
    D = X[tets[:, 1:]] - X[tets[:, :1]]
    vol = np.linalg.det(D) / 6.0
    if np.any(vol <= 0):
        bad = np.flatnonzero(vol <= 0)
        fail(f"field 'flesh_tets' has {bad.size} inverted or degenerate tet(s), first {bad[:5].tolist()}")
    s = np.asarray(a["flesh_constrained_bone"], dtype=float)
    if s.size and (s.min() < 0 or s.max() > 1):
        fail(f"field 'flesh_constrained_bone' must lie in [0, 1] (0 cranium, 1 jaw, between a blend), "
             f"got min {s.min():.3g}, max {s.max():.3g}")
    w = np.asarray(a["flesh_jaw_weights"], dtype=float)
    if w.min() < 0 or w.max() > 1:
        fail(f"field 'flesh_jaw_weights' must lie in [0, 1], has range [{w.min():g}, {w.max():g}]")
    for part, flat in (("tet", "muscle_tets"), ("vertex", "muscle_vertices"), ("curve", "muscle_curve_tets")):
        o = np.asarray(a[f"muscle_{part}_offsets"])
        if o[0] != 0 or np.any(np.diff(o) <= 0) or o[-1] != len(a[flat]):
            fail(f"field 'muscle_{part}_offsets' must start at 0, increase strictly (no empty muscle) "
                 f"and end at len({flat}) = {len(a[flat])}")
    if np.any(np.diff(np.asarray(a["muscle_curve_offsets"])) < 2):
        fail("field 'muscle_curve_offsets': every muscle curve needs at least two points")
    fib = np.linalg.norm(np.asarray(a["muscle_fibres"], dtype=float), axis=1)
    if np.any(np.abs(fib - 1) > 1e-6):
        fail("field 'muscle_fibres' must hold unit vectors")
    bary = np.asarray(a["muscle_curve_bary"], dtype=float)
    if bary.min() < -1e-9 or np.any(np.abs(bary.sum(axis=1) - 1) > 1e-6):
        fail("field 'muscle_curve_bary' must hold barycentric coordinates (>= 0, summing to 1)")
    L0, L1 = np.asarray(a["muscle_rest_length"], float), np.asarray(a["muscle_full_length"], float)
    if np.any(L1 <= 0) or np.any(L1 >= L0):
        fail("fields 'muscle_full_length' must satisfy 0 < L1 < L0 = 'muscle_rest_length'")


def _spec(shape) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _normalise(arrays: dict) -> dict:
    """Cast validated arrays to the working dtypes (float64, int64)."""
    out = {}
    kinds = {f.name: f.kind for f in SURFACE_SCHEMA + VOLUME_SCHEMA}
    for k, a in arrays.items():
        kind = kinds.get(k)
        if kind == "f":
            a = np.asarray(a, dtype=np.float64)
        elif kind == "i":
            a = np.asarray(a, dtype=np.int64)
        out[k] = a
    return out


def _field(name: str) -> property:
    """A read-only attribute for the model file's field ``name`` (AttributeError if the file has none)."""
    doc = next((f"{f.doc} ({', '.join(map(str, f.shape)) or 'scalar'}; {f.units})"
                for f in SURFACE_SCHEMA + VOLUME_SCHEMA if f.name == name), name)

    def get(self):
        try:
            return self.arrays[name]
        except KeyError:
            raise AttributeError(f"{type(self).__name__} {self.source!r} has no field {name!r}") from None

    return property(get, doc=doc)


class FaceModel:
    """A validated surface rig: named access to the arrays of a model file.

    Attributes follow the schema (``neutral``, ``triangles``, ``uv``, ``albedo``,
    ``blendshape_names``, ``blendshape_deltas``, ``jaw_pivot``, ``jaw_weights``); ``landmarks``,
    ``curves`` and ``groups`` are dicts of name -> vertex indices.  The rig is
    ``reference.rig.Rig.from_model(model)``.
    """

    def __init__(self, arrays: dict, source: str = "model"):
        self.arrays = arrays
        self.source = source

    # the fields, by name (the schema above says their shapes and units); the ragged ones are
    # also read as dicts: landmarks, curves, groups
    format = _field("format")
    format_version = _field("format_version")
    units = _field("units")
    description = _field("description")
    neutral = _field("neutral")
    triangles = _field("triangles")
    uv = _field("uv")
    albedo = _field("albedo")
    blendshape_names = _field("blendshape_names")
    blendshape_descriptions = _field("blendshape_descriptions")
    blendshape_deltas = _field("blendshape_deltas")
    blendshape_jaw = _field("blendshape_jaw")
    jaw_pivot = _field("jaw_pivot")
    jaw_weights = _field("jaw_weights")
    landmark_names = _field("landmark_names")
    landmark_vertices = _field("landmark_vertices")
    curve_names = _field("curve_names")
    curve_offsets = _field("curve_offsets")
    curve_vertices = _field("curve_vertices")
    group_names = _field("group_names")
    group_offsets = _field("group_offsets")
    group_vertices = _field("group_vertices")
    # the volumetric part (reference.anatomy.Anatomy.from_model reads it as a whole)
    flesh_vertices = _field("flesh_vertices")
    flesh_tets = _field("flesh_tets")
    flesh_layers = _field("flesh_layers")
    flesh_constrained = _field("flesh_constrained")
    flesh_constrained_bone = _field("flesh_constrained_bone")
    flesh_jaw_weights = _field("flesh_jaw_weights")
    muscle_names = _field("muscle_names")
    muscle_tet_offsets = _field("muscle_tet_offsets")
    muscle_tets = _field("muscle_tets")
    muscle_fibres = _field("muscle_fibres")
    muscle_vertex_offsets = _field("muscle_vertex_offsets")
    muscle_vertices = _field("muscle_vertices")
    muscle_curve_offsets = _field("muscle_curve_offsets")
    muscle_curve_tets = _field("muscle_curve_tets")
    muscle_curve_bary = _field("muscle_curve_bary")
    muscle_rest_length = _field("muscle_rest_length")
    muscle_full_length = _field("muscle_full_length")

    def __repr__(self) -> str:
        return (f"FaceModel({self.source!r}: {len(self.neutral)} vertices, "
                f"{len(self.triangles)} triangles, {len(self.blendshape_names)} blendshapes)")

    @property
    def has_volume(self) -> bool:
        """Whether the file holds the volumetric part (``reference.anatomy.Anatomy.from_model``)."""
        return "flesh_vertices" in self.arrays

    @cached_property
    def landmarks(self) -> dict[str, int]:
        return {str(n): int(v) for n, v in zip(self.landmark_names, self.landmark_vertices)}

    @cached_property
    def curves(self) -> dict[str, np.ndarray]:
        return _unpack(self.arrays, "curve")

    @cached_property
    def groups(self) -> dict[str, np.ndarray]:
        return _unpack(self.arrays, "group") if "group_names" in self.arrays else {}


def pack_ragged(prefix: str, lists: dict) -> dict:
    """Name -> index list, as the three CSR-style fields ``{prefix}_names``, ``_offsets``, ``_vertices``."""
    lengths = [len(v) for v in lists.values()]
    return {
        f"{prefix}_names": np.array(list(lists)),
        f"{prefix}_offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        f"{prefix}_vertices": np.concatenate([np.asarray(v, np.int64) for v in lists.values()]),
    }


def _unpack(arrays: dict, prefix: str) -> dict[str, np.ndarray]:
    o = arrays[f"{prefix}_offsets"]
    flat = arrays[f"{prefix}_vertices"]
    return {str(n): flat[o[i]:o[i + 1]] for i, n in enumerate(arrays[f"{prefix}_names"])}


def default_model_path(name: str = "small") -> Path:
    """Path of an embedded default model (``"tiny"`` or ``"small"``) in ``data_small/``."""
    if name not in DEFAULT_MODELS:
        raise InputError(f"unknown default model {name!r}; choose one of {DEFAULT_MODELS}")
    # a data file of the data_small package, installed beside this one (read as a resource: the
    # package's generator, which imports this package, is not imported)
    return Path(str(importlib.resources.files("data_small") / f"face_{name}.npz"))


def load_default(name: str = "small") -> FaceModel:
    """Load an embedded default model (``"tiny"`` or ``"small"``)."""
    return load(default_model_path(name))


# ----------------------------------------------------------------------------- export
def export_surface(path, vertices: np.ndarray, triangles: np.ndarray, uv: np.ndarray | None = None,
                   colors: np.ndarray | None = None) -> Path:
    """Write a triangle surface for Blender, MeshLab or ParaView (format from the suffix).

    Parameters
    ----------
    path : str or Path
        ``.obj`` (keeps ``uv`` as texture coordinates), ``.ply`` (keeps ``colors`` per vertex),
        or any other suffix trimesh writes (``.stl``, ``.off``, ``.glb``).
    vertices : ndarray, shape (V, 3)
    triangles : ndarray, shape (F, 3)
    uv : ndarray, shape (V, 2), optional
    colors : ndarray, shape (V, 3), optional
        RGB in [0, 1].
    """
    import trimesh

    path = Path(path)
    vertices = as_array("export_surface: vertices", vertices, (None, 3))
    triangles = as_array("export_surface: triangles", triangles, (None, 3), dtype=np.int64)
    if triangles.size and (triangles.min() < 0 or triangles.max() >= len(vertices)):
        raise InputError(f"export_surface: triangles must have indices 0 <= i < V = {len(vertices)}, "
                         f"got [{triangles.min()}, {triangles.max()}]")
    for name, values, width in (("uv", uv, 2), ("colors", colors, 3)):
        if values is not None:
            as_array(f"export_surface: {name}", values, (len(vertices), width))
    visual = None
    if uv is not None and path.suffix.lower() == ".obj":
        visual = trimesh.visual.TextureVisuals(uv=np.asarray(uv, dtype=float))
    elif colors is not None:
        rgba = np.concatenate([np.clip(np.asarray(colors, float), 0, 1), np.ones((len(vertices), 1))], axis=1)
        visual = trimesh.visual.ColorVisuals(vertex_colors=np.round(255 * rgba).astype(np.uint8))
    mesh = trimesh.Trimesh(vertices, triangles, visual=visual, process=False)
    if path.suffix.lower() == ".obj":
        # texture coordinates without a material: trimesh would also write material.mtl and a
        # placeholder 2 x 2 texture beside the file, which nothing here has
        text = trimesh.exchange.obj.export_obj(mesh, include_texture=uv is not None, write_texture=False)
        write_atomic(path, "".join(line for line in text.splitlines(keepends=True)
                                   if not line.startswith(("mtllib", "usemtl"))))
    else:
        with atomic_path(path) as tmp:  # trimesh picks the format from the temporary name's suffix
            mesh.export(tmp)
    return path


def export_tets(path, points: np.ndarray, tets: np.ndarray, point_data: dict | None = None,
                cell_data: dict | None = None) -> Path:
    """Write a tetrahedral mesh as a VTK ``.vtu`` file for ParaView.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
    tets : ndarray, shape (T, 4)
    point_data, cell_data : dict of name -> ndarray with N (or T) rows, optional
    """
    import pyvista as pv

    points = as_array("export_tets: points", points, (None, 3))
    tets = as_array("export_tets: tets", tets, (None, 4), dtype=np.int64)
    if tets.size and (tets.min() < 0 or tets.max() >= len(points)):
        raise InputError(f"export_tets: tets must have vertex indices 0 <= i < N = {len(points)}, "
                         f"got [{tets.min()}, {tets.max()}]")
    for kind, data, n in (("point_data", point_data, len(points)), ("cell_data", cell_data, len(tets))):
        for name, values in (data or {}).items():
            if len(np.asarray(values)) != n:
                raise InputError(f"export_tets: {kind}[{name!r}] has {len(np.asarray(values))} rows, expected {n}")
    cells = np.concatenate([np.full((len(tets), 1), 4), tets], axis=1).reshape(-1)
    grid = pv.UnstructuredGrid(cells, np.full(len(tets), pv.CellType.TETRA, dtype=np.uint8), points)
    for name, values in (point_data or {}).items():
        grid.point_data[name] = np.asarray(values)
    for name, values in (cell_data or {}).items():
        grid.cell_data[name] = np.asarray(values)
    path = Path(path)
    with atomic_path(path) as tmp:
        grid.save(tmp)
    return path
