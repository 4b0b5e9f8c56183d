"""Met sensor over Modbus RTU (pymodbus 3.x), with the register map as data (TOML).

A map file (``drivers/maps/*.toml``, or any path) has ``model``, ``default_unit`` and one table
``[fields.NAME]`` per quantity, NAME in ``temperature_c`` (C), ``pressure_hpa`` (hPa),
``humidity_pct`` (%):

* ``function``: 3 (holding registers) or 4 (input registers);
* ``address``: 0-based protocol address of the first register;
* ``type``: ``float32``, ``int16``, ``uint16``, ``int32`` or ``uint32``;
* ``word_order``: for 32-bit types, ``"big"`` (most significant word first) or ``"little"``;
* ``scale``: value = raw * scale (default 1);
* ``unavailable``: raw values meaning "not available" (numbers, or ``"nan"``) -> DeviceFault.

A new sensor is a new TOML file; no code. Ports: ``socket://HOST:PORT`` (RTU framing over TCP,
e.g. a serial-to-Ethernet bridge or :mod:`mocks.modbus_emulators`) or any pyserial port, a
device path or ``sim://NAME`` (RTU on the line, pymodbus's ModbusSerialClient;
:mod:`mocks.modbus_serial_emulator` emulates one).
"""

from __future__ import annotations

import math
import struct
import time
import tomllib
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from pymodbus import FramerType
from pymodbus.client import ModbusSerialClient, ModbusTcpClient
from pymodbus.exceptions import ModbusException

from drivers.base import (ChecksumError, DeviceFault, DeviceTimeout, MetReading, MetSensor, NotConnected,
                          ProtocolError, register_driver)
from drivers.serialio import SerialSettings, retry
from hil.errors import InputError

__all__ = ["RegisterField", "RegisterMap", "load_map", "MAPS_DIR", "decode_field", "encode_field",
           "modbus_crc", "ModbusMetSensor", "MapError"]

MAPS_DIR = Path(__file__).with_name("maps")
QUANTITIES = ("temperature_c", "pressure_hpa", "humidity_pct")
_TYPES = {"float32": (2, ">f"), "int16": (1, ">h"), "uint16": (1, ">H"), "int32": (2, ">i"), "uint32": (2, ">I")}


class MapError(InputError):
    """A register map file with a wrong key, type or value."""


@dataclass(frozen=True)
class RegisterField:
    """One quantity in the register map (see the module docstring for the keys)."""

    name: str
    function: int
    address: int
    type: str
    word_order: str = "big"
    scale: float = 1.0
    unavailable: tuple = ()

    @property
    def count(self) -> int:
        """Registers the field occupies."""
        return _TYPES[self.type][0]


@dataclass(frozen=True)
class RegisterMap:
    model: str
    default_unit: int
    fields: dict[str, RegisterField]


def modbus_crc(data: bytes) -> bytes:
    """CRC-16/MODBUS of ``data`` (poly 0xA001 reflected, init 0xFFFF), low byte first."""
    crc = 0xFFFF
    for b in bytes(data):
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return bytes([crc & 0xFF, crc >> 8])


def read_map_toml(name_or_path: str | Path, folder: Path, what: str) -> tuple[Path, dict]:
    """(path, parsed TOML) of a map: a built-in name in ``folder`` or a path to a .toml file.
    MapError saying which maps are built in, or where the TOML is broken."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = folder / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
        raise MapError(f"no {what} {str(name_or_path)!r} (built in: {known}; or give a path to a .toml file)")
    try:
        return path, tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise MapError(f"not valid TOML: {exc}", file=path) from None


def load_map(name_or_path: str | Path) -> RegisterMap:
    """A register map: a name in drivers/maps (``"wxt536"``) or a path to a TOML file. MapError
    (with the file and field) for anything wrong."""
    path, doc = read_map_toml(name_or_path, MAPS_DIR, "register map")
    fields_doc = doc.get("fields")
    if not isinstance(fields_doc, dict) or not fields_doc:
        raise MapError("needs [fields.NAME] tables", file=path, field="fields")
    fields = {}
    for name, f in fields_doc.items():
        fields[name] = _parse_field(path, name, f)
    missing = [q for q in QUANTITIES if q not in fields]
    if missing:
        raise MapError(f"missing quantities {missing}", file=path, field="fields")
    unit = doc.get("default_unit", 1)
    if not isinstance(unit, int) or not 0 <= unit <= 247:
        raise MapError(f"must be a Modbus unit id 0..247, got {unit!r}", file=path, field="default_unit")
    return RegisterMap(str(doc.get("model", path.stem)), unit, fields)


def _parse_field(path: Path, name: str, f: dict) -> RegisterField:
    where = f"fields.{name}"
    if name not in QUANTITIES:
        raise MapError(f"unknown quantity (known: {', '.join(QUANTITIES)})", file=path, field=where)
    unknown = set(f) - {"function", "address", "type", "word_order", "scale", "unavailable"}
    if unknown:
        raise MapError(f"unknown keys {sorted(unknown)}", file=path, field=where)
    if f.get("function") not in (3, 4):
        raise MapError(f"function must be 3 or 4, got {f.get('function')!r}", file=path, field=where + ".function")
    addr = f.get("address")
    if not isinstance(addr, int) or not 0 <= addr <= 0xFFFF:
        raise MapError(f"address must be 0..65535, got {addr!r}", file=path, field=where + ".address")
    if f.get("type") not in _TYPES:
        raise MapError(f"type must be one of {', '.join(_TYPES)}, got {f.get('type')!r}", file=path, field=where + ".type")
    order = f.get("word_order", "big")
    if order not in ("big", "little"):
        raise MapError(f"word_order must be 'big' or 'little', got {order!r}", file=path, field=where + ".word_order")
    scale = f.get("scale", 1.0)
    if not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale == 0:
        raise MapError(f"scale must be a finite non-zero number, got {scale!r}", file=path, field=where + ".scale")
    unav = []
    for u in f.get("unavailable", []):
        if u == "nan":
            unav.append(u)
        elif isinstance(u, (int, float)) and not isinstance(u, bool):
            unav.append(u)
        else:
            raise MapError(f"unavailable entries must be numbers or 'nan', got {u!r}", file=path, field=where + ".unavailable")
    return RegisterField(name, f["function"], addr, f["type"], order, float(scale), tuple(unav))


def decode_field(field: RegisterField, registers: list[int]) -> float | None:
    """The value of ``field`` (in its unit) from its ``registers`` (16-bit ints), or None when
    the raw value is one of the field's "unavailable" sentinels. ValueError for a wrong count."""
    if len(registers) != field.count or any(not 0 <= r <= 0xFFFF for r in registers):
        raise ValueError(f"{field.name}: expected {field.count} registers 0..65535, got {registers!r}")
    regs = list(registers)[::-1] if field.word_order == "little" else list(registers)
    raw = struct.unpack(_TYPES[field.type][1], b"".join(struct.pack(">H", r) for r in regs))[0]
    if isinstance(raw, float) and math.isnan(raw):
        return None if "nan" in field.unavailable else math.nan
    if raw in [u for u in field.unavailable if u != "nan"]:
        return None
    return raw * field.scale


def encode_field(field: RegisterField, value: float | None) -> list[int]:
    """The registers holding ``value`` (in the field's unit); None gives the first sentinel.
    Inverse of :func:`decode_field` to within half a scale step."""
    fmt = _TYPES[field.type][1]
    if value is None:
        sentinel = field.unavailable[0]
        raw = math.nan if sentinel == "nan" else sentinel
    else:
        raw = float(value) / field.scale
        if field.type != "float32":
            raw = int(round(raw))
    packed = struct.pack(fmt, raw)
    regs = [struct.unpack(">H", packed[i:i + 2])[0] for i in range(0, len(packed), 2)]
    return regs[::-1] if field.word_order == "little" else regs


def _utc_now() -> datetime:
    return datetime.now(timezone.utc)


class ModbusMetSensor(MetSensor):
    """A met sensor described by ``regmap`` at Modbus ``unit`` on ``port``.

    port: ``socket://HOST:PORT`` (RTU framing over TCP) or a serial path with ``settings``.
    attempts / backoff_s: tries per read and the backoff between them (s, doubling); a dropped
    connection is reopened on the next try. ``events`` records ``(monotonic_s, kind, message)``.
    """

    def __init__(self, name: str, port: str, regmap: RegisterMap, *, unit: int | None = None,
                 settings: SerialSettings = SerialSettings(9600, 8, "N", 1), attempts: int = 3,
                 backoff_s: float = 0.05, clock: Callable[[], datetime] = _utc_now):
        super().__init__(name, port)
        self.regmap = regmap
        self.unit = regmap.default_unit if unit is None else int(unit)
        self.settings = settings
        self.attempts = int(attempts)
        self.backoff_s = float(backoff_s)
        self.clock = clock
        self.events: list = []
        self._client = None
        self._opened = False
        self._rx = bytearray()

    # ------------------------------------------------------------------ connection
    def _make_client(self, timeout_s: float):
        if self.port.startswith("socket://"):
            host, _, port = self.port[len("socket://"):].rpartition(":")
            try:
                port_no = int(port)
            except ValueError:
                raise self._error(NotConnected, "port must be socket://HOST:PORT with a number") from None
            return ModbusTcpClient(host, port=port_no, framer=FramerType.RTU, timeout=timeout_s, retries=0,
                                   reconnect_delay=0, trace_packet=self._trace)
        return ModbusSerialClient(self.port, framer=FramerType.RTU, baudrate=self.settings.baudrate,
                                  bytesize=self.settings.bytesize, parity=self.settings.parity,
                                  stopbits=int(self.settings.stopbits), timeout=timeout_s, retries=0,
                                  reconnect_delay=0, trace_packet=self._trace)

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            self._rx += data
        return data

    @property
    def connected(self) -> bool:
        return self._opened

    def connect(self, timeout_s: float = 1.0) -> None:
        """Open the connection (no-op if open). NotConnected naming the port if it fails."""
        self._open(timeout_s)
        self._opened = True

    def _open(self, timeout_s: float) -> None:
        if self._client is not None:
            return
        client = self._make_client(timeout_s)
        if not client.connect():
            client.close()
            raise self._error(NotConnected, "cannot connect (check `port` of the connection and that the "
                                            "sensor or its bridge is powered)")
        self._client = client

    def close(self) -> None:
        self._opened = False
        self._drop()

    def _drop(self) -> None:
        """Forget the (broken) connection; the next request reopens it."""
        client, self._client = self._client, None
        if client is not None:
            try:
                client.close()
            except Exception:  # closing a dead socket may fail; it is gone either way
                pass

    # --------------------------------------------------------------------- reading
    def wire_time_s(self) -> float:
        """Time (s) the longest span's request and answer take on a serial line: RTU frames of 8
        and 5 + 2 n bytes, each byte a start bit, the data bits, a parity bit unless "N" and the
        stop bits, at the line's baud rate. 0 over TCP (``socket://``)."""
        if self.port.startswith("socket://"):
            return 0.0
        n = max(count for _, _, count, _ in self._spans())
        st = self.settings
        return (8 + 5 + 2 * n) * (1 + st.bytesize + (st.parity != "N") + st.stopbits) / st.baudrate

    def worst_case_s(self, timeout_s: float) -> float:
        """Longest a :meth:`read` can take (s) per request span: every attempt gets a (corrupt)
        answer on the wire and then times out, plus the backoffs."""
        return self.attempts * (timeout_s + self.wire_time_s()) + self.backoff_s * (2 ** (self.attempts - 1) - 1)

    def _read_span(self, function: int, start: int, count: int, timeout_s: float) -> list[int]:
        if self._client is None:
            self._open(timeout_s)
            self.events.append((time.monotonic(), "reconnect", self.port))
        client = self._client
        client.comm_params.timeout_connect = timeout_s
        self._rx.clear()
        call = client.read_holding_registers if function == 3 else client.read_input_registers
        try:
            resp = call(start, count=count, device_id=self.unit)
        except ModbusException as exc:
            raise self._classify(exc) from None
        except OSError as exc:
            self._drop()
            raise self._error(NotConnected, f"connection dropped: {exc}") from None
        if resp.isError():
            raise self._error(DeviceFault, f"Modbus exception {getattr(resp, 'exception_code', '?')} for "
                                           f"function {function} at {start} (check the map's addresses and unit)")
        regs = list(resp.registers)
        if len(regs) != count:
            raise self._error(ProtocolError, f"{len(regs)} registers, asked for {count}")
        return regs

    def _classify(self, exc: Exception):
        """A pymodbus failure as a typed error, from the raw bytes that arrived."""
        rx = bytes(self._rx)
        text = str(exc)
        self._drop()
        if len(rx) >= 5 and rx[1] in (3, 4) and len(rx) >= rx[2] + 5:
            frame = rx[: rx[2] + 5]
            if modbus_crc(frame[:-2]) != frame[-2:]:
                return self._error(ChecksumError, f"CRC {frame[-2:].hex()} wrong for {frame[:-2].hex(' ')}")
        if "connect" in text.lower() and not rx:
            return self._error(NotConnected, f"connection lost: {text}")
        if rx:
            return self._error(DeviceTimeout, f"incomplete answer {rx[:32].hex(' ')} ({text})")
        return self._error(DeviceTimeout, f"no answer ({text}; check `port`, `unit` {self.unit} and the line settings)")

    def _spans(self):
        by_fc: dict[int, list[RegisterField]] = {}
        for f in self.regmap.fields.values():
            by_fc.setdefault(f.function, []).append(f)
        for fc, fields in sorted(by_fc.items()):
            lo = min(f.address for f in fields)
            hi = max(f.address + f.count for f in fields)
            if hi - lo <= 125:
                yield fc, lo, hi - lo, fields
            else:
                for f in fields:
                    yield fc, f.address, f.count, [f]

    def read(self, timeout_s: float = 1.0) -> MetReading:
        """Temperature (C), pressure (hPa), humidity (%) with the UTC mid-way through the
        transfers. Errors as the base class; each request is bounded by ``timeout_s``."""
        if timeout_s <= 0:
            raise ValueError(f"{self.name}: timeout_s must be > 0, got {timeout_s}")
        if not self._opened:
            raise self._error(NotConnected, "not connected (call connect())")
        t0 = self.clock()
        values: dict[str, float] = {}
        for fc, start, count, fields in self._spans():
            regs = retry(lambda k: self._read_span(fc, start, count, timeout_s), attempts=self.attempts,
                         backoff_s=self.backoff_s, retry_on=(DeviceTimeout, ProtocolError, NotConnected),
                         on_retry=lambda k, e: self.events.append((time.monotonic(), "retry", f"{type(e).__name__}: {e}")))
            for f in fields:
                v = decode_field(f, regs[f.address - start: f.address - start + f.count])
                if v is None or not math.isfinite(v):
                    raise self._error(DeviceFault, f"{f.name} not available (raw registers "
                                                   f"{regs[f.address - start: f.address - start + f.count]})")
                values[f.name] = v
        t1 = self.clock()
        return MetReading(values["temperature_c"], values["pressure_hpa"], values["humidity_pct"],
                          t0 + (t1 - t0) / 2, device=self.name)


@register_driver("modbus_met")
def _factory(name: str, config: dict, device=None) -> ModbusMetSensor:
    """Driver ``modbus_met`` from a ``[connections.NAME]`` table (``map`` is required)."""
    from drivers.connections import ConnectionConfigError, serial_settings_from

    if "map" not in config:
        raise ConnectionConfigError("needs `map` (a built-in map name or a .toml path)", field=f"connections.{name}.map")
    try:
        regmap = load_map(config["map"])
    except MapError as exc:
        raise ConnectionConfigError(str(exc), field=f"connections.{name}.map") from None
    return ModbusMetSensor(name, config["port"], regmap, unit=config.get("unit"),
                           settings=serial_settings_from(name, config, SerialSettings(9600, 8, "N", 1)),
                           attempts=int(config.get("attempts", 3)), backoff_s=float(config.get("backoff_s", 0.05)))
