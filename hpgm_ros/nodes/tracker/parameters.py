"""The ``tracker`` node's parameter table and what is built from it (docs/NODES.md, "tracker").

:data:`PARAMETERS` (with :data:`PERSISTENCE_PARAMETERS`) is declared by
:class:`hpgm_ros.nodes.tracker.TrackerNode`; the filter's settings are the generated ``filter.*``
parameters (:mod:`hpgm_ros.nodes.filter_parameters`); :func:`filter_config_from` and
:func:`session_config_from` turn the values into the filter's and the session's configurations
(the offline studies build the same ones). ``safety=True`` marks the parameters that decide which
observations are believed or what an update costs: read-only at run time unless
``allow_runtime_reconfigure`` is set at start-up; since the third review
``reorder_delay_s``, ``reset_on_time_jump_s``, ``truth_wait_s`` and ``max_future_s`` are safety
parameters too (one could park every observation for an hour, or make one old observation
discard the estimate), and :func:`check_runtime_bounds` keeps ``reset_on_time_jump_s`` at 0 or at
least :data:`MIN_TIME_JUMP_S`, at start-up and at run time alike.
"""
from __future__ import annotations

import math

from hpgm_ros.nodes.common import ECI_FRAME_ID, OBSERVATION_DEPTH, ParamSpec, frame_params, site_params
from hpgm_ros.nodes.filter_parameters import filter_config_from, filter_parameters, legacy_parameters
from hpgm_ros.nodes.foxglove import FOXGLOVE_PARAMETERS
from hpgm_ros.nodes.raw_input import max_message_bytes_param
from hpgm_ros.nodes.tracker.products import OEM_PARAMETERS
from hpgm_ros.tracking.custody import CustodyConfig
from hpgm_ros.tracking.session import SessionConfig

__all__ = ["PARAMETERS", "PERSISTENCE_PARAMETERS", "filter_config_from", "session_config_from", "MIN_TIME_JUMP_S",
           "FUTURE_REFERENCES", "check_runtime_bounds", "future_reference_of"]

#: Smallest non-zero ``reset_on_time_jump_s``, s: below it one late observation restarts the filter.
MIN_TIME_JUMP_S = 60.0
#: Values of ``future_reference`` (what ``max_future_s`` is measured against; docs/NODES.md).
FUTURE_REFERENCES = ("auto", "clock", "stream")

PARAMETERS = [
    *filter_parameters(),   # filter.<setting>: every FilterConfig field (nodes/filter_parameters.py)
    *legacy_parameters(),   # the earlier releases' names of some of them (particles, components, ...)
    ParamSpec("seed", 1, "Seed of the filter's random generator.", 0, 2**31 - 1, True),
    *site_params(),
    *frame_params(),
    ParamSpec("reorder_delay_s", 0.0,
              "Wall seconds an observation waits in the queue before it is used (lets late earlier epochs in).",
              0.0, 3600.0, safety=True),
    ParamSpec("reset_on_time_jump_s", 0.0,
              "Restart from the prior (a custody reset) when an observation is this much older than the estimate, s "
              f"(0 = never; otherwise at least {MIN_TIME_JUMP_S:g} s).", 0.0, 1e9, safety=True),
    ParamSpec("max_future_s", 300.0,
              "An observation stamped more than this after the reference (future_reference) is refused as future "
              "before it is journaled, s (0 = no limit).", 0.0, 1e10, safety=True),
    ParamSpec("future_reference", "auto",
              "What max_future_s is measured against: clock (this node's clock: the system clock, or /clock with "
              "use_sim_time), stream (no clock check: playback of simulated epochs ahead of the clock; reversible "
              "jumps and max_gap_s hold the stream), auto (clock, unless epoch_utc lies more than max_future_s "
              "ahead of the system clock at start-up and use_sim_time is false).",
              read_only=True, choices=FUTURE_REFERENCES),
    ParamSpec("observation_depth", OBSERVATION_DEPTH,
              "History depth of the hpgm/observations and hpgm/truth subscriptions, messages: the largest burst "
              "held before the oldest unread ones are dropped (Fast DDS holds at most 5000 without an XML profile).",
              1, 1_000_000, True),
    ParamSpec("max_queue", 10000,
              "Observations held in the queue at most (accepted, not yet used); one more is refused as overflow "
              "before it is journaled. The truth cache holds at most as many epochs.", 1, 10_000_000, True),
    ParamSpec("truth_wait_s", 0.5, "Wall seconds to wait for the truth of an epoch before NEES = NaN.", 0.0, 60.0,
              safety=True),
    ParamSpec("metrics_samples", 5000, "Posterior samples for the entropy and the truth's HPD level.", 100, 10_000_000,
              safety=True),
    ParamSpec("site_tolerance_deg", 1e-6, "Largest site lat/lon difference accepted from an observation, deg.",
              0.0, 360.0, safety=True),
    ParamSpec("eci_frame_id", ECI_FRAME_ID, "frame_id of the posterior, mixture and markers (ECI).", read_only=True),
    ParamSpec("marker_km_per_unit", 1000.0, "Marker scale: km per rviz unit (1000 = one unit per 1000 km).",
              1e-6, 1e9),
    ParamSpec("marker_sigma", 3.0, "Ellipsoid size, standard deviations (semi-axes = marker_sigma * sigma).",
              0.1, 100.0),
    ParamSpec("stale_after_s", 0.0, "Diagnostics report STALE when no update for this long, wall s (0 = off).",
              0.0, 1e6),
    # ---- validation, gating and custody (docs/NODES.md, "Validation, gating and custody"; the
    # innovation gate is filter.gate_probability)
    ParamSpec("custody_loss_streak", 3,
              "Consecutive unusable observations (gated or numerical fault) that declare custody lost and "
              "re-initialise from the uniform prior with the last one; 0 = never.", 0, 1000, True),
    ParamSpec("duplicate_tolerance_s", 1e-3,
              "Epochs this close are the same epoch, s: an observation at the epoch already fused (or repeating "
              "epoch and angles of the last refused one) is a duplicate.", 0.0, 3600.0, safety=True),
    ParamSpec("sigma_min_arcsec", 1e-3, "Smallest accepted observation sigma (az or el), arcsec.", 0.0, 3600.0,
              safety=True),
    ParamSpec("sigma_max_arcsec", 3600.0, "Largest accepted observation sigma (az or el), arcsec.", 1e-6, 648000.0,
              safety=True),
    ParamSpec("max_gap_s", 2.592e6,
              "Largest time from the estimate to an observation, s (30 days): one further ahead is refused "
              "(gap), custody_loss_streak of them re-initialise from the prior; 0 = no limit.", 0.0, 1e10, True),
    ParamSpec("epoch_window_s", 1e9,
              "Largest |epoch - epoch_utc| accepted, s (refuses unset stamps, e.g. 1970).", 1.0, 1e10,
              safety=True),
]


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
PARAMETERS.append(max_message_bytes_param())  # byte limit of every input topic (nodes/raw_input.py)
PARAMETERS.extend(OEM_PARAMETERS)  # orbit products (nodes/tracker/products.py, docs/NODES.md "Orbit products")
PARAMETERS.extend(FOXGLOVE_PARAMETERS)  # live Foxglove view (nodes/foxglove.py, docs/REPORT.md "Foxglove")


def session_config_from(p: dict) -> SessionConfig:
    """SessionConfig from the node's parameters (duplicates, time jumps, custody, metrics)."""
    custody = CustodyConfig(max_streak=p["custody_loss_streak"], max_gap_s=p["max_gap_s"] or math.inf)
    return SessionConfig(duplicate_tolerance_s=p["duplicate_tolerance_s"],
                         reset_on_time_jump_s=p["reset_on_time_jump_s"], custody=custody,
                         metrics_samples=p["metrics_samples"], max_queue=p.get("max_queue", 10000),
                         max_future_s=p.get("max_future_s", 0.0))


def check_runtime_bounds(p: dict) -> None:
    """ValueError when ``reset_on_time_jump_s`` is neither 0 nor at least :data:`MIN_TIME_JUMP_S` (start-up
    and runtime alike: an operator who allows runtime changes still cannot make every late observation
    restart the filter)."""
    jump = p.get("reset_on_time_jump_s", 0.0)
    if 0.0 < jump < MIN_TIME_JUMP_S:
        raise ValueError(f"reset_on_time_jump_s = {jump:g} s: 0 (never restart) or at least {MIN_TIME_JUMP_S:g} s "
                         "(below that one late observation discards the estimate)")


def future_reference_of(p: dict, epoch_unix_s: float, now_unix_s: float) -> str:
    """``clock`` or ``stream``: ``future_reference`` with ``auto`` resolved (parameter table). ``auto`` is
    ``stream`` only for a simulated pass whose ``epoch_utc`` (``epoch_unix_s``) lies more than
    ``max_future_s`` after the system clock (``now_unix_s``) without ``use_sim_time``: every one of
    its observations would otherwise be "future"."""
    ref = p.get("future_reference", "auto")
    if ref != "auto":
        return ref
    sim = bool(p.get("use_sim_time", False))
    return "stream" if not sim and epoch_unix_s - now_unix_s > p.get("max_future_s", 0.0) else "clock"
