"""Data formats: exact UTC epochs, site tables, TDM and ADES readers, TDM writer.

Independent checks: ERFA's own float time-scale chain for the TAI/TT -> UTC conversion, the
project's geodetic -> ECEF conversion for the MPC parallax constants, and the angles of the CCSDS
blue book's own TDM examples (503.0-B-2 Cor. 1, Annex E).
"""
from __future__ import annotations

import json
import math
from datetime import datetime, timezone

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.frames import Site, geodetic_to_ecef_km
from hpgm_ros.formats import MPC_SITES, FormatError, UtcEpoch, load_sites, merge, parse_epoch, read_observations
from hpgm_ros.formats.ades import read_ades_text
from hpgm_ros.formats.sites import MPC_PARALLAX
from hpgm_ros.formats.tdm import read_tdm_text, write_tdm

erfa = pytest.importorskip("erfa")

# ------------------------------------------------------------------------------------------ UTC
def test_a_leap_second_is_an_instant_and_is_counted():
    leap = parse_epoch("2016-12-31T23:59:60.5")
    after = parse_epoch("2017-01-01T00:00:00")
    before = parse_epoch("2016-12-31T23:59:59")
    assert before < leap < after
    assert after.seconds_since(before) == 2.0  # 23:59:59 -> 23:59:60 -> 00:00:00
    assert leap.calendar()[5] == 60 and leap.iso(1) == "2016-12-31T23:59:60.5"
    assert UtcEpoch.from_tai_ns(leap.tai_ns) == leap
    with pytest.raises(ValueError):
        parse_epoch("2015-12-31T23:59:60")  # no leap second that day
    with pytest.raises(ValueError):
        leap.to_datetime()


@pytest.mark.parametrize("text", ["2016-12-31T23:59:45.123456789", "2017-01-01T00:00:36.75", "2024-05-03T02:41:15",
                                  "1999-01-01T00:00:31.999999999", "2012-07-01T00:00:34.5"])
@pytest.mark.parametrize("scale", ["TAI", "TT"])
def test_tai_and_tt_to_utc_agree_with_erfa(text, scale):
    ours = parse_epoch(text, scale)
    y, mo, d = (int(v) for v in text[:10].split("-"))
    h, mi, s = text[11:].split(":")
    j1, j2 = erfa.dtf2d(scale, y, mo, d, int(h), int(mi), float(s))
    if scale == "TT":
        j1, j2 = erfa.tttai(j1, j2)
    u1, u2 = erfa.taiutc(j1, j2)
    iy, im, idd, ihmsf = erfa.d2dtf("UTC", 9, u1, u2)
    ref = UtcEpoch.from_calendar(int(iy), int(im), int(idd), int(ihmsf["h"]), int(ihmsf["m"]), int(ihmsf["s"]),
                                int(ihmsf["f"]))
    assert abs(ours.tai_ns - ref.tai_ns) <= 1  # ERFA goes through float JDs: 1 ns rounding


def test_epoch_forms_and_exactness():
    e = parse_epoch("2024-124T02:41:15.2500000004Z")  # day of year, 10 digits: rounded to 1 ns
    assert e == UtcEpoch.from_calendar(2024, 5, 3, 2, 41, 15, 250000000)
    assert parse_epoch("2024-05-03T02:41:33", "GPS") == parse_epoch("2024-05-03T02:41:15")
    assert parse_epoch(e.iso()) == e and str(e) == "2024-05-03T02:41:15.250000000Z"
    dt = datetime(2024, 5, 3, 2, 41, 15, 250000, tzinfo=timezone.utc)
    assert UtcEpoch.from_datetime(dt) == e and e.to_datetime() == dt
    assert UtcEpoch.from_unix_ns(int(dt.timestamp()) * 10**9 + 250000000) == e
    j1, j2 = e.jd_utc()
    assert (j1, j2) == tuple(float(v) for v in erfa.dtf2d("UTC", 2024, 5, 3, 2, 41, 15.25))
    for bad in ["2024-02-30T00:00:00", "2024-05-03 02:41:15", "2024-05-03T24:00:00", "1969-07-20T20:17:00",
                "2024-367T00:00:00", "2024-05-03T02:41:15.", ""]:
        with pytest.raises(ValueError):
            parse_epoch(bad)


# ------------------------------------------------------------------------------------------ sites
def test_mpc_sites_reproduce_the_mpc_parallax_constants():
    a = EARTH_MOON.earth_radius_km
    for code, (lon, rc, rs, _) in MPC_PARALLAX.items():
        s = MPC_SITES[code]
        x, y, z = geodetic_to_ecef_km(s.lat_deg, s.lon_deg, s.h_m)
        assert math.hypot(x, y) / a == pytest.approx(rc, abs=1e-12) and z / a == pytest.approx(rs, abs=1e-12)
        assert math.degrees(math.atan2(y, x)) % 360.0 == pytest.approx(lon, abs=1e-9)
    # An independent conversion of the same MPC constants (Pan-STARRS 1): 20.707233557 N, 3067.694 m.
    assert MPC_SITES["F51"].lat_deg == pytest.approx(20.707233557, abs=1e-8)
    assert MPC_SITES["F51"].h_m == pytest.approx(3067.694, abs=2e-3)


def test_site_tables_json_and_yaml(tmp_path):
    j = tmp_path / "sites.json"
    j.write_text(json.dumps({"TFRM": {"lat_deg": 41.5, "lon_deg": 0.73, "h_m": 791.0}, "F51": {"lat_deg": 1, "lon_deg": 2}}))
    y = tmp_path / "sites.yaml"
    y.write_text("TFRM:\n  lat_deg: 41.5\n  lon_deg: 0.73\n  h_m: 791.0\n")
    assert load_sites(j)["TFRM"] == load_sites(y)["TFRM"] == Site(41.5, 0.73, 791.0)
    bad = tmp_path / "bad.json"
    for content in ['{"X": {"lat_deg": 91, "lon_deg": 0}}', '{"X": {"lat": 1}}', "[1, 2]", "{",
                    '{"X": {"lat_deg": 1, "lon_deg": 2, "height": 3}}']:
        bad.write_text(content)
        with pytest.raises(ValueError):
            load_sites(bad)


# ------------------------------------------------------------------------------------------ TDM
# CCSDS 503.0-B-2 Cor. 1, Annex E, Figure E-16 (ground-based optical; first records as printed).
BLUE_BOOK_E16 = """CCSDS_TDM_VERS = 2.0
CREATION_DATE = 2012-10-30T20:00:00
ORIGINATOR = ESA
META_START
TIME_SYSTEM = UTC
START_TIME = 2012-10-29T17:46:39.02
STOP_TIME = 2012-10-29T17:50:53.02
PARTICIPANT_1 = TFRM
PARTICIPANT_2 = TRACK_NUMBER_001
MODE = SEQUENTIAL
PATH = 2,1
ANGLE_TYPE = RADEC
REFERENCE_FRAME = EME2000
META_STOP
DATA_START
ANGLE_1 = 2012-10-29T17:46:39.02 332.2298750
ANGLE_2 = 2012-10-29T17:46:39.02 -16.3028389
MAG = 2012-10-29T17:46:39.02 12.1
DATA_STOP
"""
# CCSDS 503.0-B-2 Cor. 1, Annex E, Figure E-22 (optical with TRACK_ID and corrections applied).
BLUE_BOOK_E22 = """CCSDS_TDM_VERS = 2.0
CREATION_DATE = 2019-10-21T22:17:21
ORIGINATOR = GSOC
META_START
TRACK_ID = S_191021_18593902_3
TIME_SYSTEM = UTC
START_TIME = 2019-10-21T18:59:38.869008
STOP_TIME = 2019-10-21T19:00:39.023021
PARTICIPANT_1 = SMARTNET-01-A-SUTH
PARTICIPANT_2 = UNKNOWN
MODE = SEQUENTIAL
PATH = 2,1
ANGLE_TYPE = RADEC
REFERENCE_FRAME = EME2000
CORRECTION_RECEIVE = -0.145
CORRECTION_ABERRATION_YEARLY = 0.0056932
CORRECTIONS_APPLIED = YES
META_STOP
DATA_START
ANGLE_1 = 2019-10-21T18:59:38.869008 333.64830529
ANGLE_2 = 2019-10-21T18:59:38.869008 5.23646136
MAG = 2019-10-21T18:59:38.869008 10.66
ANGLE_1 = 2019-10-21T19:00:24.405696 333.83841725
ANGLE_2 = 2019-10-21T19:00:24.405696 5.23617947
MAG = 2019-10-21T19:00:24.405696 10.77
ANGLE_1 = 2019-10-21T19:00:39.023021 333.89958508
ANGLE_2 = 2019-10-21T19:00:39.023021 5.23604417
MAG = 2019-10-21T19:00:39.023021 10.80
DATA_STOP
"""
#: Station positions are not in a TDM: the user's table (here approximate, for the test only).
BOOK_SITES = {"TFRM": {"lat_deg": 41.4967, "lon_deg": 0.7294, "h_m": 791.0},
              "SMARTNET-01-A-SUTH": {"lat_deg": -32.38, "lon_deg": 20.81, "h_m": 1800.0}}


def test_blue_book_optical_examples_read():
    r = read_tdm_text(BLUE_BOOK_E16, sites=BOOK_SITES, sigma_rad=2.0 * ARCSEC_RAD)
    (o,) = r.observations
    assert o.kind == "radec" and o.frame == "EME2000" and o.station == "TFRM" and o.object_id == "TRACK_NUMBER_001"
    assert o.epoch_utc == UtcEpoch.from_calendar(2012, 10, 29, 17, 46, 39, 20_000_000)
    assert np.array_equal(o.z_rad, [math.radians(332.2298750), math.radians(-16.3028389)])
    assert np.array_equal(o.sigma_rad, [2.0 * ARCSEC_RAD] * 2) and not o.sigma_from_file
    assert o.line == 16 and r.ignored == {"MAG": 1} and r.n_rejected == 0
    r = read_tdm_text(BLUE_BOOK_E22, sites=BOOK_SITES)
    assert [o.z_rad[1] for o in r.observations] == [math.radians(v) for v in (5.23646136, 5.23617947, 5.23604417)]
    assert r.observations[2].epoch_utc.ns % 10**9 == 23_021_000 and r.ignored == {"MAG": 3}
    with pytest.raises(FormatError, match="unknown_station"):
        read_tdm_text(BLUE_BOOK_E16)  # no site table, no COMMENT SITE: refused, with the line


def _tdm(meta: str, data: str) -> str:
    return (f"CCSDS_TDM_VERS = 2.0\nCREATION_DATE = 2024-05-03T00:00:00\nORIGINATOR = TEST\n"
            f"META_START\n{meta}META_STOP\nDATA_START\n{data}DATA_STOP\n")


AZEL_META = "TIME_SYSTEM = TT\nPARTICIPANT_1 = G96\nPARTICIPANT_2 = OBJ\nANGLE_TYPE = AZEL\nCORRECTION_ANGLE_1 = 0.5\n"


def test_tdm_time_systems_corrections_and_segments():
    t0 = parse_epoch("2024-05-03T02:41:15")
    seg_tt = _tdm(AZEL_META, "ANGLE_1 = 2024-05-03T02:42:24.184 359.75\nANGLE_2 = 2024-05-03T02:42:24.184 45.0\n")
    seg_tai = ("META_START\nTIME_SYSTEM = TAI\nPARTICIPANT_1 = 568\nANGLE_TYPE = RADEC\nREFERENCE_FRAME = ICRF\n"
               "COMMENT SIGMA angle_1_arcsec=0.5 angle_2_arcsec=0.25\nMETA_STOP\nDATA_START\n"
               "ANGLE_2 = 2024-05-03T02:41:53.000 -10.0\nANGLE_1 = 2024-05-03T02:41:53.000 10.0\nDATA_STOP\n")
    r = read_tdm_text(seg_tt + seg_tai)
    a, b = r.observations
    assert a.epoch_utc == t0 and b.epoch_utc == t0.plus_seconds(1.0)
    assert a.kind == "azel" and a.z_rad[0] == pytest.approx(math.radians(0.25), abs=1e-15)  # 359.75 + 0.5 wraps
    assert a.site == MPC_SITES["G96"] and b.site == MPC_SITES["568"] and b.frame == "ICRF"
    assert np.allclose(b.sigma_rad, [0.5 * ARCSEC_RAD, 0.25 * ARCSEC_RAD], rtol=1e-15) and b.sigma_from_file
    ms = r.measurements(t0)
    assert [m.t_s for m in ms] == [0.0, 1.0] and [m.kind for m in ms] == ["azel", "radec"]
    assert ms[1].site == b.site and np.array_equal(ms[1].z, b.z_rad)


TDM_XML_NS = """<?xml version="1.0" encoding="UTF-8"?>
<ndm:tdm xmlns:ndm="urn:ccsds:recommendation:navigation:schema:ndmxml" id="CCSDS_TDM_VERS" version="2.0">
 <header><CREATION_DATE>2024-05-03T00:00:00</CREATION_DATE><ORIGINATOR>TEST</ORIGINATOR></header>
 <body><segment>
  <metadata><TIME_SYSTEM>TT</TIME_SYSTEM><PARTICIPANT_1>G96</PARTICIPANT_1><PARTICIPANT_2>OBJ</PARTICIPANT_2>
   <ANGLE_TYPE>AZEL</ANGLE_TYPE><CORRECTION_ANGLE_1>0.5</CORRECTION_ANGLE_1></metadata>
  <data>
   <observation><EPOCH>2024-05-03T02:42:24.184</EPOCH><ANGLE_1>10.5</ANGLE_1></observation>
   <observation><EPOCH>2024-05-03T02:42:24.184</EPOCH><ANGLE_2>45.0</ANGLE_2></observation>
  </data></segment></body></ndm:tdm>"""


def test_tdm_xml_reads_like_kvn():
    kvn = _tdm(AZEL_META, "ANGLE_1 = 2024-05-03T02:42:24.184 10.5\nANGLE_2 = 2024-05-03T02:42:24.184 45.0\n")
    a, b = read_tdm_text(kvn).observations[0], read_tdm_text(TDM_XML_NS).observations[0]
    assert a.epoch_utc == b.epoch_utc and np.array_equal(a.z_rad, b.z_rad) and a.site == b.site
    assert b.line == 8  # the line of <ANGLE_1>
    with pytest.raises(FormatError, match="DOCTYPE"):
        read_tdm_text('<?xml version="1.0"?><!DOCTYPE tdm [<!ENTITY a "aaaa">]><tdm>&a;</tdm>')


def test_tdm_half_good_file_gives_the_good_half_and_counts_the_rest():
    data = ("ANGLE_1 = 2024-05-03T02:42:24.184 10.5\nANGLE_2 = 2024-05-03T02:42:24.184 45.0\n"   # good (line 12)
            "ANGLE_1 = 2024-05-03T02:43:24.184 nan\nANGLE_2 = 2024-05-03T02:43:24.184 45.0\n"   # bad_number
            "ANGLE_1 = 2024-13-03T02:44:24.184 10.5\n"                                          # bad_epoch
            "ANGLE_1 = 2024-05-03T02:45:24.184 10.5\n"                                          # unpaired
            "ANGLE_1 = 2024-05-03T02:46:24.184 10.5\nANGLE_2 = 2024-05-03T02:46:24.184 91.0\n"  # out of range
            "RANGE = 2024-05-03T02:46:24.184 1000.0\nFOO = 2024-05-03T02:46:24.184 1\n"         # ignored, unknown
            "ANGLE_1 = 2024-05-03T02:47:24.184\n")                                              # bad_line
    r = read_tdm_text(_tdm(AZEL_META, data))
    assert len(r.observations) == 1 and r.observations[0].line == 12
    assert r.rejected == {"bad_number": 1, "bad_epoch": 1, "unpaired_angle": 1, "angle_out_of_range": 1,
                          "unknown_keyword": 1, "bad_line": 1}
    assert {p.reason: p.line for p in r.problems} == {"bad_number": 14, "bad_epoch": 16, "unpaired_angle": 17,
                                                      "angle_out_of_range": 19, "unknown_keyword": 21, "bad_line": 22}
    assert r.ignored == {"RANGE": 1} and r.summary()["n_observations"] == 7
    with pytest.raises(FormatError) as exc:
        read_tdm_text(_tdm(AZEL_META, data), strict=True)
    assert exc.value.line == 14 and exc.value.reason == "bad_number"


def test_tdm_segment_with_unusable_metadata_refuses_its_observations():
    good = _tdm(AZEL_META, "ANGLE_1 = 2024-05-03T02:42:24.184 10.5\nANGLE_2 = 2024-05-03T02:42:24.184 45.0\n")
    for meta, reason in [("TIME_SYSTEM = TDB\nPARTICIPANT_1 = G96\nANGLE_TYPE = AZEL\n", "unsupported_time_system"),
                         ("TIME_SYSTEM = UTC\nPARTICIPANT_1 = G96\nANGLE_TYPE = XSYE\n", "unsupported_angle_type"),
                         ("TIME_SYSTEM = UTC\nPARTICIPANT_1 = G96\nANGLE_TYPE = RADEC\nREFERENCE_FRAME = TOD\n",
                          "unsupported_frame"),
                         ("TIME_SYSTEM = UTC\nPARTICIPANT_1 = G96\nANGLE_TYPE = RADEC\n", "missing_keyword"),
                         ("TIME_SYSTEM = UTC\nPARTICIPANT_1 = NOWHERE\nANGLE_TYPE = AZEL\n", "unknown_station"),
                         ("TIME_SYSTEM = UTC\nPARTICIPANT_1 = G96\nANGLE_TYPE = AZEL\nWHAT = 1\n", "unknown_keyword")]:
        bad = ("META_START\n" + meta + "META_STOP\nDATA_START\nANGLE_1 = 2024-05-03T02:42:24 1.0\n"
               "ANGLE_2 = 2024-05-03T02:42:24 2.0\nANGLE_1 = 2024-05-03T02:43:24 1.0\nANGLE_2 = 2024-05-03T02:43:24 2.0\n"
               "DATA_STOP\n")
        r = read_tdm_text(good + bad)
        assert len(r.observations) == 1 and r.rejected == {reason: 2}, (reason, r.rejected)
        with pytest.raises(FormatError, match=reason):
            read_tdm_text(good.split("META_START")[0] + bad)  # nothing usable: the file is refused


@pytest.mark.parametrize("text, line, reason", [
    ("", None, "not_tdm"),
    ("CCSDS_OEM_VERS = 2.0\n", 1, "not_tdm"),
    ("CCSDS_TDM_VERS = 2.0\nMETA_STOP\n", 2, "structure"),
    ("CCSDS_TDM_VERS = 2.0\nFOO = 1\n", 2, "bad_header"),
    ("CCSDS_TDM_VERS = 2.0\nMETA_START\nTIME_SYSTEM = UTC\n", None, "structure"),
    ("CCSDS_TDM_VERS = 2.0\nMETA_START\nMETA_STOP\nANGLE_1 = 2024-05-03T00:00:00 1\n", 4, "structure"),
    ("CCSDS_TDM_VERS = 2.0\n", None, "no_observations"),
    ("<tdm><body><segment><metadata/></segment></body></tdm>", 1, "structure"),
    ("<tdm><body>", 1, "bad_xml"),
])
def test_tdm_malformed_files_are_refused_with_line_and_reason(text, line, reason):
    with pytest.raises(FormatError) as exc:
        read_tdm_text(text)
    assert exc.value.reason == reason and exc.value.line == line
    assert isinstance(exc.value, ValueError)


def test_write_tdm_round_trip_azel_and_radec(tmp_path):
    rng = np.random.default_rng(12)
    t0 = parse_epoch("2024-05-03T02:41:15.123456789")
    from hpgm_ros.formats.records import Observation
    obs = []
    for i in range(6):
        kind = "azel" if i < 3 else "radec"
        obs.append(Observation(epoch_utc=t0.plus_seconds(600.0 * i), kind=kind,
                               z_rad=(rng.uniform(0, 2 * math.pi), rng.uniform(-1.5, 1.5)),
                               sigma_rad=(1.5 * ARCSEC_RAD, 1.25 * ARCSEC_RAD),
                               site=Site(30.618963, -96.339214, 103.8), station="COLLEGE_STATION",
                               frame="TOPOCENTRIC" if kind == "azel" else "GCRF"))
    path = tmp_path / "out.tdm"
    text = write_tdm(obs, path, object_name="NRHO")
    assert text.count("META_START") == 2
    back = read_observations(path)  # no site table needed: COMMENT SITE
    assert [o.epoch_utc for o in back.observations] == [o.epoch_utc for o in obs]
    for a, b in zip(obs, back.observations, strict=False):
        assert a.kind == b.kind and a.frame == b.frame and a.site == b.site
        assert np.allclose(a.z_rad, b.z_rad, rtol=4e-16, atol=4e-16)  # deg <-> rad, to the printed digits
        assert np.allclose(a.sigma_rad, b.sigma_rad, rtol=1e-15) and b.sigma_from_file
    assert merge(back, back)[0:2] == [back.observations[0]] * 2


# ------------------------------------------------------------------------------------------ ADES
ADES_PSV = """# version=2017
# observatory
! mpcCode F51
permID |provID   |mode|stn |obsTime                 |ra          |dec        |rmsRA|rmsDec|rmsCorr|astCat|mag  |band
       |2024 AB1 |CCD |F51 |2024-05-03T10:02:11.250Z|215.1234567 |-60.0000000|0.150|0.120 |0.1    |Gaia2 |17.8 |w
       |2024 AB1 |CCD |F51 |2024-05-03T10:12:11.250Z|215.1334567 |-60.0100000|     |      |       |Gaia2 |17.8 |w
       |2024 AB1 |CCD |XYZ |2024-05-03T10:22:11.250Z|215.1434567 |-60.0200000|0.150|0.120 |       |Gaia2 |17.8 |w
       |2024 AB1 |CCD |F51 |2024-05-03T10:32:11.250Z|415.1434567 |-60.0300000|0.150|0.120 |       |Gaia2 |17.8 |w
       |2024 AB1 |CCD |F51 |2024-05-03T10:42:11.250Z
"""
ADES_XML = """<?xml version="1.0" encoding="UTF-8"?>
<ades version="2017">
  <obsBlock>
    <obsContext><observatory><mpcCode>F51</mpcCode></observatory></obsContext>
    <obsData>
      <optical>
        <provID>2024 AB1</provID><mode>CCD</mode><stn>F51</stn><obsTime>2024-05-03T10:02:11.250Z</obsTime>
        <ra>215.1234567</ra><dec>-60.0000000</dec><rmsRA>0.150</rmsRA><rmsDec>0.120</rmsDec><rmsCorr>0.1</rmsCorr>
      </optical>
    </obsData>
  </obsBlock>
</ades>
"""


def test_ades_psv_and_xml():
    r = read_ades_text(ADES_PSV, sigma_rad=1.0 * ARCSEC_RAD)
    a, b = r.observations
    assert r.rejected == {"unknown_station": 1, "angle_out_of_range": 1, "bad_row": 1}
    assert a.kind == "radec" and a.frame == "ICRF" and a.object_id == "2024 AB1" and a.site == MPC_SITES["F51"]
    # ADES rmsRA is the uncertainty of RA cos(dec): the RA angle's own sigma is rmsRA / cos(dec) = 2 rmsRA here.
    assert a.sigma_rad[0] == pytest.approx(0.30 * ARCSEC_RAD, rel=1e-12)
    assert a.sigma_rad[1] == pytest.approx(0.12 * ARCSEC_RAD, rel=1e-15) and a.sigma_from_file
    assert np.array_equal(b.sigma_rad, [ARCSEC_RAD] * 2) and not b.sigma_from_file
    x = read_ades_text(ADES_XML).observations[0]
    assert x.epoch_utc == a.epoch_utc and np.array_equal(x.z_rad, a.z_rad) and np.array_equal(x.sigma_rad, a.sigma_rad)
    assert x.line == 6
    extra = {"XYZ": {"lat_deg": 10.0, "lon_deg": 20.0, "h_m": 30.0}}
    assert len(read_ades_text(ADES_PSV, sites=extra).observations) == 3  # the user extends the MPC table
    for text, reason in [("permID|ra|dec\n", "not_ades"), ("<notades/>", "not_ades"),
                         ("# version=2017\nobsTime|ra|dec|stn\n2024-05-03T10:02:11Z|1|2|ZZZ\n", "unknown_station")]:
        with pytest.raises(FormatError, match=reason):
            read_ades_text(text)


def test_observations_and_measurements_convert_both_ways():
    from hpgm_ros.formats.records import Observation
    from hpgm_ros.sensors.measurement import AnglesMeasurement

    t0 = datetime(2024, 5, 3, 2, 41, 15, tzinfo=timezone.utc)
    site = Site(30.618963, -96.339214, 103.8)
    ms = [AnglesMeasurement(t_s=29083.59375, z=(-0.5, 0.75), sigma_rad=7e-6, kind="azel", site=site),
          AnglesMeasurement(t_s=31483.59375, z=(1.25, -0.25), sigma_rad=(7e-6, 8e-6), kind="radec", site=site)]
    obs = [Observation.from_measurement(m, t0, station="COLLEGE_STATION") for m in ms]
    assert obs[0].z_rad[0] == -0.5 + 2 * math.pi and obs[1].frame == "GCRF" and obs[0].frame == "TOPOCENTRIC"
    assert obs[0].epoch_utc == parse_epoch("2024-05-03T10:45:58.59375")
    back = read_tdm_text(write_tdm(obs)).measurements(t0)
    assert [m.t_s for m in back] == [m.t_s for m in ms]  # exact: the epochs are exact in the file
    assert np.allclose([m.z for m in back], [o.z_rad for o in obs], rtol=4e-16, atol=0.0)
    assert [m.kind for m in back] == ["azel", "radec"] and back[1].sigma_rad[1] == pytest.approx(8e-6, rel=1e-15)
    assert obs[0] == Observation.from_measurement(ms[0], t0, station="COLLEGE_STATION") and obs[0] != obs[1]


def test_read_observations_dispatches_on_content(tmp_path):
    files = {"a.tdm": BLUE_BOOK_E16, "b.xml": ADES_XML, "c.psv": ADES_PSV, "f.xml": TDM_XML_NS}
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    assert read_observations(tmp_path / "a.tdm", sites=BOOK_SITES).format == "tdm-kvn"
    assert read_observations(tmp_path / "b.xml").format == "ades-xml"
    assert read_observations(tmp_path / "c.psv").format == "ades-psv"
    assert read_observations(tmp_path / "f.xml").format == "tdm-xml"  # a namespace prefix on <tdm>
    (tmp_path / "d.txt").write_text("hello\nworld\n")
    with pytest.raises(FormatError, match="unknown_format"):
        read_observations(tmp_path / "d.txt")
    (tmp_path / "e.bin").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(FormatError, match="not_text"):
        read_observations(tmp_path / "e.bin")


# Records of the ADES project's own example (IAU-ADES/ADES-Master, tests/input/obs.xml and its PSV
# rendering by the ADES tools, tests/output/obs.psv): two of the 2022 KW records, fields as printed.
ADES_MASTER_PSV = """# version=2017
# observatory
! mpcCode T12
! name Mauna Kea-UH/Tholen NEO Follow-Up (2.24-m)
provID     |mode|stn |obsTime                |ra          |dec         |rmsRA  |rmsDec |astCat|mag   |rmsMag|band|notes|remarks
2022 KW    | CCD|T12 |2023-06-15T13:44:30.18Z|325.589699  | +0.560433  |0.033  |0.033  | Gaia2|22.458|0.069 |   G|     |S: 0.0018 0.0031 O: 0.0328 0.0328
2015 LQ20  | CCD|T12 |2023-06-15T13:51:56.54Z|325.5843270 | +0.591102  |0.021  |0.041  | Gaia2|21.369|0.039 |   G|K    |From a stack of three 420 sec exposures.
"""
ADES_MASTER_XML = """<?xml version='1.0' encoding='UTF-8'?>
<ades version="2017">
  <obsBlock>
    <obsContext><observatory><mpcCode>T12</mpcCode></observatory></obsContext>
    <obsData>
      <optical><provID>2022 KW</provID><mode>CCD</mode><stn>T12</stn><obsTime>2023-06-15T13:44:30.18Z</obsTime>
        <ra>325.589699</ra><dec>+0.560433</dec><rmsRA>0.033</rmsRA><rmsDec>0.033</rmsDec><astCat>Gaia2</astCat></optical>
      <optical><provID>2015 LQ20</provID><mode>CCD</mode><stn>T12</stn><obsTime>2023-06-15T13:51:56.54Z</obsTime>
        <ra>325.5843270</ra><dec>+0.591102</dec><rmsRA>0.021</rmsRA><rmsDec>0.041</rmsDec><notes>K</notes></optical>
    </obsData>
  </obsBlock>
</ades>
"""


def test_the_ades_projects_own_example_reads_alike_in_psv_and_xml():
    t12 = {"T12": {"lat_deg": 19.8, "lon_deg": -155.47, "h_m": 4200.0}}  # the user's table wins over the code
    psv = read_ades_text(ADES_MASTER_PSV, sites=t12).observations
    xml = read_ades_text(ADES_MASTER_XML, sites=t12).observations
    assert [o.object_id for o in psv] == ["2022 KW", "2015 LQ20"] == [o.object_id for o in xml]
    for a, b in zip(psv, xml, strict=False):
        assert a.epoch_utc == b.epoch_utc and np.array_equal(a.z_rad, b.z_rad) and np.array_equal(a.sigma_rad, b.sigma_rad)
    kw = psv[0]
    assert kw.epoch_utc == parse_epoch("2023-06-15T13:44:30.180") and kw.z_rad[1] == math.radians(0.560433)
    assert kw.sigma_rad[0] == pytest.approx(0.033 * ARCSEC_RAD / math.cos(math.radians(0.560433)), rel=1e-15)
    assert kw.site == Site(19.8, -155.47, 4200.0)
    builtin = read_ades_text(ADES_MASTER_PSV).observations[0].site  # T12 from the packaged MPC list
    assert builtin == MPC_SITES["T12"] and abs(builtin.lat_deg - 19.83) < 0.01 and abs(builtin.h_m - 4200) < 100
    with pytest.raises(FormatError, match="unknown_station"):
        read_ades_text(ADES_MASTER_PSV, obscodes={})  # a replaced (here empty) code list: T12 unknown
    # A declination of exactly 90 deg with an rmsRA (the ADES project's goodradec1 case) is refused, not divided by 0.
    pole = ADES_MASTER_PSV.replace("| +0.560433  |", "| 90         |")
    r = read_ades_text(pole, sites=t12)
    assert r.rejected == {"pole": 1} and len(r.observations) == 1


# CCSDS 502.0-B-3, Annex G, Figure G-13: the OEM example with covariance (records as printed; the
# header and comments abbreviated). Two covariance blocks, one at an epoch without a state.
BLUE_BOOK_G13 = """CCSDS_OEM_VERS = 3.0
CREATION_DATE = 2019-11-04T17:22:31
ORIGINATOR = NASA/JPL
MESSAGE_ID = OEM 201113719185
META_START
OBJECT_NAME           = MARS GLOBAL SURVEYOR
OBJECT_ID             = 1996-062A
CENTER_NAME           = MARS BARYCENTER
REF_FRAME             = EME2000
TIME_SYSTEM           = UTC
START_TIME            = 2019-12-28T21:29:07.267
USEABLE_START_TIME    = 2019-12-28T22:08:02.5
USEABLE_STOP_TIME     = 2019-12-30T01:18:02.5
STOP_TIME             = 2019-12-30T01:28:02.267
INTERPOLATION         = HERMITE
INTERPOLATION_DEGREE = 7
META_STOP


COMMENT This block begins after trajectory correction maneuver TCM-3.

2019-12-28T21:29:07.267 -2432.166 -063.042 1742.754     7.33702 -3.495867 -1.041945
2019-12-28T21:59:02.267 -2445.234 -878.141 1873.073     1.86043 -3.421256 -0.996366
2019-12-28T22:00:02.267 -2458.079 -683.858 2007.684     6.36786 -3.339563 -0.946654
2019-12-30T01:28:02.267 2164.375 1115.811 -688.131     -3.53328 -2.88452 0.88535


COVARIANCE_START
EPOCH = 2019-12-28T21:29:07.267
COV_REF_FRAME = EME2000
 3.3313494e-04
 4.6189273e-04 6.7824216e-04
-3.0700078e-04 -4.2212341e-04 3.2319319e-04
-3.3493650e-07 -4.6860842e-07 2.4849495e-07       4.2960228e-10
-2.2118325e-07 -2.8641868e-07 1.7980986e-07       2.6088992e-10   1.7675147e-10
-3.0413460e-07 -4.9894969e-07 3.5403109e-07       1.8692631e-10   1.0088625e-10   6.2244443e-10

EPOCH = 2019-12-29T21:00:00
COV_REF_FRAME = EME2000
 3.4424505e-04
 4.5078162e-04 6.8935327e-04
-3.0600067e-04 -4.1101230e-04   3.3420420e-04
-3.2382549e-07 -4.5750731e-07   2.3738384e-07     4.3071339e-10
-2.1007214e-07 -2.7530757e-07   1.6870875e-07     2.5077881e-10   1.8786258e-10
-3.0302350e-07 -4.8783858e-07   3.4302008e-07     1.7581520e-10   1.0077514e-10   6.2244443e-10
COVARIANCE_STOP
"""


def test_the_blue_book_oem_example_reads():
    from hpgm_ros.formats.odm import read_oem

    (seg,) = read_oem(text=BLUE_BOOK_G13)
    assert seg.metadata["CENTER_NAME"] == "MARS BARYCENTER" and len(seg.epochs) == 4
    assert np.array_equal(seg.states_km[0], [-2432.166, -63.042, 1742.754, 7.33702, -3.495867, -1.041945])
    assert seg.epochs[0] == parse_epoch("2019-12-28T21:29:07.267")
    c1 = seg.covs[seg.epochs[0]]
    assert c1[0, 0] == 3.3313494e-04 and c1[5, 0] == c1[0, 5] == -3.0413460e-07 and c1[5, 5] == 6.2244443e-10
    late = parse_epoch("2019-12-29T21:00:00")
    assert seg.covs[late][2, 2] == 3.3420420e-04 and seg.cov_frames == {seg.epochs[0]: "EME2000", late: "EME2000"}
    cut = BLUE_BOOK_G13.replace(" 4.6189273e-04 6.7824216e-04\n", " 4.6189273e-04\n")
    with pytest.raises(FormatError) as exc:
        read_oem(text=cut)
    assert exc.value.reason == "bad_oem" and exc.value.line == cut.splitlines().index(" 4.6189273e-04") + 1
