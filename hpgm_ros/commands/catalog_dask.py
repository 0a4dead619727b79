"""The catalog's per-track work on Dask: :class:`DaskExecutor` (``--jobs N`` or a TLS scheduler).

A :class:`~hpgm_ros.tracking.resident.ResidentExecutor` for :class:`hpgm_ros.tracking.catalog.Catalog`:
each track's filter and estimates stay on one worker (a :class:`~hpgm_ros.tracking.resident.ResidentStore`
per worker process), each batch sends one task per worker with its tracks' observations and
gets back the small summaries; the catalog's process commits them (it stays the one writer of
state, files and topics).  The cluster is the one of :mod:`hpgm_ros.commands.runner`: a local one
of ``jobs`` single-threaded worker processes on 127.0.0.1 with mutual TLS from temporary in-memory
credentials, or a running scheduler reached over ``tls://`` with the given
:class:`distributed.security.Security` (plain ``tcp://`` only with ``insecure``).  Trust:
docs/RELIABILITY.md, "Dask" (a result is a pickle).
"""
from __future__ import annotations

import time
import uuid

from hpgm_ros.commands.runner import check_scheduler, local_cluster
from hpgm_ros.threads import DEFAULT_BLAS_THREADS, limit_threads
from hpgm_ros.tracking.resident import ResidentExecutor, ResidentStore, WorkerLost

__all__ = ["DaskExecutor", "WorkerLost"]


def _cpu_s() -> float:
    return time.process_time()


#: the resident stores of the workers of this process, by (worker address, executor id): every
#: executor numbers its tracks from 0 and its versions from 1, so two executors sharing a
#: scheduler (and so workers) each need their own store
_STORES: dict = {}
#: the worker addresses of this process whose threads were limited
_LIMITED: set = set()


def _run_ops(ops, blas_threads, executor_id):
    from distributed import get_worker

    address = get_worker().address
    store = _STORES.get((address, executor_id))
    if store is None:
        if address not in _LIMITED:
            # once per worker (threadpoolctl costs milliseconds a call): one thread for BLAS and the
            # compiled propagator, each worker process being one core's worth of the cluster
            limit_threads(blas_threads, blas_threads)
            _LIMITED.add(address)
        store = _STORES[(address, executor_id)] = ResidentStore()
    return store.run(ops)


def _drop_stores(executor_id) -> int:
    """Forget the stores of executor ``executor_id`` in this process; how many there were."""
    keys = [k for k in _STORES if k[1] == executor_id]
    for k in keys:
        del _STORES[k]
    return len(keys)


def _held_by_executor() -> dict:
    """``{executor id: estimates held}`` over the stores of this process (diagnostics, tests)."""
    out: dict = {}
    for (_a, eid), store in _STORES.items():
        out[eid] = out.get(eid, 0) + sum(len(v) for v in store.states.values())
    return out


class DaskExecutor(ResidentExecutor):
    """The catalog's executor on Dask workers (module docstring).

    ``jobs``: workers of a local cluster (>= 1) when ``scheduler`` is None; ``scheduler``: a
    running scheduler's address (``tls://HOST:PORT``); ``farm_gaussian``: farm Gaussian-mode
    work too (default True).  Use as a context manager or call :meth:`close`.  :meth:`cpu_s` is
    the sum of the workers' process CPU times (s).  The workers present at the start are the ones
    used (a track stays on its worker); one that left the cluster (checked before each batch and
    every :attr:`poll_s` while it runs, instead of waiting forever) is :class:`WorkerLost`: its
    tracks are rebuilt and moved to the surviving workers, or computed in this process when none
    survives and ``local_fallback`` is set (else the batch raises;
    :class:`~hpgm_ros.tracking.resident.ResidentExecutor`, docs/CATALOG.md "A lost worker").
    """

    def __init__(self, jobs: int = 2, scheduler: str | None = None, *, security=None, insecure: bool = False,
                 blas_threads: int = DEFAULT_BLAS_THREADS, farm_gaussian: bool = True, local_fallback: bool = True):
        from distributed import Client

        if scheduler is None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
            raise ValueError(f"jobs must be an int >= 1 for a local cluster, got {jobs!r}")
        self.cluster = None
        if scheduler is None:
            import dask

            # no statistical profiler on the workers: it samples the running task every 10 ms, CPU the
            # catalog's updates would pay (measured: the workers spent ~1.7x the serial CPU with it)
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                self.cluster, security = local_cluster(jobs)
        else:
            check_scheduler(scheduler, security, insecure)
        self.client = Client(self.cluster if self.cluster is not None else scheduler, security=security)
        if scheduler is None:
            self.client.wait_for_workers(jobs)
        else:
            self.client.wait_for_workers(1)
        super().__init__(sorted(self.client.scheduler_info()["workers"]), local_fallback=local_fallback)
        self.executor_id = uuid.uuid4().hex   # this executor's stores on the workers
        self.blas_threads = blas_threads
        self.farm_gaussian = bool(farm_gaussian)

    #: seconds between checks, while a batch runs, that its workers are still in the cluster
    poll_s = 5.0

    def _check_workers(self, addresses) -> None:
        live = self.client.scheduler_info()["workers"]
        gone = sorted(a for a in addresses if a not in live)
        if gone:
            raise WorkerLost(f"Dask worker(s) {', '.join(gone)} left the cluster: the estimates they held are lost",
                             gone)

    def _run(self, batches: dict) -> dict:
        from distributed import wait

        # a task pinned to a worker that is gone would wait for it forever: checked before and while
        self._check_workers(batches)
        futures = {a: self.client.submit(_run_ops, ops, self.blas_threads, self.executor_id, workers=[a],
                                          allow_other_workers=False, pure=False) for a, ops in batches.items()}
        try:
            while True:
                try:
                    wait(list(futures.values()), timeout=self.poll_s)
                    break
                except TimeoutError:
                    self._check_workers(batches)
            try:
                got = self.client.gather(list(futures.values()))
            except Exception as exc:
                self._check_workers(batches)   # a task lost with its worker (KilledWorker, cancelled): WorkerLost
                raise exc
        finally:
            for f in futures.values():
                f.release()
        return dict(zip(futures, got, strict=True))

    def _fetch_one(self, address, op):
        return self._run({address: [op]})[address][0]

    def cpu_s(self) -> float:
        return float(sum(self.cpu_by_worker().values()))

    def cpu_by_worker(self) -> dict:
        """Process CPU time (s) of each worker, by address."""
        return {a: float(v) for a, v in self.client.run(_cpu_s).items()}

    def close(self) -> None:
        """Forget this executor's filters and estimates on the workers (other executors sharing the
        scheduler keep theirs), then close the client and the local cluster, if any."""
        try:
            if self.cluster is None and self.client.status == "running":
                self.client.run(_drop_stores, self.executor_id)
        finally:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
