"""The lifetime of the factorisations: who holds one, and when its memory comes back.

A factorisation of ``H_UU`` is the largest thing a simulated face holds (PARDISO keeps its
factors in MKL's own memory, outside Python's reach).  Each has one owner
(``docs/design-notes.md``): a solve frees every factorisation it does not hand to its result;
a result asked to keep one (``keep_factorisation=True``) owns it until
:meth:`reference.quasistatics.QuasistaticResult.release`; the simulated face
(:class:`reference.face.MuscleFace`) keeps its last result's, for the Jacobian and the next
start's tangent, and releases it before the next solve builds another.

This script walks the stylised face through what a fit does, and after each stage records the
process's resident memory, the factorisations alive (solvers made and not yet closed or
collected) and the memory their factors hold by PARDISO's own count:

    built            the simulation, precomputed (its Poisson and harmonic solvers are SuperLU's
                     or PARDISO's, kept for the muscle blendshapes)
    solve, kept      a solve that keeps its factorisation: its result owns one
    Jacobian         dX/dp through that factorisation: no new one
    released         result.release(): freed
    fit steps        three evaluations and Jacobians of the simulated face at nearby controls:
                     one factorisation alive after each, never two
    face released    MuscleFace.release(): none left but the precomputation's

    python benchmarks/bench_memory.py [--columns 49] [--json benchmarks/results/memory_small.json]

``python benchmarks/report.py`` makes ``docs/results/memory.md`` of the JSON.
"""

from __future__ import annotations

import gc
import json
import os
import platform
import sys
import time
import weakref
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from reference import cli  # noqa: E402  (after the path above)

SMILE = {"AU12_L": 0.5, "AU12_R": 0.5, "AU24": 0.5}


def rss_gb() -> float:
    """This process's resident memory now (GB)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9


class Census:
    """Every :class:`reference.linalg.SPDSolver` made from now on, held weakly: the ones alive
    are those neither closed nor collected."""

    def __init__(self):
        from reference import linalg

        self._made = weakref.WeakSet()
        self._init = linalg.SPDSolver.__init__
        made, init = self._made, self._init

        def counted(solver, *args, **kwargs):
            init(solver, *args, **kwargs)
            made.add(solver)

        linalg.SPDSolver.__init__ = counted

    def stop(self) -> None:
        """Stop counting (the solver class as it was)."""
        from reference import linalg

        linalg.SPDSolver.__init__ = self._init

    def alive(self) -> list:
        return [s for s in list(self._made) if not s.closed]

    @staticmethod
    def factor_mb(solver) -> float:
        """The memory a PARDISO solver's factors hold (MB): its analysis and numerical factors by
        MKL's count (``iparm(16) + iparm(17)``, kB); 0 for the other backends (their factors
        live in Python objects, counted by the resident memory)."""
        handle = getattr(solver, "_pardiso", None)
        if handle is None:
            return 0.0
        return float(handle.iparm[15] + handle.iparm[16]) / 1024


def main(argv=None) -> int:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--columns", type=cli.positive_int, default=49,
                   help="grid columns of the stylised face (odd; 3 layers: tets ~ 27.8 columns^2)")
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the stages here")
    args = p.parse_args(argv)
    census = Census()  # before any solver is made
    try:
        return _walk(args, census, argv)
    finally:
        census.stop()


def _walk(args, census: Census, argv) -> int:
    """The stages, recorded after each; the JSON when asked."""
    from data_small import make_face
    from reference import builder, io
    from reference import quasistatics as qs
    from reference.face import MuscleFace

    rows, t0 = [], time.perf_counter()

    def record(stage: str, owner: str) -> None:
        alive = census.alive()
        row = {"stage": stage, "owner": owner, "seconds": time.perf_counter() - t0, "rss_gb": rss_gb(),
               "alive": len(alive), "factor_mb": sum(census.factor_mb(s) for s in alive),
               "backends": sorted(s.backend for s in alive)}
        rows.append(row)
        print(f"{stage:16s} {row['rss_gb']:6.2f} GB  {row['alive']} alive ({', '.join(row['backends']) or '-'}), "
              f"factors {row['factor_mb']:7.1f} MB  [{owner}]", flush=True)

    surface = io.FaceModel(make_face.make_face(args.columns), source=f"make_face({args.columns})")
    anat = builder.build(surface, layers=3)
    sim = qs.MuscleSimulation.from_model(surface, anat)
    rig = sim.rig
    b, j = rig.weights(**SMILE), np.array([0.03, 0, 0, 0, 0, 0])
    sim.warm_start(b, j)  # the harmonic fill's factorisation, made once
    record("built", "the simulation's precomputation")
    result = sim.solve(b, j, keep_factorisation=True)
    record("solve, kept", "the result")
    from reference.sensitivities import Sensitivity

    sens = Sensitivity(sim, result, b, j)
    sens.dX_dp()
    del sens
    record("Jacobian", "the result (dX/dp used its factorisation)")
    result.release()
    record("released", "nobody: result.release()")
    del result
    face = MuscleFace(sim)
    w = np.concatenate([b, j])
    rng = np.random.default_rng(0)
    for k in range(3):
        w_k = w + 0.02 * k * np.concatenate([rng.uniform(0, 1, rig.n_shapes), np.zeros(6)])
        face.evaluate(w_k)
        face.jacobian(w_k)
        record(f"fit step {k + 1}", "the face's last result")
    face.release()
    record("face released", "nobody: MuscleFace.release()")
    del face
    gc.collect()
    record("face dropped", "-")
    if args.json:
        out = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                           "machine": platform.machine()},
               "date": time.strftime("%Y-%m-%d"), "command": "python benchmarks/bench_memory.py " + " ".join(argv or sys.argv[1:]),
               "tets": len(anat.tets), "free_dofs": int(len(sim.problem.free_dofs)), "rows": rows}
        Path(args.json).write_text(json.dumps(out, indent=1))
        print("wrote", args.json)
    return 0


if __name__ == "__main__":
    cli.run(main)
