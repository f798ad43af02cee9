"""The held-out table of the README: the ICT rig built without six mouth expressions, each fitted
at full and half strength by the free rig, the rig in [0, 1] and the simulated face in [0, 1]
(:func:`reference.heldout.heldout_fits`), with every row's errors, controls, lip volumes, failed
evaluations, iterations and time, printed as a Markdown table and written as JSON.

    python benchmarks/bench_heldout.py [--ict PATH] [--targets mouthLeft,mouthClose] [--strengths 1,0.5]
                                       [--iterations 5] [--models free,bounded,muscle]
                                       [--json out.json]  (and out.npz: each row's surfaces)

Each row's time is in its JSON; one target without the muscle model takes about a minute here.
mouthClose is fitted on the jawOpen it is sculpted on (``heldout.POSED_ON``).
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from pathlib import Path

import numpy as np

from reference import cli, heldout, io, log_progress
from reference.energy import Inputs
from reference.quasistatics import SimulationOptions

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "ict_face" / "ict_face.npz"
MODELS = ("free", "bounded", "muscle", "muscle_free")  # heldout.heldout_fits's models


def main(argv=None) -> list:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ict", default=str(ICT), type=cli.existing_file, help="the ICT rig (ict_face.npz)")
    p.add_argument("--targets", default=",".join(heldout.MOUTH_HELD_OUT), type=cli.names(heldout.MOUTH_HELD_OUT),
                   help="held-out expressions, comma-separated (of the rig's held-out set: the default)")
    p.add_argument("--strengths", default="1,0.5", type=cli.listed(cli.positive_float),
                   help="strengths, comma-separated")
    p.add_argument("--iterations", type=cli.positive_int, default=5, help="dogleg iterations of each muscle fit")
    p.add_argument("--models", default="free,bounded,muscle", type=cli.names(MODELS),
                   help="models, comma-separated: free, bounded, muscle, muscle_free (each muscle fit from the rig "
                        "fit with its bounds)")
    p.add_argument("--track-stiffness", type=cli.positive_float, default=20.0,
                   help="K_m of every muscle's tracks (kPa cm)")
    p.add_argument("--skin-stiffness", type=cli.positive_float, default=1.0,
                   help="a skin layer this many times stiffer than the flesh (1: none; MuscleSimulation)")
    p.add_argument("--skin-thickness", type=cli.positive_float, default=0.2, help="the skin layer's thickness (cm)")
    p.add_argument("--skin-bending", type=cli.nonnegative_float, default=heldout.SKIN_BENDING,
                   help="the skin's bending stiffness D as a thin plate (kPa cm^3; default %(default)s; "
                        "0: the paper's one flesh; reference.bending)")
    p.add_argument("--lip-fill", choices=("harmonic", "elastic"), default="harmonic",
                   help="the flesh behind each surface for the lips' volume (heldout.heldout_fits)")
    p.add_argument("--free-floor", action="store_true",
                   help="leave the floor of the mouth free, as the rest of the cheek band "
                        "(volumetric.build_volumetric's hung_floor)")
    p.add_argument("--no-floor-muscles", action="store_true",
                   help="the 17 muscles without the two of the floor of the mouth "
                        "(reference.builder.FLOOR_OF_MOUTH)")
    p.add_argument("--json", default=None, type=cli.writable_output,
                   help="write the rows here (and their surfaces to the same name .npz)")
    args = p.parse_args(argv)
    if args.json is not None and args.json.suffix == ".npz":
        p.error(f"--json: {args.json} is the name of the surfaces' .npz beside the JSON; name the JSON .json")
    targets, strengths, models = args.targets, args.strengths, args.models
    t0 = time.perf_counter()
    log_progress(logging.INFO)
    h = heldout.make_heldout(args.ict, names=tuple(heldout.MOUTH_HELD_OUT),
                             hung_floor=not args.free_floor, floor_muscles=not args.no_floor_muscles,
                             options=SimulationOptions(track_stiffness=args.track_stiffness,
                                                       skin_stiffness=args.skin_stiffness,
                                                       skin_thickness=args.skin_thickness, skin_bending=args.skin_bending))
    print(f"the rig without {', '.join(heldout.MOUTH_HELD_OUT)}: {h.simulation.anatomy.quality()}; "
          f"{time.perf_counter() - t0:.0f} s", flush=True)
    rows = []
    for name in targets:
        for s in strengths:
            fits = heldout.HeldoutOptions(muscle_max_iter=args.iterations, lip_fill=args.lip_fill)
            out, _ = heldout.heldout_fits(args.ict, names=(name,), strengths=(s,), models=models, setup=h,
                                          options=fits)
            rows += out
            print(heldout.format_table(out).split("\n", 2)[2], flush=True)
    print(heldout.format_table(rows))
    if args.json:
        keep = ("target", "strength", "model", "rms", "max", "mouth_rms", "mouth_max", "mouth_crease", "used", "of",
                "outside", "lip_volume_change", "target_lip_volume_change", "failed", "iterations", "seconds",
                "message", "w", "activations")

        def plain(v):  # a fit that could not start has no errors: null in the JSON, not NaN; arrays as lists
            if isinstance(v, np.ndarray):
                return v.tolist()
            return None if isinstance(v, float) and v != v else v
        records = [{k: plain(getattr(r, k)) for k in keep} for r in rows]
        barrier = h.simulation.contacts.barrier
        for rec, r in zip(records, rows):  # the simulated lips at each muscle fit's answer, by the intersection test
            if r.flesh is not None and barrier is not None:
                j = np.asarray(r.w)[-6:]
                rec["crossings"] = int(barrier.crossings(r.flesh, Inputs(j=j)))
                rec["min_lip_distance_mm"] = float(10 * barrier.min_distance(r.flesh, j))
        machine = {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                   "machine": platform.machine()}
        options = {k: getattr(args, k) for k in ("iterations", "track_stiffness", "skin_stiffness", "skin_thickness",
                                                  "skin_bending", "lip_fill", "free_floor", "no_floor_muscles")}
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"),
                                               "options": options, "rows": records}, indent=1))
        # beside it, each row's fitted surface and (muscle rows) flesh, by the row's place in the JSON
        arrays = {f"{i}_{k}": getattr(r, k) for i, r in enumerate(rows) for k in ("x", "flesh")
                  if getattr(r, k) is not None}
        with io.atomic_open(Path(args.json).with_suffix(".npz")) as fh:
            np.savez_compressed(fh, **arrays)
    return rows


if __name__ == "__main__":
    cli.run(main)
