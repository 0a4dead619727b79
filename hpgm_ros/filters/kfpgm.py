"""KF-PGM's initial orbit determination: a kinematic fit through the first observations.

The authors' KF-PGM baseline (docs/REFERENCES.md, "KF-PGM baseline") buffers the first
``fit_observations`` observations, draws for every particle a range uniform in ``range_km`` along
each noisy line of sight, fits x, y, z (ECI) with polynomials of ``poly_degree`` in time and takes
position and velocity (the derivative) at the last fitted epoch; PGM-I runs after that.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["KFPGMConfig", "kinematic_fit_iod"]


@dataclass(frozen=True)
class KFPGMConfig:
    """Settings of the KF-PGM IOD.

    Attributes
    ----------
    fit_observations : observations buffered and fitted (>= 2); the IOD runs at the last one.
    poly_degree : degree of the x, y, z polynomials in time (1 <= degree < fit_observations).
    range_km : (lower, upper) of the uniform site-target range along each line of sight, km.
    """

    fit_observations: int = 8
    poly_degree: int = 4
    range_km: tuple[float, float] = (2 * 42164.0, 550000.0)

    def __post_init__(self) -> None:
        if self.fit_observations < 2:
            raise ValueError(f"kf.fit_observations must be >= 2, got {self.fit_observations}")
        if not 1 <= self.poly_degree < self.fit_observations:
            raise ValueError(f"kf.poly_degree must satisfy 1 <= degree < kf.fit_observations "
                             f"({self.fit_observations}), got {self.poly_degree}")
        rng_km = tuple(float(v) for v in self.range_km)
        if len(rng_km) != 2 or not 0 < rng_km[0] < rng_km[1]:
            raise ValueError(f"kf.range_km must satisfy 0 < lower < upper, got {self.range_km}")
        object.__setattr__(self, "range_km", tuple(self.range_km))


def kinematic_fit_iod(observations, sensor: AnglesModel, n_particles: int, rng: np.random.Generator,
                      degree: int = 4, range_km: tuple[float, float] = (2 * 42164.0, 550000.0)) -> np.ndarray:
    """KF-PGM's kinematic-fit IOD (docs/REFERENCES.md, "KF-PGM baseline"), vectorised over particles.

    For every particle and every fitted observation: draw a noisy line of sight (az, el + N(0,
    sigma^2)) and a range uniform in ``range_km``; fit x, y, z (ECI) with polynomials of
    ``degree`` in time through the fitted epochs (least squares); evaluate position and
    velocity at the last epoch.

    Returns
    -------
    (n_particles, 6) ECI states at the last observation's epoch, km and km/s.
    """
    obs = list(observations)
    m = len(obs)
    t = np.array([o.t_s for o in obs])
    tc = t - t[-1]
    scale = max(float(np.max(np.abs(tc))), 1.0)
    u = tc / scale
    V = np.vander(u, degree + 1, increasing=True)  # (m, degree+1)
    pinv = np.linalg.pinv(V)  # (degree+1, m)
    pos = np.empty((n_particles, m, 3))
    for j, o in enumerate(obs):
        zz = o.z + rng.standard_normal((n_particles, 2)) * o.sigma_rad
        zz[:, 1] = np.clip(zz[:, 1], -np.pi / 2, np.pi / 2)
        rho = rng.uniform(range_km[0], range_km[1], n_particles)
        pos[:, j] = sensor.for_site(o.site).eci_from_range_azel(rho, zz, o.t_s)  # each from its own site
    coef = np.einsum("cm,nmk->nck", pinv, pos)  # (n, degree+1, 3)
    r_last = coef[:, 0]
    v_last = coef[:, 1] / scale
    return np.concatenate([r_last, v_last], axis=1)
