#!/usr/bin/env python3
"""Load study of the catalog: objects x sites x cadence x particles -> CPU per minute of data, latency, keeps up.

    nice -n 10 python scripts/catalog_load_study.py --objects 10,30 --sites 3 --cadence-s 60 \\
        --particles 2000 --minutes 15 [--jobs W] [--gaussian on|off] [--out F.jsonl]

Every cell of the grid is one :func:`hpgm_ros.analysis.catalog_load.run_catalog_load` (what
``python -m hpgm_ros bench catalog`` runs; docs/BENCHMARKS.md, "Catalog"): N objects seen from S
sites every C s for M minutes, P particles per track, the catalog started empty.  One JSON line
per cell (the ``bench catalog`` keys plus ``details``: per-observation CPU of the steady state,
Gaussian-mode updates, batch maxima, the load average before and after), then a table:
CPU and wall per minute of data (steady state), latency p50 / p99, keeps up (wall per minute of
data <= 60 s), confirmed and consistent tracks, the sigma ratio to single-target runs, and the
steady-state CPU per observation, from which the objects x sites one core could carry at this
cadence follow (60 s / (S x 60 / C x CPU per observation), the association's growth with N aside).
"""
from __future__ import annotations

import argparse
import json
import math

from hpgm_ros.analysis.catalog_load import run_catalog_load
from hpgm_ros.filters.hpgm import METHODS
from hpgm_ros.threads import limit_threads
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",")]


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=_ints, default=[10])
    ap.add_argument("--sites", type=_ints, default=[3])
    ap.add_argument("--cadence-s", type=_floats, default=[60.0])
    ap.add_argument("--particles", type=_ints, default=[2000])
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--warmup-min", type=float, default=None)
    ap.add_argument("--method", choices=METHODS, default="hpgm-refine")
    ap.add_argument("--gaussian", choices=("on", "off"), default="on")
    ap.add_argument("--reference-objects", type=int, default=5)
    ap.add_argument("--jobs", type=int, default=0, help="0: in this process; W: a local Dask cluster of W processes")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", help="append every cell's JSON line to this file")
    args = ap.parse_args()
    limit_threads(1)
    executor = None
    if args.jobs:
        from hpgm_ros.commands.catalog_dask import DaskExecutor
        executor = DaskExecutor(args.jobs)
    rows = []
    try:
        for n in args.objects:
            for s in args.sites:
                for c in args.cadence_s:
                    for p in args.particles:
                        doc = run_catalog_load(n, s, c, args.minutes, particles=p, method=args.method, seed=args.seed,
                                               executor=executor, warmup_min=args.warmup_min,
                                               gaussian=GaussianModeConfig(enabled=args.gaussian == "on"),
                                               reference_objects=args.reference_objects)
                        rows.append(doc)
                        line = json.dumps(doc)
                        print(line, flush=True)
                        if args.out:
                            with open(args.out, "a", encoding="utf-8") as fh:
                                fh.write(line + "\n")
    finally:
        if executor is not None:
            executor.close()
    print(f"\n{args.method}, Gaussian mode {args.gaussian}, {args.minutes:g} min of data, workers "
          f"{rows[0]['workers'] if rows else '-'}")
    print(f"{'objects':>8}{'sites':>6}{'cad s':>7}{'ptcl':>7}{'cpu/min':>9}{'wall/min':>9}{'p50 s':>8}{'p99 s':>8}"
          f"{'keeps':>6}{'conf':>6}{'cons':>6}{'ratio':>7}{'ms/obs':>8}{'obj x site / core':>18}")
    for r in rows:
        d = r["details"]
        per_obs = d["cpu_per_observation_steady_s"]
        cap = 60.0 / (60.0 / r["cadence_s"] * per_obs) if per_obs > 0 else math.inf
        print(f"{r['objects']:>8}{r['sites']:>6}{r['cadence_s']:>7g}{r['particles']:>7}{r['cpu_s_per_min']:>9.1f}"
              f"{r['wall_s_per_min']:>9.1f}{r['latency_p50_s']:>8.2f}{r['latency_p99_s']:>8.2f}"
              f"{'yes' if r['keeps_up'] else 'NO':>6}{r['confirmed_tracks']:>6}{r['consistent_tracks']:>6}"
              f"{r['sigma_ratio_to_single_median']:>7.3f}{per_obs * 1e3:>8.1f}{cap:>18.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
