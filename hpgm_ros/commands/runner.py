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
* ``scheduler="tls://HOST:PORT"``: the workers of that running Dask scheduler (started with
  ``dask scheduler`` / ``dask worker ... --nthreads 1`` and TLS credentials; they must import the
  same hpgm_ros and its requirements), reached with ``security`` (a
  :class:`distributed.security.Security` made from ``--tls-ca``, ``--tls-cert``, ``--tls-key`` by
  :func:`security_from_args`). A plain ``tcp://`` scheduler is refused unless ``insecure=True``
  (``--insecure``).

Trust (docs/RELIABILITY.md, "Dask"): a Dask result is a pickle, and unpickling it runs whatever
the sender chose, so only authenticated peers may be workers or clients. The local cluster uses
:meth:`distributed.security.Security.temporary` (a key and self-signed certificate made in
memory for this run, handed to the worker processes through their start-up pipe, never written to
disk): its scheduler and workers listen on 127.0.0.1 with mutual TLS, so another local user (or
a process of the same user without the key) can neither submit tasks nor join as a worker. Each
result is then checked with ``validate`` (type and schema) before ``on_result`` sees it; a
result that fails is reported as that task's error, the others go on.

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

__all__ = ["run_tasks", "TaskError", "InsecureSchedulerError", "add_security_arguments", "security_from_args",
           "local_cluster", "check_scheduler"]


class TaskError(Exception):
    """A task raised: ``text`` is ``"<ExceptionType>: <message>"`` (from the worker)."""


class InsecureSchedulerError(ValueError):
    """A scheduler address or credentials that would let unauthenticated peers exchange pickles."""


def add_security_arguments(parser) -> None:
    """``--tls-ca``, ``--tls-cert``, ``--tls-key`` (a ``tls://`` scheduler) and ``--insecure`` (allow ``tcp://``)."""
    parser.add_argument("--tls-ca", default=None, metavar="CA.pem",
                        help="CA certificate that signed the scheduler's and workers' certificates (tls:// scheduler)")
    parser.add_argument("--tls-cert", default=None, metavar="CERT.pem", help="this client's certificate (tls:// scheduler)")
    parser.add_argument("--tls-key", default=None, metavar="KEY.pem",
                        help="this client's private key (default: appended to --tls-cert)")
    parser.add_argument("--insecure", action="store_true",
                        help="allow a plain tcp:// scheduler: anyone who can reach it can run code in this process "
                             "(docs/RELIABILITY.md)")


def security_from_args(args):
    """A :class:`distributed.security.Security` from ``--tls-*`` (None when none is given)."""
    ca, cert, key = getattr(args, "tls_ca", None), getattr(args, "tls_cert", None), getattr(args, "tls_key", None)
    if not (ca or cert or key):
        return None
    if not (ca and cert):
        raise InsecureSchedulerError("--tls-ca and --tls-cert are both needed (--tls-key too unless the key is in the "
                                     "certificate file)")
    from distributed.security import Security

    return Security(tls_ca_file=ca, tls_client_cert=cert, tls_client_key=key, require_encryption=True)


def check_scheduler(scheduler: str, security, insecure: bool) -> None:
    """Refuse a scheduler that is not ``tls://`` with credentials, unless ``insecure`` allows ``tcp://``."""
    scheme = scheduler.split("://", 1)[0].lower() if "://" in scheduler else "tcp"
    if scheme == "tls":
        if security is None:
            raise InsecureSchedulerError(f"scheduler {scheduler}: tls:// needs --tls-ca and --tls-cert (and --tls-key)")
        return
    if scheme == "tcp":
        if not insecure:
            raise InsecureSchedulerError(
                f"scheduler {scheduler} is plain TCP: any host that reaches it can submit tasks or return a result "
                "whose unpickling runs code here. Use tls:// with --tls-ca/--tls-cert/--tls-key, or pass --insecure "
                "on a network you trust")
        return
    raise InsecureSchedulerError(f"scheduler {scheduler}: only tls:// (or tcp:// with --insecure) is supported")


def local_cluster(n_workers: int):
    """``(cluster, security)``: a LocalCluster of ``n_workers`` single-threaded processes on 127.0.0.1
    with mutual TLS from :meth:`Security.temporary` (module docstring), no memory limit, no
    dashboard, and no HTTP routes (the scheduler's and workers' plain-HTTP servers, which
    distributed starts anyway, answer 404 instead of the task, worker and metric pages)."""
    import dask
    from distributed import LocalCluster
    from distributed.security import Security

    try:
        security = Security.temporary()
    except ImportError:
        raise InsecureSchedulerError("the local Dask cluster runs over TLS and needs the `cryptography` package for its "
                                     "temporary credentials (pip install -r requirements.txt); or run with --jobs 0"
                                     ) from None
    with dask.config.set({"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}):
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, memory_limit=0, silence_logs=logging.ERROR,
                               security=security, protocol="tls://")
    return cluster, security


def _call(fn: Callable[[Any], Any], item: Any, blas_threads: int) -> Any:
    # one of several worker processes: the compiled propagator gets blas_threads threads too
    limit_threads(blas_threads, blas_threads)
    return fn(item)


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def run_tasks(fn: Callable[[Any], Any], items: Sequence[Any], on_result: Callable[[int, Any, Any, str | None], None],
              *, jobs: int = 0, scheduler: str | None = None, blas_threads: int = DEFAULT_BLAS_THREADS,
              keys: Sequence[str] | None = None, validate: Callable[[Any, Any], str | None] | None = None,
              security=None, insecure: bool = False) -> None:
    """Run ``fn(item)`` for every item; call ``on_result(index, item, result, error)`` as each ends.

    Parameters
    ----------
    fn : a module-level function (pickled to the workers by reference)
    items : the task arguments (picklable), submitted in this order (earlier first)
    on_result : called in this process; ``error`` is None on success, else the exception text
        (then ``result`` is None); a task that raised does not stop the others
    jobs : 0 = serial in this process; N >= 1 = local cluster of N single-threaded processes
    scheduler : address of a running Dask scheduler (``tls://HOST:PORT``; ``tcp://`` only with
        ``insecure``); overrides ``jobs``
    blas_threads : BLAS/OpenMP threads of each worker (and of the serial run)
    keys : Dask task keys (unique per item; default ``task-<index>``)
    validate : ``validate(item, result) -> None | reason``: a result with a reason is handed to
        ``on_result`` as the error ``"invalid result: <reason>"`` (result None); a validator that
        raises counts as a reason too
    security : :class:`distributed.security.Security` for ``scheduler`` (:func:`security_from_args`)
    insecure : allow a plain ``tcp://`` scheduler (:func:`check_scheduler`)
    """
    def deliver(i, item, res):
        why = None
        if validate is not None:
            try:
                why = validate(item, res)
            except Exception as exc:  # noqa: BLE001 - a malformed result must not end the study
                why = f"{type(exc).__name__}: {str(exc)[:200]}"
        if why is not None:
            on_result(i, item, None, f"invalid result: {why}")
        else:
            on_result(i, item, res, None)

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
            deliver(i, item, res)
        return
    if scheduler is not None:
        check_scheduler(scheduler, security, insecure)

    from distributed import Client, as_completed

    keys = list(keys) if keys is not None else [f"task-{i}" for i in range(len(items))]
    if len(set(keys)) != len(items):
        raise ValueError("keys must be unique, one per item")
    cluster = None
    if scheduler is None:
        cluster, security = local_cluster(min(jobs, len(items)))
    client = Client(cluster if cluster is not None else scheduler, security=security)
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
                deliver(i, items[i], res)
            fut.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        sys.stderr.flush()
