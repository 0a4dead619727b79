"""The ``tracker`` node: an adapter around one :class:`~hpgm_ros.tracking.session.TrackingSession`.

Its callbacks check what arrives and hand it to the session; a worker thread runs the filter and
publishes each update (:mod:`.publishing`); the package docstring (:mod:`hpgm_ros.nodes.tracker`)
says what goes where.
"""
from __future__ import annotations

import math
import threading
import time

import numpy as np
from rclpy.node import Node

from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.hpgm import Filter
from hpgm_ros.msg import (
    MessageError,
    carrier_type,
    decode_angles_observation,
    decode_characteristic_bounds,
)
from hpgm_ros.msg.convert import bounds_from_message, measurement_from_observation
from hpgm_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    LATCHED_QOS,
    TOPIC_CHARACTERISTICS,
    TOPIC_DIAGNOSTICS,
    TOPIC_OBSERVATIONS,
    TOPIC_POSTERIOR,
    TOPIC_TRUTH,
    declare_parameters,
    decode_truth_odometry,
    diagnostic_array,
    epoch_unix_s,
    frame_model_from,
    observation_qos,
    run_node,
    sensor_and_dynamics_from,
    site_frame_id,
    site_from,
    steady_clock,
)
from hpgm_ros.nodes.filter_parameters import PREFIX as FILTER_PREFIX
from hpgm_ros.nodes.foxglove import FoxgloveLive
from hpgm_ros.nodes.raw_input import LossCounter, RawGuard
from hpgm_ros.nodes.tracker import diagnostics as diag
from hpgm_ros.nodes.tracker import products
from hpgm_ros.nodes.tracker.parameters import (
    PARAMETERS,
    check_runtime_bounds,
    filter_config_from,
    future_reference_of,
    session_config_from,
)
from hpgm_ros.nodes.tracker.publishing import EstimatePublisher
from hpgm_ros.nodes.tracker.session_view import SessionView
from hpgm_ros.nodes.validation import WarningLimiter, bounds_reason, check_bounds_frames, check_observation, observation_reason
from hpgm_ros.tracking.session import StepResult, TrackingSession
from hpgm_ros.tracking.store import FileStore, MemoryStore

__all__ = ["TrackerNode", "main", "CLOSE_JOIN_S"]

#: Longest wait of the worker thread before it looks at its stop event again, s.
_POLL_S = 0.25
#: Longest close() waits for a running update, s (SIGTERM must end the process within 5 s).
CLOSE_JOIN_S = 2.0


class TrackerNode(SessionView, Node):
    """H-PGM tracker (see the package docstring).

    Attributes read by tests and the demo: ``session`` (the :class:`TrackingSession`) and, delegated
    to it (:class:`~hpgm_ros.nodes.tracker.session_view.SessionView`), ``history``, ``n_received``,
    ``n_rejected``, ``fused_at``, ``state``, ...
    """

    def __init__(self, node_name: str = "tracker", **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.params = declare_parameters(self, PARAMETERS)
        self._check_sigma_range(p)
        check_runtime_bounds(p)
        self.config = filter_config_from(p)
        self.model = frame_model_from(p)
        self.site = site_from(p)
        self.site_frame = site_frame_id(p)
        self.eci_frame = p["eci_frame_id"]
        sensor, dynamics = sensor_and_dynamics_from(p, self.site, self.model)
        self.filter = Filter(self.config, sensor, dynamics=dynamics)
        self._epoch_unix = epoch_unix_s(self.model)
        #: "clock" (stamps checked against this node's clock, max_future_s) or "stream" (docs/NODES.md)
        self.future_reference = future_reference_of(dict(p, use_sim_time=self.get_parameter("use_sim_time").value),
                                                    self._epoch_unix, time.time())
        store = (FileStore(p["state_file"], p["state_on_mismatch"], p["state_replace_foreign"]) if p["state_file"]
                 else MemoryStore())
        self._stop_event = threading.Event()  # set by close(); the worker polls it
        streams = run_streams(p["seed"])  # the same streams as `experiment --seed`: the same numbers
        self.session = TrackingSession(
            self.filter, streams["filter"], config=session_config_from(p),
            metrics_rng=streams["metrics"],  # never touches the filter's stream
            store=store, log=self.get_logger(), is_alive=lambda: not self._stop and self.context.ok(),
            epoch_unix_s=self._epoch_unix, clock=self._clock_unix_s if self.future_reference == "clock" else None)
        self.custody_config = self.session.config.custody
        self.products = products.OemProducts(p, self.model, self.get_logger())  # oem_file (nodes/tracker/products.py)
        self.foxglove = FoxgloveLive.from_params(p, self.model, self.site, self._epoch_unix, self.eci_frame,
                                                 self.get_logger())  # foxglove_port (nodes/foxglove.py)
        self._lock = self.session.lock  # one lock: the session's state, the truth table, the worker's wait
        self._truth: dict[int, np.ndarray] = {}
        self._warn_limit = WarningLimiter()  # truth warnings (the session limits its own)

        self.estimates = EstimatePublisher(self, self.eci_frame, self.site, self.site_frame, self.model,
                                         lambda: (self.params["marker_km_per_unit"], self.params["marker_sigma"]))
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry

        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        obs_qos = observation_qos(p["observation_depth"])
        # raw (hpgm_ros.nodes.raw_input): a byte limit before deserialising; malformed CDR reaches us
        # (and is counted) instead of being dropped by the middleware; the MessageInfo's publication
        # sequence numbers show what KEEP_LAST overwrote
        self._obs_type = carrier_type("AnglesObservation")
        self.losses = LossCounter(self._log_loss)
        self.truth_refused: dict[str, int] = {"size": 0, "contract": 0}
        limit = p["max_message_bytes"]
        self._obs_guard = RawGuard(self._obs_type, limit, self._on_observation, self.session.refuse, "observation")
        self.sub_obs = self.create_subscription(self._obs_type, TOPIC_OBSERVATIONS, self._obs_guard, obs_qos, raw=True)
        # Volatile subscriptions are compatible with latched and volatile publishers alike, but
        # only a transient_local one receives bounds published before the tracker started.
        bounds_type = carrier_type("CharacteristicBounds")
        self.sub_bounds = self.create_subscription(
            bounds_type, TOPIC_CHARACTERISTICS,
            RawGuard(bounds_type, limit, lambda m, _seq: self._on_bounds(m), self.session.refuse_bounds, "bounds"),
            LATCHED_QOS, raw=True)
        self.sub_truth = self.create_subscription(
            Odometry, TOPIC_TRUTH, RawGuard(Odometry, limit, lambda m, _seq: self._on_truth(m), self._refuse_truth,
                                            "truth"), obs_qos, raw=True)
        self._diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady_clock())
        self.add_on_set_parameters_callback(self._on_set)
        self.add_on_set_parameters_callback(self._on_set_validation)  # runs before _on_set (rclpy prepends)
        self._republish_resumed()  # before the worker starts: no race with its first update
        self._worker = threading.Thread(target=self._work, name=f"{node_name}-filter", daemon=True)
        self._worker.start()
        self.get_logger().info(
            f"{self.config.method} with {self.config.n_particles} particles, n_pgm2 = {self.config.n_pgm2}, "
            f"fuse = {list(self.config.fuse) or 'none'}; "
            f"site ({self.site.lat_deg:.6f}, {self.site.lon_deg:.6f}, {self.site.h_m:.1f} m), "
            f"epoch {self.model.epoch_utc.isoformat()}")

    # ---------------------------------------------------------------------- parameters
    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for prm in params:
            if prm.name.startswith(FILTER_PREFIX + "."):  # the read-only ones are refused by rclpy already
                return SetParametersResult(successful=False, reason=f"{prm.name} is set at start-up only")
        for prm in params:
            if prm.name in self.params:
                self.params[prm.name] = prm.value
        p = self.params
        # the worker may be waiting out the old reorder_delay_s: configure() notifies it to re-read
        self.session.configure(duplicate_tolerance_s=p["duplicate_tolerance_s"],
                               reset_on_time_jump_s=p["reset_on_time_jump_s"], metrics_samples=p["metrics_samples"],
                               max_queue=p["max_queue"], max_future_s=p["max_future_s"])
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
            check_runtime_bounds(trial)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------------- subscriptions
    def _on_observation_raw(self, data: bytes, info) -> None:
        """The observation subscription's callback (:class:`RawGuard`): the byte limit, then
        deserialise (malformed CDR is refused as ``contract``), then :meth:`_on_observation`."""
        self._obs_guard(data, info)

    def _clock_unix_s(self) -> float | None:
        """This node's clock (ROS time: the system clock, or ``/clock`` with ``use_sim_time``), Unix s;
        None while a simulated clock has not started (time 0)."""
        ns = self.get_clock().now().nanoseconds
        return ns * 1e-9 if ns > 0 else None

    def _log_loss(self, sensor_id: str, n: int) -> None:
        if self._warn_limit.allow("lost")[0]:
            self.get_logger().warning(f"{n} observation(s) of {sensor_id!r} lost before reaching the tracker "
                                      "(DDS history full: raise observation_depth)")

    @property
    def n_lost(self) -> int:
        """Observations the middleware dropped (gaps in a sensor's publication sequence numbers)."""
        return self.losses.n_lost

    def _refuse_truth(self, reason: str, why: str) -> None:
        with self._lock:
            self.truth_refused[reason] = self.truth_refused.get(reason, 0) + 1
        if self._warn_limit.allow("truth_" + reason)[0]:
            self.get_logger().warning(f"truth refused ({reason}): {why}")

    def _on_observation(self, msg, seq: int | None = None) -> None:
        try:
            ob = decode_angles_observation(msg)
        except MessageError as exc:
            self.session.refuse(observation_reason(exc), str(exc))
            return
        self.losses.count(ob.sensor_id, seq)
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
            self._refuse_truth("contract", str(exc))
            return
        with self._lock:
            self._truth[round(stamp * 1e6)] = x
            while len(self._truth) > self.params["max_queue"]:  # a flood of truths: keep the newest
                del self._truth[next(iter(self._truth))]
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
                    self._lock.wait(_POLL_S if wait is None else min(wait, _POLL_S))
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
                self._lock.wait(min(left, _POLL_S))
            x = self._truth.get(key)
            # the estimate is now at this epoch: earlier truths (beyond the reorder window) are not needed
            keep = key - round(self.params["reorder_delay_s"] * 1e6)
            for k in [k for k in self._truth if k < keep]:
                del self._truth[k]
            return x

    # ---------------------------------------------------------------------- publishing
    def _republish_resumed(self) -> None:
        """After a resume, publish the saved estimate on the latched topics, so subscribers have it
        before the next observation (which may be hours away); ``hpgm/posterior/info`` and
        :attr:`history` are left to this process's own updates."""
        st = self.state
        if not self.resumed_from or st.mixture is None:
            return
        m = self.session.metrics_of(st, None)
        stage = self.config.stage_for(max(st.n_updates, 1))
        self.estimates.resumed(st, stage, self._epoch_unix + st.t_s, float(m.entropy))
        self.get_logger().info(f"republished the resumed estimate of update {st.n_updates} on {TOPIC_POSTERIOR}")

    def _publish(self, r: StepResult) -> None:
        if r.record is None:
            return
        self.products.write(r)
        if self.foxglove is not None:
            self.foxglove.write(r)
        finfo, sig_p, sig_v = self.estimates.step(r)
        st, info = r.state, r.info
        self.get_logger().info(
            f"update {info.index} ({finfo.stage}) t = {st.t_s / 3600:.3f} h: K = {st.mixture.n_components}, sigma ENU "
            f"[{', '.join(f'{v:.4g}' for v in sig_p)}] km, [{', '.join(f'{v:.4g}' for v in sig_v)}] m/s, "
            f"NEES {r.record.nees:.3g}, {info.runtime_s:.2f} s")

    # ---------------------------------------------------------------------- diagnostics
    def _rejection_values(self) -> dict:
        return diag.rejection_values(self.session.status())

    def _persistence_status(self, name: str):
        return diag.persistence_status(name, self.session.status())

    def _custody_status(self, name: str):
        return diag.custody_status(name, self.session.status(), self.config.gate_probability)

    def publish_diagnostics(self) -> None:
        s = self.session.status()
        with self._lock:
            n_truth = len(self._truth)
        age = math.nan if s.last_update_monotonic is None else time.monotonic() - s.last_update_monotonic
        statuses = diag.tracker_statuses(
            self.get_fully_qualified_name(), s, n_publishers=self.count_publishers(self.sub_obs.topic_name),
            topic=self.sub_obs.topic_name, method=self.config.method, particles=self.config.n_particles, age_s=age,
            stale_after_s=self.params["stale_after_s"], fuse=self.config.fuse, n_truth=n_truth,
            gate_probability=self.config.gate_probability, n_lost=self.n_lost,
            n_truth_refused=sum(self.truth_refused.values()), products=self.products.status())
        self.pub_diag.publish(diagnostic_array(self, statuses))

    # ---------------------------------------------------------------------- shutdown
    @property
    def _stop(self) -> bool:
        return self._stop_event.is_set()

    def close(self) -> None:
        """Stop the worker thread, then close the session; idempotent and lock-free.

        Sets the worker's stop event (its waits last at most ``_POLL_S``), waits up to
        ``CLOSE_JOIN_S`` for a running update to end, then closes the session's store. An update
        still running after that is abandoned (daemon thread): its observation stays journaled and
        is replayed at the next start, like after a crash.
        """
        if not hasattr(self, "_worker"):  # the constructor failed before starting it
            if hasattr(self, "session"):
                self.session.close()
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
        self.session.close()
        if getattr(self, "foxglove", None) is not None:
            self.foxglove.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(argv=None) -> int:
    """``ros2 run hpgm_ros tracker [--ros-args ...]``."""
    return run_node(TrackerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
