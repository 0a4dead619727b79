"""The batch orbit fit (hpgm_ros/analysis/orbit_fit.py) on simulated real-sky truth, and the robust
Levenberg-Marquardt step of hpgm_ros/filters/refine.py.

Truth: a Chang'e 5-T1-like highly eccentric cislunar orbit (perigee ~33,000 km, apogee ~560,000
km; the state is the project's own fit of the real 2022 January arc, near apogee on Jan 15 18:00
UTC) on the DE421 ephemeris dynamics, astrometric RA/Dec from two ground sites, Gaussian noise
of the stated sigma, seeded.

* Honest covariance: over independent noise draws, the truth's NEES under the fit's covariance sums
  to a chi-square(6 K) value inside its 0.001-0.999 interval; so does the normalised error of a
  prediction two nights later (chi-square(2 K)).
* Wrong dynamics fail loudly: truth with solar radiation pressure (AMR 0.05 m^2/kg) and J2 fitted
  with point masses over 12 days -> the chi-square test of the residuals flags the fit.
* Outliers: two observations shifted by 30 arcsec are rejected by name and the fit is as good as
  without them; re-admission: a start far from the solution does not lose good observations.
* An unphysical trial state (escape to 1e12 km, faster than light) is a rejected step, not an
  exception; the rows beside it are unchanged.
"""
from __future__ import annotations

import math
from datetime import datetime, timezone

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.analysis.models import build_models
from hpgm_ros.analysis.orbit_fit import angle_rates, arc_of, effective_sigmas, fit_orbit, predict_angles
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site
from hpgm_ros.astro.propagation import EphemerisModel, propagate_eci
from hpgm_ros.filters import refine
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.filters.refine import RefineConfig, fit_history, history_residuals
from hpgm_ros.sensors.measurement import AnglesMeasurement

EPOCH = datetime(2022, 1, 15, 18, 0, tzinfo=timezone.utc)
#: GCRS km, km/s at EPOCH (Chang'e 5-T1-like, near apogee).
X0 = np.array([4.80550341e05, -1.58941171e03, -7.56116540e04, -4.02357615e-01, 3.01773474e-01, 2.08367993e-01])
SITES = (Site(40.05, -1.11, 1400.0), Site(40.5, -112.3, 1500.0))
SIGMA = 0.5 * ARCSEC_RAD
RTOL, ATOL = 1e-10, 1e-12


@pytest.fixture(scope="module")
def filt():
    models = build_models(frames="iers", epoch_utc=EPOCH, site=SITES[0], sigma_rad=SIGMA, angles="radec",
                          dynamics="ephemeris")
    return models.make_filter(FilterConfig())


def _epochs(nights, per_night, spacing_s=1200.0):
    """Two sites per night (6 h apart), ``per_night`` observations each half, s from EPOCH."""
    t = []
    for n in nights:
        for k, site in enumerate(SITES):
            t += [(n * 86400.0 + k * 6 * 3600.0 + j * spacing_s, site) for j in range(per_night)]
    return t


def _truth_states(times, dynamics):
    out, x, t = [], X0[None].copy(), 0.0
    for tj in times:
        p = propagate_eci(x, t, tj, dynamics, rtol=RTOL, atol=ATOL)
        x, t = p.states_eci, tj
        out.append(x[0].copy())
    return np.array(out)


def _simulate(filt, rng, epochs, dynamics=None, sigma=SIGMA):
    dyn = filt.dynamics if dynamics is None else dynamics
    times = [t for t, _ in epochs]
    truth = _truth_states(times, dyn)
    ms = []
    for (t, site), x in zip(epochs, truth, strict=False):
        m = AnglesMeasurement(t, np.zeros(2), np.full(2, sigma), kind="radec", site=site)
        z = filt.sensor_for(m).predict(x[None], t)[0] + rng.normal(0.0, sigma, 2)
        ms.append(AnglesMeasurement(t, z, np.full(2, sigma), kind="radec", site=site))
    return ms, truth


def _fit(filt, ms, start, **kw):
    return fit_orbit(start[None], ms[-1].t_s, ms, filt.sensor, dynamics=kw.pop("dynamics", filt.dynamics),
                     model_for=filt.sensor_for, rtol=RTOL, atol=ATOL, **kw)


def _nees(e, P):
    return float(e @ np.linalg.solve(P, e))


def test_covariance_and_predictions_are_honest(filt):
    """K noise draws of a 2-night arc: the truth's NEES (chi-square 6 each) and the normalised
    error of one prediction 2 nights later (chi-square 2 each) sum inside their 0.001-0.999
    chi-square intervals; every fit passes its own checks."""
    K = 8
    epochs = _epochs((0, 1), 4)
    later = [(3 * 86400.0 + 3600.0, SITES[1])]
    nees, pred = [], []
    for k in range(K):
        rng = np.random.default_rng(100 + k)
        ms, truth = _simulate(filt, rng, epochs + later)
        fitted, target = ms[:-1], ms[-1]
        start = truth[-2] + np.concatenate([rng.normal(0, 50.0, 3), rng.normal(0, 1e-3, 3)])
        fit = _fit(filt, fitted, start)
        assert fit.ok and fit.n_used == len(fitted), fit.problems
        nees.append(_nees(fit.state - truth[-2], fit.cov))
        z, P, ok = predict_angles(fit, [target], dynamics=fit.dynamics, model_for=filt.sensor_for, rtol=RTOL,
                                  atol=ATOL)
        assert ok[0]
        r = filt.sensor.residual(target.z, z[0])
        pred.append(float(r @ np.linalg.solve(P[0] + np.eye(2) * SIGMA**2, r)))
    lo6, hi6 = chi2_dist.ppf([0.001, 0.999], 6 * K)
    lo2, hi2 = chi2_dist.ppf([0.001, 0.999], 2 * K)
    assert lo6 <= sum(nees) <= hi6, nees
    assert lo2 <= sum(pred) <= hi2, pred


@pytest.mark.slow
def test_wrong_dynamics_fail_loudly(filt):
    """Truth with SRP (AMR 0.05 m^2/kg) and J2 over 12 days, fitted with point masses: the fit fails
    its checks (measured: it fits only by rejecting 9 of 24 observations); with the truth's
    dynamics it passes and the truth is inside."""
    truth_dyn = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True, area_to_mass_m2_kg=0.05)
    rng = np.random.default_rng(7)
    ms, truth = _simulate(filt, rng, _epochs((0, 4, 8, 12), 3), dynamics=truth_dyn)
    wrong = _fit(filt, ms, truth[-1])
    assert not wrong.ok and any(p.startswith(("chi2", "outliers")) for p in wrong.problems), wrong.problems
    right = _fit(filt, ms, truth[-1], dynamics=truth_dyn)
    assert right.ok, right.problems
    assert _nees(right.state - truth[-1], right.cov) < chi2_dist.ppf(0.999, 6)


def test_outliers_rejected_by_name_and_readmitted(filt):
    rng = np.random.default_rng(3)
    ms, truth = _simulate(filt, rng, _epochs((0, 1), 5))
    clean = _fit(filt, ms, truth[-1])
    bad = list(ms)
    for i in (2, 13):
        z = bad[i].z + np.array([30.0, -20.0]) * ARCSEC_RAD
        bad[i] = AnglesMeasurement(bad[i].t_s, z, bad[i].sigma_rad, kind="radec", site=bad[i].site)
    # a start well away from the solution (its first residuals flag many observations)
    start = truth[-1] + np.array([2000.0, -1500.0, 800.0, 5e-3, -5e-3, 2e-3])
    fit = _fit(filt, bad, start)
    assert fit.ok, fit.problems
    assert [i for i, r in enumerate(fit.reason) if r == "outlier"] == [2, 13]
    assert fit.n_used == len(ms) - 2 and fit.passes >= 2
    # the two outliers no longer pull the fit: it is the fit of the other 18 observations
    rest = _fit(filt, [m for i, m in enumerate(ms) if i not in (2, 13)], truth[-1])
    assert _nees(fit.state - rest.state, rest.cov) < 1e-4
    assert _nees(fit.state - clean.state, clean.cov) < chi2_dist.ppf(0.99, 6)
    assert np.all(fit.d2[[2, 13]] > 100.0)


def test_timing_sigma_uses_the_angular_rate(filt):
    """sigma_time_s inflates each angle's sigma by rate * sigma_t, the rate agreeing with a finite
    difference of the truth's own predicted angles (independent propagation)."""
    rng = np.random.default_rng(5)
    ms, truth = _simulate(filt, rng, _epochs((0,), 3))
    kw = dict(dynamics=filt.dynamics, model_for=filt.sensor_for, rtol=RTOL, atol=ATOL)
    rates = angle_rates(truth[-1], ms[-1].t_s, ms, filt.sensor, **kw)
    for m, x, rate in zip(ms, truth, rates, strict=False):
        model = filt.sensor_for(m)
        zs = [model.predict(propagate_eci(x[None], m.t_s, m.t_s + h, filt.dynamics, rtol=RTOL,
                                          atol=ATOL).states_eci, m.t_s + h)[0] for h in (-5.0, 5.0)]
        fd = np.angle(np.exp(1j * (zs[1] - zs[0]))) / 10.0
        # a 1 s one-sided difference against a 10 s central one: agree to 1e-3 of the rate's size
        np.testing.assert_allclose(rate, fd, rtol=0, atol=1e-3 * np.linalg.norm(fd))
    sig = effective_sigmas(truth[-1], ms[-1].t_s, ms, filt.sensor, np.full(len(ms), 2.0), **kw)
    np.testing.assert_allclose(sig, np.sqrt(SIGMA**2 + (2.0 * rates) ** 2), rtol=1e-12)


def test_arc_split_at_gaps():
    t = np.array([0.0, 100.0, 5e6, 5.1e6, 5.2e6, 2e7])
    np.testing.assert_array_equal(arc_of(t, 5.2e6, 2.592e6), [False, False, True, True, True, False])
    np.testing.assert_array_equal(arc_of(t, 0.0, 2.592e6), [True, True, False, False, False, False])
    assert arc_of(t, 5.2e6, 1e9).all()


# ------------------------------------------------------------------------------ robust LM (refine.py)
def test_unphysical_rows_are_not_evaluated_and_do_not_raise(filt):
    rng = np.random.default_rng(9)
    ms, truth = _simulate(filt, rng, _epochs((0,), 3))
    good = truth[-1] + np.array([10.0, 0, 0, 0, 0, 0])
    states = np.array([good, [1e12, 0, 0, 0, 1, 0], [4e5, 0, 0, 0.5 * 299792.458, 0, 0], [np.nan] * 6, good])
    kw = dict(rtol=RTOL, atol=ATOL, dynamics=filt.dynamics, model_for=filt.sensor_for)
    r, J, ok = history_residuals(states, ms[-1].t_s, ms, filt.sensor, **kw)
    np.testing.assert_array_equal(ok, [True, False, False, False, True])
    r1, J1, ok1 = history_residuals(good[None], ms[-1].t_s, ms, filt.sensor, **kw)
    # the good rows as evaluated alone (to the last bits: the batch size changes the BLAS path)
    np.testing.assert_allclose(r[0], r1[0], rtol=1e-12, atol=0)
    np.testing.assert_allclose(J[4], J1[0], rtol=1e-10, atol=1e-12 * np.abs(J1[0]).max())


def test_an_unphysical_step_is_rejected_not_raised(filt, monkeypatch):
    """The first Levenberg-Marquardt step flung to 1e12 km (and next faster than light): rejected
    steps (lambda raised), then the fit converges to the same solution as without them."""
    rng = np.random.default_rng(11)
    ms, truth = _simulate(filt, rng, _epochs((0, 1), 3))
    start = truth[-1] + np.array([300.0, -200.0, 100.0, 1e-3, 0, 0])
    kw = dict(rtol=RTOL, atol=ATOL, dynamics=filt.dynamics, model_for=filt.sensor_for)
    cfg = RefineConfig(max_iterations=40)
    ref = fit_history(start[None], ms[-1].t_s, ms, filt.sensor, cfg, **kw)
    real = refine._scaled_solve
    calls = {"n": 0}

    def flung(A, b, lam):
        calls["n"] += 1
        step = real(A, b, lam)
        if calls["n"] == 1:
            return step + np.array([1e12, 0, 0, 0, 0, 0])
        if calls["n"] == 2:
            return step + np.array([0, 0, 0, 3e5, 0, 0])
        return step

    monkeypatch.setattr(refine, "_scaled_solve", flung)
    fit = fit_history(start[None], ms[-1].t_s, ms, filt.sensor, cfg, **kw)
    assert calls["n"] > 2 and fit.converged[0]
    assert math.isfinite(fit.chi2[0]) and abs(fit.chi2[0] - ref.chi2[0]) < 1e-3
    assert _nees(fit.means[0] - ref.means[0], ref.covs[0]) < 1e-3


@pytest.mark.slow
def test_estimated_area_to_mass_ratio(filt):
    """Truth with J2 and SRP (AMR 0.05 m^2/kg) over 12 days; the fit with J2 and the AMR as a 7th
    parameter (starting at 0.01) passes its checks, the AMR within 3 sigma of the truth's and the
    truth's state NEES (marginal covariance) below the chi-square(6) 0.999 quantile."""
    truth_dyn = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True, area_to_mass_m2_kg=0.05)
    rng = np.random.default_rng(7)
    ms, truth = _simulate(filt, rng, _epochs((0, 4, 8, 12), 3), dynamics=truth_dyn)
    j2 = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True, area_to_mass_m2_kg=0.01)
    fit = _fit(filt, ms, truth[-1], dynamics=j2, estimate_amr=True, amr=0.01)
    assert fit.ok, fit.problems
    assert fit.amr_sigma is not None and abs(fit.amr - 0.05) < 3 * fit.amr_sigma, (fit.amr, fit.amr_sigma)
    assert fit.amr_sigma < 0.01
    assert _nees(fit.state - truth[-1], fit.cov) < chi2_dist.ppf(0.999, 6)


def test_with_zonal_degrees_is_the_model_built_with_them(filt):
    """The consider analysis moves J2 with EphemerisModel.with_zonal_degrees: a point-mass model with
    J2 added propagates as the model built with j2=True (to the last bits but the integrator's
    order of sums), and removing it gives the point-mass model back."""
    pm = EphemerisModel(filt.dynamics.epoch_jd_tdb)
    built = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True)
    added = pm.with_zonal_degrees((2,))
    x = X0[None]
    a = propagate_eci(x, 0.0, 2 * 86400.0, added, rtol=RTOL, atol=ATOL).states_eci
    b = propagate_eci(x, 0.0, 2 * 86400.0, built, rtol=RTOL, atol=ATOL).states_eci
    c = propagate_eci(x, 0.0, 2 * 86400.0, pm, rtol=RTOL, atol=ATOL).states_eci
    d = propagate_eci(x, 0.0, 2 * 86400.0, added.with_zonal_degrees(()), rtol=RTOL, atol=ATOL).states_eci
    np.testing.assert_allclose(a[0, :3], b[0, :3], rtol=0, atol=1e-6)
    np.testing.assert_allclose(d[0, :3], c[0, :3], rtol=0, atol=1e-6)
    assert np.linalg.norm(a[0, :3] - c[0, :3]) > 1e-3     # J2 moves it (near apogee) by 9 m in 2 days, measured
    assert added.rhs.zonal_degrees == (2,) and pm.rhs.zonal_degrees == ()
