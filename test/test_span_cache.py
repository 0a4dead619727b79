"""The Moon/Sun span fits are cached across propagations (hpgm_ros.astro.ephemeris.cached_span_interpolant):
a hit is the fit a new build would make, bit for bit; the fit agrees with the DE421 file (skyfield-data's
de421.bsp, read by jplephem) within its 1 m bound at random epochs; another span, kernel or GM is another fit;
the cache's weight stays within its byte bound under many distinct spans (least recently used out), and
propagations are the same bit for bit with the cache, without it and through evictions."""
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
    nbytes = E.span_fit_nbytes(E._SPAN_CACHE[next(iter(E._SPAN_CACHE))])
    assert E.span_cache_info() == {"hits": 1, "misses": 1, "evictions": 0, "not_stored": 0, "size": 1,
                                   "max_size": E.SPAN_CACHE_SIZE, "bytes": nbytes, "max_bytes": E.SPAN_CACHE_MAX_BYTES}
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


def test_the_byte_bound_holds_under_many_distinct_spans(monkeypatch):
    """200 distinct spans (30 min to 3 days) through a cache bounded at ~12 typical fits: the kept
    fits' weight never exceeds the bound and is the sum of their own weights; evictions are the
    misses not kept; the least recently used goes first (a fit touched again survives); a fit heavier
    than the whole bound is returned without being kept."""
    eph = E.de421()
    one_day = E.SpanInterpolant(eph, EPOCH, 0.0, 86400.0)
    bound = 12 * E.span_fit_nbytes(one_day)
    monkeypatch.setattr(E, "SPAN_CACHE_MAX_BYTES", bound)
    rng = np.random.default_rng(3)
    keep = E.cached_span_interpolant(eph, EPOCH, 0.0, 3600.0)
    for k in range(200):
        lo = float(k) * 900.0
        E.cached_span_interpolant(eph, EPOCH, lo, lo + float(rng.uniform(1800.0, 3 * 86400.0)))
        if k % 3 == 0:
            assert E.cached_span_interpolant(eph, EPOCH, 0.0, 3600.0) is keep      # touched: stays
        info = E.span_cache_info()
        assert info["bytes"] <= bound
        assert info["bytes"] == sum(E.span_fit_nbytes(f) for f in E._SPAN_CACHE.values())
    info = E.span_cache_info()
    assert info["misses"] == 201 and info["evictions"] == info["misses"] - info["size"] > 150, info
    assert 3 <= info["size"] <= 60 and info["max_bytes"] == bound
    monkeypatch.setattr(E, "SPAN_CACHE_MAX_BYTES", E.span_fit_nbytes(one_day) - 1)
    E.span_cache_clear()
    big = E.cached_span_interpolant(eph, EPOCH, 0.0, 86400.0)
    assert np.array_equal(big.coef, one_day.coef)
    assert E.span_cache_info()["size"] == 0 and E.span_cache_info()["not_stored"] == 1


def test_propagations_are_the_same_with_without_and_through_evictions(monkeypatch):
    """The same propagations (states and STM) with the cache, with it switched off
    (``SPAN_CACHE_SIZE = 0``) and with a bound so small that every fit is evicted before it is asked
    for again: bit for bit."""
    x = X0_KM / np.array([ed.LENGTH_UNIT_KM] * 3 + [ed.VELOCITY_UNIT_KM_S] * 3)
    spans = [(0.0, 0.3 * DAY), (0.3 * DAY, 1.1 * DAY), (0.0, 0.3 * DAY), (1.1 * DAY, 0.2 * DAY), (0.3 * DAY, 1.1 * DAY)]

    def run():
        return [ed.propagate(x, a, b, model=ed.EphemerisRHS(EPOCH), stm=True) for a, b in spans]
    cached = run()
    assert E.span_cache_info()["hits"] >= 2
    monkeypatch.setattr(E, "SPAN_CACHE_SIZE", 0)
    E.span_cache_clear()
    off = run()
    assert E.span_cache_info()["size"] == 0 and E.span_cache_info()["hits"] == 0
    monkeypatch.setattr(E, "SPAN_CACHE_SIZE", 32768)
    monkeypatch.setattr(E, "SPAN_CACHE_MAX_BYTES", E.SPAN_FIT_OVERHEAD_BYTES + 600)   # about one short fit
    E.span_cache_clear()
    churned = run()
    assert E.span_cache_info()["evictions"] >= 1
    for a, b, c in zip(cached, off, churned, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.states, c.states)
        assert np.array_equal(a.stm, b.stm) and np.array_equal(a.stm, c.stm)
