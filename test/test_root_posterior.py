"""The exact posterior of three observations (filters/refine.py ``root_posterior``, RefineStage):
six angles determine the six states, so where the filter's posterior puts the data's own solution
in its tail it is replaced by ``exp(-|r(x)|^2 / 2)`` under the prior box, sampled by a change of
variables.

Independent reference: the chi-square law of the whitened residuals (the draws solve
``r(x) = -n`` for ``n ~ N(0, I_6)``, so their residual chi2 is chi-square(6) whatever the filter),
and the truth's HPD level under the exact posterior, which for a nearly constant ``|det J|`` is
the chi-square(6) CDF of the residual chi2 at the truth (measured spread of ``log |det J|`` over
the draws: 0.5-0.6 on the paper's L2).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import RefineConfig, find_root, find_roots, history_residuals, root_posterior
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

TOL = dict(rtol=1e-10, atol=1e-12)
N = 500


@functools.lru_cache(maxsize=2)
def _l2(seed):
    sc = build_scenario("l2", seed=seed)
    obs = list(sc.observations)[:3]
    t = np.array([o.t_s for o in obs])
    return obs, t, sc.truth_eci(t)[-1], AzElModel(sc.site, sc.model)


def _mixture(truth, offset_sigmas):
    """A heavy narrow component ``offset_sigmas`` from the truth along the velocity and a light one
    at the truth (the start that reaches the root), and draws of it."""
    s = np.array([2e3, 2e3, 50.0, 5e-3, 5e-3, 1e-4])
    far = truth + offset_sigmas * np.array([0, 0, 0, 1, 1, 0]) * s
    mix = GaussianMixture.from_components(np.array([0.998, 0.002]), np.stack([far, truth]),
                                          np.stack([np.diag(s ** 2), np.diag(s ** 2)]))
    return mix, mix.sample(N, np.random.default_rng(11))


def test_a_posterior_that_misses_the_root_is_replaced_by_the_exact_one():
    """L2 seed 7 after three observations: a posterior whose mass sits 40 sigma from the data's
    root is replaced (level > 0.99); the draws solve the angles equations (chi2 of the pool is
    chi-square(6): weighted mean 6 +- 0.5), the far particles get no weight, and the truth's HPD
    level under the pool is the chi-square(6) CDF of its residual chi2 (13.7 -> 0.967) within 0.03.
    One branch (the search for more roots off: the default's 8 starts from these far particles cost
    ~25 s and find no other root; the search is tested below on seed 53's two roots)."""
    obs, t, truth, sensor = _l2(7)
    mix, particles = _mixture(truth, 40.0)
    rp = root_posterior(mix, particles, t[-1], obs, sensor, RefineConfig(root_search_bins=0), FilterConfig().prior_box,
                        np.random.default_rng(5), **TOL)
    assert rp.root is not None and rp.root_hpd > 0.99 and rp.pool is not None and rp.weights is not None
    assert rp.solved > 0.99 and rp.ess > 0.5 * N
    r, _, ok = history_residuals(rp.pool, t[-1], obs, sensor, jacobian=False, **TOL)
    chi2 = np.sum(r * r, axis=1)
    assert np.all(ok[rp.weights > 0])
    assert float(rp.weights @ chi2) == pytest.approx(6.0, abs=0.5)
    assert rp.weights[N:].sum() < 1e-3   # the kept particles (the pool's second half) were far off
    r_t, _, _ = history_residuals(truth[None], t[-1], obs, sensor, jacobian=False, **TOL)
    c2t = float(r_t[0] @ r_t[0])
    assert c2t == pytest.approx(13.7, abs=0.1)
    assert float(rp.weights[chi2 < c2t].sum()) == pytest.approx(float(chi2_dist.cdf(c2t, 6)), abs=0.03)


def test_a_posterior_that_holds_the_root_is_kept_and_draws_nothing():
    """The same observations, a posterior centred on the truth: the root is found below the level,
    no pool is formed and the generator has not moved (the run stays bit-identical); the level
    >= 1 turns the check off in the stage and a level <= 0 is refused."""
    obs, t, truth, sensor = _l2(7)
    mix, particles = _mixture(truth, 0.0)
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    rp = root_posterior(mix, particles, t[-1], obs, sensor, RefineConfig(), FilterConfig().prior_box, rng, **TOL)
    assert rp.root is not None and rp.root_hpd <= 0.99 and rp.pool is None and rp.reason == ""
    assert rng.bit_generator.state == before
    with pytest.raises(ValueError):
        RefineConfig(root_hpd=0.0)
    with pytest.raises(ValueError):
        RefineConfig(root_hpd=float("nan"))


#: L2 seed 53's second root of its first three observations (ECI km, km/s at the third epoch, to
#: 0.1 km and 1e-7 km/s): 78,000 km from the truth, where the particles of smallest chi2 led the
#: filter (the root near the truth is ~1,900 km from it)
ROOT_FAR_53 = np.array([303946.8, 212843.9, 565.4, -0.3091688, 0.6086798, 0.0522648])


def _two_root_mixture(truth):
    """A heavy component 40 sigma off along the velocity and two light narrow ones near each root."""
    s = np.array([2e3, 2e3, 50.0, 5e-3, 5e-3, 1e-4])
    lo = s / 20.0
    means = np.stack([truth + 40.0 * np.array([0, 0, 0, 1, 1, 0]) * s, ROOT_FAR_53 + 3.0 * lo * [1, 0, 0, 0, 0, 0], truth])
    mix = GaussianMixture.from_components(np.array([0.96, 0.02, 0.02]), means,
                                          np.stack([np.diag(s ** 2), np.diag(lo ** 2), np.diag(lo ** 2)]))
    return mix, mix.sample(N, np.random.default_rng(12))


def test_three_observations_with_two_roots_get_a_branch_each():
    """L2 seed 53: the three observations have two roots, 78,000 km apart.  Asked to replace
    (root_hpd tiny), the exact posterior gets both branches, with draw shares proportional to each
    root's linearised mass 1 / |det J| (0.17 / 0.83, computed here from the Jacobians), the pool's
    importance weights agree with those shares, the pool's weight within 10,000 km of the truth is
    the share of the root near it (one branch would put 0 or 1 there), and the truth's HPD level
    under the pool is the chi-square(6) CDF of its residual chi2 (7.37 -> 0.71) within 0.03 (the
    weights are those of the exact posterior; that level alone does not tell the branches apart).
    With the search off, only one root's branch, as before."""
    obs, t, truth, sensor = _l2(53)
    mix, particles = _two_root_mixture(truth)
    config = RefineConfig(root_hpd=1e-6, root_search_bins=2)
    rp = root_posterior(mix, particles, t[-1], obs, sensor, config, FilterConfig().prior_box,
                        np.random.default_rng(5), **TOL)
    assert rp.pool is not None and rp.weights is not None and rp.roots is not None and rp.shares is not None
    assert rp.branch_mass is not None and rp.roots.shape[0] == 2
    r0, J0, _ = history_residuals(rp.roots, t[-1], obs, sensor, **TOL)
    assert np.all(np.sum(r0 * r0, axis=1) < 1e-2)
    assert np.linalg.norm(rp.roots[0, :3] - rp.roots[1, :3]) > 5e4
    mass = 1.0 / np.abs(np.linalg.det(J0))
    assert rp.shares == pytest.approx(mass / mass.sum(), abs=2.0 / N)
    assert min(rp.shares) == pytest.approx(0.17, abs=0.03)
    assert rp.branch_mass == pytest.approx(rp.shares, abs=0.03)
    near = np.argmin(np.linalg.norm(rp.roots[:, :3] - truth[:3], axis=1))
    close = np.linalg.norm(rp.pool[:, :3] - truth[:3], axis=1) < 1e4
    assert float(rp.weights[close].sum()) == pytest.approx(float(rp.shares[near]), abs=0.03)
    assert float(rp.shares[near]) == pytest.approx(0.83, abs=0.03)
    r, _, ok = history_residuals(rp.pool, t[-1], obs, sensor, jacobian=False, **TOL)
    chi2 = np.sum(r * r, axis=1)
    assert float(rp.weights @ chi2) == pytest.approx(6.0, abs=0.5)
    r_t, _, _ = history_residuals(truth[None], t[-1], obs, sensor, jacobian=False, **TOL)
    c2t = float(r_t[0] @ r_t[0])
    assert c2t == pytest.approx(7.37, abs=0.1)
    assert float(rp.weights[chi2 < c2t].sum()) == pytest.approx(float(chi2_dist.cdf(c2t, 6)), abs=0.03)
    off = root_posterior(mix, particles, t[-1], obs, sensor, RefineConfig(root_hpd=1e-6, root_search_bins=0),
                         FilterConfig().prior_box, np.random.default_rng(5), **TOL)
    assert off.pool is not None and off.roots is not None and off.roots.shape[0] == 1


def test_the_range_search_finds_a_root_the_first_starts_missed():
    """find_roots from the far root alone: one more start per geocentric-distance bin reaches the
    root near the truth (chi2 < 0.01, within 2,500 km of it), a second estimate of the far root is
    merged into it, and with the search off only the roots given come back."""
    obs, t, truth, sensor = _l2(53)
    rng = np.random.default_rng(3)
    s = np.array([2e3, 2e3, 50.0, 5e-3, 5e-3, 1e-4])
    far = truth + 40.0 * np.array([0, 0, 0, 1, 1, 0]) * s
    particles = np.concatenate([far + rng.standard_normal((50, 6)) * s, truth[None, :]])
    r, _, _ = history_residuals(particles, t[-1], obs, sensor, jacobian=False, **TOL)
    chi2 = np.sum(r * r, axis=1)
    first = find_root(ROOT_FAR_53[None, :], t[-1], obs, sensor, RefineConfig(), **TOL)
    assert first is not None
    twice = np.stack([first, first + 1e-3 * np.array([1, 0, 0, 0, 0, 0])])
    roots = find_roots(twice, particles, chi2, np.arange(50), t[-1], obs, sensor, RefineConfig(root_search_bins=1),
                       **TOL)
    assert roots.shape[0] == 2 and np.array_equal(roots[0], first)
    assert np.linalg.norm(roots[1, :3] - truth[:3]) < 2.5e3
    r1, _, _ = history_residuals(roots[1:], t[-1], obs, sensor, jacobian=False, **TOL)
    assert float(r1[0] @ r1[0]) < 1e-2
    kept = find_roots(twice, particles, chi2, np.arange(50), t[-1], obs, sensor, RefineConfig(root_search_bins=0),
                      **TOL)
    assert kept.shape[0] == 1
