"""Pure core of ``python -m hpgm_ros study``: a scenario x method x particles x seeds grid of
:func:`hpgm_ros.analysis.experiment.run_experiment` runs and its summary.

* :func:`build_study_plan` lists the runs (:class:`StudyRun`, one per grid point);
* :func:`execute_study_run` runs one (the scenario is built once per process and reused);
* :func:`study_entry` is the per-run record of ``study --json``: the ``final`` block of
  ``experiment --json`` plus ``scenario``, ``method``, ``particles``, ``seed``;
* :func:`summarize_study` aggregates the runs per (scenario, method, particles): the median over
  seeds of the final sigma / CRLB ratio per axis (site ENU, inertial velocity; and Earth-fixed
  velocity), and the consistency count (final NEES <= 22.46 and HPD <= 0.999, no failed update).

Each run depends only on its grid point (its seed is the parent of all its random streams,
:func:`hpgm_ros.astro.random.run_streams`), so the order and the machine it runs on do not
change its numbers.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass
from typing import Any, Iterable, TypeGuard

import numpy as np

__all__ = ["StudyRun", "build_study_plan", "cached_scenario", "execute_study_run", "study_entry", "summarize_study",
           "RUNTIME_KEYS", "HPD_GATE", "SKY_DEFAULTS", "canonical_epoch", "per_update_consistency",
           "validate_study_record"]

#: Keys that hold wall-clock times (the only values that differ between two runs of one grid point).
RUNTIME_KEYS = ("runtime_s", "metrics_runtime_s", "total_runtime_s")


#: The sky of a run (:class:`~hpgm_ros.analysis.experiment.ExperimentSpec`'s names) and its default
#: (the paper's simulated sky); a run at the defaults keeps the run id and record of before.
SKY_DEFAULTS: dict[str, Any] = {"epoch_utc": None, "frames": "paper", "dynamics": "cr3bp",
                                "truth_dynamics": None, "angles": "azel"}


@dataclass(frozen=True)
class StudyRun:
    """One grid point: a filter method on a scenario with N particles and one seed, in a sky
    (:data:`SKY_DEFAULTS`: ``epoch_utc`` an ISO 8601 UTC string, canonical ``YYYY-MM-DDTHH:MM:SSZ``;
    ``frames`` paper | iers; the filter's ``dynamics`` and the truth's ``truth_dynamics`` (None =
    the filter's); ``angles`` azel | radec; :func:`hpgm_ros.analysis.experiment.run_experiment`)."""

    scenario: str
    method: str
    particles: int
    seed: int
    max_observations: int | None = None
    metric_samples: int = 20000
    epoch_utc: str | None = None
    frames: str = "paper"
    dynamics: str = "cr3bp"
    truth_dynamics: str | None = None
    angles: str = "azel"

    def sky(self) -> dict:
        """The sky settings that differ from :data:`SKY_DEFAULTS` (empty for the paper's sky)."""
        return {k: getattr(self, k) for k, d in SKY_DEFAULTS.items() if getattr(self, k) != d}

    @property
    def run_id(self) -> str:
        tail = f"__M{self.max_observations}" if self.max_observations else ""
        sky = self.sky()
        if sky:   # one file name per sky: runs in different skies never collide
            parts = [sky.get("frames", "paper"), sky.get("angles", "azel"), self.dynamics]
            if self.truth_dynamics is not None:
                parts.append("truth-" + self.truth_dynamics)
            if self.epoch_utc is not None:
                parts.append("E" + self.epoch_utc.replace("-", "").replace(":", ""))
            tail = "__" + "_".join(parts) + tail
        return f"{self.scenario}__{self.method}__N{self.particles}__s{self.seed}{tail}"

    def as_dict(self) -> dict:
        """The grid point as recorded under ``"run"`` (sky keys only where they differ from the
        paper's, so records of paper runs are those of before)."""
        d = asdict(self)
        for k, default in SKY_DEFAULTS.items():
            if d[k] == default:
                del d[k]
        return d

    def experiment_options(self) -> dict:
        """The sky keywords of :func:`~hpgm_ros.analysis.experiment.run_experiment` (empty for the paper's)."""
        return self.sky()


def canonical_epoch(epoch) -> str | None:
    """``epoch`` (datetime or ISO 8601 string, ``Z`` accepted) as ``YYYY-MM-DDTHH:MM:SS[.ffffff]Z``
    UTC (None stays None), so two spellings of one instant are one run."""
    if epoch is None:
        return None
    from hpgm_ros.scenarios.realsky import parse_epoch_utc

    when = parse_epoch_utc(epoch)
    return when.strftime("%Y-%m-%dT%H:%M:%S") + (f".{when.microsecond:06d}" if when.microsecond else "") + "Z"


def build_study_plan(scenarios: Iterable[str], methods: Iterable[str], particles: Iterable[int],
                     seeds: Iterable[int], *, max_observations: int | None = None,
                     metric_samples: int = 20000, epoch_utc=None, frames: str = "paper", dynamics: str = "cr3bp",
                     truth_dynamics: str | None = None, angles: str = "azel") -> list[StudyRun]:
    """Every (scenario, method, particles, seed), scenario-major then seed (duplicates dropped),
    all in one sky (``epoch_utc, frames, dynamics, truth_dynamics, angles``: as
    :func:`~hpgm_ros.analysis.experiment.run_experiment`; checked here by building the
    :class:`~hpgm_ros.analysis.experiment.ExperimentSpec` of the first run)."""
    from hpgm_ros.filters.hpgm import METHODS
    from hpgm_ros.scenarios.paper import SCENARIO_NAMES

    scenarios, methods = list(dict.fromkeys(scenarios)), list(dict.fromkeys(methods))
    particles, seeds = list(dict.fromkeys(int(n) for n in particles)), list(dict.fromkeys(int(s) for s in seeds))
    bad = [s for s in scenarios if s not in SCENARIO_NAMES] + [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"unknown scenarios/methods {bad}; scenarios {', '.join(SCENARIO_NAMES)}, "
                         f"methods {', '.join(METHODS)}")
    if not (scenarios and methods and particles and seeds):
        raise ValueError("the grid is empty: give at least one scenario, method, particle count and seed")
    if min(particles) < 100:
        raise ValueError("particles must be >= 100")
    if min(seeds) < 0:
        raise ValueError("seeds must be >= 0")
    if max_observations is not None and max_observations < 1:
        raise ValueError("max_observations must be >= 1")
    if truth_dynamics == dynamics:
        truth_dynamics = None   # the filter's: one run, one id
    epoch = canonical_epoch(epoch_utc)
    plan = [StudyRun(sc, m, n, s, max_observations, int(metric_samples), epoch_utc=epoch, frames=frames,
                     dynamics=dynamics, truth_dynamics=truth_dynamics, angles=angles)
            for sc in scenarios for m in methods for n in particles for s in seeds]
    if plan[0].sky():
        from hpgm_ros.analysis.experiment import ExperimentSpec

        r = plan[0]
        ExperimentSpec(r.scenario, r.method, r.particles, r.seed, **r.experiment_options())   # raises if inconsistent
    return plan


@functools.lru_cache(maxsize=4)
def cached_scenario(name: str, seed: int, sky: tuple = ()):
    """``build_scenario(name, seed=seed)`` (in the sky ``sky``, sorted (key, value) pairs of
    :meth:`StudyRun.sky`; the paper's when empty), built once per process for the last few
    (a worker runs many methods and particle counts on one scenario)."""
    if sky:
        from hpgm_ros.analysis.experiment import ExperimentSpec

        return ExperimentSpec(name, "hpgm", 100, int(seed), **dict(sky)).build_scenario()
    from hpgm_ros.scenarios.paper import build_scenario
    return build_scenario(name, seed=seed)


def execute_study_run(run: StudyRun) -> dict:
    """Run one grid point; returns the ``experiment --json`` document plus ``"run": run.as_dict()``."""
    from hpgm_ros.analysis.experiment import run_experiment

    sky = run.experiment_options()
    r = run_experiment(run.scenario, run.method, run.particles, run.seed,
                       max_observations=run.max_observations, metric_samples=run.metric_samples,
                       scenario=cached_scenario(run.scenario, run.seed, tuple(sorted(sky.items()))), **sky)
    r["run"] = run.as_dict()
    return r


#: The truth's HPD level above which an update counts as inconsistent in the per-update metrics.
HPD_GATE = 0.999


def per_update_consistency(steps: list[dict]) -> dict:
    """Per-update consistency of one run (its ``experiment --json`` steps).

    ``n_updates_with_hpd``: updates with a truth HPD level; ``hpd_max_after_update_2``: the
    largest HPD level at updates 3 and later (after the paper's two PGM-II updates; null when
    there is none); ``n_updates_hpd_above_0999``: updates (all of them) whose HPD level exceeds
    0.999, ``updates_hpd_above_0999`` their indices; ``min_cov_ratio_to_batch``: the smallest
    ``cov_ratio_to_batch_min`` (the reported
    covariance against the CRLB of the observations so far) over the updates whose posterior is
    one Gaussian (where the batch posterior is the comparison: with several components, early in
    a pass, the linearised bound with the prior box as Gaussian information is no lower bound of
    the uniform-prior problem, and the filter's PGM-II posteriors sit at 0.05-0.4 of it; null
    when no such update); ``min_cov_ratio_to_batch_all_updates``: the same over every update;
    ``n_monitor_alarms``: updates whose monitor status is not ``ok``.
    """
    steps = [s for s in steps if isinstance(s, dict)] if isinstance(steps, list) else []

    def num(v) -> TypeGuard[float]:
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    hpd = [(s.get("index"), s["truth_hpd"]) for s in steps if num(s.get("truth_hpd"))]
    late = [h for i, h in hpd if num(i) and i > 2]
    every = [s for s in steps if num(s.get("cov_ratio_to_batch_min"))]
    gauss = [s["cov_ratio_to_batch_min"] for s in every if s.get("n_components") == 1]
    return {"n_updates_with_hpd": len(hpd),
            "hpd_max_after_update_2": max(late) if late else None,
            "n_updates_hpd_above_0999": int(sum(h > HPD_GATE for _, h in hpd)),
            "updates_hpd_above_0999": [i for i, h in hpd if h > HPD_GATE],
            "min_cov_ratio_to_batch": min(gauss) if gauss else None,
            "min_cov_ratio_to_batch_all_updates": min(s["cov_ratio_to_batch_min"] for s in every) if every else None,
            "n_monitor_alarms": int(sum(isinstance(s.get("monitor"), dict) and s["monitor"].get("status", "ok") != "ok"
                                        for s in steps))}


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def validate_study_record(run: StudyRun, record) -> str | None:
    """Why ``record`` is not the result of ``run`` (None if it is): the type and schema that
    :func:`study_entry` and the run file rely on, the grid point it claims to be, JSON without NaN.

    A worker is trusted only after TLS authentication (docs/RELIABILITY.md, "Dask"); this check
    keeps a malformed or mislabelled result from crashing the study or landing under another run.
    """
    if not isinstance(record, dict):
        return f"a {type(record).__name__}, not a dict"
    if record.get("run") != run.as_dict():
        return "its 'run' is not the grid point submitted"
    for key, want in (("scenario", run.scenario), ("method", run.method), ("particles", run.particles),
                      ("seed", run.seed)):
        if record.get(key) != want or type(record.get(key)) is not type(want):
            return f"{key} is not {want!r}"
    checks = (("final", lambda v: v is None or isinstance(v, dict)), ("n_observations", lambda v: _is_int(v) and v >= 0),
              ("failed_at_step", lambda v: v is None or _is_int(v)), ("error", lambda v: v is None or isinstance(v, str)),
              ("total_runtime_s", lambda v: _is_number(v) and v >= 0))
    for key, ok in checks:
        if key not in record:
            return f"no {key!r}"
        if not ok(record[key]):
            return f"{key!r} has an unexpected type or value ({type(record[key]).__name__})"
    try:
        json.dumps(record, allow_nan=False)
    except (TypeError, ValueError) as exc:
        return f"not plain JSON ({str(exc)[:100]})"
    return None


def study_entry(record: dict) -> dict:
    """The per-run entry of ``study --json``: ``scenario, method, particles, seed, final`` (the
    ``experiment --json`` final block), plus ``n_observations, failed_at_step, error,
    total_runtime_s`` and the per-update consistency of :func:`per_update_consistency`
    (``hpd_max_after_update_2``, ``n_updates_hpd_above_0999``, ``min_cov_ratio_to_batch``,
    ``n_updates_with_hpd``, ``n_monitor_alarms``)."""
    sky = {k: record["run"][k] for k in SKY_DEFAULTS if isinstance(record.get("run"), dict) and k in record["run"]}
    if sky:   # a real-sky run says which sky (all five settings, the defaults filled in)
        sky = {k: sky.get(k, d) for k, d in SKY_DEFAULTS.items()}
        if sky["truth_dynamics"] is None:
            sky["truth_dynamics"] = sky["dynamics"]
    return {"scenario": record["scenario"], "method": record["method"], "particles": record["particles"],
            "seed": record["seed"], **sky, "final": record["final"], "n_observations": record["n_observations"],
            "failed_at_step": record["failed_at_step"], "error": record["error"],
            "total_runtime_s": record["total_runtime_s"], **per_update_consistency(record.get("steps") or [])}


def _median_ratio(finals: list[dict], key: str, bound_key: str) -> list | None:
    rows = [np.asarray(f[key], float) / np.asarray(f[bound_key], float) for f in finals
            if f.get(key) is not None and f.get(bound_key) is not None and None not in f[key] + f[bound_key]]
    return np.median(np.array(rows), axis=0).tolist() if rows else None


def summarize_study(entries: Iterable[dict]) -> list[dict]:
    """Per (scenario, sky, method, particles), over seeds (a real-sky group carries its sky: the
    keys of :data:`SKY_DEFAULTS`, as :func:`study_entry`): ``n_runs``, ``n_failed``, ``n_consistent``
    (final NEES <= 22.46 and HPD <= 0.999, no failure), ``seeds_inconsistent``,
    ``median_ratio_std_enu_to_crlb`` (6: E, N, U, vE, vN, vU; inertial velocity),
    ``median_ratio_std_enu_fixed_to_crlb`` (6; Earth-fixed velocity), ``median_final_std_enu``,
    ``median_final_crlb_std_enu``, ``median_final_std_enu_fixed``, ``median_final_crlb_std_enu_fixed``
    (6 each, km and km/s), ``median_runtime_s``, and per update (:func:`_update_fractions`):
    ``fraction_updates_hpd_above_0999`` (the fraction of (run, update) pairs whose truth HPD
    level exceeds 0.999), ``n_run_updates_with_hpd``, ``min_cov_ratio_to_batch``,
    ``n_runs_with_monitor_alarm``, ``runs_hpd_above_0999`` ({seed: [updates]} of the runs with any)."""
    groups: dict[tuple, list[dict]] = {}
    for e in entries:
        sky = tuple((k, e[k]) for k in SKY_DEFAULTS if k in e)
        groups.setdefault((e["scenario"], e["method"], int(e["particles"]), sky), []).append(e)
    out = []
    for (sc, m, n, sky), runs in sorted(groups.items(), key=lambda kv: (kv[0][:3], repr(kv[0][3]))):
        runs = sorted(runs, key=lambda e: e["seed"])
        finals = [e["final"] for e in runs if e["final"] is not None]
        ok = [bool(e["final"] and e["final"].get("consistent")) and e["failed_at_step"] is None for e in runs]

        def med(key, finals=finals):
            rows = [f[key] for f in finals if f.get(key) is not None and None not in f[key]]
            return np.median(np.array(rows, float), axis=0).tolist() if rows else None

        out.append({
            "scenario": sc, **dict(sky), "method": m, "particles": n, "n_runs": len(runs),
            "seeds": [e["seed"] for e in runs],
            "n_failed": sum(e["failed_at_step"] is not None for e in runs),
            "n_consistent": int(sum(ok)),
            "seeds_inconsistent": [e["seed"] for e, c in zip(runs, ok, strict=True) if not c],
            "median_ratio_std_enu_to_crlb": _median_ratio(finals, "std_enu", "crlb_std_enu"),
            "median_ratio_std_enu_fixed_to_crlb": _median_ratio(finals, "std_enu_fixed", "crlb_std_enu_fixed"),
            "median_final_std_enu": med("std_enu"), "median_final_crlb_std_enu": med("crlb_std_enu"),
            "median_final_std_enu_fixed": med("std_enu_fixed"),
            "median_final_crlb_std_enu_fixed": med("crlb_std_enu_fixed"),
            "median_runtime_s": float(np.median([e["total_runtime_s"] for e in runs])),
            **_update_fractions(runs),
        })
    return out


def _update_fractions(runs: list[dict]) -> dict:
    """Over the (run, update) pairs of a group: ``n_run_updates_with_hpd`` and
    ``fraction_updates_hpd_above_0999`` (null without any), ``min_cov_ratio_to_batch`` (the
    smallest over the runs), ``n_runs_with_monitor_alarm``."""
    n = sum(int(e.get("n_updates_with_hpd") or 0) for e in runs)
    bad = sum(int(e.get("n_updates_hpd_above_0999") or 0) for e in runs)
    ratios = [e["min_cov_ratio_to_batch"] for e in runs if e.get("min_cov_ratio_to_batch") is not None]
    return {"n_run_updates_with_hpd": n, "fraction_updates_hpd_above_0999": bad / n if n else None,
            "min_cov_ratio_to_batch": min(ratios) if ratios else None,
            "n_runs_with_monitor_alarm": int(sum(bool(e.get("n_monitor_alarms")) for e in runs)),
            "runs_hpd_above_0999": {str(e["seed"]): list(e.get("updates_hpd_above_0999") or [])
                                    for e in runs if e.get("n_updates_hpd_above_0999")}}
