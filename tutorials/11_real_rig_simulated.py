# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 11: the real rig simulated
#
# Lesson 10 gave the ICT face a jaw joint, lip groups and a volumetric flesh, and stored them in
# one model file.  Here the paper's simulation runs on it: the rig's controls $(b, j)$ set the
# bones, the muscle tracks and the activations (Eq. 5, 7-9), and the flesh settles where the
# forces balance (Eq. 6).  The simulated skin is not the rig's: where the rig's blendshape pushes
# the skin, the flesh behind it answers with its own volume and stiffness.
#
# Run lesson 10 first (it writes `out/10_ict_face_with_flesh.npz`); without that file this lesson
# builds the flesh itself (about 20 s more).  `REFERENCE_SMOKE=1` solves the rest pose only.

# %%
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from reference import (
    anatomy,
    builder,
    gradcheck,
    heldout,
    ict,
    io,
    log_progress,
    quasistatics,
    sensitivities,
    viz,
    volumetric,
)
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
log_progress()  # the long steps' progress lines
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
ICT = Path(os.environ.get("REFERENCE_ICT", Path("..") / "shared" / "ict_face" / "ict_face.npz"))
STORED = OUT / "10_ict_face_with_flesh.npz"
if STORED.is_file():
    model = io.load(STORED)
    print(f"read the rig and its flesh from {STORED}")
elif ICT.is_file():
    print(f"{STORED} is not there (lesson 10 writes it): building the flesh now")
    try:  # with TetGen, an optional extra: without it, one line says how to install it
        volumetric.require_tetgen()
    except ImportError as missing:
        sys.exit(f"lesson 11: {missing} (or run lesson 10 first where TetGen is installed)")
    model = ict.from_ict(ICT)
    flesh = volumetric.build_volumetric(model, muscles=builder.WITH_FLOOR_OF_MOUTH)  # lesson 10's muscles
    model = io.load(io.save(STORED, {**model.arrays, **flesh.to_arrays()}))
else:
    print(f"the ICT rig is not at {ICT.resolve()}; set REFERENCE_ICT to your ict_face.npz")
    sys.exit(0)
rig, anat = Rig.from_model(model), anatomy.Anatomy.from_model(model)
print(f"{len(anat.tets)} tets, {len(anat.X)} flesh vertices, {len(anat.muscle_names)} muscles")

# %% [markdown]
# ## Step 1: the simulation of the real rig
#
# `MuscleSimulation` precomputes the Poisson solves of every blendshape (Eq. 10-11, one
# factorisation), places the muscle tracks, and puts the lips and the teeth under the contact's barrier.  A pose of the jaw
# and a smile on one side, together: the joint opens the jaw by a fifth of `jawOpen`, and the
# right side's smile muscles (risorius, zygomaticus) shorten with the rig's smile shape.  The
# rig's warm start pushes skin through thin flesh at the mouth corners; the energy is defined for
# inverted tets (lesson 4), so Newton starts there anyway.

# %%
t = time.perf_counter()
sim = quasistatics.MuscleSimulation.from_model(model, anat)  # with the lips' and teeth's barrier
contacts = sim.contacts
print(f"precomputed {rig.n_shapes} blendshapes' Poisson solves in {time.perf_counter() - t:.1f} s")
label, weights = ("rest", {}) if SMOKE else ("jaw open 0.2, smile (right) 0.5", {"jawOpen": 0.2, "mouthSmile_R": 0.5})
b, j = ict.controls(model, **weights)
t = time.perf_counter()
log_progress(logging.DEBUG)  # each Newton step as it is taken (about 2.5 s each here)
res = sim.solve(b, j, max_iter=60)
log_progress()
print(f"{label}: {res.message} in {res.iterations} Newton steps, {time.perf_counter() - t:.0f} s, "
      f"max |f_U| {res.residual:.1e}; {res.inverted} tets inverted at the answer")
checks["simulated: residual"], checks["simulated: Newton steps"] = res.residual, res.iterations
assert res.converged

# %% [markdown]
# ## Step 2: the rig against the simulation
#
# The rig's skin $x(b, j)$ as it is, and the simulated skin coloured by its distance to the rig's.  The activations
# come from the rig's controls (Eq. 7-9); the brightest muscle is the one the smile contracts.

# %%
acts = sim.muscles.activations(b, j)
skin_rig, skin_sim = rig.evaluate(b, j), res.X[:anat.n_skin]
gap = 10 * np.linalg.norm(skin_sim - skin_rig, axis=1)  # mm
print(f"the simulated skin is up to {gap.max():.1f} mm from the rig's (mean {gap.mean():.2f} mm); "
      f"most active: {anat.muscle_names[int(np.argmax(acts))]} {acts.max():.2f}")
checks["simulated vs rig, largest (mm)"] = gap.max()
assert SMOKE or gap.max() > 0.5  # the simulation is not the rig
path = viz.render_faces(OUT / "11_ict_rig_vs_simulated.png", [skin_rig, skin_sim], model.triangles,
                        scalars=[None, gap],
                        scale=viz.ScalarScale(cmap="YlOrRd", clim=(0, max(gap.max(), 1e-3)),
                                              title="distance, simulated to rig (mm)"),
                        titles=[f"the rig, x(b, j)\n{label}",
                                f"simulated (Eq. 6): distance to the rig\nRMS {np.sqrt(np.mean(gap ** 2)):.2f} mm, "
                                f"max {gap.max():.2f} mm"],
                        mouth=viz.mouth_loop(model))
path2 = viz.render_anatomy(OUT / "11_ict_simulated.png", [skin_sim], model.triangles,
                           viz.MuscleDrawing.of(anat, [res.X]), activations=[acts],
                           titles=[f"{label}\nmost active: {anat.muscle_names[int(np.argmax(acts))]} {acts.max():.2f}"],
                           layout=viz.Layout(view="front"))
print(f"wrote {path}, {path2}")
viz.show(path, path2)  # inline when this runs as a notebook

# %% [markdown]
# ## Step 3: how creased is the simulated skin, and a skin layer
#
# The rig's skin is a sum of smooth shapes; the simulated skin is the surface of a tet mesh, and
# where the muscle tracks drag the flesh it can crease at the scale of the tets.  One number for
# that: the difference $e = x_{sim} - x_{rig}$ at a vertex less its mean over the vertex's
# neighbours, $|e_v - \frac{1}{|N(v)|} \sum_{u \in N(v)} e_u|$, RMS over the skin
# (`heldout.crease`; zero for any smooth difference, a rigid shift included).  Real skin
# has a stiff layer, the dermis, over soft fat, and a stiff film on a soft base wrinkles at a
# wavelength of its own (Cerda and Mahadevan 2003) instead of the mesh's; `skin_stiffness`
# makes the tets within `skin_thickness` of the skin that many times stiffer.

# %%
def solve_against_the_rig(simulation, label):
    """The same pose solved by another simulation (from the one flesh's answer): its result, its
    crease against the rig and its distance to the rig per vertex (mm)."""
    t = time.perf_counter()
    result = simulation.solve(b, j, X0=res.X, max_iter=60)
    skin = result.X[:anat.n_skin]
    c, distance = heldout.crease(skin, skin_rig, model.triangles), 10 * np.linalg.norm(skin - skin_rig, axis=1)
    print(f"{label}: {result.message} in {result.iterations} Newton steps, {time.perf_counter() - t:.0f} s; "
          f"crease against the rig {10 * c:.3f} mm (one flesh {10 * crease:.3f}); largest distance to the rig "
          f"{distance.max():.1f} mm (one flesh {gap.max():.1f})")
    return result, c, distance


crease = heldout.crease(skin_sim, skin_rig, model.triangles)
layered = quasistatics.MuscleSimulation.from_model(model, anat, quasistatics.SimulationOptions(skin_stiffness=30.0,
                                                                                             skin_thickness=0.2))
print(f"skin layer: {int((layered.fvm.stiffness > 1).sum())} of {len(anat.tets)} tets within 2 mm of the skin, "
      f"30 times stiffer")
res_l, crease_l, gap_l = solve_against_the_rig(layered, "with the layer")
checks["skin layer: residual"] = res_l.residual
checks["crease, simulated vs rig (mm)"] = 10 * crease
checks["crease with the skin layer (mm)"] = 10 * crease_l
assert res_l.converged and (SMOKE or crease_l < crease)  # the layer smooths the simulated skin

# %% [markdown]
# ## Step 4: the skin as a plate
#
# A layer one tet thick stiffens the skin against stretching but hardly against bending, and a
# crease is a bend.  `skin_bending` gives the skin vertices the energy of a thin plate instead
# (`reference/bending.py`; Terzopoulos et al. 1987, Botsch and Sorkine 2008):
#
# $$E_{bend} = \frac{D}{2} \int_S |\Delta u|^2\,dA \approx \frac{D}{2} \sum_{axes} u^T L^T M^{-1} L\, u,
# \qquad u = x - x_{ref}(j),$$
#
# with $L$ the cotangent Laplacian of the rest skin, $M$ its vertex areas and $x_{ref}(j)$ the
# rest skin carried by the bones (the rig at $b = 0$), so the jaw's rigid motion costs nothing.
# $D$ = `heldout.SKIN_BENDING` = 1 kPa cm$^3$ (measured on twelve held-out expressions in the
# README, with 10 beside it) is the plate $E h^3 / 12 (1 - \nu^2)$ of a sheet 2 mm thick with
# $E$ about 1.2 MPa.  Its Hessian is constant, so a Newton step costs what it did.

# %%
plated = quasistatics.MuscleSimulation.from_model(model, anat,
                                                  quasistatics.SimulationOptions(skin_bending=heldout.SKIN_BENDING))
res_p, crease_p, gap_p = solve_against_the_rig(plated, "with the plate")
checks["skin plate: residual"] = res_p.residual
checks["crease with the skin plate (mm)"] = 10 * crease_p
assert res_p.converged and (SMOKE or crease_p < crease)  # the plate smooths the simulated skin
skins = [skin_sim, res_l.X[:anat.n_skin], res_p.X[:anat.n_skin]]
path3 = viz.render_faces(OUT / "11_ict_skin_layer.png", skins, model.triangles, scalars=[gap, gap_l, gap_p],
                         scale=viz.ScalarScale(cmap="YlOrRd", clim=(0, max(gap.max(), gap_l.max(), gap_p.max(), 1e-3)),
                                               title="distance, simulated to rig (mm)"),
                         titles=[f"{name}\ncrease {10 * c:.3f} mm, max {g.max():.2f} mm" for name, c, g in
                                 (("one flesh", crease, gap), ("a skin layer 30x stiffer", crease_l, gap_l),
                                  ("the skin as a plate", crease_p, gap_p))],
                         mouth=viz.mouth_loop(model))
print(f"wrote {path3}")
viz.show(path3)

# %% [markdown]
# ## Step 5: what one muscle alone can move
#
# In the paper's model the activations are not controls: they follow the rig's controls through
# the muscles' lengths, $a(L(C(b, j)))$ (Eq. 7-9).  Suppose one muscle were driven directly.  At
# an equilibrium $f(X, a) = 0$ a change of activation $\delta a_m$ moves the flesh by
#
# $$\frac{\partial X}{\partial a_m} = H_{UU}^{-1} f_{a,m},$$
#
# with $f_{a,m}$ the active fibre forces of muscle $m$ at unit activation (Eq. 5) and $H_{UU}$
# the stiffness of Sec. 7: one factorisation for all muscles (`Sensitivity.dX_da`).  Checked
# against a solve with a little extra activation; the picture shows where the muscle that moves
# the mouth most moves the skin, and beside it the most that any one muscle moves each vertex.
# A unit of activation moves this face by millimetres at most: the tracks hold each muscle's
# shape to the rig's, so this model's expressions come from the rig's shapes
# (`benchmarks/bench_reach.py` measures what more controls could add).

# %%
t = time.perf_counter()
dXda = sensitivities.Sensitivity(plated, res_p, b, j).dX_da()
motion = 10 * np.linalg.norm(dXda[:3 * anat.n_skin].reshape(anat.n_skin, 3, -1), axis=1)  # mm per unit, (V, M)
mouth = heldout.mouth_region(model)  # the skin within 2 cm of the lips
m = int(np.argmax(motion[mouth].max(axis=0)))  # the muscle that moves the mouth most
h = 1e-5
extra = np.zeros(len(anat.muscle_names))
extra[m] = h
moved = plated.solve(b, j, X0=res_p.X, tol=1e-11, max_iter=30, extra_activation=extra)
fd = (moved.X - res_p.X).reshape(-1) / h
err = np.abs(fd - dXda[:, m]).max() / np.abs(dXda[:, m]).max()
print(f"dX/da for {len(anat.muscle_names)} muscles in {time.perf_counter() - t:.0f} s; the one that moves the "
      f"mouth most, {anat.muscle_names[m]}, moves it by up to {motion[mouth, m].max():.2f} mm per unit activation "
      f"(any muscle, anywhere: {motion.max():.2f} mm); against a solve with {h:g} more: relative error {err:.1e}")
checks["dX/da vs a solve"] = err
checks["one muscle's reach at the mouth: largest (mm per unit)"] = motion[mouth, m].max()
assert moved.converged and err < 1e-3
path4 = viz.render_faces(OUT / "11_ict_one_muscle.png", [res_p.X[:anat.n_skin]] * 2, model.triangles,
                         scalars=[motion[:, m], motion.max(axis=1)],
                         scale=viz.ScalarScale(cmap="viridis", clim=(0, max(motion.max(), 1e-6)),
                                               title="skin motion per unit activation (mm)"),
                         titles=[f"{anat.muscle_names[m]} alone\nup to {motion[:, m].max():.2f} mm",
                                 f"largest of the {len(anat.muscle_names)}\nup to {motion.max():.2f} mm"],
                         mouth=viz.mouth_loop(model))
print(f"wrote {path4}")
viz.show(path4)

# %% [markdown]
# ## Step 6: pressed lips that cannot cross
#
# Lesson 5 (step 2) put the lips under IPC's barrier (Li et al. 2020) on the stylised face: a
# log barrier on the true distance between the two lips' triangles, active below $\hat d$ =
# 0.5 mm, each Newton step cut to the fraction that continuous collision detection finds free of
# crossings.  Here the same barrier holds the ICT face's lips and its own teeth (the rig ships
# `upper_teeth` and `lower_teeth`; the lower ones move with the jaw) instead of the ellipsoids
# used above.  The rig's `mouthPress` pushes each lip through the other; the simulation keeps them
# apart.  The ICT lips meet at the mouth corners at rest (0.034 mm apart at the closest), so a
# pair that is close at rest activates only once it has come half of the way closer
# (`BarrierContact.activation`).  Each state is judged by an intersection test of the triangles,
# not by the barrier's own distances.  The rig's pressed lips cross from the first millimetre, so
# the solve starts near the neutral, and Newton walks the rest.

# %%
label6, weights6 = ("rest", {}) if SMOKE else ("lips pressed", {"mouthPress_L": 1.0, "mouthPress_R": 1.0})
b6, j6 = ict.controls(model, **weights6)
barrier = quasistatics.MuscleSimulation.from_model(model, anat, quasistatics.SimulationOptions(
    skin_bending=heldout.SKIN_BENDING, teeth="model"))
term = barrier.contacts.barrier
t = time.perf_counter()
pressed = barrier.solve(b6, j6, max_iter=60)
states = {"the rig": barrier.warm_start(b6, j6), "simulated": pressed.X}
q6 = barrier.inputs(b6, j6)
crossed = {name: term.crossings(X, q6) for name, X in states.items()}
print(f"{label6}, simulated: {pressed.message} in {pressed.iterations} Newton steps, {time.perf_counter() - t:.0f} s; "
      f"a lip vertex {10 * term.surface_distances(pressed.X, j6).min():.3f} mm from the other lip or the teeth at the "
      f"closest")
print("crossing triangle pairs:", crossed)
checks["lips pressed, barrier: crossings"] = crossed["simulated"]
checks["lips pressed, the rig: crossings"] = crossed["the rig"]
checks["lips pressed, barrier: residual"] = pressed.residual
assert pressed.converged and crossed["simulated"] == 0
assert SMOKE or crossed["the rig"] > 0  # the rig's own pressed lips cross

# %% [markdown]
# The lower lip seen from above with the upper lip taken away, coloured by each vertex's distance
# to the upper lip or the teeth (mm): black is contact.  A distance has no sign: where the rig's
# lip has gone through the upper lip it is black along the line where the two cut each other, and
# reads the distance on the far side beyond it; the crossing count in each title tells.

# %%
def lip_distance_map(X):
    d = np.full(anat.n_skin, 1.0)  # mm: the colour scale's top, for the skin away from the lips
    d[term.flesh] = 10.0 * np.minimum(term.surface_distances(X, j6), 0.1)
    return d


lower = model.triangles[np.isin(model.triangles, model.groups["lip_lower"]).all(axis=1)]
path5 = viz.render_faces(OUT / "11_ict_lip_contact.png", [X[:anat.n_skin] for X in states.values()], lower,
                         titles=[f"the rig's own pressed lips\n{crossed['the rig']} crossing triangle pairs",
                                 f"simulated\n{crossed['simulated']} crossing triangle pairs, "
                                 f"{pressed.iterations} Newton steps"],
                         scalars=[lip_distance_map(X) for X in states.values()],
                         scale=viz.ScalarScale(cmap="magma", clim=(0.0, 1.0),
                                               title="distance to the upper lip or the teeth (mm)",
                                               extend="max"),  # capped at 1 mm: the triangle stands for 1 mm or more
                         layout=viz.Layout(view="above", tile=(480, 320)))
print(f"wrote {path5}")
viz.show(path5)

# %%
checks.save(OUT / "11_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
