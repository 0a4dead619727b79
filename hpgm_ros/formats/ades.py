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
* ``rmsTime`` (s): one-sigma timing uncertainty -> ``Observation.sigma_time_s`` (0 if absent).
* ``stn``: MPC observatory code. The site is, in this order (:func:`~hpgm_ros.formats.sites.site_lookup`):
  the user's table; the observation's own observer position when the file gives one on the
  ground (``sys`` = ``WGS84``: ``pos1`` east longitude deg, ``pos2`` geodetic latitude deg,
  ``pos3`` height m; ``sys`` = ``ITRF``: ``pos1..3`` Earth-fixed km; ``ctr`` 399 if present), which
  wins over a code of the same name; the MPC observatory codes (the packaged list, or
  ``obscodes``). A code the list knows without coordinates (250 Hubble, 247 roving...) is
  refused by name. Observers in space (``sys`` = ``ICRF_KM``, ``ICRF_AU``, ``IAU``) are refused.
  (The ADES ``<observatory>`` context block holds only ``mpcCode`` and ``name``: no position.)
* ``mode`` (CCD, CMO, ...), ``permID``/``provID``/``trkSub`` (the object) are kept as metadata.

PSV: ``#`` and ``!`` lines are the header/context; the first other line names the columns
(``|``-separated, padding allowed); each following line is one observation. A new ``#`` block
after data starts a new group with its own column line, and so does a new column line itself
(a line of field names with ``obsTime``, e.g. where two PSV files were concatenated without a
header between them): the rows after it are read with its column order, never the previous one.
XML: every ``<optical>`` element.
"""
from __future__ import annotations

import math
import re

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site
from hpgm_ros.formats.obscodes import geodetic_from_ecef
from hpgm_ros.formats.records import (
    FormatError,
    Observation,
    ReadResult,
    check_sigma_rad,
    read_capped_file,
    split_lines,
)
from hpgm_ros.formats.records import parse_real as _number
from hpgm_ros.formats.sites import site_lookup
from hpgm_ros.formats.utc import parse_epoch
from hpgm_ros.formats.xmltree import XmlError, parse_xml
from hpgm_ros.sensors.telescope import DEFAULT_SIGMA_RAD

__all__ = ["read_ades", "read_ades_text"]

#: Fields that give the observer's own position.
_OBSERVER_FIELDS = ("sys", "ctr", "pos1", "pos2", "pos3")
#: A PSV column name (an ADES field name).
_FIELD_NAME = re.compile(r"[A-Za-z][A-Za-z0-9]*")


def _observer_site(f: dict) -> Site:
    """The ground site of an ADES observer position (sys WGS84 / ITRF); ValueError otherwise."""
    system = f.get("sys", "")
    if system not in ("WGS84", "ITRF"):
        raise ValueError(f"sys = {system[:12]!r}: an observer in space (or on another body) is not a ground site")
    if f.get("ctr", "399") != "399":
        raise ValueError(f"ctr = {f['ctr'][:12]!r}: only positions relative to the Earth (399) are ground sites")
    p1, p2, p3 = (_number(f[k]) for k in ("pos1", "pos2", "pos3"))
    if system == "WGS84":
        return Site(p2, p1 - 360.0 if p1 >= 180.0 else p1, p3)
    return geodetic_from_ecef(p1, p2, p3)
#: Below this |cos(dec)|, rmsRA / cos(dec) is not a usable RA sigma.
_MIN_COS_DEC = 1e-6


def _observation(fields: dict, line: int, result: ReadResult, sites, sigma_rad: float, strict: bool):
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
    file_site = None
    if any(k in f for k in _OBSERVER_FIELDS):
        if not all(k in f for k in ("sys", "pos1", "pos2", "pos3")):
            return refuse("unsupported_observer", "an observer position needs sys, pos1, pos2 and pos3")
        try:
            file_site = _observer_site(f)
        except ValueError as exc:
            reason = "space_based_observer" if f.get("sys") in ("ICRF_KM", "ICRF_AU", "IAU") else "unsupported_observer"
            return refuse(reason, f"station {f['stn'][:10]!r}: {exc}")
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
    site, why = sites(f["stn"], file_site)
    if site is None:
        return refuse(*why)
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
        sigma_time = _number(f["rmsTime"]) if "rmsTime" in f else 0.0
    except ValueError as exc:
        return refuse("bad_uncertainty", f"rmsRA/rmsDec/rmsTime: {exc}")
    why = check_sigma_rad(sig[0], "RA sigma (rmsRA / cos dec)") or check_sigma_rad(sig[1], "rmsDec")
    if why is not None:
        return refuse("bad_uncertainty", why)
    if not (sigma_time >= 0.0 and math.isfinite(sigma_time)):
        return refuse("bad_uncertainty", "rmsTime must be >= 0")
    if "rmsCorr" in f:
        result.ignored["rmsCorr"] += 1
    obj = f.get("permID") or f.get("provID") or f.get("trkSub") or f.get("obsID") or ""
    result.observations.append(Observation(
        epoch_utc=epoch, kind="radec", z_rad=np.array([math.radians(ra), dec_rad]), sigma_rad=np.array(sig), site=site,
        station=f["stn"], frame="ICRF", object_id=obj, line=line, sigma_from_file=from_file,
        sigma_time_s=sigma_time, sigma_source="file" if from_file else "default"))


def _read_psv(text: str, result: ReadResult, sites, sigma_rad: float, strict: bool) -> None:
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
        if columns is not None and "obsTime" in cells and all(_FIELD_NAME.fullmatch(c) for c in cells if c):
            columns = None  # a new column line (no '#' block before it; a closing '|' allowed): it replaces the last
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
        _observation(dict(zip(columns, cells, strict=True)), lineno, result, sites, sigma_rad, strict)
    if columns is None and not saw_header:
        raise FormatError("not_ades", "no ADES PSV column line", None, result.source)


def _read_xml(text: str, result: ReadResult, sites, sigma_rad: float, strict: bool) -> None:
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


def read_ades_text(text: str, *, sites=None, obscodes=None, sigma_rad: float | None = DEFAULT_SIGMA_RAD,
                   strict: bool = False, source: str = "<string>", require: bool = True) -> ReadResult:
    """Read ADES (PSV, or XML if it starts with '<') from a string; keywords as
    :func:`hpgm_ros.formats.tdm.read_tdm_text` (``sigma_rad`` None: 1.5")."""
    if sigma_rad is None:
        sigma_rad = DEFAULT_SIGMA_RAD
    why = check_sigma_rad(sigma_rad)
    if why is not None:
        raise ValueError(why)
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark is not content
        text = text[1:]
    table = site_lookup(sites, obscodes)
    is_xml = text.lstrip().startswith("<")
    result = ReadResult(source=source, format="ades-xml" if is_xml else "ades-psv")
    (_read_xml if is_xml else _read_psv)(text, result, table, float(sigma_rad), strict)
    return result.finish(require)


def read_ades(path, **kw) -> ReadResult:
    """Read an ADES file (PSV or XML); keywords as :func:`read_ades_text`."""
    return read_capped_file(path, read_ades_text, **kw)
