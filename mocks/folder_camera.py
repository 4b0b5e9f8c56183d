"""A camera that replays the frames of a recorded session folder (docs/formats.md, :mod:`hil.session`).

A simulated device, so it lives with the mocks; importing this module registers it as the driver
``folder_camera`` (``port`` = the session folder) for device files' ``[connections]`` (the ``hil``
command imports it before it opens a device file's connections).

Each :meth:`FolderCamera.trigger` moves to the next sample of ``samples.jsonl`` that has a frame
for the camera; :meth:`FolderCamera.read_frame` returns it with the time stamp and exposure the
session recorded (``frame_utc`` / ``exposure_s`` of the line when present, else the line's
``utc`` and the camera's ``default_exposure_s``). At the end of the session the replay starts over
(``loop``) or raises DeviceFault. A missing or unreadable frame file is a ProtocolError naming
the file, like a corrupt transfer. Exposure and gain can be "set" (they are recorded in the
frame's metadata as requested values) but the replayed frames keep what was recorded.
"""

from __future__ import annotations

from pathlib import Path

from drivers.base import Camera, DeviceFault, DeviceTimeout, Frame, NotConnected, ProtocolError, register_driver
from hil.errors import SessionError
from hil.timescale import as_utc

__all__ = ["FolderCamera"]


class FolderCamera(Camera):
    """Replay of camera ``camera`` (default: ``name``) of the session in ``folder``.

    default_exposure_s: exposure (s) of lines that do not record one. loop: start over at the end.
    """

    def __init__(self, name: str, folder, *, camera: str | None = None, default_exposure_s: float = 0.15,
                 loop: bool = False):
        super().__init__(name, str(folder))
        self.folder = Path(folder)
        self.camera = camera or name
        self.default_exposure_s = self._check_range(default_exposure_s, self.exposure_range_s,
                                                    f"{name}: default_exposure_s", "s")
        self.loop = bool(loop)
        self._samples: list | None = None
        self._session = None
        self._next = 0
        self._current = None
        self._exposure = self.default_exposure_s
        self._gain = 1.0
        self._resolution: tuple[int, int] | None = None

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self._samples is not None

    def connect(self) -> None:
        """Open the session and index the samples with a frame of this camera. NotConnected if
        the folder is not a session or holds no frame of the camera."""
        if self._samples is not None:
            return
        from hil.session import Session

        try:
            session = Session(self.folder)
            samples = [s for s in session.samples() if s.frames.get(self.camera)]
        except SessionError as exc:
            raise self._error(NotConnected, f"cannot replay: {exc}") from None
        if not samples:
            raise self._error(NotConnected, f"the session has no frame of camera '{self.camera}' "
                                            f"(check `port` and the camera name)")
        self._session, self._samples, self._next = session, samples, 0
        self._current = None

    def close(self) -> None:
        self._samples = None
        self._session = None
        self._current = None

    def _require_open(self) -> None:
        if self._samples is None:
            raise self._error(NotConnected, "not connected (call connect())")

    @property
    def remaining(self) -> int:
        """Samples left before the end of the session (0 when closed)."""
        return 0 if self._samples is None else len(self._samples) - self._next

    # -------------------------------------------------------------------- settings
    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height) of the recorded frames (read from the first one)."""
        self._require_open()
        if self._resolution is None:
            img = self._load(self._samples[0])
            self._resolution = (int(img.shape[1]), int(img.shape[0]))
        return self._resolution

    def set_exposure(self, seconds: float) -> None:
        self._exposure = self._check_range(seconds, self.exposure_range_s, f"{self.name}: exposure", "s")

    def set_gain(self, gain: float) -> None:
        self._gain = self._check_range(gain, self.gain_range, f"{self.name}: gain", "")

    # ---------------------------------------------------------------------- frames
    def trigger(self) -> None:
        """Move to the next recorded sample. DeviceFault at the end of the session (unless loop)."""
        self._require_open()
        if self._next >= len(self._samples):
            if not self.loop:
                raise self._error(DeviceFault, f"end of the session: all {len(self._samples)} frames of "
                                               f"'{self.camera}' replayed")
            self._next = 0
        self._current = self._samples[self._next]
        self._next += 1

    def _load(self, sample):
        try:
            return self._session.frame(sample, self.camera)
        except SessionError as exc:
            raise self._error(ProtocolError, f"frame of sample {sample.sample}: {exc}") from None

    def read_frame(self, timeout_s: float = 5.0) -> Frame:
        """The triggered sample's frame with its recorded mid-exposure UTC and exposure."""
        self._require_open()
        sample, self._current = self._current, None
        if sample is None:
            raise self._error(DeviceTimeout, "read_frame() without trigger()")
        image = self._load(sample)
        raw = sample.raw
        utc_text = (raw.get("frame_utc") or {}).get(self.camera) or sample.utc
        try:
            utc = as_utc(utc_text)
        except ValueError as exc:
            raise self._error(ProtocolError, f"sample {sample.sample}: {exc}") from None
        exposure = (raw.get("exposure_s") or {}).get(self.camera) or self.default_exposure_s
        if not (isinstance(exposure, (int, float)) and exposure > 0):
            raise self._error(ProtocolError, f"sample {sample.sample}: exposure_s of '{self.camera}' must be > 0 s, "
                                             f"got {exposure!r}")
        return Frame(self.name, image, utc, float(exposure), gain=self._gain,
                     bit_depth=16 if image.dtype.itemsize == 2 else 8,
                     metadata={"sample": sample.sample, "file": sample.frames[self.camera],
                               "requested_exposure_s": self._exposure})


@register_driver("folder_camera")
def _factory(name: str, config: dict, device=None) -> FolderCamera:
    """Driver ``folder_camera``: ``port`` is the session folder; the connection name is the camera."""
    return FolderCamera(name, config["port"], loop=config.get("mode") == "loop")
