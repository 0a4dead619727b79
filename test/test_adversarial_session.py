"""Adversarial reproductions of the reliability and security review that live in the tracking session.
Items are the rows "#" of the table in docs/RELIABILITY.md, "Adversarial cases".

Offline, through :class:`hpgm_ros.tracking.session.TrackingSession` with the real H-PGM filter on
the NRHO scenario (500 particles), so the node and the studies share the behaviour (the node ==
offline bit-identity test is in test_session.py). Each test failed on the commit before its fix:

* Item 1: one forged future-epoch observation (+1 day, inside max_gap_s) was fused and every
  later true observation refused as ``old``; now a far forward jump is held until the next
  observation confirms it, and a run of far ``old`` observations re-initialises at their epochs.
* Item 8: a refused (gated) observation consumed the filter's random stream; now a run with one
  gated junk observation is bit-identical to the run without it.
* Item 5: cheap checks before journaling, a bounded queue (``overflow``), pruned caches.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.custody import CustodyConfig, jump_threshold_s
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

PARTICLES = {"filter.n_particles": 500, "filter.pgm2.mcmc.n_chains": 50, "seed": 5, "metrics_samples": 100}
DAY = 86400.0


def _real_session(**session_changes):
    from hpgm_ros.nodes.common import frame_model_from, site_from
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS, filter_config_from, session_config_from

    p = {s.name: s.default for s in PARAMETERS}
    p.update(PARTICLES)
    filt = Filter(filter_config_from(p), AzElModel(site_from(p), frame_model_from(p)))
    cfg = replace(session_config_from(p), **session_changes)
    return TrackingSession(filt, np.random.default_rng(p["seed"]), config=cfg,
                           metrics_rng=np.random.default_rng([p["seed"], 0x6D]))


@pytest.fixture(scope="module")
def nrho_obs():
    pytest.importorskip("rclpy")  # the parameter table lives with the node
    from hpgm_ros.scenarios.paper import build_scenario

    return build_scenario("nrho", seed=1).observations


def _forged(t_s: float) -> AnglesMeasurement:
    return AnglesMeasurement(float(t_s), np.array([1.0, 0.5]), np.array([1e-5, 1e-5]))  # the review's angles


# ------------------------------------------------------------------ item 1: forged future epochs
def test_a_forged_future_epoch_no_longer_blinds_the_tracker(nrho_obs):
    """After 4 true updates, observations stamped +1 day and +20 days (inside max_gap_s = 30 days)
    with arbitrary angles; then the 11 true ones. Before: the +1 day one was fused (the long
    propagation passes the gate) and 11 of 11 true ones were refused as old."""
    obs = list(nrho_obs)
    s = _real_session()
    s.run(obs[:4])
    assert s.state.n_updates == 4
    t4 = obs[3].t_s
    out = s.run([_forged(t4 + DAY)])
    assert [r.outcome for r in out] == ["held"] and s.status().jump_pending  # custody WARN meanwhile
    assert s.state.t_s == t4
    out = s.run([_forged(t4 + 20 * DAY)])  # inconsistent with the held one: that is refused, this held
    assert [r.outcome for r in out] == ["held"] and s.rejected["jump"] == 1
    out = s.run(obs[4:15])
    assert [r.outcome for r in out] == ["updated"] * 11, [r.outcome for r in out]
    assert s.state.n_updates == 15 and s.state.t_s == obs[14].t_s
    assert s.rejected["jump"] == 2 and s.rejected["old"] == 0 and s.n_rejected == 2
    assert s.custody.streak == 0 and s.custody.resets == 0 and not s.status().jump_pending


def _diag_custody(s):
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes.common import level_name
    from hpgm_ros.nodes.tracker import diagnostics as diag

    st = diag.custody_status("t", s.status(), 0.9999)
    return level_name(st.level), st.message


# a cheap scripted filter for the policy cases: the estimate moves to the observation's epoch
class _Scripted(Filter):
    def __init__(self):
        super().__init__(FilterConfig(method="hpgm", n_particles=100), AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))

    def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
        rng.random()
        k = state.n_updates + 1
        mix = GaussianMixture(np.ones(1), np.full((1, 6), float(k)), np.eye(6)[None] * 1e4)
        return (FilterState(meas.t_s, k, None, None, mix, False),
                StepInfo(meas.t_s, k, self.config.stage_for(k), 1, 0.0))


def _scripted(**custody):
    return TrackingSession(_Scripted(), np.random.default_rng(1), config=SessionConfig(custody=CustodyConfig(**custody)))


def _m(t_s, az=0.5):
    return AnglesMeasurement(float(t_s), (az, 0.3), (1e-5, 1e-5))


def test_two_consistent_far_observations_confirm_a_real_gap():
    s = _scripted(max_gap_s=30 * DAY)
    s.run([_m(100.0 * k) for k in range(1, 5)])  # cadence 100 s: threshold max(20 x 100, 3600) = 3600 s
    assert jump_threshold_s(s._fused_gaps, 20.0, 3600.0) == 3600.0
    assert [r.outcome for r in s.run([_m(DAY)])] == ["held"]
    out = s.run([_m(DAY + 100.0)])  # consistent with the held one: a real gap, both fused in order
    assert [(r.outcome, r.t_s) for r in out] == [("updated", DAY), ("updated", DAY + 100.0)]
    assert s.state.n_updates == 6 and s.n_rejected == 0 and s.custody.streak == 0
    # the confirming one may also come first in epoch order (out-of-order pair): still epoch order
    s.run([_m(2 * DAY + 100.0)])
    out = s.run([_m(2 * DAY)])
    assert [r.t_s for r in out] == [2 * DAY, 2 * DAY + 100.0] and s.state.n_updates == 8
    # the paper's cadences never hold anything (they are used in the thresholds' docstring)
    for gaps, nxt in (([2400.0] * 3, 2400.0), ([89523.0, 110317.0, 426042.0], 88993.0),
                      ([10800.0] * 3, 116705.0)):
        assert nxt <= jump_threshold_s(gaps, 20.0, 3600.0)


def test_a_pending_jump_is_a_custody_warning_and_the_track_refuses_it():
    s = _scripted(max_gap_s=30 * DAY)
    s.run([_m(100.0 * k) for k in range(1, 5)])
    s.run([_m(DAY)])
    level, msg = _diag_custody(s)
    assert level == "WARN" and "forward jump pending" in msg
    out = s.run([_m(500.0)])  # consistent with the estimate: the held one is refused as a jump
    assert [r.outcome for r in out] == ["updated"] and s.rejected["jump"] == 1 and s.custody.streak == 0
    assert _diag_custody(s)[0] == "OK"


def test_a_run_of_far_old_observations_reinitialises_at_their_epochs():
    """Every old one counts in the streak; custody_loss_streak consecutive far old ones with
    consistent epochs lose custody and re-initialise with PGM-II at their epochs."""
    s = _scripted(max_streak=3)
    # a confirmed gap (a forged pair), then a stream for longer than the jump threshold (3600 s) after
    # it: the jump is no longer reversible (a returning stream inside the threshold rolls it back:
    # test_adversarial_graph.py), so the old-run rule is what recovers
    s.run([_m(100.0 * k) for k in range(1, 5)] + [_m(DAY + 100.0 * k) for k in range(38)])
    assert s.state.t_s == DAY + 3700.0 and s._pre_jump is None
    out = s.run([_m(500.0)])
    assert out[0].outcome == "old" and s.custody.streak == 1
    out = s.run([_m(600.0), _m(700.0)])
    assert [(r.outcome, r.t_s) for r in out] == [("old", 600.0), ("updated", 500.0), ("updated", 600.0),
                                                 ("updated", 700.0)]
    assert s.custody.resets == 1 and s.state.n_updates == 3 and s.state.t_s == 700.0 and s.n_rollbacks == 0
    # refused as old when they came, used at the re-initialisation: the refusals are taken back, so
    # every observation is counted once (received == refused + duplicates + used)
    assert s.rejected["old"] == 0 and s.n_rejected == 0
    # late data near the estimate (within the threshold) counts in the streak but never re-initialises
    s.run([_m(690.0), _m(695.0), _m(698.0)])
    assert s.custody.resets == 1 and s.custody.streak == 3 and s.state.t_s == 700.0


# ------------------------------------------------------------------ item 8: refusals draw nothing
def test_a_gated_junk_observation_leaves_the_run_bit_identical(nrho_obs):
    obs = list(nrho_obs)
    junk = AnglesMeasurement(0.5 * (obs[4].t_s + obs[5].t_s),
                             np.array([(obs[4].z[0] + math.radians(1.0)) % (2 * math.pi), obs[4].z[1]]),
                             np.asarray(obs[4].sigma_rad))
    clean, dirty = _real_session(), _real_session()
    clean.run(obs[:7])
    out = dirty.run(obs[:5] + [junk] + obs[5:7])
    assert [r.outcome for r in out].count("gated") == 1 and dirty.rejected["gated"] == 1
    a, b = clean.state, dirty.state
    assert a.n_updates == b.n_updates == 7
    assert np.array_equal(a.particles, b.particles)
    for name in ("weights", "means", "covs"):
        assert np.array_equal(getattr(a.mixture, name), getattr(b.mixture, name)), name
    assert clean.rng.bit_generator.state == dirty.rng.bit_generator.state


# ------------------------------------------------------------------ item 5: floods
def test_junk_is_refused_before_the_journal_and_the_queue_is_bounded(tmp_path, monkeypatch):
    """With a FileStore, well-formed junk (an exact copy, the fused epoch, older than the estimate,
    certainly beyond max_gap_s) costs no fsync; a full queue refuses as ``overflow``."""
    import os

    from hpgm_ros.tracking.store import FileStore

    s = TrackingSession(_Scripted(), np.random.default_rng(1), store=FileStore(str(tmp_path / "s.state")),
                        config=SessionConfig(max_queue=3, custody=CustodyConfig(max_gap_s=30 * DAY)))
    try:
        for k in range(1, 5):
            s.run([_m(100.0 * k)])
        assert s.state.t_s == 400.0
        n0 = len(s.journal)  # the last fused one stays until two snapshots contain it
        fsyncs = []
        monkeypatch.setattr(os, "fsync", lambda fd: fsyncs.append(fd))
        junk = [_m(100.0), _m(400.0, az=0.7), _m(250.0, az=0.1), _m(400.0 + 40 * DAY)]
        got = [s.submit(m, s.epoch_unix_s + m.t_s) for m in junk]
        assert [(r.status, r.reason) for r in got] == [("duplicate", ""), ("duplicate", ""), ("refused", "old"),
                                                        ("refused", "gap")]
        assert fsyncs == [] and len(s.journal) == n0 and s.queue_depth == 0
        got = [s.submit(_m(500.0 + k), s.epoch_unix_s + 500.0 + k) for k in range(5)]
        assert [r.reason for r in got] == ["", "", "", "overflow", "overflow"] and s.rejected["overflow"] == 2
        assert s.queue_depth == 3 and len(s.journal) == n0 + 3  # only the accepted ones were journaled
    finally:
        s.close()


def test_without_state_file_processed_entries_leave_the_journal():
    s = _scripted()
    s.run([_m(100.0 * k) for k in range(1, 200)])
    assert len(s.journal) == 0 and s._done_now == [] and s.state.n_updates == 199


def _node(ros_context, ns, **params):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    base = {"filter.n_particles": 300, "truth_wait_s": 0.0, "metrics_samples": 100}
    base.update(params)
    return TrackerNode(context=ros_context, namespace=ns,
                       parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])


def test_truth_cache_is_capped_and_pruned_and_dds_losses_are_counted(ros_context, nrho_obs):
    from rclpy.serialization import serialize_message

    from hpgm_ros.msg import encode_angles_observation
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import encode_truth_odometry

    node = _node(ros_context, "/adv_flood", max_queue=50)
    try:
        for k in range(200):  # a flood of truths: at most max_queue kept
            node._on_truth(encode_truth_odometry(1.7e9 + k, np.arange(6.0), "eci"))
        assert len(node._truth) == 50 and min(node._truth) == round((1.7e9 + 150) * 1e6)
        node._truth_at(1.7e9 + 180)  # the estimate reached this epoch: earlier ones go
        assert min(node._truth) == round((1.7e9 + 180) * 1e6)
        # malformed CDR is counted, not dropped unseen; gaps in a sensor's sequence numbers are losses
        node._on_observation_raw(b"\x00\x01\x00\x00garbage", {"publication_sequence_number": 1})
        assert node.rejected["contract"] == 1 and "malformed CDR" in node.last_reject
        epoch = node._epoch_unix
        raw = [serialize_message(encode_angles_observation(observation_from_measurement(
            o, epoch, frame_id="college_station_enu", sensor_id="cam"))) for o in nrho_obs[:3]]
        for data, seq in zip(raw, (1, 2, 7), strict=False):
            node._on_observation_raw(data, {"publication_sequence_number": seq})
        assert node.n_lost == 4 and node.n_received == 4
        from hpgm_ros.nodes.tracker import diagnostics as diag

        st = diag.observations_status("t", node.session.status(), 1, "hpgm/observations", node.n_lost)
        assert {kv.key: kv.value for kv in st.values}["lost"] == "4"
    finally:
        node.destroy_node()


def test_the_cadence_survives_a_restart(tmp_path):
    """The fused gaps (the jump rule's cadence) are part of the snapshot: a resumed session holds
    the same jumps as one that never stopped."""
    from hpgm_ros.tracking.store import FileStore

    path = str(tmp_path / "s.state")
    s = TrackingSession(_Scripted(), np.random.default_rng(1), store=FileStore(path))
    s.run([_m(100.0 * k) for k in range(1, 6)])
    gaps = list(s._fused_gaps)
    s.close()
    again = TrackingSession(_Scripted(), np.random.default_rng(1), store=FileStore(path))
    try:
        assert list(again._fused_gaps) == gaps == [100.0] * 4
        assert [r.outcome for r in again.run([_m(DAY)])] == ["held"]
    finally:
        again.close()
