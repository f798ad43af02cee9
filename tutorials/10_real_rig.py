# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
# ---

# %% [markdown]
# # Lesson 10: a real rig (the ICT face)
#
# The earlier lessons ran on a face this project generated.  A method is only good when it works
# on a rig it was not designed around, so this lesson takes the ICT Face Model Light (an
# artist/scan-made ARKit-style rig, MIT licence, in `../shared/ict_face`) through the three steps
# a real rig needs before the paper's model applies to it:
#
# 1. a **jaw joint**: the rig moves its jaw by blendshapes only, the paper wants
#    $x(b, j) = T(j)(n + Bb)$ with a 6-DOF joint;
# 2. **the lips** as vertex groups, for lip contact and the mouth region (and a shape whose lips
#    cross unless it is posed on another: the held-out targets need to know);
# 3. **a volumetric flesh**: the soft tissue between the skin and the bones, with solid lips.
#
# It stores the flesh in a model file beside the rig; lesson 11 simulates expressions on it.
# Point `REFERENCE_ICT` at your own copy of `ict_face.npz` if it is not in `../shared/ict_face`.

# %%
import os
import sys
import time
from pathlib import Path

import numpy as np

from reference import (
    anatomy,
    builder,
    geometry,
    gradcheck,
    ict,
    io,
    jaw,
    log_progress,
    viz,
    volumetric,
)
from reference.rig import Rig

SMOKE = os.environ.get("REFERENCE_SMOKE", "0") == "1"
log_progress()  # show the long steps' progress lines (the library logs them)
OUT = Path(os.environ.get("REFERENCE_OUT", "out"))
checks = gradcheck.LessonChecks()  # the numbers this lesson checks (the tests assert them)
ICT = Path(os.environ.get("REFERENCE_ICT", Path("..") / "shared" / "ict_face" / "ict_face.npz"))
if not ICT.is_file():
    print(f"the ICT rig is not at {ICT.resolve()}; set REFERENCE_ICT to your ict_face.npz")
    sys.exit(0)
try:  # Step 4 meshes the flesh with TetGen, an optional extra: without it, one line says how to install it
    volumetric.require_tetgen()
except ImportError as missing:
    sys.exit(f"lesson 10: {missing}")
OUT.mkdir(parents=True, exist_ok=True)

# %% [markdown]
# ## Step 1: the jaw of a rig that has none
#
# The vertices that move most in `jawOpen` (the chin) seed a rigid fit (Kabsch); the vertices
# whose motion it explains to 10% form the mandible's rigid set.  Each jaw shape $k$ then has a
# rigid motion $(R_k, c_k)$ on that set; `jawOpen` is a rotation about the pivot,
# $c = (I - R)p$; each vertex's weight $w_v$ is the multiple of the rigid motion that best fits its
# displacements over the four shapes; and a residual blendshape $r_k$ makes
# $x(e_k, j_k) = n + d_k$ exactly.

# %%
src = ict.load_source(ICT)
names = [str(n) for n in src["expression_names"]]
est = jaw.estimate_jaw(src["neutral"], src["deltas"].astype(float), names)
print(est)
model = ict.from_ict(ICT)
rig = Rig.from_model(model)
for name in jaw.JAW_SHAPES:
    b, j = ict.controls(model, **{name: 1.0})
    err = np.linalg.norm(rig.evaluate(b, j) - ict.expression(ICT, name), axis=1)
    print(f"{name:10s}: x(e_k, j_k) reproduces the shape to {np.sort(err)[-91]:.1e} cm "
          f"(max {10 * err.max():.2f} mm at the untangled lip corners)")
    checks[f"{name} reproduced (cm)"] = np.sort(err)[-91]
    assert np.sort(err)[-91] < 1e-9
checks["jaw: least explained"] = min(est.explained.values())
assert min(est.explained.values()) > 0.5  # the joint carries most of every jaw shape

# %% [markdown]
# ## Step 2: the lips, and a skin that cuts itself
#
# The lips are the skin between the mouth opening (the surface's hole nearest the inner lip
# contours) and the outer lip contours, split by which half of the opening is nearer along the
# mesh.  The shipped neutral has its lips pressed *into* each other at the mouth corners: a
# volume cannot be meshed inside a surface that cuts itself, so the converter moves those
# vertices apart (at most 0.4 mm).

# %%
up, lo = model.groups["lip_upper"], model.groups["lip_lower"]
print(f"upper lip {len(up)} vertices, lower lip {len(lo)} vertices")
before = geometry.self_intersections(src["neutral"], src["triangles"])[0].size
after = geometry.self_intersections(model.neutral, model.triangles)[0].size
moved = np.linalg.norm(model.neutral - src["neutral"], axis=1)
print(f"self-intersecting triangle pairs: {before} shipped, {after} untangled "
      f"({(moved > 0).sum()} vertices moved, at most {10 * moved.max():.2f} mm)")
assert before > 0 and after == 0 and len(up) > 200 and len(lo) > 200

# %% [markdown]
# ## Step 3: a shape sculpted on another's pose
#
# Lesson 11 and `reference.heldout` fit expressions held out of the rig.  Most ICT shapes are
# made on the neutral; `mouthClose` is not: as ARKit's, it closes the lips *of an open jaw*
# (Apple's documentation: it describes the lips' closing "without relation to the position of
# the jaw", so some values "can produce unrealistic facial expressions" unless the others are
# set too).  `ict.lip_midline` says where the lower lip's top is against the upper lip's bottom
# at the mouth's midline: alone, mouthClose lifts the lower lip *through* the upper one (above
# it and in front); on `jawOpen`, the lips meet, the lower tucked behind the upper.  No face can
# fit the lone shape without its lips crossing, so the held-out target is the pair
# (`heldout.POSED_ON`, `heldout.target`), written `mouthClose+jawOpen` (`ict.expression`
# adds the deltas of expressions joined by `+`).

# %%
shapes = {"neutral": model.neutral, "mouthClose alone": ict.expression(ICT, "mouthClose"),
          "jawOpen": ict.expression(ICT, "jawOpen"), "mouthClose + jawOpen": ict.expression(ICT, "mouthClose+jawOpen")}
where = {name: ict.lip_midline(model, x) for name, x in shapes.items()}
for name, (rise, ahead) in where.items():
    print(f"{name:22s} lower lip's top {10 * rise:+6.1f} mm above the upper's bottom, {10 * ahead:+6.1f} mm in front")
checks["mouthClose alone: lower lip above the upper (cm)"] = where["mouthClose alone"][0]
checks["mouthClose alone: lower lip in front (cm)"] = where["mouthClose alone"][1]
checks["mouthClose + jawOpen: lower lip in front (cm)"] = where["mouthClose + jawOpen"][1]
path = viz.lip_profiles(
    OUT / "10_ict_mouth_close.png", list(shapes.values()), model.triangles, model,
    titles=[f"{n}\nlower lip: {10 * r:+.0f} mm up, {10 * a:+.0f} ahead" for n, (r, a) in where.items()])
print(f"wrote {path}")
viz.show(path)

# %% [markdown]
# ## Step 4: the volumetric flesh
#
# Soft-tissue depths at landmarks from the forensic tables (De Greef et al. 2006: forehead
# 5.5 mm, nose 3, lips 12-13, chin 11, cheeks 18), interpolated harmonically; the bone surface is
# the skin moved inward by that depth (clamped where it would fold, shrunk where it would cut the
# skin); the lips have no bone, a wall behind them closes them as solids; TetGen fills the
# volume keeping the skin's vertices as the first flesh vertices.
#
# The bone surface holds the flesh: on the cranium where the skin's jaw weight $w$ is low, on
# the jaw where it is high.  In the band between ($|w - 0.5| < 0.3$) it is left free: the inside
# of the cheeks slides over the teeth.  Below the chin the band is the floor of the mouth, which
# hangs from the mandible to the hyoid bone and moves partly with the jaw: there each bone
# vertex $X$ follows both bones, $X(j) = (1 - s) X + s\,T(j) X$ with $s$ the jaw weight of the
# skin above it (linear blend skinning, as the rig moves its skin).  Without it the skin under
# the chin hangs between the bones when the jaw opens (the README's held-out section).
#
# The tissue of that floor is muscle (the mylohyoid and the anterior digastric), and the rig's
# open jaw sculpts it into a bulge that a passive flesh does not make.  So the real rig gets two
# muscles more than the stylised face's 17, `builder.FLOOR_OF_MOUTH`, one on each side from the
# hyoid to the inside of the mandible behind the chin; their tracks (Sec. 5) carry the tissue
# under the chin where the rig's shapes put it (lesson 11 and the README measure what that buys).

# %%
t = time.perf_counter()
anat = volumetric.build_volumetric(model, muscles=builder.WITH_FLOOR_OF_MOUTH)  # the 17 and the floor's two
q = anat.quality()
print(f"built in {time.perf_counter() - t:.0f} s: {q}")
s = anat.bone  # each held vertex's share of the jaw's motion
floor = np.sum((s > 0) & (s < 1))
print(f"{len(anat.constrained)} vertices held by the bones: {np.sum(s == 0)} on the cranium, {np.sum(s == 1)} "
      f"on the jaw, {floor} on the floor of the mouth carried by both; {len(anat.muscle_names)} muscles")
checks["floor of the mouth: vertices carried by both bones"] = floor
assert q.min_volume > 0 and np.array_equal(anat.X[:anat.n_skin], model.neutral)

# %% [markdown]
# ## Step 5: the flesh stored with the rig
#
# The anatomy's arrays (flesh vertices, tets, bones, muscles, fibres) go into the model file
# beside the surface, as for any rig (lesson 13); loading it takes a fraction of a second, the
# build took the seconds above.  Lesson 11 reads this file.

# %%
stored = io.save(OUT / "10_ict_face_with_flesh.npz", {**model.arrays, **anat.to_arrays()})
again = anatomy.Anatomy.from_model(io.load(stored))
print(f"stored {stored} ({stored.stat().st_size / 1e6:.1f} MB)")
checks["stored flesh round trip (cm)"] = float(np.abs(again.X - anat.X).max())
assert np.array_equal(again.tets, anat.tets) and checks["stored flesh round trip (cm)"] == 0.0

# %% [markdown]
# ## The picture: the lips, the jaw weights, and the muscles in the flesh

# %%
colours = np.tile([0.85, 0.8, 0.75], (len(model.neutral), 1))
colours[up], colours[lo] = [0.85, 0.2, 0.2], [0.2, 0.3, 0.85]
pictures = [
    viz.render_faces(OUT / "10_ict_lips.png", [model.neutral], model.triangles, colors=colours,
                     titles=[f"lips: upper red ({len(up)} vertices), lower blue ({len(lo)})"],
                     layout=viz.Layout(tile=(520, 440), frame=np.concatenate([up, lo]),
                                       margin=1.0)),  # a close-up: the lips, as wide again around
    viz.render_faces(OUT / "10_ict_jaw_weights.png", [model.neutral, model.neutral], model.triangles,
                     scalars=[model.jaw_weights, model.jaw_weights],
                     scale=viz.ScalarScale(clim=(0, 1), title="jaw weight (0 cranium, 1 jaw)"),
                     titles=["jaw weights", "jaw weights, side"], layout=viz.Layout(view=["front", "side"])),
    viz.render_anatomy(OUT / "10_ict_anatomy.png", [model.neutral] * 2, model.triangles,
                       viz.MuscleDrawing.of(anat, [anat.X] * 2),
                       titles=[f"{len(anat.muscle_names)} muscles in the flesh", "side"],
                       layout=viz.Layout(view=["front", "side"]))]
print("wrote", *pictures)
viz.show(*pictures)  # inline when this runs as a notebook

# %%
checks.save(OUT / "10_checks.json")
print("checks:", {k: round(float(v), 12) for k, v in checks.items()})
