# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 2: the anatomy and the muscle blendshapes (Sec. 4-6, Eq. 7-11)
#
# The paper's simulation needs a volume: flesh tets under the skin, bones that hold the inner
# side, and muscles with fibres.  Its key idea is then to give every muscle a *blendshape basis*
# by one Poisson solve per surface blendshape, so that the muscle-track targets and the
# activations become functions of the rig controls $(b, j)$.
#
# This lesson builds the volume from the surface rig of lesson 1, checks the Laplacian,
# precomputes $dX_k$, evaluates Eq. 7-9 and checks their derivatives.
# `REFERENCE_SMOKE=1` runs it on the tiny face, `REFERENCE_OUT` says where the pictures go.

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
# ## Step 4: one Poisson solve per blendshape (Eq. 10-11)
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
# ## Step 5: muscles, curves, activations (Eq. 7-9)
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
# ## Step 6: derivatives, by finite differences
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
# ## Step 7: pictures (the paper's Fig. 2 and Fig. 4)
#
# Every flesh vertex moved by Eq. 7, the muscles drawn inside a translucent skin.

# %%
flesh = anat.volume_rig(rig, dX)
muscle_tets = anat.muscle_tet_lists()
poses = {"neutral": (rig.weights(), zero_j), "jaw open": (rig.weights(AU26=1.0), j_open),
         "smile": (rig.weights(AU12_L=1.0, AU12_R=1.0), zero_j), "pucker": (rig.weights(AU18=1.0), zero_j)}
X = [flesh.evaluate(*p) for p in poses.values()]
path = viz.render_anatomy(OUT / "02_anatomy.png", [x[:V] for x in X], model.triangles, X, anat.tets, muscle_tets,
                          anat.muscle_names, curves=[muscles.curves(*p) for p in poses.values()],
                          curve_offsets=muscles.curve_offsets, titles=list(poses),
                          view=["front", "three_quarter", "front", "front"])
print("wrote", path)

# %%
checks.save(OUT / "02_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
