"""Periodic orbits: closure, docs/REFERENCES.md periods/Jacobi constants, mirror symmetry, caching."""
from __future__ import annotations

import numpy as np
import pytest

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.dynamics import jacobi_constant, propagate
from hpgm_ros.astro.orbits import (
    BUTTERFLY_NORTH_SEED,
    NRHO_9_2_SOUTH_SEED,
    PeriodicOrbit,
    butterfly_south,
    correct_periodic_orbit,
    l2_approach_state,
    nrho_9_2_south,
)

MU = EARTH_MOON.mu


def test_nrho_closes_and_matches_reference():
    o = nrho_9_2_south()
    assert o.closure_error < 1e-9
    # docs/REFERENCES.md: period 1.51110546287394 (given to 1e-14; ours agrees to ~5e-12, the level of
    # the rtol = 1e-12 integrations both values come from), Jacobi 3.046501.
    assert abs(o.period_nd - 1.51110546287394) < 1e-10
    assert round(o.jacobi, 6) == 3.046501
    assert o.state0_nd[0] == NRHO_9_2_SOUTH_SEED[0]  # x0 is held fixed
    np.testing.assert_allclose(o.state0_nd, NRHO_9_2_SOUTH_SEED, atol=1e-10)
    assert abs(o.period_s / 86400 - 6.562) < 5e-4


def test_nrho_apsides_match_reference():
    """Perilune about 3,200 km, apolune about 71,000 km (docs/REFERENCES.md).

    The orbit starts at apolune and, being x-z symmetric, reaches perilune at T/2."""
    o = nrho_9_2_south()
    half = o.period_nd / 2
    t = half + np.array([-1e-3, 0.0, 1e-3, half - 1e-3])
    X = propagate(o.state0_nd, 0.0, t, rtol=1e-12, atol=1e-12).states
    r_km = np.linalg.norm(X[:, :3] - [1 - MU, 0, 0], axis=1) * EARTH_MOON.length_km
    r0_km = np.linalg.norm(o.state0_nd[:3] - [1 - MU, 0, 0]) * EARTH_MOON.length_km
    assert 3000 < r_km[1] < 3400 and 70000 < r0_km < 72000
    assert r_km[0] > r_km[1] < r_km[2] and r_km[3] < r0_km  # extrema indeed


def test_butterfly_north_correction_matches_reference():
    north = correct_periodic_orbit(BUTTERFLY_NORTH_SEED, crossing=2)
    # docs/REFERENCES.md: z0 = 0.1735006299, vy0 = -0.0770822391, period 2.8074092, Jacobi 3.062636.
    assert abs(north.state0_nd[2] - 0.1735006299) < 1e-10
    assert abs(north.state0_nd[4] - (-0.0770822391)) < 1e-10
    assert abs(north.period_nd - 2.8074092) < 1e-7
    assert round(north.jacobi, 6) == 3.062636
    assert north.closure_error < 1e-9


def test_butterfly_south_is_the_closed_mirror():
    north = correct_periodic_orbit(BUTTERFLY_NORTH_SEED, crossing=2)
    south = butterfly_south()
    np.testing.assert_array_equal(south.state0_nd * [1, 1, -1, 1, 1, -1], north.state0_nd)
    assert south.state0_nd[2] < 0
    assert south.period_nd == north.period_nd
    assert south.closure_error < 1e-9
    assert abs(south.jacobi - north.jacobi) < 1e-14
    # Cross-check with the batch propagator (independent of the corrector's solve_ivp).
    back = propagate(south.state0_nd, 0.0, south.period_nd, rtol=1e-12, atol=1e-12).states
    assert np.max(np.abs(back - south.state0_nd)) < 1e-8
    assert abs(south.period_s / 86400 - 12.19) < 5e-3


def test_corrector_recovers_the_orbit_from_a_perturbed_seed():
    seed = np.array(NRHO_9_2_SOUTH_SEED)
    seed[2] += 2e-4
    seed[4] -= 2e-4
    o = correct_periodic_orbit(seed)
    ref = nrho_9_2_south()
    np.testing.assert_allclose(o.state0_nd, ref.state0_nd, atol=1e-9)
    assert abs(o.period_nd - ref.period_nd) < 1e-9 and o.closure_error < 1e-9


def test_corrector_rejects_non_symmetric_seeds():
    with pytest.raises(ValueError, match="perpendicular"):
        correct_periodic_orbit([1.02, 0.0, -0.18, 0.01, -0.1, 0.0])
    with pytest.raises(ValueError, match="6 finite"):
        correct_periodic_orbit([1.02, 0.0, -0.18])


def test_l2_approach_state_as_given():
    s = l2_approach_state()
    np.testing.assert_array_equal(
        s, [1.16429257222878, -0.0144369085836121, 0, -0.0389308426824481, 0.0153488211249537, 0])
    assert round(jacobi_constant(s), 6) == 3.170560


def test_cached_and_read_only():
    assert nrho_9_2_south() is nrho_9_2_south()
    assert butterfly_south() is butterfly_south()
    assert l2_approach_state() is l2_approach_state()
    for arr in (nrho_9_2_south().state0_nd, butterfly_south().state0_nd, l2_approach_state()):
        with pytest.raises(ValueError):
            arr[0] = 0.0
    with pytest.raises(AttributeError):
        nrho_9_2_south().period_nd = 1.0


def test_periodic_orbit_validates():
    with pytest.raises(ValueError):
        PeriodicOrbit(state0_nd=np.zeros(5), period_nd=1.0, jacobi=3.0, closure_error=0.0)
    with pytest.raises(ValueError):
        PeriodicOrbit(state0_nd=np.zeros(6), period_nd=-1.0, jacobi=3.0, closure_error=0.0)
