"""What the oracle's harness costs: ``oracle check`` of one backend in this process against the
same check with the backend in a worker process (``reference.oracle.check`` given the backend by
name, as the command line gives it), in the same run.

Each timed check starts from nothing built: the cases, the reference's memo of solves and the
tiny face's pressed lips are cleared first, as in a fresh ``python -m reference oracle check``.
The default backend is the reference itself (``backends/reference_backend.py``): in this process
it reads the answers of the solves that the reference's side has just made, in a worker it makes
its own, so this is the harness's worst case.  The ratio is harnessed / in-process, of the best
of ``--repeat`` runs of each, alternated; on a machine shared with other work the ratio of CPU
time (this process's and the worker's) is the steadier number.

    python benchmarks/bench_oracle.py                       # every case, the reference backend
    python benchmarks/bench_oracle.py --backend backends/jax_backend.py --repeat 1 --json out.json
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from reference import cli, io, oracle
from reference.errors import InputError

HERE = Path(__file__).resolve().parent
DEFAULT_BACKEND = HERE.parent / "backends" / "reference_backend.py"


def _fresh() -> None:
    """Forget what a previous check built (the cases, the memo of solves, the pressed lips)."""
    oracle._CASES.clear()
    oracle._SOLVED.clear()
    oracle._CONTACT_STATE.clear()


def _cpu() -> float:
    """CPU seconds of this process and of its ended children (the worker, once joined)."""
    try:
        import resource
    except ImportError:  # not on Windows: this process's own
        return time.process_time()
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def timed_check(backend, cases, timeout):
    """Wall-clock and CPU seconds of one check from nothing built, and its rows."""
    _fresh()
    t0, c0 = time.perf_counter(), _cpu()
    rows = oracle.check(backend, cases, timeout=timeout)
    return time.perf_counter() - t0, _cpu() - c0, rows


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", default=str(DEFAULT_BACKEND), help="a backend's .py file or module name")
    p.add_argument("--cases", default=None, help="glob(s) over case or function names, comma-separated "
                                                 "(default all)")
    p.add_argument("--repeat", type=cli.positive_int, default=2, help="runs of each check; the best is kept")
    p.add_argument("--json", default=None, type=cli.writable_output,
                   help="write the times, the ratio and the slowest cases here")
    args = p.parse_args(argv)
    try:  # a backend that does not load is a bad flag, refused before the work
        module = oracle.load_backend(args.backend)
    except InputError as err:
        p.error(str(err))
    oracle.select(args.cases)  # an unknown case is refused in one line (by cli.run) once the cases are built
    runs = {"in_process": [], "harnessed": []}
    cpu = {"in_process": [], "harnessed": []}
    rows = {}
    for _ in range(args.repeat):
        for label, backend in (("in_process", module), ("harnessed", args.backend)):
            seconds, cpu_seconds, rows[label] = timed_check(backend, args.cases, oracle.TIMEOUT)
            runs[label].append(seconds)
            cpu[label].append(cpu_seconds)
            print(f"{label:11s} {seconds:7.2f} s ({cpu_seconds:6.2f} s CPU)  "
                  f"{oracle.format_rows(rows[label]).splitlines()[-1]}", flush=True)
    best = {label: min(seconds) for label, seconds in runs.items()}
    statuses = {label: [r.status for r in rows[label]] for label in rows}
    same = statuses["in_process"] == statuses["harnessed"]
    ratio = best["harnessed"] / best["in_process"]
    cpu_ratio = min(cpu["harnessed"]) / min(cpu["in_process"])
    slowest = sorted((r for r in rows["harnessed"] if np.isfinite(r.backend_s)), key=lambda r: -r.backend_s)[:5]
    print(f"best of {args.repeat}: in-process {best['in_process']:.2f} s, harnessed {best['harnessed']:.2f} s, "
          f"ratio {ratio:.2f} (of CPU time {cpu_ratio:.2f}); the same statuses: {same}")
    print("slowest cases in the worker: " + ", ".join(f"{r.case} {r.backend_s:.2f} s" for r in slowest))
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                          "machine": platform.machine(),  # the load: other work sharing the cores
                          "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None},
              "backend": os.path.relpath(args.backend, HERE.parent) if Path(args.backend).is_file() else args.backend,
              "cases": args.cases, "repeat": args.repeat, "in_process_s": best["in_process"],
              "harnessed_s": best["harnessed"], "ratio": ratio, "runs_s": runs,
              "cpu_ratio": cpu_ratio, "cpu_runs_s": cpu, "same_statuses": same,
              "statuses": {s: statuses["harnessed"].count(s) for s in oracle.STATUSES},
              "slowest": [{"case": r.case, "backend_s": r.backend_s} for r in slowest]}
    if args.json:
        io.write_atomic(args.json, json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    cli.run(main)
