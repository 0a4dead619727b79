"""``python -m hpgm_ros reproduce --out DIR [--quick] [--seeds N] [--only S,...] [--jobs J]``.

Runs the paper's section 5 (:mod:`hpgm_ros.analysis.reproduce`): Example 1 (Table 2, Figs. 4-5),
Example 2 (L2 approach, Figs. 6-8), Example 3 (butterfly, Figs. 9-10), the limitations
(Figs. 11-12), Fig. 13 (six methods) and Fig. 14 (characteristic fusion), every result over
several seeds.  Writes

* ``DIR/runs/<run_id>.json``: one file per run (reused by a later invocation with the same
  spec, so an interrupted run resumes where it stopped);
* ``DIR/results.json``: metadata (command, versions, timings), the plan and every run's
  per-update records, and the analysis (medians and spreads over seeds);
* ``DIR/RESULTS.md``: the generated tables; ``DIR/figures/*.png`` (matplotlib, in requirements.txt;
  without it, or with ``--no-plots``, a note that plots were skipped);
* with ``--doc PATH``: the generated block of PATH (between the markers
  ``<!-- BEGIN GENERATED -->`` / ``<!-- END GENERATED -->``) is replaced and the figures are
  copied to ``dirname(PATH)/figures/``; the rest of PATH (the discussion) is kept.

Progress goes to stderr (one line per finished run, or a bar redrawn in place on a terminal).
The runs go through :func:`hpgm_ros.commands.runner.run_tasks` (the runner of ``study``): a local
Dask cluster of ``--jobs`` single-threaded worker processes, or ``--scheduler``'s workers, or
in-process with ``--jobs 1``; each run's file is written here as it finishes, and the BLAS/OpenMP
pools of every worker are set to ``--blas-threads`` (default 1).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

from hpgm_ros.threads import add_blas_threads_argument

_SPEC_DEFAULTS: dict = {}
BEGIN, END = "<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("--out", required=True, metavar="DIR", help="output directory (created; reused runs are skipped)")
    parser.add_argument("--quick", action="store_true",
                        help="quick profile: 3 seeds, fewer particles and posterior draws (<= 3 min)")
    parser.add_argument("--profile", choices=("full", "quick", "tiny"), default=None,
                        help="run size (default full; --quick = quick; tiny is for tests)")
    parser.add_argument("--seeds", type=int, default=None, metavar="N", help="seeds 1..N per result (default: profile's)")
    parser.add_argument("--only", default=None, metavar="S,...",
                        help="subset of studies: example1,example2,example3,limitations,fig13,fig14")
    parser.add_argument("--jobs", type=int, default=2,
                        help="local Dask cluster of J worker processes, 1 thread each (default 2; 1 = serial in-process)")
    parser.add_argument("--scheduler", default=None, metavar="tls://HOST:PORT",
                        help="run on the workers of this Dask scheduler instead of a local cluster (tls:// with "
                             "--tls-ca/--tls-cert/--tls-key; tcp:// only with --insecure)")
    from hpgm_ros.commands.runner import add_security_arguments

    add_security_arguments(parser)
    add_blas_threads_argument(parser)
    parser.add_argument("--no-plots", action="store_true", help="do not make PNG plots")
    parser.add_argument("--fresh", action="store_true", help="ignore runs already in DIR/runs")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: rebuild results.json, RESULTS.md and the plots from DIR/runs")
    parser.add_argument("--doc", metavar="PATH", default=None,
                        help="also replace the generated block of PATH (e.g. docs/RESULTS.md) and copy the figures")


def _execute(spec_dict: dict) -> dict:
    """One run in a worker (or in-process): its record (:func:`hpgm_ros.analysis.reproduce.execute`);
    the scenario of a (scenario, seed) is built once per process."""
    from hpgm_ros.analysis.reproduce import RunSpec, execute
    from hpgm_ros.analysis.study import cached_scenario
    spec = RunSpec(**{**spec_dict, "fuse": tuple(spec_dict["fuse"]), "snapshots": tuple(spec_dict["snapshots"])})
    return execute(spec, cached_scenario(spec.scenario, spec.seed))


def validate_record(spec_dict: dict, rec) -> str | None:
    """Why ``rec`` is not the record of the run ``spec_dict`` (None if it is): a dict with the
    run's own ``run_id``, ``spec``, a finite ``total_runtime_s``, ``failed_at_step`` None or an
    int, plain JSON (docs/RELIABILITY.md, "Dask")."""
    import math

    from hpgm_ros.analysis.reproduce import RunSpec

    if not isinstance(rec, dict):
        return f"a {type(rec).__name__}, not a dict"
    rid = RunSpec(**{**spec_dict, "fuse": tuple(spec_dict["fuse"]), "snapshots": tuple(spec_dict["snapshots"])}).run_id
    if rec.get("run_id") != rid:
        return "its run_id is not the run submitted"
    if not isinstance(rec.get("spec"), dict):
        return "no 'spec' dict"
    t = rec.get("total_runtime_s")
    if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
        return "'total_runtime_s' is not a finite number >= 0"
    f = rec.get("failed_at_step", "missing")
    if not (f is None or (isinstance(f, int) and not isinstance(f, bool))):
        return "'failed_at_step' is not None or an int"
    try:
        json.dumps(rec, allow_nan=False)
    except (TypeError, ValueError) as exc:
        return f"not plain JSON ({str(exc)[:100]})"
    return None


class _Progress:
    """A one-line progress bar on stderr (a new line per run when stderr is not a terminal)."""

    def __init__(self, total: int, done: int = 0, stream=sys.stderr):
        self.total, self.done, self.stream = total, done, stream
        self.t0 = time.perf_counter()
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.fresh_done = 0

    def update(self, label: str) -> None:
        self.done += 1
        self.fresh_done += 1
        el = time.perf_counter() - self.t0
        left = self.total - self.done
        eta = el / self.fresh_done * left if self.fresh_done else 0.0
        w = 30
        fill = int(w * self.done / max(self.total, 1))
        line = (f"[{'#' * fill}{'.' * (w - fill)}] {self.done}/{self.total} runs, {el / 60:.1f} min elapsed, "
                f"ETA {eta / 60:.1f} min  {label}")
        if self.tty:
            self.stream.write("\r" + line[:150].ljust(150))
            if left == 0:
                self.stream.write("\n")
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _batches(todo) -> list[list[dict]]:
    """Specs grouped by (scenario, seed), most expensive batch first (PGM-II and the long
    scenarios dominate), so the workers end together; the runs are submitted in this order."""
    weight = {"pgm2": 4.0}
    by: dict = {}
    for s in todo:
        by.setdefault((s.scenario, s.seed), []).append(s)
    cost = {k: sum(weight.get(s.method, 1.0) * (s.particles / 10000.0) * (3.0 if s.scenario != "nrho" else 1.0)
                   for s in v) for k, v in by.items()}
    keys = sorted(by, key=lambda k: -cost[k])
    return [[s.as_dict() for s in by[k]] for k in keys]


def _command_line(args: argparse.Namespace) -> str:
    parts = ["python -m hpgm_ros reproduce", "--out", args.out]
    for flag, val in (("--quick", args.quick), ("--profile", args.profile), ("--seeds", args.seeds),
                      ("--only", args.only), ("--jobs", args.jobs), ("--scheduler", args.scheduler),
                      ("--blas-threads", args.blas_threads if args.blas_threads != 1 else None),
                      ("--no-plots", args.no_plots),
                      ("--fresh", args.fresh), ("--report-only", args.report_only), ("--doc", args.doc)):
        if val is True:
            parts.append(flag)
        elif val not in (None, False):
            parts += [flag, str(val)]
    return " ".join(parts)


def _versions() -> dict:
    import numpy
    import scipy
    import sklearn
    v = {"python": platform.python_version(), "numpy": numpy.__version__, "scipy": scipy.__version__,
         "scikit-learn": sklearn.__version__}
    try:
        import matplotlib
        v["matplotlib"] = matplotlib.__version__
    except ImportError:
        v["matplotlib"] = "not installed"
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        rev = subprocess.run(["git", "-C", here, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             timeout=10).stdout.strip()
        root = os.path.dirname(here)
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no", "--",
                                "hpgm_ros", "config", "setup.py", "setup.cfg", "requirements.txt"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        v["hpgm_ros"] = (rev + ("+dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        v["hpgm_ros"] = "unknown"
    return v


def _machine() -> str:
    return f"{platform.machine()} Linux, {os.cpu_count()} cores ({platform.processor() or 'cpu'}), shared"


def _load_done(run_dir: str, plan) -> dict:
    from hpgm_ros.fileio import read_text_capped

    done = {}
    for spec in plan:
        path = os.path.join(run_dir, spec.run_id + ".json")
        if not os.path.exists(path):
            continue
        try:   # capped, and a FIFO or device under a run's name is refused without blocking
            rec = json.loads(read_text_capped(path))
        except (OSError, ValueError):
            continue
        want = json.loads(json.dumps(spec.as_dict()))
        have = {**_SPEC_DEFAULTS, **rec.get("spec", {})}   # files from before a field was added
        if all(have.get(k) == v for k, v in want.items()):
            done[spec.run_id] = rec
    return done


def _spec_defaults() -> dict:
    from dataclasses import MISSING, fields

    from hpgm_ros.analysis.reproduce import RunSpec
    return {f.name: f.default for f in fields(RunSpec) if f.default is not MISSING}


def _write_json(path: str, obj) -> None:
    """``obj`` as JSON through the one safe writer (:func:`hpgm_ros.fileio.safe_write_text`)."""
    from hpgm_ros.fileio import safe_write_text

    safe_write_text(path, json.dumps(obj, allow_nan=False))


def _replace_block(path: str, block: str) -> None:
    text = ""
    if os.path.exists(path):
        from hpgm_ros.fileio import read_text_capped

        text = read_text_capped(path)   # a FIFO or device is refused, not waited on
    new = f"{BEGIN}\n{block}\n{END}"
    if BEGIN in text and END in text:
        a, rest = text.split(BEGIN, 1)
        _, b = rest.split(END, 1)
        text = a + new + b
    else:
        text = (text.rstrip() + "\n\n" if text else "# Results\n\n") + new + "\n"
    from hpgm_ros.fileio import safe_write_text

    safe_write_text(path, text)


def run(args: argparse.Namespace) -> int:
    """Run the study; returns the exit code (0 also when some filter runs lost custody)."""
    from hpgm_ros.analysis.reproduce import PROFILES, STUDIES, analyze, build_plan, render_markdown

    profile = args.profile or ("quick" if args.quick else "full")
    studies = STUDIES if not args.only else tuple(s.strip() for s in args.only.split(",") if s.strip())
    if args.jobs < 1:
        print("python -m hpgm_ros reproduce: --jobs must be >= 1", file=sys.stderr)
        return 2
    try:
        plan = build_plan(studies, profile, seeds=args.seeds)
    except ValueError as exc:
        print(f"python -m hpgm_ros reproduce: {exc}", file=sys.stderr)
        return 2
    out = args.out
    run_dir = os.path.join(out, "runs")
    os.makedirs(run_dir, exist_ok=True)
    t0 = time.perf_counter()
    versions = _versions()   # of the code that runs (before anything can change the checkout)
    global _SPEC_DEFAULTS
    _SPEC_DEFAULTS = _spec_defaults()
    done = {} if args.fresh else _load_done(run_dir, plan)
    todo = [s for s in plan if s.run_id not in done]
    n_skipped = len(done)
    failures: list[str] = []
    if args.report_only:
        todo = []
    print(f"reproduce: profile {profile}, {len(plan)} runs ({n_skipped} already in {run_dir}), "
          f"{args.jobs} jobs, studies {','.join(studies)}", file=sys.stderr, flush=True)
    if todo:
        bar = _Progress(len(plan), n_skipped)

        def finish(msg):
            spec_d, rid, summary, err = msg
            if summary is None:
                failures.append(f"{rid}: {err}")
                bar.update(f"{spec_d['group']} seed {spec_d['seed']}: ERROR {err}")
                return
            lost = f", failed at update {summary['failed_at_step']}" if summary["failed_at_step"] else ""
            bar.update(f"{spec_d['group']} seed {spec_d['seed']} {summary['total_runtime_s']:.1f} s{lost}")

        def on_result(_i, spec_d, rec, err):
            if rec is not None:
                _write_json(os.path.join(run_dir, rec["run_id"] + ".json"), rec)
                finish((spec_d, rec["run_id"], {"total_runtime_s": rec["total_runtime_s"],
                                                "failed_at_step": rec["failed_at_step"]}, None))
            else:
                from hpgm_ros.analysis.reproduce import RunSpec
                rid = RunSpec(**{**spec_d, "fuse": tuple(spec_d["fuse"]), "snapshots": tuple(spec_d["snapshots"])}).run_id
                finish((spec_d, rid, None, err))

        from hpgm_ros.commands.runner import InsecureSchedulerError, run_tasks, security_from_args
        ordered = [sd for b in _batches(todo) for sd in b]
        try:
            run_tasks(_execute, ordered, on_result, jobs=0 if (args.jobs == 1 and not args.scheduler) else args.jobs,
                      scheduler=args.scheduler, blas_threads=args.blas_threads,
                      keys=[f"reproduce-{i}-{sd['group']}-{sd['seed']}" for i, sd in enumerate(ordered)],
                      validate=validate_record, security=security_from_args(args), insecure=args.insecure)
        except InsecureSchedulerError as exc:
            print(f"reproduce: {exc}", file=sys.stderr)
            return 2
        done.update(_load_done(run_dir, [s for s in todo]))
    runs = [done[s.run_id] for s in plan if s.run_id in done]
    prof = PROFILES[profile]
    results = {
        "meta": {
            "command": _command_line(args),
            "profile": profile, "studies": list(studies), "seeds": args.seeds or prof.seeds,
            "particles": dict(prof.particles), "metric_samples": prof.metric_samples, "jobs": args.jobs,
            "n_runs": len(plan), "n_skipped": n_skipped, "n_missing": len(plan) - len(runs),
            "run_errors": failures, "wall_s": time.perf_counter() - t0,
            "cpu_s_sum": float(sum(r["total_runtime_s"] for r in runs)),
            "versions": versions, "versions_recorded": "at the start of the run", "machine": _machine(),
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        },
        "plan": [s.as_dict() for s in plan],
        "analysis": analyze(runs, studies),
        "runs": {r["run_id"]: r for r in runs},
    }
    old_path = os.path.join(out, "results.json")
    if args.report_only and os.path.exists(old_path):
        # keep the timing and command of the invocation that ran the runs
        try:
            from hpgm_ros.fileio import read_text_capped

            old = json.loads(read_text_capped(old_path))["meta"]
            keys = ["command", "jobs", "wall_s", "n_skipped", "finished_utc"]
            if old.get("versions_recorded") == "at the start of the run":
                results["meta"]["report_versions"] = results["meta"]["versions"]
                keys += ["versions", "versions_recorded"]
            for k in keys:
                if k in old:
                    results["meta"][k] = old[k]
            results["meta"]["report_regenerated_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        except (OSError, ValueError, KeyError):
            pass
    figures: dict[str, str] = {}
    fig_dir = os.path.join(out, "figures")
    if not args.no_plots:
        from hpgm_ros.analysis import plots
        try:
            figures = plots.make_all(results, fig_dir)
        except plots.PlotsUnavailable as exc:
            print(f"reproduce: plots skipped ({exc})", file=sys.stderr)
            results["meta"]["plots"] = f"skipped: {exc}"
        else:
            results["meta"]["plots"] = sorted(os.path.basename(p) for p in figures.values())
    else:
        results["meta"]["plots"] = "skipped: --no-plots"
    _write_json(os.path.join(out, "results.json"), results)
    rel = {k: os.path.relpath(p, out) for k, p in figures.items()}
    md = render_markdown(results, rel)
    from hpgm_ros.fileio import safe_write_bytes, safe_write_text

    safe_write_text(os.path.join(out, "RESULTS.md"), md)
    if args.doc:
        doc_dir = os.path.dirname(os.path.abspath(args.doc))
        dst = os.path.join(doc_dir, "figures")
        doc_rel = {}
        if figures:
            os.makedirs(dst, exist_ok=True)
            for k, p in figures.items():
                with open(p, "rb") as fh:  # our own figure, copied through the safe writer
                    safe_write_bytes(os.path.join(dst, os.path.basename(p)), fh.read())
                doc_rel[k] = "figures/" + os.path.basename(p)
        _replace_block(args.doc, render_markdown(results, doc_rel))
    m = results["meta"]
    print(f"reproduce: {len(runs)}/{len(plan)} runs, wall {m['wall_s']:.0f} s; wrote {out}/results.json, "
          f"{out}/RESULTS.md" + (f", {len(figures)} plots in {fig_dir}" if figures else ", no plots")
          + (f", {args.doc}" if args.doc else ""), file=sys.stderr)
    for f in failures:
        print(f"reproduce: run error {f}", file=sys.stderr)
    return 1 if failures or len(runs) < len(plan) else 0
