"""Filter metrics against closed forms: Gaussian entropy, NEES, HPD = chi-square CDF, ENU rotation."""
import math

import numpy as np
import pytest
from scipy.stats import chi2

from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, eci_to_enu_matrix
from hpgm_ros.filters import metrics
from hpgm_ros.filters.mixture import GaussianMixture

MODEL = FrameModel()


def _random_spd(rng, scales):
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    A = Q * np.asarray(scales)[None, :]
    return A @ A.T


def _one(mean, cov):
    return GaussianMixture(np.ones(1), np.asarray(mean, float)[None], np.asarray(cov, float)[None])


def test_entropy_single_gaussian_closed_form():
    rng = np.random.default_rng(1)
    scales = np.array([1e4, 2e3, 3e2, 5.0, 1.0, 0.1])   # variance ratio 1e-10, like a thin pencil
    P = _random_spd(rng, scales)
    h = metrics.entropy(_one(np.zeros(6), P))
    # log det P = sum log scales^2 exactly (orthogonal Q); cond(P) = 1e10 limits the agreement
    expected = 0.5 * (6 * math.log(2 * math.pi * math.e) + np.sum(np.log(scales**2)))
    assert h == pytest.approx(expected, abs=1e-5)


def test_entropy_monte_carlo_agrees_with_closed_form_for_duplicated_component():
    # two identical components = the same Gaussian: Eq. 28 must estimate its closed-form entropy
    rng = np.random.default_rng(2)
    P = _random_spd(rng, [3.0, 2.0, 1.0, 0.5, 0.2, 0.1])
    m = np.arange(6.0)
    mix = GaussianMixture(np.array([0.3, 0.7]), np.stack([m, m]), np.stack([P, P]))
    h_mc, se = mix.entropy_mc(np.random.default_rng(3), n=20000, return_stderr=True)
    h = metrics.entropy(mix, np.random.default_rng(3), n_samples=20000)
    assert h == pytest.approx(h_mc)
    assert abs(h - metrics.entropy(_one(m, P))) < 4 * se
    # well-separated equal components: H = H_gauss + log 2
    far = GaussianMixture(np.array([0.5, 0.5]), np.stack([m, m + 1e3]), np.stack([P, P]))
    h2 = metrics.entropy(far, np.random.default_rng(4), n_samples=20000)
    assert h2 == pytest.approx(metrics.entropy(_one(m, P)) + math.log(2.0), abs=0.05)


def test_entropy_needs_rng_for_mixtures():
    P = np.eye(6)
    mix = GaussianMixture(np.array([0.5, 0.5]), np.stack([np.zeros(6), np.ones(6)]), np.stack([P, P]))
    with pytest.raises(ValueError):
        metrics.entropy(mix)


def test_nees_known_offset_on_a_thin_pencil():
    # a 1e-5-thin pencil (eigenvalue ratio 1e-10): e = Q diag(sqrt lam) u has NEES |u|^2 exactly
    rng = np.random.default_rng(5)
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    lam = np.array([1e8, 1e6, 3.0, 1e1, 1e-2, 1e-1])
    P = (Q * lam) @ Q.T
    P = 0.5 * (P + P.T)
    u = np.array([1.0, -2.0, 0.5, 0.3, 1.5, -0.7])
    mean = np.array([3.8e5, 1e4, -2e4, 0.1, 1.0, -0.2])
    truth = mean + Q @ (np.sqrt(lam) * u)
    assert metrics.nees(_one(mean, P), truth) == pytest.approx(float(u @ u), rel=1e-5)
    assert metrics.nees(_one(mean, P), mean) == 0.0


def test_nees_uses_moment_matched_covariance():
    # two unit components at +-a on x: var x = 1 + a^2
    a = 3.0
    means = np.zeros((2, 6))
    means[0, 0], means[1, 0] = a, -a
    mix = GaussianMixture(np.array([0.5, 0.5]), means, np.stack([np.eye(6)] * 2))
    truth = np.zeros(6)
    truth[0] = 2.0
    assert metrics.nees(mix, truth) == pytest.approx(4.0 / (1 + a * a))
    np.testing.assert_allclose(metrics.std_inertial(mix), [math.sqrt(1 + a * a), 1, 1, 1, 1, 1])


def test_truth_hpd_zero_at_mean_and_chi2_cdf_elsewhere():
    rng = np.random.default_rng(6)
    P = _random_spd(rng, [1e4, 1e3, 1e2, 1.0, 0.1, 0.01])
    m = np.array([1e5, -2e4, 3e3, 0.5, -0.1, 0.02])
    g = _one(m, P)
    assert metrics.truth_hpd(g, m, np.random.default_rng(7), n_samples=5000) == 0.0
    L = np.linalg.cholesky(P)
    n = 20000
    for r2 in (2.0, 6.0, 12.0):
        u = rng.standard_normal(6)
        x = m + L @ (u / np.linalg.norm(u) * math.sqrt(r2))
        p = chi2.cdf(r2, 6)
        # one Gaussian: the exact level; the same Gaussian as two components: the Monte Carlo one
        assert metrics.truth_hpd(g, x, np.random.default_rng(8), n_samples=n) == pytest.approx(p, abs=1e-5)
        two = GaussianMixture(np.array([0.5, 0.5]), np.stack([m, m]), np.stack([P, P]))
        hpd = metrics.truth_hpd(two, x, np.random.default_rng(8), n_samples=n)
        assert abs(hpd - p) < 4 * math.sqrt(p * (1 - p) / n)
    far = m + L @ np.full(6, 10.0)
    assert metrics.truth_hpd(g, far, np.random.default_rng(9), n_samples=n) == 1.0


def test_truth_hpd_is_uniform_for_a_consistent_bimodal_posterior():
    # truths drawn from the mixture itself give HPD levels ~ U[0, 1]
    rng = np.random.default_rng(10)
    P = np.diag([4.0, 1.0, 1.0, 0.1, 0.1, 0.1])
    means = np.zeros((2, 6))
    means[1, 0] = 10.0
    mix = GaussianMixture(np.array([0.3, 0.7]), means, np.stack([P, P]))
    truths = mix.sample(400, rng)
    samples = mix.sample(4000, rng)
    levels = np.array([metrics.truth_hpd(mix, x, samples=samples) for x in truths])
    from scipy.stats import kstest
    assert kstest(levels, "uniform").pvalue > 1e-3


def test_enu_rotation_preserves_traces_and_matches_sample_rotation():
    rng = np.random.default_rng(11)
    P = _random_spd(rng, [2e5, 5e4, 1e3, 40.0, 5.0, 0.3])
    m = np.array([3e5, 1e5, -5e4, 0.3, 0.8, -0.1])
    g = _one(m, P)
    t_s = 3.0e4
    sd_enu = metrics.std_enu(g, COLLEGE_STATION, t_s, MODEL)
    sd_eci = metrics.std_inertial(g)
    assert np.sum(sd_enu[:3] ** 2) == pytest.approx(np.sum(sd_eci[:3] ** 2), rel=1e-12)
    assert np.sum(sd_enu[3:] ** 2) == pytest.approx(np.sum(sd_eci[3:] ** 2), rel=1e-12)
    # independent check: rotate samples with the ECI->ENU matrix and take their spread
    C = eci_to_enu_matrix(COLLEGE_STATION, t_s, MODEL)
    X = g.sample(40000, np.random.default_rng(12))
    Y = np.concatenate([X[:, :3] @ C.T, X[:, 3:] @ C.T], axis=1)
    np.testing.assert_allclose(Y.std(axis=0), sd_enu, rtol=0.02)
    T = metrics.enu_rotation_6(COLLEGE_STATION, t_s, MODEL)
    np.testing.assert_allclose(T @ T.T, np.eye(6), atol=1e-12)


def test_step_metrics_keys_and_determinism():
    rng = np.random.default_rng(13)
    P = _random_spd(rng, [1e3, 1e2, 1e1, 1.0, 0.1, 0.01])
    means = np.array([[4e5, 0, 0, 0, 1, 0], [4.001e5, 10, 0, 0, 1, 0]], float)
    mix = GaussianMixture(np.array([0.4, 0.6]), means, np.stack([P, P]))
    truth = means[0] + 1.0
    m = metrics.step_metrics(mix, 1e4, COLLEGE_STATION, MODEL, np.random.default_rng(14), truth, n_samples=2000)
    a = m.as_json()
    b = metrics.step_metrics(mix, 1e4, COLLEGE_STATION, MODEL, np.random.default_rng(14), truth, n_samples=2000).as_json()
    assert a == b
    assert set(a) >= {"n_components", "entropy", "std_inertial", "std_enu", "nees", "truth_hpd"}
    assert a["n_components"] == 2 and a["entropy_method"] == "monte-carlo"
    assert len(a["std_enu"]) == 6 and all(isinstance(v, float) for v in a["std_enu"])
    assert 0.0 <= a["truth_hpd"] <= 1.0
    assert a["nees"] == pytest.approx(metrics.nees(mix, truth))
    c = metrics.step_metrics(mix, 1e4, COLLEGE_STATION, MODEL, np.random.default_rng(14), None, n_samples=2000)
    assert np.isnan(c.nees) and np.isnan(c.truth_hpd) and c.entropy == m.entropy
    cj = c.as_json()
    assert cj["nees"] is None and cj["truth_hpd"] is None and cj["error_enu"] is None and cj["entropy"] == a["entropy"]
    # the arrays are what the JSON lists hold
    assert m.std_enu.shape == (6,) and a["std_enu"] == [float(v) for v in m.std_enu]


def test_consistency_gate_and_validation():
    assert metrics.NEES_999_6DOF == pytest.approx(22.458, abs=1e-3)
    assert metrics.is_consistent(22.45, 0.999) and not metrics.is_consistent(22.47, 0.5)
    assert not metrics.is_consistent(1.0, 0.9995) and not metrics.is_consistent(None, None)
    g = _one(np.zeros(6), np.eye(6))
    with pytest.raises(ValueError):
        metrics.nees(g, np.zeros(5))
    with pytest.raises(ValueError):
        metrics.truth_hpd(g, np.zeros(6), rng=np.random.RandomState(0))
    with pytest.raises(ValueError):
        metrics.std_inertial(np.eye(6))
    assert metrics.n_components(None) == 0 and metrics.n_components(g) == 1


def test_earth_fixed_topocentric_jacobian_matches_the_frames_transform_and_a_derivative():
    """J x = [C r; C (v - w x r)]: against frames.eci_to_ecef (then the site's ENU rows) and against
    the time derivative of the topocentric ENU position (central difference, the site fixed)."""
    from hpgm_ros.astro.frames import eci_to_ecef, enu_matrix, site_state_eci

    rng = np.random.default_rng(21)
    t = 5000.0
    x = np.concatenate([rng.normal(size=3) * 3e5, rng.normal(size=3)])
    J = metrics.enu_fixed_jacobian_6(COLLEGE_STATION, t, MODEL)
    fixed = eci_to_ecef(x, t, MODEL)
    E = enu_matrix(COLLEGE_STATION)
    assert np.allclose(J @ x, np.concatenate([E @ fixed[:3], E @ fixed[3:]]), rtol=1e-12, atol=1e-9)

    def topo(dt):   # ENU position of the target (moving inertially) relative to the site
        r = x[:3] + x[3:] * dt
        return eci_to_enu_matrix(COLLEGE_STATION, t + dt, MODEL) @ (r - site_state_eci(COLLEGE_STATION, t + dt, MODEL)[:3])

    h = 1.0
    assert np.allclose((J @ x)[3:], (topo(h) - topo(-h)) / (2 * h), rtol=1e-6, atol=1e-9)
    # position block as std_enu; velocity picks up the Earth's rotation
    P = _random_spd(rng, [1e3, 1e2, 1e1, 1.0, 0.1, 0.01])
    mix = GaussianMixture(np.array([1.0]), x[None], P[None])
    m = metrics.step_metrics(mix, t, COLLEGE_STATION, MODEL, np.random.default_rng(3), None, n_samples=100)
    assert np.allclose(m.std_enu_fixed[:3], m.std_enu[:3])
    assert np.allclose(m.std_enu_fixed, np.sqrt(np.diag(J @ P @ J.T)))
