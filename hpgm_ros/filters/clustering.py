"""The clustering step C of both PGM filters: particles -> Gaussian mixture (paper section 3).

"Similarities between the PGM filters": the propagated particle ensemble is partitioned by
k-means++ into M clusters, and each cluster's weight, mean and covariance define one component
of the prior mixture (Eq. 6); PGM-II clusters each MCMC ensemble A_i the same way (Eq. 15).
The authors' KF-PGM code uses 6 k-means++ clusters on separately scaled positions and
velocities and reduces the count until every cluster has enough points (``docs/REFERENCES.md``,
"KF-PGM baseline").  :func:`cluster_particles` does that with scikit-learn's ``KMeans``.

Inputs are ECI particles ``(N, 6)`` in km and km/s (``docs/ARCHITECTURE.md``), but any
dimension works with ``scaling="diagonal"``/``"none"`` or explicit ``blocks``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
from sklearn.cluster import KMeans

from . import clustering_jit
from .mixture import GaussianMixture, regularize_covariance

__all__ = ["ClusterResult", "cluster_particles", "scale_factors", "unique_rows", "POSITION_VELOCITY_BLOCKS"]

#: Default blocks of a 6-D state for ``scaling="block"``: ECI position (km), velocity (km/s).
POSITION_VELOCITY_BLOCKS: tuple[tuple[int, ...], ...] = ((0, 1, 2), (3, 4, 5))

_SCALINGS = ("block", "diagonal", "none")

#: odd 64-bit constants of the row hash of :func:`unique_rows` (splitmix / murmur finalisers)
_HASH_MIX = np.array([0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0xD6E8FEB86659FD93,
                      0xFF51AFD7ED558CCD, 0xC4CEB9FE1A85EC53, 0x94D049BB133111EB, 0xBF58476D1CE4E5B9],
                     dtype=np.uint64)


def unique_rows(x: np.ndarray, lexicographic: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(x, axis=0, return_inverse=True)`` for a finite float array (N, d), faster.

    Returns the distinct rows in the same lexicographic order (column 0 first, compared as
    floats) and the same inverse (N,), so callers get exactly what ``np.unique`` gives them
    (rows differing only in the sign of a zero are one row, as there; its zero is +0.0).

    How: ``np.unique(axis=0)`` sorts the rows as a structured dtype with a generic comparison
    (~0.16 s for 10^5 x 6).  Here every row is hashed to 64 bits (its float bits, -0.0 folded to
    +0.0, mixed per column) and the hashes are sorted (a SIMD quicksort); rows sharing a hash
    are checked to be equal (a collision, never seen, falls back to ``np.unique``); the distinct
    rows are then put in lexicographic order by sorting column 0 and ordering the rare runs of
    equal column-0 values by the other columns (``np.lexsort``).  ~5-10x faster at 10^5 rows.

    ``lexicographic=False`` skips that last ordering: the same distinct rows and a consistent
    inverse, in an arbitrary (hash) order that is a deterministic function of ``x``.
    """
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2 or x.shape[1] == 0 or x.shape[1] > _HASH_MIX.size \
            or not np.all(np.isfinite(x)):
        uniq, inverse = np.unique(x, axis=0, return_inverse=True)
        return uniq, inverse.reshape(-1)
    n, d = x.shape
    xf = np.ascontiguousarray(x) + 0.0                      # -0.0 -> +0.0: equal values, equal bits
    v = xf.view(np.uint64)
    h = v[:, 0] * _HASH_MIX[0]                             # uint64 arithmetic wraps (mod 2^64)
    for k in range(1, d):
        h = (h << np.uint64(23)) | (h >> np.uint64(41))
        h ^= v[:, k] * _HASH_MIX[k]
    h ^= h >> np.uint64(31)
    order = np.argsort(h)
    hs = h[order]
    new = np.empty(n, dtype=bool)
    new[0] = True
    np.not_equal(hs[1:], hs[:-1], out=new[1:])
    dup = np.flatnonzero(~new)                             # rows whose hash equals the previous row's
    if dup.size and not np.array_equal(v[order[dup]], v[order[dup - 1]]):  # a collision: the slow way
        uniq, inverse = np.unique(x, axis=0, return_inverse=True)
        return uniq, inverse.reshape(-1)
    inv = np.empty(n, dtype=np.intp)
    inv[order] = np.cumsum(new) - 1                        # row -> its distinct row (hash order)
    rep = order[new]                                       # one row index per distinct row
    if not lexicographic:
        return xf[rep], inv
    c0 = xf[rep, 0]
    perm = np.argsort(c0)                                  # lexicographic order: column 0 first ...
    c0 = c0[perm]
    tie = c0[1:] == c0[:-1]
    if d > 1 and tie.any():                                # ... then distinct rows with equal column 0
        in_run = np.zeros(perm.size, dtype=bool)
        in_run[1:] |= tie
        in_run[:-1] |= tie
        idx = np.flatnonzero(in_run)
        start = np.ones(idx.size, dtype=bool)
        start[1:] = ~tie[idx[1:] - 1]
        sub = xf[rep[perm[idx]]]
        keys = tuple(sub[:, k] for k in range(d - 1, 0, -1)) + (np.cumsum(start),)
        perm[idx] = perm[idx][np.lexsort(keys)]
    rank = np.empty(perm.size, dtype=np.intp)
    rank[perm] = np.arange(perm.size)
    return xf[rep[perm]], rank[inv]


@dataclass(frozen=True, eq=False)
class ClusterResult:
    """Outcome of :func:`cluster_particles`.

    Attributes
    ----------
    mixture : GaussianMixture
        Components ordered by decreasing weight: weights = weighted cluster fractions, means =
        weighted cluster means, covariances = weighted (reliability-weights unbiased) cluster
        covariances, regularised relative to each axis only where numerically singular.
    labels : (N,) int array
        Component index of every input particle (duplicates share a label).
    n_components : int
        Number of components K actually used (<= the requested ``n_components``).
    n_distinct : (K,) int array
        Distinct positive-weight points in each cluster (each >= ``max(min_points, d + 1)``
        unless K = 1).
    scales : (d,) array
        Divisor applied to each coordinate before k-means (units of that coordinate).
    reg_eps : (K,) array
        Relative jitter added to each cluster's correlation matrix (0 = untouched).
    tried : tuple of int
        Component counts for which k-means was run, in order.
    """

    mixture: GaussianMixture
    labels: np.ndarray
    n_components: int
    n_distinct: np.ndarray
    scales: np.ndarray
    reg_eps: np.ndarray
    tried: tuple[int, ...]


def _check_blocks(blocks: Sequence[Sequence[int]], d: int) -> tuple[tuple[int, ...], ...]:
    try:
        out = tuple(tuple(int(i) for i in b) for b in blocks)
    except TypeError:
        raise ValueError(f"blocks must be a sequence of index sequences, got {blocks!r}") from None
    flat = sorted(i for b in out for i in b)
    if any(len(b) == 0 for b in out) or flat != list(range(d)):
        raise ValueError(f"blocks must partition the coordinates 0..{d - 1}, got {blocks!r}")
    return out


def scale_factors(
    x: np.ndarray,
    w: np.ndarray,
    scaling: str = "block",
    blocks: Sequence[Sequence[int]] | None = None,
) -> np.ndarray:
    """Per-coordinate divisors used to make coordinates comparable before k-means.

    Parameters
    ----------
    x : (N, d) array
        Points (ECI km, km/s for the filter).
    w : (N,) array
        Non-negative weights summing to a positive value.
    scaling : {"block", "diagonal", "none"}
        "block": every coordinate of a block is divided by the block's RMS spread about the
        weighted mean, ``sqrt(mean_{j in block} Var_w[x_j])`` (positions by one factor,
        velocities by another, like the authors' code); "diagonal": each coordinate by its
        own weighted standard deviation; "none": ones.
    blocks : sequence of index sequences, optional
        Partition of the coordinates for "block"; default position/velocity for d = 6.

    Returns
    -------
    (d,) array
        Positive factors (a zero spread gives 1, i.e. that block/coordinate is left as is).
    """
    if scaling not in _SCALINGS:
        raise ValueError(f"scaling must be one of {_SCALINGS}, got {scaling!r}")
    d = x.shape[1]
    if scaling == "none":
        return np.ones(d)
    wn = w / np.sum(w)
    m = wn @ x
    var = wn @ (x - m) ** 2                                    # (d,) weighted ML variances
    return _scales_from_var(var, scaling, blocks)


def _scales_from_var(var: np.ndarray, scaling: str, blocks: Sequence[Sequence[int]] | None) -> np.ndarray:
    """:func:`scale_factors` from the weighted ML variances ``var`` (d,) ("block" or "diagonal")."""
    d = var.size
    if scaling == "diagonal":
        s = np.sqrt(var)
    else:
        if blocks is None:
            if d != 6:
                raise ValueError(
                    f"scaling='block' needs `blocks` for d = {d} (default blocks are the "
                    "6-D position/velocity split); or use scaling='diagonal'")
            blocks = POSITION_VELOCITY_BLOCKS
        s = np.empty(d)
        for b in _check_blocks(blocks, d):
            idx = list(b)
            s[idx] = np.sqrt(np.mean(var[idx]))
    return np.where(s > 0.0, s, 1.0)


def cluster_particles(
    particles: np.ndarray,
    rng: np.random.Generator,
    *,
    weights: np.ndarray | None = None,
    n_components: int = 6,
    min_points: int = 20,
    scaling: str = "block",
    blocks: Sequence[Sequence[int]] | None = None,
    reg_rel_eps: float = 1e-10,
    n_init: int = 1,
    max_iter: int = 300,
    tol: float = 1e-4,
    fit_points: int | None = None,
) -> ClusterResult:
    """Cluster particles with k-means++ and fit one Gaussian per cluster (clustering C).

    Parameters
    ----------
    particles : (N, d) array
        Particles; for the filter ECI ``[x, y, z, vx, vy, vz]`` in km and km/s.
    rng : numpy.random.Generator
        One integer is drawn from it as ``KMeans(random_state=...)``, so the same generator
        state gives the same result and the generator always advances by exactly one draw.
    weights : (N,) array, optional
        Non-negative particle weights (importance/reliability weights, need not be
        normalised); default equal.  Zero-weight particles do not shape the clusters or count
        as points; they still get a label (nearest centre).
    n_components : int
        Starting number of clusters (6, the authors' choice).
    min_points : int
        Minimum number of *distinct* positive-weight points per cluster.  A full 6-D
        covariance needs at least d + 1 = 7 points in general position just to be non-singular
        (the authors' code reduces until every cluster has more than 6); its sampling error
        is of relative size ~sqrt(2 / n), so the default 20 (about 30 % error per variance) is
        the smallest count giving a usable estimate.  The rule uses ``max(min_points, d + 1)``.
    scaling : {"block", "diagonal", "none"}
        How coordinates are made comparable before k-means (see :func:`scale_factors`).
    blocks : sequence of index sequences, optional
        Coordinate blocks for ``scaling="block"``; default ((0, 1, 2), (3, 4, 5)).
    reg_rel_eps : float
        First relative jitter of :func:`~hpgm_ros.filters.mixture.regularize_covariance`, used
        only for numerically singular cluster covariances.
    n_init, max_iter, tol : int, int, float
        Passed to ``sklearn.cluster.KMeans`` (``init="k-means++"``, ``algorithm="lloyd"``).
    fit_points : int, optional
        Large-ensemble shortcut (None, the default: off).  When there are more distinct
        positive-weight points than this, k-means is fitted to a uniform random subset of
        ``fit_points`` of them (without replacement, with their summed weights), and then every
        point is assigned to its nearest centre in one vectorised step (``KMeans.predict``);
        the count rule and the cluster moments use that assignment of *all* points, as without
        the shortcut.  The subset is drawn from a generator seeded by the one integer drawn
        from ``rng``, so ``rng`` still advances by exactly one draw.  Costs O(fit_points) per
        k-means iteration instead of O(N) (the filter turns it on above
        ``FilterConfig.large_n_threshold`` particles).

    Returns
    -------
    ClusterResult

    Notes
    -----
    *Component-count rule.*  Start at ``K = n_components``; run k-means++; if some cluster has
    fewer than ``max(min_points, d + 1)`` distinct points, set ``K -= 1`` and repeat.  Counts
    with ``K * max(min_points, d + 1) >`` (distinct points) are skipped without running k-means.
    ``K = 1`` is always accepted when at least d + 1 distinct points exist (even if fewer than
    ``min_points``: there is nothing left to reduce); with fewer, ``ValueError``.

    *Why not full Mahalanobis whitening.*  After an angles-only update the cloud is a pencil
    ~3 km (1.5 arcsec) wide and up to 1e6 km long.  Whitening by the overall covariance would
    give the thin directions the same weight as the long one, so k-means would cut across the
    3-km width (the directions in which the cloud is Gaussian and well described by one
    component) and produce half-Gaussian slivers, instead of splitting the long, non-Gaussian
    range direction where extra components are actually needed.  Scaling per block (or per
    axis) only removes the unit mismatch (km against km/s, which would otherwise make
    velocities irrelevant) and keeps the geometry within a block.

    *Duplicates.*  Resampling with replacement repeats rows.  KMeans on the expanded set warns
    and wastes work, so the distinct rows are clustered with their summed weights as
    ``sample_weight`` (``np.unique(axis=0, return_inverse, return_counts)``).  The k-means
    objective is then identical to that of the expanded set, and the cluster moments are
    computed with the expanded-set sums (``V1 = sum w``, ``V2 = sum w^2`` over all rows), so
    the mixture equals the one fitted to the expanded set.  Multiplicity does not count
    toward ``min_points``: distinct points do (they determine the covariance rank).

    *Covariances* use the reliability-weights unbiased estimator (``weighted_mean_cov``):
    ``sum w (x - m)(x - m)^T / (V1 - V2 / V1)``; for equal weights the usual ``1 / (n - 1)``.

    *Warnings.*  None are suppressed.  Clustering distinct rows and skipping ``K`` larger than
    the distinct-point budget avoids scikit-learn's "Number of distinct clusters found smaller
    than n_clusters" ``ConvergenceWarning``.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("rng must be a numpy.random.Generator")
    X = np.asarray(particles, dtype=float)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise ValueError(f"particles must have shape (N, d) with N >= 1, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise ValueError("particles contain non-finite values")
    N, d = X.shape
    if weights is None:
        w = np.ones(N)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (N,):
            raise ValueError(f"weights must have shape ({N},), got {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w < 0.0):
            raise ValueError("weights must be finite and non-negative")
        if not np.sum(w) > 0.0:
            raise ValueError("weights are all zero")
    if int(n_components) != n_components or n_components < 1:
        raise ValueError(f"n_components must be a positive integer, got {n_components}")
    if int(min_points) != min_points or min_points < 1:
        raise ValueError(f"min_points must be a positive integer, got {min_points}")
    if fit_points is not None and (int(fit_points) != fit_points or fit_points < 2):
        raise ValueError(f"fit_points must be an integer >= 2 or None, got {fit_points}")
    n_components, min_points = int(n_components), int(min_points)
    need = max(min_points, d + 1)

    # The large-ensemble path runs the compiled kernels where numba imports (clustering_jit: the
    # same quantities to rounding, one pass over the rows each); otherwise, and always without
    # the shortcut, the numpy path below (bit-identical to before the kernels existed).
    jit = fit_points is not None and clustering_jit.available()

    # Distinct rows with summed weights (Duplicates, see Notes); in lexicographic order unless the
    # large-ensemble shortcut is on (k-means then fits a random subset: any fixed order will do;
    # the kernel gives the order of first occurrence).
    if jit:
        uniq, inverse, _ = clustering_jit.unique_first(X)
    else:
        uniq, inverse = unique_rows(X, lexicographic=fit_points is None)
    uw = np.bincount(inverse, weights=w, minlength=uniq.shape[0])        # sum w per row
    uw2 = np.bincount(inverse, weights=w * w, minlength=uniq.shape[0])   # sum w^2 per row
    pos = uw > 0.0
    n_distinct_total = int(np.count_nonzero(pos))
    if n_distinct_total < d + 1:
        raise ValueError(
            f"{n_distinct_total} distinct positive-weight particles cannot define a full "
            f"{d}-D covariance (need >= {d + 1})")

    all_pos = n_distinct_total == uniq.shape[0]       # the usual case: no zero weights, no copies
    up, wp = (uniq, uw) if all_pos else (uniq[pos], uw[pos])
    if jit:
        center, var = clustering_jit.weighted_mean_var(up, wp)
        if scaling not in _SCALINGS:
            raise ValueError(f"scaling must be one of {_SCALINGS}, got {scaling!r}")
        scales = np.ones(d) if scaling == "none" else _scales_from_var(var, scaling, blocks)
    else:
        scales = scale_factors(up, wp, scaling, blocks)
        center = (wp / wp.sum()) @ up
    seed = int(rng.integers(0, 2**31 - 1))

    sub = None                                   # large-ensemble shortcut: fit on a subset
    if fit_points is not None and n_distinct_total > fit_points:
        sub = np.sort(np.random.default_rng(seed).choice(n_distinct_total, size=int(fit_points), replace=False))
    if jit:                                      # scaled rows only where k-means needs them
        Z = None
        Zfit = (up - center) / scales if sub is None else (up[sub] - center) / scales
    else:
        Z = (uniq - center) / scales                                    # (U, d) scaled
        Zp = Z if all_pos else Z[pos]
        Zfit = Zp if sub is None else Zp[sub]
    wfit = wp if sub is None else wp[sub]

    tried: list[int] = []
    lab_u = np.zeros(uniq.shape[0], dtype=np.intp)
    K = 1
    for K in range(n_components, 0, -1):
        if K == 1:
            lab_u = np.zeros(uniq.shape[0], dtype=np.intp)
            break
        if K * need > n_distinct_total:
            continue
        tried.append(K)
        km = KMeans(n_clusters=K, init="k-means++", n_init=n_init, max_iter=max_iter, tol=tol,
                    random_state=seed, algorithm="lloyd")
        km.fit(Zfit, sample_weight=wfit)
        if jit and sub is not None:              # every row to its nearest fitted centre
            lab_all = clustering_jit.nearest_centre(uniq, center, scales, km.cluster_centers_)
            counts = np.bincount(lab_all if all_pos else lab_all[pos], minlength=K)
            if np.all(counts >= need):
                lab_u = lab_all
                break
            continue
        if sub is None:
            lab_pos = km.labels_
        else:
            assert Z is not None
            lab_pos = km.predict(Zp)             # every point to its nearest fitted centre
        counts = np.bincount(lab_pos, minlength=K)
        if np.all(counts >= need):
            lab_u = np.empty(uniq.shape[0], dtype=np.intp)
            lab_u[pos] = lab_pos
            if not np.all(pos):
                if jit:
                    lab_u[~pos] = clustering_jit.nearest_centre(uniq[~pos], center, scales, km.cluster_centers_)
                else:
                    assert Z is not None  # the numpy path keeps the scaled copy
                    lab_u[~pos] = km.predict(Z[~pos])
            break

    # Cluster moments from expanded-set sums (identical to clustering every row).
    n_distinct = np.bincount(lab_u[pos], minlength=K)
    if jit:
        wsum, w2sum, means, covs = clustering_jit.cluster_moments(uniq, uw, uw2, lab_u, K)
    else:
        wsum = np.bincount(lab_u, weights=uw, minlength=K)
        w2sum = np.bincount(lab_u, weights=uw2, minlength=K)
        means = np.empty((K, d))
        covs = np.empty((K, d, d))
        # the positive-weight rows of each cluster in their original order (a stable sort by label:
        # the same rows, in the same order, as the mask ``(lab_u == k) & pos``)
        members = np.flatnonzero(pos)
        members = members[np.argsort(lab_u[members].astype(np.uint16 if K < 2**16 else np.intp), kind="stable")]
        bounds = np.concatenate([[0], np.cumsum(n_distinct)])
        for k in range(K):                     # loop over clusters, vectorised over particles
            sel = members[bounds[k]:bounds[k + 1]]
            xk, wk = uniq[sel], uw[sel] / wsum[k]
            means[k] = wk @ xk
            dx = xk - means[k]
            denom = 1.0 - w2sum[k] / wsum[k] ** 2
            S = (dx * wk[:, None]).T @ dx / denom
            covs[k] = 0.5 * (S + S.T)
    covs, reg_eps = regularize_covariance(covs, rel_eps=reg_rel_eps, return_eps=True)

    order = np.argsort(-wsum, kind="stable")                  # decreasing weight
    rank = np.empty(K, dtype=np.intp)
    rank[order] = np.arange(K)
    mixture = GaussianMixture.from_components(wsum[order], means[order], covs[order])
    return ClusterResult(
        mixture=mixture,
        labels=rank[lab_u][inverse],
        n_components=K,
        n_distinct=n_distinct[order],
        scales=scales,
        reg_eps=reg_eps[order],
        tried=tuple(tried),
    )
