"""Benchmark of the lips' contact: IPC's barrier against the paired-plane penalty, pose by pose.

For each pose with the lips in contact and each lips model (``pairs``: the paired-plane penalty
of :class:`reference.collisions.LipContact` with the ellipsoid teeth; ``barrier``: the barrier of
:class:`reference.contact.BarrierContact` on the lips' and the teeth's surfaces), one solve from
the rig's warm start, then a fit's trial point: the controls moved by ``--step`` in a seeded
direction, solved from that answer (``warm="last"`` with the tangent start, as
:class:`reference.face.MuscleFace` does).  Reported per solve:

* Newton steps and seconds; seconds per Newton step against one factorisation of ``H_UU`` at the
  answer (what a step costs beyond its factorisation: the contact's assembly and the line search);
* the smallest distance between the two lips (and the lips and the teeth) at the answer, over the
  pairs within the barrier's ``dhat`` (the true distance between the surfaces, the same measure
  for both models);
* the pairs of triangles of different surfaces that cut each other at the answer (an
  intersection test of the triangles, not the penalty's own distances).

    python benchmarks/bench_contact.py [--model small] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from reference import anatomy, io, rig
from reference import quasistatics as qs
from reference.linalg import SPDSolver
from reference.sensitivities import Sensitivity

POSES = {  # the lips in contact: pressed, pressed with a smile, puckered, pressed with the jaw a little open
    "press": ({"AU24": 1.0}, [0, 0, 0, 0, 0, 0]),
    "press_smile": ({"AU24": 1.0, "AU12_L": 0.3}, [0, 0, 0, 0, 0, 0]),
    "pucker_press": ({"AU18": 0.6, "AU24": 0.8}, [0, 0, 0, 0, 0, 0]),
    "press_jaw": ({"AU24": 2.0, "AU17": 1.0}, [0.02, 0, 0, 0, 0, 0]),
}


def _timed_solve(sim, b, j, **kw):
    t = time.perf_counter()
    res = sim.solve(b, j, raise_on_failure=False, **kw)
    return res, time.perf_counter() - t


def measure(model_name: str, lips: str, poses, step: float, tol: float) -> list[dict]:
    model = io.load_default(model_name)
    a, r = anatomy.Anatomy.from_model(model), rig.Rig.from_model(model)
    sim = qs.MuscleSimulation(a, r, collisions=qs.default_contacts(a, model, lips=lips))
    probe = qs.default_contacts(a, model, lips="barrier").terms[0]  # the same yardstick for both models
    rng = np.random.default_rng(0)
    rows = []
    for name in poses:
        weights, j = POSES[name]
        b, j = r.weights(**weights), np.array(j, dtype=float)
        sim.last = None
        res, seconds = _timed_solve(sim, b, j, tol=tol, keep_factorisation=True)
        probe.set_jaw(j)
        H = sim.problem.hessian(res.X, sim.inputs(b, j)[1], psd=False)
        U = sim.problem.free_dofs
        t = time.perf_counter()
        SPDSolver(H[U][:, U]).close()
        factor = time.perf_counter() - t
        row = {"model": model_name, "lips": lips, "pose": name, "converged": bool(res.converged),
               "newton": int(res.iterations), "seconds": seconds,
               "seconds_per_step": seconds / max(res.iterations, 1), "factorisation": factor,
               "min_distance_mm": 10.0 * probe.min_distance(res.X), "crossings": int(probe.crossings(res.X)),
               "start_fraction": float(res.start_fraction), "message": res.message}
        if res.converged:  # a fit's trial point next to this answer
            d = rng.uniform(-1.0, 1.0, r.n_shapes) * (b > 0)
            b2 = np.clip(b + step * d, 0.0, None)
            tangent = res.X + Sensitivity(sim, res, b, j).jvp(np.concatenate([b2 - b, np.zeros(6)])).reshape(-1, 3)
            trial, trial_seconds = _timed_solve(sim, b2, j, tol=tol, warm="last", starts=[tangent])
            row.update(trial_newton=int(trial.iterations), trial_seconds=trial_seconds, trial_converged=bool(trial.converged),
                       trial_crossings=int(probe.crossings(trial.X)))
        rows.append(row)
        print(f"| {model_name} | {name} | {lips} | {row['newton']} | {seconds:.1f} | {row['seconds_per_step']:.2f} | "
              f"{factor:.2f} | {row['min_distance_mm']:.3f} | {row['crossings']} | {row.get('trial_newton', '-')} |",
              flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=("tiny", "small"))
    p.add_argument("--poses", default=",".join(POSES), help="comma-separated, of: " + ", ".join(POSES))
    p.add_argument("--step", type=float, default=0.02, help="the trial point's move of the controls")
    p.add_argument("--tol", type=float, default=1e-9)
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    poses = [s for s in args.poses.split(",") if s]
    unknown = [s for s in poses if s not in POSES]
    if unknown:
        p.error(f"--poses: unknown {', '.join(unknown)} (known: {', '.join(POSES)})")
    print("| model | pose | lips | Newton steps | seconds | s / step | factorisation (s) | min distance (mm) | "
          "crossing triangle pairs | trial point's Newton steps |\n|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for lips in ("pairs", "barrier"):
        rows += measure(args.model, lips, poses, args.step, args.tol)
    if args.json:
        machine = {"cpus": __import__("os").cpu_count(), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        with open(args.json, "w") as fh:
            json.dump({"machine": machine, "date": time.strftime("%Y-%m-%d"), "rows": rows}, fh, indent=1)
    return rows


if __name__ == "__main__":
    main()
