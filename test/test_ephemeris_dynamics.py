"""Ephemeris dynamics (Earth, Moon, Sun on DE421; J2; SRP) in the generic batch propagator."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hpgm_ros.astro import ephemeris_dynamics as ed
from hpgm_ros.astro.dynamics import (
    STATUS_EARTH_IMPACT,
    STATUS_MOON_IMPACT,
    STATUS_OK,
)
from hpgm_ros.astro.dynamics import (
    propagate as cr3bp_propagate,
)
from hpgm_ros.astro.ephemeris import DE421_END_JD_TDB, DE421_GM_KM3_S2, de421
from hpgm_ros.astro.frames import FrameModel
from hpgm_ros.astro.orbits import butterfly_south, l2_approach_state, nrho_9_2_south
from hpgm_ros.astro.propagation import (
    CR3BPModel,
    EphemerisModel,
    dynamics_model,
    propagate_eci,
)

L, T, V = ed.LENGTH_UNIT_KM, ed.TIME_UNIT_S, ed.VELOCITY_UNIT_KM_S
UNIT = np.array([L, L, L, V, V, V])
JD = 2460676.5                 # 2025-01-01T00:00 TDB
DAY = 86400.0 / T              # one day, nondim
MU_E = DE421_GM_KM3_S2["earth"]


@pytest.fixture(scope="module")
def moon0():
    return de421().moon_gcrs(JD)


@pytest.fixture(scope="module")
def states(moon0):
    """A GEO-like orbit, a HEO, a cislunar transfer-like state, one 20,000 km from the Moon (nondim)."""
    rm, vm = moon0
    x = np.array([
        [42164.0, 0.0, 0.0, 0.0, 3.0747, 0.0],
        [7000.0, 0.0, 0.0, 0.0, 9.5, 3.0],
        [-150000.0, 200000.0, 50000.0, -0.6, -0.5, 0.2],
        [*(rm + [20000.0, 0.0, 5000.0]), *(vm + [0.0, 0.4, 0.0])],
    ])
    return x / UNIT


# ---- right-hand side and Jacobian ------------------------------------------------------------
@pytest.mark.parametrize("kw", [{}, {"j2": True}, {"j2": True, "area_to_mass_m2_kg": 0.05, "reflectivity_cr": 1.3}])
def test_jacobian_matches_central_differences(states, kw):
    m = ed.EphemerisRHS(JD, **kw)
    x = states.copy()
    x[1, :3] = np.array([5000.0, 3000.0, 4000.0]) / L       # off the equator (J2 cross terms)
    t = np.array([0.0, 0.05, 0.1, 0.2])
    A = ed.ephemeris_jacobian(x, t, m)
    h = 1e-7
    for j in range(6):
        dp, dm = x.copy(), x.copy()
        dp[:, j] += h
        dm[:, j] -= h
        fd = (ed.ephemeris_rhs(dp, t, m) - ed.ephemeris_rhs(dm, t, m)) / (2 * h)
        scale = np.abs(A).max(axis=(1, 2))[:, None]
        np.testing.assert_allclose(A[:, :, j] / scale, fd / scale, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(A[:, :3, 3:], np.broadcast_to(np.eye(3), (4, 3, 3)))


@pytest.mark.parametrize("pole", ["gcrs-z", "cip"])
def test_j2_closed_form_on_the_equator_and_the_pole(pole):
    m = ed.EphemerisRHS(JD, j2=True, gm_km3_s2={"moon": 0.0, "sun": 0.0}, pole=pole)
    r = 7000.0
    k = ed.J2_EARTH * MU_E * ed.J2_EARTH_RADIUS_KM**2 / r**4
    p = m.pole                                         # the zonal axis (GCRS z or the CIP)
    q = np.cross(p, [0.0, 1.0, 0.0])
    q /= np.linalg.norm(q)                             # a direction in its equator
    a_eq = ed.ephemeris_rhs([*(r * q / L), 0, 0, 0], 0.0, m)[3:] * L / T**2
    a_pole = ed.ephemeris_rhs([*(r * p / L), 0, 0, 0], 0.0, m)[3:] * L / T**2
    # U = mu / r [1 - J2 (R/r)^2 P2(sin phi)]: radial a = -mu/r^2 - 1.5 k (equator), + 3 k (pole).
    np.testing.assert_allclose(a_eq, (-MU_E / r**2 - 1.5 * k) * q, rtol=1e-13, atol=1e-18)
    np.testing.assert_allclose(a_pole, (-MU_E / r**2 + 3.0 * k) * p, rtol=1e-13, atol=1e-18)
    if pole == "gcrs-z":
        np.testing.assert_array_equal(p, [0.0, 0.0, 1.0])
    else:   # the CIP of 2025: ~0.139 deg from the GCRS pole (precession-nutation since J2000)
        assert 0.13 < np.degrees(np.arccos(p[2])) < 0.15


def test_srp_is_cannonball_away_from_the_sun(states):
    am, cr = 0.02, 1.5
    a0 = ed.ephemeris_rhs(states, 0.0, ed.EphemerisRHS(JD))
    a1 = ed.ephemeris_rhs(states, 0.0, ed.EphemerisRHS(JD, area_to_mass_m2_kg=am, reflectivity_cr=cr))
    rs = de421().sun_gcrs(JD, velocity=False)
    d = states[:, :3] * L - rs                               # Sun -> object, km
    dn = np.linalg.norm(d, axis=1)
    expect = (cr * am * ed.SOLAR_PRESSURE_1AU_N_M2 * 1e-3 * (ed.AU_KM / dn) ** 2)[:, None] * d / dn[:, None]
    np.testing.assert_allclose((a1 - a0)[:, 3:] * L / T**2, expect, rtol=1e-6)
    assert 4.5e-6 < ed.SOLAR_PRESSURE_1AU_N_M2 < 4.6e-6


def test_indirect_terms_cancel_the_direct_ones_at_the_earth_centre():
    # With the Earth's own gravity off, a particle at the origin feels only the tides, which
    # vanish there: the indirect terms cancel the direct Moon (~0.012) and Sun (~2.2) terms.
    m = ed.EphemerisRHS(JD, gm_km3_s2={"earth": 0.0})
    a = ed.ephemeris_rhs([1e-9, 0, 0, 0, 0, 0], 0.0, m)[3:]
    assert np.linalg.norm(a) < 1e-10             # tidal gradient ~0.02 per unit length x 1e-9
    m_direct = ed.EphemerisRHS(JD, gm_km3_s2={"earth": 0.0, "moon": 0.0})
    m_direct.gm_s = 0.0                          # drop the Sun's indirect term only
    assert np.linalg.norm(ed.ephemeris_rhs([1e-9, 0, 0, 0, 0, 0], 0.0, m_direct)[3:]) > 1.0


# ---- propagation -----------------------------------------------------------------------------
def test_two_body_energy_is_conserved():
    m = ed.EphemerisRHS(JD, gm_km3_s2={"moon": 0.0, "sun": 0.0})
    rp, e = 7000.0, 0.6
    vp = np.sqrt(MU_E * (1 + e) / rp)
    x0 = np.array([[rp, 0, 0, 0, vp * 0.8, vp * 0.6]]) / UNIT
    res = ed.propagate(x0, 0.0, np.linspace(0.1, 2.0, 20) * DAY, model=m, rtol=1e-12, atol=1e-14)
    s = res.states[:, 0] * UNIT
    energy = 0.5 * np.sum(s[:, 3:] ** 2, axis=1) - MU_E / np.linalg.norm(s[:, :3], axis=1)
    e0 = 0.5 * vp**2 - MU_E / rp
    assert np.all(res.status == STATUS_OK)
    assert np.max(np.abs(energy / e0 - 1.0)) < 1e-10
    # Angular momentum too (central force).
    h = np.cross(s[:, :3], s[:, 3:])
    h0 = np.cross(x0[0, :3] * L, x0[0, 3:] * V)
    np.testing.assert_allclose(h, np.broadcast_to(h0, h.shape), rtol=0, atol=1e-10 * np.linalg.norm(h0))


def test_batch_matches_solve_ivp_and_the_direct_ephemeris(states):
    m = ed.EphemerisRHS(JD, j2=True)
    t_out = np.array([0.3, 1.0]) * DAY
    res = ed.propagate(states, 0.0, t_out, model=m, rtol=1e-12, atol=1e-13)
    ref_m = ed.EphemerisRHS(JD, j2=True, bodies="jplephem")          # the file itself, per call
    for i, x in enumerate(states):
        sol = solve_ivp(lambda t, s: ed.ephemeris_rhs(s, t, ref_m), (0.0, t_out[-1]), x,
                        method="DOP853", rtol=1e-12, atol=1e-13, t_eval=t_out)
        assert sol.success
        err_km = np.linalg.norm((res.states[:, i, :3] - sol.y[:3].T) * L, axis=1)
        assert err_km.max() < 1e-3, (i, err_km)


def test_particle_in_lunar_orbit_stays_with_the_de421_moon(moon0):
    rm, vm = moon0
    a = 5000.0
    vc = np.sqrt(DE421_GM_KM3_S2["moon"] / a)
    x0 = np.concatenate([rm + [a, 0, 0], vm + [0, vc, 0]]) / UNIT
    t_out = np.linspace(0.25, 1.0, 4)
    res = ed.propagate(x0, 0.0, t_out * DAY, epoch_jd_tdb=JD, rtol=1e-12, atol=1e-14)
    rm_t = de421().moon_gcrs(JD + t_out, velocity=False)
    d = np.linalg.norm(res.states[:, :3] * L - rm_t, axis=1)
    # Near-Keplerian about the Moon (Earth tide ~2e-4 of lunar gravity): the particle follows the
    # Moon of the RHS, so a Moon misplaced there (or shifted in time: ~1 km per second) shows.
    assert np.all(np.abs(d - a) < 20.0), d


def test_stm_matches_central_differences_of_the_flow(states):
    m = ed.EphemerisRHS(JD, j2=True)
    t1 = 1.0 * DAY
    res = ed.propagate(states, 0.0, t1, model=m, stm=True, rtol=1e-12, atol=1e-14)
    # The HEO's STM reaches 1e5 (perigee passes): small steps keep the O(h^2) error below 1e-6.
    h = 1e-8
    n = states.shape[0]
    pert = np.concatenate([states[None] + s * h * np.eye(6)[:, None, :] for s in (1.0, -1.0)])  # (12, n, 6)
    flow = ed.propagate(pert.reshape(-1, 6), 0.0, t1, model=m, rtol=1e-13, atol=1e-15).states
    sp, sm = flow.reshape(2, 6, n, 6)
    fd = np.moveaxis((sp - sm) / (2 * h), 0, -1)                      # (n, 6, 6): column j
    scale = np.abs(fd).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(res.stm / scale, fd / scale, rtol=0, atol=1e-6)


def test_impacts_stop_particles_and_freeze_their_states(moon0):
    rm, vm = moon0
    u = rm / np.linalg.norm(rm)
    x = np.array([
        [30000.0, 0.0, 0.0, -5.0, 0.0, 0.0],                          # falls onto the Earth
        [*(rm - 15000.0 * u), *(vm + 2.0 * u)],                        # falls onto the Moon
        [42164.0, 0.0, 0.0, 0.0, 3.0747, 0.0],                         # stays up
    ]) / UNIT
    t_out = np.array([0.5, 1.0]) * DAY
    res = ed.propagate(x, 0.0, t_out, epoch_jd_tdb=JD)
    assert res.status.tolist() == [STATUS_EARTH_IMPACT, STATUS_MOON_IMPACT, STATUS_OK]
    assert res.t_stop_nd[0] < t_out[0] and res.t_stop_nd[1] < t_out[0]
    np.testing.assert_array_equal(res.states[0, :2], res.states[1, :2])
    r_e = np.linalg.norm(res.states[0, 0, :3]) * L
    r_m = np.linalg.norm(res.states[0, 1, :3] * L - de421().moon_gcrs(JD + res.t_stop_nd[1] * T / 86400.0)[0])
    assert 6378.0 * 0.8 < r_e < 6378.137 + 500 and 1737.4 * 0.5 < r_m < 1737.4 + 500


def test_outside_the_ephemeris_raises_before_integrating():
    jd = DE421_END_JD_TDB - 1.0
    x = np.array([[42164.0, 0, 0, 0, 3.0747, 0]]) / UNIT
    with pytest.raises(ValueError, match=r"2053-10-09"):
        ed.propagate(x, 0.0, 2.0 * DAY, epoch_jd_tdb=jd)
    ed.propagate(x, 0.0, 0.5 * DAY, epoch_jd_tdb=jd)                 # inside: fine
    with pytest.raises(ValueError, match=r"1899-07-29"):
        EphemerisModel(2414000.5)


# ---- model objects (dynamics: cr3bp | ephemeris) ---------------------------------------------
def test_ephemeris_model_propagate_eci_and_stm_in_km(states):
    model = dynamics_model("ephemeris", epoch_jd_tdb=JD)
    assert model.name == "ephemeris" and model.ephemeris_name == "de421.bsp"
    x_km = states * UNIT
    t0, t1 = 600.0, 600.0 + 6 * 3600.0
    out = model.propagate_eci(x_km, t0, t1, stm=True)
    assert out.states_eci.shape == (4, 6) and out.stm_eci.shape == (4, 6, 6) and out.ok.all()
    via = propagate_eci(x_km, t0, t1, model, stm=True)
    np.testing.assert_array_equal(via.states_eci, out.states_eci)
    many = model.propagate_eci(x_km, t0, np.array([t1, t0 + 3600.0]))
    assert many.states_eci.shape == (2, 4, 6)
    np.testing.assert_allclose(many.states_eci[0], out.states_eci, rtol=1e-9, atol=1e-6)
    # ECI STM in km, km/s: central differences with 1 m and 1 mm/s.
    h = np.array([1e-3] * 3 + [1e-6] * 3)
    for j in (0, 4):
        dp, dm = x_km.copy(), x_km.copy()
        dp[:, j] += h[j]
        dm[:, j] -= h[j]
        fd = (model.propagate_eci(dp, t0, t1).states_eci - model.propagate_eci(dm, t0, t1).states_eci) / (2 * h[j])
        np.testing.assert_allclose(out.stm_eci[:, :, j], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_cr3bp_model_is_the_existing_propagate_eci():
    fm = FrameModel()
    model = dynamics_model("cr3bp", frame_model=fm)
    assert isinstance(model, CR3BPModel) and model.name == "cr3bp"
    x = np.array([[300000.0, 50000.0, -60000.0, 0.1, 0.8, 0.05]])
    a = propagate_eci(x, 0.0, 7200.0, fm, stm=True)
    b = model.propagate_eci(x, 0.0, 7200.0, stm=True)
    np.testing.assert_array_equal(a.states_eci, b.states_eci)
    np.testing.assert_array_equal(a.stm_eci, b.stm_eci)
    c = model.propagate_eci(x, 0.0, np.array([3600.0, 7200.0]))
    assert c.states_eci.shape == (2, 1, 6)
    # two outputs instead of one: the same arithmetic, in another array shape (rounding level)
    np.testing.assert_allclose(c.states_eci[1], a.states_eci, rtol=1e-12, atol=0)
    with pytest.raises(ValueError, match="unknown dynamics"):
        dynamics_model("nbody")


# ---- the CR3BP path is unchanged by the generic-core refactor --------------------------------
# Recorded with the pre-refactor propagator (commit 41245b2): particles below, t0 = 0.3,
# outputs [1.1, 0.6, 2.0, 1.1] with the STM; and the same particles backward to -1.5.
_CR3BP_AT_2 = np.array([
    [1.0196711173498731e+00, -1.8995670868023902e-02, -1.7304681860726309e-01, -2.4813183862785772e-02,
     -9.5094165873133324e-02, 9.6599925619847538e-02],
    [9.7029226838527582e-01, -1.6138116153913331e-02, -1.4289748902505861e-01, -2.0920431847152466e-02,
     -4.4600269430185448e-02, 1.8495262432681686e-01],
    [1.2292751297743618e+00, -2.0369746727131016e-02, 0.0, 1.3191759290103114e-01,
     -1.2301054700445989e-01, 0.0],
    [5.8732028516382137e+01, -9.9791614801571754e+01, -4.9999506409805690e+01, -6.3849423256593120e+01,
     -1.1583425042771121e+02, -2.9999604315949998e+01],
    [2.0025733324644786e+00, 4.7204121350880586e+00, 1.0287540832827915e+00, 5.3496955090062706e+00,
     4.7545325241765335e-01, 4.0914392292937374e-01],
    [3.8170410881636541e-03, 2.2711974603426663e-03, 0.0, -9.5196366183842702e+00,
     -3.4997859071804333e-01, 0.0],
])
_CR3BP_STM_NRHO_AT_2 = np.array([
    [-1.8760494900525495, 1.727908314714531, -1.1482479539337893, -0.5483877629621202,
     -1.0874959038854535, 0.16130378366108117],
    [0.5478744294138811, -1.0989105501096523, -1.4072658928924073, 0.9472438926149634,
     0.3074161498215563, -0.16583881635227976],
    [0.42541580214582553, 0.021115679558188185, 2.052583781465148, 0.07651318092562878,
     0.47597123433164784, 0.21636490462210062],
    [-0.3805134787305988, 0.5919413535955544, -2.4501351386446024, -0.04479711167672895,
     0.02015417140602358, -0.14839203264814899],
    [1.1362149869135554, -0.9467700330491933, 2.456348997368556, -0.8463716729524874,
     1.235758059417697, -0.24021762811474018],
    [1.6280477811172471, -0.02967388337683624, 6.524718677599409, -0.3857050701044571,
     2.2024056379018724, 0.9429812080255008],
])
_CR3BP_BACK = np.array([
    [1.0220129391790986e+00, -1.1465973440351702e-03, -1.8206545373109320e-01, -1.4666937034048862e-03,
     -1.0322789966726331e-01, 5.5891153527199908e-03],
    [9.7329643831520019e-01, 5.6535325715225491e-03, -1.6668737146303536e-01, 7.8639756910714193e-03,
     -5.7742170744130600e-02, -5.6774339681952335e-02],
    [1.3534233722076532e+00, 1.9159292506674819e-01, 0.0, -2.0136094382914793e-01,
     -3.8599368423164065e-01, 0.0],
    [6.1021564173153912e+01, -7.9516699759041941e+01, 4.5996108884776092e+01, -1.1872597271276970e+02,
     -6.1099600203291793e+00, -2.9997200334214529e+01],
    [1.0473376714310976e+00, 3.1702693578882521e+00, -6.5084600261581904e-01, 1.8276074779891522e+00,
     -3.2138763514771722e+00, 6.3544619899420163e-01],
    [3.8170410881636541e-03, -2.2711974603426663e-03, 0.0, 9.5196366183842702e+00,
     -3.4997859071804333e-01, 0.0],
])


def test_cr3bp_results_unchanged_by_the_refactor():
    X = np.array([nrho_9_2_south().state0_nd, butterfly_south().state0_nd, l2_approach_state(),
                  [3.0, -2.0, 1.0, 50.0, 40.0, -30.0], [-0.5, 0.8, 0.3, -2.0, 1.0, 0.5],
                  [0.05, 0.0, 0.0, 0.0, 0.2, 0.0]])
    r = cr3bp_propagate(X, 0.3, np.array([1.1, 0.6, 2.0, 1.1]), stm=True)
    # Bit-identical on the recording machine; 1e-10 relative allows other CPUs' rounding. The last
    # particle hits the Earth: its stopped state (inside the impact radius, at ~10 nondimensional
    # speed) amplifies rounding (3e-8 relative seen with AVX2 kernels), so only its status counts.
    np.testing.assert_allclose(r.states[2][:5], _CR3BP_AT_2[:5], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(r.stm[2, 0], _CR3BP_STM_NRHO_AT_2, rtol=1e-9, atol=1e-11)
    assert r.status.tolist() == [0, 0, 0, 0, 0, 1]
    b = cr3bp_propagate(X, 0.0, -1.5)
    np.testing.assert_allclose(b.states[:5], _CR3BP_BACK[:5], rtol=1e-10, atol=1e-13)
    assert b.status.tolist() == [0, 0, 0, 0, 0, 1]
