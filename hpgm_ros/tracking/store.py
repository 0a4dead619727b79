"""Where a tracking session keeps what must survive a restart: the :class:`Store` interface.

:class:`MemoryStore` keeps the journal in memory and writes nothing (offline studies, a tracker
without ``state_file``); :class:`FileStore` is the crash-safe file set of docs/NODES.md,
"Persistence and restarts" (snapshot ``S`` + ``S.prev``, journal ``S.journal``, bounds
``S.bounds``, lock ``S.lock``), built on :mod:`hpgm_ros.tracking.persistence` (whose file formats
it does not change). The session (:mod:`hpgm_ros.tracking.session`) owns the policy of *what*
is saved when; a store only knows *how*, and what to do with unusable files at start-up.

Pure Python (no rclpy).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Protocol

from hpgm_ros.filters import priors
from hpgm_ros.tracking.persistence import (
    ConfigMismatchError,
    CorruptStateError,
    JournalEntry,
    ObservationJournal,
    PersistenceError,
    Snapshot,
    acquire_lock,
    atomic_write,
    check_state_paths,
    fingerprint_mismatch,
    load_latest,
    quarantine,
    remove_stale_temporaries,
    save_snapshot,
)

__all__ = ["Store", "Resumed", "MemoryStore", "FileStore"]


@dataclass
class Resumed:
    """What a store found at start-up.

    ``snapshot`` (or None) and the file it came from; ``entries``: the journal's observations in
    file order (the session replays those the snapshot does not contain); ``bounds``: the saved
    characteristic bounds (only with ``fuse``); ``persist_error``: the last problem met ("" = none).
    """

    snapshot: Snapshot | None = None
    source: str | None = None
    entries: list[JournalEntry] = field(default_factory=list)
    bounds: priors.UniformCharacteristics | None = None
    persist_error: str = ""


class Store(Protocol):
    """What a :class:`~hpgm_ros.tracking.session.TrackingSession` needs from persistence."""

    #: path of the snapshot (None: nothing on disk)
    state_file: str | None
    #: the observation journal (``path`` None: in memory)
    journal: ObservationJournal

    def open(self, fingerprint: str, fuse: tuple[str, ...], log) -> Resumed:
        """Load what a previous run left (policy of docs/NODES.md) and open the journal for appending."""

    def save(self, snapshot: Snapshot) -> int | None:
        """Write the snapshot (atomic); bytes written, or None when nothing is written. Raises OSError."""

    def save_bounds(self, bounds: priors.UniformCharacteristics | None, fingerprint: str) -> None:
        """Keep the bounds to fuse (None: forget them). Raises OSError."""

    def close(self) -> None:
        """Close the journal and release any lock."""


class MemoryStore:
    """No persistence: the journal in memory (duplicates of queued observations are still recognised)."""

    state_file = None

    def __init__(self):
        self.journal = ObservationJournal(None, "")

    def open(self, fingerprint: str, fuse: tuple[str, ...], log) -> Resumed:
        self.journal = ObservationJournal(None, fingerprint)
        return Resumed()

    def save(self, snapshot: Snapshot) -> None:
        return None

    def save_bounds(self, bounds, fingerprint: str) -> None:
        return None

    def close(self) -> None:
        self.journal.close()


class FileStore:
    """Snapshot, journal, bounds and lock files next to ``state_file`` (docs/NODES.md).

    Start-up policy (:meth:`open`): :func:`~hpgm_ros.tracking.persistence.check_state_paths` first
    (the directory is created mode 0700; a ``state_file`` that is not a regular file with the
    snapshot magic, or companions that are not regular files, raise ForeignFileError unless
    ``replace_foreign``: then they are renamed ``.foreign-<time>``); one process per ``state_file`` (``flock`` on ``S.lock``,
    :class:`PersistenceError` naming the holder otherwise); temporaries of an interrupted write
    are removed with a WARN; an unreadable snapshot is renamed ``.corrupt-<time>`` with an ERROR
    and ``.prev`` is used, else the prior; files of another configuration stop the run
    (``on_mismatch = "refuse"``: :class:`PersistenceError`) or are renamed ``.mismatch-<time>``
    and the run starts from the prior (``"fresh"``); an unreadable journal is set aside
    (``.corrupt-<time>``: its observations are lost), a torn last line dropped with a WARN.
    """

    def __init__(self, state_file: str, on_mismatch: str = "refuse", replace_foreign: bool = False):
        if on_mismatch not in ("refuse", "fresh"):
            raise ValueError(f"on_mismatch must be 'refuse' or 'fresh', got {on_mismatch!r}")
        self.state_file = os.path.abspath(os.path.expanduser(state_file))
        self.on_mismatch = on_mismatch
        self.replace_foreign = bool(replace_foreign)
        self.journal_path = self.state_file + ".journal"
        self.bounds_path = self.state_file + ".bounds"
        self.journal = ObservationJournal(self.journal_path, "")
        self._lock = None

    def open(self, fingerprint: str, fuse: tuple[str, ...], log) -> Resumed:
        self.journal = ObservationJournal(self.journal_path, fingerprint)
        for note in check_state_paths(self.state_file, self.replace_foreign):  # nothing foreign is read or replaced
            log.warning(note)
        self._lock = acquire_lock(self.state_file + ".lock")  # one tracker per state_file
        try:
            for name in remove_stale_temporaries(self.state_file):
                log.warning(f"removed {name}, left by a write interrupted by a crash")
            return self._load(fingerprint, fuse, log)
        except BaseException:
            self._lock.close()
            self._lock = None
            raise

    def _load(self, fingerprint: str, fuse: tuple[str, ...], log) -> Resumed:
        out = Resumed()

        def mismatch(exc, paths):
            if self.on_mismatch != "fresh":
                raise PersistenceError(f"{exc}; refusing to resume (move the files away or set "
                                       f"state_on_mismatch:=fresh)") from None
            moved = [quarantine(f, "mismatch") for f in paths if os.path.exists(f)]
            log.warning(f"{exc}: starting without it (state_on_mismatch = fresh); kept as {moved}")

        try:
            snap, source, problems = load_latest(self.state_file, fingerprint)
        except ConfigMismatchError as exc:  # the journal belongs to the same old run: set aside too
            mismatch(exc, [self.state_file, self.state_file + ".prev", self.journal_path, self.bounds_path])
            snap, source, problems = None, None, []
        try:
            entries = self.journal.load()
        except ConfigMismatchError as exc:
            mismatch(exc, [self.journal_path])
            self.journal, entries = ObservationJournal(self.journal_path, fingerprint), []
        except CorruptStateError as exc:
            moved = quarantine(self.journal_path, "corrupt")
            log.error(f"{exc}: kept as {moved}; observations queued in it are lost")
            out.persist_error = str(exc)
            self.journal, entries = ObservationJournal(self.journal_path, fingerprint), []
        for bad, problem in problems:
            out.persist_error = problem
            moved = quarantine(bad, "corrupt") if os.path.exists(bad) else bad
            log.error(f"state file unusable: {problem}; kept as {moved}; "
                      f"{'resuming from ' + source if snap else 'starting from the prior'}")
        if self.journal.torn_tail or self.journal.n_bad_lines:
            log.warning(f"journal {self.journal_path}: dropped "
                        f"{'a torn last line' if self.journal.torn_tail else 'no torn line'}"
                        f" and {self.journal.n_bad_lines} invalid line(s)")
        out.snapshot, out.source, out.entries = snap, source, entries
        if fuse:
            out.bounds = self._load_bounds(fingerprint, fuse, log, out)
        self.journal.open()
        return out

    def _load_bounds(self, fingerprint: str, fuse: tuple[str, ...], log, out: Resumed):
        """The saved bounds (an unusable file: one ERROR, set aside, None)."""
        path = self.bounds_path
        if not os.path.exists(path):
            return None
        try:
            with open(path, "rb") as fh:
                doc = json.loads(fh.read().decode())
            if doc.get("fingerprint") != fingerprint:
                raise ValueError(fingerprint_mismatch("the file", doc.get("fingerprint"), fingerprint))
            b = priors.UniformCharacteristics({n: (v["lower"], v["upper"]) for n, v in doc["bounds"].items()})
            bounds = b.subset(fuse)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            moved = quarantine(path, "corrupt")
            out.persist_error = f"{path}: {exc}"
            log.error(f"saved bounds {path} unusable ({type(exc).__name__}: {exc}); kept as {moved}; "
                      "waiting for hpgm/characteristics")
            return None
        log.info(f"characteristic bounds restored from {path}: {', '.join(bounds.names)}")
        return bounds

    def save(self, snapshot: Snapshot) -> int:
        return save_snapshot(self.state_file, snapshot)

    def save_bounds(self, bounds, fingerprint: str) -> None:
        if bounds is None:
            if os.path.exists(self.bounds_path):
                os.unlink(self.bounds_path)
            return
        doc = {"fingerprint": fingerprint, "bounds": bounds.as_dict()}
        atomic_write(self.bounds_path, json.dumps(doc, sort_keys=True).encode())

    def close(self) -> None:
        self.journal.close()
        lock, self._lock = self._lock, None  # idempotent (close() may run twice at shutdown)
        if lock is not None:
            lock.close()  # releases the flock
