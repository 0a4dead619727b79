"""Record/replay with rosbag2 files (``rosbags``) and ``python -m hpgm_ros bag``.

A live chain (telescope_sim -> tracker, NRHO, 4 observations) is recorded into a sqlite3 bag;
the bag is read back and replayed into a second tracker with the same parameters and seed,
which must reproduce the live estimate exactly (the tracker orders by ``header.stamp`` and
its random stream is seeded, so replay timing must not matter). The same holds for an mcap bag
whose messages were serialized by rosbags' own CDR serializer (no rclpy objects), and for the
command-line ``bag record`` / ``bag play`` / ``bag info`` run as separate processes.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("rosbags")

from ros_helpers import spin_until  # noqa: E402

from hpgm_ros.msg import decode_angles_observation  # noqa: E402
from hpgm_ros.nodes.bag import Player, Recorder, read_bag, write_bag  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
N_OBS = 4
TRACKER = {"filter.n_particles": 1000, "filter.n_components": 3, "filter.pgm2.mcmc.n_chains": 50, "metrics_samples": 200,
           "truth_wait_s": 0.5, "seed": 3}


def _tracker(ros_context, namespace: str):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    return TrackerNode(namespace=namespace, context=ros_context,
                       parameter_overrides=[Parameter(k, value=v) for k, v in TRACKER.items()])


def _sim(ros_context, namespace: str, min_subscribers: int):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode

    return TelescopeSimNode(namespace=namespace, context=ros_context, parameter_overrides=[
        Parameter("max_observations", value=N_OBS), Parameter("time_scale", value=1e6),
        Parameter("start_delay_s", value=0.5), Parameter("min_subscribers", value=min_subscribers)])


def _assert_same_estimate(a, b) -> None:
    """Two trackers' histories are identical: epochs, stages, means, covariances (bit for bit)."""
    assert len(a.history) == len(b.history) == N_OBS
    for ra, rb in zip(a.history, b.history, strict=False):
        assert ra.info.t_s == rb.info.t_s and ra.info.stage == rb.info.stage
        np.testing.assert_array_equal(ra.mean, rb.mean)
        np.testing.assert_array_equal(ra.cov, rb.cov)
    np.testing.assert_array_equal(a.state.mixture.means, b.state.mixture.means)
    np.testing.assert_array_equal(a.state.mixture.weights, b.state.mixture.weights)


@pytest.fixture(scope="module")
def live(ros_context, tmp_path_factory):
    """The live run, recorded: simulator + tracker in /bag_live, a Recorder writing a sqlite3 bag."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    path = tmp_path_factory.mktemp("bags") / "live"
    ex = SingleThreadedExecutor(context=ros_context)
    rec_node = rclpy.create_node("recorder", context=ros_context)
    rec = Recorder(rec_node, path, namespace="/bag_live")
    tracker = _tracker(ros_context, "/bag_live")
    sim = _sim(ros_context, "/bag_live", min_subscribers=2)  # the tracker and the recorder
    nodes = [rec_node, tracker, sim]
    for n in nodes:
        ex.add_node(n)
    try:
        def done():
            rec.poll()
            c = rec.counts
            return (len(tracker.history) >= N_OBS and tracker.idle and c["/bag_live/hpgm/observations"] >= N_OBS
                    and c["/bag_live/hpgm/truth"] >= N_OBS)

        assert spin_until(ex, done, 60.0), (len(tracker.history), rec.counts)
        counts = rec.counts
        rec.close()
        yield dict(path=path, tracker=tracker, sim=sim, counts=counts, executor=ex)
    finally:
        for n in nodes:
            n.destroy_node()
        ex.shutdown()


def test_recorded_bag_holds_every_observation_as_sent(live):
    assert live["counts"]["/bag_live/hpgm/observations"] == N_OBS
    assert live["counts"]["/bag_live/hpgm/truth"] == N_OBS
    assert live["counts"]["/bag_live/hpgm/characteristics"] == 0  # no characteristics node here
    msgs = read_bag(live["path"])
    obs = [m for m in msgs if m.topic == "/bag_live/hpgm/observations"]
    assert [m.type_name for m in obs] == ["diagnostic_msgs/msg/DiagnosticArray"] * N_OBS
    assert all(not m.latched for m in msgs)
    assert all(b.t_ns >= a.t_ns for a, b in zip(msgs, msgs[1:], strict=False))  # receive-time order
    sim = live["sim"]
    decoded = [decode_angles_observation(m.deserialize()) for m in obs]
    for d, ob in zip(decoded, sim.observations, strict=False):
        want = sim.to_message(ob)
        assert (d.stamp, d.az_rad, d.el_rad, d.sigma_az_rad) == (want.stamp, want.az_rad, want.el_rad, want.sigma_az_rad)
    # rosbags' own CDR deserializer reads what rclpy serialized
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_KILTED)
    for m, d in zip(obs, decoded, strict=False):
        rb = ts.deserialize_cdr(m.data, m.type_name)
        values = {kv.key: kv.value for kv in rb.status[0].values}
        assert float(values["az_rad"]) == d.az_rad and rb.status[0].name == "hpgm/AnglesObservation"
        assert rb.header.stamp.sec + rb.header.stamp.nanosec * 1e-9 == pytest.approx(d.stamp, abs=1e-6)


def test_replay_reproduces_the_live_estimate(live, ros_context):
    """The bag played at once (rate 0, a burst) into a fresh tracker: the same estimate, bit for bit."""
    import rclpy

    ex = live["executor"]
    tracker = _tracker(ros_context, "/bag_replay")
    node = rclpy.create_node("player", context=ros_context)
    player = Player(node, live["path"], remap={"/bag_live": "/bag_replay"}, rate=0.0)
    assert sorted(player.topics) == ["/bag_replay/hpgm/observations", "/bag_replay/hpgm/truth"]
    for n in (tracker, node):
        ex.add_node(n)
    try:
        assert spin_until(ex, player.ready, 10.0)
        player.step()
        assert player.finished and player.published == 2 * N_OBS
        assert spin_until(ex, lambda: len(tracker.history) >= N_OBS and tracker.idle, 60.0), len(tracker.history)
        assert tracker.n_received == N_OBS and tracker.n_rejected == 0
        _assert_same_estimate(live["tracker"], tracker)
        # the truth came from the bag as well: the same NEES
        assert [r.nees for r in tracker.history] == [r.nees for r in live["tracker"].history]
    finally:
        for n in (tracker, node):
            ex.remove_node(n)
            n.destroy_node()


def _rosbags_observation(msg, ts):
    """The rosbags-typestore twin of an rclpy DiagnosticArray (built field by field)."""
    T = ts.types
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec),
        frame_id=msg.header.frame_id)
    statuses = [T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=int.from_bytes(bytes(s.level), "little"), name=s.name, message=s.message, hardware_id=s.hardware_id,
        values=[T["diagnostic_msgs/msg/KeyValue"](key=kv.key, value=kv.value) for kv in s.values])
        for s in msg.status]
    return T["diagnostic_msgs/msg/DiagnosticArray"](header=header, status=statuses)


def test_mcap_bag_serialized_by_rosbags_replays_to_the_same_estimate(live, ros_context, tmp_path):
    """Observations serialized by rosbags (not rclpy), stored as mcap, played at 100x: same estimate."""
    import rclpy
    from rclpy.serialization import deserialize_message, serialize_message
    from rosbags.typesys import Stores, get_typestore

    from hpgm_ros.msg import encode_angles_observation

    ts = get_typestore(Stores.ROS2_KILTED)
    sim = live["sim"]
    from hpgm_ros.nodes.bag import BagMessage

    msgs = []
    for i, ob in enumerate(sim.observations):
        carrier = encode_angles_observation(sim.to_message(ob))
        data = ts.serialize_cdr(_rosbags_observation(carrier, ts), "diagnostic_msgs/msg/DiagnosticArray")
        # same CDR layout and length; the alignment padding is unspecified (rclpy leaves it uninitialised)
        assert len(data) == len(serialize_message(carrier))
        assert deserialize_message(bytes(data), type(carrier)) == carrier
        msgs.append(BagMessage("/bag_mcap/hpgm/observations", "diagnostic_msgs/msg/DiagnosticArray",
                               1_000_000_000 + i * 10_000_000, bytes(data)))
    path = tmp_path / "mcap_bag"
    assert write_bag(path, msgs, storage="mcap") == {"/bag_mcap/hpgm/observations": N_OBS}
    assert [m.data for m in read_bag(path)] == [m.data for m in msgs]

    ex = live["executor"]
    tracker = _tracker(ros_context, "/bag_mcap")
    node = rclpy.create_node("player_mcap", context=ros_context)
    player = Player(node, path, rate=100.0)  # 10 ms apart recorded -> 0.1 ms apart
    for n in (tracker, node):
        ex.add_node(n)
    try:
        assert spin_until(ex, player.ready, 10.0)
        player.start()
        assert spin_until(ex, lambda: player.step() >= 0 and player.finished, 10.0)
        assert spin_until(ex, lambda: len(tracker.history) >= N_OBS and tracker.idle, 60.0), len(tracker.history)
        _assert_same_estimate(live["tracker"], tracker)
        assert all(np.isnan(r.nees) for r in tracker.history)  # no truth in this bag
    finally:
        for n in (tracker, node):
            ex.remove_node(n)
            n.destroy_node()


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "hpgm_ros", "bag", *args]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    return env


def test_command_line_record_info_play(live, ros_context, tmp_path):
    """``bag record`` (a process) records a fresh simulator run, ``bag info`` lists it, ``bag play``
    (a process, rate 0) feeds a tracker that ends with the live estimate."""
    path = tmp_path / "cli_bag"
    ex = live["executor"]
    rec = subprocess.Popen(_cli("record", str(path), "--namespace", "/bag_cli", "--count", str(N_OBS),
                                "--duration", "60"), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    sim = _sim(ros_context, "/bag_cli", min_subscribers=1)  # starts once the recorder subscribed
    ex.add_node(sim)
    try:
        assert spin_until(ex, lambda: rec.poll() is not None, 60.0), "bag record did not stop"
        out, err = rec.communicate()
        assert rec.returncode == 0, err
        assert sim.published == N_OBS
    finally:
        ex.remove_node(sim)
        sim.destroy_node()
    assert f"/bag_cli/hpgm/observations {N_OBS}" in err

    info = subprocess.run(_cli("info", str(path)), env=_env(), capture_output=True, text=True, timeout=60)
    assert info.returncode == 0, info.stderr
    assert f"/bag_cli/hpgm/observations: diagnostic_msgs/msg/DiagnosticArray, {N_OBS} message(s), volatile" in info.stdout

    tracker = _tracker(ros_context, "/bag_cli_play")
    ex.add_node(tracker)
    try:
        play = subprocess.Popen(_cli("play", str(path), "--rate", "0", "--remap", "/bag_cli:=/bag_cli_play",
                                     "--topics", "/bag_cli/hpgm/observations"),
                                env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert spin_until(ex, lambda: play.poll() is not None and len(tracker.history) >= N_OBS and tracker.idle,
                           90.0), (play.poll(), len(tracker.history))
        _, err = play.communicate()
        assert play.returncode == 0, err
        assert f"{N_OBS} of {N_OBS} message(s) published on /bag_cli_play/hpgm/observations" in err
        _assert_same_estimate(live["tracker"], tracker)
    finally:
        ex.remove_node(tracker)
        tracker.destroy_node()


def test_play_refuses_a_bad_remap_and_an_empty_selection(live, tmp_path):
    bad = subprocess.run(_cli("play", str(live["path"]), "--remap", "bag_live=x"), env=_env(), capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode != 0 and "is not /OLD:=/NEW" in bad.stderr
    empty = subprocess.run(_cli("play", str(live["path"]), "--topics", "/nothing", "--wait-subscribers", "0"),
                           env=_env(), capture_output=True, text=True, timeout=60)
    assert empty.returncode == 1 and "holds no message on /nothing" in empty.stderr


def test_latched_bounds_are_recorded_late_and_replayed_latched(ros_context, tmp_path):
    """Bounds latched before recording starts are still recorded (transient_local), stored as
    latched, and replayed latched: a tracker started after the replay still receives them."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.characteristics import CharacteristicsNode
    from hpgm_ros.nodes.tracker import TrackerNode

    ex = SingleThreadedExecutor(context=ros_context)
    chars = CharacteristicsNode(namespace="/bag_latched", context=ros_context,
                                parameter_overrides=[Parameter("quantities", value=["range"])])
    ex.add_node(chars)
    spin_until(ex, lambda: chars.n_published >= 1, 5.0)
    rec_node = rclpy.create_node("latched_recorder", context=ros_context)
    ex.add_node(rec_node)
    rec = Recorder(rec_node, tmp_path / "latched", namespace="/bag_latched")  # after the bounds were published
    nodes = [chars, rec_node]
    try:
        def recorded():
            rec.poll()
            return rec.counts["/bag_latched/hpgm/characteristics"] >= 1

        assert spin_until(ex, recorded, 10.0)
        rec.close()
        chars.destroy_node()
        nodes.remove(chars)
        msgs = read_bag(tmp_path / "latched")
        assert [(m.topic, m.latched) for m in msgs] == [("/bag_latched/hpgm/characteristics", True)]
        play_node = rclpy.create_node("latched_player", context=ros_context)
        ex.add_node(play_node)
        nodes.append(play_node)
        player = Player(play_node, tmp_path / "latched", remap={"/bag_latched": "/bag_latched_play"}, rate=0.0)
        player.step()
        assert player.finished
        tracker = TrackerNode(namespace="/bag_latched_play", context=ros_context, parameter_overrides=[
            Parameter("filter.n_particles", value=300), Parameter("filter.fuse", value=["range"])])
        ex.add_node(tracker)
        nodes.append(tracker)
        assert spin_until(ex, lambda: tracker.bounds is not None, 10.0)
        assert list(tracker.bounds.names) == ["range"]
    finally:
        for n in nodes:
            n.destroy_node()
        ex.shutdown()
