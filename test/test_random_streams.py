"""The named random streams of one run (hpgm_ros.astro.random): one parent, spawned once."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from hpgm_ros.astro.random import STREAMS, run_streams, stream_seed_sequences


@pytest.mark.parametrize("seed", [0, 1, 7, 2**31 - 1])
def test_no_two_streams_share_their_first_draws(seed):
    draws = {name: g.integers(0, 2**63, size=8) for name, g in run_streams(seed).items()}
    assert set(draws) == set(STREAMS)
    for a, b in itertools.combinations(STREAMS, 2):
        assert not np.intersect1d(draws[a], draws[b]).size, (a, b)


def test_streams_are_children_of_one_parent():
    ss = stream_seed_sequences(5)
    assert [s.spawn_key for s in ss.values()] == [(i,) for i in range(len(STREAMS))]
    assert {s.entropy for s in ss.values()} == {5}


def test_same_seed_same_streams_other_seed_other_streams():
    a, b, c = run_streams(3), run_streams(3), run_streams(4)
    for name in STREAMS:
        x = a[name].standard_normal(4)
        assert np.array_equal(x, b[name].standard_normal(4))
        assert not np.array_equal(x, c[name].standard_normal(4))


def test_the_old_overlap_is_gone():
    """Before: experiment's spawn(3)[0] (filter) == scenario's spawn(2)[0] (schedule), and
    spawn(3)[1] (metrics) == spawn(2)[1] (noise)."""
    old = np.random.SeedSequence(1).spawn(3)
    s = run_streams(1)
    first = {n: g.random(4) for n, g in s.items()}
    assert np.array_equal(first["schedule"], np.random.default_rng(old[0]).random(4))   # kept
    assert np.array_equal(first["noise"], np.random.default_rng(old[1]).random(4))      # kept
    assert not np.array_equal(first["filter"], first["schedule"])
    assert not np.array_equal(first["metrics"], first["noise"])


@pytest.mark.parametrize("bad", [-1, 1.5, True, "1"])
def test_bad_seed(bad):
    with pytest.raises(ValueError):
        run_streams(bad)


def test_scenario_and_experiment_draw_from_the_named_streams():
    """The scenario's noise is the 'noise' stream: rebuilding the observations with it is exact."""
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.telescope import simulate_observations

    sc = build_scenario("nrho", seed=2)
    t = np.array([o.t_s for o in sc.observations])
    again = simulate_observations(t, sc.truth_eci(t), sc.site, sc.model, run_streams(2)["noise"],
                                  sigma_rad=float(sc.observations[0].sigma_rad[0]))
    assert [o.az_rad for o in again] == [o.az_rad for o in sc.observations]
