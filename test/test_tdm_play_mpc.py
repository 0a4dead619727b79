"""``tdm play`` reads MPC 80-column files too: the carrier holds the file's RA/Dec and the scheme's
sigmas; a bad ``--obscodes`` file is refused before any ROS graph is joined (exit 2)."""
from __future__ import annotations

import os

import pytest

pytest.importorskip("rclpy")

from hpgm_ros import cli  # noqa: E402
from hpgm_ros.formats import read_observations  # noqa: E402
from hpgm_ros.nodes.tdm import observation_messages  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHANGE = os.path.join(REPO, "examples", "change5t1", "astrometry.txt")


def test_mpc_observations_on_the_carrier():
    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation
    from hpgm_ros.msg.convert import measurement_from_observation

    obs = sorted(read_observations(CHANGE).observations, key=lambda o: o.epoch_utc)
    msgs = observation_messages(obs, obs[0].epoch_utc, "site_enu")
    assert len(msgs) == 111
    base = obs[0].epoch_utc.to_datetime().timestamp()
    for o, (_, m) in zip(obs[:5], msgs[:5], strict=True):
        meas = measurement_from_observation(decode_angles_observation(encode_angles_observation(m)), base)
        assert meas.kind == "radec" and tuple(meas.z) == tuple(o.z_rad) and tuple(meas.sigma_rad) == tuple(o.sigma_rad)


def test_a_bad_obscodes_file_is_refused_before_ros(tmp_path, capsys):
    bad = tmp_path / "codes.txt"
    bad.write_text("not a list of codes\n")
    assert cli.main(["tdm", "play", CHANGE, "--obscodes", str(bad), "--wait-subscribers", "0"]) == 2
    assert "no observatory code" in capsys.readouterr().err
    assert cli.main(["tdm", "play", CHANGE, "--obscodes", str(tmp_path / "missing.txt")]) == 2
