#!/usr/bin/env python3
"""The docs/RESULTS.md seed table of a `study` directory: per scenario, sigma/CRLB at the final epoch.

    python scripts/study_table.py DIR [--max-seed K]

DIR is a `python -m hpgm_ros study --out DIR ...` directory (its runs/*.json).  Per scenario and
method: the seeds, the median sigma/CRLB per site-ENU axis (position, velocity), the range of the ratio over
runs and axes (and its seed), the medians of sigma and of the CRLB, the Earth-fixed topocentric ratio (the paper's
Table 2 frame), how many runs end truth-consistent (NEES <= 22.46 and HPD <= 0.999, no failure) and
refined, the fraction of (run, update) pairs whose truth HPD level exceeds 0.999 and the smallest
ratio of the reported covariance to the batch posterior over all updates (generalised eigenvalue,
`cov_ratio_to_batch_min` of the steps: only in runs made since that key exists), and the median run
time.  It only reads the run files (nothing is recomputed).
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np

from hpgm_ros.analysis.study import per_update_consistency


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir")
    ap.add_argument("--max-seed", type=int, default=None)
    args = ap.parse_args()
    by: dict[tuple[str, str, int], list[dict]] = {}
    for f in sorted(glob.glob(os.path.join(args.dir, "runs", "*.json"))):
        with open(f, encoding="utf-8") as fh:
            r = json.load(fh)
        if args.max_seed is None or r["seed"] <= args.max_seed:
            by.setdefault((r["scenario"], r["method"], r["particles"]), []).append(r)
    print("| scenario | method | seeds | median sigma/CRLB E, N, U | vE, vN, vU | range over runs and axes (worst seed) "
          "| median sigma E, N, U (km); vE, vN, vU (m/s) | median CRLB E, N, U (km); vE, vN, vU (m/s) "
          "| Earth-fixed: median sigma/CRLB, worst axis | truth consistent | refined at the end "
          "| updates with HPD > 0.999 | min cov/batch | median run time |")
    print("|---" * 14 + "|")
    for (sc, method, n), runs in sorted(by.items()):
        runs.sort(key=lambda r: r["seed"])
        ok = [r for r in runs if r["failed_at_step"] is None and r["final"] and r["final"]["std_enu"]]
        fin = [r["final"] for r in ok]
        rat = np.array([np.divide(f["std_enu"], f["crlb_std_enu"]) for f in fin])
        ratf = np.array([np.divide(f["std_enu_fixed"], f["crlb_std_enu_fixed"]) for f in fin])
        sig, crl = np.median([f["std_enu"] for f in fin], 0), np.median([f["crlb_std_enu"] for f in fin], 0)
        med = np.median(rat, 0)
        worst = int(np.argmax(rat.max(axis=1)))
        cons = [r for r in ok if r["final"]["consistent"]]
        bad = [r["seed"] for r in runs if r not in cons]
        refined = [r for r in ok if r["final"].get("refined")]
        unref = [r["seed"] for r in ok if r not in refined]
        per = [per_update_consistency(r.get("steps") or []) for r in runs]
        n_hpd = sum(p["n_updates_with_hpd"] for p in per)
        frac = f"{sum(p['n_updates_hpd_above_0999'] for p in per) / n_hpd:.3f} of {n_hpd}" if n_hpd else "-"
        ratios = [p["min_cov_ratio_to_batch"] for p in per if p["min_cov_ratio_to_batch"] is not None]
        cov = f"{min(ratios):.3f}" if ratios else "-"
        print(f"| {sc} | {method} | {len(runs)} ({runs[0]['seed']}-{runs[-1]['seed']}) "
              f"| {med[0]:.3f}, {med[1]:.3f}, {med[2]:.3f} | {med[3]:.3f}, {med[4]:.3f}, {med[5]:.3f} "
              f"| {rat.min():.4f}-{rat.max():.4f} (seed {ok[worst]['seed']}) "
              f"| {sig[0]:.4g}, {sig[1]:.4g}, {sig[2]:.4g}; {1e3 * sig[3]:.3g}, {1e3 * sig[4]:.3g}, {1e3 * sig[5]:.3g} "
              f"| {crl[0]:.4g}, {crl[1]:.4g}, {crl[2]:.4g}; {1e3 * crl[3]:.3g}, {1e3 * crl[4]:.3g}, {1e3 * crl[5]:.3g} "
              f"| {np.median(ratf, 0).max():.3f} "
              f"| {len(cons)}/{len(runs)}{' (not: seeds ' + ', '.join(map(str, bad)) + ')' if bad else ''} "
              f"| {len(refined)}/{len(runs)}{' (not: seeds ' + ', '.join(map(str, unref)) + ')' if unref else ''} "
              f"| {frac} | {cov} | {np.median([r['total_runtime_s'] for r in runs]):.0f} s |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
