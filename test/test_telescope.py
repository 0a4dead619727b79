"""Telescope simulation: visibility geometry, pass finding, schedules, observation noise.

Geometry is checked against closed forms built directly from the frame functions (targets placed
on known lines of sight); schedules against synthetic visibility functions whose passes are known
analytically; the noise against chi-square bounds on many seeded draws.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, moon_position_eci, site_state_eci, sun_direction_eci
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.telescope import (
    DEFAULT_SIGMA_RAD,
    Daily,
    VisibilityConfig,
    every_during_first_pass,
    find_passes,
    first_pass_then_random,
    simulate_observations,
    visibility_masks,
    visible,
)

SITE = COLLEGE_STATION
MODEL = FrameModel()
AZEL = AzElModel(SITE, MODEL)
T = np.linspace(0.0, 2.0 * 86400.0, 7)


def _states(pos_km: np.ndarray) -> np.ndarray:
    return np.concatenate([pos_km, np.zeros_like(pos_km)], axis=-1)


def _site_km(t):
    return site_state_eci(SITE, t, MODEL)[..., :3]


def _perp_unit(u: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each row of u (M, 3)."""
    a = np.cross(u, np.array([0.0, 0.0, 1.0]))
    return a / np.linalg.norm(a, axis=1)[:, None]


# ---------------------------------------------------------------------------------------------
def test_measurement_validation_and_views():
    o = AnglesMeasurement(10.0, (1.0, 0.5), DEFAULT_SIGMA_RAD)
    assert o.sigma_az_rad == o.sigma_el_rad == pytest.approx(1.5 * ARCSEC_RAD)
    assert (o.az_rad, o.el_rad, o.kind, o.site) == (1.0, 0.5, "azel", None)
    np.testing.assert_array_equal(o.z, [1.0, 0.5])
    np.testing.assert_allclose(o.R, np.eye(2) * DEFAULT_SIGMA_RAD**2)
    with pytest.raises(ValueError):
        AnglesMeasurement(float("nan"), (0.0, 0.0), 1e-5)
    with pytest.raises(ValueError):
        AnglesMeasurement(0.0, (0.0, 0.0), -1.0)
    with pytest.raises(ValueError):
        AnglesMeasurement(0.0, (0.0, 2.0), 1e-5)  # second angle outside [-pi/2, pi/2]
    with pytest.raises(ValueError):
        AnglesMeasurement(0.0, (0.0, 0.0), 1e-5, kind="xyz")
    with pytest.raises(dataclass_error()):
        o.t_s = 3.0  # frozen
    with pytest.raises(ValueError):
        o.z[0] = 2.0  # read-only arrays: a measurement cannot change after it was journaled
    assert o == AnglesMeasurement(10.0, np.array([1.0, 0.5]), [DEFAULT_SIGMA_RAD] * 2)
    assert o.at(11.0).t_s == 11.0 and o.t_s == 10.0


def dataclass_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


def test_visibility_config_validation():
    with pytest.raises(ValueError):
        VisibilityConfig(elevation_mask_deg=95.0)
    with pytest.raises(ValueError):
        VisibilityConfig(min_moon_angle_deg=-1.0)
    with pytest.raises(ValueError):
        VisibilityConfig(min_sun_angle_deg=200.0)


def test_elevation_mask_closed_form():
    # targets at known elevations 400,000 km away along the site's lines of sight
    el = np.radians(np.array([-30.0, 4.0, 6.0, 60.0, 89.0, -5.0, 12.0]))
    z = np.stack([np.full(7, 1.0), el], axis=1)
    pos = AZEL.eci_from_range_azel(4.0e5, z, T)
    cfg = VisibilityConfig(elevation_mask_deg=5.0, moon_occultation=False)
    m = visibility_masks(T, _states(pos), SITE, MODEL, cfg)
    np.testing.assert_allclose(m.el_rad, el, atol=1e-9)
    np.testing.assert_array_equal(m.elevation_ok, np.degrees(el) >= 5.0)
    np.testing.assert_array_equal(m.visible, m.elevation_ok)


def test_moon_occultation_and_moon_angle_closed_form():
    moon = moon_position_eci(T, MODEL)
    site = _site_km(T)
    d = moon - site
    dist = np.linalg.norm(d, axis=1)
    u = d / dist[:, None]
    perp = _perp_unit(u)
    r_m = EARTH_MOON.moon_radius_km
    cfg = VisibilityConfig(elevation_mask_deg=-90.0, moon_occultation=True, min_moon_angle_deg=0.0)

    # behind the Moon, lateral offset 0.5 R (occulted) and 1.5 R (not): 60,000 km beyond the Moon
    behind = site + (dist + 6.0e4)[:, None] * u
    for frac, occulted in ((0.0, True), (0.5, True), (0.98, True), (1.02, False), (1.5, False)):
        # offset measured at the Moon's distance: scale it to the target's distance
        pos = behind + (frac * r_m * (dist + 6.0e4) / dist)[:, None] * perp
        m = visibility_masks(T, _states(pos), SITE, MODEL, cfg)
        np.testing.assert_array_equal(m.not_occulted, np.full(T.size, not occulted), err_msg=f"frac={frac}")
        np.testing.assert_allclose(m.moon_angle_rad, np.arctan(frac * r_m / dist), rtol=1e-6, atol=1e-12)
    # in front of the Moon on the same line of sight: not occulted, but at zero Moon angle
    front = site + (0.5 * dist)[:, None] * u
    m = visibility_masks(T, _states(front), SITE, MODEL, cfg)
    assert m.not_occulted.all()
    np.testing.assert_allclose(m.moon_angle_rad, 0.0, atol=1e-7)
    m2 = visibility_masks(T, _states(front), SITE, MODEL, VisibilityConfig(-90.0, True, 0.5))
    assert not m2.moon_angle_ok.any() and not m2.visible.any()
    # the Moon's angular radius
    np.testing.assert_allclose(m.moon_radius_angle_rad, np.arcsin(r_m / dist), rtol=1e-12)
    # an angle just above / below a 2 deg limit
    for ang, ok in ((1.99, False), (2.01, True)):
        pos = site + (4.0e5 * (np.cos(np.radians(ang)) * u + np.sin(np.radians(ang)) * perp))
        mm = visibility_masks(T, _states(pos), SITE, MODEL, VisibilityConfig(-90.0, True, 2.0))
        np.testing.assert_array_equal(mm.moon_angle_ok, np.full(T.size, ok))


def test_sun_conditions():
    t = np.linspace(0.0, 86400.0, 97)
    sun = sun_direction_eci(t, MODEL)
    site = _site_km(t)
    # elevation of the Sun from an independent path: az/el of a point 1 au along the Sun direction
    far = _states(site + 1.495978707e8 * sun)
    sun_el_ref = AZEL.predict(far, t)[:, 1]
    target = _states(site + 4.0e5 * _perp_unit(sun))  # 90 deg from the Sun
    cfg = VisibilityConfig(elevation_mask_deg=-90.0, moon_occultation=False, night_only=True,
                           sun_max_elevation_deg=-12.0, min_sun_angle_deg=30.0)
    m = visibility_masks(t, target, SITE, MODEL, cfg)
    np.testing.assert_allclose(m.sun_el_rad, sun_el_ref, atol=1e-12)
    np.testing.assert_array_equal(m.night_ok, np.degrees(sun_el_ref) <= -12.0)
    assert m.night_ok.any() and not m.night_ok.all()  # a day has both
    np.testing.assert_allclose(m.sun_angle_rad, np.pi / 2, atol=1e-12)
    assert m.sun_angle_ok.all()
    near_sun = _states(site + 4.0e5 * sun)
    m2 = visibility_masks(t, near_sun, SITE, MODEL, cfg)
    assert not m2.sun_angle_ok.any()
    # disabled Sun conditions: no Sun arrays, masks all True
    m3 = visibility_masks(t, near_sun, SITE, MODEL, VisibilityConfig(-90.0, False))
    assert m3.sun_el_rad is None and m3.night_ok.all() and m3.sun_angle_ok.all()


def test_visible_is_vectorised_rowwise():
    rng = np.random.default_rng(3)
    t = rng.uniform(0.0, 5.0 * 86400.0, 40)
    moon = moon_position_eci(t, MODEL)
    pos = moon + rng.normal(0.0, 2.0e4, (40, 3))
    x = _states(pos)
    cfg = VisibilityConfig(5.0, True, 0.5)
    batch = visible(t, x, SITE, MODEL, cfg)
    rows = np.array([visible(t[i:i + 1], x[i:i + 1], SITE, MODEL, cfg)[0] for i in range(40)])
    np.testing.assert_array_equal(batch, rows)
    assert batch.any() and not batch.all()
    with pytest.raises(ValueError):
        visible(t, x[:5], SITE, MODEL, cfg)


# ---------------------------------------------------------------------------------------------
# passes and schedules on synthetic visibility with known edges
PERIOD = 86400.0


def _sinusoid_visible(t):
    """Visible while sin(2 pi t / day) > 0.3: passes [asin(.3), pi - asin(.3)] * day / (2 pi)."""
    return np.sin(2.0 * np.pi * np.asarray(t) / PERIOD) > 0.3


def _sinusoid_passes(n_days):
    a = math.asin(0.3) / (2 * math.pi) * PERIOD
    b = (math.pi - math.asin(0.3)) / (2 * math.pi) * PERIOD
    return np.array([[k * PERIOD + a, k * PERIOD + b] for k in range(n_days)])


def test_find_passes_edges_closed_form():
    p = find_passes(_sinusoid_visible, 0.0, 3 * PERIOD, step_s=300.0, tol_s=0.5)
    np.testing.assert_allclose(p, _sinusoid_passes(3), atol=0.6)
    assert _sinusoid_visible(p).all()  # edges on the visible side
    # a window starting inside a pass clips it
    p2 = find_passes(_sinusoid_visible, 0.25 * PERIOD, 1.3 * PERIOD, step_s=300.0)
    assert p2[0, 0] == 0.25 * PERIOD and p2.shape == (2, 2)
    assert find_passes(lambda t: np.zeros(np.shape(t), bool), 0.0, PERIOD).shape == (0, 2)
    with pytest.raises(ValueError):
        find_passes(_sinusoid_visible, 1.0, 0.0)


def test_every_during_first_pass():
    sched = every_during_first_pass(2400.0, step_s=120.0)
    times = sched.times(_sinusoid_visible, 0.0, 3 * PERIOD)
    a, b = _sinusoid_passes(1)[0]
    n_expected = int(math.floor((b - a) / 2400.0)) + 1
    assert times.size == n_expected
    np.testing.assert_allclose(np.diff(times), 2400.0, atol=1e-9)
    assert abs(times[0] - a) < 1.0 and times[-1] <= b + 1.0
    assert _sinusoid_visible(times).all()


def test_daily_schedule_slots_and_blackout():
    # visible 6 h a day, from 10:00 to 16:00 (mod 1 day)
    def vis(t):
        h = np.mod(np.asarray(t), PERIOD) / 3600.0
        return (h >= 10.0) & (h < 16.0)

    times = Daily(PERIOD, search_step_s=60.0).times(vis, 0.0, 5 * PERIOD)
    # first visible time from t = 0 is 10:00; every later nominal slot (10:00 + k days) is visible
    np.testing.assert_allclose(times, 10 * 3600.0 + PERIOD * np.arange(5), atol=1.0)
    # starting at 13:00: taken at once (the slot is visible), then every 24 h
    times = Daily(PERIOD).times(vis, 13 * 3600.0, 3 * PERIOD)
    np.testing.assert_allclose(times, 13 * 3600.0 + PERIOD * np.arange(3), atol=1e-9)
    # a blackout over days 1-2.5 (ends at 12:00, inside the window): the slot search resumes at
    # the first visible time after it, and the 24 h cadence restarts from there
    sched = Daily(PERIOD, blackouts_s=((PERIOD, 2.5 * PERIOD),))
    times = sched.times(vis, 0.0, 5 * PERIOD)
    np.testing.assert_allclose(times, [10 * 3600.0, 2.5 * PERIOD, 3.5 * PERIOD, 4.5 * PERIOD], atol=1.0)
    assert not sched.in_blackout(times).any() and vis(times).all()
    with pytest.raises(ValueError):
        Daily(PERIOD, blackouts_s=((2.0, 1.0),))


def test_first_pass_then_random_is_seeded_and_in_pass():
    sched = first_pass_then_random(3 * 3600.0, step_s=120.0)
    t1 = sched.times(_sinusoid_visible, 0.0, 6 * PERIOD, np.random.default_rng(5))
    t2 = sched.times(_sinusoid_visible, 0.0, 6 * PERIOD, np.random.default_rng(5))
    t3 = sched.times(_sinusoid_visible, 0.0, 6 * PERIOD, np.random.default_rng(6))
    np.testing.assert_array_equal(t1, t2)
    assert not np.array_equal(t1, t3)
    passes = _sinusoid_passes(6)
    a, b = passes[0]
    first = t1[t1 <= b + 1.0]
    assert first.size == int(math.floor((b - a) / (3 * 3600.0))) + 1
    later = t1[t1 > b + 1.0]
    assert later.size == 5  # exactly one per later pass
    for (pa, pb), tk in zip(passes[1:], later, strict=True):
        assert pa - 1.0 <= tk <= pb + 1.0
    assert _sinusoid_visible(t1).all()
    with pytest.raises(ValueError):
        sched.times(_sinusoid_visible, 0.0, PERIOD)  # no rng


# ---------------------------------------------------------------------------------------------
# noisy observations
def _targets(m, rng):
    t = np.sort(rng.uniform(0.0, 86400.0, m))
    z = np.stack([rng.uniform(0.0, 2 * np.pi, m), rng.uniform(0.2, 1.2, m)], axis=1)
    return t, _states(AZEL.eci_from_range_azel(rng.uniform(5e4, 4.5e5, m), z, t)), z


def test_noiseless_observations_equal_model_prediction():
    t, x, z = _targets(25, np.random.default_rng(0))
    obs = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(1), sigma_rad=0.0)
    got = np.array([[o.az_rad, o.el_rad] for o in obs])
    np.testing.assert_allclose(got, np.column_stack([np.mod(z[:, 0], 2 * np.pi), z[:, 1]]), atol=1e-9)
    np.testing.assert_allclose(got, np.mod(AZEL.predict(x, t), [2 * np.pi, 10.0]), atol=1e-12)
    assert [o.t_s for o in obs] == list(t)
    assert all(np.all(o.sigma_rad == 0.0) and o.site == SITE for o in obs)


def test_noise_standard_deviation_chi_square():
    rng = np.random.default_rng(11)
    m = 4000
    t, x, _ = _targets(m, rng)
    obs = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(12))
    z = np.array([[o.az_rad, o.el_rad] for o in obs])
    res = AZEL.residual(z, AZEL.predict(x, t)) / DEFAULT_SIGMA_RAD
    # sum of squares of 2m standard normals is chi2(2m): two-sided 99.9 % bound
    ss = float(np.sum(res**2))
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], 2 * m)
    assert lo < ss < hi, (ss, lo, hi)
    # each angle separately, and the mean is zero (|mean| < 4 sigma / sqrt(m))
    for k in range(2):
        ssk = float(np.sum(res[:, k] ** 2))
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], m)
        assert lo < ssk < hi
        assert abs(res[:, k].mean()) < 4.0 / math.sqrt(m)
    # az/el noise uncorrelated
    assert abs(np.corrcoef(res.T)[0, 1]) < 4.0 / math.sqrt(m)


def test_azimuth_wrapped_into_0_2pi():
    t = np.zeros(2000)
    z = np.column_stack([np.full(2000, 1e-7), np.full(2000, 0.7)])  # azimuth just east of North
    x = _states(AZEL.eci_from_range_azel(3.8e5, z, t))
    obs = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(2), sigma_rad=1e-6)
    az = np.array([o.az_rad for o in obs])
    assert np.all((az >= 0.0) & (az < 2 * np.pi))
    assert (az > np.pi).any() and (az < np.pi).any()  # noise crossed North both ways


def test_same_seed_same_noise():
    t, x, _ = _targets(10, np.random.default_rng(0))
    a = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(7))
    b = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(7))
    c = simulate_observations(t, x, SITE, MODEL, np.random.default_rng(8))
    assert a == b and a != c
    with pytest.raises(ValueError):
        simulate_observations(t, x, SITE, MODEL, 7)
    assert simulate_observations(np.empty(0), np.empty((0, 6)), SITE, MODEL, np.random.default_rng(0)) == ()
