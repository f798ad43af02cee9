"""The size ladder up to the paper's scale (issue 15): every stage of the chain, timed and sized.

The paper's model has 302,235 vertices, 1,470,102 tets and 146 blendshapes.  This script builds
the stylised face at a ladder of sizes (``make_face(columns)``, 3 prism layers: about 30k, 150k,
500k and 1.5M tets), with 20 or 146 shapes (the extra 126 are mixes of the face's own 20,
seeded), and measures at each size, in a fresh process so that the peak memory is that size's:

    build         the surface and its anatomy (flesh, bones, muscles, fibres, curves)
    precompute    the muscle blendshapes (Eq. 7-11: one Poisson factorisation, all shapes in a
                  block), the FVM pattern, the contacts
    solve         one quasistatic solve of a moderate smile (Eq. 6) from the rig's warm start:
                  Newton steps, and per step the stiffness assembly and the factorisation
    jacobian      the full dX/dp (K + 6 columns; one block solve with the solve's kept solver)
    adjoint       one adjoint gradient (one more solve)
    render        the skin at 1920 x 1080 and its image Jacobian dI/dw (K + 6 columns)

    fit_iteration one dogleg iteration of a geometry fit (Eq. 12-13) of the simulated face to
                  the rig's skin at another expression

with the wall time and the peak resident memory of each stage, then the growth exponent of
each (a least-squares fit of log time against log tets).  Side by side, in the same run: the
element stiffness against JAX's per-tet Hessian of the same energy (``jit(vmap(hessian))``,
if JAX is installed) and against a per-element Python loop; the full Jacobian against central
finite differences (two columns, scaled); the Newton step against the bare factorisation of its
matrix; PARDISO against SuperLU and CHOLMOD on the Newton matrix (every backend of ``SPDSolver``
that imports), its factorisation and a block solve of ``dX/dp``'s width.

The muscle tracks are weighted by volume (``track_weighting="volume"``, ``--tracks``): with a
spring of the same stiffness at every muscle vertex (``--tracks vertex``, Eq. 5 as the paper
writes it for its one mesh) the tracks stiffen with the vertex count while the flesh does not,
so each rung would solve a different problem (at 500k tets the smile inverted 80 tets at the
mouth corners and took 16 Newton steps instead of 6).

    python benchmarks/bench_scale.py                        # 30k, 150k, 500k; 20 and 146 shapes
    python benchmarks/bench_scale.py --sizes 1.5M --shapes 146 --fd-columns 0   # about 25 minutes, 16.4 GB
    python benchmarks/bench_scale.py --columns 15 --shapes 20   # a quick run on a tiny face

Results go to ``--json`` (default ``bench_scale.json``); ``benchmarks/results/scale_*.json`` are
the committed ones, and ``python benchmarks/report.py`` makes ``docs/results/scale.md`` of them.  Peak memory is the process's resident set, sampled every 20 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from anywhere
    sys.path.insert(0, str(ROOT))

from reference import cli, io  # noqa: E402  (after the path above)

# grid columns of make_face for each rung (odd, at least 15; 3 layers: tets ~ 27.8 columns^2)
LADDER = {"30k": 33, "150k": 73, "500k": 135, "1.5M": 229}
SMILE = {"AU12_L": 0.35, "AU12_R": 0.35}  # a moderate smile (--strength scales it)
FIT_TARGET = {"AU12_L": 0.25, "AU12_R": 0.2, "AU25": 0.1}  # the target of one geometry-fit iteration


# ----------------------------------------------------------------------------- measuring
class Peak:
    """The peak resident memory (GB) of this process while a block runs, sampled by a thread."""

    def __init__(self, every: float = 0.02):
        self.every, self.peak, self._stop = every, 0.0, threading.Event()

    @staticmethod
    def rss() -> float:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e9

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, self.rss())
            self._stop.wait(self.every)

    def __enter__(self):
        self.peak = self.rss()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss())


@contextmanager
def stage(row: dict, name: str, say=print):
    """Times a block and records its wall time and peak memory in ``row``."""
    say(f"  {name} ...", flush=True)
    t = time.perf_counter()
    with Peak() as peak:
        yield
    row[name] = time.perf_counter() - t
    row[f"{name}_peak_gb"] = peak.peak
    say(f"  {name}: {row[name]:.2f} s, peak {peak.peak:.2f} GB", flush=True)
    say("PARTIAL " + json.dumps(row), flush=True)  # what a parent keeps if this process dies later


class Tally:
    """Wraps a callable and adds up its wall time and calls."""

    def __init__(self, fn):
        self.fn, self.seconds, self.calls, self.reused = fn, 0.0, 0, 0

    def __call__(self, *args, **kw):
        t = time.perf_counter()
        try:
            out = self.fn(*args, **kw)
            self.reused += bool(getattr(out, "reused", False))  # a solver that reused an analysis
            return out
        finally:
            self.seconds += time.perf_counter() - t
            self.calls += 1


# ----------------------------------------------------------------------------- the model
def with_shapes(arrays: dict, n: int, seed: int = 0) -> dict:
    """The face's arrays with ``n`` blendshapes: its own, then mixes ``s_1 d_i + s_2 d_j`` of two
    of them (weights in [0.3, 0.7], seeded) up to ``n`` (the benchmark's stand-ins for a larger
    rig's shapes: as smooth, as local, and of the same size as the face's own)."""
    d, names = np.asarray(arrays["blendshape_deltas"]), list(map(str, arrays["blendshape_names"]))
    K = len(names)
    if n <= K:
        out = dict(arrays)
        out.update(blendshape_deltas=d[:n], blendshape_names=np.array(names[:n]),
                   blendshape_descriptions=np.asarray(arrays["blendshape_descriptions"])[:n])
        return out
    rng = np.random.default_rng(seed)
    pairs = [rng.choice(K, 2, replace=False) for _ in range(n - K)]
    weights = rng.uniform(0.3, 0.7, (n - K, 2))
    extra = np.stack([w[0] * d[i] + w[1] * d[k] for (i, k), w in zip(pairs, weights)])
    out = dict(arrays)
    out["blendshape_deltas"] = np.concatenate([d, extra])
    out["blendshape_names"] = np.array(names + [f"mix{m}_{names[i]}_{names[k]}" for m, (i, k) in enumerate(pairs)])
    out["blendshape_descriptions"] = np.concatenate(
        [np.asarray(arrays["blendshape_descriptions"]),
         np.array([f"benchmark mix of {names[i]} and {names[k]}" for i, k in pairs])])
    return out


def loop_stiffness_seconds_per_tet(fvm, X, sample: int = 200) -> float:
    """Seconds per tet of the element stiffness written one tet at a time (the plain formulas
    of ``reference.constitutive``, then the 12 x 12 block)."""
    from reference import constitutive

    F = fvm.deformation_gradients(X)
    t = time.perf_counter()
    for e in range(min(sample, len(F))):
        dP = constitutive.first_piola_derivative(F[e:e + 1], material=fvm.material)[0]
        np.einsum("ijkl,aj,bl->aibk", dP, fvm.G[e], fvm.G[e]) * fvm.vol[e]
    return (time.perf_counter() - t) / min(sample, len(F))


def jax_stiffness_seconds(F, material) -> tuple[float | None, float | None]:
    """Seconds for JAX's ``jit(vmap(hessian(psi)))`` of the isotropic energy on all tets (after
    a compiling call) and its largest relative difference from ours on a sample, or None
    without JAX."""
    from dataclasses import asdict

    from reference import constitutive

    try:
        sys.path.insert(0, str(ROOT / "backends"))
        import jax_backend
    except ImportError:
        return None, None
    fn = jax_backend._density_fns(jax_backend._key(asdict(material)))["iso_dP"]
    chunk = min(len(F), 100_000)  # in pieces of one shape (one compilation; JAX holds its own buffers)
    pieces = [F[s:s + chunk] for s in range(0, len(F), chunk)]
    pieces[-1] = np.concatenate([pieces[-1], np.broadcast_to(np.eye(3), (chunk - len(pieces[-1]), 3, 3))])
    first = np.asarray(fn(pieces[0]))  # compiles
    diff = float(np.abs(first[:1000] - constitutive.isotropic_stiffness(F[:1000], material)).max()
                 / np.abs(first[:1000]).max())
    t = time.perf_counter()
    for piece in pieces:
        np.asarray(fn(piece))
    return time.perf_counter() - t, diff


# ----------------------------------------------------------------------------- one size
def measure(columns: int, shapes: int, compare: bool, superlu_max_dofs: int, fd_columns: int, fit: bool = True,
            render_size=(1920, 1080), strength: float = 1.0, tracks: str = "volume",
            fd_max_tets: int = 200_000) -> dict:
    from data_small import make_face
    from reference import builder, io, render
    from reference import constitutive
    from reference import quasistatics as qs
    from reference import sensitivities as sens
    from reference.linalg import BACKENDS, SPDSolver
    from reference.rig import Rig

    row = {"columns": columns, "shapes": shapes, "strength": strength, "tracks": tracks}
    with stage(row, "build"):
        surface = io.FaceModel(with_shapes(make_face.make_face(columns), shapes), source=f"make_face({columns})")
        anat = builder.build(surface, layers=3)
    rig = Rig.from_model(surface)
    row.update(tets=len(anat.tets), vertices=len(anat.X), skin_vertices=anat.n_skin)
    print(f"  {row['tets']} tets, {row['vertices']} vertices, {shapes} shapes", flush=True)
    with stage(row, "precompute"):
        sim = qs.MuscleSimulation.from_model(surface, anat, qs.SimulationOptions(track_weighting=tracks))
        sim.warm_start(np.zeros(rig.n_shapes), np.zeros(6))  # the harmonic fill's factorisation
    prob = sim.problem
    hessian, energy = Tally(prob.hessian), Tally(prob._safe_energy)
    factor = Tally(qs.SPDSolver)
    prob.hessian, prob._safe_energy = hessian, energy
    qs.SPDSolver = factor
    b, j = rig.weights(**{k: strength * v for k, v in SMILE.items()}), np.zeros(6)
    try:
        with stage(row, "solve"):
            res = sim.solve(b, j, keep_factorisation=True)
    finally:
        qs.SPDSolver = SPDSolver
        del prob.hessian, prob._safe_energy
    row.update(newton=res.iterations, message=res.message, inverted=res.inverted,
               assembly_per_step=hessian.seconds / max(hessian.calls, 1),
               factor_per_step=factor.seconds / max(factor.calls, 1), factorisations=factor.calls,
               analyses_reused=factor.reused,
               energies=energy.calls, energy_seconds=energy.seconds,
               dofs=len(prob.free_dofs))
    S = sens.Sensitivity(sim, res, b, j)
    with stage(row, "jacobian"):
        D = S.dX_dp()
    c = np.zeros(res.X.size)
    c[1::3][:anat.n_skin] = 1.0  # phi = the sum of the skin's heights
    with stage(row, "adjoint"):
        g = S.adjoint(c)
    row["adjoint_vs_forward"] = float(np.abs(g - D.T @ c).max() / np.abs(g).max())
    skin_rows = (3 * np.arange(anat.n_skin)[:, None] + np.arange(3)).reshape(-1)
    dx_dw = D[skin_rows]
    del D
    x = res.X[:anat.n_skin]
    W, H = render_size
    camera = render.Camera.facing(x, W, H)
    renderer = render.Renderer(camera, surface.triangles, len(x), background=(0.1, 0.1, 0.12))
    with stage(row, "render"):
        r = renderer.render(x, surface.albedo, render.default_light())
    with stage(row, "render_jacobian"):
        J = renderer.apply_jacobian(r, dx_dw)
    row["covered_pixels"] = int(r.covered.sum())
    del J, r
    differenced = compare and fd_columns and row["tets"] <= fd_max_tets
    del g, renderer
    if compare:
        X = res.X
        F = sim.fvm.deformation_gradients(X)
        t = time.perf_counter()
        constitutive.isotropic_stiffness(F, sim.fvm.material)
        row["stiffness_elements"] = time.perf_counter() - t  # the same isotropic dP/dF as JAX's
        row["stiffness_loop"] = loop_stiffness_seconds_per_tet(sim.fvm, X) * len(F)
        row["stiffness_jax"], row["stiffness_jax_difference"] = jax_stiffness_seconds(F, sim.fvm.material)
        Hm = prob.hessian(X, sim.inputs(b, j), True)[prob.free_dofs][:, prob.free_dofs]
        row["factor_by"], row["block_solve_by"] = {}, {}
        rhs = np.random.default_rng(0).standard_normal((Hm.shape[0], rig.n_controls))  # dX/dp's width
        reference_answer = None
        for backend in BACKENDS:
            if backend == "splu" and Hm.shape[0] > superlu_max_dofs:
                continue
            best = np.inf
            for _ in range(2 if Hm.shape[0] < 100_000 else 1):  # the first call of a small one pays set-up
                t = time.perf_counter()
                solver = SPDSolver(Hm, backend)
                best = min(best, time.perf_counter() - t)
            row["factor_by"][backend] = best
            t = time.perf_counter()
            answer = solver.solve(rhs)  # all K + 6 columns as one block
            row["block_solve_by"][backend] = time.perf_counter() - t
            solver.close()
            if reference_answer is None:
                reference_answer = answer
            else:  # the backends agree (the matrix is well conditioned at the answer)
                row.setdefault("backend_difference", {})[backend] = float(
                    np.abs(answer - reference_answer).max() / np.abs(reference_answer).max())
            del answer
        del rhs, reference_answer, Hm, F
        if differenced:
            h, cols = 1e-4, np.linspace(0, rig.n_shapes - 1, fd_columns).astype(int)
            t = time.perf_counter()
            err = 0.0
            for k in cols:
                db = np.zeros(rig.n_shapes)
                db[k] = h
                Xp = sim.solve(b + db, j, X0=res.X, tol=1e-9).X.reshape(-1)
                Xm = sim.solve(b - db, j, X0=res.X, tol=1e-9).X.reshape(-1)
                col = jacobian_column(S, k)
                err = max(err, float(np.abs((Xp - Xm) / (2 * h) - col).max() / max(np.abs(col).max(), 1e-12)))
            row["jacobian_fd"] = (time.perf_counter() - t) * (rig.n_shapes + 6) / len(cols)
            row["jacobian_fd_error"] = err
    del S  # and with it the Jacobian's forces (a GB at the paper's scale): the fit builds its own
    if fit:
        from reference.face import MuscleFace
        from reference.fitting import fit_geometry

        target = rig.evaluate(rig.weights(**FIT_TARGET), j)  # the rig's skin at another expression
        face = MuscleFace(sim)
        w0 = np.concatenate([b, j])
        with stage(row, "fit_iteration"):
            fitted = fit_geometry(face, target, pose0=w0, max_iter=1)
        row["fit_rms_before_mm"] = float(10 * np.sqrt(np.mean(np.sum((res.X[:anat.n_skin] - target) ** 2, axis=1))))
        row["fit_rms_after_mm"] = 10 * fitted.report["rms_error"]
        row["fit_evaluations"] = int(fitted.result.nfev)
    row["peak_gb"] = max(v for k, v in row.items() if k.endswith("_peak_gb"))
    return row


def jacobian_column(S, k: int) -> np.ndarray:
    """Column ``k`` of dX/dp by one forward solve."""
    dp = np.zeros(S.n_controls)
    dp[k] = 1.0
    return S.jvp(dp)


def measure_render(vertices: int, shapes: int, size=(1920, 1080)) -> dict:
    """The render of a skin of about ``vertices`` vertices (the paper's 300k: the surface
    alone, ``make_face`` at the columns that give it) and its image Jacobian for all K + 6
    controls of the blendshape face."""
    from data_small import make_face
    from reference import io, render
    from reference.face import BlendshapeFace
    from reference.rig import Rig

    columns = int(np.sqrt(vertices / 1.585)) | 1  # make_face has about 1.585 columns^2 vertices
    row = {"columns": columns, "shapes": shapes, "width": size[0], "height": size[1]}
    surface = io.FaceModel(with_shapes(make_face.make_face(columns), shapes), source=f"make_face({columns})")
    face = BlendshapeFace(Rig.from_model(surface))
    w = np.zeros(face.n_controls)
    w[:shapes] = face.rig.weights(**SMILE)
    x = face.evaluate(w)
    dx_dw = face.jacobian(w)
    row.update(vertices=len(x), triangles=len(surface.triangles))
    print(f"  the render of a {len(x)}-vertex skin at {size[0]} x {size[1]}:", flush=True)
    renderer = render.Renderer(render.Camera.facing(x, *size), surface.triangles, len(x), background=(0.1, 0.1, 0.12))
    with stage(row, "render"):
        r = renderer.render(x, surface.albedo, render.default_light())
    with stage(row, "render_jacobian"):
        renderer.apply_jacobian(r, dx_dw)
    row["covered_pixels"] = int(r.covered.sum())
    return row


# ----------------------------------------------------------------------------- the ladder
STAGES = ["build", "precompute", "solve", "jacobian", "adjoint", "render", "render_jacobian", "fit_iteration"]


def exponents(rows: list[dict], keys) -> dict:
    """Per key, the slope of log(value) against log(tets) over the rows (at least two sizes)."""
    out = {}
    for key in keys:
        pts = [(r["tets"], r[key]) for r in rows if r.get(key)]
        if len(pts) >= 2 and len({p[0] for p in pts}) >= 2:
            t, v = np.log(np.array(pts, float)).T
            out[key] = float(np.polyfit(t, v, 1)[0])
    return out


def table(rows: list[dict]) -> str:
    """The ladder as a fixed-width table (seconds; per Newton step for assembly and factor)."""
    head = (f"{'tets':>9} {'K':>4} {'build':>7} {'precomp':>7} {'Newton':>6} {'assembly':>8} {'factor':>7} "
            f"{'solve':>7} {'dX/dp':>7} {'adjoint':>7} {'render':>7} {'dI/dw':>7} {'fit it.':>7} {'peak GB':>7}")
    lines = [head]
    for r in rows:
        g = lambda key, fmt: format(r[key], fmt) if key in r else "-"  # noqa: E731
        lines.append(f"{r['tets']:9d} {r['shapes']:4d} {g('build', '7.1f'):>7} {g('precompute', '7.1f'):>7} "
                     f"{g('newton', '6d'):>6} {g('assembly_per_step', '8.2f'):>8} {g('factor_per_step', '7.2f'):>7} "
                     f"{g('solve', '7.1f'):>7} {g('jacobian', '7.1f'):>7} {g('adjoint', '7.2f'):>7} "
                     f"{g('render', '7.2f'):>7} {g('render_jacobian', '7.2f'):>7} {g('fit_iteration', '7.1f'):>7} "
                     f"{g('peak_gb', '7.2f'):>7}" + (f"  ({r['failed']})" if "failed" in r else ""))
    return "\n".join(lines)


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="30k,150k,500k", type=cli.names(LADDER),
                   help=f"rungs of {list(LADDER)}, comma-separated")
    p.add_argument("--columns", type=cli.grid_columns, nargs="*", help="grid columns instead of --sizes (odd, >= 15)")
    p.add_argument("--shapes", default="20,146", type=cli.listed(cli.positive_int),
                   help="blendshape counts, comma-separated")
    p.add_argument("--no-compare", action="store_true", help="skip the side-by-side comparisons")
    p.add_argument("--no-fit", action="store_true", help="skip the geometry-fit iteration")
    p.add_argument("--tracks", choices=("volume", "vertex"), default="volume",
                   help="track springs weighted by volume (the default: the same physics at every size) or per vertex")
    p.add_argument("--fd-max-tets", type=cli.nonnegative_int, default=200_000,
                   help="largest size whose Jacobian is differenced")
    p.add_argument("--strength", type=cli.positive_float, default=1.0,
                   help="scales the smile (1: AU12_L = AU12_R = 0.35)")
    p.add_argument("--render-size", default="1920x1080", help="image size of the renders, WIDTHxHEIGHT")
    p.add_argument("--render-vertices", type=cli.nonnegative_int, default=0,
                   help="also render a surface of about this many vertices (e.g. 300000) at 1920 x 1080, with dI/dw")
    p.add_argument("--fd-columns", type=cli.nonnegative_int, default=2,
                   help="Jacobian columns checked by finite differences")
    p.add_argument("--superlu-max-dofs", type=cli.nonnegative_int, default=200_000,
                   help="largest system SuperLU factorises")
    p.add_argument("--json", default=None, type=cli.writable_output,
                   help="write the rows here (default bench_scale.json)")
    p.add_argument("--newton", action="store_true", help="print each Newton step (residual, energy, step length)")
    p.add_argument("--in-process", action="store_true", help="no subprocess per size (peak memory is cumulative)")
    p.add_argument("--one", type=cli.positive_int, nargs=2, metavar=("COLUMNS", "SHAPES"), help=argparse.SUPPRESS)
    p.add_argument("--render-one", type=cli.positive_int, nargs=2, metavar=("VERTICES", "SHAPES"),
                   help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    size = p.check("--render-size", args.render_size, cli.image_size)
    if not (args.one or args.render_one):  # a size's own process writes nothing but its row on stdout
        args.json = args.json or p.check("--json", "bench_scale.json", cli.writable_output)
    options = dict(compare=not args.no_compare, superlu_max_dofs=args.superlu_max_dofs, fd_columns=args.fd_columns,
                   fit=not args.no_fit, render_size=size, strength=args.strength, tracks=args.tracks,
                   fd_max_tets=args.fd_max_tets)
    if args.newton:
        import logging

        import reference

        reference.log_progress(logging.DEBUG)
    if args.one:
        row = measure(*args.one, **options)
        print("RESULT " + json.dumps(row), flush=True)
        return [row]
    if args.render_one:
        row = measure_render(*args.render_one, size)
        print("RESULT " + json.dumps(row), flush=True)
        return [row]
    columns = args.columns or [LADDER[s] for s in args.sizes]
    shapes = args.shapes
    rows = []
    for c in columns:
        for k in shapes:
            print(f"make_face({c}), {k} shapes:", flush=True)
            if args.in_process:
                rows.append(measure(c, k, **options))
                continue
            cmd = ["--one", str(c), str(k), "--fd-columns", str(args.fd_columns), "--render-size", args.render_size,
                   "--strength", str(args.strength), "--superlu-max-dofs", str(args.superlu_max_dofs),
                   "--tracks", args.tracks, "--fd-max-tets", str(args.fd_max_tets)]
            cmd += [flag for flag, on in (("--no-compare", args.no_compare), ("--no-fit", args.no_fit),
                                          ("--newton", args.newton)) if on]
            result = in_subprocess(cmd)
            if result is None:
                print(f"  make_face({c}), {k} shapes: failed", flush=True)
                continue
            rows.append(result)
    renders = []
    if args.render_vertices:
        print(f"a skin of {args.render_vertices} vertices, {shapes[-1]} shapes:", flush=True)
        one = ["--render-one", str(args.render_vertices), str(shapes[-1]), "--render-size", args.render_size]
        renders = [measure_render(args.render_vertices, shapes[-1], size) if args.in_process else in_subprocess(one)]
        renders = [r for r in renders if r is not None]
    print(table(rows))
    for r in rows:
        if not all(k in r for k in ("precompute", "solve", "jacobian")):
            continue
        budget = r["precompute"] + r["solve"] + r["jacobian"]
        peak = max(r[f"{k}_peak_gb"] for k in ("precompute", "solve", "jacobian"))
        print(f"{r['tets']} tets, {r['shapes']} shapes: precompute + solve + full Jacobian {budget:.0f} s "
              f"(the paper-scale budget: 900 s), peak memory {peak:.1f} GB (budget 16 GB); {r['newton']} Newton "
              f"steps, {r['analyses_reused']} of {r['factorisations']} factorisations reused the analysis; "
              f"{r['message']}, {r['inverted']} tets inverted at the answer")
    for r in renders:
        print(f"render of a {r['vertices']}-vertex, {r['triangles']}-triangle skin at {r['width']} x {r['height']} "
              f"({r['covered_pixels']} covered pixels): {r['render']:.2f} s, dI/dw for {r['shapes'] + 6} controls "
              f"{r['render_jacobian']:.2f} s, peak {max(r['render_peak_gb'], r['render_jacobian_peak_gb']):.2f} GB")
    keys = STAGES + ["assembly_per_step", "factor_per_step", "peak_gb"]
    growth = {n: exponents([r for r in rows if r["shapes"] == n], keys) for n in shapes}
    for n, g in growth.items():
        if g:
            print(f"growth exponents (time ~ tets^e), {n} shapes: " + ", ".join(f"{k} {v:.2f}" for k, v in g.items()))
    for r in rows:
        if "stiffness_elements" in r:
            jax = ("n/a (no JAX)" if r["stiffness_jax"] is None else
                   f"{r['stiffness_jax']:.2f} s (differs by {r['stiffness_jax_difference']:.0e})")
            print(f"{r['tets']} tets: isotropic dP/dF {r['stiffness_elements']:.2f} s, JAX {jax}, "
                  f"Python loop {r['stiffness_loop']:.0f} s (sampled); Newton step "
                  f"{r['assembly_per_step'] + r['factor_per_step']:.2f} s against the bare factorisation "
                  f"{r['factor_per_step']:.2f} s; factorisation by " +
                  ", ".join(f"{k} {v:.2f} s" for k, v in r["factor_by"].items()) +
                  f"; a {r['shapes'] + 6}-column block solve by " +
                  ", ".join(f"{k} {v:.2f} s" for k, v in r.get("block_solve_by", {}).items()) +
                  (f"; dX/dp {r['jacobian']:.1f} s against finite differences {r['jacobian_fd']:.0f} s "
                   f"(scaled from {args.fd_columns} columns, largest relative difference "
                   f"{r['jacobian_fd_error']:.1e})" if "jacobian_fd" in r else ""))
    io.write_atomic(args.json, json.dumps({"machine": machine(), "date": time.strftime("%Y-%m-%d"), "rows": rows,
                                           "growth": growth, "renders": renders}, indent=1))
    print(f"wrote {args.json}")
    return rows


def in_subprocess(arguments: list[str]) -> dict | None:
    """Runs this script on one size in a fresh process (so that its peak memory is its own),
    passing its progress through; the row it measured, or, if it died (out of memory, say),
    the stages it finished with ``failed`` saying so, or None if it finished none."""
    proc = subprocess.Popen([sys.executable, __file__] + arguments, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    result, partial = None, None
    for line in proc.stdout:
        if line.startswith("RESULT "):
            result = json.loads(line[7:])
        elif line.startswith("PARTIAL "):
            partial = json.loads(line[8:])
        else:
            print(line, end="", flush=True)
    if proc.wait() == 0 and result is not None:
        return result
    if partial is not None:
        partial["failed"] = f"exit {proc.returncode} after the stages recorded"
        partial.setdefault("peak_gb", max(v for k, v in partial.items() if k.endswith("_peak_gb")))
    return partial


def machine() -> dict:
    import platform

    import scipy

    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
    return {"cpus": os.cpu_count(), "memory_gb": round(memory, 1),
            "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "machine": platform.machine(), "processor": platform.processor() or platform.machine()}


if __name__ == "__main__":
    cli.run(main)
