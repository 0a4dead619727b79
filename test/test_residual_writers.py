"""The residual writers (hpgm_ros/formats/residuals.py) on the real Chang'e 5-T1 arc
(examples/change5t1/, provenance in its README): the ADES PSV file reads back with the package's own
ADES reader to the same observations (exact epochs, angles to 1e-9 deg, stations, the sigmas the fit
was given), its residual fields are the rows given; the MPC-style listing has one line per
observation, signs after the values, the unused ones in parentheses with their reason."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.formats import read_observations
from hpgm_ros.formats.residuals import ADES_COLUMNS, write_residuals_ades, write_residuals_mpc

ARC = pathlib.Path(__file__).resolve().parents[1] / "examples" / "change5t1" / "astrometry.txt"


@pytest.fixture(scope="module")
def arc():
    obs = read_observations(ARC).observations
    rng = np.random.default_rng(4)
    rows = []
    for k, _ in enumerate(obs):
        used = k % 17 != 5
        rows.append({"dra_cosdec_arcsec": float(rng.normal(0, 0.7)), "ddec_arcsec": float(rng.normal(0, 0.5)),
                     "sigma_ra_cosdec_arcsec": 1.0 + 0.01 * k, "sigma_dec_arcsec": 1.0, "used": used,
                     "reason": "" if used else "outlier"})
    rows[3]["dra_cosdec_arcsec"] = None       # a residual the fit does not have
    return obs, rows


def test_ades_round_trip(arc, tmp_path):
    obs, rows = arc
    out = tmp_path / "res.psv"
    assert write_residuals_ades(out, obs, rows, orb_id="j2 fit") == len(obs) == 111
    back = read_observations(out)
    assert back.format == "ades-psv" and not back.rejected
    assert len(back.observations) == len(obs)
    for a, b in zip(obs, back.observations, strict=True):
        assert a.epoch_utc == b.epoch_utc and a.station == b.station and b.kind == "radec"
        np.testing.assert_allclose(np.degrees(b.z_rad), np.degrees(a.z_rad), rtol=0, atol=1e-9)
        # rmsRA is of RA cos(Dec): read back as the RA sigma itself, the same as the fit was given
        np.testing.assert_allclose(b.sigma_rad, a.sigma_rad, rtol=1e-5)
        assert b.sigma_time_s == pytest.approx(a.sigma_time_s, rel=1e-5)
    lines = out.read_text().splitlines()
    assert lines[0] == "# version=2022" and lines[1] == "|".join(ADES_COLUMNS)
    cells = [dict(zip(ADES_COLUMNS, ln.split("|"), strict=True)) for ln in lines[2:]]
    for c, r in zip(cells, rows, strict=True):
        assert c["selAst"] == ("A" if r["used"] else "D") and c["orbID"] == "j2 fit"
        if r["dra_cosdec_arcsec"] is None:
            assert c["resRA"] == ""
        else:
            assert float(c["resRA"]) == pytest.approx(r["dra_cosdec_arcsec"], abs=1e-4)
        assert float(c["resDec"]) == pytest.approx(r["ddec_arcsec"], abs=1e-4)
        assert float(c["sigRA"]) == pytest.approx(r["sigma_ra_cosdec_arcsec"], abs=1e-4)
    assert float(cells[0]["rmsRA"]) == pytest.approx(obs[0].sigma_rad[0] * math.cos(obs[0].z_rad[1]) / ARCSEC_RAD,
                                                     rel=1e-5)


def test_mpc_listing(arc, tmp_path):
    obs, rows = arc
    out = tmp_path / "res.txt"
    assert write_residuals_mpc(out, obs, rows, title="WE0913A") == 111
    body = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")]
    assert len(body) == 111
    first = body[0].split()
    assert first[0] == "220115.756030" and first[1] == "J57"      # 2022 01 15.75603, the file's first line
    v = rows[0]["dra_cosdec_arcsec"]
    assert first[2] == f"{abs(v):.2f}{'-' if v < 0 else '+'}"
    unused = [ln for ln, r in zip(body, rows, strict=True) if not r["used"]]
    assert unused and all("(" in ln and ln.rstrip().endswith("outlier") for ln in unused)
    assert "---" in body[3]


def test_rows_must_match(arc, tmp_path):
    obs, rows = arc
    with pytest.raises(ValueError, match="residual rows"):
        write_residuals_ades(tmp_path / "x.psv", obs, rows[:-1])
    assert not (tmp_path / "x.psv").exists()



def test_ades_ra_just_below_360_deg_is_written_inside_0_360(arc, tmp_path):
    """ADES ra lies in [0, 360): a value that rounds to 360.000000000 at 9 decimals is written as 0,
    and reads back as the same direction."""
    import dataclasses

    obs, rows = arc
    o = dataclasses.replace(obs[0], z_rad=np.array([math.radians(360.0 - 1e-11), obs[0].z_rad[1]]))
    out = tmp_path / "wrap.psv"
    assert write_residuals_ades(out, [o], rows[:1]) == 1
    text = out.read_text()
    assert "360.000000000" not in text and "0.000000000" in text
    back = read_observations(out).observations[0]
    assert abs(math.remainder(float(back.z_rad[0]) - float(o.z_rad[0]), 2 * math.pi)) < 1e-12
