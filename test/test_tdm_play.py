"""``tdm play`` (a process) into a ROS graph, and the tracker's ``oem_file``.

Processes run under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and this session's
``ROS_DOMAIN_ID``; every process is terminated in ``finally``.

* What ``tdm play`` publishes is what the file holds: one AnglesObservation carrier per
  observation, angles bit for bit, ``stamp = Unix(epoch_utc) + SI seconds from it`` (to the float
  stamp's resolution, 0.24 us), the observation's site; paced by the epochs' spacing / ``--rate``.
* (test_tracker_oem_file.py: a tracker process with ``oem_file`` fed by ``tdm play``.)
* :class:`OemProducts` continues an existing OEM after its last epoch and moves a cut one aside.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("rclpy")

from test_nodes_processes import _stop  # noqa: E402,F401  (also used by test_tracker_oem_file*)

from hpgm_ros import cli  # noqa: E402
from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC, FrameModel  # noqa: E402
from hpgm_ros.formats import read_observations  # noqa: E402
from hpgm_ros.formats.odm import read_oem  # noqa: E402
from hpgm_ros.formats.utc import UtcEpoch  # noqa: E402
from hpgm_ros.nodes.tdm import observation_messages  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N_OBS = 3


def _env() -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1",
               PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def write_nrho_tdm(tmp_path_factory):
    """``tdm write`` of the paper NRHO's first N_OBS observations (seed 5)."""
    f = tmp_path_factory.mktemp("play") / "nrho.tdm"
    assert cli.main(["tdm", "write", "--scenario", "nrho", "--out", str(f), "--seed", "5",
                     "--max-observations", str(N_OBS)]) == 0
    return f


def wait_for_segments(oem, n: int, proc, log_path, timeout_s: float = 90.0) -> list:
    """Poll ``oem`` until it holds ``n`` segments (the tracker process must stay alive)."""
    deadline = time.monotonic() + timeout_s
    segs = []
    while time.monotonic() < deadline:
        assert proc.poll() is None, log_path.read_text()
        if oem.exists():
            try:
                segs = read_oem(oem)
            except ValueError:  # a segment being written
                segs = []
            if len(segs) >= n:
                break
        time.sleep(0.3)
    return segs


@pytest.fixture(scope="module")
def tdm_file(tmp_path_factory):
    return write_nrho_tdm(tmp_path_factory)


def test_stamps_are_the_trackers_epoch_plus_si_seconds(tdm_file):
    obs = read_observations(tdm_file).observations
    msgs = observation_messages(obs, UtcEpoch.from_datetime(AUTHORS_EPOCH_UTC), "college_station_enu")
    base = AUTHORS_EPOCH_UTC.timestamp()
    e0 = UtcEpoch.from_datetime(AUTHORS_EPOCH_UTC)
    for o, (off, m) in zip(obs, msgs, strict=False):
        assert m.stamp - base == pytest.approx(o.epoch_utc.seconds_since(e0), abs=5e-7)
        assert off == o.epoch_utc.seconds_since(obs[0].epoch_utc)
        assert (m.az_rad, m.el_rad) == (o.z_rad[0], o.z_rad[1])
        assert (m.site_lat_deg, m.site_lon_deg, m.site_height_m) == (o.site.lat_deg, o.site.lon_deg, o.site.h_m)


def test_play_publishes_the_file_paced_by_rate(tdm_file, ros_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from hpgm_ros.msg import carrier_type, decode_angles_observation
    from hpgm_ros.nodes.common import OBSERVATION_QOS

    obs = read_observations(tdm_file).observations
    spacing_s = obs[1].epoch_utc.seconds_since(obs[0].epoch_utc)
    rate = spacing_s / 0.6  # 0.6 wall s between observations
    node = rclpy.create_node("tdm_play_listener", context=ros_context, start_parameter_services=False)
    got = []
    node.create_subscription(carrier_type("AnglesObservation"), "hpgm/observations",
                             lambda m: got.append((time.monotonic(), decode_angles_observation(m))), OBSERVATION_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    proc = subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tdm", "play", str(tdm_file), "--rate", repr(rate),
                             "--wait-timeout", "20"], env=_env(), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 40.0
        while len(got) < N_OBS and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        out, _ = proc.communicate(timeout=20)
        assert proc.returncode == 0, out
    finally:
        _stop([proc])
        ex.remove_node(node)
        node.destroy_node()
    assert len(got) == N_OBS, out
    base = AUTHORS_EPOCH_UTC.timestamp()
    e0 = UtcEpoch.from_datetime(AUTHORS_EPOCH_UTC)
    for (_, m), o in zip(got, obs, strict=False):
        assert (m.az_rad, m.el_rad, m.sigma_az_rad) == (o.z_rad[0], o.z_rad[1], o.sigma_rad[0])
        assert m.stamp - base == pytest.approx(o.epoch_utc.seconds_since(e0), abs=5e-7)
        assert m.sensor_id == "COLLEGE_STATION" and m.frame_id == "college_station_enu"
    gaps = np.diff([t for t, _ in got])
    assert np.all(gaps > 0.3) and np.all(gaps < 3.0), gaps


class _Log:
    def __init__(self):
        self.lines = []

    def warning(self, m):
        self.lines.append(m)

    error = info = warning


def _result(t_s: float, k: int):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(6, 6))
    rec = SimpleNamespace(mean=rng.normal(size=6) * 1e5, cov=a @ a.T + np.eye(6), info=SimpleNamespace(index=k))
    return SimpleNamespace(record=rec, state=SimpleNamespace(t_s=t_s))


def test_oem_products_continue_and_recover(tmp_path):
    from hpgm_ros.nodes.tracker.products import OemProducts

    path = tmp_path / "p.oem"
    params = {"oem_file": str(path), "oem_ref_frame": "EME2000", "oem_object_name": "OBJ"}
    model, log = FrameModel(), _Log()
    p = OemProducts(params, model, log)
    p.write(_result(100.0, 1))
    p.write(_result(200.0, 2))
    again = OemProducts(params, model, log)  # a restarted tracker: continues after the last epoch
    again.write(_result(150.0, 3))  # not after the last epoch: logged, skipped
    again.write(_result(300.0, 4))
    segs = read_oem(path)
    e0 = UtcEpoch.from_datetime(model.epoch_utc)
    assert [s.epochs[0] for s in segs] == [e0.plus_seconds(t) for t in (100.0, 200.0, 300.0)]
    assert segs[0].metadata["REF_FRAME"] == "EME2000" and again.n_written == 1
    assert any("not written" in m for m in log.lines)
    np.testing.assert_array_equal(segs[2].states_km[0], _result(300.0, 4).record.mean)
    path.write_text(path.read_text()[:-200])  # a crash cut the last segment
    OemProducts(params, model, log).write(_result(400.0, 5))
    assert (tmp_path / "p.oem.corrupt").exists() and len(read_oem(path)) == 1
    assert OemProducts({"oem_file": ""}, model, log).appender is None


def test_radec_observations_say_their_pair_on_the_carrier():
    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation
    from hpgm_ros.msg.convert import measurement_from_observation

    example = os.path.join(REPO, "examples", "nrho_radec.tdm")
    obs = read_observations(example).observations
    msgs = observation_messages(obs, UtcEpoch.from_datetime(AUTHORS_EPOCH_UTC), "college_station_enu")
    base = AUTHORS_EPOCH_UTC.timestamp()
    for o, (_, m) in zip(obs, msgs, strict=False):
        back = decode_angles_observation(encode_angles_observation(m))
        meas = measurement_from_observation(back, base)
        assert back.angles == "radec" and meas.kind == "radec"
        assert tuple(meas.z) == tuple(o.z_rad) and tuple(meas.sigma_rad) == tuple(o.sigma_rad)
