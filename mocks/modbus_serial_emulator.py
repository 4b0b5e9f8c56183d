"""A Modbus RTU met sensor on an emulated serial line (``sim://NAME``), for the serial path of
:class:`drivers.met_modbus.ModbusMetSensor`: pymodbus's ``ModbusSerialClient`` opens the port
with ``serial.serial_for_url`` and exchanges real RTU frames with it, CRC and line settings
included, as it would over RS-485.

:class:`MetRtuSerialEmulator` is a :class:`mocks.serial_emulators.SerialEmulator`: registered
with :func:`mocks.serial_emulators.register`, it answers "read holding registers" (3) and "read
input registers" (4) requests addressed to its unit with the registers of its map, refilled
from ``met_source()`` (:func:`mocks.modbus_emulators.encoded_registers`) and 0 for the
registers between fields (each function reads its own table). Requests for other units get
no answer (an RS-485 bus); a frame with a bad CRC is dropped; another function code gets
exception 1, a register past the map's end exception 2. The faults and :meth:`disconnect` are
the serial emulators' (``stuck`` keeps the last registers). As a context manager it registers
itself and ``url`` is its port.
"""

from __future__ import annotations

import itertools
from typing import Callable

from drivers.met_modbus import RegisterMap, modbus_crc
from mocks.modbus_emulators import encoded_registers
from mocks.serial_emulators import SerialEmulator, register, unregister

__all__ = ["MetRtuSerialEmulator"]

_REQUEST_BYTES = 8  # unit, function, address (2), count (2), CRC (2)
_NAMES = itertools.count(1)


class MetRtuSerialEmulator(SerialEmulator):
    """Met sensor ``regmap`` at Modbus ``unit`` (default: the map's) on a serial line of
    ``baudrate`` and ``parity``; values from ``met_source() -> {temperature_c, pressure_hpa,
    humidity_pct}``."""

    def __init__(self, regmap: RegisterMap, met_source: Callable[[], dict], *, unit: int | None = None,
                 baudrate: int = 9600, parity: str = "N", latency_s: float = 0.004, name: str | None = None):
        super().__init__(lambda: (0.0, 0.0), baudrate=baudrate, parity=parity, latency_s=latency_s)
        self.regmap = regmap
        self.met_source = met_source
        self.unit = regmap.default_unit if unit is None else int(unit)
        self.name = name or f"modbus-met-{next(_NAMES)}"
        self.url = ""
        self._size = max(f.address + f.count for f in regmap.fields.values())
        self._last: dict[int, dict[int, int]] | None = None
        self._inbuf = b""

    def registers(self, function: int) -> dict[int, int]:
        """The register image of ``function`` (3 holding, 4 input): refilled from the source for
        every answer, the last one kept while ``stuck``."""
        if "stuck" not in self.faults or self._last is None:
            values = self.met_source()
            self._last = {fc: encoded_registers(self.regmap, values, fc) for fc in (3, 4)}
        return self._last[function]

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while len(self._inbuf) >= _REQUEST_BYTES:
            frame = self._inbuf[:_REQUEST_BYTES]
            if modbus_crc(frame[:6]) != frame[6:]:
                self._inbuf = self._inbuf[1:]  # not a frame start: resynchronise
                continue
            self._inbuf = self._inbuf[_REQUEST_BYTES:]
            if frame[0] == self.unit:
                self.deliver(self._answer(frame), now, out)

    def _answer(self, frame: bytes) -> bytes:
        function, start, count = frame[1], int.from_bytes(frame[2:4], "big"), int.from_bytes(frame[4:6], "big")
        if function not in (3, 4):
            pdu = bytes([self.unit, function | 0x80, 1])
        elif not 1 <= count <= 125 or start + count > self._size:
            pdu = bytes([self.unit, function | 0x80, 2])
        else:
            image = self.registers(function)
            words = (image.get(a, 0) for a in range(start, start + count))
            pdu = bytes([self.unit, function, 2 * count]) + b"".join(w.to_bytes(2, "big") for w in words)
        return pdu + modbus_crc(pdu)

    def __enter__(self) -> "MetRtuSerialEmulator":
        self.url = register(self.name, self)
        return self

    def __exit__(self, *exc):
        unregister(self.name)
        return False
