"""Deflection of the vertical (eqs. 11-12) and the error measures (eqs. 13-15)."""

import numpy as np
import pytest

from hil.dov import (GridDeflection, astronomic_to_geodetic, astronomic_to_geodetic_rad, geodetic_to_astronomic,
                     load_deflection)
from hil.errors import InputError
from hil.metrics import azimuth_error_arcsec, ecef, mean_and_ms, position_error_m


def test_eq11_12_and_inverse():
    phi, lam, az = astronomic_to_geodetic(43.0 + 5 / 3600, 125.0, 64.0, 5.0, 3.0)
    assert phi == pytest.approx(43.0, abs=1e-12)
    assert lam == pytest.approx(125.0 - 3.0 / 3600 / np.cos(np.radians(43.0)), abs=1e-12)
    assert az == pytest.approx(64.0 - 3.0 / 3600 * np.tan(np.radians(43.0)), abs=1e-12)
    back = geodetic_to_astronomic(phi, lam, az, 5.0, 3.0)
    # the inverse uses the geodetic latitude in sec/tan, as eq. 11 does: exact round trip
    assert np.allclose(back, (43.0 + 5 / 3600, 125.0, 64.0), atol=1e-12)


def test_eq11_12_broadcast_and_radian_form():
    """Arrays give, element by element, exactly the scalar results; the Monte Carlo's radian
    form agrees with the degree form to rounding (1e-12 deg; ulps of 360 deg are 6e-14); wrap=False leaves Lambda and A
    unwrapped, otherwise bit for bit the same."""
    rng = np.random.default_rng(5)
    lat, lon, az = rng.uniform(-70, 70, 20), rng.uniform(-180, 180, 20), rng.uniform(0, 360, 20)
    xi, eta = rng.uniform(-30, 30, 20), rng.uniform(-30, 30, 20)
    arr = astronomic_to_geodetic(lat, lon, az, xi, eta)
    one = [astronomic_to_geodetic(*(float(x[i]) for x in (lat, lon, az, xi, eta))) for i in range(20)]
    assert np.array_equal(np.array(arr).T, np.array(one))
    inv = geodetic_to_astronomic(lat, lon, az, xi, eta)
    one = [geodetic_to_astronomic(*(float(x[i]) for x in (lat, lon, az, xi, eta))) for i in range(20)]
    assert np.array_equal(np.array(inv).T, np.array(one))
    rad = astronomic_to_geodetic_rad(np.radians(lat), np.radians(lon), np.radians(az), xi, eta)
    d_lon = (np.degrees(rad[1]) - arr[1] + 180.0) % 360.0 - 180.0
    d_az = (np.degrees(rad[2]) - arr[2] + 180.0) % 360.0 - 180.0
    assert np.allclose(np.degrees(rad[0]), arr[0], atol=1e-12) and np.allclose(d_lon, 0.0, atol=1e-12)
    assert np.allclose(d_az, 0.0, atol=1e-12)
    lat1, lon1, az1 = geodetic_to_astronomic(43.8, 179.9999, 359.9999, 5.0, 30.0, wrap=False)
    assert lon1 > 180.0 and az1 > 360.0
    assert geodetic_to_astronomic(43.8, 179.9999, 359.9999, 5.0, 30.0) == (
        lat1, (lon1 + 180.0) % 360.0 - 180.0, az1 % 360.0)


def test_grid_file_bilinear(tmp_path):
    p = tmp_path / "dov.txt"
    rows = ["# lat lon xi eta"]
    for lat in (40.0, 41.0, 42.0):
        for lon in (120.0, 121.0):
            rows.append(f"{lat} {lon} {lat - 40 + 0.5 * (lon - 120)} {-(lat - 40)}")
    p.write_text("\n".join(rows) + "\n")
    g = load_deflection(p)
    xi, eta = g.at(40.5, 120.5)
    # a bilinear field is reproduced exactly by bilinear interpolation
    assert xi == pytest.approx(0.5 + 0.25, abs=1e-12) and eta == pytest.approx(-0.5, abs=1e-12)
    with pytest.raises(InputError, match="outside the grid"):
        g.at(45.0, 120.5)


def test_grid_file_errors_name_line(tmp_path):
    p = tmp_path / "dov.txt"
    p.write_text("40 120 1 2\n40 121 x 2\n")
    with pytest.raises(InputError, match=r"dov\.txt:2"):
        GridDeflection.from_file(p)


def test_position_error_metres():
    # one arcsecond of latitude at 45 deg on WGS-84: M * 1" where M is the meridian radius
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    m = a * (1 - e2) / (1 - e2 * np.sin(np.radians(45)) ** 2) ** 1.5
    d = position_error_m(45.0, 10.0, 45.0 + 1 / 3600, 10.0, 200.0)
    assert d == pytest.approx((m + 200.0) * np.radians(1 / 3600), rel=1e-6)
    assert np.linalg.norm(ecef(0.0, 0.0, 0.0)) == pytest.approx(a, abs=1e-6)


def test_azimuth_error_wraps_and_ms():
    assert azimuth_error_arcsec(359.9999, 0.0001) == pytest.approx(0.72, abs=1e-6)
    m, ms = mean_and_ms([1.0, 2.0, 3.0, np.nan])
    assert m == 2.0 and ms == pytest.approx(2 / 3)
