"""The scaled unscented transform against closed forms: a linear map exactly, a quadratic's mean
exactly and (beta = 2) a scalar quadratic's variance exactly; vectorised over components."""
import numpy as np
import pytest

from hpgm_ros.filters.sigma_points import UnscentedParams, sigma_points, unscented_transform, weighted_moments


def _spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T + n * np.eye(n)


@pytest.mark.parametrize("params", [UnscentedParams(), UnscentedParams(0.3, 2.0, 0.0), UnscentedParams(1.0, 0.0, -3.0)])
def test_points_reproduce_mean_and_covariance(params):
    rng = np.random.default_rng(1)
    m, P = rng.standard_normal(6), _spd(rng, 6)
    sp = sigma_points(m, P, params)
    assert sp.points.shape == (13, 6) and sp.wm.sum() == pytest.approx(1.0, rel=1e-12)
    y, Pyy = weighted_moments(sp.points, sp.wm, sp.wc)
    np.testing.assert_allclose(y, m, rtol=0, atol=1e-12 * np.abs(m).max())
    # the covariance weights add 1 - alpha^2 + beta at the centre, where the deviation is zero
    np.testing.assert_allclose(Pyy, P, rtol=1e-12, atol=1e-12 * np.abs(P).max())


def test_linear_map_is_exact_and_batched():
    rng = np.random.default_rng(2)
    K, n, d = 4, 6, 3
    means = rng.standard_normal((K, n))
    covs = np.stack([_spd(rng, n) for _ in range(K)])
    A, b = rng.standard_normal((d, n)), rng.standard_normal(d)
    y, Pyy, Pxy = unscented_transform(means, covs, lambda X: X @ A.T + b, UnscentedParams(0.5, 2.0, 1.0))
    assert y.shape == (K, d) and Pyy.shape == (K, d, d) and Pxy.shape == (K, n, d)
    for i in range(K):  # closed form: A m + b, A P A^T, P A^T
        np.testing.assert_allclose(y[i], A @ means[i] + b, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(Pyy[i], A @ covs[i] @ A.T, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(Pxy[i], covs[i] @ A.T, rtol=1e-11, atol=1e-11)
        single = sigma_points(means[i], covs[i], UnscentedParams(0.5, 2.0, 1.0)).points
        np.testing.assert_array_equal(sigma_points(means, covs, UnscentedParams(0.5, 2.0, 1.0)).points[i], single)


def test_quadratic_form_mean_is_exact():
    rng = np.random.default_rng(3)
    m, P = rng.standard_normal(5), _spd(rng, 5)
    Q = _spd(rng, 5)
    y, _, _ = unscented_transform(m, P, lambda X: np.einsum("...i,ij,...j->...", X, Q, X)[..., None],
                                  UnscentedParams(0.7, 2.0, 0.0))
    assert y[0] == pytest.approx(m @ Q @ m + np.trace(Q @ P), rel=1e-12)  # E[x'Qx] = m'Qm + tr(QP)


@pytest.mark.parametrize("params", [UnscentedParams(1.0, 2.0, 0.0), UnscentedParams(1.0, 0.0, 2.0)])
def test_scalar_square_variance_is_exact(params):
    # x ~ N(mu, s^2), y = x^2: E y = mu^2 + s^2, Var y = 2 s^4 + 4 mu^2 s^2 (beta = 2, or kappa = 3 - n)
    mu, s = 1.7, 0.6
    y, Pyy, _ = unscented_transform(np.array([mu]), np.array([[s * s]]), lambda X: X**2, params)
    assert y[0] == pytest.approx(mu**2 + s**2, rel=1e-13)
    assert Pyy[0, 0] == pytest.approx(2 * s**4 + 4 * mu**2 * s**2, rel=1e-13)


def test_invalid_parameters_are_refused():
    with pytest.raises(ValueError, match="n \\+ lambda"):
        sigma_points(np.zeros(6), np.eye(6), UnscentedParams(1.0, 2.0, -6.0))
    with pytest.raises(ValueError, match="ukf.alpha"):
        UnscentedParams(alpha=0.0)
    with pytest.raises(ValueError, match="cov"):
        sigma_points(np.zeros(3), np.eye(4))
