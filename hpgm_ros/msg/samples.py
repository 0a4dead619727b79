"""Random valid logical messages, for tests and demos (seeded; content is plausible, not physical).

Stamps are whole nanoseconds (``k / 1e9``), so they survive ``builtin_interfaces/Time`` exactly.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.msg.types import (
    QUANTITY_SIZES,
    QUANTITY_UNITS,
    AnglesObservation,
    CharacteristicBound,
    CharacteristicBounds,
    FilterInfo,
    MixtureMsg,
    PosteriorSummary,
    TrackList,
    TrackSummary,
    enu_sigmas,
)
from hpgm_ros.sensors.characteristics import CHARACTERISTICS

__all__ = ["random_stamp", "random_covariance", "random_rotation", "random_message", "random_messages"]

#: Typical 1-sigma scales of position (km) and velocity (km/s) in the samples.
_SCALES = np.array([400.0, 150.0, 80.0, 0.01, 0.015, 0.025])


def random_stamp(rng: np.random.Generator, low_s: float = 1.0e9, high_s: float = 2.0e9) -> float:
    """Epoch in [low_s, high_s) s, a whole number of nanoseconds."""
    return int(rng.integers(int(low_s * 1e9), int(high_s * 1e9))) / 1e9


def random_covariance(rng: np.random.Generator, scales=_SCALES, size: int | None = None) -> np.ndarray:
    """Symmetric positive-definite (6, 6) (or (size, 6, 6)) with correlations and the given scales."""
    n = 1 if size is None else size
    a = rng.normal(size=(n, 6, 6)) / math.sqrt(6.0) + np.eye(6)
    corr = a @ np.swapaxes(a, -1, -2)
    d = np.sqrt(np.diagonal(corr, axis1=-2, axis2=-1))
    corr = corr / (d[:, :, None] * d[:, None, :])
    s = np.asarray(scales, dtype=np.float64) * rng.uniform(0.5, 2.0, size=(n, 6))
    cov = corr * s[:, :, None] * s[:, None, :]
    cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
    return cov[0] if size is None else cov


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A random proper rotation matrix (3, 3)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_message(kind: str, rng: np.random.Generator, *, n_components: int | None = None):
    """One random valid message; ``kind`` is an IDL stem (``"GaussianMixture"`` -> MixtureMsg).

    ``n_components`` fixes K of a mixture (default: random in 1..8).
    """
    stamp = random_stamp(rng)
    if kind == "AnglesObservation":
        return AnglesObservation(
            stamp=stamp, frame_id="college_station_enu", sensor_id=f"scope{int(rng.integers(10))}",
            az_rad=float(rng.uniform(0.0, 2.0 * math.pi)), el_rad=float(rng.uniform(-0.5, 0.5) * math.pi),
            sigma_az_rad=float(rng.uniform(0.5, 3.0) * ARCSEC_RAD), sigma_el_rad=float(rng.uniform(0.5, 3.0) * ARCSEC_RAD),
            site_lat_deg=float(rng.uniform(-90.0, 90.0)), site_lon_deg=float(rng.uniform(-180.0, 180.0)),
            site_height_m=float(rng.uniform(-50.0, 4000.0)),
        )
    if kind == "PosteriorSummary":
        cov = random_covariance(rng)
        sig_p, sig_v = enu_sigmas(cov, random_rotation(rng))
        return PosteriorSummary(
            stamp=stamp, frame_id="eci", stage=str(rng.choice(["pgm2", "pgm1"])),
            update_index=int(rng.integers(0, 50)), n_components=int(rng.integers(1, 12)),
            entropy=float(rng.normal(10.0, 5.0)),
            mean_position_km=rng.uniform(-4e5, 4e5, 3), mean_velocity_km_s=rng.uniform(-2.0, 2.0, 3),
            covariance=cov, enu_frame_id="college_station_enu",
            sigma_position_enu_km=sig_p, sigma_velocity_enu_m_s=sig_v,
        )
    if kind == "GaussianMixture":
        k = int(rng.integers(1, 9)) if n_components is None else int(n_components)
        w = rng.dirichlet(np.ones(k))
        return MixtureMsg(
            stamp=stamp, frame_id="eci", weights=w,
            means=np.concatenate([rng.uniform(-4e5, 4e5, (k, 3)), rng.uniform(-2.0, 2.0, (k, 3))], axis=1),
            covs=random_covariance(rng, size=k),
        )
    if kind == "CharacteristicBounds":
        bounds = []
        for q in rng.permutation(list(QUANTITY_UNITS)):
            n = QUANTITY_SIZES[q]
            lo = rng.uniform(0.0, 1.0, n)
            hi = lo + rng.uniform(0.0, 1.0, n)
            if q == "energy":
                lo = np.array([-np.inf])  # one-sided bound
            bounds.append(CharacteristicBound(quantity=str(q), lower=lo, upper=hi, unit=QUANTITY_UNITS[q],
                                              frame=CHARACTERISTICS[q].message_frame("college_station_enu")))
        return CharacteristicBounds(stamp=stamp, frame_id="college_station_enu", bounds=tuple(bounds))
    if kind == "FilterInfo":
        truth = bool(rng.integers(2))
        return FilterInfo(
            stamp=stamp, frame_id="eci", stage="pgm2", update_index=int(rng.integers(0, 50)),
            n_components=int(rng.integers(1, 12)), entropy=float(rng.normal(10.0, 5.0)),
            ess=float(rng.uniform(1.0, 1e4)), mcmc_acceptance=float(rng.uniform()),
            nees=float(rng.chisquare(6)) if truth else math.nan,
            truth_hpd_level=float(rng.uniform()) if truth else math.nan,
            runtime_s=float(rng.uniform(0.0, 30.0)), n_obs_accepted=int(rng.integers(0, 100)),
            n_obs_rejected=int(rng.integers(0, 5)),
        )
    if kind in ("TrackList", "TrackSummary"):
        import uuid

        tracks = []
        for i in range(int(rng.integers(0, 4)) if kind == "TrackList" else 1):
            est = i != 1
            nan3 = np.full(3, np.nan)
            tracks.append(TrackSummary(
                track_id=str(uuid.UUID(bytes=rng.bytes(16), version=4)), status=("confirmed", "tentative")[i % 2],
                epoch_s=stamp if est else math.nan, last_update_s=stamp, n_associated=int(rng.integers(1, 40)),
                update_index=int(rng.integers(1, 40)) if est else 0, score=float(rng.normal(20.0, 10.0)),
                stage="pgm1" if est else "prior",
                mean_position_km=rng.uniform(-4e5, 4e5, 3) if est else nan3,
                mean_velocity_km_s=rng.uniform(-2.0, 2.0, 3) if est else nan3, enu_frame_id="college_station_enu",
                sigma_position_enu_km=rng.uniform(1.0, 1e3, 3) if est else nan3,
                sigma_velocity_enu_m_s=rng.uniform(0.1, 10.0, 3) if est else nan3))
        if kind == "TrackSummary":
            return tracks[0]
        return TrackList(stamp=stamp, frame_id="eci", tracks=tuple(tracks))
    raise ValueError(f"unknown message kind {kind!r}")


def random_messages(rng: np.random.Generator) -> dict[str, object]:
    """One random valid message of every carried logical message, keyed by IDL stem."""
    return {kind: random_message(kind, rng) for kind in
            ("AnglesObservation", "PosteriorSummary", "GaussianMixture", "CharacteristicBounds", "FilterInfo",
             "TrackList")}
