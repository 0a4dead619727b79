"""Safe file access for every reader and writer of hpgm_ros (the bottom layer: imports nothing of it).

Writers (:func:`safe_write_bytes`, :func:`safe_write_text`, :func:`open_append`)
-------------------------------------------------------------------------------
* A whole file is written to a temporary file made by :func:`tempfile.mkstemp` in the target's
  directory (``O_CREAT | O_EXCL``: a file or link planted under the temporary name is never
  opened), flushed, fsynced, then renamed over the target with :func:`os.replace` (which swaps
  directory entries: it never writes through a link) and the directory fsynced. A crash leaves
  the old file or the new one, complete.
* An existing target that is a symbolic link, a directory, a FIFO, a device or a socket is
  refused with :class:`UnsafeFileError` naming it (never followed, never replaced): a link
  planted where a product is written is an attack or a mistake, and either way not ours to
  remove.
* New files get mode ``0o666 & ~umask`` (``0o600`` for the tracker's state); a replaced file
  keeps its mode.
* :func:`open_append` (a file grown in place, such as the tracker's OEM) opens with
  ``O_NOFOLLOW | O_NONBLOCK`` (a FIFO never blocks the caller), checks with ``fstat`` that it
  holds a regular file with one hard link, and clears ``O_NONBLOCK``.

Readers (:func:`read_bytes_capped`, :func:`read_text_capped`)
-------------------------------------------------------------
* Opened with ``O_NONBLOCK`` (a FIFO without a writer does not block), checked with ``fstat``:
  anything but a regular file (FIFO, ``/dev/zero``, a directory, a socket) is refused with
  :class:`NotRegularFileError`; more than ``max_bytes`` bytes (default :data:`DEFAULT_MAX_BYTES`)
  with :class:`FileTooLargeError`, after reading at most ``max_bytes + 1`` bytes (a file that
  grows while read is still capped). Input files may be symbolic links (a user's choice).

Untrusted text in messages (:func:`safe_text`) and YAML (:func:`load_yaml_no_aliases`)
-------------------------------------------------------------------------------------
* Error messages show untrusted input through :func:`safe_text`: bounded whatever the object
  (a string is cut before ``repr``; containers through :class:`reprlib.Repr` limits, so a
  structure of shared references is never expanded).
* :func:`load_yaml_no_aliases` refuses YAML anchors and aliases before building anything (a
  few hundred bytes of nested aliases expand to hundreds of millions of items).
"""
from __future__ import annotations

import errno
import os
import reprlib
import stat
import tempfile

__all__ = ["DEFAULT_MAX_BYTES", "UnsafeFileError", "NotRegularFileError", "FileTooLargeError", "file_kind",
           "open_regular", "open_append", "check_target", "read_bytes_capped", "read_text_capped", "safe_write_bytes",
           "safe_write_text", "fsync_dir", "safe_text", "load_yaml_no_aliases", "TMP_MARK"]

#: Default cap of an input file, bytes (64 MiB; readers take ``max_bytes`` to raise it).
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
#: Marker in the names of temporary files (``<name>.<TMP_MARK>.<pid>.<random>``).
TMP_MARK = "tmp-hpgm"


class UnsafeFileError(OSError):
    """A path that is not what the caller may read or write (a link, a FIFO, ...): refused.

    ``str()`` is the message alone (it names the path), without the ``[Errno N]`` prefix.
    """

    def __str__(self) -> str:
        return self.strerror or super().__str__()


class NotRegularFileError(UnsafeFileError):
    """The path is not a regular file (a FIFO, a device, a directory, a socket, a link not followed)."""


class FileTooLargeError(UnsafeFileError):
    """The file holds more bytes than the reader's cap."""


def file_kind(mode: int) -> str | None:
    """What a non-regular file is ("a FIFO", ...), None for a regular file."""
    for test, name in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "not a regular file"


def _name(path) -> str:
    return safe_text(os.fspath(path), 200, quote=False)


def open_regular(path, flags: int = os.O_RDONLY, mode: int = 0o600, *, follow: bool = False) -> int:
    """``os.open`` that never blocks on a FIFO and (unless ``follow``) never follows a symbolic link;
    returns the fd of a regular file.

    ``O_NONBLOCK | O_CLOEXEC`` (and ``O_NOFOLLOW`` unless ``follow``) are added, then ``fstat``
    checks what was opened. Raises :class:`NotRegularFileError` for anything but a regular file
    (``FileNotFoundError`` when absent and ``O_CREAT`` is not given). ``O_NONBLOCK`` has no
    effect on a regular file.
    """
    extra = os.O_NONBLOCK | os.O_CLOEXEC | (0 if follow else os.O_NOFOLLOW)
    try:
        fd = os.open(path, flags | extra, mode)
    except OSError as exc:
        if exc.errno == errno.ELOOP and not follow:
            raise NotRegularFileError(errno.ELOOP, f"{_name(path)} is a symbolic link: not followed") from None
        if exc.errno in (errno.EISDIR, errno.ENXIO):
            kind: str | None = "a directory" if exc.errno == errno.EISDIR else "a FIFO or socket"
            raise NotRegularFileError(exc.errno, f"{_name(path)} is {kind}, not a regular file") from None
        raise
    kind = file_kind(os.fstat(fd).st_mode)
    if kind is not None:
        os.close(fd)
        raise NotRegularFileError(errno.EINVAL, f"{_name(path)} is {kind}, not a regular file")
    return fd


def open_append(path, mode: int = 0o644) -> int:
    """An fd appending to ``path`` (created if absent): a regular file with one hard link, never
    through a symbolic link, never blocking on a FIFO (``O_NONBLOCK`` cleared once checked)."""
    fd = open_regular(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, mode)
    try:
        st = os.fstat(fd)
        if st.st_nlink > 1:
            raise NotRegularFileError(errno.EMLINK, f"{_name(path)} has {st.st_nlink} hard links: appending would "
                                      "change another file too")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return fd


def read_bytes_capped(path, max_bytes: int = DEFAULT_MAX_BYTES) -> bytes:
    """The bytes of the regular file ``path`` (links followed); at most ``max_bytes`` of them.

    Raises :class:`NotRegularFileError` (FIFO, device, directory, ...), :class:`FileTooLargeError`
    (more than ``max_bytes``; at most ``max_bytes + 1`` bytes are read), ``OSError`` otherwise.
    """
    if not (isinstance(max_bytes, int) and max_bytes > 0):
        raise ValueError(f"max_bytes must be an int > 0, got {safe_text(max_bytes)}")
    fd = open_regular(path, os.O_RDONLY, follow=True)
    try:
        os.set_blocking(fd, True)
        size = os.fstat(fd).st_size
        if size > max_bytes:
            raise FileTooLargeError(errno.EFBIG, f"{_name(path)} holds {size} bytes, more than the cap of "
                                    f"{max_bytes} (raise the reader's max_bytes to read it)")
        chunks, n = [], 0
        while n <= max_bytes:
            b = os.read(fd, min(1 << 20, max_bytes + 1 - n))
            if not b:
                break
            chunks.append(b)
            n += len(b)
        if n > max_bytes:
            raise FileTooLargeError(errno.EFBIG, f"{_name(path)} grew past the cap of {max_bytes} bytes while read")
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_text_capped(path, max_bytes: int = DEFAULT_MAX_BYTES, encoding: str = "utf-8") -> str:
    """:func:`read_bytes_capped` decoded (``UnicodeDecodeError`` on invalid text; a UTF-8 BOM is kept)."""
    return read_bytes_capped(path, max_bytes).decode(encoding)


def fsync_dir(directory: str) -> None:
    """fsync a directory (its entries: a rename made durable); silent where directories have no fd."""
    try:
        fd = os.open(directory or ".", os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def check_target(path) -> None:
    """Raise :class:`NotRegularFileError` now if :func:`safe_write_bytes` would refuse ``path``
    (it exists and is a symbolic link or not a regular file): a command checks its outputs before
    hours of work rather than after."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    kind = file_kind(st.st_mode)
    if kind is not None:
        raise NotRegularFileError(errno.EEXIST, f"{_name(path)} is {kind}: refusing to replace or follow it "
                                  "(remove it or choose another name)")


def safe_write_bytes(path, data: bytes, *, mode: int | None = None, keep_previous: str | None = None) -> None:
    """Write ``data`` to ``path`` atomically and never through a link (module docstring).

    ``mode``: permission bits of a new file (default ``0o666 & ~umask``; an existing regular
    target keeps its own). ``keep_previous``: the old ``path`` is first renamed to it.
    Raises :class:`NotRegularFileError` when ``path`` exists and is not a regular file (a
    symbolic link included); on any error the temporary file is removed and the old file is intact.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None:
        check_target(path)
        mode = stat.S_IMODE(st.st_mode)
    elif mode is None:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(prefix=f"{os.path.basename(path)}.{TMP_MARK}.{os.getpid()}.", dir=directory)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fchmod(fh.fileno(), mode)
            os.fsync(fh.fileno())
        if keep_previous is not None and os.path.lexists(path):
            os.replace(path, keep_previous)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    fsync_dir(directory)


def safe_write_text(path, text: str, *, encoding: str = "utf-8", mode: int | None = None) -> None:
    """:func:`safe_write_bytes` of ``text`` encoded."""
    safe_write_bytes(path, text.encode(encoding), mode=mode)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxset = 3, 6, 6, 6, 6
_REPR.maxstring, _REPR.maxother, _REPR.maxlong = 60, 60, 40


def safe_text(value, limit: int = 80, *, quote: bool = True) -> str:
    """A bounded printable description of untrusted ``value`` for an error message.

    A string is cut to ``limit`` characters *before* it is quoted (``repr``) and marked ``...``;
    other objects go through :class:`reprlib.Repr` (3 levels, 6 items per container, so nested
    or shared structures are never expanded); the result is at most about ``limit + 10`` characters.
    ``quote=False`` returns a cut string without quotes (control characters still escaped).
    """
    if isinstance(value, str):
        cut = value[:limit]
        text = repr(cut)
        if not quote:
            text = text[1:-1]
        return text + ("..." if len(value) > limit else "")
    if isinstance(value, (bytes, bytearray)):
        return repr(bytes(value[:limit])) + ("..." if len(value) > limit else "")
    try:
        text = _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a hostile __repr__ does not spoil the message
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit + 10 else text[: limit + 10] + "..."


def load_yaml_no_aliases(text: str, source: str = "YAML"):
    """``yaml.safe_load(text)`` after refusing any anchor or alias (ValueError naming the line).

    The events are scanned first (linear in the text), so nothing is built for a refused document.
    """
    import yaml

    try:
        for event in yaml.parse(text, Loader=yaml.SafeLoader):
            anchor = getattr(event, "anchor", None)
            if isinstance(event, yaml.AliasEvent) or anchor is not None:
                line = event.start_mark.line + 1 if event.start_mark is not None else None
                raise ValueError(f"{source}: YAML anchors and aliases are not accepted (line {line})")
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{source}: not YAML: {safe_text(str(exc), 300, quote=False)}") from None
