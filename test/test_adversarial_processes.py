"""Adversarial reproductions of the reliability and security review that need separate processes
(see test_adversarial.py).
Items are the rows "#" of the table in docs/RELIABILITY.md, "Adversarial cases".

* Item 2, clean shutdown: SIGTERM (or SIGINT) to a tracker process idle, mid-update (10
  observations published at once, SIGTERM 0.3 s later: 121 s before the fix), mid-burst with a
  ``state_file`` (the executor thread inside ``ObservationJournal.append``: a permanent deadlock
  before the fix) and inside one update far longer than the limit exits 0 within 5 s and leaves
  the journal intact. ``idle``, ``sigint`` and the long update are ``slow``.
* Item 6: a FIFO as ``state_file`` is refused at once (it blocked start-up for over 600 s).
* Item 9: the graph in effect is logged at start-up.

The tracker runs as ``python -m hpgm_ros tracker`` under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``
and the session's ``ROS_DOMAIN_ID`` (the feeder publishes from this process, in the same domain);
every process is killed in ``finally``.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")

from hpgm_ros.tracking import persistence as P  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: Limit the review sets for a SIGTERM at any moment, s.
SIGTERM_LIMIT_S = 5.0


# ------------------------------------------------------------------------------ process helpers
def _proc_env(domain_id: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id), OMP_NUM_THREADS="1",
               PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""), PYTHONUNBUFFERED="1")
    return env


def _start_tracker(ns: str, log_path, domain_id: int, *params: str) -> subprocess.Popen:
    log = open(log_path, "w")
    proc = subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-r", f"__ns:={ns}",
                             *[a for p in params for a in ("-p", p)]],
                            env=_proc_env(domain_id), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=10)


def _signal_exit_s(proc: subprocess.Popen, limit_s: float, sig=signal.SIGTERM) -> float:
    """Send ``sig``; seconds until the process exited (inf when it outlived ``limit_s`` + 5 s: killed)."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        proc.wait(timeout=limit_s + 5.0)
    except subprocess.TimeoutExpired:
        _kill(proc)
        return float("inf")
    return time.monotonic() - t0


class _Feeder:
    """In-process publisher of observations on ``<ns>/hpgm/observations`` (NRHO scenario, seed 1)."""

    def __init__(self, ros_context, ns: str):
        import rclpy

        from hpgm_ros.msg import carrier_type, encode_angles_observation
        from hpgm_ros.msg.convert import observation_from_measurement
        from hpgm_ros.nodes.common import OBSERVATION_QOS, epoch_unix_s
        from hpgm_ros.scenarios.paper import build_scenario

        self.sc = build_scenario("nrho", seed=1)
        self.epoch_unix = epoch_unix_s(self.sc.model)
        self.node = rclpy.create_node("adversarial_feeder", namespace=ns, context=ros_context)
        self.pub = self.node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
        self.obs = [observation_from_measurement(o, self.epoch_unix, frame_id="college_station_enu", sensor_id="adv")
                    for o in self.sc.observations]
        self.msgs = [encode_angles_observation(o) for o in self.obs]
        self._encode = encode_angles_observation

    def wait_subscriber(self, proc, timeout=60.0) -> None:
        deadline = time.monotonic() + timeout
        while self.pub.get_subscription_count() < 1:
            assert proc.poll() is None, "tracker exited"
            assert time.monotonic() < deadline, "tracker never subscribed"
            time.sleep(0.05)
        time.sleep(0.3)  # let the reliable writer match the new reader

    def junk(self, n: int, t0_s: float = 1.0e6):
        """``n`` well-formed observations at distinct epochs (``t0_s`` on, 1 s apart): each one is journaled."""
        from dataclasses import replace

        base = self.obs[0]
        return [self._encode(replace(base, stamp=self.epoch_unix + t0_s + k)) for k in range(n)]

    def close(self):
        self.node.destroy_node()


@pytest.fixture()
def feeder(ros_context, request):
    f = _Feeder(ros_context, "/adv_" + request.node.name.split("[")[-1].strip("]").replace("-", "_"))
    yield f
    f.close()


def _journal_intact(state_file) -> int:
    """Every line of the journal complete with a good CRC (no torn write); returns the entry count."""
    raw = open(str(state_file) + ".journal", "rb").read()
    lines = raw.split(b"\n")
    assert lines[-1] == b"", "the journal ends inside a line"
    for ln in lines[:-1]:
        P.parse_journal_line(ln + b"\n")
    return len(lines) - 2

# ------------------------------------------------------------------------- item 2: SIGTERM
@pytest.mark.parametrize("moment", [pytest.param("idle", marks=pytest.mark.slow), "mid_update", "mid_burst",
                                    pytest.param("mid_update_sigint", marks=pytest.mark.slow),
                                    pytest.param("mid_long_update", marks=pytest.mark.slow)])
def test_sigterm_exits_0_within_5_s_at_any_moment(feeder, ros_domain_id, tmp_path, moment):
    state = tmp_path / "t.state"
    # mid_long_update: one PGM-II update far longer than the 5 s limit (abandoned, stays journaled)
    size = ["filter.n_particles:=20000",
            "filter.pgm2.mcmc.burn_in:=60000"] if moment == "mid_long_update" else ["filter.n_particles:=2000"]
    proc = _start_tracker(feeder.node.get_namespace(), tmp_path / "tracker.log", ros_domain_id,
                          *size, "seed:=3", f"state_file:={state}")
    try:
        feeder.wait_subscriber(proc)
        if moment == "idle":
            time.sleep(0.5)
        elif moment.startswith("mid_update"):  # the review's reproduction: 10 at once, SIGTERM 0.2-0.4 s later
            for m in feeder.msgs[:10]:
                feeder.pub.publish(m)
            time.sleep(0.3)
        elif moment == "mid_long_update":
            feeder.pub.publish(feeder.msgs[0])
            time.sleep(2.0)
        else:  # the executor thread busy journaling (one fsync each) when the signal lands
            for m in feeder.junk(1500):
                feeder.pub.publish(m)
            deadline = time.monotonic() + 20.0
            while not os.path.exists(str(state) + ".journal") or os.path.getsize(str(state) + ".journal") < 20_000:
                assert time.monotonic() < deadline, "the tracker journaled nothing"
                time.sleep(0.01)
        exit_s = _signal_exit_s(proc, SIGTERM_LIMIT_S, signal.SIGINT if moment.endswith("sigint") else signal.SIGTERM)
    finally:
        _kill(proc)
    log = (tmp_path / "tracker.log").read_text()
    print(f"\nSIGTERM {moment}: exit {exit_s:.2f} s, rc {proc.returncode}")
    assert exit_s < SIGTERM_LIMIT_S, f"SIGTERM ({moment}) took {exit_s:.1f} s\n{log[-3000:]}"
    assert proc.returncode == 0, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    # item 9: the graph in effect is logged at start-up (LOCALHOST here: no warning)
    assert f"ROS graph: domain {ros_domain_id}, discovery range LOCALHOST" in log and "without DDS security" not in log
    if moment != "idle":
        n = _journal_intact(state)
        if moment == "mid_long_update":  # abandoned, not lost: replayed at the next start
            assert n == 1 and "update 1" not in log, log[-3000:]

def test_a_fifo_as_state_file_is_refused_at_once(ros_domain_id, tmp_path):
    """The review: a FIFO as ``state_file`` blocked start-up for over 600 s and ignored SIGTERM."""
    fifo = tmp_path / "s.state"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    try:
        out = subprocess.run([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-r", "__ns:=/adv_fifo",
                              "-p", f"state_file:={fifo}"], env=_proc_env(ros_domain_id), cwd=REPO,
                             capture_output=True, text=True, timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail("the tracker blocked on the FIFO for 30 s")
    took = time.monotonic() - t0
    print(f"\nFIFO state_file: exit {out.returncode} after {took:.1f} s")
    assert out.returncode == 1 and "is a FIFO, not a regular file" in out.stderr, out.stderr[-2000:]
    assert "state_replace_foreign" in out.stderr
    assert fifo.is_fifo()  # untouched
