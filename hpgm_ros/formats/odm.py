"""CCSDS Orbit Data Messages (CCSDS 502.0-B-3) out: OEM and OPM in KVN with covariance; the full mixture
beside them as JSON; an OEM reader (for truth files and round trips).

* :func:`write_oem`: one segment, ``CENTER_NAME = EARTH``, ``REF_FRAME`` GCRF/EME2000/ICRF,
  ``TIME_SYSTEM = UTC``; a state (km, km/s) at each epoch and, where given, a ``COVARIANCE`` block
  at that epoch (lower triangle, km**2, km**2/s, km**2/s**2). The state and covariance are the
  moment-matched Gaussian of the posterior mixture (mean and covariance arrays in, so any
  estimator can use it).
* :class:`OemAppender`: the same OEM grown one update at a time (one segment per epoch, each
  appended and flushed whole), for a tracker that writes as it goes (the ``oem_file`` parameter).
* :func:`write_opm`: one epoch, state and covariance (the latest estimate).
* :func:`write_mixture_json`: the full Gaussian mixture at each epoch (weights, means, covariances).
  CCSDS has no slot for a mixture. We chose **one JSON file beside the OEM** over one OPM per
  component: an OPM per component and epoch multiplies files (K x M), a weight in a ``COMMENT`` is
  free text no CCSDS tool reads, and the components of one epoch would be scattered over files.
  The JSON keeps every epoch's mixture in one document, with the same epochs, frame and units as
  the OEM, and floats written with 17 significant digits (exact round trip). Schema
  ``hpgm_ros.mixture/1``:
  ``{"schema", "object_name", "object_id", "center_name", "ref_frame", "time_system": "UTC",
  "units": {...}, "epochs": [{"epoch": ISO, "weights": [K], "means": [K][6], "covs": [K][6][6]}]}``;
  optionally ``"covariance_basis"`` (what the covariances carry) and per epoch ``"consider_cov"``
  [6][6] (a share already added to every component's covariance: ``track``'s consider parameters).

Numbers are written with 16 digits after the point in exponent form (17 significant digits), so
a reader gets back the very float written.
"""
from __future__ import annotations

import json
import os
import pathlib
import re
from dataclasses import dataclass
from datetime import datetime, timezone

import numpy as np

from hpgm_ros.fileio import DEFAULT_MAX_BYTES, open_append, read_text_capped, safe_write_text
from hpgm_ros.formats.records import FormatError, parse_real, split_lines
from hpgm_ros.formats.utc import UtcEpoch, epoch_of, parse_epoch

__all__ = ["OEM_FRAMES", "OemAppender", "write_oem", "write_opm", "write_mixture_json", "read_mixture_json", "read_oem",
           "OemSegment", "MIXTURE_SCHEMA"]

#: Inertial frames an OEM/OPM may name for our ECI states.
OEM_FRAMES = ("GCRF", "EME2000", "ICRF")
MIXTURE_SCHEMA = "hpgm_ros.mixture/1"
_COV_NAMES = ("X", "Y", "Z", "X_DOT", "Y_DOT", "Z_DOT")
_NAME = re.compile(r"[A-Za-z0-9_.\-+ ()/]{1,80}")


def _f(x: float) -> str:
    return f"{float(x):.16e}"


def _check_name(label: str, value: str) -> str:
    if not isinstance(value, str) or not _NAME.fullmatch(value) or value != value.strip():
        raise ValueError(f"{label} {value!r} cannot be written in KVN (letters, digits, _.-+ ()/ only)")
    return value


def _states_covs(epochs, means_km, covs):
    eps = [epoch_of(e) for e in epochs]
    x = np.asarray(means_km, dtype=float).reshape(len(eps), 6)
    if not np.all(np.isfinite(x)):
        raise ValueError("states must be finite")
    if any(b <= a for a, b in zip(eps, eps[1:], strict=False)):
        raise ValueError("OEM epochs must increase strictly")
    if covs is None:
        cs = [None] * len(eps)
    else:
        cs = []
        for c in (list(covs) if not isinstance(covs, np.ndarray) else list(covs.reshape(len(eps), 6, 6))):
            if c is None:
                cs.append(None)
                continue
            c = np.asarray(c, dtype=float).reshape(6, 6)
            if not (np.all(np.isfinite(c)) and np.allclose(c, c.T, rtol=1e-9, atol=0.0)):
                raise ValueError("covariances must be finite and symmetric")
            cs.append(0.5 * (c + c.T))
        if len(cs) != len(eps):
            raise ValueError(f"{len(cs)} covariances for {len(eps)} epochs")
    return eps, x, cs


def _header(kind: str, originator: str, creation_date, comments) -> list[str]:
    created = (creation_date or datetime.now(timezone.utc)).astimezone(timezone.utc)
    out = [f"CCSDS_{kind}_VERS = 3.0"]
    out += [f"COMMENT {c}" for c in comments]
    out += [f"CREATION_DATE = {created.strftime('%Y-%m-%dT%H:%M:%S')}", f"ORIGINATOR = {_check_name('ORIGINATOR', originator)}"]
    return out


def _cov_lines(c: np.ndarray) -> list[str]:
    return [" ".join(_f(c[i, j]) for j in range(i + 1)) for i in range(6)]


def write_oem(epochs, means_km, covs=None, path=None, *, object_name: str = "UNKNOWN", object_id: str = "UNKNOWN",
              ref_frame: str = "GCRF", originator: str = "HPGM_ROS", creation_date: datetime | None = None,
              comments=(), decimals: int = 9) -> str:
    """Write an OEM (KVN): states at ``epochs`` and a COVARIANCE block where ``covs[i]`` is not None.

    Parameters
    ----------
    epochs : sequence of UtcEpoch (or aware datetime / UTC ISO string), strictly increasing.
    means_km : array (M, 6)
        States in ``ref_frame``, km and km/s.
    covs : array (M, 6, 6) or sequence of (6, 6) arrays / None, optional
        Covariances, km**2, km**2/s, km**2/s**2.
    """
    if ref_frame not in OEM_FRAMES:
        raise ValueError(f"ref_frame must be one of {OEM_FRAMES}, got {ref_frame!r}")
    eps, x, cs = _states_covs(epochs, means_km, covs)
    if not eps:
        raise ValueError("write_oem needs at least one epoch")
    out = _header("OEM", originator, creation_date, comments)
    out += ["", "META_START", f"OBJECT_NAME = {_check_name('OBJECT_NAME', object_name)}",
            f"OBJECT_ID = {_check_name('OBJECT_ID', object_id)}", "CENTER_NAME = EARTH", f"REF_FRAME = {ref_frame}",
            "TIME_SYSTEM = UTC", f"START_TIME = {eps[0].iso(decimals)}", f"STOP_TIME = {eps[-1].iso(decimals)}",
            "META_STOP", ""]
    out += [f"{e.iso(decimals)} " + " ".join(_f(v) for v in row) for e, row in zip(eps, x, strict=True)]
    if any(c is not None for c in cs):
        out += ["", "COVARIANCE_START"]
        for e, c in zip(eps, cs, strict=True):
            if c is None:
                continue
            out += [f"EPOCH = {e.iso(decimals)}", f"COV_REF_FRAME = {ref_frame}"] + _cov_lines(c)
        out += ["COVARIANCE_STOP"]
    text = "\n".join(out) + "\n"
    if path is not None:
        safe_write_text(path, text)
    return text


def _oem_segment(e: UtcEpoch, x: np.ndarray, c: np.ndarray | None, *, object_name: str, object_id: str,
                 ref_frame: str, decimals: int) -> list[str]:
    out = ["META_START", f"OBJECT_NAME = {object_name}", f"OBJECT_ID = {object_id}", "CENTER_NAME = EARTH",
           f"REF_FRAME = {ref_frame}", "TIME_SYSTEM = UTC", f"START_TIME = {e.iso(decimals)}",
           f"STOP_TIME = {e.iso(decimals)}", "META_STOP", "", f"{e.iso(decimals)} " + " ".join(_f(v) for v in x)]
    if c is not None:
        out += ["", "COVARIANCE_START", f"EPOCH = {e.iso(decimals)}", f"COV_REF_FRAME = {ref_frame}"]
        out += _cov_lines(c) + ["COVARIANCE_STOP"]
    return out + [""]


class OemAppender:
    """An OEM file grown one estimate at a time: each :meth:`append` adds one segment (metadata, the
    state at that epoch, its COVARIANCE block), written whole, flushed and fsynced, so a crash leaves
    a valid OEM of the updates so far (at most the last segment cut, which a reader refuses).

    The header is written when the file is new or empty; an existing OEM is continued (epochs must
    keep increasing across appends of one appender; a resumed tracker passes ``last_epoch``).
    Each append opens the file with :func:`hpgm_ros.fileio.open_append` (never through a symbolic
    link, never a FIFO, device or hard-linked file: :class:`~hpgm_ros.fileio.NotRegularFileError`)
    and writes the segment with ``os.write``; a failed write is cut back (no partial segment).
    """

    def __init__(self, path, *, object_name: str = "UNKNOWN", object_id: str = "UNKNOWN", ref_frame: str = "GCRF",
                 originator: str = "HPGM_ROS", decimals: int = 9, last_epoch=None):
        if ref_frame not in OEM_FRAMES:
            raise ValueError(f"ref_frame must be one of {OEM_FRAMES}, got {ref_frame!r}")
        self.path = pathlib.Path(path)
        self.object_name = _check_name("OBJECT_NAME", object_name)
        self.object_id = _check_name("OBJECT_ID", object_id)
        self.originator = _check_name("ORIGINATOR", originator)
        self.ref_frame, self.decimals = ref_frame, decimals
        self.last_epoch = None if last_epoch is None else epoch_of(last_epoch)

    def append(self, epoch, mean_km, cov=None) -> None:
        """Append the state (km, km/s) and covariance (km**2, ...; None: no block) at ``epoch``."""
        eps, x, cs = _states_covs([epoch], mean_km, None if cov is None else [cov])
        if self.last_epoch is not None and eps[0] <= self.last_epoch:
            raise ValueError(f"OEM epochs must increase: {eps[0]} after {self.last_epoch}")
        lines = _oem_segment(eps[0], x[0], cs[0], object_name=self.object_name, object_id=self.object_id,
                              ref_frame=self.ref_frame, decimals=self.decimals)
        fd = open_append(self.path)  # never through a link, never a FIFO or a hard-linked file
        try:
            start = os.lseek(fd, 0, os.SEEK_END)
            if start == 0:  # a new or empty file: the header first
                lines = _header("OEM", self.originator, None, ()) + [""] + lines
            data = ("\n".join(lines) + "\n").encode("utf-8")
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            except OSError:
                try:  # no partial segment left behind (a full disk)
                    os.ftruncate(fd, start)
                except OSError:
                    pass
                raise
        finally:
            os.close(fd)
        self.last_epoch = eps[0]


def write_opm(epoch, mean_km, cov=None, path=None, *, object_name: str = "UNKNOWN", object_id: str = "UNKNOWN",
              ref_frame: str = "GCRF", originator: str = "HPGM_ROS", creation_date: datetime | None = None,
              comments=(), decimals: int = 9) -> str:
    """Write an OPM (KVN): the state (km, km/s) at ``epoch`` and its covariance (km**2, ...) if given."""
    if ref_frame not in OEM_FRAMES:
        raise ValueError(f"ref_frame must be one of {OEM_FRAMES}, got {ref_frame!r}")
    eps, x, cs = _states_covs([epoch], mean_km, None if cov is None else [cov])
    e, s, c = eps[0], x[0], cs[0]
    out = _header("OPM", originator, creation_date, comments)
    out += ["", f"OBJECT_NAME = {_check_name('OBJECT_NAME', object_name)}",
            f"OBJECT_ID = {_check_name('OBJECT_ID', object_id)}", "CENTER_NAME = EARTH", f"REF_FRAME = {ref_frame}",
            "TIME_SYSTEM = UTC", "", f"EPOCH = {e.iso(decimals)}"]
    units = ["km"] * 3 + ["km/s"] * 3
    out += [f"{n} = {_f(v)} [{u}]" for n, v, u in zip(_COV_NAMES, s, units, strict=True)]
    if c is not None:
        out += ["", f"COV_REF_FRAME = {ref_frame}"]
        for i in range(6):
            for j in range(i + 1):
                unit = "km**2" if i < 3 else ("km**2/s" if j < 3 else "km**2/s**2")
                out.append(f"C{_COV_NAMES[i]}_{_COV_NAMES[j]} = {_f(c[i, j])} [{unit}]")
    text = "\n".join(out) + "\n"
    if path is not None:
        safe_write_text(path, text)
    return text


def write_mixture_json(epochs, mixtures, path=None, *, object_name: str = "UNKNOWN", object_id: str = "UNKNOWN",
                       ref_frame: str = "GCRF", decimals: int = 9, consider_covs=None,
                       covariance_basis: dict | None = None) -> str:
    """The full mixture at each epoch as JSON (schema :data:`MIXTURE_SCHEMA`, see the module doc).

    ``mixtures[i]`` is a GaussianMixture (``weights (K,)``, ``means (K, 6)`` km, km/s,
    ``covs (K, 6, 6)``) or a ``(weights, means, covs)`` tuple. ``consider_covs[i]`` (6, 6) or None:
    a covariance added to every component of epoch ``i`` (the mixture convolved with ``N(0, C)``:
    its moment-matched covariance gains ``C``, the OEM's block), written as that epoch's
    ``consider_cov`` (the components' own covariances are ``covs - consider_cov``);
    ``covariance_basis``: a JSON object written as the document's ``covariance_basis``.
    """
    if ref_frame not in OEM_FRAMES:
        raise ValueError(f"ref_frame must be one of {OEM_FRAMES}, got {ref_frame!r}")
    eps = [epoch_of(e) for e in epochs]
    mix = list(mixtures)
    if len(mix) != len(eps):
        raise ValueError(f"{len(mix)} mixtures for {len(eps)} epochs")
    extra = [None] * len(eps) if consider_covs is None else list(consider_covs)
    if len(extra) != len(eps):
        raise ValueError(f"{len(extra)} consider covariances for {len(eps)} epochs")
    records = []
    for e, m, C in zip(eps, mix, extra, strict=True):
        w, mu, P = (m.weights, m.means, m.covs) if hasattr(m, "weights") else m
        w = np.asarray(w, dtype=float).reshape(-1)
        k = w.size
        mu = np.asarray(mu, dtype=float).reshape(k, 6)
        P = np.asarray(P, dtype=float).reshape(k, 6, 6)
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(mu)) and np.all(np.isfinite(P))):
            raise ValueError("mixture arrays must be finite")
        rec = {"epoch": e.iso(decimals), "weights": [float(v) for v in w], "means": mu.tolist()}
        if C is not None:
            C = np.asarray(C, dtype=float).reshape(6, 6)
            if not np.all(np.isfinite(C)):
                raise ValueError("consider covariances must be finite")
            P = P + C[None]
            rec["consider_cov"] = C.tolist()
        rec["covs"] = P.tolist()
        records.append(rec)
    doc = {"schema": MIXTURE_SCHEMA, "object_name": object_name, "object_id": object_id, "center_name": "EARTH",
           "ref_frame": ref_frame, "time_system": "UTC",
           "units": {"means": ["km", "km", "km", "km/s", "km/s", "km/s"],
                     "covs": "km**2, km**2/s, km**2/s**2 (as the OEM COVARIANCE blocks)"},
           "epochs": records}
    if covariance_basis is not None:
        doc["covariance_basis"] = covariance_basis
    text = json.dumps(doc, indent=1) + "\n"  # json writes floats with repr: exact round trip
    if path is not None:
        safe_write_text(path, text)
    return text


def read_mixture_json(path) -> dict:
    """Read :func:`write_mixture_json` output: the document with ``epochs[i]`` holding ``epoch``
    (UtcEpoch), ``weights (K,)``, ``means (K, 6)``, ``covs (K, 6, 6)`` arrays (and ``consider_cov``
    (6, 6) where written)."""
    doc = json.loads(read_text_capped(path))
    if not isinstance(doc, dict) or doc.get("schema") != MIXTURE_SCHEMA:
        raise ValueError(f"{path}: not a {MIXTURE_SCHEMA} document")
    for r in doc["epochs"]:
        r["epoch"] = parse_epoch(r["epoch"], "UTC")
        r["weights"] = np.asarray(r["weights"], dtype=float)
        k = r["weights"].size
        r["means"] = np.asarray(r["means"], dtype=float).reshape(k, 6)
        r["covs"] = np.asarray(r["covs"], dtype=float).reshape(k, 6, 6)
        if r.get("consider_cov") is not None:
            r["consider_cov"] = np.asarray(r["consider_cov"], dtype=float).reshape(6, 6)
    return doc


# ------------------------------------------------------------------------------------- OEM reader
@dataclass(frozen=True)
class OemSegment:
    """One OEM segment: metadata, epochs (UTC), states (M, 6) km, km/s, covariances by epoch.

    ``covs[epoch]`` is the (6, 6) matrix as printed (km**2, km**2/s, km**2/s**2) in the frame
    ``cov_frames[epoch]`` (``COV_REF_FRAME``, else the segment's ``REF_FRAME``): a local frame
    such as ``RTN`` is reported, not rotated.
    """

    metadata: dict
    epochs: tuple
    states_km: np.ndarray
    covs: dict  # UtcEpoch -> (6, 6) array
    cov_frames: dict | None = None  # UtcEpoch -> frame name

    def state_at(self, epoch) -> np.ndarray:
        """The state at exactly this epoch (KeyError if the segment has none there)."""
        e = epoch_of(epoch)
        return self.states_km[self.epochs.index(e)]


def read_oem(path=None, *, text: str | None = None, max_bytes: int = DEFAULT_MAX_BYTES) -> list[OemSegment]:
    """Read a KVN OEM (versions 1.0-3.0) in a UTC, TAI, TT or GPS time system: its segments.

    Accelerations (9-column lines) are dropped. Raises :class:`FormatError` with the line. A file
    is read with :func:`hpgm_ros.fileio.read_text_capped` (a regular file of at most ``max_bytes``:
    :class:`~hpgm_ros.fileio.UnsafeFileError`, an ``OSError``, otherwise).
    """
    source = "<string>" if path is None else str(path)
    if text is None:
        text = read_text_capped(path, max_bytes)
    segments: list[OemSegment] = []
    state = "start"
    meta: dict = {}
    epochs: list = []
    rows: list = []
    covs: dict = {}
    cov_frames: dict = {}
    cov_epoch, cov_frame = None, None
    cov_rows: list = []

    def flush():
        if meta or epochs:
            segments.append(OemSegment(dict(meta), tuple(epochs), np.array(rows, dtype=float).reshape(-1, 6),
                                       dict(covs), dict(cov_frames)))

    for lineno, raw in enumerate(split_lines(text), start=1):
        line = raw.strip()
        if not line or line.startswith("COMMENT"):
            continue
        try:
            if state == "start":
                k, _, v = line.partition("=")
                if k.strip() != "CCSDS_OEM_VERS" or v.strip() not in ("1.0", "2.0", "3.0"):
                    raise ValueError("an OEM starts with CCSDS_OEM_VERS = 1.0, 2.0 or 3.0")
                state = "header"
            elif line == "META_START":
                if state not in ("header", "data"):
                    raise ValueError("META_START out of place")
                if state == "data":
                    flush()
                meta, epochs, rows, covs, cov_frames = {}, [], [], {}, {}
                state = "meta"
            elif line == "META_STOP":
                if state != "meta":
                    raise ValueError("META_STOP without META_START")
                for key in ("CENTER_NAME", "REF_FRAME", "TIME_SYSTEM"):
                    if key not in meta:
                        raise ValueError(f"metadata lacks {key}")
                state = "data"
            elif line == "COVARIANCE_START":
                if state != "data":
                    raise ValueError("COVARIANCE_START out of place")
                state, cov_epoch, cov_rows, cov_frame = "cov", None, [], None
            elif line == "COVARIANCE_STOP":
                if state != "cov" or (cov_rows and cov_epoch is not None):
                    raise ValueError("COVARIANCE_STOP out of place or after an incomplete matrix")
                state = "data"
            elif state in ("header", "meta"):
                k, eq, v = line.partition("=")
                if not eq:
                    raise ValueError(f"expected KEY = VALUE, got {line[:60]!r}")
                if state == "meta":
                    meta[k.strip()] = v.strip()
            elif state == "data":
                parts = line.split()
                if len(parts) not in (7, 10):
                    raise ValueError(f"a state line has an epoch and 6 (or 9) numbers, got {len(parts)} fields")
                e = parse_epoch(parts[0], meta["TIME_SYSTEM"])
                if epochs and e <= epochs[-1]:
                    raise ValueError("epochs must increase")
                epochs.append(e)
                rows.append([parse_real(p) for p in parts[1:7]])
            elif state == "cov":
                k, eq, v = line.partition("=")
                if eq and k.strip() == "EPOCH":
                    if cov_rows:
                        raise ValueError("EPOCH inside a covariance matrix")
                    cov_epoch = parse_epoch(v.strip(), meta["TIME_SYSTEM"])
                    cov_frame = meta["REF_FRAME"]
                elif eq and k.strip() == "COV_REF_FRAME":
                    if cov_epoch is None or cov_rows:
                        raise ValueError("COV_REF_FRAME must follow EPOCH")
                    cov_frame = v.strip()
                else:
                    vals = [parse_real(p) for p in line.split()]
                    if cov_epoch is None or len(vals) != len(cov_rows) + 1:
                        raise ValueError("covariance row out of place or of the wrong length")
                    cov_rows.append(vals)
                    if len(cov_rows) == 6:
                        c = np.zeros((6, 6))
                        for i, r in enumerate(cov_rows):
                            c[i, : i + 1] = r
                        covs[cov_epoch] = c + np.tril(c, -1).T
                        cov_frames[cov_epoch] = cov_frame
                        cov_epoch, cov_rows = None, []
        except (ValueError, KeyError) as exc:
            raise FormatError("bad_oem", str(exc), lineno, source) from None
    if state in ("start", "meta", "cov"):
        raise FormatError("bad_oem", f"file ends in {state}", None, source)
    flush()
    return segments

