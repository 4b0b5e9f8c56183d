"""Wire-level emulators of the serial devices, opened through pyserial as ``sim://NAME``.

Importing this module registers the ``sim`` URL scheme with pyserial (a protocol handler
``<this module>.protocol_sim`` in ``serial.protocol_handler_packages``), so a driver opens an
emulator exactly as it opens a port: ``serial.serial_for_url("sim://incl")``.

An emulator is registered under a name (:func:`register`) and is backed by a value source, a
callable returning the true tilt ``(rho_deg, tau_deg)`` (e.g. from the twin's world). It is
simulated lazily in the caller's thread: answers are queued with the monotonic time they are
complete on the wire, and reads return what is due (no threads, nothing to start or stop).

Faults (:meth:`SerialEmulator.inject`), for the next ``count`` answers (None: until cleared):
``silence`` (no answer), ``slow`` (answer ``delay_s`` late), ``garble`` (framing kept, content
corrupted), ``truncate`` (only the first half sent), ``bad_checksum`` (RION: checksum + 1),
``noise`` (junk bytes before the answer), ``stuck`` (the value freezes). :meth:`disconnect`
drops the port for ``for_s`` seconds (open ports fail; reopening works afterwards). A port
opened with another baudrate or parity than the emulator's sees garbage and is not understood.
"""

from __future__ import annotations

import abc
import sys
import threading
import time
import types
from typing import Callable

import serial

from drivers.inclinometer_ascii import format_ags_reply
from drivers.inclinometer_rion import (CMD_READ_ANGLES, CMD_SET_ZERO, HEADER, REPLY_BIT, encode_bcd_angle,
                                       rion_checksum, rion_frame)
from mocks.faults import FaultBook

__all__ = ["SerialEmulator", "AgsEmulator", "RionEmulator", "SimSerial", "register", "unregister",
           "get_emulator", "FAULTS"]

FAULTS = ("silence", "slow", "garble", "truncate", "bad_checksum", "noise", "stuck")
_BYTE_TIME_S = 11 / 9600  # one 8E1 character at 9600 baud


class SerialEmulator(abc.ABC):
    """Base of the emulated serial devices.

    tilt_source: () -> (rho_deg, tau_deg), the true tilt; bias_deg is added (reading = true
    tilt + bias, as base.py says). baudrate/parity: the device's line settings.
    latency_s: time from the end of a request to the start of the answer.
    """

    def __init__(self, tilt_source: Callable[[], tuple[float, float]], *, bias_deg=(0.0, 0.0),
                 baudrate: int = 9600, parity: str = "N", latency_s: float = 0.002):
        self.tilt_source = tilt_source
        self.bias_deg = (float(bias_deg[0]), float(bias_deg[1]))
        self.baudrate = baudrate
        self.parity = parity
        self.latency_s = float(latency_s)
        self.lock = threading.RLock()
        self.faults = FaultBook(FAULTS, self.lock)
        self.epoch = 0
        self.down_until = 0.0
        self.requests: list[bytes] = []
        self._stuck_value: tuple[float, float] | None = None
        self.offset_deg = [0.0, 0.0]

    # ----------------------------------------------------------------- fault control
    def inject(self, fault: str, count: int | None = None, **params) -> None:
        """Turn ``fault`` on for the next ``count`` answers (None: until :meth:`clear`)."""
        with self.lock:
            self.faults.inject(fault, count, **params)
            if fault == "stuck":
                self._stuck_value = None

    def clear(self, fault: str | None = None) -> None:
        """Turn one fault (or all) off."""
        self.faults.clear(fault)

    def disconnect(self, for_s: float) -> None:
        """Drop off the line now; open ports fail from now on, reopening works after ``for_s`` s."""
        with self.lock:
            self.epoch += 1
            self.down_until = time.monotonic() + float(for_s)

    def is_down(self, now: float) -> bool:
        return now < self.down_until

    # ------------------------------------------------------------------------ values
    def reading(self) -> tuple[float, float]:
        """What the sensor reports now: true tilt + bias - zero offset (deg); frozen when stuck."""
        if "stuck" in self.faults:
            if self._stuck_value is None:
                self._stuck_value = self._live()
            return self._stuck_value
        return self._live()

    def _live(self) -> tuple[float, float]:
        rho, tau = self.tilt_source()
        return (rho + self.bias_deg[0] - self.offset_deg[0], tau + self.bias_deg[1] - self.offset_deg[1])

    # ------------------------------------------------------------------- wire traffic
    def deliver(self, reply: bytes, now: float, out: list) -> None:
        """Queue ``reply`` on ``out`` as (due_time, bytes), with the faults applied."""
        if not reply:
            return
        if self.faults.take("silence") is not None:
            return
        delay = self.latency_s
        slow = self.faults.take("slow")
        if slow is not None:
            delay += float(slow.get("delay_s", 0.5))
        if self.faults.take("garble") is not None:
            reply = self.garble(reply)
        if self.faults.take("bad_checksum") is not None:
            reply = reply[:-1] + bytes([(reply[-1] + 1) & 0xFF])
        if self.faults.take("truncate") is not None:
            reply = reply[: len(reply) // 2]
        if self.faults.take("noise") is not None:
            reply = b"\x00\xff\x13" + reply
        out.append((now + delay + len(reply) * _BYTE_TIME_S, reply))

    def garble(self, reply: bytes) -> bytes:
        """Corrupt the content of ``reply`` keeping its framing (overridden per protocol)."""
        return bytes(b ^ 0x5A for b in reply)

    @abc.abstractmethod
    def receive(self, data: bytes, now: float, out: list) -> None:
        """Handle bytes written by the host (queue answers on ``out``)."""

    def tick(self, now: float, out: list) -> None:
        """Spontaneous output up to ``now`` (free-running devices)."""


class AgsEmulator(SerialEmulator):
    """BEI/Posital AGS-style ASCII inclinometer (9600 8E1), see drivers.inclinometer_ascii.

    free_running: start in the factory free-running mode (an answer every ``period_s`` s).
    """

    def __init__(self, tilt_source, *, free_running: bool = False, period_s: float = 0.1, **kw):
        kw.setdefault("parity", "E")
        super().__init__(tilt_source, **kw)
        self.free_running = free_running
        self.period_s = float(period_s)
        self._next_emit = time.monotonic()
        self._inbuf = b""
        self.setup_level = False
        self.filter_cmd = b"M0"
        self._await_axis = False

    def answer(self) -> bytes:
        x, y = self.reading()
        return format_ags_reply(max(-99.999, min(99.999, x)), max(-99.999, min(99.999, y)))

    def garble(self, reply: bytes) -> bytes:
        return bytes(b"#"[0] if chr(b).isdigit() else b for b in reply)

    def tick(self, now: float, out: list) -> None:
        if not self.free_running:
            return
        while self._next_emit <= now:
            self.deliver(self.answer(), self._next_emit, out)
            self._next_emit += self.period_s

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while self._inbuf:
            buf = self._inbuf
            if buf[:1] in (b"\r", b"\n"):
                self._inbuf = buf[1:]
                continue
            if self._await_axis:
                self._await_axis = False
                self._inbuf = buf[1:]
                self._zero_axis(buf[:1], now, out)
                continue
            if buf.startswith(b"p"):
                if len(buf) < 4:
                    return
                self._inbuf = buf[4:]
                if buf[:4] == b"prog" and not self.free_running:
                    self.setup_level = True
                    self.deliver(b"P", now, out)
                continue
            if buf.startswith(b"M1"):
                if len(buf) < 4:
                    return
                self._inbuf = buf[4:]
                self._setup_cmd(buf[:4], now, out)
                continue
            if buf.startswith(b"M0"):
                self._inbuf = buf[2:]
                self._setup_cmd(b"M0", now, out)
                continue
            self._inbuf = buf[1:]
            self._single(buf[:1], now, out)

    def _single(self, c: bytes, now: float, out: list) -> None:
        if c == b"R":
            self.deliver(self.answer(), now, out)
        elif c == b"f":
            self.free_running = False
            out.append((now + self.latency_s, b"f"))
        elif c == b"F":
            self.free_running = True
            self._next_emit = now + self.latency_s
        elif c == b"n" and self.setup_level:
            self._await_axis = True
            out.append((now + self.latency_s, b"n"))
        elif c == b"N" and self.setup_level:
            self.offset_deg = [0.0, 0.0]
            out.append((now + self.latency_s, b"N"))

    def _setup_cmd(self, cmd: bytes, now: float, out: list) -> None:
        if not self.setup_level:
            return
        if cmd == b"M0" or (cmd[2:].isdigit() and int(cmd[2:]) >= 1):
            self.filter_cmd = cmd
            out.append((now + self.latency_s, cmd))
        else:
            out.append((now + self.latency_s, b"E"))

    def _zero_axis(self, axis: bytes, now: float, out: list) -> None:
        if axis not in (b"x", b"y"):
            out.append((now + self.latency_s, b"E"))
            return
        i = 0 if axis == b"x" else 1
        self.offset_deg[i] += self._live()[i]
        label = b"OffsetX=" if i == 0 else b"OffsetY="
        out.append((now + self.latency_s, label + f"{self.offset_deg[i]:+07.3f}".encode() + b"\r\n"))


class RionEmulator(SerialEmulator):
    """RION-style binary inclinometer at bus ``address`` (9600 8N1), see drivers.inclinometer_rion.
    axes: 2 (X, Y: 6 data bytes) or 3 (pitch, roll, heading: 9 data bytes, heading from
    ``heading_source``)."""

    def __init__(self, tilt_source, *, address: int = 0, axes: int = 2,
                 heading_source: Callable[[], float] = lambda: 0.0, **kw):
        super().__init__(tilt_source, **kw)
        self.address = address
        self.axes = axes
        self.heading_source = heading_source
        self._inbuf = b""

    def answer(self) -> bytes:
        x, y = self.reading()
        angles = [x, y] + ([self.heading_source()] if self.axes == 3 else [])
        data = b"".join(encode_bcd_angle(max(-999.99, min(999.99, a))) for a in angles)
        return rion_frame(self.address, CMD_READ_ANGLES | REPLY_BIT, data)

    def garble(self, reply: bytes) -> bytes:
        data = bytes([0xAB] * (len(reply) - 5))  # not BCD; framing and checksum kept valid
        body = reply[1:4] + data
        return reply[:1] + body + bytes([rion_checksum(body)])

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while self._inbuf:
            start = self._inbuf.find(bytes([HEADER]))
            if start < 0:
                self._inbuf = b""
                return
            buf = self._inbuf[start:]
            if len(buf) < 2 or len(buf) < buf[1] + 1:
                self._inbuf = buf
                return
            frame, self._inbuf = buf[: buf[1] + 1], buf[buf[1] + 1:]
            if len(frame) < 5 or rion_checksum(frame[1:-1]) != frame[-1] or frame[2] != self.address:
                continue
            self._command(frame[3], frame[4:-1], now, out)

    def _command(self, cmd: int, data: bytes, now: float, out: list) -> None:
        if cmd == CMD_READ_ANGLES:
            self.deliver(self.answer(), now, out)
        elif cmd == CMD_SET_ZERO and len(data) == 1 and data[0] in (0, 1):
            live = self._live()
            self.offset_deg = [self.offset_deg[0] + live[0], self.offset_deg[1] + live[1]] if data[0] else [0.0, 0.0]
            self.deliver(rion_frame(self.address, CMD_SET_ZERO | REPLY_BIT, b"\x00"), now, out)
        elif cmd == CMD_SET_ZERO:
            self.deliver(rion_frame(self.address, CMD_SET_ZERO | REPLY_BIT, b"\xff"), now, out)


# ------------------------------------------------------------------------------ registry
_REGISTRY: dict[str, SerialEmulator] = {}
_REG_LOCK = threading.Lock()


def register(name: str, emulator: SerialEmulator) -> str:
    """Make ``emulator`` reachable as ``sim://name``; returns that URL."""
    if not name or "/" in name or "?" in name:
        raise ValueError(f"emulator name {name!r} must be non-empty without '/' or '?'")
    with _REG_LOCK:
        _REGISTRY[name] = emulator
    return f"sim://{name}"


def unregister(name: str) -> None:
    """Forget the emulator ``name`` (no-op if unknown)."""
    with _REG_LOCK:
        _REGISTRY.pop(name, None)


def get_emulator(name: str) -> SerialEmulator:
    """The emulator registered as ``name``; KeyError listing the known ones."""
    with _REG_LOCK:
        try:
            return _REGISTRY[name]
        except KeyError:
            raise KeyError(f"no emulator 'sim://{name}' (registered: {', '.join(sorted(_REGISTRY)) or 'none'})") from None


# ---------------------------------------------------------------------- pyserial handler
class SimSerial(serial.SerialBase):
    """pyserial port talking to a registered emulator (``sim://NAME``)."""

    def open(self):
        if self._port is None:
            raise serial.SerialException("port must be configured before it can be used")
        if self.is_open:
            raise serial.SerialException("port already open")
        name = self._port.split("://", 1)[-1].split("?", 1)[0].strip("/")
        try:
            dev = get_emulator(name)
        except KeyError as exc:
            raise serial.SerialException(str(exc)) from None
        if dev.is_down(time.monotonic()):
            raise serial.SerialException(f"could not open port sim://{name}: device not present")
        self._dev = dev
        self._epoch = dev.epoch
        self._pending: list = []
        self._rx = bytearray()
        self.is_open = True

    def close(self):
        self.is_open = False

    def _reconfigure_port(self):
        """Line settings are compared with the emulator's on every transfer."""

    def _garbled_line(self) -> bool:
        parity = {serial.PARITY_NONE: "N", serial.PARITY_EVEN: "E", serial.PARITY_ODD: "O"}.get(self._parity, "?")
        return self._baudrate != self._dev.baudrate or parity != self._dev.parity

    def _check(self):
        if not self.is_open:
            raise serial.PortNotOpenError()
        if self._epoch != self._dev.epoch:
            raise serial.SerialException("device disconnected (read failed)")

    def _pump(self):
        now = time.monotonic()
        with self._dev.lock:
            self._check()
            self._dev.tick(now, self._pending)
        due = [p for p in self._pending if p[0] <= now]
        if due:
            self._pending = [p for p in self._pending if p[0] > now]
            for _, data in sorted(due, key=lambda p: p[0]):
                self._rx += bytes(b ^ 0x3C for b in data) if self._garbled_line() else data

    @property
    def in_waiting(self):
        self._pump()
        return len(self._rx)

    def read(self, size=1):
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        while True:
            self._pump()
            if len(self._rx) >= size:
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            time.sleep(0.001)
        out, self._rx = bytes(self._rx[:size]), self._rx[size:]
        return out

    def write(self, data):
        now = time.monotonic()
        data = bytes(data)
        with self._dev.lock:
            self._check()
            self._dev.requests.append(data)
            if not self._garbled_line():
                self._dev.receive(data, now + len(data) * _BYTE_TIME_S, self._pending)
        return len(data)

    def reset_input_buffer(self):
        self._pump()
        self._rx.clear()

    def reset_output_buffer(self):
        """Nothing is buffered on the way out."""


def _install_handler() -> None:
    """Register ``sim://`` with pyserial: a module ``<pkg>.protocol_sim`` exposing ``Serial``."""
    pkg = __name__
    mod = types.ModuleType(f"{pkg}.protocol_sim")
    mod.Serial = SimSerial
    sys.modules[mod.__name__] = mod
    if pkg not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(pkg)


_install_handler()
