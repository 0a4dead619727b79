"""PGM-I update (paper Algorithm 1, Eqs. 10-11): a Kalman-type update of every mixture component.

Variants (``variant=``):

* ``"enkf"`` (default; the authors' choice, docs/REFERENCES.md "KF-PGM baseline"): the cross and
  innovation covariances come from the component's own particles,
  ``Pzz = cov(h(X)) + R``, ``Pxz = cov(X, h(X))``, ``K = Pxz Pzz^-1``,
  ``mu+ = mu + K (z - mean h(X))``, ``P+ = P - K Pzz K^T``, ``l_i = N(z; mean h(X), Pzz)``.
  Using mean h(X) (rather than the authors' h(mu)) keeps the innovation consistent with the
  sample covariances; the difference is second order for a compact component.
* ``"ekf"``: linearisation at the component mean, ``H = dh/dx(mu)``, Joseph-form covariance.
* ``"ukf"``: unscented transform of (mu, P) with 2n+1 sigma points (alpha = 1, beta = 2, kappa = 0;
  :mod:`hpgm_ros.filters.sigma_points`).

Each variant is a class (:class:`EnKF`, :class:`EKF`, :class:`UKF`) whose ``moments`` gives the
predicted angles, innovation and cross covariances; :func:`kalman_update_gaussian` does the rest.

Innovations wrap the azimuth to (-pi, pi]; predicted azimuths of a component's particles or
sigma points are unwrapped about the azimuth of its mean before averaging.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hpgm_ros.filters.component_rows import ComponentRows, checked_z
from hpgm_ros.filters.faults import CustodyLost
from hpgm_ros.filters.mixture import GaussianMixture, regularize_covariance
from hpgm_ros.filters.sigma_points import UnscentedParams, sigma_points
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import wrap_angle
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["PGM1_VARIANTS", "PGM1_POSTERIORS", "PGM1Config", "EnKF", "EKF", "UKF", "VARIANTS", "kalman_variant",
           "pgm1_update", "kalman_update_gaussian", "transform_particles", "linearization_error",
           "DEFAULT_MAX_LINEARIZATION_ERROR"]

PGM1_VARIANTS = ("enkf", "ekf", "ukf")
#: :attr:`PGM1Config.max_linearization_error` of the default method (measurement sigmas): a
#: component whose angles depart from their best linear fit by more than one measurement sigma
#: over its particles is not updated by a Kalman gain (docs/RESULTS.md, "Honest mid-pass").
DEFAULT_MAX_LINEARIZATION_ERROR = 1.0
PGM1_POSTERIORS = ("transform", "resample")
_LOG_2PI = math.log(2.0 * math.pi)


def _unwrap_about(z: np.ndarray, ref_az: float) -> np.ndarray:
    out = np.array(z, dtype=float, copy=True)
    out[..., 0] = ref_az + wrap_angle(out[..., 0] - ref_az)
    return out


def _log_gauss2(nu: np.ndarray, S: np.ndarray) -> float:
    L = np.linalg.cholesky(S)
    y = np.linalg.solve(L, nu)
    return float(-0.5 * y @ y - np.sum(np.log(np.diag(L))) - _LOG_2PI)


@dataclass(frozen=True)
class PGM1Config:
    """Settings of the PGM-I stage (paper Algorithm 1).

    Attributes
    ----------
    variant : Kalman-type update of each component: ``"enkf"`` (default), ``"ekf"``, ``"ukf"``
        (the classes :class:`EnKF`, :class:`EKF`, :class:`UKF`).
    max_linearization_error : measurement sigmas (dimensionless).  A Kalman-type update is valid
        across a component only if the angles are nearly linear in the state over the
        component's particles; :func:`linearization_error` measures the departure (the std of
        the residual of the least-squares linear fit of the whitened predicted angles on the
        particles).  When the components whose error exceeds this carry more than
        ``nonlinear_weight`` of the posterior weight, the update is done by PGM-II instead (the
        component posteriors sampled by MCMC, exact for each Gaussian component prior), and
        :attr:`~hpgm_ros.filters.stages.StepInfo.stage` says ``pgm2``.  None = the method's
        default (:data:`DEFAULT_MAX_LINEARIZATION_ERROR` for ``hpgm-refine``; off, i.e. the
        paper's H-PGM, for every other method); ``math.inf`` = off.
    nonlinear_weight : share of the posterior weight (0-1) the nonlinear components may carry
        before the PGM-II fallback applies.
    posterior : posterior particles of H-PGM's PGM-I updates: ``"transform"`` (default; map each
        component's own propagated particles onto its Kalman posterior, :func:`transform_particles`)
        or ``"resample"`` (draw them afresh from the posterior mixture).  The baselines (pgm1,
        kfpgm, pgm2-enkf) always resample (docs/ACCEPTANCE.md).
    kernel_bandwidth : multiplier (dimensionless, >= 0) of Silverman's bandwidth of the kernel
        shrinkage of a PGM-I mixture that stands without an accepted refit (``hpgm-refine``
        only: the history fit refused, thinned or not possible; not after a PGM-II fallback):
        the reported mixture is :func:`~hpgm_ros.filters.mixture.kernel_shrink` of the Kalman
        posterior with ``h^2`` = :func:`~hpgm_ros.filters.mixture.silverman_h2` of its effective
        component count in 6 dimensions times this squared (0.6-0.7 at 1.0), which keeps its mean
        and covariance exactly and fills the gaps between components that many small updates
        drift apart along the unresolved range (docs/RESULTS.md, "Kernel shrinkage of a standing
        PGM-I mixture at 60 s").  The particles are not changed.  ``StepInfo.kernel_h2`` reports
        the ``h^2`` applied.  0 = off (the posterior mixture as the Kalman update left it).
    """

    variant: str = "enkf"
    posterior: str = "transform"
    max_linearization_error: float | None = None
    nonlinear_weight: float = 0.01
    kernel_bandwidth: float = 1.0

    def __post_init__(self) -> None:
        tol = self.max_linearization_error
        if tol is not None and (isinstance(tol, bool) or not float(tol) > 0.0):
            raise ValueError(f"pgm1.max_linearization_error must be > 0 (math.inf = off) or None, got {tol!r}")
        if not 0.0 <= self.nonlinear_weight < 1.0:
            raise ValueError(f"pgm1.nonlinear_weight must lie in [0, 1), got {self.nonlinear_weight!r}")
        kb = self.kernel_bandwidth
        if isinstance(kb, bool) or not (isinstance(kb, (int, float)) and 0.0 <= float(kb) < math.inf):
            raise ValueError(f"pgm1.kernel_bandwidth must be a finite number >= 0 (0 = off), got {kb!r}")
        if self.variant not in PGM1_VARIANTS:
            raise ValueError(f"pgm1.variant must be one of {PGM1_VARIANTS}, got {self.variant!r}")
        if self.posterior not in PGM1_POSTERIORS:
            raise ValueError(f"pgm1.posterior must be one of {PGM1_POSTERIORS}, got {self.posterior!r}")


@dataclass(frozen=True)
class EKF:
    """Linearisation at the component mean, ``H = dh/dx(mu)``; Joseph-form covariance."""

    name = "ekf"

    def moments(self, mean, cov, meas, sensor, R, particles=None, particle_weights=None, particle_z=None):
        """(z_hat (2,), Pzz (2, 2) with R, Pxz (6, 2), H (2, 6) or None) of the predicted angles."""
        H = sensor.jacobian(mean, meas.t_s)
        return sensor.predict(mean, meas.t_s), H @ cov @ H.T + R, cov @ H.T, H


def _sample_moments(pts, wm, wc, ref_az, xm, meas, sensor, R, Z=None):
    Z = _unwrap_about(sensor.predict(pts, meas.t_s) if Z is None else Z, ref_az)
    z_hat = wm @ Z
    dz = Z - z_hat
    dx = pts - xm
    return z_hat, (wc[:, None] * dz).T @ dz + R, (wc[:, None] * dx).T @ dz


@dataclass(frozen=True)
class UKF:
    """Unscented transform of (mu, P) with 2n+1 sigma points (:mod:`hpgm_ros.filters.sigma_points`)."""

    params: UnscentedParams = UnscentedParams()
    name = "ukf"

    def moments(self, mean, cov, meas, sensor, R, particles=None, particle_weights=None, particle_z=None):
        sp = sigma_points(mean, cov, self.params)
        ref = float(sensor.predict(mean, meas.t_s)[0])
        return (*_sample_moments(sp.points, sp.wm, sp.wc, ref, mean, meas, sensor, R), None)


@dataclass(frozen=True)
class EnKF:
    """Sample cross and innovation covariances from the component's own particles (needs >= 2)."""

    name = "enkf"

    def moments(self, mean, cov, meas, sensor, R, particles=None, particle_weights=None, particle_z=None):
        """As :meth:`EKF.moments` from the particles; ``particle_z`` (n, 2): their predicted angles
        ``sensor.predict(particles, meas.t_s)`` when the caller has them (None: computed here)."""
        if particles is None or particles.shape[0] < 2:
            raise ValueError("the EnKF variant needs the component's particles (>= 2)")
        pts = np.asarray(particles, dtype=float)
        wm = np.full(pts.shape[0], 1.0 / pts.shape[0]) if particle_weights is None else (
            np.asarray(particle_weights, float) / np.sum(particle_weights))
        ref = float(sensor.predict(mean, meas.t_s)[0])
        return (*_sample_moments(pts, wm, wm, ref, wm @ pts, meas, sensor, R, particle_z), None)


#: the Kalman-type component updates by name
VARIANTS: dict[str, "EnKF | EKF | UKF"] = {"enkf": EnKF(), "ekf": EKF(), "ukf": UKF()}


def kalman_variant(variant) -> "EnKF | EKF | UKF":
    """The component update named ``variant`` (an instance is returned unchanged)."""
    if isinstance(variant, (EnKF, EKF, UKF)):
        return variant
    try:
        return VARIANTS[variant]
    except (KeyError, TypeError):
        raise ValueError(f"unknown PGM-I variant {variant!r}; choose one of {PGM1_VARIANTS}") from None


def kalman_update_gaussian(mean: np.ndarray, cov: np.ndarray, meas: AnglesMeasurement, sensor: AnglesModel,
                           variant="ukf", particles: np.ndarray | None = None,
                           particle_weights: np.ndarray | None = None,
                           ukf_params: tuple[float, float, float] | None = None,
                           particle_z: np.ndarray | None = None):
    """Kalman-type update of one Gaussian (ECI km, km/s) with an az/el measurement.

    Parameters
    ----------
    mean, cov : (6,), (6, 6) prior component.
    variant : ``"enkf"`` (needs ``particles``), ``"ekf"`` or ``"ukf"``, or an :class:`EnKF`,
        :class:`EKF`, :class:`UKF` instance.
    particles : (n, 6) the component's particles (EnKF variant).
    particle_weights : optional (n,) weights of those particles.
    ukf_params : (alpha, beta, kappa) of the unscented transform (``variant="ukf"``; default
        (1, 2, 0)).
    particle_z : optional (n, 2) predicted angles of ``particles`` (``h`` from ``meas.site`` at
        ``meas.t_s``, rad; EnKF variant), when the caller has computed them already.

    Returns
    -------
    (mean+ (6,), cov+ (6, 6), log_likelihood float, innovation (2,) rad, Pzz (2, 2))

    ``h`` is ``sensor`` seen from ``meas.site`` when that is set (:meth:`AzElModel.for_site`).
    """
    sensor = sensor.for_site(meas.site)
    upd = kalman_variant(variant)
    if ukf_params is not None and isinstance(upd, UKF):
        upd = UKF(UnscentedParams(*ukf_params))
    R = np.diag(meas.sigma_rad**2)
    z_hat, Pzz, Pxz, H = upd.moments(mean, cov, meas, sensor, R, particles, particle_weights, particle_z)
    Pzz = 0.5 * (Pzz + Pzz.T)
    nu = sensor.residual(meas.z, z_hat)
    K = np.linalg.solve(Pzz, Pxz.T).T
    mean_post = mean + K @ nu
    if H is not None:
        I_KH = np.eye(mean.size) - K @ H
        cov_post = I_KH @ cov @ I_KH.T + K @ R @ K.T
    else:
        cov_post = cov - K @ Pzz @ K.T
    cov_post = 0.5 * (cov_post + cov_post.T)
    return mean_post, cov_post, _log_gauss2(nu, Pzz), nu, Pzz


def pgm1_update(prior: GaussianMixture, meas: AnglesMeasurement, sensor: AnglesModel, *, variant="enkf",
                particles: np.ndarray | None = None, labels: np.ndarray | None = None,
                particle_weights: np.ndarray | None = None,
                particle_z: np.ndarray | None = None,
                rows: ComponentRows | None = None) -> tuple[GaussianMixture, np.ndarray]:
    """Update every component of ``prior`` (Eq. 11) and the weights (Eq. 10a).

    Parameters
    ----------
    prior : prior mixture (ECI km, km/s).
    variant : ``"enkf"`` | ``"ekf"`` | ``"ukf"`` or an :class:`EnKF` / :class:`EKF` / :class:`UKF`.
    particles, labels : (N, 6) propagated particles and their component index (EnKF variant).
    particle_z : optional (N, 2) predicted angles of ``particles`` (``h`` from ``meas.site`` at
        ``meas.t_s``, rad), when the caller has them (the innovation gate computes them): the same
        values the EnKF would compute per component (``h`` is row by row), so the same result.
    rows : optional :class:`~hpgm_ros.filters.component_rows.ComponentRows` of ``labels`` (with
        ``particle_z`` when that is given): each component's rows gathered by the caller once.

    Returns
    -------
    (posterior mixture, log likelihoods l_i (K,)).
    """
    upd = kalman_variant(variant)
    K = prior.n_components
    means = np.empty((K, prior.dim))
    covs = np.empty((K, prior.dim, prior.dim))
    log_l = np.empty(K)
    checked_z(particle_z, particles)
    for i in range(K):
        pts = pw = zs = None
        if isinstance(upd, EnKF):
            if particles is None or labels is None:
                raise ValueError("the EnKF variant needs particles and labels")
            if rows is not None and (particle_z is None or rows.z is not None):
                pts = rows.particles[i]
                pw = None if particle_weights is None else particle_weights[rows.index[i]]
                zs = None if particle_z is None or rows.z is None else rows.z[i]
            else:
                sel = labels == i
                pts = particles[sel]
                pw = None if particle_weights is None else particle_weights[sel]
                zs = None if particle_z is None else particle_z[sel]
        means[i], covs[i], log_l[i], _, _ = kalman_update_gaussian(prior.means[i], prior.covs[i], meas, sensor,
                                                                     upd, pts, pw, particle_z=zs)
    with np.errstate(divide="ignore"):
        log_w = np.log(prior.weights) + log_l  # a zero prior weight stays zero
    if not np.any(np.isfinite(log_w)):
        raise CustodyLost("PGM-I: every component has zero likelihood")
    w = np.exp(log_w - np.max(log_w))
    covs = regularize_covariance(covs)
    post = GaussianMixture.from_components(w / w.sum(), means, covs, regularize=True)
    return post, log_l


def transform_particles(prior: GaussianMixture, post: GaussianMixture, particles: np.ndarray,
                        labels: np.ndarray, n: int, rng: np.random.Generator,
                        rows: ComponentRows | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Posterior particles of a PGM-I update by mapping each component's own particles.

    Component i's particles ``x`` (ECI km, km/s; ``labels == i``) are moved by the affine map
    ``y = mu+ + L+ L^-1 (x - mu)`` (``L``, ``L+`` Cholesky factors of the prior and posterior
    covariances ``P``, ``P+``), which takes (mu, P) to (mu+, P+) and keeps every other feature
    of the cloud (its curvature along the range, its tails): a square-root ensemble update.
    Component counts follow the posterior weights (one multinomial draw of ``n``); a
    component keeps a random subset (without replacement) of its mapped particles and is topped
    up with draws from its posterior Gaussian only when it needs more than it has.

    Redrawing all ``n`` particles from the posterior Gaussians instead (``pgm1.posterior =
    "resample"``) throws the non-Gaussian shape away at every update; while the estimate is
    still ~1e5 km long along the line of sight that error compounds over many closely spaced
    updates into a collapsed, wrong estimate (``scripts/dense_consistency.py``).

    ``rows``: optional :class:`~hpgm_ros.filters.component_rows.ComponentRows` of ``labels``
    (each component's particles gathered by the caller; the same rows, so the same result).

    Returns
    -------
    (n, 6) particles, (n,) int component labels.
    """
    counts = rng.multinomial(n, post.weights)
    out_x, out_l = [], []
    for i, c in enumerate(counts):
        if c == 0:
            continue
        X = particles[labels == i] if rows is None else rows.particles[i]
        Y = np.linalg.solve(prior.chol[i], (X - prior.means[i]).T).T @ post.chol[i].T + post.means[i]
        if c <= Y.shape[0]:
            Y = Y[rng.choice(Y.shape[0], size=c, replace=False)]
        else:
            extra = post.means[i] + rng.standard_normal((c - Y.shape[0], post.dim)) @ post.chol[i].T
            Y = np.concatenate([Y, extra])
        out_x.append(Y)
        out_l.append(np.full(c, i, dtype=np.intp))
    return np.concatenate(out_x), np.concatenate(out_l)


def linearization_error(mixture: GaussianMixture, particles: np.ndarray, labels: np.ndarray,
                        meas: AnglesMeasurement, sensor: AnglesModel, min_particles: int = 8,
                        particle_z: np.ndarray | None = None,
                        rows: ComponentRows | None = None) -> np.ndarray:
    """How far the angles are from linear in the state across each component, in measurement sigmas.

    For component i with particles ``X`` (``labels == i``, ECI km, km/s), the whitened predicted
    angles ``Z = h(X) / sigma`` (azimuth or RA unwrapped about the component mean's) are fitted by
    least squares with ``a + B (X - mean X)``; the result is the square root of the largest
    eigenvalue of the covariance of the fit's residual (2 x 2).  0 for an exactly linear ``h``;
    above ~1 a Kalman gain (EnKF, EKF or UKF alike) misplaces the component's posterior by more
    than the measurement noise (the mapped particles then miss the observation by many sigma).
    NaN for a component with fewer than ``min_particles`` particles.  Returns (K,).
    ``particle_z``: ``h(particles)`` (N, 2) when the caller has it (None: computed here);
    ``rows``: optional :class:`~hpgm_ros.filters.component_rows.ComponentRows` of ``labels`` with
    those angles (each component's rows gathered by the caller; the same rows, the same result).
    """
    sensor = sensor.for_site(meas.site)
    out = np.full(mixture.n_components, np.nan)
    shared = rows is not None and rows.z is not None
    Zall = None if shared else (sensor.predict(particles, meas.t_s) if particle_z is None
                                else checked_z(particle_z, particles))
    for i in range(mixture.n_components):   # a handful of components; vectorised over their particles
        if shared:
            assert rows is not None and rows.z is not None
            X, Zi = rows.particles[i], rows.z[i]
        else:
            assert Zall is not None
            sel = labels == i
            X, Zi = particles[sel], Zall[sel]
        if X.shape[0] < max(min_particles, 8):
            continue
        ref = float(sensor.predict(mixture.means[i], meas.t_s)[0])
        Z = _unwrap_about(Zi, ref) / meas.sigma_rad
        dX = X - X.mean(axis=0)
        dZ = Z - Z.mean(axis=0)
        s = np.sqrt(np.clip(np.einsum("na,na->a", dX, dX), 1e-300, None))   # column scaling: km vs km/s
        B, *_ = np.linalg.lstsq(dX / s, dZ, rcond=None)
        e = dZ - (dX / s) @ B
        out[i] = math.sqrt(max(float(np.linalg.eigvalsh(e.T @ e / X.shape[0])[-1]), 0.0))
    return out
