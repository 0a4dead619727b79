"""Helpers shared by the tests that spin ROS 2 executors in-process (not a test module)."""
from __future__ import annotations

import time


def spin_until(executor, predicate, timeout: float, step_s: float = 0.02, every=None) -> bool:
    """Spin ``executor`` in ``step_s`` slices until ``predicate()`` or ``timeout`` s of wall time;
    ``every()`` (optional) runs after each slice. Returns the predicate's last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=step_s)
        if every is not None:
            every()
    return predicate()
