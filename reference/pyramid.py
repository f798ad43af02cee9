"""The Gaussian pyramid of the image fit (Eq. 16), as linear operators on images and Jacobians.

Pyramid (:class:`GaussianPyramid`).  Level 0 is the image; level ``l + 1`` is level ``l``
smoothed by a Gaussian of ``sigma = 2/3`` (truncated at 4 sigma, 'reflect' border) and resampled
to half size by linear interpolation at the pixel centres, as scikit-image's
``pyramid_gaussian(downscale=2)`` does.  Each step is separable, so each level is
``P_y I P_x^T`` per channel with two sparse matrices, applied as easily to the columns of a
Jacobian.

Shapes: images ``(H, W, 3)``; a Jacobian of images ``(3 H W, n)`` with rows ``3 (row W + col) + channel``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from .errors import InputError

__all__ = ["gaussian_matrix", "resample_matrix", "GaussianPyramid"]


def _reflect(i, n):
    """Index ``i`` folded into ``[0, n)`` by half-sample symmetry (scipy.ndimage 'reflect')."""
    period = 2 * n
    i = np.mod(i, period)
    return np.where(i < n, i, period - 1 - i)


def gaussian_matrix(n: int, sigma: float = 2 / 3, truncate: float = 4.0) -> sp.csr_matrix:
    """The 1D Gaussian smoothing of ``n`` samples as a sparse ``(n, n)`` matrix ('reflect' border,
    kernel radius ``int(truncate sigma + 0.5)``, weights normalised to sum 1)."""
    radius = int(truncate * sigma + 0.5)
    offsets = np.arange(-radius, radius + 1)
    weights = np.exp(-0.5 * (offsets / sigma) ** 2)
    weights /= weights.sum()
    rows = np.repeat(np.arange(n), len(offsets))
    cols = _reflect(rows + np.tile(offsets, n), n)
    return sp.csr_matrix((np.tile(weights, n), (rows, cols)), shape=(n, n))


def resample_matrix(n: int, m: int) -> sp.csr_matrix:
    """Linear interpolation of ``n`` samples at ``m`` pixel centres, ``x_in = (x_out + 1/2) n/m - 1/2``
    (the grid mode of ``scipy.ndimage.zoom``), as a sparse ``(m, n)`` matrix ('mirror' border)."""
    x = (np.arange(m) + 0.5) * (n / m) - 0.5
    lo = np.floor(x).astype(np.int64)
    frac = x - lo

    def mirror(i):
        if n == 1:
            return np.zeros_like(i)
        period = 2 * (n - 1)
        i = np.mod(i, period)
        return np.where(i < n, i, period - i)

    rows = np.repeat(np.arange(m), 2)
    cols = np.stack([mirror(lo), mirror(lo + 1)], 1).reshape(-1)
    vals = np.stack([1 - frac, frac], 1).reshape(-1)
    return sp.csr_matrix((vals, (rows, cols)), shape=(m, n))


class GaussianPyramid:
    """The ``levels``-level Gaussian pyramid of ``H x W`` images as linear operators.

    ``apply(I)`` returns the list of levels of an image ``(H, W)`` or ``(H, W, C)``;
    ``apply_columns(J)`` the same for the columns of a Jacobian ``(3HW, n)`` (or an
    :class:`ImageJacobian`) as arrays ``(h_l w_l 3, n)``; ``stack`` flattens a list of levels into
    one residual vector, and ``transpose_stack`` is its adjoint (for gradients ``J^T r``).
    """

    def __init__(self, height: int, width: int, levels: int = 3, sigma: float = 2 / 3):
        self.shape = (int(height), int(width))
        self.levels = int(levels)
        self.ops = []  # per level l >= 1: (P_y (h_l, H), P_x (w_l, W)) composed from level 0
        Py, Px = sp.identity(height, format="csr"), sp.identity(width, format="csr")
        h, w = height, width
        self.sizes = [(h, w)]
        for _ in range(1, self.levels):
            h2, w2 = math.ceil(h / 2), math.ceil(w / 2)
            Py = (resample_matrix(h, h2) @ gaussian_matrix(h, sigma) @ Py).tocsr()
            Px = (resample_matrix(w, w2) @ gaussian_matrix(w, sigma) @ Px).tocsr()
            self.ops.append((Py, Px))
            h, w = h2, w2
            self.sizes.append((h, w))

    def apply(self, image) -> list[np.ndarray]:
        image = np.asarray(image, dtype=float)
        if image.shape[:2] != self.shape:
            raise InputError(f"image must be {self.shape[0]} x {self.shape[1]}, got {image.shape[:2]}")
        flat = image.reshape(self.shape[0], self.shape[1], -1)  # (H, W, C)
        out = [image]
        for Py, Px in self.ops:
            level = _separable(Py, Px, flat)
            out.append(level.reshape(level.shape[:2] + image.shape[2:]))
        return out

    def apply_columns(self, J) -> list[np.ndarray]:
        """Pyramid of every column of ``J`` (images with 3 channels), each level ``(h w 3, n)``;
        ``J`` dense, sparse, or anything with ``toarray()`` (a :class:`reference.render.ImageJacobian`)."""
        if hasattr(J, "toarray"):
            J = J.toarray()
        H, W = self.shape
        J = np.asarray(J, dtype=float)
        if J.shape[0] != 3 * H * W:
            raise InputError(f"a Jacobian of {H}x{W}x3 images has {3 * H * W} rows, got {J.shape[0]}")
        n = J.shape[1]
        flat = J.reshape(H, W, 3 * n)  # columns become channels
        out = [J]
        for Py, Px in self.ops:
            out.append(_separable(Py, Px, flat).reshape(-1, n))
        return out

    def stack(self, levels) -> np.ndarray:
        """The levels of :meth:`apply` flattened and concatenated into one vector."""
        return np.concatenate([np.reshape(level, -1) for level in levels])

    @staticmethod
    def stack_columns(levels) -> np.ndarray:
        """The levels of :meth:`apply_columns` stacked into one ``(sum_l h_l w_l 3, n)`` array."""
        return np.vstack(levels)

    def transpose_stack(self, r) -> np.ndarray:
        """Adjoint of ``stack(apply(I))`` for 3-channel images: ``r`` -> a flattened image ``(3HW,)``."""
        H, W = self.shape
        r = np.asarray(r, dtype=float)
        offset = 3 * H * W
        out = r[:offset].reshape(H, W, 3).copy()
        for (Py, Px), (h, w) in zip(self.ops, self.sizes[1:]):
            block = r[offset:offset + 3 * h * w].reshape(h, w, 3)
            out += _separable(Py.T.tocsr(), Px.T.tocsr(), block)
            offset += 3 * h * w
        return out.reshape(-1)


def _separable(Py, Px, image) -> np.ndarray:
    """``P_y I P_x^T`` for every channel of ``image (H, W, C)``; returns ``(h, w, C)``."""
    H, W, C = image.shape
    rows = (Py @ image.reshape(H, W * C)).reshape(-1, W, C)  # (h, W, C)
    h = rows.shape[0]
    cols = Px @ np.transpose(rows, (1, 0, 2)).reshape(W, h * C)  # (w, h C)
    return np.transpose(cols.reshape(-1, h, C), (1, 0, 2))  # (h, w, C)
