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
                                        "q_km2_s3": 0.0}
    assert set(MONITOR_STATUSES) == {"ok", "model_mismatch", "maneuver"}


def test_process_noise_from_the_innovation_excess_only_grows_and_a_reaction_restarts_the_window():
    m = ModelMonitor()
    v = m.assess(27.0)  # d2 27: 5 sigma of excess angle
    miss = 4e5 * m.excess_miss_rad(v, 7.27e-6)
    assert miss == pytest.approx(4e5 * 7.27e-6 * 5.0)
    q = m.raise_process_noise(miss, 2400.0)
    assert q == pytest.approx((2 * miss / 2400.0**2) ** 2 * 2400.0)
    assert m.raise_process_noise(miss / 10, 2400.0) == q          # a smaller excess never lowers it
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
    from hpgm_ros.nodes.tracker_diagnostics import tracker_statuses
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
