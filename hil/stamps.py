"""Star stamps: the pixels the tracking centroider reads, kept instead of the whole frames
(the ``stamps`` frame-retention policy, docs/formats.md "Frame retention").

A stamps file holds, for one sample, every camera's square cut-outs about the windows the
tracking solve measured (:attr:`hil.solve.Fix.windows`: the predicted star positions and the
search radius). Each cut-out has half-size

    h = ceil(radius) + w + 2 + margin   (px),

``ceil(radius) + w + 2`` being the centroider's own search box about a prediction
(docs/centroid.md, "Tracking mode": search radius, fit window w = ceil(3 s) + 2 px at the
largest starting PSF sigma s = 1.5 px, 2 px rim) and ``margin`` (:data:`MARGIN_PX`) room for a
prediction that moves when the session is re-solved with another calibration. The frame's data
step (``QUANTUM``) is kept too: the tracking centroider takes it, with the saturation level and
the frame status, from the strided sample ``frame[::7, ::5]``, and the rebuilt frame gives it
the same ones (only the saturated fraction it reports, not used by the solver, may differ). So
a tracking re-solve with the same device file reads the same pixels in its windows as the live
solve did and gives the same fix (tests/field/test_frame_retention.py).

File format: FITS (readable by astropy, cfitsio, ds9, fitsio), one file a sample, written to a
temporary file and renamed (a kill leaves the old state or the whole file). Three extensions
after an empty primary HDU (header ``POLICY``, ``RADIUS``, ``MARGIN``, ``HALF``), few so that a
replay parses few headers:

* ``STAMPS``: a tile-compressed image (``RICE_1``, lossless for integers, one tile a stamp), a
  cube of shape (n, 2h + 1, 2h + 1): every camera's stamps, camera after camera, each pixel
  divided by its camera's ``QUANTUM`` (a clipped 65535 of 12-bit data stored as 4096: the pixel
  is min(stored x QUANTUM, 65535));
* ``CAMERAS``: a binary table, one row a camera: ``NAME``, ``FIRST`` and ``COUNT`` (its rows of
  the cube), ``FRAME_W``, ``FRAME_H`` (px), ``BKG``, ``NOISE`` (ADU: median and 3-sigma clipped rms
  of its stamps' pixels), ``QUANTUM`` (the data step, ADU), ``BITS`` (8 or
  16: the frame's pixel type; the cube is 16-bit);
* ``ORIGIN``: a binary table, one row a stamp: ``X0``, ``Y0`` (px, 0-based column and row of
  the stamp's first pixel in the frame; stamps are moved to lie inside the frame).

:func:`frames_from_stamps` rebuilds the frames: a fixed pseudo-random noise field at each
camera's background and rms (rounded to the data step), then the stamps. Pixels outside the
stamps are therefore not the sky: a full-frame (lost-in-space) search on a rebuilt frame finds
the stars inside the stamps only.
"""

from __future__ import annotations

import io
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from hil.errors import SessionError

#: The frame-retention policies of a field session (docs/formats.md "Frame retention"), the
#: default one, and its default interval of samples kept in full.
POLICIES = ("full", "stamps", "none")
DEFAULT_POLICY = "stamps"
FULL_EVERY = 100
#: Extra pixels kept about each tracking search box (see the module docstring): a prediction
#: that moves by up to this much under another calibration still finds its whole box. The
#: paper budget's device terms at 5 sigma, with the prior's pointing moving as much again, move
#: a prediction by 3.0 px, its rounded box by at most 4 (docs/formats.md "Frame retention").
MARGIN_PX = 4
#: The fit-window half-size (px) of the tracking centroider at the largest starting PSF sigma
#: (1.5 px, sigma fitted): ceil(3 * 1.5) + 2 (docs/centroid.md, "Sub-pixel centroid").
FIT_HALF_PX = 7


def stamp_half(radius_px: float, margin_px: int = MARGIN_PX) -> int:
    """Half-size (px) of the stamp about a tracking window of search radius ``radius_px``."""
    return int(math.ceil(radius_px)) + FIT_HALF_PX + 2 + int(margin_px)


def cut_stamps(frame: np.ndarray, uv: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """The (n, 2h + 1, 2h + 1) cut-outs of ``frame`` about the positions ``uv`` ((n, 2) u, v
    px) and their origins (n, 2) (x0, y0), each moved to lie inside the frame."""
    a = np.asarray(frame)
    h, w = a.shape
    s = 2 * half + 1
    if s > min(h, w):
        raise SessionError(f"stamps of {s} px do not fit a {w} x {h} frame")
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    x0 = np.clip(np.round(uv[:, 0]).astype(np.int64) - half, 0, w - s)
    y0 = np.clip(np.round(uv[:, 1]).astype(np.int64) - half, 0, h - s)
    cuts = np.empty((uv.shape[0], s, s), a.dtype)
    for k, (x, y) in enumerate(zip(x0, y0)):
        cuts[k] = a[y:y + s, x:x + s]
    return cuts, np.column_stack([x0, y0])


def encode_stamps(frames: dict[str, np.ndarray], windows: dict[str, np.ndarray], radius_px: float,
                  margin_px: int = MARGIN_PX) -> bytes:
    """The FITS file (bytes) of one sample's stamps: ``frames`` camera -> 2-D uint8/uint16
    frame, ``windows`` camera -> (n, 2) predicted (u, v) px of its tracking windows."""
    from astropy.io import fits

    half = stamp_half(radius_px, margin_px)
    s = 2 * half + 1
    cubes, origins, rows = [], [], []
    for cam, img in frames.items():
        a = np.asarray(img)
        if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
            raise SessionError(f"camera {cam}: frame must be a 2-D uint8 or uint16 array, got {a.dtype} {a.shape}")
        uv = np.asarray(windows.get(cam, np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        cuts, origin = cut_stamps(a, uv, half)
        pix = cuts.reshape(-1) if cuts.size else a[::7, ::5].reshape(-1)
        bkg, noise = _level(pix)
        rows.append((cam, sum(c.shape[0] for c in cubes), cuts.shape[0], a.shape[1], a.shape[0], bkg, noise, _quantum(a),
                     8 * a.dtype.itemsize))
        q = rows[-1][7]
        # 12-bit data in 16-bit words: stored as pixel // 16 (the 4 zero bits would cost RICE 4 bits a
        # pixel), a clipped 65535 as 4096
        cubes.append((cuts.astype(np.uint16) // q + (cuts == 65535) * (q > 1)).astype(np.uint16))
        origins.append(origin)
    cube = np.concatenate(cubes) if cubes else np.zeros((0, s, s), np.uint16)
    origin = np.concatenate(origins) if origins else np.zeros((0, 2), np.int64)
    primary = fits.PrimaryHDU()
    primary.header["POLICY"] = ("stamps", "celestial-hil frame retention")
    primary.header["RADIUS"] = (float(radius_px), "tracking search radius, px")
    primary.header["MARGIN"] = (int(margin_px), "extra px about each search box")
    primary.header["HALF"] = (half, "stamp half-size, px")
    stamps = fits.CompImageHDU(cube if cube.shape[0] else np.zeros((1, s, s), np.uint16), name="STAMPS",
                               compression_type="RICE_1", tile_shape=(1, s, s))
    col = list(zip(*rows)) if rows else [[] for _ in range(9)]
    cameras = fits.BinTableHDU.from_columns([
        fits.Column(name="NAME", format=f"{max([len(c) for c in col[0]] + [1])}A", array=np.array(col[0], dtype=str)),
        *(fits.Column(name=n, format="J", array=np.array(v, dtype=np.int64))
          for n, v in (("FIRST", col[1]), ("COUNT", col[2]), ("FRAME_W", col[3]), ("FRAME_H", col[4]))),
        fits.Column(name="BKG", format="D", unit="adu", array=np.array(col[5], dtype=float)),
        fits.Column(name="NOISE", format="D", unit="adu", array=np.array(col[6], dtype=float)),
        fits.Column(name="QUANTUM", format="J", unit="adu", array=np.array(col[7], dtype=np.int64)),
        fits.Column(name="BITS", format="J", array=np.array(col[8], dtype=np.int64))], name="CAMERAS")
    table = fits.BinTableHDU.from_columns(
        [fits.Column(name="X0", format="J", unit="pix", array=origin[:, 0]),
         fits.Column(name="Y0", format="J", unit="pix", array=origin[:, 1])], name="ORIGIN")
    buf = io.BytesIO()
    fits.HDUList([primary, stamps, cameras, table]).writeto(buf)
    return buf.getvalue()


@lru_cache(maxsize=4)
def _noise_field(shape: tuple[int, int]) -> np.ndarray:
    """A fixed standard-normal field (seed 0) for the pixels outside the stamps."""
    return np.random.default_rng(0).standard_normal(shape).astype(np.float32)


def _level(pix: np.ndarray) -> tuple[float, float]:
    """Background and noise (ADU) of pixel values: the median, and the rms about it of the
    pixels within 3 robust sigma (1.4826 x median absolute deviation, at least 1 ADU) divided by
    sqrt(0.97334), the variance of a unit normal cut at +-3 (the stars are left out; unlike the
    median absolute deviation it is not biased by integer steps)."""
    d = pix.astype(np.float64) - np.median(pix)
    cut = 3.0 * max(1.4826 * float(np.median(np.abs(d))), 1.0)
    kept = d[np.abs(d) <= cut]
    return float(np.median(pix)), float(np.sqrt(np.mean(kept ** 2) / 0.97334)) if kept.size else 0.0


def _quantum(a: np.ndarray) -> int:
    """The data step (ADU) of a uint8/uint16 frame: 16 for 12-bit data in the top bits of
    uint16 words (every pixel below 65535 a multiple of 16), else 1."""
    if a.dtype != np.uint16:
        return 1
    below = a[a < 65535]
    return 16 if below.size and np.any(below) and not np.any(below & 15) else 1


def frames_from_stamps(data: bytes, path: Path | None = None) -> dict[str, np.ndarray]:
    """Every camera's frame rebuilt from a stamps file's bytes (module docstring): camera ->
    2-D uint8 or uint16 array (as recorded); SessionError naming ``path`` when the file is not a stamps file."""
    from astropy.io import fits

    try:
        with fits.open(io.BytesIO(data), memmap=False) as hdul:
            cube = np.asarray(hdul["STAMPS"].data)
            cams = hdul["CAMERAS"].data
            origin = hdul["ORIGIN"].data
            x0, y0 = np.asarray(origin["X0"]), np.asarray(origin["Y0"])
            rows = [(str(c["NAME"]), int(c["FIRST"]), int(c["COUNT"]), int(c["FRAME_W"]), int(c["FRAME_H"]),
                     float(c["BKG"]), float(c["NOISE"]), int(c["QUANTUM"]), int(c["BITS"])) for c in cams]
    except Exception as exc:  # astropy raises many types for a bad file
        raise SessionError(f"not a readable stamps file ({type(exc).__name__}: {exc})", file=path) from None
    if cube.ndim != 3:
        raise SessionError(f"the STAMPS image has shape {cube.shape}, not (n, size, size)", file=path)
    s = cube.shape[-1]
    out = {}
    for cam, first, n, w, h, bkg, noise, quantum, bits in rows:
        if not (0 < w * h <= 64 << 20 and s <= min(w, h) and quantum >= 1 and bits in (8, 16) and 0 <= first
                and first + n <= min(cube.shape[0], x0.size)):
            raise SessionError(f"camera {cam}: the CAMERAS row does not fit the file ({w} x {h} px, stamps "
                               f"{first}..{first + n} of {cube.shape[0]})", file=path)
        xs, ys = x0[first:first + n], y0[first:first + n]
        if n and (np.any(xs < 0) or np.any(ys < 0) or np.any(xs + s > w) or np.any(ys + s > h)):
            raise SessionError(f"camera {cam}: a stamp's origin lies outside the {w} x {h} frame", file=path)
        dtype = np.uint8 if bits == 8 else np.uint16
        top = np.iinfo(dtype).max // quantum * quantum
        fill = np.rint((bkg + max(noise, 0.0) * _noise_field((h, w))) / quantum) * quantum
        frame = np.clip(fill, 0, top).astype(dtype)
        for k in range(n):
            frame[ys[k]:ys[k] + s, xs[k]:xs[k] + s] = np.minimum(cube[first + k].astype(np.int64) * quantum,
                                                                 np.iinfo(dtype).max)
        out[cam] = frame
    return out


def frame_from_stamps(data: bytes, camera: str, path: Path | None = None) -> np.ndarray:
    """The frame of ``camera`` rebuilt from a stamps file's bytes (:func:`frames_from_stamps`);
    SessionError naming ``path`` when the file has no such camera."""
    frames = frames_from_stamps(data, path)
    if camera not in frames:
        raise SessionError(f"the stamps file has no camera '{camera}' (it has: {', '.join(sorted(frames))})", file=path)
    return frames[camera]
