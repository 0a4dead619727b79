"""The exact posterior of the first two observations (filters/two_obs.py): importance draws on the
two-dimensional sheet the four angles leave, by a change of variables to the residuals and the two
ranges.

Independent references: the draws solve ``r(x) = -n`` for ``n ~ N(0, I_4)``, so their residual
chi2 is chi-square(4) whatever the weights; and where gravity bends a day's path by less than the
ranges' scale (everywhere but within a few Earth radii, which holds below 1e-4 of the mass) the
uniform box puts the volume ``rho_1^2 rho_2^2`` on the two ranges (straight-line motion: ``v =
(r_2 - r_1) / dt``, ``|det dv/dr_2| = dt^-3``), so the weighted ranges follow that law: ``rho^3``
uniform on ``[lo^3, hi^3]``.
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.filters.refine import HistoryPrior, history_residuals
from hpgm_ros.filters.two_obs import range_limit_km, two_observation_posterior
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

TOL = dict(rtol=1e-10, atol=1e-12)
N = 600
LO, HI = 1.0e3, 3.0e6


@functools.lru_cache(maxsize=1)
def _sheet():
    sc = build_scenario("l2", seed=11)
    obs = tuple(sc.observations)[:2]
    t = np.array([o.t_s for o in obs])
    sensor = AzElModel(sc.site, sc.model)
    box = FilterConfig().prior_box
    sp = two_observation_posterior(obs, sensor, box, N, np.random.default_rng(3), rho_min_km=LO, rho_max_km=HI, **TOL)
    return obs, sc.truth_eci(t)[-1], sensor, box, sp


def test_the_draws_solve_the_angles_and_lie_in_the_box():
    """Most draws are solved; each pool member's four residuals are chi-square(4) (unweighted mean
    4 +- 0.4, none above 40) and its state at the first epoch is inside the box."""
    obs, _, sensor, box, sp = _sheet()
    assert sp.pool is not None and sp.weights is not None and sp.ranges is not None
    assert sp.solved > 0.6 and sp.ess > 100
    assert sp.weights.sum() == pytest.approx(1.0) and np.all(sp.weights > 0)
    probe = HistoryPrior(obs[0].t_s, np.zeros(6), np.eye(6), np.zeros(6), 0)
    r, _, ok = history_residuals(sp.pool, obs[1].t_s, obs, sensor, jacobian=False, prior=probe, **TOL)
    assert ok.all()
    c2 = np.sum(r[:, :4] ** 2, axis=1)
    assert abs(c2.mean() - 4.0) < 0.4 and c2.max() < 40.0
    x1 = -r[:, 4:]
    assert np.all((x1 >= box.lo) & (x1 <= box.hi))
    # the ranges the draws aimed at are the ranges they have
    from hpgm_ros.filters.pgm2 import line_of_sight
    los2 = line_of_sight(obs[1], sensor)
    np.testing.assert_allclose((sp.pool[:, :3] - los2.site_eci_km) @ los2.basis_eci[0], sp.ranges[:, 1], rtol=1e-5)


def test_the_weights_are_the_uniform_boxs_volume_on_the_ranges():
    """Weighted, ``(rho_2^3 - lo^3) / (hi^3 - lo^3)`` is uniform (mean 0.5 +- 0.08), and so is the
    first range's on its own limit (where the first line of sight leaves the box); the weighted
    residual chi2 has the chi-square(4) mean 4 +- 0.6 and puts the truth's at its chi-square(4)
    CDF within 0.08 (the exact HPD level of the truth)."""
    obs, truth, sensor, box, sp = _sheet()
    assert sp.pool is not None and sp.weights is not None and sp.ranges is not None
    w = sp.weights
    u2 = (sp.ranges[:, 1] ** 3 - LO ** 3) / (HI ** 3 - LO ** 3)
    assert w @ u2 == pytest.approx(0.5, abs=0.08)
    from hpgm_ros.filters.pgm2 import line_of_sight
    los1 = line_of_sight(obs[0], sensor)
    hi1 = min(HI, range_limit_km(los1.site_eci_km, los1.basis_eci[0], box.lo[:3], box.hi[:3]))
    u1 = (sp.ranges[:, 0] ** 3 - LO ** 3) / (hi1 ** 3 - LO ** 3)
    assert np.all((u1 >= 0) & (u1 <= 1))
    assert w @ u1 == pytest.approx(0.5, abs=0.08)
    r, _, _ = history_residuals(sp.pool, obs[1].t_s, obs, sensor, jacobian=False, **TOL)
    c2 = np.sum(r * r, axis=1)
    assert w @ c2 == pytest.approx(4.0, abs=0.6)
    rt, _, _ = history_residuals(truth[None], obs[1].t_s, obs, sensor, jacobian=False, **TOL)
    c2_t = float(rt[0] @ rt[0])
    assert w[c2 < c2_t].sum() == pytest.approx(chi2_dist.cdf(c2_t, 4), abs=0.08)


def test_same_generator_same_pool_and_range_limit():
    obs, _, sensor, box, sp = _sheet()
    again = two_observation_posterior(obs, sensor, box, N, np.random.default_rng(3), rho_min_km=LO, rho_max_km=HI,
                                      **TOL)
    assert again.pool is not None and sp.pool is not None
    np.testing.assert_array_equal(again.pool, sp.pool)
    lo, hi = -10.0 * np.ones(3), 10.0 * np.ones(3)
    assert range_limit_km(np.zeros(3), np.array([1.0, 0, 0]), lo, hi) == pytest.approx(10.0)
    assert range_limit_km(np.zeros(3), np.array([1.0, -1.0, 0]) / np.sqrt(2), lo, hi) == pytest.approx(10 * np.sqrt(2))
    assert range_limit_km(np.array([11.0, 0, 0]), np.array([1.0, 0, 0]), lo, hi) == 0.0
    with pytest.raises(ValueError):
        two_observation_posterior(obs[:1], sensor, box, 10, np.random.default_rng(0), **TOL)
