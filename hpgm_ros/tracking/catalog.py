"""A catalog of many objects seen from several sites: batching, association, tracks, persistence.

:class:`Catalog` is what the ``catalog`` node runs (transport-free, like
:class:`~hpgm_ros.tracking.session.TrackingSession` for the ``tracker`` node):

* **Sites.** A site table (name -> geodetic :class:`~hpgm_ros.astro.frames.Site`; the node reads
  it with :func:`hpgm_ros.formats.sites.parse_site_table`); an observation names its site by position and is refused (reason
  ``site``) unless it matches a table entry within ``site_tolerance_deg``.
* **Batches.** :meth:`Catalog.submit` puts an accepted observation in the pending batch of its
  (site, sensor epoch): observations of one site whose epochs lie within ``batch_tolerance_s``
  are one batch.  :meth:`Catalog.process_ready` hands every batch that has waited
  ``batch_delay_s`` (wall clock, so all detections of a frame arrive first) to the
  :class:`~hpgm_ros.tracking.tracks.TrackManager`, earliest epoch first; :meth:`Catalog.flush`
  hands over all of them (offline).  A batch older than the last processed one is refused
  (``old``): every track's session has moved past it.
* **Tracks.** The manager associates (GNN over the mixtures' predicted measurement densities),
  starts tentative tracks from the uniform prior, confirms (M of N + track score) and deletes;
  every track's estimator is a :class:`~hpgm_ros.tracking.tracks.SessionTrack`: one tracking
  session per track, the loop the single-target tracker runs.
* **Floods.** Births are capped per batch and in total (``TrackManagerConfig.max_births_per_batch``,
  ``max_tentative_tracks``; the refused ones counted in :meth:`Catalog.status` and kept in the
  bounded pending-births queue for the next batches' births, ``pending_births``), so the files of
  tentative tracks under ``state_dir`` are bounded too (~100 kB each); confirmed tracks are updated
  before the births and ``on_tracks_updated`` (if set) is called then (``confirmed_latency_s``); a
  stamp more than ``session.max_future_s`` ahead of ``clock`` is refused as ``future``.
* **Persistence** under ``state_dir`` (None: in memory only)::

      state_dir/catalog.json        manager bookkeeping after every batch (atomic write; with the
                                    pending-births queue)
      state_dir/catalog.journal     accepted observations not yet in a processed batch
      state_dir/catalog.lock        one process per state_dir (flock)
      state_dir/tracks/<uuid>/state the track's session files (snapshot, .prev, .journal, .lock)

  Order per batch: every track's session journals and snapshots its own update; then
  ``catalog.json`` is written; then the batch's observations leave ``catalog.journal``.  After
  a crash the catalog reloads ``catalog.json``, every live track's session resumes from its
  snapshot (replaying its own journal), and the observations of batches not yet in
  ``catalog.json`` are batched again from ``catalog.journal``; a track whose session already
  fused one of them recognises it (duplicate: never fused twice, counted as a miss).  A deleted
  track's directory is removed.

Randomness: one ``SeedSequence`` (``seed``) for the manager (UUIDs and every track's streams);
its position (the id generator's state, the number of tracks spawned, every track's prediction
generator; the filter generators are in the tracks' snapshots) is in ``catalog.json``, so a
resumed catalog draws what an uninterrupted one would.

Pure numpy/scipy (no rclpy): logging to any ``debug/info/warning/error`` object.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
import shutil
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from hpgm_ros.astro.frames import FrameModel, Site
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig, GaussianModeFilter
from hpgm_ros.tracking.persistence import (
    JournalEntry,
    ObservationJournal,
    PersistenceError,
    acquire_lock,
    atomic_write,
    canonical,
    config_fingerprint,
    fingerprint_mismatch,
)
from hpgm_ros.tracking.session import Receipt, SessionConfig
from hpgm_ros.tracking.store import FileStore
from hpgm_ros.tracking.tracks import BatchReport, SessionTrack, Track, TrackManager, TrackManagerConfig

__all__ = ["CatalogConfig", "Batch", "BatchResult", "TrackSummary", "Catalog", "match_site",
           "CATALOG_FORMAT", "catalog_fingerprint"]

CATALOG_FORMAT = 1


def catalog_fingerprint(filter_config: FilterConfig, sensor, gaussian: GaussianModeConfig) -> str:
    """The catalog's configuration fingerprint (``catalog.json``, ``catalog.journal``): the filters'
    (:func:`~hpgm_ros.tracking.persistence.config_fingerprint`) and every Gaussian-mode setting (a
    Gaussian-mode estimate is only recognised as one with the ``particles`` it was written with,
    and the mode's entry and exit rules shape every saved track). Same layout prefix."""
    base = config_fingerprint(filter_config, sensor)
    g = json.dumps(canonical(dataclasses.asdict(gaussian)), sort_keys=True, separators=(",", ":"))
    prefix = base.split(":", 1)[0]
    return f"{prefix}:" + hashlib.sha256(f"{base}|gaussian:{g}".encode()).hexdigest()


def match_site(sites: dict[str, Site], site: Site | None, tolerance_deg: float) -> str | None:
    """The name of the table entry within ``tolerance_deg`` in lat and lon (and 1 m in height, at
    least ``tolerance_deg`` of ~111 km per deg) of ``site``; None if none."""
    if site is None:
        return None
    tol_m = max(1.0, tolerance_deg * 1.11e5)
    for name, s in sites.items():
        dlon = (site.lon_deg - s.lon_deg + 180.0) % 360.0 - 180.0
        if abs(site.lat_deg - s.lat_deg) <= tolerance_deg and abs(dlon) <= tolerance_deg \
                and abs(site.h_m - s.h_m) <= tol_m:
            return name
    return None


@dataclass(frozen=True)
class CatalogConfig:
    """The catalog's policies beside the filter's (docs/NODES.md, ``catalog``).

    ``manager``: confirmation, deletion and association; ``session``: every track's session
    policies; ``predict_particles``: particles propagated per track for its predicted
    measurement density; ``batch_tolerance_s``: epochs of one site this close are one batch, s;
    ``clutter_density``: false detections per rad^2 of (az, el) the association assumes;
    ``site_tolerance_deg``: largest lat/lon difference from a table entry, deg;
    ``gaussian``: every track's Gaussian mode (:mod:`hpgm_ros.tracking.gaussian_mode`; on by
    default: a confirmed track whose refined posterior is one adequate Gaussian runs a UKF
    update instead of its particles, docs/CATALOG.md "Gaussian mode").
    """

    manager: TrackManagerConfig = field(default_factory=TrackManagerConfig)
    session: SessionConfig = field(default_factory=SessionConfig)
    predict_particles: int = 1000
    batch_tolerance_s: float = 1e-3
    clutter_density: float = 0.0
    site_tolerance_deg: float = 1e-6
    gaussian: GaussianModeConfig = field(default_factory=GaussianModeConfig)

    def __post_init__(self) -> None:
        if not self.batch_tolerance_s >= 0.0 or not self.clutter_density >= 0.0 or not self.site_tolerance_deg >= 0:
            raise ValueError("batch_tolerance_s, clutter_density and site_tolerance_deg must be >= 0")


@dataclass
class Batch:
    """Pending observations of one site at one sensor epoch (``t_s``: s from the frame epoch)."""

    site_name: str
    t_s: float
    stamp_unix_s: float
    arrived_monotonic: float
    entries: list = field(default_factory=list)   # JournalEntry


@dataclass(frozen=True)
class BatchResult:
    """One processed batch: the manager's report and the wall time it took (s)."""

    site_name: str
    stamp_unix_s: float
    report: BatchReport
    runtime_s: float
    latency_s: float      # from the batch's first arrival to the end of its processing, wall s
    confirmed_latency_s: float = math.nan  # from its first arrival until the confirmed tracks were updated, wall s


@dataclass(frozen=True)
class TrackSummary:
    """What the ``tracks`` topic says of one live track (ECI km, km/s; sigmas along the named
    site's ENU axes, km and m/s; ``epoch_unix_s``: UTC of the estimate, NaN without one)."""

    id: str
    status: str
    epoch_unix_s: float
    last_update_unix_s: float
    n_associated: int
    n_updates: int
    score: float
    stage: str
    mean_position_km: np.ndarray
    mean_velocity_km_s: np.ndarray
    sigma_position_km: np.ndarray
    sigma_velocity_m_s: np.ndarray
    covariance: np.ndarray | None
    mixture: object | None
    #: the track session's model-adequacy monitor (``TrackingSession.monitor_status``: ``status``,
    #: ``statistic``, ``p_value``, alarm counts); None for an estimator without a session
    monitor: dict | None = None


class Catalog:
    """Many tracks over many sites (module docstring).

    Parameters
    ----------
    filter_config : every track's filter (the multi-target run turns the filter's own gate off:
        the association gates).
    model : the frame model (epoch: t = 0; UTC).
    sites : site table, name -> Site (the first is every track filter's default site).
    config : :class:`CatalogConfig`.
    seed : SeedSequence or int of the run.
    state_dir : persistence directory, or None.
    on_mismatch : a state_dir of another configuration: "refuse" (PersistenceError) or "fresh"
        (moved aside).
    log : logger (default the ``hpgm_ros.catalog`` logging logger).
    sigma_rad : the sensors' default noise sigma, rad (only the filters' fingerprint uses it).
    executor : computes each batch's per-track predictions and updates elsewhere (a Dask cluster:
        :class:`hpgm_ros.commands.catalog_dask.DaskExecutor`; :mod:`hpgm_ros.tracking.parallel`);
        None: in this process.  Results are those of the serial run; this object stays the one
        writer of the catalog's state and files.
    """

    def __init__(self, filter_config: FilterConfig, model: FrameModel, sites: dict[str, Site], *,
                 config: CatalogConfig = CatalogConfig(), seed: np.random.SeedSequence | int = 0,
                 state_dir: str | None = None, on_mismatch: str = "refuse", log=None, sigma_rad=None,
                 clock=None, executor=None):
        if not sites:
            raise ValueError("the catalog needs at least one site")
        if on_mismatch not in ("refuse", "fresh"):
            raise ValueError(f"on_mismatch must be 'refuse' or 'fresh', got {on_mismatch!r}")
        self.filter_config = filter_config
        self.model = model
        self.sites = dict(sites)
        self.config = config
        self.log = log if log is not None else logging.getLogger("hpgm_ros.catalog")
        self.clock = clock  # () -> Unix s or None: the receiving clock of the future check (None: none)
        #: called from the worker once a batch's confirmed tracks are updated (before tentative ones and births)
        self.on_tracks_updated = None
        self._refusals_logged: dict[str, float] = {}
        first = next(iter(self.sites.values()))
        self.sensor = AzElModel(first, model) if sigma_rad is None else AzElModel(first, model, sigma_rad=sigma_rad)
        self.epoch_unix_s = float(model.epoch_utc.timestamp())
        self.seed = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
        self.fingerprint = catalog_fingerprint(filter_config, self.sensor, config.gaussian)
        self.lock = threading.Condition()
        self._work_lock = threading.Lock()          # one batch at a time
        self.pending: list[Batch] = []
        self.last_processed_t_s: float | None = None
        self.results: list[BatchResult] = []        # recent processed batches (bounded)
        self.n_received = self.n_refused = self.n_duplicates = 0
        self.refused: dict[str, int] = {}
        self.last_refusal = ""
        self.state_dir = None if state_dir is None else os.path.abspath(os.path.expanduser(state_dir))
        self.on_mismatch = on_mismatch
        self._lock_file = None
        self.resumed_from: dict | None = None
        self.persist_error = ""
        self.manager = TrackManager(self._factory, config.manager, self.seed, executor=executor)
        if executor is not None and self.state_dir is not None and hasattr(executor, "full_states"):
            executor.full_states = True   # every update's snapshot reads the whole estimate: bring it back with it
        jpath = None if self.state_dir is None else os.path.join(self.state_dir, "catalog.journal")
        self.journal = ObservationJournal(jpath, self.fingerprint)
        if self.state_dir is not None:
            self._resume()
        else:
            self.journal.open()

    # ------------------------------------------------------------------ tracks
    def _track_dir(self, track_id: str) -> str | None:
        return None if self.state_dir is None else os.path.join(self.state_dir, "tracks", track_id)

    def _factory(self, track_id: str, ss: np.random.SeedSequence) -> SessionTrack:
        d = self._track_dir(track_id)
        store = None if d is None else FileStore(os.path.join(d, "state"), self.on_mismatch)
        on_close = None if d is None else (lambda d=d: self._remove_track_dir(d))
        # with gaussian.enabled False the filter is the method's (and still primeable for an executor)
        filt = GaussianModeFilter(self.filter_config, self.sensor, gaussian=self.config.gaussian)
        return SessionTrack(filt, ss, self.config.predict_particles, store=store,
                            config=self.config.session, epoch_unix_s=self.epoch_unix_s, on_close=on_close)

    def _remove_track_dir(self, d: str) -> None:
        # called when a track dies (deleted, or its first update failed); a live track keeps its files
        try:
            shutil.rmtree(d)
        except OSError as exc:
            self.log.warning(f"could not remove {d}: {exc}")

    # ------------------------------------------------------------------ input
    def refuse(self, reason: str, why: str) -> Receipt:
        """Count an observation refused before or at receipt (decoder, site, frame, sigma, ...)."""
        with self.lock:
            self.n_received += 1
            self.n_refused += 1
            self.refused[reason] = self.refused.get(reason, 0) + 1
            self.last_refusal = f"{reason}: {why}"
            now = time.monotonic()
            quiet = now - self._refusals_logged.get(reason, -math.inf) < 1.0  # one line per reason and second
            if not quiet:
                self._refusals_logged[reason] = now
        if not quiet:
            self.log.warning(f"observation refused ({reason}): {why}")
        return Receipt("refused", reason, why)

    def submit(self, meas: AnglesMeasurement, stamp_unix_s: float | None = None,
               now_monotonic: float | None = None) -> Receipt:
        """Accept an observation (``meas.site`` must match the table) into its pending batch."""
        site_name = match_site(self.sites, meas.site, self.config.site_tolerance_deg)
        if site_name is None:
            where = "none" if meas.site is None else f"({meas.site.lat_deg:.6f}, {meas.site.lon_deg:.6f}, {meas.site.h_m:.1f} m)"
            return self.refuse("site", f"site {where} is not in the site table {sorted(self.sites)}")
        stamp = self.epoch_unix_s + float(meas.t_s) if stamp_unix_s is None else float(stamp_unix_s)
        limit = self.config.session.max_future_s
        now = self.clock() if self.clock is not None and limit > 0 else None
        if now is not None and stamp - now > limit:
            return self.refuse("future", f"t = {meas.t_s:.3f} s: stamped {stamp - now:.4g} s after the receiving "
                                         f"clock, more than max_future_s = {limit:g} s")
        with self.lock:
            if self.last_processed_t_s is not None and meas.t_s < self.last_processed_t_s - self.config.batch_tolerance_s:
                pass
            else:
                self.n_received += 1
                entry = JournalEntry.of(float(meas.t_s), stamp, meas)
                return self._add(entry, site_name, time.monotonic() if now_monotonic is None else now_monotonic)
        return self.refuse("old", f"epoch t = {meas.t_s:.3f} s is before the last processed batch "
                                  f"(t = {self.last_processed_t_s:.3f} s)")

    def _add(self, entry: JournalEntry, site_name: str, now: float, journal: bool = True) -> Receipt:
        """Journal ``entry`` and put it in its batch (called under the lock)."""
        if journal:
            try:
                fresh = self.journal.append(entry)
            except OSError as exc:
                self.persist_error = f"journal write failed: {exc}"
                self.log.error(f"catalog journal write failed ({exc}): observation kept in memory only")
                fresh = True
            if not fresh:
                self.n_duplicates += 1
                return Receipt("duplicate", "", "already pending")
        tol = self.config.batch_tolerance_s
        for b in self.pending:
            if b.site_name == site_name and abs(b.t_s - entry.t_s) <= tol:
                b.entries.append(entry)
                break
        else:
            self.pending.append(Batch(site_name, entry.t_s, entry.stamp_unix_s, now, [entry]))
        self.lock.notify_all()
        return Receipt("accepted")

    # ------------------------------------------------------------------ processing
    def next_ready(self, now_monotonic: float, batch_delay_s: float) -> float | None:
        """Seconds until the earliest pending batch may be processed (<= 0: now); None: none pending."""
        with self.lock:
            if not self.pending:
                return None
            return min(b.arrived_monotonic for b in self.pending) + batch_delay_s - now_monotonic

    def process_ready(self, now_monotonic: float | None = None, batch_delay_s: float = 0.0) -> list[BatchResult]:
        """Process every batch that has waited ``batch_delay_s``, earliest epoch first."""
        now = time.monotonic() if now_monotonic is None else now_monotonic
        out: list[BatchResult] = []
        with self._work_lock:
            while True:
                with self.lock:
                    ready = [b for b in self.pending if b.arrived_monotonic + batch_delay_s <= now]
                    if not ready:
                        return out
                    b = min(ready, key=lambda x: (x.t_s, x.site_name))
                    self.pending.remove(b)
                out.append(self._process(b))

    def flush(self) -> list[BatchResult]:
        """Process every pending batch (offline)."""
        return self.process_ready(math.inf, 0.0)

    def _process(self, b: Batch) -> BatchResult:
        t0 = time.perf_counter()
        ms = [e.measurement() for e in b.entries]
        # one epoch per batch: epochs within batch_tolerance_s of the batch's first are set to it
        ms = [AnglesMeasurement(b.t_s, m.z, m.sigma_rad, site=m.site) for m in ms]
        site = self.sites[b.site_name]
        served = []

        def updated():  # the confirmed tracks are updated; the tentative ones and the births come next
            served.append(time.monotonic() - b.arrived_monotonic)
            if self.on_tracks_updated is not None:
                try:
                    self.on_tracks_updated()
                except Exception as exc:  # noqa: BLE001 - a publisher's failure must not lose the batch
                    self.log.error(f"publishing before the births failed: {type(exc).__name__}: {exc}")

        rep = self.manager.process(ms, b.t_s, site, clutter_density=self.config.clutter_density, on_updated=updated)
        with self.lock:
            self.last_processed_t_s = b.t_s if self.last_processed_t_s is None else max(self.last_processed_t_s, b.t_s)
        for tid in rep.confirmed:
            self.log.info(f"track {tid} confirmed at batch {rep.update} ({b.site_name}, t = {b.t_s / 3600:.3f} h)")
        for tid in rep.deleted:
            self.log.info(f"track {tid} deleted at batch {rep.update} ({self.manager.get(tid).deleted_reason})")
        self._save(b)
        dt = time.perf_counter() - t0
        if rep.births_refused:
            # with the pending-births queue on, a refused birth waits there (dropped only when the
            # queue is full or too old: ``births_dropped``); without it, the detection is lost
            fate = (f"deferred to the pending-births queue ({rep.pending_births} pending, {rep.births_dropped} "
                    f"dropped by it at this batch)" if self.config.manager.pending_births else "dropped")
            self.log.warning(f"batch {rep.update} ({b.site_name}, t = {b.t_s:.3f} s): {rep.births_refused} birth(s) "
                             f"refused ({rep.births_refused_rate} over max_births_per_batch = "
                             f"{self.config.manager.max_births_per_batch}, {rep.births_refused_cap} with "
                             f"max_tentative_tracks = {self.config.manager.max_tentative_tracks} live), {fate}")
        res = BatchResult(b.site_name, b.stamp_unix_s, rep, dt, time.monotonic() - b.arrived_monotonic,
                          served[0] if served else math.nan)
        with self.lock:
            self.results.append(res)
            del self.results[:-1000]
        return res

    # ------------------------------------------------------------------ summaries
    def summaries(self, site_name: str | None = None) -> list[TrackSummary]:
        """One :class:`TrackSummary` per live track (creation order), sigmas along ``site_name``'s
        ENU axes (default the table's first site)."""
        from hpgm_ros.astro.frames import eci_to_enu_matrix

        site = self.sites[site_name] if site_name else next(iter(self.sites.values()))
        out = []
        for tr in self.manager.live():
            st = SessionTrack.of(tr).state
            nan3 = np.full(3, np.nan)
            mean_p = mean_v = sig_p = sig_v = nan3
            cov, mix, stage = None, None, "prior"
            if st.mixture is not None:
                mean, cov = st.mixture.moment_match()
                cov = 0.5 * (cov + cov.T)
                R = eci_to_enu_matrix(site, st.t_s, self.model)
                pos = R @ cov[:3, :3] @ R.T
                vel = R @ cov[3:, 3:] @ R.T
                sig_p = np.sqrt(np.clip(np.diag(pos), 0.0, None))
                sig_v = np.sqrt(np.clip(np.diag(vel), 0.0, None)) * 1e3
                mean_p, mean_v = mean[:3], mean[3:]
                mix = st.mixture
                stage = self.filter_config.stage_for(max(st.n_updates, 1))
            epoch = math.nan if st.t_s is None else self.epoch_unix_s + st.t_s
            last = math.nan if tr.last_update_t_s is None else self.epoch_unix_s + tr.last_update_t_s
            session = getattr(tr.estimator, "session", None)
            mon = session.monitor_status() if session is not None else None
            out.append(TrackSummary(tr.id, tr.status, epoch, last, tr.n_associated, int(st.n_updates), float(tr.score),
                                    stage, mean_p, mean_v, sig_p, sig_v, cov, mix, mon))
        return out

    def status(self) -> dict:
        """Counters for diagnostics."""
        with self.lock:
            pending = sum(len(b.entries) for b in self.pending)
            res = list(self.results)
            d = {"n_received": self.n_received, "n_refused": self.n_refused, "n_duplicates": self.n_duplicates,
                 "refused": dict(self.refused), "last_refusal": self.last_refusal, "pending_observations": pending,
                 "pending_batches": len(self.pending), "n_batches": self.manager.n_updates,
                 "persist_error": self.persist_error, "resumed_from": self.resumed_from}
        d["n_tentative"] = len(self.manager.live("tentative"))
        d["n_confirmed"] = len(self.manager.live("confirmed"))
        d["n_deleted"] = sum(1 for t in self.manager.tracks if not t.alive)
        lat = [r.latency_s for r in res]
        d["latency_mean_s"] = float(np.mean(lat)) if lat else math.nan
        d["latency_max_s"] = float(np.max(lat)) if lat else math.nan
        served = [r.confirmed_latency_s for r in res if not math.isnan(r.confirmed_latency_s)]
        d["confirmed_latency_max_s"] = float(np.max(served)) if served else math.nan
        mgr = self.manager
        d["births"] = mgr.n_births
        d["births_refused_rate"] = mgr.n_births_refused_rate
        d["births_refused_cap"] = mgr.n_births_refused_cap
        d["births_refused"] = mgr.n_births_refused_rate + mgr.n_births_refused_cap
        d["births_refused_last_batch"] = res[-1].report.births_refused if res else 0
        d["births_refused_recent"] = sum(r.report.births_refused for r in res[-10:])
        # refused births wait in the pending-births queue (TrackManagerConfig.pending_births): its depth,
        # births from it, earlier detections its births fused, detections it dropped (too old, full)
        d["births_pending"] = mgr.n_pending
        d["births_from_queue"] = mgr.n_births_from_queue
        d["late_detections"] = mgr.n_late_detections
        d["births_dropped_age"] = mgr.n_births_dropped_age
        d["births_dropped_full"] = mgr.n_births_dropped_full
        # the audits of confirmed tracks: rebuilt without another object's detections; deleted as duplicates
        d["tracks_split"] = mgr.n_tracks_split
        d["detections_released"] = mgr.n_detections_released
        d["duplicates_deleted"] = mgr.n_duplicates_deleted
        d["history_rebuilt"] = mgr.n_history_rebuilt
        # alarms of confirmed tracks (process noise raised) tested against their detections; those one or a
        # few foreign detections explained (released, the track rebuilt without them and the noise)
        d["alarms_tested"] = mgr.n_alarms_tested
        d["alarms_untestable"] = mgr.n_alarms_untestable
        d["alarms_explained"] = mgr.n_alarms_explained
        # confirmed tracks deleted as triangulation ghosts; detections of dead tentatives and ghosts requeued
        d["ghosts_deleted"] = mgr.n_ghosts_deleted
        d["detections_requeued"] = mgr.n_detections_requeued
        # the executor's workers lost and what became of their tracks (docs/CATALOG.md, "A lost worker")
        ex = mgr.executor
        d["workers"] = int(getattr(ex, "workers", 0)) if ex is not None else 0
        d["workers_lost"] = len(getattr(ex, "lost", ()) or ())
        d["tracks_rebuilt_full"] = mgr.n_rebuilt.get("full state", 0)
        d["tracks_rebuilt_mixture"] = mgr.n_rebuilt.get("mixture", 0)
        d["tracks_not_rebuilt"] = mgr.n_rebuilt.get("unrecoverable", 0)
        d["last_worker_loss"] = mgr.last_worker_loss
        return d

    # ------------------------------------------------------------------ persistence
    def _manifest(self) -> dict:
        mgr = self.manager
        tracks = []
        for tr in mgr.tracks:
            if not tr.alive:
                continue
            tracks.append({"id": tr.id, "uuid": tr.uuid_bytes.hex(), "spawn": int(SessionTrack.of(tr).seed.spawn_key[-1]),
                           "created_at_update": tr.created_at_update,
                           "status": tr.status, "confirmed_at_update": tr.confirmed_at_update,
                           "hits": [bool(h) for h in tr.hits], "observations": [list(o) for o in tr.observations],
                           "consecutive_misses": tr.consecutive_misses, "last_update_t_s": tr.last_update_t_s,
                           "score": tr.score, "sites": [list(k) for k in tr.sites], "events": list(tr.events),
                           "audited": tr.audited,
                           "predict_rng": SessionTrack.of(tr)._predict_rng.bit_generator.state})
        return {"format": CATALOG_FORMAT, "fingerprint": self.fingerprint, "n_updates": mgr.n_updates,
                "id_rng": mgr._id_rng.bit_generator.state, "tracks_spawned": mgr._track_ss.n_children_spawned,
                "n_tracks_ever": len(mgr.tracks), "last_processed_t_s": self.last_processed_t_s,
                "sites": {k: v.as_dict() for k, v in self.sites.items()}, "tracks": tracks,
                "pending_births": mgr.pending_as_json(), "saved_unix_s": time.time()}

    def _save(self, b: Batch) -> None:
        # forget dead tracks (their files are gone) so the list does not grow with clutter
        self.manager.tracks = [t for t in self.manager.tracks if t.alive or t.confirmed_at_update is not None]
        if self.state_dir is None:
            self.journal.remove([e.obs_id for e in b.entries])
            return
        try:
            atomic_write(os.path.join(self.state_dir, "catalog.json"),
                         json.dumps(self._manifest(), sort_keys=True).encode())
        except OSError as exc:
            self.persist_error = f"catalog.json write failed: {exc}"
            self.log.error(f"writing catalog.json failed ({exc}); journal kept")
            return
        try:
            self.journal.remove([e.obs_id for e in b.entries])
        except OSError as exc:
            self.persist_error = f"catalog journal rewrite failed: {exc}"
            self.log.error(f"rewriting the catalog journal failed ({exc}); entries kept")

    def _resume(self) -> None:
        assert self.state_dir is not None and self.journal.path is not None  # called with a state directory
        os.makedirs(os.path.join(self.state_dir, "tracks"), exist_ok=True)
        self._lock_file = acquire_lock(os.path.join(self.state_dir, "catalog.lock"))
        path = os.path.join(self.state_dir, "catalog.json")
        doc = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as fh:
                    doc = json.loads(fh.read().decode())
                if doc.get("format") != CATALOG_FORMAT:
                    raise ValueError(f"format {doc.get('format')!r}")
            except (OSError, ValueError) as exc:
                self._close_lock()
                raise PersistenceError(f"{path} unusable ({type(exc).__name__}: {exc}); move it away") from None
            if doc.get("fingerprint") != self.fingerprint:
                if self.on_mismatch != "fresh":
                    self._close_lock()
                    why = fingerprint_mismatch(str(self.state_dir), doc.get("fingerprint"), self.fingerprint)
                    why += " (the catalog's fingerprint covers its Gaussian-mode settings too)"
                    raise PersistenceError(f"{why}; refusing to resume (move it away or set state_on_mismatch:=fresh)")
                stamp = time.strftime("%Y%m%dT%H%M%S")
                for name in ("catalog.json", "catalog.journal", "tracks"):
                    p = os.path.join(self.state_dir, name)
                    if os.path.exists(p):
                        os.replace(p, f"{p}.mismatch-{stamp}")
                os.makedirs(os.path.join(self.state_dir, "tracks"), exist_ok=True)
                self.log.warning(f"{self.state_dir}: another configuration's files moved aside; starting fresh")
                doc = None
        entries = []
        try:
            entries = self.journal.load()
        except (PersistenceError, ValueError) as exc:
            self.log.error(f"catalog journal unusable ({exc}); its observations are lost")
            journal_path = self.journal.path
            self.journal = ObservationJournal(journal_path, self.fingerprint)
            if os.path.exists(journal_path):
                os.replace(journal_path, journal_path + f".corrupt-{time.strftime('%Y%m%dT%H%M%S')}")
        self.journal.open()
        if doc is not None:
            self._restore(doc)
        now = time.monotonic()
        with self.lock:
            for e in entries:
                site_name = match_site(self.sites, e.measurement().site, self.config.site_tolerance_deg)
                if site_name is not None:
                    self._add(e, site_name, now, journal=False)
        # track directories no manifest entry names are left-overs of a crash: remove them
        live = {t.id for t in self.manager.tracks}
        tdir = os.path.join(self.state_dir, "tracks")
        for name in os.listdir(tdir):
            if name not in live and os.path.isdir(os.path.join(tdir, name)):
                self._remove_track_dir(os.path.join(tdir, name))
        if doc is not None:
            self.resumed_from = {"file": path, "batches": self.manager.n_updates,
                                 "tracks": len(self.manager.live()), "replay": len(entries)}
            self.log.info(f"resumed {len(self.manager.live())} track(s) after batch {self.manager.n_updates} "
                          f"from {path}; {len(entries)} journaled observation(s) to batch again")

    def _restore(self, doc: dict) -> None:
        mgr = self.manager
        mgr.n_updates = int(doc["n_updates"])
        mgr._id_rng.bit_generator.state = doc["id_rng"]
        ss = mgr._track_ss
        mgr._track_ss = np.random.SeedSequence(ss.entropy, spawn_key=ss.spawn_key, pool_size=ss.pool_size,
                                               n_children_spawned=int(doc["tracks_spawned"]))
        self.last_processed_t_s = doc.get("last_processed_t_s")
        mgr.restore_pending(doc.get("pending_births"))   # absent in a file written before the queue: empty
        # each track's streams: the manager's child number ``spawn`` (saved), re-derived
        for t in doc["tracks"]:
            child = np.random.SeedSequence(ss.entropy, spawn_key=tuple(ss.spawn_key) + (int(t["spawn"]),),
                                           pool_size=ss.pool_size)
            est = self._factory(t["id"], child)
            if t.get("predict_rng"):
                est._predict_rng.bit_generator.state = t["predict_rng"]
            tr = Track(t["id"], bytes.fromhex(t["uuid"]), est, int(t["created_at_update"]), status=t["status"],
                       confirmed_at_update=t["confirmed_at_update"], hits=list(t["hits"]),
                       observations=[tuple(o) for o in t["observations"]],
                       consecutive_misses=int(t["consecutive_misses"]), last_update_t_s=t["last_update_t_s"],
                       score=float(t["score"]), sites=[tuple(k) for k in t.get("sites", [])],
                       events=list(t.get("events", [])))
            # the audits go on after a restart: the detections a track fused are its session's refinement
            # history when that holds exactly them (not when truncated at max_history or one update ahead)
            tr.audited = int(t.get("audited", len(tr.observations)))
            hist = tuple(getattr(est.state, "history", ()) or ())
            if len(hist) == len(tr.observations) and all(isinstance(m, AnglesMeasurement) for m in hist):
                tr.measurements = list(hist)
            mgr.tracks.append(tr)

    def _close_lock(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    def close(self) -> None:
        """Close every live track's session and the journal; release the lock."""
        for tr in self.manager.live():
            SessionTrack.of(tr).session.close()
        self.journal.close()
        self._close_lock()
