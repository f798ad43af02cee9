"""Benchmark of one evaluation of the simulated face on a real rig (the ICT face), and of the
three changes that made it cheaper, each against what it replaced, in the same run:

* the teeth proxies placed clear of the rig's own shapes (``default_contacts``, the default)
  against proxies placed from the rest shape alone (``clear_rig_shapes=False``): a cold solve of
  a half smile from the rig's warm start, Newton steps, seconds and tets inverted at the answer;
* a fit's evaluation: from that answer, the controls moved by 0.05 (a late dogleg step) through
  :class:`reference.face.MuscleFace` (tangent predictor, kept factorisation);
* a new PARDISO solver object with the path of MKL given (what ``reference.linalg`` sets) against
  pypardiso's own search for the library (it walks the directory tree under ``sys.prefix`` at
  every solver it makes, one per Newton step).

    python benchmarks/bench_ict_evaluation.py [--ict PATH] [--model tiny]

``--model`` runs it on an embedded stylised face instead (a smoke test, seconds); the ICT run
takes a few minutes here.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from reference import cli, face, heldout, io, quasistatics

ICT = Path(__file__).resolve().parents[1].parent / "shared" / "ict_face" / "ict_face.npz"


def _setup(args):
    if args.model:
        model = io.load_default(args.model)
        from reference.anatomy import Anatomy
        from reference.rig import Rig

        anatomy, rig = Anatomy.from_model(model), Rig.from_model(model)
        return model, anatomy, rig, "AU12_L"
    h = heldout.make_heldout(args.ict)
    return h.model, h.simulation.anatomy, h.rig, "mouthSmile_R"


def _pardiso_ratio(repeats: int = 3):
    """Seconds to make a pypardiso solver object with and without MKL's path given."""
    try:
        import pypardiso
    except ImportError:
        return None
    times = {}
    saved = os.environ.get("PYPARDISO_MKL_RT")
    for label, value in (("path given", saved), ("pypardiso's search", None)):
        if value is None:
            os.environ.pop("PYPARDISO_MKL_RT", None)
        else:
            os.environ["PYPARDISO_MKL_RT"] = value
        t = time.perf_counter()
        for _ in range(repeats):
            pypardiso.PyPardisoSolver(mtype=2)
        times[label] = (time.perf_counter() - t) / repeats
    if saved is not None:
        os.environ["PYPARDISO_MKL_RT"] = saved
    return times


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ict", default=str(ICT), help="the ICT rig (ict_face.npz; default ../shared's)")
    p.add_argument("--model", default=None, choices=io.DEFAULT_MODELS,
                   help="an embedded model instead of the ICT rig")
    args = p.parse_args(argv)
    if not args.model:  # the rig is read only without --model
        args.ict = p.check("--ict", args.ict, cli.existing_file)
    model, anatomy, rig, shape = _setup(args)
    b = rig.weights(**{shape: 0.5})
    j = np.zeros(6)
    print(f"{model!r}: {len(anatomy.tets)} tets; a cold solve of {shape} at 0.5 from the rig's warm start")
    sims = {}
    for label, clear in (("teeth clear of the rig's shapes", True), ("teeth placed at rest only", False)):
        contacts = quasistatics.default_contacts(anatomy, model, clear_rig_shapes=clear)
        sim = quasistatics.MuscleSimulation(anatomy, rig, collisions=contacts)
        t = time.perf_counter()
        res = sim.solve(b, j, raise_on_failure=False, max_iter=60)
        print(f"    {label:32s} {res.iterations:3d} Newton steps {time.perf_counter() - t:7.1f} s   "
              f"converged {res.converged}, {res.inverted} tets inverted and {res.flattened} flattened at the answer")
        sims[label] = sim
    sim = sims["teeth clear of the rig's shapes"]
    mf = face.MuscleFace(sim)
    w = np.concatenate([b, j])
    mf.evaluate(w)  # converged state and kept factorisation at w
    dw = np.zeros_like(w)
    dw[rig.names.index(shape)] = 0.05
    t = time.perf_counter()
    mf.evaluate(w + dw)
    res = mf._result
    print(f"a fit's evaluation (controls moved by 0.05): {res.iterations} Newton steps, "
          f"{time.perf_counter() - t:.1f} s")
    times = _pardiso_ratio()
    if times:
        a, b_ = times["path given"], times["pypardiso's search"]
        print(f"a new PARDISO solver: {a * 1e3:.2f} ms with MKL's path given, {b_ * 1e3:.0f} ms with pypardiso's "
              f"search ({b_ / max(a, 1e-9):.0f}x)")


if __name__ == "__main__":
    cli.run(main)
