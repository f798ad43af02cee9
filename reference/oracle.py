"""The oracle: named cases with seeded inputs, golden outputs, and a check of another backend.

A backend is a Python module that implements any subset of :data:`CONTRACT`, each function with
the same name, arguments and output shape as here (plain NumPy arrays in, an array out, float64).
``python -m reference oracle check --backend MODULE`` runs every case whose function the module
has, compares with this package's answer, and prints one row per case; ``oracle dump DIR`` writes
the cases and answers as files (``CASE.npz`` and ``manifest.json``, the same bytes every time),
for backends that cannot import Python.

The contract (shapes: ``V`` surface vertices, ``K`` blendshapes, ``T`` tets or elements, ``N``
flesh vertices, ``M`` muscles; rows of flattened positions ``3 v + axis``):

=========================  ===========================================================  ==============
function                   arguments                                                    returns
=========================  ===========================================================  ==============
``rig_evaluate``           neutral (V,3), deltas (K,V,3), jaw_weights (V,), pivot (3,),  x (V, 3)
                           b (K,), j (6,)  (Eq. 1-2; ``j`` = axis-angle, translation)
``rig_jacobian``           same                                                         (3V, K + 6)
``energy_density``         F (T,3,3), d (T,3) unit or zero rows, a (T,) in [0, 1],      (T,)
                           material: the 9 constants of :class:`Material` as floats
``first_piola``            same                                                         P (T, 3, 3)
``first_piola_derivative`` same; ``[t, i, j, k, l] = dP_ij / dF_kl``                    (T, 3, 3, 3, 3)
``fvm_forces``             X_rest (N,3), tets (T,4), X (N,3), fibre_tets (P,),           f (N, 3)
                           fibre_dirs (P,3), fibre_muscle (P,), a (M,), material (Eq. 3-4)
``fvm_hessian``            same                                                         (3N, 3N) dense
``laplacian``              X (N,3), tets (T,4)  (Eq. 10, the P1 stiffness)               (N, N) dense
``sh_basis``               n (V,3) unit normals                                         (V, 9)
``tracks_forces``          X (N,3), vertices (n,), M (n,3), k (n,)  (Eq. 5)              f (N, 3)
``lip_forces``             X (N,3), pairs (P,4) rows (p, x0, x1, x2), onset (P,),       f (N, 3)
                           stiffness, delta  (the lip penalty of ``collisions``)
``lip_hessian``            same                                                         (3N, 3N) dense
=========================  ===========================================================  ==============

Tolerances are derived per case, not guessed: the difference allowed is
``rtol * max|reference|`` with ``rtol = condition * eps`` for the dtype (``eps = 2.2e-16`` for
float64, ``1.2e-7`` for float32) and a stated ``condition`` per function: how many digits the
formula loses (the number of terms summed and the cancellation in it, measured on the
reference against an independent engine): 1e3 for plain sums (rig, SH, tracks, Laplacian), 1e4
for ``P`` and the forces (invariant chains), 1e5 for ``dP/dF`` and the stiffness (second
derivatives through ``J^(-5/3)``-type factors and the inversion extension).
"""

from __future__ import annotations

import fnmatch
import hashlib
import importlib
import io as _io
import json
import time
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .errors import InputError

__all__ = ["CONTRACT", "Case", "cases", "reference_output", "dump", "check", "Row", "format_rows",
           "pytest_check"]

VERSION = "1"
EPS = {"float64": float(np.finfo(np.float64).eps), "float32": float(np.finfo(np.float32).eps)}
CONDITION = {"rig_evaluate": 1e3, "rig_jacobian": 1e3, "energy_density": 1e4, "first_piola": 1e4,
             "first_piola_derivative": 1e5, "fvm_forces": 1e4, "fvm_hessian": 1e5, "laplacian": 1e3,
             "sh_basis": 1e3, "tracks_forces": 1e3, "lip_forces": 1e4, "lip_hessian": 1e5}
CONTRACT = tuple(CONDITION)


@dataclass
class Case:
    name: str
    function: str
    inputs: dict = field(repr=False)

    def tolerance(self, dtype: str = "float64") -> float:
        return CONDITION[self.function] * EPS[dtype]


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
                   inputs["fibre_muscle"], len(inputs["a"]), _material(inputs["material"]))


def _reference_functions() -> dict[str, Callable]:
    from . import constitutive as cm
    from . import poisson, render
    from .tracks import Tracks

    def tracks_forces(X, vertices, M, k):
        offsets = np.arange(len(vertices) + 1)  # one "muscle" per tracked vertex: any stiffness per vertex
        return Tracks(offsets, vertices, k, len(X)).forces(X, M)

    def lips(X, pairs, onset, stiffness, delta):
        from .collisions import LipContact

        term = LipContact(np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64), float(stiffness), float(delta))
        term.restore(pairs)
        term._onset = (term.pairs, np.asarray(onset, dtype=float))  # the case's onsets, not a rest shape's
        return term

    return {
        "lip_forces": lambda **i: lips(**i).forces(np.asarray(i["X"], dtype=float)),
        "lip_hessian": lambda **i: lips(**i).hessian(np.asarray(i["X"], dtype=float)).toarray(),
        "rig_evaluate": lambda **i: _rig(i).evaluate(i["b"], i["j"]),
        "rig_jacobian": lambda **i: _rig(i).jacobian(i["b"], i["j"]),
        "energy_density": lambda F, d, a, material: cm.energy_density(F, d, a, _material(material)),
        "first_piola": lambda F, d, a, material: cm.first_piola(F, d, a, _material(material)),
        "first_piola_derivative": lambda F, d, a, material: cm.first_piola_derivative(F, d, a, _material(material)),
        "fvm_forces": lambda **i: _fvm(i).forces(i["X"], i["a"]),
        "fvm_hessian": lambda **i: _fvm(i).hessian(i["X"], i["a"]).toarray(),
        "laplacian": lambda X, tets: poisson.laplacian(X, tets).toarray(),
        "sh_basis": lambda n: render.sh_basis(n),
        "tracks_forces": tracks_forces,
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


def _lip_inputs(seed: int, n_pairs: int = 24) -> dict:
    """Vertex-triangle pairs at heights through every band of the penalty: apart, the cubic onset
    band, past it; some pairs with a smaller onset (closer at rest)."""
    rng = np.random.default_rng(seed)
    tri = rng.standard_normal((n_pairs, 3, 3)) * [0.4, 0.4, 0.05] + rng.standard_normal((n_pairs, 1, 3))
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    bary = rng.dirichlet(np.ones(3), n_pairs)
    delta = 0.03
    height = np.tile([0.05, 0.02, 0.01, -0.01, -0.04, 0.025], n_pairs // 6 + 1)[:n_pairs]
    p = np.einsum("pk,pkd->pd", bary, tri) + height[:, None] * n
    X = np.concatenate([p[:, None], tri], axis=1).reshape(-1, 3)  # pair k uses vertices 4k .. 4k + 3
    pairs = np.arange(4 * n_pairs).reshape(n_pairs, 4)
    onset = np.where(np.arange(n_pairs) % 4 == 3, 0.015, delta)
    return {"X": X, "pairs": pairs, "onset": onset, "stiffness": 200.0, "delta": delta}


def _tiny():
    from . import anatomy, io

    model = io.load_default("tiny")
    return model, anatomy.Anatomy.from_model(model)


def cases() -> list[Case]:
    """Every case, built from seeds and the tiny model (the same arrays every call)."""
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
    counts = np.diff(d["muscle_tet_offsets"])
    X = anat.X + 0.03 * np.sin(anat.X @ rng.standard_normal((3, 3)))
    mesh = {"X_rest": anat.X, "tets": anat.tets, "X": X, "fibre_tets": d["muscle_tets"],
            "fibre_dirs": d["muscle_fibres"], "fibre_muscle": np.repeat(np.arange(len(counts)), counts),
            "a": rng.uniform(0, 1, len(counts)), "material": _constitutive_inputs(0)["material"]}
    for fn in ("fvm_forces", "fvm_hessian"):
        out.append(Case(f"{fn}/tiny_deformed", fn, mesh))
    out.append(Case("laplacian/tiny", "laplacian", {"X": anat.X, "tets": anat.tets}))
    out.append(Case("sh_basis/tiny_normals", "sh_basis", {"n": vertex_normals(model.neutral, model.triangles)}))
    out += [Case(f"{fn}/bands", fn, _lip_inputs(3)) for fn in ("lip_forces", "lip_hessian")]
    v = np.unique(d["muscle_vertices"])
    out.append(Case("tracks_forces/tiny", "tracks_forces",
                    {"X": X, "vertices": v, "M": X[v] + 0.05 * rng.standard_normal((len(v), 3)),
                     "k": rng.uniform(5, 30, len(v))}))
    return out


def select(pattern: str | None) -> list[Case]:
    all_cases = cases()
    if not pattern:
        return all_cases
    chosen = [c for c in all_cases if fnmatch.fnmatch(c.name, pattern) or fnmatch.fnmatch(c.function, pattern)]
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
            np.lib.format.write_array(a, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, a.getvalue())
    return buf.getvalue()


def _flat_inputs(case: Case) -> dict:
    out = {}
    for k, v in case.inputs.items():
        if isinstance(v, dict):
            out.update({f"{k}.{kk}": np.asarray(vv) for kk, vv in v.items()})
        else:
            out[k] = np.asarray(v)
    return out


def dump(folder) -> Path:
    """Write every case (inputs, the reference's output) and ``manifest.json`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {"version": VERSION, "dtype": "float64", "cases": []}
    for case in cases():
        arrays = {f"input.{k}": v for k, v in _flat_inputs(case).items()}
        arrays["output"] = reference_output(case)
        data = _npz_bytes(arrays)
        name = case.name.replace("/", "__") + ".npz"
        (folder / name).write_bytes(data)
        manifest["cases"].append({
            "case": case.name, "function": case.function, "file": name,
            "inputs_sha256": {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest()
                              for k, v in sorted(_flat_inputs(case).items())},
            "rtol": {"float64": case.tolerance("float64"), "float32": case.tolerance("float32")}})
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return folder


# ----------------------------------------------------------------------------- checking a backend
@dataclass
class Row:
    case: str
    status: str  # "pass", "FAIL", "skip", "error"
    max_abs: float = float("nan")
    max_rel: float = float("nan")
    tol: float = float("nan")
    backend_s: float = float("nan")
    reference_s: float = float("nan")
    note: str = ""


def check(backend, pattern: str | None = None) -> list[Row]:
    """Run every case ``backend`` (a module or an object with the contract's functions) implements."""
    rows = []
    for case in select(pattern):
        fn = getattr(backend, case.function, None)
        if fn is None:
            rows.append(Row(case.name, "skip", note=f"{case.function} not implemented"))
            continue
        t0 = time.perf_counter()
        expected = reference_output(case)
        t_ref = time.perf_counter() - t0
        try:
            t0 = time.perf_counter()
            got = fn(**{k: (dict(v) if isinstance(v, dict) else np.array(v)) for k, v in case.inputs.items()})
            t_back = time.perf_counter() - t0
            got = np.asarray(got)
        except Exception as err:  # noqa: BLE001 - a backend's failure is a row, not a traceback
            rows.append(Row(case.name, "error", reference_s=t_ref, note=f"raised {type(err).__name__}: {err}"))
            continue
        tol = case.tolerance("float32" if got.dtype == np.float32 else "float64")
        if got.shape != expected.shape:
            rows.append(Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                            note=f"shape {got.shape}, expected {expected.shape}"))
            continue
        if got.dtype.kind != "f":
            rows.append(Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                            note=f"dtype {got.dtype}, expected float64 (or float32)"))
            continue
        if not np.all(np.isfinite(got)):
            rows.append(Row(case.name, "FAIL", tol=tol, backend_s=t_back, reference_s=t_ref,
                            note=f"{int(np.sum(~np.isfinite(got)))} NaN or inf"))
            continue
        err = float(np.max(np.abs(got - expected))) if got.size else 0.0
        scale = float(np.max(np.abs(expected))) if expected.size else 0.0
        rel = err / scale if scale > 0 else err
        rows.append(Row(case.name, "pass" if rel <= tol else "FAIL", err, rel, tol, t_back, t_ref))
    return rows


def format_rows(rows: list[Row]) -> str:
    lines = [f"{'case':42s} {'status':6s} {'max abs':>9s} {'max rel':>9s} {'tol':>9s} {'backend':>8s} "
             f"{'reference':>9s}  note"]
    for r in rows:
        lines.append(f"{r.case:42s} {r.status:6s} {r.max_abs:9.2e} {r.max_rel:9.2e} {r.tol:9.2e} "
                     f"{r.backend_s:7.3f}s {r.reference_s:8.3f}s  {r.note}")
    counts = {s: sum(r.status == s for r in rows) for s in ("pass", "FAIL", "error", "skip")}
    lines.append(", ".join(f"{n} {s}" for s, n in counts.items()))
    return "\n".join(lines)


def load_backend(spec: str):
    """A backend module by import name or by path to a ``.py`` file."""
    if spec.endswith(".py"):
        path = Path(spec)
        if not path.is_file():
            raise InputError(f"--backend: no file {spec}")
        module_spec = importlib.util.spec_from_file_location(path.stem, path)
        module = importlib.util.module_from_spec(module_spec)
        module_spec.loader.exec_module(module)
        return module
    try:
        return importlib.import_module(spec)
    except ImportError as err:
        raise InputError(f"--backend: cannot import {spec!r} ({err})") from None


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
