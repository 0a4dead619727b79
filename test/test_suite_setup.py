"""The test session's own set-up (test/conftest.py): xdist workers' ROS domain ids, thread pools."""
from __future__ import annotations

import os

from conftest import _xdist_worker_domain_id


def test_each_xdist_worker_has_its_own_valid_domain_id():
    for count in (1, 2, 4, 8):
        for base in range(0, 233):
            ids = [_xdist_worker_domain_id(base, f"gw{k}", count) for k in range(count)]
            assert len(set(ids)) == count, (base, count, ids)
            # outside the ids a single session (40-99) and .ci/run (1-101) take, and outside the
            # domains whose ports fall in Linux's ephemeral range (102-214)
            assert all(215 <= d <= 232 for d in ids), (base, count, ids)


def test_this_session_runs_with_the_programs_thread_pools():
    from hpgm_ros.threads import DEFAULT_BLAS_THREADS, thread_pools

    assert {p["num_threads"] for p in thread_pools()} == {DEFAULT_BLAS_THREADS}
    assert os.environ["OMP_NUM_THREADS"] == str(DEFAULT_BLAS_THREADS)
    if os.environ.get("PYTEST_XDIST_WORKER", "").startswith("gw"):   # a worker of scripts/test
        assert 215 <= int(os.environ["ROS_DOMAIN_ID"]) <= 232
