#!/usr/bin/env python3
"""Reproductions of the third review's graph attacks on a tracker (docs/RELIABILITY.md, "The graph").

    python scripts/graph_attacks.py oversized [--n 60]   # 4.8 MB messages on every input topic
    python scripts/graph_attacks.py forged [--particles 2000]  # forged pairs one day ahead, on the true orbit
    python scripts/graph_attacks.py future [--junk 500]  # future-dated junk into a tracker with state_file
    python scripts/graph_attacks.py params               # reset_on_time_jump_s / reorder_delay_s at run time

Each builds the nodes in this process (own ``rclpy`` context; LOCALHOST discovery, the caller's
``ROS_DOMAIN_ID``) and calls the subscription callbacks directly with what DDS would deliver
(serialised bytes for a raw subscription, a message otherwise), so the same script runs on a tree
before the fixes (feature-detected) and after.  ``forged`` is offline (the tracking session the
node runs).  Printed: what happened, with the figures the review quoted.  Wall times are measured
under whatever else runs on the machine.
"""
from __future__ import annotations

import argparse
import copy
import math
import os
import resource
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

DAY = 86400.0


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def _tracker(context, ns, **params):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    base = {"filter.n_particles": 300, "truth_wait_s": 0.0, "metrics_samples": 100}
    base.update(params)
    return TrackerNode(context=context, namespace=ns, parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])


def _carriers(sc, n=None, sensor_id="cam"):
    from hpgm_ros.msg import encode_angles_observation
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import epoch_unix_s

    epoch = epoch_unix_s(sc.model)
    obs = sc.observations if n is None else sc.observations[:n]
    return [encode_angles_observation(observation_from_measurement(o, epoch, frame_id="college_station_enu",
                                                                   sensor_id=sensor_id)) for o in obs]


def _deliver(sub, data: bytes, seq: int) -> None:
    """What the executor does with one sample: bytes to a raw subscription, a message otherwise."""
    from rclpy.serialization import deserialize_message

    if getattr(sub, "raw", False):
        sub.callback(data, {"publication_sequence_number": seq})
    else:
        sub.callback(deserialize_message(data, sub.msg_type))


def _wait(pred, timeout=120.0):
    t = time.monotonic() + timeout
    while time.monotonic() < t and not pred():
        time.sleep(0.02)
    return pred()


def oversized(args, context) -> None:
    from diagnostic_msgs.msg import KeyValue
    from rclpy.serialization import serialize_message

    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    good = _carriers(sc, 3)
    big_msg = copy.deepcopy(good[0])
    big_msg.status[0].values = list(big_msg.status[0].values) + [KeyValue(key=f"k{i}", value="x" * 8)
                                                                   for i in range(200_000)]
    big = serialize_message(big_msg)
    node = _tracker(context, "/attack_size")
    try:
        for m in good[:2]:
            _deliver(node.sub_obs, serialize_message(m), 1)
        _wait(lambda: node.idle and len(node.history) == 2)
        rss0 = _rss_mb()
        t0 = time.perf_counter()
        for k in range(args.n):
            sub = (node.sub_obs, node.sub_bounds, node.sub_truth)[k % 3]
            _deliver(sub, big, 10 + k)
        busy = time.perf_counter() - t0
        _deliver(node.sub_obs, serialize_message(good[2]), 10 + args.n)
        _wait(lambda: node.idle and len(node.history) == 3)
        print(f"oversized: {args.n} messages of {len(big) / 1e6:.1f} MB (a third each on observations, "
              f"characteristics, truth): the executor was busy {busy:.2f} s before the next true observation; "
              f"RSS {rss0:.0f} -> {_rss_mb():.0f} MB (peak {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} "
              f"MB); rejected_size {node.rejected.get('size', 0)}, bounds_rejected_size "
              f"{node.bounds_rejected.get('size', 0)}, truth refused {getattr(node, 'truth_refused', 'n/a')}; "
              f"raw subscriptions: observations {node.sub_obs.raw}, characteristics {node.sub_bounds.raw}, "
              f"truth {node.sub_truth.raw}; the true observation fused: {len(node.history) == 3}")
    finally:
        node.destroy_node()


def forged(args, _context) -> None:
    from hpgm_ros.filters.hpgm import Filter
    from hpgm_ros.nodes.common import frame_model_from, site_from
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS, filter_config_from, session_config_from
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    sc = build_scenario("nrho", seed=1)
    obs = list(sc.observations)
    sensor = AzElModel(sc.site, sc.model)

    def session():
        p = {s.name: s.default for s in PARAMETERS}
        p.update({"filter.n_particles": args.particles, "seed": 1})
        filt = Filter(filter_config_from(p), AzElModel(site_from(p), frame_model_from(p)))
        return TrackingSession(filt, np.random.default_rng(1), config=session_config_from(p))

    def fake(t_s):  # the true orbit's angles one day ahead: what a forger predicts from the published posterior
        z = sensor.predict(sc.truth_eci(np.array([t_s])), np.array([t_s]))[0]
        return AnglesMeasurement(float(t_s), z, np.asarray(obs[0].sigma_rad))

    def error(s):
        return float(np.linalg.norm(s.state.mixture.moment_match()[0][:3] - sc.truth_eci(np.array([s.state.t_s]))[0, :3]))

    clean = session()
    clean.run(obs)
    s = session()
    s.run(obs[:4])
    for k in range(4, len(obs), 3):
        s.run([fake(obs[k - 1].t_s + DAY), fake(obs[k - 1].t_s + DAY + 2400.0)])
        s.run(obs[k:k + 3])
    print(f"forged: clean run final position error {error(clean):.0f} km; with a forged pair one day ahead after "
          f"every 3 true observations: {s.custody.resets} custody reset(s), {getattr(s, 'n_rollbacks', 'n/a')} "
          f"rollback(s), final epoch {'the last true one' if s.state.t_s == obs[-1].t_s else s.state.t_s}, "
          f"final position error {error(s):.0f} km ({args.particles} particles, hpgm-refine)")


def future(args, context) -> None:
    # (a) live: a pass whose 7th observation was a minute ago: stamps are the receiving clock's. The
    # paper frames' sky turns with the epoch: take the latest whole-hour epoch with 7 visible ones.
    from datetime import datetime, timezone

    from rclpy.serialization import serialize_message

    from hpgm_ros.astro.frames import FrameModel
    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation
    from hpgm_ros.scenarios.paper import build_scenario

    sc0 = build_scenario("nrho", seed=1)
    now = time.time()
    for hours in range(0, 96):
        epoch = datetime.fromtimestamp(math.floor(now / 3600.0 - hours) * 3600.0, tz=timezone.utc)
        sc = build_scenario("nrho", seed=1, model=FrameModel(epoch_utc=epoch))
        if len(sc.observations) >= 7 and epoch.timestamp() + sc.observations[6].t_s < now - 60.0:
            break
    good = _carriers(sc)
    tmp = tempfile.mkdtemp(prefix="hpgm-future-")
    for label, params, base_stamp in (
            ("live (epochs at the receiving clock)", dict(epoch_utc=epoch.isoformat()), None),
            ("replay of the paper's 2024 pass", {}, "estimate")):
        scn = sc if base_stamp is None else sc0
        msgs = good if base_stamp is None else _carriers(sc0)
        node = _tracker(context, "/attack_future" + ("" if base_stamp is None else "2"),
                        state_file=os.path.join(tmp, f"{len(label)}.state"), **params)
        try:
            for m in msgs[:4]:
                _deliver(node.sub_obs, serialize_message(m), 1)
            _wait(lambda node=node: node.idle and len(node.history) == 4)
            ob = decode_angles_observation(msgs[3])
            t_last = ob.stamp
            rng = np.random.default_rng(3)
            junk = [serialize_message(encode_angles_observation(replace(
                ob, stamp=t_last + DAY + k, az_rad=float(rng.uniform(0, 2 * math.pi)),
                el_rad=float(rng.uniform(0.2, 1.3))))) for k in range(args.junk)]
            j0 = len(node.journal)
            t0 = time.perf_counter()
            for k, data in enumerate(junk):
                _deliver(node.sub_obs, data, 2 + k)
            rate = args.junk / (time.perf_counter() - t0)
            journaled = len(node.journal) - j0 + len(node.history) - 4  # fused ones may have left the journal
            _wait(lambda node=node: node.idle, 600.0)
            followed = node.state.t_s - (t_last - node._epoch_unix)
            n_hist = len(node.history)
            for m in msgs[4:7]:  # the true stream returns
                _deliver(node.sub_obs, serialize_message(m), 10**6)
            _wait(lambda node=node: node.idle, 600.0)
            back = abs(node.state.t_s - scn.observations[6].t_s) < 1e-6
            print(f"future, {label}: {args.junk} junk stamped 1 day + k s after the last true epoch at "
                  f"{rate:.0f}/s; rejected_future {node.rejected.get('future', 'n/a')}, journaled about {journaled}; "
                  f"the estimate moved {followed / 3600:.1f} h ahead ({n_hist - 4} junk update(s)); after 3 true "
                  f"observations: on the true epochs {back}, rollbacks {getattr(node.session, 'n_rollbacks', 'n/a')}, "
                  f"custody resets {node.custody.resets} (future_reference "
                  f"{getattr(node, 'future_reference', 'n/a')})")
        finally:
            node.destroy_node()


def params(args, context) -> None:
    from rclpy.parameter import Parameter
    from rclpy.serialization import serialize_message

    from hpgm_ros.nodes.common import level_name
    from hpgm_ros.nodes.tracker.diagnostics import custody_status
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    msgs = _carriers(sc)
    node = _tracker(context, "/attack_params")
    try:
        for m in msgs[:8]:
            _deliver(node.sub_obs, serialize_message(m), 1)
        _wait(lambda: node.idle and len(node.history) == 8)
        set1 = node.set_parameters([Parameter("reset_on_time_jump_s", value=0.001)])[0].successful
        # one old observation (not an exact copy: those are duplicates)
        from hpgm_ros.msg import decode_angles_observation, encode_angles_observation

        ob = decode_angles_observation(msgs[2])
        _deliver(node.sub_obs, serialize_message(encode_angles_observation(replace(ob, sigma_az_rad=ob.sigma_az_rad * 1.1))), 2)
        _wait(lambda: node.idle, 60.0)
        st = custody_status("t", node.session.status(), 0.9999)
        print(f"params: set reset_on_time_jump_s=0.001 at run time: {'accepted' if set1 else 'refused'}; after one old "
              f"observation the estimate has {node.state.n_updates} update(s) (8 before), custody "
              f"{level_name(st.level)}, custody_resets {node.custody.resets}, rejected_old {node.rejected.get('old')}")
        set2 = node.set_parameters([Parameter("reorder_delay_s", value=3600.0)])[0].successful
        n0 = len(node.history)
        _deliver(node.sub_obs, serialize_message(msgs[8]), 3)
        _wait(lambda: len(node.history) > n0, 10.0)
        st = custody_status("t", node.session.status(), 0.9999)
        print(f"params: set reorder_delay_s=3600 at run time: {'accepted' if set2 else 'refused'}; the next true "
              f"observation {'fused' if len(node.history) > n0 else 'still parked in the queue'} after 10 s "
              f"(queue depth {node.queue_depth}), custody {level_name(st.level)}")
    finally:
        node.destroy_node()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("attack", choices=("oversized", "forged", "future", "params"))
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--junk", type=int, default=500)
    ap.add_argument("--particles", type=int, default=2000)
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        {"oversized": oversized, "forged": forged, "future": future, "params": params}[args.attack](args, context)
    finally:
        context.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
