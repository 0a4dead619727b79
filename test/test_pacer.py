"""The playback pacer shared by ``bag play`` and ``tdm play`` (nodes/common.Pacer)."""
from __future__ import annotations

import time

import pytest

from hpgm_ros.nodes.common import Pacer


def test_pacer_releases_items_at_their_scaled_offsets():
    p = Pacer([0.0, 0.2, 10.0], rate=2.0)          # due at 0, 0.1 and 5 s of wall time
    assert p.wait_s() == 0.0                       # not started: nothing to wait for
    assert p.release() == range(0, 1) and p.t0 is not None   # the first call starts the clock
    assert p.release() == range(1, 1) and 0.05 < p.wait_s() <= 0.1
    time.sleep(0.12)
    assert p.release() == range(1, 2) and not p.finished and 4.5 < p.wait_s() <= 5.0
    assert p.released == 2


def test_pacer_rate_zero_is_a_burst_and_negative_rates_are_refused():
    p = Pacer([0.0, 1e6], rate=0.0)
    assert p.release() == range(0, 2) and p.finished and p.wait_s() == 0.0
    assert p.release() == range(2, 2)              # nothing left
    with pytest.raises(ValueError, match="rate must be >= 0"):
        Pacer([0.0], rate=-1.0)
