"""Capturing a performance: a sequence of frames fitted from monocular plates or from 3D (Sec. 8.3).

The paper's order, for a sequence folder of :mod:`reference.performance`:

1. **Eq. 14 once**: the SH light and the per-vertex albedo from the neutral plate, the neutral's
   shape known (the model's neutral; :func:`reference.fitting.fit_light_albedo`);
2. **per frame, Eq. 15 then Eq. 16**: the rotoscoped curves give the first guess
   (:func:`reference.fitting.fit_curves`), shape from shading refines it
   (:func:`reference.fitting.fit_shading`), the controls ``w`` and the head's rigid motion
   ``(theta, t)`` together (the paper tracked the head by hand), the weights held in [0, 1] and the
   jaw in the rig's range (``bounded``: what an animator accepts, and the comparison the issue asks
   for), warm-started from the previous frame's answer: its pose, and for the simulated face its
   flesh state (the simulation's last converged state is carried to the next solve when one face
   fits the frames in order, :class:`reference.face.MuscleFace`).  The simulated face's frame
   starts, by default, from that frame's fit of the rig it is built on (``muscle_start="rig"``:
   the rig's Eq. 15 and 16 from the frame before, then the simulated face's Eq. 16 alone over the
   expression weights, the jaw and the head held at the rig's), as the
   held-out fits of :mod:`reference.heldout` start from the rig's;
3. optionally a **temporal term** ``lambda_t |w_t - w_(t-1)|^2`` in both fits (``temporal``, off
   by default; its value is in each frame's record when on).

``geometry=True`` is the 3D variant: each frame's target surface (``truth.npz``'s ``x``, or a
folder of OBJ / PLY meshes named after the frames) fitted by Eq. 12-13
(:func:`reference.fitting.fit_geometry`), with the same chunks, records and resume.

Chunks and workers.  The frames are split into ``chunks`` contiguous runs; a chunk's first frame
is fitted cold (from the neutral pose, the simulation from rest), the others warm in order, so a
chunk's answer does not depend on where or after what it ran.  The chunks run in this process
(``jobs=1``), in joblib's process pool (loky, ``jobs`` workers) or on Dask (``scheduler="local"``:
a ``LocalCluster`` of ``jobs`` processes, one thread each; or a scheduler's address, whose workers
must see the same file system).  Each worker builds the face once and keeps it for every chunk it
runs (:func:`worker_face`, a cache keyed by the face's description: the rig's path and kind, so
what is shipped is a name and the precomputation happens once per worker); each caps its BLAS /
MKL / PARDISO threads so that workers times threads is the number of cores (threadpoolctl in the
worker, and ``OMP/MKL/OPENBLAS_NUM_THREADS`` set before the pool starts).

Files (``OUT``)::

    capture.json        the settings and their hash (a rerun with other settings is refused),
                        the sequence folder's path
    light.npz           Eq. 14's albedo (V, 3), gamma (9, 3), the plates' background
    frames/0000.npz     the fitted surface x (V, 3) posed, shape (V, 3) unposed, w, theta, t;
                        for the simulated face the flesh X (N, 3) and the activations a (M,)
    frames/0000.json    status ("done" or "failed" with its message), controls, rigid motion,
                        metrics, each stage's iterations and seconds, the frame's wall-clock and
                        CPU seconds (CPU below wall: the process waited for a core), the
                        settings' hash, the process that fitted it (pid, peak resident memory)
    summary.json, summary.txt   the table per frame and the summary

Each frame's files are written atomically when it finishes (the ``.npz`` first, the ``.json``
last: a frame is finished when its ``.json`` says so), so a run that is stopped (Ctrl-C, a
killed worker, a lost node) loses only the frames in flight, and a rerun into the same folder
skips the finished frames and fits the rest (a missing frame is warm-started from the recorded
frame before it, as the first run would have been).  A frame whose fit raises is recorded as
failed with its reason, and the chunk goes on from the last good frame.

Metrics (per frame; the summary's medians, 90th percentiles and means): against the truth when
the folder has one, the mouth's and the whole face's RMS distance of the expression (each surface
without its head motion: one image does not pin down the head's depth, so the posed error mostly
measures a slide along the view ray; the posed one is reported too), the neutral's mouth RMS
beside it; the image RMS over the fit's covered pixels; the drawn curves' RMS distance in pixels;
the controls used (``|w| > USED``) and the simulated face's activations above it; seconds; and
over the sequence the temporal jitter, the RMS of the second difference of the posed vertex
positions over consecutive fitted frames (the truth's beside it).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import fitting, io, performance, render
from .errors import InputError, as_positive
from .face import BlendshapeFace, euler_rotation
from .rig import N_JAW, Rig

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["FORMAT", "VERSION", "FaceSpec", "CaptureOptions", "CaptureResult", "capture", "worker_face", "read_frames",
           "summarise", "format_summary", "parse_frames", "rig_model", "sequence_digest", "USED"]

FORMAT = "reference-capture"
VERSION = 1
KINDS = ("blendshape", "muscle")
MUSCLE_STARTS = ("rig", "previous")  # CaptureOptions.muscle_start
USED = 1e-3
"""A weight or an activation counts as used above this."""
MOUTH_RADIUS = 2.0  # cm around the lips: the mouth region of reference.heldout.mouth_region
# Iterations per frame.  Warm-started, a frame is a small change from the one before: on the tiny
# face at 160 x 120 the shading fit's mouth RMS stopped changing (below 0.01 mm) after 10-12 dogleg
# iterations; curves converge in fewer.  A cold chunk start uses the same budget.
ITERATIONS = {"curves": 15, "shading": 15, "geometry": 30}
LAM_ALBEDO = 1.0  # Eq. 14's smoothness (reference.fitting.ALBEDO_SMOOTHNESS)


@dataclass(frozen=True)
class FaceSpec:
    """What a worker needs to build the face: its kind, the rig (as the command line names it) and
    the expressions held out of the rig's basis (the ICT rig's; none for a stylised rig)."""

    kind: str
    rig: str
    hold_out: tuple = ()


_FACES: dict = {}  # FaceSpec -> (model, face): one per process, built on first use
_MODELS: dict = {}  # FaceSpec -> the rig's model, read once per process (the ICT rig's conversion takes seconds)


def _load_model(spec: FaceSpec) -> io.FaceModel:
    if spec not in _MODELS:
        _MODELS[spec] = _read_model(spec)
    return _MODELS[spec]


def _read_model(spec: FaceSpec) -> io.FaceModel:
    kind, path = performance.resolve_rig(spec.rig)
    if kind == "ict":
        from . import ict

        return ict.from_ict(path, hold_out=spec.hold_out)
    if spec.hold_out:
        raise InputError(f"hold_out: only the ICT rig is built without expressions; {spec.rig!r} holds "
                         f"{', '.join(spec.hold_out)} in its basis")
    return io.load(path)


def worker_face(spec: FaceSpec):
    """``(model, face)`` for ``spec``, built once per process and kept (the workers' cache: the
    simulated face's precomputation, the ICT rig's 20 s of meshing, happen once per worker, not
    per chunk).  The blendshape face is the rig (Eq. 1-2); the simulated face is
    :func:`reference.experiments.make_setup`'s (a stylised rig) or
    :func:`reference.heldout.make_heldout`'s (the ICT rig, its skin a plate)."""
    if spec not in _FACES:
        if spec.kind not in KINDS:
            raise InputError(f"face: expected one of {', '.join(KINDS)}, got {spec.kind!r}")
        rig_kind, path = performance.resolve_rig(spec.rig)
        if spec.kind == "muscle" and rig_kind == "ict":
            from . import heldout

            h = heldout.make_heldout(path, names=spec.hold_out)
            _FACES[spec] = (h.model, h.muscle)
        elif spec.kind == "muscle":
            from . import experiments

            model = _load_model(spec)
            _FACES[spec] = (model, experiments.make_setup(model).muscle)
        else:
            model = _load_model(spec)
            _FACES[spec] = (model, BlendshapeFace(Rig.from_model(model)))
    return _FACES[spec]


def _cold(face) -> None:
    """Forget what the face carries from earlier fits (the simulated face's last state and its
    derivatives), so that a chunk's first frame starts cold wherever it runs."""
    sim = getattr(face, "sim", None)
    if sim is not None:
        face.release()  # its last result's factorisation freed, its derivatives dropped
        sim.last = None


def _box(model, n_w: int) -> tuple[np.ndarray, np.ndarray]:
    """Bounds on ``p = (w, theta, t)``: weights in [0, 1], the jaw in the rig's range
    (:func:`reference.ict.jaw_range`), the head free."""
    from .ict import jaw_range

    lo, hi = jaw_range(model)
    K = n_w - 6
    return (np.concatenate([np.zeros(K), lo, np.full(6, -np.inf)]),
            np.concatenate([np.ones(K), hi, np.full(6, np.inf)]))


def parse_frames(text: str, n: int) -> list[int]:
    """Frame indices from ``"A-B"`` (inclusive), ``"A"`` or a comma-separated list of them, each in
    ``[0, n)``; in order, without repeats."""
    chosen = []
    for part in (s.strip() for s in str(text).split(",")):
        if not part:
            continue
        a, _, b = part.partition("-")
        try:
            lo, hi = int(a), int(b) if b else int(a)
        except ValueError:
            raise InputError(f"frames: expected ranges such as 0-9 or 3,5,7-9, got {text!r}") from None
        if not 0 <= lo <= hi < n:
            raise InputError(f"frames: {part!r} is outside the sequence's frames 0-{n - 1}")
        chosen.extend(range(lo, hi + 1))
    if not chosen:
        raise InputError(f"frames: expected at least one frame, got {text!r}")
    return sorted(set(chosen))


# ----------------------------------------------------------------------------- one frame
def _unposed(x, rigid) -> np.ndarray:
    """``x`` without the head motion ``rigid = (theta, t)``: ``R^T (x - t)`` row-wise."""
    return (np.asarray(x) - rigid[3:]) @ euler_rotation(rigid[:3])


def _rms(d) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(d) ** 2, axis=-1))))


def _metrics(ctx, k: int, face, pose, x, shape) -> dict:
    """A frame's numbers against its truth (when the folder has one) and its controls."""
    K = face.n_controls - 6
    m = {"controls_used": int(np.sum(np.abs(pose.w[:K]) > USED))}
    truth = ctx["truth"]
    if truth is not None:
        i = ctx["sequence"].frames.index(ctx["names"][k])
        rigid = truth["rigid"][i] if "rigid" in truth else np.zeros(6)
        expression = _unposed(truth["x"][i], rigid)
        mouth = ctx["mouth"]
        e = shape - expression
        m.update(mouth_rms=_rms(e[mouth]), face_rms=_rms(e), posed_rms=_rms(x - truth["x"][i]),
                 neutral_mouth_rms=_rms((ctx["model"].neutral - expression)[mouth]))
    return m


def _held(ctx, pose) -> tuple[np.ndarray, np.ndarray]:
    """The bounds of the simulated face's fit from the rig's answer ``pose``: its expression
    weights in the capture's box, the jaw and the head held at the rig's.  One image hardly tells
    a jaw's slide along the camera's axis from the head's; free, the simulated face's shading fit
    of the ICT performance's frame 20 moved the jaw 5 mm in depth and tripled the mouth's error,
    where the simulated face at the rig's answer was as close as the rig."""
    p = pose.pack()
    K = len(pose.w) - N_JAW
    lo, hi = (np.array(b, dtype=float) for b in ctx["box"]) if ctx["box"] is not None else \
        (np.full(len(p), -np.inf), np.full(len(p), np.inf))
    lo[K:], hi[K:] = p[K:], p[K:]
    return lo, hi


def _stages(ctx, k: int, face, start, temporal, stages: dict, role: str = "own"):
    """The fit of frame ``k`` with ``face`` from ``start``: Eq. 12-13 against the frame's target in
    3D, else Eq. 15 then Eq. 16 on its plate.  ``role``: ``"own"`` (the face's own fit, in the
    capture's box), ``"rig"`` (the same, its stages named ``"rig ..."``: the guide of a simulated
    fit) or ``"refine"`` (the last stage alone, from the rig's answer ``start``; on a plate the jaw
    and the head held there, :func:`_held`).  Each stage's iterations, error and seconds go into
    ``stages``; returns the last stage's fit and the frame's image numbers."""
    s, seq, name = ctx["settings"], ctx["sequence"], ctx["names"][k]
    prefix, last_only = ("rig " if role == "rig" else ""), role == "refine"
    box = _held(ctx, start) if last_only and not s["geometry"] else ctx["box"]  # in 3D the depth is seen
    t0 = time.perf_counter()
    if s["geometry"]:
        fit = fitting.fit_geometry(face, ctx["target"](name), pose0=start, lam=1e-6, bounds=box,
                                   max_iter=s["iterations"]["geometry"])
        stages[prefix + "geometry"] = {"iterations": int(fit.result.nit), "rms": fit.report["rms_error"],
                                       "seconds": time.perf_counter() - t0}
        return fit, {}
    plate = seq.plate(name)
    drawn_curves = fitting.DrawnCurves(ctx["model"].curves, seq.curves(name))
    pose = start
    if not last_only:
        curves = fitting.fit_curves(face, seq.camera, drawn_curves, pose0=start, lam=s["lam_curves"],
                                    bounds=box, temporal=temporal, max_iter=s["iterations"]["curves"])
        stages[prefix + "curves"] = {"iterations": int(curves.result.nit),
                                     "curve_rms_px": curves.report["curve_rms_px"],
                                     "seconds": time.perf_counter() - t0,
                                     **{k_: curves.report[k_] for k_ in ("temporal",) if k_ in curves.report}}
        pose, t0 = curves.pose, time.perf_counter()
    light = ctx["light"]
    fit = fitting.fit_shading(face, ctx["renderer"], plate, light["albedo"], light["gamma"], pose,
                              drawn_curves, temporal,
                              fitting.ShadingOptions(lam_curves=s["lam_shading_curves"], lam_prior=s["lam_prior"]),
                              bounds=box, max_iter=s["iterations"]["shading"])
    stages[prefix + "shading"] = {"iterations": int(fit.result.nit), "image_rms": fit.report["image_rms"],
                                  "seconds": time.perf_counter() - t0,
                                  **{k_: fit.report[k_] for k_ in ("temporal",) if k_ in fit.report}}
    d = drawn_curves.residuals(seq.camera, fit.x).reshape(-1, 2)
    return fit, {"image_rms": fit.report["image_rms"], "curve_px": _rms(d)}


def _fit_frame(ctx, k: int, face, start, w_previous) -> tuple[dict, dict]:
    """Fit frame ``k`` of the chunk from ``start`` (a Pose); ``(record fields, arrays)``.  With a
    guide (the simulated face with ``muscle_start="rig"``) the rig is fitted first, from
    ``start``, and the simulated face from the rig's answer: only its last stage (Eq. 16, or
    Eq. 12-13 in 3D) and only its expression weights (:func:`_held`), the other stages' work done
    by the rig at a fraction of the cost."""
    s = ctx["settings"]
    temporal = fitting.Temporal(w_previous, s["temporal"]) if w_previous is not None else None
    stages = {}
    guide = ctx.get("guide")
    if guide is not None:
        guided, _ = _stages(ctx, k, guide, start, temporal, stages, role="rig")
        fit, extra = _stages(ctx, k, face, guided.pose, temporal, stages, role="refine")
    else:
        fit, extra = _stages(ctx, k, face, start, temporal, stages)
    pose = fit.pose
    shape = face.evaluate(pose.w)
    metrics = {**_metrics(ctx, k, face, pose, fit.x, shape), **extra}
    arrays = {"x": fit.x, "shape": shape, "w": pose.w, "theta": pose.theta, "t": pose.t}
    if hasattr(face, "activations"):
        a = face.activations(pose.w)
        arrays.update(X=face.state(pose.w), a=a)
        metrics["activations_used"] = int(np.sum(a > USED))
    names = face.names
    record = {"n_controls": face.n_controls - 6, "n_muscles": len(arrays["a"]) if "a" in arrays else 0,
              "w": pose.w.tolist(), "theta": pose.theta.tolist(), "t": pose.t.tolist(),
              "controls": {n: float(v) for n, v in zip(names, pose.w) if abs(v) > USED},
              "metrics": metrics, "stages": stages}
    if temporal:
        value = float(s["temporal"] * np.sum((pose.w - w_previous) ** 2))
        record["temporal"] = {"lambda": s["temporal"], "value": value}
    return record, arrays


def _process() -> dict:
    """The process that fitted a frame: its id and its peak resident memory so far (MB; the
    kernel's high-water mark, ``getrusage``), what a worker of a cluster needs."""
    try:
        import resource
    except ImportError:  # a platform without it
        return {"pid": os.getpid()}
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux, bytes on macOS
    return {"pid": os.getpid(), "peak_rss_mb": peak / (2 ** 20 if sys.platform == "darwin" else 2 ** 10)}


def _frame_paths(out: Path, name: str) -> tuple[Path, Path]:
    return out / "frames" / f"{name}.json", out / "frames" / f"{name}.npz"


def _finished(out: Path, name: str, digest: str) -> dict | None:
    """The record of a finished frame of this run's settings, or ``None``."""
    jpath, npath = _frame_paths(out, name)
    try:
        record = json.loads(jpath.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return None
    if record.get("settings") != digest or record.get("status") != "done" or not npath.is_file():
        return None
    return record


def _save_frame(out: Path, name: str, record: dict, arrays: dict | None) -> None:
    jpath, npath = _frame_paths(out, name)
    if arrays is not None:
        with io.atomic_open(npath) as fh:
            np.savez(fh, **arrays)
    io.write_atomic(jpath, json.dumps(record, indent=1))


def _context(job: dict, model, face) -> dict:
    """What every frame of a chunk reads: the sequence, the renderer, the light, the truth."""
    from .heldout import mouth_region

    seq = job["sequence"]
    s = job["settings"]
    ctx = {"settings": s, "sequence": seq, "model": model, "names": job["names"], "truth": seq.truth(),
           "box": _box(model, face.n_controls) if s["bounded"] else None}
    # the simulated face's guide: the rig it is built on, with the same controls (muscle_start="rig")
    ctx["guide"] = BlendshapeFace(face.sim.rig) if hasattr(face, "sim") and s.get("muscle_start") == "rig" else None
    ctx["mouth"] = mouth_region(model, MOUTH_RADIUS) if {"lip_upper", "lip_lower"} <= set(model.groups) \
        else np.arange(len(model.neutral))
    if s["geometry"]:
        ctx["target"] = _targets(seq, s["targets"], ctx["truth"])
    else:
        light = job["light"]
        ctx["light"] = light
        ctx["renderer"] = render.Renderer(seq.camera, model.triangles, len(model.neutral),
                                          background=tuple(light["background"]))
    return ctx


def _targets(seq, folder, truth):
    """``name -> (V, 3)``: the 3D variant's target of a frame (a mesh of the folder, or the truth)."""
    if folder is None:
        return lambda name: truth["x"][seq.frames.index(name)]

    def target(name):
        return _read_mesh(Path(folder), name)

    return target


def _read_mesh(folder: Path, name: str) -> np.ndarray:
    import trimesh

    for suffix in (".obj", ".ply"):
        p = folder / f"{name}{suffix}"
        if p.is_file():
            return np.asarray(trimesh.load(p, process=False, force="mesh").vertices, dtype=float)
    raise InputError(f"{folder}: no mesh {name}.obj or {name}.ply for frame {name!r}")


def _capture_chunk(job: dict, on_frame=None) -> list[dict]:
    """Fit one chunk's frames in order (the first cold, the rest warm), writing each frame's files
    when it finishes; finished frames of the same settings are read back, not fitted.  Runs in a
    worker (joblib, Dask) or in the calling process; ``on_frame(record)`` after each frame."""
    from contextlib import nullcontext

    limit = nullcontext()
    if job.get("threads"):
        from threadpoolctl import threadpool_limits

        limit = threadpool_limits(limits=job["threads"])
    with limit:
        return _chunk(job, on_frame)


def _chunk(job: dict, on_frame) -> list[dict]:
    model, face = worker_face(job["face"])
    ctx = _context(job, model, face)
    out, digest = Path(job["out"]), job["settings_hash"]
    s = job["settings"]
    _cold(face)
    previous, previous_name, carried = None, None, True  # the last good pose; whether the face holds its state
    records = []
    for k, name in enumerate(job["names"]):  # the chunk's frames, in order: each starts from the one before
        done = _finished(out, name, digest)
        if done is not None:
            previous = fitting.Pose(np.array(done["w"]), np.array(done["theta"]), np.array(done["t"]))
            previous_name, carried = name, False
            records.append(done)
            continue
        if previous is not None and not carried and hasattr(face, "sim"):
            face.evaluate(previous.w)  # the simulated face's flesh at the frame before, to warm-start from
        start = previous if previous is not None else fitting.Pose(np.zeros(face.n_controls))
        w_prev = previous.w if (previous is not None and s["temporal"] > 0) else None
        record = {"frame": name, "index": job["sequence"].frames.index(name), "chunk": job["chunk"],
                  "settings": digest, "start": f"warm from {previous_name}" if previous is not None else "cold"}
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            fields, arrays = _fit_frame(ctx, k, face, start, w_prev)
        except Exception as err:  # noqa: BLE001 - any failure of one frame is that frame's record
            from .cli import one_line

            record.update(status="failed", message=f"{type(err).__name__}: {one_line(err)}",
                          seconds=time.perf_counter() - t0)
            _save_frame(out, name, record, None)
            log.warning(f"capture: frame {name} failed: {record['message']}")
            carried = False  # the face's state is wherever the failure left it
        else:
            record.update(status="done", message="", seconds=time.perf_counter() - t0,
                          cpu_seconds=time.process_time() - c0, **fields, process=_process())
            _save_frame(out, name, record, arrays)
            previous = fitting.Pose(arrays["w"].copy(), arrays["theta"].copy(), arrays["t"].copy())
            previous_name, carried = name, True
        records.append(record)
        if on_frame is not None:
            on_frame(record)
    return records


# ----------------------------------------------------------------------------- the run
@dataclass
class CaptureResult:
    """The outcome of :func:`capture`: the folder, the records in frame order, the summary."""

    out: Path
    records: list
    summary: dict
    settings: dict = field(default_factory=dict)


class _Progress:
    """A line per finished frame (logged) with the elapsed time and an estimate of what is left,
    and a progress bar on a terminal (tqdm, on stderr)."""

    def __init__(self, total: int, done: int):
        from tqdm import tqdm

        self.total, self.done, self.fresh, self.t0 = total, done, 0, time.perf_counter()
        self.bar = tqdm(total=total, initial=done, desc="    capture", unit="frame", leave=False,
                        disable=not sys.stderr.isatty())
        self.lock = threading.Lock()

    def __call__(self, record: dict) -> None:
        with self.lock:
            self.done += 1
            self.fresh += 1
            elapsed = time.perf_counter() - self.t0
            eta = elapsed / self.fresh * (self.total - self.done)
            m = record.get("metrics", {})
            what = f"mouth {10 * m['mouth_rms']:.2f} mm, " if "mouth_rms" in m else ""
            status = record["status"] if record["status"] != "done" else f"{what}{record['seconds']:.1f} s"
            self.bar.update(1)
            log.info(f"capture: frame {record['frame']} {status} ({self.done}/{self.total}, "
                     f"elapsed {elapsed:.0f} s, ETA {eta:.0f} s)")

    def close(self):
        self.bar.close()


class _Watcher(threading.Thread):
    """Polls the frames folder while workers run, and reports each frame record that is written
    (a new file, or a newer one than at the start: a failed frame fitted again)."""

    def __init__(self, out: Path, names, digest: str, progress, period: float = 0.25):
        super().__init__(daemon=True)
        self.out, self.names, self.digest, self.progress, self.period = out, list(names), digest, progress, period
        self.stamp = {n: self._mtime(n) for n in self.names}
        self.halt = threading.Event()

    def _mtime(self, name):
        try:
            return _frame_paths(self.out, name)[0].stat().st_mtime_ns
        except OSError:
            return None

    def poll(self):
        for n in self.names:
            stamp = self._mtime(n)
            if stamp is None or stamp == self.stamp[n]:
                continue
            try:
                record = json.loads(_frame_paths(self.out, n)[0].read_text(encoding="utf-8"))
            except (OSError, json.JSONDecodeError):
                continue
            self.stamp[n] = stamp
            if record.get("settings") == self.digest:
                self.progress(record)

    def run(self):
        while not self.halt.wait(self.period):
            self.poll()

    def stop(self):
        self.halt.set()
        self.join()
        self.poll()


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # a platform without affinity
        return os.cpu_count() or 1


THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")


class _ThreadEnvironment:
    """The workers' thread caps in the environment while a pool starts and runs (restored after)."""

    def __init__(self, threads: int):
        self.threads, self.saved = threads, {}

    def __enter__(self):
        for k in THREAD_VARIABLES:
            self.saved[k] = os.environ.get(k)
            os.environ[k] = str(self.threads)

    def __exit__(self, *exc):
        for k, v in self.saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _execute(jobs: list, n_workers: int, scheduler, progress, out: Path, names, digest: str,
             threads: int | None) -> None:
    """Run the chunks: here in order, in joblib's process pool, or on Dask, each worker's BLAS
    threads capped at ``threads`` (default the cores over the workers; here: no cap unless given)."""
    if scheduler is None and n_workers == 1:
        for job in jobs:
            job["threads"] = threads
            _capture_chunk(job, progress)
        return
    threads = threads or max(1, _cores() // n_workers)
    for job in jobs:
        job["threads"] = threads
    watcher = _Watcher(out, names, digest, progress)
    watcher.start()
    try:
        with _ThreadEnvironment(threads):
            if scheduler is None:
                from joblib import Parallel, delayed, parallel_config

                with parallel_config(backend="loky", inner_max_num_threads=threads):
                    for _ in Parallel(n_jobs=n_workers, return_as="generator_unordered")(
                            delayed(_capture_chunk)(job) for job in jobs):
                        pass
            else:
                _dask(jobs, n_workers, scheduler)
    finally:
        watcher.stop()


def _dask(jobs: list, n_workers: int, scheduler: str) -> None:
    """The chunks on Dask: a local cluster of ``n_workers`` processes with one thread each, or the
    scheduler at ``scheduler``; each chunk one task (its worker keeps the face for the next)."""
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as err:
        raise ImportError(f"scheduler={scheduler!r} needs dask.distributed (pip install 'dask[distributed]', "
                          f"the [cluster] extra): {err}") from None
    cluster = None
    if scheduler == "local":
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        futures = client.map(_capture_chunk, jobs, pure=False)
        for f in as_completed(futures):
            f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _settings(seq, spec: FaceSpec, frames: list, chunks: int, o: CaptureOptions) -> dict:
    return {"sequence": sequence_digest(seq), "face": spec.kind, "rig": spec.rig, "hold_out": list(spec.hold_out),
            "frames": [seq.frames[i] for i in frames], "chunks": chunks, "temporal": float(o.temporal),
            "geometry": o.geometry, "targets": None if o.targets is None else str(Path(o.targets).resolve()),
            "iterations": {**ITERATIONS, **(o.iterations or {})}, "bounded": o.bounded, "lam_curves": o.lam_curves,
            "lam_shading_curves": o.lam_shading_curves, "lam_prior": o.lam_prior, "lam_albedo": o.lam_albedo,
            **({"muscle_start": o.muscle_start} if spec.kind == "muscle" else {})}


def sequence_digest(seq) -> str:
    """The hash of a sequence's ``sequence.json`` (its frames, camera, rig): a capture's settings
    name the sequence they fitted by it."""
    return hashlib.sha256((Path(seq.path) / "sequence.json").read_bytes()).hexdigest()[:16]


def rig_model(settings: dict) -> io.FaceModel:
    """The rig's model a capture of these settings (``capture.json``'s) fitted with: read once per
    process (the ICT rig built without the held-out expressions)."""
    return _load_model(FaceSpec(settings["face"], settings["rig"], tuple(settings.get("hold_out", ()))))


def _hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:16]


def _prepare(out: Path, settings: dict, digest: str, restart: bool, sequence: Path) -> None:
    """Refuse a folder that holds another run's capture (unless ``restart``, which clears it);
    write this run's ``capture.json`` (the settings, their hash, and where the sequence was read:
    :mod:`reference.capture_viz` finds the plates there)."""
    meta_path = out / "capture.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = {}
        if old.get("hash") != digest and not restart:
            differ = sorted(k for k in set(settings) | set(old.get("settings", {}))
                            if settings.get(k) != old.get("settings", {}).get(k))
            raise InputError(f"{meta_path}: this folder holds a capture with other settings (differing in "
                             f"{', '.join(differ) or 'format'}); pass --restart (restart=True) to replace it, "
                             "or choose another output folder")
        if old.get("hash") != digest or restart:
            shutil.rmtree(out / "frames", ignore_errors=True)
            for name in ("light.npz", "summary.json", "summary.txt"):
                (out / name).unlink(missing_ok=True)
    io.write_atomic(meta_path, json.dumps({"format": FORMAT, "version": VERSION, "hash": digest,
                                           "sequence_path": str(Path(sequence).resolve()),
                                           "settings": settings}, indent=1))
    (out / "frames").mkdir(parents=True, exist_ok=True)


def _light(seq, model, out: Path, lam_albedo: float, threads: int | None = None) -> dict:
    """Eq. 14 on the neutral plate (the model's neutral shape), from a grey albedo and a flat light;
    the background is the plate's border (the median of its outermost pixels).  Kept in
    ``light.npz`` so that a rerun fits its frames under the very same light.  ``threads`` caps the
    BLAS threads of its dense least squares (27 columns, a row per covered pixel and colour): on
    two busy cores the tiny face's 40 alternations took 13 s uncapped and 4 s with one thread."""
    from contextlib import nullcontext

    path = out / "light.npz"
    if path.is_file():
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    plate = seq.plate(seq.neutral)
    border = np.concatenate([plate[0], plate[-1], plate[:, 0], plate[:, -1]])
    background = np.median(border, axis=0)
    renderer = render.Renderer(seq.camera, model.triangles, len(model.neutral), background=tuple(background))
    flat = np.zeros((9, 3))
    flat[0] = 0.8 / render.SH_CONSTANTS[0]
    grey = np.full((len(model.neutral), 3), 0.6)
    limit = nullcontext()
    if threads:
        from threadpoolctl import threadpool_limits

        limit = threadpool_limits(limits=threads)
    with limit:
        fit = fitting.fit_light_albedo(renderer, model.neutral, plate, grey, flat, lam=lam_albedo)
    light = {"albedo": fit["albedo"], "gamma": fit["gamma"], "background": background, "rms": np.array(fit["rms"])}
    with io.atomic_open(path) as fh:
        np.savez(fh, **light)
    log.info(f"capture: light and albedo from the neutral plate (Eq. 14), image RMS {fit['rms']:.4f}")
    return light


@dataclass(frozen=True, kw_only=True)
class CaptureOptions:
    """What a capture fits and how: the settings a capture's folder is known by (``capture.json``;
    a rerun with the same ones resumes, other ones are refused unless ``restart``).

    Attributes
    ----------
    face : ``"blendshape"`` or ``"muscle"``
    rig : the rig to capture with (default: the one ``sequence.json`` names)
    hold_out : expressions to build the rig without (default: ``sequence.json``'s ``held_out``,
        for the ICT rig; a sequence made from the full rig is captured by the rig without them)
    chunks : contiguous runs of frames, each started cold (default 1: every frame warm but the first)
    frames : indices, or a string such as ``"0-9,12"`` (:func:`parse_frames`); default all
    temporal : ``lambda_t`` of the temporal term (0: off)
    geometry, targets : the 3D variant (Eq. 12-13) against ``truth.npz``'s surfaces or a folder of
        ``FRAME.obj`` / ``FRAME.ply`` meshes
    iterations : dogleg iterations per stage (``curves``, ``shading``, ``geometry``; :data:`ITERATIONS`)
    bounded : weights in [0, 1] and the jaw in the rig's range
    lam_curves, lam_shading_curves, lam_prior : the weights of Eq. 15 (``lam``) and Eq. 16
        (:func:`reference.fitting.fit_shading`'s ``lam_curves``, ``lam_prior``)
    lam_albedo : Eq. 14's smoothness of the albedo
    muscle_start : where the simulated face's fit of a frame starts: ``"rig"`` (default), from that
        frame's fit of the rig it is built on (the rig's curves and shading fits from the frame
        before, then the simulated face's Eq. 16 alone over the expression, the jaw and the head
        held at the rig's: :func:`_held`; as the held-out fits start from the rig's;
        ``docs/results/capture.md``), or ``"previous"``, from the frame before's simulated answer
        (both of Eq. 15 and 16 with the simulated face)
    """

    face: str = "blendshape"
    rig: str | None = None
    hold_out: tuple | None = None
    chunks: int = 1
    frames: object = None
    temporal: float = 0.0
    geometry: bool = False
    targets: object = None
    iterations: dict | None = None
    bounded: bool = True
    lam_curves: float = 1.0
    lam_shading_curves: float = 1e-4
    lam_prior: float = 1e-2
    lam_albedo: float = LAM_ALBEDO
    muscle_start: str = "rig"

    def __post_init__(self):
        if self.muscle_start not in MUSCLE_STARTS:
            raise InputError(f"muscle_start: expected one of {', '.join(MUSCLE_STARTS)}, got {self.muscle_start!r}")
        if self.face not in KINDS:
            raise InputError(f"face: expected one of {', '.join(KINDS)}, got {self.face!r}")
        as_positive("chunks", self.chunks)
        temporal = as_positive("temporal", self.temporal, allow_zero=True)
        if self.geometry and temporal > 0:
            raise InputError("temporal: the temporal term is a term of the image fits (Eq. 15-16); the 3D variant "
                             "fits each frame's target alone")
        if self.targets is not None and not Path(self.targets).is_dir():
            raise InputError(f"targets: no folder {self.targets}")
        unknown = set(self.iterations or {}) - set(ITERATIONS)
        if unknown:
            raise InputError(f"iterations: unknown stage(s) {sorted(unknown)}; expected {', '.join(ITERATIONS)}")


def capture(sequence, out="capture", options: CaptureOptions | None = None, jobs: int = 1,
            scheduler: str | None = None, threads: int | None = None, restart: bool = False) -> CaptureResult:
    """Capture a sequence folder with one face model (module docstring).

    Parameters
    ----------
    sequence : a sequence folder (:mod:`reference.performance`) or a loaded :class:`~reference.performance.Sequence`
    out : the capture's folder (made if missing); a rerun with the same options resumes there
    options : :class:`CaptureOptions`: the face, the rig, the frames, the fit's weights
    jobs : processes (1: this one); ``scheduler``: ``None`` (joblib's loky pool when ``jobs > 1``),
        ``"local"`` (a Dask LocalCluster of ``jobs`` processes) or a Dask scheduler's address
    threads : BLAS / MKL threads per worker and of Eq. 14's solve (default: the cores over the
        workers; in this process, no cap).  On a machine that other work shares, fewer threads
        than cores avoid the threads' contention: the tiny face's shading fit took 12 s with two
        OpenBLAS threads on two busy cores and 2.7 s with one.
    restart : replace a capture with other options in ``out`` (else refused)
    """
    o = CaptureOptions() if options is None else options
    if not isinstance(o, CaptureOptions):
        raise InputError(f"options: expected CaptureOptions, got {type(o).__name__}")
    jobs = int(as_positive("jobs", jobs))
    threads = None if threads is None else int(as_positive("threads", threads))
    spec, model, seq = _capture_model(sequence, o)
    chosen = _chosen_frames(o.frames, len(seq.frames))
    chunks = min(int(o.chunks), len(chosen))
    settings = _settings(seq, spec, chosen, chunks, o)
    digest = _hash(settings)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _prepare(out, settings, digest, restart, seq.path)
    if o.targets is not None:  # every target there and of the model's size, before any fit
        for i in chosen:
            v = _read_mesh(Path(o.targets), seq.frames[i])
            if v.shape != model.neutral.shape:
                raise InputError(f"{o.targets}: the mesh of frame {seq.frames[i]!r} has {len(v)} vertices, the "
                                 f"model {len(model.neutral)}")
    light = None if o.geometry else _light(seq, model, out, o.lam_albedo, threads)
    names = [seq.frames[i] for i in chosen]
    pieces = [list(p) for p in np.array_split(np.array(names), chunks) if len(p)]
    jobs_list = [{"face": spec, "sequence": seq, "out": str(out), "names": [str(n) for n in piece], "chunk": c,
                  "settings": settings, "settings_hash": digest, "light": light} for c, piece in enumerate(pieces)]
    n_workers = min(jobs, len(jobs_list))
    finished = sum(_finished(out, n, digest) is not None for n in names)
    engine = "this process" if scheduler is None and n_workers == 1 else \
        f"{n_workers} joblib workers" if scheduler is None else f"Dask ({scheduler}, {n_workers} workers)"
    log.info(f"capture: {len(names)} frames of {seq.path} with the {spec.kind} face of {spec.rig} "
             f"({len(pieces)} chunks on {engine}; {finished} already done)")
    progress = _Progress(len(names), finished)
    try:
        _execute(jobs_list, n_workers, scheduler, progress, out, names, digest, threads)
    finally:
        progress.close()
    records = [json.loads(_frame_paths(out, n)[0].read_text(encoding="utf-8")) for n in names]
    summary = summarise(out, records, seq)
    io.write_atomic(out / "summary.json", json.dumps({"summary": summary, "frames": records}, indent=1))
    io.write_atomic(out / "summary.txt", format_summary(records, summary) + "\n")
    return CaptureResult(out, records, summary, settings)


def _capture_model(sequence, o: CaptureOptions):
    """``(spec, model, sequence)``: the face to capture with, its rig's model, and the sequence read
    against it.  The folder's structure is checked before the rig is read; its curves and truth
    against the rig after; the 3D variant needs target meshes or the folder's truth."""
    first = sequence if isinstance(sequence, performance.Sequence) else performance.load_sequence(sequence)
    rig = str(o.rig or first.rig)
    hold_out = o.hold_out
    if hold_out is None:  # the sequence's held-out expressions apply to the rig they were held out of
        hold_out = first.held_out if performance.resolve_rig(rig)[0] == "ict" else ()
    spec = FaceSpec(o.face, rig, tuple(hold_out))
    model = _load_model(spec)
    seq = performance.load_sequence(first.path, model.curves, len(model.neutral))
    if o.geometry and o.targets is None and not (seq.path / "truth.npz").is_file():
        raise InputError(f"{seq.path}: geometry=True needs target meshes (targets=FOLDER) or the folder's truth.npz")
    return spec, model, seq


def _chosen_frames(frames, n: int) -> list:
    """The frame indices to capture: all, those of a string such as ``"0-9,12"``, or those given."""
    chosen = list(range(n)) if frames is None else \
        parse_frames(frames, n) if isinstance(frames, str) else sorted(set(int(f) for f in frames))
    if not chosen or chosen[0] < 0 or chosen[-1] >= n:
        raise InputError(f"frames: expected indices in [0, {n}), got {frames!r}")
    return chosen


# ----------------------------------------------------------------------------- reading back, summary
def read_frames(out, records=None) -> dict:
    """The arrays of a capture's finished frames, stacked in frame order: ``names``, ``x (F, V, 3)``,
    ``shape``, ``w (F, n)``, ``theta``, ``t`` and, for the simulated face, ``a (F, M)`` and
    ``X (F, N, 3)``; frames that failed are left out (``names`` says which are in)."""
    out = Path(out)
    if records is None:
        records = json.loads((out / "summary.json").read_text(encoding="utf-8"))["frames"]
    names = [r["frame"] for r in records if r["status"] == "done"]
    stacked = {"names": names}
    for n in names:
        with np.load(_frame_paths(out, n)[1]) as z:
            for k in z.files:
                stacked.setdefault(k, []).append(z[k])
    return {k: (np.stack(v) if k != "names" else v) for k, v in stacked.items()}


def _jitter(x, index) -> float:
    """RMS of ``x_(i+1) - 2 x_i + x_(i-1)`` over the frames whose two neighbours are fitted too."""
    index = np.asarray(index)
    if len(index) < 3:
        return float("nan")
    mid = np.flatnonzero((index[1:-1] - index[:-2] == 1) & (index[2:] - index[1:-1] == 1)) + 1
    if not mid.size:
        return float("nan")
    d2 = x[mid + 1] - 2 * x[mid] + x[mid - 1]  # (F', V, 3)
    return _rms(d2)


def summarise(out, records: list, seq=None) -> dict:
    """The sequence's numbers: medians, 90th percentiles and means of the frames' metrics, the
    frames that failed, the jitter of the fit (and of the truth, on the same frames)."""
    done = [r for r in records if r["status"] == "done"]
    summary = {"frames": len(records), "done": len(done), "failed": [r["frame"] for r in records
                                                                     if r["status"] != "done"]}
    keys = sorted({k for r in done for k in r["metrics"]})
    for k in keys:
        v = np.array([r["metrics"][k] for r in done if k in r["metrics"]], dtype=float)
        summary[k] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "mean": float(v.mean())}
    sec = np.array([r["seconds"] for r in done], dtype=float)
    if sec.size:
        summary["seconds"] = {"median": float(np.median(sec)), "p90": float(np.percentile(sec, 90)),
                              "mean": float(sec.mean()), "total": float(sec.sum())}
    if done:
        arrays = read_frames(out, records)
        index = np.array([r["index"] for r in done])
        jitter = _jitter(arrays["x"], index)
        truth = seq.truth() if seq is not None else None
        if np.isfinite(jitter):  # three consecutive frames at least
            summary["jitter"] = jitter
            if truth is not None:
                summary["truth_jitter"] = _jitter(truth["x"][index], index)
    return summary


def format_summary(records: list, summary: dict) -> str:
    """A text table, one row per frame (lengths in mm), and the summary's lines."""
    lines = [f"{'frame':>6s} {'status':>7s} {'mouth':>8s} {'face':>8s} {'neutral':>8s} {'image':>7s} "
             f"{'curves':>7s} {'used':>5s} {'active':>6s} {'s':>6s}"]

    def mm(m, k):
        return f"{10 * m[k]:6.2f}mm" if k in m else f"{'-':>8s}"

    for r in records:
        m = r.get("metrics", {})
        if r["status"] != "done":
            lines.append(f"{r['frame']:>6s} {'failed':>7s}  {r.get('message', '')[:80]}")
            continue
        lines.append(f"{r['frame']:>6s} {'done':>7s} {mm(m, 'mouth_rms')} {mm(m, 'face_rms')} "
                     f"{mm(m, 'neutral_mouth_rms')} {m.get('image_rms', float('nan')):7.4f} "
                     f"{m.get('curve_px', float('nan')):5.2f}px {m['controls_used']:5d} "
                     f"{m.get('activations_used', '-'):>6} {r['seconds']:6.1f}")
    s = summary
    lines.append(f"{s['done']} of {s['frames']} frames fitted" + (f"; failed: {', '.join(s['failed'])}"
                                                                 if s["failed"] else ""))
    labels = (("mouth_rms", "mouth RMS"), ("face_rms", "face RMS"), ("neutral_mouth_rms", "neutral's mouth RMS"))
    for k, label in labels:
        if k in s:
            lines.append(f"{label}: median {10 * s[k]['median']:.2f} mm, 90th percentile {10 * s[k]['p90']:.2f} mm")
    if "jitter" in s:
        truth = f" (the truth's {10 * s['truth_jitter']:.3f} mm)" if "truth_jitter" in s else ""
        lines.append(f"jitter (RMS second difference): {10 * s['jitter']:.3f} mm{truth}")
    if "seconds" in s:
        lines.append(f"seconds per frame: median {s['seconds']['median']:.1f}, mean {s['seconds']['mean']:.1f}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- command line
def add_arguments(p) -> None:
    """The flags of ``python -m reference capture``."""
    from . import cli

    p.add_argument("sequence", help="a sequence folder (python -m reference performance writes one)")
    p.add_argument("--model", required=True, choices=KINDS, help="the face model: blendshape or muscle")
    p.add_argument("--rig", help="tiny, small, ict[:PATH] or a model file (default: the rig sequence.json names)")
    p.add_argument("--out", required=True, type=cli.writable_folder, help="the capture's folder")
    p.add_argument("--chunks", type=cli.positive_int, default=1, help="contiguous runs of frames, each started "
                   "cold (default 1)")
    p.add_argument("--jobs", type=cli.positive_int, default=1, help="worker processes (default 1: this one)")
    p.add_argument("--scheduler", help="Dask: 'local' (a local cluster of --jobs processes) or a scheduler's "
                   "address (default: joblib's process pool)")
    p.add_argument("--temporal", type=cli.nonnegative_float, default=0.0,
                   help="lambda_t of the temporal term |w_t - w_(t-1)|^2 (default 0: off)")
    p.add_argument("--frames", help="frames to fit, as 0-9 or 3,5,7-9 (default all)")
    p.add_argument("--iterations", type=cli.positive_int, help="dogleg iterations per stage (default: "
                   "reference.capture.ITERATIONS)")
    p.add_argument("--restart", action="store_true", help="replace a capture with other settings in --out")
    p.add_argument("--geometry", action="store_true", help="the 3D variant: fit each frame's target surface "
                   "(Eq. 12-13)")
    p.add_argument("--targets", help="with --geometry: a folder of FRAME.obj / FRAME.ply (default truth.npz)")
    p.add_argument("--muscle-start", choices=MUSCLE_STARTS, default="rig",
                   help="with --model muscle: start each frame from that frame's rig fit (rig, the default) or "
                        "from the frame before's simulated answer (previous)")


def command(args) -> int:
    """``python -m reference capture``: capture a sequence and print the table."""
    if args.rig is not None:
        performance.resolve_rig(args.rig)
    iterations = None if args.iterations is None else {k: args.iterations for k in ITERATIONS}
    options = CaptureOptions(face=args.model, rig=args.rig, chunks=args.chunks, temporal=args.temporal,
                             frames=args.frames, geometry=args.geometry, targets=args.targets, iterations=iterations,
                             muscle_start=args.muscle_start)
    result = capture(args.sequence, args.out, options, jobs=args.jobs, scheduler=args.scheduler, restart=args.restart)
    print(format_summary(result.records, result.summary))
    print(f"wrote {result.out}/frames/, summary.json and summary.txt")
    return 1 if result.summary["failed"] else 0
