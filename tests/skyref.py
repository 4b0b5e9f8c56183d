"""An independent sky for end-to-end tests: Skyfield (not ERFA) gives the apparent places.

Skyfield (Rhodes, with the JPL DE421 ephemeris of the ``skyfield-data`` package) computes the
apparent topocentric altitude and azimuth of Hipparcos-2 stars for an observer whose
latitude/longitude are the *astronomic* ones (so its local vertical is the plumb line), with
UT1-UTC and polar motion from the same IERS finals2000A file the suite reads. From there the
test's own code turns them into pixels through the level frame, tilt and the device's camera
model (docs/conventions.md), and mocks.render forms the image. Nothing here calls hil.apparent or the
solver, so a solve of these frames checks the suite against an outside implementation.

Refraction, when asked for, is added as A tan z + B tan^3 z with A, B from ERFA's refco (the
model the suite removes by default): the check is then of the geometry of refraction along the
vertical and of the weather handling, not of a second refraction formula.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.catalog import HIP_EPOCH_JD, load_catalog
from hil.device import Device, save_device
from hil.frames import body_to_level, enu_to_level
from hil.session import SessionWriter

_TS = None


def timescale():
    """A Skyfield timescale with UT1 and polar motion from astropy-iers-data's finals2000A."""
    global _TS
    if _TS is None:
        import astropy_iers_data
        from skyfield.api import Loader
        from skyfield.data import iers

        folder = Path(astropy_iers_data.__file__).parent / "data"
        load = Loader(str(folder), verbose=False)
        ts = load.timescale(builtin=False)  # reads finals2000A.all from that folder: UT1-UTC
        with open(folder / "finals2000A.all", "rb") as f:
            table = iers.parse_x_y_dut1_from_finals_all(f)
        iers.install_polar_motion_table(ts, table)
        _TS = ts
    return _TS


def ephemeris():
    import skyfield_data
    from skyfield.api import load_file

    return load_file(str(Path(skyfield_data.get_skyfield_data_path()) / "de421.bsp"))


@dataclass
class Scene:
    utc: str
    lat_deg: float          # astronomic
    lon_deg: float          # astronomic
    height_m: float
    azimuth_deg: float      # astronomic azimuth of X_B's horizontal projection
    tilt_deg: tuple[float, float]
    met: dict | None = None  # None: no atmosphere


def star_pixels(scene: Scene, device: Device, mag_limit: float = 7.0):
    """Per camera: (u, v, mag, hip) of the catalogue stars in the field, from Skyfield."""
    from skyfield.api import Star, wgs84

    ts = timescale()
    eph = ephemeris()
    cat = load_catalog().brighter_than(mag_limit)
    y, mo, rest = scene.utc[:4], scene.utc[5:7], scene.utc[8:]
    d, hh, mm, ss = int(rest[:2]), int(rest[3:5]), int(rest[6:8]), float(rest[9:].rstrip("Z") or 0)
    t = ts.utc(int(y), int(mo), d, hh, mm, ss)
    stars = Star(ra_hours=np.degrees(cat.ra) / 15.0, dec_degrees=np.degrees(cat.dec),
                 ra_mas_per_year=cat.pmra, dec_mas_per_year=cat.pmdec,
                 parallax_mas=np.maximum(cat.plx, 1e-6), epoch=ts.tt_jd(HIP_EPOCH_JD))
    observer = eph["earth"] + wgs84.latlon(scene.lat_deg, scene.lon_deg, elevation_m=scene.height_m)
    alt, az, _ = observer.at(t).observe(stars).apparent().altaz()
    alt_r, az_r = alt.radians, az.radians
    if scene.met is not None and scene.met["pressure_hpa"] > 0:
        import erfa

        a, b = erfa.refco(scene.met["pressure_hpa"], scene.met["temperature_c"],
                          scene.met["humidity_pct"] / 100.0, 0.55)
        z = np.pi / 2 - alt_r
        up = alt_r > np.radians(5)
        # ERFA's refco model: true zd - observed zd = A tan z_o + B tan^3 z_o, at the observed zd
        # z_o; solved by fixed-point iteration, whose error shrinks by ~A sec^2 z (< 3e-3 at
        # z < 85 deg) each step, so three steps leave < 1e-8 rad
        zo = z[up].copy()
        for _ in range(3):
            tz = np.tan(zo)
            zo = z[up] - (a * tz + b * tz ** 3)
        alt_r = alt_r.copy()
        alt_r[up] = np.pi / 2 - zo
    enu = np.column_stack([np.cos(alt_r) * np.sin(az_r), np.cos(alt_r) * np.cos(az_r), np.sin(alt_r)])
    level = enu @ enu_to_level(math.radians(scene.azimuth_deg)).T
    body = level @ body_to_level(*np.radians(scene.tilt_deg))
    out = {}
    for cam in device.cameras:
        near = body @ cam.boresight_body > math.cos(cam.half_diagonal_rad * 1.05)
        u, v, front = cam.project_body(body[near])
        inside = front & cam.in_image(u, v, margin=2.0)
        out[cam.name] = (u[inside], v[inside], cat.mag[near][inside], cat.hip[near][inside])
    return out


def render_scene(scene: Scene, device: Device, rng, *, exposure_s=0.15, mag_limit=7.0, bright=False):
    """Frames (uint16) of a scene; ``bright`` gives every star a high SNR (for geometry checks)."""
    from mocks.render import PSFModel, SensorModel, magnitude_to_electrons, render_frame

    frames = {}
    sensor = SensorModel(width=device.cameras[0].width, height=device.cameras[0].height,
                         hot_pixel_fraction=0.0, bit_depth=16, full_well_e=60000.0)
    psf = PSFModel.gaussian(1.0)
    pixels = star_pixels(scene, device, mag_limit)
    for cam in device.cameras:
        u, v, mag, _ = pixels[cam.name]
        e = magnitude_to_electrons(mag, exposure_s)
        if bright:
            e = np.clip(e * 20.0, 2e4, 1.5e5)  # peak <= 0.16 e: below the 60000 e- full well
        frames[cam.name] = render_frame(u, v, e, sensor, psf, exposure_s, rng)
    return frames, pixels


def write_scene_session(folder, device: Device, scenes: list[Scene], seed: int = 0, **render_kw):
    """A session folder (docs/formats.md) of the scenes; the truth goes to truth.json beside it."""
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    truth = []
    with SessionWriter(folder, device=device) as w:
        for i, sc in enumerate(scenes):
            frames, _ = render_scene(sc, device, rng, **render_kw)
            w.append({"sample": i, "utc": sc.utc, "tilt_deg": list(sc.tilt_deg),
                      "met": sc.met or {"temperature_c": 10.0, "pressure_hpa": 0.0, "humidity_pct": 0.0},
                      "turntable_deg": 0.0}, frames=frames)
            truth.append({"lat_deg": sc.lat_deg, "lon_deg": sc.lon_deg, "azimuth_deg": sc.azimuth_deg})
    (folder.parent / f"{folder.name}-truth.json").write_text(json.dumps(truth))
    save_device(device, folder / "device.toml")
    return truth
