"""Crash-safe persistence of a filter run: state snapshots and a journal of accepted observations.

Pure Python/numpy (no rclpy): :class:`hpgm_ros.tracking.store.FileStore` uses it for the tracking
session (the tracker's ``state_file`` parameter); ``docs/NODES.md`` ("Persistence and restarts")
describes the policy.

Two files per run
-----------------
*Snapshot* (``state_file``, binary, written after every committed update): the whole
:class:`~hpgm_ros.filters.hpgm.FilterState` (epoch, update count, particles, labels, the mixture's
weights/means/covariances and their cached Cholesky factors, the characteristics-fused flag,
the KF-PGM buffer), the filter RNG's ``bit_generator.state`` (so a resumed run draws exactly the
numbers an uninterrupted run would: bit-identical estimates), a config fingerprint, a format
version and a JSON dict of node-level extras. Layout::

    MAGIC (10 B) | version u32 LE | header length u64 LE | header JSON (utf-8) | array bytes | SHA-256 (32 B)

The SHA-256 covers every preceding byte, so truncation and bit flips are detected. Arrays are
raw little-endian bytes described in the header (name, dtype, shape, offset); no pickle.

*Journal* (``state_file + ".journal"``, text, one line per accepted observation, fsync'd
before the observation is queued): ``<json>\\t<crc32 hex>\\n``. The first line is a header with
the fingerprint. An observation is **accepted** once its line is durable; it leaves the journal
only after a snapshot that contains it *and* the snapshot after that have been written (the
previous snapshot is kept as ``state_file + ".prev"``, the fallback when the newest one is
unreadable), so whichever snapshot is resumed from, every accepted observation it does not
contain is still in the journal. Observations are identified by a content hash
(:func:`observation_id`); a snapshot records the ids of the recently processed ones, so a
journal entry (or a re-sent message) that the snapshot already contains is never fused twice.

Atomic writes (:func:`atomic_write`): temporary file in the same directory, ``flush`` +
``fsync``, ``os.replace`` over the target, ``fsync`` of the directory. A crash at any point
leaves either the old or the new file, complete.
"""
from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import stat
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, BinaryIO, Iterable, Mapping

import numpy as np

import hpgm_ros.fileio as fileio
from hpgm_ros.astro.frames import Site
from hpgm_ros.filters.hpgm import FilterConfig, FilterState
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import HistoryPrior
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = [
    "FORMAT_VERSION", "MAGIC", "PersistenceError", "CorruptStateError", "ConfigMismatchError", "JournalWriteError",
    "ForeignFileError", "Snapshot", "JournalEntry", "check_state_paths", "open_regular", "ObservationJournal",
    "config_fingerprint", "observation_id",
    "encode_snapshot", "decode_snapshot", "save_snapshot", "load_snapshot", "load_latest",
    "rng_from_state", "atomic_write", "quarantine", "remove_stale_temporaries", "describe_epoch", "acquire_lock", "TMP_MARK",
]

FORMAT_VERSION = 1
MAGIC = b"HPGMSTATE\x00"
JOURNAL_VERSION = 1
#: Marker in the names of temporary files (``<name>.<TMP_MARK>.<pid>``), removed on start.
TMP_MARK = fileio.TMP_MARK
_DIGEST = 32
_PREFIX = struct.Struct("<IQ")
_DTYPES = {"<f8", "<i8", "<i4", "<u8"}


class PersistenceError(RuntimeError):
    """A snapshot or journal cannot be used (the message says which file and why)."""


class CorruptStateError(PersistenceError):
    """The file is truncated, altered or not a snapshot/journal of this format."""


class ConfigMismatchError(PersistenceError):
    """The file was written with another filter/site/frame configuration."""


class ForeignFileError(PersistenceError):
    """A state path holds something that is not ours (not a regular file, a symbolic link, a hard
    link, or a file without our magic): refused, never read, followed, truncated or replaced."""


class JournalWriteError(OSError):
    """An entry could not be made durable (disk full, I/O error, journal file unusable): it is
    not in the journal, and the caller must not accept the observation."""


# --------------------------------------------------------------------------------- identities
def _canonical(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    if isinstance(obj, (np.integer, int)) and not isinstance(obj, bool):
        return int(obj)
    return obj


def config_fingerprint(config: FilterConfig, sensor: AnglesModel) -> str:
    """SHA-256 (hex) of everything that gives a saved estimate its meaning.

    Covers every :class:`FilterConfig` setting in its flat layout (:meth:`FilterConfig.as_flat_dict`,
    nested PGM-II/MCMC settings included; stable across the nesting of the settings), the site
    (deg, deg, m), the frame model (epoch, tilt, phase, node, constants) and the sensor's default
    sigma (rad), plus :data:`FORMAT_VERSION`. Not covered: the node's ``seed`` (a resumed run
    continues the saved random stream) and the runtime parameters (delays, markers, ...).
    """
    payload = {"format": FORMAT_VERSION, "filter": config.as_flat_dict(), "site": sensor.site.as_dict(),
               "frame": sensor.model.as_dict(), "sensor_sigma_rad": sensor.sigma_rad}
    text = json.dumps(_canonical(payload), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def observation_id(stamp_unix_s: float, z_rad: Iterable[float], sigma_rad: Iterable[float]) -> str:
    """Content id (16 hex digits) of an observation: its epoch (Unix s), [az, el] and sigmas (rad).

    Two messages with the same epoch, angles and sigmas carry the same information: fusing both
    would count it twice, so they share an id.
    """
    vals = [float(stamp_unix_s), *map(float, z_rad), *map(float, sigma_rad)]
    return hashlib.sha256("|".join(repr(v) for v in vals).encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------- atomic write
_fsync_dir = fileio.fsync_dir
_kind = fileio.file_kind


def atomic_write(path: str, data: bytes, keep_previous: str | None = None) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old or the new file, never a mix.

    :func:`hpgm_ros.fileio.safe_write_bytes` (the one safe writer: ``mkstemp`` in the same
    directory, fsync, ``os.replace``, fsync of the directory), mode 0600 for a new file. A
    symbolic link or other non-regular file at ``path`` is refused (:class:`ForeignFileError`),
    never replaced or followed. On an exception the temporary file is removed and the old file is intact.
    """
    try:
        fileio.safe_write_bytes(path, data, mode=0o600, keep_previous=keep_previous)
    except fileio.NotRegularFileError as exc:
        raise ForeignFileError(str(exc.strerror or exc)) from None


def open_regular(path: str, flags: int = os.O_RDONLY, mode: int = 0o600) -> int:
    """``os.open`` that never blocks and never follows a symbolic link; the fd of a regular file.

    :func:`hpgm_ros.fileio.open_regular` (``O_NOFOLLOW | O_NONBLOCK | O_CLOEXEC``, then ``fstat``);
    raises :class:`ForeignFileError` for anything but a regular file (``FileNotFoundError`` when
    absent and ``O_CREAT`` is not given).
    """
    try:
        return fileio.open_regular(path, flags, mode)
    except fileio.NotRegularFileError as exc:
        raise ForeignFileError(str(exc.strerror or exc)) from None


def _foreign(path: str, magic: bytes | None) -> str | None:
    """Why ``path`` is not ours (None if absent or ours), looked at without blocking or following."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    kind = _kind(st.st_mode)
    if kind is not None:
        return f"is {kind}, not a regular file"
    if st.st_nlink > 1:
        return f"has {st.st_nlink} hard links (a file of ours has one)"
    if magic is not None:
        fd = open_regular(path)
        try:
            head = os.read(fd, len(magic))
        finally:
            os.close(fd)
        # shorter than the magic but a prefix of it: ours, cut short (the .corrupt-<time> policy)
        if head != magic[: len(head)] or not head:
            return "does not start with the hpgm_ros snapshot magic (not a state file of ours)"
    return None


def check_state_paths(state_file: str, replace_foreign: bool = False) -> list[str]:
    """Before a tracker touches ``state_file`` and its companions: refuse what is not ours.

    Creates the directory (mode 0700) if needed. ``state_file`` must be absent or a regular file
    (one hard link) starting with :data:`MAGIC`; ``.prev``, ``.journal``, ``.bounds`` and ``.lock``
    absent or regular files with one link (their content is judged when they are read: damaged
    ones of ours are renamed ``.corrupt-<time>``). Anything else raises :class:`ForeignFileError`
    naming the file, unless ``replace_foreign``: then it is renamed ``<name>.foreign-<UTC time>``
    (the rename moves a FIFO, directory or link itself, never its target). Nothing is opened in
    a way that blocks or follows a link. Returns warnings for the log (files moved aside, a
    directory others can write into).
    """
    state_file = os.path.abspath(os.fspath(state_file))
    directory = os.path.dirname(state_file)
    os.makedirs(directory, mode=0o700, exist_ok=True)
    notes = []
    dmode = os.stat(directory).st_mode
    if dmode & (stat.S_IWGRP | stat.S_IWOTH) and not dmode & stat.S_ISVTX:
        notes.append(f"{directory} is writable by other users (mode {stat.S_IMODE(dmode):o}): they can plant or "
                     "remove state files; use a directory of mode 0700")
    for path in (state_file, *(state_file + s for s in (".prev", ".journal", ".bounds", ".lock"))):
        why = _foreign(path, MAGIC if path == state_file else None)
        if why is None:
            continue
        if not replace_foreign:
            raise ForeignFileError(f"{path} {why}: refusing to read or replace it (choose another state_file, "
                                   "remove it, or set state_replace_foreign:=true to move it aside)")
        notes.append(f"{path} {why}: moved aside as {quarantine(path, 'foreign')} (state_replace_foreign)")
    return notes


def remove_stale_temporaries(path: str) -> list[str]:
    """Delete ``<path>*.<TMP_MARK>.*`` left by a crash during a write; returns the removed names."""
    path = os.path.abspath(os.fspath(path))
    directory, base = os.path.split(path)
    removed: list[str] = []
    try:
        names = os.listdir(directory)
    except OSError:
        return removed
    for name in names:
        if name.startswith(base) and f".{TMP_MARK}." in name:
            try:
                os.unlink(os.path.join(directory, name))
                removed.append(name)
            except OSError:
                pass
    return removed


def quarantine(path: str, reason: str) -> str:
    """Rename an unusable file to ``<path>.<reason>-<UTC time>`` (kept for inspection); returns the new name."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    new = f"{path}.{reason}-{stamp}"
    n = 1
    while os.path.lexists(new):
        n += 1
        new = f"{path}.{reason}-{stamp}-{n}"
    os.replace(path, new)
    _fsync_dir(os.path.dirname(os.path.abspath(path)))
    return new


def acquire_lock(path: str):
    """Hold an exclusive ``flock`` on ``path`` (created) so that one process at a time uses a state file.

    Returns the open file (close it to release; the kernel releases it when the process dies,
    SIGKILL included). Raises :class:`PersistenceError` naming the holder's pid if it is taken.
    """
    import fcntl

    # never through a symbolic link (a planted one would have us truncate its target), never a FIFO
    fh = os.fdopen(open_regular(path, os.O_RDWR | os.O_CREAT), "r+")
    if os.fstat(fh.fileno()).st_nlink > 1:  # a hard link to another file: truncating it would damage that one
        fh.close()
        raise ForeignFileError(f"{path} has more than one hard link: not ours, not truncated")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        holder = fh.read(64).strip() or "?"
        fh.close()
        raise PersistenceError(f"{path} is locked by another process (pid {holder}): "
                               "two trackers cannot share one state_file") from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


# ---------------------------------------------------------------------------------- snapshots
@dataclass(frozen=True)
class Snapshot:
    """What a snapshot file holds.

    Attributes
    ----------
    state : the filter estimate (every field of :class:`FilterState`).
    rng_state : ``Generator.bit_generator.state`` of the filter's random generator (dict).
    fingerprint : :func:`config_fingerprint` of the run that wrote it.
    extra : JSON-ready dict of node-level data (counters, ...).
    saved_unix_s : wall time of the write, Unix s.
    processed_ids : :func:`observation_id` of recently processed observations, oldest first
        (stored as a uint64 array: 8 bytes each).
    """

    state: FilterState
    rng_state: Mapping[str, Any]
    fingerprint: str
    extra: dict = field(default_factory=dict)
    saved_unix_s: float = 0.0
    processed_ids: tuple[str, ...] = ()


def _meas_to_json(m: AnglesMeasurement) -> dict:
    return {"t_s": float(m.t_s), "z": [float(v) for v in m.z], "sigma": [float(v) for v in m.sigma_rad]}


def encode_snapshot(snap: Snapshot) -> bytes:
    """Snapshot -> bytes (layout in the module docstring)."""
    st = snap.state
    arrays: dict[str, np.ndarray] = {}
    if st.particles is not None:
        arrays["particles"] = np.ascontiguousarray(st.particles, dtype="<f8")
    if st.labels is not None:
        lab = np.asarray(st.labels)
        arrays["labels"] = np.ascontiguousarray(lab, dtype="<i8" if lab.dtype.itemsize == 8 else "<i4")
    mix = st.mixture
    if mix is not None:
        for name in ("weights", "means", "covs", "chol", "chol_inv", "log_dets"):
            arrays[f"mixture.{name}"] = np.ascontiguousarray(getattr(mix, name), dtype="<f8")
    hp = st.history_prior
    if hp is not None:   # the refinement's prior of the observations dropped from the history
        for name in ("x_ref", "R", "d"):
            arrays[f"history_prior.{name}"] = np.ascontiguousarray(getattr(hp, name), dtype="<f8")
    if snap.processed_ids:
        arrays["processed_ids"] = np.array([int(i, 16) for i in snap.processed_ids], dtype="<u8")
    table, blobs, offset = [], [], 0
    for name, a in arrays.items():
        b = a.tobytes()
        table.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset,
                      "nbytes": len(b)})
        blobs.append(b)
        offset += len(b)
    header = {
        "format": "hpgm_ros filter snapshot", "version": FORMAT_VERSION, "fingerprint": snap.fingerprint,
        "saved_unix_s": float(snap.saved_unix_s),
        "rng": _canonical(snap.rng_state),
        "state": {"t_s": None if st.t_s is None else float(st.t_s), "n_updates": int(st.n_updates),
                  "characteristics_fused": bool(st.characteristics_fused),
                  "pending": [_meas_to_json(m) for m in st.pending],
                  "history": [_meas_to_json(m) for m in st.history],
                  "history_prior": None if hp is None else {"t_s": float(hp.t_s),
                                                            "n_observations": int(hp.n_observations)}},
        "extra": _canonical(snap.extra), "arrays": table,
    }
    hbytes = json.dumps(header, sort_keys=True).encode()
    body = MAGIC + _PREFIX.pack(FORMAT_VERSION, len(hbytes)) + hbytes + b"".join(blobs)
    return body + hashlib.sha256(body).digest()


def decode_snapshot(data: bytes, source: str = "snapshot") -> Snapshot:
    """Bytes -> Snapshot; raises :class:`CorruptStateError` naming ``source`` and the defect."""
    n0 = len(MAGIC) + _PREFIX.size
    if len(data) < n0 + _DIGEST:
        raise CorruptStateError(f"{source}: {len(data)} bytes, too short for a snapshot (truncated?)")
    if data[: len(MAGIC)] != MAGIC:
        raise CorruptStateError(f"{source}: not an hpgm_ros snapshot (bad magic bytes)")
    body, digest = data[:-_DIGEST], data[-_DIGEST:]
    if hashlib.sha256(body).digest() != digest:
        raise CorruptStateError(f"{source}: SHA-256 mismatch ({len(data)} bytes): truncated or altered")
    version, hlen = _PREFIX.unpack_from(data, len(MAGIC))
    if version != FORMAT_VERSION:
        raise CorruptStateError(f"{source}: format version {version}, this hpgm_ros reads {FORMAT_VERSION}")
    try:
        header = json.loads(body[n0: n0 + hlen].decode())
        blob = body[n0 + hlen:]
        arrays = {}
        for e in header["arrays"]:
            if e["dtype"] not in _DTYPES:
                raise ValueError(f"array {e['name']} has dtype {e['dtype']}")
            raw = blob[e["offset"]: e["offset"] + e["nbytes"]]
            if len(raw) != e["nbytes"]:
                raise ValueError(f"array {e['name']} is cut short")
            arrays[e["name"]] = np.frombuffer(raw, dtype=np.dtype(e["dtype"])).reshape(e["shape"]).copy()
        s = header["state"]
        mixture = None
        if "mixture.weights" in arrays:
            mixture = _restore_mixture(arrays)
        pending = tuple(AnglesMeasurement(p["t_s"], np.array(p["z"]), np.array(p["sigma"])) for p in s["pending"])
        history = tuple(AnglesMeasurement(p["t_s"], np.array(p["z"]), np.array(p["sigma"]))
                        for p in s.get("history", ()))
        hp = s.get("history_prior")
        history_prior = None if hp is None else HistoryPrior(
            float(hp["t_s"]), arrays["history_prior.x_ref"], arrays["history_prior.R"], arrays["history_prior.d"],
            int(hp["n_observations"]))
        state = FilterState(t_s=s["t_s"], n_updates=int(s["n_updates"]), particles=arrays.get("particles"),
                            labels=arrays.get("labels"), mixture=mixture,
                            characteristics_fused=bool(s["characteristics_fused"]), pending=pending,
                            history=history, history_prior=history_prior)
        ids = tuple(f"{int(v):016x}" for v in arrays.get("processed_ids", ()))
        return Snapshot(state=state, rng_state=header["rng"], fingerprint=str(header["fingerprint"]),
                        extra=dict(header.get("extra", {})), saved_unix_s=float(header["saved_unix_s"]),
                        processed_ids=ids)
    except CorruptStateError:
        raise
    except (KeyError, TypeError, ValueError, UnicodeDecodeError) as exc:
        raise CorruptStateError(f"{source}: unreadable content ({type(exc).__name__}: {exc})") from None


def _restore_mixture(arrays: dict) -> GaussianMixture:
    """Validate through the constructor, then install the saved arrays bit for bit.

    The constructor renormalises the weights (``w / w.sum()`` can move the last bit); the
    saved arrays are what the uninterrupted run holds, so those are kept.
    """
    mix = GaussianMixture(arrays["mixture.weights"], arrays["mixture.means"], arrays["mixture.covs"])
    for name in ("weights", "means", "covs", "chol", "chol_inv", "log_dets"):
        a = arrays[f"mixture.{name}"]
        ref = getattr(mix, name)
        if a.shape != ref.shape or not np.allclose(a, ref, rtol=1e-9, atol=0.0):
            raise ValueError(f"saved mixture.{name} disagrees with the one rebuilt from weights/means/covs")
        a.setflags(write=False)
        object.__setattr__(mix, name, a)
    return mix


def rng_from_state(rng_state: Mapping[str, Any]) -> np.random.Generator:
    """A ``numpy.random.Generator`` in exactly the saved ``bit_generator.state``."""
    name = rng_state.get("bit_generator")
    bitgen_cls = getattr(np.random, str(name), None)
    if bitgen_cls is None or not isinstance(bitgen_cls, type) or not issubclass(bitgen_cls, np.random.BitGenerator):
        raise CorruptStateError(f"unknown bit generator {name!r} in the snapshot")
    bg = bitgen_cls()
    bg.state = rng_state
    return np.random.Generator(bg)


def save_snapshot(path: str, snap: Snapshot, keep_previous: bool = True) -> int:
    """Atomically write ``snap`` to ``path`` (the old file becomes ``path + ".prev"``); returns bytes written."""
    data = encode_snapshot(snap)
    atomic_write(path, data, keep_previous=f"{path}.prev" if keep_previous else None)
    return len(data)


def load_snapshot(path: str, fingerprint: str | None = None) -> Snapshot:
    """Read and verify a snapshot file.

    Raises :class:`CorruptStateError` (unreadable) or :class:`ConfigMismatchError` (written by
    another configuration, when ``fingerprint`` is given); ``FileNotFoundError`` when absent.
    """
    with os.fdopen(open_regular(path), "rb") as fh:
        data = fh.read()
    snap = decode_snapshot(data, source=str(path))
    if fingerprint is not None and snap.fingerprint != fingerprint:
        raise ConfigMismatchError(
            f"{path} was written by another configuration (fingerprint {snap.fingerprint[:12]}, this run "
            f"{fingerprint[:12]}): filter, site or frame parameters changed")
    return snap


def load_latest(path: str, fingerprint: str | None = None) -> tuple[Snapshot | None, str | None, list[tuple[str, str]]]:
    """The newest usable snapshot: ``path``, else ``path + ".prev"``.

    Returns ``(snapshot or None, file it came from, problems)`` where ``problems`` holds one
    ``(file, message)`` per unreadable file (:class:`CorruptStateError`). A
    :class:`ConfigMismatchError` is raised, not skipped: resuming an older snapshot of another
    configuration would be wrong too.
    """
    problems: list[tuple[str, str]] = []
    for candidate in (path, f"{path}.prev"):
        try:
            return load_snapshot(candidate, fingerprint), candidate, problems
        except FileNotFoundError:
            continue
        except CorruptStateError as exc:
            problems.append((candidate, str(exc)))
    return None, None, problems


# ------------------------------------------------------------------------------------ journal
@dataclass(frozen=True)
class JournalEntry:
    """One accepted observation: id, epoch (filter s and Unix s), [az, el] and sigmas (rad), and the
    observing site (geodetic deg, deg, m) when the measurement names one (not part of the id;
    journals written before sites were kept read as None: the sensor's own site)."""

    obs_id: str
    t_s: float
    stamp_unix_s: float
    z_rad: tuple[float, float]
    sigma_rad: tuple[float, float]
    site: tuple[float, float, float] | None = None

    @classmethod
    def of(cls, t_s: float, stamp_unix_s: float, meas: AnglesMeasurement) -> "JournalEntry":
        z = (float(meas.z[0]), float(meas.z[1]))
        s = (float(meas.sigma_rad[0]), float(meas.sigma_rad[1]))
        st = meas.site
        site = None if st is None else (float(st.lat_deg), float(st.lon_deg), float(st.h_m))
        return cls(observation_id(stamp_unix_s, z, s), float(t_s), float(stamp_unix_s), z, s, site)

    def measurement(self) -> AnglesMeasurement:
        site = None if self.site is None else Site(*self.site)
        return AnglesMeasurement(self.t_s, np.array(self.z_rad), np.array(self.sigma_rad), site=site)

    def to_json(self) -> dict:
        out = {"id": self.obs_id, "t_s": self.t_s, "stamp": self.stamp_unix_s, "z": list(self.z_rad),
               "sigma": list(self.sigma_rad)}
        if self.site is not None:
            out["site"] = list(self.site)
        return out

    @classmethod
    def from_json(cls, d: dict) -> "JournalEntry":
        site = d.get("site")
        e = cls(str(d["id"]), float(d["t_s"]), float(d["stamp"]), (float(d["z"][0]), float(d["z"][1])),
                (float(d["sigma"][0]), float(d["sigma"][1])),
                None if site is None else (float(site[0]), float(site[1]), float(site[2])))
        if observation_id(e.stamp_unix_s, e.z_rad, e.sigma_rad) != e.obs_id:
            raise ValueError("id does not match the content")
        return e


def _line(obj: dict) -> bytes:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return f"{text}\t{zlib.crc32(text.encode()):08x}\n".encode()


def _parse_line(raw: bytes) -> dict:
    text, _, crc = raw.rstrip(b"\n").decode().rpartition("\t")
    if not text or f"{zlib.crc32(text.encode()):08x}" != crc:
        raise ValueError("CRC mismatch")
    return json.loads(text)


class ObservationJournal:
    """Append-only, fsync'd record of accepted observations not yet safely in a snapshot.

    ``path=None`` keeps the entries in memory only (no persistence), with the same interface.
    Thread-safe (one lock): appends come from the subscription thread, removals from the worker.

    Parameters
    ----------
    path : journal file, or None.
    fingerprint : :func:`config_fingerprint` of the run (written in the header line, checked on load).
    """

    def __init__(self, path: str | None, fingerprint: str):
        self.path = None if path is None else os.fspath(path)
        self.fingerprint = fingerprint
        self._lock = threading.Lock()
        self._entries: dict[str, JournalEntry] = {}
        self._fh: BinaryIO | None = None  # unbuffered (FileIO) append handle, None when closed
        self._stale = False  # the file holds entries already removed (a rewrite failed): rewrite again
        self.n_bad_lines = 0
        self.torn_tail = False
        self.n_write_failures = 0  # appends and rewrites that raised

    # ---- start-up
    def load(self) -> list[JournalEntry]:
        """Read the file (if any) into memory; return its entries in file order.

        A last line without its newline, or whose CRC fails, is a torn write from a crash and is
        dropped (``torn_tail``); an invalid line elsewhere is counted in ``n_bad_lines`` and
        skipped. A header of another configuration raises :class:`ConfigMismatchError`; a file
        that is not a journal raises :class:`CorruptStateError`.
        """
        if self.path is None or not os.path.lexists(self.path):
            return []
        with os.fdopen(open_regular(self.path), "rb") as fh:
            lines = fh.read().split(b"\n")
        tail_complete = lines[-1] == b""
        lines = [ln + b"\n" for ln in lines[:-1]] + ([] if tail_complete else [lines[-1]])
        if not lines:
            return []
        try:
            head = _parse_line(lines[0])
            if head.get("journal") != "hpgm_ros observations":
                raise ValueError("not a journal header")
        except (ValueError, UnicodeDecodeError) as exc:
            raise CorruptStateError(f"{self.path}: not an hpgm_ros journal ({exc})") from None
        if head.get("fingerprint") != self.fingerprint:
            raise ConfigMismatchError(f"{self.path} was written by another configuration "
                                      f"(fingerprint {str(head.get('fingerprint'))[:12]}, this run {self.fingerprint[:12]})")
        out = []
        for i, raw in enumerate(lines[1:], start=1):
            last = i == len(lines) - 1
            try:
                if last and not tail_complete:
                    raise ValueError("no newline")
                e = JournalEntry.from_json(_parse_line(raw))
            except (ValueError, KeyError, TypeError, IndexError, UnicodeDecodeError):
                if last:
                    self.torn_tail = True
                else:
                    self.n_bad_lines += 1
                continue
            if e.obs_id not in self._entries:
                self._entries[e.obs_id] = e
                out.append(e)
        return out

    def open(self, keep_ids: Iterable[str] | None = None) -> None:
        """Rewrite the file with the loaded entries (those in ``keep_ids`` if given) and open it for appending."""
        with self._lock:
            if keep_ids is not None:
                keep = set(keep_ids)
                self._entries = {k: v for k, v in self._entries.items() if k in keep}
            self._rewrite_locked()

    # ---- running
    def __contains__(self, obs_id: str) -> bool:
        with self._lock:
            return obs_id in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def entries(self) -> list[JournalEntry]:
        with self._lock:
            return list(self._entries.values())

    def append(self, entry: JournalEntry) -> bool:
        """Record ``entry`` durably (write, flush, fsync). False (nothing written) if its id is already held.

        True means the line is on disk. A write that fails raises :class:`JournalWriteError` and
        leaves neither the entry nor a partial line: the file is unbuffered, so what reached it is
        exactly what ``os.write`` took, and it is cut back (``ftruncate``) to its previous length
        (a disk that fills in the middle of a line leaves no torn line); if even that fails the
        file is closed and the next append first rewrites it whole from memory (a crash between
        the write and the cut can still leave a torn last line, which :meth:`load` drops). A
        journal with a file that is not open (never opened, or closed) raises too: never
        "accepted but not stored".
        """
        with self._lock:
            if entry.obs_id in self._entries:
                return False
            if self.path is not None:
                try:
                    if self._fh is None:  # a failed write or rewrite closed it: start over from memory
                        self._rewrite_locked()
                    fh = self._fh  # unbuffered (FileIO): each write is one os.write, nothing held back
                    assert fh is not None  # _rewrite_locked opened it (or raised)
                    start = fh.seek(0, os.SEEK_END)
                    try:
                        view = memoryview(_line(entry.to_json()))
                        while view:
                            n = fh.write(view)
                            if not n:
                                raise OSError(errno.EIO, "short write")
                            view = view[n:]
                        os.fsync(fh.fileno())
                    except BaseException:
                        self._cut_back_locked(start)  # a partial line (a disk full mid-entry) is cut off
                        raise
                except OSError as exc:
                    self.n_write_failures += 1
                    raise JournalWriteError(exc.errno, f"journal {self.path}: entry {entry.obs_id} not "
                                                       f"stored ({exc.strerror or exc})") from exc
            self._entries[entry.obs_id] = entry
            return True

    def _cut_back_locked(self, length: int) -> None:
        """After a failed append: remove the partial line (or close the file if that fails too)."""
        assert self._fh is not None  # the file the append wrote to
        try:
            self._fh.truncate(length)
            self._fh.seek(length)
            self._fh.flush()
            os.fsync(self._fh.fileno())
        except (OSError, ValueError):
            try:
                self._fh.close()
            except OSError:
                pass
            self._fh = None

    def remove(self, ids: Iterable[str]) -> int:
        """Forget ``ids`` and rewrite the file atomically (only if something changed); returns how many."""
        with self._lock:
            n = 0
            for i in ids:
                if self._entries.pop(i, None) is not None:
                    n += 1
            if n or self._stale:
                self._rewrite_locked()
            return n

    def close(self, timeout_s: float = 2.0) -> None:
        """Close the file; idempotent. Waits at most ``timeout_s`` for an append or rewrite in
        another thread (then leaves the file to the process exit: each write is complete or torn,
        and :meth:`load` drops a torn last line)."""
        if not self._lock.acquire(timeout=timeout_s):
            return
        try:
            if self._fh is not None:
                self._fh.close()
                self._fh = None
        finally:
            self._lock.release()

    def _rewrite_locked(self) -> None:
        """Atomically replace the file with the entries in memory and reopen it for appending.

        The old file handle is closed only once the new file is in place: if the write fails
        (ENOSPC) the old, intact file stays open and appends go on into it (it still holds the
        removed entries: ``_stale``, rewritten at the next :meth:`remove`); the OSError is raised.
        """
        if self.path is None:
            return
        data = _line({"journal": "hpgm_ros observations", "version": JOURNAL_VERSION,
                      "fingerprint": self.fingerprint})
        data += b"".join(_line(e.to_json()) for e in self._entries.values())
        try:
            atomic_write(self.path, data)
            fh = os.fdopen(open_regular(self.path, os.O_WRONLY | os.O_APPEND), "ab", buffering=0)
        except OSError:
            self.n_write_failures += 1
            self._stale = True
            raise
        if self._fh is not None:
            try:
                self._fh.close()
            except OSError:
                pass
        self._fh = fh
        self._stale = False


def describe_epoch(t_s: float | None, epoch_unix_s: float) -> str:
    """``t = 1234.5 s (2024-05-03T03:01:49Z)`` for log lines (``prior`` when None)."""
    if t_s is None or not math.isfinite(t_s):
        return "prior (no update yet)"
    iso = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(epoch_unix_s + t_s))
    return f"t = {t_s:.3f} s ({iso}Z)"
