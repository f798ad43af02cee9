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
# The renders of the two shading fits look alike at this size; the 3D error of each fit against
# the true expression (the head pose left out: one image cannot pin the depth down) shows where
# they differ.

# %%
shots = [image.target_image] + [image.fits[k, "shading"].report["rendering"].image for k in ("blendshape", "muscle")]
path = viz.image_grid(OUT / "09_image_fits.png", shots, ["target", "blendshape fit (Eq. 16)", "muscle fit (Eq. 16)"],
                      columns=3)
print("wrote", path)
truth = image.target.X[:setup.anatomy.n_skin]
faces = {"blendshape": setup.blendshape, "muscle": setup.muscle}
shapes = {k: f.evaluate(image.fits[k, "shading"].pose.w) for k, f in faces.items()}  # one solve each
errors = {k: 10 * np.linalg.norm(x - truth, axis=1) for k, x in shapes.items()}
for k, e in errors.items():
    print(f"{k:10s} from the image: 3D error RMS {np.sqrt(np.mean(e ** 2)):.2f} mm")
    checks[f"{k}: 3D error RMS (mm)"] = float(np.sqrt(np.mean(e ** 2)))
lips = np.concatenate([tiny.groups["lip_upper"], tiny.groups["lip_lower"]])
path = viz.render_faces(OUT / "09_image_fit_errors.png", list(shapes.values()), tiny.triangles,
                       scalars=list(errors.values()), cmap="magma",
                       clim=(0, max(float(np.percentile(e, 99.5)) for e in errors.values())),
                       titles=["blendshape fit: error", "muscle fit: error"], zoom=1.6,
                       scalar_title="fit from one image: distance to the truth (mm)",
                       focus=tiny.neutral[lips].mean(axis=0), mouth=viz.mouth_loop(tiny))
print("wrote", path)

# %%
checks.save(OUT / "09_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
