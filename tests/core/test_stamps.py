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


def _budget_shift_px(k_sigma: float) -> float:
    """The largest move (px) of a predicted star over the frame when the camera differs from the
    nominal one by ``k_sigma`` of each of the paper budget's device terms, the terms' worst
    moves added as if they fell on the same pixel."""
    from pathlib import Path

    import hil
    from hil.budget import load_budget
    from hil.device import nominal_device

    budget = load_budget(Path(hil.__file__).parent / "data" / "paper_budget.toml")
    cam = nominal_device().cameras[0]
    u, v = np.meshgrid(np.linspace(-0.5, cam.width - 0.5, 33), np.linspace(-0.5, cam.height - 0.5, 25))
    rays = cam.unproject_body(u.ravel(), v.ravel())
    d = {key: k_sigma * budget[f"device.{key}"].sigma for key in
         ("focal_length", "principal_point", "k1", "mount_azimuth", "mount_elevation", "mount_roll")}
    moved = [cam.with_(focal_length_mm=cam.focal_length_mm + d["focal_length"]),
             cam.with_(principal_point_px=tuple(p + d["principal_point"] for p in cam.principal_point_px)),
             cam.with_(distortion=(cam.distortion[0] + d["k1"], *cam.distortion[1:])),
             cam.with_(azimuth_deg=cam.azimuth_deg + d["mount_azimuth"] / 3600.0),
             cam.with_(elevation_deg=cam.elevation_deg + d["mount_elevation"] / 3600.0),
             cam.with_(roll_deg=cam.roll_deg + d["mount_roll"] / 3600.0)]
    total = 0.0
    for c in moved:
        uu, vv, _ = c.project_body(rays)
        total += float(np.hypot(uu - u.ravel(), vv - v.ravel()).max())
    return total


def test_margin_covers_a_prediction_moved_by_another_calibration():
    # a re-solve with another device moves a prediction by the camera's own change (5 sigma of
    # every budget term at once, worst case: 1.5 px) and by the prior's, whose attitude (the
    # last fix) moves with the cameras' pointing by as much again; the box about the rounded
    # prediction then moves by at most floor(shift) + 1 whole px a side, which MARGIN_PX must hold
    from hil.stamps import MARGIN_PX

    shift = 2.0 * _budget_shift_px(5.0)
    assert int(np.floor(shift)) + 1 <= MARGIN_PX


@pytest.mark.parametrize("u, v", [(511.3, 383.8), (2.2, 3.7), (1020.6, 765.1), (-8.3, 400.4), (700.5, 770.2)])
def test_the_tracking_box_of_a_moved_prediction_lies_inside_its_stamp(u, v):
    # the stamp about a live prediction holds the tracking centroider's whole search box (the
    # part inside the frame) about the same prediction moved by up to MARGIN_PX - 1 px
    from hil.stamps import MARGIN_PX, cut_stamps

    radius = 18.82
    half, box = stamp_half(radius), stamp_half(radius, 0)
    frame = np.arange(768 * 1024, dtype=np.uint32).reshape(768, 1024)  # each pixel its own index
    cut, origin = cut_stamps(frame, np.array([[u, v]]), half)
    held = set(cut[0].ravel().tolist())
    step = MARGIN_PX - 1.0
    for du, dv in [(step, 0), (-step, 0), (0, step), (0, -step), (0.7 * step, -0.7 * step)]:
        cu, cv = round(u + du), round(v + dv)
        rows = range(max(cv - box, 0), min(cv + box, 767) + 1)
        cols = range(max(cu - box, 0), min(cu + box, 1023) + 1)
        need = {r * 1024 + c for r in rows for c in cols}
        assert need <= held, f"box about ({u + du:.1f}, {v + dv:.1f}) leaves the stamp at {origin[0]}"
