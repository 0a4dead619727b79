"""The live real-sky chain: ``tdm play`` of the RA/Dec example (the carrier says ``radec``) into a
tracker process in the real sky (``frames: iers``, ``angles: radec``, ``dynamics: ephemeris``) with
``oem_file``; the live OEM has one segment per observation, the truth inside at each (NEES <= 22.46),
and it is the estimate ``track`` computes offline from the same file with the same seed (asserted to
1e-3 sigma, since the live epochs pass through float Unix stamps of 0.24 us resolution; measured:
identical, these epochs being exact in binary). Processes under
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and this session's ``ROS_DOMAIN_ID``.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("hpgm_ros.scenarios.realsky")

from test_tdm_play import REPO, _env, _stop, wait_for_segments  # noqa: E402

from hpgm_ros import cli  # noqa: E402
from hpgm_ros.formats import read_observations  # noqa: E402
from hpgm_ros.formats.odm import read_oem  # noqa: E402

EPOCH = "2027-03-01T00:00:00Z"
EXAMPLE = os.path.join(REPO, "examples", "nrho_radec.tdm")
TRUTH = os.path.join(REPO, "examples", "nrho_truth.oem")


def test_live_real_sky_oem_equals_offline_track(tmp_path):
    oem = tmp_path / "live.oem"
    n_obs = len(read_observations(EXAMPLE).observations)
    env = _env()
    log = open(tmp_path / "tracker.log", "w+")
    procs = [subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-p", "filter.n_particles:=800",
                               "-p", "seed:=2", "-p", f"epoch_utc:={EPOCH}", "-p", "frames:=iers", "-p", "angles:=radec",
                               "-p", "dynamics:=ephemeris", "-p", "filter.gate_probability:=0.0", "-p", f"oem_file:={oem}"],
                              env=env, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)]
    try:
        play = subprocess.run([sys.executable, "-m", "hpgm_ros", "tdm", "play", EXAMPLE, "--rate", "0", "--epoch", EPOCH,
                               "--wait-timeout", "30"], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert play.returncode == 0, play.stderr
        buf = io.StringIO()  # meanwhile, offline: the same file, particles and seed
        with contextlib.redirect_stdout(buf):
            assert cli.main(["track", EXAMPLE, "--epoch", EPOCH, "--dynamics", "ephemeris", "--particles", "800",
                             "--seed", "2", "--oem", str(tmp_path / "offline.oem"), "--json"]) == 0
        segs = wait_for_segments(oem, n_obs, procs[0], tmp_path / "tracker.log")
    finally:
        _stop(procs)
        log.close()
    assert len(segs) == n_obs, (tmp_path / "tracker.log").read_text()[-3000:]
    assert json.loads(buf.getvalue().strip().splitlines()[-1])["n_used"] == n_obs
    (offline,) = read_oem(tmp_path / "offline.oem")
    (truth,) = read_oem(TRUTH)
    for s, e_off, x_off in zip(segs, offline.epochs, offline.states_km, strict=False):
        (e,) = s.epochs
        assert abs(e.tai_ns - e_off.tai_ns) < 1000
        P = s.covs[e]
        sig = np.sqrt(np.diag(P))
        assert np.max(np.abs(s.states_km[0] - x_off) / sig) < 1e-3
        err = s.states_km[0] - truth.state_at(e_off)
        assert float(err @ np.linalg.solve(P, err)) <= 22.46
