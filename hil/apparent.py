"""Apparent directions of catalogue stars in the Earth-fixed ITRS [V_ITRS], vectorised.

This module turns the Hipparcos-2 catalogue (ICRS, epoch J1991.25) into the unit vectors
V_ITRS the solver pairs with the camera rays (paper section 1.3.1, step 4, eq. 5-6). It follows
the CIO-based chain of the IERS Conventions (2010), chapter 5, as ERFA implements it in
``eraApco13`` / ``eraAtco13`` (SOFA cookbook "SOFA Tools for Earth Attitude", and the SOFA
"Astrometry Tools" guide, the chain ICRS -> GCRS -> CIRS -> TIRS -> ITRS):

1. **Space motion and parallax** (``erfa.pmpx``'s formulae, its star-only part computed once
   per catalogue): the catalogue direction is carried from
   the catalogue epoch (J1991.25 = JD 2448349.0625 TT) to the date along the star's straight
   3-D path, with the Roemer (light-time across the Earth orbit) correction, and seen from the
   geocentre (annual parallax, Earth barycentric position from ``erfa.epv00``).
   mu_alpha* (= mu_alpha cos dec) is divided by cos dec because ERFA wants dRA/dt. Radial
   velocity is taken as zero (Hipparcos gives none); parallaxes <= 0 are taken as 0.
2. **Light deflection by the Sun** (``erfa.ldsun``: the post-Newtonian deflection of
   Klioner 2003, AJ 125, 1580, as in the Explanatory Supplement to the Astronomical
   Almanac, 3rd ed., 2013, chapter 7; 1.75" at the limb, 4 mas at 90 deg from the Sun).
3. **Annual aberration** (``erfa.ab``, relativistic, with the Earth's barycentric velocity;
   up to 20.5").
   Steps 1-3 give the GCRS (proper) direction.
4. **Bias-precession-nutation**, IAU 2006/2000A (``erfa.pnm06a`` -> CIP X, Y, and the CIO
   locator s from ``erfa.s06``, matrix Q(t)^T = ``erfa.c2ixys``; IERS Conventions 2010
   eq. 5.10): GCRS -> CIRS. Steps 1-4 are done by ``erfa.apci13`` (the star-independent
   context) and are the expensive, slowly varying part: ``ApparentSky.cirs_unit``.
5. **Earth rotation angle** ERA(UT1) (``erfa.era00``, IERS Conventions 2010 eq. 5.15):
   CIRS -> TIRS is R3(ERA). This CIO-based form replaces the paper's R_z(-GAST) applied to
   true-equinox coordinates (eq. 5); both give the same TIRS vector.
6. **Polar motion** W = R3(-s') R2(x_p) R1(y_p) with the TIO locator s' (``erfa.sp00``,
   ``erfa.pom00``; IERS Conventions 2010 eq. 5.3): TIRS -> ITRS; the paper's eq. 6 is its
   small-angle form. Steps 5-6 are ``ApparentSky.cirs_to_itrs`` (cheap, per sample).
7. **Diurnal aberration** (optional, ``site=(lat, lon, h)``): the observer's velocity due to
   the Earth's rotation, omega x r_site (omega = 1.00273781191135448 rev/UT1 day about the
   CIP, as ``erfa.pvtob``; up to 0.32" at the equator), applied to the ITRS vector with the
   same relativistic formula as ``erfa.ab``. ERFA applies the Earth's and the site's
   velocities in one step; the two-step form differs by |v_E||v_site|/c^2 < 3e-5".
   The Sun's light deflection is recomputed for the site for stars within 20 deg of the Sun
   (the solar parallax changes it by ~1.1 mas (1 deg / elongation)^2). The topocentric
   parallax of the stars themselves (< 4e-5" even for alpha Centauri) is neglected.

Frames and matrices follow docs/conventions.md (``v_Y = R_X^Y @ v_X``). Accuracy: the chain is
ERFA's own, so the result agrees with ``erfa.atco13`` (refraction off) to 2e-5" (bound 7e-5":
the two-step aberration and the neglected stellar topocentric parallax); tests/core/test_apparent.py
checks it for random Hipparcos stars, sites and dates 2000-2030 (requirement 0.01").

Reuse of the CIRS directions: between two calls the CIRS vectors change by at most the sum of
the rates of annual aberration (v_E/c * 2 pi/yr = 4.1e-6 "/s), precession-nutation of the CIP
(max 1.7e-6 "/s over 2000-2030, 13.7-day nutation included), proper motion (Barnard's star
3.3e-7 "/s), parallax (alpha Cen 1.5e-7 "/s) and light deflection for stars more than 2 deg
from the Sun (< 1.4e-6 "/s): <= 7.7e-6 "/s. ``REUSE_TOLERANCE_S = 60`` s therefore bounds the
reuse error by 0.00046" (< 0.001"); tests/core/test_apparent.py measures 0.00032" over the whole
catalogue. (Within 0.6 deg of the Sun's centre the deflection changes faster than that.)
"""

from __future__ import annotations

import warnings
from typing import Optional, Sequence, Tuple

import erfa
import numpy as np

from hil.iers import EOP, EarthOrientation
from hil.timescale import as_utc_jd, utc_to_tt, utc_to_ut1
from hil.units import MAS

__all__ = [
    "HIPPARCOS_EPOCH_JD_TT",
    "REUSE_TOLERANCE_S",
    "EARTH_ROTATION_RAD_S",
    "CatalogueError",
    "SiteError",
    "ApparentSky",
    "site_itrs_m",
    "LD_TOPO_LIMIT_DEG",
]

#: Hipparcos / Hipparcos-2 catalogue epoch J1991.25 as a TT Julian Date.
HIPPARCOS_EPOCH_JD_TT = 2448349.0625
#: Time (s) during which cached CIRS directions are reused (error < 0.00045", see above).
REUSE_TOLERANCE_S = 60.0
#: Earth's rotation rate about the CIP (rad per SI second), as erfa.pvtob.
EARTH_ROTATION_RAD_S = 1.00273781191135448 * 2.0 * np.pi / 86400.0

_JULIAN_YEAR_D = 365.25
_AULTY = erfa.AULT / erfa.DAYSEC / erfa.DJY  # light time for 1 au, Julian years (as eraPmpx)
_C_M_S = 299792458.0
_AU_M = 149597870700.0
#: Stars closer than this to the Sun get the site's (not the geocentre's) light deflection.
LD_TOPO_LIMIT_DEG = 20.0
_WGS84 = 1


class CatalogueError(ValueError):
    """The catalogue arrays are inconsistent or hold non-finite values."""


class SiteError(ValueError):
    """The observing site is malformed (latitude out of range, non-finite value)."""


def site_itrs_m(site: Sequence[float]) -> np.ndarray:
    """ITRS position (m) of a geodetic WGS-84 site ``(lat_rad, lon_rad, height_m)``."""
    lat, lon, h = _check_site(site)
    return np.asarray(erfa.gd2gc(_WGS84, lon, lat, h), dtype=float)


def _check_site(site) -> Tuple[float, float, float]:
    """Validate ``(lat_rad, lon_rad, height_m)``; returns it as three floats."""
    try:
        lat, lon, h = (float(v) for v in site)
    except (TypeError, ValueError):
        raise SiteError(f"site must be (lat_rad, lon_rad, height_m), got {site!r}") from None
    if not np.isfinite([lat, lon, h]).all():
        raise SiteError(f"site values must be finite, got {site!r}")
    if abs(lat) > np.pi / 2:
        raise SiteError(f"site latitude {lat!r} rad is outside [-pi/2, pi/2]")
    if not -12000.0 <= h <= 1.0e5:
        raise SiteError(f"site height_m {h!r} is outside [-12000, 100000] m")
    return lat, lon, h


def _as_column(name: str, values, n: Optional[int]) -> np.ndarray:
    """1-D float array of the catalogue column ``name``, finite, of length n."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise CatalogueError(f"{name} must be a 1-D array, got shape {arr.shape}")
    if n is not None and arr.size != n:
        raise CatalogueError(f"{name} has {arr.size} entries, ra_rad has {n}")
    if not np.all(np.isfinite(arr)):
        bad = np.count_nonzero(~np.isfinite(arr))
        raise CatalogueError(f"{name} holds {bad} non-finite values")
    return arr


def _aberrate(p: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Relativistic aberration of unit vectors p (N,3) for observer velocity v (3,), in units
    of c (the formula of erfa.ab without its tiny gravitational term); returns unit vectors."""
    bm1 = np.sqrt(1.0 - v @ v)
    pdv = p @ v
    out = p * bm1 + (1.0 + pdv / (1.0 + bm1))[:, None] * v
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _topocentric_deflection(v_itrs: np.ndarray, cirs: np.ndarray, ctx, r_gcrs_to_itrs: np.ndarray,
                            r_site_m: np.ndarray) -> np.ndarray:
    """Move the Sun's light deflection from the geocentre to the site, for stars within
    ``LD_TOPO_LIMIT_DEG`` of the Sun (further out the change is < 3e-6").

    Seen from the site the Sun is displaced by up to the solar parallax (8.8"), which changes
    the deflection by ~1.1 mas (1 deg / elongation)^2. The astrometric direction is recovered
    from the apparent one to first order (aberration undone with the Earth's velocity, then
    the geocentric deflection), the difference of erfa.ldsun from the site and from the
    geocentre is taken there and added to the ITRS vectors. Neglected: the second-order terms
    (20.5")^2 and (1.75")^2 of that recovery, i.e. < 1e-5 of a milliarcsecond correction.
    """
    bpn = np.asarray(ctx["bpn"])
    p_gcrs = cirs @ bpn  # rows: bpn^T @ cirs (apparent GCRS direction)
    eh, em = np.asarray(ctx["eh"]), float(ctx["em"])
    near = p_gcrs @ (-eh) > np.cos(np.radians(LD_TOPO_LIMIT_DEG))
    if not np.any(near):
        return v_itrs
    v_earth = np.asarray(ctx["v"])
    p_app = p_gcrs[near]
    p_nat = p_app - v_earth + (p_app @ v_earth)[:, None] * p_app  # undo aberration (1st order)
    p_nat /= np.linalg.norm(p_nat, axis=1, keepdims=True)
    p_co = 2.0 * p_nat - erfa.ldsun(p_nat, eh, em)  # undo deflection (1st order)
    p_co /= np.linalg.norm(p_co, axis=1, keepdims=True)
    ph = eh * em + (r_gcrs_to_itrs.T @ r_site_m) / _AU_M
    em_site = float(np.linalg.norm(ph))
    delta = erfa.ldsun(p_co, ph / em_site, em_site) - erfa.ldsun(p_co, eh, em)
    out = v_itrs.copy()
    w = out[near] + delta @ r_gcrs_to_itrs.T
    out[near] = w / np.linalg.norm(w, axis=1, keepdims=True)
    return out


class ApparentSky:
    """Apparent places of a whole catalogue, shaped for speed.

    ra_rad, dec_rad: ICRS at ``epoch_jd_tt`` (default J1991.25), radians.
    pmra_masyr: mu_alpha* = mu_alpha cos(dec), mas/yr; pmdec_masyr: mu_delta, mas/yr.
    plx_mas: parallax, mas (values <= 0 are used as 0).
    eop: hil.iers.EarthOrientation (default: the astropy-iers-data finals2000A table).
    reuse_s: cached CIRS directions are reused while the time moves less than this (s).
    """

    def __init__(self, ra_rad, dec_rad, pmra_masyr, pmdec_masyr, plx_mas,
                 eop: Optional[EarthOrientation] = None,
                 epoch_jd_tt: float = HIPPARCOS_EPOCH_JD_TT,
                 reuse_s: float = REUSE_TOLERANCE_S):
        self.ra = _as_column("ra_rad", ra_rad, None)
        n = self.ra.size
        self.dec = _as_column("dec_rad", dec_rad, n)
        if np.any(np.abs(self.dec) > np.pi / 2):
            raise CatalogueError("dec_rad holds values outside [-pi/2, pi/2]")
        pmra = _as_column("pmra_masyr", pmra_masyr, n)
        pmdec = _as_column("pmdec_masyr", pmdec_masyr, n)
        plx = _as_column("plx_mas", plx_mas, n)
        cosd = np.cos(self.dec)
        if np.any(cosd < 1e-12):
            raise CatalogueError("a star lies exactly at a celestial pole: dRA/dt undefined")
        self._pr = pmra * MAS / cosd  # dRA/dt, rad/yr (ERFA convention)
        self._pd = pmdec * MAS  # rad/yr
        self._px = np.maximum(plx, 0.0) * 1e-3  # arcsec
        # the star-only part of erfa.pmpx, once: unit vectors p0 and space motion pm (rad/yr)
        sr, cr, sd, cd = np.sin(self.ra), np.cos(self.ra), np.sin(self.dec), np.cos(self.dec)
        x, y = cr * cd, sr * cd
        pdz = self._pd * sd
        self._p0 = np.column_stack([x, y, sd])
        self._pm = np.column_stack([-self._pr * y - pdz * cr, self._pr * x - pdz * sr, self._pd * cd])
        self._pxr = self._px * erfa.DAS2R
        self.eop = EarthOrientation() if eop is None else eop
        self.epoch_jd_tt = float(epoch_jd_tt)
        if not (np.isfinite(reuse_s) and reuse_s >= 0.0):
            raise ValueError(f"reuse_s must be a finite number >= 0, got {reuse_s!r}")
        self.reuse_s = float(reuse_s)
        self._cache_tt: Optional[float] = None
        self._cache_cirs: Optional[np.ndarray] = None
        self._cache_ctx = None
        self._cache_utc = None  # the UTC (two-part JD) the cache was computed at
        self._c2t_utc: Optional[Tuple[float, float]] = None  # the last UTC's Earth rotation
        self._c2t = None
        self._c2t_warnings: list = []
        self._columns = None  # (CIRS cache, index, its columns) of :meth:`cirs_columns`

    def __len__(self) -> int:
        return self.ra.size

    # -- star-independent context --------------------------------------------------------
    def _context(self, tt1: float, tt2: float):
        """ERFA ASTROM context for the geocentre at TT (erfa.apci13), with the proper-motion
        interval measured from the catalogue epoch instead of J2000."""
        astrom, _eo = erfa.apci13(tt1, tt2)
        astrom = astrom.copy()
        astrom["pmt"] = ((tt1 - self.epoch_jd_tt) + tt2) / _JULIAN_YEAR_D
        return astrom

    def _cirs(self, tt1: float, tt2: float, index=None):
        """Geocentric apparent CIRS unit vectors (steps 1-4) for the stars ``index``, and the
        ERFA context they were computed with."""
        sel = slice(None) if index is None else index
        a = self._context(tt1, tt2)
        pnat = erfa.ldsun(self._pmpx(sel, float(a["pmt"]), np.asarray(a["eb"], float)), a["eh"], a["em"])
        ppr = erfa.ab(pnat, a["v"], a["em"], a["bm1"])
        pi = ppr @ np.ascontiguousarray(np.asarray(a["bpn"]).T)  # a C-order operand: the BLAS path, 3x faster
        return pi / np.sqrt(np.einsum("ij,ij->i", pi, pi))[:, None], a

    def _pmpx(self, sel, pmt: float, pob: np.ndarray) -> np.ndarray:
        """``erfa.pmpx(ra, dec, pr, pd, px, 0, pmt, pob)`` for the stars ``sel`` (radial velocity
        0), with the star-only part computed once in the constructor: the direction carried
        along the space motion for ``pmt`` years plus the Roemer delay, seen from ``pob`` (au)."""
        p0 = self._p0[sel]
        dt = pmt + (p0[:, 0] * pob[0] + p0[:, 1] * pob[1] + p0[:, 2] * pob[2]) * _AULTY
        p = p0 + dt[:, None] * self._pm[sel] - self._pxr[sel][:, None] * pob
        return p / np.sqrt(np.einsum("ij,ij->i", p, p))[:, None]

    def _cache_valid(self, tt: float) -> bool:
        return self._cache_tt is not None and abs(tt - self._cache_tt) * 86400.0 <= self.reuse_s

    # -- public API ----------------------------------------------------------------------
    def cirs_unit(self, jd_utc) -> np.ndarray:
        """(N,3) geocentric apparent CIRS unit vectors of the whole catalogue at UTC
        ``jd_utc`` (ISO string, (jd1, jd2) or float JD). Cached: a call within ``reuse_s``
        of the cached instant returns the cached array (read-only)."""
        tt1, tt2 = utc_to_tt(*as_utc_jd(jd_utc))
        tt = tt1 + tt2
        if not self._cache_valid(tt):
            cirs, ctx = self._cirs(tt1, tt2)
            cirs.setflags(write=False)
            self._cache_tt, self._cache_cirs, self._cache_ctx = tt, cirs, ctx
            self._cache_utc = tuple(float(x) for x in as_utc_jd(jd_utc))
        return self._cache_cirs

    def cirs_columns(self, jd_utc, index: np.ndarray) -> np.ndarray:
        """``cirs_unit(jd_utc)[index].T`` as a C-ordered (3, M) array (read-only; products with it
        are contiguous rows of M), kept while the CIRS cache and ``index`` (the same array object,
        e.g. a solver's fixed selection of stars) stay the same."""
        cirs = self.cirs_unit(jd_utc)
        kept = self._columns
        if kept is None or kept[0] is not cirs or kept[1] is not index:
            cols = np.ascontiguousarray(cirs[index].T)
            cols.setflags(write=False)
            self._columns = kept = (cirs, index, cols)
        return kept[2]

    @property
    def cache_anchor(self) -> Optional[Tuple[float, float]]:
        """The UTC (two-part JD) the cached CIRS directions were computed at, or None: with
        the tracking prior, the state a re-solve carries from one sample to the next."""
        return self._cache_utc

    def set_cache_anchor(self, jd_utc) -> None:
        """Empty the cache, then (``jd_utc`` not None) fill it at ``jd_utc``: a re-solve that
        starts in the middle of a session sets the anchor the whole run would have had."""
        self._cache_tt = self._cache_cirs = self._cache_ctx = self._cache_utc = None
        if jd_utc is not None:
            self.cirs_unit(tuple(jd_utc))

    def earth_orientation(self, jd_utc) -> EOP:
        """The EOP (UT1-UTC, x_p, y_p) used at UTC ``jd_utc``."""
        return self.eop.at(*as_utc_jd(jd_utc))

    def cirs_to_itrs(self, jd_utc) -> np.ndarray:
        """3x3 matrix R_CIRS^ITRS = W(x_p, y_p, s') @ R3(ERA) at UTC ``jd_utc`` (steps 5-6)."""
        return self._cirs_to_itrs(as_utc_jd(jd_utc))[0]

    def _cirs_to_itrs(self, utc: Tuple[float, float]):
        """(R_CIRS^ITRS, W) at the UTC two-part JD ``utc``. The last UTC's are kept (a solve asks
        for them twice, geocentric then with the site), with the warnings (an IERS table range)
        their computation gave, which are given again at every call."""
        utc = (float(utc[0]), float(utc[1]))
        if utc != self._c2t_utc:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                value = self._cirs_to_itrs_at(utc)
            self._c2t, self._c2t_utc, self._c2t_warnings = value, utc, caught
        for w in self._c2t_warnings:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return self._c2t

    def _cirs_to_itrs_at(self, utc: Tuple[float, float]):
        eop = self.eop.at(*utc)
        tt1, tt2 = utc_to_tt(*utc)
        ut11, ut12 = utc_to_ut1(utc[0], utc[1], eop.dut1_s)
        era = erfa.era00(ut11, ut12)
        rpom = erfa.pom00(eop.xp_rad, eop.yp_rad, erfa.sp00(tt1, tt2))
        return rpom @ erfa.rz(era, np.eye(3)), rpom

    def itrs_unit(self, jd_utc, site: Optional[Sequence[float]] = None, index=None) -> np.ndarray:
        """(N,3) apparent ITRS unit vectors [V_ITRS] at UTC ``jd_utc`` ((M,3) with ``index``).

        site: None for the geocentre, or geodetic WGS-84 ``(lat_rad, lon_rad, height_m)`` to
        include diurnal aberration (step 7). index: optional integer or boolean selection of
        stars. With a valid CIRS cache the cached vectors are used; otherwise, with ``index``
        only the selected stars are computed (exact, cache untouched), without it the whole
        catalogue is computed and cached.
        """
        utc = as_utc_jd(jd_utc)
        tt1, tt2 = utc_to_tt(*utc)
        if index is not None and not self._cache_valid(tt1 + tt2):
            cirs, ctx = self._cirs(tt1, tt2, self._check_index(index))
        else:
            cirs = self.cirs_unit(utc)
            ctx = self._cache_ctx
            if index is not None:
                cirs = cirs[self._check_index(index)]
        r_c2t, rpom = self._cirs_to_itrs(utc)
        v = cirs @ np.ascontiguousarray(r_c2t.T)  # a C-order operand: the BLAS path, 3x faster
        if site is None:
            return v
        r_site = site_itrs_m(site)
        v = _topocentric_deflection(v, cirs, ctx, r_c2t @ np.asarray(ctx["bpn"]), r_site)
        return _aberrate(v, self._site_velocity_c(r_site, rpom))

    def _check_index(self, index):
        """Validate a star selection; returns it as a 1-D numpy index."""
        idx = np.atleast_1d(np.asarray(index))
        if idx.size == 0:
            return idx.astype(np.intp)
        if idx.dtype == bool:
            if idx.shape != (len(self),):
                raise CatalogueError(
                    f"boolean index must have shape ({len(self)},), got {idx.shape}")
            return idx
        if not np.issubdtype(idx.dtype, np.integer):
            raise CatalogueError(f"index must be integers or booleans, got dtype {idx.dtype}")
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise CatalogueError(f"index out of range for a catalogue of {len(self)} stars")
        return idx

    @staticmethod
    def _site_velocity_c(r_itrs: np.ndarray, rpom: np.ndarray) -> np.ndarray:
        """Geocentric velocity of the site at ITRS position r_itrs (m) due to Earth rotation,
        ITRS axes, units of c. Rotation is about the CIP, whose ITRS direction is W @ (0,0,1)."""
        axis = rpom[:, 2]
        return EARTH_ROTATION_RAD_S * np.cross(axis, r_itrs) / _C_M_S
