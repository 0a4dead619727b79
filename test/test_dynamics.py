"""CR3BP dynamics and the batch propagator against closed forms, finite differences and scipy."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from hpgm_ros.astro import dynamics
from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.dynamics import (
    STATUS_EARTH_IMPACT,
    STATUS_MAX_STEPS,
    STATUS_MOON_IMPACT,
    STATUS_OK,
    cr3bp_jacobian,
    cr3bp_rhs,
    jacobi_constant,
    propagate,
)
from hpgm_ros.astro.orbits import butterfly_south, l2_approach_state, nrho_9_2_south

MU = EARTH_MOON.mu
TIGHT = dict(rtol=1e-12, atol=1e-12)


def _scipy(state, t_eval, rtol=1e-12, atol=1e-12):
    """Reference trajectory: one particle, solve_ivp DOP853; returns (len(t_eval), 6)."""
    t_eval = np.asarray(t_eval, dtype=float)
    sol = solve_ivp(lambda _t, s: cr3bp_rhs(s), (0.0, t_eval[-1]), state, method="DOP853",
                    rtol=rtol, atol=atol, t_eval=t_eval)
    assert sol.success
    return sol.y.T


@pytest.fixture(scope="module")
def test_states():
    """NRHO, butterfly, L2 approach, a far-away fast particle, a generic cislunar state."""
    return np.array([
        nrho_9_2_south().state0_nd,
        butterfly_south().state0_nd,
        l2_approach_state(),
        [3.0, -2.0, 1.0, 50.0, 40.0, -30.0],
        [-0.5, 0.8, 0.3, -2.0, 1.0, 0.5],
    ])


# ---- right-hand side, Jacobian, Jacobi constant --------------------------------------------
def test_rhs_vanishes_at_collinear_points_and_jacobi_matches_reference():
    ax = lambda x: cr3bp_rhs([x, 0, 0, 0, 0, 0])[3]  # noqa: E731
    l1 = brentq(ax, 0.7, 0.98, xtol=1e-15)
    l2 = brentq(ax, 1.01, 1.3, xtol=1e-15)
    l3 = brentq(ax, -1.2, -0.8, xtol=1e-15)
    # docs/REFERENCES.md: L1, L2, L3 x = 0.836915, 1.155682, -1.005063; C(L1) = 3.188341, C(L2) = 3.172160
    assert [round(v, 6) for v in (l1, l2, l3)] == [0.836915, 1.155682, -1.005063]
    assert round(jacobi_constant([l1, 0, 0, 0, 0, 0]), 6) == 3.188341
    assert round(jacobi_constant([l2, 0, 0, 0, 0, 0]), 6) == 3.172160
    # Triangular points: equilibrium in closed form.
    l4 = np.array([0.5 - MU, np.sqrt(3) / 2, 0, 0, 0, 0])
    np.testing.assert_allclose(cr3bp_rhs(l4), 0.0, atol=1e-14)


def test_rhs_closed_form_single_and_batch():
    rng = np.random.default_rng(1)
    X = rng.uniform(-2, 2, (50, 6))
    x, y, z, vx, vy, vz = X.T
    r1 = np.sqrt((x + MU) ** 2 + y**2 + z**2)
    r2 = np.sqrt((x - 1 + MU) ** 2 + y**2 + z**2)
    ax = x + 2 * vy - (1 - MU) * (x + MU) / r1**3 - MU * (x - 1 + MU) / r2**3
    ay = y - 2 * vx - (1 - MU) * y / r1**3 - MU * y / r2**3
    az = -(1 - MU) * z / r1**3 - MU * z / r2**3
    expected = np.column_stack([vx, vy, vz, ax, ay, az])
    np.testing.assert_allclose(cr3bp_rhs(X), expected, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(cr3bp_rhs(X[3]), expected[3], rtol=1e-13, atol=1e-13)
    assert cr3bp_rhs(X[3]).shape == (6,)
    assert np.shape(jacobi_constant(X)) == (50,) and np.ndim(jacobi_constant(X[0])) == 0


def test_jacobian_matches_finite_differences_of_rhs():
    rng = np.random.default_rng(2)
    X = np.vstack([rng.uniform(-1.5, 1.5, (20, 6)), nrho_9_2_south().state0_nd])
    A = cr3bp_jacobian(X)
    assert A.shape == (21, 6, 6)
    eps = 1e-6
    fd = np.empty_like(A)
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        fd[:, :, j] = (cr3bp_rhs(X + d) - cr3bp_rhs(X - d)) / (2 * eps)
    np.testing.assert_allclose(A, fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(cr3bp_jacobian(X[0]), A[0])


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="shape"):
        cr3bp_rhs(np.zeros((4, 5)))
    with pytest.raises(ValueError, match="shape"):
        propagate(np.zeros(5), 0.0, 1.0)
    with pytest.raises(ValueError, match="both sides"):
        propagate(np.ones(6), 0.0, [-1.0, 1.0])
    with pytest.raises(ValueError, match="non-finite"):
        propagate(np.full(6, np.nan), 0.0, 1.0)
    with pytest.raises(ValueError, match="rtol"):
        propagate(np.ones(6), 0.0, 1.0, rtol=0.0)


# ---- propagator accuracy -------------------------------------------------------------------
def test_jacobi_drift_over_one_nrho_period():
    orbit = nrho_9_2_south()
    t = np.linspace(0, orbit.period_nd, 9)[1:]
    res = propagate(orbit.state0_nd, 0.0, t, **TIGHT)
    drift = np.abs(jacobi_constant(res.states) - orbit.jacobi)
    assert drift.max() < 1e-9
    # ... and it closes: after one period the state returns (the corrector's closure ~1e-11).
    assert np.max(np.abs(res.states[-1] - orbit.state0_nd)) < 1e-9


@pytest.mark.parametrize("tol", [TIGHT, dict(rtol=1e-10, atol=1e-12)], ids=["tight", "default"])
def test_batch_matches_solve_ivp_forward(test_states, tol):
    t_out = np.array([0.1, 0.5, 1.0, 1.51, 2.0, 2.8])
    res = propagate(test_states, 0.0, t_out, **tol)
    assert res.states.shape == (6, 5, 6)
    assert np.all(res.status == STATUS_OK)
    for i, state in enumerate(test_states):
        ref = _scipy(state, t_out)
        np.testing.assert_allclose(res.states[:, i], ref, rtol=0, atol=1e-8, err_msg=f"particle {i}")


def test_batch_matches_solve_ivp_backward(test_states):
    t_out = np.array([-0.2, -0.9, -1.6])
    res = propagate(test_states, 0.0, t_out, **TIGHT)
    assert np.all(res.status == STATUS_OK)
    np.testing.assert_array_equal(res.t_stop_nd, -1.6)
    for i, state in enumerate(test_states):
        np.testing.assert_allclose(res.states[:, i], _scipy(state, t_out), rtol=0, atol=1e-8)
    # Forward then back returns the start.
    back = propagate(res.states[-1], -1.6, 0.0, **TIGHT)
    np.testing.assert_allclose(back.states, test_states, atol=1e-8)


def test_nonzero_t0_unsorted_and_repeated_output_times(test_states):
    t_out = np.array([1.3, 0.5, 1.3, 0.5 + 0.0, 0.4])
    res = propagate(test_states, 0.4, t_out, **TIGHT)
    ref = propagate(test_states, 0.4, np.array([0.5, 1.3]), **TIGHT).states
    np.testing.assert_array_equal(res.states[[1, 3]], ref[[0, 0]])
    np.testing.assert_array_equal(res.states[[0, 2]], ref[[1, 1]])
    np.testing.assert_array_equal(res.states[4], test_states)  # t_out == t0 -> initial state


@pytest.mark.parametrize("chunk_size", [2, 16])
def test_blocks_and_straggler_pool_give_the_same_answer(test_states, chunk_size, monkeypatch):
    # 50 particles, two slow ones (NRHO, butterfly) in different blocks of 16: with
    # chunk_size=16 each block hands its slow particle to the shared straggler pool.
    X = np.insert(np.tile(test_states[2:], (16, 1)), [3, 29], test_states[:2], axis=0)
    pooled = []
    concat = dynamics._Active.concat
    monkeypatch.setattr(dynamics._Active, "concat", staticmethod(lambda parts: pooled.append(
        sum(p.n for p in parts)) or concat(parts)))
    a = propagate(X, 0.0, [0.3, 1.2], chunk_size=len(X), **TIGHT)
    b = propagate(X, 0.0, [0.3, 1.2], chunk_size=chunk_size, **TIGHT)
    if chunk_size == 16:
        assert len(pooled) == 1 and 2 <= pooled[0] < 10  # the slow ones (and a few others)
    np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(a.n_steps, b.n_steps)
    np.testing.assert_array_equal(a.t_stop_nd, b.t_stop_nd)
    assert a.n_rhs_evals == b.n_rhs_evals


def test_rhs_evaluation_count(test_states):
    res = propagate(test_states, 0.0, [0.5, 1.0])
    # initial f and the initial-step probe: 2 per particle; 12 new stages per step attempt.
    assert res.n_rhs_evals == 2 * len(test_states) + 12 * int(res.n_steps.sum())
    assert np.all(res.n_rejected <= res.n_steps)


def test_stm_matches_central_finite_differences(test_states):
    X = test_states[[0, 2, 4]]
    t_out = [0.3, 1.0]
    tol = dict(rtol=1e-13, atol=1e-14)
    res = propagate(X, 0.0, t_out, stm=True, **tol)
    assert res.stm.shape == (2, 3, 6, 6)
    eps = 1e-6
    fd = np.empty_like(res.stm)
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        fd[..., j] = (propagate(X + d, 0.0, t_out, **tol).states
                      - propagate(X - d, 0.0, t_out, **tol).states) / (2 * eps)
    scale = np.abs(res.stm).max(axis=(-2, -1), keepdims=True)
    assert np.max(np.abs(fd - res.stm) / scale) < 1e-7
    # The state part is unaffected by carrying the STM along: error control looks at the state only,
    # so the step sequence is the same, step for step. The arithmetic is not bit-identical (the
    # state is integrated inside a (42, N) buffer instead of (6, N), and numpy's SIMD kernels round
    # differently on AVX2 and AVX-512 machines: 1.05e-14 seen on an AVX2 EPYC), so the states are
    # compared at rounding level: 1e-12 on O(1) nondimensional values after ~60 steps at rtol 1e-13.
    plain = propagate(X, 0.0, t_out, **tol)
    np.testing.assert_array_equal(res.n_steps, plain.n_steps)
    np.testing.assert_array_equal(res.n_rejected, plain.n_rejected)
    np.testing.assert_allclose(res.states, plain.states, rtol=0, atol=1e-12)


def test_stm_symplectic_structure():
    """The CR3BP flow is symplectic in (q, p = v + omega x q): Phi^T J Phi = J."""
    res = propagate(nrho_9_2_south().state0_nd, 0.0, 0.9, stm=True, **TIGHT)
    Om = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 0.0]])  # omega x q with omega = z-hat
    T = np.block([[np.eye(3), np.zeros((3, 3))], [Om, np.eye(3)]])  # (q, v) -> (q, p)
    Phi = T @ res.stm @ np.linalg.inv(T)
    J = np.block([[np.zeros((3, 3)), np.eye(3)], [-np.eye(3), np.zeros((3, 3))]])
    np.testing.assert_allclose(Phi.T @ J @ Phi, J, atol=1e-8)


# ---- stopping --------------------------------------------------------------------------------
def test_impact_status_and_frozen_states():
    earth_bound = [0.1, 0.0, 0.0, -5.0, 0.0, 0.0]       # at the Earth (Coriolis drift ~900 km)
    moon_bound = [1.05, 0.0, 0.0, -3.0, 0.0, 0.0]        # at the Moon (Coriolis drift ~500 km)
    fine = nrho_9_2_south().state0_nd
    X = np.array([earth_bound, fine, moon_bound])
    t_out = np.array([0.05, 0.2, 0.5])
    res = propagate(X, 0.0, t_out)
    np.testing.assert_array_equal(res.status, [STATUS_EARTH_IMPACT, STATUS_OK, STATUS_MOON_IMPACT])
    assert res.status.dtype == np.int8
    assert np.all(np.isfinite(res.states))
    assert res.t_stop_nd[0] < 0.2 and res.t_stop_nd[2] < 0.2 and res.t_stop_nd[1] == 0.5
    # stopped particles keep their last state in every later output, close to the body
    np.testing.assert_array_equal(res.states[1, 0], res.states[2, 0])
    np.testing.assert_array_equal(res.states[1, 2], res.states[2, 2])
    r_e = np.linalg.norm(res.states[2, 0, :3] - [-MU, 0, 0]) * EARTH_MOON.length_km
    r_m = np.linalg.norm(res.states[2, 2, :3] - [1 - MU, 0, 0]) * EARTH_MOON.length_km
    assert r_e < 1.5 * EARTH_MOON.earth_radius_km and r_m < 1.5 * EARTH_MOON.moon_radius_km
    # the other particle is not disturbed by its neighbours stopping
    alone = propagate(fine, 0.0, t_out)
    np.testing.assert_allclose(res.states[:, 1], alone.states, rtol=0, atol=1e-13)
    # starting inside a body stops at once
    inside = propagate([-MU + 1e-3, 0, 0, 0, 0, 0], 0.0, 1.0)
    assert inside.status == STATUS_EARTH_IMPACT and inside.n_steps == 0


def test_max_steps_guard():
    res = propagate(nrho_9_2_south().state0_nd[None, :].repeat(2, 0), 0.0, 1.0, max_steps=3)
    np.testing.assert_array_equal(res.status, STATUS_MAX_STEPS)
    np.testing.assert_array_equal(res.n_steps, 3)
    assert np.all(res.t_stop_nd < 1.0) and np.all(np.isfinite(res.states))


def test_extreme_prior_particles_finish():
    """Uniform-prior-like particles (|v| up to ~100 nondim) do not stall the batch."""
    rng = np.random.default_rng(3)
    X = np.hstack([rng.uniform(-1.45, 1.45, (300, 3)), rng.uniform(-100, 100, (300, 3))])
    res = propagate(X, 0.0, [0.01, 0.23])
    assert np.all(np.isfinite(res.states))
    assert np.all(np.isin(res.status, [STATUS_OK, STATUS_EARTH_IMPACT, STATUS_MOON_IMPACT]))
    assert res.n_steps.max() < 2000
    ok = np.flatnonzero(res.status == STATUS_OK)[:3]
    for i in ok:
        np.testing.assert_allclose(res.states[:, i], _scipy(X[i], [0.01, 0.23]), rtol=1e-9, atol=1e-8)


# ---- shapes ----------------------------------------------------------------------------------
def test_output_shapes():
    X = np.tile(nrho_9_2_south().state0_nd, (4, 1))
    r = propagate(X, 0.0, 0.3)
    assert r.states.shape == (4, 6) and r.stm is None and r.status.shape == (4,)
    r = propagate(X, 0.0, [0.1, 0.3], stm=True)
    assert r.states.shape == (2, 4, 6) and r.stm.shape == (2, 4, 6, 6)
    r = propagate(X[0], 0.0, 0.3, stm=True)
    assert r.states.shape == (6,) and r.stm.shape == (6, 6) and np.ndim(r.status) == 0
    r = propagate(X[0], 0.0, np.array([0.1, 0.2, 0.3]))
    assert r.states.shape == (3, 6)
    r = propagate(X, 0.0, 0.0, stm=True)
    np.testing.assert_array_equal(r.states, X)
    np.testing.assert_array_equal(r.stm, np.broadcast_to(np.eye(6), (4, 6, 6)))
    r = propagate(np.empty((0, 6)), 0.0, [0.1, 0.2])
    assert r.states.shape == (2, 0, 6)
