"""Cameras: OpenCV VideoCapture on a video file written here and the DepthAI driver's host-side
pieces (device tests are marked ``hardware`` and skipped unless HIL_OAK_IDS names connected OAK
devices). The session-folder replay camera is tested in tests/mocks/test_folder_camera.py."""

import os
import threading
import time
from datetime import datetime, timedelta, timezone
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from drivers.base import DeviceFault, DeviceTimeout, NotConnected
from drivers.camera_depthai import (DepthAICamera, DepthAIConfig, check_device_id, frame_from_image,
                                    frame_from_imgframe, host_reference, import_depthai, monotonic_to_utc)
from drivers.camera_opencv import OpenCVCamera, exposure_from_backend, exposure_to_backend, mid_exposure_utc, to_mono
from drivers.connections import ConnectionConfigError, open_connection

pytestmark = pytest.mark.timeout(30)
T0 = datetime(2026, 1, 2, 3, 4, 5, 600000, tzinfo=timezone.utc)
# lossless first; MJPG is lossy (the test then allows its measured ~16 ADU error)
CODECS = [("FFV1", ".mkv", 0), ("HFYU", ".avi", 0), ("MJPG", ".avi", 24)]


def _frames(n=4, shape=(48, 64), seed=1):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A video file of known mono frames, written as BGR by cv2.VideoWriter with the first codec
    this OpenCV build can write; returns (path, frames, allowed error in ADU)."""
    frames = _frames()
    folder = tmp_path_factory.mktemp("video")
    for fourcc, ext, tol in CODECS:
        path = folder / f"clip{ext}"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (64, 48), True)
        if not w.isOpened():
            continue
        for f in frames:
            w.write(cv2.cvtColor(f, cv2.COLOR_GRAY2BGR))
        w.release()
        return path, frames, tol
    pytest.skip("this OpenCV build writes none of FFV1, HFYU, MJPG")


class FakeClock:
    """Host clock returning T0 + k * 0.1 s on the k-th call."""

    def __init__(self):
        self.k = 0

    def __call__(self):
        self.k += 1
        return T0 + timedelta(seconds=0.1 * self.k)


# -------------------------------------------------------------------------------- OpenCV
def test_opencv_replays_video_file_exactly(video):
    path, frames, tol = video
    clock = FakeClock()
    cam = OpenCVCamera("cam0", path, exposure_s=0.2, latency_s=0.01, clock=clock)
    cam.connect()
    assert cam.resolution == (64, 48) and cam.backend == "FFMPEG"
    for k, expected in enumerate(frames, start=1):
        fr = cam.capture(2.0)
        assert fr.image.dtype == np.uint8 and fr.image.shape == (48, 64) and fr.bit_depth == 8
        # grey -> BGR -> codec -> BGR2GRAY: equal channels give the grey value back exactly if lossless
        assert int(np.abs(fr.image.astype(int) - expected).max()) <= tol
        # mid-exposure = arrival (the k-th clock read) - latency - exposure / 2, exactly
        assert fr.utc == T0 + timedelta(seconds=0.1 * k) - timedelta(seconds=0.01 + 0.1)
        assert fr.exposure_s == 0.2 and fr.metadata["exposure_source"] == "nominal"
    with pytest.raises(DeviceFault, match="end of the video file"):
        cam.capture(2.0)
    cam.close()


def test_opencv_loop_and_errors(video):
    path, frames, tol = video
    cam = OpenCVCamera("cam0", path, loop=True)
    with pytest.raises(NotConnected, match="cam0"):
        cam.trigger()
    cam.connect()
    with pytest.raises(DeviceTimeout, match="without trigger"):
        cam.read_frame(1.0)
    for _ in frames:
        cam.capture(2.0)
    again = cam.capture(2.0)  # the file starts over
    assert int(np.abs(again.image.astype(int) - frames[0]).max()) <= tol
    with pytest.raises(ValueError, match="exposure must be in"):
        cam.set_exposure(-1.0)
    cam.close()


def test_opencv_manual_exposure_required_but_unsupported(video):
    path, _, _ = video
    cam = OpenCVCamera("cam0", path, manual_exposure=True)
    with pytest.raises(DeviceFault, match="FFMPEG does not accept manual exposure"):
        cam.connect()
    assert not cam.connected


def test_opencv_bad_source():
    cam = OpenCVCamera("cam1", "/nonexistent/clip.mkv")
    with pytest.raises(NotConnected, match=r"cam1 \(/nonexistent/clip.mkv\).*check `port`"):
        cam.connect(2.0)
    with pytest.raises(ValueError, match="unknown OpenCV backend"):
        OpenCVCamera("cam1", "0", backend="nope")


def test_opencv_read_is_bounded_by_the_timeout(video):
    path, _, _ = video
    cam = OpenCVCamera("cam0", path)
    cam.connect()
    real = cam._cap
    hung = threading.Event()  # the read hangs until the test lets it go
    cam._cap = SimpleNamespace(read=lambda: (hung.wait(60.0), (False, None))[1], grab=real.grab,
                               getBackendName=real.getBackendName, release=real.release, set=real.set)
    cam.trigger()
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="read_frame: no answer within 0.2 s"):
        cam.read_frame(0.2)
    # at least the timeout, and returned while the read still hangs (it is left in its worker):
    # the read lasts 60 s, so the upper bound is a hang guard only (10 x the timeout + 1 s)
    assert 0.2 <= time.monotonic() - t0 <= 10 * 0.2 + 1.0
    hung.set()
    cam.close()


def test_open_connection_opencv(video):
    path, frames, tol = video
    cam = open_connection("cam0", {"driver": "opencv_camera", "port": str(path)})
    cam.connect()
    assert int(np.abs(cam.capture(2.0).image.astype(int) - frames[0]).max()) <= tol
    cam.close()


@pytest.mark.parametrize("bgr,grey", [((0, 0, 255), 76), ((0, 255, 0), 150), ((255, 0, 0), 29), ((10, 20, 30), 22)])
def test_to_mono_weights(bgr, grey):
    # BT.601: Y = 0.299 R + 0.587 G + 0.114 B; e.g. R=255 -> 76.2 -> 76; (B,G,R)=(10,20,30) -> 8.97 + 11.74 + 1.14 = 21.85 -> 22
    img = np.zeros((2, 3, 3), np.uint8)
    img[:] = bgr
    assert np.all(to_mono(img) == grey)
    y16 = np.full((2, 3), 40000, np.uint16)
    assert to_mono(y16) is y16 and to_mono(y16[:, :, None]).shape == (2, 3)
    with pytest.raises(ValueError):
        to_mono(np.zeros((2, 3, 2), np.uint8))


@pytest.mark.parametrize("seconds,unit,value", [(0.01, "100us", 100), (0.0333, "100us", 333), (1 / 64, "log2s", -6),
                                                (0.5, "log2s", -1)])
def test_exposure_units(seconds, unit, value):
    assert exposure_to_backend(seconds, unit) == value
    # back to seconds to within half a step of the unit (50 us; a factor sqrt(2) for log2)
    back = exposure_from_backend(value, unit)
    assert (abs(back - seconds) <= 50e-6) if unit == "100us" else (back / seconds == pytest.approx(1.0, abs=1e-12))


def test_mid_exposure_utc():
    assert mid_exposure_utc(T0, 0.5, 0.02) == T0 - timedelta(seconds=0.27)


# ------------------------------------------------------------------------------- DepthAI
@pytest.mark.parametrize("kw,match", [
    ({"device_id": "not-an-id"}, "MXID"),
    ({"device_id": "192.168.1.300"}, "MXID"),
    ({"socket": "CAM_Z"}, "socket"),
    ({"resolution": (1280,)}, "resolution"),
    ({"fps": 0.0}, "fps"),
    ({"fps": 30.0, "exposure_s": 0.05}, r"exposure_s must be in \[1e-06, 0.0333"),
    ({"iso": 50}, "iso"),
    ({"iso": 3200}, "iso"),
])
def test_depthai_config_validation(kw, match):
    args = {"device_id": "14442C10D13EABCE00", **kw}
    with pytest.raises(ValueError, match=match):
        DepthAIConfig(**args)


def test_depthai_device_ids():
    assert check_device_id("14442C10D13EABCE00") == "14442C10D13EABCE00"
    assert check_device_id(" 169.254.1.222 ") == "169.254.1.222"
    cfg = DepthAIConfig("14442C10D13EABCE00", fps=10.0, exposure_s=0.0123456)
    assert cfg.exposure_us == 12346 and cfg.exposure_range_s == (1e-6, 0.1)


def test_monotonic_to_utc_and_reference():
    ref = (1000.0, T0)
    assert monotonic_to_utc(1002.25, ref) == T0 + timedelta(seconds=2.25)
    assert monotonic_to_utc(999.5, ref) == T0 - timedelta(seconds=0.5)
    ticks = iter([10.0, 10.2])
    mono, utc = host_reference(lambda: next(ticks), lambda: T0)
    assert mono == pytest.approx(10.1, abs=1e-12) and utc == T0  # the mean of the two monotonic reads
    with pytest.raises(ValueError, match="timezone-aware"):
        monotonic_to_utc(1.0, (0.0, T0.replace(tzinfo=None)))


def test_frame_from_image():
    img = np.arange(12, dtype=np.uint8).reshape(3, 4)
    fr = frame_from_image("cam2", img, mid_mono_s=50.5, exposure_s=0.02, iso=400, reference=(50.0, T0), sequence=9)
    assert fr.utc == T0 + timedelta(seconds=0.5) and fr.gain == 4.0 and fr.exposure_s == 0.02
    assert fr.bit_depth == 8 and fr.metadata["iso"] == 400 and fr.metadata["sequence"] == 9
    assert np.array_equal(fr.image, img)
    raw10 = (np.arange(12, dtype=np.uint16).reshape(3, 4, 1) * 64)  # 10-bit codes MSB-aligned in uint16
    assert frame_from_image("cam2", raw10, mid_mono_s=0, exposure_s=1e-3, iso=100, reference=(0.0, T0),
                            bit_depth=10).bit_depth == 10
    with pytest.raises(ValueError, match="mono"):
        frame_from_image("cam2", np.zeros((3, 4, 3), np.uint8), mid_mono_s=0, exposure_s=1e-3, iso=100,
                         reference=(0.0, T0))


class FakeImgFrame:
    """What frame_from_imgframe reads of a depthai.ImgFrame (timedeltas on the host steady clock)."""

    def __init__(self, end_s, exposure_s, offset_arg=True):
        self.end_s, self.exposure_s, self.offset_arg = end_s, exposure_s, offset_arg

    def getExposureTime(self):
        return timedelta(seconds=self.exposure_s)

    def getTimestamp(self, *offset):
        if offset and not self.offset_arg:
            raise TypeError("getTimestamp() takes no offset")
        shift = {None: 0.0, "START": self.exposure_s, "MIDDLE": self.exposure_s / 2, "END": 0.0}[offset[0] if offset else None]
        return timedelta(seconds=self.end_s - shift)

    def getSensitivity(self):
        return 800

    def getSequenceNum(self):
        return 41

    def getFrame(self):
        return np.full((4, 5), 17, np.uint8)


@pytest.mark.parametrize("offset_arg", [True, False])
def test_frame_from_imgframe(offset_arg):
    dai = SimpleNamespace(CameraExposureOffset=SimpleNamespace(START="START", MIDDLE="MIDDLE", END="END"))
    msg = FakeImgFrame(end_s=200.030, exposure_s=0.020, offset_arg=offset_arg)
    fr = frame_from_imgframe("cam0", msg, dai, (200.0, T0), requested_exposure_s=0.019)
    # mid-exposure = end - exposure / 2 = 200.020 s on the host clock -> T0 + 20 ms (1 us float slack)
    assert abs((fr.utc - (T0 + timedelta(seconds=0.020))).total_seconds()) <= 1e-6
    assert fr.exposure_s == pytest.approx(0.020, abs=1e-9) and fr.gain == 8.0
    assert fr.metadata["sequence"] == 41 and fr.metadata["requested_exposure_s"] == 0.019


@pytest.mark.skipif(import_depthai() is not None, reason="depthai is installed")
def test_depthai_missing_is_reported():
    cam = open_connection("cam0", {"driver": "depthai_camera", "port": "14442C10D13EABCE00"})
    assert cam.resolution == (1280, 800)
    with pytest.raises(NotConnected, match="pip install depthai"):
        cam.connect()
    assert DepthAICamera.discover() == []


OAK_IDS = [i for i in os.environ.get("HIL_OAK_IDS", "").split(",") if i.strip()]


@pytest.mark.hardware
@pytest.mark.skipif(not OAK_IDS or import_depthai() is None, reason="needs HIL_OAK_IDS=<mxid,...> and depthai")
@pytest.mark.parametrize("mxid", OAK_IDS or ["none"])
def test_depthai_device_capture(mxid):
    cam = DepthAICamera(f"oak-{mxid}", mxid, resolution=(640, 400), fps=10.0, exposure_s=0.005, iso=200)
    cam.connect()
    try:
        t0 = datetime.now(timezone.utc)
        fr = cam.capture(3.0)
        # the frame was exposed after the trigger and before it came back (host clock, 1 ms slack)
        assert t0 - timedelta(milliseconds=1) <= fr.utc <= datetime.now(timezone.utc)
        assert fr.image.shape == (400, 640) and fr.exposure_s == pytest.approx(0.005, rel=0.05)
    finally:
        cam.close()


# ------------------------------------------------------------ the V4L2 backend's behaviour
class FakeV4L2:
    """A stand-in for cv2.VideoCapture on a UVC camera, as cap_v4l.cpp behaves: frames stream at
    ``period_s`` into ``nbuf`` buffers; read() returns the *oldest* filled buffer (waiting for one
    if none); CAP_PROP_POS_MSEC is that buffer's CLOCK_MONOTONIC stamp in ms (the end of its
    exposure); with CONVERT_RGB on, a Y16 frame comes back as 8-bit BGR (value / 256)."""

    def __init__(self, clock, *, period_s=0.1, nbuf=4, width=8, height=4):
        self.clock, self.period_s, self.nbuf = clock, period_s, nbuf
        self.w, self.h = width, height
        self.props = {}
        self.t0 = clock()
        self.next_read = 0  # index of the next frame to hand out
        self.stamp_ms = 0.0

    def isOpened(self):
        return True

    def getBackendName(self):
        return "V4L2"

    def set(self, prop, value):
        import cv2

        self.props[prop] = value
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            self.nbuf = int(value)
        return prop in (cv2.CAP_PROP_BUFFERSIZE, cv2.CAP_PROP_CONVERT_RGB, cv2.CAP_PROP_FPS, cv2.CAP_PROP_FOURCC,
                        cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT)

    def get(self, prop):
        import cv2

        return {cv2.CAP_PROP_FRAME_WIDTH: self.w, cv2.CAP_PROP_FRAME_HEIGHT: self.h,
                cv2.CAP_PROP_POS_MSEC: self.stamp_ms, cv2.CAP_PROP_FPS: 1 / self.period_s}.get(prop, -1.0)

    def read(self):
        import cv2

        now = self.clock()
        done = int((now - self.t0) / self.period_s + 1e-9)  # frames 0 .. done-1 have ended
        oldest = max(self.next_read, done - self.nbuf)  # older ones were overwritten
        if oldest >= done:  # none waiting: wait for the next frame to end
            self.clock.advance(self.t0 + (oldest + 1) * self.period_s - now)
        k = oldest
        self.next_read = k + 1
        self.stamp_ms = (self.t0 + (k + 1) * self.period_s) * 1e3
        raw = np.full((self.h, self.w), 1000 * (k + 1) + 7, np.uint16)  # the frame's number in its pixels
        if self.props.get(cv2.CAP_PROP_CONVERT_RGB, 1):
            g = (raw // 256).astype(np.uint8)
            return True, np.dstack([g, g, g])
        return True, raw.view(np.uint8).reshape(self.h, 2 * self.w)  # the raw buffer's bytes


class FakeMonotonic:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t

    def advance(self, dt):
        self.t += max(0.0, dt)


def _fake_camera(**kw):
    mono = FakeMonotonic()
    cap = FakeV4L2(mono, **{k: kw.pop(k) for k in ("period_s", "nbuf") if k in kw})
    cam = OpenCVCamera("cam0", "/dev/video0", backend="V4L2", monotonic=mono, capture_factory=lambda src, api: cap,
                       exposure_s=0.05, manual_exposure=False, **kw)
    cam.connect()
    return cam, cap, mono


def test_stale_buffered_frames_are_dropped():
    cam, cap, mono = _fake_camera(pixel_format="Y16 ", buffer_size=4)
    mono.advance(1.02)  # ten frames streamed since the camera opened; the last four wait in the buffers
    cam.trigger()
    t_trigger = mono()
    f = cam.read_frame(2.0)
    start = cap.stamp_ms / 1e3 - cam.exposure_s
    assert start >= t_trigger  # the frame returned was exposed after the trigger
    assert f.metadata["dropped_before_trigger"] == 4 and f.metadata["timestamp_source"] == "driver"
    # the mid-exposure stamp is the driver's buffer stamp minus half the exposure
    assert int(f.image[0, 0]) == 1000 * 11 + 7  # frame 10, the first to start after the trigger at 1.02 s
    # its stamp (end of exposure, on the monotonic clock) is when it arrived here: mid = arrival - exposure / 2
    arrival = datetime.fromisoformat(f.metadata["arrival_utc"])
    assert (arrival - f.utc).total_seconds() == pytest.approx(0.5 * cam.exposure_s, abs=1e-6)


def test_raw_16_bit_needs_convert_rgb_off():
    import cv2

    cam, cap, _ = _fake_camera(pixel_format="Y16 ")
    assert cap.props[cv2.CAP_PROP_CONVERT_RGB] == 0 and cam.accepted["convert_rgb_off"]
    assert cap.props[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"Y16 ")
    cam.trigger()
    f = cam.read_frame(1.0)
    assert f.image.dtype == np.uint16 and f.image.shape == (4, 8) and int(f.image[0, 0]) % 1000 == 7  # all 16 bits
    cam.close()
    # with CONVERT_RGB on (OpenCV's default) the same frame arrives as 8 bits: the low byte is gone
    cam8, cap8, _ = _fake_camera()
    cam8.trigger()
    g = cam8.read_frame(1.0)
    assert g.image.dtype == np.uint8 and int(g.image[0, 0]) == int(f.image[0, 0]) // 256


def test_buffer_size_and_frame_rate_are_requested():
    import cv2

    cam, cap, _ = _fake_camera(fps=5.0)
    assert cap.props[cv2.CAP_PROP_BUFFERSIZE] == 1 and cam.accepted["buffer_size"]  # one buffer for a device
    assert cap.props[cv2.CAP_PROP_FPS] == 5.0 and cam.accepted["fps"] == pytest.approx(10.0)  # what it read back
    with pytest.raises(ValueError, match="buffer_size must be 1..10"):
        OpenCVCamera("cam0", "/dev/video0", buffer_size=11)


def test_real_opencv_keeps_the_properties_it_documents():
    """What OpenCV itself allows without a device: the property ids the driver sets exist, and a
    capture that is not open refuses them (so the driver's ``accepted`` is honest)."""
    import cv2

    cap = cv2.VideoCapture()
    for prop in (cv2.CAP_PROP_CONVERT_RGB, cv2.CAP_PROP_BUFFERSIZE, cv2.CAP_PROP_FPS, cv2.CAP_PROP_POS_MSEC,
                 cv2.CAP_PROP_FOURCC):
        assert isinstance(prop, int) and cap.set(prop, 1) is False
    assert cv2.VideoWriter_fourcc(*"Y16 ") == 0x20363159


@pytest.mark.parametrize("url", ["rtsp://10.0.0.2/stream", "http://example.org/cam.mjpg", "https:x"])
def test_url_ports_are_refused(url):
    with pytest.raises(ValueError, match="URL; OpenCV would fetch it over the network"):
        OpenCVCamera("cam0", url)
    with pytest.raises(ConnectionConfigError, match=r"connections\.cam0\.port.*allow_url"):
        open_connection("cam0", {"driver": "opencv_camera", "port": url})
    cam = open_connection("cam0", {"driver": "opencv_camera", "port": url, "allow_url": True})
    assert cam.source == url  # allowed explicitly (not opened here)


def test_depthai_socket_is_required_per_camera():
    with pytest.raises(ConnectionConfigError, match=r"connections\.cam0\.socket.*CAM_B or CAM_C"):
        open_connection("cam0", {"driver": "depthai_camera", "port": "14442C10D13EABCE00"})
    cam = open_connection("cam0", {"driver": "depthai_camera", "port": "14442C10D13EABCE00", "socket": "CAM_C"})
    assert cam.config.socket == "CAM_C"
