"""Named force models of the ephemeris dynamics (analysis.models.build_models presets)."""
from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pytest

from hpgm_ros.analysis.models import DEFAULT_AMR_M2_PER_KG, FORCE_MODELS, build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION
from hpgm_ros.astro.propagation import EphemerisModel
from hpgm_ros.scenarios.realsky import FORCE_MODEL_NAMES, epoch_jd_tdb

EPOCH = datetime(2022, 1, 15, tzinfo=timezone.utc)


def _models(**kw):
    base = dict(frames="iers", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD, angles="radec",
                dynamics="ephemeris")
    base.update(kw)
    return build_models(**base)


def test_presets_are_named_alike_in_both_modules():
    assert FORCE_MODELS == FORCE_MODEL_NAMES
    assert FORCE_MODELS[:3] == ("point-mass", "j2", "j2-srp")


def test_point_mass_is_the_default_ephemeris_model():
    m = _models()
    d = m.describe()
    assert d["force_model"] == "point-mass" and d["amr_m2_per_kg"] is None
    rhs, ref = m.dynamics.rhs, EphemerisModel(epoch_jd_tdb(EPOCH)).rhs
    assert not rhs.j2 and rhs.area_to_mass_m2_kg == 0.0
    assert (rhs.gm_e, rhs.gm_m, rhs.gm_s, rhs.gm_s_direct) == (ref.gm_e, ref.gm_m, ref.gm_s, ref.gm_s_direct)
    x = np.array([[7000.0, 100.0, -300.0, 0.5, 7.2, 1.0], [300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    a = m.dynamics.propagate_eci(x, 0.0, 40000.0)
    b = EphemerisModel(epoch_jd_tdb(EPOCH)).propagate_eci(x, 0.0, 40000.0)
    np.testing.assert_array_equal(a.states_eci, b.states_eci)


def test_srp_presets_carry_the_area_to_mass_ratio_and_refuse_misuse():
    m = _models(force_model="j2-srp", amr_m2_per_kg=0.027, reflectivity_cr=1.3)
    d = m.describe()
    assert (d["force_model"], d["amr_m2_per_kg"], d["reflectivity_cr"]) == ("j2-srp", 0.027, 1.3)
    assert m.dynamics.rhs.j2 and m.dynamics.area_to_mass_m2_kg == 0.027
    assert _models(force_model="j2-srp").describe()["amr_m2_per_kg"] == DEFAULT_AMR_M2_PER_KG
    j2 = _models(force_model="j2")
    assert j2.dynamics.rhs.j2 and j2.dynamics.area_to_mass_m2_kg == 0.0
    assert j2.describe()["amr_m2_per_kg"] is None
    with pytest.raises(ValueError, match="SRP"):
        _models(force_model="j2", amr_m2_per_kg=0.02)
    with pytest.raises(ValueError, match="force_model must be one of"):
        _models(force_model="j2-moon")
    with pytest.raises(ValueError, match=">= 0"):
        _models(force_model="j2-srp", amr_m2_per_kg=-1.0)
    with pytest.raises(ValueError, match="point masses only"):
        build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD, force_model="j2")
    with pytest.raises(ValueError, match="point masses only"):
        _models(dynamics="cr3bp", force_model="j2-srp")
    paper = build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD)
    assert paper.describe()["force_model"] == "point-mass"


def test_with_area_to_mass_is_a_copy_sharing_the_ephemeris():
    m = _models(force_model="j2-srp", amr_m2_per_kg=0.01).dynamics
    m2 = m.with_area_to_mass(0.03)
    assert m.area_to_mass_m2_kg == 0.01 and m2.area_to_mass_m2_kg == 0.03
    assert m2.rhs.ephemeris is m.rhs.ephemeris and m2.rhs.j2
    d = m2.describe()
    assert d["zonal_degrees"] == [2] and d["pole"] == "cip" and d["area_to_mass_m2_kg"] == 0.03
    assert d["shadow"] == "conical Earth+Moon" and d["ephemeris"] == "de421.bsp"
    x = np.array([[300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    d1 = m.propagate_eci(x, 0.0, 5 * 86400.0).states_eci - m.with_area_to_mass(0.0).propagate_eci(
        x, 0.0, 5 * 86400.0).states_eci
    d3 = m2.propagate_eci(x, 0.0, 5 * 86400.0).states_eci - m.with_area_to_mass(0.0).propagate_eci(
        x, 0.0, 5 * 86400.0).states_eci
    # SRP displacement grows linearly with the ratio (to first order): 0.03 gives ~3x 0.01's.
    assert 10.0 < np.linalg.norm(d1[0, :3]) and abs(np.linalg.norm(d3[0, :3]) / np.linalg.norm(d1[0, :3]) - 3) < 0.05


# ---- physics of the forces (numpy backend; the numba twin at the end) --------------------------
from hpgm_ros.astro import ephemeris_dynamics as ed  # noqa: E402
from hpgm_ros.astro.ephemeris import de421  # noqa: E402

L, T, V = ed.LENGTH_UNIT_KM, ed.TIME_UNIT_S, ed.VELOCITY_UNIT_KM_S
UNIT = np.array([L, L, L, V, V, V])
JD = 2459595.5                       # 2022-01-15T00:00 TDB (the Chang'e 5-T1 arc)
MU_E = ed.DE421_GM_KM3_S2["earth"]
ACC = L / T**2                       # nondim acceleration -> km/s^2


def _earth_only(**kw):
    return ed.EphemerisRHS(JD, gm_km3_s2={"moon": 0.0, "sun": 0.0}, **kw)


@pytest.mark.parametrize("deg", [(2,), (3,), (4,), (2, 3, 4)])
def test_zonal_acceleration_is_the_gradient_of_the_zonal_potential(deg):
    m = _earth_only(j2=2 in deg, j3=3 in deg, j4=4 in deg, pole="cip")
    rng = np.random.default_rng(3)
    r = rng.normal(size=(6, 3))
    r *= (rng.uniform(6600.0, 40000.0, 6) / np.linalg.norm(r, axis=1))[:, None] / L
    x = np.concatenate([r, np.zeros_like(r)], axis=1)
    a = ed.ephemeris_rhs(x, 0.0, m)[:, 3:] + MU_E / L**3 * T**2 * r / np.linalg.norm(r, axis=1)[:, None] ** 3
    h = 1e-6 * np.linalg.norm(r, axis=1)
    grad = np.empty_like(r)
    for j in range(3):
        dp, dm = x.copy(), x.copy()
        dp[:, j] += h
        dm[:, j] -= h
        grad[:, j] = (ed.zonal_potential(m, dp) - ed.zonal_potential(m, dm)) / (2 * h)
    np.testing.assert_allclose(a, grad, rtol=0, atol=1e-7 * np.abs(a).max())
    # Sizes: J2 at 1 Earth radius ~1e-3 of central gravity; J3 and J4 ~1e-6.
    j = {2: ed.J2_EARTH, 3: ed.J3_EARTH, 4: ed.J4_EARTH}
    assert abs(ed.J3_EARTH / ed.J2_EARTH) < 3e-3 and abs(ed.J4_EARTH / ed.J2_EARTH) < 2e-3
    assert all(j[n] != 0.0 for n in deg)


def test_cip_pole_rotates_the_zonal_field_rigidly():
    """a(r; pole p) = Q a(Q^T r; pole z) for a rotation Q taking z to p."""
    mc = _earth_only(j2=True, j3=True, j4=True, pole="cip")
    mz = _earth_only(j2=True, j3=True, j4=True, pole="gcrs-z")
    p = mc.pole
    k = np.cross([0.0, 0.0, 1.0], p)
    s, c = np.linalg.norm(k), p[2]
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]]) / s
    Q = np.eye(3) + s * K + (1 - c) * K @ K
    np.testing.assert_allclose(Q @ [0, 0, 1.0], p, atol=1e-15)
    r = np.array([[7000.0, -2000.0, 3000.0], [-5000.0, 9000.0, -12000.0]]) / L
    xc = np.concatenate([r, np.zeros_like(r)], axis=1)
    xz = np.concatenate([r @ Q, np.zeros_like(r)], axis=1)            # Q^T r, row-wise
    ac = ed.ephemeris_rhs(xc, 0.0, mc)[:, 3:]
    az = ed.ephemeris_rhs(xz, 0.0, mz)[:, 3:] @ Q.T                   # Q a, row-wise
    np.testing.assert_allclose(ac, az, rtol=1e-12)


def test_srp_magnitude_at_one_au_is_the_hand_formula():
    # Hand: a = Cr (A/m) S / c = 1 x 0.027 m^2/kg x 1361 W/m^2 / 299792458 m/s = 1.2257e-7 m/s^2.
    hand_km_s2 = 0.027 * 1361.0 / 299792458.0 * 1e-3
    assert abs(hand_km_s2 - 1.2257e-10) < 1e-14
    m0 = ed.EphemerisRHS(JD)
    m1 = ed.EphemerisRHS(JD, area_to_mass_m2_kg=0.027)
    rs = de421().sun_gcrs(JD, velocity=False)
    x = np.array([[*(-0.3 * rs / np.linalg.norm(rs) * 384400.0 + [0, 0, 50000.0]), 0, 0, 0]]) / UNIT  # lit
    assert m1.lit_fraction(x, 0.0)[0] == 1.0
    da = (ed.ephemeris_rhs(x, 0.0, m1) - ed.ephemeris_rhs(x, 0.0, m0))[0, 3:] * ACC
    d = x[0, :3] * L - rs
    dn = np.linalg.norm(d)
    np.testing.assert_allclose(np.linalg.norm(da) * (dn / ed.AU_KM) ** 2, hand_km_s2, rtol=1e-9)
    np.testing.assert_allclose(da / np.linalg.norm(da), d / dn, atol=1e-9)     # away from the Sun
    # Per-particle ratios: each particle feels its own.
    mp = ed.EphemerisRHS(JD, area_to_mass_m2_kg=np.array([0.0, 0.027, 0.054]))
    xs = np.repeat(x, 3, axis=0)
    dap = (ed.ephemeris_rhs(xs, 0.0, mp) - ed.ephemeris_rhs(xs, 0.0, m0))[:, 3:] * ACC
    np.testing.assert_allclose(np.linalg.norm(dap, axis=1), np.array([0.0, 1.0, 2.0]) * np.linalg.norm(da), rtol=1e-9,
                               atol=1e-20)


def _disc_fraction(obs, sun, body, r_sun, r_body, n=801):
    """Independent check: the visible fraction of the solar disc by direct sampling (a grid of
    directions on the disc, each tested against the body's disc)."""
    u = (sun - obs) / np.linalg.norm(sun - obs)
    a = np.arcsin(r_sun / np.linalg.norm(sun - obs))
    b = np.arcsin(r_body / np.linalg.norm(body - obs))
    wb = (body - obs) / np.linalg.norm(body - obs)
    e1 = np.cross(u, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    g = np.linspace(-a, a, n)
    X, Y = np.meshgrid(g, g)
    inside = X**2 + Y**2 <= a * a
    rho = np.hypot(X, Y)[inside]
    phi = np.arctan2(Y, X)[inside]
    dirs = (np.cos(rho)[:, None] * u + np.sin(rho)[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2))
    covered = np.arccos(np.clip(dirs @ wb, -1, 1)) < b
    return 1.0 - covered.mean()


def test_conical_shadow_full_sun_umbra_penumbra_and_the_moon():
    m = ed.EphemerisRHS(JD, area_to_mass_m2_kg=0.027)
    rs = de421().sun_gcrs(JD, velocity=False)
    rm = de421().moon_gcrs(JD)[0]
    us = rs / np.linalg.norm(rs)
    perp = np.cross(us, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    Re, Rs, Rm = ed.EARTH_SHADOW_RADIUS_KM, ed.SUN_RADIUS_KM, ed.MOON_SHADOW_RADIUS_KM
    d = 42164.0
    # Penumbra edges at distance d behind the Earth (small-angle cone geometry, checked below
    # by sampling): umbra half-width Re - d (Rs - Re) / |r_S|, penumbra Re + d (Rs + Re) / |r_S|.
    w_umbra = Re - d * (Rs - Re) / np.linalg.norm(rs)
    w_pen = Re + d * (Rs + Re) / np.linalg.norm(rs)
    offsets = [w_umbra - 20.0, 0.5 * (w_umbra + w_pen), w_pen + 20.0]
    pos = np.array([-d * us + o * perp for o in offsets] + [d * us])        # umbra, penumbra, lit x2
    x = np.concatenate([pos, np.zeros_like(pos)], axis=1) / UNIT
    nu = m.lit_fraction(x, 0.0)
    assert nu[0] == 0.0 and nu[2] == 1.0 and nu[3] == 1.0
    assert 0.0 < nu[1] < 1.0
    ref = _disc_fraction(pos[1], rs, np.zeros(3), Rs, Re)
    assert abs(nu[1] - ref) < 5e-3, (nu[1], ref)
    # The Moon: on the Sun-Moon line 3000 km behind it (its umbra is ~374,000 km long) -> 0;
    # one lunar radius off that line -> in its penumbra (1723-1751 km there), checked by sampling.
    um = (rm - rs) / np.linalg.norm(rm - rs)
    pm = np.cross(um, [0.0, 0.0, 1.0])
    pm /= np.linalg.norm(pm)
    pos_m = np.array([rm + 3000.0 * um, rm + 3000.0 * um + Rm * pm])
    xm = np.concatenate([pos_m, np.zeros_like(pos_m)], axis=1) / UNIT
    num = m.lit_fraction(xm, 0.0)
    assert num[0] == 0.0 and 0.0 < num[1] < 1.0
    assert abs(num[1] - _disc_fraction(pos_m[1], rs, rm, Rs, Rm)) < 5e-3
    # The shadow scales SRP (and only SRP): the acceleration in the umbra equals the no-SRP one.
    a0 = ed.ephemeris_rhs(x, 0.0, ed.EphemerisRHS(JD))
    a1 = ed.ephemeris_rhs(x, 0.0, m)
    np.testing.assert_array_equal(a1[0], a0[0])
    da = np.linalg.norm((a1 - a0)[:, 3:], axis=1)
    np.testing.assert_allclose(da[1], nu[1] * da[2], rtol=2e-3)       # same distance from the Sun to 2e-3


def test_j2_secular_node_rate_about_the_true_pole():
    """dOmega/dt = -3/2 n J2 (R / p)^2 cos i (the node about the zonal axis, here the CIP)."""
    m = _earth_only(j2=True, pole="cip")
    a, e, inc = 12000.0, 0.3, np.radians(40.0)
    p_ax = m.pole
    e1 = np.cross([0.0, 1.0, 0.0], p_ax)
    e1 /= np.linalg.norm(e1)                     # the node line at t = 0, in the pole's equator
    e2 = np.cross(p_ax, e1)
    rp = a * (1 - e)
    vp = np.sqrt(MU_E * (1 + e) / rp)
    r0 = rp * (np.cos(inc) * e2 + np.sin(inc) * p_ax)   # perigee at the ascending node + 90 deg
    v0 = -vp * e1
    x0 = np.concatenate([r0, v0])[None, :] / UNIT
    days = np.linspace(0.0, 3.0, 61)[1:]
    res = ed.propagate(x0, 0.0, days * 86400.0 / T, model=m, rtol=1e-11, atol=1e-13)
    s = res.states[:, 0] * UNIT
    h = np.cross(s[:, :3], s[:, 3:])
    node = np.cross(p_ax, h)                           # the node vector about the pole
    raan = np.unwrap(np.arctan2(node @ e2, node @ e1))
    rate = np.polyfit(days * 86400.0, raan, 1)[0]
    n = np.sqrt(MU_E / a**3)
    expect = -1.5 * n * ed.J2_EARTH * (ed.J2_EARTH_RADIUS_KM / (a * (1 - e * e))) ** 2 * np.cos(inc)
    assert abs(rate / expect - 1.0) < 0.02, (rate, expect)
    print(f"node rate {rate:.6e} rad/s, secular formula {expect:.6e} ({rate / expect - 1:+.2%})")
    assert abs(raan[-1]) > np.radians(2.0)            # ~3 deg in 3 days: a measurable drift


def test_jacobian_with_zonals_and_shadowed_srp_matches_central_differences():
    amr = np.array([0.02, 0.05, 0.0, 0.01])
    m = ed.EphemerisRHS(JD, j2=True, j3=True, j4=True, area_to_mass_m2_kg=amr, reflectivity_cr=1.3)
    x = np.array([[7000.0, 3000.0, 4000.0, 0.0, 6.0, 2.0], [42164.0, 500.0, 3000.0, 0.0, 3.07, 0.2],
                  [-150000.0, 200000.0, 50000.0, -0.6, -0.5, 0.2], [300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]]) / UNIT
    t = np.array([0.0, 0.05, 0.1, 0.2])
    nu = m.lit_fraction(x, t)
    assert np.all((nu == 0.0) | (nu == 1.0))           # none on a shadow edge (the gradient is nu's)
    A = ed.ephemeris_jacobian(x, t, m)
    h = 1e-7
    for j in range(6):
        dp, dm = x.copy(), x.copy()
        dp[:, j] += h
        dm[:, j] -= h
        fd = (ed.ephemeris_rhs(dp, t, m) - ed.ephemeris_rhs(dm, t, m)) / (2 * h)
        scale = np.abs(A).max(axis=(1, 2))[:, None]
        np.testing.assert_allclose(A[:, :, j] / scale, fd / scale, rtol=0, atol=1e-6)


def test_per_particle_area_to_mass_rides_with_its_particle():
    x = np.array([[300000.0, 1e5, 2e4, -0.3, 0.6, 0.1], [-150000.0, 200000.0, 50000.0, -0.6, -0.5, 0.2],
                  [7000.0, 0.0, 0.0, 0.0, 9.5, 3.0]])
    amr = np.array([0.03, 0.0, 0.01])
    m = EphemerisModel(JD, j2=True, area_to_mass_m2_kg=amr)
    t = np.array([3 * 3600.0, 2 * 86400.0])
    many = m.propagate_eci(x, 0.0, t).states_eci
    for i in range(3):
        one = m.with_area_to_mass(float(amr[i])).propagate_eci(x[i:i + 1], 0.0, t).states_eci
        np.testing.assert_allclose(many[:, i], one[:, 0], rtol=1e-12, atol=1e-9)
    with pytest.raises(ValueError, match="3 per-particle area-to-mass ratios for 2 particles"):
        m.propagate_eci(x[:2], 0.0, 100.0)
    with pytest.raises(ValueError, match=">= 0"):
        m.with_area_to_mass(np.array([0.01, -0.01, 0.0]))
    assert m.with_area_to_mass(0.02).rhs.per_particle_amr is False


def test_stm_and_amr_column_match_finite_differences_of_the_flow():
    """Phi and d x / d AMR of a j2-j3-j4-srp propagation (2 days, lit) vs central differences."""
    m = EphemerisModel(JD, j2=True, j3=True, j4=True, area_to_mass_m2_kg=0.027)
    x0 = np.array([[0.0, 0.0, 45000.0, 2.9, 0.5, 0.3], [300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    t1 = 2 * 86400.0
    ts = np.linspace(0.0, t1, 100)
    path = m.propagate_eci(x0, 0.0, ts).states_eci
    # Away from shadow edges (the STM leaves out the lit fraction's slope; docs/REALSKY.md).
    assert np.all(m.rhs.lit_fraction(path.reshape(-1, 6) / UNIT, np.repeat(ts, 2) / T) == 1.0)
    res = m.propagate_eci(x0, 0.0, t1, stm=True, amr_partial=True)
    assert res.stm_eci.shape == (2, 6, 6) and res.amr_partial.shape == (2, 6)
    tight = dict(rtol=1e-13, atol=1e-15)
    steps = np.array([1e-2, 1e-2, 1e-2, 1e-6, 1e-6, 1e-6])
    # All 24 perturbed starts in one batch: [particle, column, +/-].
    pert = np.repeat(x0[:, None, None, :], 6, axis=1).repeat(2, axis=2).copy()
    for j in range(6):
        pert[:, j, 0, j] += steps[j]
        pert[:, j, 1, j] -= steps[j]
    end = m.propagate_eci(pert.reshape(-1, 6), 0.0, t1, **tight).states_eci.reshape(2, 6, 2, 6)
    fd = np.transpose((end[:, :, 0] - end[:, :, 1]) / (2 * steps[None, :, None]), (0, 2, 1))  # (i, row, col)
    h = 1e-3
    fa = (m.with_area_to_mass(0.027 + h).propagate_eci(x0, 0.0, t1, **tight).states_eci
          - m.with_area_to_mass(0.027 - h).propagate_eci(x0, 0.0, t1, **tight).states_eci) / (2 * h)
    for i in range(2):
        assert np.max(np.abs(res.stm_eci[i] - fd[i]) / (np.abs(fd[i]).max(axis=0))) < 1e-5
        np.testing.assert_allclose(res.amr_partial[i], fa[i], rtol=1e-5, atol=1e-6 * np.abs(fa[i]).max())
    # ~ 1/2 a t^2 per unit AMR: 1.23e-10 / 0.027 km/s^2 x (2 d)^2 / 2 ~ 70 km per m^2/kg.
    assert 20.0 < np.linalg.norm(res.amr_partial[1, :3]) < 200.0
    # Multi-output: (M, N, 6); the state and STM are those without the extra column.
    multi = m.propagate_eci(x0, 0.0, np.array([t1 / 2, t1]), stm=True, amr_partial=True)
    assert multi.amr_partial.shape == (2, 2, 6)
    np.testing.assert_allclose(multi.amr_partial[1], res.amr_partial, rtol=1e-6, atol=1e-9)
    plain = m.propagate_eci(x0, 0.0, t1, stm=True)
    assert plain.amr_partial is None
    np.testing.assert_allclose(plain.states_eci, res.states_eci, rtol=1e-12, atol=1e-9)


@pytest.mark.skipif(not __import__("hpgm_ros.astro.dynamics", fromlist=["x"]).backend_available("numba"),
                    reason="numba not installed")
def test_numba_backend_has_the_same_forces():
    """All forces at once (J2-J4 about the CIP, SRP with shadows, one AMR per particle, the AMR
    column): the compiled backend agrees with numpy to the integration tolerance."""
    rng = np.random.default_rng(5)
    base = np.array([[7000.0, 0.0, 0.0, 0.0, 9.5, 3.0],           # crosses the Earth's shadow
                     [40000.0, -15000.0, 8000.0, -0.5, 3.0, 1.4],
                     [300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    x = np.repeat(base, 4, axis=0) * (1 + 1e-4 * rng.standard_normal((12, 6)))
    amr = rng.uniform(0.0, 0.05, 12)
    m = ed.EphemerisRHS(JD, j2=True, j3=True, j4=True, area_to_mass_m2_kg=amr)
    t = np.array([0.3, 1.5]) * 86400.0 / T
    a = ed.propagate(x / UNIT, 0.0, t, model=m, stm=True, amr_partial=True)
    b = ed.propagate(x / UNIT, 0.0, t, model=m, stm=True, amr_partial=True, backend="numba")
    tight = ed.propagate(x / UNIT, 0.0, t, model=m, rtol=1e-12, atol=1e-14)
    assert np.all(a.status == 0) and np.all(b.status == 0)
    d_ab = np.linalg.norm(b.states - a.states, axis=-1)
    d_tol = np.linalg.norm(a.states - tight.states, axis=-1)
    # Well inside the integration error (the low orbit's shadow crossings put kinks in the
    # derivative, where the two step sequences differ most: measured <= 0.37 of it there).
    assert np.all(d_ab <= 0.5 * d_tol + 1e-12)
    low = np.arange(12) < 4
    rel = lambda u, v: np.abs(u - v).max(axis=(-2, -1)) / np.abs(v).max(axis=(-2, -1))  # noqa: E731
    assert np.all(rel(b.stm, a.stm) < 1e-5)
    # The AMR column is not in the step control: through eclipses (kinks) the backends'
    # columns differ by up to ~5e-3 (measured), elsewhere by < 1e-6.
    assert np.all(rel(b.sensitivity, a.sensitivity)[:, ~low] < 1e-5)
    assert np.all(rel(b.sensitivity, a.sensitivity)[:, low] < 2e-2)
    # The point-mass model still gives the same answer on both (the SRP/zonal branches are off).
    pm = ed.EphemerisRHS(JD)
    a0 = ed.propagate(x / UNIT, 0.0, t, model=pm)
    b0 = ed.propagate(x / UNIT, 0.0, t, model=pm, backend="numba")
    assert np.all(np.linalg.norm(b0.states - a0.states, axis=-1) <= 1e-9)


def test_experiment_and_scenario_take_the_force_models():
    from hpgm_ros.analysis.experiment import run_experiment
    from hpgm_ros.scenarios.paper import build_scenario

    kw = dict(epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="ephemeris")
    plain = build_scenario("nrho", **kw)
    srp = build_scenario("nrho", force_model="j2-srp", amr_m2_per_kg=0.05, **kw)
    assert srp.truth_model.area_to_mass_m2_kg == 0.05 and srp.truth_model.rhs.j2
    np.testing.assert_array_equal(srp.truth_initial_gcrs, plain.truth_initial_gcrs)
    t = np.array([0.0, plain.horizon_s])
    d = np.linalg.norm(srp.truth_eci(t)[:, :3] - plain.truth_eci(t)[:, :3], axis=1)
    # SRP ~2.3e-10 km/s^2 over the 5 h pass: ~ 1/2 a t^2 ~ 0.04 km (the NRHO is far from J2).
    assert d[0] == 0.0 and 0.005 < d[1] < 0.5, d
    with pytest.raises(ValueError, match="real sky"):
        build_scenario("nrho", force_model="j2")
    r = run_experiment("nrho", "hpgm", 300, 1, max_observations=3, metric_samples=400,
                       force_model="j2-srp", truth_force_model="j2-srp", amr_m2_per_kg=0.05, scenario=srp, **kw)
    assert (r["force_model"], r["truth_force_model"], r["amr_m2_per_kg"]) == ("j2-srp", "j2-srp", 0.05)
    assert r["failed_at_step"] is None and len(r["steps"]) == 3
    with pytest.raises(ValueError, match="needs dynamics 'ephemeris'"):
        run_experiment("nrho", "hpgm", 300, 1, max_observations=1, force_model="j2")


def test_force_size_script_runs_and_orders_the_forces(capsys):
    """scripts/force_model_sizes.py (docs/REALSKY.md) on a short span: J2 and SRP both move the
    Chang'e 5-T1 stage near perigee, J3/J4 far less than J2."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "force_model_sizes.py"
    spec = importlib.util.spec_from_file_location("force_model_sizes", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--days", "0.5", "--points", "12", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    v = doc["vs_point_mass"]
    assert set(v) == {"j2", "j2-srp", "j2-j3-j4-srp"}
    assert v["j2"]["end_km"] > 1.0 and doc["srp_alone"]["end_km"] > 0.01
    acc = doc["accelerations"]
    assert acc["J3+J4"]["max_km_s2"] < 0.01 * acc["J2"]["max_km_s2"]
    srp = next(x for k, x in acc.items() if k.startswith("SRP"))
    # ~1.2e-10 km/s^2 x (1 AU / r_sun)^2 for A/m = 0.027 (January: 0.983 AU -> +3.4 %).
    assert 1.20e-10 < srp["max_km_s2"] < 1.30e-10
    assert 32600.0 < doc["perigee_km"] < 40000.0        # sampled from 1 h after the 32,602 km perigee


def test_node_parameters_choose_the_force_model():
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes.common import FORCE_MODEL_CHOICES, check_realsky_params, frame_model_from, sensor_and_dynamics_from
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS

    assert FORCE_MODEL_CHOICES == FORCE_MODELS
    p = {s.name: s.default for s in PARAMETERS}
    assert (p["force_model"], p["amr_m2_per_kg"]) == ("point-mass", 0.0)
    p.update(epoch_utc=EPOCH.isoformat(), frames="iers", dynamics="ephemeris", angles="radec")
    model = frame_model_from(p)
    _, dyn = sensor_and_dynamics_from(p, COLLEGE_STATION, model)
    assert not dyn.rhs.j2 and dyn.area_to_mass_m2_kg == 0.0
    _, dyn = sensor_and_dynamics_from({**p, "force_model": "j2-srp", "amr_m2_per_kg": 0.027}, COLLEGE_STATION, model)
    assert dyn.rhs.j2 and dyn.area_to_mass_m2_kg == 0.027
    _, dyn = sensor_and_dynamics_from({**p, "force_model": "j2-srp"}, COLLEGE_STATION, model)
    assert dyn.area_to_mass_m2_kg == DEFAULT_AMR_M2_PER_KG
    with pytest.raises(ValueError, match="needs dynamics: ephemeris"):
        check_realsky_params({**p, "dynamics": "cr3bp", "force_model": "j2"})
