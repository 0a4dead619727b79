"""Adversarial reproductions on the ROS graph and the catalog (docs/RELIABILITY.md, "The graph").

Each test failed on the commit before its fix:

* Oversized messages: a 4.8 MB observation was deserialised (seconds of CPU, hundreds of MB) before
  the size bounds refused it; ``hpgm/characteristics`` and ``hpgm/truth`` deserialised everything
  and the catalog's subscription was not raw (malformed CDR and DDS losses uncounted).
* Runtime parameters: anyone on the graph could set ``reset_on_time_jump_s`` to 0.001 or
  ``reorder_delay_s`` to 3600; a restart from the prior on a time jump was not a custody reset.
* Forged jumps: a consistent forged pair one day ahead (angles of the true orbit) was confirmed and
  never taken back; future-dated junk was journaled.
* Catalog births: every unassociated observation started a tentative track, without a cap.

The node tests build nodes in this process (``ros_context``: LOCALHOST, this session's domain) and
call their callbacks directly: seconds, no discovery.
"""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.custody import CustodyConfig
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

DAY = 86400.0


# ------------------------------------------------------------------ helpers
class _Scripted(Filter):
    """The estimate moves to the observation's epoch; a draw per update (as test_adversarial_session)."""

    def __init__(self):
        super().__init__(FilterConfig(method="hpgm", n_particles=100), AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))

    def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
        rng.random()
        k = state.n_updates + 1
        mix = GaussianMixture(np.ones(1), np.full((1, 6), float(meas.z[0])), np.eye(6)[None] * 1e4)
        return (FilterState(meas.t_s, k, None, None, mix, False),
                StepInfo(meas.t_s, k, self.config.stage_for(k), 1, 0.0))


def _scripted(**cfg):
    custody = cfg.pop("custody", {})
    return TrackingSession(_Scripted(), np.random.default_rng(1),
                           config=SessionConfig(custody=CustodyConfig(**custody), **cfg))


def _m(t_s, az=0.5):
    return AnglesMeasurement(float(t_s), (az, 0.3), (1e-5, 1e-5))


def _tracker(ros_context, ns, **params):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    base = {"filter.n_particles": 300, "truth_wait_s": 0.0, "metrics_samples": 100}
    base.update(params)
    return TrackerNode(context=ros_context, namespace=ns,
                       parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])


def _obs_carriers(n, sensor_id="cam"):
    from hpgm_ros.msg import encode_angles_observation
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import epoch_unix_s
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    epoch = epoch_unix_s(sc.model)
    return [encode_angles_observation(observation_from_measurement(o, epoch, frame_id="college_station_enu",
                                                                   sensor_id=sensor_id))
            for o in sc.observations[:n]]


def _inflate(msg, n_keys=200_000):
    """``msg`` (a DiagnosticArray carrier) with ``n_keys`` more KeyValues: about 4.8 MB serialised."""
    import copy

    from diagnostic_msgs.msg import KeyValue

    m = copy.deepcopy(msg)
    m.status[0].values = list(m.status[0].values) + [KeyValue(key=f"k{i}", value="x" * 8) for i in range(n_keys)]
    return m


def _counting_deserialiser(monkeypatch):
    """Count every deserialisation (rclpy's, and the tracker's own import of it where it has one)."""
    import rclpy.serialization

    import hpgm_ros.nodes.tracker as tracker_module

    real = rclpy.serialization.deserialize_message
    sizes = []

    def counting(data, msg_type):
        sizes.append(len(data))
        return real(data, msg_type)

    monkeypatch.setattr(rclpy.serialization, "deserialize_message", counting)
    monkeypatch.setattr(tracker_module, "deserialize_message", counting, raising=False)
    return sizes


# ------------------------------------------------------------------ oversized messages
def test_oversized_input_is_dropped_before_deserialising_on_every_tracker_topic(ros_context, monkeypatch):
    from rclpy.serialization import serialize_message

    from hpgm_ros.nodes.common import encode_truth_odometry

    good = _obs_carriers(1)[0]
    big = serialize_message(_inflate(good))
    assert len(big) > 4_000_000
    node = _tracker(ros_context, "/graph_size")
    try:
        assert node.sub_obs.raw and node.sub_bounds.raw and node.sub_truth.raw
        sizes = _counting_deserialiser(monkeypatch)
        t0 = time.perf_counter()
        for _ in range(3):
            node.sub_obs.callback(big, {"publication_sequence_number": 1})
        node.sub_bounds.callback(big, {})
        node.sub_truth.callback(big, {})
        dt = time.perf_counter() - t0
        assert not [n for n in sizes if n > 65536], sizes  # never deserialised
        assert node.rejected["size"] == 3 and node.bounds_rejected["size"] == 1
        assert node.truth_refused["size"] == 1
        print(f"\n5 messages of {len(big) / 1e6:.1f} MB refused in {dt * 1e3:.1f} ms")
        # malformed CDR on the bounds and truth topics is counted too; a good truth still goes in
        node.sub_bounds.callback(b"\x00\x01\x00\x00junk", {})
        node.sub_truth.callback(b"\x00\x01\x00\x00junk", {})
        assert node.bounds_rejected["contract"] == 1 and node.truth_refused["contract"] == 1
        node.sub_truth.callback(serialize_message(encode_truth_odometry(1.7e9, np.arange(6.0), "x")), {})
        assert len(node._truth) == 1
        node.sub_obs.callback(serialize_message(good), {"publication_sequence_number": 2})
        assert node.n_received == 4 and node.rejected["size"] == 3
    finally:
        node.destroy_node()


def test_the_catalog_subscription_is_raw_with_a_byte_limit_and_counts_losses(ros_context, monkeypatch):
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from hpgm_ros.nodes.catalog import CatalogNode

    node = CatalogNode(context=ros_context, namespace="/graph_cat",
                       parameter_overrides=[Parameter("filter.n_particles", value=200), Parameter("batch_delay_s", value=60.0),
                                            Parameter("diagnostics_max_tracks", value=2)])
    try:
        assert node.sub_obs.raw
        good = _obs_carriers(3, sensor_id="scope")
        sizes = _counting_deserialiser(monkeypatch)
        node.sub_obs.callback(serialize_message(_inflate(good[0])), {"publication_sequence_number": 1})
        node.sub_obs.callback(b"\x00\x01\x00\x00garbage", {"publication_sequence_number": 2})
        assert not [n for n in sizes if n > 65536]
        for msg, seq in zip(good, (3, 4, 9), strict=False):
            node.sub_obs.callback(serialize_message(msg), {"publication_sequence_number": seq})
        s = node.catalog.status()
        assert s["refused"] == {"size": 1, "contract": 1}, s["refused"]
        assert node.losses.n_lost == 4 and s["pending_observations"] == 3
        values = {kv.key: kv.value for kv in node.diagnostic_statuses()[0].values}
        assert values["lost"] == "4"
        # /diagnostics is bounded: 2 tracks listed, the others counted in one status
        from hpgm_ros.msg import decode_angles_observation, encode_angles_observation

        ob = decode_angles_observation(good[0])
        for k in range(1, 5):  # four more detections in the first batch: five tentative tracks in all
            node._on_observation(encode_angles_observation(replace(ob, az_rad=ob.az_rad + 0.2 * k)))
        node.catalog.flush()
        assert len(node.catalog.manager.live()) >= 5
        statuses = node.diagnostic_statuses()
        assert len(statuses) == 1 + 2 + 1 and statuses[-1].name.endswith("tracks not listed")
        rest = {kv.key: kv.value for kv in statuses[-1].values}
        assert int(rest["confirmed"]) + int(rest["tentative"]) == len(node.catalog.manager.live()) - 2
    finally:
        node.destroy_node()


# ------------------------------------------------------------------ runtime parameters
def test_runtime_safety_parameters_are_locked_and_bounded(ros_context):
    from rclpy.parameter import Parameter

    node = _tracker(ros_context, "/graph_params")
    try:
        for name, value in (("reset_on_time_jump_s", 0.001), ("reorder_delay_s", 3600.0), ("truth_wait_s", 60.0),
                            ("max_future_s", 1e9)):
            res = node.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful, name
            assert node.get_parameter(name).value != value
        assert node.session.config.reset_on_time_jump_s == 0.0
    finally:
        node.destroy_node()
    node = _tracker(ros_context, "/graph_params2", allow_runtime_reconfigure=True)
    try:  # reconfigurable by the operator's choice, still inside the bounds
        assert not node.set_parameters([Parameter("reset_on_time_jump_s", value=0.001)])[0].successful
        assert node.set_parameters([Parameter("reset_on_time_jump_s", value=3600.0)])[0].successful
        assert node.session.config.reset_on_time_jump_s == 3600.0
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="reset_on_time_jump_s"):
        _tracker(ros_context, "/graph_params3", reset_on_time_jump_s=0.001)


def test_a_restart_from_the_prior_on_a_time_jump_is_a_custody_reset():
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes.common import level_name
    from hpgm_ros.nodes.tracker import diagnostics as diag

    s = _scripted(reset_on_time_jump_s=60.0)
    s.run([_m(100.0 * k) for k in range(1, 9)])
    out = s.run([_m(250.0, az=0.7)])  # 550 s older than the estimate: restart from the prior
    assert out[-1].outcome == "updated" and s.state.n_updates == 1
    assert s.custody.resets == 1 and s.reacquiring and "time jumped back" in s.last_custody_loss
    st = diag.custody_status("t", s.status(), 0.9999)
    assert level_name(st.level) == "ERROR" and {kv.key: kv.value for kv in st.values}["custody_resets"] == "1"


# ------------------------------------------------------------------ forged jumps
def test_a_confirmed_jump_is_rolled_back_when_the_true_stream_returns():
    """After 4 updates, a flood of consistent junk one day ahead is held, confirmed and followed;
    the next true observation (consistent with the pre-jump estimate) rolls it back: the run is
    then bit-identical to the run without the junk, with no custody reset."""
    clean, dirty = _scripted(), _scripted()
    true = [_m(100.0 * k, az=0.5 + 1e-3 * k) for k in range(1, 8)]
    clean.run(true)
    dirty.run(true[:4])
    out = dirty.run([_m(DAY + k, az=2.0) for k in range(50)])
    assert out[0].outcome == "held" and dirty.state.t_s == DAY + 49  # followed the junk
    out = dirty.run(true[4:])
    assert [r.outcome for r in out] == ["updated"] * 3, [r.outcome for r in out]
    assert dirty.state.t_s == clean.state.t_s and dirty.state.n_updates == clean.state.n_updates == 7
    assert np.array_equal(dirty.state.mixture.means, clean.state.mixture.means)
    assert dirty.rng.bit_generator.state == clean.rng.bit_generator.state
    assert dirty.custody.resets == 0 and dirty.rejected["jump"] == 50 and dirty.n_rollbacks == 1
    assert dirty.status().n_rollbacks == 1


def test_a_jump_sustained_beyond_the_threshold_is_kept():
    """A real gap: after it the stream goes on for longer than the jump threshold; a late old
    observation then is old, not a reason to roll back."""
    s = _scripted()
    s.run([_m(100.0 * k) for k in range(1, 5)])
    s.run([_m(DAY + 100.0 * k) for k in range(0, 40)])  # 3900 s of stream after the jump (threshold 3600 s)
    assert s.state.t_s == DAY + 3900.0
    out = s.run([_m(500.0)])
    assert out[-1].outcome == "old" and s.n_rollbacks == 0 and s.state.t_s == DAY + 3900.0


@pytest.fixture(scope="module")
def nrho():
    pytest.importorskip("rclpy")  # the parameter table lives with the node
    from hpgm_ros.scenarios.paper import build_scenario

    return build_scenario("nrho", seed=1)


def _real_session():
    from hpgm_ros.nodes.common import frame_model_from, site_from
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS, filter_config_from, session_config_from

    p = {s.name: s.default for s in PARAMETERS}
    # the paper's hpgm (the refinement's cost grows with the history; the policy is the session's)
    p.update({"filter.method": "hpgm", "filter.n_particles": 500, "filter.pgm2.mcmc.n_chains": 50, "seed": 5,
              "metrics_samples": 100})
    filt = Filter(filter_config_from(p), AzElModel(site_from(p), frame_model_from(p)))
    return TrackingSession(filt, np.random.default_rng(p["seed"]), config=session_config_from(p))


def test_forged_pairs_of_the_true_orbit_one_day_ahead_are_rolled_back(nrho):
    """The review: two consistent forged observations one day ahead, on the true orbit (predictable
    from the published posterior), after every 3 true ones: 4 custody resets, the estimate
    131,290 km off. Now each confirmed forged jump is rolled back by the next true observation."""
    sc = nrho
    obs = list(sc.observations)[:11]  # 4 true, then (forged pair + 3 true) x 2, + 1 true
    sensor = AzElModel(sc.site, sc.model)

    def forged(t_s):
        z = sensor.predict(sc.truth_eci(np.array([t_s])), np.array([t_s]))[0]
        return AnglesMeasurement(float(t_s), z, np.asarray(obs[0].sigma_rad))

    clean = _real_session()
    clean.run(obs)
    s = _real_session()
    s.run(obs[:4])
    for k in range(4, len(obs), 3):
        s.run([forged(obs[k - 1].t_s + DAY), forged(obs[k - 1].t_s + DAY + 2400.0)])
        s.run(obs[k:k + 3])
    assert s.custody.resets == 0 and s.n_rollbacks == 3, (s.custody, s.n_rollbacks)
    assert s.state.t_s == obs[-1].t_s and s.state.n_updates == len(obs)
    assert np.array_equal(s.state.mixture.means, clean.state.mixture.means)  # as if they never came
    err = np.linalg.norm(s.state.mixture.moment_match()[0][:3] - sc.truth_eci(np.array([obs[-1].t_s]))[0, :3])
    print(f"\n{s.n_rollbacks} forged jumps rolled back; final position error {err:.1f} km")


def test_future_dated_observations_are_refused_before_the_journal(ros_context, tmp_path):
    """Stamps more than max_future_s ahead of the node's clock: refused (``future``), not journaled.
    A tracker whose epoch_utc lies in the future of the clock (a simulated future pass played
    back) compares with the stream instead (future_reference auto) and takes them."""
    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation

    good = _obs_carriers(4)
    node = _tracker(ros_context, "/graph_future", state_file=str(tmp_path / "s.state"))
    try:
        assert node.future_reference == "clock"
        ob = decode_angles_observation(good[0])
        now = time.time()
        for k in range(20):
            node._on_observation(encode_angles_observation(replace(ob, stamp=now + DAY + k)))
        assert node.rejected["future"] == 20 and len(node.journal) == 0 and node.queue_depth == 0
        node._on_observation(good[0])  # the paper's 2024 epochs are in the clock's past: accepted
        assert node.rejected["future"] == 20 and node.n_received == 21
    finally:
        node.destroy_node()
    node = _tracker(ros_context, "/graph_future2", epoch_utc="2030-01-01T00:00:00+00:00")
    try:
        assert node.future_reference == "stream"
        ob = decode_angles_observation(good[0])
        stamp = node._epoch_unix + 100.0
        node._on_observation(encode_angles_observation(replace(ob, stamp=stamp)))
        assert node.rejected["future"] == 0 and node.n_received == 1
    finally:
        node.destroy_node()


# ------------------------------------------------------------------ catalog births
def _catalog(**manager):
    from hpgm_ros.analysis.experiment import build_config
    from hpgm_ros.scenarios.multi import SITES
    from hpgm_ros.tracking.catalog import Catalog, CatalogConfig
    from hpgm_ros.tracking.tracks import TrackManagerConfig

    cfg = build_config("hpgm", 200, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(**manager), predict_particles=50)
    return Catalog(cfg, FrameModel(), {"college_station": SITES["college_station"]}, config=ccfg, seed=3)


def _junk(rng, t_s, n, site):
    az = rng.uniform(0.0, 2 * math.pi, n)
    el = rng.uniform(math.radians(10.0), math.radians(80.0), n)
    return [AnglesMeasurement(t_s, (a, e), (7e-6, 7e-6), site=site) for a, e in zip(az, el, strict=False)]


def test_catalog_births_are_capped_per_batch_and_in_total():
    from hpgm_ros.scenarios.multi import SITES

    site = SITES["college_station"]
    cat = _catalog(max_births_per_batch=5, max_tentative_tracks=8)
    rng = np.random.default_rng(7)
    try:
        for k in range(3):
            for m in _junk(rng, 600.0 * (k + 1), 30, site):
                assert cat.submit(m).accepted
            cat.flush()
            assert len(cat.manager.live("tentative")) <= 8
            s = cat.status()
            if k == 0:  # no track yet: 5 births, 25 refused by the per-batch rate
                assert (s["births"], s["births_refused_rate"], s["births_refused_cap"]) == (5, 25, 0)
        assert s["births"] <= 8 and s["births_refused_cap"] > 0  # no track is deleted within 3 batches
        assert s["births_refused"] == s["births_refused_rate"] + s["births_refused_cap"] > 50
        assert s["births_refused_last_batch"] > 0
    finally:
        cat.close()


def test_catalog_serves_confirmed_tracks_before_births():
    from hpgm_ros.tracking.association import PredictedMeasurement
    from hpgm_ros.tracking.tracks import TrackManager, TrackManagerConfig

    calls = []

    class Est:
        def __init__(self, tid):
            self.tid = tid

        def update(self, m):
            calls.append(("update", self.tid, float(m.z[0])))
            return True

        def predict_measurement(self, t_s, site):
            return PredictedMeasurement(np.ones(1), np.array([[float(self.tid), 0.5]]), np.eye(2)[None] * 1e-8)

    ids = iter(range(1, 100))
    mgr = TrackManager(lambda tid, ss: Est(next(ids)), TrackManagerConfig(confirm_m=1, confirm_n=1, confirm_score=-math.inf))
    mgr.process([AnglesMeasurement(0.0, (1.0, 0.5), (1e-5, 1e-5))], 0.0)  # track 1, confirmed at birth
    assert mgr.live("confirmed")
    calls.clear()
    order = []
    rep = mgr.process([AnglesMeasurement(10.0, (3.0, 0.5), (1e-5, 1e-5)),
                       AnglesMeasurement(10.0, (1.0, 0.5), (1e-5, 1e-5))], 10.0,
                      on_updated=lambda: order.append(len(calls)))
    assert [c[2] for c in calls] == [1.0, 3.0]  # the confirmed track first, then the birth
    assert order == [1] and len(rep.started) == 1  # after the confirmed track, before the birth
