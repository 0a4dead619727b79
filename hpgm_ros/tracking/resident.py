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
  mixture, epoch and counters, whose particles, labels and observation history stay on the worker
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

A lost worker loses the clouds it held: the executor raises, as the non-resident one did for a
failed task.  Pure numpy (no Dask here).
"""
from __future__ import annotations

import itertools
import pickle
import threading
import weakref
from dataclasses import fields
from typing import Any, Callable

from hpgm_ros.filters.stages import FilterState
from hpgm_ros.tracking.gaussian_mode import particle_count

__all__ = ["ResidentState", "ResidentStore", "ResidentExecutor", "InProcessResidentExecutor", "particle_count",
           "plain_state"]

#: the fields of a :class:`FilterState` a :class:`ResidentState` leaves on its worker until read
LAZY_FIELDS = ("particles", "labels", "history")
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
    """A :class:`FilterState` whose ``particles``, ``labels`` and ``history`` live on a worker.

    Reading any of them fetches all three once (``fetch() -> (particles, labels, history)``);
    everything else (epoch, counters, mixture, history prior, pending) is local.  ``n_particles``
    and ``n_history`` answer the common questions without a fetch (:func:`particle_count`).
    Pickled or copied with :func:`dataclasses.replace` it becomes a plain, local estimate.
    """

    particles = _lazy_property("particles")
    labels = _lazy_property("labels")
    history = _lazy_property("history")

    @classmethod
    def of(cls, summary: FilterState, n_particles: int | None, n_history: int,
           fetch: Callable[[], tuple] | None, full: tuple | None = None) -> "ResidentState":
        """The resident estimate of ``summary`` (its lazy fields ignored); ``full``: the lazy fields
        already at hand (no fetch needed, the estimate still resident for the next work)."""
        obj = cls.__new__(cls)
        d = obj.__dict__
        for name in _FIELD_NAMES:
            if name not in LAZY_FIELDS:
                d[name] = summary.__dict__[name]
        d["n_particles"] = n_particles
        d["n_history"] = int(n_history)
        d["_fetch"] = fetch
        if full is not None:
            obj._set_lazy(full)
        return obj

    @property
    def resident(self) -> bool:
        """True while the lazy fields have not been read here."""
        return "_lazy_particles" not in self.__dict__

    def _set_lazy(self, full: tuple) -> None:
        particles, labels, history = full
        d = self.__dict__
        d["_lazy_particles"], d["_lazy_labels"], d["_lazy_history"] = particles, labels, tuple(history)

    def _materialize(self) -> None:
        fetch = self.__dict__.get("_fetch")
        if fetch is None:
            raise RuntimeError("a resident estimate without its worker's copy (its executor is closed?)")
        self._set_lazy(fetch())
        self.__dict__["_fetch"] = None

    def __reduce__(self):
        return (FilterState, tuple(getattr(self, name) for name in _FIELD_NAMES))


def plain_state(st: FilterState) -> FilterState:
    """``st`` as a plain :class:`FilterState` (a :class:`ResidentState` fetched)."""
    if type(st) is FilterState:
        return st
    return FilterState(*(getattr(st, name) for name in _FIELD_NAMES))


def _summary(st: FilterState) -> tuple:
    """What goes back for a new estimate: the estimate without its lazy fields, and their sizes."""
    d = {name: st.__dict__[name] for name in _FIELD_NAMES if name not in LAZY_FIELDS}
    light = FilterState(**d)
    n = None if st.particles is None else int(st.particles.shape[0])
    return light, n, len(st.history)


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
      ``new_version`` and returned as ``(summary, n_particles, n_history, lazy fields if full)``;
    * ``("fetch", key, version)``: ``(particles, labels, history)`` of a held estimate.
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
            return (st.particles, st.labels, st.history)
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
            light, n, n_hist = _summary(new)
            lazy = (new.particles, new.labels, new.history) if full else None
            return ("ok", (light, n, n_hist, lazy), *res[2:])
        raise ValueError(f"unknown resident operation {kind!r}")


class ResidentExecutor:
    """The client side (module docstring): ``map(fn, items)`` for the catalog's two per-track
    functions, any other ``fn`` computed here.  A transport subclass provides ``addresses`` (one
    per worker) and ``_run(batches) -> results`` (``batches``: ``{address: ops}``; results
    ``{address: list}``) and ``_fetch_one(address, op)``.

    ``farm_gaussian``: farm Gaussian-mode predictions and updates too (with resident estimates a
    Gaussian-mode update costs its worker milliseconds and the transfer a few kB); ``full_states``:
    bring every new estimate's lazy fields back with it (the catalog sets it when it writes
    snapshots: each update's snapshot reads them anyway).
    """

    farm_gaussian = True

    def __init__(self, addresses: list):
        if not addresses:
            raise ValueError("a resident executor needs at least one worker")
        self.addresses = list(addresses)
        self.workers = len(self.addresses)
        self.full_states = False
        self._lock = threading.RLock()   # finalizers may run inside map (a gc pass)
        self._keys = itertools.count()
        self._versions = itertools.count(1)
        self._slots: dict[int, tuple[int, Any]] = {}     # id(filter) -> (key, address)
        self._known: dict[int, tuple[int, int]] = {}     # id(state) -> (key, version) held by the track's worker
        self._load = dict.fromkeys(self.addresses, 0)
        self._pending: dict[Any, list] = {a: [] for a in self.addresses}   # releases to send
        self.n_puts = self.n_fetches = 0

    # ------------------------------------------------------------------ bookkeeping (finalizers)
    def _forget_state(self, sid: int, address, key: int, version: int) -> None:
        with self._lock:
            if self._known.get(sid) == (key, version):
                del self._known[sid]
            self._pending[address].append(("release", key, version))

    def _forget_filter(self, fid: int, address, key: int) -> None:
        with self._lock:
            if self._slots.get(fid, (None,))[0] == key:
                del self._slots[fid]
            self._load[address] -= 1
            self._pending[address].append(("drop", key))

    def _register(self, st: FilterState, key: int, version: int, address) -> weakref.finalize:
        self._known[id(st)] = (key, version)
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
        if held is not None and held[0] == key:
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
                    if self._known.get(sid) == (key, version):
                        del self._known[sid]
                    self._pending[address].append(("release", key, version))
            for address, key, version in new_versions:
                self._pending[address].append(("release", key, version))
            for address, batch in ops.items():
                carried = [op for op in batch if op[0] in ("release", "drop")]
                self._pending[address][:0] = carried

    # ------------------------------------------------------------------ the executor
    def map(self, fn: Callable, items) -> list:
        from hpgm_ros.tracking.tracks import compute_prediction, compute_update

        items = list(items)
        if fn is not compute_prediction and fn is not compute_update:
            return [fn(x) for x in items]
        if not items:
            return []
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
        for address, i, key, new_version in where:
            res = results[address][i]
            if new_version is not None and isinstance(res, tuple) and len(res) == 6 and res[0] == "ok":
                light, n, n_hist, lazy = res[1]
                fetch = _Fetch(self, address, key, new_version)
                rs = ResidentState.of(light, n, n_hist, fetch, lazy)
                with self._lock:
                    self._register(rs, key, new_version, address)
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
        """The lazy fields of one held estimate (:class:`ResidentState` calls it)."""
        self.n_fetches += 1
        res = self._fetch_one(address, ("fetch", key, version))
        if isinstance(res, tuple) and len(res) == 2 and res[0] == "error":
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

    def __init__(self, workers: int = 2):
        super().__init__([f"inproc-{k}" for k in range(int(workers))])
        self.stores = {a: ResidentStore() for a in self.addresses}
        self.bytes_out = self.bytes_back = 0

    def _call(self, address, ops: list) -> list:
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

