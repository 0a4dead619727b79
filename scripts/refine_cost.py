#!/usr/bin/env python3
"""Per-update cost of ``hpgm`` vs ``hpgm-refine`` at a dense cadence, through the tracking loop.

The NRHO scenario's first pass observed every ``--cadence`` s (the scenario builder with
:func:`hpgm_ros.sensors.telescope.every_during_first_pass`: the truth, its az/el model and the
1.5 arcsec noise of the paper, seeded), fed through :class:`hpgm_ros.tracking.session.
TrackingSession` as the ``tracker`` node runs it (its default session policies and metrics:
5000 posterior samples, the node's 0.9999 innovation gate).  For every processed observation it
records the wall and CPU time of ``process_next`` (filter update + metrics + snapshot), the
filter's own ``runtime_s``, the length of the observation history the refinement fitted and
whether it was accepted; it prints the median and largest per-update time per history-length
bucket, and the final sigma / CRLB (site ENU) of each method.

The refinement settings are the default filter's (``FilterConfig().refine``: ``max_history`` 256;
:class:`~hpgm_ros.filters.stages.RefineStage` thins the refit from 64 observations and, once the
history is full, refits the latest 256 plus the square-root information prior of the observations
dropped from it, ``refine.HistoryPrior``). The per-update table is by update k (observations seen;
the fitted history is min(k, max_history)); "fits" is the CPU of the updates whose refit was tried
(not thinned). The final ratio is against the CRLB of all k observations (``crlb_along_truth``,
the information summed over every observation along the truth). ``--refit-span`` sets
``RefineStage.refit_span``; ``--progress`` prints one line per update. ``--warmup M`` (hpgm-refine only) sets
``min_observations = M`` so the first refinement is tried with M observations in the history: a
quick way to reach long histories (the earlier updates are plain H-PGM ones); ``--max-history``
overrides ``max_history``. Run under ``nice`` on a shared machine::

    OMP_NUM_THREADS=1 nice -n 10 python scripts/refine_cost.py --cadence 600 --particles 20000
    OMP_NUM_THREADS=1 nice -n 10 python scripts/refine_cost.py --cadence 60 --particles 10000 \\
        --methods hpgm-refine --updates 300 --warmup 200 --json /tmp/cost.json
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST OMP_NUM_THREADS=1 nice -n 10 python scripts/refine_cost.py \\
        --node --domain-id 62 --cadence 60 --updates 80 --particles 20000

``--node`` publishes the observations to an in-process ``tracker`` node (the node's default
configuration, its worker thread and metrics) and reports the filter's ``runtime_s`` per update
and the process's wall and CPU time for all of them.

Measured 2026-12-17, seed 1, each run alone under ``nice -n 10`` on the shared 2-core machine
(load 6-8: wall ~2-3x CPU); CPU s per update, median (max); table and commands in
docs/RESULTS.md, "Cost at a dense cadence":

=========  =========  =====================  =========================  ===========================
cadence    particles  updates (history M)    hpgm                       hpgm-refine (default bounds)
=========  =========  =====================  =========================  ===========================
600 s      20,000     1-16 / 17-64           0.14 (0.34) / 0.10 (0.18)  0.47 (1.12) / 0.81 (1.63)
60 s       20,000     17-64 / 65-637         0.12 (0.28) / 0.10 (0.27)  1.68 (3.38) / 0.10-0.13 (6.0)
60 s       20,000     M = 250-256 (warm-up)  0.10                       4.6-5.6 per refit
120 s      10,000     17-64 / 65-255 / 256+  -                          2.12 (4.87) / 0.08-0.11 (5.2) / 0.06 (3.6)
=========  =========  =====================  =========================  ===========================

Final sigma/CRLB (ENU, worst axis; position, velocity): 600 s: hpgm 1.17, 1.17, hpgm-refine
1.000, 1.000; 60 s: hpgm 1.03, 1.15, hpgm-refine 1.08, 1.24 (381 PGM-I updates after the last
refit at M = 256); 120 s: hpgm-refine 0.97, 1.09.  Before the "history full" rule a refit over the
latest 32 of 64 observations ended 8x (position) and 15x (velocity) above the bound.  These were
measured before the history prior; with it: docs/RESULTS.md, "Dense pass with the history prior".
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace

import numpy as np

from hpgm_ros.analysis.crlb import crlb_along_truth
from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.refine import RefineConfig
from hpgm_ros.filters.stages import RefineStage, Schedule
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.telescope import every_during_first_pass
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

BUCKETS = ((1, 16), (17, 64), (65, 128), (129, 256), (257, 10**9))


def inject_window_alarm(session: TrackingSession, epochs_s, k_alarm: int, d2: float) -> None:
    """A false window alarm forced at update ``k_alarm`` (1-based observation index): the monitor
    sees the innovation d2 of updates ``k_alarm - window + 1 .. k_alarm`` as ``d2`` (the filter's
    own numbers, the innovation's sigma and whitened vector, are left alone), so its window test
    fires at ``k_alarm`` as a false alarm of a correct model would, and the reaction is the
    session's own."""
    mon = session.monitor
    orig = mon.assess
    k_of = {float(t): k + 1 for k, t in enumerate(epochs_s)}
    lo = k_alarm - int(mon.config.window) + 1

    def assess(d2_in, sigma_rad=None, innovation=None):
        k = k_of.get(float(innovation.t_s)) if innovation is not None else None
        if d2_in is not None and k is not None and lo <= k <= k_alarm:
            d2_in = float(d2)
        return orig(d2_in, sigma_rad, innovation)

    mon.assess = assess


def run(method: str, sc, particles: int, seed: int, updates: int | None, refine: RefineConfig,
        refit_span: int | None = None, progress: bool = False, inject: tuple | None = None) -> dict:
    sigma = float(sc.observations[0].sigma_rad[0])
    sensor = AzElModel(sc.site, sc.model, sigma_rad=sigma)
    cfg = FilterConfig(method=method, n_particles=particles, gate_probability=0.9999, refine=refine)
    filt = Filter(cfg, sensor)
    if refit_span is not None:   # RefineStage.refit_span (not a FilterConfig field): rebuild the schedule
        filt.schedule = Schedule(tuple((c, replace(st, refit_span=refit_span) if isinstance(st, RefineStage) else st)
                                       for c, st in filt.schedule.phases))
    streams = run_streams(seed)
    session = TrackingSession(filt, streams["filter"], config=SessionConfig(), metrics_rng=streams["metrics"])
    obs = list(sc.observations[:updates] if updates else sc.observations)
    t_obs = np.array([o.t_s for o in obs])
    truth = sc.truth_eci(t_obs)
    if inject is not None:
        inject_window_alarm(session, t_obs, *inject)
    for o in obs:
        session.submit(o, session.epoch_unix_s + o.t_s, now_monotonic=-math.inf)
    index_of = {session.epoch_unix_s + o.t_s: k for k, o in enumerate(obs)}
    rows = []
    while True:
        w0, c0 = time.perf_counter(), time.process_time()
        r = session.process_next(math.inf, truth_at=lambda s: truth[index_of[s]])
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        if r is None:
            break
        info = r.info
        hist = len(r.state.history) if cfg.method == "hpgm-refine" else index_of[r.stamp_unix_s] + 1
        rows.append({"k": index_of[r.stamp_unix_s] + 1, "outcome": r.outcome, "history": hist, "wall_s": wall,
                     "cpu_s": cpu, "filter_s": info.runtime_s if info else None,
                     "stage": info.stage if info else None, "refined": info.refined if info else None,
                     "reason": info.refine_reason if info else "", "nees": r.record.nees if r.record else None,
                     "std_enu": r.record.std_enu.tolist() if r.record else None,
                     "monitor": r.monitor.as_json() if r.monitor is not None else None})
        if progress:
            x = rows[-1]
            mj = x["monitor"] or {}
            print(f"  k {x['k']:4d} M {hist:4d} cpu {cpu:6.2f} s {x['stage']} refined {x['refined']} "
                  f"{x['reason'][:40]!r} NEES {x['nees'] if x['nees'] is None else round(x['nees'], 2)} "
                  f"monitor {mj.get('status')} q {mj.get('q_km2_s3')} {mj.get('action', '')[:90]!r}", flush=True)
    crlb = crlb_along_truth(truth, t_obs, sensor, cfg.prior_box, rtol=cfg.rtol, atol=cfg.atol)
    for x in rows:   # every update against the bound of the observations so far
        x["ratio"] = None if x["std_enu"] is None else (np.asarray(x["std_enu"]) / crlb["std_enu"][x["k"] - 1]).tolist()
    last = next(x for x in reversed(rows) if x["std_enu"] is not None)
    ratio = (np.asarray(last["std_enu"]) / crlb["std_enu"][last["k"] - 1]).tolist()
    return {"method": method, "particles": particles, "n_obs": len(obs), "rows": rows, "final_ratio": ratio,
            "final_nees": last["nees"], "final_std_enu": last["std_enu"],
            "final_crlb_std_enu": crlb["std_enu"][last["k"] - 1].tolist()}


def run_node(method: str, sc, particles: int, seed: int, updates: int | None, domain_id: int) -> dict:
    """The same observations published to an in-process ``tracker`` node (its defaults but ``method``,
    ``particles``, ``seed``): per update the filter's ``runtime_s``; the process CPU time in total."""
    import os

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from hpgm_ros.msg import carrier_type, encode_angles_observation
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import OBSERVATION_QOS, epoch_unix_s
    from hpgm_ros.nodes.tracker import TrackerNode

    obs = list(sc.observations[:updates] if updates else sc.observations)
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id, args=[])
    tracker = TrackerNode(context=ctx, parameter_overrides=[
        Parameter("filter.method", value=method), Parameter("filter.n_particles", value=particles), Parameter("seed", value=seed),
        Parameter("truth_wait_s", value=0.0)])
    feeder = rclpy.create_node("cost_feeder", context=ctx)
    pub = feeder.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    for n in (tracker, feeder):
        ex.add_node(n)
    try:
        while pub.get_subscription_count() < 1:
            ex.spin_once(timeout_sec=0.05)
        base = epoch_unix_s(sc.model)
        w0, c0 = time.perf_counter(), time.process_time()
        for o in obs:
            pub.publish(encode_angles_observation(observation_from_measurement(
                o, base, frame_id="college_station_enu", sensor_id="cost")))
        while not (len(tracker.history) + tracker.n_rejected + tracker.n_failed >= len(obs) and tracker.idle):
            ex.spin_once(timeout_sec=0.05)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        rows = [{"k": i + 1, "filter_s": r.info.runtime_s, "refined": r.info.refined, "reason": r.info.refine_reason}
                for i, r in enumerate(tracker.history)]
        return {"method": method, "particles": particles, "n_obs": len(obs), "node_wall_s": wall, "node_cpu_s": cpu,
                "n_updates": len(tracker.history), "n_rejected": tracker.n_rejected, "rows": rows,
                "config": str(tracker.config.refine)}
    finally:
        for n in (tracker, feeder):
            n.destroy_node()
        ex.shutdown()
        ctx.try_shutdown()


def summarize_node(res: dict) -> None:
    f = np.array([r["filter_s"] for r in res["rows"]])
    print(f"\nnode: {res['method']}, {res['particles']} particles, {res['n_obs']} observations published at once; "
          f"{res['n_updates']} updates, {res['n_rejected']} rejected; {res['config']}")
    for lo, hi in BUCKETS:
        sel = f[lo - 1:hi]
        if sel.size:
            print(f"  updates {lo}-{min(hi, f.size)}: filter runtime_s median {np.median(sel):.2f}, max {sel.max():.2f}")
    print(f"  all updates: wall {res['node_wall_s']:.1f} s, process cpu {res['node_cpu_s']:.1f} s "
          f"({res['node_wall_s'] / max(len(f), 1):.2f} s wall per update)")


def summarize(res: dict) -> None:
    rows = res["rows"]
    print(f"\n{res['method']}, {res['particles']} particles, {res['n_obs']} observations")
    # phases by update k (= observations seen; the history the refit fits is min(k, max_history));
    # "fits": the updates whose refit was tried (not thinned), their CPU median (max)
    print("  updates k     n  wall med  wall max   cpu med   cpu max  refined/tried  fits: cpu med (max)")
    for lo, hi in BUCKETS:
        sel = [r for r in rows if lo <= r["k"] <= hi and r["stage"] is not None]
        if not sel:
            continue
        w = np.array([r["wall_s"] for r in sel])
        c = np.array([r["cpu_s"] for r in sel])
        tried = [r for r in sel if r["refined"] is not None and r["reason"] != "too few observations"
                 and not r["reason"].startswith("thinned")]
        acc = sum(1 for r in tried if r["refined"])
        ct = np.array([r["cpu_s"] for r in tried])
        fits = f"{np.median(ct):.2f} ({ct.max():.2f})" if ct.size else "-"
        label = f"{lo}-{hi}" if hi < 10**9 else f">={lo}"
        print(f"  {label:>9} {len(sel):5d} {np.median(w):9.2f} {w.max():9.2f} {np.median(c):9.2f} {c.max():9.2f}"
              f"  {acc:5d}/{len(tried):<5d}  {fits}")
    tot_w = sum(r["wall_s"] for r in rows)
    tot_c = sum(r["cpu_s"] for r in rows)
    reasons: dict[str, int] = {}
    for r in rows:
        if r["refined"] is False:
            why = "thinned" if r["reason"].startswith("thinned") else r["reason"]   # one count, not one per M
            reasons[why] = reasons.get(why, 0) + 1
    print(f"  total wall {tot_w:.1f} s, cpu {tot_c:.1f} s; outcomes "
          f"{dict((o, sum(1 for r in rows if r['outcome'] == o)) for o in {r['outcome'] for r in rows})}")
    if reasons:
        print(f"  refusals: {reasons}")
    print("  final sigma/CRLB (ENU e n u ve vn vu): " + " ".join(f"{v:.3f}" for v in res["final_ratio"])
          + f"; NEES {res['final_nees']:.2f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cadence", type=float, default=600.0, help="observation spacing in the first pass, s")
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--methods", default="hpgm,hpgm-refine")
    ap.add_argument("--updates", type=int, default=None, help="use only the first observations")
    ap.add_argument("--seed", type=int, default=1, help="scenario and filter seed")
    ap.add_argument("--warmup", type=int, default=None, help="RefineConfig.min_observations (hpgm-refine)")
    ap.add_argument("--max-history", type=int, default=None, help="RefineConfig.max_history")
    ap.add_argument("--refit-span", type=int, default=None, help="RefineStage.refit_span (default 32)")
    ap.add_argument("--progress", action="store_true", help="print one line per update as it is processed")
    ap.add_argument("--json", default=None, help="write every per-update row here")
    ap.add_argument("--inject-window-alarm", type=int, default=None, metavar="K",
                    help="force a false window alarm of the monitor at update K (the monitor sees the d2 of "
                         "updates K-W+1..K as --inject-d2)")
    ap.add_argument("--inject-d2", type=float, default=7.0,
                    help="d2 the monitor sees in the injected window (default 7: statistic 28 over 8 dof, p 4.8e-4)")
    ap.add_argument("--node", action="store_true",
                    help="run an in-process tracker node (its default parameters) instead of the session loop")
    ap.add_argument("--domain-id", type=int, default=62, help="ROS_DOMAIN_ID of --node (default 62)")
    a = ap.parse_args()
    sc = build_scenario("nrho", seed=a.seed, schedule=every_during_first_pass(a.cadence, step_s=60.0))
    print(f"nrho first pass every {a.cadence:.0f} s: {len(sc.observations)} observations over "
          f"{(sc.observations[-1].t_s - sc.observations[0].t_s) / 3600:.1f} h; seed {a.seed}")
    changes = {}
    if a.warmup is not None:
        changes["min_observations"] = a.warmup
    if a.max_history is not None:
        changes["max_history"] = a.max_history
    refine = replace(FilterConfig().refine, **changes)  # the default filter's unless changed
    print(f"RefineConfig: {refine}")
    out = []
    for m in a.methods.split(","):
        if a.node:  # the node's own configuration (changes above do not apply)
            res = run_node(m, sc, a.particles, a.seed, a.updates, a.domain_id)
            summarize_node(res)
        else:
            inject = None if a.inject_window_alarm is None else (a.inject_window_alarm, a.inject_d2)
            res = run(m, sc, a.particles, a.seed, a.updates, refine, a.refit_span, a.progress, inject)
            summarize(res)
        out.append(res)
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"cadence_s": a.cadence, "seed": a.seed, "refine": str(refine), "runs": out}, f)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
