"""The playback pacer shared by ``bag play`` and ``tdm play`` (nodes/common.Pacer), on a fake
monotonic clock (deterministic under any load)."""
from __future__ import annotations

import pytest

import hpgm_ros.nodes.common as common
from hpgm_ros.nodes.common import Pacer


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(common.time, "monotonic", lambda: now[0])
    return now


def test_pacer_releases_items_at_their_scaled_offsets(clock):
    p = Pacer([0.0, 0.2, 10.0], rate=2.0)          # due at 0, 0.1 and 5 s of wall time
    assert p.wait_s() == 0.0                       # not started: nothing to wait for
    assert p.release() == range(0, 1) and p.t0 == 100.0     # the first call starts the clock
    assert p.release() == range(1, 1) and p.wait_s() == pytest.approx(0.1)
    clock[0] += 0.12
    assert p.release() == range(1, 2) and not p.finished and p.wait_s() == pytest.approx(4.88)
    clock[0] += 4.9                                # past 5 s (not exactly at it)
    assert p.release() == range(2, 3) and p.finished and p.released == 3 and p.wait_s() == 0.0


def test_pacer_rate_zero_is_a_burst_and_negative_rates_are_refused(clock):
    p = Pacer([0.0, 1e6], rate=0.0)
    assert p.release() == range(0, 2) and p.finished and p.wait_s() == 0.0
    assert p.release() == range(2, 2)              # nothing left
    with pytest.raises(ValueError, match="rate must be >= 0"):
        Pacer([0.0], rate=-1.0)
