"""H-PGM (paper Algorithm 3) and the section-5 baselines as one filter driver.

A filter is a frozen :class:`FilterConfig` plus a measurement model; its estimate is a frozen
:class:`FilterState`; :meth:`Filter.update` returns a *new* state and a :class:`StepInfo`
(diagnostics as data), mutating nothing.  All randomness comes from the ``rng`` argument.

Methods (``FilterConfig.method``):

``hpgm``      extended PGM-II for the first ``n_pgm2`` updates (from the uniform prior box),
              PGM-I after (Algorithm 3; default n_pgm2 = 2).
``pgm2``      extended PGM-II at every update.
``pgm1``      PGM-I at every update, starting from the uniform prior box clustered into a mixture
              (the paper's "purely recursive PGM-I", section 5, Fig. 12).
``pgm2-ukf``  PGM-II for ``n_pgm2`` updates, then one Gaussian tracked by a UKF whose sigma
              points are propagated through the CR3BP.
``pgm2-enkf`` PGM-II for ``n_pgm2`` updates, then PGM-I with a single component (an EnKF-type
              update of one Gaussian).
``kfpgm``     the authors' KF-PGM: kinematic-fit IOD through the first ``kf_fit_observations``
              observations (range drawn uniformly in ``kf_range_km`` along each noisy line of
              sight, polynomial fits of x, y, z in time of degree ``kf_poly_degree``, velocity from
              the derivative, at the last fitted epoch), then PGM-I.

Characteristic bounds (section 4.3) named in ``FilterConfig.fuse`` are fused once, right after
the first measurement update, at that update's epoch (``fuse_order`` "after": angles then
bounds; "before": bounds then angles).  If bounds are only supplied later they are fused at the
next update, on the posterior ensemble of that update (see :meth:`Filter.fuse_characteristics`).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.special import logsumexp

from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.faults import BoundsInconsistent, CustodyLost
from hpgm_ros.filters.gating import gate_threshold, innovation_test
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import PGM1_VARIANTS, kalman_update_gaussian, pgm1_update
from hpgm_ros.filters.pgm2 import PGM2Config, pgm2_update
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.filters.priors import CharacteristicBounds, UniformBox
from hpgm_ros.astro.propagation import propagate_eci

__all__ = ["METHODS", "PGM1_POSTERIORS", "FilterConfig", "FilterState", "StepInfo", "Filter"]

METHODS = ("hpgm", "pgm1", "pgm2", "pgm2-ukf", "pgm2-enkf", "kfpgm")
PGM1_POSTERIORS = ("transform", "resample")


@dataclass(frozen=True)
class FilterConfig:
    """Every knob of the filter, validated at construction.

    Attributes
    ----------
    method : one of :data:`METHODS`.
    n_particles : particles propagated between updates.
    n_pgm2 : n_k, PGM-II updates before switching (hpgm, pgm2-ukf, pgm2-enkf).
    n_components : components of the prior mixture from clustering propagated particles.
    min_points : smallest cluster allowed by the clustering rule.
    pgm1_variant : Kalman-type update of PGM-I: "enkf" (default), "ekf", "ukf".
    pgm2 : PGM-II settings (chains, burn-in, thinning, evidence estimator, ...).
    prior_position_km, prior_velocity_km_s : half-widths of the uniform prior box (ECI).
    fuse : characteristic names (range, rates, energy, jacobi) fused after the first update.
    fuse_order : "after" (angles, then bounds) or "before".
    rtol, atol : propagator tolerances (nondimensional states).
    kf_fit_observations, kf_poly_degree, kf_range_km : KF-PGM IOD settings.
    ukf_alpha, ukf_beta, ukf_kappa : sigma-point parameters of the pgm2-ukf baseline.
    gate_probability : innovation gate of the PGM-I / UKF / EnKF stages (:mod:`hpgm_ros.filters.gating`):
        an observation whose smallest component d2 exceeds the chi-square(2) quantile of this
        probability is not fused (the state is returned unchanged, ``StepInfo.gated``); 0 = no
        gate (d2 is still computed and reported as ``StepInfo.gate_d2``).
    pgm1_posterior : posterior particles of H-PGM's PGM-I updates: "transform" (default) maps
        each component's own propagated particles onto its Kalman posterior
        (:func:`transform_particles`, keeps the cloud's non-Gaussian shape); "resample" draws
        all particles afresh from the posterior mixture (the earlier behaviour, which loses
        custody over many closely spaced updates: ``scripts/dense_consistency.py``).  Method
        "hpgm" only: the baselines (pgm1, kfpgm, pgm2-enkf) keep "resample", as measured in
        docs/ACCEPTANCE.md (with "transform" the single-Gaussian pgm2-enkf, whose one component
        spans the whole curved cloud, was consistent in 5/10 seeds instead of 10/10).
    """

    method: str = "hpgm"
    n_particles: int = 20000
    n_pgm2: int = 2
    n_components: int = 6
    min_points: int = 20
    pgm1_variant: str = "enkf"
    pgm2: PGM2Config = field(default_factory=PGM2Config)
    prior_position_km: float = 550000.0
    prior_velocity_km_s: float = 100.0
    fuse: tuple[str, ...] = ()
    fuse_order: str = "after"
    rtol: float = 1e-10
    atol: float = 1e-12
    kf_fit_observations: int = 8
    kf_poly_degree: int = 4
    kf_range_km: tuple[float, float] = (2 * 42164.0, 550000.0)
    ukf_alpha: float = 1.0
    ukf_beta: float = 2.0
    ukf_kappa: float = 0.0
    gate_probability: float = 0.0
    pgm1_posterior: str = "transform"

    def __post_init__(self) -> None:
        if self.pgm1_posterior not in PGM1_POSTERIORS:
            raise ValueError(f"pgm1_posterior must be one of {PGM1_POSTERIORS}, got {self.pgm1_posterior!r}")
        if not 0.0 <= self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must lie in [0, 1) (0 = no gate), got {self.gate_probability}")
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.n_particles < 100:
            raise ValueError(f"n_particles must be >= 100, got {self.n_particles}")
        if self.n_pgm2 < 1 or self.n_components < 1 or self.min_points < 2:
            raise ValueError("n_pgm2 >= 1, n_components >= 1 and min_points >= 2 are required")
        if self.pgm1_variant not in PGM1_VARIANTS:
            raise ValueError(f"pgm1_variant must be one of {PGM1_VARIANTS}")
        if not (self.prior_position_km > 0 and self.prior_velocity_km_s > 0):
            raise ValueError("prior box half-widths must be positive")
        if self.fuse_order not in ("after", "before"):
            raise ValueError("fuse_order must be 'after' or 'before'")
        object.__setattr__(self, "fuse", tuple(self.fuse))
        bad = [n for n in self.fuse if n not in ("range", "rates", "energy", "jacobi")]
        if bad:
            raise ValueError(f"unknown characteristics to fuse: {bad}")
        if self.kf_fit_observations < 2 or not 1 <= self.kf_poly_degree < self.kf_fit_observations:
            raise ValueError("KF-PGM needs >= 2 fitted observations and 1 <= degree < observations")
        lo, hi = self.kf_range_km
        if not 0 < lo < hi:
            raise ValueError("kf_range_km must satisfy 0 < lower < upper")

    @property
    def prior_box(self) -> UniformBox:
        return UniformBox.symmetric(self.prior_position_km, self.prior_velocity_km_s)

    def stage_for(self, k: int) -> str:
        """Stage of the k-th update (1-based)."""
        m = self.method
        if m == "pgm2":
            return "pgm2"
        if m == "pgm1":
            return "pgm1"
        if m == "kfpgm":
            if k < self.kf_fit_observations:
                return "kf-buffer"
            return "kf-iod" if k == self.kf_fit_observations else "pgm1"
        if k <= self.n_pgm2:
            return "pgm2"
        return {"hpgm": "pgm1", "pgm2-ukf": "ukf", "pgm2-enkf": "enkf"}[m]


@dataclass(frozen=True)
class FilterState:
    """The estimate at epoch ``t_s`` (ECI km, km/s).

    ``particles`` (N, 6) and ``mixture`` describe the posterior after ``n_updates`` updates;
    for the ``ukf`` stage ``mixture`` holds one component and ``particles`` are draws from it.
    ``pending`` buffers the first observations of KF-PGM before its IOD.
    """

    t_s: float | None = None
    n_updates: int = 0
    particles: np.ndarray | None = None
    labels: np.ndarray | None = None
    mixture: GaussianMixture | None = None
    characteristics_fused: bool = False
    pending: tuple = ()

    @property
    def has_estimate(self) -> bool:
        return self.mixture is not None


@dataclass(frozen=True)
class StepInfo:
    """Diagnostics of one update."""

    t_s: float
    index: int
    stage: str
    n_components: int
    runtime_s: float
    accept_rate: float | None = None
    ess: float | None = None
    log_evidence: float | None = None
    n_particles: int = 0
    n_lost: int = 0
    fused: tuple[str, ...] = ()
    fused_fraction: float | None = None
    #: smallest squared Mahalanobis distance of the innovation over the predicted components
    #: (PGM-I, UKF and EnKF stages; None where no predicted mixture exists, e.g. PGM-II)
    gate_d2: float | None = None
    #: True when the gate refused the observation: the returned state is the input state
    gated: bool = False


class Filter:
    """H-PGM and baselines over one angles-only sensor.

    Parameters
    ----------
    config : FilterConfig
    sensor : AzElModel (site, frame model, default sigma).  An observation whose ``site`` is set
        is modelled from that site (:meth:`AzElModel.for_site`; the same sensor otherwise), so one
        filter fuses a network; characteristic bounds stay relative to ``sensor.site``.
    bounds : optional characteristic bounds; the names in ``config.fuse`` are used.
    """

    def __init__(self, config: FilterConfig, sensor: AzElModel, bounds: CharacteristicBounds | None = None):
        self.config = config
        self.sensor = sensor
        self.bounds = bounds
        if config.fuse and bounds is not None:
            bounds.subset(config.fuse)  # validates that every requested bound exists

    # ------------------------------------------------------------------------------------
    def initial_state(self) -> FilterState:
        return FilterState()

    def _indicator(self, bounds: CharacteristicBounds, t_s: float) -> Callable[[np.ndarray], np.ndarray]:
        site, model = self.sensor.site, self.sensor.model
        return lambda x: bounds.indicator(x, t_s, site, model)

    def _sensor_for(self, meas: AnglesMeasurement) -> AzElModel:
        """The measurement model of ``meas``: this filter's sensor seen from ``meas.site`` (own site if None)."""
        return self.sensor.for_site(meas.site)

    def _cluster(self, particles: np.ndarray, rng: np.random.Generator, n_components: int | None = None):
        return cluster_particles(particles, rng, n_components=n_components or self.config.n_components,
                                 min_points=self.config.min_points)

    # ------------------------------------------------------------------------------------
    def update(self, state: FilterState, observation, rng: np.random.Generator,
               bounds: CharacteristicBounds | None = None, *,
               use_bounds: bool = True) -> tuple[FilterState, StepInfo]:
        """Propagate the estimate to the observation epoch and update it.

        Parameters
        ----------
        state : current estimate (``initial_state()`` before the first update).
        observation : an :class:`AnglesMeasurement` or any object with ``t_s, az_rad, el_rad,
            sigma_rad``.
        rng : the one random generator of the run.
        bounds : characteristic bounds to use instead of the filter's own (e.g. received later).
        use_bounds : False: fuse no characteristics at this update (after refusing bounds).

        Gating (``config.gate_probability`` > 0, PGM-I/UKF/EnKF stages): a refused observation
        returns ``(state, info)`` with the *input* state (nothing propagated is committed) and
        ``info.gated`` True.  Raises :class:`~hpgm_ros.filters.faults.CustodyLost` when the
        estimate cannot explain the observation at all (every likelihood zero, particles lost),
        :class:`~hpgm_ros.filters.faults.BoundsInconsistent` when no particle satisfies the bounds.
        """
        cfg = self.config
        if not isinstance(observation, AnglesMeasurement):
            raise TypeError(f"Filter.update takes an AnglesMeasurement, got {type(observation).__name__}")
        meas = observation
        if not np.all(meas.sigma_rad > 0.0):
            raise ValueError(f"measurement sigmas must be positive, got {meas.sigma_rad} rad")
        if state.t_s is not None and meas.t_s < state.t_s:
            raise ValueError(f"observation epoch {meas.t_s} s is older than the estimate ({state.t_s} s)")
        k = state.n_updates + 1
        stage = cfg.stage_for(k)
        bounds = bounds if bounds is not None else self.bounds
        fuse_now = use_bounds and bool(cfg.fuse) and bounds is not None and not state.characteristics_fused
        t_start = time.perf_counter()

        if cfg.method == "kfpgm" and k <= cfg.kf_fit_observations:
            pending = state.pending + (meas,)
            if k < cfg.kf_fit_observations:
                new = replace(state, n_updates=k, pending=pending, t_s=meas.t_s)
                return new, StepInfo(meas.t_s, k, "kf-buffer", 0, time.perf_counter() - t_start)
            particles = kinematic_fit_iod(pending, self.sensor, cfg.n_particles, rng, cfg.kf_poly_degree,
                                          cfg.kf_range_km)
            cr = self._cluster(particles, rng)
            new = FilterState(meas.t_s, k, particles, cr.labels, cr.mixture, state.characteristics_fused, ())
            return new, StepInfo(meas.t_s, k, "kf-iod", cr.mixture.n_components, time.perf_counter() - t_start,
                                 n_particles=particles.shape[0])

        # ---- predict: propagate particles (not at the first update: the prior box lives at t_1)
        n_lost = 0
        particles = state.particles
        if particles is not None and meas.t_s != state.t_s and stage != "ukf":
            prop = propagate_eci(particles, state.t_s, meas.t_s, self.sensor.model, rtol=cfg.rtol, atol=cfg.atol)
            n_lost = int(np.count_nonzero(~prop.ok))
            particles = prop.states_eci[prop.ok]
            if particles.shape[0] < 2 * cfg.min_points:
                raise CustodyLost(f"only {particles.shape[0]} particles survived propagation")

        info_extra: dict = {}
        if stage == "pgm2":
            if particles is None:
                prior = cfg.prior_box
            else:
                prior = self._cluster(particles, rng).mixture
            indicator = None
            if fuse_now:
                indicator = self._indicator(bounds.subset(cfg.fuse), meas.t_s)
            sensor = self._sensor_for(meas)
            res = pgm2_update(prior, meas, sensor, cfg.n_particles, rng, cfg.pgm2, indicator=indicator,
                              order=cfg.fuse_order)
            new = FilterState(meas.t_s, k, res.particles, res.labels, res.posterior,
                              state.characteristics_fused or fuse_now)
            info_extra = dict(accept_rate=res.acceptance_rate, ess=res.ess, log_evidence=res.log_evidence,
                              fused=cfg.fuse if fuse_now else ())
            if fuse_now:
                info_extra["fused_fraction"] = res.indicator_fraction
            fuse_now = False
        elif stage in ("pgm1", "enkf"):
            if particles is None:  # pure PGM-I: cluster the uniform prior box (Fig. 12a)
                particles = cfg.prior_box.sample(cfg.n_particles, rng)
            cr = self._cluster(particles, rng, 1 if stage == "enkf" else None)
            sensor = self._sensor_for(meas)
            if state.particles is not None:  # a predicted mixture exists: innovation gate
                gate = innovation_test(cr.mixture, meas.t_s, meas.z, meas.sigma_rad, sensor, particles, cr.labels)
                gated = self._gated(state, meas.t_s, k, stage, gate.d2_min, n_lost, t_start)
                if gated is not None:
                    return gated
                info_extra["gate_d2"] = gate.d2_min
            post, log_l = pgm1_update(cr.mixture, meas, sensor, variant=cfg.pgm1_variant if stage == "pgm1" else "enkf",
                                      particles=particles, labels=cr.labels)
            if cfg.pgm1_posterior == "transform" and cfg.method == "hpgm":
                new_particles, labels = transform_particles(cr.mixture, post, particles, cr.labels,
                                                            cfg.n_particles, rng)
            else:
                new_particles, labels = post.sample(cfg.n_particles, rng, return_labels=True)
            with np.errstate(divide="ignore"):
                log_ev = float(logsumexp(np.log(cr.mixture.weights) + log_l))
            new = FilterState(meas.t_s, k, new_particles, labels, post, state.characteristics_fused)
            info_extra = dict(log_evidence=log_ev, gate_d2=info_extra.get("gate_d2"))
        elif stage == "ukf":
            if state.mixture is None:
                raise RuntimeError("the UKF stage needs a previous estimate")
            mean, cov = state.mixture.moment_match()
            mean_p, cov_p = self._ukf_predict(mean, cov, state.t_s, meas.t_s)
            sensor = self._sensor_for(meas)
            m_post, P_post, log_l, nu, Pzz = kalman_update_gaussian(
                mean_p, cov_p, meas, sensor, "ukf", ukf_params=(cfg.ukf_alpha, cfg.ukf_beta, cfg.ukf_kappa))
            d2 = float(nu @ np.linalg.solve(Pzz, nu))
            gated = self._gated(state, meas.t_s, k, stage, d2, self._ukf_lost, t_start)
            if gated is not None:
                return gated
            post = GaussianMixture.from_components([1.0], m_post[None], P_post[None], regularize=True)
            new_particles, labels = post.sample(cfg.n_particles, rng, return_labels=True)
            new = FilterState(meas.t_s, k, new_particles, labels, post, state.characteristics_fused)
            info_extra = dict(log_evidence=log_l, gate_d2=d2)
            n_lost = self._ukf_lost
        else:  # pragma: no cover - stage_for covers every method
            raise RuntimeError(f"unhandled stage {stage}")

        info = StepInfo(meas.t_s, k, stage, new.mixture.n_components, 0.0,
                        n_particles=int(new.particles.shape[0]), n_lost=n_lost, **info_extra)
        if fuse_now:
            new, frac = self.fuse_characteristics(new, bounds.subset(cfg.fuse), rng)
            info = replace(info, fused=cfg.fuse, fused_fraction=frac, n_components=new.mixture.n_components)
        return new, replace(info, runtime_s=time.perf_counter() - t_start)

    def _gated(self, state: FilterState, t_s: float, k: int, stage: str, d2: float, n_lost: int,
               t_start: float) -> tuple[FilterState, StepInfo] | None:
        """``(state, info)`` refusing the observation when the gate is on and d2 exceeds it; else None."""
        p = self.config.gate_probability
        if p <= 0.0 or (math.isfinite(d2) and d2 <= gate_threshold(p)):
            return None
        n_comp = state.mixture.n_components if state.mixture is not None else 0
        return state, StepInfo(t_s, k, stage, n_comp,
                               time.perf_counter() - t_start, n_lost=n_lost, gate_d2=d2, gated=True)

    # ------------------------------------------------------------------------------------
    def fuse_characteristics(self, state: FilterState, bounds: CharacteristicBounds,
                             rng: np.random.Generator) -> tuple[FilterState, float]:
        """Fuse uniform characteristic bounds into the posterior ensemble (Eqs. 24-25).

        Each posterior component's particles are tested against I_F; the component likelihood
        is the fraction inside (Eq. 25), the weights are multiplied by it, and the particles
        inside are re-clustered per component.  Returns the new state and the overall fraction
        of particles inside.
        """
        if state.particles is None or state.labels is None:
            raise ValueError("no posterior ensemble to fuse characteristics into")
        inside = bounds.indicator(state.particles, state.t_s, self.sensor.site, self.sensor.model)
        frac_total = float(inside.mean())
        if not inside.any():
            raise BoundsInconsistent("no particle satisfies the characteristic bounds: refusing to fuse them")
        weights, means, covs, parts = [], [], [], []
        old_w = state.mixture.weights
        for i in np.unique(state.labels):
            sel = state.labels == i
            keep = sel & inside
            if np.count_nonzero(keep) < self.config.min_points:
                continue
            frac_i = np.count_nonzero(keep) / np.count_nonzero(sel)
            w_i = (old_w[i] if i < old_w.size else 0.0) * frac_i
            cr = cluster_particles(state.particles[keep], rng, n_components=self.config.pgm2.components_per_ensemble,
                                   min_points=self.config.min_points)
            weights.append(w_i * cr.mixture.weights)
            means.append(cr.mixture.means)
            covs.append(cr.mixture.covs)
            parts.append((w_i, state.particles[keep], cr.labels))
        if not weights:
            raise BoundsInconsistent("too few particles inside the characteristic bounds to fuse them")
        post = GaussianMixture.from_components(np.concatenate(weights), np.concatenate(means), np.concatenate(covs),
                                               regularize=True)
        w = np.array([p[0] for p in parts])
        counts = rng.multinomial(self.config.n_particles, w / w.sum())
        new_p, new_l, off = [], [], 0
        for (wi, A, lab), c in zip(parts, counts):
            if c:
                idx = rng.choice(A.shape[0], size=c, replace=c > A.shape[0])
                new_p.append(A[idx])
                new_l.append(lab[idx] + off)
            off += int(lab.max()) + 1
        new = replace(state, particles=np.concatenate(new_p), labels=np.concatenate(new_l), mixture=post,
                      characteristics_fused=True)
        return new, frac_total

    # ------------------------------------------------------------------------------------
    def _ukf_predict(self, mean: np.ndarray, cov: np.ndarray, t0_s: float, t1_s: float):
        cfg = self.config
        n = mean.size
        lam = cfg.ukf_alpha**2 * (n + cfg.ukf_kappa) - n
        if n + lam <= 0:
            raise ValueError(f"UKF parameters give n + lambda = {n + lam} <= 0")
        L = np.linalg.cholesky((n + lam) * cov)
        pts = np.concatenate([mean[None], mean + L.T, mean - L.T])
        wm = np.full(2 * n + 1, 1.0 / (2 * (n + lam)))
        wc = wm.copy()
        wm[0] = lam / (n + lam)
        wc[0] = wm[0] + 1 - cfg.ukf_alpha**2 + cfg.ukf_beta
        prop = propagate_eci(pts, t0_s, t1_s, self.sensor.model, rtol=cfg.rtol, atol=cfg.atol)
        # A sigma point that hits the Earth or the Moon keeps its last state (the propagator stops
        # it there); the count is reported as StepInfo.n_lost: the single Gaussian of this baseline
        # is then far too wide to be trusted, which is the paper's point about PGM-II + UKF.
        self._ukf_lost = int(np.count_nonzero(~prop.ok))
        Y = prop.states_eci
        m = wm @ Y
        d = Y - m
        P = (wc[:, None] * d).T @ d
        return m, 0.5 * (P + P.T)


def transform_particles(prior: GaussianMixture, post: GaussianMixture, particles: np.ndarray,
                        labels: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Posterior particles of a PGM-I update by mapping each component's own particles.

    Component i's particles ``x`` (ECI km, km/s; ``labels == i``) are moved by the affine map
    ``y = mu+ + L+ L^-1 (x - mu)`` (``L``, ``L+`` Cholesky factors of the prior and posterior
    covariances ``P``, ``P+``), which takes (mu, P) to (mu+, P+) and keeps every other feature
    of the cloud (its curvature along the range, its tails): a square-root ensemble update.
    Component counts follow the posterior weights (one multinomial draw of ``n``); a
    component keeps a random subset (without replacement) of its mapped particles and is topped
    up with draws from its posterior Gaussian only when it needs more than it has.

    Redrawing all ``n`` particles from the posterior Gaussians instead (``pgm1_posterior =
    "resample"``) throws the non-Gaussian shape away at every update; while the estimate is
    still ~1e5 km long along the line of sight that error compounds over many closely spaced
    updates into a collapsed, wrong estimate (``scripts/dense_consistency.py``).

    Returns
    -------
    (n, 6) particles, (n,) int component labels.
    """
    counts = rng.multinomial(n, post.weights)
    out_x, out_l = [], []
    for i, c in enumerate(counts):
        if c == 0:
            continue
        X = particles[labels == i]
        Y = np.linalg.solve(prior.chol[i], (X - prior.means[i]).T).T @ post.chol[i].T + post.means[i]
        if c <= Y.shape[0]:
            Y = Y[rng.choice(Y.shape[0], size=c, replace=False)]
        else:
            extra = post.means[i] + rng.standard_normal((c - Y.shape[0], post.dim)) @ post.chol[i].T
            Y = np.concatenate([Y, extra])
        out_x.append(Y)
        out_l.append(np.full(c, i, dtype=np.intp))
    return np.concatenate(out_x), np.concatenate(out_l)


def kinematic_fit_iod(observations, sensor: AzElModel, n_particles: int, rng: np.random.Generator,
                      degree: int = 4, range_km: tuple[float, float] = (2 * 42164.0, 550000.0)) -> np.ndarray:
    """KF-PGM's kinematic-fit IOD (REFERENCE.md, "KF-PGM baseline"), vectorised over particles.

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
        pos[:, j] = sensor.for_site(o.site).eci_from_range_azel(rho, zz, o.t_s)   # each from its own site
    coef = np.einsum("cm,nmk->nck", pinv, pos)  # (n, degree+1, 3)
    r_last = coef[:, 0]
    v_last = coef[:, 1] / scale
    return np.concatenate([r_last, v_last], axis=1)
