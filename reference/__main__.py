"""Command line: ``python -m reference demo | info | build``.

``demo``  loads the embedded default model (or any model file, or the ICT rig), evaluates the
          hybrid rig and writes pictures and meshes to ``--out`` (default ``out/``).
``info``  validates a model file and prints what it holds.
``build`` regenerates the stylised face (``data_small/make_face.py``) at a chosen resolution.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from . import io
from .rig import Rig


def _load(spec: str) -> io.FaceModel:
    """A model from a name (``tiny``, ``small``), ``ict[:path]``, or a path to a model file."""
    if spec == "ict" or spec.startswith("ict:"):
        path = spec[4:] or str(Path(__file__).resolve().parents[1].parent / "shared" / "ict_face" / "ict_face.npz")
        return io.from_ict(path)
    return io.load(spec)


class _Progress:
    """Prints numbered steps with elapsed time, so long runs show where they are."""

    def __init__(self, total: int):
        self.total, self.step, self.t0 = total, 0, time.perf_counter()

    def __call__(self, message: str) -> None:
        self.step += 1
        print(f"[{self.step}/{self.total} {time.perf_counter() - self.t0:6.1f} s] {message}", flush=True)


def demo(args) -> int:
    from . import viz

    out = Path(args.out)
    progress = _Progress(5)
    progress(f"loading model {args.model!r}")
    model = _load(args.model)
    rig = Rig.from_model(model)
    print(f"    {model}")
    print(f"    blendshapes: {', '.join(rig.names)}")
    colors = model.albedo

    progress("rendering the neutral face (front, three-quarter, side)")
    n = model.neutral
    paths = [viz.render_faces(out / "face_neutral.png", [n, n, n], model.triangles, colors,
                              titles=["front", "three-quarter", "side"],
                              view=["front", "three_quarter", "side"])]

    progress("rendering blendshapes")
    wanted = [s for s in ("AU1", "AU4", "AU12_L", "AU12_R", "AU18", "AU22", "AU24", "AU10",
                          "mouthSmile_L", "mouthPucker", "browInnerUp_L", "mouthFunnel")
              if s in rig.names][:8] or list(rig.names[:8])
    zero_j = np.zeros(6)
    shapes = [rig.evaluate(rig.weights(**{s: 1.0}), zero_j) for s in wanted]
    paths.append(viz.render_faces(out / "face_blendshapes.png", shapes, model.triangles, colors,
                                  titles=wanted, columns=4, tile=(300, 340), zoom=1.5))
    magnitudes = [np.linalg.norm(model.blendshape_deltas[rig.names.index(s)], axis=1) for s in wanted]
    paths.append(viz.render_faces(out / "blendshape_regions.png", [n] * len(wanted), model.triangles,
                                  scalars=magnitudes, titles=[f"{s}: |delta| (cm)" for s in wanted],
                                  columns=4, tile=(300, 340), cmap="magma"))

    progress("opening the jaw (axis-angle about x at the pivot, linear blend skinning)")
    angles = (0.0, 0.15, 0.3)
    correct = {"AU26": 1.0} if "AU26" in rig.names else {}
    jaw = [rig.evaluate(rig.weights(**(correct if a else {})), np.array([a, 0, 0, 0, 0, 0])) for a in angles]
    paths.append(viz.render_faces(out / "face_jaw.png", jaw, model.triangles, colors,
                                  titles=[f"jaw {a:.2f} rad" for a in angles], view="three_quarter"))
    paths.append(viz.render_faces(out / "jaw_weights.png", [n], model.triangles,
                                  scalars=[model.jaw_weights], titles=["jaw skinning weights"]))

    progress("exporting meshes (OBJ with UVs for Blender, PLY with colours)")
    paths.append(io.export_surface(out / "face_neutral.obj", n, model.triangles, uv=model.uv))
    paths.append(io.export_surface(out / "face_neutral.ply", n, model.triangles, colors=colors))
    paths.append(io.export_surface(out / "face_jaw_open.ply", jaw[-1], model.triangles, colors=colors))
    print("wrote:")
    for p in paths:
        print(f"    {p}")
    return 0


def info(args) -> int:
    model = _load(args.model)
    print(model)
    if "description" in model.arrays:
        print(f"  description: {model.description}")
    print(f"  units: {model.units}; jaw pivot {np.round(model.jaw_pivot, 3).tolist()}")
    lo, hi = model.neutral.min(axis=0), model.neutral.max(axis=0)
    print(f"  bounding box: {np.round(lo, 2).tolist()} .. {np.round(hi, 2).tolist()}")
    print(f"  blendshapes ({len(model.blendshape_names)}): {', '.join(map(str, model.blendshape_names))}")
    print(f"  landmarks ({len(model.landmarks)}): {', '.join(list(model.landmarks)[:12])}, ...")
    print(f"  curves: " + ", ".join(f"{k} ({len(v)})" for k, v in model.curves.items()))
    if model.groups:
        print(f"  groups: " + ", ".join(f"{k} ({len(v)})" for k, v in model.groups.items()))
    return 0


def build(args) -> int:
    from data_small import make_face

    argv = ["--columns", str(args.columns)] if args.columns else []
    if args.out:
        argv += ["--out", str(args.out)]
    make_face.main(argv)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reference", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="load the default model, write pictures and meshes")
    p.add_argument("--model", default="small", help="tiny, small, ict[:path] or a model file (default small)")
    p.add_argument("--out", default="out", help="output folder (default out/)")
    p.set_defaults(func=demo)
    p = sub.add_parser("info", help="validate a model file and print what it holds")
    p.add_argument("model", help="tiny, small, ict[:path] or a model file")
    p.set_defaults(func=info)
    p = sub.add_parser("build", help="regenerate the stylised face")
    p.add_argument("--columns", type=int, help="odd number of grid columns (default: tiny and small)")
    p.add_argument("--out", type=Path, help="output file (with --columns)")
    p.set_defaults(func=build)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except io.ModelFormatError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
