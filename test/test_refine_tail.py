"""The tail check of an accepted refit of few observations (filters/refine.py ``particle_tail``,
``RefineConfig.tail_check_level``): the batch posterior importance-sampled on the filter's own
particles must not hold many times the Gaussian's mass beyond the fit's ellipsoid.

Independent references: on the paper's NRHO after 8 observations the fit is nearly linear, so the
batch posterior is the Laplace Gaussian and the mass beyond its ``level`` ellipsoid is ``1 - level``
(the chi-square(6) tail; a covariance claiming 4x less variance leaves ``P(chi2_6 > q / 4)`` outside,
computed exactly by scipy); and the real sky's RA/Dec NRHO (2027-02-19T23:00Z) seed 23 after four
observations, whose batch posterior (measured by 100,000 draws of a wide proposal: 1.55 % of its
mass beyond the fit's 0.999 ellipsoid, the truth among it at chi2 15.3 against 2.0 at the fit) the
accepted fit did not describe, must be refused.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2
from test_refine_particles import HR, TOL, _fits  # the same NRHO seed-10 fits

from hpgm_ros.filters import refine
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.refine import PARTICLE_CHECK_MIN_ESS, PARTICLE_TAIL_MIN_ESS, RefineConfig, particle_tail, refine_mixture


def test_the_tail_of_a_linear_fit_is_the_gaussian_one():
    """Particles from a proposal 2x wider (in variance) than the Laplace Gaussian, weighted by the
    batch likelihood over it: the mass beyond the fit's 0.99 ellipsoid is the chi-square(6) tail
    0.01 (within the sampler's noise), as the control's is; against a covariance 4x too small the
    mass outside is the exact P(chi2_6 > q / 4)."""
    obs, t, sensor, plain, _ = _fits()
    x, P = plain.means[0], plain.covs[0]
    q = GaussianMixture.from_components([1.0], x[None], (2.0 * P)[None])
    parts = q.sample(3000, np.random.default_rng(5))
    mass, ess, control, tail_ess = particle_tail(x, P, parts, q, t[-1], obs, sensor, HR, max_particles=3000, level=0.99)
    assert ess > 800 and 0.004 < mass < 0.02 and 0.004 < control < 0.02 and tail_ess > 5
    narrow, _, _, narrow_ess = particle_tail(x, P / 4.0, parts, q, t[-1], obs, sensor, HR, max_particles=3000, level=0.99)
    assert narrow == pytest.approx(chi2.sf(chi2.ppf(0.99, 6) / 4.0, 6), abs=0.03) and narrow_ess > 100
    # the bound the filter applies: a linear fit passes it with a wide margin, the narrow one does not
    cfg = RefineConfig()
    bound = cfg.tail_max_ratio * max(0.01, control)
    assert mass < bound < narrow


def _wired(monkeypatch, ret):
    """``refine_mixture`` on the NRHO seed-10 fit (8 observations, covering fired) with
    ``particle_spread`` passing and ``particle_tail`` returning ``ret``; the calls it made."""
    obs, t, sensor, plain, covered = _fits()
    q = GaussianMixture.from_components([1.0], plain.means, 2.0 * plain.covs)
    parts = q.sample(200, np.random.default_rng(7))
    calls = []

    def fake(mean, cov, particles, proposal, *a, **k):
        calls.append((mean, cov, particles, a, k))
        return ret

    monkeypatch.setattr(refine, "particle_spread", lambda *a, **k: (1.0, 1e3, 1.0))
    monkeypatch.setattr(refine, "particle_tail", fake)
    return obs, t, sensor, covered, q, parts, calls


def test_a_fit_whose_tail_lies_outside_is_refused_with_its_floor(monkeypatch):
    """The refusal's wiring: a tail mass above ``tail_max_ratio`` x max(1 - level, control) with an
    effective sample size of at least ``PARTICLE_CHECK_MIN_ESS`` (``PARTICLE_TAIL_MIN_ESS`` in the
    tail) refuses the fit of few
    observations and hands its batch posterior on as the floor; the check is made against the fit
    it would accept, on the particles it was given, at the configured level."""
    cfg = RefineConfig()
    obs, t, sensor, covered, q, parts, calls = _wired(monkeypatch, (0.02, PARTICLE_CHECK_MIN_ESS, 2e-4, PARTICLE_TAIL_MIN_ESS))
    res = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
    assert res.weights is None and res.reason.startswith("the batch posterior's tail lies beyond the fit")
    assert res.tail == 0.02 and res.floor is not None
    np.testing.assert_allclose(res.floor[1], covered.covs[0], rtol=1e-6)
    mean, cov, particles, a, k = calls[0]
    np.testing.assert_allclose(cov, covered.covs[0], rtol=1e-6)
    assert particles is parts and a[-1] == cfg.tail_check_level


def test_a_fit_the_tail_check_does_not_refuse_is_unchanged_bit_for_bit(monkeypatch):
    """At or below the bound, with too few effective particles (overall or beyond the ellipsoid), over more observations than
    ``tail_check_max_observations``, or with the check off: the fit stands exactly as without the
    check (and with the check off, or beyond the observation limit, it is not even measured)."""
    obs, t, sensor, _, q, _, _ = _wired(monkeypatch, None)
    ref = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, RefineConfig(), **TOL)   # no particles: no check
    for ret, cfg, measured in (
            ((0.005, 1e3, 2e-4, 50.0), RefineConfig(), True),                          # at the bound (5 x 0.001)
            ((0.05, 1e3, 0.02, 50.0), RefineConfig(), True),                           # within 5 x the control
            ((0.05, PARTICLE_CHECK_MIN_ESS - 1.0, 2e-4, 50.0), RefineConfig(), True),  # too few effective particles
            ((0.05, 1e3, 2e-4, PARTICLE_TAIL_MIN_ESS - 1.0), RefineConfig(), True),   # ... in the tail
            ((0.05, 1e3, 2e-4, 50.0), RefineConfig(tail_check_max_observations=7), False),
            ((0.05, 1e3, 2e-4, 50.0), RefineConfig(tail_check_level=0.0), False),
            ((0.05, 1e3, 2e-4, 50.0), RefineConfig(tail_check_level=1.0), False)):
        obs, t, sensor, covered, q, parts, calls = _wired(monkeypatch, ret)
        kept = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
        assert kept.reason == "" and np.isnan(kept.tail) and bool(calls) is measured
        np.testing.assert_array_equal(kept.covs, ref.covs)
        np.testing.assert_array_equal(kept.means, ref.means)


def test_config_validates_the_tail_check():
    for bad in (dict(tail_check_level=-0.1), dict(tail_check_level=1.5), dict(tail_check_level=float("nan")),
                dict(tail_max_ratio=0.5), dict(tail_max_ratio=float("nan")), dict(tail_check_max_observations=-1)):
        with pytest.raises(ValueError):
            RefineConfig(**bad)


def _real_sky(seed: int, epoch_utc: str, angles: str, max_observations: int, **overrides):
    """One real-sky NRHO run (IERS frames, ephemeris dynamics, 2,000 particles) with refine overrides."""
    from hpgm_ros.analysis.experiment import run_experiment

    return run_experiment("nrho", "hpgm-refine", 2000, seed, config_overrides=overrides or None,
                          max_observations=max_observations, metric_samples=2000, epoch_utc=epoch_utc,
                          frames="iers", dynamics="ephemeris", angles=angles)


def _seed23(max_observations: int, **overrides):
    return _real_sky(23, "2027-02-19T23:00:00Z", "radec", max_observations, **overrides)


@pytest.mark.slow
def test_real_sky_four_observation_fit_whose_tail_lies_outside_is_refused():
    """The real sky (NRHO, IERS, ephemeris dynamics, RA/Dec, 2027-02-19T23:00Z), seed 23, 2,000
    particles: the refit after four observations passed the particle check (second moment 1.33x
    the fit's) and was accepted (truth HPD 0.998, NEES 21.0); the tail check refuses it (its step
    says so in ``refine_tail``) and the filter's posterior contains the truth."""
    s4 = _seed23(4)["steps"][3]
    assert s4["refined"] is False and s4["refine_reason"].startswith("the batch posterior's tail lies beyond the fit")
    assert s4["refine_tail"] > 5 * (1 - 0.999)
    assert s4["truth_hpd"] < 0.99 and s4["nees"] < 22.46


@pytest.mark.slow
def test_real_sky_four_observation_refusal_keeps_the_next_updates_consistent():
    """The same run to ten observations: with the fit accepted at update 4 (the check off) the truth
    sat above HPD 0.999 at updates 6-9 (the one Gaussian's particles had lost the batch posterior's
    tail); refused, it stays below 0.999 at every update 4-10, and only update 4 fires."""
    on, off = _seed23(10), _seed23(10, refine={"tail_check_level": 0.0})
    assert max(s["truth_hpd"] for s in off["steps"][3:10]) > 0.999    # the defect, as measured
    assert [s["index"] for s in on["steps"] if s.get("refine_tail") is not None] == [4]
    for s in on["steps"][3:10]:
        assert s["truth_hpd"] <= 0.999


# ---- the tail check's mode search (``RefineConfig.tail_mode_starts``, ``refine.particle_modes``) ----

def test_a_linear_fit_has_no_other_minimum_among_the_particles():
    """On the nearly linear NRHO seed-10 fit (8 observations) every start from the particles of
    lowest chi2 returns to the fit: no other minimum, no mass outside."""
    obs, t, sensor, plain, covered = _fits()
    q = GaussianMixture.from_components([1.0], plain.means, 4.0 * plain.covs)
    parts = q.sample(400, np.random.default_rng(11))
    mass, n, best = refine.particle_modes(covered.means[0], covered.covs[0], plain.means, plain.covs,
                                          np.array([plain.chi2]), parts, t[-1], obs, sensor, RefineConfig(), HR)
    assert mass == 0.0 and n == 0 and np.isnan(best)


def _wired_modes(monkeypatch, ret):
    """As ``_wired`` with the tail check passing and ``particle_modes`` returning ``ret``."""
    obs, t, sensor, covered, q, parts, _ = _wired(monkeypatch, (1e-4, 1e3, 2e-4, 50.0))
    calls = []

    def fake(*a, **k):
        calls.append((a, k))
        return ret

    monkeypatch.setattr(refine, "particle_modes", fake)
    return obs, t, sensor, covered, q, parts, calls


def test_a_fit_with_another_minimum_beyond_it_is_refused_with_its_floor(monkeypatch):
    """Another minimum holding more than ``tail_max_ratio`` x (1 - level) of the Laplace mass refuses
    the fit of few observations (``RefinedMixture.modes`` says how much) and hands on its floor;
    the search is made from the particles it was given, against the fit it would accept."""
    cfg = RefineConfig()
    obs, t, sensor, covered, q, parts, calls = _wired_modes(monkeypatch, (0.2, 1, 10.8))
    res = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
    assert res.weights is None and res.reason.startswith("the batch likelihood has another minimum beyond the fit")
    assert res.modes == 0.2 and np.isnan(res.tail) and res.floor is not None
    np.testing.assert_allclose(res.floor[1], covered.covs[0], rtol=1e-6)
    (a, k), = calls
    np.testing.assert_allclose(a[1], covered.covs[0], rtol=1e-6)
    assert a[5] is parts and a[9] is cfg


def test_a_fit_the_mode_search_does_not_refuse_is_unchanged_bit_for_bit(monkeypatch):
    """At the bound (5 x 0.001), with the search off, or beyond the observation limit the fit stands
    exactly as without it (off or beyond the limit: the search does not run)."""
    obs, t, sensor, _, q, _, _ = _wired(monkeypatch, None)
    ref = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, RefineConfig(), **TOL)
    for ret, cfg, measured in (((0.005, 1, 10.0), RefineConfig(), True),
                               ((0.0, 0, float("nan")), RefineConfig(), True),
                               ((0.5, 1, 10.0), RefineConfig(tail_mode_starts=0), False),
                               ((0.5, 1, 10.0), RefineConfig(tail_check_max_observations=7), False),
                               ((0.5, 1, 10.0), RefineConfig(tail_check_level=0.0), False)):
        obs, t, sensor, covered, q, parts, calls = _wired_modes(monkeypatch, ret)
        kept = refine_mixture(np.ones(1), q.means, t[-1], obs, sensor, cfg, particles=parts, proposal=q, **TOL)
        assert kept.reason == "" and np.isnan(kept.modes) and bool(calls) is measured
        np.testing.assert_array_equal(kept.covs, ref.covs)
        np.testing.assert_array_equal(kept.means, ref.means)


def test_config_validates_the_mode_search():
    with pytest.raises(ValueError):
        RefineConfig(tail_mode_starts=-1)


def _seed61(max_observations: int, **overrides):
    return _real_sky(61, "2027-01-21T22:00:00Z", "azel", max_observations, **overrides)


@pytest.mark.slow
def test_real_sky_four_observation_fit_beside_another_minimum_is_refused():
    """The real sky (NRHO, IERS, ephemeris dynamics, az/el, 2027-01-21T22:00Z), seed 61, 2,000
    particles: the refit after four observations (chi2 2.97) was accepted by both particle checks
    (their weights' ESS 3: the filter's particles lie far from the fit) while the truth sat at NEES
    42.9; the batch likelihood has a second minimum (chi2 10.8, the truth at d2 4.9 under its
    Laplace covariance).  Accepted with the search off, the truth stays above HPD 0.999 at updates
    4-8; refused (``refine_modes``: only update 4 fires), it stays below 0.999 at every update 4-9."""
    on, off = _seed61(9), _seed61(9, refine={"tail_mode_starts": 0})
    assert min(s["truth_hpd"] for s in off["steps"][3:8]) > 0.999      # the defect, as measured
    s4 = on["steps"][3]
    assert s4["refined"] is False and s4["refine_reason"].startswith("the batch likelihood has another minimum")
    assert s4["refine_modes"] > 5 * (1 - 0.999) and s4["refine_tail"] is None
    assert [s["index"] for s in on["steps"] if s.get("refine_modes") is not None] == [4]
    for s in on["steps"][3:9]:
        assert s["truth_hpd"] <= 0.999
    assert s4["nees"] < 22.46
