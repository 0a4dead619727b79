"""Association (tracking.association) and track bookkeeping (tracking.tracks.TrackManager)."""
from __future__ import annotations

import itertools
import math
import uuid

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel
from hpgm_ros.filters.faults import CustodyLost
from hpgm_ros.filters.gating import innovation_test, predicted_measurements
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.association import AssociationConfig, PredictedMeasurement, assign, association_scores
from hpgm_ros.tracking.tracks import TrackManager, TrackManagerConfig

SIG = 1e-5  # rad


def test_predicted_density_matches_scipy_including_azimuth_wrap():
    pm = PredictedMeasurement([0.3, 0.7], [[0.001, 0.5], [2 * math.pi - 0.002, 0.52]],
                              [np.diag([1e-6, 4e-6]), np.array([[2e-6, 5e-7], [5e-7, 1e-6]])])
    z = np.array([[2 * math.pi - 0.0005, 0.51], [0.0015, 0.505]])       # both straddle az = 0
    sig = np.array([[1e-4, 2e-4], [3e-4, 1e-4]])
    ll, d2 = pm.evaluate(z, sig)
    for i in range(2):
        dens, d2s = 0.0, []
        for w, zh, P in zip(pm.weights, pm.z_hat, pm.Pzz, strict=True):
            S = P + np.diag(sig[i] ** 2)
            nu = z[i] - zh
            nu[0] = (nu[0] + math.pi) % (2 * math.pi) - math.pi
            dens += w * multivariate_normal(np.zeros(2), S).pdf(nu)
            d2s.append(nu @ np.linalg.solve(S, nu))
        assert ll[i] == pytest.approx(math.log(dens), rel=1e-10)
        assert d2[i] == pytest.approx(min(d2s), rel=1e-10)


def test_d2_is_the_gate_statistic_of_filters_gating():
    model = FrameModel()
    sensor = AzElModel(COLLEGE_STATION, model)
    x = np.array([3.0e5, 2.0e5, 1.0e5, 0.1, -0.2, 0.05])
    mix = GaussianMixture.from_components([1.0], x[None], np.diag([300.0**2] * 3 + [1e-3] * 3)[None])
    z = sensor.predict(x, 600.0) + np.array([2e-4, -1e-4])
    sig = np.full(2, 1.5 * math.pi / 180 / 3600)
    z_hat, Pzz = predicted_measurements(mix, 600.0, np.zeros(2), sensor)
    _, d2 = PredictedMeasurement([1.0], z_hat, Pzz).evaluate(z[None], sig[None])
    assert d2[0] == pytest.approx(innovation_test(mix, 600.0, z, sig, sensor).d2_min, rel=1e-9)


def _brute_best(ll, gated, lam, cfg):
    """Independent search over every joint assignment (each track <= 1 obs, each obs <= 1 track)."""
    T, M = ll.shape
    best, best_map = -math.inf, None
    for k in range(min(T, M) + 1):
        for ts in itertools.combinations(range(T), k):
            for os_ in itertools.permutations(range(M), k):
                if not all(gated[t, o] for t, o in zip(ts, os_, strict=True)):
                    continue
                s = sum(math.log(cfg.detection_probability / (1 - cfg.detection_probability)) + ll[t, o]
                        for t, o in zip(ts, os_, strict=True))
                s += sum(math.log(lam[o] + cfg.birth_density) for o in range(M) if o not in os_)
                if s > best + 1e-12:
                    best, best_map = s, dict(zip(ts, os_, strict=True))
    return best, best_map


def test_assignment_is_the_joint_optimum_not_greedy():
    cfg = AssociationConfig()
    # track 0 is closest to obs 0, but obs 0 is the only one track 1 can take: joint optimum crosses
    pms = [PredictedMeasurement([1.0], [[1.0, 0.3]], [np.eye(2) * 1e-8]),
           PredictedMeasurement([1.0], [[1.0 - 3e-4, 0.3]], [np.eye(2) * 1e-8])]
    z = np.array([[1.0 - 1e-4, 0.3], [1.0 + 2e-4, 0.3]])
    sig = np.full((2, 2), SIG)
    ll, d2 = association_scores(pms, z, sig)
    assert ll[0, 0] > ll[0, 1]                    # greedy would give obs 0 to track 0
    a = assign(ll, d2, 0.0, cfg)
    assert list(a.track_to_obs) == [1, 0] and list(a.obs_to_track) == [1, 0]
    best, _ = _brute_best(ll, a.gated, np.zeros(2), cfg)
    assert a.score == pytest.approx(best)


def test_assignment_random_problems_match_enumeration():
    rng = np.random.default_rng(4)
    cfg = AssociationConfig(detection_probability=0.8, birth_density=50.0)
    for _ in range(30):
        T, M = rng.integers(0, 4), rng.integers(0, 5)
        pms = [PredictedMeasurement([1.0], [rng.uniform(0.99, 1.01, 2)], [np.eye(2) * rng.uniform(1e-6, 3e-5)])
               for _ in range(T)]
        z = rng.uniform(0.99, 1.01, (M, 2))
        lam = rng.uniform(0.0, 5e3, M)
        ll, d2 = association_scores(pms, z, np.full((M, 2), SIG))
        a = assign(ll.reshape(T, M), d2.reshape(T, M), lam, cfg)
        best, best_map = _brute_best(ll.reshape(T, M), a.gated, lam, cfg)
        assert a.score == pytest.approx(best, abs=1e-9)
        assert {t: int(o) for t, o in enumerate(a.track_to_obs) if o >= 0} == best_map


def test_high_clutter_density_turns_a_weak_pair_into_a_false_detection():
    pm = PredictedMeasurement([1.0], [[1.0, 0.3]], [np.eye(2) * 1e-4])   # a ~0.6 deg wide prediction
    z = np.array([[1.005, 0.3]])
    ll, d2 = association_scores([pm], z, np.full((1, 2), SIG))
    assert assign(ll, d2, 1.0, AssociationConfig()).track_to_obs[0] == 0
    assert assign(ll, d2, 1e6, AssociationConfig()).track_to_obs[0] == -1
    # outside the gate it is never taken, whatever the densities
    far = np.array([[1.2, 0.3]])
    ll, d2 = association_scores([pm], far, np.full((1, 2), SIG))
    assert assign(ll, d2, 0.0, AssociationConfig(birth_density=1e-30)).track_to_obs[0] == -1


# ---------------------------------------------------------------------------------- TrackManager
RATE = 1e-4  # rad/s in azimuth: the fake dynamics every fake track knows


class FakeTrack:
    """A deterministic estimator: constant azimuth rate, fixed spread; 'poison' elevation raises."""

    def __init__(self, track_id, ss):
        self.z = None
        self.t = None
        self.n = 0

    def update(self, m):
        if m.z[1] > 1.0:
            raise CustodyLost("poisoned")
        self.z, self.t, self.n = np.array(m.z), m.t_s, self.n + 1

    def predict_measurement(self, t_s, site):
        if self.z is None:
            return None
        zh = self.z + np.array([RATE * (t_s - self.t), 0.0])
        return PredictedMeasurement([1.0], zh[None], (np.eye(2) * 1e-8)[None])


def _obs(t, az, el=0.5):
    return AnglesMeasurement(t, (az, el), SIG)


def _run(batches, seed=0, cfg=None):
    mgr = TrackManager(FakeTrack, TrackManagerConfig() if cfg is None else cfg, seed)
    reps = [mgr.process(ms, t) for t, ms in batches]
    return mgr, reps


def test_two_objects_confirmed_after_m_of_n_with_reproducible_uuids():
    batches = [(60.0 * k, [_obs(60.0 * k, 1.0 + RATE * 60 * k), _obs(60.0 * k, 2.0 + RATE * 60 * k)]) for k in range(6)]
    mgr, reps = _run(batches, seed=3)
    assert len(mgr.tracks) == 2 and all(t.status == "confirmed" for t in mgr.tracks)
    assert [t.confirmed_at_update for t in mgr.tracks] == [3, 3]          # M = 3 of N = 4
    assert reps[2].confirmed == tuple(t.id for t in mgr.tracks)
    assert all(t.n_associated == 6 for t in mgr.tracks)
    for t in mgr.tracks:
        u = uuid.UUID(t.id)
        assert u.version == 4 and u.bytes == t.uuid_bytes
    again, _ = _run(batches, seed=3)
    other, _ = _run(batches, seed=4)
    assert [t.id for t in again.tracks] == [t.id for t in mgr.tracks]
    assert not {t.id for t in other.tracks} & {t.id for t in mgr.tracks}


def test_clutter_track_dies_unconfirmed_and_lost_object_is_deleted_after_misses():
    batches = []
    for k in range(12):
        ms = [_obs(60.0 * k, 1.0 + RATE * 60 * k)] if k < 5 else []
        if k == 1:
            ms.append(_obs(60.0, 3.0))                 # a single false detection
        batches.append((60.0 * k, ms))
    mgr, reps = _run(batches)
    obj, clutter = mgr.tracks
    assert clutter.created_at_update == 2 and clutter.status == "deleted"
    assert clutter.deleted_reason == "not-confirmed" and clutter.deleted_at_update == 5   # 4 opportunities
    assert obj.confirmed_at_update == 3
    assert obj.status == "deleted" and obj.deleted_reason == "misses"
    assert obj.deleted_at_update == 5 + TrackManagerConfig().max_misses
    assert all(r.started == () for r in reps[2:])


def test_custody_loss_deletes_and_below_horizon_is_no_opportunity():
    cfg = TrackManagerConfig(min_elevation_deg=5.0)
    b = [(0.0, [_obs(0.0, 1.0)]), (60.0, [_obs(60.0, 1.0 + RATE * 60)]),
         (120.0, [_obs(120.0, 1.0 + RATE * 120, el=1.2)])]   # 0.7 rad off: outside the gate, a new track
    mgr, reps = _run(b, cfg=cfg)
    assert mgr.tracks[0].status == "tentative" and mgr.tracks[0].hits == [True, True, False]
    assert len(mgr.tracks) == 1 and reps[2].started == ()    # whose first update raises: not kept
    assert reps[2].obs_track == (None,)
    # a track predicted below the mask is not expected: no miss is scored
    low = [(0.0, [_obs(0.0, 1.0, el=0.01)]), (60.0, []), (120.0, [])]
    mgr, _ = _run(low, cfg=cfg)
    assert mgr.tracks[0].hits == [True]
    # an update that raises deletes the track ("custody")
    mgr = TrackManager(FakeTrack, cfg, 0)
    mgr.process([_obs(0.0, 1.0, el=0.9)], 0.0)
    tr = mgr.tracks[0]
    tr.estimator.z = np.array([1.0, 1.1])                    # its prediction now sits where the poison is
    mgr.process([_obs(60.0, 1.0 + RATE * 60, el=1.1)], 60.0)
    assert tr.status == "deleted" and tr.deleted_reason == "custody"
    with pytest.raises(ValueError):
        mgr.process([_obs(61.0, 1.0)], 60.0)


class WideTrack(FakeTrack):
    """A track whose prediction stays degrees wide (as one born of a false detection does)."""

    def predict_measurement(self, t_s, site):
        pm = super().predict_measurement(t_s, site)
        return None if pm is None else PredictedMeasurement([1.0], pm.z_hat, (np.eye(2) * 1e-4)[None])


def test_track_score_keeps_a_diffuse_track_tentative():
    """Hits that are no likelier than clutter never reach the score; M-of-N alone confirms them."""
    batches = [(60.0 * k, [_obs(60.0 * k, 1.0 + RATE * 60 * k)]) for k in range(10)]
    mgr = TrackManager(WideTrack, TrackManagerConfig(), 0)
    reps = [mgr.process(ms, t, clutter_density=1000.0) for t, ms in batches]
    first = mgr.tracks[0]
    assert first.hits[:8] == [True] * 8 and 0.0 < first.score < 14.0
    assert first.status == "deleted" and first.deleted_reason == "not-confirmed" and first.deleted_at_update == 8
    assert reps[8].started                                   # the next observation starts a new one
    loose = TrackManager(WideTrack, TrackManagerConfig(confirm_score=-math.inf), 0)
    for t, ms in batches[:3]:
        loose.process(ms, t, clutter_density=1000.0)
    assert loose.tracks[0].status == "confirmed" and loose.tracks[0].confirmed_at_update == 3


def test_new_site_inflation_widens_a_tracks_first_gate_from_a_new_site():
    from hpgm_ros.astro.frames import COLLEGE_STATION, Site

    teide = Site(28.30, -16.51, 2390.0)
    off = 2e-3   # 20 sigma of the fake spread (1e-4 rad) off the prediction: d2 ~ 400, outside the 18.4 gate
    def run(inflation):
        mgr = TrackManager(FakeTrack, TrackManagerConfig(new_site_inflation=inflation), 0)
        for k in range(3):
            mgr.process([_obs(60.0 * k, 1.0 + RATE * 60 * k)], 60.0 * k, COLLEGE_STATION)
        (tr,) = mgr.live()
        rep = mgr.process([_obs(180.0, 1.0 + RATE * 180 + off)], 180.0, teide)
        return mgr, tr, rep
    mgr, tr, rep = run(1.0)
    assert rep.obs_track[0] != tr.id and tr.hits[-1] is False
    mgr, tr, rep = run(400.0)   # spread x 20: d2 ~ 1, inside the gate
    assert rep.obs_track[0] == tr.id and tr.hits[-1] is True
    assert len(tr.sites) == 2
    # a second observation from Teide is not inflated any more
    pm = tr.estimator.predict_measurement(240.0, teide)
    assert pm.Pzz[0, 0, 0] == pytest.approx(1e-8)
