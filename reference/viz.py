"""Pictures: off-screen pyvista renders of faces, for the demo, the tutorials and the README.

Nothing here is part of the differentiable model (that renderer is ``render.py``); these are
for people to look at.  pyvista renders off-screen (EGL or OSMesa), so no display is needed.
"""

from __future__ import annotations

import numbers
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_path

__all__ = ["render_faces", "render_anatomy", "muscle_colours", "image_grid", "bar_charts", "lip_profiles", "mouth_loop",
           "mouth_cavity", "frame_camera", "control_labels", "fit_title", "show", "Layout", "ScalarScale",
           "MuscleDrawing", "MapScale", "GridStyle", "VIEWS", "MARGIN", "FACE_TILE", "ANATOMY_TILE", "EXTENDS"]

# camera (position, focal point, up) relative to the face centre, in model units (cm)
VIEWS = {
    "front": ((0.0, 0.0, 60.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "three_quarter": ((32.0, 6.0, 48.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "side": ((60.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    "above": ((0.0, 60.0, 12.0), (0.0, 0.0, 0.0), (0.0, 0.0, -1.0)),  # looking down, the face's front below
}


def _pyvista():
    os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")
    import pyvista as pv
    from vtkmodules.vtkCommonCore import vtkLogger

    pv.OFF_SCREEN = True
    # VTK tries an X display before falling back to off-screen rendering and logs a warning each
    # time ("bad X server connection"); errors still show
    vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
    return pv


def _cells(elements) -> np.ndarray:
    """VTK's flat cell array ``[k, i0, ..., ik-1, k, ...]`` of triangles or tets, shape (E (k + 1),)."""
    e = np.asarray(elements, dtype=np.int64)
    return np.concatenate([np.full((len(e), 1), e.shape[1]), e], axis=1).reshape(-1)


def _plotter(pv, n: int, columns: int, tile):
    """An off-screen plotter with ``n`` tiles, ``columns`` per row."""
    rows = (n + columns - 1) // columns
    plotter = pv.Plotter(off_screen=True, shape=(rows, columns),
                         window_size=(tile[0] * columns, tile[1] * rows), border=False)
    return plotter, columns


VIEW_ANGLE = 22.0
"""The cameras' vertical field of view (degrees): a portrait lens's, with little perspective."""

MARGIN = 0.06
"""Blank space around what a tile frames, as a fraction of its half-extent on the screen, so that
no silhouette touches the tile's edge (a face pixel on the edge reads as a clipped head)."""


def _view_axes(view: str):
    """The unit vectors (towards the camera, up, right) of a view of :data:`VIEWS`."""
    if view not in VIEWS:
        raise InputError(f"view {view!r}: expected one of {', '.join(VIEWS)}")
    pos, focal, up = (np.asarray(v, dtype=float) for v in VIEWS[view])
    back = (pos - focal) / np.linalg.norm(pos - focal)
    up = up - (up @ back) * back
    up /= np.linalg.norm(up)
    return back, up, np.cross(up, back)


FACE_TILE = (360, 420)
"""A tile of :func:`render_faces` where its layout leaves it open: (width, height) in pixels."""

ANATOMY_TILE = (420, 460)
"""A tile of :func:`render_anatomy` where its layout leaves it open: (width, height) in pixels."""


def _is_whole(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and bool(np.isfinite(value))


def _limits(record: str, name: str, value):
    """``value`` as a ``(low, high)`` pair of floats with ``low <= high``, or None; otherwise the
    refusal names the record's field."""
    if value is None:
        return None
    pair = tuple(value) if isinstance(value, (tuple, list, np.ndarray)) else (value,)
    if len(pair) != 2 or not all(_is_number(v) for v in pair) or float(pair[0]) > float(pair[1]):
        raise InputError(f"{record}.{name}: expected (low, high), two finite numbers with low <= high, got {value!r}")
    return float(pair[0]), float(pair[1])


def _colour_map(record: str, name: str, value):
    """Refuse a colour map that is neither a matplotlib name nor a matplotlib ``Colormap``."""
    import matplotlib
    from matplotlib.colors import Colormap

    if isinstance(value, Colormap) or (isinstance(value, str) and value in matplotlib.colormaps):
        return
    raise InputError(f"{record}.{name}: expected a matplotlib colour map (a name such as 'viridis', or a "
                     f"Colormap), got {value!r}")


@dataclass(frozen=True, kw_only=True, eq=False)
class Layout:
    """How the tiles of :func:`render_faces` and :func:`render_anatomy` are framed and laid out.

    Each view's camera frames every tile in that view (:func:`frame_camera`), so no head is cut
    by a tile's edge and tiles in one view share one scale.  A field left None takes the
    drawing's own default, so one layout serves both drawings.

    Attributes
    ----------
    view : str or tuple of str, optional
        A key of :data:`VIEWS` for every tile, or one per tile (a list is kept as a tuple).
        Default: the drawing's own (``"front"`` for faces, ``"three_quarter"`` for anatomy).
    columns : int, optional
        Tiles per row, at least 1 (default: all in one row, up to 5).
    tile : (int, int), optional
        A tile's (width, height) in pixels, both positive (default: :data:`FACE_TILE` for
        faces, :data:`ANATOMY_TILE` for anatomy).
    zoom : float
        Narrow every camera by this factor beyond its framing, > 0 (1: what ``frame`` holds,
        whole; 2: half of it, twice as large).
    focus : (3,) float, optional
        The point the cameras look at, in model units (cm); default the middle of what they
        frame.
    frame : (K,) int, optional
        The vertices to frame (a close-up of the mouth: its vertices).  Default: the vertices
        of the faces' ``triangles`` (a picture of the lower lip's triangles frames the lower
        lip), the whole skin for anatomy.
    margin : float
        Blank space around what a tile frames, >= 0, as a fraction of its half-extent on the
        screen (:data:`MARGIN`).
    """

    view: str | tuple[str, ...] | None = None
    columns: int | None = None
    tile: tuple[int, int] | None = None
    zoom: float = 1.0
    focus: tuple[float, float, float] | None = None
    frame: np.ndarray | None = None
    margin: float = MARGIN

    def __post_init__(self):
        fix = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (a frozen record)
        if self.view is not None:
            views = list(self.view) if isinstance(self.view, (list, tuple)) else [self.view]
            for v in views:
                if v not in VIEWS:
                    raise InputError(f"Layout.view {v!r}: expected one of {', '.join(VIEWS)}")
            if not views:
                raise InputError("Layout.view: expected a view or one per tile, got none")
            fix("view", self.view if isinstance(self.view, str) else tuple(views))
        if self.columns is not None and not (_is_whole(self.columns) and self.columns >= 1):
            raise InputError(f"Layout.columns: expected a whole number >= 1, got {self.columns!r}")
        if self.tile is not None:
            tile = tuple(self.tile) if isinstance(self.tile, (tuple, list, np.ndarray)) else (self.tile,)
            if len(tile) != 2 or not all(_is_whole(t) and t > 0 for t in tile):
                raise InputError(f"Layout.tile: expected (width, height), two positive whole numbers of "
                                 f"pixels, got {self.tile!r}")
            fix("tile", (int(tile[0]), int(tile[1])))
        if not (_is_number(self.zoom) and self.zoom > 0):
            raise InputError(f"Layout.zoom: expected a finite number > 0, got {self.zoom!r}")
        if not (_is_number(self.margin) and self.margin >= 0):
            raise InputError(f"Layout.margin: expected a finite number >= 0, got {self.margin!r}")
        if self.focus is not None:
            focus = np.asarray(self.focus, dtype=float) if np.size(self.focus) == 3 else None
            if focus is None or focus.shape != (3,) or not np.isfinite(focus).all():
                raise InputError(f"Layout.focus: expected a point (x, y, z) in cm, got {self.focus!r}")
            fix("focus", tuple(float(v) for v in focus))
        if self.frame is not None:
            frame = np.asarray(self.frame)
            if frame.ndim != 1 or not len(frame) or not np.issubdtype(frame.dtype, np.integer):
                raise InputError(f"Layout.frame: expected a list of vertex indices, got shape {frame.shape} "
                                 f"of {frame.dtype}")
            fix("frame", frame)

    def filled(self, view: str, tile) -> Layout:
        """This layout with a drawing's own ``view`` and ``tile`` where it leaves them None."""
        return replace(self, view=view if self.view is None else self.view,
                       tile=tile if self.tile is None else self.tile)

    def views(self, n: int) -> list[str]:
        """The view of each of ``n`` tiles (of a :meth:`filled` layout)."""
        if self.view is None:
            raise InputError("Layout.view: None until a drawing fills in its own (Layout.filled)")
        views = [self.view] * n if isinstance(self.view, str) else list(self.view)
        if len(views) != n:
            raise InputError(f"Layout.view: {len(views)} views for {n} tiles")
        return views


EXTENDS = ("neither", "min", "max", "both")
"""A colour bar's marks for values beyond its scale (matplotlib's ``extend``)."""


@dataclass(frozen=True, kw_only=True)
class ScalarScale:
    """The colour scale of :func:`render_faces`' scalar fields: one for every tile, with one
    colour bar below them all.

    Attributes
    ----------
    cmap : str or matplotlib Colormap
        The colour map (a name matplotlib knows, such as ``"viridis"`` or ``"magma"``).
    clim : (low, high), optional
        The scale's ends, in the fields' units, ``low <= high`` (default: the fields' range).
    title : str
        The colour bar's title: the field's name and unit (``"distance to the target (mm)"``).
    extend : str, optional
        The colour bar's marks for values beyond ``clim``, one of :data:`EXTENDS`; default the
        ends the fields pass.  Say ``"max"`` for a field capped at ``clim``'s top before it was
        passed in.
    """

    cmap: object = "viridis"
    clim: tuple[float, float] | None = None
    title: str = "value"
    extend: str | None = None

    def __post_init__(self):
        _colour_map("ScalarScale", "cmap", self.cmap)
        object.__setattr__(self, "clim", _limits("ScalarScale", "clim", self.clim))
        if not isinstance(self.title, str):
            raise InputError(f"ScalarScale.title: expected a str (the field's name and unit), got {self.title!r}")
        if self.extend is not None and self.extend not in EXTENDS:
            raise InputError(f"ScalarScale.extend {self.extend!r}: expected one of {', '.join(EXTENDS)}")


@dataclass(frozen=True, kw_only=True, eq=False)
class MuscleDrawing:
    """The muscles :func:`render_anatomy` draws: their tets, names and (optionally) centre lines,
    in the flesh of each tile.  :meth:`of` takes the arrays from an anatomy.

    Attributes
    ----------
    fleshes : tuple of (N, 3) float
        The flesh vertex positions of each tile (cm); the muscles' tets are drawn from these.
    tets : (T, 4) int
        The flesh's tets.
    muscle_tets : tuple of (T_m,) int
        The tets of each muscle.
    names : tuple of str
        The muscles' names, one per ``muscle_tets`` entry (a left/right pair, ``_L`` / ``_R``,
        shares a colour: :func:`muscle_colours`).
    curves : tuple of (P, 3) float, optional
        The muscles' centre-line points in each tile (cm), all muscles' stacked, drawn as black
        lines; with ``curve_offsets``.
    curve_offsets : (M + 1,) int, optional
        Where each muscle's run of ``curves`` points starts (and the last ends).
    """

    fleshes: tuple
    tets: np.ndarray
    muscle_tets: tuple
    names: tuple
    curves: tuple | None = None
    curve_offsets: np.ndarray | None = None

    def __post_init__(self):
        fix = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (a frozen record)
        fix("fleshes", tuple(self.fleshes))
        fix("muscle_tets", tuple(self.muscle_tets))
        fix("names", tuple(str(n) for n in self.names))
        tets = np.asarray(self.tets)
        if tets.ndim != 2 or tets.shape[1] != 4 or not np.issubdtype(tets.dtype, np.integer):
            raise InputError(f"MuscleDrawing.tets: expected (T, 4) vertex indices, got shape {tets.shape} "
                             f"of {tets.dtype}")
        if len(self.muscle_tets) != len(self.names):
            raise InputError(f"MuscleDrawing.muscle_tets: {len(self.muscle_tets)} muscles for {len(self.names)} names")
        if (self.curves is None) != (self.curve_offsets is None):
            raise InputError("MuscleDrawing.curve_offsets: curves and curve_offsets go together, got one of them")
        if self.curves is not None:
            fix("curves", tuple(self.curves))
            if len(self.curves) != len(self.fleshes):
                raise InputError(f"MuscleDrawing.curves: {len(self.curves)} for {len(self.fleshes)} fleshes")
            if np.ndim(self.curve_offsets) != 1 or len(self.curve_offsets) < 1:
                raise InputError(f"MuscleDrawing.curve_offsets: expected (M + 1,) offsets, got {self.curve_offsets!r}")

    @classmethod
    def of(cls, anatomy, fleshes, curves=None, curve_offsets=None) -> MuscleDrawing:
        """The muscles of ``anatomy`` (a :class:`reference.anatomy.Anatomy`: its ``tets``,
        ``muscle_tet_lists()`` and ``muscle_names``) in the ``fleshes`` of each tile."""
        return cls(fleshes=fleshes, tets=anatomy.tets, muscle_tets=anatomy.muscle_tet_lists(),
                   names=anatomy.muscle_names, curves=curves, curve_offsets=curve_offsets)


@dataclass(frozen=True, kw_only=True)
class MapScale:
    """The colour scale of one scalar map of :func:`image_grid`.

    Attributes
    ----------
    limits : (low, high), optional
        The scale's ends, in the map's units, ``low <= high`` (give two maps one pair to put
        them on one scale).  Default: a centred map to +-the 99.5th percentile of ``|value|``
        (a few spikes would wash out the rest), another its range.  A map that passes its
        scale's end gets a triangle there on its colour bar.
    symmetric : bool, optional
        Centre the map on 0 with the diverging colour map (default: when it has both signs).
    title : str, optional
        The colour bar's title: the map's name and unit (``"camera depth Z (cm)"``).
    """

    limits: tuple[float, float] | None = None
    symmetric: bool | None = None
    title: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "limits", _limits("MapScale", "limits", self.limits))
        if self.symmetric is not None and not isinstance(self.symmetric, (bool, np.bool_)):
            raise InputError(f"MapScale.symmetric: expected True, False or None, got {self.symmetric!r}")
        if self.title is not None and not isinstance(self.title, str):
            raise InputError(f"MapScale.title: expected a str (the map's name and unit), got {self.title!r}")


@dataclass(frozen=True, kw_only=True)
class GridStyle:
    """The look of an :func:`image_grid`.

    Attributes
    ----------
    diverging : str or matplotlib Colormap
        The colour map of the scalar maps centred on 0 (:attr:`MapScale.symmetric`).
    sequential : str or matplotlib Colormap
        The colour map of the other scalar maps.
    tile_inches : float
        A cell's width in inches (at 100 dpi, 100 pixels an inch), > 0; its height follows the
        images' aspect.
    """

    diverging: object = "RdBu_r"
    sequential: object = "viridis"
    tile_inches: float = 3.2

    def __post_init__(self):
        _colour_map("GridStyle", "diverging", self.diverging)
        _colour_map("GridStyle", "sequential", self.sequential)
        if not (_is_number(self.tile_inches) and self.tile_inches > 0):
            raise InputError(f"GridStyle.tile_inches: expected a finite number > 0, got {self.tile_inches!r}")


def frame_camera(points, view: str = "front", aspect: float = 1.0, focus=None, margin: float = MARGIN,
                 view_angle: float = VIEW_ANGLE):
    """The nearest camera of ``view`` (a direction of :data:`VIEWS`) that shows every point.

    A point at screen offsets ``(a, b)`` from the focal point and depth ``z`` towards the camera
    is inside a frustum of vertical half-angle ``t_v = tan(view_angle / 2)`` (horizontal
    ``t_h = aspect t_v``, ``aspect`` the tile's width over its height) with ``margin`` to spare
    when the camera stands at a distance ``D >= z + (1 + margin) max(|a| / t_h, |b| / t_v)``;
    the largest of these over the points is the camera.  The focal point is the middle of the
    points' extent on the screen (or ``focus``), so the framing follows the mesh's bounding box
    whatever the rig's size or where its origin is.

    Returns
    -------
    (position, focal point, up) : three ndarray (3,)
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    back, up, right = _view_axes(view)
    if focus is None:
        a, b = P @ right, P @ up
        centre = P.mean(axis=0)
        centre = (centre + right * ((a.max() + a.min()) / 2 - centre @ right)
                  + up * ((b.max() + b.min()) / 2 - centre @ up))
    else:
        centre = np.asarray(focus, dtype=float)
    q = P - centre
    depth = q @ back
    tan_v = np.tan(np.radians(view_angle) / 2)
    need = depth + (1 + margin) * np.maximum(np.abs(q @ right) / (aspect * tan_v), np.abs(q @ up) / tan_v)
    distance = max(float(need.max()), float(depth.max()) + 1e-6)
    return centre + distance * back, centre, up


def _cameras(surfaces, views, tile, frame=None, focus=None, margin: float = MARGIN) -> dict:
    """One camera per view of the tiles (:func:`frame_camera` over the framed vertices of every
    tile in that view), so that tiles in one view share one scale."""
    cameras = {}
    for view in dict.fromkeys(views):
        pts = [np.asarray(x, dtype=float) for x, v in zip(surfaces, views) if v == view and x is not None]
        if frame is not None:
            pts = [x[np.asarray(frame)] for x in pts]
        cameras[view] = frame_camera(np.concatenate(pts), view, tile[0] / tile[1], focus, margin)
    return cameras


def _set_camera(plotter, camera, zoom: float = 1.0) -> None:
    """Point the current tile's camera (:func:`frame_camera`; ``zoom`` > 1 narrows it further)."""
    position, focal, up = camera
    plotter.camera_position = [tuple(position), tuple(focal), tuple(up)]
    plotter.camera.view_angle = VIEW_ANGLE
    if zoom != 1.0:
        plotter.camera.zoom(zoom)
    plotter.renderer.ResetCameraClippingRange()


def _screenshot(plotter) -> np.ndarray:
    """The plotter's picture as an (H, W, 3) uint8 array; the plotter is closed."""
    try:
        return np.asarray(plotter.screenshot(None, return_img=True))[..., :3]
    finally:
        plotter.close()


@dataclass
class _Bar:
    """A colour bar: the colour map, its limits, its title (quantity and unit) and which ends
    mark values beyond the limits (matplotlib's ``extend``: neither, min, max, both)."""

    cmap: object
    clim: tuple
    title: str
    extend: str = "neither"


def _extend(values, clim) -> str:
    """Which ends of ``clim`` the ``values`` (a list of arrays) pass: the colour bar's extend mark."""
    lo, hi = float(clim[0]), float(clim[1])
    tol = 1e-9 * max(abs(hi - lo), abs(hi), 1e-300)
    values = [v for v in values if np.size(v) and np.isfinite(v).any()]
    below = any(float(np.nanmin(v)) < lo - tol for v in values)
    above = any(float(np.nanmax(v)) > hi + tol for v in values)
    return {(False, False): "neither", (True, False): "min", (False, True): "max", (True, True): "both"}[below, above]


TITLE_POINTS = 10
"""The tiles' titles' font size (points; 100 dpi, so about 17 pixels a line)."""


def _colour_bar(fig, bar: _Bar, width_px: float, height_px: float) -> None:
    """The colour bar in the strip at the bottom of a composed picture, below every tile: its
    title names the quantity and unit, and a triangle with a >= (or <=) label marks an end the
    values pass."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.ticker import FixedLocator, FuncFormatter, MaxNLocator

    lo, hi = (float(c) for c in bar.clim)
    if not hi > lo:
        hi = lo + 1.0  # a constant field: any scale shows it as one colour
    length = min(0.8 * width_px, 460.0)
    cax = fig.add_axes(((width_px - length) / 2 / width_px, 42 / height_px, length / width_px, 12 / height_px))
    cb = fig.colorbar(ScalarMappable(norm=Normalize(lo, hi), cmap=bar.cmap), cax=cax, orientation="horizontal",
                      extend=bar.extend)
    ticks = [t for t in MaxNLocator(5).tick_values(lo, hi) if lo + 0.12 * (hi - lo) < t < hi - 0.12 * (hi - lo)]
    ticks = [lo, *ticks, hi]

    def label(t, _pos=None):
        text = f"{t:.3g}"
        if t == hi and bar.extend in ("max", "both"):
            return "\u2265" + text
        if t == lo and bar.extend in ("min", "both"):
            return "\u2264" + text
        return text
    cb.ax.xaxis.set_major_locator(FixedLocator(ticks))
    cb.ax.xaxis.set_major_formatter(FuncFormatter(label))
    cb.ax.tick_params(labelsize=8)
    cb.set_label(bar.title, fontsize=9, labelpad=2)


def _compose(path, image, tile, columns: int, drawn, titles=None, bar: _Bar | None = None) -> Path:
    """Lay out a grid of rendered tiles (``image``, one ``tile`` of pixels per cell) with each
    title in a band above its tile and the colour bar in a strip of its own below them all, so
    that neither covers a face; cells not ``drawn`` stay blank.  Written whole
    (:func:`reference.io.atomic_path`) at one screen pixel per rendered pixel."""
    from matplotlib.figure import Figure

    tw, th = tile
    rows = -(-len(drawn) // columns)
    lines = max([str(t).count("\n") + 1 for t in (titles or []) if t] or [0])
    title_px = 10 + 17 * lines if lines else 0
    bar_px = 76 if bar is not None else 0
    W, H = tw * columns, rows * (th + title_px) + bar_px
    fig = Figure(figsize=(W / 100, H / 100), dpi=100)
    for i, shown in enumerate(drawn):
        if not shown:
            continue
        r, c = divmod(i, columns)
        ax = fig.add_axes((c * tw / W, (H - (r + 1) * (th + title_px)) / H, tw / W, th / H))
        ax.imshow(image[r * th:(r + 1) * th, c * tw:(c + 1) * tw], interpolation="nearest")
        ax.set_axis_off()
        if titles and titles[i]:
            ax.set_title(str(titles[i]), fontsize=TITLE_POINTS, pad=4)
    if bar is not None:
        _colour_bar(fig, bar, W, H)
    path = Path(path)
    with atomic_path(path) as tmp:  # the format from the suffix, which the temporary name keeps
        fig.savefig(tmp, dpi=100)
    return path


def mouth_loop(model) -> np.ndarray | None:
    """The inner contour of the lips as one closed loop of skin vertices (the upper lip's inner
    curve, then the lower one's back to the first corner), or None for a model without them."""
    curves = getattr(model, "curves", {})
    if "lip_upper_inner" not in curves or "lip_lower_inner" not in curves:
        return None
    upper, lower = np.asarray(curves["lip_upper_inner"]), np.asarray(curves["lip_lower_inner"])
    return np.concatenate([upper, lower[::-1][1:-1]])


def mouth_cavity(x, loop, depth: float = 1.5):
    """A dark cone that closes the mouth's opening: the inner lip contour ``x[loop]`` joined to a
    point ``depth`` cm behind its centre (behind = -z, the face looks along +z), so that an open
    mouth shows a mouth, not the background.  Returns ``(points (n + 1, 3), triangles (n, 3))``."""
    ring = np.asarray(x, dtype=float)[np.asarray(loop)]
    n = len(ring)
    apex = ring.mean(axis=0) - [0.0, 0.0, depth]
    tris = np.stack([np.arange(n), (np.arange(n) + 1) % n, np.full(n, n)], axis=1)
    return np.vstack([ring, apex]), tris


def render_faces(path, faces, triangles, colors=None, titles=None, scalars=None, scale: ScalarScale | None = None,
                 mouth=None, layout: Layout = Layout()) -> Path:
    """Render one or more surfaces side by side into a PNG.

    Each view's camera frames every tile in that view (:func:`frame_camera`, with the layout's
    margin), so no head is cut by a tile's edge and tiles in one view share one scale; titles
    sit in a band above the tiles and the colour bar in a strip below them (:func:`_compose`).

    Parameters
    ----------
    path : str or Path
        Output PNG.
    faces : list of ndarray, each shape (V, 3), or None
        Vertex positions (cm), one surface per tile (None: a blank tile, to line up a grid).
    triangles : ndarray, shape (F, 3)
    colors : ndarray, shape (V, 3), optional
        Per-vertex RGB in [0, 1] (the albedo); grey when absent.
    titles : list of str, optional
        One per tile; a line break starts a second line (for a tile's numbers).
    scalars : list of ndarray (V,) or None, optional
        Colour a tile by a scalar field (e.g. a distance to a target) instead of ``colors``;
        a None entry draws that tile with ``colors``.  One scale and one colour bar for all.
    scale : ScalarScale, optional
        The scalar fields' colour map, limits (default the fields' range), colour bar title and
        end marks (default ``ScalarScale()``).
    mouth : ndarray of int, optional
        The inner lip contour as a loop (:func:`mouth_loop`): a dark mouth interior is drawn
        behind it (:func:`mouth_cavity`).
    layout : Layout
        The views, columns, tile size, zoom, focus, framed vertices and margin; where it leaves
        them open, the front view, up to 5 tiles a row, :data:`FACE_TILE` and the vertices of
        ``triangles``.

    Returns
    -------
    Path of the PNG.
    """
    scale = ScalarScale() if scale is None else scale
    layout = layout.filled("front", FACE_TILE)
    pv = _pyvista()
    n = len(faces)
    views = layout.views(n)
    cells = _cells(triangles)
    fields = [None] * n if scalars is None else list(scalars)
    shown = [np.asarray(f, dtype=float) for f, x in zip(fields, faces) if f is not None and x is not None]
    clim = scale.clim
    if shown and clim is None:
        clim = (min(float(np.min(v)) for v in shown), max(float(np.max(v)) for v in shown))
    drawn = np.unique(np.asarray(triangles)) if layout.frame is None else layout.frame  # what the triangles show
    cameras = _cameras(faces, views, layout.tile, drawn, layout.focus, layout.margin)
    plotter, columns = _plotter(pv, n, layout.columns or min(n, 5), layout.tile)
    for i, X in enumerate(faces):
        if X is None:
            continue
        plotter.subplot(i // columns, i % columns)
        plotter.set_background("white")
        mesh = pv.PolyData(np.asarray(X, dtype=float), cells)
        if fields[i] is not None:  # one scale for all tiles; its bar goes below them (_compose)
            mesh.point_data[scale.title] = np.asarray(fields[i], dtype=float)
            plotter.add_mesh(mesh, scalars=scale.title, cmap=scale.cmap, clim=clim, smooth_shading=True,
                             show_scalar_bar=False)
        elif colors is not None:
            mesh.point_data["rgb"] = np.round(255 * np.clip(colors, 0, 1)).astype(np.uint8)
            plotter.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
        else:
            plotter.add_mesh(mesh, color="lightgrey", smooth_shading=True)
        if mouth is not None:
            points, tris = mouth_cavity(X, mouth)
            plotter.add_mesh(pv.PolyData(points, _cells(tris)), color=(0.22, 0.06, 0.07), smooth_shading=False)
        _set_camera(plotter, cameras[views[i]], layout.zoom)
    image = _screenshot(plotter)
    bar = None
    if shown:
        import matplotlib

        cmap = matplotlib.colormaps[scale.cmap] if isinstance(scale.cmap, str) else scale.cmap
        bar = _Bar(cmap, clim, scale.title, scale.extend or _extend(shown, clim))
    return _compose(path, image, layout.tile, columns, [x is not None for x in faces], titles, bar)


def _pair_name(name: str) -> str:
    """A muscle's name without its side (``zygomaticus_major_L`` -> ``zygomaticus_major``)."""
    return name.removesuffix("_L").removesuffix("_R")


def muscle_colours(names) -> list[tuple]:
    """One colour per muscle, the same for a left/right pair (``_L`` / ``_R``), and a different
    one for each pair (matplotlib's ten-colour table, or its twenty for more pairs than ten)."""
    import matplotlib

    bases = list(dict.fromkeys(_pair_name(n) for n in names))
    size = 10 if len(bases) <= 10 else 20
    cmap = matplotlib.colormaps[f"tab{size}"]
    return [cmap(bases.index(_pair_name(n)) % size)[:3] for n in names]


def render_anatomy(path, skins, triangles, muscles: MuscleDrawing, titles=None, activations=None,
                   skin_opacity: float = 0.22, layout: Layout = Layout()) -> Path:
    """Muscles inside a translucent skin, one tile per pose.

    Framed, titled and laid out as :func:`render_faces` (the cameras frame the skins).

    Parameters
    ----------
    path : str or Path
        Output PNG.
    skins : list of ndarray (V, 3)
        Skin positions per tile (cm).
    triangles : ndarray (F, 3)
    muscles : MuscleDrawing
        The muscles' tets and names, the flesh of each tile (one per skin) and, optionally,
        the muscles' centre lines (:meth:`MuscleDrawing.of` takes them from an anatomy).
    titles : list of str, optional
        One per tile.
    activations : list of ndarray (M,), optional
        Colour the muscles of each tile by activation (0 white, 1 dark red, with a colour bar)
        instead of by name (then a legend names the muscles by colour).
    skin_opacity : float
        The skin's opacity, in [0, 1] (0: not drawn, 1: opaque).
    layout : Layout
        As :func:`render_faces`'; where it leaves them open, the three-quarter view, up to 5
        tiles a row (the legend one of them), :data:`ANATOMY_TILE` and the whole skin framed.

    Returns
    -------
    Path of the PNG.
    """
    layout = layout.filled("three_quarter", ANATOMY_TILE)
    n = len(skins)
    if len(muscles.fleshes) != n:
        raise InputError(f"muscles: {len(muscles.fleshes)} fleshes for {n} skins")
    if not (_is_number(skin_opacity) and 0 <= skin_opacity <= 1):
        raise InputError(f"skin_opacity: expected a number in [0, 1], got {skin_opacity!r}")
    pv = _pyvista()
    legend = activations is None  # then one more tile: which colour is which muscle
    views = layout.views(n)
    cameras = _cameras(skins, views, layout.tile, layout.frame, layout.focus, layout.margin)
    plotter, columns = _plotter(pv, n + legend, layout.columns or min(n + legend, 5), layout.tile)
    tri_cells = _cells(triangles)
    import matplotlib

    colours = muscle_colours(muscles.names)
    heat = matplotlib.colors.ListedColormap(matplotlib.colormaps["Reds"](np.linspace(0.15, 1.0, 256)))
    tets, offsets = np.asarray(muscles.tets), muscles.curve_offsets
    for i in range(n):
        plotter.subplot(i // columns, i % columns)
        plotter.set_background("white")
        for m, mt in enumerate(muscles.muscle_tets):
            kinds = np.full(len(mt), pv.CellType.TETRA, dtype=np.uint8)
            grid = pv.UnstructuredGrid(_cells(tets[mt]), kinds, np.asarray(muscles.fleshes[i], dtype=float))
            surface = grid.extract_surface(algorithm="dataset_surface").clean().smooth_taubin(n_iter=20)
            if activations is None:
                plotter.add_mesh(surface, color=colours[m], smooth_shading=True)
            else:  # one scalar per muscle on a shared 0..1 scale, its bar below the tiles (_compose)
                surface.point_data["muscle activation"] = np.full(surface.n_points, float(activations[i][m]))
                plotter.add_mesh(surface, scalars="muscle activation", cmap=heat, clim=(0.0, 1.0), smooth_shading=True,
                                 show_scalar_bar=False)
        if muscles.curves is not None:
            for m in range(len(offsets) - 1):
                pts = np.asarray(muscles.curves[i])[offsets[m]:offsets[m + 1]]
                plotter.add_mesh(pv.lines_from_points(pts), color="black", line_width=3)
        skin = pv.PolyData(np.asarray(skins[i], dtype=float), tri_cells)
        plotter.add_mesh(skin, color=(0.85, 0.7, 0.6), opacity=skin_opacity, smooth_shading=True)
        _set_camera(plotter, cameras[views[i]], layout.zoom)
    titles = list(titles) if titles else [None] * n
    if legend:  # a left/right pair shares a colour: one entry per pair
        plotter.subplot(n // columns, n % columns)
        plotter.set_background("white")
        pairs = {}
        for k, nm in enumerate(muscles.names):
            pairs.setdefault(_pair_name(nm).replace("_", " "), colours[k])
        plotter.add_legend([[nm, c] for nm, c in pairs.items()], bcolor="white", face="rectangle",
                           size=(0.9, min(0.9, 0.05 * len(pairs))), loc="center")
        titles.append("muscles")
    image = _screenshot(plotter)
    bar = None
    if activations is not None:
        bar = _Bar(heat, (0.0, 1.0), "muscle activation (0 rest, 1 full)",
                   _extend([np.asarray(a, dtype=float) for a in activations], (0.0, 1.0)))
    return _compose(path, image, layout.tile, columns, [True] * (n + legend), titles, bar)


def _figure(rows: int, columns: int, figsize, **kw):
    """A matplotlib figure and its axes, without pyplot: no global state and no backend switch,
    so a notebook's backend stays as the user set it (the file is written by Agg on save)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(rows, columns, **kw)


def _save_figure(fig, path) -> Path:
    """Lay out and write (making the folder) a matplotlib figure, whole
    (:func:`reference.io.atomic_path`)."""
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:  # the format from the suffix, which the temporary name keeps
        fig.savefig(tmp, dpi=100)
    return path


def lip_profiles(path, faces, triangles, model, titles=None, band: float = 0.2, margin: float = 0.8) -> Path:
    """Each face's sagittal section through the mouth's midline (the plane ``x = const`` through
    the neutral lips' centre of ``model``), side by side on one scale: the skin's profile in
    black, the lip vertices within ``band`` of the plane in red (upper) and blue (lower), the
    lower lip's top and the upper lip's bottom ringed (:func:`reference.ict.midline_lips`), in
    one window around every face's lips with ``margin``.  Lips that have passed through each
    other show at a glance."""
    from matplotlib.collections import LineCollection

    from .ict import midline_lips

    faces = [np.asarray(x, dtype=float) for x in faces]
    lips = [midline_lips(model, x, band) for x in faces]  # refuses a model without lips
    pv = _pyvista()
    up, lo = model.groups["lip_upper"], model.groups["lip_lower"]
    centre = model.neutral[np.concatenate([up, lo])].mean(axis=0)
    titles = titles or [f"face {i}" for i in range(len(faces))]
    # one window for all: every face's lips near the midline, with a margin
    near = np.concatenate([x[np.concatenate([a, b])] for x, (a, b, _, _) in zip(faces, lips)])
    low, high = near.min(axis=0) - margin, near.max(axis=0) + margin
    fig, axes = _figure(1, len(faces), (3.2 * len(faces), 4.2), squeeze=False)
    for ax, x, (a, b, top, bottom), title in zip(axes[0], faces, lips, titles):
        section = pv.PolyData(x, _cells(triangles)).slice(normal="x", origin=tuple(centre))
        if section.n_cells:
            segments = section.points[section.lines.reshape(-1, 3)[:, 1:]]  # (S, 2, 3)
            ax.add_collection(LineCollection(segments[:, :, [2, 1]], colors="black", linewidths=2.0))
        for group, end, colour in ((a, bottom, "tab:red"), (b, top, "tab:blue")):
            ax.plot(x[group, 2], x[group, 1], "o", color=colour, ms=4)
            ax.plot(x[end, 2], x[end, 1], "o", mfc="none", mec=colour, ms=12, mew=2.0)
        ax.set_xlim(low[2], high[2])
        ax.set_ylim(low[1], high[1])
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("z (cm, forward)")
    axes[0][0].set_ylabel("y (cm, up)")
    fig.suptitle("the mouth's midline section: skin (black), upper lip (red), lower lip (blue)", fontsize=10)
    return _save_figure(fig, path)


def image_grid(path, images, titles=None, columns: int | None = None, scales=None,
               style: GridStyle | None = None) -> Path:
    """Save images side by side with matplotlib (off-screen), for renders and their derivatives.

    Parameters
    ----------
    path : str or Path
        Output picture (its format from the suffix).
    images : list of (H, W, 3) colour images in [0, 1] (clipped), (H, W) scalar maps, or None
        (a blank cell, to line up a grid)
    titles : list of str, optional
    columns : int, optional
        Cells per row, at least 1 (default: all in one row, up to 4).
    scales : list of MapScale or None, optional
        Per image: a scalar map's colour scale, whether it is centred on 0 and its colour bar's
        title (each scalar map gets a bar; NaN pixels, such as the background of a depth map,
        are left white); None, or a None entry, is ``MapScale()``.  Colour images ignore theirs.
    style : GridStyle, optional
        The colour maps and the cells' size (default ``GridStyle()``).
    """
    from matplotlib.ticker import MaxNLocator

    style = GridStyle() if style is None else style
    n = len(images)
    scales = [MapScale() if s is None else s for s in ([None] * n if scales is None else scales)]
    if len(scales) != n or not all(isinstance(s, MapScale) for s in scales):
        raise InputError(f"scales: expected one MapScale (or None) per image, {n}, got {len(scales)}")
    if columns is not None and not (_is_whole(columns) and columns >= 1):
        raise InputError(f"columns: expected a whole number >= 1, got {columns!r}")
    columns = columns or min(n, 4)
    rows = -(-n // columns)
    first = np.asarray(next(im for im in images if im is not None))
    aspect = first.shape[0] / first.shape[1]
    inches = style.tile_inches
    fig, axes = _figure(rows, columns, figsize=(inches * columns, inches * aspect * rows + 1.0 * rows), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k >= n or images[k] is None:
            continue
        img = np.asarray(images[k], dtype=float)
        if img.ndim == 3:
            ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
        else:
            scale = scales[k]
            centred = scale.symmetric if scale.symmetric is not None else (np.nanmin(img) < 0 < np.nanmax(img))
            if scale.limits is not None:
                lo, hi = scale.limits
            elif centred:
                hi = float(np.nanpercentile(np.abs(img), 99.5)) or 1.0
                lo = -hi
            else:
                lo, hi = float(np.nanmin(img)), float(np.nanmax(img))
            shown = ax.imshow(img, cmap=style.diverging if centred else style.sequential, interpolation="nearest",
                              vmin=lo, vmax=hi)
            bar = fig.colorbar(shown, ax=ax, orientation="horizontal", fraction=0.05, pad=0.03,
                               extend=_extend([img[np.isfinite(img)]], (lo, hi)))
            bar.ax.tick_params(labelsize=7)
            bar.locator = MaxNLocator(4)
            bar.update_ticks()
            if scale.title:
                bar.set_label(scale.title, fontsize=8)
        if titles and titles[k]:
            ax.set_title(titles[k], fontsize=9)
    return _save_figure(fig, path)


def bar_charts(path, groups, titles, ylabel="value", threshold: float | None = None,
               inches=(6.5, 2.6)) -> Path:
    """Horizontal panels of bar charts, one per ``groups`` entry, each a dict ``label -> value``
    (e.g. a fit's blendshape weights beside its muscle activations); ``ylabel`` names the values
    (one name, or one per panel); ``threshold`` draws the line below which a value counts as zero."""
    fig, axes = _figure(1, len(groups), figsize=(inches[0] * len(groups), inches[1] + 1.2), squeeze=False)
    ylabels = [ylabel] * len(groups) if isinstance(ylabel, str) else list(ylabel)
    for ax, values, title, ylabel in zip(axes[0], groups, titles, ylabels):
        labels, heights = list(values), np.asarray(list(values.values()), dtype=float)
        ax.bar(range(len(heights)), heights, color=["tab:red" if h < 0 else "tab:blue" for h in heights])
        ax.set_xticks(range(len(heights)), labels, rotation=70, ha="right", fontsize=7)
        ax.axhline(0, color="black", lw=0.6)
        if threshold is not None:
            for s in (threshold, -threshold):
                ax.axhline(s, color="grey", lw=0.5, ls="--")
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(ylabel, fontsize=8)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    key = [Patch(color="tab:blue", label="positive"), Patch(color="tab:red", label="negative")]
    if threshold is not None:
        key.append(Line2D([], [], color="grey", lw=0.5, ls="--", label=f"|value| = {threshold:g}: counted as used"))
    axes[0][0].legend(handles=key, fontsize=7, loc="best")  # where the bars leave room
    return _save_figure(fig, path)


def control_labels(names, model=None, sep: str = " ") -> list[str]:
    """Each control's code with its name beside it, ``"AU12_L lip corner puller, left"``, from
    the model file's ``blendshape_descriptions`` (the stylised face stores the FACS names of its
    action units there, ``data_small/make_face.py``); a description's remark in brackets is
    left out, and a code the model does not describe (a jaw control, another rig's name such as
    ``mouthSmile_L``, which says what it is) stays as it is.  ``sep`` goes between the code and
    its name (a line break for a tile's title)."""
    names = [str(n) for n in names]
    described = {}
    if model is not None and "blendshape_descriptions" in getattr(model, "arrays", {}):
        described = dict(zip((str(n) for n in model.blendshape_names), (str(d) for d in model.blendshape_descriptions)))
    labels = []
    for name in names:
        text = described.get(name, "").split(" (")[0].strip()
        labels.append(f"{name}{sep}{text}" if text else name)
    return labels


def fit_title(label: str, rms_mm: float | None = None, used: int | None = None, of: int | None = None,
              what: str = "controls", more: str | None = None) -> str:
    """A comparison tile's title with its numbers: the model on the first line, then its RMS
    error (mm) and how many of its controls it uses (``used`` of ``of`` above
    :data:`reference.experiments.ACTIVE`), e.g. ``"muscle fit\\nRMS 0.21 mm, 3/17 activations"``;
    ``more`` adds a third line."""
    numbers = []
    if rms_mm is not None:
        numbers.append(f"RMS {rms_mm:.2f} mm")
    if used is not None:
        numbers.append(f"{used}/{of} {what}" if of is not None else f"{used} {what}")
    lines = [label] + ([", ".join(numbers)] if numbers else []) + ([more] if more else [])
    return "\n".join(lines)


def show(*paths) -> None:
    """Show pictures inline when this runs in a Jupyter kernel (a lesson opened as a notebook:
    the picture it wrote appears under the cell); in a plain script or a terminal, nothing (the
    lesson prints where it wrote them)."""
    try:
        from IPython import get_ipython
    except ImportError:  # no IPython: not a notebook
        return
    shell = get_ipython()
    if shell is None or getattr(shell, "kernel", None) is None:
        return
    from IPython.display import Image, display

    for p in paths:
        display(Image(filename=str(p)))
