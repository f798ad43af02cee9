"""Pictures: off-screen pyvista renders of faces, for the demo, the tutorials and the README.

Nothing here is part of the differentiable model (that renderer is ``render.py``); these are
for people to look at.  pyvista renders off-screen (EGL or OSMesa), so no display is needed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_path

__all__ = ["render_faces", "render_anatomy", "muscle_colours", "image_grid", "bar_charts", "lip_profiles", "mouth_loop",
           "mouth_cavity", "VIEWS"]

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


def _frame_tile(plotter, title, view: str, centre, zoom: float) -> None:
    """Title and camera of the current tile (a view of :data:`VIEWS` about ``centre``)."""
    if title:
        if "|" in title:
            raise InputError(f"picture title {title!r}: VTK's font has no '|' (it would vanish); say it in words")
        text = plotter.add_text(title, position="upper_edge", font_size=10, color="black")
        # on a white box: a close-up fills the tile, and black text on a dark colour map vanishes
        text.prop.background_color, text.prop.background_opacity = "white", 0.85
    pos, focal, up = VIEWS[view]
    plotter.camera_position = [tuple(centre + pos), tuple(centre + focal), up]
    plotter.camera.view_angle = 22.0
    plotter.camera.zoom(zoom)


def _save(plotter, path) -> Path:
    """Write the plotter's picture to ``path`` whole (:func:`reference.io.atomic_path`: a reader
    never opens half a PNG) and close the plotter."""
    path = Path(path)
    for bar in plotter.scalar_bars.values():  # black text on a white box: readable over a dark face
        for text in (bar.GetTitleTextProperty(), bar.GetLabelTextProperty()):
            text.SetBackgroundColor(1.0, 1.0, 1.0)
            text.SetBackgroundOpacity(0.85)
    try:
        with atomic_path(path) as tmp:  # pyvista picks the image format from the suffix, which it keeps
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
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


def render_faces(path, faces, triangles, colors=None, titles=None, view="front",
                 columns: int | None = None, tile=(360, 420), zoom: float = 1.0,
                 scalars=None, cmap="viridis", clim=None, focus=None, scalar_title: str = "value",
                 mouth=None) -> Path:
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
    scalar_title : str
        The colour bar's title (name and unit of the scalar field).
    focus : ndarray (3,), optional
        Point the cameras look at (default: the centre of the first surface).
    mouth : ndarray of int, optional
        The inner lip contour as a loop (:func:`mouth_loop`): a dark mouth interior is drawn
        behind it (:func:`mouth_cavity`).

    Returns
    -------
    Path of the PNG.
    """
    pv = _pyvista()
    n = len(faces)
    plotter, columns = _plotter(pv, n, columns or min(n, 5), tile)
    views = [view] * n if isinstance(view, str) else list(view)
    cells = _cells(triangles)
    if scalars is not None and clim is None:
        clim = (min(float(np.min(v)) for v in scalars), max(float(np.max(v)) for v in scalars))
    centre = np.asarray(faces[0]).mean(axis=0) if focus is None else np.asarray(focus, dtype=float)
    for i, X in enumerate(faces):
        plotter.subplot(i // columns, i % columns)
        plotter.set_background("white")
        mesh = pv.PolyData(np.asarray(X, dtype=float), cells)
        if scalars is not None:  # one scale for all tiles, its bar (name and unit) on the first
            # (labelled at its two ends: VTK centres the title over the labels, where a middle
            # label would sit under the title's text)
            mesh.point_data[scalar_title] = np.asarray(scalars[i], dtype=float)
            plotter.add_mesh(mesh, scalars=scalar_title, cmap=cmap, clim=clim, smooth_shading=True,
                             show_scalar_bar=(i == 0),
                             scalar_bar_args=dict(title=scalar_title, color="black", n_labels=2, fmt="%.2g",
                                                  vertical=False, position_x=0.15, position_y=0.02, width=0.7,
                                                  height=0.06, title_font_size=13, label_font_size=11))
        elif colors is not None:
            mesh.point_data["rgb"] = np.round(255 * np.clip(colors, 0, 1)).astype(np.uint8)
            plotter.add_mesh(mesh, scalars="rgb", rgb=True, smooth_shading=True)
        else:
            plotter.add_mesh(mesh, color="lightgrey", smooth_shading=True)
        if mouth is not None:
            points, tris = mouth_cavity(X, mouth)
            plotter.add_mesh(pv.PolyData(points, _cells(tris)), color=(0.22, 0.06, 0.07), smooth_shading=False)
        _frame_tile(plotter, titles[i] if titles else None, views[i], centre, zoom)
    return _save(plotter, path)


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


def render_anatomy(path, skins, triangles, fleshes, tets, muscle_tets, muscle_names, curves=None,
                   curve_offsets=None, titles=None, view="three_quarter", columns: int | None = None,
                   tile=(420, 460), skin_opacity: float = 0.22, zoom: float = 1.0, focus=None,
                   activations=None) -> Path:
    """Muscles inside a translucent skin, one tile per pose.

    Parameters
    ----------
    skins : list of ndarray (V, 3)
        Skin positions per tile.
    triangles : ndarray (F, 3)
    fleshes : list of ndarray (N, 3)
        Flesh vertex positions per tile (the muscles' tets are drawn from these).
    tets : ndarray (T, 4)
    muscle_tets : list of ndarray of int
        The tets of each muscle.
    muscle_names : list of str
        Their names (a left/right pair shares a colour, see :func:`muscle_colours`).
    curves : list of ndarray (P, 3), optional
        Muscle centre-line points per tile, split by ``curve_offsets`` (M + 1,).
    activations : list of ndarray (M,), optional
        Colour the muscles of each tile by activation (0 white, 1 dark red, with a colour bar)
        instead of by name (then a legend names the muscles by colour).
    """
    pv = _pyvista()
    n = len(skins)
    legend = activations is None  # then one more tile: which colour is which muscle
    plotter, columns = _plotter(pv, n + legend, columns or min(n + legend, 5), tile)
    views = [view] * n if isinstance(view, str) else list(view)
    tri_cells = _cells(triangles)
    import matplotlib

    colours = muscle_colours(muscle_names)
    heat = matplotlib.colors.ListedColormap(matplotlib.colormaps["Reds"](np.linspace(0.15, 1.0, 256)))
    centre = np.asarray(skins[0]).mean(axis=0) if focus is None else np.asarray(focus, dtype=float)
    for i in range(n):
        plotter.subplot(i // columns, i % columns)
        plotter.set_background("white")
        for m, mt in enumerate(muscle_tets):
            kinds = np.full(len(mt), pv.CellType.TETRA, dtype=np.uint8)
            grid = pv.UnstructuredGrid(_cells(np.asarray(tets)[mt]), kinds, np.asarray(fleshes[i], dtype=float))
            surface = grid.extract_surface(algorithm="dataset_surface").clean().smooth_taubin(n_iter=20)
            if activations is None:
                plotter.add_mesh(surface, color=colours[m], smooth_shading=True)
            else:  # one scalar per muscle on a shared 0..1 scale, its bar on the first tile only
                surface.point_data["muscle activation"] = np.full(surface.n_points, float(activations[i][m]))
                plotter.add_mesh(surface, scalars="muscle activation", cmap=heat, clim=(0.0, 1.0), smooth_shading=True,
                                 show_scalar_bar=(i == 0 and m == 0),
                                 scalar_bar_args=dict(title="muscle activation", color="black", n_labels=2,
                                                      fmt="%.1f", vertical=False, position_x=0.25, width=0.5))
        if curves is not None:
            for m in range(len(curve_offsets) - 1):
                pts = np.asarray(curves[i])[curve_offsets[m]:curve_offsets[m + 1]]
                plotter.add_mesh(pv.lines_from_points(pts), color="black", line_width=3)
        skin = pv.PolyData(np.asarray(skins[i], dtype=float), tri_cells)
        plotter.add_mesh(skin, color=(0.85, 0.7, 0.6), opacity=skin_opacity, smooth_shading=True)
        _frame_tile(plotter, titles[i] if titles else None, views[i], centre, zoom)
    if legend:  # a left/right pair shares a colour: one entry per pair
        plotter.subplot(n // columns, n % columns)
        plotter.set_background("white")
        pairs = {}
        for k, nm in enumerate(muscle_names):
            pairs.setdefault(_pair_name(nm).replace("_", " "), colours[k])
        plotter.add_legend([[nm, c] for nm, c in pairs.items()], bcolor="white", face="rectangle",
                           size=(0.9, min(0.9, 0.05 * len(pairs))), loc="center")
        plotter.add_text("muscles", position="upper_edge", font_size=10, color="black")
    return _save(plotter, path)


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


def image_grid(path, images, titles=None, columns: int | None = None, cmap: str = "RdBu_r",
               symmetric=None, tile_inches: float = 3.2, bar_titles=None) -> Path:
    """Save images side by side with matplotlib (off-screen), for renders and their derivatives.

    Parameters
    ----------
    images : list of (H, W, 3) colour images in [0, 1] (clipped) or (H, W) scalar maps
    titles : list of str, optional
    cmap : colormap of the scalar maps
    symmetric : list of bool, optional
        Per image: scalar maps centred on 0 (default for scalar maps with both signs).
    bar_titles : list of str or None, optional
        Per image: the name and unit of a scalar map's colour bar (each scalar map gets one; NaN
        pixels, such as the background of a depth map, are left white).
    """
    from matplotlib.ticker import MaxNLocator

    n = len(images)
    columns = columns or min(n, 4)
    rows = -(-n // columns)
    first = np.asarray(images[0])
    aspect = first.shape[0] / first.shape[1]
    fig, axes = _figure(rows, columns, figsize=(tile_inches * columns, tile_inches * aspect * rows + 1.0 * rows),
                        squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        ax.axis("off")
        if k >= n:
            continue
        img = np.asarray(images[k], dtype=float)
        if img.ndim == 3:
            ax.imshow(np.clip(img, 0, 1), interpolation="nearest")
        else:
            centred = symmetric[k] if symmetric is not None else (np.nanmin(img) < 0 < np.nanmax(img))
            limit = np.nanpercentile(np.abs(img), 99.5) or 1.0  # a few spikes would wash out the rest
            kw = dict(vmin=-limit, vmax=limit) if centred else {}
            shown = ax.imshow(img, cmap=cmap if centred else "viridis", interpolation="nearest", **kw)
            bar = fig.colorbar(shown, ax=ax, orientation="horizontal", fraction=0.05, pad=0.03)
            bar.ax.tick_params(labelsize=7)
            bar.locator = MaxNLocator(4)
            bar.update_ticks()
            if bar_titles is not None and bar_titles[k]:
                bar.set_label(bar_titles[k], fontsize=8)
        if titles:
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
