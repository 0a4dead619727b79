"""``python -m hpgm_ros bench [NAME ...] [--json [FILE|-]]``: named benchmarks.

Benchmarks live in :data:`BENCHMARKS` (name -> function(args) -> dict with a ``results`` list
and any summary keys); ``bench`` with no NAME runs them all.  ``--json`` alone prints the
JSON document to stdout (and the human-readable table to stderr); ``--json FILE`` writes it
to FILE.  Put NAMEs before ``--json`` (``bench propagate --json``).

``persist``: snapshot write/load and journal append costs (see :func:`bench_persist`).

``propagate``: the batch CR3BP propagator (:func:`hpgm_ros.astro.dynamics.propagate`, DOP853,
rtol 1e-10, atol 1e-12) against the same particles carried one by one with
``scipy.integrate.solve_ivp`` (the authors' way), for two clouds:

* ``tracking``: the 9:2 NRHO truth (apolune) with a Gaussian spread of 1,000 km per position
  axis and 10 m/s per velocity axis (synodic axes): the regime the tracker lives in;
* ``prior``: the paper's uniform prior, positions U[-550000, 550000] km and velocities
  U[-100, 100] km/s per axis in Earth-centred inertial axes aligned with the synodic axes at
  t = 0, converted with r_syn = r_eci / L - mu x_hat and v_syn = v_eci / V - omega x r_eci / L
  (omega = z_hat in nondimensional units; V = L / T the velocity unit).

Each cloud is carried across 40 min and 24 h.  Reported per case: wall and CPU time (median of
``--repeats``), particle-RHS evaluations per second, the per-particle speed ratio against
one-by-one ``solve_ivp`` (DOP853 at the same rtol 1e-10 / atol 1e-12, on a subsample), the
maximum position error of both against a tight reference (``solve_ivp`` DOP853, rtol = atol =
1e-13, at most 1/32 of the horizon per step) on that subsample, and the process's peak RSS.
The subsample is drawn among particles the batch run finished with ``STATUS_OK``
(solve_ivp has no impact stopping).  Result names: ``propagate_40min`` / ``propagate_24h``
(tracking cloud) and ``propagate_40min_prior`` / ``propagate_24h_prior`` (prior cloud).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from typing import Callable

import numpy as np

__all__ = ["BENCHMARKS", "add_arguments", "run", "bench_propagate", "tracking_cloud", "prior_cloud"]

#: Horizons of the propagation benchmark: result name -> seconds.
HORIZONS_S = {"40min": 40 * 60.0, "24h": 24 * 3600.0}


def _peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MB (``ru_maxrss`` is KiB on Linux)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def _timed(fn, repeats: int):
    """Run ``fn`` ``repeats`` times; return (median wall s, median CPU s, last result)."""
    walls, cpus, out = [], [], None
    for _ in range(max(1, repeats)):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def tracking_cloud(n: int, rng: np.random.Generator, *, sigma_pos_km: float = 1000.0,
                   sigma_vel_km_s: float = 0.010) -> np.ndarray:
    """Gaussian cloud around the 9:2 NRHO initial state, synodic nondim, shape (n, 6)."""
    from hpgm_ros.astro.constants import EARTH_MOON as C
    from hpgm_ros.astro.orbits import nrho_9_2_south

    x0 = nrho_9_2_south().state0_nd
    d = np.empty((n, 6))
    d[:, :3] = rng.normal(0.0, sigma_pos_km / C.length_km, (n, 3))
    d[:, 3:] = rng.normal(0.0, sigma_vel_km_s / C.velocity_km_s, (n, 3))
    return x0 + d


def prior_cloud(n: int, rng: np.random.Generator, *, half_width_km: float = 550000.0,
                half_width_km_s: float = 100.0) -> np.ndarray:
    """The paper's uniform prior box (inertial, Earth-centred) as synodic nondim states (n, 6).

    Inertial axes coincide with the synodic axes at t = 0; ``v_syn = v_in - omega x r``.
    """
    from hpgm_ros.astro.constants import EARTH_MOON as C

    r = rng.uniform(-half_width_km, half_width_km, (n, 3)) / C.length_km
    v = rng.uniform(-half_width_km_s, half_width_km_s, (n, 3)) / C.velocity_km_s
    X = np.empty((n, 6))
    X[:, :3] = r
    X[:, 0] -= C.mu                                  # Earth at (-mu, 0, 0)
    X[:, 3:] = v - np.cross([0.0, 0.0, 1.0], r)      # rotating-frame velocity
    return X


def _solve_ivp_each(X: np.ndarray, t_end: float, method: str, rtol: float, atol: float,
                    max_step: float = np.inf):
    """Carry each row of X alone with solve_ivp; returns final states (n, 6)."""
    from scipy.integrate import solve_ivp

    from hpgm_ros.astro.dynamics import cr3bp_rhs

    out = np.empty_like(X)
    fun = lambda _t, s: cr3bp_rhs(s)  # noqa: E731
    for i, x in enumerate(X):
        sol = solve_ivp(fun, (0.0, t_end), x, method=method, rtol=rtol, atol=atol, max_step=max_step)
        out[i] = sol.y[:, -1] if sol.success else np.nan
    return out


def _rhs_kernel_rate(n: int = 100_000, reps: int = 20) -> float:
    """Particle-RHS evaluations per second of the bare vectorised RHS kernel."""
    from hpgm_ros.astro import dynamics as dyn

    rng = np.random.default_rng(0)
    Y = np.ascontiguousarray(rng.uniform(-1.5, 1.5, (6, n)))
    out = np.empty_like(Y)
    ws = dyn._Workspace(n, stm=False)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    dyn._rhs_soa(Y, out, dyn.EARTH_MOON.mu, ws, n, False)
    t0 = time.perf_counter()
    for _ in range(reps):
        dyn._rhs_soa(Y, out, dyn.EARTH_MOON.mu, ws, n, False)
    return n * reps / (time.perf_counter() - t0)


def bench_propagate(args: argparse.Namespace) -> dict:
    """Batch propagator vs one-by-one solve_ivp: time, RHS rate, accuracy, memory."""
    from hpgm_ros.astro.constants import EARTH_MOON as C
    from hpgm_ros.astro.dynamics import STATUS_NAMES, STATUS_OK, propagate

    sizes = [args.particles] if args.particles else sorted(args.sizes)
    rtol, atol = 1e-10, 1e-12
    results = []
    cases = []
    for n in sizes:
        rng = np.random.default_rng([args.seed, n])
        cases += [(n, "tracking", tracking_cloud(n, rng), rng), (n, "prior", prior_cloud(n, rng), rng)]
    for n, cloud, X, rng in cases:
        ref_sub = None
        for label, horizon_s in HORIZONS_S.items():
            T = horizon_s / C.time_s
            wall, cpu, res = _timed(lambda: propagate(X, 0.0, T, rtol=rtol, atol=atol), args.repeats)
            rss = _peak_rss_mb()
            if ref_sub is None:
                # Subsample among particles that finished (no impacts), same for both horizons.
                ok = np.flatnonzero(res.status == STATUS_OK)
                sub = np.sort(rng.choice(ok, size=min(args.subsample, ok.size), replace=False))
                ref_sub = {}
            m = sub.size
            w_ivp, c_ivp, ivp = _timed(lambda: _solve_ivp_each(X[sub], T, args.ivp_method, rtol, atol), 1)
            # max_step forces a step sequence unlike the tested runs' (which may be one step).
            ref = _solve_ivp_each(X[sub], T, "DOP853", 1e-13, 1e-13, max_step=T / 32)
            ref_sub[label] = ref
            err_batch = np.max(np.linalg.norm(res.states[sub, :3] - ref[:, :3], axis=1)) * C.length_km
            err_ivp = np.max(np.linalg.norm(ivp[:, :3] - ref[:, :3], axis=1)) * C.length_km
            per_batch = wall / n
            per_ivp = w_ivp / m
            counts = np.bincount(res.status, minlength=len(STATUS_NAMES))
            name = f"propagate_{label}" + ("" if cloud == "tracking" else "_prior")
            results.append({
                "name": name,
                "cloud": cloud,
                "horizon_s": horizon_s,
                "particles": n,
                "wall_s": wall,
                "cpu_s": cpu,
                "peak_rss_mb": rss,
                "repeats": args.repeats,
                "rtol": rtol,
                "atol": atol,
                "rhs_evals": res.n_rhs_evals,
                "rhs_evals_per_s": res.n_rhs_evals / wall,
                "iterations": res.n_iterations,
                "steps_mean": float(res.n_steps.mean()),
                "steps_max": int(res.n_steps.max()),
                "status_counts": {STATUS_NAMES[k]: int(v) for k, v in enumerate(counts)},
                "solve_ivp_method": args.ivp_method,
                "solve_ivp_particles": int(m),
                "solve_ivp_wall_s": w_ivp,
                "solve_ivp_cpu_s": c_ivp,
                "solve_ivp_wall_per_particle_s": per_ivp,
                "batch_wall_per_particle_s": per_batch,
                "speedup_per_particle": per_ivp / per_batch,
                "max_pos_err_km_batch": float(err_batch),
                "max_pos_err_km_solve_ivp": float(err_ivp),
                "reference": "solve_ivp DOP853 rtol=atol=1e-13, max_step=horizon/32",
            })
    # the per-particle ratio is quoted at the largest size (batch overheads amortised)
    speedups = [r["speedup_per_particle"] for r in results if r["particles"] == max(sizes)]
    return {
        "results": results,
        # Conservative summary: the smallest per-particle speed ratio over the four cases.
        "propagation_speedup_vs_solve_ivp": float(min(speedups)),
        "propagation_speedup_by_case": {f'{r["name"]}@{r["particles"]}': r["speedup_per_particle"] for r in results},
        "rhs_kernel_evals_per_s": _rhs_kernel_rate(),
    }


def bench_filter(args: argparse.Namespace) -> dict:
    """Filter steps on the NRHO baseline (seed ``--seed``) at each of ``--sizes`` particle counts.

    * ``pgm2_first_update``: the extended PGM-II update of the uniform prior box with the first
      observation (LOS proposal + MCMC + clustering of the ensemble + resampling);
    * ``pgm2_second_update``: propagation over 40 min + clustering + PGM-II update (observation 2);
    * ``cluster``: k-means++ clustering of the propagated particles before observation 3;
    * ``pgm1_update``: propagation over 40 min + clustering + PGM-I (EnKF-type) update (observation 3);
    * ``nrho_pass_hpgm``: the whole 16-observation first pass with H-PGM (one repeat).

    Sizes run in increasing order, so each row's ``peak_rss_mb`` (the process's peak so far) is
    the peak of the largest run up to that row.
    """
    from hpgm_ros.filters.clustering import cluster_particles
    from hpgm_ros.filters.hpgm import Filter, FilterConfig
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=max(args.seed, 1))
    sensor = AzElModel(sc.site, sc.model)
    obs = sc.observations
    results = []
    for n in sorted(args.sizes):
        filt = Filter(FilterConfig(n_particles=n), sensor)

        def rng(k):
            return np.random.default_rng([args.seed, n, k])

        def first():
            return filt.update(filt.initial_state(), obs[0], rng(1))[0]

        wall, cpu, s1 = _timed(first, args.repeats)
        results.append({"name": "pgm2_first_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        wall, cpu, s2 = _timed(lambda: filt.update(s1, obs[1], rng(2))[0], args.repeats)
        results.append({"name": "pgm2_second_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        prop = propagate_eci(s2.particles, s2.t_s, obs[2].t_s, sc.model).states_eci
        wall, cpu, _ = _timed(lambda: cluster_particles(prop, rng(3), n_components=6, min_points=20), args.repeats)
        results.append({"name": "cluster", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        wall, cpu, _ = _timed(lambda: filt.update(s2, obs[2], rng(4))[0], args.repeats)
        results.append({"name": "pgm1_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})

        def whole_pass():
            st, r = filt.initial_state(), rng(5)
            for o in obs:
                st, _ = filt.update(st, o, r)
            return st

        wall, cpu, st = _timed(whole_pass, 1)
        m, P = st.mixture.moment_match()
        e = m - sc.truth_eci(st.t_s)
        results.append({"name": "nrho_pass_hpgm", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb(), "n_observations": len(obs),
                        "final_sigma_pos_km": np.sqrt(np.diag(P)[:3]).tolist(),
                        "final_nees": float(e @ np.linalg.solve(P, e))})
    by = {(r["name"], r["particles"]): r["wall_s"] for r in results}
    scaling = {}
    if 10_000 in args.sizes and 100_000 in args.sizes:
        for name in ("pgm2_first_update", "pgm2_second_update", "cluster", "pgm1_update", "nrho_pass_hpgm"):
            scaling[name] = by[(name, 100_000)] / by[(name, 10_000)]
    return {"results": results, "time_ratio_1e5_vs_1e4": scaling}


def bench_persist(args: argparse.Namespace) -> dict:
    """Tracker persistence (:mod:`hpgm_ros.tracking.persistence`) at each of ``--sizes`` particle counts.

    * ``persist_save``: one snapshot write (encode + SHA-256 + temporary file + fsync + rename of
      the old file to ``.prev`` + rename + directory fsync), the tracker's cost per update;
    * ``persist_load``: read + verify + rebuild the FilterState (start-up);
    * ``journal_append``: one accepted observation appended and fsync'd (cost per observation).

    The state is a posterior ensemble of N particles (N, 6) with int64 labels and a 6-component
    mixture (the PGM-I stage) and 4096 processed-observation ids (a long run's window): file
    size ~ 56 N bytes + 1.1 kB per component + 32 kB. Files go to a
    temporary directory under ``--persist-dir`` (default: the current directory, so the fsync
    cost is the disk's, not a tmpfs's).
    """
    import shutil
    import tempfile

    from hpgm_ros.tracking import persistence as P
    from hpgm_ros.filters.hpgm import FilterState
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.sensors.measurement import AnglesMeasurement

    work = tempfile.mkdtemp(prefix="bench-persist-", dir=args.persist_dir)
    results = []
    try:
        for n in sorted(args.sizes):
            rng = np.random.default_rng([args.seed, n])
            mix = GaussianMixture(np.full(6, 1 / 6), rng.normal(size=(6, 6)) * 1e5,
                                  np.tile(np.diag([1e8, 1e8, 1e8, 1e-2, 1e-2, 1e-2]), (6, 1, 1)))
            st = FilterState(3600.0, 3, rng.normal(size=(n, 6)) * 1e5, rng.integers(0, 6, n), mix)
            ids = tuple(f"{k:016x}" for k in range(4096))  # the tracker's full window of processed ids
            snap = P.Snapshot(st, rng.bit_generator.state, "0" * 64, {"n_received": 4096}, time.time(), ids)
            path = os.path.join(work, f"state-{n}")
            wall, cpu, size = _timed(lambda: P.save_snapshot(path, snap), max(args.repeats, 5))
            results.append({"name": "persist_save", "particles": n, "wall_s": wall, "cpu_s": cpu, "bytes": size,
                            "peak_rss_mb": _peak_rss_mb()})
            wall, cpu, _ = _timed(lambda: P.load_snapshot(path), max(args.repeats, 5))
            results.append({"name": "persist_load", "particles": n, "wall_s": wall, "cpu_s": cpu, "bytes": size,
                            "peak_rss_mb": _peak_rss_mb()})
        journal = P.ObservationJournal(os.path.join(work, "journal"), "0" * 64)
        journal.open()
        entries = iter([P.JournalEntry.of(60.0 * k, 1.7e9 + 60.0 * k,
                                          AnglesMeasurement(60.0 * k, np.array([1.0, 0.5]), np.array([7e-6, 7e-6])))
                        for k in range(1000)])
        wall, cpu, _ = _timed(lambda: journal.append(next(entries)), max(args.repeats, 20))
        journal.close()
        results.append({"name": "journal_append", "wall_s": wall, "cpu_s": cpu, "peak_rss_mb": _peak_rss_mb()})
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {"results": results}


#: name -> benchmark function(args) -> {"results": [...], <summary keys>}.
BENCHMARKS: dict[str, Callable[[argparse.Namespace], dict]] = {
    "propagate": bench_propagate,
    "filter": bench_filter,
    "persist": bench_persist,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", metavar="NAME",
                        help=f"benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    parser.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                        help="write the results as JSON to FILE ('-' or no FILE: stdout; put NAMEs first)")
    parser.add_argument("--particles", type=int, default=None,
                        help="one cloud size for 'propagate' (default: each of --sizes)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats; the median is reported")
    parser.add_argument("--subsample", type=int, default=50,
                        help="particles carried one by one with solve_ivp (default 50)")
    parser.add_argument("--ivp-method", default="DOP853", choices=["DOP853", "RK45"],
                        help="solve_ivp method of the one-by-one baseline (rtol 1e-10, atol 1e-12)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the particle clouds / filter runs")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000],
                        help="particle counts of the benchmarks (default 1e3 1e4 1e5)")
    from hpgm_ros.threads import add_blas_threads_argument
    add_blas_threads_argument(parser)
    parser.add_argument("--persist-dir", default=".",
                        help="directory for the 'persist' benchmark's files (default: current directory)")


def _pools() -> list[dict]:
    """The BLAS/OpenMP pools in force (library, API, threads): what the timings ran with."""
    from hpgm_ros.threads import thread_pools
    return [{k: p.get(k) for k in ("internal_api", "prefix", "num_threads")} for p in thread_pools()]


def _table(doc: dict) -> str:
    head = (f"{'name':<24}{'N':>8}{'wall s':>9}{'cpu s':>9}{'Mrhs/s':>8}{'steps':>7}"
            f"{'ivp s/ptcl':>12}{'speedup':>9}{'err km':>10}{'ivp err km':>11}{'RSS MB':>8}")
    lines = [head, "-" * len(head)]
    for r in doc["results"]:
        if "speedup_per_particle" in r:
            lines.append(
                f"{r['name']:<24}{r['particles']:>8}{r['wall_s']:>9.3f}{r['cpu_s']:>9.3f}"
                f"{r['rhs_evals_per_s'] / 1e6:>8.1f}{r['steps_mean']:>7.1f}"
                f"{r['solve_ivp_wall_per_particle_s']:>12.2e}{r['speedup_per_particle']:>9.0f}"
                f"{r['max_pos_err_km_batch']:>10.1e}{r['max_pos_err_km_solve_ivp']:>11.1e}"
                f"{r['peak_rss_mb']:>8.0f}")
        else:
            lines.append(f"{r['name']:<24}{r.get('particles', ''):>8}{r['wall_s']:>9.3f}{r['cpu_s']:>9.3f}"
                         f"{'':>8}{'':>7}{'':>12}{'':>9}{'':>10}{'':>11}{r['peak_rss_mb']:>8.0f}")
    if "propagation_speedup_vs_solve_ivp" in doc:
        lines.append(f"propagation speed-up vs one-by-one solve_ivp (min over cases): "
                     f"{doc['propagation_speedup_vs_solve_ivp']:.0f}x; bare RHS kernel "
                     f"{doc['rhs_kernel_evals_per_s'] / 1e6:.1f} M particle-RHS/s")
    if doc.get("time_ratio_1e5_vs_1e4"):
        lines.append("time(1e5) / time(1e4): " + ", ".join(f"{k} {v:.1f}x" for k, v in doc["time_ratio_1e5_vs_1e4"].items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    names = args.names or list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        print(f"bench: unknown benchmark(s) {', '.join(unknown)}; choose from {', '.join(BENCHMARKS)}",
              file=sys.stderr)
        return 2
    if (args.particles is not None and args.particles < 1) or args.subsample < 1 or args.repeats < 1 \
            or any(n < 100 for n in args.sizes):
        print("bench: --particles, --subsample and --repeats must be >= 1 and --sizes >= 100", file=sys.stderr)
        return 2
    doc: dict = {
        "benchmarks": names,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpus": os.cpu_count(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "blas_threads": getattr(args, "blas_threads", None),
            "thread_pools": _pools(),
            "platform": platform.platform(),
        },
        "command": " ".join(["python -m hpgm_ros bench", *sys.argv[2:]]) if len(sys.argv) > 1 else None,
        "results": [],
    }
    for name in names:
        out = BENCHMARKS[name](args)
        doc["results"].extend(out.pop("results", []))
        doc.update(out)
    table = _table(doc)
    if args.json == "-":
        print(json.dumps(doc, indent=2))
        print(table, file=sys.stderr)
    else:
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(doc, fh, indent=2)
                fh.write("\n")
        print(table)
    return 0
