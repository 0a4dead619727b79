#!/usr/bin/env python3
"""The docs/RESULTS.md per-update consistency tables of `study` directories.

    python scripts/per_update_table.py DIR [DIR ...] [--particles N] [--max-seed K] [--details] [--stats]

Each DIR is a `python -m hpgm_ros study --out DIR ...` directory (its runs/*.json; nothing is
recomputed).  Per group (scenario, sky, method, particles): the runs; the fraction of (run, update)
pairs whose truth HPD level exceeds 0.999 and the runs with any (seed: updates); the smallest ratio
of the reported covariance to the batch posterior (`cov_ratio_to_batch_min`, the smallest
generalized eigenvalue: every direction) over the updates whose posterior is one Gaussian, as its
distribution over runs (min, 5th percentile, median) and the runs below 0.8 (seed: update, ratio);
the final sigma/CRLB per site-ENU axis (median over runs and axes, and the worst run and axis);
the final consistent count; the median run time (wall).  ``--details`` lists every failing update
(HPD > 0.999, or ratio < 0.8 at a one-Gaussian update) with its stage, components, NEES, whether
the refit ran and why not, and the monitor's verdict.  ``--stats`` prints a second table per group: the fraction of pairs with HPD
> 0.999 with its exact binomial (Clopper-Pearson) 95 % interval, the runs whose smallest one-Gaussian
cov/batch is below 0.8 by the kind of update where it is (refined / PGM-I not refined / PGM-II), the
monitor's alarms (updates whose status is not ``ok``, of the updates it tested: ``window_n`` > 0) and
the runs with any, and the median and worst final sigma/CRLB over the runs' worst axes.
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np
from scipy.stats import beta

SKY = ("epoch_utc", "frames", "dynamics", "truth_dynamics", "angles")
GATE, RATIO = 0.999, 0.8


def _group_name(key) -> str:
    sc, m, n, sky = key
    d = dict(sky)
    if not d:
        return f"{sc} (paper sky) | {n}"
    return (f"{sc} ({d.get('frames', 'paper')} {d.get('angles', 'azel')}, {d.get('dynamics', 'cr3bp')}, "
            f"{d.get('epoch_utc')}) | {n}")


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial interval of a proportion k/n (Clopper and Pearson 1934)."""
    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _kind(s: dict) -> str:
    if s.get("refined"):
        return "refined"
    return f"{s.get('stage')} not refined"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--particles", type=int, default=None)
    ap.add_argument("--max-seed", type=int, default=None)
    ap.add_argument("--details", action="store_true")
    ap.add_argument("--stats", action="store_true")
    args = ap.parse_args()
    by: dict[tuple, list[dict]] = {}
    for d in args.dirs:
        for f in sorted(glob.glob(os.path.join(d, "runs", "*.json"))):
            with open(f, encoding="utf-8") as fh:
                r = json.load(fh)
            if args.max_seed is not None and r["seed"] > args.max_seed:
                continue
            if args.particles is not None and r["particles"] != args.particles:
                continue
            sky = tuple((k, r["run"][k]) for k in SKY if k in r.get("run", {}))
            by.setdefault((r["scenario"], r["method"], r["particles"], sky), []).append(r)
    print("| group | N | runs (obs) | pairs HPD > 0.999 | runs with any (seed: updates) | min cov/batch: min, p5, median "
          "| runs < 0.8 (seed: update ratio) | final sigma/CRLB median, worst (seed) | consistent | median wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    details, stats = [], []
    for key in sorted(by, key=lambda k: (k[0], repr(k[3]), k[2])):
        runs = sorted(by[key], key=lambda r: r["seed"])
        pairs = bad = 0
        any_bad, low, mins, ratios, worst = [], [], [], [], (0.0, None)
        n_cons = 0
        low_kinds: dict[str, int] = {}
        n_mon = n_alarm = 0
        alarm_runs, worst_axis = [], []
        for r in runs:
            for s in r["steps"]:
                mon = s.get("monitor") or {}
                if (mon.get("window_n") or 0) > 0:
                    n_mon += 1
                    if mon.get("status") not in (None, "ok"):
                        n_alarm += 1
                        if not alarm_runs or alarm_runs[-1][0] != r["seed"]:
                            alarm_runs.append((r["seed"], s["index"], mon.get("status")))
            steps = [s for s in r["steps"] if s.get("truth_hpd") is not None]
            pairs += len(steps)
            ups = [s["index"] for s in steps if s["truth_hpd"] > GATE]
            bad += len(ups)
            if ups:
                any_bad.append(f"{r['seed']}: {','.join(map(str, ups))}")
            g = [(s["cov_ratio_to_batch_min"], s["index"]) for s in r["steps"]
                 if s.get("n_components") == 1 and s.get("cov_ratio_to_batch_min") is not None]
            if g:
                v, i = min(g)
                mins.append(v)
                if v < RATIO:
                    low.append(f"{r['seed']}: {i} {v:.2f}")
                    k = _kind(next(s for s in r["steps"] if s["index"] == i))
                    low_kinds[k] = low_kinds.get(k, 0) + 1
            for s in r["steps"]:
                is_low = (s.get("n_components") == 1 and s.get("cov_ratio_to_batch_min") is not None
                          and s["cov_ratio_to_batch_min"] < RATIO)
                if (s.get("truth_hpd") is not None and s["truth_hpd"] > GATE) or is_low:
                    details.append((_group_name(key), r["seed"], s))
            f = r["final"]
            if f and f.get("std_enu") and f.get("crlb_std_enu"):
                q = np.asarray(f["std_enu"], float) / np.asarray(f["crlb_std_enu"], float)
                ratios.append(q)
                worst_axis.append(float(q.max()))
                if q.max() > worst[0]:
                    worst = (float(q.max()), r["seed"])
            n_cons += bool(f and f.get("consistent")) and r["failed_at_step"] is None
        mins_a = np.array(mins) if mins else None
        med = f"{np.median(np.concatenate(ratios)):.3f}, {worst[0]:.3f} ({worst[1]})" if ratios else "-"
        nobs = sorted({r["n_observations"] for r in runs})
        mstr = (f"{mins_a.min():.3f}, {np.percentile(mins_a, 5):.3f}, {np.median(mins_a):.3f}" if mins_a is not None
                else "-")
        wall = np.median([r["total_runtime_s"] for r in runs])
        print(f"| {_group_name(key)} | {len(runs)} ({'/'.join(map(str, nobs))}) | {bad} of {pairs} = "
              f"{bad / pairs if pairs else float('nan'):.4f} | {'; '.join(any_bad) or 'none'} | {mstr} | "
              f"{'; '.join(low) or 'none'} | {med} | {n_cons}/{len(runs)} | {wall:.0f} |")
        if pairs:
            lo, hi = clopper_pearson(bad, pairs)
            w = np.array(worst_axis) if worst_axis else None
            stats.append(
                f"| {_group_name(key)} | {len(runs)} | {bad}/{pairs} = {100 * bad / pairs:.2f} % "
                f"[{100 * lo:.2f}, {100 * hi:.2f}] | {len(any_bad)} | "
                f"{len(low)} ({', '.join(f'{k} {v}' for k, v in sorted(low_kinds.items())) or '-'}) | "
                f"{n_alarm}/{n_mon} = {100 * n_alarm / max(n_mon, 1):.2f} % | "
                f"{'; '.join(f'{sd}: {i} {st}' for sd, i, st in alarm_runs) or 'none'} | "
                + (f"{np.median(w):.3f}, {w.max():.3f} |" if w is not None else "- |"))
    if args.stats:
        print("\n| group | N | runs | pairs HPD > 0.999 [95 % CI] | runs with any | runs cov/batch < 0.8 (where) "
              "| monitor alarms / tested updates | alarmed runs (seed: first update status) "
              "| final sigma/CRLB worst axis: median, max |")
        print("|---|---|---|---|---|---|---|---|---|")
        print("\n".join(stats))
    if args.details:
        print("\n| group | seed | update | stage | K | HPD | NEES | cov/batch | refined (reason) | monitor (p) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for name, seed, s in details:
            mon = s.get("monitor") or {}
            p = mon.get("p_value")
            ref = "yes" if s.get("refined") else f"no ({s.get('refine_reason') or '-'})"
            cr = s.get("cov_ratio_to_batch_min")
            print(f"| {name.split(' | ')[0]} | {seed} | {s['index']} | {s['stage']} | {s['n_components']} | "
                  f"{s['truth_hpd']:.4f} | {s['nees']:.1f} | {'-' if cr is None else f'{cr:.3f}'} | {ref} | "
                  f"{mon.get('status')} ({'-' if p is None else f'{p:.2g}'}) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
