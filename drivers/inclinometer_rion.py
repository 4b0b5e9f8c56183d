"""RION-style binary inclinometer (``0x68`` frames) over a serial port (pyserial).

Frame: ``68 LEN ADDR CMD DATA... SUM`` where LEN counts the bytes from LEN itself to SUM
inclusive (so a frame is LEN + 1 bytes) and SUM = (LEN + ADDR + CMD + DATA...) mod 256
("the sum of all previous data, low byte if it carries": RION HCM705B manual, "RION compass data
format"). Factory line settings 9600 8N1, address 00 (same manual).

* ``68 04 00 04 08`` reads the angles; the answer has CMD ``0x84`` and packed BCD per axis: the
  high nibble of the first byte is the sign (0 +, 1 -), then 3 integer digits and the decimals.
  Standard sensors send 3 bytes per axis with 2 decimals (0.01 deg steps), e.g. ``00 05 20`` =
  +005.20 deg and ``10 02 87`` = -002.87 deg; dual-axis sensors answer 6 data bytes (X, Y),
  compass/inclinometer combinations 9 (pitch, roll, heading). Two frames printed or logged from
  RION devices: ``68 0D 00 84 00 20 10 10 05 25 01 80 00 7C`` = (+20.10, -5.25, 180.00) deg (HCM705B
  manual) and ``68 0D 00 84 10 02 87 10 00 85 01 59 22 3B`` = (-2.87, -0.85, 159.22) deg
  (PAMGuard ``rioncompass/RIONTest.java``).
* High-resolution variants send 4 bytes per axis, the same sign nibble and 3 integer digits
  followed by 4 decimals (0.0001 deg steps; 8 data bytes for two axes, 12 for three). OPEN
  QUESTION: no public source here prints one of their frames; the layout follows the standard
  one and is selected with ``format = "bcd4"`` (or found from the frame length with the default
  ``"auto"``). Check one answer of your unit against its datasheet (docs/bring-up.md).
* ``68 05 00 05 MODE SUM`` sets the zero (MODE 00 absolute, 01 relative); the answer
  ``68 05 00 85 STATUS SUM`` has STATUS 00 on success, FF on failure.

X (first axis) is reported as rho, Y as tau (docs/conventions.md "Tilt").
:attr:`RionInclinometer.resolution_deg` is the output step (0.01 deg standard, 0.0001 deg
high resolution): 36" is ten times the suite's 3.6" noise budget, and ``hil check`` fails such a
sensor.
"""

from __future__ import annotations

import time
from datetime import datetime
from typing import Callable

from drivers.base import (ChecksumError, DeviceFault, Inclinometer, NotConnected,
                          ProtocolError, TiltReading, register_driver)
from drivers.config import config_fail, serial_settings_from
from drivers.serialio import SerialLink, SerialSettings, call_with_recovery
from hil.timescale import utc_now

__all__ = ["RionInclinometer", "rion_checksum", "rion_frame", "parse_rion_frame", "encode_bcd_angle",
           "decode_bcd_angle", "parse_angles_reply", "RION_SETTINGS", "HEADER", "CMD_READ_ANGLES",
           "CMD_SET_ZERO", "FORMATS"]

HEADER = 0x68
CMD_READ_ANGLES = 0x04
CMD_SET_ZERO = 0x05
REPLY_BIT = 0x80
#: Factory line settings (9600 8N1).
RION_SETTINGS = SerialSettings(baudrate=9600, bytesize=8, parity="N", stopbits=1)
_MAX_LEN = 0x20  # longest frame the family sends (LEN byte); longer means garbage
#: Angle formats: bytes per axis and decimals; "auto" takes them from the frame length.
FORMATS = {"bcd3": (3, 2), "bcd4": (4, 4), "auto": None}
#: Data bytes of a 0x84 answer -> (bytes per axis, decimals) for format "auto".
_AUTO = {6: (3, 2), 9: (3, 2), 8: (4, 4), 12: (4, 4)}


def rion_checksum(body: bytes) -> int:
    """Sum of ``body`` (LEN .. last data byte) modulo 256."""
    return sum(bytes(body)) & 0xFF


def rion_frame(address: int, command: int, data: bytes = b"") -> bytes:
    """A complete frame ``68 LEN ADDR CMD DATA SUM``. ValueError for out-of-range fields."""
    if not (0 <= address <= 0xFF and 0 <= command <= 0xFF):
        raise ValueError(f"address {address!r} and command {command!r} must be bytes 0..255")
    data = bytes(data)
    length = 4 + len(data)
    if length > _MAX_LEN:
        raise ValueError(f"{len(data)} data bytes is more than a frame holds ({_MAX_LEN - 4})")
    body = bytes([length, address, command]) + data
    return bytes([HEADER]) + body + bytes([rion_checksum(body)])


def encode_bcd_angle(deg: float, nbytes: int = 3) -> bytes:
    """``nbytes`` (3 or 4) bytes of packed BCD: sign nibble, 3 integer digits and 2 (3 bytes) or 4
    (4 bytes) decimal digits (deg, rounded to the last decimal). ValueError if not finite or
    |deg| >= 1000."""
    if nbytes not in (3, 4):
        raise ValueError(f"a BCD angle is 3 or 4 bytes, got {nbytes}")
    decimals = 2 * nbytes - 4
    deg = float(deg)
    if not abs(deg) < 1000.0 - 0.5 * 10.0 ** -decimals:
        raise ValueError(f"angle {deg} deg cannot be sent as BCD (|angle| < 1000)")
    units = int(round(abs(deg) * 10 ** decimals))
    digits = f"{units:0{2 * nbytes - 1}d}"
    nibbles = [1 if deg < 0 and units else 0] + [int(c) for c in digits]
    return bytes((nibbles[i] << 4) | nibbles[i + 1] for i in range(0, len(nibbles), 2))


def decode_bcd_angle(raw: bytes) -> float:
    """Degrees from 3 or 4 bytes of packed BCD (sign nibble, 3 integer digits, the rest
    decimals). ValueError for another length, a nibble > 9 or a sign nibble other than 0/1."""
    if len(raw) not in (3, 4):
        raise ValueError(f"a BCD angle is 3 or 4 bytes, got {len(raw)}")
    nibbles = [n for b in raw for n in (b >> 4, b & 0x0F)]
    if nibbles[0] > 1 or any(n > 9 for n in nibbles[1:]):
        raise ValueError(f"not packed BCD: {bytes(raw).hex(' ')}")
    value = int("".join(str(n) for n in nibbles[1:])) / 10.0 ** (len(nibbles) - 4)
    return -value if nibbles[0] else value


def parse_rion_frame(data: bytes, *, device: str = "rion", port: str | None = None) -> tuple[int, int, bytes]:
    """(address, command, data) of exactly one frame. ProtocolError for wrong framing or length,
    ChecksumError for a wrong checksum."""
    data = bytes(data)
    if len(data) < 5 or data[0] != HEADER:
        raise ProtocolError(f"not a 0x68 frame: {data[:32].hex(' ')}", device=device, port=port)
    length = data[1]
    if length < 4 or length > _MAX_LEN or len(data) != length + 1:
        raise ProtocolError(f"frame length byte {length:#04x} does not match {len(data)} bytes",
                            device=device, port=port)
    body, got = data[1:-1], data[-1]
    want = rion_checksum(body)
    if got != want:
        raise ChecksumError(f"checksum {got:#04x}, expected {want:#04x} in {data.hex(' ')}",
                            device=device, port=port)
    return data[2], data[3], data[4:-1]


def parse_angles_reply(data: bytes, *, address: int | None = None, fmt: str = "auto", device: str = "rion",
                       port: str | None = None) -> tuple[float, ...]:
    """The angles (deg) of a ``0x84`` answer: 2 (X, Y) or 3 (pitch, roll, heading), in format
    ``fmt`` (:data:`FORMATS`). ProtocolError / ChecksumError for a bad frame, a wrong command or
    address, a length that does not fit the format, or bad BCD."""
    return _angles(data, address, fmt, device, port)[0]


def _angles(data, address, fmt, device, port) -> tuple[tuple[float, ...], int]:
    """(angles, decimals) of a 0x84 answer; see :func:`parse_angles_reply`."""
    addr, cmd, payload = parse_rion_frame(data, device=device, port=port)
    if cmd != CMD_READ_ANGLES | REPLY_BIT:
        raise ProtocolError(f"answer command {cmd:#04x}, expected 0x84", device=device, port=port)
    if address is not None and addr != address:
        raise ProtocolError(f"answer from address {addr:#04x}, expected {address:#04x}", device=device, port=port)
    layout = _AUTO.get(len(payload)) if fmt == "auto" else FORMATS[fmt]
    if layout is None or len(payload) % layout[0] or len(payload) // layout[0] not in (2, 3):
        want = "6 or 9 (bcd3), 8 or 12 (bcd4)" if fmt == "auto" else f"2 or 3 axes of {FORMATS[fmt][0]} bytes"
        raise ProtocolError(f"{len(payload)} angle bytes, expected {want}", device=device, port=port)
    step = layout[0]
    try:
        return tuple(decode_bcd_angle(payload[i:i + step]) for i in range(0, len(payload), step)), layout[1]
    except ValueError as exc:
        raise ProtocolError(str(exc), device=device, port=port) from None


class RionInclinometer(Inclinometer):
    """A RION-style inclinometer at bus ``address`` on a serial port (any pyserial URL), polled
    with ``68 04 ADDR 04 SUM``. fmt: angle format (:data:`FORMATS`). attempts / backoff_s /
    clock as :class:`drivers.inclinometer_ascii.AgsInclinometer`. ``resolution_deg``: the
    format's step (known after the first answer with ``"auto"``)."""

    def __init__(self, name: str, port: str, *, address: int = 0, settings: SerialSettings = RION_SETTINGS,
                 fmt: str = "auto", attempts: int = 3, backoff_s: float = 0.05,
                 clock: Callable[[], datetime] = utc_now):
        super().__init__(name, port)
        if fmt not in FORMATS:
            raise ValueError(f"{name}: format must be one of {', '.join(FORMATS)}, got {fmt!r}")
        self.fmt = fmt
        self.resolution_deg = None if fmt == "auto" else 10.0 ** -FORMATS[fmt][1]
        if not (isinstance(address, int) and 0 <= address <= 0xFF):
            raise ValueError(f"{name}: address must be 0..255, got {address!r}")
        if not (isinstance(attempts, int) and attempts >= 1):
            raise ValueError(f"{name}: attempts must be an integer >= 1, got {attempts!r}")
        self.link = SerialLink(name, port, settings)
        self.address = address
        self.attempts = attempts
        self.backoff_s = float(backoff_s)
        self.clock = clock
        self.events: list = []

    @property
    def connected(self) -> bool:
        return self.link.is_open

    def connect(self) -> None:
        """Open the port (no-op if open). NotConnected if it cannot be opened."""
        self.link.open()

    def close(self) -> None:
        self.link.close()

    def worst_case_s(self, timeout_s: float) -> float:
        """Longest a :meth:`read` can take (s): every attempt times out, plus the backoffs."""
        return self.attempts * timeout_s + self.backoff_s * (2 ** (self.attempts - 1) - 1)

    def _recover(self, fn):
        if not self.link.is_open:
            raise self._error(NotConnected, "not connected (call connect())")
        return call_with_recovery(self.link, fn, attempts=self.attempts, backoff_s=self.backoff_s,
                                  events=self.events)

    def read_frame(self, timeout_s: float) -> bytes:
        """The next complete frame (bytes before a 0x68 header are skipped). DeviceTimeout if
        none is complete within ``timeout_s``; ProtocolError for an impossible length byte or
        only junk."""
        deadline = time.monotonic() + timeout_s
        junk = 0
        while True:
            b = self.link.read_exact(1, max(1e-3, deadline - time.monotonic()))
            if b[0] == HEADER:
                break
            junk += 1
            if junk > 64:
                raise self._error(ProtocolError, f"{junk} bytes without a 0x68 header")
        length = self.link.read_exact(1, max(1e-3, deadline - time.monotonic()))
        if not 4 <= length[0] <= _MAX_LEN:
            raise self._error(ProtocolError, f"impossible frame length byte {length[0]:#04x}")
        rest = self.link.read_exact(length[0] - 1, max(1e-3, deadline - time.monotonic()))
        return b + length + rest

    def _transact(self, request: bytes, timeout_s: float) -> bytes:
        self.link.discard_input()
        self.link.write(request)
        return self.read_frame(timeout_s)

    def read_angles(self, timeout_s: float = 1.0) -> tuple[tuple[float, ...], datetime]:
        """All angles of one answer (deg) and the UTC mid-way between request and answer."""
        if timeout_s <= 0:
            raise ValueError(f"{self.name}: timeout_s must be > 0, got {timeout_s}")
        request = rion_frame(self.address, CMD_READ_ANGLES)

        def once():
            t0 = self.clock()
            frame = self._transact(request, timeout_s)
            t1 = self.clock()
            angles, decimals = _angles(frame, self.address, self.fmt, self.name, self.port)
            self.resolution_deg = 10.0 ** -decimals
            return angles, t0 + (t1 - t0) / 2

        return self._recover(once)

    def read(self, timeout_s: float = 1.0) -> TiltReading:
        """(rho, tau) = (X, Y) in degrees; errors as the base class (see :meth:`worst_case_s`)."""
        angles, utc = self.read_angles(timeout_s)
        return TiltReading((angles[0], angles[1]), utc, device=self.name)

    def set_zero(self, relative: bool = True, timeout_s: float = 1.0) -> None:
        """Make the current attitude the zero (relative) or restore the absolute zero.
        DeviceFault if the sensor answers failure (FF)."""
        request = rion_frame(self.address, CMD_SET_ZERO, bytes([1 if relative else 0]))

        def once():
            addr, cmd, data = parse_rion_frame(self._transact(request, timeout_s), device=self.name, port=self.port)
            if cmd != CMD_SET_ZERO | REPLY_BIT or len(data) != 1:
                raise self._error(ProtocolError, f"set-zero answered command {cmd:#04x} with {data.hex(' ')}")
            if data[0] != 0:
                raise self._error(DeviceFault, f"set-zero failed (status {data[0]:#04x})")

        self._recover(once)


@register_driver("rion_inclinometer")
def _factory(name: str, config: dict, device=None) -> RionInclinometer:
    """Driver ``rion_inclinometer`` from a ``[connections.NAME]`` table (see drivers.connections):
    ``unit`` is the bus address (default 0), ``format`` the angle format (default "auto")."""
    fmt = config.get("format", "auto")
    if fmt not in FORMATS:
        raise config_fail(name, "format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
    return RionInclinometer(name, config["port"], address=int(config.get("unit", 0)), fmt=fmt,
                            settings=serial_settings_from(name, config, RION_SETTINGS),
                            attempts=int(config.get("attempts", 3)), backoff_s=float(config.get("backoff_s", 0.05)))
