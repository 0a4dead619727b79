"""One tracking loop, transport-free: what the ``tracker`` node and the offline studies both run.

A :class:`TrackingSession` owns everything around :meth:`hpgm_ros.filters.hpgm.Filter.update`
(docs/NODES.md, "Validation, gating and custody" and "Persistence and restarts"):

* **Ordering.** :meth:`~TrackingSession.submit` journals an accepted observation and queues it by
  its *epoch* (a heap), not by arrival; :meth:`~TrackingSession.process_next` takes the earliest
  one once it has waited ``reorder_delay_s`` (so a late earlier epoch overtakes).
* **Duplicates** (counted in ``n_duplicates``, never fused): an exact copy (same content id,
  :func:`~hpgm_ros.tracking.persistence.observation_id`) of an observation queued or recently
  processed, at receipt; an epoch within ``duplicate_tolerance_s`` of the epoch already fused; a
  repeat of the epoch and angles of the last observation the gate or a fault refused.
* **Time.** An observation older than the estimate is refused (``old``, streak + 1) unless it is
  more than ``reset_on_time_jump_s`` (> 0) older, which restarts from the prior;
  ``custody.max_streak`` consecutive far old ones (more than min(jump threshold, ``max_gap_s``)
  before the estimate) with consistent epochs lose custody and re-initialise from the prior at
  their epochs. A forward jump beyond :func:`~hpgm_ros.tracking.custody.jump_threshold_s` (20 x the
  cadence, at least 1 h) is *held* until the next observation confirms it (both fused in epoch
  order) or not (refused as ``jump``) (docs/NODES.md, "Forward jumps and old runs").
* **Cheap checks at receipt** (before the journal's fsync): ``overflow`` (``max_queue``), a stamp
  more than ``max_future_s`` ahead of the receiving clock (``future``; only with a ``clock``), exact
  copies and the fused epoch (duplicates), certainly-old and certainly-gap epochs.
* **Reversible jumps.** A confirmed forward jump keeps the pre-jump estimate (state, random state,
  custody, cadence); while the stream after the jump spans no more than the jump threshold (a
  custody loss meanwhile keeps it), an
  observation between the pre-jump epoch and the jump that the pre-jump estimate accepts (the true
  stream returning) rolls the jump back: the jumped observations are refused as ``jump`` and this
  one is fused on the pre-jump estimate (docs/NODES.md, "Forward jumps and old runs").
* **Refusals draw nothing**: a step that is not committed restores the filter generator's state.
* **Gating and custody**: :func:`~hpgm_ros.tracking.custody.guarded_update`; after a custody loss
  the session is ``reacquiring`` until it leaves PGM-II again.
* **Characteristic bounds** (:meth:`~TrackingSession.submit_bounds`) named in ``fuse`` are fused
  exactly once: at the first update if they are there, otherwise at the next update after they
  arrive; bounds no particle satisfies are refused (``inconsistent``) and dropped; bounds arriving
  after fusing are ignored (but kept while none were: a custody re-initialisation fuses them again).
* **Counters** by refusal reason (:mod:`hpgm_ros.tracking.reasons`).
* **Persistence** behind a :class:`~hpgm_ros.tracking.store.Store`: the journal before queueing,
  a snapshot after every committed update (with the counters, custody bookkeeping and recent
  ids), journal entries dropped once two snapshots contain them, resume + replay at start.
* **Metrics**, once per update with a posterior (:class:`~hpgm_ros.filters.metrics.StepMetrics`),
  from a generator separate from the filter's; the truth, when known, comes from ``truth_at``.

Threads: :meth:`submit` / :meth:`submit_bounds` / :meth:`refuse` may be called from one thread
(subscription callbacks) while another calls :meth:`process_next` (the worker); one condition
lock (:attr:`lock`) guards the state and is notified whenever something is queued. The filter
update itself runs outside the lock.

Pure numpy (no rclpy, no message types): logging goes to any object with ``debug``, ``info``,
``warning`` and ``error`` (an rclpy logger, a :mod:`logging` logger).
"""
from __future__ import annotations

import copy
import heapq
import itertools
import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.hpgm import Filter, FilterState, StepInfo
from hpgm_ros.filters.metrics import StepMetrics, step_metrics
from hpgm_ros.filters.priors import UniformCharacteristics
from hpgm_ros.filters.refine import HistoryPrior
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.custody import (
    CADENCE_GAPS,
    CustodyConfig,
    CustodyState,
    GuardedStep,
    consistent_epochs,
    guarded_update,
    jump_threshold_s,
    still_reacquiring,
)
from hpgm_ros.tracking.monitor import (
    DOF_PER_UPDATE,
    Innovation,
    ModelMonitor,
    MonitorConfig,
    MonitorVerdict,
    burn_covariance,
    inflate_state,
    snc_start_covariance,
    widen_state,
)
from hpgm_ros.tracking.persistence import (
    JournalEntry,
    Snapshot,
    config_fingerprint,
    describe_epoch,
    observation_id,
    rng_from_state,
)
from hpgm_ros.tracking.reasons import BOUNDS_REASONS, OBSERVATION_REASONS, WarningLimiter
from hpgm_ros.tracking.store import MemoryStore, Store

__all__ = ["SessionConfig", "Receipt", "UpdateRecord", "StepResult", "SessionStatus", "TrackingSession",
           "RECENT_IDS"]

#: Processed observation ids remembered (and saved) to recognise duplicates.
RECENT_IDS = 4096


@dataclass(frozen=True)
class SessionConfig:
    """The session's policies (the node's parameters of the same names, docs/NODES.md).

    ``duplicate_tolerance_s``: epochs this close are the same epoch, s. ``reset_on_time_jump_s``:
    restart from the prior for an observation this much older than the estimate, s (0 = never).
    ``custody``: streak and gap limits of :func:`guarded_update`. ``metrics_samples``: posterior
    draws for the Monte Carlo entropy and the truth's HPD level. ``max_queue``: observations held
    in the queue at most; one more is refused as ``overflow`` (not journaled). ``monitor``: the
    model-adequacy monitor's settings (:mod:`hpgm_ros.tracking.monitor`). ``max_future_s``: an
    observation stamped more than this after the session's ``clock`` is refused as ``future`` before
    it is journaled, s (0, or no clock: no limit).
    """

    duplicate_tolerance_s: float = 1e-3
    reset_on_time_jump_s: float = 0.0
    custody: CustodyConfig = CustodyConfig()
    metrics_samples: int = 5000
    max_queue: int = 10000
    monitor: MonitorConfig = MonitorConfig()
    max_future_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.max_future_s >= 0.0:
            raise ValueError(f"max_future_s must be >= 0 (0 = no limit), got {self.max_future_s}")
        if not self.duplicate_tolerance_s >= 0.0 or not self.reset_on_time_jump_s >= 0.0:
            raise ValueError("duplicate_tolerance_s and reset_on_time_jump_s must be >= 0")
        if int(self.metrics_samples) != self.metrics_samples or self.metrics_samples < 2:
            raise ValueError(f"metrics_samples must be an int >= 2, got {self.metrics_samples}")
        if int(self.max_queue) != self.max_queue or self.max_queue < 1:
            raise ValueError(f"max_queue must be an int >= 1, got {self.max_queue}")


@dataclass(frozen=True)
class Receipt:
    """What :meth:`TrackingSession.submit` did: ``status`` "accepted" (queued), "duplicate" or
    "refused"; ``reason`` (a refusal reason, or "" ) and one line saying why."""

    status: str
    reason: str = ""
    message: str = ""

    @property
    def accepted(self) -> bool:
        return self.status == "accepted"


@dataclass(frozen=True)
class UpdateRecord:
    """What one update with a posterior produced (kept in :attr:`TrackingSession.history`)."""

    info: StepInfo
    stamp: float
    mean: np.ndarray
    cov: np.ndarray
    std_enu: np.ndarray
    entropy: float
    nees: float
    truth_hpd: float
    #: the model-adequacy monitor's verdict at this update (:mod:`hpgm_ros.tracking.monitor`)
    monitor: MonitorVerdict | None = None


@dataclass(frozen=True)
class StepResult:
    """The outcome of one :meth:`TrackingSession.process_next`.

    ``outcome``: "updated" / "reinitialised" (a new estimate), "gated", "refused" (numerical or
    gap), "reset" (custody lost and the re-initialisation failed: the prior), "old", "duplicate",
    "failed" (the update raised) or "interrupted" (it raised while shutting down).
    ``state``: the session's estimate after the step; ``info`` the update's StepInfo (None when no
    update ran); ``metrics`` (None without a posterior); ``record``: set when there is something
    to publish; ``n_obs_accepted`` / ``n_obs_rejected``: counts for the published FilterInfo;
    ``monitor``: the model-adequacy verdict of a committed update (None otherwise).
    """

    outcome: str
    t_s: float
    stamp_unix_s: float
    state: FilterState
    info: StepInfo | None = None
    metrics: StepMetrics | None = None
    record: UpdateRecord | None = None
    reason: str = ""
    message: str = ""
    n_obs_accepted: int = 0
    n_obs_rejected: int = 0
    metrics_runtime_s: float = math.nan
    monitor: MonitorVerdict | None = None

    @property
    def publish(self) -> bool:
        return self.record is not None


@dataclass(frozen=True)
class SessionStatus:
    """A consistent copy of the counters and custody state (for diagnostics)."""

    queue_depth: int
    busy: bool
    n_received: int
    n_rejected: int
    n_failed: int
    n_duplicates: int
    n_bounds_received: int
    n_updates: int
    last: UpdateRecord | None
    fused_at: int | None
    have_bounds: bool
    last_reject: str
    rejected: dict
    bounds_rejected: dict
    last_bounds_reject: str
    custody: CustodyState
    custody_config: CustodyConfig
    reacquiring: bool
    last_custody_loss: str
    last_gate_d2: float
    last_update_monotonic: float | None
    state_file: str | None
    resumed_from: dict | None
    last_save: dict | None
    n_save_failed: int
    n_journal_failed: int
    persist_error: str
    journal_pending: int
    jump_pending: str = ""
    #: the model-adequacy monitor's last verdict (None before the first update)
    monitor: MonitorVerdict | None = None
    n_rollbacks: int = 0
    jump_probation: str = ""


@dataclass
class _PreJump:
    """What a confirmed forward jump replaced (kept while the jump is on probation)."""

    state: FilterState
    rng_state: Mapping[str, Any]
    custody: CustodyState
    fused_gaps: list
    gaps_seen: int
    fused_at: int | None
    last_refused: tuple | None
    t_jump: float  # epoch of the first jumped observation, s
    t_last_jump: float  # epoch of the last confirmed jump while on probation, s
    threshold_s: float  # the jump threshold when it was confirmed, s
    n_fused: int = 0  # observations fused since (the jumped ones included)
    monitor: ModelMonitor | None = None  # the model-adequacy monitor as it was (a copy)


class TrackingSession:
    """The tracking loop around one :class:`Filter` (module docstring).

    Parameters
    ----------
    filt : the filter (its sensor gives the site and frame model).
    rng : the filter's random generator (replaced by the saved one on a resume).
    config : the session's policies.
    metrics_rng : generator of the metrics' draws (keep it apart from ``rng``); None = no metrics.
    store : persistence (default :class:`MemoryStore`: nothing on disk).
    log : logger (``debug/info/warning/error``); default the ``hpgm_ros.session`` logging logger.
    is_alive : False while the process shuts down (an update that raises then is not counted and
        its observation stays journaled); default always True.
    epoch_unix_s : Unix time (UTC) of the frame model's t = 0 (default: the sensor model's
        ``epoch_utc``); stamps are this + t_s.
    clock : the receiving clock, ``clock() -> Unix s (UTC) or None`` (None: not started), against which
        ``config.max_future_s`` refuses future stamps; None = no clock check (offline, playback).
    """

    def __init__(self, filt: Filter, rng: np.random.Generator, *, config: SessionConfig = SessionConfig(),
                 metrics_rng: np.random.Generator | None = None, store: Store | None = None, log=None,
                 is_alive: Callable[[], bool] | None = None, epoch_unix_s: float | None = None,
                 clock: Callable[[], float | None] | None = None):
        self.filter = filt
        self.rng = rng
        self.metrics_rng = metrics_rng
        self.config = config
        self.log = log if log is not None else logging.getLogger("hpgm_ros.session")
        self._alive = is_alive if is_alive is not None else (lambda: True)
        self._clock = clock
        self._pre_jump: _PreJump | None = None  # the estimate before a confirmed forward jump (reversible)
        self.n_rollbacks = 0  # confirmed jumps rolled back
        self.epoch_unix_s = float(filt.sensor.model.epoch_utc.timestamp() if epoch_unix_s is None else epoch_unix_s)
        self.store = store if store is not None else MemoryStore()
        self.fingerprint = config_fingerprint(filt.config, filt.sensor)
        self.lock = threading.Condition()
        self._accept_lock = threading.Lock()  # serialises journal appends and removals
        self.state: FilterState = filt.initial_state()
        self._queue: list = []
        self._seq = itertools.count()
        self.bounds: UniformCharacteristics | None = None
        self.history: list[UpdateRecord] = []
        self.n_received = self.n_rejected = self.n_failed = self.n_duplicates = self.n_bounds_received = 0
        self.fused_at: int | None = None
        self.last_reject = ""
        self.rejected: dict[str, int] = {r: 0 for r in OBSERVATION_REASONS}
        self.bounds_rejected: dict[str, int] = {r: 0 for r in BOUNDS_REASONS}
        self.last_bounds_reject = ""
        self._warn_limit = WarningLimiter()  # refusal warnings, per reason
        self.custody = CustodyState()
        self.reacquiring = False  # custody was lost and the filter has not yet left PGM-II again
        self.last_custody_loss = ""
        self.last_gate_d2 = math.nan
        self._last_refused: tuple[float, np.ndarray] | None = None  # (t_s, z) of the last gated/refused one
        self._fused_gaps: deque[float] = deque(maxlen=CADENCE_GAPS)  # s between successive fused epochs
        self._gaps_seen = 0  # gaps appended so far (the threshold cache's key)
        self._thr_cache: tuple = (None, None)
        self._pending: tuple[float, float, AnglesMeasurement] | None = None  # (t_s, stamp, meas) of a held forward jump
        self.jump_pending = ""  # why it is held ("" = none)
        # consecutive observations refused as old, far before the estimate: (t_s, stamp, meas)
        self._old_run: list[tuple[float, float, AnglesMeasurement]] = []
        self._max_queued_t = -math.inf  # latest epoch ever queued (an upper bound of the estimate's next epochs)
        self.last_update_monotonic: float | None = None
        self._busy = False
        self._recent_ids: dict[str, None] = {}  # processed observation ids, oldest first
        self._done_now: list[str] = []  # processed since the last snapshot
        self._done_prev: list[str] = []  # processed before it (still needed by the .prev snapshot)
        self._resumed_updates = 0  # published updates before this session started
        self.n_save_failed = self.n_journal_failed = 0
        self.last_save: dict | None = None
        self.resumed_from: dict | None = None
        self.persist_error = ""
        self.monitor = ModelMonitor(config.monitor)
        self._resume()

    # ------------------------------------------------------------------ properties
    @property
    def fuse(self) -> tuple[str, ...]:
        return self.filter.config.fuse

    @property
    def journal(self):
        return self.store.journal

    @property
    def state_file(self) -> str | None:
        return self.store.state_file

    @property
    def queue_depth(self) -> int:
        with self.lock:
            return len(self._queue)

    def queued_epochs(self) -> list[float]:
        """Epochs of the queued observations (s from the frame epoch), in the order they will be used."""
        with self.lock:
            return [entry[0] for entry in sorted(self._queue)]

    @property
    def idle(self) -> bool:
        """No queued observation and no update running."""
        with self.lock:
            return not self._queue and not self._busy

    def configure(self, **changes) -> None:
        """Change policies at run time (fields of :class:`SessionConfig`)."""
        with self.lock:
            self.config = replace(self.config, **changes)
            self.lock.notify_all()

    # ------------------------------------------------------------------ input
    def refuse(self, reason: str, why: str) -> Receipt:
        """Count an observation refused before it reached the session (decoder, site, frame, ...)."""
        with self.lock:
            self.n_received += 1
        self._reject(why, reason)
        return Receipt("refused", reason, why)

    def submit(self, meas: AnglesMeasurement, stamp_unix_s: float, now_monotonic: float | None = None) -> Receipt:
        """Journal and queue an observation (``meas.t_s``: s from the frame epoch; ``stamp_unix_s``: its
        UTC epoch as Unix s, part of its content id); an exact copy of one queued or processed is a
        duplicate."""
        with self.lock:
            self.n_received += 1
        t_s = float(meas.t_s)
        entry = JournalEntry.of(t_s, stamp_unix_s, meas)
        cheap = self._refused_in_future(t_s, float(stamp_unix_s))
        if cheap is None:
            cheap = self._refused_at_receipt(t_s, meas, entry.obs_id)  # before any fsync
        if cheap is not None:
            return cheap
        with self._accept_lock:
            with self.lock:
                seen = entry.obs_id in self._recent_ids
            if seen:
                return self._duplicate(f"already processed (epoch t = {t_s:.3f} s)")
            try:
                fresh = self.journal.append(entry)
            except OSError as exc:  # disk full, ...: refused, never "accepted but not stored"
                with self.lock:
                    self.n_journal_failed += 1
                    self.persist_error = f"journal write failed: {exc}"
                why = f"t = {t_s:.3f} s: journal write failed ({exc}); not accepted"
                self._reject(why, "journal")
                return Receipt("refused", "journal", why)
        if not fresh:
            return self._duplicate(f"already queued (epoch t = {t_s:.3f} s)")
        self._push(t_s, stamp_unix_s, meas, time.monotonic() if now_monotonic is None else now_monotonic)
        return Receipt("accepted")

    def _refused_at_receipt(self, t_s: float, meas: AnglesMeasurement, obs_id: str) -> Receipt | None:
        """The cheap checks, before the journal: a full queue (``overflow``), an exact copy of one
        processed (duplicate), an epoch already fused
        or repeating the last refused one (duplicate), an epoch certainly older than the estimate
        when processed (near old: ``old``, streak + 1; far old ones still go through the queue, a
        run of them re-initialises), an epoch certainly more than ``max_gap_s`` ahead (``gap``,
        streak + 1, unless that completes the streak: then it goes through to re-initialise)."""
        cfg = self.config
        with self.lock:
            if len(self._queue) >= cfg.max_queue:
                why = f"t = {t_s:.3f} s: the queue holds max_queue = {cfg.max_queue} observations"
                refused = "overflow"
            else:
                refused = None
        if refused is not None:
            self._reject(why, refused)
            return Receipt("refused", refused, why)
        with self.lock:
            seen = obs_id in self._recent_ids
        if seen:
            return self._duplicate(f"already processed (epoch t = {t_s:.3f} s)")
        dup = self._is_duplicate(t_s, meas)
        if dup is not None:
            return dup
        c = cfg.custody
        with self.lock:
            st_t, streak = self.state.t_s, self.custody.streak
            if st_t is None:
                return None
            thr = self._jump_threshold()
            jump = cfg.reset_on_time_jump_s
            ahead = max(st_t, self._max_queued_t, self._pending[0] if self._pending else -math.inf)
            if t_s < st_t and st_t - t_s <= min(c.jump_min_s if thr is None else thr, c.max_gap_s) and not (
                    jump > 0 and st_t - t_s > jump) and not self._in_rollback_window(t_s):
                reason, why = "old", f"epoch t = {t_s:.3f} s is older than the estimate ({st_t:.3f} s)"
            elif t_s - ahead > c.max_gap_s and not (c.max_streak and streak + 1 >= c.max_streak):
                reason, why = "gap", (f"t = {t_s:.3f} s: epoch {t_s - ahead:.4g} s after the estimate (and the queue), "
                                      f"more than max_gap_s = {c.max_gap_s:.4g} s")
            else:
                return None
            self.custody = replace(self.custody, streak=streak + 1)
        self._reject(why, reason)
        return Receipt("refused", reason, why)

    def _push(self, t_s: float, stamp: float, meas: AnglesMeasurement, now: float) -> None:
        with self.lock:
            self._max_queued_t = max(self._max_queued_t, t_s)
            heapq.heappush(self._queue, (t_s, next(self._seq), now, stamp, meas))
            self.lock.notify_all()

    def refuse_bounds(self, reason: str, why: str) -> None:
        """Count a set of characteristic bounds refused (``reason`` one of BOUNDS_REASONS)."""
        with self.lock:
            self.bounds_rejected[reason] = self.bounds_rejected.get(reason, 0) + 1
            self.last_bounds_reject = f"{reason}: {why}"
        if self._warn_limit.allow("bounds_" + reason)[0]:
            self.log.warning(f"characteristic bounds rejected ({reason}): {why}")

    def submit_bounds(self, bounds: UniformCharacteristics) -> Receipt:
        """Characteristic bounds to fuse once (the names in ``fuse``); kept (and saved) until fused."""
        missing = [n for n in self.fuse if n not in bounds.names]
        if missing:
            self.refuse_bounds("missing", f"they lack {missing} (fuse = {list(self.fuse)})")
        with self.lock:
            self.n_bounds_received += 1
            if missing:
                return Receipt("refused", "missing", f"lack {missing}")
            if self.fused_at is not None:
                self.log.info("characteristic bounds received after fusing them; ignored (fused once)")
                return Receipt("duplicate", "", "fused once")
            self.bounds = bounds.subset(self.fuse) if self.fuse else bounds
            kept = self.bounds
        self.log.info(f"characteristic bounds received: {', '.join(bounds.names)}")
        self._save_bounds(kept)
        return Receipt("accepted")

    # ------------------------------------------------------------------ processing
    def peek(self) -> AnglesMeasurement | None:
        """The earliest queued measurement (the next one :meth:`process_next` uses), or None."""
        with self.lock:
            return self._queue[0][4] if self._queue else None

    def next_ready(self, now_monotonic: float, reorder_delay_s: float = 0.0) -> float | None:
        """Seconds until the earliest queued observation may be used (<= 0: now); None: queue empty."""
        with self.lock:
            if not self._queue:
                return None
            return self._queue[0][2] + reorder_delay_s - now_monotonic

    def process_next(self, now_monotonic: float | None = None, reorder_delay_s: float = 0.0, *,
                     truth_at: Callable[[float], np.ndarray | None] | None = None,
                     on_result: Callable[[StepResult], None] | None = None) -> StepResult | None:
        """Use the earliest queued observation if it has waited ``reorder_delay_s``; None otherwise.

        ``truth_at(stamp_unix_s)``: the true ECI state (6,) at that epoch, or None (evaluation
        only: NEES and HPD). ``on_result``: called with the result before the session counts as
        idle again (the node publishes there); when this observation makes the session fuse
        others with it (it confirms a held forward jump, or completes a run of old observations
        that re-initialises at their epochs) ``on_result`` gets each update's result in epoch
        order and the last one is returned. An exception of the update (or of ``on_result``)
        is counted in ``n_failed`` and returned as outcome "failed", never raised.
        """
        now = time.monotonic() if now_monotonic is None else now_monotonic
        with self.lock:
            if not self._queue or self._queue[0][2] + reorder_delay_s - now > 0:
                return None
            t_s, _, _, stamp, meas = heapq.heappop(self._queue)
            self._busy = True
        try:
            results = self._process(t_s, stamp, meas, truth_at)
            result = results[-1]
            if on_result is not None:
                for r in results:  # a confirmed jump or a re-initialisation at old epochs: several updates
                    on_result(r)
        except Exception as exc:  # keep the loop alive; report and count
            if not self._alive():  # shutting down (Ctrl-C during an update): nothing to report
                result = StepResult("interrupted", t_s, stamp, self.state, message=str(exc))
            else:
                msg = f"update failed: {type(exc).__name__}: {exc}"
                with self.lock:
                    self.n_failed += 1
                    self.last_reject = msg
                self.log.error(f"update at t = {t_s:.1f} s failed: {type(exc).__name__}: {exc}")
                result = StepResult("failed", t_s, stamp, self.state, reason="failed", message=msg)
        finally:
            self._mark_processed(stamp, meas)
            with self.lock:
                self._busy = False
                self.lock.notify_all()
        return result

    def run(self, measurements: Iterable[AnglesMeasurement], *, epoch_unix_s: float | None = None,
            truth_at: Callable[[float], np.ndarray | None] | None = None,
            on_result: Callable[[StepResult], None] | None = None) -> list[StepResult]:
        """Offline: submit every measurement, then process the queue (epoch order, no reorder delay).

        ``stamp_unix_s = epoch_unix_s + t_s`` (default: the session's ``epoch_unix_s``). Returns
        one :class:`StepResult` per processed observation (duplicates at receipt have none).
        """
        base = self.epoch_unix_s if epoch_unix_s is None else float(epoch_unix_s)
        for m in measurements:
            self.submit(m, base + float(m.t_s), now_monotonic=-math.inf)
        out: list[StepResult] = []

        def collect(r: StepResult) -> None:
            out.append(r)
            if on_result is not None:
                on_result(r)

        while self.process_next(math.inf, truth_at=truth_at, on_result=collect) is not None:
            pass
        return out

    def metrics_of(self, st: FilterState, truth: np.ndarray | None = None) -> StepMetrics | None:
        """:class:`StepMetrics` of ``st`` from the session's metrics generator (None without a
        posterior or a metrics generator); a degenerate covariance gives NaNs and ``error``."""
        if st.mixture is None or self.metrics_rng is None:
            return None
        assert st.t_s is not None  # a posterior has an epoch
        sensor = self.filter.sensor
        try:
            return step_metrics(st.mixture, st.t_s, sensor.site, sensor.model, self.metrics_rng, truth_eci=truth,
                                n_samples=self.config.metrics_samples)
        except ValueError as exc:
            return StepMetrics.unavailable(st.mixture, f"{type(exc).__name__}: {exc}")

    def _process(self, t_s: float, stamp: float, meas: AnglesMeasurement, truth_at) -> list[StepResult]:
        st = self.state
        dup = self._is_duplicate(t_s, meas)
        if dup is not None:
            return [StepResult("duplicate", t_s, stamp, st, message=dup.message)]
        if st.t_s is not None and t_s < st.t_s:
            rolled = self._try_rollback(t_s, stamp, meas, truth_at)
            if rolled is not None:
                return rolled
            jump = self.config.reset_on_time_jump_s
            if not (jump > 0 and st.t_s - t_s > jump):
                return self._old(st, t_s, stamp, meas, truth_at)
            st = self._time_jump_reset(st.t_s - t_s)
        self._old_run = []
        pending, thr = self._pending, self._jump_threshold()
        ahead = thr is not None and st.t_s is not None and thr < t_s - st.t_s <= self.config.custody.max_gap_s
        if pending is not None:
            if ahead and thr is not None and abs(t_s - pending[0]) <= thr:  # consistent far epochs: a real gap, fuse both
                with self.lock:
                    self._pending, self.jump_pending = None, ""
                self.log.warning(f"forward jump to t = {pending[0]:.3f} s confirmed by t = {t_s:.3f} s: fusing both")
                first, second = sorted([pending, (t_s, stamp, meas)], key=lambda e: e[0])
                self._keep_pre_jump(first[0], thr)
                out = [self._step(self.state, *first, truth_at)]
                return out + [self._step(self.state, *second, truth_at)]
            self._drop_pending(f"the next observation (t = {t_s:.3f} s) is "
                               + ("another, inconsistent jump" if ahead else "consistent with the estimate"))
        if ahead:  # tentative: held until the next observation confirms or contradicts it
            assert st.t_s is not None and thr is not None  # ahead
            why = (f"epoch t = {t_s:.3f} s is {t_s - st.t_s:.4g} s after the estimate, more than {thr:.4g} s "
                   f"(max({self.config.custody.jump_factor:g} x cadence, {self.config.custody.jump_min_s:g} s)): "
                   "held until the next observation confirms it")
            with self.lock:
                self._pending = (t_s, stamp, meas)
                self.jump_pending = why
            if self._warn_limit.allow("held")[0]:
                self.log.warning(f"observation held: {why}")
            return [StepResult("held", t_s, stamp, st, reason="jump", message=why)]
        return [self._step(st, t_s, stamp, meas, truth_at)]

    def _jump_threshold(self) -> float | None:
        """:func:`jump_threshold_s` of the fused gaps (cached: it is asked for every observation received)."""
        c = self.config.custody
        key = (self._gaps_seen, c.jump_factor, c.jump_min_s)
        if self._thr_cache[0] != key:
            self._thr_cache = (key, jump_threshold_s(self._fused_gaps, c.jump_factor, c.jump_min_s))
        return self._thr_cache[1]

    def _drop_pending(self, why: str) -> None:
        """Refuse the held forward jump (if any) as ``jump``; streak + 1."""
        with self.lock:
            pending, self._pending, self.jump_pending = self._pending, None, ""
            if pending is None:
                return
            self.custody = replace(self.custody, streak=self.custody.streak + 1)
        self._reject(f"epoch t = {pending[0]:.3f} s jumped ahead of the estimate and was not confirmed: {why}", "jump")

    def _old(self, st: FilterState, t_s: float, stamp: float, meas: AnglesMeasurement, truth_at) -> list[StepResult]:
        """An observation older than the estimate: refused (``old``), streak + 1; a run of
        ``max_streak`` far ones (more than min(jump threshold, max_gap_s) before the estimate)
        with consistent epochs loses custody and re-initialises from the prior at their epochs."""
        cfg = self.config.custody
        thr = self._jump_threshold()
        tol = cfg.jump_min_s if thr is None else thr
        assert st.t_s is not None  # older than the estimate: there is one
        far = st.t_s - t_s > min(tol, cfg.max_gap_s)
        self._old_run = (self._old_run + [(t_s, stamp, meas)])[-max(cfg.max_streak, 1):] if far else []
        run = self._old_run if cfg.max_streak else []
        with self.lock:
            streak = self.custody.streak + 1
            lost = (far and cfg.max_streak and len(run) >= cfg.max_streak
                    and consistent_epochs([e[0] for e in run], tol))
            if not lost:
                self.custody = replace(self.custody, streak=streak)
        if not lost:
            why = f"epoch t = {t_s:.3f} s is older than the estimate ({st.t_s:.3f} s)"
            self._reject(why, "old")
            return [StepResult("old", t_s, stamp, st, reason="old", message=why)]
        msg = (f"custody lost ({streak} consecutive unusable observations, the last {len(run)} of them "
               f"{min(st.t_s - e[0] for e in run):.4g} s or more before the estimate with consistent epochs): "
               "re-initialising from the uniform prior at their epochs")
        self.log.error(msg)
        self._drop_pending("custody was lost")
        with self.lock:
            self.custody = CustodyState(0, self.custody.resets + 1, msg)
            self.fused_at = None
            self.reacquiring = True
            self.last_custody_loss = msg
            self._last_refused = None
            self._old_run = []
            # The earlier members of the run were counted as refused (old); they are used now, so
            # each observation stays counted once (received == refused + duplicates + used).
            self.n_rejected -= len(run) - 1
            self.rejected["old"] = self.rejected.get("old", 0) - (len(run) - 1)
        self.state = self.filter.initial_state()
        return [self._step(self.state, *e, truth_at) for e in sorted(run, key=lambda e: e[0])]

    def _step(self, st: FilterState, t_s: float, stamp: float, meas: AnglesMeasurement, truth_at) -> StepResult:
        """One guarded update of ``st`` with ``meas``, committed (snapshot, history) when it succeeds."""
        with self.lock:
            bounds = self.bounds if self.fuse and self.fused_at is None else None
        rng_before = self.rng.bit_generator.state
        trial = self.monitor.trial_due() and st.mixture is not None and st.t_s is not None
        prior, drawn_from = self._monitor_prior(st, meas, nominal=trial)
        step = self._guarded(prior, meas, bounds)
        if trial and not step.committed:
            # the nominal model's prediction refused the observation: no trial; the update as with
            # the process noise in force (from the generator's state before the trial)
            trial = False
            self.rng.bit_generator.state = rng_before
            prior, drawn_from = self._monitor_prior(st, meas)
            step = self._guarded(prior, meas, bounds)
        if not step.committed:
            if drawn_from is not None:  # the process-noise draws are part of the refused step: undone too
                self.rng.bit_generator.state = drawn_from
            return StepResult(step.outcome, t_s, stamp, self.state, step.info, reason=step.reason,
                              message=step.message)
        step, verdict = self._monitor_review(st, step, meas, bounds, rng_before, trial=trial)
        new, info = step.state, step.info
        assert info is not None  # a committed step has its record
        new = self._reacquisition_prior_refused(new, info)
        if st.t_s is not None and new.t_s is not None and new.t_s > st.t_s:
            with self.lock:
                self._fused_gaps.append(new.t_s - st.t_s)
                self._gaps_seen += 1
        self.state = new
        self._probation_step(new)
        if info.fused:
            with self.lock:
                self.fused_at = info.index
            self.log.info(f"fused characteristics {list(info.fused)} at update {info.index} (fraction inside "
                          f"{info.fused_fraction if info.fused_fraction is not None else 'n/a'})")
        self._commit(new, info, stamp, meas)
        self.last_update_monotonic = time.monotonic()
        if new.mixture is None:
            self.log.info(f"update {info.index} ({info.stage}): buffering, no estimate yet")
            return StepResult(step.outcome, t_s, stamp, new, info, reason=step.reason, message=step.message,
                              monitor=verdict)
        t_m = time.perf_counter()
        truth = truth_at(stamp) if truth_at is not None else None
        m = self.metrics_of(new, truth)
        mean, cov = new.mixture.moment_match()
        cov = 0.5 * (cov + cov.T)
        nan6 = np.full(6, np.nan)
        rec = UpdateRecord(info=info, stamp=stamp, mean=mean, cov=cov,
                           std_enu=m.std_enu if m is not None else nan6,
                           entropy=m.entropy if m is not None else math.nan,
                           nees=m.nees if m is not None else math.nan,
                           truth_hpd=m.truth_hpd if m is not None else math.nan, monitor=verdict)
        with self.lock:
            accepted, rejected = self._resumed_updates + len(self.history) + 1, self.n_rejected
            self.history.append(rec)
        return StepResult(step.outcome, t_s, stamp, new, info, m, rec, step.reason, step.message, accepted, rejected,
                          time.perf_counter() - t_m, monitor=verdict)

    # ------------------------------------------------------------------ model-adequacy monitor
    def _monitor_prior(self, st: FilterState, meas: AnglesMeasurement,
                       nominal: bool = False) -> tuple[FilterState, Mapping[str, Any] | None]:
        """The estimate the next update starts from and the filter generator's state before any draw.

        ``st`` itself (and None) unless the monitor has widened the model (process noise ``q > 0``,
        :mod:`hpgm_ros.tracking.monitor`): then ``Q0(q, dt)`` is added to every component and
        particle (and, while the monitor suspends the refinement, its history dropped).
        ``nominal``: a trial of the nominal model (:meth:`ModelMonitor.trial_due`): no process
        noise is added (the refinement's suspension still applies).
        """
        mon = self.monitor
        q = mon.q_km2_s3
        if q <= 0.0 or not mon.config.react or st.mixture is None or st.t_s is None:
            return st, None
        drawn_from = self.rng.bit_generator.state
        dt = float(meas.t_s) - float(st.t_s)
        widened = widen_state(st, snc_start_covariance(q, dt), self.rng) if dt > 0.0 and not nominal else st
        suspend = mon.config.suspend_refinement or mon.refinement_suspended
        return (replace(widened, history=()) if suspend else widened), drawn_from

    def _monitor_review(self, st: FilterState, step: GuardedStep, meas: AnglesMeasurement,
                        bounds, rng_before: Mapping[str, Any],
                        trial: bool = False) -> tuple[GuardedStep, MonitorVerdict]:
        """The monitor's verdict on a committed update of ``st`` (before it) and its reaction.

        ``model_mismatch``: the process noise is raised, and the update is run again from ``st``
        with it (and from then on at every prediction). ``maneuver``: the update is run again from
        ``st`` widened by the burn that explains the innovation, its refinement history dropped
        (re-acquisition). The new step replaces the first when it commits. Returns the step to commit and the recorded verdict.
        ``rng_before``: the filter generator's state before the first attempt; the update run again
        starts from it (the previous posterior, generator included: the stream is consumed once per
        committed update), and the state after the first attempt is put back when the first one stands.
        ``trial``: ``step`` was predicted at the nominal model although process noise is in force
        (:meth:`ModelMonitor.trial_due`): an ``ok`` verdict whose full-history fit, where one was
        tried, was not refused withdraws the noise (the nominal step stands); otherwise the update
        is run again with the noise (raised first where the verdict is an alarm).
        """
        mon = self.monitor
        info = step.info
        if step.outcome == "reinitialised" or (info is not None and info.index <= 1):
            mon.reset()  # a new estimate from the prior: a new track for the monitor
            trial = False
        inn = self._innovation_of(st, step, meas)
        verdict = mon.assess(info.gate_d2 if info is not None else None,
                             info.gate_sigma_rad if info is not None else None, inn)
        verdict = replace(verdict, nominal_trial=trial)
        refused_fit = info is not None and info.refined is False and info.refine_chi2 is not None
        if trial and mon.trial_passes(verdict) and not refused_fit and verdict.innovation_d2 is not None:
            why = ("the accepted full-history fit of the nominal model at the previous update" if mon.nominal_fit
                   else f"the estimate after {mon.n_quiet} consistent updates under the process noise")
            q = mon.withdraw()
            action = (f"process noise q = {q:.3g} km^2/s^3 withdrawn: the nominal model (no process noise) predicted "
                      f"this observation (d2 {verdict.innovation_d2:.3g}, window p {verdict.p_value:.3g}) from "
                      f"{why}")
            self.log.info(f"update {info.index if info is not None else '?'}: {action}")
            return step, mon.record(replace(verdict, action=action, noise_withdrawn=True), innovation=inn,
                                    refined=bool(info is not None and info.refined))
        if (verdict.ok and not trial) or not mon.config.react or step.state.mixture is None or st.mixture is None:
            return step, mon.record(verdict, innovation=inn, refined=bool(info is not None and info.refined),
                                    tried=trial)
        assert step.state.t_s is not None and st.t_s is not None  # both have a posterior
        dt = float(step.state.t_s) - float(st.t_s)
        rng_after = self.rng.bit_generator.state
        self.rng.bit_generator.state = rng_before
        if verdict.ok:
            # a trial of the nominal model that raised no alarm but did not pass the strict level
            # (its innovation's p below withdraw_p), whose full-history fit was refused by its own
            # test, or that had no innovation: the evidence stands, q is kept
            prior, _ = self._monitor_prior(st, meas)
            p1 = verdict.innovation_p_value
            if refused_fit and info is not None:
                why = f"its full-history fit was refused ({info.refine_reason})"
            elif p1 is not None and verdict.innovation_d2 is not None:
                why = (f"its innovation (d2 {verdict.innovation_d2:.3g}, p {float(p1):.3g}) is below the "
                       f"withdrawal level p >= {mon.config.withdraw_p:g}")
            else:
                why = "no innovation to test"
            redo = self._guarded(prior, meas, bounds)
            if redo.committed:
                kept = redo
                action = (f"trial of the nominal model: {why}; process noise q = {mon.q_km2_s3:.3g} km^2/s^3 kept, "
                          "update run again with it")
            else:
                kept = step
                self.rng.bit_generator.state = rng_after
                action = (f"trial of the nominal model: {why}; the update run again with the process noise was "
                          f"refused ({redo.message}): the nominal one stands")
            rinfo = kept.info
            return kept, mon.record(replace(verdict, action=action), innovation=inn, tried=True,
                                    refined=bool(rinfo is not None and rinfo.refined))
        mean = step.state.mixture.moment_match()[0]
        sensor = self.filter.sensor_for(meas)
        range_km = float(np.linalg.norm(mean[:3] - np.asarray(sensor.site_eci(float(meas.t_s)))[:3]))
        miss_km = range_km * mon.excess_miss_rad(verdict, float(np.max(meas.sigma_rad)))
        glr_dv = float(np.linalg.norm(verdict.glr_dv_km_s)) if verdict.glr_dv_km_s is not None else 0.0
        restart = ""   # what the refinement stands on after a re-acquisition ("": no re-acquisition prior)
        dropped = False   # a re-acquisition: the history leaves the estimate
        if verdict.status == "maneuver" and verdict.glr_fired and glr_dv > 0.0 and math.isfinite(glr_dv):
            # the GLR found the burn before an earlier update: widen the previous posterior by that
            # burn's effect carried to its epoch (free motion, the burn time uniform in its interval)
            dv = glr_dv
            sigma_v = mon.config.maneuver_sigma_factor * dv
            width = mon.glr_interval_s(verdict)
            assert verdict.glr_t_burn_s is not None  # a fired GLR has its burn epoch
            lever = max(float(st.t_s) - float(verdict.glr_t_burn_s), 0.0)
            prior, _ = self._monitor_prior(widen_state(st, burn_covariance(sigma_v, lever, width), self.rng), meas)
            what = (f"re-acquired: a burn of {dv * 1e3:.3g} m/s (GLR over the last {verdict.glr_updates} updates, "
                    f"p = {verdict.glr_p_value:.3g}) about {lever:.0f} s before the last update; the estimate widened "
                    f"by {sigma_v * 1e3:.3g} m/s sigma per axis, history dropped")
            prior, restart = self._reacquisition_prior(prior)
            dropped = True
        elif verdict.status == "maneuver" and dt > 0.0 and math.isfinite(miss_km):
            # the miss of the predicted mean itself (when the prediction is wide, d2 alone understates it)
            miss_km = max(miss_km, range_km * self._mean_miss_rad(st, meas, sensor))
            dv = 2.0 * miss_km / dt  # a burn at an unknown time in the interval: the miss is dv dt / 2 on average
            sigma_v = mon.config.maneuver_sigma_factor * dv
            burn = snc_start_covariance(sigma_v**2 / dt, dt)  # (dr, dv) of a burn uniform in time: white accel.
            prior, _ = self._monitor_prior(widen_state(st, burn, self.rng), meas)
            what = (f"re-acquired: a burn of {sigma_v * 1e3:.3g} m/s sigma per axis at an unknown time since the last "
                    f"update ({mon.config.maneuver_sigma_factor:g} x the {dv * 1e3:.3g} m/s that explain the "
                    f"{miss_km:.3g} km miss in {dt:.0f} s), history dropped")
            prior, restart = self._reacquisition_prior(prior)
            dropped = True
        elif (verdict.status == "model_mismatch" and verdict.innovation_sigma_rad is not None
              and verdict.innovation_sigma_rad > mon.config.inflate_above * float(np.max(meas.sigma_rad))):
            # the prediction's own spread dominates the innovation (sqrt(S) >> the noise): the filter's
            # spread is too small there, which lasting process noise sized from that wide miss would
            # carry into every later, narrower prediction; inflate this prior once (a wider mixture)
            d2_eff = mon.effective_d2(verdict)
            factor = max(d2_eff / DOF_PER_UPDATE, 1.0)
            prior, _ = self._monitor_prior(inflate_state(st, factor), meas)
            what = (f"the previous estimate's covariance inflated x {factor:.3g} once (sqrt(S) = "
                    f"{verdict.innovation_sigma_rad / float(np.max(meas.sigma_rad)):.3g} x the noise: the prediction's "
                    "spread, not the dynamics, dominates)")
        else:
            q = mon.raise_process_noise(miss_km, dt, nominal=trial)
            with self.lock:
                prev_refined = bool(self.history and self.history[-1].info.refined)
            # the refined (deterministic, full-history) posterior failed to predict: suspend the fit;
            # not for an isolated miss (the one-innovation test alone, the windowed tests quiet: one
            # in 1/single_false_alarm updates of an adequate model), after which the fit's own
            # chi-square test over the whole history, the surprising observation included, decides
            mon.refinement_suspended = mon.refinement_suspended or (prev_refined and not mon.isolated(verdict))
            prior, _ = self._monitor_prior(st, meas)
            what = (f"process noise q = {q:.3g} km^2/s^3 from this update on (a {miss_km:.3g} km miss in {dt:.0f} s)"
                    + (", full-history refinement suspended" if mon.config.suspend_refinement
                       or mon.refinement_suspended else ""))
        redo = self._guarded(prior, meas, bounds)
        if redo.committed:
            step = redo
            action = what + restart + ", update run again" + (f" (d2 {redo.info.gate_d2:.3g})" if redo.info is not None
                                                               and redo.info.gate_d2 is not None else "")
            if dropped:
                self._note_reacquisition(restart, info, prior.history_prior, float(st.t_s))
        else:
            self.rng.bit_generator.state = rng_after   # the first attempt stands, with the generator it left
            action = what + f"; the update run again was refused ({redo.message}): the first one stands"
        verdict = mon.record(replace(verdict, action=action), reacted=True, innovation=inn,
                             refined=bool(step.info is not None and step.info.refined))
        self.log.warning(f"update {info.index if info is not None else '?'}: {verdict.status} "
                         f"(innovation d2 {verdict.innovation_d2:.4g}, window statistic {verdict.statistic:.4g} "
                         f"over {verdict.window_n} updates, p = {verdict.p_value:.3g}"
                         + (f"; drift test p = {verdict.trend_p_value:.3g}" if verdict.trend_p_value is not None else "")
                         + f"): {action}")
        return step, verdict

    def _note_reacquisition(self, restart: str, info: StepInfo | None, hp: HistoryPrior | None, t_s: float) -> None:
        """The monitor's record of what the refinement stands on after a re-acquisition committed
        at update ``info.index`` (the re-acquired estimate's epoch ``t_s``, s): ``restart`` (from
        :meth:`_reacquisition_prior`) non-empty, the prior ``hp``; empty (``off``, or the refinement
        suspended), no record, so a record of an earlier re-acquisition does not outlive its prior."""
        mon = self.monitor
        if restart and info is not None:   # the refinement stands on this re-acquisition from here
            mon.reacquired_at, mon.reacquired_t_s = int(info.index), float(t_s)
            mon.refit_prior = "posterior" if hp is not None and hp.rows else "observations"
        else:
            mon.reacquired_at = mon.reacquired_t_s = mon.refit_prior = None

    def _reacquisition_prior(self, widened: FilterState) -> tuple[FilterState, str]:
        """The re-acquired (burn-widened) estimate ``widened`` with its refinement history dropped, and
        what the refinement stands on from here (``MonitorConfig.refit_after_maneuver``; "" = nothing).

        The observations before the burn belong to another trajectory, so they leave the history.
        Without a replacement the refinement's count check (every update since the prior box must be
        in the history or folded into its prior, :meth:`~hpgm_ros.filters.stages.RefineStage._prior_after`)
        refuses every later fit (``off``, the behaviour before this setting).  ``posterior``: the
        widened estimate's moment-matched Gaussian ``N(m, P)`` at its epoch becomes the history prior
        (:class:`~hpgm_ros.filters.refine.HistoryPrior`: ``R`` with ``R^T R = P^-1``, ``d = 0``,
        ``x_ref = m``, counting the ``n_updates`` it summarises): every later fit uses the pre-burn
        information widened by the burn plus the post-burn observations.  ``observations``: a prior
        of no rows counting those updates: the fit uses the post-burn observations alone (also for
        ``posterior`` when the estimate's covariance has no Cholesky factor).  Nothing
        changes while the monitor suspends the refinement (process noise in force with
        ``suspend_refinement`` / ``refinement_suspended``): that suspension refuses the fit on purpose.
        """
        mon = self.monitor
        mode = mon.config.refit_after_maneuver
        out = replace(widened, history=())
        suspended = mon.q_km2_s3 > 0.0 and (mon.config.suspend_refinement or mon.refinement_suspended)
        if (mode == "off" or suspended or widened.mixture is None or widened.t_s is None
                or not self.filter.schedule.keeps_history):
            return out, ""
        mean, cov = widened.mixture.moment_match()
        n = int(widened.n_updates)
        if mode == "posterior":
            cov = 0.5 * (cov + cov.T)
            scale = np.sqrt(np.diag(cov))
            try:
                if not (np.all(np.isfinite(cov)) and np.all(scale > 0.0)):
                    raise np.linalg.LinAlgError("covariance not finite or degenerate")
                L = np.linalg.cholesky(cov / np.outer(scale, scale))   # correlation: well scaled (km vs km/s)
                R = np.linalg.solve(L, np.diag(1.0 / scale))           # R^T R = P^-1
            except np.linalg.LinAlgError:
                pass   # no Gaussian prior from this estimate: the post-burn observations alone
            else:
                hp = HistoryPrior(float(widened.t_s), mean.copy(), R, np.zeros(6), n,
                                  check_level=mon.config.refit_prior_level)
                return (replace(out, history_prior=hp),
                        f"; the refinement's prior is the re-acquired estimate ({n} updates)")
        hp = HistoryPrior(float(widened.t_s), mean.copy(), np.zeros((0, 6)), np.zeros(0), n)
        return replace(out, history_prior=hp), "; the refinement restarts from the observations after the burn"

    def _reacquisition_prior_refused(self, new: FilterState, info: StepInfo) -> FilterState:
        """``new`` itself, unless its refinement stood on the re-acquired estimate as its prior
        (``refit_after_maneuver`` ``posterior``, that prior not yet changed by a fold) and the fit
        was refused on the evidence: the data rejected every converged start
        (``StepInfo.refine_all_rejected``; not where starts merely did not converge) or every accepted
        fit failed the test of the prior's own rows (``StepInfo.refine_prior_chi2``,
        ``MonitorConfig.refit_prior_level``): the re-acquired estimate and the post-burn
        observations contradict each other (the estimate before the burn was already wrong, or the
        burn was larger than its widening), so from the next update the refinement stands on the
        post-burn observations alone (the ``observations`` prior, same count; monitor
        ``refit_prior``).  This update's posterior (the inner stage's) stands."""
        mon = self.monitor
        hp = new.history_prior
        if (mon.refit_prior != "posterior" or hp is None or hp.rows == 0 or hp.t_s != mon.reacquired_t_s
                or info.refined is not False
                or not (info.refine_all_rejected or info.refine_prior_chi2 is not None)):
            return new
        mon.refit_prior = "observations"
        self.log.warning(f"update {info.index}: the re-acquired estimate (update {mon.reacquired_at}) and the "
                         f"observations since contradict each other ({info.refine_reason}): "
                         "the refinement stands on the observations after the burn alone from here")
        return replace(new, history_prior=HistoryPrior(hp.t_s, hp.x_ref, np.zeros((0, 6)), np.zeros(0),
                                                       hp.n_observations))

    def _innovation_of(self, st: FilterState, step: GuardedStep, meas: AnglesMeasurement) -> Innovation | None:
        """The update's innovation for the monitor's manoeuvre GLR (``StepInfo.gate_innovation`` with
        the angles' Jacobian at the new estimate's mean), or None where there is none."""
        info = step.info
        if (info is None or info.gate_innovation is None or st.t_s is None or step.state.mixture is None
                or step.state.t_s is None):
            return None
        try:
            sensor = self.filter.sensor_for(meas)
            H = np.asarray(sensor.jacobian(step.state.mixture.moment_match()[0], float(meas.t_s)), dtype=float)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return None
        if H.shape != (2, 6) or not np.all(np.isfinite(H)):
            return None
        nu, S = info.gate_innovation
        return Innovation(float(st.t_s), float(step.state.t_s), tuple(nu), tuple(S), tuple(tuple(r) for r in H))

    def _mean_miss_rad(self, st: FilterState, meas: AnglesMeasurement, sensor) -> float:
        """Angle (rad) between the observation and the prediction of ``st``'s mean carried to its
        epoch (one state propagated with the filter's dynamics); 0 when that fails."""
        cfg = self.filter.config
        assert st.mixture is not None and st.t_s is not None  # called with a posterior
        m0 = st.mixture.moment_match()[0]
        try:
            prop = propagate_eci(m0[None], float(st.t_s), float(meas.t_s), self.filter.dynamics, rtol=cfg.rtol,
                                 atol=cfg.atol)
            if not prop.ok[0]:
                return 0.0
            z_hat = np.asarray(sensor.predict(prop.states_eci[0], float(meas.t_s))).reshape(-1)
            nu = np.asarray(sensor.residual(np.asarray(meas.z, dtype=float), z_hat)).reshape(-1)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            return 0.0
        ang = math.hypot(float(nu[0]) * math.cos(float(z_hat[1])), float(nu[1]))  # (az cos el, el) or (ra cos dec, dec)
        return ang if math.isfinite(ang) else 0.0

    # ------------------------------------------------------------------ future stamps, time jumps, reversible jumps
    def _refused_in_future(self, t_s: float, stamp_unix_s: float) -> Receipt | None:
        """``future``: stamped more than ``max_future_s`` after the receiving clock (before the journal)."""
        limit = self.config.max_future_s
        if self._clock is None or not limit > 0:
            return None
        now = self._clock()
        if now is None or not stamp_unix_s - now > limit:
            return None
        why = (f"t = {t_s:.3f} s: stamped {stamp_unix_s - now:.4g} s after the receiving clock, more than "
               f"max_future_s = {limit:g} s (playing back a simulated pass ahead of the clock? future_reference: "
               "stream)")
        self._reject(why, "future")
        return Receipt("refused", "future", why)

    def _time_jump_reset(self, back_s: float) -> FilterState:
        """An observation more than ``reset_on_time_jump_s`` older than the estimate: restart from the
        prior, counted as a custody reset (``custody_resets`` + 1, ERROR until past PGM-II again)."""
        msg = (f"time jumped back {back_s:.1f} s (more than reset_on_time_jump_s = "
               f"{self.config.reset_on_time_jump_s:g} s): restarting from the uniform prior")
        self.log.error(f"custody reset: {msg}")
        self._drop_pending("the time jumped back: restarting from the prior")
        with self.lock:
            self.fused_at = None
            self.custody = CustodyState(0, self.custody.resets + 1, msg)
            self.reacquiring = True
            self.last_custody_loss = msg
            self._last_refused = None
            self._pre_jump = None
        return self.filter.initial_state()

    def _keep_pre_jump(self, t_jump: float, threshold_s: float) -> None:
        """A forward jump to ``t_jump`` is confirmed: keep the estimate before it (reversible), unless an
        earlier jump is still on probation (then that one's pre-jump estimate stays, its last jump moves)."""
        with self.lock:
            if self._pre_jump is not None:
                self._pre_jump.t_last_jump = t_jump
                return
            self._pre_jump = _PreJump(self.state, self.rng.bit_generator.state, self.custody, list(self._fused_gaps),
                                      self._gaps_seen, self.fused_at, self._last_refused, t_jump, t_jump, threshold_s,
                                      monitor=copy.deepcopy(self.monitor))

    def _in_rollback_window(self, t_s: float) -> bool:
        pre = self._pre_jump
        return pre is not None and pre.state.t_s is not None and pre.state.t_s < t_s < pre.t_jump

    def _probation_step(self, new: FilterState) -> None:
        """After a committed update: count it on the probation of a kept jump; a stream that went on
        for more than the jump threshold after the (last) jump is taken as a real gap (the pre-jump
        estimate is dropped)."""
        pre = self._pre_jump
        if pre is None:
            return
        pre.n_fused += 1
        if new.t_s is not None and new.t_s - pre.t_last_jump > pre.threshold_s:
            self.log.info(f"forward jump to t = {pre.t_jump:.3f} s kept: the stream went on for "
                          f"{new.t_s - pre.t_last_jump:.4g} s after it (more than {pre.threshold_s:.4g} s)")
            self._pre_jump = None

    def _probation_text(self) -> str:
        pre = self._pre_jump
        if pre is None:
            return ""
        return (f"jump to t = {pre.t_jump:.3f} s on probation: {pre.n_fused} observation(s) fused since; rolled "
                f"back if the stream returns between t = {pre.state.t_s:.3f} s and the jump")

    def _try_rollback(self, t_s: float, stamp: float, meas: AnglesMeasurement, truth_at) -> list[StepResult] | None:
        """The true stream returns: ``meas`` lies between the pre-jump estimate and the jump it skipped, and
        the pre-jump estimate accepts it (its update is "updated": inside the gate, no fault). Then
        the jump is rolled back (estimate, random state, custody and cadence of before the jump; the
        observations fused since are counted refused as ``jump``) and ``meas`` is fused on it. None
        when there is nothing to roll back or the pre-jump estimate refuses ``meas``."""
        pre = self._pre_jump
        if not self._in_rollback_window(t_s):
            return None
        assert pre is not None  # in the window
        trial_rng = np.random.Generator(type(self.rng.bit_generator)())
        trial_rng.bit_generator.state = pre.rng_state
        with self.lock:
            bounds = self.bounds if self.fuse and pre.fused_at is None else None
        trial = guarded_update(self.filter, pre.state, meas, trial_rng, pre.custody, self.config.custody,
                               bounds=bounds, reinit_bounds=None)
        if trial.outcome != "updated":
            return None
        n = pre.n_fused
        why = (f"the stream returned at t = {t_s:.3f} s, consistent with the estimate before the jump to "
               f"t = {pre.t_jump:.3f} s: rolled back ({n} observation(s) fused since it refused as jump)")
        self.log.warning(f"forward jump rolled back: {why}")
        self._drop_pending("a jump was rolled back")
        with self.lock:
            self._pre_jump = None
            self.n_rollbacks += 1
            self.n_rejected += n
            self.rejected["jump"] = self.rejected.get("jump", 0) + n
            self.last_reject = f"jump: {why}"
            # the custody losses since the jump stay counted (a custody loss on probation keeps the
            # pre-jump estimate: the jump is the likelier cause); the streak is the pre-jump one
            self.custody = replace(pre.custody, resets=self.custody.resets)
            self.reacquiring = False
            self._fused_gaps.clear()
            self._fused_gaps.extend(pre.fused_gaps)
            self._gaps_seen += 1  # the threshold cache's key changes
            self.fused_at = pre.fused_at
            self._last_refused = pre.last_refused
            self._old_run = []
            if pre.monitor is not None:  # the jumped updates' innovations leave the monitor's window too
                self.monitor = pre.monitor
        self.rng.bit_generator.state = pre.rng_state
        self.state = pre.state
        return [self._step(pre.state, t_s, stamp, meas, truth_at)]

    # ------------------------------------------------------------------ policies
    def _reject(self, why: str, reason: str = "contract") -> None:
        with self.lock:
            self.n_rejected += 1
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.last_reject = f"{reason}: {why}"
        log_it, quiet = self._warn_limit.allow(reason)  # a few lines per reason and 10 s
        if log_it:
            self.log.warning(f"observation rejected ({reason}): {why}" + (f" ({quiet} more not logged)" if quiet else ""))

    def _duplicate(self, why: str) -> Receipt:
        with self.lock:
            self.n_duplicates += 1
        if self._warn_limit.allow("duplicate")[0]:
            self.log.warning(f"observation ignored: duplicate of one {why}")
        return Receipt("duplicate", "", why)

    def _is_duplicate(self, t_s: float, meas: AnglesMeasurement) -> Receipt | None:
        """An epoch already fused (within duplicate_tolerance_s of the estimate's), or the same epoch and
        angles as the last observation the gate or a fault refused: a duplicate (counted, never fused)."""
        tol = self.config.duplicate_tolerance_s
        fused_t = self.state.t_s
        if fused_t is not None and abs(t_s - fused_t) <= tol:
            return self._duplicate(f"already fused at this epoch (t = {t_s:.6f} s, estimate at {fused_t:.6f} s, "
                                   f"duplicate_tolerance_s = {tol:g})")
        last = self._last_refused
        if last is not None and abs(t_s - last[0]) <= tol and np.allclose(meas.z, last[1], rtol=0.0, atol=1e-12):
            return self._duplicate(f"refused with the same epoch and angles (t = {last[0]:.6f} s)")
        return None

    def _guarded(self, st: FilterState, meas: AnglesMeasurement, bounds) -> GuardedStep:
        """Filter.update under the gate and custody policy, with the session's bookkeeping."""
        with self.lock:
            reinit_bounds = self.bounds if self.fuse else None
            custody = self.custody
        drawn_from = self.rng.bit_generator.state
        step = guarded_update(self.filter, st, meas, self.rng, custody, self.config.custody,
                              bounds=bounds, reinit_bounds=reinit_bounds)
        if not step.committed:  # a refusal never consumes the filter's stream: replay
            self.rng.bit_generator.state = drawn_from  # with junk added stays bit-identical to replay without
        with self.lock:
            self.custody = step.custody
            if not step.committed:
                self._last_refused = (meas.t_s, np.array(meas.z))
            if step.info is not None and step.info.gate_d2 is not None:
                self.last_gate_d2 = float(step.info.gate_d2)
        if step.bounds_refused:
            with self.lock:
                self.bounds = None  # never retried; new bounds may still arrive
            self._save_bounds(None)
            self.refuse_bounds("inconsistent", step.bounds_refused)
        if step.outcome in ("gated", "refused"):
            self._reject(f"t = {meas.t_s:.3f} s: {step.message}", step.reason)
            return step
        if step.reason == "custody":
            self.log.error(step.message)
            with self.lock:
                self.fused_at = None
                self.last_custody_loss = step.message
            if step.outcome == "reset":
                self.state = step.state
                self._reject(step.message, "numerical")  # the observation could not be used either
        with self.lock:
            self.reacquiring = still_reacquiring(self.reacquiring, step, self.filter.config.n_pgm2)
        return step

    # ------------------------------------------------------------------ status
    def monitor_status(self) -> dict:
        """The model-adequacy monitor's last verdict as ``{"status", "statistic", "p_value"}``
        (:mod:`hpgm_ros.tracking.monitor`; ``ok``, 0, 1 before the first monitored update), plus
        ``n_model_mismatch``, ``n_maneuver`` (alarms so far), ``q_km2_s3`` (process noise in force)
        and ``n_noise_withdrawn`` (times the process noise was withdrawn)."""
        with self.lock:
            v, mon = self.monitor.last, self.monitor
            out = {"status": "ok", "statistic": 0.0, "p_value": 1.0} if v is None else {
                k: v.as_json()[k] for k in ("status", "statistic", "p_value")}
            out.update(n_model_mismatch=int(mon.n_mismatch), n_maneuver=int(mon.n_maneuver),
                       q_km2_s3=float(mon.q_km2_s3), n_noise_withdrawn=int(mon.n_withdrawn))
            return out

    def status(self) -> SessionStatus:
        with self.lock:
            return SessionStatus(
                queue_depth=len(self._queue), busy=self._busy, n_received=self.n_received,
                n_rejected=self.n_rejected, n_failed=self.n_failed, n_duplicates=self.n_duplicates,
                n_bounds_received=self.n_bounds_received, n_updates=len(self.history),
                last=self.history[-1] if self.history else None, fused_at=self.fused_at,
                have_bounds=self.bounds is not None, last_reject=self.last_reject, rejected=dict(self.rejected),
                bounds_rejected=dict(self.bounds_rejected), last_bounds_reject=self.last_bounds_reject,
                custody=self.custody, custody_config=self.config.custody, reacquiring=self.reacquiring,
                last_custody_loss=self.last_custody_loss, last_gate_d2=self.last_gate_d2,
                last_update_monotonic=self.last_update_monotonic, state_file=self.state_file,
                resumed_from=self.resumed_from, last_save=self.last_save, n_save_failed=self.n_save_failed,
                n_journal_failed=self.n_journal_failed, persist_error=self.persist_error,
                journal_pending=len(self.journal), jump_pending=self.jump_pending, n_rollbacks=self.n_rollbacks,
                jump_probation=self._probation_text(), monitor=self.monitor.last)

    # ------------------------------------------------------------------ persistence
    def _remember(self, obs_id: str) -> None:
        with self.lock:
            if obs_id in self._recent_ids:
                return
            self._recent_ids[obs_id] = None
            if self.state_file is not None:  # in memory the entry leaves the journal at once
                self._done_now.append(obs_id)
            while len(self._recent_ids) > RECENT_IDS:
                del self._recent_ids[next(iter(self._recent_ids))]

    def _mark_processed(self, stamp: float, meas: AnglesMeasurement) -> None:
        """After an update (fused, rejected or failed): the observation leaves the journal later.
        An update interrupted by shutdown is not marked: its observation stays journaled."""
        obs_id = observation_id(stamp, meas.z, meas.sigma_rad)
        if self._alive() or obs_id in self._recent_ids:
            self._remember(obs_id)
            if self.state_file is None:  # no snapshot needs it: the in-memory journal keeps only queued ones
                with self._accept_lock:
                    self.journal.remove([obs_id])

    def _validation_extra(self) -> dict:
        """Counters and custody bookkeeping for the snapshot (called under the lock)."""
        c = self.custody
        return {"rejected": dict(self.rejected), "bounds_rejected": dict(self.bounds_rejected),
                "custody": {"streak": c.streak, "resets": c.resets, "last_loss": c.last_loss},
                "reacquiring": self.reacquiring, "last_custody_loss": self.last_custody_loss,
                "fused_gaps": list(self._fused_gaps), "monitor": self.monitor.as_dict(), "rollbacks": self.n_rollbacks,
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
        self._fused_gaps.extend(float(g) for g in extra.get("fused_gaps", []))
        self.monitor.restore(extra.get("monitor"))
        self.n_rollbacks = int(extra.get("rollbacks", 0))
        self._gaps_seen += len(self._fused_gaps)
        last = extra.get("last_refused")
        self._last_refused = None if not last else (float(last[0]), np.array(last[1], dtype=float))

    def _commit(self, st: FilterState, info: StepInfo, stamp: float, meas: AnglesMeasurement) -> None:
        """After an update: snapshot it, then drop journal entries no snapshot still needs."""
        self._remember(observation_id(stamp, meas.z, meas.sigma_rad))
        if self.state_file is not None:
            with self.lock:
                extra = {"fused_at": self.fused_at, "n_received": self.n_received, "n_rejected": self.n_rejected,
                         "n_failed": self.n_failed, "n_duplicates": self.n_duplicates,
                         "published_updates": self._resumed_updates + len(self.history) + (st.mixture is not None),
                         "stamp_unix_s": stamp, "validation": self._validation_extra()}
                ids = tuple(self._recent_ids)
            t0 = time.perf_counter()
            try:
                size = self.store.save(Snapshot(st, self.rng.bit_generator.state, self.fingerprint, extra,
                                                time.time(), ids))
            except OSError as exc:  # the estimate stays in memory and the journal keeps its observations
                self.n_save_failed += 1
                self.persist_error = f"snapshot write failed: {exc}"
                self.log.error(f"update {info.index}: writing {self.state_file} failed ({exc}); "
                               "journal kept, will retry at the next update")
                return
            self.last_save = {"update": info.index, "bytes": size, "seconds": time.perf_counter() - t0}
            self.log.debug(f"update {info.index} saved to {self.state_file}: {size} B in "
                           f"{self.last_save['seconds'] * 1e3:.1f} ms")
        with self.lock:
            done, self._done_prev, self._done_now = self._done_prev, self._done_now, []
        try:
            with self._accept_lock:
                self.journal.remove(done)
        except OSError as exc:
            self.n_journal_failed += 1
            self.persist_error = f"journal rewrite failed: {exc}"
            self.log.error(f"rewriting {self.journal.path} failed ({exc}); entries kept")
            with self.lock:
                self._done_prev = done + self._done_prev

    def _save_bounds(self, bounds) -> None:
        """Keep the bounds to fuse in the store (None: forget them), so that a restarted session has
        them before it replays the journal, and for re-initialisations."""
        if self.state_file is None or not self.fuse:
            return
        try:
            self.store.save_bounds(bounds, self.fingerprint)
        except OSError as exc:
            self.persist_error = f"bounds write failed: {exc}"
            self.log.error(f"writing {self.state_file}.bounds failed ({exc}): after a restart the bounds wait "
                           "for hpgm/characteristics")

    def _resume(self) -> None:
        """Load what the store holds (its start-up policy) and queue the journal entries to replay."""
        got = self.store.open(self.fingerprint, self.fuse, self.log)
        if got.persist_error:
            self.persist_error = got.persist_error
        snap = got.snapshot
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
        if got.bounds is not None:
            self.bounds = got.bounds
        entries = got.entries
        replay = [e for e in entries if e.obs_id not in self._recent_ids]
        # already in the snapshot: kept until the next snapshot is written (the .prev fallback needs them)
        self._done_prev = [e.obs_id for e in entries if e.obs_id in self._recent_ids]
        now = time.monotonic()
        for e in replay:
            self._push(e.t_s, e.stamp_unix_s, e.measurement(), now)
        if self.state_file is None:
            return
        if snap is not None:
            self.resumed_from = {"file": got.source, "update": snap.state.n_updates, "t_s": snap.state.t_s}
            self.log.info(f"resumed from {got.source} at update {snap.state.n_updates}, epoch "
                          f"{describe_epoch(snap.state.t_s, self.epoch_unix_s)}; {len(replay)} journaled "
                          f"observation(s) to replay, {len(self._done_prev)} already fused")
        else:
            self.log.info(f"no usable state in {self.state_file}: starting from the prior; "
                          f"{len(replay)} journaled observation(s) to replay")

    def close(self) -> None:
        """Close the journal and release the store's lock (call once processing has stopped)."""
        self.store.close()
