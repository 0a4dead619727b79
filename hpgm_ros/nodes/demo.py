"""``python -m hpgm_ros demo``: the three ROS 2 nodes on a paper scenario, in one process.

``telescope_sim`` replays the scenario, ``characteristics`` latches the orbit-regime bounds,
``tracker`` runs ``--method`` (default ``hpgm-refine``); all three live in one process on their own
``rclpy.Context``, their own ``ROS_DOMAIN_ID`` (random in 40-99 unless ``--domain-id`` or ``ROS_DOMAIN_ID`` is given) and with
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` unless set, so no traffic leaves the machine.

One line per update (read from the published ``hpgm/posterior`` and ``hpgm/posterior/info``
topics, like any subscriber would): epoch (UTC), stage, components, position and velocity
standard deviations along the site's East-North-Up axes (km, m/s; inertial velocity), and the
truth's NEES and HPD level. Then the final standard deviations beside the Cramer-Rao bound of
the observations used (:func:`hpgm_ros.analysis.crlb.crlb_along_truth`, the limit the default
``hpgm-refine`` reaches) and the paper's Table 2 (its H-PGM; compare in the Earth-fixed frame).

Exit code 0 when every observation produced a posterior and the final estimate is consistent
with the truth (NEES <= 22.46, the chi-square(6) 99.9 % quantile, and HPD level <= 0.999);
1 otherwise (no posterior, timeout, or the truth outside).
"""
from __future__ import annotations

import argparse
import math
import os
import random
import sys
import time

import numpy as np

#: Paper Table 2, H-PGM end of the first NRHO pass (docs/REFERENCES.md): km and km/s.
PAPER_TABLE2_END = {"x": 406.47, "y": 135.18, "z": 77.709, "vx": 0.010630, "vy": 0.014715, "vz": 0.025009}
#: Characteristic regime of each scenario (hpgm_ros.nodes.characteristics.REGIMES).
_REGIME = {"nrho": "nrho_9_2", "butterfly": "butterfly_south", "l2": "l2_approach"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from hpgm_ros.filters.hpgm import DEFAULT_METHOD, METHODS

    parser.add_argument("--scenario", default="nrho", choices=("nrho", "l2", "butterfly"),
                        help="paper scenario (default nrho: Example 1, 16 observations)")
    parser.add_argument("--particles", type=int, default=20000, help="particles (default 20000)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the scenario noise and of the filter (default 1)")
    parser.add_argument("--method", default=DEFAULT_METHOD, choices=METHODS,
                        help=f"filter (default {DEFAULT_METHOD}, at the CRLB; the paper's H-PGM is hpgm)")
    parser.add_argument("--n-pgm2", type=int, default=2, help="PGM-II updates before PGM-I (default 2)")
    parser.add_argument("--fuse", default="range",
                        help="characteristics fused once, comma-separated (range,rates,energy,jacobi), "
                             "or 'none' (default range)")
    parser.add_argument("--max-observations", type=int, default=0, help="use only the first N observations (0 = all)")
    parser.add_argument("--time-scale", type=float, default=None,
                        help="replay speed, simulated s per wall s (default: max(1e4, span / 5 s), so the "
                             "NRHO pass replays in ~4 s and the 2-week scenarios in ~5 s)")
    parser.add_argument("--timeout", type=float, default=110.0, help="give up after this many wall seconds (default 110)")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID or random 40-99)")
    from hpgm_ros.threads import add_blas_threads_argument
    add_blas_threads_argument(parser)
    parser.add_argument("--log-level", default="warn", choices=("debug", "info", "warn", "error"),
                        help="rclpy log level of the nodes (default warn)")


def _domain_id(args) -> int:
    if args.domain_id is not None:
        return args.domain_id
    env = os.environ.get("ROS_DOMAIN_ID", "").strip()
    return int(env) if env else random.SystemRandom().randint(40, 99)


def _final_crlb(tracker, scenario, t_used) -> tuple[np.ndarray, np.ndarray]:
    """CRLB sigmas (6,) at the last used epoch, site ENU (inertial velocity) and Earth-fixed: the bound
    of the observations the tracker used (its sensor, the filter's prior box and tolerances)."""
    from hpgm_ros.analysis.crlb import crlb_along_truth

    t = np.asarray(t_used, dtype=float)
    cfg = tracker.config
    c = crlb_along_truth(scenario.truth_eci(t), t, tracker.filter.sensor, cfg.prior_box, rtol=cfg.rtol, atol=cfg.atol)
    return c["std_enu"][-1], c["std_enu_fixed"][-1]


def _fmt(values, digits: int = 4) -> str:
    return "[" + ", ".join(f"{v:.{digits}g}" for v in values) + "]"


def run(args) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain_id = _domain_id(args)
    if not 0 <= domain_id <= 232:
        print(f"demo: domain id {domain_id} is outside 0-232", file=sys.stderr)
        return 2
    fuse = [] if args.fuse.strip().lower() in ("", "none") else [s.strip() for s in args.fuse.split(",") if s.strip()]

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.logging import LoggingSeverity, set_logger_level
    from rclpy.parameter import Parameter

    from hpgm_ros.filters.metrics import NEES_999_6DOF, enu_fixed_jacobian_6, is_consistent
    from hpgm_ros.msg import carrier_type, decode_filter_info, decode_posterior_summary
    from hpgm_ros.msg.stamps import stamp_iso
    from hpgm_ros.nodes.characteristics import CharacteristicsNode
    from hpgm_ros.nodes.common import LATCHED_QOS, TOPIC_POSTERIOR, TOPIC_POSTERIOR_INFO
    from hpgm_ros.nodes.telescope_sim import TelescopeSimNode
    from hpgm_ros.nodes.tracker import TrackerNode

    print(f"hpgm_ros demo: scenario {args.scenario}, {args.method}, {args.particles} particles, seed {args.seed}, "
          f"fuse {','.join(fuse) or 'none'}; ROS_DOMAIN_ID={domain_id} "
          f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}", flush=True)
    t_start = time.monotonic()
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain_id, args=[])
    level = {"debug": LoggingSeverity.DEBUG, "info": LoggingSeverity.INFO, "warn": LoggingSeverity.WARN,
             "error": LoggingSeverity.ERROR}[args.log_level]
    nodes = []
    summaries: dict[int, object] = {}
    infos: dict[int, object] = {}
    printed: set[int] = set()
    code = 1
    try:
        for name in ("telescope_sim", "tracker", "characteristics", "demo_listener"):
            set_logger_level(name, level)
        threads = Parameter("blas_threads", value=args.blas_threads)   # the nodes share this process's pools
        if fuse:
            nodes.append(CharacteristicsNode(context=context, parameter_overrides=[
                Parameter("regime", value=_REGIME[args.scenario]), Parameter("quantities", value=fuse), threads]))
        tracker_params = [Parameter("filter.method", value=args.method),
                          Parameter("filter.n_particles", value=args.particles),
                          Parameter("filter.n_pgm2", value=args.n_pgm2), Parameter("seed", value=args.seed), threads]
        if fuse:
            tracker_params.append(Parameter("filter.fuse", value=fuse))
        tracker = TrackerNode(context=context, parameter_overrides=tracker_params)
        nodes.append(tracker)
        sim_params = [Parameter("scenario", value=args.scenario), Parameter("seed", value=args.seed),
                      Parameter("start_delay_s", value=0.2), Parameter("max_observations", value=args.max_observations),
                      threads]
        if args.time_scale is not None:
            sim_params.append(Parameter("time_scale", value=args.time_scale))
        sim = TelescopeSimNode(context=context, parameter_overrides=sim_params)
        if args.time_scale is None:
            sim.set_parameters([Parameter("time_scale", value=max(1.0e4, sim.replay_span_s / 5.0))])
        nodes.append(sim)
        n_obs = len(sim.observations)
        listener = rclpy.create_node("demo_listener", context=context)
        nodes.append(listener)

        def on_summary(msg):
            s = decode_posterior_summary(msg)
            summaries[s.update_index] = s

        def on_info(msg):
            i = decode_filter_info(msg)
            infos[i.update_index] = i

        listener.create_subscription(carrier_type("PosteriorSummary"), TOPIC_POSTERIOR, on_summary, LATCHED_QOS)
        listener.create_subscription(carrier_type("FilterInfo"), TOPIC_POSTERIOR_INFO, on_info, LATCHED_QOS)
        executor = SingleThreadedExecutor(context=context)
        for n in nodes:
            executor.add_node(n)
        print(f"{n_obs} observations; one line per update (sigmas along the site's E, N, U axes; velocity inertial):",
              flush=True)
        print(f"{'#':>3} {'epoch (UTC)':20} {'stage':5} {'K':>3}  {'sigma position E,N,U km':30} "
              f"{'sigma velocity E,N,U m/s':30} {'NEES':>7} {'HPD':>6} {'step s':>6}")
        deadline = t_start + args.timeout
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
            for k in sorted(set(summaries) & set(infos) - printed):
                s, i = summaries[k], infos[k]
                printed.add(k)
                print(f"{k:3d} {stamp_iso(s.stamp)[:19] + 'Z':20} {s.stage:5} {s.n_components:3d}  "
                      f"{_fmt(s.sigma_position_enu_km):30} {_fmt(s.sigma_velocity_enu_m_s):30} "
                      f"{i.nees:7.3g} {i.truth_hpd_level:6.3f} {i.runtime_s:6.2f}", flush=True)
            done = len(tracker.history) + tracker.n_rejected + tracker.n_failed >= n_obs and tracker.idle
            if done and len(printed) >= len(tracker.history):
                break
        wall = time.monotonic() - t_start
        if not tracker.history:
            print(f"demo: FAILED, no posterior after {wall:.1f} s", file=sys.stderr)
            return 1
        last = tracker.history[-1]
        sd = last.std_enu
        J = enu_fixed_jacobian_6(tracker.site, last.info.t_s, tracker.model)   # the paper's velocity frame
        sd_fixed = np.sqrt(np.clip(np.diag(J @ last.cov @ J.T), 0.0, None))
        crlb, crlb_fixed = _final_crlb(tracker, sim.scenario, [r.info.t_s for r in tracker.history])
        print(f"\nfinal standard deviations after {len(tracker.history)} updates ({wall:.1f} s wall), "
              f"{args.method}:")
        paper_head = "paper Table 2, H-PGM end" if args.scenario == "nrho" else "(Table 2: NRHO only)"
        print(f"  {'component':10} {'this run (ENU)':>16} {'CRLB':>10} {'Earth-fixed':>12} {'CRLB':>10} "
              f"{paper_head:>26}")
        for j, (ax, key) in enumerate(zip("ENU", ("x", "y", "z"), strict=False)):
            print(f"  {ax + ' (km)':10} {sd[j]:16.5g} {crlb[j]:10.5g} {sd_fixed[j]:12.5g} {crlb_fixed[j]:10.5g} "
                  f"{key + ' ' + format(PAPER_TABLE2_END[key], '.5g'):>26}")
        for j, (ax, key) in enumerate(zip("ENU", ("vx", "vy", "vz"), strict=False)):
            print(f"  {'v' + ax + ' (km/s)':10} {sd[3 + j]:16.5g} {crlb[3 + j]:10.5g} {sd_fixed[3 + j]:12.5g} "
                  f"{crlb_fixed[3 + j]:10.5g} {key + ' ' + format(PAPER_TABLE2_END[key], '.5g'):>26}")
        print("  (velocity: inertial on E, N, U, or Earth-fixed v - w_E x r: the paper's Table 2 frame; CRLB: the "
              "Cramer-Rao bound of the observations used, along the truth)")
        ratio = sd / crlb
        print(f"  sigma / CRLB (ENU): {_fmt(ratio, 3)}")
        sd_eci = np.sqrt(np.diag(last.cov))
        print(f"  inertial (ECI) axes: position {_fmt(sd_eci[:3], 5)} km, velocity {_fmt(sd_eci[3:], 5)} km/s")
        print("  (the paper reports 'topocentric' x, y, z without naming the axes; ours are the site's East, North, Up)")
        ok = is_consistent(None if math.isnan(last.nees) else last.nees,
                           None if math.isnan(last.truth_hpd) else last.truth_hpd)
        complete = len(tracker.history) == n_obs
        print(f"truth: NEES {last.nees:.3g} (gate {NEES_999_6DOF:.2f}), HPD level {last.truth_hpd:.3f} (gate 0.999): "
              f"{'consistent' if ok else 'INCONSISTENT'}; {len(tracker.history)}/{n_obs} observations used, "
              f"{tracker.n_rejected} rejected, {tracker.n_failed} failed")
        code = 0 if ok and complete else 1
        if not complete:
            print(f"demo: FAILED, only {len(tracker.history)} of {n_obs} updates within {args.timeout:g} s", file=sys.stderr)
        return code
    except KeyboardInterrupt:
        print("demo: interrupted", file=sys.stderr)
        return 130
    finally:
        for n in reversed(nodes):
            n.destroy_node()
        context.try_shutdown()
