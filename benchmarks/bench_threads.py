"""Benchmark of the answers' independence of the thread count, and of its cost.

The quasistatic answer X and the full Jacobian dX/dp of one solve (bench_sensitivities.py's
smile, from the rig's warm start), each computed in a fresh process per thread count
(``OMP_NUM_THREADS``, ``MKL_NUM_THREADS`` and ``OPENBLAS_NUM_THREADS`` set to it, and
``MKL_DYNAMIC=FALSE`` so that MKL uses that many even above the cores), in three modes of the
sparse solver (``reference/linalg.py``):

    invariant   MKL's conditional numerical reproducibility (MKL_CBWR=AUTO) and PARDISO's blocks
                of right-hand sides padded to whole groups per thread: the library's default
    cnr         MKL_CBWR=AUTO, blocks unpadded (linalg.THREAD_INVARIANT = False)
    off         neither (MKL_CBWR empty): MKL's own default

For each mode: whether X and dX/dp are the same to the bit across the thread counts, and in two
processes with the same count (the largest), with the largest differences where they are not.
Then the cost, as ratios in the same run.  ``invariant`` and ``cnr`` differ only inside a process
(the padding), so one process builds a simulation for each and times them in turn, a solve and a
dX/dp each, ``--repeats`` times: ``ratio.cnr`` is the median of those paired ratios.  The
padding's own cost shows better alone: the same processes solve dX/dp's block with one
factorisation, padded and not, in turn (``padding``: the paired ratio, and the extra seconds as a
share of the unpadded solve + dX/dp).  ``off`` needs a process of its own (MKL reads MKL_CBWR
when it loads): ``ratio.off`` is a ratio of medians over ``--rounds`` processes of each kind, run
in turn, and carries the machine's noise between processes.  The first one-thread process also
records how PARDISO's solve groups the columns of a block (``rhs_groups``: for a block of w
columns, ``=`` where a column has the bits it has in a block of 16, ``x`` where it does not).

    python benchmarks/bench_threads.py --json benchmarks/results/threads_small.json
    python benchmarks/bench_threads.py --model tiny --rounds 1 --repeats 1   # a quick look
    python benchmarks/bench_threads.py --threads 1,2,3,4                     # above the cores too
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from reference import cli, io  # noqa: E402  (after the path above)

MODES = ("invariant", "cnr", "off")
PROCESS = {"invariant": "auto", "cnr": "auto", "off": "off"}  # the modes one process can hold
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
BLOCK_PAIRS = 10  # dX/dp's block solve, padded and not, per process (a fraction of a second each)


def environment(kind: str, threads: int) -> dict:
    """The environment of one measuring process: the thread count, and MKL's reproducibility
    mode (read when MKL loads, so it cannot change inside a process)."""
    env = dict(os.environ)
    env.update({name: str(threads) for name in THREAD_VARIABLES})
    env["MKL_DYNAMIC"] = "FALSE"
    env["MKL_CBWR"] = "" if kind == "off" else "AUTO"
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def one(modes: list[str], threads: int, model_name: str, repeats: int, out: Path, groups: bool) -> dict:
    """In a process started by :func:`in_subprocess`: a simulation per mode (built in that mode:
    the blendshape basis is a block solve too), then ``repeats`` times a solve and dX/dp in each,
    the modes in turn; the last X and dX/dp of each go to ``out`` (an .npz) for the parent."""
    from reference import linalg
    from reference import quasistatics as qs
    from reference import sensitivities as sens

    model = io.load_default(model_name)
    sims = {}
    for m in modes:
        linalg.THREAD_INVARIANT = m == "invariant"
        sims[m] = qs.MuscleSimulation.from_model(model)
    r = sims[modes[0]].rig
    b = r.weights(AU12_L=0.8, AU12_R=0.8, AU24=1.0, AU18=0.2)
    j = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    times = {m: {"solve_s": [], "jacobian_s": []} for m in modes}
    answers, same, S = {}, True, None
    for k in range(repeats):
        for m in (modes if k % 2 == 0 else modes[::-1]):  # alternating, so that neither always goes first
            linalg.THREAD_INVARIANT = m == "invariant"
            t = time.perf_counter()
            res = sims[m].solve(b, j, tol=1e-9)
            times[m]["solve_s"].append(time.perf_counter() - t)
            t = time.perf_counter()
            S = sens.Sensitivity(sims[m], res, b, j)
            D = S.dX_dp()
            times[m]["jacobian_s"].append(time.perf_counter() - t)
            if m in answers:
                same = same and np.array_equal(answers[m][0], res.X) and np.array_equal(answers[m][1], D)
            answers[m] = (res.X, D)
    np.savez(out, **{f"{m}_{key}": value for m in modes for key, value in zip(("X", "D"), answers[m])})
    if "invariant" in modes and "cnr" in modes:  # the padding alone: dX/dp's block solve, padded and not, in turn
        g = S.force_derivative()
        block = {"invariant": [], "cnr": []}
        for k in range(2 * BLOCK_PAIRS):
            m = ("invariant", "cnr")[k % 2] if k % 4 < 2 else ("cnr", "invariant")[k % 2]
            linalg.THREAD_INVARIANT = m == "invariant"
            t = time.perf_counter()
            S.solver.solve(g)
            block[m].append(time.perf_counter() - t)
        times["block_solve_s"] = block
    row = {"modes": modes, "threads": threads, "times": times, "repeats_identical": bool(same),
           "backend": S.solver.backend, "newton": int(res.iterations), "unknowns": int(S.solver.n),
           "columns": int(D.shape[1]), "mkl_threads": linalg._mkl_threads() if linalg.pypardiso else None,
           "mkl_cbwr": os.environ.get("MKL_CBWR")}
    if groups and S.solver.backend == "pardiso":
        row["rhs_groups"] = rhs_groups(S)
    return row


def rhs_groups(S) -> dict:
    """For w = 1..8: which columns of a w-column block have the bits they have in a 16-column block
    (PARDISO unpadded, this process's thread count)."""
    from reference import linalg

    g = S.force_derivative()
    width = min(16, g.shape[1])
    block = np.ascontiguousarray(g[:, :width])
    saved, linalg.THREAD_INVARIANT = linalg.THREAD_INVARIANT, False
    try:
        wide = S.solver.solve(block)
        rows = {}
        for w in range(1, min(8, width) + 1):
            x = S.solver.solve(block[:, :w]).reshape(len(block), -1)
            rows[str(w)] = "".join("=" if np.array_equal(x[:, k], wide[:, k]) else "x" for k in range(w))
    finally:
        linalg.THREAD_INVARIANT = saved
    return rows


def in_subprocess(modes: list[str], threads: int, model_name: str, repeats: int, out: Path, groups: bool) -> dict:
    """One measuring process (this script with ``--one``) and the row it printed."""
    cmd = [sys.executable, __file__, "--one", ",".join(modes), str(threads), str(out), "--model", model_name,
           "--repeats", str(repeats)] + (["--groups"] if groups else [])
    proc = subprocess.run(cmd, env=environment(PROCESS[modes[0]], threads), capture_output=True, text=True, cwd=ROOT)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"the {','.join(modes)} process on {threads} thread(s) failed (exit {proc.returncode}): "
                           f"{tail[0]}")
    return json.loads(lines[-1][len("RESULT "):])


def difference(a: Path, b: Path, mode: str) -> dict:
    """How two processes' X and dX/dp in ``mode`` differ: bitwise equal, the largest difference,
    that relative to the largest entry, and the share of entries that differ."""
    out = {}
    with np.load(a) as A, np.load(b) as B:
        for key, name in (("X", "X"), ("D", "dX_dp")):
            x, y = A[f"{mode}_{key}"], B[f"{mode}_{key}"]
            d = np.abs(x - y)
            out[name] = {"bitwise": bool(np.array_equal(x, y)), "max_abs": float(d.max()),
                         "max_rel": float(d.max() / max(np.abs(x).max(), 1e-300)),
                         "share_differing": float(np.mean(x != y))}
    return out


def median(values) -> float:
    return float(np.median(values))


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS)
    p.add_argument("--threads", type=cli.listed(cli.positive_int), default=[1, 2],
                   help="comma-separated thread counts to compare (at least two)")
    p.add_argument("--rounds", type=cli.positive_int, default=3, help="processes of each kind per thread count")
    p.add_argument("--repeats", type=cli.positive_int, default=3, help="solves and Jacobians per mode and process")
    p.add_argument("--modes", type=cli.names(MODES), default=list(MODES),
                   help="comma-separated, of: " + ", ".join(MODES))
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the result here")
    p.add_argument("--one", nargs=3, metavar=("MODES", "THREADS", "OUT"), help=argparse.SUPPRESS)
    p.add_argument("--groups", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        modes, threads, out = args.one
        row = one(p.check("--one", modes, cli.names(MODES)), p.check("--one", threads, cli.positive_int),
                  args.model, args.repeats, Path(out), args.groups)
        print("RESULT " + json.dumps(row), flush=True)
        return row
    counts = list(dict.fromkeys(args.threads))
    if len(counts) < 2:
        p.error(f"--threads: expected at least two different counts, got {','.join(map(str, counts))}")
    modes = [m for m in MODES if m in args.modes]
    kinds = {}  # process kind -> the modes it measures
    for m in modes:
        kinds.setdefault(PROCESS[m], []).append(m)
    top = max(counts)
    rows = {(kind, t): [] for kind in kinds for t in counts}
    result = {"model": args.model, "threads": counts, "rounds": args.rounds, "repeats": args.repeats,
              "modes": {}, "machine": machine(), "date": time.strftime("%Y-%m-%d")}
    with tempfile.TemporaryDirectory(prefix="bench_threads_") as tmp:
        files = {}
        for k in range(args.rounds):
            for t in counts:
                for kind, ms in kinds.items():  # in turn, so that the machine's load falls on each kind alike
                    out = Path(tmp) / f"{kind}_{t}_{k}.npz"
                    groups = k == 0 and t == counts[0] and ms is next(iter(kinds.values()))
                    row = in_subprocess(ms, t, args.model, args.repeats, out, groups)
                    rows[kind, t].append(row)
                    files[kind, t, k] = out
                    print(f"round {k + 1}/{args.rounds}, {t} thread(s), " + ", ".join(
                        f"{m}: solve {median(row['times'][m]['solve_s']):.2f} s, dX/dp "
                        f"{median(row['times'][m]['jacobian_s']):.3f} s" for m in ms)
                        + f" (MKL threads {row['mkl_threads']})", flush=True)
                    if "rhs_groups" in row:
                        result["rhs_groups"] = row["rhs_groups"]
        first = rows[PROCESS[modes[0]], counts[0]][0]
        result.update(unknowns=first["unknowns"], columns=first["columns"], newton=first["newton"],
                      backend=first["backend"])
        for m in modes:
            kind = PROCESS[m]
            entry = {"across_threads": {f"{counts[0]}-{t}": difference(files[kind, counts[0], 0],
                                                                        files[kind, t, 0], m) for t in counts[1:]},
                     "repeats_identical": all(r["repeats_identical"] for t in counts for r in rows[kind, t]),
                     "timing": {}}
            if args.rounds > 1:
                last = args.rounds - 1
                entry["same_threads"] = {str(top): difference(files[kind, top, 0], files[kind, top, last], m)}
            for t in counts:
                solve = [s for r in rows[kind, t] for s in r["times"][m]["solve_s"]]
                jac = [s for r in rows[kind, t] for s in r["times"][m]["jacobian_s"]]
                entry["timing"][str(t)] = {"solve_s": median(solve), "jacobian_s": median(jac),
                                           "total_s": median([a + b for a, b in zip(solve, jac)])}
            result["modes"][m] = entry
    if "invariant" in modes:
        result["ratio"] = {other: {str(t): ratio(result, rows, other, t) for t in counts} for other in modes[1:]}
        if "cnr" in modes:
            result["padding"] = {str(t): padding(result, rows, t) for t in counts}
    report(result)
    if args.json:
        io.write_atomic(args.json, json.dumps(result, indent=1) + "\n")
    return result


def ratio(result: dict, rows: dict, other: str, t: int) -> dict:
    """``invariant`` over ``other`` on ``t`` threads, for a solve and its dX/dp together and for
    dX/dp alone: the median of the paired ratios where the same processes timed both in turn,
    else the ratio of the medians over processes."""
    if PROCESS[other] != "auto":
        mine, theirs = (result["modes"][m]["timing"][str(t)] for m in ("invariant", other))
        return {"paired": False, **{key: mine[key] / theirs[key] for key in ("total_s", "jacobian_s")}}
    total, jacobian = [], []
    for r in rows["auto", t]:
        a, b = r["times"]["invariant"], r["times"][other]
        for i in range(len(a["solve_s"])):
            total.append((a["solve_s"][i] + a["jacobian_s"][i]) / (b["solve_s"][i] + b["jacobian_s"][i]))
            jacobian.append(a["jacobian_s"][i] / b["jacobian_s"][i])
    return {"paired": True, "total_s": median(total), "jacobian_s": median(jacobian)}


def padding(result: dict, rows: dict, t: int) -> dict:
    """The padding's own cost on ``t`` threads: dX/dp's block solve padded and not (the same
    factorisation, in turn), and the extra seconds as a share of an unpadded solve and dX/dp."""
    padded = [x for r in rows["auto", t] for x in r["times"]["block_solve_s"]["invariant"]]
    plain = [x for r in rows["auto", t] for x in r["times"]["block_solve_s"]["cnr"]]
    total = result["modes"]["cnr"]["timing"][str(t)]["total_s"]
    return {"block_solve_s": median(plain), "padded_block_solve_s": median(padded),
            "block_ratio": median([a / b for a, b in zip(padded, plain)]),
            "share_of_total": (median(padded) - median(plain)) / total}


def report(result: dict) -> None:
    print(f"\n{result['model']} face: {result['unknowns']} unknowns, {result['columns']} columns of dX/dp, "
          f"{result['newton']} Newton steps, solver {result['backend']}")
    for m, entry in result["modes"].items():
        parts = []
        for pair, d in entry["across_threads"].items():
            parts.append(f"threads {pair}: X " + ("bitwise" if d["X"]["bitwise"] else f"{d['X']['max_rel']:.1e} rel")
                         + ", dX/dp " + ("bitwise" if d["dX_dp"]["bitwise"] else f"{d['dX_dp']['max_rel']:.1e} rel"))
        for count, d in entry.get("same_threads", {}).items():
            parts.append(f"two processes on {count}: " + ("bitwise" if d["X"]["bitwise"] and d["dX_dp"]["bitwise"]
                                                          else "differ"))
        print(f"{m:9s} " + "; ".join(parts))
        for t, tm in entry["timing"].items():
            print(f"{'':9s} {t} thread(s): solve {tm['solve_s']:.2f} s, dX/dp {tm['jacobian_s']:.3f} s, "
                  f"both {tm['total_s']:.2f} s")
    for other, by in result.get("ratio", {}).items():
        how = "paired, in the same processes" if next(iter(by.values()))["paired"] else "medians over processes"
        print(f"invariant / {other} ({how}): " + ", ".join(
            f"{t} thread(s) {r['total_s']:.3f} (dX/dp alone {r['jacobian_s']:.3f})" for t, r in by.items()))
    for t, pad in result.get("padding", {}).items():
        print(f"the padding alone, {t} thread(s): dX/dp's block solve {pad['block_solve_s']:.3f} s unpadded, "
              f"{pad['padded_block_solve_s']:.3f} s padded (paired ratio {pad['block_ratio']:.3f}), "
              f"{100 * pad['share_of_total']:+.1f}% of solve + dX/dp")
    if "rhs_groups" in result:
        print("PARDISO's groups of columns (w: =, the bits of a 16-column block): "
              + " ".join(f"{w}:{s}" for w, s in result["rhs_groups"].items()))


def machine() -> dict:
    import scipy

    return {"cpus": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "processor": platform.processor() or platform.machine()}


if __name__ == "__main__":
    cli.run(main)
