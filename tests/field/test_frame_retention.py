"""The frame-retention policies (docs/formats.md "Frame retention"): one twin night recorded with
each, re-solved by the one re-solver (hil solve, field replay), compared with the full policy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from field.runner import RunConfig
from field.twin import run_twin_session
from hil.resolve import solve_session
from hil.session import Session, read_frame

pytestmark = pytest.mark.slow

N = 12
FULL_EVERY = 5
#: fixes re-solved from stamps agree with those from the full frames to 0.01" (the stated
#: tolerance); the windows hold the same pixels, so they are in fact equal to rounding.
TOL_ARCSEC = 0.01


@pytest.fixture(scope="module")
def nights(tmp_path_factory):
    root = tmp_path_factory.mktemp("retention")
    out = {}
    for policy in ("full", "stamps", "none"):
        folder = root / policy
        run_twin_session(folder, seed=3, config=RunConfig(samples=N, frames=policy, full_every=FULL_EVERY,
                                                          recording=False, figures=False))
        out[policy] = folder
    return out


def _ids(fix):
    return [(s["camera"], s["hip"]) for s in fix.stars]


def test_policy_recorded_in_session_json(nights):
    for policy, folder in nights.items():
        meta = json.loads((folder / "session.json").read_text())
        assert meta["field"]["frames"] == policy
        assert meta["field"]["full_every"] == FULL_EVERY
        assert Session(folder).frame_policy == policy


def test_stamps_resolve_to_the_full_fixes(nights):
    full = list(solve_session(nights["full"]))
    stamps = list(solve_session(nights["stamps"]))
    assert len(full) == len(stamps) == N
    lines = list(Session(nights["stamps"]).samples())
    kinds = {n for s in lines for n in s.frames.values()}
    assert any(str(k).endswith("_stamps.fits") for k in kinds), "no sample was kept as stamps"
    assert any(str(k).endswith(".png") for k in kinds), "no sample was kept in full"
    for a, b in zip(full, stamps):
        assert a.ok and b.ok, (a.reason, b.reason)
        assert a.mode == b.mode
        cos = math.cos(math.radians(a.lat_deg))
        assert abs(a.lat_deg - b.lat_deg) * 3600 <= TOL_ARCSEC
        assert abs(a.lon_deg - b.lon_deg) * 3600 * cos <= TOL_ARCSEC
        assert abs(a.azimuth_deg - b.azimuth_deg) * 3600 <= TOL_ARCSEC
        assert _ids(a) == _ids(b)


def test_stamps_policy_keeps_full_frames_every_nth_and_lost_in_space(nights):
    live = [json.loads(x) for x in (nights["stamps"] / "fixes.jsonl").read_text().splitlines()]
    for s, fix in zip(Session(nights["stamps"]).samples(), live):
        full = all(str(p).endswith(".png") for p in s.frames.values())
        if s.sample % FULL_EVERY == 0 or fix.get("mode") != "tracking":
            assert full, s.sample


def test_stamps_file_read_by_astropy(nights):
    """The stamps file read with astropy.io.fits alone: each stamp is the frame's pixels there."""
    from astropy.io import fits

    stamps = Session(nights["stamps"])
    full = Session(nights["full"])
    sample = next(s for s in stamps.samples() if str(next(iter(s.frames.values()))).endswith(".fits"))
    ref = next(s for s in full.samples() if s.sample == sample.sample)
    with fits.open(nights["stamps"] / next(iter(sample.frames.values()))) as hdul:
        cube, cams, origin = hdul["STAMPS"].data, hdul["CAMERAS"].data, hdul["ORIGIN"].data
        assert cube.dtype == np.uint16 and sorted(cams["NAME"]) == sorted(sample.frames)
        size = cube.shape[-1]
        checked = 0
        for row in cams:
            frame = read_frame(nights["full"] / ref.frames[row["NAME"]])
            for k in range(row["FIRST"], row["FIRST"] + row["COUNT"]):
                x0, y0 = origin["X0"][k], origin["Y0"][k]
                pixels = np.minimum(cube[k].astype(np.int64) * row["QUANTUM"], 65535)
                np.testing.assert_array_equal(pixels, frame[y0:y0 + size, x0:x0 + size])
                checked += 1
    assert checked >= 6


def test_none_policy_keeps_centroids_and_says_it_cannot_resolve(nights):
    folder = nights["none"]
    assert not any((folder / "frames").iterdir())
    live = [json.loads(x) for x in (folder / "fixes.jsonl").read_text().splitlines()]
    assert sum(r["ok"] for r in live) == N and all(r["stars"] for r in live)
    fixes = list(solve_session(folder))
    assert not any(f.ok for f in fixes)
    assert "keeps no frames" in fixes[0].reason


def test_replay_and_calibration_refuse_a_none_session_and_read_stamps(nights):
    from calibration.options import CalibrationError
    from calibration.session_data import read_session
    from field.runner import replay_session
    from hil.errors import SessionError

    with pytest.raises(SessionError, match="keeps no frames"):
        replay_session(nights["none"])
    with pytest.raises(CalibrationError, match="keeps no frames"):
        read_session(nights["none"])
    full, stamps = read_session(nights["full"]), read_session(nights["stamps"])
    assert len(stamps.samples) == len(full.samples) == N
    for a, b in zip(full.samples, stamps.samples):
        for ca, cb in zip(a.centroids, b.centroids):
            assert 0 < len(cb) <= len(ca)  # the stars inside the stamps, found in the full frame too
            d = np.hypot(ca.u[:, None] - cb.u[None, :], ca.v[:, None] - cb.v[None, :]).min(axis=0)
            assert np.all(d < 0.05), d  # px: the same pixels, the same fit to its stopping rule
