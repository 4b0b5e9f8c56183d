"""BEI / Posital AGS-style ASCII inclinometer over RS-232 (pyserial).

Protocol: BEI Sensors "Inclinometer RS232" datasheet, version 20130503 (cited by section):

* 8.2: 9600 baud, 8 data bits, even parity, 1 stop bit (9600 8E1); one answer is 22 bytes
  ``X=±xx.xxx<CR><LF>Y=±xx.xxx<CR><LF>``, e.g. ``X=+00.430\r\nY=-00.084\r\n`` (degrees; the
  format's step is 0.001 deg, :attr:`AgsInclinometer.resolution_deg`);
* 8.1: after power-on the sensor is at the user level, by factory setting free running (an
  answer every 100 ms);
* 9, user level: ``f`` stops the free-running output *temporarily* (echo ``f``), ``F`` starts
  it temporarily, ``R`` reads once, ``prog`` enters the setup level (answer ``P``; only in
  polling mode, and within 20 s), ``*`` names the level (``Ux`` / ``Sx``);
* 10, setup level: active until power-off or reset; *every setting made there is stored in the
  EEPROM*, ``f`` and ``F`` included (they set the power-on mode). ``n`` then ``x`` or ``y``
  zeroes that axis (answers ``n``, then ``OffsetX=±xx.xxx`` -- the table shows no CR LF after
  it), ``N`` restores the factory offsets (echo ``N``), ``M0`` switches the filters off,
  ``M1mm`` / ``M2tt`` select a moving average / exponential filter (mm, tt = 02..40; echoes),
  ``q`` is a software reset (echo ``q``). Footnote 3: offset and filter changes take effect
  after a reset or power cycle.

The driver sends the commands as the datasheet shows them, without a terminator. Reading never
enters the setup level: connecting uses the temporary user-level ``f`` / ``F`` only, so nothing
persistent changes. :meth:`AgsInclinometer.zero`, :meth:`~AgsInclinometer.reset_zero` and
:meth:`~AgsInclinometer.set_filter` change the EEPROM on purpose; each ends with ``q`` (so the
change takes effect), drops the start-up message the sensor may send after the reset and puts
the sensor back into the driver's mode.

A retry after a timeout first drains the line until it is quiet, so an answer to the earlier
``R`` that arrives late is not taken for the answer to the next one (and stamped wrongly).
X is reported as rho and Y as tau (docs/conventions.md "Tilt"; the mounting must align the sensor's
X with X_B).
"""

from __future__ import annotations

import re
import time
from datetime import datetime
from typing import Callable

from drivers.base import (DeviceFault, DeviceTimeout, Inclinometer, NotConnected, ProtocolError,
                          TiltReading, register_driver)
from drivers.config import serial_settings_from
from drivers.serialio import SerialLink, SerialSettings, call_with_recovery
from hil.timescale import utc_now

__all__ = ["AgsInclinometer", "parse_ags_reply", "format_ags_reply", "parse_ags_offset",
           "AGS_SETTINGS", "AGS_REPLY_LEN", "AGS_OFFSET_LEN"]

#: Factory line settings of the AGS family.
AGS_SETTINGS = SerialSettings(baudrate=9600, bytesize=8, parity="E", stopbits=1)
#: Bytes of one X/Y answer.
AGS_REPLY_LEN = 22
_REPLY = re.compile(rb"X=([+-]\d\d\.\d\d\d)\r\nY=([+-]\d\d\.\d\d\d)\r\n\Z")
_OFFSET = re.compile(rb"Offset([XY])=([+-]\d\d\.\d\d\d)(?:\r\n)?\Z")
#: Bytes of an ``OffsetX=±xx.xxx`` answer (datasheet section 10: no CR LF shown).
AGS_OFFSET_LEN = 15
#: Answer time of one 22-byte answer at 9600 8E1 (s): 22 * 11 bits / 9600.
_ANSWER_S = 22 * 11 / 9600
_AXIS_LIMIT_DEG = 99.999


def format_ags_reply(x_deg: float, y_deg: float) -> bytes:
    """The 22-byte answer for angles ``x_deg``, ``y_deg`` (deg, rounded to 0.001 deg).

    ValueError if an angle is not finite or |angle| > 99.999 deg (the format has 2 integer digits).
    """
    return _format_axis(b"X", x_deg) + _format_axis(b"Y", y_deg)


def _format_axis(label: bytes, deg: float) -> bytes:
    deg = float(deg)
    if not (abs(deg) <= _AXIS_LIMIT_DEG):
        raise ValueError(f"AGS angle {deg} deg outside +-{_AXIS_LIMIT_DEG} deg (or not finite)")
    return label + b"=" + f"{deg:+07.3f}".encode("ascii") + b"\r\n"


def parse_ags_reply(data: bytes, *, device: str = "ags", port: str | None = None) -> tuple[float, float]:
    """(X, Y) in degrees from exactly one 22-byte answer; ProtocolError for anything else."""
    m = _REPLY.match(bytes(data))
    if m is None:
        raise ProtocolError(f"not an AGS X/Y answer: {bytes(data)[:48]!r}", device=device, port=port)
    return float(m.group(1)), float(m.group(2))


def parse_ags_offset(data: bytes, *, device: str = "ags", port: str | None = None) -> tuple[str, float]:
    """('x' or 'y', offset in deg) from an ``OffsetX=±xx.xxx`` answer (a trailing CR LF, which
    the datasheet does not show, is accepted); ProtocolError for anything else."""
    m = _OFFSET.match(bytes(data))
    if m is None:
        raise ProtocolError(f"not an AGS offset answer: {bytes(data)[:48]!r}", device=device, port=port)
    return m.group(1).decode().lower(), float(m.group(2))


class AgsInclinometer(Inclinometer):
    """An AGS-style two-axis inclinometer on a serial port (any pyserial URL).

    mode: ``"polling"`` (send ``R``, read one answer) or ``"free_running"`` (read the next
    complete answer of the 100 ms stream). attempts: tries per call (timeouts and protocol
    errors are retried after ``backoff_s * 2**k`` s, the line drained first; a dropped port is
    reopened). stuck_limit: DeviceFault after this many consecutive bit-identical answers
    (None: off). quiet_s: how long the line must be silent before a retry (s).
    clock: returns the UTC now (timezone-aware).
    """

    resolution_deg = 0.001  # the answer format's last digit (datasheet section 8.2)

    def __init__(self, name: str, port: str, *, settings: SerialSettings = AGS_SETTINGS,
                 mode: str = "polling", attempts: int = 3, backoff_s: float = 0.05,
                 stuck_limit: int | None = None, quiet_s: float = 4 * _ANSWER_S,
                 clock: Callable[[], datetime] = utc_now):
        super().__init__(name, port)
        if mode not in ("polling", "free_running"):
            raise ValueError(f"{name}: mode must be 'polling' or 'free_running', got {mode!r}")
        if not (isinstance(attempts, int) and attempts >= 1):
            raise ValueError(f"{name}: attempts must be an integer >= 1, got {attempts!r}")
        if stuck_limit is not None and stuck_limit < 2:
            raise ValueError(f"{name}: stuck_limit must be >= 2 or None, got {stuck_limit!r}")
        self.link = SerialLink(name, port, settings)
        self.mode = mode
        self.attempts = attempts
        self.backoff_s = float(backoff_s)
        self.stuck_limit = stuck_limit
        self.quiet_s = float(quiet_s)
        self.clock = clock
        self.events: list = []
        self._last_raw: bytes | None = None
        self._same = 0
        self._dirty = False  # an attempt failed: drain the line before the next request

    # ------------------------------------------------------------------ connection
    @property
    def connected(self) -> bool:
        return self.link.is_open

    def connect(self, timeout_s: float = 1.0) -> None:
        """Open the port and put the sensor in ``mode`` (temporarily, at the user level).
        NotConnected / DeviceTimeout."""
        if self.link.is_open:
            return
        self.link.open()
        try:
            self._apply_mode(timeout_s)
        except Exception:
            self.link.close()
            raise

    def close(self) -> None:
        self.link.close()

    def _apply_mode(self, timeout_s: float = 1.0) -> None:
        """User-level ``f`` (wait for its echo) or ``F``: temporary, nothing stored."""
        if self.mode == "polling":
            self._stop_stream(timeout_s)
        else:
            self.link.write(b"F")
        self._dirty = False

    def _stop_stream(self, timeout_s: float) -> None:
        """``f`` and its echo, then wait until the answers still on the wire have arrived."""
        self._command_echo(b"f", timeout_s)
        self.link.drain(self.quiet_s, 1.0)

    def _command_echo(self, cmd: bytes, timeout_s: float) -> None:
        """Send ``cmd`` and wait for its echo among the bytes that arrive (answers of the
        free-running stream still on the wire come before and after it; they never contain the
        command letters). DeviceTimeout if no echo within ``timeout_s``."""
        self.link.discard_input()
        self.link.write(cmd)
        deadline = time.monotonic() + timeout_s
        seen = b""
        while time.monotonic() < deadline:
            seen = (seen + self.link.read_available(min(0.02, max(0.0, deadline - time.monotonic()))))[-256:]
            if cmd in seen.replace(b"X=", b"").replace(b"Y=", b""):
                return
        raise self._error(DeviceTimeout, f"no echo of {cmd!r} within {timeout_s} s (got {seen[-40:]!r}; "
                                         f"check port, baudrate and parity {self.link.settings.describe()})")

    def _recover(self, fn):
        if not self.link.is_open:
            raise self._error(NotConnected, "not connected (call connect())")

        def attempt():
            try:
                return fn()
            except Exception:
                self._dirty = True
                raise

        return call_with_recovery(self.link, attempt, attempts=self.attempts, backoff_s=self.backoff_s,
                                  on_reconnect=self._apply_mode, events=self.events)

    def worst_case_s(self, timeout_s: float) -> float:
        """Longest a :meth:`read` can take (s): every attempt times out, plus the backoffs and
        the drains before the retries (each at most 1 s)."""
        return (self.attempts * timeout_s + self.backoff_s * (2 ** (self.attempts - 1) - 1)
                + (self.attempts - 1) * 1.0)

    # --------------------------------------------------------------------- reading
    def read(self, timeout_s: float = 1.0) -> TiltReading:
        """One reading (rho, tau) = (X, Y) in degrees, stamped at the mid-point between the
        request and the answer (polling) or at the answer (free running). Errors as the base
        class; each attempt is bounded by ``timeout_s`` (see :meth:`worst_case_s`)."""
        if timeout_s <= 0:
            raise ValueError(f"{self.name}: timeout_s must be > 0, got {timeout_s}")
        return self._recover(lambda: self._read_once(timeout_s))

    def _settle_line(self) -> None:
        """After a failed attempt: drop whatever is still arriving (a late answer)."""
        if self._dirty:
            dropped = self.link.drain(self.quiet_s, 1.0)
            if dropped:
                self.events.append((time.monotonic(), "drained", f"{len(dropped)} late bytes {dropped[:24]!r}"))
            self._dirty = False

    def _read_once(self, timeout_s: float) -> TiltReading:
        if self.mode == "polling":
            self._settle_line()
            self.link.discard_input()
            t0 = self.clock()
            self.link.write(b"R")
            raw = self._read_reply(timeout_s)
            t1 = self.clock()
            utc = t0 + (t1 - t0) / 2
        else:
            raw = self._next_streamed(timeout_s)
            utc = self.clock()
        x, y = parse_ags_reply(raw, device=self.name, port=self.port)
        self._check_stuck(raw)
        return TiltReading((x, y), utc, device=self.name)

    def _read_reply(self, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        first = self.link.read_until(b"\r\n", timeout_s, max_bytes=64)
        second = self.link.read_until(b"\r\n", max(1e-3, deadline - time.monotonic()), max_bytes=64)
        return first + second

    def _next_streamed(self, timeout_s: float) -> bytes:
        """The next X line followed by its Y line from the free-running stream."""
        deadline = time.monotonic() + timeout_s
        lines = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._error(DeviceTimeout, f"no complete X/Y answer in the stream within {timeout_s} s")
            line = self.link.read_until(b"\r\n", remaining, max_bytes=64)
            lines += 1
            if line.startswith(b"X="):
                return line + self.link.read_until(b"\r\n", max(1e-3, deadline - time.monotonic()), max_bytes=64)
            if lines > 8:
                raise self._error(ProtocolError, f"{lines} lines without an X/Y answer (last {line[:40]!r})")

    def _check_stuck(self, raw: bytes) -> None:
        self._same = self._same + 1 if raw == self._last_raw else 1
        self._last_raw = raw
        if self.stuck_limit is not None and self._same >= self.stuck_limit:
            self._same = 0
            raise self._error(DeviceFault, f"{self.stuck_limit} identical answers in a row "
                                           f"({raw[:9]!r}...): the sensor output looks stuck")

    # ------------------------------------------------------------------- commands
    def _setup_level(self, timeout_s: float) -> None:
        """Polling mode (user-level ``f``, temporary), then ``prog`` -> ``P``."""
        if not self.link.is_open:
            raise self._error(NotConnected, "not connected (call connect())")
        self._stop_stream(timeout_s)
        self.link.write(b"prog")
        got = self.link.read_exact(1, timeout_s)
        if got != b"P":
            raise self._error(ProtocolError, f"'prog' answered {got!r}, expected b'P' (the setup level is only "
                                             f"reachable in polling mode)")

    def _reset(self, timeout_s: float) -> None:
        """``q`` (software reset, echo ``q``): the setup-level change takes effect; then drop the
        start-up message and put the sensor back into the driver's mode."""
        self.link.write(b"q")
        got = self.link.read_exact(1, timeout_s)
        if got != b"q":
            raise self._error(ProtocolError, f"'q' (reset) answered {got!r}, expected b'q'")
        self.link.drain(0.3, 3.0)  # the start information sent after a reset in polling mode
        self._apply_mode(timeout_s)

    def zero(self, axis: str, timeout_s: float = 1.0) -> float:
        """Make the current angle of ``axis`` ('x' or 'y') the zero; returns the sensor's
        internal offset (deg). *Persistent*: the offset is stored in the sensor's EEPROM and takes
        effect with the reset this method ends with. ProtocolError for a wrong answer;
        DeviceTimeout; NotConnected."""
        if axis not in ("x", "y"):
            raise ValueError(f"{self.name}: axis must be 'x' or 'y', got {axis!r}")
        self._setup_level(timeout_s)
        self.link.write(b"n")
        echo = self.link.read_exact(1, timeout_s)
        if echo != b"n":
            raise self._error(ProtocolError, f"'n' answered {echo!r}, expected b'n'")
        self.link.write(axis.encode())
        raw = self.link.read_exact(AGS_OFFSET_LEN, timeout_s)
        got_axis, offset = parse_ags_offset(raw, device=self.name, port=self.port)
        if got_axis != axis:
            raise self._error(ProtocolError, f"zeroed axis {got_axis!r}, asked for {axis!r}")
        self._reset(timeout_s)
        return offset

    def reset_zero(self, timeout_s: float = 1.0) -> None:
        """Restore the factory offsets of both axes (``N``, persistent, then the reset)."""
        self._simple_setup_command(b"N", timeout_s)

    def set_filter(self, kind: str, samples: int = 0, timeout_s: float = 1.0) -> None:
        """The sensor's output filter (persistent): ``"off"`` (``M0``), ``"average"`` over
        ``samples`` readings (``M1mm``) or ``"exponential"`` with time constant ``samples``
        (``M2tt``); samples 2..40 (datasheet section 10, footnote 10)."""
        if kind == "off":
            cmd = b"M0"
        elif kind in ("average", "exponential"):
            if isinstance(samples, bool) or not isinstance(samples, int) or not 2 <= samples <= 40:
                raise ValueError(f"{self.name}: filter samples must be an integer 2..40, got {samples!r}")
            cmd = (b"M1" if kind == "average" else b"M2") + b"%02d" % samples
        else:
            raise ValueError(f"{self.name}: filter kind must be 'off', 'average' or 'exponential', got {kind!r}")
        self._simple_setup_command(cmd, timeout_s)

    def _simple_setup_command(self, cmd: bytes, timeout_s: float) -> None:
        self._setup_level(timeout_s)
        self.link.write(cmd)
        got = self.link.read_exact(len(cmd), timeout_s)
        if got != cmd:
            cls = DeviceFault if got.startswith(b"E") else ProtocolError
            raise self._error(cls, f"{cmd!r} answered {got!r} (expected its echo)")
        self._reset(timeout_s)


@register_driver("ags_inclinometer")
def _factory(name: str, config: dict, device=None) -> AgsInclinometer:
    """Driver ``ags_inclinometer`` from a ``[connections.NAME]`` table (see drivers.connections)."""
    return AgsInclinometer(name, config["port"], settings=serial_settings_from(name, config, AGS_SETTINGS),
                           mode=config.get("mode", "polling"), attempts=int(config.get("attempts", 3)),
                           backoff_s=float(config.get("backoff_s", 0.05)))
