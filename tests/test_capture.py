"""A performance made from the tiny face, and its capture: the folder format and its refusals, the
capture's answer against the truth, workers, resume, a killed run, a failing frame, Dask; what
the artist looks at (reference.capture_viz: pictures, video, meshes, tables).

One serial run (the module's fixture) is the reference of the others; each other run starts from
its light and albedo (Eq. 14, the same for every run of this sequence: ``light.npz`` is read
back when present), so that a test pays only for the frames it fits."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from reference import capture, capture_viz, fitting, performance
from reference.errors import InputError

REPO = Path(__file__).resolve().parents[1]
FRAMES, SIZE = 4, (160, 120)
ITER = {k: 5 for k in capture.ITERATIONS}  # what --iterations 5 gives, so the CLI's runs compare
OPTIONS = {"chunks": 2, "iterations": ITER}


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    return performance.make_performance("tiny", tmp_path_factory.mktemp("seq") / "tiny",
                                        performance.PerformanceOptions(frames=FRAMES, size=SIZE, seed=3))


@pytest.fixture(scope="module")
def serial(seq, tmp_path_factory):
    """The reference run: this process, two chunks, one BLAS thread (as each of two workers)."""
    return capture.capture(seq.path, tmp_path_factory.mktemp("cap") / "serial",
                           capture.CaptureOptions(face="blendshape", **OPTIONS), threads=1)


@pytest.fixture(scope="module")
def parallel(serial, seq, tmp_path_factory):
    """The same capture on two joblib workers (loky processes)."""
    out = seeded(serial, tmp_path_factory.mktemp("cap") / "parallel")
    return capture.capture(seq.path, out, capture.CaptureOptions(face="blendshape", **OPTIONS), jobs=2)


def seeded(serial, out: Path) -> Path:
    """A fresh capture folder holding the serial run's Eq. 14 (light, albedo), which a capture
    reads back instead of solving it again."""
    out.mkdir(parents=True)
    shutil.copy(serial.out / "light.npz", out / "light.npz")
    return out


def controls(out) -> np.ndarray:
    return capture.read_frames(out)["w"]


def test_the_performance_folder_reads_back(seq, tiny):
    again = performance.load_sequence(seq.path, tiny.curves, len(tiny.neutral))
    assert again.frames == [f"{k:04d}" for k in range(FRAMES)] and (again.width, again.height) == SIZE
    truth = again.truth()
    assert truth["x"].shape == (FRAMES, len(tiny.neutral), 3)
    assert truth["w"].shape == (FRAMES, tiny.blendshape_deltas.shape[0] + 6)
    assert truth["blurred"].sum() == 1 and not truth["blurred"][0]  # the fastest-moving frame, never the first
    assert np.abs(truth["rigid"][:, :3]).max() < np.radians(5)  # a few degrees
    assert truth["w"][:, :-6].max() > 0.4 and truth["w"][:, -6].max() > 0.05  # expressions, and the jaw opens
    plates = [again.plate(n) for n in again.frames]
    assert plates[0].shape == (SIZE[1], SIZE[0], 3) and 0 <= plates[0].min() and plates[0].max() <= 1
    assert np.abs(plates[1] - plates[2]).mean() > 1e-3  # the face moves
    raw = [json.loads((seq.path / "curves" / f"{n}.json").read_text()) for n in again.frames]
    assert set(raw[0]) == set(tiny.curves)
    assert sum(p is None for r in raw for c in r.values() for p in c) > 0  # some points dropped
    # the drawn points lie on the truth's projected curves, to the artist's noise (0.5 px)
    d = [fitting.curve_residuals(again.camera, truth["x"][k], tiny.curves, again.curves(n))
         for k, n in enumerate(again.frames) if not truth["blurred"][k]]
    rms = np.sqrt(np.mean(np.concatenate(d) ** 2) * 2)
    assert 0.2 < rms < 1.0


def _edit_json(path, change):
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def _resize_plate(path):
    from PIL import Image

    Image.new("RGB", (100, 80)).save(path)


BAD_SEQUENCES = [  # (case, how to spoil a copy of the folder, the file named, a phrase of the refusal)
    ("missing plate", lambda s: (s / "plates" / "0002.png").unlink(), "plates/0002.png", "missing"),
    ("missing neutral plate", lambda s: (s / "plates" / "neutral.png").unlink(), "plates/neutral.png", "neutral"),
    ("plate of another size", lambda s: _resize_plate(s / "plates" / "0001.png"), "plates/0001.png", "100x80"),
    ("camera size mismatch", lambda s: _edit_json(s / "sequence.json", lambda d: d["camera"].update(width=320)),
     "sequence.json", "camera"),
    ("curve off the image", lambda s: _edit_json(s / "curves" / "0001.json",
                                                 lambda d: d["eye_upper_L"].__setitem__(0, [500.0, 10.0])),
     "curves/0001.json", "off the 160x120 image"),
    ("unknown curve name", lambda s: _edit_json(s / "curves" / "0000.json", lambda d: d.update(nose=[[1.0, 2.0]])),
     "curves/0000.json", "'nose' is not one of the model's"),
    ("curve point not a pair", lambda s: _edit_json(s / "curves" / "0000.json",
                                                    lambda d: d.update(eye_upper_L=[[1.0]])),
     "curves/0000.json", "expected points [u, v]"),
    ("missing curves file", lambda s: (s / "curves" / "0003.json").unlink(), "curves/0003.json", "missing"),
    ("wrong version", lambda s: _edit_json(s / "sequence.json", lambda d: d.update(version=2)),
     "sequence.json", "version"),
    ("wrong format", lambda s: _edit_json(s / "sequence.json", lambda d: d.update(format="video")),
     "sequence.json", "format"),
    ("frames repeated", lambda s: _edit_json(s / "sequence.json", lambda d: d.update(frames=["0000", "0000"])),
     "sequence.json", "more than once"),
    ("not JSON", lambda s: (s / "sequence.json").write_text("{oops"), "sequence.json", "not valid JSON"),
    ("truth of other frames", lambda s: np.savez(s / "truth.npz", x=np.zeros((2, 481, 3))), "truth.npz", "x: expected"),
]


@pytest.mark.parametrize("case, spoil, named, phrase", BAD_SEQUENCES, ids=[r[0] for r in BAD_SEQUENCES])
def test_a_bad_sequence_is_refused_in_one_line(seq, tiny, tmp_path, case, spoil, named, phrase):
    bad = tmp_path / "seq"
    shutil.copytree(seq.path, bad)
    performance.load_sequence(bad, tiny.curves, len(tiny.neutral))  # the copy itself is fine
    spoil(bad)
    with pytest.raises(InputError) as err:
        performance.load_sequence(bad, tiny.curves, len(tiny.neutral))
    message = str(err.value)
    assert "\n" not in message and str(bad / named) in message and phrase in message, message


P, C = performance.PerformanceOptions, performance.CurveNoise
BAD_PERFORMANCE_OPTIONS = [  # (the record, its fields, the field the refusal names)
    (P, dict(frames=0), "PerformanceOptions.frames"),
    (P, dict(frames=2.5), "PerformanceOptions.frames"),
    (P, dict(fps=-24.0), "PerformanceOptions.fps"),
    (P, dict(size=(160, 0)), "PerformanceOptions.size"),
    (P, dict(size="big"), "PerformanceOptions.size"),
    (P, dict(seed=-1), "PerformanceOptions.seed"),
    (P, dict(noise=np.nan), "PerformanceOptions.noise"),
    (P, dict(blur=-1), "PerformanceOptions.blur"),
    (P, dict(blur_samples=0), "PerformanceOptions.blur_samples"),
    (P, dict(light=np.zeros((4, 3))), "PerformanceOptions.light"),
    (P, dict(curves={"drop": 0.1}), "PerformanceOptions.curves"),
    (C, dict(noise_px=-0.5), "CurveNoise.noise_px"),
    (C, dict(drop=1.0), "CurveNoise.drop"),
    (C, dict(drop=np.nan), "CurveNoise.drop"),
    (C, dict(density=0), "CurveNoise.density"),
]


@pytest.mark.parametrize("record, fields, named", BAD_PERFORMANCE_OPTIONS,
                         ids=[f"{r[2]} {k}" for k, r in enumerate(BAD_PERFORMANCE_OPTIONS)])
def test_a_bad_performance_option_is_refused_by_name(record, fields, named):
    record()  # the defaults are fine
    with pytest.raises(InputError, match=named.replace(".", r"\.") + ": expected"):
        record(**fields)


def test_make_performance_takes_its_settings_as_one_record(tmp_path):
    with pytest.raises(InputError, match="options: expected a PerformanceOptions"):
        performance.make_performance("tiny", tmp_path / "s", {"frames": 2})
    with pytest.raises(TypeError):  # the settings are no longer loose keywords
        performance.make_performance("tiny", tmp_path / "s", frames=2)


def test_capture_beats_the_neutral_and_records_every_frame(serial, seq):
    """The blendshape face captured from the plates: each frame done, its files there, and on the
    sharp frames where the neutral misses the mouth by more than 2 mm, the fit well inside that.
    (The blurred frame averages a quarter of this short sequence's motion: its plate shows no one
    pose, and its fit is left out of the margin.)"""
    assert [r["status"] for r in serial.records] == ["done"] * FRAMES
    assert [r["start"] for r in serial.records] == ["cold", "warm from 0000", "cold", "warm from 0002"]  # 2 chunks
    for name in seq.frames:
        assert (serial.out / "frames" / f"{name}.json").is_file() and (serial.out / "frames" / f"{name}.npz").is_file()
    m = [r["metrics"] for r in serial.records]
    fit, neutral = np.array([x["mouth_rms"] for x in m]), np.array([x["neutral_mouth_rms"] for x in m])
    far = (neutral > 0.2) & ~seq.truth()["blurred"]
    assert far.any() and np.all(fit[far] < 0.6 * neutral[far]), (fit, neutral)
    sharp = ~seq.truth()["blurred"]
    assert np.all(fit[sharp] < 0.15)  # cm: no sharp frame far off
    assert all(x["curve_px"] < 3.0 and x["image_rms"] < 0.06 for x in m)
    s = json.loads((serial.out / "summary.json").read_text())["summary"]
    assert s["done"] == FRAMES and not s["failed"] and np.isfinite(s["jitter"]) and s["truth_jitter"] > 0
    assert "mouth RMS: median" in (serial.out / "summary.txt").read_text()


def test_two_joblib_workers_give_the_serial_answer(serial, parallel):
    assert np.abs(controls(parallel.out) - controls(serial.out)).max() < 1e-10
    assert [r["start"] for r in parallel.records] == [r["start"] for r in serial.records]
    # two worker processes fitted them, each recording its peak memory
    pids = {r["chunk"]: r["process"]["pid"] for r in parallel.records}
    assert len(set(pids.values())) == 2 and os.getpid() not in pids.values()
    assert all(r["process"]["peak_rss_mb"] > 10 and r["cpu_seconds"] > 0 for r in parallel.records)


def test_a_rerun_fits_only_the_missing_frame(serial, seq, tmp_path, monkeypatch):
    out = tmp_path / "resume"
    shutil.copytree(serial.out, out)
    for suffix in (".json", ".npz"):
        (out / "frames" / f"0003{suffix}").unlink()
    calls = []
    fit_shading = fitting.fit_shading
    monkeypatch.setattr(fitting, "fit_shading", lambda *a, **k: calls.append(1) or fit_shading(*a, **k))
    again = capture.capture(seq.path, out, capture.CaptureOptions(face="blendshape", **OPTIONS), threads=1)
    assert len(calls) == 1  # one frame fitted; the other three read back
    assert again.records[3]["start"] == "warm from 0002"  # from the recorded frame before it
    assert np.abs(controls(out) - controls(serial.out)).max() < 1e-12


def test_other_settings_are_refused_and_restart_replaces(serial, seq, tmp_path):
    out = tmp_path / "other"
    shutil.copytree(serial.out, out)
    with pytest.raises(InputError, match=r"capture.json: this folder holds a capture with other settings "
                                         r"\(differing in temporal\)"):
        capture.capture(seq.path, out, capture.CaptureOptions(face="blendshape", temporal=0.5, **OPTIONS))
    one = capture.capture(seq.path, out, capture.CaptureOptions(face="blendshape", frames="0", geometry=True),
                          restart=True)
    assert len(one.records) == 1 and sorted(p.name for p in (out / "frames").iterdir()) == ["0000.json", "0000.npz"]
    assert not (out / "light.npz").exists()  # the image capture's light went with it


def test_a_failing_frame_is_recorded_and_the_others_go_on(serial, seq, tmp_path, monkeypatch):
    calls = []
    fit_shading = fitting.fit_shading

    def flaky(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise FloatingPointError("the renderer met a NaN")
        return fit_shading(*a, **k)

    monkeypatch.setattr(fitting, "fit_shading", flaky)
    res = capture.capture(seq.path, seeded(serial, tmp_path / "flaky"),
                          capture.CaptureOptions(face="blendshape", frames="0-2", iterations=ITER), threads=1)
    status = [r["status"] for r in res.records]
    assert status == ["done", "failed", "done"]
    assert res.records[1]["message"] == "FloatingPointError: the renderer met a NaN"
    assert res.records[2]["start"] == "warm from 0000"  # from the last good frame
    assert res.summary["failed"] == ["0001"] and "failed" in (tmp_path / "flaky" / "summary.txt").read_text()
    assert not (tmp_path / "flaky" / "frames" / "0001.npz").exists()
    # drawn and tabled all the same: the failed frame's tiles blank, its row says why
    run = capture_viz.load_run(res.out)
    sheet = capture_viz.contact_sheet(tmp_path / "sheet.png", run, frames=["0000", "0001"])
    assert drawn_fraction(sheet) > 0.2
    rows = capture_viz.frame_table(run)
    assert [r["status"] for r in rows] == status and rows[1]["message"] == res.records[1]["message"]
    assert rows[1]["mouth_rms_mm"] is None and rows[2]["mouth_rms_mm"] > 0


def test_the_temporal_term_is_reported_when_on(serial, seq, tmp_path):
    res = capture.capture(seq.path, seeded(serial, tmp_path / "temporal"),
                          capture.CaptureOptions(face="blendshape", frames="0-1", temporal=2.0, iterations=ITER),
                          threads=1)
    first, second = res.records
    assert "temporal" not in first  # a cold frame has no frame before it
    w0, w1 = np.array(first["w"]), np.array(second["w"])
    assert second["temporal"]["lambda"] == 2.0
    assert second["temporal"]["value"] == pytest.approx(2.0 * np.sum((w1 - w0) ** 2), rel=1e-12)
    assert second["temporal"]["value"] > 0 and "temporal" in second["stages"]["shading"]


def test_the_3d_variant_finds_the_rigs_own_frames(seq, tmp_path):
    """Eq. 12-13 per frame against truth.npz: the truth is the rig's, so the fit reaches it."""
    res = capture.capture(seq.path, tmp_path / "geometry",
                          capture.CaptureOptions(face="blendshape", geometry=True, frames="0-2"))
    assert [r["status"] for r in res.records] == ["done"] * 3
    assert max(r["metrics"]["mouth_rms"] for r in res.records) < 1e-3  # cm
    assert max(r["metrics"]["neutral_mouth_rms"] for r in res.records) > 0.1
    with pytest.raises(InputError, match="temporal term is a term of the image fits"):
        capture.capture(seq.path, tmp_path / "geometry2",
                        capture.CaptureOptions(face="blendshape", geometry=True, temporal=1.0))


def _wait_for(path: Path, proc, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise AssertionError(f"no {path} (the capture exited with {proc.returncode})")
        time.sleep(0.1)


def test_a_killed_run_is_finished_by_a_rerun(serial, parallel, seq, tmp_path):
    """kill -9 of the capture's process group (the command and its workers) once a frame is
    written; a rerun into the same folder completes it, and equals the clean run.  (The rerun's
    two workers are the pool the parallel run left, its faces built.)"""
    out = seeded(serial, tmp_path / "killed")
    argv = [sys.executable, "-m", "reference", "capture", str(seq.path), "--model", "blendshape", "--out", str(out),
            "--chunks", "2", "--jobs", "2", "--iterations", "5"]
    proc = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait_for(out / "frames" / "0000.json", proc, 120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    done = sorted(p.name for p in (out / "frames").glob("*.json"))
    assert "0000.json" in done
    again = capture.capture(seq.path, out, capture.CaptureOptions(face="blendshape", **OPTIONS), jobs=2)
    assert [r["status"] for r in again.records] == ["done"] * FRAMES
    assert np.abs(controls(out) - controls(serial.out)).max() < 1e-10


def drawn_fraction(png) -> float:
    """The share of a picture's pixels that are not white (a blank picture: 0)."""
    from PIL import Image

    with Image.open(png) as im:
        rgb = np.asarray(im.convert("RGB"), dtype=float)
    return float(np.mean(np.abs(rgb - 255).sum(axis=2) > 30))


def _number(text):
    return None if text == "" else float(text)


def test_the_report_draws_both_captures_and_tables_their_records(serial, parallel, seq, tmp_path):
    """capture-report on two captures of the sequence: every picture drawn, the tables the
    frames' records, the video a picture per frame, a mesh per frame and model for Blender."""
    import csv

    from reference.__main__ import main

    out = tmp_path / "report"
    assert main(["capture-report", str(serial.out), "--compare", str(parallel.out), "--out", str(out),
                 "--meshes", "obj"]) == 0
    for png in ("contact_sheet.png", "heat_maps.png"):
        assert drawn_fraction(out / png) > 0.1, png
    runs = capture_viz._runs([capture_viz.load_run(serial.out), capture_viz.load_run(parallel.out)])
    chosen = capture_viz.choose_frames(runs)
    worst = max(serial.records, key=lambda r: r["metrics"]["mouth_rms"])["frame"]
    assert worst in chosen and seq.frames[int(np.flatnonzero(seq.truth()["blurred"])[0])] in chosen
    # the per-frame table: each capture's records, in mm
    with open(out / "frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * FRAMES and [r["frame"] for r in rows[:FRAMES]] == seq.frames
    assert {r["model"] for r in rows} == {r.label for r in runs} and len({r.label for r in runs}) == 2
    for row, rec in zip(rows[:FRAMES], serial.records):
        assert _number(row["mouth_rms_mm"]) == pytest.approx(10 * rec["metrics"]["mouth_rms"], rel=1e-12)
        assert int(row["controls_used"]) == rec["metrics"]["controls_used"] and row["status"] == "done"
        assert _number(row["seconds"]) == pytest.approx(rec["seconds"], rel=1e-12)
    with open(out / "summary.csv", newline="") as fh:
        summary = list(csv.DictReader(fh))
    assert _number(summary[0]["mouth_rms_p90_mm"]) == pytest.approx(10 * serial.summary["mouth_rms"]["p90"])
    assert _number(summary[0]["jitter_mm"]) == pytest.approx(10 * serial.summary["jitter"])
    md = (out / "frames.md").read_text()
    assert md.count("\n| 0002 |") == 2 and "| frame | model | status |" in md
    assert "![contact sheet](contact_sheet.png)" in (out / "report.md").read_text()
    # the video: one picture per frame
    import imageio.v2 as imageio

    (video,) = [p for p in out.iterdir() if p.name.startswith("capture.")]
    with imageio.get_reader(video) as reader:
        pictures = [im for im in reader]
    assert len(pictures) == FRAMES and pictures[0].shape[0] > 200 and pictures[0].std() > 10
    # the meshes: a folder per model and the truth, one OBJ per frame, the fitted surface as stored
    import trimesh

    folders = sorted(p.name for p in (out / "meshes").iterdir())
    assert len(folders) == 3 and "truth" in folders
    assert all(len(list((out / "meshes" / f).glob("*.obj"))) == FRAMES for f in folders)
    mesh = trimesh.load(out / "meshes" / folders[0] / "0002.obj", process=False)
    fitted = capture.read_frames(serial.out if "serial" in folders[0] else parallel.out)["x"][2]
    assert np.abs(np.asarray(mesh.vertices) - fitted).max() < 1e-5


def test_the_gif_has_a_picture_per_frame(serial, tmp_path):
    from PIL import Image

    path = capture_viz.video(tmp_path / "v", capture_viz.load_run(serial.out), kind="gif")
    assert path.suffix == ".gif"
    with Image.open(path) as im:
        assert im.n_frames == FRAMES


def test_a_report_of_another_sequence_is_refused(serial, tmp_path):
    other = performance.make_performance("tiny", tmp_path / "other",
                                         performance.PerformanceOptions(frames=2, size=(80, 60), seed=4))
    with pytest.raises(InputError, match="not the sequence the capture in .* fitted"):
        capture_viz.load_run(serial.out, sequence=other.path)
    with pytest.raises(InputError, match="capture.json: missing"):
        capture_viz.load_run(tmp_path)
    with pytest.raises(InputError, match="video: expected auto, mp4 or gif"):
        capture_viz.report(serial.out, tmp_path / "r", video_kind="avi")


@pytest.mark.slow
def test_a_dask_local_cluster_gives_the_serial_answer(serial, seq, tmp_path):
    """Two Dask worker processes of one thread each (a real LocalCluster) give the serial run."""
    pytest.importorskip("dask.distributed")
    res = capture.capture(seq.path, tmp_path / "dask", capture.CaptureOptions(face="blendshape", **OPTIONS), jobs=2,
                          scheduler="local")
    assert [r["status"] for r in res.records] == ["done"] * FRAMES
    assert np.abs(controls(res.out) - controls(serial.out)).max() < 1e-10


@pytest.mark.slow
@pytest.mark.parametrize("start", ["rig", "previous"])
def test_the_muscle_face_captures_two_frames(seq, tmp_path, start):
    """The simulated face through the same pipeline: its flesh and activations recorded; from the
    frame's rig fit (the rig's curves and shading, then its own shading) or from the frame
    before's answer (its own curves and shading)."""
    res = capture.capture(seq.path, tmp_path / "muscle",
                          capture.CaptureOptions(face="muscle", frames="1-2", iterations={"curves": 3, "shading": 3},
                                                 muscle_start=start))
    assert [r["status"] for r in res.records] == ["done", "done"]
    stages = {"rig": ["rig curves", "rig shading", "shading"], "previous": ["curves", "shading"]}[start]
    assert [list(r["stages"]) for r in res.records] == [stages, stages]
    arrays = capture.read_frames(res.out)
    assert arrays["a"].shape[0] == 2 and arrays["X"].shape[2] == 3 and arrays["a"].max() > 0
    # frame 2, warm from frame 1 (frame 1 is the motion-blurred one: three iterations do not beat the neutral there)
    assert res.records[1]["metrics"]["mouth_rms"] < res.records[1]["metrics"]["neutral_mouth_rms"]
    run = capture_viz.load_run(res.out)
    for path in (capture_viz.muscle_pictures(tmp_path / "muscles.png", run),
                 capture_viz.heat_maps(tmp_path / "h.png", run)):
        assert drawn_fraction(path) > 0.1


def test_the_muscle_start_is_checked_and_part_of_the_settings(seq):
    """A simulated capture's start is one of its settings: a bad one is refused by name, and a
    folder captured from one start does not resume with the other (their digests differ); the
    rig's capture has no such setting (its folders resume as before)."""
    with pytest.raises(ValueError, match="muscle_start"):
        capture.CaptureOptions(face="muscle", muscle_start="rest")
    spec = capture.FaceSpec("muscle", seq.rig)
    rig_start, previous = (capture._settings(seq, spec, [0], 1, capture.CaptureOptions(face="muscle", muscle_start=m))
                           for m in ("rig", "previous"))
    assert rig_start["muscle_start"] == "rig" and previous["muscle_start"] == "previous"
    assert capture._hash(rig_start) != capture._hash(previous)
    plain = capture._settings(seq, capture.FaceSpec("blendshape", seq.rig), [0], 1, capture.CaptureOptions())
    assert "muscle_start" not in plain


def test_the_simulated_refinement_holds_the_rigs_jaw_and_head():
    """From the rig's answer, the simulated face refines the expression weights only: the jaw and
    the head are held at the rig's (one image hardly tells their depths apart), the weights keep
    the capture's box, or stay free where it has none."""
    K = 4
    pose = fitting.Pose(np.concatenate([np.full(K, 0.3), np.arange(6) * 0.01]), np.array([0.1, 0, 0]),
                        np.array([0, 0, 50.0]))
    box = (np.zeros(K + 12), np.ones(K + 12))
    lo, hi = capture._held({"box": box}, pose)
    p = pose.pack()
    assert np.array_equal(lo[:K], box[0][:K]) and np.array_equal(hi[:K], box[1][:K])
    assert np.array_equal(lo[K:], p[K:]) and np.array_equal(hi[K:], p[K:])
    assert box[0][K] == 0.0 and box[1][K] == 1.0  # the capture's own box is left as it was
    lo, hi = capture._held({"box": None}, pose)
    assert np.all(np.isinf(lo[:K])) and np.array_equal(hi[K:], p[K:])
