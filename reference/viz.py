"""Pictures: off-screen pyvista renders of faces, for the demo, the tutorials and the README.

Nothing here is part of the differentiable model (that renderer is ``render.py``); these are
for people to look at.  pyvista renders off-screen (EGL or OSMesa), so no display is needed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

__all__ = ["render_faces", "VIEWS"]

# camera (position, focal point, up) relative to the face centre, in model units (cm)
VIEWS = {
    "front": ((0.0, 0.0, 60.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "three_quarter": ((32.0, 6.0, 48.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "side": ((60.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
}


def _pyvista():
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    import pyvista as pv

    pv.OFF_SCREEN = True
    return pv


def render_faces(path, faces, triangles, colors=None, titles=None, view="front",
                 columns: int | None = None, tile=(360, 420), zoom: float = 1.0,
                 scalars=None, cmap="viridis", clim=None) -> Path:
    """Render one or more surfaces side by side into a PNG.

    Parameters
    ----------
    path : str or Path
        Output PNG.
    faces : list of ndarray, each shape (V, 3)
        Vertex positions, one surface per tile.
    triangles : ndarray, shape (F, 3)
    colors : ndarray, shape (V, 3), optional
        Per-vertex RGB in [0, 1] (the albedo); grey when absent.
    titles : list of str, optional
    view : str or list of str
        A key of :data:`VIEWS` for all tiles, or one per tile.
    columns : int, optional
        Tiles per row (default: all in one row up to 5).
    scalars : list of ndarray (V,), optional
        Colour each tile by a scalar field (e.g. jaw weights) instead of ``colors``.

    Returns
    -------
    Path of the PNG.
    """
    pv = _pyvista()
    n = len(faces)
    columns = columns or min(n, 5)
    rows = (n + columns - 1) // columns
    views = [view] * n if isinstance(view, str) else list(view)
    tri = np.asarray(triangles, dtype=np.int64)
    cells = np.concatenate([np.full((len(tri), 1), 3), tri], axis=1).reshape(-1)
    centre = np.asarray(faces[0]).mean(axis=0)
    plotter = pv.Plotter(off_screen=True, shape=(rows, columns),
                         window_size=(tile[0] * columns, tile[1] * rows), border=False)
    for i, X in enumerate(faces):
        plotter.subplot(i // columns, i % columns)
        plotter.set_background("white")
        mesh = pv.PolyData(np.asarray(X, dtype=float), cells)
        if scalars is not None:
            mesh.point_data["value"] = np.asarray(scalars[i], dtype=float)
            plotter.add_mesh(mesh, scalars="value", cmap=cmap, clim=clim, smooth_shading=True,
                             show_scalar_bar=(i == 0))
        elif colors is not None:
            mesh.point_data["rgb"] = np.round(255 * np.clip(colors, 0, 1)).astype(np.uint8)
            plotter.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
        else:
            plotter.add_mesh(mesh, color="lightgrey", smooth_shading=True)
        if titles:
            plotter.add_text(titles[i], position="upper_edge", font_size=10, color="black")
        pos, focal, up = VIEWS[views[i]]
        plotter.camera_position = [tuple(centre + pos), tuple(centre + focal), up]
        plotter.camera.view_angle = 22.0
        plotter.camera.zoom(zoom)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plotter.screenshot(str(path))
    plotter.close()
    return path
