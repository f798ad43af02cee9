"""Deterministic generator of the stylised face surface rig (the embedded default model).

Run ``python -m data_small.make_face`` from the repository root to rewrite ``face_tiny.npz`` and
``face_small.npz`` beside this file (byte-identical to the committed ones), or
``python -m data_small.make_face --columns 121 --out face_large.npz`` for a finer face.  Each file
holds the surface rig and its volumetric model (flesh tets, constraints, muscles), made by
:func:`reference.builder.build` from the surface alone.

How the face is made
--------------------
Everything is in centimetres, +x the subject's left, +y up, +z out of the face (the ICT face
model's axes and scale, so that the two rigs are interchangeable in the tutorials).

1. A structured grid over parameters ``(u, y)``, ``u`` in [-1, 1] across the face and ``y`` from
   the chin to the forehead; ``x = u * halfwidth(y)`` gives an egg-shaped outline.  Rows are
   graded towards the mouth line so that the lips are resolved even on the tiny grid.
2. The mouth is a slit: along the mouth row, the vertices strictly between the two corners are
   duplicated, the originals belong to the upper lip and the copies to the lower lip, so the
   lips are separate surfaces that meet only at the corners.  At rest they are 0.6 mm apart at
   the middle, at the bottom of a steep groove, so their facing sides point up and down and can
   press together.
3. The depth ``z(x, y)`` is an ellipsoid-like head front plus smooth bumps and dents: brows,
   eye sockets with eyeballs, nose ridge, tip and wings, cheeks and cheekbones, the muzzle over
   the teeth, lips, nasolabial folds, the mentolabial dent and the chin.
4. Blendshapes are smooth local displacement fields named after FACS action units, evaluated
   at the rest positions; jaw weights are a smooth field that is 1 on the chin and lower lip,
   0 on the upper lip and above, and jumps only across the slit.

No random numbers are used; floats are rounded to 1e-9 cm (1e-9 for weights and colours) before
writing, so that the output does not depend on the last bit of a library's ``exp``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reference import io

HERE = Path(__file__).resolve().parent
RESOLUTIONS = {"tiny": 17, "small": 41}  # columns across the face

# Geometry constants (cm).
Y_BOTTOM, Y_TOP = -8.6, 8.0  # chin bottom, top of the forehead
HALF_WIDTH = 6.6  # at the cheekbones
Y_MOUTH = -3.5  # mouth line
MOUTH_HALF_WIDTH = 2.5  # target; snapped to a grid column
LIP_GAP = 0.06  # rest gap between the lips at the middle of the mouth
JAW_PIVOT = (0.0, 1.0, 3.5)  # near the temporomandibular joints, on the midline
EYE_CENTRE = (3.1, 3.3)  # (|x|, y) of the eye centres

# Blendshape descriptions (FACS names); _L is the subject's left (+x).
BLENDSHAPES = {
    "AU1": "inner brow raiser",
    "AU2_L": "outer brow raiser, left",
    "AU2_R": "outer brow raiser, right",
    "AU4": "brow lowerer",
    "AU6": "cheek raiser",
    "AU9": "nose wrinkler",
    "AU10": "upper lip raiser",
    "AU12_L": "lip corner puller, left",
    "AU12_R": "lip corner puller, right",
    "AU14_L": "dimpler, left",
    "AU14_R": "dimpler, right",
    "AU15_L": "lip corner depressor, left",
    "AU15_R": "lip corner depressor, right",
    "AU17": "chin raiser",
    "AU18": "lip pucker",
    "AU20": "lip stretcher",
    "AU22": "lip funneler",
    "AU24": "lip pressor",
    "AU25": "lips part",
    "AU26": "jaw drop corrective (use with the jaw opened by about 0.3 rad)",
}


# ----------------------------------------------------------------------------- smooth helpers
def smoothstep(a):
    """C1 ramp: 0 for a <= 0, 1 for a >= 1, 3a^2 - 2a^3 between."""
    a = np.clip(a, 0.0, 1.0)
    return a * a * (3.0 - 2.0 * a)


def gauss(x, y, cx, cy, sx, sy):
    """Anisotropic Gaussian bump, 1 at (cx, cy)."""
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def halfwidth(y):
    """Half the face width at height y: egg-shaped, widest at the cheekbones (y = 2)."""
    top = 1.0 - 0.12 * ((y - 2.0) / 6.0) ** 2
    bottom = 1.0 - 0.55 * (np.clip(2.0 - y, 0.0, None) / 10.6) ** 2.2
    return HALF_WIDTH * np.where(y >= 2.0, top, bottom)


class Face:
    """The fields of the stylised face, as functions of rest coordinates.

    ``side`` is +1 on the upper-lip side of the mouth, -1 on the lower-lip side (the sign of
    ``y - Y_MOUTH``, except on the slit where it says which copy a vertex is).
    """

    def __init__(self, mouth_half_width: float):
        self.wm = mouth_half_width

    def mouth_mask(self, x):
        """1 at the middle of the mouth, 0 at and beyond the corners (C1)."""
        s = np.clip(1.0 - (x / self.wm) ** 2, 0.0, None)
        return s ** 1.5

    def lip_side(self, x, y, side, width=1.2, sharpness=0.8, decay=1.2):
        """Smooth 'upper-ness' field: 1 above the mouth, 0 below; jumps only across the slit."""
        a = 0.5 + (y - Y_MOUTH) / width
        a = a + sharpness * side * self.mouth_mask(x) * np.exp(-np.abs(y - Y_MOUTH) / decay)
        return smoothstep(a)

    def gap(self, x):
        return LIP_GAP * self.mouth_mask(x)

    def vermilion_top(self, x):
        """Upper border of the upper lip: a Cupid's bow."""
        bow = 0.10 * np.exp(-0.5 * ((np.abs(x) - 0.45) / 0.25) ** 2) - 0.06 * np.exp(-0.5 * (x / 0.2) ** 2)
        return Y_MOUTH + 0.25 + 0.55 * self.mouth_mask(x) ** 0.5 + bow

    def vermilion_bottom(self, x):
        return Y_MOUTH - 0.25 - 0.6 * self.mouth_mask(x) ** 0.5

    def depth(self, x, y, side):
        """z of the surface at rest (cm)."""
        u = x / halfwidth(y)
        ax = np.abs(x)
        z = 10.3 - 0.028 * y ** 2 - 7.0 * (1.0 - np.sqrt(1.0 - (0.93 * u) ** 2))
        # forehead and brow ridge
        brow_y = 4.7 + 0.25 * (1.0 - ((ax - 3.0) / 2.0) ** 2)
        z += 0.45 * np.exp(-0.5 * ((y - brow_y) / 0.5) ** 2) * smoothstep((5.3 - ax) / 1.5)
        # eye sockets and eyeballs
        ex, ey = EYE_CENTRE
        z += -1.0 * gauss(ax, y, ex, ey, 1.7, 1.15)
        z += 0.6 * gauss(ax, y, ex, ey, 1.05, 0.62)
        # nose: ridge, tip, wings
        bridge = 1.0 * smoothstep((3.9 - y) / 2.5) * smoothstep((y + 0.2) / 0.8)
        tip = 1.9 * np.exp(-0.5 * ((y - 0.55) / 0.75) ** 2)
        sigma = 0.42 + 0.35 * np.exp(-0.5 * ((y - 0.5) / 0.9) ** 2)
        z += (bridge + tip) * np.exp(-0.5 * (x / sigma) ** 2)
        z += 0.55 * gauss(ax, y, 1.15, 0.15, 0.42, 0.45)
        # cheeks, cheekbones, muzzle over the teeth, nasolabial folds
        z += 0.55 * gauss(ax, y, 3.4, 0.4, 1.5, 1.3)
        z += 0.3 * gauss(ax, y, 4.5, 2.0, 1.0, 0.7)
        z += 0.9 * gauss(x, y, 0.0, -3.6, 2.6, 2.0)
        fold = _distance_to_segment(ax, y, (1.45, -0.2), (2.9, -3.9))
        z += -0.22 * np.exp(-0.5 * (fold / 0.3) ** 2)
        # philtrum
        z += -0.08 * np.exp(-0.5 * (x / 0.22) ** 2) * smoothstep((y - Y_MOUTH - 0.5) / 0.5) * smoothstep((-0.6 - y) / 0.4)
        # lips: vermilion bulges and the groove where they meet
        m = self.mouth_mask(x)
        upper = side > 0
        z += np.where(upper, 0.42 * m * np.exp(-0.5 * ((y - Y_MOUTH - 0.42) / 0.32) ** 2),
                      0.48 * m * np.exp(-0.5 * ((y - Y_MOUTH + 0.5) / 0.36) ** 2))
        z += -0.75 * m * np.exp(-np.abs(y - Y_MOUTH) / 0.2)
        # mentolabial dent and chin
        z += -0.35 * gauss(x, y, 0.0, -5.0, 1.8, 0.45)
        z += 0.7 * gauss(x, y, 0.0, -7.0, 1.6, 1.1)
        return z

    def jaw_weight(self, x, y, side):
        """Jaw skinning weight: 1 on chin and lower lip, 0 on upper lip and above."""
        rise = 1.1 * np.clip(np.abs(x) - self.wm, 0.0, None)
        a = 0.5 + (Y_MOUTH + rise - y) / 3.0
        # mask**0.6: the lips part sharply right up to the corners, where the term still vanishes
        a = a - 0.8 * side * self.mouth_mask(x) ** 0.6 * np.exp(-np.abs(y - Y_MOUTH) / 1.2)
        return smoothstep(a)

    def albedo(self, x, y, side):
        """Per-vertex RGB reflectance in [0, 1]: skin, redder lips, dark brows, eyes."""
        ax = np.abs(x)
        skin = np.array([0.80, 0.60, 0.50])
        col = np.broadcast_to(skin, x.shape + (3,)).copy()
        blush = 0.5 * gauss(ax, y, 3.3, 0.3, 1.3, 1.1)
        col = _mix(col, np.array([0.82, 0.50, 0.45]), blush)
        # lips between the vermilion borders
        top = self.vermilion_top(x)
        bot = self.vermilion_bottom(x)
        inside = smoothstep((top - y) / 0.12 + 0.5) * smoothstep((y - bot) / 0.12 + 0.5)
        inside = inside * smoothstep((self.wm + 0.15 - ax) / 0.3)
        col = _mix(col, np.array([0.70, 0.33, 0.34]), inside)
        # brows
        brow_y = 4.85 + 0.25 * (1.0 - ((ax - 3.0) / 2.0) ** 2)
        brow = smoothstep((0.28 - np.abs(y - brow_y)) / 0.12) * smoothstep((ax - 1.0) / 0.4) * smoothstep((4.9 - ax) / 0.5)
        col = _mix(col, np.array([0.30, 0.21, 0.16]), brow)
        # eyes: an almond of sclera, an iris and a pupil
        ex, ey = EYE_CENTRE
        s = (ax - ex) / 1.45
        lid_up = ey + 0.55 * (1.0 - s ** 2)
        lid_lo = ey - 0.38 * (1.0 - s ** 2)
        almond = smoothstep((lid_up - y) / 0.16 + 0.5) * smoothstep((y - lid_lo) / 0.16 + 0.5) * (np.abs(s) < 1.0)
        col = _mix(col, np.array([0.93, 0.92, 0.90]), almond)
        r = np.hypot(ax - ex, y - ey)
        col = _mix(col, np.array([0.28, 0.38, 0.52]), almond * smoothstep((0.42 - r) / 0.08))
        col = _mix(col, np.array([0.05, 0.05, 0.06]), almond * smoothstep((0.17 - r) / 0.06))
        # nostrils
        nostril = gauss(ax, y, 0.45, -0.45, 0.18, 0.1)
        col = _mix(col, np.array([0.45, 0.27, 0.24]), 0.8 * nostril)
        return col


def _mix(a, b, t):
    t = np.asarray(t)[..., None]
    return (1.0 - t) * a + t * b


def _distance_to_segment(x, y, p, q):
    p, q = np.asarray(p, float), np.asarray(q, float)
    d = q - p
    s = np.clip(((x - p[0]) * d[0] + (y - p[1]) * d[1]) / (d @ d), 0.0, 1.0)
    return np.hypot(x - p[0] - s * d[0], y - p[1] - s * d[1])


# ----------------------------------------------------------------------------- blendshapes
def blendshape_fields(face: Face, x, y, side):
    """Displacement (cm) of every named blendshape at the rest points, dict name -> (N, 3)."""
    ax = np.abs(x)
    sx = np.tanh(x / 0.6)  # smooth sign of x
    wm = face.wm
    up = face.lip_side(x, y, side)  # 1 on the upper lip, 0 on the lower
    lips = gauss(x, y, 0.0, Y_MOUTH, 2.4, 0.95)
    m = face.mouth_mask(x)
    at_slit = m * np.exp(-np.abs(y - Y_MOUTH) / 0.6)

    def vec(dx, dy, dz):
        return np.stack(np.broadcast_arrays(dx, dy, dz), axis=-1).astype(float)

    def corner(sign, sx_, sy_, cy=Y_MOUTH):
        return gauss(x, y, sign * wm, cy, sx_, sy_)

    brow_region = smoothstep((y - 3.7) / 0.8)
    D = {}
    g = gauss(ax, y, 1.5, 5.0, 1.3, 1.4) * brow_region
    D["AU1"] = vec(0.0, 0.55 * g, 0.03 * g)
    for name, sign in (("AU2_L", 1), ("AU2_R", -1)):
        g = gauss(x, y, sign * 3.7, 5.0, 1.2, 1.3) * brow_region
        D[name] = vec(sign * 0.06 * g, 0.5 * g, 0.0)
    g = gauss(ax, y, 1.9, 4.6, 1.3, 1.1) * brow_region
    D["AU4"] = vec(-0.25 * sx * g, -0.4 * g, 0.1 * g)
    g = gauss(ax, y, 3.3, 1.8, 1.5, 1.1)
    D["AU6"] = vec(0.0, 0.38 * g, 0.15 * g)
    g = gauss(ax, y, 0.85, 1.7, 0.7, 1.1)
    D["AU9"] = vec(-0.05 * sx * g, 0.3 * g, 0.05 * g)
    g = up * gauss(x, y, 0.0, Y_MOUTH + 0.8, 2.3, 1.0) * (1.0 + 0.4 * (x / 2.0) ** 2)
    D["AU10"] = vec(0.0, 0.45 * g, 0.1 * g)
    for name, sign in (("AU12_L", 1), ("AU12_R", -1)):
        g = corner(sign, 1.3, 1.1)
        c = gauss(x, y, sign * 3.1, -1.8, 1.0, 1.0)
        D[name] = vec(sign * 0.45 * g, 0.45 * g, -0.25 * g + 0.2 * c)
    for name, sign in (("AU14_L", 1), ("AU14_R", -1)):
        g = corner(sign, 0.9, 0.8)
        D[name] = vec(-sign * 0.1 * g, 0.0, -0.35 * g)
    for name, sign in (("AU15_L", 1), ("AU15_R", -1)):
        g = corner(sign, 1.2, 1.2, Y_MOUTH - 0.3)
        D[name] = vec(sign * 0.1 * g, -0.45 * g, -0.05 * g)
    g = (1.0 - up) * gauss(x, y, 0.0, -6.6, 2.0, 1.3)  # the chin boss rises most
    D["AU17"] = vec(0.0, 0.4 * g, 0.2 * g)
    D["AU18"] = vec(-0.35 * x * lips, 0.0, 0.5 * lips)
    g = gauss(ax, y, wm, Y_MOUTH, 1.4, 1.0)
    D["AU20"] = vec(0.45 * sx * g, -0.1 * g, -0.1 * g)
    D["AU22"] = vec(-0.3 * x / wm * lips, 0.25 * (2.0 * up - 1.0) * lips * m, 0.45 * lips)
    # AU24 closes the rest gap and presses the lips 0.2 mm into each other at the middle
    press = (0.5 * LIP_GAP + 0.01) / LIP_GAP
    D["AU24"] = vec(0.0, -(2.0 * up - 1.0) * press * face.gap(x) * np.exp(-np.abs(y - Y_MOUTH) / 0.8)
                    - 0.05 * (2.0 * up - 1.0) * lips, -0.1 * lips)
    D["AU24"][:, 0] -= 0.08 * x * lips  # and tightens the lips sideways
    D["AU25"] = vec(0.0, 0.3 * (2.0 * up - 1.0) * at_slit, 0.0)
    g = gauss(ax, y, 3.5, -2.5, 1.1, 1.2)
    low = (1.0 - up) * lips
    D["AU26"] = vec(-0.15 * sx * g, -0.2 * g - 0.1 * low, -0.3 * g + 0.1 * low)
    assert list(D) == list(BLENDSHAPES)
    return D


# ----------------------------------------------------------------------------- mesh
def _rows(n_below: int, n_above: int) -> np.ndarray:
    """Row heights, graded so that rows near the mouth line are 0.4 times the mean spacing."""
    def graded(s):
        return 0.4 * s + 0.6 * s * s  # slope 0.4 at the mouth, 1.6 at the far end

    s_below = graded(np.linspace(1.0, 0.0, n_below + 1))
    s_above = graded(np.linspace(0.0, 1.0, n_above + 1)[1:])
    return np.concatenate([Y_MOUTH + (Y_BOTTOM - Y_MOUTH) * s_below,
                           Y_MOUTH + (Y_TOP - Y_MOUTH) * s_above])


def make_face(columns: int = 41) -> dict:
    """Build the stylised face surface rig.

    Parameters
    ----------
    columns : int
        Odd number of grid columns across the face (>= 15); rows follow from the aspect ratio.

    Returns
    -------
    dict of arrays in the surface-rig format of :mod:`reference.io`.
    """
    g = _sheet(columns)
    face, x, y, side = g.face, g.x, g.y, g.side
    z = face.depth(x, y, side)
    neutral = np.stack([x, y, z], axis=1)
    uv = np.stack([(g.u + 1.0) / 2.0, (y - Y_BOTTOM) / (Y_TOP - Y_BOTTOM)], axis=1)
    fields = blendshape_fields(face, x, y, side)
    landmarks = _landmarks(g)
    names = list(BLENDSHAPES)
    return {
        "format": np.array(io.FORMAT),
        "format_version": np.array(io.FORMAT_VERSION, dtype=np.int64),
        "units": np.array("cm"),
        "description": np.array(f"stylised face, {g.nx} columns, generated by data_small/make_face.py"),
        "neutral": _round(neutral),
        "triangles": _triangles(g),
        "uv": _round(uv),
        "albedo": _round(face.albedo(x, y, side)),
        "blendshape_names": np.array(names),
        "blendshape_descriptions": np.array([BLENDSHAPES[n] for n in names]),
        "blendshape_deltas": _round(np.stack([fields[n] for n in names])),
        "jaw_pivot": np.array(JAW_PIVOT, dtype=float),
        "jaw_weights": _round(face.jaw_weight(x, y, side)),
        "landmark_names": np.array(list(landmarks)),
        "landmark_vertices": np.array(list(landmarks.values()), dtype=np.int64),
        **io.pack_ragged("curve", _curves(g)),
        **io.pack_ragged("group", _groups(g)),
    }


@dataclass
class _Sheet:
    """The face's vertex grid with the mouth slit cut in: per vertex its grid parameter ``u``, its
    position ``x, y`` in the front view and its side of the mouth (+1 above, -1 below); the grid's
    vertex ids, the lower-lip copies of the mouth row, and where the mouth is."""

    face: "Face"
    nx: int
    us: np.ndarray
    u: np.ndarray
    x: np.ndarray
    y: np.ndarray
    side: np.ndarray
    grid: np.ndarray  # (ny, nx) vertex ids
    lower_row: np.ndarray  # the mouth row as the lower lip sees it (slit columns are copies)
    r_m: int  # the mouth row
    c0: int  # the middle column
    half_cols: int  # columns from the middle to a mouth corner
    wm: float  # the mouth's half width


def _sheet(columns: int) -> _Sheet:
    if columns < 15 or columns % 2 == 0:
        raise ValueError(f"columns must be an odd number >= 15, got {columns}")
    nx = columns
    rows_total = int(round(nx * (Y_TOP - Y_BOTTOM) / (2 * HALF_WIDTH) * 1.25))
    n_below = int(round(rows_total * (Y_MOUTH - Y_BOTTOM) / (Y_TOP - Y_BOTTOM)))
    ys = _rows(n_below, rows_total - n_below)
    ny, r_m = ys.size, n_below  # r_m: index of the mouth row
    us = np.linspace(-1.0, 1.0, nx)
    c0 = nx // 2
    # mouth corners: the column closest to the target half-width
    du = us[1] - us[0]
    half_cols = int(round(MOUTH_HALF_WIDTH / halfwidth(Y_MOUTH) / du))
    wm = float(halfwidth(Y_MOUTH) * us[c0 + half_cols])
    face = Face(wm)

    U, Y = np.meshgrid(us, ys)  # (ny, nx)
    grid = (np.arange(ny * nx).reshape(ny, nx))
    # the slit: columns strictly between the corners on the mouth row get a lower-lip copy
    slit_cols = np.arange(c0 - half_cols + 1, c0 + half_cols)
    copies = ny * nx + np.arange(slit_cols.size)
    lower_row = grid[r_m].copy()
    lower_row[slit_cols] = copies

    u = np.concatenate([U.reshape(-1), us[slit_cols]])
    y = np.concatenate([Y.reshape(-1), np.full(slit_cols.size, Y_MOUTH)])
    x = u * halfwidth(y)
    side = np.sign(y - Y_MOUTH)
    side[grid[r_m]] = 1.0
    side[copies] = -1.0
    # open the slit by the rest gap: a displacement that decays away from the mouth line with
    # slope below 1, so rows keep their order and no triangle flips
    y = y + 0.5 * side * face.gap(x) * np.exp(-np.abs(y - Y_MOUTH) / 0.3)
    return _Sheet(face, nx, us, u, x, y, side, grid, lower_row, r_m, c0, half_cols, wm)


def _triangles(g: _Sheet) -> np.ndarray:
    """Two triangles per quad, diagonals mirrored about x = 0 so the mesh is symmetric; across the
    mouth row the upper lip's quads use the originals and the lower lip's the copies."""
    ny, nx = g.grid.shape
    tris = []
    for r in range(ny - 1):
        bottom = g.grid[r]  # on the mouth row seen from above: the upper-lip originals
        top = g.grid[r + 1] if r + 1 != g.r_m else g.lower_row
        a, b_, c, d = bottom[:-1], bottom[1:], top[1:], top[:-1]
        left = np.arange(nx - 1) < g.c0
        t1 = np.where(left[:, None], np.stack([a, b_, c], 1), np.stack([a, b_, d], 1))
        t2 = np.where(left[:, None], np.stack([a, c, d], 1), np.stack([b_, c, d], 1))
        tris += [t1, t2]
    return np.concatenate(tris).astype(np.int64)


def _landmarks(g: _Sheet) -> dict:
    """Named vertices: the nearest vertex in the front view, on the stated side of the mouth."""
    x, y, side = g.x, g.y, g.side

    def nearest(px, py, s=0):
        d = (x - px) ** 2 + (y - py) ** 2
        if s:
            d = np.where(side == s, d, np.inf)
        return int(np.argmin(d))

    ex, ey = EYE_CENTRE
    marks = {
        "forehead": (0.0, 7.0), "glabella": (0.0, 4.4), "nasion": (0.0, 3.7),
        "nose_tip": (0.0, 0.55), "subnasale": (0.0, -0.9),
        "chin": (0.0, -7.0), "chin_bottom": (0.0, -8.4), "mentolabial": (0.0, -5.0),
    }
    for s, sg in (("L", 1), ("R", -1)):
        marks.update({
            f"brow_inner_{s}": (sg * 1.3, 4.75), f"brow_mid_{s}": (sg * 3.0, 5.1),
            f"brow_outer_{s}": (sg * 4.6, 4.75), f"eye_inner_{s}": (sg * (ex - 1.45), ey),
            f"eye_outer_{s}": (sg * (ex + 1.45), ey), f"eye_upper_{s}": (sg * ex, ey + 0.55),
            f"eye_lower_{s}": (sg * ex, ey - 0.38), f"nose_ala_{s}": (sg * 1.2, 0.1),
            f"cheek_{s}": (sg * 3.4, 0.4), f"zygoma_{s}": (sg * 5.0, 1.9),
            f"temple_{s}": (sg * 5.6, 4.5), f"jaw_angle_{s}": (sg * 4.6, -5.6),
            f"mouth_corner_{s}": (sg * g.wm, Y_MOUTH),
        })
    landmarks = {k: nearest(*v) for k, v in marks.items()}
    landmarks["upper_lip_top"] = nearest(0.0, float(g.face.vermilion_top(0.0)), 1)
    landmarks["upper_lip_mid"] = int(g.grid[g.r_m, g.c0])
    landmarks["lower_lip_mid"] = int(g.lower_row[g.c0])
    landmarks["lower_lip_bottom"] = nearest(0.0, float(g.face.vermilion_bottom(0.0)), -1)
    return landmarks


def _curves(g: _Sheet) -> dict:
    """Lip and eye contours: vertex sequences, one vertex per column, left to right in the image."""
    u, x, y, side, us = g.u, g.x, g.y, g.side, g.us

    def column_curve(cols, y_of_x, s):
        seq = []
        for c in cols:
            in_col = np.flatnonzero((np.abs(u - us[c]) < 1e-12) & (side == s if s else True))
            seq.append(int(in_col[np.argmin(np.abs(y[in_col] - y_of_x(x[in_col[0]])))]))
        return seq

    mouth_cols = np.arange(g.c0 - g.half_cols, g.c0 + g.half_cols + 1)
    curves = {
        "lip_upper_outer": column_curve(mouth_cols, g.face.vermilion_top, 1),
        "lip_upper_inner": [int(v) for v in g.grid[g.r_m, mouth_cols]],
        "lip_lower_inner": [int(v) for v in g.lower_row[mouth_cols]],
        "lip_lower_outer": column_curve(mouth_cols, g.face.vermilion_bottom, -1),
    }
    ex, ey = EYE_CENTRE
    for s, sg in (("L", 1), ("R", -1)):
        eye_cols = np.flatnonzero(np.abs(np.abs(us * halfwidth(ey)) - ex) <= 1.45)
        if sg < 0:
            eye_cols = eye_cols[us[eye_cols] < 0]
        else:
            eye_cols = eye_cols[us[eye_cols] > 0]
        lid = lambda xx, h: ey + h * (1.0 - ((np.abs(xx) - ex) / 1.45) ** 2)  # noqa: E731
        curves[f"eye_upper_{s}"] = column_curve(eye_cols, lambda xx: lid(xx, 0.55), 1)
        curves[f"eye_lower_{s}"] = column_curve(eye_cols, lambda xx: lid(xx, -0.38), 1)
    return curves


def _groups(g: _Sheet) -> dict:
    """Vertex groups: the two lips (for lip-lip contact)."""
    x, y, side, face = g.x, g.y, g.side, g.face
    lip_band = (np.abs(x) <= g.wm) & (y <= face.vermilion_top(x) + 0.05) & (y >= face.vermilion_bottom(x) - 0.05)
    return {
        "lip_upper": np.flatnonzero(lip_band & (side > 0)).tolist(),
        "lip_lower": np.flatnonzero(lip_band & (side < 0)).tolist(),
    }


def _round(a):
    return np.round(np.asarray(a, dtype=float), 9) + 0.0  # + 0.0 turns -0.0 into 0.0


def with_anatomy(arrays: dict, layers: int = 2) -> dict:
    """The surface rig plus its volumetric part (:func:`reference.builder.build`), rounded.

    Floats are rounded like the surface's, and the rest lengths are measured again on the
    rounded curve, so that a loaded model is at rest exactly where it was written.
    """
    from reference import builder, muscles

    anat = builder.build(io.FaceModel(arrays, source="make_face"), layers=layers)
    vol = anat.to_arrays()
    X = _round(vol["flesh_vertices"])
    X[: len(arrays["neutral"])] = arrays["neutral"]
    bary = _round(vol["muscle_curve_bary"])
    bary /= bary.sum(axis=1, keepdims=True)
    C = np.einsum("pa,pad->pd", bary, X[vol["flesh_tets"][vol["muscle_curve_tets"]]])
    rest = muscles.curve_lengths(C, vol["muscle_curve_offsets"])
    ratio = vol["muscle_full_length"] / vol["muscle_rest_length"]  # L1 is rounded below: its last bit
    # otherwise differs between numpy builds (a product of two measured lengths)
    fibres = _round(vol["muscle_fibres"])
    vol.update(flesh_vertices=X, flesh_jaw_weights=_round(vol["flesh_jaw_weights"]), muscle_curve_bary=bary,
               muscle_fibres=fibres / np.linalg.norm(fibres, axis=1, keepdims=True),
               muscle_rest_length=rest, muscle_full_length=_round(rest * ratio))
    return {**arrays, **vol}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--columns", type=int, help="odd number of grid columns (a custom size)")
    parser.add_argument("--layers", type=int, default=2, help="prism layers through the flesh (default 2)")
    parser.add_argument("--surface-only", action="store_true", help="skip the volumetric part")
    parser.add_argument("--out", type=Path, help="output file for --columns")
    args = parser.parse_args(argv)
    jobs = {f"face_{args.columns}": args.columns} if args.columns else {f"face_{k}": c for k, c in RESOLUTIONS.items()}
    for name, columns in jobs.items():
        out = args.out if (args.columns and args.out) else HERE / f"{name}.npz"
        model = make_face(columns)
        if not args.surface_only:
            model = with_anatomy(model, args.layers)
        io.save(out, model)
        extra = (f", {len(model['flesh_tets'])} tets, {len(model['muscle_names'])} muscles"
                 if "flesh_tets" in model else "")
        print(f"wrote {out}: {len(model['neutral'])} vertices, {len(model['triangles'])} triangles, "
              f"{len(model['blendshape_names'])} blendshapes{extra}")


if __name__ == "__main__":
    main()
