"""The journal of accepted observations (one checksummed JSON line each, fsync'd before the
observation is queued; layout in the package docstring).
"""
from __future__ import annotations

import errno
import json
import os
import threading
import zlib
from dataclasses import dataclass
from typing import BinaryIO, Iterable

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.persistence.common import JOURNAL_VERSION, ConfigMismatchError, CorruptStateError, JournalWriteError
from hpgm_ros.tracking.persistence.files import atomic_write, open_regular
from hpgm_ros.tracking.persistence.identity import fingerprint_mismatch, observation_id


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


def journal_line(obj: dict) -> bytes:
    """One journal line: compact sorted JSON, a tab, its CRC-32 (8 hex digits), a newline."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return f"{text}\t{zlib.crc32(text.encode()):08x}\n".encode()


def parse_journal_line(raw: bytes) -> dict:
    """The JSON object of one journal line; ``ValueError`` when its CRC does not match."""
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
            head = parse_journal_line(lines[0])
            if head.get("journal") != "hpgm_ros observations":
                raise ValueError("not a journal header")
        except (ValueError, UnicodeDecodeError) as exc:
            raise CorruptStateError(f"{self.path}: not an hpgm_ros journal ({exc})") from None
        if head.get("fingerprint") != self.fingerprint:
            raise ConfigMismatchError(fingerprint_mismatch(str(self.path), head.get("fingerprint"), self.fingerprint))
        out = []
        for i, raw in enumerate(lines[1:], start=1):
            last = i == len(lines) - 1
            try:
                if last and not tail_complete:
                    raise ValueError("no newline")
                e = JournalEntry.from_json(parse_journal_line(raw))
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
                        view = memoryview(journal_line(entry.to_json()))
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
        data = journal_line({"journal": "hpgm_ros observations", "version": JOURNAL_VERSION,
                      "fingerprint": self.fingerprint})
        data += b"".join(journal_line(e.to_json()) for e in self._entries.values())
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
