"""The multi-object, multi-site scenario (scenarios.multi) and ``scenario multi --json``."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION
from hpgm_ros.commands import scenario as scenario_cmd
from hpgm_ros.scenarios.multi import SITES, TEIDE, build_multi_scenario
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel


@pytest.fixture(scope="module")
def clean():
    return build_multi_scenario(seed=1)


@pytest.fixture(scope="module")
def cluttered():
    return build_multi_scenario(seed=1, clutter_rate=2.0)


def test_objects_sites_and_epoch_order(clean):
    assert set(clean.labels) == {"nrho", "butterfly", "l2"}
    assert clean.sites == {"college_station": COLLEGE_STATION, "teide": TEIDE}
    t = [b.t_s for b in clean.batches]
    assert t == sorted(t) and len(set(t)) == len(t)          # one batch per sensor epoch, interleaved
    sites = [b.site_name for b in clean.batches]
    assert {"college_station", "teide"} <= set(sites)
    # the two sites alternate where their passes overlap (Teide at +20 min)
    overlap = [b.site_name for b in clean.batches if 8.5 * 3600 < b.t_s < 13.0 * 3600]
    assert all(a != b for a, b in zip(overlap, overlap[1:], strict=False))
    for b in clean.batches:
        assert all(m.t_s == b.t_s and m.site == b.site for m in b.measurements)
        assert None not in b.labels and len(set(b.labels)) == len(b.labels)   # no clutter, one per object
    counts = {lab: sum(lab in b.labels for b in clean.batches) for lab in clean.labels}
    assert all(c >= 25 for c in counts.values()), counts


def test_true_detections_fit_the_truth_from_their_own_site(clean):
    res = []
    for b in clean.batches:
        sensor = AzElModel(b.site, clean.model)
        for m, lab in zip(b.measurements, b.labels, strict=True):
            res.append(sensor.residual(m.z, sensor.predict(clean.truth_eci(lab, b.t_s), b.t_s)) / m.sigma_rad)
    res = np.array(res)
    assert np.all(np.abs(res) < 6.0)
    assert 0.8 < res.std() < 1.2                               # 1.5 arcsec noise, ~200 draws
    assert clean.batches[0].measurements[0].sigma_az_rad == pytest.approx(1.5 * ARCSEC_RAD)


def test_clutter_rate_and_field_of_view(cluttered):
    n_true = sum(b.n_true for b in cluttered.batches)
    n_false = sum(len(b.measurements) - b.n_true for b in cluttered.batches)
    # Poisson(2 * n_true) in total: within 5 sigma
    assert abs(n_false - 2.0 * n_true) < 5.0 * math.sqrt(2.0 * n_true)
    w = math.radians(cluttered.fov_half_width_deg)
    for b in cluttered.batches:
        sensor = AzElModel(b.site, cluttered.model)
        centres = np.array([sensor.predict(cluttered.truth_eci(lab, b.t_s), b.t_s) for lab in set(b.labels) - {None}])
        for m, lab in zip(b.measurements, b.labels, strict=True):
            if lab is None:   # inside the field of view of one of the batch's objects
                d = sensor.residual(m.z, centres)
                assert np.any((np.abs(d[:, 0] * np.cos(centres[:, 1])) <= w * 1.0001) & (np.abs(d[:, 1]) <= w))
    # the same seed draws the same true detections whatever the clutter (independent streams)
    clean = build_multi_scenario(seed=1)
    z_clean = {(b.t_s, lab): m.z for b in clean.batches for m, lab in zip(b.measurements, b.labels, strict=True)}
    z_clut = {(b.t_s, lab): m.z for b in cluttered.batches for m, lab in zip(b.measurements, b.labels, strict=True) if lab}
    assert z_clean.keys() == z_clut.keys()
    assert all(np.array_equal(z_clean[k], z_clut[k]) for k in z_clean)
    d = cluttered.clutter_density(np.array([0.0, math.pi / 3]))
    assert d[0] == pytest.approx(2.0 / (2 * w) ** 2) and d[1] == pytest.approx(d[0] / 2)


def test_validation_and_site_table():
    with pytest.raises(ValueError):
        build_multi_scenario(clutter_rate=-1.0)
    with pytest.raises(ValueError):
        build_multi_scenario(sites=("mauna_kea",))
    with pytest.raises(ValueError):
        build_multi_scenario(objects=("nrho", "nrho"))
    three = build_multi_scenario(sites=("college_station", "teide", "siding_spring"), horizon_hours=6.0)
    assert "siding_spring" in SITES and set(three.sites) == {"college_station", "teide", "siding_spring"}


def _cli(capsys, *args) -> str:
    parser = argparse.ArgumentParser()
    scenario_cmd.add_arguments(parser)
    capsys.readouterr()
    assert scenario_cmd.run(parser.parse_args(list(args))) == 0
    return capsys.readouterr().out


def test_scenario_multi_json_and_paper_json_unchanged(capsys):
    d = json.loads(_cli(capsys, "multi", "--json", "--seed", "1", "--clutter-rate", "0.5"))
    ref = build_multi_scenario(seed=1, clutter_rate=0.5).summary()
    assert d == json.loads(json.dumps(ref))
    assert d["name"] == "multi" and len(d["sites"]) >= 2 and len(d["objects"]) >= 3
    labels = [o["label"] for b in d["batches"] for o in b["observations"]]
    assert labels.count(None) == d["n_false"] > 0
    assert json.loads(_cli(capsys, "nrho", "--json")) == json.loads(json.dumps(build_scenario("nrho").summary()))


def test_scenario_multi_text(capsys):
    text = _cli(capsys, "multi", "--seed", "2")
    assert text.startswith("scenario multi:") and "teide" in text and "college_station" in text
