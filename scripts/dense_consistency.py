#!/usr/bin/env python3
"""Truth consistency of a filter over many dense updates (NRHO first pass).

``n`` observations evenly spaced over the first pass of the 9:2 NRHO scenario (1.5 arcsec noise,
seeded), fed to :class:`hpgm_ros.filters.hpgm.Filter` one by one; prints, at a few update counts,
the NEES of the truth under the moment-matched posterior, the position standard deviations and
the position error (ECI axes, km).

Measured 2026-12-16 (NEES of the final update; filter seed 1 unless said; the chi-square(6)
99.9 % point is 22.5).  ``transform`` is the default PGM-I posterior (``FilterConfig.
pgm1.posterior``: each component's own particles mapped onto its Kalman posterior),
``resample`` the earlier one (every particle redrawn from the posterior Gaussians):

=========  =====  ==============================  ==========================================
particles  n      transform (default)             resample
=========  =====  ==============================  ==========================================
2000       16     6.5, sigma ~600 km              9.6, the paper's schedule
2000       40     4.2-9.5 over seeds 1-12; EKF    custody lost by update 16 for seeds 1-3
                  6.5, UKF 5.0 (seed 1)           (2e9, 4e7, 3e6 at 40), 6.0/34/13 seeds 4-6;
                                                  EKF, UKF 5e11, 163
2000       200    2.3, sigma ~190 km              -
2000       1000   18.3 (near the bound), sigma    -
                  ~53 km, error ~140 km
5000       1000   9.2, sigma ~42 km               -
5000       40     3.2                             3.8
20000      40     4.1                             4.3
20000      400    4.6, sigma ~110 km              2.1, sigma ~100 km
20000      1000   2.8, 3.6, 3.0, 2.1 (seeds 1,    custody lost between updates 100 and 200
                  2, 3, 7), sigma ~55-65 km       (NEES 97-574 at 200, error ~1e5 km) for
                                                  seeds 1 and 7, and with n_pgm2 = 60 too
=========  =====  ==============================  ==========================================

Diagnosis (``resample``, 40 updates, 2000 particles, seed 1): the clustered prior keeps the
NEES of the propagated particles (clustering is not the loss), and an importance-sampling
update of the same prior particles agrees with the EnKF-type update at every step (NEES 19 vs
20 at update 5, 26 vs 23 at 10, 831 vs 849 at 16), so neither the Kalman update's
linearisation nor the particle-based gain is what fails: the *prior particles* are already
wrong.  They are redrawn from 6 Gaussians after every update, which throws the cloud's
curvature along the range away while it is still ~1e5 km long; with many updates that each
add little information (predicted-measurement spread ~1-2 sigma per component from update 6),
the shape and Monte Carlo error compound: innovations of d2 ~ 10-20 per component from
update 7, over-selective component weights, sigma shrinking ~40x from update 6 to 16 while
the error stays ~3e4 km.  Staying in PGM-II for 3-4 updates instead of 2 also fixes 40 at
2000 (n_pgm2 = 3, 4: 6/6 seeds consistent; n_pgm2 = 6: 5/6, seed 3 ends at 77), but not 1000
at 20000 (n_pgm2 = 60 loses it); a PGM-II fallback whenever a component's linearisation
residual exceeds 1 sigma fixes 40 at 2000 (6/6) but not 1000 at 20000 (seed 1: NEES 3e11 at
500; the 36-s steps are linear); mapping the particles
fixes both while keeping n_k = 2.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python scripts/dense_consistency.py --observations 1000 \\
        --particles 20000 --n-pgm2 2 --seed 1
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.hpgm import METHODS, PGM1_POSTERIORS, Filter, FilterConfig
from hpgm_ros.filters.pgm1 import PGM1_VARIANTS, PGM1Config
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

REPORT_AT = (2, 5, 10, 16, 30, 50, 100, 150, 200, 300, 500, 700, 1000)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--observations", type=int, default=1000, help="observations over the first pass")
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--n-pgm2", type=int, default=2, help="PGM-II updates before PGM-I")
    ap.add_argument("--method", default="hpgm", choices=METHODS)
    ap.add_argument("--pgm1-variant", default="enkf", choices=PGM1_VARIANTS)
    ap.add_argument("--pgm1-posterior", default=FilterConfig().pgm1.posterior, choices=PGM1_POSTERIORS,
                    help="PGM-I posterior particles: transform (map each component's own) or resample")
    ap.add_argument("--seed", type=int, default=1, help="filter seed")
    ap.add_argument("--noise-seed", type=int, default=11, help="measurement noise seed")
    a = ap.parse_args()

    sc = build_scenario("nrho", seed=1)
    t = np.linspace(sc.observations[0].t_s, sc.observations[-1].t_s, a.observations)
    sensor = AzElModel(sc.site, sc.model)
    sig = 1.5 * ARCSEC_RAD
    z = sensor.predict(sc.truth_eci(t), t) + np.random.default_rng(a.noise_seed).standard_normal((len(t), 2)) * sig
    filt = Filter(FilterConfig(n_particles=a.particles, n_pgm2=a.n_pgm2, method=a.method,
                               pgm1=PGM1Config(variant=a.pgm1_variant, posterior=a.pgm1_posterior)), sensor)
    st, rng, t0 = filt.initial_state(), np.random.default_rng(a.seed), time.perf_counter()
    print(f"{a.observations} observations, one every {np.diff(t).mean():.0f} s; {a.method} ({a.pgm1_posterior}), "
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
