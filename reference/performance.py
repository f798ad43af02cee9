"""A performance to capture: a smooth sequence of frames made from a rig, and its folder format.

No actor's plates come with the project, so :func:`make_performance` makes a sequence from a rig,
as the paper's Sec. 8.3 captures one (66 frames at 24 fps, 720 x 540 plates):

* **the motion**: each expression's weights follow a smooth envelope (a smoothstep onset, a
  hold, a smoothstep offset; peaks 0.4-1.0; neighbours overlap), the jaw opens and closes once
  (the stylised rig: ``j[0]`` with its AU26 corrective; the ICT rig: ``jawOpen``), the eyes blink
  where the rig has eye-closing shapes (ICT's ``eyeBlink_L/R``; the stylised face has none), and
  the head turns by a few degrees and slides by a few millimetres about the face's centre;
* **the truth**: the surface of every frame, from the *full* rig: for the ICT face the original
  model, ``n + sum_k b_k d_k`` over all 45 expressions (:func:`reference.ict.load_source`), so
  that a capture with the held-out expressions removed from its basis
  (``held_out`` of ``sequence.json``) meets shapes it cannot make; for the stylised faces the
  rig itself, ``x(b, j)``, whose controls the capture must find;
* **the plates**: rendered by :class:`reference.render.Renderer` under one SH light with a
  per-vertex albedo (the stylised model's own; for a rig with a flat one, :func:`plausible_albedo`:
  skin, darker and redder lips, dark brows), Gaussian sensor noise, and motion blur on the
  fastest-moving frames (the average of renders at times between the frame before and this
  one, like the paper's frame 1134);
* **the curves**, as an artist rotoscopes them: the truth's eye and lip contours projected
  (``model.curves``), resampled three times more finely, with pixel noise and a few points
  dropped.

The folder (``FORMAT`` ``"reference-sequence"``, version ``VERSION``)::

    SEQ/sequence.json   {"format": "reference-sequence", "version": 1, "fps": 24,
                         "width": W, "height": H, "frames": ["0000", "0001", ...],
                         "neutral": "neutral", "rig": "tiny" | "small" | "ict:PATH" | PATH,
                         "held_out": [names the capture's rig must not hold],
                         "camera": {"fx", "fy", "cx", "cy", "R" (3 x 3), "t" (3), "width", "height"}}
    SEQ/plates/neutral.png, SEQ/plates/0000.png, ...   8-bit RGB, the renderer's linear colours in [0, 1]
    SEQ/curves/0000.json, ...    {"curve name": [[u, v] or null, ...]}   (pixels; null: a dropped point)
    SEQ/truth.npz (optional)     x (F, V, 3) the posed truth, w (F, n) its controls (w_names (n,)),
                                 rigid (F, 6) the head's (theta, t), albedo (V, 3), light (9, 3),
                                 blurred (F,) bool

One static camera (OpenCV convention, :class:`reference.render.Camera`); the head moves, by
``x_R = R(theta) x + t`` (:func:`reference.face.rigid_transform`), the motion the capture solves
for.  Pixel ``(u, v)`` runs from ``(0, 0)`` at the top-left corner of the image to
``(width, height)``.  :func:`load_sequence` reads a folder, made here or elsewhere, and refuses
one that is incomplete or inconsistent with one line naming the file and what was wrong.
"""

from __future__ import annotations

import json
import logging
import math
import numbers
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import ict, io, render
from .errors import InputError, UnknownNameError, as_array, as_positive
from .face import rigid_transform
from .geometry import closest_on_polyline, graph_laplacian
from .rig import Rig

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["FORMAT", "VERSION", "Sequence", "PerformanceOptions", "CurveNoise", "make_performance", "load_sequence",
           "plausible_albedo", "resolve_rig", "STYLISED_EXPRESSIONS", "ICT_EXPRESSIONS"]

FORMAT = "reference-sequence"
VERSION = 1
NEUTRAL = "neutral"
BACKGROUND = (0.1, 0.1, 0.12)

# the stylised faces' expressions, each a few FACS units together
STYLISED_EXPRESSIONS = {
    "smile": {"AU12_L": 1.0, "AU12_R": 0.9, "AU6": 0.4},
    "pucker": {"AU18": 1.0, "AU22": 0.3},
    "brows up": {"AU1": 0.8, "AU2_L": 0.6, "AU2_R": 0.6},
    "lips pressed": {"AU24": 1.0},
    "frown": {"AU15_L": 1.0, "AU15_R": 1.0, "AU4": 0.6},
}
# the ICT face's: five of reference.heldout.MOUTH_HELD_OUT (mouthClose, sculpted on an open jaw,
# is left out: alone its lower lip passes through the upper one) and a brow raise in the basis
ICT_EXPRESSIONS = {
    "mouthRollLower": {"mouthRollLower": 1.0}, "mouthShrugUpper": {"mouthShrugUpper": 1.0},
    "mouthSmile_L": {"mouthSmile_L": 1.0}, "mouthStretch_R": {"mouthStretch_R": 1.0},
    "mouthLeft": {"mouthLeft": 1.0}, "brows up": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0},
}
BLINK_SHAPES = ("eyeBlink_L", "eyeBlink_R", "AU45", "AU43")
# The stylised rig opens its jaw by j[0] (radians about the pivot's x axis) with AU26; 0.25 rad is
# most of the demo's widest opening (0.3), so the lips part clearly without the chin leaving the plate.
STYLISED_JAW_OPEN = 0.25


def resolve_rig(spec) -> tuple[str, str | None]:
    """``(kind, path)`` of a rig named as on the command line: ``("default", "tiny" | "small")``,
    ``("ict", PATH)`` for ``ict`` or ``ict:PATH`` (``ict`` alone: the shared rig), or
    ``("file", PATH)`` for a model file."""
    spec = str(spec)
    if spec == "ict" or spec.startswith("ict:"):
        path = spec[4:] or str(Path(__file__).resolve().parents[1].parent / "shared" / "ict_face" / "ict_face.npz")
        if not Path(path).is_file():
            raise InputError(f"rig {spec!r}: no ICT rig file at {path}")
        return "ict", str(Path(path).resolve())
    if spec in io.DEFAULT_MODELS:
        return "default", spec
    if not Path(spec).is_file():
        raise InputError(f"rig: expected {', '.join(io.DEFAULT_MODELS)}, ict[:PATH] or a model file, got {spec!r}")
    return "file", str(Path(spec).resolve())


# ----------------------------------------------------------------------------- the folder
@dataclass
class Sequence:
    """A sequence folder read by :func:`load_sequence` (validated; the plates and curves are read
    on demand)."""

    path: Path
    fps: float
    width: int
    height: int
    frames: list
    neutral: str
    rig: str
    held_out: list
    camera: render.Camera
    meta: dict = field(repr=False, default_factory=dict)

    def plate_path(self, name: str) -> Path:
        return self.path / "plates" / f"{name}.png"

    def plate(self, name: str) -> np.ndarray:
        """The plate of frame ``name`` (or of the neutral) as floats in [0, 1], shape (H, W, 3)."""
        from PIL import Image

        with Image.open(self.plate_path(name)) as im:
            return np.asarray(im.convert("RGB"), dtype=float) / 255.0

    def curves(self, name: str) -> dict:
        """The curves drawn on frame ``name``: ``curve name -> (P, 2)`` pixels, dropped points
        left out (a curve with none left is left out)."""
        raw = _read_json(self.path / "curves" / f"{name}.json")
        out = {}
        for key, points in raw.items():
            kept = [p for p in points if p is not None]
            if kept:
                out[key] = np.asarray(kept, dtype=float)
        return out

    def truth(self) -> dict | None:
        """The arrays of ``truth.npz`` (``None`` when the folder has none)."""
        path = self.path / "truth.npz"
        if not path.is_file():
            return None
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def index(self, name: str) -> int:
        return self.frames.index(name)


def _read_json(path: Path):
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: missing") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON ({err.msg} at line {err.lineno}, column {err.colno})") from None


def _camera_json(camera: render.Camera) -> dict:
    return {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "R": camera.R.tolist(),
            "t": camera.t.tolist(), "width": camera.width, "height": camera.height}


def _is_count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v > 0


def load_sequence(path, curve_names=None, n_vertices: int | None = None) -> Sequence:
    """Read and validate a sequence folder (module docstring).

    Refused, with an :class:`~reference.errors.InputError` naming the file and what was wrong: a
    missing ``sequence.json``, plate or curves file; another format or version; a field missing or
    of the wrong kind; duplicate frame names; a camera whose size is not the sequence's or a plate
    whose size is not the camera's; a curve point that is not ``[u, v]`` or ``null``, not finite,
    or off the image; a curve name not in ``curve_names`` (when given: the capture's model's
    curves); a ``truth.npz`` whose arrays do not match the frames (or ``n_vertices``).
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(f"{root}: no sequence folder there (a folder with sequence.json, plates/ and curves/)")
    meta_path = root / "sequence.json"
    meta = _read_json(meta_path)
    where = str(meta_path)

    def fail(msg):
        raise InputError(f"{where}: {msg}")

    if not isinstance(meta, dict):
        fail(f"expected a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        fail(f"format: expected {FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("version") != VERSION:
        fail(f"version: this library reads version {VERSION}, got {meta.get('version')!r}")
    for key in ("fps", "width", "height", "frames", "neutral", "rig", "camera"):
        if key not in meta:
            fail(f"{key}: missing")
    fps = meta["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not math.isfinite(fps) or fps <= 0:
        fail(f"fps: expected a number > 0, got {fps!r}")
    W, H = meta["width"], meta["height"]
    if not (_is_count(W) and _is_count(H)):
        fail(f"width, height: expected integers > 0, got {W!r}, {H!r}")
    frames = meta["frames"]
    if not isinstance(frames, list) or not frames or not all(isinstance(f, str) and f for f in frames):
        fail(f"frames: expected a non-empty list of frame names, got {frames!r:.80}")
    bad = [f for f in frames if "/" in f or "\\" in f or f.startswith(".")]
    if bad:
        fail(f"frames: names must be plain file names, got {bad[:3]}")
    if len(set(frames)) != len(frames):
        dup = sorted({f for f in frames if frames.count(f) > 1})
        fail(f"frames: {dup[:5]} appear more than once")
    neutral = meta["neutral"]
    if not isinstance(neutral, str) or not neutral or neutral in frames:
        fail(f"neutral: expected the name of a plate that is not a frame's, got {neutral!r}")
    held_out = meta.get("held_out", [])
    if not isinstance(held_out, list) or not all(isinstance(h, str) for h in held_out):
        fail(f"held_out: expected a list of expression names, got {held_out!r}")
    cam = meta["camera"]
    need = ("fx", "fy", "cx", "cy", "R", "t", "width", "height")
    if not isinstance(cam, dict) or any(k not in cam for k in need):
        fail(f"camera: expected an object with {', '.join(need)}, got {cam!r:.80}")
    if (cam["width"], cam["height"]) != (W, H):
        fail(f"camera: its image is {cam['width']}x{cam['height']} pixels, the sequence's {W}x{H}")
    try:
        camera = render.Camera(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]),
                               np.asarray(cam["R"], dtype=float), np.asarray(cam["t"], dtype=float), W, H)
    except (InputError, ValueError, TypeError) as err:
        fail(f"camera: {err}")
    _check_plates(root, [neutral] + frames, W, H)
    known = None if curve_names is None else set(map(str, curve_names))
    for name in frames:
        _check_curves(root / "curves" / f"{name}.json", W, H, known)
    seq = Sequence(root, float(fps), W, H, list(frames), neutral, str(meta["rig"]), list(held_out), camera, meta)
    _check_truth(root / "truth.npz", len(frames), n_vertices)
    return seq


def _check_plates(root: Path, names, W: int, H: int) -> None:
    """Every plate present, an RGB PNG of the camera's size (the header only is read)."""
    from PIL import Image, UnidentifiedImageError

    for name in names:
        p = root / "plates" / f"{name}.png"
        if not p.is_file():
            kind = "the neutral plate" if name == names[0] else f"frame {name!r}"
            raise InputError(f"{p}: missing ({kind} of sequence.json)")
        try:
            with Image.open(p) as im:
                size, mode, fmt = im.size, im.mode, im.format
        except (UnidentifiedImageError, OSError) as err:
            raise InputError(f"{p}: not a readable image ({err})") from None
        if fmt != "PNG" or mode not in ("RGB", "RGBA"):
            raise InputError(f"{p}: expected an 8-bit RGB PNG, got {fmt} in mode {mode}")
        if size != (W, H):
            raise InputError(f"{p}: {size[0]}x{size[1]} pixels, the camera's are {W}x{H}")


def _check_curves(p: Path, W: int, H: int, known) -> None:
    curves = _read_json(p)
    if not isinstance(curves, dict):
        raise InputError(f"{p}: expected an object of curve name -> points, got {type(curves).__name__}")
    for name, points in curves.items():
        if known is not None and name not in known:
            raise UnknownNameError(f"{p}: curve {name!r} is not one of the model's ({', '.join(sorted(known))})")
        if not isinstance(points, list):
            raise InputError(f"{p}: curve {name!r}: expected a list of [u, v] or null, got {type(points).__name__}")
        kept = [q for q in points if q is not None]
        ok = all(isinstance(q, list) and len(q) == 2 and all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                                             for c in q) for q in kept)
        if not ok:
            raise InputError(f"{p}: curve {name!r}: expected points [u, v] (numbers) or null")
        if not kept:
            continue
        q = np.asarray(kept, dtype=float)
        if not np.all(np.isfinite(q)):
            raise InputError(f"{p}: curve {name!r}: {int(np.sum(~np.isfinite(q)))} coordinates are NaN or inf")
        off = np.flatnonzero((q[:, 0] < 0) | (q[:, 0] > W) | (q[:, 1] < 0) | (q[:, 1] > H))
        if off.size:
            raise InputError(f"{p}: curve {name!r}: {off.size} point(s) off the {W}x{H} image, the first "
                             f"({q[off[0], 0]:.1f}, {q[off[0], 1]:.1f})")


def _check_truth(p: Path, F: int, V: int | None) -> None:
    if not p.is_file():
        return
    try:
        with np.load(p, allow_pickle=False) as z:
            shapes = {k: z[k].shape for k in z.files}
            x_finite = bool(np.all(np.isfinite(z["x"]))) if "x" in z.files else True
    except (OSError, ValueError) as err:
        raise InputError(f"{p}: not a readable npz file ({err})") from None
    if "x" not in shapes:
        raise InputError(f"{p}: x: missing (the truth surfaces, shape (F, V, 3))")
    x = shapes["x"]
    if len(x) != 3 or x[0] != F or x[2] != 3 or (V is not None and x[1] != V):
        want = f"({F}, {V if V is not None else 'V'}, 3)"
        raise InputError(f"{p}: x: expected shape {want} (frames, vertices, 3), got {x}")
    if not x_finite:
        raise InputError(f"{p}: x: has NaN or inf positions")
    for key, shape in (("rigid", (F, 6)), ("blurred", (F,))):
        if key in shapes and shapes[key] != shape:
            raise InputError(f"{p}: {key}: expected shape {shape}, got {shapes[key]}")
    if "w" in shapes and shapes["w"][:1] != (F,):
        raise InputError(f"{p}: w: expected one row per frame ({F}), got shape {shapes['w']}")


# ----------------------------------------------------------------------------- the performer
@dataclass
class _Source:
    """What the generator needs of a rig: the model (curves, triangles, groups, landmarks), the
    truth's controls' names, the truth surface ``x(b, j)`` and the jaw's opening."""

    spec: str
    model: io.FaceModel
    names: list
    surface: object  # (b (n,), j (6,)) -> (V, 3)
    jaw: object  # open (T,) in [0, 1] -> (b additions (T, n), j (T, 6))
    held_out: list
    table: dict


def _source(rig) -> _Source:
    if isinstance(rig, io.FaceModel):
        return _model_source(rig, str(rig.source))
    kind, path = resolve_rig(rig)
    if kind == "ict":
        return _ict_source(path)
    return _model_source(io.load(path), path)


def _jaw_rule(names, poses):
    """The jaw's opening ``open (T,) -> (b (T, n), j (T, 6))``: ``jawOpen`` at ``open`` with its
    pose (a rig with ICT's names), or AU26 at ``open`` with ``j[0] = 0.25 open`` (the stylised)."""
    n = len(names)

    def jaw(opening):
        opening = np.asarray(opening, dtype=float)
        b = np.zeros((len(opening), n))
        j = np.zeros((len(opening), 6))
        if "jawOpen" in names:
            k = names.index("jawOpen")
            b[:, k] = opening
            j = b @ poses if poses is not None else j
        else:
            if "AU26" in names:
                b[:, names.index("AU26")] = opening
            j[:, 0] = STYLISED_JAW_OPEN * opening
        return b, j

    return jaw


def _model_source(model: io.FaceModel, spec: str) -> _Source:
    rig = Rig.from_model(model)
    names = list(rig.names)
    table = STYLISED_EXPRESSIONS if all(n in names for e in STYLISED_EXPRESSIONS.values() for n in e) else \
        {n: {n: 1.0} for n in names[:4] if n not in ("AU26", "jawOpen")}
    poses = model.arrays.get("blendshape_jaw")
    return _Source(spec, model, names, lambda b, j: rig.evaluate(b, j), _jaw_rule(names, poses), [], table)


def _ict_source(path: str) -> _Source:
    """The ICT face: curves and groups from the converted full rig, the truth from the original
    linear model over all its expressions (as :func:`reference.heldout.target`)."""
    src = ict.load_source(path)
    model = ict.from_ict(path)
    names = [str(n) for n in src["expression_names"]]
    neutral = src["neutral"].astype(float)
    deltas = src["deltas"].astype(float)  # (E, V, 3)

    def surface(b, j):
        return neutral + np.einsum("k,kvd->vd", b, deltas)  # (V, 3); the jaw is in jawOpen's delta

    rig_names = [str(n) for n in model.blendshape_names]
    poses = np.asarray(model.arrays["blendshape_jaw"], dtype=float)[[rig_names.index(n) for n in names]]
    from .heldout import MOUTH_HELD_OUT

    held = [n for e in ICT_EXPRESSIONS.values() for n in e if n in MOUTH_HELD_OUT]
    return _Source(f"ict:{path}", model, names, surface, _jaw_rule(names, poses), held, ICT_EXPRESSIONS)


def _expressions(source: _Source, expressions) -> dict:
    """``label -> {name: scale}`` of the expressions to animate (the rig's default table when
    ``None``; a list of names is one expression per name)."""
    if expressions is None:
        return source.table
    if isinstance(expressions, (str, bytes)):
        raise InputError(f"expressions: expected a list of names or a dict, got the string {expressions!r}")
    table = dict(expressions) if isinstance(expressions, dict) else {str(n): {str(n): 1.0} for n in expressions}
    for label, parts in table.items():
        for n in parts:
            if n not in source.names:
                raise UnknownNameError(f"expressions: {n!r} (in {label!r}) is not an expression of the rig; it has "
                                       f"{ict.some_names(source.names, n)}")
    if not table:
        raise InputError("expressions: expected at least one expression, got none")
    return table


def _smoothstep(s):
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def _envelopes(times, start, rise, hold, fall, peak) -> np.ndarray:
    """Smooth bumps ``(E, T)``: 0 before ``start``, up to ``peak`` over ``rise`` frames, held for
    ``hold``, back to 0 over ``fall`` (smoothstep ramps: continuous with a continuous slope)."""
    f = np.asarray(times, dtype=float)[None, :]
    s, r, h, d = (np.asarray(a, dtype=float)[:, None] for a in (start, rise, hold, fall))
    return np.asarray(peak, float)[:, None] * _smoothstep((f - s) / r) * (1 - _smoothstep((f - s - r - h) / d))


@dataclass
class _Motion:
    """The performance as functions of the (fractional) frame time."""

    names: list
    table: dict
    groups: list  # per expression: indices into names and scales
    timing: np.ndarray  # (E, 5): start, rise, hold, fall, peak
    jaw_timing: np.ndarray  # (5,)
    blink_timing: np.ndarray | None
    blink: list
    rigid_amp: np.ndarray  # (6,) radians, cm
    rigid_freq: np.ndarray  # (6,) cycles per frame
    rigid_phase: np.ndarray  # (6,)
    centre: np.ndarray  # (3,) the head turns about it
    jaw: object

    def controls(self, times) -> tuple[np.ndarray, np.ndarray]:
        """``b (T, n)``, ``j (T, 6)`` at the frame times."""
        times = np.atleast_1d(np.asarray(times, dtype=float))
        env = _envelopes(times, *self.timing.T)  # (E, T)
        b = np.zeros((len(times), len(self.names)))
        for e, (idx, scale) in enumerate(self.groups):  # a handful of expressions
            b[:, idx] += env[e][:, None] * scale[None, :]
        opening = _envelopes(times, *self.jaw_timing[:, None])[0]
        db, j = self.jaw(opening)
        b += db
        if self.blink_timing is not None:
            blink = _envelopes(times, *self.blink_timing[:, None])[0]
            for n in self.blink:
                b[:, self.names.index(n)] = np.maximum(b[:, self.names.index(n)], blink)
        return np.clip(b, 0.0, 1.0), j

    def rigid(self, times) -> np.ndarray:
        """``(theta, t) (T, 6)``: the head's turn about ``centre`` as ``x_R = R x + t``."""
        from .face import euler_rotation

        times = np.atleast_1d(np.asarray(times, dtype=float))
        m = self.rigid_amp * np.sin(2 * np.pi * self.rigid_freq * times[:, None] + self.rigid_phase)  # (T, 6)
        R = np.stack([euler_rotation(th) for th in m[:, :3]])  # (T, 3, 3): one per frame time
        t = self.centre + m[:, 3:] - np.einsum("tab,b->ta", R, self.centre)
        return np.concatenate([m[:, :3], t], axis=1)


def _motion(source: _Source, table: dict, n_frames: int, rng) -> _Motion:
    names = source.names
    D = max(n_frames - 1, 1)
    E = len(table)
    groups = [(np.array([names.index(n) for n in parts]), np.array(list(parts.values()), dtype=float))
              for parts in table.values()]
    # staggered bumps: each takes 30-50% of the sequence, so that neighbours overlap
    slots = np.linspace(0.0, 0.6, E) if E > 1 else np.array([0.2])
    start = (slots + rng.uniform(-0.05, 0.05, E)) * D
    rise, hold, fall = (rng.uniform(lo, hi, E) * D for lo, hi in ((0.08, 0.15), (0.05, 0.15), (0.1, 0.2)))
    peak = rng.uniform(0.4, 1.0, E)
    timing = np.stack([start, rise, hold, fall, peak], axis=1)
    jaw_timing = np.array([rng.uniform(0.15, 0.35) * D, 0.12 * D, 0.1 * D, 0.15 * D, rng.uniform(0.5, 0.8)])
    blink = [n for n in BLINK_SHAPES if n in names]
    blink_timing = None
    if blink:  # a quick blink: about 0.1 s closing, 0.15 s opening at 24 fps
        blink_timing = np.array([rng.uniform(0.5, 0.8) * D, 2.0, 0.5, 3.0, 1.0])
    # a few degrees and a few millimetres, over about one and a half cycles
    amp = np.r_[np.radians([2.0, 3.0, 1.5]), 0.2, 0.15, 0.1] * rng.uniform(0.5, 1.0, 6)
    freq = rng.uniform(0.8, 1.6, 6) / D
    phase = rng.uniform(0, 2 * np.pi, 6)
    centre = source.model.neutral.mean(axis=0)
    return _Motion(names, table, groups, timing, jaw_timing, blink_timing, blink, amp, freq, phase, centre, source.jaw)


# ----------------------------------------------------------------------------- albedo, curves, plates
def plausible_albedo(model: io.FaceModel, seed: int = 0) -> np.ndarray:
    """A per-vertex albedo ``(V, 3)`` for rendering plates: the model's own when it varies (the
    stylised faces paint lips, brows and eyes), else skin of the model's tone with a faint
    low-frequency mottling, darker and redder lips (the ``lip_upper`` / ``lip_lower`` groups and a
    ring around them, blended over the mesh) and dark brows (the skin above the polyline through
    the ``brow_*`` landmarks, outer to inner, or Multi-PIE points 17-26)."""
    albedo = np.asarray(model.albedo, dtype=float)
    if np.ptp(albedo, axis=0).max() > 0.05:
        return albedo.copy()
    x = model.neutral
    V = len(x)
    L = graph_laplacian(model.triangles, V)
    degree = np.maximum(L.diagonal(), 1)

    def smooth(f, steps):
        for _ in range(steps):  # halfway to the neighbours' mean, each step one sparse product over all vertices
            f = f - 0.5 * (L @ f) / degree[:, None]
        return f

    rng = np.random.default_rng(seed)
    skin = albedo.mean(axis=0)
    mottle = smooth(rng.standard_normal((V, 1)), 30)
    mottle *= 0.03 / max(np.abs(mottle).max(), 1e-12)
    out = np.clip(skin * (1 + mottle), 0, 1)
    lips = np.zeros((V, 1))
    for g in ("lip_upper", "lip_lower"):
        if g in model.groups:
            lips[model.groups[g]] = 1.0
    lips = np.clip(smooth(lips, 2) * 1.5, 0, 1)
    out = (1 - lips) * out + lips * np.array([0.62, 0.33, 0.33])
    brow = np.zeros(V)
    lm = model.landmarks
    for side in ("L", "R"):
        keys = [k for k in (f"brow_outer_{side}", f"brow_mid_{side}", f"brow_inner_{side}") if k in lm]
        if len(keys) < 2:
            mp = range(17, 22) if side == "R" else range(22, 27)
            keys = [f"mp68_{i:02d}" for i in mp if f"mp68_{i:02d}" in lm]
        if len(keys) < 2:
            continue
        line = x[[lm[k] for k in keys]]
        k, s, d = closest_on_polyline(x[:, :2], line[:, :2])
        closest = (1 - s)[:, None] * line[k] + s[:, None] * line[k + 1]
        width = 0.25 * np.linalg.norm(line[-1] - line[0])
        above = x[:, 1] - closest[:, 1]
        near = (d < 0.6 * width) & (above > -0.3 * width) & (above < 0.5 * width) & \
            (np.abs(x[:, 2] - closest[:, 2]) < width)
        brow = np.maximum(brow, near.astype(float))
    brow = np.clip(smooth(brow[:, None], 1), 0, 1)
    return (1 - brow) * out + brow * np.array([0.30, 0.21, 0.16])


def _check_count(name: str, value, least: int) -> None:
    """That ``value`` is an integer ``>= least``, else :class:`InputError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < least:
        raise InputError(f"{name}: expected an integer >= {least}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class CurveNoise:
    """How the artist's curves depart from the truth's projected contours, checked once when made.

    Attributes
    ----------
    noise_px : float
        The standard deviation of the Gaussian noise on each drawn point (pixels), ``>= 0``.
    drop : float
        The fraction of the points given as ``None`` (dropped), in [0, 1).
    density : int
        Each projected model curve is resampled ``density`` times more finely, ``>= 1``.
    """

    noise_px: float = 0.5
    drop: float = 0.05
    density: int = 3

    def __post_init__(self):
        as_positive("CurveNoise.noise_px", self.noise_px, allow_zero=True)
        if isinstance(self.drop, bool) or not isinstance(self.drop, numbers.Real) or not 0.0 <= self.drop < 1.0:
            raise InputError(f"CurveNoise.drop: expected a fraction in [0, 1), got {self.drop!r}")
        _check_count("CurveNoise.density", self.density, 1)


def _draw(camera, x, curves: dict, noise: CurveNoise, rng, W: int, H: int) -> dict:
    """Rotoscoped curves: each projected model curve resampled ``noise.density`` times more
    finely, Gaussian noise of ``noise.noise_px`` pixels, a fraction ``noise.drop`` of the points
    (and any off the ``W x H`` image) given as ``None``."""
    uv_all, _ = camera.project(x)
    density, noise_px, drop = noise.density, float(noise.noise_px), noise.drop
    drawn = {}
    for name, idx in curves.items():  # the model's eight or so curves
        uv = uv_all[np.asarray(idx)]
        s = np.linspace(0, len(uv) - 1, density * (len(uv) - 1) + 1)
        k = np.minimum(np.floor(s).astype(int), len(uv) - 2)
        f = (s - k)[:, None]
        q = (1 - f) * uv[k] + f * uv[k + 1] + noise_px * rng.standard_normal((len(s), 2))
        gone = (rng.random(len(s)) < drop) | (q[:, 0] < 0) | (q[:, 0] > W) | (q[:, 1] < 0) | (q[:, 1] > H)
        drawn[name] = [None if g else [float(a), float(b)] for g, (a, b) in zip(gone, q)]
    return drawn


def _write_png(path: Path, image) -> Path:
    """An 8-bit RGB PNG of ``image (H, W, 3)`` in [0, 1], written atomically."""
    from PIL import Image

    u8 = np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
    with io.atomic_path(path) as tmp:
        Image.fromarray(u8, mode="RGB").save(tmp, format="PNG")
    return path


# ----------------------------------------------------------------------------- the generator
@dataclass(frozen=True, kw_only=True)
class PerformanceOptions:
    """How :func:`make_performance` makes a sequence: every setting but the rig and its
    expressions in one record, checked once when it is made.

    Attributes
    ----------
    frames : int
        The number of frames, ``>= 1`` (the paper: 66).
    fps : float
        Frames per second, ``> 0`` (the paper: 24).
    size : (int, int)
        ``(width, height)`` of the plates in pixels, each ``>= 1`` (the paper: 720 x 540).
    seed : int
        The one seed of every random choice (timing, peaks, head motion, noise, drops), ``>= 0``.
    noise : float
        The sensor noise's standard deviation (linear colour in [0, 1]), ``>= 0``; 0.01 is about
        2.5 levels of 255.
    curves : CurveNoise
        The artist's pixel noise and the fraction of points dropped.
    blur : int or None
        How many frames are motion-blurred (default one in 20, at least one; the fastest-moving
        ones), ``>= 0``.
    blur_samples : int
        The renders, between the frame before and this one, whose mean is a blurred frame, ``>= 1``.
    light : ndarray, shape (9, 3), or None
        The SH light (default :func:`reference.render.default_light`).
    """

    frames: int = 66
    fps: float = 24.0
    size: tuple = (720, 540)
    seed: int = 0
    noise: float = 0.01
    curves: CurveNoise = CurveNoise()
    blur: int | None = None
    blur_samples: int = 7
    light: object = None

    def __post_init__(self):
        for name in ("frames", "blur_samples"):
            _check_count(f"PerformanceOptions.{name}", getattr(self, name), 1)
        _check_count("PerformanceOptions.seed", self.seed, 0)
        if self.blur is not None:
            _check_count("PerformanceOptions.blur", self.blur, 0)
        as_positive("PerformanceOptions.fps", self.fps)
        try:
            W, H = (int(v) for v in self.size)
        except (TypeError, ValueError):
            W = H = 0
        if W < 1 or H < 1:
            raise InputError(f"PerformanceOptions.size: expected (width, height) in pixels > 0, got {self.size!r}")
        as_positive("PerformanceOptions.noise", self.noise, allow_zero=True)
        if not isinstance(self.curves, CurveNoise):
            raise InputError(f"PerformanceOptions.curves: expected a CurveNoise, got {type(self.curves).__name__}")
        if self.light is not None:
            as_array("PerformanceOptions.light", self.light, shape=(9, 3))


def make_performance(rig, out, options: PerformanceOptions | None = None, expressions=None) -> Sequence:
    """Make a performance from ``rig`` and write its folder to ``out`` (module docstring).

    Parameters
    ----------
    rig : ``"tiny"``, ``"small"``, ``"ict[:PATH]"``, a model file, or a FaceModel
    out : the sequence folder (made if missing; its files are replaced)
    options : :class:`PerformanceOptions`: the length, plate size, seed, noise, blur and light
        (default ``PerformanceOptions()``: the paper's 66 frames of 720 x 540 at 24 fps)
    expressions : names, or ``label -> {name: scale}``, to animate (default: the rig's table,
        :data:`STYLISED_EXPRESSIONS` or :data:`ICT_EXPRESSIONS`); the jaw and a blink are added

    Returns
    -------
    Sequence
        as :func:`load_sequence` reads it back.
    """
    o = PerformanceOptions() if options is None else options
    if not isinstance(o, PerformanceOptions):
        raise InputError(f"options: expected a PerformanceOptions, got {type(o).__name__}")
    n_frames, fps, seed, noise = int(o.frames), float(o.fps), o.seed, float(o.noise)
    W, H = (int(v) for v in o.size)
    source = _source(rig)
    table = _expressions(source, expressions)
    rng = np.random.default_rng(seed)
    motion = _motion(source, table, n_frames, rng)
    model = source.model
    V = len(model.neutral)
    camera = render.Camera.facing(model.neutral, W, H, fill=0.8)
    renderer = render.Renderer(camera, model.triangles, V, background=BACKGROUND)
    albedo = plausible_albedo(model, seed)
    gamma = render.default_light() if o.light is None else np.asarray(o.light, dtype=float)
    out = Path(out)
    times = np.arange(n_frames, dtype=float)

    def posed(ts):  # the truth surfaces (T, V, 3) at frame times, the head moved
        b, j = motion.controls(ts)
        m = motion.rigid(ts)
        return np.stack([rigid_transform(source.surface(b[k], j[k]), m[k, :3], m[k, 3:]) for k in range(len(ts))])

    b, j = motion.controls(times)
    rigid = motion.rigid(times)
    x = posed(times)  # (F, V, 3)
    speed = np.r_[0.0, np.sqrt(np.mean(np.sum(np.diff(x, axis=0) ** 2, axis=2), axis=1))]  # (F,) cm per frame
    n_blur = min(n_frames - 1, max(1, n_frames // 20) if o.blur is None else int(o.blur))
    blurred = np.zeros(n_frames, dtype=bool)
    if n_blur > 0:
        blurred[np.argsort(-speed[1:], kind="stable")[:n_blur] + 1] = True
    log.info(f"performance: {n_frames} frames of {W}x{H} from {source.spec}, {len(table)} expressions, "
             f"blur on frames {np.flatnonzero(blurred).tolist()}")
    names = [f"{k:04d}" for k in range(n_frames)]
    _write_png(out / "plates" / f"{NEUTRAL}.png",
               renderer.render(model.neutral, albedo, gamma).image + noise * rng.standard_normal((H, W, 3)))
    for k, name in enumerate(names):  # one render per frame (several on a blurred one)
        if blurred[k]:
            image = np.mean([renderer.render(s, albedo, gamma).image
                             for s in posed(np.linspace(k - 1, k, o.blur_samples))], axis=0)
        else:
            image = renderer.render(x[k], albedo, gamma).image
        _write_png(out / "plates" / f"{name}.png", image + noise * rng.standard_normal(image.shape))
        drawn = _draw(camera, x[k], model.curves, o.curves, rng, W, H)
        io.write_atomic(out / "curves" / f"{name}.json", json.dumps(drawn))
        log.info(f"    frame {name}: {'blurred, ' if blurred[k] else ''}speed {10 * speed[k]:.2f} mm/frame")
    with io.atomic_open(out / "truth.npz") as fh:
        np.savez_compressed(fh, x=x, w=np.concatenate([b, j], axis=1),
                            w_names=np.array(source.names + ["jaw_rx", "jaw_ry", "jaw_rz", "jaw_tx", "jaw_ty",
                                                             "jaw_tz"]),
                            rigid=rigid, albedo=albedo, light=gamma, blurred=blurred)
    meta = {"format": FORMAT, "version": VERSION, "fps": fps, "width": W, "height": H, "frames": names,
            "neutral": NEUTRAL, "rig": source.spec, "held_out": source.held_out, "camera": _camera_json(camera),
            "seed": seed, "expressions": {k: dict(v) for k, v in table.items()}}
    io.write_atomic(out / "sequence.json", json.dumps(meta, indent=1))  # last: a folder with it is whole
    return load_sequence(out, model.curves, V)


# ----------------------------------------------------------------------------- command line
def add_arguments(p) -> None:
    """The flags of ``python -m reference performance``."""
    from . import cli

    p.add_argument("--model", default="tiny", help="the rig: tiny (default), small, ict[:PATH] or a model file")
    p.add_argument("--out", required=True, type=cli.writable_folder, help="the sequence folder to write")
    p.add_argument("--frames", type=cli.positive_int, default=66, help="number of frames (default 66, the paper's)")
    p.add_argument("--fps", type=cli.positive_float, default=24.0, help="frames per second (default 24)")
    p.add_argument("--size", type=cli.image_size, default=(720, 540), help="plate size WxH (default 720x540)")
    p.add_argument("--seed", type=cli.nonnegative_int, default=0, help="the seed of every random choice (default 0)")


def command(args) -> int:
    """``python -m reference performance``: write a sequence folder and say what is in it."""
    resolve_rig(args.model)  # a bad rig refused before any work
    options = PerformanceOptions(frames=args.frames, fps=args.fps, size=args.size, seed=args.seed)
    seq = make_performance(args.model, args.out, options)
    truth = seq.truth()
    print(f"wrote {len(seq.frames)} frames of {seq.width}x{seq.height} at {seq.fps:g} fps to {seq.path} "
          f"(rig {seq.rig}; blurred frames {np.flatnonzero(truth['blurred']).tolist()}"
          + (f"; held out of the capture's rig: {', '.join(seq.held_out)}" if seq.held_out else "") + ")")
    return 0
