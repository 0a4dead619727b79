"""Station tables: a name (TDM ``PARTICIPANT_1``, ADES ``stn``) -> geodetic WGS-84 :class:`Site`.

* :func:`load_sites` reads the user's table, a JSON or YAML object
  ``{"NAME": {"lat_deg": .., "lon_deg": .., "h_m": ..}, ...}`` (geodetic latitude, longitude east,
  height above the WGS-84 ellipsoid in m).
* :data:`MPC_SITES` holds a few Minor Planet Center observatory codes. Their positions are the
  MPC's own parallax constants (east longitude deg, rho cos phi', rho sin phi' in Earth equatorial
  radii) from the MPC list of observatory codes (https://minorplanetcenter.net/iau/lists/ObsCodes.html),
  turned into geodetic latitude and height on WGS-84 by :func:`geodetic_from_parallax`.
* :func:`site_table` merges them: the user's entries win over the built-in ones.
"""
from __future__ import annotations

import json
import math
import pathlib
from typing import Mapping

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import Site
from hpgm_ros.fileio import load_yaml_no_aliases, safe_text

__all__ = ["MPC_PARALLAX", "MPC_SITES", "geodetic_from_parallax", "load_sites", "site_table", "sites_from_mapping",
           "parse_site_table"]

#: MPC code -> (east longitude deg, rho cos phi', rho sin phi', name), as the MPC list prints them.
MPC_PARALLAX: dict[str, tuple[float, float, float, str]] = {
    "568": (204.5278, 0.94171, +0.33725, "Maunakea"),
    "F51": (203.74409, 0.936241, +0.351543, "Pan-STARRS 1, Haleakala"),
    "G96": (249.21128, 0.845107, +0.533611, "Mt. Lemmon Survey"),
    "703": (249.26736, 0.845315, +0.533213, "Catalina Sky Survey"),
    "704": (253.34093, 0.831869, +0.553542, "Lincoln Laboratory ETS, New Mexico"),
    "I41": (243.14022, 0.836322, +0.546875, "Palomar Mountain--ZTF"),
}


def geodetic_from_parallax(lon_deg: float, rho_cos: float, rho_sin: float, *,
                           a_km: float = EARTH_MOON.earth_radius_km,
                           f: float = EARTH_MOON.earth_flattening) -> Site:
    """Geodetic WGS-84 site from MPC parallax constants (in units of the equatorial radius ``a_km``).

    The geocentric point is (a rho cos phi' cos lon, a rho cos phi' sin lon, a rho sin phi');
    latitude and height follow by fixed-point iteration on the ellipsoid normal (converges to
    < 1e-12 rad in a few steps for points near the surface).
    """
    p = a_km * rho_cos  # distance from the rotation axis, km
    z = a_km * rho_sin
    e2 = f * (2.0 - f)
    lat = math.atan2(z, p * (1.0 - e2))
    h = 0.0
    for _ in range(20):
        n = a_km / math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - n
        new = math.atan2(z, p * (1.0 - e2 * n / (n + h)))
        if abs(new - lat) < 1e-14:
            lat = new
            break
        lat = new
    lon = lon_deg - 360.0 if lon_deg >= 180.0 else lon_deg
    return Site(math.degrees(lat), lon, h * 1000.0)


#: The built-in MPC observatories as geodetic sites.
MPC_SITES: dict[str, Site] = {code: geodetic_from_parallax(lon, c, s) for code, (lon, c, s, _) in MPC_PARALLAX.items()}


def sites_from_mapping(data: Mapping, source: str = "site table") -> dict[str, Site]:
    """``{name: {lat_deg, lon_deg, h_m}}`` -> ``{name: Site}``; ValueError naming the bad entry."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{source}: need an object mapping station names to {{lat_deg, lon_deg, h_m}}")
    out = {}
    for name, entry in data.items():
        if not isinstance(name, str) or not name.strip():
            raise ValueError(f"{source}: station names must be non-empty strings, got {safe_text(name)}")
        if not isinstance(entry, Mapping) or not {"lat_deg", "lon_deg"} <= set(entry):
            raise ValueError(f"{source}: station {safe_text(name)} needs lat_deg and lon_deg (and h_m), got "
                             f"{safe_text(entry)}")
        extra = set(entry) - {"lat_deg", "lon_deg", "h_m", "name", "comment"}
        if extra:
            raise ValueError(f"{source}: station {safe_text(name)} has unknown keys {safe_text(sorted(map(str, extra)))}")
        try:
            out[name.strip()] = Site(entry["lat_deg"], entry["lon_deg"], entry.get("h_m", 0.0))
        except ValueError as exc:
            raise ValueError(f"{source}: station {safe_text(name)}: {safe_text(str(exc), 200, quote=False)}") from None
    return out


#: Largest site table file read, bytes (a table of thousands of stations is far smaller).
MAX_SITE_TABLE_BYTES = 4 * 1024 * 1024


def load_sites(path, *, max_bytes: int = MAX_SITE_TABLE_BYTES) -> dict[str, Site]:
    """Read a site table from a JSON file (``.json``) or a YAML file (anything else).

    The file must be a regular file of at most ``max_bytes`` (:func:`hpgm_ros.fileio.read_text_capped`:
    ``OSError`` otherwise); YAML anchors and aliases are refused (ValueError), and messages show
    entries bounded (:func:`hpgm_ros.fileio.safe_text`).
    """
    from hpgm_ros.fileio import read_text_capped

    p = pathlib.Path(path)
    source = safe_text(str(p), 200, quote=False)
    try:
        text = read_text_capped(p, max_bytes)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{source}: not UTF-8 text: {exc}") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    if p.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{source}: not JSON: {exc}") from None
    else:
        data = load_yaml_no_aliases(text, source)
    return sites_from_mapping(data, source)


def site_table(user=None, *, builtin: bool = True) -> dict[str, Site]:
    """Built-in MPC sites (if ``builtin``) overlaid with ``user`` (a mapping name -> Site or dict,
    or a path to a JSON/YAML table)."""
    out = dict(MPC_SITES) if builtin else {}
    if user is None:
        return out
    if isinstance(user, (str, pathlib.Path)):
        out.update(load_sites(user))
    else:
        out.update({k: v for k, v in user.items() if isinstance(v, Site)})
        out.update(sites_from_mapping({k: v for k, v in user.items() if not isinstance(v, Site)}))
    return out


def parse_site_table(text) -> tuple[dict[str, Site], dict[str, str]]:
    """The ``catalog`` node's ``sites`` parameter: JSON or YAML text (or a parsed mapping) ->
    ``(sites, frame_ids)``.

    Each entry ``name: {lat_deg, lon_deg, h_m[, frame_id]}`` (as :func:`sites_from_mapping`, plus
    the ``frame_id`` of the site's ENU frame, default ``<name>_enu``) or ``name: [lat_deg,
    lon_deg, h_m]``.  Raises ValueError on anything else (an empty table too).
    """
    data = text
    if isinstance(text, str):
        try:
            data = json.loads(text)
        except json.JSONDecodeError:
            data = load_yaml_no_aliases(text, "site table (neither JSON nor YAML without aliases)")
    if not isinstance(data, Mapping) or not data:
        raise ValueError("site table must be a non-empty mapping name -> {lat_deg, lon_deg, h_m}")
    entries, frames = {}, {}
    for name, entry in data.items():
        if isinstance(entry, (list, tuple)):
            if len(entry) not in (2, 3):
                raise ValueError(f"site table: station {safe_text(name)}: expected [lat_deg, lon_deg, h_m], got "
                                 f"{safe_text(entry)}")
            entry = dict(zip(("lat_deg", "lon_deg", "h_m"), entry))
        elif isinstance(entry, Mapping):
            entry = dict(entry)
        else:
            raise ValueError(f"site table: station {safe_text(name)} needs {{lat_deg, lon_deg, h_m}}, got "
                             f"{safe_text(entry)}")
        frames[str(name).strip() if isinstance(name, str) else name] = str(entry.pop("frame_id", "") or f"{name}_enu")
        entries[name] = entry
    return sites_from_mapping(entries), frames
