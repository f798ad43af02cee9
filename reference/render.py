"""A small differentiable rasteriser with spherical-harmonics light (Sec. 8.3).

The paper fits the face to one RGB image through OpenDR.  This module is the plain-NumPy
stand-in: a pinhole camera, a z-buffer, Lambertian shading under a 9-coefficient
spherical-harmonics (SH) light with per-vertex albedo, and the derivatives of the image with
respect to the vertex positions, the light and the albedo.

Camera (:class:`Camera`).  OpenCV convention: camera coordinates ``X_c = R x + t`` with ``+z``
forward, ``+x`` right and ``+y`` down; pixel coordinates ``u = f_x X_c/Z_c + c_x`` (column) and
``v = f_y Y_c/Z_c + c_y`` (row).  Pixel ``(i, j)`` (row ``i``, column ``j``) is sampled at its
centre ``(u, v) = (j + 1/2, i + 1/2)``, along the ray ``r = ((u - c_x)/f_x, (v - c_y)/f_y, 1)``.

Rasterisation (:func:`rasterise`).  For a triangle with camera-space corners ``X_0, X_1, X_2``
(the columns of ``M``) the ray ``s r`` meets the triangle's plane where ``M mu = s r`` with
``sum(mu) = 1``.  So ``mu' = M^-1 r``, ``sigma = sum(mu')``, and

    mu = mu' / sigma      (perspective-correct barycentric coordinates),
    depth Z = 1 / sigma   (the ray's z component is 1),

and the pixel is inside when every ``mu' >= 0``.  Fragments are generated for each triangle's
pixel bounding box in blocks (NumPy ``repeat``, no loop over pixels or triangles inside a block),
and the nearest fragment per pixel wins.

Shading (:func:`sh_basis`, :func:`irradiance`).  Real SH in the order
``k = (l, m) = (0,0), (1,-1), (1,0), (1,1), (2,-2), (2,-1), (2,0), (2,1), (2,2)``
(Ramamoorthi and Hanrahan 2001, Eq. 3, with ``(x, y, z)`` the unit direction):

    Y_0 = 0.282095,
    Y_1 = 0.488603 y,   Y_2 = 0.488603 z,   Y_3 = 0.488603 x,
    Y_4 = 1.092548 xy,  Y_5 = 1.092548 yz,  Y_6 = 0.315392 (3 z^2 - 1),
    Y_7 = 1.092548 xz,  Y_8 = 0.546274 (x^2 - y^2).

A distant light ``L(omega) = sum_k gamma_k Y_k(omega)`` (one column of ``gamma (9, 3)`` per
colour channel) gives the irradiance at a surface with unit normal ``n``

    E(n) = int L(omega) max(n . omega, 0) d omega = sum_k A_l gamma_k Y_k(n),
    A_0 = pi,  A_1 = 2 pi / 3,  A_2 = pi / 4                (Ramamoorthi-Hanrahan, Eq. 8-9),

exactly for a light of bands ``l <= 2``.  A Lambertian surface of albedo ``c`` reflects
``c E / pi``, so the colour of vertex ``v`` is ``s_v = c_v * H(n_v) gamma`` with
``H_k(n) = A_l Y_k(n) / pi`` (:func:`irradiance_basis`); a white surface under a uniform unit
light (``gamma_0 = 1 / Y_0``) has colour 1.  Vertex colours are interpolated with ``mu``
(Gouraud shading, as OpenDR's vertex-coloured renders); uncovered pixels have the background
colour.  Normals are the normalised area-weighted sums of the adjacent faces' normals.

Derivatives (:meth:`Renderer.jacobians`).  The image ``I`` is flattened row-major,
``I.reshape(-1)``, so pixel ``(i, j)``, channel ``ch`` is entry ``3 (i W + j) + ch``; vertex
positions as everywhere, entry ``3 v + axis``.  For a fixed visibility the image is
``I = W s(x) + background``, with ``W`` the interpolation matrix (rows: pixel channels; three
entries ``mu_i`` each) and

    dI/dx = A + W dS/dx,    A[(p, ch), (a_j, e)] = sum_i s_{a_i, ch} dmu_i / dx_{a_j, e},
    dmu'_i / dX_j = -mu'_j (M^-1)_i,    dmu_i = (dmu'_i - mu_i sum_k dmu'_k) / sigma,

which is exact (the normals' part ``dS/dx`` goes through the face normals' cross products).  The
light and the albedo enter linearly, so ``dI/dgamma`` and ``dI/dc`` are exact always.

Boundaries.  Where visibility changes (a silhouette against the background, or one surface in
front of another) the image is discontinuous in ``x``; as OpenDR does (Loper and Black 2014,
Sec. 3.2) we use the image-space approximation there: moving the front triangle by ``delta``
pixels shifts the image near its edge by ``delta``, so ``dI/du_a ~ -mu_a grad I`` for each corner
``a`` of the front triangle (``mu`` its barycentric weights at that pixel, extrapolated to pixels
just outside it), with ``grad I`` the central-difference image gradient; chained through the
projection ``du/dx``.  Two 4-neighbour pixels lie across a boundary when one is background and the
other is not, or when their triangles share no vertex; both pixels of such a pair get the
approximation (with the nearer triangle), in place of the fixed-visibility rows.  The
derivative functions take ``edges``: ``True`` (this, as OpenDR), ``"background"`` (the
approximation only on the uncovered side of silhouettes, exact rows on every covered pixel) or
``False`` (exact rows on covered pixels, nothing elsewhere; what the shape-from-shading fit uses
by default, see :func:`reference.fitting.fit_shading`).

The Gaussian pyramid of the image fit (Eq. 16) is in :mod:`reference.pyramid`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from .errors import InputError, as_array
from .geometry import CSRPattern, skew, summed_face_normals, vertex_normals

__all__ = ["SH_CONSTANTS", "LAMBERT_BANDS", "sh_basis", "sh_basis_derivative",
           "irradiance_basis", "irradiance_basis_derivative", "irradiance", "project_light",
           "default_light", "Camera", "summed_face_normals", "rasterise", "Raster", "Renderer",
           "Rendering", "ImageJacobian"]

# ---------------------------------------------------------------------------------------------
# spherical harmonics

# The constants 0.282095, 0.488603, 1.092548, 0.315392, 0.546274 of Ramamoorthi-Hanrahan (2001,
# Eq. 3) in full precision, so that the basis is orthonormal to round-off.
SH_CONSTANTS = np.array([
    0.5 / math.sqrt(math.pi),
    math.sqrt(3 / (4 * math.pi)), math.sqrt(3 / (4 * math.pi)), math.sqrt(3 / (4 * math.pi)),
    0.5 * math.sqrt(15 / math.pi), 0.5 * math.sqrt(15 / math.pi),
    0.25 * math.sqrt(5 / math.pi), 0.5 * math.sqrt(15 / math.pi), 0.25 * math.sqrt(15 / math.pi)])

LAMBERT_BANDS = np.array([math.pi] + [2 * math.pi / 3] * 3 + [math.pi / 4] * 5)
"""A_l of each coefficient: the clamped cosine's SH convolution weights (Eq. 8-9 of R-H 2001)."""


def _normals_array(n, name="n"):
    n = np.asarray(n, dtype=float)
    if n.ndim != 2 or n.shape[1] != 3:
        raise InputError(f"{name} must have shape (N, 3), got {n.shape}")
    return n


def sh_basis(n) -> np.ndarray:
    """The 9 real SH functions ``Y_k(n)`` at unit directions ``n (N, 3)``; returns ``(N, 9)``."""
    n = _normals_array(n)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    one = np.ones_like(x)
    poly = np.stack([one, y, z, x, x * y, y * z, 3 * z * z - 1, x * z, x * x - y * y], axis=1)
    return poly * SH_CONSTANTS  # (N, 9)


def sh_basis_derivative(n) -> np.ndarray:
    """``dY_k / dn_d`` of :func:`sh_basis` (as polynomials in n), shape ``(N, 9, 3)``."""
    n = _normals_array(n)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    zero = np.zeros_like(x)
    one = np.ones_like(x)
    d = np.stack([
        np.stack([zero, zero, zero], 1),
        np.stack([zero, one, zero], 1),
        np.stack([zero, zero, one], 1),
        np.stack([one, zero, zero], 1),
        np.stack([y, x, zero], 1),
        np.stack([zero, z, y], 1),
        np.stack([zero, zero, 6 * z], 1),
        np.stack([z, zero, x], 1),
        np.stack([2 * x, -2 * y, zero], 1)], axis=1)  # (N, 9, 3)
    return d * SH_CONSTANTS[None, :, None]


def irradiance_basis(n) -> np.ndarray:
    """``H_k(n) = A_l Y_k(n) / pi``: reflected colour of a white Lambertian surface per unit
    ``gamma_k``; shape ``(N, 9)``."""
    return sh_basis(n) * (LAMBERT_BANDS / math.pi)


def irradiance_basis_derivative(n) -> np.ndarray:
    """``dH_k / dn_d``, shape ``(N, 9, 3)``."""
    return sh_basis_derivative(n) * (LAMBERT_BANDS / math.pi)[None, :, None]


def irradiance(n, gamma) -> np.ndarray:
    """Irradiance ``E(n) = pi H(n) gamma`` of the SH light ``gamma (9, C)``; returns ``(N, C)``."""
    return math.pi * irradiance_basis(n) @ _light(gamma)


def _light(gamma) -> np.ndarray:
    gamma = as_array("light gamma", gamma)
    if gamma.ndim == 1:
        gamma = gamma[:, None]
    if gamma.ndim != 2 or gamma.shape[0] != 9:
        raise InputError(f"the SH light gamma must have 9 rows (one per coefficient), got {gamma.shape}")
    return gamma


def sphere_quadrature(n_theta: int = 200, n_phi: int = 400):
    """Directions ``(Q, 3)`` and weights ``(Q,)`` integrating over the unit sphere (Gauss-Legendre
    in ``cos theta`` times the trapezoid rule in ``phi``)."""
    cos_t, w_t = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    sin_t = np.sqrt(1 - cos_t ** 2)
    omega = np.stack([np.outer(sin_t, np.cos(phi)), np.outer(sin_t, np.sin(phi)),
                      np.outer(cos_t, np.ones_like(phi))], axis=-1).reshape(-1, 3)
    weights = np.outer(w_t, np.full(n_phi, 2 * np.pi / n_phi)).reshape(-1)
    return omega, weights


def project_light(radiance, n_theta: int = 200, n_phi: int = 400) -> np.ndarray:
    """SH coefficients ``gamma (9, C)`` of a distant light given as a function.

    ``radiance(omega (Q, 3)) -> (Q,)`` or ``(Q, C)``; ``gamma_k = int L Y_k d omega`` by
    quadrature (:func:`sphere_quadrature`).
    """
    omega, weights = sphere_quadrature(n_theta, n_phi)
    L = np.asarray(radiance(omega), dtype=float)
    if L.ndim == 1:
        L = L[:, None]
    return sh_basis(omega).T @ (weights[:, None] * L)  # (9, C)


def default_light() -> np.ndarray:
    """A soft key light from the upper front-left plus ambient, slightly warm; ``(9, 3)``.

    Built from the clamped-cosine lobe of a light direction: ``L(omega) = ambient + k
    max(omega . l, 0)`` projected to 9 coefficients (its truncation, as the renderer sees it).
    """
    direction = np.array([-0.35, 0.45, 0.82])
    direction /= np.linalg.norm(direction)
    tint = np.array([1.0, 0.96, 0.9])

    def radiance(omega):
        lobe = 0.25 + 1.1 * np.maximum(omega @ direction, 0.0)
        return lobe[:, None] * tint

    return project_light(radiance, 60, 120)


# ---------------------------------------------------------------------------------------------
# camera


@dataclass
class Camera:
    """Pinhole camera: intrinsics ``f_x, f_y, c_x, c_y`` (pixels), extrinsics ``R (3, 3)``,
    ``t (3,)`` with ``X_c = R x + t``, and the image size ``width x height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    near: float = 1e-3

    def __post_init__(self):
        self.R = np.asarray(self.R, dtype=float).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=float).reshape(3)
        if not np.all(np.isfinite(self.R)) or not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-9) \
                or np.linalg.det(self.R) < 0:
            raise InputError("the camera rotation R must be a proper rotation (R R^T = I, det R = 1)")
        values = np.array([self.fx, self.fy, self.cx, self.cy, self.near], dtype=float)
        if not np.all(np.isfinite(values)) or not (np.all(np.isfinite(self.R)) and np.all(np.isfinite(self.t))):
            raise InputError(f"bad camera: focal ({self.fx}, {self.fy}), centre ({self.cx}, {self.cy}), near "
                             f"{self.near}, R and t must be finite")
        if self.width < 1 or self.height < 1 or self.fx <= 0 or self.fy <= 0 or self.near <= 0:
            raise InputError(f"bad camera: {self.width}x{self.height} pixels, focal ({self.fx}, {self.fy})")
        self.width, self.height = int(self.width), int(self.height)

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 intrinsic matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in world coordinates, ``-R^T t``."""
        return -self.R.T @ self.t

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 1.0, 0.0), fov_y: float = 20.0,
                width: int = 720, height: int = 540) -> "Camera":
        """Camera at ``eye`` looking at ``target`` with world ``up`` at the top of the image and a
        vertical field of view ``fov_y`` (degrees); square pixels, principal point at the centre."""
        eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
        forward = target - eye
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:
            raise InputError("the camera's up vector is parallel to its viewing direction")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])  # rows: the camera axes in world coordinates
        f = 0.5 * height / math.tan(math.radians(fov_y) / 2)
        return cls(f, f, width / 2, height / 2, R, -R @ eye, width, height)

    @classmethod
    def facing(cls, vertices, width: int = 720, height: int = 540, distance: float = 60.0,
               fill: float = 0.9, view=(0.0, 0.0, 1.0)) -> "Camera":
        """A camera looking at a face from ``distance`` along ``view`` (the face looks along +z,
        up +y), zoomed so the face's height fills ``fill`` of the image."""
        vertices = np.asarray(vertices, dtype=float)
        lo, hi = vertices.min(0), vertices.max(0)
        centre = 0.5 * (lo + hi)
        view = np.asarray(view, dtype=float)
        view /= np.linalg.norm(view)
        extent = max(hi[1] - lo[1], (hi[0] - lo[0]) * height / width)
        fov = 2 * math.degrees(math.atan(0.5 * extent / fill / (distance - 0.5 * (hi[2] - lo[2]))))
        return cls.look_at(centre + distance * view, centre, (0.0, 1.0, 0.0), fov, width, height)

    def to_camera(self, x) -> np.ndarray:
        """Camera coordinates ``X_c = R x + t``, ``(N, 3)``."""
        return np.asarray(x, dtype=float) @ self.R.T + self.t

    def project(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates ``(N, 2)`` as ``(u, v)`` and depths ``Z_c (N,)``."""
        Xc = self.to_camera(x)
        Z = Xc[:, 2]
        uv = np.stack([self.fx * Xc[:, 0] / Z + self.cx, self.fy * Xc[:, 1] / Z + self.cy], 1)
        return uv, Z

    def projection_jacobian(self, x) -> np.ndarray:
        """``d(u, v)/dx`` per point, ``(N, 2, 3)``."""
        Xc = self.to_camera(x)
        X, Y, Z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        d = np.zeros((len(Xc), 2, 3))
        d[:, 0, 0] = self.fx / Z
        d[:, 0, 2] = -self.fx * X / Z ** 2
        d[:, 1, 1] = self.fy / Z
        d[:, 1, 2] = -self.fy * Y / Z ** 2
        return d @ self.R  # (N, 2, 3)

    def rays(self, rows, cols) -> np.ndarray:
        """Camera-space rays ``r`` (z = 1) through the centres of pixels ``(rows, cols)``, ``(P, 3)``."""
        rows = np.asarray(rows)
        return np.stack([(cols + 0.5 - self.cx) / self.fx, (rows + 0.5 - self.cy) / self.fy,
                         np.ones(rows.shape)], axis=-1)


# ---------------------------------------------------------------------------------------------
# normals


def face_normals(x, triangles) -> tuple[np.ndarray, np.ndarray]:
    """Twice-area normals ``c_f = (x_1 - x_0) x (x_2 - x_0)`` ``(F, 3)`` and their derivatives
    ``dc_f/dx_corner`` ``(F, 3 corners, 3, 3)``: ``[x_2 - x_1]_x``, ``-[e_2]_x``, ``[e_1]_x``."""
    x0, x1, x2 = (x[triangles[:, i]] for i in range(3))
    e1, e2 = x1 - x0, x2 - x0
    c = np.cross(e1, e2)
    dc = np.stack([skew(x2 - x1), -skew(e2), skew(e1)], axis=1)
    return c, dc


# ---------------------------------------------------------------------------------------------
# rasterisation


@dataclass
class Raster:
    """Per-pixel visibility: ``triangle (H, W)`` (-1 = background), perspective-correct
    barycentrics ``bary (H, W, 3)`` (0 on background), ``depth (H, W)`` (camera Z; inf on background)."""

    triangle: np.ndarray
    bary: np.ndarray
    depth: np.ndarray
    Minv: np.ndarray = field(default=None, repr=False)  # (F, 3, 3) per triangle, zero if unusable

    @property
    def covered(self) -> np.ndarray:
        return self.triangle >= 0


def _camera_inverses(camera, x, triangles):
    """Per triangle ``M^-1`` (camera-space corners as columns) and a mask of usable triangles."""
    Xc = camera.to_camera(x)
    M = np.transpose(Xc[triangles], (0, 2, 1))  # (F, 3 axes, 3 corners)
    det = np.linalg.det(M)
    scale = np.linalg.norm(M, axis=(1, 2)) ** 3
    ok = (np.abs(det) > 1e-12 * scale) & np.all(Xc[triangles][:, :, 2] > camera.near, axis=1)
    Minv = np.zeros_like(M)
    Minv[ok] = np.linalg.inv(M[ok])
    return Minv, ok


def rasterise(camera: Camera, x, triangles, max_fragments: int = 2_000_000) -> Raster:
    """Z-buffer render of the triangle ids, barycentrics and depths (module docstring).

    Parameters
    ----------
    camera : Camera
    x : (V, 3) vertex positions
    triangles : (F, 3) int
    max_fragments : int
        Candidate (triangle, pixel) pairs handled per block, which bounds the memory.
    """
    x = np.asarray(x, dtype=float)
    triangles = np.asarray(triangles, dtype=np.int64)
    if x.ndim != 2 or x.shape[1] != 3 or not np.all(np.isfinite(x)):
        raise InputError(f"vertex positions must be a finite (V, 3) array, got shape {x.shape}")
    H, W = camera.height, camera.width
    Minv, ok = _camera_inverses(camera, x, triangles)
    uv, _ = camera.project(x)
    corners = uv[triangles]  # (F, 3, 2)
    lo = np.floor(corners.min(1) - 0.5) + 1  # first pixel centre at or right of the bbox
    hi = np.floor(corners.max(1) - 0.5)
    col0 = np.clip(lo[:, 0], 0, W).astype(np.int64)
    col1 = np.clip(hi[:, 0], -1, W - 1).astype(np.int64)
    row0 = np.clip(lo[:, 1], 0, H).astype(np.int64)
    row1 = np.clip(hi[:, 1], -1, H - 1).astype(np.int64)
    width_box = np.maximum(col1 - col0 + 1, 0)
    counts = width_box * np.maximum(row1 - row0 + 1, 0) * ok
    live = np.flatnonzero(counts)

    depth = np.full(H * W, np.inf)
    owner = np.full(H * W, -1, dtype=np.int64)
    # blocks of triangles with at most max_fragments candidate pixels each
    ends = np.cumsum(counts[live])
    cuts = np.searchsorted(ends, np.arange(max_fragments, ends[-1] if len(ends) else 0,
                                           max_fragments), side="right")
    for block in np.split(live, cuts):
        if len(block) == 0:
            continue
        n = counts[block]
        f = np.repeat(block, n)  # (Q,) triangle of each candidate
        local = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        rows = row0[f] + local // width_box[f]
        cols = col0[f] + local % width_box[f]
        r = camera.rays(rows, cols)  # (Q, 3)
        mu_ = np.einsum("qij,qj->qi", Minv[f], r)  # (Q, 3)
        inside = np.all(mu_ >= 0, axis=1) & (mu_.sum(1) > 0)
        pix = (rows * W + cols)[inside]
        z = 1.0 / mu_[inside].sum(1)
        f = f[inside]
        order = np.lexsort((f, z, pix))  # nearest first, ties to the lower triangle id
        pix, z, f = pix[order], z[order], f[order]
        first = np.r_[True, pix[1:] != pix[:-1]]
        pix, z, f = pix[first], z[first], f[first]
        nearer = z < depth[pix]
        depth[pix[nearer]] = z[nearer]
        owner[pix[nearer]] = f[nearer]

    bary = np.zeros((H * W, 3))
    hit = np.flatnonzero(owner >= 0)
    rows, cols = np.divmod(hit, W)
    mu_ = np.einsum("qij,qj->qi", Minv[owner[hit]], camera.rays(rows, cols))
    bary[hit] = mu_ / mu_.sum(1, keepdims=True)
    return Raster(owner.reshape(H, W), bary.reshape(H, W, 3), depth.reshape(H, W), Minv)


# ---------------------------------------------------------------------------------------------
# shading, the image and its derivatives


@dataclass
class Rendering:
    """One render: the image ``(H, W, 3)``, its :class:`Raster`, and what the derivatives need."""

    image: np.ndarray
    raster: Raster
    x: np.ndarray
    albedo: np.ndarray
    gamma: np.ndarray
    normals: np.ndarray
    shading: np.ndarray  # H(n) gamma per vertex, (V, 3)
    colours: np.ndarray  # s = albedo * shading, (V, 3)
    boundary: np.ndarray = field(default=None)  # (H, W) bool
    front: np.ndarray = field(default=None)  # (H, W) triangle whose motion the boundary pixel follows

    @property
    def covered(self) -> np.ndarray:
        return self.raster.covered


@dataclass
class ImageJacobian:
    """``dI/dw`` on the pixel channels where it can be non-zero: ``rows (R,)`` index the flattened
    image, ``values (R, n)``; :meth:`toarray` gives the full ``(3 H W, n)`` matrix."""

    rows: np.ndarray
    values: np.ndarray
    size: int

    def toarray(self) -> np.ndarray:
        full = np.zeros((self.size, self.values.shape[1]))
        full[self.rows] = self.values
        return full


class Renderer:
    """Lambertian SH renderer of one mesh topology through one camera.

    Parameters
    ----------
    camera : Camera
    triangles : (F, 3) int
    n_vertices : int
    background : (3,) colour of uncovered pixels
    """

    def __init__(self, camera: Camera, triangles, n_vertices: int, background=(0.0, 0.0, 0.0)):
        self.camera = camera
        self.triangles = np.asarray(triangles, dtype=np.int64)
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise InputError(f"triangles must have shape (F, 3), got {self.triangles.shape}")
        if self.triangles.min() < 0 or self.triangles.max() >= n_vertices:
            raise InputError(f"triangle indices must lie in [0, {n_vertices})")
        self.n_vertices = int(n_vertices)
        self.background = np.asarray(background, dtype=float).reshape(3)
        # pattern of dS/dx: rows (v, ch) for each corner v of a face, columns (u, e) for each corner u
        tri = self.triangles
        F = len(tri)
        v = np.broadcast_to(tri[:, :, None, None, None], (F, 3, 3, 3, 3))  # (F, corner v, u, ch, e)
        u = np.broadcast_to(tri[:, None, :, None, None], (F, 3, 3, 3, 3))
        ch = np.broadcast_to(np.arange(3)[None, None, None, :, None], (F, 3, 3, 3, 3))
        e = np.broadcast_to(np.arange(3)[None, None, None, None, :], (F, 3, 3, 3, 3))
        N3 = 3 * self.n_vertices
        self._normal_pattern = CSRPattern((3 * v + ch).reshape(-1), (3 * u + e).reshape(-1), (N3, N3))

    @property
    def shape(self) -> tuple[int, int]:
        return self.camera.height, self.camera.width

    @property
    def size(self) -> int:
        """Length of the flattened image, ``3 H W``."""
        return 3 * self.camera.height * self.camera.width

    def _check(self, x, albedo, gamma):
        x = as_array("vertex positions x", x, (self.n_vertices, 3))
        albedo = as_array("albedo", albedo)
        try:
            albedo = np.broadcast_to(albedo, (self.n_vertices, 3))
        except ValueError:
            raise InputError(f"albedo: expected shape ({self.n_vertices}, 3) (or one that broadcasts to it), "
                             f"got {albedo.shape}") from None
        gamma = _light(gamma)
        if gamma.shape[1] == 1:
            gamma = np.repeat(gamma, 3, axis=1)
        if gamma.shape != (9, 3):
            raise InputError(f"the SH light gamma must have shape (9, 3), got {gamma.shape}")
        return x, albedo, gamma

    def render(self, x, albedo, gamma) -> Rendering:
        """Render vertex positions ``x (V, 3)`` with albedo ``(V, 3)`` under the light ``gamma (9, 3)``."""
        x, albedo, gamma = self._check(x, albedo, gamma)
        raster = rasterise(self.camera, x, self.triangles)
        n = vertex_normals(x, self.triangles)
        shading = irradiance_basis(n) @ gamma  # (V, 3)
        s = albedo * shading
        H, W = self.shape
        image = np.broadcast_to(self.background, (H, W, 3)).copy()
        cov = raster.covered
        corners = self.triangles[raster.triangle[cov]]  # (P, 3)
        image[cov] = np.einsum("pi,pic->pc", raster.bary[cov], s[corners])
        out = Rendering(image, raster, x, albedo, gamma, n, shading, s)
        out.boundary, out.front = self._boundaries(raster)
        return out

    def _boundaries(self, raster):
        """Pixels beside a visibility discontinuity and the front triangle each one follows."""
        tri, depth = raster.triangle, raster.depth
        H, W = tri.shape
        boundary = np.zeros((H, W), dtype=bool)
        front = np.full((H, W), -1, dtype=np.int64)
        for axis in (0, 1):
            a = [slice(None)] * 2
            b = [slice(None)] * 2
            a[axis], b[axis] = slice(0, -1), slice(1, None)
            ta, tb = tri[tuple(a)], tri[tuple(b)]
            # a pair is continuous when both are covered by triangles sharing a vertex
            both = (ta >= 0) & (tb >= 0)
            share = np.zeros(ta.shape, dtype=bool)
            va, vb = self.triangles[np.maximum(ta, 0)], self.triangles[np.maximum(tb, 0)]
            for i in range(3):
                share |= np.any(va[..., i:i + 1] == vb, axis=-1)
            jump = (ta != tb) & ~(both & share) & ((ta >= 0) | (tb >= 0))
            nearer = np.where(depth[tuple(a)] <= depth[tuple(b)], ta, tb)  # inf depth = background
            for side in (a, b):
                view_b, view_f = boundary[tuple(side)], front[tuple(side)]
                new = jump & (view_f < 0)
                view_f[new] = nearer[new]
                view_b |= jump
        return boundary, front

    # -- derivatives ------------------------------------------------------------------------

    def _barycentrics(self, r: Rendering, rows, cols, f):
        """Barycentrics ``mu`` of triangles ``f`` at pixels ``(rows, cols)`` (also outside the
        triangle, where some are negative) and the triangles' ``M^-1``."""
        Minv = r.raster.Minv[f]  # (P, 3, 3)
        mu_ = (Minv @ self.camera.rays(rows, cols)[:, :, None])[:, :, 0]  # (P, 3)
        return mu_ / mu_.sum(1, keepdims=True), Minv

    def _barycentric_term(self, r: Rendering, rows, cols, f):
        """``A`` at interior pixels: ``(P, ch, corner j, axis e)``, the image's change through
        the barycentrics at fixed vertex colours ``s``.

        With ``dmu'_i/dX_j = -mu'_j (M^-1)_i`` and ``dmu_i = (dmu'_i - mu_i sum_k dmu'_k)/sigma``,
        ``dmu_i/dX_j = -mu_j ((M^-1)_i - mu_i m)``, ``m = sum_k (M^-1)_k``, so
        ``A[ch, j] = -mu_j (sum_i s_{i,ch} (M^-1)_i - I_ch m) R`` (``I`` the pixel's colour)."""
        mu, Minv = self._barycentrics(r, rows, cols, f)
        MinvR = Minv @ self.camera.R  # d/dx = (d/dX_c) R, (P, 3, 3)
        s = r.colours[self.triangles[f]]  # (P, corner i, ch)
        colour = (mu[:, None, :] @ s)[:, 0]  # (P, ch)
        G = np.transpose(s, (0, 2, 1)) @ MinvR - colour[:, :, None] * MinvR.sum(1)[:, None, :]  # (P, ch, e)
        return -mu[:, None, :, None] * G[:, :, None, :]

    def _edge_term(self, r: Rendering, rows, cols, f):
        """The OpenDR-style approximation at boundary pixels, ``dI/du_a = -mu_a grad I`` chained
        through ``du_a/dx_a``: ``(P, ch, corner a, axis e)``."""
        mu, _ = self._barycentrics(r, rows, cols, f)  # extrapolated outside the triangle
        grad_v, grad_u = np.gradient(r.image, axis=(0, 1))  # central differences, (H, W, 3) each
        grad = np.stack([grad_u[rows, cols], grad_v[rows, cols]], axis=-1)  # (P, ch, 2)
        duv_dx = self.camera.projection_jacobian(r.x)[self.triangles[f]]  # (P, corner, 2, 3)
        return -np.einsum("pa,pck,pake->pcae", mu, grad, duv_dx)

    def _normal_term(self, r: Rendering) -> sp.csr_matrix:
        """``dS/dx`` ``(3V, 3V)``: the vertex colours' change through the normals."""
        _, dc = face_normals(r.x, self.triangles)
        n_raw = summed_face_normals(r.x, self.triangles)
        length = np.linalg.norm(n_raw, axis=1)
        n = n_raw / length[:, None]
        dn = (np.eye(3) - n[:, :, None] * n[:, None, :]) / length[:, None, None]  # dn/dn_raw
        dH = irradiance_basis_derivative(n)  # (V, 9, 3)
        ds_dn = r.albedo[:, :, None] * np.einsum("vkd,kc->vcd", dH, r.gamma)  # (V, ch, 3)
        ds_draw = ds_dn @ dn  # (V, ch, 3)
        vals = np.einsum("fvcd,fude->fvuce", ds_draw[self.triangles], dc)  # (F, v, u, ch, e)
        return self._normal_pattern.matrix(vals)

    @staticmethod
    def _edge_mask(r: Rendering, edges) -> np.ndarray:
        """The pixels that get the boundary approximation: all boundary pixels (``True``), only
        those on the background side of a silhouette (``"background"``), or none (``False``)."""
        if edges is True:
            return r.boundary
        if edges == "background":
            return r.boundary & ~r.covered
        if edges is False:
            return np.zeros_like(r.boundary)
        raise InputError(f"edges must be True, 'background' or False, got {edges!r}")

    def _pixel_rows(self, r: Rendering, pixels, edges=True) -> sp.csr_matrix:
        """``[D | W_int]`` on the pixel channels of ``pixels`` (sorted flat pixel indices), rows
        ``3 k + ch`` for the k-th pixel, ``6V`` columns: ``dI/dx = D + W_int dS/dx``, with ``D`` the
        barycentric term inside and the edge term on boundaries (9 entries a row) and ``W_int``
        the interpolation weights on interior pixels (3 entries a row; zero on boundaries).
        Kept apart so a product with ``dx/dw`` never forms the denser ``W_int dS/dx``."""
        P, V = len(pixels), self.n_vertices
        rows, cols = np.divmod(pixels, self.camera.width)
        edge = self._edge_mask(r, edges)[rows, cols]
        inner = ~edge
        f = np.where(edge, r.front[rows, cols], r.raster.triangle[rows, cols])
        D = np.empty((P, 3, 3, 3))  # (P, ch, corner, axis)
        D[inner] = self._barycentric_term(r, rows[inner], cols[inner], f[inner])
        D[edge] = self._edge_term(r, rows[edge], cols[edge], f[edge])
        corners = self.triangles[f]  # (P, 3)
        D_cols = np.broadcast_to(3 * corners[:, None, :, None] + np.arange(3), (P, 3, 3, 3))
        W_vals = np.broadcast_to(np.where(edge[:, None], 0.0, r.raster.bary[rows, cols])[:, None, :], (P, 3, 3))
        W_cols = 3 * V + 3 * corners[:, None, :] + np.arange(3)[None, :, None]  # (P, ch, corner)
        vals = np.concatenate([D.reshape(P, 3, 9), W_vals], axis=2)  # (P, ch, 12)
        idx = np.concatenate([D_cols.reshape(P, 3, 9), W_cols], axis=2)
        indptr = np.arange(0, 12 * 3 * P + 1, 12)
        return sp.csr_matrix((vals.reshape(-1), idx.reshape(-1), indptr), shape=(3 * P, 6 * V))

    def _active_pixels(self, r: Rendering, edges=True) -> np.ndarray:
        """Flat indices of the pixels whose derivatives can be non-zero (covered, or boundary)."""
        return np.flatnonzero((r.covered | self._edge_mask(r, edges)).reshape(-1))

    def jacobians(self, r: Rendering, wrt=("x", "albedo", "gamma"), edges=True) -> dict:
        """Sparse ``dI/dx (3HW, 3V)``, ``dI/dalbedo (3HW, 3V)`` and ``dI/dgamma (3HW, 27)``
        (``gamma`` flattened row-major, entry ``3 k + ch``); see the module docstring.
        ``edges=False`` drops the boundary approximation: every covered pixel then gets its
        fixed-visibility derivative and uncovered ones none; ``edges="background"`` keeps it
        only on the uncovered side of silhouettes (covered pixels keep their exact rows)."""
        out = {}
        V = self.n_vertices
        if "x" in wrt:
            pixels = self._active_pixels(r, edges)
            C = self._pixel_rows(r, pixels, edges)
            compact = C[:, :3 * V] + C[:, 3 * V:] @ self._normal_term(r)
            out["x"] = _place_rows(compact.tocsr(), pixels, self.size)
        if "albedo" in wrt or "gamma" in wrt:
            Wm = self.interpolation(r)
            if "albedo" in wrt:
                out["albedo"] = (Wm @ sp.diags(r.shading.reshape(-1))).tocsr()
            if "gamma" in wrt:
                out["gamma"] = (Wm @ colours_light_jacobian(r.albedo, r.normals)).tocsr()
        return out

    def interpolation(self, r: Rendering) -> sp.csr_matrix:
        """``W (3HW, 3V)``: the image on covered pixels is ``W s`` for vertex colours ``s`` (rows
        ``3 p + ch``, three entries ``mu_i`` each at columns ``3 v_i + ch``); zero elsewhere."""
        pixels = np.flatnonzero(r.covered.reshape(-1))
        rows, cols = np.divmod(pixels, self.camera.width)
        corners = self.triangles[r.raster.triangle[rows, cols]]
        mu = r.raster.bary[rows, cols]
        P = len(pixels)
        W_cols = 3 * corners[:, None, :] + np.arange(3)[None, :, None]  # (P, ch, corner)
        W_vals = np.broadcast_to(mu[:, None, :], (P, 3, 3))
        Wm = sp.csr_matrix((W_vals.reshape(-1), W_cols.reshape(-1), np.arange(0, 9 * P + 1, 3)),
                           shape=(3 * P, 3 * self.n_vertices))
        return _place_rows(Wm, pixels, self.size)

    def apply_jacobian(self, r: Rendering, dx_dw, edges=True) -> ImageJacobian:
        """``dI/dw = (dI/dx) (dx/dw)`` for ``dx_dw (3V, n)``, kept on the rows that can be non-zero:
        ``[D | W_int] [dx/dw ; dS/dx dx/dw]``, one sparse product (``edges`` as in :meth:`jacobians`)."""
        dx_dw = np.asarray(dx_dw, dtype=float)
        if dx_dw.ndim != 2 or dx_dw.shape[0] != 3 * self.n_vertices:
            raise InputError(f"dx/dw must have shape ({3 * self.n_vertices}, n), got {dx_dw.shape}")
        pixels = self._active_pixels(r, edges)
        C = self._pixel_rows(r, pixels, edges)
        values = C @ np.vstack([dx_dw, self._normal_term(r) @ dx_dw])  # (3P, n)
        rows = (3 * pixels[:, None] + np.arange(3)).reshape(-1)
        return ImageJacobian(rows, values, self.size)


def colours_light_jacobian(albedo, normals) -> sp.csr_matrix:
    """``ds/dgamma (3V, 27)`` of the vertex colours ``s_{v,ch} = albedo_{v,ch} H(n_v) gamma_ch``:
    rows ``3 v + ch``, columns ``3 k + ch`` (``gamma`` flattened row-major)."""
    Hn = irradiance_basis(normals)  # (V, 9)
    V = len(Hn)
    rows = np.broadcast_to(3 * np.arange(V)[:, None, None] + np.arange(3)[None, :, None], (V, 3, 9))
    cols = np.broadcast_to(3 * np.arange(9)[None, None, :] + np.arange(3)[None, :, None], (V, 3, 9))
    vals = np.asarray(albedo, dtype=float)[:, :, None] * Hn[:, None, :]
    return sp.csr_matrix((vals.reshape(-1), (rows.reshape(-1), cols.reshape(-1))), shape=(3 * V, 27))


def _place_rows(compact: sp.csr_matrix, pixels, n_rows: int) -> sp.csr_matrix:
    """The CSR matrix whose rows ``3 p + ch`` are ``compact``'s rows ``3 k + ch`` for
    ``p = pixels[k]`` (pixels sorted), all other rows empty."""
    rows = (3 * np.asarray(pixels)[:, None] + np.arange(3)).reshape(-1)
    counts = np.zeros(n_rows, dtype=np.int64)
    counts[rows] = np.diff(compact.indptr)
    indptr = np.r_[0, np.cumsum(counts)]
    return sp.csr_matrix((compact.data, compact.indices, indptr), shape=(n_rows, compact.shape[1]))
