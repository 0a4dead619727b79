"""The clustering's compiled large-ensemble kernels against plain numpy, and their use.

Seeded, small (a few thousand rows), fast; skipped where numba does not import.
"""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from hpgm_ros.filters import clustering, clustering_jit  # noqa: E402
from hpgm_ros.filters import pgm2 as pgm2_mod  # noqa: E402


def _cloud(n=3000, seed=0, dup=0.3):
    """ECI-like rows (km, km/s) with ~``dup`` of them copies of others (resampling) and a -0.0."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.normal(380000.0, 2000.0, (n, 3)), rng.normal(0.5, 0.01, (n, 3))], axis=1)
    k = int(dup * n)
    x[rng.choice(n, k, replace=False)] = x[rng.choice(n, k)]
    x[5, 3], x[6] = 0.0, x[5]
    x[6, 3] = -0.0                          # equal to row 5 as a value: one row, as in np.unique
    return x


def test_unique_first_is_np_unique_in_first_occurrence_order():
    x = _cloud()
    uniq, inv, first = clustering_jit.unique_first(x)
    ref, ref_first = np.unique(x, axis=0, return_index=True)       # index of each row's first occurrence
    assert uniq.shape == ref.shape
    assert np.array_equal(np.unique(uniq, axis=0), ref)             # the same distinct rows
    assert np.array_equal(uniq[inv], x + 0.0)                       # the inverse rebuilds x
    assert np.all(np.diff(first) > 0) and np.array_equal(uniq, x[first] + 0.0)
    assert np.array_equal(first, np.sort(ref_first))               # first occurrences, in order
    assert inv[5] == inv[6]


def test_weighted_mean_var_matches_numpy():
    x = _cloud(dup=0.0)
    w = np.random.default_rng(1).random(x.shape[0])
    m, var = clustering_jit.weighted_mean_var(x, w)
    wn = w / w.sum()
    np.testing.assert_allclose(m, wn @ x, rtol=1e-13)
    np.testing.assert_allclose(var, wn @ (x - wn @ x) ** 2, rtol=1e-9)


def test_nearest_centre_and_moments_match_numpy():
    rng = np.random.default_rng(2)
    x = _cloud(dup=0.0)
    center, scales = x.mean(axis=0), x.std(axis=0)
    centres = rng.standard_normal((5, 6))
    lab = clustering_jit.nearest_centre(x, center, scales, centres)
    z = (x - center) / scales
    assert np.array_equal(lab, np.argmin(((z[:, None, :] - centres[None]) ** 2).sum(-1), axis=1))
    w = rng.random(x.shape[0])
    w[:10] = 0.0                                                    # zero weights contribute nothing
    K = int(lab.max()) + 1
    wsum, w2sum, means, covs = clustering_jit.cluster_moments(x, w, w * w, lab, K)
    for k in range(K):
        s = lab == k
        wk = w[s] / w[s].sum()
        mk = wk @ x[s]
        dx = x[s] - mk
        S = (dx * wk[:, None]).T @ dx / (1.0 - np.sum(w[s] ** 2) / w[s].sum() ** 2)
        np.testing.assert_allclose(wsum[k], w[s].sum(), rtol=1e-12)
        np.testing.assert_allclose(means[k], mk, rtol=1e-13)
        np.testing.assert_allclose(covs[k], S, rtol=1e-8, atol=1e-12 * np.abs(S).max())
        assert np.array_equal(covs[k], covs[k].T)


@pytest.mark.parametrize("jit", [True, False])
def test_cluster_particles_large_path_moments_of_its_labels(monkeypatch, jit):
    """With ``fit_points`` (the large-ensemble shortcut), either path returns the moments of the
    particles it labelled and honours the count rule; the kernels run only when numba imports."""
    if not jit:
        monkeypatch.setattr(clustering_jit, "available", lambda: False)
    x = _cloud(n=4000, seed=3)
    res = clustering.cluster_particles(x, np.random.default_rng(4), n_components=4, min_points=20, fit_points=1500)
    assert res.labels.shape == (x.shape[0],)
    assert np.all(res.n_distinct >= 20)
    for k in range(res.n_components):
        s = res.labels == k
        np.testing.assert_allclose(res.mixture.weights[k], s.mean(), rtol=1e-12)
        np.testing.assert_allclose(res.mixture.means[k], x[s].mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(res.mixture.covs[k], np.cov(x[s], rowvar=False), rtol=1e-7,
                                   atol=1e-9 * np.abs(np.cov(x[s], rowvar=False)).max())


def test_cluster_particles_without_shortcut_ignores_the_kernels(monkeypatch):
    """At or below the threshold (``fit_points`` None) the numpy path runs whether numba imports or
    not: the same result, bit for bit."""
    x = _cloud(n=2000, seed=5)
    a = clustering.cluster_particles(x, np.random.default_rng(6), n_components=4)
    monkeypatch.setattr(clustering_jit, "available", lambda: False)
    b = clustering.cluster_particles(x, np.random.default_rng(6), n_components=4)
    assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.mixture.covs, b.mixture.covs) and np.array_equal(a.mixture.means, b.mixture.means)


def test_pgm2_thin_reaches_the_chains(monkeypatch):
    """``pgm2_update(thin=)`` (the large-ensemble shortcut's 1) is the chains' thinning; None keeps
    ``MCMCConfig.thin``."""
    seen = []
    real = pgm2_mod.run_chains

    def spy(*a, **kw):
        seen.append(kw["thin"])
        return real(*a, **kw)

    monkeypatch.setattr(pgm2_mod, "run_chains", spy)
    from hpgm_ros.filters.hpgm import FilterConfig
    from hpgm_ros.scenarios.paper import build_scenario
    from hpgm_ros.sensors.measurements import AzElModel

    sc = build_scenario("nrho", seed=1)
    sensor = AzElModel(sc.site, sc.model)
    box = FilterConfig().prior_box
    for thin in (None, 1):
        res = pgm2_mod.pgm2_update(box, sc.observations[0], sensor, 400, np.random.default_rng(7), thin=thin)
        assert res.particles.shape == (400, 6)
    assert seen == [pgm2_mod.PGM2Config().mcmc.thin, 1]
