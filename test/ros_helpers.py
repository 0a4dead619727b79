"""Helpers shared by the tests that spin ROS 2 executors in-process (not a test module)."""
from __future__ import annotations

import time


def _spin(executor, predicate, running, step_s: float, every) -> bool:
    """Spin ``executor`` in ``step_s`` slices while ``running()`` and not ``predicate()``."""
    while running():
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
        if every is not None:
            every()
    return predicate()


def spin_until(executor, predicate, timeout: float, step_s: float = 0.02, every=None) -> bool:
    """Spin ``executor`` in ``step_s`` slices until ``predicate()`` or ``timeout`` s of wall time;
    ``every()`` (optional) runs after each slice. Returns the predicate's last value."""
    deadline = time.monotonic() + timeout
    return _spin(executor, predicate, lambda: time.monotonic() < deadline, step_s, every)


def spin_until_cpu(executor, predicate, cpu_timeout_s: float, wall_cap_s: float, step_s: float = 0.02,
                   every=None) -> bool:
    """Like :func:`spin_until`, with the deadline in this process's CPU time (all threads,
    ``time.process_time``): ``cpu_timeout_s`` of CPU or ``wall_cap_s`` of wall, whichever comes first.

    For liveness limits on work done in-process (a tracker's worker thread): on a loaded machine the
    process gets a fraction of a core, so a wall deadline measures the machine, not the code."""
    cpu_deadline = time.process_time() + cpu_timeout_s
    wall_deadline = time.monotonic() + wall_cap_s
    return _spin(executor, predicate,
                 lambda: time.process_time() < cpu_deadline and time.monotonic() < wall_deadline, step_s, every)
