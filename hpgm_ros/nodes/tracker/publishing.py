"""The ``tracker`` node's estimate topics: one update (or a resumed estimate) as messages.

``hpgm/posterior`` (PosteriorSummary, latched, published last so a subscriber that sees it has
the rest), ``hpgm/posterior/mixture`` (GaussianMixture, latched), ``hpgm/posterior/info``
(FilterInfo, latched), ``hpgm/posterior/odometry`` (nav_msgs/Odometry view in m, m/s, latched)
and ``hpgm/posterior/markers`` (one ellipsoid per component, :mod:`hpgm_ros.nodes.markers`).
"""
from __future__ import annotations

from typing import Any, Callable

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.msg import (
    carrier_type,
    encode_filter_info,
    encode_mixture,
    encode_posterior_odometry,
    encode_posterior_summary,
)
from hpgm_ros.msg.convert import filter_info_of, mixture_msg_of, posterior_summary_of
from hpgm_ros.nodes.common import (
    LATCHED_QOS,
    MARKER_QOS,
    TOPIC_MARKERS,
    TOPIC_MIXTURE,
    TOPIC_ODOMETRY,
    TOPIC_POSTERIOR,
    TOPIC_POSTERIOR_INFO,
)
from hpgm_ros.nodes.markers import ellipsoid_markers
from hpgm_ros.tracking.session import StepResult

__all__ = ["EstimatePublisher"]


class EstimatePublisher:
    """The publishers of one tracker's estimate and what they publish.

    ``node``: the rclpy node that owns the publishers; ``eci_frame``, ``site``, ``site_frame``,
    ``model``: the frames of the messages; ``marker_params()``: the current ``(km per rviz unit,
    ellipsoid sigma)`` (runtime parameters).
    """

    def __init__(self, node: Any, eci_frame: str, site: Site, site_frame: str, model: FrameModel,
                 marker_params: Callable[[], tuple[float, float]]):
        from nav_msgs.msg import Odometry
        from visualization_msgs.msg import MarkerArray

        self.eci_frame, self.site, self.site_frame, self.model = eci_frame, site, site_frame, model
        self._marker_params = marker_params
        self._child_frame = node.get_namespace().strip("/") or "hpgm_target"
        self.summary = node.create_publisher(carrier_type("PosteriorSummary"), TOPIC_POSTERIOR, LATCHED_QOS)
        self.mixture = node.create_publisher(carrier_type("GaussianMixture"), TOPIC_MIXTURE, LATCHED_QOS)
        self.info = node.create_publisher(carrier_type("FilterInfo"), TOPIC_POSTERIOR_INFO, LATCHED_QOS)
        self.odometry = node.create_publisher(Odometry, TOPIC_ODOMETRY, LATCHED_QOS)
        self.markers = node.create_publisher(MarkerArray, TOPIC_MARKERS, MARKER_QOS)

    def estimate(self, st, stage: str, index: int, stamp: float, entropy: float):
        """Publish the mixture, odometry and markers of ``st``; return (summary carrier, sigma ENU
        position km, sigma ENU velocity m/s). The caller publishes the summary last."""
        mix = st.mixture
        summary = posterior_summary_of(mix, st.t_s, stamp, frame_id=self.eci_frame, stage=stage, update_index=index,
                                       entropy=entropy, site=self.site, model=self.model, enu_frame_id=self.site_frame)
        carrier = encode_posterior_summary(summary)
        self.mixture.publish(encode_mixture(mixture_msg_of(mix, stamp, self.eci_frame)))
        self.odometry.publish(encode_posterior_odometry(summary, child_frame_id=self._child_frame))
        km_per_unit, sigma = self._marker_params()
        self.markers.publish(ellipsoid_markers(mix, carrier.header.stamp, self.eci_frame, km_per_unit, sigma))
        return carrier, summary.sigma_position_enu_km, summary.sigma_velocity_enu_m_s

    def resumed(self, st, stage: str, stamp: float, entropy: float) -> None:
        """A resumed estimate: every latched estimate topic but ``hpgm/posterior/info`` (which is
        left to this process's own updates)."""
        carrier, _, _ = self.estimate(st, stage, st.n_updates, stamp, entropy)
        self.summary.publish(carrier)

    def step(self, r: StepResult):
        """One committed update (``r.record`` set): every topic, the summary last; returns the
        :class:`FilterInfo` and the ENU sigmas (position km, velocity m/s) for the log line."""
        st, info, rec = r.state, r.info, r.record
        finfo = filter_info_of(info, st.mixture.n_components, rec.entropy, rec.nees, rec.truth_hpd, r.stamp_unix_s,
                               frame_id=self.eci_frame, n_obs_accepted=r.n_obs_accepted, n_obs_rejected=r.n_obs_rejected)
        carrier, sig_p, sig_v = self.estimate(st, info.stage, info.index, r.stamp_unix_s, rec.entropy)
        self.info.publish(encode_filter_info(finfo))
        self.summary.publish(carrier)
        return finfo, sig_p, sig_v
