"""The tracker's ``oem_file`` end to end: a tracker process fed by ``tdm play`` appends
one OEM segment per update, at the file's epochs (read back with ``read_oem``; the float stamps
carry the epochs to < 1 us). Processes under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and this
session's ``ROS_DOMAIN_ID``, terminated in ``finally``.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")

from test_tdm_play import N_OBS, REPO, _env, _stop, wait_for_segments, write_nrho_tdm  # noqa: E402

from hpgm_ros.formats import read_observations  # noqa: E402


@pytest.fixture(scope="module")
def tdm_file(tmp_path_factory):
    return write_nrho_tdm(tmp_path_factory)


def test_tracker_process_writes_oem_file_from_tdm_play(tdm_file, tmp_path):
    oem = tmp_path / "live.oem"
    env = _env()
    log = open(tmp_path / "tracker.log", "w+")
    procs = [subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-p", "filter.n_particles:=800",
                               "-p", f"oem_file:={oem}", "-p", "oem_object_name:=NRHO-1", "-p", "seed:=2"],
                              env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)]
    try:
        play = subprocess.run([sys.executable, "-m", "hpgm_ros", "tdm", "play", str(tdm_file), "--rate", "0",
                               "--wait-timeout", "30"], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert play.returncode == 0, play.stderr
        segs = wait_for_segments(oem, N_OBS, procs[0], tmp_path / "tracker.log")
    finally:
        _stop(procs)
        log.close()
    assert len(segs) == N_OBS, (tmp_path / "tracker.log").read_text()[-3000:]
    obs = read_observations(tdm_file).observations
    for s, o in zip(segs, obs, strict=False):
        assert s.metadata["CENTER_NAME"] == "EARTH" and s.metadata["OBJECT_NAME"] == "NRHO-1"
        assert abs(s.epochs[0].tai_ns - o.epoch_utc.tai_ns) < 1000  # float stamps: < 1 us
        assert len(s.covs) == 1 and np.all(np.linalg.eigvalsh(s.covs[s.epochs[0]]) > 0)
