"""The PGM-I update where the angles are nonlinear across a component (the PGM-II fallback).

A component 50,000 km wide across the line of sight of a target 360,000 km away spans ~8 deg of
sky: a Kalman gain maps its particles onto a Gaussian that misses the 1.5-arcsec observation by
many sigma (an overconfident, misplaced posterior).  The stage measures that
(:func:`~hpgm_ros.filters.pgm1.linearization_error`) and updates such a prior by PGM-II instead.
"""
import math

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.hpgm import FilterConfig, schedule_for
from hpgm_ros.filters.metrics import truth_hpd
from hpgm_ros.filters.pgm1 import EnKF, PGM1Config, linearization_error
from hpgm_ros.filters.stages import FilterState, PGM1Stage, PGM2Stage, StepContext
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

SENSOR = AzElModel()
T_S = 7200.0
TRUTH = np.array([-250000.0, 200000.0, 90000.0, -0.4, 0.6, 0.1])
SIG = np.array([1.5, 1.5]) * ARCSEC_RAD


def _case(spread_km: float, seed: int = 3):
    rng = np.random.default_rng(seed)
    n = 3000
    parts = TRUTH + rng.standard_normal((n, 6)) * np.array([spread_km] * 3 + [spread_km * 1e-5] * 3)
    cr = cluster_particles(parts, rng, n_components=2, min_points=20)
    state = FilterState(T_S, 2, parts, cr.labels, cr.mixture)
    z = SENSOR.predict(TRUTH, T_S) + rng.standard_normal(2) * SIG
    ctx = StepContext(3, SENSOR, FilterConfig(n_particles=n, n_components=2).ensemble())
    return state, AnglesMeasurement(T_S, z, SIG), ctx, rng


def _median_miss(state, meas):
    r = SENSOR.residual(meas.z, SENSOR.predict(state.particles, T_S)) / SIG
    return float(np.median(np.hypot(r[:, 0], r[:, 1])))


def _share_within(mixture, meas, k):
    x = mixture.sample(4000, np.random.default_rng(7))
    r = SENSOR.residual(meas.z, SENSOR.predict(x, T_S)) / SIG
    return float(np.mean(np.hypot(r[:, 0], r[:, 1]) < k))


def test_linearization_error_is_small_when_linear_and_large_when_not():
    state, meas, _, _ = _case(30.0)
    assert np.nanmax(linearization_error(state.mixture, state.particles, state.labels, meas, SENSOR)) < 0.05
    state, meas, _, _ = _case(50_000.0)
    assert np.nanmin(linearization_error(state.mixture, state.particles, state.labels, meas, SENSOR)) > 100.0


def test_nonlinear_component_falls_back_to_pgm2_and_stays_honest():
    state, meas, ctx, rng = _case(50_000.0)
    kalman = PGM1Stage(EnKF(), "transform")
    old, old_info = kalman.update(state, meas, np.random.default_rng(1), ctx)
    honest = PGM1Stage(EnKF(), "transform", fallback=PGM2Stage(), max_linearization_error=1.0)
    new, info = honest.update(state, meas, np.random.default_rng(1), ctx)
    assert old_info.stage == "pgm1" and info.stage == "pgm2"
    assert info.linearization_error > 100.0 and info.nonlinear_share == pytest.approx(1.0)
    # the Kalman update's particles miss the observation by many sigma; PGM-II's fit it
    assert _median_miss(old, meas) > 5.0
    assert _median_miss(new, meas) < 3.0
    # the posterior mixtures themselves: the exact posterior puts ~99 % of its mass within 3 sigma of
    # the observation (chi-square(2) of the residual, the prior being nearly flat across it)
    inside_old, inside_new = (_share_within(m.mixture, meas, 3.0) for m in (old, new))
    assert inside_old < 0.5 and inside_new > 0.9
    assert truth_hpd(new.mixture, TRUTH, np.random.default_rng(5)) < 0.999


def test_linear_component_keeps_the_kalman_update_bit_for_bit():
    state, meas, ctx, _ = _case(30.0)
    plain = PGM1Stage(EnKF(), "transform")
    honest = PGM1Stage(EnKF(), "transform", fallback=PGM2Stage(), max_linearization_error=1.0)
    a, ia = plain.update(state, meas, np.random.default_rng(1), ctx)
    b, ib = honest.update(state, meas, np.random.default_rng(1), ctx)
    assert ib.stage == "pgm1" and ib.nonlinear_share == 0.0 and ib.linearization_error < 0.05
    assert np.array_equal(a.particles, b.particles) and np.array_equal(a.mixture.covs, b.mixture.covs)


def test_fallback_is_the_default_of_hpgm_refine_only():
    assert FilterConfig().max_linearization_error == 1.0
    assert FilterConfig(method="hpgm").max_linearization_error == math.inf
    assert FilterConfig(method="hpgm", pgm1=PGM1Config(max_linearization_error=2.0)).max_linearization_error == 2.0
    assert FilterConfig(pgm1=PGM1Config(max_linearization_error=math.inf)).max_linearization_error == math.inf
    assert schedule_for(FilterConfig()).stage(3).inner.fallback is not None
    assert schedule_for(FilterConfig(method="hpgm")).stage(3).fallback is None
    with pytest.raises(ValueError):
        FilterConfig(pgm1=PGM1Config(max_linearization_error=0.0))


def test_history_prior_survives_a_snapshot():
    from hpgm_ros.filters.refine import HistoryPrior
    from hpgm_ros.tracking.persistence import Snapshot, decode_snapshot, encode_snapshot

    rng = np.random.default_rng(2)
    hp = HistoryPrior(123.5, TRUTH.copy(), np.triu(rng.normal(size=(6, 6))), rng.normal(size=6), 7)
    st = FilterState(T_S, 9, history=(AnglesMeasurement(T_S, np.zeros(2), SIG),), history_prior=hp)
    back = decode_snapshot(encode_snapshot(Snapshot(st, {}, "fp", {}, 0.0))).state
    got = back.history_prior
    assert (got.t_s, got.n_observations) == (123.5, 7)
    assert np.array_equal(got.x_ref, hp.x_ref) and np.array_equal(got.R, hp.R) and np.array_equal(got.d, hp.d)
    assert decode_snapshot(encode_snapshot(Snapshot(FilterState(T_S, 1), {}, "fp", {}, 0.0))).state.history_prior is None


def test_pgm2_prior_components_default_of_hpgm_refine_only():
    from hpgm_ros.filters.pgm2 import PGM2Config
    from hpgm_ros.tracking.persistence import config_fingerprint

    assert FilterConfig().pgm2_prior_components == 24
    assert FilterConfig(n_components=4).pgm2_prior_components == 16
    assert FilterConfig(method="hpgm").pgm2_prior_components == 6
    assert FilterConfig(pgm2=PGM2Config(prior_components=6)).pgm2_prior_components == 6
    assert schedule_for(FilterConfig()).stage(2).config.prior_components == 24
    assert schedule_for(FilterConfig(method="hpgm")).stage(2).config.prior_components == 6
    # the setting is part of the persistence fingerprint
    assert config_fingerprint(FilterConfig(), SENSOR) != config_fingerprint(FilterConfig(pgm2=PGM2Config(prior_components=6)),
                                                                   SENSOR)
