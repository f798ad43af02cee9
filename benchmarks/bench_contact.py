"""Benchmark of the lips' contact (IPC's barrier on the lips' and the teeth's surfaces), pose by pose.

For each pose with the lips in contact, one solve of the default contact
(:func:`reference.quasistatics.default_contacts`) from the rig's warm start, then a fit's trial point: the controls moved by ``--step`` in a seeded
direction, solved from that answer (``warm="last"`` with the tangent start, as
:class:`reference.face.MuscleFace` does).  Reported per solve:

* Newton steps and seconds; seconds per Newton step against one factorisation of ``H_UU`` at the
  answer (what a step costs beyond its factorisation: the contact's assembly and the line search);
* the smallest distance between the two lips (and the lips and the teeth) at the answer, over the
  pairs within the barrier's ``dhat`` (the true distance between the surfaces);
* the pairs of triangles of different surfaces that cut each other at the answer (an
  intersection test of the triangles, not the barrier's own distances).

The paired-plane penalty these rows are set beside was removed from the library after version
0.2.0; its rows, measured by that version on the same poses, are in ``results/v0.2.0/``.

    python benchmarks/bench_contact.py [--model small] [--json out.json]
    python benchmarks/bench_contact.py --ict ../shared/ict_face/ict_face.npz --json ict.json   # an hour
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from reference import anatomy, cli, io, rig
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


ICT_POSES = {  # the ICT rig (with every expression): lips pressed, the mouth closed over an open jaw, a smile
    "press": {"mouthPress_L": 1.0, "mouthPress_R": 1.0},
    "close_open": {"mouthClose": 1.0, "jawOpen": 1.0},
    "roll_lower": {"mouthRollLower": 1.0},
    "smile": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0},
}


def stylised(model_name: str, poses):
    """The stylised face's model, anatomy, rig, simulation options and ``{pose: (b, j)}``."""
    model = io.load_default(model_name)
    a, r = anatomy.Anatomy.from_model(model), rig.Rig.from_model(model)
    controls = {}
    for name in poses:
        weights, j = POSES[name]
        controls[name] = (r.weights(**weights), np.array(j, dtype=float))
    return model, a, r, {}, controls


def ict_face(path, poses):
    """The ICT rig (every expression kept) in the real-rig path's anatomy (volumetric flesh, the
    floor of the mouth's muscles, the skin's plate), as :func:`reference.heldout.make_heldout`."""
    from reference import builder, heldout, ict, volumetric

    model = ict.from_ict(path)
    a = volumetric.build_volumetric(model, muscles=builder.WITH_FLOOR_OF_MOUTH)
    r = rig.Rig.from_model(model)
    return model, a, r, {"skin_bending": heldout.SKIN_BENDING}, {p: ict.controls(model, **ICT_POSES[p]) for p in poses}


def measure(label: str, setup, step: float, tol: float, max_iter: int = 50) -> list[dict]:
    model, a, r, options, controls = setup
    sim = qs.MuscleSimulation.from_model(model, a, qs.SimulationOptions(**options))
    probe = sim.contacts.barrier
    rng = np.random.default_rng(0)
    rows = []
    for name, (b, j) in controls.items():
        sim.last = None
        res, seconds = _timed_solve(sim, b, j, tol=tol, keep_factorisation=True, max_iter=max_iter)
        q = sim.inputs(b, j)
        H = sim.problem.hessian(res.X, q, psd=False)
        U = sim.problem.free_dofs
        t = time.perf_counter()
        SPDSolver(H[U][:, U]).close()
        factor = time.perf_counter() - t
        row = {"model": label, "lips": "barrier", "pose": name, "converged": bool(res.converged),
               "newton": int(res.iterations), "seconds": seconds,
               "seconds_per_step": seconds / max(res.iterations, 1), "factorisation": factor,
               "min_distance_mm": 10.0 * probe.min_distance(res.X, j), "crossings": int(probe.crossings(res.X, q)),
               "start_fraction": float(res.start_fraction), "message": res.message}
        if res.converged:  # a fit's trial point next to this answer
            d = rng.uniform(-1.0, 1.0, r.n_shapes) * (b > 0)
            b2 = np.clip(b + step * d, 0.0, None)
            tangent = res.X + Sensitivity(sim, res, b, j).jvp(np.concatenate([b2 - b, np.zeros(6)])).reshape(-1, 3)
            trial, trial_seconds = _timed_solve(sim, b2, j, tol=tol, warm="last", starts=[tangent], max_iter=max_iter)
            row.update(trial_newton=int(trial.iterations), trial_seconds=trial_seconds, trial_converged=bool(trial.converged),
                       trial_crossings=int(probe.crossings(trial.X, q)))
        rows.append(row)
        print(f"| {label} | {name} | {row['newton']} | {seconds:.1f} | {row['seconds_per_step']:.2f} | "
              f"{factor:.2f} | {row['min_distance_mm']:.3f} | {row['crossings']} | {row.get('trial_newton', '-')} |",
              flush=True)
    return rows


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS)
    p.add_argument("--ict", default=None, type=cli.existing_file,
                   help="the ICT rig's ict_face.npz: measure it instead (minutes a solve)")
    p.add_argument("--poses", default=None, help="comma-separated, of: " + ", ".join(POSES) + " (the stylised face) "
                   "or " + ", ".join(ICT_POSES) + " (--ict); default all")
    p.add_argument("--step", type=cli.positive_float, default=0.02, help="the trial point's move of the controls")
    p.add_argument("--tol", type=cli.positive_float, default=1e-9)
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the rows here")
    args = p.parse_args(argv)
    known = ICT_POSES if args.ict else POSES
    poses = p.check("--poses", args.poses or ",".join(known), cli.names(known))
    print("| model | pose | Newton steps | seconds | s / step | factorisation (s) | min distance (mm) | "
          "crossing triangle pairs | trial point's Newton steps |\n|---|---|---|---|---|---|---|---|---|")
    setup = ict_face(args.ict, poses) if args.ict else stylised(args.model, poses)
    label = "ict" if args.ict else args.model
    rows = measure(label, setup, args.step, args.tol)
    if args.json:
        machine = {"cpus": os.cpu_count(), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"), "rows": rows},
                                              indent=1))
    return rows


if __name__ == "__main__":
    cli.run(main)
