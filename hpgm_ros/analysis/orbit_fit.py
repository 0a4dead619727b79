"""Batch orbit determination over a whole arc: differential correction with outlier rejection.

What a filter run ends with is a posterior at its last update; an orbit-determination program
(Find_Orb, Orekit's batch least squares) ends with the state that fits *every* observation of the
arc, its covariance and the residuals of each observation. :func:`fit_orbit` does that from the
filter's final posterior:

1. **Differential correction.** Levenberg-Marquardt (Gauss-Newton with Marquardt's diagonal
   damping) of the state at the fit epoch ``t_s`` (the last observation of the arc) over all used
   observations, each residual's Jacobian ``H_j Phi(t_j, t_s)`` from the dynamics' own
   state-transition matrix: :func:`hpgm_ros.filters.refine.fit_history`, the same fit the
   ``hpgm-refine`` filter runs (started from every component mean of the filter's final mixture;
   the lowest chi2 wins). A trial state that is unphysical (escaped beyond 1e7 km, faster than
   light allows, not finite) is a rejected step there, not an exception.
2. **Outliers, with re-admission.** After each fit every observation's normalised residual
   ``d2_j = |(z_j - h_j) / sigma_j|^2`` (two angles) is tested against the chi-square(2) quantile of
   ``outlier_probability`` (0.9995: d2 > 15.2 is an outlier; the threshold is multiplied by
   ``median(d2) / (2 ln 2)`` of the used observations when that exceeds 1, so that a fit pulled by
   gross outliers rejects those first instead of every observation); a rejected one is re-admitted
   when its d2 falls below the ``readmit_probability`` quantile (0.99: 9.21; the gap between the
   two keeps the set from oscillating). Fit and test alternate until the set is stable (at most
   ``max_passes``), as orbit-determination programs do. ``d2`` uses the plain measurement sigma
   (not ``R -/+ H P H^T``): with the covariances of an arc of tens of observations the difference is
   small, and it is what Find_Orb's and the MPC's residual tests use.
3. **Weights.** Each observation's sigma is its own (``AnglesMeasurement.sigma_rad``); a timing
   uncertainty ``sigma_time_s`` (from the file: ADES ``rmsTime``, or the number of decimals of an
   MPC date) adds ``(rate * sigma_time_s)^2`` to each angle's variance, the rate being the
   predicted angular rate of that angle at the current estimate (independent per angle: the
   measurement noise of the models is diagonal; the true timing error is correlated along the
   motion).
4. **Area-to-mass ratio** (``estimate_amr``): a 7th parameter. The state is fitted at a fixed AMR
   (step 1), then one Gauss-Newton step of all 7 parameters is taken on the 7x7 normal matrix,
   whose AMR column ``d h_j / d AMR`` is a central finite difference of the residuals (the
   dynamics with another AMR: ``with_area_to_mass``); repeated until the AMR step is below 1% of
   its sigma. The minimum of this alternation is the joint minimum (the profile chi2's Newton step
   is the Schur complement of the 7x7 normal matrix, i.e. the joint step's AMR component).
5. **Covariance.** ``A^-1`` with ``A = J^T J`` of the whitened residuals at the solution: the
   formal (unscaled) covariance of the assumed sigmas. It is not scaled by chi2/dof: an honest
   covariance needs honest sigmas, which the chi-square test below checks (scaled-up sigmas would
   hide a model error, scaled-down ones would claim more than the data hold; ``chi2_per_dof`` is
   reported). With ``estimate_amr`` the state block is the marginal covariance (AMR uncertainty
   included).
6. **Consider parameters** (Tapley, Schutz and Born, *Statistical Orbit Determination*, 2004,
   section 6.3: consider covariance analysis). A force the dynamics omit still moves the object: a
   fit that ignores it can fit the residuals well and still be off by more than ``A^-1`` says (a
   point-mass fit of 3 nights of an object with J2 and SRP: chi2/dof 0.77, the truth's NEES 32.6).
   So the covariance carries the uncertainty of each force-model parameter the fit neither
   estimates nor was told: the area-to-mass ratio when not estimated (1-sigma
   ``consider_amr_sigma`` 0.03 m^2/kg about the value used: rocket bodies and spacecraft lie at
   0.005-0.03; ``track`` sets it to 0 for a given ``--amr``), and Earth's J2 when the dynamics omit it
   (1-sigma the whole J2 term). With ``c`` = d h / d p of the whitened predictions (a difference
   of the residuals with the parameter moved), the estimate moves by ``S dp``, ``S = A^-1 G^T c``
   (``G`` the fitted parameters' Jacobian), and ``cov = A^-1 + sigma_p^2 S S^T``; a prediction's
   covariance adds ``sigma_p^2 d d^T``, ``d = G_k S - dz_k/dp`` (the parameter acts through the
   estimate and directly through the dynamics). The chi-square test and the linearity check use
   the formal ``A^-1``; ``OrbitFit.cov_formal`` keeps it.

The fit's own checks (``problems``; :attr:`OrbitFit.ok` is True only without any):

* ``not converged``: the Levenberg-Marquardt iterations did not converge;
* ``chi2``: the used residuals' chi2 exceeds the chi-square(dof) quantile of ``fit_probability``
  (0.999; dof = 2 x used - parameters): the residuals are far above the assumed sigmas, so the
  dynamics or the sigmas are wrong, and the covariance would be too small;
* ``outliers``: more than ``max_outlier_fraction`` (20%) of the observations rejected (a fit that
  only fits by discarding its data);
* ``covariance``: ``A`` is singular or not positive definite;
* (not a problem but a ``warnings`` entry: 3 observations or fewer leave no degree of freedom for
  the residual test; 2 or fewer make the normal matrix singular, which is the ``covariance``
  problem).

Besides, :attr:`OrbitFit.linear` says whether the chi2 surface is quadratic at the covariance's
own 3-sigma points (``x* +- 3 L e_i``, ``A^-1 = L L^T``: the exact chi2 must rise by 9 within 30%),
i.e. whether the Gaussian ``N(x*, A^-1)`` describes the uncertainty (the NEES-type self check of
the estimate without a truth). A short arc fails it without being a failed fit (the residuals can
be fine while the range along the line of sight is still curved): ``track`` then keeps the
filter's mixture posterior as the final estimate.

Pure numpy/scipy; the caller (``track``) supplies the filter's dynamics and measurement models.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.astro.propagation import EphemerisModel, propagate_eci
from hpgm_ros.filters.refine import RefineConfig, fit_history, history_residuals
from hpgm_ros.sensors.measurement import AnglesMeasurement

__all__ = ["OrbitFitConfig", "OrbitFit", "fit_orbit", "with_area_to_mass", "predict_angles", "angle_rates",
           "effective_sigmas", "arc_of", "residuals_of", "DEFAULT_AMR_START_M2_KG", "osculating_elements",
           "elements_with_sigmas", "GM_EARTH_KM3_S2",
           "consider_models", "consider_share"]

#: Median of the chi-square(2) distribution, 2 ln 2.
_CHI2_2_MEDIAN = 2.0 * math.log(2.0)
#: Where the AMR estimate starts, m^2/kg (a rocket body or a small spacecraft: 0.005-0.03).
DEFAULT_AMR_START_M2_KG = 0.01


@dataclass(frozen=True)
class OrbitFitConfig:
    """Settings of :func:`fit_orbit` (module docstring).

    Attributes
    ----------
    max_iterations : Levenberg-Marquardt iterations per fit.
    outlier_probability : chi-square(2) quantile above which an observation is an outlier.
    readmit_probability : chi-square(2) quantile below which a rejected observation is re-admitted.
    max_passes : fit / outlier-test alternations at most.
    fit_probability : chi-square(dof) quantile of the whole fit's residual test.
    max_outlier_fraction : more outliers than this share of the arc is a failed fit.
    linearity_scale, linearity_tol : the quadratic-surface check at ``x* +- c L e_i``: rise c^2 within
        ``linearity_tol`` relative.
    amr_max_iterations : 7-parameter Gauss-Newton steps at most (``estimate_amr``).
    amr_rel_step, amr_min_step : finite-difference step of the AMR column, relative / absolute m^2/kg.
    consider_amr_sigma : m^2/kg, the 1-sigma of an area-to-mass ratio the fit does not estimate, as a
        consider parameter (module docstring, step 6; 0 = none); ``fit_orbit(consider_amr_sigma=...)``
        overrides it (``track`` passes 0 with a given ``--amr``).
    consider_j2 : dynamics without Earth's J2 consider it (1-sigma = the whole J2 term).
    """

    max_iterations: int = 60
    outlier_probability: float = 0.9995
    readmit_probability: float = 0.99
    max_passes: int = 10
    fit_probability: float = 0.999
    max_outlier_fraction: float = 0.2
    linearity_scale: float = 3.0
    linearity_tol: float = 0.3
    amr_max_iterations: int = 12
    amr_rel_step: float = 0.1
    amr_min_step: float = 2e-3
    consider_amr_sigma: float = 0.03
    consider_j2: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.readmit_probability <= self.outlier_probability < 1.0:
            raise ValueError("need 0 < readmit_probability <= outlier_probability < 1")
        if not 0.0 < self.fit_probability < 1.0 or not 0.0 <= self.max_outlier_fraction < 1.0:
            raise ValueError("fit_probability must lie in (0, 1) and max_outlier_fraction in [0, 1)")
        if self.max_iterations < 1 or self.max_passes < 1 or self.amr_max_iterations < 1:
            raise ValueError("max_iterations, max_passes and amr_max_iterations must be >= 1")


@dataclass(frozen=True)
class OrbitFit:
    """The outcome of :func:`fit_orbit`.

    ``state`` (6,) km, km/s at ``t_s`` (the frame's seconds), ``cov`` (6, 6) its covariance (km^2,
    km^2/s, km^2/s^2; marginal over the AMR when estimated), ``cov_full`` (n, n) with the AMR last
    when estimated; ``amr`` / ``amr_sigma`` m^2/kg (None unless estimated; ``amr`` is the value the
    fit used when given). Per observation (the order of the input): ``used`` (M,), ``reason``
    (M,) ("" used, "outlier", "excluded"), ``residual_rad`` (M, 2) wrapped ``z - h`` (NaN where the
    propagation failed), ``sigma_rad`` (M, 2) the effective sigmas, ``d2`` (M,). ``chi2`` of the
    used residuals, ``dof``, ``threshold`` (chi-square quantile), ``converged``, ``passes``,
    ``iterations``, ``problems`` (the failed checks, module docstring), ``linear`` (the chi2 surface
    is quadratic at the covariance's sigma points: ``N(state, cov)`` describes the uncertainty;
    evaluated only when there is no problem). ``cov`` and ``cov_full`` include the consider
    parameters (``consider``: one :class:`Consider` each); ``cov_formal`` (6, 6) is the state block of
    ``A^-1`` alone."""

    state: np.ndarray
    cov: np.ndarray
    cov_full: np.ndarray
    t_s: float
    used: np.ndarray
    reason: list
    residual_rad: np.ndarray
    sigma_rad: np.ndarray
    d2: np.ndarray
    chi2: float
    dof: int
    threshold: float
    converged: bool
    passes: int
    iterations: int
    amr: float | None = None
    amr_sigma: float | None = None
    estimate_amr: bool = False
    problems: list = field(default_factory=list)
    dynamics: object = None
    linear: bool = False
    warnings: list = field(default_factory=list)
    cov_formal: np.ndarray | None = None
    consider: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def n_used(self) -> int:
        return int(np.count_nonzero(self.used))

    @property
    def n_outliers(self) -> int:
        return int(sum(r == "outlier" for r in self.reason))

    @property
    def chi2_per_dof(self) -> float:
        return float(self.chi2 / self.dof) if self.dof > 0 else math.nan


def with_area_to_mass(dynamics, amr_m2_kg: float):
    """The same dynamics with another cannonball area-to-mass ratio (m^2/kg).

    ``dynamics.with_area_to_mass`` where the dynamics has it; else a new
    :class:`~hpgm_ros.astro.propagation.EphemerisModel` of the same epoch, J2 flag and ephemeris
    (reflectivity Cr = 1). ValueError for dynamics without solar radiation pressure (the CR3BP)."""
    f = getattr(dynamics, "with_area_to_mass", None)
    if f is not None:
        return f(float(amr_m2_kg))
    if isinstance(dynamics, EphemerisModel):
        return EphemerisModel(dynamics.epoch_jd_tdb, j2=bool(getattr(dynamics.rhs, "j2", False)),
                              area_to_mass_m2_kg=float(amr_m2_kg), ephemeris=dynamics.rhs.ephemeris)
    raise ValueError(f"the {getattr(dynamics, 'name', type(dynamics).__name__)} dynamics have no solar radiation "
                     "pressure: an area-to-mass ratio needs the ephemeris dynamics (frames iers)")


# ------------------------------------------------------------------------------------------ helpers
def _chi2(r: np.ndarray) -> np.ndarray:
    return np.einsum("si,si->s", r, r)


def angle_rates(state: np.ndarray, t_s: float, history, sensor, *, dynamics, model_for, rtol: float,
                atol: float, dt_s: float = 1.0) -> np.ndarray:
    """Predicted rates (M, 2) rad/s of both angles of every observation in ``history`` (ascending,
    the last <= ``t_s``) for the state (6,) at ``t_s``: a finite difference over ``dt_s`` of the
    predicted angles (the object's motion and the site's)."""
    ref = [replace(m, z=np.zeros(2), sigma_rad=np.ones(2)) for m in history]
    later = [replace(m, t_s=m.t_s - dt_s) for m in ref]   # earlier epochs: stays ascending and <= t_s
    kw = dict(rtol=rtol, atol=atol, jacobian=False, dynamics=dynamics, model_for=model_for)
    r0, _, _ = history_residuals(state[None], t_s, ref, sensor, **kw)
    r1, _, _ = history_residuals(state[None], t_s, later, sensor, **kw)
    d = np.angle(np.exp(1j * (r1[0] - r0[0]).reshape(-1, 2)))   # -h(t - dt) + h(t), wrapped
    return d / dt_s


def effective_sigmas(state, t_s, history, sensor, sigma_time_s, **kw) -> np.ndarray:
    """Sigmas (M, 2) rad of the observations with their timing uncertainty folded in (module
    docstring, step 3); the observations' own sigmas where ``sigma_time_s`` is None or all 0."""
    base = np.array([m.sigma_rad for m in history], dtype=float).reshape(-1, 2)
    if sigma_time_s is None or not np.any(np.asarray(sigma_time_s) > 0):
        return base
    st = np.asarray(sigma_time_s, dtype=float).reshape(-1)
    rates = angle_rates(np.asarray(state, float), t_s, history, sensor, **kw)
    rates = np.where(np.isfinite(rates), rates, 0.0)
    return np.sqrt(base**2 + (rates * st[:, None]) ** 2)


def _with_sigmas(history, sig: np.ndarray) -> list:
    return [replace(m, sigma_rad=np.asarray(s, dtype=float)) for m, s in zip(history, sig, strict=True)]


def residuals_of(state, t_s: float, measurements, sensor, *, dynamics, model_for, rtol: float, atol: float):
    """Wrapped residuals z - h (M, 2) rad of ``measurements`` (ascending) for one state (6,) at ``t_s``
    (any epoch; NaN rows where the propagation failed)."""
    out, _ = _residuals_rad(state, t_s, list(measurements), sensor, dynamics=dynamics, model_for=model_for,
                            rtol=rtol, atol=atol)
    return out


def _residuals_rad(state, t_s, history, sensor, *, split: int = 0, **kw):
    """Wrapped residuals z - h (M, 2) rad of ``history`` for one state, and whether the fitted part
    propagated. The observations before index ``split`` (earlier arcs) are evaluated separately:
    a propagation that fails across a long gap leaves only theirs NaN."""
    unit = [replace(m, sigma_rad=np.ones(2)) for m in history]
    out = np.full((len(unit), 2), np.nan)
    x = np.asarray(state, float)[None]
    r, _, ok = history_residuals(x, t_s, unit[split:], sensor, jacobian=False, **kw)
    if ok[0]:
        out[split:] = r[0].reshape(-1, 2)
    if split > 0:
        r0, _, ok0 = history_residuals(x, t_s, unit[:split], sensor, jacobian=False, **kw)
        if ok0[0]:
            out[:split] = r0[0].reshape(-1, 2)
    return out, bool(ok[0])


def _amr_column(x, t_s, hist, sensor, dynamics, amr, cfg: OrbitFitConfig, hr) -> np.ndarray | None:
    """d h / d AMR / sigma (2M,) by a central (forward at AMR ~ 0) difference of the residuals."""
    h = max(cfg.amr_rel_step * abs(amr), cfg.amr_min_step)
    lo = amr - h if amr - h >= 0.0 else amr
    hi = amr + h
    rs = []
    for a in (lo, hi):
        r, _, ok = history_residuals(x[None], t_s, hist, sensor, jacobian=False,
                                     dynamics=with_area_to_mass(dynamics, a), **hr)
        if not ok[0]:
            return None
        rs.append(r[0])
    return -(rs[1] - rs[0]) / (hi - lo)


@dataclass(frozen=True)
class Consider:
    """A force-model parameter the fit does not estimate but whose uncertainty it carries (module
    docstring, step 6): ``name`` ("area_to_mass_m2_kg" or "j2"), ``sigma`` (its 1-sigma: m^2/kg, or
    1 = the whole J2 term), ``sensitivity`` (n,) d(estimate)/d(parameter) of the fit, ``dynamics``
    (the fit's dynamics with the parameter moved by ``step``) and ``step``."""

    name: str
    sigma: float
    sensitivity: np.ndarray
    dynamics: object
    step: float

    def as_dict(self) -> dict:
        return {"name": self.name, "sigma": float(self.sigma),
                "units": "m^2/kg" if self.name == "area_to_mass_m2_kg" else "the whole J2 term"}


def _consider_models(dyn, amr, cfg: OrbitFitConfig, amr_sigma: float, estimate_amr: bool) -> list:
    """(name, sigma, dynamics moved by step, step) of every consider parameter of ``dyn``: the AMR
    when not estimated (dynamics with SRP), J2 when the dynamics omit it (ephemeris dynamics only)."""
    out: list = []
    if not isinstance(dyn, EphemerisModel) and getattr(dyn, "with_area_to_mass", None) is None:
        return out
    if amr_sigma > 0 and not estimate_amr:
        a = float(amr or 0.0)
        h = max(cfg.amr_rel_step * abs(a), cfg.amr_min_step)
        out.append(("area_to_mass_m2_kg", float(amr_sigma), with_area_to_mass(dyn, a + h), h))
    rhs = getattr(dyn, "rhs", None)
    if cfg.consider_j2 and rhs is not None and hasattr(dyn, "with_zonal_degrees") and 2 not in rhs.zonal_degrees:
        out.append(("j2", 1.0, dyn.with_zonal_degrees(tuple(rhs.zonal_degrees) + (2,)), 1.0))
    return out


def consider_models(dynamics, *, amr: float | None, amr_sigma: float,
                    config: OrbitFitConfig = OrbitFitConfig()) -> list:
    """The consider parameters of an estimator that ran ``dynamics`` with the AMR ``amr`` (m^2/kg,
    None = 0) and estimated none of them (a filter): ``(name, sigma, moved dynamics, step)`` each,
    as the batch fit's (module docstring, step 6): the AMR with 1-sigma ``amr_sigma`` (0 = none, a
    given AMR), J2 when ``dynamics`` omit it. Empty for dynamics without these forces (the CR3BP)."""
    return _consider_models(dynamics, amr, config, float(amr_sigma), False)


def consider_share(mean, cov, t_s: float, history, sensor, *, dynamics, model_for, rtol: float, atol: float,
                   models) -> np.ndarray | None:
    """The consider parameters' share (6, 6) km, km/s of the covariance ``cov`` of an estimate ``mean``
    (6,) at ``t_s`` made from the observations ``history`` (AnglesMeasurement, ascending, the last <=
    ``t_s``, with the sigmas the estimator used) under ``dynamics``: ``sum sigma^2 S S^T``,
    ``S = cov G^T c`` (``G`` = d h / d x(t_s) of the whitened predictions through the STM, ``c`` = d h
    / d p of them, a difference with the moved dynamics of ``models``, :func:`consider_models`).

    For a linear estimator with a prior that does not depend on the parameter (a Kalman filter, or
    the batch fit with ``cov = A^-1``), data made with the parameter off by ``dp`` move the estimate at
    ``t_s`` by ``S dp`` while the object's state at ``t_s`` is the reference, so the error gains
    ``S dp`` (Tapley, Schutz and Born 2004, section 6.3, the consider covariance of a sequential
    estimator). ``cov^-1 = Lambda_0 + G^T G`` there (``Lambda_0`` the prior's information); a
    covariance wider than the data allow along some direction (process noise, an inflated or
    non-Gaussian posterior: ``cov^-1 - G^T G`` not positive semi-definite) has discounted its data
    there, and ``cov G^T c`` would answer as if it had not (measured: 1e5 km on a real arc once the
    model-adequacy monitor added process noise); so ``S = (G^T G + [cov^-1 - G^T G]_+)^-1 G^T c``,
    the implied prior information clipped at zero: ``cov G^T c`` exactly when ``cov`` is a linear
    estimator's, never more than the batch fit's response along a direction the filter claims to
    know less than the data say (the computation in the basis scaled by ``sqrt(diag(cov))``).
    Zeros without models; None when a propagation through the history fails."""
    out = np.zeros((6, 6))
    hist = list(history)
    if not models or not hist:
        return out
    x = np.asarray(mean, dtype=float).reshape(1, 6)
    P = np.asarray(cov, dtype=float).reshape(6, 6)
    kw = dict(rtol=rtol, atol=atol, model_for=model_for)
    r0, J, ok = history_residuals(x, t_s, hist, sensor, dynamics=dynamics, **kw)
    if not ok[0] or not np.all(np.isfinite(J[0])):
        return None
    G = J[0]
    response = _sensitivity_map(P, G)
    if response is None:
        return None
    for _name, sigma, moved, step in models:
        r1, _, ok1 = history_residuals(x, t_s, hist, sensor, jacobian=False, dynamics=moved, **kw)
        if not ok1[0]:
            return None
        c = -(r1[0] - r0[0]) / step
        S = response @ c
        if not np.all(np.isfinite(S)):
            return None
        out += sigma**2 * np.outer(S, S)
    return out


def _sensitivity_map(P: np.ndarray, G: np.ndarray) -> np.ndarray | None:
    """``(G^T G + [P^-1 - G^T G]_+)^-1 G^T`` (6, 2M) (:func:`consider_share`), in the basis scaled by
    ``d = sqrt(diag(P))`` (the entries of ``P`` span ~20 orders of magnitude); None for a singular ``P``."""
    d = np.sqrt(np.clip(np.diag(P), 0.0, None))
    if not np.all(np.isfinite(d)) or np.any(d <= 0.0):
        return None
    Pn = P / np.outer(d, d)
    Gn = G * d[None, :]
    try:
        info = np.linalg.inv(0.5 * (Pn + Pn.T))
    except np.linalg.LinAlgError:
        return None
    data = Gn.T @ Gn
    w, V = np.linalg.eigh(0.5 * ((info - data) + (info - data).T))
    M = data + (V * np.clip(w, 0.0, None)) @ V.T
    try:
        Sn = np.linalg.solve(M, Gn.T)
    except np.linalg.LinAlgError:
        return None
    return d[:, None] * Sn


def _consider(x, t_s, hist, sensor, dyn, cov_full, amr, cfg, hr, amr_sigma, estimate_amr, amr_base) -> list:
    """The consider parameters' sensitivities ``S = A^-1 G^T c`` (``c`` = d h / d parameter of the
    whitened predictions, ``G`` the Jacobian of the fitted parameters): data made with the parameter
    off by ``dp`` move the estimate by ``S dp``."""
    models = _consider_models(dyn, amr, cfg, amr_sigma, estimate_amr)
    if not models:
        return []
    r0, J, ok = history_residuals(x[None], t_s, hist, sensor, dynamics=dyn, **hr)
    if not ok[0]:
        return []
    G = J[0]
    if estimate_amr:
        col = _amr_column(x, t_s, hist, sensor, amr_base, amr, cfg, hr)
        if col is None:
            return []
        G = np.concatenate([G, col[:, None]], axis=1)
    out = []
    for name, sigma, moved, step in models:
        r1, _, ok1 = history_residuals(x[None], t_s, hist, sensor, jacobian=False, dynamics=moved, **hr)
        if not ok1[0]:
            continue
        c = -(r1[0] - r0[0]) / step                              # d h / d parameter, whitened
        out.append(Consider(name, sigma, cov_full @ (G.T @ c), moved, step))
    return out


def _fit_state(starts, t_s, hist, sensor, dynamics, cfg: OrbitFitConfig, hr):
    """fit_history from every start; the lowest-chi2 solution: (x, cov, chi2, converged, iterations)."""
    rc = RefineConfig(max_iterations=cfg.max_iterations, max_iterations_undecided=cfg.max_iterations,
                      accept_probability=cfg.fit_probability)
    try:
        fit = fit_history(starts, t_s, hist, sensor, rc, dynamics=dynamics, **hr)
    except np.linalg.LinAlgError:     # a singular damped normal matrix: no fit from these starts
        return np.asarray(starts, float)[0].copy(), None, math.inf, False, 0
    chi2 = np.where(np.isfinite(fit.chi2), fit.chi2, np.inf)
    i = int(np.argmin(chi2))
    return fit.means[i].copy(), fit.covs[i].copy(), float(chi2[i]), bool(fit.converged[i]), int(fit.iterations)


def _fit_state_and_amr(starts, t_s, hist, sensor, dynamics, amr, cfg: OrbitFitConfig, hr):
    """Alternate the state fit at a fixed AMR and the 7-parameter Gauss-Newton step (module
    docstring, step 4). Returns (x, amr, cov7 | None, chi2, converged, iterations)."""
    a_next, x0, total, converged = float(amr), starts, 0, False
    x, a, chi2, cov7 = None, float(amr), math.inf, None
    for _ in range(cfg.amr_max_iterations):
        a = a_next
        dyn = with_area_to_mass(dynamics, a)
        x, cov6, chi2, conv, it = _fit_state(x0, t_s, hist, sensor, dyn, cfg, hr)
        total += it
        if cov6 is None:
            return x, a, None, chi2, False, total
        r, J, ok = history_residuals(x[None], t_s, hist, sensor, dynamics=dyn, **hr)
        col = _amr_column(x, t_s, hist, sensor, dynamics, a, cfg, hr) if ok[0] else None
        if col is None or not conv:
            return x, a, None, chi2, False, total
        G = np.concatenate([J[0], col[:, None]], axis=1)          # (2M, 7)
        try:
            cov7 = np.linalg.inv(G.T @ G)
        except np.linalg.LinAlgError:
            return x, a, None, chi2, False, total
        step = cov7 @ (G.T @ r[0])
        sig_a = math.sqrt(max(cov7[6, 6], 0.0))
        # converged: the AMR step is negligible, or the minimum lies at the physical bound AMR = 0
        if abs(step[6]) <= 0.01 * sig_a or (a == 0.0 and step[6] < 0.0):
            converged = True
            break
        a_next = max(a + float(step[6]), 0.0)
        x0 = (x + step[:6])[None]
    return x, a, cov7, chi2, converged, total


def _linear_enough(x, cov, chi2_min, t_s, hist, sensor, dynamics, cfg: OrbitFitConfig, hr) -> bool:
    """The chi2 rises by c^2 (within the tolerance) at the covariance's own sigma points."""
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    c = cfg.linearity_scale
    pts = x[None, :] + c * np.concatenate([L.T, -L.T], axis=0)        # (12, 6)
    r, _, ok = history_residuals(pts, t_s, hist, sensor, jacobian=False, dynamics=dynamics, **hr)
    rise = _chi2(r) - chi2_min
    return bool(np.all(ok) and np.all(np.abs(rise - c * c) <= cfg.linearity_tol * c * c))


# ------------------------------------------------------------------------------------------ the fit
def fit_orbit(starts: np.ndarray, t_s: float, measurements, sensor, *, dynamics, model_for, rtol: float,
              atol: float, sigma_time_s=None, eligible=None, amr: float | None = None, estimate_amr: bool = False,
              consider_amr_sigma: float | None = None, config: OrbitFitConfig = OrbitFitConfig()) -> OrbitFit:
    """Batch least squares over ``measurements`` (AnglesMeasurement, ascending ``t_s``, the last
    <= ``t_s``) from ``starts`` (S, 6) km, km/s at ``t_s`` (module docstring).

    ``dynamics``: the propagator model (with ``amr`` set when given: the caller builds it so);
    ``model_for(measurement)``: its measurement model (the filter's ``sensor_for``);
    ``sigma_time_s``: (M,) timing sigmas, s (None = 0); ``eligible``: (M,) bool, the observations
    the fit may use (the others get residuals and ``reason`` "excluded"); ``estimate_amr``: AMR
    as a 7th parameter, starting at ``amr`` (default :data:`DEFAULT_AMR_START_M2_KG`);
    ``consider_amr_sigma``: m^2/kg, the consider sigma of an AMR not estimated (None: the config's).
    """
    cfg = config
    ms = list(measurements)
    M = len(ms)
    if M == 0:
        raise ValueError("fit_orbit needs at least one observation")
    if any(b.t_s < a.t_s for a, b in zip(ms, ms[1:], strict=False)) or ms[-1].t_s > t_s:
        raise ValueError("fit_orbit needs measurements in ascending epoch order, the last <= t_s")
    hr = dict(rtol=rtol, atol=atol, model_for=model_for)
    elig = np.ones(M, bool) if eligible is None else np.asarray(eligible, bool).copy()
    st = None if sigma_time_s is None else np.asarray(sigma_time_s, float).reshape(M)
    n_par = 7 if estimate_amr else 6
    a = (DEFAULT_AMR_START_M2_KG if amr is None else float(amr)) if estimate_amr else amr
    starts = np.array(starts, dtype=float, ndmin=2)
    used = elig.copy()
    split = int(np.argmax(elig)) if elig.any() else 0      # observations before it: earlier arcs
    x, cov_full, chi2, converged, iterations, passes = starts[0].copy(), None, math.inf, False, 0, 0
    dyn = dynamics
    reject_d2 = float(chi2_dist.ppf(cfg.outlier_probability, 2))
    readmit_d2 = float(chi2_dist.ppf(cfg.readmit_probability, 2))
    sig = np.array([m.sigma_rad for m in ms], dtype=float).reshape(M, 2)
    d2 = np.full(M, np.nan)
    for _ in range(cfg.max_passes):
        passes += 1
        if np.count_nonzero(used) * 2 <= n_par:
            break
        idx = np.flatnonzero(used)
        if st is not None and np.any(st > 0):
            sig = effective_sigmas(starts[0] if cov_full is None else x, t_s, ms, sensor, st,
                                   dynamics=dyn, **hr)
        hist = _with_sigmas([ms[i] for i in idx], sig[idx])
        # a stale start (the filter's) for the first pass, the current solution for the next ones
        first = starts if cov_full is None else x[None]
        if estimate_amr:
            x, a, cov_full, chi2, converged, it = _fit_state_and_amr(first, t_s, hist, sensor, dynamics, a, cfg, hr)
            dyn = with_area_to_mass(dynamics, a)
        else:
            x, cov_full, chi2, converged, it = _fit_state(first, t_s, hist, sensor, dyn, cfg, hr)
        iterations += it
        if cov_full is None or not np.isfinite(chi2):
            break
        res, ok = _residuals_rad(x, t_s, ms, sensor, split=split, dynamics=dyn, **hr)
        if not ok:
            break
        d2 = np.sum((res / sig) ** 2, axis=1)
        # robust: a fit pulled by gross outliers inflates every residual, so the rejection threshold
        # scales with the used residuals' median d2 (its chi-square(2) value is 2 ln 2) when that is above 1
        med = float(np.median(d2[used])) if used.any() else 0.0
        scale = max(1.0, med / _CHI2_2_MEDIAN) if np.isfinite(med) else 1.0
        new = elig & np.where(used, d2 <= reject_d2 * scale, d2 <= readmit_d2)
        if np.count_nonzero(new) * 2 <= n_par + 1 or np.array_equal(new, used):
            break
        used = new
    amr_sigma = cfg.consider_amr_sigma if consider_amr_sigma is None else float(consider_amr_sigma)
    return _finish(x, cov_full, chi2, converged, passes, iterations, t_s, ms, sensor, dyn, hr, cfg, used, elig,
                   sig, n_par, a, estimate_amr, split, amr_sigma=amr_sigma, amr_base=dynamics)


def _finish(x, cov_full, chi2, converged, passes, iterations, t_s, ms, sensor, dyn, hr, cfg, used, elig, sig,
            n_par, amr, estimate_amr, split, *, amr_sigma: float = 0.0, amr_base=None) -> OrbitFit:
    problems = []
    res, _ = _residuals_rad(x, t_s, ms, sensor, split=split, dynamics=dyn, **hr)
    d2 = np.sum((res / sig) ** 2, axis=1)
    n_used = int(np.count_nonzero(used))
    dof = 2 * n_used - n_par
    threshold = float(chi2_dist.ppf(cfg.fit_probability, dof)) if dof > 0 else math.nan
    warnings = []
    if 2 * n_used <= n_par:
        warnings.append(f"not checkable: {n_used} observations leave {dof} degrees of freedom for {n_par} "
                        "parameters (no residual test)")
    if cov_full is None or not np.all(np.isfinite(cov_full)):
        problems.append("covariance: the normal matrix is singular (the arc does not determine the orbit)")
        cov_full = np.full((n_par, n_par), np.nan)
    elif np.linalg.eigvalsh(0.5 * (cov_full + cov_full.T))[0] <= 0.0:
        problems.append("covariance: not positive definite (the arc does not determine the orbit)")
    if not converged:
        problems.append("not converged: the least-squares iterations did not converge")
    if dof > 0 and not chi2 <= threshold:
        problems.append(f"chi2: {chi2:.1f} for {dof} degrees of freedom (chi2/dof {chi2 / dof:.2f}) is above the "
                        f"{cfg.fit_probability} quantile {threshold:.1f}: the residuals are far above the assumed "
                        "sigmas (wrong dynamics, wrong sigmas or wrong observations)")
    n_out = int(np.count_nonzero(elig & ~used))
    if n_out > cfg.max_outlier_fraction * max(int(np.count_nonzero(elig)), 1):
        problems.append(f"outliers: {n_out} of {int(np.count_nonzero(elig))} observations rejected (more than "
                        f"{cfg.max_outlier_fraction:.0%})")
    cov = cov_full[:6, :6] if cov_full is not None else np.full((6, 6), np.nan)
    linear = False
    if not problems:
        hist = _with_sigmas([ms[i] for i in np.flatnonzero(used)], sig[used])
        # the state block conditional on the AMR (the AMR is not varied at the sigma points)
        try:
            cond = np.linalg.inv(np.linalg.inv(cov_full)[:6, :6]) if estimate_amr else cov
            linear = _linear_enough(x, cond, chi2, t_s, hist, sensor, dyn, cfg, hr)
        except np.linalg.LinAlgError:
            linear = False
    cov_formal = 0.5 * (cov + cov.T)
    consider = []
    if not any(p.startswith("covariance") for p in problems):
        hist = _with_sigmas([ms[i] for i in np.flatnonzero(used)], sig[used])
        consider = _consider(x, t_s, hist, sensor, dyn, cov_full, amr, cfg, hr, amr_sigma, estimate_amr,
                             amr_base if amr_base is not None else dyn)
        for c in consider:
            cov_full = cov_full + c.sigma**2 * np.outer(c.sensitivity, c.sensitivity)
        cov = cov_full[:6, :6]
    reason = ["" if u else ("outlier" if e else "excluded") for u, e in zip(used, elig, strict=True)]
    amr_sd = float(math.sqrt(cov_full[6, 6])) if estimate_amr and np.isfinite(cov_full[6, 6]) else None
    return OrbitFit(state=x, cov=0.5 * (cov + cov.T), cov_full=cov_full, t_s=float(t_s), used=used.copy(),
                    reason=reason, residual_rad=res, sigma_rad=sig, d2=d2, chi2=float(chi2), dof=int(dof),
                    threshold=threshold, converged=bool(converged), passes=int(passes), iterations=int(iterations),
                    amr=None if amr is None else float(amr), amr_sigma=amr_sd, estimate_amr=bool(estimate_amr),
                    problems=problems, dynamics=dyn, linear=bool(linear), warnings=warnings, cov_formal=cov_formal,
                    consider=consider)


# ------------------------------------------------------------------------------------------ predictions
def predict_angles(fit: OrbitFit, measurements, *, dynamics, model_for, rtol: float, atol: float,
                   return_states: bool = False):
    """Predicted angles (K, 2) rad, their covariance (K, 2, 2) rad^2 from the fit's covariance
    (linear: ``G P G^T``, ``G = H Phi(t_k, t_s)`` and, with an estimated AMR, its finite-difference
    column) and ``ok`` (K,) for ``measurements`` at any epochs (before or after the fit epoch);
    with ``return_states`` also the propagated states (K, 6) km, km/s.

    ``dynamics``: the dynamics of the fit (``fit.dynamics``, the AMR applied); ``dynamics`` without
    the AMR is not needed: the AMR column uses :func:`with_area_to_mass` of it."""
    ms = list(measurements)
    K = len(ms)
    z = np.full((K, 2), np.nan)
    P = np.full((K, 2, 2), np.nan)
    ok = np.zeros(K, bool)
    states = np.full((K, 6), np.nan)
    order = np.argsort([m.t_s for m in ms], kind="stable")
    ahead = [int(k) for k in order if ms[k].t_s >= fit.t_s]
    behind = [int(k) for k in order[::-1] if ms[k].t_s < fit.t_s]
    amr_col = fit.estimate_amr and fit.amr is not None
    for seq in (ahead, behind):
        x, t, phi, alive = fit.state[None].copy(), fit.t_s, np.eye(6)[None], True
        for k in seq:
            m = ms[k]
            if not alive:
                break
            if m.t_s != t:
                p = propagate_eci(x, t, m.t_s, dynamics, rtol=rtol, atol=atol, stm=True)
                if not p.ok[0] or not np.all(np.isfinite(p.states_eci)):
                    alive = False
                    break
                assert p.stm_eci is not None  # stm=True
                x, phi, t = p.states_eci, p.stm_eci @ phi, m.t_s
            model = model_for(m)
            zk = model.predict(x, t)[0]
            G = model.jacobian(x, t)[0] @ phi[0]
            if amr_col:
                G = np.concatenate([G, _amr_sensitivity(fit, m, model, dynamics, rtol, atol)[:, None]], axis=1)
            z[k], P[k], ok[k], states[k] = zk, _prediction_cov(fit, G, zk, m, model, rtol, atol), True, x[0]
    return (z, P, ok, states) if return_states else (z, P, ok)


def _prediction_cov(fit: OrbitFit, G, zk, m, model, rtol, atol) -> np.ndarray:
    """``G P G^T`` of one prediction with the formal covariance, plus each consider parameter's
    ``sigma^2 d d^T``, ``d = G S - dz/dp``: a parameter off by ``dp`` moves the estimate by ``S dp`` and
    the prediction by ``G S dp``, the object by ``dz/dp dp`` (the dynamics' direct effect)."""
    if not fit.consider:
        cov = fit.cov_full if G.shape[1] > 6 else fit.cov
        return G @ cov @ G.T
    formal = fit.cov_full.copy()
    for c in fit.consider:
        formal = formal - c.sigma**2 * np.outer(c.sensitivity, c.sensitivity)
    n = G.shape[1]
    P = G @ formal[:n, :n] @ G.T
    for c in fit.consider:
        p = propagate_eci(fit.state[None], fit.t_s, m.t_s, c.dynamics, rtol=rtol, atol=atol)
        direct = np.angle(np.exp(1j * (model.predict(p.states_eci, m.t_s)[0] - zk))) / c.step
        d = G @ c.sensitivity[:n] - direct
        P = P + c.sigma**2 * np.outer(d, d)
    return P


def _amr_sensitivity(fit: OrbitFit, m: AnglesMeasurement, model, dynamics, rtol, atol) -> np.ndarray:
    """d h / d AMR (2,) rad per m^2/kg at one epoch (central difference, as the fit's column)."""
    cfg = OrbitFitConfig()
    assert fit.amr is not None  # called for a fit that estimated the AMR
    h = max(cfg.amr_rel_step * abs(fit.amr), cfg.amr_min_step)
    lo = fit.amr - h if fit.amr - h >= 0.0 else fit.amr
    out = []
    for a in (lo, fit.amr + h):
        p = propagate_eci(fit.state[None], fit.t_s, m.t_s, with_area_to_mass(dynamics, a), rtol=rtol, atol=atol)
        out.append(model.predict(p.states_eci, m.t_s)[0])
    d = np.angle(np.exp(1j * (out[1] - out[0])))
    return d / (fit.amr + h - lo)


def arc_of(t_s, t_ref_s: float, max_gap_s: float) -> np.ndarray:
    """bool (M,): the observations (epochs ``t_s`` ascending, s) of the arc that holds ``t_ref_s``,
    arcs being split where two consecutive epochs are more than ``max_gap_s`` apart (the tracker's
    ``max_gap_s``: a fit never carries a state blindly across a longer gap)."""
    t = np.asarray(t_s, dtype=float).reshape(-1)
    if t.size == 0:
        return np.zeros(0, bool)
    arc = np.concatenate([[0], np.cumsum(np.diff(t) > max_gap_s)])
    k = arc[int(np.argmin(np.abs(t - t_ref_s)))]
    return arc == k


#: DE421's GM of the Earth, km^3/s^2 (the dynamics' own; Folkner et al. 2008).
GM_EARTH_KM3_S2 = 398600.436233


def osculating_elements(state_km, gm_km3_s2: float = GM_EARTH_KM3_S2) -> dict:
    """Osculating Keplerian elements of a geocentric state (6,) km, km/s in its own axes (GCRS here;
    the J2000 mean equator differs from them by the 23 mas frame bias): ``a_km``, ``e``, ``i_deg``,
    ``raan_deg``, ``argp_deg``, ``mean_anomaly_deg`` (elliptic orbits; ``e`` < 1)."""
    x = np.asarray(state_km, dtype=float).reshape(6)
    r, v = x[:3], x[3:]
    rn, v2 = np.linalg.norm(r), float(v @ v)
    h = np.cross(r, v)
    hn = np.linalg.norm(h)
    node = np.cross([0.0, 0.0, 1.0], h)
    nn = np.linalg.norm(node)
    evec = np.cross(v, h) / gm_km3_s2 - r / rn
    e = float(np.linalg.norm(evec))
    a = 1.0 / (2.0 / rn - v2 / gm_km3_s2)
    i = math.acos(np.clip(h[2] / hn, -1.0, 1.0))
    raan = math.atan2(node[1], node[0]) % (2 * math.pi)
    argp = math.atan2(np.cross(node, evec) @ h / hn, node @ evec) % (2 * math.pi) if nn > 0 else 0.0
    nu = math.atan2(np.cross(evec, r) @ h / hn, evec @ r)
    E = 2.0 * math.atan2(math.sqrt(1 - e) * math.sin(nu / 2), math.sqrt(1 + e) * math.cos(nu / 2))
    M = (E - e * math.sin(E)) % (2 * math.pi)
    return {"a_km": float(a), "e": e, "i_deg": math.degrees(i), "raan_deg": math.degrees(raan),
            "argp_deg": math.degrees(argp), "mean_anomaly_deg": math.degrees(M)}


def elements_with_sigmas(state_km, cov, gm_km3_s2: float = GM_EARTH_KM3_S2) -> tuple[dict, dict]:
    """:func:`osculating_elements` and their 1-sigma from the state covariance (6, 6), linear (the
    Jacobian by central differences, steps 1e-3 of each state sigma)."""
    x = np.asarray(state_km, dtype=float).reshape(6)
    P = np.asarray(cov, dtype=float).reshape(6, 6)
    el = osculating_elements(x, gm_km3_s2)
    keys = list(el)
    J = np.zeros((len(keys), 6))
    for k in range(6):
        h = 1e-3 * math.sqrt(max(P[k, k], 1e-30))
        d = np.zeros(6)
        d[k] = h
        hi, lo = osculating_elements(x + d, gm_km3_s2), osculating_elements(x - d, gm_km3_s2)
        for j, key in enumerate(keys):
            diff = hi[key] - lo[key]
            if key.endswith("_deg"):
                diff = (diff + 180.0) % 360.0 - 180.0
            J[j, k] = diff / (2 * h)
    S = J @ P @ J.T
    return el, {k: float(math.sqrt(max(S[j, j], 0.0))) for j, k in enumerate(keys)}
