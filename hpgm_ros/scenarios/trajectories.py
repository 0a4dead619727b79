"""The paper's scenarios as data: the registry :data:`SCENARIOS` and the builders both skies share.

:mod:`hpgm_ros.scenarios.paper` (the paper frames) and :mod:`hpgm_ros.scenarios.realsky` (the
same trajectories in the real sky) both build on this module, so neither imports the other's
internals: the trajectories (:func:`orbit_for`), the truth spans and events (:func:`spans`), the
CR3BP truth (:func:`propagate_truth`), the visibility and tasking (:func:`schedule_times`,
:data:`DEFAULT_VISIBILITY`, the Example 2 blackout).  A new scenario is one more
:class:`ScenarioDefinition` in :data:`SCENARIOS` (docs/EXTENDING.md).  The reasons behind each
number are in the docstring of :mod:`hpgm_ros.scenarios.paper`.

Units: s (``t_s`` from the epoch), nondimensional synodic states and times (``_nd``; ``tu`` the
time unit in s, ``mu`` the mass parameter), deg where named.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq, minimize_scalar

from hpgm_ros.astro import orbits
from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import Site
from hpgm_ros.astro.random import run_streams
from hpgm_ros.sensors.telescope import (
    Daily,
    Schedule,
    VisibilityConfig,
    every_during_first_pass,
    find_passes,
    first_pass_then_random,
    visibility_masks,
)

__all__ = [
    "SCENARIOS",
    "SCENARIO_NAMES",
    "ScenarioDefinition",
    "scenario_definition",
    "DEFAULT_VISIBILITY",
    "L2_BLACKOUT_START_S",
    "L2_BLACKOUT_MOON_CONE_DEG",
    "GRID_STEP_S",
    "orbit_for",
    "spans",
    "schedule_times",
    "propagate_truth",
    "truth_rhs",
    "l2_x_nd",
    "frame_model_dict",
    "maneuver_events",
]

#: Default visibility of all three scenarios; see the module docstring for the reasons.
DEFAULT_VISIBILITY = VisibilityConfig(elevation_mask_deg=5.0, moon_occultation=True,
                                      min_moon_angle_deg=0.3)

#: Start of the Example 2 tasking blackout, s (80 h: end of the authors' measured segment).
L2_BLACKOUT_START_S = 80.0 * 3600.0
#: The blackout ends when the truth last leaves this cone around the Moon's centre, deg.
L2_BLACKOUT_MOON_CONE_DEG = 1.0

_DAY_S = 86400.0
_HOUR_S = 3600.0
#: Grid step used to find passes and to evaluate summaries, s.
_GRID_STEP_S = 60.0
#: Extra truth span beyond the horizon, s (so visibility searches at the horizon are defined).
_TRUTH_MARGIN_S = _DAY_S


# --------------------------------------------------------------------------------------------
# Truth propagation
# --------------------------------------------------------------------------------------------
def truth_rhs(mu: float) -> Callable[[float, np.ndarray], np.ndarray]:
    """Single-state CR3BP rhs (paper Eq. 1) for solve_ivp; scalar arithmetic because solve_ivp
    calls it one state at a time (test_scenarios checks it against ``dynamics.cr3bp_rhs``)."""
    one_m = 1.0 - mu

    def f(_t: float, y: np.ndarray) -> np.ndarray:
        x, yy, z, vx, vy, vz = y
        r1_3 = ((x + mu) ** 2 + yy * yy + z * z) ** 1.5
        r2_3 = ((x - one_m) ** 2 + yy * yy + z * z) ** 1.5
        c1, c2 = one_m / r1_3, mu / r2_3
        return np.array([vx, vy, vz,
                         2.0 * vy + x - c1 * (x + mu) - c2 * (x - one_m),
                         -2.0 * vx + yy - (c1 + c2) * yy,
                         -(c1 + c2) * z])

    return f


@functools.lru_cache(maxsize=32)
def _truth_solution(state0: tuple[float, ...], t_end_nd: float, mu: float):
    sol = solve_ivp(truth_rhs(mu), (0.0, t_end_nd), np.array(state0), method="DOP853",
                    rtol=1e-12, atol=1e-12, dense_output=True)
    if sol.status != 0:
        raise RuntimeError(f"truth propagation failed: {sol.message}")
    return sol.sol


def propagate_truth(state0_nd, t_end_nd: float, *, mu: float = EARTH_MOON.mu):
    """Dense CR3BP solution from t = 0 (cached).

    Parameters
    ----------
    state0_nd : array_like, shape (6,)
        Synodic nondimensional state at t = 0.
    t_end_nd : float
        End of the span, nondimensional time (> 0).
    mu : float
        Mass parameter.

    Returns
    -------
    scipy.integrate.OdeSolution
        ``sol(t_nd)`` -> (6,) or (6, M); DOP853, rtol = atol = 1e-12.
    """
    x0 = np.asarray(state0_nd, dtype=float).reshape(-1)
    if x0.shape != (6,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"state0_nd must be 6 finite numbers, got shape {x0.shape}")
    if not (math.isfinite(t_end_nd) and t_end_nd > 0.0):
        raise ValueError(f"t_end_nd must be > 0, got {t_end_nd!r}")
    return _truth_solution(tuple(float(v) for v in x0), float(t_end_nd), float(mu))


def l2_x_nd(mu: float = EARTH_MOON.mu) -> float:
    """x of the L2 point, synodic nondimensional (root of dU/dx = 0 beyond the Moon)."""

    def dudx(x: float) -> float:
        return x - (1.0 - mu) * (x + mu) / abs(x + mu) ** 3 - mu * (x - 1.0 + mu) / abs(x - 1.0 + mu) ** 3

    return brentq(dudx, 1.0 - mu + 1e-6, 2.0, xtol=1e-15)


def frame_model_dict(model) -> dict:
    d = dict(model.as_dict()) if hasattr(model, "as_dict") else {}
    out: dict[str, Any] = {}
    for k, v in d.items():  # make it JSON-safe whatever as_dict returns
        if isinstance(v, (bool, int, float, str)) or v is None:
            out[k] = v
        elif hasattr(v, "isoformat"):
            out[k] = v.isoformat()
        elif isinstance(v, dict):
            out[k] = {kk: (vv if isinstance(vv, (bool, int, float, str)) or vv is None else str(vv))
                      for kk, vv in v.items()}
        else:
            out[k] = str(v)
    return out


# --------------------------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------------------------

def _l2_passage_s(sol, span_nd: float, mu: float, tu: float) -> float:
    """Time of closest approach to L2, s (searched on a 10-min grid, then refined)."""
    xl2 = np.array([l2_x_nd(mu), 0.0, 0.0])
    t = np.linspace(0.0, span_nd, int(span_nd * tu / 600.0) + 1)
    d = np.linalg.norm(sol(t)[:3].T - xl2, axis=1)
    i = int(np.argmin(d))
    lo, hi = t[max(i - 1, 0)], t[min(i + 1, t.size - 1)]
    res = minimize_scalar(lambda s: float(np.linalg.norm(sol(s)[:3] - xl2)),
                          bounds=(lo, hi), method="bounded", options={"xatol": 1e-10})
    return float(res.x * tu)


def _last_exit_from_moon_cone_s(t_grid: np.ndarray, moon_angle_rad: np.ndarray, cone_deg: float) -> float:
    """Last grid time at which the Moon angle is still inside ``cone_deg`` (then it stays out)."""
    inside = np.flatnonzero(moon_angle_rad < math.radians(cone_deg))
    if inside.size == 0:
        return float(t_grid[0])
    return float(t_grid[min(inside[-1] + 1, t_grid.size - 1)])


@dataclass(frozen=True)
class ScenarioDefinition:
    """One of the paper's scenarios as data (module docstring of :mod:`hpgm_ros.scenarios.paper`).

    Attributes
    ----------
    name : the ``--scenario`` value.
    orbit : ``() -> (state0_nd (6,), period_nd or None)``, the synodic initial state at t = 0.
    spans : ``(state0_nd, period_nd, mu, tu) -> (truth span s, visibility search end s, events)``.
    default_schedule : ``(blackouts_s) -> Schedule``, the paper's tasking.
    horizon_at_first_pass_end : the horizon is the end of the first pass (else the search end).
    tasking_blackout : the Example 2 blackout applies (from :data:`L2_BLACKOUT_START_S` until the
        truth leaves the :data:`L2_BLACKOUT_MOON_CONE_DEG` cone around the Moon).
    """

    name: str
    orbit: Callable[[], tuple[np.ndarray, float | None]]
    spans: Callable[..., tuple[float, float, dict]]
    default_schedule: Callable[..., Schedule]
    horizon_at_first_pass_end: bool = False
    tasking_blackout: bool = False


def _periodic(orbit_fn) -> Callable[[], tuple[np.ndarray, float]]:
    def orbit():
        orb = orbit_fn()
        return np.asarray(orb.state0_nd, dtype=float), float(orb.period_nd)
    return orbit


def _nrho_spans(state0, period_nd, mu: float, tu: float) -> tuple[float, float, dict]:
    # horizon = end of the first pass (found by schedule_times); truth over one period for the closure
    span_s = max(period_nd * tu, 3.0 * _DAY_S)
    return span_s, span_s, {}


def _l2_spans(state0, period_nd, mu: float, tu: float) -> tuple[float, float, dict]:
    events: dict[str, float] = {}
    span_s = 16.0 * _DAY_S + _TRUTH_MARGIN_S
    sol = propagate_truth(state0, span_s / tu, mu=mu)
    events["t_l2_s"] = _l2_passage_s(sol, span_s / tu, mu, tu)
    search_end_s = events["t_l2_s"] + 12.0 * _DAY_S  # Example 2 horizon
    if search_end_s > span_s:
        raise RuntimeError("L2 passage later than expected; truth span too short")
    return span_s, search_end_s, events


def _one_period_spans(state0, period_nd, mu: float, tu: float) -> tuple[float, float, dict]:
    span_s = period_nd * tu + _TRUTH_MARGIN_S
    return span_s, period_nd * tu, {}  # Example 3: one full orbit


#: The paper's scenarios by name (Examples 1-3 of section 5).
SCENARIOS: dict[str, ScenarioDefinition] = {d.name: d for d in (
    ScenarioDefinition("nrho", _periodic(orbits.nrho_9_2_south), _nrho_spans,
                       lambda blackouts_s=(): every_during_first_pass(40.0 * 60.0, step_s=_GRID_STEP_S),  # Example 1
                       horizon_at_first_pass_end=True),
    ScenarioDefinition("l2", lambda: (np.asarray(orbits.l2_approach_state(), dtype=float), None), _l2_spans,
                       lambda blackouts_s=(): Daily(_DAY_S, search_step_s=_GRID_STEP_S,
                                                    blackouts_s=tuple(blackouts_s)),  # Example 2
                       tasking_blackout=True),
    ScenarioDefinition("butterfly", _periodic(orbits.butterfly_south), _one_period_spans,
                       lambda blackouts_s=(): first_pass_then_random(3.0 * _HOUR_S, step_s=_GRID_STEP_S)),  # Example 3
)}
#: Their names, in the paper's order.
SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIOS)


def scenario_definition(name: str) -> ScenarioDefinition:
    """The :class:`ScenarioDefinition` of ``name``; ValueError for an unknown one."""
    try:
        return SCENARIOS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIO_NAMES)}") from None


def orbit_for(name: str) -> tuple[np.ndarray, float | None]:
    """(state0_nd (6,), period_nd or None) of a scenario's trajectory."""
    return scenario_definition(name).orbit()


def spans(name: str, state0, period_nd, mu: float, tu: float) -> tuple[float, float, dict]:
    """``(truth span s, search end s, events)`` of a scenario (``events['t_l2_s']`` for l2, from the CR3BP)."""
    return scenario_definition(name).spans(state0, period_nd, mu, tu)


def schedule_times(name: str, truth_eci: Callable[[np.ndarray], np.ndarray], site: Site, model, cfg: VisibilityConfig,
                    search_end_s: float, events: dict, schedule: Schedule | None, seed: int):
    """The observation times of a scenario whose truth is ``truth_eci(t (M,)) -> (M, 6)``.

    Visibility under ``cfg``, the Example 2 blackout (l2), the first pass and horizon, then the
    schedule's times drawn from the run's ``schedule`` stream (:func:`hpgm_ros.astro.random.run_streams`).
    Returns ``(times (M,), first_pass, horizon_s, blackouts, the noise Generator)``; ``events`` gains
    ``t_moon_cone_exit_s`` for l2. Shared by the paper and the real-sky builders.
    """
    definition = scenario_definition(name)

    def masks(t):
        return visibility_masks(t, truth_eci(t), site, model, cfg)

    def visible_fn(t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if t.size == 0:
            return np.zeros(0, dtype=bool)
        return masks(t).visible

    blackouts: tuple[tuple[float, float], ...] = ()
    if definition.tasking_blackout:
        grid = np.arange(0.0, search_end_s, _GRID_STEP_S)
        t_exit = _last_exit_from_moon_cone_s(grid, masks(grid).moon_angle_rad, L2_BLACKOUT_MOON_CONE_DEG)
        events["t_moon_cone_exit_s"] = t_exit
        if t_exit > L2_BLACKOUT_START_S:
            blackouts = ((L2_BLACKOUT_START_S, t_exit),)
    if schedule is None:
        sched = definition.default_schedule(blackouts)
    else:
        sched = schedule
        blackouts = tuple(getattr(schedule, "blackouts_s", ()))

    passes = find_passes(visible_fn, 0.0, search_end_s, step_s=_GRID_STEP_S)
    if passes.shape[0] == 0:
        raise RuntimeError(f"scenario {name!r}: the target is never visible with {cfg}")
    first_pass = (float(passes[0, 0]), float(passes[0, 1]))
    horizon_s = first_pass[1] if definition.horizon_at_first_pass_end else search_end_s

    streams = run_streams(int(seed))
    times = sched.times(visible_fn, 0.0, horizon_s, streams["schedule"])
    times = np.sort(np.asarray(times, dtype=float))
    return times, first_pass, horizon_s, blackouts, streams["noise"]



#: Grid step used to find passes and to evaluate summaries, s (public name of the constant above).
GRID_STEP_S = _GRID_STEP_S


def maneuver_events(maneuver) -> dict:
    """The manoeuvre in ``Scenario.events`` (floats): its epoch and delta-v components, m/s."""
    dv = maneuver.dv_mps
    return {"maneuver_t_s": float(maneuver.t_s), "maneuver_dv_x_mps": dv[0], "maneuver_dv_y_mps": dv[1],
            "maneuver_dv_z_mps": dv[2]}
