"""Births over the caps: the pending-births queue (tracking.tracks.TrackManager), with fake estimators."""
from __future__ import annotations

import json

import numpy as np
import pytest

from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.association import PredictedMeasurement
from hpgm_ros.tracking.tracks import TrackManager, TrackManagerConfig

SIG = 1e-5   # rad
RATE = 1e-4  # rad/s in azimuth, every fake object's


class Fake:
    """Constant azimuth rate, a fixed 1e-4 rad spread; refuses an observation older than its last."""

    def __init__(self, track_id, ss):
        self.z, self.t, self.seen = None, None, []

    def update(self, m):
        if self.t is not None and m.t_s < self.t:
            raise AssertionError("an update back in time")
        self.z, self.t = np.array(m.z), m.t_s
        self.seen.append(m.t_s)

    def predict_measurement(self, t_s, site):
        if self.z is None:
            return None
        zh = self.z + np.array([RATE * (t_s - self.t), 0.0])
        return PredictedMeasurement([1.0], zh[None], (np.eye(2) * 1e-8)[None])

    def audit_d2(self, ms, limit=None, max_out=0):
        return np.array([float(np.sum((m.z - self.z - np.array([RATE * (m.t_s - self.t), 0.0])) ** 2)) / SIG**2
                         for m in ms])

    def gaussian_at(self, t_s):
        return np.r_[self.z + np.array([RATE * (t_s - self.t), 0.0]), np.zeros(4)], np.eye(6) * SIG**2


class Robust:
    """A median fit of its detections (azimuth less RATE t, elevation): wide (0.02 rad) with fewer
    than 3 detections, then tight; its audit is the residual of each detection from the median."""

    def __init__(self, track_id, ss):
        self.ms = []

    def update(self, m):
        self.ms.append(m)

    def _fit(self):
        return np.median([[m.z[0] - RATE * m.t_s, m.z[1]] for m in self.ms], axis=0)

    def predict_measurement(self, t_s, site):
        if not self.ms:
            return None
        a, e = self._fit()
        n = len(self.ms)
        return PredictedMeasurement([1.0], [[a + RATE * t_s, e]], [np.eye(2) * ((0.02 / n) ** 2 if n < 3 else 1e-10)])

    def audit_d2(self, ms, limit=None, max_out=0):
        a, e = self._fit()
        return np.array([((m.z[0] - RATE * m.t_s - a) ** 2 + (m.z[1] - e) ** 2) / SIG**2 for m in ms])

    def gaussian_at(self, t_s):
        a, e = self._fit()
        return np.array([a + RATE * t_s, e, 0.0, 0.0, 0.0, 0.0]), np.eye(6) * SIG**2 / len(self.ms)


def _objects_batch(t_s, n, rng):
    """One detection of each of ``n`` objects 0.01 rad apart in azimuth, shuffled: (measurements, labels)."""
    perm = rng.permutation(n)
    return [AnglesMeasurement(t_s, (0.5 + 0.01 * j + RATE * t_s, 0.5), SIG) for j in perm], [int(j) for j in perm]


def _run(n_objects, n_batches, **cfg):
    mgr = TrackManager(Fake, TrackManagerConfig(max_births_per_batch=3, **cfg), seed=5)
    rng = np.random.default_rng(1)
    labels_of, taken = {}, {}   # batch -> labels; track id -> object labels of what it took
    for b in range(n_batches):
        ms, labels = _objects_batch(10.0 * b, n_objects, rng)
        rep = mgr.process(ms, 10.0 * b)
        labels_of[rep.update] = labels
        assert len(rep.started) <= 3   # the rate cap holds, queue births included
        for j, tid in enumerate(rep.obs_track):
            if tid is not None:
                taken.setdefault(tid, []).append(labels[j])
        for kb, j, tid in rep.late:
            assert kb < rep.update
            taken.setdefault(tid, []).append(labels_of[kb][j])
    return mgr, taken


def test_more_objects_than_the_births_cap_keep_all_their_detections():
    n, nb = 12, 10   # 12 objects, 3 births per batch: the last three objects wait 3 batches for a track
    mgr, taken = _run(n, nb)
    live = mgr.live()
    assert len(live) == n and all(t.status == "confirmed" for t in live)
    for tr in live:
        labs = taken[tr.id]
        assert len(set(labs)) == 1, "a track took two objects' detections"
        assert len(labs) == nb == len(tr.observations), "a detection was lost in the birth phase"
        assert tr.estimator.seen == sorted(tr.estimator.seen)   # caught up in time order
    assert mgr.n_births_from_queue == n - 3 and mgr.n_pending == 0 and mgr.pending == []
    # every refused detection went to a track later: births from the queue plus their catch-up
    assert mgr.n_births_refused_rate == mgr.n_late_detections == 9 + 6 + 3
    assert mgr.n_births_dropped_age == mgr.n_births_dropped_full == 0


def test_without_the_queue_refused_births_are_lost_and_counted():
    n, nb = 12, 10
    mgr, taken = _run(n, nb, pending_births=0)
    lost = sum(nb - len(taken[t.id]) for t in mgr.live())
    # objects born at batch 2, 3, 4 (three each) missed 1, 2, 3 detections: what the queue recovers
    assert lost == 3 * (1 + 2 + 3) and mgr.n_births_from_queue == 0 and mgr.n_late_detections == 0
    assert mgr.n_births_refused_rate == 9 + 6 + 3


def test_pending_queue_is_bounded_under_a_flood():
    """500 junk detections per batch (none gates with another): births stay at the cap, the queue
    at its size and age, and every refused detection is accounted for."""
    cfg = TrackManagerConfig(max_births_per_batch=5, max_tentative_tracks=12, pending_births=300,
                             pending_births_age_s=45.0)
    mgr = TrackManager(Fake, cfg, seed=2)
    rng = np.random.default_rng(3)
    for b in range(12):
        t = 10.0 * b
        ms = [AnglesMeasurement(t, (a, e), SIG) for a, e in zip(rng.uniform(0, 6.28, 500), rng.uniform(0.2, 1.3, 500),
                                                               strict=True)]
        rep = mgr.process(ms, t)
        assert len(rep.started) <= 5 and len(mgr.live("tentative")) <= 12
        assert rep.pending_births == mgr.n_pending <= 300
        assert all(r.t_s >= t - 45.0 for r in mgr.pending)
        assert not mgr.pending or mgr.pending[0].items   # no leading batch without detections
    assert mgr.n_births_dropped_full > 0
    refused = mgr.n_births_refused_rate + mgr.n_births_refused_cap
    assert refused == (mgr.n_late_detections + mgr.n_births_dropped_age + mgr.n_births_dropped_full
                       + mgr.n_pending)
    assert mgr.n_late_detections == mgr.n_births_from_queue   # junk: no catch-up takes anything


def test_pending_queue_round_trips_through_json():
    mgr = TrackManager(Fake, TrackManagerConfig(max_births_per_batch=2), seed=1)
    rng = np.random.default_rng(0)
    for b in range(3):
        mgr.process(_objects_batch(10.0 * b, 9, rng)[0], 10.0 * b)
    doc = mgr.pending_as_json()
    assert mgr.n_pending > 0
    other = TrackManager(Fake, TrackManagerConfig(max_births_per_batch=2), seed=1)
    other.restore_pending(json.loads(json.dumps(doc)))
    assert other.pending_as_json() == doc and other.n_pending == mgr.n_pending
    m0, m1 = mgr.pending[0].items[0][1], other.pending[0].items[0][1]
    assert m0.t_s == m1.t_s and np.array_equal(m0.z, m1.z) and np.array_equal(m0.sigma_rad, m1.sigma_rad)


def test_pending_config_is_checked():
    with pytest.raises(ValueError):
        TrackManagerConfig(pending_births=-1)
    with pytest.raises(ValueError):
        TrackManagerConfig(pending_births_age_s=float("nan"))


def _az(t_s, az0):
    return AnglesMeasurement(t_s, (az0 + RATE * t_s, 0.5), SIG)


def test_a_track_that_took_another_objects_detection_is_rebuilt_without_it():
    """Object A seen alone, then once only object B (inside the young track's degree-wide gate), then A
    again: the audit at 6 detections finds B's refused by the track's own fit and rebuilds it from A's."""
    mgr = TrackManager(Robust, TrackManagerConfig(), seed=4)
    for b in range(9):
        t = 10.0 * b
        mgr.process([_az(t, 0.51 if b == 1 else 0.5)], t)
    (tr,) = mgr.live()
    assert tr.status == "confirmed" and mgr.n_tracks_split == 1 and mgr.n_detections_released == 1
    assert (2, 0) not in tr.observations and len(tr.observations) == len(tr.measurements) == 8
    assert all(abs(m.z[0] - RATE * m.t_s - 0.5) < 1e-12 for m in tr.estimator.ms)   # A's only, B's released
    ev = [e for e in tr.events if e["event"] == "split"]
    assert len(ev) == 1 and ev[0]["released"] == [[2, 0]]
    assert mgr.n_duplicates_deleted == 0


class Refusing(Robust):
    """Refuses every detection (a replay that fails)."""

    def update(self, m):
        return False


def test_a_rebuild_that_deletes_the_track_returns_its_kept_detections_to_the_queue():
    """Nothing is lost: a rebuild whose replay keeps fewer than 3 detections deletes the track, and
    the detections it was to keep go back to the pending queue with the released ones."""
    mgr = TrackManager(Robust, TrackManagerConfig(), seed=4)
    for b in range(5):
        mgr.process([_az(10.0 * b, 0.5)], 10.0 * b)
    (tr,) = mgr.live()
    n = len(tr.observations)
    assert n >= 4 and not mgr._released
    mgr.factory = Refusing
    assert mgr._rebuild(tr, list(range(1, n)), 50.0) is False
    assert tr.status == "deleted"
    back = sorted((kb, i) for kb, i, _ in mgr._released)
    assert back == sorted(tuple(o) for o in tr.observations)   # the dropped one and every kept one


def test_a_duplicate_of_a_confirmed_track_is_deleted_and_distinct_objects_are_not():
    """Object A reported twice per batch (1e-7 rad apart) in batches 2-6: a second track takes the
    copies; when the older track's audit finds the two states agree, the one holding fewer goes.
    Object C, 0.01 rad away, keeps its own track."""
    mgr = TrackManager(Robust, TrackManagerConfig(), seed=4)
    for b in range(9):
        t = 10.0 * b
        ms = [_az(t, 0.5), _az(t, 0.6)] + ([_az(t, 0.5 + 1e-7)] if 1 <= b <= 5 else [])
        mgr.process(ms, t)
    live = mgr.live()
    assert len(live) == 2 and mgr.n_duplicates_deleted == 1
    (dup,) = [t for t in mgr.tracks if t.deleted_reason == "duplicate"]
    assert dup.created_at_update == 2 and any(e["event"] == "duplicate" for e in dup.events)
    assert sorted(len(t.observations) for t in live) == [9, 9]


def test_audit_config_is_checked():
    with pytest.raises(ValueError):
        TrackManagerConfig(audit_at=(2,))
    with pytest.raises(ValueError):
        TrackManagerConfig(audit_probability=0.0)


def test_a_track_whose_history_was_dropped_is_rebuilt_from_its_detections():
    class Lost(Robust):
        lost_once = [True]

        def history_lost(self, n):   # the first track audited reports a dropped history, once
            out, self.lost_once[0] = self.lost_once[0], False
            return out

    mgr = TrackManager(Lost, TrackManagerConfig(), seed=4)
    first = None
    for b in range(7):
        mgr.process([_az(10.0 * b, 0.5)], 10.0 * b)
        first = first or mgr.live()[0].estimator
    (tr,) = mgr.live()
    assert mgr.n_history_rebuilt == 1 and tr.estimator is not first
    assert len(tr.estimator.ms) == 7 and [e["event"] for e in tr.events] == ["history_rebuilt"]


def test_catalog_keeps_its_pending_births_across_a_restart(tmp_path):
    """A catalog with ``state_dir`` writes the queue to catalog.json; a restart resumes it."""
    import math

    from hpgm_ros.analysis.experiment import build_config
    from hpgm_ros.astro.frames import FrameModel
    from hpgm_ros.scenarios.multi import SITES
    from hpgm_ros.tracking.catalog import Catalog, CatalogConfig

    site = SITES["college_station"]
    cfg = build_config("hpgm", 200, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(max_births_per_batch=2), predict_particles=50)
    rng = np.random.default_rng(7)

    def make():
        return Catalog(cfg, FrameModel(), {"college_station": site}, config=ccfg, seed=3, state_dir=str(tmp_path))

    cat = make()
    try:
        for a, e in zip(rng.uniform(0, 2 * math.pi, 6), rng.uniform(0.3, 1.2, 6), strict=True):
            assert cat.submit(AnglesMeasurement(600.0, (a, e), (7e-6, 7e-6), site=site)).accepted
        cat.flush()
        s = cat.status()
        assert (s["births"], s["births_refused_rate"], s["births_pending"]) == (2, 4, 4)
        before = cat.manager.pending_as_json()
    finally:
        cat.close()
    cat = make()
    try:
        assert cat.status()["births_pending"] == 4 and cat.manager.pending_as_json() == before
    finally:
        cat.close()


# ---------------------------------------------------------------------------------- dying tentatives, ghosts
def test_detections_of_dying_tentative_tracks_are_requeued_and_each_born_once():
    """One object, tentative tracks that can never confirm (score out of reach): each dies after
    ``max_tentative`` opportunities and its detections (but the one it was born of) go back to the
    queue, so later tracks are born of them.  No detection starts two tracks, none is lost while the
    queue may hold it, and the births stay bounded by the detections."""
    cfg = TrackManagerConfig(confirm_score=1e9, max_tentative=4, pending_births_age_s=1e6)
    mgr = TrackManager(Fake, cfg, seed=3)
    n_b = 14
    births: dict = {}   # (batch, index) -> number of tracks born of it
    for b in range(n_b):
        t = 10.0 * b
        rep = mgr.process([_az(t, 0.5)], t)
        for tid in rep.started:
            first = mgr.get(tid).observations[0]
            births[first] = births.get(first, 0) + 1
    assert max(births.values()) == 1   # each detection born at most once
    assert mgr.n_detections_requeued > 0 and len(births) > n_b // cfg.max_tentative
    dead = [t for t in mgr.tracks if t.deleted_reason == "not-confirmed"]
    assert dead
    held = {o for t in mgr.live() for o in t.observations}
    queued = {(r.update, i) for r in mgr.pending for i, _m, _c in r.items}
    for tr in dead:   # every detection of a dead track started a track, is held by a live one, or waits
        for o in tr.observations[1:]:
            assert o in births or o in held or o in queued, o
    for tr in mgr.tracks:   # a reborn track caught up in time order
        assert tr.estimator.seen == sorted(tr.estimator.seen)
    # without the queue nothing comes back
    mgr0 = TrackManager(Fake, TrackManagerConfig(confirm_score=1e9, max_tentative=4, pending_births=0), seed=3)
    for b in range(n_b):
        mgr0.process([_az(10.0 * b, 0.5)], 10.0 * b)
    assert mgr0.n_detections_requeued == 0 and mgr0.n_births_from_queue == 0


def _three_site_run(s3_seen_at, n_b=21):
    """Batches cycling over three sites; sites 1 and 2 see object A, site 3 sees a far object (A not
    where the track says) except at batches ``s3_seen_at``."""
    from hpgm_ros.astro.frames import Site

    sites = [Site(30.0, 0.0, 0.0), Site(-30.0, 120.0, 0.0), Site(20.0, -120.0, 0.0)]
    mgr = TrackManager(Fake, TrackManagerConfig(), seed=2)
    first = None
    for b in range(n_b):
        t = 10.0 * b
        s = b % 3
        az0 = 0.5 if s < 2 or b in s3_seen_at else 0.9 + 0.01 * b
        mgr.process([AnglesMeasurement(t, (az0 + RATE * t, 0.5), SIG, site=sites[s])], t, site=sites[s])
        first = first or mgr.tracks[0]
    return mgr, first


def test_a_confirmed_track_never_seen_from_a_site_in_view_is_deleted_as_a_ghost():
    mgr, tr = _three_site_run(())
    assert mgr.ghost_misses == 6   # (1 - 0.9)^6 <= 1e-6 < (1 - 0.9)^5
    assert tr.confirmed_at_update is not None and tr.deleted_reason == "ghost"
    # site 3's batches are 2, 5, ..., 17 (0-based): its 6th miss deletes the track at update 18
    assert tr.deleted_at_update == 18 and mgr.n_ghosts_deleted >= 1
    assert [e["event"] for e in tr.events] == ["ghost"]
    assert mgr.n_detections_requeued >= tr.n_associated - 1   # all but its birth detection


def test_a_track_seen_once_from_every_site_is_no_ghost_and_five_misses_are_not_enough():
    mgr, tr = _three_site_run((2,))   # site 3 saw it once: later misses there are the detection model's
    assert tr.alive and tr.status == "confirmed" and mgr.n_ghosts_deleted == 0
    mgr, tr = _three_site_run((), n_b=17)   # five site-3 misses: (1 - 0.9)^5 = 1e-5 > 1e-6
    assert tr.alive and tr.status == "confirmed" and mgr.n_ghosts_deleted == 0


# ---------------------------------------------------------------------------------- the executor's share
class _Farmed:
    """A fake whose every update and prediction must come from the executor (``prime_*``): ``served``
    and ``in_place`` count the updates and predictions primed and those the loop computed itself."""

    def _key(self, m):
        return (len(self.seen_z), float(m.t_s), tuple(float(v) for v in m.z))

    def update_item(self, m):
        return ("update", self._key(m))

    def prime_update(self, item, result):
        self._primed = result

    def prediction_item(self, t_s, site):
        return ("predict", len(self.seen_z), float(t_s))

    def prime_prediction(self, t_s, site, result):
        self._primed_p = result

    def _served(self, kind, key):
        got = getattr(self, "_primed" if kind == "update" else "_primed_p", None)
        setattr(self, "_primed" if kind == "update" else "_primed_p", None)
        ok = got == ("done", kind, key)
        self.served[kind] += ok
        self.in_place[kind] += not ok


class FarmedRobust(_Farmed, Robust):
    def __init__(self, track_id, ss):
        super().__init__(track_id, ss)
        self.seen_z, self.served, self.in_place = self.ms, {"update": 0, "predict": 0}, {"update": 0, "predict": 0}

    def update(self, m):
        self._served("update", self._key(m))
        return super().update(m)

    def predict_measurement(self, t_s, site):
        self._served("predict", (len(self.seen_z), float(t_s)))
        return super().predict_measurement(t_s, site)


class FarmedFake(_Farmed, Fake):
    def __init__(self, track_id, ss):
        super().__init__(track_id, ss)
        self.seen_z, self.served, self.in_place = [], {"update": 0, "predict": 0}, {"update": 0, "predict": 0}

    def update(self, m):
        self._served("update", self._key(m))
        self.seen_z.append(m)
        return super().update(m)

    def predict_measurement(self, t_s, site):
        self._served("predict", (len(self.seen_z), float(t_s)))
        return super().predict_measurement(t_s, site)


class Recorder:
    """An executor that answers every item (the fakes check it is the one they asked for)."""

    workers = 2

    def __init__(self):
        self.n_items = 0

    def map(self, fn, items):
        self.n_items += len(items)
        return [("done", "update", it[1]) if it[0] == "update" else ("done", "predict", (it[1], it[2])) for it in items]


def _all_farmed(mgr):
    ests = {id(t.estimator): t.estimator for t in mgr.tracks}
    assert ests
    for est in ests.values():
        assert est.in_place == {"update": 0, "predict": 0}, est.in_place
    return sum(e.served["update"] for e in ests.values())


def test_births_from_the_queue_and_their_catch_up_are_computed_by_the_executor():
    """The queue's births, their catch-up predictions and updates go to the executor like a batch's own
    (so with a Dask executor that work leaves the committing process); the bookkeeping is the serial run's."""
    ex = Recorder()
    mgr = TrackManager(FarmedFake, TrackManagerConfig(max_births_per_batch=3), seed=5, executor=ex)
    ref = TrackManager(Fake, TrackManagerConfig(max_births_per_batch=3), seed=5)
    rng, rng0 = np.random.default_rng(1), np.random.default_rng(1)
    for b in range(10):
        ms, _ = _objects_batch(10.0 * b, 12, rng)
        ms0, _ = _objects_batch(10.0 * b, 12, rng0)
        rep, rep0 = mgr.process(ms, 10.0 * b), ref.process(ms0, 10.0 * b)
        assert rep.obs_track == rep0.obs_track and rep.late == rep0.late and rep.started == rep0.started
    assert mgr.n_late_detections == 18 and _all_farmed(mgr) == 12 * 10


def test_an_audited_tracks_rebuild_is_computed_by_the_executor():
    ex = Recorder()
    mgr = TrackManager(FarmedRobust, TrackManagerConfig(), seed=4, executor=ex)
    for b in range(9):
        t = 10.0 * b
        mgr.process([_az(t, 0.51 if b == 1 else 0.5)], t)
    (tr,) = mgr.live()
    assert mgr.n_tracks_split == 1 and len(tr.estimator.ms) == 8
    _all_farmed(mgr)
    assert tr.estimator.served["update"] == 8   # 5 replayed at the audit (6 detections less B's), 3 after


# ---------------------------------------------------------------------------------- deleted residuals, alarms
def test_deleted_residual_d2_is_the_leave_one_out_refit_of_a_linear_model():
    """``residual_d2`` against an exact linear-Gaussian least-squares problem: each fused detection's
    d2 is the one of the refit without it (brute force), a new one's the predictive d2; and a foreign
    detection of high leverage that the in-sample test (against I + J P J^T) lets through is refused."""
    from hpgm_ros.tracking.tracks import edited_d2, residual_d2

    rng = np.random.default_rng(7)
    n = 7
    H = rng.normal(size=(n, 2, 6))
    P0inv = np.eye(6) * 1e-6
    x_true = rng.normal(size=6)
    z = H @ x_true + rng.normal(size=(n, 2))
    z[2] += np.array([9.0, -7.0])   # detection 2 another object's (11.4 sigma off)

    def fit(idx):
        A = P0inv + sum(H[j].T @ H[j] for j in idx)
        P = np.linalg.inv(A)
        return P @ sum(H[j].T @ z[j] for j in idx), P

    x, P = fit(range(n - 1))   # the last one is new: not fused
    r = z - H @ x
    got = residual_d2(r, H, P, np.arange(n) < n - 1)
    for j in range(n - 1):
        xj, Pj = fit([k for k in range(n - 1) if k != j])
        e = z[j] - H[j] @ xj
        want = e @ np.linalg.solve(np.eye(2) + H[j] @ Pj @ H[j].T, e)
        assert got[j] == pytest.approx(want, rel=1e-6)
    e = z[-1] - H[-1] @ x
    assert got[-1] == pytest.approx(e @ np.linalg.solve(np.eye(2) + H[-1] @ P @ H[-1].T, e), rel=1e-9)
    in_sample = np.einsum("ni,ni->n", r, np.linalg.solve(np.eye(2) + H @ P @ np.swapaxes(H, 1, 2), r[..., None])[..., 0])
    assert in_sample[2] < 27.6 < got[2]   # what the old statistic missed
    # against the posterior that holds it, the foreign detection's pull makes own ones look refused
    # too (6 detections for 6 unknowns); edited one at a time, only it is
    assert np.sum(got > 27.6) > 1
    ed = edited_d2(r, H, P, np.arange(n) < n - 1, 27.6, 3)
    assert np.flatnonzero(ed > 27.6).tolist() == [2] and ed[2] == got[2]
    xe, Pe = fit([k for k in range(n - 1) if k != 2])   # the others against the exact refit without it
    for j in (0, 1, 3, 4):
        if np.isfinite(ed[j]):
            assert ed[j] == pytest.approx(residual_d2((z - H @ xe)[j:j + 1], H[j:j + 1], Pe, np.array([True]))[0],
                                          rel=1e-6)
    # a detection with no information of its own beyond the posterior's spread is not tested
    wide = residual_d2(r[:1], H[:1], P * 1e6, np.array([True]))
    assert np.isnan(wide[0])


class Alarmed(Robust):
    """Robust, whose 'monitor' raises process noise once when it holds ``at`` detections; its
    alarm test is the median fit's residuals (the foreign one refused, the object's not)."""

    at = 8
    fired: list = []

    def __init__(self, track_id, ss):
        super().__init__(track_id, ss)
        self._alarm = False

    def update(self, m):
        super().update(m)
        if len(self.ms) == self.at and not self.fired:
            self.fired.append(True)
            self._alarm = True

    def take_alarm(self):
        return self._alarm

    def alarm_d2(self, ms, limit=None, max_out=0):
        self._alarm = False
        return self.audit_d2(ms)

    def forget_alarm(self):
        self._alarm = False


def test_an_alarm_explained_by_one_foreign_detection_releases_it_and_rebuilds_the_track():
    Alarmed.fired = []
    cfg = TrackManagerConfig(audit_at=(100,))   # no audit: the alarm is what finds the detection
    mgr = TrackManager(Alarmed, cfg, seed=4)
    first = None
    for b in range(9):
        t = 10.0 * b
        mgr.process([_az(t, 0.51 if b == 1 else 0.5)], t)
        first = first or mgr.live()[0].estimator
    (tr,) = [t for t in mgr.live() if t.status == "confirmed"]
    assert mgr.n_alarms_tested == 1 and mgr.n_alarms_explained == 1 and mgr.n_detections_released == 1
    assert tr.estimator is not first and (2, 0) not in tr.observations and len(tr.estimator.ms) == 8
    assert [e["event"] for e in tr.events] == ["alarm_explained"] and tr.events[0]["released"] == [[2, 0]]
    # released, not lost: B's detection went back to the pending queue and started a track of its own
    assert mgr.n_detections_requeued == 1
    assert any(t.observations[0] == (2, 0) for t in mgr.tracks if t is not tr)


def test_an_alarm_no_detection_explains_leaves_the_monitors_reaction():
    Alarmed.fired = []
    mgr = TrackManager(Alarmed, TrackManagerConfig(audit_at=(100,)), seed=4)
    for b in range(9):
        mgr.process([_az(10.0 * b, 0.5)], 10.0 * b)
    (tr,) = mgr.live()
    assert mgr.n_alarms_tested == 1 and mgr.n_alarms_explained == 0 and not tr.events
    assert len(tr.estimator.ms) == 9 and mgr.n_detections_released == 0


class Untestable(Alarmed):
    """Alarmed, whose alarm test cannot run (its detection or prior not at hand: ``alarm_d2`` None)."""

    def alarm_d2(self, ms, limit=None, max_out=0):
        self._alarm = False
        return None


def test_an_alarm_that_cannot_be_tested_is_counted_untestable_not_tested():
    Untestable.fired = []
    mgr = TrackManager(Untestable, TrackManagerConfig(audit_at=(100,)), seed=4)
    for b in range(9):
        mgr.process([_az(10.0 * b, 0.51 if b == 1 else 0.5)], 10.0 * b)
    assert (mgr.n_alarms_tested, mgr.n_alarms_untestable, mgr.n_alarms_explained) == (0, 1, 0)
    assert mgr.n_detections_released == 0   # the monitor's reaction stands, nothing released untested


def test_the_audit_posterior_is_the_detections_least_squares_fit_whatever_the_filters_covariance():
    """``detections_posterior`` from a filter covariance 2x the exact least-squares one and a mean
    off by that extra spread: the least-squares fit of the detections (mean and covariance, within
    the weak prior's 1 %), so each deleted residual is the brute-force refit's; and on 400 random
    linear audits of one object's 9 detections with that wider covariance, the filter's covariance
    splits tracks (the over-correction) and the detections' own posterior splits none, while a
    foreign detection 11.4 sigma off is still released (alone) in nearly every case."""
    from hpgm_ros.tracking.tracks import detections_posterior, edited_d2, residual_d2

    rng = np.random.default_rng(3)
    n, c = 9, 2.0
    H = rng.normal(size=(n, 2, 6))
    z = H @ rng.normal(size=6) + rng.normal(size=(n, 2))

    def fit(idx):
        A = np.eye(6) * 1e-6 + sum(H[j].T @ H[j] for j in idx)
        P = np.linalg.inv(A)
        return P @ sum(H[j].T @ z[j] for j in idx), P

    x_ls, P_ls = fit(range(n))
    x_f = x_ls + rng.multivariate_normal(np.zeros(6), (c - 1.0) * P_ls)
    held = np.ones(n, dtype=bool)
    r2, P2 = detections_posterior(z - H @ x_f, H, c * P_ls, held)
    np.testing.assert_allclose(r2, z - H @ x_ls, atol=0.02)
    np.testing.assert_allclose(np.diag(P2) / np.diag(P_ls), 1.0, atol=0.011)
    got = residual_d2(r2, H, P2, held)
    r4, P4 = detections_posterior(z - H @ x_f, H, c * P_ls, held, prior_inflation=1e4)
    exact = residual_d2(r4, H, P4, held)
    for j in range(n):
        xj, Pj = fit([k for k in range(n) if k != j])
        e = z[j] - H[j] @ xj
        want = e @ np.linalg.solve(np.eye(2) + H[j] @ Pj @ H[j].T, e)
        assert got[j] == pytest.approx(want, rel=0.05, abs=0.01)   # the weak prior's share
        assert exact[j] == pytest.approx(want, rel=1e-3, abs=1e-4)   # a weaker one: the identity

    limit = -2.0 * np.log(1e-6)

    def splits(exact, foreign):
        out = []
        for _ in range(400):
            Hk = rng.normal(size=(n, 2, 6))
            zk = Hk @ rng.normal(size=6) + rng.normal(size=(n, 2))
            if foreign:
                zk[0] += np.array([9.0, -7.0])
            P = np.linalg.inv(np.eye(6) * 1e-6 + np.einsum("nai,naj->ij", Hk, Hk))
            r, Pf = zk - Hk @ (P @ np.einsum("nai,na->i", Hk, zk)), c * P
            if exact:
                r, Pf = detections_posterior(r, Hk, Pf, held)
            d2 = edited_d2(r, Hk, Pf, held, limit, n // 3 + 1)
            bad = set(np.flatnonzero(d2 > limit).tolist())
            out.append(bad if 0 < len(bad) <= n // 3 else set())
        return out

    assert sum(bool(b) for b in splits(False, False)) >= 5   # over-corrected: own detections released
    assert sum(bool(b) for b in splits(True, False)) == 0
    released = splits(True, True)
    assert sum(b == {0} for b in released) >= 390 and not any(b - {0} for b in released)
