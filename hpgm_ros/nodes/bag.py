"""``python -m hpgm_ros bag record|play|info FILE``: rosbag2 files without the ``ros2`` CLI.

The PyPI wheels ship no ``ros2 bag``; this command records and replays the hpgm topics with
`rosbags <https://gitlab.com/ternaris/rosbags>`_ (pure Python), in the standard rosbag2 format
(``sqlite3`` or ``mcap`` storage, metadata version 9): the layout ``ros2 bag`` on a full ROS 2
install reads and writes (not checked here: these machines have no ``ros2`` CLI).

``record FILE`` subscribes (serialized, ``raw=True``: the bytes are stored as received) to
``hpgm/observations``, ``hpgm/truth`` and ``hpgm/characteristics`` (relative names resolve
under ``--namespace``; ``--topics`` chooses others), each with the durability and reliability
its publishers offer (so the latched bounds are recorded even if published before recording
started), and stores each message with its receive time (ns, node clock) and the offered QoS.
It stops after ``--duration`` s, after ``--count`` messages on the first topic, or on
Ctrl-C/SIGTERM, and closes the bag properly in each case.

``play FILE`` publishes every stored message in receive-time order at ``--rate`` times the
recorded speed (``--rate 0``: all at once, a burst), after at least ``--wait-subscribers``
subscribers matched each topic (up to ``--wait-timeout`` s). Topics recorded as transient_local
are played latched (reliable, transient_local, depth 1); the others reliable, volatile, depth
5000 (the tracker's ``observation_depth``). ``--remap /old_ns:=/new_ns`` renames topics by
prefix. The tracker orders by ``header.stamp`` (the observation epoch), so the replay speed
changes nothing in the estimate: a bag replayed at any rate gives the estimate of the live run.
Replaying a bag twice into one tracker makes the epochs jump back: set the tracker's
``reset_on_time_jump_s``.

``record --mcap OUT.mcap`` records the same into one MCAP file instead (:class:`McapFileWriter`,
the ``mcap`` library: profile ``ros2``, ``ros2msg`` schemas with the full message definitions, ``cdr``
messages): a file Foxglove opens as it is (docs/REPORT.md, "Foxglove").

``info FILE`` prints the duration, and per topic its type, count and offered durability.

Exit codes: ``record`` 0 when at least one message was recorded, else 1; ``play`` 0 when every
message was published, 1 for an empty selection or an interrupted replay.

Uses ``ROS_DOMAIN_ID`` and (default ``LOCALHOST``) ``ROS_AUTOMATIC_DISCOVERY_RANGE``.
"""
from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["DEFAULT_TOPICS", "BagMessage", "McapFileWriter", "Recorder", "Player", "read_bag", "write_bag", "write_mcap",
           "add_arguments", "run"]

#: Topics recorded by default (relative: resolved under --namespace).
DEFAULT_TOPICS = ("hpgm/observations", "hpgm/truth", "hpgm/characteristics")
#: Depth of the volatile topics on replay (the tracker's default observation_depth).
PLAY_DEPTH = 5000
_INFINITE = (2147483647, 4294967295)  # rosbag2's "infinite" QoS duration (sec, nsec)


@dataclass(frozen=True)
class BagMessage:
    """One stored message: topic, type ("pkg/msg/Type"), receive time (ns), CDR bytes, latched?"""

    topic: str
    type_name: str
    t_ns: int
    data: bytes
    latched: bool = False

    def deserialize(self):
        """The rclpy message object (``rclpy.serialization.deserialize_message``)."""
        from rclpy.serialization import deserialize_message

        return deserialize_message(self.data, message_class(self.type_name))


def _allowed_types() -> frozenset[str]:
    from hpgm_ros.msg import CARRIERS

    return frozenset({*CARRIERS.values(), "nav_msgs/msg/Odometry", "visualization_msgs/msg/Marker",
                      "visualization_msgs/msg/MarkerArray", "diagnostic_msgs/msg/DiagnosticArray"})


#: The only message types ``bag record`` subscribes to and ``bag play`` decodes:
#: the carriers of the logical messages (:data:`hpgm_ros.msg.CARRIERS`) and the Odometry, Marker,
#: MarkerArray and DiagnosticArray types the nodes publish. Any other type name (a bag's, or a
#: publisher's in the graph) is never imported: ``message_class("this/msg/X")`` would have run
#: ``import this``, and a module planted beside the bag would have executed.
ALLOWED_TYPES = _allowed_types()


class UnknownTypeError(ValueError):
    """A message type outside :data:`ALLOWED_TYPES` (not imported)."""


def canonical_type(type_name: str) -> str:
    """``"pkg/msg/Type"`` of ``"pkg/msg/Type"`` or ``"pkg/Type"`` (other forms are returned as given)."""
    parts = str(type_name).split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else str(type_name)


def message_class(type_name: str) -> type:
    """rclpy message class of ``"pkg/msg/Type"`` (or ``"pkg/Type"``) in :data:`ALLOWED_TYPES`.

    Raises :class:`UnknownTypeError` for any other name, before importing anything.
    """
    name = canonical_type(type_name)
    if name not in ALLOWED_TYPES:
        from hpgm_ros.msg.errors import clip

        raise UnknownTypeError(f"message type {clip(type_name)!r} is not one hpgm_ros records or plays "
                               f"({', '.join(sorted(ALLOWED_TYPES))}); not imported")
    pkg, _, cls = name.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), cls)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {type_name!r} is not installed (pip install ros-<pkg>)") from None


def type_name_of(msg) -> str:
    """``"pkg/msg/Type"`` of an rclpy message object."""
    return f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"


def resolve(topic: str, namespace: str) -> str:
    """Absolute topic name of ``topic`` under ``namespace``."""
    if topic.startswith("/"):
        return topic
    ns = "/" + namespace.strip("/")
    return (ns.rstrip("/") + "/" + topic) if ns != "/" else "/" + topic


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_KILTED)


def _bag_qos(latched: bool, best_effort: bool = False):
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(*_INFINITE)
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else PLAY_DEPTH,
               reliability=QosReliability.BEST_EFFORT if best_effort else QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
               deadline=inf, lifespan=inf, liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=inf,
               avoid_ros_namespace_conventions=False)


def _storage(name: str):
    from rosbags.rosbag2 import StoragePlugin

    try:
        return {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[name]
    except KeyError:
        raise ValueError(f"storage {name!r}: choose sqlite3 or mcap") from None


class _BagWriter:
    """A rosbags Writer plus one connection per topic (added on first use)."""

    def __init__(self, path: str | Path, storage: str = "sqlite3"):
        from rosbags.rosbag2 import Writer

        self.path = Path(path)
        self._writer = Writer(self.path, version=9, storage_plugin=_storage(storage))
        self._writer.open()
        self._store = _typestore()
        self._conns: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def add(self, topic: str, type_name: str, latched: bool, best_effort: bool = False) -> None:
        if topic in self._conns:
            return
        self._conns[topic] = self._writer.add_connection(
            topic, type_name, typestore=self._store, offered_qos_profiles=[_bag_qos(latched, best_effort)])
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.write(self._conns[topic], int(t_ns), data)
        self.counts[topic] += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


class McapFileWriter:
    """One MCAP file (not a rosbag2 directory) written with the ``mcap`` library: profile ``ros2``,
    one ``ros2msg`` schema per type (the full message definition with its dependencies, from the
    rosbags type store: what Foxglove and ``ros2 bag`` decode CDR with), one ``cdr`` channel per
    topic with its offered QoS in the channel metadata, each message at its receive time."""

    def __init__(self, path: str | Path):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        # O_EXCL (with O_CREAT it also refuses any link, dangling or not) and O_NOFOLLOW: an
        # exists() check then open("wb") wrote through a planted dangling link.
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        self._fh = os.fdopen(fd, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD if _has_zstd() else CompressionType.NONE)
        self._writer.start(profile="ros2", library="hpgm_ros bag record --mcap")
        self._store = _typestore()
        self._schemas: dict[str, int] = {}
        self._conns: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def add(self, topic: str, type_name: str, latched: bool, best_effort: bool = False) -> None:
        if topic in self._conns:
            return
        if type_name not in self._schemas:
            text, _ = self._store.generate_msgdef(type_name, ros_version=2)
            self._schemas[type_name] = self._writer.register_schema(name=type_name, encoding="ros2msg",
                                                                    data=text.encode("utf-8"))
        qos = ("- history: 1\n  depth: 1\n  reliability: " + ("2" if best_effort else "1") + "\n  durability: "
               + ("1" if latched else "2") + "\n")
        self._conns[topic] = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                                           schema_id=self._schemas[type_name],
                                                           metadata={"offered_qos_profiles": qos})
        self.counts[topic] = 0

    def write(self, topic: str, t_ns: int, data: bytes) -> None:
        self._writer.add_message(self._conns[topic], log_time=int(t_ns), data=bytes(data), publish_time=int(t_ns),
                                 sequence=self.counts[topic])
        self.counts[topic] += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.finish()
            self._fh.close()
            self._writer = None


def _has_zstd() -> bool:
    try:
        import zstandard  # noqa: F401
    except ImportError:
        return False
    return True


def write_mcap(path: str | Path, messages) -> dict[str, int]:
    """Write :class:`BagMessage` items to a new MCAP file (:class:`McapFileWriter`); counts per topic."""
    w = McapFileWriter(path)
    try:
        for m in messages:
            w.add(m.topic, m.type_name, m.latched)
            w.write(m.topic, m.t_ns, m.data)
    finally:
        w.close()
    return dict(w.counts)


def write_bag(path: str | Path, messages, storage: str = "sqlite3") -> dict[str, int]:
    """Write ``messages`` to a new rosbag2 at ``path``; return the count per topic.

    ``messages``: iterable of :class:`BagMessage`, or of ``(topic, t_ns, rclpy message[,
    latched])`` tuples (serialized with ``rclpy.serialization.serialize_message``).
    """
    w = _BagWriter(path, storage)
    try:
        for m in messages:
            if not isinstance(m, BagMessage):
                from rclpy.serialization import serialize_message

                topic, t_ns, msg, *rest = m
                m = BagMessage(topic, type_name_of(msg), int(t_ns), serialize_message(msg), bool(rest and rest[0]))
            w.add(m.topic, m.type_name, m.latched)
            w.write(m.topic, m.t_ns, m.data)
    finally:
        w.close()
    return dict(w.counts)


#: Largest bag ``bag play`` / :func:`read_bag` reads, bytes (all files of the bag together; the
#: messages are held in memory). ``--max-bytes`` raises it.
DEFAULT_BAG_MAX_BYTES = 1 << 30


def check_bag_path(path: str | Path, max_bytes: int = DEFAULT_BAG_MAX_BYTES) -> None:
    """Refuse a bag that is not regular files of at most ``max_bytes`` in all (ValueError, nothing opened).

    ``path`` is a bag directory or one ``.db3``/``.mcap`` file; every entry of the directory must
    be a regular file or a directory (a FIFO, device or socket would block or never end the
    read), ``metadata.yaml`` at most 1 MiB and without YAML anchors/aliases.
    """
    from hpgm_ros.fileio import file_kind, load_yaml_no_aliases, read_text_capped, safe_text

    p = Path(path)
    st = os.stat(p)  # the bag itself may be a link (the user's choice); its entries are looked at unfollowed
    entries = [p] if not os.path.isdir(p) else [p / n for n in sorted(os.listdir(p))]
    total = 0
    for e in entries:
        est = os.lstat(e) if e != p else st
        kind = file_kind(est.st_mode)
        if kind == "a directory" and e != p:
            continue
        if kind is not None:
            raise ValueError(f"bag {safe_text(str(p), 200, quote=False)}: {safe_text(e.name, 80, quote=False)} is "
                             f"{kind}, not a regular file: refused")
        total += est.st_size
    if total > max_bytes:
        raise ValueError(f"bag {safe_text(str(p), 200, quote=False)} holds {total} bytes, more than the cap of {max_bytes} "
                         "(raise it with --max-bytes)")
    meta = p / "metadata.yaml"
    if os.path.isdir(p) and os.path.lexists(meta):
        try:
            load_yaml_no_aliases(read_text_capped(meta, 1 << 20), "bag metadata.yaml")
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"bag metadata.yaml: {getattr(exc, 'strerror', None) or exc}") from None


def read_bag(path: str | Path, topics=None, *, max_bytes: int = DEFAULT_BAG_MAX_BYTES) -> list[BagMessage]:
    """Every message of the rosbag2 at ``path`` (optionally only ``topics``), in time order.

    :func:`check_bag_path` first (regular files, at most ``max_bytes`` in all).
    """
    from rosbags.interfaces import QosDurability
    from rosbags.rosbag2 import Reader

    check_bag_path(path, max_bytes)
    out = []
    with Reader(Path(path)) as reader:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        if not conns:  # (rosbags reads every connection when given none)
            return out
        latched = {}
        for c in conns:
            profiles = getattr(c.ext, "offered_qos_profiles", None) or []
            latched[c.id] = bool(profiles) and all(q.durability == QosDurability.TRANSIENT_LOCAL for q in profiles)
        for conn, t_ns, data in reader.messages(connections=conns):
            out.append(BagMessage(conn.topic, conn.msgtype, int(t_ns), bytes(data), latched[conn.id]))
    out.sort(key=lambda m: m.t_ns)  # stable: equal times keep the stored order
    return out


# ------------------------------------------------------------------------------------ recorder
class Recorder:
    """Records ``topics`` seen by ``node`` into a new bag; call :meth:`poll` while spinning.

    Topics are subscribed once a publisher appears (type and QoS from the graph), raw, and each
    message is written with the node clock's receive time. ``counts`` = messages per topic.
    """

    def __init__(self, node, path: str | Path, topics=DEFAULT_TOPICS, namespace: str = "/", storage: str = "sqlite3"):
        self.node = node
        self.topics = [resolve(t, namespace) for t in topics]
        self._bag = McapFileWriter(path) if storage == "mcap-file" else _BagWriter(path, storage)
        self._subs: dict[str, object] = {}
        #: topics not recorded because their type is outside ALLOWED_TYPES: {topic: type name}
        self.skipped: dict[str, str] = {}
        self.poll()

    @property
    def counts(self) -> dict[str, int]:
        return {t: self._bag.counts.get(t, 0) for t in self.topics}

    @property
    def subscribed(self) -> list[str]:
        return list(self._subs)

    def poll(self) -> None:
        """Subscribe to the topics whose publishers have appeared since the last call."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        missing = [t for t in self.topics if t not in self._subs]
        if not missing or self._bag is None:
            return
        types = dict(self.node.get_topic_names_and_types())
        for topic in missing:
            infos = self.node.get_publishers_info_by_topic(topic)
            if topic not in types or not infos:
                continue
            type_name = types[topic][0]
            if canonical_type(type_name) not in ALLOWED_TYPES:
                if topic not in self.skipped:
                    from hpgm_ros.msg.errors import clip

                    self.skipped[topic] = type_name
                    self.node.get_logger().warning(f"bag record: {topic} has type {clip(type_name)!r}, not one "
                                                   "hpgm_ros records: not subscribed (never imported)")
                continue
            latched = all(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
            best_effort = any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos)
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if latched else PLAY_DEPTH,
                             reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
            self._bag.add(topic, type_name, latched, best_effort)
            self._subs[topic] = self.node.create_subscription(
                message_class(type_name), topic, lambda data, t=topic: self._write(t, data), qos, raw=True)

    def _write(self, topic: str, data: bytes) -> None:
        if self._bag is not None:
            self._bag.write(topic, self.node.get_clock().now().nanoseconds, data)

    def close(self) -> None:
        """Stop recording and finish the bag (writes metadata.yaml)."""
        for sub in self._subs.values():
            self.node.destroy_subscription(sub)
        self._subs.clear()
        if self._bag is not None:
            self._bag.close()
            self._bag = None


# ------------------------------------------------------------------------------------ player
class Player:
    """Publishes a bag's messages from ``node`` at ``rate`` x recorded speed (0: at once).

    Call :meth:`start` (after :meth:`ready`), then :meth:`step` while spinning until
    :attr:`finished`. ``remap``: ``{old_prefix: new_prefix}`` applied to topic names.
    """

    def __init__(self, node, path: str | Path, topics=None, remap: dict[str, str] | None = None, rate: float = 1.0,
                 max_bytes: int = DEFAULT_BAG_MAX_BYTES):
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        from hpgm_ros.nodes.common import Pacer

        if rate < 0:
            raise ValueError(f"rate must be >= 0 (0 = as fast as possible), got {rate}")
        self.node = node
        self.rate = float(rate)
        #: messages of a type outside ALLOWED_TYPES, per type name: skipped, never decoded or imported
        self.skipped: dict[str, int] = {}
        self.messages = []
        for m in read_bag(path, topics, max_bytes=max_bytes):
            if canonical_type(m.type_name) in ALLOWED_TYPES:
                self.messages.append(m)
            else:
                self.skipped[m.type_name] = self.skipped.get(m.type_name, 0) + 1
        for type_name, n in self.skipped.items():
            from hpgm_ros.msg.errors import clip

            node.get_logger().warning(f"bag play: {n} message(s) of type {clip(type_name)!r} skipped: not a type "
                                      "hpgm_ros plays (never imported)")
        self.remap = dict(remap or {})
        self._pubs: dict[str, object] = {}
        for m in self.messages:
            name = self.rename(m.topic)
            if name in self._pubs:
                continue
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1 if m.latched else PLAY_DEPTH,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if m.latched else DurabilityPolicy.VOLATILE)
            self._pubs[name] = node.create_publisher(message_class(m.type_name), name, qos)
        t_first = self.messages[0].t_ns if self.messages else 0
        self.pacer = Pacer([(m.t_ns - t_first) / 1e9 for m in self.messages], self.rate)

    def rename(self, topic: str) -> str:
        for old, new in self.remap.items():
            if topic == old or topic.startswith(old.rstrip("/") + "/"):
                return new.rstrip("/") + topic[len(old.rstrip("/")):]
        return topic

    @property
    def topics(self) -> list[str]:
        return list(self._pubs)

    def ready(self, n_subscribers: int = 1) -> bool:
        """Every played topic has at least ``n_subscribers`` matched subscriptions."""
        return all(p.get_subscription_count() >= n_subscribers for p in self._pubs.values())

    def start(self) -> None:
        self.pacer.start()

    @property
    def published(self) -> int:
        return self.pacer.released

    @property
    def finished(self) -> bool:
        return self.pacer.finished

    def step(self) -> int:
        """Publish every message whose (scaled) time has come; return how many were published."""
        due = self.pacer.release()
        for i in due:
            m = self.messages[i]
            self._pubs[self.rename(m.topic)].publish(m.data)
        return len(due)

    def next_due_s(self) -> float:
        """Wall seconds until the next message is due (0 when due or finished)."""
        return self.pacer.wait_s()


# ------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    rec = sub.add_parser("record", help="record topics into a new rosbag2")
    rec.add_argument("file", nargs="?", default=None, help="bag directory to create (must not exist)")
    rec.add_argument("--mcap", metavar="OUT.mcap", default=None,
                     help="record into one MCAP file instead (ros2msg schemas, CDR; opens in Foxglove)")
    rec.add_argument("--topics", nargs="+", default=list(DEFAULT_TOPICS),
                     help=f"topics (default: {' '.join(DEFAULT_TOPICS)}; relative names resolve under --namespace)")
    rec.add_argument("--namespace", default="/", help="namespace of relative topics (default /)")
    rec.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="storage plugin (default sqlite3)")
    rec.add_argument("--duration", type=float, default=0.0, help="stop after S wall seconds (default 0: no limit)")
    rec.add_argument("--count", type=int, default=0, help="stop after N messages on the first topic (default 0: no limit)")
    play = sub.add_parser("play", help="publish a rosbag2's messages")
    play.add_argument("file", help="bag directory (or .db3/.mcap file)")
    play.add_argument("--max-bytes", type=int, default=DEFAULT_BAG_MAX_BYTES, metavar="B",
                      help=f"refuse a bag larger than B bytes in all (default {DEFAULT_BAG_MAX_BYTES})")
    play.add_argument("--rate", type=float, default=1.0, help="speed factor of the recorded timing (0: all at once)")
    play.add_argument("--topics", nargs="+", default=None, help="play only these (recorded, absolute) topics")
    play.add_argument("--remap", action="append", default=[], metavar="OLD:=NEW",
                      help="rename topics by prefix, e.g. /target_a:=/target_b (repeatable)")
    play.add_argument("--wait-subscribers", type=int, default=1,
                      help="wait until each topic has N subscribers before playing (default 1; 0: do not wait)")
    play.add_argument("--wait-timeout", type=float, default=10.0, help="give up waiting after S s and play (default 10)")
    info = sub.add_parser("info", help="print a rosbag2's topics, types and counts")
    info.add_argument("file", help="bag directory")


def _remaps(items) -> dict[str, str]:
    out = {}
    for item in items:
        old, sep, new = item.partition(":=")
        if not sep or not old.startswith("/") or not new.startswith("/"):
            raise SystemExit(f"bag play: --remap {item!r} is not /OLD:=/NEW")
        out[old] = new
    return out


def _info(path: str) -> int:
    from rosbags.rosbag2 import Reader

    with Reader(Path(path)) as reader:
        print(f"bag: {path}")
        print(f"duration: {reader.duration / 1e9:.3f} s, messages: {reader.message_count}")
        for c in reader.connections:
            profiles = getattr(c.ext, "offered_qos_profiles", None) or []
            dur = ", ".join(sorted({q.durability.name.lower() for q in profiles})) or "?"
            print(f"  {c.topic}: {c.msgtype}, {c.msgcount} message(s), {dur}")
    return 0


def run(args) -> int:
    if args.action == "info":
        return _info(args.file)
    if args.action == "record" and (args.file is None) == (getattr(args, "mcap", None) is None):
        print("python -m hpgm_ros bag record: give FILE (a rosbag2 directory) or --mcap OUT.mcap (one MCAP file)",
              file=sys.stderr)
        return 2
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context, args=[])
    stop = {"flag": False}

    def _term(_signum, _frame):
        stop["flag"] = True

    try:
        signal.signal(signal.SIGTERM, _term)
    except ValueError:  # not the main thread
        pass
    node = None
    try:
        node = rclpy.create_node(f"hpgm_bag_{args.action}", context=context, start_parameter_services=False)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        if args.action == "record":
            rec = Recorder(node, args.mcap or args.file, args.topics, args.namespace,
                           "mcap-file" if args.mcap else args.storage)
            first = rec.topics[0]
            t_end = time.monotonic() + args.duration if args.duration > 0 else float("inf")
            print(f"bag record: {args.mcap or args.file} <- {', '.join(rec.topics)} (ROS_DOMAIN_ID="
                  f"{os.environ.get('ROS_DOMAIN_ID', '0')})", file=sys.stderr, flush=True)
            try:
                while not stop["flag"] and time.monotonic() < t_end and not (args.count and rec.counts[first] >= args.count):
                    executor.spin_once(timeout_sec=0.05)
                    rec.poll()
            except KeyboardInterrupt:
                pass
            finally:
                counts = rec.counts
                rec.close()
            print("bag record: " + ", ".join(f"{t} {n}" for t, n in counts.items()), file=sys.stderr)
            return 0 if any(counts.values()) else 1
        # play
        try:
            player = Player(node, args.file, args.topics, _remaps(args.remap), args.rate, args.max_bytes)
        except (ValueError, OSError) as exc:
            print(f"bag play: {getattr(exc, 'strerror', None) or exc}", file=sys.stderr)
            return 2
        if not player.messages:
            print(f"bag play: {args.file} holds no message{' on ' + ', '.join(args.topics) if args.topics else ''}",
                  file=sys.stderr)
            return 1
        deadline = time.monotonic() + args.wait_timeout
        while args.wait_subscribers and not player.ready(args.wait_subscribers) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if args.wait_subscribers and not player.ready(args.wait_subscribers):
            print(f"bag play: fewer than {args.wait_subscribers} subscriber(s) on some topic after "
                  f"{args.wait_timeout:g} s; playing anyway", file=sys.stderr)
        player.start()
        try:
            while not stop["flag"] and not player.finished:
                player.step()
                executor.spin_once(timeout_sec=min(0.05, player.next_due_s()))
            # let reliable delivery finish before the publishers go away
            t_flush = time.monotonic() + 1.0
            while time.monotonic() < t_flush:
                executor.spin_once(timeout_sec=0.05)
        except KeyboardInterrupt:
            pass
        skipped = sum(player.skipped.values())
        print(f"bag play: {player.published} of {len(player.messages)} message(s) published on "
              f"{', '.join(player.topics)}" + (f"; {skipped} of an unknown type skipped" if skipped else ""),
              file=sys.stderr)
        return 0 if player.finished else 1
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
