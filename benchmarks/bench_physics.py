"""Benchmark of the physics core (Eq. 3-6): force and stiffness assembly, and a Newton step.

Reports, on a shipped model (``--model``, the small face) and on a larger one built on the fly
(about 140k tets):
forces + stiffness assembly rate (tets/s) of the vectorised code against a per-element Python
loop over the same formulas (the plain oracle, timed on a sample of tets and scaled), and one
Newton step (assembly, projection, factorisation, solve) beside the bare factorisation of its
matrix.  Ratios are taken in the same run.  ``--json`` writes the rows (``python
benchmarks/report.py`` makes ``docs/results/physics.md`` of it).

    python benchmarks/bench_physics.py
    python benchmarks/bench_physics.py --columns 61 --layers 3
    python benchmarks/bench_physics.py --json benchmarks/results/physics_small.json
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time

import numpy as np

from data_small import make_face
from reference import anatomy, builder, cli, io
from reference import constitutive
from reference import quasistatics as qs
from reference.fvm import FVMMesh
from reference.linalg import BACKENDS, SPDSolver
from reference.rig import Rig


def best_of(f, repeat=3):
    t_best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        t_best = min(t_best, time.perf_counter() - t)
    return out, t_best


def loop_assembly_time(mesh: FVMMesh, X, a, sample=300):
    """Seconds per tet for forces + element stiffness, one tet at a time in Python."""
    t = time.perf_counter()
    for e in range(sample):
        F = (X[mesh.tets[e]].T @ mesh.G[e])[None]
        P = constitutive.first_piola(F)[0]
        dP = constitutive.first_piola_derivative(F)[0]
        for p in np.flatnonzero(mesh.fibre_tets == e):
            d, ap = mesh.fibre_dirs[p][None], np.array([a[mesh.fibre_muscle[p]]])
            P = P + constitutive.term_first_piola(constitutive.FIBRE, F, d, ap)[0]
            dP = dP + constitutive.term_first_piola_derivative(constitutive.FIBRE, F, d, ap)[0]
        f = [P @ mesh.b[e, k] for k in range(4)]
        K = mesh.vol[e] * np.einsum("ijkl,aj,bl->aibk", dP, mesh.G[e], mesh.G[e])
    return (time.perf_counter() - t) / sample


def run(name, model_or_anat, rig):
    anat = model_or_anat
    sim = qs.MuscleSimulation(anat, rig)
    b = rig.weights(**{rig.names[7]: 1.0})
    q = sim.inputs(b, np.zeros(6))
    rng = np.random.default_rng(0)  # a smooth deformation with activations: assembly does the full work
    X = anat.X + 0.01 * np.sin(anat.X @ rng.standard_normal((3, 3)))
    mesh, prob = sim.fvm, sim.problem
    T = len(mesh.tets)
    a = q.a
    (_, t_forces) = best_of(lambda: mesh.forces(X, a))
    (_, t_hess) = best_of(lambda: mesh.hessian(X, a))
    (_, t_hess_psd) = best_of(lambda: mesh.hessian(X, a, psd=True))
    per_tet_loop = loop_assembly_time(mesh, X, a)
    H = prob.hessian(X, q, True)[prob.free_dofs][:, prob.free_dofs]
    (solver, t_factor) = best_of(lambda: SPDSolver(H), repeat=2)
    factor_by = {be: best_of(lambda: SPDSolver(H, be), repeat=2)[1] for be in BACKENDS}
    g = -prob.forces(X, q).reshape(-1)[prob.free_dofs]

    def newton_step():
        Hs = prob.hessian(X, q, True)[prob.free_dofs][:, prob.free_dofs]
        return SPDSolver(Hs).solve(g)

    (_, t_step) = best_of(newton_step, repeat=2)
    assembly = t_forces + t_hess_psd
    return dict(name=name, tets=T, dofs=len(prob.free_dofs), forces=t_forces, hessian=t_hess, hessian_psd=t_hess_psd,
                rate=T / (t_forces + t_hess), loop_rate=1.0 / per_tet_loop, factor=t_factor, step=t_step,
                overhead=assembly / t_factor, backend=solver.backend, factor_by=factor_by)


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--columns", type=cli.grid_columns, default=71,
                   help="grid columns of the larger model, odd, >= 15 (71, 3 layers: ~140k tets)")
    p.add_argument("--layers", type=cli.positive_int, default=3, help="prism layers through the flesh")
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS, help="the shipped model of the first row")
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the rows here")
    args = p.parse_args(argv)
    rows = []
    shipped = io.load_default(args.model)
    rows.append(run(args.model, anatomy.Anatomy.from_model(shipped), Rig.from_model(shipped)))
    surface = io.FaceModel(make_face.make_face(args.columns), source=f"make_face({args.columns})")
    big = builder.build(surface, layers=args.layers)
    rows.append(run(f"columns={args.columns}, layers={args.layers}", big, Rig.from_model(surface)))
    print(f"{'model':24s} {'tets':>7s} {'dofs':>7s} {'f':>7s} {'H':>7s} {'H psd':>7s} {'tets/s':>9s} "
          f"{'loop tets/s':>11s} {'speed-up':>8s} {'factor':>7s} {'step':>7s} {'(f+Hpsd)/factor':>15s}")
    for r in rows:
        print(f"{r['name']:24s} {r['tets']:7d} {r['dofs']:7d} {r['forces']:6.3f}s {r['hessian']:6.3f}s "
              f"{r['hessian_psd']:6.3f}s {r['rate']:9.3g} {r['loop_rate']:11.3g} {r['rate'] / r['loop_rate']:8.0f} "
              f"{r['factor']:6.2f}s {r['step']:6.2f}s {r['overhead']:15.2f}")
    print("tets/s: forces + exact stiffness, vectorised; loop: the same formulas one tet at a time")
    for r in rows:
        print(f"factorisation of the Newton matrix of {r['name']}: " +
              ", ".join(f"{be} {t:.2f}s" for be, t in r["factor_by"].items()))
    if args.json:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
        machine = {"cpus": os.cpu_count(), "memory_gb": round(memory, 1), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        command = " ".join(["python benchmarks/bench_physics.py", *(sys.argv[1:] if argv is None else argv)])
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"),
                                               "command": command, "rows": rows}, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    cli.run(main)
