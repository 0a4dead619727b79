"""The catalog's per-track work on Dask: :class:`DaskExecutor` (``--jobs N`` or a TLS scheduler).

An executor for :class:`hpgm_ros.tracking.catalog.Catalog` (:mod:`hpgm_ros.tracking.parallel`):
each batch's per-track predictions and updates are submitted to the cluster and gathered in
order; the catalog's process commits them (it stays the one writer of state, files and topics).
The cluster is the one of :mod:`hpgm_ros.commands.runner`: a local one of ``jobs`` single-threaded
worker processes on 127.0.0.1 with mutual TLS from temporary in-memory credentials, or a running
scheduler reached over ``tls://`` with the given :class:`distributed.security.Security` (plain
``tcp://`` only with ``insecure``).  Trust: docs/RELIABILITY.md, "Dask" (a result is a pickle).
"""
from __future__ import annotations

import time

from hpgm_ros.commands.runner import check_scheduler, local_cluster
from hpgm_ros.threads import DEFAULT_BLAS_THREADS, limit_threads

__all__ = ["DaskExecutor"]


def _cpu_s() -> float:
    return time.process_time()


def _call(fn, item, blas_threads):
    limit_threads(blas_threads)
    return fn(item)


class DaskExecutor:
    """``map(fn, items)`` on Dask workers, results in order (module docstring).

    ``jobs``: workers of a local cluster (>= 1) when ``scheduler`` is None; ``scheduler``: a
    running scheduler's address (``tls://HOST:PORT``). Use as a context manager or call
    :meth:`close`.  :meth:`cpu_s` is the sum of the workers' process CPU times (s).
    """

    def __init__(self, jobs: int = 2, scheduler: str | None = None, *, security=None, insecure: bool = False,
                 blas_threads: int = DEFAULT_BLAS_THREADS):
        from distributed import Client

        if scheduler is None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
            raise ValueError(f"jobs must be an int >= 1 for a local cluster, got {jobs!r}")
        self.cluster = None
        if scheduler is None:
            self.cluster, security = local_cluster(jobs)
        else:
            check_scheduler(scheduler, security, insecure)
        self.client = Client(self.cluster if self.cluster is not None else scheduler, security=security)
        if scheduler is not None:
            self.client.wait_for_workers(1)
        self.workers = len(self.client.scheduler_info()["workers"])
        self.blas_threads = blas_threads

    def map(self, fn, items):
        items = list(items)
        if not items:
            return []
        futures = self.client.map(_call, [fn] * len(items), items, [self.blas_threads] * len(items), pure=False)
        try:
            return self.client.gather(futures)
        finally:
            for f in futures:
                f.release()

    def cpu_s(self) -> float:
        return float(sum(self.client.run(_cpu_s).values()))

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
