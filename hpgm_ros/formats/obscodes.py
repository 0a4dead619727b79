"""The Minor Planet Center's list of observatory codes: code -> geodetic WGS-84 :class:`Site`.

The MPC list (https://minorplanetcenter.net/iau/lists/ObsCodes.html) gives, for each three-character
code, the east longitude (deg) and the parallax constants rho cos phi' and rho sin phi' (the
geocentric distance times the cosine / sine of the geocentric latitude, in units of the Earth's
equatorial radius), in fixed columns::

    Code  Long.   cos      sin    Name
    F51 203.744090.936241+0.351543Pan-STARRS 1, Haleakala

columns 1-3 the code, 5-13 the longitude, 14-21 rho cos phi', 22-30 rho sin phi' (sign included),
31- the name. The fields may run together (``2.231000.659891+0.748875``): they are cut by column,
never split on blanks. A code whose three fields are blank (space telescopes such as 250 Hubble,
roving observers 247/270) or the geocentre (500, all zero) has no fixed place on the ground: it is
*known* (:attr:`ObsCodes.no_site`) and an observation from it is refused by name.

:func:`builtin_obscodes` is the copy packaged with hpgm_ros (``hpgm_ros/data/ObsCodes.htm``, its
provenance in ``hpgm_ros/data/README.md``); :func:`load_obscodes` reads a newer list (the HTML page
as the MPC serves it, or the same lines as plain text). Parallax constants become geodetic latitude
and height by :func:`geodetic_from_parallax` (WGS-84, a = 6378.137 km).
"""
from __future__ import annotations

import math
import os
import pathlib
import stat
from functools import lru_cache

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import Site
from hpgm_ros.formats.records import parse_real

__all__ = ["ObsCodes", "builtin_obscodes", "load_obscodes", "parse_obscodes", "geodetic_from_parallax",
           "geodetic_from_ecef", "BUILTIN_PATH", "MAX_OBSCODES_BYTES"]

#: The packaged MPC list (verbatim copy; provenance beside it).
BUILTIN_PATH = pathlib.Path(__file__).resolve().parents[1] / "data" / "ObsCodes.htm"
#: Largest observatory-code file read (the 2025 list is ~150 kB; 2712 codes).
MAX_OBSCODES_BYTES = 4 * 1024 * 1024
#: Parallax constants outside this range of rho are not a ground site (rho = 1 at the equator's sea level).
_RHO_RANGE = (0.99, 1.002)


def geodetic_from_parallax(lon_deg: float, rho_cos: float, rho_sin: float, *,
                           a_km: float = EARTH_MOON.earth_radius_km,
                           f: float = EARTH_MOON.earth_flattening) -> Site:
    """Geodetic WGS-84 site from MPC parallax constants (in units of the equatorial radius ``a_km``).

    The geocentric point is (a rho cos phi' cos lon, a rho cos phi' sin lon, a rho sin phi'); see
    :func:`geodetic_from_ecef`.
    """
    lon = math.radians(lon_deg)
    p = a_km * rho_cos
    return geodetic_from_ecef(p * math.cos(lon), p * math.sin(lon), a_km * rho_sin, a_km=a_km, f=f,
                              lon_deg=lon_deg)


def geodetic_from_ecef(x_km: float, y_km: float, z_km: float, *, a_km: float = EARTH_MOON.earth_radius_km,
                       f: float = EARTH_MOON.earth_flattening, lon_deg: float | None = None) -> Site:
    """Geodetic WGS-84 site of an Earth-fixed (ITRF) point, km.

    Latitude and height by fixed-point iteration on the ellipsoid normal (converges to < 1e-14 rad
    in a few steps for points near the surface). ``lon_deg`` (if given) is kept as the longitude
    instead of atan2(y, x), so a table's longitude is not rounded through a cosine.
    """
    p = math.hypot(x_km, y_km)  # distance from the rotation axis, km
    z = z_km
    e2 = f * (2.0 - f)
    lat = math.atan2(z, p * (1.0 - e2))
    h = 0.0
    for _ in range(20):
        sin_lat = math.sin(lat)
        n = a_km / math.sqrt(1.0 - e2 * sin_lat ** 2)
        # height along the normal; the form with sin(lat) holds near the poles too
        h = p / math.cos(lat) - n if abs(lat) < math.radians(45.0) else z / sin_lat - n * (1.0 - e2)
        new = math.atan2(z, p * (1.0 - e2 * n / (n + h)))
        if abs(new - lat) < 1e-14:
            lat = new
            break
        lat = new
    lon = math.degrees(math.atan2(y_km, x_km)) if lon_deg is None else lon_deg
    lon = lon - 360.0 if lon >= 180.0 else lon
    return Site(math.degrees(lat), lon, h * 1000.0)


class ObsCodes(dict):
    """``{code: Site}`` of the codes with a fixed ground position, plus what else the list knows.

    Attributes
    ----------
    names : dict
        code -> observatory name, for every code of the list (with or without a site).
    no_site : dict
        code -> name of the codes that have no fixed ground position (space-based, roving,
        geocentric): an observation from one of them is refused by name, not as unknown.
    source : str
        Where the table came from.
    """

    def __init__(self, sites=(), *, names=None, no_site=None, source: str = ""):
        super().__init__(sites)
        self.names = dict(names or {})
        self.no_site = dict(no_site or {})
        self.source = source

    def copy(self) -> "ObsCodes":
        return ObsCodes(self, names=self.names, no_site=self.no_site, source=self.source)


def parse_obscodes(text: str, source: str = "<string>") -> ObsCodes:
    """Parse the MPC list (HTML page or plain text) -> :class:`ObsCodes`; ValueError naming the line.

    Lines before the ``Code  Long.`` heading and HTML markup lines are skipped; every other
    non-blank line must be a code line.
    """
    sites, names, no_site = {}, {}, {}
    started = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.rstrip("\r\n")
        stripped = line.strip()
        if not stripped:
            continue
        if not started:
            if stripped.startswith("Code") and "Long." in stripped:
                started = True
            continue
        if stripped.startswith("<"):
            if stripped.lower().startswith("</pre"):
                break
            continue
        code = line[:3]
        if len(code) != 3 or not all(c.isascii() and (c.isalnum()) for c in code) or (len(line) > 3 and line[3] != " "):
            raise ValueError(f"{source}:{lineno}: not an observatory-code line: {line[:60]!r}")
        name = line[30:].strip().replace("&amp;", "&")
        if code in names:
            raise ValueError(f"{source}:{lineno}: observatory code {code} appears twice")
        names[code] = name
        fields = (line[4:13], line[13:21], line[21:30])
        if not any(f.strip() for f in fields):
            no_site[code] = name
            continue
        try:
            lon, rc, rs = (parse_real(f) for f in fields)  # ASCII decimals only (float() reads other digits too)
        except ValueError:
            raise ValueError(f"{source}:{lineno}: code {code}: longitude / parallax constants "
                             f"{line[4:30]!r} are not numbers") from None
        if not all(math.isfinite(v) for v in (lon, rc, rs)) or not 0.0 <= lon < 360.0:
            raise ValueError(f"{source}:{lineno}: code {code}: longitude {lon} outside [0, 360)")
        rho = math.hypot(rc, rs)
        if rho == 0.0:
            no_site[code] = name  # 500 Geocentric
            continue
        if not _RHO_RANGE[0] <= rho <= _RHO_RANGE[1]:
            raise ValueError(f"{source}:{lineno}: code {code}: rho = {rho:.6f} Earth radii is not on the ground")
        sites[code] = geodetic_from_parallax(lon, rc, rs)
    if not names:
        raise ValueError(f"{source}: no observatory code found (expected the MPC 'Code  Long.   cos      sin    "
                         "Name' list)")
    return ObsCodes(sites, names=names, no_site=no_site, source=source)


def load_obscodes(path) -> ObsCodes:
    """Read an MPC observatory-code list from a file (HTML or text, at most :data:`MAX_OBSCODES_BYTES`)."""
    p = pathlib.Path(path)
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))  # a FIFO must not block the open
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ValueError(f"{p}: not a regular file")
        chunks, size = [], 0
        while size <= MAX_OBSCODES_BYTES:
            chunk = os.read(fd, MAX_OBSCODES_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        data = b"".join(chunks)
    finally:
        os.close(fd)
    if len(data) > MAX_OBSCODES_BYTES:
        raise ValueError(f"{p}: larger than {MAX_OBSCODES_BYTES} bytes: not an observatory-code list")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = data.decode("latin-1")  # older copies of the list are Latin-1 (observatory names)
    return parse_obscodes(text, str(p))


@lru_cache(maxsize=1)
def _builtin() -> ObsCodes:
    return load_obscodes(BUILTIN_PATH)


def builtin_obscodes() -> ObsCodes:
    """The packaged MPC list (a fresh copy: callers may extend it)."""
    return _builtin().copy()
