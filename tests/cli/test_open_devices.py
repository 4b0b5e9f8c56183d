"""``hil.cli.common.open_devices``, how every command chooses its devices: the twin when asked
(``--mock``) or when the device file has no ``[connections]``, else the drivers its connections
name, with errors that name the file and the key."""

import pytest

from drivers.base import DeviceTimeout, register_driver
from hil.cli.common import open_devices
from hil.device import nominal_device, save_device
from hil.errors import DeviceFileError
from stub_devices import StubCamera


def test_open_devices_defaults_to_the_twin(tmp_path):
    devices, twin = open_devices()
    assert sorted(devices.cameras) == ["cam0", "cam1", "cam2"] and twin.nominal.camera_names == ["cam0", "cam1", "cam2"]
    # every device is the twin's (its sim:// ports), none missing
    insts = [*devices.cameras.values(), devices.inclinometer, devices.met, devices.turntable]
    assert all(str(d.port).startswith("sim://") for d in insts), [d.port for d in insts]
    # a device file without [connections] is simulated too, with its own cameras
    dev = nominal_device(focal_length_mm=50.0)
    path = save_device(dev, tmp_path / "head.toml")
    devices, twin = open_devices(path)
    assert twin.nominal.cameras[0].focal_length_mm == 50.0


def _with_connections(tmp_path, driver: str, cameras=("cam0", "cam1", "cam2")):
    path = save_device(nominal_device(), tmp_path / "head.toml")
    text = path.read_text() + "".join(f'\n[connections.{c}]\ndriver = "{driver}"\nport = "sim://{c}"\n'
                                      for c in cameras)
    path.write_text(text)
    return path


def test_open_devices_unknown_driver_names_file_and_key(tmp_path):
    path = _with_connections(tmp_path, "no-such-driver")
    with pytest.raises(DeviceFileError) as exc:
        open_devices(path)
    msg = str(exc.value)
    assert str(path) in msg and "connections.cam0.driver" in msg and "unknown driver 'no-such-driver'" in msg
    devices, twin = open_devices(path, mock=True)  # --mock overrides the connections
    assert twin.nominal.camera_names == ["cam0", "cam1", "cam2"]
    assert sorted(devices.cameras) == ["cam0", "cam1", "cam2"]
    assert all(str(c.port).startswith("sim://") for c in devices.cameras.values())


class _FakeCamera(StubCamera):
    """A driver whose camera never delivers a frame (to show the registry path)."""

    def __init__(self, name, config, device):
        super().__init__(name, port=config.get("port"))


def test_open_devices_uses_registered_drivers(tmp_path):
    register_driver("test-fake-camera")(_FakeCamera)
    devices, twin = open_devices(_with_connections(tmp_path, "test-fake-camera"))
    assert twin is None and all(isinstance(c, _FakeCamera) for c in devices.cameras.values())
    with pytest.raises(DeviceTimeout, match=r"^cam0 \(sim://cam0\): no frame$"):
        devices.cameras["cam0"].capture()
    with pytest.raises(DeviceFileError, match=r"no connection for camera\(s\) \['cam2'\]"):
        open_devices(_with_connections(tmp_path, "test-fake-camera", ("cam0", "cam1")))
