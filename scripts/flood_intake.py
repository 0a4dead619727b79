#!/usr/bin/env python3
"""How a tracker with ``state_file`` takes a flood of well-formed junk.

Starts ``python -m hpgm_ros tracker`` (300 particles, a fresh ``state_file``), publishes 4 true NRHO
observations, waits for their updates, then publishes ``--junk`` (12,000) well-formed junk
observations as fast as possible: copies of true observation 1 with angles shifted by k x 1e-6
rad (distinct messages, all older than the estimate), with the real observation 5 as message
number ``--real-at`` (2,000). Reads the tracker's ``/diagnostics`` until ``received`` stops growing
and prints: messages received, intake rate, whether the real one was fused, journal entries left,
and the DDS losses the tracker counted (key ``lost``; absent before the fix).

``--in-process``: no DDS; a TrackerNode in this process fuses the 4 true observations, then its
observation callback is called directly with ``--junk`` distinct serialised junk observations;
prints the callback rate and the journal entries left (works on trees before the fix too: their
callback takes the deserialised message, and the deserialisation is timed for both).

Usage (under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and your ROS_DOMAIN_ID):
``python scripts/flood_intake.py [--junk 12000] [--real-at 2000] [--no-state] [--in-process]``.
Only local processes; bounded in time (about 1-2 min).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import tempfile
import time


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--junk", type=int, default=12000)
    ap.add_argument("--real-at", type=int, default=2000)
    ap.add_argument("--no-state", action="store_true", help="run the tracker without state_file")
    ap.add_argument("--in-process", action="store_true", help="call the callback directly (no DDS)")
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    obs = _observations()
    return in_process(args, obs) if args.in_process else flood(args, obs)


def _observations() -> list:
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import epoch_unix_s
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    epoch = epoch_unix_s(sc.model)
    return [observation_from_measurement(o, epoch, frame_id="college_station_enu", sensor_id="flood")
            for o in sc.observations]


def _junk(base, k: int):
    """Junk number k: observation ``base`` with its angles shifted by (k + 1) x 1e-6 rad."""
    return dataclasses.replace(base, az_rad=base.az_rad + 1e-6 * (k + 1), el_rad=base.el_rad + 1e-6 * (k + 1))


def in_process(args, obs) -> int:
    import rclpy
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message, serialize_message

    from hpgm_ros.msg import encode_angles_observation
    from hpgm_ros.nodes.tracker import TrackerNode

    rclpy.init()
    over = [Parameter("filter.n_particles", value=300), Parameter("truth_wait_s", value=0.0),
            Parameter("metrics_samples", value=100)]
    if not args.no_state:
        over.append(Parameter("state_file", value=tempfile.mkdtemp(prefix="hpgm-intake-") + "/s.state"))
    node = TrackerNode(parameter_overrides=over)
    try:
        for o in obs[:4]:
            node._on_observation(encode_angles_observation(o))
        while not (node.idle and len(node.history) == 4):
            time.sleep(0.05)
        junk = [encode_angles_observation(_junk(obs[1], k)) for k in range(args.junk)]
        raw = [serialize_message(m) for m in junk]
        cls = type(junk[0])
        has_raw = hasattr(node, "_on_observation_raw")
        t0 = time.perf_counter()
        for data in raw:
            if has_raw:
                node._on_observation_raw(data, {"publication_sequence_number": None})
            else:
                node._on_observation(deserialize_message(data, cls))
        dt = time.perf_counter() - t0
        print(f"{'without' if args.no_state else 'with'} state_file: {args.junk / dt:.0f} junk observations/s "
              f"through the callback; journal entries left {len(node.journal)}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def flood(args, obs) -> int:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor

    from hpgm_ros.msg import carrier_type, encode_angles_observation
    from hpgm_ros.nodes.common import OBSERVATION_QOS

    tmp = tempfile.mkdtemp(prefix="hpgm-flood-")
    ns = "/flood"
    params = ["filter.n_particles:=300", "truth_wait_s:=0.0", "metrics_samples:=100"]
    if not args.no_state:
        params.append(f"state_file:={tmp}/s.state")
    log = open(os.path.join(tmp, "tracker.log"), "w")
    proc = subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-r", f"__ns:={ns}",
                             *[a for p in params for a in ("-p", p)]], stdout=log, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node("flood_pub", namespace=ns)
    pub = node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    values: dict[str, str] = {}

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith("tracker: observations") or st.name.endswith("tracker: persistence"):
                values.update({kv.key: kv.value for kv in st.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    ex = SingleThreadedExecutor()
    ex.add_node(node)

    def spin_until(cond, timeout_s):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and not cond():
            ex.spin_once(timeout_sec=0.05)
        return cond()

    try:
        if not spin_until(lambda: pub.get_subscription_count() > 0, 60):
            print("tracker did not start", open(log.name).read()[-2000:])
            return 1
        for o in obs[:4]:
            pub.publish(encode_angles_observation(o))
        if not spin_until(lambda: values.get("updates") == "4", 90):
            print("no 4 updates", values)
            return 1
        received0 = int(values["received"])
        msgs = []
        for k in range(args.junk):
            if k == args.real_at - 1:
                msgs.append(encode_angles_observation(obs[4]))
            msgs.append(encode_angles_observation(_junk(obs[1], k)))
        t0 = time.monotonic()
        for m in msgs:
            pub.publish(m)
        t_pub = time.monotonic() - t0
        last, last_change = None, time.monotonic()
        while time.monotonic() - last_change < 3.0 and time.monotonic() - t0 < 120:
            ex.spin_once(timeout_sec=0.05)
            if values.get("received") != last:
                last, last_change = values.get("received"), time.monotonic()
        got = int(values["received"]) - received0
        dt = last_change - t0
        print(f"published {len(msgs)} in {t_pub:.2f} s; tracker received {got} of {len(msgs)} "
              f"({got / max(dt, 1e-9):.0f}/s over {dt:.1f} s); real observation fused: {values.get('updates') == '5'} "
              f"(updates {values.get('updates')}); rejected old {values.get('rejected_old')}, duplicates "
              f"{values.get('duplicates')}, overflow {values.get('rejected_overflow', 'n/a')}; journal entries left "
              f"{values.get('journal_pending')}; DDS losses counted {values.get('lost', 'n/a (no counter)')}")
        return 0
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
