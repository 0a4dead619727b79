"""Clustering C: k-means++ particles -> Gaussian mixture (recovery, count rule, duplicates)."""
import warnings

import numpy as np
import pytest
from sklearn.cluster import KMeans

from hpgm_ros.filters.clustering import cluster_particles, scale_factors, unique_rows
from hpgm_ros.filters.mixture import GaussianMixture, weighted_mean_cov

SIG_POS, SIG_VEL = 2000.0, 0.5          # km, km/s


def _blobs(rng, n=6000, weights=(0.2, 0.3, 0.5)):
    """Three well-separated 6-D blobs in ECI-like units (km, km/s) and their mixture."""
    means = np.array([[3.0e5, 1.0e5, -2.0e4, 0.5, -0.2, 0.1],
                      [3.5e5, 0.7e5, 1.0e4, -0.4, 0.3, 0.0],
                      [2.8e5, 1.4e5, 3.0e4, 0.1, 0.6, -0.5]])
    cov = np.diag([SIG_POS**2] * 3 + [SIG_VEL**2 / 25] * 3)   # velocity std 0.1 km/s
    gm = GaussianMixture(np.array(weights), means, np.stack([cov] * 3))
    x, lab = gm.sample(n, rng, return_labels=True)
    return gm, x, lab


def _sorted_by_first(mix):
    o = np.argsort(mix.means[:, 0])
    return mix.weights[o], mix.means[o], mix.covs[o]


def test_three_blobs_are_recovered():
    rng = np.random.default_rng(1)
    gm, x, lab = _blobs(rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error")                 # nothing suppressed, nothing emitted
        res = cluster_particles(x, np.random.default_rng(2), n_components=3)
    assert res.n_components == 3 and res.tried == (3,)
    n = len(x)
    # Labels: the partition is exactly the generating one (blobs ~50 sigma apart).
    for k in range(3):
        assert np.unique(res.labels[lab == k]).size == 1
    w, m, P = _sorted_by_first(res.mixture)
    tw, tm, tP = _sorted_by_first(gm)
    assert np.all(np.abs(w - tw) < 5 * np.sqrt(tw * (1 - tw) / n))          # binomial error
    nk = w * n
    assert np.all(np.abs(m - tm) < 5 * np.sqrt(np.diagonal(tP, axis1=1, axis2=2) / nk[:, None]))
    # Variances: relative standard error sqrt(2 / (n_k - 1)).
    rel = np.diagonal(P, axis1=1, axis2=2) / np.diagonal(tP, axis1=1, axis2=2) - 1.0
    assert np.all(np.abs(rel) < 5 * np.sqrt(2.0 / (nk[:, None] - 1)))
    assert np.all(res.reg_eps == 0.0)
    assert np.all(np.diff(res.mixture.weights) <= 0)                      # decreasing weight
    # Components are the moments of their labelled particles.
    for k in range(3):
        mk, Pk = weighted_mean_cov(x[res.labels == k])
        np.testing.assert_allclose(res.mixture.means[k], mk, rtol=1e-12)
        np.testing.assert_allclose(res.mixture.covs[k], Pk, rtol=1e-9, atol=1e-9 * np.abs(Pk).max())


def test_block_scaling_lets_velocity_separate_clusters():
    # Two groups that differ only in velocity (2 km/s apart, 0.1 km/s spread) while positions
    # spread over 1e5 km: unscaled k-means sees only positions.
    rng = np.random.default_rng(3)
    n = 2000
    pos = rng.uniform(-1e5, 1e5, (n, 3))
    truth = rng.integers(0, 2, n)
    vel = rng.normal(0.0, 0.1, (n, 3)) + np.where(truth[:, None] == 1, 1.0, -1.0) * [1, 0, 0]
    x = np.hstack([pos, vel])
    for scaling in ("block", "diagonal"):
        res = cluster_particles(x, np.random.default_rng(4), n_components=2, scaling=scaling)
        agree = np.mean(res.labels == truth)
        assert max(agree, 1 - agree) == 1.0, scaling
    res = cluster_particles(x, np.random.default_rng(4), n_components=2, scaling="none")
    agree = np.mean(res.labels == truth)
    assert max(agree, 1 - agree) < 0.6
    # Block factors: RMS of the block's weighted standard deviations.
    s = scale_factors(x, np.ones(n), "block")
    var = x.var(axis=0)
    np.testing.assert_allclose(s[:3], np.sqrt(var[:3].mean()), rtol=1e-12)
    np.testing.assert_allclose(s[3:], np.sqrt(var[3:].mean()), rtol=1e-12)
    np.testing.assert_allclose(scale_factors(x, np.ones(n), "diagonal"), np.sqrt(var), rtol=1e-12)
    with pytest.raises(ValueError, match="blocks"):
        scale_factors(x[:, :4], np.ones(n), "block")
    with pytest.raises(ValueError, match="partition"):
        scale_factors(x, np.ones(n), "block", blocks=[[0, 1, 2], [3, 4]])


def test_component_count_reduction_for_tiny_n():
    rng = np.random.default_rng(5)
    # Budget rule: 60 distinct points, need max(20, 7) = 20 each -> at most 3 clusters tried.
    x = rng.normal(size=(60, 6))
    res = cluster_particles(x, rng)
    assert res.tried and res.tried[0] == 3
    assert res.n_components == 1 or np.all(res.n_distinct >= 20)
    # k-means result rule: a 110-point blob plus a 10-point blob; 2 clusters are tried and
    # rejected (10 < 20), so one component remains.
    x = np.vstack([rng.normal(0, 1, (110, 6)), rng.normal(50, 1, (10, 6))])
    res = cluster_particles(x, rng, n_components=2)
    assert res.tried == (2,) and res.n_components == 1
    assert res.n_distinct.tolist() == [120]
    res = cluster_particles(x, rng, n_components=2, min_points=8)       # 10 >= max(8, 7)
    assert res.n_components == 2 and sorted(res.n_distinct.tolist()) == [10, 110]
    # Fewer than min_points but >= d + 1 distinct points: a single component.
    res = cluster_particles(rng.normal(size=(10, 6)), rng)
    assert res.n_components == 1 and res.tried == ()
    # 8 rows but only 5 distinct: a full 6-D covariance is impossible.
    x5 = rng.normal(size=(5, 6))
    with pytest.raises(ValueError, match="distinct"):
        cluster_particles(x5[[0, 1, 2, 3, 4, 0, 1, 2]], rng)


def test_duplicates_give_the_mixture_of_the_expanded_set():
    rng = np.random.default_rng(6)
    _, base, _ = _blobs(rng, n=600)
    x = base[rng.integers(0, len(base), 3000)]                   # resampled with replacement
    assert np.unique(x, axis=0).shape[0] < 0.7 * len(x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        res = cluster_particles(x, np.random.default_rng(7), n_components=3)
    # Reference: k-means on the expanded rows themselves, then plain moments per cluster.
    z = (x - x.mean(0)) / res.scales
    km = KMeans(3, init="k-means++", n_init=1, random_state=0).fit(z)
    ref = []
    for k in range(3):
        sel = km.labels_ == k
        ref.append((sel.mean(),) + weighted_mean_cov(x[sel]))
    ref.sort(key=lambda t: t[1][0])
    w, m, P = _sorted_by_first(res.mixture)
    np.testing.assert_allclose(w, [r[0] for r in ref], rtol=1e-12)
    np.testing.assert_allclose(m, [r[1] for r in ref], rtol=1e-12)
    np.testing.assert_allclose(P, [r[2] for r in ref], rtol=1e-9, atol=1e-9 * P.max())
    # Distinct points, not rows, are counted.
    assert res.n_distinct.sum() == np.unique(x, axis=0).shape[0]
    # Duplicated rows share one label.
    _, inv = np.unique(x, axis=0, return_inverse=True)
    lab_of_row = np.zeros(inv.max() + 1, dtype=int)
    lab_of_row[inv] = res.labels
    np.testing.assert_array_equal(lab_of_row[inv], res.labels)


def test_same_seed_same_result_and_one_draw():
    rng = np.random.default_rng(8)
    _, x, _ = _blobs(rng, n=3000)
    r1g, r2g = np.random.default_rng(9), np.random.default_rng(9)
    a = cluster_particles(x, r1g)
    b = cluster_particles(x, r2g)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.mixture.weights, b.mixture.weights)
    np.testing.assert_array_equal(a.mixture.means, b.mixture.means)
    np.testing.assert_array_equal(a.mixture.covs, b.mixture.covs)
    # The generator advanced by exactly one integer draw.
    ref = np.random.default_rng(9)
    ref.integers(0, 2**31 - 1)
    assert r1g.random() == ref.random()


def test_weighted_particles_match_repeated_set():
    rng = np.random.default_rng(10)
    _, xu, _ = _blobs(rng, n=900)
    c = rng.integers(1, 4, len(xu))                               # multiplicities 1..3
    xr = np.repeat(xu, c, axis=0)
    a = cluster_particles(xu, np.random.default_rng(11), weights=c, n_components=3)
    b = cluster_particles(xr, np.random.default_rng(11), n_components=3)
    a2 = cluster_particles(xu, np.random.default_rng(11), weights=3.7 * c, n_components=3)
    np.testing.assert_allclose(a.mixture.weights, b.mixture.weights, rtol=1e-13)
    np.testing.assert_allclose(a.mixture.means, b.mixture.means, rtol=1e-13)
    np.testing.assert_array_equal(np.repeat(a.labels, c), b.labels)
    # Covariances differ only by the documented denominators: reliability weights
    # (1 - sum c^2 / C^2) for the weighted set against (1 - 1 / C) for the repeated rows.
    for k in range(3):
        ck = c[a.labels == k]
        C = ck.sum()
        np.testing.assert_allclose(a.mixture.covs[k] * (1 - np.sum(ck**2) / C**2),
                                   b.mixture.covs[k] * (1 - 1 / C), rtol=1e-10)
    np.testing.assert_allclose(a2.mixture.covs, a.mixture.covs, rtol=1e-12)
    np.testing.assert_array_equal(a2.labels, a.labels)


def test_pencil_particles_keep_their_width():
    # First-update geometry: ranges 8.4e4..5.5e5 km along one line of sight, 1.5 arcsec wide,
    # velocities uniform in +-100 km/s, then resampled with replacement.
    rng = np.random.default_rng(12)
    n = 6000
    u = np.array([0.6, 0.7, 0.3]) / np.linalg.norm([0.6, 0.7, 0.3])
    perp = np.linalg.svd(u[None])[2][1:]
    r = rng.uniform(8.4e4, 5.5e5, n)
    ang = rng.normal(0.0, 7.2722e-6, (n, 2))
    pos = np.array([1e3, -3e3, 5e3]) + r[:, None] * (u + ang @ perp)
    x = np.hstack([pos, rng.uniform(-100, 100, (n, 3))])[rng.integers(0, n, n)]
    res = cluster_particles(x, np.random.default_rng(13))
    assert res.n_components == 6 and np.all(res.reg_eps == 0.0)   # no jitter on 1e-11 ratios
    lam = np.linalg.eigvalsh(res.mixture.covs)
    assert np.all(lam[:, 0] / lam[:, -1] < 1e-8)
    # Thinnest direction: 1.5 arcsec times the cluster's range, i.e. a few km at most.
    assert np.all(np.sqrt(lam[:, 0]) < 1.5 * 7.2722e-6 * 5.5e5)
    assert np.all(np.isfinite(res.mixture.logpdf(x)))


def test_zero_weights_and_validation():
    rng = np.random.default_rng(14)
    _, x, _ = _blobs(rng, n=600)
    w = np.ones(len(x))
    w[:50] = 0.0
    res = cluster_particles(x, rng, weights=w, n_components=3)
    assert res.labels.shape == (600,) and res.n_distinct.sum() == 550
    ref = cluster_particles(x[50:], np.random.default_rng(1), n_components=3)
    np.testing.assert_allclose(np.sort(res.mixture.weights), np.sort(ref.mixture.weights))
    for kwargs, msg in [({"weights": -w}, "non-negative"), ({"weights": 0 * w}, "all zero"),
                        ({"weights": w[:5]}, "shape"), ({"n_components": 0}, "n_components"),
                        ({"scaling": "mahalanobis"}, "scaling"),
                        ({"min_points": 2.5}, "min_points")]:
        with pytest.raises(ValueError, match=msg):
            cluster_particles(x, rng, **kwargs)
    with pytest.raises(ValueError, match="Generator"):
        cluster_particles(x, 3)
    with pytest.raises(ValueError, match="non-finite"):
        cluster_particles(np.full((10, 6), np.nan), rng)


@pytest.mark.parametrize("case", ["resampled", "ties", "signed_zeros", "coarse", "distinct", "one_column"])
def test_unique_rows_is_np_unique(case):
    """unique_rows returns exactly np.unique(axis=0, return_inverse=True): same rows, same order,
    same inverse (the clustering, hence every seeded filter run, depends on that order)."""
    rng = np.random.default_rng(7)
    base = rng.normal(size=(3000, 6)) * [1e5, 1e3, 1e3, 1.0, 0.01, 0.01]
    x = base[rng.integers(0, 3000, 5000)]                 # resampled with replacement
    if case == "ties":                                    # distinct rows sharing columns 0 and 1
        x[:, 0] = np.round(x[:, 0] / 1e5)
        x[:, 1] = np.round(x[:, 1] / 1e3)
    elif case == "signed_zeros":                          # -0.0 and 0.0 are one value
        x[:, :2] = 0.0
        x[::7, 0] = -0.0
    elif case == "coarse":                                # few distinct rows
        x = np.round(x / 1e4)
    elif case == "distinct":
        x = base
    elif case == "one_column":
        x = np.round(x[:, :1])
    u_ref, inv_ref = np.unique(x, axis=0, return_inverse=True)
    u, inv = unique_rows(x)
    assert u.shape == u_ref.shape and np.array_equal(u, u_ref)
    assert np.array_equal(inv, inv_ref.reshape(-1))
    assert np.array_equal(u[inv], x)


def test_fit_points_subset_recovers_the_blobs_and_uses_every_particle():
    """The large-ensemble shortcut: k-means fitted to 1000 of 6000 (+ 3000 repeated) particles,
    then every particle assigned to its nearest centre; the partition is the generating one,
    the moments are those of all particles, the generator advances by one draw."""
    rng = np.random.default_rng(12)
    gm, x, lab = _blobs(rng)
    dup = rng.integers(0, len(x), 3000)
    x, lab = np.concatenate([x, x[dup]]), np.concatenate([lab, lab[dup]])
    r = np.random.default_rng(13)
    res = cluster_particles(x, r, n_components=3, fit_points=1000)
    ref = np.random.default_rng(13)
    ref.integers(0, 2**31 - 1)
    assert r.random() == ref.random()
    assert res.n_components == 3
    for k in range(3):
        assert np.unique(res.labels[lab == k]).size == 1
    full = cluster_particles(x, np.random.default_rng(13), n_components=3)
    for a, b in zip(_sorted_by_first(res.mixture), _sorted_by_first(full.mixture), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9)          # same partition -> same moments
    assert res.n_distinct.sum() == 6000
    again = cluster_particles(x, np.random.default_rng(13), n_components=3, fit_points=1000)
    np.testing.assert_array_equal(again.labels, res.labels)
    with pytest.raises(ValueError, match="fit_points"):
        cluster_particles(x, np.random.default_rng(1), fit_points=1)


def test_unique_rows_unordered_has_the_same_rows():
    rng = np.random.default_rng(14)
    x = rng.normal(size=(500, 6))[rng.integers(0, 500, 2000)]
    u, inv = unique_rows(x, lexicographic=False)
    u_ref = np.unique(x, axis=0)
    assert u.shape == u_ref.shape and np.array_equal(u[inv], x)
    assert np.array_equal(np.unique(u, axis=0), u_ref)
