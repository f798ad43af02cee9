"""What the library refuses, and how: one row per bad input.

Each row is ``(case, call, exception type, phrase)``: ``call(ctx)`` must raise the exception
(every one is a :class:`reference.errors.FaceKitError`) with the phrase in its message.  The rows
are grouped by stage; read them as the list of inputs the library checks at its public boundary.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cached_property

import numpy as np
import pytest

from helpers import ict_like_npz
from reference import anatomy, builder, fitting, heldout, ict, io, jaw, render, volumetric
from reference import constitutive
from reference.errors import (
    FaceKitError,
    InputError,
    InvertedElementError,
    ModelFormatError,
    UnknownNameError,
)
from reference.face import BlendshapeFace, MuscleFace
from reference.fvm import FVMMesh
from reference.quasistatics import MuscleSimulation, default_contacts
from reference.rig import Rig
from reference.sensitivities import Sensitivity


class Context:
    """The tiny model and what is built from it, made on first use and shared by the rows."""

    def __init__(self, tmp_path_factory):
        self._tmp = tmp_path_factory

    @cached_property
    def model(self):
        return io.load_default("tiny")

    @cached_property
    def rig(self):
        return Rig.from_model(self.model)

    @cached_property
    def anatomy(self):
        return anatomy.Anatomy.from_model(self.model)

    @cached_property
    def sim(self):
        return MuscleSimulation(self.anatomy, self.rig)

    @cached_property
    def result(self):
        """A converged solve at a small smile, with the controls it was solved at."""
        b = self.rig.weights(AU12_L=0.3)
        return self.sim.solve(b, np.zeros(6), tol=1e-9), b

    @cached_property
    def renderer(self):
        cam = render.Camera.facing(self.model.neutral, width=40, height=30)
        return render.Renderer(cam, self.model.triangles, len(self.model.neutral))

    @property
    def tmp(self):
        return self._tmp.mktemp("bad")

    def surface(self, **changes):
        """The tiny surface rig (no volume) with some arrays changed."""
        keep = {f.name for f in io.SURFACE_SCHEMA}
        arrays = {k: v for k, v in self.model.arrays.items() if k in keep}
        arrays.update(changes)
        io.validate(arrays)
        return io.FaceModel(arrays)

    def file(self, name: str, data: bytes):
        path = self.tmp / name
        path.write_bytes(data)
        return path

    @cached_property
    def ict_file(self):
        """A small file in the ICT face's layout, from the tiny model (no need of the real one)."""
        return ict_like_npz(self._tmp.mktemp("ict") / "ict_face.npz", self.model)

    def ict_changed(self, **changes):
        """The small ICT-layout file with some fields changed."""
        return ict_like_npz(self.tmp / "ict_face.npz", self.model, **changes)

    @property
    def name(self):
        """A blendshape of the tiny model, which is an expression of the small ICT file."""
        return str(self.model.blendshape_names[0])


def _npz_without(ctx, key):
    arrays = dict(ctx.model.arrays)
    del arrays[key]
    path = ctx.tmp / "m.npz"
    np.savez(path, **arrays)
    return path


def _flipped(ctx):
    return ctx.surface(triangles=ctx.model.triangles[:, ::-1].copy())


def _scaled(ctx, s):
    m = ctx.model
    return ctx.surface(neutral=m.neutral * s, blendshape_deltas=m.blendshape_deltas * s, jaw_pivot=m.jaw_pivot * s)


def _collapsed(ctx):
    """The tiny surface with one vertex moved onto its neighbour's edge: a triangle of zero area."""
    m = ctx.model
    tri = m.triangles
    x = m.neutral.copy()
    a, b, c = tri[100]
    x[c] = 0.5 * (x[a] + x[b])
    return ctx.surface(neutral=x)


def _F(*shape):
    return np.broadcast_to(np.eye(3), shape + (3, 3)).copy()


def _nan_F():
    F = _F(2)
    F[1, 0, 0] = np.nan
    return F


def _fvm(ctx):
    return ctx.sim.fvm


def _other_controls_sensitivity(ctx):
    result, b = ctx.result
    return Sensitivity(ctx.sim, result, 1.5 * b, np.zeros(6))


def _face_w(ctx, w):
    return BlendshapeFace(ctx.rig).evaluate(w)


def _nan_in(ctx, key, index):
    """The small ICT file with a NaN in field ``key`` at ``index``."""
    a = np.array(ict.load_source(ctx.ict_file)[key], dtype=float)
    a[index] = np.nan
    return ctx.ict_changed(**{key: a})


def _jaw_inputs(ctx, n_names=None, n_vertices=None, nan_in=None):
    """``(neutral, deltas, names)`` for ``jaw.estimate_jaw`` from the tiny model, with the jaw
    shapes' names given to its first four shapes; the deltas cut to other sizes, or a NaN in one."""
    m = ctx.model
    names = list(jaw.JAW_SHAPES) + [str(n) for n in m.blendshape_names[4:]]
    deltas = m.blendshape_deltas.copy()
    if nan_in is not None:
        deltas[names.index(nan_in), 7, 1] = np.nan
    return m.neutral, deltas[:n_names, :n_vertices], names


CASES = [
    # ---------------------------------------------------------------- model files
    ("model file absent", lambda c: io.load(c.tmp / "none.npz"), ModelFormatError, "does not exist"),
    ("model file empty", lambda c: io.load(c.file("e.npz", b"")), ModelFormatError, "not a readable npz"),
    ("model file truncated", lambda c: io.load(c.file("t.npz", io.default_model_path("tiny").read_bytes()[:5000])),
     ModelFormatError, "not a readable npz"),
    ("model file is text", lambda c: io.load(c.file("x.npz", b"hello, world\n" * 20)), ModelFormatError,
     "not a readable npz"),
    ("model file is a pickle", lambda c: io.load(c.file("p.npy", b"\x80\x04\x95" + b"\0" * 40)), ModelFormatError,
     "not a readable npz"),
    ("model field missing", lambda c: io.load(_npz_without(c, "triangles")), ModelFormatError, "'triangles'"),
    ("model without vertices", lambda c: c.surface(neutral=np.zeros((0, 3))), ModelFormatError, "neutral"),
    ("model without triangles", lambda c: c.surface(triangles=np.zeros((0, 3), np.int64)), ModelFormatError,
     "triangles"),
    ("unsupported units", lambda c: c.surface(units=np.array("m")), ModelFormatError, "units"),
    ("model at the wrong scale", lambda c: _scaled(c, 0.001), ModelFormatError, "scale"),
    ("unknown default model", lambda c: io.default_model_path("huge"), InputError, "unknown default model"),
    # ---------------------------------------------------------------- exports
    ("export NaN vertices", lambda c: io.export_surface(c.tmp / "s.obj", np.full((3, 3), np.nan),
                                                         np.array([[0, 1, 2]])), InputError, "finite"),
    ("export triangle index out of range", lambda c: io.export_surface(c.tmp / "s.obj", np.eye(3),
                                                                        np.array([[0, 1, 3]])), InputError, "< V"),
    ("export tet index out of range", lambda c: io.export_tets(c.tmp / "t.vtu", np.eye(4)[:, :3],
                                                               np.array([[0, 1, 2, 4]])), InputError, "indices"),
    ("export NaN tet points", lambda c: io.export_tets(c.tmp / "t.vtu", np.full((4, 3), np.nan),
                                                       np.array([[0, 1, 2, 3]])), InputError, "finite"),
    # ---------------------------------------------------------------- the rig
    ("controls of the wrong length", lambda c: c.rig.evaluate(np.zeros(3), np.zeros(6)), InputError, "shape"),
    ("complex controls", lambda c: c.rig.evaluate(np.zeros(c.rig.n_shapes, complex), np.zeros(6)), InputError,
     "real"),
    ("string controls", lambda c: c.rig.evaluate(["a"] * c.rig.n_shapes, np.zeros(6)), InputError, "real"),
    ("NaN weight", lambda c: c.rig.evaluate(np.full(c.rig.n_shapes, np.nan), np.zeros(6)), InputError, "finite"),
    ("huge jaw angle", lambda c: c.rig.evaluate(np.zeros(c.rig.n_shapes), np.array([1e300, 0, 0, 0, 0, 0])),
     InputError, "jaw"),
    ("unknown blendshape name", lambda c: c.rig.weights(AU99=1.0), UnknownNameError, "AU99"),
    ("face controls of the wrong length", lambda c: _face_w(c, np.zeros(2)), InputError, "shape"),
    # ---------------------------------------------------------------- building the anatomy
    ("flipped surface", lambda c: builder.build(_flipped(c)), InputError, "inward"),
    ("surface at the wrong scale", lambda c: builder.build(c.surface(), thickness=1e-6), InputError, "thickness"),
    ("no layers", lambda c: builder.build(c.surface(), layers=0), InputError, "layers"),
    ("NaN thickness", lambda c: builder.build(c.surface(), thickness=np.nan), InputError, "thickness"),
    ("negative thickness", lambda c: builder.build(c.surface(), thickness=-1.0), InputError, "thickness"),
    ("no lip curves", lambda c: builder.build(c.surface(curve_names=np.array([], dtype="<U1"),
                                                        curve_offsets=np.zeros(1, np.int64),
                                                        curve_vertices=np.zeros(0, np.int64))),
     InputError, "lip"),
    ("unknown muscle", lambda c: builder.build(c.surface(), muscles=["biceps"]), UnknownNameError, "biceps"),
    # ---------------------------------------------------------------- the constitutive model
    ("a single F", lambda c: constitutive.energy_density(np.eye(3)), InputError, "shape"),
    ("NaN F", lambda c: constitutive.first_piola(_nan_F()), InputError, "finite"),
    ("inf F", lambda c: constitutive.energy_density(np.full((1, 3, 3), np.inf)), InputError, "finite"),
    ("fibres not unit", lambda c: constitutive.energy_density(_F(1), np.array([[2.0, 0, 0]])), InputError, "unit"),
    ("activation above 1", lambda c: constitutive.first_piola(_F(1), np.array([[1.0, 0, 0]]), np.array([1.5])),
     InputError, "[0, 1]"),
    ("activations of the wrong length", lambda c: constitutive.energy_density(_F(2), np.eye(3)[:2], np.ones(3)),
     InputError, "shape"),
    ("unknown term", lambda c: constitutive.term_energy("neo_hookean", _F(1)), UnknownNameError, "neo_hookean"),
    ("negative modulus", lambda c: constitutive.Material(mu10=-1.0), InputError, "mu10"),
    ("NaN modulus", lambda c: constitutive.Material(kappa=np.nan), InputError, "kappa"),
    ("j_min outside (0, 1)", lambda c: constitutive.Material(j_min=1.5), InputError, "j_min"),
    # ---------------------------------------------------------------- FVM and the simulation
    ("FVM activations of the wrong length", lambda c: _fvm(c).forces(c.anatomy.X, np.zeros(1)), InputError,
     "shape"),
    ("FVM NaN activations", lambda c: _fvm(c).forces(c.anatomy.X, np.full(_fvm(c).n_muscles, np.nan)),
     InputError, "[0, 1]"),
    ("FVM negative activation", lambda c: _fvm(c).energy(c.anatomy.X, -np.ones(_fvm(c).n_muscles)), InputError,
     "[0, 1]"),
    ("FVM positions of the wrong shape", lambda c: _fvm(c).energy(c.anatomy.X[:-1]), InputError, "X"),
    ("FVM tets out of range", lambda c: FVMMesh(np.eye(4)[:, :3], np.array([[0, 1, 2, 7]])), InputError, "tets"),
    ("rest mesh with an inverted tet", lambda c: anatomy.tet_quality(np.eye(4)[:, :3],
                                                                       np.array([[0, 1, 2, 3]])),
     InvertedElementError, "inverted"),
    ("X0 of the wrong shape", lambda c: c.sim.solve(np.zeros(c.rig.n_shapes), np.zeros(6), X0=np.zeros((3, 3))),
     InputError, "X0"),
    ("unknown warm start", lambda c: c.sim.solve(np.zeros(c.rig.n_shapes), np.zeros(6), warm="cold"), InputError,
     "warm"),
    ("negative tol", lambda c: c.sim.solve(np.zeros(c.rig.n_shapes), np.zeros(6), tol=-1.0), InputError, "tol"),
    ("NaN tol", lambda c: c.sim.solve(np.zeros(c.rig.n_shapes), np.zeros(6), tol=np.nan), InputError, "tol"),
    ("contacts by a string", lambda c: MuscleSimulation(c.anatomy, c.rig, collisions="default"), InputError,
     "default_contacts"),
    ("contacts of the wrong type", lambda c: MuscleSimulation(c.anatomy, c.rig, collisions=object()), InputError,
     "EnergyTerm"),
    ("contacts without lip groups", lambda c: default_contacts(c.anatomy, c.rig), InputError, "lip_upper"),
    ("zero thickness", lambda c: builder.build(c.surface(), thickness=0.0), InputError, "thickness"),
    ("a zero-area triangle", lambda c: builder.build(_collapsed(c)), InputError, "zero area"),
    ("NaN drawn curve", lambda c: fitting.fit_curves(BlendshapeFace(c.rig), c.renderer.camera, fitting.DrawnCurves(
        c.model.curves, {"lip_upper_outer": np.full((4, 2), np.nan)})), InputError,
     "finite"),
    ("shading fit starting off-screen", lambda c: fitting.fit_shading(
        BlendshapeFace(c.rig), c.renderer, np.zeros(c.renderer.shape + (3,)), 0.5, render.default_light(),
        fitting.Pose(np.zeros(c.rig.n_controls), np.zeros(3), np.array([0.0, 0.0, 1e3]))), InputError, "no pixel"),
    ("sensitivity at other controls", _other_controls_sensitivity, InputError, "other controls"),
    ("adjoint of the wrong length", lambda c: Sensitivity(c.sim, c.result[0], c.result[1], np.zeros(6)).adjoint(
        np.zeros(5)), InputError, "shape"),
    ("muscle face controls of the wrong length", lambda c: MuscleFace(c.sim).evaluate(np.zeros(2)), InputError,
     "shape"),
    # ---------------------------------------------------------------- rendering
    ("NaN albedo", lambda c: c.renderer.render(c.model.neutral, np.full((len(c.model.neutral), 3), np.nan),
                                               render.default_light()), InputError, "albedo"),
    ("albedo of the wrong shape", lambda c: c.renderer.render(c.model.neutral, np.ones((2, 3)),
                                                              render.default_light()), InputError, "albedo"),
    ("NaN light", lambda c: c.renderer.render(c.model.neutral, 0.5, np.full((9, 3), np.nan)), InputError, "light"),
    ("NaN vertex", lambda c: c.renderer.render(np.full_like(c.model.neutral, np.nan), 0.5, render.default_light()),
     InputError, "finite"),
    ("NaN camera focal length", lambda c: replace(c.renderer.camera, fx=np.nan), InputError, "camera"),
    ("camera of zero pixels", lambda c: replace(c.renderer.camera, width=0), InputError, "camera"),
    # ---------------------------------------------------------------- fitting
    ("target of the wrong shape", lambda c: fitting.fit_geometry(BlendshapeFace(c.rig), np.zeros((3, 3))),
     InputError, "target"),
    ("NaN target", lambda c: fitting.fit_geometry(BlendshapeFace(c.rig), np.full_like(c.model.neutral, np.nan)),
     InputError, "NaN"),
    ("fit vertices out of range", lambda c: fitting.fit_geometry(BlendshapeFace(c.rig), c.model.neutral,
                                                                 vertices=[0, 10 ** 6]), InputError, "vertices"),
    ("no fit vertices", lambda c: fitting.fit_geometry(BlendshapeFace(c.rig), c.model.neutral, vertices=[]),
     InputError, "vertices"),
    ("negative regulariser", lambda c: fitting.fit_geometry(BlendshapeFace(c.rig), c.model.neutral, lam=-1.0),
     InputError, "lam"),
    ("image of the wrong shape", lambda c: fitting.fit_light_albedo(c.renderer, c.model.neutral, np.zeros((3, 3, 3)),
                                                                    0.5, render.default_light()), InputError, "image"),
    ("NaN image", lambda c: fitting.fit_light_albedo(c.renderer, c.model.neutral, np.full(c.renderer.shape + (3,),
                                                                                          np.nan),
                                                     0.5, render.default_light()), InputError, "image"),
    ("face off-screen", lambda c: fitting.fit_light_albedo(c.renderer, c.model.neutral + [0, 0, 1e3],
                                                           np.zeros(c.renderer.shape + (3,)), 0.5,
                                                           render.default_light()), InputError, "no pixel"),
    ("no drawn curves", lambda c: fitting.DrawnCurves({}, {}), InputError, "curve"),
    ("a drawn curve the model lacks", lambda c: fitting.DrawnCurves(c.model.curves, {"nose": np.zeros((2, 2))}),
     InputError, "nose"),
    ("curves not as a record", lambda c: fitting.fit_curves(BlendshapeFace(c.rig), c.renderer.camera, {}),
     InputError, "DrawnCurves"),
    ("negative curve weight of the shading fit", lambda c: fitting.ShadingOptions(lam_curves=-1.0), InputError,
     "lam_curves"),
    ("no pyramid level", lambda c: fitting.ShadingOptions(levels=0), InputError, "levels"),
    ("an unknown silhouette derivative", lambda c: fitting.ShadingOptions(edges="both"), InputError, "edges"),
    ("a negative temporal weight", lambda c: fitting.Temporal(np.zeros(3), -1.0), InputError, "lam_temporal"),
    # ---------------------------------------------------------------- a real rig's file and helpers
    ("ICT NaN weight", lambda c: ict.expression(c.ict_file, c.name, np.nan), InputError, "nan"),
    ("ICT inf weight names the expression", lambda c: ict.expression(c.ict_file, c.name, np.inf), InputError,
     "expression 'AU"),
    ("ICT string weight", lambda c: ict.expression(c.ict_file, c.name, "1"), InputError, "finite number"),
    ("ICT unknown expression", lambda c: ict.expression(c.ict_file, "AU12_l"), UnknownNameError, "'AU12_l'"),
    ("ICT unknown expression's near names", lambda c: ict.expression(c.ict_file, "AU12_l"), UnknownNameError,
     "AU12_L"),
    ("ICT controls NaN", lambda c: ict.controls(c.model, **{c.name: np.nan}), InputError, "'AU"),
    ("ICT controls inf", lambda c: ict.controls(c.model, **{c.name: -np.inf}), InputError, "-inf"),
    ("ICT controls unknown", lambda c: ict.controls(c.model, AU99=1.0), UnknownNameError, "AU99"),
    ("held-out target NaN strength", lambda c: heldout.target(c.ict_file, c.name, np.nan), InputError,
     "strength of target"),
    ("held-out target inf strength", lambda c: heldout.target(c.ict_file, c.name, np.inf), InputError, "inf"),
    ("held-out target unknown", lambda c: heldout.target(c.ict_file, "mouthSmile_X"), UnknownNameError,
     "mouthSmile_X"),
    ("held-out fits of a string", lambda c: heldout.heldout_fits(c.ict_file, names="mouthClose"), InputError,
     "the string 'mouthClose'"),
    ("held-out fits at a NaN strength", lambda c: heldout.heldout_fits(c.ict_file, names=(c.name,),
                                                                       strengths=(1.0, np.nan)), InputError,
     "strengths[1]"),
    ("held-out jaw of an unknown name", lambda c: heldout.target_jaw(c.model, "jawOpn"), UnknownNameError,
     "'jawOpn'"),
    ("held-out jaw NaN strength", lambda c: heldout.target_jaw(c.model, c.name, np.nan), InputError, "strength"),
    ("mouth region of negative radius", lambda c: heldout.mouth_region(c.model, radius=-1.0), InputError, "radius"),
    ("mouth region of zero radius", lambda c: heldout.mouth_region(c.model, radius=0.0), InputError, "> 0"),
    ("mouth region of NaN radius", lambda c: heldout.mouth_region(c.model, radius=np.nan), InputError, "radius"),
    ("mouth region without lips", lambda c: heldout.mouth_region(c.surface(group_names=np.array([], dtype="<U1"),
                                                                           group_offsets=np.zeros(1, np.int64),
                                                                           group_vertices=np.zeros(0, np.int64))),
     InputError, "lip_upper"),
    ("ICT deltas for fewer names", lambda c: ict.load_source(c.ict_changed(
        deltas=ict.load_source(c.ict_file)["deltas"][:-1])), ModelFormatError, "'deltas' has shape"),
    ("ICT deltas for other vertices", lambda c: ict.from_ict(c.ict_changed(
        deltas=ict.load_source(c.ict_file)["deltas"][:, :-1])), ModelFormatError, "ict_face.npz: field 'deltas'"),
    ("ICT uv for other vertices", lambda c: ict.from_ict(c.ict_changed(uv=np.zeros((3, 2)))), ModelFormatError,
     "'uv'"),
    ("ICT landmark out of range", lambda c: ict.from_ict(c.ict_changed(
        landmarks_multipie68=np.arange(68, dtype=np.int32) + 10 ** 6)), ModelFormatError, "landmarks_multipie68"),
    ("ICT repeated expression name", lambda c: ict.load_source(c.ict_changed(
        expression_names=np.array([c.name] * len(c.model.blendshape_names)))), ModelFormatError, "repeats"),
    ("ICT NaN in one expression", lambda c: ict.from_ict(_nan_in(c, "deltas", (3, 5, 0))), ModelFormatError,
     "in expression 'AU"),
    ("ICT NaN in the neutral", lambda c: ict.from_ict(_nan_in(c, "neutral", (5, 2))), ModelFormatError,
     "field 'neutral'"),
    ("ICT hold out a string", lambda c: ict.from_ict(c.ict_file, hold_out=c.name), InputError, "the string"),
    ("ICT hold out a number", lambda c: ict.from_ict(c.ict_file, hold_out=3), InputError, "hold_out"),
    ("ICT hold out everything", lambda c: ict.from_ict(c.ict_file, hold_out=list(c.model.blendshape_names)),
     InputError, "all 20 expressions"),
    ("ICT hold out unknown", lambda c: ict.from_ict(c.ict_file, hold_out=("mouthPucker",)), UnknownNameError,
     "mouthPucker"),
    ("jaw deltas for fewer names", lambda c: jaw.estimate_jaw(*_jaw_inputs(c, n_names=-1)), InputError,
     "deltas has shape"),
    ("jaw deltas for other vertices", lambda c: jaw.estimate_jaw(*_jaw_inputs(c, n_vertices=-1)), InputError,
     "estimate_jaw: deltas"),
    ("jaw neutral of the wrong shape", lambda c: jaw.estimate_jaw(c.model.neutral[:, :2], *_jaw_inputs(c)[1:]),
     InputError, "neutral"),
    ("jaw names as a string", lambda c: jaw.estimate_jaw(c.model.neutral, c.model.blendshape_deltas[:1], "j"),
     InputError, "names"),
    ("jaw NaN in one shape", lambda c: jaw.estimate_jaw(*_jaw_inputs(c, nan_in="jawOpen")), InputError,
     "blendshape 'jawOpen'"),
    ("jaw NaN in a shape it does not use", lambda c: jaw.estimate_jaw(*_jaw_inputs(c, nan_in="AU12_L")),
     InputError, "'AU12_L'"),
    # ---------------------------------------------------------------- TetGen's switches
    ("mesher max_volume negative",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(max_volume=-1.0)), InputError,
     "max_volume"),
    ("mesher max_volume zero",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(max_volume=0.0)), InputError,
     "> 0"),
    ("mesher max_volume NaN",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(max_volume=np.nan)), InputError,
     "max_volume"),
    ("mesher depth_scale zero",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(depth_scale=0.0)), InputError,
     "depth_scale: expected a finite number > 0"),
    ("mesher depth_scale negative",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(depth_scale=-0.5)), InputError,
     "depth_scale"),
    ("mesher depth_scale NaN",
     lambda c: volumetric.build_volumetric(c.model, volumetric.VolumetricOptions(depth_scale=np.nan)), InputError,
     "depth_scale"),
]


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    return Context(tmp_path_factory)


@pytest.mark.parametrize("case, call, error, phrase", CASES, ids=[row[0] for row in CASES])
def test_refused(ctx, case, call, error, phrase):
    with pytest.raises(error) as info:
        call(ctx)
    assert isinstance(info.value, FaceKitError), f"{case}: {type(info.value).__name__} is not a FaceKitError"
    assert phrase.lower() in str(info.value).lower(), f"{case}: {phrase!r} not in {str(info.value)!r}"


def test_every_row_names_a_distinct_case():
    names = [row[0] for row in CASES]
    assert len(names) == len(set(names))


# ---------------------------------------------------------------------------- the command line
def _not_a_folder(tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    return str(f)


CLI_CASES = [
    ("--out is a file", lambda t: ["demo", "--out", _not_a_folder(t)], "not a folder"),
    ("--out unwritable", lambda t: ["demo", "--out", "/proc/no-such-dir"], "cannot write"),
    ("--experiments unknown", lambda t: ["demo", "--out", str(t), "--experiments", "bogus"], "--experiments"),
    ("--ict missing", lambda t: ["demo", "--out", str(t), "--ict", str(t / "none.npz")], "--ict"),
    ("--model missing", lambda t: ["demo", "--out", str(t), "--model", str(t / "none.npz")], "--model"),
    ("--strength out of range", lambda t: ["demo", "--out", str(t), "--strength", "-1"], "--strength"),
    ("info of a missing file", lambda t: ["info", str(t / "none.npz")], "does not exist"),
    ("info of a text file", lambda t: ["info", _not_a_folder(t)], "not a readable npz"),
    ("build --out without --columns", lambda t: ["build", "--out", str(t / "m.npz")], "needs --columns"),
    ("build over the shipped models", lambda t: ["build"], "--in-place"),
    ("build --columns even", lambda t: ["build", "--columns", "20", "--out", str(t / "m.npz")], "--columns"),
    ("build --columns too few", lambda t: ["build", "--columns", "3", "--out", str(t / "m.npz")], "--columns"),
    ("build --out unwritable", lambda t: ["build", "--columns", "17", "--out", "/proc/x/m.npz"], "cannot write"),
    ("performance of an unknown rig", lambda t: ["performance", "--model", "bogus", "--out", str(t)], "rig: expected"),
    ("capture of a missing folder", lambda t: ["capture", str(t / "none"), "--model", "blendshape", "--out",
                                               str(t / "c")], "no sequence folder"),
    ("capture with an unknown rig", lambda t: ["capture", str(t / "none"), "--model", "blendshape", "--out",
                                               str(t / "c"), "--rig", "bogus"], "rig: expected"),
    ("capture-report of a folder without a capture", lambda t: ["capture-report", str(t), "--out", str(t / "r")],
     "capture.json: missing"),
]


@pytest.mark.parametrize("case, argv, phrase", CLI_CASES, ids=[row[0] for row in CLI_CASES])
def test_cli_refuses_in_one_line(tmp_path, capsys, case, argv, phrase):
    from reference.__main__ import main

    shipped = {p: p.stat().st_mtime_ns for p in (io.default_model_path(n) for n in io.DEFAULT_MODELS)}
    assert main(argv(tmp_path)) == 2
    out = capsys.readouterr()
    lines = out.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), out.err
    assert phrase in lines[0], lines[0]
    assert "Traceback" not in out.out + out.err
    assert {p: p.stat().st_mtime_ns for p in shipped} == shipped  # nothing shipped was rewritten
