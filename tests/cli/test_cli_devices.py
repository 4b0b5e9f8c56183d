"""``hil devices list/read/watch/setup`` against real drivers talking to the emulators (sim://
serial, RTU over TCP and Modbus TCP on 127.0.0.1), against the twin with --mock and with
--mock-cameras, and the examples/ device files against ``mocks.bench``. Run in-process with
CliRunner so the sim:// emulators registered here are the ones the CLI opens."""

import itertools
import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from hil.cli.devices_app import devices_app
from hil.device import nominal_device, save_device
from mocks import serial_emulators as se
from mocks.modbus_serial_emulator import WxtEmulator
from mocks.turntable_emulators import BriterEncoderEmulator, NewportEmulator, SimulatedTable

pytestmark = pytest.mark.timeout(60)
CPR = 2 ** 21
MET = {"temperature_c": -5.3, "pressure_hpa": 990.1, "humidity_pct": 40.2}


def _lines(result):
    return [json.loads(line) for line in result.stdout.splitlines() if line.strip()]


@pytest.fixture
def rig(tmp_path):
    """Emulators for an inclinometer, a met sensor and a turntable, a video file for a camera,
    and a device file whose [connections] names them all."""
    ags = se.AgsEmulator(lambda: (0.43, -0.084))
    se.register("cli-ags", ags)
    wxt = WxtEmulator(lambda: dict(MET))  # as shipped: ASCII until `hil devices setup`
    met = se.SerialTcpServer(wxt).start()
    table = SimulatedTable()
    se.register("cli-np", NewportEmulator(table))
    enc = se.SerialTcpServer(BriterEncoderEmulator(table, counts_per_rev=CPR)).start()
    video = tmp_path / "cam0.mkv"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (64, 48), True)
    assert w.isOpened()  # FFV1 in .mkv works in this OpenCV build (see test_cameras)
    for v in (10, 200):
        w.write(np.full((48, 64, 3), v, np.uint8))
    w.release()
    dev = save_device(nominal_device(), tmp_path / "head.toml")
    text = dev.read_text() + f"""
[connections.incl]
driver = "ags_inclinometer"
port = "sim://cli-ags"
timeout_s = 0.2

[connections.weather]
driver = "modbus_met"
port = "{met.url}"
map = "wxt536"

[connections.table]
driver = "newport_turntable"
port = "sim://cli-np"
limit_silence_s = 0.2

[connections.cam0]
driver = "opencv_camera"
port = "{video}"

[turntable.encoder]
port = "{enc.url}"
counts_per_rev = {CPR}
"""
    dev.write_text(text)
    res = CliRunner().invoke(devices_app, ["setup", "weather", "--device", str(dev), "--timeout", "0.5"])
    assert res.exit_code == 0, res.output
    assert "protocol set: 0XU,M=M" in res.stdout and wxt.protocol == "modbus"
    yield {"device": str(dev), "ags": ags, "met": met, "wxt": wxt, "enc": enc, "tmp": tmp_path}
    met.stop()
    enc.stop()
    se.unregister("cli-ags")
    se.unregister("cli-np")


def test_list_shows_found_and_answering(rig):
    res = CliRunner().invoke(devices_app, ["list", "--device", rig["device"], "--json", "--timeout", "0.5"])
    assert res.exit_code == 0, res.output
    rows = {r["device"]: r for r in _lines(res)}
    assert set(rows) == {"incl", "weather", "table", "cam0"}
    assert all(r["found"] and r["answers"] for r in rows.values())
    assert rows["incl"]["reading"]["tilt_deg"] == [0.43, -0.084]  # exact: 3 decimals on the wire
    # WXT map: 0.1 steps; -5.3 and 990.1 are on the grid (half a step 0.05 bounds the rounding)
    assert rows["weather"]["reading"]["met"]["temperature_c"] == pytest.approx(-5.3, abs=0.05)
    assert rows["weather"]["kind"] == "met" and rows["table"]["kind"] == "turntable"
    # at rest the table is at 0: encoder error 2.5" + 1" quantum + 0.62" count, wrapped near 0/360
    angle = rows["table"]["reading"]["turntable_deg"]
    assert min(angle, 360.0 - angle) * 3600 <= 2.5 + 1.0 + 0.62 + 1e-6
    assert rows["cam0"]["reading"]["shape"] == [48, 64] and rows["cam0"]["reading"]["max_adu"] == 10


def test_list_reports_missing_and_misconfigured(rig, tmp_path, monkeypatch):
    # depthai searches 10 s for an absent device id by default; what is checked is the report,
    # so its search is cut to 1 s (DEPTHAI_SEARCH_TIMEOUT, ms, read at each connection)
    monkeypatch.setenv("DEPTHAI_SEARCH_TIMEOUT", "1000")
    dev = tmp_path / "bad.toml"
    dev.write_text(open(rig["device"]).read() + """
[connections.oak]
driver = "depthai_camera"
port = "14442C10D13EABCE00"
socket = "CAM_B"

[connections.typo]
driver = "ags_inclinometr"
port = "sim://cli-ags"
""")
    rig["ags"].inject("silence")
    res = CliRunner().invoke(devices_app, ["list", "--device", str(dev), "--timeout", "0.1"])
    assert res.exit_code == 2  # a misconfigured connection is bad input
    out = " ".join(res.stdout.split())  # rich may wrap long lines
    assert "typo" in out and "misconfigured" in out and "connections.typo.driver" in out and "ags_inclinometer" in out
    assert "found, no answer" in out and "incl (sim://cli-ags)" in out
    assert "oak" in out and ("not found" in out)


def test_read_once(rig):
    res = CliRunner().invoke(devices_app, ["read", "incl", "--device", rig["device"], "--json"])
    assert res.exit_code == 0, res.output
    (r,) = _lines(res)
    assert r["device"] == "incl" and r["kind"] == "inclinometer" and r["tilt_deg"] == [0.43, -0.084]
    assert res.stderr == f"devices: the [connections] of {rig['device']}\n"  # neither --mock nor --real: the file's
    res = CliRunner().invoke(devices_app, ["read", "table", "--device", rig["device"]])
    assert res.exit_code == 0 and "angle=" in res.stdout


def test_read_errors(rig):
    res = CliRunner().invoke(devices_app, ["read", "nosuch", "--device", rig["device"]])
    assert res.exit_code == 2 and "no connection 'nosuch'" in res.stderr and "incl, weather, table, cam0" in res.stderr
    rig["ags"].inject("silence")
    res = CliRunner().invoke(devices_app, ["read", "incl", "--device", rig["device"], "--timeout", "0.1"])
    assert res.exit_code == 1 and "incl (sim://cli-ags)" in res.stderr


def test_watch_streams_and_survives_a_failed_reading(rig):
    seq = itertools.count()
    se.register("cli-ags", se.AgsEmulator(lambda: (0.001 * next(seq), 0.5)))
    res = CliRunner().invoke(devices_app, ["watch", "incl", "--device", rig["device"], "--count", "3",
                                           "--interval", "0.01", "--json"])
    assert res.exit_code == 0, res.output
    xs = [r["tilt_deg"][0] for r in _lines(res)]
    assert len(xs) == 3 and all(b > a for a, b in zip(xs, xs[1:]))  # a fresh reading each time
    emu = se.AgsEmulator(lambda: (0.25, 0.5), free_running=False)
    se.register("cli-ags", emu)
    emu.inject("silence", count=3)  # all 3 attempts of the first reading
    res = CliRunner().invoke(devices_app, ["watch", "incl", "--device", rig["device"], "--count", "3",
                                           "--interval", "0.01", "--json", "--timeout", "0.1"])
    lines = _lines(res)
    assert res.exit_code == 1 and len(lines) == 3
    assert lines[0]["error_type"] == "DeviceTimeout" and lines[1]["tilt_deg"] == [0.25, 0.5]


def test_mock_devices(rig):
    from mocks.twin import build_twin

    res = CliRunner().invoke(devices_app, ["list", "--mock", "--json"])
    assert res.exit_code == 0
    rows = {r["device"]: r for r in _lines(res)}
    assert set(rows) == {"cam0", "cam1", "cam2", "inclinometer", "met", "turntable"} and all(r["answers"] for r in rows.values())
    # --mock maps a connection name to the twin device of the same kind; the seed makes it repeatable
    res = CliRunner().invoke(devices_app, ["read", "incl", "--device", rig["device"], "--mock", "--json", "--seed", "4"])
    assert res.exit_code == 0, res.output
    (r,) = _lines(res)
    assert res.stderr == "devices: the digital twin, seed 4 (--mock)\n"
    expected = build_twin(seed=4).devices().inclinometer.read().tilt_deg
    assert r["device"] == "inclinometer" and r["tilt_deg"] == [expected[0], expected[1]]  # same draws, bit for bit
    res = CliRunner().invoke(devices_app, ["watch", "met", "--mock", "--count", "2", "--interval", "60", "--json"])
    utcs = [x["utc"] for x in _lines(res)]
    assert res.exit_code == 0 and utcs == ["2014-10-10T14:00:00.000Z", "2014-10-10T14:01:00.000Z"]  # twin clock


def test_setup_of_a_device_without_one(rig):
    res = CliRunner().invoke(devices_app, ["setup", "incl", "--device", rig["device"]])
    assert res.exit_code == 2 and "has no set-up step" in res.stderr


def test_watch_reconnects_after_a_drop_that_outlasts_the_retries(rig):
    emu = se.AgsEmulator(lambda: (0.25, 0.5), free_running=False)
    se.register("cli-ags", emu)

    class Dropper:  # the line drops before the first reading and is back for the second
        calls = 0

    orig = emu.receive

    def receive(data, now, out):
        if data == b"R":
            Dropper.calls += 1
            if Dropper.calls == 1:
                emu.disconnect(0.3)  # longer than the driver's 3 attempts at 0.02 s backoff
                return
        orig(data, now, out)

    emu.receive = receive
    res = CliRunner().invoke(devices_app, ["watch", "incl", "--device", rig["device"], "--count", "3",
                                           "--interval", "0.2", "--json", "--timeout", "0.05"])
    lines = _lines(res)
    kinds = [("error" if "error" in x else x.get("event", "reading")) for x in lines]
    assert kinds[0] == "error" and lines[0]["error_type"] in ("NotConnected", "DeviceTimeout")
    assert "reconnected" in kinds and kinds[-1] == "reading" and lines[-1]["tilt_deg"] == [0.25, 0.5]
    assert res.exit_code == 1  # a reading failed, and the watch says so


def test_mock_cameras_with_real_sensors(rig):
    res = CliRunner().invoke(devices_app, ["list", "--device", rig["device"], "--json", "--mock-cameras"])
    rows = {r["device"]: r for r in _lines(res)}
    assert rows["cam0"]["driver"] == "twin" and rows["cam0"]["answers"]  # the twin's cam0, 1024 x 768
    assert rows["cam0"]["reading"]["shape"] == [768, 1024]
    assert rows["incl"]["driver"] == "ags_inclinometer" and rows["incl"]["answers"]
    assert res.exit_code == 0, res.output


# ------------------------------------------------------------------- examples/ and mocks.bench
EXAMPLES = sorted((__import__("pathlib").Path(__file__).parents[2] / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_example_device_files_load(path):
    from hil.device import load_device
    from hil.cli.common import open_devices

    devices, twin = open_devices(load_device(path))
    assert twin is None and len(devices.cameras) == 3
    assert None not in (devices.inclinometer, devices.met, devices.turntable)


@pytest.mark.xdist_group("example-device-ports")   # binds the examples' ports, as docs/bench-guide.md's test
@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_examples_against_the_bench_emulators(path):
    import tomllib

    from mocks.bench import start_bench

    servers = start_bench(tomllib.loads(path.read_text()))
    try:
        assert {n for n, _, _ in servers} == {"inclinometer", "met", "turntable"}
        res = CliRunner().invoke(devices_app, ["list", "--device", str(path), "--json", "--mock-cameras"])
        rows = {r["device"]: r for r in _lines(res)}
        assert res.exit_code == 0, res.output
        assert all(rows[n]["answers"] for n in ("inclinometer", "met", "turntable", "cam0", "cam1", "cam2"))
        # the bench's readings: a level head with a 0.0012 / -0.0007 deg bias and 0.0008 deg noise
        # (5 sigma: 0.004 deg), the weather 8 C / 990 hPa / 60 % with 0.16 C / 0.24 hPa / 1.6 % noise
        rho, tau = rows["inclinometer"]["reading"]["tilt_deg"]
        assert abs(rho - 0.0012) <= 0.0045 and abs(tau + 0.0007) <= 0.0045
        met = rows["met"]["reading"]["met"]
        assert abs(met["pressure_hpa"] - 990.0) <= 5 * 0.24 + 0.05 and abs(met["temperature_c"] - 8.0) <= 5 * 0.16 + 0.05
        res = CliRunner().invoke(devices_app, ["watch", "turntable", "--device", str(path), "--count", "2",
                                               "--interval", "0.1", "--json"])
        assert res.exit_code == 0, res.output and len(_lines(res)) == 2
    finally:
        for _, _, srv in servers:
            srv.stop()
