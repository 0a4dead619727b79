"""Real astrometry: Chang'e 5-T1's Long March 3C stage (2014-065B), 111 MPC observations of
2022 January 15-20 from 9 observatories (examples/change5t1/, provenance in its README), read straight
from the MPC 80-column file with the built-in observatory codes and the default weighting.

Fit on the first 2 nights (23 observations), predict the 88 observations of the 4 later nights:
per night, the mean observed-minus-predicted vector against the predicted covariance of that mean
(the prediction's own variance, ~the same for every observation of a night, plus the observations'
noise / n) gives a chi-square(2) value; their sum over the nights must lie below the chi-square(8)
0.999 quantile (approximate: the nights share the one estimation error). The fit itself passes its
checks with every observation used. The follow-up ephemeris (``--ephemeris-for``) for the station of
the first observation of Jan 18, at its epoch, repeats that prediction and has the object above the
horizon.
"""
from __future__ import annotations

import contextlib
import io
import json
import pathlib
from collections import defaultdict

import numpy as np
from scipy.stats import chi2 as chi2_dist

from hpgm_ros import cli
from hpgm_ros.formats import read_observations

DATA = pathlib.Path(__file__).resolve().parents[1] / "examples" / "change5t1" / "astrometry.txt"


def _split(tmp_path, before: str):
    """The MPC file cut at a UTC date (comment lines kept in both halves)."""
    lines = DATA.read_text().splitlines(keepends=True)
    first = {o.line for o in read_observations(DATA).observations if str(o.epoch_utc) < before}
    a, b = tmp_path / "first.txt", tmp_path / "rest.txt"
    a.write_text("".join(ln for i, ln in enumerate(lines, 1) if ln.startswith("#") or i in first))
    b.write_text("".join(ln for i, ln in enumerate(lines, 1) if ln.startswith("#") or i not in first))
    return a, b


def test_first_two_nights_predict_the_later_ones(tmp_path):
    first, rest = _split(tmp_path, "2022-01-17")
    target = min((o for o in read_observations(rest).observations if str(o.epoch_utc) >= "2022-01-18"),
                 key=lambda o: o.epoch_utc)
    when = str(target.epoch_utc)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = cli.main(["track", str(first), "--particles", "2000", "--seed", "0", "--predict", str(rest),
                         "--ephemeris-for", target.station, "--from", when, "--to", when, "--json"])
    doc = json.loads(out.getvalue().strip().splitlines()[-1])
    assert code == 0 and doc["fit_ok"], doc["fit_problems"]
    assert doc["n_used"] == 23 and doc["n_refused"] == {}
    assert max(doc["rms_arcsec"].values()) < 1.0
    nights = defaultdict(list)
    for p in doc["predictions"]:
        nights[p["utc"][:10]].append(p)
    assert sorted(nights) == ["2022-01-17", "2022-01-18", "2022-01-19", "2022-01-20"]
    obs_sigma = {str(o.epoch_utc): o for o in read_observations(rest).observations}
    total = 0.0
    for _day, ps in nights.items():
        m = np.array([[p["dra_cosdec_arcsec"], p["ddec_arcsec"]] for p in ps]).mean(axis=0)
        pred = np.array([[p["sigma_ra_cosdec_arcsec"], p["sigma_dec_arcsec"]] for p in ps]) ** 2
        noise = np.array([(o.sigma_rad / 4.84813681109536e-06) ** 2 for o in (obs_sigma[p["utc"]] for p in ps)])
        var = pred.mean(axis=0) + noise.mean(axis=0) / len(ps)
        total += float(np.sum(m**2 / var))
    assert total <= chi2_dist.ppf(0.999, 2 * len(nights)), total
    # the follow-up ephemeris for that station at that observation's epoch is the same prediction, and
    # the object was above the observer's horizon
    (row,) = doc["ephemeris"]["rows"]
    (pred,) = [p for p in doc["predictions"] if p["utc"] == when and p["stn"] == target.station]
    assert row["utc"] == when
    assert abs(row["ra_deg"] - pred["ra_deg"]) < 1e-9 and abs(row["dec_deg"] - pred["dec_deg"]) < 1e-9
    assert abs(row["sigma_dec_arcsec"] / pred["sigma_dec_arcsec"] - 1.0) < 1e-6 and row["elevation_deg"] > 0.0
