"""The low items of the file/format review (docs/RELIABILITY.md): each failed before its fix.

* the journal leaves no torn line when the disk fills in the middle of an entry;
* ``CORRECTION_ANGLE_1 = 1e300`` is refused instead of zeroing the azimuths;
* non-ASCII digits are not numbers or epochs;
* sigmas of 1e300 / 1e-300 rad and elevations of exactly +-90 deg are refused with reasons;
* a UTF-8 BOM and a U+2028 inside a comment do not break a TDM;
* a leap-second epoch converts (floored) where a datetime is needed;
* ``echo`` never imports a package that a publisher's type names.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hpgm_ros.formats import FormatError, parse_epoch, read_observations
from hpgm_ros.formats.ades import read_ades_text
from hpgm_ros.formats.records import parse_real
from hpgm_ros.formats.tdm import read_tdm_text

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TDM = """CCSDS_TDM_VERS = 2.0
CREATION_DATE = 2027-03-01T00:00:00
ORIGINATOR = TEST
META_START
COMMENT a comment
TIME_SYSTEM = UTC
PARTICIPANT_1 = STN
PARTICIPANT_2 = OBJ
MODE = SEQUENTIAL
PATH = 2,1
ANGLE_TYPE = AZEL
COMMENT SITE lat_deg=30.6 lon_deg=-96.3 h_m=100
{extra}META_STOP
DATA_START
ANGLE_1 = 2027-03-01T01:00:00 120.25
ANGLE_2 = 2027-03-01T01:00:00 {el}
ANGLE_1 = 2027-03-01T01:40:00 121.5
ANGLE_2 = 2027-03-01T01:40:00 46.0
DATA_STOP
"""


def _tdm(extra: str = "", el: str = "45.0") -> str:
    return TDM.format(extra=extra, el=el)


# ------------------------------------------------------------------------------------ journal
_TORN = r"""
import os, resource, signal, sys
from hpgm_ros.tracking import persistence as P
from hpgm_ros.sensors.measurement import AnglesMeasurement
path = sys.argv[1]
j = P.ObservationJournal(path, "fp")
j.load(); j.open()
def entry(k):
    m = AnglesMeasurement(t_s=float(k), z=(0.1 * k, 0.2), sigma_rad=(1e-5, 1e-5))
    return P.JournalEntry.of(float(k), 1e9 + k, m)
assert j.append(entry(1))
size = os.path.getsize(path)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (size + 40, resource.RLIM_INFINITY))  # the disk fills 40 bytes in
try:
    j.append(entry(2))
    print("APPENDED")
except P.JournalWriteError as exc:
    print("REFUSED", exc.errno)
print("SIZE", size, os.path.getsize(path))
"""


def test_the_journal_leaves_no_torn_line_when_the_disk_fills_mid_entry(tmp_path):
    path = tmp_path / "s.journal"
    proc = subprocess.run([sys.executable, "-c", _TORN, str(path)], capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.split("\n")
    assert any(ln.startswith("REFUSED") for ln in lines), proc.stdout
    (size_line,) = [ln for ln in lines if ln.startswith("SIZE")]
    _, before, after = size_line.split()
    assert before == after, f"a partial entry was left: {before} -> {after} bytes"
    from hpgm_ros.tracking import persistence as P

    back = P.ObservationJournal(str(path), "fp")
    assert len(back.load()) == 1 and not back.torn_tail


# ------------------------------------------------------------------------------------ TDM values
def test_a_huge_correction_angle_is_refused_not_silently_applied():
    with pytest.raises(FormatError) as err:
        read_tdm_text(_tdm("CORRECTION_ANGLE_1 = 1e300\n"))
    assert err.value.reason == "bad_correction"
    r = read_tdm_text(_tdm("CORRECTION_ANGLE_1 = 0.5\n"))  # a small bias still applies
    assert r.observations[0].z_rad[0] == pytest.approx(0.0 + __import__("math").radians(120.75))


@pytest.mark.parametrize("text", ["\u0661\u0662\u0663", "\uff11\uff12", "1\u0660.5", "\u0967e3"])
def test_non_ascii_digits_are_not_numbers(text):
    assert float(text) == float(text)  # Python's float reads them...
    with pytest.raises(ValueError):
        parse_real(text)  # ...the formats do not


def test_non_ascii_digits_are_not_epochs():
    with pytest.raises(ValueError):
        parse_epoch("\uff12\uff10\uff12\uff17-03-01T00:00:00", "UTC")
    r = read_tdm_text(_tdm(el="\u0664\u0665"), require=False)
    assert r.rejected == {"bad_number": 1} and len(r.observations) == 1


@pytest.mark.parametrize("arcsec,ok", [("1e300", False), ("1e-300", False), ("0", False), ("0.00001", False),
                                       ("0.0001", True), ("1.5", True), ("36000", True), ("36001", False)])
def test_tdm_sigmas_outside_sane_bounds_are_refused(arcsec, ok):
    text = _tdm(f"COMMENT SIGMA angle_1_arcsec={arcsec} angle_2_arcsec=1.0\n")
    if ok:
        assert len(read_tdm_text(text).observations) == 2
    else:
        with pytest.raises(FormatError) as err:
            read_tdm_text(text)
        assert err.value.reason == "bad_uncertainty"


def test_ades_sigmas_and_reader_default_outside_bounds_are_refused():
    head = "# version=2017\npermID |stn |obsTime                 |ra        |dec      |rmsRA |rmsDec\n"
    for rms, ok in (("1e300", False), ("1e-300", False), ("0.5", True)):
        r = read_ades_text(head + f"1      |F51 |2027-03-01T10:00:00.000Z|120.0     |10.0     |{rms}  |0.5\n",
                           require=False)
        assert (len(r.observations) == 1) == ok and (ok or r.rejected == {"bad_uncertainty": 1}), (rms, r.rejected)
    with pytest.raises(ValueError, match="outside"):
        read_tdm_text(_tdm(), sigma_rad=1e-300)
    with pytest.raises(ValueError, match="outside"):
        read_tdm_text(_tdm(), sigma_rad=1e300)


@pytest.mark.parametrize("el", ["90.0", "-90.0", "90", "+90.000"])
def test_an_elevation_of_exactly_90_deg_is_refused(el):
    r = read_tdm_text(_tdm(el=el), require=False)
    assert r.rejected == {"angle_out_of_range": 1} and len(r.observations) == 1
    head = "# version=2017\npermID |stn |obsTime                 |ra        |dec\n"
    r = read_ades_text(head + f"1      |F51 |2027-03-01T10:00:00.000Z|120.0     |{el}\n", require=False)
    assert sum(r.rejected.values()) == 1 and not r.observations


# ------------------------------------------------------------------------------------ TDM text
def test_a_bom_and_a_line_separator_in_a_comment_do_not_break_a_tdm(tmp_path):
    text = _tdm().replace("COMMENT a comment", "COMMENT a comment\u2028with a line separator\u2029and more")
    assert len(read_tdm_text(text).observations) == 2
    assert len(read_tdm_text("\ufeff" + _tdm()).observations) == 2
    path = tmp_path / "bom.tdm"
    path.write_bytes(b"\xef\xbb\xbf" + text.encode("utf-8"))
    assert len(read_observations(str(path)).observations) == 2


# ------------------------------------------------------------------------------------ leap second
def test_a_leap_second_epoch_floors_to_a_datetime_and_track_runs(tmp_path):
    e = parse_epoch("2016-12-31T23:59:60.5", "UTC")
    with pytest.raises(ValueError, match="leap second"):
        e.to_datetime()
    d = e.to_datetime(leap_second="floor")
    assert (d.hour, d.minute, d.second, d.microsecond) == (23, 59, 59, 999999)
    from hpgm_ros.formats.utc import UtcEpoch

    assert e.seconds_since(UtcEpoch.from_datetime(d)) == pytest.approx(0.500001, abs=1e-9)  # SI s: 23:59:59.999999 -> 23:59:60.5
    from hpgm_ros.commands.track import parse_epoch_arg

    assert parse_epoch_arg("2016-12-31T23:59:60Z") == d.replace(microsecond=999999)


# ------------------------------------------------------------------------------------ echo
def test_echo_never_imports_a_package_named_by_a_publisher(tmp_path, monkeypatch):
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes import echo
    from hpgm_ros.nodes.bag import UnknownTypeError

    marker = tmp_path / "ran"
    pkg = tmp_path / "evilpkg"
    (pkg / "msg").mkdir(parents=True)
    (pkg / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\n")
    (pkg / "msg" / "__init__.py").write_text("class X: pass\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))  # the current directory on sys.path, as with python -m
    with pytest.raises(UnknownTypeError):
        echo._message_class("evilpkg/msg/X")
    assert not marker.exists() and "evilpkg" not in sys.modules
    assert echo._message_class("diagnostic_msgs/msg/DiagnosticArray").__name__ == "DiagnosticArray"


# ------------------------------------------------------------------------------------ numba cache
def test_the_numba_cache_can_be_turned_off():
    pytest.importorskip("numba")
    code = ("from hpgm_ros.astro import dynamics_jit as d\n"
            "print(d.CACHE, type(d.cr3bp._cache).__name__)\n")
    env = {**os.environ, "HPGM_NUMBA_CACHE": "0"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert out.stdout.split() == ["False", "NullCache"], out.stderr[-500:]
    env["HPGM_NUMBA_CACHE"] = "1"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert out.stdout.split() == ["True", "FunctionCache"], out.stderr[-500:]
