"""``track`` for real use: the batch fit's JSON contract, the exit status of a failed fit, the node's
defaults, optional products, and the osculating-elements conversion used to compare with Find_Orb.

* The contract keys (n_used, n_refused, rms_arcsec, residuals with used per observation, final with a
  6-vector and a 6x6 covariance, fit_ok) on a short simulated file; no ``--oem``: nothing written.
* Corrupted observations (two of five shifted by 0.02 deg) must not end as a quiet success: fit_ok
  false, ``fit_problems`` says why, exit 3, a loud stderr line; the JSON is still one line.
* The gate probability, custody streak and max_gap_s defaults are the tracker node's.
* ``osculating_elements`` inverts a state built from known elements (perifocal construction).
"""
from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from hpgm_ros import cli
from hpgm_ros.analysis.orbit_fit import elements_with_sigmas, osculating_elements
from hpgm_ros.commands import track

N_OBS = 5


def _run(args):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(args)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def tdm(tmp_path_factory):
    d = tmp_path_factory.mktemp("trackfit")
    f = d / "nrho.tdm"
    assert cli.main(["tdm", "write", "--scenario", "nrho", "--kind", "azel", "--out", str(f), "--seed", "2",
                     "--max-observations", str(N_OBS)]) == 0
    return d, f


def test_contract_keys_without_products(tdm):
    d, f = tdm
    code, out, err = _run(["track", str(f), "--frames", "paper", "--particles", "1500", "--method", "hpgm",
                           "--seed", "3", "--json"])
    lines = [ln for ln in out.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    doc = json.loads(lines[0])
    assert code == 0 and doc["fit_ok"] is True and doc["fit_problems"] == [], (code, err)
    for k in track.JSON_KEYS + track.FIT_KEYS:
        assert k in doc, k
    assert doc["n_used"] == N_OBS and doc["n_refused"] == {}
    assert len(doc["residuals"]) == N_OBS and all(r["used"] for r in doc["residuals"])
    for r in doc["residuals"]:
        assert set(r) >= {"utc", "stn", "dra_cosdec_arcsec", "ddec_arcsec", "used"}
        assert abs(r["dra_cosdec_arcsec"]) < 10 and abs(r["ddec_arcsec"]) < 10
    rms = doc["rms_arcsec"]
    assert set(rms) == {"ra_cosdec", "dec"} and 0 < rms["ra_cosdec"] < 5 and 0 < rms["dec"] < 5
    fin = doc["final"]
    assert len(fin["state_gcrs_km"]) == 6 and np.array(fin["cov_gcrs"]).shape == (6, 6)
    assert np.all(np.linalg.eigvalsh(np.array(fin["cov_gcrs"])) > 0)
    assert "amr" not in doc and "predictions" not in doc
    assert doc["oem"] is None and list(d.iterdir()) == [f]      # no --oem: nothing written


def test_corrupted_observations_fail_loudly_with_exit_3(tdm):
    d, f = tdm
    lines = f.read_text().splitlines()
    idx = [k for k, ln in enumerate(lines) if ln.startswith("ANGLE_1")]
    for k in idx[3:5]:                                  # observations 4 and 5: azimuth + 0.02 deg
        key, eq, epoch, value = lines[k].split()
        lines[k] = f"{key} {eq} {epoch} {float(value) + 0.02!r}"
    bad = d / "bad.tdm"
    bad.write_text("\n".join(lines) + "\n")
    code, out, err = _run(["track", str(bad), "--frames", "paper", "--particles", "1500", "--method", "hpgm",
                           "--seed", "3", "--json"])
    bad.unlink()
    (line,) = [ln for ln in out.splitlines() if ln.strip()]
    doc = json.loads(line)
    assert code == 3 and doc["fit_ok"] is False and doc["fit_problems"], (code, doc["fit_problems"])
    assert "FIT FAILED ITS OWN CHECKS" in err


def test_defaults_are_the_tracker_nodes():
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes.tracker.parameters import PARAMETERS

    spec = {p.name: p.default for p in PARAMETERS}
    assert track.GATE_PROBABILITY == spec["filter.gate_probability"]
    assert track.CUSTODY_LOSS_STREAK == spec["custody_loss_streak"]
    assert track.MAX_GAP_S == spec["max_gap_s"]


def _state_from_elements(a, e, i, raan, argp, M, gm=398600.436233):
    E = M
    for _ in range(60):
        E -= (E - e * math.sin(E) - M) / (1 - e * math.cos(E))
    nu = 2 * math.atan2(math.sqrt(1 + e) * math.sin(E / 2), math.sqrt(1 - e) * math.cos(E / 2))
    p = a * (1 - e * e)
    r = p / (1 + e * math.cos(nu))
    rp = np.array([r * math.cos(nu), r * math.sin(nu), 0.0])
    vp = math.sqrt(gm / p) * np.array([-math.sin(nu), e + math.cos(nu), 0.0])

    def R3(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])

    def R1(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])

    Q = R3(raan) @ R1(i) @ R3(argp)
    return np.concatenate([Q @ rp, Q @ vp])


def test_osculating_elements_invert_the_perifocal_construction():
    for el in ((295911.94, 0.8898, 27.01, 17.82, 149.23, 0.162), (42164.0, 0.01, 0.5, 300.0, 10.0, 200.0),
               (384400.0, 0.3, 120.0, 95.0, 275.0, 359.0)):
        x = _state_from_elements(el[0], el[1], *[math.radians(v) for v in el[2:]])
        got = osculating_elements(x)
        assert got["a_km"] == pytest.approx(el[0], rel=1e-10) and got["e"] == pytest.approx(el[1], abs=1e-12)
        for key, want in zip(("i_deg", "raan_deg", "argp_deg", "mean_anomaly_deg"), el[2:], strict=True):
            assert (got[key] - want + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-8), key
    P = np.diag([1.0, 1.0, 1.0, 1e-8, 1e-8, 1e-8])
    el, sig = elements_with_sigmas(_state_from_elements(295911.94, 0.8898, 0.47, 0.31, 2.6, 0.4), P)
    assert set(sig) == set(el) and all(v > 0 for v in sig.values())


def test_consider_covariance_maps_the_share_with_the_stm_and_the_direct_effect():
    """At the fit epoch the share is sum sigma^2 S S^T; an hour later it is sigma^2 d d^T with
    d = Phi S - dx/dp: Phi S alone when the moved dynamics are the same (dx/dp = 0), and the J2
    term's own push on the object when they add J2 (a difference of two propagations)."""
    from types import SimpleNamespace

    from hpgm_ros.analysis.orbit_fit import Consider
    from hpgm_ros.astro.propagation import EphemerisModel, propagate_eci

    dyn = EphemerisModel(2459595.25)
    x = np.array([3.3e4, 1.2e4, -5.0e3, 1.0, 4.2, 1.9])
    S = np.array([2.0, -1.0, 0.5, 1e-4, 2e-4, -1e-4])
    same = SimpleNamespace(state=x, t_s=0.0, dynamics=dyn, consider=[Consider("p", 3.0, S, dyn, 1.0)])
    kw = dict(rtol=1e-10, atol=1e-12)
    assert np.allclose(track.consider_covariance(same, 0.0, **kw), 9.0 * np.outer(S, S), rtol=0, atol=0)
    phi = propagate_eci(x[None], 0.0, 3600.0, dyn, stm=True, **kw).stm_eci[0]
    d = phi @ S
    assert np.allclose(track.consider_covariance(same, 3600.0, **kw), 9.0 * np.outer(d, d), rtol=1e-9, atol=0)
    j2 = dyn.with_zonal_degrees((2,))
    fit = SimpleNamespace(state=x, t_s=0.0, dynamics=dyn, consider=[Consider("j2", 1.0, S, j2, 1.0)])
    push = (propagate_eci(x[None], 0.0, 3600.0, j2, **kw).states_eci[0]
            - propagate_eci(x[None], 0.0, 3600.0, dyn, **kw).states_eci[0])
    assert np.linalg.norm(push[:3]) > 1e-3                           # J2 at 36,000 km moves it (km)
    d = phi @ S - push
    assert np.allclose(track.consider_covariance(fit, 3600.0, **kw), np.outer(d, d), rtol=1e-9, atol=0)
    assert not np.any(track.consider_covariance(SimpleNamespace(consider=[]), 5.0, **kw))
