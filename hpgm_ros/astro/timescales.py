"""Time scales of the real sky: UTC, TAI, TT and TDB, vectorised over epochs (UT1 lives in
:mod:`hpgm_ros.astro.earth_orientation`, because it needs the IERS table).

Representation
--------------
An instant is a two-part Julian date on a named scale, ``(jd1, jd2)`` with ``jd1 + jd2`` the
Julian date (``jd1`` carries the large part, so ``jd2`` keeps ~1e-11 s resolution over days).
Every function names its scale in its argument names (``tai_jd1``, ``utc_jd2``, ...).
:class:`Epochs` is the carrier the frame code passes around: TAI two-part JDs of shape () or (M,),
from which TT, TDB and UTC are derived on demand.

* **TAI** (International Atomic Time) is the uniform SI time scale everything is anchored to.
* **TT** = TAI + 32.184 s exactly (IAU 1991).
* **TDB** = TT + (TDB - TT), the ~1.7 ms periodic relativistic term of ``erfa.dtdb`` evaluated
  at the geocentre (what ephemerides such as JPL DE421 are tabulated in).
* **UTC** = TAI - (TAI - UTC), the leap-second count of the IERS ``Leap_Second.dat`` bundled in
  the ``astropy-iers-data`` wheel (nothing is downloaded, ever).

UTC Julian dates here are *calendar* Julian dates: a UTC day always spans 1.0 in ``jd`` and
86400 s of clock reading, exactly like :class:`datetime.datetime`, which cannot hold 23:59:60.
The instant of an inserted leap second therefore has no UTC Julian date of its own: converting
TAI -> UTC inside it returns the first second of the next day (the only UTC reading that
repeats). Conversions UTC -> TAI are exact everywhere else.

Before 1972-01-01 UTC had no integer leap seconds (it used rubber seconds): those dates raise
``ValueError``. After the expiry date printed in the leap-second file (e.g. "File expires on
28 June 2027") no leap second is known: the last TAI - UTC is kept (the documented fallback; a
new leap second would make UTC off by 1 s) and a :class:`LeapSecondExpiredWarning` is issued
once per process. The IERS announces leap seconds ~6 months ahead, so upgrading the
``astropy-iers-data`` pin keeps this correct.
"""
from __future__ import annotations

import functools
import math
import re
import warnings
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, TypeVar

import erfa
import numpy as np

__all__ = [
    "MJD_ZERO_JD",
    "SECONDS_PER_DAY",
    "TT_MINUS_TAI_S",
    "LeapSecondExpiredWarning",
    "LeapSecondTable",
    "warn_once",
    "leap_second_table",
    "Epochs",
    "utc_datetime_to_jd",
    "utc_jd_to_tai_jd",
    "tai_jd_to_utc_jd",
    "tai_jd_to_tt_jd",
    "tt_jd_to_tai_jd",
    "tt_jd_to_tdb_jd",
    "utc_jd_to_datetime",
]

#: JD of MJD 0.
MJD_ZERO_JD = 2400000.5
SECONDS_PER_DAY = 86400.0
#: TT - TAI, s (exact by definition).
TT_MINUS_TAI_S = 32.184
#: UTC 1972-01-01, MJD: the first date with integer leap seconds.
_MJD_1972 = 41317.0


class LeapSecondExpiredWarning(UserWarning):
    """An epoch lies past the expiry date of the bundled leap-second table."""


def _as_pair(jd1: Any, jd2: Any) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(jd1, dtype=float)
    b = np.asarray(jd2, dtype=float)
    a, b = np.broadcast_arrays(a, b)
    if a.ndim > 1:
        raise ValueError(f"two-part Julian dates must be scalars or 1-D arrays, got shape {a.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("Julian dates must be finite")
    return a.astype(float, copy=True), b.astype(float, copy=True)


_JD = TypeVar("_JD", float, np.ndarray)


def _mjd(jd1: _JD, jd2: _JD) -> _JD:
    """MJD of a two-part JD, computed so that ``jd1 = 2400000.5 + k`` loses nothing."""
    return (jd1 - MJD_ZERO_JD) + jd2


# --------------------------------------------------------------------------------------------
# Leap seconds
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LeapSecondTable:
    """TAI - UTC steps: from UTC ``mjd_utc[i]`` (0h) on, TAI - UTC = ``tai_minus_utc_s[i]``.

    Attributes
    ----------
    mjd_utc : (K,) float array, increasing
    tai_minus_utc_s : (K,) float array, s
    expires_mjd_utc : float
        UTC MJD after which the table makes no statement (``inf`` if the file says nothing).
    source : str
        Where the table came from (a file path).
    """

    mjd_utc: np.ndarray
    tai_minus_utc_s: np.ndarray
    expires_mjd_utc: float
    source: str

    @classmethod
    def from_file(cls, path: str | Path) -> "LeapSecondTable":
        """Parse an IERS ``Leap_Second.dat`` (lines ``MJD day month year TAI-UTC``, '#' comments)."""
        text = Path(path).read_text(encoding="utf-8")
        rows = []
        expires = math.inf
        for line in text.splitlines():
            if line.lstrip().startswith("#"):
                m = re.search(r"expires on\s+(\d{1,2})\s+(\w+)\s+(\d{4})", line, re.IGNORECASE | re.ASCII)
                if m:
                    when = datetime.strptime(" ".join(m.groups()), "%d %B %Y").replace(tzinfo=timezone.utc)
                    expires = float(_mjd(*utc_datetime_to_jd(when)))
                continue
            parts = line.split()
            if len(parts) == 5:
                rows.append((float(parts[0]), float(parts[4])))
        if not rows:
            raise ValueError(f"no leap-second rows in {path}")
        arr = np.array(sorted(rows))
        return cls(arr[:, 0], arr[:, 1], expires, str(path))

    def tai_minus_utc_at_utc(self, mjd_utc: Any) -> np.ndarray:
        """TAI - UTC, s, at UTC MJDs (vectorised)."""
        mjd = np.asarray(mjd_utc, dtype=float)
        self._check(mjd)
        idx = np.searchsorted(self.mjd_utc, mjd, side="right") - 1
        return self.tai_minus_utc_s[np.clip(idx, 0, None)]

    def tai_minus_utc_at_tai(self, mjd_tai: Any) -> np.ndarray:
        """TAI - UTC, s, at TAI MJDs: a step takes effect at TAI ``mjd_utc[i] + dat[i] / 86400``."""
        mjd = np.asarray(mjd_tai, dtype=float)
        starts_tai = self.mjd_utc + self.tai_minus_utc_s / SECONDS_PER_DAY
        self._check(mjd - self.tai_minus_utc_s[-1] / SECONDS_PER_DAY)
        idx = np.searchsorted(starts_tai, mjd, side="right") - 1
        return self.tai_minus_utc_s[np.clip(idx, 0, None)]

    def _check(self, mjd_utc: np.ndarray) -> None:
        if np.any(mjd_utc < max(self.mjd_utc[0], _MJD_1972)):
            raise ValueError("UTC before 1972-01-01 (no integer leap seconds) is not supported")
        if np.any(mjd_utc > self.expires_mjd_utc):
            _warn_expired(self.source, self.expires_mjd_utc)


def _warn_expired(source: str, expires_mjd: float) -> None:
    warn_once(f"epoch past the expiry (MJD {expires_mjd:.0f} UTC) of the leap-second table {source}: "
              "assuming no leap second after it (UTC may be off by whole seconds; upgrade astropy-iers-data)",
              LeapSecondExpiredWarning)


@functools.lru_cache(maxsize=None)
def warn_once(message: str, category: type[Warning]) -> None:
    """Issue ``message`` once per process (the table fallbacks; ``warn_once.cache_clear()`` re-arms)."""
    warnings.warn(message, category, stacklevel=4)


@functools.lru_cache(maxsize=None)
def leap_second_table() -> LeapSecondTable:
    """The leap-second table bundled in ``astropy-iers-data`` (read once per process)."""
    import astropy_iers_data  # data-only package: file paths, no network

    return LeapSecondTable.from_file(astropy_iers_data.IERS_LEAP_SECOND_FILE)


# --------------------------------------------------------------------------------------------
# Scale conversions on two-part Julian dates
# --------------------------------------------------------------------------------------------
def utc_datetime_to_jd(when_utc: datetime) -> tuple[float, float]:
    """A timezone-aware datetime -> UTC calendar two-part JD ``(2400000.5 + MJD day, day fraction)``."""
    if when_utc.tzinfo is None or when_utc.utcoffset() is None:
        raise ValueError("datetimes must be timezone-aware (e.g. tzinfo=timezone.utc)")
    u = when_utc.astimezone(timezone.utc)
    mjd_day = (u.date() - datetime(1858, 11, 17).date()).days
    frac = (u.hour * 3600 + u.minute * 60 + u.second + u.microsecond * 1e-6) / SECONDS_PER_DAY
    return MJD_ZERO_JD + float(mjd_day), frac


def utc_jd_to_datetime(utc_jd1: float, utc_jd2: float) -> datetime:
    """UTC calendar two-part JD -> timezone-aware datetime (microsecond resolution)."""
    mjd = float(_mjd(np.float64(utc_jd1), np.float64(utc_jd2)))
    day = math.floor(mjd)
    us = round((mjd - day) * SECONDS_PER_DAY * 1e6)
    return datetime(1858, 11, 17, tzinfo=timezone.utc) + timedelta(days=day, microseconds=us)


def utc_jd_to_tai_jd(utc_jd1: Any, utc_jd2: Any, table: LeapSecondTable | None = None):
    """UTC calendar JD -> TAI JD (two parts each, vectorised): ``TAI = UTC + (TAI - UTC)``."""
    a, b = _as_pair(utc_jd1, utc_jd2)
    dat = (table or leap_second_table()).tai_minus_utc_at_utc(_mjd(a, b))
    return a, b + dat / SECONDS_PER_DAY


def tai_jd_to_utc_jd(tai_jd1: Any, tai_jd2: Any, table: LeapSecondTable | None = None):
    """TAI JD -> UTC calendar JD (vectorised); inside a leap second see the module docstring."""
    a, b = _as_pair(tai_jd1, tai_jd2)
    dat = (table or leap_second_table()).tai_minus_utc_at_tai(_mjd(a, b))
    return a, b - dat / SECONDS_PER_DAY


def tai_jd_to_tt_jd(tai_jd1: Any, tai_jd2: Any):
    """TAI JD -> TT JD: ``TT = TAI + 32.184 s``."""
    a, b = _as_pair(tai_jd1, tai_jd2)
    return a, b + TT_MINUS_TAI_S / SECONDS_PER_DAY


def tt_jd_to_tai_jd(tt_jd1: Any, tt_jd2: Any):
    """TT JD -> TAI JD."""
    a, b = _as_pair(tt_jd1, tt_jd2)
    return a, b - TT_MINUS_TAI_S / SECONDS_PER_DAY


def tt_jd_to_tdb_jd(tt_jd1: Any, tt_jd2: Any, ut1_day_fraction: Any = None):
    """TT JD -> TDB JD at the geocentre: ``TDB = TT + erfa.dtdb(TT, ut, 0, 0, 0)``.

    ``ut1_day_fraction`` (UT1 fraction of day) only feeds the topocentric terms, which vanish at
    the geocentre; by default the TT day fraction is used (|TDB - TT| < 1.7 ms, error < 1 ns).
    """
    a, b = _as_pair(tt_jd1, tt_jd2)
    ut = np.mod(b + (a - 0.5), 1.0) if ut1_day_fraction is None else np.asarray(ut1_day_fraction, dtype=float)
    return a, b + erfa.dtdb(a, b, ut, 0.0, 0.0, 0.0) / SECONDS_PER_DAY


# --------------------------------------------------------------------------------------------
# The carrier
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Epochs:
    """Instants as TAI two-part Julian dates, shape () or (M,); derive the other scales on demand.

    Build with :meth:`from_utc_datetime` (a UTC epoch plus SI seconds), :meth:`from_utc_jd` or
    :meth:`from_tt_jd`. The arrays are read-only.
    """

    tai_jd1: np.ndarray
    tai_jd2: np.ndarray

    def __post_init__(self) -> None:
        a, b = _as_pair(self.tai_jd1, self.tai_jd2)
        a.setflags(write=False)
        b.setflags(write=False)
        object.__setattr__(self, "tai_jd1", a)
        object.__setattr__(self, "tai_jd2", b)

    # ----- constructors
    @classmethod
    def from_utc_datetime(cls, epoch_utc: datetime, t_s: Any = 0.0) -> "Epochs":
        """``epoch_utc`` plus ``t_s`` SI seconds (TAI seconds, which step over leap seconds).

        ``t_s`` is elapsed physical time: across an inserted leap second, UTC clock readings
        advance by ``t_s - 1``.
        """
        t = np.asarray(t_s, dtype=float)
        if t.ndim > 1 or not np.all(np.isfinite(t)):
            raise ValueError(f"t_s must be finite seconds, scalar or 1-D, got shape {t.shape}")
        a, b = utc_jd_to_tai_jd(*utc_datetime_to_jd(epoch_utc))
        return cls(np.broadcast_to(a, t.shape), b + t / SECONDS_PER_DAY)

    @classmethod
    def from_utc_jd(cls, utc_jd1: Any, utc_jd2: Any) -> "Epochs":
        """From UTC calendar two-part JDs (see the module docstring for leap-second days)."""
        return cls(*utc_jd_to_tai_jd(utc_jd1, utc_jd2))

    @classmethod
    def from_tt_jd(cls, tt_jd1: Any, tt_jd2: Any) -> "Epochs":
        """From TT two-part JDs."""
        return cls(*tt_jd_to_tai_jd(tt_jd1, tt_jd2))

    # ----- views
    @property
    def shape(self) -> tuple[int, ...]:
        return self.tai_jd1.shape

    @property
    def tai_mjd(self) -> np.ndarray:
        """TAI MJD, days (single float: ~1e-6 s resolution)."""
        return _mjd(self.tai_jd1, self.tai_jd2)

    def tt_jd(self) -> tuple[np.ndarray, np.ndarray]:
        """TT two-part JD."""
        return tai_jd_to_tt_jd(self.tai_jd1, self.tai_jd2)

    def tdb_jd(self) -> tuple[np.ndarray, np.ndarray]:
        """TDB two-part JD (geocentric; see :func:`tt_jd_to_tdb_jd`)."""
        return tt_jd_to_tdb_jd(*self.tt_jd())

    def utc_jd(self) -> tuple[np.ndarray, np.ndarray]:
        """UTC calendar two-part JD."""
        return tai_jd_to_utc_jd(self.tai_jd1, self.tai_jd2)

    def tai_minus_utc_s(self) -> np.ndarray:
        """TAI - UTC at these instants, s."""
        return leap_second_table().tai_minus_utc_at_tai(self.tai_mjd)

    def tt_minus_utc_s(self) -> np.ndarray:
        """TT - UTC at these instants, s (69.184 s since 2017-01-01)."""
        return self.tai_minus_utc_s() + TT_MINUS_TAI_S

    def seconds_since(self, other: "Epochs") -> np.ndarray:
        """SI seconds from ``other`` (scalar) to these instants."""
        return ((self.tai_jd1 - other.tai_jd1) + (self.tai_jd2 - other.tai_jd2)) * SECONDS_PER_DAY

    def utc_datetimes(self) -> list[datetime]:
        """The instants as UTC datetimes (a list, one per epoch; microsecond resolution)."""
        a, b = self.utc_jd()
        return [utc_jd_to_datetime(x, y) for x, y in zip(np.atleast_1d(a), np.atleast_1d(b), strict=True)]
