"""The program's BLAS / OpenMP thread pools, set by the program itself (no environment variable
a user has to know about).

numpy and scipy call OpenBLAS, scikit-learn's KMeans runs OpenMP; by default each pool starts
one thread per core.  The filter's linear algebra is many small (6 x 6, N x 6) operations, for
which a second thread costs more in synchronisation than it gains, and every command that runs
several processes (``study``, ``reproduce``) wants one thread per process anyway.

Measured on the 2-core development machine (``docs/RESULTS.md``, "Thread pools"): the NRHO
first pass of ``python -m hpgm_ros bench filter`` at 10^4 particles took 2.9 s with the default
pools and 1.14 s with one thread; the re-measurement, alternating 1 and 2 threads
under the same load, is in ``docs/RESULTS.md``.  Hence :data:`DEFAULT_BLAS_THREADS` = 1.

Every entry point calls :func:`limit_threads` at start-up: the offline commands through their
``--blas-threads N`` option (``experiment``, ``bench``, ``reproduce``, ``study``, ``demo``), the
ROS nodes through the read-only ``blas_threads`` parameter that
:func:`hpgm_ros.nodes.common.declare_parameters` adds to every node.

The compiled propagator (``propagator: numba``, :mod:`hpgm_ros.astro.dynamics_jit`) has its own
threads: particles are independent there (no synchronisation inside a step), so a second
thread pays off where a BLAS thread does not.  :func:`limit_threads` sets them too
(``propagator_threads``, default :func:`default_propagator_threads`: the cores this process may
run on, at most :data:`MAX_DEFAULT_PROPAGATOR_THREADS` = 2; the commands' ``--propagator-threads
M``).  Its results do not depend on the thread count (bit for bit).  Processes that are one of
several workers (``study``'s Dask workers) pass their own count (one thread each).
"""
from __future__ import annotations

import importlib
import os

__all__ = ["DEFAULT_BLAS_THREADS", "THREAD_ENV_VARS", "limit_threads", "thread_pools", "propagator_threads",
           "add_blas_threads_argument", "MAX_DEFAULT_PROPAGATOR_THREADS", "default_propagator_threads"]

#: Threads per BLAS / OpenMP pool unless told otherwise (the fast setting, module docstring).
DEFAULT_BLAS_THREADS = 1

#: At most this many compiled-propagator threads unless told otherwise: the NRHO pass at 10^5
#: particles on the 2-core development machine (docs/BENCHMARKS.md, "Propagator backends") is
#: the measurement behind it; more cores are not measured, so not taken by default.
MAX_DEFAULT_PROPAGATOR_THREADS = 2


def default_propagator_threads() -> int:
    """Threads of the compiled propagator unless told otherwise: the CPUs this process may run on
    (its affinity mask), at most :data:`MAX_DEFAULT_PROPAGATOR_THREADS`."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):   # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_DEFAULT_PROPAGATOR_THREADS, cpus))


#: Variables read by OpenBLAS, MKL, OpenMP, numexpr, Accelerate when they load: set too, so a
#: library loaded later and every child process start with the same limit.
THREAD_ENV_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                   "VECLIB_MAXIMUM_THREADS")

#: Modules whose native thread pools the program uses: imported before the limit is applied,
#: because threadpoolctl limits only the libraries already loaded.
_POOL_MODULES = ("numpy", "scipy.linalg", "sklearn.cluster")

_limiter = None   # the threadpoolctl controller in force (kept alive for the process's life)


def limit_threads(n: int | None = None, propagator_threads: int | None = None) -> int:
    """Set every BLAS and OpenMP pool of this process (and of its future children) to ``n``
    threads (default :data:`DEFAULT_BLAS_THREADS`); returns ``n``.

    Sets :data:`THREAD_ENV_VARS` to ``n``, imports numpy, scipy.linalg and sklearn.cluster (so
    their OpenBLAS / OpenMP libraries are loaded) and applies ``threadpoolctl.threadpool_limits(n)``
    for the rest of the process.  The compiled propagator gets ``propagator_threads`` threads
    (default :func:`default_propagator_threads`; :func:`hpgm_ros.astro.dynamics.set_compiled_threads`).
    Calling it again replaces the limits.
    """
    global _limiter
    n = DEFAULT_BLAS_THREADS if n is None else n
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"blas threads must be an int >= 1, got {n!r}")
    from hpgm_ros.astro.dynamics import set_compiled_threads

    set_compiled_threads(default_propagator_threads() if propagator_threads is None else propagator_threads)
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(n)
    for name in _POOL_MODULES:
        try:
            importlib.import_module(name)
        except ImportError:   # pragma: no cover - scikit-learn is a requirement
            pass
    from threadpoolctl import threadpool_limits

    _limiter = threadpool_limits(limits=n)
    return n


def propagator_threads() -> int:
    """Threads of the compiled (numba) propagator in force (:func:`limit_threads`)."""
    from hpgm_ros.astro.dynamics import compiled_threads

    return compiled_threads()


def thread_pools() -> list[dict]:
    """``threadpoolctl.threadpool_info()``: one dict per loaded pool (``num_threads`` etc.)."""
    from threadpoolctl import threadpool_info

    return threadpool_info()


def add_blas_threads_argument(parser) -> None:
    """Register ``--blas-threads N`` on an argparse parser (default :data:`DEFAULT_BLAS_THREADS`)."""
    def _positive(text: str) -> int:
        v = int(text)
        if v < 1:
            import argparse
            raise argparse.ArgumentTypeError("must be >= 1")
        return v

    parser.add_argument("--blas-threads", type=_positive, default=DEFAULT_BLAS_THREADS, metavar="N",
                        help=f"threads of each BLAS/OpenMP pool (numpy, scipy, scikit-learn), set by the "
                             f"program at start-up (default {DEFAULT_BLAS_THREADS}: the fastest here, "
                             f"see docs/RESULTS.md)")
    parser.add_argument("--propagator-threads", type=_positive, default=None, metavar="M",
                        help="threads of the compiled propagator (propagator: numba), which splits the "
                             "particles into blocks (results identical for any M; default: the cores "
                             f"this process may use, at most {MAX_DEFAULT_PROPAGATOR_THREADS})")
