"""DepthAI (Luxonis OAK) camera, DepthAI v3 API: one OAK device per camera, chosen by its id.

``depthai`` is optional (``pip install depthai``; the suite's extra "oak"); without it
:meth:`DepthAICamera.connect` raises NotConnected saying so, and everything host-side here
(configuration checks, time stamps, frame conversion) still works.

Pipeline (v3): ``dai.Device(dai.DeviceInfo(device_id))`` -> ``dai.Pipeline(device)`` ->
``pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.<socket>)`` (the socket is per camera:
:data:`SOCKET_HINT`; the connect checks it against ``getConnectedCameraFeatures()``) ->
``requestOutput((w, h), type=dai.ImgFrame.Type.GRAY8, fps=fps).createOutputQueue(...)``; manual
exposure and ISO through ``initialControl.setManualExposure(us, iso)`` and, at run time, a
``dai.CameraControl`` sent on ``inputControl.createInputQueue()``.

Time stamps. ``ImgFrame.getTimestamp(dai.CameraExposureOffset.MIDDLE)`` is the mid-point of the
exposure on the host's steady clock (``dai::Clock::now()``, i.e. ``std::chrono::steady_clock``,
CLOCK_MONOTONIC on Linux: the same clock as Python's ``time.monotonic()``), synchronised to the
device by DepthAI. It becomes UTC through a (monotonic, UTC) reference pair read together on the
host: ``utc = ref_utc + (t_mono - ref_mono)`` (:func:`monotonic_to_utc`). Libraries without the
offset argument give the end of the exposure; the middle is then ``end - exposure / 2``.
The exposure (``getExposureTime``) and ISO (``getSensitivity``) each frame reports go into the
Frame (``exposure_s``; ``gain = ISO / 100``; ``metadata``).

Triggering: the sensor streams at ``fps``; :meth:`trigger` notes the host time and
:meth:`read_frame` returns the first frame whose exposure started after it.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from typing import Callable

import numpy as np

from drivers.base import Camera, DeviceFault, DeviceTimeout, Frame, NotConnected, ProtocolError, register_driver
from drivers.config import camera_options, config_fail, device_resolution
from drivers.timebase import host_reference, monotonic_to_utc

__all__ = ["DepthAIConfig", "DepthAICamera", "monotonic_to_utc", "host_reference", "frame_from_image",
           "frame_from_imgframe", "seconds_of", "check_device_id", "ISO_RANGE", "SOCKETS", "import_depthai",
           "SOCKET_HINT", "device_resolution"]

#: Sensitivity range of the OAK global-shutter mono sensors (OV9282 / OV9782), ISO.
ISO_RANGE = (100, 1600)
SOCKETS = tuple(f"CAM_{c}" for c in "ABCDEFGH")
_MXID = re.compile(r"[0-9A-Fa-f]{14,32}\Z")
_IPV4 = re.compile(r"(\d{1,3})\.(\d{1,3})\.(\d{1,3})\.(\d{1,3})\Z")


def import_depthai():
    """The ``depthai`` module, or None when it is not installed."""
    try:
        import depthai
    except ImportError:
        return None
    return depthai


def check_device_id(device_id) -> str:
    """An OAK device id: its MXID / serial (14..32 hex digits) or a PoE device's IPv4 address.
    ValueError saying what is expected otherwise."""
    text = str(device_id).strip() if isinstance(device_id, str) else ""
    m = _IPV4.match(text)
    if _MXID.match(text) or (m and all(int(x) <= 255 for x in m.groups())):
        return text
    raise ValueError(f"OAK device id {device_id!r}: expected the device's MXID (hex, e.g. 14442C10D13EABCE00) "
                     f"or a PoE IPv4 address")


@dataclass(frozen=True)
class DepthAIConfig:
    """What one OAK camera is asked for: device id, board socket, output (width, height) in
    pixels, frame rate (Hz), manual exposure (s, at most one frame period) and ISO."""

    device_id: str
    socket: str = "CAM_A"
    resolution: tuple[int, int] = (1280, 800)
    fps: float = 10.0
    exposure_s: float = 0.01
    iso: int = 100
    queue_size: int = 4

    def __post_init__(self):
        check_device_id(self.device_id)
        if self.socket not in SOCKETS:
            raise ValueError(f"socket {self.socket!r} must be one of {', '.join(SOCKETS)}")
        res = self.resolution
        if (not isinstance(res, (tuple, list)) or len(res) != 2
                or not all(isinstance(r, int) and not isinstance(r, bool) and 16 <= r <= 8192 for r in res)):
            raise ValueError(f"resolution must be (width, height), integers 16..8192 pixels, got {res!r}")
        if not (isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and 0.1 <= self.fps <= 120):
            raise ValueError(f"fps must be in [0.1, 120] Hz, got {self.fps!r}")
        lo, hi = self.exposure_range_s
        if not (isinstance(self.exposure_s, (int, float)) and lo <= self.exposure_s <= hi):
            raise ValueError(f"exposure_s must be in [{lo}, {hi:.6g}] s (1 us to one frame period at {self.fps} Hz), "
                             f"got {self.exposure_s!r}")
        if not (isinstance(self.iso, int) and not isinstance(self.iso, bool) and ISO_RANGE[0] <= self.iso <= ISO_RANGE[1]):
            raise ValueError(f"iso must be an integer in [{ISO_RANGE[0]}, {ISO_RANGE[1]}], got {self.iso!r}")
        if not (isinstance(self.queue_size, int) and 1 <= self.queue_size <= 64):
            raise ValueError(f"queue_size must be 1..64 frames, got {self.queue_size!r}")

    @property
    def exposure_range_s(self) -> tuple[float, float]:
        """(1 us, one frame period) in seconds."""
        return 1e-6, 1.0 / float(self.fps)

    @property
    def exposure_us(self) -> int:
        """The exposure in whole microseconds, as DepthAI takes it."""
        return int(round(self.exposure_s * 1e6))


def seconds_of(value) -> float:
    """Seconds from a ``datetime.timedelta`` (what DepthAI's Python API returns) or a number."""
    if isinstance(value, timedelta):
        return value.total_seconds()
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    raise ValueError(f"expected a timedelta or seconds, got {value!r}")


def frame_from_image(camera: str, image: np.ndarray, *, mid_mono_s: float, exposure_s: float, iso: int,
                     reference: tuple[float, datetime], sequence: int | None = None, bit_depth: int | None = None,
                     metadata: dict | None = None) -> Frame:
    """A :class:`Frame` from a mono image (GRAY8 uint8, or uint16 with ``bit_depth`` bits stored
    MSB-aligned), its mid-exposure host monotonic time (s), the exposure (s) and ISO it reports.
    ValueError for an image that is not one mono channel."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"camera '{camera}': expected a mono uint8/uint16 image, got {img.dtype} {img.shape}")
    depth = bit_depth or (8 if img.dtype == np.uint8 else 16)
    meta = {"iso": int(iso), "sequence": sequence, "host_monotonic_mid_s": float(mid_mono_s)}
    meta.update(metadata or {})
    return Frame(camera, np.ascontiguousarray(img), monotonic_to_utc(mid_mono_s, reference), float(exposure_s),
                 gain=int(iso) / 100.0, bit_depth=depth, metadata=meta)


def frame_from_imgframe(camera: str, msg, dai, reference: tuple[float, datetime], *,
                        requested_exposure_s: float | None = None) -> Frame:
    """A Frame from a DepthAI ``ImgFrame`` ``msg`` (``dai``: the depthai module): pixels from
    ``getFrame()``, mid-exposure time from ``getTimestamp(CameraExposureOffset.MIDDLE)`` (or the
    end minus half the exposure), reported exposure and ISO. ValueError for a frame that is not
    mono or reports no exposure."""
    exposure = seconds_of(msg.getExposureTime())
    if not exposure > 0:
        raise ValueError(f"camera '{camera}': frame reports exposure {exposure} s")
    try:
        mid = seconds_of(msg.getTimestamp(dai.CameraExposureOffset.MIDDLE))
    except (AttributeError, TypeError):
        mid = seconds_of(msg.getTimestamp()) - 0.5 * exposure
    extra = {"requested_exposure_s": requested_exposure_s} if requested_exposure_s is not None else {}
    return frame_from_image(camera, msg.getFrame(), mid_mono_s=mid, exposure_s=exposure, iso=int(msg.getSensitivity()),
                            reference=reference, sequence=int(msg.getSequenceNum()), metadata=extra)


class DepthAICamera(Camera):
    """One OAK device (chosen by ``device_id``) as a mono star camera; see the module docstring.

    gain is ISO / 100 (1 .. 16). reference: () -> (monotonic s, UTC) pair (default
    :func:`host_reference`, read at every frame).
    """

    gain_range = (ISO_RANGE[0] / 100.0, ISO_RANGE[1] / 100.0)

    def __init__(self, name: str, device_id: str, *, socket: str = "CAM_A", resolution: tuple[int, int] = (1280, 800),
                 fps: float = 10.0, exposure_s: float = 0.01, iso: int = 100, queue_size: int = 4,
                 reference: Callable[[], tuple[float, datetime]] = host_reference):
        super().__init__(name, str(device_id))
        try:
            self.config = DepthAIConfig(device_id, socket, tuple(resolution), float(fps), float(exposure_s), int(iso),
                                        queue_size)
        except ValueError as exc:
            raise ValueError(f"{name}: {exc}") from None
        self.exposure_range_s = self.config.exposure_range_s
        self.reference = reference
        self._exposure = self.config.exposure_s
        self._iso = self.config.iso
        self._dai = None
        self._device = None
        self._pipeline = None
        self._queue = None
        self._control = None
        self._t_trigger: float | None = None
        self.sensor: str | None = None

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._pipeline is not None

    def connect(self) -> None:
        """Open the OAK ``device_id``, build and start the pipeline. NotConnected if depthai is
        missing or no device with that id answers (the message lists the ids found)."""
        if self._pipeline is not None:
            return
        dai = import_depthai()
        if dai is None:
            raise self._error(NotConnected, "the depthai package is not installed (pip install depthai, "
                                            "or the suite's 'oak' extra)")
        try:
            device = dai.Device(dai.DeviceInfo(self.config.device_id))
        except Exception as exc:  # depthai raises RuntimeError for an absent device
            found = ", ".join(DepthAICamera.discover()) or "none"
            raise self._error(NotConnected, f"no OAK device {self.config.device_id} ({exc}; found: {found}); "
                                            f"check `port` of the connection") from None
        try:
            sockets = {str(f.socket).rsplit(".", 1)[-1]: str(getattr(f, "sensorName", "?"))
                       for f in device.getConnectedCameraFeatures()}
        except Exception:  # an older library: go on and let build() report a missing socket
            sockets = {}
        if sockets and self.config.socket not in sockets:
            device.close()
            found = ", ".join(f"{k} ({v})" for k, v in sorted(sockets.items())) or "none"
            raise self._error(NotConnected, f"OAK device {self.config.device_id} has no sensor on {self.config.socket} "
                                            f"(connected: {found}); set `socket` of the connection")
        self.sensor = sockets.get(self.config.socket)
        try:
            pipeline = dai.Pipeline(device)
            cam = pipeline.create(dai.node.Camera).build(getattr(dai.CameraBoardSocket, self.config.socket))
            cam.initialControl.setManualExposure(self.config.exposure_us, self._iso)
            out = cam.requestOutput(tuple(self.config.resolution), type=dai.ImgFrame.Type.GRAY8, fps=self.config.fps)
            self._queue = out.createOutputQueue(maxSize=self.config.queue_size, blocking=False)
            self._control = cam.inputControl.createInputQueue()
            pipeline.start()
        except Exception as exc:
            device.close()
            raise self._error(DeviceFault, f"cannot start the camera pipeline: {exc}") from None
        self._dai, self._device, self._pipeline = dai, device, pipeline

    def close(self) -> None:
        pipeline, device = self._pipeline, self._device
        self._pipeline = self._device = self._queue = self._control = None
        for thing in (pipeline, device):
            if thing is None:
                continue
            try:
                (thing.stop if thing is pipeline else thing.close)()
            except Exception:  # a device that dropped off may fail to close; it is gone either way
                pass

    @staticmethod
    def discover() -> list[str]:
        """Ids of the OAK devices the host sees ([] without depthai)."""
        dai = import_depthai()
        if dai is None:
            return []
        ids = []
        for info in dai.Device.getAllAvailableDevices():
            get = getattr(info, "getDeviceId", None) or getattr(info, "getMxId")
            ids.append(str(get()))
        return ids

    def _require_open(self) -> None:
        if self._pipeline is None:
            raise self._error(NotConnected, "not connected (call connect())")

    # -------------------------------------------------------------------- settings
    @property
    def resolution(self) -> tuple[int, int]:
        return tuple(self.config.resolution)

    @property
    def gain(self) -> float:
        return self._iso / 100.0

    def _send_exposure(self, exposure_s: float, iso: int) -> None:
        self._require_open()
        ctrl = self._dai.CameraControl()
        ctrl.setManualExposure(int(round(exposure_s * 1e6)), int(iso))
        try:
            self._control.send(ctrl)
        except Exception as exc:
            raise self._error(DeviceFault, f"camera refused exposure {exposure_s} s / ISO {iso}: {exc}") from None

    def set_exposure(self, seconds: float) -> None:
        value = self._check_range(seconds, self.exposure_range_s, f"{self.name}: exposure", "s")
        self._send_exposure(value, self._iso)
        self._exposure = value

    def set_gain(self, gain: float) -> None:
        value = self._check_range(gain, self.gain_range, f"{self.name}: gain (ISO / 100)", "")
        iso = int(round(value * 100))
        self._send_exposure(self._exposure, iso)
        self._iso = iso

    # ---------------------------------------------------------------------- frames
    def trigger(self) -> None:
        """Note the host time: the next frame whose exposure starts after it is this trigger's."""
        self._require_open()
        self._t_trigger = time.monotonic()

    def read_frame(self, timeout_s: float = 5.0) -> Frame:
        """The first frame exposed after the last trigger, stamped at its mid-exposure (UTC).
        DeviceTimeout if none arrives in ``timeout_s``; ProtocolError for a non-mono frame."""
        self._require_open()
        if self._t_trigger is None:
            raise self._error(DeviceTimeout, "read_frame() without trigger()")
        t_trigger, self._t_trigger = self._t_trigger, None
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._queue.tryGet()
            if msg is None:
                if time.monotonic() >= deadline:
                    raise self._error(DeviceTimeout, f"no frame within {timeout_s} s (at {self.config.fps} Hz)")
                time.sleep(0.001)
                continue
            try:
                frame = frame_from_imgframe(self.name, msg, self._dai, self.reference(),
                                            requested_exposure_s=self._exposure)
            except ValueError as exc:
                raise self._error(ProtocolError, str(exc)) from None
            start = frame.metadata["host_monotonic_mid_s"] - 0.5 * frame.exposure_s
            if start >= t_trigger:
                return frame


#: Board sockets of the OAK-D family: CAM_A the colour rolling-shutter sensor (IMX378 / IMX214),
#: CAM_B and CAM_C the mono global-shutter OV9282 pair (Luxonis OAK-D hardware docs). Star cameras
#: want the global-shutter mono sensors; single-sensor modules (OAK-1) have only CAM_A.
SOCKET_HINT = "CAM_B or CAM_C for the mono global-shutter sensors of an OAK-D, CAM_A on a single-sensor OAK-1"


@register_driver("depthai_camera")
def _factory(name: str, config: dict, device=None) -> DepthAICamera:
    """Driver ``depthai_camera``: ``port`` is the OAK device's MXID (or PoE IP); ``socket`` the
    board socket (required: see :data:`SOCKET_HINT`); ``fps``, ``exposure_s``, ``iso``; the output
    size is the device file's resolution of the camera of the same name (default 1280 x 800)."""
    sock = config.get("socket")
    if sock not in SOCKETS:
        raise config_fail(name, "socket", f"must name the board socket ({SOCKET_HINT}; one of {', '.join(SOCKETS)}), "
                                          f"got {sock!r}")
    kw = camera_options(name, config, {"fps": 10.0, "exposure_s": 0.01}, ("iso",))
    return DepthAICamera(name, config["port"], socket=sock, resolution=device_resolution(device, name) or (1280, 800),
                         **kw)
