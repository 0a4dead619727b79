"""``telescope_sim``: replays a paper scenario's angles-only observations (and its truth).

The scenario (truth + schedule + seeded noise, :func:`hpgm_ros.scenarios.paper.build_scenario`)
is built once at start-up. After ``start_delay_s`` and once ``min_subscribers`` subscribers
have matched ``hpgm/observations``, the observations are published in epoch order, each at
wall time ``start + (t_s - t_first) / time_scale``; every observation carries its own epoch in
``header.stamp`` (UTC of ``epoch_utc`` + ``t_s``). With ``publish_truth`` the true ECI state at
that epoch is published on ``hpgm/truth`` just before the observation (``nav_msgs/Odometry``,
m and m/s, frame ``eci``), for evaluation only.  With ``frames: iers`` the scenario is the real sky
at ``epoch_utc`` (truth with ``dynamics``, observations of the pair ``angles``, the carrier's
``angles`` field says which; :mod:`hpgm_ros.scenarios.realsky`); the truth is then GCRS.

Topics (relative; see :mod:`hpgm_ros.nodes.common` for QoS): ``hpgm/observations``
(AnglesObservation carrier), ``hpgm/truth`` (Odometry), ``/diagnostics``.
"""
from __future__ import annotations

import time

from rclpy.node import Node

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.msg import AnglesObservation, carrier_type, encode_angles_observation
from hpgm_ros.msg.convert import observation_from_measurement
from hpgm_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    OBSERVATION_QOS,
    TOPIC_DIAGNOSTICS,
    TOPIC_OBSERVATIONS,
    TOPIC_TRUTH,
    TRUTH_QOS,
    ParamSpec,
    check_realsky_params,
    declare_parameters,
    diagnostic_array,
    diagnostic_status,
    encode_truth_odometry,
    epoch_unix_s,
    force_options,
    frame_model_from,
    frame_params,
    run_node,
    site_frame_id,
    site_from,
    site_params,
    steady_clock,
)
from hpgm_ros.scenarios.paper import SCENARIO_NAMES, build_scenario

__all__ = ["TelescopeSimNode", "PARAMETERS", "main"]

#: Default replay speed: simulated seconds per wall second (the 10.6 h NRHO pass in ~3.8 s).
DEFAULT_TIME_SCALE = 1.0e4

PARAMETERS = [
    ParamSpec("scenario", "nrho", "Paper scenario to replay (section 5, Examples 1-3).", read_only=True,
              choices=SCENARIO_NAMES),
    ParamSpec("seed", 1, "Seed of the schedule and measurement-noise streams.", 0, 2**31 - 1, True),
    ParamSpec("noise_arcsec", 1.5, "1-sigma measurement noise per angle, arcsec (also the sigma each "
              "observation carries, so > 0).", 1e-3, 3600.0, True),
    *site_params(),
    *frame_params(),
    ParamSpec("time_scale", DEFAULT_TIME_SCALE,
              "Replay speed: simulated seconds per wall second (1 = real time).", 1e-3, 1e9),
    ParamSpec("publish_truth", True, "Publish the true ECI state on hpgm/truth before each observation."),
    ParamSpec("start_delay_s", 1.0, "Wall seconds to wait after start-up before the first observation, s.",
              0.0, 3600.0),
    ParamSpec("min_subscribers", 1,
              "Also wait until this many subscribers matched hpgm/observations (0 = do not wait).", 0, 1000),
    ParamSpec("max_observations", 0, "Publish only the first N observations (0 = all).", 0, 100000, True),
    ParamSpec("sensor_id", "telescope_sim", "sensor_id carried by each observation.", read_only=True),
    ParamSpec("tick_s", 0.02, "Replay timer period, wall seconds.", 1e-3, 1.0, True),
]


class TelescopeSimNode(Node):
    """Publishes a scenario's observations in epoch order (see the module docstring).

    Parameters
    ----------
    node_name : str
    **kwargs : passed to :class:`rclpy.node.Node` (``context``, ``namespace``,
        ``parameter_overrides``, ``cli_args``, ...).
    """

    def __init__(self, node_name: str = "telescope_sim", **kwargs):
        super().__init__(node_name, **kwargs)
        p = declare_parameters(self, PARAMETERS)
        self.params = p
        self.model = frame_model_from(p)
        self.site = site_from(p)
        self.frame_id = site_frame_id(p)
        check_realsky_params(p)
        if p["frames"] == "iers":  # the real sky at epoch_utc (scenarios/realsky.py)
            self.scenario = build_scenario(p["scenario"], seed=p["seed"], noise_arcsec=p["noise_arcsec"],
                                           site=self.site, epoch_utc=self.model.epoch_utc, frames="iers",
                                           dynamics=p["dynamics"], angles=p["angles"], **force_options(p))
            self.model = self.scenario.model
        else:
            self.scenario = build_scenario(p["scenario"], seed=p["seed"], noise_arcsec=p["noise_arcsec"],
                                           site=self.site, model=self.model)
        obs = self.scenario.observations
        if p["max_observations"]:
            obs = obs[: p["max_observations"]]
        self.observations = tuple(obs)
        self._epoch_unix = epoch_unix_s(self.model)
        self.obs_pub = self.create_publisher(carrier_type("AnglesObservation"), TOPIC_OBSERVATIONS, OBSERVATION_QOS)
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Odometry

        self.truth_pub = self.create_publisher(Odometry, TOPIC_TRUTH, TRUTH_QOS)
        self.diag_pub = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        self.published = 0
        self._created = time.monotonic()
        self._t0_wall: float | None = None
        self._last_wait_log = 0.0
        clock = steady_clock()
        self._timer = self.create_timer(p["tick_s"], self._tick, clock=clock)
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics, clock=clock)
        self.add_on_set_parameters_callback(self._on_set)
        self.get_logger().info(
            f"scenario {p['scenario']} (seed {p['seed']}, {p['noise_arcsec']} arcsec): "
            f"{len(self.observations)} observations over {self._span_s() / 3600:.2f} h, replay x{p['time_scale']:g}")

    # ------------------------------------------------------------------------------------
    @property
    def replay_span_s(self) -> float:
        """Simulated seconds from the first to the last observation replayed."""
        return self._span_s()

    def _span_s(self) -> float:
        if not self.observations:
            return 0.0
        return self.observations[-1].t_s - self.observations[0].t_s

    def _on_set(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for prm in params:
            if prm.name in ("time_scale", "start_delay_s", "min_subscribers", "publish_truth"):
                self.params[prm.name] = prm.value
        return SetParametersResult(successful=True)

    @property
    def finished(self) -> bool:
        return self.published >= len(self.observations)

    def stamp_of(self, t_s: float) -> float:
        """header.stamp (Unix s) of scenario time ``t_s``."""
        return self._epoch_unix + float(t_s)

    def to_message(self, ob) -> AnglesObservation:
        return observation_from_measurement(ob, self._epoch_unix, frame_id=self.frame_id,
                                            sensor_id=self.params["sensor_id"], site=self.site)

    def _tick(self) -> None:
        if self.finished:
            return
        now = time.monotonic()
        p = self.params
        if self._t0_wall is None:
            if now - self._created < p["start_delay_s"]:
                return
            n_sub = self.obs_pub.get_subscription_count()
            if n_sub < p["min_subscribers"]:
                if now - self._last_wait_log > 5.0:
                    self._last_wait_log = now
                    self.get_logger().info(f"waiting for {p['min_subscribers']} subscriber(s) on "
                                           f"{self.obs_pub.topic_name} ({n_sub} so far)")
                return
            self._t0_wall = now
        t_first = self.observations[0].t_s
        elapsed_sim = (now - self._t0_wall) * p["time_scale"]
        while not self.finished and self.observations[self.published].t_s - t_first <= elapsed_sim:
            ob = self.observations[self.published]
            if p["publish_truth"]:
                self.truth_pub.publish(encode_truth_odometry(self.stamp_of(ob.t_s), self.scenario.truth_eci(ob.t_s)))
            self.obs_pub.publish(encode_angles_observation(self.to_message(ob)))
            self.published += 1
            self.get_logger().debug(f"observation {self.published}/{len(self.observations)} at t = {ob.t_s:.1f} s")
        if self.finished:
            self.get_logger().info(f"replay finished: {self.published} observations published")

    def _publish_diagnostics(self) -> None:
        n = len(self.observations)
        level = "OK"
        if self._t0_wall is None:
            msg = f"waiting to start ({self.obs_pub.get_subscription_count()} subscriber(s))"
            level = "WARN" if time.monotonic() - self._created > max(self.params["start_delay_s"], 0) + 10.0 else "OK"
        elif self.finished:
            msg = "replay finished"
        else:
            msg = "replaying"
        values = {"scenario": self.params["scenario"], "published": self.published, "remaining": n - self.published,
                  "subscribers": self.obs_pub.get_subscription_count(), "time_scale": float(self.params["time_scale"]),
                  "sigma_arcsec": float(self.params["noise_arcsec"]),
                  "sigma_rad": float(self.params["noise_arcsec"] * ARCSEC_RAD)}
        self.diag_pub.publish(diagnostic_array(self, [
            diagnostic_status(self.get_fully_qualified_name(), "replay", level, msg, values)]))


def main(argv=None) -> int:
    """``ros2 run hpgm_ros telescope_sim [--ros-args ...]``."""
    return run_node(TelescopeSimNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
