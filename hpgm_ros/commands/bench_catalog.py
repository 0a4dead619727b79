"""``python -m hpgm_ros bench catalog --objects N --sites S --cadence-s C --minutes M [--particles P]
[--jobs W] --json OUT``: the catalog under load.

Runs :func:`hpgm_ros.analysis.catalog_load.run_catalog_load` (N objects, S sites, one observation
per object per site every C s, M minutes of data, P particles per track; docs/BENCHMARKS.md,
"Catalog") and writes to OUT exactly the keys :data:`~hpgm_ros.analysis.catalog_load.CATALOG_BENCH_KEYS`:
``objects``, ``sites``, ``cadence_s``, ``particles``, ``workers``, ``cpu_s_per_min`` (CPU s of this
process and its workers per minute of data, steady state), ``wall_s_per_min`` (wall s per minute of
data), ``latency_p50_s`` / ``latency_p99_s`` (batch latency replayed against the sensor clock,
steady state), ``keeps_up`` (wall per minute of data <= 60 s), ``sigma_ratio_to_single_median``,
``consistent_tracks``, ``confirmed_tracks``.  Everything else it measured (per-observation cost,
Gaussian-mode updates, the load average before and after, ...) goes to ``--details FILE`` and to
the summary line on stdout.

``--jobs 0`` (default) computes in this process; ``--jobs W`` farms each batch's per-track work to
a local Dask cluster of W single-threaded processes (TLS); ``--scheduler tls://HOST:PORT`` with
``--tls-ca/--tls-cert/--tls-key`` to a running one.  Results are identical to ``--jobs 0``.
Exit status 0, or 2 on bad arguments.
"""
from __future__ import annotations

import json
import math
import sys

__all__ = ["add_catalog_arguments", "run_catalog"]

DEFAULT_PARTICLES = 20000


def add_catalog_arguments(parser) -> None:
    """The ``bench catalog`` options (``--particles``, ``--seed`` and ``--json`` are ``bench``'s own)."""
    from hpgm_ros.commands.runner import add_security_arguments
    from hpgm_ros.filters.hpgm import METHODS

    g = parser.add_argument_group("bench catalog")
    g.add_argument("--objects", type=int, default=10, help="catalog: objects (default 10)")
    g.add_argument("--sites", type=int, default=3, help="catalog: sites (default 3)")
    g.add_argument("--cadence-s", type=float, default=60.0,
                   help="catalog: seconds between two observations of one object from one site (default 60)")
    g.add_argument("--minutes", type=float, default=20.0, help="catalog: minutes of observations (default 20)")
    g.add_argument("--jobs", type=int, default=0,
                   help="catalog: 0 = in this process (default); W = a local Dask cluster of W processes")
    g.add_argument("--scheduler", default=None, help="catalog: a running Dask scheduler (tls://HOST:PORT)")
    g.add_argument("--method", choices=METHODS, default="hpgm-refine", help="catalog: every track's method")
    g.add_argument("--gaussian", choices=("on", "off"), default="on",
                   help="catalog: the Gaussian mode of confirmed tracks (default on, the catalog's default)")
    g.add_argument("--warmup-min", type=float, default=None,
                   help="catalog: minutes left out of the steady state (default a third of --minutes, at most 10)")
    g.add_argument("--reference-objects", type=int, default=10,
                   help="catalog: objects also run single-target for the sigma ratio (default 10; -1 all, 0 none)")
    g.add_argument("--details", default=None, metavar="FILE", help="catalog: write everything measured to FILE")
    add_security_arguments(parser)


def _num(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def run_catalog(args) -> int:
    from hpgm_ros.analysis.catalog_load import CATALOG_BENCH_KEYS, run_catalog_load
    from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig

    particles = DEFAULT_PARTICLES if args.particles is None else int(args.particles)
    if args.objects < 1 or args.sites < 1 or not args.cadence_s > 0 or not args.minutes > 0 or particles < 100 \
            or args.jobs < 0:
        print("bench catalog: need --objects >= 1, --sites >= 1, --cadence-s > 0, --minutes > 0, --particles >= 100, "
              "--jobs >= 0", file=sys.stderr)
        return 2
    if args.minutes * 60.0 < args.cadence_s:
        print("bench catalog: --minutes must span at least one --cadence-s", file=sys.stderr)
        return 2
    executor = None
    if args.jobs or args.scheduler:
        from hpgm_ros.commands.catalog_dask import DaskExecutor
        from hpgm_ros.commands.runner import security_from_args

        executor = DaskExecutor(args.jobs or 1, args.scheduler, security=security_from_args(args),
                                insecure=args.insecure, blas_threads=getattr(args, "blas_threads", None) or 1)
    try:
        doc = run_catalog_load(args.objects, args.sites, args.cadence_s, args.minutes, particles=particles,
                               method=args.method, seed=args.seed, executor=executor,
                               gaussian=GaussianModeConfig(enabled=args.gaussian == "on"),
                               warmup_min=args.warmup_min, reference_objects=args.reference_objects)
    finally:
        if executor is not None:
            executor.close()
    details = doc.pop("details")
    out = {k: doc[k] for k in CATALOG_BENCH_KEYS}
    out = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}
    text = json.dumps(out, indent=2) + "\n"
    from hpgm_ros.fileio import safe_write_text

    if args.json in (None, "-"):
        print(text, end="")
    else:
        safe_write_text(args.json, text)
    if args.details:
        safe_write_text(args.details, json.dumps({**out, "details": details,
                                                  "command": " ".join(["python -m hpgm_ros", *sys.argv[1:]])},
                                                 indent=2) + "\n")
    print(f"catalog: {out['objects']} objects x {out['sites']} sites every {out['cadence_s']:g} s, "
          f"{out['particles']} particles, {out['workers']} worker(s): CPU {out['cpu_s_per_min']:.1f} s and wall "
          f"{out['wall_s_per_min']:.1f} s per minute of data, latency p50 {out['latency_p50_s']:.2f} s p99 "
          f"{out['latency_p99_s']:.2f} s, keeps up: {'yes' if out['keeps_up'] else 'NO'}; {out['confirmed_tracks']} "
          f"confirmed, {out['consistent_tracks']} consistent, sigma / single-target median "
          f"{details['sigma_ratios'] and out['sigma_ratio_to_single_median']}; {details['gaussian_updates']} "
          f"Gaussian-mode updates; load average {details['load_average_before']} -> {details['load_average_after']}",
          file=sys.stderr if args.json in (None, "-") else sys.stdout)
    a = details.get("all_tracks_summary") or {}
    sr, ref = a.get("sigma_to_crlb") or {}, a.get("reference_sigma_to_crlb") or {}
    if sr.get("n"):
        print(f"catalog: {sr['n']} of {a['confirmed_tracks']} confirmed tracks against the Cramer-Rao bound of the "
              f"detections each holds: position sigma / bound median {sr['median']:.4f} ({sr['min']:.4f}-"
              f"{sr['max']:.4f}), {sr['outside_5pct']} outside 1.00 +- 5 %; per axis {a['axis_ratio_min']:.4f}-"
              f"{a['axis_ratio_max']:.4f} ({a['tracks_with_an_axis_outside_5pct']} tracks with an axis outside); "
              f"truth NEES median {_num(a['nees_median'])}, max {_num(a['nees_max'])}, {a['nees_above_22_46']} above "
              f"22.46; the single-target references' own: "
              + (f"median {ref['median']:.4f} ({ref['min']:.4f}-{ref['max']:.4f})" if ref.get("n") else "none")
              + f" ({a['cpu_s']:.1f} s of CPU)",
              file=sys.stderr if args.json in (None, "-") else sys.stdout)
    return 0
