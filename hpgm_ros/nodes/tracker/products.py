"""The tracker's orbit products on disk: the ``oem_file`` parameter (docs/NODES.md, "Orbit products").

With ``oem_file`` set, every update that publishes a posterior also appends one segment to that
CCSDS OEM (:class:`hpgm_ros.formats.odm.OemAppender`: metadata, the moment-matched state in km,
km/s and its ``COVARIANCE`` block, written whole with one ``os.write`` and fsynced): ``CENTER_NAME
= EARTH``, ``REF_FRAME`` = ``oem_ref_frame``, ``TIME_SYSTEM = UTC``, the epoch = ``epoch_utc`` +
``t_s``. An existing file is continued (a restarted tracker appends after its last epoch; an
update at or before it is logged and skipped).

The file is handled like ``state_file``: opened with ``O_NOFOLLOW | O_NONBLOCK`` and checked with
``fstat`` (:func:`hpgm_ros.fileio.open_append`), so a symbolic link, a FIFO, a device, a directory
or a hard-linked file is refused (never followed, never blocked on, never renamed). A file that
does not parse as an OEM is moved aside only when it is recognisably ours (``CCSDS_OEM_VERS``
then ``ORIGINATOR = HPGM_ROS`` in its header: a crash cut its last segment) to
``<oem_file>.corrupt`` (``.corrupt-<n>`` if that exists) and a new one started; any other file
is left untouched and nothing is written. A refusal or a write error is logged and never stops
the tracker; ``/diagnostics`` then reports ``products`` as ERROR with the reason.
"""
from __future__ import annotations

import os

from hpgm_ros.fileio import DEFAULT_MAX_BYTES, open_regular, safe_text
from hpgm_ros.formats import FormatError, OemAppender, read_oem
from hpgm_ros.formats.odm import OEM_FRAMES
from hpgm_ros.formats.utc import UtcEpoch
from hpgm_ros.nodes.common import ParamSpec

__all__ = ["OEM_PARAMETERS", "OemProducts"]

#: The tracker's product parameters (read-only: set at start-up).
OEM_PARAMETERS = [
    ParamSpec("oem_file", "", "CCSDS OEM appended with each update's state and covariance (km, km/s; one "
              "segment per update, flushed); empty = none.", read_only=True),
    ParamSpec("oem_ref_frame", "GCRF", "REF_FRAME written in oem_file (the filter's ECI frame).", read_only=True,
              choices=OEM_FRAMES),
    ParamSpec("oem_object_name", "UNKNOWN", "OBJECT_NAME and OBJECT_ID written in oem_file.", read_only=True),
]


#: The header line that marks an OEM as written by hpgm_ros (OemAppender's originator).
_OURS = "ORIGINATOR = HPGM_ROS"


def _looks_like_ours(head: bytes) -> bool:
    lines = [ln.strip() for ln in head.decode("utf-8", "replace").splitlines()[:8]]
    return bool(lines) and lines[0].startswith("CCSDS_OEM_VERS") and _OURS in lines


class OemProducts:
    """Appends each published update to ``params["oem_file"]`` (nothing when it is empty).

    ``error`` holds why the file is not written (None while it is), ``n_failed`` the updates not
    written; :meth:`status` is the ``/diagnostics`` view.
    """

    def __init__(self, params: dict, frame_model, log):
        self.log = log
        self.path = params.get("oem_file", "")
        self.epoch = UtcEpoch.from_datetime(frame_model.epoch_utc)
        self.n_written = 0
        self.n_failed = 0
        self.error = None
        self.appender = None
        if not self.path:
            return
        try:
            last = self._last_epoch()
        except _Refused as exc:
            self.error = str(exc)
            log.error(f"oem_file {self.path}: {exc}; no OEM will be written")
            return
        self.appender = OemAppender(self.path, object_name=params.get("oem_object_name", "UNKNOWN"),
                                    object_id=params.get("oem_object_name", "UNKNOWN"),
                                    ref_frame=params.get("oem_ref_frame", "GCRF"), last_epoch=last)

    def _last_epoch(self):
        """The last epoch of an existing OEM of ours (None: absent or empty); _Refused if not ours."""
        try:
            fd = open_regular(self.path, os.O_RDONLY)  # no link followed, a FIFO never blocks
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise _Refused(exc.strerror or str(exc)) from None
        try:
            st = os.fstat(fd)
            if st.st_nlink > 1:
                raise _Refused(f"has {st.st_nlink} hard links (appending would change another file too)")
            if st.st_size == 0:
                return None
            if st.st_size > DEFAULT_MAX_BYTES * 16:
                raise _Refused(f"holds {st.st_size} bytes: too large to continue (choose a new oem_file)")
            os.set_blocking(fd, True)
            with os.fdopen(os.dup(fd), "rb") as fh:
                data = fh.read()
        finally:
            os.close(fd)
        try:
            segs = read_oem(text=data.decode("utf-8"))
            return max((e for s in segs for e in s.epochs), default=None)
        except (FormatError, ValueError, UnicodeDecodeError) as exc:
            if not _looks_like_ours(data[:4096]):
                raise _Refused("is not an OEM written by hpgm_ros: left untouched (choose another oem_file or "
                               "remove it)") from None
            aside = self.path + ".corrupt"
            n = 1
            while os.path.lexists(aside):
                n += 1
                aside = f"{self.path}.corrupt-{n}"
            os.replace(self.path, aside)
            self.log.warning(f"oem_file {self.path} is not a readable OEM ({safe_text(str(exc), 200, quote=False)}); "
                             f"moved to {aside}")
            return None

    def write(self, result) -> None:
        """Append the update of a :class:`~hpgm_ros.tracking.session.StepResult` with a record."""
        rec = result.record
        if self.appender is None or rec is None:
            return
        epoch = self.epoch.plus_seconds(float(result.state.t_s))
        try:
            self.appender.append(epoch, rec.mean, rec.cov)
            self.n_written += 1
            self.error = None
        except (OSError, ValueError) as exc:
            text = getattr(exc, "strerror", None) or str(exc)
            if isinstance(exc, OSError):
                self.n_failed += 1
                self.error = text
            self.log.error(f"oem_file {self.path}: update {rec.info.index} at {epoch} not written: {text}")

    def status(self) -> dict | None:
        """``{"level", "message", "values"}`` for ``/diagnostics`` (None without ``oem_file``)."""
        if not self.path:
            return None
        values = {"oem_file": self.path, "n_written": self.n_written, "n_failed": self.n_failed,
                  "error": self.error or ""}
        if self.error is not None:
            return {"level": "ERROR", "message": f"oem_file not written: {self.error}", "values": values}
        return {"level": "OK", "message": f"{self.n_written} segment(s) appended to {self.path}", "values": values}


class _Refused(Exception):
    """The oem_file is not ours to append to (the message says why)."""
