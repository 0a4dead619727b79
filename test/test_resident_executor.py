"""The resident-state executor's bookkeeping (fast: toy filters and states, no orbit work)."""
from __future__ import annotations

import gc

import numpy as np
import pytest

from hpgm_ros.filters.stages import FilterState
from hpgm_ros.tracking.resident import InProcessResidentExecutor, ResidentState, ResidentStore
from hpgm_ros.tracking.tracks import compute_update


def _toy_state(n: int = 4, t_s: float = 0.0) -> FilterState:
    return FilterState(t_s=t_s, particles=np.arange(n * 6, dtype=float).reshape(n, 6) + t_s,
                       labels=np.zeros(n, dtype=int))


class _ToyFilter:
    """``update`` moves every particle by a draw of the generator: deterministic given its state."""

    def update(self, st, meas, rng):
        shift = rng.normal(size=6)
        return FilterState(t_s=float(meas), n_updates=st.n_updates + 1, particles=st.particles + shift,
                           labels=st.labels), "info"


class _FlakyExecutor(InProcessResidentExecutor):
    """Its next ``_run`` raises once: before any worker ran (``after=False``) or after all did."""

    def __init__(self, workers=2):
        super().__init__(workers)
        self.fail = None

    def _run(self, batches):
        mode, self.fail = self.fail, None
        if mode == "before":
            raise ConnectionError("lost the scheduler")
        out = super()._run(batches)
        if mode == "after":
            raise ConnectionError("lost the results")
        return out


def _rng_state(seed):
    return np.random.default_rng(seed).bit_generator.state


def test_a_dropped_tracks_held_estimates_can_still_be_fetched_until_released():
    store = ResidentStore()
    st = _toy_state()
    store.run([("filter", 0, object()), ("put", 0, 1, st)])
    res = store.run([("drop", 0), ("fetch", 0, 1)])
    particles, labels = res[1]
    assert np.array_equal(particles, st.particles) and np.array_equal(labels, st.labels)
    # work on it needs the filter: refused as not held, not crashed
    err = store.run([("predict", 0, 1, None, 0.0, None, 4, False)])[0]
    assert err[0] == "error" and isinstance(err[1], RuntimeError) and "filter" in str(err[1])
    store.run([("release", 0, 1)])
    assert store.states == {} and store.filters == {}
    err = store.run([("fetch", 0, 1)])[0]
    assert err[0] == "error" and "not held" in str(err[1])


@pytest.mark.parametrize("mode", ["before", "after"])
def test_a_failed_batch_is_rolled_back_the_next_one_works_and_no_release_is_lost(mode):
    filters = [_ToyFilter(), _ToyFilter()]
    ref = InProcessResidentExecutor(2)
    want = ref.map(compute_update, [(f, _toy_state(), 1.0, _rng_state(k)) for k, f in enumerate(filters)])

    ex = _FlakyExecutor(2)
    first = ex.map(compute_update, [(filters[0], _toy_state(), 0.5, _rng_state(9))])
    del first
    gc.collect()                                     # its estimate released: queued for the next batch
    assert sum(len(p) for p in ex._pending.values()) == 2   # its put and its new version
    ex.fail = mode
    items = [(f, _toy_state(), 1.0, _rng_state(k)) for k, f in enumerate(filters)]
    with pytest.raises(ConnectionError):
        ex.map(compute_update, items)
    got = ex.map(compute_update, items)              # installs and sends again: no "not held"
    assert [r[0] for r in got] == ["ok", "ok"]
    for a, b in zip(got, want, strict=True):
        assert isinstance(a[1], ResidentState) and a[1].t_s == 1.0
        assert np.array_equal(a[1].particles, b[1].particles)
    # the releases queued before the failure, and of whatever the failed batch left on the workers,
    # went with this batch: the workers hold exactly the 2 puts (``items``) and the 2 new estimates
    assert not any(ex._pending.values())
    assert ex.held() == 4 and sum(len(s.filters) for s in ex.stores.values()) == 2
    assert sorted(ex._load.values()) == [1, 1]


def test_two_dask_executors_sharing_a_scheduler_keep_their_own_stores_and_close_forgets_only_its_own():
    pytest.importorskip("distributed")
    from hpgm_ros.commands.catalog_dask import DaskExecutor, WorkerLost, _held_by_executor

    with DaskExecutor(1) as ex1:
        ex2 = DaskExecutor(scheduler=ex1.cluster.scheduler_address, security=ex1.client.security)
        try:
            assert ex2.addresses == ex1.addresses and ex1.executor_id != ex2.executor_id
            (a,) = ex1.addresses
            st1, st2 = _toy_state(3, t_s=1.0), _toy_state(5, t_s=2.0)
            ex1._run({a: [("put", 0, 1, st1)]})            # both number their first track 0, version 1
            ex2._run({a: [("put", 0, 1, st2)]})
            assert np.array_equal(ex1.fetch(a, 0, 1)[0], st1.particles)
            assert np.array_equal(ex2.fetch(a, 0, 1)[0], st2.particles)
            held = ex1.client.run(_held_by_executor)[a]
            assert held == {ex1.executor_id: 1, ex2.executor_id: 1}
        finally:
            ex2.close()
        assert ex1.client.run(_held_by_executor)[a] == {ex1.executor_id: 1}   # ex2's store went with it
        assert np.array_equal(ex1.fetch(a, 0, 1)[0], st1.particles)
        # work for a worker not in the cluster (one that died) is refused at once, naming it, and not
        # as a filter's failure (a RuntimeError would delete the tracks as diverged)
        with pytest.raises(WorkerLost, match="tls://127.0.0.1:9") as err:
            ex1._run({"tls://127.0.0.1:9": [("fetch", 0, 1)]})
        assert not isinstance(err.value, RuntimeError) and err.value.addresses == ("tls://127.0.0.1:9",)


class _MixtureFilter(_ToyFilter):
    """A toy filter whose estimates carry a one-component mixture, and a recovery stream."""

    def __init__(self, seed):
        self.recovery_seed = np.random.SeedSequence(seed)

    def update(self, st, meas, rng):
        from hpgm_ros.filters.mixture import GaussianMixture

        new, info = super().update(st, meas, rng)
        mix = GaussianMixture.from_components([1.0], new.particles.mean(axis=0)[None], np.eye(6)[None])
        return FilterState(t_s=new.t_s, n_updates=new.n_updates, particles=new.particles, labels=new.labels,
                           mixture=mix), info


def test_an_estimate_whose_worker_is_found_gone_by_a_fetch_is_rebuilt_from_its_mixture_reproducibly():
    def lost_read(seed):
        ex = InProcessResidentExecutor(2)
        f = _MixtureFilter(seed)
        (res,) = ex.map(compute_update, [(f, _toy_state(50), 1.0, _rng_state(1))])
        rs = res[1]
        assert rs.resident and rs.rebuilt is None
        ex.kill(rs.__dict__["_address"])
        particles = rs.particles                       # the fetch meets the dead worker: rebuilt, not raised
        assert particles.shape == (50, 6) and not rs.resident and ex.lost and ex.workers == 1
        assert rs.rebuilt["from"] == "mixture" and rs.rebuilt["particles"] == 50
        (entry,) = ex.take_rebuilt()
        assert entry["filter_id"] == id(f) and entry["n_updates"] == 1 and not ex.take_rebuilt()
        # the next work on it goes to the survivor, with the rebuilt estimate sent along
        (nxt,) = ex.map(compute_update, [(f, rs, 2.0, _rng_state(2))])
        assert nxt[0] == "ok" and nxt[1].__dict__["_address"] != entry["worker"] and ex.n_puts == 2
        assert np.allclose(particles.mean(axis=0), rs.mixture.moment_match()[0], atol=0.7)   # drawn from its mixture
        return particles

    a = lost_read(5)
    assert np.array_equal(a, lost_read(5))            # the track's own stream: the same rebuild twice
    assert not np.array_equal(a, lost_read(6))
