"""Local background level and noise of a frame on a grid of 32x32-pixel cells.

Each 8x8 block gives the mean and variance of the pixels of its even rows; a cell takes the
medians of its 16 blocks; the cell grid is median-filtered over 3x3 cells and interpolated
bilinearly (docs/centroid.md, "Background and noise").
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.special import gammaincinv

from hil.centroid.frame import _Prepared, _buffer

BLOCK_PX = 8
"""Side of the blocks whose mean and variance feed the background cells (pixels)."""


CELL_BLOCKS = 4
"""Blocks per side of a background cell (a cell is 32x32 px, frame.MIN_SIDE_PX)."""


@dataclass(frozen=True)
class BackgroundModel:
    """Coarse background and noise grids of a frame (ADU), with bilinear interpolation.

    ``level`` and ``noise`` are (ny, nx) grids; cell (i, j) has its centre at pixel
    ``(u, v) = (cell * j + (cell - 1) / 2, cell * i + (cell - 1) / 2)``. Beyond the outermost
    cell centres the level is extrapolated linearly (a vignetting gradient stays right up to the
    frame edge) and the noise is held constant.
    """

    level: np.ndarray
    noise: np.ndarray
    cell: int
    shape: tuple = field(default=(0, 0))

    def extended(self) -> tuple[np.ndarray, np.ndarray]:
        """Level and noise grids with one extrapolated cell added on every side, (ny+2, nx+2)
        (computed once, read-only)."""
        return self._extended

    @functools.cached_property
    def _extended(self) -> tuple[np.ndarray, np.ndarray]:
        lev, noi = _extend_linear(self.level), _extend_edge(self.noise)
        lev.setflags(write=False)
        noi.setflags(write=False)
        return lev, noi

    def at(self, u, v) -> tuple[np.ndarray, np.ndarray]:
        """Background and noise (ADU) at pixel positions (u, v) (arrays of the same shape)."""
        return _grid_at(*self.extended(), self.cell, u, v)

    def full(self, grid: np.ndarray | None = None) -> np.ndarray:
        """An extended grid (default: the extended level) interpolated to every pixel of the
        frame, float32 (H, W)."""
        return _upsample(self.extended()[0] if grid is None else grid, self.cell, self.shape).copy()


def _grid_at(lev: np.ndarray, noi: np.ndarray, cell: int, u, v) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear interpolation of extended level and noise grids (:meth:`BackgroundModel.extended`)
    at pixel positions (u, v)."""
    gx, gy = _grid_index(lev.shape, cell, u, v)
    return _bilinear(lev, gx, gy), _bilinear(noi, gx, gy)


def _grid_value(grid: np.ndarray, cell: int, u, v) -> np.ndarray:
    """Bilinear interpolation of one extended grid at pixel positions (u, v) (as :func:`_grid_at`)."""
    return _bilinear(grid, *_grid_index(grid.shape, cell, u, v))


def _grid_index(shape: tuple, cell: int, u, v) -> tuple[np.ndarray, np.ndarray]:
    """Fractional (column, row) indices into an extended grid of ``shape`` of pixels (u, v)."""
    gx = np.minimum(np.maximum((np.asarray(u, float) + 0.5) / cell + 0.5, 0), shape[1] - 1)
    gy = np.minimum(np.maximum((np.asarray(v, float) + 0.5) / cell + 0.5, 0), shape[0] - 1)
    return gx, gy


def _extend_linear(g: np.ndarray) -> np.ndarray:
    """Grid (..., ny, nx) with one cell added on each side of its last two axes by linear
    extrapolation (replication along an axis 1 wide): rows first, then columns (corners from
    the extended rows)."""
    g = np.asarray(g, float)
    ny, nx = g.shape[-2:]
    out = np.empty(g.shape[:-2] + (ny + 2, nx + 2))
    out[..., 1:-1, 1:-1] = g
    if ny >= 2:
        out[..., 0, 1:-1] = 2 * g[..., 0, :] - g[..., 1, :]
        out[..., -1, 1:-1] = 2 * g[..., -1, :] - g[..., -2, :]
    else:
        out[..., 0, 1:-1] = out[..., -1, 1:-1] = g[..., 0, :]
    if nx >= 2:
        out[..., 0] = 2 * out[..., 1] - out[..., 2]
        out[..., -1] = 2 * out[..., -2] - out[..., -3]
    else:
        out[..., 0] = out[..., -1] = out[..., 1]
    return out


def _extend_edge(g: np.ndarray) -> np.ndarray:
    """Grid (ny, nx) with its edge cells repeated once on every side (``np.pad(g, 1, "edge")``)."""
    g = np.asarray(g, float)
    out = np.empty((g.shape[0] + 2, g.shape[1] + 2))
    out[1:-1, 1:-1] = g
    out[0, 1:-1], out[-1, 1:-1] = g[0], g[-1]
    out[:, 0], out[:, -1] = out[:, 1], out[:, -2]
    return out


def _bilinear(grid: np.ndarray, gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grid`` at fractional grid indices (gx column, gy row)."""
    x0 = np.minimum(np.floor(gx).astype(int), grid.shape[1] - 1)
    y0 = np.minimum(np.floor(gy).astype(int), grid.shape[0] - 1)
    x1 = np.minimum(x0 + 1, grid.shape[1] - 1)
    y1 = np.minimum(y0 + 1, grid.shape[0] - 1)
    fx, fy = gx - x0, gy - y0
    top = grid[y0, x0] * (1 - fx) + grid[y0, x1] * fx
    bot = grid[y1, x0] * (1 - fx) + grid[y1, x1] * fx
    return top * (1 - fy) + bot * fy


def _upsample(ext: np.ndarray, cell: int, shape: tuple) -> np.ndarray:
    """Bilinear up-sampling of an extended (ny+2, nx+2) cell grid to a float32 (H, W) image whose
    cell centres line up with the grid's (OpenCV's half-pixel-centre resize). The result is a
    view of a per-thread work buffer, valid until the next call."""
    ny, nx = ext.shape
    out = _buffer("upsample", (ny * cell, nx * cell), np.float32)
    cv2.resize(ext.astype(np.float32), (nx * cell, ny * cell), dst=out, interpolation=cv2.INTER_LINEAR)
    return out[cell:cell + shape[0], cell:cell + shape[1]]


def _median_chi2_ratio(dof: int) -> float:
    """Median of chi^2_dof / dof (corrects a median of sample variances to the variance)."""
    return float(2.0 * gammaincinv(dof / 2.0, 0.5) / dof)


VAR_SAMPLES = BLOCK_PX * BLOCK_PX // 2
"""Pixels per block that enter its variance (the even rows)."""


_MED_VAR_CORR = _median_chi2_ratio(VAR_SAMPLES - 1)


def _block_stats(f: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """Stack (2, 4 ny, 4 nx) of the 8x8 block means and unbiased block variances of the blocks
    covering the top-left ny x nx cells of ``f``.

    Both use only the 32 pixels of the block's even rows (half the work; the cell medians and
    the 3x3 grid median still average ~4600 pixels per grid point).
    """
    b = BLOCK_PX
    h, w = ny * CELL_BLOCKS * b, nx * CELL_BLOCKS * b
    shape = (w // b, h // b)
    half = f[:h:2, :w]
    e1 = cv2.resize(half, shape, interpolation=cv2.INTER_AREA).astype(np.float64)
    sq = cv2.pow(half, 2, dst=_buffer("square", half.shape, np.float32))
    e2 = cv2.resize(sq, shape, interpolation=cv2.INTER_AREA)
    n = VAR_SAMPLES
    var = np.maximum(e2 - e1 * e1, 0.0) * (n / (n - 1.0))
    return np.stack([e1, var])


def _cell_median(blocks: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """Median over the CELL_BLOCKS x CELL_BLOCKS blocks of each cell: (m, 4ny, 4nx) -> (m, ny, nx)."""
    c = CELL_BLOCKS
    k = c * c
    m = blocks.shape[0]
    vals = blocks.reshape(m, ny, c, nx, c).transpose(0, 1, 3, 2, 4).reshape(m, ny, nx, k)
    srt = np.sort(vals, axis=3)  # numpy's vectorised sort beats a compiled insertion sort here
    return 0.5 * (srt[..., (k - 1) // 2] + srt[..., k // 2])


def _grid_median3(g: np.ndarray) -> np.ndarray:
    """3x3 median filter over the last two axes of a stack of small grids; the edges are padded
    by linear extrapolation, so that a plane (a background gradient) passes unchanged
    (compiled: :func:`hil.centroid.kernels.median3`)."""
    from hil.centroid import kernels

    out = np.empty(g.shape)
    kernels.median3(_extend_linear(g), out)
    return out


def _background_of(f: np.ndarray, offset: float, quantum: float) -> BackgroundModel:
    """Background model of an offset-subtracted float32 frame ``f`` (levels include ``offset``)."""
    cell = BLOCK_PX * CELL_BLOCKS
    ny, nx = max(f.shape[0] // cell, 1), max(f.shape[1] // cell, 1)
    level, noise2 = _grid_median3(_cell_median(_block_stats(f, ny, nx), ny, nx))
    floor = max(quantum, 1e-12 * (1.0 + abs(offset))) / np.sqrt(12.0)
    noise = np.maximum(np.sqrt(noise2 / _MED_VAR_CORR), floor)
    return BackgroundModel(level=level + offset, noise=noise, cell=cell, shape=f.shape)


def estimate_background(frame) -> BackgroundModel:
    """Local background level and noise (ADU) of a frame on a 32x32-pixel cell grid.

    Robust to stars and hot pixels (medians of 8x8-block statistics, module docstring).
    """
    p = _Prepared(frame, None)
    return _background_of(p.f, p.off, p.quantum)
