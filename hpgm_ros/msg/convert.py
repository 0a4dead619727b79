"""Every conversion between the core's types and the logical messages, in one place.

The message layer's dataclasses (:mod:`hpgm_ros.msg.types`) are the wire forms; the core types
(:class:`hpgm_ros.sensors.measurement.AnglesMeasurement`, the characteristic bounds
:class:`hpgm_ros.sensors.characteristics.UniformCharacteristics`, the mixture) are what the
algorithms use. Nodes, tests and tools convert only through these functions.

Time: a message's ``stamp`` is a UTC instant as Unix seconds; a core epoch ``t_s`` is seconds from
the frame model's epoch, whose Unix time the caller passes as ``epoch_unix_s``.
"""
from __future__ import annotations

from hpgm_ros.astro.frames import Site
from hpgm_ros.msg.types import AnglesObservation, CharacteristicBound, CharacteristicBounds
from hpgm_ros.sensors.characteristics import CHARACTERISTICS, UniformCharacteristics

__all__ = ["measurement_from_observation", "observation_from_measurement", "site_of", "bounds_from_message",
           "message_from_bounds"]


def site_of(ob: AnglesObservation) -> Site:
    """The geodetic site (WGS-84) an observation message names."""
    return Site(ob.site_lat_deg, ob.site_lon_deg, ob.site_height_m)


def measurement_from_observation(ob: AnglesObservation, epoch_unix_s: float) -> "AnglesMeasurement":  # noqa: F821
    """Message -> the core measurement: ``t_s = stamp - epoch_unix_s``, z = [az, el] rad, the message's site."""
    from hpgm_ros.sensors.measurement import AnglesMeasurement

    return AnglesMeasurement(ob.stamp - epoch_unix_s, (ob.az_rad, ob.el_rad), (ob.sigma_az_rad, ob.sigma_el_rad),
                             "azel", site_of(ob))


def observation_from_measurement(meas, epoch_unix_s: float, *, frame_id: str, sensor_id: str = "",
                                 site: Site | None = None) -> AnglesObservation:
    """The core measurement -> message (``stamp = epoch_unix_s + t_s``); ``site`` defaults to the measurement's."""
    site = site if site is not None else meas.site
    if site is None:
        raise ValueError("the measurement names no site: pass site=")
    if meas.kind != "azel":
        raise ValueError(f"AnglesObservation carries az/el only, not {meas.kind!r}")
    return AnglesObservation(
        stamp=epoch_unix_s + float(meas.t_s), frame_id=frame_id, sensor_id=sensor_id,
        az_rad=meas.az_rad, el_rad=meas.el_rad, sigma_az_rad=meas.sigma_az_rad, sigma_el_rad=meas.sigma_el_rad,
        site_lat_deg=site.lat_deg, site_lon_deg=site.lon_deg, site_height_m=site.h_m)


def message_from_bounds(bounds: UniformCharacteristics, stamp: float, site_frame: str) -> CharacteristicBounds:
    """Core bounds -> the logical message: units and frames from the registry
    (:data:`~hpgm_ros.sensors.characteristics.CHARACTERISTICS`; range and rates in ``site_frame``,
    energy and jacobi ``synodic``), ``stamp`` (Unix s) and ``frame_id = site_frame``."""
    items = tuple(CharacteristicBound(quantity=name, lower=lo, upper=hi, unit=CHARACTERISTICS[name].unit,
                                      frame=CHARACTERISTICS[name].message_frame(site_frame))
                  for name, (lo, hi) in bounds.bounds.items())
    return CharacteristicBounds(stamp=stamp, frame_id=site_frame, bounds=items)


def bounds_from_message(msg: CharacteristicBounds) -> UniformCharacteristics:
    """The logical message -> core bounds (what the tracker fuses); the message's frames are checked by
    the tracker (:func:`hpgm_ros.nodes.validation.check_bounds_frames`), not here."""
    return UniformCharacteristics({b.quantity: (b.lower, b.upper) for b in msg.bounds})
