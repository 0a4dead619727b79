#!/usr/bin/env python3
"""Per-update honesty of one experiment run: NEES, truth HPD, sigma / CRLB and generalized eigenvalues.

Runs :func:`hpgm_ros.analysis.experiment.run_experiment` (the ``experiment`` command's runner) and
prints, per update, the stage, the mixture size, whether the refinement replaced the posterior, the
truth's NEES and HPD level, the range of the reported sigma / CRLB over the six ECI axes and the
range of the generalized eigenvalues of the reported (moment-matched) covariance in the CRLB's
metric (eigenvalues of ``L^-1 P L^-T``, ``B = L L^T`` the CRLB covariance of the observations so
far: < 1 means narrower than the bound along some direction), and the refinement's reason.

To see the covariances the run wraps ``Filter.update`` and the CRLB call of the experiment module
(measurement only: the filter's numbers are those of ``experiment``).  ``--override`` passes
``config_overrides`` (JSON, e.g. ``'{"pgm1": {"max_linearization_error": Infinity}}'`` for the
previous default's PGM-I, ``'{"pgm2": {"prior_components": 6}}'`` for its PGM-II prior).

Usage::

    nice -n 10 .venv/bin/python scripts/honest_probe.py --scenario nrho --seed 1 \\
        --epoch 2027-01-21T22:00:00Z --frames iers --dynamics ephemeris --angles radec --json out.json
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hpgm_ros.analysis import experiment as E
from hpgm_ros.filters import hpgm as H


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="nrho")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--epoch", default=None, help="UTC epoch (real sky)")
    ap.add_argument("--frames", default="paper")
    ap.add_argument("--dynamics", default="cr3bp")
    ap.add_argument("--angles", default="azel")
    ap.add_argument("--method", default="hpgm-refine")
    ap.add_argument("--max-observations", type=int, default=None)
    ap.add_argument("--override", default="{}", help="config_overrides as JSON")
    ap.add_argument("--json", default=None, help="write the per-update rows to this file")
    a = ap.parse_args()

    covs: dict[float, np.ndarray] = {}
    real_update, real_crlb, captured = H.Filter.update, E.crlb_along_truth, {}

    def update(self, state, obs, rng, *args, **kw):
        new, info = real_update(self, state, obs, rng, *args, **kw)
        if new.mixture is not None:
            covs[float(info.t_s)] = new.mixture.moment_match()[1]
        return new, info

    def crlb(*args, **kw):
        captured["r"] = real_crlb(*args, **kw)
        return captured["r"]

    H.Filter.update, E.crlb_along_truth = update, crlb
    kw = dict(frames=a.frames, dynamics=a.dynamics, angles=a.angles)
    if a.epoch:
        kw["epoch_utc"] = a.epoch
    t0 = time.perf_counter()
    res = E.run_experiment(a.scenario, method=a.method, particles=a.particles, seed=a.seed,
                           max_observations=a.max_observations, config_overrides=json.loads(a.override), **kw)
    wall = time.perf_counter() - t0
    cr = captured["r"]
    index = {float(t): i for i, t in enumerate(cr["t_s"])}
    rows = []
    for s in res["steps"]:
        P, B = covs.get(float(s["t_s"])), cr["cov_inertial"][index[float(s["t_s"])]]
        row = dict(index=s["index"], stage=s["stage"], n_components=s["n_components"], refined=s["refined"],
                   refine_reason=s["refine_reason"], nees=s["nees"], truth_hpd=s["truth_hpd"],
                   runtime_s=s["runtime_s"], ratio=None, geneig=None)
        if P is not None and s["std_inertial"] is not None:
            Li = np.linalg.inv(np.linalg.cholesky(B))
            g = np.linalg.eigvalsh(Li @ P @ Li.T)
            r = np.array(s["std_inertial"]) / np.array(s["crlb_std_inertial"])
            row.update(ratio=[float(r.min()), float(r.max())], geneig=[float(g.min()), float(g.max())])
        rows.append(row)
    print(f"{a.method} on {a.scenario}, seed {a.seed}, {a.particles} particles, {a.frames}/{a.dynamics}/{a.angles}, "
          f"override {a.override}: wall {wall:.1f} s, filter {sum(r['runtime_s'] for r in rows):.1f} s")
    print("  k stage   K ref      NEES       HPD  sigma/CRLB min..max  geneig min..max  refine_reason")

    def f(v, fmt):
        return "      -" if v is None else format(v, fmt)
    for r in rows:
        lo, hi = r["ratio"] or (None, None)
        glo, ghi = r["geneig"] or (None, None)
        print(f"{r['index']:3d} {r['stage']:5s} {r['n_components']:3d} {str(r['refined'])[:1]:3s} {f(r['nees'], '9.2f')} "
              f"{f(r['truth_hpd'], '9.5f')}  {f(lo, '7.3f')}..{f(hi, '7.3f')}  {f(glo, '7.3f')}..{f(ghi, '9.2f')}  "
              f"{r['refine_reason'][:40]}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(dict(args=vars(a), wall_s=wall, rows=rows, final=res["final"]), fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
