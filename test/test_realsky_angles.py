"""Topocentric az/el and astrometric RA/Dec: Jacobians, light time, parallax, inverse maps, and the
filters' interface."""
from __future__ import annotations

import math
from datetime import datetime, timezone

import erfa
import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, Site
from hpgm_ros.astro.iers_frames import AU_KM, IersFrameModel
from hpgm_ros.sensors.angles import (
    SPEED_OF_LIGHT_KM_S,
    AstrometricRaDecModel,
    TopocentricAzElModel,
    light_time_solution,
    make_angles_model,
    radec_from_vector,
    vector_from_radec,
)
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

EPOCH = datetime(2027, 3, 1, 4, 0, tzinfo=timezone.utc)
MODEL = IersFrameModel(epoch_utc=EPOCH)


def _cislunar(n: int, seed: int = 5) -> np.ndarray:
    """States near the Moon at the epoch (GCRS km, km/s), spread over 20,000 km and 1 km/s."""
    rng = np.random.default_rng(seed)
    moon = MODEL.moon_state_gcrs(0.0)
    return moon + rng.normal(size=(n, 6)) * np.array([2e4, 2e4, 2e4, 1.0, 1.0, 1.0])


def _central_differences(sensor, x: np.ndarray, t_s: float) -> np.ndarray:
    """d(angles)/d(state) by central differences (steps 1 km and 1e-2 km/s; the angles are smooth)."""
    steps = np.array([1.0, 1.0, 1.0, 1e-2, 1e-2, 1e-2])
    out = np.zeros(x.shape[:-1] + (2, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = steps[k]
        out[..., k] = sensor.residual(sensor.predict(x + d, t_s), sensor.predict(x - d, t_s)) / (2.0 * steps[k])
    return out


SENSORS = {
    "radec-astrometric": AstrometricRaDecModel(model=MODEL),
    "radec-geocentric-light-time": AstrometricRaDecModel(model=MODEL, astrometric=False),
    "radec-geometric": AstrometricRaDecModel(model=MODEL, astrometric=False, light_time=False),
    "radec-paper": AstrometricRaDecModel(model=FrameModel(), astrometric=False),
    "azel-iers": TopocentricAzElModel(model=MODEL),
    "azel-iers-light-time": TopocentricAzElModel(model=MODEL, light_time=True),
    "azel-paper": TopocentricAzElModel(model=FrameModel()),
}


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_analytic_jacobian_matches_central_differences(name):
    sensor = SENSORS[name]
    x = _cislunar(40)
    for t_s in (0.0, 5000.0):
        jac = sensor.jacobian(x, t_s)
        fd = _central_differences(sensor, x, t_s)
        assert jac.shape == (40, 2, 6)
        pos_scale = np.max(np.abs(jac[..., :3]))
        assert np.max(np.abs(jac[..., :3] - fd[..., :3])) < 1e-6 * pos_scale
        if sensor.light_time:
            vel_scale = np.max(np.abs(jac[..., 3:]))
            assert vel_scale > 1.0 * pos_scale  # tau ~ 1.3 s: the velocity matters
            assert np.max(np.abs(jac[..., 3:] - fd[..., 3:])) < 1e-5 * vel_scale
        else:
            assert np.all(jac[..., 3:] == 0.0)
        # One state gives the (2, 6) row of the batch.
        np.testing.assert_allclose(sensor.jacobian(x[3], t_s), jac[3], rtol=1e-12, atol=0)
        # Per-state epochs broadcast like the paper model's AzElModel.
        ts = np.full(40, t_s)
        np.testing.assert_allclose(sensor.predict(x, ts), sensor.predict(x, t_s), rtol=0, atol=1e-13)


def test_paper_frames_azel_equals_todays_model():
    model = FrameModel()
    x = _cislunar(30)
    old, new = AzElModel(model=model), TopocentricAzElModel(model=model)
    np.testing.assert_allclose(new.predict(x, 1234.0), old.predict(x, 1234.0), rtol=0, atol=1e-14)
    np.testing.assert_allclose(new.jacobian(x, 1234.0), old.jacobian(x, 1234.0), rtol=1e-12, atol=1e-22)
    assert isinstance(make_angles_model("azel", model=model), AzElModel)
    assert isinstance(make_angles_model("azel", model=MODEL), TopocentricAzElModel)
    assert make_angles_model("radec", model=MODEL).astrometric
    assert not make_angles_model("radec", model=model).astrometric
    with pytest.raises(ValueError):
        make_angles_model("altaz")
    with pytest.raises(ValueError, match="barycentric"):
        AstrometricRaDecModel(model=model)


def test_light_time_closed_form_at_the_moon():
    sensor = AstrometricRaDecModel(model=MODEL, astrometric=False)
    x = _cislunar(200)
    tau = sensor.light_time_s(x, 0.0)
    rel = x[:, :3] - sensor.site_eci(0.0)
    # It solves |rel - tau v| = c tau, and tau ~ |rel| / c ~ 1.3 s at the Moon.
    np.testing.assert_allclose(np.linalg.norm(rel - tau[:, None] * x[:, 3:], axis=1), SPEED_OF_LIGHT_KM_S * tau,
                               rtol=1e-13)
    moon_tau = np.linalg.norm(MODEL.moon_position_gcrs(0.0) - sensor.site_eci(0.0)) / SPEED_OF_LIGHT_KM_S
    assert 1.18 < moon_tau < 1.37  # 356,000-407,000 km, seen from the surface
    assert abs(np.median(tau) - moon_tau) < 0.02 and np.all(np.abs(tau - moon_tau) < 0.3)
    np.testing.assert_allclose(tau, np.linalg.norm(rel, axis=1) / SPEED_OF_LIGHT_KM_S, rtol=1e-5)
    # The direction shift against the geometric direction is |v_perp| tau / rho (first order).
    geometric = AstrometricRaDecModel(model=MODEL, astrometric=False, light_time=False)
    u = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    v_perp = x[:, 3:] - np.sum(x[:, 3:] * u, axis=1, keepdims=True) * u
    expected = np.linalg.norm(v_perp, axis=1) * tau / np.linalg.norm(rel, axis=1)
    a, b = vector_from_radec(sensor.predict(x, 0.0)), vector_from_radec(geometric.predict(x, 0.0))
    shift = np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0))
    np.testing.assert_allclose(shift, expected, rtol=2e-3, atol=2e-3 * ARCSEC_RAD)
    assert np.median(expected) / ARCSEC_RAD > 0.3  # ~0.7 arcsec per km/s: not negligible at 1.5 arcsec


def test_astrometric_direction_against_an_iterative_barycentric_solution():
    # Independent of the closed form: iterate tau with the Earth's barycentric *position* from
    # erfa.epv00 at t - tau (not the velocity), object moving linearly in the geocentric frame.
    sensor = AstrometricRaDecModel(model=MODEL)
    x = _cislunar(20)
    site = sensor.site_eci(0.0)
    tdb1, tdb2 = MODEL.epochs(0.0).tdb_jd()
    earth_t = erfa.epv00(tdb1, tdb2)[1]["p"] * AU_KM
    tau = np.zeros(len(x))
    for _ in range(6):
        earth_ret = erfa.epv00(tdb1, tdb2 - tau / 86400.0)[1]["p"] * AU_KM
        p = (earth_ret + x[:, :3] - tau[:, None] * x[:, 3:]) - (earth_t + site)
        tau = np.linalg.norm(p, axis=1) / SPEED_OF_LIGHT_KM_S
    expected = radec_from_vector(p)
    got = sensor.predict(x, 0.0)
    diff = sensor.residual(got, expected) * np.array([np.cos(got[0, 1]), 1.0])
    assert np.max(np.abs(diff)) < 1e-3 * ARCSEC_RAD  # 1 mas
    # ... and the Earth's orbital motion is an aberration-like shift |V_E x u| / c (<= 20.5 arcsec).
    geo = AstrometricRaDecModel(model=MODEL, astrometric=False)
    a, b = vector_from_radec(got), vector_from_radec(geo.predict(x, 0.0))
    sep = np.arccos(np.clip(np.sum(a * b, axis=1), -1, 1))
    v_earth = erfa.epv00(tdb1, tdb2)[1]["v"] * AU_KM / 86400.0
    expected_sep = np.linalg.norm(np.cross(v_earth, b), axis=1) / SPEED_OF_LIGHT_KM_S
    np.testing.assert_allclose(sep, expected_sep, rtol=1e-2)
    assert np.all(sep / ARCSEC_RAD > 1.0) and np.all(sep / ARCSEC_RAD < 20.6)


def test_parallax_between_two_nearby_sites():
    # Two sites on the same parallel, 1 deg of longitude apart (~96 km): the RA/Dec of an object
    # 400,000 km away differ by |baseline x u| / rho; a star-like object shows none.
    lat = COLLEGE_STATION.lat_deg
    west, east = Site(lat, -96.8, 0.0), Site(lat, -95.8, 0.0)
    a_km, f = 6378.137, 1.0 / 298.257223563
    e2 = f * (2 - f)
    n_radius = a_km / math.sqrt(1.0 - e2 * math.sin(math.radians(lat)) ** 2)
    baseline_km = 2.0 * n_radius * math.cos(math.radians(lat)) * math.sin(math.radians(0.5))
    s_w = AstrometricRaDecModel(site=west, model=MODEL, astrometric=False, light_time=False)
    s_e = AstrometricRaDecModel(site=east, model=MODEL, astrometric=False, light_time=False)
    b = s_e.site_eci(0.0) - s_w.site_eci(0.0)
    assert np.linalg.norm(b) == pytest.approx(baseline_km, rel=1e-9)
    for rho, expect_zero in ((4.0e5, False), (1.0e13, True)):
        u = vector_from_radec(np.array([1.1, 0.3]))
        x = np.concatenate([s_w.site_eci(0.0) + rho * u, np.zeros(3)])
        sep = math.acos(min(1.0, float(vector_from_radec(s_w.predict(x, 0.0)) @ vector_from_radec(s_e.predict(x, 0.0)))))
        if expect_zero:
            assert sep < 1e-9
        else:
            expected = np.linalg.norm(np.cross(b, u)) / rho
            assert sep == pytest.approx(expected, rel=1e-3)
            assert sep / ARCSEC_RAD > 10.0  # ~50 arcsec at the Moon's distance


@pytest.mark.parametrize("name", ["radec-astrometric", "azel-iers", "azel-iers-light-time", "radec-paper"])
def test_inverse_maps_los_and_range(name):
    sensor = SENSORS[name]
    x = _cislunar(25)
    z = sensor.predict(x, 100.0)
    los = sensor.los_eci(z, 100.0)
    np.testing.assert_allclose(np.linalg.norm(los, axis=1), 1.0, atol=1e-14)
    rho = np.linalg.norm(x[:, :3] - sensor.site_eci(100.0), axis=1)
    if isinstance(sensor, AstrometricRaDecModel):
        pos = sensor.eci_from_range_radec(rho, z, 100.0, velocity_km_s=x[:, 3:])
    else:
        pos = sensor.eci_from_range_azel(rho, z, 100.0, velocity_km_s=x[:, 3:])
    z_back = sensor.predict(np.concatenate([pos, x[:, 3:]], 1), 100.0)
    assert np.max(np.abs(sensor.residual(z_back, z))) < 1e-9 * ARCSEC_RAD * 1e3  # < 1 micro-arcsec
    # The filters' name works for both kinds (hpgm's range-sweep initialisation calls it).
    np.testing.assert_allclose(sensor.eci_from_range_azel(rho, z, 100.0, x[:, 3:]), pos, rtol=1e-14)


def test_residual_wraps_ra_and_measurement_kinds():
    sensor = SENSORS["radec-astrometric"]
    r = sensor.residual(np.array([0.01, 0.2]), np.array([2 * math.pi - 0.01, 0.1]))
    np.testing.assert_allclose(r, [0.02, 0.1], atol=1e-15)
    assert sensor.kind == "radec" and SENSORS["azel-iers"].kind == "azel"
    np.testing.assert_allclose(sensor.R, np.eye(2) * (1.5 * ARCSEC_RAD) ** 2)


def test_filters_consume_radec_measurements():
    # PGM-II's likelihood and the line-of-sight proposal take RA/Dec through the same interface:
    # LineOfSight.from_measurement(pi/2 - ra, dec, ...) with the identity rotation has basis rows
    # (u, -e_ra, e_dec) on GCRS axes and the cross-track noise scale cos(dec) sigma_ra.
    from hpgm_ros.filters.los import LineOfSight
    from hpgm_ros.filters.pgm2 import angles_log_likelihood

    sensor = SENSORS["radec-astrometric"]
    x = _cislunar(1, seed=9)[0]
    z = sensor.predict(x, 0.0)
    meas = AnglesMeasurement(t_s=0.0, z=z, sigma_rad=1.5 * ARCSEC_RAD, kind="radec")
    near = x + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    off = x + np.array([5.0, -5.0, 5.0, 0.0, 0.0, 0.0])
    ll = angles_log_likelihood(np.stack([near, off]), meas, sensor)
    assert ll[0] > ll[1] + 1.0
    plain = AstrometricRaDecModel(model=MODEL, astrometric=False, light_time=False)
    los0 = LineOfSight.from_measurement(*plain.line_of_sight_args(meas.z, meas.sigma_rad, meas.t_s))
    np.testing.assert_allclose(los0.basis_eci[0], vector_from_radec(z), atol=1e-15)
    assert los0.basis_eci[1] @ np.array([-math.sin(z[0]), math.cos(z[0]), 0.0]) == pytest.approx(-1.0)
    # Astrometric: the line carries the known V_E retardation, so an object at rest in the GCRS
    # seen at z lies on it (to rounding) although z is ~20 arcsec off its geometric direction.
    rest = np.concatenate([x[:3], np.zeros(3)])[None]
    z_rest = sensor.predict(rest, 0.0)[0]
    los_rest = LineOfSight.from_measurement(*sensor.line_of_sight_args(z_rest, meas.sigma_rad, 0.0))
    theta = los_rest.to_theta(rest)[0]
    assert theta[0] > 3e5 and np.hypot(theta[1], theta[2]) < 1e-6 * theta[0]
    plain_rest = LineOfSight.from_measurement(*plain.line_of_sight_args(z_rest, meas.sigma_rad, 0.0))
    assert np.hypot(*plain_rest.to_theta(rest)[0, 1:3]) > 2.0  # km: the unsheared line misses it
    los = LineOfSight.from_measurement(*sensor.line_of_sight_args(meas.z, meas.sigma_rad, meas.t_s))
    # Cross-track noise: rho cos(dec) sigma_ra along e_ra, as the RA/Dec likelihood has it.
    np.testing.assert_allclose(los0.noise_var_km2(np.array([4e5]))[0],
                               (4e5 * 1.5 * ARCSEC_RAD) ** 2 * np.array([math.cos(z[1]) ** 2, 1.0]), rtol=1e-12)
    # The az/el model's arguments build the same line (through its ENU rotation) as PGM-II does today.
    azel = SENSORS["azel-iers"]
    z_ae = azel.predict(x, 0.0)
    los_ae = LineOfSight.from_measurement(*azel.line_of_sight_args(z_ae, meas.sigma_rad, 0.0))
    np.testing.assert_allclose(los_ae.basis_eci[0], azel.los_eci(z_ae, 0.0), atol=1e-14)
    np.testing.assert_allclose(los_ae.basis_eci[0], los.basis_eci[0], atol=2e-4)  # same object, <= ~25" apart


def test_light_time_solution_rejects_superluminal_and_is_exact_for_static_objects():
    tau, p, A = light_time_solution(np.array([3.0e5, 0.0, 0.0]), np.zeros(3))
    assert tau == pytest.approx(3.0e5 / SPEED_OF_LIGHT_KM_S, rel=1e-15)
    np.testing.assert_allclose(A, np.eye(3))
    with pytest.raises(ValueError):
        light_time_solution(np.array([1.0, 0.0, 0.0]), np.array([4e5, 0.0, 0.0]))


def test_pgm1_gate_and_crlb_information_take_radec():
    from hpgm_ros.analysis.crlb import fisher_information, measurement_information
    from hpgm_ros.filters.gating import innovation_test
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.filters.pgm1 import kalman_update_gaussian

    sensor = SENSORS["radec-astrometric"]
    rng = np.random.default_rng(21)
    truth = _cislunar(1, seed=13)[0]
    cov = np.diag([200.0**2] * 3 + [0.01**2] * 3)
    mean = truth + rng.multivariate_normal(np.zeros(6), cov)
    z = sensor.predict(truth, 0.0)
    meas = AnglesMeasurement(t_s=0.0, z=z, sigma_rad=1.5 * ARCSEC_RAD, kind="radec")
    u = vector_from_radec(z)

    def cross_track(x):
        d = x[:3] - truth[:3]
        return np.linalg.norm(d - (d @ u) * u)

    for variant in ("ekf", "ukf"):
        m_post, P_post, ll, nu, _ = kalman_update_gaussian(mean, cov, meas, sensor, variant=variant)
        assert np.isfinite(ll) and nu.shape == (2,)
        assert cross_track(m_post) < 0.05 * cross_track(mean)  # pulled onto the line of sight
        assert np.all(np.linalg.eigvalsh(P_post) > 0.0)
    mix = GaussianMixture(np.array([0.5, 0.5]), np.stack([mean, mean + np.array([3e4, 0, 0, 0, 0, 0])]),
                          np.stack([cov, cov]))
    gate = innovation_test(mix, 0.0, z, meas.sigma_rad, sensor)
    assert gate.best == 0 and gate.d2[0] < 30.0 and gate.d2[1] > 1e3
    t = np.array([0.0, 600.0, 1200.0])
    x = np.stack([truth + np.concatenate([truth[3:] * tk, np.zeros(3)]) for tk in t])
    info = measurement_information(x, t, sensor)
    assert info.shape == (3, 6, 6) and np.all(np.linalg.eigvalsh(info[:, :3, :3])[:, -1] > 0.0)
    M, _ = fisher_information(x, t, sensor, None, phi=np.broadcast_to(np.eye(6), (3, 6, 6)).copy())
    assert np.all(np.isfinite(M))
    np.testing.assert_allclose(sensor.retardation_velocity_km_s(0.0), MODEL.earth_velocity_bcrs(0.0))
    assert np.all(SENSORS["azel-iers"].retardation_velocity_km_s(np.zeros(2)) == 0.0)
