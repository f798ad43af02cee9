# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 14: capturing a performance (Sec. 8.3)
#
# Lesson 9 fitted one image.  The paper's job is a *performance*: 66 frames of an actor, each
# fitted from its plate, with the light solved once and every frame starting from the one
# before.  This lesson captures a short performance of the tiny stylised face end to end:
#
# 1. make the performance (no actor's plates ship with the kit): plates, rotoscoped curves and
#    the truth, as a sequence folder (`reference.performance`);
# 2. solve the light and the albedo once, on the neutral plate (Eq. 14);
# 3. fit every frame from its curves (Eq. 15), then its shading (Eq. 16), warm-started from the
#    frame before, optionally with a temporal term (`reference.capture`);
# 4. the same capture on two worker processes, which must give the same answer;
# 5. what a capture artist looks at: a contact sheet of plates, fits and their errors, and the
#    weights over the frames as a heat map (`reference.capture_viz`).
#
# About a minute at its default size (8 frames of 160 x 120, the blendshape rig; the simulated
# face takes minutes a frame, `python -m reference capture SEQ --model muscle`); `REFERENCE_SMOKE=1`
# captures 2 of the 8 frames at 96 x 72, in seconds.  The command line does the same:
# `python -m reference performance`, `capture` and `capture-report` (docs/capture.md).

# %%
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np

from reference import capture, capture_viz, gradcheck, performance, viz

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
FRAMES, SIZE = 8, ((96, 72) if SMOKE else (160, 120))
CAPTURED = "2-3" if SMOKE else None  # the frames to capture (None: all)
ITERATIONS = {"curves": 4, "shading": 4} if SMOKE else {"curves": 10, "shading": 10}
t_start = time.perf_counter()

# %% [markdown]
# ## Step 1: a performance to capture
#
# `make_performance` animates the rig's expressions with smooth envelopes (a smoothstep onset,
# a hold, an offset; neighbours overlap), opens and closes the jaw once, turns the head by a
# few degrees, renders each frame under one spherical-harmonics light with sensor noise
# (motion blur on the fastest frame, like the paper's frame 1134), and draws the truth's lip
# and eye contours with pixel noise and a few points dropped, as an artist would rotoscope
# them.  The truth (`truth.npz`) is kept beside the plates, so the capture can be scored.

# %%
seq = performance.make_performance("tiny", OUT / "14_sequence",
                                   performance.PerformanceOptions(frames=FRAMES, size=SIZE, seed=7))
truth = seq.truth()
print(f"{len(seq.frames)} frames of {seq.width}x{seq.height} at {seq.fps:g} fps in {seq.path}; "
      f"motion-blurred: {[f for f, b in zip(seq.frames, truth['blurred']) if b]}")
print("sequence.json:", json.dumps({k: v for k, v in json.loads((seq.path / "sequence.json").read_text()).items()
                                    if k in ("format", "version", "fps", "width", "height", "neutral", "rig")}))
checks["frames made"] = len(seq.frames)

# %% [markdown]
# ## Step 2: the light and the albedo, once (Eq. 14)
#
# On the neutral plate $I_0$, whose shape is the rig's neutral $n$, the image is linear in the
# albedo $c$ for a fixed light $\gamma$ and linear in $\gamma$ for a fixed albedo:
#
# $$\min_{c,\,\gamma}\; \big\| I(n;\, c, \gamma) - I_0 \big\|^2 + \lambda_c\, c^\top L\, c,$$
#
# with $L$ the mesh's graph Laplacian (neighbouring vertices get similar albedo).  The capture
# alternates the two linear least-squares solves until the energy stops decreasing, and keeps
# the answer in `OUT/light.npz`: every frame is fitted under this one light.
#
# ## Step 3: every frame, warm-started (Eq. 15, Eq. 16, the temporal term)
#
# A frame's unknowns are the controls $w = (b, j)$ and the head's rigid motion $(\theta, t)$,
# $x(w, \theta, t) = R(\theta)\, x(w) + t$.  First the curves (Eq. 15): each drawn point $q$
# against the closest point $c(q)$ of the projected model curve of the same name,
#
# $$E_{15} = \sum_q \big\| q - c\big(q;\ \Pi\, x(w, \theta, t)\big) \big\|^2 + \lambda \|w\|^2 ;$$
#
# then the shading (Eq. 16), the Gaussian pyramid $G$ of the image difference under the light of
# Eq. 14, with the curves kept a little and a prior towards the curve fit $w_0$:
#
# $$E_{16} = \big\| G\,\big(I(x(w,\theta,t);\, c, \gamma) - I_k\big) \big\|^2
#            + \lambda_{\mathrm{curves}} E_{\mathrm{curves}} + \lambda_{\mathrm{prior}} \|w - w_0\|^2 .$$
#
# Both are solved by the bounded dogleg (weights in $[0, 1]$, the jaw in the rig's range).  Frame
# $k$ starts from frame $k-1$'s answer (for the simulated face also from its flesh state), and
# with `temporal=`$\lambda_t$ both objectives get one more block of rows,
#
# $$E_t = \lambda_t \,\| w_k - w_{k-1} \|^2 ,$$
#
# which pulls the controls towards the frame before (off by default: the warm start already
# keeps neighbouring frames close; its value is recorded in each frame's file when on).  Every
# frame's result is written when it finishes (`OUT/14_capture/frames/0003.json` and `.npz`), so a
# stopped run resumes where it stopped.

# %%
out = OUT / "14_capture"
shutil.rmtree(out, ignore_errors=True)  # a fresh capture (a rerun would resume and fit nothing)
t0 = time.perf_counter()
options = capture.CaptureOptions(face="blendshape", chunks=2, frames=CAPTURED, iterations=ITERATIONS)
serial = capture.capture(seq.path, out, options, threads=1)
seconds = time.perf_counter() - t0
print(capture.format_summary(serial.records, serial.summary))
light = np.load(out / "light.npz")
print(f"Eq. 14 on the neutral plate: image RMS {float(light['rms']):.4f}; the whole capture {seconds:.0f} s")
checks["light: image RMS"] = float(light["rms"])
checks["frames captured"] = serial.summary["done"]

# %% [markdown]
# How good is it?  Each frame's mouth RMS is the distance of the fitted expression to the truth's
# around the lips (both without the head's motion: one image does not pin the depth down), and
# beside it the neutral's: what a capture that did nothing would score.  On the sharp frames where
# the face has moved (the neutral more than 1 mm off), the fit must be well below the neutral.

# %%
m = [r["metrics"] for r in serial.records]
fit = np.array([x["mouth_rms"] for x in m]) * 10
neutral = np.array([x["neutral_mouth_rms"] for x in m]) * 10
blurred = truth["blurred"][[r["index"] for r in serial.records]]
moved = (neutral > 1.0) & ~blurred
assert moved.any(), "no sharp frame moved more than 1 mm from the neutral"
ratio = float(np.median(fit[moved] / neutral[moved]))
for name, f, n, b in zip([r["frame"] for r in serial.records], fit, neutral, blurred):
    print(f"frame {name}: mouth {f:.2f} mm, the neutral's {n:.2f} mm{' (motion blur)' if b else ''}")
print(f"on the frames that moved, the fit's mouth RMS is {ratio:.2f} of the neutral's (median)")
checks["mouth RMS over the neutral's"] = ratio
checks["controls used (median)"] = serial.summary["controls_used"]["median"]

# %% [markdown]
# ## Step 4: the same capture on two workers
#
# The frames were split into two contiguous chunks; each chunk's first frame starts cold (from
# the neutral pose), the rest warm in order, so a chunk's answer does not depend on where it ran.
# Two joblib worker processes (each building the face once and capping its BLAS threads) must
# therefore give the serial run's controls, to round-off.  The light is read back from the
# serial run's folder (`light.npz`), as a resumed run would.

# %%
out2 = OUT / "14_capture_2_workers"
shutil.rmtree(out2, ignore_errors=True)
out2.mkdir(parents=True)
shutil.copy(out / "light.npz", out2 / "light.npz")
t0 = time.perf_counter()
parallel = capture.capture(seq.path, out2, options, jobs=2)
difference = float(np.abs(capture.read_frames(out2)["w"] - capture.read_frames(out)["w"]).max())
print(f"two workers: {time.perf_counter() - t0:.0f} s (their start included); "
      f"largest difference of the controls from the serial run's {difference:.1e}")
print("the processes that fitted the frames:", sorted({r["process"]["pid"] for r in parallel.records}))
checks["serial vs 2 workers: largest control difference"] = difference

# %% [markdown]
# ## Step 5: what a capture artist looks at
#
# The contact sheet: for a few frames (the worst, a blurred one, others spread over the
# sequence) the plate, the fit rendered from the plate's camera under the light of Eq. 14, and
# the fit's 3D error against the truth, drawn on the fitted surface, on one scale.  The heat map:
# the truth's weights and the capture's over the frames, frames down and controls across (the
# paper's Figs. 11 and 15: a capture that uses few controls shows few bright columns).
# `python -m reference capture-report OUT/14_capture --out REPORT` also writes the video, the
# meshes per frame for Blender and the tables.

# %%
run = capture_viz.load_run(out)
pictures = [capture_viz.contact_sheet(OUT / "14_contact_sheet.png", run),
            capture_viz.heat_maps(OUT / "14_heat_maps.png", run)]
capture_viz.write_tables(OUT / "14_tables", run)
print("wrote", *pictures, "and", OUT / "14_tables")
viz.show(*pictures)  # inline when this runs as a notebook

# %%
print(f"the lesson took {time.perf_counter() - t_start:.0f} s")
checks.save(OUT / "14_checks.json")
print("checks:", {k: round(float(v), 6) for k, v in checks.items()})
