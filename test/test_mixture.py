"""Gaussian mixtures: closed forms, Monte Carlo error bounds, pencil-shaped covariances."""
import json
import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from hpgm_ros.filters import mixture as mx
from hpgm_ros.filters.mixture import (
    GaussianMixture,
    gaussian_entropy,
    gaussian_logpdf,
    regularize_covariance,
    weighted_mean_cov,
)


def _spd(rng, d, scale=1.0):
    A = rng.standard_normal((d, d))
    return scale * (A @ A.T + d * np.eye(d))


def _mixture(rng, K=3, d=6):
    w = rng.uniform(0.2, 1.0, K)
    return GaussianMixture.from_components(
        w, rng.normal(0, 5, (K, d)), np.stack([_spd(rng, d) for _ in range(K)]))


def _pencil():
    """Exactly representable 6-D pencil: eigenvalues 1e12 (one) and O(1) km^2, known vectors.

    U = permuted blockdiag(H4 / 2, I2) (H4 a Hadamard matrix) is orthogonal with entries in
    {0, +-1/2, 1}, so P = U diag(lam) U^T is exact in binary and its eigensystem is (U, lam).
    """
    H = np.array([[1, 1, 1, 1], [1, -1, 1, -1], [1, 1, -1, -1], [1, -1, -1, 1]]) / 2.0
    U = np.eye(6)
    U[:4, :4] = H
    U = U[[0, 4, 1, 2, 5, 3]]
    lam = np.array([1e12, 1.0, 4.0, 9.0, 2.0, 3.0])
    P = (U * lam) @ U.T
    assert np.array_equal(P, P.T)
    return U, lam, P


# ---------------------------------------------------------------------------- densities
def test_single_component_logpdf_matches_scipy():
    rng = np.random.default_rng(1)
    P, mu = _spd(rng, 6), rng.normal(size=6)
    gm = GaussianMixture(np.ones(1), mu[None], P[None])
    x = mu + rng.normal(0, 3, (500, 6))
    ref = multivariate_normal(mu, P).logpdf(x)
    np.testing.assert_allclose(gm.logpdf(x), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gm.component_logpdf(x)[:, 0], ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gaussian_logpdf(x, mu, gm.chol[0]), ref, rtol=1e-12, atol=1e-12)
    assert gm.logpdf(x[0]) == pytest.approx(ref[0], rel=1e-12)
    assert gm.log_dets[0] == pytest.approx(np.linalg.slogdet(P)[1], rel=1e-13)


def test_two_component_1d_logpdf_is_log_of_sum():
    w, m, v = np.array([0.3, 0.7]), np.array([-1.0, 2.0]), np.array([0.5, 2.0])
    gm = GaussianMixture(w, m[:, None], v[:, None, None])
    x = np.linspace(-6.0, 8.0, 57)
    hand = np.log(w[0] * np.exp(-(x - m[0]) ** 2 / (2 * v[0])) / np.sqrt(2 * np.pi * v[0])
                  + w[1] * np.exp(-(x - m[1]) ** 2 / (2 * v[1])) / np.sqrt(2 * np.pi * v[1]))
    np.testing.assert_allclose(gm.logpdf(x[:, None]), hand, rtol=1e-13, atol=1e-13)
    # Far tail where the direct sum underflows: log-domain terms added by hand.
    xf = np.array([[-60.0], [90.0]])
    terms = np.log(w) + norm.logpdf(xf, m, np.sqrt(v))
    np.testing.assert_allclose(gm.logpdf(xf), np.logaddexp(terms[:, 0], terms[:, 1]), rtol=1e-13)
    r = gm.responsibilities(x[:, None])
    np.testing.assert_allclose(r.sum(axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(
        r[:, 0], w[0] * norm.pdf(x, m[0], np.sqrt(v[0])) / np.exp(hand), rtol=1e-11)


def test_chunked_evaluation_matches_unchunked(monkeypatch):
    rng = np.random.default_rng(2)
    gm = _mixture(rng, K=5)
    x = rng.normal(0, 5, (1000, 6))
    full = gm.logpdf(x)
    monkeypatch.setattr(mx, "CHUNK_BYTES", 8 * 5 * 7 * 37)   # 37 points per chunk
    assert gm._chunk() == 37
    np.testing.assert_array_equal(gm.logpdf(x), full)
    np.testing.assert_allclose(
        gm.component_logpdf(x),
        np.stack([multivariate_normal(gm.means[k], gm.covs[k]).logpdf(x) for k in range(5)], 1),
        rtol=1e-12)


# ---------------------------------------------------------------------------- sampling, moments
def test_sampling_moments_within_monte_carlo_error():
    rng = np.random.default_rng(3)
    gm = GaussianMixture(np.array([0.25, 0.75]),
                         np.array([[0.0, 10.0, -3.0], [4.0, -2.0, 1.0]]),
                         np.stack([_spd(rng, 3), _spd(rng, 3, 0.3)]))
    n = 200_000
    x, lab = gm.sample(n, rng, return_labels=True)
    assert x.shape == (n, 3) and lab.shape == (n,)
    # Label fractions: binomial standard error.
    frac = np.bincount(lab, minlength=2) / n
    assert np.all(np.abs(frac - gm.weights) < 5 * np.sqrt(gm.weights * (1 - gm.weights) / n))
    m, P = gm.moment_match()
    # Mean: standard error sqrt(P_ii / n).
    assert np.all(np.abs(x.mean(0) - m) < 5 * np.sqrt(np.diag(P) / n))
    # Covariance entries: standard error of the mean of (x_i - m_i)(x_j - m_j).
    dx = x - m
    prod = dx[:, :, None] * dx[:, None, :]
    se = prod.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(prod.mean(0) - P) < 5 * se)
    # Per-component: samples of component 0 have its mean and covariance.
    x0 = x[lab == 0]
    assert np.all(np.abs(x0.mean(0) - gm.means[0]) < 5 * np.sqrt(np.diag(gm.covs[0]) / len(x0)))
    d0 = x0 - gm.means[0]
    p0 = d0[:, :, None] * d0[:, None, :]
    assert np.all(np.abs(p0.mean(0) - gm.covs[0]) < 5 * p0.std(0) / np.sqrt(len(x0)))


def test_sampling_is_reproducible_from_the_generator():
    gm = _mixture(np.random.default_rng(4))
    a = gm.sample(100, np.random.default_rng(7))
    b = gm.sample(100, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        gm.sample(10, 7)


def test_moment_match_closed_form_1d():
    w, m, v = np.array([0.2, 0.5, 0.3]), np.array([-3.0, 0.5, 4.0]), np.array([1.0, 0.25, 2.0])
    gm = GaussianMixture(w, m[:, None], v[:, None, None])
    mean, cov = gm.moment_match()
    mu = np.sum(w * m)
    var = np.sum(w * (v + m ** 2)) - mu ** 2        # E[x^2] - E[x]^2
    assert mean[0] == pytest.approx(mu, rel=1e-15)
    assert cov[0, 0] == pytest.approx(var, rel=1e-14)


def test_moment_match_equals_weighted_mean_cov_of_component_moments():
    rng = np.random.default_rng(5)
    gm = _mixture(rng, K=4, d=3)
    mean, cov = gm.moment_match()
    # sum_k w_k P_k plus the ML (unbiased=False) covariance of the means with weights w.
    m2, spread = weighted_mean_cov(gm.means, gm.weights, unbiased=False)
    np.testing.assert_allclose(mean, m2, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(cov, np.einsum("k,kij->ij", gm.weights, gm.covs) + spread,
                               rtol=1e-13)


def test_weighted_mean_cov_formulas():
    rng = np.random.default_rng(6)
    x = rng.normal(size=(50, 3))
    m, P = weighted_mean_cov(x)
    np.testing.assert_allclose(m, x.mean(0), rtol=1e-14)
    np.testing.assert_allclose(P, np.cov(x.T), rtol=1e-13)
    w = rng.uniform(0.1, 2.0, 50)
    m, P = weighted_mean_cov(x, w)
    np.testing.assert_allclose(m, np.average(x, axis=0, weights=w), rtol=1e-13)
    np.testing.assert_allclose(P, np.cov(x.T, aweights=w), rtol=1e-12)   # reliability weights
    with pytest.raises(ValueError):
        weighted_mean_cov(x[:1])
    with pytest.raises(ValueError):
        weighted_mean_cov(x, -w)


# ---------------------------------------------------------------------------- entropy
def test_mc_entropy_of_single_gaussian_matches_closed_form():
    rng = np.random.default_rng(8)
    P = _spd(rng, 6, 100.0)
    gm = GaussianMixture(np.ones(1), np.zeros((1, 6)), P[None])
    H, se = gm.entropy_mc(rng, n=20_000, return_stderr=True)
    h0 = gaussian_entropy(P)
    assert h0 == pytest.approx(0.5 * np.linalg.slogdet(2 * np.pi * np.e * P)[1], rel=1e-13)
    assert multivariate_normal(np.zeros(6), P).entropy() == pytest.approx(h0, rel=1e-12)
    # Var(-log p) = d / 2 for a Gaussian, so se ~ sqrt(3 / 20000) = 0.012.
    assert se == pytest.approx(math.sqrt(3.0 / 20_000), rel=0.05)
    assert abs(H - h0) < 3 * se


def test_entropy_shift_under_affine_transform():
    rng = np.random.default_rng(9)
    gm = _mixture(rng, K=3, d=4)
    A = rng.normal(size=(4, 4)) + 3 * np.eye(4)
    b = rng.normal(size=4)
    g2 = gm.transform(A, b)
    logdet_a = np.linalg.slogdet(A)[1]
    # Same points mapped: log p_Y(Ax + b) = log p_X(x) - log|det A| exactly.
    x = gm.sample(5000, rng)
    np.testing.assert_allclose(g2.logpdf(x @ A.T + b), gm.logpdf(x) - logdet_a, rtol=1e-10)
    H1 = gm.entropy_mc(samples=x)
    assert g2.entropy_mc(samples=x @ A.T + b) == pytest.approx(H1 + logdet_a, rel=1e-11)
    # Independent MC estimates agree within their errors; closed form for one component.
    H2, se2 = g2.entropy_mc(np.random.default_rng(10), n=20_000, return_stderr=True)
    H1b, se1 = gm.entropy_mc(np.random.default_rng(11), n=20_000, return_stderr=True)
    assert abs(H2 - (H1b + logdet_a)) < 4 * math.hypot(se1, se2)
    one = GaussianMixture(np.ones(1), gm.means[:1], gm.covs[:1])
    assert gaussian_entropy(one.transform(A, b).covs[0]) == pytest.approx(
        gaussian_entropy(gm.covs[0]) + logdet_a, rel=1e-12)
    np.testing.assert_allclose(g2.means, gm.means @ A.T + b, rtol=1e-13)
    np.testing.assert_allclose(g2.covs, A @ gm.covs @ A.T, rtol=1e-12)


def test_marginal_is_mixture_of_marginals():
    rng = np.random.default_rng(12)
    gm = _mixture(rng, K=3, d=6)
    dims = [4, 0, 2]
    mg = gm.marginal(dims)
    assert mg.dim == 3 and mg.n_components == 3
    x = rng.normal(0, 5, (200, 3))
    ref = np.log(sum(gm.weights[k] * multivariate_normal(
        gm.means[k][dims], gm.covs[k][np.ix_(dims, dims)]).pdf(x) for k in range(3)))
    np.testing.assert_allclose(mg.logpdf(x), ref, rtol=1e-11)
    # The marginal of the samples is the sample of the marginal (moments).
    np.testing.assert_allclose(mg.moment_match()[1], gm.moment_match()[1][np.ix_(dims, dims)],
                               rtol=1e-13)
    for bad in ([], [0, 0], [6], [0.5]):
        with pytest.raises(ValueError):
            gm.marginal(bad)


# ---------------------------------------------------------------------------- pencils
def test_pencil_covariance_survives_and_logpdf_is_accurate():
    U, lam, P = _pencil()
    mu = np.array([3.8e5, 1.2e5, -2.0e4, 0.9, -0.4, 0.2])       # ECI-like km, km/s
    gm = GaussianMixture(np.ones(1), mu[None], P[None])
    rng = np.random.default_rng(13)
    x = mu + (rng.standard_normal((20_000, 6)) * np.sqrt(lam)) @ U.T
    lp = gm.logpdf(x)
    assert np.all(np.isfinite(lp))
    # Reference from the exact eigensystem: Mahalanobis sum (U^T dx)_i^2 / lam_i.
    maha_ref = np.sum(((x - mu) @ U) ** 2 / lam, axis=1)
    ref = -0.5 * (maha_ref + np.sum(np.log(lam)) + 6 * np.log(2 * np.pi))
    # Double precision limit: backward error eps * |P| ~ 2e-16 * 2.5e11 = 6e-5 km^2 against
    # unit thin variances; measured: log det to 2e-5, Mahalanobis to 1.4e-6 (median relative).
    assert abs(gm.log_dets[0] - np.sum(np.log(lam))) < 1e-4
    maha = -2.0 * lp - gm.log_dets[0] - 6 * np.log(2 * np.pi)
    assert np.median(np.abs(maha - maha_ref) / maha_ref) < 1e-5
    np.testing.assert_allclose(lp, ref, atol=1e-3)
    # The naive route through eigh of the stored matrix is no better (same error budget).
    w, V = np.linalg.eigh(P)
    maha_eig = np.sum(((x - mu) @ V) ** 2 / w, axis=1)
    assert np.median(np.abs(maha - maha_ref)) <= 2 * np.median(np.abs(maha_eig - maha_ref))
    # Physical pencils are not regularised (eps = 0): the 1.5-arcsec width is information.
    Preg, eps = regularize_covariance(P, return_eps=True)
    assert eps[0] == 0.0 and np.array_equal(Preg, P)


def test_pencil_with_mixed_units_and_rotation():
    # 1e6 km long, 3 km wide position pencil, velocity spread 50 km/s correlated with range.
    rng = np.random.default_rng(14)
    Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    Ppos = Q @ np.diag([1e12, 9.0, 9.0]) @ Q.T
    P = np.zeros((6, 6))
    P[:3, :3] = Ppos
    P[3:, 3:] = 2500.0 * np.eye(3)
    c = 0.9 * np.sqrt(1e12 * 2500.0)
    P[:3, 3] = P[3, :3] = c * Q[:, 0]           # vx correlated with the long axis
    P = 0.5 * (P + P.T)
    gm = GaussianMixture(np.ones(1), np.zeros((1, 6)), P[None])
    x = gm.sample(5000, rng)
    lp = gm.logpdf(x)
    w, V = np.linalg.eigh(P)
    assert w[0] / w[-1] < 1e-11
    ref = -0.5 * (np.sum(((x @ V) ** 2) / w, 1) + np.sum(np.log(w)) + 6 * np.log(2 * np.pi))
    assert np.all(np.isfinite(lp))
    np.testing.assert_allclose(lp, ref, atol=1e-3)
    # Samples are 3 km wide across the pencil.
    across = x[:, :3] @ Q[:, 1:]
    np.testing.assert_allclose(across.std(0), 3.0, rtol=0.05)


def test_regularize_leaves_well_conditioned_unchanged():
    rng = np.random.default_rng(15)
    P = np.stack([_spd(rng, 6), np.diag([1e10, 1e10, 1e10, 1e2, 1e2, 1e2])])
    R, eps = regularize_covariance(P, return_eps=True)
    assert np.all(eps == 0.0)
    np.testing.assert_allclose(R, P, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(regularize_covariance(P[0]), P[0], rtol=1e-12, atol=0.0)


def test_regularize_repairs_singular_relative_to_axis_scale():
    rng = np.random.default_rng(16)
    B = rng.normal(size=(6, 3)) * np.array([1e5, 1e5, 1e5, 1.0, 1.0, 1.0])[:, None]
    S = B @ B.T                                   # rank 3, km^2 and (km/s)^2 blocks
    with pytest.raises(ValueError, match="not positive definite"):
        GaussianMixture(np.ones(1), np.zeros((1, 6)), S[None])
    R, eps = regularize_covariance(S, rel_eps=1e-10, return_eps=True)
    assert 1e-10 <= eps[0] <= 1e-6
    # Every variance grows by the same relative factor (1 + eps): no absolute epsilon.
    np.testing.assert_allclose(np.diag(R) / np.diag(S), 1.0 + eps[0], rtol=1e-12)
    D = np.sqrt(np.diag(S))
    np.testing.assert_allclose((R - S) / np.outer(D, D), eps[0] * np.eye(6), atol=1e-15)
    gm = GaussianMixture.from_components([1.0], np.zeros((1, 6)), S[None], regularize=True)
    assert np.all(np.isfinite(gm.logpdf(rng.normal(size=(10, 6)))))
    with pytest.raises(ValueError, match="non-positive variance"):
        regularize_covariance(np.diag([1.0, 0.0]))


# ---------------------------------------------------------------------------- validation, misc
def test_construction_validates():
    mu, P = np.zeros((2, 2)), np.stack([np.eye(2)] * 2)
    gm = GaussianMixture(np.array([0.5, 0.5 + 1e-9]), mu, P)     # renormalised within tol
    assert gm.weights.sum() == pytest.approx(1.0, abs=1e-15)
    with pytest.raises(ValueError, match="sum to"):
        GaussianMixture(np.array([0.5, 0.4]), mu, P)
    with pytest.raises(ValueError, match="all zero"):
        GaussianMixture.from_components([0.0, 0.0], mu, P)
    with pytest.raises(ValueError, match="non-negative"):
        GaussianMixture(np.array([1.5, -0.5]), mu, P)
    with pytest.raises(ValueError, match="non-finite"):
        GaussianMixture(np.array([0.5, 0.5]), np.array([[0, np.nan], [0, 0]]), P)
    with pytest.raises(ValueError, match="shape"):
        GaussianMixture(np.array([0.5, 0.5]), mu, P[:, :1])
    with pytest.raises(ValueError, match="symmetric"):
        GaussianMixture(np.array([0.5, 0.5]), mu, np.stack([np.eye(2), [[1.0, 0.5], [0.4, 1.0]]]))
    with pytest.raises(ValueError, match="positive definite"):
        GaussianMixture(np.array([0.5, 0.5]), mu, np.stack([np.eye(2), [[1.0, 2.0], [2.0, 1.0]]]))
    assert GaussianMixture.from_components([2.0, 6.0], mu, P).weights.tolist() == [0.25, 0.75]
    with pytest.raises(ValueError):
        gm.weights[0] = 1.0                                        # read-only arrays


def test_dict_round_trip_and_prune():
    rng = np.random.default_rng(17)
    gm = _mixture(rng, K=4)
    back = GaussianMixture.from_dict(json.loads(json.dumps(gm.to_dict())))
    x = rng.normal(0, 5, (20, 6))
    np.testing.assert_array_equal(back.logpdf(x), gm.logpdf(x))
    with pytest.raises(ValueError, match="missing"):
        GaussianMixture.from_dict({"weights": [1.0]})
    g = GaussianMixture.from_components([0.6, 0.005, 0.395], gm.means[:3], gm.covs[:3])
    p = g.prune(0.01)
    assert p.n_components == 2 and p.dim == 6
    np.testing.assert_allclose(p.weights, np.array([0.6, 0.395]) / 0.995, rtol=1e-14)
    assert g.prune(0.99).n_components == 1                         # heaviest always kept
