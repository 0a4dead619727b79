"""PGM-I update variants against the Kalman closed form in the linear regime."""
import numpy as np
import pytest
from scipy.special import logsumexp

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import kalman_update_gaussian, pgm1_update
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

SENSOR = AzElModel()
T_S = 7200.0
TRUTH = np.array([-250000.0, 200000.0, 90000.0, -0.4, 0.6, 0.1])
SIG = np.array([1.5, 1.5]) * ARCSEC_RAD


def _prior(rng):
    mean = TRUTH + np.array([25.0, -15.0, 10.0, 0.002, -0.001, 0.001])
    A = rng.standard_normal((6, 6)) * 0.3 + np.eye(6)
    D = np.diag([30.0, 25.0, 20.0, 0.01, 0.01, 0.01])
    return mean, D @ A @ A.T @ D


def _meas():
    return AnglesMeasurement(T_S, SENSOR.predict(TRUTH, T_S), SIG)


@pytest.mark.parametrize("variant", ["ukf", "enkf"])
def test_variants_match_the_kalman_update_when_linear(variant):
    rng = np.random.default_rng(11)
    mean, cov = _prior(rng)
    meas = _meas()
    m_ref, P_ref, l_ref, _, _ = kalman_update_gaussian(mean, cov, meas, SENSOR, "ekf")
    parts = None
    if variant == "enkf":
        n = 200_000
        parts = mean + rng.standard_normal((n, 6)) @ np.linalg.cholesky(cov).T
        # the EnKF uses the particles' own mean/cov; feed it their sample moments
        mean, cov = parts.mean(axis=0), np.cov(parts, rowvar=False)
        m_ref, P_ref, l_ref, _, _ = kalman_update_gaussian(mean, cov, meas, SENSOR, "ekf")
    m, P, l, nu, S = kalman_update_gaussian(mean, cov, meas, SENSOR, variant, parts)
    sd = np.sqrt(np.diag(P_ref))
    assert np.all(np.abs(m - m_ref) < 0.02 * sd)
    assert np.allclose(np.sqrt(np.diag(P)), sd, rtol=0.02)
    assert abs(l - l_ref) < 0.02


def test_azimuth_wraps_across_north():
    # a target due North: azimuths near 0 and 2 pi must not average to pi
    site = SENSOR.site_eci(0.0)
    north = SENSOR.eci_from_range_azel(4.0e5, np.array([1e-7, 0.3]), 0.0)
    x = np.concatenate([north, [0.0, 0.0, 0.0]])
    z = SENSOR.predict(x + np.array([0, 0, 0, 0, 0, 0]), 0.0)
    rng = np.random.default_rng(2)
    parts = x + rng.standard_normal((5000, 6)) * np.array([20, 20, 20, 0.01, 0.01, 0.01])
    meas = AnglesMeasurement(0.0, np.array([2 * np.pi - 1e-7, z[1]]), SIG)
    m, P, l, nu, S = kalman_update_gaussian(x, np.cov(parts, rowvar=False), meas, SENSOR, "enkf", parts)
    assert abs(nu[0]) < 1e-3
    assert np.isfinite(l)
    assert np.linalg.norm(m[:3] - site) > 3e5


def test_mixture_weights_follow_the_evidence():
    rng = np.random.default_rng(12)
    m1, P = _prior(rng)
    m2 = m1 + np.array([80.0, 0.0, -40.0, 0.0, 0.0, 0.0])
    prior = GaussianMixture.from_components([0.5, 0.5], np.stack([m1, m2]), np.stack([P, P]))
    meas = _meas()
    post, log_l = pgm1_update(prior, meas, SENSOR, variant="ekf")
    ref = np.array([kalman_update_gaussian(m, P, meas, SENSOR, "ekf")[2] for m in (m1, m2)])
    assert np.allclose(log_l, ref)
    w = np.exp(ref - logsumexp(ref))
    assert np.allclose(post.weights, w)


def test_unknown_variant_is_refused():
    rng = np.random.default_rng(0)
    mean, cov = _prior(rng)
    prior = GaussianMixture.from_components([1.0], mean[None], cov[None])
    with pytest.raises(ValueError, match="variant"):
        pgm1_update(prior, _meas(), SENSOR, variant="magic")


def test_enkf_and_gate_use_the_predicted_angles_they_are_given():
    """The PGM-I stage computes h of every particle once and hands it to the gate, the EnKF and the
    linearity check (``particle_z``): the same rows give the same update as computing h per
    component, and the given angles are really the ones used (shifted ones move the update)."""
    from hpgm_ros.filters.gating import innovation_test
    from hpgm_ros.filters.pgm1 import linearization_error

    rng = np.random.default_rng(5)
    m1, P = _prior(rng)
    m2 = m1 + np.array([80.0, 0.0, -40.0, 0.0, 0.0, 0.0])
    prior = GaussianMixture.from_components([0.6, 0.4], np.stack([m1, m2]), np.stack([P, P]))
    parts, labels = prior.sample(4000, rng, return_labels=True)
    meas = _meas()
    z = SENSOR.predict(parts, meas.t_s)
    kw = dict(variant="enkf", particles=parts, labels=labels)
    post, log_l = pgm1_update(prior, meas, SENSOR, **kw)
    post_z, log_l_z = pgm1_update(prior, meas, SENSOR, **kw, particle_z=z)
    assert np.allclose(post_z.means, post.means, rtol=1e-12, atol=0) and np.allclose(log_l_z, log_l, rtol=1e-12)
    g = innovation_test(prior, meas.t_s, meas.z, meas.sigma_rad, SENSOR, parts, labels)
    g_z = innovation_test(prior, meas.t_s, meas.z, meas.sigma_rad, SENSOR, parts, labels, particle_z=z)
    assert np.allclose(g_z.d2, g.d2, rtol=1e-12)
    lin = linearization_error(prior, parts, labels, meas, SENSOR)
    assert np.allclose(linearization_error(prior, parts, labels, meas, SENSOR, particle_z=z), lin, rtol=1e-12)
    shifted = z + np.array([0.0, 5.0 * SIG[1]])      # every particle 5 sigma higher in elevation
    assert not np.allclose(pgm1_update(prior, meas, SENSOR, **kw, particle_z=shifted)[0].means, post.means,
                           rtol=0, atol=1.0)
    assert not np.allclose(innovation_test(prior, meas.t_s, meas.z, meas.sigma_rad, SENSOR, parts, labels,
                                           particle_z=shifted).d2, g.d2, rtol=0.1)
