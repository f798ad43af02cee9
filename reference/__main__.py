"""Command line: ``python -m reference demo | info | build | oracle | performance | capture | capture-report``.

``performance`` and ``capture`` make a sequence folder from a rig and capture one, frame by frame;
``capture-report`` draws a capture (:mod:`reference.performance`, :mod:`reference.capture`,
:mod:`reference.capture_viz`; their flags and bodies live there).

``demo``
          loads the embedded default model (or any model file, or the ICT rig), evaluates the
          hybrid rig, builds or loads its anatomy, precomputes the muscle blendshapes and writes
          pictures and meshes to ``--out`` (default ``out/``); also for the ICT rig when
          ``../shared`` has it; then runs the paper's two fitting experiments (a pucker in 3D,
          an expression from one image) with both face models (``--experiments``, on the tiny
          face by default) and prints a summary table.
``info``
          validates a model file and prints what it holds.
``build``
          regenerates the stylised face (``data_small/make_face.py``) at a chosen resolution.
``oracle``
          writes the golden cases (``oracle dump DIR``) or checks a backend module against them
          (``oracle check --backend MODULE_OR_FILE [--cases GLOB] [--dtype float32] [--timeout S]``),
          :mod:`reference.oracle`; the backend runs in a worker process, so that a hang, a crash or
          an exit of it is one case's row.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

from . import cli, io, log_progress
from .errors import InputError, as_positive
from .ict import from_ict
from .io import DEFAULT_MODELS
from .rig import Rig

log = logging.getLogger("reference.__main__")  # the numbered steps (a name, not __name__: "__main__" when run with -m)


def _load(spec: str) -> io.FaceModel:
    """A model from a name (``tiny``, ``small``), ``ict[:path]``, or a path to a model file."""
    if spec == "ict" or spec.startswith("ict:"):
        return from_ict(spec[4:] or ICT_DEFAULT)
    return io.load(spec)


def _bar(items, desc: str, unit: str):
    """A progress bar over the items of a long step, on a terminal only (stderr; not in pipes,
    logs or tests)."""
    from tqdm import tqdm

    items = list(items)
    return tqdm(items, desc=f"    {desc}", unit=unit, leave=False, disable=not sys.stderr.isatty())


def _write(line: str) -> None:
    """A line of output that does not break a progress bar."""
    from tqdm import tqdm

    tqdm.write(line, file=sys.stdout)


class _Progress:
    """Prints numbered steps with elapsed time, so long runs show where they are."""

    def __init__(self, total: int):
        self.total, self.step, self.t0 = total, 0, time.perf_counter()

    def __call__(self, message: str) -> None:
        self.step += 1
        log.info(f"[{self.step}/{self.total} {time.perf_counter() - self.t0:6.1f} s] {message}")


EXPRESSIONS = (  # the paper's Fig. 4 poses, by the names each rig uses
    {"smile": {"AU12_L": 1.0, "AU12_R": 1.0, "AU6": 0.5}, "pucker": {"AU18": 1.0}, "funneler": {"AU22": 1.0}},
    {"smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0}, "frown": {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0},
     "press": {"mouthPress_L": 1.0, "mouthPress_R": 1.0}},
)
ICT_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "ict_face" / "ict_face.npz"


def _pose_title(name: str, weights: dict, model) -> str:
    """A pose's tile title: its name, then its controls and weights, each code with its name
    (:func:`reference.viz.control_labels`), one a line."""
    from . import viz

    return "\n".join([name] + [f"{label} {w:g}" for label, w in zip(viz.control_labels(weights, model),
                                                                       weights.values())])


def _expressions(rig: Rig) -> dict:
    for table in EXPRESSIONS:
        if all(name in rig.names for pose in table.values() for name in pose):
            return table
    return {name: {name: 1.0} for name in rig.names[:3]}


def surface_pictures(model, out: Path, progress) -> list:
    """Neutral, blendshapes, where they act, the jaw and its weights; meshes for Blender."""
    from . import viz

    rig = Rig.from_model(model)
    colors, n = model.albedo, model.neutral
    progress("rendering the neutral face (front, three-quarter, side)")
    paths = [viz.render_faces(out / "face_neutral.png", [n, n, n], model.triangles, colors,
                              titles=["front", "three-quarter", "side"],
                              layout=viz.Layout(view=["front", "three_quarter", "side"]))]
    progress("rendering blendshapes")
    wanted = [s for s in ("AU1", "AU4", "AU12_L", "AU12_R", "AU18", "AU22", "AU24", "AU10",
                          "mouthSmile_L", "browInnerUp_L", "mouthFrown_L", "mouthPress_L")
              if s in rig.names][:8] or list(rig.names[:8])
    zero_j = np.zeros(6)
    shapes = [rig.evaluate(rig.weights(**{s: 1.0}), zero_j) for s in wanted]
    named = viz.control_labels(wanted, model, sep="\n")  # the FACS code and its name
    paths.append(viz.render_faces(out / "face_blendshapes.png", shapes, model.triangles, colors,
                                  titles=named, mouth=viz.mouth_loop(model),
                                  layout=viz.Layout(columns=4, tile=(300, 340))))
    magnitudes = [np.linalg.norm(model.blendshape_deltas[rig.names.index(s)], axis=1) for s in wanted]
    paths.append(viz.render_faces(out / "blendshape_regions.png", [n] * len(wanted), model.triangles,
                                  scalars=magnitudes, titles=named,
                                  scale=viz.ScalarScale(cmap="magma", title="displacement at weight 1 (cm)"),
                                  layout=viz.Layout(columns=4, tile=(300, 340))))
    progress("opening the jaw (axis-angle about x at the pivot, linear blend skinning)")
    angles = (0.0, 0.15, 0.3)
    correct = {"AU26": 1.0} if "AU26" in rig.names else {}
    jaw = [rig.evaluate(rig.weights(**(correct if a else {})), np.array([a, 0, 0, 0, 0, 0])) for a in angles]
    paths.append(viz.render_faces(out / "face_jaw.png", jaw, model.triangles, colors,
                                  titles=[f"jaw {a:.2f} rad" for a in angles], mouth=viz.mouth_loop(model),
                                  layout=viz.Layout(view="three_quarter")))
    paths.append(viz.render_faces(out / "jaw_weights.png", [n], model.triangles,
                                  scalars=[model.jaw_weights], titles=["jaw skinning weights"],
                                  scale=viz.ScalarScale(title="weight (0 cranium, 1 jaw)")))
    progress("exporting meshes (OBJ with UVs for Blender, PLY with colours)")
    paths.append(io.export_surface(out / "face_neutral.obj", n, model.triangles, uv=model.uv))
    paths.append(io.export_surface(out / "face_neutral.ply", n, model.triangles, colors=colors))
    paths.append(io.export_surface(out / "face_jaw_open.ply", jaw[-1], model.triangles, colors=colors))
    return paths


def _has_tetgen() -> bool:
    """Whether TetGen's wrapper (the ``volumetric`` extra) imports."""
    from . import volumetric

    try:
        volumetric.require_tetgen()
    except ImportError:
        return False
    return True


def anatomy_pictures(model, out: Path, prefix: str, progress, real_rig: bool = False) -> list:
    """The muscles at rest and with the jaw open (Fig. 2) and under expressions (Fig. 4).  A model
    without a stored anatomy gets the prism builder's, or with ``real_rig`` the real-rig path's:
    the volumetric flesh with the floor of the mouth's two muscles (as ``heldout.make_heldout``)."""
    from . import anatomy, builder, viz, volumetric

    rig = Rig.from_model(model)
    if model.has_volume:
        progress(f"{prefix}: loading the anatomy stored in the model file")
        anat = anatomy.Anatomy.from_model(model)
    elif real_rig and _has_tetgen():
        progress(f"{prefix}: building the volumetric flesh (TetGen), the bones and "
                 f"{len(builder.WITH_FLOOR_OF_MOUTH)} muscles")
        anat = volumetric.build_volumetric(model, muscles=builder.WITH_FLOOR_OF_MOUTH)
    elif real_rig:
        progress(f"{prefix}: building the prism builder's flesh, the bones and its 17 muscles (the volumetric "
                 f"flesh needs TetGen: {volumetric.INSTALL})")
        anat = builder.build(model)
    else:
        progress(f"{prefix}: building the anatomy from the surface (flesh tets, bones, muscles)")
        anat = builder.build(model)
    print(f"    {anat.quality()}; {len(anat.constrained)} constrained vertices, "
          f"{len(anat.muscle_names)} muscles")
    progress(f"{prefix}: the per-blendshape Poisson solves (Eq. 10-11) and the muscle blendshapes (Eq. 7-9)")
    dX = anat.volume_basis(rig.deltas)
    flesh = anat.volume_rig(rig, dX)
    muscles = anat.muscle_model(rig)
    mtets = anat.muscle_tet_lists()

    def draw(path, poses, titles, view, **kw):
        X = [flesh.evaluate(b, j) for b, j in poses]
        drawing = viz.MuscleDrawing(fleshes=X, tets=anat.tets, muscle_tets=mtets, names=anat.muscle_names,
                                    curves=[muscles.curves(b, j) for b, j in poses],
                                    curve_offsets=muscles.curve_offsets)
        return viz.render_anatomy(path, [x[:anat.n_skin] for x in X], model.triangles, drawing, titles=titles,
                                  layout=viz.Layout(view=view), **kw)

    progress(f"{prefix}: muscles at rest and with the jaw open (Fig. 2), and under expressions (Fig. 4)")
    zero_b, zero_j, open_j = rig.weights(), np.zeros(6), np.array([0.3, 0, 0, 0, 0, 0])
    corrective = rig.weights(**({"AU26": 1.0} if "AU26" in rig.names else {}))
    paths = [draw(out / f"{prefix}_muscles_jaw.png", [(zero_b, zero_j), (corrective, open_j)],
                  ["muscles, neutral", "jaw open 0.3 rad"], ["front", "three_quarter"])]
    table = _expressions(rig)
    poses = [(rig.weights(**w), zero_j) for w in table.values()]
    # coloured by activation: the shapes differ by millimetres, the activations by a lot
    paths.append(draw(out / f"{prefix}_muscles_expressions.png", [(zero_b, zero_j)] + poses,
                      ["neutral"] + [_pose_title(k, w, model) for k, w in table.items()], "front",
                      activations=[muscles.activations(b, j) for b, j in [(zero_b, zero_j)] + poses]))
    print("    activations a_m(L(C_m(b, j))) (Eq. 9), the three largest per expression:")
    for name, (b, j) in zip(table, poses):
        a = muscles.activations(b, j)
        top = np.argsort(-a)[:3]
        print(f"      {name:9s} " + ", ".join(f"{muscles.names[k]} {a[k]:.2f}" for k in top))
    cell_muscle = np.full(len(anat.tets), -1)
    for m, mt in enumerate(mtets):
        cell_muscle[mt] = m
    bone = np.full(len(anat.X), -1.0)  # -1: free; else the jaw's share of the bone motion
    bone[anat.constrained] = anat.bone
    paths.append(io.export_tets(out / f"{prefix}_flesh.vtu", anat.X, anat.tets,
                                point_data={"jaw_weight": anat.jaw_weights, "bone": bone},
                                cell_data={"muscle": cell_muscle}))
    return paths


def render_pictures(model, out: Path, progress) -> list:
    """The face through the differentiable renderer (Sec. 8.3): two SH lights, the depth buffer."""
    from . import render, viz

    progress("rendering: pinhole camera, z-buffer, 9-coefficient SH light, Lambertian albedo (Sec. 8.3)")
    rig = Rig.from_model(model)
    camera = render.Camera.facing(model.neutral, 720, 540)
    renderer = render.Renderer(camera, model.triangles, len(model.neutral), background=(0.1, 0.1, 0.12))
    key = render.default_light()
    side = render.project_light(lambda w: 0.15 + 1.3 * np.maximum(w @ np.array([0.8, 0.1, 0.6]), 0), 60, 120)
    smile = rig.evaluate(rig.weights(**{n: 1.0 for n in ("AU12_L", "AU12_R") if n in rig.names}), np.zeros(6))
    shots = [renderer.render(model.neutral, model.albedo, key), renderer.render(model.neutral, model.albedo, side),
             renderer.render(smile, model.albedo, key)]
    depth = np.where(shots[0].covered, shots[0].raster.depth, np.nan)
    print(f"    720x540: {shots[0].covered.sum()} covered pixels, {shots[0].boundary.sum()} on silhouettes")
    return [viz.image_grid(out / "face_render.png", [s.image for s in shots] + [depth],
                           ["SH key light", "SH side light", "smile (rig), key light", "depth buffer"],
                           columns=4, scales=[None, None, None, viz.MapScale(title="camera depth Z (cm)")])]


SIMULATED = (  # poses the demo simulates, by the names each rig uses
    {"smile": ({"AU12_L": 1.0, "AU12_R": 1.0}, 0.0), "pucker": ({"AU18": 1.0}, 0.0),
     "lips pressed": ({"AU24": 1.0}, 0.0), "jaw open": ({"AU26": 1.0}, 0.3)},
)


def simulation_pictures(model, out: Path, progress) -> list:
    """Simulate expressions (Eq. 6) and show the faces and the muscles coloured by activation."""

    from . import anatomy, quasistatics, viz

    rig = Rig.from_model(model)
    anat = anatomy.Anatomy.from_model(model)
    table = next((t for t in SIMULATED if all(n in rig.names for w, _ in t.values() for n in w)), None)
    if table is None:
        print("    (no simulated poses for this rig's blendshape names)")
        return []
    progress("simulating expressions: muscle tracks, activations, lip and teeth contact (Eq. 3-6)")
    sim = quasistatics.MuscleSimulation.from_model(model, anat)  # with the lips' barrier where it names its lips
    contacts = sim.contacts
    print(f"    {'pose':13s} {'Newton':>6s} {'max |f_U|':>10s} {'time':>7s} {'|x - x_rig|':>11s} "
          f"{'lip gap':>8s}  most active")
    skins, fleshes, acts, titles = [], [], [], []
    for name, (w, jaw) in _bar(table.items(), "simulating", "pose"):
        b, j = rig.weights(**w), np.array([jaw, 0, 0, 0, 0, 0])
        t = time.perf_counter()
        res = sim.solve(b, j, max_iter=100)
        a = sim.muscles.activations(b, j)
        gap_mm = "-"
        if contacts is not None:  # the closest the lips (or the lips and the teeth) come, by the true distance
            d = contacts.barrier.min_distance(res.X, j)
            gap_mm = f"{10 * d:.2f}mm" if np.isfinite(d) else f">{10 * contacts.barrier.dhat:.1f}mm"
        gap = np.abs(res.X[:anat.n_skin] - rig.evaluate(b, j)).max()
        top = np.argsort(-a)[:2]
        _write(f"    {name:13s} {res.iterations:6d} {res.residual:10.1e} {time.perf_counter() - t:6.1f}s {gap:9.3f}cm "
               f"{gap_mm:>8s}  " + ", ".join(f"{sim.muscles.names[k]} {a[k]:.2f}" for k in top))
        skins.append(res.X[:anat.n_skin])
        fleshes.append(res.X)
        acts.append(a)
        titles.append((name, gap))
    paths = [viz.render_faces(out / "face_simulated.png", skins, model.triangles, model.albedo,
                              titles=[f"simulated: {t}\nup to {10 * g:.1f} mm from the rig" for t, g in titles],
                              mouth=viz.mouth_loop(model), layout=viz.Layout(columns=4, view="front"))]
    paths.append(viz.render_anatomy(out / "face_simulated_activations.png", skins, model.triangles,
                                    viz.MuscleDrawing.of(anat, fleshes),
                                    titles=[f"{t}: activation" for t, _ in titles],
                                    activations=acts, layout=viz.Layout(view="front", columns=4)))
    return paths


def experiment_pictures(name: str, out: Path, progress) -> tuple[list, list]:
    """The paper's two comparisons (Sec. 8) on the model ``name``: fits, pictures, summary lines."""
    from . import experiments

    model = _load(name)
    setup = experiments.make_setup(model)
    progress(f"pucker experiment on the {name} face: both models fitted to a 3D target (Eq. 12-13, Fig. 5-6)")
    pucker = experiments.pucker_experiment(setup)
    progress(f"image experiment on the {name} face: light/albedo, curves, shading (Eq. 14-16, Fig. 9)")
    image = experiments.image_experiment(setup)
    paths = _pucker_pictures(setup, pucker, out) + _image_pictures(setup, image, out)
    return paths, pucker.lines[-4:] + image.lines[-5:]


def _pucker_pictures(setup, pucker, out: Path) -> list:
    """The pucker fits beside the target with each one's distance to it below, on one scale; the
    distances alone; the controls each model used; the muscle fit's activations."""
    from . import experiments, viz

    model, tri, fits, target = setup.model, setup.model.triangles, pucker.fits, pucker.target.x
    named = experiments.pucker_titles(pucker)
    errors = [np.linalg.norm(fits[k].x - target, axis=1) * 10 for k in ("blendshape", "muscle")]
    top = max(e.max() for e in errors)
    paths = [viz.render_faces(out / "fit_pucker.png", [target, fits["blendshape"].x, fits["muscle"].x,
                                                       None, fits["blendshape"].x, fits["muscle"].x], tri,
                              model.albedo, scalars=[None, None, None, None] + errors,
                              scale=viz.ScalarScale(cmap="magma", clim=(0, top), title="distance to the target (mm)"),
                              titles=[named["target"], named["blendshape"], named["muscle"], None,
                                      named["blendshape error"], named["muscle error"]],
                              mouth=viz.mouth_loop(model), layout=viz.Layout(columns=3))]
    paths.append(viz.render_faces(out / "fit_pucker_error.png", [fits["blendshape"].x, fits["muscle"].x], tri,
                                  scalars=errors,
                                  scale=viz.ScalarScale(cmap="magma", clim=(0, top),
                                                        title="distance to the target (mm)"),
                                  titles=[named["blendshape error"], named["muscle error"]],
                                  mouth=viz.mouth_loop(model)))
    K = setup.rig.n_shapes
    paths.append(viz.bar_charts(out / "fit_pucker_controls.png",
                                [dict(zip(viz.control_labels(setup.rig.names, model), fits["blendshape"].pose.w[:K])),
                                 dict(zip(setup.simulation.muscles.names, pucker.activations))],
                                [named["blendshape"].replace("fit", "fit: weights b"),
                                 named["muscle"].replace("fit", "fit: activations a(L(C(b, j)))")],
                                threshold=experiments.ACTIVE, ylabel=["blendshape weight", "muscle activation"]))
    anat = setup.anatomy
    paths.append(viz.render_anatomy(out / "fit_pucker_muscles.png", [pucker.muscle_flesh[:anat.n_skin]], tri,
                                    viz.MuscleDrawing.of(anat, [pucker.muscle_flesh]),
                                    titles=[named["muscle"]], activations=[pucker.activations],
                                    layout=viz.Layout(view="front")))
    return paths


def _image_pictures(setup, image, out: Path) -> list:
    """The image fits: the target, each model's curve and shading fits and their differences to
    the target image (one scale); then each shading fit's 3D distance to the truth."""
    from . import experiments, viz

    model, tri = setup.model, setup.model.triangles
    shots = {k: image.fits[k, "shading"].report["rendering"].image for k in ("blendshape", "muscle")}
    curves = {k: image.fits[k, "curves"] for k in ("blendshape", "muscle")}
    light, albedo = image.light["gamma"], image.light["albedo"]
    curve_shots = {k: image.renderer.render(curves[k].x, albedo, light).image for k in curves}
    # each shading fit's difference to the target image, the two on one scale
    differences = {k: np.abs(shots[k] - image.target_image).mean(axis=2) for k in shots}
    scale = (0.0, max(float(np.percentile(d, 99.5)) for d in differences.values()))
    it = experiments.image_titles(image)
    paths = [viz.image_grid(out / "fit_image.png",
                            [image.target_image, curve_shots["blendshape"], shots["blendshape"],
                             differences["blendshape"], image.light["rendering"].image, curve_shots["muscle"],
                             shots["muscle"], differences["muscle"]],
                            ["target image", it["blendshape", "curves"], it["blendshape", "shading"],
                             "blendshape shading: image difference", "neutral, fitted light/albedo (Eq. 14)",
                             it["muscle", "curves"], it["muscle", "shading"], "muscle shading: image difference"],
                            columns=4, style=viz.GridStyle(sequential="magma"),
                            scales=[None, None, None, viz.MapScale(limits=scale,
                                                                   title="|fit - target|, mean over RGB (0..1)")] * 2)]
    # the renders look alike at this size: the 3D error of each shape from one image says more
    # (the expression without the head pose, which one image cannot pin down in depth)
    truth = image.target.X[:setup.anatomy.n_skin]
    faces = {"blendshape": setup.blendshape, "muscle": setup.muscle}
    shapes = [faces[k].evaluate(image.fits[k, "shading"].pose.w) for k in faces]
    errors = [10 * np.linalg.norm(x - truth, axis=1) for x in shapes]
    paths.append(viz.render_faces(out / "fit_image_error.png", shapes, tri, scalars=errors,
                                  scale=viz.ScalarScale(cmap="magma",
                                                        clim=(0, max(float(np.percentile(e, 99.5)) for e in errors)),
                                                        title="fit from one image: distance to the truth (mm)"),
                                  titles=[it[k, "shading"] for k in faces],
                                  mouth=viz.mouth_loop(model)))
    return paths


def ict_run(args) -> int:
    """The real rig: the ICT face with a held-out expression, its estimated jaw, the volumetric
    flesh, simulated expressions and the held-out fit with both models (Sec. 8.2 on a real rig)."""
    from . import heldout, jaw, quasistatics

    path, src, refusal = _ict_arguments(args)
    if refusal:
        print(f"error: {refusal}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = [str(n) for n in src["expression_names"]]
    progress = _Progress(5)
    progress(f"the ICT rig without {args.target}: the jaw joint estimated from its jaw shapes")
    print("    " + str(jaw.estimate_jaw(src["neutral"], src["deltas"].astype(float), names)).replace("\n", "\n    "))
    progress("the volumetric flesh (forensic soft-tissue depths, solid lips, TetGen) and the muscles")
    t = time.perf_counter()
    options = quasistatics.SimulationOptions(skin_stiffness=args.skin_stiffness, skin_thickness=args.skin_thickness,
                                             skin_bending=args.skin_bending)
    h = heldout.make_heldout(path, names=(args.target,), options=options)
    anat = h.simulation.anatomy
    print(f"    {anat.quality()}; {len(anat.constrained)} on the bones; {time.perf_counter() - t:.0f} s")
    skin = f"a thin plate, D = {args.skin_bending:g} kPa cm^3 (reference.bending)" if args.skin_bending > 0 else \
        "one flesh (the paper)"
    print(f"    the skin: {skin}")
    progress("simulating two expressions of the rig (Eq. 6)")
    paths = [_ict_simulated(h, out)]
    progress(f"fitting the held-out {args.target} at {args.strength:g} with both models (Eq. 12-13)")
    rows, _ = heldout.heldout_fits(path, names=(args.target,), strengths=(args.strength,), setup=h,
                                   options=heldout.HeldoutOptions(muscle_max_iter=args.iterations))
    progress("pictures of the fits")
    paths += _ict_fit_pictures(h, rows, heldout.target(path, args.target, args.strength), args, out)
    print("held-out fits (errors in mm; lip volume against the target's):")
    print(heldout.format_table(rows))
    print("wrote:")
    for p in paths:
        print(f"    {p}")
    return 0


def _ict_arguments(args):
    """``(path, source arrays, refusal)`` of the ICT run: the rig's file, its expressions, and a
    one-line refusal (or None) for a missing file, an unknown target or a bad skin flag, checked
    before the flesh is built (20 s), by the rules the simulation applies."""
    from . import ict as ict_module

    path = Path(args.ict) if args.ict else ICT_DEFAULT
    if not path.is_file():
        return path, None, (f"the ICT face rig is not at {path}; pass --ict PATH (ict_face.npz, or make one from "
                            "ICT-FaceKit's OBJ folder with reference.ict.convert_facekit)")
    src = ict_module.load_source(path)
    names = [str(n) for n in src["expression_names"]]
    if args.target not in names:
        return path, src, f"--target {args.target!r} is not an ICT expression; choose one of {', '.join(names)}"
    try:
        for flag, v in (("--skin-stiffness", args.skin_stiffness), ("--skin-thickness", args.skin_thickness)):
            as_positive(flag, v)
        as_positive("--skin-bending", args.skin_bending, allow_zero=True)
    except InputError as err:
        return path, src, str(err)
    return path, src, None


def _ict_simulated(h, out: Path) -> Path:
    """Two of the rig's expressions simulated (a half smile, the jaw open), drawn with their
    muscles' activations: ``ict_simulated.png``."""
    from . import ict as ict_module
    from . import viz

    anat = h.simulation.anatomy
    skins, fleshes, acts, titles = [], [], [], []
    for label, weights in _bar((("smile (right) 0.5", {"mouthSmile_R": 0.5}), ("jaw open 0.3", {"jawOpen": 0.3})),
                               "simulating", "expression"):
        b, j = ict_module.controls(h.model, **weights)
        t = time.perf_counter()
        res = h.simulation.solve(b, j, raise_on_failure=False, max_iter=60)
        _write(f"    {label:18s} converged {res.converged} in {res.iterations} Newton steps, "
               f"{time.perf_counter() - t:.0f} s, {res.inverted} tets inverted at the answer")
        skins.append(res.X[:anat.n_skin])
        fleshes.append(res.X)
        acts.append(h.simulation.muscles.activations(b, j))
        titles.append(label)
    return viz.render_anatomy(out / "ict_simulated.png", skins, h.model.triangles, viz.MuscleDrawing.of(anat, fleshes),
                              titles=titles, activations=acts, layout=viz.Layout(view="front"))


def _ict_fit_pictures(h, rows, target, args, out: Path) -> list:
    """The held-out fits beside the target with their errors (a close-up of the mouth region they
    are judged on, one scale), the errors alone, and the muscle fit's activations."""
    from . import experiments, viz

    anat, tri = h.simulation.anatomy, h.model.triangles
    label = {"free": "blendshapes, free", "bounded": "blendshapes, 0..1", "muscle": "muscle model, 0..1",
             "muscle_free": "muscle model, free"}
    named = experiments.heldout_titles(rows, label)
    fitted = [r for r in rows if not r.message]
    errors = [10 * np.linalg.norm(r.x - target, axis=1) for r in fitted]
    top = max(np.percentile(e, 99.5) for e in errors)  # the few worst vertices past it: the bar's triangle
    shown = [r.x for r in fitted]
    scale = viz.ScalarScale(cmap="magma", clim=(0, top), title="distance to the target (mm)")
    paths = [viz.render_faces(out / "ict_fit.png", [target] + shown + [None] + shown, tri,
                              scalars=[None] * (len(fitted) + 2) + errors, scale=scale,
                              titles=[f"target: {args.target} {args.strength:g}\n(held out of the rig)"]
                              + [named[r.model] for r in fitted] + [None]
                              + [f"{label[r.model]}: error" for r in fitted],
                              mouth=viz.mouth_loop(h.model),
                              layout=viz.Layout(columns=len(fitted) + 1, frame=h.mouth, margin=0.1))]
    paths.append(viz.render_faces(out / "ict_fit_error.png", shown, tri, scalars=errors, scale=scale,
                                  titles=[named[r.model] for r in fitted], mouth=viz.mouth_loop(h.model),
                                  layout=viz.Layout(frame=h.mouth, margin=0.1)))
    muscle = next(r for r in rows if r.model == "muscle")
    paths.append(viz.render_anatomy(out / "ict_fit_activations.png", [muscle.x], tri,
                                    viz.MuscleDrawing.of(anat, [muscle.flesh]),
                                    titles=[named["muscle"].replace("\n", ": activations\n", 1)],
                                    activations=[muscle.activations], layout=viz.Layout(view="front")))
    return paths


def demo(args) -> int:
    _check_demo(args)
    if args.model == "ict" or args.model.startswith("ict:"):
        args.ict = args.model[4:] or args.ict
        return ict_run(args)
    out = Path(args.out)
    ict = None if args.no_ict else Path(args.ict) if args.ict else ICT_DEFAULT
    use_ict = ict is not None and ict.exists() and not args.model.startswith("ict")
    experiments = args.experiments != "none"
    # load, 4 surface steps, render, 3 per anatomy, simulation, 2 experiments
    progress = _Progress(10 + (3 if use_ict else 0) + (2 if experiments else 0))
    progress(f"loading model {args.model!r}")
    model = _load(args.model)
    rig = Rig.from_model(model)
    print(f"    {model}")
    print(f"    blendshapes: {', '.join(rig.names)}")
    paths = surface_pictures(model, out, progress)
    paths += render_pictures(model, out, progress)
    paths += anatomy_pictures(model, out, "face", progress)
    if model.has_volume:
        paths += simulation_pictures(model, out, progress)
    else:
        progress("(no stored anatomy: the simulation is shown for models with a volumetric part)")
    if use_ict:
        paths += anatomy_pictures(from_ict(ict), out, "ict", progress, real_rig=True)
    elif ict is not None and not ict.exists():
        print(f"    (the ICT face rig is not at {ict}; pass --ict PATH for its muscle pictures)")
    summary = []
    if experiments:
        more, summary = experiment_pictures(args.experiments, out, progress)
        paths += more
    print("wrote:")
    for p in paths:
        print(f"    {p}")
    if summary:
        print("summary of the experiments (lengths in mm, images in [0, 1]):")
        for line in summary:
            print(f"    {line}")
    return 0


def info(args) -> int:
    model = _load(args.model)
    print(model)
    if "description" in model.arrays:
        print(f"  description: {model.description}")
    print(f"  units: {model.units}; jaw pivot {np.round(model.jaw_pivot, 3).tolist()}")
    lo, hi = model.neutral.min(axis=0), model.neutral.max(axis=0)
    print(f"  bounding box: {np.round(lo, 2).tolist()} .. {np.round(hi, 2).tolist()}")
    print(f"  blendshapes ({len(model.blendshape_names)}): {', '.join(map(str, model.blendshape_names))}")
    print(f"  landmarks ({len(model.landmarks)}): {', '.join(list(model.landmarks)[:12])}, ...")
    print("  curves: " + ", ".join(f"{k} ({len(v)})" for k, v in model.curves.items()))
    if model.groups:
        print("  groups: " + ", ".join(f"{k} ({len(v)})" for k, v in model.groups.items()))
    return 0


def build(args) -> int:
    from data_small import make_face

    if args.out and not args.columns:
        raise InputError("build: --out needs --columns (without it, build regenerates the shipped tiny and "
                         "small models in data_small/, and only with --in-place)")
    if not args.columns and not args.in_place:
        raise InputError(f"build: without --columns this rewrites the shipped models in {make_face.HERE}; "
                         "pass --in-place to do that, or --columns N --out FILE for a model of your own")
    if args.columns is not None:
        cli.check("--columns", args.columns, cli.grid_columns)
    argv = ["--columns", str(args.columns)] if args.columns else []
    if args.columns:
        out = Path(args.out) if args.out else Path(f"face_{args.columns}.npz")
        cli.check("--out", out.parent if str(out.parent) else Path("."), cli.writable_folder)
        argv += ["--out", str(out)]
    make_face.main(argv)
    return 0


def _check_demo(args) -> None:
    """Everything ``demo`` can check before it starts working."""
    cli.check("--out", args.out, cli.writable_folder)  # made, and a file written there, before any work
    if args.experiments not in ("none", "tiny", "small") and not Path(args.experiments).is_file():
        raise InputError(f"--experiments: expected tiny, small, none or a model file, got {args.experiments!r}")
    if args.ict and not Path(args.ict).is_file():
        raise InputError(f"--ict: no file at {args.ict}")
    if args.model.startswith("ict:") and not Path(args.model[4:]).is_file():
        raise InputError(f"--model: no ICT rig file at {args.model[4:]}")
    if args.model not in DEFAULT_MODELS and not args.model.startswith("ict") and not Path(args.model).is_file():
        raise InputError(f"--model: expected {', '.join(DEFAULT_MODELS)}, ict[:PATH] or a model file, "
                         f"got {args.model!r}")
    if not 0.0 < args.strength <= 2.0:
        raise InputError(f"--strength: expected a weight in (0, 2], got {args.strength}")
    if args.iterations < 1:
        raise InputError(f"--iterations: expected a positive count, got {args.iterations}")


def oracle_command(args) -> int:
    from . import oracle

    if args.action == "dump":
        folder = oracle.dump(args.dir)
        print(f"wrote {len(oracle.cases())} cases and manifest.json to {folder}")
        return 0
    timeout = oracle.TIMEOUT if args.timeout is None else as_positive("--timeout", args.timeout)
    rows = oracle.check(args.backend, args.cases, dtype=args.dtype, golden=args.golden, timeout=timeout)
    print(oracle.format_rows(rows))
    code, why = oracle.verdict(rows)
    if code:
        print(f"oracle check: {why}", file=sys.stderr)
    return code


def main(argv=None) -> int:
    parser = cli.ArgumentParser(prog="python -m reference", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="load the default model, write pictures and meshes")
    p.add_argument("--model", default="small", help="tiny, small, ict[:path] or a model file (default small)")
    p.add_argument("--out", default="out", help="output folder (default out/)")
    p.add_argument("--ict", help="the ICT face rig (default ../shared/ict_face/ict_face.npz, if present)")
    p.add_argument("--no-ict", action="store_true", help="skip the ICT pictures")
    p.add_argument("--experiments", default="tiny",
                   help="model for the fitting experiments: tiny (default, about a minute), small (slower), "
                        "a model file, or none")
    p.add_argument("--target", default="mouthStretch_R", help="with --model ict: the expression held out and fitted")
    p.add_argument("--strength", type=float, default=0.5, help="with --model ict: its weight (default 0.5)")
    p.add_argument("--iterations", type=int, default=8, help="with --model ict: dogleg iterations of the muscle fit")
    p.add_argument("--skin-stiffness", type=float, default=1.0,
                   help="with --model ict: a skin layer this many times stiffer than the flesh (default 1: none)")
    p.add_argument("--skin-thickness", type=float, default=0.2,
                   help="with --model ict: the skin layer's thickness (cm)")
    p.add_argument("--skin-bending", type=float, default=1.0,
                   help="with --model ict: the skin's bending stiffness as a thin plate (kPa cm^3; default 1, "
                        "reference.heldout.SKIN_BENDING; 0: the paper's one flesh)")
    p.set_defaults(func=demo)
    p = sub.add_parser("info", help="validate a model file and print what it holds")
    p.add_argument("model", help="tiny, small, ict[:path] or a model file")
    p.set_defaults(func=info)
    p = sub.add_parser("build", help="regenerate the stylised face")
    p.add_argument("--columns", type=int, help="odd number of grid columns (default: tiny and small)")
    p.add_argument("--out", type=Path, help="output file (with --columns; default face_N.npz here)")
    p.add_argument("--in-place", action="store_true",
                   help="without --columns: rewrite the shipped tiny and small models in data_small/")
    p.set_defaults(func=build)
    p = sub.add_parser("oracle", help="golden cases for a backend: dump them, or check a backend against them")
    osub = p.add_subparsers(dest="action", required=True)
    q = osub.add_parser("dump", help="write every case and the reference's output (npz) and manifest.json")
    q.add_argument("dir", help="output folder")
    q = osub.add_parser("check", help="run a backend on every case it implements and compare")
    q.add_argument("--backend", required=True, help="module name or path to a .py file")
    q.add_argument("--cases", help="glob over case or function names, several separated by commas (default all)")
    q.add_argument("--dtype", default="float64", choices=("float64", "float32"),
                   help="precision of the inputs handed to the backend and of the tolerance rule")
    q.add_argument("--golden", help="a folder written by 'oracle dump': take the cases and answers from its files")
    q.add_argument("--timeout", type=float, default=None,
                   help="seconds the backend has for each case, in its own process (default "
                        "reference.oracle.TIMEOUT)")
    p.set_defaults(func=oracle_command)
    from . import capture, capture_viz, performance

    p = sub.add_parser("performance", help="make a sequence to capture from a rig: plates, curves, truth")
    performance.add_arguments(p)
    p.set_defaults(func=performance.command)
    p = sub.add_parser("capture", help="capture a sequence frame by frame (Eq. 14, then Eq. 15-16 per frame)")
    capture.add_arguments(p)
    p.set_defaults(func=capture.command)
    p = sub.add_parser("capture-report", help="a capture's pictures, video, meshes per frame and tables (one "
                       "or two face models)")
    capture_viz.add_arguments(p)
    p.set_defaults(func=capture_viz.command)
    args = parser.parse_args(argv)
    log_progress()  # the steps (numbered here) and the library's progress lines, on stdout
    return cli.call(args.func, args)  # a refusal, a file system error, a missing extra: one line, status 2


if __name__ == "__main__":
    sys.exit(main())
