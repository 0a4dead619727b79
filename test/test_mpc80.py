"""MPC 80-column reader, the packaged MPC observatory codes and the default weighting scheme.

Real data: examples/change5t1/astrometry.txt (Chang'e 5-T1 rocket stage, 111 observations from 9
observatories as reported to the MPC, collected on Bill Gray's Project Pluto page; provenance in
examples/change5t1/README.md). Observatory codes: hpgm_ros/data/ObsCodes.htm (the MPC list;
provenance in hpgm_ros/data/README.md).
"""
from __future__ import annotations

import math
import pathlib
import re

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD, EARTH_MOON
from hpgm_ros.astro.frames import Site
from hpgm_ros.formats import MPC_SITES, FormatError, UtcEpoch, parse_epoch, read_observations
from hpgm_ros.formats import obscodes as oc
from hpgm_ros.formats.mpc80 import looks_like_mpc80, parse_mpc80_date, read_mpc80_text, unpack_designation
from hpgm_ros.formats.tdm import write_tdm
from hpgm_ros.formats.weights import mpc_sigma_arcsec

REPO = pathlib.Path(__file__).resolve().parents[1]
CHANGE = REPO / "examples" / "change5t1" / "astrometry.txt"
OBSCODES = REPO / "hpgm_ros" / "data" / "ObsCodes.htm"


def _deg(h, m, s, sign=1.0, hours=False):
    return sign * (h + m / 60.0 + s / 3600.0) * (15.0 if hours else 1.0)


def rec(note2="C", date="2022 01 16.73075", ra="00 11 11.73", dec="-08 02 48.2", code="C95", desig="     TEST01",
        note1=" ", cat="X"):
    """One 80-column record."""
    line = f"{desig:<12}"[:12] + " " + note1 + note2 + f"{date:<17}" + f"{ra:<12}" + f"{dec:<12}" + " " * 9 \
        + "16.4 G" + cat + " " * 5 + code
    assert len(line) == 80
    return line


# ------------------------------------------------------------------------------------ the real file
@pytest.fixture(scope="module")
def change():
    return read_observations(CHANGE)


def test_change5t1_reads_whole(change):
    assert change.format == "mpc80" and change.n_rejected == 0 and change.rejected == {}
    obs = change.observations
    assert len(obs) == 111
    assert sorted({o.station for o in obs}) == ["104", "204", "718", "970", "C95", "J57", "J95", "K19", "L34"]
    assert all(o.site == MPC_SITES[o.station] and o.kind == "radec" and o.frame == "ICRF" for o in obs)
    epochs = sorted(o.epoch_utc for o in obs)
    # 2022 01 15.75603 = 18:08:40.992 (J57) and 2022 01 20.780058 = 18:43:17.0112 (C95), by hand
    assert epochs[0] == parse_epoch("2022-01-15T18:08:40.992") == obs[0].epoch_utc
    assert epochs[-1] == parse_epoch("2022-01-20T18:43:17.0112") == obs[-1].epoch_utc
    first = obs[0]
    assert first.line == 7 and first.object_id == "DSCOVR"
    assert first.z_rad[0] == pytest.approx(math.radians(_deg(23, 58, 3.57, hours=True)), abs=1e-15)
    assert first.z_rad[1] == pytest.approx(math.radians(_deg(9, 30, 54.7, -1.0)), abs=1e-15)
    six = next(o for o in obs if o.line == 16)  # "2015-00 KC2022 01 16.73075800 11 11.73 -08 02 48.2": 6 decimals
    assert six.epoch_utc == parse_epoch("2022-01-16T17:32:17.4912")  # 0.730758 d = 63137.4912 s
    assert six.z_rad[0] == pytest.approx(math.radians(_deg(0, 11, 11.73, hours=True)), abs=1e-15)
    assert six.sigma_time_s == pytest.approx(0.0864 / math.sqrt(12.0), rel=1e-12)


def test_change5t1_tracklets_are_smooth(change):
    """Each station's observations of one night lie on a smooth track: a cubic in time fits RA cos(dec)
    and Dec to < 1.5" (measured: <= 0.96"), in both line forms (J95's five high-precision lines
    included). A misread column (a date running into the RA, degrees taken for hours) would leave
    arcminutes."""
    nights = {}
    for o in change.observations:
        nights.setdefault((o.station, o.epoch_utc.mjd), []).append(o)
    checked = 0
    for (station, _), obs in nights.items():
        if len(obs) < 5:
            continue
        t = np.array([o.epoch_utc.seconds_since(obs[0].epoch_utc) for o in obs]) / 3600.0
        ra = np.unwrap([o.z_rad[0] for o in obs])
        dec = np.array([o.z_rad[1] for o in obs])
        for y, scale in ((ra, math.cos(dec.mean())), (dec, 1.0)):
            resid = (y - np.polyval(np.polyfit(t - t.mean(), y, 3), t - t.mean())) * scale / ARCSEC_RAD
            assert np.max(np.abs(resid)) < 1.5, (station, resid)
        checked += len(obs)
    assert checked >= 95


def test_change5t1_against_astropy(change):
    """Every sexagesimal line's RA/Dec and date, converted independently by astropy (Angle of the
    printed text, Time of the calendar date plus the day fraction), equal ours."""
    import astropy.units as u
    from astropy.coordinates import Angle
    from astropy.time import Time

    lines = CHANGE.read_text().splitlines()
    n = 0
    for o in change.observations:
        rec80 = lines[o.line - 1].rjust(80)
        if rec80[15] not in "12":
            continue  # the high-precision lines: checked by hand above
        ra = Angle(rec80[32:44].strip(), unit="hourangle").rad
        dec = Angle(rec80[44:56].strip().replace(" ", ":", 2), unit="deg").rad
        assert o.z_rad[0] == pytest.approx(ra, abs=1e-14) and o.z_rad[1] == pytest.approx(dec, abs=1e-14)
        y, m, d = rec80[15:19], rec80[20:22], rec80[23:32]
        t = Time(f"{y}-{m}-{d[:2]}", scale="utc") + float("0" + d[2:]) * u.day  # no leap second on these days
        assert abs((Time(o.epoch_utc.iso(), scale="utc") - t).to_value("s")) < 1e-6
        n += 1
    assert n == 111 - 11  # all but the 11 high-precision lines


def test_change5t1_high_precision_lines(change):
    by_line = {o.line: o for o in change.observations}
    hp = by_line[50]  # 2015-007B KCK220117:190403   007.04752   -06.05120   ... 970
    assert hp.station == "970" and hp.epoch_utc == parse_epoch("2022-01-17T19:04:03")
    assert hp.z_rad[0] == pytest.approx(math.radians(7.04752), abs=1e-15)
    assert hp.z_rad[1] == pytest.approx(math.radians(-6.05120), abs=1e-15)
    assert hp.sigma_time_s == pytest.approx(1.0 / math.sqrt(12.0))  # whole seconds
    assert by_line[55].epoch_utc == parse_epoch("2022-01-18T17:27:28.7")  # K220118:1727287
    assert by_line[55].sigma_time_s == pytest.approx(0.1 / math.sqrt(12.0))
    assert by_line[106].epoch_utc == parse_epoch("2022-01-20T18:34:08.58")  # K220120:18340858
    assert by_line[106].z_rad[1] == pytest.approx(math.radians(18.88656), abs=1e-15)


def test_change5t1_weights(change):
    for o in change.observations:
        expected = 1.5 if o.station == "718" else 1.0  # no catalogue in column 72 at 718; none is in the table
        assert o.sigma_source == "veres2017" and not o.sigma_from_file
        assert o.sigma_rad[1] == pytest.approx(expected * ARCSEC_RAD, rel=1e-14)
        assert o.sigma_rad[0] == pytest.approx(expected * ARCSEC_RAD / math.cos(o.z_rad[1]), rel=1e-14)
        assert o.sigma_time_s > 0.0


# ------------------------------------------------------------------------------------ formats of a line
def test_dates_all_forms_agree_exactly():
    e = UtcEpoch.from_calendar(2013, 2, 13, 3, 23, 53, 605_000_000)
    assert parse_mpc80_date("K130213:032353605")[0] == e
    day = parse_mpc80_date("2013 02 13.141593")[0]  # MPC's own form, 6 decimals: 12233.6352 s
    assert day == UtcEpoch.from_calendar(2013, 2, 13, 3, 23, 53, 635_200_000)
    assert parse_mpc80_date("K130213.141593   ")[0] == day
    assert parse_mpc80_date("M056336.141593   ")[0] == day
    assert parse_mpc80_date("2456336.641593   ")[0] == day  # JD = MJD + 2400000.5
    assert parse_mpc80_date("2013 02 13.14159 ")[1] == pytest.approx(0.864)
    assert parse_mpc80_date("K130213:0323536  ")[1] == pytest.approx(0.1)
    for bad in ("2013 13 13.14159 ", "2013 02 30.14159 ", "K130213:246000   ", "2013-02-13.14159 ", "1965 01 01.5",
                "                 "):
        with pytest.raises(ValueError):
            parse_mpc80_date(bad)


def test_note2_variants_read_or_refused_once_with_reason():
    lines = [rec(n) for n in " PBcnAeMTDZ"]                                 # 11 accepted (T alone: transit circle)
    lines += [rec("V"), rec("v", ra="1 1.0000  ", dec="+45.0000")]          # roving observer pair: refused once
    lines += [rec("R"), rec("r")]                                           # radar pair
    lines += [rec("S"), rec("s", ra="1 + 5530.30", dec="41 - 4255.15")]     # satellite pair
    lines += [rec("T", date="2022 01 16.80000"), rec("t", date="2022 01 16.80000")]  # XML satellite pair
    lines += [rec("O"), rec("X"), rec("?"), rec("s", date="2022 01 17.0")]  # offset, superseded, unknown, orphan
    r = read_mpc80_text("\n".join(lines), source="t.txt")
    assert len(r.observations) == 11 and [o.line for o in r.observations] == list(range(1, 12))
    assert r.rejected == {"roving_observer": 1, "radar": 1, "space_based_observer": 3, "offset": 1,
                          "superseded": 1, "unknown_note2": 1}
    assert [p.line for p in r.problems] == [12, 14, 16, 18, 20, 21, 22, 23]
    assert "second record without its first" in r.problems[-1].detail


def test_malformed_and_unknown_lines_are_refused_with_line_numbers():
    good = rec()
    lines = ["COD C95", "OBS A. Observer", good, good + " x", good.replace(" ", "\t", 1), rec(date="2022 13 16.5"),
             rec(ra="25 00 00.00"), rec(dec="-91 00 00.0"), rec(ra="ab cd ef"), rec(code="ZZ9"), rec(code="250"),
             rec(code="500"), rec(code="a b"), "   # a comment", ""]
    r = read_mpc80_text("\n".join(lines), source="bad.txt")
    assert len(r.observations) == 1 and r.observations[0].line == 3 and r.ignored == {"header_record": 2}
    assert r.rejected == {"bad_line": 3, "bad_epoch": 1, "bad_angle": 3, "unknown_station": 1, "no_fixed_site": 2}
    by_line = {p.line: p for p in r.problems}
    assert sorted(by_line) == list(range(4, 14))
    assert "Hubble Space Telescope" in by_line[11].detail and "no fixed coordinates" in by_line[11].detail
    assert "Geocentric" in by_line[12].detail and by_line[10].reason == "unknown_station"
    with pytest.raises(FormatError, match=r"bad\.txt:4: 82 columns"):
        read_mpc80_text("\n".join(lines), source="bad.txt", strict=True)
    with pytest.raises(FormatError, match="no_fixed_site"):
        read_mpc80_text(rec(code="250"))  # nothing usable: the first problem names the reason


def test_stripped_leading_blanks_and_designations():
    line = rec(desig="     K15A01B")
    r = read_mpc80_text(line.lstrip() + "\n" + rec(desig="00433       ") + "\n" + rec(desig="A0000       "))
    assert [o.object_id for o in r.observations] == ["2015 AB1", "433", "100000"]
    assert unpack_designation("     K07Tf8A") == "2007 TA418" and unpack_designation("  2015-007B") == "2015-007B"
    assert unpack_designation("0001P       ") == "1P" and unpack_designation("    CJ95A010") == "C/1995 A1"
    assert unpack_designation("    PJ94P01b") == "P/1994 P1-B"
    # a stripped line whose temporary designation reads like a header keyword is still an observation
    tel = rec(desig="TEL         ").lstrip()
    r = read_mpc80_text("COD C95\n" + tel)
    assert r.ignored == {"header_record": 1} and [o.object_id for o in r.observations] == ["TEL"]


def test_explicit_sigma_overrides_the_scheme():
    r = read_mpc80_text(rec(code="F51"), sigma_rad=2.0 * ARCSEC_RAD)
    o = r.observations[0]
    assert o.sigma_source == "default" and np.array_equal(o.sigma_rad, [2.0 * ARCSEC_RAD] * 2)
    o = read_mpc80_text(rec(code="F51")).observations[0]
    assert o.sigma_source == "veres2017" and o.sigma_rad[1] == pytest.approx(0.2 * ARCSEC_RAD)
    o = read_mpc80_text(rec(code="F51"), weighting=None).observations[0]
    assert o.sigma_source == "default" and o.sigma_rad[1] == pytest.approx(1.5 * ARCSEC_RAD)


def test_veres2017_table_spot_checks():
    e13, e15 = UtcEpoch.from_calendar(2013, 6, 1), UtcEpoch.from_calendar(2015, 6, 1)
    assert mpc_sigma_arcsec("703", e13) == 1.0 and mpc_sigma_arcsec("703", e15) == 0.8
    assert mpc_sigma_arcsec("691", UtcEpoch.from_calendar(2002, 12, 31)) == 0.6 and mpc_sigma_arcsec("691", e15) == 0.5
    assert mpc_sigma_arcsec("F51", e15) == 0.2 and mpc_sigma_arcsec("G96", e15) == 0.5
    assert mpc_sigma_arcsec("568", e15, catalog="V") == 0.1 and mpc_sigma_arcsec("568", e15) == 1.5
    assert mpc_sigma_arcsec("G83", e15, catalog="q", program="2") == 0.3
    assert mpc_sigma_arcsec("G83", e15, catalog="q") == 1.0  # not the tabulated program: the default
    assert mpc_sigma_arcsec("K19", e15, catalog="Z") == 1.0 and mpc_sigma_arcsec("K19", e15) == 1.5
    assert mpc_sigma_arcsec("F51", e15, note2="P") == 3.0  # photographic: our rule


def test_detection_by_content(tmp_path):
    text = CHANGE.read_text()
    assert looks_like_mpc80(text)
    header = tmp_path / "with_header.txt"
    header.write_text("COD C95\nOBS A. Observer\nMEA A. Observer\nTEL 0.4-m\n" + rec() + "\n")
    assert read_observations(header).format == "mpc80"
    assert read_observations(header, weighting=None).observations[0].sigma_source == "default"
    first_bad = tmp_path / "first_bad.txt"  # the first data line is broken: the file is still MPC, the line refused
    first_bad.write_text("# comment\n" + rec(date="2022 01 1x.5") + "\n" + rec() + "\n")
    r = read_observations(first_bad)
    assert r.format == "mpc80" and r.rejected == {"bad_epoch": 1} and len(r.observations) == 1
    tdm = tmp_path / "a.tdm"
    tdm.write_text(write_tdm(r.observations))
    assert read_observations(tdm, weighting=None).format == "tdm-kvn"  # an MPC-only keyword is not passed on
    psv = tmp_path / "a.psv"
    psv.write_text("# version=2017\n# observatory\n! mpcCode 568\npermID|stn|obsTime|ra|dec\n"
                   "433|568|2024-01-01T00:00:00Z|10.0|20.0\n")
    assert not looks_like_mpc80(psv.read_text()) and read_observations(psv).format == "ades-psv"


# ------------------------------------------------------------------------------------ observatory codes
def test_obscodes_table_is_the_whole_mpc_list():
    text = OBSCODES.read_text(encoding="utf-8")
    code_lines = [ln for ln in text.splitlines() if re.match(r"[0-9A-Z]{3} ", ln) and not ln.startswith("Code")]
    table = oc.builtin_obscodes()
    assert len(code_lines) == 2712 == len(table.names)
    assert len(table) + len(table.no_site) == 2712 and len(table.no_site) == 29
    assert {"247", "250", "500", "C51", "C57", "274"} <= set(table.no_site)
    assert table.names["C95"] == "SATINO Remote Observatory, Haute Provence" and "C95" in MPC_SITES
    assert table.names["709"] == "W & B Observatory, Cloudcroft"  # the HTML entity decoded


def test_obscodes_positions_against_erfa():
    """Each site, turned back into geocentric coordinates by ERFA (eraGd2gc, WGS-84), gives the MPC
    list's parallax constants again: an independent conversion of our geodetic latitude and height."""
    import erfa

    table = oc.builtin_obscodes()
    a_m = EARTH_MOON.earth_radius_km * 1000.0
    for line in OBSCODES.read_text(encoding="utf-8").splitlines():
        code = line[:3]
        if code not in ("C95", "K19", "J95", "718", "F51", "568", "I41", "304", "E12", "Z99", "W84", "413"):
            continue
        lon, rc, rs = float(line[4:13]), float(line[13:21]), float(line[21:30])
        s = table[code]
        xyz = erfa.gd2gc(1, math.radians(s.lon_deg), math.radians(s.lat_deg), s.h_m)
        assert math.hypot(xyz[0], xyz[1]) / a_m == pytest.approx(rc, abs=1e-12)
        assert xyz[2] / a_m == pytest.approx(rs, abs=1e-12)
        assert math.degrees(math.atan2(xyz[1], xyz[0])) % 360.0 == pytest.approx(lon, abs=1e-9)
    # Published positions: Observatoire de Haute-Provence (C95 SATINO is there) 43 55 51 N, 5 42 48 E,
    # ~650 m; Siding Spring Observatory (413) 31 16 24 S, 149 03 52 E, 1165 m.
    c95, sso = table["C95"], table["413"]
    assert abs(c95.lat_deg - 43.9308) < 0.01 and abs(c95.lon_deg - 5.7133) < 0.01 and abs(c95.h_m - 650) < 100
    assert abs(sso.lat_deg + 31.2733) < 0.01 and abs(sso.lon_deg - 149.0644) < 0.01 and abs(sso.h_m - 1165) < 50


def test_load_obscodes_text_caps_and_refusals(tmp_path, monkeypatch):
    p = tmp_path / "codes.txt"
    p.write_text("Code  Long.   cos      sin    Name\nXY1  10.0000 0.70000 +0.71000 Test site\n"
                 "XY2                           Somewhere in space\n")
    t = oc.load_obscodes(p)
    assert set(t) == {"XY1"} and t.no_site == {"XY2": "Somewhere in space"}
    r = read_mpc80_text(rec(code="XY1") + "\n" + rec(code="XY2") + "\n" + rec(code="C95"), obscodes=t)
    assert len(r.observations) == 1 and r.observations[0].site == t["XY1"]
    assert r.rejected == {"no_fixed_site": 1, "unknown_station": 1}  # C95: the given list replaces the packaged one
    bad = tmp_path / "bad.txt"
    bad.write_text("Code  Long.   cos      sin    Name\nXY1  10.0000 0.70000 +0.91000 Too high\n")
    with pytest.raises(ValueError, match="rho"):
        oc.load_obscodes(bad)
    with pytest.raises(ValueError, match="no observatory code"):
        oc.parse_obscodes("hello\n")
    with pytest.raises(ValueError, match="not a regular file"):
        oc.load_obscodes(tmp_path)
    monkeypatch.setattr(oc, "MAX_OBSCODES_BYTES", 100)
    with pytest.raises(ValueError, match="larger than 100 bytes"):
        oc.load_obscodes(p)


def test_user_sites_win_over_codes():
    mine = {"C95": Site(44.0, 5.7, 600.0)}
    o = read_mpc80_text(rec(code="C95"), sites=mine).observations[0]
    assert o.site == mine["C95"] != MPC_SITES["C95"]
