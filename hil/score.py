"""Score fixes (eqs. 13-15): against a twin session's recorded truth, else against the
surveyed reference of session.json. The one scorer of the field summary, the live view, the
recording and ``hil demo`` (:class:`Scorer`; its ``label`` says what it scores against).

This is the only module that reads ``truth``: solving never does. Errors are reported two ways:
astronomic (solved Phi, Lambda, A against the true plumb line and azimuth of the world: what the
measurement itself achieved) and geodetic (after the deflection *data* of the session, against
the true WGS-84 site and geodetic azimuth: what a user gets). :func:`reference_azimuth` and
:func:`reference_astronomic` turn session.json's reference into the values compared with (and
the re-solver's site prior, :mod:`hil.resolve`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hil.dov import azimuth_deflection_deg, geodetic_to_astronomic
from hil.metrics import azimuth_error_arcsec, mean_and_ms, position_error_m, signed_angle_deg
from hil.session import Session


# ------------------------------------------------------------------------ reference values
def reference_azimuth(reference: dict | None, site: dict | None) -> tuple[float, float] | None:
    """(astronomic, geodetic) azimuth of X_B at turntable 0 (deg) from session.json's
    ``reference`` (``kind`` "geodetic", the default, or "astronomic") and the site's deflection
    data (eq. 12: A_geodetic = A - eta tan(phi)); None without a reference azimuth."""
    if not reference or reference.get("azimuth_deg") is None:
        return None
    az = float(reference["azimuth_deg"])
    if not site:
        return az, az
    xi, eta = site.get("dov_arcsec") or (0.0, 0.0)
    shift = azimuth_deflection_deg(float(site["lat_deg"]), eta)
    if reference.get("kind", "geodetic") == "astronomic":
        return az, (az - shift) % 360.0
    return (az + shift) % 360.0, az


def reference_astronomic(site: dict) -> tuple[float, float]:
    """The reference plumb line (deg) from the geodetic site and its deflection data (eq. 11)."""
    xi, eta = site.get("dov_arcsec") or (0.0, 0.0)
    lat, lon, _ = geodetic_to_astronomic(float(site["lat_deg"]), float(site["lon_deg"]), 0.0, xi, eta)
    return lat, lon


def _position_error(lat0, lon0, lat, lon, h) -> np.ndarray:
    """Eq. 13 (m) of arrays of fixes, NaN (without a warning) where a fix is missing."""
    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    out = np.full(np.broadcast(lat, lon).shape, np.nan)
    ok = np.isfinite(lat) & np.isfinite(lon)
    if ok.any():
        out[ok] = position_error_m(lat0, lon0, np.broadcast_to(lat, out.shape)[ok], np.broadcast_to(lon, out.shape)[ok], h)
    return out if out.ndim else float(out)


def reference_errors(geo_lat, geo_lon, geo_az, turntable_deg, site: dict | None, reference: dict | None):
    """Per-fix (position m, azimuth arcsec) of geodetic fixes against the surveyed site and the
    reference azimuth plus the encoder angle (eq. 13-14); NaN where a reference is missing."""
    geo_lat, geo_lon, geo_az, tt = (np.asarray(x, float) for x in (geo_lat, geo_lon, geo_az, turntable_deg))
    pos = np.full(geo_lat.shape, np.nan)
    az = np.full(geo_lat.shape, np.nan)
    if site:
        pos = _position_error(site["lat_deg"], site["lon_deg"], geo_lat, geo_lon, site.get("height_m") or 0.0)
    ref = reference_azimuth(reference, site)
    if ref is not None:
        az = azimuth_error_arcsec(ref[1] + tt, geo_az)
    return pos, az


# ----------------------------------------------------------------------------- the scoring
#: What a Scorer's errors are against, as the summary and the live view say it.
LABELS = {"truth": "against the twin's truth", "reference": "against the surveyed reference"}


@dataclass(frozen=True)
class Scorer:
    """What fixes are compared with, the one scoring of the summary, the live view, the
    recording and ``hil demo``: the twin's truth (``kind`` "truth": the true site and plumb
    line, and each sample's true azimuth) when the session has it, else the surveyed reference
    (``kind`` "reference": session.json's site and its plumb line from the deflection data, and
    the reference azimuth of X_B at turntable 0 plus each sample's encoder angle, else the plan's)."""

    kind: str
    site_geo: tuple[float, float, float] | None      # lat, lon, h (deg, deg, m)
    site_astro: tuple[float, float] | None           # plumb line (deg)
    az0: tuple[float, float] | None                  # (astronomic, geodetic) azimuth of X_B at table 0

    @classmethod
    def for_run(cls, site: dict | None, reference: dict | None, truth: dict | None = None) -> "Scorer":
        """The Scorer of a session with this site and reference (session.json's objects) and,
        for a twin session, its ``truth``."""
        t = truth
        if t:
            s = t["site"]
            return cls("truth", (s["lat_deg"], s["lon_deg"], s["height_m"]),
                       (t["astronomic"]["lat_deg"], t["astronomic"]["lon_deg"]),
                       (t["azimuth_deg"], t["azimuth_geodetic_deg"]))
        geo = None if not site else (site["lat_deg"], site["lon_deg"], site.get("height_m") or 0.0)
        astro = None if not site else reference_astronomic(site)
        return cls("reference", geo, astro, reference_azimuth(reference, site))

    @classmethod
    def for_session(cls, session: Session) -> "Scorer":
        """The Scorer of a session folder (its truth when it is a twin session)."""
        return cls.for_run(session.site, session.reference, session.truth)

    @property
    def label(self) -> str:
        """What the errors are against: "against the twin's truth" or "... the surveyed reference"."""
        return LABELS[self.kind]

    def one(self, geodetic: dict | None, line) -> dict[str, float]:
        """Geodetic errors of one fix, {position_m (eq. 13), azimuth_arcsec (eq. 14)}, NaN where
        there is nothing to compare with: ``geodetic`` the fix's geodetic part (None: not
        solved), ``line`` its sample line (a dict: its ``truth``, else its encoder or plan angle).
        The same numbers as :meth:`per_fix` gives the summary."""
        row = {"position_m": float("nan"), "azimuth_arcsec": float("nan")}
        if not geodetic:
            return row
        glat, glon, gaz = (np.asarray(geodetic[k], float) for k in ("lat_deg", "lon_deg", "azimuth_deg"))
        if self.site_geo is not None:
            row["position_m"] = float(_position_error(self.site_geo[0], self.site_geo[1], glat, glon, self.site_geo[2]))
        if self.kind == "truth":
            truth = line.get("truth") or {}
            row["azimuth_arcsec"] = float(azimuth_error_arcsec(truth.get("azimuth_geodetic_deg", np.nan), gaz))
        elif self.az0 is not None:
            tt = line.get("turntable_deg")
            tt = np.asarray(float(line.get("plan_turntable_deg") or 0.0) if tt is None else float(tt), float)
            row["azimuth_arcsec"] = float(azimuth_error_arcsec(self.az0[1] + tt, gaz))
        return row

    def per_fix(self, tab, lat, lon, az, glat, glon, gaz) -> dict[str, np.ndarray]:
        """Errors of fixes (deg arrays; astronomic and geodetic): position m, azimuth arcsec.
        tab: the fixes' table (:class:`field.summary.FixTable`: its length, ``truth_az``,
        ``truth_gaz``, ``turntable`` and ``position`` columns)."""
        nan = np.full(len(tab), np.nan)
        out = {"astronomic_position_m": nan, "geodetic_position_m": nan, "astronomic_azimuth_arcsec": nan,
               "geodetic_azimuth_arcsec": nan}
        if self.site_geo is not None:
            h = self.site_geo[2]
            out["geodetic_position_m"] = _position_error(self.site_geo[0], self.site_geo[1], glat, glon, h)
            out["astronomic_position_m"] = _position_error(self.site_astro[0], self.site_astro[1], lat, lon, h)
        if self.kind == "truth":
            out["astronomic_azimuth_arcsec"] = azimuth_error_arcsec(tab.truth_az, az)
            out["geodetic_azimuth_arcsec"] = azimuth_error_arcsec(tab.truth_gaz, gaz)
        elif self.az0 is not None:
            tt = np.where(np.isfinite(tab.turntable), tab.turntable, tab.position)
            out["astronomic_azimuth_arcsec"] = azimuth_error_arcsec(self.az0[0] + tt, az)
            out["geodetic_azimuth_arcsec"] = azimuth_error_arcsec(self.az0[1] + tt, gaz)
        return out

    def signed_position(self, glat, glon) -> tuple[np.ndarray, np.ndarray]:
        """(north, east) m of geodetic points (deg) from the site: the solved minus the site's
        latitude and longitude along the meridian and the prime vertical of WGS-84 at the site
        (the signed parts of eq. 13, to first order in the offset); NaN without a site."""
        glat, glon = np.asarray(glat, float), np.asarray(glon, float)
        if self.site_geo is None:
            return np.full(glat.shape, np.nan), np.full(glat.shape, np.nan)
        lat0, lon0, h = self.site_geo
        a, f = 6378137.0, 1.0 / 298.257223563          # WGS-84
        e2 = f * (2.0 - f)
        w = 1.0 - e2 * math.sin(math.radians(lat0)) ** 2
        meridian, prime = a * (1.0 - e2) / w ** 1.5 + h, a / math.sqrt(w) + h
        return (np.radians(signed_angle_deg(glat, lat0)) * meridian,
                np.radians(signed_angle_deg(glon, lon0)) * prime * math.cos(math.radians(lat0)))

    def signed(self, tab, glat, glon, gaz) -> dict[str, np.ndarray]:
        """Signed geodetic errors of fixes (deg arrays), solved minus what :meth:`per_fix`
        compares with: ``north_m`` and ``east_m`` (:meth:`signed_position`) and
        ``azimuth_arcsec`` (A - A_ref wrapped into (-180, 180] deg, arcsec; eq. 14 with its
        sign). NaN where there is nothing to compare with. ``tab`` as for :meth:`per_fix`."""
        north, east = self.signed_position(glat, glon)
        out = {"north_m": north, "east_m": east, "azimuth_arcsec": np.full(len(tab), np.nan)}
        if self.kind == "truth":
            out["azimuth_arcsec"] = signed_angle_deg(gaz, tab.truth_gaz) * 3600.0
        elif self.az0 is not None:
            tt = np.where(np.isfinite(tab.turntable), tab.turntable, tab.position)
            out["azimuth_arcsec"] = signed_angle_deg(gaz, self.az0[1] + tt) * 3600.0
        return out

    def combined(self, comb) -> dict:
        """Errors of the combined estimate (position m, azimuth of X_B at table 0 arcsec)."""
        out = {}
        if self.site_geo is not None:
            h = self.site_geo[2]
            out["geodetic_position_m"] = float(position_error_m(self.site_geo[0], self.site_geo[1],
                                                                comb.geodetic["lat_deg"], comb.geodetic["lon_deg"], h))
            out["astronomic_position_m"] = float(position_error_m(self.site_astro[0], self.site_astro[1],
                                                                  comb.lat_deg, comb.lon_deg, h))
        if self.az0 is not None:
            out["astronomic_azimuth0_arcsec"] = float(azimuth_error_arcsec(self.az0[0], comb.azimuth0_deg))
            out["geodetic_azimuth0_arcsec"] = float(azimuth_error_arcsec(self.az0[1], comb.geodetic["azimuth0_deg"]))
            out["geodetic_azimuth0_signed_arcsec"] = float(signed_angle_deg(comb.geodetic["azimuth0_deg"], self.az0[1])
                                                           * 3600.0)
        return out


@dataclass
class Score:
    """Per-fix errors (NaN where a sample was not solved) and their eq. 15 summaries."""

    astro_position_m: np.ndarray
    astro_azimuth_arcsec: np.ndarray
    geo_position_m: np.ndarray
    geo_azimuth_arcsec: np.ndarray
    solved: int
    total: int
    summary: dict = field(default_factory=dict)


@dataclass(frozen=True)
class _Truths:
    """The columns :meth:`Scorer.per_fix` reads of a twin session's fixes (true azimuths, deg)."""

    truth_az: np.ndarray
    truth_gaz: np.ndarray

    def __len__(self) -> int:
        return len(self.truth_az)


def score_fixes(session_folder, fixes) -> Score:
    """Compare fixes (in sample order) with the truth of the session at ``session_folder``
    (:meth:`Scorer.per_fix` of its truth; a fix without a sample truth counts as not solved)."""
    session = Session(session_folder)
    if not session.truth:
        raise ValueError(f"{session_folder}: session has no truth (only twin sessions can be scored)")
    samples = {s.sample: s for s in session.samples()}
    cols = np.full((len(fixes), 8), np.nan)
    for i, fix in enumerate(fixes):
        st = samples.get(fix.sample)
        if fix.ok and st is not None and st.truth is not None:
            g = fix.geodetic
            cols[i] = (fix.lat_deg, fix.lon_deg, fix.azimuth_deg, g["lat_deg"], g["lon_deg"], g["azimuth_deg"],
                       st.truth["azimuth_deg"], st.truth["azimuth_geodetic_deg"])
    errs = Scorer.for_session(session).per_fix(_Truths(cols[:, 6], cols[:, 7]), *cols[:, :6].T)
    a = np.column_stack([errs[k] for k in ("astronomic_position_m", "astronomic_azimuth_arcsec",
                                           "geodetic_position_m", "geodetic_azimuth_arcsec")]).reshape(-1, 4)
    sc = Score(a[:, 0], a[:, 1], a[:, 2], a[:, 3], int(np.isfinite(a[:, 0]).sum()), len(fixes))
    for name, col in (("astronomic_position_m", 0), ("astronomic_azimuth_arcsec", 1),
                      ("geodetic_position_m", 2), ("geodetic_azimuth_arcsec", 3)):
        m, ms = mean_and_ms(a[:, col])
        sc.summary[name] = {"mean": m, "ms": ms}
    sc.summary["solved"] = sc.solved
    sc.summary["samples"] = sc.total
    return sc


def format_summary(sc: Score) -> str:
    """A few readable lines (eq. 15: mean M and mean absolute deviation MS)."""
    s = sc.summary
    lines = [f"solved {sc.solved} of {sc.total} samples"]
    for kind in ("astronomic", "geodetic"):
        p, a = s[f"{kind}_position_m"], s[f"{kind}_azimuth_arcsec"]
        lines.append(f"{kind:>10}: position error M {p['mean']:8.2f} m (MS {p['ms']:6.2f} m)   "
                     f"azimuth error M {a['mean']:6.2f}\" (MS {a['ms']:5.2f}\")")
    return "\n".join(lines)
