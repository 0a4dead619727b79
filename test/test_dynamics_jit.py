"""The compiled (numba) propagator backend against the numpy DOP853 core and independent checks.

The backend runs the same DOP853 per particle, so it must agree with the default to the
integration tolerance (relative checks, never bits), report impacts and the step guard the same
way, and give STMs that match central finite differences.  Skipped where numba is missing.
"""
import numpy as np
import pytest

from hpgm_ros.astro import ephemeris_dynamics as ed
from hpgm_ros.astro.constants import EARTH_MOON as C
from hpgm_ros.astro.dynamics import (
    STATUS_EARTH_IMPACT,
    STATUS_MAX_STEPS,
    STATUS_MOON_IMPACT,
    STATUS_OK,
    backend_available,
    propagate,
)
from hpgm_ros.astro.orbits import nrho_9_2_south

pytestmark = pytest.mark.skipif(not backend_available("numba"), reason="numba not installed")

EPOCH_JD_TDB = 2461465.5   # 2027-03-01T00:00 TDB (the bench's ephemeris epoch)


def _cloud(n, seed=3, pos_km=1000.0, vel_km_s=0.01):
    rng = np.random.default_rng(seed)
    x0 = nrho_9_2_south().state0_nd
    d = np.hstack([rng.normal(0, pos_km / C.length_km, (n, 3)), rng.normal(0, vel_km_s / C.velocity_km_s, (n, 3))])
    return x0 + d


def _close(a, b, rel):
    """|a - b| <= rel * (|b| + 1e-3) component-wise (nondim states, 1e-3 ~ 384 km floor)."""
    return np.all(np.abs(a - b) <= rel * (np.abs(b) + 1e-3))


def _below_tolerance_noise(b, a, a_tight, frac=0.05):
    """Per particle and output, ||b - a|| <= frac ||a - a_tight|| + 1e-13: the two backends
    differ by much less than the integration tolerance moves the solution (``a_tight``: the
    numpy core at 100x tighter tolerances).  Close lunar passes amplify every difference."""
    d_ab = np.linalg.norm(b - a, axis=-1)
    d_tol = np.linalg.norm(a - a_tight, axis=-1)
    return np.all(d_ab <= frac * d_tol + 1e-13)


def test_cr3bp_matches_numpy_backend_to_tolerance_at_several_outputs():
    X = _cloud(300)
    t = np.array([0.05, 0.6, 0.3, 1.2])           # unordered outputs, 1.2 TU ~ 5.2 days
    a = propagate(X, 0.0, t)
    b = propagate(X, 0.0, t, backend="numba")
    assert b.states.shape == a.states.shape == (4, 300, 6)
    np.testing.assert_array_equal(a.status, b.status)
    # Same method, same controller: the step counts agree except where a step's error sits
    # at the accept threshold (rounding decides).
    assert np.mean(a.n_steps == b.n_steps) > 0.95
    assert _close(b.states[:3], a.states[:3], 1e-9)            # up to 2.6 days
    tight = propagate(X, 0.0, t, rtol=1e-12, atol=1e-14)
    assert _below_tolerance_noise(b.states, a.states, tight.states)
    assert b.n_rhs_evals == pytest.approx(a.n_rhs_evals, rel=0.02)


def test_cr3bp_numba_at_least_as_accurate_as_tolerance_against_tight_reference():
    from scipy.integrate import solve_ivp

    from hpgm_ros.astro.dynamics import cr3bp_rhs

    X = _cloud(8, seed=5)
    T = 2.0
    b = propagate(X, 0.0, T, backend="numba")
    for i in range(X.shape[0]):
        ref = solve_ivp(lambda _t, s: cr3bp_rhs(s), (0, T), X[i], method="DOP853", rtol=1e-13,
                        atol=1e-13, max_step=T / 64).y[:, -1]
        assert np.linalg.norm(b.states[i, :3] - ref[:3]) * C.length_km < 1.0   # km, rtol 1e-10


def test_result_of_a_particle_does_not_depend_on_its_lane_or_neighbours():
    # lanes never mix (no cross-lane arithmetic, no fast-math), so this holds to the bit
    X = _cloud(53, seed=9)
    perm = np.random.default_rng(1).permutation(53)
    a = propagate(X, 0.0, [0.2, 0.9], stm=True, backend="numba")
    b = propagate(X[perm], 0.0, [0.2, 0.9], stm=True, backend="numba")
    np.testing.assert_array_equal(b.states, a.states[:, perm])
    np.testing.assert_array_equal(b.stm, a.stm[:, perm])
    np.testing.assert_array_equal(b.n_steps, a.n_steps[perm])


def test_backward_and_impacts_reported_like_numpy():
    rng = np.random.default_rng(7)
    # a box around the Earth and the Moon: many particles fall in within a day
    X = np.hstack([rng.uniform(-1.2, 1.2, (400, 3)) * [1, 1, 0.1], rng.uniform(-0.5, 0.5, (400, 3))])
    X[0, :3] = [-C.mu + 1e-3, 0, 0]               # starts inside the Earth
    X[1] = [1 - C.mu + 0.01, 0, 0, -0.5, 0, 0]    # falls onto the Moon forward in time
    X[2] = [1 - C.mu + 0.01, 0, 0, 0.5, 0, 0]     # ... and backward
    for t_end in (0.25, -0.25):
        a = propagate(X, 0.0, t_end)
        b = propagate(X, 0.0, t_end, backend="numba")
        np.testing.assert_array_equal(a.status, b.status)
        assert b.status[0] == STATUS_EARTH_IMPACT and b.t_stop_nd[0] == 0.0
        assert {STATUS_EARTH_IMPACT, STATUS_MOON_IMPACT, STATUS_OK} <= set(np.unique(b.status).tolist())
        stop = b.status != STATUS_OK
        assert _close(b.t_stop_nd[stop], a.t_stop_nd[stop], 1e-6)
        tight = propagate(X, 0.0, t_end, rtol=1e-12, atol=1e-14)
        ok = (b.status == STATUS_OK) & (tight.status == STATUS_OK)
        assert _below_tolerance_noise(b.states[ok], a.states[ok], tight.states[ok])


def test_step_guard_and_single_state():
    x = _cloud(1)[0]
    a = propagate(x, 0.0, 5.0, max_steps=3)
    b = propagate(x, 0.0, 5.0, max_steps=3, backend="numba")
    assert b.status == a.status == STATUS_MAX_STEPS and b.n_steps == 3
    # The step size follows err^(-1/8), and err (~1e-10 of the state) comes out of a cancelling
    # sum, so rounding moves it by ~1e-6 relative: steps and states differ at that level.
    assert b.t_stop_nd == pytest.approx(a.t_stop_nd, rel=1e-4)
    assert _close(b.states, a.states, 1e-5)
    c = propagate(x, 0.0, [0.0, 0.1], backend="numba")          # t0 in the outputs
    np.testing.assert_array_equal(c.states[0], x)


def _fd_stm(fun, x, eps):
    cols = []
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps[j]
        cols.append((fun(x + d) - fun(x - d)) / (2 * eps[j]))
    return np.stack(cols, axis=-1)


def test_cr3bp_stm_matches_finite_differences_and_numpy():
    X = _cloud(4, seed=11)
    T = 0.8
    b = propagate(X, 0.0, T, stm=True, backend="numba")
    a = propagate(X, 0.0, T, stm=True)
    assert _close(b.stm, a.stm, 1e-6)
    eps = np.array([1e-7] * 3 + [1e-7] * 3)
    for i in range(2):
        fd = _fd_stm(lambda s: propagate(s, 0.0, T, rtol=1e-13, atol=1e-14, backend="numba").states, X[i], eps)
        scale = np.abs(fd).max()
        assert np.max(np.abs(b.stm[i] - fd)) < 1e-5 * scale


@pytest.mark.parametrize("j2", [False, True])
def test_ephemeris_matches_numpy_and_stm_matches_finite_differences(j2):
    from hpgm_ros.astro.ephemeris import de421
    from hpgm_ros.commands.bench import synodic_to_gcrs_nd

    moon = de421().moon_gcrs(EPOCH_JD_TDB)
    X = synodic_to_gcrs_nd(_cloud(200, seed=2), *moon)
    X[:3, :3] *= 0.03                      # three near-Earth particles (J2 matters, some impact)
    model = ed.EphemerisRHS(EPOCH_JD_TDB, j2=j2, area_to_mass_m2_kg=0.02)
    T = 86400.0 * 3 / ed.TIME_UNIT_S       # 3 days: several interpolant pieces
    t = np.array([T / 3, T])
    a = ed.propagate(X, 0.0, t, model=model, stm=True)
    b = ed.propagate(X, 0.0, t, model=model, stm=True, backend="numba")
    np.testing.assert_array_equal(a.status, b.status)
    ok = b.status == STATUS_OK
    assert ok.sum() > 150
    tight = ed.propagate(X, 0.0, t, model=model, rtol=1e-12, atol=1e-14)
    ok &= tight.status == STATUS_OK
    assert _below_tolerance_noise(b.states[:, ok], a.states[:, ok], tight.states[:, ok])
    assert _close(b.stm[:, ok], a.stm[:, ok], 1e-5)
    i = int(np.flatnonzero(ok)[-1])
    fd = _fd_stm(lambda s: ed.propagate(s, 0.0, T, model=model, rtol=1e-13, atol=1e-14,
                                        backend="numba").states, X[i], np.full(6, 1e-7))
    assert np.max(np.abs(b.stm[1, i] - fd)) < 1e-5 * np.abs(fd).max()


def test_filter_frame_and_config_carry_the_backend():
    from hpgm_ros.astro.frames import FrameModel
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.filters.hpgm import FilterConfig

    fm = FrameModel()
    x = np.array([[300000.0, 100000.0, -50000.0, -0.3, 0.8, 0.1]] * 3)
    a = propagate_eci(x, 0.0, 86400.0, fm, stm=True)
    b = propagate_eci(x, 0.0, 86400.0, fm, stm=True, backend="numba")
    assert np.allclose(b.states_eci, a.states_eci, rtol=1e-8, atol=1e-4)
    assert np.allclose(b.stm_eci, a.stm_eci, rtol=1e-6, atol=1e-9)
    assert FilterConfig(propagator="numba").ensemble().backend == "numba"
    assert "propagator" not in FilterConfig().fingerprint_dict()
    with pytest.raises(ValueError, match="propagator"):
        FilterConfig(propagator="heyoka")
    with pytest.raises(ValueError, match="backend"):
        propagate(x[0] * 0 + 0.5, 0.0, 1.0, backend="fortran")


def test_threads_give_bit_identical_results():
    """The numba backend split over threads (blocks of >= MIN_BLOCK particles) returns exactly
    the one-thread result: a particle's integration does not depend on its block."""
    from hpgm_ros.astro import dynamics as dyn

    X = np.concatenate([_cloud(3000), _cloud(1500, seed=4, pos_km=2e5, vel_km_s=0.3)])
    T = 86400.0 / C.time_s
    before = dyn.compiled_threads()
    try:
        dyn.set_compiled_threads(1)
        a = propagate(X, 0.0, [0.5 * T, T], backend="numba", stm=True)
        dyn.set_compiled_threads(3)
        b = propagate(X, 0.0, [0.5 * T, T], backend="numba", stm=True)
    finally:
        dyn.set_compiled_threads(before)
    for f in ("states", "stm", "status", "t_stop_nd", "n_steps", "n_rejected"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert a.n_rhs_evals == b.n_rhs_evals
    assert np.any(a.status != 0)                       # the wide cloud has impacts: mixed costs
    with pytest.raises(ValueError):
        dyn.set_compiled_threads(0)
