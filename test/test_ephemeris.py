"""DE421 reader (hpgm_ros.astro.ephemeris) against published values, closed forms and itself."""
from __future__ import annotations

import numpy as np
import pytest

from hpgm_ros.astro.ephemeris import (
    DE421_END_JD_TDB,
    DE421_FILE,
    DE421_START_JD_TDB,
    SpanInterpolant,
    de421,
)

AU_KM = 149597870.7
JD_2025 = 2460676.5          # 2025-01-01T00:00 TDB


@pytest.fixture(scope="module")
def eph():
    return de421()


def test_file_is_the_packaged_de421_and_its_coverage(eph):
    assert eph.name == DE421_FILE
    assert "skyfield_data" in eph.path
    # The segments' own limits: 1899-07-29T00:00 .. 2053-10-09T00:00 TDB.
    assert (eph.start_jd_tdb, eph.end_jd_tdb) == (DE421_START_JD_TDB, DE421_END_JD_TDB)
    assert (DE421_START_JD_TDB, DE421_END_JD_TDB) == (2414864.5, 2471184.5)


def _precess_to_ecliptic_of_date(r, jd_tdb):
    """GCRS (~ J2000 mean equator) -> mean ecliptic and equinox of date, IAU 1976 precession
    (Meeus, Astronomical Algorithms, 2nd ed., Eqs. 21.2-21.4 and 22.2): an independent path."""
    T = (jd_tdb - 2451545.0) / 36525.0
    arc = np.pi / (180 * 3600)
    zeta = (2306.2181 * T + 0.30188 * T**2 + 0.017998 * T**3) * arc
    z = (2306.2181 * T + 1.09468 * T**2 + 0.018203 * T**3) * arc
    th = (2004.3109 * T - 0.42665 * T**2 - 0.041833 * T**3) * arc
    eps = (84381.448 - 46.8150 * T - 0.00059 * T**2 + 0.001813 * T**3) * arc

    def r1(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, s], [0, -s, c]])

    def r2(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])

    def r3(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])

    return r1(eps) @ r3(-z) @ r2(th) @ r3(-zeta) @ r


def test_moon_matches_meeus_example_47a(eph):
    # Meeus, Astronomical Algorithms (2nd ed.), Example 47.a: 1992 April 12, 0h TD
    # (JDE 2448724.5): geocentric lambda = 133.162655 deg, beta = -3.229126 deg (mean ecliptic
    # and equinox of date), distance 368409.7 km, from the truncated ELP-2000/82 series
    # (stated accuracy ~10" in lambda, ~4" in beta; its distance terms stop at ~1 km).
    jd = 2448724.5
    r, v = eph.moon_gcrs(jd)
    assert abs(np.linalg.norm(r) - 368409.7) < 10.0
    re = _precess_to_ecliptic_of_date(r, jd)
    lam = np.degrees(np.arctan2(re[1], re[0])) % 360.0
    beta = np.degrees(np.arcsin(re[2] / np.linalg.norm(re)))
    assert abs(lam - 133.162655) * 3600 < 10.0
    assert abs(beta + 3.229126) * 3600 < 4.0
    # Geocentric lunar speed is ~1 km/s (0.96 .. 1.09 km/s over the orbit).
    assert 0.95 < np.linalg.norm(v) < 1.1


def test_moon_distance_range_and_inclination_2025(eph):
    jd = JD_2025 + np.arange(0.0, 365.0, 0.25)
    r, v = eph.moon_gcrs(jd)
    d = np.linalg.norm(r, axis=1)
    # 2025 extremes (perigee ~356,700 km in Nov, apogee ~406,700 km in Apr/Oct; any almanac).
    assert 356_000 < d.min() < 358_000 and 405_500 < d.max() < 407_000
    # Orbit pole vs the ecliptic pole (GCRS): 5.14 deg mean inclination (4.99 .. 5.30).
    h = np.cross(r, v)
    h /= np.linalg.norm(h, axis=1)[:, None]
    eps = np.radians(23.4392911)
    k_ecl = np.array([0.0, -np.sin(eps), np.cos(eps)])
    inc = np.degrees(np.arccos(h @ k_ecl))
    assert 4.9 < inc.mean() < 5.4


def test_earth_sun_distance_and_annual_phase_2025(eph):
    # USNO "Earth's Seasons and Apsides" 2025: perihelion Jan 04 13:28 UT, aphelion Jul 03 19:55 UT;
    # distances 0.98333 and 1.01664 AU (147,103,686 / 152,087,738 km).
    jd = JD_2025 + np.arange(0.0, 365.0, 1.0 / 24.0)
    d = np.linalg.norm(eph.sun_gcrs(jd, velocity=False), axis=1)
    i_min, i_max = int(np.argmin(d)), int(np.argmax(d))
    peri, aph = JD_2025 + 3 + 13.47 / 24, JD_2025 + 183 + 19.92 / 24
    assert abs(jd[i_min] - peri) < 0.1 and abs(jd[i_max] - aph) < 0.1
    assert abs(d[i_min] - 147_103_686) < 100 and abs(d[i_max] - 152_087_738) < 100
    assert 0.98 < d.mean() / AU_KM < 1.02


@pytest.mark.parametrize("which", ["moon_gcrs", "sun_gcrs"])
def test_velocity_is_the_derivative_of_position(eph, which):
    f = getattr(eph, which)
    jd = JD_2025 + np.array([0.1, 17.3, 200.9])
    h_s = 10.0
    rp = f(jd, h_s / 86400.0, velocity=False)
    rm = f(jd, -h_s / 86400.0, velocity=False)
    _, v = f(jd)
    np.testing.assert_allclose((rp - rm) / (2 * h_s), v, rtol=0, atol=1e-8)


def test_two_part_epochs_and_shapes(eph):
    r1 = eph.moon_gcrs(JD_2025 + 0.5, velocity=False)
    r2 = eph.moon_gcrs(JD_2025, 0.5, velocity=False)
    np.testing.assert_allclose(r1, r2, atol=1e-6)
    p, v = eph.moon_gcrs(np.full((2, 3), JD_2025))
    assert p.shape == v.shape == (2, 3, 3)
    assert eph.moon_sun_gcrs_km(JD_2025, np.zeros(4)).shape == (6, 4)


@pytest.mark.parametrize("jd", [DE421_START_JD_TDB - 0.01, DE421_END_JD_TDB + 0.01])
def test_outside_coverage_raises_naming_the_range(eph, jd):
    with pytest.raises(ValueError, match=r"1899-07-29.*2053-10-09"):
        eph.moon_gcrs(jd)
    with pytest.raises(ValueError, match="outside the coverage of de421.bsp"):
        eph.sun_gcrs(np.array([JD_2025, jd]))
    # Edges themselves are inside.
    eph.moon_gcrs(np.array([DE421_START_JD_TDB, DE421_END_JD_TDB]))


@pytest.mark.parametrize("span_days", [40 / 1440, 1.0, 9.5])
def test_span_interpolant_error_bound(eph, span_days):
    it = SpanInterpolant(eph, JD_2025, 0.0, span_days * 86400.0)
    assert it.n_pieces == max(1, int(np.ceil(span_days)))
    assert it.max_error_km["moon"] < 1e-3 and it.max_error_km["sun"] < 1e-3
    t = np.random.default_rng(3).uniform(0.0, span_days * 86400.0, 5000)
    err = np.abs(it.positions(t) - eph.moon_sun_gcrs_km(JD_2025, t))
    assert err[:3].max() < 1e-3 and err[3:].max() < 1e-3


def test_span_interpolant_fits_derived_rows_to_their_bound(eph):
    dist = lambda v: np.linalg.norm(v[0:3], axis=0)[None]  # noqa: E731 - the Moon's distance, km
    it = SpanInterpolant(eph, JD_2025, 0.0, 86400.0, derived=(dist, 1e-5))
    assert it.n_rows == 7 and it.max_error_km["derived"] < 1e-5
    t = np.random.default_rng(4).uniform(0.0, 86400.0, 2000)
    got = it.positions(t)
    np.testing.assert_allclose(got[6], dist(eph.moon_sun_gcrs_km(JD_2025, t))[0], rtol=0, atol=1e-5)
