# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 5: the muscle simulation (Eq. 3-6)
#
# The flesh is a hyperelastic solid with muscle fibres.  The paper balances three forces on its
# free vertices,
#
# $$f_{fvm}(X; a) + f_{collisions}(X) + f_{tracks}(X; M) = 0,\qquad X_C = X_C(j),$$
#
# with the activations $a$ and the track targets $M$ coming from the rig (lesson 3) and the
# material of lesson 4.  Here we assemble the forces over the mesh, check them against finite
# differences, and solve.
# `REFERENCE_SMOKE=1` uses the tiny face; `REFERENCE_OUT` says where the pictures go.

# %%
import logging
import os
from pathlib import Path

import numpy as np

from reference import anatomy, fvm, gradcheck, io, log_progress, viz
from reference import quasistatics as qs
from reference.collisions import lip_triangles
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
model = io.load_default("tiny" if SMOKE else "small")
rig, anat = Rig.from_model(model), anatomy.Anatomy.from_model(model)

# %% [markdown]
# ## Step 1: finite-volume forces and the stiffness
#
# Teran et al.'s FVM: the force on vertex $a$ of a tet is $P\,b_a$, with $b_a$ one third of the
# area-weighted outward normal of the face opposite $a$.  On linear tets this is exactly
# $-\partial E/\partial x_a$ of $E = \sum_t \mathrm{vol}_t \Psi(F_t)$.  The stiffness
# $-\partial f/\partial X$ is assembled into a CSR pattern built once.

# %%
mesh = fvm.FVMMesh.from_anatomy(anat)
rng = np.random.default_rng(0)
X = anat.X + 0.02 * np.sin(anat.X @ rng.standard_normal((3, 3)))
act = np.linspace(0.0, 0.8, mesh.n_muscles)
dirs = rng.standard_normal((2, X.size))
# Steps down to 1e-8: on the small face ~100 fibres sit within 1e-4 of their rest length, where the
# passive curve's second derivative jumps (the curve is C2 in the energy, not smoother), so central
# differences there converge as h, not h^2 (1e-4 at h = 1e-5, 2e-8 at 1e-8).
r3 = gradcheck.check_jacobian(lambda x: mesh.energy(x.reshape(-1, 3), act), -mesh.forces(X, act).reshape(1, -1),
                              X.reshape(-1), directions=dirs, tol=1e-6, steps=(1e-5, 1e-6, 1e-7, 1e-8))
r4 = gradcheck.check_jacobian(lambda x: mesh.forces(x.reshape(-1, 3), act), mesh.force_jacobian(X, act),
                              X.reshape(-1), directions=dirs, tol=1e-6, steps=(1e-5, 1e-6, 1e-7, 1e-8))
print(f"forces = -dE/dX: {r3.error:.1e};  df/dX: {r4.error:.1e};  stiffness nnz {mesh.nnz}")
checks["forces vs differences"], checks["stiffness vs differences"] = r3.error, r4.error
assert r3.ok and r4.ok

# %% [markdown]
# ## Step 2: solving Eq. 6
#
# Newton-Raphson on the total energy with a backtracking line search.  Far from the answer each
# tet's stiffness is projected to positive semi-definite, term by term as in lesson 4's closed-form
# eigen-system (every step goes downhill), near it the exact Hessian takes over and the force falls
# quadratically.
#
# The lips and the teeth must not pass through each other.  Incremental Potential Contact (Li
# et al. 2020) measures the true distance $d$ between primitives of two surfaces (a point and a
# triangle, two edges: inside, on an edge or at a corner, whichever is nearest) and puts a
# barrier on it,
#
# $$E_c = \kappa \sum_{\text{pairs}} b(d^2),\qquad b(s) = -(s - \hat d^2)^2 \ln\frac{s}{\hat d^2}
#   \quad (s < \hat d^2),$$
#
# zero beyond $\hat d$ (0.5 mm here) with its first two derivatives, and infinite at contact.
# Nothing is paired: the sum runs over whatever is within $\hat d$, so $E_c$ is one function of the
# positions.  Newton's line search starts each step at the largest fraction that continuous
# collision detection finds free of crossings, so no state the solve accepts has the lips through
# each other.  The lips' groups in the model file say which skin is which lip; the teeth are two
# ellipsoids, one on the cranium and one on the jaw.  The rig's own pressed lips cross, so that
# solve starts where the path from the neutral to them first touches.
#
# Every force of Eq. 6 is a *term* with the same few methods (`reference.energy.EnergyTerm`):
# `energy(X, q)`, `forces(X, q)`, `hessian(X, q, psd)` and `force_derivatives(X, q)`, where
# $q = (X_C, a, M, j)$ is what the controls hand the simulation (`sim.inputs(b, j)`, a frozen
# record).  The solve sums the terms without knowing which is which, so a new force is one new
# class.

# %%
sim = qs.MuscleSimulation.from_model(model)  # its anatomy and rig, and the lips' and teeth's barrier
contacts = sim.contacts
barrier = contacts.barrier
q0 = sim.inputs(rig.weights(AU12_L=0.5, AU12_R=0.5), np.zeros(6))
by_term = {type(t).__name__: t.energy(anat.X, q0) for t in sim.problem.terms}
print("the terms and their energies at rest under half a smile's inputs (kPa cm^3):",
      {k: f"{e:.3g}" for k, e in by_term.items()})
assert abs(sum(by_term.values()) - sim.problem.energy(anat.X, q0)) <= 1e-12 * abs(sim.problem.energy(anat.X, q0))
poses = {"smile": (rig.weights(AU12_L=1.0, AU12_R=1.0), np.zeros(6)),
         "lips pressed": (rig.weights(AU24=1.0), np.array([-0.03, 0, 0, 0, 0, 0]))}
results = {}
log_progress(logging.DEBUG)  # print each Newton step as it is taken (the pressed lips take ~30 s)
for name, (b, j) in poses.items():
    print(f"{name}:")
    res = sim.solve(b, j)
    results[name] = res
    shown = [f"{r:.0e}" for r in res.residuals]
    if len(shown) > 8:  # the first and last few: the start, and the quadratic convergence at the end
        shown = shown[:3] + ["..."] + shown[-4:]
    print(f"{name}: {res.iterations} Newton steps, max|f_U| " + " -> ".join(shown))
    checks[f"{name}: Newton steps"], checks[f"{name}: residual"] = res.iterations, res.residual
    assert res.converged
log_progress()  # back to the long steps only
pressed, (b_p, j_p) = results["lips pressed"], poses["lips pressed"]
q_p = sim.inputs(b_p, j_p)  # what the controls hand the terms: bones, activations, targets, the jaw
crossed = {"the rig": barrier.crossings(sim.warm_start(b_p, j_p), q_p), "simulated": barrier.crossings(pressed.X, q_p)}
print(f"lips pressed: started {pressed.start_fraction:.0%} of the way to the rig's warm start; the lips "
      f"{10 * barrier.min_distance(pressed.X, j_p):.3f} mm apart at the closest")
print("crossing triangle pairs (an intersection test of the triangles, not the barrier's distances):", crossed)
checks["lips pressed: closest (mm)"] = 10 * barrier.min_distance(pressed.X, j_p)
checks["lips pressed, barrier: crossings"] = crossed["simulated"]
checks["lips pressed, the rig: crossings"] = crossed["the rig"]
assert crossed["simulated"] == 0 and barrier.min_distance(pressed.X, j_p) < barrier.dhat

# %% [markdown]
# ## Step 2b: why not a penalty on the nearest plane
#
# A simpler contact pushes each vertex of one lip out of the plane of the other lip's nearest
# triangle, $E = \tfrac{k}{2}\max(\delta - s, 0)^2$ with $s$ the signed distance to that plane.
# Which triangle is nearest is piecewise constant in the state: where it changes, the plane
# changes, and the energy jumps.  Here one lower-lip vertex of the pressed answer slides towards
# the next upper-lip triangle; at the point where its nearest triangle changes, the plane penalty
# jumps over a step of $10^{-10}$ cm, and the barrier changes by the force times the step.

# %%
upper = lip_triangles(model.triangles, model.groups["lip_upper"])


def nearest_plane(X, v, k=200.0, delta=0.03):
    """The plane penalty of vertex v against its nearest upper-lip triangle (by centroid), and that triangle."""
    t = int(np.argmin(np.linalg.norm(X[upper].mean(axis=1) - X[v], axis=1)))
    x0, x1, x2 = X[upper[t]]
    n = np.cross(x1 - x0, x2 - x0)
    s = (X[v] - x0) @ n / np.linalg.norm(n)
    return 0.5 * k * max(delta - s, 0.0) ** 2, t


Xp = pressed.X
v = max(model.groups["lip_lower"], key=lambda u: nearest_plane(Xp, u)[0])  # the vertex pushed hardest
t0 = nearest_plane(Xp, v)[1]
centroids = Xp[upper].mean(axis=1)
toward = centroids[np.argsort(np.linalg.norm(centroids - Xp[v], axis=1))[1]] - Xp[v]  # the next triangle


def moved(e):
    X = Xp.copy()
    X[v] += e * toward
    return X


lo_e, hi_e = 0.0, 1.0
for _ in range(60):  # bisect for where the nearest triangle changes
    mid = 0.5 * (lo_e + hi_e)
    lo_e, hi_e = (mid, hi_e) if nearest_plane(moved(mid), v)[1] == t0 else (lo_e, mid)
step = 1e-10 / np.linalg.norm(toward)
before, after = moved(lo_e - step), moved(hi_e + step)
plane_jump = abs(nearest_plane(after, v)[0] - nearest_plane(before, v)[0])
barrier_jump = abs(barrier.energy(after, q_p) - barrier.energy(before, q_p))
print(f"across the switch ({1e10 * np.linalg.norm((hi_e - lo_e + 2 * step) * toward):.1f}e-10 cm): the plane penalty "
      f"jumps by {plane_jump:.2e}, the barrier changes by {barrier_jump:.2e} (kPa cm^3)")
checks["plane penalty's jump"], checks["barrier's change"] = plane_jump, barrier_jump
assert plane_jump > 1e4 * barrier_jump

# %% [markdown]
# The lower lip seen from above with the upper lip taken away, coloured by each vertex's distance
# to the upper lip (or the teeth), in millimetres, for the rig's own pressed lips and for the
# simulated ones: black is contact.  A distance has no sign, so a lip that has gone through the
# other reads the distance on the far side; the crossing count in each title tells them apart.

# %%
def lip_distance_map(X):
    d = np.full(anat.n_skin, 1.0)  # mm: the colour scale's top, for the skin away from the lips
    d[barrier.flesh] = 10.0 * np.minimum(barrier.surface_distances(X, j_p), 0.1)
    return d


rig_X = sim.warm_start(b_p, j_p)
lower = model.triangles[np.isin(model.triangles, model.groups["lip_lower"]).all(axis=1)]
path3 = viz.render_faces(OUT / "05_lip_contact.png", [rig_X[:anat.n_skin], pressed.X[:anat.n_skin]],
                         lower, titles=[f"the rig's own pressed lips\n{crossed['the rig']} crossing triangle pairs",
                                        f"simulated (barrier)\n{crossed['simulated']} crossing triangle pairs"],
                         scalars=[lip_distance_map(rig_X), lip_distance_map(pressed.X)],
                         scale=viz.ScalarScale(cmap="magma", clim=(0.0, 1.0), title="distance to the upper lip (mm)",
                                               extend="max"),  # capped at 1 mm: the triangle, 1 mm or more
                         layout=viz.Layout(view="above", tile=(480, 320)))
print("wrote", path3)
viz.show(path3)  # inline when this runs as a notebook

# %% [markdown]
# ## Step 3: a picture
#
# The simulated smile and pressed lips, coloured by how far the simulated skin lies from the rig's
# (the muscles, the flesh and the contact decide where it differs), then their muscles coloured by
# activation.

# %%
skins = [results[n].X[:anat.n_skin] for n in poses]
apart = [10 * np.linalg.norm(sk - rig.evaluate(*poses[n]), axis=1) for sk, n in zip(skins, poses)]  # mm
top = max(float(d.max()) for d in apart)
path = viz.render_faces(OUT / "05_simulated.png", skins, model.triangles, model.albedo,
                        scalars=apart,
                        scale=viz.ScalarScale(cmap="magma", clim=(0, top), title="distance to the rig (mm)"),
                        titles=[f"{n}: {results[n].iterations} Newton steps\nRMS {np.sqrt(np.mean(d ** 2)):.2f} mm "
                                f"from the rig, max {d.max():.2f}" for n, d in zip(poses, apart)],
                        mouth=viz.mouth_loop(model))
path2 = viz.render_anatomy(OUT / "05_activations.png", skins, model.triangles,
                           viz.MuscleDrawing.of(anat, [results[n].X for n in poses]), titles=list(poses),
                           activations=[sim.muscles.activations(*p) for p in poses.values()],
                           layout=viz.Layout(view="front"))
print("wrote", path, path2)
viz.show(path, path2)

# %%
checks.save(OUT / "05_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
