#!/usr/bin/env python3
"""CPU time per update of one ``experiment`` run, split into PGM-II and the refinement's parts.

Wraps :func:`hpgm_ros.filters.refine.fit_history`, ``_resolve_undecided``, ``_gaussian_fits`` and
:func:`~hpgm_ros.filters.refine.history_residuals` (counting only: the filter's numbers are those
of ``experiment``) and prints, per update, the CPU time (``time.process_time``) of the update, of
PGM-II and of the refit, the fits as (starts, LM iterations, converged, accepted, observations),
the time in the undecided-start extension and the number of (start x observation) residual
evaluations; then the steps and the final sigma / CRLB.  Measurement of docs/RESULTS.md ("Fix 4")::

    nice -n 10 .venv/bin/python scripts/refit_cost_by_update.py --scenario l2 --seed 1 --particles 5000
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hpgm_ros.analysis import experiment as E
from hpgm_ros.filters import hpgm as H
from hpgm_ros.filters import refine as R
from hpgm_ros.filters import stages as ST


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="l2")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--override", default="{}", help="config_overrides as JSON")
    a = ap.parse_args()
    cur: dict[str, list] = {}

    def wrap(mod, name, key, describe=None):
        f = getattr(mod, name)

        def g(*args, **kw):
            c0 = time.process_time()
            out = f(*args, **kw)
            rec = cur.setdefault(key, [0, 0.0, []])
            rec[0] += 1
            rec[1] += time.process_time() - c0
            if describe is not None:
                rec[2].append(describe(args, out))
            return out
        setattr(mod, name, g)

    wrap(R, "fit_history", "fit", lambda x, o: (np.atleast_2d(x[0]).shape[0], o.iterations, int(o.converged.sum()),
                                                 int(o.accepted.sum()), len(x[2])))
    wrap(R, "_resolve_undecided", "undecided")
    wrap(R, "history_residuals", "hres", lambda x, o: np.atleast_2d(x[0]).shape[0] * len(x[2]))
    wrap(ST, "refine_mixture", "refine")
    wrap(ST, "pgm2_update", "pgm2")
    real_update = H.Filter.update

    def update(self, state, obs, rng, *args, **kw):
        cur.clear()
        c0 = time.process_time()
        new, info = real_update(self, state, obs, rng, *args, **kw)
        dt = time.process_time() - c0
        t = lambda k: cur.get(k, [0, 0.0, []])[1]  # noqa: E731
        print(f"update {info.index} {info.stage} refined={info.refined} cpu {dt:.1f} s | pgm2 {t('pgm2'):.1f} s | "
              f"refit {t('refine'):.1f} s, fits {cur.get('fit', [0, 0, []])[2]}, undecided extension "
              f"{t('undecided'):.1f} s, residual rows {sum(cur.get('hres', [0, 0, []])[2])} | {info.refine_reason[:70]}",
              flush=True)
        return new, info

    H.Filter.update = update
    c0 = time.process_time()
    res = E.run_experiment(a.scenario, method="hpgm-refine", particles=a.particles, seed=a.seed,
                           metric_samples=a.particles, config_overrides=json.loads(a.override))
    print(f"total CPU {time.process_time() - c0:.1f} s")
    for s in res["steps"]:
        print(s["index"], s["stage"], s["n_components"], s["refined"], "NEES", s["nees"], "HPD", s["truth_hpd"],
              "cov/batch", s["cov_ratio_to_batch_min"])
    fin = res["final"]
    print("final sigma/CRLB", [round(x / y, 3) for x, y in zip(fin["std_inertial"], fin["crlb_std_inertial"], strict=True)])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
