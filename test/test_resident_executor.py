"""The resident-state executor's bookkeeping (fast: toy filters and states, no orbit work)."""
from __future__ import annotations

import numpy as np

from hpgm_ros.filters.stages import FilterState
from hpgm_ros.tracking.resident import ResidentStore


def _toy_state(n: int = 4) -> FilterState:
    from dataclasses import fields

    st = FilterState.__new__(FilterState)
    for f in fields(FilterState):
        st.__dict__[f.name] = None
    st.__dict__["particles"] = np.arange(n * 6, dtype=float).reshape(n, 6)
    st.__dict__["labels"] = np.zeros(n, dtype=int)
    st.__dict__["history"] = ()
    return st


def test_a_dropped_tracks_held_estimates_can_still_be_fetched_until_released():
    store = ResidentStore()
    st = _toy_state()
    store.run([("filter", 0, object()), ("put", 0, 1, st)])
    res = store.run([("drop", 0), ("fetch", 0, 1)])
    particles, labels, history = res[1]
    assert np.array_equal(particles, st.particles) and np.array_equal(labels, st.labels) and history == ()
    # work on it needs the filter: refused as not held, not crashed
    err = store.run([("predict", 0, 1, None, 0.0, None, 4, False)])[0]
    assert err[0] == "error" and isinstance(err[1], RuntimeError) and "filter" in str(err[1])
    store.run([("release", 0, 1)])
    assert store.states == {} and store.filters == {}
    err = store.run([("fetch", 0, 1)])[0]
    assert err[0] == "error" and "not held" in str(err[1])
