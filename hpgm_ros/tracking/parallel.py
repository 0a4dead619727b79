"""Per-track work of one batch computed elsewhere, committed here: the catalog's parallel seam.

Within one batch every track's prediction (before the association) and every track's update
(after it) depend only on that track: its filter, its estimate and its generators.  An
*executor* (``map(fn, items) -> results`` in the order of ``items``; :class:`SerialExecutor`, or
the Dask one of :mod:`hpgm_ros.commands.catalog_dask`) computes them with the module-level pure
functions :func:`~hpgm_ros.tracking.tracks.compute_prediction` and
:func:`~hpgm_ros.tracking.tracks.compute_update` on copies (pickled to a worker);
each result is then *primed* on its :class:`~hpgm_ros.tracking.tracks.SessionTrack`, and the
manager's loop runs exactly as in a serial run: when the session asks its filter for the update
it was primed with (same estimate object, observation, generator state and no bounds) it gets
the computed one and its generator is set to the state after it; anything else (the monitor
widened the prior, a duplicate, a refusal, an item the executor answered :data:`NOT_COMPUTED`)
is computed on the spot.  So results are identical
to the serial run (same functions, same inputs; on workers of another CPU type the last bits of
floating point may differ), and the process that owns the catalog stays the single writer of
its state, files and topics: a worker returns values and writes nothing.

Shipping the filter and the estimate with every item costs more than a Gaussian-mode update and
leaves the worker's caches cold; :class:`hpgm_ros.tracking.resident.ResidentExecutor` (the Dask
executor's base) keeps each track's filter and estimates on one worker instead, so only the
observation goes out and a small summary comes back (docs/CATALOG.md, "The catalog on Dask").

Pure numpy (no Dask here).
"""
from __future__ import annotations

from typing import Any, Callable, Protocol, Sequence

import numpy as np

__all__ = ["Executor", "SerialExecutor", "generator_at", "NOT_COMPUTED"]

#: what an executor may return for an item it did not compute (every worker lost, the executor
#: allowed to fall back): the item is not primed and the committing loop computes it in place
NOT_COMPUTED = None


class Executor(Protocol):
    """Computes ``fn(item)`` for every item; returns the results in the order of ``items``."""

    workers: int

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list: ...


class SerialExecutor:
    """In this process, in order (the reference of every parallel run)."""

    workers = 1

    def map(self, fn, items):
        return [fn(x) for x in items]


def generator_at(state: dict) -> np.random.Generator:
    """A generator of the bit generator type and state ``state`` (``bit_generator.state``)."""
    bg = getattr(np.random, state["bit_generator"])()
    bg.state = state
    return np.random.Generator(bg)
