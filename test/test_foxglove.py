"""Foxglove: the tracker's live view (nodes/foxglove.py) seen by a WebSocket client on loopback,
the same scene in an MCAP file read back with ``mcap``'s reader, and ``bag record --mcap``'s
writer (nodes/bag.py) read back the same way.  No rclpy: the view is fed a filter state directly."""
from __future__ import annotations

import asyncio
import json
import socket
import struct
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")
websocket = pytest.importorskip("tornado.websocket")

from mcap.reader import make_reader  # noqa: E402

from hpgm_ros.astro.constants import EARTH_MOON  # noqa: E402
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, moon_position_eci  # noqa: E402
from hpgm_ros.filters.mixture import GaussianMixture  # noqa: E402
from hpgm_ros.nodes import foxglove as fx  # noqa: E402
from hpgm_ros.nodes.bag import BagMessage, write_mcap  # noqa: E402


def _state(seed: int = 0):
    rng = np.random.default_rng(seed)
    means = np.array([[3.0e5, 1.0e5, 2.0e4, 0.1, 0.8, 0.0], [3.1e5, 1.05e5, 2.2e4, 0.1, 0.8, 0.0]])
    A = rng.standard_normal((6, 6))
    S = np.diag([2000.0, 3000.0, 1000.0, 0.01, 0.01, 0.01])
    cov = S @ (A @ A.T / 6 + np.eye(6)) @ S
    cov = 0.5 * (cov + cov.T)
    mix = GaussianMixture(np.array([0.7, 0.3]), means, np.array([cov, cov]))
    return SimpleNamespace(mixture=mix, particles=mix.sample(2000, rng), t_s=3600.0)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_scene_entities_and_quaternions():
    st = _state()
    ents = {e["id"]: e for e in fx.scene_entities(st.mixture, st.t_s, FrameModel(), COLLEGE_STATION)}
    assert set(ents) == {"earth", "moon", "site", "mixture", "mean"}
    assert ents["earth"]["spheres"][0][1][0] == pytest.approx(2 * EARTH_MOON.earth_radius_km)
    np.testing.assert_allclose(ents["moon"]["spheres"][0][0], moon_position_eci(st.t_s, FrameModel()), rtol=1e-12)
    # each component's sphere is its 3-sigma ellipsoid: rotation R and diameters 6 sqrt(eig), and the
    # quaternion sent for R gives R back
    for k, (_cen, size, _rgba, R) in enumerate(ents["mixture"]["spheres"]):
        half = np.asarray(size) / 6.0
        np.testing.assert_allclose(R @ np.diag(half ** 2) @ R.T, st.mixture.covs[k][:3, :3], rtol=1e-6, atol=1e-6)
        x, y, z, w = fx._quaternion(R)
        Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                       [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                       [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        np.testing.assert_allclose(Rq, R, atol=1e-9)
    assert fx.scene_update(st.mixture, st.t_s, 1.7e9, FrameModel(), COLLEGE_STATION) is not None
    # a catalog: every site of its table, one mixture/mean pair per track
    from hpgm_ros.astro.frames import Site

    sites = {"college_station": COLLEGE_STATION, "teide": Site(28.3, -16.5, 2390.0)}
    ids = [e["id"] for e in fx.scene_entities(st.mixture, st.t_s, FrameModel(), sites, prefix="track/ab12cd34/")]
    assert ids == ["earth", "moon", "site/college_station", "site/teide", "track/ab12cd34/mixture",
                   "track/ab12cd34/mean"]


async def _client(port: int, view, state, n_expected: int):
    url = f"ws://127.0.0.1:{port}"
    conn = None
    for _ in range(50):
        try:
            conn = await websocket.websocket_connect(url, subprotocols=["foxglove.sdk.v1"])
            break
        except (ConnectionRefusedError, OSError):
            await asyncio.sleep(0.1)
    assert conn is not None, "no Foxglove server on " + url
    channels, info = {}, None
    while len(channels) < 2:
        msg = await asyncio.wait_for(conn.read_message(), 10)
        assert isinstance(msg, str)
        op = json.loads(msg)
        if op["op"] == "serverInfo":
            info = op
        elif op["op"] == "advertise":
            channels.update({c["topic"]: c for c in op["channels"]})
    subs = {1: channels[fx.SCENE_TOPIC], 2: channels[fx.PARTICLES_TOPIC]}
    await conn.write_message(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": k, "channelId": c["id"]} for k, c in subs.items()]}))
    await asyncio.sleep(0.3)
    view.show(state, 1.7e9 + state.t_s, "update 1")
    got = {}
    while len(got) < n_expected:
        msg = await asyncio.wait_for(conn.read_message(), 10)
        if isinstance(msg, bytes) and msg[0] == 1:   # MessageData: opcode, subscription id, log time, payload
            sub, t_ns = struct.unpack_from("<IQ", msg, 1)
            got[sub] = (t_ns, msg[13:])
    conn.close()
    return info, channels, got


def test_live_server_advertises_and_sends_the_scene(tmp_path):
    port = _free_port()
    st = _state()
    view = fx.FoxgloveLive(port=port, model=FrameModel(), site=COLLEGE_STATION, particles=300,
                           mcap_path=str(tmp_path / "live.mcap"))
    try:
        assert view.port == port
        info, channels, got = asyncio.run(_client(port, view, st, 2))
    finally:
        view.close()
    assert info is not None
    assert channels[fx.SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
    assert channels[fx.PARTICLES_TOPIC]["schemaName"] == "foxglove.PointCloud"
    t_ns, scene = got[1]
    assert t_ns == int(round((1.7e9 + st.t_s) * 1e9))
    for name in (b"earth", b"moon", b"site", b"mixture", b"mean", b"eci"):
        assert name in scene
    t_ns, cloud = got[2]
    assert len(cloud) >= 300 * 12                       # 300 float32 x, y, z
    # the same messages in the MCAP file, with their schemas, read back with mcap's reader
    with open(tmp_path / "live.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert {"foxglove.SceneUpdate", "foxglove.PointCloud"} <= set(schemas)
        assert all(s.encoding == "protobuf" and len(s.data) > 100 for s in schemas.values())
        topics = [(ch.topic, m.log_time) for _, ch, m in reader.iter_messages()]
    assert (fx.SCENE_TOPIC, int(round((1.7e9 + st.t_s) * 1e9))) in topics


def test_off_by_default():
    assert fx.FoxgloveLive.from_params({"foxglove_port": 0}, FrameModel(), COLLEGE_STATION, 0.0, "eci") is None
    names = {p.name: p for p in fx.FOXGLOVE_PARAMETERS}
    assert names["foxglove_port"].default == 0 and names["foxglove_host"].default == "127.0.0.1"
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS

    assert {"foxglove_port", "foxglove_host"} <= {p.name for p in PARAMETERS}


def test_bag_mcap_file_reads_back_with_schemas(tmp_path):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_KILTED)
    Arr, Status, KV = (ts.types[n] for n in ("diagnostic_msgs/msg/DiagnosticArray",
                                              "diagnostic_msgs/msg/DiagnosticStatus", "diagnostic_msgs/msg/KeyValue"))
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    msgs = []
    for i in range(3):
        m = Arr(header=Header(stamp=Time(sec=100 + i, nanosec=5), frame_id="site"),
                status=[Status(level=b"\x00"[0], name="obs", message="", hardware_id="", values=[KV(key="az", value=str(i))])])
        msgs.append(BagMessage("/hpgm/observations", "diagnostic_msgs/msg/DiagnosticArray", 10**9 * (i + 1),
                               bytes(ts.serialize_cdr(m, "diagnostic_msgs/msg/DiagnosticArray")), False))
    path = tmp_path / "obs.mcap"
    assert write_mcap(path, msgs) == {"/hpgm/observations": 3}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        assert header.profile == "ros2"
        out = list(reader.iter_messages())
    assert [m.log_time for _, _, m in out] == [10**9, 2 * 10**9, 3 * 10**9]
    schema, channel, _ = out[0]
    assert schema.name == "diagnostic_msgs/msg/DiagnosticArray" and schema.encoding == "ros2msg"
    assert channel.message_encoding == "cdr" and "MSG: diagnostic_msgs/KeyValue" in schema.data.decode()
    # the schema text is a valid message definition (parsed independently) and the data decode with it
    from rosbags.typesys import get_types_from_msg

    defs = schema.data.decode().split("=" * 80 + "\n")
    assert "diagnostic_msgs/msg/DiagnosticArray" in get_types_from_msg(defs[0], schema.name)
    back = ts.deserialize_cdr(out[2][2].data, "diagnostic_msgs/msg/DiagnosticArray")
    assert back.header.stamp.sec == 102 and back.status[0].values[0].value == "2"


def test_tracker_process_serves_its_scene(tmp_path_factory, tmp_path):
    """The wiring in the node: a tracker process with ``foxglove_port`` fed by ``tdm play``; a
    WebSocket client subscribed before the replay receives the scene of an update."""
    pytest.importorskip("rclpy")
    import subprocess
    import sys
    import threading

    from test_tdm_play import REPO, _env, _stop, write_nrho_tdm

    tdm = write_nrho_tdm(tmp_path_factory)
    port = _free_port()
    log = open(tmp_path / "tracker.log", "w+")
    procs = [subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-p", "filter.n_particles:=600",
                               "-p", f"foxglove_port:={port}", "-p", "foxglove_particles:=100", "-p", "seed:=2"],
                              env=_env(), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)]
    got, ready = {}, threading.Event()

    async def client():
        conn = None
        for _ in range(600):
            try:
                conn = await websocket.websocket_connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"])
                break
            except (ConnectionRefusedError, OSError):
                await asyncio.sleep(0.1)
        assert conn is not None
        channels = {}
        while fx.SCENE_TOPIC not in channels:
            op = json.loads(await asyncio.wait_for(conn.read_message(), 60))
            if op["op"] == "advertise":
                channels.update({c["topic"]: c["id"] for c in op["channels"]})
        await conn.write_message(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": 7, "channelId": channels[fx.SCENE_TOPIC]}]}))
        await asyncio.sleep(0.3)
        ready.set()
        while True:
            msg = await asyncio.wait_for(conn.read_message(), 120)
            if isinstance(msg, bytes) and msg[0] == 1 and struct.unpack_from("<I", msg, 1)[0] == 7:
                got["scene"] = msg[13:]
                break
        conn.close()

    th = threading.Thread(target=lambda: asyncio.run(client()), daemon=True)
    th.start()
    try:
        assert ready.wait(90), (tmp_path / "tracker.log").read_text()[-2000:]
        play = subprocess.run([sys.executable, "-m", "hpgm_ros", "tdm", "play", str(tdm), "--rate", "0",
                               "--wait-timeout", "30"], env=_env(), cwd=REPO, capture_output=True, text=True, timeout=120)
        assert play.returncode == 0, play.stderr
        th.join(180)
    finally:
        _stop(procs)
        log.close()
    assert "scene" in got, (tmp_path / "tracker.log").read_text()[-3000:]
    for name in (b"earth", b"moon", b"site", b"mixture"):
        assert name in got["scene"]


def test_a_dropped_track_is_deleted_from_the_scene(tmp_path):
    """forget(prefix) logs a SceneUpdate that deletes the track's mixture and mean entities (at the
    track's last stamp), so a catalog's dropped track does not stay drawn with its last estimate."""
    st = _state()
    view = fx.FoxgloveLive(model=FrameModel(), site=COLLEGE_STATION, mcap_path=str(tmp_path / "cat.mcap"))
    try:
        view.show(st, 1.7e9 + st.t_s, "track abc", prefix="track/abcdef12/", particles=False)
        view.forget("track/abcdef12/", 1.7e9 + st.t_s)
    finally:
        view.close()
    with open(tmp_path / "cat.mcap", "rb") as fh:
        scenes = [(m.log_time, m.data) for _, ch, m in make_reader(fh).iter_messages() if ch.topic == fx.SCENE_TOPIC]
    assert len(scenes) == 2
    (t_show, shown), (t_gone, gone) = scenes
    assert b"track/abcdef12/mixture" in shown and b"earth" in shown
    assert t_gone == t_show == int(round((1.7e9 + st.t_s) * 1e9))
    assert b"track/abcdef12/mixture" in gone and b"track/abcdef12/mean" in gone
    assert b"earth" not in gone and b"moon" not in gone            # deletions only, no entity redrawn
