"""Files that are ours: atomic writes, refusing what is not a regular file of ours (links, FIFOs,
devices, foreign files), quarantining a damaged one, the single-writer lock.
"""
from __future__ import annotations

import os
import stat
import time

import hpgm_ros.fileio as fileio
from hpgm_ros.tracking.persistence.common import MAGIC, TMP_MARK, ForeignFileError, PersistenceError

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
