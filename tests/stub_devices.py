"""Devices for tests that need no twin: they implement only :mod:`drivers.base`."""

from __future__ import annotations

from datetime import timedelta

import numpy as np

from drivers.base import Camera, DeviceTimeout, Frame


class StubCamera(Camera):
    """A camera of ``resolution`` (width, height) px and ``exposure_s`` s at gain 1 that returns
    ``image`` (rows, columns), stamped at mid-exposure on ``clock`` from the trigger instant; with
    no image every read times out ("no frame")."""

    def __init__(self, name: str, port=None, *, clock=None, resolution: tuple[int, int] = (16, 16),
                 exposure_s: float = 0.1, image: np.ndarray | None = None):
        super().__init__(name, port=port)
        self.clock, self.image = clock, image
        self._resolution, self._exposure, self._gain = tuple(resolution), float(exposure_s), 1.0
        self._t = None

    @property
    def resolution(self) -> tuple[int, int]:
        return self._resolution

    def set_exposure(self, seconds):
        pass

    def set_gain(self, gain):
        pass

    def trigger(self):
        self._t = self.clock.now() if self.clock is not None else None

    def read_frame(self, timeout_s=5.0):
        if self.image is None:
            raise DeviceTimeout("no frame", device=self.name, port=self.port)
        return Frame(self.name, self.image, self._t + timedelta(seconds=0.5 * self._exposure), self._exposure)
