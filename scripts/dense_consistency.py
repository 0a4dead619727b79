#!/usr/bin/env python3
"""Truth consistency of a filter over many dense updates (NRHO first pass).

``n`` observations evenly spaced over the first pass of the 9:2 NRHO scenario (1.5 arcsec noise,
seeded), fed to :class:`hpgm_ros.core.hpgm.Filter` one by one; prints, at a few update counts,
the NEES of the truth under the moment-matched posterior, the position standard deviations and
the position error (ECI axes, km).

This is a finding, not a test (measured 2026-12-16, NEES of the final update):

=========  =====  ===========================================================
particles  n      result
=========  =====  ===========================================================
2000       16     consistent (NEES 9.6), the paper's schedule
2000       40     custody lost by update 16 (NEES 2e9 at 40; EKF and UKF
                  PGM-I variants lose it too: 5e11, 163)
5000       40     consistent (3.8)
20000      40     consistent (4.3); 100: 4.4; 400: 2.1, sigma ~100 km
20000      1000   custody lost between updates 100 and 200 (NEES 97-574 at 200,
                  sigma -> 0 km, error ~1e5 km) for filter seeds 1 and 7, and
                  with n_pgm2 = 60 too
=========  =====  ===========================================================

So the PGM-I stage degenerates when the number of updates is large against the number of
particles (no inflation or process noise: Monte Carlo and Gaussian-approximation error of each
re-clustering accumulate while the estimate is still wide). The tracker's innovation gate and
custody re-initialisation then restart it (docs/NODES.md); the filter itself needs a remedy.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/dense_consistency.py --observations 1000 \\
        --particles 20000 --n-pgm2 2 --seed 1
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from hpgm_ros.core.constants import ARCSEC_RAD
from hpgm_ros.core.hpgm import METHODS, Filter, FilterConfig
from hpgm_ros.core.measurements import AzElModel
from hpgm_ros.core.pgm1 import PGM1_VARIANTS
from hpgm_ros.core.pgm2 import AnglesMeasurement
from hpgm_ros.core.scenarios import build_scenario

REPORT_AT = (2, 5, 10, 16, 30, 50, 100, 150, 200, 300, 500, 700, 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--observations", type=int, default=1000, help="observations over the first pass")
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--n-pgm2", type=int, default=2, help="PGM-II updates before PGM-I")
    ap.add_argument("--method", default="hpgm", choices=METHODS)
    ap.add_argument("--pgm1-variant", default="enkf", choices=PGM1_VARIANTS)
    ap.add_argument("--seed", type=int, default=1, help="filter seed")
    ap.add_argument("--noise-seed", type=int, default=11, help="measurement noise seed")
    a = ap.parse_args()

    sc = build_scenario("nrho", seed=1)
    t = np.linspace(sc.observations[0].t_s, sc.observations[-1].t_s, a.observations)
    sensor = AzElModel(sc.site, sc.model)
    sig = 1.5 * ARCSEC_RAD
    z = sensor.predict(sc.truth_eci(t), t) + np.random.default_rng(a.noise_seed).standard_normal((len(t), 2)) * sig
    filt = Filter(FilterConfig(n_particles=a.particles, n_pgm2=a.n_pgm2, method=a.method,
                               pgm1_variant=a.pgm1_variant), sensor)
    st, rng, t0 = filt.initial_state(), np.random.default_rng(a.seed), time.perf_counter()
    print(f"{a.observations} observations, one every {np.diff(t).mean():.0f} s; {a.method}, "
          f"{a.particles} particles, n_pgm2 = {a.n_pgm2}, seed {a.seed}")
    for k in range(len(t)):
        st, _ = filt.update(st, AnglesMeasurement(float(t[k]), z[k], np.array([sig, sig])), rng)
        if st.mixture is not None and ((k + 1) in REPORT_AT or k == len(t) - 1):
            m, P = st.mixture.moment_match()
            e = m - sc.truth_eci(st.t_s)
            print(f"update {k + 1:5d}: NEES {e @ np.linalg.solve(P, e):9.3g}, sigma pos "
                  f"{np.array2string(np.sqrt(np.diag(P)[:3]), precision=1)} km, |error| "
                  f"{np.array2string(np.abs(e[:3]), precision=1)} km, {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
