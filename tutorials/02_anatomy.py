# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 2: the anatomy built from the surface (Sec. 4-5)
#
# The paper's simulation needs a volume: flesh tets under the skin, bones that hold the inner
# side, and muscles with fibres.  This lesson builds that volume from the surface rig of
# lesson 1, attaches its inner side to the bones and checks the Laplacian that the next lesson
# solves with.  `REFERENCE_SMOKE=1` runs it on the tiny face, `REFERENCE_OUT` says where the
# pictures go.

# %%
import os
from pathlib import Path

import numpy as np

from reference import anatomy, builder, gradcheck, io, log_progress, viz
from reference.poisson import DirichletSolver
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
log_progress()  # show the long steps' progress lines (the library logs them)
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
model = io.load_default("tiny" if SMOKE else "small")
rig = Rig.from_model(model)

# %% [markdown]
# ## Step 1: the flesh, extruded from the skin
#
# `builder.build` extrudes a few layers of prisms inward along smoothed normals and cuts each
# prism into three tets.  The cut follows the vertex indices (on a side quad with skin vertices
# $u < w$, the diagonal joins $u$ on the inner layer to $w$ on the outer one), so two prisms
# that share a quad cut it the same way: the mesh is conforming.  The first $V$ flesh vertices
# are the skin vertices, so the surface is $x = E X$ with $E = [I\ 0]$.

# %%
built = builder.build(model)  # its steps are logged (log_progress above shows them)
print(built.quality())
stored = anatomy.Anatomy.from_model(model)  # the same thing, as shipped in data_small/
assert np.array_equal(built.tets, stored.tets) and np.allclose(built.X, stored.X, atol=1e-8)
anat = stored
V = anat.n_skin
print(f"{len(anat.X)} flesh vertices ({V} on the skin), {len(anat.tets)} tets, {anat.layers} layers")

# %% [markdown]
# ## Step 2: the bones, $X_C(j)$
#
# The innermost layer is attached to the cranium or to the jaw (by the skin's jaw weight),
# except under the lips, which have no bone behind them.  Constrained vertices move rigidly:
# $X_C(j) = T_{bone}(j) X_C^0$.

# %%
j_open = np.array([0.3, 0, 0, 0, 0, 0])
XC = anat.constrained_positions(j_open)
moved = np.linalg.norm(XC - anat.X[anat.constrained], axis=1)
print(f"{len(anat.constrained)} constrained: {np.sum(anat.bone == 1)} on the jaw "
      f"(moved up to {moved.max():.2f} cm when the jaw opens), {np.sum(anat.bone == 0)} on the cranium")

# %% [markdown]
# ## Step 3: the Laplacian
#
# $L_{ab} = \sum_t \mathrm{vol}_t\, \nabla\phi_a \cdot \nabla\phi_b$ (P1 stiffness, the cotangent
# formula in 3D).  It is symmetric, its rows sum to zero (constants are harmonic), and a
# harmonic extension reproduces linear fields exactly.

# %%
L = anat.laplacian
print(f"symmetric: {abs(L - L.T).max():.1e}, largest row sum: {np.abs(L.sum(axis=1)).max():.1e} "
      f"(entries up to {abs(L).max():.1f})")
# boundary vertices: those on a tet face that belongs to one tet only
faces = np.sort(np.concatenate([anat.tets[:, [1, 2, 3]], anat.tets[:, [0, 2, 3]], anat.tets[:, [0, 1, 3]],
                                anat.tets[:, [0, 1, 2]]]), axis=1)
uniq, count = np.unique(faces, axis=0, return_counts=True)
boundary = np.unique(uniq[count == 1])
a_lin = np.array([0.3, -0.5, 0.2])
u = DirichletSolver(L, boundary).solve(anat.X[boundary] @ a_lin)  # linear values on the boundary
inside = np.setdiff1d(np.arange(len(anat.X)), boundary)
error = np.abs(u[inside] - anat.X[inside] @ a_lin).max()
print(f"P1 exactness: a linear field is reproduced at the {len(inside)} interior vertices to {error:.1e}")
checks["P1 exactness"] = error
assert error < 1e-10

# %% [markdown]
# ## Step 4: a picture of the anatomy (the paper's Fig. 2, at rest)
#
# The muscles inside a translucent skin, each with its colour (the legend names them), from the
# front and three-quarter views.

# %%
path = viz.render_anatomy(OUT / "02_anatomy.png", [anat.X[:V]] * 2, model.triangles,
                          viz.MuscleDrawing.of(anat, [anat.X] * 2), titles=["front", "three-quarter"],
                          layout=viz.Layout(view=["front", "three_quarter"]))
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "02_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
