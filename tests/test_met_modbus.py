"""Modbus RTU met sensor: register maps, byte-exact frames, and the driver against two
emulators with faults injected: the pymodbus server behind a proxy (RTU over TCP, 127.0.0.1
only; pymodbus's ModbusTcpClient) and an RTU slave on an emulated serial line (``sim://``;
pymodbus's ModbusSerialClient through pyserial, as on RS-485).

Timing bounds as in test_serial_emulators: worst_case_s(timeout) per request span, +0.25 s
slack here (pymodbus' own connect/teardown on a shared 2-core machine).
"""

import time

import pytest
from hypothesis import given, settings, strategies as st

from drivers.base import ChecksumError, DeviceFault, DeviceTimeout, NotConnected
from drivers.connections import ConnectionConfigError, open_connection
from drivers.met_modbus import (MapError, ModbusMetSensor, RegisterField, decode_field, encode_field,
                                load_map, modbus_crc)
from mocks.modbus_emulators import MetModbusEmulator
from mocks.modbus_serial_emulator import MetRtuSerialEmulator

SLACK_S = 0.25
H = bytes.fromhex
VAISALA = load_map("vaisala_ptu300")
WXT = load_map("wxt536")


# ------------------------------------------------------------------------------ tables
def test_crc_reference_vector():
    # the classic read-holding-registers request of the Modbus over Serial Line guide examples
    assert modbus_crc(H("01 03 00 00 00 0A")) == H("C5 CD")


@pytest.mark.parametrize("field,value,regs", [
    # 23.5 = 0x41BC0000 (IEEE-754); least significant word first -> [0x0000, 0x41BC]
    (VAISALA.fields["temperature_c"], 23.5, [0x0000, 0x41BC]),
    (VAISALA.fields["pressure_hpa"], 1013.25, [0x5000, 0x447D]),  # 0x447D5000
    (WXT.fields["temperature_c"], -5.3, [0xFFCB]),  # -53 in two's complement, scale 0.1
    (WXT.fields["pressure_hpa"], 990.1, [9901]),
])
def test_register_encoding_table(field, value, regs):
    assert encode_field(field, value) == regs
    # these values are exact in float32 (23.5, 1013.25) and on the 0.1 grid (raw * 0.1 to 1 ulp)
    assert decode_field(field, regs) == pytest.approx(value, rel=0, abs=1e-9)


@pytest.mark.parametrize("field,regs", [(VAISALA.fields["humidity_pct"], [0x0000, 0x7FC0]),  # quiet NaN 0x7FC00000
                                        (WXT.fields["temperature_c"], [32767]),
                                        (WXT.fields["humidity_pct"], [32767])])
def test_unavailable_sentinels(field, regs):
    assert decode_field(field, regs) is None
    assert encode_field(field, None) == regs


def test_big_endian_word_order():
    f = RegisterField("temperature_c", 3, 0, "float32", "big")
    assert encode_field(f, 23.5) == [0x41BC, 0x0000]


@settings(max_examples=150, deadline=None)
@given(st.lists(st.integers(0, 0xFFFF), min_size=1, max_size=2))
def test_decode_fuzz(regs):
    for f in list(VAISALA.fields.values()) + list(WXT.fields.values()):
        if len(regs) != f.count:
            with pytest.raises(ValueError):
                decode_field(f, regs)
            continue
        v = decode_field(f, regs)
        assert v is None or isinstance(v, float)


def test_user_map_from_toml_file(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("""model = "my sensor"\ndefault_unit = 7
[fields.temperature_c]\nfunction = 4\naddress = 100\ntype = "int32"\nword_order = "big"\nscale = 0.001
[fields.pressure_hpa]\nfunction = 4\naddress = 102\ntype = "uint16"\nscale = 0.1
[fields.humidity_pct]\nfunction = 3\naddress = 5\ntype = "uint16"\nscale = 0.01\nunavailable = [65535]
""")
    m = load_map(path)
    assert m.default_unit == 7 and m.fields["temperature_c"].count == 2
    path.write_text(path.read_text().replace('type = "int32"', 'type = "int24"'))
    with pytest.raises(MapError, match="fields.temperature_c.type"):
        load_map(path)
    with pytest.raises(MapError, match="built in: vaisala_ptu300, wxt536"):
        load_map("nosuchmap")


# ------------------------------------------------------------------------ end to end
@pytest.fixture(params=[("vaisala_ptu300", "tcp"), ("wxt536", "tcp"), ("vaisala_ptu300", "serial"),
                        ("wxt536", "serial")], ids=lambda p: "-".join(p))
def met(request):
    name, transport = request.param
    regmap = load_map(name)
    state = {"temperature_c": -5.03, "pressure_hpa": 990.1, "humidity_pct": 40.2}
    emulator = (MetModbusEmulator if transport == "tcp" else MetRtuSerialEmulator)(regmap, lambda: dict(state))
    with emulator as emu:  # the driver's default line, 9600 8N1, is the serial emulator's
        drv = ModbusMetSensor("met", emu.url, regmap, attempts=3, backoff_s=0.02)
        drv.connect()
        yield emu, drv, state, regmap
        drv.close()


def _tol(regmap):
    # float32 maps: 24-bit mantissa (rel 6e-8 of ~1000 hPa < 1e-4); scaled maps: half a 0.1 step
    return 1e-4 if regmap.fields["pressure_hpa"].type == "float32" else 0.05 + 1e-9


def _timed(fn):
    t0 = time.monotonic()
    try:
        return fn(), time.monotonic() - t0
    except Exception as exc:
        return exc, time.monotonic() - t0


@pytest.mark.timeout(30)
def test_values_and_request_bytes(met):
    emu, drv, state, regmap = met
    r = drv.read(0.3)
    tol = _tol(regmap)
    assert r.temperature_c == pytest.approx(-5.03, abs=tol)
    assert r.pressure_hpa == pytest.approx(990.1, abs=tol)
    assert r.humidity_pct == pytest.approx(40.2, abs=tol)
    if regmap.model.startswith("Vaisala PTU"):
        pdu = bytes([240, 3, 0, 0, 0, 34])  # one span: holding registers 0..33 of unit 240
    else:
        pdu = bytes([1, 4, 0, 10, 0, 22])  # one span: input registers 10..31 of unit 1 (RH 10, p 14, T 31)
    assert emu.requests == [pdu + modbus_crc(pdu)]
    state["temperature_c"] = 12.5
    assert drv.read(0.3).temperature_c == pytest.approx(12.5, abs=tol)


@pytest.mark.timeout(30)
@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("bad_checksum", ChecksumError),
                                         ("truncate", DeviceTimeout)])
def test_single_fault_retried(met, fault, error):
    emu, drv, state, regmap = met
    emu.inject(fault, count=1)
    r, dt = _timed(lambda: drv.read(0.3))
    assert r.pressure_hpa == pytest.approx(990.1, abs=_tol(regmap))
    assert drv.events[0][1] == "retry" and drv.events[0][2].startswith(error.__name__ + ":")
    assert "reconnect" in [e[1] for e in drv.events]  # a failed transaction drops and reopens the link
    assert dt <= 0.3 + 0.02 + 0.3 + SLACK_S  # one timeout, one backoff, one good request


@pytest.mark.timeout(30)
@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("bad_checksum", ChecksumError),
                                         ("truncate", DeviceTimeout)])
def test_persistent_fault_raises(met, fault, error):
    emu, drv, state, regmap = met
    emu.inject(fault)
    err, dt = _timed(lambda: drv.read(0.2))
    assert type(err) is error and f"met ({emu.url})" in str(err)
    assert [e[1] for e in drv.events].count("retry") == 2
    if error is DeviceTimeout:  # at least every attempt's timeout and the backoffs
        assert drv.worst_case_s(0.2) - drv.attempts * drv.wire_time_s() - 0.01 <= dt <= drv.worst_case_s(0.2) + SLACK_S
    else:
        assert dt <= drv.worst_case_s(0.2) + SLACK_S


@pytest.mark.timeout(30)
def test_slow_reply(met):
    emu, drv, state, regmap = met
    emu.inject("slow", count=1, delay_s=0.1)
    r, dt = _timed(lambda: drv.read(0.3))
    assert r.humidity_pct == pytest.approx(40.2, abs=_tol(regmap)) and drv.events == []
    assert 0.1 <= dt <= 0.1 + SLACK_S


@pytest.mark.timeout(30)
def test_stuck_values(met):
    emu, drv, state, regmap = met
    drv.read(0.3)
    emu.inject("stuck")
    state["temperature_c"] = 30.0
    assert drv.read(0.3).temperature_c == pytest.approx(-5.03, abs=_tol(regmap))  # frozen
    emu.clear("stuck")
    assert drv.read(0.3).temperature_c == pytest.approx(30.0, abs=_tol(regmap))


@pytest.mark.timeout(30)
def test_unavailable_value_is_device_fault(met):
    emu, drv, state, regmap = met
    state["humidity_pct"] = None
    with pytest.raises(DeviceFault, match="humidity_pct not available"):
        drv.read(0.3)


@pytest.mark.timeout(30)
def test_disconnect_and_reconnect(met):
    emu, drv, state, regmap = met
    drv.attempts, drv.backoff_s = 4, 0.1  # retries at 0.1, 0.3, 0.7 s
    drv.read(0.3)
    emu.disconnect(0.25)
    r, dt = _timed(lambda: drv.read(0.3))
    assert not isinstance(r, Exception), r
    assert "reconnect" in [e[1] for e in drv.events]
    assert 0.25 - 0.01 <= dt <= drv.worst_case_s(0.3) + SLACK_S


@pytest.mark.timeout(30)
def test_disconnect_longer_than_retries(met):
    emu, drv, state, regmap = met
    emu.disconnect(10.0)
    err, dt = _timed(lambda: drv.read(0.2))
    assert isinstance(err, (NotConnected, DeviceTimeout)) and "met" in str(err)
    assert dt <= drv.worst_case_s(0.2) + SLACK_S


@pytest.mark.timeout(30)
def test_open_connection_and_misconfiguration():
    state = {"temperature_c": 1.0, "pressure_hpa": 1000.0, "humidity_pct": 50.0}
    with MetModbusEmulator(WXT, lambda: state) as emu:
        drv = open_connection("met", {"driver": "modbus_met", "port": emu.url, "map": "wxt536", "unit": 1})
        drv.connect()
        assert drv.read(0.3).pressure_hpa == pytest.approx(1000.0, abs=0.05)
        drv.close()
        wrong_unit = open_connection("met", {"driver": "modbus_met", "port": emu.url, "map": "wxt536", "unit": 9,
                                             "attempts": 1})
        wrong_unit.connect()
        with pytest.raises(DeviceTimeout, match="unit"):  # the emulator ignores other units, like a real bus
            wrong_unit.read(0.2)
        wrong_unit.close()
    with pytest.raises(ConnectionConfigError, match=r"connections\.met\.map"):
        open_connection("met", {"driver": "modbus_met", "port": "socket://127.0.0.1:1"})
    with pytest.raises(ConnectionConfigError, match="built in"):
        open_connection("met", {"driver": "modbus_met", "port": "socket://127.0.0.1:1", "map": "nope"})
    closed = open_connection("met", {"driver": "modbus_met", "port": "socket://127.0.0.1:1", "map": "wxt536"})
    with pytest.raises(NotConnected, match=r"met \(socket://127.0.0.1:1\).*check `port`"):
        closed.connect(0.2)
