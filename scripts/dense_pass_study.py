#!/usr/bin/env python3
"""Per-update consistency of the NRHO first pass at a dense cadence, over many seeds.

The paper NRHO scenario (its truth, site, az/el model and 1.5 arcsec noise, seeded by ``--seed``)
with its first pass observed every ``--cadence`` s (:func:`hpgm_ros.sensors.telescope.
every_during_first_pass`, 60 s steps: 637 observations at 60 s), run by
:func:`hpgm_ros.analysis.experiment.run_experiment` (the same tracking session, filter defaults,
metrics and per-update records as ``experiment --json``; only the schedule differs). Per run it
writes ``RUN_DIR/seed_K.json``: the per-update rows that matter here (stage, components, the
truth's HPD level, NEES, ``cov_ratio_to_batch_min``, refit accepted/refused and why, the monitor's
verdict, sigma/CRLB per site-ENU axis) and the per-run figures of ``study --json``
(:func:`hpgm_ros.analysis.study.per_update_consistency`) plus the final sigma/CRLB per axis and
the run's CPU time. A finished seed's file is kept and not run again (``--force`` reruns it), so a
stopped study resumes. ``--summary F`` (also given alone, with no seed to run) aggregates every run
file of ``RUN_DIR``: the fraction of (seed, update) pairs whose truth HPD level exceeds 0.999 with
its Clopper-Pearson 95 % interval, per observation-count prefix too.

The truth's HPD level is exact for a one-Gaussian posterior (the chi-square(6) CDF of the NEES)
and a Monte Carlo estimate from ``--metric-samples`` draws otherwise; NEES is reported where the
posterior is one Gaussian (``nees_gaussian``; ``nees`` is the moment-matched one at every update).
``cov_ratio_to_batch_min`` is the smallest generalized eigenvalue of the reported covariance against
the CRLB of the observations so far (the batch posterior's large-sample limit, at the truth).

Measured 2026-12-24 (paper NRHO at 60 s, 2,000 particles, seeds 1-10 to 64 observations and seed
1 to 637): docs/RESULTS.md, "Dense pass at 60 s over ten seeds"; the summary is
docs/data/per_update/dense60_nrho_N2000_10.json.

Run serially under ``nice`` on a shared machine (one process, one BLAS thread, one propagator
thread)::

    nice -n 15 .venv/bin/python scripts/dense_pass_study.py --run-dir /tmp/dense60 --seeds 1-10 \\
        --max-observations 200 --particles 2000 --summary /tmp/dense60/summary.json
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

from hpgm_ros.fileio import read_text_capped, safe_write_text
from hpgm_ros.threads import limit_threads

HPD_GATE = 0.999
NEES_GATE = 22.46   # chi-square(6) 0.999 quantile
AXES = ("e", "n", "u", "ve", "vn", "vu")


def parse_seeds(text: str) -> list[int]:
    """``1-10,15`` -> [1, ..., 10, 15]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = (int(v) for v in part.split("-", 1))
            out.extend(range(lo, hi + 1))
        else:
            out.append(int(part))
    return list(dict.fromkeys(out))


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact two-sided binomial interval of a proportion k/n (Clopper and Pearson 1934)."""
    from scipy.stats import beta

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def _ratio(std, bound):
    if std is None or bound is None or None in std or None in bound:
        return None
    return [s / b if b else None for s, b in zip(std, bound, strict=True)]


def compact_step(s: dict) -> dict:
    """The per-update row kept in the run file (from one ``experiment --json`` step)."""
    mon = s.get("monitor") or {}
    one = s.get("n_components") == 1
    return {"index": s.get("index"), "t_s": s.get("t_s"), "stage": s.get("stage"),
            "n_components": s.get("n_components"), "n_eff_components": s.get("n_eff_components"),
            "truth_hpd": s.get("truth_hpd"), "nees": s.get("nees"), "nees_gaussian": s.get("nees") if one else None,
            "cov_ratio_to_batch_min": s.get("cov_ratio_to_batch_min"),
            "ratio_enu": _ratio(s.get("std_enu"), s.get("crlb_std_enu")),
            "refined": s.get("refined"), "refine_reason": s.get("refine_reason"),
            "refine_widening": s.get("refine_widening"), "refine_inflation": s.get("refine_inflation"),
            "kernel_h2": s.get("kernel_h2"), "cover_floor_factor": s.get("cover_floor_factor"),
            "floor_resampled_ess": s.get("floor_resampled_ess"),
            "gate_d2": s.get("gate_d2"),
            "gated": s.get("gated"), "runtime_s": s.get("runtime_s"),
            "monitor": {k: mon.get(k) for k in ("status", "statistic", "p_value", "innovation_d2", "q_km2_s3",
                                                 "action")}}


def component_diagnostic(snap: dict) -> dict:
    """Where the truth sits in the posterior mixture of one snapshot: each component's weight, the
    truth's squared Mahalanobis distance d2 to it, its largest position sigma (km) and the distance
    of its mean from the mixture mean in units of the moment-matched sigma along that offset; the
    moment-matched NEES for comparison."""
    import numpy as np

    w, m, c = (np.asarray(snap[k], float) for k in ("weights", "means", "covs"))
    x = np.asarray(snap["truth"], float)
    mu = w @ m
    d = m - mu
    P = np.einsum("k,kij->ij", w, c) + np.einsum("k,ki,kj->ij", w, d, d)
    d2 = [float((x - m[k]) @ np.linalg.solve(c[k], x - m[k])) for k in range(len(w))]
    sep = [float(np.sqrt(d[k] @ np.linalg.solve(P, d[k]))) for k in range(len(w))]
    return {"t_s": snap["t_s"], "weights": w.tolist(), "truth_d2": d2,
            "pos_sigma_max_km": [float(np.sqrt(np.linalg.eigvalsh(c[k][:3, :3])[-1])) for k in range(len(w))],
            "mean_offset_sigmas": sep, "nees_moment_matched": float((x - mu) @ np.linalg.solve(P, x - mu))}


def run_seed(seed: int, cadence_s: float, particles: int, method: str, max_obs: int | None,
             metric_samples: int, snapshot_steps: tuple[int, ...] = (), config_overrides: dict | None = None) -> dict:
    from hpgm_ros.analysis.experiment import run_experiment
    from hpgm_ros.analysis.study import per_update_consistency
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.telescope import every_during_first_pass

    c0, w0 = time.process_time(), time.perf_counter()
    sc = build_scenario("nrho", seed=seed, schedule=every_during_first_pass(cadence_s, step_s=60.0))
    doc = run_experiment("nrho", method, particles, seed, scenario=sc, max_observations=max_obs,
                         metric_samples=metric_samples, snapshot_steps=snapshot_steps, snapshot_particles=10,
                         snapshot_keep_particles=False, config_overrides=config_overrides or None)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    steps = doc["steps"]
    fin = doc.get("final") or {}
    alarms = [{"index": s["index"], "status": s["monitor"]["status"], "p_value": s["monitor"].get("p_value"),
               "action": s["monitor"].get("action")}
              for s in steps if isinstance(s.get("monitor"), dict) and s["monitor"].get("status", "ok") != "ok"]
    one_g = [s for s in steps if s.get("n_components") == 1 and s.get("nees") is not None]
    return {"seed": seed, "scenario": "nrho", "cadence_s": cadence_s, "method": method, "particles": particles,
            "metric_samples": metric_samples, "config_overrides": config_overrides or None,
            "n_observations_scheduled": len(sc.observations),
            "n_observations": doc["n_observations"], "max_observations": max_obs,
            "failed_at_step": doc["failed_at_step"], "error": doc["error"],
            "first_inconsistent_step": doc.get("first_inconsistent_step"),
            "session": doc.get("session"), "monitor_summary": doc.get("monitor"),
            **per_update_consistency(steps),
            "n_updates_nees_gaussian_above_gate": sum(s["nees"] > NEES_GATE for s in one_g),
            "n_updates_one_gaussian": len(one_g),
            "monitor_alarms": alarms,
            "final_index": fin.get("index"), "final_ratio_enu": _ratio(fin.get("std_enu"), fin.get("crlb_std_enu")),
            "final_nees": fin.get("nees"), "final_truth_hpd": fin.get("truth_hpd"),
            "final_n_components": fin.get("n_components"),
            "n_refits_accepted": sum(1 for s in steps if s.get("refined")),
            "cpu_s": cpu, "wall_s": wall,
            "components_at": {k: component_diagnostic(v) for k, v in (doc.get("snapshots") or {}).items()
                              if v.get("weights") is not None},
            "steps": [compact_step(s) for s in steps]}


#: the columns of a summary's per-update rows
UPDATE_COLUMNS = ("index", "stage", "n_components", "truth_hpd", "nees", "cov_ratio_to_batch_min",
                  "ratio_enu_max", "refined", "refine_reason", "monitor_status")


def _round(v, p: int):
    return None if v is None else round(float(v), p)


def _update_row(s: dict) -> list:
    ratio = [v for v in (s.get("ratio_enu") or []) if v is not None]
    why = s.get("refine_reason") or ""
    return [s["index"], s.get("stage"), s.get("n_components"), _round(s.get("truth_hpd"), 5), _round(s.get("nees"), 2),
            _round(s.get("cov_ratio_to_batch_min"), 4), _round(max(ratio), 3) if ratio else None, s.get("refined"),
            "thinned" if why.startswith("thinned") else why[:40], (s.get("monitor") or {}).get("status")]


def load_runs(run_dirs: list[str]) -> list[dict]:
    """Every run file of ``run_dirs``; a seed run in several (e.g. 64 and 637 observations) counts
    once, its longest run (a shorter run of a seed is a prefix of the longer one: the same updates)."""
    best: dict[int, dict] = {}
    for d in run_dirs:
        for f in sorted(glob.glob(os.path.join(d, "seed_*.json"))):
            r = json.loads(read_text_capped(f))
            if r["seed"] not in best or r["n_observations"] > best[r["seed"]]["n_observations"]:
                best[r["seed"]] = r
    return [best[k] for k in sorted(best)]


def summarize(run_dirs: list[str], prefixes=(16, 64, 128, 200, 256, 400, 637)) -> dict:
    runs = load_runs(run_dirs)
    pairs = [(r["seed"], s["index"], s["truth_hpd"]) for r in runs for s in r["steps"]
             if isinstance(s.get("truth_hpd"), (int, float))]
    k = sum(h > HPD_GATE for _, _, h in pairs)
    lo, hi = clopper_pearson(k, len(pairs)) if pairs else (None, None)
    by_prefix = []
    for p in prefixes:
        seeds_reaching = {r["seed"] for r in runs if r["n_observations"] >= p}   # only runs that reach p
        sel = [(sd, i, h) for sd, i, h in pairs if i <= p and sd in seeds_reaching]
        if not sel or not seeds_reaching:
            continue
        kk = sum(h > HPD_GATE for _, _, h in sel)
        by_prefix.append({"updates_upto": p, "n_pairs": len(sel), "n_above": kk,
                          "fraction": kk / len(sel), "ci95": clopper_pearson(kk, len(sel)),
                          "n_runs_reaching": len(seeds_reaching)})
    per_run = [{key: r.get(key) for key in (
        "seed", "n_observations", "n_updates_with_hpd", "n_updates_hpd_above_0999", "updates_hpd_above_0999",
        "hpd_max_after_update_2", "min_cov_ratio_to_batch", "min_cov_ratio_to_batch_all_updates",
        "n_updates_one_gaussian", "n_updates_nees_gaussian_above_gate", "n_monitor_alarms", "monitor_alarms",
        "final_index", "final_ratio_enu", "final_nees", "final_truth_hpd", "n_refits_accepted",
        "failed_at_step", "error", "cpu_s", "wall_s")} for r in runs]
    for entry, r in zip(per_run, runs, strict=True):   # every update, one short row each
        entry["components_at"] = r.get("components_at") or {}
        entry["update_columns"] = list(UPDATE_COLUMNS)
        entry["updates"] = [_update_row(s) for s in r["steps"]]
    return {"run_dirs": run_dirs, "n_runs": len(runs), "seeds": [r["seed"] for r in runs],
            "config": {key: sorted({r[key] for r in runs if r.get(key) is not None}) for key in (
                "cadence_s", "method", "particles", "metric_samples", "max_observations")},
            "n_pairs": len(pairs), "n_pairs_hpd_above_0999": k,
            "fraction_updates_hpd_above_0999": k / len(pairs) if pairs else None,
            "fraction_ci95": [lo, hi], "by_prefix": by_prefix,
            "n_runs_with_any_hpd_above_0999": sum(1 for r in runs if r["n_updates_hpd_above_0999"]),
            "total_cpu_s": sum(r["cpu_s"] for r in runs), "runs": per_run}


def _fmt(v, p=3):
    return "-" if v is None else (f"{v:.{p}g}" if isinstance(v, float) else str(v))


def print_summary(sm: dict) -> None:
    print(f"\n{sm['n_runs']} runs ({sm['config']}); seeds {sm['seeds']}")
    print("seed  n_obs  n>0.999  hpd_max(>2)  min cov/batch (1G; all)  1G NEES>22.46  alarms  refits  "
          "final sigma/CRLB e n u ve vn vu  NEES  cpu s")
    for r in sm["runs"]:
        fr = " ".join(_fmt(v, 3) for v in r["final_ratio_enu"]) if r["final_ratio_enu"] else "-"
        print(f"{r['seed']:4d} {r['n_observations']:6d} {r['n_updates_hpd_above_0999']:8d}  "
              f"{_fmt(r['hpd_max_after_update_2'], 5):>11}  {_fmt(r['min_cov_ratio_to_batch'])}; "
              f"{_fmt(r['min_cov_ratio_to_batch_all_updates'])}  {r['n_updates_nees_gaussian_above_gate']}/"
              f"{r['n_updates_one_gaussian']}  {r['n_monitor_alarms']}  {r['n_refits_accepted']}  {fr}  "
              f"{_fmt(r['final_nees'])}  {r['cpu_s']:.0f}")
    lo, hi = sm["fraction_ci95"]
    if sm["n_pairs"]:
        print(f"(seed, update) pairs with HPD > 0.999: {sm['n_pairs_hpd_above_0999']}/{sm['n_pairs']} = "
              f"{sm['fraction_updates_hpd_above_0999']:.4f} (95 % CI {lo:.4f}-{hi:.4f}); runs with any: "
              f"{sm['n_runs_with_any_hpd_above_0999']}; CPU {sm['total_cpu_s']:.0f} s")
    for b in sm["by_prefix"]:
        print(f"  updates <= {b['updates_upto']}: {b['n_above']}/{b['n_pairs']} = {b['fraction']:.4f} "
              f"(95 % CI {b['ci95'][0]:.4f}-{b['ci95'][1]:.4f}), {b['n_runs_reaching']} runs reach it")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run-dir", required=True, help="one seed_K.json per run is written (and read) here")
    ap.add_argument("--seeds", default="", help="seeds to run, e.g. 1-10,15 (empty: only summarise)")
    ap.add_argument("--cadence", type=float, default=60.0, help="observation spacing in the first pass, s")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--method", default="hpgm-refine")
    ap.add_argument("--max-observations", type=int, default=None, help="use only the first M observations")
    ap.add_argument("--metric-samples", type=int, default=2000,
                    help="posterior draws per update for the Monte Carlo HPD of a mixture (default 2000, "
                         "as the per-update study)")
    ap.add_argument("--snapshot-steps", default="",
                    help="updates (e.g. 20,45) at which to record where the truth sits in the mixture (components_at)")
    ap.add_argument("--config-json", default=None, metavar="JSON",
                    help='filter configuration overrides as nested JSON, e.g. \'{"refine": {"floor_resample_draws": 2000}}\' '
                         '(FilterConfig.from_dict; recorded in each run file as config_overrides)')
    ap.add_argument("--force", action="store_true", help="rerun seeds whose run file exists")
    ap.add_argument("--summary", default=None, help="write the aggregate of every run file of --run-dir here")
    ap.add_argument("--also", nargs="*", default=[], metavar="DIR",
                    help="more run directories for the summary (a seed in several: its longest run)")
    a = ap.parse_args()
    limit_threads(1, propagator_threads=1)
    os.makedirs(a.run_dir, exist_ok=True)
    for seed in parse_seeds(a.seeds):
        path = os.path.join(a.run_dir, f"seed_{seed}.json")
        if os.path.exists(path) and not a.force:
            print(f"seed {seed}: {path} exists, kept", flush=True)
            continue
        res = run_seed(seed, a.cadence, a.particles, a.method, a.max_observations, a.metric_samples,
                       tuple(parse_seeds(a.snapshot_steps)),
                       json.loads(a.config_json) if a.config_json else None)
        safe_write_text(path, json.dumps(res, allow_nan=False))   # atomic, never through a link
        fr = res["final_ratio_enu"]
        print(f"seed {seed}: {res['n_observations']} obs, HPD > 0.999 at {res['n_updates_hpd_above_0999']} updates "
              f"{res['updates_hpd_above_0999'][:12]}, min cov/batch (1G) {_fmt(res['min_cov_ratio_to_batch'])}, "
              f"alarms {res['n_monitor_alarms']}, final sigma/CRLB "
              f"{' '.join(_fmt(v) for v in fr) if fr else '-'}, NEES {_fmt(res['final_nees'])}, "
              f"cpu {res['cpu_s']:.0f} s, wall {res['wall_s']:.0f} s", flush=True)
    sm = summarize([a.run_dir, *a.also])
    if sm["n_runs"]:
        print_summary(sm)
    if a.summary:
        safe_write_text(a.summary, json.dumps(sm, indent=1, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
