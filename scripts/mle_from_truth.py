#!/usr/bin/env python3
"""The maximum-likelihood estimate a scenario's observations allow, found from the truth.

    python scripts/mle_from_truth.py l2 7,9 [--from-update 6]

For each seed and each update k from ``--from-update`` on: Levenberg-Marquardt over observations
1..k (filters/refine.fit_history, CR3BP, rtol 1e-10 / atol 1e-12) started *at the truth*, and the
NEES of the truth under that fit's Laplace Gaussian N(x*, (J^T J)^-1).  No filter is involved, so
it tells a filter's inconsistency apart from the data's: where this NEES is above 22.46, an
efficient estimator (one at the Cramer-Rao bound) is inconsistent too on that seed.  Prints
``seed [(k, NEES of the truth, chi2 at x*, chi2 at the truth, 2k), ...]``.
"""
from __future__ import annotations

import argparse

import numpy as np

from hpgm_ros.filters.refine import RefineConfig, fit_history, history_residuals
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

TOL = dict(rtol=1e-10, atol=1e-12)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=("nrho", "l2", "butterfly"))
    ap.add_argument("seeds", help="comma-separated seeds")
    ap.add_argument("--from-update", type=int, default=6)
    args = ap.parse_args()
    for seed in map(int, args.seeds.split(",")):
        sc = build_scenario(args.scenario, seed=seed)
        obs = list(sc.observations)
        t = np.array([o.t_s for o in obs])
        truth = sc.truth_eci(t)
        sensor = AzElModel(sc.site, sc.model)
        rows = []
        for k in range(max(4, args.from_update), len(obs) + 1):
            fit = fit_history(truth[k - 1][None], t[k - 1], obs[:k], sensor, RefineConfig(max_iterations=50), **TOL)
            e = fit.means[0] - truth[k - 1]
            r, _, _ = history_residuals(truth[k - 1][None], t[k - 1], obs[:k], sensor, jacobian=False, **TOL)
            rows.append((k, round(float(e @ np.linalg.solve(fit.covs[0], e)), 2), round(float(fit.chi2[0]), 1),
                         round(float(r[0] @ r[0]), 1), 2 * k))
        print(seed, rows, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
