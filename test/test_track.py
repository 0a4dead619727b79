"""``track`` and ``tdm write``: files in, one TrackingSession, OEM/OPM/mixture out.

* The loop closes: ``tdm write`` of a paper scenario (TDM + truth OEM) -> ``track --json``; the JSON
  keys of the contract; the OEM parses with the independent ``oem`` library and ccsds-ndm; the truth
  is inside (NEES <= 22.46, the chi-square(6) 0.999 quantile) at every OEM epoch with a covariance.
* ``track`` gives the estimate of an in-process :class:`TrackingSession` built by hand (not through
  the command) on the scenario's own measurements at the file's precision.
* Refusals: a malformed file exits 2 with ``file:line:``; a file with nothing usable exits 1 with
  ``n_used`` 0; a half-good file counts the bad half by reason.
"""
from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from hpgm_ros import cli
from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC, FrameModel
from hpgm_ros.astro.random import run_streams
from hpgm_ros.commands.track import JSON_KEYS
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.formats import read_observations
from hpgm_ros.formats.odm import read_mixture_json, read_oem
from hpgm_ros.formats.records import Observation
from hpgm_ros.formats.utc import UtcEpoch
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.session import TrackingSession

N_OBS = 5
PARTICLES = 1500
SEED = 3
CHI2_6_0999 = 22.46


@pytest.fixture(scope="module")
def loop(tmp_path_factory):
    d = tmp_path_factory.mktemp("track")
    tdm, truth, oem, opm = d / "nrho.tdm", d / "truth.oem", d / "est.oem", d / "est.opm"
    assert cli.main(["tdm", "write", "--scenario", "nrho", "--kind", "azel", "--out", str(tdm), "--seed", "2",
                     "--max-observations", str(N_OBS), "--truth-oem", str(truth)]) == 0
    return d, tdm, truth, oem, opm


@pytest.fixture(scope="module")
def tracked(loop, capsys_module=None):
    d, tdm, truth, oem, opm = loop
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = cli.main(["track", str(tdm), "--frames", "paper", "--dynamics", "cr3bp", "--particles", str(PARTICLES),
                         "--method", "hpgm", "--seed", str(SEED), "--oem", str(oem), "--opm", str(opm),
                         "--truth-oem", str(truth), "--json"])
    assert code == 0
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    return json.loads(lines[0])


def test_json_contract(tracked):
    doc = tracked
    for k in JSON_KEYS:
        assert k in doc
    assert doc["n_observations"] == N_OBS and doc["n_used"] == N_OBS and doc["n_rejected"] == {}
    assert len(doc["final_mean_gcrs_km"]) == 6 and len(doc["final_std_gcrs"]) == 6
    assert all(s > 0 for s in doc["final_std_gcrs"])
    c = doc["consistent_with"]
    assert c is not None and c["nees"] <= CHI2_6_0999 and 0.0 <= c["hpd_level"] <= 0.999 and c["consistent"]
    assert doc["final_epoch_utc"] == c["epoch_utc"]


def test_json_reports_the_model_monitor(tracked):
    mon = tracked["monitor"]
    assert mon["status"] in ("ok", "model_mismatch", "maneuver")
    assert mon["statistic"] >= 0.0 and 0.0 <= mon["p_value"] <= 1.0
    # the correct model (the scenario's own dynamics): no alarm, and every alarm would be an event
    assert mon["events"] == [] and mon["n_model_mismatch"] == mon["n_maneuver"] == 0 and mon["q_km2_s3"] == 0.0
    assert mon["status"] == "ok"


def test_oem_epochs_covariances_and_truth_inside(loop, tracked):
    d, tdm, truth, oem, opm = loop
    (seg,) = read_oem(oem)
    assert seg.metadata["CENTER_NAME"] == "EARTH" and seg.metadata["REF_FRAME"] in ("GCRF", "EME2000")
    obs = read_observations(tdm).observations
    assert list(seg.epochs) == [o.epoch_utc for o in obs]  # one state per update, at the observation epochs
    assert set(seg.covs) == set(seg.epochs)
    (tseg,) = read_oem(truth)
    for e, x in zip(seg.epochs, seg.states_km, strict=False):
        err = x - tseg.state_at(e)
        nees = float(err @ np.linalg.solve(seg.covs[e], err))
        assert nees <= CHI2_6_0999, (str(e), nees)
    assert str(seg.epochs[-1]) == tracked["final_epoch_utc"]
    np.testing.assert_array_equal(seg.states_km[-1], tracked["final_mean_gcrs_km"])
    mix = read_mixture_json(d / "est.mixture.json")
    assert [r["epoch"] for r in mix["epochs"]] == list(seg.epochs)
    for r, x in zip(mix["epochs"], seg.states_km, strict=False):  # the OEM state is the mixture's moment-matched mean
        np.testing.assert_allclose(r["weights"] @ r["means"], x, rtol=1e-12, atol=1e-9)
    text = opm.read_text()
    assert "CCSDS_OPM_VERS" in text and f"EPOCH = {seg.epochs[-1].iso()}" in text and "CX_DOT_X_DOT" in text


def test_oem_parses_with_independent_libraries(loop):
    d, tdm, truth, oem, opm = loop
    oem_lib = pytest.importorskip("oem")
    ours = read_oem(oem)[0]
    theirs = oem_lib.OrbitEphemerisMessage.open(str(oem))
    states = [s for seg in theirs for s in seg.states]
    assert len(states) == len(ours.epochs)
    for s, x in zip(states, ours.states_km, strict=False):
        np.testing.assert_array_equal(np.concatenate([s.position, s.velocity]), x)
    covs = [c for seg in theirs for c in seg.covariances]
    assert len(covs) == len(ours.epochs)
    for c, e in zip(covs, ours.epochs, strict=False):
        np.testing.assert_array_equal(np.asarray(c.matrix, dtype=float), ours.covs[e])
    ndm = pytest.importorskip("ccsds_ndm.ndm_io")
    seg = ndm.NdmIo().from_path(str(oem)).body.segment[0]
    assert (seg.metadata.center_name, seg.metadata.time_system) == ("EARTH", "UTC")
    names = ("x", "y", "z", "x_dot", "y_dot", "z_dot")
    got = np.array([[getattr(sv, n).value for n in names] for sv in seg.data.state_vector])
    np.testing.assert_array_equal(got, ours.states_km)
    assert len(seg.data.covariance_matrix) == len(ours.epochs)
    assert [c.cz_dot_x.value for c in seg.data.covariance_matrix] == [ours.covs[e][5, 0] for e in ours.epochs]


def _session_history(ms, site):
    filt = Filter(FilterConfig(method="hpgm", n_particles=PARTICLES),
                  AzElModel(site, FrameModel(), sigma_rad=float(ms[0].sigma_rad[0])))
    session = TrackingSession(filt, run_streams(SEED)["filter"])
    session.run(ms)
    session.close()
    return session.history


def test_track_equals_an_in_process_session(loop, tracked):
    """The command's estimate = a hand-built TrackingSession (not through the command) on the same
    observations: bit for bit with the angles the file holds; with the scenario's own angles (one
    of them 1 ulp away through the degrees text, math.radians reaching ~9 floats in 10) to < 1e-8
    sigma. Epochs: the file's 1 ns epochs, t_s from the frame epoch."""
    d, tdm, truth, oem, opm = loop
    sc = build_scenario("nrho", seed=2)
    e0 = UtcEpoch.from_datetime(AUTHORS_EPOCH_UTC)
    read_back = read_observations(tdm).observations
    scenario_ms, file_ms = [], []
    for m, o in zip(sc.observations[:N_OBS], read_back, strict=False):
        t = Observation.from_measurement(m, e0, site=sc.site).epoch_utc.seconds_since(e0)
        assert t == o.epoch_utc.seconds_since(e0)
        scenario_ms.append(AnglesMeasurement(t, m.z, m.sigma_rad, "azel", sc.site))
        file_ms.append(AnglesMeasurement(t, o.z_rad, o.sigma_rad, "azel", sc.site))
    (seg,) = read_oem(oem)
    exact = _session_history(file_ms, sc.site)
    assert len(exact) == len(seg.epochs) == N_OBS
    for rec, x, e in zip(exact, seg.states_km, seg.epochs, strict=False):
        np.testing.assert_array_equal(rec.mean, x)
        np.testing.assert_array_equal(rec.cov, seg.covs[e])
    for rec, x, e in zip(_session_history(scenario_ms, sc.site), seg.states_km, seg.epochs, strict=False):
        sig = np.sqrt(np.diag(seg.covs[e]))
        assert np.max(np.abs(rec.mean - x) / sig) < 1e-8
        np.testing.assert_allclose(rec.cov, seg.covs[e], rtol=1e-8, atol=0)


def _run(args, capsys):
    code = cli.main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_malformed_file_exits_2_with_line(tmp_path, capsys):
    bad = tmp_path / "bad.tdm"
    bad.write_text("CCSDS_TDM_VERS = 2.0\nCREATION_DATE = 2024-05-03T00:00:00\nORIGINATOR = X\n\nDATA_START\n")
    code, out, err = _run(["track", str(bad), "--frames", "paper", "--oem", str(tmp_path / "o.oem"), "--json"], capsys)
    assert code == 2 and f"{bad}:5:" in err and not (tmp_path / "o.oem").exists()


def test_nothing_usable_exits_1(tmp_path, capsys):
    f = tmp_path / "unknown_station.tdm"
    f.write_text("\n".join([
        "CCSDS_TDM_VERS = 2.0", "CREATION_DATE = 2024-05-03T00:00:00", "ORIGINATOR = X", "", "META_START",
        "TIME_SYSTEM = UTC", "PARTICIPANT_1 = NOWHERE", "PARTICIPANT_2 = OBJ", "MODE = SEQUENTIAL", "PATH = 2,1",
        "ANGLE_TYPE = AZEL", "META_STOP", "DATA_START", "ANGLE_1 = 2024-05-03T10:00:00 100.0",
        "ANGLE_2 = 2024-05-03T10:00:00 10.0", "DATA_STOP", ""]))
    code, out, err = _run(["track", str(f), "--frames", "paper", "--oem", str(tmp_path / "o.oem"), "--json"], capsys)
    assert code == 1
    doc = json.loads(out.strip().splitlines()[-1])
    assert doc["n_used"] == 0 and doc["n_observations"] == 1 and sum(doc["n_rejected"].values()) == 1
    assert doc["final_mean_gcrs_km"] is None and doc["consistent_with"] is None
    assert not (tmp_path / "o.oem").exists()


def test_half_good_file_and_site_table(loop, tmp_path, capsys):
    """Station known only from --sites (no COMMENT SITE); one elevation out of range: counted, the rest used."""
    d, tdm, truth, oem, opm = loop
    lines = [ln for ln in tdm.read_text().splitlines() if not ln.startswith("COMMENT SITE")]
    i = next(k for k, ln in enumerate(lines) if ln.startswith("ANGLE_1"))
    assert lines[i + 3].startswith("ANGLE_2")
    lines[i + 3] = " ".join(lines[i + 3].split()[:3] + ["95.0"])  # 2nd observation: elevation 95 deg
    f = tmp_path / "half.tdm"
    f.write_text("\n".join(lines) + "\n")
    sites = tmp_path / "sites.yaml"
    sites.write_text("COLLEGE_STATION: {lat_deg: 30.618963, lon_deg: -96.339214, h_m: 103.8}\n")
    code, out, err = _run(["track", str(f), "--sites", str(sites), "--frames", "paper", "--particles", "500",
                           "--oem", str(tmp_path / "o.oem"), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out.strip().splitlines()[-1])
    assert doc["n_observations"] == N_OBS and sum(doc["n_rejected"].values()) == 1
    assert doc["n_used"] == N_OBS - 1
    code, out, err = _run(["track", str(f), "--frames", "paper", "--oem", str(tmp_path / "o2.oem"), "--json"], capsys)
    assert code == 1  # without the site table the station is unknown: nothing usable


def test_radec_with_paper_frames_is_refused(tmp_path, capsys):
    example = pathlib.Path(__file__).resolve().parents[1] / "examples" / "nrho_radec.tdm"
    code, out, err = _run(["track", str(example), "--frames", "paper", "--oem", str(tmp_path / "o.oem")],
                          capsys)
    assert code == 2 and "frames iers" in err
