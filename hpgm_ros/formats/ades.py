"""MPC Astrometry Data Exchange Standard (ADES, version 2017/2022) optical astrometry: read PSV and XML.

Fields we use, per observation (``optical`` record):

* ``obsTime`` (UTC, ISO 8601, ``Z``): the epoch (mid-exposure).
* ``ra``, ``dec`` (deg): astrometric topocentric right ascension and declination, ICRF
  (``frame = "ICRF"`` on the observation).
* ``rmsRA``, ``rmsDec`` (arcsec): one-sigma random uncertainty. **ADES ``rmsRA`` is the
  uncertainty of RA cos(dec)** (an arc on the sky; ADES Description, IAU-ADES/ADES-Master
  ``doc/ADES_Description_02May2024``, low-level elements: "the random component of the RA*COS(DEC)
  and DEC uncertainty (1 sigma) in arcsec"), so the sigma of the RA angle itself, which
  :class:`~hpgm_ros.sensors.measurement.AnglesMeasurement` holds, is ``rmsRA / cos(dec)``. A missing
  value takes the reader's ``sigma_rad`` (then the sigma of each angle itself). ``rmsCorr`` is not
  used (the measurement noise is diagonal) and counted in ``ignored``.
* ``stn``: MPC observatory code, looked up in the site table (built-in MPC codes of
  :data:`~hpgm_ros.formats.sites.MPC_SITES`, extended or overridden by the user's table).
  Space-based or roving observers (positions in ``sys``/``ctr``/``pos1..3``) are refused.
* ``mode`` (CCD, CMO, ...), ``permID``/``provID``/``trkSub`` (the object) are kept as metadata.

PSV: ``#`` and ``!`` lines are the header/context; the first other line names the columns
(``|``-separated, padding allowed); each following line is one observation. A new ``#`` block
after data starts a new group with its own column line. XML: every ``<optical>`` element.
"""
from __future__ import annotations

import math
import pathlib

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.sensors.telescope import DEFAULT_SIGMA_RAD
from hpgm_ros.formats.records import (DEFAULT_MAX_BYTES, DEFAULT_MAX_OBSERVATIONS, FormatError, Observation, ReadResult,
                                      check_observation_count, check_sigma_rad, precheck_observation_count,
                                      read_source_text, split_lines, parse_real as _number)
from hpgm_ros.formats.sites import site_table
from hpgm_ros.formats.utc import parse_epoch
from hpgm_ros.formats.xmltree import XmlError, parse_xml

__all__ = ["read_ades", "read_ades_text"]

#: Fields that place the observer away from a fixed ground station (not supported).
_OBSERVER_FIELDS = ("sys", "ctr", "pos1", "pos2", "pos3")
#: Below this |cos(dec)|, rmsRA / cos(dec) is not a usable RA sigma.
_MIN_COS_DEC = 1e-6


def _observation(fields: dict, line: int, result: ReadResult, sites: dict, sigma_rad: float, strict: bool):
    """One ADES optical record (field -> text) -> Observation, or refuse it (counted by reason)."""
    def refuse(reason, detail):
        if strict:
            raise FormatError(reason, detail, line, result.source)
        result.refuse(reason, detail, line)

    f = {k: v.strip() for k, v in fields.items() if v is not None and v.strip() != ""}
    missing = [k for k in ("obsTime", "stn") if k not in f]
    if missing:
        return refuse("missing_field", f"no {', '.join(missing)}")
    if "ra" not in f or "dec" not in f:
        return refuse("no_ra_dec", "no ra/dec (offset or other astrometry is not supported)")
    if any(k in f for k in _OBSERVER_FIELDS):
        return refuse("unsupported_observer", f"station {f['stn'][:10]!r} has a moving/space observer position")
    try:
        epoch = parse_epoch(f["obsTime"], "UTC")
    except ValueError as exc:
        return refuse("bad_epoch", f"obsTime: {exc}")
    try:
        ra, dec = _number(f["ra"]), _number(f["dec"])
    except ValueError as exc:
        return refuse("bad_number", f"ra/dec: {exc}")
    if not (0.0 <= ra < 360.0 and -90.0 <= dec <= 90.0):
        return refuse("angle_out_of_range", f"ra = {ra}, dec = {dec} deg outside [0, 360) x [-90, 90]")
    if abs(dec) == 90.0:
        return refuse("pole", f"dec = {dec} deg: at a pole the right ascension is undefined")
    site = sites.get(f["stn"])
    if site is None:
        return refuse("unknown_station", f"observatory code {f['stn'][:10]!r} is in no site table")
    dec_rad = math.radians(dec)
    cos_dec = math.cos(dec_rad)
    sig = [sigma_rad, sigma_rad]
    from_file = False
    try:
        if "rmsRA" in f:
            if cos_dec < _MIN_COS_DEC:
                return refuse("pole", f"dec = {dec} deg: rmsRA / cos(dec) is unbounded")
            sig[0] = _number(f["rmsRA"]) * ARCSEC_RAD / cos_dec
            from_file = True
        if "rmsDec" in f:
            sig[1] = _number(f["rmsDec"]) * ARCSEC_RAD
            from_file = True
    except ValueError as exc:
        return refuse("bad_uncertainty", f"rmsRA/rmsDec: {exc}")
    why = check_sigma_rad(sig[0], "RA sigma (rmsRA / cos dec)") or check_sigma_rad(sig[1], "rmsDec")
    if why is not None:
        return refuse("bad_uncertainty", why)
    if "rmsCorr" in f:
        result.ignored["rmsCorr"] += 1
    obj = f.get("permID") or f.get("provID") or f.get("trkSub") or f.get("obsID") or ""
    result.observations.append(Observation(
        epoch_utc=epoch, kind="radec", z_rad=(math.radians(ra), dec_rad), sigma_rad=sig, site=site,
        station=f["stn"], frame="ICRF", object_id=obj, line=line, sigma_from_file=from_file))


def _read_psv(text: str, result: ReadResult, sites: dict, sigma_rad: float, strict: bool) -> None:
    columns: list[str] | None = None
    saw_header = False
    for lineno, raw in enumerate(split_lines(text), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("#") or line.startswith("!"):
            saw_header = True
            columns = None  # a new header block: a new column line follows
            continue
        cells = [c.strip() for c in raw.split("|")]
        if columns is None:
            if "obsTime" not in cells:
                raise FormatError("not_ades", f"expected an ADES PSV column line (with obsTime), got {line[:60]!r}",
                                  lineno, result.source)
            if len(set(cells)) != len(cells):
                raise FormatError("structure", "a column name appears twice", lineno, result.source)
            columns = cells
            continue
        if len(cells) != len(columns):
            if strict:
                raise FormatError("bad_row", f"{len(cells)} fields for {len(columns)} columns", lineno, result.source)
            result.refuse("bad_row", f"{len(cells)} fields for {len(columns)} columns", lineno)
            continue
        _observation(dict(zip(columns, cells)), lineno, result, sites, sigma_rad, strict)
    if columns is None and not saw_header:
        raise FormatError("not_ades", "no ADES PSV column line", None, result.source)


def _read_xml(text: str, result: ReadResult, sites: dict, sigma_rad: float, strict: bool) -> None:
    try:
        root = parse_xml(text)
    except XmlError as exc:
        raise FormatError("bad_xml", exc.detail, exc.line, result.source) from None
    if root.tag != "ades":
        raise FormatError("not_ades", f"root element is <{root.tag}>, not <ades>", root.line, result.source)
    for rec in root.iter("optical"):
        fields = {}
        for c in rec.children:
            if c.tag in fields:
                if strict:
                    raise FormatError("duplicate_field", f"<{c.tag}> twice", c.line, result.source)
                result.refuse("duplicate_field", f"<{c.tag}> twice", c.line)
                break
            fields[c.tag] = c.text
        else:
            _observation(fields, rec.line, result, sites, sigma_rad, strict)
    for tag in ("radar", "offset", "occultation"):
        n = sum(1 for _ in root.iter(tag))
        if n:
            result.ignored[tag] += n


def read_ades_text(text: str, *, sites=None, sigma_rad: float = DEFAULT_SIGMA_RAD, strict: bool = False,
                   source: str = "<string>", require: bool = True) -> ReadResult:
    """Read ADES (PSV, or XML if it starts with '<') from a string; keywords as
    :func:`hpgm_ros.formats.tdm.read_tdm_text`."""
    why = check_sigma_rad(sigma_rad)
    if why is not None:
        raise ValueError(why)
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark is not content
        text = text[1:]
    table = site_table(sites)
    is_xml = text.lstrip().startswith("<")
    result = ReadResult(source=source, format="ades-xml" if is_xml else "ades-psv")
    (_read_xml if is_xml else _read_psv)(text, result, table, float(sigma_rad), strict)
    return result.finish(require)


def read_ades(path, **kw) -> ReadResult:
    """Read an ADES file (PSV or XML); keywords as :func:`read_ades_text`."""
    p = pathlib.Path(path)
    max_observations = kw.pop("max_observations", DEFAULT_MAX_OBSERVATIONS)
    text = read_source_text(p, kw.pop("max_bytes", DEFAULT_MAX_BYTES))
    precheck_observation_count(text, max_observations, str(p))
    return check_observation_count(read_ades_text(text, source=str(p), **kw), max_observations)
