"""The Moon/Sun span fits are cached across propagations (hpgm_ros.astro.ephemeris.cached_span_interpolant):
a hit is the fit a new build would make, bit for bit; the fit agrees with the DE421 file (skyfield-data's
de421.bsp, read by jplephem) within its 1 m bound at random epochs; another span, kernel or GM is another fit."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from hpgm_ros.astro import ephemeris as E
from hpgm_ros.astro import ephemeris_dynamics as ed

EPOCH = 2459595.25                      # 2022-01-15T18:00 TDB (the Chang'e 5-T1 arc)
DAY = E.SECONDS_PER_DAY / ed.TIME_UNIT_S
X0_KM = np.array([[4.8055e05, -1.589e03, -7.561e04, -0.4024, 0.3018, 0.2084],
                  [3.3e04, 1.2e04, -5.0e03, 1.0, 4.2, 1.9]])


@pytest.fixture(autouse=True)
def empty_cache():
    E.span_cache_clear()
    yield
    E.span_cache_clear()


def _uncached(rhs, lo, hi):
    gm_m, gm_s = rhs.gm_m, rhs.gm_s
    return E.SpanInterpolant(rhs.ephemeris, rhs.epoch_jd_tdb, lo, hi, time_unit_s=ed.TIME_UNIT_S,
                             length_unit_km=ed.LENGTH_UNIT_KM, tol_km=rhs.interp_tol_km,
                             derived=(lambda v: ed._earth_acceleration(v / ed.LENGTH_UNIT_KM, gm_m, gm_s), 1e-13))


def test_a_hit_is_the_uncached_fit_bit_for_bit():
    lo, hi = 0.01 * DAY, 1.7 * DAY
    a = ed.EphemerisRHS(EPOCH)
    a.prepare(lo, hi)
    assert E.span_cache_info()["misses"] == 1
    b = ed.EphemerisRHS(EPOCH, j2=True, area_to_mass_m2_kg=0.02)      # other forces, same bodies
    b.prepare(hi, lo)                                                  # backwards: the same span
    assert b.interp is a.interp and E.span_cache_info()["hits"] == 1
    ref = _uncached(a, lo, hi)
    assert np.array_equal(ref.coef, a.interp.coef)
    assert (ref.degree, ref.n_pieces, ref.t_lo, ref.t_hi) == (a.interp.degree, a.interp.n_pieces, lo, hi)
    # A propagation through a hit is the propagation through a new fit.
    x = X0_KM / np.array([ed.LENGTH_UNIT_KM] * 3 + [ed.VELOCITY_UNIT_KM_S] * 3)
    first = ed.propagate(x, lo, hi, model=ed.EphemerisRHS(EPOCH), stm=True)
    E.span_cache_clear()
    fresh = ed.propagate(x, lo, hi, model=ed.EphemerisRHS(EPOCH), stm=True)
    again = ed.propagate(x, lo, hi, model=ed.EphemerisRHS(EPOCH), stm=True)
    assert E.span_cache_info() == {"hits": 1, "misses": 1, "size": 1, "max_size": E.SPAN_CACHE_SIZE}
    assert np.array_equal(first.states, fresh.states) and np.array_equal(fresh.states, again.states)
    assert np.array_equal(fresh.stm, again.stm)


def test_the_cached_fit_agrees_with_de421_at_random_epochs():
    rhs = ed.EphemerisRHS(EPOCH)
    lo, hi = -2.0 * DAY, 6.0 * DAY
    rhs.prepare(lo, hi)
    rhs2 = ed.EphemerisRHS(EPOCH)
    rhs2.prepare(lo, hi)
    it = rhs2.interp
    assert it is rhs.interp
    t = np.random.default_rng(7).uniform(lo, hi, 400)
    got = it.positions(t)
    eph = E.de421()
    moon = eph.moon_gcrs(EPOCH, t * ed.TIME_UNIT_S / E.SECONDS_PER_DAY, velocity=False)
    sun = eph.sun_gcrs(EPOCH, t * ed.TIME_UNIT_S / E.SECONDS_PER_DAY, velocity=False)
    err_moon = np.linalg.norm(got[0:3].T * ed.LENGTH_UNIT_KM - moon, axis=1)
    err_sun = np.linalg.norm(got[3:6].T * ed.LENGTH_UNIT_KM - sun, axis=1)
    assert err_moon.max() <= 1e-3 and err_sun.max() <= 1e-3, (err_moon.max(), err_sun.max())
    truth = np.vstack([moon.T, sun.T]) / ed.LENGTH_UNIT_KM
    assert np.abs(got[6:9] - rhs.earth_acceleration(truth)).max() <= 1e-13
    assert it.max_error_km["moon"] <= 1e-3 and it.max_error_km["sun"] <= 1e-3


def test_another_span_kernel_or_gm_is_another_fit(tmp_path):
    lo, hi = 0.0, 0.5 * DAY
    a = ed.EphemerisRHS(EPOCH)
    a.prepare(lo, hi)
    b = ed.EphemerisRHS(EPOCH)
    b.prepare(lo, 0.6 * DAY)                                           # another span
    assert b.interp is not a.interp and b.interp.t_hi == 0.6 * DAY
    c = ed.EphemerisRHS(EPOCH + 1e-6)                                  # another epoch
    c.prepare(lo, hi)
    assert c.interp is not a.interp
    # Another kernel file (a copy of the same one): rebuilt, the same numbers.
    path = tmp_path / "copy.bsp"
    shutil.copyfile(E.de421().path, path)
    other = E.Ephemeris(str(path))
    try:
        d = ed.EphemerisRHS(EPOCH, ephemeris=other)
        d.prepare(lo, hi)
        assert d.interp is not a.interp and np.array_equal(d.interp.coef, a.interp.coef)
    finally:
        other.close()
    # Another Moon GM: the derived rows (the Earth's acceleration) differ.
    e = ed.EphemerisRHS(EPOCH, gm_km3_s2={"moon": 4902.8})
    e.prepare(lo, hi)
    assert e.interp is not a.interp and not np.array_equal(e.interp.coef[:, 6:], a.interp.coef[:, 6:])
    assert np.array_equal(e.interp.coef[:, :6], a.interp.coef[:, :6])
    assert E.span_cache_info()["misses"] == 5


def test_the_cache_is_bounded_and_an_anonymous_derived_fit_is_not_shared(monkeypatch):
    monkeypatch.setattr(E, "SPAN_CACHE_SIZE", 3)
    eph = E.de421()
    for k in range(5):
        E.cached_span_interpolant(eph, EPOCH, 0.0, 3600.0 * (k + 1))
    assert E.span_cache_info()["size"] == 3
    fn = (lambda v: 0.0 * v[:1], 1.0)
    x = E.cached_span_interpolant(eph, EPOCH, 0.0, 3600.0, derived=fn)
    y = E.cached_span_interpolant(eph, EPOCH, 0.0, 3600.0, derived=fn)
    assert x is not y and np.array_equal(x.coef, y.coef)
