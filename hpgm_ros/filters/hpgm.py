"""H-PGM (paper Algorithm 3) and the section-5 baselines as one filter driver.

The update variants are stages (:mod:`hpgm_ros.filters.stages`, one class each); a method is a
:class:`~hpgm_ros.filters.stages.Schedule` of stages (:func:`schedule_for`), and
:meth:`Filter.update` checks the observation, picks the stage, runs it and times it.

A filter is a frozen :class:`FilterConfig` plus a measurement model; its estimate is a frozen
:class:`FilterState`; :meth:`Filter.update` returns a *new* state and a :class:`StepInfo`
(diagnostics as data), mutating nothing.  All randomness comes from the ``rng`` argument.

Methods (``FilterConfig.method``):

``hpgm``      the paper's H-PGM (Algorithm 3): extended PGM-II for the first ``n_pgm2`` updates
              (from the uniform prior box), PGM-I after. What reproduces the paper
              (``reproduce``, docs/ACCEPTANCE.md) names it explicitly.
``hpgm-refine`` the default (:data:`DEFAULT_METHOD`): H-PGM with each PGM-I posterior refined over
              the whole observation history (:class:`~hpgm_ros.filters.stages.RefineStage`): at
              the Cramer-Rao bound, docs/RESULTS.md "Where the information goes"; its cost at a
              dense cadence is bounded (:class:`~hpgm_ros.filters.stages.RefineStage`: thinned
              above 64 observations, over the latest ``refine.max_history`` plus a prior of the
              dropped ones; ``scripts/refine_cost.py``).  Its nonlinear PGM-I updates fall back to
              PGM-II (``pgm1.max_linearization_error``) and its PGM-II prior after the first update
              has 4 x ``n_components`` Gaussians (:attr:`FilterConfig.pgm2_prior_components`).
``pgm2``      extended PGM-II at every update.
``pgm1``      PGM-I at every update, starting from the uniform prior box clustered into a mixture
              (the paper's "purely recursive PGM-I", section 5, Fig. 12).
``pgm2-ukf``  PGM-II for ``n_pgm2`` updates, then one Gaussian tracked by a UKF whose sigma
              points are propagated through the CR3BP.
``pgm2-enkf`` PGM-II for ``n_pgm2`` updates, then PGM-I with a single component (an EnKF-type
              update of one Gaussian).
``kfpgm``     the authors' KF-PGM: kinematic-fit IOD through the first ``kf.fit_observations``
              observations (range drawn uniformly in ``kf.range_km`` along each noisy line of
              sight, polynomial fits of x, y, z in time of degree ``kf.poly_degree``, velocity from
              the derivative, at the last fitted epoch), then PGM-I.

Characteristic bounds (section 4.3) named in ``FilterConfig.fuse`` are fused once, right after
the first measurement update, at that update's epoch (``fuse_order`` "after": angles then
bounds; "before": bounds then angles).  If bounds are only supplied later they are fused at the
next update, on the posterior ensemble of that update (see :meth:`Filter.fuse_characteristics`).
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any, Callable

import numpy as np

from hpgm_ros.astro.dynamics import BACKENDS, default_backend, warm_up
from hpgm_ros.astro.propagation import CR3BPModel
from hpgm_ros.astro.protocols import DynamicsModel
from hpgm_ros.filters import clustering_jit
from hpgm_ros.filters.kfpgm import KFPGMConfig, kinematic_fit_iod
from hpgm_ros.filters.pgm1 import (
    DEFAULT_MAX_LINEARIZATION_ERROR,
    PGM1_POSTERIORS,
    PGM1Config,
    kalman_variant,
    transform_particles,
)
from hpgm_ros.filters.pgm2 import PGM2Config
from hpgm_ros.filters.priors import UniformBox, UniformCharacteristics
from hpgm_ros.filters.refine import RefineConfig
from hpgm_ros.filters.sigma_points import UnscentedParams
from hpgm_ros.filters.stages import (
    EnsembleSettings,
    FilterState,
    KFBufferStage,
    KFIODStage,
    PGM1Stage,
    PGM2Stage,
    RefineStage,
    Schedule,
    StepContext,
    StepInfo,
    UKFStage,
    fuse_characteristics,
)
from hpgm_ros.sensors.angles import make_angles_model
from hpgm_ros.sensors.characteristics import CHARACTERISTICS
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["METHODS", "METHOD_DEFINITIONS", "MethodDefinition", "DEFAULT_METHOD", "PGM1_POSTERIORS", "FilterConfig",
           "NESTED_SETTINGS", "RUNTIME_ONLY_SETTINGS", "FINGERPRINT_VERSION",
           "FilterState", "StepInfo", "Filter", "schedule_for", "kinematic_fit_iod", "transform_particles"]

@dataclass(frozen=True)
class MethodDefinition:
    """One filter method: its ``name`` (``FilterConfig.method``) and how its stage schedule is made,
    ``schedule(config, pgm2_stage, kalman_variant) -> Schedule`` (module docstring; the PGM-II stage
    and the PGM-I variant are made once by :func:`schedule_for`, which validates them for every method)."""

    name: str
    schedule: Callable[..., Schedule]


def _hpgm_pgm1(config, pgm2, variant) -> PGM1Stage:
    """H-PGM's PGM-I stage; its nonlinear updates fall back to PGM-II when ``max_linearization_error``
    is finite."""
    pgm1 = PGM1Stage(variant, config.pgm1.posterior)
    if math.isfinite(config.max_linearization_error):
        pgm1 = replace(pgm1, fallback=pgm2, max_linearization_error=config.max_linearization_error,
                       nonlinear_weight=config.pgm1.nonlinear_weight)
    return pgm1


def _hpgm_schedule(config, pgm2, variant) -> Schedule:
    return Schedule(((config.n_pgm2, pgm2), (None, _hpgm_pgm1(config, pgm2, variant))))


def _hpgm_refine_schedule(config, pgm2, variant) -> Schedule:
    return Schedule(((config.n_pgm2, pgm2), (None, RefineStage(_hpgm_pgm1(config, pgm2, variant), config.refine,
                                                               kernel_bandwidth=float(config.pgm1.kernel_bandwidth)))))


def _kfpgm_schedule(config, pgm2, variant) -> Schedule:
    n = config.kf.fit_observations
    return Schedule(((n - 1, KFBufferStage(config.kf)), (1, KFIODStage(config.kf)),
                     (None, PGM1Stage(variant, "resample"))))


#: The methods by name, in the order the CLIs list them (a new method is one more definition).
METHOD_DEFINITIONS: dict[str, MethodDefinition] = {d.name: d for d in (
    MethodDefinition("hpgm", _hpgm_schedule),
    MethodDefinition("hpgm-refine", _hpgm_refine_schedule),
    MethodDefinition("pgm1", lambda config, pgm2, variant: Schedule(((None, PGM1Stage(variant, "resample")),))),
    MethodDefinition("pgm2", lambda config, pgm2, variant: Schedule(((None, pgm2),))),
    MethodDefinition("pgm2-ukf", lambda config, pgm2, variant: Schedule(((config.n_pgm2, pgm2),
                                                                         (None, UKFStage(config.ukf))))),
    MethodDefinition("pgm2-enkf", lambda config, pgm2, variant: Schedule((
        (config.n_pgm2, pgm2), (None, PGM1Stage("enkf", "resample", n_components=1, name="enkf"))))),
    MethodDefinition("kfpgm", _kfpgm_schedule),
)}
METHODS = tuple(METHOD_DEFINITIONS)
#: The method a user gets by default (FilterConfig, the tracker node, the experiment / track / demo
#: CLIs): H-PGM refined over the observation history, at the CRLB. The paper's own
#: H-PGM is ``"hpgm"``.
DEFAULT_METHOD = "hpgm-refine"

#: ``hpgm-refine``'s PGM-II prior (the propagated particles before a PGM-II update after the first)
#: is clustered into this many times ``n_components`` Gaussians (:attr:`FilterConfig.pgm2_prior_components`):
#: after the L2's one-day gap the 6 Gaussians of the default clustering put the posterior of update 2
#: 1.8e6 km from the truth (NEES 48-60 on 5 of 5 seeds), 24 did not (NEES 9-11; docs/RESULTS.md,
#: "Honest mid-pass").
PGM2_PRIOR_COMPONENTS_PER_COMPONENT = 4

#: The nested settings of :class:`FilterConfig`: field name -> its dataclass.
NESTED_SETTINGS = {"pgm1": PGM1Config, "pgm2": PGM2Config, "kf": KFPGMConfig, "ukf": UnscentedParams,
                   "refine": RefineConfig}
#: Settings that change how fast an estimate is computed, not what it means (like a thread count):
#: left out of :meth:`FilterConfig.fingerprint_dict`, so a saved state resumes under another backend.
RUNTIME_ONLY_SETTINGS = ("propagator", "large_n_threshold")
#: Layout version of :meth:`FilterConfig.fingerprint_dict` (the prefix of
#: :func:`hpgm_ros.tracking.persistence.config_fingerprint`): ``v2`` is the nested dataclass fields.
#: The unversioned fingerprints before it hashed a flat 21-key layout of the same settings.
FINGERPRINT_VERSION = "v2"


@dataclass(frozen=True)
class FilterConfig:
    """Every knob of the filter, validated at construction (each error names its parameter).

    Attributes
    ----------
    method : the filter method, one of :data:`METHODS` (default ``hpgm-refine``, H-PGM refined over
        the observation history; the paper's H-PGM is ``hpgm``).
    n_particles : particles propagated between updates.
    n_pgm2 : n_k, PGM-II updates before switching (hpgm, pgm2-ukf, pgm2-enkf).
    n_components : components of the prior mixture from clustering propagated particles.
    min_points : smallest cluster allowed by the clustering rule.
    pgm1 : PGM-I settings (:class:`~hpgm_ros.filters.pgm1.PGM1Config`): ``variant`` ("enkf",
        "ekf", "ukf"), ``posterior`` ("transform" or "resample"; H-PGM only, the baselines
        resample) and the PGM-II fallback of nonlinear updates (``max_linearization_error``,
        measurement sigmas; on by default for ``hpgm-refine`` only, :attr:`max_linearization_error`).
    pgm2 : PGM-II settings (chains, burn-in, thinning, evidence estimator, ...).
    kf : KF-PGM IOD settings (:class:`~hpgm_ros.filters.kfpgm.KFPGMConfig`: ``fit_observations``,
        ``poly_degree``, ``range_km``).
    refine : the full-history refinement of ``hpgm``'s PGM-I updates
        (:class:`~hpgm_ros.filters.refine.RefineConfig`; only ``hpgm-refine`` uses it; the refit
        runs over the latest ``max_history`` = 256 observations plus a square-root information
        prior of the dropped ones and is thinned above 64, :class:`~hpgm_ros.filters.stages.RefineStage`).
    ukf : sigma-point parameters of the pgm2-ukf baseline
        (:class:`~hpgm_ros.filters.sigma_points.UnscentedParams`: ``alpha``, ``beta``, ``kappa``).
    prior_position_km, prior_velocity_km_s : half-widths of the uniform prior box (ECI position, km;
        velocity, km/s).
    fuse : characteristic names (range, rates, energy, jacobi) fused after the first update.
    fuse_order : "after" (angles, then bounds) or "before".
    rtol, atol : propagator tolerances (nondimensional states).
    propagator : integrator backend of the propagator, ``numba`` (the default where numba
        imports: the DOP853 compiled per particle, 1.3-4x faster than numpy;
        :mod:`hpgm_ros.astro.dynamics_jit`) or ``numpy`` (the vectorised DOP853; the default
        where numba is missing); :func:`hpgm_ros.astro.dynamics.default_backend` picks it
        (``HPGM_PROPAGATOR`` overrides).  The two agree to the integration tolerance, not to
        the bit, so a run's numbers depend on it (docs/BENCHMARKS.md, "Propagator backends").
        Not part of :meth:`fingerprint_dict` (the persistence fingerprint), like a thread count.
    large_n_threshold : particle count above which the large-ensemble shortcuts apply (default
        50,000; :class:`~hpgm_ros.filters.stages.EnsembleSettings`): every clustering fits k-means
        to 20,000 distinct particles and assigns all of them to the nearest centre, and PGM-II
        runs enough MCMC chains that none keeps more than 25 samples.  At or below the
        threshold the filter runs exactly as before (bit for bit; ``test_filter_stages``).
        Measured effect at 10^5 particles: docs/RESULTS.md "Speed at 10^5 particles".  Not part
        of :meth:`fingerprint_dict` (the persistence fingerprint), like ``propagator``.
    gate_probability : innovation gate of the PGM-I / UKF / EnKF stages (:mod:`hpgm_ros.filters.gating`):
        an observation whose smallest component d2 exceeds the chi-square(2) quantile of this
        probability is not fused (the state is returned unchanged, ``StepInfo.gated``); 0 = no
        gate (d2 is still computed and reported as ``StepInfo.gate_d2``).

    Each stage's settings are its own dataclass (``pgm1=PGM1Config(variant="ekf")``), one name per
    knob; :meth:`from_dict` builds a configuration from nested mappings (JSON overrides, the
    node's dotted parameters).  H-PGM's ``pgm1.posterior``
    "transform" (default) maps each component's own propagated particles onto its Kalman
    posterior (keeps the cloud's non-Gaussian shape); "resample" draws all particles afresh
    from the posterior mixture (loses custody over many closely spaced updates:
    ``scripts/dense_consistency.py``).  The baselines (pgm1, kfpgm, pgm2-enkf) keep "resample",
    as measured in docs/ACCEPTANCE.md (with "transform" the single-Gaussian pgm2-enkf, whose
    one component spans the whole curved cloud, was consistent in 5/10 seeds instead of 10/10).
    """

    method: str = DEFAULT_METHOD
    n_particles: int = 20000
    n_pgm2: int = 2
    n_components: int = 6
    min_points: int = 20
    pgm1: PGM1Config = field(default_factory=PGM1Config)
    pgm2: PGM2Config = field(default_factory=PGM2Config)
    kf: KFPGMConfig = field(default_factory=KFPGMConfig)
    ukf: UnscentedParams = field(default_factory=UnscentedParams)
    refine: RefineConfig = field(default_factory=RefineConfig)
    prior_position_km: float = 550000.0
    prior_velocity_km_s: float = 100.0
    fuse: tuple[str, ...] = ()
    fuse_order: str = "after"
    rtol: float = 1e-10
    atol: float = 1e-12
    gate_probability: float = 0.0
    propagator: str = field(default_factory=default_backend)
    large_n_threshold: int = 50_000

    def __post_init__(self) -> None:
        for name, cls in NESTED_SETTINGS.items():
            if not isinstance(getattr(self, name), cls):
                raise TypeError(f"FilterConfig.{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        self._validate()

    def _validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if self.n_particles < 100:
            raise ValueError(f"n_particles must be >= 100, got {self.n_particles}")
        for name, low in (("n_pgm2", 1), ("n_components", 1), ("min_points", 2)):
            if getattr(self, name) < low:
                raise ValueError(f"{name} must be >= {low}, got {getattr(self, name)}")
        for name in ("prior_position_km", "prior_velocity_km_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} (prior box half-width) must be positive, got {getattr(self, name)}")
        if self.fuse_order not in ("after", "before"):
            raise ValueError(f"fuse_order must be 'after' or 'before', got {self.fuse_order!r}")
        if isinstance(self.fuse, str):
            raise ValueError(f"fuse must be a sequence of characteristic names, got the string {self.fuse!r}")
        object.__setattr__(self, "fuse", tuple(self.fuse))
        bad = [n for n in self.fuse if n not in CHARACTERISTICS]
        if bad:
            raise ValueError(f"fuse: unknown characteristics to fuse: {bad}; choose from {', '.join(CHARACTERISTICS)}")
        if self.propagator not in BACKENDS:
            raise ValueError(f"propagator must be one of {', '.join(BACKENDS)}, got {self.propagator!r}")
        if isinstance(self.large_n_threshold, bool) or int(self.large_n_threshold) != self.large_n_threshold \
                or self.large_n_threshold < 0:
            raise ValueError(f"large_n_threshold must be an integer >= 0, got {self.large_n_threshold!r}")
        if not 0.0 <= self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must lie in [0, 1) (0 = no gate), got {self.gate_probability}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], base: FilterConfig | None = None) -> FilterConfig:
        """``base`` (default: the defaults) with the settings of ``values`` replaced; a nested
        setting takes a mapping of its own fields (``{"kf": {"poly_degree": 1}}``, nested as deep as
        the dataclasses: ``{"pgm2": {"mcmc": {"n_chains": 50}}}``) or an instance of its class.
        Unknown names raise ``ValueError`` naming them and the known ones."""
        return _replace_nested(base or cls(), values, "")

    def fingerprint_dict(self) -> dict[str, Any]:
        """What the persistence fingerprint hashes: every field, nested as the dataclasses are,
        except :data:`RUNTIME_ONLY_SETTINGS` (layout :data:`FINGERPRINT_VERSION`)."""
        out = asdict(self)
        for name in RUNTIME_ONLY_SETTINGS:
            out.pop(name)
        return out

    @property
    def pgm2_prior_components(self) -> int:
        """Components of the prior mixture of a PGM-II update from propagated particles
        (``pgm2.prior_components``, its ``None`` resolved: ``PGM2_PRIOR_COMPONENTS_PER_COMPONENT x
        n_components`` for ``hpgm-refine``, ``n_components`` otherwise)."""
        if self.pgm2.prior_components is not None:
            return int(self.pgm2.prior_components)
        if self.method == "hpgm-refine":
            return PGM2_PRIOR_COMPONENTS_PER_COMPONENT * self.n_components
        return self.n_components

    @property
    def max_linearization_error(self) -> float:
        """The PGM-I stage's nonlinearity limit in measurement sigmas (``pgm1.max_linearization_error``,
        its ``None`` resolved: :data:`~hpgm_ros.filters.pgm1.DEFAULT_MAX_LINEARIZATION_ERROR` for
        ``hpgm-refine``, ``inf`` = off otherwise; always off outside ``hpgm`` / ``hpgm-refine``)."""
        if self.method not in ("hpgm", "hpgm-refine"):
            return math.inf
        tol = self.pgm1.max_linearization_error
        if tol is None:
            return DEFAULT_MAX_LINEARIZATION_ERROR if self.method == "hpgm-refine" else math.inf
        return float(tol)

    @property
    def prior_box(self) -> UniformBox:
        return UniformBox.symmetric(self.prior_position_km, self.prior_velocity_km_s)

    def ensemble(self) -> EnsembleSettings:
        """The settings every particle stage shares."""
        return EnsembleSettings(self.n_particles, self.n_components, self.min_points, self.prior_box, self.rtol,
                                self.atol, self.gate_probability, self.pgm2.components_per_ensemble,
                                self.propagator, int(self.large_n_threshold))

    def stage_for(self, k: int) -> str:
        """Stage name of the k-th update (1-based)."""
        return schedule_for(self).stage(k).name


def _replace_nested(obj: Any, values: Mapping[str, Any], prefix: str) -> Any:
    """``obj`` (a dataclass) with ``values`` replaced, recursing into dataclass-valued fields."""
    own = {f.name for f in fields(obj)}
    bad = sorted(set(values) - own)
    if bad:
        raise ValueError(f"unknown {type(obj).__name__} setting(s) {[prefix + b for b in bad]}; "
                         f"choose from {sorted(prefix + n for n in own)}")
    changes = {}
    for name, value in values.items():
        current = getattr(obj, name)
        if is_dataclass(current) and isinstance(value, Mapping):
            value = _replace_nested(current, value, f"{prefix}{name}.")
        elif isinstance(value, list) and isinstance(current, tuple):
            value = tuple(value)
        changes[name] = value
    return replace(obj, **changes)


def schedule_for(config: FilterConfig) -> Schedule:
    """The stages of ``config.method`` in order (module docstring; :data:`METHOD_DEFINITIONS`)."""
    pgm2 = PGM2Stage(replace(config.pgm2, prior_components=config.pgm2_prior_components), config.fuse_order)
    variant = kalman_variant(config.pgm1.variant)
    return METHOD_DEFINITIONS[config.method].schedule(config, pgm2, variant)


class Filter:
    """H-PGM and baselines over one angles-only sensor.

    Parameters
    ----------
    config : FilterConfig
    sensor : the filter's own measurement model (site, frame model, default sigma): an
        ``AzElModel`` (paper frames) or a model of :mod:`hpgm_ros.sensors.angles` (``azel`` |
        ``radec``, either frame model).
        An observation whose ``site`` is set is modelled from that site (:meth:`sensor_for`), so one
        filter fuses a network; characteristic bounds stay relative to ``sensor.site``.
    bounds : optional characteristic bounds; the names in ``config.fuse`` are used.
    dynamics : the model the particles, sigma points and the CRLB's STMs are propagated with
        (``dynamics: cr3bp | ephemeris``; :func:`hpgm_ros.astro.propagation.dynamics_model`).
        None = the paper's CR3BP in the sensor's frame model (:class:`CR3BPModel`), which
        reproduces the paper runs bit for bit.

    :meth:`sensor_for` is the one place that picks the measurement model of an observation
    (its ``kind`` and ``site``); every stage, the gate, PGM-II's line-of-sight proposal and the
    CRLB of :mod:`hpgm_ros.analysis.experiment` call it.
    """

    def __init__(self, config: FilterConfig, sensor: AnglesModel, bounds: UniformCharacteristics | None = None,
                 dynamics: DynamicsModel | None = None):
        self.config = config
        self.sensor = sensor
        self.bounds = bounds
        self.dynamics = CR3BPModel(sensor.model) if dynamics is None else dynamics
        self.schedule = schedule_for(config)
        self._ensemble = config.ensemble()
        # the compiled propagator's kernel is loaded (or compiled) now, not in the first update
        warm_up(config.propagator)
        if self._ensemble.large:   # ... and so are the clustering's large-ensemble kernels
            clustering_jit.warm_up()
        self._sensors: dict = {}
        if config.fuse and bounds is not None:
            bounds.subset(config.fuse)  # validates that every requested bound exists

    def sensor_for(self, measurement: AnglesMeasurement) -> AnglesModel:
        """The measurement model of ``measurement``: its angle pair (``kind``, "azel" | "radec") seen
        from its ``site`` (None = the filter's own site), in the filter's frame model and with the
        own sensor's sigma and light-time options; cached per (kind, site).

        The own sensor itself answers observations of its own kind and site (so the paper runs
        stay bit-identical).
        """
        own_kind = self.sensor.kind
        site = self.sensor.site if measurement.site is None else measurement.site
        kind = measurement.kind
        if kind == own_kind and site == self.sensor.site:
            return self.sensor
        key = (kind, site)
        model = self._sensors.get(key)
        if model is None:
            if kind == own_kind:
                model = self.sensor.for_site(site)
            else:
                model = make_angles_model(kind, site, self.sensor.model, sigma_rad=self.sensor.sigma_rad)
            self._sensors[key] = model
        return model

    # ------------------------------------------------------------------------------------
    def initial_state(self) -> FilterState:
        return FilterState()

    def update(self, state: FilterState, observation, rng: np.random.Generator,
               bounds: UniformCharacteristics | None = None, *,
               use_bounds: bool = True) -> tuple[FilterState, StepInfo]:
        """Propagate the estimate to the observation epoch and update it.

        Parameters
        ----------
        state : current estimate (``initial_state()`` before the first update).
        observation : an :class:`AnglesMeasurement`.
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
        t_start = time.perf_counter()
        k = state.n_updates + 1
        bounds = bounds if bounds is not None else self.bounds
        fuse_now = use_bounds and bool(cfg.fuse) and bounds is not None and not state.characteristics_fused
        ctx = StepContext(k, self.sensor, self._ensemble, bounds.subset(cfg.fuse) if fuse_now and bounds is not None else None,
                          dynamics=self.dynamics, sensor_for=self.sensor_for)
        new, info = self.schedule.stage(k).update(state, meas, rng, ctx)
        if self.schedule.keeps_history and not info.gated:
            new = replace(new, history=(state.history + (meas,))[-cfg.refine.max_history:])
        return new, replace(info, runtime_s=time.perf_counter() - t_start)

    # ------------------------------------------------------------------------------------
    def fuse_characteristics(self, state: FilterState, bounds: UniformCharacteristics,
                             rng: np.random.Generator) -> tuple[FilterState, float]:
        """Fuse uniform characteristic bounds into the posterior ensemble (Eqs. 24-25).

        Each posterior component's particles are tested against I_F; the component likelihood
        is the fraction inside (Eq. 25), the weights are multiplied by it, and the particles
        inside are re-clustered per component.  Returns the new state and the overall fraction
        of particles inside (:func:`hpgm_ros.filters.stages.fuse_characteristics`).
        """
        return fuse_characteristics(state, bounds, self.sensor, self._ensemble, rng)
