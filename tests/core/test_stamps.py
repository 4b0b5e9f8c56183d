"""hil/stamps.py: the stamps file of the ``stamps`` frame policy written and read back."""

from __future__ import annotations

import numpy as np
import pytest

from hil.errors import InputError, SessionError
from hil.stamps import encode_stamps, frames_from_stamps, stamp_half


def _frames(dtype, quantum=1):
    rng = np.random.default_rng(4)
    top = np.iinfo(dtype).max
    a = np.clip(rng.normal(top * 0.1, top * 0.01, (768, 1024)), 0, top)
    return {"cam0": (np.round(a / quantum) * quantum).astype(dtype),
            "cam1": (np.round(a[::-1] / quantum) * quantum).astype(dtype)}


@pytest.mark.parametrize("dtype, quantum", [(np.uint16, 1), (np.uint16, 16), (np.uint8, 1)])
def test_stamps_round_trip(dtype, quantum):
    frames = _frames(dtype, quantum)
    if quantum > 1:
        frames["cam0"][301, 500] = frames["cam0"][302, 500] = 65535  # clipped pixels of 12-bit data
        frames["cam0"][303, 500] = 65520
    # windows inside, at a corner (moved inside the frame) and none for cam1
    windows = {"cam0": np.array([[500.2, 300.7], [3.0, 2.0], [1020.0, 766.0]]), "cam1": np.zeros((0, 2))}
    back = frames_from_stamps(encode_stamps(frames, windows, radius_px=18.8))
    h = stamp_half(18.8)
    assert back.keys() == frames.keys()
    for cam, img in frames.items():
        assert back[cam].dtype == img.dtype and back[cam].shape == img.shape
        if quantum > 1:
            assert not np.any(back[cam][back[cam] < 65535] % quantum)  # the data step survives
    a, b = frames["cam0"], back["cam0"]
    np.testing.assert_array_equal(b[301 - h:302 + h, 500 - h:501 + h], a[301 - h:302 + h, 500 - h:501 + h])
    np.testing.assert_array_equal(b[:2 * h + 1, :2 * h + 1], a[:2 * h + 1, :2 * h + 1])
    np.testing.assert_array_equal(b[-2 * h - 1:, -2 * h - 1:], a[-2 * h - 1:, -2 * h - 1:])
    # outside the stamps: noise at the stamps' level (median within 1 ADU step, rms within 5 %)
    out = b[400:700, 100:400].astype(float)
    ref = a[400:700, 100:400].astype(float)
    assert abs(np.median(out) - np.median(ref)) <= max(quantum, 1) + 0.01 * np.median(ref)
    assert np.std(out) == pytest.approx(np.std(ref), rel=0.05)


def test_not_a_stamps_file_is_named():
    with pytest.raises(SessionError, match="not a readable stamps file") as exc:
        frames_from_stamps(b"not FITS at all" * 200, path="x/000001_stamps.fits")
    assert isinstance(exc.value, InputError) and "000001_stamps.fits" in str(exc.value)


def test_plan_file_chooses_the_policy(tmp_path):
    from field.plans import load_plan_file
    from hil.capture import PlanFileError

    p = tmp_path / "plan.toml"
    p.write_text('frames = "none"\nfull_every = 30\n[[position]]\nturntable_deg = 0.0\nsamples = 4\n')
    plan = load_plan_file(p)
    assert (plan.frames, plan.full_every) == ("none", 30)
    p.write_text('frames = "some"\n[[position]]\nturntable_deg = 0.0\n')
    with pytest.raises(PlanFileError, match="frames"):
        load_plan_file(p)
