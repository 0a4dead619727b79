"""The paper's three scenarios (section 5) and the ``scenario`` command.

Schedules are checked against the paper's descriptions (docs/REFERENCES.md, "Paper scenarios"), the
truth against an independent integrator (``dynamics.propagate``) and the CR3BP invariants, the
observations against the visibility model and the measurement model.
"""
from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest
from scipy import stats

from hpgm_ros import cli
from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.dynamics import cr3bp_rhs, propagate
from hpgm_ros.astro.frames import synodic_to_eci
from hpgm_ros.scenarios.paper import DEFAULT_VISIBILITY, Scenario, _rhs, build_scenario, l2_x_nd
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.telescope import VisibilityConfig, find_passes

DAY = 86400.0
HOUR = 3600.0


@pytest.fixture(scope="module")
def scenarios() -> dict[str, Scenario]:
    return {name: build_scenario(name, seed=0) for name in ("nrho", "l2", "butterfly")}


def _t(sc):
    return sc.observation_times_s


# ---------------------------------------------------------------------------------------------
def test_rhs_matches_dynamics_module():
    rng = np.random.default_rng(0)
    x = np.column_stack([rng.uniform(0.8, 1.2, 20), rng.uniform(-0.2, 0.2, (20, 2)), rng.uniform(-0.1, 0.1, (20, 3))])
    f = _rhs(EARTH_MOON.mu)
    np.testing.assert_allclose(np.array([f(0.0, xi) for xi in x]), cr3bp_rhs(x, EARTH_MOON.mu), rtol=1e-13, atol=1e-13)


def test_l2_point():
    assert l2_x_nd() == pytest.approx(1.155682, abs=1e-6)  # docs/REFERENCES.md


def test_truth_against_independent_integrator(scenarios):
    for sc in scenarios.values():
        t = np.linspace(0.0, sc.horizon_s, 5)
        ref = propagate(sc.truth_initial_nd[None, :], 0.0, t / EARTH_MOON.time_s, rtol=1e-12, atol=1e-12).states[:, 0]
        np.testing.assert_allclose(sc.truth_nd(t), ref, atol=1e-8)
        np.testing.assert_allclose(sc.truth_eci(t), synodic_to_eci(sc.truth_nd(t), t, sc.model), rtol=1e-14)
        np.testing.assert_array_equal(sc.truth_nd(0.0), sc.truth_initial_nd)
        assert sc.truth_nd(1.0).shape == (6,) and sc.truth_eci(np.array([1.0, 2.0])).shape == (2, 6)
    with pytest.raises(ValueError):
        scenarios["nrho"].truth_nd(scenarios["nrho"].truth_span_s + 10.0)


def test_invariants_in_summary(scenarios):
    for name, sc in scenarios.items():
        d = sc.summary()
        assert d["jacobi_max_drift"] < 1e-10, (name, d["jacobi_max_drift"])
        if name == "l2":
            assert d["closure_error"] is None and d["period_days"] is None
            assert d["jacobi_initial"] == pytest.approx(3.170560, abs=1e-6)
        else:
            assert d["closure_error"] < 1e-9, (name, d["closure_error"])
    assert scenarios["nrho"].summary()["jacobi_initial"] == pytest.approx(3.046501, abs=1e-6)
    assert scenarios["butterfly"].summary()["jacobi_initial"] == pytest.approx(3.062636, abs=1e-6)


# ---------------------------------------------------------------------------------------------
def test_nrho_first_pass_schedule(scenarios):
    sc = scenarios["nrho"]
    a, b = sc.first_pass
    assert 9.0 * HOUR <= b - a <= 12.0 * HOUR, (b - a) / HOUR
    assert sc.horizon_s == b
    t = _t(sc)
    assert t.size >= 14
    np.testing.assert_allclose(np.diff(t), 2400.0, atol=1e-6)
    # every 40-min slot in the first pass that is visible carries an observation
    slots = a + 2400.0 * np.arange(int((b - a) // 2400.0) + 1)
    np.testing.assert_allclose(t, slots[sc.visible(slots)], atol=1e-6)
    assert sc.period_nd * EARTH_MOON.time_s / DAY == pytest.approx(6.562, abs=0.01)


def test_l2_gap_and_daily_slots(scenarios):
    sc = scenarios["l2"]
    t = _t(sc)
    gaps = np.diff(t)
    i = int(np.argmax(gaps))
    assert gaps[i] >= 4.0 * DAY, gaps[i] / DAY
    assert i + 1 >= 3  # observations before the gap: H-PGM (n_k = 2) is in PGM-I by then
    # passage near L2 near t = 48 h (REFERENCE: within ~7 km), horizon 12 days later
    t_l2 = sc.events["t_l2_s"]
    assert abs(t_l2 - 48.0 * HOUR) < 3.0 * HOUR
    d_km = np.linalg.norm(sc.truth_nd(t_l2)[:3] - [l2_x_nd(), 0.0, 0.0]) * EARTH_MOON.length_km
    assert d_km < 50.0, d_km
    assert sc.horizon_s == pytest.approx(t_l2 + 12.0 * DAY)
    # each observation is the first visible, non-blackout time from its nominal slot on
    starts = np.concatenate([[0.0], t[:-1] + DAY])
    assert np.all(t >= starts - 1e-6)
    (b0, b1), = sc.blackouts_s
    for s0, ti in zip(starts, t, strict=True):
        grid = np.arange(s0, ti - 120.0, 60.0)
        if grid.size:
            ok = sc.visible(grid) & ~((grid >= b0) & (grid < b1))
            assert not ok.any(), (s0 / HOUR, ti / HOUR)
    # the last slot after the final observation finds nothing before the horizon
    grid = np.arange(t[-1] + DAY, sc.horizon_s, 60.0)
    assert grid.size == 0 or not sc.visible(grid).any()
    assert sc.truth_nd(np.empty(0)).shape == (0, 6)
    # the blackout ends where the truth leaves the 1 deg cone around the Moon (~178 h, REFERENCE)
    assert 170.0 * HOUR < b1 < 185.0 * HOUR
    after = np.arange(b1, sc.horizon_s, 600.0)
    assert np.all(sc.visibility_masks(after).moon_angle_rad >= math.radians(1.0) - 1e-4)


def test_l2_pure_moon_angle_cannot_make_the_gap():
    """Documents why the Example 2 gap is a blackout: no Moon-angle threshold alone gives it."""
    for th in (0.3, 0.5, 0.6, 0.7, 0.9):
        cfg = VisibilityConfig(5.0, True, th)
        from hpgm_ros.sensors.telescope import Daily

        sc = build_scenario("l2", visibility=cfg, schedule=Daily(DAY))
        t = _t(sc)
        gaps = np.diff(t)
        i = int(np.argmax(gaps))
        assert not (gaps[i] >= 4.0 * DAY and i + 1 >= 3), th


def test_butterfly_schedule(scenarios):
    sc = scenarios["butterfly"]
    period_days = sc.period_nd * EARTH_MOON.time_s / DAY
    assert abs(period_days - 12.2) <= 0.2, period_days
    assert sc.horizon_s == pytest.approx(sc.period_nd * EARTH_MOON.time_s)
    t = _t(sc)
    a, b = sc.first_pass
    first = t[t <= b]
    slots = a + 3.0 * HOUR * np.arange(int((b - a) // (3.0 * HOUR)) + 1)
    np.testing.assert_allclose(first, slots[sc.visible(slots)], atol=1e-6)
    passes = find_passes(sc.visible, 0.0, sc.horizon_s, step_s=60.0)
    later = t[t > b]
    assert later.size == passes.shape[0] - 1 >= 8
    for (pa, pb), tk in zip(passes[1:], later, strict=True):  # one per later pass, inside it
        assert pa - 1.0 <= tk <= pb + 1.0


def test_every_observation_visible(scenarios):
    for sc in scenarios.values():
        t = _t(sc)
        assert t.size and np.all(np.diff(t) > 0) and t[0] >= 0.0 and t[-1] <= sc.horizon_s
        assert sc.visible(t).all(), sc.name
        m = sc.visibility_masks(t)
        assert np.all(np.degrees(m.el_rad) >= DEFAULT_VISIBILITY.elevation_mask_deg - 1e-9)
        assert np.all(np.degrees(m.moon_angle_rad) >= DEFAULT_VISIBILITY.min_moon_angle_deg)


# ---------------------------------------------------------------------------------------------
def test_seeds(scenarios):
    for name in ("nrho", "butterfly"):
        a = build_scenario(name, seed=0)
        b = build_scenario(name, seed=1)
        assert a.observations == scenarios[name].observations
        assert a.observations != b.observations
    # the butterfly's random times move with the seed; changing the noise does not move them
    b0, b1 = scenarios["butterfly"], build_scenario("butterfly", seed=1)
    assert not np.array_equal(_t(b0), _t(b1))
    np.testing.assert_array_equal(_t(b0), _t(build_scenario("butterfly", seed=0, noise_arcsec=0.0)))


def test_noiseless_observations_equal_model_prediction(scenarios):
    for name in scenarios:
        sc = build_scenario(name, noise_arcsec=0.0)
        t = _t(sc)
        pred = AzElModel(sc.site, sc.model).predict(sc.truth_eci(t), t)
        np.testing.assert_allclose(sc.z[:, 1], pred[:, 1], atol=1e-12)
        np.testing.assert_allclose(sc.z[:, 0], np.mod(pred[:, 0], 2 * np.pi), atol=1e-12)


def test_noise_standard_deviation(scenarios):
    res = []
    for seed in range(12):
        sc = build_scenario("nrho", seed=seed)
        t = _t(sc)
        az = AzElModel(sc.site, sc.model)
        res.append(az.residual(sc.z, az.predict(sc.truth_eci(t), t)))
    r = np.concatenate(res) / (1.5 * ARCSEC_RAD)
    n = r.size
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n)
    assert lo < float(np.sum(r**2)) < hi
    assert all(o.sigma_rad == pytest.approx(1.5 * ARCSEC_RAD) for o in sc.observations)
    assert abs(r.mean()) < 4.0 / math.sqrt(n)


def test_bad_input():
    with pytest.raises(ValueError):
        build_scenario("halo")
    with pytest.raises(ValueError):
        build_scenario("nrho", seed=-1)
    with pytest.raises(ValueError):
        build_scenario("nrho", noise_arcsec=-1.0)


# ---------------------------------------------------------------------------------------------
def _run_cli(argv):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(argv)
    return rc, buf.getvalue()


@pytest.mark.parametrize("name", ["nrho", "l2", "butterfly"])
def test_cli_json_contract(name):
    rc, out = _run_cli(["scenario", name, "--json", "--seed", "2", "--noise-arcsec", "1.5"])
    assert rc == 0
    d = json.loads(out)
    num = (int, float)
    assert d["name"] == name
    assert isinstance(d["mu"], float) and d["mu"] == EARTH_MOON.mu
    assert (d["period_days"] is None) == (name == "l2")
    assert (d["closure_error"] is None) == (name == "l2")
    if name != "l2":
        assert isinstance(d["period_days"], float) and isinstance(d["closure_error"], float)
    for key in ("jacobi_initial", "jacobi_max_drift", "first_pass_hours", "max_gap_hours"):
        assert isinstance(d[key], float), key
    assert isinstance(d["n_observations"], int) and d["n_observations"] == len(d["observations"]) > 0
    assert isinstance(d["epoch_utc"], str) and d["epoch_utc"].startswith("2024-05-03T02:41:15")
    assert set(d["site"]) >= {"lat_deg", "lon_deg", "h_m"} and all(isinstance(v, num) for v in d["site"].values())
    assert isinstance(d["frame_model"], dict) and "epoch_utc" in d["frame_model"]
    assert len(d["truth_initial_synodic"]) == 6 and all(isinstance(v, float) for v in d["truth_initial_synodic"])
    for o in d["observations"]:
        assert set(o) >= {"t_s", "az_rad", "el_rad"} and all(isinstance(o[k], float) for k in ("t_s", "az_rad", "el_rad"))
    # same numbers as the library
    sc = build_scenario(name, seed=2)
    assert [o["t_s"] for o in d["observations"]] == [o.t_s for o in sc.observations]
    assert [o["az_rad"] for o in d["observations"]] == [o.az_rad for o in sc.observations]


def test_cli_text_output():
    rc, out = _run_cli(["scenario", "nrho"])
    assert rc == 0
    lines = out.strip().splitlines()
    assert lines[0].startswith("scenario nrho")
    table = [ln for ln in lines if ln.strip()[:1].isdigit()]
    assert len(table) == build_scenario("nrho").summary()["n_observations"]
    assert "2024-05-03" in table[0]
