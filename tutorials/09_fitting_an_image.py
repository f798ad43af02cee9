# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 9: fitting the face to one image (Sec. 8.3, Eq. 14-16, Fig. 9)
#
# The face from a single RGB image, without markers or depth: the light and the albedo first,
# then the controls from rotoscoped curves, then from the shading, for both models, with the
# differentiable renderer of lesson 7.  On the tiny face at 160 x 120; `REFERENCE_SMOKE=1`
# shortens the fits.

# %%
import os
from pathlib import Path

import numpy as np

from reference import experiments, gradcheck, io, viz

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
ITERATIONS = 8 if SMOKE else 15

tiny = io.load_default("tiny")
setup = experiments.make_setup(tiny)

# %% [markdown]
# ## Step 1: light, curves and shading
#
# 1. light $\gamma$ and albedo $c$ from an image of the neutral face (Eq. 14): the image is
#    linear in each, so we alternate two linear least-squares solves, with the neighbour
#    smoothness $\lambda S(c)$;
# 2. rotoscoped curves (Eq. 15): 2D distances from points drawn on the image (lips, eyes) to
#    the projected model curves;
# 3. shape from shading (Eq. 16): the three-level Gaussian pyramid of the image difference,
#    plus the curves and a prior towards the curve fit; its Jacobian is the pyramid of the
#    columns of $dI/dw = (dI/dx)(dx/dw)$ from lesson 7.

# %%
image = experiments.image_experiment(setup, max_iter=ITERATIONS)
print("\n".join(image.lines[-5:]))
for name in ("blendshape", "muscle"):
    assert image.table[name, "shading"]["image_rms"] < image.table[name, "curves"]["image_rms"]

# %% [markdown]
# ## Step 2: pictures
#
# The renders of the two shading fits look alike at this size: below each, its difference to the
# target image (the two on one scale), and each title's numbers (`experiments.image_titles`).
# The 3D error of each fit against the true expression (the head pose left out: one image cannot
# pin the depth down) shows where they differ in shape.

# %%
models = ("blendshape", "muscle")
shots = {k: image.fits[k, "shading"].report["rendering"].image for k in models}
differences = {k: np.abs(shots[k] - image.target_image).mean(axis=2) for k in models}  # mean over RGB
scale = (0.0, max(float(np.percentile(d, 99.5)) for d in differences.values()))  # the rest: the bar's triangle
named = experiments.image_titles(image)
path = viz.image_grid(OUT / "09_image_fits.png",
                      [image.target_image, shots["blendshape"], shots["muscle"], None,
                       differences["blendshape"], differences["muscle"]],
                      ["target", named["blendshape", "shading"], named["muscle", "shading"], None,
                       "blendshape: image difference", "muscle: image difference"],
                      columns=3,
                      scales=[None] * 4
                      + [viz.MapScale(limits=scale, title="|fit - target|, mean over RGB (0..1)")] * 2,
                      style=viz.GridStyle(sequential="magma"))
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook
truth = image.target.X[:setup.anatomy.n_skin]
faces = {"blendshape": setup.blendshape, "muscle": setup.muscle}
shapes = {k: f.evaluate(image.fits[k, "shading"].pose.w) for k, f in faces.items()}  # one solve each
errors = {k: 10 * np.linalg.norm(x - truth, axis=1) for k, x in shapes.items()}
for k, e in errors.items():
    print(f"{k:10s} from the image: 3D error RMS {np.sqrt(np.mean(e ** 2)):.2f} mm")
    checks[f"{k}: 3D error RMS (mm)"] = float(np.sqrt(np.mean(e ** 2)))
path = viz.render_faces(OUT / "09_image_fit_errors.png", list(shapes.values()), tiny.triangles,
                        scalars=list(errors.values()),
                        scale=viz.ScalarScale(cmap="magma",
                                              clim=(0, max(float(np.percentile(e, 99.5)) for e in errors.values())),
                                              title="fit from one image: distance to the truth (mm)"),
                        titles=[f"{k} fit: distance to the truth\nRMS {np.sqrt(np.mean(e ** 2)):.2f} mm, "
                                f"max {e.max():.2f} mm" for k, e in errors.items()],
                        mouth=viz.mouth_loop(tiny))
print("wrote", path)
viz.show(path)

# %%
checks.save(OUT / "09_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
