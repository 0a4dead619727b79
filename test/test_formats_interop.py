"""Interoperability of the data formats with independent libraries.

* What we write (TDM, OEM, OPM) is parsed by ``ccsds-ndm`` (CCSDS NDM/XML schema bindings) and the
  OEM also by ``oem``; the values they read equal what we printed (to the printed 17 significant
  digits, i.e. the very floats).
* What those libraries write (``ccsds-ndm``'s KVN and XML renderings of a TDM and an OEM, ``oem``'s
  KVN rendering of an OEM) is read by ours to the same values.

Both libraries are test-only dependencies (requirements.txt); the test skips without them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.formats import parse_epoch, read_observations
from hpgm_ros.formats.odm import read_mixture_json, read_oem, write_mixture_json, write_oem, write_opm
from hpgm_ros.formats.records import Observation
from hpgm_ros.formats.tdm import read_tdm_text, write_tdm

T0 = parse_epoch("2024-05-03T02:41:15.123456789")


def _observations():
    rng = np.random.default_rng(7)
    out = []
    for i in range(8):
        kind = "azel" if i % 2 else "radec"
        out.append(Observation(epoch_utc=T0.plus_seconds(1200.0 * i), kind=kind,
                               z_rad=(rng.uniform(0, 2 * math.pi), rng.uniform(-1.4, 1.4)),
                               sigma_rad=(1.5 * ARCSEC_RAD, 1.5 * ARCSEC_RAD),
                               site=Site(30.618963, -96.339214, 103.8), station="COLLEGE_STATION",
                               frame="TOPOCENTRIC" if kind == "azel" else "EME2000"))
    return out


def _states(m=4):
    rng = np.random.default_rng(3)
    eps = [T0.plus_seconds(3600.0 * i) for i in range(m)]
    x = rng.normal(size=(m, 6)) * [4e5, 4e5, 1e5, 1.0, 1.0, 0.5]
    a = rng.normal(size=(m, 6, 6)) * np.array([10.0] * 3 + [1e-4] * 3)[None, :, None]
    return eps, x, a @ a.transpose(0, 2, 1)


@pytest.fixture(scope="module")
def ndm():
    mod = pytest.importorskip("ccsds_ndm.ndm_io")
    return mod


def test_our_tdm_parses_with_ccsds_ndm_and_its_renderings_read_back(ndm):
    obs = _observations()
    text = write_tdm(obs, object_name="NRHO")
    tdm = ndm.NdmIo().from_string(text)
    segs = tdm.body.segment
    assert len(segs) == 8  # kind alternates: one segment each
    printed = [float(line.split()[-1]) for line in text.splitlines() if line.startswith(("ANGLE_1 ", "ANGLE_2 "))]
    theirs = []
    for seg, o in zip(segs, obs, strict=False):
        assert seg.metadata.participant_1 == "COLLEGE_STATION"
        assert seg.metadata.angle_type.value == o.kind.upper()
        a1, a2 = (ob for ob in seg.data.observation)
        theirs += [a1.angle_1.value, a2.angle_2.value]
        assert parse_epoch(a1.epoch) == o.epoch_utc
        assert np.allclose([a1.angle_1.value, a2.angle_2.value], np.degrees(o.z_rad), rtol=5e-16, atol=0.0)
    assert theirs == printed  # the printed values themselves
    ours = read_tdm_text(text).observations
    for fmt in (ndm.NDMFileFormats.KVN, ndm.NDMFileFormats.XML):
        theirs = read_tdm_text(ndm.NdmIo().to_string(tdm, fmt)).observations
        assert [o.epoch_utc for o in theirs] == [o.epoch_utc for o in ours]
        for a, b in zip(ours, theirs, strict=False):
            assert a.kind == b.kind and a.frame == b.frame and a.site == b.site
            assert np.array_equal(a.z_rad, b.z_rad) and np.array_equal(a.sigma_rad, b.sigma_rad)


def test_our_oem_parses_with_ccsds_ndm_and_oem(tmp_path, ndm):
    oem = pytest.importorskip("oem")
    eps, x, P = _states()
    path = tmp_path / "est.oem"
    write_oem(eps, x, [P[0], None, P[2], P[3]], path, object_name="NRHO", object_id="2026-001A", ref_frame="EME2000")
    doc = ndm.NdmIo().from_path(str(path))
    seg = doc.body.segment[0]
    assert (seg.metadata.center_name, seg.metadata.ref_frame, seg.metadata.time_system) == ("EARTH", "EME2000", "UTC")
    names = ("x", "y", "z", "x_dot", "y_dot", "z_dot")
    got = np.array([[getattr(sv, n).value for n in names] for sv in seg.data.state_vector])
    assert np.array_equal(got, x)
    assert [parse_epoch(c.epoch) for c in seg.data.covariance_matrix] == [eps[0], eps[2], eps[3]]
    c = seg.data.covariance_matrix[1]
    assert (c.cx_x.value, c.cz_dot_x.value, c.cz_dot_z_dot.value) == (P[2][0, 0], P[2][5, 0], P[2][5, 5])
    e = oem.OrbitEphemerisMessage.open(str(path))
    (s,) = list(e.segments)
    states = list(s.states)
    assert np.array_equal(np.array([np.r_[st.position, st.velocity] for st in states]), x)
    covs = list(s.covariances)
    assert len(covs) == 3 and np.array_equal(covs[1].matrix, 0.5 * (P[2] + P[2].T))
    # ... and what `oem` writes (15 significant digits, epochs to 1 us), ours reads back to that precision.
    back = tmp_path / "oem_lib.oem"
    e.save_as(str(back), file_format="kvn")
    (mine,) = read_oem(back)
    assert np.allclose(mine.states_km, x, rtol=5e-15, atol=0.0)
    assert len(mine.covs) == 3 and np.allclose(mine.covs[mine.epochs[2]], covs[1].matrix, rtol=5e-15, atol=0.0)
    assert [abs(a.tai_ns - b.tai_ns) < 1000 for a, b in zip(mine.epochs, eps, strict=False)] == [True] * 4  # oem keeps 1 us


def test_ccsds_ndm_renderings_of_our_oem_read_back(tmp_path, ndm):
    eps, x, P = _states()
    text = write_oem(eps, x, P, object_name="NRHO")
    doc = ndm.NdmIo().from_string(text)
    kvn = ndm.NdmIo().to_string(doc, ndm.NDMFileFormats.KVN)
    (seg,) = read_oem(text=kvn)
    assert seg.epochs == tuple(eps) and np.array_equal(seg.states_km, x)
    for e, p in zip(eps, P, strict=False):
        assert np.array_equal(seg.covs[e], 0.5 * (p + p.T))


def test_our_opm_parses_with_ccsds_ndm(ndm):
    eps, x, P = _states(1)
    text = write_opm(eps[0], x[0], P[0], object_name="NRHO", object_id="2026-001A")
    opm = ndm.NdmIo().from_string(text)
    d = opm.body.segment.data
    assert parse_epoch(d.state_vector.epoch) == eps[0]
    assert [d.state_vector.x.value, d.state_vector.z_dot.value] == [x[0, 0], x[0, 5]]
    cm = d.covariance_matrix
    assert (cm.cy_x.value, cm.cy_dot_x_dot.value, cm.cz_dot_z.value) == (P[0][1, 0], P[0][4, 3], P[0][5, 2])


def test_the_mixture_json_round_trips_exactly(tmp_path):
    eps, x, P = _states(2)
    mixes = [GaussianMixture(np.array([0.25, 0.75]), np.stack([x[i], x[i] + 1.0]), np.stack([P[i], 2.0 * P[i]]))
             for i in range(2)]
    path = tmp_path / "est.mixture.json"
    write_mixture_json(eps, mixes, path, object_name="NRHO")
    doc = read_mixture_json(path)
    for r, m, e in zip(doc["epochs"], mixes, eps, strict=False):
        assert r["epoch"] == e
        assert np.array_equal(r["weights"], m.weights) and np.array_equal(r["means"], m.means)
        assert np.array_equal(r["covs"], m.covs)
    # The OEM beside it carries the moment-matched Gaussian of the same mixture.
    mean, cov = mixes[0].moment_match()
    (seg,) = read_oem(text=write_oem(eps[:1], mean[None], cov[None]))
    assert np.array_equal(seg.states_km[0], mean) and np.allclose(seg.covs[eps[0]], cov, rtol=1e-15, atol=0.0)


def test_example_files_read(tmp_path):
    import pathlib

    ex = pathlib.Path(__file__).resolve().parents[1] / "examples"
    sites = ex / "sites.json"
    r = read_observations(ex / "nrho_radec.tdm", sites=sites)
    assert r.n_rejected == 0 and len(r.observations) >= 4 and {o.kind for o in r.observations} == {"radec"}
    a = read_observations(ex / "nrho.ades.psv", sites=sites)
    assert a.n_rejected == 0 and len(a.observations) >= 4 and all(o.sigma_from_file for o in a.observations)


def test_an_appended_oem_is_one_valid_oem_per_update(tmp_path, ndm):
    from hpgm_ros.formats.odm import OemAppender

    eps, x, P = _states(3)
    path = tmp_path / "live.oem"
    app = OemAppender(path, object_name="NRHO")
    for e, s, c in zip(eps, x, [P[0], None, P[2]], strict=False):
        app.append(e, s, c)
    with pytest.raises(ValueError):
        app.append(eps[1], x[1], P[1])  # epochs must increase
    OemAppender(path, object_name="NRHO", last_epoch=eps[-1]).append(eps[-1].plus_seconds(60.0), x[0])  # resumed
    segs = read_oem(path)
    assert [s.epochs[0] for s in segs] == [*eps, eps[-1].plus_seconds(60.0)]
    assert np.array_equal(np.vstack([s.states_km for s in segs]), np.vstack([x, x[:1]]))
    assert [len(s.covs) for s in segs] == [1, 0, 1, 0]
    doc = ndm.NdmIo().from_path(str(path))
    assert len(doc.body.segment) == 4 and doc.body.segment[2].data.covariance_matrix[0].cx_x.value == P[2][0, 0]
