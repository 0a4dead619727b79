"""The batch posterior in place of a standing posterior that a refused fit's floor exceeds beyond the
covering's cap (RefineConfig.floor_resample_draws, refine.floor_resample_pool,
RefineStage._floor_resampled): the weighted pool is the batch posterior (checked against an exact
Gaussian one), the gate fires only over a long arc, beyond the cap and for one solution, nothing is
drawn from the filter's stream, and off / not firing is the old step bit for bit.

Independent reference: a linear-Gaussian likelihood, whose posterior under a flat prior is the
Gaussian N(x_t, diag(s^2)) exactly.
"""
from __future__ import annotations

import numpy as np
import pytest
from test_floor_beyond_cap import run_refused_at_update_4  # the same refusal at update 4

import hpgm_ros.filters.refine as refine
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import RefineConfig, floor_resample_pool

#: sigmas of the exact posterior, scaled like an orbit state (km, km/s; variances 1e12 apart)
#: particles of the stage test's runs
NPART = 1000
S = np.array([2e3, 5e2, 40.0, 2e-2, 4e-3, 1e-3])
XT = np.array([3.0e5, -1.0e5, 2.0e4, 0.5, -0.2, 0.1])


def test_the_weighted_pool_is_the_batch_posterior(monkeypatch):
    """A linear-Gaussian 'history' (whitened residuals (x - x_t) / s): the standing mixture is two
    slabs 3 sigmas off x_t (on either side along half the axes) and 10x too narrow, the floor
    N(x_t + 0.5 s, (1.5 s)^2) a refused fit's; the weighted pool's mean lies within 0.1 s of x_t and
    its variances within 15 % of s^2 (the exact posterior), where the particles alone are 3 s off and
    100x too narrow."""
    def linear(states, t_s, history, sensor, *, jacobian=True, prior=None, **kw):
        x = np.atleast_2d(states)
        return (x - XT) / S, None, np.ones(x.shape[0], dtype=bool)

    monkeypatch.setattr(refine, "history_residuals", linear)
    off = 3.0 * S
    mix = GaussianMixture.from_components([0.5, 0.5], np.stack([XT + off, XT + off * [1, -1, 1, -1, 1, -1]]),
                                          np.stack([np.diag((0.1 * S) ** 2)] * 2))
    parts = mix.sample(4000, np.random.default_rng(1))
    F = np.diag((1.5 * S) ** 2)
    pool, w, ess = floor_resample_pool(mix, parts, XT + 0.5 * S, F, 0.0, (), None, {"prior": None}, None,
                                       4000, np.random.default_rng(2))
    assert pool.shape == (8000, 6) and w.shape == (8000,) and w.sum() == pytest.approx(1.0)
    np.testing.assert_array_equal(pool[:4000], parts)           # the particles first, unchanged
    assert 300.0 < ess < 4000.0
    mean = w @ pool
    var = w @ (pool - mean) ** 2
    assert np.all(np.abs(mean - XT) < 0.1 * S)
    np.testing.assert_allclose(var / S ** 2, 1.0, atol=0.15)
    # the particles alone: nowhere near it (along the axes where both slabs sit 3 sigmas out)
    same = [0, 2, 4]
    assert np.all(np.abs(parts.mean(axis=0) - XT)[same] > 2.0 * S[same])
    assert np.all(parts.var(axis=0)[same] < 0.05 * S[same] ** 2)


def test_the_pool_respects_the_prior_box(monkeypatch):
    """With a box pseudo-prior (no history prior) the states outside the box weigh nothing."""
    box = refine.box_prior(type("Box", (), {"lo": XT - 2.0 * S, "hi": XT + 2.0 * S})(), 0.0)

    def linear(states, t_s, history, sensor, *, jacobian=True, prior=None, **kw):
        x = np.atleast_2d(states)
        r = (x - XT) / S
        if prior is not None:   # the box's pseudo-residuals, as history_residuals appends them
            r = np.hstack([r, prior.d - (x - prior.x_ref) @ prior.R.T])
        return r, None, np.ones(x.shape[0], dtype=bool)

    monkeypatch.setattr(refine, "history_residuals", linear)
    mix = GaussianMixture.from_components([1.0], XT[None], np.diag(S ** 2)[None])
    parts = mix.sample(2000, np.random.default_rng(3))
    pool, w, ess = floor_resample_pool(mix, parts, XT, np.diag((2.0 * S) ** 2), 0.0, (), None, {"prior": None}, box,
                                       2000, np.random.default_rng(4))
    inside = np.all(np.abs(pool - XT) <= 2.0 * S * (1 + 1e-9), axis=1)
    assert ess > 100.0 and not inside.all()
    assert np.all(w[~inside] == 0.0) and w[inside].sum() == pytest.approx(1.0)


def _run(draws, offset_sigmas, monkeypatch, min_observations=0, width=100.0):
    """Four updates of the default filter (NPART particles: at 500 the batch weights' ESS is 48, below
    the gate's 50) with the refit at update 4 replaced by a refusal whose floor is ``width`` x the
    inner posterior's variance along its narrowest direction and whose mean lies ``offset_sigmas``
    posterior sigmas out along it (test_floor_beyond_cap's :func:`run_refused_at_update_4`; the
    arc-length condition ``floor_beyond_cap_min_observations`` at ``min_observations``: 0 lets four
    observations count); the tested gate (``floor_beyond_cap_level``) off, so only the resampling can
    change the step.  Returns the state, the last step's info and the filter's generator."""
    return run_refused_at_update_4(
        monkeypatch, dict(floor_beyond_cap_level=1.0, floor_resample_draws=draws,
                          floor_beyond_cap_min_observations=min_observations),
        offset_sigmas, n_particles=NPART, width=width)


def test_the_stage_resamples_only_where_the_gate_holds(monkeypatch):
    """Through RefineStage.update (real inner stages and batch likelihood of the four observations,
    the refit's verdict substituted): a floor 100x wider than the posterior along one direction (beyond
    the cap of 9), its mean 2 posterior sigmas out (one solution), replaces the posterior by the
    resampled batch posterior (``floor_resampled_ess`` set, new particles, no widening) and leaves the
    filter's generator where the run without it leaves it; with the setting off, below the arc length
    (32) or with the fit's mean 300 sigmas out (another solution) the state is the run without it bit
    for bit."""
    assert RefineConfig().floor_resample_draws == 0
    st_off, info_off, rng_off = _run(0, 2.0, monkeypatch)
    assert info_off.floor_resampled_ess is None and info_off.refine_widening == 1.0
    st, info, rng = _run(2000, 2.0, monkeypatch)
    assert info.refined is False and info.floor_resampled_ess is not None
    assert info.floor_resampled_ess >= refine.PARTICLE_CHECK_MIN_ESS
    assert info.refine_widening == 1.0 and info.cover_floor_factor is None
    assert st.particles.shape == st_off.particles.shape and not np.array_equal(st.particles, st_off.particles)
    assert rng.bit_generator.state == rng_off.bit_generator.state      # nothing drawn from the filter's stream
    for offset, mobs in ((2.0, 32), (300.0, 0)):
        st_no, info_no, rng_no = _run(2000, offset, monkeypatch, min_observations=mobs)
        assert info_no.floor_resampled_ess is None
        np.testing.assert_array_equal(st_no.particles, st_off.particles)
        np.testing.assert_array_equal(st_no.mixture.covs, st_off.mixture.covs)
        assert rng_no.bit_generator.state == rng_off.bit_generator.state


def test_config_validates_the_draws():
    with pytest.raises(ValueError):
        RefineConfig(floor_resample_draws=-1)
