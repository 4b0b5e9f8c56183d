"""UTC time stamps and the time scales of the astronomy chain.

The suite stamps every exposure with its mid-point in UTC, written as ISO 8601 with a ``Z``
suffix (``"2026-12-15T14:00:17.000Z"``, docs/conventions.md "Units and time"). In memory an
instant is a timezone-aware ``datetime`` (devices, the twin's world, the session writer:
:func:`as_utc`, :func:`utc_iso`, :func:`utc_now`, :func:`utc_now_iso`). The astronomy needs that
instant in three time scales:

* **UTC** as an ERFA two-part quasi Julian Date ``(jd1, jd2)``. On a day that ends in a leap
  second ERFA stretches the day to 86401 s, so ``erfa.dtf2d`` / ``erfa.d2dtf`` handle
  ``23:59:60.xxx`` correctly and every other second of that day keeps its right label.
* **TT** (Terrestrial Time) for the ephemerides, precession-nutation and proper motion:
  TT = UTC + (TAI-UTC) + 32.184 s, i.e. ``erfa.utctai`` then ``erfa.taitt``. TAI-UTC comes from
  ERFA's built-in leap-second table (``erfa.dat``). TDB differs from TT by < 2 ms, which moves
  no star by more than 1e-7 arcsec, so TT is used wherever ERFA asks for TDB (as ``erfa.apco13``
  itself does).
* **UT1** for the Earth rotation angle: UT1 = UTC + (UT1-UTC), with UT1-UTC ("dut1") from the
  IERS (hil.iers). ``erfa.utcut1`` is used so that a leap-second day is handled as ERFA does:
  dut1 must be the value that goes with the TAI-UTC in force at 0h UTC of that day.

References: SOFA Time Scale and Calendar Tools (IAU SOFA Board, "SOFA Time Scale and Calendar
Tools", Document revision 1.63); IERS Conventions (2010), IERS Technical Note 36, chapter 5
(section 5.2, "time scales") and chapter 10.

Dates far in the future (beyond ERFA's release year + 5) get ERFA's "dubious year" status
because a leap second might be announced. The raw ``erfa.ufunc`` functions are called and that
status is ignored (hil.iers already warns with ``IERSRangeWarning`` for any instant outside
the Earth-orientation table); no warning filters are touched, so Python's once-per-message
warning memory keeps working. Error statuses raise ``TimeFormatError``.
"""

from __future__ import annotations

import re
from datetime import datetime, timezone
from typing import Iterable, Tuple, Union

import erfa
import numpy as np

__all__ = [
    "TimeFormatError",
    "as_utc",
    "utc_iso",
    "utc_now",
    "utc_now_iso",
    "parse_utc",
    "parse_utc_many",
    "format_utc",
    "as_utc_jd",
    "utc_to_tai",
    "utc_to_tt",
    "utc_to_ut1",
    "tai_minus_utc",
]

#: ISO 8601 UTC with a ``Z``: date, ``T``, hh:mm:ss, optional decimal fraction, ``Z``.
_ISO_UTC = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2}(?:\.\d+)?)Z$"
)

JD2 = Tuple[float, float]
UtcLike = Union[str, Tuple[float, float], float]


class TimeFormatError(ValueError):
    """A UTC time stamp is malformed or names an instant that does not exist."""


def as_utc(value) -> datetime:
    """A timezone-aware UTC ``datetime`` from a ``datetime`` (naive ones are taken as UTC) or an
    ISO 8601 string with a ``Z`` suffix. ValueError for anything else."""
    if isinstance(value, datetime):
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)
    if isinstance(value, str):
        text = value.strip()
        if not text.endswith("Z"):
            raise ValueError(f"UTC time stamp {value!r}: expected ISO 8601 with a 'Z' suffix")
        try:
            return datetime.fromisoformat(text[:-1]).replace(tzinfo=timezone.utc)
        except ValueError:
            raise ValueError(f"UTC time stamp {value!r}: expected 'YYYY-MM-DDThh:mm:ss[.ffffff]Z'") from None
    raise ValueError(f"expected a UTC datetime or ISO 8601 string, got {type(value).__name__}: {value!r}")


def utc_iso(value) -> str:
    """ISO 8601 UTC with a ``Z``: milliseconds when the instant is a whole millisecond (as in
    docs/formats.md), else microseconds (so no precision is lost)."""
    t = as_utc(value)
    base = t.strftime("%Y-%m-%dT%H:%M:%S")
    us = t.microsecond
    return f"{base}.{us // 1000:03d}Z" if us % 1000 == 0 else f"{base}.{us:06d}Z"


def utc_now() -> datetime:
    """The computer's current UTC (timezone-aware ``datetime``)."""
    return datetime.now(timezone.utc)


def utc_now_iso() -> str:
    """The current UTC as ISO 8601 with a ``Z``, truncated to the millisecond (the creation and
    start stamps of sessions and check records)."""
    t = utc_now()
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


_DTF2D_ERRORS = {-1: "bad year", -2: "bad month", -3: "bad day", -4: "bad hour",
                 -5: "bad minute", -6: "bad second"}


def _check_status(status, what: str) -> None:
    """Raise TimeFormatError if any ERFA status is negative (an error, not a warning)."""
    status = np.asarray(status)
    if np.any(status < 0):
        raise TimeFormatError(f"{what}: ERFA rejected the date (status {int(status.min())})")


def _split_fields(text: str):
    """Return (year, month, day, hour, minute, second) of an ISO 8601 UTC string, or raise."""
    if not isinstance(text, str):
        raise TimeFormatError(
            f"UTC time stamp must be a string, got {type(text).__name__}: {text!r}")
    m = _ISO_UTC.match(text.strip())
    if m is None:
        raise TimeFormatError(
            f"malformed UTC time stamp {text!r}: expected ISO 8601 'YYYY-MM-DDThh:mm:ss[.fff]Z'"
        )
    iy, im, iday, ih, imin = (int(g) for g in m.groups()[:5])
    sec = float(m.group(6))
    if not 1 <= im <= 12:
        raise TimeFormatError(f"malformed UTC time stamp {text!r}: month {im} is not 1-12")
    if ih > 23 or imin > 59 or sec >= 61.0:
        raise TimeFormatError(f"malformed UTC time stamp {text!r}: time of day out of range")
    return iy, im, iday, ih, imin, sec


def parse_utc(text: str) -> JD2:
    """Parse one ISO 8601 UTC string (``"2026-12-15T14:00:17.000Z"``) into ERFA's two-part UTC
    quasi Julian Date ``(jd1, jd2)`` (days), via ``erfa.dtf2d("UTC", ...)``.

    ``23:59:60.xxx`` is accepted only on a day that ends in a leap second. Raises
    ``TimeFormatError`` (a ValueError) naming the string for anything malformed or impossible
    (month 13, 30 February, a leap second on an ordinary day).
    """
    iy, im, iday, ih, imin, sec = _split_fields(text)
    jd1, jd2, status = erfa.ufunc.dtf2d(b"UTC", iy, im, iday, ih, imin, sec)
    status = int(status)
    if status < 0:
        raise TimeFormatError(f"impossible UTC time stamp {text!r}: {_DTF2D_ERRORS[status]}")
    if status & 2:  # "time is after end of day": a second 60 on a day without a leap second
        raise TimeFormatError(
            f"impossible UTC time stamp {text!r}: second {sec} is after the end of that day")
    return float(jd1), float(jd2)


def parse_utc_many(texts: Iterable[str]) -> Tuple[np.ndarray, np.ndarray]:
    """Parse many ISO 8601 UTC strings; returns two float arrays ``(jd1, jd2)``."""
    pairs = [parse_utc(t) for t in texts]
    if not pairs:
        return np.empty(0), np.empty(0)
    arr = np.asarray(pairs, dtype=float)
    return arr[:, 0].copy(), arr[:, 1].copy()


def format_utc(jd1: float, jd2: float = 0.0, ndp: int = 3) -> str:
    """Format an ERFA two-part UTC quasi JD as ISO 8601 with ``Z`` and ``ndp`` decimals of a
    second (``erfa.d2dtf``, so a leap second prints as ``23:59:60``). Rounding is ERFA's."""
    if not isinstance(ndp, (int, np.integer)) or not 0 <= ndp <= 9:
        raise TimeFormatError(f"ndp must be an integer 0-9, got {ndp!r}")
    if not (np.isfinite(jd1) and np.isfinite(jd2)):
        raise TimeFormatError(f"cannot format a non-finite Julian Date ({jd1!r}, {jd2!r})")
    iy, im, iday, hmsf, status = erfa.ufunc.d2dtf(b"UTC", int(ndp), jd1, jd2)
    _check_status(status, f"cannot format Julian Date ({jd1!r}, {jd2!r})")
    h, mi, s, f = (int(hmsf[k]) for k in ("h", "m", "s", "f"))
    frac = f".{f:0{ndp}d}" if ndp > 0 else ""
    return f"{int(iy):04d}-{int(im):02d}-{int(iday):02d}T{h:02d}:{mi:02d}:{s:02d}{frac}Z"


def as_utc_jd(utc: UtcLike) -> JD2:
    """Normalise a UTC instant to ERFA's two-part quasi JD.

    Accepts an ISO 8601 string, a ``(jd1, jd2)`` pair, or one float JD (a single float keeps
    only ~50 microseconds of resolution; prefer the pair).
    """
    if isinstance(utc, str):
        return parse_utc(utc)
    if isinstance(utc, (tuple, list, np.ndarray)) and len(utc) == 2:
        jd1, jd2 = float(utc[0]), float(utc[1])
    elif np.ndim(utc) == 0:
        jd1, jd2 = float(utc), 0.0
    else:
        raise TimeFormatError(
            f"UTC instant must be an ISO string, a (jd1, jd2) pair or a float JD, got {utc!r}"
        )
    if not (np.isfinite(jd1) and np.isfinite(jd2)):
        raise TimeFormatError(f"UTC Julian Date must be finite, got ({jd1!r}, {jd2!r})")
    return jd1, jd2


def utc_to_tai(jd1, jd2):
    """UTC two-part quasi JD -> TAI two-part JD (``erfa.utctai``; leap seconds from ERFA)."""
    tai1, tai2, status = erfa.ufunc.utctai(jd1, jd2)
    _check_status(status, "UTC -> TAI")
    return tai1, tai2


def utc_to_tt(jd1, jd2):
    """UTC two-part quasi JD -> TT two-part JD: TT = TAI + 32.184 s (``erfa.taitt``)."""
    tai1, tai2 = utc_to_tai(jd1, jd2)
    tt1, tt2, _ = erfa.ufunc.taitt(tai1, tai2)
    return tt1, tt2


def utc_to_ut1(jd1, jd2, dut1_s):
    """UTC two-part quasi JD -> UT1 two-part JD given UT1-UTC ``dut1_s`` (seconds), by
    ``erfa.utcut1``. On a leap-second day dut1 must go with TAI-UTC at 0h UTC of that day
    (hil.iers.EarthOrientation.at returns it that way)."""
    ut11, ut12, status = erfa.ufunc.utcut1(jd1, jd2, dut1_s)
    _check_status(status, "UTC -> UT1")
    return ut11, ut12


def tai_minus_utc(iy, im, iday):
    """TAI-UTC (s) at 0h UTC of the given calendar date(s), from ERFA's leap-second table
    (``erfa.dat``; 0 before 1960)."""
    dat, status = erfa.ufunc.dat(iy, im, iday, 0.0)
    _check_status(status, "TAI-UTC")
    return dat
