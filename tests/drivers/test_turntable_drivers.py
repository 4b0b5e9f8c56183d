"""Turntable: Newport ESP controller + Briter encoder drivers, byte-exact and end to end against
the emulators written from the manuals (ESP on sim://, the encoder's Modbus RTU over a serial
device server on 127.0.0.1), with every fault injected.

Timing. A move of d degrees on the fast test table (360 deg/s, 1440 deg/s^2) takes d/360 + 0.25 s
for d >= 90 deg (trapezoid), 2*sqrt(d/1440) s below; a failing call at least its timeouts
(``worst_case_s`` without the last backoff). The tests assert those lower bounds and the logic
(which error, how many retries); an upper bound is only a hang guard, :func:`guard` = 10 times the
worst case plus 1 s, never a speed claim.
"""

import math
import time
from types import SimpleNamespace

import pytest
from hypothesis import given, settings, strategies as st

from drivers.base import ChecksumError, DeviceError, DeviceFault, DeviceTimeout, NotConnected, ProtocolError
from drivers.connections import ConnectionConfigError, open_connection
from drivers.met_modbus import MapError, decode_field
from drivers.modbus_link import classify_rtu_reply, modbus_crc
from drivers.turntable_encoder import ENCODER_MAPS_DIR, BriterEncoder, count_to_angle, load_encoder_map
from drivers.turntable_newport import (NewportController, NewportTurntable, command_bytes, error_message,
                                       format_angle, parse_error_reply, parse_int_reply, parse_motion_done_reply,
                                       parse_position_reply, wrap180)
from mocks import serial_emulators as se
from mocks.turntable_emulators import BriterEncoderEmulator, NewportEmulator, SimulatedTable, fast_table_model

pytestmark = pytest.mark.timeout(60)
H = bytes.fromhex
CPR = 2 ** 21  # 0.618" per count: a high-resolution encoder (the map's BRT38 counts 4096)
BRITER = load_encoder_map("briter_rs485")


def guard(worst_s: float) -> float:
    """A hang guard: 10 times the worst case plus 1 s (not a speed claim)."""
    return 10.0 * worst_s + 1.0


def _timed(fn):
    t0 = time.monotonic()
    try:
        return fn(), time.monotonic() - t0
    except Exception as exc:  # returned for the caller's assertions
        return exc, time.monotonic() - t0


def move_time(d: float) -> float:
    """Trapezoid duration (s) of a d-degree move on fast_table_model()."""
    vmax, a = 360.0, 1440.0
    return d / vmax + vmax / a if d >= vmax * vmax / a else 2.0 * math.sqrt(d / a)


# ---------------------------------------------------------------------------- byte tables
@pytest.mark.parametrize("args,wire", [
    ((1, "PA", format_angle(90.0)), b"1PA90.0\r"),  # an absolute move of axis 1 to 90 deg
    ((1, "PA", format_angle(12.3456789)), b"1PA12.345679\r"),
    ((2, "PA", format_angle(0.0)), b"2PA0.0\r"),
    ((1, "TP?"), b"1TP?\r"),
    ((1, "MD?"), b"1MD?\r"),
    ((1, "OR"), b"1OR\r"),
    ((None, "TE?"), b"TE?\r"),
    ((1, "MO?"), b"1MO?\r"),
    ((1, "MO"), b"1MO\r"),
    ((1, "SN?"), b"1SN?\r"),
])
def test_controller_command_bytes(args, wire):
    assert command_bytes(*args) == wire


@pytest.mark.parametrize("reply,parser,value", [
    (b"90.00000\r\n", parse_position_reply, 90.0),
    (b"-12.5\r\n", parse_position_reply, -12.5),
    (b"+359.99999\r\n", parse_position_reply, 359.99999),
    (b"1\r\n", parse_motion_done_reply, True),
    (b"0\r\n", parse_motion_done_reply, False),
    (b"0\r\n", parse_error_reply, 0),
    (b"104\r\n", parse_error_reply, 104),
    (b"7\r\n", parse_int_reply, 7),
    (b"1\r\n", parse_int_reply, 1),
])
def test_controller_reply_table(reply, parser, value):
    assert parser(reply) == value


@pytest.mark.parametrize("reply,parser", [(b"90.0", parse_position_reply), (b"##.#####\r\n", parse_position_reply),
                                          (b"2\r\n", parse_motion_done_reply), (b"1\r", parse_motion_done_reply),
                                          (b"-1\r\n", parse_error_reply), (b"", parse_error_reply)])
def test_controller_bad_replies(reply, parser):
    with pytest.raises(ProtocolError):
        parser(reply, device="tt", port="sim://x")


def test_error_messages():
    assert error_message(0) == "no error detected"
    assert error_message(104) == "axis 1: positive hardware limit detected"
    assert error_message(203) == "axis 2: following error threshold exceeded"


@pytest.mark.parametrize("frame,count", [
    # replies built by hand: 01 03 04 <hi word> <lo word> CRC; count = hi * 65536 + lo (high word first)
    ("01 03 04 00 00 04 00", 1024),
    ("01 03 04 00 01 00 00", 65536),
    ("01 03 04 FF FF FF FF", 2 ** 32 - 1),
])
def test_encoder_reply_decoding(frame, count):
    body = H(frame)
    regs = [int.from_bytes(body[3:5], "big"), int.from_bytes(body[5:7], "big")]
    assert int(decode_field(BRITER.position, regs)) == count


@pytest.mark.parametrize("count,cpr,deg", [(1024, 4096, 90.0), (65536, 4096, 0.0), (2 ** 32 - 1, 4096, 4095 * 360 / 4096),
                                           (3 * 2 ** 20, 2 ** 21, 180.0)])
def test_count_to_angle(count, cpr, deg):
    assert count_to_angle(count, cpr) == pytest.approx(deg, abs=1e-12)  # exact binary fractions


@pytest.mark.parametrize("rx,error", [
    (H("01 03 04 00 00 04 00") + b"\x00\x00", ChecksumError),
    (H("01 83 02") + modbus_crc(H("01 83 02")), DeviceFault),
    (H("02 03 04 00 00 04 00") + modbus_crc(H("02 03 04 00 00 04 00")), ProtocolError),
    (H("01 03 04 00 00"), DeviceTimeout),
    (b"", DeviceTimeout),
    (H("01 2B 00"), ProtocolError),
])
def test_classify_rtu_reply(rx, error):
    err = classify_rtu_reply(rx, 1, 3, device="enc", port="socket://127.0.0.1:1")
    assert type(err) is error and "enc (socket://127.0.0.1:1)" in str(err)


def test_encoder_map_errors(tmp_path):
    p = tmp_path / "enc.toml"
    text = (ENCODER_MAPS_DIR / "briter_rs485.toml").read_text()
    p.write_text(text.replace("counts_per_rev = 4096", "counts_per_rev = 1000"))
    with pytest.raises(MapError, match="counts_per_rev.*power of two"):
        load_encoder_map(p)
    p.write_text(text.replace('type = "uint32"', 'type = "float32"'))
    with pytest.raises(MapError, match="position.type"):
        load_encoder_map(p)
    with pytest.raises(MapError, match="built in: briter_rs485"):
        load_encoder_map("nope")


# ------------------------------------------------------------------------------- fuzzing
@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=40))
def test_controller_parsers_fuzz(data):
    for parser in (parse_position_reply, parse_motion_done_reply, parse_error_reply):
        try:
            value = parser(data)
        except ProtocolError:
            continue
        assert isinstance(value, (float, bool, int)) and data.endswith(b"\r\n")


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=24), st.integers(1, 247), st.sampled_from([3, 4, 6]))
def test_rtu_classifier_fuzz(data, unit, function):
    err = classify_rtu_reply(data, unit, function, device="enc", port="p")
    assert isinstance(err, DeviceError)


@settings(max_examples=100, deadline=None)
@given(st.floats(-1e6, 1e6, allow_nan=False).map(lambda x: round(x, 5)))
def test_position_reply_roundtrip(x):
    # the emulator's reply format: 5 decimals; parsing gives the decimal back to float precision
    assert parse_position_reply(f"{x:.5f}\r\n".encode()) == float(f"{x:.5f}")


class _Scripted(se.SerialEmulator):
    """Answers every command line with the given bytes (whatever the fuzzer made)."""

    def __init__(self, reply: bytes):
        super().__init__(baudrate=19200)
        self.reply = reply

    def receive(self, data, now, out):
        if data.endswith(b"\r"):
            out.append((now, self.reply))


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.binary(max_size=80), st.from_regex(rb"\A[+-]?[0-9.#]{0,12}\r\n\Z")))
def test_controller_driver_fuzz(reply):
    """Whatever bytes come back, position() returns a number or raises ProtocolError /
    DeviceTimeout, within one timeout (attempts=1: 0.02 s + emulator polling)."""
    se.register("fuzz-np", _Scripted(reply))
    ctl = NewportController("tt", "sim://fuzz-np", timeout_s=0.02, attempts=1, limit_silence_s=0.0)
    ctl.link.open()
    t0 = time.monotonic()
    try:
        value = ctl.position()
        assert math.isfinite(value)
    except (ProtocolError, DeviceTimeout) as exc:
        assert "tt (sim://fuzz-np)" in str(exc)
    assert time.monotonic() - t0 <= guard(ctl.worst_case_s())
    ctl.close()


# ---------------------------------------------------------------------------- end to end
class Rig(SimpleNamespace):
    pass


@pytest.fixture
def rig(request):
    opts = getattr(request, "param", {})
    table = SimulatedTable(fast_table_model(**opts.get("model", {})), seed=3)
    ctl_emu = NewportEmulator(table)
    url = se.register("newport", ctl_emu)
    enc_dev = BriterEncoderEmulator(table, counts_per_rev=CPR)
    enc_srv = se.SerialTcpServer(enc_dev).start()
    ctl = NewportController("turntable", url, timeout_s=0.2, backoff_s=0.02, limit_silence_s=0.3)
    enc = BriterEncoder("turntable.encoder", enc_srv.url, BRITER, counts_per_rev=CPR, direction="cw",
                        timeout_s=0.2, backoff_s=0.02)
    tt = NewportTurntable("turntable", ctl, enc, **opts.get("turntable", {}))
    tt.connect()
    yield Rig(table=table, ctl_emu=ctl_emu, enc_emu=enc_dev, enc_srv=enc_srv, ctl=ctl, enc=enc, tt=tt, url=url)
    tt.close()
    enc_srv.stop()
    se.unregister("newport")


def test_move_and_settle(rig):
    r, dt = _timed(lambda: rig.tt.move_to(90.0))
    assert r is None
    rep = rig.tt.last_move
    # the encoder (1" quantum + 2.5" periodic error + 1.5" half backlash + 0.62" counts) is within tolerance
    assert abs(rep.error_deg) <= rig.tt.tolerance_deg and rep.corrections == 0
    assert abs(wrap180(rig.table.table_deg() - 90.0)) <= 1.5 / 3600 + 1e-9  # table half the 3" backlash short
    expect = move_time(90.0) + rig.tt.settle_s
    assert expect - 0.01 <= dt <= guard(expect)
    # connect: error check, units, motor state, motor on (it is off at power-up), error check, state
    assert rig.ctl_emu.commands[:6] == [b"TE?", b"1SN?", b"1MO?", b"1MO", b"TE?", b"1MO?"]
    i = rig.ctl_emu.commands.index(b"1PA90.0")
    assert rig.ctl_emu.commands[i:i + 3] == [b"1PA90.0", b"TE?", b"1MD?"]  # move, error check, poll
    assert rig.enc_emu.requests[0] == H("01 06 00 09 00 00 59 C8")  # direction cw written at connect
    assert rig.enc_emu.requests[1] == H("01 03 00 00 00 02 C4 0B")  # the vendor's read-value frame
    r = rig.tt.read_encoder()
    assert r.angle_deg == pytest.approx(90.0, abs=rig.tt.tolerance_deg) and r.moving is False


def test_move_without_wait_then_moving(rig):
    rig.tt.move_to(180.0, wait=False)
    assert rig.tt.is_moving() and rig.tt.read_encoder().moving
    time.sleep(move_time(180.0) + 0.05)
    assert not rig.tt.is_moving()


@pytest.mark.parametrize("rig", [{"model": {"backlash_arcsec": 120.0, "encoder_error_arcsec": (), "encoder_resolution_arcsec": 0.0},
                                  "turntable": {"tolerance_deg": 10 / 3600}}], indirect=True)
def test_backlash_is_corrected_from_the_encoder(rig):
    rig.tt.move_to(90.0)
    rep = rig.tt.last_move
    # first stop: the table lags the motor by half the backlash (60"); one correction of +60" removes it,
    # leaving the encoder's quantum (0.62") plus the settle mean's rounding: < 1"
    assert rep.corrections == 1
    assert abs(rep.error_deg) * 3600 <= 1.0
    assert rig.ctl_emu.commands.count(b"1PA90.0") == 1
    corr = [c for c in rig.ctl_emu.commands if c.startswith(b"1PA") and c != b"1PA90.0"]
    assert len(corr) == 1 and float(corr[0][3:]) - 90.0 == pytest.approx(60 / 3600, abs=1 / 3600)


@pytest.mark.parametrize("rig", [{"model": {"backlash_arcsec": 120.0, "encoder_error_arcsec": ()},
                                  "turntable": {"tolerance_deg": 10 / 3600, "corrections": 0}}], indirect=True)
def test_residual_without_corrections_is_a_fault(rig):
    err, _ = _timed(lambda: rig.tt.move_to(90.0))
    assert isinstance(err, DeviceFault) and "arcsec from the target" in str(err) and "turntable (sim://newport)" in str(err)
    assert rig.tt.last_move.error_deg * 3600 == pytest.approx(60.0, abs=2.0)  # half of 120" backlash, +-quantum


def test_home(rig):
    rig.tt.move_to(90.0)
    rig.tt.home()
    assert b"1OR" in rig.ctl_emu.commands
    assert abs(wrap180(rig.tt.read_encoder().angle_deg)) <= rig.tt.tolerance_deg


def test_controller_fault_is_device_fault(rig):
    rig.ctl_emu.fail_next_move(3)
    err, dt = _timed(lambda: rig.tt.move_to(45.0))
    assert isinstance(err, DeviceFault)
    assert "error 103" in str(err) and "following error" in str(err) and "turntable (sim://newport)" in str(err)
    assert b"1MD?" not in rig.ctl_emu.commands[rig.ctl_emu.commands.index(b"1PA45.0"):]  # refused at once


def test_capture_retries_a_failed_move_on_the_next_sample(rig, tmp_path):
    """hil capture moves with the field runner's move (hil.capture.move_turntable): a move the
    controller refuses once is recorded, the turntable reconnected, and the next sample moves."""
    import json

    from drivers.base import DeviceSet
    from hil.capture import capture_session
    from hil.plan import PlanStep

    rig.ctl_emu.fail_next_move(3)
    res = capture_session(DeviceSet(cameras={}, turntable=rig.tt), tmp_path / "s", None, [PlanStep(10.0, 2)],
                          period_s=0.0, move_timeout_s=5.0)
    lines = [json.loads(t) for t in (tmp_path / "s" / "samples.jsonl").read_text().splitlines()]
    assert res.samples == 2 and rig.ctl_emu.commands.count(b"1PA10.0") == 2  # refused, then tried again
    first, second = lines
    assert "error 103" in first["errors"][0] and first["errors"][1] == "turntable: reconnected"
    assert abs(wrap180(first["turntable_deg"])) <= rig.tt.tolerance_deg  # it never left 0
    assert "errors" not in second
    assert abs(wrap180(second["turntable_deg"] - 10.0)) <= rig.tt.tolerance_deg
    assert [ln["plan_turntable_deg"] for ln in lines] == [10.0, 10.0]


def test_field_acquisition_retries_a_failed_move_on_the_next_sample(rig):
    """The field runner's acquisition moves with the same move_turntable: the refused move is
    recorded, the turntable reconnected (and counted), and the next sample moves."""
    import queue
    import threading

    from drivers.base import DeviceSet
    from field.runner import Acquisition, RunConfig

    rig.ctl_emu.fail_next_move(3)
    out: queue.Queue = queue.Queue()
    acq = Acquisition(DeviceSet(cameras={}, turntable=rig.tt), [10.0, 10.0],
                      RunConfig(samples=2, rate_hz=100.0, tilt_reads=1, move_timeout_s=5.0), out, threading.Event())
    acq.run()
    assert acq.error is None
    first, second = (out.get_nowait().line for _ in range(2))
    assert rig.ctl_emu.commands.count(b"1PA10.0") == 2  # refused, then tried again
    assert "error 103" in first["errors"][0] and first["errors"][1] == "turntable: reconnected"
    assert acq.reconnects == {"turntable": 1}
    assert abs(wrap180(first["turntable_deg"])) <= rig.tt.tolerance_deg  # it never left 0
    assert "errors" not in second
    assert abs(wrap180(second["turntable_deg"] - 10.0)) <= rig.tt.tolerance_deg


def test_calibration_capture_retries_a_failed_move_on_the_next_frame(rig, tmp_path):
    """The calibration capture moves with the same move_turntable: a move the controller refuses
    once is recorded and the turntable reconnected; the position's next frame moves again, and
    the frame spent on the failed move is not taken (1 of the 2 frames at 10 deg)."""
    import json

    from calibration.capture import capture_calibration
    from calibration.plan import CalibrationPlan
    from drivers.base import DeviceSet

    rig.ctl_emu.fail_next_move(3)
    plan = CalibrationPlan((10.0, 15.0), (2, 1), dwell_s=0.0, period_s=0.0, tilt_reads=1)
    rep = capture_calibration(DeviceSet(cameras={}, turntable=rig.tt), plan, tmp_path / "s", count_stars=False,
                              move_timeout_s=5.0)
    lines = [json.loads(t) for t in (tmp_path / "s" / "samples.jsonl").read_text().splitlines()]
    assert rig.ctl_emu.commands.count(b"1PA10.0") == 2  # refused, then tried again
    assert rep.samples == 2 and rep.missed_frames == 1 and rep.skipped_positions == []
    assert "error 103" in rep.errors[0] and rep.errors[1] == "position 10 deg: turntable: reconnected"
    assert len(rep.errors) == 2 and "1 frame(s) spent on failed moves" in rep.summary()
    assert [ln["plan_turntable_deg"] for ln in lines] == [10.0, 15.0]
    for ln in lines:
        assert "errors" not in ln
        assert abs(wrap180(ln["turntable_deg"] - ln["plan_turntable_deg"])) <= rig.tt.tolerance_deg


def test_motion_never_done_times_out(rig):
    rig.ctl_emu.inject("stuck")
    err, dt = _timed(lambda: rig.tt.move_to(30.0, timeout_s=0.8))
    assert isinstance(err, DeviceTimeout) and "still moving" in str(err)
    assert 0.8 - rig.tt.poll_s - 0.01 <= dt <= guard(0.8)


def test_stuck_encoder_is_detected(rig):
    rig.tt.read_encoder()
    rig.enc_emu.inject("stuck")
    err, dt = _timed(lambda: rig.tt.move_to(90.0))
    assert isinstance(err, DeviceFault) and "stuck, slipping" in str(err) and "socket://127.0.0.1:" in str(err)
    assert dt >= move_time(90.0)  # found after the motion, at the first residual check


def test_settle_deadline(rig):
    rig.tt.settle_s = 2.0
    err, dt = _timed(lambda: rig.tt.move_to(10.0, timeout_s=1.0))
    assert isinstance(err, DeviceTimeout) and "not stable" in str(err)
    assert 1.0 - rig.tt.poll_s - 0.05 <= dt <= guard(1.0)


@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("bad_checksum", ChecksumError),
                                         ("garble", ProtocolError), ("truncate", DeviceTimeout)])
def test_encoder_fault_once_is_retried(rig, fault, error):
    rig.enc.events.clear()
    rig.enc_emu.inject(fault, count=1)
    (angle, _), dt = _timed(lambda: rig.enc.read_angle())
    assert 0.0 <= angle < 360.0
    assert rig.enc.events[0][1] == "retry" and rig.enc.events[0][2].startswith(error.__name__ + ":")
    assert [e[1] for e in rig.enc.events].count("retry") == 1 and dt <= guard(rig.enc.worst_case_s())


@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("bad_checksum", ChecksumError),
                                         ("garble", ProtocolError), ("truncate", DeviceTimeout)])
def test_encoder_persistent_fault_raises(rig, fault, error):
    rig.enc.events.clear()
    rig.enc_emu.inject(fault)
    err, dt = _timed(lambda: rig.tt.read_encoder())
    assert type(err) is error and "turntable.encoder (socket://127.0.0.1:" in str(err)
    assert [e[1] for e in rig.enc.events].count("retry") == rig.enc.attempts - 1
    if error is DeviceTimeout:  # every attempt waited out its timeout (the backoffs between them too)
        assert dt >= rig.enc.attempts * rig.enc.timeout_s + rig.enc.backoff_s * (2 ** (rig.enc.attempts - 1) - 1) - 0.01
    assert dt <= guard(rig.enc.worst_case_s())


def test_encoder_slow_reply(rig):
    rig.enc_emu.inject("slow", count=1, delay_s=0.1)
    rig.enc.events.clear()
    _, dt = _timed(lambda: rig.enc.read_angle())
    assert rig.enc.events == [] and 0.1 <= dt <= guard(0.1 + rig.enc.timeout_s)


def test_encoder_disconnect_and_reconnect(rig):
    rig.enc.attempts, rig.enc.backoff_s = 4, 0.1  # tries at 0, 0.1+, 0.3+, 0.7+ s
    rig.enc.events.clear()
    rig.enc_emu.disconnect(0.25)
    r, dt = _timed(lambda: rig.enc.read_angle())
    assert not isinstance(r, Exception), r
    assert "reconnect" in [e[1] for e in rig.enc.events]
    assert 0.25 - 0.01 <= dt <= guard(rig.enc.worst_case_s())


@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("garble", ProtocolError),
                                         ("truncate", DeviceTimeout), ("noise", ProtocolError)])
def test_controller_fault_once_is_retried(rig, fault, error):
    rig.ctl.events.clear()
    rig.ctl_emu.inject(fault, count=1)
    pos, dt = _timed(lambda: rig.ctl.position())
    # at rest the motor sits half the 3" backlash past the table at 0 (mocks.world.TurntableMotion),
    # reported to 5 decimals: round(1.5 / 3600, 5) = 0.00042
    assert pos == pytest.approx(round(1.5 / 3600, 5), abs=1e-12)
    assert rig.ctl.events[0][1] == "retry" and rig.ctl.events[0][2].startswith(error.__name__ + ":")
    assert [e[1] for e in rig.ctl.events].count("retry") == 1 and dt <= guard(rig.ctl.worst_case_s())


@pytest.mark.parametrize("fault,error", [("silence", DeviceTimeout), ("garble", ProtocolError), ("noise", ProtocolError)])
def test_controller_persistent_fault_raises(rig, fault, error):
    rig.ctl_emu.inject(fault)
    err, dt = _timed(lambda: rig.tt.is_moving())
    assert type(err) is error and "turntable (sim://newport)" in str(err)
    if error is DeviceTimeout:  # a silent controller is queried again for limit_silence_s first
        assert dt >= rig.ctl.limit_silence_s
    assert dt <= guard(rig.ctl.worst_case_s())


def test_controller_slow_reply(rig):
    rig.ctl_emu.inject("slow", count=1, delay_s=0.1)
    rig.ctl.events.clear()
    _, dt = _timed(lambda: rig.ctl.motion_done())
    assert rig.ctl.events == [] and 0.1 <= dt <= guard(0.1 + rig.ctl.timeout_s)


def test_controller_disconnect_and_reconnect(rig):
    rig.ctl.attempts, rig.ctl.backoff_s = 4, 0.05  # tries at 0, 0.05+, 0.15+, 0.35+ s
    rig.ctl_emu.disconnect(0.12)
    r, dt = _timed(lambda: rig.ctl.position())
    assert not isinstance(r, Exception), r
    assert rig.ctl.link.reconnects == 1 and "reconnect" in [e[1] for e in rig.ctl.events]
    assert 0.12 <= dt <= guard(rig.ctl.worst_case_s())


def test_controller_gone_for_good(rig):
    rig.ctl_emu.disconnect(10.0)
    err, dt = _timed(lambda: rig.ctl.position())
    assert isinstance(err, NotConnected) and "turntable (sim://newport)" in str(err)
    assert dt <= guard(rig.ctl.worst_case_s())


def test_set_zero_and_direction(rig):
    rig.tt.move_to(90.0)
    rig.enc.set_zero()
    assert rig.enc_emu.requests[-1] == H("01 06 00 08 00 01 C9 C8")  # the vendor's set-zero frame
    assert abs(wrap180(rig.enc.read_angle()[0])) <= 360 / CPR  # one count
    rig.enc.set_direction("ccw")
    assert rig.enc_emu.requests[-1] == H("01 06 00 09 00 01") + modbus_crc(H("01 06 00 09 00 01"))
    rig.ctl.move_absolute(120.0)  # the controller alone: the turntable would refuse a mis-zeroed encoder
    time.sleep(move_time(30.0) + 0.05)
    # 30 deg further clockwise reads as 30 deg counter-clockwise from the new zero: 330 deg, to the
    # change of the encoder's periodic error between 90 and 120 deg (<= 2 * 2.5") + 1" quantum + 1 count
    assert rig.enc.read_angle()[0] == pytest.approx(330.0, abs=(5.0 + 1.0 + 0.62) / 3600)
    assert rig.enc_emu.writes[-2:] == [(8, 1), (9, 1)]


def test_closed_turntable(rig):
    rig.tt.close()
    with pytest.raises(NotConnected, match="turntable"):
        rig.tt.read_encoder()
    with pytest.raises(ValueError, match="finite"):
        rig.tt.move_to(float("nan"))


# --------------------------------------------------------------------- configuration
def test_open_connection_builds_the_turntable(rig):
    dev = SimpleNamespace(tables={"turntable": {"encoder": {"port": rig.enc_srv.url, "counts_per_rev": CPR},
                                                "tolerance_deg": 0.02}})
    tt = open_connection("table", {"driver": "newport_turntable", "port": rig.url}, dev)
    assert isinstance(tt, NewportTurntable) and tt.tolerance_deg == 0.02 and tt.encoder.counts_per_rev == CPR
    before = rig.tt.read_encoder().angle_deg
    rig.tt.close()  # a serial device server passes one connection at a time, as the line has one master
    tt.connect()
    assert tt.read_encoder().angle_deg == pytest.approx(before, abs=2 * 360 / CPR)
    tt.close()


@pytest.mark.parametrize("device,field,hint", [
    (SimpleNamespace(tables={"turntable": {"encoder": {"unit": 1}}}), "turntable.encoder.port", "socket://"),
    (SimpleNamespace(tables={"turntable": {"encoder": {"port": "socket://127.0.0.1:1", "map": "x"}}}),
     "turntable.encoder.map", "built in: briter_rs485"),
    (SimpleNamespace(tables={"turntable": {"encoder": {"port": "socket://127.0.0.1:1", "counts_per_rev": 1000}}}),
     "turntable.encoder", "power of two"),
    (SimpleNamespace(tables={"turntable": {"encoder": {"port": "socket://127.0.0.1:1", "baudrate": 1234}}}),
     "turntable.encoder.baudrate", "9600"),
    (SimpleNamespace(tables={"turntable": {"encoder": {"port": "socket://127.0.0.1:1", "speed": 1}}}),
     "turntable.encoder.speed", "unknown key"),
])
def test_misconfigured_turntable(device, field, hint):
    with pytest.raises(ConnectionConfigError) as info:
        open_connection("table", {"driver": "newport_turntable", "port": "sim://newport"}, device)
    assert field in str(info.value) and hint in str(info.value)


def test_wrong_controller_baud_is_reported(rig):
    ctl = NewportController("turntable", rig.url, timeout_s=0.2,
                            settings=type(rig.ctl.link.settings)(baudrate=9600))
    err, dt = _timed(ctl.connect)
    assert isinstance(err, DeviceTimeout) and "9600 8N1" in str(err) and "baudrate" in str(err)
    assert dt >= ctl.attempts * ctl.timeout_s - 0.01 and dt <= guard(ctl.worst_case_s())


def test_encoder_unreachable_port():
    enc = BriterEncoder("turntable.encoder", "socket://127.0.0.1:1", BRITER, timeout_s=0.2)
    with pytest.raises(NotConnected, match=r"turntable.encoder \(socket://127.0.0.1:1\).*check `port`"):
        enc.connect()


# ------------------------------------------------------------------- twin-backed sources
def test_emulated_inclinometer_reports_the_twin_tilt_plus_bias():
    from drivers.inclinometer_ascii import AgsInclinometer
    from mocks.twin import build_twin
    from mocks.world_sources import inclinometer_emulator, tilt_bias_deg

    twin = build_twin(seed=5)
    bias = tilt_bias_deg(twin)
    drv = AgsInclinometer("incl", se.register("twin-ags", inclinometer_emulator(twin)))
    drv.connect()
    try:
        for advance_s in (0.0, 600.0):  # the world's fast clock moves only when someone sleeps
            twin.devices().clock.sleep(advance_s)
            true = twin.world.state(twin.world.clock.now()).tilt_deg
            got = drv.read(0.3).tilt_deg
            # the AGS wire format has 3 decimals: +-0.0005 deg of rounding
            assert got[0] == pytest.approx(true[0] + bias[0], abs=0.0005 + 1e-12)
            assert got[1] == pytest.approx(true[1] + bias[1], abs=0.0005 + 1e-12)
    finally:
        drv.close()
        se.unregister("twin-ags")


def test_twin_turntable_moved_through_the_real_drivers():
    from mocks.twin import build_twin
    from mocks.world import WorldSettings
    from mocks.world_sources import turntable

    ws = WorldSettings(clock="realtime").with_(turntable=fast_table_model())
    twin = build_twin(world=ws, seed=2)
    table = turntable(twin)
    url = se.register("twin-np", NewportEmulator(table))
    with se.SerialTcpServer(BriterEncoderEmulator(table, counts_per_rev=CPR)) as emu:
        tt = NewportTurntable("turntable", NewportController("turntable", url),
                              BriterEncoder("turntable.encoder", emu.url, BRITER, counts_per_rev=CPR))
        tt.connect()
        tt.move_to(120.0)
        truth = twin.world.now().turntable_deg
        # the twin's own table angle agrees with the encoder through the wire to its error budget:
        # 2.5" periodic error + 1" quantum + 0.62" count, and the true table is within tolerance of 120
        assert abs(wrap180(tt.read_encoder().angle_deg - truth)) * 3600 <= 2.5 + 1.0 + 0.62 + 1e-6
        assert abs(wrap180(truth - 120.0)) <= tt.tolerance_deg
        tt.close()
    se.unregister("twin-np")


def test_emulated_met_sensor_reports_the_twin_weather():
    from drivers.met_modbus import ModbusMetSensor, load_map
    from mocks.modbus_emulators import ModbusTcpServer
    from mocks.modbus_serial_emulator import Ptu300Emulator
    from mocks.twin import build_twin
    from mocks.world_sources import met_source

    twin = build_twin(seed=6)
    with ModbusTcpServer(Ptu300Emulator(met_source(twin))) as emu:
        drv = ModbusMetSensor("met", emu.url, load_map("vaisala_ptu300"))
        drv.connect()
        try:
            for advance_s in (0.0, 1800.0):
                twin.devices().clock.sleep(advance_s)
                true = twin.world.weather(twin.world.clock.seconds())
                got = drv.read(0.5)
                # float32 on the wire: relative 2**-24 (6e-8) of ~1000 hPa < 1e-4 hPa
                assert got.pressure_hpa == pytest.approx(true["pressure_hpa"], abs=1e-4)
                assert got.temperature_c == pytest.approx(true["temperature_c"], abs=1e-5)
                assert got.humidity_pct == pytest.approx(true["humidity_pct"], abs=1e-5)
        finally:
            drv.close()


# ------------------------------------------------------------- the ESP's manual quirks
@pytest.fixture
def esp():
    table = SimulatedTable(fast_table_model(), seed=4)
    emu = NewportEmulator(table)
    url = se.register("esp", emu)
    yield SimpleNamespace(table=table, emu=emu, url=url)
    se.unregister("esp")


def test_motor_off_at_power_up_is_switched_on(esp):
    assert esp.emu.motor is False  # the ESP powers up with the motor off
    ctl = NewportController("tt", esp.url, timeout_s=0.2)
    ctl.connect()
    assert esp.emu.motor is True and b"1MO" in esp.emu.commands
    assert any(e[1] == "motor" for e in ctl.events)
    ctl.close()


def test_motor_off_is_refused_when_required(esp):
    ctl = NewportController("tt", esp.url, timeout_s=0.2, motor="require")
    with pytest.raises(DeviceFault, match=r"motor is off \(MO\? = 0\).*1MO"):
        ctl.connect()
    assert b"1MO" not in esp.emu.commands


def test_move_with_the_motor_off_is_error_113(esp):
    ctl = NewportController("tt", esp.url, timeout_s=0.2)
    ctl.connect()
    ctl.send(command_bytes(1, "MF"))
    with pytest.raises(DeviceFault, match=r"error 113 \(axis 1: motor not enabled\); switch the motor on \(1MO\)"):
        ctl.move_absolute(10.0)
    ctl.close()


def test_axis_units_are_read_and_converted(esp):
    esp.emu.units = 9  # radian
    tt = NewportTurntable("tt", NewportController("tt", esp.url, timeout_s=0.2), None, tolerance_deg=10 / 3600)
    tt.connect()
    assert tt.controller.units == 9 and tt.controller.deg_per_unit == pytest.approx(180 / math.pi, rel=1e-15)
    tt.move_to(90.0)
    pa = [c for c in esp.emu.commands if c.startswith(b"1PA")][0]
    assert float(pa[3:]) == pytest.approx(math.pi / 2, abs=5e-7)  # 6 decimals on the wire
    # TP? answers 5 decimals of a radian: 0.2" of rounding
    assert tt.read_encoder().angle_deg == pytest.approx(90.0, abs=0.5e-5 * 180 / math.pi + 1e-9)
    tt.close()


def test_linear_units_are_refused(esp):
    esp.emu.units = 2  # millimetre
    with pytest.raises(DeviceFault, match=r"units are 'millimeter' \(SN\? = 2\).*1SN7"):
        NewportController("tt", esp.url, timeout_s=0.2).connect()


def test_connect_is_retried(esp):
    esp.emu.inject("silence", count=1)
    ctl = NewportController("tt", esp.url, timeout_s=0.2, backoff_s=0.02)
    ctl.connect()
    assert [e[1] for e in ctl.events].count("retry") == 1
    ctl.close()


def test_silence_after_a_travel_limit_is_waited_out(esp):
    esp.emu.travel_deg, esp.emu.limit_silence_s = (-10.0, 10.0), 1.0
    ctl = NewportController("tt", esp.url, timeout_s=0.2, backoff_s=0.02, limit_silence_s=3.0)
    ctl.connect()
    ctl.move_absolute(20.0)  # runs into the + limit at 10 deg after 2*sqrt(10/1440) = 0.17 s
    t0 = time.monotonic()
    while not ctl.motion_done():
        time.sleep(0.02)
    time.sleep(0.2)
    code, dt = _timed(ctl.error_code)
    # the controller said nothing for 1 s, the driver kept asking instead of giving up
    assert code == 104 and "silent" in [e[1] for e in ctl.events]
    assert dt + (time.monotonic() - t0 - dt) >= 0.2 and dt <= guard(ctl.worst_case_s())
    assert ctl.position() == pytest.approx(10.0, abs=1e-5)
    ctl.close()


def test_a_controller_that_stays_silent_is_declared_dead(esp):
    ctl = NewportController("tt", esp.url, timeout_s=0.1, backoff_s=0.01, limit_silence_s=0.5)
    ctl.connect()
    esp.emu.inject("silence")
    err, dt = _timed(ctl.position)
    assert isinstance(err, DeviceTimeout) and dt >= 0.5  # not before the limit silence is over
    assert dt <= guard(ctl.worst_case_s())
    ctl.close()


def test_stage_encoder_is_the_position_source(esp):
    dev = SimpleNamespace(tables={"turntable": {"tolerance_deg": 10 / 3600}})
    tt = open_connection("table", {"driver": "newport_turntable", "port": esp.url, "limit_silence_s": 0.5}, dev)
    assert tt.encoder is None and tt.position_source == "stage"
    tt.connect()
    tt.move_to(135.0)
    assert b"1SU?" in esp.emu.commands and b"1TP?" in esp.emu.commands
    # the stage encoder is on the motor: it reads the commanded angle to TP?'s 5 decimals
    assert tt.read_encoder().angle_deg == pytest.approx(135.0, abs=0.5e-5)
    tt.close()


def test_stage_encoder_coarser_than_the_tolerance_is_refused(esp):
    esp.emu.encoder_step_deg = 0.01  # 36"
    tt = NewportTurntable("tt", NewportController("tt", esp.url, timeout_s=0.2), None, tolerance_deg=10 / 3600)
    with pytest.raises(DeviceFault, match=r"step 36.00 arcsec \(SU\?\) is coarser than the move tolerance 10.00 arcsec"):
        tt.connect()
    assert not tt.connected


def test_encoder_coarser_than_the_tolerance_is_refused_at_load_time():
    dev = SimpleNamespace(tables={"turntable": {"tolerance_deg": 10 / 3600,
                                                "encoder": {"port": "socket://127.0.0.1:1"}}})
    with pytest.raises(ConnectionConfigError) as info:
        open_connection("table", {"driver": "newport_turntable", "port": "sim://nobody"}, dev)
    text = str(info.value)
    # the map's BRT38 counts 4096 a turn: 1296000" / 4096 = 316.4" per count against 10.0"
    assert "turntable.encoder" in text and "316.4 arcsec per count" in text and "10.0 arcsec" in text
    dev.tables["turntable"]["encoder"]["counts_per_rev"] = CPR
    assert open_connection("table", {"driver": "newport_turntable", "port": "sim://nobody"}, dev).encoder is not None
