"""The catalog (tracking.catalog): site table, batching, one session per track, persistence and resume."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from hpgm_ros.analysis.experiment import build_config
from hpgm_ros.astro.frames import Site
from hpgm_ros.formats.sites import parse_site_table
from hpgm_ros.scenarios.multi import SITES, build_multi_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.tracking.catalog import Catalog, match_site
from hpgm_ros.tracking.persistence import JournalEntry, PersistenceError
from hpgm_ros.tracking.tracks import SessionTrack

N_BATCHES = 8


@pytest.fixture(scope="module")
def scenario():
    return build_multi_scenario(seed=2)


@pytest.fixture(scope="module")
def cfg():
    return build_config("hpgm", 300, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})


def _sites(sc):
    return {n: SITES[n] for n in sc.sites}


def _feed(cat, batches):
    for b in batches:
        for m in b.measurements:
            assert cat.submit(m).accepted
        cat.flush()


def _means(cat):
    return {s.id: (s.status, s.n_associated, s.score, np.r_[s.mean_position_km, s.mean_velocity_km_s])
            for s in cat.summaries()}


def test_site_table_json_yaml_and_refusals():
    sites, frames = parse_site_table('{"a": {"lat_deg": 10, "lon_deg": 20, "h_m": 5}, "b": [1, 2, 3]}')
    assert sites == {"a": Site(10.0, 20.0, 5.0), "b": Site(1.0, 2.0, 3.0)} and frames == {"a": "a_enu", "b": "b_enu"}
    ys, yf = parse_site_table("teide: {lat_deg: 28.3, lon_deg: -16.51, h_m: 2390, frame_id: tf}\n")
    assert ys["teide"] == Site(28.3, -16.51, 2390.0) and yf == {"teide": "tf"}
    for bad in ("{}", "[1, 2]", '{"a": {"lat_deg": 95, "lon_deg": 0}}', '{"a": {"lat": 1, "lon_deg": 0}}', "a: [1]"):
        with pytest.raises(ValueError):
            parse_site_table(bad)
    assert match_site(sites, Site(10.0, 20.0 + 360.0 - 360.0, 5.0), 1e-6) == "a"
    assert match_site(sites, Site(10.0, 20.001, 5.0), 1e-6) is None
    assert match_site(sites, None, 1e-6) is None


def test_unknown_site_and_old_batches_are_refused(scenario, cfg):
    cat = Catalog(cfg, scenario.model, _sites(scenario), seed=1)
    m = scenario.batches[0].measurements[0]
    r = cat.submit(AnglesMeasurement(m.t_s, m.z, m.sigma_rad, site=Site(0.0, 0.0, 0.0)))
    assert r.status == "refused" and r.reason == "site" and cat.refused == {"site": 1}
    r = cat.submit(AnglesMeasurement(m.t_s, m.z, m.sigma_rad))   # no site at all
    assert r.reason == "site"
    _feed(cat, scenario.batches[1:3])
    assert cat.submit(m).reason == "old"
    assert cat.submit(scenario.batches[3].measurements[0]).accepted
    assert cat.submit(scenario.batches[3].measurements[0]).status == "duplicate"
    for s in cat.summaries():   # every track says what its session's model monitor says
        assert s.monitor is not None and s.monitor["status"] in ("ok", "model_mismatch", "maneuver")
        assert s.monitor == cat.manager.get(s.id).estimator.session.monitor_status()
    assert cat.summaries()
    cat.close()


def test_batches_group_one_site_and_epoch(scenario, cfg):
    cat = Catalog(cfg, scenario.model, _sites(scenario), seed=1)
    b0, b1 = scenario.batches[0], scenario.batches[1]
    for m in list(b1.measurements) + list(b0.measurements):    # later epoch first: reordered
        cat.submit(m)
    assert sorted(len(b.entries) for b in cat.pending) == sorted([len(b0.measurements), len(b1.measurements)])
    res = cat.flush()
    assert [r.report.t_s for r in res] == [b0.t_s, b1.t_s]
    assert [r.site_name for r in res] == [b0.site_name, b1.site_name]
    cat.close()


def test_catalog_equals_the_offline_manager_and_resumes_exactly(scenario, cfg, tmp_path):
    """A catalog stopped after N batches and restarted from its state_dir ends with the tracks,
    ids and estimates (bit for bit: the saved generator states) of one run without a stop."""
    batches = scenario.batches[:N_BATCHES + 3]
    ref = Catalog(cfg, scenario.model, _sites(scenario), seed=5)
    _feed(ref, batches)
    want = _means(ref)
    assert len(want) >= 3 and sum(v[0] == "confirmed" for v in want.values()) == 3
    assert all(isinstance(t.estimator, SessionTrack) for t in ref.manager.live())

    d = str(tmp_path / "state")
    a = Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    _feed(a, batches[:N_BATCHES])
    with pytest.raises(PersistenceError):                    # one process per state_dir
        Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    a.close()
    doc = json.loads(open(os.path.join(d, "catalog.json")).read())
    assert doc["n_updates"] == N_BATCHES and {t["id"] for t in doc["tracks"]} == set(os.listdir(os.path.join(d, "tracks")))
    b = Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    assert b.resumed_from["batches"] == N_BATCHES
    _feed(b, batches[N_BATCHES:])
    got = _means(b)
    b.close()
    assert set(got) == set(want)
    for tid, (status, n, score, x) in want.items():
        assert got[tid][:3] == (status, n, score)       # the prediction generators are resumed too
        np.testing.assert_array_equal(got[tid][3], x)


def test_pending_observations_survive_a_crash(scenario, cfg, tmp_path):
    """Observations accepted but not yet batched are in catalog.journal (with their site) and are
    batched again after a restart."""
    d = str(tmp_path / "state")
    a = Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    _feed(a, scenario.batches[:3])
    pending = scenario.batches[3]
    for m in pending.measurements:
        a.submit(m)
    a.close()                                               # "crash": the batch was never processed
    lines = open(os.path.join(d, "catalog.journal")).read().splitlines()
    entries = [JournalEntry.from_json(json.loads(ln.split("\t")[0])) for ln in lines[1:]]
    assert len(entries) == len(pending.measurements)
    assert all(e.measurement().site == pending.site for e in entries)
    b = Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    assert sum(len(x.entries) for x in b.pending) == len(pending.measurements)
    res = b.flush()
    assert len(res) == 1 and res[0].report.t_s == pending.t_s
    b.close()


def test_a_deleted_track_leaves_no_files(scenario, cfg, tmp_path):
    d = str(tmp_path / "state")
    cat = Catalog(cfg, scenario.model, _sites(scenario), seed=5, state_dir=d)
    b = scenario.batches[2]
    far = [AnglesMeasurement(b.t_s, (m.z[0] + 0.5, m.z[1]), m.sigma_rad, site=m.site) for m in b.measurements[:1]]
    for m in far:
        cat.submit(m)
    cat.flush()
    (tid,) = [t.id for t in cat.manager.live()]
    assert os.listdir(os.path.join(d, "tracks")) == [tid]
    # never seen again (observations 1 rad away start tracks of their own): deleted once its last
    # N = 4 opportunities hold fewer than M = 3 hits
    for k in range(6):
        t = b.t_s + 2400.0 * (k + 1)
        site = b.site
        cat.submit(AnglesMeasurement(t, (far[0].z[0] + 1.0, far[0].z[1]), far[0].sigma_rad, site=site))
        cat.flush()
    assert tid not in {t.id for t in cat.manager.live()}
    assert tid not in os.listdir(os.path.join(d, "tracks"))
    cat.close()


def test_a_state_dir_written_with_other_gaussian_mode_settings_is_refused_or_set_aside(scenario, cfg, tmp_path):
    from hpgm_ros.tracking.catalog import CatalogConfig, catalog_fingerprint
    from hpgm_ros.tracking.gaussian_mode import GaussianModeConfig

    d = str(tmp_path / "cat")
    base = CatalogConfig()
    a = Catalog(cfg, scenario.model, _sites(scenario), config=base, seed=5, state_dir=d)
    _feed(a, scenario.batches[:1])
    fp = a.fingerprint
    a.close()
    assert fp == catalog_fingerprint(cfg, a.sensor, GaussianModeConfig()) and fp.startswith("v2:")
    changed = [GaussianModeConfig(enabled=False), GaussianModeConfig(enter_after=3),
               GaussianModeConfig(gate_probability=0.999), GaussianModeConfig(particles=500)]
    assert len({catalog_fingerprint(cfg, a.sensor, g) for g in changed} | {fp}) == 5
    for g in changed:
        with pytest.raises(PersistenceError, match="Gaussian-mode"):
            Catalog(cfg, scenario.model, _sites(scenario), config=CatalogConfig(gaussian=g), seed=5, state_dir=d)
    b = Catalog(cfg, scenario.model, _sites(scenario), config=base, seed=5, state_dir=d)   # the same settings resume
    assert b.resumed_from is not None and b.resumed_from["batches"] == 1
    b.close()
    c = Catalog(cfg, scenario.model, _sites(scenario), config=CatalogConfig(gaussian=changed[3]), seed=5,
                state_dir=d, on_mismatch="fresh")
    assert c.resumed_from is None and not c.manager.tracks
    assert any(n.startswith("catalog.json.mismatch-") for n in os.listdir(d))
    c.close()
