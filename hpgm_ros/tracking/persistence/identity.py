"""Identities: the configuration fingerprint of a run, the content id of an observation, the
epoch text of log lines.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from typing import Any, Iterable

import numpy as np

from hpgm_ros.filters.hpgm import FINGERPRINT_VERSION, FilterConfig
from hpgm_ros.sensors.protocols import AnglesModel
from hpgm_ros.tracking.persistence.common import FORMAT_VERSION


# --------------------------------------------------------------------------------- identities
def canonical(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj)
    if isinstance(obj, (np.integer, int)) and not isinstance(obj, bool):
        return int(obj)
    return obj


def config_fingerprint(config: FilterConfig, sensor: AnglesModel) -> str:
    """``"v2:"`` + SHA-256 (hex) of everything that gives a saved estimate its meaning.

    Covers every :class:`FilterConfig` setting as its nested dataclasses hold it
    (:meth:`FilterConfig.fingerprint_dict`; the prefix is its layout,
    :data:`~hpgm_ros.filters.hpgm.FINGERPRINT_VERSION`), the site (deg, deg, m), the frame model
    (epoch, tilt, phase, node, constants) and the sensor's default sigma (rad), plus
    :data:`FORMAT_VERSION`. Not covered: the node's ``seed`` (a resumed run continues the saved
    random stream), the runtime parameters (delays, markers, ...) and the filter's
    :data:`~hpgm_ros.filters.hpgm.RUNTIME_ONLY_SETTINGS`.
    """
    payload = {"format": FORMAT_VERSION, "filter": config.fingerprint_dict(), "site": sensor.site.as_dict(),
               "frame": sensor.model.as_dict(), "sensor_sigma_rad": sensor.sigma_rad}
    text = json.dumps(canonical(payload), sort_keys=True, separators=(",", ":"))
    return f"{FINGERPRINT_VERSION}:" + hashlib.sha256(text.encode()).hexdigest()


def fingerprint_mismatch(what: str, stored: Any, current: str) -> str:
    """The message of a file written under another fingerprint than ``current``: an unversioned one
    (written before the ``v2`` layout, by an older hpgm_ros) is named as such, since no setting of
    this version resumes it."""
    stored = str(stored)
    if ":" not in stored and ":" in current:
        return (f"{what} was written by an older hpgm_ros (an unversioned configuration fingerprint "
                f"{stored[:12]}, before the {FINGERPRINT_VERSION} layout of this run's {current[:15]}): it cannot "
                "be resumed by this version")
    return (f"{what} was written by another configuration (fingerprint {stored[:15]}, this run "
            f"{current[:15]}): filter, site or frame parameters changed")


def observation_id(stamp_unix_s: float, z_rad: Iterable[float], sigma_rad: Iterable[float]) -> str:
    """Content id (16 hex digits) of an observation: its epoch (Unix s), [az, el] and sigmas (rad).

    Two messages with the same epoch, angles and sigmas carry the same information: fusing both
    would count it twice, so they share an id.
    """
    vals = [float(stamp_unix_s), *map(float, z_rad), *map(float, sigma_rad)]
    return hashlib.sha256("|".join(repr(v) for v in vals).encode()).hexdigest()[:16]



def describe_epoch(t_s: float | None, epoch_unix_s: float) -> str:
    """``t = 1234.5 s (2024-05-03T03:01:49Z)`` for log lines (``prior`` when None)."""
    if t_s is None or not math.isfinite(t_s):
        return "prior (no update yet)"
    iso = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(epoch_unix_s + t_s))
    return f"t = {t_s:.3f} s ({iso}Z)"
