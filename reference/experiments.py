"""The paper's comparisons of the two face models, reproduced on our data (Sec. 8, Fig. 5-6, 9).

Targets must be something neither model generates exactly, or the comparison says nothing.
:func:`make_target` simulates an expression with the muscle model *plus extra activation* of
chosen muscles (``extra_activation`` of ``MuscleSimulation.solve``: activations the rig's curves do not
produce), adds a little noise to the skin and moves the head rigidly.

* :func:`pucker_experiment` (Fig. 5-6): fit the blendshape rig and the muscle model to a pucker
  target in 3D (Eq. 12-13) and compare the error to the target, the change of the lips' volume
  against the neutral, and how many blendshape weights and muscle activations are non-zero.
* :func:`image_experiment` (Fig. 9): light and albedo from an image of the neutral face
  (Eq. 14), then rotoscoped curves (Eq. 15), then shading (Eq. 16), on a rendered target, for
  both models.

Lip volume.  The muscle model has a volume; the blendshape rig only a surface.  So that the
numbers compare, one rule measures all three (target, blendshape fit, muscle fit): the volume of
the orbicularis oris tets when the skin is the surface in question, the bones follow the jaw,
and the flesh between is the harmonic extension (``MuscleSimulation.harmonic_fill``, the rule the
simulation's own warm start uses).  On the tiny face the simulated flesh itself gives -6.3%
(target) and -5.4% (muscle fit) where this rule gives -5.8% and -4.6%.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from . import builder, face, fitting, quasistatics, render
from .rig import Rig

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["Setup", "make_setup", "make_target", "lip_volume", "pucker_experiment", "image_experiment",
           "pucker_titles", "image_titles", "heldout_titles", "ACTIVE"]

ACTIVE = 0.02
"""A weight or an activation counts as non-zero above this."""


@dataclass
class Setup:
    """One model's two faces and what the experiments need of it."""

    model: object
    simulation: object
    blendshape: face.BlendshapeFace
    muscle: face.MuscleFace

    @property
    def rig(self) -> Rig:
        return self.simulation.rig

    @property
    def anatomy(self):
        return self.simulation.anatomy


def make_setup(model, anatomy=None) -> Setup:
    """Both faces of a model: its stored anatomy, the one given, or (for a surface-only model)
    one built by :func:`reference.builder.build`."""
    if anatomy is None and not model.has_volume:
        anatomy = builder.build(model)
    sim = quasistatics.MuscleSimulation.from_model(model, anatomy)
    return Setup(model, sim, face.BlendshapeFace(sim.rig), face.MuscleFace(sim, max_iter=100))


@dataclass
class Target:
    """A target expression: posed skin ``x (V, 3)``, the flesh ``X`` (unposed), the controls and
    extra activations it was made with, and the rigid motion."""

    x: np.ndarray
    X: np.ndarray
    w: np.ndarray
    extra: np.ndarray
    theta: np.ndarray
    t: np.ndarray


def make_target(setup: Setup, weights: dict, extra: dict, noise: float = 0.01, theta=(0.04, -0.06, 0.02),
                t=(0.2, -0.1, 0.3), seed: int = 0) -> Target:
    """Simulate ``weights`` (blendshape name -> value) with ``extra`` activation (muscle name ->
    value) added, add Gaussian noise of ``noise`` cm to the skin, move the head by ``(theta, t)``."""
    sim = setup.simulation
    w = np.zeros(setup.blendshape.n_controls)
    for name, value in weights.items():
        w[setup.blendshape.names.index(name)] = value
    e = np.zeros(sim.muscles.n_muscles)
    for name, value in extra.items():
        e[sim.muscles.index(name)] = value
    b, j = setup.blendshape.split(w)
    X = sim.solve(b, j, max_iter=100, extra_activation=e).require_converged().X
    rng = np.random.default_rng(seed)
    skin = X[:setup.anatomy.n_skin] + noise * rng.standard_normal((setup.anatomy.n_skin, 3))
    theta, t = np.asarray(theta, float), np.asarray(t, float)
    return Target(face.rigid_transform(skin, theta, t), X, w, e, theta, t)


def lip_volume(setup: Setup, X) -> float:
    """Volume (cm^3) of the orbicularis oris tets in the flesh state ``X (N, 3)``."""
    return setup.anatomy.muscle_volume(X, "orbicularis_oris")


@dataclass
class PuckerResult:
    target: Target
    fits: dict  # "blendshape" / "muscle" -> fitting.Fit
    table: dict  # name -> {"rms_error", "lip_volume_change", "nonzero", "of"}
    activations: np.ndarray  # of the muscle fit
    muscle_flesh: np.ndarray
    lines: list = field(default_factory=list)


def _say(line, lines):
    """A line of the experiment's report: logged, and kept for the summary."""
    lines.append(line)
    log.info(line)


def pucker_experiment(setup: Setup, lam: float = 1e-6,
                      max_iter: int = 40) -> PuckerResult:
    """Fit both models to a pucker target in 3D and compare them (Fig. 5-6)."""
    lines = []
    target = make_target(setup, {"AU18": 0.8, "AU22": 0.3},
                         {"orbicularis_oris_upper": 0.3, "orbicularis_oris_lower": 0.3, "mentalis": 0.2})
    neutral_volume = lip_volume(setup, setup.anatomy.X)
    fits = {}
    for name, f in (("blendshape", setup.blendshape), ("muscle", setup.muscle)):
        _say(f"fitting the {name} model to the pucker target (Eq. 12-13)", lines)
        fits[name] = fitting.fit_geometry(f, target.x, lam=lam, max_iter=max_iter)
    bf, mf = fits["blendshape"], fits["muscle"]
    K = setup.rig.n_shapes
    fill = setup.simulation.harmonic_fill
    flesh_t = fill(target.X[:setup.anatomy.n_skin], target.w[K:])
    flesh_b = fill(setup.blendshape.evaluate(bf.pose.w), bf.pose.w[K:])
    flesh_m = setup.muscle.state(mf.pose.w)
    a = setup.muscle.activations(mf.pose.w)
    table = {
        "target": {"rms_error": 0.0, "lip_volume_change": lip_volume(setup, flesh_t) / neutral_volume - 1,
                   "nonzero": int(np.sum(target.w[:K] > ACTIVE)), "of": K},
        "blendshape": {"rms_error": bf.report["rms_error"],
                       "lip_volume_change": lip_volume(setup, flesh_b) / neutral_volume - 1,
                       "nonzero": int(np.sum(np.abs(bf.pose.w[:K]) > ACTIVE)), "of": K},
        "muscle": {"rms_error": mf.report["rms_error"],
                   "lip_volume_change": lip_volume(setup, fill(flesh_m[:setup.anatomy.n_skin], mf.pose.w[K:]))
                   / neutral_volume - 1,
                   "nonzero": int(np.sum(a > ACTIVE)), "of": len(a)},
    }
    _say(f"{'pucker':12s} {'RMS error':>10s} {'lip volume':>11s} {'non-zero':>14s}", lines)
    for name, row in table.items():
        what = "weights" if name != "muscle" else "activations"
        _say(f"{name:12s} {row['rms_error'] * 10:8.3f}mm {100 * row['lip_volume_change']:+10.1f}% "
                       f"{row['nonzero']:3d}/{row['of']:<3d}{what}", lines)
    return PuckerResult(target, fits, table, a, flesh_m, lines)


@dataclass
class ImageResult:
    target: Target
    target_image: np.ndarray
    drawn: dict
    light: dict
    fits: dict  # (model, stage) -> fitting.Fit
    table: dict
    renderer: render.Renderer
    lines: list = field(default_factory=list)


def _draw(camera, x, curves, noise_px, rng, density: int = 3) -> dict:
    """'Rotoscoped' curves: the projected target curves resampled ``density`` times more finely,
    with Gaussian noise of ``noise_px`` pixels."""
    drawn = {}
    for name, uv in fitting.project_curves(camera, x, curves).items():
        s = np.linspace(0, len(uv) - 1, density * (len(uv) - 1) + 1)
        k = np.minimum(np.floor(s).astype(int), len(uv) - 2)
        f = (s - k)[:, None]
        drawn[name] = (1 - f) * uv[k] + f * uv[k + 1] + noise_px * rng.standard_normal((len(s), 2))
    return drawn


def image_experiment(setup: Setup, size=(160, 120),
                     max_iter: int = 15) -> ImageResult:
    """Light/albedo on a neutral render, then curves, then shading, for both models (Fig. 9)."""
    lines = []
    model = setup.model
    width, height = size
    camera = render.Camera.facing(model.neutral, width, height)
    renderer = render.Renderer(camera, model.triangles, len(model.neutral), background=(0.1, 0.1, 0.12))
    true_light = render.default_light()
    rng = np.random.default_rng(1)
    # step 1: light and albedo from the neutral face (its shape known), starting from a grey albedo
    _say("light and albedo from a neutral image (Eq. 14)", lines)
    neutral_image = renderer.render(model.neutral, model.albedo, true_light).image
    flat = np.zeros((9, 3))
    flat[0] = 0.8 / render.SH_CONSTANTS[0]
    grey = np.full((len(model.neutral), 3), 0.6)
    light = fitting.fit_light_albedo(renderer, model.neutral, neutral_image, grey, flat)
    _say(f"    image RMS {light['rms']:.4f} on the neutral render", lines)
    # the target: a smile with extra activation and a head motion, rendered with the true light
    target = make_target(setup, {"AU12_L": 0.7, "AU12_R": 0.5, "AU26": 0.3},
                         {"zygomaticus_major_L": 0.2, "risorius_R": 0.2}, noise=0.0)
    target_image = renderer.render(target.x, model.albedo, true_light).image
    drawn = _draw(camera, target.x, model.curves, 0.3, rng)
    fits, table = {}, {}
    target_covered = renderer.render(target.x, model.albedo, true_light).covered
    target_shape = target.X[:setup.anatomy.n_skin]
    for name, f in (("blendshape", setup.blendshape), ("muscle", setup.muscle)):
        _say(f"{name} model: rotoscoped curves (Eq. 15)", lines)
        curves = fitting.fit_curves(f, camera, fitting.DrawnCurves(model.curves, drawn), max_iter=max_iter)
        _say(f"{name} model: shape from shading (Eq. 16)", lines)
        shading = fitting.fit_shading(f, renderer, target_image, light["albedo"], light["gamma"], curves.pose,
                                      fitting.DrawnCurves(model.curves, drawn), max_iter=max_iter)
        fits[name, "curves"], fits[name, "shading"] = curves, shading
        for stage, fit in (("curves", curves), ("shading", shading)):
            shot = renderer.render(fit.x, light["albedo"], light["gamma"])
            both = shot.covered | target_covered
            # the expression without the head pose: one image cannot pin the depth down, so the
            # posed 3D error mostly measures a depth slide
            shape = f.evaluate(fit.pose.w)
            used = np.abs(fit.pose.w[:setup.rig.n_shapes]) if name == "blendshape" else f.activations(fit.pose.w)
            table[name, stage] = {
                "nonzero": int(np.sum(used > ACTIVE)), "of": len(used),
                "image_rms": float(np.sqrt(np.mean((shot.image - target_image)[both] ** 2))),
                "shape_rms": float(np.sqrt(np.mean(np.sum((shape - target_shape) ** 2, axis=1)))),
                "posed_rms": float(np.sqrt(np.mean(np.sum((fit.x - target.x) ** 2, axis=1)))),
                "curve_rms_px": float(np.sqrt(2 * np.mean(
                    fitting.curve_residuals(camera, fit.x, model.curves, drawn) ** 2))),
            }
    _say(f"{'image fit':22s} {'image RMS':>10s} {'shape RMS':>10s} {'posed RMS':>10s} {'curves':>8s}", lines)
    for (name, stage), row in table.items():
        _say(f"{name + ', ' + stage:22s} {row['image_rms']:10.4f} {row['shape_rms'] * 10:8.3f}mm "
                       f"{row['posed_rms'] * 10:8.3f}mm {row['curve_rms_px']:6.2f}px", lines)
    return ImageResult(target, target_image, drawn, light, fits, table, renderer, lines)


def _what(name: str) -> str:
    """What a model's controls are called in a title."""
    return "activations" if name.startswith("muscle") else "weights"


def pucker_titles(result: PuckerResult) -> dict:
    """The pucker comparison's tile titles with their numbers (:func:`reference.viz.fit_title`):
    ``"target"``, ``"blendshape"``, ``"muscle"`` (the fit, its RMS error to the target and the
    controls it uses) and ``"blendshape error"``, ``"muscle error"`` (RMS and largest distance)."""
    from .viz import fit_title

    t = result.table
    titles = {"target": fit_title("pucker target", used=t["target"]["nonzero"], of=t["target"]["of"],
                                  what="weights", more="and extra lip activation")}
    for name in ("blendshape", "muscle"):
        row = t[name]
        titles[name] = fit_title(f"{name} fit", 10 * row["rms_error"], row["nonzero"], row["of"], _what(name))
        fit = result.fits[name]
        titles[f"{name} error"] = f"{name} fit: distance to the target\nRMS {10 * row['rms_error']:.2f} mm, " \
                                  f"max {10 * fit.report['max_error']:.2f} mm"
    return titles


def image_titles(result: ImageResult) -> dict:
    """The image comparison's tile titles with their numbers, by ``(model, stage)`` (stage
    ``"curves"`` or ``"shading"``): the image RMS against the target (pixel values in [0, 1]),
    the shape's RMS distance to the truth (mm, the head pose left out) and the controls used."""
    from .viz import fit_title

    equation = {"curves": "curves (Eq. 15)", "shading": "shading (Eq. 16)"}
    return {(name, stage): fit_title(f"{name}: {equation[stage]}", 10 * row["shape_rms"], row["nonzero"], row["of"],
                                     _what(name), more=f"image RMS {row['image_rms']:.3f}")
            for (name, stage), row in result.table.items()}


def heldout_titles(rows, labels: dict) -> dict:
    """Tile titles with their numbers for held-out fits (:func:`reference.heldout.heldout_fits`'s
    rows), by model: ``labels[row.model]``, the RMS error over the face and the mouth's (mm), and
    the controls used; a fit that could not start says so."""
    from .viz import fit_title

    titles = {}
    for r in rows:
        if r.message:
            titles[r.model] = f"{labels.get(r.model, r.model)}\ncould not start"
            continue
        titles[r.model] = fit_title(labels.get(r.model, r.model), 10 * r.rms, r.used, r.of, _what(r.model),
                                    more=f"mouth RMS {10 * r.mouth_rms:.2f} mm, max {10 * r.mouth_max:.2f} mm")
    return titles
