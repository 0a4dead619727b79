"""``tracker``: the H-PGM filter (or a section-5 baseline) as a ROS 2 node.

The node is an adapter around one :class:`hpgm_ros.tracking.session.TrackingSession`, the loop
the offline studies run too (ordering by epoch, duplicates, time jumps, gating, custody, the
fuse-once characteristic bounds, counters by reason, persistence; docs/NODES.md). Here:

* An observation on ``hpgm/observations``: the subscription callback decodes it, checks it
  against this tracker (site, frame, sigmas, epoch window: :mod:`hpgm_ros.nodes.validation`) and
  hands it to :meth:`TrackingSession.submit`, which journals it (``state_file``) and queues it by
  epoch. The executor thread never runs the filter, so nothing is dropped while an update runs.
* A worker thread calls :meth:`TrackingSession.process_next` once the earliest observation has
  waited ``reorder_delay_s`` (late earlier epochs overtake) and publishes the posterior.
* Characteristic bounds (latched, ``hpgm/characteristics``) go to
  :meth:`TrackingSession.submit_bounds`; refusals are counted by reason in ``/diagnostics``.
* The truth (``hpgm/truth``, evaluation only) is matched to an update by its epoch; with it
  ``hpgm/posterior/info`` carries NEES and the truth's HPD level, otherwise NaN.

Publishes (relative names; QoS in :mod:`hpgm_ros.nodes.common`): ``hpgm/posterior``
(PosteriorSummary, latched), ``hpgm/posterior/mixture`` (GaussianMixture, latched),
``hpgm/posterior/info`` (FilterInfo, latched), ``hpgm/posterior/odometry`` (nav_msgs/Odometry
view in m, m/s, latched), ``hpgm/posterior/markers`` (one ellipsoid per component,
:mod:`hpgm_ros.nodes.markers`), ``/diagnostics`` (about 1 Hz, steady clock, so it ticks with
``use_sim_time`` too; :mod:`hpgm_ros.nodes.tracker_diagnostics`).
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
from rclpy.node import Node

from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.hpgm import METHODS, PGM1_POSTERIORS, Filter, FilterConfig
from hpgm_ros.filters.pgm1 import PGM1_VARIANTS
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.custody import CustodyConfig
from hpgm_ros.tracking.session import SessionConfig, StepResult, TrackingSession, UpdateRecord
from hpgm_ros.tracking.store import FileStore, MemoryStore
from hpgm_ros.msg import (
    MessageError,
    carrier_type,
    decode_angles_observation,
    decode_characteristic_bounds,
    encode_filter_info,
    encode_mixture,
    encode_posterior_odometry,
    encode_posterior_summary,
)
from hpgm_ros.msg.convert import filter_info_of, measurement_from_observation, mixture_msg_of, posterior_summary_of
from hpgm_ros.nodes import tracker_diagnostics as diag
from hpgm_ros.msg.convert import bounds_from_message
from hpgm_ros.nodes.markers import ellipsoid_markers
from hpgm_ros.nodes.validation import bounds_reason, check_bounds_frames, check_observation, observation_reason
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

__all__ = ["TrackerNode", "UpdateRecord", "PARAMETERS", "filter_config_from", "session_config_from", "ellipsoid_markers",
           "main"]

_D = FilterConfig()
PARAMETERS = [
    ParamSpec("method", _D.method, "Filter: hpgm (PGM-II for n_pgm2 updates, then PGM-I refined over the whole "
              "observation history: at the CRLB), hpgm-paper (the paper's Algorithm 3) or a baseline.",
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
    ParamSpec("metrics_samples", 5000, "Posterior samples for the entropy and the truth's HPD level.", 100, 10_000_000),
    ParamSpec("site_tolerance_deg", 1e-6, "Largest site lat/lon difference accepted from an observation, deg.",
              0.0, 360.0),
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
              "epoch and angles of the last refused one) is a duplicate.", 0.0, 3600.0),
    ParamSpec("sigma_min_arcsec", 1e-3, "Smallest accepted observation sigma (az or el), arcsec.", 0.0, 3600.0),
    ParamSpec("sigma_max_arcsec", 3600.0, "Largest accepted observation sigma (az or el), arcsec.", 1e-6, 648000.0),
    ParamSpec("max_gap_s", 2.592e6,
              "Largest time from the estimate to an observation, s (30 days): one further ahead is refused "
              "(gap), custody_loss_streak of them re-initialise from the prior; 0 = no limit.", 0.0, 1e10, True),
    ParamSpec("epoch_window_s", 1e9,
              "Largest |epoch - epoch_utc| accepted, s (refuses unset stamps, e.g. 1970).", 1.0, 1e10),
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
]
PARAMETERS.extend(PERSISTENCE_PARAMETERS)
#: Session attributes the node exposes as its own (tests, the demo and tools read them).
_SESSION_ATTRS = ("state", "history", "n_received", "n_rejected", "n_failed", "n_duplicates", "n_bounds_received",
                  "fused_at", "bounds", "last_reject", "rejected", "bounds_rejected", "last_bounds_reject", "custody",
                  "reacquiring", "last_custody_loss", "last_gate_d2", "journal", "state_file", "resumed_from",
                  "persist_error", "last_save", "n_save_failed", "n_journal_failed", "rng", "fingerprint",
                  "queue_depth", "idle")


def session_config_from(p: dict) -> SessionConfig:
    """SessionConfig from the node's parameters (duplicates, time jumps, custody, metrics)."""
    custody = CustodyConfig(max_streak=p["custody_loss_streak"], max_gap_s=p["max_gap_s"] or math.inf)
    return SessionConfig(duplicate_tolerance_s=p["duplicate_tolerance_s"],
                         reset_on_time_jump_s=p["reset_on_time_jump_s"], custody=custody,
                         metrics_samples=p["metrics_samples"])


class TrackerNode(Node):
    """H-PGM tracker (see the module docstring).

    Attributes read by tests and the demo: ``session`` (the :class:`TrackingSession`) and, delegated
    to it, ``history`` (list of :class:`UpdateRecord`), ``n_received``, ``n_rejected``, ``fused_at``
    (update index the bounds were fused at, or None), ``state`` (the current FilterState), ...
    """

    def __init__(self, node_name: str = "tracker", **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.params = declare_parameters(self, PARAMETERS)
        self._check_sigma_range(p)
        self.config = filter_config_from(p)
        self.model = frame_model_from(p)
        self.site = site_from(p)
        self.site_frame = site_frame_id(p)
        self.eci_frame = p["eci_frame_id"]
        self.filter = Filter(self.config, AzElModel(self.site, self.model))
        self._epoch_unix = epoch_unix_s(self.model)
        store = FileStore(p["state_file"], p["state_on_mismatch"]) if p["state_file"] else MemoryStore()
        streams = run_streams(p["seed"])  # the same streams as `experiment --seed`: the same numbers
        self.session = TrackingSession(
            self.filter, streams["filter"], config=session_config_from(p),
            metrics_rng=streams["metrics"],  # never touches the filter's stream
            store=store, log=self.get_logger(), is_alive=lambda: self.context.ok(), epoch_unix_s=self._epoch_unix)
        self.custody_config = self.session.config.custody
        self._lock = self.session.lock  # one lock: the session's state, the truth table, the worker's wait
        self._truth: dict[int, np.ndarray] = {}
        self._stop = False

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

    @property
    def _queue(self) -> list:
        return self.session._queue

    # ---------------------------------------------------------------------- parameters
    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for prm in params:
            if prm.name == "fuse":
                return SetParametersResult(successful=False, reason="fuse is set at start-up only")
        for prm in params:
            if prm.name in self.params:
                self.params[prm.name] = prm.value
        p = self.params
        # the worker may be waiting out the old reorder_delay_s: configure() notifies it to re-read
        self.session.configure(duplicate_tolerance_s=p["duplicate_tolerance_s"],
                               reset_on_time_jump_s=p["reset_on_time_jump_s"], metrics_samples=p["metrics_samples"])
        return SetParametersResult(successful=True)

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

    # ---------------------------------------------------------------------- subscriptions
    def _on_observation(self, msg) -> None:
        try:
            ob = decode_angles_observation(msg)
        except MessageError as exc:
            self.session.refuse(observation_reason(exc), str(exc))
            return
        p = self.params
        bad = check_observation(ob, site_frame=self.site_frame, site=self.site, site_tolerance_deg=p["site_tolerance_deg"],
                                sigma_min_arcsec=p["sigma_min_arcsec"], sigma_max_arcsec=p["sigma_max_arcsec"],
                                epoch_unix_s=self._epoch_unix, epoch_window_s=p["epoch_window_s"])
        if bad is not None:
            self.session.refuse(bad[0], bad[1])
            return
        self.session.submit(measurement_from_observation(ob, self._epoch_unix), ob.stamp)

    def _on_truth(self, msg) -> None:
        try:
            stamp, x = decode_truth_odometry(msg)
        except MessageError as exc:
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
                self.session.refuse_bounds(bad[0], bad[1])
                return
            bounds = bounds_from_message(decoded)
        except (MessageError, ValueError) as exc:
            self.session.refuse_bounds(bounds_reason(exc), str(exc))
            return
        self.session.submit_bounds(bounds)

    # ---------------------------------------------------------------------- worker
    def _work(self) -> None:
        s = self.session
        while True:
            with self._lock:
                while not self._stop:
                    wait = s.next_ready(time.monotonic(), self.params["reorder_delay_s"])
                    if wait is not None and wait <= 0:
                        break
                    self._lock.wait(0.5 if wait is None else wait)
                if self._stop:
                    return
            result = s.process_next(time.monotonic(), self.params["reorder_delay_s"], truth_at=self._truth_at,
                                    on_result=self._publish)
            if result is not None and result.outcome == "interrupted":
                return

    def _truth_at(self, stamp: float) -> np.ndarray | None:
        key = round(stamp * 1e6)
        deadline = time.monotonic() + self.params["truth_wait_s"]
        with self._lock:
            while key not in self._truth and not self._stop:
                left = deadline - time.monotonic()
                if left <= 0 or (not self._truth and self.count_publishers(self.sub_truth.topic_name) == 0):
                    break  # waited long enough, or nobody publishes a truth
                self._lock.wait(left)
            return self._truth.get(key)

    # ---------------------------------------------------------------------- publishing
    def _publish_estimate(self, st, stage: str, index: int, stamp: float, entropy: float):
        """Publish the mixture, odometry and markers of ``st``; return (summary carrier, sigma ENU
        position km, sigma ENU velocity m/s). The caller publishes the summary last."""
        mix = st.mixture
        summary = posterior_summary_of(mix, st.t_s, stamp, frame_id=self.eci_frame, stage=stage, update_index=index,
                                       entropy=entropy, site=self.site, model=self.model, enu_frame_id=self.site_frame)
        summary_carrier = encode_posterior_summary(summary)
        self.pub_mixture.publish(encode_mixture(mixture_msg_of(mix, stamp, self.eci_frame)))
        self.pub_odom.publish(encode_posterior_odometry(summary, child_frame_id=self.get_namespace().strip("/") or "hpgm_target"))
        self.pub_markers.publish(ellipsoid_markers(mix, summary_carrier.header.stamp, self.eci_frame,
                                                   self.params["marker_km_per_unit"], self.params["marker_sigma"]))
        return summary_carrier, summary.sigma_position_enu_km, summary.sigma_velocity_enu_m_s

    def _republish_resumed(self) -> None:
        """After a resume, publish the saved estimate on the latched ``hpgm/posterior``, mixture,
        odometry and marker topics, so subscribers have it before the next observation (which may
        be hours away). ``hpgm/posterior/info`` and :attr:`history` are left to this process's
        own updates."""
        st = self.state
        if not self.resumed_from or st.mixture is None:
            return
        m = self.session.metrics_of(st, None)
        stage = self.config.stage_for(max(st.n_updates, 1))
        carrier, _, _ = self._publish_estimate(st, stage, st.n_updates, self._epoch_unix + st.t_s, float(m.entropy))
        self.pub_summary.publish(carrier)
        self.get_logger().info(f"republished the resumed estimate of update {st.n_updates} on {TOPIC_POSTERIOR}")

    def _publish(self, r: StepResult) -> None:
        if r.record is None:
            return
        st, info, rec = r.state, r.info, r.record
        mix = st.mixture
        finfo = filter_info_of(info, mix.n_components, rec.entropy, rec.nees, rec.truth_hpd, r.stamp_unix_s,
                               frame_id=self.eci_frame, n_obs_accepted=r.n_obs_accepted, n_obs_rejected=r.n_obs_rejected)
        summary_carrier, sig_p, sig_v = self._publish_estimate(st, info.stage, info.index, r.stamp_unix_s, rec.entropy)
        self.pub_info.publish(encode_filter_info(finfo))
        self.pub_summary.publish(summary_carrier)
        self.get_logger().info(
            f"update {info.index} ({finfo.stage}) t = {st.t_s / 3600:.3f} h: K = {mix.n_components}, sigma ENU "
            f"[{', '.join(f'{v:.4g}' for v in sig_p)}] km, [{', '.join(f'{v:.4g}' for v in sig_v)}] m/s, "
            f"NEES {rec.nees:.3g}, {info.runtime_s:.2f} s")

    # ---------------------------------------------------------------------- diagnostics
    def _rejection_values(self) -> dict:
        return diag.rejection_values(self.session.status())

    def _persistence_status(self, name: str):
        return diag.persistence_status(name, self.session.status())

    def _custody_status(self, name: str):
        return diag.custody_status(name, self.session.status(), self.params["gate_probability"])

    def publish_diagnostics(self) -> None:
        s = self.session.status()
        with self._lock:
            n_truth = len(self._truth)
        age = math.nan if s.last_update_monotonic is None else time.monotonic() - s.last_update_monotonic
        statuses = diag.tracker_statuses(
            self.get_fully_qualified_name(), s, n_publishers=self.count_publishers(self.sub_obs.topic_name),
            topic=self.sub_obs.topic_name, method=self.config.method, particles=self.config.n_particles, age_s=age,
            stale_after_s=self.params["stale_after_s"], fuse=self.config.fuse, n_truth=n_truth,
            gate_probability=self.params["gate_probability"])
        self.pub_diag.publish(diagnostic_array(self, statuses))

    # ---------------------------------------------------------------------- shutdown
    def close(self) -> None:
        """Stop the worker thread (waits for a running update to finish), then close the session."""
        if not hasattr(self, "_worker"):  # the constructor failed before starting it
            if hasattr(self, "session"):
                self.session.close()
            return
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout=120.0)
        self.session.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


for _name in _SESSION_ATTRS:
    setattr(TrackerNode, _name, property(lambda self, n=_name: getattr(self.session, n), doc=f"The session's {_name}."))


def main(argv=None) -> int:
    """``ros2 run hpgm_ros tracker [--ros-args ...]``."""
    return run_node(TrackerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
