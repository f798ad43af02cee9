"""What the oracle's harness costs: ``oracle check`` of one backend in this process against the
same check with the backend in a worker process (``reference.oracle.check`` given the backend by
name, as the command line gives it), in the same run.

Each timed check starts from nothing built: the cases, the reference's memo of solves and the
tiny face's pressed lips are cleared first, as in a fresh ``python -m reference oracle check``.
The default backend is the reference itself (``backends/reference_backend.py``): in this process
it reads the answers of the solves that the reference's side has just made, in a worker it makes
its own, so this is the harness's worst case.  The ratio is harnessed / in-process, of the best
of ``--repeat`` runs of each, alternated.

    python benchmarks/bench_oracle.py                       # every case, the reference backend
    python benchmarks/bench_oracle.py --backend backends/jax_backend.py --repeat 1 --json out.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from reference import oracle

HERE = Path(__file__).resolve().parent
DEFAULT_BACKEND = HERE.parent / "backends" / "reference_backend.py"


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {text!r}")
    return value


def _fresh() -> None:
    """Forget what a previous check built (the cases, the memo of solves, the pressed lips)."""
    oracle._CASES.clear()
    oracle._SOLVED.clear()
    oracle._CONTACT_STATE.clear()


def timed_check(backend, cases, timeout):
    _fresh()
    t0 = time.perf_counter()
    rows = oracle.check(backend, cases, timeout=timeout)
    return time.perf_counter() - t0, rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--backend", default=str(DEFAULT_BACKEND), help="a backend's .py file or module name")
    p.add_argument("--cases", default=None, help="glob(s) over case or function names (default all)")
    p.add_argument("--repeat", type=_positive_int, default=2, help="runs of each check; the best is kept")
    p.add_argument("--json", default=None, help="write the times, the ratio and the slowest cases here")
    args = p.parse_args(argv)
    try:  # every flag checked before the minutes of work
        module = oracle.load_backend(args.backend)
        oracle.select(args.cases)
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).touch()
    except (oracle.InputError, OSError) as err:
        print(f"error: {' '.join(str(err).split())}", file=sys.stderr)
        return 2
    best = {"in_process": np.inf, "harnessed": np.inf}
    rows = {}
    for _ in range(args.repeat):
        for label, backend in (("in_process", module), ("harnessed", args.backend)):
            seconds, rows[label] = timed_check(backend, args.cases, oracle.TIMEOUT)
            best[label] = min(best[label], seconds)
            print(f"{label:11s} {seconds:7.2f} s  {oracle.format_rows(rows[label]).splitlines()[-1]}", flush=True)
    statuses = {label: [r.status for r in rows[label]] for label in rows}
    same = statuses["in_process"] == statuses["harnessed"]
    ratio = best["harnessed"] / best["in_process"]
    slowest = sorted((r for r in rows["harnessed"] if np.isfinite(r.backend_s)), key=lambda r: -r.backend_s)[:5]
    print(f"best of {args.repeat}: in-process {best['in_process']:.2f} s, harnessed {best['harnessed']:.2f} s, "
          f"ratio {ratio:.2f}; the same statuses: {same}")
    print("slowest cases in the worker: " + ", ".join(f"{r.case} {r.backend_s:.2f} s" for r in slowest))
    result = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                          "machine": platform.machine()},
              "backend": os.path.relpath(args.backend, HERE.parent) if Path(args.backend).is_file() else args.backend,
              "cases": args.cases, "repeat": args.repeat, "in_process_s": best["in_process"],
              "harnessed_s": best["harnessed"], "ratio": ratio, "same_statuses": same,
              "statuses": {s: statuses["harnessed"].count(s) for s in oracle.STATUSES},
              "slowest": [{"case": r.case, "backend_s": r.backend_s} for r in slowest]}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    out = main()
    sys.exit(out if isinstance(out, int) else 0)
