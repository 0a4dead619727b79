"""The random streams of one seeded run: one parent ``SeedSequence``, spawned once into named,
statistically independent generators.

Every seeded run (an offline experiment, a study run, a scenario build) draws from
:func:`run_streams`: ``numpy.random.SeedSequence(seed)`` is spawned **once** into
``len(STREAMS)`` children and child ``i`` feeds the generator named ``STREAMS[i]``:

=============  ======================================================================
name           what draws from it
=============  ======================================================================
``schedule``   random observation times of a scenario (butterfly: one per pass)
``noise``      the measurement noise of a scenario's observations
``filter``     the filter (sampling, MCMC, clustering): the stream a snapshot saves
``metrics``    posterior draws of the Monte Carlo entropy and truth HPD
``snapshots``  particle draws of an experiment's snapshots
=============  ======================================================================

Before this module the scenario spawned ``SeedSequence(seed).spawn(2)`` and the experiment
``SeedSequence(seed).spawn(3)`` of the same parent, so the experiment's filter stream was the
scenario's schedule stream and its metrics stream the measurement noise.  Now the children are
distinct by construction (spawn keys ``(0,) .. (4,)`` of one parent).  ``schedule`` and
``noise`` kept their old positions (children 0 and 1), so a scenario's observations are those
of earlier versions; the filter, metrics and snapshot draws of every seeded experiment changed.

Child ``i`` depends only on ``seed`` and ``i`` (not on how many children are spawned), so a new
stream must be **appended** to :data:`STREAMS`: the existing ones keep their numbers.
"""
from __future__ import annotations

import numpy as np

__all__ = ["STREAMS", "run_streams", "stream_seed_sequences"]

#: Names of the streams, in spawn order (append only: the position is the spawn key).
STREAMS = ("schedule", "noise", "filter", "metrics", "snapshots",
           # the multi-object scenario and its tracker (scenarios/multi.py, analysis/multi_experiment.py)
           "detections", "clutter", "shuffle", "tracker", "reference")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or int(seed) < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    return int(seed)


def stream_seed_sequences(seed: int) -> dict[str, np.random.SeedSequence]:
    """``{name: SeedSequence}``: the children of ``SeedSequence(seed)``, spawned once, by name."""
    children = np.random.SeedSequence(_check_seed(seed)).spawn(len(STREAMS))
    return dict(zip(STREAMS, children, strict=True))


def run_streams(seed: int) -> dict[str, np.random.Generator]:
    """``{name: numpy.random.Generator}`` for every name of :data:`STREAMS` (PCG64, numpy's
    default bit generator), all from the one parent ``SeedSequence(seed)``.

    Parameters
    ----------
    seed : non-negative int, the run's seed

    Returns
    -------
    dict mapping each stream name to a fresh generator (independent of the others)
    """
    return {name: np.random.default_rng(ss) for name, ss in stream_seed_sequences(seed).items()}
