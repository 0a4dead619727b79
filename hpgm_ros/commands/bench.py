"""``python -m hpgm_ros bench [NAME ...] [--json [FILE|-]]``: named benchmarks.

Benchmarks live in :data:`BENCHMARKS` (name -> function(args) -> dict with a ``results`` list
and any summary keys); ``bench`` with no NAME runs them all.  ``--json`` alone prints the
JSON document to stdout (and the human-readable table to stderr); ``--json FILE`` writes it
to FILE.  Put NAMEs before ``--json`` (``bench propagate --json``).

``persist``: snapshot write/load and journal append costs (see :func:`bench_persist`).

``catalog`` (run alone, not by a bare ``bench``): the catalog under load, with its own options and
JSON contract (:mod:`hpgm_ros.commands.bench_catalog`).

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

In the same run, the tracking cloud is also carried with ephemeris dynamics
(:mod:`hpgm_ros.astro.ephemeris_dynamics`: Earth, Moon, Sun point masses on DE421, GCRS,
same tolerances on the same nondimensional scale): the synodic cloud is placed in the
instantaneous Earth-Moon rotating, pulsating frame of the DE421 Moon at
:data:`EPHEMERIS_EPOCH_JD_TDB` (2027-03-01T00:00 TDB) and carried across 40 min and 24 h
(``propagate_40min_ephemeris`` / ``propagate_24h_ephemeris``), with the same one-by-one
``solve_ivp`` comparison (the tight reference reads the ephemeris file directly instead of the
per-span interpolant).  Summary keys: ``ephemeris_vs_cr3bp_wall_ratio`` (ephemeris wall over
CR3BP wall, per horizon and size; the target is <= 2 at 24 h, 1e5) and
``ephemeris_vs_cr3bp_cpu_ratio`` (the same in CPU time), the bare RHS kernel rates
of both models, and ``ephemeris_body_evals_per_s``: Moon+Sun positions at 1e5 distinct times per
second from ``jplephem`` directly and from the per-span interpolant the RHS uses.

Backends (``--backends``, default all installed; numpy always): every case is timed with each
integrator backend on the same cloud, one after the other, against the same ``solve_ivp``
baseline; numpy rows keep the names above, the others add ``_<backend>``
(``propagate_24h_numba``) and every row has ``backend`` and ``speedup_per_particle_cpu``.
``propagation_speedup_vs_solve_ivp`` is the minimum over the CR3BP cases at the largest size of
the fastest backend per case; ``propagation_speedup_min_all_cases`` includes the ephemeris
cases; ``propagation_speedup_min_by_backend`` / ``..._cpu_min_by_backend`` per backend;
``backend_first_call_s`` the first call (numba: compilation or loading its cache).

``default_backend`` (top level): the backend a filter uses unless told otherwise
(:func:`hpgm_ros.astro.dynamics.default_backend`: ``numba`` where it imports, else ``numpy``;
``default_backend_reason`` says which and why); ``propagation_speedup_min_default_backend`` is
the minimum per-particle speed-up over every case at the largest size with it.

``filter`` runs the filter with the default backend (``--propagator`` picks another); its ``nrho_pass_hpgm`` row has
``profile_s`` / ``profile_cpu_s`` (seconds per stage, :class:`StageProfile`), also collected in
``filter_profile_s``, and ``large_n_threshold`` / ``large_n_shortcuts`` (whether the
large-ensemble shortcuts of ``FilterConfig.large_n_threshold`` were on; ``--large-n-threshold``).
``--propagator-threads M`` runs the numba backend on M threads (``machine.propagator_threads``).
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
#: Epoch (JD TDB) of the ephemeris-dynamics cases: 2027-03-01T00:00 TDB.
EPHEMERIS_EPOCH_JD_TDB = 2461465.5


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


def synodic_to_gcrs_nd(X: np.ndarray, moon_pos_km: np.ndarray, moon_vel_km_s: np.ndarray) -> np.ndarray:
    """Synodic nondim CR3BP states -> GCRS states in the ephemeris integration units.

    The instantaneous rotating, pulsating Earth-Moon frame of the given Moon state: x along the
    Moon, z along its orbital angular momentum, length unit l = |r_M|, angular rate
    w = |r_M x v_M| / l^2; ``r = l R (rho + mu x_hat)``,
    ``v = R (l w (rho' + z_hat x (rho + mu x_hat)) + l' (rho + mu x_hat))``.
    """
    from hpgm_ros.astro import ephemeris_dynamics as ed
    from hpgm_ros.astro.constants import EARTH_MOON as C

    l = float(np.linalg.norm(moon_pos_km))
    h = np.cross(moon_pos_km, moon_vel_km_s)
    xh = moon_pos_km / l
    zh = h / np.linalg.norm(h)
    R = np.stack([xh, np.cross(zh, xh), zh], axis=1)     # columns: frame axes in GCRS
    w = float(np.linalg.norm(h)) / l**2
    ldot = float(moon_pos_km @ moon_vel_km_s) / l
    rho = X[:, :3] + np.array([C.mu, 0.0, 0.0])          # Earth-centred, rotating axes
    v_rot = X[:, 3:] + np.cross([0.0, 0.0, 1.0], rho)
    out = np.empty_like(X)
    out[:, :3] = (l * rho) @ R.T / ed.LENGTH_UNIT_KM
    out[:, 3:] = (l * w * v_rot + ldot * rho) @ R.T / ed.VELOCITY_UNIT_KM_S
    return out


def _solve_ivp_each(X: np.ndarray, t_end: float, method: str, rtol: float, atol: float,
                    max_step: float = np.inf, fun=None):
    """Carry each row of X alone with solve_ivp (CR3BP unless ``fun(t, s)``); final states (n, 6)."""
    from scipy.integrate import solve_ivp

    from hpgm_ros.astro.dynamics import cr3bp_rhs

    out = np.empty_like(X)
    if fun is None:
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
    ws = dyn.Workspace(n, stm=False)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    dyn.rhs_soa(Y, out, dyn.EARTH_MOON.mu, ws, n, False)
    t0 = time.perf_counter()
    for _ in range(reps):
        dyn.rhs_soa(Y, out, dyn.EARTH_MOON.mu, ws, n, False)
    return n * reps / (time.perf_counter() - t0)


def _ephemeris_kernel_rate(n: int = 100_000, reps: int = 20) -> float:
    """Particle-RHS evaluations per second of the bare ephemeris RHS kernel (distinct times)."""
    from hpgm_ros.astro import ephemeris_dynamics as ed

    rng = np.random.default_rng(0)
    m = ed.EphemerisRHS(EPHEMERIS_EPOCH_JD_TDB)
    t_end = 86400.0 / ed.TIME_UNIT_S
    m.prepare(0.0, t_end)
    Y = np.ascontiguousarray(rng.uniform(-1.5, 1.5, (6, n)))
    t = rng.uniform(0.0, t_end, n)
    out = np.empty_like(Y)
    ws = m.workspace(n, False)
    ws.r1min[:] = np.inf
    ws.r2min[:] = np.inf
    m(t, Y, out, ws, n, False)
    t0 = time.perf_counter()
    for _ in range(reps):
        m(t, Y, out, ws, n, False)
    return n * reps / (time.perf_counter() - t0)


def _ephemeris_body_rates(n: int = 100_000) -> dict:
    """Moon+Sun positions per second at n distinct epochs across 24 h: jplephem directly vs
    the per-span interpolant the ephemeris RHS uses (which also carries the indirect term)."""
    from hpgm_ros.astro import ephemeris_dynamics as ed
    from hpgm_ros.astro.ephemeris import de421

    eph = de421()
    t = np.random.default_rng(1).uniform(0.0, 86400.0, n)
    w, _, _ = _timed(lambda: eph.moon_sun_gcrs_km(EPHEMERIS_EPOCH_JD_TDB, t), 3)
    m = ed.EphemerisRHS(EPHEMERIS_EPOCH_JD_TDB)
    m.prepare(0.0, 86400.0 / ed.TIME_UNIT_S)
    it = m.interp
    tn = t / ed.TIME_UNIT_S
    out, basis = np.empty((it.n_rows, n)), np.empty((it.degree + 1, n))
    wi, _, _ = _timed(lambda: [it.positions(tn, out, basis) for _ in range(10)], 3)
    return {"jplephem": n / w, "interpolant": 10 * n / wi, "interpolant_degree": it.degree,
            "interpolant_max_error_km": it.max_error_km}


def bench_propagate(args: argparse.Namespace) -> dict:
    """Batch propagator vs one-by-one solve_ivp: time, RHS rate, accuracy, memory (CR3BP and
    ephemeris dynamics)."""
    from hpgm_ros.astro import ephemeris_dynamics as ed
    from hpgm_ros.astro.constants import EARTH_MOON as C
    from hpgm_ros.astro.dynamics import STATUS_NAMES, STATUS_OK, backend_available, default_backend, propagate
    from hpgm_ros.astro.ephemeris import de421

    sizes = [args.particles] if args.particles else sorted(args.sizes)
    rtol, atol = 1e-10, 1e-12
    # numpy (the default backend) always runs: the ephemeris/CR3BP ratios and old names use it
    backends = [b for b in dict.fromkeys(["numpy", *args.backends]) if backend_available(b)]
    warm = {}
    for b in backends:   # first call: numba compiles its kernel (or loads it from the cache)
        w0 = time.perf_counter()
        propagate(tracking_cloud(4, np.random.default_rng(0)), 0.0, 0.01, backend=b, stm=False)
        propagate(tracking_cloud(4, np.random.default_rng(0)), 0.0, 0.01, backend=b, stm=True)
        warm[b] = time.perf_counter() - w0
    results = []
    cases = []
    moon = de421().moon_gcrs(EPHEMERIS_EPOCH_JD_TDB)
    eph_model = ed.EphemerisRHS(EPHEMERIS_EPOCH_JD_TDB)
    eph_direct = ed.EphemerisRHS(EPHEMERIS_EPOCH_JD_TDB, bodies="jplephem")
    eph_fun = lambda t, s: ed.ephemeris_rhs(s, t, eph_model)  # noqa: E731
    eph_ref_fun = lambda t, s: ed.ephemeris_rhs(s, t, eph_direct)  # noqa: E731
    for n in sizes:
        rng = np.random.default_rng([args.seed, n])
        Xt = tracking_cloud(n, rng)
        cases += [(n, "tracking", Xt, rng, "cr3bp"), (n, "prior", prior_cloud(n, rng), rng, "cr3bp"),
                  (n, "tracking", synodic_to_gcrs_nd(Xt, *moon), np.random.default_rng([args.seed, n, 1]),
                   "ephemeris")]
    for n, cloud, X, rng, dyn in cases:
        ref_sub = None
        for label, horizon_s in HORIZONS_S.items():
            T = horizon_s / C.time_s
            if dyn == "cr3bp":
                def run_batch(b, X=X, T=T):
                    return propagate(X, 0.0, T, rtol=rtol, atol=atol, backend=b)
                fun = ref_fun = None
            else:
                def run_batch(b, X=X, T=T):
                    return ed.propagate(X, 0.0, T, model=eph_model, rtol=rtol, atol=atol, backend=b)
                fun, ref_fun = eph_fun, eph_ref_fun
            # every backend on the same cloud, one after the other (same load, same run)
            timed = {b: _timed(lambda b=b: run_batch(b), args.repeats) + (_peak_rss_mb(),) for b in backends}
            wall, cpu, res, rss = timed[backends[0]]
            if ref_sub is None:
                # Subsample among particles that finished (no impacts), same for both horizons.
                ok = np.flatnonzero(res.status == STATUS_OK)
                sub = np.sort(rng.choice(ok, size=min(args.subsample, ok.size), replace=False))
                ref_sub = {}
            m = sub.size
            w_ivp, c_ivp, ivp = _timed(lambda X=X, sub=sub, T=T, fun=fun: _solve_ivp_each(X[sub], T, args.ivp_method, rtol, atol,
                                                                           fun=fun), 1)
            # max_step forces a step sequence unlike the tested runs' (which may be one step).
            ref = _solve_ivp_each(X[sub], T, "DOP853", 1e-13, 1e-13, max_step=T / 32, fun=ref_fun)
            ref_sub[label] = ref
            err_ivp = np.max(np.linalg.norm(ivp[:, :3] - ref[:, :3], axis=1)) * C.length_km
            per_ivp = w_ivp / m
            for b in backends:
                wall, cpu, res, rss = timed[b]
                err_batch = np.max(np.linalg.norm(res.states[sub, :3] - ref[:, :3], axis=1)) * C.length_km
                per_batch = wall / n
                counts = np.bincount(res.status, minlength=len(STATUS_NAMES))
                name = f"propagate_{label}" + ("" if cloud == "tracking" else "_prior") \
                      + ("_ephemeris" if dyn == "ephemeris" else "") + ("" if b == "numpy" else f"_{b}")
                results.append({
                    "name": name,
                    "backend": b,
                    "dynamics": dyn,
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
                    # the same in CPU time (on a shared machine the wall ratio carries the load)
                    "speedup_per_particle_cpu": (c_ivp / m) / (cpu / n) if cpu > 0 else float("inf"),
                    "max_pos_err_km_batch": float(err_batch),
                    "max_pos_err_km_solve_ivp": float(err_ivp),
                    "reference": "solve_ivp DOP853 rtol=atol=1e-13, max_step=horizon/32"
                                 + (" (ephemeris read directly with jplephem)" if dyn == "ephemeris" else ""),
                })
                if dyn == "ephemeris":
                    results[-1]["epoch_jd_tdb"] = EPHEMERIS_EPOCH_JD_TDB
                    results[-1]["ephemeris"] = de421().name
    # the per-particle ratio is quoted at the largest size (batch overheads amortised)
    top = [r for r in results if r["particles"] == max(sizes)]
    case = lambda r: r["name"][: -len(r["backend"]) - 1] if r["backend"] != "numpy" else r["name"]  # noqa: E731
    best = {}
    for r in top:
        best[case(r)] = max(best.get(case(r), 0.0), r["speedup_per_particle"])
    by_backend = {b: float(min(r["speedup_per_particle"] for r in top if r["backend"] == b)) for b in backends}
    by = {(r["name"], r["particles"]): r for r in results}
    ratio = {f"propagate_{h}@{n}": by[(f"propagate_{h}_ephemeris", n)]["wall_s"] / by[(f"propagate_{h}", n)]["wall_s"]
             for n in sizes for h in HORIZONS_S}
    cpu_ratio = {f"propagate_{h}@{n}": by[(f"propagate_{h}_ephemeris", n)]["cpu_s"] / by[(f"propagate_{h}", n)]["cpu_s"]
                 for n in sizes for h in HORIZONS_S}
    return {
        "results": results,
        # Conservative summary: the smallest per-particle speed ratio over the CR3BP cases at
        # the largest size, each case with its fastest backend (the ``propagator`` to pick).
        "propagation_speedup_vs_solve_ivp": float(min(v for k, v in best.items() if "ephemeris" not in k)),
        # ... over every case (CR3BP and ephemeris), fastest backend per case; per backend.
        "propagation_speedup_min_all_cases": float(min(best.values())),
        "propagation_speedup_min_by_backend": by_backend,
        "propagation_speedup_min_default_backend": by_backend.get(default_backend()),
        "propagation_speedup_cpu_min_by_backend": {
            b: float(min(r["speedup_per_particle_cpu"] for r in top if r["backend"] == b)) for b in backends},
        "backends": backends,
        "backend_first_call_s": warm,
        "propagation_speedup_by_case": {f'{r["name"]}@{r["particles"]}': r["speedup_per_particle"] for r in results},
        "rhs_kernel_evals_per_s": _rhs_kernel_rate(),
        # whole-integration rates (RHS evaluations / wall, stage arithmetic included), per backend
        "rhs_evals_per_s_by_backend": {b: {f'{case(r)}@{r["particles"]}': r["rhs_evals_per_s"]
                                          for r in results if r["backend"] == b} for b in backends},
        "ephemeris_rhs_kernel_evals_per_s": _ephemeris_kernel_rate(),
        "ephemeris_vs_cr3bp_wall_ratio": ratio,
        # CPU time too: on a shared machine the wall ratio mostly measures the neighbours.
        "ephemeris_vs_cr3bp_cpu_ratio": cpu_ratio,
        "ephemeris_body_evals_per_s": _ephemeris_body_rates(),
    }


def bench_filter(args: argparse.Namespace) -> dict:
    """Filter steps on the NRHO baseline (seed ``--seed``) at each of ``--sizes`` particle counts.

    * ``pgm2_first_update``: the extended PGM-II update of the uniform prior box with the first
      observation (LOS proposal + MCMC + clustering of the ensemble + resampling);
    * ``pgm2_second_update``: propagation over 40 min + clustering + PGM-II update (observation 2);
    * ``cluster``: k-means++ clustering of the propagated particles before observation 3;
    * ``pgm1_update``: propagation over 40 min + clustering + PGM-I (EnKF-type) update (observation 3);
    * ``nrho_pass_hpgm``: the whole 16-observation first pass with H-PGM through the tracking
      session (:class:`~hpgm_ros.tracking.session.TrackingSession`, no metrics), run
      ``--repeats`` times from the same generator: ``wall_s`` / ``cpu_s`` and the profiles are
      those of the median pass by wall (the lower middle one for an even count),
      ``wall_s_passes`` / ``cpu_s_passes`` every pass's, ``passes_identical`` whether every
      pass ended on the same particles and mixture.

    Sizes run in increasing order, so each row's ``peak_rss_mb`` (the process's peak so far) is
    the peak of the largest run up to that row.
    """
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.filters.clustering import cluster_particles
    from hpgm_ros.filters.hpgm import Filter, FilterConfig
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    sc = build_scenario("nrho", seed=max(args.seed, 1))
    sensor = AzElModel(sc.site, sc.model)
    obs = sc.observations
    results = []
    for n in sorted(args.sizes):
        # the paper's H-PGM pass (the timings the issues quote), not the default hpgm-refine
        filt = Filter(FilterConfig(method="hpgm", n_particles=n, propagator=_filter_backend(args),
                                   **({} if args.large_n_threshold is None else
                                      {"large_n_threshold": args.large_n_threshold})), sensor)

        def rng(k, n=n):
            return np.random.default_rng([args.seed, n, k])

        def first(filt=filt):
            return filt.update(filt.initial_state(), obs[0], rng(1))[0]

        wall, cpu, s1 = _timed(first, args.repeats)
        results.append({"name": "pgm2_first_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        wall, cpu, s2 = _timed(lambda filt=filt, s1=s1: filt.update(s1, obs[1], rng(2))[0], args.repeats)
        results.append({"name": "pgm2_second_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        prop = propagate_eci(s2.particles, s2.t_s, obs[2].t_s, sc.model).states_eci
        wall, cpu, _ = _timed(lambda prop=prop: cluster_particles(prop, rng(3), n_components=6, min_points=20),
                              args.repeats)
        results.append({"name": "cluster", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})
        wall, cpu, _ = _timed(lambda filt=filt, s2=s2: filt.update(s2, obs[2], rng(4))[0], args.repeats)
        results.append({"name": "pgm1_update", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "peak_rss_mb": _peak_rss_mb()})

        def whole_pass(filt=filt):  # the tracking loop the node and the studies run (no metrics)
            session = TrackingSession(filt, rng(5))
            session.run(obs)
            session.close()
            return session

        # the pass ``--repeats`` times (each from the same generator, so the same result), each with
        # its own stage profile; the row is the median pass by wall (the lower middle one when
        # the count is even), with every pass's wall and CPU beside it
        passes = []
        for _ in range(args.repeats):
            with StageProfile() as prof:
                wall, cpu, session = _timed(whole_pass, 1)
            passes.append((wall, cpu, prof, session))
        order = sorted(range(len(passes)), key=lambda i: passes[i][0])
        wall, cpu, prof, session = passes[order[(len(passes) - 1) // 2]]
        st = session.state
        m, P = st.mixture.moment_match()
        e = m - sc.truth_eci(st.t_s)
        # metrics are not part of the pass (no metrics generator): one evaluation of the final
        # posterior, as `experiment` runs after every update, timed on its own
        w0 = time.perf_counter()
        msession = TrackingSession(filt, rng(6), metrics_rng=rng(7))
        msession.metrics_of(st)
        msession.close()
        profile = prof.exclusive_s(wall)
        profile["metrics_per_update"] = time.perf_counter() - w0
        results.append({"name": "nrho_pass_hpgm", "particles": n, "wall_s": wall, "cpu_s": cpu,
                        "repeats": len(passes), "wall_s_passes": [p[0] for p in passes],
                        "cpu_s_passes": [p[1] for p in passes],
                        "passes_identical": all(_same_final(p[3].state, st) for p in passes),
                        "peak_rss_mb": _peak_rss_mb(), "n_observations": len(obs),
                        "propagator": filt.config.propagator,
                        "large_n_threshold": filt.config.large_n_threshold,
                        "large_n_shortcuts": filt.config.ensemble().large,
                        "profile_s": profile, "profile_cpu_s": prof.exclusive_s(cpu, cpu=True),
                        "profile_calls": dict(prof.calls),
                        "final_sigma_pos_km": np.sqrt(np.diag(P)[:3]).tolist(),
                        "final_nees": float(e @ np.linalg.solve(P, e))})
    by = {(r["name"], r["particles"]): r["wall_s"] for r in results}
    scaling = {}
    if 10_000 in args.sizes and 100_000 in args.sizes:
        for name in ("pgm2_first_update", "pgm2_second_update", "cluster", "pgm1_update", "nrho_pass_hpgm"):
            scaling[name] = by[(name, 100_000)] / by[(name, 10_000)]
    return {"results": results, "time_ratio_1e5_vs_1e4": scaling,
            "filter_profile_s": {f'nrho_pass_hpgm@{r["particles"]}': r["profile_s"]
                                 for r in results if r["name"] == "nrho_pass_hpgm"}}


def _same_final(a, b) -> bool:
    """Whether two filter states hold the same particles, weights and mixture, bit for bit."""
    if a.t_s != b.t_s or not np.array_equal(a.particles, b.particles):
        return False
    ma, mb = a.mixture, b.mixture
    return all(np.array_equal(getattr(ma, k), getattr(mb, k)) for k in ("weights", "means", "covs"))


class StageProfile:
    """Wall time per filter stage over a block of code, by wrapping the stage functions where the
    filter looks them up (module attributes), exclusive of nested stages.

    Stages: ``propagation`` (:func:`~hpgm_ros.astro.propagation.propagate_eci` as the stages
    call it), ``clustering`` (:func:`~hpgm_ros.filters.clustering.cluster_particles`),
    ``mcmc`` (:func:`~hpgm_ros.filters.mcmc.run_chains`), ``pgm2_update`` (the rest of
    :func:`~hpgm_ros.filters.pgm2.pgm2_update`: LOS proposals, likelihoods, evidence,
    resampling), ``pgm1_update`` (:func:`~hpgm_ros.filters.pgm1.pgm1_update`) and ``metrics``
    (:func:`~hpgm_ros.filters.metrics.step_metrics`); :meth:`exclusive_s` adds ``other``
    (wall minus the stages: bookkeeping, custody, priors, fusion).
    """

    TARGETS = (("hpgm_ros.filters.stages", "propagate_eci", "propagation"),
               ("hpgm_ros.filters.stages", "cluster_particles", "clustering"),
               ("hpgm_ros.filters.pgm2", "cluster_particles", "clustering"),
               ("hpgm_ros.filters.pgm2", "run_chains", "mcmc"),
               ("hpgm_ros.filters.stages", "pgm2_update", "pgm2_update"),
               ("hpgm_ros.filters.stages", "pgm1_update", "pgm1_update"),
               ("hpgm_ros.tracking.session", "step_metrics", "metrics"))

    def __init__(self):
        self.total = {}
        self.total_cpu = {}
        self.calls = {}
        self._stack = []
        self._saved = []

    def _wrap(self, fn, stage):
        def timed(*a, **kw):
            self._stack.append([0.0, 0.0])
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                dt, dc = time.perf_counter() - t0, time.process_time() - c0
                inner = self._stack.pop()
                self.total[stage] = self.total.get(stage, 0.0) + dt - inner[0]
                self.total_cpu[stage] = self.total_cpu.get(stage, 0.0) + dc - inner[1]
                self.calls[stage] = self.calls.get(stage, 0) + 1
                if self._stack:
                    self._stack[-1][0] += dt
                    self._stack[-1][1] += dc
        return timed

    def __enter__(self):
        import importlib
        for mod_name, attr, stage in self.TARGETS:
            mod = importlib.import_module(mod_name)
            fn = getattr(mod, attr)
            self._saved.append((mod, attr, fn))
            setattr(mod, attr, self._wrap(fn, stage))
        return self

    def __exit__(self, *exc):
        for mod, attr, fn in reversed(self._saved):
            setattr(mod, attr, fn)
        self._saved.clear()
        return False

    STAGES = ("propagation", "clustering", "mcmc", "pgm2_update", "pgm1_update", "metrics")

    def exclusive_s(self, wall_s: float, cpu: bool = False) -> dict:
        """Seconds per stage (exclusive of nested stages) and ``other`` = total - their sum;
        ``cpu``: process CPU seconds instead of wall (``wall_s`` is then the CPU total)."""
        total = self.total_cpu if cpu else self.total
        out = {k: total.get(k, 0.0) for k in self.STAGES}
        out["other"] = wall_s - sum(out.values())
        return out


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

    from hpgm_ros.filters.hpgm import FilterState
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.tracking import persistence as P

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
            wall, cpu, size = _timed(lambda path=path, snap=snap: P.save_snapshot(path, snap), max(args.repeats, 5))
            results.append({"name": "persist_save", "particles": n, "wall_s": wall, "cpu_s": cpu, "bytes": size,
                            "peak_rss_mb": _peak_rss_mb()})
            wall, cpu, _ = _timed(lambda path=path: P.load_snapshot(path), max(args.repeats, 5))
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
    from hpgm_ros.astro.dynamics import BACKENDS
    parser.add_argument("--backends", nargs="+", default=list(BACKENDS), choices=BACKENDS,
                        help="integrator backends 'propagate' times on the same clouds in one run "
                             "(numpy always; numba where installed; default: all)")
    parser.add_argument("--propagator", default=None, choices=BACKENDS,
                        help="integrator backend of the filter in 'filter' (FilterConfig.propagator; "
                             "default: the default backend, numba where it imports)")
    parser.add_argument("--large-n-threshold", type=int, default=None, metavar="N",
                        help="FilterConfig.large_n_threshold of 'filter' (default: the FilterConfig default, "
                             "50000; above it the large-ensemble shortcuts are on)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000],
                        help="particle counts of the benchmarks (default 1e3 1e4 1e5)")
    from hpgm_ros.threads import add_blas_threads_argument
    add_blas_threads_argument(parser)
    parser.add_argument("--persist-dir", default=".",
                        help="directory for the 'persist' benchmark's files (default: current directory)")
    from hpgm_ros.commands.bench_catalog import add_catalog_arguments
    add_catalog_arguments(parser)


def _filter_backend(args: argparse.Namespace) -> str:
    """The filter's propagator in 'filter': ``--propagator``, else the default backend."""
    from hpgm_ros.astro.dynamics import default_backend
    return args.propagator or default_backend()


def _propagator_threads() -> int:
    """Threads of the compiled (numba) propagator in force (``--propagator-threads``)."""
    from hpgm_ros.threads import propagator_threads
    return propagator_threads()


def _pools() -> list[dict]:
    """The BLAS/OpenMP pools in force (library, API, threads): what the timings ran with."""
    from hpgm_ros.threads import thread_pools
    return [{k: p.get(k) for k in ("internal_api", "prefix", "num_threads")} for p in thread_pools()]


def _table(doc: dict) -> str:
    head = (f"{'name':<28}{'N':>8}{'wall s':>9}{'cpu s':>9}{'Mrhs/s':>8}{'steps':>7}"
            f"{'ivp s/ptcl':>12}{'speedup':>9}{'err km':>10}{'ivp err km':>11}{'RSS MB':>8}")
    lines = [head, "-" * len(head)]
    for r in doc["results"]:
        if "speedup_per_particle" in r:
            lines.append(
                f"{r['name']:<28}{r['particles']:>8}{r['wall_s']:>9.3f}{r['cpu_s']:>9.3f}"
                f"{r['rhs_evals_per_s'] / 1e6:>8.1f}{r['steps_mean']:>7.1f}"
                f"{r['solve_ivp_wall_per_particle_s']:>12.2e}{r['speedup_per_particle']:>9.0f}"
                f"{r['max_pos_err_km_batch']:>10.1e}{r['max_pos_err_km_solve_ivp']:>11.1e}"
                f"{r['peak_rss_mb']:>8.0f}")
        else:
            lines.append(f"{r['name']:<28}{r.get('particles', ''):>8}{r['wall_s']:>9.3f}{r['cpu_s']:>9.3f}"
                         f"{'':>8}{'':>7}{'':>12}{'':>9}{'':>10}{'':>11}{r['peak_rss_mb']:>8.0f}")
    if "propagation_speedup_vs_solve_ivp" in doc:
        lines.append(f"propagation speed-up vs one-by-one solve_ivp (min over cases): "
                     f"{doc['propagation_speedup_vs_solve_ivp']:.0f}x; bare RHS kernel "
                     f"{doc['rhs_kernel_evals_per_s'] / 1e6:.1f} M particle-RHS/s")
    if "ephemeris_vs_cr3bp_wall_ratio" in doc:
        cpu = doc.get("ephemeris_vs_cr3bp_cpu_ratio", {})
        lines.append("ephemeris / CR3BP wall (cpu): " + ", ".join(
            f"{k} {v:.2f}x ({cpu.get(k, float('nan')):.2f}x)" for k, v in doc["ephemeris_vs_cr3bp_wall_ratio"].items())
            + f"; bare ephemeris RHS kernel {doc['ephemeris_rhs_kernel_evals_per_s'] / 1e6:.1f} M particle-RHS/s")
        b = doc["ephemeris_body_evals_per_s"]
        lines.append(f"Moon+Sun at distinct epochs: jplephem {b['jplephem'] / 1e6:.2f} M/s, "
                     f"interpolant {b['interpolant'] / 1e6:.1f} M/s (degree {b['interpolant_degree']})")
    for key, prof in doc.get("filter_profile_s", {}).items():
        lines.append(f"{key} per stage (s): " + ", ".join(f"{k} {v:.2f}" for k, v in prof.items()))
    if doc.get("time_ratio_1e5_vs_1e4"):
        lines.append("time(1e5) / time(1e4): " + ", ".join(f"{k} {v:.1f}x" for k, v in doc["time_ratio_1e5_vs_1e4"].items()))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.names and args.names[0] == "catalog":   # its own contract (hpgm_ros.commands.bench_catalog)
        if len(args.names) > 1:
            print("bench: 'catalog' runs alone", file=sys.stderr)
            return 2
        from hpgm_ros.commands.bench_catalog import run_catalog
        return run_catalog(args)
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
    from hpgm_ros.astro.dynamics import default_backend, default_backend_reason

    doc: dict = {
        "benchmarks": names,
        # the propagator a filter uses unless told otherwise (numba where it imports; numpy is
        # the fallback, and the reason says so)
        "default_backend": default_backend(),
        "default_backend_reason": default_backend_reason(),
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpus": os.cpu_count(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "blas_threads": getattr(args, "blas_threads", None),
            "propagator_threads": _propagator_threads(),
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
            from hpgm_ros.fileio import safe_write_text

            safe_write_text(args.json, json.dumps(doc, indent=2) + "\n")
        print(table)
    return 0
