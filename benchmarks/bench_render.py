"""Benchmark of the differentiable renderer (Sec. 8.3) on the small face at 720 x 540.

One render (z-buffer, normals, SH shading, boundary detection) and the image Jacobian
dI/dw = (dI/dx)(dx/dw) for ~60 controls given dx/dw, side by side; then, for scale, the
Gaussian pyramid of those Jacobian columns (Eq. 16).  Target (issue 6): render + Jacobian at
most 2 s on this 2-core machine.  ``--json`` writes the rows (``python benchmarks/report.py``
makes ``docs/results/render.md`` of it).

    python benchmarks/bench_render.py [--width 720 --height 540 --controls 60 --repeat 3]
    python benchmarks/bench_render.py --json benchmarks/results/render_small.json
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time

import numpy as np

from reference import cli, io, render
from reference.face import BlendshapeFace
from reference.pyramid import GaussianPyramid
from reference.rig import Rig


def best_of(fn, repeat):
    """(first, best) wall time of ``repeat`` calls, and the last result; the first call also pays
    for fresh memory pages (the Jacobian of 60 controls is ~190 MB at 720 x 540)."""
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return (times[0], min(times)), out


def main(argv=None):
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="small", choices=io.DEFAULT_MODELS)
    p.add_argument("--width", type=cli.positive_int, default=720, help="image width (pixels)")
    p.add_argument("--height", type=cli.positive_int, default=540, help="image height (pixels)")
    p.add_argument("--controls", type=cli.positive_int, default=60,
                   help="columns of dx/dw: the rig's own (the first of them, if fewer), padded with random ones")
    p.add_argument("--repeat", type=cli.positive_int, default=3, help="calls timed of each step (the best is kept)")
    p.add_argument("--json", default=None, type=cli.writable_output, help="write the rows here")
    args = p.parse_args(argv)
    model = io.load_default(args.model)
    bf = BlendshapeFace(Rig.from_model(model))
    w = np.zeros(bf.n_controls)
    x = bf.evaluate(w)
    # the rig's own columns (the first --controls of them), padded with random ones up to that count
    dx_dw = bf.jacobian(w)[:, :args.controls]
    extra = args.controls - dx_dw.shape[1]
    if extra > 0:
        dx_dw = np.hstack([dx_dw, np.random.default_rng(0).standard_normal((dx_dw.shape[0], extra)) * 0.1])
    camera = render.Camera.facing(x, args.width, args.height)
    renderer = render.Renderer(camera, model.triangles, len(x), background=(0.1, 0.1, 0.12))
    gamma = render.default_light()

    t_render, r = best_of(lambda: renderer.render(x, model.albedo, gamma), args.repeat)
    t_jac, J = best_of(lambda: renderer.apply_jacobian(r, dx_dw), args.repeat)
    t_lin, _ = best_of(lambda: renderer.jacobians(r, wrt=("albedo", "gamma")), args.repeat)
    pyramid = GaussianPyramid(args.height, args.width)
    t_pyr, _ = best_of(lambda: pyramid.apply_columns(J), 1)

    covered = int(r.covered.sum())
    print(f"{args.model} face: {len(x)} vertices, {len(model.triangles)} triangles, "
          f"{args.width}x{args.height} image, {covered} covered pixels "
          f"({covered / (args.width * args.height):.0%}), {int(r.boundary.sum())} boundary pixels")
    print(f"{'step (seconds)':<44}{'first':>8}{'best':>8}")
    rows = [("render", t_render),
            (f"dI/dw for {dx_dw.shape[1]} controls ({J.values.shape[0]} rows)", t_jac),
            ("render + dI/dw (target <= 2 s)", tuple(a + b for a, b in zip(t_render, t_jac))),
            ("dI/dalbedo and dI/dgamma (sparse)", t_lin),
            (f"pyramid of the {dx_dw.shape[1]} Jacobian columns", t_pyr)]
    for name, (first, best) in rows:
        print(f"{name:<44}{first:>8.3f}{best:>8.3f}")
    steps = ("render", "jacobian", "render_and_jacobian", "linear", "pyramid")
    command = " ".join(["python benchmarks/bench_render.py", *(sys.argv[1:] if argv is None else argv)])
    result = {"command": command, "model": args.model, "vertices": len(x), "triangles": len(model.triangles),
              "width": args.width, "height": args.height, "covered_pixels": covered,
              "boundary_pixels": int(r.boundary.sum()), "controls": int(dx_dw.shape[1]),
              "jacobian_rows": int(J.values.shape[0]), "repeat": args.repeat,
              "rows": [{"step": step, "first": first, "best": best, "calls": 1 if step == "pyramid" else args.repeat}
                       for step, (_, (first, best)) in zip(steps, rows)]}
    if args.json:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1e9
        machine = {"cpus": os.cpu_count(), "memory_gb": round(memory, 1), "python": platform.python_version(),
                   "numpy": np.__version__, "machine": platform.machine()}
        io.write_atomic(args.json, json.dumps({"machine": machine, "date": time.strftime("%Y-%m-%d"), **result},
                                              indent=1) + "\n")
    return result


if __name__ == "__main__":
    cli.run(main)
