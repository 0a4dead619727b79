"""Custody loss and numerical faults (hpgm_ros.tracking.custody, hpgm_ros.filters.faults): detected, reported, recovered."""
from __future__ import annotations

import numpy as np
import pytest

from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.faults import BoundsInconsistent, CustodyLost, NumericalFault
from hpgm_ros.filters.hpgm import Filter, FilterConfig, FilterState
from hpgm_ros.filters.mcmc import run_chains
from hpgm_ros.filters.metrics import NEES_999_6DOF
from hpgm_ros.filters.mixture import GaussianMixture, regularize_covariance
from hpgm_ros.filters.pgm1 import pgm1_update
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.filters.priors import UniformCharacteristics
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.custody import CustodyConfig, CustodyState, guarded_update

GATE_P = 0.9999


# ``nrho`` (scenario, sensor) and ``tracked`` (filter, estimate after 3 gated updates): test/conftest.py


def _m(o) -> AnglesMeasurement:
    return o


def _nees(st, truth):
    m, P = st.mixture.moment_match()
    e = m - truth
    return float(e @ np.linalg.solve(P, e))


def test_true_observations_keep_custody(nrho, tracked):
    sc, _ = nrho
    f, st = tracked
    cu = CustodyState()
    rng = np.random.default_rng(8)
    for o in sc.observations[3:6]:
        step = guarded_update(f, st, _m(o), rng, cu, CustodyConfig(3))
        assert step.outcome == "updated" and step.reason == "" and step.committed
        st, cu = step.state, step.custody
    assert cu == CustodyState() and st.n_updates == 6


def test_streak_of_gated_observations_loses_custody_and_reacquires(nrho):
    """Tracking the butterfly, the observations become the NRHO's (a cross-tag, or the wrong target
    handed over): two are gated with the estimate untouched, the third declares custody lost and
    re-initialises PGM-II from the uniform prior; the next NRHO observation is fused and the estimate
    contains the NRHO truth."""
    sc, sensor = nrho
    bf = build_scenario("butterfly", seed=1)
    f = Filter(FilterConfig(method="hpgm", n_particles=2000, gate_probability=GATE_P), AzElModel(bf.site, bf.model))
    st, rng = f.initial_state(), np.random.default_rng(9)
    for o in bf.observations[:3]:
        st, info = f.update(st, o, rng)
    assert info.stage == "pgm1"
    later = [o for o in sc.observations if o.t_s > st.t_s]
    cu = CustodyState()
    outcomes = []
    for o in later:
        step = guarded_update(f, st, _m(o), rng, cu, CustodyConfig(3))
        outcomes.append(step.outcome)
        if step.outcome == "gated":
            assert step.state is st and step.info.gated and step.info.gate_d2 > 18.42
        st, cu = step.state, step.custody
        if step.outcome == "reinitialised":
            break
    # the first NRHO observation, 1 min after the last butterfly one, lies inside the still loose
    # butterfly prediction (both targets are near the Moon) and may pass; then the gate refuses them
    k = outcomes.index("reinitialised")
    assert outcomes[k - 2:k] == ["gated", "gated"] and set(outcomes[:k]) <= {"updated", "gated"} and k <= 4
    assert cu.resets == 1 and cu.streak == 0 and "3 consecutive gated" in cu.last_loss
    assert st.n_updates == 1 and st.t_s == later[k].t_s  # the triggering observation started the new estimate
    step = guarded_update(f, st, _m(later[k + 1]), rng, cu, CustodyConfig(3))
    assert step.outcome == "updated" and step.info.stage == "pgm2" and step.state.n_updates == 2
    assert _nees(step.state, sc.truth_eci(later[k + 1].t_s)) < NEES_999_6DOF


def test_custody_streak_zero_never_resets(nrho, tracked):
    sc, _ = nrho
    f, st = tracked
    o = sc.observations[3]
    rng = np.random.default_rng(1)
    cu = CustodyState()
    for k in range(4):
        bad = AnglesMeasurement(o.t_s + k, np.array([o.az_rad + 0.05, o.el_rad]), o.sigma_rad)
        step = guarded_update(f, st, bad, rng, cu, CustodyConfig(0))
        assert step.outcome == "gated" and step.state is st
        cu = step.custody
    assert cu.streak == 4 and cu.resets == 0


def test_particles_lost_in_propagation_is_custody_loss(nrho):
    """An estimate inside the Earth (every particle stops at the impact): CustodyLost, re-initialised."""
    sc, sensor = nrho
    f = Filter(FilterConfig(method="hpgm", n_particles=500), sensor)
    rng = np.random.default_rng(2)
    t0 = sc.observations[0].t_s
    X = np.column_stack([rng.normal(0.0, 100.0, (500, 3)), rng.normal(0.0, 0.01, (500, 3))])  # ~100 km from the centre
    cr = cluster_particles(X, rng, n_components=2)
    st = FilterState(t0, 3, X, cr.labels, cr.mixture)
    o = sc.observations[1]
    with pytest.raises(CustodyLost, match="survived propagation"):
        f.update(st, o, rng)
    step = guarded_update(f, st, _m(o), rng)
    assert step.outcome == "reinitialised" and step.custody.resets == 1
    assert step.state.n_updates == 1 and step.info.stage == "pgm2" and "survived propagation" in step.message


def test_identical_particles_are_refused_not_raised(nrho, tracked):
    """Degenerate cluster: every particle identical after propagation -> the observation is refused,
    the estimate kept, the streak counted (k-means cannot fit a 6-D covariance to one point)."""
    sc, _ = nrho
    f, st = tracked
    X = np.repeat(st.particles[:1], st.particles.shape[0], axis=0)
    degenerate = FilterState(st.t_s, st.n_updates, X, np.zeros(X.shape[0], dtype=int), st.mixture)
    step = guarded_update(f, degenerate, _m(sc.observations[3]), np.random.default_rng(0))
    assert step.outcome == "refused" and step.reason == "numerical" and step.state is degenerate
    assert step.custody.streak == 1 and "distinct" in step.message


def test_non_positive_definite_covariances_are_repaired_or_refused(nrho):
    """A posterior cov - K Pzz K^T that is not positive definite: mildly indefinite is repaired
    relative to each axis, a negative variance is a ValueError (a numerical fault that guarded_update
    turns into a refusal), and no estimate can hold a non-PD covariance (GaussianMixture refuses it)."""
    sc, sensor = nrho
    P = np.diag([4.0, 4.0, 4.0, 1.0, 1.0, 1.0])
    P[0, 1] = P[1, 0] = 4.0 * (1 + 1e-12)  # correlation just above 1: indefinite
    fixed = regularize_covariance(P)
    assert np.all(np.linalg.eigvalsh(fixed) > 0)
    with pytest.raises(ValueError, match="positive definite"):
        GaussianMixture([1.0], np.zeros((1, 6)), P[None])
    # an EnKF update whose component covariance disagrees with its particles: negative posterior variance
    o = sc.observations[3]
    x = sc.truth_eci(o.t_s)
    rng = np.random.default_rng(0)
    X = x + rng.standard_normal((200, 6)) * np.array([1e4, 1e4, 1e4, 1e-1, 1e-1, 1e-1])
    tiny = GaussianMixture.from_components([1.0], x[None], np.diag([1e-2, 1e-2, 1e-2, 1e-8, 1e-8, 1e-8])[None])
    with pytest.raises(ValueError, match="non-positive variance"):
        pgm1_update(tiny, _m(o), sensor, particles=X, labels=np.zeros(200, dtype=int))


def test_zero_mcmc_acceptance_keeps_the_initial_states():
    """A chain that never accepts: samples are its initial state repeated, acceptance 0, no exception."""
    calls = {"n": 0}

    def propose(n, rng):
        calls["n"] += 1
        x = rng.standard_normal((n, 6)) + (0.0 if calls["n"] == 1 else 100.0)  # later proposals off the support
        return x, np.zeros(n)

    def log_target(x):
        return np.where(np.all(np.abs(x) < 10.0, axis=1), 0.0, -np.inf)

    res = run_chains(log_target, propose, lambda x: np.zeros(x.shape[0]), n_chains=4, n_keep=40,
                     rng=np.random.default_rng(0), burn_in=2, thin=1)
    assert res.acceptance_rate == 0.0
    assert np.unique(res.samples, axis=0).shape[0] == 4 and np.all(np.isfinite(res.log_target))
    assert 0 < res.ess <= 40


def test_degenerate_pgm2_ensemble_is_a_numerical_fault_and_refused(nrho):
    """Too few distinct MCMC samples for a 6-D covariance (e.g. zero acceptance with few chains):
    NumericalFault, the observation refused, the (prior) estimate kept."""
    sc, sensor = nrho
    cfg = FilterConfig(method="hpgm", n_particles=300, pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=50, burn_in=1), min_points=400))
    f = Filter(cfg, sensor)
    st = f.initial_state()
    with pytest.raises(NumericalFault, match="distinct samples"):
        f.update(st, sc.observations[0], np.random.default_rng(0))
    step = guarded_update(f, st, _m(sc.observations[0]), np.random.default_rng(0))
    assert step.outcome == "refused" and step.state is st and step.custody.streak == 1


def test_streak_of_numerical_faults_resets_to_the_prior(nrho, tracked):
    """Unusable observations of any kind count toward the custody streak; when re-initialising fails
    too, the estimate is the prior (``reset``) and the next observation starts it."""
    sc, _ = nrho
    f, st = tracked
    X = np.repeat(st.particles[:1], st.particles.shape[0], axis=0)
    bad = FilterState(st.t_s, st.n_updates, X, np.zeros(X.shape[0], dtype=int), st.mixture)
    cu = CustodyState(streak=2)
    step = guarded_update(f, bad, _m(sc.observations[3]), np.random.default_rng(0), cu, CustodyConfig(3))
    assert step.outcome == "reinitialised" and step.custody.resets == 1 and "numerical fault" in step.custody.last_loss
    assert step.state.n_updates == 1


def test_bounds_no_particle_satisfies_are_refused_and_the_angles_fused(nrho):
    """All particles outside the characteristic bounds: BoundsInconsistent, the bounds are refused
    and the observation fused without them (the estimate is not lost to wrong bounds)."""
    sc, sensor = nrho
    wrong = UniformCharacteristics({"range": (1.0, 2.0)})  # 1-2 km from the site: nothing up there
    f = Filter(FilterConfig(method="hpgm", n_particles=800, fuse=("range",)), sensor)
    st = f.initial_state()
    with pytest.raises(BoundsInconsistent):
        f.update(st, sc.observations[0], np.random.default_rng(0), bounds=wrong)
    step = guarded_update(f, st, _m(sc.observations[0]), np.random.default_rng(0), bounds=wrong)
    assert step.outcome == "updated" and step.bounds_refused and "bounds" in step.bounds_refused
    assert not step.state.characteristics_fused and step.info.fused == ()
    # later fusion on a posterior ensemble refuses them the same way, the state untouched
    with pytest.raises(BoundsInconsistent):
        f.fuse_characteristics(step.state, wrong, np.random.default_rng(0))


def test_late_bounds_no_particle_satisfies_are_refused_at_a_pgm1_update(nrho, tracked):
    """Bounds arriving after update 1 are fused on a later posterior; if no particle satisfies them
    the update is redone without them (same observation), the estimate is not lost."""
    sc, sensor = nrho
    _, st = tracked
    f = Filter(FilterConfig(method="hpgm", n_particles=2000, gate_probability=GATE_P, fuse=("range",)), sensor)
    wrong = UniformCharacteristics({"range": (1.0, 2.0)})
    step = guarded_update(f, st, _m(sc.observations[3]), np.random.default_rng(0), bounds=wrong)
    assert step.outcome == "updated" and step.info.stage == "pgm1" and "characteristic bounds" in step.bounds_refused
    assert not step.state.characteristics_fused and step.state.n_updates == st.n_updates + 1


def test_far_future_epoch_is_refused_without_propagating(nrho, tracked):
    """A stamp years ahead (corrupted) is refused as a gap in no time, the estimate kept; a streak of
    them (a real long gap) re-initialises from the prior with the last one, again without propagating."""
    import time as _time

    sc, _ = nrho
    f, st = tracked
    o = sc.observations[3]
    far = AnglesMeasurement(o.t_s + 4.0e8, np.array([o.az_rad, o.el_rad]), o.sigma_rad)
    cfg = CustodyConfig(3, max_gap_s=30 * 86400.0)
    t0 = _time.perf_counter()
    step = guarded_update(f, st, far, np.random.default_rng(0), CustodyState(), cfg)
    assert step.outcome == "refused" and step.reason == "gap" and step.state is st and step.custody.streak == 1
    assert "max_gap_s" in step.message and _time.perf_counter() - t0 < 0.5
    # a true observation inside the gap limit is used and clears the streak
    step = guarded_update(f, st, _m(o), np.random.default_rng(0), step.custody, cfg)
    assert step.outcome == "updated" and step.custody.streak == 0
    step = guarded_update(f, st, far, np.random.default_rng(0), CustodyState(streak=2), cfg)
    assert step.outcome == "reinitialised" and step.state.t_s == far.t_s and step.state.n_updates == 1


def test_old_observation_is_not_swallowed(nrho, tracked):
    """Ordering is the caller's policy: guarded_update raises for an epoch older than the estimate."""
    sc, _ = nrho
    f, st = tracked
    with pytest.raises(ValueError, match="older"):
        guarded_update(f, st, _m(sc.observations[0]), np.random.default_rng(0))


def test_custody_config_validation():
    with pytest.raises(ValueError):
        CustodyConfig(-1)
    with pytest.raises(ValueError):
        CustodyConfig(1.5)
    with pytest.raises(ValueError):
        CustodyConfig(3, max_gap_s=0.0)
    assert CustodyConfig().max_streak == 3 and CustodyConfig(0).max_streak == 0
