"""Exact UTC epochs for the data formats: an integer day and integer nanoseconds of that UTC day.

:class:`UtcEpoch` is what every reader returns and every writer prints. It is exact (no float
between the file's digits and the object, down to 1 ns) and it can hold a leap second
(``23:59:60.5`` on a day that has one). Files in TAI, TT or GPS time are converted to UTC with
integer arithmetic: TT = TAI + 32.184 s and GPS = TAI - 19 s exactly, and TAI - UTC is the whole
number of leap seconds that ERFA's built-in table (``erfa.dat``, pyerfa) gives for the UTC day.
UTC before 1972 (fractional "rubber second" offsets) is refused.

The ERFA table ends with the leap second of 2016-12-31 (none has been announced since); ERFA
calls later years "dubious" and keeps the last offset (37 s), which is what we use.
"""
from __future__ import annotations

import re
import warnings
from dataclasses import dataclass
from datetime import datetime, timezone
from functools import lru_cache

from hpgm_ros.fileio import safe_text

__all__ = ["UtcEpoch", "TIME_SYSTEMS", "parse_epoch", "epoch_of", "tai_minus_utc_s", "NS_PER_DAY", "NS_PER_S"]

NS_PER_S = 1_000_000_000
NS_PER_DAY = 86_400 * NS_PER_S
#: MJD of 1972-01-01, the first day of integer TAI - UTC.
MJD_1972 = 41317
#: MJD of the Unix epoch 1970-01-01.
MJD_UNIX = 40587
#: Offsets of the time systems we read from TAI, ns (TT = TAI + 32.184 s, GPS = TAI - 19 s).
TIME_SYSTEMS = {"UTC": None, "TAI": 0, "TT": 32_184_000_000, "GPS": -19 * NS_PER_S}

# CCSDS 301.0 ASCII time code A (calendar) or B (day of year); 'Z' allowed; up to any digits.
_CAL = re.compile(r"(\d{4})-(\d{2})-(\d{2})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?Z?", re.ASCII)
_DOY = re.compile(r"(\d{4})-(\d{3})T(\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?Z?", re.ASCII)


def _mjd_from_ymd(y: int, m: int, d: int) -> int:
    """MJD of a Gregorian calendar date (proleptic), integer (Fliegel & Van Flandern)."""
    a = (14 - m) // 12
    yy = y + 4800 - a
    mm = m + 12 * a - 3
    jdn = d + (153 * mm + 2) // 5 + 365 * yy + yy // 4 - yy // 100 + yy // 400 - 32045
    return jdn - 2400001


def _ymd_from_mjd(mjd: int) -> tuple[int, int, int]:
    """Gregorian (year, month, day) of an integer MJD."""
    a = mjd + 2400001 + 32044
    b = (4 * a + 3) // 146097
    c = a - 146097 * b // 4
    d = (4 * c + 3) // 1461
    e = c - 1461 * d // 4
    m = (5 * e + 2) // 153
    day = e - (153 * m + 2) // 5 + 1
    month = m + 3 - 12 * (m // 10)
    year = 100 * b + d - 4800 + m // 10
    return year, month, day


@lru_cache(maxsize=4096)
def tai_minus_utc_s(mjd: int) -> int:
    """TAI - UTC, whole seconds, at 0h UTC of day ``mjd`` (ERFA's leap-second table; mjd >= 1972)."""
    if mjd < MJD_1972:
        raise ValueError("UTC before 1972-01-01 has fractional TAI - UTC offsets; not supported")
    import erfa  # pyerfa; imported here so importing the formats package stays cheap

    y, m, d = _ymd_from_mjd(mjd)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "dubious year": after the table's last entry, see module doc
        dat = float(erfa.dat(y, m, d, 0.0))
    out = int(round(dat))
    if abs(dat - out) > 1e-9:
        raise ValueError(f"TAI - UTC = {dat} s is not a whole number on MJD {mjd}")
    return out


def _day_length_ns(mjd: int) -> int:
    """Length of UTC day ``mjd`` in ns: 86400 s, or 86401 s on a day ending with a leap second."""
    return NS_PER_DAY + (tai_minus_utc_s(mjd + 1) - tai_minus_utc_s(mjd)) * NS_PER_S


def _fraction_ns(digits: str | None) -> int:
    """Nanoseconds of a decimal fraction of a second, rounded half-up to 1 ns."""
    if not digits:
        return 0
    if len(digits) <= 9:
        return int(digits.ljust(9, "0"))
    ns = int(digits[:9])
    return ns + (1 if digits[9] >= "5" else 0)


@dataclass(frozen=True, order=True)
class UtcEpoch:
    """A UTC instant: ``mjd`` (integer UTC day) and ``ns`` (nanoseconds since 0h UTC of it).

    ``0 <= ns < 86400e9`` (``< 86401e9`` on a day ending with a leap second). Ordering and equality
    are exact. Differences (:meth:`seconds_since`) count SI seconds, leap seconds included.
    """

    mjd: int
    ns: int

    def __post_init__(self) -> None:
        if not isinstance(self.mjd, int) or not isinstance(self.ns, int) or isinstance(self.mjd, bool):
            raise ValueError(f"UtcEpoch needs integers, got mjd={self.mjd!r}, ns={self.ns!r}")
        if self.mjd < MJD_1972:
            raise ValueError("UTC before 1972-01-01 is not supported (fractional TAI - UTC)")
        if self.mjd > 2_973_483:  # 9999-12-31
            raise ValueError(f"UtcEpoch.mjd = {self.mjd} is after 9999-12-31")
        if not 0 <= self.ns < _day_length_ns(self.mjd):
            raise ValueError(f"UtcEpoch.ns = {self.ns} is outside UTC day {self.iso_date()}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_calendar(cls, year: int, month: int, day: int, hour: int = 0, minute: int = 0,
                      second: int = 0, ns: int = 0) -> "UtcEpoch":
        """From a UTC calendar date and time (``second`` may be 60 on a leap-second day)."""
        if not (1 <= month <= 12 and 1 <= day <= 31 and 0 <= hour <= 23 and 0 <= minute <= 59
                and 0 <= second <= 60 and 0 <= ns < NS_PER_S):
            raise ValueError(f"invalid UTC date/time {year}-{month}-{day} {hour}:{minute}:{second} +{ns} ns")
        mjd = _mjd_from_ymd(year, month, day)
        if _ymd_from_mjd(mjd) != (year, month, day):
            raise ValueError(f"no such date {year:04d}-{month:02d}-{day:02d}")
        if second == 60 and not (hour == 23 and minute == 59):
            raise ValueError("a leap second can only be 23:59:60")
        return cls(mjd, ((hour * 60 + minute) * 60 + second) * NS_PER_S + ns)

    @classmethod
    def from_tai_ns(cls, tai_ns: int) -> "UtcEpoch":
        """From TAI nanoseconds since MJD 0 (0h TAI of 1858-11-17): the inverse of :attr:`tai_ns`."""
        mjd = tai_ns // NS_PER_DAY
        for _ in range(3):  # the UTC day starts 10..37 s after the TAI day of the same number
            if mjd >= MJD_1972 and tai_ns < cls._day_start_tai_ns(mjd):
                mjd -= 1
            elif tai_ns >= cls._day_start_tai_ns(mjd + 1):
                mjd += 1
            else:
                break
        return cls(int(mjd), int(tai_ns - cls._day_start_tai_ns(mjd)))

    @classmethod
    def from_datetime(cls, when: datetime) -> "UtcEpoch":
        """From a timezone-aware datetime (converted to UTC; microsecond resolution)."""
        if when.tzinfo is None:
            raise ValueError("need a timezone-aware datetime")
        u = when.astimezone(timezone.utc)
        return cls.from_calendar(u.year, u.month, u.day, u.hour, u.minute, u.second, u.microsecond * 1000)

    @classmethod
    def from_unix_ns(cls, unix_ns: int) -> "UtcEpoch":
        """From POSIX nanoseconds (86400 s per day, leap seconds not counted, as ``time.time_ns``)."""
        day, ns = divmod(int(unix_ns), NS_PER_DAY)
        return cls(MJD_UNIX + day, ns)

    # ------------------------------------------------------------------ views
    @staticmethod
    def _day_start_tai_ns(mjd: int) -> int:
        return mjd * NS_PER_DAY + tai_minus_utc_s(mjd) * NS_PER_S

    @property
    def tai_ns(self) -> int:
        """TAI nanoseconds since MJD 0 TAI (an exact integer)."""
        return self._day_start_tai_ns(self.mjd) + self.ns

    def seconds_since(self, other: "UtcEpoch") -> float:
        """Elapsed SI seconds from ``other`` to ``self`` (leap seconds counted), float."""
        return (self.tai_ns - other.tai_ns) / NS_PER_S

    def plus_seconds(self, dt_s: float) -> "UtcEpoch":
        """The instant ``dt_s`` SI seconds later (rounded to 1 ns)."""
        return UtcEpoch.from_tai_ns(self.tai_ns + int(round(dt_s * NS_PER_S)))

    def calendar(self) -> tuple[int, int, int, int, int, int, int]:
        """(year, month, day, hour, minute, second, ns); second == 60 during a leap second."""
        y, m, d = _ymd_from_mjd(self.mjd)
        s, ns = divmod(self.ns, NS_PER_S)
        if s >= 86400:  # the leap second
            return y, m, d, 23, 59, 60, ns
        return y, m, d, s // 3600, (s // 60) % 60, s % 60, ns

    def iso_date(self) -> str:
        y, m, d = _ymd_from_mjd(self.mjd)
        return f"{y:04d}-{m:02d}-{d:02d}"

    def iso(self, decimals: int = 9) -> str:
        """``YYYY-MM-DDThh:mm:ss.fff`` (CCSDS ASCII time code A, UTC, no 'Z'); ``decimals`` 0..9,
        truncated (not rounded, so a time never moves to the next second)."""
        if not 0 <= decimals <= 9:
            raise ValueError(f"decimals must be in 0..9, got {decimals}")
        y, mo, d, h, mi, s, ns = self.calendar()
        text = f"{y:04d}-{mo:02d}-{d:02d}T{h:02d}:{mi:02d}:{s:02d}"
        if decimals:
            text += "." + f"{ns:09d}"[:decimals]
        return text

    def to_datetime(self, *, leap_second: str = "raise") -> datetime:
        """Aware UTC datetime, truncated to 1 us.

        A leap second (23:59:60.x) cannot be held by ``datetime``: ``leap_second="raise"`` (default)
        refuses it with ValueError; ``"floor"`` gives the last representable instant before it,
        23:59:59.999999 (at most 1 s + 1 us earlier: the floor of a frame epoch, whose observations
        then count their SI seconds from that instant, exactly).
        """
        if leap_second not in ("raise", "floor"):
            raise ValueError(f"leap_second must be 'raise' or 'floor', got {leap_second!r}")
        y, mo, d, h, mi, s, ns = self.calendar()
        if s == 60:
            if leap_second == "raise":
                raise ValueError(f"{self.iso()} is a leap second; datetime cannot represent it")
            return datetime(y, mo, d, h, mi, 59, 999999, tzinfo=timezone.utc)
        return datetime(y, mo, d, h, mi, s, ns // 1000, tzinfo=timezone.utc)

    def jd_utc(self) -> tuple[float, float]:
        """ERFA's two-part quasi-JD of this UTC instant (jd1 = MJD + 2400000.5, jd2 = day fraction,
        the fraction of a leap-second day being of 86401 s, as ``erfa.dtf2d`` gives)."""
        return self.mjd + 2400000.5, self.ns / _day_length_ns(self.mjd)

    def __str__(self) -> str:
        return self.iso() + "Z"


def parse_epoch(text: str, time_system: str = "UTC") -> UtcEpoch:
    """A CCSDS / ISO 8601 epoch in ``time_system`` (UTC, TAI, TT, GPS) -> :class:`UtcEpoch`.

    Accepts ``YYYY-MM-DDThh:mm:ss[.f...][Z]`` and ``YYYY-DDDThh:mm:ss[.f...][Z]`` (day of year);
    fractions beyond 1 ns are rounded to 1 ns. Raises ValueError with the reason.
    """
    s = text.strip()
    system = time_system.strip().upper()
    if system not in TIME_SYSTEMS:
        raise ValueError(f"time system {safe_text(time_system)} is not one of {sorted(TIME_SYSTEMS)}")
    m = _CAL.fullmatch(s)
    if m:
        y, mo, d, h, mi, sec = (int(g) for g in m.groups()[:6])
        frac = m.group(7)
        if not (1 <= mo <= 12):
            raise ValueError(f"month {mo} out of range in {safe_text(text)}")
        mjd = _mjd_from_ymd(y, mo, d)
        if _ymd_from_mjd(mjd) != (y, mo, d):
            raise ValueError(f"no such date in {safe_text(text)}")
    else:
        m = _DOY.fullmatch(s)
        if not m:
            raise ValueError(f"{safe_text(text)} is not a CCSDS epoch (YYYY-MM-DDThh:mm:ss[.f] or YYYY-DDDThh:mm:ss[.f])")
        y, doy, h, mi, sec = (int(g) for g in m.groups()[:5])
        frac = m.group(6)
        mjd = _mjd_from_ymd(y, 1, 1) + doy - 1
        if not 1 <= doy <= _mjd_from_ymd(y + 1, 1, 1) - _mjd_from_ymd(y, 1, 1):
            raise ValueError(f"day of year {doy} out of range in {safe_text(text)}")
    if not (h <= 23 and mi <= 59 and sec <= 60):
        raise ValueError(f"time of day out of range in {safe_text(text)}")
    if mjd < MJD_1972 or mjd > 2_973_483:
        raise ValueError(f"{safe_text(text)} is outside 1972-01-01 .. 9999-12-31")
    ns_of_day = ((h * 60 + mi) * 60 + sec) * NS_PER_S + _fraction_ns(frac)
    offset = TIME_SYSTEMS[system]
    if offset is None:  # UTC: the digits are the instant
        if sec == 60 and not (h == 23 and mi == 59):
            raise ValueError(f"a leap second can only be 23:59:60, got {safe_text(text)}")
        if ns_of_day >= _day_length_ns(mjd):
            if sec == 60:
                raise ValueError(f"{safe_text(text)}: no leap second at the end of that UTC day")
            # a fraction rounded up to the next day (59.9999999995 s): carry
            return UtcEpoch.from_tai_ns(UtcEpoch._day_start_tai_ns(mjd) + ns_of_day)
        return UtcEpoch(mjd, ns_of_day)
    if sec == 60:
        raise ValueError(f"{system} has no leap seconds: {safe_text(text)}")
    # A uniform scale: its calendar counts 86400 s per day. TAI ns since MJD 0 TAI:
    tai_ns = mjd * NS_PER_DAY + ns_of_day - offset
    if tai_ns < UtcEpoch._day_start_tai_ns(MJD_1972):
        raise ValueError(f"{safe_text(text)} ({system}) is before 1972-01-01 UTC")
    return UtcEpoch.from_tai_ns(tai_ns)


def epoch_of(value) -> UtcEpoch:
    """A :class:`UtcEpoch` from a UtcEpoch, an aware datetime or a UTC ISO string."""
    if isinstance(value, UtcEpoch):
        return value
    if isinstance(value, datetime):
        return UtcEpoch.from_datetime(value)
    if isinstance(value, str):
        return parse_epoch(value, "UTC")
    raise ValueError(f"need a UtcEpoch, an aware datetime or a UTC ISO string, got {type(value).__name__}")

