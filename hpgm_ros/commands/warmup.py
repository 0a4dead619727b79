"""``python -m hpgm_ros warmup [--json [FILE|-]]``: make the default propagator ready to run.

The install step runs it (``scripts/_venv.sh``, so ``./scripts/test``, ``./scripts/demo`` and CI
do): where numba imports, the filter's default propagator is the compiled DOP853
(:mod:`hpgm_ros.astro.dynamics_jit`), whose kernel numba compiles on first use (30-110 s of wall
time on a loaded 2-core machine, ~30 s of CPU) and caches on disk (``hpgm_ros/astro/__pycache__``,
or numba's per-user cache where that is not writable).  Compiling it here keeps that cost out of
a user's first update and out of every test's timing; a later process loads the cached kernel
(about 0.5-3 s, by load).  numba keys the cache on the content hash of ``dynamics_jit.py``, its
own version and the CPU, so a fresh clone of the same source reuses nothing stale: an edit of
the kernel, a numba upgrade or another CPU makes it compile anew, which the next ``warmup`` does.

Prints one line (backend, compiled or loaded, seconds, cache directory); ``--json`` writes the
same as JSON.  Exit status 0 also where numba is missing (the numpy fallback needs no warm-up:
the line says so), 1 when numba is installed but its kernel fails to compile or run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                        help="also write the result as JSON to FILE ('-' or no FILE: stdout)")
    parser.add_argument("--quiet", action="store_true", help="no line on stdout (errors still go to stderr)")


def run(args: argparse.Namespace) -> int:
    from hpgm_ros.astro.dynamics import default_backend, default_backend_reason, warm_up

    w0, c0 = time.perf_counter(), time.process_time()
    backend = default_backend()
    try:
        out = warm_up(backend)
    except Exception as exc:  # numba present but the kernel does not build: say so, fail the install step
        print(f"warmup: the {backend} propagator failed to compile or run: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 1
    from hpgm_ros.filters import clustering_jit
    try:
        clu = clustering_jit.warm_up()   # the clustering's large-ensemble kernels (numba, where it imports)
    except Exception as exc:
        print(f"warmup: the clustering kernels failed to compile or run: {type(exc).__name__}: {exc}",
              file=sys.stderr)
        return 1
    doc = {"default_backend": backend, "reason": default_backend_reason(), **out,
           "clustering_kernels": clu,
           "process_wall_s": time.perf_counter() - w0, "process_cpu_s": time.process_time() - c0}
    if out["compiled"] is None:
        what = "nothing to prepare" if backend == "numpy" else "already warm"
    else:
        what = "compiled and cached" if out["compiled"] else "loaded from the cache"
    line = (f"warmup: propagator {backend} ({doc['reason']}): {what} in {out['seconds']:.1f} s"
            + (f" ({doc['cache_dir']})" if doc.get("cache_dir") else ""))
    if args.json == "-":
        print(json.dumps(doc, indent=2))
    elif args.json:
        from hpgm_ros.fileio import safe_write_text

        safe_write_text(args.json, json.dumps(doc, indent=2) + "\n")
    if not args.quiet and args.json != "-":
        print(line)
    return 0
