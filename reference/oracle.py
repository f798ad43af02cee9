"""The oracle: named cases with seeded inputs, golden outputs, and a check of another backend.

A backend is a Python module that implements any subset of :data:`CONTRACT`, each function with
the same name, arguments and output shape as here (plain NumPy arrays in, an array out, float64).
``python -m reference oracle check --backend MODULE`` runs every case whose function the module
has, compares with this package's answer, and prints one row per case; ``oracle dump DIR`` writes
the cases and answers as files (``CASE.npz`` and ``manifest.json``, the same bytes every time),
for backends that cannot import Python; ``oracle check --golden DIR`` checks against such files
instead of this package's live answers, and ``--dtype float32`` hands the backend single-precision
inputs and holds it to the float32 rule below.  Units: cm, kPa (forces kPa cm^2), radians.

The command imports the backend once in a worker process and runs each case there, with a
limit per case (``--timeout``, default :data:`TIMEOUT`): a case that hangs, crashes the process
(a segfault) or ends it (``sys.exit``) is that case's row, ``timeout``, ``crashed`` or
``exited``, and the next case gets a fresh worker.  The exit status is 0 only when at least one
case passed and none failed, raised, timed out, crashed or exited; a backend that implements
none of the chosen cases exits 1 with a line that says so.  A backend or a golden folder that
does not load (an import that raises, a syntax error, a truncated ``.npz`` or ``manifest.json``,
a missing file) is one line naming the file, status 2.  :func:`check` given a backend object
instead of a name calls it in this process, with no limit (the library's own tests).

The contract (shapes: ``V`` surface vertices, ``K`` blendshapes, ``T`` tets or elements, ``N``
flesh vertices, ``M`` muscles; rows of flattened positions ``3 v + axis``):

==========================  ======================================================================  ===============
function                    arguments                                                               returns
==========================  ======================================================================  ===============
``rig_evaluate``            neutral (V,3), deltas (K,V,3), jaw_weights (V,), pivot (3,),            x (V, 3)
                            b (K,), j (6,)  (Eq. 1-2; ``j`` = axis-angle, translation)
``rig_jacobian``            same                                                                    (3V, K + 6)
``energy_density``          F (T,3,3), d (T,3) unit or zero rows, a (T,) in [0, 1],                 (T,)
                            material: the 9 constants of :class:`Material` as floats
``first_piola``             same                                                                    P (T, 3, 3)
``first_piola_derivative``  same; ``[t, i, j, k, l] = dP_ij / dF_kl``                               (T, 3, 3, 3, 3)
``fvm_forces``              X_rest (N,3), tets (T,4), X (N,3), fibre_tets (P,),                     f (N, 3)
                            fibre_dirs (P,3), fibre_muscle (P,), a (M,), material (Eq. 3-4);
                            in the ``*stiffness_per_tet`` cases also stiffness (T,), a
                            factor on each tet's isotropic term (``FVMMesh(stiffness=)``)
``fvm_hessian``             same                                                                    (3N, 3N) dense
``laplacian``               X (N,3), tets (T,4)  (Eq. 10, the P1 stiffness)                         (N, N) dense
``sh_basis``                n (V,3) unit normals                                                    (V, 9)
``tracks_forces``           X (N,3), vertices (n,), M (n,3), k (n,)  (Eq. 5)                        f (N, 3)
``teeth_forces``            X (N,3), centre (3,), radii (3,), vertices (n,), bone 0 or 1,           f (N, 3)
                            pivot (3,), stiffness, j (6,)  (the ellipsoid proxy, moved by
                            ``T(j)`` when ``bone`` is 1)
``teeth_hessian``           same                                                                    (3N, 3N) dense
``bending_forces``          X (N,3), rest (V,3) the first V flesh vertices at rest,                 f (N, 3)
                            triangles (F,3), stiffness D, jaw_weights (V,), pivot (3,),
                            j (6,)  (the skin's thin plate of ``bending``: ``D/2 sum
                            u^T L^T M^-1 L u``, ``u = x - x_ref(j)``)
``bending_hessian``         same                                                                    (3N, 3N) dense
``barrier_energy``          X (N,3), rest (N,3), triangles (F,3) flesh triangles,                   (1,)
                            patch (F,) their patch, obstacle_points (n,3) in the bones'
                            rest frames, obstacle_triangles (m,3) into them,
                            obstacle_patch (m,), obstacle_bone (n,) 0 or 1, pivot (3,),
                            j (6,), dhat, force, rest_fraction  (IPC's barrier between
                            patches, :mod:`contact`: every point-triangle and edge-edge
                            pair of two patches, not both obstacles, within its
                            activation distance; a backend finds its own candidates)
``barrier_forces``          same                                                                    f (N, 3)
``barrier_hessian``         same                                                                    (3N, 3N) dense
``face_solve``              the ``quasistatic_solve`` inputs, the ``barrier_energy``                X (N, 3)
                            inputs but ``X``, and X_start (N,3), a start free of
                            crossings next to the answer (Eq. 6 with the lips' and
                            teeth's contact: the minimiser in X_start's basin, every
                            step cut to its collision-free length; pressed lips have
                            more than one)
``face_dX_da``              same (at the solved state, through the barrier's Hessian)               (3N, M)
``projected_stiffness``     as ``energy_density``: the isotropic part of ``dP/dF`` and              (T, 3, 3, 3, 3)
                            the fibre part, each with its negative eigenvalues (as a
                            symmetric 9 x 9 matrix) set to zero, then summed
``dirichlet_solve``         X (N,3), tets (T,4), fixed (B,), values (B, r)  (Eq. 11:                (N, r)
                            ``L u = 0`` off ``fixed``, ``u = values`` on it)
``curve_lengths``           C (p,3), offsets (M+1,)  (Eq. 8, polyline lengths)                      (M,)
``activations``             L (M,), L0 (M,), L1 (M,)  (Eq. 9, ``s^2 (3 - 2 s)`` of                  (M,)
                            ``s = clip((L0 - L) / (L0 - L1), 0, 1)``)
``quasistatic_solve``       the ``fvm_forces`` mesh (without ``X``), fixed (B,),                    X (N, 3)
                            X_fixed (B,3), track_vertices (n,), track_targets (n,3),
                            track_k (n,)  (Eq. 6: the energy's minimiser with
                            ``X[fixed] = X_fixed``, from the rest shape)
``dX_da``                   same (at the solved state)  (Sec. 7)                                    (3N, M)
``adjoint``                 same, and r (3N,): ``(dX/da)^T r``                                      (M,)
``render_image``            camera {fx, fy, cx, cy, R (3,3), t (3,), width, height},                (H, W, 3)
                            x (V,3), triangles (F,3), albedo (V,3), gamma (9,3)
                            (Eq. 14-15: pinhole, Lambertian, 9 SH coefficients)
``render_depth``            same; camera ``Z`` of the visible surface, 0 off the face               (H, W)
``render_dI_dx``            same; rows ``3 (W row + col) + channel``                                (3HW, 3V) dense
``render_dI_dalbedo``       same                                                                    (3HW, 3V) dense
``render_dI_dgamma``        same; columns ``3 k + channel``                                         (3HW, 27) dense
``pyramid``                 image (H,W,3), levels, sigma  (the Gaussian pyramid of the              (n,)
                            image loss, all levels flattened and stacked)
==========================  ======================================================================  ===============

Some cases are *refusals*: the contract requires the function to raise ``ValueError`` or a
subclass of it (an inverted rest tet, fibre directions that are not unit vectors); a backend
that returns a value there, or raises anything else, fails.

Tolerances are derived per case, not guessed: the difference allowed is
``rtol * max|reference|`` with ``rtol = condition * eps`` for the dtype (``eps = 2.2e-16`` for
float64, ``1.2e-7`` for float32) and a stated ``condition`` per function: how many digits the
formula loses (the number of terms summed and the cancellation in it, measured on the
reference against an independent engine): 1e3 for plain sums (rig, SH, tracks, Laplacian), 1e4
for ``P`` and the forces (invariant chains), 1e5 for ``dP/dF`` and the stiffness (second
derivatives through ``J^(-5/3)``-type factors and the inversion extension).  The solve and its
sensitivities are iterative: their tolerance has a floor, :data:`SOLVE_RTOL`, stated with the
stopping rule (the reference stops its Newton iteration at ``max |f_free| <= 1e-10``
kPa cm^2; a backend that stops at ``1e-8`` or below passes).
"""

from __future__ import annotations

import copy
import fnmatch
import hashlib
import importlib
import importlib.util
import io as _io
import json
import multiprocessing
import os
import signal
import time
import zipfile
from dataclasses import asdict, dataclass, field
from multiprocessing import connection as mp_connection
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError, as_positive

__all__ = ["CONTRACT", "Case", "cases", "reference_output", "dump", "load_case", "check", "Row", "format_rows",
           "verdict", "load_backend", "pytest_check", "TIMEOUT"]

VERSION = "2"  # 2: the lips' paired-plane penalty (lip_forces, lip_hessian) left the contract
EPS = {"float64": float(np.finfo(np.float64).eps), "float32": float(np.finfo(np.float32).eps)}
CONDITION = {"rig_evaluate": 1e3, "rig_jacobian": 1e3, "energy_density": 1e4, "first_piola": 1e4,
             "first_piola_derivative": 1e5, "fvm_forces": 1e4, "fvm_hessian": 1e5, "laplacian": 1e3,
             "sh_basis": 1e3, "tracks_forces": 1e3,
             "teeth_forces": 1e3, "teeth_hessian": 1e3, "bending_forces": 1e4, "bending_hessian": 1e4,
             "projected_stiffness": 1e5, "dirichlet_solve": 1e5,
             "barrier_energy": 1e4, "barrier_forces": 1e5, "barrier_hessian": 1e6,
             "curve_lengths": 1e3, "activations": 1e3, "quasistatic_solve": 1e5, "dX_da": 1e5, "adjoint": 1e5,
             "face_solve": 1e5, "face_dX_da": 1e5,
             "render_image": 1e3, "render_depth": 1e3, "render_dI_dx": 1e5, "render_dI_dalbedo": 1e3,
             "render_dI_dgamma": 1e3, "pyramid": 1e3}
CONTRACT = tuple(CONDITION)
SOLVE_TOL = 1e-10  # the reference's Newton stopping rule, max |f_free| (kPa cm^2)
SOLVE_RTOL = {"quasistatic_solve": 1e-7, "dX_da": 1e-6, "adjoint": 1e-6,  # floors of the iterative ones
              "face_solve": 1e-7, "face_dX_da": 1e-6}
# seconds a backend has for one case (and for its import): the slowest case measured, the JAX
# backend's first barrier case, takes 16 s on two cores (mostly compiling); 300 s leaves room for
# slower machines and backends
TIMEOUT = 300.0
# seconds a worker has to start and import its backend, at least (``--timeout`` when longer): the
# interpreter, NumPy and the backend take under a second alone, and 2-5 s on a loaded two-core
# machine, so a short ``--timeout`` for the cases does not also cut the start short
START_TIMEOUT = 60.0
REFUSAL = "ValueError"  # what a refusal raises: Python's own class for a bad argument value (InputError is one)


@dataclass
class Case:
    name: str
    function: str
    inputs: dict = field(repr=False)
    refuse: bool = False  # the contract requires an exception here
    raises: str = REFUSAL  # with refuse: the exception class required (it or a subclass)

    def tolerance(self, dtype: str = "float64") -> float:
        return max(CONDITION[self.function] * EPS[dtype], SOLVE_RTOL.get(self.function, 0.0))


# ----------------------------------------------------------------------------- the reference side
def _material(values: dict):
    from .constitutive import Material

    return Material(**{k: float(v) for k, v in values.items()})


def _rig(inputs):
    from .rig import Rig

    return Rig(inputs["neutral"], inputs["deltas"], inputs["pivot"], inputs["jaw_weights"])


def _fvm(inputs):
    from .fvm import FVMMesh

    return FVMMesh(inputs["X_rest"], inputs["tets"], inputs["fibre_tets"], inputs["fibre_dirs"],
                   inputs["fibre_muscle"], len(inputs["a"]), _material(inputs["material"]), inputs.get("stiffness"))


def _problem(i, contact: bool = False):
    """The quasistatic problem of a case: its mesh, tracks and fixed vertices, and (``contact``)
    its barrier; with its inputs."""
    from .energy import Inputs
    from .fvm import FleshTerm
    from .quasistatics import QuasistaticProblem
    from .tracks import Tracks, TrackTerm

    fvm = _fvm(i)
    offsets = np.arange(len(i["track_vertices"]) + 1)  # one "muscle" per tracked vertex
    tracks = Tracks(offsets, i["track_vertices"], i["track_k"], fvm.N)
    terms = [FleshTerm(fvm), TrackTerm(tracks)] + ([_barrier(i)] if contact else [])
    q = Inputs(i["X_fixed"], i["a"], i["track_targets"], i.get("j", np.zeros(6)))
    return QuasistaticProblem(terms, i["fixed"], fvm.X_rest), q


_SOLVED: dict = {}  # answers by the hash of their inputs (a pure function's memo: same inputs, same X)


def _inputs_hash(i: dict) -> str:
    h = hashlib.sha256()
    for k, v in sorted(_flatten(i).items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v).tobytes())
    return h.hexdigest()


def _solved(i):
    problem, q = _problem(i)
    key = _inputs_hash({k: v for k, v in i.items() if k != "r"})
    if key not in _SOLVED:
        result = problem.solve(q, tol=SOLVE_TOL, max_iter=100, psd="adaptive")
        _SOLVED.clear()
        _SOLVED[key] = result.X
    return problem, q, _SOLVED[key].copy()


def _dX_da(i, solved=None):
    """Implicit differentiation of ``f(X, a) = 0`` on the free vertices: ``H_UU dX_U = df_U/da``
    (at the state of ``solved``: the plain solve's, or the face's with contact)."""
    from .linalg import SPDSolver

    problem, q, X = (solved or _solved)(i)
    U = problem.free_dofs
    H = problem.hessian(X, q)[U][:, U]
    out = np.zeros((3 * problem.N, len(i["a"])))
    out[U] = SPDSolver(H).solve(problem.force_derivatives(X, q)["a"][U])
    return out


def _X(i) -> np.ndarray:
    return np.asarray(i["X"], dtype=float)


def _jaw(i):
    """The inputs of a case that reads only the jaw (its ``"j"``, zero where it has none)."""
    from .energy import Inputs

    return Inputs(j=i.get("j", np.zeros(6)))


def _renderer(i):
    from .render import Camera, Renderer

    c = i["camera"]
    camera = Camera(float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), c["R"], c["t"],
                    int(c["width"]), int(c["height"]))
    renderer = Renderer(camera, i["triangles"], len(i["x"]))
    return renderer, renderer.render(i["x"], i["albedo"], i["gamma"])


def _render_jacobian(i, wrt):
    renderer, r = _renderer(i)
    return renderer.jacobians(r, wrt=(wrt,))[wrt].toarray()


def _projected_stiffness(F, d, a, material):
    from . import constitutive

    m = _material(material)
    F, d, a = (np.asarray(v, dtype=float) for v in (F, d, a))
    out = constitutive.isotropic_stiffness_psd(F, m)
    has = np.linalg.norm(d, axis=1) > 0
    out[has] += constitutive.fibre_stiffness_psd(F[has], d[has], a[has], m)
    return out


def _barrier(i):
    """The barrier contact of a case: its flesh patches and its obstacles, grouped by label."""
    from .contact import BarrierContact, Obstacle

    tri, patch = np.asarray(i["triangles"], np.int64), np.asarray(i["patch"])
    points, otri = np.asarray(i["obstacle_points"], float), np.asarray(i["obstacle_triangles"], np.int64)
    obstacles = []
    for label in np.unique(i["obstacle_patch"]):
        t = otri[np.asarray(i["obstacle_patch"]) == label]
        used = np.unique(t)
        local = np.full(len(points), -1)
        local[used] = np.arange(len(used))
        obstacles.append(Obstacle(points[used], local[t], int(np.asarray(i["obstacle_bone"])[used[0]])))
    term = BarrierContact([tri[patch == k] for k in np.unique(patch)], len(i["rest"]), i["rest"], obstacles,
                          i["pivot"], float(i["dhat"]), float(i["force"]), float(i["rest_fraction"]))
    return term


def _face_solved(i):
    """The face case's problem with its contact, its inputs, and its answer from ``X_start``."""
    problem, q = _problem(i, contact=True)
    key = _inputs_hash(i)
    if key not in _SOLVED:
        result = problem.solve(q, X0=i["X_start"], tol=SOLVE_TOL, max_iter=100)
        _SOLVED.clear()
        _SOLVED[key] = result.X
    return problem, q, _SOLVED[key].copy()


def _teeth(i):
    from .collisions import TeethProxy

    return TeethProxy(i["centre"], i["radii"], i["vertices"], int(i["bone"]), i["pivot"], float(i["stiffness"]))


def _reference_functions() -> dict[str, Callable]:
    from . import activation, muscles, poisson, render
    from . import constitutive
    from .pyramid import GaussianPyramid
    from .tracks import Tracks

    def tracks_forces(X, vertices, M, k):
        offsets = np.arange(len(vertices) + 1)  # one "muscle" per tracked vertex: any stiffness per vertex
        return Tracks(offsets, vertices, k, len(X)).forces(X, M)

    def plate(X, rest, triangles, stiffness, jaw_weights, pivot, j):
        from .bending import SkinBending

        return SkinBending(rest, triangles, float(stiffness), len(X), jaw_weights, pivot)

    return {
        "bending_forces": lambda **i: plate(**i).forces(_X(i), _jaw(i)),
        "bending_hessian": lambda **i: plate(**i).hessian(_X(i), _jaw(i)).toarray(),
        "rig_evaluate": lambda **i: _rig(i).evaluate(i["b"], i["j"]),
        "rig_jacobian": lambda **i: _rig(i).jacobian(i["b"], i["j"]),
        "energy_density": lambda F, d, a, material: constitutive.energy_density(F, d, a, _material(material)),
        "first_piola": lambda F, d, a, material: constitutive.first_piola(F, d, a, _material(material)),
        "first_piola_derivative": lambda F, d, a, material: constitutive.first_piola_derivative(F, d, a,
                                                                                                 _material(material)),
        "fvm_forces": lambda **i: _fvm(i).forces(i["X"], i["a"]),
        "fvm_hessian": lambda **i: _fvm(i).hessian(i["X"], i["a"]).toarray(),
        "laplacian": lambda X, tets: poisson.laplacian(X, tets).toarray(),
        "sh_basis": lambda n: render.sh_basis(n),
        "tracks_forces": tracks_forces,
        "teeth_forces": lambda **i: _teeth(i).forces(_X(i), _jaw(i)),
        "teeth_hessian": lambda **i: _teeth(i).hessian(_X(i), _jaw(i)).toarray(),
        "projected_stiffness": _projected_stiffness,
        "dirichlet_solve": lambda X, tets, fixed, values: poisson.DirichletSolver(
            poisson.laplacian(X, tets), fixed).solve(values),
        "curve_lengths": lambda C, offsets: muscles.curve_lengths(np.asarray(C, float), offsets),
        "activations": lambda L, L0, L1: activation.activation(L, L0, L1, "smooth"),
        "barrier_energy": lambda **i: np.array([_barrier(i).energy(_X(i), _jaw(i))]),
        "barrier_forces": lambda **i: _barrier(i).forces(_X(i), _jaw(i)),
        "barrier_hessian": lambda **i: _barrier(i).hessian(_X(i), _jaw(i)).toarray(),
        "face_solve": lambda **i: _face_solved(i)[2],
        "face_dX_da": lambda **i: _dX_da(i, _face_solved),
        "quasistatic_solve": lambda **i: _solved(i)[2],
        "dX_da": lambda **i: _dX_da(i),
        "adjoint": lambda **i: _dX_da(i).T @ np.asarray(i["r"], dtype=float),
        "render_image": lambda **i: _renderer(i)[1].image,
        "render_depth": lambda **i: (lambda r: np.where(r.covered, r.raster.depth, 0.0))(_renderer(i)[1]),
        "render_dI_dx": lambda **i: _render_jacobian(i, "x"),
        "render_dI_dalbedo": lambda **i: _render_jacobian(i, "albedo"),
        "render_dI_dgamma": lambda **i: _render_jacobian(i, "gamma"),
        "pyramid": lambda image, levels, sigma: (lambda P: P.stack(P.apply(image)))(
            GaussianPyramid(image.shape[0], image.shape[1], int(levels), float(sigma))),
    }


def reference_output(case: Case) -> np.ndarray:
    return np.asarray(_reference_functions()[case.function](**case.inputs), dtype=float)


# ----------------------------------------------------------------------------- the cases
def _F_states(rng, T: int) -> np.ndarray:
    """Deformation gradients that exercise every branch: near rest, compressed, stretched past
    the active curve's kinks (0.6, 1.4) and the passive blend, rotated, and flattened or inverted
    (in the energy's extension below ``j_min``)."""
    F = np.eye(3) + 0.15 * rng.standard_normal((T, 3, 3))
    F[: T // 6] = np.eye(3) * [0.55, 1.2, 1.3] + 0.02 * rng.standard_normal((T // 6, 3, 3))  # fibre at 0.55
    F[T // 6: T // 3] = np.eye(3) * [1.45, 0.9, 0.85] + 0.02 * rng.standard_normal((T // 3 - T // 6, 3, 3))
    F[T // 3: T // 2] = np.eye(3) * [0.3, 0.5, 0.9] + 0.02 * rng.standard_normal((T // 2 - T // 3, 3, 3))  # J 0.14
    k = slice(T // 2, T // 2 + T // 8)
    F[k] = np.eye(3) * [-0.2, 0.9, 1.0] + 0.02 * rng.standard_normal(F[k].shape)  # inverted
    return F


def _constitutive_inputs(seed: int, T: int = 48) -> dict:
    from .constitutive import Material

    rng = np.random.default_rng(seed)
    d = rng.standard_normal((T, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[: T // 2, :] = [1.0, 0.0, 0.0]  # the first half stretched or compressed along the fibre
    d[-3:] = 0.0  # tets without fibres
    return {"F": _F_states(rng, T), "d": d, "a": rng.uniform(0, 1, T),
            "material": {k: float(v) for k, v in asdict(Material()).items()}}


def _tiny():
    from . import anatomy, io

    model = io.load_default("tiny")
    return model, anatomy.Anatomy.from_model(model)


_CASES: list = []  # the cases, built once per process (fixed seeds and models); each call gets copies


def cases() -> list[Case]:
    """Every case, built from seeds and the tiny and small models (the same arrays every call,
    each call its own copies: 3 s to build, so built once per process)."""
    if not _CASES:
        _CASES.extend(_build_cases())
    return [Case(c.name, c.function, copy.deepcopy(c.inputs), c.refuse, c.raises) for c in _CASES]


def _build_cases() -> list[Case]:
    from . import io
    from .geometry import vertex_normals
    from .rig import Rig

    model, anat = _tiny()
    rig = Rig.from_model(model)
    out = []
    rng = np.random.default_rng(1)
    base = {"neutral": rig.neutral, "deltas": rig.deltas, "jaw_weights": rig.jaw_weights, "pivot": rig.jaw_pivot}
    for label, j in (("rest_jaw", np.zeros(6)), ("jaw_30deg", np.array([0.52, 0.05, -0.03, 0.1, -0.2, 0.3]))):
        b = rng.uniform(-0.2, 1.0, rig.n_shapes)
        for fn in ("rig_evaluate", "rig_jacobian"):
            out.append(Case(f"{fn}/tiny_{label}", fn, {**base, "b": b, "j": j}))
    for seed in (0, 1):
        for fn in ("energy_density", "first_piola", "first_piola_derivative"):
            out.append(Case(f"{fn}/states_{seed}", fn, _constitutive_inputs(seed)))
    d = anat.muscles
    X = anat.X + 0.03 * np.sin(anat.X @ rng.standard_normal((3, 3)))
    mesh = {"X_rest": anat.X, "tets": anat.tets, "X": X, "fibre_tets": d.tets,
            "fibre_dirs": d.fibres, "fibre_muscle": d.tet_muscle,
            "a": rng.uniform(0, 1, len(d.names)), "material": _constitutive_inputs(0)["material"]}
    for fn in ("fvm_forces", "fvm_hessian"):
        out.append(Case(f"{fn}/tiny_deformed", fn, mesh))
    layered = dict(mesh, stiffness=np.random.default_rng(7).uniform(1.0, 30.0, len(anat.tets)))  # a skin layer's
    for fn in ("fvm_forces", "fvm_hessian"):
        out.append(Case(f"{fn}/tiny_stiffness_per_tet", fn, layered))
    out.append(Case("laplacian/tiny", "laplacian", {"X": anat.X, "tets": anat.tets}))
    out.append(Case("sh_basis/tiny_normals", "sh_basis", {"n": vertex_normals(model.neutral, model.triangles)}))
    v = np.unique(d.vertices)
    out.append(Case("tracks_forces/tiny", "tracks_forces",
                    {"X": X, "vertices": v, "M": X[v] + 0.05 * rng.standard_normal((len(v), 3)),
                     "k": rng.uniform(5, 30, len(v))}))
    out += _more_cases(model, anat, rig, mesh, v, np.random.default_rng(2))
    # the small model, for the functions whose cost grows only linearly with it
    small = io.load_default("small")
    rs = Rig.from_model(small)
    b = rng.uniform(-0.2, 1.0, rs.n_shapes)
    j = np.array([0.3, -0.1, 0.05, 0.05, 0.1, 0.2])
    base = {"neutral": rs.neutral, "deltas": rs.deltas, "jaw_weights": rs.jaw_weights, "pivot": rs.jaw_pivot}
    for fn in ("rig_evaluate", "rig_jacobian"):
        out.append(Case(f"{fn}/small_jaw_turned", fn, {**base, "b": b, "j": j}))
    out.append(Case("sh_basis/small_normals", "sh_basis", {"n": vertex_normals(rs.evaluate(b, j), small.triangles)}))
    return out


def _teeth_inputs(rng, bone: int) -> dict:
    """Points inside, on and outside an ellipsoid carried by the cranium or by a jaw at 30 degrees."""
    from .rig import jaw_transform

    j = np.array([0.52, 0.05, -0.03, 0.1, -0.2, 0.3]) if bone else np.zeros(6)
    pivot = np.array([0.0, 1.0, -2.0])
    y = rng.standard_normal((40, 3)) * [0.9, 0.6, 0.7] + [0.2, -0.1, 0.1]  # in the bone's rest frame
    R, t = jaw_transform(j, pivot)
    return {"X": y @ R.T + t, "centre": np.array([0.1, -0.2, 0.0]), "radii": np.array([1.0, 0.6, 0.8]),
            "vertices": np.arange(0, 40, 2), "bone": np.int64(bone), "pivot": pivot, "stiffness": 200.0, "j": j}


def _more_cases(model, anat, rig, mesh, track_vertices, rng) -> list[Case]:
    """Contacts with the teeth, the projected stiffness, Dirichlet solve, curves and activations,
    the quasistatic solve and its sensitivities, the renderer and the pyramid, and refusals."""
    from .render import Camera, default_light

    out = []
    for label, bone in (("cranium", 0), ("jaw_30deg", 1)):
        for fn in ("teeth_forces", "teeth_hessian"):
            out.append(Case(f"{fn}/{label}", fn, _teeth_inputs(np.random.default_rng(5 + bone), bone)))
    for seed in (0, 1):
        out.append(Case(f"projected_stiffness/states_{seed}", "projected_stiffness", _constitutive_inputs(seed)))
    V = anat.n_skin
    # the skin's plate: the skin bent at the scale of its edges, the jaw turned and pushed
    plate = {"X": mesh["X"], "rest": anat.X[:V], "triangles": anat.skin_triangles(), "stiffness": 0.3,
             "jaw_weights": rig.jaw_weights, "pivot": rig.jaw_pivot, "j": np.array([0.2, 0.03, -0.02, 0.0, 0.01, 0.05])}
    for fn in ("bending_forces", "bending_hessian"):
        out.append(Case(f"{fn}/tiny_jaw_turned", fn, plate))

    values = np.stack([np.sin(anat.X[:V, 0]), anat.X[:V, 1] * anat.X[:V, 2], np.ones(V)], axis=1)
    out.append(Case("dirichlet_solve/tiny_skin_fixed", "dirichlet_solve",
                    {"X": anat.X, "tets": anat.tets, "fixed": np.arange(V), "values": values}))
    C = np.cumsum(rng.standard_normal((15, 3)), axis=0)
    out.append(Case("curve_lengths/three_curves", "curve_lengths", {"C": C, "offsets": np.array([0, 5, 9, 15])}))
    L0, L1 = np.full(12, 2.0), np.full(12, 1.2)
    out.append(Case("activations/every_band", "activations",
                    {"L": np.linspace(1.0, 2.2, 12), "L0": L0, "L1": L1}))
    # the solve: bones moved (the jaw opened 0.15 rad), muscles active, tracks pulling
    fixed = anat.constrained
    Xf = anat.constrained_positions(np.array([0.15, 0.0, 0.0, 0.0, 0.0, 0.0]))  # each by its share of the jaw
    tv = track_vertices[::3]
    solve = {k: mesh[k] for k in ("X_rest", "tets", "fibre_tets", "fibre_dirs", "fibre_muscle", "material")}
    solve.update({"a": rng.uniform(0.2, 0.8, len(mesh["a"])), "fixed": fixed, "X_fixed": Xf, "track_vertices": tv,
                  "track_targets": anat.X[tv] + 0.03 * rng.standard_normal((len(tv), 3)),
                  "track_k": np.full(len(tv), 10.0)})
    out.append(Case("quasistatic_solve/tiny_jaw_open", "quasistatic_solve", solve))
    out.append(Case("dX_da/tiny_jaw_open", "dX_da", solve))
    out.append(Case("adjoint/tiny_jaw_open", "adjoint", {**solve, "r": rng.standard_normal(3 * len(anat.X))}))
    out += _contact_cases(model, anat, rig, solve)
    cam = Camera.facing(model.neutral, width=32, height=24)
    render = {"camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "R": cam.R, "t": cam.t,
                         "width": np.int64(cam.width), "height": np.int64(cam.height)},
              "x": rig.evaluate(rng.uniform(0, 0.6, rig.n_shapes), np.zeros(6)), "triangles": model.triangles,
              "albedo": 0.5 + 0.3 * rng.uniform(size=(len(model.neutral), 3)), "gamma": default_light()}
    for fn in ("render_image", "render_depth", "render_dI_dx", "render_dI_dalbedo", "render_dI_dgamma"):
        out.append(Case(f"{fn}/tiny_32x24", fn, render))
    out.append(Case("pyramid/random_24x32", "pyramid",
                    {"image": rng.uniform(size=(24, 32, 3)), "levels": np.int64(3), "sigma": 2.0 / 3.0}))
    # refusals: an inverted rest tet; fibre directions that are not unit vectors
    flipped = dict(mesh, tets=mesh["tets"].copy())
    flipped["tets"][7] = flipped["tets"][7][[0, 2, 1, 3]]
    out.append(Case("fvm_forces/refuse_inverted_rest_tet", "fvm_forces", flipped, refuse=True))
    long_fibres = _constitutive_inputs(0)
    long_fibres["d"] = 2.0 * long_fibres["d"]
    out.append(Case("energy_density/refuse_fibre_not_unit", "energy_density", long_fibres, refuse=True))
    return out


_CONTACT_STATE: dict = {}  # the tiny face's pressed lips, solved once per process (fixed inputs)


def _sheets() -> dict:
    """Two sheets of flesh triangles pressed together over a third, carried by a jaw turned a
    little: point-triangle and edge-edge pairs of every kind, some pairs close at rest."""
    rng = np.random.default_rng(11)

    def grid(n, z, offset=0):
        g = np.linspace(0, 1, n)
        P = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
        i = np.arange(n * n).reshape(n, n)
        a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
        return np.column_stack([P, np.full(n * n, z)]), np.vstack([np.column_stack([a, b, c]),
                                                                   np.column_stack([a, c, d])]) + offset

    P1, T1 = grid(5, 0.0)
    P2, T2 = grid(4, 0.15, 25)
    rest = np.vstack([P1, P2])
    X = rest.copy()
    X[25:, 2] -= 0.08
    X += rng.normal(scale=0.01, size=X.shape)
    P3, T3 = grid(3, -0.06)
    return {"X": X, "rest": rest, "triangles": np.vstack([T1, T2]), "patch": np.repeat([0, 1], [len(T1), len(T2)]),
            "obstacle_points": P3, "obstacle_triangles": T3, "obstacle_patch": np.zeros(len(T3), np.int64),
            "obstacle_bone": np.ones(len(P3), np.int64), "pivot": np.array([0.5, 0.5, -2.0]),
            "j": np.array([0.01, 0.01, 0.0, 0.0, 0.0, 0.01]), "dhat": 0.1, "force": 1.0, "rest_fraction": 0.5}


def _contact_cases(model, anat, rig, solve) -> list[Case]:
    """The barrier on sheets and on the tiny face's pressed lips (with the teeth's surfaces), and
    the whole face's solve with contact and its sensitivities."""
    from .quasistatics import MuscleSimulation

    out = [Case(f"{fn}/sheets", fn, _sheets()) for fn in ("barrier_energy", "barrier_forces", "barrier_hessian")]
    sim = MuscleSimulation.from_model(model, anat)
    term = sim.contacts.barrier
    n = term.n_flesh
    flesh_patch = term.patch[term.faces[:, 0]]
    lips = term.bone[term.faces[:, 0]] < 0
    surface = {"rest": anat.X, "triangles": term.flesh[term.faces[lips]], "patch": flesh_patch[lips],
               "obstacle_points": term._obstacle_rest, "obstacle_triangles": term.faces[~lips] - n,
               "obstacle_patch": flesh_patch[~lips], "obstacle_bone": term.bone[n:], "pivot": term.pivot,
               "dhat": term.dhat, "force": term.force, "rest_fraction": term.rest_fraction}
    j = np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0])
    b = rig.weights(AU24=2.0, AU17=1.0)  # the lips pressed, the jaw open a little
    if "pressed" not in _CONTACT_STATE:  # a solve of fixed inputs: the same X every time, made once
        _CONTACT_STATE["pressed"] = sim.solve(b, j, tol=1e-10).X
    pressed_X = _CONTACT_STATE["pressed"].copy()
    # the surface alone (its vertices renumbered), so that the dense Hessian is small
    on = term.flesh
    local = np.full(len(anat.X), -1)
    local[on] = np.arange(len(on))
    alone = {**surface, "rest": anat.X[on], "triangles": local[surface["triangles"]], "X": pressed_X[on], "j": j}
    out += [Case(f"{fn}/tiny_pressed_lips", fn, alone)
            for fn in ("barrier_energy", "barrier_forces", "barrier_hessian")]
    # the face: flesh, tracks and contact, the same pose.  Pressed lips have more than one balance
    # (a vertex of one lip can settle on either side of a ridge of the other's facets), so the
    # case asks for the one next to its start: the simulation's answer moved by a smooth 0.1 mm
    # field (cut where it would cross), from which Newton's basin leads back to it
    q = sim.inputs(b, j)
    wave = 0.01 * np.sin(anat.X @ np.random.default_rng(4).standard_normal((3, 3)))
    wave[sim.problem.constrained] = 0.0
    start = pressed_X + term.max_step(pressed_X, wave, q) * wave
    face = {**solve, **surface, "j": j, "a": q.a, "X_fixed": q.X_C, "X_start": start,
            "track_vertices": sim.tracks.vertices, "track_targets": q.M,
            "track_k": sim.tracks.k_point}
    return out + [Case(f"{fn}/tiny_lips_in_contact", fn, face) for fn in ("face_solve", "face_dX_da")]


def _matches(pattern: str | None, name: str, function: str) -> bool:
    """Whether a case is chosen by ``pattern``: globs over case or function names, separated by commas."""
    if not pattern:
        return True
    return any(fnmatch.fnmatch(name, g) or fnmatch.fnmatch(function, g) for g in pattern.split(",") if g)


def select(pattern: str | None) -> list[Case]:
    all_cases = cases()
    chosen = [c for c in all_cases if _matches(pattern, c.name, c.function)]
    if not chosen:
        raise InputError(f"--cases: no case matches {pattern!r}; the cases are {', '.join(c.name for c in all_cases)}")
    return chosen


# ----------------------------------------------------------------------------- golden files
def _npz_bytes(arrays: dict) -> bytes:
    """An npz archive whose bytes depend only on the arrays (fixed order and timestamps)."""
    buf = _io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for key in sorted(arrays):
            a = _io.BytesIO()
            np.lib.format.write_array(a, np.array(arrays[key], order="C"), allow_pickle=False)  # 0-d stays 0-d
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def _flat_inputs(case: Case) -> dict:
    return _flatten(case.inputs)


def _flatten(inputs: dict) -> dict:
    """Inputs with their dicts (the material, the camera) spread into ``name.member`` arrays."""
    out = {}
    for k, v in inputs.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": np.asarray(vv) for kk, vv in v.items()})
        else:
            out[k] = np.asarray(v)
    return out


def dump(folder, pattern: str | None = None) -> Path:
    """Write every case (inputs, the reference's output), or those ``pattern`` chooses (as in
    :func:`select`), and ``manifest.json`` into ``folder``."""
    folder = Path(folder)
    chosen = select(pattern)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {"version": VERSION, "dtype": "float64", "cases": []}
    for case in chosen:
        arrays = {f"input.{k}": v for k, v in _flat_inputs(case).items()}
        if not case.refuse:
            arrays["output"] = reference_output(case)
        data = _npz_bytes(arrays)
        name = case.name.replace("/", "__") + ".npz"
        (folder / name).write_bytes(data)
        manifest["cases"].append({
            "case": case.name, "function": case.function, "file": name, "refuse": case.refuse,
            **({"raises": case.raises} if case.refuse else {}),
            "inputs_sha256": {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
                              for k, v in sorted(_flat_inputs(case).items())},
            "rtol": {"float64": case.tolerance("float64"), "float32": case.tolerance("float32")}})
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return folder


def _read_manifest(folder: Path) -> list[dict]:
    """The entries of ``folder/manifest.json``, each checked for the fields the check reads."""
    path = folder / "manifest.json"
    if not path.is_file():
        raise InputError(f"--golden: {folder} holds no manifest.json "
                         "(write one with: python -m reference oracle dump DIR)")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # unreadable, not UTF-8, truncated or not JSON
        raise InputError(f"{path}: not a readable manifest of an oracle dump ({_one_line(err)})") from None
    entries = manifest.get("cases") if isinstance(manifest, dict) else None
    if not isinstance(entries, list):
        raise InputError(f"{path}: expected an object with a list 'cases' (a manifest of an oracle dump)")
    for k, e in enumerate(entries):
        if not isinstance(e, dict) or not all(isinstance(e.get(f), str) for f in ("case", "function", "file")):
            raise InputError(f"{path}: cases[{k}] needs the strings 'case', 'function' and 'file'")
        if e["function"] not in CONDITION:
            raise InputError(f"{path}: cases[{k}]: {e['function']!r} is not a function of the contract")
    return entries


def load_case(path) -> tuple[Case, np.ndarray | None]:
    """A case and its golden output (None for a refusal) from a file of :func:`dump`.

    A missing, truncated or foreign file, and a manifest that does not list it, raise
    :class:`InputError` naming the file."""
    path = Path(path)
    entry = next((e for e in _read_manifest(path.parent) if e["file"] == path.name), None)
    if entry is None:
        raise InputError(f"{path}: not a file of an oracle dump (no manifest.json entry for it)")
    if not path.is_file():
        raise InputError(f"{path}: no such file (listed in {path.parent / 'manifest.json'})")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {key: z[key] for key in z.files}
    except Exception as err:  # noqa: BLE001 - zipfile, zlib and NumPy's format each raise their own
        raise InputError(f"{path}: not a readable npz archive of an oracle dump "
                         f"({type(err).__name__}: {_one_line(err)})") from None
    refuse = bool(entry.get("refuse", False))
    output = arrays.get("output")
    if output is None and not refuse:
        raise InputError(f"{path}: no 'output' array (every case but a refusal stores its answer)")
    inputs: dict = {}
    for key, value in arrays.items():
        if not key.startswith("input."):
            continue
        name, _, member = key[len("input."):].partition(".")
        if member:  # a dict (the material, the camera): its scalars as Python numbers again
            inputs.setdefault(name, {})[member] = value.item() if value.ndim == 0 else value
        else:
            inputs[name] = value
    return Case(entry["case"], entry["function"], inputs, refuse, str(entry.get("raises", REFUSAL))), output


# ----------------------------------------------------------------------------- checking a backend
STATUSES = ("pass", "FAIL", "error", "timeout", "crashed", "exited", "skip")


@dataclass
class Row:
    case: str
    status: str  # one of STATUSES
    max_abs: float = float("nan")
    max_rel: float = float("nan")
    tol: float = float("nan")
    backend_s: float = float("nan")
    reference_s: float = float("nan")
    note: str = ""


def _cast(value, dtype):
    """A case input for the backend: a fresh copy, floating arrays in ``dtype``."""
    if isinstance(value, dict):
        return {k: _cast(v, dtype) for k, v in value.items()}
    if isinstance(value, (float, int)):
        return value  # constants (the material's, a stiffness) stay Python numbers
    a = np.array(value)
    return a.astype(dtype) if a.dtype.kind == "f" else a


def _golden_cases(folder, pattern):
    folder = Path(folder)
    chosen = [e for e in _read_manifest(folder) if _matches(pattern, e["case"], e["function"])]
    if not chosen:
        raise InputError(f"--cases: no case of {folder} matches {pattern!r}")
    return [load_case(folder / e["file"]) for e in chosen]


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _call(fn, inputs: dict) -> tuple:
    """What ``fn(**inputs)`` did: ``("value", array, seconds)``, ``("raised", class name, the
    names of its classes, message, seconds)`` or ``("objects", note, seconds)`` for an answer
    that is not an array of numbers."""
    t0 = time.perf_counter()
    try:
        got = np.asarray(fn(**inputs))
    except Exception as err:  # noqa: BLE001 - a backend's failure is a row, not a traceback
        return ("raised", type(err).__name__, [c.__name__ for c in type(err).__mro__], _one_line(err),
                time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    if got.dtype.hasobject:  # Python objects: not an answer, and maybe not picklable back
        return ("objects", f"dtype {got.dtype}, shape {got.shape}: not an array of numbers", seconds)
    return ("value", got, seconds)


class _InProcess:
    """A backend object called in this process (the library's own tests: no start-up cost, but
    a hang or a crash of the backend is this process's)."""

    def __init__(self, backend):
        self.backend, self.pending = backend, None

    def has(self, function: str) -> bool:
        return getattr(self.backend, function, None) is not None

    def submit(self, function: str, inputs: dict) -> None:
        self.pending = (getattr(self.backend, function), inputs)

    def result(self) -> tuple:
        fn, inputs = self.pending
        return _call(fn, inputs)

    def close(self, kill: bool = False) -> None:
        pass


# The worker's BLAS threads: half the cores (the other half computes the reference's answer at the
# same time); a variable the caller set is kept.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
                     "NUMEXPR_NUM_THREADS")


def _packed(outcome: tuple) -> tuple:
    """An answer for the pipe: a mostly-zero array (a dense Hessian: 150 MB, 3% non-zero on the
    tiny face) as its non-zero entries, the rest as it is."""
    if outcome[0] == "value" and outcome[1].size > 100_000:
        got = outcome[1]
        at = np.flatnonzero(got)  # NaN and inf are non-zero: they travel too
        if len(at) < got.size // 4:
            return ("sparse", got.shape, got.dtype.str, at, got.ravel()[at], outcome[2])
    return outcome


def _unpacked(outcome: tuple) -> tuple:
    if outcome[0] != "sparse":
        return outcome
    _, shape, dtype, at, values, seconds = outcome
    got = np.zeros(shape, dtype=np.dtype(dtype))
    got.ravel()[at] = values
    return ("value", got, seconds)


def _serve(conn, spec: str) -> None:
    """The worker's loop: import the backend once, report the contract's functions it has, then
    answer each ``(function, inputs)`` with :func:`_call`'s outcome until ``None`` or the pipe
    closes.  A backend that exits or crashes ends this process, which the parent sees."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it stops this worker
    conn.send(("importing",))
    try:
        backend = load_backend(spec)
        names = [n for n in CONTRACT if getattr(backend, n, None) is not None]
    except Exception as err:  # noqa: BLE001 - any failure to import is one line in the parent
        conn.send(("load_error", _one_line(err)))
        return
    conn.send(("ready", names))
    while True:
        try:
            message = conn.recv()
        except EOFError:
            return
        if message is None:
            return
        function, inputs = message
        conn.send(_packed(_call(getattr(backend, function), inputs)))


class _Harness:
    """A backend imported once in a worker process, fed the cases one at a time over a pipe.

    The worker is a fresh interpreter from multiprocessing's ``spawn`` context: it shares no
    memory, threads or memo with this process (``fork`` would hand it the reference's memo of
    solves, so a backend that is the reference would pass its solves by reading ours, and forking
    a process that runs BLAS threads is unsafe), and spawn works on every platform.  Its start
    (under a second: the interpreter, NumPy and the backend's import, made while this process
    builds the cases) is paid once, and again only after a case timed out, crashed or exited,
    when the worker is stopped and the next case gets a fresh one.  As with any use of spawn, a
    script that calls :func:`check` with a backend's name needs an ``if __name__ == "__main__":``
    guard (spawn imports the script again in the worker)."""

    def __init__(self, spec: str, timeout: float):
        self.spec, self.timeout = spec, timeout
        if spec.endswith(".py") and not Path(spec).is_file():
            raise InputError(f"--backend: no file {spec}")
        self.process, self.names = None, None
        self._start()

    def _start(self) -> None:
        """Launch a worker (it imports the backend while this process goes on)."""
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, self.spec), name="oracle-backend")
        threads = str(max(1, (os.cpu_count() or 2) // 2))
        saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
        try:  # the worker reads its environment when it starts: the caps are set for its start only
            for k in _THREAD_VARIABLES:
                os.environ.setdefault(k, threads)
            self.process.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
        child.close()
        self.started, self.ready = time.perf_counter(), False

    def _wait_ready(self) -> None:
        """Wait for the worker's import of the backend; its failure is an InputError naming it."""
        limit = max(self.timeout, START_TIMEOUT)
        deadline, imported = self.started + limit, False
        while not self.ready:
            reply = self._wait(deadline, limit)
            if reply[0] == "importing":
                imported = True
            elif reply[0] == "ready":
                self.ready = True
                self.names = self.names or set(reply[1])
            else:
                self.close(kill=True)
                if reply[0] == "load_error":
                    raise InputError(reply[1])
                where = ("while it was being imported" if imported else "before it could import the backend (a "
                         "script that calls oracle.check with a backend's name needs an "
                         "'if __name__ == \"__main__\":' guard: the worker imports the script again)")
                raise InputError(f"--backend: {self.spec}: {self._describe(reply)[1]} {where}")

    def _wait(self, deadline: float, limit: float | None = None) -> tuple:
        """The worker's next message; ``("timeout", limit)`` past ``deadline`` (``limit``: the seconds
        it had, by default ``timeout``); ``("died", code)``."""
        ready = mp_connection.wait([self.conn, self.process.sentinel], max(0.0, deadline - time.perf_counter()))
        if self.conn in ready:
            try:
                return self.conn.recv()
            except (EOFError, OSError):
                pass  # the pipe closed: the worker is gone
            except Exception as err:  # noqa: BLE001 - an answer that does not unpickle here
                return ("unreadable", _one_line(err))
        elif not ready:
            return ("timeout", self.timeout if limit is None else limit)
        self.process.join(5)
        return ("died", self.process.exitcode)

    @staticmethod
    def _describe(outcome: tuple) -> tuple[str, str]:
        """The status and note of a worker that timed out or died."""
        if outcome[0] == "timeout":
            return "timeout", f"no answer in {outcome[1]:g} s (the worker was stopped)"
        code = outcome[1]
        if code is None:
            return "crashed", "the worker closed its pipe and did not end (stopped)"
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return "crashed", f"the worker died of {name}"
        return "exited", f"the backend ended its process with status {code} (sys.exit or os._exit)"

    def has(self, function: str) -> bool:
        if self.names is None:
            self._wait_ready()
        return function in self.names

    def submit(self, function: str, inputs: dict) -> None:
        if self.process is None:
            self._start()
        self._wait_ready()
        self.sent = time.perf_counter()
        try:
            self.conn.send((function, inputs))
        except OSError:
            pass  # a worker that is gone: the answer below says how

    def result(self) -> tuple:
        outcome = self._wait(self.sent + self.timeout)
        if outcome[0] in ("timeout", "died"):
            self.close(kill=True)
            status, note = self._describe(outcome)
            return ("lost", status, note)
        return _unpacked(outcome)

    def close(self, kill: bool = False) -> None:
        """Stop the worker: asked to end (killed when it does not within 5 s), or killed."""
        if self.process is None:
            return
        if self.process.is_alive() and not kill:
            try:
                self.conn.send(None)
            except OSError:
                pass
            self.process.join(5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5)
        self.conn.close()
        self.process = None


def _grade(case: Case, outcome: tuple, expected, t_ref: float, dtype: str) -> Row:
    """The row of a case from what the backend did and the expected answer."""
    kind = outcome[0]
    if kind == "lost":  # timed out, crashed or exited
        return Row(case.name, outcome[1], reference_s=t_ref, note=outcome[2])
    if kind == "unreadable":
        return Row(case.name, "error", reference_s=t_ref, note=f"its answer could not be read back: {outcome[1]}")
    t_back = outcome[-1]
    if kind == "raised":
        _, name, classes, message, _ = outcome
        if not case.refuse:
            return Row(case.name, "error", backend_s=t_back, reference_s=t_ref, note=f"raised {name}: {message}")
        if case.raises in classes:
            return Row(case.name, "pass", backend_s=t_back, note=f"refused: {name}: {message}")
        return Row(case.name, "FAIL", backend_s=t_back,
                   note=f"raised {name} where the contract requires {case.raises}: {message}")
    if case.refuse:
        return Row(case.name, "FAIL", backend_s=t_back,
                   note=f"returned a value where the contract requires {case.raises}")
    tol = case.tolerance(dtype)
    if kind == "objects":
        return Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref, note=outcome[1])
    got = outcome[1]
    if got.shape != expected.shape:
        return Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                   note=f"shape {got.shape}, expected {expected.shape}")
    if got.dtype.kind != "f":
        return Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                   note=f"dtype {got.dtype}, expected float64 (or float32)")
    if not np.all(np.isfinite(got)):
        return Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                   note=f"{int(np.sum(~np.isfinite(got)))} NaN or inf")
    err = float(np.max(np.abs(got - expected))) if got.size else 0.0
    scale = float(np.max(np.abs(expected))) if expected.size else 0.0
    rel = err / scale if scale > 0 else err
    return Row(case.name, "pass" if rel <= tol else "FAIL", err, rel, tol, t_back, t_ref)


def check(backend, pattern: str | None = None, dtype: str = "float64", golden=None,
          timeout: float = TIMEOUT) -> list[Row]:
    """Run every case ``backend`` implements and compare its answers with the reference's.

    ``backend`` given by name (a module's import name or a path to a ``.py`` file, as the command
    line gives it) is imported once in a worker process (:class:`_Harness`) and each case runs
    there: a case that gets no answer in ``timeout`` seconds, or whose worker dies (a crash, a
    signal, ``sys.exit``), is that case's row (``timeout``, ``crashed``, ``exited``) and the next
    case gets a fresh worker.  The reference's answer is computed here while the worker computes
    the backend's.  ``backend`` given as an object (a module, a class with the contract's
    functions) is called in this process, with no timeout: quicker to start, for the library's
    own tests, but a hang or a crash of the backend is the caller's.

    ``pattern`` is a glob over case or function names (or several, separated by commas).
    ``dtype="float32"`` hands the backend every floating input in single precision and holds its
    answer to the float32 rule (the same condition factors times float32's epsilon).  ``golden``
    (a folder of :func:`dump`) takes the cases and the expected answers from those files instead
    of computing them (for a backend checked against a stated version of the reference)."""
    if dtype not in EPS:
        raise InputError(f"dtype must be one of {', '.join(EPS)}, got {dtype!r}")
    timeout = as_positive("timeout", timeout)
    todo = _golden_cases(golden, pattern) if golden is not None else None  # read before a worker starts
    runner = _Harness(os.fspath(backend), timeout) if isinstance(backend, (str, os.PathLike)) else _InProcess(backend)
    rows = []
    try:
        if todo is None:  # the live cases: built here while the worker imports the backend
            todo = [(c, None) for c in select(pattern)]
        for case, stored in todo:
            if not runner.has(case.function):
                rows.append(Row(case.name, "skip", note=f"{case.function} not implemented"))
                continue
            runner.submit(case.function, {k: _cast(v, dtype) for k, v in case.inputs.items()})
            t0 = time.perf_counter()
            try:
                expected, failure = stored if (golden is not None or case.refuse) else reference_output(case), None
            except Exception as err:  # noqa: BLE001 - the reference's own failure is reported, never hidden
                expected, failure = None, f"the reference raised {type(err).__name__}: {_one_line(err)}"
            t_ref = time.perf_counter() - t0
            outcome = runner.result()
            rows.append(Row(case.name, "error", note=failure) if failure else
                        _grade(case, outcome, expected, t_ref, dtype))
    except BaseException:  # a refusal of the cases, Ctrl-C: the worker is killed, not waited for
        runner.close(kill=True)
        raise
    runner.close()
    return rows


def verdict(rows: list[Row]) -> tuple[int, str]:
    """The exit status of ``oracle check`` (0 only when a case passed and none failed, raised,
    timed out, crashed or exited) and, when it is not 0, one line that says why."""
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    bad = [f"{counts[s]} {s}" for s in STATUSES if s not in ("pass", "skip") and counts[s]]
    if bad:
        return 1, f"{', '.join(bad)} of {len(rows)} cases"
    if not counts["pass"]:
        return 1, (f"no case passed: the backend implements none of the functions of the {len(rows)} cases "
                   "chosen (each is named as in reference.oracle.CONTRACT)")
    return 0, ""


def format_rows(rows: list[Row]) -> str:
    lines = [f"{'case':42s} {'status':7s} {'max abs':>9s} {'max rel':>9s} {'tol':>9s} {'backend':>8s} "
             f"{'reference':>9s}  note"]
    for r in rows:
        lines.append(f"{r.case:42s} {r.status:7s} {r.max_abs:9.2e} {r.max_rel:9.2e} {r.tol:9.2e} "
                     f"{r.backend_s:7.3f}s {r.reference_s:8.3f}s  {r.note}")
    counts = {s: sum(r.status == s for r in rows) for s in STATUSES}
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items() if n or s in ("pass", "FAIL", "error", "skip")))
    return "\n".join(lines)


def load_backend(spec: str):
    """A backend module by import name or by path to a ``.py`` file.  Every way its import can
    fail (no such file or module, a syntax error, an exception the module raises) is an
    :class:`InputError` naming the file or module."""
    try:
        if spec.endswith(".py"):
            path = Path(spec)
            if not path.is_file():
                raise InputError(f"--backend: no file {spec}")
            module_spec = importlib.util.spec_from_file_location(path.stem, path)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
            return module
        return importlib.import_module(spec)
    except InputError:
        raise
    except SyntaxError as err:
        raise InputError(f"--backend: {err.filename or spec}, line {err.lineno}: {err.msg}") from None
    except ImportError as err:
        raise InputError(f"--backend: cannot import {spec!r} ({_one_line(err)})") from None
    except Exception as err:  # noqa: BLE001 - whatever the module's own code raises while it is imported
        raise InputError(f"--backend: importing {spec} raised {type(err).__name__}: {_one_line(err)}") from None


def pytest_check(backend, pattern: str | None = None):
    """A pytest test function checking ``backend``, for another project's suite::

        from reference.oracle import pytest_check
        import my_backend
        test_against_reference = pytest_check(my_backend)

    Each case is one parametrised test; a case the backend does not implement is skipped."""
    import pytest

    names = [c.name for c in select(pattern)]

    @pytest.mark.parametrize("case", names)
    def test(case):
        row = check(backend, case)[0]
        if row.status == "skip":
            pytest.skip(row.note)
        assert row.status == "pass", format_rows([row])

    return test
