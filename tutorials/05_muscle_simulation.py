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
# quadratically.  Lip-lip and lip-teeth contact are penalties; the lips' groups in the model file
# say which skin is which lip.

# %%
contacts = qs.default_contacts(anat, model)
sim = qs.MuscleSimulation(anat, rig, collisions=contacts)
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
lips = contacts.lips
lips.update(results["lips pressed"].X)
pairs, s = lips.active_pairs(results["lips pressed"].X)
print(f"lips pressed: {len(pairs)} contacts, deepest {-s.min() * 10:.2f} mm (the penalty's give)")
checks["lips pressed: contacts"] = len(pairs)
assert len(pairs) > 0

# %% [markdown]
# ## Step 2b: contact without pairs
#
# The lip contact above pairs each lip vertex with one triangle of the other lip and freezes the
# pairs during Newton's line search, so which pairs a solve ends with can depend on where it came
# from.  `default_contacts(..., lips="smooth")` replaces the paired triangle's plane by a smooth
# implicit surface of the other lip, the weighted mean of its triangles' planes within a radius
# $h$ (three lip edges):
#
# $$d(p) = \frac{\sum_t \psi_t\,(p - c_t)\cdot m_t / 2}{\sum_t \psi_t A_t},\qquad
#   \psi_t = \left(1 - |p - c_t|^2/h^2\right)^3_+,$$
#
# ($c_t$ the centroid, $m_t$ twice the area times the normal, $A_t$ the rest area), and fades the
# penalty out where the other lip's coverage $\sum_t \psi_t A_t$ runs out.  The energy is one C2
# function of $X$: nothing to pair or freeze.  The same pressed lips:

# %%
smooth = qs.MuscleSimulation(anat, rig, collisions=qs.default_contacts(anat, model, lips="smooth"))
res_s = smooth.solve(*poses["lips pressed"])
pushed, d = smooth.problem.collisions.lips.active(res_s.X)
gap = np.abs(res_s.X - results["lips pressed"].X).max()
print(f"lips pressed, contact without pairs: {res_s.iterations} Newton steps (with pairs "
      f"{results['lips pressed'].iterations}), {len(pushed)} lip vertices pushed; the two answers differ by "
      f"{10 * gap:.2f} mm at most (two models of contact, not round-off)")
checks["lips pressed, smooth contact: Newton steps"], checks["lips pressed, smooth contact: residual"] = \
    res_s.iterations, res_s.residual
checks["lips pressed, smooth contact: pushed"] = len(pushed)
assert res_s.converged and len(pushed) > 0

# %% [markdown]
# ## Step 2c: contact that cannot cross
#
# Both models above measure a distance to a plane (a paired triangle's, or a mean of planes), and
# a plane says nothing about where its triangle ends: a vertex can slide past the edge of the
# triangle it pushes against and through the lip behind it.  Incremental Potential Contact (Li
# et al. 2020) measures the true distance $d$ between primitives of the two surfaces (a point and
# a triangle, two edges: inside, on an edge or at a corner, whichever is nearest) and puts a
# barrier on it,
#
# $$E_c = \kappa \sum_{\text{pairs}} b(d^2),\qquad b(s) = -(s - \hat d^2)^2 \ln\frac{s}{\hat d^2}
#   \quad (s < \hat d^2),$$
#
# zero beyond $\hat d$ (0.5 mm here) with its first two derivatives, and infinite at contact.
# Nothing is paired: the sum runs over whatever is within $\hat d$.  Newton's line search starts
# each step at the largest fraction that continuous collision detection finds free of crossings,
# so no state the solve accepts has the lips through each other.  The rig's own pressed lips
# cross, so the solve starts where the path from the neutral to them first touches.  An
# intersection test of the two lips' triangles (not either model's own distances) judges both
# answers:

# %%
barrier = qs.MuscleSimulation(anat, rig, collisions=qs.default_contacts(anat, model, lips="barrier"))
res_b = barrier.solve(*poses["lips pressed"])
term = barrier.problem.collisions.terms[0]
term.set_jaw(poses["lips pressed"][1])
crossed = {"paired planes": term.crossings(results["lips pressed"].X), "barrier": term.crossings(res_b.X)}
print(f"lips pressed, barrier: {res_b.iterations} Newton steps, started {res_b.start_fraction:.0%} of the way to "
      f"the rig's warm start; the lips {10 * term.min_distance(res_b.X):.3f} mm apart at the closest")
print("crossing triangle pairs at the answer:", crossed)
checks["lips pressed, barrier: Newton steps"], checks["lips pressed, barrier: residual"] = \
    res_b.iterations, res_b.residual
checks["lips pressed, barrier: crossings"] = crossed["barrier"]
checks["lips pressed, paired planes: crossings"] = crossed["paired planes"]
assert res_b.converged and crossed["barrier"] == 0

# %% [markdown]
# The lower lip seen from above with the upper lip taken away, coloured by each vertex's distance
# to the upper lip (or the teeth), in millimetres, for the paired planes and for the barrier:
# black is contact, and where the paired planes' lip reads 0 over a patch it has gone through.

# %%
def lip_distance_map(X):
    d = np.full(anat.n_skin, 1.0)  # mm: the colour scale's top, for the skin away from the lips
    d[term.flesh] = 10.0 * np.minimum(term.surface_distances(X), 0.1)
    return d


lower = model.triangles[np.isin(model.triangles, model.groups["lip_lower"]).all(axis=1)]
path3 = viz.render_faces(OUT / "05_lip_contact.png", [results["lips pressed"].X[:anat.n_skin], res_b.X[:anat.n_skin]],
                         lower, titles=[f"paired planes\n{crossed['paired planes']} crossing triangle pairs",
                                        f"barrier\n{crossed['barrier']} crossing triangle pairs"],
                         scalars=[lip_distance_map(results["lips pressed"].X), lip_distance_map(res_b.X)],
                         cmap="magma", clim=(0.0, 1.0), extend="max",  # capped at 1 mm: the triangle, 1 mm or more
                         scalar_title="distance to the upper lip (mm)", view="above", tile=(480, 320))
print("wrote", path3)
viz.show(path3)  # inline when this runs as a notebook

# %% [markdown]
# ## Step 3: a picture
#
# The simulated smile and pressed lips (with pairs), and beside them the pressed lips without
# pairs coloured by their distance to the paired answer: the two contact models look alike, the
# map says where and by how much they differ.  Then their muscles coloured by activation.

# %%
skins = [results[n].X[:anat.n_skin] for n in poses]
apart = 10 * np.linalg.norm(res_s.X[:anat.n_skin] - skins[1], axis=1)  # mm, without pairs vs with
path = viz.render_faces(OUT / "05_simulated.png", skins + [res_s.X[:anat.n_skin]], model.triangles, model.albedo,
                        scalars=[None, None, apart], clim=(0, apart.max()), cmap="magma",
                        scalar_title="distance to the paired answer (mm)",
                        titles=[f"{n}\n{results[n].iterations} Newton steps" for n in poses]
                        + [f"lips pressed, no pairs: distance to pairs\nRMS {np.sqrt(np.mean(apart ** 2)):.3f} mm, "
                           f"max {apart.max():.2f} mm"], mouth=viz.mouth_loop(model))
path2 = viz.render_anatomy(OUT / "05_activations.png", skins, model.triangles, [results[n].X for n in poses],
                           anat.tets, anat.muscle_tet_lists(), anat.muscle_names, titles=list(poses), view="front",
                           activations=[sim.muscles.activations(*p) for p in poses.values()])
print("wrote", path, path2)
viz.show(path, path2)

# %%
checks.save(OUT / "05_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
