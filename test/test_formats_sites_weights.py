"""ADES/TDM readers: column lines of a second PSV group, the file's own site against a code of the same
name, per-observation uncertainties (rmsRA/rmsDec/rmsTime) and the sigma provenance."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import Site, geodetic_to_ecef_km
from hpgm_ros.formats import MPC_SITES, parse_epoch, read_observations
from hpgm_ros.formats.ades import read_ades_text
from hpgm_ros.formats.obscodes import geodetic_from_ecef
from hpgm_ros.formats.tdm import read_tdm_text, write_tdm

TWO_GROUPS = """# version=2022
# observatory
! mpcCode F51
permID|stn|obsTime|ra|dec|rmsRA|rmsDec|rmsTime
433|F51|2024-01-01T00:00:00Z|10.5|20.25|0.1|0.2|0.5
permID|stn|obsTime|dec|ra|rmsDec|rmsRA|rmsTime
433|F51|2024-01-01T01:00:00Z|30.75|45.125|||
433|F51|2024-01-01T02:00:00Z|31.5|46.0|||
"""


def test_a_second_column_line_is_read_as_a_new_header():
    """Two PSV groups without a '#' block between them: the second group's column order (dec before
    ra) holds for its rows. (The previous reader took the second column line for a data row and read
    the rows after it with the first order: RA and Dec swapped, silently.)"""
    r = read_ades_text(TWO_GROUPS)
    assert r.rejected == {} and len(r.observations) == 3
    a, b, c = r.observations
    assert np.allclose(np.degrees(a.z_rad), [10.5, 20.25], rtol=0, atol=1e-12)
    assert np.allclose(np.degrees(b.z_rad), [45.125, 30.75], rtol=0, atol=1e-12)
    assert np.allclose(np.degrees(c.z_rad), [46.0, 31.5], rtol=0, atol=1e-12)
    assert (b.line, c.line) == (7, 8)


def test_a_second_column_line_with_trailing_bars_is_a_new_header_too():
    """The same with a '|' closing every line (an empty last cell): the second column line is still
    a column line, not a refused row followed by rows read in the first order."""
    text = "\n".join(ln + "|" if ln and not ln.startswith(("#", "!")) else ln for ln in TWO_GROUPS.splitlines())
    r = read_ades_text(text)
    assert r.rejected == {} and len(r.observations) == 3
    assert np.allclose(np.degrees(r.observations[1].z_rad), [45.125, 30.75], rtol=0, atol=1e-12)


def test_ades_weights_from_rms_fields():
    a, b, _ = read_ades_text(TWO_GROUPS).observations
    # rmsRA is of RA cos(dec): the sigma of the RA angle itself is rmsRA / cos(dec)
    assert a.sigma_rad[0] == pytest.approx(0.1 * ARCSEC_RAD / math.cos(math.radians(20.25)), rel=1e-15)
    assert a.sigma_rad[1] == pytest.approx(0.2 * ARCSEC_RAD, rel=1e-15)
    assert a.sigma_time_s == 0.5 and a.sigma_source == "file" and a.sigma_from_file
    assert b.sigma_time_s == 0.0 and b.sigma_source == "default" and not b.sigma_from_file
    assert np.allclose(b.sigma_rad, 1.5 * ARCSEC_RAD, rtol=1e-15)
    explicit = read_ades_text(TWO_GROUPS, sigma_rad=0.7 * ARCSEC_RAD).observations
    assert explicit[0].sigma_source == "file" and np.allclose(explicit[1].sigma_rad, 0.7 * ARCSEC_RAD)
    bad = TWO_GROUPS.replace("|0.5\n", "|-1\n")
    assert read_ades_text(bad).rejected == {"bad_uncertainty": 1}


ROVING = """permID|stn|obsTime|ra|dec|sys|ctr|pos1|pos2|pos3
433|F51|2024-01-01T00:00:00Z|10.5|20.25|WGS84|399|250.5|-30.25|1200
433|247|2024-01-01T00:10:00Z|10.6|20.30|WGS84|399|-70.5|-30.25|2400
433|F51|2024-01-01T00:20:00Z|10.7|20.35|ITRF|399|{x}|{y}|{z}
433|C57|2024-01-01T00:30:00Z|10.8|20.40|ICRF_KM|399|7000|0|0
433|F51|2024-01-01T00:40:00Z|10.9|20.45|WGS84||250.5|-30.25|
"""


def test_ades_observer_position_is_the_files_own_site_and_wins_over_the_code():
    x, y, z = (repr(float(v)) for v in geodetic_to_ecef_km(-30.25, -109.5, 1200.0))
    r = read_ades_text(ROVING.format(x=x, y=y, z=z))
    a, b, c = r.observations
    assert a.site == Site(-30.25, -109.5, 1200.0) != MPC_SITES["F51"]  # the file's position, not the code's
    assert b.site == Site(-30.25, -70.5, 2400.0)  # 247 (roving) has no coordinates in the list: the file's
    assert c.site.lat_deg == pytest.approx(-30.25, abs=1e-10) and c.site.h_m == pytest.approx(1200.0, abs=1e-6)
    assert c.site.lon_deg == pytest.approx(-109.5, abs=1e-10)
    assert r.rejected == {"space_based_observer": 1, "unsupported_observer": 1}
    # The user's table wins over the file's own position.
    mine = {"F51": Site(20.0, -156.0, 3000.0)}
    assert read_ades_text(ROVING.format(x=x, y=y, z=z), sites=mine).observations[0].site == mine["F51"]


def test_geodetic_from_ecef_round_trip_near_the_poles():
    for lat in (-89.9, -60.0, 0.0, 45.0, 80.0, 89.99):
        x, y, z = geodetic_to_ecef_km(lat, 123.0, 2500.0)
        s = geodetic_from_ecef(x, y, z)
        assert s.lat_deg == pytest.approx(lat, abs=1e-11) and s.h_m == pytest.approx(2500.0, abs=1e-6)


def test_tdm_comment_site_wins_over_a_code_of_the_same_name(tmp_path):
    """A TDM whose station is named like an MPC code but states its own COMMENT SITE: the file's site
    is used (it says where these observations were made); the user's --sites table wins over both."""
    own = Site(10.0, 20.0, 30.0)
    from hpgm_ros.formats import Observation

    o = Observation(epoch_utc=parse_epoch("2024-01-01T00:00:00"), kind="radec", z_rad=(1.0, 0.2),
                    sigma_rad=(5e-6, 5e-6), site=own, station="F51", frame="ICRF")
    text = write_tdm([o])
    back = read_tdm_text(text).observations[0]
    assert back.site == own != MPC_SITES["F51"]
    mine = Site(-5.0, 7.0, 1.0)
    assert read_tdm_text(text, sites={"F51": mine}).observations[0].site == mine
    no_comment = "\n".join(ln for ln in text.splitlines() if not ln.startswith("COMMENT SITE"))
    assert read_tdm_text(no_comment).observations[0].site == MPC_SITES["F51"]  # no own site: the code
    p = tmp_path / "a.tdm"
    p.write_text(no_comment.replace("PARTICIPANT_1 = F51", "PARTICIPANT_1 = 250"))
    r = read_observations(p, require=False)
    assert r.rejected == {"no_fixed_site": 1} and "Hubble" in r.problems[0].detail
