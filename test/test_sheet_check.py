"""The second update's check against the exact two-observation posterior (``pgm2.sheet_check_mass``,
filters/two_obs.py: ``mass_above_level``, ``density_matched_weights``, ``sheet_mixture``).

Independent references: a mixture's own draws lie above its level ``L`` with probability ``1 - L``
(the definition of the HPD level); density matching reproduces a mixture's weights exactly when the
target is that mixture's density; and a run where the check keeps the PGM-II mixture is the run
without the check, step for step (the exact posterior's draws come from a generator jumped ahead of
the filter's, which does not advance).
"""
from __future__ import annotations

import functools

import numpy as np
import pytest

from hpgm_ros.analysis.experiment import run_experiment
from hpgm_ros.filters import stages
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm2 import PGM2Config
from hpgm_ros.filters.two_obs import density_matched_weights, mass_above_level

RUNTIME_KEYS = ("runtime_s", "metrics_runtime_s", "sheet_mass_above", "sheet_replaced", "sheet_skipped")


def _mixture(weights=(0.3, 0.7)):
    means = np.array([[0.0, 0.0], [4.0, 1.0]])
    covs = np.array([np.diag([1.0, 0.25]), [[2.0, 0.5], [0.5, 1.0]]])
    return GaussianMixture(np.asarray(weights, dtype=float), means, covs)


def test_own_draws_lie_above_a_level_with_one_minus_its_probability():
    mix = _mixture()
    rng = np.random.default_rng(5)
    own, x = mix.sample(20000, rng), mix.sample(20000, rng)
    w = np.full(x.shape[0], 1.0 / x.shape[0])
    for level in (0.9, 0.99):
        tol = 4.0 * np.sqrt(level * (1 - level) / 20000) + 2e-3   # both samples' binomial noise
        assert mass_above_level(mix, own, x, w, level) == pytest.approx(1.0 - level, abs=tol)
    assert mass_above_level(mix, own, x + 40.0, w) == pytest.approx(1.0)


def test_density_matching_recovers_a_mixtures_weights_and_weights_a_long_piece_up():
    mix = _mixture()
    x = mix.sample(500, np.random.default_rng(6))
    flat = _mixture((0.5, 0.5))
    np.testing.assert_allclose(density_matched_weights(flat, x, mix.logpdf(x)), [0.3, 0.7], atol=1e-6)
    # a target flat along a line (x uniform on [-2, 2], sigma 0.1 across it) covered by two pieces as
    # thin across it as the target, one short (x variance 0.3), one long (1.2): equal shares of the
    # points, but the long piece spreads its weight thinner along the line and needs more of it for
    # the same density there (symmetric pieces: equal weights)
    rng = np.random.default_rng(7)
    pts = np.column_stack([rng.uniform(-2.0, 2.0, 2000), 0.1 * rng.standard_normal(2000)])
    log_target = -0.5 * (pts[:, 1] / 0.1) ** 2

    def pieces(vx):
        return GaussianMixture(np.array([0.5, 0.5]), np.array([[-1.0, 0.0], [1.0, 0.0]]),
                               np.array([np.diag([vx[0], 0.01]), np.diag([vx[1], 0.01])]))

    np.testing.assert_allclose(density_matched_weights(pieces((0.3, 0.3)), pts, log_target), [0.5, 0.5], atol=1e-3)
    w = density_matched_weights(pieces((0.3, 1.2)), pts, log_target)
    assert w[1] > 1.8 * w[0]


def _l2_run(mass: float, keep: float = PGM2Config().sheet_keep_share) -> dict:
    over = {"pgm2": {"sheet_check_mass": mass, "sheet_keep_share": keep}}
    return run_experiment("l2", method="hpgm-refine", particles=1000, seed=11, max_observations=2, metric_samples=2000,
                          config_overrides=over)


@functools.lru_cache(maxsize=None)
def _l2_update2(mass: float, keep: float = PGM2Config().sheet_keep_share):
    return _l2_run(mass, keep)["steps"]


def _without(step: dict, keys=RUNTIME_KEYS) -> dict:
    return {k: v for k, v in step.items() if k not in keys}


def test_the_check_is_on_by_default_and_keeps_the_run_where_it_does_not_fire():
    assert PGM2Config().sheet_check_mass == 0.005
    off, kept = _l2_update2(1.0), _l2_update2(0.99)
    assert all(s["sheet_replaced"] is None and s["sheet_mass_above"] is None and s["sheet_skipped"] is None
               for s in off)
    assert kept[1]["sheet_replaced"] is False and 0.0 <= kept[1]["sheet_mass_above"] < 0.99
    assert kept[1]["sheet_skipped"] is None   # a verdict: the share is below the threshold
    for a, b in zip(off, kept, strict=True):
        assert _without(a) == _without(b)


def test_where_it_fires_the_exact_posterior_holds_the_truth():
    """L2 seed 11, 1,000 particles: the PGM-II mixture puts the truth above HPD 0.999 and leaves more
    than 0.5 % of the exact mass above its own 0.999 level; the replaced mixture holds the truth
    (level below 0.99: 0.454 measured, NEES 31.6 -> 3.4, with the default ``sheet_keep_share``; the
    pool's mixture alone 0.834, 1.7)."""
    off, on = _l2_update2(1.0), _l2_update2(0.005)
    assert off[1]["truth_hpd"] > 0.999
    assert on[1]["sheet_replaced"] is True and on[1]["sheet_mass_above"] > 0.005 and on[1]["sheet_skipped"] is None
    assert on[1]["truth_hpd"] < 0.99 and on[1]["nees"] < off[1]["nees"]
    assert on[0] == {**off[0], "runtime_s": on[0]["runtime_s"], "metrics_runtime_s": on[0]["metrics_runtime_s"]}


def _raise(exc):
    def fail(*args, **kwargs):
        raise exc("injected")
    return fail


@pytest.mark.parametrize("name, fault, reason", [
    ("two_observation_posterior", _raise(np.linalg.LinAlgError), "pool: LinAlgError"),
    ("mass_above_level", _raise(FloatingPointError), "share: FloatingPointError"),
    ("mass_above_level", lambda *a, **k: float("nan"), "share: non-finite"),
    ("sheet_mixture", _raise(ZeroDivisionError), "mixture: ZeroDivisionError"),
])
def test_a_numerical_failure_of_the_check_keeps_the_run_without_it_and_says_why(monkeypatch, name, fault, reason):
    """Seed 11 fires (previous test), so a failure at every stage of the check is reached; each keeps
    the PGM-II mixture: every step equals the no-check run's, and update 2 names the failure."""
    monkeypatch.setattr(stages, name, fault)
    failed, off = _l2_run(0.005)["steps"], _l2_update2(1.0)
    assert failed[1]["sheet_replaced"] is False and failed[1]["sheet_skipped"] == reason
    assert [_without(s) for s in failed] == [_without(s) for s in off]
    assert failed[0]["sheet_skipped"] is None


def test_a_programming_error_in_the_check_is_not_swallowed(monkeypatch):
    monkeypatch.setattr(stages, "sheet_mixture", _raise(TypeError))
    res = _l2_run(0.005)
    assert res["failed_at_step"] is not None and "TypeError" in res["error"]


def test_the_replacement_keeps_a_share_of_the_pgm2_mixture():
    """The defensive mixture (``sheet_keep_share``, 0.5 by default): where the check replaces, the
    PGM-II mixture's components stay beside the pool's, so the replacement has more components than
    the pool's mixture alone (its own clustering of the same pool: the same draws, so the same
    pieces) by the PGM-II mixture's count, and it still holds the truth."""
    assert 0.0 < PGM2Config().sheet_keep_share < 1.0
    off, alone, kept = _l2_update2(1.0), _l2_update2(0.005, 0.0), _l2_update2(0.005, 0.5)
    assert alone[1]["sheet_replaced"] is True and kept[1]["sheet_replaced"] is True
    assert kept[1]["sheet_mass_above"] == alone[1]["sheet_mass_above"]   # the check itself is the same
    assert kept[1]["n_components"] == alone[1]["n_components"] + off[1]["n_components"]
    assert kept[1]["truth_hpd"] < 0.99 and kept[1]["nees"] < off[1]["nees"]
    with pytest.raises(ValueError, match="sheet_keep_share"):
        PGM2Config(sheet_keep_share=1.0)


def test_below_a_thousand_particles_the_check_is_skipped_and_says_so():
    """With N particles a calibrated mixture has 1/(N+1) of its mass above its own 0.999 level as
    measured with them (0.005 at 200: the threshold), so the check needs N >= 1,000; below it the run
    is the one without the check and update 2 says why."""
    def run(mass):
        return run_experiment("l2", method="hpgm-refine", particles=500, seed=11, max_observations=2,
                              metric_samples=500, config_overrides={"pgm2": {"sheet_check_mass": mass}})["steps"]
    on, off = run(0.005), run(1.0)
    assert on[1]["sheet_replaced"] is False and "cannot resolve the 0.999 level" in on[1]["sheet_skipped"]
    assert on[1]["sheet_mass_above"] is None
    assert [_without(s) for s in on] == [_without(s) for s in off]
