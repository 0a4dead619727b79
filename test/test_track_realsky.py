"""Files-in/files-out acceptance in the real sky: TDMs of the real-sky NRHO pass (AZEL here, RADEC in
test_track_realsky_radec.py, both from ``tdm write``) through ``track --dynamics ephemeris``.

* ``track`` gives the estimate of an in-process :class:`TrackingSession` built by hand from the
  real-sky classes (not through the command's factory) on the same observations: bit for bit with
  the angles the file holds, and (``slow``) to < 1e-6 sigma with the scenario's own angles (the degrees text
  reads back within 1 ulp; the 1e-14 sigma difference this makes at the first update grows to
  2e-8 sigma over the pass, measured).
* The OEM parses with the independent ``oem`` and ``ccsds-ndm`` libraries (the very numbers).
* The truth (the scenario's DE421 ephemeris truth, from ``tdm write --truth-oem``) is inside,
  NEES <= 22.46, at every OEM epoch that carries a covariance.
"""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

pytest.importorskip("hpgm_ros.scenarios.realsky")

from hpgm_ros import cli  # noqa: E402
from hpgm_ros.astro.random import run_streams  # noqa: E402
from hpgm_ros.filters.hpgm import Filter, FilterConfig  # noqa: E402
from hpgm_ros.formats import read_observations  # noqa: E402
from hpgm_ros.formats.odm import read_oem  # noqa: E402
from hpgm_ros.formats.records import Observation  # noqa: E402
from hpgm_ros.formats.utc import UtcEpoch  # noqa: E402
from hpgm_ros.sensors.measurement import AnglesMeasurement  # noqa: E402
from hpgm_ros.tracking.session import TrackingSession  # noqa: E402

EPOCH = "2027-03-01T00:00:00Z"
SCENARIO_SEED = 1
PARTICLES = 1500
SEED = 2
CHI2_6_0999 = 22.46


def _json_of(args) -> dict:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert cli.main(args) == 0
    (line,) = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    return json.loads(line)


def make_run(kind: str, tmp_path_factory):
    d = tmp_path_factory.mktemp(f"realsky_{kind}")
    tdm, truth, oem = d / f"nrho_{kind}.tdm", d / "truth.oem", d / "est.oem"
    assert cli.main(["tdm", "write", "--scenario", "nrho", "--kind", kind, "--frames", "iers", "--epoch", EPOCH,
                     "--dynamics", "ephemeris", "--seed", str(SCENARIO_SEED), "--out", str(tdm),
                     "--truth-oem", str(truth)]) == 0
    doc = _json_of(["track", str(tdm), "--dynamics", "ephemeris", "--particles", str(PARTICLES), "--method", "hpgm",
                    "--seed", str(SEED),
                    "--oem", str(oem), "--truth-oem", str(truth), "--json"])
    return kind, tdm, truth, oem, doc


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The AZEL variant (test_track_realsky_radec.py runs these tests on the RADEC one)."""
    return make_run("azel", tmp_path_factory)


def test_the_file_says_its_angle_pair_and_frame(run):
    kind, tdm, truth, oem, doc = run
    text = tdm.read_text()
    assert f"ANGLE_TYPE = {kind.upper()}" in text
    assert ("REFERENCE_FRAME = GCRF" in text) == (kind == "radec")
    obs = read_observations(tdm).observations
    assert obs and all(o.kind == kind for o in obs)
    assert doc["n_observations"] == len(obs) and doc["models"]["frames"] == "iers"
    assert doc["models"]["dynamics"] == "ephemeris" and doc["models"]["angles"] == kind


def test_truth_inside_at_every_oem_epoch(run):
    kind, tdm, truth, oem, doc = run
    (seg,) = read_oem(oem)
    assert doc["n_used"] == len(seg.epochs) >= 2 and set(seg.covs) == set(seg.epochs)
    assert seg.metadata["REF_FRAME"] == "GCRF" and seg.metadata["CENTER_NAME"] == "EARTH"
    (tseg,) = read_oem(truth)
    for e, x in zip(seg.epochs, seg.states_km, strict=False):
        err = x - tseg.state_at(e)
        nees = float(err @ np.linalg.solve(seg.covs[e], err))
        assert nees <= CHI2_6_0999, (kind, str(e), nees)
    c = doc["consistent_with"]
    assert c["consistent"] and c["n_epochs_nees_le_22.46"] == c["n_epochs_with_truth"] == len(seg.epochs)


def test_oem_parses_with_oem_and_ccsds_ndm(run):
    kind, tdm, truth, oem, doc = run
    ours = read_oem(oem)[0]
    oem_lib = pytest.importorskip("oem")
    theirs = oem_lib.OrbitEphemerisMessage.open(str(oem))
    states = [s for seg in theirs for s in seg.states]
    np.testing.assert_array_equal(np.array([np.r_[s.position, s.velocity] for s in states]), ours.states_km)
    covs = [c for seg in theirs for c in seg.covariances]
    for c, e in zip(covs, ours.epochs, strict=False):
        np.testing.assert_array_equal(np.asarray(c.matrix, dtype=float), ours.covs[e])
    ndm = pytest.importorskip("ccsds_ndm.ndm_io")
    seg = ndm.NdmIo().from_path(str(oem)).body.segment[0]
    assert (seg.metadata.center_name, seg.metadata.ref_frame) == ("EARTH", "GCRF")
    assert [c.cx_x.value for c in seg.data.covariance_matrix] == [ours.covs[e][0, 0] for e in ours.epochs]


def _history(kind, ms, e0_datetime):
    """A session built by hand from the real-sky classes (the factory's choices, written out)."""
    from hpgm_ros.astro.propagation import EphemerisModel
    from hpgm_ros.scenarios.realsky import de421_frame_model, epoch_jd_tdb
    from hpgm_ros.sensors.angles import AstrometricRaDecModel, TopocentricAzElModel

    model = de421_frame_model(e0_datetime)
    cls = TopocentricAzElModel if kind == "azel" else AstrometricRaDecModel
    sensor = cls(ms[0].site, model, sigma_rad=float(ms[0].sigma_rad[0]))
    filt = Filter(FilterConfig(method="hpgm", n_particles=PARTICLES), sensor,
                  dynamics=EphemerisModel(epoch_jd_tdb(e0_datetime)))
    session = TrackingSession(filt, run_streams(SEED)["filter"], epoch_unix_s=e0_datetime.timestamp())
    session.run(ms)
    session.close()
    return session.history


def _measurements(run):
    from hpgm_ros.scenarios.realsky import build_realsky_scenario, parse_epoch_utc

    kind, tdm, truth, oem, doc = run
    read_back = read_observations(tdm).observations
    e0_dt = read_back[0].epoch_utc.to_datetime()  # the command's frame epoch: first epoch floored to 1 us
    e0 = UtcEpoch.from_datetime(e0_dt)
    sc = build_realsky_scenario("nrho", epoch_utc=parse_epoch_utc(EPOCH), seed=SCENARIO_SEED, dynamics="ephemeris",
                                angles=kind)
    s0 = UtcEpoch.from_datetime(sc.model.epoch_utc)
    file_ms, scenario_ms = [], []
    for m, o in zip(sc.observations, read_back, strict=False):
        assert Observation.from_measurement(m, s0, site=sc.site).epoch_utc == o.epoch_utc
        t = o.epoch_utc.seconds_since(e0)
        file_ms.append(AnglesMeasurement(t, o.z_rad, o.sigma_rad, kind, o.site))
        scenario_ms.append(AnglesMeasurement(t, m.z, m.sigma_rad, kind, sc.site))
    return e0_dt, file_ms, scenario_ms


def test_track_equals_an_in_process_session(run):
    kind, tdm, truth, oem, doc = run
    e0_dt, file_ms, _ = _measurements(run)
    (seg,) = read_oem(oem)
    exact = _history(kind, file_ms, e0_dt)
    assert len(exact) == len(seg.epochs)
    for rec, x, e in zip(exact, seg.states_km, seg.epochs, strict=False):
        np.testing.assert_array_equal(rec.mean, x)
        np.testing.assert_array_equal(rec.cov, seg.covs[e])


@pytest.mark.slow
def test_track_is_close_to_a_session_on_the_scenarios_own_angles(run):
    kind, tdm, truth, oem, doc = run
    e0_dt, file_ms, scenario_ms = _measurements(run)
    (seg,) = read_oem(oem)
    same = [bool(np.array_equal(a.z, b.z)) for a, b in zip(scenario_ms, file_ms, strict=False)]
    dev = [float(np.max(np.abs(rec.mean - x) / np.sqrt(np.diag(seg.covs[e]))))
           for rec, x, e in zip(_history(kind, scenario_ms, e0_dt), seg.states_km, seg.epochs, strict=False)]
    assert not all(same) or max(dev) == 0.0
    assert max(dev) < 1e-6, (same, dev)  # measured: azel 2e-8, radec 1e-11 (seed 1 pass, 1500 particles)
