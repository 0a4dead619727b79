"""``tracker``: the H-PGM filter (default ``hpgm-refine``) or a section-5 baseline as a ROS 2 node.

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

One job per module: :mod:`.node` (the rclpy adapter: parameters, callbacks, the worker thread),
:mod:`.parameters` (the parameter table and the configurations built from it; the filter's are
generated, :mod:`hpgm_ros.nodes.filter_parameters`), :mod:`.publishing` (the estimate topics),
:mod:`.diagnostics` (``/diagnostics``, about 1 Hz on the steady clock, so it ticks with
``use_sim_time`` too), :mod:`.products` (``oem_file``), :mod:`.session_view` (the session's
counters shown on the node).
"""
from hpgm_ros.nodes.markers import ellipsoid_markers
from hpgm_ros.nodes.tracker.node import CLOSE_JOIN_S, TrackerNode, main
from hpgm_ros.nodes.tracker.parameters import (
    FUTURE_REFERENCES,
    MIN_TIME_JUMP_S,
    PARAMETERS,
    PERSISTENCE_PARAMETERS,
    check_runtime_bounds,
    filter_config_from,
    future_reference_of,
    session_config_from,
)
from hpgm_ros.tracking.session import UpdateRecord

__all__ = ["TrackerNode", "UpdateRecord", "PARAMETERS", "PERSISTENCE_PARAMETERS", "filter_config_from",
           "session_config_from", "check_runtime_bounds", "future_reference_of", "MIN_TIME_JUMP_S", "FUTURE_REFERENCES",
           "ellipsoid_markers", "CLOSE_JOIN_S", "main"]
