#!/usr/bin/env python3
"""Multi-target study: the multi-object scenario over seeds, one JSON line per run.

    nice -n 10 python scripts/multi_target_study.py --particles 5000 --clutter-rate 1 --seeds 1-10 [--method M] [--out F]

Each run is :func:`hpgm_ros.analysis.multi_experiment.run_multi_experiment` with the
single-target reference (each object's own labelled detections through the same filter);
the summary printed at the end is the README table ("Many objects, several sites"): objects
confirmed, swaps, confirmed false tracks, final consistency, median time to confirm, the
median ratio of the tracker's final position sigma (RSS of E, N, U) to the reference's, and
the run times.  Each row also holds every final track's (label, confirmed at update, detections
taken, std_enu, consistent, NEES, truth HPD).  Acceptance (hpgm-refine, 20,000 particles, seeds
1-10, clutter 0 and 1): README.md.
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time

from hpgm_ros.analysis.multi_experiment import run_multi_experiment
from hpgm_ros.filters.hpgm import METHODS
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig
from hpgm_ros.tracking.tracks import TrackManagerConfig


def _seeds(text: str) -> list[int]:
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out.extend(range(int(a), int(b or a) + 1))
    return out


def _rss(v) -> float:
    return math.sqrt(sum(x * x for x in v[:3]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=5000)
    ap.add_argument("--method", choices=METHODS, default="hpgm-refine",
                    help="filter method of every track and of the single-target reference (default hpgm-refine)")
    ap.add_argument("--clutter-rate", type=float, default=0.0)
    ap.add_argument("--seeds", type=_seeds, default=_seeds("1-10"))
    ap.add_argument("--out", help="also write every run's JSON lines to this file")
    ap.add_argument("--new-site-inflation", type=float, default=TrackManagerConfig().new_site_inflation,
                    help="TrackManagerConfig.new_site_inflation (default %(default)g; 1 = off)")
    ap.add_argument("--n-pgm2", type=int, default=None, help="PGM-II updates per track (default the filter's)")
    ap.add_argument("--gaussian", choices=("on", "off"), default="off",
                    help="the Gaussian mode of every track (hpgm_ros/tracking/gaussian_mode.py; the reference runs "
                         "never use it; default off, the multi-target run's default)")
    ap.add_argument("--no-reference", action="store_true",
                    help="skip the single-target reference runs (false-track counts only)")
    args = ap.parse_args()
    rows = []
    for seed in args.seeds:
        cpu0 = time.process_time()
        r = run_multi_experiment(args.particles, seed, args.clutter_rate, method=args.method, metric_samples=5000,
                                 manager_config=TrackManagerConfig(new_site_inflation=args.new_site_inflation),
                                 config_overrides={"n_pgm2": args.n_pgm2} if args.n_pgm2 else None,
                                 single_target_reference=not args.no_reference,
                                 gaussian=GaussianModeConfig() if args.gaussian == "on" else None)
        row = {"seed": seed, "tracks": [(t["truth_label"], t["confirmed_at_update"], t["n_associated"],
                                         (t["final"] or {}).get("std_enu"), (t["final"] or {}).get("consistent"),
                                         (t["final"] or {}).get("nees"), (t["final"] or {}).get("truth_hpd"))
                                        for t in r["tracks"]],
               "single": {k: (v or {}).get("std_enu") for k, v in (r["single_target"] or {}).items()},
               "paired": {k: ((v or {}).get("paired") or {}).get("std_enu") for k, v in (r["single_target"] or {}).items()},
               "paired_identical": {k: ((v or {}).get("paired") or {}).get("identical_to_track")
                                    for k, v in (r["single_target"] or {}).items()},
               "single_consistent": {k: (v or {}).get("consistent") for k, v in (r["single_target"] or {}).items()},
               "false_tracks": r["false_tracks"], "swaps": r["swaps"], "missed": r["missed_objects"],
               "time_to_confirm_s": r["time_to_confirm_s"], "runtime_s": r["total_runtime_s"],
               "cpu_s": time.process_time() - cpu0, "tracker_cpu_s": r["tracker_cpu_s"],
               "gaussian_updates": r["n_gaussian_updates"],
               "max_batch_s": max(s["runtime_s"] for s in r["steps"])}
        rows.append(row)
        print(json.dumps(row), flush=True)
        if args.out:
            with open(args.out, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(row) + "\n")
    n = len(rows)
    print(f"\n{n} runs, {args.method}, {args.particles} particles per track, clutter rate {args.clutter_rate:g}")
    for lab in ("nrho", "butterfly", "l2"):
        mine = {r["seed"]: t for r in rows for t in r["tracks"] if t[0] == lab}
        ratios = [_rss(mine[r["seed"]][3]) / _rss(r["single"][lab]) for r in rows
                  if r["seed"] in mine and mine[r["seed"]][3] and r["single"].get(lab)]
        pr = [_rss(mine[r["seed"]][3]) / _rss(r["paired"][lab]) for r in rows
              if r["seed"] in mine and mine[r["seed"]][3] and (r.get("paired") or {}).get(lab)]
        ttc = [r["time_to_confirm_s"][lab] for r in rows if r["time_to_confirm_s"][lab] is not None]
        print(f"  {lab:<9} matched at the end {len(mine)}/{n}, consistent {sum(bool(t[4]) for t in mine.values())}, "
              f"sigma ratio to the reference median {statistics.median(ratios) if ratios else float('nan'):.2f} "
              f"(range {min(ratios, default=float('nan')):.2f}-{max(ratios, default=float('nan')):.2f}), to the paired "
              f"reference {min(pr, default=float('nan')):.2f}-{max(pr, default=float('nan')):.2f}, "
              f"time to confirm median {statistics.median(ttc) / 60 if ttc else float('nan'):.0f} min")
    print(f"  false tracks per seed {[r['false_tracks'] for r in rows]}, swaps {[r['swaps'] for r in rows]}, "
          f"missed objects {sum(len(r['missed']) for r in rows)}")
    print(f"  Gaussian-mode updates per seed {[r['gaussian_updates'] for r in rows]}, tracker CPU per seed "
          f"{[round(r['tracker_cpu_s'], 1) for r in rows]} s (with the references and scoring "
          f"{[round(r['cpu_s']) for r in rows]} s)")
    print(f"  run time median {statistics.median(r['runtime_s'] for r in rows):.0f} s, "
          f"max {max(r['runtime_s'] for r in rows):.0f} s, slowest batch {max(r['max_batch_s'] for r in rows):.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
