"""Star candidates in a frame: the matched filter, local maxima, the hot-pixel test and the
suppression of close or saturated duplicates (docs/centroid.md, "Detection" and "Hot pixels").
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from scipy.spatial import cKDTree

from hil.centroid.frame import _buffer

R_MIN_HOT = 0.2303837
"""(Phi(3) - Phi(1)) / (2 Phi(1) - 1): smallest mean4 / peak of a sigma >= 0.5 px Gaussian PSF."""


SAT_MERGE_PX = 30.0
"""Largest distance (px) at which two maxima on one saturated star core are merged."""


_BEFORE = {(0, -1), (-1, -1), (-1, 0), (-1, 1)}  # neighbours that precede a pixel row-major


@functools.lru_cache(maxsize=16)
def _kernel(sigma: float) -> np.ndarray:
    """1-D normalised Gaussian smoothing kernel of ``sigma`` px cut at +-2 sigma (odd length;
    the matched filter loses < 1 % of its signal-to-noise ratio by the cut). Read-only, cached."""
    k = 2 * int(np.ceil(2.0 * sigma)) + 1
    kern = cv2.getGaussianKernel(k, sigma, cv2.CV_64F).ravel()
    kern.setflags(write=False)
    return kern


@functools.lru_cache(maxsize=16)
def _kernel_norm(sigma: float) -> float:
    """sqrt(sum K^2) of the 2-D kernel ``_kernel(sigma)`` x ``_kernel(sigma)`` (the noise of the
    smoothed frame per unit pixel noise), i.e. sum k^2 of the 1-D kernel."""
    return float(np.sum(_kernel(sigma) ** 2))


def _smooth(f: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing of a float32 image with the kernel ``_kernel(sigma)`` (reflect-101)."""
    k = _kernel(sigma).size
    out = _buffer("smooth", f.shape, np.float32)
    return cv2.GaussianBlur(f, (k, k), dst=out, sigmaX=sigma, sigmaY=sigma,
                            borderType=cv2.BORDER_REFLECT_101)


def _above(img: np.ndarray, thresh) -> np.ndarray:
    """Flat indices of the pixels where ``img > thresh`` (float32 (H, W), and the same or a
    number), row-major order."""
    mask = cv2.compare(img, thresh, cv2.CMP_GT, dst=_buffer("mask", img.shape, np.uint8))
    pts = cv2.findNonZero(mask)
    if pts is None:
        return np.zeros(0, dtype=np.int64)
    pts = pts.reshape(-1, 2).astype(np.int64)
    return pts[:, 1] * img.shape[1] + pts[:, 0]


_OFFSETS_8 = np.array([(0, 1), (1, 0), (1, 1), (1, -1), (0, -1), (-1, 0), (-1, -1), (-1, 1)])


_STRICT_8 = np.array([tuple(o) in _BEFORE for o in _OFFSETS_8])


def _local_maxima(img: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Subset of flat indices ``idx`` that are local maxima of ``img`` (edges clipped): > the 4
    neighbours before them in row-major order and >= the 4 after, so a flat plateau (a
    saturated core) yields one maximum, not one per pixel (compiled:
    :func:`hil.centroid.kernels.local_maxima`)."""
    from hil.centroid import kernels

    keep = np.empty(idx.size, dtype=bool)
    kernels.local_maxima(img, np.ascontiguousarray(idx, dtype=np.int64), _OFFSETS_8, _STRICT_8, keep)
    return idx[keep]


def _peak_cross(img: np.ndarray, r: np.ndarray, c: np.ndarray, bg: np.ndarray):
    """Pixel (r, c) and the mean of its 4 neighbours (edges clipped), minus ``bg``; float64."""
    h, w = img.shape
    peak = img[r, c].astype(np.float64) - bg
    nb = (img[np.maximum(r - 1, 0), c].astype(np.float64) + img[np.minimum(r + 1, h - 1), c]
          + img[r, np.maximum(c - 1, 0)] + img[r, np.minimum(c + 1, w - 1)]) / 4.0 - bg
    return peak, nb


def _hot_pixel(img: np.ndarray, r: np.ndarray, c: np.ndarray, bg: np.ndarray) -> np.ndarray:
    """True where the pixel (r, c) holds more flux than a sigma >= 0.5 px PSF allows (module doc).

    The neighbours' mean is compared with the midpoint between 0 (a single-pixel event) and
    ``R_MIN_HOT * peak`` (the sharpest PSF allowed), so both are misread with the same, small
    probability. A saturated peak only makes a star look less concentrated, so the test holds for
    it too. img: frame (any offset, ``bg`` in the same units)."""
    peak, nb = _peak_cross(img, r, c, bg)
    return nb < 0.5 * R_MIN_HOT * peak


def _suppress(r: np.ndarray, c: np.ndarray, radius: float, a: np.ndarray, saturation: float
              ) -> np.ndarray:
    """Keep-mask for candidates ordered most significant first: drop one within ``radius`` px of
    a more significant one, or joined to one by saturated pixels only (the maxima of one flat,
    saturated star core, up to SAT_MERGE_PX apart)."""
    n = r.size
    keep = np.ones(n, dtype=bool)
    if n < 2:
        return keep
    pts = np.column_stack([c, r]).astype(float)
    i, j = _close_pairs(pts, radius)
    keep[np.maximum(i, j)] = False
    sat = np.nonzero(a[r, c] >= saturation)[0]
    if sat.size >= 2:
        i, j = _close_pairs(pts[sat], SAT_MERGE_PX)
        i, j = sat[i], sat[j]
        t = np.linspace(0.0, 1.0, int(SAT_MERGE_PX) + 2)
        rr = np.round(r[i, None] + t * (r[j] - r[i])[:, None]).astype(np.int64)
        cc = np.round(c[i, None] + t * (c[j] - c[i])[:, None]).astype(np.int64)
        joined = np.all(a[rr, cc] >= saturation, axis=1)
        keep[np.maximum(i, j)[joined]] = False
    return keep


def _close_pairs(pts: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of points (N, 2) closer than ``radius``."""
    if pts.shape[0] <= 64:
        d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        return np.nonzero(np.triu(d2 <= radius * radius, k=1))
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    return pairs[:, 0], pairs[:, 1]
