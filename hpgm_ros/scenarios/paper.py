"""The paper's three tracking scenarios (section 5): truth trajectory plus observation schedule.

Each :class:`Scenario` holds the truth (CR3BP, integrated once with scipy ``solve_ivp``
DOP853, rtol = atol = 1e-12, dense output, from t = 0 = the epoch, in synodic nondimensional
coordinates; cached per initial state and span) and the noisy az/el observations of it from
the site. ``docs/REFERENCES.md``, "Paper scenarios":

=========  ==========================  ==============================================  ==========================
name       trajectory                  schedule                                        horizon
=========  ==========================  ==============================================  ==========================
nrho       9:2 southern NRHO           every 40 min during the first pass              end of the first pass
l2         L2 approach trajectory      every 24 h at the next visible time             12 days after L2 passage
butterfly  southern butterfly          every 3 h in pass 1, then 1 random per pass     one period (~12.19 d)
=========  ==========================  ==============================================  ==========================

Default visibility (:data:`DEFAULT_VISIBILITY`), the same for all three scenarios: elevation
mask 5 deg, lunar occultation on, at least 0.3 deg from the Moon's centre, no Sun condition.

* **Elevation mask 5 deg.** It gives the NRHO a first pass of 10.6 h and, at 40 min, 16
  observations: the paper's Example 1 ("stays above the local horizon ... for roughly 10
  hours"; 16 observations, docs/REFERENCES.md). Measured first-pass lengths (default frame model):
  0 deg 11.4 h (18 obs), 5 deg 10.6 h (16), 10 deg 9.8 h (15), 15 deg 8.9 h (14).
* **Minimum Moon angle 0.3 deg.** The lunar disk has an angular radius of about 0.26 deg;
  0.3 deg keeps the target a little clear of the bright limb (occultation alone is 0.26 deg).
  Measured on the L2 approach trajectory (passes above 5 deg, angle to the Moon's centre
  within each pass, deg): 8-19 h 0.38-0.76, 32-37 h 0.26-0.40 (ends in occultation), 62-69 h
  0.26-0.51, 82-94 h 0.46-0.82, 107-119 h 0.63-0.85, 132-143 h 0.44-0.52, 160-168 h 0.26-0.36,
  181-193 h 1.35-1.74, growing after that. The target swings across the lunar disk twice (near
  t = 48 h and t = 156 h, geocentric in-plane angle -0.70 -> +0.75 -> -1 deg), so it stays
  within ~1 deg of the Moon for its first ~180 h, but the angle is NOT monotonic: every
  threshold was tried (0 to 1 deg in steps, masks 5 and 10 deg) and none leaves >= 3 daily
  observations before a >= 4 day gap (the longest gap any threshold gives is 3.4 days, with
  0.53-0.7 deg and 1-3 observations before it; >= 0.86 deg gives no observation before
  t = 181 h). Up to 0.35 deg the passes at ~8, ~32 and ~62 h all stay observable.
* **The Example 2 gap is therefore a tasking blackout** (:data:`L2_BLACKOUT_START_S` to the
  time the truth leaves the 1 deg cone around the Moon for good, about 180 h): the daily
  schedule requests nothing in it. Its start, 80 h, is where the authors' own data generator
  for this trajectory (thejmadi/PAR-PGM, ``OrbitDataBuilder.py``: measurement segments
  0-80 h, none 80-250 h) stops measuring; its end is the geometry above. Result with the
  defaults: observations at ~7.6, ~32.5, ~62.5 h (H-PGM has done its 2 PGM-II updates and
  switched to PGM-I), none until ~181.5 h (a ~5.0 day gap, the paper's "roughly a five-day
  period"), then one every ~24.7 h to the horizon. The blackout is reported in
  ``Scenario.summary()['blackouts_s']``; ``visible()`` stays purely geometric.
* The Sun is ignored by default (the paper does not mention day/night): with the default
  frame model the Moon and target sit 17-47 deg from the Sun during the first week, in daylight
  at College Station, so ``night_only`` would leave a single observation before t = 160 h.

The seed drives two of the run's named streams (:func:`hpgm_ros.astro.random.run_streams`):
``schedule`` for random schedule times (butterfly), ``noise`` for the measurement noise, so
changing ``noise_arcsec`` never moves the observation times, and neither is a stream the
filter or the metrics of an experiment with the same seed draw from.
"""
from __future__ import annotations

import math

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, Site, eci_to_synodic, synodic_to_eci
from hpgm_ros.sensors.telescope import (
    Schedule,
    VisibilityConfig,
    simulate_observations,
)

__all__ = [
    "SCENARIO_NAMES",
    "DEFAULT_VISIBILITY",
    "L2_BLACKOUT_START_S",
    "L2_BLACKOUT_MOON_CONE_DEG",
    "Scenario",
    "build_scenario",
    "propagate_truth",
    "l2_x_nd",
    "SCENARIOS",
]

from hpgm_ros.scenarios.scenario import Scenario  # the one scenario type (the real sky's too)
from hpgm_ros.scenarios.trajectories import (  # the registry and builders shared with the real sky
    DEFAULT_VISIBILITY,
    L2_BLACKOUT_MOON_CONE_DEG,
    L2_BLACKOUT_START_S,
    SCENARIO_NAMES,
    SCENARIOS,
    l2_x_nd,
    maneuver_events,
    orbit_for,
    propagate_truth,
    schedule_times,
    spans,
    truth_rhs,
)

_rhs = truth_rhs  # the former private name (test_scenarios checks it against dynamics.cr3bp_rhs)


def _maneuvered_solution(sol, maneuver, model: FrameModel, span_s: float):
    """The dense synodic solution ``sol`` (nondimensional time) with ``maneuver``'s delta-v added
    in the frame model's ECI at its epoch (:mod:`hpgm_ros.scenarios.maneuver`)."""
    from hpgm_ros.scenarios.maneuver import PiecewiseTruth

    tu, mu, t_b = model.constants.time_s, model.constants.mu, float(maneuver.t_s)
    if not 0.0 <= t_b < span_s:
        raise ValueError(f"the manoeuvre epoch {t_b} s lies outside the truth span [0, {span_s:.1f}) s")
    x_eci = np.asarray(synodic_to_eci(np.asarray(sol(t_b / tu), dtype=float).reshape(1, 6), np.array([t_b]), model),
                       dtype=float).reshape(6)
    syn = np.asarray(eci_to_synodic(maneuver.applied_to(x_eci)[None], np.array([t_b]), model), dtype=float).reshape(6)
    after = propagate_truth(syn, (span_s - t_b) / tu, mu=mu)
    return PiecewiseTruth(sol, lambda t_nd: after(t_nd - t_b / tu), t_b / tu, layout="columns")


def build_scenario(name: str, *, seed: int = 0, noise_arcsec: float = 1.5,
                   site: Site = COLLEGE_STATION, model: FrameModel | None = None,
                   visibility: VisibilityConfig | None = None,
                   schedule: Schedule | None = None, epoch_utc=None, frames: str = "paper",
                   dynamics: str = "cr3bp", angles: str = "azel", force_model: str = "point-mass",
                   amr_m2_per_kg: float | None = None, maneuver=None):
    """Build one of the paper's scenarios (truth, schedule, noisy observations).

    Parameters
    ----------
    name : {'nrho', 'l2', 'butterfly'}
        Scenario (paper section 5, Examples 1-3).
    seed : int
        Seed of the random schedule times and of the measurement noise (independent streams).
    noise_arcsec : float
        One-sigma noise per angle, arcsec (0 = noiseless model predictions).
    site : Site
        Observer (default College Station, TX).
    model : FrameModel, optional
        Frame model; default ``FrameModel()`` (epoch 2024-05-03 02:41:15 UTC, authors' axes).
    visibility : VisibilityConfig, optional
        Default :data:`DEFAULT_VISIBILITY` (5 deg mask, occultation, 0.3 deg from the Moon).
    schedule : Schedule, optional
        Override the scenario's schedule (see :mod:`hpgm_ros.sensors.telescope`); the default
        ``l2`` schedule carries the Example 2 blackout (module docstring).

    epoch_utc : datetime or ISO 8601 string, optional
        UTC of t = 0.  With the paper frames: ``FrameModel(epoch_utc=...)`` (the paper's world at
        another epoch); with ``frames="iers"`` the real sky at that epoch (default: the authors').
    frames : 'paper' (default) or 'iers'
        'iers' builds :func:`hpgm_ros.scenarios.realsky.build_realsky_scenario` (the trajectory
        carried to the DE421 Moon's frame at the epoch, night-only visibility by default).
    dynamics : 'cr3bp' (default) or 'ephemeris' (the truth's; 'ephemeris' needs 'iers').
    angles : 'azel' (default) or 'radec' (the pair in ``observations``; 'radec' needs 'iers').
    force_model, amr_m2_per_kg : the truth's forces with ``dynamics='ephemeris'``
        (:func:`hpgm_ros.scenarios.realsky.force_model_options`; 'point-mass' default).
    maneuver : an :class:`~hpgm_ros.scenarios.maneuver.ImpulsiveManeuver` of the truth (the
        delta-v in the paper's ECI, GCRS with 'iers'), or None (:mod:`hpgm_ros.scenarios.maneuver`).

    Returns
    -------
    Scenario (with its real-sky part ``realsky`` when ``frames='iers'``)
        ``nrho``: horizon = end of the first pass; ``l2``: horizon = L2 passage + 12 days;
        ``butterfly``: horizon = one period.
    """
    if frames == "iers":
        from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC
        from hpgm_ros.scenarios.realsky import build_realsky_scenario
        if model is not None:
            raise ValueError("frames='iers' builds its own frame model: do not pass model")
        return build_realsky_scenario(name, epoch_utc=AUTHORS_EPOCH_UTC if epoch_utc is None else epoch_utc,
                                      seed=seed, noise_arcsec=noise_arcsec, site=site, dynamics=dynamics,
                                      angles=angles, visibility=visibility, schedule=schedule,
                                      force_model=force_model, amr_m2_per_kg=amr_m2_per_kg,
                                      maneuver=maneuver)
    if frames != "paper":
        raise ValueError(f"frames must be 'paper' or 'iers', got {frames!r}")
    if dynamics != "cr3bp":
        raise ValueError(f"dynamics {dynamics!r} needs the real sky: use frames='iers' (the paper frames "
                         "are the CR3BP's own)")
    if force_model != "point-mass" or amr_m2_per_kg is not None:
        raise ValueError(f"force model {force_model!r} needs the real sky (frames='iers', dynamics='ephemeris')")
    if angles != "azel":
        raise ValueError(f"angles {angles!r} needs the real sky: use frames='iers'")
    if epoch_utc is not None:
        if model is not None:
            raise ValueError("give epoch_utc or model, not both")
        from hpgm_ros.scenarios.realsky import parse_epoch_utc
        model = FrameModel(epoch_utc=parse_epoch_utc(epoch_utc))
    if name not in SCENARIO_NAMES:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIO_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if not (isinstance(noise_arcsec, (int, float, np.floating, np.integer))
            and math.isfinite(noise_arcsec) and noise_arcsec >= 0.0):
        raise ValueError(f"noise_arcsec must be finite and >= 0, got {noise_arcsec!r}")
    if not isinstance(site, Site):
        raise ValueError(f"site must be a Site, got {type(site).__name__}")
    model = FrameModel() if model is None else model
    if not isinstance(model, FrameModel):
        raise ValueError(f"model must be a FrameModel, got {type(model).__name__}")
    cfg = DEFAULT_VISIBILITY if visibility is None else visibility
    mu = model.constants.mu
    tu = model.constants.time_s

    state0, period_nd = orbit_for(name)
    span_s, search_end_s, events = spans(name, state0, period_nd, mu, tu)
    sol = propagate_truth(state0, span_s / tu, mu=mu)
    if maneuver is not None:
        sol = _maneuvered_solution(sol, maneuver, model, span_s)
        events.update(maneuver_events(maneuver))

    def truth_eci(t: np.ndarray) -> np.ndarray:
        return np.asarray(synodic_to_eci(np.asarray(sol(t / tu)).reshape(6, -1).T, t, model),
                          dtype=float).reshape(-1, 6)

    times, first_pass, horizon_s, blackouts, noise_rng = schedule_times(
        name, truth_eci, site, model, cfg, search_end_s, events, schedule, seed)
    obs = simulate_observations(times, truth_eci(times), site, model, noise_rng,
                                sigma_rad=noise_arcsec * ARCSEC_RAD) if times.size else ()

    x0 = np.array(state0, dtype=float)
    x0.setflags(write=False)
    return Scenario(name=name, model=model, site=site, truth_initial_nd=x0, period_nd=period_nd,
                    horizon_s=float(horizon_s), observations=tuple(obs), first_pass=first_pass,
                    visibility=cfg, seed=int(seed), noise_arcsec=float(noise_arcsec),
                    truth_span_s=float(span_s), events=events, blackouts_s=blackouts, _solution=sol)
