"""Run independent tasks serially, on a local Dask cluster or on a Dask scheduler: the one
runner of ``study`` and ``reproduce``.

:func:`run_tasks` calls ``fn(item)`` for every item and hands each result (or the error) to
``on_result`` **in the calling process**, as it finishes, so the caller writes the output files
itself (a remote worker needs no shared file system) and an interrupted study keeps every run
that finished.

* ``jobs=0``, no scheduler: serial, in this process, in the order given;
* ``jobs=N >= 1``, no scheduler: a ``distributed.LocalCluster`` of ``N`` worker *processes* with
  one thread each, listening on 127.0.0.1 only, no dashboard, no memory limit; it is shut down
  when the tasks are done;
* ``scheduler="tcp://HOST:PORT"``: the workers of that running Dask scheduler (started with
  ``dask scheduler`` / ``dask worker ... --nthreads 1``; they must import the same hpgm_ros and
  its requirements).

Every task first sets the worker's BLAS/OpenMP pools to ``blas_threads``
(:func:`hpgm_ros.threads.limit_threads`; one thread is the fast setting and also what makes the
processes not compete).  A task's result depends only on its item (each run seeds its own
streams, :func:`hpgm_ros.astro.random.run_streams`), so serial, local-cluster and remote runs
give bit-identical results with the same thread count (test/test_study.py checks it).
"""
from __future__ import annotations

import logging
import sys
from typing import Any, Callable, Sequence

from hpgm_ros.threads import DEFAULT_BLAS_THREADS, limit_threads

__all__ = ["run_tasks", "TaskError"]


class TaskError(Exception):
    """A task raised: ``text`` is ``"<ExceptionType>: <message>"`` (from the worker)."""


def _call(fn: Callable[[Any], Any], item: Any, blas_threads: int) -> Any:
    limit_threads(blas_threads)
    return fn(item)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], on_result: Callable[[int, Any, Any, str | None], None],
              *, jobs: int = 0, scheduler: str | None = None, blas_threads: int = DEFAULT_BLAS_THREADS,
              keys: Sequence[str] | None = None) -> None:
    """Run ``fn(item)`` for every item; call ``on_result(index, item, result, error)`` as each ends.

    Parameters
    ----------
    fn : a module-level function (pickled to the workers by reference)
    items : the task arguments (picklable), submitted in this order (earlier first)
    on_result : called in this process; ``error`` is None on success, else the exception text
        (then ``result`` is None); a task that raised does not stop the others
    jobs : 0 = serial in this process; N >= 1 = local cluster of N single-threaded processes
    scheduler : address of a running Dask scheduler (``tcp://HOST:PORT``); overrides ``jobs``
    blas_threads : BLAS/OpenMP threads of each worker (and of the serial run)
    keys : Dask task keys (unique per item; default ``task-<index>``)
    """
    items = list(items)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise ValueError(f"jobs must be an int >= 0, got {jobs!r}")
    if not items:
        return
    if scheduler is None and jobs == 0:
        for i, item in enumerate(items):
            try:
                res = _call(fn, item, blas_threads)
            except Exception as exc:  # noqa: BLE001 - reported per task, the others go on
                on_result(i, item, None, _error_text(exc))
                continue
            on_result(i, item, res, None)
        return

    from distributed import Client, LocalCluster, as_completed

    keys = list(keys) if keys is not None else [f"task-{i}" for i in range(len(items))]
    if len(set(keys)) != len(items):
        raise ValueError("keys must be unique, one per item")
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=min(jobs, len(items)), threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address=None, memory_limit=0,
                               silence_logs=logging.ERROR)
    client = Client(cluster if cluster is not None else scheduler)
    try:
        futures = {client.submit(_call, fn, item, blas_threads, key=key, pure=False, priority=len(items) - i): i
                   for i, (item, key) in enumerate(zip(items, keys, strict=False))}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # noqa: BLE001 - the task's exception, re-raised by dask
                on_result(i, items[i], None, _error_text(exc))
            else:
                on_result(i, items[i], res, None)
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        sys.stderr.flush()
