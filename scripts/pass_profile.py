#!/usr/bin/env python3
"""The NRHO pass of ``bench filter`` (``nrho_pass_hpgm``) on its own: CPU and wall per stage, page
faults, the final state's fingerprint, optionally a cProfile of the pass.

The same filter (the paper's H-PGM, ``--particles N``, the default propagator), observations
(``build_scenario("nrho", seed=1)``) and generator (``default_rng([0, N, 5])``) as the bench's
pass, after a warm-up pass of its first three updates with another filter and generator (what the
bench's one-update cases do before it: compiled kernels loaded, the heap grown). Prints one JSON
line: ``cpu_s`` / ``wall_s`` of the pass, ``profile_cpu_s`` / ``profile_s`` per stage
(:class:`hpgm_ros.commands.bench.StageProfile`), ``calls``, ``minflt`` / ``stime_s`` (minor page
faults and system CPU of the pass), ``final_sigma_pos_km``, ``final_nees`` and ``sha256`` (of the
final particles, weights, means and covariances: equal hashes = bit-identical runs).

To compare two trees under the same load, alternate them with ``PYTHONPATH`` (the script imports
``hpgm_ros`` from there), one run at a time::

    for i in 1 2 3; do
      PYTHONPATH=/path/to/base nice -n 15 python scripts/pass_profile.py --particles 100000
      PYTHONPATH=$PWD nice -n 15 python scripts/pass_profile.py --particles 100000
    done

``--cprofile OUT`` also writes a cProfile of the pass (``python -m pstats OUT``); ``--seed S`` runs
the NRHO scenario of seed S (the bench's is 1).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import resource
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=100_000)
    ap.add_argument("--cprofile", metavar="OUT", help="write a cProfile of the pass to OUT")
    ap.add_argument("--seed", type=int, default=1, help="the NRHO scenario's seed (the bench's: 1)")
    args = ap.parse_args(argv)

    from hpgm_ros.threads import limit_threads
    limit_threads(1)                       # the bench's pools (BLAS 1, propagator: the usable cores)
    from hpgm_ros.commands.bench import StageProfile
    from hpgm_ros.filters.hpgm import Filter, FilterConfig
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    n = args.particles
    sc = build_scenario("nrho", seed=args.seed)
    sensor = AzElModel(sc.site, sc.model)
    obs = sc.observations
    filt = Filter(FilterConfig(method="hpgm", n_particles=n), sensor)
    warm = TrackingSession(Filter(FilterConfig(method="hpgm", n_particles=n), sensor), np.random.default_rng(99))
    warm.run(obs[:3])
    warm.close()

    prof = None
    if args.cprofile:
        import cProfile
        prof = cProfile.Profile()
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    with StageProfile() as stages:
        w0, c0 = time.perf_counter(), time.process_time()
        if prof is not None:
            prof.enable()
        session = TrackingSession(filt, np.random.default_rng([0, n, 5]))
        session.run(obs)
        session.close()
        if prof is not None:
            prof.disable()
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    if prof is not None:
        prof.dump_stats(args.cprofile)
    st = session.state
    mix = st.mixture
    m, P = mix.moment_match()
    e = m - sc.truth_eci(st.t_s)
    digest = hashlib.sha256(np.ascontiguousarray(st.particles).tobytes() + mix.weights.tobytes()
                            + mix.means.tobytes() + mix.covs.tobytes()).hexdigest()
    print(json.dumps({
        "particles": n, "seed": args.seed, "propagator": filt.config.propagator, "cpu_s": cpu, "wall_s": wall,
        "profile_cpu_s": stages.exclusive_s(cpu, cpu=True), "profile_s": stages.exclusive_s(wall),
        "calls": dict(stages.calls), "minflt": ru1.ru_minflt - ru0.ru_minflt,
        "stime_s": ru1.ru_stime - ru0.ru_stime,
        "final_sigma_pos_km": np.sqrt(np.diag(P)[:3]).tolist(), "final_nees": float(e @ np.linalg.solve(P, e)),
        "sha256": digest}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
