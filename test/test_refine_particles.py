"""The accepted refit checked against the filter's own particles (filters/refine.py
``particle_spread``, ``RefineConfig.particle_check``): the batch posterior importance-sampled on
the particles (likelihood of every observation so far over the particles' own density) must not
spread beyond the fit's covariance.

Independent references: on the paper's NRHO after 8 observations the fit is nearly linear, so the
batch posterior is the Laplace Gaussian ``N(x*, (J^T J)^-1)`` (its second moment is the Laplace
covariance: factor 1 within the importance sampler's noise); and the real sky's seed-23 fit after
four observations, whose truth lies 11 Laplace sigmas away along a curved chi2 valley (chi2 8.1
there against 0.15 at the fit), must be refused (slow test).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from hpgm_ros.filters import refine
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import PARTICLE_CHECK_MIN_ESS, RefineConfig, particle_spread, refine_mixture
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

TOL = dict(rtol=1e-10, atol=1e-12)
HR = dict(TOL, dynamics=None, model_for=None, prior=None)


@functools.lru_cache(maxsize=1)
def _nrho10():
    sc = build_scenario("nrho", seed=10)
    obs = list(sc.observations)[:8]
    t = np.array([o.t_s for o in obs])
    return obs, t, sc.truth_eci(t), AzElModel(sc.site, sc.model)


@functools.lru_cache(maxsize=1)
def _fits():
    obs, t, truth, sensor = _nrho10()
    plain = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(cover_sigma=0.0), **TOL)
    covered = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(), **TOL)
    return obs, t, sensor, plain, covered


def test_the_batch_posterior_on_particles_is_the_laplace_gaussian_where_the_fit_is_linear():
    """Particles from a proposal 2x wider (in variance) than the Laplace Gaussian, weighted by the
    batch likelihood over that proposal: their effective sample size is the Gaussian one,
    N ((2 s^2 - 1)^(1/2) / s^2)^6 = 0.42 N for s^2 = 2, their second moment about x* is the Laplace
    covariance (the largest generalized eigenvalue within 25 %), and a covariance claiming 16x
    less variance is flagged by ~16x."""
    obs, t, sensor, plain, _ = _fits()
    x, P = plain.means[0], plain.covs[0]
    q = GaussianMixture.from_components([1.0], x[None], (2.0 * P)[None])
    parts = q.sample(2000, np.random.default_rng(5))
    f, ess, control = particle_spread(x, P, parts, q, t[-1], obs, sensor, HR)
    assert ess == pytest.approx(2000 * (np.sqrt(3.0) / 2.0) ** 6, rel=0.2) and 0.8 < f < 1.25
    assert 0.8 < control < 1.25     # q is the particles' density: the control is 1 up to sampling noise
    f16, _, _ = particle_spread(x, P / 16.0, parts, q, t[-1], obs, sensor, HR)
    assert f16 == pytest.approx(16.0 * f, rel=1e-9)
    # a fixed stride of at most max_particles of them: 500 of 2000, no random draw
    f500, ess500, _ = particle_spread(x, P, parts, q, t[-1], obs, sensor, HR, max_particles=500)
    assert f500 == particle_spread(x, P, parts[::4], q, t[-1], obs, sensor, HR)[0] and ess500 < ess


def test_the_control_factor_measures_a_proposal_that_is_not_the_particles_density():
    """Particles drawn 4x wider (in variance) than the mixture ``q`` that is said to be their
    density: the control factor (the fit's own Gaussian as the target) rises above 1 as the factor
    itself does (far more: a proposal that understates the cloud's tails biases the check toward
    refusing), so the refusal bound scales with it; with the right ``q`` both are near 1."""
    obs, t, sensor, plain, _ = _fits()
    x, P = plain.means[0], plain.covs[0]
    q = GaussianMixture.from_components([1.0], x[None], (2.0 * P)[None])
    wide = GaussianMixture.from_components([1.0], x[None], (8.0 * P)[None]).sample(2000, np.random.default_rng(8))
    f, _, control = particle_spread(x, P, wide, q, t[-1], obs, sensor, HR)
    assert control > 1.5 and f > control   # both rise: the bound scales with the control
    f_ok, _, c_ok = particle_spread(x, P, wide, GaussianMixture.from_components([1.0], x[None], (8.0 * P)[None]),
                                    t[-1], obs, sensor, HR)
    assert c_ok < 1.6 and f_ok < 2.0       # a 4x wider proposal: few effective particles, noisier


def test_an_accepted_fit_consistent_with_the_particles_is_unchanged_bit_for_bit():
    """NRHO seed 10's first accepted refit (8 observations; the covering fired, so the check runs):
    with the filter's particles (here drawn from a proposal around the fit) it is the same fit
    as without them, and its factor is recorded."""
    obs, t, sensor, plain, covered = _fits()
    assert covered.inflation > RefineConfig().cover_min_inflation and np.isnan(covered.spread)
    q = GaussianMixture.from_components([1.0], plain.means, 4.0 * plain.covs)
    parts = q.sample(2000, np.random.default_rng(6))
    chk = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, RefineConfig(), particles=parts, proposal=q, **TOL)
    assert chk.reason == "" and chk.spread < 1.5
    ref = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, RefineConfig(), **TOL)
    np.testing.assert_array_equal(chk.covs, ref.covs)
    np.testing.assert_array_equal(chk.means, ref.means)
    off = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, RefineConfig(particle_check=0), particles=parts,
                         proposal=q, **TOL)
    assert np.isnan(off.spread)
    np.testing.assert_array_equal(off.covs, ref.covs)


def test_a_fit_the_particles_spread_far_beyond_is_refused_with_its_floor(monkeypatch):
    """The refusal's wiring (the factor itself is measured above and on the real sky below): a factor
    above ``particle_max_spread`` with an effective sample size of at least
    ``PARTICLE_CHECK_MIN_ESS`` refuses the fit (no components) and hands the fit's batch posterior on
    as the floor the kept posterior must cover; with fewer effective particles, or below the
    bound, the fit stands as it was."""
    obs, t, sensor, plain, covered = _fits()
    q = GaussianMixture.from_components([1.0], plain.means, 2.0 * plain.covs)
    parts = q.sample(200, np.random.default_rng(7))
    got = {}

    def fake(mean, cov, particles, proposal, *a, **k):
        got["args"] = (mean, cov, particles)
        return got["ret"]

    monkeypatch.setattr(refine, "particle_spread", fake)
    cfg = RefineConfig()
    got["ret"] = (cfg.particle_max_spread * 1.01, PARTICLE_CHECK_MIN_ESS, 0.9)
    res = refine_mixture(np.ones(1), plain.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
    assert res.weights is None and res.reason.startswith("the batch likelihood spreads beyond the fit")
    assert res.spread == got["ret"][0] and res.floor is not None
    np.testing.assert_allclose(res.floor[1], covered.covs[0], rtol=1e-6)
    # the check is made against the fit it would accept, on the particles it was given
    np.testing.assert_allclose(got["args"][1], covered.covs[0], rtol=1e-6)
    assert got["args"][2] is parts
    no_floor = refine_mixture(np.ones(1), plain.means, t[-1], obs, sensor, RefineConfig(floor_refused=False),
                              particles=parts, proposal=q, **TOL)
    assert no_floor.weights is None and no_floor.floor is None
    # too few effective particles; at the bound; above the bound but within bound x control
    for ret in ((cfg.particle_max_spread * 1.01, PARTICLE_CHECK_MIN_ESS - 1.0, 1.0), (cfg.particle_max_spread, 1e3, 1.0),
                (cfg.particle_max_spread * 1.9, 1e3, 2.0)):
        got["ret"] = ret
        kept = refine_mixture(np.ones(1), plain.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
        assert kept.reason == "" and kept.spread == ret[0]
        np.testing.assert_allclose(kept.covs[0], covered.covs[0], rtol=1e-6)


def test_config_validates_the_particle_check():
    with pytest.raises(ValueError):
        RefineConfig(particle_check=-1)
    with pytest.raises(ValueError):
        RefineConfig(particle_max_spread=float("nan"))
    with pytest.raises(ValueError):
        RefineConfig(particle_max_spread=0.5)


@pytest.mark.slow
def test_real_sky_four_observation_fit_narrower_than_its_likelihood_is_refused():
    """The real sky (NRHO, IERS, ephemeris dynamics, az/el, 2027-01-21T22:00Z), seed 23, 2,000
    particles: the refit after four observations was accepted at 0.08x the CRLB on every axis
    (NEES 22.5, HPD 0.9990); the particle check refuses it and the filter's posterior, widened to the
    fit's floor, contains the truth (HPD < 0.99, NEES < 22.46 at updates 4-6)."""
    from hpgm_ros.analysis.experiment import run_experiment

    doc = run_experiment("nrho", "hpgm-refine", 2000, 23, max_observations=6, metric_samples=2000,
                         epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="ephemeris", angles="azel")
    s4 = doc["steps"][3]
    assert s4["refined"] is False and s4["refine_reason"].startswith("the batch likelihood spreads beyond the fit")
    for s in doc["steps"][3:6]:
        assert s["truth_hpd"] < 0.99 and s["nees"] < 22.46
