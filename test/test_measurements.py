"""Az/el model (paper Eq. 2), wrapping, Jacobian, inverse line of sight, rates, Table-1 characteristics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.frames import (
    COLLEGE_STATION,
    FrameModel,
    Site,
    ecef_to_eci,
    geodetic_to_ecef_km,
    site_ecef_km,
    synodic_to_eci,
)
from hpgm_ros.sensors.characteristics import CHARACTERISTICS, characteristic
from hpgm_ros.sensors.measurements import (
    AzElModel,
    angular_rates,
    azel_from_enu,
    wrap_angle,
)

TILTED = FrameModel(moon_plane_tilt_rad=math.radians(25.0), initial_phase_rad=-0.6, moon_node_ra_rad=2.0)


def _far_states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random ECI states 1e5-5.5e5 km from the Earth centre."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = d * rng.uniform(1e5, 5.5e5, (n, 1))
    return np.hstack([pos, rng.uniform(-2.0, 2.0, (n, 3))])


def _independent_enu_axes(site: Site) -> np.ndarray:
    """E, N, U rows built from the ellipsoid normal and the pole axis (not from enu_matrix)."""
    a, f = EARTH_MOON.earth_radius_km, EARTH_MOON.earth_flattening
    b = a * (1 - f)
    p = geodetic_to_ecef_km(site.lat_deg, site.lon_deg, 0.0)
    up = p / np.array([a * a, a * a, b * b])
    up /= np.linalg.norm(up)
    north = np.array([0.0, 0.0, 1.0]) - up[2] * up
    north /= np.linalg.norm(north)
    east = np.cross(north, up)
    return np.array([east, north, up])


# ------------------------------------------------------------------ wrapping, az/el
def test_wrap_angle():
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, 2 * math.pi + 0.1, -2 * math.pi - 0.1, 1.0])
    expected = np.array([0.0, math.pi, math.pi, math.pi, 0.1, -0.1, 1.0])
    np.testing.assert_allclose(wrap_angle(a), expected, atol=1e-14)
    w = wrap_angle(np.linspace(-20, 20, 10001))
    assert np.all(w > -math.pi) and np.all(w <= math.pi)


def test_azel_from_enu_cardinal_directions():
    vecs = np.array([[0, 0, 5.0], [0, 3.0, 0], [2.0, 0, 0], [0, -1.0, 0], [-7.0, 0, 0], [0, 0, -1.0], [1.0, 1.0, 0]])
    z = azel_from_enu(vecs)
    h = math.pi / 2
    expected = np.array([[0, h], [0, 0], [h, 0], [math.pi, 0], [3 * h, 0], [0, -h], [math.pi / 4, 0]])
    np.testing.assert_allclose(z, expected, atol=1e-15)
    # Azimuth never reaches 2 pi, even for a tiny westward component just west of North.
    assert 0.0 <= azel_from_enu(np.array([-1e-300, 1.0, 0.0]))[0] < 2 * math.pi
    assert azel_from_enu(np.array([0.0, 1.0, 1.0])).shape == (2,)


@pytest.mark.parametrize("model", [FrameModel(), TILTED])
def test_predict_constructed_geometries(model):
    """Targets placed along independently built ENU axes, converted ECEF -> ECI at several times."""
    site = COLLEGE_STATION
    axes = _independent_enu_axes(site)
    east, north, up = axes
    h = math.pi / 2
    cases = [(up, (None, h)), (north, (0.0, 0.0)), (east, (h, 0.0)), (-north, (math.pi, 0.0)), (-east, (3 * h, 0.0))]
    azel = AzElModel(site, model)
    for t_s in (0.0, 12345.0, 4e5):
        for direction, (az, el) in cases:
            target_ecef = np.concatenate([site_ecef_km(site) + 3.8e5 * direction, np.zeros(3)])
            target_eci = ecef_to_eci(target_ecef, t_s, model)
            z = azel.predict(target_eci, t_s)
            assert z[1] == pytest.approx(el, abs=1e-12)
            if az is not None:
                assert abs(wrap_angle(z[0] - az)) < 1e-12


def test_residual_wraps_azimuth():
    azel = AzElModel()
    r = azel.residual(np.array([0.001, 0.3]), np.array([2 * math.pi - 0.001, 0.2]))
    np.testing.assert_allclose(r, [0.002, 0.1], atol=1e-15)
    r = azel.residual(np.array([[2 * math.pi - 0.001, 0.3]]), np.array([[0.001, 0.5]]))
    np.testing.assert_allclose(r, [[-0.002, -0.2]], atol=1e-15)
    with pytest.raises(ValueError):
        azel.residual(np.zeros(3), np.zeros(3))


def test_noise_covariance_and_validation():
    azel = AzElModel()
    assert azel.sigma_rad == pytest.approx(1.5 * ARCSEC_RAD)
    assert azel.sigma_rad == pytest.approx(7.2722e-6, rel=1e-4)
    np.testing.assert_allclose(azel.R, np.eye(2) * (1.5 * ARCSEC_RAD) ** 2)
    with pytest.raises(ValueError):
        AzElModel(sigma_rad=0.0)


# ------------------------------------------------------------------ Jacobian
@pytest.mark.parametrize("model", [FrameModel(), TILTED])
def test_jacobian_against_central_differences(model):
    rng = np.random.default_rng(11)
    n = 64
    x = _far_states(rng, n)
    t_s = rng.uniform(0.0, 1e6, n)
    azel = AzElModel(COLLEGE_STATION, model)
    jac = azel.jacobian(x, t_s)
    assert jac.shape == (n, 2, 6)
    assert np.all(jac[:, :, 3:] == 0.0)
    step = 1.0  # km; curvature error ~ step^2 / range^3, negligible at >= 1e5 km
    fd = np.zeros((n, 2, 3))
    for k in range(3):  # loop over the 3 coordinates, vectorised over the particles
        dx = np.zeros(6)
        dx[k] = step
        fd[:, :, k] = azel.residual(azel.predict(x + dx, t_s), azel.predict(x - dx, t_s)) / (2 * step)
    scale = np.max(np.abs(jac[:, :, :3]), axis=(1, 2), keepdims=True)
    assert np.max(np.abs(fd - jac[:, :, :3]) / scale) < 1e-7
    assert azel.jacobian(x[0], t_s[0]).shape == (2, 6)


# ------------------------------------------------------------------ inverse direction map
@pytest.mark.parametrize("model", [FrameModel(), TILTED])
def test_los_inverts_predict(model):
    rng = np.random.default_rng(12)
    azel = AzElModel(COLLEGE_STATION, model)
    n = 200
    z = np.column_stack([rng.uniform(0, 2 * math.pi, n), rng.uniform(-1.5, 1.5, n)])
    t_s = rng.uniform(0.0, 1e6, n)
    los = azel.los_eci(z, t_s)
    np.testing.assert_allclose(np.linalg.norm(los, axis=1), 1.0, atol=1e-15)
    rho = rng.uniform(1e3, 1e6, n)
    pos = azel.eci_from_range_azel(rho, z, t_s)
    np.testing.assert_allclose(pos, azel.site_eci(t_s) + rho[:, None] * los)
    states = np.hstack([pos, np.zeros((n, 3))])
    res = azel.residual(azel.predict(states, t_s), z)
    assert np.max(np.abs(res)) < 1e-11
    np.testing.assert_allclose(characteristic("range", states, t_s, COLLEGE_STATION, model), rho, rtol=1e-12)
    # And the other way round: the line of sight of predict(x) points at x.
    x = _far_states(rng, n)
    rel = x[:, :3] - azel.site_eci(t_s)
    np.testing.assert_allclose(azel.los_eci(azel.predict(x, t_s), t_s), rel / np.linalg.norm(rel, axis=1)[:, None],
                               atol=1e-13)
    assert azel.los_eci(z[0], 0.0).shape == (3,)
    with pytest.raises(ValueError):
        azel.eci_from_range_azel(-1.0, z[0], 0.0)


# ------------------------------------------------------------------ angular rates
@pytest.mark.parametrize("model", [FrameModel(), TILTED])
def test_angular_rates_against_time_differences(model):
    """Straight-line inertial motion r(t) = r0 + v (t - t0): d/dt of predict by central differences."""
    rng = np.random.default_rng(13)
    n = 100
    x0 = _far_states(rng, n)
    x0[:, 3:] = rng.uniform(-3.0, 3.0, (n, 3))
    t0 = rng.uniform(0.0, 1e6, n)
    azel = AzElModel(COLLEGE_STATION, model)
    rates = angular_rates(x0, t0, COLLEGE_STATION, model)
    dt = 0.5  # s
    fwd = x0.copy()
    fwd[:, :3] += x0[:, 3:] * dt
    bwd = x0.copy()
    bwd[:, :3] -= x0[:, 3:] * dt
    fd = azel.residual(azel.predict(fwd, t0 + dt), azel.predict(bwd, t0 - dt)) / (2 * dt)
    el = azel.predict(x0, t0)[:, 1]
    keep = np.abs(el) < 1.4  # azimuth rates blow up near the zenith/nadir
    assert keep.sum() > 80
    err = np.abs(fd[keep] - rates[keep])
    assert np.max(err) < 1e-11  # rad/s; rates are ~1e-4, the time step error ~dt^2 * rate^3
    np.testing.assert_allclose(characteristic("rates", x0, t0, COLLEGE_STATION, model), rates)


def test_angular_rates_of_an_earth_fixed_target_vanish():
    model = FrameModel()
    target_ecef = np.array([4.0e5, -1.0e5, 2.0e5, 0.0, 0.0, 0.0])
    t_s = np.array([0.0, 5e4, 9e5])
    x = ecef_to_eci(target_ecef, t_s, model)
    np.testing.assert_allclose(angular_rates(x, t_s, COLLEGE_STATION, model), 0.0, atol=1e-18)


# ------------------------------------------------------------------ Table-1 characteristics
def _direct_jacobi(x: np.ndarray, mu: float) -> np.ndarray:
    r1 = np.sqrt((x[:, 0] + mu) ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2)
    r2 = np.sqrt((x[:, 0] - 1 + mu) ** 2 + x[:, 1] ** 2 + x[:, 2] ** 2)
    u = 0.5 * (x[:, 0] ** 2 + x[:, 1] ** 2) + (1 - mu) / r1 + mu / r2
    return 2 * u - (x[:, 3] ** 2 + x[:, 4] ** 2 + x[:, 5] ** 2), u


@pytest.mark.parametrize("model", [FrameModel(), TILTED])
def test_energy_and_jacobi_match_direct_formula(model):
    rng = np.random.default_rng(14)
    mu = EARTH_MOON.mu
    n = 300
    x_nd = np.hstack([rng.uniform(-1.3, 1.3, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))])
    t_s = rng.uniform(0.0, 2e6, n)
    eci = synodic_to_eci(x_nd, t_s, model)
    jc_direct, u_direct = _direct_jacobi(x_nd, mu)
    np.testing.assert_allclose(characteristic("jacobi", eci, t_s, COLLEGE_STATION, model), jc_direct,
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(characteristic("energy", eci, t_s, COLLEGE_STATION, model), u_direct,
                               rtol=0, atol=1e-9)


def test_jacobi_reference_values():
    """docs/REFERENCES.md: C(L2) = 3.172160 (at rest at L2), closed 9:2 NRHO C = 3.046501."""
    model = FrameModel()
    states_nd = np.array([[1.155682, 0, 0, 0, 0, 0],
                          [1.02202108343387, 0, -0.182096487798513, 0, -0.103255420206012, 0]])
    t_s = np.array([0.0, 7e5])
    eci = synodic_to_eci(states_nd, t_s, model)
    jc = characteristic("jacobi", eci, t_s, COLLEGE_STATION, model)
    np.testing.assert_allclose(jc, [3.172160, 3.046501], atol=2e-6)
    np.testing.assert_allclose(characteristic("energy", eci[0], 0.0, COLLEGE_STATION, model), 3.172160 / 2, atol=1e-6)


def test_characteristics_registry_and_shapes():
    rng = np.random.default_rng(15)
    x = _far_states(rng, 5)
    for name, info in CHARACTERISTICS.items():
        value = characteristic(name, x, 100.0, COLLEGE_STATION, FrameModel())
        assert value.shape == ((5,) if info.columns == 1 else (5, info.columns))
        single = characteristic(name, x[0], 100.0, COLLEGE_STATION, FrameModel())
        assert single.shape == (() if info.columns == 1 else (info.columns,))
        assert isinstance(info.unit, str) and info.frame in ("site", "synodic") and info.size == info.columns
    assert CHARACTERISTICS["range"].unit == "km" and CHARACTERISTICS["rates"].columns == 2
    with pytest.raises(ValueError):
        characteristic("speed", x, 0.0, COLLEGE_STATION, FrameModel())


def test_range_straight_up():
    model = FrameModel()
    up = _independent_enu_axes(COLLEGE_STATION)[2]
    target = ecef_to_eci(np.concatenate([site_ecef_km(COLLEGE_STATION) + 1234.5 * up, np.zeros(3)]), 777.0, model)
    assert float(characteristic("range", target, 777.0, COLLEGE_STATION, model)) == pytest.approx(1234.5, abs=1e-9)
