"""Scaled unscented transform (Julier 2002; Wan & van der Merwe 2000), vectorised over components.

For an n-dimensional Gaussian (mean ``m``, covariance ``P``) and parameters (alpha, beta, kappa),
``lambda = alpha^2 (n + kappa) - n`` and the ``2n + 1`` sigma points are

    X_0 = m,   X_i = m + L_i,   X_{n+i} = m - L_i   (i = 1..n),

``L_i`` the i-th column of the lower Cholesky factor of ``(n + lambda) P``, with the weights

    Wm_0 = lambda / (n + lambda),   Wc_0 = Wm_0 + 1 - alpha^2 + beta,
    Wm_i = Wc_i = 1 / (2 (n + lambda)).

The weighted sample mean and covariance of the points are ``m`` and ``P`` exactly, so a linear map
is transformed exactly and the mean of a quadratic form is exact; with beta = 2 the covariance of
a scalar quadratic of a Gaussian is exact too (test_sigma_points checks all three).  This module is
the one place the sigma points are written: the PGM-I UKF variant (:mod:`hpgm_ros.filters.pgm1`)
and the PGM-II + UKF baseline's CR3BP prediction (:mod:`hpgm_ros.filters.stages`) use it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["UnscentedParams", "SigmaPoints", "sigma_points", "weighted_moments", "unscented_transform"]


@dataclass(frozen=True)
class UnscentedParams:
    """Scaling parameters of the unscented transform.

    Attributes
    ----------
    alpha : spread of the points about the mean (> 0; 1 = unscaled).
    beta : prior knowledge of the distribution (2 is optimal for a Gaussian).
    kappa : secondary scaling (``n + kappa > 0`` is checked per dimension in :meth:`lam`).
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "kappa"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"ukf.{name} must be finite, got {v}")
        if not self.alpha > 0.0:
            raise ValueError(f"ukf.alpha must be positive, got {self.alpha}")

    def lam(self, n: int) -> float:
        """lambda = alpha^2 (n + kappa) - n for dimension ``n``; raises unless n + lambda > 0."""
        lam = self.alpha**2 * (n + self.kappa) - n
        if n + lam <= 0:
            raise ValueError(f"UKF parameters give n + lambda = {n + lam} <= 0")
        return lam

    def weights(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance weights ``Wm, Wc``, each (2n + 1,)."""
        lam = self.lam(n)
        wm = np.full(2 * n + 1, 1.0 / (2 * (n + lam)))
        wc = wm.copy()
        wm[0] = lam / (n + lam)
        wc[0] = wm[0] + 1.0 - self.alpha**2 + self.beta
        return wm, wc


@dataclass(frozen=True)
class SigmaPoints:
    """Sigma points of one or many Gaussians and their weights.

    Attributes
    ----------
    points : (..., 2n + 1, n) X_0, X_1..X_n (plus columns), X_{n+1}..X_{2n} (minus columns).
    wm, wc : (2n + 1,) mean and covariance weights (shared by every Gaussian of the batch).
    """

    points: np.ndarray
    wm: np.ndarray
    wc: np.ndarray


def sigma_points(mean: np.ndarray, cov: np.ndarray, params: UnscentedParams = UnscentedParams()) -> SigmaPoints:
    """The ``2n + 1`` scaled sigma points of N(mean, cov), vectorised over leading axes.

    Parameters
    ----------
    mean : (..., n) means (units of the state; ECI km, km/s for the filters).
    cov : (..., n, n) symmetric positive-definite covariances, same leading shape.
    params : alpha, beta, kappa.

    Returns
    -------
    SigmaPoints with ``points`` (..., 2n + 1, n).
    """
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    n = mean.shape[-1]
    if cov.shape != mean.shape + (n,):
        raise ValueError(f"cov must have shape {mean.shape + (n,)}, got {cov.shape}")
    wm, wc = params.weights(n)
    lam = params.lam(n)
    L = np.linalg.cholesky((n + lam) * cov)  # (..., n, n), lower
    Lt = np.swapaxes(L, -1, -2)  # row i = column i of L
    m = mean[..., None, :]
    return SigmaPoints(np.concatenate([m, m + Lt, m - Lt], axis=-2), wm, wc)


def weighted_moments(values: np.ndarray, wm: np.ndarray, wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (..., d) and covariance (..., d, d) of transformed points ``values`` (..., 2n + 1, d).

    The covariance is ``sum_j Wc_j (Y_j - y)(Y_j - y)^T`` (not symmetrised).
    """
    Y = np.asarray(values, dtype=float)
    y = wm @ Y
    d = Y - y[..., None, :]
    return y, np.swapaxes(wc[:, None] * d, -1, -2) @ d


def unscented_transform(mean: np.ndarray, cov: np.ndarray, f: Callable[[np.ndarray], np.ndarray],
                        params: UnscentedParams = UnscentedParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, covariance and cross-covariance of ``y = f(x)``, x ~ N(mean, cov), by sigma points.

    Parameters
    ----------
    mean, cov : (..., n), (..., n, n).
    f : maps points (..., 2n + 1, n) to (..., 2n + 1, d), row by row.
    params : alpha, beta, kappa.

    Returns
    -------
    (y_mean (..., d), P_yy (..., d, d), P_xy (..., n, d))
    """
    sp = sigma_points(mean, cov, params)
    Y = np.asarray(f(sp.points), dtype=float)
    y, Pyy = weighted_moments(Y, sp.wm, sp.wc)
    dx = sp.points - np.asarray(mean, dtype=float)[..., None, :]
    dy = Y - y[..., None, :]
    Pxy = np.swapaxes(sp.wc[:, None] * dx, -1, -2) @ dy
    return y, Pyy, Pxy
