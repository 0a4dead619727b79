"""``python -m hpgm_ros echo [TOPIC]``: print hpgm_ros messages decoded, like ``ros2 topic echo``.

The topic's type is discovered from the graph (waiting up to ``--timeout``), the subscription
copies the publisher's durability (so a latched ``hpgm/posterior`` prints the current estimate
at once; a transient_local subscription to a volatile publisher would receive nothing), and
each message is decoded with :func:`hpgm_ros.msg.decode` and printed with
:func:`hpgm_ros.msg.format_summary`, messages separated by ``---``. Messages that are not
hpgm_ros carriers (``/diagnostics``, markers, the truth Odometry) are printed as rclpy prints
them. Uses ``ROS_DOMAIN_ID`` and (default ``LOCALHOST``) ``ROS_AUTOMATIC_DISCOVERY_RANGE``.

Only the message types of the bag's allow-list (:data:`hpgm_ros.nodes.bag.ALLOWED_TYPES`) are
subscribed: a topic of any other type is refused (exit code 2) without importing its package.

Exit code 0 after ``--count`` messages, 1 when nothing (or too little) arrived in ``--timeout``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("topic", nargs="?", default="/hpgm/posterior",
                        help="topic name (default /hpgm/posterior; relative names resolve under --namespace)")
    parser.add_argument("--count", type=int, default=0, help="exit after N messages (default 0: until Ctrl-C)")
    parser.add_argument("--timeout", type=float, default=0.0,
                        help="give up after S seconds without reaching --count (default 0: wait forever)")
    parser.add_argument("--namespace", default="/", help="namespace for a relative topic (default /)")
    parser.add_argument("--raw", action="store_true", help="print the carrier message instead of the decoded one")


def _message_class(type_name: str):
    """The class of a type in the bag's allow-list (:data:`hpgm_ros.nodes.bag.ALLOWED_TYPES`); any
    other name a publisher announces raises :class:`~hpgm_ros.nodes.bag.UnknownTypeError` before
    anything is imported (``import_module`` of a publisher's package name would run a module
    planted in the current directory)."""
    from hpgm_ros.nodes.bag import message_class

    return message_class(type_name)


def _diagnostics_text(msg) -> str:
    """A plain DiagnosticArray (e.g. /diagnostics) as YAML-like text."""
    from hpgm_ros.msg.stamps import stamp_iso, time_to_seconds

    levels = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
    lines = [f"DiagnosticArray:  # stamp {stamp_iso(time_to_seconds(msg.header.stamp))}"]
    for st in msg.status:
        level = levels.get(int.from_bytes(bytes(st.level), "little") if isinstance(st.level, bytes) else int(st.level), "?")
        lines.append(f"  - name: {st.name}")
        lines.append(f"    level: {level}")
        lines.append(f"    message: {st.message}")
        lines += [f"    {kv.key}: {kv.value}" for kv in st.values]
    return "\n".join(lines)


def _resolve(topic: str, namespace: str) -> str:
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/")
    return (ns.rstrip("/") + "/" + topic) if ns != "/" else "/" + topic


def run(args) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from hpgm_ros.msg import MessageError, decode, format_summary

    topic = _resolve(args.topic, args.namespace)
    deadline = time.monotonic() + args.timeout if args.timeout > 0 else float("inf")
    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    node = None
    received = 0
    try:
        node = rclpy.create_node("hpgm_echo", context=context, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        # ---- discover the type and the publishers' durability
        type_name, durability, waited_msg = None, DurabilityPolicy.VOLATILE, False
        while time.monotonic() < deadline:
            types = dict(node.get_topic_names_and_types())
            infos = node.get_publishers_info_by_topic(topic)
            if topic in types and infos:
                type_name = types[topic][0]
                if all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos):
                    durability = DurabilityPolicy.TRANSIENT_LOCAL
                break
            if not waited_msg:
                print(f"echo: waiting for a publisher on {topic} (ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID', '0')})",
                      file=sys.stderr, flush=True)
                waited_msg = True
            executor.spin_once(timeout_sec=0.1)
        if type_name is None:
            print(f"echo: no publisher on {topic} within {args.timeout:g} s", file=sys.stderr)
            return 1
        try:
            cls = _message_class(type_name)
        except ValueError as exc:  # UnknownTypeError: a type outside the allow-list, not imported
            print(f"echo: {exc}", file=sys.stderr)
            return 2
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=durability)

        def on_message(msg) -> None:
            nonlocal received
            if args.count and received >= args.count:
                return
            received += 1
            text = None
            if not args.raw:
                try:
                    text = format_summary(decode(msg))
                except MessageError:
                    text = None
            if text is None and not args.raw and hasattr(msg, "status"):
                text = _diagnostics_text(msg)
            print(text if text is not None else str(msg))
            print("---", flush=True)

        node.create_subscription(cls, topic, on_message, qos)
        while time.monotonic() < deadline and not (args.count and received >= args.count):
            executor.spin_once(timeout_sec=0.1)
        if args.count and received < args.count:
            print(f"echo: {received} of {args.count} message(s) on {topic} within {args.timeout:g} s", file=sys.stderr)
            return 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
