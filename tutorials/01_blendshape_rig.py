# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 1: the hybrid blendshape rig (Eq. 1-2)
#
# Bao et al. (CVPR 2019) start from a *hybrid* rig: blendshapes for the expression and a jaw
# joint with linear blend skinning for the mouth opening,
#
# $$x(b, j) = T(j)\,(n + B b).$$
#
# In this lesson we load the embedded stylised face, build the rig step by step, check every
# derivative by finite differences and leave a picture of what we computed.
#
# Run it as a script (`python tutorials/01_blendshape_rig.py`) or open it as a notebook with
# jupytext.  `REFERENCE_SMOKE=1` uses the tiny face (what the test suite does);
# `REFERENCE_OUT` chooses where the pictures go (default `out/` in the folder you run it from;
# opened as a notebook, the notebook's folder), and a notebook shows each picture under its cell.

# %%
import os
from pathlib import Path

import numpy as np

from reference import gradcheck, io, rig, viz

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)

# %% [markdown]
# ## Step 1: the model file
#
# A model file is a validated npz archive (`reference/io.py` lists its schema: every field's
# shape, dtype and unit).  Lengths are centimetres; +x is the subject's left, +y up, +z out of
# the face.

# %%
model = io.load_default("tiny" if SMOKE else "small")
print(model)
V, K = len(model.neutral), len(model.blendshape_names)
print("blendshapes:", ", ".join(model.blendshape_names))
print("the lips are separate surfaces that meet at the corners:",
      model.curves["lip_upper_inner"][[0, -1]], model.curves["lip_lower_inner"][[0, -1]])

# %% [markdown]
# ## Step 2: blendshapes, $y = n + B b$
#
# Each blendshape $k$ is a field of displacements $B_k \in \mathbb{R}^{V \times 3}$; the weights
# $b$ mix them linearly.  With `einsum`: `y = n + einsum('k,kvd->vd', b, B)`.

# %%
n, B = model.neutral, model.blendshape_deltas  # (V, 3), (K, V, 3)
b = np.zeros(K)
b[list(model.blendshape_names).index("AU12_L")] = 1.0
b[list(model.blendshape_names).index("AU12_R")] = 1.0
y = n + np.einsum("k,kvd->vd", b, B)  # (V, 3)
corner = model.landmarks["mouth_corner_L"]
print(f"AU12 (lip corner puller) moves the left corner by {np.round(y[corner] - n[corner], 3)} cm")

# %% [markdown]
# ## Step 3: the jaw joint $T(j)$
#
# Six parameters: an axis-angle vector $\omega$ (the exponential map, $R = \exp([\omega]_\times)$,
# no singularity at zero) and a translation $t$, about the pivot $p$ near the
# temporomandibular joints:
#
# $$T(j)\,y = R\,(y - p) + p + t,\qquad R = I + \frac{\sin\theta}{\theta} K
#   + \frac{1-\cos\theta}{\theta^2} K^2,\quad K = [\omega]_\times,\ \theta = |\omega|.$$

# %%
j = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 0.0])  # open the mouth by 0.3 rad about x
R, t = rig.jaw_transform(j, model.jaw_pivot)
print("R orthonormal:", np.allclose(R @ R.T, np.eye(3)), " det R =", round(np.linalg.det(R), 12))
print("the pivot only moves by t:", np.allclose(R @ model.jaw_pivot + t, model.jaw_pivot))

# %% [markdown]
# ## Step 4: linear blend skinning
#
# Vertex $v$ follows the jaw with weight $w_v$ and the cranium with $1 - w_v$:
# $x_v = (1 - w_v)\,y_v + w_v\,T(j)\,y_v$.  The weights are 1 on the chin and lower lip, 0 on the
# upper lip and above.

# %%
face = rig.Rig.from_model(model)
x = face.evaluate(b, j)  # (V, 3)
lip_up, lip_lo = model.curves["lip_upper_inner"], model.curves["lip_lower_inner"]
opening = (x[lip_up, 1] - x[lip_lo, 1]).max()
print(f"mouth opening at the middle: {opening:.2f} cm (at rest {(n[lip_up, 1] - n[lip_lo, 1]).max():.2f} cm)")
checks["mouth opening (cm)"] = opening
assert opening > 1.0

# %% [markdown]
# ## Step 5: the Jacobian, checked by finite differences
#
# Fitting needs $\partial x / \partial (b, j)$, shape $(3V, K + 6)$ with rows $3v + \text{axis}$:
# $\partial x_v/\partial b_k = S_v B_{kv}$ with $S_v = (1-w_v) I + w_v R$, and
# $\partial x_v/\partial j_k = w_v (\partial R/\partial j_k\, y_v + \partial t/\partial j_k)$.
# `gradcheck.check_jacobian` compares it with central differences over a sweep of steps.

# %%
controls = np.concatenate([b, j + np.array([0, 0.1, -0.05, 0.1, 0.0, 0.2])])
J = face.jacobian(controls[:K], controls[K:])
result = gradcheck.check_jacobian(lambda w: face.evaluate(w[:K], w[K:]), J, controls, tol=1e-7)
print(result)
checks["rig Jacobian vs differences"] = result.error
assert result.ok

# %% [markdown]
# ## Step 6: a Taylor test
#
# The remainder $|x(w + \epsilon\,\delta) - x(w) - \epsilon J \delta|$ must fall as $\epsilon^2$.
# A wrong Jacobian leaves a first-order term: we check that the test sees it.

# %%
taylor = gradcheck.taylor_test(lambda w: face.evaluate(w[:K], w[K:]), J, controls, eps0=1e-2)
print(taylor)
wrong = gradcheck.taylor_test(lambda w: face.evaluate(w[:K], w[K:]), J * (1 + 1e-3), controls, eps0=1e-2)
print(f"with a Jacobian wrong by 0.1 %: order {wrong.order:.2f}")
checks["Taylor order"], checks["Taylor order, Jacobian 0.1% wrong"] = taylor.order, wrong.order
assert abs(taylor.order - 2) < 0.1 and wrong.order < 1.6

# %% [markdown]
# ## Step 7: a picture
#
# The neutral face, the smile of Step 2, and the smile with the jaw open.

# %%
smile = "\n".join(viz.control_labels(["AU12_L", "AU12_R"], model))  # the FACS codes with their names
path = viz.render_faces(OUT / "01_blendshape_rig.png", [n, y, x], model.triangles, model.albedo,
                        titles=["neutral", smile, f"{smile}\n+ jaw 0.3 rad"],
                        mouth=viz.mouth_loop(model),  # a dark mouth interior behind the inner lip contour
                        layout=viz.Layout(view="three_quarter"))
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "01_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
