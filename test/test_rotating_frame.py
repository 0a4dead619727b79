"""The instantaneous rotating, pulsating Earth-Moon frame (hpgm_ros.astro.rotating_frame)."""
from __future__ import annotations

import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON
from hpgm_ros.astro.frames import FrameModel, synodic_to_eci
from hpgm_ros.astro.orbits import nrho_9_2_south
from hpgm_ros.astro.rotating_frame import gcrs_to_pulsating, pulsating_frame, pulsating_to_gcrs

MU = EARTH_MOON.mu
# An eccentric, inclined Moon state (km, km/s): perigee-ish distance, radial and out-of-plane motion.
MOON = np.array([3.2e5, 1.5e5, 6.0e4, -0.45, 0.85, 0.12])


def test_moon_and_earth_map_onto_themselves():
    f = pulsating_frame(MOON)
    np.testing.assert_allclose(f.C.T @ f.C, np.eye(3), atol=1e-15)
    moon_nd = np.array([1 - MU, 0, 0, 0, 0, 0.0])
    earth_nd = np.array([-MU, 0, 0, 0, 0, 0.0])
    # The Moon, at rest in its own frame, comes back as the real Moon state, position and velocity.
    np.testing.assert_allclose(pulsating_to_gcrs(moon_nd, MOON), MOON, rtol=1e-12)
    np.testing.assert_allclose(pulsating_to_gcrs(earth_nd, MOON), 0.0, atol=1e-9)


def test_round_trip_and_broadcast_over_epochs():
    rng = np.random.default_rng(4)
    s = rng.normal(size=(5, 7, 6)) * [1.0, 1.0, 0.3, 0.5, 0.5, 0.2]
    moons = MOON + rng.normal(size=(5, 1, 6)) * [2e4, 2e4, 5e3, 0.02, 0.02, 0.01]
    x = pulsating_to_gcrs(s, moons)
    assert x.shape == (5, 7, 6)
    back = gcrs_to_pulsating(x, moons)
    np.testing.assert_allclose(back, s, rtol=1e-11, atol=1e-12)
    # 1e-6 km round trip in km (the figure) on states of ~4e5 km
    np.testing.assert_allclose(pulsating_to_gcrs(back, moons), x, rtol=0, atol=1e-6)


def test_velocity_is_the_time_derivative_of_the_position():
    # A point fixed in the frame moves with it: its GCRS velocity is d/dt of its GCRS position
    # when the Moon moves on a Kepler-like arc (finite difference along the Moon's own motion).
    s = np.array([0.9, 0.1, -0.05, 0.0, 0.0, 0.0])
    r, v = MOON[:3], MOON[3:]
    gm = EARTH_MOON.gm_total_km3_s2

    def moon_at(dt):  # second-order Taylor step of the two-body Moon
        a = -gm * r / np.linalg.norm(r) ** 3
        return np.concatenate([r + v * dt + 0.5 * a * dt**2, v + a * dt])
    h = 10.0
    fd = (pulsating_to_gcrs(s, moon_at(h))[:3] - pulsating_to_gcrs(s, moon_at(-h))[:3]) / (2 * h)
    np.testing.assert_allclose(pulsating_to_gcrs(s, MOON)[3:], fd, rtol=1e-6)


def test_circular_equatorial_moon_gives_the_papers_synodic_to_eci():
    # The paper's model: Moon on a circle of radius l in the equator, rotating at n = 1 / time unit.
    model = FrameModel()
    c = model.constants
    state = nrho_9_2_south().state0_nd
    t = 1234.0
    moon_nd = np.array([1 - MU, 0, 0, 0, 0, 0.0])
    moon_eci = synodic_to_eci(moon_nd, t, model)
    got = pulsating_to_gcrs(state, moon_eci)
    np.testing.assert_allclose(got, synodic_to_eci(state, t, model), rtol=1e-9, atol=1e-6)
    assert abs(np.linalg.norm(moon_eci[:3]) - c.length_km) < 1e-6
