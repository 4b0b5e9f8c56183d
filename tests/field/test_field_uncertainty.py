"""The combined estimate's stated 1-sigma is honest on fixes drawn from its own error model.

Fixes of a four-position plan are made from a known plumb line and azimuth with an inclinometer
bias (body-fixed, it turns with the table), a per-fix noise and an error of each position's own
(what the positions' disagreement beyond their fixes' scatter measures). Over many draws the
error divided by the stated sigma must have a standard deviation of 1: the sample standard
deviation of N unit normals has a standard deviation of 1 / sqrt(2 (N - 1)), and the band is
four of those (false alarm 6e-5; measured: 0.90, 0.98 without and 1.01, 1.13 with the
per-position error, latitude and longitude, 300 draws).
"""

import math

import numpy as np
import pytest

from field.plans import combine, lat_lon_deg, level_axes
from field.uncertainty import Systematics
from hil.units import ARCSEC

LAT, LON, AZ0 = 43.8, 125.4, 30.0


def _session(rng, per_fix=1.0, per_position=0.3, bias=(4.0, -3.0), n=10):
    angles = np.repeat([0.0, 90.0, 180.0, 270.0], n)
    az = AZ0 + angles
    x, y, up = level_axes(np.full(angles.size, LAT), np.full(angles.size, LON), az)
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east, axis=1, keepdims=True)
    north = np.cross(up, east)
    offs = rng.normal(0.0, per_position, (4, 2)).repeat(n, axis=0) + rng.normal(0.0, per_fix, (angles.size, 2))
    u = up + ARCSEC * (bias[0] * x + bias[1] * y + offs[:, :1] * east + offs[:, 1:] * north)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    lat, lon = lat_lon_deg(u)
    az_fix = az + rng.normal(0.0, 1.0, angles.size) / 3600.0
    return combine(lat, lon, az_fix, angles)


@pytest.mark.parametrize("per_position", [0.0, 0.3])
def test_combined_sigma_is_honest_on_its_error_model(per_position):
    rng = np.random.default_rng(16)
    syst = Systematics(np.zeros((3, 3)), "none", 4.2, 0.5, (0.7, 0.7))
    ratios = []
    for _ in range(300):
        c = _session(rng, per_position=per_position)
        c.attach_sigma(syst)
        ratios.append([(c.lat_deg - LAT) * 3600.0 / c.sigma["lat_arcsec"],
                       (c.lon_deg - LON) * 3600.0 / c.sigma["lon_arcsec"]])
    std = np.std(np.array(ratios), axis=0, ddof=1)
    band = 4.0 / math.sqrt(2.0 * (len(ratios) - 1))
    assert np.all(np.abs(std - 1.0) < band), std


@pytest.mark.parametrize("lat", [-60.0, 0.0, 43.8, 80.0])
def test_measured_deflection_inverts_eqs_11_12(lat):
    """xi = Phi - phi, eta = (Lambda - lambda) cos phi recovers the deflection that
    geodetic_to_astronomic applied (to 1e-6", far above the float rounding of degrees), signs north/east."""
    from hil.dov import geodetic_to_astronomic, measured_deflection_arcsec

    for xi, eta in ((3.2, -7.5), (-12.0, 0.4)):
        big_phi, big_lam, _ = geodetic_to_astronomic(lat, 179.9999, 10.0, xi, eta)
        got = measured_deflection_arcsec(big_phi, big_lam, lat, 179.9999)
        assert got == pytest.approx((xi, eta), abs=1e-6)
