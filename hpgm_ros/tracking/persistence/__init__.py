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

One job per module: :mod:`.common` (versions, magic, errors), :mod:`.identity` (fingerprints,
observation ids), :mod:`.files` (atomic writes, foreign files, quarantine, the lock),
:mod:`.snapshot`, :mod:`.journal`; this package re-exports their public names.
"""
from hpgm_ros.tracking.persistence.common import (
    FORMAT_VERSION,
    JOURNAL_VERSION,
    MAGIC,
    TMP_MARK,
    ConfigMismatchError,
    CorruptStateError,
    ForeignFileError,
    JournalWriteError,
    PersistenceError,
)
from hpgm_ros.tracking.persistence.files import (
    acquire_lock,
    atomic_write,
    check_state_paths,
    open_regular,
    quarantine,
    remove_stale_temporaries,
)
from hpgm_ros.tracking.persistence.identity import (
    canonical,
    config_fingerprint,
    describe_epoch,
    fingerprint_mismatch,
    observation_id,
)
from hpgm_ros.tracking.persistence.journal import JournalEntry, ObservationJournal, journal_line, parse_journal_line
from hpgm_ros.tracking.persistence.snapshot import (
    Snapshot,
    decode_snapshot,
    encode_snapshot,
    load_latest,
    load_snapshot,
    rng_from_state,
    save_snapshot,
)

__all__ = [
    "FORMAT_VERSION", "MAGIC", "PersistenceError", "CorruptStateError", "ConfigMismatchError", "JournalWriteError",
    "ForeignFileError", "Snapshot", "JournalEntry", "check_state_paths", "open_regular", "ObservationJournal",
    "config_fingerprint", "fingerprint_mismatch", "observation_id", "canonical", "JOURNAL_VERSION",
    "journal_line", "parse_journal_line",
    "encode_snapshot", "decode_snapshot", "save_snapshot", "load_snapshot", "load_latest",
    "rng_from_state", "atomic_write", "quarantine", "remove_stale_temporaries", "describe_epoch", "acquire_lock", "TMP_MARK",
]
