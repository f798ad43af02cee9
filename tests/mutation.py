"""Mutation check of the gradient suite: does a slightly wrong derivative make a test fail?

Each row of :data:`MUTATIONS` names a derivative of the library (a function or a method), how it
is perturbed (scaled by ``1 + 1e-3``, or one part of it scaled) and the test files that should
catch it.  For each row, a fresh Python process wraps the derivative (everywhere the package
refers to it), runs those tests, and reports whether they failed: *caught* if they did.

    python tests/mutation.py            # every row (about five minutes here)
    python tests/mutation.py --quick    # the rows of QUICK (what the test suite runs)
    python tests/mutation.py --list
    python tests/mutation.py fvm.hessian tracks.hessian

Nothing is written to the source tree: the perturbation is applied in memory, in the child
process, before pytest imports the tests.  A row the suite does not catch is a gap in the tests
(or an equivalent mutation, which :data:`EQUIVALENT` lists with the reason).
"""

from __future__ import annotations

import argparse
import importlib
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SCALE = 1.0 + 1e-3

# name: (module, attribute path, perturbation, test files)
# perturbation: "scale" (the returned array, or every array of a returned tuple/dict), or
# "scale:I" (only item I of a returned tuple), or "scale:KEY" (only entry KEY of a returned dict)
MUTATIONS = {
    "constitutive.first_piola": ("reference.constitutive", "first_piola", "scale", ["test_constitutive.py"]),
    "constitutive.first_piola_derivative": ("reference.constitutive", "first_piola_derivative", "scale",
                                            ["test_constitutive.py"]),
    "constitutive.term_first_piola": ("reference.constitutive", "term_first_piola", "scale",
                                      ["test_constitutive.py", "test_fvm.py"]),
    "constitutive.isotropic_stiffness": ("reference.constitutive", "isotropic_stiffness", "scale",
                                         ["test_constitutive.py", "test_fvm.py"]),
    "constitutive.fibre_stiffness": ("reference.constitutive", "fibre_stiffness", "scale",
                                     ["test_constitutive.py", "test_fvm.py"]),
    "constitutive.volume_factor": ("reference.constitutive", "volume_factor", "scale:1", ["test_constitutive.py"]),
    "constitutive.fibre_passive_curve": ("reference.constitutive", "fibre_passive_curve", "scale:1",
                                         ["test_constitutive.py"]),
    "constitutive.fibre_active_curve": ("reference.constitutive", "fibre_active_curve", "scale:1",
                                        ["test_constitutive.py"]),
    "fvm.forces": ("reference.fvm", "FVMMesh.forces", "scale", ["test_fvm.py"]),
    # the flesh's element blocks, which FVMMesh.hessian and the solve's FleshTerm.hessian both return
    "fvm.hessian": ("reference.fvm", "FVMMesh.element_hessians", "scale", ["test_fvm.py"]),
    "fvm.active_forces": ("reference.fvm", "FVMMesh.active_forces", "scale", ["test_fvm.py"]),
    "tracks.forces": ("reference.tracks", "Tracks.forces", "scale", ["test_tracks.py"]),
    "tracks.hessian": ("reference.tracks", "Tracks.hessian", "scale", ["test_tracks.py"]),
    "tracks.term_hessian": ("reference.tracks", "TrackTerm.hessian", "scale", ["test_tracks.py"]),  # the solve's blocks
    "tracks.force_target_jacobian": ("reference.tracks", "Tracks.force_target_jacobian", "scale",
                                     ["test_tracks.py"]),
    "collisions.teeth_forces": ("reference.collisions", "TeethProxy.forces", "scale", ["test_collisions.py"]),
    "collisions.teeth_hessian": ("reference.collisions", "TeethProxy.hessian", "scale", ["test_collisions.py"]),
    "collisions.teeth_jaw_derivative": ("reference.collisions", "TeethProxy.jaw_force_derivative", "scale",
                                        ["test_collisions.py"]),
    "barrier.pt_gradient": ("reference.barrier", "point_triangle_distance", "scale:1", ["test_barrier.py"]),
    "barrier.pt_hessian": ("reference.barrier", "point_triangle_distance", "scale:2", ["test_barrier.py"]),
    "barrier.ee_gradient": ("reference.barrier", "edge_edge_distance", "scale:1", ["test_barrier.py"]),
    "barrier.ee_hessian": ("reference.barrier", "edge_edge_distance", "scale:2", ["test_barrier.py"]),
    "barrier.barrier_slope": ("reference.barrier", "barrier", "scale:1", ["test_barrier.py"]),
    "barrier.barrier_curvature": ("reference.barrier", "barrier", "scale:2", ["test_barrier.py"]),
    "barrier.mollifier_slope": ("reference.barrier", "mollifier", "scale:1", ["test_barrier.py"]),
    "barrier.edge_cross_hessian": ("reference.barrier", "edge_cross", "scale:2", ["test_barrier.py"]),
    "contact.forces": ("reference.contact", "BarrierContact.forces", "scale", ["test_contact.py"]),
    "contact.hessian": ("reference.contact", "BarrierContact.hessian", "scale", ["test_contact.py"]),
    "contact.jaw_force_derivative": ("reference.contact", "BarrierContact.jaw_force_derivative", "scale",
                                     ["test_contact.py", "test_sensitivities.py"]),
    "contact.surface_hessian": ("reference.contact", "BarrierContact.surface_hessian", "scale", ["test_contact.py"]),
    "bending.forces": ("reference.bending", "SkinBending.forces", "scale", ["test_bending.py"]),
    "bending.hessian": ("reference.bending", "SkinBending.hessian", "scale", ["test_bending.py"]),
    "bending.jaw_force_derivative": ("reference.bending", "SkinBending.jaw_force_derivative", "scale",
                                     ["test_bending.py"]),
    "activation.activation_slope": ("reference.activation", "activation_slope", "scale", ["test_activation.py"]),
    "muscles.curve_lengths_jacobian": ("reference.muscles", "curve_lengths_jacobian", "scale", ["test_muscles.py"]),
    "muscles.targets_jacobian": ("reference.muscles", "MuscleModel.targets_jacobian", "scale", ["test_muscles.py"]),
    "muscles.curves_jacobian": ("reference.muscles", "MuscleModel.curves_jacobian", "scale", ["test_muscles.py"]),
    "muscles.activations_jacobian": ("reference.muscles", "MuscleModel.activations_jacobian", "scale",
                                     ["test_muscles.py"]),
    "muscles.lengths_jacobian": ("reference.muscles", "MuscleModel.lengths_jacobian", "scale", ["test_muscles.py"]),
    "constitutive.invariant_derivatives_dJ": ("reference.constitutive", "invariant_derivatives", "scale:d_J",
                                              ["test_constitutive.py"]),
    "constitutive.invariant_derivatives_ddI2": ("reference.constitutive", "invariant_derivatives", "scale:dd_I2",
                                                ["test_constitutive.py"]),
    "constitutive.determinant_hessian": ("reference.constitutive", "determinant_hessian", "scale",
                                         ["test_constitutive.py"]),
    "rig.rotation_derivative": ("reference.rig", "rotation_derivative", "scale", ["test_rig.py"]),
    "rig.jaw_transform_derivative": ("reference.rig", "jaw_transform_derivative", "scale:1", ["test_rig.py"]),
    "rig.jacobian": ("reference.rig", "Rig.jacobian", "scale", ["test_rig.py"]),
    "anatomy.constrained_jacobian": ("reference.anatomy", "Anatomy.constrained_jacobian", "scale",
                                     ["test_anatomy.py", "test_sensitivities.py"]),
    "sensitivities.force_derivative": ("reference.sensitivities", "Sensitivity.force_derivative", "scale",
                                       ["test_sensitivities.py"]),
    "energy.element_matrix": ("reference.energy", "element_matrix", "scale", ["test_energy.py"]),
    "quasistatics.problem_hessian": ("reference.quasistatics", "QuasistaticProblem.hessian", "scale",
                                     ["test_energy.py", "test_sensitivities.py"]),
    "quasistatics.input_jacobians": ("reference.quasistatics", "MuscleSimulation.input_jacobians", "scale:a",
                                     ["test_sensitivities.py"]),
    "sensitivities.dX_da": ("reference.sensitivities", "Sensitivity.dX_da", "scale", ["test_sensitivities.py"]),
    # dX_C/dp wherever the sensitivities read it (dXC_dp and force_derivative's -H_UC dX_C/dp)
    "sensitivities.dXC_dp": ("reference.sensitivities", "Sensitivity.input_jacobians", "scale:X_C",
                             ["test_sensitivities.py"]),
    "face.euler_rotation_derivative": ("reference.face", "euler_rotation_derivative", "scale", ["test_face.py"]),
    "face.rigid_jacobian": ("reference.face", "rigid_jacobian", "scale:0", ["test_face.py", "test_fitting.py"]),
    "face.muscle_jacobian": ("reference.face", "MuscleFace.jacobian", "scale", ["test_face.py"]),
    "face.muscle_vjp": ("reference.face", "MuscleFace.vjp", "scale", ["test_face.py"]),
    "face.activations_jacobian": ("reference.face", "MuscleFace.activations_jacobian", "scale", ["test_face.py"]),
    "face.blendshape_jacobian": ("reference.face", "BlendshapeFace.jacobian", "scale",
                                 ["test_face.py", "test_fitting.py"]),
    "render.sh_basis_derivative": ("reference.render", "sh_basis_derivative", "scale", ["test_render.py"]),
    "render.irradiance_basis_derivative": ("reference.render", "irradiance_basis_derivative", "scale",
                                           ["test_render.py"]),
    "render.projection_jacobian": ("reference.render", "Camera.projection_jacobian", "scale", ["test_render.py"]),
    "render.jacobian_x": ("reference.render", "Renderer.jacobians", "scale:x", ["test_render.py"]),
    "render.jacobian_albedo": ("reference.render", "Renderer.jacobians", "scale:albedo", ["test_render.py"]),
    "render.jacobian_gamma": ("reference.render", "Renderer.jacobians", "scale:gamma", ["test_render.py"]),
    "render.colours_light_jacobian": ("reference.render", "colours_light_jacobian", "scale", ["test_render.py"]),
    "fitting.geometry_jacobian": ("reference.fitting", "geometry_objective", "objective:1", ["test_fitting.py"]),
    "fitting.curves_jacobian": ("reference.fitting", "curves_objective", "objective:1", ["test_fitting.py"]),
    "fitting.shading_jacobian": ("reference.fitting", "shading_objective", "objective:1", ["test_fitting.py"]),
    "fitting.temporal_jacobian": ("reference.fitting", "temporal_residual", "scale:1", ["test_fitting.py"]),
}

# rows whose perturbation no test can see, and why (none today)
EQUIVALENT: dict[str, str] = {}

QUICK = ("constitutive.isotropic_stiffness", "tracks.hessian", "collisions.teeth_hessian", "barrier.pt_hessian")


def _scaled(value, key=None):
    import numpy as np
    import scipy.sparse as sp

    def s(v):
        if isinstance(v, (np.ndarray, sp.spmatrix, sp.sparray)) or np.isscalar(v):
            return v * SCALE
        return v

    if key is None:
        if isinstance(value, tuple):
            return tuple(s(v) for v in value)
        if isinstance(value, dict):
            return {k: s(v) for k, v in value.items()}
        return s(value)
    if isinstance(value, tuple):
        return tuple(s(v) if i == int(key) else v for i, v in enumerate(value))
    if isinstance(value, dict):
        return {k: s(v) if k == key else v for k, v in value.items()}
    if key.isdigit():  # a function that returns its value alone when no derivative is asked for
        return s(value) if int(key) == 0 else value
    raise TypeError(f"cannot scale item {key!r} of a {type(value).__name__}")


def _wrap(original, how: str):
    kind, _, key = how.partition(":")
    if kind == "scale":
        def wrapped(*args, **kwargs):
            return _scaled(original(*args, **kwargs), key or None)
    elif kind == "objective":  # an objective factory: scale one of the functions it returns
        def wrapped(*args, **kwargs):
            funcs = list(original(*args, **kwargs))
            inner = funcs[int(key)]
            funcs[int(key)] = lambda *a, **k: _scaled(inner(*a, **k))
            return tuple(funcs)
    else:
        raise ValueError(f"unknown perturbation {how!r}")
    wrapped.__wrapped__ = original
    return wrapped


def apply(name: str) -> None:
    """Perturb the derivative of row ``name`` in this process (everywhere the package refers to it)."""
    module_name, path, how, _ = MUTATIONS[name]
    module = importlib.import_module(module_name)
    owner, attr = module, path
    if "." in path:
        cls, attr = path.split(".")
        owner = getattr(module, cls)
    original = getattr(owner, attr)
    wrapped = _wrap(original, how)
    setattr(owner, attr, wrapped)
    if owner is module:  # also where other modules imported it by name
        for other in list(sys.modules.values()):
            if getattr(other, "__name__", "").startswith("reference") and getattr(other, attr, None) is original:
                setattr(other, attr, wrapped)


def _import_all():
    import pkgutil

    import reference

    for info in pkgutil.iter_modules(reference.__path__):
        if info.name != "__main__":
            importlib.import_module(f"reference.{info.name}")


def run(name: str | None, files=None, timeout: float = 900) -> tuple[bool, float, str]:
    """Run row ``name``'s tests with its mutation (``name=None``: the ``files`` without one);
    ``(caught, seconds, last line of pytest)``.  In this process (``-n 0``): the mutation is
    applied here, and pytest-xdist's workers would not see it."""
    files = [str(HERE / f) for f in (files or MUTATIONS[name][3])]
    mutate = f"mutation._import_all(); mutation.apply({name!r}); " if name else ""
    code = ("import sys; sys.path.insert(0, %r); import mutation; %s"
            "import pytest; sys.exit(pytest.main(%r))") % (str(HERE), mutate, ["-x", "-q", "-p", "no:cacheprovider",
                                                                            "-m", "not slow", "-n", "0"] + files)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                          cwd=HERE.parent)
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.strip()]
    # caught: a test failed on an assertion (not a crash of the wrapper or a collection error)
    caught = proc.returncode == 1 and "AssertionError" in proc.stdout
    return caught, time.perf_counter() - t0, lines[-1] if lines else proc.stderr.strip()[-200:]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="rows to run (default all)")
    parser.add_argument("--quick", action="store_true", help="only the rows of QUICK")
    parser.add_argument("--list", action="store_true", help="list the rows and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, (module, path, how, files) in MUTATIONS.items():
            print(f"{name:40s} {module}.{path} ({how}) -> {', '.join(files)}")
        return 0
    names = args.names or (list(QUICK) if args.quick else list(MUTATIONS))
    unknown = [n for n in names if n not in MUTATIONS]
    if unknown:
        print(f"error: unknown mutation(s) {unknown}; see --list", file=sys.stderr)
        return 2
    # the tests must pass as they are, or a failure says nothing about a mutation
    for files in sorted({tuple(MUTATIONS[n][3]) for n in names}):
        failed, seconds, last = run(None, list(files))
        if failed or "passed" not in last:
            print(f"error: the tests {', '.join(files)} do not pass without a mutation ({last})", file=sys.stderr)
            return 2
    print(f"baseline: the tests of {len(names)} rows pass without mutations")
    caught = 0
    for name in names:
        ok, seconds, last = run(name)
        caught += ok
        status = "caught" if ok else ("equivalent" if name in EQUIVALENT else "MISSED")
        print(f"{status:10s} {name:40s} {seconds:6.1f} s   {last}", flush=True)
    real = [n for n in names if n not in EQUIVALENT]
    print(f"caught {caught} of {len(real)} mutations ({len(names) - len(real)} listed as equivalent)")
    return 0 if caught >= len(real) else 1


if __name__ == "__main__":
    sys.exit(main())
