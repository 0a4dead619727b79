#!/usr/bin/env python3
"""The data's own tail: the linearised least-squares estimate's NEES from the truth, any sky.

    python scripts/ls_nees_from_truth.py nrho 7,9 [--updates 4-16] [--epoch E --frames iers
        --dynamics ephemeris --angles radec]

For each seed and each update k: the whitened residuals ``r`` of observations 1..k at the truth
and their Jacobian ``J`` with respect to the state at update k (filters/refine.history_residuals,
the filter's own dynamics and measurement models, its rtol/atol), and ``r^T J (J^T J)^-1 J^T r``:
the NEES of the truth under the Gauss-Newton estimate one step from the truth with covariance
``(J^T J)^-1`` (the measurement noise projected onto the state).  No filter runs, so where this is
above 22.46 (6 dof, p = 0.001) an efficient estimator at the Cramer-Rao bound is inconsistent too:
the seed's noise, not the filter.  Prints ``seed [(k, linearised NEES, chi2 at the truth, 2k), ...]``.
scripts/mle_from_truth.py does the full Levenberg-Marquardt fit (paper sky only).
"""
from __future__ import annotations

import argparse

import numpy as np

from hpgm_ros.analysis.experiment import ExperimentSpec, build_config
from hpgm_ros.filters.hpgm import Filter
from hpgm_ros.filters.refine import history_residuals
from hpgm_ros.scenarios.factory import build_models


def _updates(text: str | None, n: int) -> list[int]:
    if not text:
        return list(range(1, n + 1))
    lo, _, hi = text.partition("-")
    return [k for k in range(int(lo), int(hi or lo) + 1) if 1 <= k <= n]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=("nrho", "l2", "butterfly"))
    ap.add_argument("seeds", help="comma-separated seeds")
    ap.add_argument("--updates", default=None, help="A-B (default all; k < 3 gives fewer rows than 6)")
    ap.add_argument("--epoch", default=None)
    ap.add_argument("--frames", default="paper", choices=("paper", "iers"))
    ap.add_argument("--dynamics", default="cr3bp", choices=("cr3bp", "ephemeris"))
    ap.add_argument("--angles", default="azel", choices=("azel", "radec"))
    args = ap.parse_args()
    for seed in map(int, args.seeds.split(",")):
        spec = ExperimentSpec(args.scenario, "hpgm-refine", 2000, seed, epoch_utc=args.epoch, frames=args.frames,
                              dynamics=args.dynamics, angles=args.angles)
        sc = spec.build_scenario()
        obs = list(sc.observations)
        cfg = build_config(spec.method, spec.particles, (), None)
        chosen = build_models(frame_model=sc.model, site=sc.site, sigma_rad=float(obs[0].sigma_rad[0]),
                              angles=spec.angles, dynamics=spec.dynamics, force_model=spec.force_model,
                              amr_m2_per_kg=spec.amr_of(spec.force_model))
        filt = Filter(cfg, chosen.sensor, dynamics=chosen.dynamics)
        t = np.array([o.t_s for o in obs])
        truth = sc.truth_eci(t)
        rows = []
        for k in _updates(args.updates, len(obs)):
            r, J, ok = history_residuals(truth[k - 1][None], float(t[k - 1]), obs[:k], chosen.sensor,
                                         rtol=cfg.rtol, atol=cfg.atol, dynamics=filt.dynamics,
                                         model_for=filt.sensor_for)
            r0, J0 = r[0], J[0].reshape(-1, 6)
            # r^T J (J^T J)^-1 J^T r = |J dx|^2 with dx the least-squares step (QR of J, not the
            # normal equations, whose conditioning is J's squared)
            q, _ = np.linalg.qr(J0)
            nees = float(np.sum((q.T @ r0) ** 2)) if ok[0] else float("nan")
            rows.append((k, round(nees, 2), round(float(r0 @ r0), 1), 2 * k))
        print(seed, rows, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
