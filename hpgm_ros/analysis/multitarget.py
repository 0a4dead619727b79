"""Multi-target metrics: GOSPA over time, track swaps, false tracks, time to confirm.

**GOSPA** (generalised optimal sub-pattern assignment; Rahmathullah, Garcia-Fernandez and
Svensson, "Generalized optimal sub-pattern assignment metric", FUSION 2017) between the set of
estimated positions ``X`` (the confirmed tracks' means) and the true positions ``Y`` at one
epoch, with cut-off ``c`` (km), order ``p`` and ``alpha = 2``::

    d = ( min over assignments gamma of  sum_{(i,j) in gamma} d(x_i, y_j)^p
          + c^p / 2 (|X| + |Y| - 2 |gamma|) )^(1/p)

over partial assignments whose pairs are closer than ``c`` (a farther pair costs the same as
leaving both unassigned, ``c^p / 2 + c^p / 2``), with ``d`` the Euclidean distance of the ECI
positions (km).  It splits into ``localisation`` (the assigned pairs' ``d^p``), ``missed``
(``c^p / 2`` per unassigned truth) and ``false`` (``c^p / 2`` per unassigned estimate); the
three are reported in km^p, the distance in km.  Defaults here: ``c = 10000 km``, ``p = 2``
(a converged angles-only track of the scenarios is within a few thousand km; a track still
10^4-10^5 km off counts as one missed plus one false; the NRHO and the butterfly of
:mod:`hpgm_ros.scenarios.multi` are 7900-8300 km apart, so the GOSPA *match* of a poor track
can go to the wrong one of the pair: swaps are therefore counted from the observations).  Computed by
:func:`scipy.optimize.linear_sum_assignment` on ``min(d, c)^p``; test_multitarget checks it
against Stone Soup's ``GOSPAMetric`` and an exhaustive enumeration.

**Track swaps** (:func:`count_swaps`): a track swaps when the object it follows changes: over
the sequence of a track's labels (the hidden labels of the observations it took, false
detections skipped; or its GOSPA match per epoch, unmatched epochs skipped) every change from
one object to another counts one.  **False tracks** (:func:`track_purity`): a confirmed track most of whose
associated observations were false detections.  **Time to confirm**: per object, the time from
its first detection to the confirmation of the first track that is matched to it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["DEFAULT_GOSPA_C_KM", "DEFAULT_GOSPA_P", "GOSPAResult", "gospa", "count_swaps", "track_purity"]

DEFAULT_GOSPA_C_KM = 10000.0
DEFAULT_GOSPA_P = 2.0


@dataclass(frozen=True)
class GOSPAResult:
    """One GOSPA evaluation (alpha = 2).

    ``distance`` (km); ``localisation``, ``missed``, ``false`` (km^p; their sum is
    ``distance^p``); ``assignment``: per estimate the index of its truth, -1 if unassigned;
    ``c``, ``p``, ``alpha`` the parameters.
    """

    distance: float
    localisation: float
    missed: float
    false: float
    assignment: np.ndarray
    c: float
    p: float
    alpha: float = 2.0

    @property
    def n_missed(self) -> int:
        return int(round(self.missed / (self.c**self.p / 2.0)))

    @property
    def n_false(self) -> int:
        return int(round(self.false / (self.c**self.p / 2.0)))

    def as_dict(self) -> dict:
        return {"distance": self.distance, "localisation": self.localisation, "missed": self.missed,
                "false": self.false, "n_missed": self.n_missed, "n_false": self.n_false,
                "c": self.c, "p": self.p, "alpha": self.alpha}


def gospa(estimates, truths, c: float = DEFAULT_GOSPA_C_KM, p: float = DEFAULT_GOSPA_P) -> GOSPAResult:
    """GOSPA (alpha = 2) between estimated and true positions (module docstring).

    Parameters
    ----------
    estimates : (n, d) estimated positions (km), n >= 0.
    truths : (m, d) true positions (km), m >= 0.
    c : cut-off distance, km (> 0).
    p : order, 1 <= p < inf.
    """
    if not (math.isfinite(c) and c > 0.0):
        raise ValueError(f"c must be positive, got {c}")
    if not (math.isfinite(p) and p >= 1.0):
        raise ValueError(f"p must lie in [1, inf), got {p}")
    X = np.asarray(estimates, dtype=float)
    Y = np.asarray(truths, dtype=float)
    X = X.reshape(0, Y.shape[-1] if Y.ndim == 2 else 3) if X.size == 0 else X
    Y = Y.reshape(0, X.shape[-1]) if Y.size == 0 else Y
    if X.ndim != 2 or Y.ndim != 2 or X.shape[1] != Y.shape[1]:
        raise ValueError(f"estimates and truths must be (n, d) and (m, d), got {X.shape}, {Y.shape}")
    n, m = X.shape[0], Y.shape[0]
    half = c**p / 2.0
    assignment = np.full(n, -1, dtype=np.intp)
    loc = 0.0
    if n and m:
        D = np.linalg.norm(X[:, None, :] - Y[None, :, :], axis=-1)
        cost = np.minimum(D, c) ** p
        rows, cols = linear_sum_assignment(cost)
        for r, col in zip(rows, cols, strict=True):
            if D[r, col] < c:
                assignment[r] = col
                loc += float(D[r, col] ** p)
    n_pairs = int(np.count_nonzero(assignment >= 0))
    missed = half * (m - n_pairs)
    false = half * (n - n_pairs)
    return GOSPAResult(float((loc + missed + false) ** (1.0 / p)), loc, missed, false, assignment, float(c), float(p))


def count_swaps(matches) -> tuple[int, dict]:
    """Track swaps over time.

    Parameters
    ----------
    matches : sequence over epochs of ``{track_id: truth_label or None}``.

    Returns
    -------
    (total swaps, {track_id: swaps of that track}).
    """
    last: dict = {}
    per: dict = {}
    for epoch in matches:
        for tid, lab in epoch.items():
            if lab is None:
                continue
            if tid in last and last[tid] != lab:
                per[tid] = per.get(tid, 0) + 1
            last[tid] = lab
    return sum(per.values()), per


def track_purity(labels) -> tuple[str | None, float]:
    """Majority truth label of a track's associated observations and its fraction.

    ``labels``: the hidden labels (object name, None for a false detection) of the
    observations the track took.  Returns ``(label or None, fraction)``; ties go to the
    label seen first.  A track whose majority is None is a false track.
    """
    labels = list(labels)
    if not labels:
        return None, 0.0
    counts: dict = {}
    for lab in labels:
        counts[lab] = counts.get(lab, 0) + 1
    best = max(counts, key=lambda k: (counts[k], -labels.index(k)))
    return best, counts[best] / len(labels)
