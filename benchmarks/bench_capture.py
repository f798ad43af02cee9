"""Benchmark of a performance's capture: both face models over one sequence, on one and on two workers.

Makes a performance from the rig (:func:`reference.performance.make_performance`, ``--seed``; or
reads one, ``--sequence``), solves Eq. 14 once, then captures every frame with each face model
(``--models``: the blendshape rig held to [0, 1], the simulated face), once with each worker count
of ``--workers`` (joblib's process pool; the frames in ``--chunks`` contiguous chunks, so that
every worker count fits the same frames from the same starts and gives the same answer, which the
JSON checks).  Reported per model:

* the median and 90th-percentile mouth RMS against the truth (mm; the expression without the
  head's motion, as :mod:`reference.capture` measures it), the neutral's beside it, and the whole
  face's median;
* the controls used (weights above ``reference.capture.USED``) and the simulated face's
  activations used, medians over the frames;
* the jitter, the RMS of the second difference of the posed vertices over consecutive frames
  (mm), the truth's beside it;
* per worker count: the wall-clock seconds of the capture per frame (worker start and face
  building included; Eq. 14 is solved once beforehand and shared), the speed-up over the first
  count, a frame's fit in wall-clock and in CPU seconds (CPU well below wall: the worker waited
  for a core, other work sharing them), and each worker's peak resident memory (MB, the kernel's
  high-water mark of the process that fitted the frames, recorded with each frame);
* the machine and its load average (other work sharing the cores slows every count).

Choose parameters on one sequence and report on another: ``--seed`` (and ``--expressions``, the
expressions the sequence animates; for the ICT rig these are held out of the capture's basis)
make the development sequence different from the reported one, and both are in the JSON.

    python benchmarks/bench_capture.py --model small --frames 12 --seed 2 --json benchmarks/results/capture_small.json
    python benchmarks/bench_capture.py --ict ../shared/ict_face/ict_face.npz --frames 66 --json results/capture_ict.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from reference import capture, cli, io, performance

MODELS = ("blendshape", "muscle")


def _load() -> float | None:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else None


def _folder(value) -> Path:
    if not (Path(value) / "sequence.json").is_file():
        raise argparse.ArgumentTypeError(f"no sequence folder at {value} (a folder with sequence.json)")
    return Path(value)


def _memory(records: list) -> dict:
    """Each process's peak resident memory (MB) over the frames it fitted, by pid."""
    peaks = {}
    for r in records:
        proc = r.get("process", {})
        if "peak_rss_mb" in proc:
            peaks[proc["pid"]] = max(peaks.get(proc["pid"], 0.0), proc["peak_rss_mb"])
    return peaks


def _stat(summary: dict, key: str, which: str = "median", scale: float = 1.0):
    return scale * summary[key][which] if key in summary else None


def measure(seq, model: str, workers: list, chunks: int, light: Path, work: Path, iterations: dict | None,
            temporal: float = 0.0, fit=None, muscle_start: str = "rig") -> dict:
    """Capture ``seq`` with ``model`` once per worker count (each from the shared Eq. 14 in
    ``light``); the accuracy from the first count's run, the time and memory of each."""
    runs, first = {}, None
    for n in workers:
        out = work / f"{model}_{n}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        shutil.copy(light, out / "light.npz")
        load = _load()
        t0 = time.perf_counter()
        options = capture.CaptureOptions(face=model, chunks=chunks, iterations=iterations, temporal=temporal, frames=fit,
                                         muscle_start=muscle_start)
        res = capture.capture(seq.path, out, options, jobs=n, threads=1 if n == 1 else None)
        wall = time.perf_counter() - t0
        done = [r for r in res.records if r["status"] == "done"]
        peaks = _memory(res.records)
        runs[str(n)] = {"workers": n, "wall_s": wall, "seconds_per_frame": wall / len(res.records),
                        "fit_seconds_per_frame": float(np.mean([r["seconds"] for r in done])) if done else None,
                        "fit_cpu_seconds_per_frame": float(np.mean([r["cpu_seconds"] for r in done])) if done else None,
                        "peak_rss_mb": sorted(peaks.values()), "peak_rss_mb_max": max(peaks.values(), default=None),
                        "load_average_before": load, "load_average_after": _load(), "failed": res.summary["failed"]}
        w = capture.read_frames(out, res.records)["w"] if done else None
        if first is None:
            first = (res, w)
        else:
            same = w is not None and first[1] is not None and w.shape == first[1].shape
            runs[str(n)]["max_control_difference"] = float(np.abs(w - first[1]).max()) if same else None
        print(f"| {model} | {n} | {wall / len(res.records):.1f} | {runs[str(n)]['peak_rss_mb_max'] or 0:.0f} | "
              f"{len(res.summary['failed'])} |", flush=True)
    base = runs[str(workers[0])]["wall_s"]
    for n in workers:
        runs[str(n)]["speedup"] = base / runs[str(n)]["wall_s"]
    res = first[0]
    s = res.summary
    return {"model": model, "frames": s["frames"], "done": s["done"], "failed": s["failed"],
            "mouth_rms_median_mm": _stat(s, "mouth_rms", scale=10),
            "mouth_rms_p90_mm": _stat(s, "mouth_rms", "p90", 10),
            "face_rms_median_mm": _stat(s, "face_rms", scale=10),
            "neutral_mouth_rms_median_mm": _stat(s, "neutral_mouth_rms", scale=10),
            "controls_used_median": _stat(s, "controls_used"), "activations_used_median": _stat(s, "activations_used"),
            "jitter_mm": 10 * s["jitter"] if "jitter" in s else None,
            "truth_jitter_mm": 10 * s["truth_jitter"] if "truth_jitter" in s else None,
            "image_rms_median": _stat(s, "image_rms"), "curve_px_median": _stat(s, "curve_px"),
            "runs": runs, "folder": str(Path(res.out))}


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS, help="the stylised rig (default small)")
    p.add_argument("--ict", type=cli.existing_file, help="the ICT rig's ict_face.npz: capture its performance "
                   "instead (minutes a frame for the simulated face)")
    p.add_argument("--sequence", help="capture this sequence folder instead of making one")
    p.add_argument("--frames", type=cli.positive_int, default=12, help="frames of the performance made (default 12)")
    p.add_argument("--fit", help="the frames to capture, as 0-9 or 3,5,7-9 (default all): a part of a long "
                   "performance, at its own pace")
    p.add_argument("--size", type=cli.image_size, default=(320, 240), help="plate size WxH (default 320x240)")
    p.add_argument("--seed", type=cli.nonnegative_int, default=0, help="the performance's seed (default 0)")
    p.add_argument("--expressions", type=cli.listed(str), help="comma-separated expressions the performance "
                   "animates, one each (default: the rig's table, reference.performance)")
    p.add_argument("--models", type=cli.names(MODELS), default=list(MODELS), help="comma-separated face models")
    p.add_argument("--workers", type=cli.listed(cli.positive_int), default=[1, 2],
                   help="comma-separated worker counts (default 1,2)")
    p.add_argument("--chunks", type=cli.positive_int, default=2, help="contiguous chunks of frames (default 2)")
    p.add_argument("--iterations", type=cli.positive_int, help="dogleg iterations per stage (default "
                   "reference.capture.ITERATIONS)")
    p.add_argument("--temporal", type=cli.nonnegative_float, default=0.0,
                   help="lambda_t of the temporal term (default 0: off)")
    p.add_argument("--work", type=cli.writable_folder, help="keep the sequence and the captures here "
                   "(default: a temporary folder, removed)")
    p.add_argument("--muscle-start", choices=capture.MUSCLE_STARTS, default="rig",
                   help="where the simulated face's fit of a frame starts (reference.capture.CaptureOptions)")
    p.add_argument("--json", type=cli.writable_output, help="write the results here")
    args = p.parse_args(argv)
    if args.sequence is not None:
        p.check("--sequence", args.sequence, _folder)
    if args.fit is not None:  # its form now; its range once the sequence is known
        p.check("--fit", args.fit, lambda v: capture.parse_frames(v, 10 ** 9 if args.sequence else args.frames))
    rig = f"ict:{args.ict}" if args.ict else args.model
    label = "ict" if args.ict else args.model
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_capture_"))
    iterations = None if args.iterations is None else {k: args.iterations for k in capture.ITERATIONS}
    try:
        t0 = time.perf_counter()
        if args.sequence:
            seq = performance.load_sequence(args.sequence)
        else:
            options = performance.PerformanceOptions(frames=args.frames, size=args.size, seed=args.seed)
            seq = performance.make_performance(rig, work / "sequence", options, expressions=args.expressions)
        made = time.perf_counter() - t0
        # Eq. 14 once, shared by every run (the same plate and rig give the same light)
        held = list(seq.held_out) if performance.resolve_rig(seq.rig)[0] == "ict" else []
        model = capture.rig_model({"face": "blendshape", "rig": seq.rig, "hold_out": held})
        seq = performance.load_sequence(seq.path, model.curves, len(model.neutral))
        t0 = time.perf_counter()
        capture._light(seq, model, work, capture.LAM_ALBEDO, threads=1)  # what capture() solves first
        light_s = time.perf_counter() - t0
        print(f"{len(seq.frames)} frames of {seq.width}x{seq.height} from {seq.rig} (made in {made:.0f} s); "
              f"Eq. 14 in {light_s:.1f} s\n| model | workers | s / frame | peak MB | failed |\n|---|---|---|---|---|",
              flush=True)
        meta = json.loads((seq.path / "sequence.json").read_text())
        fit = None if args.fit is None else capture.parse_frames(args.fit, len(seq.frames))
        rows = [measure(seq, m, args.workers, args.chunks, work / "light.npz", work, iterations, args.temporal, fit,
                        args.muscle_start) for m in args.models]
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                          "machine": platform.machine(), "load_average": _load()},
              "date": time.strftime("%Y-%m-%d"), "rig": label, "sequence": {
                  "frames": len(seq.frames), "width": seq.width, "height": seq.height, "fps": seq.fps,
                  "seed": meta.get("seed", args.seed), "expressions": meta.get("expressions"),
                  "held_out": seq.held_out, "made_s": made, "path": None if not args.work else str(seq.path)},
              "settings": {"chunks": args.chunks, "workers": args.workers, "temporal": args.temporal,
                           "muscle_start": args.muscle_start if "muscle" in args.models else None,
                           "fitted_frames": None if fit is None else [seq.frames[i] for i in fit],
                           "iterations": iterations or dict(capture.ITERATIONS), "light_s": light_s},
              "command": "python benchmarks/bench_capture.py " + " ".join(sys.argv[1:] if argv is None else argv),
              "models": rows}
    if args.json:
        io.write_atomic(args.json, json.dumps(result, indent=1))
    for r in rows:
        print(f"{r['model']}: mouth RMS median {r['mouth_rms_median_mm']} mm, 90th percentile "
              f"{r['mouth_rms_p90_mm']} mm; controls used {r['controls_used_median']}, "
              f"jitter {r['jitter_mm']} mm (the truth's {r['truth_jitter_mm']})")
    return result


if __name__ == "__main__":
    cli.run(main)
