"""The real-sky time scales, Earth orientation and ``iers`` frame model against published values,
closed forms and (when installed) astropy."""
from __future__ import annotations

import math
import warnings
from datetime import datetime, timedelta, timezone

import erfa
import numpy as np
import pytest

from hpgm_ros.astro.earth_orientation import (
    ARCSEC_RAD,
    ERA_RATE_RAD_S,
    EopExtrapolationWarning,
    celestial_to_terrestrial_matrix,
    earth_rotation,
    eop_table,
    gcrs_to_itrs_state,
    geodetic_to_itrs_km,
    itrs_to_gcrs_state,
    ut1_jd,
)
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, geodetic_to_ecef_km
from hpgm_ros.astro.iers_frames import FRAME_MODEL_NAMES, IersFrameModel, frame_model_name, make_frame_model
from hpgm_ros.astro.timescales import Epochs, LeapSecondExpiredWarning, leap_second_table

UTC = timezone.utc


def _utc(*args) -> datetime:
    return datetime(*args, tzinfo=UTC)


# --------------------------------------------------------------------------------------------
# Published values
# --------------------------------------------------------------------------------------------
def test_matrix_reproduces_erfa_validation_values_for_c2t06a():
    # ERFA's validation program (liberfa/erfa src/t_erfa_c.c, t_c2t06a): TT = UT1 = MJD 53736.0,
    # xp = 2.55060238e-7 rad, yp = 1.860359247e-6 rad; ERFA checks each element to 1e-12.
    expected = np.array([
        [-0.1810332128305897282, 0.9834769806938592296, 0.6555550962998436505e-4],
        [-0.9834768134136214897, -0.1810332203649130832, 0.5749800844905594110e-3],
        [0.5773474024748545878e-3, 0.3961816829632690581e-4, 0.9999998325501747785],
    ])
    m, *_ = celestial_to_terrestrial_matrix(2400000.5, 53736.0, 2400000.5, 53736.0, 2.55060238e-7, 1.860359247e-6)
    np.testing.assert_allclose(m, expected, rtol=0, atol=1e-12)


def test_sofa_cookbook_example_2007_april_5():
    # "SOFA Tools for Earth Attitude" (IAU SOFA Board), section 5 example: 2007 April 05, 12h UTC,
    # UT1-UTC = -0.072073685 s, xp = 0.0349282", yp = 0.4833163", dX = 0.1750 mas, dY = -0.2259 mas;
    # IAU 2006/2000A CIO-based GCRS -> TIRS matrix (before polar motion), as printed there.
    when = _utc(2007, 4, 5, 12)
    e = Epochs.from_utc_datetime(when)
    assert float(e.tt_minus_utc_s()) == pytest.approx(65.184, abs=1e-9)  # TAI-UTC = 33 s in 2007
    tt1, tt2 = e.tt_jd()
    ut1 = e.utc_jd()[1] - 0.072073685 / 86400.0
    mas = ARCSEC_RAD * 1e-3
    rc2ti, *_ = celestial_to_terrestrial_matrix(tt1, tt2, e.tai_jd1, ut1, 0.0, 0.0, 0.1750 * mas, -0.2259 * mas)
    expected = np.array([
        [+0.973104317573127, +0.230363826247709, -0.000703332818845],
        [-0.230363798804182, +0.973104570735574, +0.000120888549586],
        [+0.000712264729525, +0.000044385250265, +0.999999745354420],
    ])
    np.testing.assert_allclose(rc2ti, expected, rtol=0, atol=1e-10)
    # The bundled IERS table's EOP at that instant agree with the cookbook's (Bulletin) values.
    eop = eop_table().at(e.tai_mjd)
    assert float(eop.ut1_minus_utc_s) == pytest.approx(-0.072073685, abs=1e-3)
    assert float(eop.xp_rad) / ARCSEC_RAD == pytest.approx(0.0349282, abs=2e-3)
    assert float(eop.yp_rad) / ARCSEC_RAD == pytest.approx(0.4833163, abs=2e-3)


# --------------------------------------------------------------------------------------------
# Time scales
# --------------------------------------------------------------------------------------------
def test_tt_minus_utc_is_69_184_s_2025_to_2030_with_a_warning_past_the_leap_second_table():
    table = leap_second_table()
    assert table.expires_mjd_utc > 61131.0  # the pinned files state an expiry after 2026-04-01
    last_day = _utc(1858, 11, 17) + timedelta(days=table.expires_mjd_utc - 1.0)
    inside = [_utc(2025, 1, 1), _utc(2026, 3, 1, 6), last_day]
    with warnings.catch_warnings():
        warnings.simplefilter("error", LeapSecondExpiredWarning)
        for when in inside:
            assert float(Epochs.from_utc_datetime(when).tt_minus_utc_s()) == pytest.approx(69.184, abs=1e-12)
    assert table.expires_mjd_utc < 62502.0  # the file does state an expiry (before 2030)
    # The warning is issued once per process; reset its memo so this test sees it.
    from hpgm_ros.astro import timescales

    timescales.warn_once.cache_clear()
    with pytest.warns(LeapSecondExpiredWarning):
        dt = float(Epochs.from_utc_datetime(_utc(2030, 6, 1)).tt_minus_utc_s())
    assert dt == pytest.approx(69.184, abs=1e-12)  # documented fallback: no new leap second


def test_leap_second_of_2017_is_one_si_second():
    model = IersFrameModel(epoch_utc=_utc(2016, 12, 31, 23, 59, 0))
    assert model.t_s_of_utc(_utc(2017, 1, 1, 0, 0, 0)) == pytest.approx(61.0, abs=1e-6)
    assert model.t_s_of_utc(_utc(2016, 12, 31, 23, 59, 59)) == pytest.approx(59.0, abs=1e-6)
    assert float(Epochs.from_utc_datetime(_utc(2016, 12, 31, 12)).tai_minus_utc_s()) == 36.0
    assert float(Epochs.from_utc_datetime(_utc(2017, 1, 1, 0)).tai_minus_utc_s()) == 37.0
    # UTC -> TAI -> UTC round trip away from the leap second; inside it, the documented convention.
    assert model.utc_datetime(30.0) == _utc(2016, 12, 31, 23, 59, 30)
    assert model.utc_datetime(62.5) == _utc(2017, 1, 1, 0, 0, 1, 500000)
    assert model.utc_datetime(60.5) == _utc(2017, 1, 1, 0, 0, 0, 500000)  # 23:59:60.5 has no datetime
    with pytest.raises(ValueError, match="1972"):
        Epochs.from_utc_datetime(_utc(1970, 1, 1))


def test_tdb_minus_tt_matches_its_bound_and_erfa():
    e = Epochs.from_utc_datetime(_utc(2027, 3, 1), np.linspace(0.0, 365.25 * 86400.0, 50))
    tt1, tt2 = e.tt_jd()
    tdb1, tdb2 = e.tdb_jd()
    d = ((tdb1 - tt1) + (tdb2 - tt2)) * 86400.0
    assert np.max(np.abs(d)) < 1.7e-3 and np.max(np.abs(d)) > 1.5e-3  # the 1.66 ms annual term
    # (the two-part JD difference resolves ~5 ns at a 365-day offset)
    np.testing.assert_allclose(d, erfa.dtdb(tt1, tt2, 0.0, 0.0, 0.0, 0.0), rtol=0, atol=2e-8)


@pytest.mark.filterwarnings("ignore::hpgm_ros.astro.timescales.LeapSecondExpiredWarning")
def test_ut1_minus_utc_within_0_9_s_and_extrapolation_is_explicit():
    table = eop_table()
    # (2025-2027.9 reaches past the leap-second file's expiry: that warning is tested above.)
    e = Epochs.from_utc_datetime(_utc(2025, 1, 1), np.linspace(0.0, 2.9 * 365.25 * 86400.0, 400))
    inside = e.tai_mjd <= table.mjd_tai[-1]
    eop = table.at(e.tai_mjd[inside])
    assert np.all(np.abs(eop.ut1_minus_utc_s) < 0.9)
    u1, u2 = ut1_jd(Epochs(e.tai_jd1[inside], e.tai_jd2[inside]))
    c1, c2 = Epochs(e.tai_jd1[inside], e.tai_jd2[inside]).utc_jd()
    np.testing.assert_allclose(((u1 - c1) + (u2 - c2)) * 86400.0, eop.ut1_minus_utc_s, atol=1e-6)
    assert np.all(np.abs(eop.ut1_rate - 1.0) < 5e-8)  # |LOD excess| < 4 ms
    assert math.isfinite(table.first_prediction_mjd_utc) and table.first_prediction_mjd_utc < table.end_mjd_utc
    from hpgm_ros.astro import timescales

    timescales.warn_once.cache_clear()
    late = table.mjd_tai[-1] + np.array([10.0, 400.0])
    with pytest.warns(EopExtrapolationWarning):
        held = table.at(late)
    assert np.all(held.extrapolated)
    np.testing.assert_allclose(held.ut1_minus_tai_s, table.ut1_minus_tai_s[-1])
    np.testing.assert_allclose(held.xp_rad, table.xp_arcsec[-1] * ARCSEC_RAD)
    np.testing.assert_array_equal(held.ut1_rate, 1.0)
    with pytest.raises(ValueError, match="before the IERS"):
        table.at(np.array([table.mjd_tai[0] - 1.0]))


# --------------------------------------------------------------------------------------------
# GCRS <-> ITRS
# --------------------------------------------------------------------------------------------
def _states(n: int, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(n, 3))
    r *= (rng.uniform(3.0e5, 4.5e5, n) / np.linalg.norm(r, axis=1))[:, None]
    return np.concatenate([r, rng.normal(scale=1.0, size=(n, 3))], 1)


def test_round_trip_gcrs_itrs_gcrs_is_exact_to_1e_6_km_and_vectorised():
    e = Epochs.from_utc_datetime(_utc(2026, 3, 20), np.linspace(0.0, 86400.0, 64))
    x = _states(64)
    back = itrs_to_gcrs_state(gcrs_to_itrs_state(x, e), e)
    assert np.max(np.abs(back[:, :3] - x[:, :3])) < 1e-6
    assert np.max(np.abs(back[:, 3:] - x[:, 3:])) < 1e-9
    # One epoch for many states, and one state for many epochs, give the same as the loop.
    one = Epochs.from_utc_datetime(_utc(2026, 3, 20), 123.0)
    batch = gcrs_to_itrs_state(x, one)
    loop = np.stack([gcrs_to_itrs_state(xi, one) for xi in x])
    np.testing.assert_allclose(batch, loop, rtol=0, atol=1e-9)
    assert gcrs_to_itrs_state(x[0], e).shape == (64, 6)
    assert earth_rotation(e).matrix.shape == (64, 3, 3)


def test_rotation_rate_matches_numerical_derivative_to_mm_per_s():
    # dM/dt neglects the precession-nutation and polar-motion rates (< 1.1e-11 rad/s): the velocity
    # term dM/dt r must agree with a central difference of the full matrix to < 1e-5 km/s at 450,000 km.
    t0 = Epochs.from_utc_datetime(_utc(2027, 3, 1, 5))
    rot = earth_rotation(t0)
    h = 10.0
    plus = earth_rotation(Epochs(t0.tai_jd1, t0.tai_jd2 + h / 86400.0)).matrix
    minus = earth_rotation(Epochs(t0.tai_jd1, t0.tai_jd2 - h / 86400.0)).matrix
    fd = (plus - minus) / (2.0 * h)
    r = np.array([4.5e5, 0.0, 0.0])
    assert np.linalg.norm((fd - rot.rate) @ r) < 1e-5
    assert float(rot.omega_rad_s) == pytest.approx(ERA_RATE_RAD_S, rel=5e-8)
    assert ERA_RATE_RAD_S == pytest.approx(7.292115e-5, rel=1e-6)


def test_wgs84_sites_and_site_motion():
    np.testing.assert_allclose(geodetic_to_itrs_km(30.618963, -96.339214, 103.8),
                               geodetic_to_ecef_km(30.618963, -96.339214, 103.8), atol=1e-9)
    model = IersFrameModel(epoch_utc=_utc(2027, 3, 1))
    s = model.site_state_gcrs(COLLEGE_STATION, np.array([0.0, 3600.0]))
    axis_distance = np.hypot(*model.site_itrs_km(COLLEGE_STATION)[:2])
    np.testing.assert_allclose(np.linalg.norm(s[:, 3:], axis=1), ERA_RATE_RAD_S * axis_distance, rtol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(s[:, :3], axis=1), np.linalg.norm(model.site_itrs_km(COLLEGE_STATION)),
                               rtol=1e-12)
    # ENU: Up is the geodetic normal, i.e. the (3rd row) z component in ITRS is sin(lat).
    enu = model.gcrs_to_enu_matrix(COLLEGE_STATION, 0.0)
    up_itrs = model.gcrs_to_itrs_matrix(0.0) @ enu[2]
    assert up_itrs[2] == pytest.approx(math.sin(math.radians(COLLEGE_STATION.lat_deg)), abs=1e-12)
    np.testing.assert_allclose(enu @ enu.T, np.eye(3), atol=1e-14)


def test_moon_sun_and_frame_model_plumbing():
    model = make_frame_model("iers", _utc(2027, 3, 1))
    assert frame_model_name(model) == "iers" and FRAME_MODEL_NAMES == ("paper", "iers")
    assert frame_model_name(make_frame_model("paper")) == "paper"
    assert isinstance(make_frame_model("paper"), FrameModel)
    with pytest.raises(ValueError):
        make_frame_model("j2000")
    t = np.linspace(0.0, 30 * 86400.0, 31)
    d = np.linalg.norm(model.moon_position_gcrs(t), axis=1)
    assert np.all((d > 356000.0) & (d < 407000.0))
    assert d.max() - d.min() > 20000.0  # the real, eccentric orbit
    sun = model.sun_position_gcrs(t)
    assert np.all(np.abs(np.linalg.norm(sun, axis=1) / 1.495978707e8 - 1.0) < 0.02)
    assert np.linalg.norm(model.earth_velocity_bcrs(0.0)) == pytest.approx(29.8, abs=0.6)
    # Hooks replace the defaults (H3b's ephemeris plugs in here).
    fixed = IersFrameModel(epoch_utc=_utc(2027, 3, 1), moon_gcrs_km=lambda a, b: np.broadcast_to(
        np.array([1.0, 2.0, 3.0]), np.shape(a) + (3,)))
    np.testing.assert_array_equal(fixed.moon_position_gcrs(t)[-1], [1.0, 2.0, 3.0])
    assert np.all(np.isnan(fixed.moon_state_gcrs(0.0)[3:]))
    assert IersFrameModel.from_dict(model.as_dict()) == model
    assert model.utc_iso(86400.0) == "2027-03-02T00:00:00.000000Z"


# --------------------------------------------------------------------------------------------
# Against astropy (an independent implementation), when installed
# --------------------------------------------------------------------------------------------
def _astropy():
    astropy = pytest.importorskip("astropy")
    from astropy.utils import iers

    iers.conf.auto_download = False  # the bundled tables only: never the network
    iers.conf.auto_max_age = None
    return astropy


def test_gcrs_to_itrs_and_topocentric_azel_agree_with_astropy():
    _astropy()
    import astropy.units as u
    from astropy.coordinates import GCRS, ITRS, AltAz, CartesianRepresentation, EarthLocation
    from astropy.time import Time

    from hpgm_ros.sensors.angles import TopocentricAzElModel

    model = IersFrameModel(epoch_utc=_utc(2025, 6, 1, 3))
    t_s = np.array([0.0, 3600.0, 7200.0, 30000.0])
    x = _states(4, seed=11)
    mine = model.gcrs_to_itrs(x, t_s)
    t = Time(model.epochs(t_s).utc_datetimes(), scale="utc")
    gcrs = GCRS(CartesianRepresentation(x[:, :3].T * u.km), obstime=t)
    itrs = gcrs.transform_to(ITRS(obstime=t))
    theirs = np.stack([itrs.cartesian.x.to_value(u.km), itrs.cartesian.y.to_value(u.km),
                       itrs.cartesian.z.to_value(u.km)], -1)
    angle = np.linalg.norm(theirs - mine[:, :3], axis=1) / np.linalg.norm(mine[:, :3], axis=1)
    assert np.max(angle) < 1e-8  # 2 mas (seen: ~0.3 mas, the two EOP interpolations)
    # Topocentric ITRS -> AltAz is astropy's purely geometric path (no aberration, pressure = 0).
    site = COLLEGE_STATION
    loc = EarthLocation.from_geodetic(site.lon_deg * u.deg, site.lat_deg * u.deg, site.h_m * u.m)
    topo = theirs - np.array(loc.to_value(u.km).tolist())
    altaz = ITRS(CartesianRepresentation(topo.T * u.km), obstime=t, location=loc).transform_to(
        AltAz(obstime=t, location=loc))
    azel = TopocentricAzElModel(site=site, model=model).predict(x, t_s)
    daz = (np.mod(altaz.az.rad - azel[:, 0] + math.pi, 2 * math.pi) - math.pi) * np.cos(azel[:, 1])
    assert np.max(np.abs(daz)) / ARCSEC_RAD < 0.01
    assert np.max(np.abs(altaz.alt.rad - azel[:, 1])) / ARCSEC_RAD < 0.01
