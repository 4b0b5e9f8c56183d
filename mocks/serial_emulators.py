"""Wire-level emulators of the serial devices, written from the devices' manuals (not from the
drivers: nothing here imports ``drivers``), reachable two ways:

* ``sim://NAME`` through pyserial: importing this module registers the ``sim`` URL scheme (a
  protocol handler ``<this module>.protocol_sim`` in ``serial.protocol_handler_packages``), and
  :func:`register` names an emulator; the line settings of the port are compared with the
  emulator's (a wrong baud rate or parity reads garbage);
* ``socket://127.0.0.1:PORT`` through :class:`SerialTcpServer`, as a serial device server would
  pass the bytes (127.0.0.1 only; no line settings on a socket).

An emulator is simulated lazily in the caller's thread (sim://) or the server's thread
(socket://): answers are queued with the monotonic time they are complete on the wire (latency
plus one character time per byte at the emulator's line settings), reads return what is due.

Faults (:meth:`SerialEmulator.inject`), for the next ``count`` answers (None: until cleared):
``silence`` (no answer), ``slow`` (answer ``delay_s`` late), ``garble`` (framing kept, content
corrupted), ``truncate`` (only the first half sent), ``bad_checksum`` (last byte + 1), ``noise``
(junk bytes before the answer), ``stuck`` (the value freezes). :meth:`~SerialEmulator.disconnect`
drops the line for ``for_s`` seconds (open ports fail; reopening works afterwards).

Devices here:

* :class:`AgsEmulator` -- BEI "Inclinometer RS232" datasheet 20130503: 9600 8E1, free running
  at power-on (an answer every 100 ms), user level (temporary ``f``/``F``, ``R``, ``prog``,
  ``*``) and setup level (persistent ``f``/``F``, ``R``, ``V``, ``n`` + axis, ``N``, ``M0``,
  ``M1mm``, ``M2tt``, ``O``, ``B``, ``q`` reset); offset and filter changes take effect after a
  reset; ``prog`` only in polling mode; start information after a reset in polling mode;
  ``eeprom`` holds what survives a power cycle.
* :class:`RionEmulator` -- RION ``0x68`` frames (RION HCM705B manual "data format"): 9600 8N1,
  address 0, read angles (``04`` -> ``84``) with 3-byte (0.01 deg) or 4-byte (0.0001 deg)
  packed BCD per axis, set zero (``05`` -> ``85``), checksum = low byte of the sum.
"""

from __future__ import annotations

import abc
import selectors
import socket
import sys
import threading
import time
import types
from typing import Callable

import serial

from mocks.faults import FaultBook

__all__ = ["SerialEmulator", "AgsEmulator", "RionEmulator", "SimSerial", "SerialTcpServer", "LocalServer", "register",
           "unregister", "get_emulator", "FAULTS", "line_byte_time_s"]

FAULTS = ("silence", "slow", "garble", "truncate", "bad_checksum", "noise", "stuck")


def line_byte_time_s(baudrate: int, bytesize: int = 8, parity: str = "N", stopbits: float = 1) -> float:
    """Seconds one character takes on the line: start bit, data bits, parity bit, stop bits."""
    return (1 + bytesize + (parity != "N") + stopbits) / baudrate


class SerialEmulator(abc.ABC):
    """Base of the emulated serial devices: line settings, faults, the answer queue.

    baudrate / bytesize / parity / stopbits: the device's line settings. latency_s: from the end
    of a request to the start of the answer.
    """

    def __init__(self, *, baudrate: int = 9600, bytesize: int = 8, parity: str = "N", stopbits: float = 1,
                 latency_s: float = 0.002):
        self.baudrate = int(baudrate)
        self.bytesize = int(bytesize)
        self.parity = parity
        self.stopbits = stopbits
        self.latency_s = float(latency_s)
        self.lock = threading.RLock()
        self.faults = FaultBook(FAULTS, self.lock)
        self.epoch = 0
        self.down_until = 0.0
        self.requests: list[bytes] = []

    @property
    def byte_time_s(self) -> float:
        return line_byte_time_s(self.baudrate, self.bytesize, self.parity, self.stopbits)

    # ----------------------------------------------------------------- fault control
    def inject(self, fault: str, count: int | None = None, **params) -> None:
        """Turn ``fault`` on for the next ``count`` answers (None: until :meth:`clear`)."""
        self.faults.inject(fault, count, **params)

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

    # ------------------------------------------------------------------- wire traffic
    def deliver(self, reply: bytes, now: float, out: list, *, faults: bool = True) -> None:
        """Queue ``reply`` on ``out`` as (due_time, bytes), with the faults applied (unless
        ``faults`` is False: echoes and control answers)."""
        if not reply:
            return
        delay = self.latency_s
        if faults:
            if self.faults.take("silence") is not None:
                return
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
        out.append((now + delay + len(reply) * self.byte_time_s, reply))

    def garble(self, reply: bytes) -> bytes:
        """Corrupt the content of ``reply`` keeping its framing (overridden per protocol)."""
        return bytes(b ^ 0x5A for b in reply)

    @abc.abstractmethod
    def receive(self, data: bytes, now: float, out: list) -> None:
        """Handle bytes written by the host (queue answers on ``out``)."""

    def tick(self, now: float, out: list) -> None:
        """Spontaneous output up to ``now`` (free-running devices)."""


class _TiltSensor(SerialEmulator):
    """An inclinometer: ``tilt_source() -> (rho_deg, tau_deg)`` is the true tilt; ``bias_deg``
    is added (reading = true tilt + bias) and the sensor's zero offset subtracted."""

    def __init__(self, tilt_source: Callable[[], tuple[float, float]], *, bias_deg=(0.0, 0.0), **kw):
        super().__init__(**kw)
        self.tilt_source = tilt_source
        self.bias_deg = (float(bias_deg[0]), float(bias_deg[1]))
        self.offset_deg = [0.0, 0.0]
        self._stuck_value: tuple[float, float] | None = None

    def inject(self, fault: str, count: int | None = None, **params) -> None:
        with self.lock:
            super().inject(fault, count, **params)
            if fault == "stuck":
                self._stuck_value = None

    def raw(self) -> tuple[float, float]:
        """The sensor's angles before its zero offset (deg): true tilt + bias."""
        rho, tau = self.tilt_source()
        return rho + self.bias_deg[0], tau + self.bias_deg[1]

    def reading(self) -> tuple[float, float]:
        """What the sensor reports now (deg); frozen while ``stuck``."""
        if "stuck" in self.faults:
            if self._stuck_value is None:
                self._stuck_value = self._live()
            return self._stuck_value
        return self._live()

    def _live(self) -> tuple[float, float]:
        x, y = self.raw()
        return x - self.offset_deg[0], y - self.offset_deg[1]


# ----------------------------------------------------------------------------------- AGS
def _ags_number(deg: float) -> bytes:
    """``±xx.xxx`` (datasheet 8.2: sign, two integer digits, point, three decimals), clipped to
    the format's range."""
    deg = max(-99.999, min(99.999, float(deg)))
    sign = "-" if deg < 0 and round(abs(deg), 3) > 0 else "+"
    whole, frac = divmod(int(round(abs(deg) * 1000)), 1000)
    return f"{sign}{whole:02d}.{frac:03d}".encode("ascii")


class AgsEmulator(_TiltSensor):
    """BEI/Posital AGS inclinometer (see the module docstring).

    free_running: the power-on mode stored in the EEPROM (factory: True). period_s: interval of
    the free-running output (factory 100 ms). version: the four lines ``V`` answers.
    """

    START_INFO = b"AGS start: query mode\r\n"

    def __init__(self, tilt_source, *, free_running: bool = True, period_s: float = 0.1,
                 version: tuple[str, ...] = ("AGS010-2-S1", "SN:0001-001", "HV:01.0", "SV:01.2"), **kw):
        kw.setdefault("parity", "E")
        super().__init__(tilt_source, **kw)
        self.period_s = float(period_s)
        self.version = version
        #: what survives a power cycle (datasheet 10: every setup-level setting is stored)
        self.eeprom = {"free_running": bool(free_running), "offset": [0.0, 0.0], "filter": b"M0", "rate": b"",
                       "baud": b""}
        self.setup_level = False
        self.free_running = bool(free_running)
        self.filter_cmd = b"M0"
        self._history: list[tuple[float, float]] = []
        self._next_emit = time.monotonic()
        self._inbuf = b""
        self._await_axis = False
        self.resets = 0

    # ------------------------------------------------------------------- readings
    def answer(self) -> bytes:
        x, y = self._filtered(self.reading())
        return b"X=" + _ags_number(x) + b"\r\nY=" + _ags_number(y) + b"\r\n"

    def _filtered(self, xy: tuple[float, float]) -> tuple[float, float]:
        """The active output filter (datasheet 10, footnote 10): moving average over mm values or
        first-order low pass (new = (old (tt - 1) + value) / tt)."""
        f = self.filter_cmd
        if f[:2] == b"M1" and int(f[2:]) >= 2:
            self._history = (self._history + [xy])[-int(f[2:]):]
            n = len(self._history)
            return sum(h[0] for h in self._history) / n, sum(h[1] for h in self._history) / n
        if f[:2] == b"M2" and int(f[2:]) >= 2:
            tt = int(f[2:])
            old = self._history[-1] if self._history else xy
            new = ((old[0] * (tt - 1) + xy[0]) / tt, (old[1] * (tt - 1) + xy[1]) / tt)
            self._history = [new]
            return new
        return xy

    def garble(self, reply: bytes) -> bytes:
        return bytes(ord("#") if chr(b).isdigit() else b for b in reply)

    def tick(self, now: float, out: list) -> None:
        if not self.free_running:
            self._next_emit = now
            return
        while self._next_emit <= now:
            self.deliver(self.answer(), self._next_emit, out)
            self._next_emit += self.period_s

    # --------------------------------------------------------------------- commands
    def _echo(self, data: bytes, now: float, out: list) -> None:
        out.append((now + self.latency_s + len(data) * self.byte_time_s, data))

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while self._inbuf:
            buf = self._inbuf
            if buf[:1] in (b"\r", b"\n", b" "):
                self._inbuf = buf[1:]
                continue
            if self._await_axis:
                self._await_axis = False
                self._inbuf = buf[1:]
                self._zero_axis(buf[:1], now, out)
                continue
            if buf[:1] == b"p":
                if len(buf) < 4 and b"prog".startswith(buf):
                    return  # wait for the rest of "prog"
                self._inbuf = buf[4:] if buf.startswith(b"prog") else buf[1:]
                if buf.startswith(b"prog") and not self.free_running and not self.setup_level:
                    self.setup_level = True  # datasheet 9, footnote 3: only in polling mode
                    self._echo(b"P", now, out)
                continue
            if buf[:1] in (b"M", b"O", b"B") and self.setup_level:
                need = {b"M": 2 if buf[1:2] == b"0" else 4, b"O": 2, b"B": 2}[buf[:1]]
                if len(buf) < need:
                    return
                self._inbuf = buf[need:]
                self._setup_value(buf[:need], now, out)
                continue
            self._inbuf = buf[1:]
            self._single(buf[:1], now, out)

    def _single(self, c: bytes, now: float, out: list) -> None:
        if c == b"R":
            self.deliver(self.answer(), now, out)
        elif c == b"f":
            self.free_running = False
            if self.setup_level:
                self.eeprom["free_running"] = False  # datasheet 10: "permanent polling mode"
            self._echo(b"f", now, out)
        elif c == b"F":
            self.free_running = True
            self._next_emit = now + self.latency_s
            if self.setup_level:
                self.eeprom["free_running"] = True
        elif c == b"*":
            self._echo((b"S" if self.setup_level else b"U") + b"U", now, out)
        elif not self.setup_level or self.free_running:
            return  # the remaining commands are setup-level, polling mode only
        elif c == b"n":
            self._await_axis = True
            self._echo(b"n", now, out)
        elif c == b"N":
            self.eeprom["offset"] = [0.0, 0.0]
            self._echo(b"N", now, out)
        elif c == b"V":
            self.deliver(b"".join(v.encode() + b"\r\n" for v in self.version), now, out, faults=False)
        elif c == b"q":
            self._echo(b"q", now, out)
            self._reset(now + self.latency_s + self.byte_time_s, out)

    def _setup_value(self, cmd: bytes, now: float, out: list) -> None:
        if cmd[:1] == b"M":
            ok = cmd == b"M0" or (cmd[1:2] in (b"1", b"2") and cmd[2:].isdigit() and (int(cmd[2:]) == 0
                                                                                     or 2 <= int(cmd[2:]) <= 40))
            if ok:
                self.eeprom["filter"] = cmd
        else:
            ok = cmd[1:].isdigit()
            if ok:
                self.eeprom["rate" if cmd[:1] == b"O" else "baud"] = cmd
        self._echo(cmd if ok else b"E", now, out)

    def _zero_axis(self, axis: bytes, now: float, out: list) -> None:
        if axis not in (b"x", b"y"):
            self._echo(b"E", now, out)
            return
        i = 0 if axis == b"x" else 1
        offset = self.raw()[i]  # the actual angle becomes zero; the answer is the internal offset
        self.eeprom["offset"][i] = offset
        self._echo((b"OffsetX=" if i == 0 else b"OffsetY=") + _ags_number(offset), now, out)

    def _reset(self, now: float, out: list) -> None:
        """Software reset / power-on: user level, the EEPROM's mode, offsets and filter."""
        self.resets += 1
        self.setup_level = False
        self._await_axis = False
        self.free_running = self.eeprom["free_running"]
        self.offset_deg = list(self.eeprom["offset"])
        self.filter_cmd = self.eeprom["filter"]
        self._history = []
        self._next_emit = now + 0.05
        if not self.free_running:
            out.append((now + 0.05 + len(self.START_INFO) * self.byte_time_s, self.START_INFO))

    def power_cycle(self) -> None:
        """Switch the sensor off and on (what the EEPROM holds comes back)."""
        with self.lock:
            self._inbuf = b""
            self._reset(time.monotonic(), [])


# ---------------------------------------------------------------------------------- RION
def _rion_sum(body: bytes) -> int:
    """The low byte of the sum of LEN .. last data byte."""
    total = 0
    for b in body:
        total += b
    return total % 256


def _rion_bcd(deg: float, nbytes: int) -> bytes:
    """Packed BCD: sign nibble (1 negative), 3 integer digits, 2 (3 bytes) or 4 (4 bytes) decimals."""
    decimals = 2 * nbytes - 4
    limit = 1000.0 - 10.0 ** -decimals
    deg = max(-limit, min(limit, float(deg)))
    units = int(round(abs(deg) * 10 ** decimals))
    text = ("1" if deg < 0 and units else "0") + f"{units:0{2 * nbytes - 1}d}"
    return bytes.fromhex(text)


class RionEmulator(_TiltSensor):
    """RION ``0x68`` inclinometer at bus ``address`` (see the module docstring).

    axes: 2 (X, Y) or 3 (pitch, roll, heading from ``heading_source``). bytes_per_axis: 3
    (standard, 0.01 deg) or 4 (high-resolution variant, 0.0001 deg).
    """

    def __init__(self, tilt_source, *, address: int = 0, axes: int = 2, bytes_per_axis: int = 3,
                 heading_source: Callable[[], float] = lambda: 0.0, **kw):
        super().__init__(tilt_source, **kw)
        if bytes_per_axis not in (3, 4) or axes not in (2, 3):
            raise ValueError("bytes_per_axis must be 3 or 4 and axes 2 or 3")
        self.address = address
        self.axes = axes
        self.bytes_per_axis = bytes_per_axis
        self.heading_source = heading_source
        self._inbuf = b""

    def frame(self, command: int, data: bytes) -> bytes:
        body = bytes([4 + len(data), self.address, command]) + data
        return b"\x68" + body + bytes([_rion_sum(body)])

    def answer(self) -> bytes:
        x, y = self.reading()
        angles = [x, y] + ([self.heading_source()] if self.axes == 3 else [])
        return self.frame(0x84, b"".join(_rion_bcd(a, self.bytes_per_axis) for a in angles))

    def garble(self, reply: bytes) -> bytes:
        data = bytes([0xAB] * (len(reply) - 5))  # not BCD; framing and checksum kept valid
        body = reply[1:4] + data
        return reply[:1] + body + bytes([_rion_sum(body)])

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while self._inbuf:
            start = self._inbuf.find(b"\x68")
            if start < 0:
                self._inbuf = b""
                return
            buf = self._inbuf[start:]
            if len(buf) < 2 or len(buf) < buf[1] + 1:
                self._inbuf = buf
                return
            frame, self._inbuf = buf[: buf[1] + 1], buf[buf[1] + 1:]
            if len(frame) < 5 or _rion_sum(frame[1:-1]) != frame[-1] or frame[2] != self.address:
                continue
            self._command(frame[3], frame[4:-1], now, out)

    def _command(self, cmd: int, data: bytes, now: float, out: list) -> None:
        if cmd == 0x04:
            self.deliver(self.answer(), now, out)
        elif cmd == 0x05 and len(data) == 1 and data[0] in (0, 1):
            if data[0]:
                self.offset_deg = list(self.raw())  # relative zero: the attitude now reads 0
            else:
                self.offset_deg = [0.0, 0.0]  # absolute zero
            self.deliver(self.frame(0x85, b"\x00"), now, out)
        elif cmd == 0x05:
            self.deliver(self.frame(0x85, b"\xff"), now, out)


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


class _Line:
    """The host end of an emulated line: pending answers and received bytes."""

    def __init__(self, dev: SerialEmulator):
        self.dev = dev
        self.epoch = dev.epoch
        self.pending: list = []
        self.rx = bytearray()

    def alive(self) -> bool:
        return self.epoch == self.dev.epoch

    def pump(self, garbled: bool = False) -> None:
        now = time.monotonic()
        with self.dev.lock:
            if self.alive():
                self.dev.tick(now, self.pending)
        due = [p for p in self.pending if p[0] <= now]
        if due:
            self.pending = [p for p in self.pending if p[0] > now]
            for _, data in sorted(due, key=lambda p: p[0]):
                self.rx += bytes(b ^ 0x3C for b in data) if garbled else data

    def send(self, data: bytes, understood: bool = True) -> None:
        now = time.monotonic()
        with self.dev.lock:
            self.dev.requests.append(bytes(data))
            if understood:
                self.dev.receive(bytes(data), now + len(data) * self.dev.byte_time_s, self.pending)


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
        self._line = _Line(dev)
        self.is_open = True

    def close(self):
        self.is_open = False

    def _reconfigure_port(self):
        """Line settings are compared with the emulator's on every transfer."""

    def _garbled_line(self) -> bool:
        dev = self._line.dev
        parity = {serial.PARITY_NONE: "N", serial.PARITY_EVEN: "E", serial.PARITY_ODD: "O"}.get(self._parity, "?")
        return self._baudrate != dev.baudrate or parity != dev.parity or self._bytesize != dev.bytesize

    def _check(self):
        if not self.is_open:
            raise serial.PortNotOpenError()
        if not self._line.alive():
            raise serial.SerialException("device disconnected (read failed)")

    @property
    def in_waiting(self):
        self._check()
        self._line.pump(self._garbled_line())
        return len(self._line.rx)

    def read(self, size=1):
        self._check()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        line = self._line
        while True:
            self._check()
            line.pump(self._garbled_line())
            if len(line.rx) >= size:
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            time.sleep(0.001)
        out, line.rx = bytes(line.rx[:size]), line.rx[size:]
        return out

    def write(self, data):
        self._check()
        self._line.send(bytes(data), understood=not self._garbled_line())
        return len(data)

    def reset_input_buffer(self):
        self._check()
        self._line.pump(self._garbled_line())
        self._line.rx.clear()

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


# -------------------------------------------------------------------- serial over TCP
def _closed_by_peer(sock: socket.socket) -> bool:
    """True when the peer has closed ``sock`` (a non-blocking peek reads end of file)."""
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


class LocalServer(abc.ABC):
    """A server on 127.0.0.1 with ``start()`` / ``stop()``, used as a context manager."""

    @abc.abstractmethod
    def start(self):
        """Bind and serve in the background; returns ``self``."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop serving and close the socket."""

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False


class SerialTcpServer(LocalServer):
    """Serve ``emulator`` on ``socket://127.0.0.1:PORT`` as a serial device server would: the
    bytes of one client at a time go to the device, its answers back. ``port`` 0 picks a free one;
    ``url`` says where to connect. The emulator's ``disconnect`` closes the client and refuses new
    ones while it is down. Start/stop, or use as a context manager.
    """

    def __init__(self, emulator: SerialEmulator, port: int = 0, host: str = "127.0.0.1"):
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError("emulators listen on 127.0.0.1 only")
        self.emulator = emulator
        self.host = "127.0.0.1"
        self.requested_port = int(port)
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.url = ""
        self.port = 0

    def start(self) -> "SerialTcpServer":
        lst = socket.socket()
        lst.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        lst.bind((self.host, self.requested_port))
        lst.listen(4)
        lst.setblocking(False)
        self._listener = lst
        self.port = lst.getsockname()[1]
        self.url = f"socket://{self.host}:{self.port}"
        self._thread = threading.Thread(target=self._serve, name=f"serial-tcp-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None

    def _serve(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._listener, selectors.EVENT_READ)
        client: socket.socket | None = None
        line: _Line | None = None
        dev = self.emulator
        while not self._stop.is_set():
            for key, _ in sel.select(timeout=0.002):
                if key.fileobj is self._listener:
                    try:
                        conn, _ = self._listener.accept()
                    except OSError:
                        continue
                    if client is not None and _closed_by_peer(client):
                        sel.unregister(client)
                        client.close()
                        client = line = None
                    if client is not None or dev.is_down(time.monotonic()):
                        conn.close()  # one client at a time; none while the device is off the line
                        continue
                    conn.setblocking(False)
                    client, line = conn, _Line(dev)
                    sel.register(client, selectors.EVENT_READ)
                else:
                    try:
                        data = client.recv(4096)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:
                        data = b""
                    if not data:
                        sel.unregister(client)
                        client.close()
                        client = line = None
                        continue
                    line.send(data)
            if client is not None and line is not None:
                if not line.alive():
                    sel.unregister(client)
                    client.close()
                    client = line = None
                    continue
                line.pump()
                if line.rx:
                    try:
                        sent = client.send(bytes(line.rx))
                        del line.rx[:sent]
                    except (BlockingIOError, InterruptedError):
                        pass
                    except OSError:
                        sel.unregister(client)
                        client.close()
                        client = line = None
        if client is not None:
            client.close()
        sel.close()

