"""Linearised Cramer-Rao lower bound of angles-only tracking along the truth.

For deterministic dynamics ``x_j = f(x_k; t_j, t_k)`` and observations ``z_j = h_j(x_j) + v_j``,
``v_j ~ N(0, R)``, the Fisher information about the state at epoch ``t_k`` contributed by all
observations up to and including ``t_k`` is (linearised along the truth)::

    J_k = Phi(t_1, t_k)^T J_0 Phi(t_1, t_k)
          + sum_{j <= k} Phi(t_j, t_k)^T H_j^T R^-1 H_j Phi(t_j, t_k)

with ``H_j`` the az/el Jacobian (:meth:`AzElModel.jacobian`, ECI, rad/km) at the true state,
``Phi(t_j, t_k)`` the ECI state-transition matrix from ``t_k`` to ``t_j`` and ``J_0`` the
information of the uniform prior box at the first epoch, ``diag(12 / width^2)`` (the inverse of
the box covariance; it makes ``J_k`` invertible from the first observation on).  The bound is
``P_k >= J_k^-1``.

Implementation: ``Phi(t_j, t_k) = Phi(t_j, t_1) Phi(t_k, t_1)^-1``, so with the information
accumulated at the first epoch, ``M_k = J_0 + sum_{j <= k} Phi_j1^T H_j^T R^-1 H_j Phi_j1``,
the bound at ``t_k`` is ``J_k^-1 = Phi_k1 M_k^-1 Phi_k1^T``: one inversion (of a matrix that
only gains information), no inverse STM.  ``Phi_j1`` are composed from the one-interval STMs of
:func:`hpgm_ros.astro.propagation.propagate_eci` (``stm=True``) started on the truth at each
epoch.  ``M_k`` spans 1e-11 km^-2 (prior) to 1e-1 km^-2 (one line of sight), so it is
inverted through its correlation-scaled Cholesky factor.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.metrics import enu_fixed_jacobian_6, enu_rotation_6, los_rotation_6, rotate_covariance
from hpgm_ros.filters.priors import UniformBox
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["CRLBResult", "stms_along_truth", "measurement_information", "fisher_information", "crlb_covariances",
           "crlb_along_truth"]


def _validate(truth_eci, t_s) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(truth_eci, dtype=float)
    t = np.asarray(t_s, dtype=float).reshape(-1)
    if x.ndim != 2 or x.shape[1] != 6 or x.shape[0] != t.size or t.size == 0:
        raise ValueError(f"truth_eci must be (M, 6) matching t_s (M,), got {x.shape} and {t.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(t))):
        raise ValueError("truth_eci and t_s must be finite")
    if np.any(np.diff(t) < 0.0):
        raise ValueError("t_s must be non-decreasing")
    return x, t


def stms_along_truth(truth_eci: np.ndarray, t_s: np.ndarray, model, *, rtol: float = 1e-10,
                     atol: float = 1e-12) -> np.ndarray:
    """``Phi(t_j, t_1)`` for every epoch, ECI, (M, 6, 6) (the first is the identity).

    Each interval [t_{j-1}, t_j] is propagated from the truth at t_{j-1} with ``stm=True`` and
    the one-interval STMs are composed: ``Phi_j1 = Phi(t_j, t_{j-1}) Phi_{j-1,1}``.
    """
    x, t = _validate(truth_eci, t_s)
    phi = np.empty((t.size, 6, 6))
    phi[0] = np.eye(6)
    for j in range(1, t.size):   # loop over epochs (~16), one truth state each
        step = propagate_eci(x[j - 1][None], float(t[j - 1]), float(t[j]), model, rtol=rtol, atol=atol, stm=True)
        if not step.ok[0]:
            raise RuntimeError(f"truth propagation stopped between {t[j - 1]} s and {t[j]} s")
        assert step.stm_eci is not None  # stm=True
        phi[j] = step.stm_eci[0] @ phi[j - 1]
    return phi


def _site_list(sites, n: int):
    if sites is None:
        return None
    sites = list(sites)
    if len(sites) != n:
        raise ValueError(f"sites must give one Site (or None) per epoch: {len(sites)} for {n} epochs")
    return sites


def measurement_information(truth_eci: np.ndarray, t_s: np.ndarray, sensor: AnglesModel,
                            sites=None) -> np.ndarray:
    """``H_j^T R^-1 H_j`` at each epoch, (M, 6, 6), km^-2 in the position block.

    ``sites``: optional sequence of one :class:`~hpgm_ros.astro.frames.Site` (or None = the
    sensor's own) per epoch, for observations from a network; ``H_j`` is then the Jacobian of
    ``sensor.for_site(sites[j])``.
    """
    x, t = _validate(truth_eci, t_s)
    sites = _site_list(sites, t.size)
    if sites is None:
        H = sensor.jacobian(x, t)                               # (M, 2, 6) rad/km
    else:
        H = np.empty((t.size, 2, 6))
        for site in dict.fromkeys(sites):                       # one vectorised call per site
            sel = np.array([s == site for s in sites])
            H[sel] = sensor.for_site(site).jacobian(x[sel], t[sel]).reshape(-1, 2, 6)
    Rinv = np.linalg.inv(sensor.R)
    return np.einsum("mai,ab,mbj->mij", H, Rinv, H)


def fisher_information(truth_eci: np.ndarray, t_s: np.ndarray, sensor: AnglesModel, prior_box: UniformBox | None,
                       phi: np.ndarray | None = None, sites=None, dynamics=None, **tol) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative information referred to the first epoch, and the STMs.

    Returns
    -------
    M : (M, 6, 6)
        ``M_k = J_0 + sum_{j <= k} Phi_j1^T H_j^T R^-1 H_j Phi_j1`` (information about x(t_1)).
    phi : (M, 6, 6)
        ``Phi(t_k, t_1)``.
    """
    x, t = _validate(truth_eci, t_s)
    if phi is None:
        phi = stms_along_truth(x, t, sensor.model if dynamics is None else dynamics, **tol)
    I = measurement_information(x, t, sensor, sites)
    contrib = np.einsum("mki,mkl,mlj->mij", phi, I, phi)
    M = np.cumsum(contrib, axis=0)
    if prior_box is not None:
        width = prior_box.hi - prior_box.lo
        M = M + np.diag(12.0 / width**2)[None]
    return 0.5 * (M + np.swapaxes(M, 1, 2)), phi


def _inv_spd(M: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive-definite 6x6 through its correlation scaling."""
    d = np.sqrt(np.diag(M))
    if np.any(d <= 0.0) or not np.all(np.isfinite(d)):
        raise ValueError("information matrix has a non-positive diagonal (no prior and too few observations?)")
    C = M / np.outer(d, d)
    try:
        c = cho_factor(C, lower=True)
    except np.linalg.LinAlgError:
        raise ValueError("information matrix is singular: add the prior box") from None
    Ci = cho_solve(c, np.eye(M.shape[0]))
    P = Ci / np.outer(d, d)
    return 0.5 * (P + P.T)


def crlb_covariances(truth_eci: np.ndarray, t_s: np.ndarray, sensor: AnglesModel,
                     prior_box: UniformBox | None, phi: np.ndarray | None = None, sites=None, dynamics=None,
                     **tol) -> np.ndarray:
    """Bound ``J_k^-1`` at each epoch t_k, ECI km, km/s, (M, 6, 6).

    ``phi`` (M, 6, 6) = ``Phi(t_k, t_1)`` may be given (e.g. a linear model); else it is
    computed along the truth with :func:`stms_along_truth`.  ``sites``: one Site (or None) per
    epoch (:func:`measurement_information`).
    """
    M, phi = fisher_information(truth_eci, t_s, sensor, prior_box, phi=phi, sites=sites, dynamics=dynamics, **tol)
    P1 = np.stack([_inv_spd(Mk) for Mk in M])                    # covariance of x(t_1) given z_1..z_k
    P = phi @ P1 @ np.swapaxes(phi, 1, 2)
    return 0.5 * (P + np.swapaxes(P, 1, 2))


class CRLBResult(dict):
    """Per-epoch bound: ``t_s`` (M,), ``cov_inertial`` (M, 6, 6), ``std_inertial`` (M, 6),
    ``cov_enu`` (M, 6, 6), ``std_enu`` (M, 6) (site ENU axes, inertial velocity, as
    :func:`hpgm_ros.filters.metrics.std_enu`), ``cov_enu_fixed`` / ``std_enu_fixed`` (the same
    axes, Earth-fixed velocity ``v - w_E x r``: the frame of the paper's Table 2), ``std_los`` (M, 6) (along /
    across the line of sight to the truth, :func:`~hpgm_ros.filters.metrics.los_rotation_6`).  A dict of arrays."""


def crlb_along_truth(truth_eci: np.ndarray, t_s: np.ndarray, sensor: AnglesModel,
                     prior_box: UniformBox | None, sites=None, dynamics=None, **tol) -> CRLBResult:
    """The CRLB of every prefix of the observations, ECI and site ENU.

    Parameters
    ----------
    truth_eci : (M, 6) true states at the observation epochs, km and km/s (ECI).
    t_s : (M,) observation epochs, s, non-decreasing.
    sensor : AzElModel (site, frame model, sigma).
    prior_box : the uniform prior at the first epoch (``diag(12 / width^2)`` information), or
        None (then the bound exists only once the observations make the information regular).
    sites : optional sequence of one Site (or None = ``sensor.site``) per epoch: observations
        from several sites (each epoch's Jacobian from its own site); the ENU axes of
        ``cov_enu`` stay those of ``sensor.site``.
    dynamics : the model of the STMs (:mod:`hpgm_ros.astro.propagation`: ``CR3BPModel``,
        ``EphemerisModel``); None = the CR3BP in ``sensor.model`` (the paper's bound).  The
        measurement Jacobians are ``sensor``'s (az/el or RA/Dec).
    tol : ``rtol``, ``atol`` of the STM propagation.
    """
    x, t = _validate(truth_eci, t_s)
    P = crlb_covariances(x, t, sensor, prior_box, sites=sites, dynamics=dynamics, **tol)
    T = np.stack([enu_rotation_6(sensor.site, tk, sensor.model) for tk in t])
    P_enu = rotate_covariance(P, T)
    P_fix = rotate_covariance(P, np.stack([enu_fixed_jacobian_6(sensor.site, tk, sensor.model) for tk in t]))
    P_los = rotate_covariance(P, np.stack([los_rotation_6(sensor.site, tk, sensor.model, xk)
                                           for tk, xk in zip(t, x, strict=True)]))
    return CRLBResult(t_s=t, cov_inertial=P, std_inertial=np.sqrt(np.diagonal(P, axis1=1, axis2=2)),
                      std_los=np.sqrt(np.diagonal(P_los, axis1=1, axis2=2)),
                      cov_enu=P_enu, std_enu=np.sqrt(np.diagonal(P_enu, axis1=1, axis2=2)),
                      cov_enu_fixed=P_fix, std_enu_fixed=np.sqrt(np.diagonal(P_fix, axis1=1, axis2=2)))
