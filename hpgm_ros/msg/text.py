"""Human-readable, YAML-like text of each logical message (``python -m hpgm_ros echo``).

Angles are also shown in degrees (sigmas in arcsec), covariances as standard deviations plus a
correlation matrix, and stamps as ISO 8601 UTC besides the seconds. The text is for people; use
the codecs for data.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.msg.errors import MessageError
from hpgm_ros.msg.stamps import stamp_iso
from hpgm_ros.msg.types import (
    AnglesObservation,
    CharacteristicBounds,
    FilterInfo,
    MixtureMsg,
    PosteriorSummary,
    TrackList,
)

__all__ = ["format_summary"]


def _g(x: float, digits: int = 10) -> str:
    return f"{x:.{digits}g}" if math.isfinite(x) else ("nan" if math.isnan(x) else ("inf" if x > 0 else "-inf"))


def _vec(a, digits: int = 8) -> str:
    return "[" + ", ".join(_g(float(v), digits) for v in np.ravel(a)) + "]"


def _stamp_lines(obj) -> list[str]:
    return [f"stamp: {obj.stamp:.9f}  # {stamp_iso(obj.stamp)}", f"frame_id: {obj.frame_id}"]


def _cov_lines(cov: np.ndarray, indent: str) -> list[str]:
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    scale = np.where(sig > 0, sig, 1.0)
    corr = cov / np.outer(scale, scale)
    lines = [f"{indent}sigma: {_vec(sig[:3], 6)} km, {_vec(sig[3:], 6)} km/s",
             f"{indent}correlation:  # x y z vx vy vz"]
    lines += [f"{indent}  - [" + ", ".join(f"{c:+.4f}" for c in row) + "]" for row in corr]
    return lines


def format_summary(obj) -> str:
    """YAML-like multi-line text of a logical message (no trailing newline).

    Parameters
    ----------
    obj : AnglesObservation | PosteriorSummary | MixtureMsg | CharacteristicBounds | FilterInfo | TrackList

    Raises
    ------
    MessageError
        ``obj`` is not a logical message.
    """
    name = type(obj).__name__
    lines = [f"{name}:  # schema {getattr(type(obj), 'SCHEMA_VERSION', '?')}"]
    body: list[str] = []
    if isinstance(obj, AnglesObservation):
        body += _stamp_lines(obj)
        body += [
            f"sensor_id: {obj.sensor_id!r}",
            f"angles: {obj.angles!r}",
            (f"az_rad: {obj.az_rad!r}  # {math.degrees(obj.az_rad):.7f} deg from North toward East"
             if obj.angles == "azel" else
             f"az_rad: {obj.az_rad!r}  # right ascension {math.degrees(obj.az_rad):.7f} deg (ICRF)"),
            (f"el_rad: {obj.el_rad!r}  # {math.degrees(obj.el_rad):.7f} deg" if obj.angles == "azel" else
             f"el_rad: {obj.el_rad!r}  # declination {math.degrees(obj.el_rad):.7f} deg (ICRF)"),
            f"sigma_az_rad: {obj.sigma_az_rad!r}  # {obj.sigma_az_rad / ARCSEC_RAD:.4g} arcsec",
            f"sigma_el_rad: {obj.sigma_el_rad!r}  # {obj.sigma_el_rad / ARCSEC_RAD:.4g} arcsec",
            f"site: {{lat_deg: {obj.site_lat_deg!r}, lon_deg: {obj.site_lon_deg!r}, height_m: {obj.site_height_m!r}}}",
        ]
    elif isinstance(obj, PosteriorSummary):
        body += _stamp_lines(obj)
        body += [
            f"stage: {obj.stage}",
            f"update_index: {obj.update_index}",
            f"n_components: {obj.n_components}",
            f"entropy: {_g(obj.entropy)}  # nats",
            f"mean_position_km: {_vec(obj.mean_position_km, 12)}",
            f"mean_velocity_km_s: {_vec(obj.mean_velocity_km_s, 12)}",
            f"sigma_position_enu_km: {_vec(obj.sigma_position_enu_km, 6)}  # E, N, U of {obj.enu_frame_id}",
            f"sigma_velocity_enu_m_s: {_vec(obj.sigma_velocity_enu_m_s, 6)}  # E, N, U of {obj.enu_frame_id}",
            "covariance:",
        ]
        body += _cov_lines(obj.covariance, "  ")
    elif isinstance(obj, MixtureMsg):
        body += _stamp_lines(obj)
        order = np.argsort(-obj.weights, kind="stable")
        body.append(f"n_components: {obj.n_components}  # listed by decreasing weight")
        body.append("components:")
        for k in order:
            body.append(f"  - index: {int(k)}")
            body.append(f"    weight: {_g(float(obj.weights[k]))}")
            body.append(f"    mean: {_vec(obj.means[k, :3], 10)} km, {_vec(obj.means[k, 3:], 8)} km/s")
            sig = np.sqrt(np.clip(np.diag(obj.covs[k]), 0.0, None))
            body.append(f"    sigma: {_vec(sig[:3], 5)} km, {_vec(sig[3:], 5)} km/s")
    elif isinstance(obj, CharacteristicBounds):
        body += _stamp_lines(obj)
        body.append("bounds:")
        for b in obj.bounds:
            body.append(f"  - quantity: {b.quantity}")
            body.append(f"    lower: {_vec(b.lower, 10)}")
            body.append(f"    upper: {_vec(b.upper, 10)}")
            body.append(f"    unit: {b.unit}")
            body.append(f"    frame: {b.frame}")
    elif isinstance(obj, FilterInfo):
        body += _stamp_lines(obj)
        body += [
            f"stage: {obj.stage}",
            f"update_index: {obj.update_index}",
            f"n_components: {obj.n_components}",
            f"entropy: {_g(obj.entropy)}  # nats",
            f"ess: {_g(obj.ess, 6)}",
            f"mcmc_acceptance: {_g(obj.mcmc_acceptance, 4)}",
            f"nees: {_g(obj.nees, 6)}",
            f"truth_hpd_level: {_g(obj.truth_hpd_level, 4)}",
            f"runtime_s: {_g(obj.runtime_s, 4)}",
            f"n_obs_accepted: {obj.n_obs_accepted}",
            f"n_obs_rejected: {obj.n_obs_rejected}",
        ]
    elif isinstance(obj, TrackList):
        body += _stamp_lines(obj)
        n_conf = sum(t.status == "confirmed" for t in obj.tracks)
        body.append(f"tracks:  # {len(obj.tracks)} live, {n_conf} confirmed")
        for t in obj.tracks:
            age = (f"  # {stamp_iso(t.epoch_s)}" if math.isfinite(t.epoch_s) else "  # no estimate yet")
            body += [
                f"  - track_id: {t.track_id}",
                f"    status: {t.status}",
                f"    epoch_s: {_g(t.epoch_s, 15)}{age}",
                f"    last_update_s: {_g(t.last_update_s, 15)}",
                f"    n_associated: {t.n_associated}",
                f"    update_index: {t.update_index}",
                f"    score: {_g(t.score, 5)}  # nats",
                f"    stage: {t.stage}",
                f"    mean_position_km: {_vec(t.mean_position_km, 10)}",
                f"    mean_velocity_km_s: {_vec(t.mean_velocity_km_s, 8)}",
                f"    sigma_position_enu_km: {_vec(t.sigma_position_enu_km, 5)}  # E, N, U of {t.enu_frame_id}",
                f"    sigma_velocity_enu_m_s: {_vec(t.sigma_velocity_enu_m_s, 5)}  # E, N, U of {t.enu_frame_id}",
            ]
    else:
        raise MessageError(f"format_summary: {name} is not an hpgm_ros logical message")
    return "\n".join(lines + ["  " + line for line in body])
