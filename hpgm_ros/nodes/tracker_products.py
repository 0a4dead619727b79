"""The tracker's orbit products on disk: the ``oem_file`` parameter (docs/NODES.md, "Orbit products").

With ``oem_file`` set, every update that publishes a posterior also appends one segment to that
CCSDS OEM (:class:`hpgm_ros.formats.odm.OemAppender`: metadata, the moment-matched state in km,
km/s and its ``COVARIANCE`` block, written whole, flushed and fsynced): ``CENTER_NAME = EARTH``,
``REF_FRAME`` = ``oem_ref_frame``, ``TIME_SYSTEM = UTC``, the epoch = ``epoch_utc`` + ``t_s``. An
existing file is continued (a restarted tracker appends after its last epoch; an update at or
before it is logged and skipped); a file whose last segment was cut (a crash while writing) is
moved aside to ``<oem_file>.corrupt`` and a new one started. A write error is logged and never
stops the tracker.
"""
from __future__ import annotations

import os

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


class OemProducts:
    """Appends each published update to ``params["oem_file"]`` (nothing when it is empty)."""

    def __init__(self, params: dict, frame_model, log):
        self.log = log
        self.path = params.get("oem_file", "")
        self.epoch = UtcEpoch.from_datetime(frame_model.epoch_utc)
        self.n_written = 0
        self.appender = None
        if not self.path:
            return
        last = None
        if os.path.exists(self.path) and os.path.getsize(self.path) > 0:
            try:
                segs = read_oem(self.path)
                last = max((e for s in segs for e in s.epochs), default=None)
            except (FormatError, OSError, UnicodeDecodeError) as exc:
                os.replace(self.path, self.path + ".corrupt")
                log.warning(f"oem_file {self.path} is not a readable OEM ({exc}); moved to {self.path}.corrupt")
        self.appender = OemAppender(self.path, object_name=params.get("oem_object_name", "UNKNOWN"),
                                    object_id=params.get("oem_object_name", "UNKNOWN"),
                                    ref_frame=params.get("oem_ref_frame", "GCRF"), last_epoch=last)

    def write(self, result) -> None:
        """Append the update of a :class:`~hpgm_ros.tracking.session.StepResult` with a record."""
        rec = result.record
        if self.appender is None or rec is None:
            return
        epoch = self.epoch.plus_seconds(float(result.state.t_s))
        try:
            self.appender.append(epoch, rec.mean, rec.cov)
            self.n_written += 1
        except (OSError, ValueError) as exc:
            self.log.error(f"oem_file {self.path}: update {rec.info.index} at {epoch} not written: {exc}")
