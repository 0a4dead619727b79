"""Every covariance ``track`` publishes per update carries the consider parameters' share.

A filter on point-mass dynamics lacks the uncertainty of the forces it omits (Earth J2, solar
radiation pressure with an unknown area-to-mass ratio) just as the batch fit's ``A^-1`` does
(Tapley, Schutz and Born, *Statistical Orbit Determination*, 2004, section 6.3). On a small
simulated real-sky arc (a Chang'e 5-T1-like orbit, two MPC observatories, 0.5" noise), through the
CLI in-process, the OEM's per-update covariances read back with our reader:

* point masses (J2 and the AMR considered): every block >= the filter's own posterior (generalized
  eigenvalues >= 1, the largest above 1: the share is not empty), the mixture JSON's components
  carry the same share (``consider_cov``), ``final_std_gcrs`` is the last block's, and at the last
  update (the fit epoch) the filter's share agrees with the batch fit's, which is computed from the
  fit's own normal matrix (``consider_covariance``);
* ``--force-model j2-srp --amr 0.027`` (nothing omitted, the AMR given): every block equals the
  filter's own posterior and the OEM COMMENT and the JSON say ``formal``.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
from datetime import datetime, timezone

import numpy as np
import pytest
import scipy.linalg

from hpgm_ros import cli
from hpgm_ros.analysis.models import build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.propagation import EphemerisModel, propagate_eci
from hpgm_ros.commands import track
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.formats import builtin_obscodes
from hpgm_ros.formats.odm import read_mixture_json, read_oem
from hpgm_ros.formats.utc import epoch_of
from hpgm_ros.sensors.measurement import AnglesMeasurement

EPOCH = datetime(2022, 1, 15, 18, 0, tzinfo=timezone.utc)
#: GCRS km, km/s at EPOCH (Chang'e 5-T1-like, near apogee), as test_track_acceptance.py.
X0 = np.array([4.80550341e05, -1.58941171e03, -7.56116540e04, -4.02357615e-01, 3.01773474e-01, 2.08367993e-01])
AMR = 0.027
SIGMA_ARCSEC = 0.5
STATIONS = ("J57", "G96")
PARTICLES = "200"


def _simulate(path, nights=(0, 1), per_half_night: int = 3) -> None:
    """ADES PSV of the noisy observations of a J2 + SRP truth (seeded)."""
    codes = builtin_obscodes()
    models = build_models(frames="iers", epoch_utc=EPOCH, site=codes[STATIONS[0]], sigma_rad=SIGMA_ARCSEC * ARCSEC_RAD,
                          angles="radec", dynamics="ephemeris")
    filt = models.make_filter(FilterConfig(n_particles=100))
    truth_dyn = EphemerisModel(filt.dynamics.epoch_jd_tdb, j2=True, area_to_mass_m2_kg=AMR)
    rng = np.random.default_rng(7)
    epochs = [(n * 86400.0 + 7200.0 + k * 7 * 3600.0 + j * 1500.0, stn)
              for n in nights for k, stn in enumerate(STATIONS) for j in range(per_half_night)]
    x, t, rows = X0[None].copy(), 0.0, []
    for tj, stn in epochs:
        p = propagate_eci(x, t, tj, truth_dyn, rtol=1e-11, atol=1e-13)
        x, t = p.states_eci, tj
        m = AnglesMeasurement(tj, np.zeros(2), np.full(2, SIGMA_ARCSEC * ARCSEC_RAD), kind="radec", site=codes[stn])
        z = filt.sensor_for(m).predict(x, tj)[0]
        z = z + rng.normal(0.0, SIGMA_ARCSEC * ARCSEC_RAD, 2) / np.array([math.cos(z[1]), 1.0])
        e = epoch_of(EPOCH).plus_seconds(tj)
        rows.append(f"SIMC|{stn}|{e.iso(3)}Z|{math.degrees(z[0]) % 360.0:.9f}|{math.degrees(z[1]):.9f}|"
                    f"{SIGMA_ARCSEC}|{SIGMA_ARCSEC}")
    path.write_text("# version=2017\ntrkSub|stn|obsTime|ra|dec|rmsRA|rmsDec\n" + "\n".join(rows) + "\n")


@pytest.fixture(scope="module")
def arc(tmp_path_factory):
    d = tmp_path_factory.mktemp("consider")
    f = d / "arc.psv"
    _simulate(f)
    return d, f


def _track(monkeypatch, d, f, name, *options):
    """Run ``track`` in-process; returns (exit code, JSON, the TrackRun (with its batch fit as ``.fit``), OEM
    segment, mixture doc, OEM text)."""
    runs, fits = [], []
    real, real_fit = track.track_observations, track.batch_fit

    def recorded(*a, **k):
        runs.append(real(*a, **k))
        return runs[-1]

    def recorded_fit(*a, **k):
        fits.append(real_fit(*a, **k))
        return fits[-1]
    monkeypatch.setattr(track, "track_observations", recorded)
    monkeypatch.setattr(track, "batch_fit", recorded_fit)
    oem = d / f"{name}.oem"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["track", str(f), "--particles", PARTICLES, "--seed", "1", "--json", "--oem", str(oem),
                         *options])
    doc = json.loads(out.getvalue().strip().splitlines()[-1])
    (seg,) = read_oem(oem)
    run_ = runs[0]
    run_.fit = fits[0][0]
    return code, doc, run_, seg, read_mixture_json(d / f"{name}.mixture.json"), oem.read_text()


def test_point_masses_publish_the_consider_share_at_every_update(arc, monkeypatch):
    d, f = arc
    code, doc, run_, seg, mix, text = _track(monkeypatch, d, f, "pm", "--force-model", "point-mass")
    assert code in (0, 3), doc["fit_problems"]
    basis = doc["update_covariance"]
    assert basis["basis"] == "formal+consider" and basis["n_with_consider"] == basis["n_updates"] == len(run_.covs)
    assert {c["name"] for c in basis["consider"]} == {"area_to_mass_m2_kg", "j2"}
    assert "covariance basis: formal+consider" in text
    assert max(len(line) for line in text.splitlines()) <= 254     # KVN line length (CCSDS 502.0-B-3)
    assert len(seg.epochs) == len(run_.covs) and len(mix["epochs"]) == len(run_.covs)
    top = []
    for e, formal, rec in zip(seg.epochs, run_.covs, mix["epochs"], strict=True):
        published = seg.covs[e]
        lam = scipy.linalg.eigh(published, 0.5 * (formal + formal.T), eigvals_only=True)
        assert lam.min() >= 1.0 - 1e-6, (str(e), lam)
        top.append(lam.max())
        C = rec["consider_cov"]
        assert np.allclose(published - formal, C, rtol=1e-9, atol=1e-12 * np.abs(published).max())
        w, P = rec["weights"], rec["covs"]
        mu = rec["means"]
        m = w @ mu
        mm = np.einsum("k,kij->ij", w, P) + np.einsum("k,ki,kj->ij", w, mu - m, mu - m)
        assert np.allclose(mm, published, rtol=1e-6, atol=1e-9 * np.abs(published).max())   # mixture = OEM block
    assert max(top) > 1.05, top           # the omitted forces matter on this arc
    last = seg.covs[seg.epochs[-1]]
    assert np.allclose(doc["final_std_gcrs"], np.sqrt(np.diag(last)), rtol=1e-12)
    assert np.all(np.array(doc["final_std_gcrs"]) >= np.array(doc["final_std_gcrs_formal"]))
    # two independent accounts of the same share at the last update (= the fit epoch): the filter's
    # own sensitivity P G^T c over its history, and the batch fit's A^-1 G^T c
    assert doc["fit"]["fit_epoch_utc"] == str(seg.epochs[-1])
    t_last = seg.epochs[-1].seconds_since(run_.frame_epoch)
    cfg = run_.filter.config
    batch = track.consider_covariance(run_.fit, t_last, rtol=cfg.rtol, atol=cfg.atol)
    mine = run_.consider_covs[-1]
    print("last update: consider share std, filter", np.sqrt(np.diag(mine)), "batch", np.sqrt(np.diag(batch)))
    assert np.allclose(np.sqrt(np.diag(mine)), np.sqrt(np.diag(batch)), rtol=0.2, atol=0.0)


def test_nothing_omitted_publishes_the_formal_covariance(arc, monkeypatch):
    d, f = arc
    code, doc, run_, seg, mix, text = _track(monkeypatch, d, f, "full", "--force-model", "j2-srp", "--amr", str(AMR))
    assert code in (0, 3), doc["fit_problems"]
    basis = doc["update_covariance"]
    assert basis["basis"] == "formal" and basis["consider"] == [] and basis["n_with_consider"] == 0
    assert "covariance basis: formal" in text and "formal+consider" not in text
    for e, formal, rec in zip(seg.epochs, run_.covs, mix["epochs"], strict=True):
        assert np.allclose(seg.covs[e], formal, rtol=1e-13, atol=0.0)
        assert "consider_cov" not in rec
    assert doc["final_std_gcrs"] == doc["final_std_gcrs_formal"]


def test_the_sensitivity_is_the_linear_estimators_and_never_above_the_datas():
    """``S = (G^T G + [P^-1 - G^T G]_+)^-1 G^T c``: ``P G^T c`` for a linear estimator's covariance
    (``P^-1`` = a prior's information + ``G^T G``), the batch response ``(G^T G)^-1 G^T c`` for a
    covariance wider than the data allow (process noise, inflation), whatever the units' scales."""
    from hpgm_ros.analysis.orbit_fit import _sensitivity_map

    rng = np.random.default_rng(5)
    scale = np.array([1e3, 1e2, 1e3, 1e-2, 1e-3, 1e-2])            # km and km/s: columns of G per unit
    G = rng.normal(size=(20, 6)) / scale[None, :]
    A = G.T @ G
    L = rng.normal(size=(6, 6)) / scale[None, :]
    prior = 0.1 * L.T @ L
    P = np.linalg.inv(A + prior)
    assert np.allclose(_sensitivity_map(P, G), P @ G.T, rtol=1e-7, atol=1e-12 * np.abs(P @ G.T).max())
    wide = 4.0 * np.linalg.inv(A)
    batch = np.linalg.solve(A, G.T)
    assert np.allclose(_sensitivity_map(wide, G), batch, rtol=1e-7, atol=1e-12 * np.abs(batch).max())
    assert not np.allclose(wide @ G.T, batch, rtol=0.5)               # the naive P G^T would be 4x
