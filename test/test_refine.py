"""The full-history refinement (filters/refine.py) and the refined default H-PGM (RefineStage).

Independent checks: the residual Jacobian against central finite differences of the residuals;
the refined covariance against the CRLB of analysis/crlb.py (STMs along the *truth*, composed
interval by interval; the fit's come from its own estimate, backwards from the last epoch).
"""
from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest

from hpgm_ros.analysis.crlb import crlb_along_truth
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.pgm1 import PGM1Config
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.filters.refine import RefineConfig, fit_history, history_residuals, refine_mixture
from hpgm_ros.filters.stages import RefineStage
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.persistence import Snapshot, decode_snapshot, encode_snapshot

TOL = dict(rtol=1e-10, atol=1e-12)


@functools.lru_cache(maxsize=1)
def _nrho():
    sc = build_scenario("nrho", seed=2)
    obs = list(sc.observations)
    t = np.array([o.t_s for o in obs])
    return sc, obs, t, sc.truth_eci(t), AzElModel(sc.site, sc.model)


def test_jacobian_matches_finite_differences():
    sc, obs, t, truth, sensor = _nrho()
    hist = obs[:6]
    x = truth[5] + np.array([300.0, -200.0, 100.0, 1e-3, -2e-3, 1e-3])
    r, J, ok = history_residuals(x[None], t[5], hist, sensor, **TOL)
    assert ok.all() and r.shape == (1, 12) and J.shape == (1, 12, 6)
    h = np.array([1.0, 1.0, 1.0, 1e-5, 1e-5, 1e-5])
    pts = np.concatenate([x + np.diag(h), x - np.diag(h)])
    rp, _, _ = history_residuals(pts, t[5], hist, sensor, jacobian=False, **TOL)
    fd = -(rp[:6] - rp[6:]).T / (2.0 * h)          # r = (z - h(x)) / sigma, J = dh/dx / sigma
    np.testing.assert_allclose(J[0], fd, rtol=2e-4, atol=1e-6 * np.abs(fd).max())


def test_fit_reaches_the_crlb_of_the_whole_pass():
    sc, obs, t, truth, sensor = _nrho()
    crlb = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)   # box: ~1e-11 km^-2
    P_b = crlb["cov_inertial"][-1]
    # starts 3 sigma (of the bound) off the truth along and across the line of sight
    starts = truth[-1] + np.stack([3.0 * np.sqrt(np.diag(P_b)), -3.0 * np.sqrt(np.diag(P_b))])
    fit = fit_history(starts, t[-1], obs, sensor, RefineConfig(), **TOL)
    assert fit.converged.all() and fit.accepted.all()
    assert np.all(fit.chi2 < fit.chi2_start)
    dof = 2 * len(obs) - 6
    assert fit.chi2[0] < fit.threshold and fit.threshold < dof + 6.0 * np.sqrt(2.0 * dof)
    np.testing.assert_allclose(fit.means[0], fit.means[1], rtol=0, atol=1e-3 * np.sqrt(np.diag(P_b)).max())
    # same minimum, the covariance is the bound (linearised at the estimate instead of the truth)
    np.testing.assert_allclose(np.sqrt(np.diag(fit.covs[0])), np.sqrt(np.diag(P_b)), rtol=0.03)
    e = fit.means[0] - truth[-1]
    assert e @ np.linalg.solve(fit.covs[0], e) < 22.46


def test_refusals():
    sc, obs, t, truth, sensor = _nrho()
    cfg = RefineConfig()
    few = refine_mixture(np.ones(1), truth[2][None], t[2], obs[:3], sensor, cfg, **TOL)
    assert few.weights is None and few.reason == "too few observations"
    # an observation 1 degree off: no start passes the chi-square test of the residuals
    bad = list(obs)
    bad[4] = AnglesMeasurement(obs[4].t_s, obs[4].z + np.radians([1.0, 0.0]), obs[4].sigma_rad)
    res = refine_mixture(np.ones(1), truth[-1][None], t[-1], bad, sensor, cfg, **TOL)
    assert res.weights is None and "chi-square" in res.reason and res.chi2 > res.threshold
    # a good one is accepted, one component, weight 1
    ok = refine_mixture(np.ones(2) / 2, np.stack([truth[-1], truth[-1] + 50.0 * np.r_[1, 1, 1, 0, 0, 0]]),
                        t[-1], obs, sensor, cfg, **TOL)
    assert ok.reason == "" and ok.weights.shape == (1,) and ok.coverage == pytest.approx(1.0)
    with pytest.raises(ValueError, match="min_observations"):
        RefineConfig(min_observations=3)


def test_hpgm_refine_refines_and_history_persists():
    sc, obs, t, truth, sensor = _nrho()
    cfg = FilterConfig(method="hpgm-refine", n_particles=2000, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=60)))
    assert isinstance(Filter(cfg, sensor).schedule.stage(3), RefineStage)
    assert not Filter(FilterConfig(method="hpgm"), sensor).schedule.keeps_history
    filt, st, rng = Filter(cfg, sensor), None, np.random.default_rng(5)
    st = filt.initial_state()
    infos = []
    for o in obs[:9]:
        st, info = filt.update(st, o, rng)
        infos.append(info)
    assert len(st.history) == 9 and st.history[-1] == obs[8]
    assert [i.refined for i in infos[:2]] == [None, None] and infos[-1].refined is True
    crlb = crlb_along_truth(truth[:9], t[:9], sensor, cfg.prior_box, **TOL)
    m, P = st.mixture.moment_match()
    ratio = np.sqrt(np.diag(P)) / crlb["std_inertial"][-1]
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio
    e = m - truth[8]
    assert e @ np.linalg.solve(P, e) < 22.46
    snap = decode_snapshot(encode_snapshot(Snapshot(st, {"x": 1}, "f" * 64, {}, 0.0)))
    assert [h.t_s for h in snap.state.history] == [o.t_s for o in obs[:9]]
    np.testing.assert_array_equal(snap.state.history[3].z, obs[3].z)


def test_undecided_starts_iterate_on_before_they_veto():
    """A start that has not converged in ``max_iterations`` vetoes an accepted fit only after
    ``max_iterations_undecided``; a start whose mean hits a body restarts from its component's
    particles.  Both vetoes stand when the extension is switched off."""
    sc, obs, t, truth, sensor = _nrho()
    crlb = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)
    sig = np.sqrt(np.diag(crlb["cov_inertial"][-1]))
    good = truth[-1] + 0.5 * sig
    slow = truth[-1] + np.r_[20000.0, -15000.0, 10000.0, 0.0, 0.0, 0.0]     # needs 8 LM steps, good 5
    w = np.array([0.5, 0.5])
    short = RefineConfig(max_iterations=5, max_iterations_undecided=5)
    vetoed = refine_mixture(w, np.stack([good, slow]), t[-1], obs, sensor, short, **TOL)
    assert vetoed.weights is None and vetoed.reason.startswith("undecided starts carry 0.500")
    ext = refine_mixture(w, np.stack([good, slow]), t[-1], obs, sensor, replace(short, max_iterations_undecided=60),
                         **TOL)
    assert ext.reason == "" and ext.coverage == pytest.approx(1.0) and ext.iterations > 5
    np.testing.assert_allclose(ext.means[0], truth[-1], atol=5.0 * sig.max())
    # a component whose mean is at the Earth's centre: lost on a body at once
    inside = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    rng = np.random.default_rng(3)
    parts = np.concatenate([good + rng.normal(size=(50, 6)) * sig,
                            inside + rng.normal(size=(50, 6)) * 1e3 * np.r_[1, 1, 1, 0, 0, 0]])
    # the lost component's particles: mostly inside the Earth, a few on the truth's track
    parts[50:55] = truth[-1] + rng.normal(size=(5, 6)) * sig
    labels = np.repeat([0, 1], 50)
    covs = np.stack([np.diag(sig ** 2), np.diag(np.r_[1e6, 1e6, 1e6, 1e-6, 1e-6, 1e-6])])
    cfg = RefineConfig(fallback_starts=100)
    lost = refine_mixture(w, np.stack([good, inside]), t[-1], obs, sensor, replace(cfg, fallback_starts=0), **TOL)
    assert lost.weights is None and lost.reason.startswith("undecided starts carry 0.500")
    fb = refine_mixture(w, np.stack([good, inside]), t[-1], obs, sensor, cfg, particles=parts, labels=labels,
                        covs=covs, **TOL)
    assert fb.reason == "" and fb.coverage == pytest.approx(1.0)
    assert fb.weights.shape == (1,)                     # both starts end at the same minimum: merged
    e = fb.means[0] - truth[-1]
    assert e @ np.linalg.solve(fb.covs[0], e) < 22.46


def test_full_history_keeps_the_dropped_information_as_a_prior():
    """Once the history is full, each observation pushed out of it is folded into a square-root
    information prior (fixed-lag form), so RefineStage keeps refitting over the latest max_history
    observations plus that prior: the same posterior as a refit over all of them (the older
    behaviour, no refit once full, left the recursive PGM-I estimate, 1.08-1.24x the bound after 637
    observations).  A state whose history was cut without the prior refuses the refit."""
    from dataclasses import replace

    sc, obs, t, truth, sensor = _nrho()
    base = dict(method="hpgm-refine", n_particles=2000, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=60)))
    cut = FilterConfig(**base, refine=replace(FilterConfig().refine, max_history=8))
    filt, rng = Filter(cut, sensor), np.random.default_rng(5)
    st, infos = filt.initial_state(), []
    for o in obs[:11]:
        st, info = filt.update(st, o, rng)
        infos.append(info)
    assert len(st.history) == 8 and st.history[-1] == obs[10]
    assert st.history_prior is not None and st.history_prior.n_observations == 3
    assert st.history_prior.t_s == obs[2].t_s and st.history_prior.rows == 6
    assert all(i.refined for i in infos[8:]), [i.refine_reason for i in infos[8:]]
    # the same fit over all 11 observations (no cut): the covariances agree
    full = FilterConfig(**base)
    m_full = st.mixture.moment_match()[0]
    res_full = refine_mixture(np.ones(1), m_full[None], obs[10].t_s, tuple(obs[:11]), sensor, full.refine, **TOL)
    res_cut = refine_mixture(np.ones(1), m_full[None], obs[10].t_s, st.history, sensor, full.refine,
                             prior=st.history_prior, **TOL)
    assert res_full.reason == "" and res_cut.reason == ""
    s_full, s_cut = np.sqrt(np.diag(res_full.covs[0])), np.sqrt(np.diag(res_cut.covs[0]))
    np.testing.assert_allclose(s_cut, s_full, rtol=0.02)
    d = res_cut.means[0] - res_full.means[0]
    assert d @ np.linalg.solve(res_full.covs[0], d) < 0.01
    # without the prior the window alone is far wider: the prior is what holds the dropped information
    alone = refine_mixture(np.ones(1), m_full[None], obs[10].t_s, st.history, sensor, full.refine, **TOL)
    if alone.covs is not None:
        assert np.max(np.sqrt(np.diag(alone.covs[0])) / s_full) > 1.2
    crlb = crlb_along_truth(truth[:11], t[:11], sensor, cut.prior_box, **TOL)
    m, P = st.mixture.moment_match()
    ratio = np.sqrt(np.diag(P)) / crlb["std_inertial"][-1]
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio
    e = m - truth[10]
    assert e @ np.linalg.solve(P, e) < 22.46
    # a state cut without its prior (e.g. restored by a store that did not keep it): no refit
    bare = replace(st, history_prior=None)
    st2, info2 = filt.update(bare, obs[11], rng)
    assert info2.refined is False and info2.refine_reason.startswith("history full")
    assert st2.history_prior is None


def test_default_bounds_leave_the_paper_scenarios_alone():
    """The default filter's bounds on the refit (thinned from 2 refit_span = 64 observations, stopped at
    max_history = 256) are above every paper scenario's observation count (<= 16), so hpgm-refine
    refits at every update there, as before the bounds."""
    cfg = FilterConfig()
    stage = Filter(cfg, _nrho()[4]).schedule.stage(3)
    assert cfg.method == "hpgm-refine" and isinstance(stage, RefineStage)
    assert (stage.refit_span, stage.config.max_history) == (32, 256)
    assert max(len(build_scenario(n, seed=1).observations) for n in ("nrho", "l2", "butterfly")) < 2 * stage.refit_span


def test_refits_are_thinned_on_a_long_history():
    """With M >= 2 refit_span observations the fit is tried only when M is a multiple of M // refit_span."""
    from dataclasses import replace

    from hpgm_ros.filters.stages import Schedule

    sc, obs, t, truth, sensor = _nrho()
    filt = Filter(FilterConfig(n_particles=500, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=30))), sensor)
    (first, (_, stage)) = filt.schedule.phases
    filt.schedule = Schedule((first, (None, replace(stage, refit_span=2))))
    st, rng, infos = filt.initial_state(), np.random.default_rng(4), []
    for o in obs[:9]:
        st, info = filt.update(st, o, rng)
        infos.append(info)
    thinned = [i.index for i in infos if i.refine_reason.startswith("thinned")]
    assert thinned == [5, 7, 9]              # M = 5, 7, 9: M // 2 = 2, 3, 4 does not divide M
    assert len(st.history) == 9
    # the first observation after a gap longer than refit_after_gap_s is always tried (a new pass);
    # the paper NRHO's observations are 2400 s apart: below the default 3 h, above 1800 s
    assert stage.config.refit_after_gap_s == 10800.0 and np.all(np.diff([o.t_s for o in obs[:9]]) > 1800.0)
    gap = replace(stage, refit_span=2, config=replace(stage.config, refit_after_gap_s=1800.0))
    filt.schedule = Schedule((first, (None, gap)))
    st, rng, infos = filt.initial_state(), np.random.default_rng(4), []
    for o in obs[:9]:
        st, info = filt.update(st, o, rng)
        infos.append(info)
    assert not [i.index for i in infos if i.refine_reason.startswith("thinned")]
    with pytest.raises(ValueError, match="refit_span"):
        RefineStage(refit_span=0)


def test_a_numerically_failing_fit_keeps_the_inner_posterior(monkeypatch):
    """A LinAlgError inside the refinement (seen at a 60 s cadence: a Laplace covariance that is not
    positive definite on a short arc) must not refuse the observation the inner PGM-I stage fused: the
    update returns exactly the plain hpgm posterior, flagged as not refined."""
    import hpgm_ros.filters.stages as stages

    sc, obs, t, truth, sensor = _nrho()
    kw = dict(n_particles=500, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=30)))

    def run(method):
        # hpgm with hpgm-refine's inner stages (its PGM-II fallback of nonlinear PGM-I updates and its
        # PGM-II prior's component count included)
        d = FilterConfig()
        filt = Filter(FilterConfig(method=method, pgm1=PGM1Config(max_linearization_error=d.max_linearization_error),
                                   **{**kw, "pgm2": replace(kw["pgm2"], prior_components=d.pgm2_prior_components)}),
                      sensor)
        rng = np.random.default_rng(9)
        st = filt.initial_state()
        for o in obs[:4]:
            st, info = filt.update(st, o, rng)
        return st, info

    def singular(*a, **k):
        raise np.linalg.LinAlgError("Matrix is not positive definite")

    plain, _ = run("hpgm")
    monkeypatch.setattr(stages, "refine_mixture", singular)
    st, info = run("hpgm-refine")
    assert info.refined is False and info.refine_reason.startswith("fit numerically singular")
    # the PGM-I posterior that stands is reported kernel-shrunk (pgm1.kernel_bandwidth, on by
    # default): exactly the plain posterior's mixture shrunk by the h^2 reported, the particles its own
    from hpgm_ros.filters.mixture import kernel_shrink
    assert plain.mixture.n_components > 1 and info.kernel_h2 is not None and 0.0 < info.kernel_h2 <= 1.0
    np.testing.assert_array_equal(st.mixture.means, kernel_shrink(plain.mixture, info.kernel_h2).means)
    np.testing.assert_array_equal(st.particles, plain.particles)
    assert len(st.history) == 4


def test_a_covariance_that_is_not_positive_definite_is_not_linear_enough():
    """The sigma-point check refuses (False), not raises, for a Laplace covariance that is not
    numerically positive definite, and still checks the others of the batch."""
    from hpgm_ros.filters.refine import _gaussian_fits

    sc, obs, t, truth, sensor = _nrho()
    fit = fit_history(truth[-1][None].repeat(2, 0), t[-1], obs, sensor, RefineConfig(), **TOL)
    assert fit.accepted.all()
    covs = fit.covs.copy()
    covs[1] = -covs[1]
    bad = replace(fit, covs=covs)
    hr = dict(TOL, dynamics=None, model_for=None)
    both = _gaussian_fits(bad, t[-1], obs, sensor, RefineConfig(), hr)
    alone = _gaussian_fits(replace(fit, accepted=np.array([True, False])), t[-1], obs, sensor, RefineConfig(), hr)
    assert both.tolist() == [bool(alone[0]), False] and alone[0]


def test_refined_gaussian_covers_the_information_at_its_own_sigma_points():
    """The paper's NRHO, seed 3, first 8 observations (the filter's first accepted refit there): the
    information J^T J falls by a third between the fit and the truth (2.6 sigma away), so the plain
    Laplace covariance is 0.67x the CRLB at the truth along one direction.  Widened to cover the
    inverse information at its own one-sigma points it is >= 0.8x; over the whole pass (16
    observations, nearly linear) the widening is below its threshold and the fit is unchanged."""
    from hpgm_ros.analysis.experiment import cov_ratio_to_batch

    sc = build_scenario("nrho", seed=3)
    obs = list(sc.observations)
    t = np.array([o.t_s for o in obs])
    truth = sc.truth_eci(t)
    sensor = AzElModel(sc.site, sc.model)
    B = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)["cov_inertial"]
    plain = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor, RefineConfig(cover_sigma=0.0), **TOL)
    cover = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor, RefineConfig(), **TOL)
    assert plain.reason == "" and cover.reason == "" and plain.inflation == 1.0
    np.testing.assert_array_equal(plain.means, cover.means)
    assert cov_ratio_to_batch(plain.covs[0], B[7]) < 0.75
    assert cov_ratio_to_batch(cover.covs[0], B[7]) >= 0.8
    # only widened: every direction's variance grows, by at most the reported factor
    g = np.linalg.eigvals(np.linalg.solve(plain.covs[0], cover.covs[0])).real
    assert g.min() > 1.0 - 1e-6 and g.max() == pytest.approx(cover.inflation, rel=1e-6) and cover.inflation > 1.1
    e = cover.means[0] - truth[7]
    assert e @ np.linalg.solve(cover.covs[0], e) < e @ np.linalg.solve(plain.covs[0], e) < 22.46
    whole = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(), **TOL)
    off = refine_mixture(np.ones(1), truth[-1][None], t[-1], obs, sensor, RefineConfig(cover_sigma=0.0), **TOL)
    assert whole.inflation == 1.0
    np.testing.assert_array_equal(whole.covs, off.covs)


def test_cover_information_is_capped_and_refuses_beyond_the_cap(monkeypatch):
    """The widening has an upper bound (``cover_max_inflation``, default sigma_scale^2 = 9): with
    the information at one sigma point 1/4 of what the covariance claims along a direction the
    variance there grows by exactly 4 (accepted); with 1/100, or none at all (a nearly singular
    or singular Gauss-Newton information), the fit is refused (None) instead of being handed an
    enormous covariance, unless the cap is raised above the factor."""
    import hpgm_ros.filters.refine as refine

    cov = np.diag([4.0, 1.0, 9.0, 1e-6, 4e-6, 1e-6])
    L = np.linalg.cholesky(cov)
    Linv = np.linalg.inv(L)
    u = np.array([1.0, 2.0, 0.0, -1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 2.0, 0.0, -1.0, 0.5, 0.0])

    def fake(scale):   # whitened information I everywhere, ``scale`` along u at the first point
        def residuals(pts, *args, **kwargs):
            G = np.eye(6) + (scale - 1.0) * np.outer(u, u)            # whitened: L^T J^T J L = G
            J_ok = np.linalg.cholesky(np.eye(6)).T @ Linv              # J^T J = L^-T L^-1 = cov^-1
            J_low = np.linalg.cholesky(G).T @ Linv if scale > 0 else (np.eye(6) - np.outer(u, u)) @ Linv
            J = np.stack([J_low] + [J_ok] * (pts.shape[0] - 1))
            return np.zeros((pts.shape[0], 6)), J, np.ones(pts.shape[0], bool)
        return residuals

    hr = dict(TOL, dynamics=None, model_for=None)
    mean = np.array([3.8e5, 1e4, 2e4, 0.1, 0.9, 0.1])
    assert RefineConfig().cover_max_inflation == RefineConfig().sigma_scale ** 2 == 9.0
    monkeypatch.setattr(refine, "history_residuals", fake(0.25))
    out, f = refine.cover_information(mean, cov, 0.0, [], None, RefineConfig(), hr)
    assert f == pytest.approx(4.0, rel=1e-9)
    g = np.linalg.eigvals(np.linalg.solve(cov, out)).real
    assert np.sort(g)[-1] == pytest.approx(4.0, rel=1e-9) and np.sort(g)[0] == pytest.approx(1.0, rel=1e-9)
    assert refine.cover_information(mean, cov, 0.0, [], None, RefineConfig(cover_max_inflation=3.9), hr)[0] is None
    monkeypatch.setattr(refine, "history_residuals", fake(0.01))
    out, f = refine.cover_information(mean, cov, 0.0, [], None, RefineConfig(), hr)
    assert out is None and f == pytest.approx(100.0, rel=1e-6)
    out, f = refine.cover_information(mean, cov, 0.0, [], None, RefineConfig(cover_max_inflation=200.0), hr)
    assert out is not None and f == pytest.approx(100.0, rel=1e-6)
    monkeypatch.setattr(refine, "history_residuals", fake(0.0))   # no information along u at all
    out, f = refine.cover_information(mean, cov, 0.0, [], None, RefineConfig(), hr)
    assert out is None and f > 1e12   # inf, or 1/eps where rounding leaves a sliver of information
    with pytest.raises(ValueError):
        RefineConfig(cover_max_inflation=1.05)   # below cover_min_inflation
    with pytest.raises(ValueError):
        RefineConfig(cover_max_inflation=float("nan"))


def test_refit_needing_more_widening_than_the_cap_is_refused():
    """The paper's NRHO, seed 3, first 8 observations: the accepted fit is widened by ~1.45 in
    variance (test above); with the cap below that the refinement is refused with its reason and
    the factor it would have needed (the filter then keeps its particle posterior)."""
    sc = build_scenario("nrho", seed=3)
    obs = list(sc.observations)
    t = np.array([o.t_s for o in obs])
    truth = sc.truth_eci(t)
    sensor = AzElModel(sc.site, sc.model)
    ok = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor, RefineConfig(), **TOL)
    assert ok.reason == "" and 1.1 < ok.inflation < 9.0
    capped = refine_mixture(np.ones(1), truth[7][None], t[7], obs[:8], sensor,
                            RefineConfig(cover_max_inflation=1.2), **TOL)
    assert capped.weights is None and capped.means is None and capped.covs is None
    assert capped.reason.startswith("information varies across the fit") and capped.inflation > 1.2


def test_no_undecided_extension_after_a_fallback_update(monkeypatch):
    """Cost bound: after an update its PGM-I stage handed to the PGM-II fallback (reported under the
    fallback's name) the refit runs at most ``max_iterations`` Levenberg-Marquardt iterations; the
    undecided-start extension (``max_iterations_undecided``) runs only after the inner stage's own
    update.  Same posterior, same history: with a slow start the extension decides it (accepted),
    without it the slow start vetoes the fit and the inner posterior stands."""
    from dataclasses import dataclass

    import hpgm_ros.filters.stages as stages
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.filters.stages import EnsembleSettings, FilterState, StepContext, StepInfo

    sc, obs, t, truth, sensor = _nrho()
    crlb = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)
    sig = np.sqrt(np.diag(crlb["cov_inertial"][-1]))
    means = np.stack([truth[-1] + 0.5 * sig, truth[-1] + np.r_[20000.0, -15000.0, 10000.0, 0.0, 0.0, 0.0]])
    mix = GaussianMixture.from_components(np.full(2, 0.5), means, np.stack([np.diag(sig ** 2)] * 2))
    rng = np.random.default_rng(0)
    particles, labels = mix.sample(100, rng, return_labels=True)

    @dataclass(frozen=True)
    class Inner:
        reported: str
        name: str = "pgm1"

        def update(self, state, measurement, rng, ctx):
            new = FilterState(measurement.t_s, ctx.index, particles, labels, mix)
            return new, StepInfo(measurement.t_s, ctx.index, self.reported, 2, 0.0)

    iterations = []
    real = stages.refine_mixture

    def counting(*a, **k):
        res = real(*a, **k)
        iterations.append(res.iterations)
        return res

    monkeypatch.setattr(stages, "refine_mixture", counting)
    ens = EnsembleSettings(n_particles=100, n_components=6, min_points=20, prior_box=FilterConfig().prior_box, **TOL)
    ctx = StepContext(index=len(obs), sensor=sensor, ensemble=ens)
    before = FilterState(t[-2], len(obs) - 1, particles, labels, mix, history=tuple(obs[:-1]))
    cfg = RefineConfig(max_iterations=5, max_iterations_undecided=60)
    _, own = RefineStage(Inner("pgm1"), cfg).update(before, obs[-1], rng, ctx)
    st, fell_back = RefineStage(Inner("pgm2"), cfg).update(before, obs[-1], rng, ctx)
    assert own.refined is True and iterations[0] > cfg.max_iterations
    assert fell_back.refined is False and fell_back.refine_reason.startswith("undecided starts carry 0.500")
    assert iterations[1] <= cfg.max_iterations
    assert st.mixture is mix


def test_sliding_window_with_the_prior_matches_the_whole_batch():
    """A refit over a sliding window of 12 observations plus the square-root information prior of
    every observation dropped from it (folded one at a time, each linearised at the window fit of
    the time it is dropped, as RefineStage does), run sequentially over 30 observations of a dense
    pass: its Laplace covariance at the end is that of the batch fit over all 30 (the exact
    Gauss-Newton information (J^T J)^-1 of every observation at the batch minimum) and the CRLB of
    all 30 along the truth, within a few per cent per axis and in every direction (generalized
    eigenvalues); the window alone is far wider.  (The prior's rows keep the linearisation of the
    time they were folded: with a window of 8, a 2.3 h arc whose first fits are ~10^4 km wide, the
    smallest eigenvalue was 0.89; linearised at the truth instead, 0.99: docs/RESULTS.md, "Dense
    pass with the history prior".)"""
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.filters.refine import fold_into_prior
    from hpgm_ros.sensors.telescope import every_during_first_pass

    sc = build_scenario("nrho", seed=3, schedule=every_during_first_pass(1200.0, step_s=60.0))
    obs = list(sc.observations[:30])
    assert len(obs) == 30
    t = np.array([o.t_s for o in obs])
    truth = sc.truth_eci(t)
    sensor = AzElModel(sc.site, sc.model)
    cfg, W = RefineConfig(), 12          # a window of 12 observations: a 3.7 h arc
    crlb = crlb_along_truth(truth, t, sensor, FilterConfig().prior_box, **TOL)["cov_inertial"]
    x = truth[W - 1] + 0.5 * np.sqrt(np.diag(crlb[W - 1]))      # the first start half a sigma off per axis
    prior = None
    for k in range(W, len(obs) + 1):   # k observations seen: fit the latest W plus the prior of the rest
        fit = fit_history(x[None], t[k - 1], obs[k - W:k], sensor, cfg, prior=prior, **TOL)
        assert fit.converged[0] and fit.accepted[0], k
        assert fit.chi2[0] <= fit.chi2_start[0] + 1e-9
        if k == len(obs):
            break
        # the next observation pushes obs[k - W] out of the window: fold it in at this fit
        prior = fold_into_prior(prior, [obs[k - W]], fit.means[0], t[k - 1], sensor, **TOL)
        x = propagate_eci(fit.means[0][None], t[k - 1], t[k], sensor.model, **TOL).states_eci[0]
    assert prior.n_observations == len(obs) - W and prior.rows == 6 and prior.t_s == t[len(obs) - W - 1]
    P_win = fit.covs[0]
    batch = fit_history(fit.means[0][None], t[-1], obs, sensor, cfg, **TOL)
    assert batch.converged[0] and batch.accepted[0]
    P_all = batch.covs[0]
    for P_ref in (P_all, crlb[-1]):
        np.testing.assert_allclose(np.sqrt(np.diag(P_win)), np.sqrt(np.diag(P_ref)), rtol=0.03)
        L = np.linalg.cholesky(P_ref)
        Li = np.linalg.inv(L)
        g = np.linalg.eigvalsh(Li @ P_win @ Li.T)      # P_win in P_ref's metric: all 1 when equal
        assert np.all((g > 0.94) & (g < 1.06)), g
    d = fit.means[0] - batch.means[0]
    assert d @ np.linalg.solve(P_all, d) < 0.05          # the same minimum, well inside a sigma
    e = fit.means[0] - truth[-1]
    assert e @ np.linalg.solve(P_win, e) < 22.46
    # without the prior the window is the information of 8 observations only: far wider
    alone = fit_history(fit.means[0][None], t[-1], obs[-W:], sensor, cfg, **TOL)
    assert np.max(np.sqrt(np.diag(alone.covs[0]) / np.diag(P_all))) > 3.0
