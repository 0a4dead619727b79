"""MPC 80-column optical astrometry (the MPC1992 format, and Find_Orb's high-precision variants): read.

One observation per 80-column line (Minor Planet Center, "Format for optical astrometric
observations of comets, minor planets and natural satellites",
https://minorplanetcenter.net/iau/info/OpticalObs.html); columns, 1-based:

====== =====================================================================================
1-12   designation: packed number (1-5) and packed provisional or temporary designation (6-12)
13     discovery asterisk
14     note 1 (publishable note or program code)
15     note 2: how the observation was made (below)
16-32  UTC date ``YYYY MM DD.dddddd`` (any number of decimals up to 6), or one of Find_Orb's
       high-precision forms: ``CYYMMDD:HHMMSSsss`` (C = century letter, I = 18xx, J = 19xx,
       K = 20xx; the time digits run together: ``K220118:1727287`` = 2022-01-18 17:27:28.7),
       ``CYYMMDD.ddddddddd``, ``MJJJJJJ.ddddddddd`` (MJD) or ``JJJJJJJ.ddddddddd`` (JD)
33-44  RA: ``HH MM SS.sss`` (or ``HH MM.mmm``), or decimal degrees ``DDD.dddddd`` (point in
       column 36), or decimal hours ``HH.hhhhhhh`` (point in column 35)
45-56  Dec: ``sDD MM SS.ss`` (or ``sDD MM.mm``), or decimal degrees ``sDD.dddddd``
66-71  magnitude and band (ignored)
72     reference catalogue code (used by the weighting scheme)
78-80  MPC observatory code
====== =====================================================================================

RA/Dec are astrometric (J2000.0 equator), reduced against the reference catalogue: for a modern
catalogue (Hipparcos, UCAC, Gaia) that is the ICRF, so the observations carry ``frame = "ICRF"``
as the ADES reader's do (FK5 J2000 differs from the ICRF by the ~20 mas frame bias).

**Note 2.** Accepted (astrometric positions from a ground site): blank / ``P`` photographic,
``e`` encoder, ``C`` CCD, ``B`` CMOS, ``T`` transit circle, ``M`` micrometer, ``c`` corrected CCD,
``E`` occultation-derived, ``H`` Hipparcos, ``N`` normal place, ``n`` video mini-normal place,
``A`` rotated from B1950, ``D``/``Z`` CCD/photographic converted from XML. Refused, each with its
reason: ``V``/``v``, ``W``/``w`` roving observer (``roving_observer``); ``R``/``r``, ``Q``/``q``
radar (``radar``); ``S``/``s``, and ``T``+``t`` pairs, space-based observer (``space_based_observer``:
the observer's position is the geocentric vector of the second record, which a ground
:class:`~hpgm_ros.astro.frames.Site` cannot hold); ``O`` offsets from a planet (``offset``);
``X``/``x`` superseded discovery observations (``superseded``, which the MPC says to suppress).
A two-record observation is refused once (its second record belongs to it).

**Layout tolerance.** HTML copies of MPC data (pseudo-MPECs, web pages) strip the leading blanks
of each line; a line shorter than 80 columns is therefore right-aligned to 80 (its last three
characters are the observatory code) and must then parse column by column. Lines longer than 80
columns, with TABs or non-ASCII characters are refused. ``#`` lines (comments) and the MPC header
records (``COD``, ``OBS``, ``MEA``, ``TEL``, ``NET``, ``ACK``, ``AC2``, ``COM``, ``CON``, ``BND``,
``NUM``) are skipped. Every other line is an observation or is refused with its line number and
reason (``ReadResult.rejected``): nothing is dropped silently.

**Epochs** are UTC, converted exactly (integer nanoseconds): a decimal day ``d`` with ``k``
decimals is ``round(d x 86400e9)`` ns of a 86400-s day (the format cannot express a leap second).

**Sites**: the user's table (``sites``) first, then the observatory codes (``obscodes``, default
the packaged MPC list :func:`~hpgm_ros.formats.obscodes.builtin_obscodes`). A code the list knows
without coordinates (e.g. 250 Hubble) is refused by name (``no_fixed_site``).

**Weights** (:mod:`hpgm_ros.formats.weights`): an MPC line states no uncertainty. With
``sigma_rad=None`` (the default) each line gets the ``veres2017`` scheme's sigma for its code,
epoch, technique and catalogue (``sigma_source = "veres2017"``); an explicit ``sigma_rad`` is used
for every line instead (``sigma_source = "default"``), and so is ``weighting=None``.
``sigma_time_s`` is the rounding of the printed time (unit / sqrt(12)).
"""
from __future__ import annotations

import math
import re

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.formats import weights as _weights
from hpgm_ros.formats.records import (
    FormatError,
    Observation,
    ReadResult,
    check_sigma_rad,
    read_capped_file,
    split_lines,
)
from hpgm_ros.formats.sites import site_lookup
from hpgm_ros.formats.utc import NS_PER_DAY, NS_PER_S, UtcEpoch
from hpgm_ros.sensors.telescope import DEFAULT_SIGMA_RAD

__all__ = ["read_mpc80", "read_mpc80_text", "looks_like_mpc80", "parse_mpc80_date", "unpack_designation",
           "NOTE2_ACCEPTED", "NOTE2_REFUSED"]

#: Note-2 codes of astrometric observations from a ground site -> technique.
NOTE2_ACCEPTED = {
    " ": "photographic", "P": "photographic", "e": "encoder", "C": "CCD", "B": "CMOS", "T": "transit circle",
    "M": "micrometer", "c": "CCD (corrected)", "E": "occultation-derived", "H": "Hipparcos", "N": "normal place",
    "n": "mini-normal place (video)", "A": "rotated from B1950", "D": "CCD (from XML)",
    "Z": "photographic (from XML)",
}
#: Note-2 codes refused -> (reason, explanation).
NOTE2_REFUSED = {
    **{c: ("roving_observer", "a roving observer (note 2 'V'/'v', 'W'/'w'): its position is not an "
           "observatory code; not supported") for c in "VvWw"},
    **{c: ("radar", "a radar observation (note 2 'R'/'r', 'Q'/'q'): not optical astrometry") for c in "RrQq"},
    **{c: ("space_based_observer", "a space-based observer (note 2 'S'/'s'): the observer is the spacecraft "
           "of the second record, not a ground site; not supported") for c in "Sst"},
    "O": ("offset", "an offset from a planet (note 2 'O'), not an absolute RA/Dec"),
    **{c: ("superseded", "a superseded observation (note 2 'X'/'x'), kept by the MPC for the record only")
       for c in "Xx"},
}
#: First records whose observation has a second record (first -> second note 2).
_PAIRS = {"S": "s", "V": "v", "W": "w", "R": "r", "Q": "q", "T": "t"}
_HEADER = re.compile(r"(COD|CON|OBS|MEA|TEL|NET|BND|COM|NUM|ACK|AC2)(\s|$)")
_CODE = re.compile(r"[0-9A-Z][0-9A-Za-z]{2}")

# Dates, columns 16-32 (17 characters).
_D_STD = re.compile(r"(\d{4}) ([ \d]\d) ([ \d]\d)\.(\d{0,6}) *", re.ASCII)
_D_HMS = re.compile(r"([H-K])(\d{2})(\d{2})(\d{2}):(\d{2})(\d{2})(\d{2})(\d{0,9}) *", re.ASCII)
_D_CYMD = re.compile(r"([H-K])(\d{2})(\d{2})(\d{2})\.(\d{0,9}) *", re.ASCII)
_D_MJD = re.compile(r"M(\d{6})\.(\d{0,9}) *", re.ASCII)
_D_JD = re.compile(r"(\d{7})\.(\d{0,9}) *", re.ASCII)
# Angles, columns 33-44 / 45-56 (12 characters).
_A_HMS = re.compile(r"(\d{2}) (\d{2}) (\d{2}(?:\.\d*)?) *", re.ASCII)
_A_HM = re.compile(r"(\d{2}) (\d{2}\.\d*) *", re.ASCII)
_RA_DEG = re.compile(r"(\d{3}\.\d*) *", re.ASCII)
_RA_HOURS = re.compile(r"(\d{2}\.\d*) *", re.ASCII)
_DEC_DMS = re.compile(r"([+-])(\d{2}) (\d{2}) (\d{2}(?:\.\d*)?) *", re.ASCII)
_DEC_DM = re.compile(r"([+-])(\d{2}) (\d{2}\.\d*) *", re.ASCII)
_DEC_DEG = re.compile(r"([+-])(\d{2}\.\d*) *", re.ASCII)


def _frac_ns(digits: str, unit_ns: int) -> int:
    """``0.digits`` of ``unit_ns`` nanoseconds, rounded half-up to 1 ns (exact integer arithmetic)."""
    if not digits:
        return 0
    scale = 10 ** len(digits)
    return (2 * int(digits) * unit_ns + scale) // (2 * scale)


def _century(letter: str) -> int:
    return 100 * (10 + ord(letter) - ord("A"))  # I = 1800, J = 1900, K = 2000 (H = 1700)


def parse_mpc80_date(field: str) -> tuple[UtcEpoch, float]:
    """Columns 16-32 -> (UTC epoch, unit of the last printed digit in s); ValueError with the reason."""
    m = _D_STD.fullmatch(field)
    if m:
        y, mo, d = int(m.group(1)), int(m.group(2).replace(" ", "0")), int(m.group(3).replace(" ", "0"))
        digits = m.group(4)
        return _day_epoch(y, mo, d, digits), 86400.0 / 10 ** len(digits)
    m = _D_HMS.fullmatch(field)
    if m:
        y = _century(m.group(1)) + int(m.group(2))
        mo, d, hh, mi, ss = (int(g) for g in m.groups()[2:7])
        digits = m.group(8)
        if not (hh <= 23 and mi <= 59 and ss <= 59):
            raise ValueError(f"time of day {hh:02d}:{mi:02d}:{ss:02d} out of range")
        e = UtcEpoch.from_calendar(y, mo, d, hh, mi, ss, _frac_ns(digits, NS_PER_S))
        return e, 10.0 ** -len(digits)
    m = _D_CYMD.fullmatch(field)
    if m:
        y = _century(m.group(1)) + int(m.group(2))
        digits = m.group(5)
        return _day_epoch(y, int(m.group(3)), int(m.group(4)), digits), 86400.0 / 10 ** len(digits)
    m = _D_MJD.fullmatch(field) or _D_JD.fullmatch(field)
    if m:
        whole, digits = int(m.group(1)), m.group(2)
        if field.startswith("M"):
            mjd, ns = whole, _frac_ns(digits, NS_PER_DAY)
        else:  # a JD day starts at noon: MJD = JD - 2400000.5
            mjd, ns = whole - 2400001, NS_PER_DAY // 2 + _frac_ns(digits, NS_PER_DAY)
        mjd, ns = mjd + ns // NS_PER_DAY, ns % NS_PER_DAY
        return UtcEpoch(mjd, ns), 86400.0 / 10 ** len(digits)
    raise ValueError(f"{field.strip()!r} is not an MPC date (YYYY MM DD.dddddd, or Find_Orb's CYYMMDD:HHMMSSsss, "
                     "CYYMMDD.ddd, MJD or JD forms)")


def _day_epoch(y: int, mo: int, d: int, digits: str) -> UtcEpoch:
    base = UtcEpoch.from_calendar(y, mo, d)  # ValueError for a date that does not exist / before 1972
    return UtcEpoch(base.mjd, _frac_ns(digits, NS_PER_DAY))


def _sexagesimal(a: str, b: str, c: str | None, what: str, top: int) -> float:
    whole, minutes = int(a), (float(b) if c is None else int(b))
    seconds = 0.0 if c is None else float(c)
    if whole >= top or minutes >= 60.0 or seconds >= 60.0:
        raise ValueError(f"{what} {a} {b} {c or ''} out of range")
    return whole + minutes / 60.0 + seconds / 3600.0


def _parse_ra_deg(field: str) -> float:
    m = _A_HMS.fullmatch(field)
    if m:
        return 15.0 * _sexagesimal(m.group(1), m.group(2), m.group(3), "RA", 24)
    m = _A_HM.fullmatch(field)
    if m:
        return 15.0 * _sexagesimal(m.group(1), m.group(2), None, "RA", 24)
    m = _RA_DEG.fullmatch(field)
    if m:
        return float(m.group(1))
    m = _RA_HOURS.fullmatch(field)
    if m:
        return 15.0 * float(m.group(1))
    raise ValueError(f"RA {field.strip()!r} is not HH MM SS.sss, HH MM.mmm, DDD.ddd (deg) or HH.hhh (hours)")


def _parse_dec_deg(field: str) -> float:
    m = _DEC_DMS.fullmatch(field)
    if m:
        v = _sexagesimal(m.group(2), m.group(3), m.group(4), "Dec", 91)
    else:
        m = _DEC_DM.fullmatch(field)
        if m:
            v = _sexagesimal(m.group(2), m.group(3), None, "Dec", 91)
        else:
            m = _DEC_DEG.fullmatch(field)
            if not m:
                raise ValueError(f"Dec {field.strip()!r} is not sDD MM SS.ss, sDD MM.mm or sDD.ddd (deg)")
            v = float(m.group(2))
    return -v if m.group(1) == "-" else v


# ---------------------------------------------------------------------------------- designations
_B62 = "0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"


def _unpack_number(s: str) -> str | None:
    if re.fullmatch(r"\d{5}", s, re.ASCII):
        return str(int(s))
    if re.fullmatch(r"[A-Za-z]\d{4}", s, re.ASCII):
        return str(_B62.index(s[0]) * 10000 + int(s[1:]))
    if re.fullmatch(r"~[0-9A-Za-z]{4}", s):
        n = 0
        for ch in s[1:]:
            n = 62 * n + _B62.index(ch)
        return str(620000 + n)
    return None


def _unpack_provisional(s: str) -> str | None:
    m = re.fullmatch(r"([I-L])(\d{2})([A-Z])([0-9A-Za-z])(\d)([A-Z])", s, re.ASCII)  # minor planet: K15A01B = 2015 AB1
    if m:
        year = _century(m.group(1)) + int(m.group(2))
        cycle = _B62.index(m.group(4)) * 10 + int(m.group(5))
        return f"{year} {m.group(3)}{m.group(6)}{cycle if cycle else ''}"
    m = re.fullmatch(r"([I-L])(\d{2})([A-Z])([0-9A-Za-z])(\d)([0a-z])", s, re.ASCII)  # comet: J95A010 = 1995 A1
    if m:
        year = _century(m.group(1)) + int(m.group(2))
        n = _B62.index(m.group(4)) * 10 + int(m.group(5))
        frag = "" if m.group(6) == "0" else f"-{m.group(6).upper()}"
        return f"{year} {m.group(3)}{n}{frag}"
    return None


def unpack_designation(cols_1_12: str) -> str:
    """The object of columns 1-12: an unpacked number (``00433`` -> ``433``), else an unpacked
    provisional designation (``K15A01B`` -> ``2015 AB1``), a comet (``0001P`` -> ``1P``,
    ``    CJ95A010`` -> ``C/1995 A1``), else the text as written (a temporary designation, or one the
    packing rules do not cover)."""
    field = cols_1_12.ljust(12)[:12]
    number, prov = field[:5].strip(), field[5:12].strip()
    if field[4] in "CPDXIA" and re.fullmatch(r"\d{4}| {4}", field[:4], re.ASCII):  # a comet: 0001P, or C/ + provisional
        p = _unpack_provisional(prov) if prov else None
        if field[:4].strip():
            return f"{int(field[:4])}{field[4]}" + (f"/{p}" if p else "")
        if p is not None:
            return f"{field[4]}/{p}"
    if number and (not prov or _unpack_provisional(prov)) and len(field[:5].strip()) == 5:
        n = _unpack_number(field[:5].strip())
        if n is not None:
            return n
    if not number and prov:
        p = _unpack_provisional(prov)
        if p is not None:
            return p
    return " ".join(field.split())


# ---------------------------------------------------------------------------------- reader
def _parses_as_record(line: str) -> bool:
    """Columns 16-32 hold a date and 78-80 a code once the line is right-aligned to 80 columns."""
    line = line.rstrip()
    if not 40 <= len(line) <= 80:
        return False
    line = line.rjust(80)
    if not _CODE.fullmatch(line[77:80]):
        return False
    try:
        parse_mpc80_date(line[15:32])
    except ValueError:
        return False
    return True


def _is_skipped(line: str) -> bool:
    """Blank, a ``#`` comment, or an MPC header record (``COD ...``) that is not itself an observation
    (a stripped line whose temporary designation is ``TEL`` would look like a header)."""
    s = line.strip()
    return not s or s.startswith("#") or (bool(_HEADER.match(line)) and not _parses_as_record(line))


def looks_like_mpc80(text: str, max_lines: int = 20) -> bool:
    """True if ``text`` reads as MPC 80-column observations: among its first ``max_lines`` data lines
    (not blank, not ``#`` comments, not MPC header records) none has a ``|`` (ADES PSV) and at least
    one parses as an observation (a date in columns 16-32 and an observatory code in 78-80, after
    right-alignment)."""
    seen = 0
    found = False
    for raw in split_lines(text):
        if _is_skipped(raw):
            continue
        seen += 1
        if seen > max_lines:
            break
        if "|" in raw:
            return False
        found = found or _parses_as_record(raw)
    return found


def _prepare(raw: str) -> tuple[str | None, str]:
    """A physical line -> (80-column record, "") or (None, why it is not one)."""
    line = raw.rstrip("\r\n").rstrip()
    if "\t" in line:
        return None, "TAB characters are not allowed in the 80-column format"
    if not line.isascii():
        return None, "non-ASCII characters in an 80-column record"
    if len(line) > 80:
        return None, f"{len(line)} columns: an MPC record has 80"
    return line.rjust(80), ""


def read_mpc80_text(text: str, *, sites=None, obscodes=None, sigma_rad: float | None = None,
                    weighting: str | None = _weights.SCHEME, strict: bool = False, source: str = "<string>",
                    require: bool = True) -> ReadResult:
    """Read MPC 80-column optical observations from a string (module doc for the rules).

    Parameters
    ----------
    sites : mapping or path, optional
        The user's station table (name -> Site or {lat_deg, lon_deg, h_m}); wins over the codes.
    obscodes : mapping, optional
        MPC code -> Site (e.g. :func:`~hpgm_ros.formats.obscodes.load_obscodes` of a newer list);
        replaces the packaged list when given.
    sigma_rad : float, optional
        One-sigma per angle (rad, of each angle itself) for every line; None: the weighting scheme.
    weighting : str or None
        ``"veres2017"`` (default) or None (then ``sigma_rad``, or the reader's default 1.5").
    strict : bool
        Raise on the first refused line instead of counting it.
    require : bool
        Raise if no observation could be read.
    """
    if sigma_rad is not None and check_sigma_rad(sigma_rad) is not None:
        raise ValueError(check_sigma_rad(sigma_rad))
    if text.startswith("\ufeff"):  # a UTF-8 byte-order mark is not content
        text = text[1:]
    if weighting not in (None, _weights.SCHEME):
        raise ValueError(f"weighting must be {_weights.SCHEME!r} or None, got {weighting!r}")
    lookup = site_lookup(sites, obscodes)
    result = ReadResult(source=source, format="mpc80")

    def refuse(reason, detail, line):
        if strict:
            raise FormatError(reason, detail, line, source)
        result.refuse(reason, detail, line)

    records: list[tuple[int, str]] = []
    for lineno, raw in enumerate(split_lines(text), start=1):
        if _is_skipped(raw):
            if raw.strip() and not raw.strip().startswith("#"):
                result.ignored["header_record"] += 1
            continue
        rec, why = _prepare(raw)
        if rec is None:
            refuse("bad_line", why, lineno)
            continue
        records.append((lineno, rec))

    i = 0
    while i < len(records):
        lineno, rec = records[i]
        i += 1
        note2 = rec[14]
        paired = False
        if note2 in _PAIRS and i < len(records):
            nxt = records[i][1]
            if nxt[14] == _PAIRS[note2] and nxt[15:32] == rec[15:32] and nxt[77:80] == rec[77:80]:
                i += 1  # the second record belongs to this observation
                paired = True
        if note2 == "T" and paired:
            refuse("space_based_observer", "a space-based observer (note 2 'T' with a 't' second record): "
                   "not supported", lineno)
            continue
        if note2 in NOTE2_REFUSED:
            reason, detail = NOTE2_REFUSED[note2]
            if note2.islower() or note2 == "t":
                detail += " (a second record without its first)"
            refuse(reason, detail, lineno)
            continue
        if note2 not in NOTE2_ACCEPTED:
            refuse("unknown_note2", f"note 2 (column 15) {note2!r} is not an MPC code", lineno)
            continue
        code = rec[77:80]
        if not _CODE.fullmatch(code):
            refuse("bad_line", f"columns 78-80 {code!r} are not an observatory code", lineno)
            continue
        try:
            epoch, unit_s = parse_mpc80_date(rec[15:32])
        except ValueError as exc:
            refuse("bad_epoch", f"columns 16-32: {exc}", lineno)
            continue
        try:
            ra, dec = _parse_ra_deg(rec[32:44]), _parse_dec_deg(rec[44:56])
        except ValueError as exc:
            refuse("bad_angle", f"columns 33-56: {exc}", lineno)
            continue
        if not (0.0 <= ra < 360.0 and -90.0 <= dec <= 90.0):
            refuse("angle_out_of_range", f"ra = {ra}, dec = {dec} deg outside [0, 360) x [-90, 90]", lineno)
            continue
        site, why = lookup(code)
        if site is None:
            refuse(why[0], why[1], lineno)
            continue
        dec_rad = math.radians(dec)
        if sigma_rad is not None or weighting is None:
            s = float(sigma_rad if sigma_rad is not None else DEFAULT_SIGMA_RAD)
            sig, src = (s, s), "default"
        else:
            cos_dec = math.cos(dec_rad)
            if cos_dec < 1e-6:
                refuse("pole", f"dec = {dec} deg: the RA sigma sigma(RA cos dec) / cos(dec) is unbounded", lineno)
                continue
            s = _weights.mpc_sigma_arcsec(code, epoch, note2, rec[71], rec[13]) * ARCSEC_RAD
            sig, src = (s / cos_dec, s), weighting
        result.observations.append(Observation(
            epoch_utc=epoch, kind="radec", z_rad=np.array([math.radians(ra), dec_rad]), sigma_rad=np.array(sig), site=site,
            station=code, frame="ICRF", object_id=unpack_designation(rec[:12]), line=lineno,
            sigma_from_file=False, sigma_time_s=_weights.time_sigma_s(unit_s), sigma_source=src))
    return result.finish(require)


def read_mpc80(path, **kw) -> ReadResult:
    """Read an MPC 80-column file; keywords as :func:`read_mpc80_text`."""
    return read_capped_file(path, read_mpc80_text, **kw)
