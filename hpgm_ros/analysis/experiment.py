"""Offline experiment runner: one scenario, one filter method, one seed -> per-update records.

:func:`run_experiment` builds a paper scenario, feeds its observations through the tracking
session the ``tracker`` node runs (:class:`hpgm_ros.tracking.session.TrackingSession`: epoch
order, duplicates, the gate and custody policy, the fuse-once bounds policy; its defaults unless
``session_config`` says otherwise) and records, after every update, the metrics the session
computed (:class:`hpgm_ros.filters.metrics.StepMetrics`) against the truth and the Cramer-Rao
bound of :mod:`hpgm_ros.analysis.crlb`.  The result is a JSON-ready dict (the ``experiment
--json`` contract, see :func:`run_experiment`).

Randomness: ``seed`` is the one parent of every stream of the run
(:func:`hpgm_ros.astro.random.run_streams`): the scenario's ``schedule`` and ``noise`` (as
``build_scenario(name, seed=seed)``), the ``filter``'s, the ``metrics``' (posterior draws for
the Monte Carlo entropy and HPD) and the ``snapshots``', all independent, so evaluating metrics
never changes the filter's random stream.

The characteristic bounds of paper section 4.3 come from
:func:`hpgm_ros.scenarios.bounds.bounds_from_orbit` (re-exported here).
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import scipy.linalg

from hpgm_ros.analysis.crlb import crlb_along_truth
from hpgm_ros.analysis.models import DEFAULT_AMR_M2_PER_KG, FORCE_MODELS
from hpgm_ros.astro.propagation import DYNAMICS, propagate_eci
from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.hpgm import METHODS, Filter, FilterConfig
from hpgm_ros.filters.metrics import enu_rotation_6, is_consistent, rotate_covariance
from hpgm_ros.scenarios.bounds import DEFAULT_MARGIN, DEFAULT_REL_FLOOR, bounds_from_orbit  # noqa: F401
from hpgm_ros.scenarios.factory import build_models
from hpgm_ros.scenarios.maneuver import ImpulsiveManeuver
from hpgm_ros.scenarios.paper import SCENARIO_NAMES, Scenario, build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

#: The session's log lines are the node's; an offline run keeps them below WARNING.
_QUIET = logging.getLogger("hpgm_ros.experiment.session")
_QUIET.setLevel(logging.ERROR)

__all__ = ["STEP_KEYS", "ExperimentSpec", "StepRecord", "run_spec",
           "build_config", "config_dict", "jsonable", "bounds_from_orbit", "cov_ratio_to_batch",
           "lost_custody_from", "run_experiment", "summarize_final", "summarize_runs"]

#: Keys of every record in ``result["steps"]`` (the JSON contract; more may be added).
STEP_KEYS: tuple[str, ...] = ("index", "t_s", "stage", "n_components", "entropy", "entropy_method", "std_inertial", "std_enu",
             "crlb_std_inertial", "crlb_std_enu", "nees", "truth_hpd", "consistent", "accept_rate", "ess",
             "log_evidence", "n_particles", "n_lost", "fused", "fused_fraction", "error_inertial",
             "error_enu", "runtime_s", "metrics_runtime_s", "gate_d2", "gated")
#: Earth-fixed topocentric sigmas (site ENU axes, velocity v - w_E x r: the paper's Table 2 frame).
STEP_KEYS += ("std_enu_fixed", "crlb_std_enu_fixed")
#: Line-of-sight axes (along, across in azimuth, across in elevation; position then velocity).
STEP_KEYS += ("std_los", "crlb_std_los", "refined")
#: The full-history refinement (``hpgm-refine``): why it was refused ("" when accepted or not
#: tried) and the best chi2 of its fit (null when not tried).
STEP_KEYS += ("refine_reason", "refine_chi2")
#: The model-adequacy monitor's verdict (:mod:`hpgm_ros.tracking.monitor`: ``status``, ``statistic``,
#: ``p_value``, ...) and the smallest generalised eigenvalue of the reported covariance against the
#: batch posterior of the observations so far (:func:`cov_ratio_to_batch`).
STEP_KEYS += ("monitor", "cov_ratio_to_batch_min")
#: The posterior mean (moment-matched mixture; null without a posterior) and the truth at the
#: update epoch, ECI km and km/s (the report's trajectories, hpgm_ros/analysis/report.py).
STEP_KEYS += ("mean_inertial", "truth_inertial")
#: The refinement's covering factors (null where not applied): ``refine_inflation`` the largest
#: variance factor by which an accepted fit was widened at its own sigma points, ``refine_widening``
#: that by which the kept posterior of a fit refused as not quadratic was widened to cover the
#: fit's batch posterior (1.0: covered already).
STEP_KEYS += ("refine_inflation", "refine_widening")
#: ``h^2`` of the kernel shrinkage of a PGM-I mixture that stood without an accepted refit
#: (``pgm1.kernel_bandwidth``; null where not applied).
STEP_KEYS += ("kernel_h2",)
#: The variance factor of a refused fit's floor applied beyond the covering's cap
#: (``refine.floor_beyond_cap_level``: over a fit of 32+ observations the two passed the association
#: test, and, with ``floor_beyond_cap_always`` off, the posterior excluded the fit's mean); null where
#: that did not fire (``refine_widening`` then carries the same factor).
STEP_KEYS += ("cover_floor_factor",)
#: Where the batch posterior of the history replaced a standing posterior whose refused fit's floor
#: exceeds it beyond the covering's cap over a fit of 32+ observations (``refine.floor_resample_draws``):
#: the importance weights' effective sample size; null where that did not fire.
STEP_KEYS += ("floor_resampled_ess",)
#: Where the refinement's tail check refused an accepted fit of few observations
#: (``refine.tail_check_level``): the batch posterior's mass beyond the fit's ellipsoid, sampled on
#: the filter's particles; null where it did not fire.
STEP_KEYS += ("refine_tail",)
#: Where the tail check's mode search refused such a fit (``refine.tail_mode_starts``): the Laplace
#: mass of the batch likelihood's other minima beyond the fit's ellipsoid; null where it did not fire.
STEP_KEYS += ("refine_modes",)
#: Where every accepted fit standing on a re-acquired estimate as its prior failed the chi-square
#: test of that prior's own rows (``MonitorConfig.refit_prior_level``): their smallest chi2; null
#: where it did not fire.
STEP_KEYS += ("refine_prior_chi2",)
#: The second update's check against the exact two-observation posterior
#: (``pgm2.sheet_check_mass``): the share of that posterior's mass above the PGM-II mixture's own
#: 0.999 level (null where not measured) and whether it replaced the mixture (null: not checked).
STEP_KEYS += ("sheet_mass_above", "sheet_replaced")
#: Why that check reached no verdict and kept the PGM-II mixture (a numerical failure, no usable
#: pool: a short reason); null where it did not run or reached one.
STEP_KEYS += ("sheet_skipped",)

# --------------------------------------------------------------------------------------------
def build_config(method: str, particles: int, fuse: tuple[str, ...], overrides: Mapping | None) -> FilterConfig:
    """The filter of a run: ``method``, ``particles`` and ``fuse``, then ``overrides`` (nested as
    :class:`FilterConfig` is, :meth:`FilterConfig.from_dict`; ``ValueError`` naming unknown keys)."""
    base = FilterConfig(method=method, n_particles=int(particles), fuse=tuple(fuse))
    return FilterConfig.from_dict(dict(overrides or {}), base)


def _floats(a) -> list | None:
    if a is None:
        return None
    return [float(v) if math.isfinite(float(v)) else None for v in np.asarray(a, dtype=float).reshape(-1)]


def _num(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class ExperimentSpec:
    """What one experiment runs (the arguments of :func:`run_experiment`, which documents each),
    validated and resolved at construction: ``fuse`` a tuple of unique names, ``truth_dynamics`` /
    ``truth_force_model`` the filter's when None."""

    scenario: str
    method: str
    particles: int
    seed: int
    fuse: Iterable[str] = ()
    config_overrides: Mapping | None = None
    max_observations: int | None = None
    metric_samples: int = 20000
    bounds_margin: float = DEFAULT_MARGIN
    snapshot_steps: tuple[int, ...] = ()
    snapshot_particles: int = 1000
    snapshot_keep_particles: bool = True
    fuse_at_update: int = 1
    epoch_utc: Any = None
    frames: str = "paper"
    dynamics: str = "cr3bp"
    truth_dynamics: str | None = None
    angles: str = "azel"
    maneuver_at_s: float | None = None
    maneuver_dv_mps: Any = None
    force_model: str = "point-mass"
    truth_force_model: str | None = None
    amr_m2_per_kg: float | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIO_NAMES:
            raise ValueError(f"unknown scenario {self.scenario!r}; choose one of {', '.join(SCENARIO_NAMES)}")
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {', '.join(METHODS)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {self.seed!r}")
        fuse = self.fuse
        if isinstance(fuse, str):
            fuse = [n.strip() for n in fuse.split(",") if n.strip()]
        object.__setattr__(self, "fuse", tuple(dict.fromkeys(fuse)))
        object.__setattr__(self, "snapshot_steps", tuple(self.snapshot_steps))
        if self.max_observations is not None and self.max_observations < 1:
            raise ValueError("max_observations must be >= 1")
        if self.truth_dynamics is None:
            object.__setattr__(self, "truth_dynamics", self.dynamics)
        if self.truth_force_model is None:
            object.__setattr__(self, "truth_force_model", self.force_model)
        for name, dyn, fm in (("force_model", self.dynamics, self.force_model),
                              ("truth_force_model", self.truth_dynamics_name, self.truth_force_model_name)):
            if fm not in FORCE_MODELS:
                raise ValueError(f"{name} must be one of {FORCE_MODELS}, got {fm!r}")
            if fm != "point-mass" and dyn != "ephemeris":
                raise ValueError(f"{name} {fm!r} needs dynamics 'ephemeris' (frames 'iers')")
        if (self.maneuver_at_s is None) != (self.maneuver_dv_mps is None):
            raise ValueError("give both maneuver_at_s and maneuver_dv_mps, or neither")
        if self.realsky and self.dynamics not in DYNAMICS:
            raise ValueError(f"unknown dynamics {self.dynamics!r}; choose from {', '.join(DYNAMICS)}")
        if not self.realsky and self.dynamics != "cr3bp":
            raise ValueError(f"dynamics {self.dynamics!r} needs the real sky (frames 'iers')")
        f_at = self.fuse_at_update
        if isinstance(f_at, bool) or not isinstance(f_at, (int, np.integer)) or f_at < 1:
            raise ValueError(f"fuse_at_update must be an int >= 1, got {f_at!r}")

    @property
    def realsky(self) -> bool:
        return self.frames != "paper"

    @property
    def truth_dynamics_name(self) -> str:
        """The truth's dynamics (``truth_dynamics``, the filter's when None)."""
        return self.dynamics if self.truth_dynamics is None else self.truth_dynamics

    @property
    def truth_force_model_name(self) -> str:
        """The truth's force model (``truth_force_model``, the filter's when None)."""
        return self.force_model if self.truth_force_model is None else self.truth_force_model

    def amr_of(self, force_model: str) -> float | None:
        """The SRP area-to-mass ratio of ``force_model``, m^2/kg (None without SRP)."""
        if not force_model.endswith("-srp"):
            return None
        return DEFAULT_AMR_M2_PER_KG if self.amr_m2_per_kg is None else float(self.amr_m2_per_kg)

    def maneuver(self) -> ImpulsiveManeuver | None:
        if self.maneuver_at_s is None:
            return None
        return ImpulsiveManeuver.from_mps(float(self.maneuver_at_s), self.maneuver_dv_mps)

    def build_scenario(self, prebuilt: Scenario | None = None) -> Scenario:
        """The scenario of the run (``prebuilt`` when given: it must be this one)."""
        maneuver = self.maneuver()
        if maneuver is not None and prebuilt is not None and (
                prebuilt.events.get("maneuver_t_s") != maneuver.t_s
                or [prebuilt.events.get(f"maneuver_dv_{a}_mps") for a in "xyz"] != maneuver.dv_mps):
            raise ValueError("a manoeuvre is built into the scenario: a prebuilt scenario must carry the same one")
        if prebuilt is not None:
            sc = prebuilt
        elif (self.realsky or self.epoch_utc is not None or self.angles != "azel" or self.dynamics != "cr3bp"
              or self.truth_dynamics_name != "cr3bp" or maneuver is not None):
            fm = self.truth_force_model_name
            truth_forces: dict[str, Any] = ({} if fm == "point-mass" else
                                            {"force_model": fm, "amr_m2_per_kg": self.amr_of(fm)})
            sc = build_scenario(self.scenario, seed=int(self.seed), epoch_utc=self.epoch_utc, frames=self.frames,
                                dynamics=self.truth_dynamics_name, angles=self.angles, maneuver=maneuver, **truth_forces)
        else:
            sc = build_scenario(self.scenario, seed=int(self.seed))
        if sc.name != self.scenario:
            raise ValueError(f"scenario {sc.name!r} given for {self.scenario!r}")
        return sc


@dataclass
class StepRecord:
    """One update of an experiment (:data:`STEP_KEYS`; units and meanings in :func:`run_experiment`).
    :meth:`as_json` is the ``steps`` entry of the JSON, its keys in this order (``metrics_error``
    only when the metrics failed)."""

    index: int
    t_s: float
    stage: str
    n_components: int | None = None
    entropy: float | None = None
    entropy_method: str | None = None
    std_inertial: list | None = None
    std_enu: list | None = None
    std_enu_fixed: list | None = None
    crlb_std_inertial: list | None = None
    crlb_std_enu: list | None = None
    crlb_std_enu_fixed: list | None = None
    std_los: list | None = None
    crlb_std_los: list | None = None
    refined: bool = False
    refine_reason: str = ""
    refine_chi2: float | None = None
    nees: float | None = None
    truth_hpd: float | None = None
    consistent: bool | None = None
    accept_rate: float | None = None
    ess: float | None = None
    log_evidence: float | None = None
    n_particles: int = 0
    n_lost: int = 0
    fused: list = field(default_factory=list)
    fused_fraction: float | None = None
    error_inertial: list | None = None
    error_enu: list | None = None
    runtime_s: float = 0.0
    gate_d2: float | None = None
    gated: bool = False
    mean_inertial: list | None = None
    truth_inertial: list | None = None
    metrics_error: str | None = None
    monitor: dict | None = None
    cov_ratio_to_batch_min: float | None = None
    n_eff_components: float | None = None
    metrics_runtime_s: float = 0.0
    refine_inflation: float | None = None
    refine_widening: float | None = None
    kernel_h2: float | None = None
    cover_floor_factor: float | None = None
    floor_resampled_ess: float | None = None
    refine_tail: float | None = None
    refine_modes: float | None = None
    refine_prior_chi2: float | None = None
    sheet_mass_above: float | None = None
    sheet_replaced: bool | None = None
    sheet_skipped: str | None = None

    def as_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        if out["metrics_error"] is None:
            del out["metrics_error"]
        return out

    def add_metrics(self, m) -> None:
        """The session's :class:`~hpgm_ros.filters.metrics.StepMetrics` of this update (None: gated or
        no posterior; with ``m.error``: a degenerate covariance, recorded, the run goes on)."""
        if m is not None and m.error:
            self.metrics_error = m.error
        elif m is not None:
            for key, val in m.as_json().items():
                setattr(self, key, _floats(val) if isinstance(val, list) else (_num(val) if isinstance(val, float) else val))
            self.consistent = is_consistent(self.nees, self.truth_hpd) if self.nees is not None else None


def _step_record(r, k: int, crlb: dict, truth: np.ndarray) -> StepRecord:
    """The record of the update ``r`` (a :class:`~hpgm_ros.tracking.session.StepResult` with its
    ``info``), observation ``k`` (the row of ``truth`` and of the CRLB), before the metrics."""
    info = r.info
    return StepRecord(
        index=int(info.index), t_s=float(info.t_s), stage=info.stage,
        crlb_std_inertial=_floats(crlb["std_inertial"][k]), crlb_std_enu=_floats(crlb["std_enu"][k]),
        crlb_std_enu_fixed=_floats(crlb["std_enu_fixed"][k]), crlb_std_los=_floats(crlb["std_los"][k]),
        refined=info.refined, refine_reason=info.refine_reason, refine_chi2=_num(info.refine_chi2),
        accept_rate=_num(info.accept_rate), ess=_num(info.ess), log_evidence=_num(info.log_evidence),
        n_particles=int(info.n_particles), n_lost=int(info.n_lost), fused=list(info.fused),
        fused_fraction=_num(info.fused_fraction), runtime_s=float(info.runtime_s),
        gate_d2=_num(info.gate_d2), gated=bool(info.gated),
        refine_inflation=_num(info.refine_inflation), refine_widening=_num(info.refine_widening),
        kernel_h2=_num(info.kernel_h2), cover_floor_factor=_num(info.cover_floor_factor),
        floor_resampled_ess=_num(info.floor_resampled_ess),
        refine_tail=_num(info.refine_tail), refine_modes=_num(info.refine_modes),
        refine_prior_chi2=_num(info.refine_prior_chi2),
        sheet_mass_above=_num(info.sheet_mass_above), sheet_replaced=info.sheet_replaced,
        sheet_skipped=info.sheet_skipped,
        mean_inertial=_floats(r.record.mean) if r.record is not None else None,
        truth_inertial=_floats(truth[k]))


def _close_record(rec: StepRecord, r, k: int, crlb: dict, monitor) -> None:
    """What follows the metrics: the monitor's verdict, the covariance against the batch bound, the
    mixture's effective component count."""
    verdict = r.monitor if r.monitor is not None else monitor.assess(None)
    rec.monitor = verdict.as_json()
    rec.cov_ratio_to_batch_min = (_num(cov_ratio_to_batch(r.record.cov, crlb["cov_inertial"][k]))
                                  if r.record is not None else None)
    state = r.state
    rec.n_eff_components = (float(1.0 / np.sum(np.asarray(state.mixture.weights) ** 2))
                            if state.mixture is not None else None)


@dataclass
class _Run:
    """The pieces of one run built from its spec (:func:`_prepare`)."""

    scenario: Scenario
    config: FilterConfig
    observations: list
    sensor: Any
    filt: Filter
    bounds: Any
    truth: np.ndarray
    crlb: dict | None


def _prepare(spec: ExperimentSpec, prebuilt: Scenario | None) -> _Run:
    """Scenario, filter configuration, observations, the models of the one factory, bounds, truth, CRLB."""
    sc = spec.build_scenario(prebuilt)
    cfg = build_config(spec.method, spec.particles, tuple(spec.fuse), spec.config_overrides)
    mo = spec.max_observations
    observations = list(sc.observations[:mo] if mo else sc.observations)
    sigma0 = float(observations[0].sigma_rad[0]) if observations else AzElModel().sigma_rad
    # the scenario's own frame model and measurement models (the paper's az/el; geometric az/el or
    # astrometric RA/Dec in the real sky) and the filter's dynamics and forces, from the one factory
    chosen = build_models(frame_model=sc.model, site=sc.site, sigma_rad=sigma0, angles=spec.angles,
                          dynamics=spec.dynamics, force_model=spec.force_model,
                          amr_m2_per_kg=spec.amr_of(spec.force_model))
    sensor = chosen.sensor
    bounds = bounds_from_orbit(sc, spec.fuse, spec.bounds_margin) if spec.fuse else None
    filt = Filter(cfg, sensor, dynamics=chosen.dynamics)
    t_obs = np.array([o.t_s for o in observations], dtype=float)
    truth = sc.truth_eci(t_obs) if t_obs.size else np.empty((0, 6))
    crlb = (crlb_along_truth(truth, t_obs, sensor, cfg.prior_box, dynamics=filt.dynamics, rtol=cfg.rtol,
                             atol=cfg.atol) if t_obs.size else None)
    return _Run(sc, cfg, observations, sensor, filt, bounds, truth, crlb)


def _document(spec: ExperimentSpec, run: _Run, steps: list[dict], snapshots: dict, outcomes: dict,
              failed_at, error, session: TrackingSession, status, t_total: float) -> dict:
    """The JSON document of a finished run (the ``experiment --json`` contract)."""
    first_bad = next((s["index"] for s in steps if s["consistent"] is False), None)
    alarms = [s for s in steps if s["monitor"]["status"] != "ok"]
    maneuver = spec.maneuver()
    return {
        "scenario": spec.scenario,
        "method": spec.method,
        "particles": int(spec.particles),
        "seed": int(spec.seed),
        "fuse": list(spec.fuse),
        "fuse_at_update": int(spec.fuse_at_update),
        "epoch_utc": run.scenario.model.epoch_utc.isoformat(),
        "frames": spec.frames,
        "dynamics": spec.dynamics,
        "truth_dynamics": spec.truth_dynamics,
        "force_model": spec.force_model,
        "truth_force_model": spec.truth_force_model,
        "amr_m2_per_kg": spec.amr_of(spec.force_model),
        "truth_amr_m2_per_kg": spec.amr_of(spec.truth_force_model_name),
        "angles": spec.angles,
        "crlb_model": {"dynamics": run.filt.dynamics.name, "angles": run.sensor.kind,
                       "stm": "filter dynamics along the truth", "frames": spec.frames},
        "n_observations": len(run.observations),
        "units": {"position": "km", "velocity": "km/s", "time": "s", "entropy": "nats",
                  "std_enu": "site East-North-Up axes; velocity = inertial velocity resolved on E, N, U",
                  "std_enu_fixed": "site East-North-Up axes; velocity = Earth-fixed v - w_E x r on E, N, U"},
        "config": config_dict(run.config),
        # the integrator backend (numba by default where it imports): numbers differ in the last digits
        "propagator": run.config.propagator,
        "bounds": run.bounds.as_dict() if run.bounds is not None else None,
        "steps": steps,
        "snapshots": snapshots,
        "final": dict(steps[-1]) if steps else None,
        "failed_at_step": failed_at,
        "error": error,
        "first_inconsistent_step": first_bad,
        "maneuver": maneuver.as_dict("GCRS" if spec.realsky else "paper ECI") if maneuver is not None else None,
        "monitor": {"n_model_mismatch": sum(s["monitor"]["status"] == "model_mismatch" for s in steps),
                    "n_maneuver": sum(s["monitor"]["status"] == "maneuver" for s in steps),
                    "first_alarm_step": alarms[0]["index"] if alarms else None,
                    "first_alarm_status": alarms[0]["monitor"]["status"] if alarms else None,
                    "q_km2_s3": float(session.monitor.q_km2_s3),
                    "n_noise_withdrawn": sum(bool(s["monitor"].get("process_noise_withdrawn")) for s in steps)},
        "session": {"outcomes": outcomes, "rejected": {k: v for k, v in status.rejected.items() if v},
                    "bounds_rejected": {k: v for k, v in status.bounds_rejected.items() if v},
                    "duplicates": status.n_duplicates, "custody_resets": status.custody.resets,
                    "last_custody_loss": status.last_custody_loss},
        "total_runtime_s": float(time.perf_counter() - t_total),
    }


def run_experiment(scenario_name: str, method: str, particles: int, seed: int, fuse: Iterable[str] = (),
                   config_overrides: Mapping | None = None, progress: Callable[[dict], None] | None = None, *,
                   scenario: Scenario | None = None, session_config: SessionConfig | None = None,
                   **options: Any) -> dict:
    """Run one filter method over a scenario and record every update.

    Parameters
    ----------
    scenario_name : 'nrho', 'l2' or 'butterfly'
    method : one of :data:`hpgm_ros.filters.hpgm.METHODS`
    particles : filter particles N
    seed : scenario seed and root of the filter/metrics generators (module docstring)
    fuse : characteristics fused once after the first update (bounds from
        :func:`bounds_from_orbit` with ``bounds_margin``)
    config_overrides : :class:`FilterConfig` settings, nested as it is (``{"kf": {"poly_degree": 1},
        "pgm2": {"mcmc": {"n_chains": 50}}}``; :meth:`FilterConfig.from_dict`)
    progress : called with each step record as it is made
    max_observations : use only the first observations (tests, quick looks)
    metric_samples : posterior draws per step for the Monte Carlo entropy and HPD
    scenario : an already built scenario (must match ``scenario_name`` and ``seed``)
    snapshot_steps : 1-based update indices (negative: from the end, -1 = last) at which to
        record a snapshot: ``snapshot_particles`` draws of the posterior ensemble and, when there
        is an earlier estimate, the same number of the previous posterior's particles propagated
        to this epoch (the a priori cloud the update starts from), with their sample sigmas
        (ECI and ENU).  Drawn from the ``snapshots`` stream of :func:`run_streams`, so
        snapshots never change the filter's or the metrics' streams.
    snapshot_keep_particles : keep the particle arrays in the snapshot (else sigmas only)
    fuse_at_update : the 1-based update at which the ``fuse`` bounds are fused (the paper: 1;
        later = the bounds are handed to the session just before that update, see
        :meth:`Filter.update`; at a PGM-I update they are fused into the posterior ensemble)
    session_config : the session's policies (default :class:`SessionConfig`: custody lost after
        3 unusable observations in a row, no gap limit, duplicates within 1 ms); its
        ``metrics_samples`` is replaced by ``metric_samples``
    epoch_utc, frames, angles : the scenario's epoch (datetime or ISO string), ``paper`` | ``iers``
        frames and the angle pair (``azel`` | ``radec``) observed and filtered
        (:func:`hpgm_ros.scenarios.paper.build_scenario`); the defaults are the paper's.
    dynamics : the filter's dynamics (``cr3bp`` | ``ephemeris``); the CRLB uses the same model
        (STMs of the filter's dynamics along the truth, Jacobians of the chosen angles).
    truth_dynamics : the truth's dynamics (default: ``dynamics``).
    maneuver_at_s, maneuver_dv_mps : an impulsive delta-v (3,) m/s added to the truth's velocity
        at t = ``maneuver_at_s`` s (the inertial frame the truth is expressed in: the paper's ECI,
        GCRS with ``frames="iers"``; :mod:`hpgm_ros.scenarios.maneuver`); the filter is not told.
        Both or neither.
    force_model, truth_force_model, amr_m2_per_kg : the forces of the filter's and of the truth's
        ``ephemeris`` dynamics (:data:`hpgm_ros.analysis.models.FORCE_MODELS`; the truth's default is
        the filter's) and the SRP area-to-mass ratio of both (m^2/kg; None = the presets' default).

    Returns
    -------
    dict (JSON-ready; km, km/s, s, nats; null where a value does not exist)
        ``scenario, method, particles, seed, fuse, n_observations, config, bounds, steps,
        final, failed_at_step, error, first_inconsistent_step, total_runtime_s``.
        Each step (keys :data:`STEP_KEYS`): ``index`` (1-based update), ``t_s``, ``stage``
        (``pgm2``, ``pgm1``, ``ukf``, ``enkf``, ``kf_buffer``, ``kf_iod``), ``n_components``,
        ``entropy`` (nats; closed form for one component, Monte Carlo Eq. 28 otherwise),
        ``std_inertial`` (6, ECI), ``std_enu`` (6, site ENU axes, inertial velocity),
        ``std_enu_fixed`` (6, site ENU axes, Earth-fixed velocity v - w_E x r: the paper's
        Table 2 frame), ``crlb_std_inertial`` (6), ``crlb_std_enu`` (6),
        ``crlb_std_enu_fixed`` (6), ``nees``, ``truth_hpd``,
        ``consistent`` (NEES <= 22.46 and HPD <= 0.999), ``accept_rate`` and ``ess`` (PGM-II
        MCMC only), ``log_evidence``, ``n_particles``, ``n_lost``, ``fused``,
        ``fused_fraction``, ``error_inertial`` / ``error_enu`` (mean - truth, 6),
        ``mean_inertial`` / ``truth_inertial`` (6, ECI: the posterior mean and the truth),
        ``runtime_s`` (filter update), ``metrics_runtime_s`` and ``n_eff_components`` (1 / sum w^2 of
        the mixture weights); ``gate_d2`` (smallest innovation d2 over the predicted components,
        PGM-I/UKF/EnKF stages, else null) and ``gated`` (the gate of
        ``config_overrides={"gate_probability": p}`` refused the observation: no metrics).
        ``snapshots`` maps the update index (a string) to
        ``{"t_s", "truth" (6), "posterior" (M, 6) | None, "posterior_std_inertial",
        "posterior_std_enu", "prior" (M, 6) | None, "prior_std_inertial", "prior_std_enu",
        "weights", "means" (K, 6), "covs" (K, 6, 6)}`` (ECI km, km/s; the posterior mixture).  ``final`` is the last
        step's record (None if there is none); ``failed_at_step`` / ``error`` record an update
        that raised an error the custody policy does not handle (it stops the run) instead of
        propagating it.  Numerical faults (ValueError, LinAlgError, ...) and custody losses are
        handled by the session as in the node (the observation is refused, or the filter is
        re-initialised from the prior: that update's ``index`` restarts at 1); ``session``
        counts them: ``outcomes`` (per :class:`~hpgm_ros.tracking.session.StepResult` outcome),
        ``rejected`` / ``bounds_rejected`` (non-zero reasons), ``duplicates``,
        ``custody_resets``, ``last_custody_loss``.
        Every step also has ``monitor`` (the model-adequacy verdict: ``status`` ``ok`` |
        ``model_mismatch`` | ``maneuver``, ``statistic`` (windowed sum of innovation d2), ``p_value``,
        ``window_n``, ``dof``, ``innovation_d2``, ``innovation_p_value``, ``innovation_sigma_arcsec``,
        ``action``, ``q_km2_s3``, ``maneuver_test`` (the impulsive-manoeuvre GLR over several updates or
        null); :mod:`hpgm_ros.tracking.monitor`) and ``cov_ratio_to_batch_min`` (:func:`cov_ratio_to_batch`
        of the reported covariance against the CRLB of the observations so far, null without a
        covariance); the document has ``maneuver`` (null or ``{t_s, dv_mps, dv_km_s, frame}``) and
        ``monitor`` (``n_model_mismatch``, ``n_maneuver``, ``first_alarm_step``, ``first_alarm_status``,
        ``n_noise_withdrawn``).
    """
    spec = ExperimentSpec(scenario_name, method, particles, seed, fuse=fuse, config_overrides=config_overrides,
                          **options)
    return run_spec(spec, scenario=scenario, progress=progress, session_config=session_config)


def run_spec(spec: ExperimentSpec, *, scenario: Scenario | None = None, progress: Callable[[dict], None] | None = None,
             session_config: SessionConfig | None = None) -> dict:
    """Run ``spec`` (:func:`run_experiment` documents the result); ``scenario``: an already built one."""
    t_total = time.perf_counter()
    run = _prepare(spec, scenario)
    filt, cfg, truth, crlb = run.filt, run.config, run.truth, run.crlb
    streams = run_streams(int(spec.seed))
    rng, metrics_rng, snap_rng = streams["filter"], streams["metrics"], streams["snapshots"]
    n_obs = len(run.observations)
    snap_at = {int(k) + n_obs + 1 if int(k) < 0 else int(k) for k in spec.snapshot_steps}
    snapshots: dict[str, dict] = {}

    # the tracking session: epoch queue, duplicates, gating + custody, the fuse-once bounds policy
    session = TrackingSession(filt, rng, config=replace(session_config or SessionConfig(),
                                                        metrics_samples=int(spec.metric_samples)),
                              metrics_rng=metrics_rng, log=_QUIET)
    stamps = [session.epoch_unix_s + float(o.t_s) for o in run.observations]
    index_of = {s: k for k, s in enumerate(stamps)}
    if run.bounds is not None and spec.fuse_at_update == 1:
        session.submit_bounds(run.bounds)
    for obs, stamp in zip(run.observations, stamps, strict=True):
        session.submit(obs, stamp, now_monotonic=-math.inf)

    steps: list[dict] = []
    outcomes: dict[str, int] = {}
    failed_at, error = None, None
    for n in range(1, n_obs + 1):
        nxt = session.peek()
        if nxt is None:
            break
        if run.bounds is not None and n == spec.fuse_at_update > 1:
            session.submit_bounds(run.bounds)  # handed over before this update (fused at it, or at the next)
        prior_cloud = None
        if n in snap_at and session.state.particles is not None:
            prior_cloud = _propagated_cloud(session.state, nxt.t_s, filt.dynamics, cfg, snap_rng,
                                            spec.snapshot_particles)
        r = session.process_next(math.inf, truth_at=lambda stamp: truth[index_of[stamp]])
        assert r is not None and crlb is not None  # peek() saw an observation (so there are some)
        outcomes[r.outcome] = outcomes.get(r.outcome, 0) + 1
        if r.outcome == "failed":
            failed_at, error = n, r.message.removeprefix("update failed: ")
            break
        if r.info is None:  # refused before or without an update (old, duplicate, numerical fault, gap)
            continue
        k = index_of[r.stamp_unix_s]
        rec = _step_record(r, k, crlb, truth)
        t_m = time.perf_counter()
        rec.add_metrics(r.metrics)
        _close_record(rec, r, k, crlb, session.monitor)
        if n in snap_at:
            snapshots[str(n)] = _snapshot(r.state, prior_cloud, truth[k], r.info.t_s, run.sensor, snap_rng,
                                          spec.snapshot_particles, spec.snapshot_keep_particles)
        metrics_s = r.metrics_runtime_s if math.isfinite(r.metrics_runtime_s) else 0.0
        rec.metrics_runtime_s = float(metrics_s + time.perf_counter() - t_m)
        steps.append(rec.as_json())
        if progress is not None:
            progress(steps[-1])
    status = session.status()
    session.close()
    return _document(spec, run, steps, snapshots, outcomes, failed_at, error, session, status, t_total)


def cov_ratio_to_batch(P_filter: np.ndarray, P_batch: np.ndarray) -> float:
    """Smallest generalised eigenvalue ``lambda_min(P_b^-1/2 P_f P_b^-1/2)`` of a reported
    covariance ``P_f`` against a batch posterior ``P_b`` (6, 6 each, ECI km, km/s): >= 1 when the
    reported covariance covers the batch one along every direction, 0.25 when it is half as wide
    (in sigma) along the worst one.  Both are first scaled by ``sqrt(diag(P_b))`` (the pencil is
    invariant to it; their entries span ~20 orders of magnitude).  NaN when either is not finite
    or ``P_b`` is not positive definite.

    In :func:`run_experiment` ``P_b`` is the CRLB of the observations so far (the inverse Fisher
    information at the truth plus the prior box, :func:`hpgm_ros.analysis.crlb.crlb_along_truth`:
    additive information, so one pass gives every prefix): the Laplace posterior's large-sample
    limit, evaluated at the truth rather than at a fit.
    """
    A, B = np.asarray(P_filter, dtype=float), np.asarray(P_batch, dtype=float)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        return math.nan
    d = np.sqrt(np.clip(np.diag(B), 0.0, None))
    if np.any(d <= 0.0):
        return math.nan
    A, B = A / np.outer(d, d), B / np.outer(d, d)
    try:
        w = scipy.linalg.eigh(0.5 * (A + A.T), 0.5 * (B + B.T), eigvals_only=True)
    except (np.linalg.LinAlgError, ValueError):
        return math.nan
    return float(w[0])


def _propagated_cloud(state, t1_s: float, dynamics, cfg: FilterConfig, rng: np.random.Generator,
                      m: int) -> np.ndarray | None:
    """``m`` particles of the current ensemble propagated to ``t1_s`` (the next a priori cloud)."""
    p = state.particles
    idx = rng.choice(p.shape[0], size=min(int(m), p.shape[0]), replace=False)
    if t1_s == state.t_s:
        return p[idx].copy()
    prop = propagate_eci(p[idx], state.t_s, t1_s, dynamics, rtol=cfg.rtol, atol=cfg.atol)
    return prop.states_eci[prop.ok]


def _cloud_stats(x: np.ndarray | None, t_s: float, sensor: AzElModel) -> tuple[list | None, list | None]:
    if x is None or x.shape[0] < 2:
        return None, None
    P = np.cov(x, rowvar=False)
    P_enu = rotate_covariance(P, enu_rotation_6(sensor.site, t_s, sensor.model))
    return _floats(np.sqrt(np.diag(P))), _floats(np.sqrt(np.clip(np.diag(P_enu), 0.0, None)))


def _snapshot(state, prior_cloud, truth_k, t_s: float, sensor: AzElModel, rng: np.random.Generator, m: int,
              keep: bool) -> dict:
    post = None
    if state.particles is not None:
        p = state.particles
        post = p[rng.choice(p.shape[0], size=min(int(m), p.shape[0]), replace=False)]
    ps_i, ps_e = _cloud_stats(post, t_s, sensor)
    pr_i, pr_e = _cloud_stats(prior_cloud, t_s, sensor)
    return {"t_s": float(t_s), "truth": _floats(truth_k),
            "posterior": post.tolist() if keep and post is not None else None,
            "posterior_std_inertial": ps_i, "posterior_std_enu": ps_e,
            "prior": prior_cloud.tolist() if keep and prior_cloud is not None else None,
            "prior_std_inertial": pr_i, "prior_std_enu": pr_e,
            "weights": _floats(state.mixture.weights) if state.mixture is not None else None,
            "means": state.mixture.means.tolist() if state.mixture is not None else None,
            "covs": state.mixture.covs.tolist() if state.mixture is not None else None}


def config_dict(cfg: FilterConfig) -> dict:
    """Every setting of ``cfg``, nested as the dataclasses are (the JSON's ``config``)."""
    return jsonable(asdict(cfg))


def jsonable(v):
    if is_dataclass(v) and not isinstance(v, type):
        return {f.name: jsonable(getattr(v, f.name)) for f in fields(v)}
    if isinstance(v, dict):
        return {str(k): jsonable(a) for k, a in v.items()}
    if isinstance(v, (bool, int, str)) or v is None:
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, (tuple, list)):
        return [jsonable(a) for a in v]
    if isinstance(v, np.generic):
        return jsonable(v.item())
    return str(v)


def summarize_final(result: dict) -> dict:
    """Final-step headline numbers of one run: ``std_enu``, ``consistent``, runtime, failure."""
    f = result.get("final") or {}
    return {"seed": result["seed"], "method": result["method"], "stage": f.get("stage"),
            "std_enu": f.get("std_enu"), "nees": f.get("nees"), "truth_hpd": f.get("truth_hpd"),
            "consistent": bool(f.get("consistent")) and result.get("failed_at_step") is None,
            "failed_at_step": result.get("failed_at_step"),
            "first_inconsistent_step": result.get("first_inconsistent_step"),
            "total_runtime_s": result.get("total_runtime_s")}


def lost_custody_from(steps: list[dict]) -> int | None:
    """First update from which every later update fails the consistency gate (custody lost)."""
    k = None
    for s in steps:
        if s.get("consistent") is False:
            k = s["index"] if k is None else k
        elif s.get("consistent") is True:
            k = None
    return k


def summarize_runs(results: Iterable[dict], *, pos_limit_km: float = 1000.0,
                   vel_limit_km_s: float = 0.05) -> dict:
    """Aggregate runs of :func:`run_experiment` per method (the acceptance table).

    For each method: ``seeds``, ``n_runs``, ``n_failed`` (an update raised), per-seed
    ``final_std_enu`` and ``consistent`` (final NEES <= 22.46 and HPD <= 0.999, no failure),
    ``median_final_std_enu`` (6, median over the runs that produced a final estimate),
    ``median_final_crlb_std_enu`` (6), ``median_final_std_inertial`` (6, ECI), ``fraction_consistent``, ``median_runtime_s``,
    ``first_inconsistent_step`` and ``lost_from_step`` per seed (the update from which the
    truth stays outside the gate), and ``n_meeting_limits``: runs ending consistent with every
    ENU position sigma <= ``pos_limit_km`` and velocity sigma <= ``vel_limit_km_s``.
    """
    by: dict[str, list[dict]] = {}
    for r in results:
        by.setdefault(r["method"], []).append(r)
    out = {}
    for method, runs in by.items():
        runs = sorted(runs, key=lambda r: r["seed"])
        finals = [r["final"] for r in runs]
        enu = [f["std_enu"] for f in finals if f is not None and f.get("std_enu") is not None]
        crlb_enu = [f["crlb_std_enu"] for f in finals if f is not None and f.get("crlb_std_enu") is not None]
        eci = [f["std_inertial"] for f in finals if f is not None and f.get("std_inertial") is not None]
        cons = [bool(f and f.get("consistent")) and r["failed_at_step"] is None for r, f in zip(runs, finals, strict=True)]
        meets = [c and f is not None and f.get("std_enu") is not None
                 and max(f["std_enu"][:3]) <= pos_limit_km and max(f["std_enu"][3:]) <= vel_limit_km_s
                 for c, f in zip(cons, finals, strict=True)]
        out[method] = {
            "seeds": [r["seed"] for r in runs],
            "n_runs": len(runs),
            "n_failed": sum(r["failed_at_step"] is not None for r in runs),
            "failed_at_step": [r["failed_at_step"] for r in runs],
            "final_stage": [f["stage"] if f else None for f in finals],
            "final_std_enu": [f["std_enu"] if f else None for f in finals],
            "consistent": cons,
            "median_final_std_enu": np.median(np.array(enu), axis=0).tolist() if enu else None,
            "median_final_crlb_std_enu": np.median(np.array(crlb_enu), axis=0).tolist() if crlb_enu else None,
            "median_final_std_inertial": np.median(np.array(eci), axis=0).tolist() if eci else None,
            "fraction_consistent": float(np.mean(cons)) if cons else None,
            "n_meeting_limits": int(sum(meets)),
            "median_runtime_s": float(np.median([r["total_runtime_s"] for r in runs])),
            "first_inconsistent_step": [r.get("first_inconsistent_step") for r in runs],
            "lost_from_step": [lost_custody_from(r["steps"]) for r in runs],
            "particles": sorted({r["particles"] for r in runs}),
        }
    return out
