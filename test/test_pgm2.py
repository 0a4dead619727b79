"""PGM-II update: LOS proposal, MCMC, evidence estimators, against closed forms and brute force."""
import math

import numpy as np
import pytest
from scipy.special import logsumexp

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.mcmc import effective_sample_size, run_chains
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import kalman_update_gaussian
from hpgm_ros.filters.pgm2 import PGM2Config, angles_log_likelihood, pgm2_update, sample_component_posterior
from hpgm_ros.filters.priors import PAPER_PRIOR, UniformCharacteristics
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

SENSOR = AzElModel()
T_S = 3600.0
TRUTH = np.array([300000.0, -150000.0, -50000.0, 0.5, 0.8, -0.2])
SIG = np.array([1.5, 1.5]) * ARCSEC_RAD


def _meas(x=TRUTH, t=T_S):
    return AnglesMeasurement(t, SENSOR.predict(x, t), SIG)


def _small_prior(rng, scale=1.0):
    """A prior small enough that the angles update is linear to high accuracy (EKF = exact)."""
    mean = TRUTH + np.array([30, -20, 10, 0.001, -0.002, 0.001]) * scale
    A = rng.standard_normal((6, 6)) * 0.3 + np.eye(6)
    D = np.diag([40, 30, 20, 0.01, 0.01, 0.01]) * scale
    return mean, D @ A @ A.T @ D


def test_box_posterior_is_the_pencil_with_exact_evidence():
    rng = np.random.default_rng(1)
    meas = _meas()
    post = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 20000, rng)
    assert post.acceptance_rate > 0.99
    assert post.ess > 10000
    r = SENSOR.residual(meas.z, SENSOR.predict(post.samples, T_S)) / SIG
    # residuals are N(0, 1) per axis (20000 draws: sd of the sd estimate ~ 0.005)
    assert np.all(np.abs(r.std(axis=0) - 1.0) < 0.03)
    assert np.all(np.abs(r.mean(axis=0)) < 0.03)
    assert PAPER_PRIOR.contains(post.samples).all()
    # evidence in closed form: rho_max^3/3 cos(el) / V_position (velocity integrates out)
    assert abs(post.log_l_is - post.log_l_grid) < 1e-3
    # range density ~ rho^2 on [0, rho_max]: the median is rho_max / 2^(1/3)
    rho = np.linalg.norm(post.samples[:, :3] - SENSOR.site_eci(T_S), axis=1)
    assert abs(np.median(rho) / rho.max() - 0.5 ** (1 / 3)) < 0.01


def test_gaussian_component_matches_kalman_in_the_linear_regime():
    rng = np.random.default_rng(2)
    mean, cov = _small_prior(rng)
    meas = _meas()
    post = sample_component_posterior((mean, cov), meas, SENSOR, 20000, rng)
    m, P, log_l, _, _ = kalman_update_gaussian(mean, cov, meas, SENSOR, "ekf")
    sd = np.sqrt(np.diag(P))
    n_eff = post.ess
    assert post.acceptance_rate > 0.99
    # mean within 4 Monte Carlo standard errors, sds within 3 %
    assert np.all(np.abs(post.samples.mean(axis=0) - m) < 4 * sd / math.sqrt(n_eff))
    assert np.all(np.abs(post.samples.std(axis=0) / sd - 1.0) < 0.03)
    # evidence: IS estimate within 0.01 nats of the Kalman evidence
    assert abs(post.log_l_is - log_l) < 0.01


def test_is_evidence_beats_harmonic_mean_against_brute_force():
    rng = np.random.default_rng(3)
    mean, cov = _small_prior(rng)
    meas = _meas()
    L = np.linalg.cholesky(cov)
    xs = mean + rng.standard_normal((1_000_000, 6)) @ L.T
    ll = angles_log_likelihood(xs, meas, SENSOR)
    brute = logsumexp(ll) - math.log(xs.shape[0])
    post = sample_component_posterior((mean, cov), meas, SENSOR, 5000, rng)
    err_is = abs(post.log_l_is - brute)
    err_h = abs(post.log_l_harmonic - brute)
    assert err_is < 0.02
    assert err_is < err_h


def test_two_component_weights_match_the_evidence_ratio():
    rng = np.random.default_rng(4)
    m1, P1 = _small_prior(rng)
    m2 = m1 + np.array([60.0, 40.0, -30.0, 0, 0, 0])
    prior = GaussianMixture.from_components([0.3, 0.7], np.stack([m1, m2]), np.stack([P1, P1]))
    meas = _meas()
    res = pgm2_update(prior, meas, SENSOR, 4000, rng, PGM2Config(components_per_ensemble=1))
    l = [kalman_update_gaussian(m, P1, meas, SENSOR, "ekf")[2] for m in (m1, m2)]
    expect = np.log(np.array([0.3, 0.7])) + np.array(l)
    expect -= logsumexp(expect)
    assert np.allclose(res.ensemble_log_weights, expect, atol=0.02)
    assert res.particles.shape == (4000, 6)


def test_indicator_fraction_and_either_order_agree():
    rng = np.random.default_rng(5)
    meas = _meas()
    rho_true = float(np.linalg.norm(TRUTH[:3] - SENSOR.site_eci(T_S)))
    bounds = UniformCharacteristics({"range": (rho_true - 100000.0, rho_true + 100000.0)})
    ind = lambda x: bounds.indicator(x, T_S, SENSOR.site, SENSOR.model)  # noqa: E731
    after = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 20000, rng, indicator=ind, order="after")
    # closed form for the box: fraction of a rho^2 law on [0, rho_max] inside [a, b]
    free = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 20000, rng)
    rho = np.linalg.norm(free.samples[:, :3] - SENSOR.site_eci(T_S), axis=1)
    rho_max = rho.max()
    a, b = rho_true - 100000.0, min(rho_true + 100000.0, rho_max)
    frac = (b**3 - a**3) / rho_max**3
    assert abs(math.exp(after.log_l_indicator) - frac) < 0.01
    assert np.all(ind(after.samples))
    before = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 20000, rng, indicator=ind, order="before")
    assert abs(after.log_l("is") - before.log_l("is")) < 0.05


def test_same_seed_same_result():
    meas = _meas()
    a = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 1000, np.random.default_rng(7))
    b = sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 1000, np.random.default_rng(7))
    assert np.array_equal(a.samples, b.samples)


def test_random_walk_chains_sample_a_truncated_gaussian_in_1d():
    """Uniform prior on [0, 1] times N(0.8, 0.2^2): the generic chains reproduce the truncated normal."""
    from scipy.stats import truncnorm

    rng = np.random.default_rng(8)
    mu, s = 0.8, 0.2

    def log_target(x):
        inside = (x[:, 0] >= 0) & (x[:, 0] <= 1)
        return np.where(inside, -0.5 * ((x[:, 0] - mu) / s) ** 2, -np.inf)

    def propose(n, r):
        return r.random((n, 1)), np.zeros(n)

    res = run_chains(log_target, propose, lambda x: np.zeros(x.shape[0]), n_chains=200, n_keep=40000, rng=rng,
                     burn_in=50, thin=1, rw_fraction=0.8, rw_cov=np.eye(1) * 0.04)
    ref = truncnorm((0 - mu) / s, (1 - mu) / s, loc=mu, scale=s)
    assert abs(res.samples.mean() - ref.mean()) < 0.01
    assert abs(res.samples.std() - ref.std()) < 0.01
    assert 0.10 <= res.acceptance_random_walk <= 0.60
    assert 1000 < res.ess < 40000


def test_ess_of_independent_and_correlated_chains():
    rng = np.random.default_rng(9)
    iid = rng.standard_normal((50, 200, 2))
    assert 0.7 * 10000 < effective_sample_size(iid) <= 10000
    ar = np.zeros((50, 200))
    e = rng.standard_normal((50, 200))
    for t in range(1, 200):
        ar[:, t] = 0.9 * ar[:, t - 1] + e[:, t]
    # AR(1) with phi = 0.9: tau = (1 + phi) / (1 - phi) = 19
    assert 10000 / 40 < effective_sample_size(ar) < 10000 / 10


def test_wide_prior_conditional_is_stable_at_small_range():
    """A 5e5 km / 100 km/s correlated prior: the conditional factor stays positive definite at tiny rho."""
    from hpgm_ros.filters.los import _GaussianLineModel
    from hpgm_ros.filters.pgm2 import line_of_sight

    rng = np.random.default_rng(13)
    A = rng.standard_normal((6, 6)) * 0.5 + np.eye(6)
    D = np.diag([5e5, 5e5, 5e5, 100.0, 100.0, 100.0])
    cov = D @ A @ A.T @ D / np.mean(np.diag(A @ A.T))
    los = line_of_sight(_meas(), SENSOR)
    model = _GaussianLineModel.from_prior(TRUTH, cov, los)
    rho = np.geomspace(1.0, 2e6, 400)
    mean, chol = model.conditional_posterior(rho, los)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(chol))
    diag = np.einsum("nii->ni", chol)
    assert np.all(diag > 0)
    # the cross-track posterior variance never exceeds the noise variance D(rho) nor the prior's
    var_xi = np.einsum("nij,nij->ni", chol[:, :2, :2], chol[:, :2, :2])
    assert np.all(var_xi <= los.noise_var_km2(rho) * (1 + 1e-9))


def test_zero_weight_component_never_takes_the_weight():
    rng = np.random.default_rng(14)
    m1, P = _small_prior(rng)
    m2 = m1 + np.array([3000.0, 0, 0, 0, 0, 0])
    prior = GaussianMixture.from_components([1.0, 0.0], np.stack([m1, m2]), np.stack([P, P]))
    res = pgm2_update(prior, _meas(), SENSOR, 2000, rng, PGM2Config(components_per_ensemble=1))
    assert res.ensemble_log_weights.shape == (1,)
    assert np.allclose(res.posterior.weights.sum(), 1.0)


def test_zenith_measurement_is_refused_with_a_clear_error():
    meas = AnglesMeasurement(T_S, np.array([0.3, np.pi / 2 - 1e-7]), SIG)
    with pytest.raises(ValueError, match="zenith"):
        sample_component_posterior(PAPER_PRIOR, meas, SENSOR, 100, np.random.default_rng(0))


def test_measurement_sigma_shape_is_checked():
    with pytest.raises(ValueError, match="sigma"):
        AnglesMeasurement(0.0, np.array([0.1, 0.2]), np.ones(3) * SIG[0])
