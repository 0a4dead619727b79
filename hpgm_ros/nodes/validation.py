"""Validation of what reaches the tracker, with one reason code per refusal (no rclpy).

The tracker counts every refused observation under exactly one reason (``rejected_<reason>``
in its ``/diagnostics`` "observations" status) and every refused set of characteristic bounds
under one bounds reason (``bounds_rejected_<reason>``). What the carrier decoders already
refuse (:mod:`hpgm_ros.msg.codecs`, :mod:`hpgm_ros.msg.types`: schema version, keys, types,
NaN, ranges, units) is classified from the :class:`~hpgm_ros.msg.MessageError`'s ``field`` and
``kind``; what only the tracker can judge (its site and frame, plausible sigmas, the epoch
window) is checked here; ordering (old epochs, duplicates, time jumps) and the innovation gate
are decided by the tracker's worker.

Observation reasons
-------------------
========================  ==========================================================================
reason                    refused when
========================  ==========================================================================
``nonfinite``             az or el is NaN or infinite
``elevation``             el outside [-90, 90] deg (e.g. degrees sent as radians)
``azimuth``               az outside [0, 360] deg
``sigma``                 a sigma is NaN, <= 0, > pi (decoder) or outside [sigma_min_arcsec,
                          sigma_max_arcsec] (tracker parameters)
``frame``                 header.frame_id is not the tracker's ``site_frame_id``
``site``                  site lat/lon/height differ from the tracker's site
``epoch``                 the epoch is more than ``epoch_window_s`` from the frame model's t = 0
                          (e.g. an unset stamp, 1970)
``contract``              malformed CDR (the tracker's raw subscription counts it), or the carrier
                          does not follow the documented layout (schema version,
                          status name, missing/unknown/repeated keys, unparsable values), or any
                          other content error (negative stamp, empty frame_id, site latitude
                          outside [-90, 90])
``old``                   the epoch is older than the estimate (beyond the reorder window); it
                          counts in the custody streak
``gap``                   the epoch is more than ``max_gap_s`` after the estimate (a corrupted
                          stamp; a real long gap re-initialises after ``custody_loss_streak``)
``gated``                 the innovation gate refused it (another object, an outlier)
``numerical``             the update hit a numerical fault; the estimate was kept
``size``                  the carrier exceeds a size bound (frame_id, sensor_id or a key longer
                          than its limit, too many statuses or keys: ``hpgm_ros.msg.codecs``
                          ``SIZE_LIMITS``), refused before decoding
``journal``               with ``state_file``: its journal line could not be written (disk full,
                          I/O error), so the observation is not accepted (it would not survive a
                          restart); ``tracker: persistence`` is ERROR
``jump``                  held as a forward jump (more than max(20 x cadence, 1 h) after the
                          estimate) and not confirmed by the next observation
``overflow``              the queue already held ``max_queue`` observations (refused before the
                          journal)
========================  ==========================================================================

Duplicates are not refusals but ignored copies, counted apart (``duplicates``): an exact copy of
an observation already queued or processed (its content id, the tracker's persistence layer), an
epoch within ``duplicate_tolerance_s`` of the epoch already fused, or the epoch and angles of the
last observation the gate (or a fault) refused.

Bounds reasons: ``order`` (lower > upper), ``quantity`` (unknown quantity, or one repeated),
``units`` (the unit is not the quantity's), ``frame`` (header.frame_id, or the frame of range /
rates, is not the tracker's site frame), ``missing`` (lacks a quantity named in ``fuse``), ``inconsistent`` (no particle
satisfies them), ``size`` (above a size bound, refused before decoding), ``contract`` (anything
else the decoder refuses).

Echoes and floods: every received value quoted in a refusal text goes through
:func:`~hpgm_ros.msg.errors.clip` (200 characters, control characters escaped), and
:class:`WarningLimiter` lets the tracker log at most a few warnings per reason and interval,
then one line with the number suppressed (the counters count every refusal).
"""
from __future__ import annotations

import math

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.msg import MessageError
from hpgm_ros.msg.errors import clip
from hpgm_ros.sensors.characteristics import SITE_FRAME_QUANTITIES
from hpgm_ros.tracking.reasons import BOUNDS_REASONS, OBSERVATION_REASONS, WarningLimiter

__all__ = ["OBSERVATION_REASONS", "BOUNDS_REASONS", "observation_reason", "bounds_reason", "check_observation",
           "check_bounds_frames", "clip", "WarningLimiter"]

# OBSERVATION_REASONS, BOUNDS_REASONS, WarningLimiter: they live with the session (hpgm_ros.tracking.reasons)


def observation_reason(exc: MessageError) -> str:
    """Reason code of an observation the decoder refused (see the module docstring)."""
    field = getattr(exc, "field", None)
    if getattr(exc, "kind", "contract") == "size":
        return "size"
    if getattr(exc, "kind", "contract") != "value":
        return "contract"
    text = str(exc)
    if field in ("az_rad", "el_rad") and ("NaN" in text or "finite" in text):
        return "nonfinite"
    if field == "el_rad":
        return "elevation"
    if field == "az_rad":
        return "azimuth"
    if field in ("sigma_az_rad", "sigma_el_rad"):
        return "sigma"
    if field == "frame_id":
        return "frame"
    return "contract"


def bounds_reason(exc: Exception) -> str:
    """Reason code of characteristic bounds the decoder (or the core) refused."""
    field = getattr(exc, "field", None)
    if isinstance(exc, MessageError) and exc.kind == "size":
        return "size"
    if isinstance(exc, MessageError) and exc.kind == "value":
        if field == "lower" and "> upper" in str(exc):
            return "order"
        if field == "quantity" or (field == "bounds" and "appears twice" in str(exc)):
            return "quantity"
        if field == "unit":
            return "units"
        if field == "frame_id":
            return "frame"
        return "contract"
    if not isinstance(exc, MessageError) and "lower <= upper" in str(exc):  # core UniformCharacteristics
        return "order"
    return "contract"


def check_observation(ob, *, site_frame: str, site, site_tolerance_deg: float, sigma_min_arcsec: float,
                      sigma_max_arcsec: float, epoch_unix_s: float, epoch_window_s: float) -> tuple[str, str] | None:
    """``(reason, text)`` when a decoded :class:`~hpgm_ros.msg.AnglesObservation` is not for this
    tracker (frame, site, sigma range, epoch window), else None."""
    if ob.frame_id != site_frame:
        return "frame", (f"frame_id {clip(repr(ob.frame_id))} is not the tracker's site frame {site_frame!r} "
                         "(set site_frame_id, or remap the sensor)")
    tol = site_tolerance_deg
    # longitudes in [-180, 360]: -96.34 and 263.66 deg east are the same meridian
    dlon = (ob.site_lon_deg - site.lon_deg + 180.0) % 360.0 - 180.0
    if (abs(ob.site_lat_deg - site.lat_deg) > tol or abs(dlon) > tol
            or abs(ob.site_height_m - site.h_m) > 1.0):
        return "site", (f"site ({ob.site_lat_deg}, {ob.site_lon_deg}, {ob.site_height_m} m) is not the tracker's "
                        f"site ({site.lat_deg}, {site.lon_deg}, {site.h_m} m); set site_* parameters")
    for name in ("sigma_az_rad", "sigma_el_rad"):
        s_arcsec = getattr(ob, name) / ARCSEC_RAD
        if not sigma_min_arcsec <= s_arcsec <= sigma_max_arcsec:
            return "sigma", (f"{name} = {getattr(ob, name)!r} rad ({s_arcsec:.4g} arcsec) is outside "
                             f"[{sigma_min_arcsec:g}, {sigma_max_arcsec:g}] arcsec (sigma_min/max_arcsec)")
    dt = ob.stamp - epoch_unix_s
    if not (math.isfinite(dt) and abs(dt) <= epoch_window_s):
        return "epoch", (f"epoch {ob.stamp!r} s (Unix) is {dt:.4g} s from the frame model's t = 0, more than "
                         f"epoch_window_s = {epoch_window_s:g} s (unset header.stamp? wrong epoch_utc?)")
    return None


def check_bounds_frames(msg, site_frame: str) -> tuple[str, str] | None:
    """``("frame", text)`` when site-frame quantities (range, rates) of a decoded
    :class:`~hpgm_ros.msg.CharacteristicBounds` were computed for another site frame."""
    if msg.frame_id != site_frame:
        return "frame", (f"bounds computed for site frame {clip(repr(msg.frame_id))}, not the tracker's {site_frame!r}")
    for b in msg.bounds:
        if b.quantity in SITE_FRAME_QUANTITIES and b.frame != site_frame:
            return "frame", (f"{clip(b.quantity)} bounds are for frame {clip(repr(b.frame))}, not the tracker's site frame "
                             f"{site_frame!r}")
    return None

