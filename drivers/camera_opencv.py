"""OpenCV ``VideoCapture`` camera: UVC cameras through V4L2 (or any OpenCV backend), video files.

The source is a device index (``"0"``), a device path (``/dev/video0``) or a local video file. A
URL (``rtsp://``, ``http://``, any ``scheme:``) is refused unless ``allow_url`` is set: OpenCV's
FFMPEG backend would fetch it over the network.

What OpenCV's V4L2 backend does (``modules/videoio/src/cap_v4l.cpp``), and what the driver does
about it:

* **Stale frames.** The driver queues ``DEFAULT_V4L_BUFFERS`` = 4 buffers and keeps streaming;
  ``grab()`` dequeues the *oldest* filled one, so a frame read after a trigger may have been
  exposed long before it. The driver asks for ``buffer_size`` buffers (``CAP_PROP_BUFFERSIZE``,
  1..10 in cap_v4l.cpp; default 1) and :meth:`OpenCVCamera.read_frame` returns the first frame
  whose exposure *started* after :meth:`~OpenCVCamera.trigger`, dropping older ones.
* **Time stamps.** ``CAP_PROP_POS_MSEC`` is the dequeued buffer's ``timestamp`` (ms; 0 before the
  first frame). The kernel stamps UVC buffers with CLOCK_MONOTONIC when the frame's first packet
  arrives (uvcvideo; the same clock as Python's ``time.monotonic()``), i.e. about when the
  exposure ends for a global-shutter sensor. With ``timestamp = "driver"`` (default for devices)
  the frame's mid-exposure is that stamp minus ``latency_s`` minus half the exposure, turned into
  UTC through a (monotonic, UTC) reference pair; a stamp that is not on the monotonic clock (more
  than 10 s off) falls back to the host clock at arrival (the metadata says which).
* **16 bits.** With the default ``CAP_PROP_CONVERT_RGB`` on, a ``Y16`` frame is converted to
  8-bit BGR (``convertTo(..., 1.0/256)`` then ``GRAY2BGR``): the low byte is lost. For a 16-bit
  ``pixel_format`` ("Y16 ") the driver switches ``CONVERT_RGB`` off and reinterprets the raw
  buffer (little-endian 16-bit words) as a (height, width) uint16 image.
* **Frame rate.** ``fps`` is set with ``CAP_PROP_FPS`` (``VIDIOC_S_PARM``) and read back.

Manual exposure where the backend supports it: ``CAP_PROP_AUTO_EXPOSURE`` set to the backend's
"manual" value and ``CAP_PROP_EXPOSURE`` in the backend's unit (:data:`EXPOSURE_UNITS`: V4L2
``exposure_absolute`` in 100 us steps; DirectShow/MSMF log2 seconds). ``manual_exposure``:
True -- DeviceFault if the backend refuses; False -- leave the camera alone and stamp frames with
the nominal exposure; None (default) -- try, and fall back to the nominal exposure (the frame's
metadata says which). Every grab runs in a worker thread bounded by the call's timeout.
"""

from __future__ import annotations

import concurrent.futures
import math
import re
import time
from datetime import datetime, timedelta
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.base import Camera, DeviceFault, DeviceTimeout, Frame, NotConnected, ProtocolError, register_driver
from drivers.config import camera_options, config_fail, device_resolution
from drivers.timebase import monotonic_to_utc
from hil.timescale import utc_now

__all__ = ["OpenCVCamera", "to_mono", "raw16_to_mono", "exposure_to_backend", "exposure_from_backend",
           "EXPOSURE_UNITS", "mid_exposure_utc", "is_url", "fourcc_code"]

#: backend name -> (value of CAP_PROP_AUTO_EXPOSURE meaning manual, the unit of CAP_PROP_EXPOSURE)
EXPOSURE_UNITS = {"V4L2": (1.0, "100us"), "DSHOW": (0.25, "log2s"), "MSMF": (0.25, "log2s")}
#: 16-bit V4L2 pixel formats (fourcc) delivered raw with CONVERT_RGB off.
RAW16_FORMATS = ("Y16 ", "Y10 ", "Y12 ")
_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.\-]+:")  # a scheme of 2+ characters (not a Windows drive "C:")
_MONOTONIC_SLACK_S = 10.0


def is_url(source) -> bool:
    """True when ``source`` names a URL (``rtsp://...``, ``http:...``) rather than a device or file."""
    return isinstance(source, str) and bool(_URL.match(source.strip()))


def fourcc_code(text: str) -> int:
    """The CAP_PROP_FOURCC value of a 4-character code (``"Y16 "``); ValueError otherwise."""
    if not isinstance(text, str) or len(text) != 4 or not text.isascii():
        raise ValueError(f"pixel_format must be a 4-character code like 'Y16 ' or 'GREY', got {text!r}")
    return sum(ord(c) << (8 * i) for i, c in enumerate(text))


def exposure_to_backend(seconds: float, unit: str) -> float:
    """The CAP_PROP_EXPOSURE value for ``seconds`` in a backend's unit ("100us" or "log2s")."""
    if unit == "100us":
        return round(seconds / 100e-6)
    if unit == "log2s":
        return round(math.log2(seconds))
    raise ValueError(f"unknown exposure unit {unit!r} (known: 100us, log2s)")


def exposure_from_backend(value: float, unit: str) -> float:
    """Seconds from a backend's CAP_PROP_EXPOSURE value (inverse of :func:`exposure_to_backend`)."""
    if unit == "100us":
        return float(value) * 100e-6
    if unit == "log2s":
        return 2.0 ** float(value)
    raise ValueError(f"unknown exposure unit {unit!r} (known: 100us, log2s)")


def to_mono(image: np.ndarray) -> np.ndarray:
    """One channel of a frame: 2-D as is; (H, W, 1) squeezed; (H, W, 3) BGR or (H, W, 4) BGRA to
    grey (ITU-R BT.601 weights, as cv2.COLOR_BGR2GRAY). ValueError for anything else."""
    import cv2

    if not isinstance(image, np.ndarray) or image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"frame must be a uint8 or uint16 array, got {getattr(image, 'dtype', type(image))}")
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0]
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"cannot make a mono frame of shape {image.shape}")


def raw16_to_mono(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """A (height, width) uint16 image from what OpenCV returns for a 16-bit format with
    CONVERT_RGB off: already (height, width) uint16, or the raw buffer's bytes in any uint8 shape
    (little-endian words, cap_v4l.cpp copies ``bytesused`` bytes). ValueError for a size that
    does not fit."""
    img = np.asarray(image)
    if img.dtype == np.uint16 and img.shape[:2] == (height, width):
        return img.reshape(height, width)
    raw = np.ascontiguousarray(img).view(np.uint8).ravel()
    if raw.size < 2 * width * height:
        raise ValueError(f"raw 16-bit frame of {raw.size} bytes, expected {2 * width * height} for {width}x{height}")
    return raw[: 2 * width * height].view("<u2").reshape(height, width).astype(np.uint16)


def mid_exposure_utc(arrival_utc: datetime, exposure_s: float, latency_s: float = 0.0) -> datetime:
    """Mid-point of an exposure that ended ``latency_s`` before the frame arrived at ``arrival_utc``."""
    return arrival_utc - timedelta(seconds=latency_s + 0.5 * exposure_s)


def _parse_source(source):
    if isinstance(source, int):
        return source
    text = str(source).strip()
    return int(text) if text.isdigit() else text


class OpenCVCamera(Camera):
    """A camera read through ``cv2.VideoCapture``.

    source: device index, device path or a local video file (a URL only with ``allow_url``).
    backend: OpenCV API name ("ANY", "V4L2", "FFMPEG", "DSHOW", "MSMF", ...). resolution:
    (width, height) to request, or None. exposure_s / gain: initial settings (gain is written to
    CAP_PROP_GAIN as ``gain * gain_unit``). bit_depth: ADC bits of 16-bit frames (8 for 8-bit
    ones). loop: a video file starts over at its end (else DeviceFault). fps: frame rate to set
    (None: leave). buffer_size: V4L2 buffers to ask for (default 1 for devices). pixel_format:
    fourcc to request ("Y16 " reads raw 16-bit). timestamp: "driver" (the buffer's stamp; default
    for devices) or "host" (arrival on the host clock; files). latency_s: from the end of the
    exposure to the stamp (driver) or the arrival (host). clock: host UTC now; monotonic: host
    monotonic s; capture_factory: (source, api) -> a VideoCapture-like object (tests).
    """

    def __init__(self, name: str, source, *, backend: str = "ANY", resolution: tuple[int, int] | None = None,
                 exposure_s: float = 0.1, gain: float = 1.0, manual_exposure: bool | None = None,
                 gain_unit: float = 1.0, latency_s: float = 0.0, bit_depth: int | None = None, loop: bool = False,
                 fps: float | None = None, buffer_size: int | None = None, pixel_format: str | None = None,
                 timestamp: str | None = None, allow_url: bool = False,
                 clock: Callable[[], datetime] = utc_now, monotonic: Callable[[], float] = time.monotonic,
                 capture_factory: Callable | None = None):
        import cv2

        super().__init__(name, str(source))
        api = getattr(cv2, f"CAP_{backend.upper()}", None)
        if api is None:
            raise ValueError(f"{name}: unknown OpenCV backend {backend!r} (e.g. ANY, V4L2, FFMPEG, DSHOW, MSMF)")
        if is_url(str(source)) and not allow_url:
            raise ValueError(f"{name}: port {source!r} is a URL; OpenCV would fetch it over the network. Give a "
                             f"device (/dev/videoN, an index) or a local file, or set allow_url = true")
        if resolution is not None and (len(resolution) != 2 or any(int(r) < 1 for r in resolution)):
            raise ValueError(f"{name}: resolution must be (width, height) in pixels, got {resolution!r}")
        if manual_exposure not in (None, True, False):
            raise ValueError(f"{name}: manual_exposure must be True, False or None, got {manual_exposure!r}")
        if not (math.isfinite(latency_s) and latency_s >= 0):
            raise ValueError(f"{name}: latency_s must be >= 0 s, got {latency_s!r}")
        if bit_depth is not None and bit_depth not in range(8, 17):
            raise ValueError(f"{name}: bit_depth must be 8..16, got {bit_depth!r}")
        if fps is not None and not (isinstance(fps, (int, float)) and 0.1 <= fps <= 1000):
            raise ValueError(f"{name}: fps must be in [0.1, 1000] Hz, got {fps!r}")
        if buffer_size is not None and (isinstance(buffer_size, bool) or buffer_size not in range(1, 11)):
            raise ValueError(f"{name}: buffer_size must be 1..10 (cap_v4l.cpp), got {buffer_size!r}")
        if pixel_format is not None:
            fourcc_code(pixel_format)
        if timestamp not in (None, "driver", "host"):
            raise ValueError(f"{name}: timestamp must be 'driver' or 'host', got {timestamp!r}")
        self.source = _parse_source(source)
        self.is_file = isinstance(self.source, str) and Path(self.source).is_file()
        self.api = api
        self.requested_resolution = None if resolution is None else (int(resolution[0]), int(resolution[1]))
        self._exposure = self._check_range(exposure_s, self.exposure_range_s, f"{name}: exposure", "s")
        self._gain = self._check_range(gain, self.gain_range, f"{name}: gain", "")
        self.manual_exposure = manual_exposure
        self.gain_unit = float(gain_unit)
        self.latency_s = float(latency_s)
        self.bit_depth = bit_depth
        self.loop = bool(loop)
        self.fps = None if fps is None else float(fps)
        self.buffer_size = (None if self.is_file else 1) if buffer_size is None else int(buffer_size)
        self.pixel_format = pixel_format
        self.raw16 = pixel_format in RAW16_FORMATS
        self.timestamp = timestamp or ("host" if self.is_file else "driver")
        self.clock = clock
        self.monotonic = monotonic
        self.capture_factory = capture_factory or (lambda src, api_: cv2.VideoCapture(src, api_))
        self.exposure_source = "nominal"
        self.accepted: dict = {}
        self._cap = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._t_trigger: float | None = None
        self._count = 0
        self._resolution: tuple[int, int] | None = None

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._cap is not None

    def connect(self, timeout_s: float = 5.0) -> None:
        """Open the source; apply resolution, pixel format, raw mode, buffers, frame rate,
        exposure and gain (what the backend accepted is in ``accepted``). NotConnected naming the
        source."""
        if self._cap is not None:
            return
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"cam-{self.name}")
        try:
            cap = self._in_worker(lambda: self.capture_factory(self.source, self.api), timeout_s, "open")
        except DeviceTimeout:
            self._shutdown()
            raise
        if cap is None or not cap.isOpened():
            self._shutdown()
            raise self._error(NotConnected, "cannot open the video source (check `port`: a device index, "
                                            "/dev/videoN or a video file; and the backend)")
        self._cap = cap
        try:
            self._configure(cap)
            self._apply_exposure(self._exposure)
            self._apply_gain(self._gain)
        except Exception:
            self.close()
            raise

    def _configure(self, cap) -> None:
        import cv2

        acc = self.accepted = {}
        if self.pixel_format is not None:
            acc["pixel_format"] = bool(cap.set(cv2.CAP_PROP_FOURCC, fourcc_code(self.pixel_format)))
        if self.requested_resolution is not None:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.requested_resolution[0])
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.requested_resolution[1])
        if self.raw16:
            acc["convert_rgb_off"] = bool(cap.set(cv2.CAP_PROP_CONVERT_RGB, 0))
            if not acc["convert_rgb_off"]:
                raise self._error(DeviceFault, f"backend {self.backend or '?'} keeps CONVERT_RGB on: {self.pixel_format!r} "
                                               f"frames would arrive as 8 bits")
        if self.buffer_size is not None:
            acc["buffer_size"] = bool(cap.set(cv2.CAP_PROP_BUFFERSIZE, self.buffer_size))
        if self.fps is not None:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
            got = cap.get(cv2.CAP_PROP_FPS)
            acc["fps"] = float(got) if got and got > 0 else None
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._resolution = (w, h) if w > 0 and h > 0 else self.requested_resolution

    def close(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:  # a dead capture may fail to release; it is gone either way
                pass
        self._shutdown()
        self._t_trigger = None

    def _shutdown(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    def _in_worker(self, fn, timeout_s: float, what: str):
        """Run ``fn`` in the camera's worker thread; DeviceTimeout after ``timeout_s``."""
        if self._pool is None:
            raise self._error(NotConnected, "not connected (call connect())")
        fut = self._pool.submit(fn)
        try:
            return fut.result(timeout=max(timeout_s, 1e-3))
        except concurrent.futures.TimeoutError:
            raise self._error(DeviceTimeout, f"{what}: no answer within {timeout_s} s") from None

    def _require_open(self):
        if self._cap is None:
            raise self._error(NotConnected, "not connected (call connect())")
        return self._cap

    @property
    def backend(self) -> str:
        """Name of the OpenCV backend in use (e.g. V4L2, FFMPEG), '' when closed."""
        if self._cap is None:
            return ""
        try:
            return self._cap.getBackendName()
        except Exception:  # a capture without a backend name (e.g. a stand-in)
            return ""

    # -------------------------------------------------------------------- settings
    @property
    def resolution(self) -> tuple[int, int]:
        if self._resolution is None:
            raise self._error(NotConnected, "resolution unknown until connected")
        return self._resolution

    def set_exposure(self, seconds: float) -> None:
        value = self._check_range(seconds, self.exposure_range_s, f"{self.name}: exposure", "s")
        self._require_open()
        self._apply_exposure(value)

    def set_gain(self, gain: float) -> None:
        value = self._check_range(gain, self.gain_range, f"{self.name}: gain", "")
        self._require_open()
        self._apply_gain(value)

    def _refused(self, what: str) -> None:
        if self.manual_exposure:
            raise self._error(DeviceFault, f"backend {self.backend or '?'} does not accept manual {what} "
                                           f"(set manual_exposure = false to use nominal values)")

    def _apply_exposure(self, seconds: float) -> None:
        import cv2

        self._exposure = seconds
        self.exposure_source = "nominal"
        if self.manual_exposure is False:
            return
        units = EXPOSURE_UNITS.get(self.backend)
        cap = self._cap
        if units is None:
            return self._refused("exposure")
        manual, unit = units
        if not (cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, manual) and cap.set(cv2.CAP_PROP_EXPOSURE,
                                                                          exposure_to_backend(seconds, unit))):
            return self._refused("exposure")
        got = cap.get(cv2.CAP_PROP_EXPOSURE)
        if got > 0 or unit == "log2s":
            self._exposure = exposure_from_backend(got, unit)
            self.exposure_source = "camera"

    def _apply_gain(self, gain: float) -> None:
        import cv2

        self._gain = gain
        if self.manual_exposure is False:
            return
        if EXPOSURE_UNITS.get(self.backend) is None or not self._cap.set(cv2.CAP_PROP_GAIN, gain * self.gain_unit):
            self._refused("gain")

    # ---------------------------------------------------------------------- frames
    def trigger(self) -> None:
        """Note the host monotonic time: the next frame whose exposure starts after it is this
        trigger's (older, buffered frames are dropped by :meth:`read_frame`)."""
        self._require_open()
        self._t_trigger = self.monotonic()

    def _stamp(self, cap, arrival_mono: float, arrival_utc: datetime, ref) -> tuple[float, datetime, str]:
        """(monotonic s of the exposure's start, UTC of its middle, where the stamp came from)."""
        import cv2

        if self.timestamp == "driver":
            ms = cap.get(cv2.CAP_PROP_POS_MSEC)
            if ms and ms > 0 and abs(ms / 1e3 - arrival_mono) <= _MONOTONIC_SLACK_S:
                end = ms / 1e3 - self.latency_s
                return end - self._exposure, monotonic_to_utc(end - 0.5 * self._exposure, ref), "driver"
        end = arrival_mono - self.latency_s
        return end - self._exposure, mid_exposure_utc(arrival_utc, self._exposure, self.latency_s), "host"

    def _grab(self, cap, timeout_s: float):
        ok, image = self._in_worker(cap.read, timeout_s, "read_frame")
        if not ok and self.is_file and self.loop:
            import cv2

            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, image = self._in_worker(cap.read, timeout_s, "read_frame")
        return ok, image

    def read_frame(self, timeout_s: float = 5.0) -> Frame:
        """The first frame exposed after the last trigger, as a mono Frame stamped at its
        mid-exposure. DeviceTimeout if none arrives within ``timeout_s`` or nothing was
        triggered; DeviceFault at the end of a video file (unless ``loop``) or when the camera
        delivers nothing; ProtocolError for a frame that cannot be made mono."""
        cap = self._require_open()
        if self._t_trigger is None:
            raise self._error(DeviceTimeout, "read_frame() without trigger()")
        t_trigger, self._t_trigger = self._t_trigger, None
        deadline = self.monotonic() + timeout_s
        dropped = 0
        remaining = timeout_s
        while True:
            ok, image = self._grab(cap, remaining)
            arrival_mono, arrival_utc = self.monotonic(), self.clock()
            if not ok or image is None:
                what = "end of the video file" if self.is_file else "the camera delivered no frame"
                raise self._error(DeviceFault, f"no frame: {what}")
            start, mid_utc, source = self._stamp(cap, arrival_mono, arrival_utc, (arrival_mono, arrival_utc))
            if self.is_file or start >= t_trigger:
                break
            dropped += 1  # exposed before the trigger: a buffered frame
            remaining = deadline - self.monotonic()
            if remaining <= 0:
                raise self._error(DeviceTimeout, f"no frame exposed after the trigger within {timeout_s} s "
                                                 f"({dropped} older frames dropped)")
        try:
            if self.raw16:
                w, h = self.resolution
                mono = raw16_to_mono(image, w, h)
            else:
                mono = np.ascontiguousarray(to_mono(image))
        except ValueError as exc:
            raise self._error(ProtocolError, str(exc)) from None
        self._count += 1
        depth = self.bit_depth or (8 if mono.dtype == np.uint8 else 16)
        return Frame(self.name, mono, mid_utc, self._exposure, gain=self._gain, bit_depth=depth,
                     metadata={"frame": self._count, "backend": self.backend, "exposure_source": self.exposure_source,
                               "arrival_utc": arrival_utc.isoformat(), "timestamp_source": source,
                               "dropped_before_trigger": dropped})


@register_driver("opencv_camera")
def _factory(name: str, config: dict, device=None) -> OpenCVCamera:
    """Driver ``opencv_camera``: ``port`` is the device index, /dev/videoN or a local video file
    (a URL only with ``allow_url = true``); ``mode`` the OpenCV backend (default ANY); ``fps``,
    ``buffer_size``, ``pixel_format`` ("Y16 " for raw 16-bit), ``exposure_s``; the resolution
    requested is the device file's for the camera of the same name."""
    allow = config.get("allow_url", False)
    if not isinstance(allow, bool):
        raise config_fail(name, "allow_url", f"must be true or false, got {allow!r}")
    if is_url(config["port"]) and not allow:
        raise config_fail(name, "port", f"{config['port']!r} is a URL, which OpenCV would fetch over the network; "
                                        f"give a device or a local file, or set allow_url = true")
    kw = camera_options(name, config, {"fps": 10.0, "exposure_s": 0.1}, ("buffer_size", "pixel_format"))
    return OpenCVCamera(name, config["port"], backend=str(config.get("mode", "ANY")),
                        resolution=device_resolution(device, name), allow_url=allow, **kw)

