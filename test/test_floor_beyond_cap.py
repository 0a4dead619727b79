"""A refused fit's floor applied beyond the covering's cap (RefineConfig.floor_beyond_cap_level,
stages.floor_beyond_cap, RefineStage._widened): only when the standing posterior excludes the fit's
mean while the fit and the posterior pass the two-estimate association test; the widening then
covers the floor whatever its factor, and nothing is drawn or changed where the gate does not hold.

Independent reference: the chi-square(6) quantiles (scipy) and the generalised eigenvalues of the
covariances, computed here directly.
"""
from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest
from scipy.stats import chi2

import hpgm_ros.filters.stages as stages
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm2 import MCMCConfig
from hpgm_ros.filters.refine import RefineConfig, RefinedMixture
from hpgm_ros.filters.stages import FilterState, RefineStage, floor_beyond_cap
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

Q999 = chi2.ppf(0.999, 6)   # 22.46


def _geneig(P, F):
    d = np.sqrt(np.diag(F))
    return np.sort(np.linalg.eigvals(np.linalg.solve(F / np.outer(d, d), P / np.outer(d, d))).real)


def _thin_posterior(seed=5):
    """A posterior scaled like an orbit state (km, km/s; variances 1e12 apart), a direction ``u``
    along which a floor 100x wider in variance than the posterior lies, and that floor."""
    rng = np.random.default_rng(seed)
    s = np.array([3e4, 1e4, 2e3, 1e-2, 3e-3, 2e-3])
    A = rng.standard_normal((6, 6))
    P = s[:, None] * (A @ A.T + 6 * np.eye(6)) * s[None, :]
    u = np.linalg.solve(np.linalg.cholesky(P).T, rng.standard_normal(6))
    Pu = P @ u
    F = 0.5 * P + 99.5 * np.outer(Pu, Pu) / (u @ Pu)      # 100x P's variance along P u, half of P elsewhere
    step = Pu / np.sqrt(u @ Pu)                            # one posterior sigma along that direction
    return rng.standard_normal(6) * s, P, F, step


def test_the_gate_excludes_and_associates():
    """Fires for a fit mean 8 posterior sigmas out along the direction the floor is wide (d2 64 under
    P, ~0.6 under P + F); not for one 3 sigmas out (inside the posterior's 0.999 region), not for one
    300 sigmas out (another solution: d2 ~900 under P + F), not with the level at 1 (off)."""
    m, P, F, step = _thin_posterior()
    d2 = lambda x, C: float((x - m) @ np.linalg.solve(C, x - m))   # noqa: E731
    out = m + 8.0 * step
    assert d2(out, P) > Q999 >= d2(out, P + F)
    assert floor_beyond_cap(m, P, out, F, 0.999)
    assert not floor_beyond_cap(m, P, m + 3.0 * step, F, 0.999)          # the posterior holds the fit
    far = m + 300.0 * step
    assert d2(far, P + F) > Q999 and not floor_beyond_cap(m, P, far, F, 0.999)   # another branch
    assert not floor_beyond_cap(m, P, out, F, 1.0)
    # the level sets the quantile: 8 sigmas (d2 64) is inside a 1 - 1e-15 region
    assert not floor_beyond_cap(m, P, out, F, 1.0 - 1e-15)


def test_the_gate_refuses_a_widening_that_would_not_reach_the_fits_mean():
    """The offset (5 posterior sigmas) along a direction the floor does not widen (F = 0.5 P there,
    100x P along another): excluded by P, associated under P + F (1.5 P along it), but the widening
    (spread_to_cover) adds nothing along the offset, so the widened posterior would still exclude
    the fit's mean: not applied (review). Along the widened direction it still fires."""
    from hpgm_ros.filters.refine import spread_to_cover

    m, P, F, step = _thin_posterior()
    # a direction P-orthogonal to the wide one: whiten by P, take a unit vector orthogonal to the wide axis
    L = np.linalg.cholesky(P)
    w = np.linalg.solve(L, step)
    v = np.random.default_rng(3).standard_normal(6)
    v -= (v @ w) / (w @ w) * w
    other = L @ (v / np.linalg.norm(v))                  # one posterior sigma, F = 0.5 P along it
    x = m + 5.0 * other                                  # d2 25 under P, 16.7 under P + F
    d2 = lambda y, C: float((y - m) @ np.linalg.solve(C, y - m))   # noqa: E731
    S, factor = spread_to_cover(P, F)
    Q = S @ S.T
    assert factor > 9.0 and d2(x, P) > Q999 >= d2(x, P + F) and d2(x, P + Q) > Q999
    assert floor_beyond_cap(m, P, x, F, 0.999)                  # without the widening's covariance
    assert not floor_beyond_cap(m, P, x, F, 0.999, added=Q)     # with it: the widening would not reach x
    out = m + 8.0 * step                                        # along the widened direction: still fires
    assert floor_beyond_cap(m, P, out, F, 0.999, added=Q)


def test_widening_beyond_the_cap_covers_the_floor_only_when_the_gate_holds():
    """A two-component posterior 100x narrower than the floor along one direction (factor > the cap
    of 9): with the fit's mean excluded and associated it is convolved until it covers the floor
    (generalised eigenvalues >= 1; means and weights kept, the particles moved); without a floor
    mean, with the level off, or with the fit's mean inside the posterior it is returned as is and
    nothing is drawn."""
    m, P, F, step = _thin_posterior()
    off = 0.3 * step
    mix = GaussianMixture.from_components([0.5, 0.5], np.stack([m + off, m - off]),
                                          np.stack([P - np.outer(off, off)] * 2))
    m0, P0 = mix.moment_match()
    rng = np.random.default_rng(0)
    parts = mix.sample(4000, rng)
    state = FilterState(t_s=0.0, n_updates=50, particles=parts, mixture=mix)
    stage = RefineStage(config=RefineConfig(floor_beyond_cap_always=False))   # the tested gate
    assert stage.config.floor_beyond_cap_level == 0.999
    new, factor = stage._widened(state, F, np.random.default_rng(1), floor_mean=m0 + 8.0 * step)
    assert factor == pytest.approx(100.0, rel=1e-6) and factor > stage.config.cover_max_inflation
    _, P1 = new.mixture.moment_match()
    assert _geneig(P1, F)[0] >= 1.0 - 1e-8 and _geneig(P1, P0)[0] >= 1.0 - 1e-8
    np.testing.assert_array_equal(new.mixture.means, mix.means)
    assert not np.array_equal(new.particles, parts)
    for kw, st in (({}, stage), ({"floor_mean": m0 + 8.0 * step},
                                 RefineStage(config=RefineConfig(floor_beyond_cap_level=1.0,
                                                                 floor_beyond_cap_always=False))),
                   ({"floor_mean": m0 + 2.0 * step}, stage)):
        gen = np.random.default_rng(2)
        same, f = st._widened(state, F, gen, **kw)
        assert f == 1.0 and same is state
        assert gen.standard_normal() == np.random.default_rng(2).standard_normal()   # nothing drawn


@functools.lru_cache(maxsize=1)
def _nrho():
    sc = build_scenario("nrho", seed=2)
    return list(sc.observations), AzElModel(sc.site, sc.model)


def run_refused_at_update_4(monkeypatch, refine_settings: dict, offset_sigmas: float, *, n_particles: int = 500,
                            width: float = 100.0):
    """Four updates of the default filter (``n_particles``; the RefineConfig fields
    ``refine_settings`` replaced) with the refit at update 4 replaced by a refusal whose floor is
    ``width`` x the inner posterior's variance along its narrowest direction and whose mean lies
    ``offset_sigmas`` posterior sigmas out along it.  Returns the state, the last step's info and
    the filter's generator (shared with test_floor_resample)."""
    real = stages.refine_mixture

    def refused(weights, means, t_s, history, sensor, config, **kw):
        if len(history) < config.min_observations:
            return real(weights, means, t_s, history, sensor, config, **kw)
        mix = GaussianMixture.from_components(weights, means, kw["covs"])
        m, P = mix.moment_match()
        d = np.sqrt(np.diag(P))
        w, V = np.linalg.eigh(P / np.outer(d, d))
        u = V[:, 0] / d                                  # P u: the narrowest scaled direction
        Pu = P @ u
        F = P + (width - 1.0) * np.outer(Pu, Pu) / (u @ Pu)
        x = m + offset_sigmas * Pu / np.sqrt(u @ Pu)
        return RefinedMixture(None, None, None, "chi2 not quadratic (nonlinear)", 1.0, 10.0, 20.0, 5, floor=(x, F))

    monkeypatch.setattr(stages, "refine_mixture", refused)
    obs, sensor = _nrho()
    d = FilterConfig()
    cfg = replace(d, n_particles=n_particles, pgm2=replace(d.pgm2, mcmc=MCMCConfig(n_chains=30)),
                  refine=replace(d.refine, **refine_settings))
    filt = Filter(cfg, sensor)
    rng = np.random.default_rng(9)
    st = filt.initial_state()
    for o in obs[:4]:
        st, info = filt.update(st, o, rng)
    return st, info, rng


def _run(level, offset_sigmas, monkeypatch, min_observations=0, always=False):
    """:func:`run_refused_at_update_4` at 500 particles with the tested gate at ``level`` (the
    arc-length condition ``floor_beyond_cap_min_observations`` at ``min_observations``: 0 lets four
    observations count)."""
    st, info, _ = run_refused_at_update_4(
        monkeypatch, dict(floor_beyond_cap_level=level, floor_beyond_cap_min_observations=min_observations,
                          floor_beyond_cap_always=always), offset_sigmas)
    return st, info


def test_the_stage_reports_the_factor_it_applied_beyond_the_cap(monkeypatch):
    """Through RefineStage.update (real inner stages, the refit's verdict substituted): a floor 100x
    wider along one direction, its mean 8 posterior sigmas out, is applied (``cover_floor_factor`` =
    ``refine_widening`` ~100, the reported covariance covering the floor); the same with the level off,
    the mean 2 sigmas out, or the default arc-length condition (32 observations; this fit has 4):
    ``refine_widening`` 1.0, ``cover_floor_factor`` None, and the state equals the run with the gate
    off bit for bit."""
    st, info = _run(0.999, 8.0, monkeypatch)
    assert info.refined is False and info.cover_floor_factor is not None
    assert info.cover_floor_factor == pytest.approx(100.0, rel=1e-3) and info.refine_widening == info.cover_floor_factor
    st_off, info_off = _run(1.0, 8.0, monkeypatch)
    assert info_off.refine_widening == 1.0 and info_off.cover_floor_factor is None
    st_in, info_in = _run(0.999, 2.0, monkeypatch)
    assert info_in.refine_widening == 1.0 and info_in.cover_floor_factor is None
    st_short, info_short = _run(0.999, 8.0, monkeypatch, min_observations=RefineConfig().floor_beyond_cap_min_observations)
    assert RefineConfig().floor_beyond_cap_min_observations == 32
    assert info_short.refine_widening == 1.0 and info_short.cover_floor_factor is None
    for other in (st_in, st_short):
        np.testing.assert_array_equal(other.particles, st_off.particles)
        np.testing.assert_array_equal(other.mixture.covs, st_off.mixture.covs)
    _, P_on = st.mixture.moment_match()
    _, P_off = st_off.mixture.moment_match()
    assert _geneig(P_on, P_off)[-1] == pytest.approx(100.0, rel=1e-3)   # kernel shrinkage keeps the moments
    assert _geneig(P_on, P_off)[0] >= 1.0 - 1e-8


def test_the_floor_beyond_the_cap_over_a_long_arc_needs_no_exclusion_when_always(monkeypatch):
    """``floor_beyond_cap_always`` (off by default): the same refusal with the fit's mean 2 posterior
    sigmas out (inside the posterior: the tested gate does not fire) is widened all the same to the
    floor (factor ~100); not with the level off, not below ``floor_beyond_cap_min_observations``
    (bit for bit the run without it there)."""
    assert RefineConfig().floor_beyond_cap_always is False
    st_off, _ = _run(0.999, 2.0, monkeypatch)
    st, info = _run(0.999, 2.0, monkeypatch, always=True)
    assert info.cover_floor_factor == pytest.approx(100.0, rel=1e-3) and info.refine_widening == info.cover_floor_factor
    _, P_on = st.mixture.moment_match()
    _, P_off = st_off.mixture.moment_match()
    assert _geneig(P_on, P_off)[-1] == pytest.approx(100.0, rel=1e-3)
    for level, mobs in ((1.0, 0), (0.999, 32)):
        st_no, info_no = _run(level, 2.0, monkeypatch, min_observations=mobs, always=True)
        assert info_no.refine_widening == 1.0 and info_no.cover_floor_factor is None
        np.testing.assert_array_equal(st_no.particles, st_off.particles)
        np.testing.assert_array_equal(st_no.mixture.covs, st_off.mixture.covs)


def test_without_the_exclusion_the_association_still_decides():
    """``exclusion=False``: a fit mean inside the posterior (3 sigmas) fires; one 300 sigmas out (another
    solution: d2 ~900 under P + F) still does not, nor one the widening would not reach."""
    from hpgm_ros.filters.refine import spread_to_cover

    m, P, F, step = _thin_posterior()
    assert not floor_beyond_cap(m, P, m + 3.0 * step, F, 0.999)
    assert floor_beyond_cap(m, P, m + 3.0 * step, F, 0.999, exclusion=False)
    assert not floor_beyond_cap(m, P, m + 300.0 * step, F, 0.999, exclusion=False)
    assert not floor_beyond_cap(m, P, m + 3.0 * step, F, 1.0, exclusion=False)
    S, _ = spread_to_cover(P, F)
    assert floor_beyond_cap(m, P, m + 3.0 * step, F, 0.999, added=S @ S.T, exclusion=False)


def test_config_validates_the_level():
    with pytest.raises(ValueError):
        RefineConfig(floor_beyond_cap_level=float("nan"))
    with pytest.raises(ValueError):
        RefineConfig(floor_beyond_cap_level=0.0)
    with pytest.raises(ValueError):
        RefineConfig(floor_beyond_cap_min_observations=-1)
