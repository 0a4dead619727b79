"""Line-of-sight (LOS) coordinates and near-exact proposals for the angles-only update.

Why this module exists
----------------------
With 1.5 arcsec noise against a prior that spans 10^6 km, a random-walk Metropolis sampler in
Cartesian coordinates practically never accepts (docs/REFERENCES.md, "Known pitfalls").  We sample
instead in coordinates aligned with the measured line of sight, in which the posterior of one
Gaussian prior component is known almost in closed form:

    x = c + B theta,   theta = (rho, xi_az, xi_el, vx, vy, vz),

with ``c = (site position, 0)`` and ``B = blockdiag([u, e_az, e_el], I3)`` orthonormal: ``u`` is
the unit vector of the *measured* (az, el) in ECI, ``e_az`` and ``e_el`` the unit vectors of
increasing azimuth and elevation.  ``rho`` is the distance along the measured LOS (km),
``xi`` the cross-track offsets (km) and ``v`` the ECI velocity (km/s); the map is a rotation,
so the absolute value of its Jacobian is 1 (orthonormal).

For a target at range ~rho the angle residuals are, to first order in xi / rho (1e-5 here),
``d_az = xi_az / (rho cos el)`` and ``d_el = xi_el / rho``, so the Gaussian angles likelihood is

    p(z | x) = rho^2 cos(el) N(xi; 0, D(rho)),   D(rho) = diag((rho cos(el) s_az)^2, (rho s_el)^2).

Given rho, a Gaussian prior N(x; mu, P) is Gaussian in the remaining five coordinates and the
likelihood is a linear-Gaussian "measurement" xi = 0, so the posterior conditional on rho is a
Kalman update in closed form, and the marginal density of rho is a one-dimensional closed form

    f(rho) = N(rho; m_rho, S_rho) N(0; xi_bar(rho), C_xi + D(rho)) rho^2 cos(el).

We tabulate f on an adaptive grid, draw rho cell by cell, then draw the other five
coordinates from the exact conditional: an independence proposal that differs from the exact
posterior only through the small-angle approximation and the grid, so a Metropolis-Hastings
chain using it accepts almost every move and importance weights against it give a
low-variance evidence estimate (see :mod:`hpgm_ros.filters.pgm2`).

The same coordinates give the exact posterior of the uniform prior box (section 4 of the
paper): rho has density proportional to rho^2 on [0, rho_max], xi is N(0, D(rho)) and the
velocity stays uniform in its box.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["LineOfSight", "los_basis_enu", "GridDensity1D", "gaussian_los_proposal", "box_los_proposal"]

_LOG_2PI = float(np.log(2.0 * np.pi))


def los_basis_enu(az_rad: float, el_rad: float) -> np.ndarray:
    """Unit vectors (u, e_az, e_el) of a direction in the site's East-North-Up frame.

    Returns
    -------
    (3, 3) array whose rows are u (pointing), e_az (increasing azimuth, horizontal) and
    e_el (increasing elevation); orthonormal (left-handed: u x e_az = -e_el, which does not
    matter for densities since |det| = 1).
    """
    sa, ca = np.sin(az_rad), np.cos(az_rad)
    se, ce = np.sin(el_rad), np.cos(el_rad)
    u = np.array([sa * ce, ca * ce, se])
    e_az = np.array([ca, -sa, 0.0])
    e_el = np.array([-sa * se, -ca * se, ce])
    return np.stack([u, e_az, e_el])


@dataclass(frozen=True)
class LineOfSight:
    """A measured line of sight in ECI: the site position and the LOS-aligned orthonormal basis.

    Attributes
    ----------
    site_eci_km : (3,) site position, ECI, km, at the observation epoch.
    basis_eci : (3, 3) rows u, e_az, e_el in ECI (see module docstring).
    el_rad : measured elevation, rad.
    sigma_az_rad, sigma_el_rad : angle noise standard deviations, rad.
    """

    site_eci_km: np.ndarray
    basis_eci: np.ndarray
    el_rad: float
    sigma_az_rad: float
    sigma_el_rad: float

    @classmethod
    def from_measurement(cls, az_rad: float, el_rad: float, sigma_az_rad: float, sigma_el_rad: float,
                         site_eci_km: np.ndarray, eci_to_enu: np.ndarray) -> "LineOfSight":
        """Build from a measured (az, el), the site's ECI position and the ECI->ENU rotation (3, 3)."""
        basis_enu = los_basis_enu(az_rad, el_rad)
        # ENU vector w -> ECI vector eci_to_enu.T @ w; rows transform as basis_enu @ eci_to_enu.
        basis_eci = basis_enu @ np.asarray(eci_to_enu, dtype=float)
        return cls(np.asarray(site_eci_km, dtype=float).reshape(3), basis_eci, float(el_rad),
                   float(sigma_az_rad), float(sigma_el_rad))

    # ----- coordinate maps ---------------------------------------------------------------
    @property
    def B(self) -> np.ndarray:
        """(6, 6) orthonormal matrix with x = c + B theta."""
        out = np.zeros((6, 6))
        out[:3, :3] = self.basis_eci.T
        out[3:, 3:] = np.eye(3)
        return out

    @property
    def c(self) -> np.ndarray:
        """(6,) offset: the site position with zero velocity (km, km/s)."""
        return np.concatenate([self.site_eci_km, np.zeros(3)])

    def to_theta(self, x_eci: np.ndarray) -> np.ndarray:
        """ECI states (N, 6) km, km/s -> LOS coordinates (N, 6) (rho, xi_az, xi_el km; v km/s)."""
        x = np.asarray(x_eci, dtype=float)
        out = np.empty_like(x)
        out[..., :3] = (x[..., :3] - self.site_eci_km) @ self.basis_eci.T
        out[..., 3:] = x[..., 3:]
        return out

    def to_eci(self, theta: np.ndarray) -> np.ndarray:
        """LOS coordinates (N, 6) -> ECI states (N, 6) km, km/s."""
        th = np.asarray(theta, dtype=float)
        out = np.empty_like(th)
        out[..., :3] = self.site_eci_km + th[..., :3] @ self.basis_eci
        out[..., 3:] = th[..., 3:]
        return out

    def noise_var_km2(self, rho_km: np.ndarray) -> np.ndarray:
        """Cross-track noise variances D(rho) (..., 2), km^2: ((rho cos el s_az)^2, (rho s_el)^2)."""
        rho = np.asarray(rho_km, dtype=float)[..., None]
        scale = np.array([np.cos(self.el_rad) * self.sigma_az_rad, self.sigma_el_rad])
        return (rho * scale) ** 2

    def log_jacobian(self, rho_km: np.ndarray) -> np.ndarray:
        """log(rho^2 cos el): density conversion from angle space to cross-track km."""
        return 2.0 * np.log(np.asarray(rho_km, dtype=float)) + np.log(np.cos(self.el_rad))


@dataclass(frozen=True)
class GridDensity1D:
    """A piecewise-constant density on sorted cell edges, for sampling and exact evaluation.

    Built from log-density values at the edges; each cell's mass is the trapezoid of the
    (shifted) densities.  ``log_norm`` is log of the integral of the *unshifted* density
    (trapezoid rule), i.e. the log evidence contribution of the 1-D marginal.
    """

    edges: np.ndarray  # (G,)
    log_cell_mass: np.ndarray  # (G-1,), normalised: logsumexp == 0
    log_norm: float

    @classmethod
    def from_log_values(cls, edges: np.ndarray, logf: np.ndarray) -> "GridDensity1D":
        edges = np.asarray(edges, dtype=float)
        logf = np.asarray(logf, dtype=float)
        if edges.ndim != 1 or edges.size < 2 or np.any(np.diff(edges) <= 0):
            raise ValueError("grid edges must be a strictly increasing 1-D array of >= 2 points")
        finite = np.isfinite(logf)
        if not np.any(finite):
            raise ValueError("the 1-D density is zero (or not finite) on the whole grid")
        logf = np.where(finite, logf, -np.inf)
        shift = float(np.max(logf))
        f = np.exp(logf - shift)
        mass = 0.5 * (f[:-1] + f[1:]) * np.diff(edges)
        total = float(mass.sum())
        with np.errstate(divide="ignore"):
            log_mass = np.log(mass) - np.log(total)
        return cls(edges, log_mass, shift + np.log(total))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw n values; returns (values (n,), log density of each under this piecewise-constant law)."""
        p = np.exp(self.log_cell_mass)
        cells = rng.choice(p.size, size=n, p=p / p.sum())
        lo, hi = self.edges[cells], self.edges[cells + 1]
        vals = lo + (hi - lo) * rng.random(n)
        return vals, self.log_cell_mass[cells] - np.log(hi - lo)

    def logpdf(self, values: np.ndarray) -> np.ndarray:
        """Log density (piecewise constant) at values; -inf outside the grid."""
        v = np.asarray(values, dtype=float)
        idx = np.searchsorted(self.edges, v, side="right") - 1
        inside = (idx >= 0) & (idx < self.edges.size - 1)
        idx_c = np.clip(idx, 0, self.edges.size - 2)
        out = self.log_cell_mass[idx_c] - np.log(np.diff(self.edges)[idx_c])
        return np.where(inside, out, -np.inf)


# --------------------------------------------------------------------------------------------
# Gaussian component x angles likelihood
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _GaussianLineModel:
    """Prior N(theta; m, S) of one component written as rho-marginal x linear conditional."""

    m_rho: float
    var_rho: float
    a: np.ndarray  # (5,) conditional mean of eta = (xi, v) given rho: a + b rho
    b: np.ndarray  # (5,)
    C: np.ndarray  # (5, 5) conditional covariance of eta given rho
    G: np.ndarray  # (3, 2) regression of v on xi within C
    L22: np.ndarray  # (3, 3) Cholesky factor of the covariance of v given xi (and rho)

    @classmethod
    def from_prior(cls, mean_eci: np.ndarray, cov_eci: np.ndarray, los: LineOfSight) -> "_GaussianLineModel":
        B = los.B
        m = B.T @ (np.asarray(mean_eci, dtype=float) - los.c)
        S = B.T @ np.asarray(cov_eci, dtype=float) @ B
        S = 0.5 * (S + S.T)
        # Cholesky with rho first: S00 = L00^2, regression b = L[1:,0]/L00, Schur = L11 L11^T.
        L = np.linalg.cholesky(S)
        l00 = L[0, 0]
        b = L[1:, 0] / l00
        Lc = L[1:, 1:]  # Cholesky factor of C, order (xi_az, xi_el, vx, vy, vz)
        C = Lc @ Lc.T
        G = np.linalg.solve(Lc[:2, :2].T, Lc[2:, :2].T).T  # L21 L11^-1
        a = m[1:] - b * m[0]
        return cls(float(m[0]), float(l00**2), a, b, C, G, Lc[2:, 2:].copy())

    def log_marginal(self, rho: np.ndarray, los: LineOfSight) -> np.ndarray:
        """log f(rho) (module docstring), vectorised over rho (G,)."""
        rho = np.asarray(rho, dtype=float)
        xi_bar = self.a[None, :2] + self.b[None, :2] * rho[:, None]  # (G, 2)
        D = los.noise_var_km2(rho)  # (G, 2)
        Sig = np.broadcast_to(self.C[:2, :2], (rho.size, 2, 2)).copy()
        Sig[:, 0, 0] += D[:, 0]
        Sig[:, 1, 1] += D[:, 1]
        det = Sig[:, 0, 0] * Sig[:, 1, 1] - Sig[:, 0, 1] * Sig[:, 1, 0]
        inv00, inv11, inv01 = Sig[:, 1, 1] / det, Sig[:, 0, 0] / det, -Sig[:, 0, 1] / det
        q = inv00 * xi_bar[:, 0] ** 2 + 2 * inv01 * xi_bar[:, 0] * xi_bar[:, 1] + inv11 * xi_bar[:, 1] ** 2
        log_n_xi = -0.5 * (q + np.log(det)) - _LOG_2PI
        log_n_rho = -0.5 * ((rho - self.m_rho) ** 2 / self.var_rho + np.log(self.var_rho) + _LOG_2PI)
        with np.errstate(divide="ignore"):
            return log_n_rho + log_n_xi + los.log_jacobian(rho)

    def gaussian_rho_approx(self, los: LineOfSight, rho_ref: float) -> tuple[float, float]:
        """Mean and variance of rho under f with D frozen at rho_ref and the rho^2 factor dropped."""
        Sig = self.C[:2, :2] + np.diag(los.noise_var_km2(np.array([rho_ref]))[0])
        Si = np.linalg.inv(Sig)
        prec = 1.0 / self.var_rho + self.b[:2] @ Si @ self.b[:2]
        lin = self.m_rho / self.var_rho - self.b[:2] @ Si @ self.a[:2]
        return lin / prec, 1.0 / prec

    def conditional_posterior(self, rho: np.ndarray, los: LineOfSight) -> tuple[np.ndarray, np.ndarray]:
        """Posterior of eta = (xi, v) given rho and the angles (xi = 0 observed with noise D(rho)).

        Factorised as p(xi | rho, z) p(v | xi, rho) to avoid the cancellation of ``C - K C H^T``
        when the prior is 1e11 km^2 wide and D(rho) is 1e-11 km^2: with the Cholesky factor
        [[L11, 0], [L21, L22]] of the conditional prior C of (xi, v),
        ``P_xi = D (C_xx + D)^-1 C_xx``, ``m_xi = D (C_xx + D)^-1 xi_bar``,
        ``v = v_bar + G (xi - xi_bar) + L22 w`` with ``G = L21 L11^-1``, so the joint Cholesky
        factor is [[chol(P_xi), 0], [G chol(P_xi), L22]] exactly.

        Returns mean (n, 5) and lower Cholesky factor (n, 5, 5) of the covariance.
        """
        rho = np.asarray(rho, dtype=float)
        n = rho.size
        eta_bar = self.a[None, :] + self.b[None, :] * rho[:, None]  # (n, 5)
        Cxx = self.C[:2, :2]
        D = los.noise_var_km2(rho)  # (n, 2)
        S = np.broadcast_to(Cxx, (n, 2, 2)).copy()
        S[:, 0, 0] += D[:, 0]
        S[:, 1, 1] += D[:, 1]
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        Sinv = np.empty_like(S)
        Sinv[:, 0, 0] = S[:, 1, 1] / det
        Sinv[:, 1, 1] = S[:, 0, 0] / det
        Sinv[:, 0, 1] = Sinv[:, 1, 0] = -S[:, 0, 1] / det
        DS = D[:, :, None] * Sinv  # D (C_xx + D)^-1
        P_xi = DS @ Cxx
        P_xi = 0.5 * (P_xi + np.transpose(P_xi, (0, 2, 1)))
        m_xi = np.einsum("nij,nj->ni", DS, eta_bar[:, :2])
        m_v = eta_bar[:, 2:] + (m_xi - eta_bar[:, :2]) @ self.G.T
        l00 = np.sqrt(np.clip(P_xi[:, 0, 0], 1e-300, None))
        l10 = P_xi[:, 1, 0] / l00
        l11 = np.sqrt(np.clip(P_xi[:, 1, 1] - l10**2, 1e-300 + 1e-15 * P_xi[:, 1, 1], None))
        chol = np.zeros((n, 5, 5))
        chol[:, 0, 0] = l00
        chol[:, 1, 0] = l10
        chol[:, 1, 1] = l11
        chol[:, 2:, :2] = np.einsum("ij,njk->nik", self.G, chol[:, :2, :2])
        chol[:, 2:, 2:] = self.L22
        return np.concatenate([m_xi, m_v], axis=1), chol


def _rho_grid(model: _GaussianLineModel, los: LineOfSight, rho_max_km: float,
              n_fine: int = 600, n_coarse: int = 400, width_sigmas: float = 12.0) -> np.ndarray:
    """Grid of rho values (km): a log-spaced coarse grid plus a fine grid around the Gaussian mode."""
    rho_ref = float(np.clip(model.m_rho, 1.0e3, rho_max_km))
    for _ in range(3):
        mean, var = model.gaussian_rho_approx(los, rho_ref)
        rho_ref = float(np.clip(mean, 1.0e2, rho_max_km))
    sd = float(np.sqrt(var))
    lo = max(1.0, mean - width_sigmas * sd)
    hi = min(rho_max_km, mean + width_sigmas * sd)
    coarse = np.geomspace(1.0, rho_max_km, n_coarse)
    parts = [coarse]
    if hi > lo:
        parts.append(np.linspace(lo, hi, n_fine))
    grid = np.unique(np.concatenate(parts))
    return grid


def gaussian_los_proposal(mean_eci: np.ndarray, cov_eci: np.ndarray, los: LineOfSight,
                          rho_max_km: float = 3.0e6):
    """Near-exact proposal for N(x; mean, cov) p(z | x) in LOS coordinates.

    Parameters
    ----------
    mean_eci, cov_eci : (6,), (6, 6) prior component, ECI km and km/s.
    los : the measured line of sight.
    rho_max_km : largest range considered, km.

    Returns
    -------
    (sample, log_q, log_evidence_grid) where ``sample(n, rng) -> (x_eci (n, 6), log_q (n,))``
    draws states with their proposal log-density (w.r.t. Lebesgue measure in ECI, since the
    LOS map has unit Jacobian), ``log_q(x_eci)`` evaluates it, and ``log_evidence_grid`` is the
    grid estimate of log l_i = log integral N(x; mean, cov) p(z | x) dx (small-angle model).
    """
    model = _GaussianLineModel.from_prior(mean_eci, cov_eci, los)
    grid = _rho_grid(model, los, rho_max_km)
    dens = GridDensity1D.from_log_values(grid, model.log_marginal(grid, los))
    # Refine: put a fine grid where the tabulated mass actually is (guards a poor Gaussian guess).
    cdf = np.concatenate([[0.0], np.cumsum(np.exp(dens.log_cell_mass))])
    lo_q, hi_q = np.interp([1e-7, 1.0 - 1e-7], cdf, dens.edges)
    if hi_q > lo_q:
        span = hi_q - lo_q
        fine = np.linspace(max(1.0, lo_q - 0.1 * span), min(rho_max_km, hi_q + 0.1 * span), 800)
        grid = np.unique(np.concatenate([grid, fine]))
        dens = GridDensity1D.from_log_values(grid, model.log_marginal(grid, los))

    def sample(n: int, rng: np.random.Generator):
        rho, log_q_rho = dens.sample(n, rng)
        mean, chol = model.conditional_posterior(rho, los)
        eps = rng.standard_normal((n, 5))
        eta = mean + np.einsum("nij,nj->ni", chol, eps)
        theta = np.concatenate([rho[:, None], eta], axis=1)
        logdet = np.sum(np.log(np.einsum("nii->ni", chol)), axis=1)
        log_q_eta = -0.5 * np.sum(eps**2, axis=1) - logdet - 2.5 * _LOG_2PI
        return los.to_eci(theta), log_q_rho + log_q_eta

    def log_q(x_eci: np.ndarray) -> np.ndarray:
        theta = los.to_theta(x_eci)
        rho = theta[:, 0]
        out = dens.logpdf(rho)
        ok = np.isfinite(out)
        res = np.full(rho.shape, -np.inf)
        if np.any(ok):
            mean, chol = model.conditional_posterior(rho[ok], los)
            d = theta[ok, 1:] - mean
            y = np.linalg.solve(chol, d[..., None])[..., 0]
            logdet = np.sum(np.log(np.einsum("nii->ni", chol)), axis=1)
            res[ok] = out[ok] - 0.5 * np.sum(y**2, axis=1) - logdet - 2.5 * _LOG_2PI
        return res

    return sample, log_q, dens.log_norm


def box_los_proposal(box_lo: np.ndarray, box_hi: np.ndarray, los: LineOfSight):
    """Near-exact proposal for U_box(x) p(z | x): rho ~ rho^2 on [0, rho_max], xi ~ N(0, D), v ~ U.

    Parameters
    ----------
    box_lo, box_hi : (6,) ECI bounds (km, km/s) of the uniform prior box.
    los : the measured line of sight (the site must lie inside the box).

    Returns
    -------
    (sample, log_q, log_evidence): as :func:`gaussian_los_proposal`; ``log_evidence`` is
    log integral U_box(x) p(z | x) dx in the small-angle model.
    """
    lo = np.asarray(box_lo, dtype=float)
    hi = np.asarray(box_hi, dtype=float)
    s = los.site_eci_km
    if np.any(s <= lo[:3]) or np.any(s >= hi[:3]):
        raise ValueError("the observing site must lie inside the prior box")
    u = los.basis_eci[0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = np.where(u > 0, (hi[:3] - s) / u, np.inf)
        t_lo = np.where(u < 0, (lo[:3] - s) / u, np.inf)
    rho_max = float(np.min(np.minimum(t_hi, t_lo)))
    log_vol_v = float(np.sum(np.log(hi[3:] - lo[3:])))
    log_vol = float(np.sum(np.log(hi - lo)))
    scale = np.array([np.cos(los.el_rad) * los.sigma_az_rad, los.sigma_el_rad])

    def sample(n: int, rng: np.random.Generator):
        rho = rho_max * rng.random(n) ** (1.0 / 3.0)
        xi = rng.standard_normal((n, 2)) * (rho[:, None] * scale)
        v = lo[3:] + (hi[3:] - lo[3:]) * rng.random((n, 3))
        theta = np.concatenate([rho[:, None], xi, v], axis=1)
        return los.to_eci(theta), _log_q_box(rho, xi)

    def _log_q_box(rho, xi):
        var = (rho[:, None] * scale) ** 2
        log_n_xi = -0.5 * np.sum(xi**2 / var + np.log(var), axis=1) - _LOG_2PI
        return np.log(3.0) + 2.0 * np.log(rho) - 3.0 * np.log(rho_max) + log_n_xi - log_vol_v

    def log_q(x_eci: np.ndarray) -> np.ndarray:
        theta = los.to_theta(x_eci)
        rho = theta[:, 0]
        inside = (rho > 0) & (rho <= rho_max) & np.all((theta[:, 3:] >= lo[3:]) & (theta[:, 3:] <= hi[3:]), axis=1)
        out = np.full(rho.shape, -np.inf)
        out[inside] = _log_q_box(rho[inside], theta[inside, 1:3])
        return out

    # integral of U p(z|x) = (1/V) * int_0^rho_max rho^2 cos(el) d rho * int N(xi) dxi * V_v
    log_evidence = np.log(rho_max**3 / 3.0) + np.log(np.cos(los.el_rad)) + log_vol_v - log_vol
    return sample, log_q, float(log_evidence)
