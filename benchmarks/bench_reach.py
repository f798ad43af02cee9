"""What more controls could add to a fit of the simulated face: the linearised bounded least squares.

The held-out muscle fits (docs/real_rig.md and docs/results/heldout.md) end close to the bounded rig's error on the
targets that the bounded rig cannot reach.  Is that the optimiser, or the model?  At the bounded
rig fit's controls ``w`` this script solves the simulated face once and takes, at that state, the
skin's error ``r = E X(w) - target`` and its Jacobians with respect to the controls,
``J_w = E dX/dw``, and to each muscle's activation, ``J_a = E dX/da``
(:meth:`reference.sensitivities.Sensitivity.dX_da`).  The bounded linear least squares
``min |r + J dp|`` (``scipy.optimize.lsq_linear``) over

* ``dw``: the controls within their bounds (what one more Gauss-Newton step of the fit could do),
* ``da``: the activations within [0, 1] at fixed controls (a control the paper's model does not
  have: each muscle driven directly, as in Sifakis et al. 2005),
* ``dw+da``: both,

predicts, to first order, how far each set of controls could take the fit; and "moves" is the
largest motion of a mouth vertex per unit activation of any one muscle (mm).

    python benchmarks/bench_reach.py                      # the ICT held-out targets at full strength
    python benchmarks/bench_reach.py --targets mouthLeft --strengths 1,0.5 --track-stiffness 2
    python benchmarks/bench_reach.py --controls free     # from the free rig's answer, no bounds
    python benchmarks/bench_reach.py --model tiny         # the tiny face, a pucker made with extra activation
    python benchmarks/bench_reach.py --held-out mouthFrown_L,mouthPress_R   # a rig without other expressions
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from reference import cli, experiments, fitting, heldout, ict, io  # noqa: E402
from reference.quasistatics import SimulationOptions  # noqa: E402

ICT = Path(__file__).resolve().parents[2] / "shared" / "ict_face" / "ict_face.npz"


def reach(muscle, blendshape, target, bounds, region) -> dict:
    """The rig fit of ``target`` within ``bounds`` (``None``: free), the simulated face at its
    controls, and the linear predictions of the module docstring; errors are RMS over ``region``
    in the target's units, ``step`` the largest control change of the ``dw`` prediction."""
    n = blendshape.n_controls
    lo, hi = bounds if bounds is not None else (np.full(n, -np.inf), np.full(n, np.inf))
    rig_fit = fitting.fit_geometry(blendshape, target, fit_rigid=False, bounds=bounds, max_iter=30, ftol_rel=1e-10)
    w = rig_fit.pose.w
    t0 = time.perf_counter()
    x = muscle.evaluate(w)
    sens = muscle.sensitivity(w)
    V = len(x)
    J = {"dw": muscle.jacobian(w), "da": sens.dX_da()[:3 * V]}
    J["dw+da"] = np.hstack([J["dw"], J["da"]])
    a = muscle.activations(w)
    box = {"dw": (lo - w, hi - w), "da": (-a, 1 - a)}
    box["dw+da"] = tuple(np.concatenate([box["dw"][i], box["da"][i]]) for i in (0, 1))
    r = (x - target).reshape(-1)

    def rms(res):
        e = np.linalg.norm(res.reshape(-1, 3), axis=1)[region]
        return float(np.sqrt(np.mean(e ** 2)))

    out = {"rig": rms((rig_fit.x - target).reshape(-1)), "muscle": rms(r)}
    for key, Jk in J.items():
        lo_k, hi_k = box[key]
        sol = lsq_linear(Jk, -r, bounds=(lo_k, np.maximum(hi_k, lo_k + 1e-12)), lsmr_tol="auto")
        out[key] = rms(r + Jk @ sol.x)
        if key == "dw":
            out["step"] = float(np.abs(sol.x).max())
    out["moves"] = float(np.linalg.norm(J["da"].reshape(V, 3, -1)[region], axis=1).max())
    out["seconds"] = time.perf_counter() - t0
    return out


def main(argv=None) -> list:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", choices=("ict", "tiny"), default="ict")
    p.add_argument("--ict", default=str(ICT), help="the ICT rig (ict_face.npz)")
    p.add_argument("--held-out", default=",".join(heldout.MOUTH_HELD_OUT),
                   help="expressions the rig is built without (ICT; another set than the report's to choose a "
                        "parameter on)")
    p.add_argument("--targets", default=None, help="held-out expressions to fit (ICT; default all of --held-out)")
    p.add_argument("--strengths", default="1", type=cli.listed(cli.positive_float),
                   help="strengths, comma-separated (ICT)")
    p.add_argument("--track-stiffness", type=cli.positive_float, default=20.0,
                   help="K_m of every muscle's tracks (kPa cm; ICT)")
    p.add_argument("--controls", choices=("bounded", "free"), default="bounded",
                   help="the controls' bounds: weights in [0, 1] and the jaw in its shapes' range, or none (ICT)")
    args = p.parse_args(argv)
    if args.model == "ict":  # the rig and its names, read (a second) before the flesh is built (minutes)
        args.ict = p.check("--ict", args.ict, cli.existing_file)
        expressions = p.check("--ict", args.ict, lambda path: ict.load_source(path)["expression_names"])
        held_out = tuple(p.check("--held-out", args.held_out, cli.names(expressions)))
        names = list(held_out) if args.targets is None else [t for t in args.targets.split(",") if t]
        wrong = [n for n in names if n not in held_out]
        if wrong or not names:
            p.error(f"--targets {args.targets!r}: {', '.join(wrong) or 'none given'} not held out of the rig "
                    f"(held out: {', '.join(held_out)})")
    rows = []
    if args.model == "tiny":
        setup = experiments.make_setup(io.load_default("tiny"))
        target = experiments.make_target(setup, {"AU18": 0.8, "AU22": 0.3}, {"orbicularis_oris_upper": 0.3,
                                         "orbicularis_oris_lower": 0.3, "mentalis": 0.2}, noise=0.0,
                                         theta=(0, 0, 0), t=(0, 0, 0))
        K = setup.rig.n_shapes
        bounds = (np.concatenate([np.zeros(K), np.full(6, -np.inf)]), np.concatenate([np.ones(K), np.full(6, np.inf)]))
        region = heldout.mouth_region(setup.model)
        rows.append({"target": "tiny pucker (extra activation)",
                     **reach(setup.muscle, setup.blendshape, target.x, bounds, region)})
    else:
        options = SimulationOptions(skin_bending=heldout.SKIN_BENDING, track_stiffness=args.track_stiffness)
        h = heldout.make_heldout(args.ict, names=held_out, options=options)
        for name in names:
            for s in args.strengths:
                target = heldout.target(args.ict, name, s)
                rows.append({"target": f"{heldout.target_expression(name)} {s:g}",
                             **reach(h.muscle, h.blendshape, target,
                                     heldout.bounds(h) if args.controls == "bounded" else None, h.mouth)})
                print(_line(rows[-1]), flush=True)
    print("| target | rig | muscle at its controls | + dw (largest step) | + da | + dw and da | "
          "moves (per unit activation) | "
          "solve and Jacobians (s) |\n|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(_line(row))
    return rows


def _line(row) -> str:
    mm = {k: 10 * v for k, v in row.items() if k in ("rig", "muscle", "dw", "da", "dw+da", "moves")}  # cm -> mm
    return (f"| {row['target']} | {mm['rig']:.2f} | {mm['muscle']:.2f} | {mm['dw']:.2f} ({row['step']:.2f}) | "
            f"{mm['da']:.2f} | "
            f"{mm['dw+da']:.2f} | {mm['moves']:.2f} | {row['seconds']:.0f} |")


if __name__ == "__main__":
    cli.run(main)
