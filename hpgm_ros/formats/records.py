"""What every reader returns: observations with exact UTC epochs, and the account of what was refused.

An :class:`Observation` is an :class:`~hpgm_ros.sensors.measurement.AnglesMeasurement` without its
time origin: the UTC epoch (:class:`~hpgm_ros.formats.utc.UtcEpoch`, exact) plus the angles, sigmas,
kind and site. :func:`to_measurements` makes the project's measurements from them once the frame
epoch is known (``t_s`` = SI seconds from that epoch, leap seconds counted).

A reader refuses a malformed file with :class:`FormatError` (line number and reason). A file that is
half good gives the good half: :class:`ReadResult` holds the observations and counts the refused
ones by reason (``rejected``), with the first few problems kept for the message (``problems``).
"""
from __future__ import annotations

import math
import pathlib
import re
from collections import Counter
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site
from hpgm_ros.fileio import DEFAULT_MAX_BYTES, FileTooLargeError, NotRegularFileError, read_bytes_capped, safe_text
from hpgm_ros.formats.utc import UtcEpoch, epoch_of
from hpgm_ros.sensors.measurement import ANGLE_KINDS, AnglesMeasurement

__all__ = ["FormatError", "Observation", "ReadResult", "to_measurements", "merge", "parse_real", "read_source_text",
           "split_lines", "read_capped_file", "check_observation_count", "precheck_observation_count", "check_sigma_rad",
           "DEFAULT_MAX_OBSERVATIONS", "SIGMA_MIN_RAD", "SIGMA_MAX_RAD", "DEFAULT_MAX_BYTES"]

#: re.ASCII: ``\d`` is [0-9] only (Python's ``float`` reads Arabic-Indic or fullwidth digits too).
_REAL = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?", re.ASCII)


def parse_real(text: str) -> float:
    """A decimal real as the formats write them (no nan/inf, hex, '_' or non-ASCII digits); ValueError otherwise."""
    t = text.strip()
    if len(t) > 64 or not _REAL.fullmatch(t):
        raise ValueError(f"{text[:40]!r} is not a number")
    v = float(t)
    if not math.isfinite(v):
        raise ValueError(f"{text[:40]!r} is not finite")
    return v


#: How many problems a ReadResult keeps verbatim (all are counted).
MAX_PROBLEMS = 50
#: Default cap of the observations one file may give (``max_observations`` of the readers raises it).
DEFAULT_MAX_OBSERVATIONS = 100_000
#: Bounds of an observation's one-sigma angle noise, rad, that the readers accept (file values and
#: the default ``sigma_rad``): 1e-4 arcsec (0.1 mas, below the best single-epoch astrometry,
#: Gaia's) to 10 deg (an angles observation noisier than that carries no usable direction).
#: Outside them a sigma is refused (reason ``bad_uncertainty``): 1e-300 rad would make one
#: observation outweigh every other by 1e590, 1e300 rad makes it weightless but counted as used.
SIGMA_MIN_RAD = 1e-4 * ARCSEC_RAD
SIGMA_MAX_RAD = math.radians(10.0)


def check_sigma_rad(value, what: str = "sigma_rad") -> str | None:
    """Why ``value`` (rad) is not an acceptable one-sigma angle noise, None if it is."""
    if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)):
        return f"{what} must be a finite number, got {safe_text(value)}"
    if not SIGMA_MIN_RAD <= value <= SIGMA_MAX_RAD:
        return (f"{what} = {value:.6g} rad ({value / ARCSEC_RAD:.6g} arcsec) is outside "
                f"[{SIGMA_MIN_RAD / ARCSEC_RAD:g} arcsec, {math.degrees(SIGMA_MAX_RAD):g} deg]")
    return None


def split_lines(text: str) -> list[str]:
    """Lines of a text file: split at LF, CR LF or CR only.

    Not :meth:`str.splitlines`, which also splits at U+2028/U+2029, NEL, VT, FF and the
    information separators: in a comment they are text, not line ends.
    """
    return re.split(r"\r\n|\r|\n", text)


def read_source_text(path, max_bytes: int = DEFAULT_MAX_BYTES) -> str:
    """The UTF-8 text of an observation or product file, read safely (:mod:`hpgm_ros.fileio`).

    A FIFO, device, directory or socket raises :class:`FormatError` ``not_regular_file`` (the
    open never blocks), more than ``max_bytes`` bytes ``too_large`` (no more than that is read),
    invalid UTF-8 ``not_text``. A UTF-8 byte-order mark at the start is dropped. ``OSError``
    (missing file, permissions) passes through.
    """
    source = safe_text(str(path), 200, quote=False)
    try:
        data = read_bytes_capped(path, max_bytes)
    except FileTooLargeError as exc:
        raise FormatError("too_large", str(exc.strerror), None, source) from None
    except NotRegularFileError as exc:
        raise FormatError("not_regular_file", str(exc.strerror), None, source) from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError("not_text", f"not UTF-8 text: {exc}", None, source) from None
    return text[1:] if text.startswith("\ufeff") else text


def precheck_observation_count(text: str, max_observations: int | None, source: str = "<string>") -> None:
    """Refuse, before parsing, a text that must hold more than ``2 * max_observations`` records.

    A cheap upper bound of the records: XML ``<observation``/``<optical`` elements, else lines (a
    TDM KVN observation takes two lines, an ADES PSV or MPC one). Parsing a million lines takes
    minutes and a gigabyte before :func:`check_observation_count` could refuse them; within the
    factor 2 the exact count decides after parsing.
    """
    if max_observations is None:
        return
    limit = 2 * max_observations + 1000
    if text.lstrip()[:1] == "<":
        n, what = text.count("<observation") + text.count("<optical"), "observation elements"
    else:
        n, what = text.count("\n") + 1, "lines"
    if n > limit:
        raise FormatError("too_many_observations", f"{n} {what}, more than {limit} for the cap of {max_observations} "
                          "observations (raise max_observations / --max-input-observations to read them)", None, source)


def check_observation_count(result: "ReadResult", max_observations: int | None) -> "ReadResult":
    """Refuse a file that gives more than ``max_observations`` observations (``too_many_observations``)."""
    if max_observations is not None and len(result.observations) > max_observations:
        raise FormatError("too_many_observations", f"{len(result.observations)} observations, more than the cap of "
                          f"{max_observations} (raise max_observations / --max-input-observations to read them)",
                          None, result.source)
    return result


def read_capped_file(path, parse_text, *, max_bytes: int = DEFAULT_MAX_BYTES,
                     max_observations: int | None = DEFAULT_MAX_OBSERVATIONS, **kw) -> "ReadResult":
    """``parse_text(text, source=str(path), **kw)`` of a file read by :func:`read_source_text` (a regular
    file of at most ``max_bytes`` bytes), with more than ``max_observations`` observations refused
    before parsing (:func:`precheck_observation_count`) and after it (:func:`check_observation_count`)."""
    p = pathlib.Path(path)
    text = read_source_text(p, max_bytes)
    precheck_observation_count(text, max_observations, str(p))
    return check_observation_count(parse_text(text, source=str(p), **kw), max_observations)


class FormatError(ValueError):
    """A file (or one line of it) that does not follow its format.

    Attributes
    ----------
    line : int or None
        1-based line number in the file (None: the file as a whole).
    reason : str
        Short machine-readable reason code (e.g. ``"bad_epoch"``), used to count rejections.
    detail : str
        Human-readable explanation.
    source : str
        File name (or ``"<string>"``).
    """

    def __init__(self, reason: str, detail: str = "", line: int | None = None, source: str = "<string>"):
        self.reason = reason
        self.detail = detail or reason
        self.line = line
        self.source = source
        where = f"{source}:{line}" if line is not None else source
        super().__init__(f"{where}: {self.detail} [{reason}]")


@dataclass(frozen=True, eq=False)
class Observation:
    """One angles observation read from a file, with its exact UTC epoch.

    Attributes
    ----------
    epoch_utc : UtcEpoch
        When (UTC, exact to 1 ns).
    kind : str
        ``"azel"`` (topocentric azimuth from North toward East, elevation) or ``"radec"``
        (topocentric right ascension and declination in ``frame``).
    z_rad : ndarray (2,)
        The angles, rad (azimuth / RA wrapped into [0, 2 pi)).
    sigma_rad : ndarray (2,)
        One-sigma noise of each angle, rad (for RADEC the sigma of RA itself, not of RA cos(dec)).
    site : Site
        Observer (geodetic WGS-84).
    station : str
        Station name as the file gives it (TDM ``PARTICIPANT_1``, ADES ``stn``).
    frame : str
        ``"TOPOCENTRIC"`` for AZEL; the RA/Dec reference frame (``"EME2000"``, ``"ICRF"``, ``"GCRF"``).
    object_id : str
        The observed object as the file names it ("" if none).
    line : int
        1-based line of the file it came from (of the first angle for a TDM pair).
    sigma_from_file : bool
        True if the file gave the uncertainty, False if the reader's default was used.
    sigma_time_s : float
        One-sigma uncertainty of the epoch, s (0: none stated). From ADES ``rmsTime``, or for an MPC
        80-column line the rounding of its printed time (:mod:`hpgm_ros.formats.weights`). The
        angle sigmas do not include it: a consumer adds (rate x sigma_time_s) with the object's
        apparent angular rate.
    sigma_source : str
        Where ``sigma_rad`` came from: ``"file"`` (the file stated it), the name of the weighting
        scheme that gave it (e.g. ``"veres2017"``), or ``"default"`` (the reader's ``sigma_rad``).
    """

    epoch_utc: UtcEpoch
    kind: str
    z_rad: np.ndarray
    sigma_rad: np.ndarray
    site: Site
    station: str = ""
    frame: str = "TOPOCENTRIC"
    object_id: str = ""
    line: int = 0
    sigma_from_file: bool = False
    sigma_time_s: float = 0.0
    sigma_source: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ANGLE_KINDS:
            raise ValueError(f"Observation.kind must be one of {ANGLE_KINDS}, got {self.kind!r}")
        z = np.array(self.z_rad, dtype=float).reshape(2)
        s = np.array(self.sigma_rad, dtype=float).reshape(-1)
        s = np.repeat(s, 2) if s.size == 1 else s.reshape(2)
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(s)) and np.all(s > 0.0)):
            raise ValueError(f"Observation needs finite angles and sigmas > 0, got z={z}, sigma={s}")
        if not -math.pi / 2 <= z[1] <= math.pi / 2:
            raise ValueError(f"Observation second angle {z[1]} rad is outside [-pi/2, pi/2]")
        st = float(self.sigma_time_s)
        if not (math.isfinite(st) and st >= 0.0):
            raise ValueError(f"Observation.sigma_time_s must be finite and >= 0, got {self.sigma_time_s!r}")
        object.__setattr__(self, "sigma_time_s", st)
        if not self.sigma_source:
            object.__setattr__(self, "sigma_source", "file" if self.sigma_from_file else "default")
        z.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "z_rad", z)
        object.__setattr__(self, "sigma_rad", s)

    def __eq__(self, other) -> bool:
        if not isinstance(other, Observation):
            return NotImplemented
        return (self.epoch_utc == other.epoch_utc and self.kind == other.kind and self.site == other.site
                and np.array_equal(self.z_rad, other.z_rad) and np.array_equal(self.sigma_rad, other.sigma_rad)
                and (self.station, self.frame, self.object_id) == (other.station, other.frame, other.object_id))

    def __hash__(self) -> int:
        return hash((self.epoch_utc, self.kind, self.z_rad.tobytes(), self.station))

    @classmethod
    def from_measurement(cls, m: AnglesMeasurement, epoch, *, site: Site | None = None, station: str = "",
                         frame: str | None = None, object_id: str = "") -> "Observation":
        """The observation of a measurement whose ``t_s`` counts SI seconds from ``epoch`` (rounded to 1 ns).

        ``site`` defaults to the measurement's own; ``frame`` to ``"TOPOCENTRIC"`` (azel) or
        ``"GCRF"`` (radec). The inverse of :meth:`measurement` up to that rounding.
        """
        where = site if site is not None else m.site
        if where is None:
            raise ValueError("the measurement has no site: pass site=")
        z = np.array(m.z, dtype=float)
        z[0] = z[0] % (2.0 * math.pi)
        return cls(epoch_utc=epoch_of(epoch).plus_seconds(m.t_s), kind=m.kind, z_rad=z, sigma_rad=m.sigma_rad,
                   site=where, station=station,
                   frame=frame or ("TOPOCENTRIC" if m.kind == "azel" else "GCRF"), object_id=object_id)

    def measurement(self, epoch) -> AnglesMeasurement:
        """The project's measurement, ``t_s`` = SI seconds from ``epoch`` (UtcEpoch or aware datetime)."""
        t_s = self.epoch_utc.seconds_since(epoch_of(epoch))
        return AnglesMeasurement(t_s=t_s, z=self.z_rad, sigma_rad=self.sigma_rad, kind=self.kind, site=self.site)

    def as_dict(self) -> dict:
        return {"epoch_utc": str(self.epoch_utc), "kind": self.kind, "z_rad": [float(v) for v in self.z_rad],
                "sigma_rad": [float(v) for v in self.sigma_rad], "site": self.site.as_dict(),
                "station": self.station, "frame": self.frame, "object_id": self.object_id, "line": self.line,
                "sigma_time_s": self.sigma_time_s, "sigma_source": self.sigma_source}


@dataclass
class ReadResult:
    """Observations read from one file and the account of what was refused.

    Attributes
    ----------
    observations : list of Observation
        In file order (use :func:`merge` for epoch order across files).
    rejected : Counter
        Refused observations (data lines) by reason code.
    problems : list of FormatError
        The first :data:`MAX_PROBLEMS` refusals, with line numbers.
    ignored : Counter
        Data keywords that are valid in the format but carry nothing we use (e.g. TDM ``RANGE``).
    source : str
        File name.
    format : str
        ``"tdm-kvn"``, ``"tdm-xml"``, ``"ades-psv"``, ``"ades-xml"`` or ``"mpc80"``.
    """

    source: str = "<string>"
    format: str = ""
    observations: list = field(default_factory=list)
    rejected: Counter = field(default_factory=Counter)
    problems: list = field(default_factory=list)
    ignored: Counter = field(default_factory=Counter)

    def refuse(self, reason: str, detail: str, line: int | None, count: int = 1) -> None:
        """Count ``count`` refused observations for ``reason`` (and keep the first problems)."""
        self.rejected[reason] += count
        if len(self.problems) < MAX_PROBLEMS:
            self.problems.append(FormatError(reason, detail, line, self.source))

    @property
    def n_rejected(self) -> int:
        return int(sum(self.rejected.values()))

    def measurements(self, epoch) -> list[AnglesMeasurement]:
        """:func:`to_measurements` of these observations."""
        return to_measurements(self.observations, epoch)

    def summary(self) -> dict:
        """JSON-ready counts: ``n_observations`` (read + refused), ``n_read``, ``n_rejected``, ``rejected``."""
        return {"source": self.source, "format": self.format,
                "n_observations": len(self.observations) + self.n_rejected, "n_read": len(self.observations),
                "n_rejected": self.n_rejected, "rejected": dict(sorted(self.rejected.items())),
                "ignored": dict(sorted(self.ignored.items()))}

    def finish(self, require: bool = True) -> "ReadResult":
        """Refuse the whole file if nothing usable was read (raise the first problem, or "empty")."""
        if require and not self.observations:
            if self.problems:
                first = self.problems[0]
                raise FormatError(first.reason, f"no usable observation; first problem: {first.detail}",
                                  first.line, self.source)
            raise FormatError("no_observations", "the file holds no angle observation", None, self.source)
        return self


def to_measurements(observations: Iterable[Observation], epoch) -> list[AnglesMeasurement]:
    """Measurements relative to ``epoch`` (UtcEpoch or aware datetime): ``t_s`` = SI seconds after it."""
    e = epoch_of(epoch)
    return [o.measurement(e) for o in observations]


def merge(*results: ReadResult) -> list[Observation]:
    """Observations of several files in epoch order (stable: equal epochs keep file order)."""
    obs = [o for r in results for o in r.observations]
    return sorted(obs, key=lambda o: o.epoch_utc)
