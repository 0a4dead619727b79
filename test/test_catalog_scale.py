"""The catalog at scale: Gaussian mode of confirmed tracks, per-track work through an executor, bench catalog."""
from __future__ import annotations

import json
import math
import pickle
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
import pytest

from hpgm_ros.analysis.catalog_load import (
    CATALOG_BENCH_KEYS,
    load_batches,
    load_sites,
    match_tracks,
    run_catalog_load,
)
from hpgm_ros.analysis.experiment import build_config
from hpgm_ros.astro.frames import FrameModel
from hpgm_ros.filters.stages import StepInfo
from hpgm_ros.tracking.catalog import Catalog, CatalogConfig
from hpgm_ros.tracking.gaussian_mode import GAUSSIAN_REASON, GaussianModeConfig, gaussian_eligible
from hpgm_ros.tracking.monitor import MonitorVerdict
from hpgm_ros.tracking.tracks import TrackManagerConfig

PARTICLES = 300


class PickleExecutor:
    """Every item and result through pickle, as to and from a Dask worker (in this process)."""

    workers = 1

    def __init__(self):
        self.n_items = 0

    def map(self, fn, items):
        self.n_items += len(items)
        return [pickle.loads(pickle.dumps(fn(pickle.loads(pickle.dumps(x))))) for x in items]


def _catalog_run(executor=None, objects=2, sites=2, minutes=5, gaussian=None, keep=False):
    model = FrameModel()
    table = load_sites(sites)
    batches, _ = load_batches(objects, table, 60.0, minutes, 1, model)
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0), gaussian=gaussian or GaussianModeConfig())
    cat = Catalog(cfg, model, table, config=ccfg, seed=3, executor=executor)
    for _t, _n, ms, _lab in batches:
        for m in ms:
            cat.submit(m)
        cat.flush()
    out = [(tr.id, tr.status, tr.estimator.state.mixture.moment_match(), tr.estimator.filter.n_gaussian,
            [r.info.stage for r in tr.estimator.session.history]) for tr in cat.manager.live()]
    live = cat.manager.live()
    cat.close()
    return (out, live, batches) if keep else out


@pytest.fixture(scope="module")
def serial_catalog():
    return _catalog_run(keep=True)


@pytest.fixture(scope="module")
def serial_run(serial_catalog):
    return serial_catalog[0]


# ------------------------------------------------------------------------------------------ eligibility
@dataclass
class _Rec:
    info: StepInfo
    monitor: MonitorVerdict | None = None


def _rec(refined=None, reason="", k=1, status="ok"):
    return _Rec(StepInfo(0.0, 1, "pgm1", k, 0.0, refined=refined, refine_reason=reason),
                MonitorVerdict(status, 0.0, 1.0, 1))


def test_gaussian_mode_starts_only_after_refined_single_gaussian_updates_with_the_monitor_ok():
    cfg = GaussianModeConfig(enter_after=2)
    assert not gaussian_eligible([_rec(True)], cfg)                       # one is not enough
    assert gaussian_eligible([_rec(True), _rec(True)], cfg)
    assert not gaussian_eligible([_rec(True), _rec(False, "chi2 not quadratic")], cfg)   # the last fit refused
    assert not gaussian_eligible([_rec(True), _rec(True, k=2)], cfg)      # two components
    assert not gaussian_eligible([_rec(True), _rec(True, status="model_mismatch")], cfg)
    # a thinned update (no fit ran) neither breaks nor makes the run; the last fit decides
    assert gaussian_eligible([_rec(True), _rec(None, "thinned (70 observations: refit every 2th)")], cfg)
    assert not gaussian_eligible([_rec(False, "x"), _rec(None, "thinned (70)"), _rec(None, "thinned (71)")], cfg)
    assert gaussian_eligible([_rec(True), _rec(None, GAUSSIAN_REASON)], cfg)
    assert not gaussian_eligible([_rec(True), _rec(True)], replace(cfg, enabled=False))
    with pytest.raises(ValueError):
        GaussianModeConfig(enter_after=0)


# ------------------------------------------------------------------------------------------ the mode itself
def test_confirmed_tracks_run_gaussian_updates_and_the_catalog_keeps_its_tracks(serial_run):
    assert [s for _, s, *_ in serial_run] == ["confirmed"] * 2
    for _, _, _, n_gauss, stages in serial_run:
        assert n_gauss >= 3                       # the later updates of every track are Gaussian ...
        assert stages[:2] == ["pgm2", "pgm2"]     # ... never the initiation
        assert stages.count("ukf") == n_gauss


def test_a_gaussian_mode_track_returns_to_particles_when_the_gaussian_misses_the_observation(serial_catalog):
    _, live, batches = serial_catalog
    tr = live[0]
    filt, session = tr.estimator.filter, tr.estimator.session
    returns = filt.n_returns
    st = session.state
    assert filt.is_gaussian_state(st) and st.particles.shape[0] == filt.gaussian.particles
    good = batches[-1][2][0]
    nxt = replace(good, t_s=good.t_s + 60.0, z=np.asarray(good.z))
    # a Gaussian-mode state, the prediction carried to the next minute: an observation 20 arcsec off
    mean_p, cov_p, _ = filt.predicted_gaussian(st, nxt.t_s)
    z_hat = filt.sensor_for(nxt).predict(mean_p, nxt.t_s)
    off = replace(nxt, z=np.asarray(z_hat) + np.array([0.0, 20.0 / 206264.8]))
    on = replace(nxt, z=np.asarray(z_hat))
    rng = np.random.default_rng(0)
    filt.allow_gaussian = True
    new, info = filt.update(st, on, rng)
    assert info.stage == "ukf" and info.refine_reason == GAUSSIAN_REASON and info.gate_d2 < 1.0
    assert len(new.history) == len(st.history) + 1
    new, info = filt.update(st, off, rng)
    assert info.stage == "pgm1" and info.gate_d2 > 18.4      # the particle stage, from the Gaussian resampled
    assert new.particles.shape[0] == PARTICLES and filt.n_returns == returns + 1
    # the monitor's reaction (process noise raised) sends the update to particles too
    session.monitor.q_km2_s3 = 1e-12
    new, info = filt.update(st, on, rng)
    assert info.stage == "pgm1" and filt.n_returns == returns + 2
    session.monitor.q_km2_s3 = 0.0
    # a second attempt at the same observation (the session's reaction to the first) is a particle update
    new, info = filt.update(st, on, rng)
    assert info.stage == "pgm1" and filt.n_returns == returns + 3
    other = replace(on, z=np.asarray(z_hat) + np.array([0.0, 1.0 / 206264.8]))
    new, info = filt.update(st, other, rng)
    assert info.stage == "ukf" and info.gate_innovation is not None and info.gate_sigma_rad > 0.0


def test_catalog_load_keeps_the_single_target_precision_and_consistency():
    doc = run_catalog_load(2, 2, 60.0, 5, particles=PARTICLES, reference_objects=2, warmup_min=2)
    assert set(CATALOG_BENCH_KEYS) <= set(doc)
    d = doc["details"]
    assert doc["confirmed_tracks"] == 2 and doc["consistent_tracks"] == 2
    assert d["gaussian_updates"] > 0 and len(d["sigma_ratios"]) == 2
    assert d["objects_tracked"] == 2 and d["duplicate_tracks"] == 0 and d["mixed_tracks"] == 0
    assert d["particle_mode_tracks"] == 0 and d["process_noise_tracks"] == 0   # both end in Gaussian mode
    assert all(0.95 <= r <= 1.05 for r in d["sigma_ratios"]), d["sigma_ratios"]
    assert doc["latency_p50_s"] <= doc["latency_p99_s"] and doc["keeps_up"] == (doc["wall_s_per_min"] <= 60.0)


# ------------------------------------------------------------------------------------------ executors
def test_per_track_work_through_pickles_gives_the_serial_catalog_bit_for_bit(serial_run):
    ex = PickleExecutor()
    par = _catalog_run(ex)
    assert ex.n_items > 0
    assert [(a[0], a[1], a[3], a[4]) for a in par] == [(a[0], a[1], a[3], a[4]) for a in serial_run]
    for a, b in zip(par, serial_run, strict=True):
        assert np.array_equal(a[2][0], b[2][0]) and np.array_equal(a[2][1], b[2][1])


def _same(par, serial_run):
    assert [(a[0], a[1], a[3], a[4]) for a in par] == [(a[0], a[1], a[3], a[4]) for a in serial_run]
    for a, b in zip(par, serial_run, strict=True):
        assert np.array_equal(a[2][0], b[2][0]) and np.array_equal(a[2][1], b[2][1])


def test_resident_per_track_state_gives_the_serial_catalog_bit_for_bit_and_sends_only_summaries(serial_run):
    from hpgm_ros.tracking.resident import InProcessResidentExecutor, ResidentState

    ex = InProcessResidentExecutor(2)
    par, live, batches = _catalog_run(ex, keep=True)
    _same(par, serial_run)
    assert any(a[3] > 0 for a in par)                      # Gaussian-mode updates ran on the workers too
    states = [tr.estimator.state for tr in live]
    assert all(isinstance(st, ResidentState) and st.resident for st in states)   # clouds never came back here
    assert ex.n_fetches == 0
    # whole estimates sent: the births' priors (and a re-run's), not one per observation as before
    n_obs = sum(len(b[2]) for b in batches)
    assert 0 < ex.n_puts <= n_obs // 3
    assert ex.bytes_back / n_obs < 0.25 * PARTICLES * 6 * 8 + 20000   # far below one cloud per observation
    # every track on one worker, both workers used; held estimates bounded by what this process holds
    assert len({a for _k, a in ex._slots.values()}) == 2
    assert ex.held() <= 3 * len(live) + 4
    # reading a resident estimate fetches it once, and it is the worker's cloud
    st = states[0]
    n = st.n_particles
    assert st.particles.shape == (n, 6) and ex.n_fetches == 1 and not st.resident
    assert len(st.history) == st.n_history


def test_resident_state_with_snapshots_resumes_like_the_serial_catalog(tmp_path):
    from hpgm_ros.tracking.resident import InProcessResidentExecutor

    model = FrameModel()
    table = load_sites(1)
    batches, _ = load_batches(1, table, 60.0, 4, 1, model)
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0))

    def run(d, ex, part):
        cat = Catalog(cfg, model, table, config=ccfg, seed=3, state_dir=str(d), executor=ex)
        for _t, _n, ms, _lab in part:
            for m in ms:
                cat.submit(m)
            cat.flush()
        out = [(tr.id, tr.estimator.state.n_updates, tr.estimator.state.mixture.moment_match()[1])
               for tr in cat.manager.live()]
        cat.close()
        return out

    ex = InProcessResidentExecutor(2)
    half = len(batches) // 2
    run(tmp_path / "r", ex, batches[:half])
    assert ex.full_states and ex.n_fetches == 0          # the snapshots got their clouds with the updates
    par = run(tmp_path / "r", InProcessResidentExecutor(2), batches[half:])   # resumed from the snapshots
    ser = run(tmp_path / "s", None, batches[:half]) and run(tmp_path / "s", None, batches[half:])
    assert [(a, b) for a, b, _ in par] == [(a, b) for a, b, _ in ser] and par
    assert all(np.array_equal(x[2], y[2]) for x, y in zip(par, ser, strict=True))


def test_per_track_work_on_a_two_worker_local_dask_cluster_gives_the_serial_catalog():
    """The Dask transport of the resident executor (kept short: 2 objects, 1 site, 3 minutes; the
    Gaussian-mode work through the same operations is the in-process test's above)."""
    pytest.importorskip("distributed")
    from hpgm_ros.commands.catalog_dask import DaskExecutor
    from hpgm_ros.tracking.resident import ResidentState

    serial = _catalog_run(None, sites=1, minutes=3)
    with DaskExecutor(2) as ex:
        assert ex.workers == 2
        par, live, _ = _catalog_run(ex, sites=1, minutes=3, keep=True)
        assert ex.cpu_s() > 0.0 and len(ex.cpu_by_worker()) == 2
        assert all(isinstance(tr.estimator.state, ResidentState) for tr in live) and ex.n_fetches == 0
        st = live[0].estimator.state
        assert st.particles.shape == (st.n_particles, 6) and ex.n_fetches == 1   # fetched from its worker
    _same(par, serial)


# ------------------------------------------------------------------------------------------ the command
def test_bench_catalog_writes_exactly_its_contract_keys(tmp_path, capsys):
    from hpgm_ros.cli import main

    out, det = tmp_path / "c.json", tmp_path / "d.json"
    assert main(["bench", "catalog", "--objects", "2", "--sites", "1", "--cadence-s", "60", "--minutes", "3",
                 "--particles", "200", "--reference-objects", "0", "--json", str(out), "--details", str(det)]) == 0
    doc = json.loads(out.read_text())
    assert list(doc) == list(CATALOG_BENCH_KEYS)
    assert doc["objects"] == 2 and doc["sites"] == 1 and doc["cadence_s"] == 60.0 and doc["particles"] == 200
    assert doc["workers"] == 1 and isinstance(doc["keeps_up"], bool)
    assert doc["sigma_ratio_to_single_median"] is None          # no reference asked for: not a number, said so
    assert doc["cpu_s_per_min"] > 0 and doc["wall_s_per_min"] > 0 and math.isfinite(doc["latency_p99_s"])
    assert json.loads(det.read_text())["details"]["batches"] == 3
    assert main(["bench", "catalog", "--objects", "0", "--json", str(out)]) == 2


def test_each_object_is_judged_by_its_own_track_and_duplicates_and_mixed_tracks_are_counted():
    # "a" (created first) took 2 detections of object 0 and 5 of object 1; "b" took 9 of object 0:
    # object 0's own track is "b" (not "a", the first matched to ... object 1); "c" duplicates object 1
    labels = {"a": Counter({1: 5, 0: 2}), "b": Counter({0: 9}), "c": Counter({1: 3}), "d": Counter()}
    m = match_tracks(["a", "b", "c", "d"], labels)
    assert m["own"] == {0: "b", 1: "a"}
    assert m["duplicate_tracks"] == 1 and m["mixed_tracks"] == 1 and m["foreign_detections"] == 2
    # ties go to the earliest track; a track that is nobody's majority object's own is a duplicate
    m = match_tracks(["x", "y"], {"x": Counter({2: 4}), "y": Counter({2: 4, 3: 1})})
    assert m["own"] == {2: "x", 3: "y"} and m["duplicate_tracks"] == 1 and m["mixed_tracks"] == 1
