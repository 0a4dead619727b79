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
from hpgm_ros.filters.refine import RefineConfig, history_residuals, root_posterior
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
    level under the pool is the chi-square(6) CDF of its residual chi2 (13.7 -> 0.967) within 0.03."""
    obs, t, truth, sensor = _l2(7)
    mix, particles = _mixture(truth, 40.0)
    rp = root_posterior(mix, particles, t[-1], obs, sensor, RefineConfig(), FilterConfig().prior_box,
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
