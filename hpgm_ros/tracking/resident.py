"""Per-track filters and estimates resident on workers: only observations out, small summaries back.

The catalog's executor seam (:mod:`hpgm_ros.tracking.parallel`) hands an executor the items of
:func:`~hpgm_ros.tracking.tracks.compute_prediction` and
:func:`~hpgm_ros.tracking.tracks.compute_update`, each carrying the track's filter and estimate.
Shipped as they are, every batch pickles each filter (cold caches on the worker) and each particle
cloud to a worker and the new cloud back.  :class:`ResidentExecutor` instead

* gives each track (its filter object) one worker for its life (the least loaded one when the
  track's first work is farmed) and installs the filter there once;
* keeps every estimate a worker computed *on that worker*, under a version number the executor
  assigns, and returns to the committing process a :class:`ResidentState`: the estimate with its
  mixture, epoch, counters and observation history (sent back as "the parent's history plus this
  observation" whenever it is that: a few bytes), whose particles and labels stay on the worker
  until something reads them (a snapshot being written, the monitor widening the prior, a local
  re-run): then they are fetched once, transparently;
* sends an estimate the worker does not hold (one the committing process made itself: a birth's
  prior, a monitor's widened re-run) once, with the first work on it;
* releases a version on its worker when the committing process drops its last reference to it
  (``weakref.finalize``; the releases ride with the next batch's work), and a track's filter when
  its filter object dies.

So per batch a track costs one observation out and one :class:`ResidentState` summary back
(a few kB: the mixture's moments), and the workers' filters keep their caches.  The functions run
on the worker are the serial run's (:func:`~hpgm_ros.tracking.tracks.compute_prediction`,
:func:`~hpgm_ros.tracking.tracks.compute_update`) on the same inputs: the filter's decisions that
depend on the committing process (``allow_gaussian`` with the session's monitor, the last
observation it was asked for) travel with each update, so the results are the serial run's bit
for bit (the worker is another process of the same build; on another CPU type the last bits of
floating point may differ).  The committing process stays the single writer of state, files and
topics: a worker only computes and keeps what it computed.

:class:`ResidentStore` is the worker's side (a plain object: any transport runs its
:meth:`~ResidentStore.run`); :class:`InProcessResidentExecutor` runs stores in this process behind a
pickle round trip (the tests' transport); the Dask transport is
:class:`hpgm_ros.commands.catalog_dask.DaskExecutor`.

A lost worker (:class:`WorkerLost` from the transport) does not lose its tracks: the failed batch
is rolled back, every estimate the committing process holds of that worker's tracks is rebuilt in
place (:meth:`ResidentExecutor._lose`: a full estimate already here, read or brought back with its
update, stays as it is; one known only by its summary gets its particles re-drawn from the
mixture it reported, from the track's own ``recovery`` stream, an approximation of the lost
cloud, labelled so in :attr:`ResidentState.rebuilt`), their filters go to the surviving workers
with the next work, and the batch is sent again.  With no worker left the executor returns
:data:`~hpgm_ros.tracking.parallel.NOT_COMPUTED` for every item (the catalog computes in its
own process) when ``local_fallback`` is set, and raises otherwise.  Pure numpy (no Dask here).
"""
from __future__ import annotations

import itertools
import pickle
import threading
import weakref
from dataclasses import fields
from typing import Any, Callable

import numpy as np

from hpgm_ros.filters.stages import FilterState
from hpgm_ros.tracking.gaussian_mode import particle_count

__all__ = ["ResidentState", "ResidentStore", "ResidentExecutor", "InProcessResidentExecutor", "particle_count",
           "plain_state", "WorkerLost", "rebuild_from_mixture", "REBUILT_FULL", "REBUILT_MIXTURE"]

#: the fields of a :class:`FilterState` a :class:`ResidentState` leaves on its worker until read
LAZY_FIELDS = ("particles", "labels")
#: :attr:`ResidentState.rebuilt` ``["from"]`` after its worker was lost: the whole estimate was here
#: (nothing lost), or only its summary (particles re-drawn from its mixture)
REBUILT_FULL, REBUILT_MIXTURE = "full state", "mixture"


class WorkerLost(ConnectionError):
    """Workers holding tracks of a :class:`ResidentExecutor` left (a transport failure, not a
    filter's: not a ``RuntimeError``, which would delete the tracks as diverged); ``addresses``:
    the workers lost."""

    def __init__(self, message: str, addresses=()):
        super().__init__(message)
        self.addresses = tuple(addresses)


def rebuild_from_mixture(st: FilterState, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` particles (ECI km, km/s) and their component labels drawn from ``st.mixture``: an
    estimate whose cloud was lost, rebuilt from what it reported (the mixture fitted to that cloud,
    or its kernel-smoothed copy where a PGM-I mixture stood without an accepted refit: same mean
    and covariance, smoother; the shape inside each component beyond its mean and covariance is
    not recovered)."""
    if st.mixture is None:
        raise RuntimeError("an estimate without a mixture cannot be rebuilt")
    particles, labels = st.mixture.sample(int(n), rng, return_labels=True)
    return particles, labels
_FIELD_NAMES = tuple(f.name for f in fields(FilterState))


def _lazy_property(name: str) -> property:
    slot = "_lazy_" + name

    def get(self):
        d = self.__dict__
        if slot not in d:
            self._materialize()
        return d[slot]

    def set_(self, value):   # FilterState.__init__ (dataclasses.replace) sets it: a local value
        self.__dict__[slot] = value

    return property(get, set_, doc=f"``FilterState.{name}`` (fetched from the worker on first read)")


class ResidentState(FilterState):
    """A :class:`FilterState` whose ``particles`` and ``labels`` live on a worker.

    Reading either fetches both once (``fetch() -> (particles, labels)``); everything else (epoch,
    counters, mixture, observation history and its prior, pending) is local.  ``n_particles``
    answers the common question without a fetch (:func:`particle_count`).  Pickled or copied with
    :func:`dataclasses.replace` it becomes a plain, local estimate.  ``rebuilt``: None, or after its
    worker was lost ``{"worker", "from"}`` (:data:`REBUILT_FULL` / :data:`REBUILT_MIXTURE`).
    """

    particles = _lazy_property("particles")
    labels = _lazy_property("labels")

    @classmethod
    def of(cls, summary: FilterState, n_particles: int | None, history: tuple,
           fetch: Callable[[], tuple] | None, full: tuple | None = None, *, address=None,
           recovery_seed: np.random.SeedSequence | None = None) -> "ResidentState":
        """The resident estimate of ``summary`` (its lazy fields and history ignored) with the
        observation ``history``; ``full``: the lazy fields already at hand (no fetch needed, the
        estimate still resident for the next work); ``address``: its worker; ``recovery_seed``:
        the track's stream for a rebuild from the mixture should that worker be lost."""
        obj = cls.__new__(cls)
        d = obj.__dict__
        for name in _FIELD_NAMES:
            if name not in LAZY_FIELDS:
                d[name] = summary.__dict__[name]
        d["history"] = tuple(history)
        d["n_particles"] = n_particles
        d["n_history"] = len(d["history"])
        d["_fetch"] = fetch
        d["_address"] = address
        d["_recovery_seed"] = recovery_seed
        d["rebuilt"] = None
        if full is not None:
            obj._set_lazy(full)
        return obj

    @property
    def resident(self) -> bool:
        """True while the lazy fields have not been read here."""
        return "_lazy_particles" not in self.__dict__

    def _set_lazy(self, full: tuple) -> None:
        particles, labels = full
        d = self.__dict__
        d["_lazy_particles"], d["_lazy_labels"] = particles, labels

    def _materialize(self) -> None:
        d = self.__dict__
        fetch = d.get("_fetch")
        if fetch is None:
            where = f" (worker {d['_address']} lost)" if d.get("_lost") else " (its executor is closed?)"
            raise RuntimeError("a resident estimate without its worker's copy" + where)
        try:
            full = fetch()
        except WorkerLost:
            if "_lazy_particles" in d:   # the executor rebuilt it in place when it found the worker gone
                d["_fetch"] = None
                return
            raise
        self._set_lazy(full)
        d["_fetch"] = None

    def _lose(self) -> dict | None:
        """Its worker is gone: rebuild in place (module docstring); the new :attr:`rebuilt`, or None
        when it cannot be rebuilt (no recovery stream or no mixture: reading it then raises)."""
        d = self.__dict__
        d["_fetch"] = None
        d["_lost"] = True
        if "_lazy_particles" in d:
            d["rebuilt"] = {"worker": str(d["_address"]), "from": REBUILT_FULL}
            return d["rebuilt"]
        seed, n = d.get("_recovery_seed"), d.get("n_particles")
        if seed is None or n is None or self.mixture is None:
            return None
        # the track's own recovery stream, one child per estimate (its update count): the same
        # estimate rebuilt twice draws the same cloud, and no other stream of the track is touched
        child = np.random.SeedSequence(seed.entropy, spawn_key=tuple(seed.spawn_key) + (int(self.n_updates),),
                                       pool_size=seed.pool_size)
        self._set_lazy(rebuild_from_mixture(self, int(n), np.random.default_rng(child)))
        d["rebuilt"] = {"worker": str(d["_address"]), "from": REBUILT_MIXTURE,
                        "components": int(self.mixture.n_components), "particles": int(n)}
        return d["rebuilt"]

    def __reduce__(self):
        return (FilterState, tuple(getattr(self, name) for name in _FIELD_NAMES))


def plain_state(st: FilterState) -> FilterState:
    """``st`` as a plain :class:`FilterState` (a :class:`ResidentState` fetched)."""
    if type(st) is FilterState:
        return st
    return FilterState(*(getattr(st, name) for name in _FIELD_NAMES))


def _summary(st: FilterState, parent: FilterState, meas) -> tuple:
    """What goes back for a new estimate: the estimate without its lazy fields and its history,
    the number of particles, and the history encoded against the parent's (:func:`_history_of`)."""
    d = {name: st.__dict__[name] for name in _FIELD_NAMES if name not in LAZY_FIELDS}
    d["history"] = ()
    light = FilterState(**d)
    n = None if st.particles is None else int(st.particles.shape[0])
    return light, n, _history_code(st.history, parent.history, meas)


def _tail_of(parent: tuple, m: int) -> tuple:
    return parent[len(parent) - m:] if m > 0 else ()


def _history_code(new: tuple, parent: tuple, meas) -> tuple:
    """``new`` as ``("tail", n)`` when it is ``(parent + (meas,))[-n:]`` (what an update that fuses
    ``meas`` appends; the same objects), ``("keep", n)`` when it is ``parent[-n:]``, else
    ``("full", new)``."""
    n = len(new)
    if n and new[-1] is meas and len(parent) >= n - 1 and all(
            a is b for a, b in zip(new[:-1], _tail_of(parent, n - 1), strict=True)):
        return ("tail", n)
    if len(parent) >= n and all(a is b for a, b in zip(new, _tail_of(parent, n), strict=True)):
        return ("keep", n)
    return ("full", tuple(new))


def _history_of(code: tuple, parent: tuple, meas) -> tuple:
    """The history :func:`_history_code` encoded, from this process's copies of ``parent`` and ``meas``."""
    kind, arg = code
    if kind == "tail":
        return (tuple(parent) + (meas,))[len(parent) + 1 - arg:]
    if kind == "keep":
        return _tail_of(tuple(parent), arg)
    return tuple(arg)


class ResidentStore:
    """A worker's filters and estimates, by track key and version (module docstring).

    :meth:`run` executes a list of operations in order and returns one result per operation:

    * ``("filter", key, filt)``: install a track's filter; ``("drop", key)``: forget it (its
      estimates go with the last release);
    * ``("put", key, version, state)``: hold an estimate made elsewhere;
      ``("release", key, version)``: forget one;
    * ``("predict", key, version, rng_state, t_s, site, n_particles, gaussian)``:
      :func:`~hpgm_ros.tracking.tracks.compute_prediction` on the held filter and estimate;
    * ``("update", key, version, new_version, meas, rng_state, allow_gaussian, last_obs, full)``:
      :func:`~hpgm_ros.tracking.tracks.compute_update`; the new estimate is held as
      ``new_version`` and returned as ``(summary, n_particles, history code, lazy fields if full)``
      (:func:`_history_code`);
    * ``("fetch", key, version)``: ``(particles, labels)`` of a held estimate.
    """

    def __init__(self) -> None:
        self.filters: dict[int, Any] = {}
        self.states: dict[int, dict[int, FilterState]] = {}

    def run(self, ops: list) -> list:
        return [self._op(op) for op in ops]

    def _gc(self, key: int) -> None:
        if key not in self.filters and not self.states.get(key):
            self.states.pop(key, None)

    def _op(self, op: tuple):
        from hpgm_ros.tracking.tracks import compute_prediction, compute_update

        kind, key = op[0], op[1]
        if kind == "filter":
            self.filters[key] = op[2]
            return None
        if kind == "drop":
            self.filters.pop(key, None)
            self._gc(key)
            return None
        if kind == "put":
            self.states.setdefault(key, {})[op[2]] = op[3]
            return None
        if kind == "release":
            self.states.get(key, {}).pop(op[2], None)
            self._gc(key)
            return None
        st = self.states.get(key, {}).get(op[2])
        if st is None:
            return ("error", RuntimeError(f"track {key} version {op[2]} is not held by this worker"))
        if kind == "fetch":   # needs no filter: a dropped track's estimates stay readable until released
            return (st.particles, st.labels)
        filt = self.filters.get(key)
        if filt is None:
            return ("error", RuntimeError(f"track {key}'s filter is not held by this worker"))
        if kind == "predict":
            return compute_prediction((filt, st, *op[3:8]))
        if kind == "update":
            new_version, meas, rng_state, allow, last_obs, full = op[3:9]
            if hasattr(filt, "allow_gaussian"):
                filt.allow_gaussian = bool(allow)
                filt._last_obs = last_obs
            res = compute_update((filt, st, meas, rng_state))
            if res[0] != "ok":
                return res
            new = res[1]
            self.states[key][new_version] = new
            light, n, hist = _summary(new, st, meas)
            lazy = (new.particles, new.labels) if full else None
            return ("ok", (light, n, hist, lazy), *res[2:])
        raise ValueError(f"unknown resident operation {kind!r}")


class ResidentExecutor:
    """The client side (module docstring): ``map(fn, items)`` for the catalog's two per-track
    functions, any other ``fn`` computed here.  A transport subclass provides ``addresses`` (one
    per worker) and ``_run(batches) -> results`` (``batches``: ``{address: ops}``; results
    ``{address: list}``; :class:`WorkerLost` naming the workers that left) and ``_fetch_one(address, op)``.

    ``farm_gaussian``: farm Gaussian-mode predictions and updates too (with resident estimates a
    Gaussian-mode update costs its worker milliseconds and the transfer a few kB); ``full_states``:
    bring every new estimate's lazy fields back with it (the catalog sets it when it writes
    snapshots: each update's snapshot reads them anyway); ``local_fallback``: with every worker
    lost, answer :data:`~hpgm_ros.tracking.parallel.NOT_COMPUTED` (the catalog computes in its own
    process) instead of raising :class:`WorkerLost`.  ``lost``: the workers lost so far, ``rebuilt``:
    the estimates rebuilt after a loss, by how (:data:`REBUILT_FULL`, :data:`REBUILT_MIXTURE`,
    ``"unrecoverable"``).
    """

    farm_gaussian = True

    def __init__(self, addresses: list, *, local_fallback: bool = True):
        if not addresses:
            raise ValueError("a resident executor needs at least one worker")
        self.addresses = list(addresses)
        self.workers = len(self.addresses)
        self.full_states = False
        self.local_fallback = bool(local_fallback)
        self._lock = threading.RLock()   # finalizers may run inside map (a gc pass)
        self._keys = itertools.count()
        self._versions = itertools.count(1)
        self._slots: dict[int, tuple[int, Any]] = {}     # id(filter) -> (key, address)
        self._known: dict[int, tuple[int, int, Any]] = {}   # id(state) -> (key, version, address) held there
        self._states: weakref.WeakValueDictionary = weakref.WeakValueDictionary()   # id -> ResidentState made here
        self._load = dict.fromkeys(self.addresses, 0)
        self._pending: dict[Any, list] = {a: [] for a in self.addresses}   # releases to send
        self.n_puts = self.n_fetches = 0
        self.lost: list = []
        self.rebuilt: dict[str, int] = {REBUILT_FULL: 0, REBUILT_MIXTURE: 0, "unrecoverable": 0}
        self.n_batches_redone = 0
        #: one entry per track and loss (its newest estimate rebuilt: ``filter_id``, ``n_updates``,
        #: ``t_s``, ``worker``, ``from``); the catalog's manager takes them (:meth:`take_rebuilt`)
        self.rebuild_log: list[dict] = []

    # ------------------------------------------------------------------ bookkeeping (finalizers)
    def _forget_state(self, sid: int, address, key: int, version: int) -> None:
        with self._lock:
            if self._known.get(sid) == (key, version, address):
                del self._known[sid]
            if address in self._pending:   # not a lost worker's
                self._pending[address].append(("release", key, version))

    def _forget_filter(self, fid: int, address, key: int) -> None:
        with self._lock:
            if self._slots.get(fid, (None,))[0] == key:
                del self._slots[fid]
            if address in self._load:
                self._load[address] -= 1
                self._pending[address].append(("drop", key))

    def _register(self, st: FilterState, key: int, version: int, address) -> weakref.finalize:
        self._known[id(st)] = (key, version, address)
        return weakref.finalize(st, self._forget_state, id(st), address, key, version)

    def _slot(self, filt, ops: dict, undo: list) -> tuple[int, Any]:
        slot = self._slots.get(id(filt))
        if slot is not None:
            return slot
        address = min(self.addresses, key=lambda a: self._load[a])   # the least loaded, the first on ties
        key = next(self._keys)
        self._load[address] += 1
        self._slots[id(filt)] = slot = (key, address)
        fin = weakref.finalize(filt, self._forget_filter, id(filt), address, key)
        undo.append(("filter", id(filt), address, key, fin))
        ops[address].append(("filter", key, filt))
        return slot

    def _version_of(self, st: FilterState, key: int, address, ops: dict, undo: list) -> int:
        held = self._known.get(id(st))
        if held is not None and held[0] == key and held[2] == address:
            return held[1]
        version = next(self._versions)
        ops[address].append(("put", key, version, plain_state(st)))
        self.n_puts += 1
        fin = self._register(st, key, version, address)
        undo.append(("put", id(st), address, key, version, fin))
        return version

    def _roll_back(self, ops: dict, undo: list, new_versions: list) -> None:
        """A batch that failed (the transport raised): forget what it would have made held (so the
        next batch installs and sends them again instead of meeting "not held"), and queue again
        the releases it carried, plus releases of whatever it may have left on a worker that did
        run its part (both are no-ops on a worker that holds nothing of them)."""
        with self._lock:
            for entry in reversed(undo):
                if entry[0] == "filter":
                    _, fid, address, key, fin = entry
                    if fin.detach() is None:   # it ran already: its own release is queued
                        continue
                    if self._slots.get(fid, (None,))[0] == key:
                        del self._slots[fid]
                    self._load[address] -= 1
                    self._pending[address].append(("drop", key))
                else:
                    _, sid, address, key, version, fin = entry
                    if fin.detach() is None:   # it ran already: its own release is queued
                        continue
                    if self._known.get(sid) == (key, version, address):
                        del self._known[sid]
                    self._pending[address].append(("release", key, version))
            for address, key, version in new_versions:
                self._pending[address].append(("release", key, version))
            for address, batch in ops.items():
                carried = [op for op in batch if op[0] in ("release", "drop")]
                self._pending[address][:0] = carried

    def _lose(self, addresses) -> list:
        """Workers ``addresses`` are gone: take them out of the pool, forget what they held (their
        tracks' filters are installed on a surviving worker with their next work, their estimates
        sent again), and rebuild in place every estimate of this process that lived only there
        (module docstring).  Returns the addresses newly lost."""
        with self._lock:
            gone = [a for a in addresses if a in self._load]
            if not gone:
                return []
            for a in gone:
                self.addresses.remove(a)
                del self._load[a]
                del self._pending[a]
            self.workers = len(self.addresses)
            self.lost.extend(gone)
            for fid, (_key, a) in list(self._slots.items()):
                if a in gone:
                    del self._slots[fid]
            for sid, held in list(self._known.items()):
                if held[2] in gone:
                    del self._known[sid]
            newest: dict[int, dict] = {}   # per track (its filter), the newest estimate rebuilt
            for st in list(self._states.values()):
                if st.__dict__.get("_address") in gone and not st.__dict__.get("_lost"):
                    how = st._lose()
                    self.rebuilt["unrecoverable" if how is None else how["from"]] += 1
                    fid = st.__dict__.get("_filter_id")
                    entry = {"filter_id": fid, "n_updates": int(st.n_updates), "t_s": st.t_s,
                             **(how or {"worker": str(st.__dict__.get("_address")), "from": "unrecoverable"})}
                    if fid not in newest or entry["n_updates"] > newest[fid]["n_updates"]:
                        newest[fid] = entry
            self.rebuild_log.extend(newest.values())
        return gone

    def take_rebuilt(self) -> list[dict]:
        """The :attr:`rebuild_log` entries since the last call."""
        with self._lock:
            out, self.rebuild_log = self.rebuild_log, []
        return out

    def _no_worker_left(self, why: BaseException | None = None) -> None:
        if not self.local_fallback:
            msg = (f"every worker of the catalog's executor is lost ({', '.join(map(str, self.lost))}) and "
                   "local_fallback is off: the batch cannot be computed")
            raise WorkerLost(msg, tuple(self.lost)) from why

    # ------------------------------------------------------------------ the executor
    def map(self, fn: Callable, items) -> list:
        from hpgm_ros.tracking.parallel import NOT_COMPUTED
        from hpgm_ros.tracking.tracks import compute_prediction, compute_update

        items = list(items)
        if fn is not compute_prediction and fn is not compute_update:
            return [fn(x) for x in items]
        if not items:
            return []
        while True:
            if not self.addresses:
                self._no_worker_left()
                return [NOT_COMPUTED] * len(items)
            try:
                return self._map_once(fn, items)
            except WorkerLost as exc:
                # the batch was rolled back; its estimates on the lost workers are rebuilt here, so
                # the same items, sent again, put them on the survivors: nothing lost, nothing twice
                if not self._lose(exc.addresses):
                    raise   # no worker of the pool named: nothing to recover from
                self.n_batches_redone += 1

    def _map_once(self, fn, items: list) -> list:
        undo: list = []           # what this batch made held, undone if it fails
        new_versions: list = []   # (address, key, version) the updates would create
        with self._lock:
            ops: dict[Any, list] = {a: list(p) for a, p in self._pending.items()}
            for p in self._pending.values():
                p.clear()
            try:
                where = self._ops_of(fn, items, ops, undo, new_versions)
            except BaseException:
                self._roll_back(ops, undo, new_versions)
                raise
        try:
            results = self._run({a: o for a, o in ops.items() if o})
        except BaseException:
            self._roll_back(ops, undo, new_versions)
            raise
        out = []
        for (address, i, key, new_version), item in zip(where, items, strict=True):
            res = results[address][i]
            if new_version is not None and isinstance(res, tuple) and len(res) == 6 and res[0] == "ok":
                light, n, hist, lazy = res[1]
                fetch = _Fetch(self, address, key, new_version)
                history = _history_of(hist, item[1].history, item[2])
                rs = ResidentState.of(light, n, history, fetch, lazy, address=address,
                                      recovery_seed=getattr(item[0], "recovery_seed", None))
                rs.__dict__["_filter_id"] = id(item[0])
                with self._lock:
                    self._register(rs, key, new_version, address)
                    self._states[id(rs)] = rs
                res = ("ok", rs, *res[2:])
            out.append(res)
        return out

    def _ops_of(self, fn, items: list, ops: dict, undo: list, new_versions: list) -> list:
        """Append each item's operation to its worker's list; per item (address, index of its op,
        key, new version or None)."""
        from hpgm_ros.tracking.tracks import compute_prediction

        where = []
        for item in items:
            filt, st = item[0], item[1]
            key, address = self._slot(filt, ops, undo)
            version = self._version_of(st, key, address, ops, undo)
            if fn is compute_prediction:
                op = ("predict", key, version, *item[2:7])
                new_version = None
            else:
                meas, rng_state = item[2], item[3]
                allow = bool(getattr(filt, "allow_gaussian", False))
                if allow and hasattr(filt, "_monitor_quiet"):
                    allow = filt._monitor_quiet()   # the worker's filter has no monitor: decided here
                new_version = next(self._versions)
                new_versions.append((address, key, new_version))
                op = ("update", key, version, new_version, meas, rng_state, allow,
                      getattr(filt, "_last_obs", None), self.full_states)
            where.append((address, len(ops[address]), key, new_version))
            ops[address].append(op)
        return where

    def fetch(self, address, key: int, version: int) -> tuple:
        """The lazy fields of one held estimate (:class:`ResidentState` calls it).  A lost worker
        is taken out of the pool and its estimates rebuilt (:meth:`_lose`) before this raises
        :class:`WorkerLost`."""
        self.n_fetches += 1
        try:
            res = self._fetch_one(address, ("fetch", key, version))
        except WorkerLost as exc:
            self._lose(exc.addresses)
            raise
        if isinstance(res, tuple) and len(res) == 2 and isinstance(res[0], str) and res[0] == "error":
            raise res[1]
        return res

    def _run(self, batches: dict) -> dict:   # pragma: no cover - the transports implement it
        raise NotImplementedError

    def _fetch_one(self, address, op) -> Any:   # pragma: no cover
        raise NotImplementedError


class _Fetch:
    """A resident estimate's way back to its worker (a callable holding the executor)."""

    __slots__ = ("ex", "address", "key", "version")

    def __init__(self, ex: ResidentExecutor, address, key: int, version: int):
        self.ex, self.address, self.key, self.version = ex, address, key, version

    def __call__(self) -> tuple:
        return self.ex.fetch(self.address, self.key, self.version)


class InProcessResidentExecutor(ResidentExecutor):
    """``workers`` :class:`ResidentStore` objects in this process, every operation list and result
    through a pickle round trip (what a transport does): the reference transport of the tests."""

    def __init__(self, workers: int = 2, *, local_fallback: bool = True):
        super().__init__([f"inproc-{k}" for k in range(int(workers))], local_fallback=local_fallback)
        self.stores = {a: ResidentStore() for a in self.addresses}
        self.bytes_out = self.bytes_back = 0

    def kill(self, address) -> None:
        """Worker ``address`` dies: what it held is gone; work sent to it raises :class:`WorkerLost`
        (the workers before it in a batch have run their part, as on a cluster)."""
        self.stores.pop(address, None)

    def _call(self, address, ops: list) -> list:
        if address not in self.stores:
            raise WorkerLost(f"in-process worker {address} is gone", (address,))
        blob = pickle.dumps(ops, protocol=pickle.HIGHEST_PROTOCOL)
        self.bytes_out += len(blob)
        res = pickle.dumps(self.stores[address].run(pickle.loads(blob)), protocol=pickle.HIGHEST_PROTOCOL)
        self.bytes_back += len(res)
        return pickle.loads(res)

    def _run(self, batches: dict) -> dict:
        return {a: self._call(a, ops) for a, ops in batches.items()}

    def _fetch_one(self, address, op):
        return self._call(address, [op])[0]

    def held(self) -> int:
        """Estimates held over all stores (for the tests of the releases)."""
        return sum(len(v) for s in self.stores.values() for v in s.states.values())

