"""The three nodes as separate processes, started through their executables.

``python -m hpgm_ros <exe> --ros-args -p ...`` (what the console scripts and ``ros2 run`` call:
``hpgm_ros.nodes.<exe>:main``), under ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a domain id
of this test's own; the posterior is read back with ``python -m hpgm_ros echo``. Every process
is terminated (then killed) in ``finally``.
"""
from __future__ import annotations

import os
import random
import re
import subprocess
import sys
import time

import pytest

pytest.importorskip("rclpy")

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _env(domain_id: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id), OMP_NUM_THREADS="1",
               PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""), PYTHONUNBUFFERED="1")
    return env


def _own_domain_id() -> int:
    session = int(os.environ.get("ROS_DOMAIN_ID", "0"))
    choices = [d for d in range(40, 100) if d != session]
    return random.Random(os.getpid()).choice(choices)


def _start(args: list[str], env: dict, log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "hpgm_ros", *args], env=env, cwd=REPO,
                            stdout=log, stderr=subprocess.STDOUT)


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


def test_three_node_processes_publish_a_posterior(tmp_path):
    env = _env(_own_domain_id())
    n_obs = 3
    procs = []
    logs = {name: open(tmp_path / f"{name}.log", "w+") for name in ("characteristics", "tracker", "telescope_sim")}
    params = tmp_path / "tracker.yaml"
    # a params file keyed by node name, as config/*.yaml are
    params.write_text("tracker:\n  ros__parameters:\n    filter:\n      n_particles: 2000\n      fuse: [range]\n"
                      "    seed: 4\n")
    try:
        procs.append(_start(["characteristics", "--ros-args", "-p", "quantities:=[range]"], env, logs["characteristics"]))
        procs.append(_start(["tracker", "--ros-args", "--params-file", str(params), "--log-level", "tracker:=info"],
                            env, logs["tracker"]))
        # the bounds are latched: wait until the tracker has them, so they are fused at update 1
        # (bounds arriving later are fused at the next update; test_nodes_inprocess covers order)
        deadline = time.monotonic() + 30.0
        while "characteristic bounds received" not in (tmp_path / "tracker.log").read_text():
            assert time.monotonic() < deadline, (tmp_path / "tracker.log").read_text()
            assert all(p.poll() is None for p in procs), "a node process exited early"
            time.sleep(0.2)
        procs.append(_start(["telescope_sim", "--ros-args", "-p", f"max_observations:={n_obs}",
                             "-p", "time_scale:=1e5", "-p", "start_delay_s:=0.5"], env, logs["telescope_sim"]))
        # poll the latched posterior until the last update is there
        deadline = time.monotonic() + 60.0
        text = ""
        while time.monotonic() < deadline:
            out = subprocess.run([sys.executable, "-m", "hpgm_ros", "echo", "/hpgm/posterior", "--count", "1",
                                  "--timeout", "15"], env=env, cwd=REPO, capture_output=True, text=True, timeout=40)
            text = out.stdout
            if out.returncode == 0 and f"update_index: {n_obs}" in text:
                break
            assert all(p.poll() is None for p in procs), "a node process exited early"
            time.sleep(0.5)
        assert "PosteriorSummary:" in text and f"update_index: {n_obs}" in text, text
        # n_pgm2 = 2, so update 3 is PGM-I, or PGM-II where hpgm-refine finds the angles nonlinear
        # across a component (the NRHO's update 3 often is: docs/RESULTS.md, "Honest mid-pass")
        assert re.search(r"^\s*stage: pgm[12]\s*$", text, re.M), text
        assert "frame_id: eci" in text and "sigma_position_enu_km" in text
        # the info topic too (latched), with the truth's NEES from hpgm/truth
        out = subprocess.run([sys.executable, "-m", "hpgm_ros", "echo", "/hpgm/posterior/info", "--count", "1",
                              "--timeout", "15"], env=env, cwd=REPO, capture_output=True, text=True, timeout=40)
        assert out.returncode == 0 and "FilterInfo:" in out.stdout and "nees: nan" not in out.stdout, out.stdout
    finally:
        _stop(procs)
        for f in logs.values():
            f.close()
    tracker_log = (tmp_path / "tracker.log").read_text()
    assert "fused characteristics ['range'] at update 1" in tracker_log, tracker_log
    # SIGTERM ends the nodes cleanly (exit code 0 from run_node)
    assert [p.returncode for p in procs] == [0, 0, 0], [(tmp_path / f"{n}.log").read_text()[-2000:] for n in logs]


def test_bad_parameter_fails_at_start_up():
    env = _env(_own_domain_id())
    out = subprocess.run([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-p", "filter.n_particles:=5"],
                         env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "filter.n_particles" in out.stderr


def test_demo_command_runs_a_short_slice():
    """``python -m hpgm_ros demo`` on the first 3 NRHO observations: lines, table, exit 0."""
    env = _env(_own_domain_id())
    out = subprocess.run([sys.executable, "-m", "hpgm_ros", "demo", "--particles", "1000", "--max-observations", "3",
                          "--domain-id", env["ROS_DOMAIN_ID"], "--timeout", "60"],
                         env=env, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    lines = [ln.split() for ln in out.stdout.splitlines()]
    updates = [ln for ln in lines if ln and ln[0] in ("1", "2", "3") and ln[1].startswith("2024-05-03T")]
    assert [u[2] for u in updates][:2] == ["pgm2", "pgm2"] and updates[2][2] in ("pgm1", "pgm2")
    assert "406.47" in out.stdout and "consistent; 3/3 observations used" in out.stdout
    # the default filter (hpgm-refine) and the bound its final sigmas are printed beside
    assert "hpgm-refine" in out.stdout and "sigma / CRLB (ENU)" in out.stdout
