#!/usr/bin/env python3
"""The CR3BP tracking cloud carried by heyoka's Taylor integrator (batch mode) beside our numpy and
numba DOP853, on short and long horizons: CPU seconds per particle and the position error against
a tight reference. heyoka is optional (not in requirements.txt); without it the script says so and
exits 0.

    .venv/bin/pip install heyoka==7.13.2      # binary wheel, CPython 3.11-3.13, manylinux_2_28
    nice -n 10 .venv/bin/python scripts/heyoka_compare.py [--particles 20000] [--json out.json]

Same cloud as ``bench propagate``'s tracking cloud (the 9:2 NRHO apolune state + 1,000 km /
10 m/s Gaussian spread, synodic nondimensional), horizons 40 min, 24 h and 7 days. Our backends
run at rtol 1e-10 / atol 1e-12 on one thread; heyoka at tol 1e-10 and 1e-12 in batches of its
recommended SIMD width, one thread, one ``propagate_until`` per batch; with ``--stm`` also the
first-order variational equations (heyoka ``var_ode_sys``, 42 states) on a quarter of the cloud.
Reference: our numba DOP853 at rtol 1e-13 / atol 1e-15 on 100 particles; the error is taken
over the particles that reach the horizon (our integrators stop a particle that hits the Moon;
heyoka, without an event here, carries it on, and its time counts in its cost).
Results: docs/BENCHMARKS.md, "Propagator backends".
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def _cr3bp_system(hy, mu: float):
    x, y, z, vx, vy, vz = hy.make_vars("x", "y", "z", "vx", "vy", "vz")
    r1_3 = ((x + mu) ** 2 + y ** 2 + z ** 2) ** 1.5
    r2_3 = ((x - 1 + mu) ** 2 + y ** 2 + z ** 2) ** 1.5
    return [(x, vx), (y, vy), (z, vz),
            (vx, x + 2 * vy - (1 - mu) * (x + mu) / r1_3 - mu * (x - 1 + mu) / r2_3),
            (vy, y - 2 * vx - (1 - mu) * y / r1_3 - mu * y / r2_3),
            (vz, -(1 - mu) * z / r1_3 - mu * z / r2_3)]


def _heyoka_run(hy, ta, X: np.ndarray, T: float, B: int, stm: bool) -> tuple[np.ndarray, float]:
    n = X.shape[0] - X.shape[0] % B
    out = np.empty((n, 6))
    eye = np.repeat(np.eye(6).reshape(-1, 1), B, axis=1)
    c0 = time.process_time()
    for k in range(0, n, B):
        ta.set_time(np.zeros(B))
        ta.state[:6] = X[k:k + B].T
        if stm:
            ta.state[6:] = eye
        ta.propagate_until(T)
        out[k:k + B] = ta.state[:6].T
    return out, (time.process_time() - c0) / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--stm", action="store_true", help="also time the variational equations (STM)")
    ap.add_argument("--json", default=None, metavar="FILE")
    args = ap.parse_args(argv)
    try:
        import heyoka as hy
    except ImportError:
        print("heyoka is not installed: nothing to compare (pip install heyoka==7.13.2)")
        return 0
    from hpgm_ros.astro.constants import EARTH_MOON as C
    from hpgm_ros.astro.dynamics import STATUS_OK, backend_available, propagate, warm_up
    from hpgm_ros.commands.bench import tracking_cloud

    backends = [b for b in ("numpy", "numba") if backend_available(b)]
    warm_up(backends[-1])
    N = args.particles
    X = tracking_cloud(N, np.random.default_rng(7))
    sub = np.arange(0, N, max(1, N // 100))
    B = hy.recommended_simd_size()
    systems = {False: _cr3bp_system(hy, C.mu)}
    if args.stm:
        systems[True] = hy.var_ode_sys(systems[False], hy.var_args.vars, order=1)
    integrators, build = {}, {}
    for stm, sysd in systems.items():
        for tol in (1e-10, 1e-12):
            st0 = np.zeros((42 if stm else 6, B))
            st0[:6] = X[:B].T
            c0 = time.process_time()
            integrators[stm, tol] = hy.taylor_adaptive_batch(sysd, st0, tol=tol)
            build[f"stm={stm},tol={tol:g}"] = time.process_time() - c0
    rows = []
    for label, horizon_s in (("40min", 2400.0), ("24h", 86400.0), ("7d", 7 * 86400.0)):
        T = horizon_s / C.time_s
        ref = propagate(X[sub], 0.0, T, rtol=1e-13, atol=1e-15, backend=backends[-1])
        ok = ref.status == STATUS_OK
        for stm in systems:
            Xs = X if not stm else X[: N // 4]
            row = {"horizon": label, "stm": stm, "particles": int(Xs.shape[0]), "reaching_horizon": int(ok.sum()),
                   "of_reference": int(ok.size)}
            for b in backends:
                c0 = time.process_time()
                r = propagate(Xs, 0.0, T, rtol=1e-10, atol=1e-12, backend=b, stm=stm)
                row[f"{b}_cpu_per_particle_s"] = (time.process_time() - c0) / Xs.shape[0]
                if not stm:
                    e = np.linalg.norm(r.states[sub][ok, :3] - ref.states[ok, :3], axis=1)
                    row[f"{b}_max_pos_err_km"] = float(e.max() * C.length_km)
            for tol in (1e-10, 1e-12):
                out, per = _heyoka_run(hy, integrators[stm, tol], Xs, T, B, stm)
                key = f"heyoka_tol{tol:g}"
                row[f"{key}_cpu_per_particle_s"] = per
                if not stm:
                    e = np.linalg.norm(out[sub[ok], :3] - ref.states[ok, :3], axis=1)
                    row[f"{key}_max_pos_err_km"] = float(e.max() * C.length_km)
                for b in backends:
                    row[f"{key}_speed_vs_{b}_cpu"] = row[f"{b}_cpu_per_particle_s"] / per
            rows.append(row)
            print(json.dumps(row), flush=True)
    doc = {"heyoka": hy.__version__, "batch_size": B, "build_cpu_s": build, "rows": rows,
           "command": " ".join(["scripts/heyoka_compare.py", *sys.argv[1:]])}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(doc, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
