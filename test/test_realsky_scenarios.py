"""Real-sky scenarios (scenarios/realsky.py), the filter's dynamics and measurement-model hook, and
the real-sky experiment: the JSON contract of ``scenario --epoch --frames iers --dynamics
ephemeris --json``, truth/angle consistency, the NRHO's week near the DE421 Moon, 2025-2035."""
from __future__ import annotations

import contextlib
import io
import json
import math
from datetime import datetime

import numpy as np
import pytest

from hpgm_ros.astro.ephemeris import de421
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, Site
from hpgm_ros.astro.orbits import nrho_9_2_south
from hpgm_ros.astro.propagation import CR3BPModel, EphemerisModel, MoonFrameCR3BPModel
from hpgm_ros.astro.rotating_frame import pulsating_to_gcrs
from hpgm_ros.cli import main as cli_main
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.scenarios.realsky import de421_frame_model, epoch_jd_tdb, parse_epoch_utc
from hpgm_ros.sensors.angles import AstrometricRaDecModel, TopocentricAzElModel
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

EPOCH = "2027-03-01T00:00:00Z"
OBS_KEYS = {"t_s", "utc", "az_rad", "el_rad", "ra_rad", "dec_rad", "az_true_rad", "el_true_rad",
            "ra_true_rad", "dec_true_rad", "truth_gcrs_km"}
PAPER_TOP_KEYS = set(build_scenario("nrho", noise_arcsec=0.0).summary())


def _cli_json(*argv) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli_main(list(argv)) == 0
    return json.loads(buf.getvalue())


@pytest.fixture(scope="module")
def nrho_json() -> dict:
    return _cli_json("scenario", "nrho", "--epoch", EPOCH, "--frames", "iers", "--dynamics", "ephemeris", "--json")


def test_cli_contract_keys_and_shapes(nrho_json):
    d = nrho_json
    assert PAPER_TOP_KEYS <= set(d)  # today's keys stay
    assert d["frames"] == "iers" and d["dynamics"] == "ephemeris" and d["ephemeris"] == "de421.bsp"
    assert len(d["moon_gcrs_km"]) == 6
    assert 356000.0 < np.linalg.norm(d["moon_gcrs_km"][:3]) < 407000.0
    assert d["n_observations"] == len(d["observations"]) > 0
    for o in d["observations"]:
        assert OBS_KEYS <= set(o)
        assert len(o["truth_gcrs_km"]) == 6
        when = datetime.fromisoformat(o["utc"].replace("Z", "+00:00"))
        t_s = (when - parse_epoch_utc(EPOCH)).total_seconds()
        assert abs(t_s - o["t_s"]) < 1e-3  # no leap second in 2027
        # noisy minus noiseless: a few sigma of 1.5 arcsec
        for a, b in (("az", "az_true"), ("el", "el_true"), ("ra", "ra_true"), ("dec", "dec_true")):
            diff = math.remainder(o[f"{a}_rad"] - o[f"{b}_rad"], 2 * math.pi)
            assert abs(diff) < 8 * d["sigma_rad"]
    # the Moon at the first observation is DE421's
    t0 = d["observations"][0]["t_s"]
    jd = epoch_jd_tdb(parse_epoch_utc(EPOCH)) + t0 / 86400.0
    r, _ = de421().moon_gcrs(jd)
    assert np.linalg.norm(np.asarray(d["moon_gcrs_km"][:3]) - r) < 0.01  # km (TAI vs TDB seconds: < 1 ms)


def test_noiseless_angles_match_the_truth(nrho_json):
    d = nrho_json
    model = de421_frame_model(parse_epoch_utc(EPOCH))
    site = Site(**d["site"])
    t = np.array([o["t_s"] for o in d["observations"]])
    x = np.array([o["truth_gcrs_km"] for o in d["observations"]])
    azel = TopocentricAzElModel(site, model).predict(x, t)
    radec = AstrometricRaDecModel(site, model).predict(x, t)
    true_azel = np.array([[o["az_true_rad"], o["el_true_rad"]] for o in d["observations"]])
    true_radec = np.array([[o["ra_true_rad"], o["dec_true_rad"]] for o in d["observations"]])
    assert np.max(np.abs(np.remainder(azel - true_azel + np.pi, 2 * np.pi) - np.pi)) < 1e-9
    assert np.max(np.abs(np.remainder(radec - true_radec + np.pi, 2 * np.pi) - np.pi)) < 1e-9
    # and the visibility conditions hold at every observation: night, above the mask
    assert np.all(true_azel[:, 1] >= math.radians(5.0) - 1e-9)
    sun = model.sun_position_gcrs(t)
    up = model.gcrs_to_enu_matrix(site, t)[:, 2, :]
    sun_el = np.arcsin(np.einsum("ij,ij->i", up, sun / np.linalg.norm(sun, axis=1, keepdims=True)))
    assert np.all(sun_el <= math.radians(-12.0) + 1e-6)


def test_truth_is_the_ephemeris_propagation_of_the_carried_state(nrho_json):
    d = nrho_json
    model = de421_frame_model(parse_epoch_utc(EPOCH))
    moon0 = model.moon_state_gcrs(0.0)
    x0 = pulsating_to_gcrs(np.asarray(d["truth_initial_synodic"]), moon0)
    np.testing.assert_allclose(d["truth_initial_gcrs_km"], x0, rtol=0, atol=1e-9)
    dyn = EphemerisModel(epoch_jd_tdb(parse_epoch_utc(EPOCH)))
    t = np.array([o["t_s"] for o in d["observations"]])
    res = dyn.propagate_eci(x0[None], 0.0, t, rtol=1e-12, atol=1e-12)
    x = np.array([o["truth_gcrs_km"] for o in d["observations"]])
    assert np.max(np.abs(res.states_eci[:, 0, :3] - x[:, :3])) < 1e-4  # km: two integrators, one model


@pytest.mark.filterwarnings("ignore::hpgm_ros.astro.timescales.LeapSecondExpiredWarning")
@pytest.mark.parametrize("epoch", ["2025-02-01T03:00:00Z", "2027-01-21T22:00:00Z", "2035-11-15T00:00:00Z"])
def test_nrho_stays_near_the_moon_for_a_week(epoch):
    when = parse_epoch_utc(epoch)
    model = de421_frame_model(when)
    x0 = pulsating_to_gcrs(nrho_9_2_south().state0_nd, model.moon_state_gcrs(0.0))
    dyn = EphemerisModel(epoch_jd_tdb(when))
    t = np.arange(1, 7 * 24 + 1) * 3600.0
    res = dyn.propagate_eci(x0[None], 0.0, t)
    assert np.all(res.ok)
    moon = model.moon_position_gcrs(t)
    dist = np.linalg.norm(res.states_eci[:, 0, :3] - moon, axis=1)
    # 9:2 NRHO: perilune ~3,200 km, apolune ~71,000 km from the Moon's centre; not corrected to
    # a quasi-periodic orbit, so it may drift, but stays bound within a week
    assert dist.min() > 1737.4 and dist.max() < 80000.0


@pytest.mark.slow  # ~20 s: the L2 run's 16-day visibility grids
def test_other_trajectories_and_radec_contract():
    for name in ("l2", "butterfly"):
        sc = build_scenario(name, epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="ephemeris",
                            angles="radec")
        d = json.loads(json.dumps(sc.summary()))
        assert PAPER_TOP_KEYS <= set(d) and d["angles"] == "radec" and len(d["moon_gcrs_km"]) == 6
        assert d["n_observations"] > 0 and all(OBS_KEYS <= set(o) for o in d["observations"])
        assert all(o.kind == "radec" for o in sc.observations)
        np.testing.assert_array_equal(sc.z, sc.obs_radec)


def test_one_scenario_type_with_an_optional_real_sky_part():
    from hpgm_ros.scenarios.realsky import RealSkyScenario
    from hpgm_ros.scenarios.scenario import RealSkyPart, Scenario
    paper = build_scenario("nrho", seed=2)
    sky = build_scenario("nrho", seed=2, epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="cr3bp")
    assert type(paper) is type(sky) is Scenario and RealSkyScenario is Scenario
    assert paper.realsky is None and isinstance(sky.realsky, RealSkyPart)
    for attribute in ("obs_radec", "truth_obs_gcrs", "truth_model", "frames", "angles"):
        with pytest.raises(AttributeError):
            getattr(paper, attribute)
    assert sky.frames == "iers" and sky.dynamics == "cr3bp" and sky.angles == "azel"
    assert sky.obs_radec is sky.realsky.obs_radec and sky.truth_obs_gcrs.shape == (len(sky.observations), 6)
    t = sky.observation_times_s
    np.testing.assert_array_equal(sky.truth_eci(t), sky.truth_obs_gcrs)
    np.testing.assert_array_equal(sky.truth_gcrs(t), sky.truth_interpolated(t))
    np.testing.assert_array_equal(sky.z, sky.obs_azel)
    assert sky.utc(3600.0) == sky.model.utc_datetime(3600.0)


def test_paper_json_unchanged_without_the_flags():
    plain = _cli_json("scenario", "nrho", "--json")
    explicit = _cli_json("scenario", "nrho", "--frames", "paper", "--dynamics", "cr3bp", "--json")
    assert plain == explicit
    assert set(plain) == PAPER_TOP_KEYS
    assert set(plain["observations"][0]) == {"t_s", "az_rad", "el_rad"}


def test_flags_that_need_the_real_sky_are_refused():
    with pytest.raises(ValueError, match="real sky"):
        build_scenario("nrho", dynamics="ephemeris")
    with pytest.raises(ValueError, match="real sky"):
        build_scenario("nrho", angles="radec")
    with pytest.raises(ValueError, match="outside the coverage"):
        build_scenario("nrho", epoch_utc="2060-01-01T00:00:00Z", frames="iers", dynamics="ephemeris")


# ------------------------------------------------------------------------ the filter's hooks
def test_sensor_for_is_the_one_cached_place():
    paper = FrameModel()
    own = AzElModel(COLLEGE_STATION, paper)
    f = Filter(FilterConfig(method="hpgm", n_particles=200), own)
    assert isinstance(f.dynamics, CR3BPModel) and f.dynamics.frame_model is paper
    z = AnglesMeasurement(0.0, (1.0, 0.5), 1e-5)
    assert f.sensor_for(z) is own
    other = Site(40.0, -100.0, 100.0)
    s1 = f.sensor_for(AnglesMeasurement(0.0, (1.0, 0.5), 1e-5, site=other))
    assert s1.site == other and s1.model is paper and s1 is f.sensor_for(AnglesMeasurement(5.0, (1.0, 0.4), 1e-5, site=other))
    iers = de421_frame_model(parse_epoch_utc(EPOCH))
    g = Filter(FilterConfig(method="hpgm", n_particles=200), TopocentricAzElModel(COLLEGE_STATION, iers))
    assert isinstance(g.dynamics._real, MoonFrameCR3BPModel)
    rd = g.sensor_for(AnglesMeasurement(0.0, (1.0, 0.5), 1e-5, kind="radec"))
    assert isinstance(rd, AstrometricRaDecModel) and rd.astrometric and rd.model is iers


def test_moon_frame_cr3bp_stm_matches_finite_differences():
    iers = de421_frame_model(parse_epoch_utc(EPOCH))
    dyn = MoonFrameCR3BPModel(iers)
    x0 = pulsating_to_gcrs(nrho_9_2_south().state0_nd, iers.moon_state_gcrs(100.0))
    same = dyn.propagate_eci(x0[None], 100.0, 100.0)
    np.testing.assert_allclose(same.states_eci[0], x0, rtol=1e-13, atol=1e-9)
    res = dyn.propagate_eci(x0[None], 100.0, 100.0 + 6 * 3600.0, stm=True, rtol=1e-12, atol=1e-12)
    h = np.array([1.0, 1.0, 1.0, 1e-5, 1e-5, 1e-5])
    X = np.concatenate([x0 + np.diag(h), x0 - np.diag(h)])
    fd = dyn.propagate_eci(X, 100.0, 100.0 + 6 * 3600.0, rtol=1e-12, atol=1e-12).states_eci
    num = ((fd[:6] - fd[6:]) / (2 * h[:, None])).T
    np.testing.assert_allclose(res.stm_eci[0], num, rtol=2e-5, atol=1e-6 * np.abs(num).max())
    # the ephemeris truth and the CR3BP drift apart over hours (the CR3BP's model error)
    eph = EphemerisModel(epoch_jd_tdb(parse_epoch_utc(EPOCH)))
    e = eph.propagate_eci(x0[None], 100.0, 100.0 + 12 * 3600.0, rtol=1e-12, atol=1e-12).states_eci[0]
    c = dyn.propagate_eci(x0[None], 100.0, 100.0 + 12 * 3600.0, rtol=1e-12, atol=1e-12).states_eci[0]
    assert np.linalg.norm(e[:3] - c[:3]) > 20.0  # km, >> 1.5 arcsec at the Moon (~3 km)


def test_cr3bp_in_the_real_sky_honours_the_backend(monkeypatch):
    """CR3BPModel with IERS frames delegates to MoonFrameCR3BPModel and passes ``backend`` on."""
    import hpgm_ros.astro.propagation as prop

    seen = []
    real = prop.propagate
    monkeypatch.setattr(prop, "propagate", lambda *a, **k: seen.append(k.get("backend")) or real(*a, **k))
    iers = de421_frame_model(parse_epoch_utc(EPOCH))
    x0 = pulsating_to_gcrs(nrho_9_2_south().state0_nd, iers.moon_state_gcrs(100.0))
    a = CR3BPModel(iers).propagate_eci(x0[None], 100.0, 3700.0, backend="numpy")
    pytest.importorskip("numba")
    b = CR3BPModel(iers).propagate_eci(x0[None], 100.0, 3700.0, backend="numba")
    assert seen == ["numpy", "numba"]
    np.testing.assert_allclose(b.states_eci, a.states_eci, rtol=0, atol=1e-6)   # km, km/s: tolerance-level


def test_experiment_realsky_records_the_models():
    from hpgm_ros.analysis.experiment import run_experiment
    r = run_experiment("nrho", "hpgm", 300, 1, max_observations=3, metric_samples=400,
                       epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="ephemeris", angles="radec")
    assert r["frames"] == "iers" and r["dynamics"] == "ephemeris" and r["truth_dynamics"] == "ephemeris"
    assert r["angles"] == "radec" and r["crlb_model"]["dynamics"] == "ephemeris"
    assert r["crlb_model"]["angles"] == "radec" and r["failed_at_step"] is None
    assert len(r["steps"]) == 3 and all(len(s["crlb_std_enu"]) == 6 for s in r["steps"])
    assert r["epoch_utc"].startswith("2027-01-21T22:00:00")


def test_hpgm_refine_in_the_real_sky_reaches_the_bound():
    """The full-history refinement uses the filter's dynamics (ephemeris) and each observation's
    measurement model (az/el in the IERS frames): at 2000 particles over the 2027 pass (18
    observations) it ends within 10 % of the CRLB on every axis and consistent (the acceptance
    of the real-sky acceptance is at the final epoch; mid-pass, before the fits are linear enough, it is not
    always consistent: NEES 27 at update 9 of this seed, docs/REALSKY.md)."""
    import numpy as np

    from hpgm_ros.analysis.experiment import run_experiment
    r = run_experiment("nrho", "hpgm-refine", 2000, 1, metric_samples=2000,
                       epoch_utc="2027-01-21T22:00:00Z", frames="iers", dynamics="ephemeris", angles="azel")
    assert r["failed_at_step"] is None
    last = r["steps"][-1]
    ratio = np.array(last["std_enu"]) / np.array(last["crlb_std_enu"])
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio
    assert last["consistent"], (last["nees"], last["truth_hpd"])


def test_characteristics_in_the_real_sky():
    """rates in the iers model are the time derivative of the topocentric az/el (central
    differences), and energy/jacobi are evaluated in the DE421 Moon's pulsating frame."""
    from hpgm_ros.astro.frames import eci_to_synodic, synodic_to_eci
    from hpgm_ros.sensors.measurements import angular_rates

    iers = de421_frame_model(parse_epoch_utc(EPOCH))
    x0 = pulsating_to_gcrs(nrho_9_2_south().state0_nd, iers.moon_state_gcrs(0.0))
    dyn = EphemerisModel(epoch_jd_tdb(parse_epoch_utc(EPOCH)))
    t = np.array([3600.0 - 1.0, 3600.0, 3600.0 + 1.0])
    x = dyn.propagate_eci(x0[None], 0.0, t, rtol=1e-12, atol=1e-12).states_eci[:, 0]
    z = TopocentricAzElModel(COLLEGE_STATION, iers).predict(x, t)
    fd = (z[2] - z[0]) / 2.0
    fd[0] = math.remainder(z[2, 0] - z[0, 0], 2 * math.pi) / 2.0
    rates = angular_rates(x[1], t[1], COLLEGE_STATION, iers)
    np.testing.assert_allclose(rates, fd, rtol=1e-5, atol=1e-12)
    syn = eci_to_synodic(x0, 0.0, iers)
    np.testing.assert_allclose(syn, nrho_9_2_south().state0_nd, rtol=0, atol=1e-12)
    np.testing.assert_allclose(synodic_to_eci(syn, 0.0, iers), x0, rtol=0, atol=1e-6)
