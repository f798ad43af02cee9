"""What a capture artist looks at: the pictures, the video, the meshes and the tables of a capture.

A capture folder (:func:`reference.capture.capture`) holds each frame's fitted surface, controls
and numbers; this module turns one or two of them (the blendshape rig's and the simulated face's,
fitted to the same sequence) into what the paper shows of its performance (Sec. 8.3, Figs. 9 and
11-16):

* :func:`contact_sheet`: chosen frames, one a row: the plate, each model's fit rendered from the
  plate's camera under the light and albedo of Eq. 14, and each fit's 3D error against the truth
  drawn on the fitted surface, all on one named scale; the numbers (mouth RMS, controls used) in
  the titles;
* :func:`heat_maps`: the weights (and the simulated face's activations) over the frames, frames
  by controls (the paper's Figs. 11 and 15), beside the truth's own weights when the sequence has
  them;
* :func:`muscle_pictures`: the activations drawn on the muscles for a few frames (Figs. 12, 16);
* :func:`video`: plate, fits and errors side by side, a frame of video per frame (MP4 through
  imageio-ffmpeg when it is installed, else a GIF);
* :func:`export_meshes`: each frame's fitted surface (and the truth's) as one OBJ or PLY per frame
  in a folder per model, for Blender;
* :func:`write_tables`: the table per frame and the summary per model, as Markdown and CSV.

:func:`report` writes them all into one folder with a ``report.md`` that shows them;
``python -m reference capture-report RUN [--compare OTHER] --out DIR`` is its command.  Every
file is written whole (:mod:`reference.io`'s atomic writes).

The error of a frame is that of :mod:`reference.capture`'s metrics: the distance of each vertex of
the fitted expression to the truth's, both without the head's motion (one image does not pin down
the head's depth), drawn on the posed fit where the plate shows it.
"""

from __future__ import annotations

import csv
import io as _io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import capture as capture_mod
from . import io, performance, render, viz
from .errors import InputError

__all__ = ["Run", "load_run", "choose_frames", "contact_sheet", "heat_maps", "muscle_pictures", "video",
           "export_meshes", "frame_table", "summary_table", "write_tables", "report", "ERROR_TITLE"]

ERROR_TITLE = "distance to the truth, head motion removed (mm)"
NO_DATA = (0.93, 0.93, 0.93)  # a tile's background and a failed frame's cells
LABELS = {"blendshape": "blendshape rig", "muscle": "simulated face"}


# ----------------------------------------------------------------------------- reading a capture
@dataclass
class Run:
    """A capture folder read back: its settings, the frames' records and arrays, the sequence it
    fitted, the rig's model and the light of Eq. 14."""

    out: Path
    settings: dict
    records: list
    summary: dict
    arrays: dict
    sequence: performance.Sequence
    model: io.FaceModel
    light: dict | None
    label: str = ""
    _truth: dict | None = field(default=None, repr=False)
    _images: dict = field(default_factory=dict, repr=False)  # (what, frame) -> image: drawn once per report

    @property
    def kind(self) -> str:
        return self.settings["face"]

    @property
    def names(self) -> list:
        """The frames this capture was asked for, in order (fitted or failed)."""
        return [r["frame"] for r in self.records]

    def record(self, name: str) -> dict:
        """Frame ``name``'s record (a capture of other frames: ``status`` "not captured")."""
        if name not in self.names:
            return {"frame": name, "status": "not captured", "metrics": {}}
        return self.records[self.names.index(name)]

    def row(self, name: str) -> int | None:
        """The row of frame ``name`` in :attr:`arrays` (``None``: the frame failed)."""
        return self.arrays["names"].index(name) if name in self.arrays["names"] else None

    def truth(self) -> dict | None:
        if self._truth is None:
            self._truth = self.sequence.truth() or {}
        return self._truth or None

    def n_controls(self) -> int:
        return len(self.model.blendshape_names)


def load_run(out, sequence=None, label: str | None = None) -> Run:
    """Read the capture folder ``out`` (with its ``capture.json`` and ``summary.json``) and the
    sequence it fitted: ``sequence`` (a folder), else the one its ``capture.json`` names.  Refused
    with an :class:`~reference.errors.InputError` naming the file: a folder that is not a
    finished capture, a sequence that is not the one the capture fitted."""
    out = Path(out)
    meta_path, summary_path = out / "capture.json", out / "summary.json"
    if not meta_path.is_file():
        raise InputError(f"{meta_path}: missing (a capture folder, written by python -m reference capture)")
    meta = performance._read_json(meta_path)
    if not isinstance(meta, dict) or meta.get("format") != capture_mod.FORMAT:
        raise InputError(f"{meta_path}: format: expected {capture_mod.FORMAT!r}, got "
                         f"{meta.get('format') if isinstance(meta, dict) else meta!r}")
    if meta.get("version") != capture_mod.VERSION:
        raise InputError(f"{meta_path}: version: this library reads version {capture_mod.VERSION}, "
                         f"got {meta.get('version')!r}")
    if not summary_path.is_file():
        raise InputError(f"{summary_path}: missing (the capture has not finished; run it again to complete it)")
    summary = performance._read_json(summary_path)
    settings = meta["settings"]
    where = sequence if sequence is not None else meta.get("sequence_path")
    if where is None:
        raise InputError(f"{meta_path}: names no sequence folder; pass the sequence (--sequence SEQ)")
    model = capture_mod.rig_model(settings)
    seq = performance.load_sequence(where, model.curves, len(model.neutral))
    digest = capture_mod.sequence_digest(seq)
    if digest != settings["sequence"]:
        raise InputError(f"{seq.path / 'sequence.json'}: not the sequence the capture in {out} fitted "
                         f"(its sequence.json differs)")
    records = summary["frames"]
    light = None
    if (out / "light.npz").is_file():
        with np.load(out / "light.npz") as z:
            light = {k: z[k] for k in z.files}
    arrays = capture_mod.read_frames(out, records)
    return Run(out, settings, records, summary["summary"], arrays, seq, model, light,
               label or LABELS.get(settings["face"], settings["face"]))


def _runs(runs) -> list[Run]:
    runs = [runs] if isinstance(runs, Run) else list(runs)
    if not runs:
        raise InputError("runs: expected at least one capture")
    first = runs[0]
    for r in runs[1:]:
        if r.settings["sequence"] != first.settings["sequence"]:
            raise InputError(f"{r.out}: fitted another sequence than {first.out}; compare captures of one sequence")
        if len(r.model.neutral) != len(first.model.neutral):
            raise InputError(f"{r.out}: its rig has {len(r.model.neutral)} vertices, {first.out}'s "
                             f"{len(first.model.neutral)}; compare captures of one rig")
    labels = [r.label for r in runs]
    if len(set(labels)) < len(labels):  # two captures of one kind: told apart by their folders
        for r in runs:
            r.label = f"{r.label} ({r.out.name})"
    return runs


def choose_frames(runs, n: int = 4) -> list[str]:
    """Frames for the contact sheet: evenly spread over the sequence, with the frame where the
    first capture's mouth is worst and a motion-blurred frame among them (the hard ones), at most
    ``n`` (in order)."""
    runs = _runs(runs)
    first = runs[0]
    done = [r for r in first.records if r["status"] == "done"]
    names = [r["frame"] for r in done] or first.names
    chosen = []
    worst = [r for r in done if "mouth_rms" in r["metrics"]]
    if worst:
        chosen.append(max(worst, key=lambda r: r["metrics"]["mouth_rms"])["frame"])
    truth = first.truth()
    if truth is not None and "blurred" in truth:
        blurred = [f for f, b in zip(first.sequence.frames, truth["blurred"]) if b and f in names]
        chosen.extend(blurred[:1])
    for k in np.linspace(0, len(names) - 1, n).round().astype(int):
        if len(set(chosen)) >= n:
            break
        chosen.append(names[k])
    order = {f: i for i, f in enumerate(first.sequence.frames)}
    return sorted(set(chosen), key=order.__getitem__)[:n]


# ----------------------------------------------------------------------------- per-frame images
def _errors_mm(run: Run, name: str) -> np.ndarray | None:
    """Per vertex, the fitted expression's distance to the truth's (mm), or ``None``."""
    truth, row = run.truth(), run.row(name)
    if truth is None or row is None:
        return None
    i = run.sequence.index(name)
    rigid = truth["rigid"][i] if "rigid" in truth else np.zeros(6)
    expression = capture_mod._unposed(truth["x"][i], rigid)
    return 10.0 * np.linalg.norm(run.arrays["shape"][row] - expression, axis=1)


def _fit_image(run: Run, name: str) -> np.ndarray | None:
    """Frame ``name``'s fit as the plate's camera sees it, under Eq. 14's light and albedo."""
    row = run.row(name)
    if row is None or run.light is None:
        return None
    if ("fit", name) not in run._images:
        renderer = render.Renderer(run.sequence.camera, run.model.triangles, len(run.model.neutral),
                                   background=tuple(run.light["background"]))
        image = renderer.render(run.arrays["x"][row], run.light["albedo"], run.light["gamma"]).image
        run._images["fit", name] = np.clip(image, 0, 1)
    return run._images["fit", name]


def _error_image(run: Run, name: str) -> np.ndarray | None:
    """Frame ``name``'s error (mm, :func:`_errors_mm`) on the posed fit as the plate's camera
    sees it, NaN off the face; ``None`` without a truth or a fit."""
    e = _errors_mm(run, name)
    if e is None:
        return None
    if ("error", name) not in run._images:
        run._images["error", name] = _scalar_image(run.sequence.camera, run.arrays["x"][run.row(name)],
                                                   run.model.triangles, e)
    return run._images["error", name]


def _scalar_image(camera, x, triangles, values) -> np.ndarray:
    """A per-vertex scalar drawn on the surface ``x`` as ``camera`` sees it, ``(H, W)``; NaN where
    no triangle covers the pixel (interpolated with the rasteriser's barycentrics)."""
    raster = render.rasterise(camera, x, triangles)
    out = np.full(raster.triangle.shape, np.nan)
    cov = raster.covered
    corners = np.asarray(triangles)[raster.triangle[cov]]  # (P, 3)
    out[cov] = np.einsum("pi,pi->p", raster.bary[cov], np.asarray(values, dtype=float)[corners])
    return out


def _window(runs, names, margin: float = 0.08):
    """One crop ``(row0, row1, col0, col1)`` of the plates that holds every fitted surface and
    truth of the frames ``names`` (projected), with ``margin`` of its size around them."""
    seq = runs[0].sequence
    points = []
    truth = runs[0].truth()
    for name in names:
        for r in runs:
            row = r.row(name)
            if row is not None:
                points.append(r.arrays["x"][row])
        if truth is not None:
            points.append(truth["x"][seq.index(name)])
    if not points:
        return 0, seq.height, 0, seq.width
    uv, _ = seq.camera.project(np.concatenate(points))
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    pad = margin * (hi - lo).max()
    c0, r0 = (int(max(0, math.floor(v - pad))) for v in lo)
    c1, r1 = int(min(seq.width, math.ceil(hi[0] + pad))), int(min(seq.height, math.ceil(hi[1] + pad)))
    return r0, max(r1, r0 + 1), c0, max(c1, c0 + 1)


def _blurred(run: Run, name: str) -> bool:
    truth = run.truth()
    return truth is not None and "blurred" in truth and bool(truth["blurred"][run.sequence.index(name)])


def _scale(runs, names, scale_mm=None) -> float:
    """The error scale's top (mm): ``scale_mm``, else the 99th percentile of the errors shown on
    the sharp frames (a motion-blurred plate shows no one pose, and its error would wash the
    others out), rounded up to a round number; what passes it gets the bar's triangle."""
    if scale_mm is not None:
        return float(scale_mm)
    sharp = [n for n in names if not _blurred(runs[0], n)] or list(names)
    errors = [e for r in runs for n in sharp if (e := _errors_mm(r, n)) is not None]
    if not errors:
        return 1.0
    return _round_up(float(np.percentile(np.concatenate(errors), 99)))


def _round_up(v: float) -> float:
    """The next of 1, 1.5, 2, 3, 5 (times a power of ten) at or above ``v``."""
    if not v > 0:
        return 1.0
    p = 10.0 ** math.floor(math.log10(v))
    return next(m * p for m in (1, 1.5, 2, 3, 5, 10) if m * p >= v * (1 - 1e-9))


def _error_cmap():
    import matplotlib

    return matplotlib.colormaps["magma"].with_extremes(bad=NO_DATA)


def _fit_title(run: Run, name: str) -> str:
    rec = run.record(name)
    if rec["status"] != "done":
        return f"{run.label}\n{rec['status']}"
    m = rec["metrics"]
    numbers = [f"{m['controls_used']}/{run.n_controls()} weights"]
    if "activations_used" in m:
        numbers.append(f"{m['activations_used']}/{rec['n_muscles']} muscles")
    first = f"mouth {10 * m['mouth_rms']:.2f} mm" if "mouth_rms" in m else \
        f"image RMS {m.get('image_rms', float('nan')):.3f}"
    return f"{run.label} fit\n{first}\n{', '.join(numbers)}"  # a line each: a tile is narrow


def _plate_title(run: Run, name: str) -> str:
    blurred = _blurred(run, name)
    rec = run.record(name)
    line = f"neutral: mouth {10 * rec['metrics']['neutral_mouth_rms']:.2f} mm" \
        if rec["status"] == "done" and "neutral_mouth_rms" in rec["metrics"] else "the plate"
    return f"frame {name}{' (motion blur)' if blurred else ''}\n{line}"


def contact_sheet(path, runs, frames=None, scale_mm=None, tile_inches: float = 2.3) -> Path:
    """A PNG of the frames ``frames`` (names; default :func:`choose_frames`), one a row: the plate,
    each capture's fit rendered from the plate's camera (Eq. 14's light and albedo), and, where
    the sequence has its truth, each fit's distance to the truth (mm) on one scale (``scale_mm``,
    default the 99th percentile of the errors shown, rounded up) with one colour bar.  Every tile
    shows the same window of the plate (the faces and the truth, with a margin)."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    runs = _runs(runs)
    first = runs[0]
    names = choose_frames(runs) if frames is None else [str(f) for f in frames]
    for n in names:
        if n not in first.names:
            raise InputError(f"frames: {n!r} is not a frame of the capture in {first.out} "
                             f"({', '.join(first.names[:6])}{', ...' if len(first.names) > 6 else ''})")
    has_truth = first.truth() is not None
    r0, r1, c0, c1 = _window(runs, names)
    top = _scale(runs, names, scale_mm)
    cmap = _error_cmap()
    columns = 1 + len(runs) + (len(runs) if has_truth else 0)
    aspect = (c1 - c0) / (r1 - r0)
    tw, th = tile_inches * aspect, tile_inches
    title_in, bar_in = 0.55, 0.95 if has_truth else 0.1
    W, H = columns * tw + 0.1 * (columns + 1), len(names) * (th + title_in) + bar_in + 0.5
    fig = Figure(figsize=(W, H), dpi=100)
    fig.suptitle(f"{first.sequence.path.name}: plates, fits and their errors", fontsize=11, y=1 - 0.12 / H)
    for i, name in enumerate(names):
        tiles = [(first.sequence.plate(name), _plate_title(first, name), None)]
        tiles += [(_fit_image(r, name), _fit_title(r, name), None) for r in runs]
        if has_truth:
            for r in runs:
                e = _errors_mm(r, name)
                img = _error_image(r, name)
                title = f"{r.label}: error\n" + (f"max {e.max():.2f} mm" if e is not None else r.record(name)["status"])
                tiles.append((img, title, "error"))
        y = H - 0.5 - (i + 1) * (th + title_in) + 0.02
        for c, (img, title, kind) in enumerate(tiles):
            ax = fig.add_axes(((0.1 + c * (tw + 0.1)) / W, y / H, tw / W, th / H))
            ax.set_xticks([])
            ax.set_yticks([])
            if img is None:
                ax.set_facecolor(NO_DATA)
            elif kind == "error":
                ax.imshow(img[r0:r1, c0:c1], cmap=cmap, vmin=0, vmax=top, interpolation="nearest")
            else:
                ax.imshow(img[r0:r1, c0:c1], interpolation="nearest")
            ax.set_title(title, fontsize=8, pad=3)
    if has_truth:
        cax = fig.add_axes((0.2, 0.55 / H, 0.6, 0.14 / H))
        bar = fig.colorbar(ScalarMappable(Normalize(0, top), cmap), cax=cax, orientation="horizontal",
                           extend=viz._extend([e for r in runs for n in names
                                               if (e := _errors_mm(r, n)) is not None], (0, top)))
        bar.set_label(ERROR_TITLE, fontsize=9)
        bar.ax.tick_params(labelsize=8)
    return _save(fig, path)


def _save(fig, path) -> Path:
    path = Path(path)
    with io.atomic_path(path) as tmp:  # the format from the suffix, which the temporary name keeps
        fig.savefig(tmp, dpi=100)
    return path


# ----------------------------------------------------------------------------- over the frames
def _over_frames(run: Run, key: str, width: int, names) -> np.ndarray:
    """``(F, width)`` of the array ``key`` for the frames ``names``, NaN rows for frames the
    capture failed or did not fit."""
    out = np.full((len(names), width), np.nan)
    for i, name in enumerate(names):
        row = run.row(name)
        if row is not None:
            out[i] = run.arrays[key][row][:width]
    return out


def _truth_weights(run: Run):
    """The truth's blendshape weights over the capture's frames and their names (the rig's, then
    any the truth moves that the rig does not hold: expressions held out of its basis), or None."""
    truth = run.truth()
    if truth is None or "w" not in truth or "w_names" not in truth:
        return None
    names = [str(n) for n in truth["w_names"]][:truth["w"].shape[1] - 6]
    rows = [run.sequence.index(n) for n in run.names]
    w = truth["w"][rows, :len(names)]
    rig = [str(n) for n in run.model.blendshape_names]
    extra = [n for k, n in enumerate(names) if n not in rig and np.abs(w[:, k]).max() > capture_mod.USED]
    shown = [n for n in rig if n in names] + extra
    return w[:, [names.index(n) for n in shown]], shown, extra


def heat_maps(path, runs) -> Path:
    """A PNG of heat maps, frames (down) by controls (across), as the paper's Figs. 11 and 15:
    each capture's blendshape weights, the simulated face's muscle activations, and the truth's
    weights when the sequence has them (an expression the capture's rig does not hold is marked
    "held out"), over the first capture's frames.  Weights and activations on one 0-1 scale; a
    frame that failed (or that a compared capture did not fit) is a grey row."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    runs = _runs(runs)
    first = runs[0]
    K = first.n_controls()
    rig_names = [str(n) for n in first.model.blendshape_names]
    panels = []  # (title, values (F, C), column labels)
    truth = _truth_weights(first)
    if truth is not None:
        w, names, extra = truth
        labels = viz.control_labels(names, first.model)
        labels = [f"{lab} (held out)" if n in extra else lab for lab, n in zip(labels, names)]
        panels.append(("the truth's weights", w, labels))
    for r in runs:
        panels.append((f"{r.label}: weights b", _over_frames(r, "w", K, first.names),
                       viz.control_labels(rig_names, r.model)))
        if "a" in r.arrays:
            muscles = _muscle_names(r)
            panels.append((f"{r.label}: muscle activations a", _over_frames(r, "a", len(muscles), first.names),
                           [m.replace("_", " ") for m in muscles]))
    truth_all = first.truth()
    frame_labels = []
    for n in first.names:
        blurred = truth_all is not None and "blurred" in truth_all and truth_all["blurred"][first.sequence.index(n)]
        frame_labels.append(f"{n} (blur)" if blurred else n)
    F = len(frame_labels)
    cell = 0.16
    widths = [max(v.shape[1], 3) * cell for _, v, _ in panels]
    label_in = 0.058 * max(len(lab) for _, _, labs in panels for lab in labs) + 0.35  # 6.5 pt labels, on end
    top_in = 1.15  # the colour bar and the panels' titles
    H = F * cell + label_in + top_in
    W = sum(widths) + 0.9 * len(panels) + 0.6
    fig = Figure(figsize=(W, H), dpi=100)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad=NO_DATA)
    x = 0.7
    step = max(1, F // 24)  # a label every few frames on a long sequence
    for title, values, labels in panels:
        width = max(values.shape[1], 3) * cell
        ax = fig.add_axes((x / W, label_in / H, values.shape[1] * cell / W, F * cell / H))
        ax.imshow(np.clip(values, 0, 1), cmap=cmap, vmin=0, vmax=1, aspect="auto", interpolation="nearest")
        ax.set_xticks(range(len(labels)), labels, rotation=90, fontsize=6.5)
        ax.set_yticks(range(0, F, step), frame_labels[::step], fontsize=6.5)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("control" if "weights" in title else "muscle", fontsize=8)
        if x == 0.7:
            ax.set_ylabel("frame", fontsize=8)
        x += width + 0.9
    cax = fig.add_axes((0.25, (H - 0.5) / H, 0.5, 0.12 / H))
    bar = fig.colorbar(ScalarMappable(Normalize(0, 1), cmap), cax=cax, orientation="horizontal")
    bar.set_label("weight or activation (0: none, 1: full)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    bar.ax.xaxis.set_label_position("top")
    return _save(fig, path)


def _anatomy(run: Run):
    """The anatomy the simulated face of ``run`` solved with (its muscles' tets and names)."""
    spec = capture_mod.FaceSpec(run.kind, run.settings["rig"], tuple(run.settings["hold_out"]))
    return capture_mod.worker_face(spec)[1].sim.anatomy


def _muscle_names(run: Run) -> list[str]:
    return list(_anatomy(run).muscle_names)


def muscle_pictures(path, run: Run, frames=None, columns: int | None = None) -> Path:
    """A PNG of the simulated face's muscles coloured by activation for the frames ``frames``
    (default :func:`choose_frames`), inside the translucent fitted skin, without the head motion
    (Figs. 12 and 16)."""
    run = _runs(run)[0]
    if "a" not in run.arrays:
        raise InputError(f"{run.out}: a capture of the {run.kind} face has no muscle activations to draw")
    names = choose_frames([run]) if frames is None else [str(f) for f in frames]
    names = [n for n in names if run.row(n) is not None]
    if not names:
        raise InputError(f"frames: none of the frames asked for was fitted in {run.out}")
    anatomy = _anatomy(run)
    rows = [run.row(n) for n in names]
    acts = [run.arrays["a"][k] for k in rows]
    fleshes = [run.arrays["X"][k] for k in rows]
    skins = [X[:anatomy.n_skin] for X in fleshes]
    M = len(anatomy.muscle_names)
    titles = [f"frame {n}\n{int(np.sum(a > capture_mod.USED))}/{M} muscles active, largest {a.max():.2f}"
              for n, a in zip(names, acts)]
    return viz.render_anatomy(path, skins, run.model.triangles, viz.MuscleDrawing.of(anatomy, fleshes), titles=titles,
                              activations=acts, layout=viz.Layout(view="front", columns=columns or min(len(names), 4)))


# ----------------------------------------------------------------------------- video
def _video_writer_kind(kind: str | None) -> str:
    if kind not in (None, "auto", "mp4", "gif"):
        raise InputError(f"video: expected auto, mp4 or gif, got {kind!r}")
    if kind in (None, "auto"):
        from importlib.util import find_spec

        return "mp4" if find_spec("imageio_ffmpeg") is not None else "gif"
    return kind


def _label_strip(texts, widths, height: int = 34) -> np.ndarray:
    """A white strip with each text centred over its tile (PIL's default font), (height, sum(widths), 3)."""
    from PIL import Image, ImageDraw

    strip = Image.new("RGB", (int(sum(widths)), height), "white")
    draw = ImageDraw.Draw(strip)
    x = 0
    for text, w in zip(texts, widths):
        lines = str(text).split("\n")
        for k, line in enumerate(lines):
            tw = draw.textlength(line)
            draw.text((x + (w - tw) / 2, 3 + 14 * k), line, fill="black")
        x += w
    return np.asarray(strip, dtype=np.uint8)


def _bar_strip(width: int, top: float, cmap, extend: str = "neither") -> np.ndarray:
    """The error scale as a picture ``(h, width, 3)`` (matplotlib), put under every video frame."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / 100, 0.62), dpi=100)
    cax = fig.add_axes((0.2, 0.58, 0.6, 0.2))
    bar = fig.colorbar(ScalarMappable(Normalize(0, top), cmap), cax=cax, orientation="horizontal", extend=extend)
    bar.set_label(ERROR_TITLE, fontsize=8)
    bar.ax.tick_params(labelsize=7)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)  # drawn into memory, without pyplot
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _u8(image) -> np.ndarray:
    return np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)


def video_frames(runs, scale_mm=None, min_height: int = 240):
    """The video's pictures, one per frame of the first capture, each the plate, the fits and
    their errors side by side with a label strip over them and the error scale under them
    (uint8 arrays of one size; the tiles scaled up by a whole factor to ``min_height`` pixels)."""
    import matplotlib

    runs = _runs(runs)
    first = runs[0]
    names = first.names
    has_truth = first.truth() is not None
    r0, r1, c0, c1 = _window(runs, names)
    top = _scale(runs, names, scale_mm)
    cmap = _error_cmap()
    zoom = max(1, -(-min_height // (r1 - r0)))
    nodata = np.broadcast_to(np.asarray(NO_DATA), (r1 - r0, c1 - c0, 3))
    pictures = []
    bar = None
    for name in names:
        tiles, texts = [first.sequence.plate(name)[r0:r1, c0:c1]], [f"plate {name}"]
        for r in runs:
            img = _fit_image(r, name)
            tiles.append(nodata if img is None else img[r0:r1, c0:c1])
            rec = r.record(name)
            m = rec.get("metrics", {})
            texts.append(f"{r.label}\n" + (f"mouth {10 * m['mouth_rms']:.2f} mm" if "mouth_rms" in m else
                                           rec["status"]))
        if has_truth:
            for r in runs:
                e = _errors_mm(r, name)
                if e is None:
                    tiles.append(nodata)
                else:
                    v = _error_image(r, name)
                    rgba = cmap(matplotlib.colors.Normalize(0, top)(v[r0:r1, c0:c1]))
                    tiles.append(rgba[..., :3])
                texts.append(f"{r.label}: error\n" + (f"max {e.max():.2f} mm" if e is not None else
                                                       r.record(name)["status"]))
        big = [np.repeat(np.repeat(_u8(t), zoom, axis=0), zoom, axis=1) for t in tiles]
        row = np.concatenate(big, axis=1)
        parts = [_label_strip(texts, [b.shape[1] for b in big]), row]
        if has_truth:
            if bar is None:
                worst = max((float(e.max()) for r in runs for n in names if (e := _errors_mm(r, n)) is not None),
                            default=0.0)
                bar = _bar_strip(row.shape[1], top, cmap, "max" if worst > top else "neither")
            parts.append(bar)
        picture = np.concatenate(parts, axis=0)
        pad = ((0, picture.shape[0] % 2), (0, picture.shape[1] % 2), (0, 0))  # even sizes, for H.264
        pictures.append(np.pad(picture, pad, constant_values=255))
    return pictures


def video(path, runs, fps: float | None = None, kind: str | None = None, scale_mm=None) -> Path:
    """The capture as a video, plate, fits and errors side by side (:func:`video_frames`), at the
    sequence's frame rate (or ``fps``): ``kind`` ``"mp4"`` (H.264 through imageio-ffmpeg),
    ``"gif"`` (imageio's Pillow writer) or ``"auto"`` (MP4 when imageio-ffmpeg is installed).
    ``path``'s suffix is made the kind's."""
    import imageio.v2 as imageio

    runs = _runs(runs)
    kind = _video_writer_kind(kind)
    path = Path(path).with_suffix(f".{kind}")
    fps = float(fps or runs[0].sequence.fps)
    pictures = video_frames(runs, scale_mm)
    with io.atomic_path(path) as tmp:
        if kind == "mp4":
            with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=8,
                                    pixelformat="yuv420p", macro_block_size=2, ffmpeg_log_level="error") as w:
                for p in pictures:
                    w.append_data(p)
        else:
            imageio.mimsave(tmp, pictures, format="GIF", duration=1000.0 / fps, loop=0)
    return path


# ----------------------------------------------------------------------------- meshes and tables
def export_meshes(folder, runs, kind: str = "obj", truth: bool = True) -> list[Path]:
    """Each fitted frame's posed surface as ``FOLDER/<capture>/<frame>.obj`` (or ``.ply``, with the
    albedo of Eq. 14 as vertex colours), and the truth's as ``FOLDER/truth/<frame>.<kind>``: one
    file per frame in a folder per model, what Blender imports as a sequence (one object per
    frame, or as a mesh sequence with the Stop-motion-OBJ add-on)."""
    if kind not in ("obj", "ply"):
        raise InputError(f"meshes: expected obj or ply, got {kind!r}")
    runs = _runs(runs)
    folder = Path(folder)
    written = []
    uv = runs[0].model.arrays.get("uv")
    for r in runs:
        sub = folder / r.label.replace(" ", "_").replace("(", "").replace(")", "")
        colours = r.light["albedo"] if (r.light is not None and kind == "ply") else None
        for name in r.arrays["names"]:
            x = r.arrays["x"][r.row(name)]
            written.append(io.export_surface(sub / f"{name}.{kind}", x, r.model.triangles,
                                             uv=uv if kind == "obj" else None, colors=colours))
    t = runs[0].truth()
    if truth and t is not None:
        seq = runs[0].sequence
        for name in runs[0].names:
            written.append(io.export_surface(folder / "truth" / f"{name}.{kind}", t["x"][seq.index(name)],
                                             runs[0].model.triangles, uv=uv if kind == "obj" else None))
    return written


FRAME_COLUMNS = ("frame", "model", "status", "start", "mouth_rms_mm", "face_rms_mm", "posed_rms_mm",
                 "neutral_mouth_rms_mm", "image_rms", "curve_px", "controls_used", "activations_used", "seconds",
                 "message")


def frame_table(runs) -> list[dict]:
    """One row per frame and capture (:data:`FRAME_COLUMNS`): the records' metrics, lengths in mm;
    ``None`` where a capture has no such number (a failed frame, a sequence without truth)."""
    rows = []
    for r in _runs(runs):
        for rec in r.records:
            m = rec.get("metrics", {})

            def mm(k, m=m):
                return 10.0 * m[k] if k in m else None

            rows.append({"frame": rec["frame"], "model": r.label, "status": rec["status"],
                         "start": rec.get("start"), "mouth_rms_mm": mm("mouth_rms"), "face_rms_mm": mm("face_rms"),
                         "posed_rms_mm": mm("posed_rms"), "neutral_mouth_rms_mm": mm("neutral_mouth_rms"),
                         "image_rms": m.get("image_rms"), "curve_px": m.get("curve_px"),
                         "controls_used": m.get("controls_used"), "activations_used": m.get("activations_used"),
                         "seconds": rec.get("seconds"), "message": rec.get("message", "")})
    return rows


SUMMARY_COLUMNS = ("model", "frames", "done", "failed", "mouth_rms_median_mm", "mouth_rms_p90_mm",
                   "face_rms_median_mm", "neutral_mouth_rms_median_mm", "controls_used_median",
                   "activations_used_median", "jitter_mm", "truth_jitter_mm", "seconds_median", "seconds_total")


def summary_table(runs) -> list[dict]:
    """One row per capture (:data:`SUMMARY_COLUMNS`), from its ``summary.json``: medians and 90th
    percentiles over the fitted frames, the jitter (the truth's beside it), seconds per frame."""
    rows = []
    for r in _runs(runs):
        s = r.summary

        def stat(k, which="median", scale=1.0, s=s):
            return scale * s[k][which] if k in s else None

        rows.append({"model": r.label, "frames": s["frames"], "done": s["done"], "failed": " ".join(s["failed"]),
                     "mouth_rms_median_mm": stat("mouth_rms", scale=10),
                     "mouth_rms_p90_mm": stat("mouth_rms", "p90", 10),
                     "face_rms_median_mm": stat("face_rms", scale=10),
                     "neutral_mouth_rms_median_mm": stat("neutral_mouth_rms", scale=10),
                     "controls_used_median": stat("controls_used"), "activations_used_median": stat("activations_used"),
                     "jitter_mm": 10 * s["jitter"] if "jitter" in s else None,
                     "truth_jitter_mm": 10 * s["truth_jitter"] if "truth_jitter" in s else None,
                     "seconds_median": stat("seconds"), "seconds_total": stat("seconds", "total")})
    return rows


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.4f}" if abs(v) < 0.1 else f"{v:.3g}" if abs(v) >= 1000 else f"{v:.2f}"
    return str(v).replace("|", "/")


def _markdown(rows, columns) -> str:
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(_cell(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _csv(rows, columns) -> str:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: ("" if r[c] is None else r[c]) for c in columns})
    return buf.getvalue()


def write_tables(folder, runs) -> dict:
    """``frames.csv``, ``frames.md``, ``summary.csv``, ``summary.md`` in ``folder`` (the per-frame
    rows of :func:`frame_table`, the per-capture rows of :func:`summary_table`)."""
    folder = Path(folder)
    frames, summary = frame_table(runs), summary_table(runs)
    return {"frames.csv": io.write_atomic(folder / "frames.csv", _csv(frames, FRAME_COLUMNS)),
            "frames.md": io.write_atomic(folder / "frames.md", _markdown(frames, FRAME_COLUMNS)),
            "summary.csv": io.write_atomic(folder / "summary.csv", _csv(summary, SUMMARY_COLUMNS)),
            "summary.md": io.write_atomic(folder / "summary.md", _markdown(summary, SUMMARY_COLUMNS))}


# ----------------------------------------------------------------------------- all of it
def report(run, out, compare=None, sequence=None, frames=None, video_kind: str | None = "auto",
           meshes: str | None = "obj", scale_mm=None) -> dict:
    """Everything above for the capture folder ``run`` (and ``compare``, another capture of the
    same sequence: the other face model) into the folder ``out``, with ``report.md`` showing it:
    ``contact_sheet.png``, ``heat_maps.png``, ``muscles.png`` (a simulated face's), the video
    (``video_kind``: auto, mp4, gif or None), ``meshes/`` (``meshes``: obj, ply or None) and the
    tables.  Returns ``name -> path`` of what was written."""
    runs = [run if isinstance(run, Run) else load_run(run, sequence)]
    if compare is not None:
        runs.append(compare if isinstance(compare, Run) else load_run(compare, sequence))
    runs = _runs(runs)
    if video_kind is not None:
        _video_writer_kind(video_kind)  # a bad kind refused before any picture
    if meshes not in (None, "obj", "ply"):
        raise InputError(f"meshes: expected obj, ply or None, got {meshes!r}")
    out = Path(out)
    chosen = choose_frames(runs) if frames is None else [str(f) for f in frames]
    written = {"contact_sheet.png": contact_sheet(out / "contact_sheet.png", runs, chosen, scale_mm),
               "heat_maps.png": heat_maps(out / "heat_maps.png", runs)}
    for r in runs:
        if "a" in r.arrays:
            written["muscles.png"] = muscle_pictures(out / "muscles.png", r, chosen)
            break
    if video_kind is not None:
        v = video(out / "capture.mp4", runs, kind=video_kind, scale_mm=scale_mm)
        written[v.name] = v
    if meshes is not None:
        written["meshes"] = export_meshes(out / "meshes", runs, meshes)[0].parent.parent
    written.update(write_tables(out, runs))
    lines = [f"# Capture of {runs[0].sequence.path.name}", "",
             ", ".join(f"{r.label}: `{r.out}`" for r in runs) + f"; the sequence `{runs[0].sequence.path}`.", "",
             "## Summary", "", (out / "summary.md").read_text(encoding="utf-8"),
             "## Chosen frames", "", "![contact sheet](contact_sheet.png)", "",
             "## Weights and activations over the frames", "", "![heat maps](heat_maps.png)", ""]
    if "muscles.png" in written:
        lines += ["## The muscles' activations", "", "![muscles](muscles.png)", ""]
    if video_kind is not None:
        name = [k for k in written if k.startswith("capture.")][0]
        lines += ["## Video", "", f"[{name}]({name}): plate, fits and errors side by side, frame by frame.", ""]
    if meshes is not None:
        lines += ["## Meshes", "", f"`meshes/<model>/<frame>.{meshes}`, and the truth's in `meshes/truth/`.", ""]
    lines += ["## Every frame", "", (out / "frames.md").read_text(encoding="utf-8")]
    written["report.md"] = io.write_atomic(out / "report.md", "\n".join(lines))
    return written


# ----------------------------------------------------------------------------- command line
def add_arguments(p) -> None:
    """The flags of ``python -m reference capture-report``."""
    from . import cli

    p.add_argument("run", help="a capture folder (python -m reference capture --out RUN)")
    p.add_argument("--compare", help="another capture of the same sequence (the other face model), shown beside it")
    p.add_argument("--out", required=True, type=cli.writable_folder, help="the report's folder")
    p.add_argument("--sequence", help="the sequence folder (default: the one the capture's capture.json names)")
    p.add_argument("--frames", help="frames of the contact sheet and the muscles, as 0-9 or 3,5 (default: spread "
                   "over the sequence, with the worst and a blurred one)")
    p.add_argument("--video", default="auto", choices=("auto", "mp4", "gif", "none"),
                   help="the video's kind (default auto: MP4 with imageio-ffmpeg installed, else GIF)")
    p.add_argument("--meshes", default="obj", choices=("obj", "ply", "none"),
                   help="the meshes per frame for Blender (default obj)")
    p.add_argument("--scale", type=cli.positive_float, help="the error scale's top in mm (default: from the errors)")


def command(args) -> int:
    """``python -m reference capture-report``: write the pictures, the video, the meshes and the tables."""
    first = load_run(args.run, args.sequence)
    frames = None
    if args.frames is not None:
        frames = [first.sequence.frames[i] for i in capture_mod.parse_frames(args.frames, len(first.sequence.frames))]
    written = report(first, args.out, compare=args.compare, sequence=args.sequence, frames=frames,
                     video_kind=None if args.video == "none" else args.video,
                     meshes=None if args.meshes == "none" else args.meshes, scale_mm=args.scale)
    print((Path(args.out) / "summary.md").read_text(encoding="utf-8"))
    print(f"wrote {', '.join(sorted(written))} to {args.out}")
    return 0
