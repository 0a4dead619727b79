"""Shared pieces of the hpgm_ros nodes: QoS profiles, topic names, declared parameters,
diagnostics, the truth carrier, epochs and the ``main()`` wrapper.

Everything here is a thin rclpy adapter; the numerics stay in the core layers (docs/ARCHITECTURE.md).

Topics are **relative** (``hpgm/observations``), so ``--ros-args -r __ns:=/target_7`` puts a
whole simulator/characteristics/tracker chain under ``/target_7``; only ``/diagnostics`` is
absolute (the ROS convention, one aggregated health topic). QoS follows ``ROS2.md``:

==========================  ==========================  ========================================
topic                       profile                     why
==========================  ==========================  ========================================
hpgm/observations           reliable, volatile, 5000    nothing dropped while the tracker computes
                                                        (tracker parameter ``observation_depth``)
hpgm/truth                  reliable, volatile, 5000    evaluation only (same as observations)
hpgm/characteristics        reliable, transient_local,  latched: a tracker started later still
                            depth 1                     receives the bounds
hpgm/posterior(/info,       reliable, transient_local,  latched: ``echo`` started after an update
/mixture, /odometry)        depth 1                     prints the current estimate
hpgm/posterior/markers      reliable, volatile, 10      rviz default subscriber QoS matches
/diagnostics                reliable, volatile, 10      the ROS default (diagnostic_aggregator)
==========================  ==========================  ========================================

A *transient_local* subscriber to a *volatile* publisher is incompatible (nothing arrives):
subscribe to the latched topics with :data:`LATCHED_QOS` or plain volatile QoS, never the
reverse.
"""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Callable, Sequence

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC, FrameModel, Site
from hpgm_ros.msg.errors import clip

__all__ = [
    "OBSERVATION_QOS", "OBSERVATION_DEPTH", "observation_qos", "TRUTH_QOS", "LATCHED_QOS", "MARKER_QOS",
    "DIAGNOSTICS_QOS",
    "TOPIC_OBSERVATIONS", "TOPIC_TRUTH", "TOPIC_CHARACTERISTICS", "TOPIC_POSTERIOR",
    "TOPIC_POSTERIOR_INFO", "TOPIC_MIXTURE", "TOPIC_MARKERS", "TOPIC_ODOMETRY", "TOPIC_DIAGNOSTICS",
    "ECI_FRAME_ID", "ParamSpec", "RECONFIGURE_PARAM", "blas_threads_param", "declare_parameters", "site_params",
    "frame_params", "diagnostic_status", "diagnostic_array",
    "encode_truth_odometry", "decode_truth_odometry", "epoch_unix_s", "parse_epoch_utc",
    "frame_model_from", "site_from", "site_frame_id", "steady_clock", "run_node", "level_name",
    "graph_exposure", "log_graph_exposure", "SPIN_PERIOD_S",
]

# ----------------------------------------------------------------------------------------- QoS
#: Default history depth of the observation (and truth) topics, messages.
#:
#: Measured (test/test_load.py): a KEEP_LAST reader whose executor has not yet taken a burst keeps
#: only the newest ``depth`` samples and silently drops the older ones (a 1500-message burst into
#: depth 1000 lost the first 500), so the depth must hold the largest burst. 5000 is Fast DDS's
#: default ``resource_limits.max_samples``: a deeper KEEP_LAST (or KEEP_ALL) history still stops at
#: 5000 unread samples unless a Fast DDS XML profile raises that limit. An unused depth costs no
#: memory (the history allocates per sample).
OBSERVATION_DEPTH = 5000


def observation_qos(depth: int = OBSERVATION_DEPTH) -> QoSProfile:
    """Reliable + volatile, KEEP_LAST ``depth`` (messages): the observation/truth profile."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth),
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


#: Observations: reliable + volatile, deep queue so a burst (a fast replay, a bag) is never dropped
#: while the tracker is busy (the subscription callback only enqueues).
OBSERVATION_QOS = observation_qos()
#: Truth (evaluation only): same as the observations.
TRUTH_QOS = OBSERVATION_QOS
#: Latched topics: the last message is delivered to subscribers that join later.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: rviz markers: reliable + volatile (rviz's default subscription QoS is compatible).
MARKER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
#: /diagnostics: the ROS default profile (depth 10).
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)

# -------------------------------------------------------------------------------------- topics
TOPIC_OBSERVATIONS = "hpgm/observations"
TOPIC_TRUTH = "hpgm/truth"
TOPIC_CHARACTERISTICS = "hpgm/characteristics"
TOPIC_POSTERIOR = "hpgm/posterior"
TOPIC_POSTERIOR_INFO = "hpgm/posterior/info"
TOPIC_MIXTURE = "hpgm/posterior/mixture"
TOPIC_MARKERS = "hpgm/posterior/markers"
TOPIC_ODOMETRY = "hpgm/posterior/odometry"
TOPIC_DIAGNOSTICS = "/diagnostics"

#: frame_id of every Earth-centred inertial quantity (the filter frame).
ECI_FRAME_ID = "eci"


# ---------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: name, default, description (with the unit) and optional range.

    ``default`` fixes the type (bool, int, float, str, list of str / float). ``lo``/``hi`` give
    an inclusive ``floating_point_range`` (float) or ``integer_range`` (int); ``read_only``
    parameters can only be set at start-up (params file, ``-p``). ``safety`` parameters (what
    decides which observations are believed, or what an update costs) are read-only at run time
    too, unless the start-up parameter ``allow_runtime_reconfigure`` is true.
    """

    name: str
    default: Any
    description: str
    lo: float | int | None = None
    hi: float | int | None = None
    read_only: bool = False
    choices: tuple[str, ...] = ()
    safety: bool = False


#: Declared first by :func:`declare_parameters` on any node with a ``safety`` parameter.
RECONFIGURE_PARAM = ParamSpec(
    "allow_runtime_reconfigure", False,
    "Start-up only. false (default): the safety-relevant parameters (site tolerance, sigma limits, duplicate "
    "tolerance, epoch window, metrics samples, reorder delay, time-jump reset, truth wait, future limit, "
    "the catalog's batch delay) are read-only once the node runs, so nobody on the graph can "
    "widen what is believed; true: they can be changed at run time through the parameter service.",
    read_only=True)


def blas_threads_param() -> ParamSpec:
    """The read-only ``blas_threads`` parameter every node has (:func:`declare_parameters`)."""
    from hpgm_ros.threads import DEFAULT_BLAS_THREADS

    return ParamSpec("blas_threads", DEFAULT_BLAS_THREADS,
                     "Threads of each BLAS/OpenMP pool (numpy, scipy, scikit-learn) of this process, set at "
                     f"start-up (default {DEFAULT_BLAS_THREADS}, the fastest for the filter; docs/RESULTS.md). "
                     "Nodes sharing a process share the pools: the last one started sets them.",
                     1, 256, True)


def declare_parameters(node, specs: Sequence[ParamSpec]) -> dict[str, Any]:
    """Declare ``specs`` on ``node`` with ParameterDescriptors; return ``{name: value}``.

    Every node also gets :func:`blas_threads_param` (unless ``specs`` has its own), applied at
    once with :func:`hpgm_ros.threads.limit_threads`, so the thread pools are the program's
    choice, not an environment variable's.

    Out-of-range values (from a params file or ``-p``) raise at start-up
    (``InvalidParameterValueException``) and are refused at runtime by rclpy itself; a string
    outside ``choices`` raises :class:`ValueError` naming the allowed values.
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType
    from rclpy.parameter import Parameter

    from hpgm_ros.threads import limit_threads

    specs = list(specs)
    if any(s.safety for s in specs) and all(s.name != RECONFIGURE_PARAM.name for s in specs):
        specs.insert(0, RECONFIGURE_PARAM)
    out: dict[str, Any] = {}
    if not any(s.name == "blas_threads" for s in specs):
        specs = [*specs, blas_threads_param()]
    for s in specs:
        text = s.description
        if s.choices:
            text += f" One of: {', '.join(s.choices)}."
        read_only = s.read_only
        if s.safety and not s.read_only:
            read_only = not out.get(RECONFIGURE_PARAM.name, False)
            text += " Read-only at run time unless allow_runtime_reconfigure is true at start-up."
        desc = ParameterDescriptor(name=s.name, description=text, read_only=read_only)
        if isinstance(s.default, bool):
            desc.type = ParameterType.PARAMETER_BOOL
        elif isinstance(s.default, int):
            desc.type = ParameterType.PARAMETER_INTEGER
            if s.lo is not None or s.hi is not None:
                desc.integer_range = [IntegerRange(from_value=int(s.lo), to_value=int(s.hi), step=0)]
        elif isinstance(s.default, float):
            desc.type = ParameterType.PARAMETER_DOUBLE
            if s.lo is not None or s.hi is not None:
                desc.floating_point_range = [FloatingPointRange(from_value=float(s.lo), to_value=float(s.hi), step=0.0)]
        elif isinstance(s.default, str):
            desc.type = ParameterType.PARAMETER_STRING
        elif isinstance(s.default, (list, tuple)):
            is_float = bool(s.default) and isinstance(s.default[0], float)
            desc.type = ParameterType.PARAMETER_DOUBLE_ARRAY if is_float else ParameterType.PARAMETER_STRING_ARRAY
        else:  # pragma: no cover - programming error
            raise TypeError(f"unsupported default for parameter {s.name!r}: {s.default!r}")
        if isinstance(s.default, (list, tuple)) and not s.default:
            # A plain [] would be declared as BYTE_ARRAY: declare it typed, then set [] when unset
            # (so such a spec cannot be read_only; the node refuses runtime changes itself).
            desc.read_only = False
            p = node.declare_parameter(s.name, Parameter.Type.STRING_ARRAY, desc)
            if p.value is None:
                node.set_parameters([Parameter(s.name, Parameter.Type.STRING_ARRAY, [])])
            value = list(node.get_parameter(s.name).value)
        else:
            value = node.declare_parameter(s.name, list(s.default) if isinstance(s.default, tuple) else s.default,
                                           desc).value
        if s.choices and value not in s.choices:
            raise ValueError(f"parameter {s.name!r} = {value!r}; choose one of {', '.join(s.choices)}")
        out[s.name] = list(value) if isinstance(value, (list, tuple)) else value
    limit_threads(int(out["blas_threads"]))
    return out


def site_params(prefix: str = "site_") -> list[ParamSpec]:
    """Site latitude/longitude/height parameters (defaults: College Station, TX)."""
    from hpgm_ros.astro.frames import COLLEGE_STATION as cs

    return [
        ParamSpec(prefix + "lat_deg", float(cs.lat_deg), "Site geodetic latitude, deg (WGS-84).", -90.0, 90.0, True),
        ParamSpec(prefix + "lon_deg", float(cs.lon_deg), "Site longitude, deg, east positive (WGS-84).", -180.0, 360.0, True),
        ParamSpec(prefix + "height_m", float(cs.h_m), "Site height above the WGS-84 ellipsoid, m.", -11000.0, 100000.0, True),
        ParamSpec(prefix + "frame_id", "college_station_enu",
                  "frame_id of the site's topocentric East-North-Up frame (observations, ENU sigmas).", read_only=True),
    ]


#: ``force_model`` values (:data:`hpgm_ros.analysis.models.FORCE_MODELS`, kept equal by the tests).
FORCE_MODEL_CHOICES = ("point-mass", "j2", "j2-srp", "j2-j3-j4-srp")


def force_options(params: dict) -> dict:
    """``realsky_dynamics_model`` keywords of the ``force_model`` / ``amr_m2_per_kg`` parameters."""
    fm = params.get("force_model", "point-mass")
    if fm == "point-mass":
        return {}
    amr = float(params.get("amr_m2_per_kg", 0.0))
    if fm.endswith("-srp"):
        from hpgm_ros.analysis.models import DEFAULT_AMR_M2_PER_KG
        return {"force_model": fm, "amr_m2_per_kg": amr if amr > 0.0 else DEFAULT_AMR_M2_PER_KG}
    return {"force_model": fm}


def frame_params() -> list[ParamSpec]:
    """Epoch and synodic-plane tilt of the frame model (must agree between nodes)."""
    return [
        ParamSpec("epoch_utc", AUTHORS_EPOCH_UTC.isoformat(),
                  "UTC instant of scenario time t = 0 (ISO 8601). Observation stamps are this epoch + t_s.",
                  read_only=True),
        ParamSpec("moon_plane_tilt_deg", 0.0, "Tilt of the synodic x-y plane to the equator, deg (0 = authors).",
                  0.0, 180.0, True),
        ParamSpec("frames", "paper", "Frame model: paper (the paper's simulated sky) or iers (the real sky: IERS "
                  "Earth orientation, DE421 Sun and Moon, GCRS; epoch_utc is then only the origin of t_s and a "
                  "header stamp is the UTC instant).", read_only=True, choices=("paper", "iers")),
        ParamSpec("dynamics", "cr3bp", "Dynamics: cr3bp (the paper's; with frames iers the CR3BP of the DE421 "
                  "Moon at each propagation) or ephemeris (Earth, Moon, Sun point masses on DE421; frames iers).",
                  read_only=True, choices=("cr3bp", "ephemeris")),
        ParamSpec("force_model", "point-mass", "Forces of the ephemeris dynamics (truth for telescope_sim, the "
                  "filter's for the tracker): point-mass (default), j2, j2-srp, j2-j3-j4-srp (Earth J2-J4 about the "
                  "CIP, cannonball SRP with Earth/Moon shadows; docs/REALSKY.md); dynamics ephemeris, frames iers.",
                  read_only=True, choices=FORCE_MODEL_CHOICES),
        ParamSpec("amr_m2_per_kg", 0.0, "SRP area-to-mass ratio of the *-srp force models, m^2/kg (0 = the presets' "
                  "default, 0.01).", 0.0, 10.0, True),
        ParamSpec("angles", "azel", "Angle pair observed: azel (topocentric, refraction removed) or radec "
                  "(astrometric, light-time corrected, ICRF; frames iers). Observations say their own pair "
                  "(AnglesObservation.angles); this one is the simulator's output and the tracker's own sensor.",
                  read_only=True, choices=("azel", "radec")),
    ]


def parse_epoch_utc(text: str) -> datetime:
    """ISO 8601 text -> aware UTC datetime (naive text is taken as UTC; ``Z`` accepted)."""
    from hpgm_ros.scenarios.realsky import parse_epoch_utc as parse

    try:
        return parse(str(text))
    except ValueError:
        raise ValueError(f"epoch_utc {text!r} is not ISO 8601 (e.g. 2024-05-03T02:41:15+00:00)") from None


def frame_model_from(params: dict):
    """The frame model of the parameters: ``FrameModel`` (``frames: paper``, default) or the ``iers`` model
    with the DE421 Sun and Moon (``frames: iers``; the tilt is then the real Moon's own);
    :func:`hpgm_ros.scenarios.factory.frame_model_for`."""
    from hpgm_ros.scenarios.factory import frame_model_for

    when = parse_epoch_utc(params["epoch_utc"])
    return frame_model_for(params.get("frames", "paper"), when,
                           moon_plane_tilt_rad=math.radians(params["moon_plane_tilt_deg"]))


def check_realsky_params(params: dict) -> None:
    """ValueError for choices that need the real sky under ``frames: paper``."""
    if params.get("force_model", "point-mass") != "point-mass" and params.get("dynamics", "cr3bp") != "ephemeris":
        raise ValueError(f"force_model: {params['force_model']!r} needs dynamics: ephemeris (and frames: iers); "
                         "the CR3BP has point masses only")
    if params.get("frames", "paper") == "paper":
        for name, paper_value in (("dynamics", "cr3bp"), ("angles", "azel")):
            if params.get(name, paper_value) != paper_value:
                raise ValueError(f"{name}: {params[name]!r} needs frames: iers (the paper frames are the CR3BP's "
                                 "own and have no astrometric sky)")


def sensor_and_dynamics_from(params: dict, site, model, sigma_rad: float | None = None):
    """``(measurement model, dynamics model or None)`` of the parameters ``angles`` / ``dynamics``
    in the frame model ``model`` (:func:`hpgm_ros.scenarios.factory.build_models`).

    Paper frames: the paper's ``AzElModel`` and None (the filter's default CR3BP, bit-identical to
    before). ``iers``: the scenario's own models (geometric topocentric az/el or astrometric RA/Dec,
    :mod:`hpgm_ros.sensors.angles`) and ``ephemeris`` or the Moon-frame CR3BP.
    """
    from hpgm_ros.scenarios.factory import build_models

    check_realsky_params(params)
    kw = {} if sigma_rad is None else {"sigma_rad": sigma_rad}
    chosen = build_models(frame_model=model, site=site, angles=params.get("angles", "azel"),
                          dynamics=params.get("dynamics", "cr3bp"), **force_options(params), **kw)
    return chosen.sensor, chosen.dynamics


def site_from(params: dict, prefix: str = "site_") -> Site:
    return Site(params[prefix + "lat_deg"], params[prefix + "lon_deg"], params[prefix + "height_m"])


def site_frame_id(params: dict, prefix: str = "site_") -> str:
    return params[prefix + "frame_id"]


def epoch_unix_s(model: FrameModel) -> float:
    """Unix time (s since 1970-01-01 UTC) of the model's t = 0; stamps are this + t_s."""
    return model.epoch_utc.timestamp()


# --------------------------------------------------------------------------------- diagnostics
#: Longest message or value of a /diagnostics status, characters.
DIAGNOSTIC_CHARS = 2000
_LEVELS = {"OK": b"\x00", "WARN": b"\x01", "ERROR": b"\x02", "STALE": b"\x03"}


def level_name(level: bytes) -> str:
    return {v: k for k, v in _LEVELS.items()}.get(bytes(level), "?")


def diagnostic_status(node_name: str, task: str, level: str, message: str, values: dict, hardware_id: str = ""):
    """``DiagnosticStatus`` named ``"<node>: <task>"`` with ``values`` as KeyValues (str(v))."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

    if level not in _LEVELS:
        raise ValueError(f"level must be one of {list(_LEVELS)}, got {level!r}")

    def text(v) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.6g}"
        return str(v)

    # a backstop: received text is clipped where it is quoted; nothing longer
    # than DIAGNOSTIC_CHARS ever reaches /diagnostics
    return DiagnosticStatus(level=_LEVELS[level], name=f"{node_name}: {task}", message=clip(message, DIAGNOSTIC_CHARS),
                            hardware_id=hardware_id,
                            values=[KeyValue(key=str(k), value=clip(text(v), DIAGNOSTIC_CHARS)) for k, v in values.items()])


def diagnostic_array(node, statuses: list):
    """``DiagnosticArray`` stamped with the node's clock (ROS time; sim time with use_sim_time)."""
    from diagnostic_msgs.msg import DiagnosticArray

    msg = DiagnosticArray(status=statuses)
    msg.header.stamp = node.get_clock().now().to_msg()
    return msg


def steady_clock():
    """A steady clock for timers that must tick even with ``use_sim_time`` and no ``/clock``."""
    from rclpy.clock import Clock, ClockType

    return Clock(clock_type=ClockType.STEADY_TIME)


# ------------------------------------------------------------------------------------ the truth
def encode_truth_odometry(stamp_s: float, state_eci: np.ndarray, child_frame_id: str = "hpgm_truth"):
    """The true ECI state as ``nav_msgs/Odometry`` in SI units (m, m/s), like the posterior's
    Odometry view (:func:`hpgm_ros.msg.encode_posterior_odometry`): identity orientation, zero
    covariances, ``frame_id`` ``"eci"``. Decode with :func:`decode_truth_odometry`.
    """
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header

    from hpgm_ros.msg import seconds_to_time

    x = np.asarray(state_eci, dtype=float).reshape(6) * 1e3
    msg = Odometry(header=Header(stamp=seconds_to_time(stamp_s, "truth.stamp"), frame_id=ECI_FRAME_ID),
                   child_frame_id=child_frame_id)
    p, v = msg.pose.pose.position, msg.twist.twist.linear
    p.x, p.y, p.z = map(float, x[:3])
    v.x, v.y, v.z = map(float, x[3:])
    msg.pose.pose.orientation.w = 1.0
    return msg


def decode_truth_odometry(msg) -> tuple[float, np.ndarray]:
    """(stamp s, ECI state (6,) km and km/s) of a truth Odometry (validated by the msg layer)."""
    from hpgm_ros.msg import decode_posterior_odometry

    stamp, frame_id, mean, _ = decode_posterior_odometry(msg)
    if frame_id != ECI_FRAME_ID:
        from hpgm_ros.msg import MessageError

        raise MessageError(f"truth Odometry: frame_id {frame_id!r} is not {ECI_FRAME_ID!r}")
    return stamp, mean


# ----------------------------------------------------------------------------- graph exposure
#: ``ROS_AUTOMATIC_DISCOVERY_RANGE`` values that keep discovery on this host.
LOCAL_DISCOVERY_RANGES = ("LOCALHOST", "OFF")


def graph_exposure(env: dict | None = None, domain_id: int | None = None) -> tuple[str, str | None]:
    """(one INFO line, WARN text or None) about who can reach this node's ROS graph.

    The environment decides (ROS's convention): ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (Kilted's
    default, unset, is SUBNET), the deprecated ``ROS_LOCALHOST_ONLY=1`` (LOCALHOST when the range
    is unset), ``ROS_STATIC_PEERS`` (peers on other hosts even with LOCALHOST) and
    ``ROS_SECURITY_ENABLE`` with ``ROS_SECURITY_STRATEGY=Enforce`` (SROS2: DDS authentication,
    access control, encryption; ``Permissive`` runs unsecured when an enclave is missing). The
    warning is returned when the graph is reachable from beyond this host and security is not
    enforced: then any process on the network can publish observations or set the parameters.
    """
    env = dict(os.environ if env is None else env)
    rng = env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "").strip().upper()
    localhost_only = env.get("ROS_LOCALHOST_ONLY", "").strip() == "1"
    peers = env.get("ROS_STATIC_PEERS", "").strip()
    requested = env.get("ROS_SECURITY_ENABLE", "").strip().lower() == "true"
    strategy = env.get("ROS_SECURITY_STRATEGY", "").strip() or "Permissive"
    # Permissive runs unsecured when the enclave is missing: only Enforce guarantees security
    secure = requested and strategy.lower() == "enforce"
    if rng:
        effective = rng
    else:
        effective = "LOCALHOST (ROS_LOCALHOST_ONLY=1)" if localhost_only else "SUBNET (default)"
    domain = env.get("ROS_DOMAIN_ID", "0") if domain_id is None else str(domain_id)
    local = (rng in LOCAL_DISCOVERY_RANGES or (not rng and localhost_only)) and not peers
    info = (f"ROS graph: domain {domain}, discovery range {effective}"
            + (f", static peers {peers}" if peers else "")
            + ", DDS security " + ("on (Enforce)" if secure else
                                   f"requested ({strategy}: unsecured without an enclave)" if requested else "off"))
    warn = None
    if not local and not secure:
        warn = (f"the ROS graph (domain {domain}, discovery {effective}{', static peers ' + peers if peers else ''}) "
                "is reachable from other hosts without DDS security enforced: anyone on the network can publish "
                "observations and set parameters. Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, or run under "
                "SROS2 (ROS_SECURITY_ENABLE=true, ROS_SECURITY_STRATEGY=Enforce; docs/RELIABILITY.md, 'Running under SROS2').")
    return info, warn


def log_graph_exposure(node) -> None:
    """Log :func:`graph_exposure` for ``node`` (INFO, plus a WARN when the graph is open)."""
    try:
        domain = node.context.get_domain_id()
    except Exception:  # pragma: no cover - older rclpy
        domain = None
    info, warn = graph_exposure(domain_id=domain)
    node.get_logger().info(info)
    if warn:
        node.get_logger().warning(warn)


# ---------------------------------------------------------------------------------------- main
#: Longest the main loop blocks in one ``spin_once``, s: how late it notices a SIGTERM/SIGINT flag.
SPIN_PERIOD_S = 0.1


def run_node(factory: Callable[..., Any], argv: Sequence[str] | None = None) -> int:
    """``rclpy.init(args=argv)``, build the node, spin until Ctrl-C / SIGTERM, clean up.

    ``argv`` is the full argument vector (``sys.argv`` when None), so ``--ros-args -p ...``,
    ``--params-file``, remaps (``-r __ns:=/target_7``) and ``--log-level`` all work. Returns the
    exit code: 0 after Ctrl-C or SIGTERM, 1 when the node failed to start (bad parameters).

    Shutdown: the SIGINT/SIGTERM handler only sets a flag. It runs in the main
    thread between two bytecodes, possibly inside a subscription callback that holds a lock (the
    tracker's journal append), so it must neither block nor take a lock; rclpy's own handlers
    (which shut the context down from the signal) are not installed. The main loop spins in
    steps of :data:`SPIN_PERIOD_S`, sees the flag, and then, in order: ``node.close()`` (the
    tracker stops its worker), ``destroy_node()``, ``rclpy.try_shutdown()``. A second signal
    during that ends the process at once (exit 128 + signal number; the journal is crash-safe).
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    args = list(sys.argv if argv is None else argv)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()

    def _on_signal(signum, _frame):
        if stop.is_set():  # the operator insists: no second clean-up
            os._exit(128 + signum)
        stop.set()

    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            previous[sig] = signal.signal(sig, _on_signal)
        except ValueError:  # not the main thread: the caller handles signals
            pass
    node = None
    executor = None
    try:
        try:
            node = factory()
        except Exception as exc:  # bad parameters etc.: one clear line, exit 1
            print(f"{args[0] if args else 'hpgm_ros'}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        log_graph_exposure(node)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_PERIOD_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            if executor is not None:
                executor.remove_node(node)
                executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


class Pacer:
    """Paced playback: item ``i`` is due ``offsets_s[i] / rate`` wall seconds (monotonic clock)
    after :meth:`start` (``rate`` 0: every item at once).  ``offsets_s`` ascending, from the
    first item's time.  The pacer keeps the cursor (:attr:`released`); used by ``bag play`` and
    ``tdm play``."""

    def __init__(self, offsets_s: Sequence[float], rate: float = 1.0):
        if rate < 0:
            raise ValueError(f"rate must be >= 0 (0 = all at once), got {rate}")
        self.offsets_s = [float(o) for o in offsets_s]
        self.rate = float(rate)
        self.t0: float | None = None
        #: items released so far (the next one due is ``offsets_s[released]``)
        self.released = 0

    def start(self) -> None:
        self.t0 = time.monotonic()

    @property
    def finished(self) -> bool:
        return self.released >= len(self.offsets_s)

    def release(self) -> range:
        """The indices of the items whose (scaled) time has come since the last call, now
        released (the first call starts the clock)."""
        if self.t0 is None:
            self.start()
        first, n = self.released, len(self.offsets_s)
        if self.rate == 0:
            self.released = n
        else:
            elapsed = time.monotonic() - self.t0
            while self.released < n and self.offsets_s[self.released] / self.rate <= elapsed:
                self.released += 1
        return range(first, self.released)

    def wait_s(self) -> float:
        """Wall seconds until the next item is due (0 when due, finished, unpaced or not started)."""
        if self.finished or self.rate == 0 or self.t0 is None:
            return 0.0
        return max(0.0, self.t0 + self.offsets_s[self.released] / self.rate - time.monotonic())
