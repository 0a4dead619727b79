"""What the refinement leaves behind when it refuses a fit as not quadratic, and the covering of
an accepted fit out to two sigmas (filters/refine.py, RefineStage): the reported covariance must
not be narrower than the batch (Laplace) posterior of the observations so far.

Independent reference: the CRLB of analysis/crlb.py (the inverse Fisher information along the
*truth*, the prior box included), against which the covariances are compared by generalized
eigenvalues (analysis/experiment.py ``cov_ratio_to_batch``).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from hpgm_ros.analysis.crlb import crlb_along_truth
from hpgm_ros.analysis.experiment import cov_ratio_to_batch
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import RefineConfig, box_prior, refine_mixture, spread_to_cover
from hpgm_ros.filters.stages import FilterState, RefineStage
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

TOL = dict(rtol=1e-10, atol=1e-12)


@functools.lru_cache(maxsize=4)
def _nrho(seed):
    sc = build_scenario("nrho", seed=seed)
    obs = list(sc.observations)
    t = np.array([o.t_s for o in obs])
    truth = sc.truth_eci(t)
    sensor = AzElModel(sc.site, sc.model)
    B = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)["cov_inertial"]
    return obs, t, truth, sensor, B


def _geneig(P, F):
    d = np.sqrt(np.diag(F))
    return np.linalg.eigvals(np.linalg.solve(F / np.outer(d, d), P / np.outer(d, d))).real


def test_spread_to_cover_is_the_smallest_added_covariance():
    """P + Q covers F along every direction, equals F along the direction F exceeds P, and Q is
    zero elsewhere (rank one here) and zero when P covers F; scaled like an orbit state (km, km/s:
    entries 12 orders apart)."""
    rng = np.random.default_rng(3)
    s = np.array([1e3, 2e3, 5e2, 1e-3, 3e-3, 2e-3])
    A = rng.standard_normal((6, 6))
    P = s[:, None] * (A @ A.T + 6 * np.eye(6)) * s[None, :]
    u = np.linalg.solve(np.linalg.cholesky(P).T, rng.standard_normal(6))   # an arbitrary direction
    F = 0.5 * P + 3.0 * np.outer(P @ u, P @ u) / (u @ P @ u)                # wider than P along one direction only
    S, factor = spread_to_cover(P, F)
    Q = S @ S.T
    g = np.sort(_geneig(P + Q, F))
    assert g[0] == pytest.approx(1.0, rel=1e-8) and factor > 1.0
    d = np.sqrt(np.diag(P))
    ev = np.linalg.eigvalsh(Q / np.outer(d, d))
    assert ev[0] > -1e-9 * ev[-1] and np.sum(ev > 1e-9 * ev[-1]) == 1
    assert np.sort(_geneig(P + Q, P))[-1] == pytest.approx(factor, rel=1e-8)
    S1, f1 = spread_to_cover(P, 0.9 * P)
    assert f1 == pytest.approx(0.9) and not S1.any()


def test_refused_nonlinear_fit_reports_the_batch_posterior_it_must_cover():
    """The paper's NRHO after 4-5 observations: the fit passes the chi-square test but its chi2 is
    not quadratic (refused); the refusal carries the fit's Laplace posterior (prior box included,
    covered), which is >= 0.8x the CRLB at the truth on every axis, and None without the rule."""
    for seed, k in ((1, 5), (3, 4), (2, 4)):
        obs, t, truth, sensor, B = _nrho(seed)
        box = box_prior(FilterConfig().prior_box, t[0])
        res = refine_mixture(np.ones(1), truth[k - 1][None], t[k - 1], obs[:k], sensor, RefineConfig(), box=box, **TOL)
        assert res.weights is None and res.reason == "chi2 not quadratic (nonlinear)"
        mean, cov = res.floor
        assert cov_ratio_to_batch(cov, B[k - 1]) >= 0.8
        off = refine_mixture(np.ones(1), truth[k - 1][None], t[k - 1], obs[:k], sensor,
                             RefineConfig(floor_refused=False), box=box, **TOL)
        assert off.floor is None and off.reason == res.reason


def test_refused_fit_widens_the_kept_posterior_to_its_batch_posterior():
    """A mixture far narrower than that floor (NRHO seed 1, 5 observations: 0.2x its covariance,
    the narrow mid-pass PGM-I posterior of a refused refit) is convolved with N(0, Q) until its
    covariance covers the floor (generalized eigenvalues >= 1): means and weights kept, every
    component's covariance + Q, the particles moved by draws of N(0, Q); a mixture that already
    covers it (10x) is returned unchanged without drawing, and so is one that would need more than
    ``cover_max_inflation`` (0.01x: a factor ~100)."""
    obs, t, truth, sensor, B = _nrho(1)
    box = box_prior(FilterConfig().prior_box, t[0])
    res = refine_mixture(np.ones(1), truth[4][None], t[4], obs[:5], sensor, RefineConfig(), box=box, **TOL)
    _, F = res.floor
    stage = RefineStage()
    rng = np.random.default_rng(0)
    offs = np.array([[1.0, 0, 0, 0, 0, 0], [-1.0, 0, 0, 0, 0, 0]]) * np.sqrt(F[0, 0]) * 0.2
    mix = GaussianMixture.from_components([0.6, 0.4], truth[4] + offs, np.stack([0.2 * F, 0.2 * F]))
    parts = mix.sample(20000, rng)
    state = FilterState(t_s=t[4], n_updates=5, particles=parts, mixture=mix)
    new, factor = stage._widened(state, F, np.random.default_rng(1))
    m0, P0 = mix.moment_match()
    m1, P1 = new.mixture.moment_match()
    assert 3.0 < factor <= RefineConfig().cover_max_inflation
    np.testing.assert_array_equal(new.mixture.means, mix.means)
    np.testing.assert_array_equal(new.mixture.weights, mix.weights)
    assert np.sort(_geneig(P1, F))[0] >= 1.0 - 1e-8
    assert cov_ratio_to_batch(P1, B[4]) >= 0.8 > cov_ratio_to_batch(P0, B[4])
    S, f = spread_to_cover(P0, F)
    assert f == pytest.approx(factor, rel=1e-12)
    d = np.sqrt(np.diag(F))
    added = (new.mixture.covs - mix.covs) / np.outer(d, d)
    np.testing.assert_allclose(added, np.broadcast_to((S @ S.T) / np.outer(d, d), (2, 6, 6)), atol=1e-9)
    # the particles: the same draws from the generator, through S
    noise = np.random.default_rng(1).standard_normal(parts.shape) @ S.T
    np.testing.assert_allclose(new.particles, parts + noise, rtol=1e-12, atol=1e-9)
    # and their spread is the convolved mixture's (20,000 draws: a few % per direction)
    g = _geneig(np.cov(new.particles.T), P1)
    assert np.all(np.abs(g - 1.0) < 0.06)
    wide = GaussianMixture.from_components([1.0], truth[4][None], (10.0 * F)[None])
    gen = np.random.default_rng(2)
    same, f_same = stage._widened(FilterState(t_s=t[4], n_updates=5, particles=wide.sample(100, rng), mixture=wide), F, gen)
    assert f_same == 1.0 and same.mixture is wide
    narrow = GaussianMixture.from_components([1.0], truth[4][None], (0.01 * F)[None])
    kept, f_kept = stage._widened(FilterState(t_s=t[4], n_updates=5, particles=narrow.sample(100, rng), mixture=narrow),
                                  F, gen)
    assert f_kept == 1.0 and kept.mixture is narrow
    assert gen.standard_normal() == np.random.default_rng(2).standard_normal()   # nothing drawn


def test_first_accepted_fit_covers_the_information_out_to_two_sigmas():
    """The paper's NRHO, seed 10, first 8 observations (the first accepted refit there): the
    information falls across the fit so that covering at the one-sigma points gives 0.76x the CRLB
    at the truth; continuing to two sigmas, as the one-sigma covering fired, gives >= 0.8x (and a
    smaller NEES). Over the whole pass (nearly linear) the fit is the plain Laplace fit."""
    obs, t, truth, sensor, B = _nrho(10)
    one = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor, RefineConfig(cover_extend_sigma=0.0), **TOL)
    two = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor, RefineConfig(), **TOL)
    assert one.reason == two.reason == "" and 1.1 < one.inflation < two.inflation < 9.0
    np.testing.assert_array_equal(one.means, two.means)
    assert cov_ratio_to_batch(one.covs[0], B[7]) < 0.8 <= cov_ratio_to_batch(two.covs[0], B[7])
    assert np.sort(_geneig(two.covs[0], one.covs[0]))[0] >= 1.0 - 1e-8   # only widened
    e = two.means[0] - truth[7]
    assert e @ np.linalg.solve(two.covs[0], e) < e @ np.linalg.solve(one.covs[0], e)
    whole = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(), **TOL)
    plain = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(cover_sigma=0.0), **TOL)
    assert whole.inflation == 1.0
    np.testing.assert_array_equal(whole.covs, plain.covs)


def test_config_validates_the_new_settings():
    with pytest.raises(ValueError):
        RefineConfig(cover_extend_sigma=float("nan"))
    with pytest.raises(ValueError):
        RefineConfig(cover_extend_sigma=-1.0)
