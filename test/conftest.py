"""Shared pytest set-up: ROS 2 isolation defaults, the ``slow`` marker, rclpy fixtures.

The environment defaults are set at import time, before any test module can import rclpy, and
child processes inherit them:

- ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (no DDS traffic leaves loopback);
- ``ROS_DOMAIN_ID``: one per test session (40-99, derived from the PID) so parallel sessions on
  one machine do not see each other.

Both are left alone when already set (``.ci/run`` and ``scripts/test`` set them), except in a
pytest-xdist worker (``scripts/test`` runs two): each worker takes its own domain id (102-232,
from the session's id and the worker's index), so one worker's nodes and ``/diagnostics`` never
reach another's tests. rclpy itself is imported only inside the fixtures, so the core tests
never load it.

The BLAS / OpenMP pools are set once here to the program's own default
(:func:`hpgm_ros.threads.limit_threads`, what every CLI command and node does at start-up), so a
test computes with the same pools whichever test ran before it in the process; an xdist worker
also gives the compiled propagator one thread (one per worker, as ``study``'s workers do; its
results do not depend on the count).
"""
from __future__ import annotations

import os

import pytest

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(40 + os.getpid() % 60))


def _xdist_worker_domain_id(base: int, worker: str, count: int) -> int:
    """ROS domain id of xdist worker ``worker`` ("gw<k>") of ``count`` (<= 18): 215-232, distinct per
    worker. On Linux those and 0-101 are the domains whose RTPS ports (7400 + 250 id + ...) stay
    below the ephemeral port range (32768-60999); 0-101 is taken by single sessions (40-99) and
    .ci/run (1-101)."""
    k = int(worker.removeprefix("gw"))
    return 215 + (base * max(count, 1) + k) % 18


if os.environ.get("PYTEST_XDIST_WORKER", "").startswith("gw"):
    os.environ["ROS_DOMAIN_ID"] = str(_xdist_worker_domain_id(
        int(os.environ["ROS_DOMAIN_ID"]), os.environ["PYTEST_XDIST_WORKER"],
        int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))))
    _PROPAGATOR_THREADS = 1
else:
    _PROPAGATOR_THREADS = None


@pytest.fixture(scope="session", autouse=True)
def _program_thread_pools():
    """The program's BLAS / OpenMP thread pools for the whole session (module docstring)."""
    from hpgm_ros.threads import DEFAULT_BLAS_THREADS, limit_threads

    limit_threads(DEFAULT_BLAS_THREADS, _PROPAGATOR_THREADS)


def pytest_configure(config: pytest.Config) -> None:
    # Also declared in pytest.ini; repeated here so the marker exists under any ini file.
    config.addinivalue_line(
        "markers", "slow: long scenario runs, excluded from the default suite (select with -m slow)"
    )


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    """The ROS 2 domain id of this test session (int, from ``ROS_DOMAIN_ID``)."""
    value = os.environ["ROS_DOMAIN_ID"]
    try:
        domain_id = int(value)
    except ValueError:
        raise ValueError(f"ROS_DOMAIN_ID={value!r} is not an integer") from None
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS_DOMAIN_ID={domain_id} is outside 0-232")
    return domain_id


@pytest.fixture(scope="session")
def ros_context(ros_domain_id: int):
    """A fresh ``rclpy.Context`` initialised on ``ros_domain_id``; shut down after the session.

    Build nodes with ``context=ros_context`` and spin them with
    ``SingleThreadedExecutor(context=ros_context)``. The default global context is never touched.
    """
    import rclpy  # lazily: only tests that ask for a context load rclpy

    context = rclpy.Context()
    rclpy.init(context=context, domain_id=ros_domain_id)
    try:
        yield context
    finally:
        context.try_shutdown()


@pytest.fixture(scope="module")
def nrho():
    """(scenario, AzElModel) of the NRHO scenario, seed 1. Modules that need another NRHO set-up
    define their own ``nrho`` fixture, which takes precedence."""
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurements import AzElModel

    sc = build_scenario("nrho", seed=1)
    return sc, AzElModel(sc.site, sc.model)


@pytest.fixture(scope="module")
def tracked(nrho):
    """(Filter, FilterState): the NRHO estimate after 3 updates (pgm2, pgm2, pgm1) with the
    innovation gate on (probability 0.9999), 2000 particles, filter seed 3; none of the 3 is gated."""
    import numpy as np

    from hpgm_ros.filters.hpgm import Filter, FilterConfig

    sc, sensor = nrho
    f = Filter(FilterConfig(method="hpgm", n_particles=2000, gate_probability=0.9999), sensor)
    st, rng = f.initial_state(), np.random.default_rng(3)
    for o in sc.observations[:3]:
        st, info = f.update(st, o, rng)
        assert not info.gated
    return f, st
