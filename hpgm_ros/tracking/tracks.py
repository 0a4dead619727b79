"""Multi-target track bookkeeping: initiation, M-of-N confirmation, deletion, one UUID per track.

:class:`TrackManager` is pure: it owns no filter.  Each track's estimate lives in an object
made by the ``factory`` it is given (``factory(track_id, seed_sequence) -> TrackEstimator``),
so the per-track filter is :class:`SessionTrack`: one
:class:`~hpgm_ros.tracking.session.TrackingSession` per track, the loop the single-target
``tracker`` node runs (tests use fakes).  A :class:`TrackEstimator` has ``update(measurement)``
(False: not used, a miss; raises on a custody loss; an optional ``close()`` is called when the
track dies) and ``predict_measurement(t_s, site)`` (-> :class:`~hpgm_ros.tracking.association.
PredictedMeasurement` or None when it has no estimate).

Per batch (:meth:`TrackManager.process`): the live tracks whose predicted mean elevation from
the batch's site is above ``min_elevation_deg`` are *expected* (an opportunity to be seen);
they are associated with the batch by :func:`hpgm_ros.tracking.association.associate`; an
expected track that takes an observation is updated (a hit), one that takes none misses;
every observation no track takes starts a **tentative** track from the uniform prior (its
first update is PGM-II from the prior box: the initiation no Kalman tracker can do).

* Confirmation: a tentative track is **confirmed** once ``confirm_m`` of its last ``confirm_n``
  opportunities are hits (its birth counts as one) *and* its track score (the cumulative
  log-likelihood ratio of "a target" against "false detections", Blackman's score: per hit
  ``log P_D + log p(z | track) - log(lambda_FA + lambda_NT)``, per miss ``log(1 - P_D)``,
  0 at birth) has reached ``confirm_score`` (default 14 nats ~ ln((1 - beta) / alpha) of a
  sequential test with a false-confirmation probability alpha ~ 1e-6).  The score is what
  keeps clutter out: a track born of a false detection has a prediction degrees wide, no
  denser than the clutter, so taking further false detections earns it ~0 nats each (three
  lines of sight always fit some trajectory), while a true track's prediction narrows to
  arcseconds and earns 7-15 nats per hit.  M-of-N alone (``confirm_score = -inf``) confirmed
  a false track on 3 of the first 4 seeds at 1 false detection per true one.
  A tentative track is deleted when its last ``confirm_n`` opportunities hold fewer than
  ``confirm_m`` hits, or after ``max_tentative`` opportunities unconfirmed.
* A track's opportunities from a site it was never seen from (until it takes one there): its
  predicted spread ``Pzz`` is multiplied by ``new_site_inflation`` (default 9: the spread's
  sigma x 3; 1 = off), a wider gate and likelihood for the observation whose geometry the
  track's estimate has never been checked against.  Only the association sees it; the filter
  updates with its own prediction.  Why: the L2 object's Teide-only estimate grows
  overconfident along the line of sight (NEES 20-45 after 9 Teide updates, the refinement
  refused as "not quadratic"); College Station's first observation then lay outside the gate
  (d2 21-47 > 18.4), the track missed it, a second track started and the first died after 4
  misses (hpgm-refine, 20,000 particles, no clutter: seeds 2 and 4 of 10, 24 and 21 of 34
  detections).  With 9 both took all 34 (docs/CATALOG.md).
* Births are bounded: at most ``max_births_per_batch`` new tracks per batch (one site's sensor
  epoch; the rest of its unassociated observations are refused births, ``n_births_refused_rate``)
  and at most ``max_tentative_tracks`` live tentative tracks (``n_births_refused_cap``), in the
  batch's observation order.  Without them 500 random (az, el) per epoch x 3 epochs made 786 live
  tentative tracks, each propagated at every batch: a true track's batch took 93.5 s instead of
  0.2 s (docs/RELIABILITY.md, "Catalog births").
* A refused birth is not dropped: it waits in the **pending-births queue** (``pending``: one
  :class:`PendingBatch` per processed batch from the oldest with a detection left), at most
  ``pending_births`` detections (the oldest dropped first) none older than ``pending_births_age_s``
  (both counted: ``n_births_dropped_full`` / ``_age``; ``pending_births = 0``: dropped as before).
  Each batch first starts tracks from the queue, oldest detection first, within the same two caps
  (its own births come after them); each new track then takes its opportunities in the later queued
  batches in time order (one association of the new tracks with each queued batch's detections
  still pending, scored as a batch's own) before the batch at hand, so an object whose birth waited
  still gets all of its detections (``BatchReport.late``: the earlier detections fused at a batch).
  Under a flood the cost stays bounded: at most ``max_births_per_batch`` births per batch, each
  new track's catch-up ends when M-of-N deletes it (``max_tentative`` opportunities at most
  unconfirmed), and the queue is bounded in size and age.
* **Audits** (``audit_at``: at 6 and 12 detections of a confirmed track): each detection's
  *deleted residual* against the track's own posterior carried back to its epoch (``audit_d2`` of
  the estimator, :func:`residual_d2`: the moment-matched mean's whitened residual r against
  I - J P J^T, i.e. what the posterior of the other detections predicts for it, with P and the mean
  those of the detections' own least-squares fit, :func:`detections_posterior`, not the filter's
  deliberately wider covariance, against which the identity over-corrects), edited one at a
  time (:func:`edited_d2`: the worst removed from the posterior, the others tested again); a
  detection beyond the chi-square(2) quantile of 1 - ``audit_probability`` (27.6 for 1e-6) is
  another object's.  When such detections are a minority (at most a third, 3 others left) the track
  took them in an ambiguous early association (a tentative track's gate is degrees wide): they are
  released to the pending queue and the track is rebuilt (same id, a fresh estimator and stream)
  from its other detections in time order (event ``split``); when most are refused the posterior
  does not fit its own object, which is the monitor's business (kept).
* **Alarms explained by a detection.** When the model-adequacy monitor raises process noise on a
  confirmed track (``SessionTrack.take_alarm``), its detections are tested the same way against the
  posterior *before* that update (``alarm_d2``: no noise in it; the new detection by its predictive
  d2); a minority refused are released and the track rebuilt without them, so without the noise
  (event ``alarm_explained``); otherwise the monitor's reaction stands.
  Then each audited track is compared with every other confirmed track (``gaussian_at``: the
  posteriors carried to the batch epoch): two states within the chi-square(6) quantile of 1 -
  ``duplicate_probability`` of their summed covariances estimate one object, and the track holding
  fewer detections is deleted (``duplicate``; ties: the younger).  An audited track whose
  refinement history was dropped (the monitor suspended the refinement) while its process noise
  has been withdrawn since (``history_lost``) is rebuilt from all of its detections first (event
  ``history_rebuilt``): its refinement, and so the Gaussian mode, can accept it again.  Estimators
  without these methods (test fakes) are not audited.
* **The executor's share.** Births from the queue, their catch-up (predictions and updates) and the
  replays of rebuilt tracks are farmed like a batch's own work (``_farm_updates``,
  ``_farm_predictions``: one map per step, the commits in the serial order), so with a Dask executor
  they run on the workers; the results are the serial run's.
* **Detections of tracks that die go back.** A tentative track deleted unconfirmed returns its
  detections to their batches in the pending queue (``_requeue``; the batch and every later one
  rejoin it), all but the one it was born of: each detection starts at most one track (``_born``),
  so a flood's births stay bounded by its detections.  Only batches younger than
  ``pending_births_age_s`` are remembered, in memory (not across a restart); ``pending_births = 0``:
  none returned.  Counted: ``n_detections_requeued``.
* **Ghosts.** A confirmed track seen from two or more sites but never from one whose batches expect
  it (predicted above the mask) is deleted after :attr:`TrackManager.ghost_misses` such
  opportunities in a row (the least n with (1 - P_D)^n <= ``audit_probability``: 6 for P_D 0.9 and
  1e-6), event ``ghost``, and its detections are requeued as above.  A triangulation ghost is one
  site's detections of one object and another site's of another that fit one orbit over a short
  arc: it hits those two sites in turn (so never ``max_misses`` in a row, and the audit finds each
  half consistent) but the third site sees neither object where it is.  A site that has seen the
  track once is exempt (a real object missed there later, e.g. behind the Moon from that site only,
  is the detection model's business).
* Confirmed tracks are updated first, tentative
  ones next, births last; ``on_updated`` (an argument of :meth:`TrackManager.process`) is called
  once the confirmed tracks are updated, before the tentative tracks' updates and the births, so
  a caller can publish the confirmed tracks before their PGM-II updates run (the association
  itself still predicts every expected track: one global assignment).
* Deletion of a confirmed track after ``max_misses`` consecutive missed opportunities; of any
  track when its update raises (custody lost: :class:`~hpgm_ros.filters.faults.CustodyLost`,
  or a degenerate estimate: ``RuntimeError`` / ``ValueError`` / ``LinAlgError``).
* Identity: every track gets a version-4 UUID drawn from the manager's seeded generator
  (16 bytes, version and variant bits set by :class:`uuid.UUID`), so a run is reproducible;
  ``Track.uuid_bytes`` is what a ``unique_identifier_msgs/UUID`` carries (``uint8[16]``; the
  ``ros-unique-identifier-msgs`` wheel exists on PyPI for the node layer), ``Track.id`` its
  canonical string.  Each track's estimator gets its own child of the manager's SeedSequence.
"""
from __future__ import annotations

import logging
import math
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, cast

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.faults import CustodyLost
from hpgm_ros.filters.gating import predicted_measurements
from hpgm_ros.filters.hpgm import Filter, FilterState, StepInfo
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.association import Assignment, AssociationConfig, PredictedMeasurement, associate
from hpgm_ros.tracking.gaussian_mode import GaussianModeFilter, gaussian_eligible, predict_gaussian_measurement
from hpgm_ros.tracking.parallel import SerialExecutor, generator_at
from hpgm_ros.tracking.session import SessionConfig, StepResult, TrackingSession

__all__ = ["TRACK_STATUSES", "TrackEstimator", "TrackManagerConfig", "Track", "BatchReport", "PendingBatch", "TrackManager",
           "SessionTrack", "predicted_measurement_of", "compute_prediction", "compute_update", "residual_d2",
           "edited_d2", "detections_posterior"]

TRACK_STATUSES = ("tentative", "confirmed", "deleted")
#: a track's seed children: 0 the filter's stream, 1 the prediction's, 2 the recovery stream
RECOVERY_CHILD = 2


class TrackEstimator(Protocol):
    """What :class:`TrackManager` needs of a per-track filter."""

    def update(self, measurement: AnglesMeasurement) -> object: ...  # False: not used (a miss)

    def predict_measurement(self, t_s: float, site: Site | None) -> PredictedMeasurement | None: ...


@dataclass(frozen=True)
class TrackManagerConfig:
    """Confirmation, deletion and association settings (module docstring)."""

    confirm_m: int = 3
    confirm_n: int = 4
    confirm_score: float = 14.0
    max_tentative: int = 8
    max_misses: int = 4
    min_elevation_deg: float = 5.0
    association: AssociationConfig = field(default_factory=AssociationConfig)
    new_site_inflation: float = 9.0
    max_births_per_batch: int = 16
    max_tentative_tracks: int = 64
    pending_births: int = 4096
    pending_births_age_s: float = 1800.0
    audit_at: tuple = (6, 12)
    audit_probability: float = 1e-6
    duplicate_probability: float = 1e-4

    def __post_init__(self) -> None:
        if self.max_births_per_batch < 0 or self.max_tentative_tracks < 0:
            raise ValueError(f"max_births_per_batch and max_tentative_tracks must be >= 0, got "
                             f"{self.max_births_per_batch}, {self.max_tentative_tracks}")
        if self.pending_births < 0 or not (math.isfinite(self.pending_births_age_s) and self.pending_births_age_s >= 0.0):
            raise ValueError(f"pending_births must be >= 0 and pending_births_age_s finite and >= 0, got "
                             f"{self.pending_births}, {self.pending_births_age_s}")
        if not 1 <= self.confirm_m <= self.confirm_n:
            raise ValueError(f"need 1 <= confirm_m <= confirm_n, got {self.confirm_m}, {self.confirm_n}")
        if self.max_tentative < self.confirm_n:
            raise ValueError(f"max_tentative must be >= confirm_n, got {self.max_tentative}")
        if math.isnan(self.confirm_score):
            raise ValueError("confirm_score must be a number (-inf: M-of-N only)")
        if any(int(a) < 3 for a in self.audit_at):
            raise ValueError(f"audit_at counts must be >= 3 detections, got {self.audit_at}")
        if not (0.0 < self.audit_probability < 1.0 and 0.0 <= self.duplicate_probability < 1.0):
            raise ValueError(f"audit_probability must lie in (0, 1) and duplicate_probability in [0, 1), got "
                             f"{self.audit_probability}, {self.duplicate_probability}")
        if self.max_misses < 1:
            raise ValueError(f"max_misses must be >= 1, got {self.max_misses}")
        if not (math.isfinite(self.new_site_inflation) and self.new_site_inflation >= 1.0):
            raise ValueError(f"new_site_inflation must be >= 1, got {self.new_site_inflation}")
        if not -90.0 <= self.min_elevation_deg < 90.0:
            raise ValueError(f"min_elevation_deg must be in [-90, 90), got {self.min_elevation_deg}")


@dataclass
class Track:
    """One track (mutable bookkeeping; the estimate is ``estimator``'s).

    ``hits`` holds one bool per opportunity (True = associated), the birth first;
    ``observations`` the (batch number, index in the batch) of every associated observation.
    Batch numbers are 1-based (the manager's update count).
    """

    id: str
    uuid_bytes: bytes
    estimator: TrackEstimator
    created_at_update: int
    status: str = "tentative"
    confirmed_at_update: int | None = None
    deleted_at_update: int | None = None
    deleted_reason: str | None = None
    hits: list = field(default_factory=list)
    observations: list = field(default_factory=list)
    consecutive_misses: int = 0
    last_update_t_s: float | None = None
    score: float = 0.0
    sites: list = field(default_factory=list)   # (lat_deg, lon_deg, h_m) of every site it was seen from
    #: what happened to the track beyond its updates, oldest first (JSON-ready dicts with ``event``,
    #: ``update``, ``t_s``, ``message``; e.g. ``worker_lost``: its estimate rebuilt after a Dask worker was lost)
    events: list = field(default_factory=list)
    #: the measurement of every entry of ``observations`` (for the audit; not persisted: a track resumed
    #: from ``catalog.json`` is audited no more)
    measurements: list = field(default_factory=list)
    #: detections held at the last audit (0: none yet)
    audited: int = 0
    #: per site it was never seen from (``_key``): its consecutive in-view opportunities there, all missed
    unseen_misses: dict = field(default_factory=dict)

    @property
    def n_associated(self) -> int:
        return len(self.observations)

    @property
    def alive(self) -> bool:
        return self.status != "deleted"

    def summary(self) -> dict:
        """JSON-ready bookkeeping of the track (no estimate)."""
        return {"id": self.id, "status": self.status, "created_at_update": self.created_at_update,
                "confirmed_at_update": self.confirmed_at_update, "deleted_at_update": self.deleted_at_update,
                "deleted_reason": self.deleted_reason, "n_associated": self.n_associated,
                "n_opportunities": len(self.hits), "last_update_t_s": self.last_update_t_s,
                "score": self.score, "events": list(self.events)}


@dataclass(frozen=True)
class BatchReport:
    """What one :meth:`TrackManager.process` did.

    ``obs_track``: per observation, the id of the track it updated or started (None when it
    started a track whose first update failed); ``started``: ids of the new tracks;
    ``confirmed`` / ``deleted``: ids changed at this batch; ``assignment``: the raw
    :class:`Assignment` over the expected tracks (``expected`` ids, in its column order).
    """

    update: int
    t_s: float
    obs_track: tuple
    expected: tuple
    started: tuple
    confirmed: tuple
    deleted: tuple
    assignment: Assignment
    births_refused_rate: int = 0
    births_refused_cap: int = 0
    #: detections of earlier batches fused at this batch (births from the pending queue and their
    #: catch-up): ``(batch number, index in that batch, track id)``, in the order they were fused
    late: tuple = ()
    #: births at this batch from the pending queue; detections the queue dropped at this batch (too
    #: old or over its size); detections pending after it
    births_from_queue: int = 0
    births_dropped: int = 0
    pending_births: int = 0

    @property
    def births_refused(self) -> int:
        return self.births_refused_rate + self.births_refused_cap


Factory = Callable[[str, np.random.SeedSequence], TrackEstimator]


@dataclass
class PendingBatch:
    """One processed batch in the pending-births queue: its detections no track took and none
    started (``items``: (index in the batch, measurement, clutter density per rad^2)), kept for
    the births of later batches; a batch with none left is kept too while an older one is
    pending (an opportunity, hit or miss, of a track born from the older one)."""

    update: int
    t_s: float
    site: Site | None
    items: list = field(default_factory=list)

    def as_json(self) -> dict:
        return {"update": self.update, "t_s": self.t_s, "site": None if self.site is None else self.site.as_dict(),
                "items": [[int(i), [float(v) for v in m.z], [float(v) for v in m.sigma_rad], m.kind, float(c)]
                          for i, m, c in self.items]}

    @classmethod
    def from_json(cls, d: dict) -> "PendingBatch":
        site = None if d.get("site") is None else Site(**d["site"])
        t = float(d["t_s"])
        return cls(int(d["update"]), t, site, [(int(i), AnglesMeasurement(t, np.array(z), np.array(sg), kind=kind,
                                                                         site=site), float(c))
                                              for i, z, sg, kind, c in d["items"]])


class TrackManager:
    """Tracks of many objects over batches of angles observations (module docstring).

    Parameters
    ----------
    factory : ``factory(track_id, seed_sequence)`` -> a fresh :class:`TrackEstimator` with no estimate.
    config : :class:`TrackManagerConfig`.
    seed : ``numpy.random.SeedSequence`` (or int) of the run: UUIDs come from a generator on
        its first child, each track's estimator gets a further child.
    executor : computes the batch's per-track predictions, updates and first updates of the
        births elsewhere (:mod:`hpgm_ros.tracking.parallel`; estimators with ``prediction_item`` /
        ``update_item``, i.e. :class:`SessionTrack`); None: in the loop, in this process.  The
        results are those of the serial run; the loop below still commits every one in order.
    """

    _FAILURES = (RuntimeError, ValueError, np.linalg.LinAlgError)

    def __init__(self, factory: Factory, config: TrackManagerConfig = TrackManagerConfig(),
                 seed: np.random.SeedSequence | int = 0, executor=None):
        self.factory = factory
        self.executor = executor
        self.config = config
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))
        id_ss, self._track_ss = ss.spawn(2)
        self._id_rng = np.random.default_rng(id_ss)
        self.tracks: list[Track] = []
        self.n_updates = 0
        self.n_births = 0
        self.n_births_refused_rate = 0  # refused: max_births_per_batch reached in their batch
        self.n_births_refused_cap = 0  # refused: max_tentative_tracks live
        #: the pending-births queue (oldest batch first; module docstring) and what went through it:
        #: births from it, earlier detections fused by its births' catch-up (the births included),
        #: detections it dropped as older than ``pending_births_age_s`` or over ``pending_births``
        self.pending: list[PendingBatch] = []
        self.n_births_from_queue = 0
        self.n_late_detections = 0
        self.n_births_dropped_age = 0
        self.n_births_dropped_full = 0
        #: the audits of confirmed tracks (module docstring): tracks rebuilt without the detections their
        #: own posterior refuses, those detections, confirmed tracks deleted as another's duplicate
        self.n_audits = 0
        self.n_tracks_split = 0
        self.n_detections_released = 0
        self.n_duplicates_deleted = 0
        self.n_history_rebuilt = 0   # tracks rebuilt from their detections after their history was dropped
        #: confirmed tracks deleted for missing a site in view that never saw them (triangulation ghosts);
        #: detections of dead tentative tracks and of those ghosts returned to the pending queue
        self.n_ghosts_deleted = 0
        self.n_detections_requeued = 0
        #: the recent batches (update -> (t_s, site, clutter density per detection)) and, per batch, the
        #: indices of its detections that started a track (each detection is born at most once)
        self._batches: dict[int, tuple] = {}
        self._born: dict[int, set] = {}
        self._dying: list[Track] = []   # tracks whose detections go back to the queue at the batch's end
        #: detections an audit or an alarm's test released ((batch, index, measurement)): back to the queue too
        self._released: list[tuple] = []
        #: alarms of confirmed tracks tested (the monitor raised process noise) and those one or a few
        #: detections explained (released, the track rebuilt without them and without the noise)
        self.n_alarms_tested = 0
        self.n_alarms_explained = 0
        #: alarms whose test could not run (the alarm's detection or the estimate before it not at hand,
        #: a propagation failed): the monitor's reaction stands untested
        self.n_alarms_untestable = 0
        #: tracks whose estimate was rebuilt after their executor's worker was lost, by how
        #: (``full state``, ``mixture``, ``unrecoverable``); ``last_worker_loss``: the last such event's text
        self.n_rebuilt: dict[str, int] = {}
        self.last_worker_loss = ""

    # ------------------------------------------------------------------------------------
    def _new_id(self) -> tuple[str, bytes]:
        u = uuid.UUID(bytes=self._id_rng.bytes(16), version=4)
        return str(u), u.bytes

    def live(self, status: str | None = None) -> list[Track]:
        """Live tracks (optionally of one status), in creation order."""
        return [t for t in self.tracks if t.alive and (status is None or t.status == status)]

    def get(self, track_id: str) -> Track:
        for t in self.tracks:
            if t.id == track_id:
                return t
        raise KeyError(track_id)

    def _delete(self, tr: Track, reason: str) -> None:
        tr.status, tr.deleted_at_update, tr.deleted_reason = "deleted", self.n_updates, reason
        self._discard(tr)
        if reason in ("not-confirmed", "ghost"):
            self._dying.append(tr)   # its detections (but the one it was born of) may start another track

    @staticmethod
    def _discard(tr: Track) -> None:
        """Release what a dead track's estimator holds (a session's store: files, lock)."""
        close = getattr(tr.estimator, "close", None)
        if close is not None:
            close()

    def _parallel(self):
        """The executor that farms per-track work (None: computed in the loop, in this process)."""
        return None if self.executor is None or isinstance(self.executor, SerialExecutor) else self.executor

    def _prepare(self, est, status: str) -> None:
        """Tell a track's estimator its status (only a confirmed track runs Gaussian-mode updates) and
        whether the executor takes Gaussian-mode work too."""
        if hasattr(est, "confirmed"):
            est.confirmed = status == "confirmed"
        if hasattr(est, "farm_gaussian"):
            est.farm_gaussian = bool(getattr(self._parallel(), "farm_gaussian", False))

    def _farm_updates(self, pairs) -> None:
        """Compute by the executor the filter updates ``est.update(m)`` will ask for, for every
        ``(est, m)`` of ``pairs`` (one map: independent tracks), and prime them; nothing without an
        executor.  The caller then calls ``update`` in its own order, exactly as in a serial run."""
        ex = self._parallel()
        if ex is None or not pairs:
            return
        work = [(est, est.update_item(m)) for est, m in pairs if hasattr(est, "update_item")]
        self._farm(ex, compute_update, work, lambda est, item, res: est.prime_update(item, res))

    def _farm_predictions(self, ests, t_s: float, site: Site | None) -> None:
        """Compute by the executor the predicted measurements at ``t_s`` from ``site`` that
        ``predict_measurement`` will ask for, and prime them; nothing without an executor."""
        ex = self._parallel()
        if ex is None or not ests:
            return
        work = [(est, est.prediction_item(t_s, site)) for est in ests if hasattr(est, "prediction_item")]
        self._farm(ex, compute_prediction, work, lambda est, item, res: est.prime_prediction(t_s, site, res))

    @property
    def ghost_misses(self) -> int:
        """In-view opportunities, all missed, from a site that never saw a confirmed track (while others
        do) that delete it: the least n with (1 - P_D)^n <= ``audit_probability`` (P_D the association's
        detection probability): 6 for 0.9 and 1e-6."""
        p_d = self.config.association.detection_probability
        return max(1, math.ceil(math.log(self.config.audit_probability) / math.log1p(-p_d) - 1e-9))

    def _score(self, tr: Track, hit: bool, log_ratio: float = 0.0, site: Site | None = None) -> str | None:
        """Record an opportunity (and its track-score increment) from ``site``; returns "confirmed" /
        "deleted" on a status change."""
        cfg = self.config
        tr.hits.append(bool(hit))
        tr.score += float(log_ratio)
        tr.consecutive_misses = 0 if hit else tr.consecutive_misses + 1
        if site is not None:
            key = _key(site)
            if hit or key in tr.sites:
                tr.unseen_misses.pop(key, None)
            else:
                tr.unseen_misses[key] = tr.unseen_misses.get(key, 0) + 1
                if tr.status == "confirmed" and len(tr.sites) >= 2 and tr.unseen_misses[key] >= self.ghost_misses:
                    self._delete_ghost(tr, key)
                    return "deleted"
        if tr.status == "tentative":
            window = sum(tr.hits[-cfg.confirm_n:])
            if window >= cfg.confirm_m and tr.score >= cfg.confirm_score:
                tr.status, tr.confirmed_at_update = "confirmed", self.n_updates
                return "confirmed"
            if (len(tr.hits) >= cfg.confirm_n and window < cfg.confirm_m) or len(tr.hits) >= cfg.max_tentative:
                self._delete(tr, "not-confirmed")
                return "deleted"
        elif tr.consecutive_misses >= cfg.max_misses:
            self._delete(tr, "misses")
            return "deleted"
        return None

    # ------------------------------------------------------------------------------------
    def process(self, measurements, t_s: float, site: Site | None = None, clutter_density=0.0,
                on_updated: Callable[[], None] | None = None) -> BatchReport:
        """Associate one batch (one sensor epoch) and update, start, confirm and delete tracks.

        Parameters
        ----------
        measurements : the batch's :class:`AnglesMeasurement` (unlabelled), all at ``t_s``.
        t_s : the batch epoch, s.
        site : the observing site (None: the estimators' own).
        clutter_density : false-detection density per rad^2 of (az, el), scalar or one per observation.
        on_updated : called once the confirmed tracks are updated, before the tentative ones and the births.
        """
        ms = tuple(measurements)
        if any(abs(m.t_s - t_s) > 1e-9 for m in ms):
            raise ValueError("every measurement of a batch must be at the batch epoch")
        self.n_updates += 1
        k = self.n_updates
        confirmed: list[str] = []  # track ids
        deleted: list[str] = []
        started: list[str] = []
        late: list[tuple] = []
        n_dropped = self._expire_pending(float(t_s))
        self._remember_batch(k, float(t_s), site, clutter_density, len(ms))
        n_q_born = self._births_from_queue(late, started, confirmed, deleted) if self.pending else 0
        mask = math.radians(self.config.min_elevation_deg)
        expected, preds = [], []
        live = self.live()
        order = [t for t in live if t.status == "confirmed"] + [t for t in live if t.status != "confirmed"]
        ex = self._parallel()
        for tr in order:   # a confirmed track's estimator may take cheaper updates (Gaussian mode)
            self._prepare(tr.estimator, tr.status)
        if ex is not None:
            self._farm(ex, compute_prediction, [(tr, tr.estimator.prediction_item(t_s, site)) for tr in order
                                                if hasattr(tr.estimator, "prediction_item")],
                       lambda tr, item, res: tr.estimator.prime_prediction(t_s, site, res))
        for tr in order:
            try:
                pm = tr.estimator.predict_measurement(t_s, site)
            except self._FAILURES:
                self._delete(tr, "custody")
                continue
            if pm is not None and pm.mean_elevation_rad >= mask:
                if self.config.new_site_inflation > 1.0 and site is not None and tr.sites and _key(site) not in tr.sites:
                    pm = PredictedMeasurement(pm.weights, pm.z_hat, pm.Pzz * self.config.new_site_inflation)
                expected.append(tr)
                preds.append(pm)
        a = associate(preds, ms, clutter_density, self.config.association)
        if ex is not None:
            work = [(tr, tr.estimator.update_item(ms[int(a.track_to_obs[j])])) for j, tr in enumerate(expected)
                    if a.track_to_obs[j] >= 0 and hasattr(tr.estimator, "update_item")]
            self._farm(ex, compute_update, work, lambda tr, item, res: tr.estimator.prime_update(item, res))
        obs_track: list = [None] * len(ms)
        served = on_updated is None
        for j, tr in enumerate(expected):
            if not served and on_updated is not None and tr.status != "confirmed":  # the confirmed ones are updated: out they go
                served = True
                on_updated()
            i: int | np.integer = int(a.track_to_obs[j])  # (then the births' numpy indices)
            hit = False
            if i >= 0:
                try:
                    hit = tr.estimator.update(ms[i]) is not False
                    if hit:
                        obs_track[i] = tr.id
                        tr.observations.append((k, i))
                        tr.measurements.append(ms[i])
                        if site is not None and _key(site) not in tr.sites:
                            tr.sites.append(_key(site))
                        tr.last_update_t_s = ms[i].t_s
                except self._FAILURES:
                    self._delete(tr, "custody")
                    deleted.append(tr.id)
                    continue
            p_d = self.config.association.detection_probability
            change = self._score(tr, hit, a.hit_log_ratio(j, p_d) if hit else math.log1p(-p_d), site)
            (confirmed if change == "confirmed" else deleted if change == "deleted" else []).append(tr.id)
        if not served and on_updated is not None:
            on_updated()
        cfg = self.config
        n_born, n_rate, n_cap = n_q_born, 0, 0   # the queue's births count against this batch's rate
        n_tentative = len(self.live("tentative"))
        cands = np.flatnonzero(a.obs_to_track < 0)
        made = {}
        n_try = max(0, min(cands.size, cfg.max_births_per_batch - n_born))
        if ex is not None and n_try and n_tentative + n_try <= cfg.max_tentative_tracks:
            # every one of the first n_try is attempted whatever the others' outcome: make them in the
            # serial order (the same id and stream draws), compute their first updates, commit below
            for i in cands[:n_try]:
                tid, ub = self._new_id()
                made[int(i)] = (tid, ub, self.factory(tid, self._track_ss.spawn(1)[0]))
            births: list[tuple[Any, Any]] = [((i, est), est.update_item(ms[i])) for i, (_, _, est) in made.items()
                                             if hasattr(est, "update_item")]
            self._farm(ex, compute_update, births, lambda key, item, res: key[1].prime_update(item, res))
        clutter = np.broadcast_to(np.asarray(clutter_density, dtype=float), (len(ms),)) if ms else np.zeros(0)
        refused: list[tuple] = []   # (index, measurement, clutter density): for the pending queue
        for i in cands:
            if n_born >= cfg.max_births_per_batch:
                n_rate += 1
                refused.append((int(i), ms[i], float(clutter[i])))
                continue
            if n_tentative >= cfg.max_tentative_tracks:
                n_cap += 1
                refused.append((int(i), ms[i], float(clutter[i])))
                continue
            n_born += 1
            if int(i) in made:
                tid, ub, est = made[int(i)]
            else:
                tid, ub = self._new_id()
                est = self.factory(tid, self._track_ss.spawn(1)[0])
            born, change = self._commit_birth(Track(tid, ub, est, created_at_update=k), ms[i], k, int(i), site)
            self._born.setdefault(k, set()).add(int(i))
            if born is None:
                continue
            started.append(tid)
            obs_track[i] = tid
            if change == "confirmed":   # confirm_m == 1
                confirmed.append(tid)
            else:
                n_tentative += 1
        if ex is not None:
            self._take_rebuilt(ex)   # a loss met by a fetch in the loop above
        self._audit_tracks(float(t_s), deleted)
        if cfg.pending_births > 0 and (refused or self.pending):
            self.pending.append(PendingBatch(k, float(t_s), site, refused))
        if self._dying or self._released:
            self._requeue(float(t_s))
        if cfg.pending_births > 0 and self.pending:
            n_dropped += self._bound_pending()
        self.n_births += len(started)
        self.n_births_refused_rate += n_rate
        self.n_births_refused_cap += n_cap
        return BatchReport(k, float(t_s), tuple(obs_track), tuple(t.id for t in expected), tuple(started),
                           tuple(confirmed), tuple(deleted), a, n_rate, n_cap, tuple(late), n_q_born, n_dropped,
                           self.n_pending)

    # ------------------------------------------------------------------------------------ pending births
    @property
    def n_pending(self) -> int:
        """Detections in the pending-births queue."""
        return sum(len(r.items) for r in self.pending)

    def _commit_birth(self, tr: Track, m: AnglesMeasurement, batch: int, index: int,
                      site: Site | None) -> tuple[Track | None, str | None]:
        """First update of a new track with ``m`` (detection ``index`` of batch ``batch``): the track
        and its status change, or (None, None) when the update did not take it."""
        try:
            if tr.estimator.update(m) is False:
                self._discard(tr)
                return None, None
        except self._FAILURES:
            self._discard(tr)
            return None, None
        tr.observations.append((batch, index))
        tr.measurements.append(m)
        tr.last_update_t_s = m.t_s
        if site is not None:
            tr.sites.append(_key(site))
        self.tracks.append(tr)
        return tr, self._score(tr, True)

    def _remember_batch(self, k: int, t_s: float, site: Site | None, clutter_density, n: int) -> None:
        """Keep batch ``k``'s epoch, site and clutter densities while its detections may still be queued
        (``pending_births_age_s``), for :meth:`_requeue`; forget older batches and their births."""
        limit = t_s - self.config.pending_births_age_s
        for kb in [kb for kb, b in self._batches.items() if b[0] < limit]:
            del self._batches[kb]
            self._born.pop(kb, None)
        if self.config.pending_births > 0:
            c = np.broadcast_to(np.asarray(clutter_density, dtype=float), (n,)) if n else np.zeros(0)
            self._batches[k] = (t_s, site, np.array(c))

    def _requeue(self, t_s: float) -> None:
        """Return to the pending-births queue the detections of the tracks deleted at this batch as
        unconfirmed or as ghosts (``_dying``), but those that started a track (each detection is born at
        most once, so a flood of births from the queue stays bounded by the detections themselves) and
        those of batches no longer remembered (older than ``pending_births_age_s``, or before a restart:
        the measurements are not persisted).  A requeued detection's batch and every later one rejoin
        the queue (the opportunities of a track born from it)."""
        dying, self._dying = self._dying, []
        released, self._released = self._released, []
        if self.config.pending_births <= 0:
            return
        items = [(kb, i, m) for kb, i, m in released]
        for tr in dying:
            if len(tr.measurements) == len(tr.observations):
                items += [(kb, i, m) for (kb, i), m in zip(tr.observations, tr.measurements, strict=True)]
        back: dict[int, list] = {}
        for kb, i, m in items:
            b = self._batches.get(int(kb))
            if b is None or int(i) in self._born.get(int(kb), ()):
                continue
            back.setdefault(int(kb), []).append((int(i), m, float(b[2][int(i)]) if int(i) < b[2].size else 0.0))
        if not back:
            return
        first = min(back)
        have = {r.update: r for r in self.pending}
        for kb in sorted(self._batches):
            if kb >= first and kb not in have:
                bt, bsite, _c = self._batches[kb]
                have[kb] = PendingBatch(kb, bt, bsite, [])
        for kb, items in back.items():
            rec = have[kb]
            held = {i for i, _m, _c in rec.items}
            rec.items = sorted(rec.items + [it for it in items if it[0] not in held], key=lambda it: it[0])
            self.n_detections_requeued += sum(1 for it in items if it[0] not in held)
        self.pending = [have[kb] for kb in sorted(have)]

    def _delete_ghost(self, tr: Track, key: tuple) -> None:
        """Delete confirmed ``tr``: ``ghost_misses`` in-view opportunities from site ``key`` all missed
        while it was never seen from there.  The likely cause is a triangulation ghost: one site's
        detections of one object and another site's of another fit one orbit over a short arc, and the
        third site, seeing neither object where the ghost is, never confirms it.  Its detections go back
        to the pending queue (:meth:`_requeue`)."""
        n = tr.unseen_misses[key]
        tr.events.append({"event": "ghost", "update": self.n_updates, "t_s": tr.last_update_t_s,
                          "message": f"{n} in-view opportunities from site {list(key)} all missed, never seen from "
                                     f"there though seen from {len(tr.sites)} others ((1 - P_D)^{n} <= "
                                     f"{self.config.audit_probability:g}): a ghost of two objects' detections; "
                                     f"its {tr.n_associated} detections requeued for births"})
        self.n_ghosts_deleted += 1
        self._delete(tr, "ghost")

    def _expire_pending(self, t_s: float) -> int:
        """Drop the queued batches older than ``pending_births_age_s`` before ``t_s``; the number of
        detections dropped."""
        limit = t_s - self.config.pending_births_age_s
        n = 0
        while self.pending and self.pending[0].t_s < limit:
            n += len(self.pending.pop(0).items)
        self.n_births_dropped_age += n
        return n

    def _bound_pending(self) -> int:
        """Keep at most ``pending_births`` detections (the oldest dropped first) and no leading batch
        without any; the number dropped."""
        n, excess = 0, self.n_pending - self.config.pending_births
        while excess > 0 and self.pending:
            head = self.pending[0]
            take = min(excess, len(head.items))
            del head.items[:take]
            n, excess = n + take, excess - take
            if not head.items:
                self.pending.pop(0)
        self._drop_empty_head()
        self.n_births_dropped_full += n
        return n

    def _drop_empty_head(self) -> None:
        """Drop the queue's leading batches with no detection left (a batch is kept only while an
        older one is pending: it is an opportunity of the tracks born from that one)."""
        while self.pending and not self.pending[0].items:
            self.pending.pop(0)

    def _births_from_queue(self, late: list, started: list, confirmed: list, deleted: list) -> int:
        """Births from the pending queue, oldest detection first, within this batch's caps; each new
        track then takes its opportunities in the later queued batches (time order: one association of
        the new tracks with each batch's detections still pending).  Returns the births attempted."""
        cfg = self.config
        newborn: list[Track] = []
        n_born = 0
        for rec in self.pending:
            alive = [tr for tr in newborn if tr.alive]
            if alive:
                self._catch_up(alive, rec, late, confirmed, deleted)
            n_tentative = len(self.live("tentative"))
            # the first n_try are attempted whatever the others' outcome: made in the serial order (the
            # same ids and streams) and their first updates computed together by the executor
            n_try = max(0, min(len(rec.items), cfg.max_births_per_batch - n_born, cfg.max_tentative_tracks - n_tentative))
            made: list[tuple] = []
            if n_try and self._parallel() is not None:
                for _ in range(n_try):
                    tid, ub = self._new_id()
                    made.append((tid, ub, self.factory(tid, self._track_ss.spawn(1)[0])))
                self._farm_updates([(est, m) for (_t, _u, est), (_i, m, _c) in zip(made, rec.items, strict=False)])
            while rec.items and n_born < cfg.max_births_per_batch and n_tentative < cfg.max_tentative_tracks:
                i, m, _c = rec.items.pop(0)
                n_born += 1
                if made:
                    tid, ub, est = made.pop(0)
                else:
                    tid, ub = self._new_id()
                    est = self.factory(tid, self._track_ss.spawn(1)[0])
                tr, change = self._commit_birth(Track(tid, ub, est, created_at_update=self.n_updates), m,
                                                rec.update, i, rec.site)
                self._born.setdefault(rec.update, set()).add(int(i))
                if tr is None:
                    continue
                started.append(tid)
                late.append((rec.update, i, tid))
                self.n_births_from_queue += 1
                self.n_late_detections += 1
                newborn.append(tr)
                if change == "confirmed":
                    confirmed.append(tid)
                else:
                    n_tentative += 1
            if ((n_born >= cfg.max_births_per_batch or n_tentative >= cfg.max_tentative_tracks)
                    and not any(tr.alive for tr in newborn)):
                break   # no birth left to make and no new track to carry forward
        self._drop_empty_head()
        return n_born

    def _catch_up(self, tracks: list[Track], rec: PendingBatch, late: list, confirmed: list, deleted: list) -> None:
        """The opportunity of ``tracks`` (born from the queue at this batch) in the queued batch
        ``rec``: predicted at its epoch and site, associated with its pending detections (the same
        gate, scores and one global assignment as a batch's own), updated and scored."""
        cfg = self.config
        mask = math.radians(cfg.min_elevation_deg)
        expected, preds = [], []
        for tr in tracks:
            self._prepare(tr.estimator, tr.status)
        self._farm_predictions([tr.estimator for tr in tracks], rec.t_s, rec.site)
        for tr in tracks:
            try:
                pm = tr.estimator.predict_measurement(rec.t_s, rec.site)
            except self._FAILURES:
                self._delete(tr, "custody")
                deleted.append(tr.id)
                continue
            if pm is not None and pm.mean_elevation_rad >= mask:
                if cfg.new_site_inflation > 1.0 and rec.site is not None and tr.sites and _key(rec.site) not in tr.sites:
                    pm = PredictedMeasurement(pm.weights, pm.z_hat, pm.Pzz * cfg.new_site_inflation)
                expected.append(tr)
                preds.append(pm)
        if not expected:
            return
        p_d = cfg.association.detection_probability
        a: Assignment | None = None
        if rec.items:
            a = associate(preds, [m for _, m, _ in rec.items], np.array([c for _, _, c in rec.items]), cfg.association)
            self._farm_updates([(tr.estimator, rec.items[int(a.track_to_obs[j])][1]) for j, tr in enumerate(expected)
                                if a.track_to_obs[j] >= 0])
        taken: set[int] = set()
        for j, tr in enumerate(expected):
            ii = int(a.track_to_obs[j]) if a is not None else -1
            hit = False
            if ii >= 0:
                i, m, _c = rec.items[ii]
                try:
                    hit = tr.estimator.update(m) is not False
                except self._FAILURES:
                    self._delete(tr, "custody")
                    deleted.append(tr.id)
                    continue
                if hit:
                    taken.add(ii)
                    tr.observations.append((rec.update, i))
                    tr.measurements.append(m)
                    if rec.site is not None and _key(rec.site) not in tr.sites:
                        tr.sites.append(_key(rec.site))
                    tr.last_update_t_s = m.t_s
                    late.append((rec.update, i, tr.id))
                    self.n_late_detections += 1
            change = self._score(tr, hit, a.hit_log_ratio(j, p_d) if hit and a is not None else math.log1p(-p_d),
                                 rec.site)
            (confirmed if change == "confirmed" else deleted if change == "deleted" else []).append(tr.id)
        if taken:
            rec.items = [it for n, it in enumerate(rec.items) if n not in taken]

    # ------------------------------------------------------------------------------------ audits
    def _audit_tracks(self, t_s: float, deleted: list) -> None:
        """Audit every confirmed track whose detections passed a count of ``audit_at`` at this batch:
        its detections its own posterior refuses are released and it is rebuilt without them; then
        the audited tracks are compared with the other confirmed tracks (duplicates)."""
        cfg = self.config
        limit = -2.0 * math.log(cfg.audit_probability)
        for tr in self.live("confirmed"):
            take = getattr(tr.estimator, "take_alarm", None)
            if take is not None and take():
                self._test_alarm(tr, t_s, limit, deleted)
        audited = []
        for tr in self.live("confirmed"):
            n = tr.n_associated
            if not (any(tr.audited < int(a) <= n for a in cfg.audit_at) and len(tr.measurements) == n):
                continue
            tr.audited = n
            lost = getattr(tr.estimator, "history_lost", None)
            if lost is not None and lost(n):
                # its refinement history was dropped (the monitor suspended the refinement) and the
                # noise has been withdrawn since: the catalog still holds every detection, so the track
                # is rebuilt from them and can be refined (and enter Gaussian mode) again
                if not self._rebuild(tr, list(range(n)), t_s, why="history"):
                    deleted.append(tr.id)
                    continue
            d2_of = getattr(tr.estimator, "audit_d2", None)
            if d2_of is None:
                continue
            self.n_audits += 1
            refused = self._refused_minority(d2_of, tr.measurements, n, limit)
            if refused is not None:
                if not self._rebuild(tr, [j for j in range(n) if j not in set(refused[0].tolist())], t_s):
                    deleted.append(tr.id)
                    continue
            audited.append(tr)
        if cfg.duplicate_probability > 0.0 and audited:
            self._delete_duplicates(audited, t_s, deleted)

    def _test_alarm(self, tr: Track, t_s: float, limit: float, deleted: list) -> None:
        """The monitor raised process noise on confirmed ``tr`` at this batch: before that reaction
        stands, test whether one (or a few) of its detections explain the alarm, as an orbit
        determination analyst would: every detection against the posterior *before* the alarm's update
        (``alarm_d2``: the deleted residual of each detection it fused, the predictive d2 of the new
        one).  Those beyond the chi-square(2) quantile of 1 - ``audit_probability`` are another
        object's when they are a minority (the audit's rule): they are released to the pending queue
        and the track is rebuilt from the others, without the process noise (event
        ``alarm_explained``).  Otherwise (none refused, or most of them: the dynamics, not a detection)
        the monitor's reaction stays."""
        n = tr.n_associated
        d2_of = getattr(tr.estimator, "alarm_d2", None)
        if d2_of is None or len(tr.measurements) != n:
            forget = getattr(tr.estimator, "forget_alarm", None)
            if forget is not None:
                forget()   # its detections are not all held here (resumed): the monitor's reaction stays
            return
        ran: list[bool] = []

        def tested(ms, **kw):   # counts the tests that ran (a None or a failure: not testable)
            d2 = d2_of(ms, **kw)
            ran.append(d2 is not None)
            return d2

        refused = self._refused_minority(tested, tr.measurements, n, limit)
        if ran and ran[0]:
            self.n_alarms_tested += 1
        else:
            self.n_alarms_untestable += 1
        if refused is not None:
            bad, d2 = refused
            worst = float(np.nanmax(d2[bad]))
            why = (f"the monitor's alarm (process noise raised) explained by {bad.size} of its {n} detections: d2 "
                   f"up to {worst:.3g} > {limit:.3g} against its posterior before the alarm (the chi-square(2) quantile "
                   f"of 1 - {self.config.audit_probability:g}), another object's")
            bad_set = set(bad.tolist())
            if self._rebuild(tr, [j for j in range(n) if j not in bad_set], t_s, why="alarm", message=why):
                self.n_alarms_explained += 1
            else:
                deleted.append(tr.id)

    def _refused_minority(self, d2_of, ms: list, n: int, limit: float) -> tuple[np.ndarray, np.ndarray] | None:
        """``(bad, d2)``: the indices of the ``n`` detections ``ms`` that ``d2_of`` (an estimator's
        ``audit_d2`` or ``alarm_d2``, edited up to ``n // 3 + 1``) puts beyond ``limit``, when they are a
        minority that leaves at least 3 (the track took other objects' detections: a wrong early
        pairing), with the d2 (n,); None otherwise (none refused; most of them refused: its
        posterior does not fit its own object, the monitor's business; not testable).  NaN: not
        testable, kept."""
        try:
            d2 = d2_of(ms, limit=limit, max_out=n // 3 + 1)
        except self._FAILURES:
            d2 = None
        if d2 is None:
            return None
        d2 = np.asarray(d2, dtype=float)
        bad = np.flatnonzero(d2 > limit)
        return (bad, d2) if 0 < bad.size <= n // 3 and n - bad.size >= 3 else None

    def _rebuild(self, tr: Track, keep: list[int], t_s: float, why: str = "split", message: str = "") -> bool:
        """A fresh estimator for ``tr`` (same id, a new stream) over its detections ``keep`` (time
        order); False (the track deleted) when that replay fails."""
        n_before = tr.n_associated
        keep_set = set(keep)
        dropped = [tr.observations[j] for j in range(n_before) if j not in keep_set]
        self._released += [(int(kb), int(i), tr.measurements[j]) for j, (kb, i) in enumerate(tr.observations)
                           if j not in keep_set and j < len(tr.measurements)]
        self._discard(tr)
        est = self.factory(tr.id, self._track_ss.spawn(1)[0])
        self._prepare(est, tr.status)
        obs, meas, used = [], [], []
        try:
            for j in keep:   # one update after another (each starts from the last), each by the executor
                self._farm_updates([(est, tr.measurements[j])])
                if est.update(tr.measurements[j]) is not False:
                    obs.append(tr.observations[j])
                    meas.append(tr.measurements[j])
                    used.append(j)
        except self._FAILURES:
            obs, meas, used = [], [], []
        tr.estimator = est
        forget = getattr(est, "forget_alarm", None)
        if forget is not None:
            forget()   # an alarm of the replay itself is the monitor's (tested once per batch)
        self.n_detections_released += len(dropped)
        if len(obs) < 3:
            used = []
        # nothing is lost: a kept detection the replay refused, or every kept one of a track the rebuild
        # deletes, goes back to the pending queue like a released one (the one a track was born of excepted)
        used_set = set(used)
        self._released += [(int(tr.observations[j][0]), int(tr.observations[j][1]), tr.measurements[j])
                           for j in keep if j not in used_set and j < len(tr.measurements)]
        if len(obs) < 3:
            self._delete(tr, "audit")
            return False
        tr.observations, tr.measurements, tr.audited = obs, meas, len(obs)
        if why == "history":
            self.n_history_rebuilt += 1
            tr.events.append({"event": "history_rebuilt", "update": self.n_updates, "t_s": t_s,
                              "message": f"refinement history dropped while the process noise was on, the noise "
                                         f"withdrawn since: rebuilt from its {len(obs)} detections"})
            return True
        if why == "alarm":
            tr.events.append({"event": "alarm_explained", "update": self.n_updates, "t_s": t_s,
                              "released": [list(o) for o in dropped],
                              "message": f"{message}; released to the pending queue, rebuilt from its other {len(obs)} "
                                         "without the process noise"})
            return True
        self.n_tracks_split += 1
        msg = (f"{len(dropped)} of its {n_before} detections refused by its own posterior (residual d2 over the "
               f"chi-square(2) quantile of 1 - {self.config.audit_probability:g}): another object's, taken in an "
               f"ambiguous early association; rebuilt from its other {len(obs)}")
        tr.events.append({"event": "split", "update": self.n_updates, "t_s": t_s, "released": [list(o) for o in dropped],
                          "message": msg})
        return True

    def _delete_duplicates(self, audited: list[Track], t_s: float, deleted: list) -> None:
        """Delete a confirmed track that is another's duplicate: their Gaussian states at ``t_s`` agree
        within the chi-square(6) quantile of 1 - ``duplicate_probability`` of their summed covariances
        (two estimates of one object from different detections); the one holding fewer detections
        goes (ties: the younger)."""
        from scipy.stats import chi2

        limit = float(chi2.isf(self.config.duplicate_probability, 6))
        others = [tr for tr in self.live("confirmed") if hasattr(tr.estimator, "gaussian_at")]
        g: dict = {}
        many = getattr(type(others[0].estimator), "gaussians_at", None) if others else None
        if many is not None and all(type(tr.estimator) is type(others[0].estimator) for tr in others):
            try:   # one propagation per epoch group
                g = dict(zip([tr.id for tr in others], many([tr.estimator for tr in others], t_s), strict=True))
            except self._FAILURES:
                g = {}
        for tr in others:
            if tr.id in g:
                continue
            try:
                g[tr.id] = cast(Any, tr.estimator).gaussian_at(t_s)
            except self._FAILURES:
                g[tr.id] = None
        ok = [tr for tr in others if g[tr.id] is not None]
        if len(ok) < 2:
            return
        X = np.stack([g[tr.id][0] for tr in ok])
        P = np.stack([g[tr.id][1] for tr in ok])
        index = {tr.id: n for n, tr in enumerate(ok)}
        for tr in audited:
            if not tr.alive or tr.id not in index:
                continue
            a = index[tr.id]
            dx = X - X[a]
            S = P + P[a]
            with np.errstate(invalid="ignore"):
                try:
                    d2 = np.einsum("ni,ni->n", dx, np.linalg.solve(S, dx[..., None])[..., 0])
                except np.linalg.LinAlgError:
                    continue
            d2[a] = np.inf
            for b in np.flatnonzero(d2 <= limit):
                other = ok[int(b)]
                if not other.alive or not tr.alive:
                    continue
                loser, keeper = ((tr, other) if (tr.n_associated, -tr.created_at_update)
                                 < (other.n_associated, -other.created_at_update) else (other, tr))
                loser.events.append({"event": "duplicate", "update": self.n_updates, "t_s": t_s,
                                     "message": f"duplicate of track {keeper.id} (state d2 {float(d2[b]):.3g} <= "
                                                f"{limit:.3g}); {loser.n_associated} detections against "
                                                f"{keeper.n_associated}"})
                self._delete(loser, "duplicate")
                deleted.append(loser.id)
                self.n_duplicates_deleted += 1

    def pending_as_json(self) -> dict:
        """The queue and its counters, JSON-ready (the catalog's ``catalog.json``)."""
        return {"batches": [r.as_json() for r in self.pending], "from_queue": self.n_births_from_queue,
                "late": self.n_late_detections, "dropped_age": self.n_births_dropped_age,
                "dropped_full": self.n_births_dropped_full}

    def restore_pending(self, d: dict | None) -> None:
        """Inverse of :meth:`pending_as_json` (None: an empty queue)."""
        d = d or {}
        self.pending = [PendingBatch.from_json(r) for r in d.get("batches", [])]
        self.n_births_from_queue = int(d.get("from_queue", 0))
        self.n_late_detections = int(d.get("late", 0))
        self.n_births_dropped_age = int(d.get("dropped_age", 0))
        self.n_births_dropped_full = int(d.get("dropped_full", 0))


    def _farm(self, ex, fn, work, prime) -> None:
        """``fn`` on every item of ``work`` ((key, item | None) pairs) by ``ex``; ``prime(key, item, result)``."""
        work = [(key, item) for key, item in work if item is not None]
        if not work:
            return
        results = ex.map(fn, [item for _, item in work])
        self._take_rebuilt(ex)   # before any session commits past the estimates a lost worker held
        for (key, item), res in zip(work, results, strict=True):
            prime(key, item, res)

    def _take_rebuilt(self, ex) -> None:
        """Record on each live track the rebuilds of its estimate the executor reports (a worker lost)."""
        take = getattr(ex, "take_rebuilt", None)
        entries = take() if take is not None else []
        if not entries:
            return
        by_filter = {id(f): tr for tr in self.live() if (f := getattr(tr.estimator, "filter", None)) is not None}
        for e in entries:
            tr = by_filter.get(e["filter_id"])
            if tr is None:
                continue   # an estimate of a track no longer alive
            how = e["from"]
            if how == "mixture":
                what = (f"rebuilt from the last committed mixture: {e.get('particles')} particles re-drawn from its "
                        f"{e.get('components')} component(s) (an approximation of the lost cloud: from here on the "
                        "track is consistent with, not identical to, an uninterrupted run)")
            elif how == "full state":
                what = "rebuilt from the full estimate this process held (its update's snapshot): nothing lost"
            else:
                what = "not rebuilt (no mixture or recovery stream): the track's next use of it fails"
            msg = f"resident state lost with worker {e['worker']}; {what}"
            tr.events.append({"event": "worker_lost", "update": self.n_updates, "estimate_update": e["n_updates"],
                              "t_s": e["t_s"], "worker": e["worker"], "rebuilt_from": how, "message": msg})
            self.n_rebuilt[how] = self.n_rebuilt.get(how, 0) + 1
            self.last_worker_loss = f"track {tr.id}: {msg}"


def _key(site: Site) -> tuple[float, float, float]:
    return (float(site.lat_deg), float(site.lon_deg), float(site.h_m))


#: a detection whose leverage on the posterior exceeds this (an eigenvalue of J P J^T in whitened
#: units) is not tested: its deleted residual would be the in-sample one amplified by more than 20x
MAX_LEVERAGE = 0.95


def residual_d2(r: np.ndarray, J: np.ndarray, P: np.ndarray, held_in: np.ndarray) -> np.ndarray:
    """The d2 of each detection against a Gaussian posterior (mean x, covariance ``P``, ECI km, km/s).

    ``r`` (n, 2): whitened residuals z - h(x) (over the noise sigma) of the posterior mean at each
    detection's epoch; ``J`` (n, 2, 6) their whitened Jacobians with respect to the state at the
    posterior's epoch; ``held_in`` (n,): the posterior fused that detection.  For a detection it fused,
    the **deleted residual** d2 = r^T (I - J P J^T)^-1 r: the residual of the posterior of the other
    detections, whose covariance is (I - J P J^T)^-1 in whitened units (for a linear model, exactly
    the d2 of a refit without it: the leave-one-out identity of least squares), so an
    own detection's d2 is chi-square(2) whatever its leverage.  (The in-sample residual against
    I + J P J^T, what the audit tested before, shrinks exactly where a foreign detection pulls the fit
    towards itself: a young track's few detections have leverage 0.4-0.9.)  NaN (not tested) where an
    eigenvalue of J P J^T exceeds :data:`MAX_LEVERAGE` (the posterior wider than that detection's
    own information: process noise, a non-Gaussian cloud).  For one it did not fuse, the predictive
    d2 = r^T (I + J P J^T)^-1 r.
    """
    r = np.asarray(r, dtype=float)
    J = np.asarray(J, dtype=float)
    held = np.asarray(held_in, dtype=bool)
    H = J @ P @ np.swapaxes(J, 1, 2)
    H = 0.5 * (H + np.swapaxes(H, 1, 2))
    eye = np.eye(2)
    S = np.where(held[:, None, None], eye - H, eye + H)
    out = np.einsum("ni,ni->n", r, np.linalg.solve(S, r[..., None])[..., 0])
    lev = np.linalg.eigvalsh(H)[:, -1]
    out[held & ~(lev <= MAX_LEVERAGE)] = np.nan
    return out


#: the audit's weak prior: the filter's own covariance times this (variance; 10x its sigma), centred on its
#: mean.  It only regularises directions the detections do not observe; the detections' information
#: counted twice (they are in the filter's covariance too) makes the audit's covariance at most
#: 1 / AUDIT_PRIOR_INFLATION smaller than the exact least-squares one: the safe side (a smaller d2).
#: That assumes the filter's covariance is not narrower than the detections' own least-squares one; a
#: collapsed covariance (a model mismatch the monitor has not caught) makes this prior strong.
AUDIT_PRIOR_INFLATION = 100.0


def detections_posterior(r: np.ndarray, J: np.ndarray, P: np.ndarray, held_in: np.ndarray,
                         prior_inflation: float = AUDIT_PRIOR_INFLATION) -> tuple[np.ndarray, np.ndarray]:
    """The information posterior of the detections a track holds, for its audits: ``(r', P')``.

    ``r`` (n, 2), ``J`` (n, 2, 6): whitened residuals and Jacobians of the filter's mean (as in
    :func:`residual_d2`); ``P`` (6, 6): the filter's covariance (ECI km, km/s); ``held_in`` (n,): the
    detections it fused.  The filter's ``P`` is deliberately wider than those detections' information
    (the refinement's covering and widening), and :func:`residual_d2`'s leave-one-out identity holds
    only for the exact least-squares posterior: with ``c`` P it over-corrects (false splits 0.1-0.3 %
    per audit at c = 1.25, 1-6 % at c = 2 on a linear Monte Carlo, docs/CATALOG.md).  So the audit's
    covariance is built from the held detections' own Jacobians, ``P' = (W^-1 + sum J^T J)^-1``
    with the weak prior ``W = prior_inflation P`` about the filter's mean, and the mean is moved by
    one Gauss-Newton step ``dx = P' sum J^T r`` (``r' = r - J dx`` for every detection): for a linear
    model exactly the least-squares fit of the held detections (with that prior), so each held
    detection's deleted residual against ``(r', P')`` is the refit without it.  Computed in the
    coordinates ``x = L y`` (``P = L L^T``), where the prior is ``I / prior_inflation``: no inversion of
    a covariance spanning km and mm/s."""
    r = np.asarray(r, dtype=float)
    J = np.asarray(J, dtype=float)
    held = np.asarray(held_in, dtype=bool)
    P = 0.5 * (np.asarray(P, dtype=float) + np.asarray(P, dtype=float).T)
    w, V = np.linalg.eigh(P)
    w = np.maximum(w, max(float(w[-1]), 0.0) * 1e-15)
    L = V * np.sqrt(w)
    Jy = J[held] @ L                                                   # (k, 2, 6)
    A = np.eye(6) / float(prior_inflation) + np.einsum("kai,kaj->ij", Jy, Jy)
    A = 0.5 * (A + A.T)
    Ai = np.linalg.inv(A)
    dy = Ai @ np.einsum("kai,ka->i", Jy, r[held])
    P_a = L @ Ai @ L.T
    return r - J @ (L @ dy), 0.5 * (P_a + P_a.T)


def edited_d2(r: np.ndarray, J: np.ndarray, P: np.ndarray, held_in: np.ndarray, limit: float,
              max_out: int) -> np.ndarray:
    """:func:`residual_d2` with the orbit determination analyst's editing, one detection at a time: the
    largest d2 beyond ``limit`` is removed from the posterior (linearised: the mean moves by
    -P J_j^T (I - J_j P J_j^T)^-1 r_j, the covariance grows by P J_j^T (I - J_j P J_j^T)^-1 J_j P, the
    exact downdate of a linear model) and the others are tested again against it, at most
    ``max_out`` times.  Returns per detection its d2 when it was removed (> ``limit``), the others'
    against the posterior without the removed ones.  Why one at a time: a foreign detection pulls
    the fit towards itself, so against the posterior that holds it, own detections of a short arc
    can look refused too (the deleted residuals of 6 detections for 6 unknowns share the pull)."""
    r = np.array(r, dtype=float)
    J = np.asarray(J, dtype=float)
    P = np.array(P, dtype=float)
    held = np.asarray(held_in, dtype=bool)
    n = r.shape[0]
    active = np.ones(n, dtype=bool)
    removed = np.full(n, np.nan)
    d2 = residual_d2(r, J, P, held)
    for _ in range(max(0, int(max_out))):
        d2 = residual_d2(r, J, P, held)
        d2[~active] = np.nan
        if not np.any(d2 > limit):
            break
        j = int(np.nanargmax(d2))
        removed[j], active[j] = d2[j], False
        if held[j]:
            Jj = J[j]
            G = np.linalg.solve((np.eye(2) - Jj @ P @ Jj.T).T, (P @ Jj.T).T).T   # P J^T (I - J P J^T)^-1
            dx = -G @ r[j]
            r = r - J @ dx
            P = P + G @ Jj @ P
            P = 0.5 * (P + P.T)
    else:
        d2 = residual_d2(r, J, P, held)
    out = np.where(active, d2, removed)
    return out


def _same_measurement(a: AnglesMeasurement, b: AnglesMeasurement) -> bool:
    return a is b or (a.t_s == b.t_s and a.kind == b.kind and a.site == b.site and np.array_equal(a.z, b.z))


def predicted_measurement_of(filt: Filter, st: FilterState, t_s: float, site: Site | None,
                             rng: np.random.Generator, n_particles: int = 1000) -> PredictedMeasurement | None:
    """A track's predicted measurement density at ``t_s`` (s) from ``site`` (None: the sensor's).

    Propagates a random subset of ``n_particles`` posterior particles (drawn from ``rng``, keep it
    apart from the filter's stream) to ``t_s`` and forms each component's predicted measurement
    from its propagated particles (:func:`hpgm_ros.filters.gating.predicted_measurements`).
    None without an estimate or when no component keeps 7 particles.
    """
    if st.particles is None or st.labels is None or st.mixture is None:
        return None
    n = st.particles.shape[0]
    idx = rng.choice(n, size=min(n, int(n_particles)), replace=False)
    X, lab = st.particles[idx], st.labels[idx]
    cfg, sensor = filt.config, filt.sensor
    if st.t_s is not None and t_s != st.t_s:
        prop = propagate_eci(X, st.t_s, t_s, filt.dynamics, rtol=cfg.rtol, atol=cfg.atol, backend=cfg.propagator)
        X, lab = prop.states_eci[prop.ok], lab[prop.ok]
    comps, counts = np.unique(lab, return_counts=True)
    comps = comps[counts >= 7]                      # enough for a 2x2 spread and a mean
    w = np.array([st.mixture.weights[c] if c < st.mixture.n_components else 0.0 for c in comps])
    if comps.size == 0 or not w.sum() > 0.0:
        return None
    keep = np.isin(lab, comps)
    X, lab = X[keep], np.searchsorted(comps, lab[keep])
    means = np.stack([X[lab == i].mean(axis=0) for i in range(comps.size)])
    covs = np.stack([np.cov(X[lab == i].T) for i in range(comps.size)])
    mix = GaussianMixture.from_components(w / w.sum(), means, covs, regularize=True)
    z_hat, Pzz = predicted_measurements(mix, t_s, np.zeros(2), sensor, X, lab, site=site)
    return PredictedMeasurement(mix.weights, z_hat, Pzz)


_TASK_FAILURES = (RuntimeError, ValueError, ArithmeticError, np.linalg.LinAlgError)


def compute_prediction(item) -> tuple:
    """``item`` = (filter, state, predict generator state, t_s, site, n_particles, gaussian):
    ``("ok", PredictedMeasurement | None, generator state after)`` or ``("error", exception)``."""
    filt, st, rng_state, t_s, site, n, gaussian = item
    rng = generator_at(rng_state)
    try:
        if gaussian:
            pm = predict_gaussian_measurement(filt, st, t_s, site)
        else:
            pm = predicted_measurement_of(filt, st, t_s, site, rng, n)
    except _TASK_FAILURES as exc:
        return ("error", exc)
    return ("ok", pm, rng.bit_generator.state)


def compute_update(item) -> tuple:
    """``item`` = (filter, state, measurement, filter generator state): ``("ok", new state, StepInfo,
    generator state after, Gaussian updates, returns to particles)`` of ``filter.update`` (the
    counters of a :class:`~hpgm_ros.tracking.gaussian_mode.GaussianModeFilter`, else 0), or
    ``("error", exception)`` (the local re-run raises it again)."""
    filt, st, meas, rng_state = item
    rng = generator_at(rng_state)
    g0, r0 = getattr(filt, "n_gaussian", 0), getattr(filt, "n_returns", 0)
    try:
        new, info = filt.update(st, meas, rng)
    except Exception as exc:  # noqa: BLE001 - re-raised by the local run, under the session's custody policy
        return ("error", exc)
    return ("ok", new, info, rng.bit_generator.state, getattr(filt, "n_gaussian", 0) - g0,
            getattr(filt, "n_returns", 0) - r0)


class SessionTrack:
    """A :class:`TrackEstimator` over one :class:`~hpgm_ros.tracking.session.TrackingSession`.

    Every track runs the loop the single-target ``tracker`` node and ``experiment`` run (epoch
    ordering, duplicates, the filter's gate when it has one, custody, persistence behind
    ``store``).  ``update`` submits the observation (UTC stamp ``epoch_unix_s + t_s`` unless
    given) and processes the session's queue (after a restart that also replays what its journal
    held); it returns True when the observation was fused, False when the session did not use it
    (duplicate, older than the estimate, gated, refused by a numerical fault: a miss for the
    manager), and raises :class:`~hpgm_ros.filters.faults.CustodyLost` when the session lost
    custody (re-initialised from the prior, reset, or the update failed): the manager deletes the
    track and the observation may start a new one.  ``predict_measurement`` is
    :func:`predicted_measurement_of` on the session's estimate with a generator of its own.

    Streams: ``seed.spawn(2)``: the filter's generator (the session's; replaced by the saved one
    on a resume) and the prediction's; child :data:`RECOVERY_CHILD` of ``seed`` (the filter's
    ``recovery_seed``) re-draws an estimate from its mixture if the worker holding it is lost.

    Gaussian mode (``filt`` a :class:`~hpgm_ros.tracking.gaussian_mode.GaussianModeFilter`): before
    each update the filter is told whether the session's committed records allow a Gaussian update
    (:func:`~hpgm_ros.tracking.gaussian_mode.gaussian_eligible`) and reads the session's monitor;
    a Gaussian-mode estimate predicts its measurement from its sigma points (no particles drawn).
    Only a track the manager has confirmed (``confirmed``, set by :meth:`TrackManager.process`)
    takes Gaussian-mode updates.
    """

    def __init__(self, filt: Filter, seed: np.random.SeedSequence, predict_particles: int = 1000, *,
                 store=None, config: SessionConfig | None = None, log=None, epoch_unix_s: float | None = None,
                 on_close: Callable[[], None] | None = None):
        if predict_particles < 50:
            raise ValueError(f"predict_particles must be >= 50, got {predict_particles}")
        self.seed = seed
        f_ss, p_ss = seed.spawn(2)
        if isinstance(filt, GaussianModeFilter):   # the filter an executor farms (update_item)
            # the track's third stream (child 2 of its seed, never spawned from): draws of an estimate
            # rebuilt from its mixture after the worker that held its particles was lost (tracking/resident.py)
            filt.recovery_seed = np.random.SeedSequence(
                seed.entropy, spawn_key=tuple(seed.spawn_key) + (RECOVERY_CHILD,), pool_size=seed.pool_size)
        self.session = TrackingSession(filt, np.random.default_rng(f_ss), config=config or SessionConfig(),
                                       store=store, log=log if log is not None else _QUIET,
                                       epoch_unix_s=epoch_unix_s)
        self._predict_rng = np.random.default_rng(p_ss)
        self.predict_particles = int(predict_particles)
        self.last: StepResult | None = None
        self._on_close = on_close
        self._primed_prediction: tuple | None = None
        #: the estimate before an update at which the monitor raised process noise (``take_alarm``)
        self._alarm_prior: FilterState | None = None
        #: the detection of that update (the first one ``_alarm_prior`` did not fuse)
        self._alarm_measurement: AnglesMeasurement | None = None
        #: audits against the detections' own least-squares posterior (:func:`detections_posterior`);
        #: False: against the filter's covariance, as before
        self.audit_exact = True
        #: set by the manager: only a confirmed track may run Gaussian-mode updates
        self.confirmed = False
        #: set by the manager: its executor takes Gaussian-mode work too (``ResidentExecutor.farm_gaussian``)
        self.farm_gaussian = False
        if isinstance(filt, GaussianModeFilter):
            filt.monitor = self.session.monitor

    @staticmethod
    def of(track: Track) -> "SessionTrack":
        """``track.estimator`` of a manager whose factory makes SessionTracks (the catalog's, the
        multi-target experiment's)."""
        return cast(SessionTrack, track.estimator)

    @property
    def filter(self) -> Filter:
        return self.session.filter

    @property
    def state(self) -> FilterState:
        return self.session.state

    def update(self, measurement: AnglesMeasurement, stamp_unix_s: float | None = None) -> bool:
        s = self.session
        stamp = s.epoch_unix_s + float(measurement.t_s) if stamp_unix_s is None else float(stamp_unix_s)
        before, quiet = s.state, s.monitor.q_km2_s3 <= 0.0
        receipt = s.submit(measurement, stamp, now_monotonic=-math.inf)
        used = False
        filt = s.filter
        while True:
            if isinstance(filt, GaussianModeFilter):
                filt.allow_gaussian = self._gaussian_allowed(filt)
            r = s.process_next(math.inf)
            if r is None:
                break
            self.last = r
            if r.outcome in ("reinitialised", "reset", "failed"):
                raise CustodyLost(f"track session: {r.outcome}: {r.message}")
            used = r.outcome == "updated" and abs(r.t_s - float(measurement.t_s)) <= 1e-9
        if used and quiet and s.monitor.q_km2_s3 > 0.0 and self.confirmed:
            self._alarm_prior = before   # the monitor's alarm raised process noise at this update
            self._alarm_measurement = measurement
        return receipt.accepted and used

    def _gaussian_allowed(self, filt: GaussianModeFilter) -> bool:
        """Confirmed, and the session's records allow it or the estimate is a Gaussian-mode one (its
        previous update was: a resumed session, whose records are not persisted, continues the same
        way; the monitor's last verdict, which is persisted, still decides in the filter)."""
        s = self.session
        return self.confirmed and (filt.is_gaussian_state(s.state) or gaussian_eligible(s.history[-64:], filt.gaussian))

    # ---------------------------------------------------------------- parallel seam (tracking/parallel.py)
    def prediction_item(self, t_s: float, site: Site | None) -> tuple | None:
        """The argument of :func:`compute_prediction` for this track now (None for a Gaussian-mode
        estimate: its prediction is computed in place)."""
        filt, st = self.session.filter, self.session.state
        gaussian = isinstance(filt, GaussianModeFilter) and filt.is_gaussian_state(st)
        if gaussian and not self.farm_gaussian:
            return None   # a few milliseconds of sigma points: cheaper here than a round trip to a worker
        return (filt, st, self._predict_rng.bit_generator.state, float(t_s), site, self.predict_particles, gaussian)

    def prime_prediction(self, t_s: float, site: Site | None, result: tuple) -> None:
        """The next :meth:`predict_measurement` at ``t_s`` from ``site`` of the current estimate returns
        ``result`` (of :func:`~hpgm_ros.tracking.parallel.compute_prediction`)."""
        ok = isinstance(result, tuple) and (
            (len(result) == 3 and result[0] == "ok" and isinstance(result[2], dict)
             and (result[1] is None or isinstance(result[1], PredictedMeasurement)))
            or (len(result) == 2 and result[0] == "error" and isinstance(result[1], Exception)))
        if not ok:   # malformed: computed in place
            return
        self._primed_prediction = (float(t_s), site, self.session.state, self._predict_rng.bit_generator.state, result)

    def update_item(self, measurement: AnglesMeasurement) -> tuple | None:
        """The argument of :func:`~hpgm_ros.tracking.parallel.compute_update` for the filter update
        ``update(measurement)`` will ask for (None when the session has other work queued, its
        filter cannot be primed or the update is a Gaussian-mode one: then it is computed in place)."""
        s = self.session
        filt = s.filter
        if not isinstance(filt, GaussianModeFilter) or s.queue_depth:
            return None
        filt.allow_gaussian = self._gaussian_allowed(filt)
        if not self.farm_gaussian and filt.allow_gaussian and filt.is_gaussian_state(s.state):
            return None   # a Gaussian-mode update: cheaper here unless the executor keeps estimates resident
        return (filt, s.state, measurement, s.rng.bit_generator.state)

    def prime_update(self, item: tuple, result: tuple) -> None:
        """Prime the filter with ``result`` of :func:`~hpgm_ros.tracking.parallel.compute_update` on ``item``."""
        if not (isinstance(result, tuple) and len(result) == 6 and result[0] == "ok"
                and isinstance(result[1], FilterState) and isinstance(result[2], StepInfo)
                and isinstance(result[3], dict)):
            return   # an error (the local run raises it again) or a malformed result: computed in place
        filt, st, meas, rng_before = item
        filt.prime(st, meas, rng_before, (result[1], result[2]), result[3], result[4], result[5])

    def predict_measurement(self, t_s: float, site: Site | None) -> PredictedMeasurement | None:
        filt, st = self.session.filter, self.session.state
        p, self._primed_prediction = self._primed_prediction, None
        if (p is not None and p[0] == float(t_s) and p[1] == site and p[2] is st
                and p[3] == self._predict_rng.bit_generator.state):
            res = p[4]
            if res[0] != "ok":
                raise res[1]
            self._predict_rng.bit_generator.state = res[2]
            return res[1]
        if isinstance(filt, GaussianModeFilter) and filt.is_gaussian_state(st):
            return predict_gaussian_measurement(filt, st, t_s, site)
        return predicted_measurement_of(self.session.filter, self.session.state, t_s, site, self._predict_rng,
                                        self.predict_particles)

    def audit_d2(self, measurements, limit: float | None = None, max_out: int = 0) -> np.ndarray | None:
        """Per measurement (ascending epochs, none after the estimate's, all fused into it), the
        deleted residual's d2 against the current posterior carried back to its epoch
        (:func:`residual_d2`: what the posterior of the *other* detections predicts for it, chi-square(2)
        for a detection of this object); with ``limit``, edited one at a time (:func:`edited_d2`, at
        most ``max_out`` removed).  The posterior is the detections' own least-squares fit about the
        moment-matched mean (:func:`detections_posterior`; ``audit_exact`` False, or the process noise
        on: the filter's covariance).  None without an estimate or when the mean's propagation fails."""
        st = self.session.state
        ms = list(measurements)
        if st.mixture is None or st.t_s is None or not ms or any(m.t_s > st.t_s for m in ms):
            return None
        mean, cov = st.mixture.moment_match()
        # with the process noise on, the deterministic least-squares fit is not the model: the filter's
        # covariance, as before (its detections then mostly exceed MAX_LEVERAGE: not tested)
        exact = self.audit_exact and self.session.monitor.q_km2_s3 <= 0.0
        return self._d2_against(mean, cov, float(st.t_s), ms, np.ones(len(ms), dtype=bool), limit, max_out, exact)

    def _d2_against(self, mean, cov, t_s: float, ms: list, held_in: np.ndarray, limit: float | None,
                    max_out: int, exact: bool = False) -> np.ndarray | None:
        from hpgm_ros.filters.refine import history_residuals

        filt = self.session.filter
        r2s, J2s = [], []
        for part in (ms[:int(np.sum(held_in))], ms[int(np.sum(held_in)):]):   # those fused, then those after t_s
            if not part:
                continue
            r, J, ok = history_residuals(np.asarray(mean)[None], t_s, part, filt.sensor, rtol=filt.config.rtol,
                                         atol=filt.config.atol, dynamics=filt.dynamics, model_for=filt.sensor_for)
            if not ok[0]:
                return None
            r2s.append(r[0].reshape(-1, 2))
            J2s.append(J[0].reshape(-1, 2, 6))
        r2, J2 = np.concatenate(r2s), np.concatenate(J2s)
        if exact:   # the detections' own least-squares posterior, not the filter's wider covariance
            r2, cov = detections_posterior(r2, J2, cov, held_in)
        if limit is None:
            return residual_d2(r2, J2, cov, held_in)
        return edited_d2(r2, J2, cov, held_in, float(limit), max_out)

    def take_alarm(self) -> bool:
        """True once after an update at which the monitor's alarm raised process noise on an estimate
        that had none (:meth:`alarm_d2` then tests the detections against the estimate before it)."""
        return self._alarm_prior is not None

    def forget_alarm(self) -> None:
        self._alarm_prior, self._alarm_measurement = None, None

    def alarm_d2(self, measurements, limit: float | None = None, max_out: int = 0) -> np.ndarray | None:
        """Per measurement (ascending epochs, the last the one of the alarm's update), its d2 against the
        posterior *before* the update at which the monitor raised process noise (no noise in it): the
        deleted residual (:func:`residual_d2`) of every detection that posterior fused, the predictive
        d2 of those after it (edited as in :meth:`audit_d2` with ``limit``).  None (and the alarm
        forgotten) when there was no such alarm, the measurements are not the ones it fused, or a
        propagation fails."""
        st, self._alarm_prior = self._alarm_prior, None
        ms = list(measurements)
        if st is None or st.mixture is None or st.t_s is None or not ms:
            return None
        # held in: the detections before the alarm's own (fused in time order, all of them into st); a
        # detection at the estimate's epoch from another site was not fused when it is the alarm's
        at, self._alarm_measurement = self._alarm_measurement, None
        k = next((j for j in range(len(ms) - 1, -1, -1) if at is not None and _same_measurement(ms[j], at)), None)
        if k is None:
            return None
        held_in = np.arange(len(ms)) < k
        if not held_in.any() or any(m.t_s > st.t_s for m in ms[:k]):
            return None
        mean, cov = st.mixture.moment_match()   # before the alarm: no process noise in it
        return self._d2_against(mean, cov, float(st.t_s), ms, held_in, limit, max_out, self.audit_exact)

    def gaussian_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The moment-matched posterior carried to ``t_s`` (mean by the filter's dynamics, covariance
        by its state transition matrix): ECI km, km/s; None without an estimate."""
        st, filt = self.session.state, self.session.filter
        if st.mixture is None or st.t_s is None:
            return None
        mean, cov = st.mixture.moment_match()
        if float(t_s) == float(st.t_s):
            return mean, cov
        p = propagate_eci(mean[None], float(st.t_s), float(t_s), filt.dynamics, rtol=filt.config.rtol,
                          atol=filt.config.atol, stm=True)
        if not p.ok[0] or p.stm_eci is None:
            return None
        F = p.stm_eci[0]
        return p.states_eci[0], F @ cov @ F.T

    def history_lost(self, n_detections: int) -> bool:
        """The refinement history no longer holds the detections this track fused (the monitor dropped
        it while it suspended the refinement) although the process noise is withdrawn and the
        refinement no longer suspended: the refinement would refuse every fit from here on."""
        s = self.session
        filt, st, mon = s.filter, s.state, s.monitor
        if not filt.schedule.keeps_history or st.mixture is None or mon.q_km2_s3 > 0.0 or mon.refinement_suspended:
            return False
        # a history prior that counts the updates missing from the history (a re-acquisition's) keeps the fit going
        held = len(st.history) + (st.history_prior.n_observations if st.history_prior is not None else 0)
        return (len(st.history) < min(int(n_detections), filt.config.refine.max_history)
                and (st.history_prior is None or st.n_updates > held))

    @staticmethod
    def gaussians_at(tracks, t_s: float) -> list:
        """:meth:`gaussian_at` of every one of ``tracks`` (SessionTracks of one filter configuration),
        the means of one epoch propagated together."""
        out: list = [None] * len(tracks)
        groups: dict = {}
        for n, est in enumerate(tracks):
            st = est.session.state
            if st.mixture is None or st.t_s is None:
                continue
            mean, cov = st.mixture.moment_match()
            groups.setdefault(float(st.t_s), []).append((n, mean, cov))
        if not tracks:
            return out
        filt = tracks[0].session.filter
        for t0, items in groups.items():
            if t0 == float(t_s):
                for n, mean, cov in items:
                    out[n] = (mean, cov)
                continue
            p = propagate_eci(np.stack([m for _, m, _ in items]), t0, float(t_s), filt.dynamics,
                              rtol=filt.config.rtol, atol=filt.config.atol, stm=True)
            stm = p.stm_eci
            for k, (n, _m, cov) in enumerate(items):
                if p.ok[k] and stm is not None:
                    F = stm[k]
                    out[n] = (p.states_eci[k], F @ cov @ F.T)
        return out

    def close(self) -> None:
        """Close the session's store; then ``on_close`` (e.g. remove a deleted track's files)."""
        self.session.close()
        if self._on_close is not None:
            self._on_close()
            self._on_close = None


class _Quiet:
    """A logger that drops debug/info (a catalog of many tracks would flood the log) and keeps warnings."""

    def __init__(self):
        self._log = logging.getLogger("hpgm_ros.track")

    def debug(self, msg):
        pass

    info = debug

    def warning(self, msg):
        self._log.debug(msg)

    def error(self, msg):
        self._log.warning(msg)


_QUIET = _Quiet()
