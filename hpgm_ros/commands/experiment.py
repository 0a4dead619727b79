"""``python -m hpgm_ros experiment --scenario S --method M --particles N --seed K [--json FILE] [--fuse ...]``.

Runs one filter method over one paper scenario offline
(:func:`hpgm_ros.analysis.experiment.run_experiment`), writes the per-update records as one JSON
object to FILE (the contract documented there) and prints a short table: update, stage,
components K, position and velocity sigma in the site's ENU axes (RSS of the three axes, km and
m/s), the Cramer-Rao bound on the position (RSS, km), NEES, truth HPD level, MCMC acceptance
rate and the update's runtime.  A failed update (custody lost) is reported and recorded, and
the exit code is then 1.

``--scenario multi`` runs the multi-object, multi-site scenario through the multi-target tracker
(:func:`hpgm_ros.analysis.multi_experiment.run_multi_experiment`; ``--clutter-rate`` false
detections per true one) and prints one line per batch (tracks tentative / confirmed, GOSPA)
and one per confirmed track; the JSON adds ``tracks``, ``false_tracks``, ``swaps``,
``missed_objects`` and ``gospa`` to the keys above.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys

from hpgm_ros.analysis.experiment import run_experiment, summarize_runs
from hpgm_ros.analysis.models import DEFAULT_AMR_M2_PER_KG, FORCE_MODELS
from hpgm_ros.analysis.multi_experiment import run_multi_experiment
from hpgm_ros.commands.report import report_to
from hpgm_ros.commands.scenario import add_realsky_arguments
from hpgm_ros.fileio import read_text_capped, safe_text, safe_write_text
from hpgm_ros.filters.hpgm import DEFAULT_METHOD, METHODS
from hpgm_ros.scenarios.maneuver import ImpulsiveManeuver, parse_dv_mps
from hpgm_ros.scenarios.paper import SCENARIO_NAMES, build_scenario
from hpgm_ros.sensors.characteristics import CHARACTERISTICS
from hpgm_ros.threads import add_blas_threads_argument


def _fuse_list(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in CHARACTERISTICS]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown characteristics {bad}; choose from {', '.join(CHARACTERISTICS)}")
    return names


def _dv(text: str) -> tuple[float, float, float]:
    try:
        return parse_dv_mps(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: argparse takes an argument that starts with "-" for an option unless it looks like a negative
#: number; a delta-v such as "-1,0,0" is one too (argparse's own pattern, plus comma lists).
_NEGATIVE_NUMBERS = re.compile(r"^-\d+$|^-\d*\.\d+$|^-[\d.]+(?:[eE][-+]?\d+)?(?:,\s*-?[\d.]+(?:[eE][-+]?\d+)?)+$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    if hasattr(parser, "_negative_number_matcher"):  # "--maneuver-dv-mps -1,0,0" (not an option)
        parser._negative_number_matcher = _NEGATIVE_NUMBERS
    parser.add_argument("--scenario", choices=SCENARIO_NAMES + ("multi",), default="nrho",
                        help="paper scenario (default nrho), or multi (3 objects, 2 sites, multi-target tracker)")
    parser.add_argument("--method", choices=METHODS, default=None,
                        help=f"filter method (default {DEFAULT_METHOD}, also of every --scenario multi track; "
                             "the paper's H-PGM is hpgm)")
    parser.add_argument("--particles", type=int, default=20000, help="filter particles (default 20000)")
    parser.add_argument("--seed", type=int, default=1, help="scenario and filter seed (default 1)")
    parser.add_argument("--json", metavar="FILE", help="write the per-update records to FILE ('-' = stdout)")
    parser.add_argument("--fuse", type=_fuse_list, default=(),
                        help="characteristics fused after the first update, comma-separated: "
                             + ",".join(CHARACTERISTICS))
    parser.add_argument("--max-observations", type=int, default=None, metavar="M",
                        help="use only the first M observations (--scenario multi: the first M batches)")
    parser.add_argument("--metric-samples", type=int, default=20000,
                        help="posterior draws per update for Monte Carlo entropy and HPD (default 20000)")
    parser.add_argument("--margin", type=float, default=0.1,
                        help="relative widening of the characteristic bands (default 0.1)")
    parser.add_argument("--clutter-rate", type=float, default=0.0,
                        help="--scenario multi: mean false detections per true detection (default 0)")
    parser.add_argument("--quiet", action="store_true", help="no table")
    parser.add_argument("--report", metavar="OUT.html", default=None,
                        help="also write the HTML report of the run (docs/REPORT.md); records particle snapshots "
                             "at the first, middle and last update")
    add_blas_threads_argument(parser)
    add_realsky_arguments(parser, epoch_example="2027-01-21T22:00:00Z",
                          dynamics_help="the FILTER's dynamics (and the CRLB's STMs): cr3bp (default) or "
                                        "ephemeris (needs --frames iers); the truth uses --truth-dynamics")
    parser.add_argument("--truth-dynamics", choices=("cr3bp", "ephemeris"), default=None,
                        help="the truth's dynamics; default = --dynamics (give e.g. --dynamics cr3bp "
                             "--truth-dynamics ephemeris to see the model error)")
    parser.add_argument("--maneuver-at-s", type=float, default=None, metavar="T",
                        help="give the truth an impulsive delta-v at t = T s from the epoch (the filter is not told; "
                             "needs --maneuver-dv-mps)")
    parser.add_argument("--maneuver-dv-mps", type=_dv, default=None, metavar="DX,DY,DZ",
                        help="the manoeuvre's delta-v, m/s, in the inertial frame of the truth (the paper's ECI; "
                             "GCRS with --frames iers)")
    parser.add_argument("--force-model", choices=FORCE_MODELS, default="point-mass",
                        help="forces of the filter's ephemeris dynamics (default point-mass; docs/REALSKY.md)")
    parser.add_argument("--truth-force-model", choices=FORCE_MODELS, default=None,
                        help="forces of the truth's ephemeris dynamics (default = --force-model)")
    parser.add_argument("--amr", type=float, default=None, metavar="M2_PER_KG",
                        help="SRP area-to-mass ratio of the *-srp force models, m^2/kg (default "
                             f"{DEFAULT_AMR_M2_PER_KG})")
    parser.add_argument("--summarize", nargs="+", metavar="RUN_JSON",
                        help="instead of running: aggregate JSON files of earlier runs per method and print "
                             "the acceptance table (markdown); --json FILE writes the aggregate")


def _rss(v, lo: int, hi: int, scale: float = 1.0) -> str:
    if v is None:
        return "-"
    return f"{scale * math.sqrt(sum(x * x for x in v[lo:hi])):.4g}"


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def table_header() -> str:
    return (f"{'step':>4} {'stage':<9} {'K':>3} {'pos sig km':>10} {'vel sig m/s':>11} {'crlb pos km':>11} "
            f"{'NEES':>8} {'HPD':>6} {'accept':>6} {'time s':>7} monitor")


def table_row(s: dict) -> str:
    """One line of the table: sigmas are RSS over the three ENU axes."""
    return (f"{s['index']:>4} {s['stage']:<9} {_fmt(s['n_components'], 'd'):>3} {_rss(s['std_enu'], 0, 3):>10} "
            f"{_rss(s['std_enu'], 3, 6, 1000.0):>11} {_rss(s['crlb_std_enu'], 0, 3):>11} "
            f"{_fmt(s['nees'], '.2f'):>8} {_fmt(s['truth_hpd'], '.3f'):>6} {_fmt(s['accept_rate'], '.3f'):>6} "
            f"{s['runtime_s']:7.2f} {_monitor_cell(s.get('monitor'))}")


def _monitor_cell(mon: dict | None) -> str:
    """The monitor's status, with the window p-value and this update's d2 when there was a prediction."""
    if not mon:
        return "-"
    if mon.get("innovation_d2") is None:
        return mon["status"]
    return f"{mon['status']} (d2 {mon['innovation_d2']:.3g}, p {mon['p_value']:.2g})"


#: Row order of the summary table.
_ORDER = ("hpgm", "hpgm-refine", "kfpgm", "pgm1", "pgm2", "pgm2-ukf", "pgm2-enkf")


def summary_markdown(summary: dict) -> str:
    """Markdown table of :func:`summarize_runs` output: medians over seeds of the final ENU sigmas."""
    head = ("| method | runs | sigma E, N, U (km) | sigma vE, vN, vU (km/s) | CRLB E, N, U (km) | consistent "
            "| custody lost from update (per seed) | median runtime (s) |")
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for m in sorted(summary, key=lambda k: _ORDER.index(k) if k in _ORDER else len(_ORDER)):
        d = summary[m]
        med = d["median_final_std_enu"]
        crl = d["median_final_crlb_std_enu"]
        pos = ", ".join(f"{v:.4g}" for v in med[:3]) if med else "-"
        vel = ", ".join(f"{v:.4g}" for v in med[3:]) if med else "-"
        cb = ", ".join(f"{v:.4g}" for v in crl[:3]) if crl else "-"
        lost = ", ".join("-" if v is None else str(v) for v in d["lost_from_step"])
        fail = f" ({d['n_failed']} raised)" if d["n_failed"] else ""
        lines.append(f"| {m} | {d['n_runs']}{fail} | {pos} | {vel} | {cb} | "
                     f"{sum(d['consistent'])}/{d['n_runs']} | {lost} | {d['median_runtime_s']:.1f} |")
    return "\n".join(lines)


def _summarize(args: argparse.Namespace) -> int:
    results = []
    for path in args.summarize:
        try:   # capped; a FIFO or device is refused, not waited on or read without end
            results.append(json.loads(read_text_capped(path)))
        except (OSError, ValueError) as exc:
            print(f"python -m hpgm_ros experiment: --summarize {safe_text(str(path))}: {safe_text(str(exc), 200, quote=False)}",
                  file=sys.stderr)
            return 2
    summary = summarize_runs(results)
    print(summary_markdown(summary))
    if args.json:
        safe_write_text(args.json, json.dumps(summary, indent=1))
    return 0


def _multi_row(s: dict) -> str:
    g = s["gospa"]
    return (f"{s['index']:>4} {s['t_s'] / 3600:7.3f} {s['site']:<16} {s['n_observations']:>4} "
            f"{s['n_tracks_tentative']:>5} {s['n_tracks_confirmed']:>5} {g['distance']:>10.1f} "
            f"{g['n_missed']:>3} {g['n_false']:>3} {s['runtime_s']:7.2f}")


def _run_multi(args: argparse.Namespace, show: bool, to_stdout: bool) -> int:
    if show:
        print(f"{args.method} multi-target, {args.particles} particles per track, seed {args.seed}, "
              f"clutter rate {args.clutter_rate:g}")
        print(f"{'upd':>4} {'t (h)':>7} {'site':<16} {'obs':>4} {'tent':>5} {'conf':>5} {'GOSPA km':>10} "
              f"{'mis':>3} {'fal':>3} {'time s':>7}", flush=True)
    try:
        result = run_multi_experiment(args.particles, args.seed, args.clutter_rate, method=args.method,
                                      metric_samples=args.metric_samples, max_batches=args.max_observations,
                                      progress=(lambda s: print(_multi_row(s), flush=True)) if show else None)
    except ValueError as exc:
        print(f"python -m hpgm_ros experiment: {exc}", file=sys.stderr)
        return 2
    _write_json(result, args.json, to_stdout)
    if args.report and report_to(args.report, [("experiment --scenario multi", result)], what="experiment"):
        return 2
    if show:
        for t in result["tracks"]:
            f = t["final"] or {}
            sig = f.get("std_enu")
            print(f"track {t['id']} -> {t['truth_label']} (confirmed at update {t['confirmed_at_update']}, "
                  f"{t['n_associated']} observations): "
                  + ("pos sigma ENU " + " ".join(f"{v:.4g}" for v in sig[:3]) + " km, NEES "
                     + _fmt(f.get("nees"), ".2f") + ", HPD " + _fmt(f.get("truth_hpd"), ".3f") if sig else "no truth match"))
        print(f"false tracks {result['false_tracks']}, swaps {result['swaps']}, missed objects "
              f"{result['missed_objects'] or 'none'}; total {result['total_runtime_s']:.1f} s")
    return 1 if result["failed_at_step"] is not None else 0



def _write_json(result: dict, path: str | None, to_stdout: bool) -> None:
    """The run's JSON (no NaN: None where undefined) on stdout (``--json -``) or into ``path``."""
    text = json.dumps(result, allow_nan=False)
    if to_stdout:
        print(text)
    elif path:
        safe_write_text(path, text + "\n")


def _report_snapshots(args: argparse.Namespace) -> dict:
    """``run_experiment`` keywords recording the first, middle and last update's particles (for
    ``--report``): the scenario is built here once and handed over."""
    man = (None if args.maneuver_at_s is None else
           ImpulsiveManeuver.from_mps(args.maneuver_at_s, args.maneuver_dv_mps))
    sc = build_scenario(args.scenario, seed=int(args.seed), epoch_utc=args.epoch, frames=args.frames,
                        dynamics=args.truth_dynamics or args.dynamics, angles=args.angles, maneuver=man)
    n = len(sc.observations) if args.max_observations is None else min(len(sc.observations), args.max_observations)
    return {"scenario": sc, "snapshot_steps": sorted({1, (n + 1) // 2, n}) if n else ()}


def run(args: argparse.Namespace) -> int:
    """Run the experiment, write the JSON, print the table; returns the exit code."""
    if args.summarize:
        return _summarize(args)
    if args.particles < 100:
        print("python -m hpgm_ros experiment: --particles must be >= 100", file=sys.stderr)
        return 2
    to_stdout = args.json == "-"
    show = not args.quiet and not to_stdout
    if args.method is None:  # the multi-target tracker's tracks too (docs/CATALOG.md)
        args.method = DEFAULT_METHOD
    if (args.maneuver_at_s is None) != (args.maneuver_dv_mps is None):
        print("python -m hpgm_ros experiment: give --maneuver-at-s and --maneuver-dv-mps together", file=sys.stderr)
        return 2
    if args.scenario == "multi":
        if args.maneuver_at_s is not None:
            print("python -m hpgm_ros experiment: --maneuver-* is for the single-object scenarios", file=sys.stderr)
            return 2
        return _run_multi(args, show, to_stdout)
    if show:
        print(f"{args.method} on {args.scenario}, {args.particles} particles, seed {args.seed}"
              + (f", fusing {','.join(args.fuse)}" if args.fuse else "")
              + (f"; frames {args.frames}, epoch {args.epoch}, filter dynamics {args.dynamics}, truth dynamics "
                 f"{args.truth_dynamics or args.dynamics}, angles {args.angles}" if args.frames != "paper" else "")
              + (f"; forces {args.force_model} (truth {args.truth_force_model or args.force_model})"
                 if (args.truth_force_model or args.force_model) != "point-mass" or args.force_model != "point-mass"
                 else "")
              + (f"; truth manoeuvre {args.maneuver_dv_mps} m/s at t = {args.maneuver_at_s:g} s"
                 if args.maneuver_at_s is not None else ""))
        print(table_header(), flush=True)
    try:
        snap = _report_snapshots(args) if args.report else {}
        result = run_experiment(args.scenario, args.method, args.particles, args.seed, fuse=args.fuse, **snap,
                                progress=(lambda s: print(table_row(s), flush=True)) if show else None,
                                max_observations=args.max_observations, metric_samples=args.metric_samples,
                                bounds_margin=args.margin, epoch_utc=args.epoch, frames=args.frames,
                                dynamics=args.dynamics, truth_dynamics=args.truth_dynamics,
                                angles=args.angles, force_model=args.force_model,
                                truth_force_model=args.truth_force_model, amr_m2_per_kg=args.amr,
                                maneuver_at_s=args.maneuver_at_s, maneuver_dv_mps=args.maneuver_dv_mps)
    except (ValueError, RuntimeError) as exc:
        print(f"python -m hpgm_ros experiment: {exc}", file=sys.stderr)
        return 2
    _write_json(result, args.json, to_stdout)
    if args.report and report_to(args.report, [(args.json or "experiment", result)], what="experiment"):
        return 2
    if show:
        if result["failed_at_step"] is not None:
            print(f"FAILED at update {result['failed_at_step']}: {result['error']}")
        f = result["final"]
        if f is not None and f["std_enu"] is not None:
            print("final std ENU: " + " ".join(f"{v:.4g}" for v in f["std_enu"][:3]) + " km, "
                  + " ".join(f"{v:.4g}" for v in f["std_enu"][3:]) + " km/s; consistent "
                  + str(f["consistent"]) + f"; total {result['total_runtime_s']:.1f} s")
    return 1 if result["failed_at_step"] is not None else 0
