"""The one scenario type: a truth trajectory, a site, a frame model and the observations of it.

:class:`Scenario` holds what every scenario has (built by
:func:`hpgm_ros.scenarios.paper.build_scenario`); a scenario in the real sky
(:func:`hpgm_ros.scenarios.realsky.build_realsky_scenario`, ``frames: iers``) also carries a
:class:`RealSkyPart`: the choices (frames, dynamics, angles), the truth's dynamics model, the
dense GCRS truth and both angle pairs, noisy and noiseless.  A paper-frames scenario has
``realsky = None``, and the real-sky attributes (``obs_radec``, ``truth_obs_gcrs``, ...) raise
``AttributeError`` on it, as they did when the two were separate types.

Paper frames: the truth is the dense synodic nondimensional CR3BP solution (``_solution``,
nondimensional time), mapped to the paper's ECI.  Real sky: the truth is the dense GCRS
solution of :class:`RealSkyPart` (``t_s`` = TAI seconds from the epoch); Jacobi constant and
closure are evaluated in the instantaneous pulsating frame of the DE421 Moon.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any, Callable

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.dynamics import jacobi_constant
from hpgm_ros.astro.ephemeris import de421
from hpgm_ros.astro.frames import FrameModel, Site, synodic_to_eci
from hpgm_ros.astro.iers_frames import IersFrameModel
from hpgm_ros.astro.rotating_frame import gcrs_to_pulsating
from hpgm_ros.scenarios.trajectories import GRID_STEP_S, frame_model_dict
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.telescope import VisibilityConfig, find_passes, visibility_masks

__all__ = ["Scenario", "RealSkyPart"]

_DAY_S = 86400.0
_HOUR_S = 3600.0


@dataclass(frozen=True, eq=False)
class RealSkyPart:
    """What a real-sky scenario holds beyond the common fields (module docstring).

    ``obs_azel`` / ``obs_radec`` (M, 2) rad: the noisy pairs at the observation times;
    ``true_azel`` / ``true_radec`` (M, 2) rad: the noiseless ones; ``truth_obs_gcrs`` (M, 6) the
    truth there (GCRS km, km/s); ``truth_initial_gcrs`` (6,) at t = 0; ``truth`` the dense truth
    ``t_s (M,) -> (M, 6)`` GCRS km, km/s.
    """

    frames: str
    dynamics: str
    angles: str
    truth_model: object
    truth_initial_gcrs: np.ndarray
    truth_obs_gcrs: np.ndarray
    obs_azel: np.ndarray
    obs_radec: np.ndarray
    true_azel: np.ndarray
    true_radec: np.ndarray
    truth: Callable[[Any], np.ndarray] = field(repr=False)


@dataclass(frozen=True, eq=False)
class Scenario:
    """A scenario: truth trajectory, site, frame model and observations.

    Attributes
    ----------
    name : str
        ``'nrho'``, ``'l2'`` or ``'butterfly'``.
    model : FrameModel or IersFrameModel
        Synodic <-> ECI model (epoch = t 0); the ``iers`` model in the real sky.
    site : Site
        Observer.
    truth_initial_nd : numpy.ndarray, shape (6,)
        Synodic nondimensional truth at t = 0 (read-only).
    period_nd : float or None
        Orbit period, nondimensional (None for the non-periodic L2 trajectory).
    horizon_s : float
        End of the scenario, s from the epoch.
    observations : tuple of AnglesMeasurement
        Noisy measurements (az/el; the pair named by ``angles`` in the real sky), in time order,
        all within [0, horizon_s].
    first_pass : tuple of float
        (start, end) of the first visible pass, s.
    visibility : VisibilityConfig
        Conditions used for the schedule.
    seed : int
        Seed of the schedule and noise streams.
    noise_arcsec : float
        One-sigma measurement noise per angle, arcsec.
    truth_span_s : float
        The truth is defined on [0, truth_span_s] (>= horizon_s).
    events : dict
        Extra named times, s (``'t_l2_s'`` for the L2 trajectory).
    blackouts_s : tuple of (float, float)
        Tasking blackouts [start, end) s of the schedule (Example 2's gap), else empty.
    realsky : RealSkyPart or None
        The real-sky part (``frames: iers``); its fields are also attributes of the scenario.
    """

    name: str
    model: FrameModel | IersFrameModel
    site: Site
    truth_initial_nd: np.ndarray
    period_nd: float | None
    horizon_s: float
    observations: tuple[AnglesMeasurement, ...]
    first_pass: tuple[float, float]
    visibility: VisibilityConfig
    seed: int
    noise_arcsec: float
    truth_span_s: float
    events: dict = field(default_factory=dict)
    blackouts_s: tuple[tuple[float, float], ...] = ()
    _solution: Any = field(default=None, repr=False)  # paper frames: t (M,) nondimensional -> (6, M)
    realsky: RealSkyPart | None = None

    # ---- the real-sky part ----------------------------------------------------------------
    def _part(self, attribute: str) -> RealSkyPart:
        if self.realsky is None:
            raise AttributeError(f"{attribute!r}: a paper-frames scenario has no real-sky part")
        return self.realsky

    @property
    def frames(self) -> str:
        return self._part("frames").frames

    @property
    def dynamics(self) -> str:
        return self._part("dynamics").dynamics

    @property
    def angles(self) -> str:
        return self._part("angles").angles

    @property
    def truth_model(self) -> object:
        return self._part("truth_model").truth_model

    @property
    def truth_initial_gcrs(self) -> np.ndarray:
        return self._part("truth_initial_gcrs").truth_initial_gcrs

    @property
    def truth_obs_gcrs(self) -> np.ndarray:
        return self._part("truth_obs_gcrs").truth_obs_gcrs

    @property
    def obs_azel(self) -> np.ndarray:
        return self._part("obs_azel").obs_azel

    @property
    def obs_radec(self) -> np.ndarray:
        return self._part("obs_radec").obs_radec

    @property
    def true_azel(self) -> np.ndarray:
        return self._part("true_azel").true_azel

    @property
    def true_radec(self) -> np.ndarray:
        return self._part("true_radec").true_radec

    # ---- truth --------------------------------------------------------------------------
    def _times(self, t_s) -> tuple[np.ndarray, bool]:
        t = np.asarray(t_s, dtype=float)
        scalar = t.ndim == 0
        t = np.atleast_1d(t)
        if t.ndim != 1:
            raise ValueError(f"t_s must be a scalar or 1-D, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError("t_s must be finite")
        if t.size and (t.min() < -1e-6 or t.max() > self.truth_span_s + 1e-6):
            raise ValueError(f"t_s outside the truth span [0, {self.truth_span_s:.1f}] s: "
                             f"[{t.min():.1f}, {t.max():.1f}]")
        return t, scalar

    def truth_nd(self, t_s) -> np.ndarray:
        """Synodic nondimensional truth at ``t_s`` (scalar -> (6,), (M,) -> (M, 6)); paper frames."""
        t, scalar = self._times(t_s)
        if t.size == 0:
            return np.empty((0, 6))
        x = np.asarray(self._solution(t / self.model.constants.time_s), dtype=float).reshape(6, -1).T
        return x[0] if scalar else x

    def truth_eci(self, t_s) -> np.ndarray:
        """ECI truth (km, km/s) at ``t_s`` (scalar -> (6,), (M,) -> (M, 6)); GCRS in the real sky
        (the dense solution from t = 0)."""
        if self.realsky is not None:
            t = np.asarray(t_s, dtype=float)
            scalar = t.ndim == 0
            t = np.atleast_1d(t)
            if t.size == 0:
                return np.empty((0, 6))
            if t.min() < -1e-6 or t.max() > self.truth_span_s + 1e-6:
                raise ValueError(f"t_s outside the truth span [0, {self.truth_span_s:.1f}] s")
            x = self.realsky.truth(t)
            return x[0] if scalar else x
        t, scalar = self._times(t_s)
        x = np.asarray(synodic_to_eci(self.truth_nd(t), t, self.model), dtype=float).reshape(-1, 6)
        return x[0] if scalar else x

    def truth_gcrs(self, t_s) -> np.ndarray:
        """The real sky's :meth:`truth_eci` (GCRS km, km/s)."""
        self._part("truth_gcrs")
        return self.truth_eci(t_s)

    def truth_interpolated(self, t_s) -> np.ndarray:
        """The real sky's dense truth (M, 6) (the same as :meth:`truth_eci`, always 2-D)."""
        return self._part("truth_interpolated").truth(np.atleast_1d(np.asarray(t_s, dtype=float)))

    # ---- observations -------------------------------------------------------------------
    @property
    def observation_times_s(self) -> np.ndarray:
        """Observation times, s (M,)."""
        return np.array([o.t_s for o in self.observations], dtype=float)

    @property
    def z(self) -> np.ndarray:
        """Observations (M, 2) rad: [az, el], or the pair named by ``angles`` in the real sky."""
        if self.realsky is not None:
            return np.array([o.z for o in self.observations], dtype=float).reshape(-1, 2)
        return np.array([[o.az_rad, o.el_rad] for o in self.observations], dtype=float).reshape(-1, 2)

    def visibility_masks(self, t_s):
        """Per-reason visibility (:class:`~hpgm_ros.sensors.telescope.VisibilityMasks`) of the truth."""
        if self.realsky is not None:
            t = np.atleast_1d(np.asarray(t_s, dtype=float))
            return visibility_masks(t, self.truth_interpolated(t), self.site, self.model, self.visibility)
        t, _ = self._times(t_s)
        return visibility_masks(t, self.truth_eci(t), self.site, self.model, self.visibility)

    def visible(self, t_s) -> np.ndarray:
        """bool (M,): is the truth visible at ``t_s`` under this scenario's visibility?"""
        return self.visibility_masks(t_s).visible

    def utc(self, t_s: float) -> datetime:
        """UTC datetime of ``t_s`` (SI) seconds after the epoch."""
        if isinstance(self.model, IersFrameModel):
            return self.model.utc_datetime(t_s)
        return self.model.epoch_utc + timedelta(seconds=float(t_s))

    def utc_iso(self, t_s: float) -> str:
        """ISO 8601 UTC of ``t_s`` (the real sky's frame model)."""
        self._part("utc_iso")
        if not isinstance(self.model, IersFrameModel):
            raise AttributeError("'utc_iso' needs the iers frame model")
        return self.model.utc_iso(t_s)

    # ---- summary ------------------------------------------------------------------------
    def _jacobi_and_closure(self, grid: np.ndarray) -> tuple[float, float, np.ndarray, float | None]:
        """(mu, time unit s, C(grid), closure or None): synodic (paper) or instantaneous pulsating
        frame of the DE421 Moon (real sky)."""
        if self.realsky is None or not isinstance(self.model, IersFrameModel):
            mu, tu = self.model.constants.mu, self.model.constants.time_s
            c = np.asarray(jacobi_constant(self.truth_nd(grid), mu), dtype=float)
            closure = None
            if self.period_nd is not None:
                x_t = self.truth_nd(self.period_nd * tu)
                closure = float(np.max(np.abs(x_t - self.truth_initial_nd)))
            return mu, tu, c, closure
        mu, tu = EARTH_MOON.mu, EARTH_MOON.time_s
        moon = self.model.moon_state_gcrs(grid)
        syn = gcrs_to_pulsating(self.truth_interpolated(grid), moon, mu)
        c = np.asarray(jacobi_constant(syn, mu), dtype=float)
        closure = None
        if self.period_nd is not None:
            t_p = self.period_nd * tu
            if t_p <= self.truth_span_s:
                x_p = gcrs_to_pulsating(self.truth_interpolated([t_p])[0], self.model.moon_state_gcrs(t_p), mu)
                closure = float(np.max(np.abs(x_p - self.truth_initial_nd)))
        return mu, tu, c, closure

    def _observation_records(self) -> list[dict]:
        sky = self.realsky
        if sky is None:
            return [{"t_s": o.t_s, "az_rad": o.az_rad, "el_rad": o.el_rad} for o in self.observations]
        return [{
            "t_s": o.t_s, "utc": self.utc_iso(o.t_s),
            "az_rad": float(sky.obs_azel[k, 0]), "el_rad": float(sky.obs_azel[k, 1]),
            "ra_rad": float(sky.obs_radec[k, 0]), "dec_rad": float(sky.obs_radec[k, 1]),
            "az_true_rad": float(sky.true_azel[k, 0]), "el_true_rad": float(sky.true_azel[k, 1]),
            "ra_true_rad": float(sky.true_radec[k, 0]), "dec_true_rad": float(sky.true_radec[k, 1]),
            "truth_gcrs_km": [float(v) for v in sky.truth_obs_gcrs[k]],
        } for k, o in enumerate(self.observations)]

    def summary(self) -> dict:
        """JSON-ready description (the ``python -m hpgm_ros scenario NAME --json`` contract).

        Keys: ``name, mu, period_days, jacobi_initial, jacobi_max_drift, closure_error,
        n_observations, first_pass_hours, max_gap_hours, epoch_utc, site, frame_model,
        truth_initial_synodic, observations`` plus ``horizon_s, horizon_days, first_pass_s,
        period_nd, noise_arcsec, sigma_rad, seed, visibility, events, blackouts_s, n_passes``.
        ``jacobi_max_drift`` is max |C(t) - C(0)| of the truth over [0, horizon] (1-min grid);
        ``closure_error`` is max |x(T) - x(0)| (nondimensional) of the truth for periodic
        orbits, else None; ``max_gap_hours`` is the largest spacing of consecutive
        observations.  In the real sky also ``frames, dynamics, angles, ephemeris,
        moon_gcrs_km, truth_initial_gcrs_km, time_scale_of_t_s`` and both angle pairs, noisy
        and noiseless, per observation (docs/REALSKY.md, "Scenarios"); Jacobi constant and
        closure there are evaluated in the instantaneous pulsating frame of the DE421 Moon at
        each time (not conserved in the real sky: their drift says how far the truth is from
        the CR3BP orbit).
        """
        grid = np.unique(np.concatenate([np.arange(0.0, self.horizon_s, GRID_STEP_S),
                                         [self.horizon_s], self.observation_times_s]))
        mu, tu, c, closure = self._jacobi_and_closure(grid)
        c0 = float(np.asarray(jacobi_constant(self.truth_initial_nd[None, :], mu)).reshape(-1)[0])
        t_obs = self.observation_times_s
        gaps = np.diff(t_obs)
        passes = find_passes(self.visible, 0.0, self.horizon_s, step_s=GRID_STEP_S)
        site = {"lat_deg": float(self.site.lat_deg), "lon_deg": float(self.site.lon_deg),
                "h_m": float(self.site.h_m)}
        sigma = self.noise_arcsec * ARCSEC_RAD
        out = {
            "name": self.name,
            "mu": float(mu),
            "period_days": None if self.period_nd is None else float(self.period_nd * tu / _DAY_S),
            "period_nd": None if self.period_nd is None else float(self.period_nd),
            "jacobi_initial": c0,
            "jacobi_max_drift": float(np.max(np.abs(c - c0))),
            "closure_error": closure,
            "n_observations": len(self.observations),
            "first_pass_hours": float((self.first_pass[1] - self.first_pass[0]) / _HOUR_S),
            "first_pass_s": [float(self.first_pass[0]), float(self.first_pass[1])],
            "n_passes": int(passes.shape[0]),
            "max_gap_hours": float(gaps.max() / _HOUR_S) if gaps.size else 0.0,
            "horizon_s": float(self.horizon_s),
            "horizon_days": float(self.horizon_s / _DAY_S),
            "epoch_utc": self.model.epoch_utc.isoformat(),
            "site": site,
            "frame_model": frame_model_dict(self.model),
            "visibility": self.visibility.as_dict(),
            "seed": int(self.seed),
            "noise_arcsec": float(self.noise_arcsec),
            "sigma_rad": float(sigma),
            "events": {k: float(v) for k, v in self.events.items()},
            "blackouts_s": [[float(a), float(b)] for a, b in self.blackouts_s],
            "truth_initial_synodic": [float(v) for v in self.truth_initial_nd],
            "observations": self._observation_records(),
        }
        sky = self.realsky
        if sky is not None and isinstance(self.model, IersFrameModel):
            first = float(t_obs[0]) if t_obs.size else 0.0
            out.update({
                "frames": sky.frames,
                "dynamics": sky.dynamics,
                "angles": sky.angles,
                "ephemeris": de421().name,
                "moon_gcrs_km": [float(v) for v in self.model.moon_state_gcrs(first)],
                "truth_initial_gcrs_km": [float(v) for v in sky.truth_initial_gcrs],
                "time_scale_of_t_s": "TAI (SI seconds from epoch_utc)",
            })
        return out
