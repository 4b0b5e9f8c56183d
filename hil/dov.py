"""Deflection of the vertical (xi, eta): from astronomic to geodetic results (paper eqs. 11-12).

Conventions (docs/conventions.md, "Deflection of the vertical"), arcseconds::

    xi  = Phi - phi                     (north-south component)
    eta = (Lambda - lambda) cos phi     (east-west component)
    phi = Phi - xi,  lambda = Lambda - eta / cos phi,  A_geodetic = A - eta tan phi

Two sources: a constant, or a regular grid read from an ASCII file in the layout of NGA's EGM2008
deflection grids (one point a line, whitespace separated: latitude (deg), longitude (deg),
xi (arcsec), eta (arcsec); lines starting with ``#`` are comments), interpolated bilinearly.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.errors import InputError
from hil.units import ARCSEC


@dataclass(frozen=True)
class ConstantDeflection:
    """The same (xi, eta) everywhere, arcseconds."""

    xi_arcsec: float = 0.0
    eta_arcsec: float = 0.0

    def at(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return self.xi_arcsec, self.eta_arcsec


class GridDeflection:
    """A regular latitude/longitude grid of (xi, eta), bilinear interpolation (arcseconds)."""

    def __init__(self, lats: np.ndarray, lons: np.ndarray, xi: np.ndarray, eta: np.ndarray, source: str = ""):
        self.lats, self.lons, self.xi, self.eta, self.source = lats, lons, xi, eta, source

    @classmethod
    def from_file(cls, path) -> "GridDeflection":
        path = Path(path)
        rows = []
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except OSError as exc:
            raise InputError(f"cannot read deflection grid: {exc.strerror or exc}", file=path) from None
        for n, text in enumerate(lines, start=1):
            text = text.strip()
            if not text or text.startswith("#"):
                continue
            parts = text.split()
            if len(parts) < 4:
                raise InputError("expected 4 columns: lat_deg lon_deg xi_arcsec eta_arcsec", file=path, line=n)
            try:
                rows.append([float(p) for p in parts[:4]])
            except ValueError:
                raise InputError(f"not a number in '{text}'", file=path, line=n) from None
        if not rows:
            raise InputError("no grid points", file=path)
        a = np.array(rows)
        lats, lons = np.unique(a[:, 0]), np.unique(a[:, 1])
        if lats.size * lons.size != a.shape[0] or lats.size < 2 or lons.size < 2:
            raise InputError(
                f"not a regular grid: {a.shape[0]} points for {lats.size} latitudes x {lons.size} longitudes",
                file=path,
            )
        xi = np.full((lats.size, lons.size), np.nan)
        eta = np.full_like(xi, np.nan)
        i = np.searchsorted(lats, a[:, 0])
        j = np.searchsorted(lons, a[:, 1])
        xi[i, j], eta[i, j] = a[:, 2], a[:, 3]
        return cls(lats, lons, xi, eta, source=str(path))

    def at(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        lat, lon = float(lat_deg), float(lon_deg)
        if not (self.lats[0] <= lat <= self.lats[-1]):
            raise InputError(f"latitude {lat:.4f} deg is outside the grid [{self.lats[0]}, {self.lats[-1]}]",
                             file=self.source)
        lon = self.lons[0] + (lon - self.lons[0]) % 360.0 if self.lons[-1] - self.lons[0] >= 359.0 else lon
        if not (self.lons[0] <= lon <= self.lons[-1]):
            raise InputError(f"longitude {lon:.4f} deg is outside the grid [{self.lons[0]}, {self.lons[-1]}]",
                             file=self.source)
        i = int(np.clip(np.searchsorted(self.lats, lat) - 1, 0, self.lats.size - 2))
        j = int(np.clip(np.searchsorted(self.lons, lon) - 1, 0, self.lons.size - 2))
        ty = (lat - self.lats[i]) / (self.lats[i + 1] - self.lats[i])
        tx = (lon - self.lons[j]) / (self.lons[j + 1] - self.lons[j])

        def interp(g):
            return float((1 - ty) * ((1 - tx) * g[i, j] + tx * g[i, j + 1]) + ty * ((1 - tx) * g[i + 1, j] + tx * g[i + 1, j + 1]))

        return interp(self.xi), interp(self.eta)


def _out(x):
    """A Python float for a scalar result, else the array."""
    return float(x) if np.ndim(x) == 0 else x


def azimuth_deflection_deg(lat_deg, eta_arcsec):
    """The azimuth term of eq. 12, ``A - A_geodetic = eta tan(phi)`` (degrees; latitude in
    degrees, eta in arcsec)."""
    return eta_arcsec / 3600.0 * np.tan(np.radians(lat_deg))


def astronomic_to_geodetic(lat_deg, lon_deg, az_deg, xi_arcsec, eta_arcsec):
    """Eqs. 11-12: astronomic (Phi, Lambda, A) -> geodetic (phi, lambda, A_geodetic), degrees;
    longitude wrapped into [-180, 180), azimuth into [0, 360). Broadcasts over arrays (floats in,
    floats out)."""
    phi = np.asarray(lat_deg, dtype=float) - np.asarray(xi_arcsec, dtype=float) / 3600.0
    lam = lon_deg - eta_arcsec / 3600.0 / np.cos(np.radians(phi))
    az = az_deg - azimuth_deflection_deg(phi, eta_arcsec)
    return _out(phi), _out((lam + 180.0) % 360.0 - 180.0), _out(az % 360.0)


def geodetic_to_astronomic(lat_deg, lon_deg, az_deg, xi_arcsec, eta_arcsec, *, wrap: bool = True):
    """Inverse of :func:`astronomic_to_geodetic` (degrees, broadcasting). ``wrap=False`` leaves
    the longitude and azimuth unwrapped (for positions the caller keeps in its own range)."""
    lat = np.asarray(lat_deg, dtype=float)
    big_phi = lat + np.asarray(xi_arcsec, dtype=float) / 3600.0
    big_lam = lon_deg + eta_arcsec / 3600.0 / np.cos(np.radians(lat))
    az = az_deg + azimuth_deflection_deg(lat, eta_arcsec)
    if wrap:
        big_lam, az = (big_lam + 180.0) % 360.0 - 180.0, az % 360.0
    return _out(big_phi), _out(big_lam), _out(az)


def measured_deflection_arcsec(astro_lat_deg, astro_lon_deg, lat_deg, lon_deg):
    """The deflection of the vertical that an astronomic position (Phi, Lambda) measures at a
    point of known geodetic (phi, lambda), degrees in: eqs. 11-12 solved for it,
    ``xi = Phi - phi`` and ``eta = (Lambda - lambda) cos(phi)``, arcsec (north and east
    positive; the longitude difference wrapped into [-180, 180))."""
    dlam = (np.asarray(astro_lon_deg, float) - np.asarray(lon_deg, float) + 180.0) % 360.0 - 180.0
    xi = (np.asarray(astro_lat_deg, float) - np.asarray(lat_deg, float)) * 3600.0
    return _out(xi), _out(dlam * 3600.0 * np.cos(np.radians(lat_deg)))


def astronomic_to_geodetic_rad(lat, lon, az, xi_arcsec, eta_arcsec):
    """Eqs. 11-12 on arrays in radians (deflection in arcsec), for the Monte Carlo: phi = Phi -
    xi, lambda = Lambda - eta / cos(phi), A_geodetic = A - eta tan(phi); longitude wrapped into
    [-pi, pi), azimuth into [0, 2 pi)."""
    phi = lat - xi_arcsec * ARCSEC
    lam = lon - eta_arcsec * ARCSEC / np.cos(phi)
    return phi, np.mod(lam + np.pi, 2.0 * np.pi) - np.pi, np.mod(az - eta_arcsec * ARCSEC * np.tan(phi), 2.0 * np.pi)


def load_deflection(spec) -> ConstantDeflection | GridDeflection:
    """A deflection source from ``None`` (zero), ``(xi, eta)`` arcsec, or a grid file path."""
    if spec is None:
        return ConstantDeflection()
    if isinstance(spec, (tuple, list)) and len(spec) == 2:
        return ConstantDeflection(float(spec[0]), float(spec[1]))
    return GridDeflection.from_file(spec)
