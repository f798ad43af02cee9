# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 3: the muscle blendshapes (Sec. 6, Eq. 7-11)
#
# The paper's key idea: give every muscle a *blendshape basis* by one Poisson solve per surface
# blendshape, so that the muscle-track targets and the activations become functions of the rig
# controls $(b, j)$.  This lesson precomputes $dX_k$ on the anatomy of lesson 2, evaluates
# Eq. 7-9 (targets, centre lines, lengths, activations) and checks their derivatives.
# `REFERENCE_SMOKE=1` runs it on the tiny face.

# %%
import os
from pathlib import Path

import numpy as np

from reference import anatomy, gradcheck, io, log_progress, viz
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
log_progress()  # show the long steps' progress lines (the library logs them)
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
model = io.load_default("tiny" if SMOKE else "small")
rig = Rig.from_model(model)

anat = anatomy.Anatomy.from_model(model)  # the anatomy of lesson 2, as shipped in data_small/
V = anat.n_skin
j_open = np.array([0.3, 0, 0, 0, 0, 0])

# %% [markdown]
# ## Step 1: one Poisson solve per blendshape (Eq. 10-11)
#
# $L\, dX_k = 0$ inside, $dX_k = B_k$ on the skin, natural conditions on the inner side.  One
# factorisation of $L_{FF}$, then all $3K$ right-hand sides as one block.  The precompute is
# linear: the solve of $\sum_k b_k B_k$ is $\sum_k b_k\, dX_k$.

# %%
dX = anat.volume_basis(rig.deltas)  # (K, N, 3)
b = rig.weights(AU12_L=0.7, AU12_R=0.7, AU18=0.3)
together = anat.volume_basis(np.einsum("k,kvd->vd", b, rig.deltas)[None])[0]
print(f"linearity: {np.abs(together - np.einsum('k,knd->nd', b, dX)).max():.1e}")
assert np.abs(together - np.einsum("k,knd->nd", b, dX)).max() < 1e-10

# %% [markdown]
# ## Step 2: muscles, curves, activations (Eq. 7-9)
#
# $M_m(b,j) = T^M_m(j)(M_m^0 + \sum_k M_m^k b_k)$ at the muscle's vertices $I_m$, the centre line
# $C_m(b, j)$ the same way at its embedded points, $L_m = \sum_i |C_i - C_{i-1}|$, and the
# activation $a_m(L_m)$ rises from 0 as the curve shortens below its rest length.

# %%
muscles = anat.muscle_model(rig)
zero_j = np.zeros(6)
for name, w in {"smile": dict(AU12_L=1.0, AU12_R=1.0), "pucker": dict(AU18=1.0), "brow lowerer": dict(AU4=1.0)}.items():
    a = muscles.activations(rig.weights(**w), zero_j)
    top = np.argsort(-a)[:2]
    print(f"{name:13s}: " + ", ".join(f"{muscles.names[k]} {a[k]:.2f}" for k in top))
smile = dict(zip(muscles.names, muscles.activations(rig.weights(AU12_L=1.0), zero_j)))
checks["smile: zygomaticus L"] = smile["zygomaticus_major_L"]
checks["smile: zygomaticus R"] = smile["zygomaticus_major_R"]
assert smile["zygomaticus_major_L"] > 0.3 > smile["zygomaticus_major_R"]

# %% [markdown]
# ## Step 3: derivatives, by finite differences
#
# Every map here is smooth in $(b, j)$ (away from the activation curve's ends), and its
# Jacobian is built by the chain rule: $da/dw = a'(L)\, (dL/dC)\, (dC/dw)$.

# %%
K = rig.n_shapes
w = np.concatenate([np.random.default_rng(0).uniform(0, 1, K), [0.2, 0.05, 0, 0.1, 0, 0]])
for what in ("targets", "lengths", "activations"):
    f = getattr(muscles, what)
    res = gradcheck.check_jacobian(lambda v: f(v[:K], v[K:]), getattr(muscles, f"{what}_jacobian")(w[:K], w[K:]),
                                   w, tol=1e-6)
    print(f"{what:12s}: {res.error:.1e} (step {res.step:.0e})")
    checks[f"{what} Jacobian vs differences"] = res.error
    assert res.ok

# %% [markdown]
# ## Step 4: pictures (the paper's Fig. 2 and Fig. 4)
#
# Every flesh vertex moved by Eq. 7, the muscles drawn inside a translucent skin.

# %%
flesh = anat.volume_rig(rig, dX)
muscle_tets = anat.muscle_tet_lists()
poses = {"neutral": (rig.weights(), zero_j), "jaw open": (rig.weights(AU26=1.0), j_open),
         "smile": (rig.weights(AU12_L=1.0, AU12_R=1.0), zero_j), "pucker": (rig.weights(AU18=1.0), zero_j)}
X = [flesh.evaluate(*p) for p in poses.values()]
drawing = viz.MuscleDrawing(fleshes=X, tets=anat.tets, muscle_tets=muscle_tets, names=anat.muscle_names,
                            curves=[muscles.curves(*p) for p in poses.values()], curve_offsets=muscles.curve_offsets)
path = viz.render_anatomy(OUT / "03_muscle_blendshapes.png", [x[:V] for x in X], model.triangles, drawing,
                          titles=["neutral", "jaw open 0.3 rad\n+ " + viz.control_labels(["AU26"], model)[0],
                                  "smile\n" + "\n".join(viz.control_labels(["AU12_L", "AU12_R"], model)),
                                  "pucker\n" + viz.control_labels(["AU18"], model)[0]],
                          layout=viz.Layout(view=["front", "three_quarter", "front", "front"]))
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "03_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
