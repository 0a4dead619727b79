"""Innovation gating of an angles measurement against the predicted measurement mixture.

After the estimate has been propagated to the measurement epoch, every prior component i
predicts the measurement as a Gaussian ``N(z_hat_i, S_i)`` with ``S_i = Pzz_i + R``:

* from the component's own particles (the EnKF moments of :mod:`hpgm_ros.filters.pgm1`):
  ``z_hat_i = mean h(X_i)``, ``Pzz_i = cov h(X_i)`` with the predicted azimuths unwrapped
  about the azimuth of the component mean;
* without particles (or fewer than 3 of them), linearised at the mean:
  ``z_hat_i = h(mu_i)``, ``Pzz_i = H P_i H^T``.

The squared Mahalanobis distance of the wrapped innovation ``nu_i = wrap(z - z_hat_i)`` is
``d2_i = nu_i^T S_i^-1 nu_i``; for an observation of this target it is chi-square with 2
degrees of freedom (as far as each component is Gaussian).  The observation passes the gate
when ``min_i d2_i <= gate_threshold(p)`` (the chi-square(2) quantile ``-2 ln(1 - p)``): one
component that explains it suffices (a mixture gate).  An observation of another object, a
cross-tag or an outlier lies far outside every component's ellipse and is rejected.

Gating applies only when there is a predicted mixture: never to the first update from the
uniform prior box of PGM-II (the box accepts any line of sight).  Pure numpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.filters.component_rows import ComponentRows, checked_z
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.sensors.measurements import wrap_angle
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["GateResult", "gate_threshold", "predicted_measurements", "innovation_d2", "innovation_test"]


def gate_threshold(probability: float) -> float:
    """Chi-square(2) quantile ``-2 ln(1 - p)``: the d2 a true observation exceeds with probability 1 - p.

    ``probability`` in (0, 1); e.g. 0.9999 -> 18.42, 0.999 -> 13.82.
    """
    p = float(probability)
    if not 0.0 < p < 1.0:
        raise ValueError(f"gate probability must lie in (0, 1), got {p}")
    return -2.0 * math.log1p(-p)


@dataclass(frozen=True)
class GateResult:
    """Outcome of :func:`innovation_test`.

    Attributes
    ----------
    d2 : (K,) squared Mahalanobis distances of the wrapped innovation per component (inf where
        the prediction is not finite).
    z_hat : (K, 2) predicted [az, el], rad.
    S : (K, 2, 2) innovation covariances Pzz + R, rad^2.
    nu : (K, 2) wrapped innovations z - z_hat, rad (None when not kept).
    """

    d2: np.ndarray
    z_hat: np.ndarray
    S: np.ndarray
    nu: np.ndarray | None = None

    @property
    def d2_min(self) -> float:
        """Smallest d2 over the components (the mixture gate's statistic)."""
        return float(np.min(self.d2)) if self.d2.size else math.inf

    @property
    def best(self) -> int:
        """Index of the component closest to the measurement."""
        return int(np.argmin(self.d2))

    def passes(self, threshold: float) -> bool:
        return self.d2_min <= threshold

    @property
    def sky_sigma_rad(self) -> float:
        """RMS standard deviation per axis of the innovation of the :attr:`best` component on the
        sky, rad: ``sqrt((S_00 cos^2(lat) + S_11) / 2)`` (``lat`` its predicted elevation or
        declination; the first angle is a longitude), the scale of an innovation of squared
        Mahalanobis distance d2: ``|nu| ~ sigma sqrt(d2)``; NaN where undefined."""
        if not self.d2.size:
            return math.nan
        i = self.best
        c = math.cos(float(self.z_hat[i, 1]))
        v = 0.5 * (float(self.S[i, 0, 0]) * c * c + float(self.S[i, 1, 1]))
        return math.sqrt(v) if math.isfinite(v) and v > 0.0 else math.nan

    def best_innovation(self) -> tuple[tuple[float, float], tuple[tuple[float, float], tuple[float, float]]] | None:
        """``(nu, S)`` of the :attr:`best` component as plain tuples (rad, rad^2), or None."""
        if self.nu is None or not self.d2.size:
            return None
        i = self.best
        nu, S = np.asarray(self.nu[i], dtype=float), np.asarray(self.S[i], dtype=float)
        return (float(nu[0]), float(nu[1])), ((float(S[0, 0]), float(S[0, 1])), (float(S[1, 0]), float(S[1, 1])))


def predicted_measurements(mixture: GaussianMixture, t_s: float, sigma_rad: np.ndarray, sensor: AnglesModel,
                           particles: np.ndarray | None = None,
                           labels: np.ndarray | None = None, *,
                           site: Site | None = None,
                           particle_z: np.ndarray | None = None,
                           rows: ComponentRows | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Predicted measurement Gaussians of every component at ``t_s``.

    Parameters
    ----------
    mixture : predicted (propagated) mixture, ECI km, km/s, K components.
    t_s : measurement epoch, s from the frame model's epoch.
    sigma_rad : (2,) measurement noise of az and el, rad (R = diag(sigma^2)).
    particles, labels : optional (N, 6) propagated particles and their component index.
    site : observing site (None: ``sensor.site``; :meth:`AzElModel.for_site`).
    particle_z : optional (N, 2) ``sensor.for_site(site).predict(particles, t_s)`` (rad), when the
        caller has it (the PGM-I stage shares it with the Kalman update); None: computed here.
    rows : optional :class:`~hpgm_ros.filters.component_rows.ComponentRows` of ``labels`` with
        ``particle_z``: each component's predicted angles gathered by the caller (the same rows).

    Returns
    -------
    z_hat (K, 2) rad, S (K, 2, 2) rad^2 (= Pzz + R).
    """
    sensor = sensor.for_site(site)
    K = mixture.n_components
    R = np.diag(np.asarray(sigma_rad, dtype=float) ** 2)
    z_mu = np.atleast_2d(sensor.predict(mixture.means, t_s))          # (K, 2) at the means
    z_hat = np.empty((K, 2))
    S = np.empty((K, 2, 2))
    Zp = None
    if rows is not None and rows.z is not None:
        Zp = rows.z
    elif particles is not None and labels is not None:
        # (N, 2), one call
        Zall = np.atleast_2d(sensor.predict(particles, t_s) if particle_z is None else checked_z(particle_z, particles))
        Zp = tuple(Zall[np.flatnonzero(labels == i)] for i in range(K))
    for i in range(K):
        if Zp is not None and Zp[i].shape[0] >= 3:
            Z = Zp[i].copy()
            Z[:, 0] = z_mu[i, 0] + wrap_angle(Z[:, 0] - z_mu[i, 0])   # unwrap about the mean's azimuth
            z_hat[i] = Z.mean(axis=0)
            dz = Z - z_hat[i]
            Pzz = dz.T @ dz / (Z.shape[0] - 1)
        else:
            H = sensor.jacobian(mixture.means[i], t_s)
            z_hat[i] = z_mu[i]
            Pzz = H @ mixture.covs[i] @ H.T
        S[i] = 0.5 * (Pzz + Pzz.T) + R
    return z_hat, S


def innovation_test(mixture: GaussianMixture, t_s: float, z: np.ndarray, sigma_rad: np.ndarray,
                    sensor: AnglesModel, particles: np.ndarray | None = None,
                    labels: np.ndarray | None = None, *, site: Site | None = None,
                    particle_z: np.ndarray | None = None, rows: ComponentRows | None = None) -> GateResult:
    """Squared Mahalanobis distance of the measurement ``z`` (az, el rad) to every component.

    See the module docstring; ``d2`` is inf where a component's prediction is not finite or its
    ``S`` is not positive definite (so such a component never lets an observation through).
    ``site``: the observing site (None: ``sensor.site``); ``particle_z``, ``rows``: as
    :func:`predicted_measurements`.
    """
    sensor = sensor.for_site(site)
    z_hat, S = predicted_measurements(mixture, t_s, sigma_rad, sensor, particles, labels, particle_z=particle_z,
                                      rows=rows)
    nu = np.atleast_2d(sensor.residual(np.asarray(z, dtype=float), z_hat))   # wrapped azimuth
    return GateResult(d2=innovation_d2(nu, S), z_hat=z_hat, S=S, nu=nu)


def innovation_d2(nu: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances ``nu^T S^-1 nu`` of 2-D innovations, closed-form 2x2 inverse.

    ``nu`` (..., 2) rad (azimuth already wrapped), ``S`` (..., 2, 2) rad^2, broadcasting; inf
    where ``S`` is not positive definite or the result is not finite.
    """
    nu = np.asarray(nu, dtype=float)
    S = np.asarray(S, dtype=float)
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * c - b * b
    with np.errstate(invalid="ignore", divide="ignore"):
        d2 = (c * nu[..., 0] ** 2 - 2.0 * b * nu[..., 0] * nu[..., 1] + a * nu[..., 1] ** 2) / det
    bad = ~(np.isfinite(d2) & (det > 0.0) & (a > 0.0)) | (d2 < 0.0)
    return np.where(bad, np.inf, d2)
