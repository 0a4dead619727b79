"""Station tables: a name (TDM ``PARTICIPANT_1``, ADES ``stn``) -> geodetic WGS-84 :class:`Site`.

* :func:`load_sites` reads the user's table, a JSON or YAML object
  ``{"NAME": {"lat_deg": .., "lon_deg": .., "h_m": ..}, ...}`` (geodetic latitude, longitude east,
  height above the WGS-84 ellipsoid in m).
* :data:`MPC_SITES` holds the Minor Planet Center observatory codes (the whole packaged MPC list,
  :mod:`hpgm_ros.formats.obscodes`). Their positions are the MPC's own parallax constants (east
  longitude deg, rho cos phi', rho sin phi' in Earth equatorial radii) from the MPC list of
  observatory codes (https://minorplanetcenter.net/iau/lists/ObsCodes.html), turned into geodetic
  latitude and height on WGS-84 by :func:`geodetic_from_parallax`.
* :func:`site_table` merges them: the user's entries win over the built-in ones.
* :func:`site_lookup` is what the readers use: the user's table, then the file's own position of
  the station (a TDM ``COMMENT SITE``, an ADES observer position), then the observatory codes
  (the packaged MPC list, or the list given with ``obscodes``). The file's own site wins over a
  built-in code of the same name because it is the more specific statement (the file says where
  *these* observations were made; a code table is a generic directory that may be older or name
  another telescope), and the user's table wins over both because it is an explicit choice for
  this run.
"""
from __future__ import annotations

import json
import pathlib
from typing import Mapping

from hpgm_ros.astro.frames import Site
from hpgm_ros.fileio import load_yaml_no_aliases, safe_text
from hpgm_ros.formats.obscodes import ObsCodes, builtin_obscodes, geodetic_from_parallax

__all__ = ["MPC_PARALLAX", "MPC_SITES", "geodetic_from_parallax", "load_sites", "site_table", "site_lookup",
           "sites_from_mapping", "parse_site_table"]

#: A few MPC codes -> (east longitude deg, rho cos phi', rho sin phi', name), as the MPC list prints them
#: (kept as a hand check of the packaged table: test_formats compares them).
MPC_PARALLAX: dict[str, tuple[float, float, float, str]] = {
    "568": (204.5278, 0.94171, +0.33725, "Maunakea"),
    "F51": (203.74409, 0.936241, +0.351543, "Pan-STARRS 1, Haleakala"),
    "G96": (249.21128, 0.845107, +0.533611, "Mt. Lemmon Survey"),
    "703": (249.26736, 0.845311, +0.533211, "Catalina Sky Survey"),  # the packaged list (older lists: 0.845315, +0.533213)
    "704": (253.34093, 0.831869, +0.553542, "Lincoln Laboratory ETS, New Mexico"),
    "I41": (243.14022, 0.836322, +0.546875, "Palomar Mountain--ZTF"),
}


#: The built-in MPC observatories as geodetic sites: the whole packaged MPC list
#: (:func:`hpgm_ros.formats.obscodes.builtin_obscodes`, 2683 codes with a ground position),
#: which includes the codes of :data:`MPC_PARALLAX` with the same constants.
MPC_SITES: ObsCodes = builtin_obscodes()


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


def site_lookup(user=None, obscodes=None):
    """A function ``lookup(name, file_site=None) -> (Site, None) | (None, (reason, detail))``.

    Order: ``user`` (a mapping name -> Site/dict or a JSON/YAML path), then ``file_site`` (the
    station's position as the file itself gives it), then ``obscodes`` (mapping code -> Site,
    default :data:`MPC_SITES`; it replaces the packaged list when given). A code the list knows
    without coordinates (its ``no_site``) is refused by name (``no_fixed_site``), any other missing
    name as ``unknown_station``.
    """
    users = site_table(user, builtin=False) if user is not None else {}
    codes = MPC_SITES if obscodes is None else obscodes
    no_site = getattr(codes, "no_site", {})

    def lookup(name: str, file_site: Site | None = None):
        if name in users:
            return users[name], None
        if file_site is not None:
            return file_site, None
        site = codes.get(name)
        if site is not None:
            return site, None
        if name in no_site:
            return None, ("no_fixed_site", f"observatory code {name} ({no_site[name]}) has no fixed coordinates in "
                          "the MPC list (space-based, roving or geocentric): not a ground site")
        return None, ("unknown_station", f"station {name[:40]!r} is in no site table (neither --sites nor the "
                      "observatory codes) and the file gives no position for it")

    return lookup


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
