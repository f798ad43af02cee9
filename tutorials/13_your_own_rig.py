# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 13: bring your own rig
#
# Everything so far ran on rigs this kit ships or converts.  This lesson is the recipe for yours:
# a neutral mesh and one mesh per blendshape, as OBJ files from Blender, Maya or a capture
# pipeline, all with the same vertices in the same order.  Five steps:
#
# 1. read the OBJ files into the arrays of a model file (`reference/io.py`, `SURFACE_SCHEMA`);
# 2. name the few landmarks, curves and lip groups the anatomy builder needs;
# 3. save and load it (the loader checks every field and names what is wrong);
# 4. build the anatomy from the surface and store it in the same file;
# 5. simulate an expression and fit one the rig was not built from, with both models.
#
# So that the lesson runs anywhere, "your rig" is written out first from the tiny stylised face
# as OBJ files; point `MY_RIG` at a folder of your own (`neutral.obj` and one OBJ per shape) and
# the rest runs unchanged, once the landmark indices of step 2 are yours.

# %%
import os
import time
from pathlib import Path

import numpy as np
import trimesh

from reference import builder, experiments, fitting, gradcheck, heldout, io, viz
from reference.anatomy import Anatomy

OUT = Path(os.environ.get("REFERENCE_OUT", "out"))  # (no __file__: this runs as a notebook too)
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
source = io.load_default("tiny")  # stands in for your rig below (481 vertices: the lesson takes seconds)
MY_RIG = Path(os.environ.get("MY_RIG", OUT / "my_rig"))
if "MY_RIG" not in os.environ:  # write the stand-in: one OBJ per shape
    io.export_surface(MY_RIG / "neutral.obj", source.neutral, source.triangles, uv=source.uv)
    for name, delta in zip(source.blendshape_names, source.blendshape_deltas):
        io.export_surface(MY_RIG / f"{name}.obj", source.neutral + delta, source.triangles)
print(f"your rig: {MY_RIG}, {len(list(MY_RIG.glob('*.obj')))} OBJ files")

# %% [markdown]
# ## Step 1: OBJ files to arrays
#
# `process=False` keeps trimesh from merging or reordering vertices: the blendshape deltas
# $B_k = x_k - n$ (Eq. 1) only mean something if vertex $v$ is the same point of the face in
# every file.  Lengths are in centimetres (scale yours if it is in metres or millimetres), and
# the triangles must be counter-clockwise seen from outside (the renderer and the anatomy use the
# outward normals).

# %%
def read(path):
    mesh = trimesh.load(path, process=False, maintain_order=True)
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64), mesh


neutral, triangles, mesh = read(MY_RIG / "neutral.obj")
uv = np.asarray(mesh.visual.uv, float) if getattr(mesh.visual, "uv", None) is not None else np.zeros((len(neutral), 2))
# one shape is kept out of the rig, to fit in step 5 as an expression the rig does not hold
HELD_OUT = os.environ.get("MY_RIG_HELD_OUT", "AU18")  # the pucker
names = sorted(p.stem for p in MY_RIG.glob("*.obj") if p.stem not in ("neutral", HELD_OUT))
deltas = []
for name in names:
    x, tri, _ = read(MY_RIG / f"{name}.obj")
    if x.shape != neutral.shape or not np.array_equal(tri, triangles):
        raise SystemExit(f"{name}.obj does not share the neutral's vertices and triangles")
    deltas.append(x - neutral)
deltas = np.stack(deltas)
print(f"{len(neutral)} vertices, {len(triangles)} triangles, {len(names)} blendshapes; "
      f"largest displacement {np.abs(deltas).max():.2f} cm")
checks["OBJ round trip (cm)"] = float(np.abs(neutral - source.neutral).max())
assert checks["OBJ round trip (cm)"] < 1e-5  # OBJ keeps about 8 digits

# %% [markdown]
# ## Step 2: what the anatomy builder needs to know about your face
#
# The builder places the flesh, bones and muscles from the surface alone, but it has to know
# where a few features are: vertex indices of the landmarks below (pick them in your modelling
# tool), the inner contour of each lip (curves, also used for rotoscoping in Eq. 16) and the
# vertices of each lip (groups, for lip contact and the mouth region).  The jaw joint $T(j)$
# (Eq. 2) needs a pivot and per-vertex skinning weights; a rig without a jaw joint gets both
# from its jaw shapes as lesson 10 shows (`reference.jaw`).  Here they come from the stand-in.

# %%
print("landmarks:", ", ".join(source.landmarks))
print("curves:", ", ".join(source.curves), "| groups:", ", ".join(source.groups))
arrays = {
    "format": io.FORMAT, "format_version": io.FORMAT_VERSION, "units": "cm",
    "description": "my rig, read from OBJ files",
    "neutral": neutral, "triangles": triangles, "uv": uv, "albedo": np.full((len(neutral), 3), 0.7),
    "blendshape_names": np.array(names), "blendshape_deltas": deltas,
    "jaw_pivot": source.jaw_pivot, "jaw_weights": source.jaw_weights,
    "landmark_names": np.array(list(source.landmarks)),
    "landmark_vertices": np.array(list(source.landmarks.values())),
    **io.pack_ragged("curve", source.curves), **io.pack_ragged("group", source.groups),
}

# %% [markdown]
# ## Step 3: save and load, with the checks
#
# `io.save` validates before it writes (nothing is written when a field is wrong, and an existing
# file is replaced only once the new one is complete).  A typical slip, a landmark index past the
# last vertex, and what the loader says:

# %%
path = OUT / "my_rig.npz"
path.unlink(missing_ok=True)  # (a fresh start, so that "nothing written" can be seen)
try:
    io.save(path, {**arrays, "landmark_vertices": arrays["landmark_vertices"] + len(neutral)})
except io.ModelFormatError as err:
    print("refused:", err)
    checks["bad landmark refused"] = 1.0
assert not path.exists()
model = io.load(io.save(path, arrays))
print(model)

# %% [markdown]
# ## Step 4: the anatomy, stored in the same file
#
# `builder.build` extrudes the flesh under the skin, places the bones and the muscles
# (`reference/volumetric.py` is the tetrahedral-mesher path for a real rig, lesson 10).  Its
# arrays go into the model file beside the surface, so the next session loads it in a second.

# %%
t0 = time.perf_counter()
anatomy = builder.build(model)
print(f"anatomy built in {time.perf_counter() - t0:.1f} s: {len(anatomy.X)} flesh vertices, "
      f"{len(anatomy.tets)} tets, {len(anatomy.muscle_names)} muscles")
model = io.load(io.save(path, {**model.arrays, **anatomy.to_arrays()}))
assert model.has_volume
checks["stored anatomy round trip (cm)"] = float(np.abs(Anatomy.from_model(model).X - anatomy.X).max())

# %% [markdown]
# ## Step 5: simulate, and fit an expression the rig does not hold
#
# `experiments.make_setup` gives both face models of the file: the blendshape rig and the
# simulated face (Eq. 6, muscle tracks, lip contact where the lip groups are named).  The target
# is the shape kept out of the rig in step 1 (the pucker), so neither model holds it: the fits
# say how well each reaches an expression it was not built from (the ICT version of this test is
# `reference.heldout`).  Both hold the controls to [0, 1] (the bounded dogleg of
# `reference.optimize`), as an animator would.

# %%
setup = experiments.make_setup(model)
smile = {n: 0.6 for n in names if n.startswith("AU12")}
t0 = time.perf_counter()
res = setup.simulation.solve(setup.rig.weights(**smile), np.zeros(6))
print(f"a smile simulated: {res.iterations} Newton steps, {time.perf_counter() - t0:.1f} s, "
      f"residual {res.residual:.1e}")
checks["smile: residual"] = res.residual
target = read(MY_RIG / f"{HELD_OUT}.obj")[0]
K = setup.rig.n_shapes
bounds = (np.concatenate([np.zeros(K), np.full(6, -0.5)]), np.concatenate([np.ones(K), np.full(6, 0.5)]))
fits = {}
for label, face in (("blendshapes", setup.blendshape), ("muscle model", setup.muscle)):
    t0 = time.perf_counter()
    fits[label] = fitting.fit_geometry(face, target, fit_rigid=False, bounds=bounds, max_iter=4)
    f = fits[label]
    print(f"{label:12s}: RMS error {10 * f.report['rms_error']:.2f} mm, max {10 * f.report['max_error']:.2f} mm, "
          f"{time.perf_counter() - t0:.0f} s")
    checks[f"{label}: fit RMS (mm)"] = 10 * f.report["rms_error"]
neutral_rms = 10 * np.sqrt(np.mean(np.sum((target - model.neutral) ** 2, axis=1)))
checks["neutral RMS (mm)"] = neutral_rms
print(f"(the neutral is {neutral_rms:.2f} mm RMS from the target)")
assert all(f.report["rms_error"] * 10 < 0.5 * neutral_rms for f in fits.values())

# %% [markdown]
# ## The picture: the target, both fits and their errors on one scale

# %%
errors = [10 * np.linalg.norm(f.x - target, axis=1) for f in fits.values()]
top = max(float(np.percentile(e, 99.5)) for e in errors)  # the few worst vertices past it: the bar's triangle
used = {"blendshapes": (int(np.sum(np.abs(fits["blendshapes"].pose.w[:K]) > experiments.ACTIVE)), K, "weights"),
        "muscle model": (int(np.sum(setup.muscle.activations(fits["muscle model"].pose.w) > experiments.ACTIVE)),
                         len(setup.anatomy.muscle_names), "activations")}
mouth = heldout.mouth_region(model)  # the skin within 2 cm of the lips
named = {k: viz.fit_title(f"{k} fit", 10 * f.report["rms_error"], *used[k]) for k, f in fits.items()}
pictures = [
    viz.render_faces(OUT / "13_your_rig_fits.png", [target] + [f.x for f in fits.values()], model.triangles,
                     titles=[f"target: {HELD_OUT}\n(not in the rig)"] + list(named.values()),
                     mouth=viz.mouth_loop(model),
                     layout=viz.Layout(frame=mouth)),  # a close-up of the mouth, where they differ
    viz.render_faces(OUT / "13_your_rig_errors.png", [f.x for f in fits.values()], model.triangles, scalars=errors,
                     scale=viz.ScalarScale(cmap="magma", clim=(0, top), title="distance to the target (mm)"),
                     titles=[f"{k}: distance to the target\nRMS {np.sqrt(np.mean(e ** 2)):.2f} mm, max {e.max():.2f} mm"
                             for k, e in zip(fits, errors)],
                     mouth=viz.mouth_loop(model))]
print("wrote", *pictures)
viz.show(*pictures)  # inline when this runs as a notebook

# %%
checks.save(OUT / "13_checks.json")
print("checks:", {k: round(float(v), 6) for k, v in checks.items()})
