#!/usr/bin/env python3
"""Load test of the catalog: many objects, several sites, one observation per object per site per minute.

    nice -n 10 python scripts/catalog_load.py --particles 10000 --objects 10 --minutes 30 [--method M] [--json F]

Objects: the three paper trajectories' states at t = 0 (NRHO, butterfly, L2 approach), object i
being trajectory i mod 3 displaced by N(0, 3000 km) per position axis and N(0, 5 m/s) per velocity
axis (``--seed``), each propagated with the CR3BP of the default frame model.  Sites: College
Station, Teide, Siding Spring, observing every object once a minute at offsets 0, 20, 40 s (so
every batch is one site's epoch, 1.5 arcsec noise).  Visibility is ignored (every object is
observed from every site at every minute, the manager's elevation mask off): a load test, the
worst case.

The batches go through :class:`hpgm_ros.tracking.catalog.Catalog` (association, initiation,
one tracking session per track; no persistence) back to back.  Each batch's cost is measured as
CPU time of the process (``time.process_time``: one thread, ``OMP_NUM_THREADS=1``; what the
batch takes on an otherwise idle core) and wall time (under whatever else runs on the machine).
Real time is replayed from those costs with one worker: batch k arrives at its sensor epoch,
starts when it has arrived and the previous batch is done, and its **latency** is its end minus
its arrival.  The catalog keeps up when the latency stays bounded, i.e. when the cost of a
minute of data is below 60 s in the steady state (after ``--warmup`` minutes, which holds the
initiation: every track's PGM-II updates).  Printed per particle count: tracks confirmed, cost
per minute of data (mean, steady state), latency mean / max (CPU-based and wall-based), and the
particle count at which a minute of data would cost 60 s (linear in particles from the measured
steady-state cost).
"""
from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from hpgm_ros.analysis.experiment import build_config
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import FrameModel
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.hpgm import METHODS
from hpgm_ros.scenarios.multi import SITES
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.catalog import Catalog, CatalogConfig
from hpgm_ros.tracking.tracks import TrackManagerConfig

SITE_OFFSETS_S = {"college_station": 0.0, "teide": 20.0, "siding_spring": 40.0}


def load_batches(n_objects: int, minutes: int, seed: int, model: FrameModel, sigma_arcsec: float = 1.5):
    """[(t_s, site_name, [AnglesMeasurement])] in epoch order, and the truths (n_objects, 6) at t = 0."""
    rng = np.random.default_rng(seed)
    base = [build_scenario(name, model=model).truth_eci(0.0) for name in ("nrho", "butterfly", "l2")]
    x0 = np.array([base[i % 3] for i in range(n_objects)], dtype=float)
    x0[:, :3] += rng.normal(0.0, 3000.0, (n_objects, 3))
    x0[:, 3:] += rng.normal(0.0, 0.005, (n_objects, 3))
    epochs = sorted((60.0 * k + off, name) for k in range(minutes) for name, off in SITE_OFFSETS_S.items())
    sig = sigma_arcsec * ARCSEC_RAD
    out, x, t = [], x0.copy(), 0.0
    for t_s, name in epochs:
        if t_s != t:
            prop = propagate_eci(x, t, t_s, model)
            x, t = prop.states_eci, t_s
        site = SITES[name]
        z = AzElModel(site, model).predict(x, t_s) + rng.normal(0.0, sig, (n_objects, 2))
        z[:, 0] %= 2.0 * math.pi
        ms = [AnglesMeasurement(t_s, zi, (sig, sig), site=site) for zi in z[rng.permutation(n_objects)]]
        out.append((t_s, name, ms))
    return out, x0


def replay_latency(arrivals: np.ndarray, costs: np.ndarray) -> np.ndarray:
    """Latency of each batch (s) with one worker: start = max(arrival, previous end)."""
    end = -math.inf
    lat = np.empty_like(costs)
    for k, (a, c) in enumerate(zip(arrivals, costs, strict=True)):
        end = max(a, end) + c
        lat[k] = end - a
    return lat


def run_one(particles: int, batches, model, seed: int, warmup_min: float, predict_particles: int,
            method: str = "hpgm-refine") -> dict:
    cfg = build_config(method, particles, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    sites = {name: SITES[name] for name in SITE_OFFSETS_S}
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0), predict_particles=predict_particles)
    cat = Catalog(cfg, model, sites, config=ccfg, seed=np.random.SeedSequence(seed).spawn(3)[0])
    t_cpu, t_wall, arrivals = [], [], []
    for t_s, _name, ms in batches:
        c0, w0 = time.process_time(), time.perf_counter()
        for m in ms:
            cat.submit(m)
        cat.flush()
        t_cpu.append(time.process_time() - c0)
        t_wall.append(time.perf_counter() - w0)
        arrivals.append(t_s)
    cat.close()
    arr, cpu, wall = np.array(arrivals), np.array(t_cpu), np.array(t_wall)
    steady = arr >= 60.0 * warmup_min
    minutes_steady = max((arr[steady].max() - arr[steady].min() + 60.0) / 60.0, 1e-9) if steady.any() else math.nan
    lat_cpu, lat_wall = replay_latency(arr, cpu), replay_latency(arr, wall)
    per_min = float(cpu[steady].sum() / minutes_steady) if steady.any() else math.nan
    st = cat.status()
    return {"method": method, "particles": particles, "batches": len(batches),
            "observations": int(sum(len(b[2]) for b in batches)),
            "confirmed": st["n_confirmed"], "tentative": st["n_tentative"],
            "tracks_started": cat.manager._track_ss.n_children_spawned,
            "cpu_total_s": float(cpu.sum()), "wall_total_s": float(wall.sum()),
            "cpu_per_minute_steady_s": per_min,
            "wall_per_minute_steady_s": float(wall[steady].sum() / minutes_steady) if steady.any() else math.nan,
            "batch_cpu_max_s": float(cpu.max()), "batch_cpu_steady_max_s": float(cpu[steady].max()),
            "latency_cpu_mean_s": float(lat_cpu.mean()), "latency_cpu_max_s": float(lat_cpu.max()),
            "latency_cpu_steady_mean_s": float(lat_cpu[steady].mean()),
            "latency_cpu_last_s": float(lat_cpu[-1]),
            "latency_wall_mean_s": float(lat_wall.mean()), "latency_wall_max_s": float(lat_wall.max()),
            "latency_wall_last_s": float(lat_wall[-1]),
            "keeps_up_cpu": bool(per_min < 60.0),
            "break_even_particles": int(particles * 60.0 / per_min) if per_min > 0 else None}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", default="10000", help="comma-separated particle counts per track")
    ap.add_argument("--objects", type=int, default=10)
    ap.add_argument("--minutes", type=int, default=30, help="minutes of observations")
    ap.add_argument("--warmup", type=float, default=10.0, help="minutes left out of the steady state")
    ap.add_argument("--predict-particles", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--method", choices=METHODS, default="hpgm-refine",
                    help="filter method of every track (default hpgm-refine, the catalog's)")
    ap.add_argument("--json", help="write the results to this file")
    args = ap.parse_args()
    model = FrameModel()
    batches, _ = load_batches(args.objects, args.minutes, args.seed, model)
    rows = []
    for n in (int(v) for v in args.particles.split(",")):
        r = run_one(n, batches, model, args.seed, args.warmup, args.predict_particles, args.method)
        rows.append(r)
        print(json.dumps(r), flush=True)
    print(f"\n{args.method}, {args.objects} objects, 3 sites, 1 observation per object per site per minute, {args.minutes} min "
          f"({len(batches)} batches); steady state after {args.warmup:g} min")
    for r in rows:
        print(f"  {r['particles']:>6} particles/track: {r['confirmed']} confirmed, {r['tentative']} tentative; "
              f"CPU per minute of data {r['cpu_per_minute_steady_s']:.1f} s (wall {r['wall_per_minute_steady_s']:.1f} s); "
              f"latency (CPU replay) mean {r['latency_cpu_mean_s']:.1f} s, max {r['latency_cpu_max_s']:.1f} s, "
              f"steady mean {r['latency_cpu_steady_mean_s']:.1f} s, last {r['latency_cpu_last_s']:.1f} s; "
              f"(wall replay) mean {r['latency_wall_mean_s']:.1f} s, max {r['latency_wall_max_s']:.1f} s; "
              f"keeps up: {'yes' if r['keeps_up_cpu'] else 'NO'}; 60 s per minute at ~{r['break_even_particles']} particles")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"args": vars(args), "results": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
