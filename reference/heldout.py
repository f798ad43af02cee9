"""Held-out validation on a real rig: fit expressions that the rig was not built from (Sec. 8.2).

The paper's claim is that the simulated face fits real expressions at least as well as the
blendshape rig that drives it, with few, meaningful activations.  To test that without fitting
the rig's own shapes back, :func:`heldout_fits` builds the ICT rig *without* some expressions
(:func:`reference.ict.from_ict` with ``hold_out``) and fits each held-out shape, at the
strengths given, as a 3D target in correspondence (Eq. 12-13, no rigid motion: the targets share
the rig's frame; a shape sculpted on another's pose, ICT's mouthClose on jawOpen, is fitted with
that pose, :data:`POSED_ON`) with these models:

* ``free``: the blendshape rig, weights unbounded (dogleg);
* ``bounded``: the blendshape rig, weights in [0, 1] (what an animator accepts) and the jaw within
  the range its own jaw shapes span (:func:`reference.ict.jaw_range`; the bounded dogleg of
  :func:`reference.optimize.dogleg`);
* ``muscle``: the simulated face driven by the same bounded controls (the bounded dogleg from the
  bounded rig fit's controls, the simulation warm-started from the last state), so that its
  controls are as plausible as the bounded rig's and the comparison is of the two models, not of
  how far their weights may go;
* ``muscle_free``: the simulated face with unbounded controls, from the free rig fit's controls.

Each :class:`Row` reports the RMS and largest error over the face and in the mouth region (the
skin within ``mouth_radius`` of the lips), the controls used (``|w| > 0.02``) and those outside
[0, 1], the lips' volume change against the target's (one rule for all: the orbicularis oris
tets of the flesh behind each surface, extended harmonically or at the passive flesh's
equilibrium: ``lip_fill``), how creased the fitted skin is in the mouth
region (:func:`crease`), failed model evaluations, iterations and time.

The simulated face of this real-rig path has its skin as a thin plate
(:mod:`reference.bending`, ``skin_bending = SKIN_BENDING``), a departure from the paper's one
flesh: without it the fitted skin creases at the scale of the tets (twice the bounded rig's
crease on the full smile); with it the crease is the rig's and the error lower or the same on every
target measured (``docs/real_rig.md``).  ``make_heldout(..., options=SimulationOptions(skin_bending=0))``
is the paper's model.
"""

from __future__ import annotations

import logging
import numbers
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from . import builder, face, fitting, ict, quasistatics, volumetric
from .errors import FaceEvaluationError, InputError, UnknownNameError, as_positive
from .geometry import graph_laplacian
from .rig import Rig

log = logging.getLogger(__name__)  # progress lines (reference.log_progress() shows them)

__all__ = ["MOUTH_HELD_OUT", "POSED_ON", "SKIN_BENDING", "Row", "target_expression", "target", "target_jaw",
           "mouth_region", "lip_volume", "crease", "HeldOut", "make_heldout", "bounds", "HeldoutOptions",
           "heldout_fits", "format_table"]

# kPa cm^3, the skin plate's D: a sheet 2 mm thick of Young's modulus about 1.2 MPa.  On the full
# smile (the training target) the crease falls fastest up to D = 1 and the error keeps falling
# slowly to D = 10; on the twelve held-out targets D = 10 fitted 0.01-0.09 mm better on ten but
# failed one evaluation and squeezed the lips of one target, and D = 1 failed none
SKIN_BENDING = 1.0
MOUTH_HELD_OUT = ("mouthRollLower", "mouthShrugUpper", "mouthSmile_L", "mouthStretch_R", "mouthClose", "mouthLeft")
ACTIVE = 0.02
# ARKit-style shapes sculpted on another shape's pose: the held-out target is the two together.
# ICT's mouthClose, like ARKit's, closes the lips of an open jaw ("a closing of the lips without
# relation to the position of the jaw ... some values of the mouthClose coefficient can produce
# unrealistic facial expressions unless other coefficients are also set", Apple's ARKit
# documentation, ARFaceAnchor.BlendShapeLocation.mouthClose); alone, its lower lip passes up
# through the upper one (docs/real_rig.md, "The choices on this path").
POSED_ON = {"mouthClose": "jawOpen"}


def target_expression(name: str) -> str:
    """The ICT expression fitted for the held-out shape ``name``: ``name`` itself, or ``name`` with
    the shape it is sculpted on (:data:`POSED_ON`; ``"mouthClose"`` -> ``"mouthClose+jawOpen"``)."""
    return f"{name}+{POSED_ON[name]}" if name in POSED_ON else name


def target(ict_path, name: str, strength: float = 1.0) -> np.ndarray:
    """The held-out target of shape ``name`` at ``strength``: the ICT surface of
    :func:`target_expression` (every part at ``strength``), shape (V, 3)."""
    strength = ict.finite_number(f"the strength of target {name!r}", strength)
    return ict.expression(ict_path, target_expression(name), strength)


def target_jaw(model, name: str, strength: float = 1.0) -> np.ndarray:
    """The jaw pose (6,) of the held-out target of ``name`` at ``strength``: the rig's pose of each
    of its parts that is a jaw shape of ``model`` (:func:`reference.ict.controls`), zero if none.

    Every part must be a blendshape of ``model`` or one of the expressions it was built without
    (its ``held_out_names``): a name that is neither is refused, not given the rest pose."""
    strength = ict.finite_number(f"the strength of target {name!r}", strength)
    names = [str(n) for n in model.blendshape_names]
    held = [str(n) for n in model.arrays.get("held_out_names", ())]
    parts = target_expression(name).split("+")
    unknown = [p for p in parts if p not in names and p not in held]
    if unknown:
        raise UnknownNameError(f"target_jaw: the rig has no expression {', '.join(map(repr, unknown))} (in "
                               f"{name!r}) and holds out none by that name; it has "
                               f"{ict.some_names(names + held, unknown[0])}")
    parts = [p for p in parts if p in names]
    return ict.controls(model, **{p: strength for p in parts})[1]


def mouth_region(model, radius: float = 2.0) -> np.ndarray:
    """Skin vertices within ``radius`` cm of the lips (the ``lip_upper`` / ``lip_lower`` groups).

    ``radius`` must be a finite number > 0, and the region is never empty (an RMS over no
    vertex is NaN)."""
    radius = as_positive("mouth_region: radius", radius)
    missing = [g for g in ("lip_upper", "lip_lower") if g not in model.groups]
    if missing:
        raise InputError(f"mouth_region: the model has no vertex group(s) {missing}")
    lips = np.concatenate([model.groups["lip_upper"], model.groups["lip_lower"]])
    if lips.size == 0:
        raise InputError("mouth_region: the model's lip_upper and lip_lower groups are empty: no mouth region")
    d, _ = cKDTree(model.neutral[lips]).query(model.neutral, k=1)
    return np.flatnonzero(d <= radius)


def lip_volume(sim, X) -> float:
    """Volume (cm^3) of the orbicularis oris tets in the flesh state ``X (N, 3)``."""
    return sim.anatomy.muscle_volume(X, "orbicularis_oris")


def crease(x, target, triangles, vertices=None) -> float:
    """How creased a fitted surface is against its target: the RMS over ``vertices`` (all when
    ``None``) of ``|e_v - mean_{u ~ v} e_u|``, the error ``e = x - target`` at a vertex less its
    mean over the vertex's mesh neighbours (cm).

    An error that varies smoothly over the surface (a blendshape fit's: a sum of smooth shapes)
    has almost none of it (a rigid shift has none); a crease or a wave at the scale of the mesh's
    edges, which the target does not have, shows as its depth.  It measures what "no crumpled
    lips" asks for without a picture (which :func:`reference.viz` still draws)."""
    x, target = np.asarray(x, dtype=float), np.asarray(target, dtype=float)
    if x.shape != target.shape:
        raise InputError(f"crease: x {x.shape} and target {target.shape} differ in shape")
    L = graph_laplacian(triangles, len(x))
    degree = L.diagonal()
    d = (L @ (x - target)) / np.maximum(degree, 1)[:, None]  # each vertex's error less its neighbours' mean
    d[degree == 0] = 0.0  # a vertex in no triangle has no neighbours to differ from
    d = np.linalg.norm(d, axis=1)
    if vertices is not None:
        d = d[vertices]
    return float(np.sqrt(np.mean(d ** 2)))


@dataclass(kw_only=True)
class Row:
    target: str
    strength: float
    model: str
    rms: float  # cm, over the face
    max: float
    mouth_rms: float
    mouth_max: float
    used: int  # controls with |w| > ACTIVE (activations for the muscle model)
    of: int
    outside: int  # weights outside [0, 1]
    lip_volume_change: float
    target_lip_volume_change: float
    failed: int  # model evaluations that failed
    iterations: int
    seconds: float
    mouth_crease: float = float("nan")  # cm, :func:`crease` over the mouth region
    x: np.ndarray = field(default=None, repr=False)  # the fitted surface (V, 3)
    w: np.ndarray = field(default=None, repr=False)  # the fitted controls
    activations: np.ndarray = field(default=None, repr=False)  # of the muscle fit
    flesh: np.ndarray = field(default=None, repr=False)  # of the muscle fit (N, 3)
    message: str = ""  # why a fit could not start (its row then holds no errors)


@dataclass
class HeldOut:
    """The rig without the held-out shapes, its two faces, and what the fits need."""

    model: object
    rig: Rig
    simulation: quasistatics.MuscleSimulation
    blendshape: face.BlendshapeFace
    muscle: face.MuscleFace
    mouth: np.ndarray


def make_heldout(ict_path, names=MOUTH_HELD_OUT, flesh: str = "volumetric",
                 hung_floor: bool = True, floor_muscles: bool = True, options=None) -> HeldOut:
    """The ICT rig built without ``names``, with its anatomy (``"volumetric"``, or ``"prisms"``, the
    stylised faces' builder, which needs no TetGen; the volumetric flesh's floor of the mouth
    carried by both bones unless ``hung_floor`` is False: :func:`reference.volumetric.build_volumetric`;
    with ``floor_muscles`` the two muscles of the floor of the mouth,
    :data:`reference.builder.FLOOR_OF_MOUTH`, join the default 17: ``docs/real_rig.md``, "The
    volumetric flesh"; the two switches stay as the comparisons that chose them on the rig's own
    shapes, ``bench_heldout.py --free-floor --no-floor-muscles``), the lips' and teeth's barrier
    (:func:`reference.quasistatics.default_contacts`); ``options`` are the simulation's
    (:class:`reference.quasistatics.SimulationOptions`), by default those with the skin's plate
    of bending stiffness :data:`SKIN_BENDING` (``skin_bending=0``: the paper's one flesh)."""
    options = quasistatics.SimulationOptions(skin_bending=SKIN_BENDING) if options is None else options
    model = ict.from_ict(ict_path, hold_out=names)
    muscles = builder.WITH_FLOOR_OF_MOUTH if floor_muscles else None
    if flesh == "volumetric":
        a = volumetric.build_volumetric(model, options=volumetric.VolumetricOptions(hung_floor=hung_floor),
                                        muscles=muscles)
    elif flesh == "prisms":
        a = builder.build(model, muscles=muscles)
    else:
        raise InputError(f"flesh must be 'volumetric' or 'prisms', got {flesh!r}")
    sim = quasistatics.MuscleSimulation.from_model(model, a, options)
    rig = sim.rig
    return HeldOut(model, rig, sim, face.BlendshapeFace(rig), face.MuscleFace(sim, max_iter=60), mouth_region(model))


def bounds(h: HeldOut) -> tuple[np.ndarray, np.ndarray]:
    """The box of the bounded fits, ``(lower, upper)`` over the rig's controls (its K weights, then
    the jaw's 6): weights in [0, 1], the jaw within the range of the rig's jaw shapes
    (:func:`reference.ict.jaw_range`)."""
    lo, hi = ict.jaw_range(h.model)
    K = h.rig.n_shapes
    return np.concatenate([np.zeros(K), lo]), np.concatenate([np.ones(K), hi])


@dataclass(frozen=True, kw_only=True)
class HeldoutOptions:
    """How :func:`heldout_fits` fits: the iteration limits, the muscle fits' start and trust
    radius, and the fill of the flesh whose lips' volume is reported, checked once when made.

    Attributes
    ----------
    max_iter : int
        Dogleg iterations of each rig fit (``free``, ``bounded``), ``>= 1``.
    muscle_max_iter : int
        Dogleg iterations of each muscle fit (``muscle``, ``muscle_free``), ``>= 1``.
    muscle_start : {"rig", "zero"}
        Each muscle fit starts from the controls of the rig fit held to the same bounds
        (``"rig"``: ``muscle`` from ``bounded``, ``muscle_free`` from ``free``, when that rig
        model is fitted first; the two faces share the controls) or from zero (``"zero"``), with
        the trust radius ``muscle_radius`` (from zero the dogleg's first box step put most mouth
        weights near 1 at once, a whole expression for the simulation's first trial point; from
        the rig's answer each trial point is a small change of the controls).  ``"zero"`` stays as
        the start of a muscle fit with no rig fit before it, and as the comparison behind the default.
    muscle_radius : float
        The muscle fits' initial trust radius (in the controls), a finite number > 0.
    lip_fill : {"harmonic", "elastic"}
        How each surface gets the flesh whose lips' volume is reported, the same for the target
        and every fit: ``"harmonic"`` (the displacement extended harmonically,
        :meth:`~reference.quasistatics.MuscleSimulation.harmonic_fill`) or ``"elastic"`` (the
        passive flesh's equilibrium behind the surface,
        :meth:`~reference.quasistatics.MuscleSimulation.elastic_fill`; a solve per surface).
        ``"elastic"`` stays as the check of the harmonic one (``bench_heldout.py --lip-fill
        elastic``): on the held-out targets the two fills' lip volumes differ by at most ten
        points, the skin and the bones decide them.
    """

    max_iter: int = 30
    muscle_max_iter: int = 15
    muscle_start: str = "rig"
    muscle_radius: float = 0.1
    lip_fill: str = "harmonic"

    def __post_init__(self):
        for name in ("max_iter", "muscle_max_iter"):
            n = getattr(self, name)
            if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1:
                raise InputError(f"HeldoutOptions.{name}: expected an integer >= 1, got {n!r}")
        if self.muscle_start not in ("rig", "zero"):
            raise InputError(f"HeldoutOptions.muscle_start: expected 'rig' or 'zero', got {self.muscle_start!r}")
        as_positive("HeldoutOptions.muscle_radius", self.muscle_radius)
        if self.lip_fill not in ("harmonic", "elastic"):
            raise InputError(f"HeldoutOptions.lip_fill: expected 'harmonic' or 'elastic', got {self.lip_fill!r}")


def heldout_fits(ict_path, names=MOUTH_HELD_OUT, strengths=(1.0, 0.5), models=("free", "bounded", "muscle"),
                 setup: HeldOut | None = None, options: HeldoutOptions | None = None) -> tuple[list[Row], HeldOut]:
    """Fit every held-out shape at every strength with every model (module docstring).

    Parameters
    ----------
    ict_path : the ICT rig's file
    names : sequence of str
        The held-out expressions to fit (not one string).
    strengths : the strengths of each target, finite numbers
    models : of ``"free"``, ``"bounded"``, ``"muscle"`` and ``"muscle_free"``, fitted in this order
    setup : the rig without ``names`` and its faces (default :func:`make_heldout` of ``names``)
    options : :class:`HeldoutOptions`: the iteration limits, the muscle fits' start and trust
        radius, the lips' fill (default ``HeldoutOptions()``)

    Returns
    -------
    rows, setup : list of Row, HeldOut
    """
    o = HeldoutOptions() if options is None else options
    if not isinstance(o, HeldoutOptions):
        raise InputError(f"options: expected a HeldoutOptions, got {type(o).__name__}")
    if isinstance(names, (str, bytes)):
        raise InputError(f"names: expected a sequence of expression names, got the string {names!r} "
                         f"(one name is names=({names!r},))")
    strengths = [ict.finite_number(f"strengths[{k}]", s) for k, s in enumerate(strengths)]
    h = setup or make_heldout(ict_path, names)
    fill = _lip_fill(h, o.lip_fill)
    settings = _FitSettings(max_iter=o.max_iter, muscle_max_iter=o.muscle_max_iter, muscle_radius=o.muscle_radius,
                            muscle_start=o.muscle_start, fill=fill,
                            v0=lip_volume(h.simulation, h.simulation.anatomy.X))
    rows = []
    for name in names:
        for s in strengths:
            rows += _fit_target(h, _held_out_target(h, ict_path, name, s, settings), models, settings)
    return rows, h


_MUSCLE_MODELS = ("muscle", "muscle_free")


@dataclass(frozen=True)
class _FitSettings:
    """How :func:`heldout_fits` fits and measures: the iteration limits of the rig fits and of the
    muscle fits, the muscle fits' trust radius and start (``"rig"`` or ``"zero"``), the fill of a
    surface's flesh (skin (V, 3), jaw (6,)) -> flesh (N, 3), and the rest flesh's lips' volume."""

    max_iter: int
    muscle_max_iter: int
    muscle_radius: float
    muscle_start: str
    fill: object
    v0: float


@dataclass(frozen=True)
class _Target:
    """One held-out target: its shape's name (as given), its strength, its surface (V, 3), and the
    lips' volume change of its flesh (the fits' fill, the jaw where its jaw shapes put it)."""

    name: str
    strength: float
    surface: np.ndarray
    lip_change: float


def _lip_fill(h: HeldOut, lip_fill: str):
    """The flesh behind a surface, ``fill(skin (V, 3), jaw (6,)) -> (N, 3)``: the harmonic
    extension of its displacement, or the passive flesh's equilibrium (``"elastic"``; the last
    Newton step's flesh, with a warning, where that solve does not converge)."""
    if lip_fill == "harmonic":
        return h.simulation.harmonic_fill

    def fill(skin, j):
        res = h.simulation.elastic_fill(skin, j)
        if not res.converged:  # still a flesh behind the surface, at a lower energy than its start
            log.warning(f"the elastic fill did not converge ({res.message}, max |f| {res.residual:.1e}); "
                        f"its lips' volume is that of its last Newton step")
        return res.X
    return fill


def _held_out_target(h: HeldOut, ict_path, name: str, s: float, settings: _FitSettings) -> _Target:
    """The target of shape ``name`` at strength ``s`` (:func:`target`) and its lips' volume change."""
    surface = target(ict_path, name, s)
    change = lip_volume(h.simulation, settings.fill(surface, target_jaw(h.model, name, s))) / settings.v0 - 1
    return _Target(name, s, surface, change)


def _fit_target(h: HeldOut, t: _Target, models, settings: _FitSettings) -> list[Row]:
    """The rows of the fits of target ``t`` with each of ``models`` in turn (a muscle fit from the
    controls of the rig fit with its bounds, when that was fitted first and ``muscle_start`` is
    ``"rig"``); a muscle fit whose simulation fails at its start gives a row that says so."""
    rows = []
    starts = {}  # each muscle fit's start: the controls of the rig fit with its bounds, once fitted
    for model in models:
        log.info(f"{t.name} at {t.strength:g}: fitting the {model} model")
        t0 = time.perf_counter()
        try:
            fit = _fit_model(h, model, t.surface, starts.get(model), settings)
        except FaceEvaluationError as err:
            if model not in _MUSCLE_MODELS:
                raise
            # the simulation failed at the fit's start: a row that says so, and the table goes on
            # (the other targets do not depend on this one)
            rows.append(_failed_row(target_expression(t.name), t.strength, model,
                                    len(h.simulation.anatomy.muscle_names), t.lip_change,
                                    time.perf_counter() - t0, str(err)))
            log.warning(f"{t.name} at {t.strength:g}: the {model} fit could not start: {err}")
            continue
        seconds = time.perf_counter() - t0
        if model in ("free", "bounded") and settings.muscle_start == "rig":
            starts["muscle" if model == "bounded" else "muscle_free"] = fit.pose.w.copy()
        rows.append(_fit_row(h, t, model, fit, seconds, settings))
        log.info("    " + format_table([rows[-1]]).splitlines()[-1])
    return rows


def _fit_model(h: HeldOut, model: str, surface, start, settings: _FitSettings):
    """The fit of ``model`` to ``surface`` (no rigid motion): the blendshape rig unbounded
    (``"free"``) or in :func:`bounds` (``"bounded"``), or the simulated face from the controls
    ``start`` (``None``: zero) in those bounds (``"muscle"``) or unbounded (``"muscle_free"``)."""
    if model == "free":
        return fitting.fit_geometry(h.blendshape, surface, fit_rigid=False, max_iter=settings.max_iter,
                                    ftol_rel=1e-10)
    if model == "bounded":
        return fitting.fit_geometry(h.blendshape, surface, fit_rigid=False, bounds=bounds(h),
                                    max_iter=settings.max_iter, ftol_rel=1e-10)
    if model in _MUSCLE_MODELS:
        return fitting.fit_geometry(h.muscle, surface, pose0=start, fit_rigid=False,
                                    max_iter=settings.muscle_max_iter, ftol_rel=1e-8,
                                    bounds=bounds(h) if model == "muscle" else None,
                                    radius=settings.muscle_radius)
    raise InputError(f"unknown model {model!r}")


def _fit_row(h: HeldOut, t: _Target, model: str, fit, seconds: float, settings: _FitSettings) -> Row:
    """The row of a fit of ``model`` to target ``t``: its errors over the face and the mouth, its
    controls used and outside [0, 1], its lips' volume change, mouth crease, evaluations failed,
    iterations and time, and the fitted surface, controls, activations and flesh."""
    K = h.rig.n_shapes
    w = fit.pose.w
    err = np.linalg.norm(fit.x - t.surface, axis=1)
    used, of, change, act, flesh = _controls_and_lips(h, model, fit, settings)
    res = fit.result
    return Row(
        target=target_expression(t.name), strength=t.strength, model=model,
        rms=float(np.sqrt(np.mean(err ** 2))), max=float(err.max()),
        mouth_rms=float(np.sqrt(np.mean(err[h.mouth] ** 2))), mouth_max=float(err[h.mouth].max()),
        used=used, of=of, outside=int(np.sum((w[:K] < -1e-6) | (w[:K] > 1 + 1e-6))),
        lip_volume_change=change, target_lip_volume_change=t.lip_change,
        failed=int(getattr(res, "failed", 0)), iterations=int(getattr(res, "nit", getattr(res, "nfev", 0))),
        seconds=seconds, mouth_crease=crease(fit.x, t.surface, h.model.triangles, h.mouth),
        x=fit.x, w=w, activations=act, flesh=flesh)


def _controls_and_lips(h: HeldOut, model: str, fit, settings: _FitSettings):
    """Of a fit of ``model``: its controls used (``|w| > ACTIVE``: a muscle fit's activations, a rig
    fit's weights) and how many it has, its lips' volume change (the fill of the muscle fit's own
    flesh's skin, of the rig fit's surface), and the muscle fit's activations and flesh (``None``
    for a rig fit)."""
    K = h.rig.n_shapes
    w = fit.pose.w
    if model.startswith("muscle"):
        act = h.muscle.activations(w)
        flesh = h.muscle.state(w)
        change = lip_volume(h.simulation, settings.fill(flesh[:h.rig.n_vertices], w[K:])) / settings.v0 - 1
        return int(np.sum(act > ACTIVE)), len(act), change, act, flesh
    change = lip_volume(h.simulation, settings.fill(fit.x, w[K:])) / settings.v0 - 1
    return int(np.sum(np.abs(w[:K]) > ACTIVE)), K, change, None, None


def _failed_row(name, strength, model, n_controls, t_change, seconds, message) -> Row:
    """The row of a fit whose first evaluation failed: no errors, one failed evaluation."""
    nan = float("nan")
    return Row(target=name, strength=strength, model=model, rms=nan, max=nan, mouth_rms=nan, mouth_max=nan,
               used=0, of=n_controls, outside=0, lip_volume_change=nan, target_lip_volume_change=t_change,
               failed=1, iterations=0, seconds=seconds, message=message)


def format_table(rows: list[Row]) -> str:
    """A Markdown table of the rows (errors in mm)."""
    head = ("| target | model | RMS / max (mm) | mouth RMS / max (mm) | mouth crease (mm) | used | outside [0, 1] | "
            "lip volume (target) | failed | iterations | time (s) |\n|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        if r.message:
            lines.append(f"| {r.target} {r.strength:g} | {r.model} | could not start | - | - | - | - | - "
                         f"({100 * r.target_lip_volume_change:+.1f}%) | {r.failed} | {r.iterations} | "
                         f"{r.seconds:.0f} |")
            continue
        lines.append(f"| {r.target} {r.strength:g} | {r.model} | {10 * r.rms:.2f} / {10 * r.max:.2f} | "
                     f"{10 * r.mouth_rms:.2f} / {10 * r.mouth_max:.2f} | {10 * r.mouth_crease:.3f} | {r.used}/{r.of} | "
                     f"{r.outside} | "
                     f"{100 * r.lip_volume_change:+.1f}% ({100 * r.target_lip_volume_change:+.1f}%) | {r.failed} | "
                     f"{r.iterations} | {r.seconds:.0f} |")
    return "\n".join(lines)
