"""Gaussian mixtures over stacked arrays: the PDF representation of both PGM filters.

A mixture ``p(x) = sum_k w_k N(x; mu_k, P_k)`` (paper Eq. 6) is stored as three stacked arrays,
``weights (K,)``, ``means (K, d)`` and ``covs (K, d, d)``, plus cached Cholesky factors
``chol (K, d, d)`` (``P_k = L_k L_k^T``), their inverses and log-determinants.  In hpgm_ros
``d = 6`` and the states are Earth-centred inertial ``[x, y, z, vx, vy, vz]`` in km and km/s
(``docs/ARCHITECTURE.md``); nothing here depends on the frame, so the same class serves any
dimension (marginals, measurement space).

Numerical setting (``docs/REFERENCES.md``, "Known pitfalls").  After the first angles-only update the
particles lie on a "pencil" about 1.5 arcsec (~3 km) wide and up to 1e6 km long, so component
covariances have eigenvalue ratios of 1e-11 or worse.  Therefore

* densities are evaluated in whitened coordinates ``y = L^-1 (x - mu)`` (never with ``P^-1``);
* positive definiteness is decided by a Cholesky factorisation, not by an eigenvalue guess;
* repairs (:func:`regularize_covariance`) are relative to each axis's own scale,
  ``P_reg = D (C + eps I) D`` with ``D = sqrt(diag P)`` and ``C`` the correlation matrix, and
  are applied only when the factorisation fails or the correlation matrix is numerically
  singular, so a physical 1e-11 pencil is left untouched.

Accuracy: for a 6-D covariance with eigenvalues 1e12 and O(1) km^2 the Mahalanobis distances
agree with an exact eigendecomposition to ~1e-6 relative (typical), the log-determinant to
~2e-5 absolute: the limit set by double precision (``eps * cond(P) ~ 1e-4``), not by the method.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Mapping, Sequence, overload

import numpy as np
from scipy.linalg import solve_triangular
from scipy.special import logsumexp

__all__ = [
    "GaussianMixture",
    "gaussian_entropy",
    "gaussian_logpdf",
    "regularize_covariance",
    "weighted_mean_cov",
    "cholesky_correlation",
    "kernel_shrink",
    "silverman_h2",
]

_LOG_2PI = math.log(2.0 * math.pi)

#: Weights must sum to 1 within this tolerance at construction (then renormalised exactly).
WEIGHT_SUM_TOL = 1e-6
#: Allowed asymmetry of a covariance, relative to sqrt(P_ii P_jj); it is then symmetrised.
SYMMETRY_RTOL = 1e-8
#: Smallest accepted eigenvalue of a covariance's correlation matrix (see regularize_covariance).
MIN_REL_EIG = 1e-13
#: Temporary-memory budget (bytes) of one chunk of whitened coordinates in density evaluation.
CHUNK_BYTES = 32 * 2**20


# --------------------------------------------------------------------------------------------
# Covariance utilities
# --------------------------------------------------------------------------------------------
def _as_cov_stack(P: np.ndarray) -> tuple[np.ndarray, bool]:
    """Return ``P`` as a float (K, d, d) stack and whether the input was a single matrix."""
    P = np.asarray(P, dtype=float)
    single = P.ndim == 2
    if single:
        P = P[None]
    if P.ndim != 3 or P.shape[1] != P.shape[2] or P.shape[1] == 0:
        raise ValueError(f"covariance must have shape (d, d) or (K, d, d), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ValueError("covariance contains non-finite values")
    return P, single


def _try_cholesky(C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky factors of a stack where it succeeds.

    Parameters
    ----------
    C : (K, d, d) array
        Symmetric matrices.

    Returns
    -------
    L : (K, d, d) array
        Lower factors; NaN where the factorisation failed.
    ok : (K,) bool array
        True where the factorisation succeeded with positive finite pivots.

    Notes
    -----
    ``numpy.linalg.cholesky`` raises for the whole stack if one matrix fails, so on failure
    the components are retried one by one (a loop over components, K <~ 100, never particles).
    """
    K = C.shape[0]
    try:
        L = np.linalg.cholesky(C)
        ok = np.ones(K, dtype=bool)
    except np.linalg.LinAlgError:
        L = np.full_like(C, np.nan)
        ok = np.zeros(K, dtype=bool)
        for k in range(K):
            try:
                L[k] = np.linalg.cholesky(C[k])
                ok[k] = True
            except np.linalg.LinAlgError:
                pass
    diag = np.diagonal(L, axis1=1, axis2=2)
    ok &= np.all(np.isfinite(diag) & (diag > 0.0), axis=1)
    return L, ok


def _well_posed(C: np.ndarray, min_rel_eig: float) -> np.ndarray:
    """(K,) bool: smallest eigenvalue of each correlation matrix >= ``min_rel_eig``.

    ``eigvalsh`` is accurate to ~d * 2.2e-16 absolute on a unit-diagonal matrix, so this
    separates numerically rank-deficient matrices (which Cholesky may still factor thanks to
    rounding) from genuinely thin but full-rank ones.
    """
    return np.linalg.eigvalsh(C)[:, 0] >= min_rel_eig


def cholesky_correlation(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Factor a covariance stack through its correlation matrix: ``P = D C D``, ``C = Lc Lc^T``.

    Parameters
    ----------
    P : (K, d, d) or (d, d) array
        Symmetric covariances with positive diagonals (any units per axis).

    Returns
    -------
    L : (K, d, d) array
        Lower Cholesky factor of ``P`` (``D Lc``); NaN rows where it failed.
    ok : (K,) bool array
        Where the factorisation succeeded.
    D : (K, d) array
        Axis scales ``sqrt(diag P)``.
    C : (K, d, d) array
        Correlation matrices (unit diagonal).

    Notes
    -----
    Factoring ``C`` instead of ``P`` makes the success test independent of the units of each
    axis (km against km/s, or a 1e6-km axis against a 3-km one).
    """
    P, _ = _as_cov_stack(P)
    diag = np.diagonal(P, axis1=1, axis2=2)
    if np.any(diag <= 0.0):
        bad = np.flatnonzero(np.any(diag <= 0.0, axis=1)).tolist()
        raise ValueError(f"covariance diagonal must be positive (components {bad})")
    D = np.sqrt(diag)
    C = P / (D[:, :, None] * D[:, None, :])
    Lc, ok = _try_cholesky(C)
    return D[:, :, None] * Lc, ok, D, C


@overload
def regularize_covariance(P: np.ndarray, rel_eps: float = ..., max_tries: int = ..., *, min_rel_eig: float = ...,
                          return_eps: Literal[False] = False) -> np.ndarray: ...


@overload
def regularize_covariance(P: np.ndarray, rel_eps: float = ..., max_tries: int = ..., *, min_rel_eig: float = ...,
                          return_eps: Literal[True]) -> tuple[np.ndarray, np.ndarray]: ...


def regularize_covariance(
    P: np.ndarray,
    rel_eps: float = 1e-10,
    max_tries: int = 10,
    *,
    min_rel_eig: float = MIN_REL_EIG,
    return_eps: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Repair near-singular covariances relative to each axis's own scale.

    ``P_reg = D (C + eps I) D`` with ``D = sqrt(diag P)`` and ``C = D^-1 P D^-1`` the
    correlation matrix.  Each matrix of a stack is left **unchanged** (``eps = 0``) when its
    correlation matrix factorises and its smallest eigenvalue is at least ``min_rel_eig``;
    otherwise ``eps`` starts at ``rel_eps`` and is multiplied by 10 until the Cholesky
    factorisation of ``C + eps I`` succeeds.  Adding ``eps`` to a correlation matrix inflates
    every axis by the same *relative* amount ``(1 + eps)`` and lifts the thinnest direction to
    a variance of about ``eps`` times the axis variances: there is no absolute epsilon.

    Parameters
    ----------
    P : (K, d, d) or (d, d) array
        Symmetric covariances (units of the state squared, e.g. km^2, km^2/s, km^2/s^2)
        with positive variances (a zero-variance axis has no scale: ValueError).
    rel_eps : float
        First non-zero relative jitter (default 1e-10, i.e. a thin direction of 1e-5 times the
        axis standard deviation).
    max_tries : int
        Number of x10 increases of ``eps`` before giving up (ValueError).
    min_rel_eig : float
        Smallest accepted eigenvalue of the correlation matrix without repair.  1e-13 sits
        well below physical pencils (1.5 arcsec over 1e6 km gives ~1e-11) and above the
        rounding level of a 6x6 correlation matrix (~d * 2.2e-16), so it only catches
        numerically rank-deficient estimates (e.g. <= d distinct points).
    return_eps : bool
        Also return the ``eps`` used for each matrix.

    Returns
    -------
    P_reg : array like ``P``
        Symmetric, Cholesky-factorisable covariances.
    eps : (K,) array, optional
        Jitter applied to each correlation matrix (0 where unchanged).
    """
    P, single = _as_cov_stack(P)
    if not (rel_eps > 0.0 and np.isfinite(rel_eps)):
        raise ValueError(f"rel_eps must be positive and finite, got {rel_eps}")
    K, d, _ = P.shape
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    diag = np.diagonal(P, axis1=1, axis2=2)
    if np.any(diag <= 0.0):
        bad = np.flatnonzero(np.any(diag <= 0.0, axis=1)).tolist()
        raise ValueError(
            f"covariances {bad} have a non-positive variance: an axis with no spread has no "
            "scale to regularise relative to (check the input points)"
        )
    D = np.sqrt(diag)
    C = P / (D[:, :, None] * D[:, None, :])
    eye = np.eye(d)

    def accept(Cs: np.ndarray) -> np.ndarray:
        return _try_cholesky(Cs)[1] & _well_posed(Cs, min_rel_eig)

    eps_used = np.zeros(K)
    todo = np.flatnonzero(~accept(C))
    eps = rel_eps
    for _ in range(max_tries + 1):
        if todo.size == 0:
            break
        Ct = C[todo] + eps * eye
        ok_t = accept(Ct)
        done = todo[ok_t]
        C[done] = Ct[ok_t]
        eps_used[done] = eps
        todo = todo[~ok_t]
        eps *= 10.0
    if todo.size:
        raise ValueError(
            f"covariances {todo.tolist()} are not positive definite even with relative "
            f"jitter {eps / 10.0:.1e}; check for NaN-free but degenerate input"
        )
    changed = eps_used > 0.0
    P_reg = P.copy()                      # unchanged matrices are returned as given (symmetrised)
    Pc = D[changed, :, None] * C[changed] * D[changed, None, :]
    P_reg[changed] = 0.5 * (Pc + np.swapaxes(Pc, 1, 2))
    out = P_reg[0] if single else P_reg
    return (out, eps_used) if return_eps else out


def weighted_mean_cov(
    x: np.ndarray, w: np.ndarray | None = None, *, unbiased: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted sample mean and covariance of a point set.

    ``m = sum_i w_i x_i / V1`` and
    ``P = sum_i w_i (x_i - m)(x_i - m)^T / (V1 - V2 / V1)``, with ``V1 = sum w_i`` and
    ``V2 = sum w_i^2``: the unbiased estimator for *reliability* (importance) weights.  For
    equal weights it is the usual ``1 / (n - 1)`` estimator; for weights proportional to
    integer multiplicities it is **not** the frequency-weight estimator ``1 / (sum c - 1)``
    (duplicated rows must then be passed expanded, or with ``w = None`` on the expanded set).
    With ``unbiased=False`` the denominator is ``V1`` (maximum likelihood).

    Parameters
    ----------
    x : (N, d) array
        Points (any units; e.g. ECI km and km/s).
    w : (N,) array, optional
        Non-negative weights (need not be normalised); default equal weights.
    unbiased : bool
        Use the reliability-weights correction (default) or the ML normalisation.

    Returns
    -------
    mean : (d,) array
    cov : (d, d) array
        Symmetric (not regularised).  Computed from centred points, so points far from the
        origin (ECI positions ~4e5 km) do not lose the thin directions to cancellation.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"x must have shape (N, d) with N >= 1, got {x.shape}")
    if w is None:
        w = np.ones(x.shape[0])
    else:
        w = np.asarray(w, dtype=float)
        if w.shape != (x.shape[0],):
            raise ValueError(f"w must have shape ({x.shape[0]},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError("weights must be finite and non-negative")
    v1 = float(np.sum(w))
    if v1 <= 0.0:
        raise ValueError("weights sum to zero")
    wn = w / v1
    mean = wn @ x
    dx = x - mean
    denom = 1.0 - float(np.sum(wn * wn)) if unbiased else 1.0
    if denom <= 0.0:
        raise ValueError("unbiased covariance needs more than one point with positive weight")
    cov = (dx * wn[:, None]).T @ dx / denom
    return mean, 0.5 * (cov + cov.T)


def gaussian_entropy(cov: np.ndarray) -> np.ndarray | float:
    """Closed-form differential entropy of a Gaussian, ``0.5 log det(2 pi e P)`` (nats).

    Used for UKF/EnKF estimates (paper, text after Eq. 28).

    Parameters
    ----------
    cov : (d, d) or (K, d, d) array
        Positive-definite covariance(s).

    Returns
    -------
    float or (K,) array
    """
    P, single = _as_cov_stack(cov)
    L, ok, _, _ = cholesky_correlation(P)
    if not np.all(ok):
        raise ValueError(f"covariances {np.flatnonzero(~ok).tolist()} are not positive definite")
    d = P.shape[1]
    logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
    h = 0.5 * (d * (_LOG_2PI + 1.0) + logdet)
    return float(h[0]) if single else h


def gaussian_logpdf(x: np.ndarray, mean: np.ndarray, chol: np.ndarray) -> np.ndarray | float:
    """Log density of ``N(mean, L L^T)`` at points, through a triangular solve.

    Parameters
    ----------
    x : (N, d) or (d,) array
        Points.
    mean : (d,) array
    chol : (d, d) array
        Lower Cholesky factor ``L`` of the covariance.

    Returns
    -------
    (N,) array or float
        ``-0.5 |L^-1 (x - mean)|^2 - sum log diag L - 0.5 d log(2 pi)``.
    """
    x = np.asarray(x, dtype=float)
    single = x.ndim == 1
    X = np.atleast_2d(x)
    mean = np.asarray(mean, dtype=float)
    chol = np.asarray(chol, dtype=float)
    d = mean.shape[-1]
    if X.shape[1] != d or chol.shape != (d, d):
        raise ValueError(f"shapes x {x.shape}, mean {mean.shape}, chol {chol.shape} disagree")
    y = solve_triangular(chol, (X - mean).T, lower=True, check_finite=False)
    out = (-0.5 * np.sum(y * y, axis=0) - np.sum(np.log(np.diag(chol)))
           - 0.5 * d * _LOG_2PI)
    return float(out[0]) if single else out


# --------------------------------------------------------------------------------------------
# The mixture
# --------------------------------------------------------------------------------------------
def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class GaussianMixture:
    """Gaussian mixture ``sum_k w_k N(mu_k, P_k)`` (paper Eq. 6) over stacked arrays.

    Parameters
    ----------
    weights : (K,) array
        Non-negative component weights summing to 1 within ``WEIGHT_SUM_TOL`` (they are then
        renormalised exactly).  Use :meth:`from_components` to pass unnormalised weights.
    means : (K, d) array
        Component means (hpgm_ros: ECI km, km/s).
    covs : (K, d, d) array
        Symmetric positive-definite covariances (asymmetry up to ``SYMMETRY_RTOL`` relative is
        symmetrised away).  A matrix that does not factorise, or whose correlation matrix has
        an eigenvalue below ``MIN_REL_EIG`` (numerically rank-deficient; a 1.5-arcsec pencil
        over 1e6 km is ~1e-11 and passes), raises ``ValueError``; use
        ``from_components(..., regularize=True)`` to repair near-singular ones.

    Attributes
    ----------
    chol : (K, d, d) array
        Lower Cholesky factors, ``covs[k] = chol[k] @ chol[k].T``.
    chol_inv : (K, d, d) array
        ``inv(chol[k])`` (lower triangular, from triangular solves): the whitening maps.
    log_dets : (K,) array
        ``log det covs[k]``.

    All arrays are read-only copies; the object is immutable and compares by identity.
    """

    weights: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    chol: np.ndarray = field(init=False, repr=False)
    chol_inv: np.ndarray = field(init=False, repr=False)
    log_dets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float)
        mu = np.asarray(self.means, dtype=float)
        P = np.asarray(self.covs, dtype=float)
        if w.ndim != 1 or w.size == 0:
            raise ValueError(f"weights must have shape (K,) with K >= 1, got {w.shape}")
        K = w.size
        if mu.ndim != 2 or mu.shape[0] != K or mu.shape[1] == 0:
            raise ValueError(f"means must have shape ({K}, d), got {mu.shape}")
        d = mu.shape[1]
        if P.shape != (K, d, d):
            raise ValueError(f"covs must have shape ({K}, {d}, {d}), got {P.shape}")
        for name, a in (("weights", w), ("means", mu), ("covs", P)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contain non-finite values")
        if np.any(w < 0.0):
            raise ValueError(f"weights must be non-negative, got min {w.min():.3g}")
        total = float(w.sum())
        if total <= 0.0:
            raise ValueError("weights are all zero")
        if abs(total - 1.0) > WEIGHT_SUM_TOL:
            raise ValueError(
                f"weights sum to {total:.9g}, not 1 (tolerance {WEIGHT_SUM_TOL:g}); "
                "use GaussianMixture.from_components(..., normalize=True) for unnormalised weights"
            )
        w = w / total
        diag = np.diagonal(P, axis1=1, axis2=2)
        if np.any(diag <= 0.0):
            bad = np.flatnonzero(np.any(diag <= 0.0, axis=1)).tolist()
            raise ValueError(f"covariances {bad} have non-positive diagonal entries")
        sd = np.sqrt(diag)
        asym = np.abs(P - np.swapaxes(P, 1, 2)) / (sd[:, :, None] * sd[:, None, :])
        if np.any(asym > SYMMETRY_RTOL):
            bad = np.flatnonzero(np.any(asym > SYMMETRY_RTOL, axis=(1, 2))).tolist()
            raise ValueError(
                f"covariances {bad} are not symmetric (max relative asymmetry {asym.max():.2e})"
            )
        P = 0.5 * (P + np.swapaxes(P, 1, 2))
        L, ok, _, C = cholesky_correlation(P)
        ok &= _well_posed(C, MIN_REL_EIG)
        if not np.all(ok):
            raise ValueError(
                f"covariances {np.flatnonzero(~ok).tolist()} are not positive definite "
                f"(Cholesky failed or correlation eigenvalue < {MIN_REL_EIG:g}); "
                "use GaussianMixture.from_components(..., regularize=True)"
            )
        eye = np.eye(d)
        Linv = np.stack([solve_triangular(L[k], eye, lower=True) for k in range(K)])
        logdet = 2.0 * np.sum(np.log(np.diagonal(L, axis1=1, axis2=2)), axis=1)
        object.__setattr__(self, "weights", _readonly(w))
        object.__setattr__(self, "means", _readonly(mu))
        object.__setattr__(self, "covs", _readonly(P))
        object.__setattr__(self, "chol", _readonly(L))
        object.__setattr__(self, "chol_inv", _readonly(Linv))
        object.__setattr__(self, "log_dets", _readonly(logdet))

    # ---- construction ----------------------------------------------------------------------
    @classmethod
    def from_components(
        cls,
        weights: Sequence[float] | np.ndarray,
        means: Sequence[Sequence[float]] | np.ndarray,
        covs: np.ndarray,
        *,
        normalize: bool = True,
        regularize: bool = False,
        rel_eps: float = 1e-10,
    ) -> "GaussianMixture":
        """Build a mixture from possibly unnormalised weights and near-singular covariances.

        Parameters
        ----------
        weights : (K,) array-like
            Non-negative; renormalised when ``normalize`` (all-zero is refused).
        means : (K, d) array-like
        covs : (K, d, d) array-like
        normalize : bool
            Divide the weights by their sum (default True).
        regularize : bool
            Symmetrise and repair covariances with :func:`regularize_covariance` (relative
            jitter starting at ``rel_eps``; well-conditioned matrices are unchanged).
        """
        w = np.asarray(weights, dtype=float)
        if normalize:
            if w.ndim != 1 or not np.all(np.isfinite(w)) or np.any(w < 0.0):
                raise ValueError("weights must be a finite non-negative (K,) array")
            total = float(w.sum())
            if total <= 0.0:
                raise ValueError("weights are all zero")
            w = w / total
        P = np.asarray(covs, dtype=float)
        if regularize:
            P = regularize_covariance(P, rel_eps=rel_eps)
        return cls(w, np.asarray(means, dtype=float), P)

    # ---- basic properties ------------------------------------------------------------------
    @property
    def n_components(self) -> int:
        """Number of components K."""
        return int(self.weights.shape[0])

    @property
    def dim(self) -> int:
        """State dimension d."""
        return int(self.means.shape[1])

    @property
    def log_weights(self) -> np.ndarray:
        """(K,) log weights (``-inf`` for zero weights)."""
        with np.errstate(divide="ignore"):
            return np.log(self.weights)

    def __len__(self) -> int:
        return self.n_components

    def __repr__(self) -> str:
        return f"GaussianMixture(K={self.n_components}, d={self.dim}, weights={self.weights!r})"

    # ---- densities -------------------------------------------------------------------------
    def _points(self, x: np.ndarray) -> tuple[np.ndarray, bool]:
        x = np.asarray(x, dtype=float)
        single = x.ndim == 1
        X = x[None] if single else x
        if X.ndim != 2 or X.shape[1] != self.dim:
            raise ValueError(
                f"points must have shape (N, {self.dim}) or ({self.dim},), got {x.shape}")
        return X, single

    def _chunk(self) -> int:
        return max(1, CHUNK_BYTES // (8 * self.n_components * (self.dim + 1)))

    def _component_logpdf_block(self, X: np.ndarray) -> np.ndarray:
        """(n, K) log N(x_n; mu_k, P_k) for one chunk of points.

        Centre first, then whiten (``y = L_k^-1 (x - mu_k)``): whitening ``x`` and ``mu_k``
        separately would cancel ~1e5-sized whitened values along a 3-km pencil width.  A loop
        over the K components of (n, d) products measured 2-4x faster than one batched
        (K, n, d) product (cache-friendly) and keeps temporaries at (n, d).
        """
        out = np.empty((X.shape[0], self.n_components))
        for k in range(self.n_components):   # loop over components; vectorised over points
            y = (X - self.means[k]) @ self.chol_inv[k].T                 # whitened (n, d)
            out[:, k] = np.einsum("ni,ni->n", y, y)
        return -0.5 * (out + self.log_dets[None, :] + self.dim * _LOG_2PI)

    def component_logpdf(self, x: np.ndarray) -> np.ndarray:
        """Log density of every component at every point.

        Parameters
        ----------
        x : (N, d) or (d,) array

        Returns
        -------
        (N, K) or (K,) array
            ``log N(x_n; mu_k, P_k)`` (weights not included).

        Notes
        -----
        Whitened coordinates ``y = L_k^-1 (x - mu_k)``, ``L_k^-1`` from triangular solves at
        construction.  Points are processed in chunks so the (n, K) blocks stay under
        ``CHUNK_BYTES`` (N = 1e5, K = 40: about 0.1 s on one core).
        """
        X, single = self._points(x)
        out = np.empty((X.shape[0], self.n_components))
        step = self._chunk()
        for s in range(0, X.shape[0], step):
            out[s:s + step] = self._component_logpdf_block(X[s:s + step])
        return out[0] if single else out

    def logpdf(self, x: np.ndarray) -> np.ndarray | float:
        """Mixture log density ``log sum_k w_k N(x; mu_k, P_k)`` (Eq. 6) by logsumexp.

        Parameters
        ----------
        x : (N, d) or (d,) array

        Returns
        -------
        (N,) array or float
        """
        X, single = self._points(x)
        out = np.empty(X.shape[0])
        lw = self.log_weights
        step = self._chunk()
        for s in range(0, X.shape[0], step):
            out[s:s + step] = logsumexp(self._component_logpdf_block(X[s:s + step]) + lw, axis=1)
        return float(out[0]) if single else out

    def pdf(self, x: np.ndarray) -> np.ndarray:
        """Mixture density ``exp(logpdf(x))`` (may underflow: prefer :meth:`logpdf`)."""
        return np.exp(self.logpdf(x))

    def responsibilities(self, x: np.ndarray) -> np.ndarray:
        """Posterior component probabilities ``w_k N_k(x) / p(x)``.

        Returns
        -------
        (N, K) or (K,) array
            Rows sum to 1.
        """
        X, single = self._points(x)
        lp = self.component_logpdf(X) + self.log_weights
        r = np.exp(lp - logsumexp(lp, axis=1, keepdims=True))
        return r[0] if single else r

    # ---- sampling, moments -----------------------------------------------------------------
    @overload
    def sample(self, n: int, rng: np.random.Generator, *, return_labels: Literal[False] = False) -> np.ndarray: ...

    @overload
    def sample(self, n: int, rng: np.random.Generator, *, return_labels: Literal[True]) -> tuple[np.ndarray, np.ndarray]: ...

    def sample(
        self, n: int, rng: np.random.Generator, *, return_labels: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Draw ``n`` points: component labels from the weights, then ``mu_k + L_k z``.

        Parameters
        ----------
        n : int
            Number of samples (>= 0).
        rng : numpy.random.Generator
        return_labels : bool
            Also return the (n,) int component labels.

        Returns
        -------
        x : (n, d) array
        labels : (n,) int array, optional
        """
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        n = int(n)
        if n < 0:
            raise ValueError(f"n must be >= 0, got {n}")
        labels = rng.choice(self.n_components, size=n, p=self.weights)
        z = rng.standard_normal((n, self.dim))
        x = np.empty((n, self.dim))
        for k in range(self.n_components):   # loop over components, vectorised over points
            idx = labels == k
            x[idx] = self.means[k] + z[idx] @ self.chol[k].T
        return (x, labels) if return_labels else x

    def moment_match(self) -> tuple[np.ndarray, np.ndarray]:
        """Single Gaussian with the mixture's first two moments.

        ``m = sum_k w_k mu_k``; ``P = sum_k w_k (P_k + (mu_k - m)(mu_k - m)^T)``.

        Returns
        -------
        mean : (d,) array
        cov : (d, d) array
        """
        w = self.weights
        m = w @ self.means
        dm = self.means - m
        P = np.einsum("k,kij->ij", w, self.covs) + (dm * w[:, None]).T @ dm
        return m, 0.5 * (P + P.T)

    # ---- derived mixtures ------------------------------------------------------------------
    def marginal(self, dims: Sequence[int] | np.ndarray) -> "GaussianMixture":
        """Marginal mixture over the coordinates ``dims`` (same weights).

        Parameters
        ----------
        dims : sequence of distinct ints in [0, d)
            Kept coordinates, in the given order (e.g. ``[0, 1, 2]`` for ECI position).
        """
        idx = np.asarray(dims)
        if idx.ndim != 1 or idx.size == 0 or not np.issubdtype(idx.dtype, np.integer):
            raise ValueError(f"dims must be a non-empty 1-D sequence of ints, got {dims!r}")
        if np.any(idx < 0) or np.any(idx >= self.dim) or np.unique(idx).size != idx.size:
            raise ValueError(f"dims must be distinct indices in [0, {self.dim}), got {dims!r}")
        return GaussianMixture(self.weights, self.means[:, idx],
                               self.covs[:, idx[:, None], idx[None, :]])

    def transform(self, A: np.ndarray, b: np.ndarray | None = None) -> "GaussianMixture":
        """Affine image ``y = A x + b`` of the mixture (each component mapped exactly).

        Parameters
        ----------
        A : (m, d) array
            Full row rank (m <= d) so the images stay positive definite.
        b : (m,) array, optional

        Returns
        -------
        GaussianMixture
            Means ``A mu_k + b``, covariances ``A P_k A^T`` built as ``(A L_k)(A L_k)^T`` and
            symmetrised.  For square invertible ``A`` the entropy shifts by ``log |det A|``.
        """
        A = np.asarray(A, dtype=float)
        if A.ndim != 2 or A.shape[1] != self.dim or A.shape[0] == 0:
            raise ValueError(f"A must have shape (m, {self.dim}), got {A.shape}")
        m = A.shape[0]
        b = np.zeros(m) if b is None else np.asarray(b, dtype=float)
        if b.shape != (m,):
            raise ValueError(f"b must have shape ({m},), got {b.shape}")
        AL = np.einsum("ij,kjl->kil", A, self.chol)
        P = AL @ np.swapaxes(AL, 1, 2)
        return GaussianMixture(self.weights, self.means @ A.T + b,
                               0.5 * (P + np.swapaxes(P, 1, 2)))

    def prune(self, min_weight: float) -> "GaussianMixture":
        """Drop components with weight below ``min_weight`` and renormalise.

        The heaviest component is always kept, so the result is never empty.
        """
        if not np.isfinite(min_weight):
            raise ValueError(f"min_weight must be finite, got {min_weight}")
        keep = self.weights >= min_weight
        keep[int(np.argmax(self.weights))] = True
        w = self.weights[keep]
        return GaussianMixture(w / w.sum(), self.means[keep], self.covs[keep])

    # ---- entropy ---------------------------------------------------------------------------
    @overload
    def entropy_mc(self, rng: np.random.Generator | None = ..., n: int = ..., samples: np.ndarray | None = ..., *,
                   return_stderr: Literal[False] = False) -> float: ...

    @overload
    def entropy_mc(self, rng: np.random.Generator | None = ..., n: int = ..., samples: np.ndarray | None = ..., *,
                   return_stderr: Literal[True]) -> tuple[float, float]: ...

    def entropy_mc(
        self,
        rng: np.random.Generator | None = None,
        n: int = 20000,
        samples: np.ndarray | None = None,
        *,
        return_stderr: bool = False,
    ) -> float | tuple[float, float]:
        """Monte Carlo Shannon entropy, paper Eq. 28: ``H ~ -(1/N) sum_i log p(x_i)`` (nats).

        Parameters
        ----------
        rng : numpy.random.Generator, optional
            Used to draw ``n`` samples from the mixture when ``samples`` is None.
        n : int
            Number of samples drawn (ignored when ``samples`` is given).
        samples : (N, d) array, optional
            Points to average over instead, e.g. the filter's particles (the paper's choice).
        return_stderr : bool
            Also return the Monte Carlo standard error ``std(log p) / sqrt(N)``.

        Returns
        -------
        H : float
        stderr : float, optional
        """
        if samples is None:
            if rng is None:
                raise ValueError("entropy_mc needs rng when samples is None")
            X = self.sample(n, rng)
        else:
            X, _ = self._points(samples)
        if X.shape[0] == 0:
            raise ValueError("entropy_mc needs at least one sample")
        lp = self.logpdf(X)
        H = float(-np.mean(lp))
        if not return_stderr:
            return H
        se = float(np.std(lp, ddof=1) / math.sqrt(X.shape[0])) if X.shape[0] > 1 else math.inf
        return H, se

    # ---- persistence -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-list representation (JSON-serialisable); inverse of :meth:`from_dict`."""
        return {"weights": self.weights.tolist(), "means": self.means.tolist(),
                "covs": self.covs.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "GaussianMixture":
        """Rebuild from :meth:`to_dict` output (weights renormalised, no regularisation)."""
        try:
            return cls.from_components(data["weights"], data["means"], data["covs"])
        except KeyError as exc:
            raise ValueError(f"mixture dict is missing key {exc}") from None


# --------------------------------------------------------------------------------------------
# Kernel shrinkage (West 1993; Liu and West 2001)
# --------------------------------------------------------------------------------------------
def silverman_h2(n_eff: float, dim: int, bandwidth: float = 1.0) -> float:
    """Squared kernel bandwidth ``h^2`` of Silverman's rule for ``n_eff`` kernels in ``dim``
    dimensions, ``h = bandwidth * (4 / ((dim + 2) n_eff))^(1 / (dim + 4))`` (Silverman 1986,
    Eq. 4.14), capped at 1.  ``dim = 6``: 0.64 at ``n_eff = 5``, 0.70 at 3.  0 when ``bandwidth``
    is 0 or ``n_eff <= 1`` (one kernel: nothing to smooth)."""
    if not bandwidth > 0.0 or not n_eff > 1.0:
        return 0.0
    h = float(bandwidth) * (4.0 / ((int(dim) + 2) * float(n_eff))) ** (1.0 / (int(dim) + 4))
    return min(h * h, 1.0)


def kernel_shrink(mixture: GaussianMixture, h2: float) -> GaussianMixture:
    """The mixture smoothed by kernel shrinkage, its first two moments kept.

    With ``m`` the mixture mean and ``B = sum_k w_k (mu_k - m)(mu_k - m)^T`` the spread of the
    component means, each component becomes ``N(m + a (mu_k - m), P_k + h2 B)`` with
    ``a = sqrt(1 - h2)`` (weights kept): the means move toward ``m`` and each covariance grows
    along the directions in which the means are spread, so that the mean ``m`` and the
    covariance ``sum_k w_k P_k + B`` are exactly those of the input (``a^2 B + h2 B = B``).  The
    Gaussian-mixture form of West's kernel shrinkage (M. West, "Mixture models, Monte Carlo,
    Bayesian updating and dynamic models", Computing Science and Statistics 24, 1993; J. Liu and
    M. West, "Combined parameter and state estimation in simulation-based filtering", 2001):
    ``h2 = 0`` returns ``mixture`` itself, ``h2 = 1`` gives every component the mean ``m``.

    What it is for: components fitted to clusters of a cloud that is long along one direction
    (k-means cuts it into slabs) are each narrow along it, and after many small Kalman updates
    the slabs drift apart by many of their own widths; the mixture density then vanishes
    between them where the particles and the moment-matched Gaussian do not (docs/RESULTS.md,
    "Kernel shrinkage of a standing PGM-I mixture at 60 s").
    """
    h2 = float(h2)
    if not 0.0 <= h2 <= 1.0:
        raise ValueError(f"kernel_shrink: h2 must lie in [0, 1], got {h2!r}")
    if h2 == 0.0 or mixture.n_components < 2:
        return mixture
    w = mixture.weights
    m = w @ mixture.means
    dm = mixture.means - m
    B = (dm * w[:, None]).T @ dm
    B = 0.5 * (B + B.T)
    a = math.sqrt(1.0 - h2)
    return GaussianMixture.from_components(w, m + a * dm, mixture.covs + h2 * B[None], regularize=True)
