"""Geometry of the sky for the twin: where each catalogue star lands in each camera of the TRUE
device at a UTC.

The chain (docs/conventions.md; paper eqs. 2-8, run forwards):

1. catalogue: Hipparcos-2 (:mod:`hil.catalog`) to ``mag_limit``;
2. pre-selection of the stars near each boresight (cheap dot products of the catalogue-epoch
   ICRS unit vectors with the boresight carried back to the ICRS by the Earth rotation and the
   precession-nutation matrix; the margin ``PRESELECT_MARGIN_DEG`` covers aberration, proper
   motion since J1991.25 and light deflection);
3. apparent places V_ITRS (:class:`hil.apparent.ApparentSky`, with the true UT1 and polar
   motion of the world and the diurnal aberration of the geodetic site);
4. V_ENU = R_ITRS^ENU(Phi, Lambda) V_ITRS in the astronomic ENU frame (the plumb line's);
5. refraction (:func:`hil.refraction.apply_refraction`, ERFA refco model) with the TRUE
   weather, plus the budget's refraction model error ``delta`` (arcsec at 45 deg elevation)
   applied as an extra lift ``delta * cot(h)``; none of it when the pressure is 0;
6. V_B = R_ENU^B V_ENU with the true platform attitude (true tilt and azimuth);
7. each true camera's mount and lens model, ``hil.camera.Camera.project_body`` (eqs. 2-3).

:meth:`Sky.fields` returns, per camera, the star pixel positions (u, v), magnitudes (Hp) and
HIP numbers of the stars whose image centre lies on the sensor or within ``edge_px`` of it (so
the PSF wings of stars just off the edge are rendered too), plus their V_ITRS and V_B.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import erfa
import numpy as np

from hil.apparent import ApparentSky
from hil.catalog import StarCatalog, load_catalog
from hil.refraction import Met, apply_refraction
from hil.timescale import parse_utc, utc_iso, utc_to_tt
from hil.units import ARCSEC

#: Extra radius of the pre-selection cone (deg): aberration 20.5" + proper motion of the fastest
#: Hipparcos stars over 40 years (10.4"/yr * 40 = 7') + light deflection, rounded up.
PRESELECT_MARGIN_DEG = 0.2
#: Extra radius (deg) of the cached wide pre-selection cone, and how far a boresight may move
#: in the ICRS before the whole catalogue is searched again.
_WIDE_DEG = 1.0
#: The precession-nutation matrix for the pre-selection is reused for this long (s); it moves by
#: < 0.05"/hour, far inside the margin.
_BPN_REUSE_S = 3600.0


@dataclass(frozen=True)
class StarField:
    """The stars of one camera at one instant.

    u, v: pixel position (column, row; docs/conventions.md). mag: Hp magnitude. hip: HIP number.
    inside: True where (u, v) lies on the sensor. v_itrs: apparent ITRS unit vectors (N,3).
    v_body: observed (refracted) unit vectors in the body frame (N,3).
    """

    camera: str
    u: np.ndarray
    v: np.ndarray
    mag: np.ndarray
    hip: np.ndarray
    inside: np.ndarray
    v_itrs: np.ndarray
    v_body: np.ndarray

    def __len__(self) -> int:
        return int(self.u.size)


def lift(v: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Rotate unit vectors (N,3) in a frame with z up along their vertical circle by ``delta``
    radians (positive raises them); vectors at the zenith stay."""
    horiz = np.hypot(v[:, 0], v[:, 1])
    safe = np.where(horiz > 0, horiz, 1.0)
    up = np.column_stack([-v[:, 2] * v[:, 0] / safe, -v[:, 2] * v[:, 1] / safe, horiz])
    d = np.where(horiz > 0, delta, 0.0)[:, None]
    out = v * np.cos(d) + up * np.sin(d)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class Sky:
    """Star fields of the twin's world (a :class:`mocks.world.World`) in ``cameras`` (the
    hil.camera.Camera objects of the TRUE device).

    mag_limit: faintest Hp rendered. catalog: a :class:`hil.catalog.StarCatalog` (default the
    whole Hipparcos-2). refraction_error_arcsec: the budget's refraction model error (at 45 deg
    elevation) of this session. edge_px: stars this far outside the sensor are kept.
    """

    def __init__(self, world, cameras, mag_limit: float = 8.0, catalog: StarCatalog | None = None,
                 refraction_error_arcsec: float = 0.0, edge_px: float = 6.0):
        if not (math.isfinite(mag_limit) and -2.0 <= mag_limit <= 14.0):
            raise ValueError(f"mag_limit must be in [-2, 14] (Hp), got {mag_limit!r}")
        self.world = world
        self.cameras = tuple(cameras)
        if not self.cameras:
            raise ValueError("the sky needs at least one camera")
        self.mag_limit = float(mag_limit)
        self.catalog = (catalog if catalog is not None else load_catalog()).brighter_than(self.mag_limit)
        c = self.catalog
        self.apparent = ApparentSky(c.ra, c.dec, c.pmra, c.pmdec, c.plx, world.eop)
        self._icrs = c.unit_vectors()
        self.refraction_error_arcsec = float(refraction_error_arcsec)
        self.edge_px = float(edge_px)
        self._bpn_tt: float | None = None
        self._bpn: np.ndarray | None = None
        self._last: tuple | None = None
        self._wide: tuple | None = None

    # --- steps ---------------------------------------------------------------------------
    def _precession_nutation(self, jd: tuple[float, float]) -> np.ndarray:
        """GCRS -> CIRS matrix (erfa.c2i06a), reused for an hour (pre-selection only)."""
        tt1, tt2 = utc_to_tt(*jd)
        tt = tt1 + tt2
        if self._bpn is None or abs(tt - self._bpn_tt) * 86400.0 > _BPN_REUSE_S:
            self._bpn = np.asarray(erfa.c2i06a(tt1, tt2))
            self._bpn_tt = tt
        return self._bpn

    def preselect(self, jd: tuple[float, float], itrs_dirs: np.ndarray, radii_rad: np.ndarray) -> np.ndarray:
        """Catalogue rows within ``radii + margin`` of any ITRS direction (M,3) (sorted).

        A wider cone (``_WIDE_DEG`` more) is searched over the whole catalogue and kept; later
        calls whose directions moved less than ``_WIDE_DEG`` in the ICRS search only its rows
        (the sky turns 15"/s, so a fixed head reuses it for minutes)."""
        c2t = self.apparent.cirs_to_itrs(jd) @ self._precession_nutation(jd)  # ~ GCRS -> ITRS
        icrs_dirs = itrs_dirs @ c2t  # rows: c2t^T @ d
        radii = np.asarray(radii_rad, dtype=float) + math.radians(PRESELECT_MARGIN_DEG)
        wide = self._wide
        if (wide is None or wide[0].shape != icrs_dirs.shape or
                np.any(np.sum(wide[0] * icrs_dirs, axis=1) < math.cos(math.radians(_WIDE_DEG)))
                or np.any(radii > wide[1])):
            cos_wide = np.cos(radii + math.radians(_WIDE_DEG))
            rows = np.nonzero(((self._icrs @ icrs_dirs.T) > cos_wide[None, :]).any(axis=1))[0]
            wide = self._wide = (icrs_dirs.copy(), radii.copy(), rows)
        rows = wide[2]
        near = (self._icrs[rows] @ icrs_dirs.T) > np.cos(radii)[None, :]
        return rows[near.any(axis=1)]

    def observed_enu(self, v_itrs: np.ndarray, weather: dict) -> np.ndarray:
        """Apparent ITRS (N,3) -> observed astronomic ENU: rotation, refraction with the true
        weather (ERFA refco), and the refraction model error lift delta cot(h)."""
        v_enu = v_itrs @ self.world.itrs_to_enu.T
        met = Met(weather["temperature_c"], weather["pressure_hpa"], weather["humidity_pct"])
        if met.pressure_hpa == 0.0:
            return v_enu
        obs = apply_refraction(v_enu, met)
        if self.refraction_error_arcsec != 0.0:
            h = np.arctan2(obs[:, 2], np.hypot(obs[:, 0], obs[:, 1]))
            obs = lift(obs, self.refraction_error_arcsec * ARCSEC / np.tan(np.maximum(h, math.radians(3.0))))
        return obs

    # --- public ---------------------------------------------------------------------------
    def fields(self, state, cameras=None) -> dict[str, StarField]:
        """Per camera name, the stars each camera (default: the sky's true cameras) sees in the
        world ``state`` (a :class:`mocks.world.TrueState`). The last result is cached, so the
        three cameras of one exposure share one apparent-place computation."""
        cameras = self.cameras if cameras is None else tuple(cameras)
        key = (state.utc, state.enu_to_body.tobytes(), tuple(state.weather.values()), cameras)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        out = self._compute(state, cameras)
        self._last = (key, out)
        return out

    def _compute(self, state, cameras) -> dict[str, StarField]:
        jd = parse_utc(utc_iso(state.utc))
        r_itrs_b = state.itrs_to_body
        bores = np.array([c.boresight_body for c in cameras]) @ r_itrs_b  # ITRS boresights
        radii = np.array([c.half_diagonal_rad for c in cameras]) * 1.05
        idx = self.preselect(jd, bores, radii)
        if idx.size:
            v_itrs = self.apparent.itrs_unit(jd, site=self.world.site.geodetic_rad(), index=idx)
            v_body = self.observed_enu(v_itrs, state.weather) @ state.enu_to_body.T
        else:
            v_itrs = v_body = np.zeros((0, 3))
        out = {}
        for cam in cameras:
            u, v, front = cam.project_body(v_body) if idx.size else (np.zeros(0), np.zeros(0), np.zeros(0, bool))
            # only rays within the camera's field (a far-off ray can project back onto the sensor
            # through the distortion polynomial)
            near = (v_body @ cam.boresight_body) > math.cos(cam.half_diagonal_rad * 1.05 + 1e-3) if idx.size \
                else np.zeros(0, bool)
            keep = front & near & cam.in_image(u, v, margin=-self.edge_px)
            rows = idx[keep]
            out[cam.name] = StarField(
                camera=cam.name, u=u[keep], v=v[keep], mag=self.catalog.mag[rows], hip=self.catalog.hip[rows],
                inside=cam.in_image(u[keep], v[keep]), v_itrs=v_itrs[keep], v_body=v_body[keep])
        return out
