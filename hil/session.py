"""The session folder of formats.md: written as it goes, read back line by line.

Layout::

    session/
      session.json    # {"device": "device.toml", "site": {...}, "reference": {...}, "created_utc": ...}
      samples.jsonl   # one JSON object a line, one line a sample
      frames/         # 16-bit (or 8-bit) single-channel PNG frames
      session.rrd     # the Rerun recording (field runs)

:class:`SessionWriter` writes each frame file first, then appends the sample's line and flushes it
to disk (``fsync``), so a crash or Ctrl-C leaves every line before it whole and each line's frames
present. :class:`Session` reads a folder back; a malformed line does not stop the others, it
comes back as a :class:`Sample` with ``errors`` naming the file, line and field.

A twin session also carries ``"truth"`` (in session.json and in each line). Tools that solve must
not read it: :class:`Sample` keeps it in ``truth`` only for the scoring code.
"""

from __future__ import annotations

import json
import math
import os
import struct
import time
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from hil.device import Device, load_device, save_device
from hil.errors import SessionError

SESSION_JSON = "session.json"
SAMPLES = "samples.jsonl"
FRAMES = "frames"


def utc_now_iso() -> str:
    """The current UTC time as ISO 8601 with a Z suffix, millisecond precision."""
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 1000):03d}Z"


def write_json_atomic(path: Path, obj) -> None:
    """Write JSON to ``path`` through a temporary file and a rename (never half-written)."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2, default=json_default)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def json_default(x):
    """``json.dumps(default=...)`` for numpy scalars and arrays."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def dumps_line(obj) -> str:
    """One compact JSON line (NaN written as null)."""
    return json.dumps(_nan_to_none(obj), separators=(",", ":"), default=json_default)


def _nan_to_none(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, np.generic):
        return _nan_to_none(obj.item())
    return obj


PNG_MODES = ("rle", "stored")


def encode_png(frame: np.ndarray, mode: str = "rle") -> bytes:
    """A single-channel 8- or 16-bit frame as a lossless PNG (grey, no filter).

    ``mode``: "rle": deflate with zlib's run-length strategy (about 15 ms and 0.57 MB for a
    1024 x 768 16-bit star frame: star frames are mostly sensor noise, which string matching
    cannot shorten, so this is 4x faster than zlib's default for 10 % more bytes); "stored":
    deflate without compression (about 4 ms, 1.57 MB). Any PNG reader (OpenCV,
    :func:`read_frame`) reads it back bit for bit.
    """
    img = np.asarray(frame)
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise SessionError(f"frame must be a 2-D uint8 or uint16 array, got {img.dtype} {img.shape}")
    if mode not in PNG_MODES:
        raise SessionError(f"PNG mode must be one of {PNG_MODES}, got {mode!r}")
    h, w = img.shape
    depth = 8 * img.dtype.itemsize
    rows = np.empty((h, 1 + w * img.dtype.itemsize), np.uint8)
    rows[:, 0] = 0  # filter type None
    rows[:, 1:] = img.astype(">u2" if depth == 16 else np.uint8).view(np.uint8).reshape(h, -1)
    if mode == "rle":
        comp = zlib.compressobj(1, zlib.DEFLATED, 15, 9, zlib.Z_RLE)
        data = comp.compress(rows.data) + comp.flush()
    else:
        data = zlib.compress(rows.data, 0)

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", data) + chunk(b"IEND", b"")


def write_png(path: Path, frame: np.ndarray, mode: str = "rle") -> None:
    """Write ``frame`` as PNG (:func:`encode_png`) through a temporary file and a rename."""
    path = Path(path)
    try:
        data = encode_png(frame, mode)
    except SessionError as exc:
        raise SessionError(exc.message, file=path) from None
    tmp = path.with_name(path.stem + ".tmp.png")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as exc:
        raise SessionError(f"could not write the frame: {exc.strerror or exc}", file=path) from None


def read_frame(path: Path) -> np.ndarray:
    """Read a single-channel PNG/TIFF frame as uint8/uint16; SessionError if it is not one."""
    import cv2

    path = Path(path)
    if not path.exists():
        raise SessionError("frame file is missing", file=path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError("not a readable image", file=path)
    if img.ndim != 2:
        raise SessionError(f"expected a single-channel frame, got shape {img.shape}", file=path)
    if img.dtype not in (np.uint8, np.uint16):
        raise SessionError(f"expected 8- or 16-bit pixels, got {img.dtype}", file=path)
    return img


@dataclass
class Sample:
    """One line of samples.jsonl (formats.md). Angles in degrees, UTC as ISO 8601 text."""

    sample: int
    utc: str | None
    tilt_deg: tuple[float, float] | None
    met: dict | None
    turntable_deg: float | None
    frames: dict[str, str | None]
    errors: list[str] = field(default_factory=list)
    line: int = 0
    raw: dict = field(default_factory=dict, repr=False)
    truth: dict | None = field(default=None, repr=False)

    def to_json(self) -> dict:
        out = dict(self.raw)
        out.update(
            {
                "sample": self.sample,
                "utc": self.utc,
                "tilt_deg": None if self.tilt_deg is None else list(self.tilt_deg),
                "met": self.met,
                "turntable_deg": self.turntable_deg,
                "frames": self.frames,
            }
        )
        if self.errors:
            out["errors"] = list(self.errors)
        if self.truth is not None:
            out["truth"] = self.truth
        return out


def _sample_from_line(text: str, lineno: int, path: Path) -> Sample:
    """Parse one line; problems go to ``errors`` with the file, line and field."""
    where = f"{path}:{lineno}"
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        return Sample(sample=-1, utc=None, tilt_deg=None, met=None, turntable_deg=None, frames={},
                      errors=[f"{where}: not valid JSON ({exc.msg} at column {exc.colno})"], line=lineno)
    if not isinstance(raw, dict):
        return Sample(-1, None, None, None, None, {}, [f"{where}: a line must be a JSON object"], lineno)
    errors = [str(e) for e in raw.get("errors") or []]

    def bad(fieldname: str, msg: str):
        errors.append(f"{where}: field '{fieldname}': {msg}")

    n = raw.get("sample")
    if not isinstance(n, int) or isinstance(n, bool):
        bad("sample", f"expected an integer, got {n!r}")
        n = -1
    utc = raw.get("utc")
    if not isinstance(utc, str):
        bad("utc", f"expected an ISO 8601 UTC string, got {utc!r}")
        utc = None
    tilt = raw.get("tilt_deg")
    if tilt is not None:
        if (not isinstance(tilt, list) or len(tilt) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in tilt)):
            bad("tilt_deg", f"expected two finite numbers (deg), got {tilt!r}")
            tilt = None
        else:
            tilt = (float(tilt[0]), float(tilt[1]))
    met = raw.get("met")
    if met is not None and not isinstance(met, dict):
        bad("met", f"expected an object, got {met!r}")
        met = None
    tt = raw.get("turntable_deg")
    if tt is not None and not (isinstance(tt, (int, float)) and not isinstance(tt, bool) and math.isfinite(tt)):
        bad("turntable_deg", f"expected a number (deg), got {tt!r}")
        tt = None
    frames = raw.get("frames") or {}
    if not isinstance(frames, dict):
        bad("frames", f"expected an object camera -> path, got {frames!r}")
        frames = {}
    truth = raw.pop("truth", None)
    return Sample(n, utc, tilt, met, None if tt is None else float(tt), frames, errors, lineno, raw, truth)


class Session:
    """A session folder opened for reading."""

    def __init__(self, folder):
        self.folder = Path(folder)
        meta_path = self.folder / SESSION_JSON
        if not self.folder.is_dir():
            raise SessionError("not a session folder (no such directory)", file=self.folder)
        if not meta_path.exists():
            raise SessionError("missing session.json", file=self.folder)
        try:
            self.meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            raise SessionError(f"not valid JSON ({exc.msg})", file=meta_path, line=exc.lineno) from None
        if not isinstance(self.meta, dict):
            raise SessionError("expected a JSON object", file=meta_path)
        self.truth = self.meta.pop("truth", None)

    @property
    def site(self) -> dict | None:
        return self.meta.get("site")

    @property
    def reference(self) -> dict | None:
        return self.meta.get("reference")

    def device_path(self) -> Path | None:
        rel = self.meta.get("device")
        return None if rel is None else (self.folder / rel)

    def device(self) -> Device:
        path = self.device_path()
        if path is None:
            raise SessionError("session.json names no device file; pass --device", file=self.folder / SESSION_JSON,
                               field="device")
        return load_device(path)

    def samples(self) -> Iterator[Sample]:
        """Every line of samples.jsonl, in order; malformed lines carry their errors."""
        path = self.folder / SAMPLES
        if not path.exists():
            return
        with open(path, encoding="utf-8") as f:
            for lineno, text in enumerate(f, start=1):
                if not text.strip():
                    continue
                if not text.endswith("\n"):
                    # the last line of a killed run may be cut short: report, don't guess
                    s = _sample_from_line(text, lineno, path)
                    if s.errors:
                        s.errors.append(f"{path}:{lineno}: line is incomplete (the run was cut short)")
                    yield s
                    continue
                yield _sample_from_line(text, lineno, path)

    def frame(self, sample: Sample, camera: str) -> np.ndarray:
        """The frame of ``camera`` in ``sample``; SessionError naming the file if absent or bad."""
        rel = sample.frames.get(camera)
        if rel is None:
            raise SessionError(f"sample {sample.sample} has no frame for camera '{camera}'",
                               file=self.folder / SAMPLES, line=sample.line, field=f"frames.{camera}")
        return read_frame(self.folder / rel)


class SessionWriter:
    """Write a session folder sample by sample.

    With ``frame_workers = 0`` every line is on disk when :meth:`append` returns. With worker
    threads (PNG encoding releases the GIL) the frames are encoded in the background and each
    line is written, in order, as soon as all its frames are on disk; :meth:`flush` and
    :meth:`close` wait for them. Either way a line is never on disk before its frames.
    """

    def __init__(self, folder, device: Device | None = None, device_file=None, site=None, reference=None,
                 truth=None, extra: dict | None = None, overwrite: bool = False, frame_workers: int = 0,
                 png_mode: str = "rle"):
        self.folder = Path(folder)
        if (self.folder / SAMPLES).exists() and not overwrite:
            raise SessionError("already holds a session (samples.jsonl exists); choose another --out",
                               file=self.folder)
        try:
            (self.folder / FRAMES).mkdir(parents=True, exist_ok=True)
            probe = self.folder / ".write-test"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise SessionError(f"output folder is not writable: {exc.strerror or exc}", file=self.folder) from None
        if device is not None:
            save_device(device, self.folder / "device.toml")
            device_rel = "device.toml"
        elif device_file is not None:
            device_rel = os.path.relpath(Path(device_file).resolve(), self.folder.resolve())
        else:
            device_rel = None
        self.meta = {"device": device_rel, "created_utc": utc_now_iso(), "format": "celestial-hil session 1"}
        if site is not None:
            self.meta["site"] = site
        if reference is not None:
            self.meta["reference"] = reference
        if extra:
            self.meta.update(extra)
        if truth is not None:
            self.meta["truth"] = truth
        write_json_atomic(self.folder / SESSION_JSON, self.meta)
        mode = "w" if overwrite else "a"
        self._lines = open(self.folder / SAMPLES, mode, encoding="utf-8")
        self.count = 0
        self.png_mode = png_mode
        self._pending: deque = deque()
        self._pool = ThreadPoolExecutor(frame_workers, thread_name_prefix="png") if frame_workers > 0 else None

    def update_meta(self, **fields) -> None:
        """Add or replace keys of session.json (written atomically)."""
        self.meta.update(fields)
        write_json_atomic(self.folder / SESSION_JSON, self.meta)

    def frame_path(self, sample: int, camera: str) -> str:
        return f"{FRAMES}/{sample:06d}_{camera}.png"

    def append(self, line: dict, frames: dict[str, np.ndarray | None] | None = None) -> None:
        """Write the sample's frames, then its line (flushed and fsynced)."""
        line = dict(line)
        names, jobs = {}, []
        for cam, img in (frames or {}).items():
            if img is None:
                names[cam] = None
                continue
            rel = self.frame_path(int(line["sample"]), cam)
            if self._pool is None:
                write_png(self.folder / rel, img, self.png_mode)
            else:
                jobs.append(self._pool.submit(write_png, self.folder / rel, np.array(img, copy=True), self.png_mode))
            names[cam] = rel
        if frames is not None:
            line["frames"] = names
        self._pending.append((line, jobs))
        self._write_ready(wait=self._pool is None)

    def _write_ready(self, wait: bool) -> None:
        """Write, in order, the pending lines whose frames are all written."""
        wrote = False
        while self._pending:
            line, jobs = self._pending[0]
            if not wait and not all(j.done() for j in jobs):
                break
            for j in jobs:
                j.result()  # a frame that failed to write raises here (SessionError)
            self._pending.popleft()
            self._lines.write(dumps_line(line) + "\n")
            self.count += 1
            wrote = True
        if wrote:
            self._lines.flush()
            os.fsync(self._lines.fileno())

    def flush(self) -> None:
        """Wait until every appended sample's frames and line are on disk."""
        self._write_ready(wait=True)

    def close(self) -> None:
        if not self._lines.closed:
            try:
                self.flush()
            finally:
                if self._pool is not None:
                    self._pool.shutdown(wait=True)
                self._lines.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
