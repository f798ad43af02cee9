"""Benchmark of the per-blendshape Poisson precompute (Eq. 10-11).

Reports, for the shipped small model and for a large one built on the fly (about a million
tets by default): Laplacian assembly rate, the factorisation, and the solve of all 3K
blendshape right-hand sides as one block against K separate solves with the same
factorisation.  Ratios are taken in the same run.

    python benchmarks/bench_poisson.py                # small and ~1M tets
    python benchmarks/bench_poisson.py --columns 101  # a smaller "large" model
"""

from __future__ import annotations

import time

import numpy as np

from data_small import make_face
from reference import anatomy, builder, cli, io, poisson


def timed(f, *args, repeat=1):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        out = f(*args)
        best = min(best, time.perf_counter() - t)
    return out, best


def run(name, anat, deltas):
    X, tets, V = anat.X, anat.tets, anat.n_skin
    L, t_asm = timed(poisson.laplacian, X, tets, repeat=3)
    solver, t_fac = timed(poisson.DirichletSolver, L, np.arange(V))
    dX, t_block = timed(poisson.blendshape_volume_basis, solver, deltas)
    t0 = time.perf_counter()
    for k in range(len(deltas)):
        poisson.blendshape_volume_basis(solver, deltas[k:k + 1])
    t_each = time.perf_counter() - t0
    return {"model": name, "tets": len(tets), "unknowns": len(solver.free), "K": len(deltas),
            "assembly_s": t_asm, "tets_per_s": len(tets) / t_asm, "factor_s": t_fac,
            "block_solve_s": t_block, "separate_solves_s": t_each, "backend": solver.solver.backend}


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--columns", type=cli.grid_columns, default=191,
                   help="grid columns of the large model, odd, >= 15 (191: ~1M tets)")
    p.add_argument("--layers", type=cli.positive_int, default=3, help="prism layers through the flesh")
    args = p.parse_args(argv)
    rows = []
    small = io.load_default("small")
    rows.append(run("small", anatomy.Anatomy.from_model(small), small.blendshape_deltas))
    t = time.perf_counter()
    surface = io.FaceModel(make_face.make_face(args.columns), source=f"make_face({args.columns})")
    big = builder.build(surface, layers=args.layers, muscles=[])
    print(f"built the large model in {time.perf_counter() - t:.1f} s (incl. one factorisation for the weights)")
    rows.append(run(f"columns={args.columns}, layers={args.layers}", big, surface.blendshape_deltas))
    head = f"{'model':28s} {'tets':>9s} {'unknowns':>9s} {'K':>3s} {'assembly':>9s} {'tets/s':>10s} " \
           f"{'factor':>8s} {'all 3K':>8s} {'K apart':>8s} {'apart/all':>9s}"
    print(head)
    for r in rows:
        print(f"{r['model']:28s} {r['tets']:9d} {r['unknowns']:9d} {r['K']:3d} {r['assembly_s']:8.3f}s "
              f"{r['tets_per_s']:10.3g} {r['factor_s']:7.2f}s {r['block_solve_s']:7.3f}s "
              f"{r['separate_solves_s']:7.3f}s {r['separate_solves_s'] / r['block_solve_s']:9.2f}")
    print(f"(solver backend: {rows[0]['backend']}; one factorisation per model, reused by every solve)")


if __name__ == "__main__":
    cli.run(main)
