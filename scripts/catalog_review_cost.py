#!/usr/bin/env python3
"""The catalog's cost per observation and the share of its tracks' model-adequacy reviews, in process.

Runs :func:`hpgm_ros.analysis.catalog_load.run_catalog_load` (the load of ``bench catalog``: N
objects seen from S sites once a minute, hpgm-refine, the Gaussian mode on, one BLAS thread as
``bench`` sets it) with every track session's monitor review
(``TrackingSession._monitor_review``: the verdict, its GLR and drift tests, the innovation's
Jacobian, the record) timed in CPU seconds of this process, and prints one JSON line:
``cpu_per_obs_steady_ms`` (the bench's ``details.cpu_per_observation_steady_s``, after
``--warmup-min``), ``review_ms`` (per review, steady state) and its share, ``worker_work_ms``
(the per-track prediction and filter update, what a Dask worker computes instead) and
``committing_ms`` (the rest: this process's own with Dask), the Gaussian-mode updates, the load
average.  A measurement tool (docs/CATALOG.md, "On paper"); run it under
``nice`` on a shared machine, e.g.::

    nice -n 15 python scripts/catalog_review_cost.py --objects 10 --sites 3 --minutes 9 --warmup-min 4
"""
from __future__ import annotations

import argparse
import json
import time

from hpgm_ros.threads import limit_threads


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--objects", type=int, default=10)
    ap.add_argument("--sites", type=int, default=3)
    ap.add_argument("--minutes", type=float, default=9.0)
    ap.add_argument("--warmup-min", type=float, default=4.0)
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    limit_threads()   # what the CLI's --blas-threads default does: 2 OpenBLAS threads cost ~4x on 6 x 6 solves

    from hpgm_ros.analysis.catalog_load import run_catalog_load
    from hpgm_ros.tracking import session as session_mod

    steady_from = 60.0 * args.warmup_min
    acc = {"s": 0.0, "n": 0}
    original = session_mod.TrackingSession._monitor_review

    def timed(self, st, step, meas, *rest):
        t0 = time.process_time()
        try:
            return original(self, st, step, meas, *rest)
        finally:
            if float(meas.t_s) >= steady_from:
                acc["s"] += time.process_time() - t0
                acc["n"] += 1

    session_mod.TrackingSession._monitor_review = timed
    # what a Dask worker computes instead (the per-track prediction and filter update), timed alike
    from hpgm_ros.tracking.gaussian_mode import GaussianModeFilter
    from hpgm_ros.tracking.tracks import SessionTrack

    work = {"s": 0.0}

    def timed_work(fn, epoch_of):
        def wrapper(*a, **k):
            t0 = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                if epoch_of(a) >= steady_from:
                    work["s"] += time.process_time() - t0
        return wrapper

    SessionTrack.predict_measurement = timed_work(SessionTrack.predict_measurement, lambda a: float(a[1]))
    GaussianModeFilter.update = timed_work(GaussianModeFilter.update, lambda a: float(a[2].t_s))
    doc = run_catalog_load(args.objects, args.sites, 60.0, args.minutes, particles=args.particles, seed=args.seed,
                           reference_objects=0, warmup_min=args.warmup_min)
    d = doc["details"]
    per_obs = 1e3 * d["cpu_per_observation_steady_s"]
    review = 1e3 * acc["s"] / max(acc["n"], 1)
    print(json.dumps({"objects": args.objects, "sites": args.sites, "minutes": args.minutes,
                      "warmup_min": args.warmup_min, "particles": args.particles,
                      "cpu_per_obs_steady_ms": per_obs, "review_ms": review, "reviews_steady": acc["n"],
                      "review_share": review / per_obs if per_obs > 0 else None,
                      # per steady observation: the prediction and update a worker would do, the rest this process's
                      "worker_work_ms": 1e3 * work["s"] / max(acc["n"], 1),
                      "committing_ms": per_obs - 1e3 * work["s"] / max(acc["n"], 1),
                      "gaussian_updates": d["gaussian_updates"], "observations": d["observations"],
                      "confirmed_tracks": doc["confirmed_tracks"], "consistent_tracks": doc["consistent_tracks"],
                      "load_average": [d["load_average_before"], d["load_average_after"]]}))


if __name__ == "__main__":
    main()
