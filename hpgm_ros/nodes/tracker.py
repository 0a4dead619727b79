"""``tracker``: the H-PGM filter (or a section-5 baseline) as a ROS 2 node.

What happens when
-----------------
* An observation arrives on ``hpgm/observations``: the subscription callback only decodes it,
  checks it (site, finite epoch) and puts it into a queue ordered by its epoch
  (``header.stamp``, not arrival). The executor thread never runs the filter, so the
  subscriptions keep receiving while an update computes and nothing is dropped.
* A worker thread takes the earliest queued observation (after ``reorder_delay_s`` of wall
  time, which lets late-arriving earlier epochs overtake), propagates the estimate to its epoch
  and updates it (:meth:`hpgm_ros.filters.hpgm.Filter.update`), then publishes the posterior. An
  observation older than the estimate is rejected (counted in ``/diagnostics``) unless it is
  more than ``reset_on_time_jump_s`` older (> 0), which restarts the filter from the prior (an
  exact copy of a recently processed observation, e.g. a bag looping the same messages, is a
  duplicate instead).
* Characteristic bounds (latched, ``hpgm/characteristics``) named in ``fuse`` are fused exactly
  once: at the first update if they have arrived by then (inside the PGM-II update, paper
  section 4.3), otherwise at the next update after they arrive, on that update's posterior
  ensemble (:meth:`Filter.fuse_characteristics`). Bounds received after fusing are ignored.
* Validation, gating and custody (docs/NODES.md): every refused observation or set of bounds is
  one warning and one count under its reason (:mod:`hpgm_ros.nodes.validation`) in the
  "observations" status; duplicates (an epoch already fused) are refused; in PGM-I the
  innovation gate (``gate_probability``) refuses observations of another object without touching
  the estimate; ``custody_loss_streak`` unusable observations in a row, or an estimate that
  explains nothing, lose custody (a "custody" status, ERROR) and re-initialise from the uniform
  prior with PGM-II (:func:`hpgm_ros.tracking.custody.guarded_update`).
* The truth (``hpgm/truth``, evaluation only) is matched to an update by its epoch; with it
  ``hpgm/posterior/info`` carries NEES and the truth's HPD level, otherwise NaN.
* With ``state_file`` set, every accepted observation is journaled (fsync'd) before it is
  queued, the estimate is snapshotted atomically after every update, and a restarted tracker
  resumes from the snapshot and replays the journal (:mod:`hpgm_ros.tracking.persistence`; docs/NODES.md,
  "Persistence and restarts"). An observation identical to one already queued or processed is a
  duplicate: counted, never fused twice.

Publishes (relative names; QoS in :mod:`hpgm_ros.nodes.common`): ``hpgm/posterior``
(PosteriorSummary, latched), ``hpgm/posterior/mixture`` (GaussianMixture, latched),
``hpgm/posterior/info`` (FilterInfo, latched), ``hpgm/posterior/odometry`` (nav_msgs/Odometry
view in m, m/s, latched), ``hpgm/posterior/markers`` (one ellipsoid per component),
``/diagnostics`` (about 1 Hz, steady clock, so it ticks with ``use_sim_time`` too).
"""
from __future__ import annotations

import heapq
import itertools
import json
import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node

from hpgm_ros.filters import metrics
from hpgm_ros.filters import priors
from hpgm_ros.tracking.custody import CustodyConfig, CustodyState, guarded_update
from hpgm_ros.filters.gating import gate_threshold
from hpgm_ros.astro.frames import eci_to_enu_matrix
from hpgm_ros.filters.hpgm import METHODS, PGM1_POSTERIORS, Filter, FilterConfig, FilterState, StepInfo
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.filters.pgm1 import PGM1_VARIANTS
from hpgm_ros.tracking.persistence import (
    ConfigMismatchError,
    CorruptStateError,
    JournalEntry,
    ObservationJournal,
    PersistenceError,
    Snapshot,
    config_fingerprint,
    acquire_lock,
    atomic_write,
    check_state_paths,
    describe_epoch,
    load_latest,
    observation_id,
    quarantine,
    remove_stale_temporaries,
    rng_from_state,
    save_snapshot,
)
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.msg import (
    FilterInfo,
    MessageError,
    MixtureMsg,
    PosteriorSummary,
    carrier_type,
    decode_angles_observation,
    decode_characteristic_bounds,
    encode_filter_info,
    encode_mixture,
    encode_posterior_odometry,
    encode_posterior_summary,
    enu_sigmas,
)
from hpgm_ros.msg.convert import measurement_from_observation
from hpgm_ros.nodes.characteristics import from_message
from hpgm_ros.nodes.validation import (
    BOUNDS_REASONS,
    OBSERVATION_REASONS,
    WarningLimiter,
    bounds_reason,
    check_bounds_frames,
    check_observation,
    observation_reason,
)
from hpgm_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    ECI_FRAME_ID,
    LATCHED_QOS,
    MARKER_QOS,
    OBSERVATION_DEPTH,
    TOPIC_CHARACTERISTICS,
    TOPIC_DIAGNOSTICS,
    TOPIC_MARKERS,
    TOPIC_MIXTURE,
    TOPIC_OBSERVATIONS,
    TOPIC_ODOMETRY,
    TOPIC_POSTERIOR,
    TOPIC_POSTERIOR_INFO,
    TOPIC_TRUTH,
    ParamSpec,
    declare_parameters,
    decode_truth_odometry,
    diagnostic_array,
    diagnostic_status,
    epoch_unix_s,
    frame_model_from,
    frame_params,
    observation_qos,
    run_node,
    site_frame_id,
    site_from,
    site_params,
    steady_clock,
)

__all__ = ["TrackerNode", "UpdateRecord", "PARAMETERS", "filter_config_from", "ellipsoid_markers", "main"]

_D = FilterConfig()
PARAMETERS = [
    ParamSpec("method", _D.method, "Filter: hpgm (PGM-II for n_pgm2 updates, then PGM-I) or a baseline.",
              read_only=True, choices=METHODS),
    ParamSpec("particles", _D.n_particles, "Particles propagated between updates.", 100, 10_000_000, True),
    ParamSpec("n_pgm2", _D.n_pgm2, "n_k: PGM-II updates before switching to PGM-I (paper: 2).", 1, 1000, True),
    ParamSpec("components", _D.n_components, "Mixture components from clustering the propagated particles.",
              1, 1000, True),
    ParamSpec("min_points", _D.min_points, "Smallest cluster the clustering rule allows, particles.", 2, 100000, True),
    ParamSpec("chains", _D.pgm2.mcmc.n_chains, "MCMC chains per PGM-II component.", 1, 1_000_000, True),
    ParamSpec("burn_in", _D.pgm2.mcmc.burn_in, "MCMC burn-in steps per chain.", 0, 100000, True),
    ParamSpec("pgm1_variant", _D.pgm1_variant, "Kalman-type update of PGM-I.", read_only=True,
              choices=PGM1_VARIANTS),
    ParamSpec("pgm1_posterior", _D.pgm1_posterior,
              "H-PGM's PGM-I posterior particles: transform (map each component's own particles onto its "
              "Kalman posterior; keeps custody over many dense updates) or resample (redraw from the Gaussians).",
              read_only=True, choices=PGM1_POSTERIORS),
    ParamSpec("prior_position_km", _D.prior_position_km, "Half-width of the uniform prior box, ECI position, km.",
              1.0, 1e8, True),
    ParamSpec("prior_velocity_km_s", _D.prior_velocity_km_s, "Half-width of the uniform prior box, ECI velocity, km/s.",
              1e-3, 1e4, True),
    ParamSpec("fuse", [], "Characteristics to fuse once (range, rates, energy, jacobi); empty = none. "
              "Start-up only (runtime changes are refused)."),
    ParamSpec("fuse_order", _D.fuse_order, "Fuse the bounds after or before the angles at that update.",
              read_only=True, choices=("after", "before")),
    ParamSpec("seed", 1, "Seed of the filter's random generator.", 0, 2**31 - 1, True),
    *site_params(),
    *frame_params(),
    ParamSpec("reorder_delay_s", 0.0,
              "Wall seconds an observation waits in the queue before it is used (lets late earlier epochs in).",
              0.0, 3600.0),
    ParamSpec("reset_on_time_jump_s", 0.0,
              "Restart from the prior when an observation is this much older than the estimate, s (0 = never).",
              0.0, 1e9),
    ParamSpec("observation_depth", OBSERVATION_DEPTH,
              "History depth of the hpgm/observations and hpgm/truth subscriptions, messages: the largest burst "
              "held before the oldest unread ones are dropped (Fast DDS holds at most 5000 without an XML profile).",
              1, 1_000_000, True),
    ParamSpec("truth_wait_s", 0.5, "Wall seconds to wait for the truth of an epoch before NEES = NaN.", 0.0, 60.0),
    ParamSpec("metrics_samples", 5000, "Posterior samples for the entropy and the truth's HPD level.", 100, 10_000_000, safety=True),
    ParamSpec("site_tolerance_deg", 1e-6, "Largest site lat/lon difference accepted from an observation, deg.",
              0.0, 360.0, safety=True),
    ParamSpec("eci_frame_id", ECI_FRAME_ID, "frame_id of the posterior, mixture and markers (ECI).", read_only=True),
    ParamSpec("marker_km_per_unit", 1000.0, "Marker scale: km per rviz unit (1000 = one unit per 1000 km).",
              1e-6, 1e9),
    ParamSpec("marker_sigma", 3.0, "Ellipsoid size, standard deviations (semi-axes = marker_sigma * sigma).",
              0.1, 100.0),
    ParamSpec("stale_after_s", 0.0, "Diagnostics report STALE when no update for this long, wall s (0 = off).",
              0.0, 1e6),
    # ---- validation, gating and custody (docs/NODES.md, "Validation, gating and custody")
    ParamSpec("gate_probability", 0.9999,
              "Innovation gate of the PGM-I stage: refuse an observation whose smallest component d2 exceeds the "
              "chi-square(2) quantile of this probability (0.9999 -> d2 > 18.4); 0 = no gate.",
              0.0, 0.999999999, True),
    ParamSpec("custody_loss_streak", 3,
              "Consecutive unusable observations (gated or numerical fault) that declare custody lost and "
              "re-initialise from the uniform prior with the last one; 0 = never.", 0, 1000, True),
    ParamSpec("duplicate_tolerance_s", 1e-3,
              "Epochs this close are the same epoch, s: an observation at the epoch already fused (or repeating "
              "epoch and angles of the last refused one) is a duplicate.", 0.0, 3600.0, safety=True),
    ParamSpec("sigma_min_arcsec", 1e-3, "Smallest accepted observation sigma (az or el), arcsec.", 0.0, 3600.0, safety=True),
    ParamSpec("sigma_max_arcsec", 3600.0, "Largest accepted observation sigma (az or el), arcsec.", 1e-6, 648000.0, safety=True),
    ParamSpec("max_gap_s", 2.592e6,
              "Largest time from the estimate to an observation, s (30 days): one further ahead is refused "
              "(gap), custody_loss_streak of them re-initialise from the prior; 0 = no limit.", 0.0, 1e10, True),
    ParamSpec("epoch_window_s", 1e9,
              "Largest |epoch - epoch_utc| accepted, s (refuses unset stamps, e.g. 1970).", 1.0, 1e10, safety=True),
]


def filter_config_from(p: dict) -> FilterConfig:
    """FilterConfig from the node's parameters (the names are documented in NODES.md)."""
    return FilterConfig(
        method=p["method"], n_particles=p["particles"], n_pgm2=p["n_pgm2"], n_components=p["components"],
        min_points=p["min_points"], pgm1_variant=p["pgm1_variant"], pgm1_posterior=p["pgm1_posterior"],
        pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=p["chains"], burn_in=p["burn_in"]), min_points=p["min_points"]),
        prior_position_km=p["prior_position_km"], prior_velocity_km_s=p["prior_velocity_km_s"],
        fuse=tuple(p["fuse"]), fuse_order=p["fuse_order"], gate_probability=p.get("gate_probability", 0.0))


#: Persistence parameters (docs/NODES.md, "Persistence and restarts").
PERSISTENCE_PARAMETERS = [
    ParamSpec("state_file", "", "Snapshot file written atomically after every update and resumed from at start "
              "(journal: state_file + '.journal'); empty = no persistence.", read_only=True),
    ParamSpec("state_on_mismatch", "refuse", "A state_file written by another configuration: refuse to start, or "
              "move it aside and start fresh.", read_only=True, choices=("refuse", "fresh")),
    ParamSpec("state_replace_foreign", False, "A state_file (or .prev/.journal/.bounds/.lock) that is not ours (a FIFO, "
              "directory, device, link, or a file without the snapshot magic): false = refuse to start; true = move it "
              "aside as <name>.foreign-<time> and start fresh.", read_only=True),
]
PARAMETERS.extend(PERSISTENCE_PARAMETERS)
#: Processed observation ids remembered (and saved) to recognise duplicates.
RECENT_IDS = 4096
#: Longest wait of the worker thread before it looks at its stop event again, s.
_POLL_S = 0.25
#: Longest close() waits for a running update, s (SIGTERM must end the process within 5 s).
CLOSE_JOIN_S = 2.0


@dataclass(frozen=True)
class UpdateRecord:
    """What one update produced (kept in :attr:`TrackerNode.history`, for tests and the demo)."""

    info: StepInfo
    stamp: float
    mean: np.ndarray
    cov: np.ndarray
    std_enu: np.ndarray
    entropy: float
    nees: float
    truth_hpd: float


def _quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a proper rotation matrix (3, 3) (Shepperd's method)."""
    t = np.trace(R)
    if t > 0:
        s = 2.0 * math.sqrt(1.0 + t)
        return ((R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return tuple(q)


def ellipsoid_markers(mixture, stamp_msg, frame_id: str, km_per_unit: float, n_sigma: float, namespace: str = "hpgm"):
    """MarkerArray: DELETEALL, then one SPHERE per component (position covariance ellipsoid).

    Position = component mean / ``km_per_unit``; axes along the eigenvectors of the 3x3
    position covariance; full axis lengths (Marker.scale) = 2 * n_sigma * sqrt(eigenvalue) /
    ``km_per_unit``; alpha grows with the component weight.
    """
    from visualization_msgs.msg import Marker, MarkerArray

    out = [Marker(action=Marker.DELETEALL, ns=namespace)]
    out[0].header.frame_id = frame_id
    out[0].header.stamp = stamp_msg
    wmax = float(np.max(mixture.weights))
    for k in range(mixture.n_components):
        P = 0.5 * (mixture.covs[k, :3, :3] + mixture.covs[k, :3, :3].T)
        lam, V = np.linalg.eigh(P)
        if np.linalg.det(V) < 0:
            V[:, 2] = -V[:, 2]
        m = Marker(ns=namespace, id=k, type=Marker.SPHERE, action=Marker.ADD)
        m.header.frame_id = frame_id
        m.header.stamp = stamp_msg
        pos = mixture.means[k, :3] / km_per_unit
        m.pose.position.x, m.pose.position.y, m.pose.position.z = map(float, pos)
        qx, qy, qz, qw = _quaternion(V)
        m.pose.orientation.x, m.pose.orientation.y, m.pose.orientation.z, m.pose.orientation.w = qx, qy, qz, qw
        size = 2.0 * n_sigma * np.sqrt(np.clip(lam, 0.0, None)) / km_per_unit
        m.scale.x, m.scale.y, m.scale.z = (float(max(s, 1e-9)) for s in size)
        w = float(mixture.weights[k]) / wmax
        m.color.r, m.color.g, m.color.b, m.color.a = 0.1, 0.6 + 0.4 * w, 1.0 - 0.6 * w, float(0.15 + 0.65 * w)
        out.append(m)
    return MarkerArray(markers=out)


class TrackerNode(Node):
    """H-PGM tracker (see the module docstring).

    Attributes read by tests and the demo: ``history`` (list of :class:`UpdateRecord`),
    ``n_received``, ``n_rejected``, ``fused_at`` (update index the bounds were fused at, or None),
    ``state`` (the current :class:`FilterState`).
    """

    def __init__(self, node_name: str = "tracker", **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.params = declare_parameters(self, PARAMETERS)
        self.config = filter_config_from(p)
        self.model = frame_model_from(p)
        self.site = site_from(p)
        self.site_frame = site_frame_id(p)
        self.eci_frame = p["eci_frame_id"]
        self.filter = Filter(self.config, AzElModel(self.site, self.model))
        self.state: FilterState = self.filter.initial_state()
        self.rng = np.random.default_rng(p["seed"])
        self._metrics_rng = np.random.default_rng([p["seed"], 0x6D])  # never touches the filter's stream
        self._epoch_unix = epoch_unix_s(self.model)

        self._lock = threading.Condition()
        self._queue: list = []
        self._seq = itertools.count()
        self._truth: dict[int, np.ndarray] = {}
        self.bounds = None
        self.history: list[UpdateRecord] = []
        self.n_received = 0
        self.n_rejected = 0
        self.n_failed = 0
        self.n_bounds_received = 0
        self.fused_at: int | None = None
        self.last_reject = ""
        self._last_update_wall: float | None = None
        self._busy = False
        self._stop_event = threading.Event()  # set by close(); the worker polls it
        self._init_validation()
        self._init_persistence()

        self.pub_summary = self.create_publisher(carrier_type("PosteriorSummary"), TOPIC_POSTERIOR, LATCHED_QOS)
        self.pub_mixture = self.create_publisher(carrier_type("GaussianMixture"), TOPIC_MIXTURE, LATCHED_QOS)
        self.pub_info = self.create_publisher(carrier_type("FilterInfo"), TOPIC_POSTERIOR_INFO, LATCHED_QOS)
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry
        from visualization_msgs.msg import MarkerArray

        self.pub_odom = self.create_publisher(Odometry, TOPIC_ODOMETRY, LATCHED_QOS)
        self.pub_markers = self.create_publisher(MarkerArray, TOPIC_MARKERS, MARKER_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        obs_qos = observation_qos(p["observation_depth"])
        self.sub_obs = self.create_subscription(carrier_type("AnglesObservation"), TOPIC_OBSERVATIONS,
                                                self._on_observation, obs_qos)
        # Volatile subscriptions are compatible with latched and volatile publishers alike, but
        # only a transient_local one receives bounds published before the tracker started.
        self.sub_bounds = self.create_subscription(carrier_type("CharacteristicBounds"), TOPIC_CHARACTERISTICS,
                                                   self._on_bounds, LATCHED_QOS)
        self.sub_truth = self.create_subscription(Odometry, TOPIC_TRUTH, self._on_truth, obs_qos)
        self._diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady_clock())
        self.add_on_set_parameters_callback(self._on_set)
        self.add_on_set_parameters_callback(self._on_set_validation)  # runs before _on_set (rclpy prepends)
        self._republish_resumed()  # before the worker starts: no race with its first update
        self._worker = threading.Thread(target=self._work, name=f"{node_name}-filter", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"{p['method']} with {p['particles']} particles, n_pgm2 = {p['n_pgm2']}, fuse = {list(p['fuse']) or 'none'}; "
            f"site ({self.site.lat_deg:.6f}, {self.site.lon_deg:.6f}, {self.site.h_m:.1f} m), epoch {self.model.epoch_utc.isoformat()}")

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for prm in params:
            if prm.name == "fuse":
                return SetParametersResult(successful=False, reason="fuse is set at start-up only")
        for prm in params:
            if prm.name in self.params:
                self.params[prm.name] = prm.value
        with self._lock:  # the worker may be waiting out the old reorder_delay_s: let it re-read
            self._lock.notify_all()
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------------- subscriptions
    def _reject(self, why: str, reason: str = "contract") -> None:
        with self._lock:
            self.n_rejected += 1
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.last_reject = f"{reason}: {why}"
        log_it, quiet = self._warn_limit.allow(reason)  # a few lines per reason and 10 s (issue 15, item 4)
        if log_it:
            self.get_logger().warning(f"observation rejected ({reason}): {why}"
                                      + (f" ({quiet} more not logged)" if quiet else ""))

    def _on_observation(self, msg) -> None:
        with self._lock:
            self.n_received += 1
        try:
            ob = decode_angles_observation(msg)
        except MessageError as exc:
            self._reject(str(exc), observation_reason(exc))
            return
        p = self.params
        bad = check_observation(ob, site_frame=self.site_frame, site=self.site, site_tolerance_deg=p["site_tolerance_deg"],
                                sigma_min_arcsec=p["sigma_min_arcsec"], sigma_max_arcsec=p["sigma_max_arcsec"],
                                epoch_unix_s=self._epoch_unix, epoch_window_s=p["epoch_window_s"])
        if bad is not None:
            self._reject(bad[1], bad[0])
            return
        meas = measurement_from_observation(ob, self._epoch_unix)
        t_s = meas.t_s
        if not self._journal_accept(t_s, ob.stamp, meas):
            return
        with self._lock:
            heapq.heappush(self._queue, (t_s, next(self._seq), time.monotonic(), ob.stamp, meas))
            self._lock.notify_all()

    def _on_truth(self, msg) -> None:
        try:
            stamp, x = decode_truth_odometry(msg)
        except MessageError as exc:
            if self._warn_limit.allow("truth")[0]:
                self.get_logger().warning(f"truth ignored: {exc}")
            return
        with self._lock:
            self._truth[round(stamp * 1e6)] = x
            self._lock.notify_all()

    def _on_bounds(self, msg) -> None:
        try:
            decoded = decode_characteristic_bounds(msg)
            bad = check_bounds_frames(decoded, self.site_frame)
            if bad is not None:
                self._reject_bounds(bad[1], bad[0])
                return
            bounds = from_message(decoded)
        except (MessageError, ValueError) as exc:
            self._reject_bounds(str(exc), bounds_reason(exc))
            return
        missing = [n for n in self.config.fuse if n not in bounds.names]
        if missing:
            self._reject_bounds(f"they lack {missing} (fuse = {list(self.config.fuse)})", "missing")
        with self._lock:
            self.n_bounds_received += 1
            if missing:
                return
            if self.fused_at is not None:
                self.get_logger().info("characteristic bounds received after fusing them; ignored (fused once)")
                return
            self.bounds = bounds.subset(self.config.fuse) if self.config.fuse else bounds
            kept = self.bounds
        self.get_logger().info(f"characteristic bounds received: {', '.join(bounds.names)}")
        self._save_bounds(kept)

    # ---------------------------------------------------------------------- worker
    @property
    def queue_depth(self) -> int:
        with self._lock:
            return len(self._queue)

    @property
    def idle(self) -> bool:
        """No queued observation and no update running."""
        with self._lock:
            return not self._queue and not self._busy

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self._stop:
                    if self._queue:
                        wait = self._queue[0][2] + self.params["reorder_delay_s"] - time.monotonic()
                        if wait <= 0:
                            break
                        self._lock.wait(min(wait, _POLL_S))
                    else:
                        self._lock.wait(_POLL_S)
                if self._stop:
                    return
                t_s, _, _, stamp, meas = heapq.heappop(self._queue)
                self._busy = True
            try:
                self._process(t_s, stamp, meas)
            except Exception as exc:  # keep the worker alive; report and count
                if self._stop or not self.context.ok():  # shutting down during an update: nothing to report
                    return
                with self._lock:
                    self.n_failed += 1
                    self.last_reject = f"update failed: {type(exc).__name__}: {exc}"
                self.get_logger().error(f"update at t = {t_s:.1f} s failed: {type(exc).__name__}: {exc}")
            finally:
                self._mark_processed(stamp, meas)
                with self._lock:
                    self._busy = False

    def _process(self, t_s: float, stamp: float, meas: AnglesMeasurement) -> None:
        st = self.state
        if self._is_duplicate(t_s, meas):
            return
        if st.t_s is not None and t_s < st.t_s:
            jump = self.params["reset_on_time_jump_s"]
            if jump > 0 and st.t_s - t_s > jump:
                self.get_logger().warning(f"time jumped back {st.t_s - t_s:.1f} s: restarting from the prior")
                with self._lock:
                    self.fused_at = None
                st = self.filter.initial_state()
                self._reset_custody_on_time_jump()
            elif self._old_streak_lost(st, t_s):
                st = self.filter.initial_state()
            else:
                self._reject(f"epoch t = {t_s:.3f} s is older than the estimate ({st.t_s:.3f} s)", "old")
                return
        with self._lock:
            bounds = self.bounds if self.config.fuse and self.fused_at is None else None
        step = self._guarded_update(st, meas, bounds)
        if step is None:
            return
        new, info = step
        self.state = new
        if info.fused:
            with self._lock:
                self.fused_at = info.index
            self.get_logger().info(f"fused characteristics {list(info.fused)} at update {info.index} "
                                   f"(fraction inside {info.fused_fraction if info.fused_fraction is not None else 'n/a'})")
        self._commit(new, info, stamp, meas)
        self._last_update_wall = time.monotonic()
        if new.mixture is None:
            self.get_logger().info(f"update {info.index} ({info.stage}): buffering, no estimate yet")
            return
        self._publish(new, info, stamp)

    def _truth_at(self, stamp: float) -> np.ndarray | None:
        key = round(stamp * 1e6)
        deadline = time.monotonic() + self.params["truth_wait_s"]
        with self._lock:
            while key not in self._truth and not self._stop:
                left = deadline - time.monotonic()
                if left <= 0 or (not self._truth and self.count_publishers(self.sub_truth.topic_name) == 0):
                    break  # waited long enough, or nobody publishes a truth
                self._lock.wait(min(left, _POLL_S))
            return self._truth.get(key)

    def _publish_estimate(self, st: FilterState, stage: str, index: int, stamp: float, entropy: float):
        """Publish the mixture, odometry and markers of ``st``; return (summary carrier, sigma ENU
        position km, sigma ENU velocity m/s). The caller publishes the summary last."""
        mix = st.mixture
        mean, cov = mix.moment_match()
        cov = 0.5 * (cov + cov.T)
        sig_p, sig_v = enu_sigmas(cov, eci_to_enu_matrix(self.site, st.t_s, self.model))
        summary = PosteriorSummary(
            stamp=stamp, frame_id=self.eci_frame, stage=stage, update_index=index,
            n_components=mix.n_components, entropy=entropy, mean_position_km=mean[:3],
            mean_velocity_km_s=mean[3:], covariance=cov, enu_frame_id=self.site_frame,
            sigma_position_enu_km=sig_p, sigma_velocity_enu_m_s=sig_v)
        mixture_msg = MixtureMsg(stamp=stamp, frame_id=self.eci_frame, weights=mix.weights, means=mix.means,
                                 covs=0.5 * (mix.covs + np.swapaxes(mix.covs, -1, -2)))
        summary_carrier = encode_posterior_summary(summary)
        self.pub_mixture.publish(encode_mixture(mixture_msg))
        self.pub_odom.publish(encode_posterior_odometry(summary, child_frame_id=self.get_namespace().strip("/") or "hpgm_target"))
        self.pub_markers.publish(ellipsoid_markers(mix, summary_carrier.header.stamp, self.eci_frame,
                                                   self.params["marker_km_per_unit"], self.params["marker_sigma"]))
        return summary_carrier, sig_p, sig_v

    def _republish_resumed(self) -> None:
        """After a resume, publish the saved estimate on the latched ``hpgm/posterior``, mixture,
        odometry and marker topics, so subscribers have it before the next observation (which may
        be hours away). ``hpgm/posterior/info`` and :attr:`history` are left to this process's
        own updates."""
        st = self.state
        if not self.resumed_from or st.mixture is None:
            return
        m = metrics.step_metrics(st.mixture, st.t_s, self.site, self.model, self._metrics_rng, truth_eci=None,
                                 n_samples=self.params["metrics_samples"])
        stage = self.config.stage_for(max(st.n_updates, 1)).replace("-", "_")
        carrier, _, _ = self._publish_estimate(st, stage, st.n_updates, self._epoch_unix + st.t_s,
                                               float(m["entropy"]))
        self.pub_summary.publish(carrier)
        self.get_logger().info(f"republished the resumed estimate of update {st.n_updates} on {TOPIC_POSTERIOR}")

    def _publish(self, st: FilterState, info: StepInfo, stamp: float) -> None:
        mix = st.mixture
        truth = self._truth_at(stamp)
        m = metrics.step_metrics(mix, st.t_s, self.site, self.model, self._metrics_rng, truth_eci=truth,
                                 n_samples=self.params["metrics_samples"])
        mean, cov = mix.moment_match()
        cov = 0.5 * (cov + cov.T)
        nees = math.nan if m["nees"] is None else float(m["nees"])
        hpd = math.nan if m["truth_hpd"] is None else float(m["truth_hpd"])
        stage = info.stage.replace("-", "_")
        with self._lock:
            accepted, rejected = self._resumed_updates + len(self.history) + 1, self.n_rejected
        finfo = FilterInfo(
            stamp=stamp, frame_id=self.eci_frame, stage=stage, update_index=info.index,
            n_components=mix.n_components, entropy=float(m["entropy"]),
            ess=math.nan if info.ess is None else float(info.ess),
            mcmc_acceptance=math.nan if info.accept_rate is None else float(min(max(info.accept_rate, 0.0), 1.0)),
            nees=nees, truth_hpd_level=hpd, runtime_s=float(info.runtime_s),
            n_obs_accepted=accepted, n_obs_rejected=rejected)
        rec = UpdateRecord(info=info, stamp=stamp, mean=mean, cov=cov, std_enu=np.asarray(m["std_enu"]),
                           entropy=float(m["entropy"]), nees=nees, truth_hpd=hpd)
        with self._lock:
            self.history.append(rec)
        summary_carrier, sig_p, sig_v = self._publish_estimate(st, stage, info.index, stamp, float(m["entropy"]))
        self.pub_info.publish(encode_filter_info(finfo))
        self.pub_summary.publish(summary_carrier)
        self.get_logger().info(
            f"update {info.index} ({stage}) t = {st.t_s / 3600:.3f} h: K = {mix.n_components}, sigma ENU "
            f"[{', '.join(f'{v:.4g}' for v in sig_p)}] km, [{', '.join(f'{v:.4g}' for v in sig_v)}] m/s, "
            f"NEES {nees:.3g}, {info.runtime_s:.2f} s")

    # ---------------------------------------------------------------------- diagnostics
    def publish_diagnostics(self) -> None:
        name = self.get_fully_qualified_name()
        with self._lock:
            depth, received, rejected, failed = len(self._queue), self.n_received, self.n_rejected, self.n_failed
            n_up = len(self.history)
            last = self.history[-1] if self.history else None
            fused_at, have_bounds, n_bounds = self.fused_at, self.bounds is not None, self.n_bounds_received
            n_truth, why = len(self._truth), self.last_reject
        age = math.nan if self._last_update_wall is None else time.monotonic() - self._last_update_wall
        n_pub = self.count_publishers(self.sub_obs.topic_name)
        if received == 0:
            obs_level, obs_msg = ("WARN", f"no observation received; {n_pub} publisher(s) on {self.sub_obs.topic_name}")
        elif rejected or failed:
            obs_level, obs_msg = "WARN", f"{rejected} rejected, {failed} failed; last: {why}"
        else:
            obs_level, obs_msg = "OK", f"{received} received"
        stale = self.params["stale_after_s"]
        if last is None:
            f_level, f_msg = "OK", "waiting for the first observation"
        elif stale > 0 and age > stale:
            f_level, f_msg = "STALE", f"no update for {age:.1f} s"
        else:
            f_level, f_msg = "OK", f"update {last.info.index} ({last.info.stage}), K = {last.info.n_components}"
        statuses = [
            diagnostic_status(name, "observations", obs_level, obs_msg,
                              {"queue_depth": depth, "received": received, "updates": n_up, "rejected": rejected,
                               "failed": failed, "publishers": n_pub, **self._rejection_values()}),
            diagnostic_status(name, "filter", f_level, f_msg,
                              {"method": self.config.method, "particles": self.config.n_particles,
                               "updates": n_up, "stage": last.info.stage if last else "prior",
                               "components": last.info.n_components if last else 0,
                               "last_update_age_s": age, "last_runtime_s": last.info.runtime_s if last else math.nan,
                               "busy": self._busy}),
        ]
        if self.config.fuse:
            if fused_at is not None:
                c_level, c_msg = "OK", f"fused at update {fused_at}"
            elif have_bounds:
                c_level, c_msg = "OK", "received; fused at the next update"
            else:
                c_level, c_msg = ("WARN" if n_up else "OK"), f"waiting for {TOPIC_CHARACTERISTICS}"
            statuses.append(diagnostic_status(name, "characteristics", c_level, c_msg,
                                              {"fuse": ",".join(self.config.fuse), "received": n_bounds,
                                               "fused_at_update": -1 if fused_at is None else fused_at}))
        statuses.append(diagnostic_status(name, "truth", "OK", f"{n_truth} truth epoch(s) received",
                                          {"received": n_truth, "last_nees": last.nees if last else math.nan,
                                           "last_truth_hpd": last.truth_hpd if last else math.nan}))
        statuses.append(self._persistence_status(name))
        statuses.append(self._custody_status(name))
        self.pub_diag.publish(diagnostic_array(self, statuses))

    # ---------------------------------------------------------------------- persistence
    def _init_persistence(self) -> None:
        """Set up duplicate detection and, with ``state_file``, resume from the snapshot + journal.

        Policy (docs/NODES.md, "Persistence and restarts"): an unreadable snapshot is renamed
        ``.corrupt-<time>`` with an ERROR and the previous one (``.prev``) is used, else the
        prior; a snapshot of another configuration stops the node (``state_on_mismatch =
        refuse``) or is renamed ``.mismatch-<time>`` and the run starts from the prior (``fresh``).
        """
        p = self.params
        log = self.get_logger()
        self.state_file = os.path.abspath(os.path.expanduser(p["state_file"])) if p["state_file"] else None
        self.fingerprint = config_fingerprint(self.config, self.filter.sensor)
        self._accept_lock = threading.Lock()  # serialises journal appends and removals
        self._recent_ids: dict[str, None] = {}  # processed observation ids, oldest first
        self._done_now: list[str] = []  # processed since the last snapshot
        self._done_prev: list[str] = []  # processed before it (still needed by the .prev snapshot)
        self._resumed_updates = 0  # published updates before this process started
        self.n_duplicates = 0
        self.n_save_failed = 0
        self.n_journal_failed = 0
        self.last_save: dict | None = None
        self.resumed_from: dict | None = None
        self.persist_error = ""
        self._state_lock = None
        journal_path = None if self.state_file is None else self.state_file + ".journal"
        self.journal = ObservationJournal(journal_path, self.fingerprint)
        if self.state_file is None:
            return
        for note in check_state_paths(self.state_file, p["state_replace_foreign"]):  # issue 15, item 6
            log.warning(note)
        self._state_lock = acquire_lock(self.state_file + ".lock")  # one tracker per state_file
        try:
            for name in remove_stale_temporaries(self.state_file):
                log.warning(f"removed {name}, left by a write interrupted by a crash")
            self._resume(journal_path)
        except BaseException:
            self._state_lock.close()
            self._state_lock = None
            raise

    def _resume(self, journal_path: str) -> None:
        """Load snapshot and journal (policy in :meth:`_init_persistence`), queue what is to replay."""
        p = self.params
        log = self.get_logger()
        fresh = p["state_on_mismatch"] == "fresh"

        def mismatch(exc, paths):
            if not fresh:
                raise PersistenceError(f"{exc}; refusing to resume (move the files away or set "
                                       f"state_on_mismatch:=fresh)") from None
            moved = [quarantine(f, "mismatch") for f in paths if os.path.exists(f)]
            log.warning(f"{exc}: starting without it (state_on_mismatch = fresh); kept as {moved}")

        try:
            snap, source, problems = load_latest(self.state_file, self.fingerprint)
        except ConfigMismatchError as exc:  # the journal belongs to the same old run: set aside too
            mismatch(exc, [self.state_file, self.state_file + ".prev", journal_path, self.state_file + ".bounds"])
            snap, source, problems = None, None, []
        try:
            entries = self.journal.load()
        except ConfigMismatchError as exc:
            mismatch(exc, [journal_path])
            self.journal, entries = ObservationJournal(journal_path, self.fingerprint), []
        except CorruptStateError as exc:
            moved = quarantine(journal_path, "corrupt")
            log.error(f"{exc}: kept as {moved}; observations queued in it are lost")
            self.persist_error = str(exc)
            self.journal, entries = ObservationJournal(journal_path, self.fingerprint), []
        for bad, problem in problems:
            self.persist_error = problem
            moved = quarantine(bad, "corrupt") if os.path.exists(bad) else bad
            log.error(f"state file unusable: {problem}; kept as {moved}; "
                      f"{'resuming from ' + source if snap else 'starting from the prior'}")
        if self.journal.torn_tail or self.journal.n_bad_lines:
            log.warning(f"journal {journal_path}: dropped {'a torn last line' if self.journal.torn_tail else 'no torn line'}"
                        f" and {self.journal.n_bad_lines} invalid line(s)")
        if snap is not None:
            ex = snap.extra
            self.state = snap.state
            self.rng = rng_from_state(snap.rng_state)
            self.fused_at = ex.get("fused_at")
            self.n_received = int(ex.get("n_received", 0))
            self.n_rejected = int(ex.get("n_rejected", 0))
            self.n_failed = int(ex.get("n_failed", 0))
            self.n_duplicates = int(ex.get("n_duplicates", 0))
            self._resumed_updates = int(ex.get("published_updates", 0))
            self._recent_ids = dict.fromkeys(snap.processed_ids)
            self._restore_validation(ex.get("validation"))
        self._load_bounds()
        replay = [e for e in entries if e.obs_id not in self._recent_ids]
        # already in the snapshot: kept until the next snapshot is written (the .prev fallback needs them)
        self._done_prev = [e.obs_id for e in entries if e.obs_id in self._recent_ids]
        self.journal.open()
        now = time.monotonic()
        with self._lock:
            for e in replay:
                heapq.heappush(self._queue, (e.t_s, next(self._seq), now, e.stamp_unix_s, e.measurement()))
            self._lock.notify_all()
        if snap is not None:
            self.resumed_from = {"file": source, "update": snap.state.n_updates, "t_s": snap.state.t_s}
            log.info(f"resumed from {source} at update {snap.state.n_updates}, epoch "
                     f"{describe_epoch(snap.state.t_s, self._epoch_unix)}; {len(replay)} journaled observation(s) "
                     f"to replay, {len(self._done_prev)} already fused")
        else:
            log.info(f"no usable state in {self.state_file}: starting from the prior; "
                     f"{len(replay)} journaled observation(s) to replay")

    def _save_bounds(self, bounds) -> None:
        """Keep the bounds to fuse in ``state_file + ".bounds"`` (None: remove it), so that a restarted
        tracker has them before it replays the journal (the latched topic delivers them again only
        once the node spins, after the replay has started) and for re-initialisations."""
        if self.state_file is None or not self.config.fuse:
            return
        path = self.state_file + ".bounds"
        try:
            if bounds is None:
                if os.path.exists(path):
                    os.unlink(path)
                return
            doc = {"fingerprint": self.fingerprint, "bounds": bounds.as_dict()}
            atomic_write(path, json.dumps(doc, sort_keys=True).encode())
        except OSError as exc:
            self.persist_error = f"bounds write failed: {exc}"
            self.get_logger().error(f"writing {path} failed ({exc}): after a restart the bounds wait for "
                                    f"{TOPIC_CHARACTERISTICS}")

    def _load_bounds(self) -> None:
        """Inverse of :meth:`_save_bounds` at start-up (an unusable file: one ERROR, set aside)."""
        path = self.state_file + ".bounds"
        if not self.config.fuse or not os.path.exists(path):
            return
        try:
            with open(path, "rb") as fh:
                doc = json.loads(fh.read().decode())
            if doc.get("fingerprint") != self.fingerprint:
                raise ValueError("written by another configuration")
            b = priors.CharacteristicBounds({n: (v["lower"], v["upper"]) for n, v in doc["bounds"].items()})
            self.bounds = b.subset(self.config.fuse)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            moved = quarantine(path, "corrupt")
            self.persist_error = f"{path}: {exc}"
            self.get_logger().error(f"saved bounds {path} unusable ({type(exc).__name__}: {exc}); kept as {moved}; "
                                    f"waiting for {TOPIC_CHARACTERISTICS}")
            return
        self.get_logger().info(f"characteristic bounds restored from {path}: {', '.join(self.bounds.names)}")

    def _duplicate(self, why: str) -> None:
        with self._lock:
            self.n_duplicates += 1
        if self._warn_limit.allow("duplicate")[0]:
            self.get_logger().warning(f"observation ignored: duplicate of one {why}")

    def _journal_accept(self, t_s: float, stamp: float, meas: AnglesMeasurement) -> bool:
        """Record an observation before it is queued; False for a duplicate (counted, not queued)."""
        entry = JournalEntry.of(t_s, stamp, meas)
        with self._accept_lock:
            with self._lock:
                seen = entry.obs_id in self._recent_ids
            if seen:
                self._duplicate(f"already processed (epoch t = {t_s:.3f} s)")
                return False
            try:
                fresh = self.journal.append(entry)
            except OSError as exc:  # disk full, ...: refused, never "accepted but not stored" (issue 15)
                with self._lock:
                    self.n_journal_failed += 1
                    self.persist_error = f"journal write failed: {exc}"
                self._reject(f"t = {t_s:.3f} s: journal write failed ({exc}); not accepted", "journal")
                return False
        if not fresh:
            self._duplicate(f"already queued (epoch t = {t_s:.3f} s)")
        return fresh

    def _remember(self, obs_id: str) -> None:
        with self._lock:
            if obs_id in self._recent_ids:
                return
            self._recent_ids[obs_id] = None
            self._done_now.append(obs_id)
            while len(self._recent_ids) > RECENT_IDS:
                del self._recent_ids[next(iter(self._recent_ids))]

    def _mark_processed(self, stamp: float, meas: AnglesMeasurement) -> None:
        """After ``_process`` (fused, rejected or failed): the observation leaves the journal later.

        An update interrupted by shutdown is not marked: its observation stays journaled.
        """
        obs_id = observation_id(stamp, meas.z, meas.sigma_rad)
        if (not self._stop and self.context.ok()) or obs_id in self._recent_ids:
            self._remember(obs_id)

    def _commit(self, st: FilterState, info: StepInfo, stamp: float, meas: AnglesMeasurement) -> None:
        """After an update: snapshot it (``state_file``), then drop journal entries no snapshot still needs."""
        self._remember(observation_id(stamp, meas.z, meas.sigma_rad))
        if self.state_file is not None:
            with self._lock:
                extra = {"fused_at": self.fused_at, "n_received": self.n_received, "n_rejected": self.n_rejected,
                         "n_failed": self.n_failed, "n_duplicates": self.n_duplicates,
                         "published_updates": self._resumed_updates + len(self.history) + (st.mixture is not None),
                         "stamp_unix_s": stamp, "validation": self._validation_extra()}
                ids = tuple(self._recent_ids)
            t0 = time.perf_counter()
            try:
                size = save_snapshot(self.state_file, Snapshot(st, self.rng.bit_generator.state, self.fingerprint,
                                                               extra, time.time(), ids))
            except OSError as exc:  # the estimate stays in memory and the journal keeps its observations
                self.n_save_failed += 1
                self.persist_error = f"snapshot write failed: {exc}"
                self.get_logger().error(f"update {info.index}: writing {self.state_file} failed ({exc}); "
                                        "journal kept, will retry at the next update")
                return
            self.last_save = {"update": info.index, "bytes": size, "seconds": time.perf_counter() - t0}
            self.get_logger().debug(f"update {info.index} saved to {self.state_file}: {size} B in "
                                    f"{self.last_save['seconds'] * 1e3:.1f} ms")
        with self._lock:
            done, self._done_prev, self._done_now = self._done_prev, self._done_now, []
        try:
            with self._accept_lock:
                self.journal.remove(done)
        except OSError as exc:
            self.n_journal_failed += 1
            self.persist_error = f"journal rewrite failed: {exc}"
            self.get_logger().error(f"rewriting {self.journal.path} failed ({exc}); entries kept")
            with self._lock:
                self._done_prev = done + self._done_prev

    def _persistence_status(self, name: str):
        with self._lock:
            dup, failed_s, failed_j = self.n_duplicates, self.n_save_failed, self.n_journal_failed
        last = self.last_save or {}
        if self.state_file is None:
            level, msg = "OK", f"off (state_file empty); {dup} duplicate(s) ignored"
        elif failed_s or failed_j:
            level, msg = "ERROR", f"{failed_s} snapshot and {failed_j} journal write failure(s); last: {self.persist_error}"
        else:
            level, msg = "OK", (f"saved update {last.get('update', '-')} to {self.state_file}" if last
                                else f"nothing saved yet ({self.state_file})")
        return diagnostic_status(name, "persistence", level, msg, {
            "state_file": self.state_file or "", "resumed_at_update": (self.resumed_from or {}).get("update", -1),
            "saved_update": last.get("update", -1), "save_bytes": last.get("bytes", 0),
            "save_ms": last.get("seconds", math.nan) * 1e3, "save_failures": failed_s,
            "journal_failures": failed_j, "journal_pending": len(self.journal), "duplicates": dup})

    # ---------------------------------------------------------------------- validation, gating, custody
    def _init_validation(self) -> None:
        """Counters and custody bookkeeping (docs/NODES.md, "Validation, gating and custody")."""
        self.rejected: dict[str, int] = {r: 0 for r in OBSERVATION_REASONS}
        self._warn_limit = WarningLimiter()
        self.bounds_rejected: dict[str, int] = {r: 0 for r in BOUNDS_REASONS}
        self.last_bounds_reject = ""
        self.custody_config = CustodyConfig(max_streak=self.params["custody_loss_streak"],
                                            max_gap_s=self.params["max_gap_s"] or math.inf)
        self.custody = CustodyState()
        self.last_custody_loss = ""
        self.reacquiring = False  # custody was lost and the filter has not yet left PGM-II again
        self.last_gate_d2 = math.nan
        self._last_refused: tuple[float, np.ndarray] | None = None  # (t_s, z) of the last gated/refused one
        self._check_sigma_range(self.params)

    @staticmethod
    def _check_sigma_range(p: dict) -> None:
        if p["sigma_min_arcsec"] > p["sigma_max_arcsec"]:
            raise ValueError(f"sigma_min_arcsec = {p['sigma_min_arcsec']} > sigma_max_arcsec = "
                             f"{p['sigma_max_arcsec']}: every observation would be refused")

    def _on_set_validation(self, params):
        """Refuse a runtime change that makes the sigma range empty."""
        from rcl_interfaces.msg import SetParametersResult

        trial = dict(self.params, **{prm.name: prm.value for prm in params})
        try:
            self._check_sigma_range(trial)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _reject_bounds(self, why: str, reason: str) -> None:
        with self._lock:
            self.bounds_rejected[reason] = self.bounds_rejected.get(reason, 0) + 1
            self.last_bounds_reject = f"{reason}: {why}"
        if self._warn_limit.allow("bounds_" + reason)[0]:
            self.get_logger().warning(f"characteristic bounds rejected ({reason}): {why}")

    def _is_duplicate(self, t_s: float, meas: AnglesMeasurement) -> bool:
        """An epoch already fused (within duplicate_tolerance_s of the estimate's), or the same epoch and
        angles as the last observation the gate or a fault refused: a duplicate (counted with the exact
        copies of :meth:`_journal_accept` in ``n_duplicates``, never fused)."""
        tol = self.params["duplicate_tolerance_s"]
        fused_t = self.state.t_s
        if fused_t is not None and abs(t_s - fused_t) <= tol:
            self._duplicate(f"already fused at this epoch (t = {t_s:.6f} s, estimate at {fused_t:.6f} s, "
                            f"duplicate_tolerance_s = {tol:g})")
            return True
        last = self._last_refused
        if last is not None and abs(t_s - last[0]) <= tol and np.allclose(meas.z, last[1], rtol=0.0, atol=1e-12):
            self._duplicate(f"refused with the same epoch and angles (t = {last[0]:.6f} s)")
            return True
        return False

    def _old_streak_lost(self, st: FilterState, t_s: float) -> bool:
        """An observation more than ``max_gap_s`` *before* the estimate is unusable like one that far
        after it (streak + 1; still refused as ``old``): after a re-initialisation at a corrupted epoch
        years ahead every true observation is that old, and without this the tracker refused them all,
        for ever. True when the streak reaches ``custody_loss_streak``: custody is lost and the caller
        restarts from the prior with this observation."""
        cc = self.custody_config
        if not st.t_s - t_s > cc.max_gap_s:
            return False
        why = (f"epoch t = {t_s:.3f} s is {st.t_s - t_s:.4g} s before the estimate, more than max_gap_s = "
               f"{cc.max_gap_s:.4g} s")
        with self._lock:
            c = self.custody
            streak = c.streak + 1
            lost = bool(cc.max_streak) and streak >= cc.max_streak
            if lost:
                msg = (f"custody lost ({streak} consecutive unusable observations, last an {why}): "
                       "re-initialising from the uniform prior with this observation")
                self.custody = CustodyState(0, c.resets + 1, msg)
                self.fused_at = None
                self.reacquiring = True
                self.last_custody_loss = msg
                self._last_refused = None
            else:
                self.custody = CustodyState(streak, c.resets, c.last_loss)
        if lost:
            self.get_logger().error(msg)
        return lost

    def _reset_custody_on_time_jump(self) -> None:
        with self._lock:
            self.custody = CustodyState(resets=self.custody.resets, last_loss=self.custody.last_loss)
            self.reacquiring = False
            self._last_refused = None

    def _guarded_update(self, st: FilterState, meas: AnglesMeasurement, bounds):
        """Filter.update under the gate and custody policy; (new state, info) to commit, or None."""
        with self._lock:
            reinit_bounds = self.bounds if self.config.fuse else None
            custody = self.custody
        step = guarded_update(self.filter, st, meas, self.rng, custody, self.custody_config,
                              bounds=bounds, reinit_bounds=reinit_bounds)
        with self._lock:
            self.custody = step.custody
            if not step.committed:
                self._last_refused = (meas.t_s, np.array(meas.z))
            if step.info is not None and step.info.gate_d2 is not None:
                self.last_gate_d2 = float(step.info.gate_d2)
        if step.bounds_refused:
            with self._lock:
                self.bounds = None  # never retried; new bounds may still arrive
            self._save_bounds(None)
            self._reject_bounds(step.bounds_refused, "inconsistent")
        if step.outcome in ("gated", "refused"):
            self._reject(f"t = {meas.t_s:.3f} s: {step.message}", step.reason)
            return None
        if step.reason == "custody":
            self.get_logger().error(step.message)
            with self._lock:
                self.fused_at = None
                self.reacquiring = True
                self.last_custody_loss = step.message
            if step.outcome == "reset":
                self.state = step.state
                self._reject(step.message, "numerical")  # the observation could not be used either
                return None
        if self.reacquiring and step.state.n_updates > self.config.n_pgm2:
            with self._lock:
                self.reacquiring = False
        return step.state, step.info

    def _validation_extra(self) -> dict:
        """Counters and custody bookkeeping for the snapshot (called under ``self._lock``)."""
        c = self.custody
        return {"rejected": dict(self.rejected), "bounds_rejected": dict(self.bounds_rejected),
                "custody": {"streak": c.streak, "resets": c.resets, "last_loss": c.last_loss},
                "reacquiring": self.reacquiring, "last_custody_loss": self.last_custody_loss,
                "last_refused": None if self._last_refused is None else
                [self._last_refused[0], [float(v) for v in self._last_refused[1]]]}

    def _restore_validation(self, extra: dict | None) -> None:
        """Inverse of :meth:`_validation_extra` (a snapshot without it leaves the fresh values)."""
        if not extra:
            return
        self.rejected.update({k: int(v) for k, v in extra.get("rejected", {}).items()})
        self.bounds_rejected.update({k: int(v) for k, v in extra.get("bounds_rejected", {}).items()})
        c = extra.get("custody", {})
        self.custody = CustodyState(int(c.get("streak", 0)), int(c.get("resets", 0)), str(c.get("last_loss", "")))
        self.reacquiring = bool(extra.get("reacquiring", False))
        self.last_custody_loss = str(extra.get("last_custody_loss", ""))
        last = extra.get("last_refused")
        self._last_refused = None if not last else (float(last[0]), np.array(last[1], dtype=float))

    def _rejection_values(self) -> dict:
        with self._lock:
            out = {f"rejected_{k}": v for k, v in self.rejected.items()}
            out.update({f"bounds_rejected_{k}": v for k, v in self.bounds_rejected.items()})
            out["bounds_rejected"] = sum(self.bounds_rejected.values())
            out["duplicates"] = self.n_duplicates
        return out

    def _custody_status(self, name: str):
        with self._lock:
            c, lost, reacq, d2 = self.custody, self.last_custody_loss, self.reacquiring, self.last_gate_d2
        p = self.params["gate_probability"]
        if reacq:
            level, text = "ERROR", f"custody lost, re-acquiring from the uniform prior: {lost}"
        elif c.streak:
            level, text = "WARN", f"{c.streak} unusable observation(s) in a row (custody lost at {self.custody_config.max_streak})"
        else:
            level, text = "OK", "tracking" if self.history else "no estimate yet"
        return diagnostic_status(name, "custody", level, text, {
            "custody_resets": c.resets, "unusable_streak": c.streak, "custody_loss_streak": self.custody_config.max_streak,
            "gate_probability": p, "gate_threshold_d2": gate_threshold(p) if p > 0 else math.inf,
            "last_gate_d2": d2, "last_loss": c.last_loss})

    # ---------------------------------------------------------------------- shutdown
    @property
    def _stop(self) -> bool:
        return self._stop_event.is_set()

    def close(self) -> None:
        """Stop the worker thread; idempotent and lock-free (issue 15, item 2).

        Sets the worker's stop event (the worker's waits last at most ``_POLL_S``), waits up to
        ``CLOSE_JOIN_S`` for a running update to end, then closes the journal and the state lock.
        An update still running after that is abandoned (daemon thread): its observation stays
        journaled and is replayed at the next start, like after a crash.
        """
        if not hasattr(self, "_worker"):  # the constructor failed before starting it
            return
        first = not self._stop_event.is_set()  # destroy_node() calls close() again: wait only once
        self._stop_event.set()
        if self._lock.acquire(blocking=False):  # wake an idle worker now; a busy one sees the event
            try:
                self._lock.notify_all()
            finally:
                self._lock.release()
        if first and self._worker.is_alive() and self._worker is not threading.current_thread():
            self._worker.join(timeout=CLOSE_JOIN_S)
        self.journal.close()
        lock, self._state_lock = getattr(self, "_state_lock", None), None
        if lock is not None:
            lock.close()  # releases the flock

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(argv=None) -> int:
    """``ros2 run hpgm_ros tracker [--ros-args ...]``."""
    return run_node(TrackerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
