"""PGM-I update (paper Algorithm 1, Eqs. 10-11): a Kalman-type update of every mixture component.

Variants (``variant=``):

* ``"enkf"`` (default; the authors' choice, REFERENCE.md "KF-PGM baseline"): the cross and
  innovation covariances come from the component's own particles,
  ``Pzz = cov(h(X)) + R``, ``Pxz = cov(X, h(X))``, ``K = Pxz Pzz^-1``,
  ``mu+ = mu + K (z - mean h(X))``, ``P+ = P - K Pzz K^T``, ``l_i = N(z; mean h(X), Pzz)``.
  Using mean h(X) (rather than the authors' h(mu)) keeps the innovation consistent with the
  sample covariances; the difference is second order for a compact component.
* ``"ekf"``: linearisation at the component mean, ``H = dh/dx(mu)``, Joseph-form covariance.
* ``"ukf"``: unscented transform of (mu, P) with 2n+1 sigma points (alpha = 1, beta = 2, kappa = 0).

Innovations wrap the azimuth to (-pi, pi]; predicted azimuths of a component's particles or
sigma points are unwrapped about the azimuth of its mean before averaging.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.filters.faults import CustodyLost
from hpgm_ros.sensors.measurements import AzElModel, wrap_angle
from hpgm_ros.filters.mixture import GaussianMixture, regularize_covariance
from hpgm_ros.sensors.measurement import AnglesMeasurement

__all__ = ["PGM1_VARIANTS", "pgm1_update", "kalman_update_gaussian"]

PGM1_VARIANTS = ("enkf", "ekf", "ukf")
_LOG_2PI = math.log(2.0 * math.pi)


def _unwrap_about(z: np.ndarray, ref_az: float) -> np.ndarray:
    out = np.array(z, dtype=float, copy=True)
    out[..., 0] = ref_az + wrap_angle(out[..., 0] - ref_az)
    return out


def _log_gauss2(nu: np.ndarray, S: np.ndarray) -> float:
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, nu)
    return float(-0.5 * y @ y - np.sum(np.log(np.diag(L))) - _LOG_2PI)


def kalman_update_gaussian(mean: np.ndarray, cov: np.ndarray, meas: AnglesMeasurement, sensor: AzElModel,
                           variant: str = "ukf", particles: np.ndarray | None = None,
                           particle_weights: np.ndarray | None = None,
                           ukf_params: tuple[float, float, float] = (1.0, 2.0, 0.0)):
    """Kalman-type update of one Gaussian (ECI km, km/s) with an az/el measurement.

    Parameters
    ----------
    mean, cov : (6,), (6, 6) prior component.
    variant : ``"enkf"`` (needs ``particles``), ``"ekf"`` or ``"ukf"``.
    particles : (n, 6) the component's particles (EnKF variant).
    particle_weights : optional (n,) weights of those particles.
    ukf_params : (alpha, beta, kappa) of the unscented transform (UKF variant).

    Returns
    -------
    (mean+ (6,), cov+ (6, 6), log_likelihood float, innovation (2,) rad, Pzz (2, 2))

    ``h`` is ``sensor`` seen from ``meas.site`` when that is set (:meth:`AzElModel.for_site`).
    """
    sensor = sensor.for_site(meas.site)
    R = np.diag(meas.sigma_rad**2)
    z_mean_h = sensor.predict(mean, meas.t_s)
    ref = float(z_mean_h[0])
    if variant == "ekf":
        H = sensor.jacobian(mean, meas.t_s)
        z_hat = z_mean_h
        Pzz = H @ cov @ H.T + R
        Pxz = cov @ H.T
    elif variant in ("ukf", "enkf"):
        if variant == "ukf":
            n = mean.size
            alpha, beta, kappa = ukf_params
            lam = alpha**2 * (n + kappa) - n
            if n + lam <= 0:
                raise ValueError(f"UKF parameters give n + lambda = {n + lam} <= 0")
            L = np.linalg.cholesky((n + lam) * cov)
            pts = np.concatenate([mean[None], mean + L.T, mean - L.T])
            wm = np.full(2 * n + 1, 1.0 / (2 * (n + lam)))
            wc = wm.copy()
            wm[0] = lam / (n + lam)
            wc[0] = wm[0] + 1.0 - alpha**2 + beta
            xm = mean
        else:
            if particles is None or particles.shape[0] < 2:
                raise ValueError("the EnKF variant needs the component's particles (>= 2)")
            pts = np.asarray(particles, dtype=float)
            wm = np.full(pts.shape[0], 1.0 / pts.shape[0]) if particle_weights is None else (
                np.asarray(particle_weights, float) / np.sum(particle_weights))
            wc = wm
            xm = wm @ pts
        Z = _unwrap_about(sensor.predict(pts, meas.t_s), ref)
        z_hat = wm @ Z
        dz = Z - z_hat
        dx = pts - xm
        Pzz = (wc[:, None] * dz).T @ dz + R
        Pxz = (wc[:, None] * dx).T @ dz
    else:
        raise ValueError(f"unknown PGM-I variant {variant!r}; choose one of {PGM1_VARIANTS}")
    Pzz = 0.5 * (Pzz + Pzz.T)
    nu = sensor.residual(meas.z, z_hat)
    K = np.linalg.solve(Pzz, Pxz.T).T
    mean_post = mean + K @ nu
    if variant == "ekf":
        H = sensor.jacobian(mean, meas.t_s)
        I_KH = np.eye(mean.size) - K @ H
        cov_post = I_KH @ cov @ I_KH.T + K @ R @ K.T
    else:
        cov_post = cov - K @ Pzz @ K.T
    cov_post = 0.5 * (cov_post + cov_post.T)
    return mean_post, cov_post, _log_gauss2(nu, Pzz), nu, Pzz


def pgm1_update(prior: GaussianMixture, meas: AnglesMeasurement, sensor: AzElModel, *, variant: str = "enkf",
                particles: np.ndarray | None = None, labels: np.ndarray | None = None,
                particle_weights: np.ndarray | None = None) -> tuple[GaussianMixture, np.ndarray]:
    """Update every component of ``prior`` (Eq. 11) and the weights (Eq. 10a).

    Parameters
    ----------
    prior : prior mixture (ECI km, km/s).
    variant : ``"enkf"`` | ``"ekf"`` | ``"ukf"``.
    particles, labels : (N, 6) propagated particles and their component index (EnKF variant).

    Returns
    -------
    (posterior mixture, log likelihoods l_i (K,)).
    """
    if variant not in PGM1_VARIANTS:
        raise ValueError(f"unknown PGM-I variant {variant!r}; choose one of {PGM1_VARIANTS}")
    K = prior.n_components
    means = np.empty((K, prior.dim))
    covs = np.empty((K, prior.dim, prior.dim))
    log_l = np.empty(K)
    for i in range(K):
        pts = pw = None
        if variant == "enkf":
            if particles is None or labels is None:
                raise ValueError("the EnKF variant needs particles and labels")
            sel = labels == i
            pts = particles[sel]
            pw = None if particle_weights is None else particle_weights[sel]
        means[i], covs[i], log_l[i], _, _ = kalman_update_gaussian(prior.means[i], prior.covs[i], meas, sensor,
                                                                     variant, pts, pw)
    with np.errstate(divide="ignore"):
        log_w = np.log(prior.weights) + log_l  # a zero prior weight stays zero
    if not np.any(np.isfinite(log_w)):
        raise CustodyLost("PGM-I: every component has zero likelihood")
    w = np.exp(log_w - np.max(log_w))
    covs = regularize_covariance(covs)
    post = GaussianMixture.from_components(w / w.sum(), means, covs, regularize=True)
    return post, log_l
