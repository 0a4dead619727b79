"""Reason codes of the tracking session's refusals (the tables; no message types, no rclpy).

Every refused observation is counted under exactly one of :data:`OBSERVATION_REASONS`, every
refused set of characteristic bounds under one of :data:`BOUNDS_REASONS`; what each means is
documented in :mod:`hpgm_ros.nodes.validation` (which classifies the message layer's errors into
these codes) and docs/NODES.md, "Validation, gating and custody". The session itself decides
``old``, ``gap``, ``gated``, ``numerical`` (observations), ``missing`` and ``inconsistent``
(bounds).

:class:`WarningLimiter` throttles the warning lines of refusals per reason: a
flood under one reason logs a few lines, then says how many it did not; the counters count all.
"""
from __future__ import annotations

import threading
import time

__all__ = ["OBSERVATION_REASONS", "BOUNDS_REASONS", "WarningLimiter"]

OBSERVATION_REASONS = ("nonfinite", "elevation", "azimuth", "sigma", "frame", "site", "epoch", "contract", "old",
                       "gap", "gated", "numerical", "size", "journal", "jump", "overflow", "future")
BOUNDS_REASONS = ("order", "quantity", "units", "frame", "missing", "inconsistent", "size", "contract")


class WarningLimiter:
    """At most ``burst`` warnings per reason in each ``interval_s`` (monotonic clock); thread-safe.

    :meth:`allow` returns ``(log it?, suppressed since the last logged one)``: a flood of 40
    refusals a second under one reason gives ``burst`` lines, then one line per interval that
    says how many were not logged; other reasons keep their own allowance.
    """

    def __init__(self, burst: int = 5, interval_s: float = 10.0, clock=time.monotonic):
        self.burst, self.interval_s, self._clock = int(burst), float(interval_s), clock
        self._lock = threading.Lock()
        self._state: dict[str, list] = {}  # reason -> [window start, logged in window, suppressed]

    def allow(self, reason: str) -> tuple[bool, int]:
        now = self._clock()
        with self._lock:
            st = self._state.setdefault(reason, [now, 0, 0])
            if now - st[0] >= self.interval_s:
                st[0], st[1] = now, 0
            if st[1] < self.burst:
                st[1] += 1
                quiet, st[2] = st[2], 0
                return True, quiet
            st[2] += 1
            return False, st[2]
