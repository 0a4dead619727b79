"""The full-history refinement after a manoeuvre re-acquisition (tracking/session.py
``_reacquisition_prior``, ``MonitorConfig.refit_after_maneuver``): the re-acquired estimate drops
the history of the pre-burn trajectory, and what the refit stands on from then on.

The case: the paper NRHO (seed 2) re-acquired after its 6th update, the estimate a Gaussian about
the truth (a burn-widened posterior: 150 km, 1.5 m/s per axis), the next observations fused by
the default ``hpgm-refine`` filter."""
from __future__ import annotations

import functools
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.monitor import REFIT_AFTER_MANEUVER, ModelMonitor, MonitorConfig
from hpgm_ros.tracking.persistence import Snapshot, decode_snapshot, encode_snapshot
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

K = 6   # updates before the re-acquisition
SIGMA = np.array([150.0] * 3 + [1.5e-3] * 3)   # km, km/s per axis


@functools.lru_cache(maxsize=1)
def _case():
    sc = build_scenario("nrho", seed=2)
    obs = list(sc.observations)
    t = np.array([o.t_s for o in obs])
    return obs, sc.truth_eci(t), AzElModel(sc.site, sc.model)


def _widened(filt: Filter, rng: np.random.Generator) -> FilterState:
    """The re-acquired estimate at the K-th observation's epoch, history not yet dropped."""
    obs, truth, _ = _case()
    P = np.diag(SIGMA**2)
    mean = truth[K - 1] + SIGMA * rng.standard_normal(6)   # the truth is a draw of the estimate
    mix = GaussianMixture(np.ones(1), mean[None], P[None])
    particles, labels = mix.sample(filt.config.n_particles, rng, return_labels=True)
    return FilterState(obs[K - 1].t_s, K, particles, labels, mix, False, (), tuple(obs[:K]), None)


def _session(mode: str, **monitor) -> TrackingSession:
    _, _, sensor = _case()
    filt = Filter(FilterConfig(n_particles=300), sensor)
    cfg = SessionConfig(monitor=MonitorConfig(refit_after_maneuver=mode, **monitor))
    return TrackingSession(filt, np.random.default_rng(3), config=cfg)


def _fuse(session: TrackingSession, st: FilterState, n: int):
    obs, truth, _ = _case()
    rng, infos = np.random.default_rng(4), []
    for o in obs[K:K + n]:
        st, info = session.filter.update(st, o, rng)
        infos.append(info)
    m, P = st.mixture.moment_match()
    e = m - truth[K + n - 1]
    return st, infos, float(e @ np.linalg.solve(P, e))


def test_the_setting_is_checked():
    assert MonitorConfig().refit_after_maneuver in REFIT_AFTER_MANEUVER
    with pytest.raises(ValueError, match="refit_after_maneuver"):
        MonitorConfig(refit_after_maneuver="restart")


def test_off_drops_the_history_and_every_later_fit_is_refused():
    s = _session("off")
    st, what = s._reacquisition_prior(_widened(s.filter, np.random.default_rng(1)))
    assert st.history == () and st.history_prior is None and what == ""
    _, infos, _ = _fuse(s, st, 4)
    assert all(i.refined is False and i.refine_reason.startswith("history full") for i in infos)


def test_the_reacquired_estimate_is_the_refit_prior_and_the_refit_resumes():
    s = _session("posterior")
    widened = _widened(s.filter, np.random.default_rng(1))
    st, what = s._reacquisition_prior(widened)
    hp = st.history_prior
    assert st.history == () and "re-acquired estimate (6 updates)" in what
    assert hp.n_observations == K and hp.t_s == widened.t_s and hp.rows == 6 and not np.any(hp.d)
    # R^T R is the information of the widened estimate, about its mean
    m, P = widened.mixture.moment_match()
    np.testing.assert_allclose(hp.R.T @ hp.R @ P, np.eye(6), atol=1e-8)
    np.testing.assert_array_equal(hp.x_ref, m)
    st, infos, nees = _fuse(s, st, 4)
    # three post-burn observations are too few for a fit; the fourth is fitted with the prior
    assert [i.refine_reason for i in infos[:3]] == ["too few observations"] * 3
    assert infos[3].refined is True, infos[3].refine_reason
    assert st.history_prior is hp and len(st.history) == 4 and st.n_updates == K + 4
    assert nees < 22.46   # chi2(6) at 0.9995: the truth inside


def test_observations_mode_restarts_the_count_without_a_prior_term():
    s = _session("observations")
    widened = _widened(s.filter, np.random.default_rng(1))
    st, what = s._reacquisition_prior(widened)
    hp = st.history_prior
    assert hp.rows == 0 and hp.R.shape == (0, 6) and hp.n_observations == K and "after the burn" in what
    _, infos, _ = _fuse(s, st, 4)
    # the count check passes: the fit is tried at the fourth post-burn observation (here refused on
    # its own terms: four observations alone do not make its chi2 quadratic; the posterior stands)
    assert not any(i.refine_reason.startswith("history full") for i in infos)
    assert [i.refine_reason for i in infos[:3]] == ["too few observations"] * 3
    assert infos[3].refine_chi2 is not None


def test_the_suspension_under_process_noise_still_refuses_the_fit():
    for kw, flag in (({}, True), ({"suspend_refinement": True}, False)):
        s = _session("posterior", **kw)
        s.monitor.q_km2_s3, s.monitor.refinement_suspended = 1e-9, flag
        st, what = s._reacquisition_prior(_widened(s.filter, np.random.default_rng(1)))
        assert st.history == () and st.history_prior is None and what == ""
        _, infos, _ = _fuse(s, st, 4)
        assert all(i.refined is False and i.refine_reason.startswith("history full") for i in infos)
    # the process noise alone (no suspension) does not stop the re-acquisition prior
    s = _session("posterior")
    s.monitor.q_km2_s3 = 1e-9
    assert s._reacquisition_prior(_widened(s.filter, np.random.default_rng(1)))[0].history_prior is not None


def test_a_reacquisition_prior_survives_a_snapshot_and_the_monitor_says_where_it_came_from():
    for mode in ("posterior", "observations"):
        s = _session(mode)
        st, _ = s._reacquisition_prior(_widened(s.filter, np.random.default_rng(1)))
        back = decode_snapshot(encode_snapshot(Snapshot(st, {"x": 1}, "f" * 64, {}, 0.0))).state
        hp, hq = st.history_prior, back.history_prior
        assert (hq.t_s, hq.n_observations, hq.R.shape, hq.check_level) == (hp.t_s, hp.n_observations, hp.R.shape,
                                                                            hp.check_level)
        assert hp.check_level == (0.999 if mode == "posterior" else 0.0)
        np.testing.assert_array_equal(hq.R, hp.R)
        np.testing.assert_array_equal(hq.d, hp.d)
        np.testing.assert_array_equal(hq.x_ref, hp.x_ref)
    m = ModelMonitor()
    m.reacquired_at = 9
    v = m.record(m.assess(1.0))
    assert v.reacquired_at == 9 and v.as_json()["reacquired_at_update"] == 9
    r = ModelMonitor()
    r.restore(m.as_dict())
    assert r.reacquired_at == 9 and r.last.reacquired_at == 9
    old = {k: v for k, v in m.as_dict().items() if k != "reacquired_at"}   # a snapshot of an older version
    r2 = ModelMonitor()
    r2.restore(old)
    assert r2.reacquired_at is None
    m.reset()
    assert m.reacquired_at is None and ModelMonitor().record(ModelMonitor().assess(1.0)).reacquired_at is None


def test_no_reacquisition_without_a_history_keeping_schedule():
    _, _, sensor = _case()
    s = TrackingSession(Filter(FilterConfig(method="hpgm", n_particles=300), sensor), np.random.default_rng(3))
    st, what = s._reacquisition_prior(replace(_widened(s.filter, np.random.default_rng(1)), history=()))
    assert st.history_prior is None and what == ""


def test_a_reacquired_estimate_the_post_burn_observations_contradict_gives_way_to_them():
    """An estimate that was already wrong before the burn (the real sky's az/el 2027-02-19 seed 76):
    its prior and the post-burn observations fail the chi-square test together, and from the next
    update the refinement stands on the post-burn observations alone (same count)."""
    from hpgm_ros.filters.refine import NO_START_PASSED

    s = _session("posterior")
    w = _widened(s.filter, np.random.default_rng(1))
    shift = np.zeros(6)
    shift[:3] = 8.0 * SIGMA[:3] / np.sqrt(3.0)     # 8 sigma off the truth
    w = replace(w, mixture=GaussianMixture(np.ones(1), w.mixture.means + shift, w.mixture.covs),
                particles=w.particles + shift)
    st, _ = s._reacquisition_prior(w)
    s.monitor.reacquired_at, s.monitor.reacquired_t_s, s.monitor.refit_prior = K, w.t_s, "posterior"
    obs, _, _ = _case()
    rng, infos, rows = np.random.default_rng(4), [], []
    for o in obs[K:K + 5]:
        st, info = s.filter.update(st, o, rng)
        st = s._reacquisition_prior_refused(st, info)     # as the session does after every committed update
        infos.append(info)
        rows.append(st.history_prior.rows)
    assert infos[3].refine_reason == NO_START_PASSED and infos[3].refine_all_rejected   # the flag the session reads
    assert rows == [6, 6, 6, 0, 0] and s.monitor.refit_prior == "observations"
    assert st.history_prior.n_observations == K and st.history_prior.t_s == w.t_s
    assert not infos[4].refine_reason.startswith(NO_START_PASSED) and infos[4].refine_chi2 is not None
    # a prior the observations do not contradict is kept
    s2 = _session("posterior")
    w2 = _widened(s2.filter, np.random.default_rng(1))
    st2, _ = s2._reacquisition_prior(w2)
    s2.monitor.reacquired_t_s, s2.monitor.refit_prior = w2.t_s, "posterior"
    st2, infos2, _ = _fuse(s2, st2, 4)
    assert infos2[3].refined is True and s2._reacquisition_prior_refused(st2, infos2[3]) is st2


@pytest.mark.slow
def test_a_session_refits_again_after_a_10_mps_burn_it_reacquired():
    # docs/RESULTS.md, "The refit after a re-acquisition": the paper NRHO seed 1, 10 m/s across the
    # line of sight 117 s after update 9 (~16 s of CPU, mostly the PGM-II updates)
    from hpgm_ros.analysis.experiment import run_experiment

    r = run_experiment("nrho", "hpgm-refine", 1000, 1, max_observations=13, metric_samples=1000,
                       maneuver_at_s=48400.0, maneuver_dv_mps=(1.16, -9.93, 0.0))
    st = r["steps"]
    mon = [s["monitor"] for s in st]
    assert mon[9]["status"] == "maneuver" and "the refinement's prior is the re-acquired estimate (9 updates)" in mon[9]["action"]
    assert [m["reacquired_at_update"] for m in mon] == [None] * 9 + [10] * 4
    assert [m["refit_prior"] for m in mon[9:]] == ["posterior"] * 4
    assert [s["refine_reason"] for s in st[9:12]] == ["too few observations"] * 3
    assert st[12]["refined"] is True and all(s["consistent"] for s in st[9:])


def test_a_reacquisition_prior_takes_the_observations_pushed_out_of_a_full_history():
    # the fixed-lag fold (RefineStage, max_history) on top of the prior of no rows: each dropped
    # observation adds its two rows and its count; every update is still counted
    _, _, sensor = _case()
    cfg = FilterConfig(n_particles=300, refine=replace(FilterConfig().refine, max_history=4))
    s = TrackingSession(Filter(cfg, sensor), np.random.default_rng(3),
                        config=SessionConfig(monitor=MonitorConfig(refit_after_maneuver="observations")))
    st, _ = s._reacquisition_prior(_widened(s.filter, np.random.default_rng(1)))
    obs, _, _ = _case()
    rng, rows = np.random.default_rng(4), []
    for o in obs[K:K + 7]:
        st, info = s.filter.update(st, o, rng)
        rows.append((st.history_prior.rows, st.history_prior.n_observations, len(st.history)))
        assert not info.refine_reason.startswith("history full")
    assert rows == [(0, K, 1), (0, K, 2), (0, K, 3), (0, K, 4), (2, K + 1, 4), (4, K + 2, 4), (6, K + 3, 4)]


def test_the_catalog_rebuilds_a_track_only_when_no_prior_counts_its_missing_updates():
    from hpgm_ros.tracking.tracks import SessionTrack

    _, _, sensor = _case()
    tr = SessionTrack(Filter(FilterConfig(n_particles=300), sensor), np.random.SeedSequence(1))
    w = _widened(tr.session.filter, np.random.default_rng(1))
    for mode, lost in (("off", True), ("posterior", False), ("observations", False)):
        tr.session.monitor = ModelMonitor(MonitorConfig(refit_after_maneuver=mode))
        tr.session.state = tr.session._reacquisition_prior(w)[0]
        assert tr.history_lost(K) is lost, mode
    tr.session.state = w        # the whole history: nothing lost
    assert tr.history_lost(K) is False


def test_an_estimate_without_a_cholesky_factor_restarts_from_the_post_burn_observations():
    s = _session("posterior")
    w = _widened(s.filter, np.random.default_rng(1))
    P = w.mixture.covs[0].copy()
    P[5, :] = P[:, 5] = 0.0    # a degenerate axis (no GaussianMixture holds one: its moment match, stubbed)
    m = w.mixture.means[0]
    w = replace(w, mixture=SimpleNamespace(moment_match=lambda: (m, P)))
    st, what = s._reacquisition_prior(w)
    assert st.history_prior.rows == 0 and st.history_prior.n_observations == K and "after the burn" in what


def _shifted(s: TrackingSession, k_sigma: float) -> FilterState:
    """The re-acquired estimate ``k_sigma`` sigma off the truth in position (its NEES about the truth
    ~k_sigma^2), as the refinement's prior, the monitor's record set as the session sets it."""
    w = _widened(s.filter, np.random.default_rng(1))
    shift = np.zeros(6)
    shift[:3] = k_sigma * SIGMA[:3] / np.sqrt(3.0)
    w = replace(w, mixture=GaussianMixture(np.ones(1), w.mixture.means + shift, w.mixture.covs),
                particles=w.particles + shift)
    st, _ = s._reacquisition_prior(w)
    s.monitor.reacquired_at, s.monitor.reacquired_t_s, s.monitor.refit_prior = K, w.t_s, "posterior"
    return st


def test_a_prior_the_pooled_test_would_pass_is_refused_on_its_own_rows():
    """A re-acquired estimate 5 sigma off (prior NEES 37): its six rows dominate the pooled chi2 of
    the fit with four post-burn observations (accepted before this check), while their own chi2
    (26.7) fails chi2(6) at 0.999 (22.46): the fit is refused, the session falls back to the
    post-burn observations; with the check off (0) the fit stands on the prior, as before."""
    from hpgm_ros.filters.refine import PRIOR_REJECTED

    for level, refused in ((0.999, True), (0.0, False)):
        s = _session("posterior", refit_prior_level=level)
        st = _shifted(s, 5.0)
        assert st.history_prior.check_level == level
        obs, _, _ = _case()
        rng, infos, rows = np.random.default_rng(4), [], []
        for o in obs[K:K + 4]:
            st, info = s.filter.update(st, o, rng)
            st = s._reacquisition_prior_refused(st, info)
            infos.append(info)
            rows.append(st.history_prior.rows)
        last = infos[3]
        if refused:
            assert last.refined is False and last.refine_reason.startswith(PRIOR_REJECTED), last.refine_reason
            assert last.refine_prior_chi2 > 22.46 and not last.refine_all_rejected
            assert rows == [6, 6, 6, 0] and s.monitor.refit_prior == "observations"
        else:
            assert last.refined is True and last.refine_prior_chi2 is None and rows == [6] * 4
    with pytest.raises(ValueError, match="refit_prior_level"):
        MonitorConfig(refit_prior_level=1.0)


def test_a_fit_that_did_not_converge_keeps_the_reacquisition_prior():
    """Starts that merely did not converge are no evidence against the prior: the reason reads the
    same, the structured flag says no start was rejected, and the session keeps the prior."""
    from hpgm_ros.filters.refine import NO_START_PASSED

    s = _session("posterior")
    st = _shifted(s, 8.0)
    info = SimpleNamespace(refined=False, refine_reason=NO_START_PASSED, refine_all_rejected=False,
                           refine_prior_chi2=None, index=K + 4)
    new = replace(st, history=tuple(_case()[0][K:K + 4]))
    assert s._reacquisition_prior_refused(new, info) is new and s.monitor.refit_prior == "posterior"
    # and the fit itself: one iteration from every start converges nowhere
    cfg = FilterConfig(n_particles=300, refine=replace(FilterConfig().refine, max_iterations=1,
                                                       max_iterations_undecided=1))
    s1 = TrackingSession(Filter(cfg, s.filter.sensor), np.random.default_rng(3),
                         config=SessionConfig(monitor=MonitorConfig()))
    st1 = _shifted(s1, 8.0)
    obs, _, _ = _case()
    rng = np.random.default_rng(4)
    for o in obs[K:K + 4]:
        st1, info1 = s1.filter.update(st1, o, rng)
        st1 = s1._reacquisition_prior_refused(st1, info1)
    assert info1.refine_reason == NO_START_PASSED and not info1.refine_all_rejected
    assert st1.history_prior is not None and st1.history_prior.rows == 6 and s1.monitor.refit_prior == "posterior"


def test_a_prior_of_no_rows_does_not_count_in_the_thinning():
    # 200 updates before the burn, the post-burn observations alone in the fit: no thinning (which
    # counts the observations the fit sees) at its fourth observation
    s = _session("observations")
    w = replace(_widened(s.filter, np.random.default_rng(1)), n_updates=200)
    st, _ = s._reacquisition_prior(w)
    assert st.history_prior.rows == 0 and st.history_prior.n_observations == 200
    obs, _, _ = _case()
    rng, reasons = np.random.default_rng(4), []
    for o in obs[K:K + 4]:
        st, info = s.filter.update(st, o, rng)
        reasons.append(info.refine_reason)
    assert reasons[:3] == ["too few observations"] * 3 and not reasons[3].startswith("thinned"), reasons


def test_a_reacquisition_with_nothing_to_stand_on_clears_the_record_of_an_earlier_one():
    s = _session("off")
    s.monitor.reacquired_at, s.monitor.reacquired_t_s, s.monitor.refit_prior = 5, 100.0, "posterior"
    s._note_reacquisition("", SimpleNamespace(index=9), None, 200.0)
    assert (s.monitor.reacquired_at, s.monitor.reacquired_t_s, s.monitor.refit_prior) == (None, None, None)
    hp = SimpleNamespace(rows=6)
    s._note_reacquisition("; the refinement's prior ...", SimpleNamespace(index=9), hp, 200.0)
    assert (s.monitor.reacquired_at, s.monitor.reacquired_t_s, s.monitor.refit_prior) == (9, 200.0, "posterior")
