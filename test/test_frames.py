"""Frames: synodic <-> ECI <-> ECEF round trips, velocity transport, GMST, geodesy, Moon and Sun."""
from __future__ import annotations

import json
import math
from datetime import datetime, timedelta, timezone

import numpy as np
import pytest

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import (
    AUTHORS_EPOCH_UTC,
    COLLEGE_STATION,
    FrameModel,
    Site,
    ecef_to_eci,
    eci_to_ecef,
    eci_to_enu_matrix,
    eci_to_synodic,
    enu_matrix,
    geodetic_to_ecef_km,
    gmst_iau1982_rad,
    gmst_rad,
    julian_centuries_j2000,
    moon_position_eci,
    site_ecef_km,
    site_state_eci,
    sun_direction_eci,
    synodic_to_eci,
    synodic_to_eci_jacobian,
    synodic_to_eci_rotation,
)

TILTED = FrameModel(moon_plane_tilt_rad=math.radians(23.0), initial_phase_rad=1.1, moon_node_ra_rad=0.4)
MODELS = [FrameModel(), TILTED]


def _random_synodic(rng: np.random.Generator, n: int) -> np.ndarray:
    pos = rng.uniform(-1.5, 1.5, (n, 3))
    vel = rng.uniform(-1.0, 1.0, (n, 3))
    return np.hstack([pos, vel])


def _random_eci(rng: np.random.Generator, n: int) -> np.ndarray:
    return np.hstack([rng.uniform(-5.5e5, 5.5e5, (n, 3)), rng.uniform(-3.0, 3.0, (n, 3))])


# ------------------------------------------------------------------ synodic <-> ECI
@pytest.mark.parametrize("model", MODELS)
def test_synodic_eci_round_trip(model):
    rng = np.random.default_rng(1)
    x_nd = _random_synodic(rng, 500)
    t_s = rng.uniform(-2e6, 2e6, 500)
    eci = synodic_to_eci(x_nd, t_s, model)
    back = eci_to_synodic(eci, t_s, model)
    assert np.max(np.abs(back[:, :3] - x_nd[:, :3])) * EARTH_MOON.length_km < 1e-6
    assert np.max(np.abs(back[:, 3:] - x_nd[:, 3:])) * EARTH_MOON.velocity_km_s < 1e-9
    eci_states = _random_eci(rng, 500)
    again = synodic_to_eci(eci_to_synodic(eci_states, t_s, model), t_s, model)
    assert np.max(np.abs(again[:, :3] - eci_states[:, :3])) < 1e-6
    assert np.max(np.abs(again[:, 3:] - eci_states[:, 3:])) < 1e-9


def test_authors_model_closed_form():
    """Default model: ECI = L Rz(t/T) (r + mu e_x); at t = 0 a translation and scaling only."""
    model = FrameModel()
    c = EARTH_MOON
    x = np.array([1.0221, 0.01, -0.1821, 0.002, -0.1033, 0.003])
    eci0 = synodic_to_eci(x, 0.0, model)
    np.testing.assert_allclose(eci0[:3], c.length_km * np.array([x[0] + c.mu, x[1], x[2]]), rtol=0, atol=1e-9)
    v_expected = c.velocity_km_s * np.array([x[3] - x[1], x[4] + x[0] + c.mu, x[5]])
    np.testing.assert_allclose(eci0[3:], v_expected, rtol=0, atol=1e-12)
    # A quarter turn later the synodic x axis points along ECI +y.
    t_q = 0.5 * math.pi * c.time_s
    eci_q = synodic_to_eci(np.array([1.0 - c.mu, 0, 0, 0, 0, 0]), t_q, model)
    np.testing.assert_allclose(eci_q[:3], [0.0, c.length_km, 0.0], atol=1e-6)


@pytest.mark.parametrize("model", MODELS)
def test_synodic_fixed_point_moves_with_omega_cross_r(model):
    rng = np.random.default_rng(2)
    x_nd = _random_synodic(rng, 200)
    x_nd[:, 3:] = 0.0
    t_s = rng.uniform(0.0, 3e6, 200)
    eci = synodic_to_eci(x_nd, t_s, model)
    omega = EARTH_MOON.mean_motion_rad_s * (model.node_matrix @ np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(eci[:, 3:], np.cross(omega, eci[:, :3]), rtol=0, atol=1e-12)


def test_tilt_geometry_and_identity_node_without_tilt():
    c = EARTH_MOON
    i = math.radians(28.0)
    t_s = np.linspace(0.0, 2 * math.pi * c.time_s, 721)
    moon = moon_position_eci(t_s, FrameModel(moon_plane_tilt_rad=i, moon_node_ra_rad=0.7))
    np.testing.assert_allclose(np.linalg.norm(moon, axis=1), c.length_km, rtol=1e-13)
    assert abs(np.max(moon[:, 2]) - c.length_km * math.sin(i)) < 1.0  # 0.5 deg sampling
    assert abs(np.min(moon[:, 2]) + c.length_km * math.sin(i)) < 1.0
    # Node RA does nothing without a tilt (the authors' model whatever the node).
    np.testing.assert_allclose(
        synodic_to_eci_rotation(t_s[:5], FrameModel(moon_node_ra_rad=1.3)),
        synodic_to_eci_rotation(t_s[:5], FrameModel()),
        atol=1e-15,
    )


@pytest.mark.parametrize("model", MODELS)
def test_synodic_eci_jacobian_is_the_affine_map(model):
    rng = np.random.default_rng(3)
    x1, x2 = _random_synodic(rng, 50), _random_synodic(rng, 50)
    t_s = rng.uniform(0.0, 1e6, 50)
    jac = synodic_to_eci_jacobian(t_s, model)
    diff = synodic_to_eci(x2, t_s, model) - synodic_to_eci(x1, t_s, model)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", jac, x2 - x1), diff, rtol=1e-12, atol=1e-7)


def test_shapes_and_broadcasting():
    model = FrameModel()
    x = np.array([1.0221, 0, -0.1821, 0, -0.1033, 0])
    assert synodic_to_eci(x, 0.0, model).shape == (6,)
    assert synodic_to_eci(x, np.zeros(4), model).shape == (4, 6)
    assert synodic_to_eci(np.tile(x, (3, 1)), 0.0, model).shape == (3, 6)
    assert eci_to_ecef(np.tile(x, (3, 1)), np.zeros(3), model).shape == (3, 6)
    with pytest.raises(ValueError):
        synodic_to_eci(np.tile(x, (3, 1)), np.zeros(4), model)
    with pytest.raises(ValueError):
        synodic_to_eci(np.zeros((3, 5)), 0.0, model)
    with pytest.raises(ValueError):
        synodic_to_eci(x, np.zeros((2, 2)), model)


# ------------------------------------------------------------------ ECI <-> ECEF
def test_eci_ecef_round_trip_and_earth_fixed_point():
    model = FrameModel()
    rng = np.random.default_rng(4)
    x = _random_eci(rng, 400)
    t_s = rng.uniform(-1e6, 1e6, 400)
    back = ecef_to_eci(eci_to_ecef(x, t_s, model), t_s, model)
    assert np.max(np.abs(back[:, :3] - x[:, :3])) < 1e-6
    assert np.max(np.abs(back[:, 3:] - x[:, 3:])) < 1e-9
    # A point at rest in ECEF moves in ECI with w_E x r.
    fixed = np.hstack([x[:, :3] * 0.01, np.zeros((400, 3))])
    inertial = ecef_to_eci(fixed, t_s, model)
    w = np.array([0.0, 0.0, EARTH_MOON.earth_rotation_rad_s])
    np.testing.assert_allclose(inertial[:, 3:], np.cross(w, inertial[:, :3]), rtol=0, atol=1e-12)
    # A point at rest in ECI has ECEF velocity -w_E x r_ecef.
    rest = np.hstack([x[:, :3], np.zeros((400, 3))])
    ecef = eci_to_ecef(rest, t_s, model)
    np.testing.assert_allclose(ecef[:, 3:], -np.cross(w, ecef[:, :3]), rtol=0, atol=1e-9)


# ------------------------------------------------------------------ GMST
def _meeus_jd(year: int, month: int, day: float) -> float:
    """Julian date by Meeus, Astronomical Algorithms ch. 7 (Gregorian calendar)."""
    if month <= 2:
        year, month = year - 1, month + 12
    a = year // 100
    b = 2 - a + a // 4
    return math.floor(365.25 * (year + 4716)) + math.floor(30.6001 * (month + 1)) + day + b - 1524.5


def test_gmst_j2000():
    # Definition: 67310.54841 s of time at T = 0, i.e. 280.460618375 deg (published: 280.46061837).
    gmst_deg = math.degrees(float(gmst_iau1982_rad(0.0)))
    assert gmst_deg == pytest.approx(67310.54841 / 240.0, abs=1e-10)
    assert gmst_deg == pytest.approx(280.46061837, abs=1e-8)
    assert float(julian_centuries_j2000(datetime(2000, 1, 1, 12, tzinfo=timezone.utc))) == 0.0


def test_gmst_vallado_example_3_5():
    """Vallado, Fundamentals of Astrodynamics, Ex. 3-5: 1992-08-20 12:14 UT1 -> 152.578787810 deg."""
    t = julian_centuries_j2000(datetime(1992, 8, 20, 12, 14, tzinfo=timezone.utc))
    assert math.degrees(float(gmst_iau1982_rad(t))) == pytest.approx(152.578787810, abs=1e-6)


def test_gmst_at_authors_epoch_by_hand():
    """Independent route: the 0h-UT form of IAU 1982 plus the sidereal ratio times UT."""
    jd0 = _meeus_jd(2024, 5, 3.0)
    assert jd0 == 2460433.5
    tu = (jd0 - 2451545.0) / 36525.0
    gmst0_s = 24110.54841 + 8640184.812866 * tu + 0.093104 * tu**2 - 6.2e-6 * tu**3
    ratio = 1.002737909350795 + 5.9006e-11 * tu - 5.9e-15 * tu**2
    ut_s = 2 * 3600 + 41 * 60 + 15
    expected = math.fmod((gmst0_s + ratio * ut_s) / 86400.0 * 2 * math.pi, 2 * math.pi)
    model = FrameModel()
    assert model.epoch_utc == AUTHORS_EPOCH_UTC
    assert abs(float(gmst_rad(0.0, model)) - expected) < 1e-9
    # Then the sidereal rate.
    t_s = np.array([0.0, 3600.0, 86400.0, 1e6])
    advance = np.mod(gmst_rad(t_s, model) - gmst_rad(0.0, model), 2 * math.pi)
    np.testing.assert_allclose(advance, np.mod(EARTH_MOON.earth_rotation_rad_s * t_s, 2 * math.pi), atol=1e-12)


# ------------------------------------------------------------------ site, ENU
def test_geodetic_to_ecef_closed_forms():
    a, f = EARTH_MOON.earth_radius_km, EARTH_MOON.earth_flattening
    np.testing.assert_allclose(geodetic_to_ecef_km(0.0, 0.0, 0.0), [a, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ecef_km(0.0, 90.0, 1000.0), [0.0, a + 1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(geodetic_to_ecef_km(90.0, 0.0, 0.0), [0.0, 0.0, a * (1 - f)], atol=1e-9)


def test_enu_is_right_handed_and_up_is_the_ellipsoid_normal():
    enu = enu_matrix(COLLEGE_STATION)
    np.testing.assert_allclose(enu @ enu.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(np.cross(enu[0], enu[1]), enu[2], atol=1e-15)
    # Up = gradient of x^2/a^2 + y^2/a^2 + z^2/b^2 at the surface point below the site.
    a, f = EARTH_MOON.earth_radius_km, EARTH_MOON.earth_flattening
    b = a * (1 - f)
    p = geodetic_to_ecef_km(COLLEGE_STATION.lat_deg, COLLEGE_STATION.lon_deg, 0.0)
    normal = p / np.array([a * a, a * a, b * b])
    np.testing.assert_allclose(enu[2], normal / np.linalg.norm(normal), atol=1e-14)
    # Height moves along the normal; North leans toward +z; East is horizontal.
    delta = site_ecef_km(COLLEGE_STATION) - p
    np.testing.assert_allclose(delta, enu[2] * COLLEGE_STATION.h_m / 1000.0, atol=1e-9)
    assert enu[1, 2] == pytest.approx(math.cos(math.radians(COLLEGE_STATION.lat_deg)))
    assert enu[0, 2] == 0.0


def test_site_state_eci():
    model = FrameModel()
    t_s = np.linspace(0.0, 86400.0, 7)
    state = site_state_eci(COLLEGE_STATION, t_s, model)
    assert state.shape == (7, 6)
    np.testing.assert_allclose(np.linalg.norm(state[:, :3], axis=1), np.linalg.norm(site_ecef_km(COLLEGE_STATION)))
    w = np.array([0.0, 0.0, EARTH_MOON.earth_rotation_rad_s])
    np.testing.assert_allclose(state[:, 3:], np.cross(w, state[:, :3]), atol=1e-14)
    # ENU rows in ECI are consistent with the ECEF rows rotated by GMST.
    rot = eci_to_enu_matrix(COLLEGE_STATION, t_s, model)
    up_eci = rot[:, 2, :]
    np.testing.assert_allclose(np.einsum("ni,ni->n", up_eci, state[:, :3] / np.linalg.norm(state[:, :3], axis=1)[:, None]),
                               np.dot(enu_matrix(COLLEGE_STATION)[2], site_ecef_km(COLLEGE_STATION))
                               / np.linalg.norm(site_ecef_km(COLLEGE_STATION)),
                               atol=1e-14)
    assert site_state_eci(COLLEGE_STATION, 0.0, model).shape == (6,)


def test_site_validation():
    for bad in [(91.0, 0.0, 0.0), (-90.5, 0.0, 0.0), (0.0, 360.0, 0.0), (0.0, -181.0, 0.0),
                (0.0, 0.0, 2e5), (float("nan"), 0.0, 0.0)]:
        with pytest.raises(ValueError):
            Site(*bad)
    assert Site(30, -96, 100).lat_deg == 30.0


def test_frame_model_validation_and_dict():
    with pytest.raises(ValueError):
        FrameModel(epoch_utc=datetime(2024, 5, 3))
    with pytest.raises(ValueError):
        FrameModel(moon_plane_tilt_rad=-0.1)
    with pytest.raises(ValueError):
        FrameModel(initial_phase_rad=float("inf"))
    d = TILTED.as_dict()
    text = json.dumps(d)
    assert d["epoch_utc"] == "2024-05-03T02:41:15+00:00"
    for key in ("moon_plane_tilt_rad", "initial_phase_rad", "moon_node_ra_rad", "constants"):
        assert key in d
    assert FrameModel.from_dict(json.loads(text)) == TILTED
    # A non-UTC aware epoch is normalised to UTC.
    cdt = timezone(timedelta(hours=-5))
    assert FrameModel(epoch_utc=datetime(2024, 5, 2, 21, 41, 15, tzinfo=cdt)).epoch_utc == AUTHORS_EPOCH_UTC


# ------------------------------------------------------------------ Moon, Sun
def test_moon_position_is_the_cr3bp_moon():
    model = FrameModel()
    c = EARTH_MOON
    moon0 = moon_position_eci(0.0, model)
    np.testing.assert_allclose(moon0, [c.length_km, 0.0, 0.0], atol=1e-9)
    t = np.array([0.0, 1e5, 1e6])
    np.testing.assert_allclose(moon_position_eci(t, model),
                               synodic_to_eci(np.array([1 - c.mu, 0, 0, 0, 0, 0]), t, model)[:, :3])


def _sun_radec_deg(when: datetime) -> tuple[float, float]:
    model = FrameModel(epoch_utc=when)
    u = sun_direction_eci(0.0, model)
    assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-15)
    return math.degrees(math.atan2(u[1], u[0])) % 360.0, math.degrees(math.asin(u[2]))


def test_sun_direction_equinox_and_solstice():
    """2024 March equinox 03:06 UTC (dec 0, RA 0) and June solstice 20:51 UTC (dec +23.44 deg)."""
    ra, dec = _sun_radec_deg(datetime(2024, 3, 20, 3, 6, tzinfo=timezone.utc))
    assert abs(dec) < 0.02
    assert min(ra, 360.0 - ra) < 0.05
    ra, dec = _sun_radec_deg(datetime(2024, 6, 20, 20, 51, tzinfo=timezone.utc))
    assert dec == pytest.approx(23.44, abs=0.02)
    assert ra == pytest.approx(90.0, abs=0.05)
    model = FrameModel()
    assert sun_direction_eci(np.array([0.0, 1e5]), model).shape == (2, 3)
