"""The model-adequacy monitor (tracking/monitor.py), the truth's manoeuvre (scenarios/maneuver.py) and
their place in the session, the experiment JSON and the tracker's /diagnostics."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hpgm_ros.analysis.experiment import cov_ratio_to_batch, run_experiment
from hpgm_ros.scenarios.maneuver import ImpulsiveManeuver, parse_dv_mps
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.tracking.monitor import (
    MONITOR_STATUSES,
    ModelMonitor,
    MonitorConfig,
    MonitorVerdict,
    snc_start_covariance,
    velocity_covariance,
    widen_state,
)
from hpgm_ros.tracking.session import SessionConfig


def _feed(monitor: ModelMonitor, d2s) -> list[MonitorVerdict]:
    return [monitor.record(monitor.assess(float(d))) for d in d2s]


# ------------------------------------------------------------------------------ the statistic
def test_false_alarm_fraction_on_consistent_innovations_is_near_nominal():
    rng = np.random.default_rng(20)
    cfg = MonitorConfig(react=False)
    d2 = np.sum(rng.standard_normal((40000, 2)) ** 2, axis=1)      # chi-square(2): a consistent filter
    out = _feed(ModelMonitor(cfg), d2)
    frac = np.mean([v.status != "ok" for v in out])
    nominal = cfg.false_alarm + cfg.single_false_alarm             # the union of the two tests, at most
    assert 0.4 * nominal < frac < 1.3 * nominal, frac
    # each test alone at its own level: the window p-values are uniform, the single-update ones too
    p = np.array([v.p_value for v in out[cfg.window:]])
    assert abs(np.mean(p < 0.1) - 0.1) < 0.01 and abs(np.mean(p < 0.01) - 0.01) < 0.003
    assert all(v.window_n == cfg.window and v.dof == 2 * cfg.window for v in out[cfg.window:])


def test_a_bias_is_a_model_mismatch_within_the_window_and_a_jump_is_a_maneuver():
    rng = np.random.default_rng(3)
    ok = np.sum(rng.standard_normal((10, 2)) ** 2, axis=1)
    biased = np.sum((rng.standard_normal((6, 2)) + [2.0, 2.0]) ** 2, axis=1)   # 2.8 sigma off: mean d2 = 10
    out = _feed(ModelMonitor(MonitorConfig(react=False)), np.concatenate([ok, biased]))
    assert all(v.status == "ok" for v in out[:10])
    first = next(i for i, v in enumerate(out) if v.status != "ok")
    assert 10 <= first < 14 and out[first].status == "model_mismatch"
    # one innovation far outside after a consistent run: abrupt, a manoeuvre ...
    m = ModelMonitor()
    v = _feed(m, list(ok) + [80.0])[-1]
    assert v.status == "maneuver" and v.innovation_d2 == 80.0 and v.innovation_p_value == pytest.approx(np.exp(-40))
    # ... but not after a window that had already drifted: that is the model
    v = _feed(ModelMonitor(), [9.0, 10.0, 11.0, 80.0])[-1]
    assert v.status == "model_mismatch"
    # ... nor right after a reaction (the window restarted: no run of consistent ones yet)
    m = ModelMonitor()
    _feed(m, ok)
    m.record(m.assess(20.0), reacted=True)
    assert m.assess(80.0).status == "model_mismatch"
    _feed(m, [1.0, 2.0, 1.5])
    assert m.assess(80.0).status == "maneuver"
    # no prediction (PGM-II): ok, the window so far
    m = ModelMonitor()
    assert m.assess(None).as_json() == {"status": "ok", "statistic": 0.0, "p_value": 1.0, "window_n": 0, "dof": 0,
                                        "innovation_d2": None, "innovation_p_value": None, "action": "",
                                        "q_km2_s3": 0.0, "innovation_sigma_arcsec": None, "maneuver_test": None,
                                        "innovation_white": None, "trend_test": None, "nominal_trial": False,
                                        "process_noise_withdrawn": False, "reacquired_at_update": None,
                                        "refit_prior": None}
    assert set(MONITOR_STATUSES) == {"ok", "model_mismatch", "maneuver"}


def test_process_noise_from_the_innovation_excess_only_grows_and_a_reaction_restarts_the_window():
    m = ModelMonitor()
    v = m.assess(27.0)  # d2 27: 5 sigma of excess angle
    miss = 4e5 * m.excess_miss_rad(v, 7.27e-6)
    assert miss == pytest.approx(4e5 * 7.27e-6 * 5.0)
    q = m.raise_process_noise(miss, 2400.0)
    # the smallest white-acceleration q whose one-interval position variance q dt^3 / 3 per axis is
    # the excess over both angles split between them, miss^2 / 2
    assert q == pytest.approx(1.5 * miss**2 / 2400.0**3)
    assert q * 2400.0**3 / 3.0 == pytest.approx(0.5 * miss**2)
    # a later alarm predicted with q in force: its excess is on top of q; one predicted at the
    # nominal model (a trial) is the whole need, which never lowers q
    assert m.raise_process_noise(miss / 10, 2400.0) == pytest.approx(q * 1.01)
    q = m.q_km2_s3
    assert m.raise_process_noise(miss / 10, 2400.0, nominal=True) == q
    m.record(v, reacted=True)
    assert m.assess(1.0).window_n == 1 and m.last.q_km2_s3 == q
    m.refinement_suspended = True
    saved = m.as_dict()
    back = ModelMonitor()
    back.restore(saved)
    assert back.as_dict() == saved and back.q_km2_s3 == q and back.refinement_suspended
    m.reset()
    assert m.q_km2_s3 == 0.0 and not m.refinement_suspended and m.assess(1.0).window_n == 1


def test_even_dof_chi2_tail_matches_scipy():
    from scipy.stats import chi2

    from hpgm_ros.tracking.monitor import chi2_sf_even
    for dof in (2, 4, 8):
        for x in (0.0, 0.5, 3.0, 13.8, 40.0, 300.0):
            assert chi2_sf_even(x, dof) == pytest.approx(chi2.sf(x, dof), rel=1e-10, abs=1e-300)
    assert chi2_sf_even(np.inf, 8) == 0.0


def test_snc_start_covariance_propagates_freely_into_the_white_acceleration_covariance():
    q, dt = 3e-12, 2400.0
    Q0 = snc_start_covariance(q, dt)
    phi = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    want = q * np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(3))
    assert np.allclose(phi @ Q0 @ phi.T, want, rtol=1e-12, atol=0)
    assert np.linalg.eigvalsh(Q0).min() > 0.0


def test_widen_state_adds_the_covariance_to_components_and_particles():
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.filters.stages import FilterState

    rng = np.random.default_rng(1)
    P = np.diag([100.0, 100.0, 100.0, 1e-4, 1e-4, 1e-4])
    mix = GaussianMixture.from_components([1.0], np.zeros((1, 6)), P[None])
    st = FilterState(0.0, 3, mix.sample(200000, rng), np.zeros(200000, int), mix, history=("x",))
    Q = velocity_covariance(0.02)
    new = widen_state(st, Q, np.random.default_rng(2))
    assert np.allclose(new.mixture.covs[0], P + Q) and new.history == ("x",)
    C, T = np.cov(new.particles, rowvar=False), P + Q
    d = np.sqrt(np.diag(T))
    assert np.max(np.abs(C - T) / np.outer(d, d)) < 0.015      # sampling error of 2e5 draws: ~0.003


def test_cov_ratio_to_batch_is_the_smallest_generalised_eigenvalue():
    B = np.diag([1e10, 1e4, 1.0, 1e-2, 1e-6, 1e-9])
    assert cov_ratio_to_batch(B, B) == pytest.approx(1.0)
    A = B.copy()
    A[4, 4] *= 0.25
    assert cov_ratio_to_batch(A, B) == pytest.approx(0.25)
    R = np.linalg.qr(np.random.default_rng(0).standard_normal((6, 6)))[0]
    B2 = R @ np.diag([1e4, 1e2, 1.0, 1e-1, 1e-2, 1e-3]) @ R.T     # correlated (a rotation loses 1e-19 scales)
    assert cov_ratio_to_batch(4.0 * B2, B2) == pytest.approx(4.0, rel=1e-6)
    assert np.isnan(cov_ratio_to_batch(np.full((6, 6), np.nan), B))


# ------------------------------------------------------------------------------ the manoeuvre
def test_a_maneuver_changes_the_truth_after_its_epoch_only():
    base = build_scenario("nrho", seed=1)
    t_b = 0.5 * (base.observations[5].t_s + base.observations[6].t_s)
    man = ImpulsiveManeuver.from_mps(t_b, (1.0, -10.0, 0.0))
    sc = build_scenario("nrho", seed=1, maneuver=man)
    t_before = np.linspace(0.0, t_b, 50)
    assert np.array_equal(sc.truth_eci(t_before), base.truth_eci(t_before))
    dv = np.array(man.dv_km_s)
    jump = sc.truth_eci(t_b + 1e-3) - base.truth_eci(t_b + 1e-3)
    assert np.allclose(jump[3:], dv, atol=1e-6 * np.linalg.norm(dv)) and np.linalg.norm(jump[:3]) < 1e-4
    late = sc.truth_eci(t_b + 600.0) - base.truth_eci(t_b + 600.0)     # free drift dv * dt over 10 min
    assert np.linalg.norm(late[:3]) == pytest.approx(np.linalg.norm(dv) * 600.0, rel=0.02)
    k = sum(o.t_s <= t_b for o in base.observations)
    assert sc.observations[:k] == base.observations[:k]
    assert len(sc.observations) == len(base.observations)
    assert all(not np.array_equal(a.z, b.z) for a, b in zip(sc.observations[k:], base.observations[k:], strict=True))
    assert sc.events["maneuver_t_s"] == t_b and sc.events["maneuver_dv_y_mps"] == -10.0
    assert parse_dv_mps("1, -10,0") == (1.0, -10.0, 0.0)
    with pytest.raises(ValueError):
        parse_dv_mps("1,2")
    with pytest.raises(ValueError, match="outside"):
        build_scenario("nrho", seed=1, maneuver=ImpulsiveManeuver(1e9, (0.0, 0.0, 0.0)))


def test_a_maneuver_in_the_real_sky_is_a_gcrs_delta_v_on_the_ephemeris_truth():
    kw = dict(seed=1, frames="iers", epoch_utc="2027-01-21T22:00:00Z", dynamics="ephemeris")
    base = build_scenario("nrho", **kw)
    t_b = 0.5 * (base.observations[3].t_s + base.observations[4].t_s)
    sc = build_scenario("nrho", maneuver=ImpulsiveManeuver.from_mps(t_b, (0.0, 0.0, 5.0)), **kw)
    t = np.linspace(0.0, t_b, 20)
    assert np.array_equal(sc.truth_eci(t), base.truth_eci(t))
    jump = sc.truth_eci(t_b + 1e-3) - base.truth_eci(t_b + 1e-3)
    assert np.allclose(jump[3:], [0.0, 0.0, 5e-3], atol=1e-9)
    assert np.linalg.norm((sc.truth_eci(t_b + 600.0) - base.truth_eci(t_b + 600.0))[:3]) == pytest.approx(3.0, rel=1e-3)
    k = sum(o.t_s <= t_b for o in base.observations)
    assert sc.observations[:k] == base.observations[:k] and sc.observations[k:] != base.observations[k:]


# ------------------------------------------------------------------------------ experiment + session
def test_experiment_steps_carry_the_monitor_and_an_ok_monitor_changes_nothing():
    kw = dict(max_observations=4, metric_samples=200)
    on = run_experiment("nrho", "hpgm-refine", 300, 2, **kw)
    off = run_experiment("nrho", "hpgm-refine", 300, 2, session_config=SessionConfig(monitor=MonitorConfig(react=False)),
                         **kw)
    for s in on["steps"]:
        assert {"status", "statistic", "p_value"} <= set(s["monitor"]) and s["monitor"]["status"] in MONITOR_STATUSES
        assert 0.0 <= s["monitor"]["p_value"] <= 1.0 and s["monitor"]["statistic"] >= 0.0
        assert s["cov_ratio_to_batch_min"] > 0.0
    assert on["monitor"]["n_model_mismatch"] == on["monitor"]["n_maneuver"] == 0   # a correct model, this seed
    assert [s["monitor"]["innovation_d2"] is None for s in on["steps"]] == [True, True, False, False]
    # the whitened innovation of every monitored update, the drift test's key in every step (None
    # until the window has more innovations than the drift basis has functions)
    assert [s["monitor"]["innovation_white"] is None for s in on["steps"]] == [True, True, False, False]
    assert all(len(s["monitor"]["innovation_white"]) == 2 for s in on["steps"][2:])
    assert all("trend_test" in s["monitor"] for s in on["steps"])

    def strip(steps):
        return [{k: v for k, v in s.items() if k not in ("runtime_s", "metrics_runtime_s")} for s in steps]

    assert strip(on["steps"]) == strip(off["steps"])                   # no alarm: bit-identical without reactions
    assert on["maneuver"] is None


@pytest.mark.slow
def test_a_large_maneuver_is_detected_at_the_next_observation_and_reacquired():
    sc = build_scenario("nrho", seed=1)
    t = [o.t_s for o in sc.observations]
    t_b = t[4] + 60.0                 # just after update 5; perpendicular to the line of sight (docs/RESULTS.md)
    r = run_experiment("nrho", "hpgm-refine", 1000, 1, max_observations=8, metric_samples=1000,
                       maneuver_at_s=t_b, maneuver_dv_mps=(11.6, -99.3, 0.0))
    mon = [s["monitor"] for s in r["steps"]]
    assert r["maneuver"]["dv_mps"] == pytest.approx([11.6, -99.3, 0.0]) and r["maneuver"]["frame"] == "paper ECI"
    assert [m["status"] for m in mon[:5]] == ["ok"] * 5
    assert mon[5]["status"] == "maneuver" and "re-acquired" in mon[5]["action"]
    assert all(m["status"] == "ok" for m in mon[6:])
    assert all(s["consistent"] for s in r["steps"][5:])


# ------------------------------------------------------------------------------ /diagnostics
def test_tracker_diagnostics_warn_when_the_monitor_is_not_ok():
    pytest.importorskip("diagnostic_msgs")
    from diagnostic_msgs.msg import DiagnosticStatus

    from hpgm_ros.filters.hpgm import Filter, FilterConfig
    from hpgm_ros.nodes.tracker.diagnostics import tracker_statuses
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    session = TrackingSession(Filter(FilterConfig(n_particles=200), AzElModel()), np.random.default_rng(0))
    kw = dict(n_publishers=1, topic="hpgm/observations", method="hpgm-refine", particles=200, age_s=0.0,
              stale_after_s=0.0, fuse=(), n_truth=0, gate_probability=0.0)

    def model(status):
        (st,) = [x for x in tracker_statuses("/tracker", status, **kw) if x.name == "/tracker: model"]
        return st, {v.key: v.value for v in st.values}

    st, vals = model(session.status())
    assert st.level == DiagnosticStatus.OK and vals["status"] == "ok"
    bad = MonitorVerdict("model_mismatch", 41.0, 1.2e-5, 4, 30.0, 3e-7, action="process noise q = 1e-9", q_km2_s3=1e-9)
    st, vals = model(dataclasses.replace(session.status(), monitor=bad))
    assert st.level == DiagnosticStatus.WARN and "model_mismatch" in st.message and "41" in st.message
    assert vals["status"] == "model_mismatch" and float(vals["p_value"]) == pytest.approx(1.2e-5)
    st, _ = model(dataclasses.replace(session.status(), monitor=MonitorVerdict("ok", 3.0, 0.9, 4, q_km2_s3=1e-9)))
    assert st.level == DiagnosticStatus.OK and "widened" in st.message
    session.close()


def test_experiment_command_line_takes_a_negative_delta_v_and_refuses_half_a_manoeuvre(capsys):
    import argparse

    from hpgm_ros.commands import experiment as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    args = p.parse_args(["--maneuver-at-s", "48400", "--maneuver-dv-mps", "-1,0,2.5e-1", "--quiet"])
    assert args.maneuver_at_s == 48400.0 and args.maneuver_dv_mps == (-1.0, 0.0, 0.25)
    with pytest.raises(SystemExit):
        p.parse_args(["--maneuver-dv-mps", "1,2"])
    assert cmd.run(p.parse_args(["--maneuver-at-s", "5", "--quiet"])) == 2
    assert "together" in capsys.readouterr().err


def test_a_restored_monitor_keeps_its_last_verdict():
    # a tracker resumed after a model_mismatch still reports it (and the widened model) on
    # /diagnostics until its next update, instead of "no update yet"
    m = ModelMonitor()
    _feed(m, [1.0, 0.5])
    v = m.assess(40.0)
    assert v.status == "model_mismatch"
    m.raise_process_noise(4e5 * m.excess_miss_rad(v, 7.27e-6), 2400.0)
    m.record(dataclasses.replace(v, action="process noise"), reacted=True)
    back = ModelMonitor()
    back.restore(m.as_dict())
    assert back.last == m.last and back.last.status == "model_mismatch" and back.last.q_km2_s3 > 0.0
    assert back.assess(1.0) == m.assess(1.0)                             # the window continues identically
    fresh = ModelMonitor()
    fresh.restore({"window": [1.0], "q_km2_s3": 0.0})                   # a snapshot written before the verdict was kept
    assert fresh.last is None and fresh.assess(1.0).window_n == 2
    fresh.restore({"window": [], "last": {"status": "bogus"}})          # a malformed verdict is not restored
    assert fresh.last is None


def test_the_update_run_again_after_an_alarm_draws_what_the_first_attempt_drew():
    # the reaction re-runs the update from the previous posterior, generator included: the stream
    # is consumed once per committed update (as by a session whose model was widened beforehand),
    # not once for the discarded attempt and again for the one kept
    from hpgm_ros.astro.frames import FrameModel, Site
    from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    class Scripted(Filter):
        """One Gaussian whose mean is the number drawn; the scripted innovation d2 per call."""

        def __init__(self, d2s):
            super().__init__(FilterConfig(method="hpgm", n_particles=100), AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))
            self.d2s, self.draws = list(d2s), []

        def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
            u = float(rng.random())
            self.draws.append(u)
            k = state.n_updates + 1
            mix = GaussianMixture(np.ones(1), np.full((1, 6), 4e5 * (1.0 + u)), np.eye(6)[None] * 1e2)
            return (FilterState(meas.t_s, k, None, None, mix, False),
                    StepInfo(meas.t_s, k, "pgm1", 1, 0.0, gate_d2=self.d2s.pop(0)))

    def run(d2s):
        filt = Scripted(d2s)
        s = TrackingSession(filt, np.random.default_rng(5), metrics_rng=np.random.default_rng(6))
        for t in (100.0, 2500.0, 4900.0):
            s.submit(AnglesMeasurement(t, (0.5, 0.3), (1e-5, 1e-5)), 1.0e9 + t)
        out = []
        while (r := s.process_next(float("inf"))) is not None:
            out.append(r)
        s.close()
        return s, filt, out

    alarm, fa, ra = run([None, 1.0, 50.0, 1.0])     # update 3 alarms, its run again is consistent
    quiet, fq, rq = run([None, 1.0, 1.0])
    assert ra[-1].monitor.status == "model_mismatch" and "run again" in ra[-1].monitor.action
    assert rq[-1].monitor.status == "ok"
    assert len(fa.draws) == 4 and fa.draws[3] == fa.draws[2] == fq.draws[2]
    assert alarm.rng.bit_generator.state == quiet.rng.bit_generator.state
    st = alarm.monitor_status()   # what track, the catalog and the nodes report
    assert st["status"] == "model_mismatch" and st["n_model_mismatch"] == 1 and st["q_km2_s3"] > 0.0
    assert {k: st[k] for k in ("status", "statistic", "p_value")} == {
        k: ra[-1].monitor.as_json()[k] for k in ("status", "statistic", "p_value")}
    assert quiet.monitor_status()["status"] == "ok" and quiet.monitor_status()["n_model_mismatch"] == 0


def test_the_excess_miss_is_measured_in_the_innovation_sigma_not_the_measurement_sigma():
    # d2 is nu^T S^-1 nu with S = Pzz + R: a d2 of 38 with sqrt(S) = 3 sigma is a miss 3x larger
    m = ModelMonitor()
    sigma = 7.27e-6
    narrow = m.assess(38.0)                          # no innovation sigma known: the measurement sigma
    wide = m.assess(38.0, sigma_rad=3.0 * sigma)
    assert m.excess_miss_rad(narrow, sigma) == pytest.approx(sigma * 6.0)
    assert m.excess_miss_rad(wide, sigma) == pytest.approx(3.0 * sigma * 6.0)
    assert wide.as_json()["innovation_sigma_arcsec"] == pytest.approx(3.0 * sigma * 206264.806, rel=1e-6)


# ------------------------------------------------------------------------------ the impulsive-manoeuvre GLR
_RANGE_KM, _DT_S = 398_000.0, 2283.0           # the paper NRHO mid-pass: range and cadence
_SIGMA_RAD = 1.5 / 206264.806                   # its 1.5 arcsec noise


def _geometry_innovations(rng, n, dv_km_s=None, t_burn=None, sigma=_SIGMA_RAD):
    """``n`` updates every ``_DT_S`` of an object at ``_RANGE_KM`` along x seen from the origin
    (the sky axes y, z): white innovations of covariance sigma^2 I plus, after ``t_burn``, the
    free-motion angular offset of ``dv_km_s``."""
    from hpgm_ros.tracking.monitor import Innovation

    H = np.zeros((2, 6))
    H[0, 1] = H[1, 2] = 1.0 / _RANGE_KM
    S = sigma**2 * np.eye(2)
    out = []
    for i in range(1, n + 1):
        t0, t1 = (i - 1) * _DT_S, i * _DT_S
        nu = sigma * rng.standard_normal(2)
        if dv_km_s is not None and t1 > t_burn:
            nu = nu + H[:, :3] @ (np.asarray(dv_km_s) * (t1 - t_burn))
        out.append(Innovation(t0, t1, tuple(nu), tuple(map(tuple, S)), tuple(map(tuple, H))))
    return out


def _feed_innovations(monitor, innovations):
    out = []
    for inn in innovations:
        nu, S = np.asarray(inn.nu), np.asarray(inn.S)
        d2 = float(nu @ np.linalg.solve(S, nu))
        out.append(monitor.record(monitor.assess(d2, float(np.sqrt(S[0, 0])), inn), innovation=inn))
    return out


def test_impulse_glr_is_chi2_under_no_burn_and_equals_d2_for_one_update():
    from scipy.stats import chi2 as chi2_dist

    from hpgm_ros.tracking.monitor import impulse_glr

    rng = np.random.default_rng(7)
    inns = _geometry_innovations(rng, 3 * 4000)
    stats = []
    for k in range(0, len(inns), 3):
        stat, dof, _ = impulse_glr(inns[k:k + 3], inns[k].t_prev_s + 0.5 * _DT_S)
        assert dof == 2   # a fixed line of sight: the delta-v along it is not seen
        stats.append(stat)
    stats = np.array(stats)
    for q in (0.9, 0.99):   # the GLR over three updates is chi-square(rank) without a burn
        assert abs(np.mean(stats > chi2_dist.ppf(q, 2)) - (1 - q)) < 4 * np.sqrt(q * (1 - q) / stats.size)
    one = inns[0]
    stat, dof, _ = impulse_glr([one], 0.5 * _DT_S)
    nu, S = np.asarray(one.nu), np.asarray(one.S)
    assert dof == 2 and stat == pytest.approx(float(nu @ np.linalg.solve(S, nu)))


def test_the_glr_finds_a_burn_the_single_innovation_cannot_and_not_one_that_is_not_there():
    from hpgm_ros.tracking.monitor import impulse_glr

    cfg = MonitorConfig(react=False)
    # no burn: no manoeuvre verdict in 1500 consistent updates (nominal rate <= 2e-7 per update)
    mon = ModelMonitor(cfg)
    out = _feed_innovations(mon, _geometry_innovations(np.random.default_rng(8), 1500))
    assert sum(v.status == "maneuver" for v in out) == 0
    import json

    back = ModelMonitor(cfg)   # a resumed session keeps the innovations the GLR looks back over
    back.restore(json.loads(json.dumps(mon.as_dict())))
    assert list(back._recent) == list(mon._recent) and len(mon._recent) == cfg.glr_updates + cfg.window - 1
    assert np.mean([v.status != "ok" for v in out]) < 3 * (cfg.false_alarm + cfg.single_false_alarm)
    # 3 m/s across the line of sight, 117 s after update 4: 3.4 arcsec (2.2 sigma) at the next
    # observation, too small for one innovation; then 4.6 sigma (a model_mismatch alone), 6.9 sigma:
    # the one-innovation manoeuvre test is blocked by the window that drifted, the GLR (whose
    # updates before the burn were consistent) has it within three updates
    t_b = 4 * _DT_S + 117.0
    dv = np.array([0.0, 3e-3, 0.0])
    hits = []
    for seed in range(20):
        out = _feed_innovations(ModelMonitor(cfg), _geometry_innovations(np.random.default_rng(100 + seed), 8, dv, t_b))
        assert all(v.status == "ok" for v in out[:4])
        first = next((i for i, v in enumerate(out) if v.status == "maneuver"), None)
        hits.append(first)
        if first is not None:
            assert out[first].glr_fired or out[first].innovation_d2 > 32.2
    assert sum(h is not None and h <= 6 for h in hits) >= 18, hits   # updates 5-7: within 3 of the burn
    assert sum(h == 4 for h in hits) <= 2, hits                       # the first one alone rarely sees it
    # the delta-v estimate: the burn itself, within its noise (the candidate burn at mid-interval)
    inns = _geometry_innovations(np.random.default_rng(0), 8, dv, t_b)
    stat, dof, dv_hat = impulse_glr(inns[4:7], 4.5 * _DT_S)
    assert dof == 2 and abs(dv_hat[1] - 3e-3) < 1e-3 and abs(dv_hat[0]) == 0.0


def test_a_burn_the_glr_finds_over_several_updates_is_reacquired_by_the_session():
    from hpgm_ros.astro.frames import FrameModel, Site
    from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    sigma, t_b = 1e-5, 8000.0
    times = (100.0, 2500.0, 4900.0, 7300.0, 9700.0, 12100.0, 14500.0)
    mean = np.array([3.0e5, 2.0e5, 1.0e5, 0.0, 0.0, 0.0])
    direction = np.array([0.0, 0.6, -0.8])

    class Scripted(Filter):
        """One fixed Gaussian; innovations: white-free before t_b, the exact free-motion signature of a
        burn after it, scaled so that the first one after the burn has d2 = 2 (then 11.6, 29.2: no
        single one is an alarm before the third, so no reaction clears the GLR's look-back)."""

        def __init__(self):
            super().__init__(FilterConfig(method="hpgm", n_particles=100), AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))
            self.widened = []

        def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
            rng.random()
            k = state.n_updates + 1
            self.widened.append(float(np.trace(state.mixture.covs[0])) if state.mixture is not None else None)
            mix = GaussianMixture(np.ones(1), mean[None], np.eye(6)[None] * 1e2)
            H = np.asarray(self.sensor_for(meas).jacobian(mean, meas.t_s))
            H1 = H @ np.vstack((1700.0 * np.eye(3), np.eye(3))) @ direction
            scale = np.sqrt(2.0) * sigma / np.linalg.norm(H1)        # km/s: d2 = 2 at the first update after
            if meas.t_s > t_b:
                nu = H @ np.concatenate(((meas.t_s - t_b) * direction, direction)) * scale
            else:
                nu = np.array([sigma, 0.0])
            S = sigma**2 * np.eye(2)
            d2 = None if k == 1 else float(nu @ nu) / sigma**2
            inn = None if k == 1 else (tuple(nu), tuple(map(tuple, S)))
            return (FilterState(meas.t_s, k, None, None, mix, False),
                    StepInfo(meas.t_s, k, "pgm1", 1, 0.0, gate_d2=d2, gate_sigma_rad=sigma, gate_innovation=inn))

    filt = Scripted()
    s = TrackingSession(filt, np.random.default_rng(5), metrics_rng=np.random.default_rng(6))
    for t in times:
        s.submit(AnglesMeasurement(t, (0.5, 0.3), (sigma, sigma)), 1.0e9 + t)
    out = []
    while (r := s.process_next(float("inf"))) is not None:
        out.append(r)
    s.close()
    v = [r.monitor for r in out]
    assert [x.status for x in v[:6]] == ["ok"] * 6
    assert v[4].innovation_d2 == pytest.approx(2.0) and v[5].innovation_d2 == pytest.approx(2 * (4100 / 1700) ** 2)
    assert v[6].innovation_d2 == pytest.approx(2 * (6500 / 1700) ** 2)        # 29.2 < 32.2: not one alone
    assert v[6].status == "maneuver" and v[6].glr_fired and "GLR" in v[6].action and "run again" in v[6].action
    assert v[6].glr_updates == 3 and v[6].glr_t_burn_s == pytest.approx(0.5 * (7300.0 + 9700.0))
    dv_true = direction * np.sqrt(2.0) * sigma / np.linalg.norm(
        np.asarray(filt.sensor_for(AnglesMeasurement(9700.0, (0.5, 0.3), (sigma, sigma))).jacobian(mean, 9700.0))
        @ np.vstack((1700.0 * np.eye(3), np.eye(3))) @ direction)
    assert np.linalg.norm(v[6].glr_dv_km_s) == pytest.approx(np.linalg.norm(dv_true), rel=0.35)
    # the update run again started from the prior widened by that burn (sigma 2 |dv| per axis), carried
    # freely from 8500 s to the previous update (12100 s), the burn time uniform over its 2400 s
    sv = 2.0 * np.linalg.norm(v[6].glr_dv_km_s)
    assert filt.widened[-1] - filt.widened[-2] == pytest.approx(3 * sv**2 * (3600.0**2 + 2400.0**2 / 12 + 1), rel=1e-6)
    assert s.monitor_status()["status"] == "maneuver" and s.monitor_status()["n_maneuver"] == 1


@pytest.mark.slow
def test_a_10_mps_mid_pass_burn_is_a_maneuver_at_the_next_observation_and_1_mps_is_not_seen():
    # docs/RESULTS.md, "Manoeuvres": 117 s after update 9 of the paper NRHO, across the line of sight
    kw = dict(max_observations=12, metric_samples=2000, maneuver_at_s=48400.0)
    big = run_experiment("nrho", "hpgm-refine", 2000, 1, maneuver_dv_mps=(1.16, -9.93, 0.0), **kw)
    mon = [s["monitor"] for s in big["steps"]]
    assert [m["status"] for m in mon[:9]] == ["ok"] * 9                         # no false alarm before it
    assert mon[9]["status"] == "maneuver" and "re-acquired" in mon[9]["action"]  # the first observation after
    assert all(m["status"] == "ok" for m in mon[10:]) and all(s["consistent"] for s in big["steps"][9:])
    assert big["session"]["custody_resets"] == 0
    # 1 m/s: 1.2 arcsec at the next observation against sqrt(S) ~ 1.8 arcsec (lambda ~ 0.4): no test sees it
    small = run_experiment("nrho", "hpgm-refine", 2000, 1, maneuver_dv_mps=(0.116, -0.993, 0.0), **kw)
    assert all(s["monitor"]["status"] == "ok" for s in small["steps"])


def test_inflate_state_scales_components_and_particle_groups_about_their_means_without_draws():
    from hpgm_ros.filters.hpgm import FilterState
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.tracking.monitor import inflate_state

    rng = np.random.default_rng(4)
    means = np.array([[1e5, 0, 0, 0, 0, 0], [2e5, 0, 0, 0, 0, 0]], dtype=float)
    covs = np.stack([np.eye(6) * 4.0, np.eye(6) * 9.0])
    mix = GaussianMixture.from_components([0.3, 0.7], means, covs)
    labels = rng.integers(0, 2, 500)
    particles = means[labels] + rng.standard_normal((500, 6)) * np.sqrt(np.array([4.0, 9.0]))[labels, None]
    st = FilterState(10.0, 3, particles, labels, mix, False)
    state = rng.bit_generator.state
    out = inflate_state(st, 8.0)
    assert rng.bit_generator.state == state
    np.testing.assert_allclose(out.mixture.covs, 8.0 * covs, rtol=1e-9)
    np.testing.assert_allclose(out.mixture.means, means)
    g = np.stack([particles[labels == k].mean(axis=0) for k in range(2)])   # each label group's own mean
    np.testing.assert_allclose(out.particles - g[labels], np.sqrt(8.0) * (particles - g[labels]), atol=1e-6)
    for k in range(2):   # each group keeps its mean and widens: not moved about the mixture's means
        np.testing.assert_allclose(out.particles[labels == k].mean(axis=0), g[k], rtol=1e-12, atol=1e-6)
    # a reported mixture smoothed toward its mean (kernel shrinkage): the particles' groups are still
    # widened about their own means, not pushed apart along the spread of the mixture's means
    from hpgm_ros.filters.mixture import kernel_shrink

    shrunk = inflate_state(FilterState(10.0, 3, particles, labels, kernel_shrink(mix, 0.64), False), 8.0)
    np.testing.assert_allclose(shrunk.particles, out.particles, rtol=1e-12, atol=1e-6)


def test_a_mismatch_where_the_prediction_dominates_inflates_once_instead_of_adding_process_noise():
    from hpgm_ros.astro.frames import FrameModel, Site
    from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
    from hpgm_ros.filters.mixture import GaussianMixture
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.measurements import AzElModel
    from hpgm_ros.tracking.session import TrackingSession

    sigma = 1e-5

    class Scripted(Filter):
        def __init__(self, script):
            super().__init__(FilterConfig(method="hpgm", n_particles=100), AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))
            self.script, self.priors = list(script), []

        def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
            rng.random()
            k = state.n_updates + 1
            self.priors.append(None if state.mixture is None else float(np.trace(state.mixture.covs[0])))
            d2, s = self.script.pop(0)
            mix = GaussianMixture(np.ones(1), np.full((1, 6), 4e5), np.eye(6)[None] * 1e2)
            return (FilterState(meas.t_s, k, None, None, mix, False),
                    StepInfo(meas.t_s, k, "pgm1", 1, 0.0, gate_d2=d2, gate_sigma_rad=s))

    def run(script):
        filt = Scripted(script)
        s = TrackingSession(filt, np.random.default_rng(5), metrics_rng=np.random.default_rng(6))
        for t in (100.0, 2500.0, 4900.0, 7300.0):
            s.submit(AnglesMeasurement(t, (0.5, 0.3), (sigma, sigma)), 1.0e9 + t)
        out = []
        while (r := s.process_next(float("inf"))) is not None:
            out.append(r)
        s.close()
        return s, filt, out

    # sqrt(S) = 10 sigma: the prediction's spread dominates; d2 = 20 -> the prior inflated x 10, once
    s, filt, out = run([(None, None), (1.0, 10 * sigma), (20.0, 10 * sigma), (1.0, 10 * sigma), (1.0, 10 * sigma)])
    v = out[2].monitor
    assert v.status == "model_mismatch" and "inflated x 10" in v.action and "run again" in v.action
    assert filt.priors[3] == pytest.approx(10.0 * filt.priors[2])     # the run again started from 10 x the prior
    assert s.monitor.q_km2_s3 == 0.0 and filt.priors[4] == pytest.approx(filt.priors[2])   # no lasting noise
    # sqrt(S) near the noise: the same d2 is lasting process noise (the dynamics miss)
    s2, filt2, out2 = run([(None, None), (1.0, 1.2 * sigma), (20.0, 1.2 * sigma), (1.0, 1.2 * sigma), (1.0, sigma)])
    assert "process noise" in out2[2].monitor.action and s2.monitor.q_km2_s3 > 0.0


# ------------------------------------------------------------------------------ the smooth-drift test
def _drift_innovations(rng, n, drift_sigmas=None, sigma=_SIGMA_RAD):
    """``n`` updates of :func:`_geometry_innovations` (white, sigma^2 I) plus a smooth drift
    ``drift_sigmas(k)`` (2,) in units of sigma at the k-th update (0-based)."""
    from hpgm_ros.tracking.monitor import Innovation

    out = []
    for k, inn in enumerate(_geometry_innovations(rng, n, sigma=sigma)):
        nu = np.asarray(inn.nu)
        if drift_sigmas is not None:
            nu = nu + sigma * np.asarray(drift_sigmas(k), dtype=float)
        out.append(Innovation(inn.t_prev_s, inn.t_s, tuple(nu), inn.S, inn.H))
    return out


def test_the_drift_test_is_exactly_chi2_on_white_innovations_at_any_epochs():
    from scipy.stats import chi2 as chi2_dist

    from hpgm_ros.tracking.monitor import trend_test

    rng = np.random.default_rng(31)
    for order in (1, 2, 3):
        stats = []
        for _ in range(4000):
            t = np.sort(rng.uniform(0.0, 1e6, 8))        # irregular epochs (passes, gaps)
            stat, dof, fitted = trend_test(t, rng.standard_normal((8, 2)), order)
            assert dof == 2 * order and fitted.shape == (2,)
            stats.append(stat)
        stats = np.array(stats)
        for q in (0.5, 0.9, 0.99):
            tail = np.mean(stats > chi2_dist.ppf(q, 2 * order))
            assert abs(tail - (1 - q)) < 4 * np.sqrt(q * (1 - q) / stats.size), (order, q, tail)
    # a bias alone is all in the first function: the statistic is n |mean|^2 per axis
    y = np.tile([[1.0, -2.0]], (5, 1))
    assert trend_test(np.arange(5.0), y, 2)[0] == pytest.approx(5 * (1.0 + 4.0))
    # as many functions as points: the projection is the identity, the sum of squares (the window chi2)
    y = rng.standard_normal((3, 2))
    stat, dof, fitted = trend_test([0.0, 1.0, 5.0], y, 3)
    assert dof == 6 and stat == pytest.approx(float(np.sum(y * y))) and fitted == pytest.approx(y[-1])


def test_the_monitor_false_alarm_rate_with_the_drift_test_is_within_its_binomial_band():
    import json

    from scipy.stats import binom

    cfg = MonitorConfig(react=False, glr_updates=1)   # the GLR has its own test (and costs time here)
    mon = ModelMonitor(cfg)
    out = _feed_innovations(mon, _geometry_innovations(np.random.default_rng(32), 5000))
    back = ModelMonitor(cfg)   # a resumed session continues the drift test's window
    back.restore(json.loads(json.dumps(mon.as_dict())))
    assert list(back._trend) == list(mon._trend) and len(mon._trend) == cfg.trend_window
    p_trend = np.array([v.trend_p_value for v in out if v.trend_p_value is not None])
    assert p_trend.size > 4900
    # the drift test alone at its own level (its p-values are uniform)
    n_fa = int(np.sum(p_trend < cfg.trend_false_alarm))
    lo, hi = binom.ppf([0.0005, 0.9995], p_trend.size, cfg.trend_false_alarm)
    assert lo <= n_fa <= hi, n_fa
    assert abs(np.mean(p_trend < 0.1) - 0.1) < 4 * np.sqrt(0.09 / p_trend.size)
    # the union of the three model_mismatch tests: at most the sum of their levels (Bonferroni)
    n_alarm = sum(v.status != "ok" for v in out)
    nominal = cfg.false_alarm + cfg.single_false_alarm + cfg.trend_false_alarm
    assert n_alarm <= binom.ppf(0.9995, len(out), nominal), n_alarm
    assert n_alarm >= binom.ppf(0.0005, len(out), max(cfg.false_alarm, cfg.single_false_alarm, cfg.trend_false_alarm))
    assert not any(v.status == "maneuver" for v in out)


def _first_alarm(cfg, y):
    """The 0-based update of the first alarm of a monitor fed the whitened innovations ``y`` (n, 2)."""
    from hpgm_ros.tracking.monitor import Innovation

    H, S = tuple(map(tuple, np.zeros((2, 6)))), ((1.0, 0.0), (0.0, 1.0))
    mon = ModelMonitor(cfg)
    for k, yk in enumerate(y):
        inn = Innovation(k - 1.0, float(k), tuple(yk), S, H)
        v = mon.assess(float(yk @ yk), 1.0, inn)
        if v.status != "ok":
            return k
        mon.record(v, innovation=inn)
    return len(y)


@pytest.mark.parametrize("drift, min_gain", [
    (lambda j: 1.0, 10),              # a lasting 1-sigma bias (a filter lagging a model error)
    (lambda j: 0.15 * j, 1),          # a linear drift, 0.15 sigma per update
    (lambda j: (j / 10.0) ** 2, 1),   # a quadratic one (an unmodelled constant acceleration)
])
def test_a_smooth_drift_is_found_earlier_with_the_drift_test_at_the_same_total_false_alarm_rate(drift, min_gain):
    # the monitor as it is (window chi2 5e-4 + drift test 5e-4 + one innovation 1e-3) against the
    # same monitor before the drift test (window chi2 1e-3 + one innovation 1e-3): both 2e-3 in all
    new = MonitorConfig(react=False, glr_updates=1)
    old = MonitorConfig(react=False, glr_updates=1, trend_window=0, false_alarm=1e-3)
    assert new.false_alarm + new.trend_false_alarm + new.single_false_alarm == pytest.approx(
        old.false_alarm + old.single_false_alarm)
    onset, d_new, d_old = 6, [], []
    for seed in range(40):
        y = np.random.default_rng(300 + seed).standard_normal((60, 2))
        y[onset:, 0] += [drift(j + 1) for j in range(60 - onset)]   # along one sky axis, after update 6
        d_new.append(_first_alarm(new, y) - onset)
        d_old.append(_first_alarm(old, y) - onset)
    d_new, d_old = np.array(d_new), np.array(d_old)
    assert np.median(d_new) + min_gain <= np.median(d_old), (d_new, d_old)
    assert np.mean(d_new < d_old) >= 0.4 and np.mean(d_new > d_old) <= 0.05, (d_new, d_old)


class _NoNoise:
    """A generator stand-in whose normal draws are zeros (noise-free innovations)."""

    @staticmethod
    def standard_normal(shape):
        return np.zeros(shape)


def test_after_any_reaction_the_glr_does_not_look_back_over_the_innovation_reacted_to():
    # a 3 m/s burn across the line of sight after update 4: 2.2, 4.6, 6.9 sigma at updates 5-7.
    # Update 6 (d2 21) is a model_mismatch; the session reacts to it (its model is widened). At
    # update 7 the GLR over updates 5-7 would call it a burn before update 5, with the 3 updates
    # before it consistent, on an innovation (6) that was already reacted to: after the reaction
    # every test starts again, so update 7 (alone, no run of consistent updates before it) is a
    # model_mismatch, not a manoeuvre.
    inns = _geometry_innovations(_NoNoise(), 7, np.array([0.0, 3e-3, 0.0]), 4 * _DT_S + 117.0)

    def d2(inn):
        nu, S = np.asarray(inn.nu), np.asarray(inn.S)
        return float(nu @ np.linalg.solve(S, nu)), float(np.sqrt(S[0, 0]))

    mon = ModelMonitor(MonitorConfig())
    out = []
    for inn in inns[:6]:
        v = mon.assess(*d2(inn), inn)
        out.append(mon.record(v, reacted=v.status != "ok", innovation=inn))
    assert [v.status for v in out[:5]] == ["ok"] * 5 and out[5].status == "model_mismatch"
    assert len(mon._recent) == len(mon._trend) == len(mon._window) == 0
    v7 = mon.assess(*d2(inns[6]), inns[6])
    assert v7.status == "model_mismatch" and v7.glr_statistic is None and v7.trend_statistic is None
    # what the look-back held before this fix (updates 2-6, the reacted one included): the GLR over
    # 5-7 fires on it
    for inn in inns[1:6]:
        mon._recent.append((inn, d2(inn)[0]))
    old = mon.assess(*d2(inns[6]), inns[6])
    assert old.status == "maneuver" and old.glr_fired and old.glr_updates == 3


def test_an_isolated_miss_is_told_from_a_windowed_mismatch():
    """One surprising innovation after consistent ones (the one-innovation test alone) is an
    isolated miss, which does not suspend the full-history refit (tracking/session.py); a miss that
    the window or the drift test confirms is not."""
    v = _feed(ModelMonitor(MonitorConfig(react=False)), [1.0, 1.2, 0.8, 15.0])[-1]
    assert v.status == "model_mismatch" and v.p_value >= MonitorConfig().false_alarm
    assert not ModelMonitor().isolated(v)      # the drift test did not run (no innovation): not quiet
    assert ModelMonitor().isolated(dataclasses.replace(v, trend_p_value=0.5))
    assert ModelMonitor(MonitorConfig(trend_window=0)).isolated(v)   # the drift test off
    # right after a reaction the window holds the new innovation alone: never isolated, however often
    m = ModelMonitor(MonitorConfig(react=False))
    _feed(m, [1.0, 1.2, 0.8])
    m.record(m.assess(20.0), reacted=True)
    v = m.assess(14.5)
    assert v.status == "model_mismatch" and v.window_n == 1 and v.p_value >= MonitorConfig().false_alarm
    assert not m.isolated(dataclasses.replace(v, trend_p_value=0.5))
    with pytest.raises(ValueError, match="trend_window"):
        MonitorConfig(trend_window=2, trend_order=2)
    v = _feed(ModelMonitor(MonitorConfig(react=False)), [9.0, 10.0, 11.0, 15.0])[-1]
    assert v.status == "model_mismatch" and v.p_value < MonitorConfig().false_alarm
    assert not ModelMonitor().isolated(v)
    v = _feed(ModelMonitor(MonitorConfig(react=False)), [1.0, 1.2, 0.8, 2.0])[-1]
    assert v.status == "ok" and not ModelMonitor().isolated(v)
    drift = dataclasses.replace(v, status="model_mismatch", trend_p_value=1e-6)
    assert not ModelMonitor().isolated(drift)


# ------------------------------------------------------------------------------ process noise: size and lifetime
@pytest.mark.parametrize("dt_s", [60.0, 2400.0])
def test_process_noise_is_the_smallest_that_explains_the_innovation_excess_at_any_interval(dt_s):
    """The q of a model_mismatch reaction, carried by free motion over the interval into the
    predicted angles of the next observation, adds exactly the innovation's excess over S: the
    same innovation is then at its expected d2 of 2, at a 60 s and a 2400 s cadence alike (the
    former sizing, q = (2 miss / dt^2)^2 dt, added 8/3 of it: at 60 s with a converged estimate's
    km-level miss, ~0.1 km/s of velocity sigma per step, near the 1e-3 cap)."""
    rho, s = 398_000.0, 1.5 / 206264.806
    m = ModelMonitor()
    nu = s * np.sqrt(8.0) * np.array([1.0, -1.0])               # d2 = 16 under S = s^2 I
    v = m.assess(float(nu @ nu) / s**2, sigma_rad=s)
    assert v.status == "model_mismatch" and v.innovation_d2 == pytest.approx(16.0)
    q = m.raise_process_noise(rho * m.excess_miss_rad(v, s), dt_s)
    # the line of sight along x: the angles see the y, z position over the range
    H = np.zeros((2, 6))
    H[0, 1] = H[1, 2] = 1.0 / rho
    Phi = np.block([[np.eye(3), dt_s * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    Q_end = Phi @ snc_start_covariance(q, dt_s) @ Phi.T
    S_new = s**2 * np.eye(2) + H @ Q_end @ H.T
    assert float(nu @ np.linalg.solve(S_new, nu)) == pytest.approx(2.0, rel=1e-9)
    assert q < MonitorConfig().max_q_km2_s3
    old = (2.0 * rho * m.excess_miss_rad(v, s) / dt_s**2) ** 2 * dt_s
    assert q == pytest.approx(3.0 / 8.0 * old)
    if dt_s < 100.0:
        assert old > MonitorConfig().max_q_km2_s3     # the former sizing was at the cap there
    # the same excess over a 40x shorter interval needs 40^3 more density (the variance is q dt^3 / 3)
    assert ModelMonitor.process_noise_for(1.0, 60.0) == pytest.approx(40.0**3 * ModelMonitor.process_noise_for(1.0, 2400.0))
    assert ModelMonitor.process_noise_for(float("inf"), 60.0) == float("inf")
    assert m.raise_process_noise(float("inf"), 60.0) == MonitorConfig().max_q_km2_s3   # capped


class _ScriptedFilter:
    """A one-Gaussian filter whose every call (first attempts and updates run again alike) pops the
    next ``(d2, refined, refine_chi2)`` of its script; it records the trace of each prior's
    covariance (grown by the process noise) and returns a fixed posterior."""

    @staticmethod
    def make(script, sigma=1e-5):
        from hpgm_ros.astro.frames import FrameModel, Site
        from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState, StepInfo
        from hpgm_ros.filters.mixture import GaussianMixture
        from hpgm_ros.sensors.measurements import AzElModel

        class Scripted(Filter):
            def __init__(self):
                super().__init__(FilterConfig(method="hpgm", n_particles=100),
                                 AzElModel(Site(30.6, -96.3, 100.0), FrameModel()))
                self.script, self.priors = list(script), []

            def update(self, state, meas, rng, bounds=None, *, use_bounds=True):
                rng.random()
                k = state.n_updates + 1
                self.priors.append(None if state.mixture is None else float(np.trace(state.mixture.covs[0])))
                d2, refined, chi2 = self.script.pop(0)
                mix = GaussianMixture(np.ones(1), np.full((1, 6), 4e5), np.eye(6)[None] * 1e2)
                return (FilterState(meas.t_s, k, None, None, mix, False),
                        StepInfo(meas.t_s, k, "pgm1", 1, 0.0, gate_d2=d2, gate_sigma_rad=sigma, refined=refined,
                                 refine_chi2=chi2))

        return Scripted()


def _run_scripted(script, n_obs, dt_s=2400.0, config=None, sigma=1e-5):
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.tracking.session import TrackingSession

    filt = _ScriptedFilter.make(script, sigma)
    cfg = SessionConfig() if config is None else config
    s = TrackingSession(filt, np.random.default_rng(5), config=cfg, metrics_rng=np.random.default_rng(6))
    for i in range(n_obs):
        t = 100.0 + dt_s * i
        s.submit(AnglesMeasurement(t, (0.5, 0.3), (sigma, sigma)), 1.0e9 + t)
    out = []
    while (r := s.process_next(float("inf"))) is not None:
        out.append(r)
    s.close()
    assert not filt.script, "the script was not consumed as expected"
    return s, filt, out


_POST_TRACE = 6e2   # the scripted posterior's covariance trace: a prior with no process noise


def test_the_process_noise_is_withdrawn_after_a_window_of_consistent_updates_under_it():
    ok = (1.0, None, None)
    # (every call pops one entry: the update run again after the alarm too)
    # 1: PGM-II (no prediction); 2-4 consistent; 5 alarms (d2 30, one innovation after a quiet
    # window: a model_mismatch, not a manoeuvre) and is run again; 6-9 consistent under the noise;
    # 10 is predicted at the nominal model and is consistent: the noise is withdrawn
    script = [(None, None, None), ok, ok, ok, (30.0, None, None), ok, ok, ok, ok, ok, ok, ok]
    s, filt, out = _run_scripted(script, 11)
    v = [r.monitor for r in out]
    assert v[4].status == "model_mismatch" and "process noise" in v[4].action and v[4].q_km2_s3 > 0.0
    q = v[4].q_km2_s3
    assert all(x.status == "ok" and x.q_km2_s3 == q and not x.nominal_trial for x in v[5:9])
    assert all(p > _POST_TRACE for p in filt.priors[6:10])          # the runs under the noise had it
    assert v[9].nominal_trial and v[9].noise_withdrawn and "withdrawn" in v[9].action
    assert v[9].q_km2_s3 == 0.0 and filt.priors[10] == pytest.approx(_POST_TRACE)   # the trial: no noise
    assert v[10].status == "ok" and not v[10].nominal_trial and filt.priors[11] == pytest.approx(_POST_TRACE)
    assert v[9].as_json()["process_noise_withdrawn"] is True and v[10].as_json()["process_noise_withdrawn"] is False
    st = s.monitor_status()
    assert st["q_km2_s3"] == 0.0 and st["n_noise_withdrawn"] == 1 and st["n_model_mismatch"] == 1
    # without withdrawal the noise stays
    from hpgm_ros.tracking.monitor import MonitorConfig as MC
    s2, _, out2 = _run_scripted(script, 11, config=SessionConfig(monitor=MC(withdraw_noise=False)))
    assert out2[-1].monitor.q_km2_s3 == q and s2.monitor_status()["n_noise_withdrawn"] == 0


def test_a_trial_the_nominal_model_fails_keeps_the_process_noise_and_runs_the_update_again():
    ok = (1.0, None, None)
    # as above, but the trial at update 10 misses (d2 20 at the nominal model): a model_mismatch
    # measured without the noise, so q becomes the larger of the two; the update is run again with it
    script = [(None, None, None), ok, ok, ok, (30.0, None, None), ok, ok, ok, ok, ok, (20.0, None, None), ok, ok, ok]
    s, filt, out = _run_scripted(script, 12)
    v = [r.monitor for r in out]
    q = v[4].q_km2_s3
    assert v[9].nominal_trial and v[9].status == "model_mismatch" and not v[9].noise_withdrawn
    assert filt.priors[10] == pytest.approx(_POST_TRACE) and filt.priors[11] > _POST_TRACE   # trial, then with q
    assert v[9].q_km2_s3 == q            # the nominal miss (d2 20) needs less than the first one (d2 30)
    assert not v[10].nominal_trial and v[10].q_km2_s3 == q and filt.priors[12] > _POST_TRACE


def test_the_process_noise_is_withdrawn_after_an_accepted_full_history_fit_unless_the_next_fit_is_refused():
    ok = (1.0, None, None)
    fit = (1.0, True, 20.0)
    # the update after the alarm is an accepted full-history fit (nominal model): the next one is a
    # trial; its own fit is thinned (not tried) and its innovation consistent: withdrawn
    script = [(None, None, None), ok, ok, ok, (30.0, None, None), ok, fit, ok]
    s, filt, out = _run_scripted(script, 7)
    v = [r.monitor for r in out]
    assert v[5].status == "ok" and not v[5].nominal_trial and v[5].q_km2_s3 > 0.0
    assert v[6].nominal_trial and v[6].noise_withdrawn and "accepted full-history fit" in v[6].action
    assert filt.priors[7] == pytest.approx(_POST_TRACE) and s.monitor.q_km2_s3 == 0.0
    # the trial's own full-history fit is refused by its test: the nominal model does not fit the
    # history with this observation; the noise stays and the update is run again with it
    script = [(None, None, None), ok, ok, ok, (30.0, None, None), ok, fit, (1.0, False, 80.0), ok, ok]
    s, filt, out = _run_scripted(script, 8)
    v = [r.monitor for r in out]
    assert v[6].nominal_trial and not v[6].noise_withdrawn and v[6].status == "ok"
    assert "refused" in v[6].action and "kept" in v[6].action and v[6].q_km2_s3 == v[5].q_km2_s3 > 0.0
    assert filt.priors[7] == pytest.approx(_POST_TRACE) and filt.priors[8] > _POST_TRACE
    assert not v[7].nominal_trial and v[7].q_km2_s3 > 0.0


def test_a_restored_verdict_carries_every_field_of_the_live_one():
    # a monitor restored from a snapshot (JSON) reports its last verdict with the drift test, the
    # GLR and the whitened innovation, as the live one did, not only the first fields
    import json

    rng = np.random.default_rng(11)
    m = ModelMonitor()
    inns = _drift_innovations(rng, 9)
    for inn in inns:
        nu, S = np.asarray(inn.nu), np.asarray(inn.S)
        v = m.record(m.assess(float(nu @ np.linalg.solve(S, nu)), float(np.sqrt(S[0, 0])), inn), innovation=inn)
    assert v.trend_statistic is not None and v.glr_statistic is not None and v.innovation_white is not None
    back = ModelMonitor()
    back.restore(json.loads(json.dumps(m.as_dict())))
    assert back.last == m.last
    assert back.last.as_json() == m.last.as_json() and back.last.as_json()["trend_test"] is not None
    assert back.as_dict() == m.as_dict()
    # every field has a restore rule (a field added later without one would be dropped silently)
    assert {f.name for f in dataclasses.fields(MonitorVerdict)} <= set(m.as_dict()["last"])
    old = {k: m.as_dict()["last"][k] for k in ("status", "statistic", "p_value", "window_n")}
    assert ModelMonitor().restore(None) is None
    older = ModelMonitor()
    older.restore({"last": old})                      # a snapshot of an older version: defaults for the rest
    assert older.last is not None and older.last.trend_statistic is None and older.last.status == v.status


def test_a_trial_that_passes_the_alarm_level_but_not_the_strict_withdrawal_level_keeps_the_noise():
    ok = (1.0, None, None)
    # the trial at update 10 has d2 10 (p 0.0067): no alarm at the 1e-3 level, but below the
    # withdrawal level p >= 0.05; under a persisting mismatch this is what a trial predicted from a
    # posterior widened by the noise looks like, so the noise stays and the update is run again with it
    script = [(None, None, None), ok, ok, ok, (30.0, None, None), ok, ok, ok, ok, ok, (10.0, None, None), ok, ok]
    s, filt, out = _run_scripted(script, 11)
    v = [r.monitor for r in out]
    q = v[4].q_km2_s3
    assert v[9].nominal_trial and v[9].status == "ok" and not v[9].noise_withdrawn
    assert "withdrawal level" in v[9].action and "kept" in v[9].action and v[9].q_km2_s3 == q > 0.0
    assert filt.priors[10] == pytest.approx(_POST_TRACE) and filt.priors[11] > _POST_TRACE   # trial, then with q
    assert not v[10].nominal_trial and v[10].q_km2_s3 == q and s.monitor_status()["n_noise_withdrawn"] == 0


def test_an_alarm_soon_after_a_withdrawal_doubles_the_quiet_updates_the_next_trial_needs():
    ok = (1.0, None, None)
    alarm = (30.0, None, None)
    # 5 alarms; 6-9 quiet under the noise; 10 a trial that withdraws it; 12 alarms again (2 updates
    # after the withdrawal: a relapse); the next trial needs 2 x 4 quiet updates (13-20) and comes at 21
    script = ([(None, None, None), ok, ok, ok, alarm, ok] + [ok] * 4 + [ok, ok] + [alarm, ok] + [ok] * 8 + [ok])
    s, filt, out = _run_scripted(script, 21)
    v = [r.monitor for r in out]
    assert v[9].noise_withdrawn and v[11].status == "model_mismatch" and v[11].q_km2_s3 > 0.0
    assert s.monitor.n_relapse == 1 and s.monitor.quiet_needed() == 8
    assert not any(x.nominal_trial for x in v[12:20])
    assert v[20].nominal_trial and v[20].noise_withdrawn
    # the relapse count survives a snapshot
    from hpgm_ros.tracking.monitor import ModelMonitor
    m2 = ModelMonitor(s.monitor.config)
    m2.restore(s.monitor.as_dict())
    assert m2.n_relapse == 1 and m2.since_withdrawal == s.monitor.since_withdrawal
