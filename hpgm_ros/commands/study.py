"""``python -m hpgm_ros study --out DIR [--scenario S,..] [--method M,..] [--particles N,..]
[--seeds K | --seed-list A,B,..] [--epoch E --frames iers --dynamics D --truth-dynamics D --angles A]
[--jobs J | --scheduler tls://HOST:PORT --tls-ca CA --tls-cert C --tls-key K]
[--json F]``.

Runs a scenario x method x particles x seeds grid of offline experiments
(:func:`hpgm_ros.analysis.experiment.run_experiment`, :mod:`hpgm_ros.analysis.study`) on Dask
distributed (:mod:`hpgm_ros.commands.runner`): by default a local cluster of ``--jobs`` worker
processes (one thread each; mutual TLS with credentials made for the run, on 127.0.0.1), or the
workers of a running scheduler (``--scheduler tls://...``; plain ``tcp://`` only with ``--insecure``);
``--jobs 0`` runs serially in this process.  The results are bit-identical whichever way they
ran (only the wall-clock ``*runtime_s`` values differ).

* ``DIR/runs/<run_id>.json``: each run's ``experiment --json`` document (plus its grid point
  under ``"run"``), written atomically as the run finishes; a later invocation skips the runs
  already there (resumable; ``--fresh`` re-runs them);
* ``--json F`` (``-`` = stdout): ``{"meta", "runs": [per run: scenario, method, particles, seed,
  final (the experiment --json final block), hpd_max_after_update_2, n_updates_hpd_above_0999,
  min_cov_ratio_to_batch, ...], "summary": [per scenario/method/particles: median sigma/CRLB ratio
  per axis, consistency count, fraction_updates_hpd_above_0999 (of the (run, update) pairs), ...]}``.

``--epoch --frames --dynamics --truth-dynamics --angles`` put every run in one sky (as
``experiment``; default the paper's); a run in another sky has its own run id (its sky in the
name), its record ``"run"`` and its ``--json`` entries and summary group carry the sky
(``epoch_utc, frames, dynamics, truth_dynamics, angles``); paper runs keep the ids and keys of before.

A table of the summary is printed (stderr when ``--json -``); progress goes to stderr.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

from hpgm_ros.filters.hpgm import DEFAULT_METHOD
from hpgm_ros.threads import add_blas_threads_argument


def _csv(kind):
    def parse(text: str):
        try:
            return [kind(v.strip()) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {kind.__name__}") from None
    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (runs/ inside; reused runs are skipped)")
    parser.add_argument("--scenario", type=_csv(str), default=["nrho"], metavar="S,..",
                        help="scenarios, comma-separated (nrho, l2, butterfly; default nrho)")
    parser.add_argument("--method", type=_csv(str), default=[DEFAULT_METHOD], metavar="M,..",
                        help=f"filter methods, comma-separated (default {DEFAULT_METHOD}; the paper's H-PGM is hpgm)")
    parser.add_argument("--particles", type=_csv(int), default=[20000], metavar="N,..",
                        help="particle counts, comma-separated (default 20000)")
    parser.add_argument("--seeds", type=int, default=10, metavar="K", help="seeds first-seed .. first-seed+K-1 (default 10)")
    parser.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")
    parser.add_argument("--seed-list", type=_csv(int), default=None, metavar="A,B,..", help="explicit seeds (instead of --seeds)")
    parser.add_argument("--max-observations", type=int, default=None, metavar="M", help="use only the first M observations")
    parser.add_argument("--metric-samples", type=int, default=20000,
                        help="posterior draws per update for Monte Carlo entropy and HPD (default 20000)")
    parser.add_argument("--jobs", type=int, default=2,
                        help="local Dask cluster of J worker processes, 1 thread each (default 2; 0 = serial in-process)")
    parser.add_argument("--scheduler", default=None, metavar="tls://HOST:PORT",
                        help="run on the workers of this Dask scheduler instead of a local cluster (tls:// with "
                             "--tls-ca/--tls-cert/--tls-key; tcp:// only with --insecure)")
    from hpgm_ros.commands.scenario import add_realsky_arguments

    add_realsky_arguments(parser, epoch_example="2027-01-21T22:00:00Z",
                          dynamics_help="the FILTER's dynamics (and the CRLB's STMs): cr3bp (default) or "
                                        "ephemeris (needs --frames iers); the truth uses --truth-dynamics")
    parser.add_argument("--truth-dynamics", choices=("cr3bp", "ephemeris"), default=None,
                        help="the truth's dynamics; default = --dynamics")
    parser.add_argument("--json", metavar="FILE", default=None, help="write per-run final blocks and the summary ('-' = stdout)")
    parser.add_argument("--fresh", action="store_true", help="ignore runs already in DIR/runs")
    from hpgm_ros.commands.runner import add_security_arguments

    add_security_arguments(parser)
    parser.add_argument("--report", metavar="OUT.html", default=None,
                        help="also write the HTML report of the study (docs/REPORT.md)")
    add_blas_threads_argument(parser)


def write_json_atomic(path: str, obj) -> None:
    """Write ``obj`` as JSON to ``path`` with the one safe writer (:func:`hpgm_ros.fileio.safe_write_text`:
    ``mkstemp`` beside it, fsync, rename; a link or non-regular ``path`` is refused)."""
    from hpgm_ros.fileio import safe_write_text

    safe_write_text(path, json.dumps(obj, allow_nan=False))


def load_done(run_dir: str, plan) -> dict:
    """Records in ``run_dir`` of the runs of ``plan`` (matching grid point and schema), by run_id."""
    from hpgm_ros.analysis.study import validate_study_record
    from hpgm_ros.fileio import read_text_capped

    done = {}
    for run in plan:
        path = os.path.join(run_dir, run.run_id + ".json")
        try:   # capped, and a FIFO or device under a run's name is refused without blocking
            rec = json.loads(read_text_capped(path))
        except (OSError, ValueError):
            continue
        if validate_study_record(run, rec) is None:  # a file that is not this run's whole record is re-run
            done[run.run_id] = rec
    return done


def _f(v, spec=".3g") -> str:
    return "-" if v is None else format(v, spec)


def _fraction(g: dict) -> str:
    f, n = g.get("fraction_updates_hpd_above_0999"), g.get("n_run_updates_with_hpd") or 0
    return "-" if f is None else f"{f:.3f} of {n}"


def summary_table(summary: list[dict]) -> str:
    """Markdown table: sigma / CRLB median ratios (ENU, inertial and Earth-fixed velocity), consistency."""
    lines = ["| scenario | method | N | runs | sigma/CRLB E, N, U | vE, vN, vU (inertial) | vE, vN, vU (Earth-fixed) "
             "| consistent | updates with HPD > 0.999 | min cov/batch | median runtime (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for g in summary:
        r, rf = g["median_ratio_std_enu_to_crlb"], g["median_ratio_std_enu_fixed_to_crlb"]
        name = g["scenario"]
        if "frames" in g:   # a real-sky group: its sky
            name += (f" ({g['frames']} {g['angles']}, {g['dynamics']}"
                     + ("" if g["truth_dynamics"] == g["dynamics"] else f" on {g['truth_dynamics']} truth")
                     + (f", {g['epoch_utc']}" if g["epoch_utc"] else "") + ")")
        pos = ", ".join(_f(v) for v in r[:3]) if r else "-"
        vel = ", ".join(_f(v) for v in r[3:]) if r else "-"
        velf = ", ".join(_f(v) for v in rf[3:]) if rf else "-"
        fail = f" ({g['n_failed']} failed)" if g["n_failed"] else ""
        lines.append(f"| {name} | {g['method']} | {g['particles']} | {g['n_runs']}{fail} | {pos} | {vel} | "
                     f"{velf} | {g['n_consistent']}/{g['n_runs']} | {_fraction(g)} | "
                     f"{_f(g.get('min_cov_ratio_to_batch'))} | {g['median_runtime_s']:.1f} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the grid, write the files, print the summary; returns the exit code (1 if a run raised)."""
    from hpgm_ros.analysis.study import build_study_plan, execute_study_run, study_entry, summarize_study, validate_study_record
    from hpgm_ros.commands.runner import InsecureSchedulerError, check_scheduler, run_tasks, security_from_args

    if args.jobs < 0:
        print("python -m hpgm_ros study: --jobs must be >= 0", file=sys.stderr)
        return 2
    try:
        security = security_from_args(args)
        if args.scheduler:
            check_scheduler(args.scheduler, security, args.insecure)
    except InsecureSchedulerError as exc:
        print(f"python -m hpgm_ros study: {exc}", file=sys.stderr)
        return 2
    seeds = args.seed_list if args.seed_list else list(range(args.first_seed, args.first_seed + args.seeds))
    try:
        plan = build_study_plan(args.scenario, args.method, args.particles, seeds,
                                max_observations=args.max_observations, metric_samples=args.metric_samples,
                                epoch_utc=args.epoch, frames=args.frames, dynamics=args.dynamics,
                                truth_dynamics=args.truth_dynamics, angles=args.angles)
    except ValueError as exc:
        print(f"python -m hpgm_ros study: {exc}", file=sys.stderr)
        return 2
    run_dir = os.path.join(args.out, "runs")
    os.makedirs(run_dir, exist_ok=True)
    done = {} if args.fresh else load_done(run_dir, plan)
    todo = [r for r in plan if r.run_id not in done]
    where = (f"scheduler {args.scheduler}" if args.scheduler else
             "serial" if args.jobs == 0 else f"local cluster of {args.jobs} processes")
    print(f"study: {len(plan)} runs ({len(done)} already in {run_dir}), {where}, "
          f"{args.blas_threads} BLAS thread(s) each", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    errors: list[str] = []
    n_done = [len(done)]

    def on_result(_i, run, rec, err):
        n_done[0] += 1
        if err is not None:
            errors.append(f"{run.run_id}: {err}")
            print(f"[{n_done[0]}/{len(plan)}] {run.run_id}: ERROR {err}", file=sys.stderr, flush=True)
            return
        write_json_atomic(os.path.join(run_dir, run.run_id + ".json"), rec)
        done[run.run_id] = rec
        lost = f", failed at update {rec['failed_at_step']}" if rec["failed_at_step"] else ""
        print(f"[{n_done[0]}/{len(plan)}] {run.run_id} {rec['total_runtime_s']:.1f} s{lost}", file=sys.stderr, flush=True)

    try:
        run_tasks(execute_study_run, todo, on_result, jobs=args.jobs, scheduler=args.scheduler,
                  blas_threads=args.blas_threads, keys=[f"study-{r.run_id}" for r in todo],
                  validate=validate_study_record, security=security, insecure=args.insecure)
    except InsecureSchedulerError as exc:
        print(f"python -m hpgm_ros study: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("study: interrupted; finished runs are kept in " + run_dir, file=sys.stderr)
        return 130
    entries = [study_entry(done[r.run_id]) for r in plan if r.run_id in done]
    summary = summarize_study(entries)
    doc = {"meta": {"command": " ".join(["python -m hpgm_ros study", *sys.argv[2:]]) if len(sys.argv) > 1 else None,
                    "n_runs": len(plan), "n_missing": len(plan) - len(entries), "where": where,
                    "blas_threads": args.blas_threads, "wall_s": time.perf_counter() - t0, "run_errors": errors,
                    "consistency": "final NEES <= 22.46 and truth HPD <= 0.999, no failed update"},
           "runs": entries, "summary": summary}
    text = json.dumps(doc, allow_nan=False)
    if args.json == "-":
        print(text)
    elif args.json:
        from hpgm_ros.fileio import safe_write_text

        safe_write_text(args.json, text + "\n")
    print(summary_table(summary), file=sys.stderr if args.json == "-" else sys.stdout)
    if args.report:
        from hpgm_ros.commands.report import report_to
        if report_to(args.report, [("study", doc)], what="study"):
            return 2
    print(f"study: {len(entries)}/{len(plan)} runs, {doc['meta']['wall_s']:.1f} s wall", file=sys.stderr)
    return 1 if errors else 0
