"""PGM-I posterior particles over many closely spaced updates (scripts/dense_consistency.py).

Redrawing every particle from the posterior Gaussians after each PGM-I update ("resample")
loses custody when the number of updates is large against the number of particles; mapping
each component's own particles onto its Kalman posterior ("transform") keeps it.
"""
import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.hpgm import Filter, FilterConfig, transform_particles
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import PGM1Config
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

CHI2_6_999 = 22.46


def test_transform_maps_component_moments_exactly():
    rng = np.random.default_rng(4)
    d = 6
    # a curved (non-Gaussian) cloud per component: the map must keep the shape and set the moments
    parts, labels = [], []
    for i, n in enumerate((400, 250)):
        u = rng.standard_normal((n, d)) * np.arange(1, d + 1)
        u[:, 1] += 0.3 * u[:, 0] ** 2
        parts.append(u + 10.0 * i)
        labels.append(np.full(n, i))
    X, lab = np.concatenate(parts), np.concatenate(labels)
    means = np.array([X[lab == i].mean(0) for i in range(2)])
    covs = np.array([np.cov(X[lab == i].T) for i in range(2)])
    prior = GaussianMixture.from_components([0.6, 0.4], means, covs)
    A = rng.standard_normal((d, d)) * 0.1
    post_covs = np.array([0.5 * c + A @ A.T for c in covs])
    post = GaussianMixture.from_components([0.55, 0.45], means + 1.0, post_covs)
    Y, ylab = transform_particles(prior, post, X, lab, 600, np.random.default_rng(5))
    assert Y.shape == (600, d) and ylab.shape == (600,)
    counts = np.bincount(ylab, minlength=2)
    assert counts.sum() == 600
    # the full map (before sub-sampling) takes the sample moments onto the posterior moments
    for i in range(2):
        Xi = X[lab == i]
        Yi = np.linalg.solve(prior.chol[i], (Xi - prior.means[i]).T).T @ post.chol[i].T + post.means[i]
        np.testing.assert_allclose(Yi.mean(0), post.means[i], atol=1e-9)
        np.testing.assert_allclose(np.cov(Yi.T), post.covs[i], rtol=1e-9, atol=1e-12)
        # every output particle of a component that had enough is one of its mapped particles
        if counts[i] <= Xi.shape[0]:
            d2 = ((Y[ylab == i][:, None, :] - Yi[None]) ** 2).sum(-1).min(1)
            assert np.all(d2 < 1e-18)
            assert np.unique(Y[ylab == i], axis=0).shape[0] == counts[i]  # without replacement
        else:  # topped up with posterior draws
            assert counts[i] > Xi.shape[0]


def test_transform_tops_up_a_component_that_needs_more_particles():
    rng = np.random.default_rng(1)
    X = rng.standard_normal((50, 2))
    lab = np.zeros(50, dtype=int)
    prior = GaussianMixture.from_components([1.0], X.mean(0)[None], np.cov(X.T)[None])
    Y, ylab = transform_particles(prior, prior, X, lab, 120, rng)
    assert Y.shape == (120, 2) and np.all(ylab == 0)
    assert np.unique(Y, axis=0).shape[0] == 120


def test_config_rejects_unknown_posterior_mode():
    with pytest.raises(ValueError, match="pgm1.posterior"):
        FilterConfig(pgm1=PGM1Config(posterior="gaussian"))


def _dense_final_nees(posterior: str, seed: int, n_obs: int = 40, n_particles: int = 2000) -> float:
    sc = build_scenario("nrho", seed=1)
    t = np.linspace(sc.observations[0].t_s, sc.observations[-1].t_s, n_obs)
    sensor = AzElModel(sc.site, sc.model)
    sig = 1.5 * ARCSEC_RAD
    z = sensor.predict(sc.truth_eci(t), t) + np.random.default_rng(11).standard_normal((n_obs, 2)) * sig
    filt = Filter(FilterConfig(method="hpgm", n_particles=n_particles, pgm1=PGM1Config(posterior=posterior)), sensor)
    st, rng = filt.initial_state(), np.random.default_rng(seed)
    for k in range(n_obs):
        st, _ = filt.update(st, AnglesMeasurement(float(t[k]), z[k], np.array([sig, sig])), rng)
    m, P = st.mixture.moment_match()
    e = m - sc.truth_eci(st.t_s)
    return float(e @ np.linalg.solve(P, e))


@pytest.mark.parametrize("seed", [1, 2])
def test_forty_dense_updates_at_2000_particles_stay_consistent(seed):
    # measured 2026-12-16: "transform" 5.7 (seed 1), 6.1 (seed 2); "resample" 2.4e9, 4.3e7
    assert _dense_final_nees("transform", seed) < CHI2_6_999
