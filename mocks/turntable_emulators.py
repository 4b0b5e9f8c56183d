"""Wire-level emulators of the turntable: a Newport-style controller and a Briter-style encoder.

Both read and move one :class:`SimulatedTable`: the twin's turntable mechanics
(:class:`mocks.world.TurntableMotion`: trapezoidal speed profile, acceleration, backlash, encoder
periodic error and resolution) on a time line in seconds, by default the computer's monotonic
clock (so a move takes as long as it would on the real table).

* :class:`NewportEmulator` is a :class:`mocks.serial_emulators.SerialEmulator`: register it with
  :func:`mocks.serial_emulators.register` and open ``sim://NAME`` (19200 8N1 by default). It
  speaks the ESP300-style commands of :mod:`drivers.turntable_newport` (``nPA``, ``nTP?``,
  ``nMD?``, ``nOR``, ``nST``, ``TE?``, ``TB?``). Faults: those of the serial emulators (silence,
  slow, garble, truncate, noise, disconnect), ``stuck`` (motion-done stays 0: the axis never
  reports the end of a move) and :meth:`NewportEmulator.fail_next_move` (the next move is refused
  with an axis error, e.g. 103 following error).
* :class:`BriterEncoderEmulator` is the pymodbus RTU-over-TCP server with the raw fault proxy of
  :class:`mocks.modbus_emulators.MetModbusEmulator` (127.0.0.1 only), serving the encoder map of
  :mod:`drivers.turntable_encoder`: position count, set-zero and direction registers. Faults:
  silence, slow, bad_checksum, truncate, garble (a well-formed reply with the wrong content),
  stuck (the count freezes), disconnect.
"""

from __future__ import annotations

import math
import re
import threading
import time
from typing import Callable

import numpy as np
from pymodbus.constants import ExcCodes

from drivers.met_modbus import RegisterMap, encode_field, modbus_crc
from drivers.turntable_encoder import DIRECTIONS, EncoderMap, load_encoder_map
from drivers.turntable_newport import AXIS_ERRORS, error_message
from mocks.faults import FaultBook
from mocks.modbus_emulators import MODBUS_FAULTS, MetModbusEmulator
from mocks.serial_emulators import SerialEmulator
from mocks.world import TurntableModel, TurntableMotion

__all__ = ["SimulatedTable", "NewportEmulator", "BriterEncoderEmulator", "ENCODER_FAULTS", "fast_table_model"]

ENCODER_FAULTS = MODBUS_FAULTS + ("garble",)


def fast_table_model(**changes) -> TurntableModel:
    """A quick table for tests: 360 deg/s, 1440 deg/s^2 (a 90 deg move takes 0.5 s), the twin's
    backlash (3"), 1" encoder quantum and periodic error (2", 0.5"); ``changes`` override."""
    kw = {"max_speed_deg_s": 360.0, "accel_deg_s2": 1440.0}
    kw.update(changes)
    return TurntableModel(**kw)


class SimulatedTable:
    """One turntable shared by the emulated controller and encoder (thread-safe).

    model: mechanics (default :func:`fast_table_model`); seed: phases of the encoder's periodic
    error. motion / time_source: use an existing :class:`TurntableMotion` on its own time line
    (seconds, e.g. a twin world's clock) instead. Angles in degrees, unwrapped.
    """

    def __init__(self, model: TurntableModel | None = None, *, seed: int = 0, motion: TurntableMotion | None = None,
                 time_source: Callable[[], float] | None = None):
        if motion is None:
            model = model or fast_table_model()
            phases = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7AB1E])).uniform(
                0, 2 * math.pi, len(model.encoder_error_arcsec))
            motion = TurntableMotion(model, phases)
        if time_source is None:
            t0 = time.monotonic()
            time_source = lambda: time.monotonic() - t0  # noqa: E731
        self.motion = motion
        self.time_source = time_source
        self.lock = threading.RLock()

    def now(self) -> float:
        """Seconds on the table's time line."""
        return float(self.time_source())

    def command(self, target_deg: float) -> float:
        """Start a motor move to ``target_deg`` (mod 360, the shorter way); its duration (s)."""
        with self.lock:
            return self.motion.command(self.now(), float(target_deg))

    def home(self) -> float:
        """Move to 0 (the home position); its duration (s)."""
        return self.command(0.0)

    def stop(self) -> None:
        """Stop where the motor is now."""
        with self.lock:
            t = self.now()
            self.motion.command(t, self.motion.motor_deg(t) % 360.0)

    def motor_deg(self) -> float:
        with self.lock:
            return self.motion.motor_deg(self.now())

    def table_deg(self) -> float:
        with self.lock:
            return self.motion.table_deg(self.now())

    def moving(self) -> bool:
        with self.lock:
            return self.motion.moving(self.now())

    def encoder_deg(self) -> float:
        """What an encoder on the table axis sees (deg, unwrapped): table angle + periodic error,
        quantised to the model's resolution."""
        with self.lock:
            t = self.now()
            wrapped = self.motion.encoder_deg(t)
            table = self.motion.table_deg(t)
        return wrapped + 360.0 * round((table - wrapped) / 360.0)


# --------------------------------------------------------------------------- controller
_COMMAND = re.compile(rb"(\d*)([A-Z]{2})(\??)(.*)")


class NewportEmulator(SerialEmulator):
    """ESP300-style controller of ``table`` on ``axis`` (see the module docstring).

    ``errors`` is the controller's error FIFO (codes, oldest first); ``commands`` every command
    line it received (without CR).
    """

    def __init__(self, table: SimulatedTable, *, axis: int = 1, baudrate: int = 19200, parity: str = "N",
                 latency_s: float = 0.002):
        super().__init__(lambda: (0.0, 0.0), baudrate=baudrate, parity=parity, latency_s=latency_s)
        self.table = table
        self.axis = int(axis)
        self.errors: list[int] = []
        self.commands: list[bytes] = []
        self._inbuf = b""
        self._refuse: int | None = None

    def fail_next_move(self, code: int = 3) -> None:
        """Refuse the next PA/OR with axis error ``code`` (e.g. 3 following error, 4 + limit)."""
        if code not in AXIS_ERRORS:
            raise ValueError(f"unknown axis error {code} (known: {sorted(AXIS_ERRORS)})")
        self._refuse = code

    def garble(self, reply: bytes) -> bytes:
        return bytes(b"#"[0] if chr(b).isdigit() else b for b in reply)

    def receive(self, data: bytes, now: float, out: list) -> None:
        self._inbuf += data
        while b"\r" in self._inbuf:
            line, _, self._inbuf = self._inbuf.partition(b"\r")
            self.commands.append(line)
            for cmd in line.split(b";"):
                self._command(cmd.strip(b" \n"), now, out)

    def _error(self, code: int) -> None:
        self.errors.append(code)

    def _command(self, cmd: bytes, now: float, out: list) -> None:
        if not cmd:
            return
        m = _COMMAND.fullmatch(cmd)
        if m is None:
            return self._error(6)
        axis_txt, name, query, param = m.groups()
        if name == b"TE" and query:
            self.deliver(f"{self.errors.pop(0) if self.errors else 0}\r\n".encode(), now, out)
            return
        if name == b"TB" and query:
            code = self.errors.pop(0) if self.errors else 0
            self.deliver(f"{code}, {int(now * 2500) % 10**9}, {error_message(code).upper()}\r\n".encode(), now, out)
            return
        if name not in (b"PA", b"TP", b"MD", b"OR", b"ST"):
            return self._error(6)
        if not axis_txt:
            return self._error(37)
        if int(axis_txt) != self.axis:
            return self._error(9)
        if name == b"TP" and query:
            self.deliver(f"{self.table.motor_deg() % 360.0:.5f}\r\n".encode(), now, out)
        elif name == b"MD" and query:
            done = not self.table.moving() and "stuck" not in self.faults
            self.deliver(b"1\r\n" if done else b"0\r\n", now, out)
        elif name == b"PA":
            self._move(param, now)
        elif name == b"OR":
            self._move(None, now)
        elif name == b"ST":
            self.table.stop()
        else:
            self._error(6)

    def _move(self, param: bytes | None, now: float) -> None:
        if param is not None:
            try:
                target = float(param)
            except ValueError:
                return self._error(38 if not param else 7)
            if not math.isfinite(target):
                return self._error(7)
        if self._refuse is not None:
            code, self._refuse = self._refuse, None
            return self._error(100 * self.axis + code)
        if param is None:
            self.table.home()
        else:
            self.table.command(target)


# ------------------------------------------------------------------------------- encoder
class BriterEncoderEmulator(MetModbusEmulator):
    """Briter-style encoder on ``table`` behind a pymodbus server + fault proxy (127.0.0.1).

    encmap: register map (default ``briter_rs485``); counts_per_rev overrides its resolution;
    direction: "cw" (counts grow clockwise seen from above) or "ccw". ``writes`` lists every
    (register, value) written. Start/stop as a context manager; ``url`` is where to connect.
    """

    def __init__(self, table: SimulatedTable, encmap: EncoderMap | None = None, *, unit: int | None = None,
                 counts_per_rev: int | None = None, direction: str = "cw"):
        encmap = encmap or load_encoder_map("briter_rs485")
        if counts_per_rev is not None:
            encmap = encmap.with_counts_per_rev(counts_per_rev)
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be 'cw' or 'ccw', got {direction!r}")
        shim = RegisterMap(encmap.model, encmap.default_unit, {"position": encmap.position})
        # the met scaffolding (server + fault proxy) with this map; _action below replaces its refill
        super().__init__(shim, dict, unit=encmap.default_unit if unit is None else unit)
        self.faults = FaultBook(ENCODER_FAULTS, self.lock)  # the faults of :data:`ENCODER_FAULTS`
        self.encmap = encmap
        self.table = table
        self.direction = direction
        self.zero_count = 0
        self.writes: list[tuple[int, int]] = []
        pos = encmap.position
        self._size = max(pos.address + pos.count, encmap.zero_address + 1, encmap.direction_address + 1, 16)

    # ------------------------------------------------------------------ counts
    def raw_count(self) -> int:
        """Counts of the encoder angle, clockwise positive: encoder angle * cpr / 360."""
        return round(self.table.encoder_deg() / 360.0 * self.encmap.counts_per_rev)

    def count(self) -> int:
        """The count the position registers hold: (raw - zero) signed by the direction, modulo
        the register range (the zero stays where it was set when the direction changes)."""
        sign = 1 if self.direction == "cw" else -1
        return (sign * (self.raw_count() - self.zero_count)) % self.encmap.modulus

    async def _action(self, function_code, start_address, address, count, registers, set_values):
        """pymodbus SimDevice action: writes drive zero/direction; reads refill the count."""
        if set_values is not None:
            for i, value in enumerate(set_values):
                code = self._write(address + i, int(value))
                if code is not None:
                    return code
            return None
        with self.lock:
            stuck = "stuck" in self.faults
        if not stuck:
            pos = self.encmap.position
            regs = encode_field(pos, self.count())
            i = pos.address - start_address
            registers[i:i + len(regs)] = regs
        return None

    def _write(self, register: int, value: int):
        m = self.encmap
        pos = m.position
        self.writes.append((register, value))
        if pos.address <= register < pos.address + pos.count:
            return ExcCodes.ILLEGAL_ADDRESS
        if register == m.zero_address:
            if value != m.zero_value:
                return ExcCodes.ILLEGAL_VALUE
            self.zero_count = self.raw_count()
        elif register == m.direction_address:
            names = {v: k for k, v in m.direction_values.items()}
            if value not in names:
                return ExcCodes.ILLEGAL_VALUE
            self.direction = names[value]
        return None

    def _answer(self, client, ans: bytes) -> None:
        if len(ans) >= 4 and self.faults.take("garble") is not None:
            ans = self._garble(ans)
        super()._answer(client, ans)

    @staticmethod
    def _garble(ans: bytes) -> bytes:
        """A well-formed frame (valid CRC) with the wrong content: one register instead of two,
        or a wrong echo of a write."""
        if ans[1] in (3, 4):
            body = bytes([ans[0], ans[1], 2]) + ans[3:5]
        else:
            body = ans[:4] + bytes([ans[4] ^ 0xFF, ans[5] ^ 0xFF]) if len(ans) >= 8 else ans[:-2]
        return body + modbus_crc(body)

