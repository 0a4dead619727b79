"""The paper's three trajectories carried into the real sky at a user-given UTC epoch.

``build_realsky_scenario(name, epoch_utc=..., dynamics="ephemeris", angles="azel")`` (also
reached as ``paper.build_scenario(name, epoch_utc=..., frames="iers", ...)`` and
``python -m hpgm_ros scenario NAME --epoch ISO --frames iers --dynamics ephemeris``):

1. **Frames** -- ``frames: iers`` (:class:`~hpgm_ros.astro.iers_frames.IersFrameModel` at the
   epoch; GCRS axes, Earth centre, km and km/s; ``t_s`` = TAI seconds from the epoch) with the
   Sun and Moon hooks on the JPL DE421 file (:mod:`hpgm_ros.astro.ephemeris`).
2. **Initial state** -- the paper's synodic nondimensional state (9:2 southern NRHO, L2
   approach, southern butterfly; :mod:`hpgm_ros.astro.orbits`) mapped through the instantaneous
   rotating, pulsating Earth-Moon frame of the DE421 Moon at the epoch
   (:func:`hpgm_ros.astro.rotating_frame.pulsating_to_gcrs`).  No differential correction: the
   CR3BP orbit is not quasi-periodic in the ephemeris model, so it drifts away from the NRHO
   over weeks (the scenario horizons are 0.5-16 days; test_realsky_scenarios bounds the
   distance to the Moon over a week).
3. **Truth** -- ``dynamics: ephemeris`` (Earth, Moon, Sun point masses on DE421,
   :class:`~hpgm_ros.astro.propagation.EphemerisModel`, rtol = atol = 1e-12 on the
   nondimensional states) or ``cr3bp`` (the CR3BP in the Moon's frame at the epoch,
   :class:`~hpgm_ros.astro.propagation.MoonFrameCR3BPModel`), propagated from t = 0.  The
   ephemeris model's time is TDB seconds from TDB(epoch); the scenario uses them as the frame
   model's TAI seconds: TDB - TAI varies by < 3.4 ms over a year, so over a scenario the two
   clocks differ by < 0.3 ms (< 0.3 m along the orbit).  The truth is one dense solution
   (scipy DOP853, rtol = atol = 1e-12, the ephemeris model's own right-hand side; see
   ``_TruthSolution``), evaluated at the observation times and on the visibility grids.
4. **Visibility** -- :data:`REALSKY_VISIBILITY`: the paper's (5 deg elevation mask, lunar
   occultation by the DE421 Moon, 0.3 deg from the Moon's centre) **plus night only** (the
   DE421 Sun below -12 deg at the site).  Schedules as in the paper (every 40 min in the first
   pass for ``nrho``; daily with the Example 2 blackout for ``l2``; every 3 h then one per pass
   for ``butterfly``).
5. **Observations** -- both angle pairs are simulated from the same truth: topocentric geometric
   az/el (refraction removed, :class:`~hpgm_ros.sensors.angles.TopocentricAzElModel`) and
   astrometric, light-time corrected RA/Dec (ICRF axes,
   :class:`~hpgm_ros.sensors.angles.AstrometricRaDecModel`), each with its own independent
   noise (noise stream: az/el first, then RA/Dec, (M, 2) each).  ``observations`` holds the pair
   named by ``angles``; :meth:`Scenario.summary <hpgm_ros.scenarios.scenario.Scenario.summary>` reports both, noisy and noiseless.

Epochs: anything inside DE421 (1899-07-29 .. 2053-10-09 TDB) and the IERS tables (from 1973;
predictions, then held values with a warning, beyond the bundled table: docs/REALSKY.md); the
tests run 2025-2035.
"""
from __future__ import annotations

import functools
import math
from dataclasses import replace
from datetime import datetime, timezone
from typing import Any, Callable

import numpy as np
from scipy.integrate import solve_ivp

from hpgm_ros.astro import ephemeris_dynamics as _eph
from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.ephemeris import de421
from hpgm_ros.astro.frames import COLLEGE_STATION, Site
from hpgm_ros.astro.iers_frames import IersFrameModel
from hpgm_ros.astro.propagation import DYNAMICS, EphemerisModel, MoonFrameCR3BPModel, moon_frame_matrices
from hpgm_ros.astro.rotating_frame import pulsating_to_gcrs
from hpgm_ros.astro.timescales import Epochs
from hpgm_ros.scenarios import trajectories as _traj
from hpgm_ros.scenarios.scenario import RealSkyPart, Scenario
from hpgm_ros.sensors.angles import ANGLE_MODEL_NAMES, AstrometricRaDecModel, TopocentricAzElModel
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.telescope import TWO_PI, Schedule, VisibilityConfig

__all__ = ["REALSKY_VISIBILITY", "RealSkyScenario", "build_realsky_scenario", "parse_epoch_utc",
           "de421_frame_model", "realsky_dynamics_model", "FORCE_MODEL_NAMES", "force_model_options"]

#: Real-sky visibility: the paper's conditions plus night only (Sun below -12 deg).
REALSKY_VISIBILITY = replace(_traj.DEFAULT_VISIBILITY, night_only=True, sun_max_elevation_deg=-12.0)

_TRUTH_RTOL = 1e-12
_TRUTH_ATOL = 1e-12


def parse_epoch_utc(epoch) -> datetime:
    """A timezone-aware UTC datetime from a datetime or an ISO 8601 string (``Z`` accepted)."""
    if isinstance(epoch, datetime):
        when = epoch
    else:
        text = str(epoch).strip()
        if text.endswith(("Z", "z")):
            text = text[:-1] + "+00:00"
        try:
            when = datetime.fromisoformat(text)
        except ValueError:
            raise ValueError(f"epoch must be ISO 8601 UTC (e.g. 2027-03-01T00:00:00Z), got {epoch!r}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return when.astimezone(timezone.utc)


def _de421_hook(which: str):
    def hook(tdb_jd1, tdb_jd2):
        r, v = getattr(de421(), which)(tdb_jd1, tdb_jd2)
        return np.concatenate([r, v], axis=-1)
    hook.__qualname__ = f"de421.{which}"
    return hook


@functools.lru_cache(maxsize=16)
def de421_frame_model(epoch_utc: datetime) -> IersFrameModel:
    """The ``iers`` frame model at ``epoch_utc`` with the DE421 Sun and Moon (cached per epoch)."""
    return IersFrameModel(epoch_utc=epoch_utc, sun_gcrs_km=_de421_hook("sun_gcrs"),
                          moon_gcrs_km=_de421_hook("moon_gcrs"))


def epoch_jd_tdb(epoch_utc: datetime) -> float:
    """JD (TDB) of a UTC instant, one float (resolution ~40 us, < 0.1 m along a lunar orbit)."""
    a, b = Epochs.from_utc_datetime(epoch_utc).tdb_jd()
    return float(np.asarray(a) + np.asarray(b))


#: The named force models of the ``ephemeris`` dynamics (:func:`force_model_options`).
FORCE_MODEL_NAMES = ("point-mass", "j2", "j2-srp", "j2-j3-j4-srp")


def force_model_options(force_model: str, *, amr_m2_per_kg: float | None = None,
                        reflectivity_cr: float = 1.0) -> dict:
    """The :class:`~hpgm_ros.astro.propagation.EphemerisModel` keywords of a named force model.

    ``point-mass``: none (Earth, Moon, Sun on DE421); ``j2``: Earth's J2 about the CIP;
    ``j2-srp``: J2 and cannonball SRP (Earth and Moon conical shadows) of area-to-mass ratio
    ``amr_m2_per_kg`` (m^2/kg, required; a float or one per particle) and coefficient
    ``reflectivity_cr``; ``j2-j3-j4-srp``: also J3 and J4.  docs/REALSKY.md "Force models".
    """
    if force_model not in FORCE_MODEL_NAMES:
        raise ValueError(f"unknown force model {force_model!r}; choose from {', '.join(FORCE_MODEL_NAMES)}")
    if force_model == "point-mass":
        return {}
    kw: dict = {"j2": True}
    if force_model.startswith("j2-j3-j4"):
        kw.update(j3=True, j4=True)
    if force_model.endswith("-srp"):
        if amr_m2_per_kg is None:
            raise ValueError(f"force model {force_model!r} needs an area-to-mass ratio (amr_m2_per_kg)")
        kw.update(area_to_mass_m2_kg=amr_m2_per_kg, reflectivity_cr=float(reflectivity_cr))
    return kw


def realsky_dynamics_model(name: str, frame_model: IersFrameModel, *, force_model: str = "point-mass",
                           amr_m2_per_kg: float | None = None, reflectivity_cr: float = 1.0):
    """``ephemeris`` (DE421 point masses, epoch = TDB of the frame model's epoch; other forces by
    ``force_model``, :func:`force_model_options`) or ``cr3bp`` (the CR3BP in the Moon's frame at
    each propagation start; point masses only), for ``frames: iers``."""
    if name == "ephemeris":
        kw = force_model_options(force_model, amr_m2_per_kg=amr_m2_per_kg, reflectivity_cr=reflectivity_cr)
        return EphemerisModel(epoch_jd_tdb(frame_model.epoch_utc), **kw)
    if name == "cr3bp":
        if force_model != "point-mass":
            raise ValueError(f"force model {force_model!r} needs dynamics 'ephemeris'; the CR3BP has point masses only")
        return MoonFrameCR3BPModel(frame_model)
    raise ValueError(f"unknown dynamics {name!r}; choose from {', '.join(DYNAMICS)}")


#: The former name of a real-sky scenario: the one :class:`~hpgm_ros.scenarios.scenario.Scenario`
#: type, whose ``realsky`` part (:class:`~hpgm_ros.scenarios.scenario.RealSkyPart`) is set.
RealSkyScenario = Scenario


class _TruthSolution:
    """Dense truth from t = 0: ``sol(t_s (M,)) -> (M, 6)`` GCRS km, km/s.

    ``ephemeris``: scipy ``solve_ivp`` DOP853 (rtol = atol = 1e-12, nondimensional states of the
    ephemeris model, the same right-hand side as the filter's batch propagator) with dense
    output; ``cr3bp``: the paper's dense CR3BP solution in the Moon's rigidly rotating frame at
    the epoch (:class:`~hpgm_ros.astro.propagation.MoonFrameCR3BPModel` at t = 0), mapped out.
    """

    def __init__(self, model, x0: np.ndarray, span_s: float, moon0: np.ndarray, t0_s: float = 0.0):
        self.model = model
        self.span_s = float(span_s)
        self.t0_s = float(t0_s)  # the solution starts from x0 at t0_s (> 0: after a manoeuvre)
        if isinstance(model, EphemerisModel):
            L, T, V = _eph.LENGTH_UNIT_KM, _eph.TIME_UNIT_S, _eph.VELOCITY_UNIT_KM_S
            self._unit = np.array([L, L, L, V, V, V])
            rhs = model.rhs
            rhs.prepare(self.t0_s / T, self.span_s / T)
            sol = solve_ivp(lambda t, y: _eph.ephemeris_rhs(y, t, rhs), (self.t0_s / T, self.span_s / T),
                            x0 / self._unit, method="DOP853", rtol=_TRUTH_RTOL, atol=_TRUTH_ATOL, dense_output=True)
            if sol.status != 0:
                raise RuntimeError(f"real-sky truth propagation failed: {sol.message}")
            self._sol, self._T, self._moon = sol.sol, T, None
        else:
            J0 = moon_frame_matrices(moon0, np.array([self.t0_s]))[0][0]
            _, _, w = moon_frame_matrices(moon0, np.zeros(1))
            self._syn0 = np.linalg.solve(J0, x0) - np.array([model.mu, 0, 0, 0, 0, 0])
            self._w, self._moon = w, moon0
            self._sol = _traj.propagate_truth(self._syn0, (self.span_s - self.t0_s) * w, mu=model.mu)

    def __call__(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self._moon is None:
            return np.asarray(self._sol(t / self._T), dtype=float).reshape(6, -1).T * self._unit
        syn = np.asarray(self._sol((t - self.t0_s) * self._w), dtype=float).reshape(6, -1).T
        J = moon_frame_matrices(self._moon, t)[0]
        rho = syn + np.array([self.model.mu, 0, 0, 0, 0, 0])
        return np.einsum("mij,mj->mi", J, rho)


def build_realsky_scenario(name: str, *, epoch_utc, seed: int = 0, noise_arcsec: float = 1.5,
                           site: Site = COLLEGE_STATION, dynamics: str = "ephemeris", angles: str = "azel",
                           visibility: VisibilityConfig | None = None,
                           schedule: Schedule | None = None, force_model: str = "point-mass",
                           amr_m2_per_kg: float | None = None, maneuver=None) -> Scenario:
    """Carry the paper trajectory ``name`` into the real sky at ``epoch_utc`` (module docstring).

    Parameters
    ----------
    name : 'nrho', 'l2' or 'butterfly'
    epoch_utc : datetime or ISO 8601 string (UTC) of t = 0.
    seed, noise_arcsec, site, schedule : as :func:`hpgm_ros.scenarios.paper.build_scenario`.
    dynamics : 'ephemeris' (default) or 'cr3bp': the truth's dynamics.
    angles : 'azel' or 'radec': the pair held in ``observations``.
    visibility : default :data:`REALSKY_VISIBILITY` (night only).
    force_model, amr_m2_per_kg : the truth's forces (``ephemeris`` only; :func:`force_model_options`,
        default ``point-mass``).
    maneuver : an :class:`~hpgm_ros.scenarios.maneuver.ImpulsiveManeuver` (delta-v in GCRS), or None.
    """
    if name not in _traj.SCENARIO_NAMES:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(_traj.SCENARIO_NAMES)}")
    if angles not in ANGLE_MODEL_NAMES:
        raise ValueError(f"angles must be one of {ANGLE_MODEL_NAMES}, got {angles!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if not (isinstance(noise_arcsec, (int, float)) and math.isfinite(noise_arcsec) and noise_arcsec >= 0.0):
        raise ValueError(f"noise_arcsec must be finite and >= 0, got {noise_arcsec!r}")
    epoch = parse_epoch_utc(epoch_utc)
    model = de421_frame_model(epoch)
    truth_model = realsky_dynamics_model(dynamics, model, force_model=force_model, amr_m2_per_kg=amr_m2_per_kg)
    cfg = REALSKY_VISIBILITY if visibility is None else visibility
    mu, tu = EARTH_MOON.mu, EARTH_MOON.time_s

    state0, period_nd = _traj.orbit_for(name)
    moon0 = np.asarray(model.moon_state_gcrs(0.0), dtype=float)
    x0 = pulsating_to_gcrs(state0, moon0, mu)
    span_s, search_end_s, events = _traj.spans(name, state0, period_nd, mu, tu)  # t_l2_s: the CR3BP's
    truth_interp: Callable[[Any], np.ndarray] = _TruthSolution(truth_model, x0, span_s, moon0)
    if maneuver is not None:
        from hpgm_ros.scenarios.maneuver import PiecewiseTruth
        t_b = float(maneuver.t_s)
        if not 0.0 <= t_b < span_s:
            raise ValueError(f"the manoeuvre epoch {t_b} s lies outside the truth span [0, {span_s:.1f}) s")
        after = _TruthSolution(truth_model, maneuver.applied_to(truth_interp(t_b)[0]), span_s, moon0, t0_s=t_b)
        truth_interp = PiecewiseTruth(truth_interp, after, t_b)
        events.update(_traj.maneuver_events(maneuver))
    try:
        times, first_pass, horizon_s, blackouts, noise_rng = _traj.schedule_times(
            name, truth_interp, site, model, cfg, search_end_s, events, schedule, seed)
    except RuntimeError as exc:
        raise RuntimeError(f"{exc} (real sky at {epoch.isoformat()})") from None
    sigma = noise_arcsec * ARCSEC_RAD
    truth_obs = truth_interp(times) if times.size else np.empty((0, 6))
    azel_model = TopocentricAzElModel(site, model, sigma_rad=max(sigma, 1e-12))
    radec_model = AstrometricRaDecModel(site, model, sigma_rad=max(sigma, 1e-12))
    true_azel = azel_model.predict(truth_obs, times).reshape(-1, 2)
    true_radec = radec_model.predict(truth_obs, times).reshape(-1, 2)
    obs_azel = true_azel + sigma * noise_rng.standard_normal(true_azel.shape)
    obs_radec = true_radec + sigma * noise_rng.standard_normal(true_radec.shape)
    for z in (obs_azel, obs_radec):
        z[:, 0] = np.mod(z[:, 0], TWO_PI)
        z[:, 0] = np.where(z[:, 0] >= TWO_PI, 0.0, z[:, 0])
    chosen = obs_azel if angles == "azel" else obs_radec
    obs = tuple(AnglesMeasurement(float(t), np.array([a, b], dtype=float), np.array(float(sigma)), angles, site)
                for t, (a, b) in zip(times, chosen, strict=True))

    s0 = np.array(state0, dtype=float)
    s0.setflags(write=False)
    part = RealSkyPart(frames="iers", dynamics=dynamics, angles=angles, truth_model=truth_model,
                       truth_initial_gcrs=x0, truth_obs_gcrs=truth_obs, obs_azel=obs_azel, obs_radec=obs_radec,
                       true_azel=true_azel, true_radec=true_radec, truth=truth_interp)
    return Scenario(name=name, model=model, site=site, truth_initial_nd=s0, period_nd=period_nd,
                    horizon_s=float(horizon_s), observations=obs, first_pass=first_pass, visibility=cfg,
                    seed=int(seed), noise_arcsec=float(noise_arcsec), truth_span_s=float(span_s), events=events,
                    blackouts_s=blackouts, realsky=part)
