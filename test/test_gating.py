"""Innovation gate (hpgm_ros.filters.gating) and its use in Filter.update: other objects refused, truth accepted."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.gating import gate_threshold, innovation_test, predicted_measurements
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.metrics import NEES_999_6DOF
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement

GATE_P = 0.9999


# ``nrho`` (scenario, sensor) and ``tracked`` (filter, estimate after 3 gated updates): test/conftest.py


def _meas(t_s, az, el, sigma=1.5 * ARCSEC_RAD):
    return AnglesMeasurement(t_s, np.array([az, el]), np.array([sigma, sigma]))


def _nees(st, truth):
    m, P = st.mixture.moment_match()
    e = m - truth
    return float(e @ np.linalg.solve(P, e))


def test_threshold_is_the_chi2_2dof_quantile():
    for p in (0.9, 0.99, 0.9999, 0.999999):
        assert gate_threshold(p) == pytest.approx(chi2.ppf(p, 2), rel=1e-9)
    assert gate_threshold(GATE_P) == pytest.approx(18.4207, abs=1e-4)
    for bad in (0.0, 1.0, -0.1, math.nan):
        with pytest.raises(ValueError):
            gate_threshold(bad)
    with pytest.raises(ValueError, match="gate_probability"):
        FilterConfig(gate_probability=1.0)


def test_d2_linearised_and_from_particles_match_hand_computation(nrho):
    sc, sensor = nrho
    t = sc.observations[3].t_s
    x = sc.truth_eci(t)
    rng = np.random.default_rng(0)
    P = np.diag([50.0**2, 80.0**2, 30.0**2, 1e-4, 1e-4, 1e-4])
    mix = GaussianMixture.from_components([1.0], x[None], P[None])
    z = sensor.predict(x, t) + np.array([2e-5, -1e-5])
    sig = np.array([1.5, 1.5]) * ARCSEC_RAD
    R = np.diag(sig**2)
    # linearised at the mean
    H = sensor.jacobian(x, t)
    S = H @ P @ H.T + R
    nu = sensor.residual(z, sensor.predict(x, t))
    want = float(nu @ np.linalg.solve(S, nu))
    got = innovation_test(mix, t, z, sig, sensor)
    assert got.d2[0] == pytest.approx(want, rel=1e-9)
    # from particles: the sample moments of h(X)
    X = x + rng.standard_normal((4000, 6)) @ np.linalg.cholesky(P).T
    Z = sensor.predict(X, t)
    Szz = np.cov(Z.T) + R
    nu_p = sensor.residual(z, Z.mean(axis=0))
    want_p = float(nu_p @ np.linalg.solve(Szz, nu_p))
    got_p = innovation_test(mix, t, z, sig, sensor, X, np.zeros(4000, dtype=int))
    assert got_p.d2[0] == pytest.approx(want_p, rel=1e-9)
    assert got_p.d2[0] == pytest.approx(want, rel=0.1)  # near-linear over 100 km: both agree


def test_azimuth_innovation_is_wrapped(nrho):
    """A measured azimuth one full turn away (z_hat + 2e-5 - 2 pi) is 2e-5 rad from the prediction."""
    sc, sensor = nrho
    t = sc.observations[0].t_s
    x = sc.truth_eci(t)
    mix = GaussianMixture.from_components([1.0], x[None], np.diag([1.0, 1, 1, 1e-6, 1e-6, 1e-6])[None])
    sig = np.array([1e-5, 1e-5])
    z_hat, S = predicted_measurements(mix, t, sig, sensor)
    np.testing.assert_allclose(z_hat[0], sensor.predict(x, t), atol=1e-12)
    near = innovation_test(mix, t, z_hat[0] + np.array([2e-5, 0.0]), sig, sensor).d2[0]
    turned = innovation_test(mix, t, z_hat[0] + np.array([2e-5 - 2 * math.pi, 0.0]), sig, sensor).d2[0]
    assert turned == pytest.approx(near, rel=1e-6) and 1.0 < near < 10.0  # (2e-5)^2 / (1e-5)^2 ~ 4


def test_mixture_gate_takes_the_closest_component(nrho):
    sc, sensor = nrho
    t = sc.observations[3].t_s
    x = sc.truth_eci(t)
    far = x + np.array([2e4, -3e4, 1e4, 0, 0, 0])
    P = np.diag([10.0, 10.0, 10.0, 1e-6, 1e-6, 1e-6])
    mix = GaussianMixture.from_components([0.9, 0.1], np.stack([far, x]), np.stack([P, P]))
    res = innovation_test(mix, t, sensor.predict(x, t), np.array([1.5, 1.5]) * ARCSEC_RAD, sensor)
    assert res.best == 1 and res.d2[1] < 1e-6 and res.d2[0] > 1e6
    assert res.passes(gate_threshold(GATE_P))


def test_other_object_is_gated_and_the_state_is_identical(nrho, tracked):
    sc, sensor = nrho
    f, st = tracked
    o = sc.observations[3]
    thr = gate_threshold(GATE_P)
    butterfly = build_scenario("butterfly", seed=1)
    z_b = sensor.predict(butterfly.truth_eci(o.t_s), o.t_s)
    z_b[0] %= 2 * math.pi
    cases = {"az + 1 deg": (o.az_rad + math.radians(1.0), o.el_rad),
             "el - 1 deg": (o.az_rad, o.el_rad - math.radians(1.0)),
             "butterfly at the same epoch": tuple(z_b)}
    particles_before = st.particles.copy()
    for name, (az, el) in cases.items():
        new, info = f.update(st, _meas(o.t_s, az % (2 * math.pi), el), np.random.default_rng(1))
        assert info.gated, f"{name}: d2 {info.gate_d2}"
        assert info.gate_d2 > thr
        assert new is st, name  # nothing propagated is committed
    assert np.array_equal(st.particles, particles_before) and st.t_s == sc.observations[2].t_s


def test_true_observation_passes_from_the_same_state(nrho, tracked):
    sc, sensor = nrho
    f, st = tracked
    o = sc.observations[3]
    new, info = f.update(st, o, np.random.default_rng(1))
    assert not info.gated and info.gate_d2 < gate_threshold(GATE_P)
    assert new.t_s == o.t_s and new.n_updates == st.n_updates + 1


def test_without_the_gate_the_other_object_is_fused(nrho, tracked):
    """Why the gate exists: with gate_probability 0 a 1-deg-off observation corrupts the estimate."""
    sc, sensor = nrho
    _, st = tracked
    f0 = Filter(FilterConfig(method="hpgm", n_particles=2000, gate_probability=0.0), sensor)
    o = sc.observations[3]
    new, info = f0.update(st, _meas(o.t_s, o.az_rad, o.el_rad - math.radians(1.0)), np.random.default_rng(1))
    assert not info.gated and info.gate_d2 > gate_threshold(GATE_P)  # d2 is reported even with the gate off
    good, _ = f0.update(st, o, np.random.default_rng(1))
    assert _nees(new, sc.truth_eci(o.t_s)) > 100.0 * max(_nees(good, sc.truth_eci(o.t_s)), NEES_999_6DOF)


def test_no_false_alarm_over_the_nrho_pass(nrho):
    """Every true observation of the NRHO pass passes the default gate (seeded; 10-seed figures in NODES.md)."""
    sc, sensor = nrho
    f = Filter(FilterConfig(method="hpgm", n_particles=2000, gate_probability=GATE_P), sensor)
    st, rng = f.initial_state(), np.random.default_rng(11)
    d2 = []
    for o in sc.observations:
        st, info = f.update(st, o, rng)
        assert not info.gated, f"true observation {info.index} gated, d2 = {info.gate_d2:.2f}"
        if info.gate_d2 is not None:
            d2.append(info.gate_d2)
    assert len(d2) == len(sc.observations) - 2  # every PGM-I update was tested
    assert st.n_updates == len(sc.observations)
    assert np.median(d2) < chi2.ppf(0.9, 2)  # not a gate that passes everything because d2 is ~0


def test_ukf_stage_is_gated(nrho):
    sc, sensor = nrho
    f = Filter(FilterConfig(method="pgm2-ukf", n_particles=1500, gate_probability=GATE_P), sensor)
    st, rng = f.initial_state(), np.random.default_rng(4)
    for o in sc.observations[:2]:
        st, _ = f.update(st, o, rng)
    o = sc.observations[2]
    new, info = f.update(st, _meas(o.t_s, o.az_rad + math.radians(2.0), o.el_rad), rng)
    assert info.stage == "ukf" and info.gated and new is st
    new, info = f.update(st, o, rng)
    assert info.stage == "ukf" and not info.gated and new.t_s == o.t_s


def test_clustered_prior_components_each_get_a_prediction(nrho, tracked):
    """predicted_measurements uses the particles of each component (labels), one (z_hat, S) per component."""
    sc, sensor = nrho
    _, st = tracked
    cr = cluster_particles(st.particles, np.random.default_rng(0), n_components=3, min_points=20)
    t = st.t_s
    z_hat, S = predicted_measurements(cr.mixture, t, np.array([1.5, 1.5]) * ARCSEC_RAD, sensor, st.particles,
                                      cr.labels)
    assert z_hat.shape == (cr.mixture.n_components, 2) and S.shape == (cr.mixture.n_components, 2, 2)
    assert np.all(np.linalg.eigvalsh(S) > 0)
