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
temporary file and renamed (a kill leaves the old state or the whole file). For each camera:

* ``STAMPS_<CAM>``: a tile-compressed image (``RICE_1``, lossless for integers, one tile a
  stamp) of shape (n, 2h + 1, 2h + 1), the cut-outs; header ``CAMERA``, ``FRAME_W``,
  ``FRAME_H`` (px), ``BKG`` and ``NOISE`` (ADU: median and robust rms of the kept pixels),
  ``HALF`` (h, px), ``NSTAMPS``, ``QUANTUM`` (ADU);
* ``ORIGIN_<CAM>``: a binary table, one row a stamp: ``X0``, ``Y0`` (px, 0-based column and row
  of the stamp's first pixel in the frame; stamps are moved to lie inside the frame);

:func:`frame_from_stamps` rebuilds a frame: a fixed pseudo-random noise field at the stamps'
background and rms (rounded to the data step), then the stamps. Pixels outside
the stamps are therefore not the sky: a full-frame (lost-in-space) search on a rebuilt frame
finds the stars inside the stamps only.
"""

from __future__ import annotations

import io
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from hil.errors import SessionError

#: Extra pixels kept about each tracking search box (see the module docstring): a prediction
#: that moves by up to this much under another calibration still finds its whole box.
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
    hdus = [fits.PrimaryHDU()]
    hdus[0].header["POLICY"] = ("stamps", "celestial-hil frame retention")
    hdus[0].header["RADIUS"] = (float(radius_px), "tracking search radius, px")
    hdus[0].header["MARGIN"] = (int(margin_px), "extra px about each search box")
    for cam, img in frames.items():
        a = np.asarray(img)
        if a.ndim != 2 or a.dtype not in (np.uint8, np.uint16):
            raise SessionError(f"camera {cam}: frame must be a 2-D uint8 or uint16 array, got {a.dtype} {a.shape}")
        uv = np.asarray(windows.get(cam, np.zeros((0, 2))), dtype=float).reshape(-1, 2)
        cuts, origin = cut_stamps(a, uv, half)
        pix = cuts.reshape(-1) if cuts.size else a[::7, ::5].reshape(-1)
        bkg = float(np.median(pix))
        noise = float(1.4826 * np.median(np.abs(pix.astype(np.float64) - bkg)))
        s = 2 * half + 1
        st = fits.CompImageHDU(cuts if cuts.size else np.zeros((1, s, s), a.dtype), name=f"STAMPS_{cam}",
                               compression_type="RICE_1", tile_shape=(1, s, s))
        st.header["CAMERA"] = cam
        st.header["NSTAMPS"] = (int(cuts.shape[0]), "stamps (0: the one image is a placeholder)")
        st.header["FRAME_W"], st.header["FRAME_H"] = a.shape[1], a.shape[0]
        st.header["HALF"] = (half, "stamp half-size, px")
        st.header["BKG"] = (bkg, "median of the stamps' pixels, ADU")
        st.header["NOISE"] = (noise, "robust rms of the stamps' pixels, ADU")
        table = fits.BinTableHDU.from_columns(
            [fits.Column(name="X0", format="J", array=origin[:, 0]), fits.Column(name="Y0", format="J", array=origin[:, 1])],
            name=f"ORIGIN_{cam}")
        st.header["QUANTUM"] = (_quantum(a), "data step, ADU (16: 12-bit data in the top bits)")
        hdus += [st, table]
    buf = io.BytesIO()
    fits.HDUList(hdus).writeto(buf)
    return buf.getvalue()


@lru_cache(maxsize=4)
def _noise_field(shape: tuple[int, int]) -> np.ndarray:
    """A fixed standard-normal field (seed 0) for the pixels outside the stamps."""
    return np.random.default_rng(0).standard_normal(shape).astype(np.float32)


def _quantum(a: np.ndarray) -> int:
    """The data step (ADU) of a uint8/uint16 frame: 16 for 12-bit data in the top bits of
    uint16 words (every pixel below 65535 a multiple of 16), else 1."""
    if a.dtype != np.uint16:
        return 1
    below = a[a < 65535]
    return 16 if below.size and np.any(below) and not np.any(below & 15) else 1


def frames_from_stamps(data: bytes, path: Path | None = None) -> dict[str, np.ndarray]:
    """Every camera's frame rebuilt from a stamps file's bytes (module docstring): camera ->
    2-D uint8/uint16 array; SessionError naming ``path`` when the file is not a stamps file."""
    from astropy.io import fits

    try:
        with fits.open(io.BytesIO(data), memmap=False) as hdul:
            parts = {}
            for hdu in hdul:
                if not hdu.name.startswith("STAMPS_"):
                    continue
                hdr = hdu.header
                origin = hdul["ORIGIN_" + hdu.name[7:]].data
                parts[str(hdr["CAMERA"])] = (np.asarray(hdu.data), int(hdr["NSTAMPS"]), int(hdr["FRAME_W"]),
                                             int(hdr["FRAME_H"]), float(hdr["BKG"]), float(hdr["NOISE"]),
                                             int(hdr["QUANTUM"]), np.asarray(origin["X0"]), np.asarray(origin["Y0"]))
    except Exception as exc:  # astropy raises many types for a bad file
        raise SessionError(f"not a readable stamps file ({type(exc).__name__}: {exc})", file=path) from None
    out = {}
    for cam, (cuts, n, w, h, bkg, noise, quantum, x0, y0) in parts.items():
        if cuts.ndim != 3 or w * h > 64 << 20 or quantum < 1:
            raise SessionError(f"camera {cam}: not a stamps image ({cuts.shape}, {w} x {h} px)", file=path)
        dtype = np.uint8 if cuts.dtype == np.uint8 else np.uint16
        top = np.iinfo(dtype).max // quantum * quantum
        fill = np.rint((bkg + max(noise, 0.0) * _noise_field((h, w))) / quantum) * quantum
        frame = np.clip(fill, 0, top).astype(dtype)
        s = cuts.shape[-1]
        if n and (np.any(x0 < 0) or np.any(y0 < 0) or np.any(x0 + s > w) or np.any(y0 + s > h) or len(x0) != n):
            raise SessionError(f"camera {cam}: a stamp's origin lies outside the {w} x {h} frame", file=path)
        for k in range(n):
            frame[y0[k]:y0[k] + s, x0[k]:x0[k] + s] = cuts[k]
        out[cam] = frame
    return out


def frame_from_stamps(data: bytes, camera: str, path: Path | None = None) -> np.ndarray:
    """The frame of ``camera`` rebuilt from a stamps file's bytes (:func:`frames_from_stamps`);
    SessionError naming ``path`` when the file has no such camera."""
    frames = frames_from_stamps(data, path)
    if camera not in frames:
        raise SessionError(f"the stamps file has no camera '{camera}' (it has: {', '.join(sorted(frames))})", file=path)
    return frames[camera]
