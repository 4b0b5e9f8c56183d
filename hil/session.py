"""The session folder of docs/formats.md: written as it goes, read back line by line.

Layout::

    session/
      session.json    # {"device": "device.toml", "site": {...}, "reference": {...}, "created_utc": ...}
      samples.jsonl   # one JSON object a line, one line a sample
      frames/         # 16-bit (or 8-bit) single-channel PNG frames
      session.rrd     # the Rerun recording (field runs)

:class:`SessionWriter` writes each frame file first, then appends the sample's line and flushes it
to disk (``fsync``), so a crash or Ctrl-C leaves every line before it whole and each line's frames
present. :class:`Session` reads a folder back; a malformed line does not stop the others, it
comes back as a :class:`hil.sample.SampleLine` with ``errors`` naming the file, line and field.

Reading is confined to the folder: every path a session names (frames, the device file) is
relative, has no ``..``, resolves (symbolic links followed) inside the folder, and is opened only
when it is a regular file of bounded size (:data:`MAX_FRAME_BYTES`, :data:`MAX_DEVICE_BYTES`,
:data:`MAX_LINE_BYTES`), so a session cannot make a tool read another session's frame, hang on a
FIFO or read ``/dev/zero``. A line that is not UTF-8, a duplicate sample number or a frame whose
own time stamp disagrees with the sample's (:func:`frame_time_problems`) is reported, never
followed. Writing: a file that cannot be written raises :class:`hil.errors.WriteError` (an
OSError naming the file), and leaves no partial file or half line behind.

A twin session also carries ``"truth"`` (in session.json and in each line). Tools that solve must
not read it: :class:`hil.sample.SampleLine` keeps it in ``truth`` only for the scoring code.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import stat
import struct
import zlib
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator

import numpy as np

from hil.device import Device, load_device, save_device
from hil.errors import SessionError, WriteError
from hil.sample import (FRAME_UTC_SLACK_S, MET_FIELDS, SampleLine, _finite, _refused,  # noqa: F401 (re-exported)
                        _sample_from_line, frame_time_problems, path_problem)
from hil.timescale import utc_now_iso

SESSION_JSON = "session.json"
SAMPLES = "samples.jsonl"
FRAMES = "frames"
DEVICE_TOML = "device.toml"

#: Upper bounds of what a reader takes from a session folder (bytes): a line of samples.jsonl
#: (a field run's line is about 1.5 kB), session.json, a device file and a frame file (a
#: 1024 x 768 16-bit frame is 1.6 MB uncompressed). A frame's pixels are bounded too.
MAX_LINE_BYTES = 1 << 20
MAX_JSON_BYTES = 64 << 20
MAX_DEVICE_BYTES = 4 << 20
MAX_FRAME_BYTES = 256 << 20
MAX_FRAME_PIXELS = 64 << 20



def write_atomic(path: Path, data: bytes, what: str = "could not write the file", *, tmp: Path | None = None,
                 sync: bool = True) -> None:
    """Write ``data`` to ``path`` through a temporary file (default ``PATH.tmp``), fsync (unless
    ``sync`` is False) and a rename: the file is either the old one or the new one, never half
    written, and a failure (disk full, read-only, I/O error) leaves no temporary file.
    WriteError naming the file."""
    path = Path(path)
    tmp = tmp or path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            if sync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise WriteError(what, path, exc) from None


def write_json_atomic(path: Path, obj) -> None:
    """Write ``obj`` as strict JSON (:func:`json_ready`) to ``path`` with :func:`write_atomic`
    (never half-written; WriteError)."""
    text = json.dumps(json_ready(obj), indent=2, allow_nan=False, default=json_default) + "\n"
    write_atomic(path, text.encode("utf-8"), "could not write the JSON file")


def json_default(x):
    """``json.dumps(default=...)`` for numpy scalars and arrays."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def dumps_line(obj) -> str:
    """One compact line of strict JSON (:func:`json_ready`)."""
    return json.dumps(json_ready(obj), separators=(",", ":"), allow_nan=False, default=json_default)


def json_ready(obj):
    """``obj`` made strict JSON: every non-finite float (NaN, +-inf: "no value") becomes None,
    numpy scalars and arrays become numbers and lists. ``json.dumps`` would write ``NaN``, which
    jq and most JSON readers refuse; every JSON file and ``--json`` line of the suite goes
    through here (then ``json.dumps(..., allow_nan=False)`` proves it)."""
    if isinstance(obj, np.ndarray):
        obj = obj.tolist()
    elif isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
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
    # not fsynced: the line written after the frames is, and a frame costs ms of it
    write_atomic(path, data, "could not write the frame", tmp=path.with_name(path.stem + ".tmp.png"), sync=False)


def read_regular(path, limit: int, what: str = "file") -> bytes:
    """The bytes of ``path`` when it is a regular file of at most ``limit`` bytes; SessionError
    naming the file otherwise (missing, a directory, FIFO, device or socket, too large,
    unreadable). Opening never blocks (a FIFO is refused, not waited on)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise SessionError(f"{what} is missing", file=path) from None
    except OSError as exc:
        raise SessionError(f"cannot open the {what}: {exc.strerror or exc}", file=path) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
                    else "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise SessionError(f"the {what} is {kind}, not a regular file: not read", file=path)
        if st.st_size > limit:
            raise SessionError(f"the {what} has {st.st_size} bytes, more than the {limit} a {what} may have: "
                               "not read", file=path)
        chunks, n = [], 0
        while n <= limit:
            b = os.read(fd, min(1 << 20, limit + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > limit:
            raise SessionError(f"the {what} grew beyond {limit} bytes while being read: not read", file=path)
        return b"".join(chunks)
    except OSError as exc:
        raise SessionError(f"cannot read the {what}: {exc.strerror or exc}", file=path) from None
    finally:
        os.close(fd)


def _png_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR, or None when ``data`` is not a PNG."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or len(data) < 24 or data[12:16] != b"IHDR":
        return None
    return struct.unpack(">II", data[16:24])


def read_frame(path: Path) -> np.ndarray:
    """Read a single-channel PNG/TIFF frame as uint8/uint16; SessionError if it is not one (or
    not a regular file, or larger than :data:`MAX_FRAME_BYTES` / :data:`MAX_FRAME_PIXELS`)."""
    import cv2

    path = Path(path)
    data = read_regular(path, MAX_FRAME_BYTES, "frame file")
    size = _png_size(data)
    if size is not None and size[0] * size[1] > MAX_FRAME_PIXELS:
        raise SessionError(f"the PNG says {size[0]} x {size[1]} pixels, more than a frame may have "
                           f"({MAX_FRAME_PIXELS}): not decoded", file=path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise SessionError("not a readable image", file=path)
    if img.ndim != 2:
        raise SessionError(f"expected a single-channel frame, got shape {img.shape}", file=path)
    if img.dtype not in (np.uint8, np.uint16):
        raise SessionError(f"expected 8- or 16-bit pixels, got {img.dtype}", file=path)
    return img


def resolve_inside(folder: Path, rel, *, file=None, line: int | None = None, field: str | None = None) -> Path:
    """The file ``rel`` names in ``folder``, resolved (symbolic links followed) and checked to be
    inside it; SessionError naming ``file``, ``line`` and ``field`` otherwise."""
    problem = path_problem(rel)
    if problem:
        raise SessionError(problem, file=file, line=line, field=field)
    root = Path(folder).resolve()
    full = (root / rel).resolve()
    if full != root and root not in full.parents:
        raise SessionError(f"{rel!r} is a symbolic link that leads outside the session folder (to {full})",
                           file=file, line=line, field=field)
    return full


def _check_meta(meta: dict, path: Path) -> None:
    """session.json's docs/formats.md objects: ``device`` a relative path (or null), ``site``
    {lat_deg, lon_deg, height_m, dov_arcsec}, ``reference`` {azimuth_deg, kind}; SessionError
    naming the field."""
    def fail(fieldname, msg):
        raise SessionError(msg, file=path, field=fieldname)

    dev = meta.get("device")
    if dev is not None and path_problem(dev):
        fail("device", path_problem(dev) + "; pass the device file with --device")
    site = meta.get("site")
    if site is not None:
        if not isinstance(site, dict):
            fail("site", f"expected an object {{lat_deg, lon_deg, height_m}}, got {site!r}")
        for key, lo, hi in (("lat_deg", -90.0, 90.0), ("lon_deg", -360.0, 360.0)):
            if not (_finite(site.get(key)) and lo <= site[key] <= hi):
                fail(f"site.{key}", f"expected a number in [{lo:g}, {hi:g}] (deg), got {site.get(key)!r}")
        if site.get("height_m") is not None and not (_finite(site["height_m"]) and abs(site["height_m"]) < 1e5):
            fail("site.height_m", f"expected a number (m), got {site['height_m']!r}")
        dov = site.get("dov_arcsec")
        if dov is not None and not (isinstance(dov, list) and len(dov) == 2
                                    and all(_finite(x) and abs(x) <= 3600.0 for x in dov)):
            fail("site.dov_arcsec", f"expected [xi, eta], two numbers in [-3600, 3600] (arcsec), got {dov!r}")
    ref = meta.get("reference")
    if ref is not None:
        if not isinstance(ref, dict):
            fail("reference", f"expected an object {{azimuth_deg}}, got {ref!r}")
        if ref.get("azimuth_deg") is not None and not _finite(ref["azimuth_deg"]):
            fail("reference.azimuth_deg", f"expected a number (deg), got {ref['azimuth_deg']!r}")
        if ref.get("kind", "geodetic") not in ("geodetic", "astronomic"):
            fail("reference.kind", f"expected 'geodetic' or 'astronomic', got {ref.get('kind')!r}")
    for key in ("field", "truth"):
        if meta.get(key) is not None and not isinstance(meta[key], dict):
            fail(key, f"expected an object, got {type(meta[key]).__name__}")
    result = (meta.get("field") or {}).get("result")
    if result is not None and not isinstance(result, dict):
        fail("field.result", f"expected an object, got {type(result).__name__}")


def json_lines(path) -> Iterator[tuple[int, str, str]]:
    """The lines of a JSON-lines file, read in bounded pieces: (line number, text, "") for each
    non-blank line (the last one may lack its newline), or (line number, "", why) for a line
    that is longer than :data:`MAX_LINE_BYTES` (the rest of it is skipped) or not UTF-8."""
    with open(path, "rb") as f:
        lineno = 0
        while True:
            data = f.readline(MAX_LINE_BYTES + 1)
            if not data:
                return
            lineno += 1
            if len(data) > MAX_LINE_BYTES:
                while data and not data.endswith(b"\n"):  # skip the rest of the over-long line
                    data = f.readline(1 << 20)
                yield lineno, "", f"line longer than {MAX_LINE_BYTES} bytes: not read"
                continue
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as exc:
                yield lineno, "", f"not UTF-8 text (byte 0x{data[exc.start]:02x} at column {exc.start + 1})"
                continue
            if text.strip():
                yield lineno, text, ""


def read_json_file(path: Path, limit: int = MAX_JSON_BYTES, what: str = "JSON file"):
    """A JSON document from a regular file of at most ``limit`` bytes; SessionError naming the
    file (and line) when it is not one or not UTF-8 JSON."""
    data = read_regular(path, limit, what)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionError(f"not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})", file=path) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise SessionError(f"not valid JSON ({exc.msg})", file=path, line=exc.lineno) from None
    except RecursionError:
        raise SessionError("not valid JSON (nested too deeply)", file=path) from None


class Session:
    """A session folder opened for reading (confined to the folder: see the module docs)."""

    def __init__(self, folder):
        self.folder = Path(folder)
        meta_path = self.folder / SESSION_JSON
        if not self.folder.is_dir():
            raise SessionError("not a session folder (no such directory)", file=self.folder)
        if not meta_path.exists():
            raise SessionError("missing session.json", file=self.folder)
        self.meta = read_json_file(meta_path, what="session.json")
        if not isinstance(self.meta, dict):
            raise SessionError("expected a JSON object", file=meta_path)
        _check_meta(self.meta, meta_path)
        self.truth = self.meta.pop("truth", None)
        self._stamps: tuple = (None, {})  # the last stamps file read and its rebuilt frames

    @property
    def site(self) -> dict | None:
        return self.meta.get("site")

    @property
    def reference(self) -> dict | None:
        return self.meta.get("reference")

    def resolve(self, rel, *, line: int | None = None, field: str | None = None) -> Path:
        """The file a session names by ``rel``, inside the folder (:func:`resolve_inside`); errors
        name samples.jsonl and the line when ``line`` is given, else session.json."""
        where = self.folder / (SAMPLES if line is not None else SESSION_JSON)
        return resolve_inside(self.folder, rel, file=where, line=line, field=field)

    def device_path(self) -> Path | None:
        rel = self.meta.get("device")
        return None if rel is None else self.resolve(rel, field="device")

    def device(self) -> Device:
        path = self.device_path()
        if path is None:
            raise SessionError("session.json names no device file; pass --device", file=self.folder / SESSION_JSON,
                               field="device")
        read_regular(path, MAX_DEVICE_BYTES, "device file")  # a FIFO or /dev/zero is refused, not read
        return load_device(path)

    def samples(self) -> Iterator[SampleLine]:
        """Every line of samples.jsonl, in order; malformed lines carry their errors, and a line
        that cannot be used at all its ``refused`` reason (a later line that repeats a sample
        number is refused: the first one counts)."""
        path = self.folder / SAMPLES
        if not path.exists():
            return
        if not path.is_file():  # a FIFO or a device would block or never end: refused
            raise SessionError("samples.jsonl is not a regular file: not read", file=path)
        resolve_inside(self.folder, SAMPLES, file=path)  # a symbolic link out of the folder: refused
        seen: dict[int, int] = {}
        for lineno, text, problem in json_lines(path):
            where = f"{path}:{lineno}"
            if problem:
                yield _refused(where, lineno, problem)
                continue
            s = _sample_from_line(text, lineno, path)
            if not text.endswith("\n") and s.errors:
                # the last line of a killed run may be cut short: report, don't guess
                s.errors.append(f"{where}: line is incomplete (the run was cut short)")
            if s.sample >= 0:
                if s.sample in seen:
                    msg = (f"{where}: field 'sample': sample number {s.sample} again (first on line "
                           f"{seen[s.sample]}): this line is not used")
                    s.errors.append(msg)
                    s.refused = "; ".join(x for x in (s.refused, msg) if x)
                else:
                    seen[s.sample] = lineno
            yield s

    def frame(self, sample: SampleLine, camera: str) -> np.ndarray:
        """The frame of ``camera`` in ``sample``; SessionError naming the file if absent or bad,
        or the line and field when the line's path or time stamp for it cannot be used."""
        if camera in sample.frame_problems:
            raise SessionError(sample.frame_problems[camera])
        rel = sample.frames.get(camera)
        if rel is None:
            policy = self.frame_policy
            kept = (f" (this session keeps no frames: session.json field.frames is {policy!r}; its live fix "
                    "is in fixes.jsonl)" if policy == "none" else "")
            raise SessionError(f"sample {sample.sample} has no frame for camera '{camera}'{kept}",
                               file=self.folder / SAMPLES, line=sample.line, field=f"frames.{camera}")
        path = self.resolve(rel, line=sample.line, field=f"frames.{camera}")
        if path.suffix.lower() == ".fits":  # the stamps policy: the frame rebuilt from its stamps
            from hil.stamps import frames_from_stamps

            if self._stamps[0] != path:  # one file holds every camera: rebuilt once
                self._stamps = (path, frames_from_stamps(read_regular(path, MAX_FRAME_BYTES, "stamps file"), path))
            if camera not in self._stamps[1]:
                raise SessionError(f"the stamps file has no camera '{camera}'", file=path)
            return self._stamps[1][camera]
        return read_frame(path)

    @property
    def frame_policy(self) -> str:
        """The frame-retention policy the session was recorded with (session.json
        ``field.frames``: "full", "stamps" or "none"; "full" when absent)."""
        return str((self.meta.get("field") or {}).get("frames", "full"))


class SessionWriter:
    """Write a session folder sample by sample.

    With ``frame_workers = 0`` every line is on disk when :meth:`append` returns. With worker
    threads (PNG encoding releases the GIL) the frames are encoded in the background and each
    line is written, in order, as soon as all its frames are on disk; :meth:`flush` and
    :meth:`close` wait for them. Either way a line is never on disk before its frames.

    A device file given as ``device_file`` is copied into the folder as ``device.toml`` (so the
    session stands alone and its paths stay inside it; session.json's ``device_source`` says
    where it came from). ``resume``: append to the session already in the folder (its
    session.json is kept). A write that fails raises WriteError and leaves no partial line.
    """

    def __init__(self, folder, device: Device | None = None, device_file=None, site=None, reference=None,
                 truth=None, extra: dict | None = None, overwrite: bool = False, frame_workers: int = 0,
                 png_mode: str = "rle", resume: bool = False):
        self.folder = Path(folder)
        if (self.folder / SAMPLES).exists() and not (overwrite or resume):
            raise SessionError("already holds a session (samples.jsonl exists); choose another --out",
                               file=self.folder)
        try:
            (self.folder / FRAMES).mkdir(parents=True, exist_ok=True)
            probe = self.folder / ".write-test"
            probe.write_bytes(b"ok")
            probe.unlink()
        except OSError as exc:
            raise SessionError(f"output folder is not writable: {exc.strerror or exc}", file=self.folder) from None
        if resume:
            self.meta = read_json_file(self.folder / SESSION_JSON, what="session.json")
            if extra:
                self.meta.update(extra)
        else:
            self.meta = {"device": self._device_rel(device, device_file), "created_utc": utc_now_iso(),
                         "format": "celestial-hil session 1"}
            if device is None and device_file is not None:
                self.meta["device_source"] = str(device_file)
            if site is not None:
                self.meta["site"] = site
            if reference is not None:
                self.meta["reference"] = reference
            if extra:
                self.meta.update(extra)
            if truth is not None:
                self.meta["truth"] = truth
            write_json_atomic(self.folder / SESSION_JSON, self.meta)
        self._lines = JsonLines(self.folder / SAMPLES, append=resume or not overwrite)
        self.count = 0
        self.png_mode = png_mode
        self._pending: deque = deque()
        self._pool = ThreadPoolExecutor(frame_workers, thread_name_prefix="png") if frame_workers > 0 else None

    def _device_rel(self, device: Device | None, device_file) -> str | None:
        """Write the device into the folder (saved, or the file copied byte for byte)."""
        dest = self.folder / DEVICE_TOML
        try:
            if device is not None:
                save_device(device, dest)
            elif device_file is not None:
                src = Path(device_file)
                if not (dest.exists() and os.path.samefile(src, dest)):
                    write_atomic(dest, read_regular(src, MAX_DEVICE_BYTES, "device file"), "could not copy the device file")
            else:
                return None
            fit = None if device_file is None else Path(device_file).with_name(Path(device_file).stem + ".fit.json")
            if fit is not None and fit.is_file():  # the calibration's covariance, for the result's 1-sigma
                write_atomic(self.folder / "device.fit.json", read_regular(fit, 1 << 30, "calibration fit archive"),
                             "could not copy the calibration fit archive")
        except OSError as exc:
            raise exc if isinstance(exc, WriteError) else WriteError("could not write the device file", dest, exc) from None
        return DEVICE_TOML

    def update_meta(self, **fields) -> None:
        """Add or replace keys of session.json (written atomically; WriteError)."""
        self.meta.update(fields)
        write_json_atomic(self.folder / SESSION_JSON, self.meta)

    def frame_path(self, sample: int, camera: str) -> str:
        return f"{FRAMES}/{sample:06d}_{camera}.png"

    def append(self, line: dict, frames: dict[str, np.ndarray | None] | None = None) -> None:
        """Write the sample's frames, then its line (flushed and fsynced); WriteError."""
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
        while self._pending:
            line, jobs = self._pending[0]
            if not wait and not all(j.done() for j in jobs):
                break
            for j in jobs:
                j.result()  # a frame that failed to write raises here (WriteError)
            self._pending.popleft()
            self.write_line(line)

    def write_line(self, line: dict) -> None:
        """Append one line to samples.jsonl (:class:`JsonLines`: fsynced, no half line on a
        failure, WriteError)."""
        self._lines.write(line, what=f"could not write the line of sample {line.get('sample')}")
        self.count += 1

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


class JsonLines:
    """An append-only JSON-lines file (samples.jsonl, fixes.jsonl) written without a buffer:
    each :meth:`write` is one complete line in the file when it returns (fsynced every
    ``sync_every`` lines; 1: every line). A write that fails (disk full, I/O error) cuts the
    file back to its last whole line and raises WriteError, so no half line stays behind and
    nothing half-written is retried later."""

    def __init__(self, path, append: bool = True, sync_every: int = 1):
        self.path = Path(path)
        self.sync_every = max(int(sync_every), 1)
        self.n = 0
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
                               | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as exc:
            raise WriteError("could not open for writing", self.path, exc) from None
        self.closed = False

    def write(self, obj, what: str = "could not write the line") -> None:
        data = (dumps_line(obj) + "\n").encode("utf-8")
        try:
            start = os.lseek(self._fd, 0, os.SEEK_END)
        except OSError as exc:
            raise WriteError(what, self.path, exc) from None
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._fd, view):]
            self.n += 1
            if self.n % self.sync_every == 0:
                os.fsync(self._fd)
        except OSError as exc:
            try:
                os.ftruncate(self._fd, start)
            except OSError:
                pass
            raise WriteError(what, self.path, exc) from None

    def sync(self) -> None:
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise WriteError("could not sync", self.path, exc) from None

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise WriteError("could not sync", self.path, exc) from None
        finally:
            os.close(self._fd)
