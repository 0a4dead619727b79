"""``catalog``: many objects from several sites as a ROS 2 node.

A thin adapter around :class:`hpgm_ros.tracking.catalog.Catalog` (batching per sensor epoch,
association, track initiation / confirmation / deletion, one tracking session per track,
persistence per track; the logic and its documentation live there):

* ``hpgm/observations`` (raw, :mod:`hpgm_ros.nodes.raw_input`: more than ``max_message_bytes`` is
  refused as ``size`` before deserialising, malformed CDR as ``contract``, gaps in a sensor's
  publication sequence numbers counted as ``lost``; a stamp more than ``max_future_s`` ahead of the
  node's clock as ``future``): each observation is decoded, its site looked up in the ``sites`` table
  by position (an unknown site is refused as ``site``, as by the tracker), checked against that
  site's frame, the sigma range and the epoch window (:func:`hpgm_ros.nodes.validation.
  check_observation`), and queued in its (site, epoch) batch. The subscription never runs a filter.
* A worker thread processes every batch once it has waited ``batch_delay_s`` (wall s), earliest
  epoch first, then publishes.

Publishes (relative names): ``hpgm/tracks`` (TrackList: every live track, latched), per confirmed
track ``hpgm/tracks/t<uuid hex>/posterior`` (PosteriorSummary, latched) and
``hpgm/tracks/t<uuid hex>/mixture`` (GaussianMixture, latched), created at confirmation and
destroyed at deletion; ``/diagnostics`` (about 1 Hz): the catalog's counters and latencies (WARN
when births were refused in the last 10 batches, or observations lost), one status per live track
up to ``diagnostics_max_tracks`` (confirmed first), the others counted in one more status.

Cost: ``gaussian.*`` (the tracks' Gaussian mode, :mod:`hpgm_ros.tracking.gaussian_mode`; part of
``state_dir``'s fingerprint) and ``dask.*`` (each batch's per-track work on a Dask cluster,
:class:`hpgm_ros.commands.catalog_dask.DaskExecutor`: results are the serial run's, and this node
stays the one writer of its topics and state).

Seeds: ``seed`` K gives the tracks of ``experiment --scenario multi --seed K`` (the manager's
SeedSequence is the run's ``tracker`` stream, :func:`hpgm_ros.astro.random.stream_seed_sequences`).
"""
from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
from rclpy.node import Node

from hpgm_ros.astro.random import stream_seed_sequences
from hpgm_ros.filters.mixture import gaussian_entropy
from hpgm_ros.formats.sites import parse_site_table
from hpgm_ros.msg import (
    MessageError,
    TrackList,
    TrackSummary,
    carrier_type,
    decode_angles_observation,
    encode_mixture,
    encode_posterior_summary,
    encode_track_list,
)
from hpgm_ros.msg.convert import measurement_from_observation, mixture_msg_of, posterior_summary_of, site_of
from hpgm_ros.nodes.common import (
    DIAGNOSTICS_QOS,
    LATCHED_QOS,
    TOPIC_DIAGNOSTICS,
    TOPIC_OBSERVATIONS,
    ParamSpec,
    declare_parameters,
    diagnostic_array,
    diagnostic_status,
    epoch_unix_s,
    frame_model_from,
    observation_qos,
    run_node,
    steady_clock,
)
from hpgm_ros.nodes.filter_parameters import LEGACY_NAMES, filter_parameters, legacy_parameters
from hpgm_ros.nodes.foxglove import FOXGLOVE_PARAMETERS, FoxgloveLive
from hpgm_ros.nodes.raw_input import LossCounter, RawGuard, max_message_bytes_param
from hpgm_ros.nodes.tracker import PARAMETERS as TRACKER_PARAMETERS
from hpgm_ros.nodes.tracker import filter_config_from, session_config_from
from hpgm_ros.nodes.tracker.parameters import future_reference_of
from hpgm_ros.nodes.validation import check_observation, observation_reason
from hpgm_ros.tracking.association import AssociationConfig
from hpgm_ros.tracking.catalog import Catalog, CatalogConfig, match_site
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig
from hpgm_ros.tracking.tracks import TrackManagerConfig

__all__ = ["CatalogNode", "PARAMETERS", "TOPIC_TRACKS", "DEFAULT_SITES", "track_topic", "main", "gaussian_config_from",
           "executor_from"]

TOPIC_TRACKS = "hpgm/tracks"
#: The default site table: College Station and Teide (JSON).
DEFAULT_SITES = ('{"college_station": {"lat_deg": 30.618963, "lon_deg": -96.339214, "h_m": 103.8}, '
                 '"teide": {"lat_deg": 28.3, "lon_deg": -16.51, "h_m": 2390.0}}')

#: The filter settings a track's filter never uses: it fuses no characteristics and does not gate
#: (the association gates, ``gate_probability`` below).
_FIXED_FILTER = {"filter.fuse": [], "filter.fuse_order": "after", "filter.gate_probability": 0.0}
_FROM_TRACKER = (*(s.name for s in filter_parameters() if s.name not in _FIXED_FILTER),
                 *(s.name for s in legacy_parameters() if f"filter.{s.name}" not in _FIXED_FILTER), "seed", "epoch_utc",
                 "moon_plane_tilt_deg", "observation_depth", "sigma_min_arcsec", "sigma_max_arcsec", "epoch_window_s",
                 "site_tolerance_deg", "custody_loss_streak", "duplicate_tolerance_s", "max_gap_s", "eci_frame_id",
                 "state_on_mismatch", "max_future_s", "future_reference")
_T = {s.name: s for s in TRACKER_PARAMETERS}
_M, _A, _G = TrackManagerConfig(), AssociationConfig(), GaussianModeConfig()
#: the catalog's own defaults of tracker parameters (the multi-object acceptance, docs/CATALOG.md)
_CATALOG_DEFAULTS = {
    "filter.prior_velocity_km_s": (3.0, " Catalog default 3 km/s: cislunar objects move < 2.5 km/s in ECI; wider and a "
                                 "one-observation track cannot claim its second observation."),
}
#: the same defaults under the earlier releases' names (a legacy name is taken when it differs from
#: the default it is declared with, so it must be declared with the catalog's)
_CATALOG_DEFAULTS.update({old: _CATALOG_DEFAULTS[f"filter.{paths[0]}"] for old, paths in LEGACY_NAMES.items()
                          if f"filter.{paths[0]}" in _CATALOG_DEFAULTS})
PARAMETERS = [
    *(dataclasses.replace(_T[n], default=_CATALOG_DEFAULTS[n][0], description=_T[n].description
                          + _CATALOG_DEFAULTS[n][1]) if n in _CATALOG_DEFAULTS else _T[n] for n in _FROM_TRACKER),
    ParamSpec("sites", DEFAULT_SITES, "Site table (JSON or YAML): name -> {lat_deg, lon_deg, h_m[, frame_id]} "
              "(WGS-84 deg, deg, m; frame_id default <name>_enu). An observation from a site not in it is refused "
              "(site).", read_only=True),
    *FOXGLOVE_PARAMETERS,   # live Foxglove scene (nodes/foxglove.py): every site, each confirmed track
    ParamSpec("enu_site", "", "Site whose ENU axes the tracks' sigmas use (default: the table's first).",
              read_only=True),
    ParamSpec("batch_delay_s", 0.5, "Wall seconds a batch waits for the rest of its sensor epoch before it is "
              "associated.", 0.0, 3600.0, safety=True),
    ParamSpec("max_births_per_batch", _M.max_births_per_batch, "New tracks one batch (one site's sensor epoch) may "
              "start at most; its other unassociated observations are refused births (counted, WARN).", 0, 100000, True),
    ParamSpec("max_tentative_tracks", _M.max_tentative_tracks, "Live tentative tracks at most; an observation that "
              "would start one more is a refused birth (counted, WARN). Bounds the tentative tracks' files in "
              "state_dir too.", 0, 100000, True),
    ParamSpec("pending_births", _M.pending_births, "Refused births kept at most, oldest dropped first (counted): "
              "the next batches start tracks from them, oldest first, each new track then taking its later "
              "queued detections before the batch at hand. 0: refused births are dropped.", 0, 10_000_000, True),
    ParamSpec("pending_births_age_s", _M.pending_births_age_s, "A refused birth older than this (s of sensor "
              "epochs) is dropped from the pending-births queue (counted).", 0.0, 86400.0, True),
    ParamSpec("audit_probability", _M.audit_probability, "Confirmed tracks are audited at 6 and 12 "
              "detections: a detection whose residual against the track's own posterior has a chi-square(2) "
              "tail probability below this is another object's; a minority of such detections is released and "
              "the track rebuilt from the rest.", 1e-300, 0.5, True),
    ParamSpec("duplicate_probability", _M.duplicate_probability, "An audited confirmed track whose state agrees "
              "with another confirmed track's within the chi-square(6) quantile of 1 - this is a duplicate: the "
              "one holding fewer detections is deleted. 0: off.", 0.0, 0.5, True),
    ParamSpec("diagnostics_max_tracks", 32, "Tracks with a status of their own on /diagnostics at most (confirmed "
              "first); the others are counted in one status.", 0, 100000, True),
    max_message_bytes_param(),
    ParamSpec("batch_tolerance_s", 1e-3, "Epochs of one site this close are one batch, s.", 0.0, 3600.0, True),
    ParamSpec("predict_particles", 1000, "Particles per track propagated for its predicted measurement density.",
              50, 10_000_000, True),
    ParamSpec("confirm_m", _M.confirm_m, "Confirm after M hits of the last N opportunities ...", 1, 1000, True),
    ParamSpec("confirm_n", _M.confirm_n, "... (N) and a track score of confirm_score.", 1, 1000, True),
    ParamSpec("confirm_score", _M.confirm_score, "Track score (nats) a tentative track needs to be confirmed.",
              -1e9, 1e9, True),
    ParamSpec("max_tentative", _M.max_tentative, "Opportunities after which an unconfirmed track is deleted.",
              1, 1000, True),
    ParamSpec("max_misses", _M.max_misses, "Consecutive missed opportunities that delete a confirmed track.",
              1, 1000, True),
    ParamSpec("new_site_inflation", _M.new_site_inflation, "The association multiplies a track's predicted measurement "
              "spread by this at its opportunities from a site it has not been seen from yet (1 = off).",
              1.0, 1e6, True),
    ParamSpec("min_elevation_deg", _M.min_elevation_deg, "A track is expected in a batch when its predicted "
              "elevation from the batch's site is above this, deg.", -90.0, 89.9, True),
    ParamSpec("gate_probability", _A.gate_probability, "Association gate: chi-square(2) probability of a "
              "(track, observation) pair (0.9999 -> d2 <= 18.4).", 1e-6, 0.999999999, True),
    ParamSpec("detection_probability", _A.detection_probability, "P_D of an expected track.", 1e-6, 0.999999, True),
    ParamSpec("birth_density", _A.birth_density, "Density of observations of new objects, per rad^2 of (az, el).",
              1e-12, 1e12, True),
    ParamSpec("clutter_density", 0.0, "False detections per rad^2 of (az, el) the association assumes.",
              0.0, 1e12, True),
    ParamSpec("gaussian.enabled", _G.enabled, "Gaussian mode: a confirmed track whose refined posterior is one "
              "adequate Gaussian (monitor ok) runs a UKF update instead of its particles (docs/CATALOG.md, \"Gaussian "
              "mode\"). The gaussian.* settings are part of state_dir's fingerprint.", read_only=True),
    ParamSpec("gaussian.enter_after", _G.enter_after, "Consecutive adequate one-Gaussian updates (refined, monitor "
              "ok) before a confirmed track enters Gaussian mode.", 1, 1000, read_only=True),
    ParamSpec("gaussian.gate_probability", _G.gate_probability, "Innovation test of a Gaussian-mode update: d2 above "
              "this chi-square(2) quantile (0.9999 -> 18.4) sends the track back to particles for that observation.",
              1e-6, 0.999999999, read_only=True),
    ParamSpec("gaussian.particles", _G.particles, "Draws of the Gaussian kept in a Gaussian-mode track's state (for "
              "the record and the monitor's widening; the association predicts from the Gaussian).", 50, 10_000_000,
              read_only=True),
    ParamSpec("dask.jobs", 0, "Each batch's per-track work on a local Dask cluster of this many single-threaded "
              "processes (loopback, mutual TLS); each track's filter and estimate stay on one worker. 0 = in this "
              "process. Results are the serial run's; this node stays the one writer of topics and state_dir.",
              0, 4096, read_only=True),
    ParamSpec("dask.scheduler", "", "A running Dask scheduler (tls://HOST:PORT) instead of the local cluster; needs "
              "dask.tls_ca and dask.tls_cert (plain tcp:// is refused).", read_only=True),
    ParamSpec("dask.tls_ca", "", "CA certificate (PEM file) of the dask.scheduler's cluster.", read_only=True),
    ParamSpec("dask.tls_cert", "", "This node's client certificate (PEM file) for dask.scheduler.", read_only=True),
    ParamSpec("dask.tls_key", "", "This node's private key (PEM file; empty: in dask.tls_cert).", read_only=True),
    ParamSpec("state_dir", "", "Directory of the catalog's state (catalog.json, catalog.journal, one session's "
              "files per track under tracks/); resumed at start; empty = no persistence.", read_only=True),
]


def gaussian_config_from(p) -> GaussianModeConfig:
    """The tracks' :class:`GaussianModeConfig` from the ``gaussian.*`` parameters."""
    return GaussianModeConfig(enabled=bool(p["gaussian.enabled"]), enter_after=int(p["gaussian.enter_after"]),
                              gate_probability=float(p["gaussian.gate_probability"]),
                              particles=int(p["gaussian.particles"]))


def executor_from(p):
    """The catalog's executor from the ``dask.*`` parameters: None (in this process), a local
    cluster of ``dask.jobs`` processes, or ``dask.scheduler`` over TLS
    (:class:`hpgm_ros.commands.catalog_dask.DaskExecutor`)."""
    jobs, scheduler = int(p["dask.jobs"]), str(p["dask.scheduler"])
    if not jobs and not scheduler:
        return None
    from types import SimpleNamespace

    from hpgm_ros.commands.catalog_dask import DaskExecutor
    from hpgm_ros.commands.runner import security_from_args

    security = security_from_args(SimpleNamespace(tls_ca=p["dask.tls_ca"] or None, tls_cert=p["dask.tls_cert"] or None,
                                                  tls_key=p["dask.tls_key"] or None))
    return DaskExecutor(jobs or 1, scheduler or None, security=security, insecure=False)


def track_topic(track_id: str, leaf: str) -> str:
    """``hpgm/tracks/t<32 hex digits>/<leaf>``: a valid ROS name for a track (no '-', no leading digit)."""
    return f"{TOPIC_TRACKS}/t{track_id.replace('-', '')}/{leaf}"


class CatalogNode(Node):
    """The catalog (module docstring). ``catalog``: the :class:`Catalog`; ``published``: count of
    TrackList messages sent."""

    def __init__(self, node_name: str = "catalog", **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.params = declare_parameters(self, PARAMETERS)
        if p["sigma_min_arcsec"] > p["sigma_max_arcsec"]:
            raise ValueError("sigma_min_arcsec > sigma_max_arcsec: every observation would be refused")
        self.sites, self.site_frames = parse_site_table(p["sites"])
        self.enu_site = p["enu_site"] or next(iter(self.sites))
        if self.enu_site not in self.sites:
            raise ValueError(f"enu_site {self.enu_site!r} is not in the site table {sorted(self.sites)}")
        self.model = frame_model_from(p)
        self._epoch_unix = epoch_unix_s(self.model)
        self.eci_frame = p["eci_frame_id"]
        # the association gates; the catalog's own prior box is the default the legacy names are checked against
        fc = filter_config_from({**p, **_FIXED_FILTER},
                                {n: v for n, (v, _) in _CATALOG_DEFAULTS.items() if n.startswith("filter.")})
        mcfg = TrackManagerConfig(
            confirm_m=p["confirm_m"], confirm_n=p["confirm_n"], confirm_score=p["confirm_score"],
            max_tentative=p["max_tentative"], max_misses=p["max_misses"], min_elevation_deg=p["min_elevation_deg"],
            new_site_inflation=p["new_site_inflation"], max_births_per_batch=p["max_births_per_batch"],
            max_tentative_tracks=p["max_tentative_tracks"], pending_births=p["pending_births"],
            pending_births_age_s=p["pending_births_age_s"], audit_probability=p["audit_probability"],
            duplicate_probability=p["duplicate_probability"],
            association=AssociationConfig(gate_probability=p["gate_probability"],
                                          detection_probability=p["detection_probability"],
                                          birth_density=p["birth_density"]))
        scfg = session_config_from(dict(p, reset_on_time_jump_s=0.0, metrics_samples=100))
        ccfg = CatalogConfig(manager=mcfg, session=scfg, predict_particles=p["predict_particles"],
                             batch_tolerance_s=p["batch_tolerance_s"], clutter_density=p["clutter_density"],
                             site_tolerance_deg=p["site_tolerance_deg"], gaussian=gaussian_config_from(p))
        tracker_ss = stream_seed_sequences(int(p["seed"]))["tracker"]   # as run_multi_experiment
        self.future_reference = future_reference_of(dict(p, use_sim_time=self.get_parameter("use_sim_time").value),
                                                    self._epoch_unix, time.time())
        self.dask_executor = executor_from(p)
        try:
            self.catalog = Catalog(fc, self.model, self.sites, config=ccfg, seed=tracker_ss,
                                   state_dir=p["state_dir"] or None, on_mismatch=p["state_on_mismatch"],
                                   log=self.get_logger(),
                                   clock=self._clock_unix_s if self.future_reference == "clock" else None,
                                   executor=self.dask_executor)
        except BaseException:
            if self.dask_executor is not None:
                self.dask_executor.close()
            raise
        self.foxglove = FoxgloveLive.from_params(p, self.model, self.sites, self._epoch_unix, self.eci_frame,
                                                 self.get_logger(), name="hpgm_ros catalog")
        self._lock = threading.Condition()
        self._stop = False
        self.published = 0
        self._track_pubs: dict[str, tuple] = {}
        self._published_at: dict[str, float] = {}   # track id -> epoch (s) of its last published estimate
        self.pub_tracks = self.create_publisher(carrier_type("TrackList"), TOPIC_TRACKS, LATCHED_QOS)
        from diagnostic_msgs.msg import DiagnosticArray

        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, DIAGNOSTICS_QOS)
        # raw, as the tracker's: a byte limit before deserialising, malformed CDR and DDS losses counted
        self.losses = LossCounter(self._log_loss)
        obs_type = carrier_type("AnglesObservation")
        self._obs_guard = RawGuard(obs_type, p["max_message_bytes"], self._on_observation, self.catalog.refuse,
                                   "observation")
        self.sub_obs = self.create_subscription(obs_type, TOPIC_OBSERVATIONS, self._obs_guard,
                                                observation_qos(p["observation_depth"]), raw=True)
        self.catalog.on_tracks_updated = self._publish  # confirmed tracks out before the births run
        self._diag_timer = self.create_timer(1.0, self.publish_diagnostics, clock=steady_clock())
        if self.catalog.resumed_from:
            self._publish()
        self._worker = threading.Thread(target=self._work, name=f"{node_name}-catalog", daemon=True)
        self._worker.start()
        self.get_logger().info(f"catalog: {fc.method} with {fc.n_particles} particles per track, sites "
                               f"{', '.join(self.sites)}; {len(self.catalog.manager.live())} track(s) at start")

    # ---------------------------------------------------------------------- input
    def _clock_unix_s(self) -> float | None:
        ns = self.get_clock().now().nanoseconds
        return ns * 1e-9 if ns > 0 else None

    def _log_loss(self, sensor_id: str, n: int) -> None:
        self.get_logger().warning(f"{n} observation(s) of {sensor_id!r} lost before reaching the catalog "
                                  "(DDS history full: raise observation_depth)", throttle_duration_sec=10.0)

    def _on_observation(self, msg, seq: int | None = None) -> None:
        try:
            ob = decode_angles_observation(msg)
        except MessageError as exc:
            self.catalog.refuse(observation_reason(exc), str(exc))
            return
        self.losses.count(ob.sensor_id, seq)
        p = self.params
        name = match_site(self.sites, site_of(ob), p["site_tolerance_deg"])
        if name is None:
            self.catalog.refuse("site", f"site ({ob.site_lat_deg}, {ob.site_lon_deg}, {ob.site_height_m} m) is not "
                                        f"in the site table {sorted(self.sites)}")
            return
        bad = check_observation(ob, site_frame=self.site_frames[name], site=self.sites[name],
                                site_tolerance_deg=p["site_tolerance_deg"], sigma_min_arcsec=p["sigma_min_arcsec"],
                                sigma_max_arcsec=p["sigma_max_arcsec"], epoch_unix_s=self._epoch_unix,
                                epoch_window_s=p["epoch_window_s"])
        if bad is not None:
            self.catalog.refuse(bad[0], bad[1])
            return
        self.catalog.submit(measurement_from_observation(ob, self._epoch_unix), ob.stamp)
        with self._lock:
            self._lock.notify_all()

    # ---------------------------------------------------------------------- worker
    def _work(self) -> None:
        cat = self.catalog
        while True:
            with self._lock:
                while not self._stop:
                    wait = cat.next_ready(time.monotonic(), self.params["batch_delay_s"])
                    if wait is not None and wait <= 0:
                        break
                    self._lock.wait(0.5 if wait is None else min(wait, 0.5))
                if self._stop:
                    return
            try:
                done = cat.process_ready(time.monotonic(), self.params["batch_delay_s"])
            except Exception as exc:  # keep the node alive; the batch's observations stay journaled
                self.get_logger().error(f"batch failed: {type(exc).__name__}: {exc}")
                continue
            if done and self.context.ok():
                self._publish()

    # ---------------------------------------------------------------------- publishing
    def track_list(self) -> TrackList:
        """The TrackList of the live tracks now."""
        frame = self.site_frames[self.enu_site]
        out = []
        for s in self.catalog.summaries(self.enu_site):
            out.append(TrackSummary(
                track_id=s.id, status=s.status, epoch_s=s.epoch_unix_s, last_update_s=s.last_update_unix_s,
                n_associated=s.n_associated, update_index=s.n_updates, score=s.score, stage=s.stage.replace("-", "_"),
                mean_position_km=s.mean_position_km, mean_velocity_km_s=s.mean_velocity_km_s, enu_frame_id=frame,
                sigma_position_enu_km=s.sigma_position_km, sigma_velocity_enu_m_s=s.sigma_velocity_m_s))
        last = self.catalog.last_processed_t_s
        stamp = self._epoch_unix + (last if last is not None else 0.0)
        return TrackList(stamp=stamp, frame_id=self.eci_frame, tracks=tuple(out))

    def _publish(self) -> None:
        tl = self.track_list()
        site = self.sites[self.enu_site]
        confirmed = {t.id: t for t in self.catalog.manager.live("confirmed")}
        for tid in [t for t in self._track_pubs if t not in confirmed]:
            for pub in self._track_pubs.pop(tid):
                self.destroy_publisher(pub)
            last = self._published_at.pop(tid, None)
            if self.foxglove is not None and last is not None:   # its ellipsoids leave the scene too
                self.foxglove.forget(f"track/{tid[:8]}/", self._epoch_unix + last)
        for tid, tr in confirmed.items():
            st = tr.estimator.state
            if st.mixture is None:
                continue
            if tid not in self._track_pubs:
                self._track_pubs[tid] = (
                    self.create_publisher(carrier_type("PosteriorSummary"), track_topic(tid, "posterior"), LATCHED_QOS),
                    self.create_publisher(carrier_type("GaussianMixture"), track_topic(tid, "mixture"), LATCHED_QOS))
            if self._published_at.get(tid) == st.t_s:
                continue   # nothing new for this track
            stamp = self._epoch_unix + st.t_s
            cov = st.mixture.moment_match()[1]
            # entropy: of the moment-matched Gaussian (closed form, an upper bound of the mixture's)
            summary = posterior_summary_of(st.mixture, st.t_s, stamp, frame_id=self.eci_frame,
                                           stage=self.catalog.filter_config.stage_for(max(st.n_updates, 1)),
                                           update_index=st.n_updates, entropy=float(gaussian_entropy(cov)), site=site,
                                           model=self.model, enu_frame_id=self.site_frames[self.enu_site])
            pub_p, pub_m = self._track_pubs[tid]
            pub_m.publish(encode_mixture(mixture_msg_of(st.mixture, stamp, self.eci_frame)))
            pub_p.publish(encode_posterior_summary(summary))
            self._published_at[tid] = st.t_s
            if self.foxglove is not None:
                self.foxglove.show(st, stamp, f"track {tid[:8]}", prefix=f"track/{tid[:8]}/", particles=False)
        self.pub_tracks.publish(encode_track_list(tl))
        self.published += 1

    # ---------------------------------------------------------------------- diagnostics
    def publish_diagnostics(self) -> None:
        self.pub_diag.publish(diagnostic_array(self, self.diagnostic_statuses()))

    def diagnostic_statuses(self) -> list:
        """The ``/diagnostics`` statuses: ``catalog``, then one per live track up to
        ``diagnostics_max_tracks`` (confirmed first, then tentative, creation order), then, when
        tracks were left out, ``tracks not listed`` with their counts by status."""
        name = self.get_fully_qualified_name()
        s = self.catalog.status()
        refused = {f"refused_{k}": v for k, v in sorted(s["refused"].items())}
        lost = self.losses.n_lost
        msg = (f"{s['n_confirmed']} confirmed, {s['n_tentative']} tentative track(s); "
               f"{s['pending_observations']} observation(s) pending")
        level = "OK"
        if s["births_refused_recent"] or lost:
            level = "WARN"
            msg += (f"; {s['births_refused']} birth(s) refused ({s['births_refused_rate']} over max_births_per_batch, "
                    f"{s['births_refused_cap']} over max_tentative_tracks; {s['births_pending']} pending, "
                    f"{s['births_dropped_age'] + s['births_dropped_full']} dropped from the pending queue), {lost} "
                    "observation(s) lost in DDS")
        if s["workers_lost"]:   # the cluster is smaller for the rest of the run; say what became of the tracks
            level = "WARN"
            msg += (f"; {s['workers_lost']} Dask worker(s) lost ({s['workers']} left), tracks rebuilt: "
                    f"{s['tracks_rebuilt_full']} from their full estimate, {s['tracks_rebuilt_mixture']} from their "
                    f"last mixture only (approximate)" + (f", {s['tracks_not_rebuilt']} not rebuilt"
                                                          if s["tracks_not_rebuilt"] else ""))
        if s["persist_error"]:
            level = "ERROR"
        statuses = [diagnostic_status(name, "catalog", level, msg,
                                      {"n_received": s["n_received"], "n_refused": s["n_refused"],
                                       "n_duplicates": s["n_duplicates"], **refused, "last_refusal": s["last_refusal"],
                                       "lost": lost, "pending_batches": s["pending_batches"],
                                       "n_batches": s["n_batches"], "n_confirmed": s["n_confirmed"],
                                       "n_tentative": s["n_tentative"], "n_deleted": s["n_deleted"],
                                       "births": s["births"], "births_refused": s["births_refused"],
                                       "births_refused_rate": s["births_refused_rate"],
                                       "births_refused_cap": s["births_refused_cap"],
                                       "births_refused_last_batch": s["births_refused_last_batch"],
                                       "births_pending": s["births_pending"],
                                       "births_from_queue": s["births_from_queue"],
                                       "late_detections": s["late_detections"],
                                       "births_dropped_age": s["births_dropped_age"],
                                       "births_dropped_full": s["births_dropped_full"],
                                       "tracks_split": s["tracks_split"], "duplicates_deleted": s["duplicates_deleted"],
                                       "alarms_explained": s["alarms_explained"],
                                       "latency_mean_s": s["latency_mean_s"], "latency_max_s": s["latency_max_s"],
                                       "confirmed_latency_max_s": s["confirmed_latency_max_s"],
                                       "state_dir": self.params["state_dir"], "persist_error": s["persist_error"],
                                       "workers": s["workers"], "workers_lost": s["workers_lost"],
                                       "tracks_rebuilt_full": s["tracks_rebuilt_full"],
                                       "tracks_rebuilt_mixture": s["tracks_rebuilt_mixture"],
                                       "last_worker_loss": s["last_worker_loss"]})]
        summaries = self.catalog.summaries(self.enu_site)
        summaries = [t for t in summaries if t.status == "confirmed"] + [t for t in summaries if t.status != "confirmed"]
        cap = self.params["diagnostics_max_tracks"]
        for t in summaries[:cap]:
            tr = self.catalog.manager.get(t.id)
            ss = tr.estimator.session.status()
            mon = ss.monitor.status if ss.monitor is not None else "ok"  # the track session's model monitor
            lvl = "OK" if t.status == "confirmed" and mon == "ok" else "WARN"
            statuses.append(diagnostic_status(
                name, f"track {t.id}", lvl, f"{t.status}, {t.n_associated} observation(s), {t.stage}"
                + ("" if mon == "ok" else f"; model monitor: {mon} (p = {ss.monitor.p_value:.3g})"),
                {"status": t.status, "model_status": mon, "n_associated": t.n_associated, "n_updates": t.n_updates,
                 "score": t.score,
                 "consecutive_misses": tr.consecutive_misses, "sigma_position_enu_km": list(np.round(t.sigma_position_km, 3)),
                 "n_rejected": ss.n_rejected, "n_duplicates": ss.n_duplicates, "custody_resets": ss.custody.resets,
                 "state_file": ss.state_file or "", "last_save_bytes": (ss.last_save or {}).get("bytes", 0),
                 "persist_error": ss.persist_error}, hardware_id=t.id))
        rest = summaries[cap:]
        if rest:
            n_conf = sum(1 for t in rest if t.status == "confirmed")
            statuses.append(diagnostic_status(
                name, "tracks not listed", "WARN" if n_conf else "OK",
                f"{len(rest)} more live track(s) ({n_conf} confirmed, {len(rest) - n_conf} tentative) beyond "
                f"diagnostics_max_tracks = {cap}", {"confirmed": n_conf, "tentative": len(rest) - n_conf,
                                                    "diagnostics_max_tracks": cap}))
        return statuses

    # ---------------------------------------------------------------------- shutdown
    def close(self) -> None:
        """Stop the worker (waits for a running batch), then close the catalog."""
        if not hasattr(self, "_worker"):
            if hasattr(self, "catalog"):
                self.catalog.close()
            if getattr(self, "dask_executor", None) is not None:
                self.dask_executor.close()
                self.dask_executor = None
            return
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        if self._worker.is_alive():
            self._worker.join(timeout=120.0)
        self.catalog.close()
        if getattr(self, "dask_executor", None) is not None:
            self.dask_executor.close()
            self.dask_executor = None
        if getattr(self, "foxglove", None) is not None:
            self.foxglove.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(argv=None) -> int:
    """``ros2 run hpgm_ros catalog [--ros-args ...]``."""
    return run_node(CatalogNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
