"""Modbus RTU met sensor emulator: a pymodbus server on 127.0.0.1 behind a fault-injecting proxy.

:class:`MetModbusEmulator` runs, in a background thread with its own asyncio loop, a pymodbus
``ModbusTcpServer`` with RTU framing on a free 127.0.0.1 port, and in front of it a raw TCP proxy
(also 127.0.0.1 only) that the driver connects to (``emu.url`` = ``socket://127.0.0.1:PORT``).
The server's registers are refilled from ``met_source() -> {"temperature_c", "pressure_hpa",
"humidity_pct"}`` (C, hPa, %) on every request, encoded with the same register map the driver
reads (value None -> the map's "unavailable" sentinel).

Faults (:meth:`inject`, for the next ``count`` answers, None: until cleared): ``silence``,
``slow`` (``delay_s``), ``bad_checksum`` (last CRC byte flipped), ``truncate`` (first half only),
``stuck`` (registers stop updating); :meth:`disconnect` closes open connections and refuses
new ones for ``for_s`` seconds. Use as a context manager (start/stop).
"""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from typing import Callable

from pymodbus import FramerType
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers.met_modbus import RegisterMap, encode_field
from mocks.faults import FaultBook

__all__ = ["MetModbusEmulator", "MODBUS_FAULTS", "free_port", "encoded_registers"]

MODBUS_FAULTS = ("silence", "slow", "bad_checksum", "truncate", "stuck")
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)


def encoded_registers(regmap: RegisterMap, values: dict, function: int | None = None) -> dict[int, int]:
    """Register address -> 16-bit value of every field of ``regmap`` (of Modbus ``function`` 3
    or 4 only, when given) holding ``values`` (C, hPa, %; a missing or None value -> the map's
    "unavailable" sentinel), as the sensor would."""
    out: dict[int, int] = {}
    for f in regmap.fields.values():
        if function is not None and f.function != function:
            continue
        for k, word in enumerate(encode_field(f, values.get(f.name))):
            out[f.address + k] = word
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MetModbusEmulator:
    """Emulated met sensor ``regmap`` at Modbus ``unit`` (default: the map's), values from
    ``met_source``. ``url`` is where the driver connects."""

    def __init__(self, regmap: RegisterMap, met_source: Callable[[], dict], *, unit: int | None = None):
        self.regmap = regmap
        self.met_source = met_source
        self.unit = regmap.default_unit if unit is None else unit
        self.lock = threading.Lock()
        self.faults = FaultBook(MODBUS_FAULTS, self.lock)
        self.down_until = 0.0
        self.requests: list[bytes] = []
        self._conns: list[socket.socket] = []
        self._size = max(f.address + f.count for f in regmap.fields.values()) + 1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server = None
        self._listener: socket.socket | None = None
        self._stop = threading.Event()
        self.url = ""

    # --------------------------------------------------------------------- faults
    def inject(self, fault: str, count: int | None = None, **params) -> None:
        """Turn ``fault`` on for the next ``count`` answers (None: until :meth:`clear`)."""
        self.faults.inject(fault, count, **params)

    def clear(self, fault: str | None = None) -> None:
        """Turn one fault (or all) off."""
        self.faults.clear(fault)

    def disconnect(self, for_s: float) -> None:
        """Close every open connection now and refuse connections for ``for_s`` seconds."""
        with self.lock:
            self.down_until = time.monotonic() + float(for_s)
            conns, self._conns = self._conns, []
        for c in conns:
            _close(c)

    # -------------------------------------------------------------------- server
    async def _action(self, function_code, start_address, address, count, registers, set_values):
        """pymodbus SimDevice action: refill the registers from the source (unless stuck)."""
        with self.lock:
            stuck = "stuck" in self.faults
        if not stuck:
            for a, word in encoded_registers(self.regmap, self.met_source()).items():
                registers[a - start_address] = word
        return None

    def start(self) -> "MetModbusEmulator":
        """Start server and proxy (returns once both listen)."""
        server_port = free_port()
        ready = threading.Event()
        errors: list = []

        def run():
            loop = asyncio.new_event_loop()
            self._loop = loop
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._serve(server_port, ready))
            except Exception as exc:  # reported to start(); the thread ends
                errors.append(exc)
                ready.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="modbus-emulator", daemon=True)
        self._thread.start()
        if not ready.wait(5.0) or errors:
            raise RuntimeError(f"Modbus emulator did not start: {errors}")
        self._listener = socket.socket()
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind(("127.0.0.1", 0))
        self._listener.listen(8)
        self._listener.settimeout(0.05)
        self._server_port = server_port
        threading.Thread(target=self._accept_loop, name="modbus-proxy", daemon=True).start()
        self.url = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
        return self

    async def _serve(self, port: int, ready: threading.Event) -> None:
        device = SimDevice(self.unit, simdata=[SimData(0, count=self._size, values=0, datatype=DataType.REGISTERS)],
                           action=self._action)
        self._server = ModbusTcpServer(device, framer=FramerType.RTU, address=("127.0.0.1", port))
        await self._server.serve_forever(background=True)
        ready.set()
        while not self._stop.is_set():
            await asyncio.sleep(0.02)
        await self._server.shutdown()

    def stop(self) -> None:
        """Stop proxy and server (idempotent)."""
        self._stop.set()
        self.disconnect(0.0)
        if self._listener is not None:
            _close(self._listener)
            self._listener = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False

    # --------------------------------------------------------------------- proxy
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            listener = self._listener
            if listener is None:
                return
            try:
                client, _ = listener.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            if time.monotonic() < self.down_until:
                _close(client)
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self._server_port), timeout=1.0)
            except OSError:
                _close(client)
                continue
            with self.lock:  # checked again atomically with disconnect(): no connection slips through
                refused = time.monotonic() < self.down_until
                if not refused:
                    self._conns += [client, upstream]
            if refused:
                _close(client)
                _close(upstream)
                continue
            threading.Thread(target=self._pipe, args=(client, upstream), daemon=True).start()

    def _pipe(self, client: socket.socket, upstream: socket.socket) -> None:
        """Requests client -> server unchanged; answers server -> client with the faults."""
        try:
            client.settimeout(0.05)
            upstream.settimeout(0.05)
            while not self._stop.is_set():
                try:
                    req = client.recv(512)
                    if not req:
                        return
                    self.requests.append(req)
                    if req[0] == self.unit:  # other units stay silent, as on an RS-485 bus
                        upstream.sendall(req)
                except socket.timeout:
                    pass
                try:
                    ans = upstream.recv(512)
                    if not ans:
                        return
                    self._answer(client, ans)
                except socket.timeout:
                    pass
        except OSError:
            return
        finally:
            _close(client)
            _close(upstream)

    def _answer(self, client: socket.socket, ans: bytes) -> None:
        if self.faults.take("silence") is not None:
            return
        slow = self.faults.take("slow")
        if slow is not None:
            time.sleep(float(slow.get("delay_s", 0.5)))
        if self.faults.take("bad_checksum") is not None:
            ans = ans[:-1] + bytes([ans[-1] ^ 0xFF])
        if self.faults.take("truncate") is not None:
            ans = ans[: len(ans) // 2]
        client.sendall(ans)


def _close(s: socket.socket) -> None:
    try:
        s.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass
