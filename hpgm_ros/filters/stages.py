"""The stages of the filter driver: one class per update variant, a method is a schedule of them.

A *stage* turns the estimate before an observation into the estimate after it::

    stage.update(state, measurement, rng, ctx) -> (FilterState, StepInfo)

(:class:`Stage`).  Each stage is a frozen dataclass holding its own settings:

=====================  =========  ==============================================================
class                  ``name``   what it does
=====================  =========  ==============================================================
:class:`PGM2Stage`     pgm2       extended PGM-II (paper Algorithm 2, section 4): from the uniform
                                  prior box, or from the clustered propagated particles
:class:`PGM1Stage`     pgm1/enkf  PGM-I (Algorithm 1) with an EnKF, EKF or UKF component update
                                  (:mod:`hpgm_ros.filters.pgm1`); ``enkf`` = one component
:class:`UKFStage`      ukf        one Gaussian, sigma points propagated through the CR3BP (the
                                  PGM-II + UKF baseline)
:class:`KFBufferStage` kf_buffer  KF-PGM: holds an observation until the IOD has enough of them
:class:`KFIODStage`    kf_iod     KF-PGM's kinematic-fit IOD (:mod:`hpgm_ros.filters.kfpgm`)
:class:`RefineStage`   (inner's)  another stage, then a multi-start Levenberg-Marquardt fit of its
                                  posterior over the whole observation history
                                  (:mod:`hpgm_ros.filters.refine`)
=====================  =========  ==============================================================

What every stage shares (particle count, clustering, the prior box, propagator tolerances, the
innovation gate) is in :class:`EnsembleSettings`; what changes per update (index, sensor, the
characteristic bounds to fuse at this update) is in :class:`StepContext`.  The stages draw from
``rng`` in exactly the order the string-dispatch driver did before them (test_filter_stages pins
the numbers), so a seeded run is reproducible across the refactor.

Characteristic bounds (``ctx.bounds``, already restricted to the names to fuse; None = fuse
nothing now): PGM-II fuses them inside its update (``fuse_order``); PGM-I and the UKF fuse them
into their posterior ensemble (:func:`fuse_characteristics`); the KF-PGM stages leave them for
the first PGM-I update.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Protocol

import numpy as np
from scipy.special import logsumexp
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.astro.protocols import DynamicsModel
from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.component_rows import ComponentRows
from hpgm_ros.filters.faults import BoundsInconsistent, CustodyLost
from hpgm_ros.filters.gating import gate_threshold, innovation_test
from hpgm_ros.filters.kfpgm import KFPGMConfig, kinematic_fit_iod
from hpgm_ros.filters.mixture import GaussianMixture, kernel_shrink, silverman_h2
from hpgm_ros.filters.pgm1 import (
    PGM1_POSTERIORS,
    UKF,
    EnKF,
    kalman_update_gaussian,
    kalman_variant,
    linearization_error,
    pgm1_update,
    transform_particles,
)
from hpgm_ros.filters.pgm2 import PGM2Config, pgm2_update
from hpgm_ros.filters.priors import UniformBox, UniformCharacteristics
from hpgm_ros.filters.refine import (
    PARTICLE_CHECK_MIN_ESS,
    HistoryPrior,
    RefineConfig,
    box_prior,
    floor_resample_pool,
    fold_into_prior,
    refine_mixture,
    root_posterior,
    spread_to_cover,
)
from hpgm_ros.filters.sigma_points import UnscentedParams, sigma_points, weighted_moments
from hpgm_ros.filters.two_obs import mass_above_level, sheet_mixture, two_observation_posterior
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = [
    "FilterState", "StepInfo", "EnsembleSettings", "StepContext", "Stage", "Schedule",
    "PGM2Stage", "PGM1Stage", "UKFStage", "KFBufferStage", "KFIODStage", "RefineStage",
    "propagate_particles", "gate_refusal", "fuse_characteristics",
]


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
    #: the observations fused so far (most recent last), kept only when the schedule has a
    #: :class:`RefineStage` (``Filter.update`` appends them)
    history: tuple = ()
    #: the information of the observations dropped from ``history`` (the refinement's fixed-lag
    #: prior, :class:`~hpgm_ros.filters.refine.HistoryPrior`); None while none was dropped
    history_prior: HistoryPrior | None = None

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
    #: the innovation's RMS on-sky standard deviation per axis, rad, of the component behind
    #: ``gate_d2`` (:attr:`~hpgm_ros.filters.gating.GateResult.sky_sigma_rad`: ``S = Pzz + R``, not
    #: the measurement sigma alone); None where not computed
    gate_sigma_rad: float | None = None
    #: that component's innovation ``(nu, S)``: the wrapped ``z - z_hat`` (2,) rad and ``Pzz + R``
    #: (2, 2) rad^2 as tuples (the monitor's impulsive-manoeuvre test); None where not computed
    gate_innovation: tuple | None = None
    #: True when the gate refused the observation: the returned state is the input state
    gated: bool = False
    #: :class:`RefineStage`: True when the full-history fit replaced the posterior, False when it
    #: was refused (``refine_reason`` says why), None for the other stages
    refined: bool | None = None
    refine_reason: str = ""
    refine_chi2: float | None = None
    #: :class:`RefineStage`, accepted fit: the largest variance factor by which the fitted Gaussian
    #: was widened to cover the information at its own sigma points (1.0 = the Laplace fit itself;
    #: :func:`~hpgm_ros.filters.refine.cover_information`)
    refine_inflation: float | None = None
    #: :class:`RefineStage`, fit refused as not quadratic (``RefineConfig.floor_refused``): the
    #: largest variance factor by which the kept posterior was widened to cover that fit's batch
    #: posterior (1.0 = not widened: it covered it already, by less than ``cover_min_inflation``, or
    #: the factor needed exceeds ``cover_max_inflation`` and :func:`floor_beyond_cap` does not hold;
    #: None = no floor formed)
    refine_widening: float | None = None
    #: :class:`RefineStage`: the variance factor of a refused fit's floor applied beyond
    #: ``cover_max_inflation`` (``RefineConfig.floor_beyond_cap_level``: over a long arc the two passed
    #: the association test, and, with ``floor_beyond_cap_always`` off, the posterior excluded the
    #: fit's mean); None where that did not fire
    cover_floor_factor: float | None = None
    #: :class:`RefineStage` (``RefineConfig.floor_resample_draws``): where the batch posterior of the
    #: history replaced a standing posterior whose refused fit's floor exceeds it beyond
    #: ``cover_max_inflation`` over a long arc, the importance weights' effective sample size; None
    #: where that did not fire
    floor_resampled_ess: float | None = None
    #: :class:`RefineStage`: where the tail check refused an accepted fit of few observations
    #: (``RefineConfig.tail_check_level``), the batch posterior's mass beyond the fit's ellipsoid
    #: importance-sampled on the inner stage's particles; None where it did not fire
    refine_tail: float | None = None
    #: :class:`RefineStage`: where the tail check's mode search refused that fit
    #: (``RefineConfig.tail_mode_starts``), the Laplace mass of the batch likelihood's other minima
    #: beyond the fit's ellipsoid; None where it did not fire
    refine_modes: float | None = None
    #: :class:`RefineStage`: the fit was refused because the data reject every converged start
    #: (:attr:`~hpgm_ros.filters.refine.RefinedMixture.all_rejected`; False elsewhere, also where no
    #: start converged)
    refine_all_rejected: bool = False
    #: :class:`RefineStage`: where every accepted fit failed the chi-square test of a checked prior's
    #: own rows (:attr:`~hpgm_ros.filters.refine.HistoryPrior.check_level`), their smallest chi2;
    #: None where that did not fire
    refine_prior_chi2: float | None = None
    #: PGM-I stages: the largest :func:`~hpgm_ros.filters.pgm1.linearization_error` (measurement
    #: sigmas) over the components with posterior weight, and the share of the posterior weight on
    #: components above the stage's ``max_linearization_error`` (None where not measured)
    linearization_error: float | None = None
    nonlinear_share: float | None = None
    #: :class:`RefineStage` with ``kernel_bandwidth`` > 0: the ``h^2`` of the kernel shrinkage
    #: applied to the PGM-I mixture that stood without an accepted refit
    #: (:func:`~hpgm_ros.filters.mixture.kernel_shrink`); None where not applied
    kernel_h2: float | None = None
    #: :class:`PGM2Stage` at the second update since the prior box (``PGM2Config.sheet_check_mass``
    #: < 1): the share of the exact two-observation posterior's mass above the PGM-II mixture's own
    #: 0.999 HPD level (None where not measured), and whether the exact posterior replaced the
    #: mixture and particles (None where not checked)
    sheet_mass_above: float | None = None
    sheet_replaced: bool | None = None
    #: why that check reached no verdict and kept the mixture (a numerical failure, no usable pool;
    #: ``sheet_replaced`` False); None where it did not run or reached one
    sheet_skipped: str | None = None


#: Large-ensemble shortcuts (on when ``n_particles > EnsembleSettings.large_n_threshold``, i.e.
#: ``FilterConfig.large_n_threshold``): k-means of every clustering is fitted to this many
#: distinct particles, then all particles are assigned to the nearest centre
#: (:func:`~hpgm_ros.filters.clustering.cluster_particles` ``fit_points``) ...
LARGE_N_CLUSTER_FIT_POINTS = 20_000
#: ... and PGM-II's MCMC runs enough chains that none keeps more than this many samples
#: (:func:`~hpgm_ros.filters.pgm2.pgm2_update` ``max_samples_per_chain``): fewer lock-step moves
#: (each a few dozen small numpy calls whatever the chain count) of more chains, the same number
#: of target evaluations plus 5 burn-in moves per chain (``MCMCConfig.burn_in``).
LARGE_N_SAMPLES_PER_CHAIN = 25
#: ... and keeps every state of its chains (``thin``; the default keeps every
#: ``MCMCConfig.thin``-th): independence moves from a proposal that is nearly the posterior are
#: accepted 99-100 % of the time, so consecutive states are as good as independent and thinning
#: only doubles the target evaluations (:func:`~hpgm_ros.filters.pgm2.pgm2_update` ``thin``).
LARGE_N_MCMC_THIN = 1


@dataclass(frozen=True)
class EnsembleSettings:
    """What the particle stages share (from :class:`~hpgm_ros.filters.hpgm.FilterConfig`).

    Attributes
    ----------
    n_particles : particles propagated between updates.
    n_components : components of the prior mixture from clustering propagated particles.
    min_points : smallest cluster allowed by the clustering rule.
    prior_box : the uniform prior (ECI km, km/s) of the first update.
    rtol, atol : propagator tolerances (nondimensional states).
    backend : propagator integrator (``numpy`` or ``numba``; :data:`hpgm_ros.astro.dynamics.BACKENDS`).
    gate_probability : innovation gate (0 = none; :mod:`hpgm_ros.filters.gating`).
    fuse_components : clusters per component when fusing characteristic bounds.
    large_n_threshold : above this many particles the large-ensemble shortcuts are on
        (:attr:`large`; :data:`LARGE_N_CLUSTER_FIT_POINTS`, :data:`LARGE_N_SAMPLES_PER_CHAIN`, :data:`LARGE_N_MCMC_THIN`); at
        or below it every stage runs exactly as without them.
    """

    n_particles: int
    n_components: int
    min_points: int
    prior_box: UniformBox
    rtol: float
    atol: float
    gate_probability: float = 0.0
    fuse_components: int = 6
    backend: str = "numpy"
    large_n_threshold: int = 50_000

    @property
    def large(self) -> bool:
        """True when the large-ensemble shortcuts apply (``n_particles > large_n_threshold``)."""
        return self.n_particles > self.large_n_threshold

    @property
    def cluster_fit_points(self) -> int | None:
        """``fit_points`` of every clustering: :data:`LARGE_N_CLUSTER_FIT_POINTS` when :attr:`large`."""
        return LARGE_N_CLUSTER_FIT_POINTS if self.large else None

    def cluster(self, particles: np.ndarray, rng: np.random.Generator, n_components: int | None = None):
        return cluster_particles(particles, rng, n_components=n_components or self.n_components,
                                 min_points=self.min_points, fit_points=self.cluster_fit_points)


@dataclass(frozen=True)
class StepContext:
    """One update's context: its 1-based ``index``, the filter's own sensor, the shared settings,
    the characteristic bounds to fuse now (``bounds``, restricted to the names to fuse; None =
    none), the dynamics model the particles are propagated with and the measurement-model hook.

    ``dynamics`` is any object :func:`~hpgm_ros.astro.propagation.propagate_eci` accepts
    (:class:`~hpgm_ros.astro.propagation.CR3BPModel`, ``EphemerisModel``, or a ``FrameModel``);
    None = the CR3BP in the sensor's frame model (``sensor.model``), as before dynamics were a
    choice.  ``sensor_for(measurement)`` returns the measurement model of that observation's
    ``kind`` and ``site`` (:meth:`hpgm_ros.filters.hpgm.Filter.sensor_for`); None = ``sensor``
    for every observation.  Every stage, the gate and PGM-II's line-of-sight proposal go
    through :meth:`measurement_model`.
    """

    index: int
    sensor: AnglesModel
    ensemble: EnsembleSettings
    bounds: UniformCharacteristics | None = None
    dynamics: DynamicsModel | None = None
    sensor_for: Callable[[AnglesMeasurement], AnglesModel] | None = None

    @property
    def propagator(self):
        """The dynamics model of the propagation (``dynamics``, else the sensor's frame model)."""
        return self.sensor.model if self.dynamics is None else self.dynamics

    def measurement_model(self, measurement: AnglesMeasurement):
        """The measurement model of ``measurement`` (its angle pair and site)."""
        return self.sensor if self.sensor_for is None else self.sensor_for(measurement)


class Stage(Protocol):
    """One update variant; ``name`` is what :attr:`StepInfo.stage` reports."""

    @property
    def name(self) -> str: ...  # read-only: a class attribute or a frozen field implements it

    def update(self, state: FilterState, measurement: AnglesMeasurement, rng: np.random.Generator,
               ctx: StepContext) -> tuple[FilterState, StepInfo]:
        """The estimate after ``measurement``; ``StepInfo.runtime_s`` is left to the driver."""
        ...


# ------------------------------------------------------------------------------ shared steps
def propagate_particles(state: FilterState, t_s: float, ctx: StepContext) -> tuple[np.ndarray | None, int]:
    """The state's particles propagated to ``t_s`` (ECI) and the number lost on the way.

    None before the first update (the prior lives at the first epoch); the particles unchanged at
    the same epoch.  Raises :class:`CustodyLost` when fewer than ``2 min_points`` survive.
    """
    particles = state.particles
    if particles is None or t_s == state.t_s:
        return particles, 0
    assert state.t_s is not None  # a state with particles has an epoch
    ens = ctx.ensemble
    prop = propagate_eci(particles, state.t_s, t_s, ctx.propagator, rtol=ens.rtol, atol=ens.atol,
                         backend=ens.backend)
    n_lost = int(np.count_nonzero(~prop.ok))
    # no copy when none was lost (the same rows, C-contiguous as the copy was)
    particles = prop.states_eci[prop.ok] if n_lost else np.ascontiguousarray(prop.states_eci)
    if particles.shape[0] < 2 * ens.min_points:
        raise CustodyLost(f"only {particles.shape[0]} particles survived propagation")
    return particles, n_lost


def gate_refusal(state: FilterState, t_s: float, ctx: StepContext, stage: str, d2: float,
                 n_lost: int) -> tuple[FilterState, StepInfo] | None:
    """``(state, info)`` refusing the observation when the gate is on and d2 exceeds it; else None."""
    p = ctx.ensemble.gate_probability
    if p <= 0.0 or (math.isfinite(d2) and d2 <= gate_threshold(p)):
        return None
    n_comp = state.mixture.n_components if state.mixture is not None else 0
    return state, StepInfo(t_s, ctx.index, stage, n_comp, 0.0, n_lost=n_lost, gate_d2=d2, gated=True)


def fuse_characteristics(state: FilterState, bounds: UniformCharacteristics, sensor: AnglesModel,
                         ensemble: EnsembleSettings, rng: np.random.Generator) -> tuple[FilterState, float]:
    """Fuse uniform characteristic bounds into the posterior ensemble (Eqs. 24-25).

    Each posterior component's particles are tested against I_F; the component likelihood
    is the fraction inside (Eq. 25), the weights are multiplied by it, and the particles
    inside are re-clustered per component.  Returns the new state and the overall fraction
    of particles inside.
    """
    if state.particles is None or state.labels is None:
        raise ValueError("no posterior ensemble to fuse characteristics into")
    assert state.t_s is not None and state.mixture is not None  # a posterior ensemble has both
    inside = bounds.indicator(state.particles, state.t_s, sensor.site, sensor.model)
    frac_total = float(inside.mean())
    if not inside.any():
        raise BoundsInconsistent("no particle satisfies the characteristic bounds: refusing to fuse them")
    weights, means, covs, parts = [], [], [], []
    old_w = state.mixture.weights
    for i in np.unique(state.labels):
        sel = state.labels == i
        keep = sel & inside
        if np.count_nonzero(keep) < ensemble.min_points:
            continue
        frac_i = np.count_nonzero(keep) / np.count_nonzero(sel)
        w_i = (old_w[i] if i < old_w.size else 0.0) * frac_i
        cr = cluster_particles(state.particles[keep], rng, n_components=ensemble.fuse_components,
                               min_points=ensemble.min_points, fit_points=ensemble.cluster_fit_points)
        weights.append(w_i * cr.mixture.weights)
        means.append(cr.mixture.means)
        covs.append(cr.mixture.covs)
        parts.append((w_i, state.particles[keep], cr.labels))
    if not weights:
        raise BoundsInconsistent("too few particles inside the characteristic bounds to fuse them")
    post = GaussianMixture.from_components(np.concatenate(weights), np.concatenate(means), np.concatenate(covs),
                                           regularize=True)
    w = np.array([p[0] for p in parts])
    counts = rng.multinomial(ensemble.n_particles, w / w.sum())
    new_p, new_l, off = [], [], 0
    for (_wi, A, lab), c in zip(parts, counts, strict=True):
        if c:
            idx = rng.choice(A.shape[0], size=c, replace=c > A.shape[0])
            new_p.append(A[idx])
            new_l.append(lab[idx] + off)
        off += int(lab.max()) + 1
    new = replace(state, particles=np.concatenate(new_p), labels=np.concatenate(new_l), mixture=post,
                  characteristics_fused=True)
    return new, frac_total


def _fuse_after(new: FilterState, info: StepInfo, rng: np.random.Generator,
                ctx: StepContext) -> tuple[FilterState, StepInfo]:
    """Fuse ``ctx.bounds`` (if any) into a posterior ensemble, after the angles."""
    if ctx.bounds is None:
        return new, info
    new, frac = fuse_characteristics(new, ctx.bounds, ctx.sensor, ctx.ensemble, rng)
    assert new.mixture is not None  # the fused posterior
    return new, replace(info, fused=ctx.bounds.names, fused_fraction=frac, n_components=new.mixture.n_components)


# ------------------------------------------------------------------------------------ stages
#: the fewest particles with which :meth:`PGM2Stage._sheet_checked` measures a mixture's 0.999 level
#: (with N particles the level's resolution is 1/(N+1): a calibrated mixture has 1/(N+1) of its own
#: mass "above 0.999", 0.001 only from N = 1,000 on)
SHEET_MIN_PARTICLES = 1000


@dataclass(frozen=True)
class PGM2Stage:
    """Extended PGM-II: from the prior box at the first update, else from the clustered
    propagated particles; fuses ``ctx.bounds`` inside the update (``fuse_order`` "after":
    angles then bounds; "before": bounds then angles)."""

    config: PGM2Config = field(default_factory=PGM2Config)
    fuse_order: str = "after"
    name = "pgm2"

    def update(self, state, measurement, rng, ctx):
        particles, n_lost = propagate_particles(state, measurement.t_s, ctx)
        prior = ctx.ensemble.prior_box if particles is None else ctx.ensemble.cluster(
            particles, rng, self.config.prior_components).mixture
        return self.update_from(prior, state, measurement, rng, ctx, n_lost)

    def update_from(self, prior, state, measurement, rng, ctx, n_lost: int = 0, **info_fields):
        """The PGM-II update of ``prior`` (a mixture at the measurement epoch, or the prior box);
        ``info_fields`` are added to the :class:`StepInfo`."""
        meas, ens, bounds = measurement, ctx.ensemble, ctx.bounds
        indicator = None
        if bounds is not None:
            site, model, t_s = ctx.sensor.site, ctx.sensor.model, meas.t_s
            indicator = lambda x: bounds.indicator(x, t_s, site, model)  # noqa: E731
        res = pgm2_update(prior, meas, ctx.measurement_model(meas), ens.n_particles, rng, self.config, indicator=indicator,
                          order=self.fuse_order, cluster_fit_points=ens.cluster_fit_points,
                          max_samples_per_chain=LARGE_N_SAMPLES_PER_CHAIN if ens.large else None,
                          thin=LARGE_N_MCMC_THIN if ens.large else None)
        new = FilterState(meas.t_s, ctx.index, res.particles, res.labels, res.posterior,
                          state.characteristics_fused or bounds is not None)
        assert new.mixture is not None and new.particles is not None  # PGM-II's posterior ensemble
        info = StepInfo(meas.t_s, ctx.index, self.name, new.mixture.n_components, 0.0,
                        accept_rate=res.acceptance_rate, ess=res.ess, log_evidence=res.log_evidence,
                        n_particles=int(new.particles.shape[0]), n_lost=n_lost,
                        fused=bounds.names if bounds is not None else (),
                        fused_fraction=res.indicator_fraction if bounds is not None else None, **info_fields)
        if (self.config.sheet_check_mass < 1.0 and len(state.history) == 1 and state.n_updates == 1
                and state.history_prior is None and not new.characteristics_fused):
            return self._sheet_checked(new, info, state.history + (meas,), rng, ctx)
        return new, info

    def _sheet_checked(self, new: FilterState, info: StepInfo, history: tuple, rng: np.random.Generator,
                       ctx: StepContext) -> tuple[FilterState, StepInfo]:
        """The second update since the prior box: the PGM-II mixture against the exact posterior of the
        two observations (docs/RESULTS.md, "The exact two-observation posterior at update 2").  The
        PGM-II prior (the first update's particles propagated and clustered) is fat across the first
        observation's line of sight (its angles' chi2 ~1e4 over the step's particles on the L2), and the
        mixture then puts too low a density where its components are fattest (the slow, near states).
        The exact posterior's draws come from a generator jumped ahead of ``rng`` (2^127 steps; ``rng``
        itself does not advance), so a run where the check keeps the mixture is the one without it.
        Replaced when more than ``sheet_check_mass`` of the exact mass lies above the mixture's own
        0.999 level and the pool is usable (>= half the draws solved, ESS >= 10 % of them).  A
        numerical failure of the check (ValueError, LinAlgError, ArithmeticError, non-finite draws,
        share or mixture) keeps the PGM-II mixture, the run without the check, and names itself in
        ``sheet_skipped``, as does a share above the threshold on an unusable pool; programming
        errors propagate.  Below :data:`SHEET_MIN_PARTICLES` particles the check is skipped (and says
        so): the mixture's level is measured with its particles, and with N of them a point less dense
        than every one is at level N/(N+1), so a calibrated mixture's share above 0.999 is 1/(N+1),
        not 0.001 (0.005 at 200 particles: the threshold itself)."""
        mix, ens, cfg = new.mixture, ctx.ensemble, self.config
        assert mix is not None and new.particles is not None  # PGM-II's posterior ensemble
        jumped = getattr(rng.bit_generator, "jumped", None)   # PCG64 (the run's streams), MT19937, Philox
        if jumped is None:   # a bit generator that cannot jump: no side stream, no check
            return new, replace(info, sheet_replaced=False, sheet_skipped="the generator cannot jump")
        if new.particles.shape[0] < SHEET_MIN_PARTICLES:   # the 0.999 level is not resolved by fewer draws
            return new, replace(info, sheet_replaced=False,
                                sheet_skipped=f"{new.particles.shape[0]} particles cannot resolve the 0.999 level "
                                              f"(>= {SHEET_MIN_PARTICLES} needed)")
        side = np.random.Generator(jumped())
        hr = dict(rtol=ens.rtol, atol=ens.atol, dynamics=ctx.propagator, model_for=ctx.measurement_model)

        def kept(why: str, **fields) -> tuple[FilterState, StepInfo]:
            return new, replace(info, sheet_replaced=False, sheet_skipped=why, **fields)

        try:   # a numerical failure keeps the PGM-II mixture (``rng`` has not advanced): the run without it
            sp = two_observation_posterior(history, ctx.sensor, ens.prior_box, cfg.sheet_draws, side,
                                           rho_max_km=cfg.rho_max_km, **hr)
        except (ValueError, ArithmeticError) as exc:   # LinAlgError is a ValueError
            return kept(f"pool: {type(exc).__name__}")
        if sp.pool is None or sp.weights is None:
            return kept(f"no pool: {sp.reason}")
        if not (np.isfinite(sp.pool).all() and np.isfinite(sp.weights).all()):
            return kept("pool: non-finite draws or weights")
        try:
            above = mass_above_level(mix, new.particles, sp.pool, sp.weights)
        except (ValueError, ArithmeticError) as exc:
            return kept(f"share: {type(exc).__name__}")
        if not np.isfinite(above):
            return kept("share: non-finite")
        if not above > cfg.sheet_check_mass:
            return new, replace(info, sheet_mass_above=above, sheet_replaced=False)
        if not (sp.solved >= 0.5 and sp.ess >= 0.1 * cfg.sheet_draws):
            return kept(f"pool not usable: solved {sp.solved:.2f}, ESS {sp.ess:.0f}", sheet_mass_above=above)
        try:
            post, labels = sheet_mixture(sp, history, ctx.sensor, side, **hr)
            idx = side.choice(sp.pool.shape[0], size=ens.n_particles, p=sp.weights)
        except (ValueError, ArithmeticError) as exc:
            return kept(f"mixture: {type(exc).__name__}", sheet_mass_above=above)
        if not (np.isfinite(post.weights).all() and np.isfinite(post.means).all() and np.isfinite(post.covs).all()):
            return kept("mixture: non-finite", sheet_mass_above=above)
        particles, labels = sp.pool[idx], labels[idx]
        a = cfg.sheet_keep_share
        if a > 0.0:   # the defensive mixture: a share a of the weight and of the particles stays PGM-II's
            n_old = min(int(round(a * ens.n_particles)), new.particles.shape[0])
            keep = side.choice(new.particles.shape[0], size=n_old, replace=False)
            old_labels = new.labels[keep] if new.labels is not None else np.full(n_old, -1)
            post = GaussianMixture.from_components(np.concatenate([a * mix.weights, (1.0 - a) * post.weights]),
                                                   np.concatenate([mix.means, post.means]),
                                                   np.concatenate([mix.covs, post.covs]))
            particles = np.concatenate([new.particles[keep], particles[: ens.n_particles - n_old]])
            labels = np.concatenate([old_labels, np.where(labels >= 0, labels + mix.n_components, -1)
                                     [: ens.n_particles - n_old]])
        new = replace(new, particles=particles, labels=labels, mixture=post)
        return new, replace(info, n_components=post.n_components, n_particles=ens.n_particles,
                            sheet_mass_above=above, sheet_replaced=True)


@dataclass(frozen=True)
class PGM1Stage:
    """PGM-I: cluster the propagated particles (the prior box sampled at a first update), gate the
    innovation, update every component with ``variant`` (:class:`~hpgm_ros.filters.pgm1.EnKF`,
    ``EKF``, ``UKF``), then map (``posterior="transform"``) or redraw (``"resample"``) the
    particles.  ``n_components`` overrides the shared clustering (1: the pgm2-enkf baseline).

    ``fallback`` (a :class:`PGM2Stage`, None = none): when the components whose angles are not
    linear across their particles (:func:`~hpgm_ros.filters.pgm1.linearization_error` above
    ``max_linearization_error`` measurement sigmas) carry more than ``nonlinear_weight`` of the
    Kalman posterior's weight, the Kalman update is discarded and the same clustered prior is
    updated by the fallback PGM-II instead (reported as its stage, ``pgm2``; its posterior keeps
    PGM-II's components: clustered back into ``n_components`` the L2 refit after it was refused at
    updates 4-5 instead of accepted at 4, at the same cost).  A Kalman gain
    across such a component maps its particles onto a Gaussian that misses the observation by
    many sigma (measured: median 16 sigma on the real-sky NRHO's first PGM-I update), and the
    later, nearly linear updates only narrow that wrong posterior (docs/RESULTS.md, "Honest
    mid-pass")."""

    variant: object = field(default_factory=EnKF)
    posterior: str = "resample"
    n_components: int | None = None
    name: str = "pgm1"
    fallback: "PGM2Stage | None" = None
    max_linearization_error: float = math.inf
    nonlinear_weight: float = 0.01

    def __post_init__(self) -> None:
        if not self.max_linearization_error > 0.0 or not 0.0 <= self.nonlinear_weight < 1.0:
            raise ValueError("PGM1Stage: max_linearization_error > 0 and nonlinear_weight in [0, 1) required")
        object.__setattr__(self, "variant", kalman_variant(self.variant))
        if self.posterior not in PGM1_POSTERIORS:
            raise ValueError(f"pgm1.posterior must be one of {PGM1_POSTERIORS}, got {self.posterior!r}")

    def update(self, state, measurement, rng, ctx):
        meas, ens, sensor = measurement, ctx.ensemble, ctx.measurement_model(measurement)
        particles, n_lost = propagate_particles(state, meas.t_s, ctx)
        if particles is None:  # pure PGM-I: cluster the uniform prior box (Fig. 12a)
            particles = ens.prior_box.sample(ens.n_particles, rng)
        cr = ens.cluster(particles, rng, self.n_components)
        gate_d2 = gate_sig = gate_inn = zp = None
        if state.particles is not None:  # a predicted mixture exists: innovation gate
            # h of every particle, once: the gate, the EnKF and the linearity check use the same rows
            zp = sensor.for_site(meas.site).predict(particles, meas.t_s)
        # each component's particles (and angles) gathered once for the gate, EnKF, check, transform
        rows = ComponentRows(cr.labels, cr.mixture.n_components, particles, zp)
        if zp is not None:
            gate = innovation_test(cr.mixture, meas.t_s, meas.z, meas.sigma_rad, sensor, particles, cr.labels,
                                   site=meas.site, particle_z=zp, rows=rows)
            refused = gate_refusal(state, meas.t_s, ctx, self.name, gate.d2_min, n_lost)
            if refused is not None:
                return refused
            gate_d2, gate_sig, gate_inn = gate.d2_min, gate.sky_sigma_rad, gate.best_innovation()
        post, log_l = pgm1_update(cr.mixture, meas, sensor, variant=self.variant, particles=particles,
                                  labels=cr.labels, particle_z=zp, rows=rows)
        lin = {}
        if self.fallback is not None and math.isfinite(self.max_linearization_error):
            err = linearization_error(cr.mixture, particles, cr.labels, meas, sensor, particle_z=zp, rows=rows)
            w = post.weights[: err.size]
            bad = np.nan_to_num(err, nan=0.0) > self.max_linearization_error
            lin = dict(linearization_error=float(np.nanmax(np.where(w > 0, err, np.nan), initial=0.0)),
                       nonlinear_share=float(w[bad].sum()))
            if lin["nonlinear_share"] > self.nonlinear_weight:
                return self.fallback.update_from(cr.mixture, state, meas, rng, ctx, n_lost, gate_d2=gate_d2,
                                                 gate_sigma_rad=gate_sig, gate_innovation=gate_inn, **lin)
        if self.posterior == "transform":
            new_particles, labels = transform_particles(cr.mixture, post, particles, cr.labels,
                                                        ens.n_particles, rng, rows=rows)
        else:
            new_particles, labels = post.sample(ens.n_particles, rng, return_labels=True)
        with np.errstate(divide="ignore"):
            log_ev = float(logsumexp(np.log(cr.mixture.weights) + log_l))
        new = FilterState(meas.t_s, ctx.index, new_particles, labels, post, state.characteristics_fused)
        info = StepInfo(meas.t_s, ctx.index, self.name, new.mixture.n_components, 0.0, log_evidence=log_ev,
                        n_particles=int(new.particles.shape[0]), n_lost=n_lost, gate_d2=gate_d2,
                        gate_sigma_rad=gate_sig, gate_innovation=gate_inn, **lin)
        return _fuse_after(new, info, rng, ctx)


def ukf_predict(mean: np.ndarray, cov: np.ndarray, t0_s: float, t1_s: float, ctx: StepContext,
                params: UnscentedParams) -> tuple[np.ndarray, np.ndarray, int]:
    """Sigma points of N(mean, cov) (ECI km, km/s) propagated from ``t0_s`` to ``t1_s`` through the
    CR3BP: predicted mean (6,), covariance (6, 6) and the number of points that hit a body."""
    sp = sigma_points(mean, cov, params)
    prop = propagate_eci(sp.points, t0_s, t1_s, ctx.propagator, rtol=ctx.ensemble.rtol, atol=ctx.ensemble.atol,
                         backend=ctx.ensemble.backend)
    # A sigma point that hits the Earth or the Moon keeps its last state (the propagator stops
    # it there); the count is reported as StepInfo.n_lost: the single Gaussian of this baseline
    # is then far too wide to be trusted, which is the paper's point about PGM-II + UKF.
    m, P = weighted_moments(prop.states_eci, sp.wm, sp.wc)
    return m, 0.5 * (P + P.T), int(np.count_nonzero(~prop.ok))


@dataclass(frozen=True)
class UKFStage:
    """One Gaussian (the moment-matched estimate) tracked by a UKF whose sigma points are propagated
    through the CR3BP; particles are drawn from the posterior Gaussian for the record."""

    params: UnscentedParams = field(default_factory=UnscentedParams)
    name = "ukf"

    def update(self, state, measurement, rng, ctx):
        meas = measurement
        if state.mixture is None:
            raise RuntimeError("the UKF stage needs a previous estimate")
        mean, cov = state.mixture.moment_match()
        mean_p, cov_p, n_lost = ukf_predict(mean, cov, state.t_s, meas.t_s, ctx, self.params)
        m_post, P_post, log_l, nu, Pzz = kalman_update_gaussian(mean_p, cov_p, meas, ctx.measurement_model(meas),
                                                                 UKF(self.params))
        d2 = float(nu @ np.linalg.solve(Pzz, nu))
        refused = gate_refusal(state, meas.t_s, ctx, self.name, d2, n_lost)
        if refused is not None:
            return refused
        post = GaussianMixture.from_components([1.0], m_post[None], P_post[None], regularize=True)
        new_particles, labels = post.sample(ctx.ensemble.n_particles, rng, return_labels=True)
        new = FilterState(meas.t_s, ctx.index, new_particles, labels, post, state.characteristics_fused)
        info = StepInfo(meas.t_s, ctx.index, self.name, new.mixture.n_components, 0.0, log_evidence=log_l,
                        n_particles=int(new.particles.shape[0]), n_lost=n_lost, gate_d2=d2)
        return _fuse_after(new, info, rng, ctx)


@dataclass(frozen=True)
class KFBufferStage:
    """KF-PGM before its IOD: the observation is kept (``FilterState.pending``), no estimate yet."""

    config: KFPGMConfig = field(default_factory=KFPGMConfig)
    name = "kf_buffer"

    def update(self, state, measurement, rng, ctx):
        new = replace(state, n_updates=ctx.index, pending=state.pending + (measurement,), t_s=measurement.t_s)
        return new, StepInfo(measurement.t_s, ctx.index, self.name, 0, 0.0)


@dataclass(frozen=True)
class KFIODStage:
    """KF-PGM's kinematic-fit IOD through the buffered observations and this one, clustered into the
    first mixture.  Characteristic bounds are left for the next (PGM-I) update."""

    config: KFPGMConfig = field(default_factory=KFPGMConfig)
    name = "kf_iod"

    def update(self, state, measurement, rng, ctx):
        meas, ens = measurement, ctx.ensemble
        particles = kinematic_fit_iod(state.pending + (meas,), ctx.measurement_model(meas), ens.n_particles, rng,
                                      self.config.poly_degree, self.config.range_km)
        cr = ens.cluster(particles, rng)
        new = FilterState(meas.t_s, ctx.index, particles, cr.labels, cr.mixture, state.characteristics_fused, ())
        return new, StepInfo(meas.t_s, ctx.index, self.name, cr.mixture.n_components, 0.0,
                             n_particles=particles.shape[0])


def _from_weighted_pool(new: FilterState, pool: np.ndarray, weights: np.ndarray, rng: np.random.Generator,
                        ens: EnsembleSettings) -> FilterState:
    """``new`` with a weighted pool (P, 6) (ECI km, km/s; ``weights`` summing to 1) as its posterior:
    the mixture clustered from the weighted pool, then ``ens.n_particles`` particles resampled from
    it with their clusters' labels (both from ``rng``, in that order)."""
    cr = cluster_particles(pool, rng, weights=weights, n_components=ens.n_components, min_points=ens.min_points,
                           fit_points=ens.cluster_fit_points)
    idx = rng.choice(pool.shape[0], size=ens.n_particles, p=weights)
    return replace(new, particles=pool[idx], labels=cr.labels[idx], mixture=cr.mixture)


def floor_beyond_cap(mean: np.ndarray, cov: np.ndarray, floor_mean: np.ndarray, floor_cov: np.ndarray,
                     level: float, added: np.ndarray | None = None, exclusion: bool = True) -> bool:
    """Whether a refused fit's floor ``(floor_mean, floor_cov)`` (ECI km, km/s) is applied beyond the
    covering's cap to a posterior of moment-matched ``(mean, cov)``
    (:class:`~hpgm_ros.filters.refine.RefineConfig` ``floor_beyond_cap_level``): the posterior
    excludes the fit's mean (squared Mahalanobis distance under ``cov`` above the chi-square(6)
    quantile of ``level``) while the two are the same solution (under ``cov + floor_cov`` at or
    below it), and, given the covariance ``added`` the widening would add, the widened posterior
    ``cov + added`` no longer excludes it (the offset lies along the directions it widens, not
    along others).  ``exclusion`` False (``RefineConfig.floor_beyond_cap_always``): the first
    condition is dropped, the association and the widened posterior's hold on the fit's mean
    remain.  False for ``level`` >= 1 or a singular covariance."""
    if not level < 1.0:
        return False
    q = float(chi2_dist.ppf(level, mean.shape[0]))
    e = np.asarray(floor_mean, dtype=float) - mean
    d = np.sqrt(np.diag(cov))

    def d2(C: np.ndarray) -> float:   # scaled by the posterior's sigmas (entries 1e12 apart in km, km/s)
        y = e / d
        return float(y @ np.linalg.solve(C / np.outer(d, d), y))

    try:
        return ((not exclusion or d2(cov) > q) and q >= d2(cov + floor_cov)
                and (added is None or q >= d2(cov + added)))
    except np.linalg.LinAlgError:
        return False


@dataclass(frozen=True)
class RefineStage:
    """Another stage's update, then a refinement of its posterior over the whole observation
    history (:mod:`hpgm_ros.filters.refine`: multi-start Levenberg-Marquardt from every posterior
    component mean, through the filter's own propagator and its STM).

    When the fit is accepted (chi-square test of the residuals, quadratic chi2 at the sigma
    points, the accepted starts carrying ``config.min_coverage`` of the weight) the posterior
    becomes the refined Gaussian(s) and the particles are drawn from it; otherwise the inner
    stage's posterior stands.  Reports the inner stage's ``name`` (``StepInfo.refined`` says
    whether the fit replaced it).  Needs ``state.history`` (kept by ``Filter.update``).

    Cost (``scripts/refine_cost.py``, docs/RESULTS.md "Cost at a dense cadence"): one propagation
    per history interval per Levenberg-Marquardt iteration, ~0.02-0.06 s of CPU per observation in
    the history.  Two bounds, neither reached by the paper's scenarios (<= 16 observations):

    * *thinning*: with M >= 2 ``refit_span`` observations in the history the fit is tried only
      when M is a multiple of ``M // refit_span`` (``refine_reason`` "thinned"; the inner stage's
      posterior stands in between), so its cost averaged over updates stays that of about
      ``refit_span`` observations however long the history; and at the first observation after a
      gap longer than ``config.refit_after_gap_s`` (a new pass: one more fit per pass);
    * *history full*: once the history holds ``config.max_history`` observations, each observation
      pushed out of it is folded into ``FilterState.history_prior``
      (:func:`~hpgm_ros.filters.refine.fold_into_prior`: linearised at the estimate of the time it
      is dropped, square-root information form), which every later fit includes as a Gaussian
      prior term, so the fit keeps the information of every observation so far while its cost
      stays that of ``max_history`` observations (the thinning counts every observation seen).
      A state whose history was cut without that prior (restored from a store that did not keep
      it) refuses the fit instead (``refine_reason`` "history full"): over a truncated history
      with the flat prior box it would ignore the dropped observations' information (measured:
      3-15x the bound).  A manoeuvre re-acquisition (the tracking session) drops the history and
      puts a prior in its place that counts the updates it replaces (the re-acquired estimate, or
      no rows: ``MonitorConfig.refit_after_maneuver``), so the check passes and the fit resumes.

    A fit that fails numerically (``LinAlgError``, e.g. an ill-conditioned ``J^T J`` over a short
    arc at a dense cadence) is refused the same way: the observation the inner stage fused is never
    lost to the refinement.

    After an update the inner stage handed to its fallback (a nonlinear PGM-I update done by
    PGM-II, reported under the fallback's name) the fit gets ``config.max_iterations`` and no
    undecided-start extension (``RefineConfig.max_iterations_undecided``): the posterior is then
    PGM-II's, 25-36 components spread along the nonlinear direction, and the extension (made for
    one slow start or one lost on a body) iterated ~20 far starts 80 more times through the
    history's gaps: on the L2 (seed 1, 5,000 particles) 113 of the 145 s of CPU of such an update,
    and its refit was still refused at updates 4-5 (docs/RESULTS.md, "Honest mid-pass", Fix 4).
    The fallback's posterior (consistent) stands instead.

    A fit refused because its chi2 is not quadratic (``RefineConfig.floor_refused``) still has a
    start that passed the residual test; its batch posterior (the Laplace covariance with the prior
    box's information while the history starts at the first observation, covered) is a floor: the
    inner stage's posterior that stands is convolved with the Gaussian of the spread it lacks until
    its covariance covers it (``StepInfo.refine_widening``; docs/RESULTS.md, "Honest mid-pass", Fix 6),
    by a factor of at most ``cover_max_inflation`` unless, over a fit of at least
    ``RefineConfig.floor_beyond_cap_min_observations`` observations, the posterior excludes the fit's
    mean while the two are one solution (``RefineConfig.floor_beyond_cap_level``,
    :func:`floor_beyond_cap`; ``StepInfo.cover_floor_factor``).
    So does an accepted fit refused by the particle check (``RefineConfig.particle_check``: the
    inner stage's posterior particles, weighted by the batch likelihood over that posterior's
    density, spread far beyond the fit's covariance; docs/RESULTS.md, "An accepted refit narrower
    than its own likelihood"), and one of few observations refused by the tail check
    (``RefineConfig.tail_check_level``: that weighted sample holds many times the Gaussian's mass
    beyond the fit's ellipsoid; ``StepInfo.refine_tail``; or the batch likelihood's other minima
    found from those particles do: ``StepInfo.refine_modes``).
    """

    inner: Stage = field(default_factory=lambda: PGM1Stage(posterior="transform"))
    config: RefineConfig = field(default_factory=RefineConfig)
    #: history length above which the fit is thinned (see above); >= 1
    refit_span: int = 32
    #: ``pgm1.kernel_bandwidth``: kernel shrinkage of a PGM-I mixture that stands (see
    #: :meth:`_standing`); 0 = off
    kernel_bandwidth: float = 0.0

    def __post_init__(self) -> None:
        if self.refit_span < 1:
            raise ValueError(f"refit_span must be >= 1, got {self.refit_span}")
        if not 0.0 <= self.kernel_bandwidth < math.inf:
            raise ValueError(f"kernel_bandwidth must be finite and >= 0, got {self.kernel_bandwidth}")

    def _standing(self, new: FilterState, info: StepInfo) -> tuple[FilterState, StepInfo]:
        """The inner stage's PGM-I posterior stands (no accepted refit): its mixture smoothed by
        :func:`~hpgm_ros.filters.mixture.kernel_shrink` with Silverman's ``h^2`` of its effective
        component count (:func:`~hpgm_ros.filters.mixture.silverman_h2`, times
        ``kernel_bandwidth`` squared).  Mean and covariance are kept, the particles are not
        touched.  Why: at a 60 s cadence the components of the PGM-I mixture (k-means slabs of a
        cloud ~1e5 km long along the range) drift apart over tens of small updates by 10-20 of
        their own widths along the range while the truth stays inside the cloud's spread, between
        them (measured: its d2 to every component 30-100 where the moment-matched NEES is 5-20;
        docs/RESULTS.md, "Kernel shrinkage of a standing PGM-I mixture at 60 s").  Unchanged
        (bit for bit) when off, after a PGM-II fallback (its own posterior), or for a
        one-component mixture."""
        mix = new.mixture
        if (not self.kernel_bandwidth > 0.0 or mix is None or mix.n_components < 2
                or info.stage != self.inner.name or not isinstance(self.inner, PGM1Stage)):
            return new, info
        w = mix.weights
        h2 = silverman_h2(1.0 / float(w @ w), mix.dim, self.kernel_bandwidth)
        if h2 <= 0.0:
            return new, info
        return replace(new, mixture=kernel_shrink(mix, h2)), replace(info, kernel_h2=h2)

    @property
    def name(self) -> str:
        return self.inner.name

    def _widened(self, state, floor_cov: np.ndarray, rng: np.random.Generator, floor_mean: np.ndarray | None = None):
        """``(state', factor)``: the posterior convolved with the Gaussian ``N(0, Q)`` of the spread
        it lacks, ``Q`` the smallest with ``P + Q >= floor_cov`` (``P`` its covariance;
        :func:`~hpgm_ros.filters.refine.spread_to_cover`): every component's covariance grows by
        ``Q`` (means, weights kept) and every particle moves by a draw of ``N(0, Q)`` from ``rng``.
        Unchanged (no draw, factor 1.0) when the largest variance factor is at most
        ``config.cover_min_inflation`` or above ``config.cover_max_inflation`` (unless, given the
        floor's ``floor_mean``, :func:`floor_beyond_cap` holds), or (factor None) when ``P`` is not
        positive definite."""
        mix = state.mixture
        m, P = mix.moment_match()
        try:
            S, factor = spread_to_cover(P, floor_cov)
        except np.linalg.LinAlgError:
            return state, None
        cfg = self.config
        Q = S @ S.T
        if not cfg.cover_min_inflation < factor <= cfg.cover_max_inflation and not (
                factor > cfg.cover_max_inflation and floor_mean is not None
                and floor_beyond_cap(m, P, floor_mean, floor_cov, cfg.floor_beyond_cap_level, added=Q,
                                     exclusion=not cfg.floor_beyond_cap_always)):
            # beyond the covering's own bound the fit's Laplace posterior does not describe the
            # data (a range still unresolved: measured 22-84 after 4-5 observations), and a PGM-I
            # update across components that wide misplaced the next posteriors (NRHO seed 5: HPD
            # 1.0000 at updates 6-7 after a widening of 84 at 4): the posterior stands, unless over a
            # long arc the two are one solution (and, with floor_beyond_cap_always off, it excludes
            # the fit's mean: floor_beyond_cap)
            return state, 1.0
        post = GaussianMixture(mix.weights, mix.means, mix.covs + 0.5 * (Q + Q.T)[None])
        particles = state.particles + rng.standard_normal(state.particles.shape) @ S.T
        return replace(state, mixture=post, particles=particles), factor

    def _prior_after(self, state, measurement, ctx) -> tuple[HistoryPrior | None, str]:
        """The history prior once ``measurement`` is appended (the observations pushed out of the
        history folded in), and "" or why no fit can use it."""
        prior = state.history_prior
        n_drop = len(state.history) + 1 - self.config.max_history
        if state.n_updates > len(state.history) + (prior.n_observations if prior is not None else 0):
            return prior, (f"history full ({self.config.max_history} observations) and the information of "
                           "the observations dropped from it was not kept: a fit over fewer would discard it")
        if n_drop <= 0:
            return prior, ""
        mean, _ = state.mixture.moment_match()
        ens = ctx.ensemble
        try:
            prior = fold_into_prior(prior, state.history[:n_drop], mean, state.t_s, ctx.sensor, rtol=ens.rtol,
                                    atol=ens.atol, dynamics=ctx.propagator, model_for=ctx.measurement_model)
        except np.linalg.LinAlgError as exc:
            return None, f"history full and its dropped observations could not be folded into a prior ({exc})"
        return prior, ""

    def update(self, state, measurement, rng, ctx):
        new, info = self.inner.update(state, measurement, rng, ctx)
        if info.gated or new.mixture is None:
            return new, info
        prior, why = self._prior_after(state, measurement, ctx)
        # a prior that could not be formed: the dropped information is lost, no later fit may run
        new = replace(new, history_prior=prior)
        if why:
            return self._standing(new, replace(info, refined=False, refine_reason=why))
        history = (state.history + (measurement,))[-self.config.max_history:]
        # every observation in the fit (a prior of no rows counts observations the fit does not see)
        m = len(history) + (prior.n_observations if prior is not None and prior.rows else 0)
        every = m // self.refit_span if m >= 2 * self.refit_span else 1
        new_pass = 0.0 < self.config.refit_after_gap_s < measurement.t_s - state.t_s
        if m % every and not new_pass:
            return self._standing(new, replace(info, refined=False, refine_reason=f"thinned ({m} observations: "
                                  f"refit every {every}th)"))
        ens, mix = ctx.ensemble, new.mixture
        config = self.config
        if info.stage != self.inner.name:   # the inner stage fell back (PGM-I -> PGM-II): no undecided extension
            config = replace(config, max_iterations_undecided=config.max_iterations)
        if (2 * len(history) == 6 and len(history) < config.min_observations and prior is None
                and state.n_updates == len(state.history) and config.root_hpd < 1.0):
            return self._root_checked(new, info, measurement, history, rng, ctx)
        try:
            # the prior box as a Gaussian at the first epoch (the floor of a refused fit only), while
            # the history still starts at the first observation
            box = (box_prior(ens.prior_box, history[0].t_s)
                   if prior is None and state.n_updates == len(state.history)
                   and (config.floor_refused or config.particle_check > 0) else None)
            res = refine_mixture(mix.weights, mix.means, measurement.t_s, history, ctx.sensor, config,
                                 rtol=ens.rtol, atol=ens.atol, dynamics=ctx.propagator,
                                 model_for=ctx.measurement_model, particles=new.particles, labels=new.labels,
                                 covs=mix.covs, prior=prior, box=box, proposal=mix)
        except np.linalg.LinAlgError as exc:  # e.g. a fit's Laplace covariance not positive definite on a short arc
            return self._standing(new, replace(info, refined=False, refine_reason=f"fit numerically singular ({exc})"))
        chi2 = res.chi2 if math.isfinite(res.chi2) else None
        if res.weights is None:
            info = replace(info, refined=False, refine_reason=res.reason, refine_chi2=chi2,
                           refine_tail=res.tail if math.isfinite(res.tail) else None,
                           refine_modes=res.modes if math.isfinite(res.modes) else None,
                           refine_all_rejected=res.all_rejected,
                           refine_prior_chi2=res.prior_chi2 if math.isfinite(res.prior_chi2) else None)
            if res.floor is not None:
                # beyond the cap only over a long arc (floor_beyond_cap_min_observations): the history
                # and the observations folded into its prior, not a re-acquisition prior's updates
                arc = len(history) + (prior.n_observations if prior is not None and prior.rows
                                      and prior.check_level == 0.0 else 0)
                beyond = arc >= config.floor_beyond_cap_min_observations
                if beyond and config.floor_resample_draws > 0:
                    done = self._floor_resampled(new, info, res.floor, history, prior, box, rng, ctx)
                    if done is not None:
                        return self._standing(*done)
                new, factor = self._widened(new, res.floor[1], rng, floor_mean=res.floor[0] if beyond else None)
                info = replace(info, refine_widening=factor, cover_floor_factor=(
                    factor if factor is not None and factor > config.cover_max_inflation else None))
            return self._standing(new, info)
        post = GaussianMixture.from_components(res.weights, res.means, res.covs, regularize=True)
        particles, labels = post.sample(ens.n_particles, rng, return_labels=True)
        new = replace(new, particles=particles, labels=labels, mixture=post)
        return new, replace(info, n_components=post.n_components, n_particles=int(particles.shape[0]),
                            refined=True, refine_chi2=chi2, refine_inflation=res.inflation)


    def _floor_resampled(self, new: FilterState, info: StepInfo, floor: tuple[np.ndarray, np.ndarray], history: tuple,
                         prior: HistoryPrior | None, box: HistoryPrior | None, rng: np.random.Generator,
                         ctx: StepContext) -> tuple[FilterState, StepInfo] | None:
        """A refused fit over a long arc whose floor ``(x*, F)`` the standing posterior lacks by more
        than ``cover_max_inflation`` while the two are one solution (the association half of
        :func:`floor_beyond_cap` at 0.999): the posterior becomes the batch posterior of the history,
        importance-sampled on its particles and ``RefineConfig.floor_resample_draws`` draws of the
        floor (:func:`~hpgm_ros.filters.refine.floor_resample_pool`), the particles resampled from the
        weighted pool and the mixture clustered from it (as :meth:`_root_checked` does).  Over tens of
        small PGM-I updates the recursive cloud drifts and contracts where the data have not resolved
        the range; widening it about its own mean covers the data's spread but not its place
        (docs/RESULTS.md, "The batch posterior in place of a standing mixture the data's floor exceeds
        beyond the cap").  Every draw comes from a generator jumped ahead of ``rng`` (``rng`` does not
        advance).  None (nothing changed) where the gate does not hold, the bit generator cannot
        jump, or the weights' effective sample size is below :data:`PARTICLE_CHECK_MIN_ESS`."""
        mix, ens, cfg = new.mixture, ctx.ensemble, self.config
        assert mix is not None and new.particles is not None
        m, P = mix.moment_match()
        x_f, F = floor
        try:
            _, factor = spread_to_cover(P, F)
        except np.linalg.LinAlgError:
            return None
        if not (factor > cfg.cover_max_inflation and floor_beyond_cap(m, P, x_f, F, 0.999, exclusion=False)):
            return None
        jumped = getattr(rng.bit_generator, "jumped", None)
        if jumped is None:
            return None
        side = np.random.Generator(jumped())
        hr = dict(rtol=ens.rtol, atol=ens.atol, dynamics=ctx.propagator, model_for=ctx.measurement_model, prior=prior)
        try:
            pool, w, ess = floor_resample_pool(mix, new.particles, x_f, F, history[-1].t_s, history, ctx.sensor, hr, box,
                                               cfg.floor_resample_draws, side)
        except (ValueError, ArithmeticError):   # LinAlgError is a ValueError: keep the widening
            return None
        if not ess >= PARTICLE_CHECK_MIN_ESS:
            return None
        try:
            new = _from_weighted_pool(new, pool, w, side, ens)
        except (ValueError, ArithmeticError):
            return None
        assert new.mixture is not None
        return new, replace(info, n_components=new.mixture.n_components, n_particles=ens.n_particles,
                            refine_widening=1.0, floor_resampled_ess=ess)

    def _root_checked(self, new: FilterState, info: StepInfo, measurement: AnglesMeasurement, history: tuple,
                      rng: np.random.Generator, ctx: StepContext) -> tuple[FilterState, StepInfo]:
        """Three observations since the prior box: too few for the fit, exactly enough for the data's
        own solution; the inner stage's posterior stands unless it puts that root above
        ``RefineConfig.root_hpd``, then the exact posterior of the three observations replaces it
        (:func:`~hpgm_ros.filters.refine.root_posterior`; the particles resampled from its pool, the
        mixture clustered from the weighted pool).  ``refine_reason`` says which."""
        ens, mix = ctx.ensemble, new.mixture
        assert mix is not None and new.particles is not None  # the inner stage's posterior ensemble
        try:
            rp = root_posterior(mix, new.particles, measurement.t_s, history, ctx.sensor, self.config,
                                ens.prior_box, rng, rtol=ens.rtol, atol=ens.atol, dynamics=ctx.propagator,
                                model_for=ctx.measurement_model)
        except np.linalg.LinAlgError:   # a singular Jacobian on the way: the generator is restored, nothing changes
            return new, replace(info, refined=False, refine_reason="too few observations")
        if rp.pool is None or rp.weights is None:   # the inner stage's posterior and step record, bit for bit
            return new, replace(info, refined=False, refine_reason="too few observations")
        new = _from_weighted_pool(new, rp.pool, rp.weights, rng, ens)
        assert new.mixture is not None
        branches = ""
        if rp.roots is not None and rp.shares is not None and rp.branch_mass is not None and rp.roots.shape[0] > 1:
            branches = (f"; {rp.roots.shape[0]} roots, draws " + "/".join(f"{s:.3f}" for s in rp.shares)
                        + ", pool mass " + "/".join(f"{m:.3f}" for m in rp.branch_mass))
        return new, replace(info, n_components=new.mixture.n_components, n_particles=ens.n_particles, refined=False,
                            refine_reason=f"too few observations; the data's root at HPD {rp.root_hpd:.4f} of the "
                            f"posterior: replaced by the exact posterior of the three observations (ESS "
                            f"{rp.ess:.0f}, {rp.solved:.3f} of the draws solved{branches})")


@dataclass(frozen=True)
class Schedule:
    """A method as a sequence of stages: ``phases`` = ((count, stage), ...), ``count`` updates of
    each in turn; the last phase's count is None (it runs for ever)."""

    phases: tuple[tuple[int | None, Stage], ...]

    def __post_init__(self) -> None:
        if not self.phases or self.phases[-1][0] is not None:
            raise ValueError("a schedule needs phases and its last phase must be open-ended (count None)")
        if any(c is None or c < 1 for c, _ in self.phases[:-1]):
            raise ValueError("every phase but the last needs a count >= 1")

    @property
    def keeps_history(self) -> bool:
        """True when a stage refines over the observation history (``FilterState.history``)."""
        return any(isinstance(st, RefineStage) for _, st in self.phases)

    def stage(self, k: int) -> Stage:
        """The stage of the k-th update (1-based)."""
        if k < 1:
            raise ValueError(f"updates are numbered from 1, got {k}")
        for count, stage in self.phases:
            if count is None or k <= count:
                return stage
            k -= count
        raise AssertionError("unreachable: the last phase is open-ended")  # pragma: no cover
