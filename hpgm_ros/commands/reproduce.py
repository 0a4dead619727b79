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
Each worker is single-threaded (``OMP_NUM_THREADS=1`` and friends, set before numpy loads).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                "VECLIB_MAXIMUM_THREADS")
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
    parser.add_argument("--jobs", type=int, default=2, help="parallel worker processes (default 2)")
    parser.add_argument("--no-plots", action="store_true", help="do not make PNG plots")
    parser.add_argument("--fresh", action="store_true", help="ignore runs already in DIR/runs")
    parser.add_argument("--report-only", action="store_true",
                        help="run nothing: rebuild results.json, RESULTS.md and the plots from DIR/runs")
    parser.add_argument("--doc", metavar="PATH", default=None,
                        help="also replace the generated block of PATH (e.g. docs/RESULTS.md) and copy the figures")


def _limit_threads() -> None:
    for v in _THREAD_VARS:
        os.environ[v] = "1"


def _worker_init() -> None:
    _limit_threads()
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except Exception:  # noqa: BLE001 - optional
        pass


def _work_batch(spec_dicts: list[dict], run_dir: str, queue) -> int:
    """Run specs sharing one (scenario, seed) in a worker (the scenario is built once); each
    record goes to ``run_dir/<run_id>.json`` and a message ``(spec, run_id, record summary or
    None, error text or None)`` to ``queue``.  Returns the number of runs done."""
    from hpgm_ros.analysis.reproduce import RunSpec, execute
    from hpgm_ros.scenarios.paper import build_scenario
    sc = None
    n = 0
    for sd in spec_dicts:
        spec = RunSpec(**{**sd, "fuse": tuple(sd["fuse"]), "snapshots": tuple(sd["snapshots"])})
        try:
            if sc is None:
                sc = build_scenario(spec.scenario, seed=spec.seed)
            rec = execute(spec, sc)
            _write_json(os.path.join(run_dir, spec.run_id + ".json"), rec)
            queue.put((sd, spec.run_id, {"total_runtime_s": rec["total_runtime_s"],
                                         "failed_at_step": rec["failed_at_step"]}, None))
            n += 1
        except Exception as exc:  # noqa: BLE001 - reported per run, the study goes on
            queue.put((sd, spec.run_id, None, f"{type(exc).__name__}: {exc}"))
    return n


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
    scenarios dominate), so the workers end together."""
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
                      ("--only", args.only), ("--jobs", args.jobs), ("--no-plots", args.no_plots),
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
    done = {}
    for spec in plan:
        path = os.path.join(run_dir, spec.run_id + ".json")
        if not os.path.exists(path):
            continue
        try:
            with open(path, encoding="utf-8") as fh:
                rec = json.load(fh)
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
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(obj, fh, allow_nan=False)
    os.replace(tmp, path)


def _replace_block(path: str, block: str) -> None:
    text = ""
    if os.path.exists(path):
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    new = f"{BEGIN}\n{block}\n{END}"
    if BEGIN in text and END in text:
        a, rest = text.split(BEGIN, 1)
        _, b = rest.split(END, 1)
        text = a + new + b
    else:
        text = (text.rstrip() + "\n\n" if text else "# Results\n\n") + new + "\n"
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(text)


def run(args: argparse.Namespace) -> int:
    """Run the study; returns the exit code (0 also when some filter runs lost custody)."""
    _limit_threads()   # before numpy is imported in this process, inherited by the workers
    from hpgm_ros.analysis.reproduce import STUDIES, analyze, build_plan, render_markdown, PROFILES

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

        batches = _batches(todo)
        if args.jobs == 1:
            import queue as _queue
            _worker_init()
            q = _queue.SimpleQueue()
            for b in batches:
                _work_batch(b, run_dir, q)
                while not q.empty():
                    finish(q.get())
        else:
            import multiprocessing as mp
            import queue as _queue
            ctx = mp.get_context("spawn")
            with ctx.Manager() as mgr:
                q = mgr.Queue()
                with ctx.Pool(min(args.jobs, len(batches)), initializer=_worker_init) as pool:
                    pending = [pool.apply_async(_work_batch, (b, run_dir, q)) for b in batches]
                    n_msg = 0
                    while n_msg < len(todo):
                        try:
                            finish(q.get(timeout=2.0))
                            n_msg += 1
                        except _queue.Empty:
                            if all(a.ready() for a in pending):
                                break
                    for a in pending:
                        try:
                            a.get()
                        except Exception as exc:  # noqa: BLE001 - a worker died
                            failures.append(f"worker: {type(exc).__name__}: {exc}")
                    while True:
                        try:
                            finish(q.get_nowait())
                        except _queue.Empty:
                            break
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
            with open(old_path, encoding="utf-8") as fh:
                old = json.load(fh)["meta"]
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
    with open(os.path.join(out, "RESULTS.md"), "w", encoding="utf-8") as fh:
        fh.write(md)
    if args.doc:
        doc_dir = os.path.dirname(os.path.abspath(args.doc))
        dst = os.path.join(doc_dir, "figures")
        doc_rel = {}
        if figures:
            os.makedirs(dst, exist_ok=True)
            for k, p in figures.items():
                shutil.copy2(p, os.path.join(dst, os.path.basename(p)))
                doc_rel[k] = "figures/" + os.path.basename(p)
        _replace_block(args.doc, render_markdown(results, doc_rel))
    m = results["meta"]
    print(f"reproduce: {len(runs)}/{len(plan)} runs, wall {m['wall_s']:.0f} s; wrote {out}/results.json, "
          f"{out}/RESULTS.md" + (f", {len(figures)} plots in {fig_dir}" if figures else ", no plots")
          + (f", {args.doc}" if args.doc else ""), file=sys.stderr)
    for f in failures:
        print(f"reproduce: run error {f}", file=sys.stderr)
    return 1 if failures or len(runs) < len(plan) else 0
