"""The tracker's ``oem_file`` end to end (issue 12): a tracker process fed by ``tdm play`` appends
one OEM segment per update, at the file's epochs (read back with ``read_oem``; the float stamps
carry the epochs to < 1 us). Processes under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and this
session's ``ROS_DOMAIN_ID``, terminated in ``finally``.
"""
from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hpgm_ros import cli  # noqa: E402
from hpgm_ros.formats import read_observations  # noqa: E402
from hpgm_ros.formats.odm import read_oem  # noqa: E402
from test_tdm_play import N_OBS, REPO, _env, _stop  # noqa: E402


@pytest.fixture(scope="module")
def tdm_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("oem_file") / "nrho.tdm"
    assert cli.main(["tdm", "write", "--scenario", "nrho", "--out", str(f), "--seed", "5",
                     "--max-observations", str(N_OBS)]) == 0
    return f


def test_tracker_process_writes_oem_file_from_tdm_play(tdm_file, tmp_path):
    oem = tmp_path / "live.oem"
    env = _env()
    log = open(tmp_path / "tracker.log", "w+")
    procs = [subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-p", "particles:=800",
                               "-p", f"oem_file:={oem}", "-p", "oem_object_name:=NRHO-1", "-p", "seed:=2"],
                              env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)]
    try:
        play = subprocess.run([sys.executable, "-m", "hpgm_ros", "tdm", "play", str(tdm_file), "--rate", "0",
                               "--wait-timeout", "30"], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert play.returncode == 0, play.stderr
        deadline = time.monotonic() + 90.0
        segs = []
        while time.monotonic() < deadline:
            assert procs[0].poll() is None, (tmp_path / "tracker.log").read_text()
            if oem.exists():
                try:
                    segs = read_oem(oem)
                except ValueError:
                    segs = []
                if len(segs) >= N_OBS:
                    break
            time.sleep(0.3)
    finally:
        _stop(procs)
        log.close()
    assert len(segs) == N_OBS, (tmp_path / "tracker.log").read_text()[-3000:]
    obs = read_observations(tdm_file).observations
    for s, o in zip(segs, obs):
        assert s.metadata["CENTER_NAME"] == "EARTH" and s.metadata["OBJECT_NAME"] == "NRHO-1"
        assert abs(s.epochs[0].tai_ns - o.epoch_utc.tai_ns) < 1000  # float stamps: < 1 us
        assert len(s.covs) == 1 and np.all(np.linalg.eigvalsh(s.covs[s.epochs[0]]) > 0)
