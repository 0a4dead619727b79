"""Property-based fuzzing of the file readers (hypothesis), as test_fuzz.py fuzzes the decoders.

Property: on valid files mutated line by line (lines dropped, doubled, swapped, cut, tokens replaced
by nasty text: NaN, huge exponents, unicode digits, '=' and '|' inside values, control characters),
on XML with broken or hostile markup and on random text, every reader (TDM KVN/XML, ADES PSV/XML,
OEM) either returns a result whose observations are all valid or raises :class:`FormatError`;
nothing else, and each call ends within a time bound.

Deterministic (``derandomize=True``, no example database); ``FUZZ_EXAMPLES`` scales the counts.
"""
from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
pytest.importorskip("erfa")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from hpgm_ros.formats import FormatError  # noqa: E402
from hpgm_ros.formats.ades import read_ades_text  # noqa: E402
from hpgm_ros.formats.odm import read_oem, write_oem  # noqa: E402
from hpgm_ros.formats.tdm import read_tdm_text  # noqa: E402
from hpgm_ros.formats.utc import parse_epoch  # noqa: E402

SCALE = float(os.environ.get("FUZZ_EXAMPLES", "1"))
#: Upper bound on one read of a file of a few kB, s (generous for a loaded 2-core machine).
TIME_BOUND_S = 2.0
TALLY: dict[str, dict[str, int]] = {}


def _fuzz(n: int):
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def _print_tally():
    yield
    for prop, outcomes in sorted(TALLY.items()):
        print(f"\n{prop}: " + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())), end="")
    print()


TDM = """CCSDS_TDM_VERS = 2.0
CREATION_DATE = 2024-05-04T12:00:00
ORIGINATOR = TEST
META_START
COMMENT SIGMA angle_1_arcsec=1.5 angle_2_arcsec=1.5
TIME_SYSTEM = TAI
PARTICIPANT_1 = F51
PARTICIPANT_2 = OBJ
ANGLE_TYPE = RADEC
REFERENCE_FRAME = EME2000
CORRECTION_ANGLE_1 = 0.001
META_STOP
DATA_START
ANGLE_1 = 2024-05-03T10:45:58.593 4.7731194
ANGLE_2 = 2024-05-03T10:45:58.593 -10.3906496
ANGLE_1 = 2024-124T11:25:58.593 5.0647930
ANGLE_2 = 2024-124T11:25:58.593 -10.3994472
RANGE = 2024-124T11:25:58.593 384000.0
DATA_STOP
META_START
COMMENT SITE lat_deg=30.618963 lon_deg=-96.339214 h_m=103.8
TIME_SYSTEM = UTC
PARTICIPANT_1 = COLLEGE_STATION
ANGLE_TYPE = AZEL
META_STOP
DATA_START
ANGLE_1 = 2016-12-31T23:59:60.250 359.9999999
ANGLE_2 = 2016-12-31T23:59:60.250 89.9999
DATA_STOP
"""
ADES = """# version=2017
# observatory
! mpcCode F51
trkSub |mode|stn |obsTime                 |ra         |dec        |rmsRA|rmsDec|rmsCorr
NRHO1  |CCD |F51 |2024-05-03T15:51:15.000Z|  7.2958490|-10.1596349|0.250| 0.200|0.1
NRHO1  |CCD |568 |2024-05-03T16:01:15.000Z|359.9999999|-89.9999999|     | 0.200|
NRHO1  |CCD |F51 |2024-05-03T16:11:15.000Z|  7.4260475|+90.0000000|0.250| 0.200|
"""
ADES_XML = """<?xml version="1.0"?>
<ades version="2017"><obsBlock><obsData>
<optical><trkSub>N1</trkSub><mode>CCD</mode><stn>F51</stn><obsTime>2024-05-03T15:51:15Z</obsTime>
<ra>7.29</ra><dec>-10.15</dec><rmsRA>0.25</rmsRA><rmsDec>0.2</rmsDec></optical>
<optical><stn>G96</stn><obsTime>2024-05-03T16:51:15Z</obsTime><ra>7.39</ra><dec>-10.25</dec></optical>
</obsData></obsBlock></ades>
"""
TDM_XML = """<?xml version="1.0"?>
<tdm id="CCSDS_TDM_VERS" version="2.0"><header><ORIGINATOR>T</ORIGINATOR></header><body><segment>
<metadata><TIME_SYSTEM>TT</TIME_SYSTEM><PARTICIPANT_1>I41</PARTICIPANT_1><ANGLE_TYPE>AZEL</ANGLE_TYPE></metadata>
<data><observation><EPOCH>2024-05-03T02:42:24.184</EPOCH><ANGLE_1>10.5</ANGLE_1></observation>
<observation><EPOCH>2024-05-03T02:42:24.184</EPOCH><ANGLE_2>45.0</ANGLE_2></observation></data>
</segment></body></tdm>
"""
OEM = write_oem([parse_epoch("2024-05-03T02:41:15"), parse_epoch("2024-05-03T03:41:15")],
                np.arange(12.0).reshape(2, 6) + 1.0, [np.eye(6), None], creation_date=None).replace(
    "CREATION_DATE", "COMMENT fuzz\nCREATION_DATE")

NASTY = ["nan", "-inf", "1e400", "1e-400", "", " ", "=", "|", "==", "||", "\x00", "\x1b[0m", "\u0661\u0662", "١.٥",
         "9" * 300, "-" + "9" * 300, "0x10", "1_000", "2024-02-30T00:00:00", "2024-05-03T25:00:00", "1969-07-20T20:17:00",
         "2016-12-31T23:59:60", "2015-12-31T23:59:60", "9999-12-31T23:59:59.999999999", "10000-01-01T00:00:00",
         "META_START", "META_STOP", "DATA_START", "DATA_STOP", "COMMENT", "CCSDS_TDM_VERS = 2.0", "<", ">", "&", "]]>",
         "<!DOCTYPE x [<!ENTITY a 'b'>]>", "<a>", "</a>", "&a;", "ANGLE_1", "RADEC", "XSYE", "TOD", "TDB", "GPS",
         "360", "-180.0000001", "90.0000001", "-90", "1e308", "4.9e-324", "obsTime", "ra", "dec", "stn", "#", "!",
         "\ufeff", "\u2028", "\r"]
token = st.one_of(st.sampled_from(NASTY), st.text(max_size=12), st.floats().map(repr), st.integers().map(str))


@st.composite
def mutated(draw, base: str):
    """A valid file with a few line-level and token-level mutations."""
    lines = base.splitlines()
    for _ in range(draw(st.integers(1, 6))):
        if not lines:
            lines = [draw(token)]
        op = draw(st.sampled_from(["drop", "dup", "swap", "cut", "token", "insert", "join"]))
        i = draw(st.integers(0, len(lines) - 1))
        if op == "drop":
            del lines[i]
        elif op == "dup":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        elif op == "cut":
            lines[i] = lines[i][: draw(st.integers(0, max(0, len(lines[i]))))]
        elif op == "token":
            parts = lines[i].split(" ")
            k = draw(st.integers(0, len(parts) - 1))
            parts[k] = draw(token)
            lines[i] = " ".join(parts)
        elif op == "insert":
            lines.insert(i, draw(token))
        else:
            if i + 1 < len(lines):
                lines[i : i + 2] = [lines[i] + draw(st.sampled_from(["", " ", "|", "="])) + lines[i + 1]]
    return "\n".join(lines) + draw(st.sampled_from(["", "\n", "\r\n"]))


def _check(prop: str, reader, text: str) -> None:
    t0 = time.perf_counter()
    try:
        out = reader(text)
    except FormatError as exc:
        assert exc.line is None or (isinstance(exc.line, int) and exc.line >= 1)
        assert exc.reason and isinstance(exc.reason, str)
        outcome = "FormatError"
    else:
        outcome = "read"
        for o in getattr(out, "observations", []):
            assert np.all(np.isfinite(o.z_rad)) and np.all(o.sigma_rad > 0) and abs(o.z_rad[1]) <= math.pi / 2
            assert 0.0 <= o.z_rad[0] < 2 * math.pi + 1e-12
        if hasattr(out, "rejected"):
            assert all(v > 0 for v in out.rejected.values())
    assert time.perf_counter() - t0 < TIME_BOUND_S, f"{prop}: one read took too long"
    TALLY.setdefault(prop, {}).setdefault(outcome, 0)
    TALLY[prop][outcome] += 1


def test_the_seeds_are_valid():
    assert len(read_tdm_text(TDM).observations) == 3
    assert len(read_tdm_text(TDM_XML).observations) == 1
    assert len(read_ades_text(ADES).observations) == 2
    assert len(read_ades_text(ADES_XML).observations) == 2
    assert len(read_oem(text=OEM)[0].epochs) == 2


@_fuzz(160)
@given(mutated(TDM))
def test_tdm_kvn_reader_never_crashes(text):
    _check("tdm-kvn", read_tdm_text, text)


@_fuzz(80)
@given(mutated(TDM_XML))
def test_tdm_xml_reader_never_crashes(text):
    _check("tdm-xml", read_tdm_text, text)


@_fuzz(140)
@given(mutated(ADES))
def test_ades_psv_reader_never_crashes(text):
    _check("ades-psv", read_ades_text, text)


@_fuzz(80)
@given(mutated(ADES_XML))
def test_ades_xml_reader_never_crashes(text):
    _check("ades-xml", read_ades_text, text)


@_fuzz(100)
@given(mutated(OEM))
def test_oem_reader_never_crashes(text):
    _check("oem", lambda t: read_oem(text=t), text)


@_fuzz(100)
@given(st.one_of(st.text(max_size=400), st.binary(max_size=400).map(lambda b: b.decode("latin-1")),
                 st.lists(token, max_size=40).map("\n".join)))
def test_random_text_is_refused_cleanly(text):
    _check("random-tdm", read_tdm_text, text)
    _check("random-ades", read_ades_text, text)
    _check("random-oem", lambda t: read_oem(text=t), text)


def test_a_large_file_reads_in_bounded_time():
    body = "".join(f"ANGLE_1 = 2024-05-03T10:{i // 60:02d}:{i % 60:02d}.000 4.5\n"
                   f"ANGLE_2 = 2024-05-03T10:{i // 60:02d}:{i % 60:02d}.000 -10.5\n" for i in range(3600))
    text = TDM.split("DATA_START")[0] + "DATA_START\n" + body + "DATA_STOP\n"
    t0 = time.perf_counter()
    r = read_tdm_text(text)
    assert len(r.observations) == 3600 and time.perf_counter() - t0 < 10.0
