"""Benchmark of the re-solves a fit makes: how many Newton steps a solve needs when it starts
next to its answer.

A fit evaluates the simulated face at controls close to the last ones.  On the small face (a
smile with the lip pressor; the lips' closest distance at its answer is printed and kept): one
solve from the rig's warm start, then from that answer (``warm="last"``)

* the same controls again (the answer is already there: 0 steps expected),
* controls moved by 0.02 and by 0.1 (a dogleg step's size),

each with the Newton matrix policies ``psd="auto"`` (project while the force is above 1e-3 of
this solve's first force) and ``psd="adaptive"`` (exact once a projected step is taken whole),
and with the start carried by the rig warm start's change alone (the earlier behaviour) or,
as :class:`reference.face.MuscleFace` does, also by the tangent ``X + (dX/dp) dp`` (whichever
has the lower energy).  Prints Newton steps and seconds per case; ``--json`` writes them
(``python benchmarks/report.py`` makes ``docs/results/resolve.md`` of it).

    python benchmarks/bench_resolve.py [--model small]
    python benchmarks/bench_resolve.py --json benchmarks/results/resolve_small.json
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
from reference.sensitivities import Sensitivity


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS)
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the measured rows here")
    args = p.parse_args(argv)
    model = io.load_default(args.model)
    sim = qs.MuscleSimulation.from_model(model)
    r, a = sim.rig, sim.anatomy
    b0 = r.weights(AU12_L=0.6, AU12_R=0.6, AU24=1.0, AU18=0.2)
    j0 = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(0)
    direction = np.concatenate([rng.uniform(-1, 1, r.n_shapes), 0.1 * rng.uniform(-1, 1, 6)])
    print(f"{args.model}: {len(a.tets)} tets; the first solve from the rig's warm start ...", flush=True)
    t = time.perf_counter()
    base = sim.solve(b0, j0, tol=1e-9, keep_factorisation=True)
    base_seconds = time.perf_counter() - t
    lips = 10 * sim.contacts.barrier.min_distance(base.X, j0)  # inf: no pair of the lips within dhat
    print(f"  {base.iterations} Newton steps, {base_seconds:.1f} s; the lips {lips:.3f} mm apart")
    rows = []
    print("| start | step | psd | Newton steps | time (s) |\n|---|---|---|---|---|")
    for size in (0.0, 0.02, 0.1):
        dp = size * direction
        b, j = np.clip(b0 + dp[:r.n_shapes], 0, None), j0 + dp[r.n_shapes:]
        for tangent in (False, True):
            for psd in ("auto", "adaptive"):
                sim.last, sim._last_controls = base, (b0.copy(), j0.copy())
                t = time.perf_counter()
                starts = []
                if tangent:  # as MuscleFace does: X + (dX/dp) dp with the kept factorisation
                    dp_ = np.concatenate([b - b0, j - j0])
                    starts = [base.X + Sensitivity(sim, base, b0, j0).jvp(dp_).reshape(-1, 3)]
                res = sim.solve(b, j, warm="last", tol=1e-9, psd=psd, starts=starts)
                seconds = time.perf_counter() - t
                start = "tangent" if tangent else "rig change"
                print(f"| {start} | {size:g} | {psd} | {res.iterations} | {seconds:.1f} |", flush=True)
                rows.append({"start": start, "step": size, "psd": psd, "newton": int(res.iterations),
                             "seconds": seconds, "converged": bool(res.converged)})
    command = " ".join(["python benchmarks/bench_resolve.py", *(sys.argv[1:] if argv is None else argv)])
    result = {"command": command, "model": args.model, "tets": len(a.tets),
              "first": {"newton": int(base.iterations), "seconds": base_seconds,
                        "lips_mm": float(lips) if np.isfinite(lips) else None}, "rows": rows}
    if args.json:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
        machine = {"cpus": os.cpu_count(), "memory_gb": round(memory, 1), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"), **result},
                                              indent=1) + "\n")
    return result


if __name__ == "__main__":
    cli.run(main)
