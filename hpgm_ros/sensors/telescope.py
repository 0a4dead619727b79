"""Simulated ground telescope: visibility, observation schedules and noisy az/el observations.

The telescope is a single optical site (default College Station, TX; ``docs/REFERENCES.md``,
"Observer, epoch and frames") that measures azimuth/elevation of the target with additive
zero-mean Gaussian noise of 1.5 arcsec per angle (paper section "Measurement Model",
Eq. 2 and the text after it).

Visibility (``docs/REFERENCES.md``, "Observer, epoch and frames") is the conjunction of

* elevation above a mask (``elevation_mask_deg``),
* not occulted by the Moon: the site -> target segment does not pass within the Moon's radius
  (the target is behind the lunar disk),
* at least ``min_moon_angle_deg`` between the lines of sight to the target and to the Moon's
  centre (glare of the bright Moon),
* optionally night only (Sun elevation below ``sun_max_elevation_deg``) and a minimum Sun angle.

Schedules (paper section 5) are small frozen objects with a ``times(visible_fn, t_start_s,
t_end_s, rng)`` method, where ``visible_fn(t_s (M,)) -> bool (M,)`` is the visibility of the
truth at those times:

* :func:`every_during_first_pass` (Example 1: every 40 min during the first pass),
* :func:`daily` (Example 2: one observation per 24 h, at the first visible time from the nominal
  slot on),
* :func:`first_pass_then_random` (Example 3: every 3 h in the first pass, then one at a random
  visible time in each later pass).

Everything is vectorised over times; the only Python loops run over observations or passes.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable, Protocol

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.frames import eci_to_enu_matrix, moon_position_eci, site_state_eci, sun_direction_eci
from hpgm_ros.sensors.angles import make_angles_model
from hpgm_ros.sensors.measurement import AnglesMeasurement

__all__ = [
    "VisibilityConfig",
    "VisibilityMasks",
    "visibility_masks",
    "visible",
    "find_passes",
    "Schedule",
    "EveryDuringFirstPass",
    "Daily",
    "FirstPassThenRandom",
    "every_during_first_pass",
    "daily",
    "first_pass_then_random",
    "simulate_observations",
    "DEFAULT_SIGMA_RAD",
]

#: Default measurement noise, rad (1.5 arcsec per angle; paper, "Measurement Model").
DEFAULT_SIGMA_RAD: float = 1.5 * ARCSEC_RAD

TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------------
# Visibility
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class VisibilityConfig:
    """When the telescope can see the target.

    Attributes
    ----------
    elevation_mask_deg : float
        Minimum target elevation above the local horizon, deg.
    moon_occultation : bool
        If True, the target is invisible while the site -> target line of sight passes within
        the Moon's radius (``EARTH_MOON.moon_radius_km``) in front of the target.
    min_moon_angle_deg : float
        Minimum angle between the lines of sight to the target and to the Moon's centre, deg
        (0 disables it). The lunar disk itself has an angular radius of about 0.26 deg.
    night_only : bool
        If True, observe only while the Sun's elevation is below ``sun_max_elevation_deg``.
    sun_max_elevation_deg : float
        Sun elevation limit for ``night_only``, deg (-12 = nautical twilight).
    min_sun_angle_deg : float or None
        Minimum angle between target and Sun as seen from the site, deg (None disables it).
    """

    elevation_mask_deg: float = 0.0
    moon_occultation: bool = True
    min_moon_angle_deg: float = 0.0
    night_only: bool = False
    sun_max_elevation_deg: float = -12.0
    min_sun_angle_deg: float | None = None

    def __post_init__(self) -> None:
        if not -90.0 <= self.elevation_mask_deg < 90.0:
            raise ValueError(f"elevation_mask_deg must be in [-90, 90), got {self.elevation_mask_deg!r}")
        if not 0.0 <= self.min_moon_angle_deg < 180.0:
            raise ValueError(f"min_moon_angle_deg must be in [0, 180), got {self.min_moon_angle_deg!r}")
        if not -90.0 <= self.sun_max_elevation_deg <= 90.0:
            raise ValueError(f"sun_max_elevation_deg must be in [-90, 90], got {self.sun_max_elevation_deg!r}")
        if self.min_sun_angle_deg is not None and not 0.0 <= self.min_sun_angle_deg < 180.0:
            raise ValueError(f"min_sun_angle_deg must be None or in [0, 180), got {self.min_sun_angle_deg!r}")

    def as_dict(self) -> dict:
        """JSON-ready parameters."""
        return asdict(self)


@dataclass(frozen=True)
class VisibilityMasks:
    """Per-reason visibility of M (time, state) pairs, for diagnostics.

    Each ``*_ok`` array is bool (M,), True where that condition allows observing; a disabled
    condition is all True. ``visible`` is their conjunction.

    Attributes
    ----------
    elevation_ok, not_occulted, moon_angle_ok, night_ok, sun_angle_ok : numpy.ndarray
        bool (M,).
    el_rad : numpy.ndarray
        Target elevation, rad (M,).
    moon_angle_rad : numpy.ndarray
        Angle between the lines of sight to the target and to the Moon's centre, rad (M,).
    moon_radius_angle_rad : numpy.ndarray
        Angular radius of the lunar disk seen from the site, rad (M,).
    sun_el_rad, sun_angle_rad : numpy.ndarray or None
        Sun elevation and target-Sun angle, rad (M,), when a Sun condition is enabled.
    """

    elevation_ok: np.ndarray
    not_occulted: np.ndarray
    moon_angle_ok: np.ndarray
    night_ok: np.ndarray
    sun_angle_ok: np.ndarray
    el_rad: np.ndarray
    moon_angle_rad: np.ndarray
    moon_radius_angle_rad: np.ndarray
    sun_el_rad: np.ndarray | None = None
    sun_angle_rad: np.ndarray | None = None

    @property
    def visible(self) -> np.ndarray:
        """bool (M,): every condition holds."""
        return (self.elevation_ok & self.not_occulted & self.moon_angle_ok
                & self.night_ok & self.sun_angle_ok)


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(v, axis=-1)
    return v / n[..., None], n


def _angle_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Angle between unit vectors row by row, rad (M,); atan2(|u x v|, u . v) keeps small angles exact."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=1), np.einsum("ij,ij->i", u, v))


def _azel_pairs(site, model, states_eci: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """az/el (M, 2) of state i at time i, through the shared measurement model (``AzElModel`` with the
    paper frames, the geometric :class:`~hpgm_ros.sensors.angles.TopocentricAzElModel` with ``iers``)."""
    sensor = make_angles_model("azel", site, model)
    return np.asarray(sensor.predict(states_eci, t_s), dtype=float).reshape(-1, 2)


def _check_times_states(t_s, truth_eci) -> tuple[np.ndarray, np.ndarray]:
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    x = np.asarray(truth_eci, dtype=float)
    if x.ndim == 1:
        x = x[None, :]
    if t.ndim != 1 or x.ndim != 2 or x.shape[1] != 6 or x.shape[0] != t.shape[0]:
        raise ValueError(f"need t_s (M,) and truth_eci (M, 6); got {t.shape} and {x.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(x))):
        raise ValueError("t_s and truth_eci must be finite")
    return t, x


def visibility_masks(t_s, truth_eci, site, model, cfg: VisibilityConfig | None = None) -> VisibilityMasks:
    """Evaluate every visibility condition for M (time, state) pairs.

    Parameters
    ----------
    t_s : array_like, shape (M,)
        Times, s from the epoch.
    truth_eci : array_like, shape (M, 6)
        Target ECI states (km, km/s) at those times (row i at ``t_s[i]``).
    site : Site
        Observer.
    model : FrameModel
        Synodic/ECI/ECEF frame model (epoch, Moon plane).
    cfg : VisibilityConfig, optional
        Conditions; default ``VisibilityConfig()``.

    Returns
    -------
    VisibilityMasks
        Per-reason masks and the angles behind them.
    """
    cfg = VisibilityConfig() if cfg is None else cfg
    t, x = _check_times_states(t_s, truth_eci)
    m = t.shape[0]

    el = _azel_pairs(site, model, x, t)[:, 1]
    elevation_ok = el >= math.radians(cfg.elevation_mask_deg)

    site_km = np.asarray(site_state_eci(site, t, model), dtype=float).reshape(m, 6)[:, :3]
    moon_km = np.asarray(moon_position_eci(t, model), dtype=float).reshape(m, 3)
    d_target = x[:, :3] - site_km
    u_target, r_target = _unit(d_target)
    d_moon = moon_km - site_km
    u_moon, r_moon = _unit(d_moon)

    moon_angle = _angle_between(u_target, u_moon)
    moon_radius = EARTH_MOON.moon_radius_km
    moon_radius_angle = np.arcsin(np.clip(moon_radius / r_moon, 0.0, 1.0))

    if cfg.moon_occultation:
        # Closest point of the segment site -> target to the Moon's centre: the along-track
        # parameter p = (moon - site) . u_target clamped to [0, |target - site|].
        p = np.clip(np.einsum("ij,ij->i", d_moon, u_target), 0.0, r_target)
        closest = site_km + p[:, None] * u_target
        not_occulted = np.linalg.norm(moon_km - closest, axis=1) > moon_radius
    else:
        not_occulted = np.ones(m, dtype=bool)
    moon_angle_ok = moon_angle >= math.radians(cfg.min_moon_angle_deg)

    sun_el = sun_angle = None
    night_ok = np.ones(m, dtype=bool)
    sun_angle_ok = np.ones(m, dtype=bool)
    if cfg.night_only or cfg.min_sun_angle_deg is not None:
        u_sun, _ = _unit(np.asarray(sun_direction_eci(t, model), dtype=float).reshape(m, 3))
        if cfg.night_only:
            # Sun elevation = arcsin(Up component of the Sun direction); parallax (< 9 arcsec) ignored
            up_eci = np.asarray(eci_to_enu_matrix(site, t, model), dtype=float).reshape(m, 3, 3)[:, 2, :]
            sun_el = np.arcsin(np.clip(np.einsum("ij,ij->i", up_eci, u_sun), -1.0, 1.0))
            night_ok = sun_el <= math.radians(cfg.sun_max_elevation_deg)
        if cfg.min_sun_angle_deg is not None:
            sun_angle = _angle_between(u_target, u_sun)
            sun_angle_ok = sun_angle >= math.radians(cfg.min_sun_angle_deg)

    return VisibilityMasks(elevation_ok=elevation_ok, not_occulted=not_occulted,
                           moon_angle_ok=moon_angle_ok, night_ok=night_ok,
                           sun_angle_ok=sun_angle_ok, el_rad=el, moon_angle_rad=moon_angle,
                           moon_radius_angle_rad=moon_radius_angle, sun_el_rad=sun_el,
                           sun_angle_rad=sun_angle)


def visible(t_s, truth_eci, site, model, cfg: VisibilityConfig | None = None) -> np.ndarray:
    """bool (M,): can the site observe ``truth_eci[i]`` at ``t_s[i]``? See :func:`visibility_masks`."""
    return visibility_masks(t_s, truth_eci, site, model, cfg).visible


# --------------------------------------------------------------------------------------------
# Passes
# --------------------------------------------------------------------------------------------
VisibleFn = Callable[[np.ndarray], np.ndarray]


def _bisect_edges(visible_fn: VisibleFn, lo: np.ndarray, hi: np.ndarray, tol_s: float) -> np.ndarray:
    """Vectorised bisection of visibility edges; returns the first visible time of each bracket.

    ``visible_fn(lo) != visible_fn(hi)`` for every bracket; the result is the end of the
    bracket on the visible side, within ``tol_s`` of the edge.
    """
    lo = lo.astype(float).copy()
    hi = hi.astype(float).copy()
    if lo.size == 0:
        return lo
    vis_lo = np.asarray(visible_fn(lo), dtype=bool)
    while np.max(hi - lo) > tol_s:
        mid = 0.5 * (lo + hi)
        vm = np.asarray(visible_fn(mid), dtype=bool)
        same = vm == vis_lo
        lo = np.where(same, mid, lo)
        hi = np.where(same, hi, mid)
    return np.where(vis_lo, lo, hi)


def find_passes(visible_fn: VisibleFn, t_start_s: float, t_end_s: float, *, step_s: float = 60.0,
                tol_s: float = 0.5) -> np.ndarray:
    """Maximal visible intervals ("passes") in [t_start_s, t_end_s].

    Visibility is sampled on a ``step_s`` grid (gaps or passes shorter than a step can be
    missed); each edge is then refined by bisection to ``tol_s``. Pass ends are the last
    visible time, starts the first; a pass cut by the window is clipped to it.

    Returns
    -------
    numpy.ndarray, shape (P, 2)
        [start, end] s of each pass, in time order.
    """
    if not (math.isfinite(t_start_s) and math.isfinite(t_end_s)) or t_end_s <= t_start_s:
        raise ValueError(f"need t_start_s < t_end_s, got {t_start_s!r}, {t_end_s!r}")
    if not step_s > 0.0 or not tol_s > 0.0:
        raise ValueError(f"step_s and tol_s must be > 0, got {step_s!r}, {tol_s!r}")
    n = int(math.ceil((t_end_s - t_start_s) / step_s))
    grid = np.minimum(t_start_s + step_s * np.arange(n + 1), t_end_s)
    vis = np.asarray(visible_fn(grid), dtype=bool)
    if not vis.any():
        return np.empty((0, 2))
    change = np.flatnonzero(vis[1:] != vis[:-1])  # edge between grid[i] and grid[i + 1]
    rises = change[~vis[change]]
    sets = change[vis[change]]
    starts = _bisect_edges(visible_fn, grid[rises], grid[rises + 1], tol_s)
    ends = _bisect_edges(visible_fn, grid[sets], grid[sets + 1], tol_s)
    if vis[0]:
        starts = np.concatenate([[grid[0]], starts])
    if vis[-1]:
        ends = np.concatenate([ends, [grid[-1]]])
    return np.stack([starts, ends], axis=1)


# --------------------------------------------------------------------------------------------
# Schedules
# --------------------------------------------------------------------------------------------
class Schedule(Protocol):
    """Chooses observation times; ``times(...)`` returns sorted times, s, all visible."""

    def times(self, visible_fn: VisibleFn, t_start_s: float, t_end_s: float,
              rng: np.random.Generator | None = None) -> np.ndarray: ...


def _cadence_in(start: float, end: float, cadence_s: float) -> np.ndarray:
    k = np.arange(int(math.floor((end - start) / cadence_s + 1e-9)) + 1)
    return start + cadence_s * k


@dataclass(frozen=True)
class EveryDuringFirstPass:
    """Observe at ``start + k * cadence_s`` while the first pass lasts (paper Example 1).

    Attributes
    ----------
    cadence_s : float
        Spacing, s (Example 1: 40 min = 2400 s).
    step_s : float
        Grid step of the pass search, s.
    """

    cadence_s: float
    step_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.cadence_s > 0.0 or not self.step_s > 0.0:
            raise ValueError(f"cadence_s and step_s must be > 0, got {self.cadence_s!r}, {self.step_s!r}")

    def times(self, visible_fn, t_start_s, t_end_s, rng=None) -> np.ndarray:
        passes = find_passes(visible_fn, t_start_s, t_end_s, step_s=self.step_s)
        if passes.shape[0] == 0:
            return np.empty(0)
        slots = _cadence_in(passes[0, 0], passes[0, 1], self.cadence_s)
        return slots[np.asarray(visible_fn(slots), dtype=bool)]


@dataclass(frozen=True)
class Daily:
    """One observation per ``period_s`` (paper Example 2: every 24 h).

    From the nominal slot ``t`` (initially ``t_start_s``) the observation is taken at the first
    visible time >= t (passes searched on a ``search_step_s`` grid, rise times refined by
    bisection); the next nominal slot is that time + ``period_s``. While the target is not
    visible the search simply runs on, which makes the gap.

    Attributes
    ----------
    period_s : float
        Nominal spacing, s.
    search_step_s : float
        Grid step of the pass search, s.
    blackouts_s : tuple of (float, float)
        Tasking blackouts [start, end) s: no observation is requested inside them even if the
        target is visible (e.g. the paper's "no observations while near/behind the Moon"
        interval of Example 2; see :mod:`hpgm_ros.scenarios.paper`).
    """

    period_s: float = 86400.0
    search_step_s: float = 60.0
    blackouts_s: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not self.period_s > 0.0 or not self.search_step_s > 0.0:
            raise ValueError(f"period_s and search_step_s must be > 0, got {self.period_s!r}, {self.search_step_s!r}")
        for b in self.blackouts_s:
            if len(b) != 2 or not b[0] < b[1]:
                raise ValueError(f"each blackout must be (start, end) with start < end, got {b!r}")

    def in_blackout(self, t_s) -> np.ndarray:
        """bool, shape of ``t_s``: inside any blackout [start, end)."""
        t = np.asarray(t_s, dtype=float)
        out = np.zeros(t.shape, dtype=bool)
        for a, b in self.blackouts_s:
            out |= (t >= a) & (t < b)
        return out

    def times(self, visible_fn, t_start_s, t_end_s, rng=None) -> np.ndarray:
        def tasked(t):
            t = np.asarray(t, dtype=float)
            return np.asarray(visible_fn(t), dtype=bool) & ~self.in_blackout(t)

        passes = find_passes(tasked, t_start_s, t_end_s, step_s=self.search_step_s)
        out: list[float] = []
        t = float(t_start_s)
        while t <= t_end_s and passes.shape[0]:
            # first pass that ends at or after t: observe at max(t, its start)
            i = int(np.searchsorted(passes[:, 1], t, side="left"))
            if i >= passes.shape[0]:
                break
            t_obs = max(t, float(passes[i, 0]))
            if t_obs > t_end_s:
                break
            out.append(t_obs)
            t = t_obs + self.period_s
        times = np.asarray(out, dtype=float)
        return times[tasked(times)] if times.size else times


@dataclass(frozen=True)
class FirstPassThenRandom:
    """Every ``cadence_s`` in the first pass, then one at a random time in each later pass.

    Paper Example 3 (3 h cadence). The later times are uniform within each pass (clipped to
    the window), drawn from the ``rng`` given to :meth:`times`; passes shorter than
    ``min_pass_s`` are skipped.
    """

    cadence_s: float = 3.0 * 3600.0
    step_s: float = 60.0
    min_pass_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.cadence_s > 0.0 or not self.step_s > 0.0 or self.min_pass_s < 0.0:
            raise ValueError("cadence_s and step_s must be > 0 and min_pass_s >= 0")

    def times(self, visible_fn, t_start_s, t_end_s, rng=None) -> np.ndarray:
        if rng is None:
            raise ValueError("FirstPassThenRandom.times needs an explicit numpy.random.Generator rng")
        passes = find_passes(visible_fn, t_start_s, t_end_s, step_s=self.step_s)
        if passes.shape[0] == 0:
            return np.empty(0)
        first = _cadence_in(passes[0, 0], passes[0, 1], self.cadence_s)
        later = passes[1:]
        later = later[later[:, 1] - later[:, 0] >= self.min_pass_s]
        u = rng.uniform(size=later.shape[0])  # one draw per later pass
        rand = later[:, 0] + u * (later[:, 1] - later[:, 0])
        times = np.concatenate([first, rand])
        return times[np.asarray(visible_fn(times), dtype=bool)]


def every_during_first_pass(cadence_s: float, **kw) -> EveryDuringFirstPass:
    """Schedule: fixed cadence during the first pass (see :class:`EveryDuringFirstPass`)."""
    return EveryDuringFirstPass(cadence_s=cadence_s, **kw)


def daily(period_s: float = 86400.0, **kw) -> Daily:
    """Schedule: one per period at the next visible time (see :class:`Daily`)."""
    return Daily(period_s=period_s, **kw)


def first_pass_then_random(cadence_s: float = 3.0 * 3600.0, **kw) -> FirstPassThenRandom:
    """Schedule: cadence in the first pass, then one random time per pass (see :class:`FirstPassThenRandom`)."""
    return FirstPassThenRandom(cadence_s=cadence_s, **kw)


# --------------------------------------------------------------------------------------------
# Noisy observations
# --------------------------------------------------------------------------------------------
def simulate_observations(t_s, truth_eci, site, model, rng: np.random.Generator, *,
                          sigma_rad: float = DEFAULT_SIGMA_RAD) -> tuple[AnglesMeasurement, ...]:
    """Noisy az/el of the truth: z = h(x) + N(0, diag(sigma^2, sigma^2)).

    Parameters
    ----------
    t_s : array_like, shape (M,)
        Observation times, s from the epoch.
    truth_eci : array_like, shape (M, 6)
        True ECI states (km, km/s) at those times.
    site, model : Site, FrameModel
        Observer and frame model of the measurement function h (``AzElModel``).
    rng : numpy.random.Generator
        Source of the noise (2 M standard normals, drawn as one (M, 2) array).
    sigma_rad : float
        One-sigma noise per angle, rad (0 gives the exact model prediction).

    Returns
    -------
    tuple of AnglesMeasurement
        ``kind="azel"``, ``site`` = the observing site; azimuth wrapped into [0, 2 pi); elevation unwrapped.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    if not (math.isfinite(sigma_rad) and sigma_rad >= 0.0):
        raise ValueError(f"sigma_rad must be finite and >= 0, got {sigma_rad!r}")
    t, x = _check_times_states(t_s, truth_eci) if np.size(t_s) else (np.empty(0), np.empty((0, 6)))
    if t.size == 0:
        return ()
    z = _azel_pairs(site, model, x, t)
    z = z + sigma_rad * rng.standard_normal(z.shape)
    az = np.mod(z[:, 0], TWO_PI)
    az = np.where(az >= TWO_PI, 0.0, az)  # mod can round up to exactly 2 pi
    return tuple(AnglesMeasurement(float(ti), np.array([a, e], dtype=float), np.array(float(sigma_rad)), "azel", site)
                 for ti, a, e in zip(t, az, z[:, 1], strict=True))
