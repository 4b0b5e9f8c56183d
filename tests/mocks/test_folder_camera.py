"""The session-folder replay camera (``folder_camera``, :mod:`mocks.folder_camera`): it replays a
recorded session's frames with their time stamps and exposures, loops or ends, names what is
missing, and registers its driver when its module is imported."""

import numpy as np
import pytest

from drivers.base import DeviceFault, DeviceTimeout, NotConnected, ProtocolError, as_utc
from drivers.connections import open_connection
from mocks.folder_camera import FolderCamera

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def session(tmp_path):
    from hil.session import SessionWriter

    rng = np.random.default_rng(7)
    imgs = [rng.integers(0, 65536, (20, 30), dtype=np.uint16) for _ in range(3)]
    with SessionWriter(tmp_path / "s") as w:
        for k, img in enumerate(imgs):
            utc = f"2026-01-02T03:04:{5 + k:02d}.250Z"
            w.append({"sample": k, "utc": utc, "frame_utc": {"cam0": utc}, "exposure_s": {"cam0": 0.1 * (k + 1)}},
                     frames={"cam0": img, "cam1": None})
        w.append({"sample": 3, "utc": "2026-01-02T03:04:09.000Z"}, frames={"cam0": None})  # a failed sample
    return tmp_path / "s", imgs


def test_folder_camera_replays_the_session(session):
    folder, imgs = session
    cam = FolderCamera("cam0", folder)
    cam.connect()
    assert cam.resolution == (30, 20) and cam.remaining == 3
    for k, img in enumerate(imgs):
        fr = cam.capture()
        assert np.array_equal(fr.image, img) and fr.image.dtype == np.uint16 and fr.bit_depth == 16
        assert fr.utc == as_utc(f"2026-01-02T03:04:{5 + k:02d}.250Z")
        assert fr.exposure_s == pytest.approx(0.1 * (k + 1), abs=1e-15)  # JSON keeps the float exactly
    with pytest.raises(DeviceFault, match="end of the session: all 3 frames"):
        cam.trigger()
    cam.close()


def test_folder_camera_loop_and_errors(session, tmp_path):
    folder, imgs = session
    cam = FolderCamera("cam0", folder, loop=True)
    cam.connect()
    with pytest.raises(DeviceTimeout):
        cam.read_frame()
    for _ in range(4):
        fr = cam.capture()
    assert np.array_equal(fr.image, imgs[0])  # started over
    (folder / "frames" / "000001_cam0.png").unlink()
    with pytest.raises(ProtocolError, match="frame of sample 1"):
        cam.capture()
    with pytest.raises(NotConnected, match="no frame of camera 'cam1'"):
        FolderCamera("cam1", folder).connect()
    with pytest.raises(NotConnected, match="cannot replay"):
        FolderCamera("cam0", tmp_path / "nothing").connect()


def test_open_connection_folder(session):
    folder, imgs = session
    cam = open_connection("cam0", {"driver": "folder_camera", "port": str(folder)})
    cam.connect()
    assert np.array_equal(cam.capture().image, imgs[0])
