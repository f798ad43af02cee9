# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 6: the differentiable face (Sec. 7)
#
# The paper's contribution: because the track targets $M(b, j)$ and the activations
# $a(L(C(b, j)))$ are functions of the rig controls, the simulated face is a differentiable
# function of them.  At a converged state $f_U(X_U, p) = 0$, so
#
# $$H_{UU}\,\frac{dX_U}{dp} = \frac{\partial f}{\partial a}\frac{da}{dp}
#   + \frac{\partial f}{\partial M}\frac{dM}{dp} - H_{UC}\frac{dX_C}{dp},$$
#
# one factorisation of the quasistatic Jacobian and $K + 6$ right-hand sides.  We check this
# against finite differences of full Newton solves, run the adjoint, and use the one face
# interface that the fits will use.  `REFERENCE_SMOKE=1` uses the tiny face.

# %%
import logging
import os
from pathlib import Path

import numpy as np

from reference import face, gradcheck, io, log_progress, sensitivities, viz
from reference import quasistatics as qs

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
model = io.load_default("tiny" if SMOKE else "small")
sim = qs.MuscleSimulation.from_model(model)  # its anatomy, its rig, the lips' and teeth's barrier
rig, anat, contacts = sim.rig, sim.anatomy, sim.contacts
K = rig.n_shapes

# %% [markdown]
# ## Step 1: a state worth differentiating
#
# Smiling, lips pressed together (in contact), the jaw slightly off its rest pose.

# %%
b = rig.weights(AU12_L=0.8, AU12_R=0.8, AU24=1.5)
j = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
log_progress(logging.DEBUG)  # each Newton step as it is taken
res = sim.solve(b, j, tol=1e-10)
log_progress()  # the many solves below print one line per check instead
print(f"converged in {res.iterations} Newton steps; the lips {10 * contacts.barrier.min_distance(res.X, j):.3f} mm apart; "
      f"activations up to {sim.muscles.activations(b, j).max():.2f}")

# %% [markdown]
# ## Step 2: dX/dp, against finite differences of full solves

# %%
S = sensitivities.Sensitivity(sim, res, b, j)
D = S.dX_dp()  # (3N, K + 6)
h = 1e-6  # small: the barrier is curved on the scale of the lips' gap, hundredths of a millimetre
# The contact is a function of the positions alone (lesson 5), so the differences of two full
# solves, each from the answer, see the same smooth problem the derivative does: nothing is held.
for k in (rig.names.index("AU12_L"), K + 0, K + 4):  # a blendshape, the jaw opening, a jaw slide
    dp = np.zeros(K + 6)
    dp[k] = h
    Xp = sim.solve(b + dp[:K], j + dp[K:], X0=res.X, tol=1e-11).X.reshape(-1)
    Xm = sim.solve(b - dp[:K], j - dp[K:], X0=res.X, tol=1e-11).X.reshape(-1)
    err = np.abs((Xp - Xm) / (2 * h) - D[:, k]).max() / np.abs(D[:, k]).max()
    name = rig.names[k] if k < K else f"jaw parameter {k - K}"
    print(f"{name:16s}: relative difference {err:.1e}")
    checks[f"dX/d{name} vs solves"] = err
    assert err < 1e-6

# %% [markdown]
# ## Step 3: the adjoint
#
# For a scalar $\phi(X)$ (here the mean height of the mouth's skin), one solve with the same
# matrix gives $d\phi/dp$ for every control at once.

# %%
mouth = np.concatenate([model.groups["lip_upper"], model.groups["lip_lower"]])
c = np.zeros(res.X.size)
c[3 * mouth + 1] = 1.0 / len(mouth)
grad = S.adjoint(c)
names = face.BlendshapeFace(rig).names
print("d(mean mouth height)/dp, the largest:",
      ", ".join(f"{names[k]} {grad[k]:+.3f}" for k in np.argsort(-np.abs(grad))[:3]))
assert np.allclose(grad, D.T @ c)

# %% [markdown]
# ## Step 4: one interface for both face models
#
# `BlendshapeFace` (Eq. 1) and `MuscleFace` (the simulation, skin = first $V$ flesh vertices)
# both give `evaluate(w)` and `jacobian(w)` over the same controls $w = (b, j)$.

# %%
w = np.concatenate([b, j])
# One step of length 1e-7 in two random directions of all the controls: four solves, each to a
# force of 1e-11.  Pressed lips have hundreds of pairs within the barrier's reach, and where a pair's
# closest features change (a point's nearest part of a triangle moving from its face to an edge)
# its distance is only C1, so the solution curves on a small scale: the differences' error falls as
# h^2, from 6e-6 at a step of 1e-6 to 6e-8 at 1e-7 on the tiny face, and each solve's own
# round-off adds 1e-6 (the tiny face) to 1e-5 (the small one): held to 3e-5 (a Jacobian 0.1% off
# misses by 1e-3).
bf, mf = face.BlendshapeFace(rig), face.MuscleFace(sim, tol=1e-11)
directions = np.random.default_rng(0).standard_normal((2, len(w)))
directions /= np.linalg.norm(directions, axis=1, keepdims=True)
for f in (bf, mf):
    J = f.jacobian(w)
    res_ = gradcheck.check_jacobian(f.evaluate, J, w, directions=directions, steps=(1e-7,), tol=3e-5)
    print(f"{type(f).__name__:15s}: jacobian {J.shape}, directional check {res_.error:.1e}")
    checks[f"{type(f).__name__} Jacobian vs differences"] = res_.error
    assert res_.ok
print(f"the simulated skin differs from the rig's by up to {np.abs(mf.evaluate(w) - bf.evaluate(w)).max():.2f} cm")

# %% [markdown]
# ## Step 5: a picture
#
# How the simulated skin moves when the smile strengthens: $|dx/db_{AU12\_L}|$ on the skin.

# %%
V = anat.n_skin
move = np.linalg.norm(D[: 3 * V, rig.names.index("AU12_L")].reshape(V, 3), axis=1)
path = viz.render_faces(OUT / "06_sensitivity.png", [mf.evaluate(w)], model.triangles,
                        scalars=[move],
                        scale=viz.ScalarScale(cmap="magma", clim=(0, move.max()),
                                              title="length of dx/db (cm per unit weight)"),
                        titles=[f"sensitivity to {viz.control_labels(['AU12_L'], model)[0]}\n"
                                f"up to {move.max():.2f} cm"],
                        mouth=viz.mouth_loop(model))
print("wrote", path)
viz.show(path)  # inline when this runs as a notebook

# %%
checks.save(OUT / "06_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
