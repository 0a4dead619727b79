"""Gaussian mode: a confirmed track whose posterior is one adequate Gaussian pays for sigma points, not particles.

Once the full-history refinement (:mod:`hpgm_ros.filters.refine`) has accepted a track's posterior as
one Gaussian (its residual chi-square test and the quadratic-chi2 check at the sigma points passed)
and the model-adequacy monitor (:mod:`hpgm_ros.tracking.monitor`) says ``ok``, that posterior is on
its Cramer-Rao bound and every later observation is nearly linear across it: propagating 20,000
particles and refitting the whole history again adds nothing.  :class:`GaussianModeFilter` then runs
a UKF update instead: the 13 sigma points of ``N(mean, cov)`` propagated through the filter's own
dynamics (:func:`~hpgm_ros.filters.stages.ukf_predict`), one unscented measurement update
(:func:`~hpgm_ros.filters.pgm1.kalman_update_gaussian`), ``particles`` draws of the posterior kept in
the state for the record (predictions use the Gaussian itself, :func:`predict_gaussian_measurement`).

It goes back to particles (``n_particles`` drawn from the Gaussian, then the method's particle stage
at this update, the refinement included) when

* the innovation of the Gaussian update fails its test (d2 above the chi-square(2) quantile of
  ``gate_probability``): the Gaussian no longer predicts the observation;
* the monitor's last verdict is not ``ok``, or it has raised the process noise or suspended the
  refinement (``model_mismatch``, ``maneuver``): the session's reaction re-runs the update with a
  widened prior, and that re-run is a particle update;
* the filter is asked for the same observation a second time (the session's reaction to the first
  attempt: the monitor widened or inflated the prior), the state has no history (the maneuver
  reaction drops it) or characteristic bounds are to be fused.

and it enters Gaussian mode only after ``enter_after`` consecutive committed updates with one
component, a monitor ``ok``, and the last refinement attempt among them accepted (a thinned
update, on which the refinement did not run, neither breaks nor makes the run).
:class:`~hpgm_ros.tracking.tracks.SessionTrack` decides that (:func:`gaussian_eligible`) before each
update from its session's committed records, so the decision is a function of the track's history.

While in Gaussian mode the observation history keeps growing as in the particle stages (the
observations pushed out of ``max_history`` folded into the history prior,
:func:`~hpgm_ros.filters.refine.fold_into_prior`), so a return to particles refines over everything.
A track resumed from its snapshot starts in particle mode and re-enters after ``enter_after``
refined updates.  Measured cost and accuracy: docs/CATALOG.md, "Gaussian mode".

Pure numpy/scipy (no rclpy).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.filters.gating import GateResult, gate_threshold, predicted_measurements
from hpgm_ros.filters.hpgm import Filter, FilterState, StepInfo
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import UKF, kalman_update_gaussian
from hpgm_ros.filters.refine import fold_into_prior
from hpgm_ros.filters.sigma_points import UnscentedParams
from hpgm_ros.filters.stages import StepContext, ukf_predict
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.association import PredictedMeasurement
from hpgm_ros.tracking.monitor import ModelMonitor

__all__ = ["GaussianModeConfig", "GaussianModeFilter", "GAUSSIAN_REASON", "gaussian_eligible",
           "predict_gaussian_measurement", "particle_count"]

#: ``StepInfo.refine_reason`` of a Gaussian-mode update (its ``stage`` is ``ukf``)
GAUSSIAN_REASON = "gaussian mode"


@dataclass(frozen=True)
class GaussianModeConfig:
    """Settings of the Gaussian mode (module docstring).

    ``enabled``: use it at all; ``enter_after``: consecutive adequate one-Gaussian updates before
    it starts (>= 1); ``gate_probability``: the innovation test of a Gaussian update (d2 above
    its chi-square(2) quantile: back to particles for this observation); ``particles``: draws of
    the Gaussian kept in the state (>= 50, for the record and the monitor's widening; the
    association predicts from the Gaussian); ``ukf``: the unscented transform's parameters.
    """

    enabled: bool = True
    enter_after: int = 2
    gate_probability: float = 0.9999
    particles: int = 1000
    ukf: UnscentedParams = field(default_factory=UnscentedParams)

    def __post_init__(self) -> None:
        if self.enter_after < 1:
            raise ValueError(f"gaussian enter_after must be >= 1, got {self.enter_after}")
        if self.particles < 50:
            raise ValueError(f"gaussian particles must be >= 50, got {self.particles}")
        gate_threshold(self.gate_probability)  # validates (0, 1)


def particle_count(st: FilterState) -> int | None:
    """Particles of ``st`` (None without), without fetching those of an estimate resident on a worker
    (:class:`hpgm_ros.tracking.resident.ResidentState`: its ``n_particles``)."""
    if getattr(st, "resident", False):
        n = getattr(st, "n_particles", None)   # ResidentState's (FilterState does not declare it)
        return None if n is None else int(n)
    return None if st.particles is None else int(st.particles.shape[0])


def gaussian_eligible(records, config: GaussianModeConfig) -> bool:
    """True when the trailing committed update records (``UpdateRecord`` list, oldest first) allow a
    Gaussian update: the last ``enter_after`` of them each one component with a monitor verdict ok
    (or none), and the latest refinement attempt among the trailing run accepted (``refined``) or
    a Gaussian-mode update."""
    if not config.enabled or len(records) < config.enter_after:
        return False
    run, decided = 0, None
    for rec in reversed(records):
        info = rec.info
        mon = rec.monitor
        if info.n_components != 1 or (mon is not None and not mon.ok):
            break
        adequate = info.refined is True or info.refine_reason == GAUSSIAN_REASON
        if decided is None and (adequate or info.refined is False and not info.refine_reason.startswith("thinned")):
            decided = adequate
        run += 1
        if run >= config.enter_after and decided is not None:
            break
    return run >= config.enter_after and bool(decided)


class GaussianModeFilter(Filter):
    """The method's filter with the Gaussian mode (module docstring); same constructor plus ``gaussian``.

    ``allow_gaussian`` (set by the owner before each update, :func:`gaussian_eligible`) and
    ``monitor`` (the session's :class:`~hpgm_ros.tracking.monitor.ModelMonitor`, read only; None:
    none) decide per update; ``n_gaussian`` / ``n_returns`` count Gaussian updates and the returns
    to particles from a Gaussian-mode state.
    """

    def __init__(self, config, sensor, bounds=None, dynamics=None, *, gaussian: GaussianModeConfig | None = None):
        super().__init__(config, sensor, bounds, dynamics)
        self.gaussian = gaussian or GaussianModeConfig()
        self.allow_gaussian = False
        self.monitor: ModelMonitor | None = None
        self.n_gaussian = 0
        self.n_returns = 0
        self._pred_cache: tuple | None = None
        self._primed: tuple | None = None
        self._last_obs: tuple | None = None
        #: the track's recovery stream (set by its SessionTrack): an estimate rebuilt from its mixture
        #: after a lost worker draws from it (:mod:`hpgm_ros.tracking.resident`)
        self.recovery_seed: np.random.SeedSequence | None = None

    def __getstate__(self) -> dict:
        d = dict(self.__dict__)
        d["monitor"] = None   # the worker computes with the decision made here (allow_gaussian)
        d["_pred_cache"] = None
        d["_primed"] = None
        return d

    def prime(self, state: FilterState, meas, rng_before: dict, result: tuple, rng_after: dict,
              n_gaussian: int = 0, n_returns: int = 0) -> None:
        """The next :meth:`update` of exactly ``state`` (the same object) with ``meas``, no bounds and a
        generator in state ``rng_before`` returns ``result`` (computed elsewhere by the same
        function, :func:`hpgm_ros.tracking.parallel.compute_update`) and leaves the generator in
        ``rng_after``; any other call forgets it and computes."""
        self._primed = (state, float(meas.t_s), np.array(meas.z, dtype=float), rng_before, result, rng_after,
                        int(n_gaussian), int(n_returns))

    def _take_primed(self, state, observation, rng, bounds, use_bounds):
        p, self._primed = self._primed, None
        if (p is None or p[0] is not state or bounds is not None or not use_bounds or float(observation.t_s) != p[1]
                or not np.array_equal(np.asarray(observation.z, dtype=float), p[2])
                or rng.bit_generator.state != p[3]):
            return None
        rng.bit_generator.state = p[5]
        self.n_gaussian += p[6]
        self.n_returns += p[7]
        return p[4]

    # ------------------------------------------------------------------------------------
    def is_gaussian_state(self, st: FilterState) -> bool:
        """True for a state a Gaussian-mode update made (one component, ``gaussian.particles`` draws)."""
        return (self.gaussian.enabled and st.mixture is not None and st.mixture.n_components == 1
                and particle_count(st) == self.gaussian.particles != self.config.n_particles)

    def _monitor_quiet(self) -> bool:
        mon = self.monitor
        if mon is None:
            return True
        last = mon.last
        return mon.q_km2_s3 <= 0.0 and not mon.refinement_suspended and (last is None or last.ok)

    def _gaussian_allowed(self, state: FilterState, fuse_bounds: bool) -> bool:
        return (self.gaussian.enabled and self.allow_gaussian and not fuse_bounds and state.mixture is not None
                and state.mixture.n_components == 1 and state.t_s is not None and len(state.history) > 0
                and self._monitor_quiet())

    def particle_state(self, state: FilterState, rng: np.random.Generator) -> FilterState:
        """``state`` itself, or for a Gaussian-mode state ``n_particles`` draws of its Gaussian (labels 0)."""
        if not self.is_gaussian_state(state):
            return state
        self.n_returns += 1
        assert state.mixture is not None  # a Gaussian-mode state is its one-component mixture
        particles, labels = state.mixture.sample(self.config.n_particles, rng, return_labels=True)
        return replace(state, particles=particles, labels=labels)

    def update(self, state, observation, rng, bounds=None, *, use_bounds=True):
        """:meth:`Filter.update`, by the Gaussian update when allowed and its innovation test passes."""
        # a second attempt at the same observation is the session's reaction to the first (the monitor
        # widened or inflated the prior): the Gaussian did not predict it, so particles
        key = (float(getattr(observation, "t_s", math.nan)), np.asarray(getattr(observation, "z", ()), dtype=float).tobytes())
        repeat, self._last_obs = key == self._last_obs, key
        primed = self._take_primed(state, observation, rng, bounds, use_bounds)
        if primed is not None:
            return primed
        cfg = self.config
        fuse = use_bounds and bool(cfg.fuse) and (bounds if bounds is not None else self.bounds) is not None \
            and not state.characteristics_fused
        if (not repeat and self._gaussian_allowed(state, fuse) and isinstance(observation, AnglesMeasurement)
                and np.all(observation.sigma_rad > 0.0) and observation.t_s >= state.t_s):  # else Filter.update refuses
            out = self._gaussian_update(state, observation, rng)
            if out is not None:
                self.n_gaussian += 1
                return out
        return super().update(self.particle_state(state, rng), observation, rng, bounds, use_bounds=use_bounds)

    def predicted_gaussian(self, state: FilterState, t_s: float) -> tuple[np.ndarray, np.ndarray, int]:
        """The one-Gaussian ``state`` propagated to ``t_s`` by its sigma points: mean (6,), cov (6, 6)
        (ECI km, km/s) and the points lost; cached for the update that follows the prediction."""
        key = (id(state), state.t_s, float(t_s))
        if self._pred_cache is not None and self._pred_cache[0] == key and self._pred_cache[1] is state:
            return self._pred_cache[2]
        assert state.mixture is not None and state.t_s is not None  # _gaussian_allowed checked both
        mean, cov = state.mixture.moment_match()
        if t_s == state.t_s:
            out = (mean, 0.5 * (cov + cov.T), 0)
        else:
            ctx = StepContext(state.n_updates + 1, self.sensor, self._ensemble, dynamics=self.dynamics,
                              sensor_for=self.sensor_for)
            out = ukf_predict(mean, cov, state.t_s, float(t_s), ctx, self.gaussian.ukf)
        self._pred_cache = (key, state, out)
        return out

    def _gaussian_update(self, state: FilterState, meas, rng) -> tuple[FilterState, StepInfo] | None:
        t0 = time.perf_counter()
        k = state.n_updates + 1
        mean_p, cov_p, n_lost = self.predicted_gaussian(state, meas.t_s)
        if n_lost:
            return None
        try:
            m_post, P_post, log_l, nu, Pzz = kalman_update_gaussian(mean_p, cov_p, meas, self.sensor_for(meas),
                                                                     UKF(self.gaussian.ukf))
            d2 = float(nu @ np.linalg.solve(Pzz, nu))
        except np.linalg.LinAlgError:
            return None
        if not (math.isfinite(d2) and d2 <= gate_threshold(self.gaussian.gate_probability)):
            return None
        try:
            post = GaussianMixture.from_components([1.0], m_post[None], P_post[None], regularize=True)
        except (ValueError, np.linalg.LinAlgError):
            return None
        cfg = self.config
        prior = state.history_prior
        n_drop = len(state.history) + 1 - cfg.refine.max_history
        if n_drop > 0:
            assert state.mixture is not None and state.t_s is not None  # _gaussian_allowed checked both
            mean0, _ = state.mixture.moment_match()
            try:
                prior = fold_into_prior(prior, state.history[:n_drop], mean0, state.t_s, self.sensor, rtol=cfg.rtol,
                                        atol=cfg.atol, dynamics=self.dynamics, model_for=self.sensor_for)
            except np.linalg.LinAlgError:
                return None
        particles, labels = post.sample(self.gaussian.particles, rng, return_labels=True)
        history = (state.history + (meas,))[-cfg.refine.max_history:]
        new = FilterState(meas.t_s, k, particles, labels, post, state.characteristics_fused, (), history, prior)
        gr = GateResult(np.array([d2]), (np.asarray(meas.z, dtype=float) - nu)[None], Pzz[None], np.asarray(nu)[None])
        info = StepInfo(meas.t_s, k, "ukf", 1, time.perf_counter() - t0, log_evidence=float(log_l),
                        n_particles=int(particles.shape[0]), gate_d2=d2, gate_sigma_rad=gr.sky_sigma_rad,
                        gate_innovation=gr.best_innovation(), refined=False, refine_reason=GAUSSIAN_REASON)
        return new, info


def predict_gaussian_measurement(filt: GaussianModeFilter, st: FilterState, t_s: float,
                                 site: Site | None) -> PredictedMeasurement | None:
    """The predicted measurement density (without R) of a Gaussian-mode state at ``t_s`` from ``site``:
    its sigma-point prediction, linearised at the predicted mean (``H P H^T``); None if a point is lost."""
    mean_p, cov_p, n_lost = filt.predicted_gaussian(st, t_s)
    if n_lost:
        return None
    mix = GaussianMixture.from_components([1.0], mean_p[None], cov_p[None], regularize=True)
    z_hat, Pzz = predicted_measurements(mix, t_s, np.zeros(2), filt.sensor, site=site)
    return PredictedMeasurement(mix.weights, z_hat, Pzz)
