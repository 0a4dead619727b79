"""The tracking session (hpgm_ros/tracking/session.py): its policies, and one loop for node and studies.

* Policies, on a scripted filter (a :class:`Filter` whose ``update`` is replaced by a cheap,
  deterministic one, so each rule is checked in milliseconds): epoch order and the reorder delay,
  the three kinds of duplicate, old observations and time jumps, the custody streak (gated,
  far too old) and ``reacquiring``, the fuse-once bounds policy, counters, resume from a FileStore.
* The real thing: a scripted NRHO stream (an out-of-order pair, an exact duplicate, a junk
  observation the gate refuses) gives the bit-identical final mixture and random-generator state
  offline through the session and through the TrackerNode in process (same seeds).
"""
from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.faults import BoundsInconsistent
from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.priors import UniformCharacteristics
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.custody import CustodyConfig, CustodyState, GuardedStep, old_observation, still_reacquiring
from hpgm_ros.tracking.persistence import PersistenceError
from hpgm_ros.tracking.session import SessionConfig, TrackingSession
from hpgm_ros.tracking.store import FileStore

GATED_AZ = 3.0  # the scripted filter gates any observation with az above this (rad)
BAD_AZ = 2.5    # ... and raises a numerical fault for az in (BAD_AZ, GATED_AZ]


class ScriptedFilter(Filter):
    """``update`` moves the estimate to the observation's epoch (one Gaussian at [k]*6 after update
    k), gates az > GATED_AZ once there is an estimate, faults for az in (BAD_AZ, GATED_AZ], refuses
    range bounds with a negative lower bound, and records what it was called with. Draws one number
    from ``rng`` per update (a stream to check)."""

    def __init__(self, fuse=()):
        super().__init__(FilterConfig(method="hpgm", n_particles=100, fuse=tuple(fuse)), AzElModel(Site(30.6, -96.3, 100.0),
                                                                                   FrameModel()))
        self.calls: list[tuple[float, object]] = []

    def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
        rng.random()
        self.calls.append((meas.t_s, bounds if use_bounds else None))
        k = state.n_updates + 1
        if meas.z[0] > GATED_AZ and state.n_updates > 0:  # a gate needs a predicted estimate (PGM-I)
            return state, StepInfo(meas.t_s, k, "pgm1", 1, 0.0, gate_d2=99.0, gated=True)
        if BAD_AZ < meas.z[0] <= GATED_AZ:
            raise ValueError("covariance not positive definite")
        fused = ()
        if use_bounds and bounds is not None and self.config.fuse and not state.characteristics_fused:
            if np.any(bounds.bounds["range"][0] < 0):
                raise BoundsInconsistent("no particle satisfies the bounds")
            fused = self.config.fuse
        mix = GaussianMixture(np.ones(1), np.full((1, 6), float(k)), np.eye(6)[None] * 1e4)
        new = FilterState(meas.t_s, k, None, None, mix, state.characteristics_fused or bool(fused))
        return new, StepInfo(meas.t_s, k, self.config.stage_for(k), 1, 0.0, fused=fused)


def _meas(t_s, az=0.5, el=0.3):
    return AnglesMeasurement(float(t_s), (az, el), (1e-5, 1e-5))


def _session(fuse=(), store=None, **cfg):
    filt = ScriptedFilter(fuse)
    s = TrackingSession(filt, np.random.default_rng(1), config=SessionConfig(**cfg),
                        metrics_rng=np.random.default_rng(2), store=store)
    return s, filt


def _drain(s):
    out = []
    while (r := s.process_next(math.inf)) is not None:
        out.append(r)
    return out


def _range_bounds(lo=1e5):
    return UniformCharacteristics({"range": (np.array([lo]), np.array([5e5]))})


# ------------------------------------------------------------------------------------------ policies
def test_epoch_order_and_the_reorder_delay():
    s, filt = _session()
    s.submit(_meas(200.0), 1.0e9 + 200.0, now_monotonic=10.0)
    s.submit(_meas(100.0), 1.0e9 + 100.0, now_monotonic=10.5)  # arrives later, earlier epoch
    assert s.next_ready(10.6, reorder_delay_s=1.0) == pytest.approx(0.9)  # the head (t = 100) waits
    assert s.process_next(10.6, reorder_delay_s=1.0) is None and s.queue_depth == 2
    r = s.process_next(11.5, reorder_delay_s=1.0)
    assert r.outcome == "updated" and r.t_s == 100.0 and r.publish
    assert s.process_next(11.5, reorder_delay_s=1.0).t_s == 200.0
    assert [c[0] for c in filt.calls] == [100.0, 200.0] and s.idle and s.next_ready(12.0) is None
    assert [h.info.index for h in s.history] == [1, 2] and s.history[-1].stamp == 1.0e9 + 200.0


def test_duplicates_exact_copy_same_epoch_and_repeat_of_a_refused_one():
    s, filt = _session(duplicate_tolerance_s=1e-3)
    assert s.submit(_meas(100.0), 100.0).accepted
    assert s.submit(_meas(100.0), 100.0).status == "duplicate"  # exact copy, still queued
    _drain(s)
    assert s.submit(_meas(100.0), 100.0).status == "duplicate"  # exact copy, already processed
    # another message at the fused epoch: a duplicate at receipt (before the journal)
    assert s.submit(_meas(100.0005, az=0.6), 100.0005).status == "duplicate"
    s.submit(_meas(300.0, az=GATED_AZ + 0.1), 300.0)             # gated
    s.submit(_meas(300.0, az=GATED_AZ + 0.1), 300.0 + 1e-9)      # same epoch and angles as the gated one
    out = _drain(s)
    assert [r.outcome for r in out] == ["gated", "duplicate"]
    assert s.n_duplicates == 4 and len(filt.calls) == 2 and s.rejected["gated"] == 1 and s.n_rejected == 1
    assert s.status().n_duplicates == 4 and s.state.n_updates == 1


def test_old_observations_and_time_jumps():
    s, _ = _session()
    s.run([_meas(100.0), _meas(200.0)])
    r = s.submit(_meas(150.0), 150.0)  # refused at receipt, before the journal
    assert r.reason == "old" and s.queue_depth == 0 and len(s.journal) == 0
    assert s.rejected["old"] == 1 and s.state.t_s == 200.0 and s.custody.streak == 1
    s.configure(reset_on_time_jump_s=50.0)
    s.submit(_meas(120.0), 120.0)
    r = _drain(s)[0]
    assert r.outcome == "updated" and r.state.n_updates == 1 and r.state.t_s == 120.0  # from the prior


def test_custody_streak_reinitialises_and_reacquires():
    s, filt = _session(custody=CustodyConfig(max_streak=3))
    s.run([_meas(100.0), _meas(200.0), _meas(300.0)])
    out = s.run([_meas(400.0 + 10 * k, az=GATED_AZ + 0.1 + 0.01 * k) for k in range(3)])
    assert [r.outcome for r in out] == ["gated", "gated", "reinitialised"]
    assert s.custody.resets == 1 and s.custody.streak == 0 and s.reacquiring and s.state.n_updates == 1
    assert "3 consecutive gated" in s.last_custody_loss and s.rejected["gated"] == 2
    # the re-initialisation is the first update from the prior (no gate there); good observations
    # leave PGM-II again after n_pgm2 = 2 updates
    s.run([_meas(500.0), _meas(600.0)])
    assert s.state.n_updates == 3 and not s.reacquiring and s.status().custody.resets == 1


def test_numerical_faults_are_refused_then_lose_custody():
    s, _ = _session(custody=CustodyConfig(max_streak=2))
    s.run([_meas(100.0)])
    r = s.run([_meas(200.0, az=BAD_AZ + 0.1)])[0]
    assert r.outcome == "refused" and r.reason == "numerical" and s.rejected["numerical"] == 1
    assert r.state is s.state and s.state.t_s == 100.0 and s.custody.streak == 1
    r = s.run([_meas(300.0, az=BAD_AZ + 0.2)])[0]  # the streak reaches 2; re-initialising fails too
    assert r.outcome == "reset" and s.state.t_s is None and s.reacquiring and s.rejected["numerical"] == 2


def test_far_too_old_observations_count_toward_custody_loss():
    """After a re-initialisation at a corrupted epoch far ahead, true observations are all "old":
    custody_loss_streak of them, with consistent epochs, far before the estimate (more than
    min(jump threshold, max_gap_s)) re-initialise from the prior at their epochs."""
    s, _ = _session(custody=CustodyConfig(max_streak=2, max_gap_s=1000.0))
    s.run([_meas(1e6)])
    out = s.run([_meas(100.0), _meas(110.0)])
    assert [r.outcome for r in out] == ["old", "updated", "updated"]  # both fused, in epoch order
    assert [r.t_s for r in out] == [100.0, 100.0, 110.0]
    # the first was refused as old when it came, then used: the refusal is taken back (counted once)
    assert s.rejected["old"] == 0 and s.custody.resets == 1 and s.reacquiring
    assert s.state.t_s == 110.0 and s.state.n_updates == 2


def test_custody_rules_old_observation_and_reacquiring():
    cfg = CustodyConfig(max_streak=2, max_gap_s=10.0)
    assert old_observation(CustodyState(), cfg, 100.0, 95.0) is None  # within max_gap_s: only "old"
    c, msg = old_observation(CustodyState(0, 4, "before"), cfg, 100.0, 80.0)
    assert c == CustodyState(1, 4, "before") and msg == ""
    c, msg = old_observation(c, cfg, 100.0, 85.0)
    assert c == CustodyState(0, 5, msg) and msg.startswith("custody lost (2 consecutive unusable")
    c, msg = old_observation(CustodyState(7), CustodyConfig(max_streak=0, max_gap_s=10.0), 100.0, 0.0)
    assert c.streak == 8 and msg == ""  # max_streak 0: never lost
    lost = GuardedStep("reinitialised", FilterState(1.0, 1), None, CustodyState(0, 1), "custody", "lost")
    assert still_reacquiring(False, lost, n_pgm2=2)
    assert still_reacquiring(True, GuardedStep("updated", FilterState(2.0, 2), None, CustodyState()), 2)
    assert not still_reacquiring(True, GuardedStep("updated", FilterState(3.0, 3), None, CustodyState()), 2)
    assert still_reacquiring(True, GuardedStep("gated", FilterState(3.0, 3), None, CustodyState(1)), 2)


def test_bounds_fused_once_at_the_first_update_or_the_next_after_they_arrive():
    s, filt = _session(fuse=("range",))
    s.submit_bounds(_range_bounds())
    s.run([_meas(100.0), _meas(200.0)])
    assert filt.calls[0][1] is not None and filt.calls[1][1] is None and s.fused_at == 1
    assert s.submit_bounds(_range_bounds()).status == "duplicate" and s.bounds is not None  # kept for re-inits

    s, filt = _session(fuse=("range",))
    s.run([_meas(100.0)])
    s.submit_bounds(_range_bounds())
    out = s.run([_meas(200.0), _meas(300.0)])
    assert out[0].info.fused == ("range",) and s.fused_at == 2 and filt.calls[2][1] is None

    s, filt = _session(fuse=("range",))
    assert s.submit_bounds(UniformCharacteristics({"energy": (np.array([-1.0]), np.array([1.0]))})).reason == "missing"
    s.submit_bounds(_range_bounds(lo=-1.0))  # no particle satisfies them: refused at the update, dropped
    r = s.run([_meas(100.0)])[0]
    assert r.outcome == "updated" and r.info.fused == () and s.bounds is None
    assert s.bounds_rejected == dict(s.bounds_rejected, missing=1, inconsistent=1) and s.fused_at is None


def test_metrics_once_per_update_with_the_truth_and_their_own_stream():
    s, filt = _session()
    asked = []

    def truth_at(stamp):
        asked.append(stamp)
        return np.full(6, 1.0)

    s.run([_meas(100.0), _meas(200.0, az=GATED_AZ + 0.5)], truth_at=truth_at)
    assert asked == [s.epoch_unix_s + 100.0]  # the gated one has no new posterior: no metrics
    m = s.history[0]
    assert m.nees == pytest.approx(0.0, abs=1e-12) and 0.0 <= m.truth_hpd <= 1.0
    rng_after = s.rng.bit_generator.state
    s2, _ = _session()
    s2.metrics_rng = None  # no metrics: the filter's stream is the same
    s2.run([_meas(100.0), _meas(200.0, az=GATED_AZ + 0.5)])
    assert s2.rng.bit_generator.state == rng_after and np.isnan(s2.history[0].nees)


def test_refusals_before_the_session_are_counted_by_reason():
    s, _ = _session()
    s.refuse("site", "another site")
    st = s.status()
    assert st.n_received == 1 and st.rejected["site"] == 1 and st.last_reject == "site: another site"
    with pytest.raises(dataclasses.FrozenInstanceError):
        st.n_received = 2  # frozen


def test_file_store_resume_replays_the_journal_and_keeps_the_counters(tmp_path):
    path = str(tmp_path / "run" / "s.state")
    s, _ = _session(store=FileStore(path))
    s.run([_meas(100.0), _meas(200.0, az=GATED_AZ + 0.5)])
    s.submit(_meas(300.0), s.epoch_unix_s + 300.0)  # journaled, not processed: "killed" here
    st = s.state
    s.close()
    ref, _ = _session()  # a run that never stopped
    ref.run([_meas(100.0), _meas(200.0, az=GATED_AZ + 0.5), _meas(300.0)])
    again, _ = _session(store=FileStore(path))
    try:
        assert again.resumed_from["update"] == 1 and again.state.t_s == st.t_s
        assert again.rejected["gated"] == 0  # the gated one came after the last snapshot: replayed
        assert again.queue_depth == 2 and again.n_received == 2
        out = _drain(again)
        assert [r.outcome for r in out] == ["gated", "updated"] and again.rejected["gated"] == 1
        assert again.rng.bit_generator.state == ref.rng.bit_generator.state  # the saved stream continued
        assert again.state.t_s == ref.state.t_s == 300.0 and again.custody == ref.custody
        with pytest.raises(PersistenceError, match="locked by another process"):  # one session per file
            FileStore(path).open(again.fingerprint, (), None)
    finally:
        again.close()



# ------------------------------------------------------------------------ one loop: node == offline
N_PART = {"filter.n_particles": 500, "filter.pgm2.mcmc.n_chains": 50, "seed": 5, "truth_wait_s": 0.0, "metrics_samples": 100,
          "reorder_delay_s": 1.0}


def _stream(sc, epoch_unix):
    """Messages: observations 0-4, observation 1 again (an exact duplicate), 3 and 2 swapped (out of
    order), and a junk observation (another object, 1 deg off in azimuth) between 3 and 4."""
    import dataclasses

    from hpgm_ros.msg.convert import observation_from_measurement

    obs = [observation_from_measurement(o, epoch_unix, frame_id="college_station_enu", sensor_id="t")
           for o in sc.observations[:5]]
    junk = dataclasses.replace(obs[3], stamp=0.5 * (obs[3].stamp + obs[4].stamp),
                               az_rad=(obs[3].az_rad + math.radians(1.0)) % (2 * math.pi))
    return [obs[0], obs[1], obs[1], obs[3], obs[2], junk, obs[4]]


def test_scripted_stream_is_bit_identical_offline_and_through_the_node(ros_context):
    pytest.importorskip("rclpy")
    from rclpy.parameter import Parameter

    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation
    from hpgm_ros.msg.convert import measurement_from_observation
    from hpgm_ros.nodes.common import epoch_unix_s, frame_model_from, site_from
    from hpgm_ros.nodes.tracker import PARAMETERS, TrackerNode, filter_config_from, session_config_from
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    epoch = epoch_unix_s(sc.model)
    msgs = [encode_angles_observation(m) for m in _stream(sc, epoch)]

    node = TrackerNode(context=ros_context, namespace="/session_same",
                       parameter_overrides=[Parameter(k, value=v) for k, v in N_PART.items()])
    try:
        for m in msgs:  # within the reorder delay: the worker sees them all in epoch order
            node._on_observation(m)
        deadline = time.monotonic() + 60.0
        while not (node.idle and len(node.history) == 5) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert len(node.history) == 5 and node.n_duplicates == 1 and node.rejected["gated"] == 1
        node_state, node_rng = node.state, node.rng.bit_generator.state
    finally:
        node.destroy_node()

    p = {s.name: s.default for s in PARAMETERS}
    p.update(N_PART)
    cfg = filter_config_from(p)
    filt = Filter(cfg, AzElModel(site_from(p), frame_model_from(p)))
    streams = run_streams(p["seed"])
    offline = TrackingSession(filt, streams["filter"], config=session_config_from(p), metrics_rng=streams["metrics"])
    for m in msgs:
        ob = decode_angles_observation(m)
        offline.submit(measurement_from_observation(ob, epoch), ob.stamp)
    out = _drain(offline)
    assert [r.outcome for r in out] == ["updated"] * 4 + ["gated", "updated"]
    st = offline.state
    assert st.n_updates == node_state.n_updates == 5 and offline.n_duplicates == 1
    for name in ("weights", "means", "covs"):
        assert np.array_equal(getattr(st.mixture, name), getattr(node_state.mixture, name)), name
    assert np.array_equal(st.particles, node_state.particles)
    assert offline.rng.bit_generator.state == node_rng
