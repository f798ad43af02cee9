# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 7: a differentiable renderer (Sec. 8.3)
#
# To fit the face to a photograph the paper renders it with OpenDR: a pinhole camera, a light
# of 9 spherical-harmonics coefficients $\gamma$, Lambertian skin with per-vertex albedo $c$,
# and a three-level Gaussian pyramid to compare images.  `reference.render` is a plain-NumPy
# version of all of it, with its derivatives.  `REFERENCE_SMOKE=1` renders small images.

# %%
import os
from pathlib import Path

import numpy as np

from reference import face, gradcheck, io, render, viz
from reference.pyramid import GaussianPyramid
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
model = io.load_default("tiny" if SMOKE else "small")
W, H = (160, 120) if SMOKE else (720, 540)

# %% [markdown]
# ## Step 1: the camera
#
# Camera coordinates $X_c = R x + t$ ($+z$ forward, $+y$ down), pixels
# $u = f_x X_c / Z_c + c_x$, $v = f_y Y_c / Z_c + c_y$.  `Camera.facing` puts one in front of
# the face.

# %%
camera = render.Camera.facing(model.neutral, W, H)
uv, Z = camera.project(model.neutral)
print(f"{W}x{H}, focal {camera.fx:.0f} px, face between columns {uv[:, 0].min():.0f}-{uv[:, 0].max():.0f}, "
      f"depth {Z.min():.1f}-{Z.max():.1f} cm")
assert 0 < uv[:, 0].min() and uv[:, 0].max() < W and 0 < uv[:, 1].min() and uv[:, 1].max() < H

# %% [markdown]
# ## Step 2: the z-buffer
#
# For a triangle with camera-space corners as the columns of $M$, the ray $r$ through a pixel
# centre meets it at $M\mu = s\,r$: so $\mu' = M^{-1} r$, the perspective-correct barycentrics
# are $\mu = \mu' / \sum\mu'$ and the depth is $1/\sum\mu'$.  The pixel is inside when
# $\mu' \ge 0$, and the nearest triangle wins.  We check the depths against trimesh's ray casting.

# %%
import trimesh

raster = render.rasterise(camera, model.neutral, model.triangles)
rows, cols = np.nonzero(raster.covered)
pick = np.random.default_rng(0).choice(len(rows), 200, replace=False)
rays = camera.rays(rows[pick], cols[pick]) @ camera.R  # world directions
unit = rays / np.linalg.norm(rays, axis=1, keepdims=True)
mesh = trimesh.Trimesh(model.neutral, model.triangles, process=False)
hits, index, _ = mesh.ray.intersects_location(np.repeat(camera.centre[None], len(pick), 0), unit)
depth_trimesh = np.einsum("pd,d->p", hits - camera.centre, camera.R[2])
err = np.abs(depth_trimesh - raster.depth[rows[pick], cols[pick]][index]).max()
print(f"{raster.covered.sum()} covered pixels; depth vs trimesh on 200 of them: {err:.1e} cm")
checks["depth vs trimesh (cm)"] = err
assert err < 1e-9

# %% [markdown]
# ## Step 3: the light
#
# A distant light $L(\omega) = \sum_k \gamma_k Y_k(\omega)$ of 9 real SH functions gives the
# irradiance $E(n) = \sum_k A_l \gamma_k Y_k(n)$ with $A_0 = \pi$, $A_1 = 2\pi/3$, $A_2 = \pi/4$
# (Ramamoorthi and Hanrahan 2001).  We check it against integrating $L(\omega)\max(n\cdot\omega, 0)$
# over the sphere, and shade: vertex colour $s = c \odot E(n)/\pi$.

# %%
gamma = render.default_light()  # (9, 3): one column per colour channel
omega, weights = render.sphere_quadrature(200, 400)
n = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8]])
numeric = np.maximum(n @ omega.T, 0) @ (weights[:, None] * (render.sh_basis(omega) @ gamma))
print("irradiance, closed form vs quadrature:", np.round(render.irradiance(n, gamma)[:, 0], 4),
      np.round(numeric[:, 0], 4))
assert np.allclose(render.irradiance(n, gamma), numeric, rtol=1e-3)

renderer = render.Renderer(camera, model.triangles, len(model.neutral), background=(0.1, 0.1, 0.12))
shot = renderer.render(model.neutral, model.albedo, gamma)

# %% [markdown]
# ## Step 4: derivatives of the image
#
# Inside a triangle the image is smooth in the vertex positions: through $\mu(x)$ and through
# the normals in $E(n(x))$, both exact.  We check $dI/dw$ for a smile through the rig,
# $dI/dw = (dI/dx)(dx/dw)$, against central differences of renders, on the pixels away from
# any silhouette.  There visibility jumps, and the renderer uses OpenDR's image-space
# approximation $dI/du \approx -\mu\,\nabla I$ instead.

# %%
bf = face.BlendshapeFace(Rig.from_model(model))
w = np.zeros(bf.n_controls)
k = bf.names.index("AU12_L")
dI_dw = renderer.apply_jacobian(shot, bf.jacobian(w))
eps = 1e-6
dw = np.zeros_like(w)
dw[k] = eps
plus, minus = (renderer.render(bf.evaluate(w + s * dw), model.albedo, gamma) for s in (1, -1))
assert np.array_equal(plus.raster.triangle, shot.raster.triangle)  # no pixel changed triangle
fd = ((plus.image - minus.image) / (2 * eps)).reshape(-1)
interior = np.repeat((shot.covered & ~shot.boundary).reshape(-1), 3)
column = dI_dw.toarray()[:, k]
err = np.abs(fd - column)[interior].max() / np.abs(fd[interior]).max()
print(f"dI/dw_AU12_L vs central differences on {interior.sum() // 3} interior pixels: {err:.1e}")
checks["dI/dw vs differences"] = err
assert err < 1e-6

# the light and the albedo enter linearly: their derivatives are exact
J = renderer.jacobians(shot, wrt=("gamma",))["gamma"]
dg = 0.1 * np.random.default_rng(1).standard_normal((9, 3))
change = renderer.render(model.neutral, model.albedo, gamma + dg).image - shot.image
print(f"dI/dgamma: linear to {np.abs(J @ dg.reshape(-1) - change.reshape(-1)).max():.1e}")

# %% [markdown]
# ## Step 5: the Gaussian pyramid
#
# Eq. 16 compares the render and the photograph at three scales.  Each level is a Gaussian blur
# and a half-size resampling, $P_y I P_x^T$ with sparse matrices, so it applies to the columns
# of $dI/dw$ just as well.  It equals scikit-image's `pyramid_gaussian`.

# %%
from skimage.transform import pyramid_gaussian

pyramid = GaussianPyramid(H, W)
levels = pyramid.apply(shot.image)
theirs = list(pyramid_gaussian(shot.image, max_layer=2, downscale=2, channel_axis=-1))
print("levels", [l.shape[:2] for l in levels], "vs scikit-image:",
      f"{max(np.abs(a - b).max() for a, b in zip(levels, theirs)):.1e}")

# %% [markdown]
# ## Step 6: a picture
#
# The render, its depth, the smile's image derivative and the pyramid's coarsest level.

# %%
depth = np.where(shot.covered, shot.raster.depth, np.nan)
path = viz.image_grid(OUT / "07_rendering.png",
                      [shot.image, depth, column.reshape(H, W, 3).sum(2), levels[2]],
                      ["render (SH light, albedo)", "depth", "dI/dw for AU12_L (sum of RGB)",
                       "pyramid level 2"], columns=4,
                      scales=[None, viz.MapScale(title="camera depth Z (cm)"),
                              viz.MapScale(title="change of intensity per unit weight"), None])
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "07_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
