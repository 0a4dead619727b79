#!/usr/bin/env python3
"""The catalog under a flood of junk detections: live tracks, the true track's latency, RSS.

    nice -n 10 python scripts/catalog_flood.py --junk 0 50 200 500 --particles 2000 \\
        [--uncapped-max 200] [--state-dir] [--json F] [--figure docs/figures/catalog_flood.png]

One true object (the paper's NRHO seen from College Station, its first ``--clean`` observations,
default 5, confirm a track), then ``--epochs`` (3) flood epochs: the next true observation plus J
random (az, el) junk detections (azimuth uniform, elevation uniform in 10-80 deg, 1.5 arcsec) in
one batch (one site's sensor epoch).  Every configuration runs in its own process (its RSS is its
own) through :class:`hpgm_ros.tracking.catalog.Catalog` (the ``catalog`` node's logic, no ROS),
``capped`` with the default birth caps (``max_births_per_batch`` 16, ``max_tentative_tracks`` 64)
and ``uncapped`` with both at 10^9 (the behaviour before the caps), for J up to ``--uncapped-max``.

Printed per configuration: live tentative tracks after the flood, births and refused births, the
true track's latency per flood batch (wall s from the batch's arrival until the confirmed tracks
were updated, and until the whole batch was done: the figure draws the latter for ``uncapped``,
the node publishing only after the whole batch before the caps), the statuses one ``/diagnostics`` message would
carry (``diagnostics_max_tracks`` 32 when capped), the peak RSS (MB, ``ru_maxrss``) and, with
``--state-dir``, the bytes under ``state_dir``.  Wall times are measured under whatever else runs.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

CAPPED = {"max_births_per_batch": 16, "max_tentative_tracks": 64}
UNCAPPED = {"max_births_per_batch": 10**9, "max_tentative_tracks": 10**9}


def _dir_bytes(path: str) -> int:
    total = 0
    for root, _dirs, files in os.walk(path):
        for f in files:
            try:
                total += os.lstat(os.path.join(root, f)).st_size
            except OSError:
                pass
    return total


def run_one(mode: str, junk: int, args) -> dict:
    from hpgm_ros.analysis.experiment import build_config
    from hpgm_ros.astro.constants import ARCSEC_RAD
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.tracking.catalog import Catalog, CatalogConfig
    from hpgm_ros.tracking.tracks import TrackManagerConfig

    sc = build_scenario("nrho", seed=1)
    site = sc.site
    cfg = build_config(args.method, args.particles, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    caps = CAPPED if mode == "capped" else UNCAPPED
    ccfg = CatalogConfig(manager=TrackManagerConfig(**caps), predict_particles=args.predict_particles)
    state_dir = tempfile.mkdtemp(prefix="hpgm-flood-") if args.state_dir else None
    cat = Catalog(cfg, sc.model, {"college_station": site}, config=ccfg, seed=args.seed, state_dir=state_dir)
    rng = np.random.default_rng(args.seed)
    sig = 1.5 * ARCSEC_RAD
    obs = [AnglesMeasurement(o.t_s, o.z, o.sigma_rad, site=site) for o in sc.observations]
    out = {"mode": mode, "junk_per_epoch": junk, "particles": args.particles, "method": args.method,
           "batches": []}
    t_all = time.perf_counter()
    for k in range(args.clean + args.epochs):
        ms = [obs[k]]
        if k >= args.clean:
            az = rng.uniform(0.0, 2 * math.pi, junk)
            el = rng.uniform(math.radians(10.0), math.radians(80.0), junk)
            ms += [AnglesMeasurement(obs[k].t_s, (a, e), (sig, sig), site=site) for a, e in zip(az, el, strict=True)]
            ms = [ms[i] for i in rng.permutation(len(ms))]  # the true one anywhere in the batch
        for m in ms:
            cat.submit(m)
        t0 = time.perf_counter()
        res = cat.flush()[-1]
        s = cat.status()
        live = len(cat.manager.live())
        listed = min(live, 32) if mode == "capped" else live
        out["batches"].append({
            "batch": k + 1, "flood": k >= args.clean, "n_obs": len(ms), "wall_s": time.perf_counter() - t0,
            "confirmed_latency_s": res.confirmed_latency_s, "latency_s": res.latency_s,
            "n_confirmed": s["n_confirmed"], "n_tentative": s["n_tentative"], "births": s["births"],
            "births_refused": s["births_refused"],
            "diagnostics_statuses": 1 + listed + (1 if live > listed else 0),
            "rss_max_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "state_dir_bytes": _dir_bytes(state_dir) if state_dir else 0})
    flood = [b for b in out["batches"] if b["flood"]]
    last = out["batches"][-1]
    # is the true object still one confirmed track near the truth?
    truth = sc.truth_eci(np.array([obs[args.clean + args.epochs - 1].t_s]))[0, :3]
    errs = [float(np.linalg.norm(t.estimator.state.mixture.moment_match()[0][:3] - truth))
            for t in cat.manager.live("confirmed") if t.estimator.state.mixture is not None]
    out.update(live_tentative=last["n_tentative"], n_confirmed=last["n_confirmed"], births=last["births"],
               births_refused=last["births_refused"],
               true_latency_max_s=max(b["confirmed_latency_s"] for b in flood),
               batch_latency_max_s=max(b["latency_s"] for b in flood),
               diagnostics_statuses=last["diagnostics_statuses"], rss_max_mb=last["rss_max_mb"],
               state_dir_bytes=last["state_dir_bytes"], total_wall_s=time.perf_counter() - t_all,
               confirmed_error_km=min(errs) if errs else math.nan)
    cat.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--junk", type=int, nargs="+", default=[0, 50, 200, 500])
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--method", default="hpgm")
    ap.add_argument("--predict-particles", type=int, default=1000)
    ap.add_argument("--clean", type=int, default=5)
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--uncapped-max", type=int, default=200, help="largest J run without the caps")
    ap.add_argument("--state-dir", action="store_true", help="persist to a temporary state_dir")
    ap.add_argument("--json")
    ap.add_argument("--figure")
    ap.add_argument("--replot", metavar="JSON", help="only draw --figure from the JSON of an earlier run")
    ap.add_argument("--one", nargs=2, metavar=("MODE", "J"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.replot:
        with open(args.replot) as fh:
            _figure(json.load(fh)["runs"], args.figure, args)
        return 0
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.one:
        print(json.dumps(run_one(args.one[0], int(args.one[1]), args)))
        return 0
    runs = []
    base = [sys.executable, __file__, "--particles", str(args.particles), "--method", args.method,
            "--predict-particles", str(args.predict_particles), "--clean", str(args.clean),
            "--epochs", str(args.epochs), "--seed", str(args.seed)] + (["--state-dir"] if args.state_dir else [])
    for mode in ("capped", "uncapped"):
        for j in args.junk:
            if mode == "uncapped" and j > args.uncapped_max:
                continue
            got = subprocess.run(base + ["--one", mode, str(j)], capture_output=True, text=True, check=True)
            r = json.loads(got.stdout.strip().splitlines()[-1])
            runs.append(r)
            print(f"{mode:9s} J={j:4d}: live tentative {r['live_tentative']:4d}, confirmed {r['n_confirmed']}, "
                  f"births {r['births']:4d} (refused {r['births_refused']:4d}), true-track latency max "
                  f"{r['true_latency_max_s']:7.2f} s (whole batch {r['batch_latency_max_s']:7.2f} s), "
                  f"/diagnostics statuses {r['diagnostics_statuses']:4d}, RSS max {r['rss_max_mb']:6.0f} MB"
                  + (f", state_dir {r['state_dir_bytes'] / 1e6:.1f} MB" if args.state_dir else "")
                  + f", confirmed track error {r['confirmed_error_km']:.0f} km", flush=True)
    doc = {"command": " ".join(sys.argv), "runs": runs}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(doc, fh, indent=1)
    if args.figure:
        _figure(runs, args.figure, args)
    return 0


def _figure(runs, path, args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    for mode, style in (("uncapped", "o--"), ("capped", "s-")):
        rs = sorted((r for r in runs if r["mode"] == mode), key=lambda r: r["junk_per_epoch"])
        j = [r["junk_per_epoch"] for r in rs]
        label = ("no caps, published after the batch (before)" if mode == "uncapped"
                 else "default caps, confirmed first (after)")
        axes[0].plot(j, [r["live_tentative"] for r in rs], style, label=label)
        # before the fix the node published a batch's tracks once the whole batch was done
        key = "batch_latency_max_s" if mode == "uncapped" else "true_latency_max_s"
        axes[1].plot(j, [r[key] for r in rs], style, label=label)
        axes[2].plot(j, [r["rss_max_mb"] for r in rs], style, label=label)
    for ax, title in zip(axes, ("live tentative tracks after 3 flood epochs", "true track published after, max (s)",
                                "peak RSS (MB)"), strict=True):
        ax.set_xlabel("junk detections per epoch")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"catalog flood: NRHO track + J random detections per batch ({args.method}, {args.particles} "
                 "particles per track)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    raise SystemExit(main())
