"""Every conversion between the core's types and the logical messages, in one place.

The message layer's dataclasses (:mod:`hpgm_ros.msg.types`) are the wire forms; the core types
(:class:`hpgm_ros.sensors.measurement.AnglesMeasurement`, the characteristic bounds
:class:`hpgm_ros.sensors.characteristics.UniformCharacteristics`, the mixture) are what the
algorithms use. Nodes, tests and tools convert only through these functions.

Time: a message's ``stamp`` is a UTC instant as Unix seconds; a core epoch ``t_s`` is seconds from
the frame model's epoch, whose Unix time the caller passes as ``epoch_unix_s``.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.astro.frames import FrameModel, Site, eci_to_enu_matrix
from hpgm_ros.msg.types import (
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    FilterInfo,
    MixtureMsg,
    PosteriorSummary,
    enu_sigmas,
)
from hpgm_ros.sensors.characteristics import CHARACTERISTICS, UniformCharacteristics

__all__ = ["measurement_from_observation", "observation_from_measurement", "site_of", "posterior_summary_of",
           "mixture_msg_of", "filter_info_of", "message_stage", "bounds_from_message", "message_from_bounds"]


def site_of(ob: AnglesObservation) -> Site:
    """The geodetic site (WGS-84) an observation message names."""
    return Site(ob.site_lat_deg, ob.site_lon_deg, ob.site_height_m)


def measurement_from_observation(ob: AnglesObservation, epoch_unix_s: float) -> "AnglesMeasurement":  # noqa: F821
    """Message -> the core measurement: ``t_s = stamp - epoch_unix_s``, z = the message's angle pair (rad;
    ``kind`` = its ``angles``, "azel" or "radec"), the message's site."""
    from hpgm_ros.sensors.measurement import AnglesMeasurement

    return AnglesMeasurement(ob.stamp - epoch_unix_s, (ob.az_rad, ob.el_rad), (ob.sigma_az_rad, ob.sigma_el_rad),
                             ob.angles, site_of(ob))


def observation_from_measurement(meas, epoch_unix_s: float, *, frame_id: str, sensor_id: str = "",
                                 site: Site | None = None) -> AnglesObservation:
    """The core measurement -> message (``stamp = epoch_unix_s + t_s``); ``site`` defaults to the measurement's."""
    site = site if site is not None else meas.site
    if site is None:
        raise ValueError("the measurement names no site: pass site=")
    return AnglesObservation(
        stamp=epoch_unix_s + float(meas.t_s), frame_id=frame_id, sensor_id=sensor_id,
        az_rad=float(meas.z[0]), el_rad=float(meas.z[1]), sigma_az_rad=float(meas.sigma_rad[0]),
        sigma_el_rad=float(meas.sigma_rad[1]), site_lat_deg=site.lat_deg, site_lon_deg=site.lon_deg,
        site_height_m=site.h_m, angles=meas.kind)


def message_stage(stage: str) -> str:
    """A filter stage name as the messages spell it: the stages' own names are already identifiers
    (:data:`hpgm_ros.msg.types.KNOWN_STAGES`); a hyphen (a name from before they were, ``kf-iod`` in an
    old saved state) becomes ``_``."""
    return stage.replace("-", "_")


def posterior_summary_of(mixture, t_s: float, stamp: float, *, frame_id: str, stage: str, update_index: int,
                         entropy: float, site: Site, model: FrameModel, enu_frame_id: str) -> PosteriorSummary:
    """The moment-matched summary of a posterior mixture (ECI km, km/s) at epoch ``t_s`` (s from the frame
    epoch; ``stamp`` its UTC Unix s), with the sigmas along the site's ENU axes (velocity inertial, m/s)."""
    mean, cov = mixture.moment_match()
    cov = 0.5 * (cov + cov.T)
    sig_p, sig_v = enu_sigmas(cov, eci_to_enu_matrix(site, t_s, model))
    return PosteriorSummary(
        stamp=stamp, frame_id=frame_id, stage=message_stage(stage), update_index=update_index,
        n_components=mixture.n_components, entropy=entropy, mean_position_km=mean[:3],
        mean_velocity_km_s=mean[3:], covariance=cov, enu_frame_id=enu_frame_id,
        sigma_position_enu_km=sig_p, sigma_velocity_enu_m_s=sig_v)


def mixture_msg_of(mixture, stamp: float, frame_id: str) -> MixtureMsg:
    """The whole mixture (covariances symmetrised) as the GaussianMixture message."""
    return MixtureMsg(stamp=stamp, frame_id=frame_id, weights=mixture.weights, means=mixture.means,
                      covs=0.5 * (mixture.covs + np.swapaxes(mixture.covs, -1, -2)))


def filter_info_of(info, n_components: int, entropy: float, nees: float, truth_hpd: float, stamp: float, *,
                   frame_id: str, n_obs_accepted: int, n_obs_rejected: int) -> FilterInfo:
    """A filter StepInfo and its metrics (NaN where unknown) -> the FilterInfo message."""
    acc = info.accept_rate
    return FilterInfo(
        stamp=stamp, frame_id=frame_id, stage=message_stage(info.stage), update_index=info.index,
        n_components=n_components, entropy=float(entropy), ess=math.nan if info.ess is None else float(info.ess),
        mcmc_acceptance=math.nan if acc is None else float(min(max(acc, 0.0), 1.0)),
        nees=float(nees), truth_hpd_level=float(truth_hpd), runtime_s=float(info.runtime_s),
        n_obs_accepted=n_obs_accepted, n_obs_rejected=n_obs_rejected)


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
