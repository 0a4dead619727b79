"""Format versions, the snapshot magic and the errors every part of the persistence raises.
"""
from __future__ import annotations

import hpgm_ros.fileio as fileio

FORMAT_VERSION = 1
MAGIC = b"HPGMSTATE\x00"
JOURNAL_VERSION = 1
#: Marker in the names of temporary files (``<name>.<TMP_MARK>.<pid>``), removed on start.
TMP_MARK = fileio.TMP_MARK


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
