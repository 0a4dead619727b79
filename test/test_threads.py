"""The program sets its own BLAS/OpenMP thread pools (hpgm_ros.threads): CLI option and node parameter."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from threadpoolctl import threadpool_info

from hpgm_ros.threads import DEFAULT_BLAS_THREADS, THREAD_ENV_VARS, default_propagator_threads, limit_threads, propagator_threads

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _pools_threads() -> set[int]:
    return {p["num_threads"] for p in threadpool_info()}


@pytest.fixture
def restore_default():
    yield
    limit_threads(DEFAULT_BLAS_THREADS)


def test_limit_threads_sets_every_loaded_pool_and_the_environment(restore_default):
    limit_threads(2)
    apis = {p["internal_api"] for p in threadpool_info()}
    assert "openblas" in apis and "openmp" in apis      # numpy/scipy OpenBLAS and scikit-learn's OpenMP
    assert _pools_threads() == {2}
    assert all(os.environ[v] == "2" for v in THREAD_ENV_VARS)
    limit_threads(1)
    assert _pools_threads() == {1}
    # the compiled propagator: the usable cores, at most two (it does not follow n) ...
    cores = len(os.sched_getaffinity(0))
    assert propagator_threads() == default_propagator_threads() == min(2, cores)
    limit_threads(1, propagator_threads=3)             # ... unless told otherwise
    assert _pools_threads() == {1} and propagator_threads() == 3
    limit_threads(1, propagator_threads=1)
    assert propagator_threads() == 1
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError):
            limit_threads(bad)


@pytest.mark.parametrize("threads", [None, 2])
def test_cli_sets_the_pools_at_start_up_without_any_environment_variable(tmp_path, threads):
    """`bench` records threadpoolctl.threadpool_info() after start-up: every pool at the option's value
    (default 1), with the OMP/BLAS variables removed from the environment and OMP_NUM_THREADS=2 ignored."""
    env = {k: v for k, v in os.environ.items() if k not in THREAD_ENV_VARS}
    env["PYTHONPATH"] = REPO + os.pathsep + env.get("PYTHONPATH", "")
    if threads is None:
        env["OMP_NUM_THREADS"] = "2"      # the program's default wins over a stray variable
    argv = [sys.executable, "-m", "hpgm_ros", "bench", "persist", "--sizes", "100", "--repeats", "1",
            "--persist-dir", str(tmp_path)]
    if threads is not None:
        argv += ["--blas-threads", str(threads)]
    out = subprocess.run(argv + ["--json", "-"], capture_output=True, text=True, env=env, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    want = DEFAULT_BLAS_THREADS if threads is None else threads
    pools = doc["machine"]["thread_pools"]
    assert {p["internal_api"] for p in pools} >= {"openblas", "openmp"}
    assert {p["num_threads"] for p in pools} == {want}
    assert doc["machine"]["blas_threads"] == want


def test_every_command_that_computes_has_the_option():
    import argparse
    import importlib

    for mod in ("hpgm_ros.commands.experiment", "hpgm_ros.commands.bench", "hpgm_ros.commands.reproduce",
                "hpgm_ros.commands.study", "hpgm_ros.nodes.demo"):
        p = argparse.ArgumentParser()
        m = importlib.import_module(mod)
        m.add_arguments(p)
        argv = ["--out", "x"] if mod.endswith(("reproduce", "study")) else []
        assert p.parse_args(argv).blas_threads == DEFAULT_BLAS_THREADS, mod
        assert p.parse_args(argv + ["--blas-threads", "2"]).blas_threads == 2, mod


def test_node_parameter_blas_threads_is_declared_read_only_and_applied(ros_context, restore_default):
    pytest.importorskip("rclpy")
    import rclpy
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.common import ParamSpec, declare_parameters

    node = rclpy.create_node("threads_probe", context=ros_context,
                             parameter_overrides=[Parameter("blas_threads", value=2)])
    try:
        p = declare_parameters(node, [ParamSpec("x", 1.0, "a parameter, 1")])
        assert p["blas_threads"] == 2 and _pools_threads() == {2}
        d = node.describe_parameter("blas_threads")
        assert d.read_only and d.integer_range[0].from_value == 1
        assert not node.set_parameters([Parameter("blas_threads", value=1)])[0].successful
    finally:
        node.destroy_node()
    node = rclpy.create_node("threads_probe_default", context=ros_context)
    try:
        assert declare_parameters(node, [])["blas_threads"] == DEFAULT_BLAS_THREADS
        assert _pools_threads() == {DEFAULT_BLAS_THREADS}
    finally:
        node.destroy_node()
