"""Per-update filter metrics: entropy (paper Eqs. 27-28), standard deviations, NEES, truth HPD.

Every function takes the posterior as a :class:`~hpgm_ros.filters.mixture.GaussianMixture` over
Earth-centred inertial states ``[x, y, z, vx, vy, vz]`` in km and km/s (the filter frame,
``docs/ARCHITECTURE.md``).  Monte Carlo quantities draw their samples with an explicit
``numpy.random.Generator``; callers should pass a generator *separate* from the filter's, so
evaluating metrics never changes the filter's random stream (see
:func:`hpgm_ros.analysis.experiment.run_experiment`).

Frames of the reported standard deviations
------------------------------------------
``std_inertial``
    square roots of the diagonal of the moment-matched covariance, ECI axes: km (x, y, z) and
    km/s (vx, vy, vz).
``std_enu``
    the same covariance rotated into the site's East-North-Up axes at the epoch of the
    estimate: ``P_enu = T P T^T`` with ``T = blockdiag(C, C)`` and ``C`` the ECI -> ENU rotation
    (:func:`hpgm_ros.astro.frames.eci_to_enu_matrix`).  Both the position *and the inertial
    velocity* are rotated with the same ``C``: the velocity components are the inertial
    velocity expressed along E, N, U, not the velocity relative to the rotating Earth (that
    would add ``-w x r``, a bias that does not change the covariance of the position block but
    would mix position into velocity).  A rotation preserves the trace of each 3x3 block.
``std_enu_fixed``
    the Earth-fixed topocentric state in the same ENU axes: position as ``std_enu``, velocity
    ``C (v - w_E x r)``, the velocity relative to the rotating Earth (what the site sees the
    target move by), ``P = J P_eci J^T`` with :func:`enu_fixed_jacobian_6`.  The frame of the
    paper's Table 2 velocities (docs/REFERENCES.md, "Paper scenarios": the paper's H-PGM end matches our
    Cramer-Rao bound in this frame within ~13 % on all six axes, not in the inertial one).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from hpgm_ros.astro.frames import Site, eci_to_enu_matrix, site_state_eci
from hpgm_ros.astro.protocols import Frames
from hpgm_ros.filters.mixture import GaussianMixture, cholesky_correlation, gaussian_entropy

__all__ = [
    "NEES_999_6DOF",
    "los_rotation_6",
    "entropy",
    "moment_matched",
    "std_inertial",
    "enu_rotation_6",
    "enu_fixed_jacobian_6",
    "rotate_covariance",
    "std_enu",
    "nees",
    "truth_hpd",
    "n_components",
    "is_consistent",
    "step_metrics",
    "StepMetrics",
]

#: 99.9 % quantile of chi-square with 6 degrees of freedom (= 22.458): NEES consistency gate.
NEES_999_6DOF = float(chi2.ppf(0.999, 6))

#: Default number of posterior samples for Monte Carlo entropy and HPD.
DEFAULT_SAMPLES = 20000


def _check_mixture(mixture: GaussianMixture) -> None:
    if not isinstance(mixture, GaussianMixture):
        raise ValueError(f"expected a GaussianMixture, got {type(mixture).__name__}")


def _check_rng(rng) -> None:
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator (use a separate one from the filter's)")


def _state(x, d: int, name: str) -> np.ndarray:
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.shape != (d,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be a finite ({d},) state, got shape {np.shape(x)}")
    return x


# --------------------------------------------------------------------------------------------
def entropy(mixture: GaussianMixture, rng: np.random.Generator | None = None, n_samples: int = DEFAULT_SAMPLES,
            samples: np.ndarray | None = None) -> float:
    """Shannon entropy of the posterior, nats.

    One component: the closed form ``0.5 log det(2 pi e P)`` (paper Eq. 27, as the paper does
    for UKF/EnKF estimates).  Several components: paper Eq. 28,
    ``H ~ -(1/N) sum_i log p(x_i)`` over ``x_i`` drawn from the mixture with ``rng`` (or over
    the given ``samples``).

    Parameters
    ----------
    mixture : GaussianMixture over ECI km, km/s (d = 6)
    rng : numpy.random.Generator, needed for K > 1 unless ``samples`` is given.
    n_samples : number of draws (K > 1).
    samples : (N, d) points to average over instead (must be draws from ``mixture``).

    Returns
    -------
    float
        Entropy in nats of the density over (km^3 (km/s)^3).
    """
    _check_mixture(mixture)
    if mixture.n_components == 1:
        return float(gaussian_entropy(mixture.covs[0]))
    if samples is None:
        _check_rng(rng)
        if n_samples < 2:
            raise ValueError(f"n_samples must be >= 2, got {n_samples}")
    return float(mixture.entropy_mc(rng, n=int(n_samples), samples=samples))


def moment_matched(mixture: GaussianMixture) -> tuple[np.ndarray, np.ndarray]:
    """Mean (6,) and covariance (6, 6) of the mixture (ECI km, km/s)."""
    _check_mixture(mixture)
    return mixture.moment_match()


def std_inertial(mixture: GaussianMixture) -> np.ndarray:
    """(6,) standard deviations of the moment-matched covariance, ECI axes, km and km/s."""
    _, P = moment_matched(mixture)
    return np.sqrt(np.diag(P))


def enu_rotation_6(site: Site, t_s: float, model: Frames) -> np.ndarray:
    """(6, 6) ``blockdiag(C, C)`` with ``C`` the ECI -> site ENU rotation at ``t_s``.

    Position and inertial velocity are rotated alike (module docstring).
    """
    C = np.asarray(eci_to_enu_matrix(site, float(t_s), model), dtype=float).reshape(3, 3)
    T = np.zeros((6, 6))
    T[:3, :3] = C
    T[3:, 3:] = C
    return T


def los_rotation_6(site: Site, t_s: float, model: Frames, position_eci: np.ndarray) -> np.ndarray:
    """(6, 6) ``blockdiag(L, L)``: ECI -> line-of-sight axes of ``position_eci`` (km) seen from the site.

    Rows of ``L``: along the line of sight (site -> object), across it horizontally
    (``Up x u`` normalised: the azimuth direction) and across it in elevation (``u x e_az``).
    Position and inertial velocity are rotated alike, as in :func:`enu_rotation_6`.
    """
    C = np.asarray(eci_to_enu_matrix(site, float(t_s), model), dtype=float).reshape(3, 3)
    rel = C @ (np.asarray(position_eci, dtype=float)[:3] - site_state_eci(site, float(t_s), model)[:3])
    u = rel / np.linalg.norm(rel)
    e_az = np.array([-u[1], u[0], 0.0])
    e_az /= np.linalg.norm(e_az)
    L = np.stack([u, e_az, np.cross(u, e_az)]) @ C
    T = np.zeros((6, 6))
    T[:3, :3] = L
    T[3:, 3:] = L
    return T


def enu_fixed_jacobian_6(site: Site, t_s: float, model: Frames) -> np.ndarray:
    """(6, 6) ``J``: ECI state -> Earth-fixed topocentric state in the site's ENU axes at ``t_s``.

    ``[C r; C (v - w_E x r)]`` with ``C`` the ECI -> ENU rotation and ``w_E`` the Earth's
    rotation about the ECI z axis (:func:`hpgm_ros.astro.frames.eci_to_ecef`); linear, so the
    site's offset (which does not change a covariance) is left out.  km and km/s.
    """
    C = np.asarray(eci_to_enu_matrix(site, float(t_s), model), dtype=float).reshape(3, 3)
    w = float(model.constants.earth_rotation_rad_s)
    W = np.array([[0.0, -w, 0.0], [w, 0.0, 0.0], [0.0, 0.0, 0.0]])   # W r = w_E x r
    J = np.zeros((6, 6))
    J[:3, :3] = C
    J[3:, 3:] = C
    J[3:, :3] = -C @ W
    return J


def rotate_covariance(P: np.ndarray, T: np.ndarray) -> np.ndarray:
    """``T P T^T`` symmetrised; P (6, 6) or (M, 6, 6), T (6, 6) or (M, 6, 6)."""
    P = np.asarray(P, dtype=float)
    T = np.asarray(T, dtype=float)
    Q = T @ P @ np.swapaxes(T, -1, -2)
    return 0.5 * (Q + np.swapaxes(Q, -1, -2))


def std_enu(mixture: GaussianMixture, site: Site, t_s: float, model: Frames) -> np.ndarray:
    """(6,) standard deviations in the site's ENU axes at ``t_s``: E, N, U (km), vE, vN, vU (km/s).

    The velocity is the inertial velocity resolved along E, N, U (module docstring).
    """
    _, P = moment_matched(mixture)
    return np.sqrt(np.diag(rotate_covariance(P, enu_rotation_6(site, t_s, model))))


def _mahalanobis2(e: np.ndarray, P: np.ndarray) -> float:
    """``e^T P^-1 e`` through the correlation-scaled Cholesky factor (thin pencils are fine)."""
    L, ok, _, _ = cholesky_correlation(P)
    if not ok[0]:
        raise ValueError("covariance is not positive definite; NEES undefined")
    y = np.linalg.solve(L[0], e)   # L lower triangular; 6x6, generic solve is accurate enough
    return float(y @ y)


def nees(mixture: GaussianMixture, truth_eci: np.ndarray) -> float:
    """Normalised estimation error squared of the truth under the moment-matched Gaussian.

    ``(x_true - m)^T P^-1 (x_true - m)``; chi-square with 6 degrees of freedom for a consistent
    Gaussian estimate (``NEES_999_6DOF`` = 22.46 is its 99.9 % gate).
    """
    _check_mixture(mixture)
    m, P = mixture.moment_match()
    return _mahalanobis2(_state(truth_eci, mixture.dim, "truth_eci") - m, P)


def truth_hpd(mixture: GaussianMixture, truth_eci: np.ndarray, rng: np.random.Generator | None = None,
              n_samples: int = DEFAULT_SAMPLES, samples: np.ndarray | None = None) -> float:
    """Highest-posterior-density level of the truth: ``P_{x ~ p}[p(x) > p(x_true)]``.

    The fraction of posterior samples whose mixture density exceeds the density at the truth.
    It is uniform on [0, 1] over runs of a consistent filter, 0 when the truth sits at the mode,
    and near 1 when the truth lies in the tails (custody lost).  For one Gaussian it equals the
    chi-square(6) CDF of the truth's Mahalanobis distance, and that exact value is returned (the
    samples are not used): a Monte Carlo estimate from 20,000 draws scatters by ~2e-4 at the 0.999
    gate, enough to call a truth at NEES 22.38 (exact level 0.99897) inconsistent.

    Parameters
    ----------
    mixture : GaussianMixture (ECI km, km/s)
    truth_eci : (6,) true state
    rng, n_samples : draws from the mixture (when ``samples`` is None)
    samples : (N, 6) draws from ``mixture`` to reuse (e.g. those of :func:`entropy`)
    """
    _check_mixture(mixture)
    x = _state(truth_eci, mixture.dim, "truth_eci")
    if samples is None:
        _check_rng(rng)
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
    if mixture.n_components == 1:
        return float(chi2.cdf(_mahalanobis2(x - mixture.means[0], mixture.covs[0]), mixture.dim))
    if samples is None:
        assert rng is not None  # _check_rng above
        samples = mixture.sample(int(n_samples), rng)
    lp = mixture.logpdf(samples)
    return float(np.mean(lp > mixture.logpdf(x)))


def n_components(mixture: GaussianMixture | None) -> int:
    """Number of mixture components (0 when there is no estimate yet)."""
    return 0 if mixture is None else int(mixture.n_components)


def is_consistent(nees_value: float | None, hpd_value: float | None, *, nees_gate: float = 22.46,
                  hpd_gate: float = 0.999) -> bool:
    """True when the truth passes both gates: NEES <= 22.46 (the chi-square(6) 99.9 % quantile,
    ``NEES_999_6DOF`` = 22.458, as rounded in the acceptance criterion) and HPD <= 0.999.
    None (no estimate) -> False."""
    if nees_value is None or hpd_value is None:
        return False
    return bool(nees_value <= nees_gate and hpd_value <= hpd_gate)


@dataclass(frozen=True)
class StepMetrics:
    """The metrics of one posterior (:func:`step_metrics`), as data: arrays, NaN where unknown.

    Attributes
    ----------
    n_components : mixture components.
    entropy : nats (NaN if not finite); ``entropy_method`` "closed-form" (one component) or
        "monte-carlo" (paper Eq. 28).
    std_inertial, std_enu : (6,) standard deviations, ECI axes / site ENU axes (km, km/s).
    std_enu_fixed : (6,) the same in the Earth-fixed topocentric frame (velocity v - w x r, ENU axes).
    std_los : (6,) along / across (azimuth, elevation) the line of sight to the mean
        (:func:`los_rotation_6`), position then inertial velocity.
    nees, truth_hpd : of the truth (NaN without a truth, or not finite).
    error_inertial, error_enu : (6,) mean - truth, ECI / ENU (NaN without a truth).
    has_truth : a truth was given.
    error : why the metrics could not be computed ("" = they were; then every number is NaN).
    """

    n_components: int
    entropy: float
    entropy_method: str
    std_inertial: np.ndarray
    std_enu: np.ndarray
    std_enu_fixed: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    std_los: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    nees: float = math.nan
    truth_hpd: float = math.nan
    error_inertial: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    error_enu: np.ndarray = field(default_factory=lambda: np.full(6, np.nan))
    has_truth: bool = False
    error: str = ""

    @classmethod
    def unavailable(cls, mixture: GaussianMixture | None, error: str) -> "StepMetrics":
        """All NaN, with ``error`` saying why (a degenerate covariance, ...)."""
        nan6 = np.full(6, np.nan)
        return cls(n_components(mixture), math.nan, "", nan6, nan6.copy(), error=error)

    def as_json(self) -> dict:
        """The JSON-ready dict of the ``experiment`` contract: floats and lists, None where undefined.

        Keys: ``n_components``, ``entropy``, ``entropy_method``, ``std_inertial`` (6), ``std_enu``
        (6), ``std_enu_fixed`` (6), ``std_los`` (6), ``nees``, ``truth_hpd``, ``error_inertial`` (6),
        ``error_enu`` (6); the truth-based ones are None without a truth (and ``entropy``/``nees``/``truth_hpd`` when not finite).
        """
        def num(v: float):
            return float(v) if math.isfinite(v) else None

        return {
            "n_components": int(self.n_components),
            "entropy": num(self.entropy),
            "entropy_method": self.entropy_method,
            "std_inertial": [float(v) for v in self.std_inertial],
            "std_enu": [float(v) for v in self.std_enu],
            "std_enu_fixed": [float(v) for v in self.std_enu_fixed],
            "std_los": [float(v) for v in self.std_los],
            "nees": num(self.nees) if self.has_truth else None,
            "truth_hpd": num(self.truth_hpd) if self.has_truth else None,
            "error_inertial": [float(v) for v in self.error_inertial] if self.has_truth else None,
            "error_enu": [float(v) for v in self.error_enu] if self.has_truth else None,
        }


def step_metrics(mixture: GaussianMixture, t_s: float, site: Site, model: Frames,
                 rng: np.random.Generator, truth_eci: np.ndarray | None = None,
                 n_samples: int = DEFAULT_SAMPLES) -> StepMetrics:
    """All metrics of one posterior (:class:`StepMetrics`; ``.as_json()`` for the JSON form).

    One set of ``n_samples`` draws from ``rng`` serves the entropy and the HPD; pass a generator
    separate from the filter's.  ``truth_eci`` (6,) ECI km, km/s, or None (the truth-based
    fields stay NaN).  ``std_enu_fixed``: the Earth-fixed topocentric sigmas (velocity v - w x r
    in the ENU axes, the frame of the paper's Table 2).  Raises ValueError for a covariance that
    is not positive definite.
    """
    _check_mixture(mixture)
    _check_rng(rng)
    samples = mixture.sample(int(n_samples), rng)
    m, P = mixture.moment_match()
    T = enu_rotation_6(site, t_s, model)
    P_enu = rotate_covariance(P, T)
    ent = entropy(mixture, samples=samples)
    out = dict(n_components=int(mixture.n_components), entropy=ent if math.isfinite(ent) else math.nan,
               entropy_method="closed-form" if mixture.n_components == 1 else "monte-carlo",
               std_inertial=np.sqrt(np.diag(P)), std_enu=np.sqrt(np.diag(P_enu)),
               std_enu_fixed=np.sqrt(np.clip(np.diag(rotate_covariance(P, enu_fixed_jacobian_6(site, t_s, model))),
                                             0.0, None)),
               std_los=np.sqrt(np.clip(np.diag(rotate_covariance(P, los_rotation_6(site, t_s, model, m))), 0.0, None)))
    if truth_eci is not None:
        x = _state(truth_eci, mixture.dim, "truth_eci")
        e = m - x
        out.update(nees=_mahalanobis2(-e, P), truth_hpd=truth_hpd(mixture, x, samples=samples),
                   error_inertial=e, error_enu=T @ e, has_truth=True)
    return StepMetrics(**out)
