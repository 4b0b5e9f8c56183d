"""The catalogue as the cameras see it from the site (docs/calibration-method.md, step 1).

:class:`SkyModel` holds the catalogue to the fit's depth, its apparent places at the site
(:class:`hil.apparent.ApparentSky`, with the diurnal aberration), turned into the site's
astronomic ENU frame (paper eq. 7) and refracted with each sample's weather; the blend flags; the
prefix of the catalogue that the pair index holds. :func:`star_obs` makes the fit's
:class:`~calibration.model.StarObs` from identified centroids.
"""

from __future__ import annotations

import numpy as np

from calibration.model import StarObs
from calibration.options import CalibrationError, FitOptions
from calibration.session_data import FrameSet, SessionData
from hil import frames as fr
from hil.apparent import ApparentSky
from hil.catalog import load_catalog
from hil.iers import EarthOrientation
from hil.refraction import Met
from hil.solve import SolverOptions, blended_stars
from hil.starfield import observed_level


class SkyModel:
    """Apparent places (:class:`hil.apparent.ApparentSky`, with the site's diurnal aberration)
    of the catalogue to ``mag_limit``, turned into the site's astronomic ENU frame (eq. 7) and
    refracted with each sample's weather (the observed directions the cameras see)."""

    def __init__(self, data: SessionData, options: FitOptions, eop: EarthOrientation | None = None):
        full = load_catalog()
        # the identification's catalogue depth and blend limits are the solver's (hil.solve)
        core = SolverOptions()
        self.index_mag = core.index_mag_limit
        self.catalog = full.brighter_than(max(options.mag_limit, self.index_mag))
        self.index_catalog = full.brighter_than(self.index_mag)
        n = len(self.index_catalog)
        if not np.array_equal(self.catalog.hip[:n], self.index_catalog.hip):
            raise CalibrationError("internal: the index catalogue is not a prefix of the deep catalogue")
        self.n_index = n
        self.eop = eop if eop is not None else EarthOrientation.from_finals()
        c = self.catalog
        self.apparent = ApparentSky(c.ra, c.dec, c.pmra, c.pmdec, c.plx, self.eop)
        self.blended = blended_stars(c, full, core.blend_radius_arcsec, core.blend_delta_mag)
        self.r_itrs_enu = fr.itrs_to_enu(data.lat, data.lon)
        self.site_rad = data.site_rad
        self.model = options.refraction_model
        self.row_of_hip = {int(h): i for i, h in enumerate(c.hip)}

    def geocentric_enu(self, jd) -> np.ndarray:
        """(N,3) geocentric apparent directions of the whole catalogue in ENU (no refraction)."""
        return self.apparent.itrs_unit(jd) @ self.r_itrs_enu.T

    def geocentric_itrs(self, jd) -> np.ndarray:
        """(N,3) geocentric apparent directions of the whole catalogue in ITRS (no refraction)."""
        return self.apparent.itrs_unit(jd)

    def observed_enu(self, jd, rows: np.ndarray, met: Met) -> np.ndarray:
        """(n,3) observed ENU directions of catalogue rows: apparent place at the site, then
        refraction with the sample's weather (docs/conventions.md, "Refraction")."""
        rows = np.asarray(rows, dtype=int)
        if rows.size == 0:
            return np.zeros((0, 3))
        return observed_level(self.apparent.itrs_unit(jd, site=self.site_rad, index=rows), self.r_itrs_enu, met,
                              self.model)


def star_obs(sky: SkyModel, s: FrameSet, cam: int, obs_idx: np.ndarray, rows: np.ndarray) -> StarObs:
    """The fit's stars of camera ``cam`` in sample ``s``: centroids ``obs_idx`` (their sigma the
    RMS of the two axes') with the observed ENU directions of catalogue rows ``rows``."""
    c = s.centroids[cam]
    sig = np.sqrt(0.5 * (c.sigma_u[obs_idx] ** 2 + c.sigma_v[obs_idx] ** 2))
    return StarObs(camera=np.full(obs_idx.size, cam), sample=np.full(obs_idx.size, s.index),
                   u=c.u[obs_idx].astype(float), v=c.v[obs_idx].astype(float), sigma_px=sig,
                   enu=sky.observed_enu(s.jd, rows, s.met), hip=sky.catalog.hip[rows].astype(int),
                   mag=sky.catalog.mag[rows].astype(float))
