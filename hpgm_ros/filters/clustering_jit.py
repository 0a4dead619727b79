"""Compiled (numba) kernels of the clustering's large-ensemble path: one pass over the (N, d) rows each.

:func:`hpgm_ros.filters.clustering.cluster_particles` with ``fit_points`` set (the filter's
large-ensemble shortcut, above ``FilterConfig.large_n_threshold`` particles) spends its time at
10^5 particles outside k-means: finding the duplicate rows (a sort of 64-bit row hashes), the
weighted mean and variance for the scaling, the scaled copy of every row, the nearest-centre
assignment of every row (``KMeans.predict``) and the per-cluster moments (a sort by label and
one gather per cluster).  These kernels do each of those in one or two passes over the rows,
with no temporary (N, d) arrays:

* :func:`unique_first` -- the distinct rows in order of first occurrence and the inverse map
  (an open-addressing hash table on the rows' float bits, -0.0 folded to +0.0; equality is
  checked on every bit, so the result is exact: no collision can merge two rows);
* :func:`weighted_mean_var` -- weighted mean and ML variance per coordinate (two passes);
* :func:`nearest_centre` -- label of the nearest centre of every row, the row scaled on the fly
  as ``(x - center) / scales`` (the same two operations, so the same bits, as the numpy path's
  scaled copy); ties go to the lower index, as ``argmin``;
* :func:`cluster_moments` -- per-cluster weight sums and reliability-weights unbiased means and
  covariances (two passes: means, then centred products), symmetric by construction.

They agree with the numpy path to rounding (sums in another order), not to the bit, which is
why only the large-ensemble path, itself not bit-identical to the full fit, uses them; at or
below the threshold nothing changes.  numba is optional (:func:`available`): without it the
numpy path runs.  Compiled on first use and cached on disk (``cache=True``, like
:mod:`hpgm_ros.astro.dynamics_jit`, whose notes on the cache's trust apply);
:func:`warm_up` compiles or loads them (``python -m hpgm_ros warmup``, and a
:class:`~hpgm_ros.filters.hpgm.Filter` with the shortcut on, when built).
"""
from __future__ import annotations

import numpy as np

from hpgm_ros.astro import dynamics_jit as _dynamics_jit

__all__ = ["available", "warm_up", "unique_first", "weighted_mean_var", "nearest_centre", "cluster_moments"]

# numba's decorator, its on-disk cache switch (HPGM_NUMBA_CACHE) and its presence: the propagator's,
# so both compiled modules follow one configuration
_CACHE = _dynamics_jit.CACHE
_HAVE_NUMBA = _dynamics_jit.available()
_njit = _dynamics_jit.njit

#: odd 64-bit multipliers of the row hash (splitmix / murmur finalisers)
_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0xD6E8FEB86659FD93,
                 0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53, 0x94D049BB133111EB, 0xBF58476D1CE4E5B9],
                dtype=np.uint64)


def available() -> bool:
    """True when numba imports (the kernels run compiled)."""
    return _HAVE_NUMBA


@_njit
def _unique_first(v, mix):
    n, d = v.shape
    size = 1
    while size < 2 * n:
        size *= 2
    mask = np.uint64(size - 1)
    table = np.full(size, -1, dtype=np.int64)     # row index of the first occurrence, -1 empty
    inv = np.empty(n, dtype=np.int64)
    rep = np.empty(n, dtype=np.int64)
    n_u = 0
    for i in range(n):
        h = np.uint64(0)
        for k in range(d):
            h = (h << np.uint64(23)) | (h >> np.uint64(41))
            h ^= v[i, k] * mix[k]
        h ^= h >> np.uint64(31)
        h *= mix[d % mix.size]
        h ^= h >> np.uint64(29)
        s = h & mask
        while True:
            j = table[s]
            if j < 0:
                table[s] = i
                inv[i] = n_u
                rep[n_u] = i
                n_u += 1
                break
            same = True
            for k in range(d):
                if v[j, k] != v[i, k]:
                    same = False
                    break
            if same:
                inv[i] = inv[j]
                break
            s = (s + np.uint64(1)) & mask
    return inv, rep[:n_u].copy()


def unique_first(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distinct rows of a finite float array (N, d), in order of first occurrence.

    Returns ``(uniq (U, d), inverse (N,), first (U,))``: ``uniq = x[first]`` (with -0.0 as +0.0,
    so rows differing only in the sign of a zero are one row, as in ``np.unique``), ``first`` the
    index of each distinct row's first occurrence (increasing), ``uniq[inverse] == x``.
    Exact: rows are compared on every bit (the hash only places them), O(N).
    """
    xf = np.ascontiguousarray(x, dtype=float) + 0.0      # -0.0 -> +0.0: equal values, equal bits
    inv, first = _unique_first(xf.view(np.uint64), _MIX)
    return xf[first], inv.astype(np.intp, copy=False), first.astype(np.intp, copy=False)


@_njit
def _weighted_mean_var(x, w):
    n, d = x.shape
    ws = 0.0
    for i in range(n):
        ws += w[i]
    m = np.zeros(d)
    for i in range(n):
        wi = w[i] / ws
        for k in range(d):
            m[k] += wi * x[i, k]
    var = np.zeros(d)
    for i in range(n):
        wi = w[i] / ws
        for k in range(d):
            dx = x[i, k] - m[k]
            var[k] += wi * dx * dx
    return m, var


def weighted_mean_var(x: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (d,) and ML variance (d,) of rows ``x`` (N, d) with weights ``w`` (N,) >= 0
    summing to a positive value (``scale_factors``' ``wn @ x`` and ``wn @ (x - m)**2``)."""
    return _weighted_mean_var(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(w, dtype=float))


@_njit
def _nearest_centre(x, center, scales, centres):
    n, d = x.shape
    K = centres.shape[0]
    lab = np.empty(n, dtype=np.int64)
    z = np.empty(d)
    for i in range(n):
        for k in range(d):
            z[k] = (x[i, k] - center[k]) / scales[k]
        best = 0
        dbest = np.inf
        for c in range(K):
            s = 0.0
            for k in range(d):
                t = z[k] - centres[c, k]
                s += t * t
            if s < dbest:
                dbest = s
                best = c
        lab[i] = best
    return lab


def nearest_centre(x: np.ndarray, center: np.ndarray, scales: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Index of the nearest of ``centres`` (K, d) to every row of ``(x - center) / scales`` (N,)
    (squared Euclidean distance, ties to the lower index): ``KMeans.predict`` of the scaled rows."""
    return _nearest_centre(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(center, dtype=float),
                           np.ascontiguousarray(scales, dtype=float),
                           np.ascontiguousarray(centres, dtype=float)).astype(np.intp, copy=False)


@_njit
def _cluster_moments(x, w, w2, lab, K):
    n, d = x.shape
    wsum = np.zeros(K)
    w2sum = np.zeros(K)
    for i in range(n):
        wsum[lab[i]] += w[i]
        w2sum[lab[i]] += w2[i]
    means = np.zeros((K, d))
    for i in range(n):
        c = lab[i]
        wi = w[i] / wsum[c]
        for k in range(d):
            means[c, k] += wi * x[i, k]
    covs = np.zeros((K, d, d))
    dx = np.empty(d)
    for i in range(n):
        c = lab[i]
        wi = w[i] / wsum[c]
        for k in range(d):
            dx[k] = x[i, k] - means[c, k]
        for a in range(d):
            wa = wi * dx[a]
            for b in range(a, d):
                covs[c, a, b] += wa * dx[b]
    for c in range(K):
        denom = 1.0 - w2sum[c] / (wsum[c] * wsum[c])
        for a in range(d):
            for b in range(a, d):
                v = covs[c, a, b] / denom
                covs[c, a, b] = v
                covs[c, b, a] = v
    return wsum, w2sum, means, covs


def cluster_moments(x: np.ndarray, w: np.ndarray, w2: np.ndarray, labels: np.ndarray,
                    K: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-cluster ``(wsum (K,), w2sum (K,), means (K, d), covs (K, d, d))`` of rows ``x`` (N, d)
    with weights ``w`` (N,) (zero allowed: no contribution), their squared weights summed per
    row ``w2`` (N,) and ``labels`` (N,) in 0..K-1, every cluster with positive weight:
    ``means = sum w x / wsum``, ``covs = sum w (x - m)(x - m)^T / (wsum - w2sum / wsum)``
    (the reliability-weights unbiased estimator of ``cluster_particles``)."""
    return _cluster_moments(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(w, dtype=float),
                            np.ascontiguousarray(w2, dtype=float), np.ascontiguousarray(labels, dtype=np.int64),
                            int(K))


_warm = False


def warm_up() -> dict:
    """Compile the kernels, or load them from numba's cache (once per process).

    Returns ``{"seconds", "compiled"}``; ``compiled`` None without numba or when already warm.
    """
    global _warm
    if _warm or not _HAVE_NUMBA:
        return {"seconds": 0.0, "compiled": None}
    import time

    kernels = (_unique_first, _weighted_mean_var, _nearest_centre, _cluster_moments)
    misses = sum(sum(k.stats.cache_misses.values()) for k in kernels)
    w0 = time.perf_counter()
    x = np.array([[1.0, 2.0], [1.0, 2.0], [3.0, -0.0], [4.0, 1.0]])
    w = np.ones(4)
    unique_first(x)
    m, var = weighted_mean_var(x, w)
    nearest_centre(x, m, np.sqrt(var), np.array([[0.0, 0.0], [1.0, -1.0]]))
    cluster_moments(x, w, w, np.where(np.arange(4) < 2, 0, 1), 2)
    _warm = True
    compiled = sum(sum(k.stats.cache_misses.values()) for k in kernels) > misses or not _CACHE
    return {"seconds": time.perf_counter() - w0, "compiled": bool(compiled)}
