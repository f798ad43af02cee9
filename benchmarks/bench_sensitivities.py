"""Benchmark of the differentiable simulation (Sec. 7) on the small face.

One quasistatic solve (from the rig's warm start), the full Jacobian dX/dp for all K + 6
controls (one factorisation of the exact quasistatic Jacobian, all right-hand sides in a block),
the adjoint gradient of a scalar (one more solve with the same matrix, and on its own, counting
its own factorisation), and central finite differences of the same Jacobian (two warm-started
solves per control), side by side in one run.

    python benchmarks/bench_sensitivities.py            # all K + 6 columns by finite differences
    python benchmarks/bench_sensitivities.py --fd 6     # only 6 columns, the time scaled up
    python benchmarks/bench_sensitivities.py --fd 6 --json benchmarks/results/sensitivities_small.json

``--json`` writes what it prints (``python benchmarks/report.py`` makes
``docs/results/sensitivities.md`` of it).
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time

import numpy as np

from reference import cli, io
from reference import quasistatics as qs
from reference import sensitivities as sens


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fd", type=cli.nonnegative_int, default=0, help="columns to difference (0: all)")
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS)
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the measured rows here")
    args = p.parse_args(argv)
    model = io.load_default(args.model)
    sim = qs.MuscleSimulation.from_model(model)
    r, a, contacts = sim.rig, sim.anatomy, sim.contacts
    b = r.weights(AU12_L=0.8, AU12_R=0.8, AU24=1.0, AU18=0.2)
    j = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    K = r.n_shapes
    # the same solve from the rig's warm start, without and with keeping a solver for derivatives
    # (which costs one exact Hessian assembly at the answer: the last Newton factorisation is
    # refined, not repeated); best of two each, alternating, as the machine is noisy
    t_plain, t_kept = [], []
    for _ in range(2):
        t = time.perf_counter()
        res = sim.solve(b, j, tol=1e-9)
        t_plain.append(time.perf_counter() - t)
        t = time.perf_counter()
        kept = sim.solve(b, j, tol=1e-9, keep_factorisation=True)
        t_kept.append(time.perf_counter() - t)
    t_solve = min(t_plain)
    t_keep = max(min(t_kept) - t_solve, 0.0)
    t = time.perf_counter()
    sim.problem.hessian(res.X, sim.inputs(b, j), psd=False)
    t_assembly = time.perf_counter() - t
    t = time.perf_counter()
    S = sens.Sensitivity(sim, res, b, j)
    D = S.dX_dp()
    t_jac = time.perf_counter() - t
    c = np.zeros(res.X.size)
    c[1::3][: a.n_skin] = 1.0  # phi = sum of the skin's heights
    t = time.perf_counter()
    g = sens.Sensitivity(sim, kept, b, j).adjoint(c)
    t_adj_reuse = time.perf_counter() - t
    t = time.perf_counter()
    g2 = sens.Sensitivity(sim, res, b, j).adjoint(c)
    t_adj = time.perf_counter() - t
    cols = list(range(K + 6)) if args.fd <= 0 else list(np.linspace(0, K + 5, args.fd).astype(int))
    h = 1e-5
    t = time.perf_counter()
    err = 0.0
    for k in cols:
        dp = np.zeros(K + 6)
        dp[k] = h
        Xp = sim.solve(b + dp[:K], j + dp[K:], X0=res.X, tol=1e-10).X.reshape(-1)
        Xm = sim.solve(b - dp[:K], j - dp[K:], X0=res.X, tol=1e-10).X.reshape(-1)
        fd = (Xp - Xm) / (2 * h)
        err = max(err, np.abs(fd - D[:, k]).max() / max(np.abs(D[:, k]).max(), 1e-12))
    t_fd = (time.perf_counter() - t) * (K + 6) / len(cols)
    lips = 10 * contacts.barrier.min_distance(res.X, j)
    sweeps = getattr(kept.factorisation, 'sweeps', 0)
    forward, own = float(np.abs(g - D.T @ c).max()), float(np.abs(g2 - g).max())
    print(f"{args.model} face: {len(a.tets)} tets, {len(sim.problem.free_dofs)} free dofs, {K + 6} controls, "
          f"the lips {lips:.3f} mm apart, {res.iterations} Newton steps")
    print(f"{'one quasistatic solve':38s} {t_solve:8.2f} s   1.00")
    print(f"{'full Jacobian dX/dp (K + 6 columns)':38s} {t_jac:8.2f} s   {t_jac / t_solve:.3f} x solve")
    print(f"{'adjoint gradient (own factorisation)':38s} {t_adj:8.2f} s   {t_adj / t_solve:.3f} x solve")
    print(f"{'adjoint gradient (the solve kept its':38s} {t_adj_reuse:8.3f} s   {t_adj_reuse / t_solve:.4f} x solve")
    print(f"{'  factorisation, which cost it':38s} {t_keep:8.2f} s   {t_keep / t_solve:.3f} x solve;")
    print(f"{'  one exact Hessian assembly is':38s} {t_assembly:8.2f} s   {t_assembly / t_solve:.3f} x solve)")
    print(f"{'kept solver':38s} {kept.factorisation.backend}, {sweeps} refinement sweep(s)")
    print(f"{'finite differences of dX/dp':38s} {t_fd:8.2f} s   {t_fd / t_solve:.2f} x solve "
          f"({'all' if args.fd <= 0 else len(cols)} columns{'' if args.fd <= 0 else ', scaled'})")
    print(f"Jacobian speed-up over finite differences: {t_fd / t_jac:.0f}x; "
          f"largest relative difference {err:.1e}; adjoint = forward: {forward:.1e}, {own:.1e}")
    # seconds of each step (finite differences scaled to all K + 6 columns); the page takes the
    # ratios to the solve
    rows = [{"step": "solve", "seconds": t_solve},
            {"step": "jacobian", "seconds": t_jac},
            {"step": "adjoint", "seconds": t_adj},
            {"step": "adjoint_kept", "seconds": t_adj_reuse},
            {"step": "keep", "seconds": t_keep},
            {"step": "hessian_assembly", "seconds": t_assembly},
            {"step": "finite_differences", "seconds": t_fd}]
    command = " ".join(["python benchmarks/bench_sensitivities.py", *(sys.argv[1:] if argv is None else argv)])
    result = {"command": command, "model": args.model, "tets": len(a.tets), "free_dofs": len(sim.problem.free_dofs),
              "controls": K + 6, "newton": int(res.iterations), "fd_columns": len(cols),
              "lips_mm": float(lips) if np.isfinite(lips) else None,  # None: no pair of the lips within dhat
              "fd_error": float(err), "adjoint_vs_forward": forward, "adjoint_kept_vs_own": own,
              "kept_solver": kept.factorisation.backend, "sweeps": int(sweeps), "rows": rows}
    if args.json:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
        machine = {"cpus": os.cpu_count(), "memory_gb": round(memory, 1), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"), **result},
                                              indent=1) + "\n")
    return result


if __name__ == "__main__":
    cli.run(main)
