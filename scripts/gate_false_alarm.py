#!/usr/bin/env python3
"""False-alarm rate of the innovation gate on true observations (docs/NODES.md, "Validation, gating and custody").

Runs the offline experiment runner (:func:`hpgm_ros.analysis.experiment.run_experiment`) with the gate
off, so every PGM-I update records its innovation d2 (``gate_d2``) without being refused, and
counts the true observations a gate of probability p would have refused.

    OMP_NUM_THREADS=1 .venv/bin/python scripts/gate_false_alarm.py --scenario nrho --seeds 1-10

Prints one line per (scenario, p) and, with ``--json FILE``, the d2 of every step.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from hpgm_ros.analysis.experiment import run_experiment
from hpgm_ros.filters.gating import gate_threshold


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", nargs="+", default=["nrho"], choices=["nrho", "l2", "butterfly"])
    ap.add_argument("--seeds", type=_seeds, default=_seeds("1-10"), help="e.g. 1-10 or 1,3,5")
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--components", type=int, default=None,
                    help="prior mixture components (default: FilterConfig's 6; config/l2.yaml and butterfly.yaml use 20)")
    ap.add_argument("--probabilities", type=float, nargs="+", default=[0.99, 0.999, 0.9999, 0.99999])
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    record = {}
    for sc in a.scenario:
        d2, failed = [], []
        for seed in a.seeds:
            over = {"n_components": a.components} if a.components else None
            r = run_experiment(sc, "hpgm", a.particles, seed, config_overrides=over, metric_samples=1000)
            vals = [s["gate_d2"] for s in r["steps"] if s["gate_d2"] is not None]
            d2 += vals
            record[f"{sc}/{seed}"] = vals
            if r["failed_at_step"] is not None:
                failed.append((seed, r["failed_at_step"], r["error"]))
            print(f"{sc} seed {seed}: {len(vals)} gated-stage updates, max d2 {max(vals, default=float('nan')):.3g}",
                  file=sys.stderr)
        d2 = np.asarray(d2)
        for p in a.probabilities:
            thr = gate_threshold(p)
            n = int(np.count_nonzero(d2 > thr))
            print(f"{sc}: p = {p} (d2 > {thr:.2f}): {n} of {d2.size} true observations would be refused "
                  f"({n / max(d2.size, 1):.4f}; expected {1 - p:.1e}); seeds {a.seeds[0]}-{a.seeds[-1]}, "
                  f"{a.particles} particles, {a.components or 6} components; "
                  f"median d2 {np.median(d2):.3g} (chi2(2): 1.39), max {d2.max():.3g}"
                  + (f"; failed runs {failed}" if failed else ""))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(record, fh)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
