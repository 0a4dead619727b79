"""CCSDS Tracking Data Message (TDM, CCSDS 503.0-B-2) angles: read KVN and XML, write KVN.

What we read (everything else in a valid TDM is counted in ``ReadResult.ignored``):

* ``TIME_SYSTEM`` UTC, TAI, TT or GPS (epochs are converted to UTC exactly, :mod:`.utc`).
* ``ANGLE_TYPE = AZEL``: ``ANGLE_1`` azimuth (deg, from North toward East), ``ANGLE_2`` elevation
  (deg); topocentric at the station. ``ANGLE_TYPE = RADEC``: ``ANGLE_1`` right ascension,
  ``ANGLE_2`` declination (deg), topocentric, in ``REFERENCE_FRAME`` EME2000, ICRF or GCRF.
  ``XEYN``/``XSYE`` (antenna X/Y angles) are refused.
* ``PARTICIPANT_1`` is the station. Its position comes from the user's site table given to the
  reader (name -> geodetic WGS-84), else from a metadata comment ``COMMENT SITE lat_deg=..
  lon_deg=.. h_m=..`` (our writer puts one there; a CCSDS comment is free text, so the file stays
  standard), else from the MPC observatory codes (a station named like a code). The file's own
  ``COMMENT SITE`` wins over a code of the same name (:func:`~hpgm_ros.formats.sites.site_lookup`).
* The TDM has no keyword for the measurement noise; a metadata comment ``COMMENT SIGMA
  angle_1_arcsec=.. angle_2_arcsec=..`` (the noise of each angle itself) gives it, else the
  reader's ``sigma_rad``.
* ``CORRECTION_ANGLE_1/2`` (deg) are added to the angles unless ``CORRECTIONS_APPLIED = YES``.
* An observation is an ``ANGLE_1`` and an ``ANGLE_2`` line with the same epoch in one segment.

Refusals: a file that is not a TDM, or whose block structure is broken (``META_START`` without
``META_STOP``, data outside a segment, a bad header), raises :class:`FormatError` with the line.
A segment whose metadata we cannot use (unknown station, unsupported frame or time system)
refuses its observations; a data line we cannot use (bad epoch, bad number, angle out of range,
unpaired angle, duplicate) refuses that observation. Both are counted by reason. An elevation or
declination of exactly +-90 deg is refused (the other angle is undefined there), as are sigmas
outside :data:`~hpgm_ros.formats.records.SIGMA_MIN_RAD` .. ``SIGMA_MAX_RAD`` and a
``CORRECTION_ANGLE`` larger than :data:`MAX_CORRECTION_DEG`. A UTF-8 byte-order mark is skipped;
lines end at LF, CR LF or CR only (a U+2028 in a comment is text).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site
from hpgm_ros.fileio import safe_write_text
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
from hpgm_ros.formats.utc import TIME_SYSTEMS, UtcEpoch, parse_epoch
from hpgm_ros.formats.xmltree import XmlError, parse_xml
from hpgm_ros.sensors.telescope import DEFAULT_SIGMA_RAD

__all__ = ["read_tdm", "read_tdm_text", "write_tdm", "RADEC_FRAMES", "MAX_CORRECTION_DEG"]

#: Largest |CORRECTION_ANGLE_1/2| accepted, deg (a full turn: a correction is a small bias; a huge
#: one would swamp the angle's digits).
MAX_CORRECTION_DEG = 360.0
#: RA/Dec reference frames we accept (the inertial ones, equal to ~20 mas frame bias).
RADEC_FRAMES = ("EME2000", "ICRF", "GCRF")

_N = r"[1-5]"
_META_KEYS = re.compile(
    r"COMMENT|TRACK_ID|DATA_TYPES|TIME_SYSTEM|START_TIME|STOP_TIME|PARTICIPANT_" + _N + r"|MODE|PATH|PATH_[12]"
    r"|EPHEMERIS_NAME_" + _N + r"|TRANSMIT_BAND|RECEIVE_BAND|TURNAROUND_NUMERATOR|TURNAROUND_DENOMINATOR"
    r"|TIMETAG_REF|INTEGRATION_INTERVAL|INTEGRATION_REF|FREQ_OFFSET|RANGE_MODE|RANGE_MODULUS|RANGE_UNITS"
    r"|ANGLE_TYPE|REFERENCE_FRAME|INTERPOLATION|INTERPOLATION_DEGREE|DOPPLER_COUNT_BIAS|DOPPLER_COUNT_SCALE"
    r"|DOPPLER_COUNT_ROLLOVER|TRANSMIT_DELAY_" + _N + r"|RECEIVE_DELAY_" + _N + r"|DATA_QUALITY"
    r"|CORRECTION_(?:ANGLE_[12]|DOPPLER|MAG|RANGE|RCS|RECEIVE|TRANSMIT|ABERRATION_YEARLY|ABERRATION_DIURNAL)"
    r"|CORRECTIONS_APPLIED")
_DATA_KEYS = re.compile(
    r"ANGLE_[12]|CARRIER_POWER|CLOCK_BIAS|CLOCK_DRIFT|DOPPLER_COUNT|DOPPLER_INSTANTANEOUS|DOPPLER_INTEGRATED"
    r"|DOR|MAG|PC_N0|PR_N0|PRESSURE|RANGE|RCS|RECEIVE_FREQ|RECEIVE_FREQ_" + _N + r"|RECEIVE_PHASE_CT_" + _N
    + r"|RHUMIDITY|STEC|TEMPERATURE|TRANSMIT_FREQ_" + _N + r"|TRANSMIT_FREQ_RATE_" + _N
    + r"|TRANSMIT_PHASE_CT_" + _N + r"|TROPO_DRY|TROPO_WET|VLBI_DELAY")
_HEADER_KEYS = ("CREATION_DATE", "ORIGINATOR", "MESSAGE_ID", "COMMENT")
_COMMENT_SITE = re.compile(r"SITE\s+lat_deg\s*=\s*(\S+)\s+lon_deg\s*=\s*(\S+)(?:\s+h_m\s*=\s*(\S+))?\s*$")
_COMMENT_SIGMA = re.compile(r"SIGMA\s+angle_1_arcsec\s*=\s*(\S+)\s+angle_2_arcsec\s*=\s*(\S+)\s*$")


# ---------------------------------------------------------------------------------- parsed form
@dataclass
class _Segment:
    """One segment as read, before interpretation: metadata and data entries with line numbers."""

    meta_line: int
    meta: list = field(default_factory=list)   # (key, value, line)
    data: list = field(default_factory=list)   # (key, epoch_text, value_text, line)


def _kvn_segments(text: str, source: str) -> list[_Segment]:
    """Split a KVN TDM into segments; FormatError on a broken structure (not on bad values)."""
    segments: list[_Segment] = []
    state = "start"  # start -> header -> meta -> after_meta -> data -> header (between segments)
    seg: Any = None  # the open _Segment: META_START opens it, DATA_STOP closes it (the states guarantee it)
    for lineno, raw in enumerate(split_lines(text), start=1):
        line = raw.strip()
        if not line:
            continue
        if line.startswith("COMMENT"):
            if state == "start":
                raise FormatError("not_tdm", "a TDM starts with CCSDS_TDM_VERS", lineno, source)
            if state == "meta":
                seg.meta.append(("COMMENT", line[7:].strip(), lineno))
            continue
        if state == "start":
            key, _, value = line.partition("=")
            if key.strip() != "CCSDS_TDM_VERS" or value.strip() not in ("1.0", "2.0"):
                raise FormatError("not_tdm", f"a TDM starts with CCSDS_TDM_VERS = 1.0 or 2.0, got {line[:60]!r}",
                                  lineno, source)
            state = "header"
            continue
        if line == "META_START":
            if state not in ("header", "between"):
                raise FormatError("structure", f"META_START in {state}", lineno, source)
            seg = _Segment(lineno)
            state = "meta"
            continue
        if line == "META_STOP":
            if state != "meta":
                raise FormatError("structure", "META_STOP without META_START", lineno, source)
            state = "after_meta"
            continue
        if line == "DATA_START":
            if state != "after_meta":
                raise FormatError("structure", "DATA_START must follow META_STOP", lineno, source)
            state = "data"
            continue
        if line == "DATA_STOP":
            if state != "data":
                raise FormatError("structure", "DATA_STOP without DATA_START", lineno, source)
            segments.append(seg)
            seg = None
            state = "between"
            continue
        key, eq, value = line.partition("=")
        key = key.strip()
        if state == "header":
            if not eq or key not in _HEADER_KEYS:
                raise FormatError("bad_header", f"unexpected header line {line[:60]!r}", lineno, source)
            continue
        if state == "meta":
            if not eq:
                raise FormatError("structure", f"metadata line without '=': {line[:60]!r}", lineno, source)
            seg.meta.append((key, value.strip(), lineno))
            continue
        if state == "data":
            parts = value.split()
            if not eq or len(parts) < 2:
                seg.data.append(("?", "", line, lineno))
            else:
                seg.data.append((key, parts[0], " ".join(parts[1:]), lineno))
            continue
        raise FormatError("structure", f"{line[:60]!r} outside a META or DATA block", lineno, source)
    if state == "start":
        raise FormatError("not_tdm", "empty file: a TDM starts with CCSDS_TDM_VERS", None, source)
    if state in ("meta", "after_meta", "data"):
        raise FormatError("structure", f"file ends inside a segment ({state}) opened on line "
                          f"{seg.meta_line}", None, source)
    return segments


def _xml_segments(text: str, source: str) -> list[_Segment]:
    """The segments of an XML TDM (CCSDS 505.0, NDM/XML); FormatError on a broken structure."""
    try:
        root = parse_xml(text)
    except XmlError as exc:
        raise FormatError("bad_xml", exc.detail, exc.line, source) from None
    if root.tag != "tdm":
        raise FormatError("not_tdm", f"root element is <{root.tag}>, not <tdm>", root.line, source)
    body = root.find("body")
    if body is None:
        raise FormatError("structure", "<tdm> has no <body>", root.line, source)
    segments = []
    for s in body.findall("segment"):
        meta, data = s.find("metadata"), s.find("data")
        if meta is None or data is None:
            raise FormatError("structure", "<segment> needs <metadata> and <data>", s.line, source)
        seg = _Segment(meta.line, meta=[(c.tag, c.text, c.line) for c in meta.children])
        for ob in data.children:
            if ob.tag == "COMMENT":
                continue
            if ob.tag != "observation":
                seg.data.append(("?", "", f"<{ob.tag}>", ob.line))
                continue
            ep = ob.find("EPOCH")
            vals = [c for c in ob.children if c.tag not in ("EPOCH", "COMMENT")]
            if ep is None or len(vals) != 1:
                seg.data.append(("?", "", "<observation> needs EPOCH and one value", ob.line))
                continue
            seg.data.append((vals[0].tag, ep.text, vals[0].text, vals[0].line))
        segments.append(seg)
    if not segments:
        raise FormatError("no_observations", "the TDM has no <segment>", body.line, source)
    return segments


# ---------------------------------------------------------------------------------- interpretation
class _SegmentRefused(Exception):
    def __init__(self, reason: str, detail: str, line: int):
        self.reason, self.detail, self.line = reason, detail, line


def _interpret_meta(seg: _Segment, sites, sigma_rad: float) -> dict:
    """Validated metadata of a segment: time system, kind, frame, site, sigmas, corrections."""
    meta: dict[str, tuple[str, int]] = {}
    comments = []
    for key, value, line in seg.meta:
        if key == "COMMENT":
            comments.append((value, line))
            continue
        if not _META_KEYS.fullmatch(key):
            raise _SegmentRefused("unknown_keyword", f"unknown TDM metadata keyword {key[:40]!r}", line)
        if key in meta:
            raise _SegmentRefused("duplicate_keyword", f"metadata keyword {key} given twice", line)
        meta[key] = (value.strip(), line)

    def get(key, required=True):
        if key not in meta:
            if required:
                raise _SegmentRefused("missing_keyword", f"metadata lacks {key}", seg.meta_line)
            return None, seg.meta_line
        return meta[key]

    system, line = get("TIME_SYSTEM")
    if system.upper() not in TIME_SYSTEMS:
        raise _SegmentRefused("unsupported_time_system", f"TIME_SYSTEM {system[:20]!r} is not one of "
                              f"{sorted(TIME_SYSTEMS)}", line)
    station, sline = get("PARTICIPANT_1")
    angle_type, aline = get("ANGLE_TYPE", required=False)
    kind = frame = None
    if angle_type is not None:
        at = angle_type.upper()
        if at == "AZEL":
            kind, frame = "azel", "TOPOCENTRIC"
        elif at == "RADEC":
            kind = "radec"
            ref, rline = get("REFERENCE_FRAME", required=False)
            if ref is None:
                raise _SegmentRefused("missing_keyword", "ANGLE_TYPE = RADEC needs REFERENCE_FRAME", aline)
            if ref.upper() not in RADEC_FRAMES:
                raise _SegmentRefused("unsupported_frame", f"REFERENCE_FRAME {ref[:20]!r} is not one of "
                                      f"{RADEC_FRAMES}", rline)
            frame = ref.upper()
        else:
            raise _SegmentRefused("unsupported_angle_type", f"ANGLE_TYPE {angle_type[:20]!r} (only AZEL, RADEC)",
                                  aline)
    file_site = None
    sigmas = (sigma_rad, sigma_rad)
    from_file = False
    for text, cline in comments:
        m = _COMMENT_SITE.match(text)
        if m:
            if file_site is not None:
                raise _SegmentRefused("bad_site", "COMMENT SITE given twice", cline)
            try:
                file_site = Site(_number(m.group(1)), _number(m.group(2)), _number(m.group(3) or "0"))
            except ValueError as exc:
                raise _SegmentRefused("bad_site", f"COMMENT SITE: {exc}", cline) from None
        m = _COMMENT_SIGMA.match(text)
        if m:
            try:
                s1, s2 = _number(m.group(1)) * ARCSEC_RAD, _number(m.group(2)) * ARCSEC_RAD
            except ValueError as exc:
                raise _SegmentRefused("bad_uncertainty", f"COMMENT SIGMA: {exc}", cline) from None
            why = check_sigma_rad(s1, "angle_1 sigma") or check_sigma_rad(s2, "angle_2 sigma")
            if why is not None:
                raise _SegmentRefused("bad_uncertainty", f"COMMENT SIGMA: {why}", cline)
            sigmas, from_file = (s1, s2), True
    site, why = sites(station, file_site)  # the user's table, then COMMENT SITE, then the MPC codes
    if site is None:
        raise _SegmentRefused(why[0], f"{why[1]} (PARTICIPANT_1; a TDM can state it with COMMENT SITE)", sline)
    corrections = [0.0, 0.0]
    applied, _ = get("CORRECTIONS_APPLIED", required=False)
    for i in (1, 2):
        value, cline = get(f"CORRECTION_ANGLE_{i}", required=False)
        if value is not None:
            try:
                corrections[i - 1] = _number(value.split("[")[0])
            except ValueError as exc:
                raise _SegmentRefused("bad_number", f"CORRECTION_ANGLE_{i}: {exc}", cline) from None
            if abs(corrections[i - 1]) > MAX_CORRECTION_DEG:  # 1e300 would wipe the angles out
                raise _SegmentRefused("bad_correction", f"CORRECTION_ANGLE_{i} = {corrections[i - 1]:.6g} deg: "
                                      f"|correction| must be <= {MAX_CORRECTION_DEG:g} deg", cline)
    if applied is not None and applied.upper() == "YES":
        corrections = [0.0, 0.0]
    obj, _ = get("PARTICIPANT_2", required=False)
    return {"system": system.upper(), "kind": kind, "frame": frame, "station": station, "site": site,
            "sigmas": sigmas, "sigma_from_file": from_file, "corrections": corrections, "object": obj or ""}


def _read_segments(segments: list[_Segment], result: ReadResult, sites, sigma_rad: float,
                   strict: bool) -> ReadResult:
    def refuse(reason, detail, line, count=1):
        if strict:
            raise FormatError(reason, detail, line, result.source)
        result.refuse(reason, detail, line, count)

    for seg in segments:
        angle_lines = [d for d in seg.data if d[0] in ("ANGLE_1", "ANGLE_2")]
        try:
            meta = _interpret_meta(seg, sites, sigma_rad)
            if angle_lines and meta["kind"] is None:
                raise _SegmentRefused("missing_keyword", "angle data need ANGLE_TYPE", seg.meta_line)
        except _SegmentRefused as exc:
            n = len({d[1] for d in angle_lines})
            if n:
                refuse(exc.reason, exc.detail, exc.line, n)
            for key, *_ in seg.data:
                if key not in ("ANGLE_1", "ANGLE_2", "?") and _DATA_KEYS.fullmatch(key):
                    result.ignored[key] += 1
            continue
        pairs: dict[UtcEpoch, dict[int, tuple[float, int]]] = {}
        spoiled: set[UtcEpoch] = set()  # epochs whose one angle was refused: the other is not counted again
        for key, ep_text, val_text, line in seg.data:
            if key == "?":
                refuse("bad_line", f"data line is not 'KEYWORD = EPOCH VALUE': {val_text[:60]!r}", line)
                continue
            if key not in ("ANGLE_1", "ANGLE_2"):
                if _DATA_KEYS.fullmatch(key):
                    result.ignored[key] += 1
                else:
                    refuse("unknown_keyword", f"unknown TDM data keyword {key[:40]!r}", line)
                continue
            try:
                epoch = parse_epoch(ep_text, meta["system"])
            except ValueError as exc:
                refuse("bad_epoch", str(exc), line)
                continue
            try:
                value = _number(val_text.split("[")[0])
            except ValueError as exc:
                refuse("bad_number", f"{key}: {exc}", line)
                spoiled.add(epoch)
                continue
            i = int(key[-1])
            if i == 2:  # the elevation / declination must stay in range once corrected
                value += meta["corrections"][1]
            if i == 1 and not -180.0 <= value < 360.0:
                refuse("angle_out_of_range", f"{key} = {value} deg is outside [-180, 360)", line)
                spoiled.add(epoch)
                continue
            if i == 2 and not -90.0 < value < 90.0:  # at +-90 deg the azimuth / RA is undefined
                refuse("angle_out_of_range", f"{key} = {value} deg is outside (-90, 90) (at the zenith or a "
                       "pole the other angle is undefined)", line)
                spoiled.add(epoch)
                continue
            if i == 1:  # azimuth / RA: corrected, then wrapped into [0, 360)
                value = (value + meta["corrections"][0]) % 360.0
            slot = pairs.setdefault(epoch, {})
            if i in slot:
                refuse("duplicate", f"second {key} at {epoch}", line)
                continue
            slot[i] = (value, line)
        for epoch, slot in pairs.items():
            if len(slot) != 2 and epoch in spoiled:
                continue
            if len(slot) != 2:
                (i, (_, line)), = slot.items()
                refuse("unpaired_angle", f"ANGLE_{i} at {epoch} has no ANGLE_{3 - i}", line)
                continue
            a1, a2 = slot[1][0], slot[2][0]
            result.observations.append(Observation(
                epoch_utc=epoch, kind=meta["kind"], z_rad=np.array([math.radians(a1), math.radians(a2)]),
                sigma_rad=meta["sigmas"], site=meta["site"], station=meta["station"], frame=meta["frame"],
                object_id=meta["object"], line=min(slot[1][1], slot[2][1]), sigma_from_file=meta["sigma_from_file"]))
    result.observations.sort(key=lambda o: o.line)
    return result


def read_tdm_text(text: str, *, sites=None, obscodes=None, sigma_rad: float | None = DEFAULT_SIGMA_RAD,
                  strict: bool = False, source: str = "<string>", require: bool = True) -> ReadResult:
    """Read a TDM (KVN, or XML if it starts with '<') from a string. See the module doc.

    Parameters
    ----------
    sites : mapping or path, optional
        Station name -> Site (or ``{lat_deg, lon_deg, h_m}``), or a JSON/YAML table: the user's
        table, which wins over the file's ``COMMENT SITE``, which wins over the observatory codes
        (:func:`~hpgm_ros.formats.sites.site_lookup`).
    obscodes : mapping, optional
        MPC code -> Site replacing the packaged MPC list.
    sigma_rad : float or None
        Noise of each angle, rad, where the file gives none (None: 1.5").
    strict : bool
        Raise on the first refused observation instead of counting it.
    require : bool
        Raise if no observation is usable.
    """
    if sigma_rad is None:
        sigma_rad = DEFAULT_SIGMA_RAD
    why = check_sigma_rad(sigma_rad)
    if why is not None:
        raise ValueError(why)
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark is not content
        text = text[1:]
    table = site_lookup(sites, obscodes)
    is_xml = text.lstrip().startswith("<")
    result = ReadResult(source=source, format="tdm-xml" if is_xml else "tdm-kvn")
    segments = _xml_segments(text, source) if is_xml else _kvn_segments(text, source)
    return _read_segments(segments, result, table, float(sigma_rad), strict).finish(require)


def read_tdm(path, **kw) -> ReadResult:
    """Read a TDM file (KVN or XML); keywords as :func:`read_tdm_text`."""
    return read_capped_file(path, read_tdm_text, **kw)


# ---------------------------------------------------------------------------------- writer
def _deg(rad: float) -> str:
    """Degrees as text that reads back to the very radians: the shortest repr of ``degrees(rad)`` or of
    a neighbouring float (a few ulps away) whose ``math.radians`` is ``rad`` bit for bit; else the
    shortest repr of ``degrees(rad)`` (then exact to the printed 17 digits)."""
    x = float(rad)
    d = math.degrees(x)
    for c in (d, math.nextafter(d, math.inf), math.nextafter(d, -math.inf),
              math.nextafter(math.nextafter(d, math.inf), math.inf),
              math.nextafter(math.nextafter(d, -math.inf), -math.inf)):
        if math.radians(float(repr(c))) == x:
            return repr(c)
    return repr(d)


def write_tdm(observations, path=None, *, object_name: str | None = None, originator: str = "HPGM_ROS",
              creation_date: datetime | None = None, comments=(), decimals: int = 9) -> str:
    """Write observations as a KVN TDM (version 2.0); return the text (and write it to ``path``).

    Consecutive observations of the same station, kind, frame, site and sigmas share a segment;
    ``PARTICIPANT_2`` is ``object_name``, else the first observation's ``object_id``, else UNKNOWN.
    Each segment carries ``COMMENT SITE`` and ``COMMENT SIGMA`` (see the module doc), so the file
    reads back without a site table. Angles are written in degrees as the shortest text whose
    ``math.radians`` gives back the very radians where such a float exists (about 9 angles in 10:
    ``math.radians`` does not reach every float), else within 1 ulp; epochs in UTC with ``decimals`` digits
    (truncated; 9 keeps an exact ns epoch).
    """
    obs = list(observations)
    if not obs:
        raise ValueError("write_tdm needs at least one observation")
    object_name = object_name or obs[0].object_id or "UNKNOWN"
    if not re.fullmatch(r"[A-Za-z0-9_.\-+ ()/]+", object_name) or object_name != object_name.strip():
        raise ValueError(f"object name {object_name!r} cannot be written in KVN")
    created = (creation_date or datetime.now(timezone.utc)).astimezone(timezone.utc)
    out = ["CCSDS_TDM_VERS = 2.0"]
    out += [f"COMMENT {c}" for c in comments]
    out += [f"CREATION_DATE = {created.strftime('%Y-%m-%dT%H:%M:%S')}", f"ORIGINATOR = {originator}", ""]

    def key(o):
        return (o.station or "SITE", o.kind, o.frame, o.site, tuple(o.sigma_rad))

    groups: list[list[Observation]] = []
    for o in obs:
        if groups and key(groups[-1][-1]) == key(o):
            groups[-1].append(o)
        else:
            groups.append([o])
    for g in groups:
        first = g[0]
        station = first.station or "SITE"
        if not re.fullmatch(r"[A-Za-z0-9_.\-+ ]+", station) or "=" in station:
            raise ValueError(f"station name {station!r} cannot be written in KVN")
        epochs = [o.epoch_utc for o in g]
        s = first.sigma_rad / ARCSEC_RAD
        out += ["META_START",
                f"COMMENT SITE lat_deg={first.site.lat_deg!r} lon_deg={first.site.lon_deg!r} h_m={first.site.h_m!r}",
                f"COMMENT SIGMA angle_1_arcsec={float(s[0])!r} angle_2_arcsec={float(s[1])!r}",
                "TIME_SYSTEM = UTC",
                f"START_TIME = {min(epochs).iso(decimals)}", f"STOP_TIME = {max(epochs).iso(decimals)}",
                f"PARTICIPANT_1 = {station}", f"PARTICIPANT_2 = {object_name}",
                "MODE = SEQUENTIAL", "PATH = 2,1"]
        if first.kind == "radec":
            if first.frame not in RADEC_FRAMES:
                raise ValueError(f"RA/Dec frame {first.frame!r} is not one of {RADEC_FRAMES}")
            out += ["ANGLE_TYPE = RADEC", f"REFERENCE_FRAME = {first.frame}"]
        else:
            out += ["ANGLE_TYPE = AZEL"]
        out += ["META_STOP", "", "DATA_START"]
        for o in g:
            t = o.epoch_utc.iso(decimals)
            out += [f"ANGLE_1 = {t} {_deg(o.z_rad[0])}", f"ANGLE_2 = {t} {_deg(o.z_rad[1])}"]
        out += ["DATA_STOP", ""]
    text = "\n".join(out)
    if path is not None:
        safe_write_text(path, text)
    return text
