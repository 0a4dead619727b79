"""``track`` on arcs it has not seen: it fits at the arcsecond level with a consistent covariance,
or it says it could not (``fit_ok`` false, exit 3); never confidently wrong. Through the CLI
(``python -m hpgm_ros track FILE --json``, a subprocess), on simulated real-sky truth.

Truth: a Chang'e 5-T1-like highly eccentric cislunar orbit (perigee ~33,000 km, apogee ~560,000
km, near apogee; the state of test_orbit_fit.py) on DE421 with Earth J2 and solar radiation
pressure (area-to-mass ratio 0.027 m^2/kg, Cr 1, conical shadows: the SRP-dominated object of the
real case), astrometric RA/Dec from two MPC observatories (J57 and G96, built-in codes) with
Gaussian noise of the stated 0.5" (ADES rmsRA of RA cos Dec, rmsDec), seeded. Arcs:

* ``three``: 3 nights (3 observations per station and night; the others 4);
* ``weeks``: nights 0, 1, 15, 16, 41, 42 (gaps of 2 and 3.6 weeks, inside the tracker's 30 days);
* ``sixweeks``: nights 0-2 and 44-46 (a 6-week gap: the fit keeps to the last 3-night arc).

Verdict of each run (:func:`_verdict`): fit_ok and exit 0, the residual RMS at the arcsecond level
(< 1.5" per axis: 3 sigma) and the truth's NEES at the final epoch under ``final.cov_gcrs`` <= the
chi-square(6) 0.999 quantile (22.46); or fit_ok false, exit 3 and the reasons in fit_problems.
Before the fit carried the uncertainty of the forces it omits (consider parameters, orbit_fit.py
step 6), point masses on these 3 nights were the confidently wrong case: fit_ok, chi2/dof 0.77,
NEES 32.6 (measured with 4 observations per station and night, 500 particles).
"""
from __future__ import annotations

import json
import math
import os
import pathlib
import subprocess
import sys
from datetime import datetime, timezone

import numpy as np
import pytest
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.analysis.models import build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.propagation import EphemerisModel, propagate_eci
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.formats import builtin_obscodes, read_observations
from hpgm_ros.formats.utc import epoch_of
from hpgm_ros.sensors.measurement import AnglesMeasurement

REPO = pathlib.Path(__file__).resolve().parents[1]
EPOCH = datetime(2022, 1, 15, 18, 0, tzinfo=timezone.utc)
#: GCRS km, km/s at EPOCH (Chang'e 5-T1-like, near apogee).
X0 = np.array([4.80550341e05, -1.58941171e03, -7.56116540e04, -4.02357615e-01, 3.01773474e-01, 2.08367993e-01])
AMR = 0.027
SIGMA_ARCSEC = 0.5
STATIONS = ("J57", "G96")
#: name -> (nights, seed, observations per station and night)
ARCS = {"three": ((0, 1, 2), 1, 3), "weeks": ((0, 1, 15, 16, 41, 42), 3, 4), "sixweeks": ((0, 1, 2, 44, 45, 46), 4, 4)}
NEES_MAX = float(chi2_dist.ppf(0.999, 6))
PARTICLES = "300"
#: The default suite's run (18 observations, 200 particles: ~19 s of CPU, measured under load).
FAST_PARTICLES = "200"


def _simulate(nights, seed: int, path: pathlib.Path, per_half_night: int = 4) -> dict:
    """Write the ADES PSV file of the truth's noisy observations; returns {utc string: truth state}."""
    codes = builtin_obscodes()
    models = build_models(frames="iers", epoch_utc=EPOCH, site=codes[STATIONS[0]], sigma_rad=SIGMA_ARCSEC * ARCSEC_RAD,
                          angles="radec", dynamics="ephemeris")
    filt = models.make_filter(FilterConfig(n_particles=100))
    truth_dyn = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True, area_to_mass_m2_kg=AMR)
    rng = np.random.default_rng(seed)
    epochs = [(n * 86400.0 + 7200.0 + k * 7 * 3600.0 + j * 1500.0, stn)
              for n in nights for k, stn in enumerate(STATIONS) for j in range(per_half_night)]
    x, t, rows, truth = X0[None].copy(), 0.0, [], {}
    for tj, stn in epochs:
        p = propagate_eci(x, t, tj, truth_dyn, rtol=1e-11, atol=1e-13)
        assert p.ok[0]
        x, t = p.states_eci, tj
        m = AnglesMeasurement(tj, np.zeros(2), np.full(2, SIGMA_ARCSEC * ARCSEC_RAD), kind="radec", site=codes[stn])
        z = filt.sensor_for(m).predict(x, tj)[0]
        z = z + rng.normal(0.0, SIGMA_ARCSEC * ARCSEC_RAD, 2) / np.array([math.cos(z[1]), 1.0])  # RA cos Dec, Dec
        e = epoch_of(EPOCH).plus_seconds(tj)
        truth[str(e)] = x[0].copy()
        rows.append(f"SIM{seed:03d}|{stn}|{e.iso(3)}Z|{math.degrees(z[0]) % 360.0:.9f}|{math.degrees(z[1]):.9f}|"
                    f"{SIGMA_ARCSEC}|{SIGMA_ARCSEC}")
    path.write_text("# version=2017\ntrkSub|stn|obsTime|ra|dec|rmsRA|rmsDec\n" + "\n".join(rows) + "\n")
    return truth


@pytest.fixture(scope="module")
def arcs(tmp_path_factory):
    """arc name -> (ADES file, truth by epoch), simulated on first use."""
    d = tmp_path_factory.mktemp("acceptance")

    class Arcs(dict):
        def __missing__(self, name):
            nights, seed, per = ARCS[name]
            f = d / f"{name}.psv"
            self[name] = (f, _simulate(nights, seed, f, per_half_night=per))
            return self[name]
    return Arcs()


def _track(path, *options, particles: str = PARTICLES):
    cmd = [sys.executable, "-m", "hpgm_ros", "track", str(path), "--particles", particles, "--seed", "1", "--json",
           *options]
    p = subprocess.run(cmd, cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=3600)
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    assert len(lines) == 1, (p.returncode, p.stdout[-2000:], p.stderr[-2000:])
    return p.returncode, json.loads(lines[0]), p.stderr


def _verdict(code, doc, err, truth) -> str:
    """"fit" (arcsecond fit, truth consistent) or "refused" (fit_ok false, exit 3); AssertionError for a
    confidently wrong result or an unclear one."""
    if not doc["fit_ok"]:
        assert code == 3 and doc["fit_problems"] and "FIT FAILED ITS OWN CHECKS" in err, (code, doc["fit_problems"])
        return "refused"
    assert code == 0, (code, err[-2000:])
    rms = doc["rms_arcsec"]
    assert rms["ra_cosdec"] < 3 * SIGMA_ARCSEC and rms["dec"] < 3 * SIGMA_ARCSEC, rms
    fin = doc["final"]
    e = truth[fin["utc"]] - np.array(fin["state_gcrs_km"])
    P = np.array(fin["cov_gcrs"])
    nees = float(e @ np.linalg.solve(P, e))
    assert nees <= NEES_MAX, f"confidently wrong: fit_ok with the truth's NEES {nees:.1f} > {NEES_MAX:.2f}; {fin['source']}"
    return "fit"


def test_point_masses_on_a_three_night_arc_of_an_srp_object(arcs, tmp_path):
    """The case that was confidently wrong: point masses on 3 nights of an object with J2 and SRP.
    Also the ADES residual file of the run reads back with our reader, one row per observation."""
    f, truth = arcs["three"]
    res = tmp_path / "three.res.psv"
    code, doc, err = _track(f, "--force-model", "point-mass", "--residuals-ades", str(res), particles=FAST_PARTICLES)
    assert _verdict(code, doc, err, truth) == "fit"
    assert {c["name"] for c in doc["fit"]["consider"]} == {"area_to_mass_m2_kg", "j2"}
    back = read_observations(res).observations
    assert len(back) == len(doc["residuals"]) == len(truth)
    assert [str(o.epoch_utc) for o in back] == [r["utc"] for r in doc["residuals"]]


@pytest.mark.slow
@pytest.mark.parametrize("arc", sorted(ARCS))
def test_every_force_model_fits_or_says_it_cannot(arcs, arc):
    """Each arc with each force model: a consistent arcsecond fit or a loud refusal, never confidently
    wrong; with the truth's own forces (j2-srp, --amr 0.027) it fits."""
    f, truth = arcs[arc]
    verdicts = {}
    for options in (("point-mass",), ("j2",), ("j2-srp",), ("j2-srp", "--estimate-amr"), ("j2-srp", "--amr", str(AMR))):
        code, doc, err = _track(f, "--force-model", *options)
        verdicts[" ".join(options)] = _verdict(code, doc, err, truth)
    assert verdicts[f"j2-srp --amr {AMR}"] == "fit", verdicts


@pytest.mark.slow
def test_the_filter_posterior_that_answers_carries_the_omitted_forces(arcs, monkeypatch, capsys):
    """Where the batch fit is not quadratic at its 3-sigma points (short nonlinear arcs), ``final`` is the
    filter's posterior, built on the same point-mass dynamics as the fit: it must carry the consider
    parameters' share too. Forced here on the 3-night arc of the J2+SRP truth (the linearity check
    answers no): the truth's NEES under ``final.cov_gcrs`` within the chi-square(6) 0.999 quantile."""
    from hpgm_ros import cli
    from hpgm_ros.analysis import orbit_fit
    from hpgm_ros.commands import track as track_cmd

    monkeypatch.setattr(orbit_fit, "_linear_enough", lambda *a, **k: False)
    shares = []
    real = track_cmd.consider_covariance

    def recorded(*a, **k):
        shares.append(real(*a, **k))
        return shares[-1]
    monkeypatch.setattr(track_cmd, "consider_covariance", recorded)
    f, truth = arcs["three"]
    code = cli.main(["track", str(f), "--force-model", "point-mass", "--particles", FAST_PARTICLES, "--seed", "1",
                     "--json"])
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and doc["fit_ok"], doc["fit_problems"]
    fin = doc["final"]
    assert fin["source"].startswith("filter posterior") and "consider" in fin["source"], fin["source"]
    assert {c["name"] for c in doc["fit"]["consider"]} == {"area_to_mass_m2_kg", "j2"}
    e = truth[fin["utc"]] - np.array(fin["state_gcrs_km"])
    P = np.array(fin["cov_gcrs"])
    assert len(shares) == 1 and np.all(np.linalg.eigvalsh(shares[0]) > -1e-12 * np.abs(shares[0]).max())
    nees = float(e @ np.linalg.solve(P, e))
    without = float(e @ np.linalg.solve(P - shares[0], e))
    print(f"truth NEES of the filter posterior: {nees:.2f} with the consider share, {without:.2f} without")
    assert nees <= NEES_MAX, (nees, without)
