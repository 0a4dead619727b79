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


def _catalog_run(executor=None, objects=2, sites=2, minutes=5, gaussian=None, keep=False, manager=None, counts=None):
    model = FrameModel()
    table = load_sites(sites)
    batches, _ = load_batches(objects, table, 60.0, minutes, 1, model)
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0, **(manager or {})),
                         gaussian=gaussian or GaussianModeConfig())
    cat = Catalog(cfg, model, table, config=ccfg, seed=3, executor=executor)
    for _t, _n, ms, _lab in batches:
        for m in ms:
            cat.submit(m)
        cat.flush()
    if counts is not None:   # the manager's counters
        counts.update({k: v for k, v in vars(cat.manager).items() if k.startswith("n_") and isinstance(v, int)})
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
    assert d["gaussian_updates"] > 0 and len(d["sigma_ratios"]) == 2 and d["reference_objects_untracked"] == 0
    assert [r["object"] for r in d["reference_details"]] == [0, 1]
    assert all(0 < r["detections_taken"] <= r["object_detections"] for r in d["reference_details"])
    assert d["objects_tracked"] == 2 and d["duplicate_tracks"] == 0 and d["mixed_tracks"] == 0
    assert d["particle_mode_tracks"] == 0 and d["process_noise_tracks"] == 0   # both end in Gaussian mode
    assert all(0.95 <= r <= 1.05 for r in d["sigma_ratios"]), d["sigma_ratios"]
    # every confirmed track against the bound of its detections; on the referenced ones the figure is the
    # reference's own times the ratio to it (both tracks hold all of their object's detections here)
    a = d["all_tracks_summary"]
    assert a["tracks"] == 2 and len(d["all_tracks"]) == 2 and a["nees_above_22_46"] == 0
    assert 0.95 <= a["sigma_to_crlb"]["min"] <= a["sigma_to_crlb"]["max"] <= 1.15, a
    for r in d["reference_details"]:
        if r["detections_taken"] == r["object_detections"] == r["track_detections"]:
            assert r["sigma_to_crlb"] == pytest.approx(r["ratio"] * r["reference_sigma_to_crlb"], rel=1e-9)
    assert doc["latency_p50_s"] <= doc["latency_p99_s"] and doc["keeps_up"] == (doc["wall_s_per_min"] <= 60.0)


def test_the_all_track_bound_is_the_crlb_of_the_detections_along_the_truth():
    """``detections_bound`` (all objects' truths and STMs propagated together, information referred to
    t = 0) against :func:`~hpgm_ros.analysis.crlb.crlb_covariances` on the same detections (one
    object, two sites, every other epoch; its own truth propagation per interval, the box at the
    first detection's epoch)."""
    from hpgm_ros.analysis.catalog_load import detections_bound, truth_grid
    from hpgm_ros.analysis.crlb import crlb_covariances
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.sensors.measurements import AzElModel

    model = FrameModel()
    table = load_sites(2)
    batches, x0 = load_batches(2, table, 60.0, 6, 4, model)
    epochs = np.array([b[0] for b in batches])
    X, PHI = truth_grid(x0, epochs, model)
    lab = 1
    idx = list(range(1, len(batches), 2))[:5] + [len(batches) - 2]   # a gap, then a later one
    ms = [batches[k][2][batches[k][3].index(lab)] for k in idx]
    assert len({m.site for m in ms}) == 2
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    sensor = AzElModel(next(iter(table.values())), model)   # 1.5 arcsec, the measurements' sigma
    got = detections_bound(lab, idx, ms, idx[-1], X, PHI, epochs, sensor, cfg.prior_box)
    truth = np.stack([propagate_eci(x0[lab:lab + 1], 0.0, float(epochs[k]), model).states_eci[0] for k in idx])
    want = crlb_covariances(truth, epochs[idx], sensor, cfg.prior_box, sites=[m.site for m in ms], dynamics=model)[-1]
    d = np.sqrt(np.diag(want))
    np.testing.assert_allclose(got / np.outer(d, d), want / np.outer(d, d), atol=1e-5)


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


def test_births_from_the_queue_and_their_catch_up_on_workers_give_the_serial_catalog(monkeypatch):
    """One birth per batch for 3 objects: two wait in the pending queue, are born from it and catch up
    on the queued batches; that work (their first PGM-II updates, the catch-up's predictions and
    updates) runs on the resident executor's workers as a batch's own does: the run is the serial
    one bit for bit, no estimate comes back and each is sent once (its prior)."""
    from hpgm_ros.tracking.gaussian_mode import GaussianModeFilter
    from hpgm_ros.tracking.resident import InProcessResidentExecutor

    kw = {"objects": 3, "sites": 1, "minutes": 4, "manager": {"max_births_per_batch": 1}}
    c_ser: dict = {}
    serial = _catalog_run(None, counts=c_ser, **kw)
    calls: list = []   # every filter update asked for (here, or on a worker's copy): primed or not
    take = GaussianModeFilter._take_primed

    def counted(self, *a, **k):
        out = take(self, *a, **k)
        calls.append((id(self), out is not None))
        return out

    monkeypatch.setattr(GaussianModeFilter, "_take_primed", counted)
    ex = InProcessResidentExecutor(2)
    c_par: dict = {}
    par, live, batches = _catalog_run(ex, keep=True, counts=c_par, **kw)
    _same(par, serial)
    assert c_par == c_ser and c_par["n_births_from_queue"] >= 2 and c_par["n_late_detections"] > c_par["n_births_from_queue"]
    assert len(live) == 3 and ex.n_fetches == 0
    assert ex.n_puts == c_par["n_births"]   # one whole estimate per track (its prior)
    here = {id(tr.estimator.filter) for tr in live}   # this process's filters (the workers' are copies)
    mine = [primed for fid, primed in calls if fid in here]
    assert len(mine) == sum(len(b[2]) for b in batches) and all(mine)   # every update computed on a worker


def test_a_real_tracks_alarm_and_audit_statistics_refuse_a_foreign_detection_only(tmp_path, monkeypatch):
    """One object seen from 3 sites (hpgm-refine, 300 particles): against its posterior, the deleted
    residuals of its own detections and the predictive d2 of its next one stay below the chi-square(2)
    quantile of 1 - 1e-6 (27.6), a next detection 30 arcsec off does not; the alarm's test is spent
    once.  A detection at the estimate's own epoch from another site, the alarm's (so not fused into
    the posterior before it), is tested as a new one, not as held in.  After a restart (``state_dir``)
    the confirmed track holds its detections again (its session's refinement history), so its audits
    go on."""
    from hpgm_ros.astro.propagation import propagate_eci
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.measurements import AzElModel

    model = FrameModel()
    table = load_sites(3)
    batches, x0 = load_batches(1, table, 60.0, 4, 1, model)
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0))

    def make():
        return Catalog(cfg, model, table, config=ccfg, seed=3, state_dir=str(tmp_path))

    cat = make()
    try:
        for _t, _n, ms, _lab in batches[:-1]:
            for m in ms:
                cat.submit(m)
            cat.flush()
        (tr,) = cat.manager.live("confirmed")
        est = tr.estimator
        assert len(tr.measurements) == tr.n_associated >= 9
        limit = -2.0 * math.log(1e-6)
        d2 = est.audit_d2(tr.measurements, limit=limit, max_out=3)
        assert d2 is not None and np.all(~(d2 > limit)) and np.isfinite(d2).sum() >= 6
        nxt = batches[-1][2][0]
        far = replace(nxt, z=nxt.z + np.array([0.0, 30.0 / 206264.806]))
        for m, refused in ((nxt, False), (far, True)):
            # as after an update with m at which the monitor raised process noise
            est._alarm_prior, est._alarm_measurement = est.state, m
            assert est.take_alarm()
            d2 = est.alarm_d2(list(tr.measurements) + [m], limit=limit, max_out=3)
            assert d2 is not None and bool(d2[-1] > limit) is refused and np.all(~(d2[:-1] > limit))
            assert not est.take_alarm() and est.alarm_d2(tr.measurements) is None   # spent
        # the alarm's detection at the estimate's epoch from another site: not held in (it was not fused)
        last = tr.measurements[-1]
        assert last.t_s == est.state.t_s
        other = next(s for s in table.values() if s != last.site)
        xt = propagate_eci(x0, 0.0, last.t_s, model).states_eci
        z = AzElModel(other, model).predict(xt, last.t_s)[0]
        same = AnglesMeasurement(last.t_s, z, last.sigma_rad, site=other)
        seen = []
        real = type(est)._d2_against

        def spy(self, mean, cov, t_s, ms, held_in, *args):
            seen.append(np.array(held_in))
            return real(self, mean, cov, t_s, ms, held_in, *args)

        monkeypatch.setattr(type(est), "_d2_against", spy)
        got = []
        for m in (same, replace(same, t_s=last.t_s + 1e-6)):   # the same, an instant after the estimate
            est._alarm_prior, est._alarm_measurement = est.state, m
            got.append(est.alarm_d2(list(tr.measurements) + [m], limit=limit, max_out=3))
        monkeypatch.undo()
        n = len(tr.measurements)
        assert [h.tolist() for h in seen] == [[True] * n + [False]] * 2
        assert got[0] is not None and got[1] is not None and np.all(~(got[0] > limit))
        np.testing.assert_allclose(got[0], got[1], rtol=1e-3, atol=1e-3)
        epochs = [m.t_s for m in tr.measurements]
        sites = [m.site for m in tr.measurements]
        audited = tr.audited
        before = est.audit_d2(tr.measurements, limit=limit, max_out=3)
    finally:
        cat.close()
    cat = make()
    try:
        (tr,) = cat.manager.live("confirmed")
        assert [m.t_s for m in tr.measurements] == epochs and tr.audited == audited
        # each detection comes back with the site it was taken from, so its audit is the same one
        assert [m.site for m in tr.measurements] == sites and len(set(sites)) >= 2
        after = tr.estimator.audit_d2(tr.measurements, limit=limit, max_out=3)
        np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-9)
    finally:
        cat.close()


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
    # object 0's own track is "b" (not "a", created first, whose majority is object 1); "c" duplicates object 1
    labels = {"a": Counter({1: 5, 0: 2}), "b": Counter({0: 9}), "c": Counter({1: 3}), "d": Counter()}
    m = match_tracks(["a", "b", "c", "d"], labels)
    assert m["own"] == {0: "b", 1: "a"}
    assert m["duplicate_tracks"] == 1 and m["mixed_tracks"] == 1 and m["foreign_detections"] == 2
    # ties go to the earliest track; a track that is nobody's majority object's own is a duplicate
    m = match_tracks(["x", "y"], {"x": Counter({2: 4}), "y": Counter({2: 4, 3: 1})})
    assert m["own"] == {2: "x", 3: "y"} and m["duplicate_tracks"] == 1 and m["mixed_tracks"] == 1


# ------------------------------------------------------------------------------------------ a lost worker
class _KillDuring:
    """Mixin of an in-process resident executor: worker ``victim`` dies inside the ``at``-th batch that
    carries updates (the other worker of that batch has run its part: a loss mid-batch)."""

    def setup(self, victim: str, at: int):
        self.victim, self.at, self.n_update_runs, self.killed_at = victim, at, 0, None
        return self

    def _run(self, batches):
        if any(op[0] == "update" for ops in batches.values() for op in ops):
            self.n_update_runs += 1
            if self.n_update_runs == self.at:
                self.killed_at = self.n_update_runs
                self.kill(self.victim)
                batches = dict(sorted(batches.items(), key=lambda kv: kv[0] == self.victim))   # victim last
        return super()._run(batches)


def _lossy(workers=2, victim="inproc-0", at=4, local_fallback=True):
    from hpgm_ros.tracking.resident import InProcessResidentExecutor

    cls = type("LossyExecutor", (_KillDuring, InProcessResidentExecutor), {})
    return cls(workers, local_fallback=local_fallback).setup(victim, at)


def _run_tracks(executor=None, state_dir=None, objects=2, sites=2, minutes=5):
    model = FrameModel()
    table = load_sites(sites)
    batches, _ = load_batches(objects, table, 60.0, minutes, 1, model)
    cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
    ccfg = CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0))
    cat = Catalog(cfg, model, table, config=ccfg, seed=3, executor=executor,
                  state_dir=None if state_dir is None else str(state_dir))
    for _t, _n, ms, _lab in batches:
        for m in ms:
            cat.submit(m)
        cat.flush()
    out = {tr.id: {"status": tr.status, "observations": list(tr.observations), "hits": list(tr.hits),
                   "n_updates": tr.estimator.state.n_updates, "records": len(tr.estimator.session.history),
                   "moments": tr.estimator.state.mixture.moment_match(), "events": list(tr.events),
                   "stages": [r.info.stage for r in tr.estimator.session.history],
                   "per_update": [(r.mean, r.cov) for r in tr.estimator.session.history]}
           for tr in cat.manager.live()}
    status = cat.status()
    cat.close()
    return out, status


def _same_custody(got, want):
    """Every track of ``want`` present once, with every observation applied exactly once."""
    assert sorted(got) == sorted(want) and len(got) == len(set(got))
    for tid, w in want.items():
        g = got[tid]
        assert (g["status"], g["observations"], g["hits"], g["n_updates"], g["records"]) == \
            (w["status"], w["observations"], w["hits"], w["n_updates"], w["records"]), tid


def test_a_worker_lost_mid_batch_loses_no_track_and_applies_each_observation_once():
    ex = _lossy(at=3)    # inside the 3rd batch of updates: its tracks' estimates after their 2 PGM-II updates
    got, status = _run_tracks(ex)
    want, _ = _run_tracks(None)
    assert ex.killed_at == 3 and ex.lost == ["inproc-0"] and ex.workers == 1 and ex.n_batches_redone == 1
    _same_custody(got, want)
    hit = [tid for tid, g in got.items() if g["events"]]
    assert hit                                                     # the victim held tracks: they were rebuilt ...
    for tid in hit:
        (ev,) = got[tid]["events"]
        assert ev["event"] == "worker_lost" and ev["worker"] == "inproc-0" and ev["rebuilt_from"] == "mixture"
        assert "rebuilt from the last committed mixture" in ev["message"] and "approximation" in ev["message"]
    assert status["workers_lost"] == 1 and status["workers"] == 1
    assert status["tracks_rebuilt_mixture"] == len(hit) and status["tracks_rebuilt_full"] == 0
    assert "inproc-0" in status["last_worker_loss"]
    # ... from their mixture only: consistent with the uninterrupted run at every later update, not identical
    for tid in hit:
        k = got[tid]["events"][0]["estimate_update"]              # the estimate rebuilt: after update k
        pairs = list(zip(got[tid]["per_update"], want[tid]["per_update"], strict=True))
        assert all(np.array_equal(m, m0) for (m, _), (m0, _) in pairs[:k])   # before the loss: the serial run's
        d2 = []
        for (m, P), (m0, P0) in pairs[k:]:
            d = m - m0
            d2.append(float(d @ np.linalg.solve(P0, d)))
            r = np.sqrt(np.diag(P) / np.diag(P0))
            assert np.all((r > 0.5) & (r < 2.0)), r
        assert d2[0] > 1e-6                                        # the update from the re-drawn cloud differs ...
        assert max(d2) < 22.46, d2                                 # ... within the estimate's own spread (chi2(6) 0.999)
    for tid in set(got) - set(hit):                                # the survivor's tracks: the serial run's
        assert np.array_equal(got[tid]["moments"][0], want[tid]["moments"][0])
    assert "inproc-0" not in ex.stores


def test_a_worker_lost_with_snapshots_rebuilds_from_the_full_state_and_the_run_is_the_serial_one(tmp_path):
    ex = _lossy(at=4)
    got, status = _run_tracks(ex, state_dir=tmp_path / "lossy")
    want, _ = _run_tracks(None, state_dir=tmp_path / "serial")
    assert ex.full_states and ex.lost == ["inproc-0"]
    _same_custody(got, want)
    hit = [tid for tid, g in got.items() if g["events"]]
    assert hit and status["tracks_rebuilt_full"] == len(hit) and status["tracks_rebuilt_mixture"] == 0
    for tid in hit:
        assert [e["rebuilt_from"] for e in got[tid]["events"]] == ["full state"]
        assert "nothing lost" in got[tid]["events"][0]["message"]
    for tid, w in want.items():                                    # bit for bit, the rebuilt tracks included
        assert got[tid]["stages"] == w["stages"]
        assert np.array_equal(got[tid]["moments"][0], w["moments"][0])
        assert np.array_equal(got[tid]["moments"][1], w["moments"][1])


def test_with_every_worker_lost_the_catalog_computes_here_or_fails_loudly(tmp_path):
    from hpgm_ros.tracking.resident import WorkerLost

    got, status = _run_tracks(_lossy(workers=1, at=4), state_dir=tmp_path / "fallback")
    want, _ = _run_tracks(None, state_dir=tmp_path / "serial")
    _same_custody(got, want)                                       # in this process from the 4th update batch on
    assert status["workers"] == 0 and status["workers_lost"] == 1 and status["tracks_rebuilt_full"] >= 1
    for tid, w in want.items():
        assert np.array_equal(got[tid]["moments"][0], w["moments"][0])
    with pytest.raises(WorkerLost, match="local_fallback is off") as err:
        _run_tracks(_lossy(workers=1, at=4, local_fallback=False))
    assert not isinstance(err.value, RuntimeError)                 # a transport failure, not a diverged filter


# ------------------------------------------------------------------------------------------ the monitor's cost
def test_chi2_sf_is_scipys_chi2_sf_bit_for_bit():
    from scipy.stats import chi2

    from hpgm_ros.tracking.monitor import chi2_sf

    xs = [0.0, -1.0, 1e-300, 1e-12, 0.3, 1.0, 2.0, 5.99, 18.42, 33.3, 99.0, 700.0, 1400.0, 1e4, math.inf]
    for dof in (1, 2, 3, 4, 6, 8, 16, 17):
        for x in xs:
            assert chi2_sf(x, dof) == float(chi2.sf(x, dof)), (x, dof)
    assert math.isnan(chi2_sf(math.nan, 3)) and math.isnan(float(chi2.sf(math.nan, 3)))


def test_the_monitors_cheaper_review_gives_every_verdict_of_the_reference_computation(monkeypatch):
    """The catalog run with the monitor's GLR terms cached and chi2.sf by its ufunc, against the same
    run computing both as before (every innovation's terms for every candidate, scipy's chi2.sf):
    every track's every verdict identical (statistics, p-values, statuses, actions)."""
    from dataclasses import asdict

    from scipy.stats import chi2

    from hpgm_ros.tracking import monitor

    def verdicts():
        model = FrameModel()
        table = load_sites(2)
        batches, _ = load_batches(3, table, 60.0, 5, 1, model)
        cfg = build_config("hpgm-refine", PARTICLES, (), {"prior_velocity_km_s": 3.0, "gate_probability": 0.0})
        cat = Catalog(cfg, model, table, config=CatalogConfig(manager=TrackManagerConfig(min_elevation_deg=-90.0)),
                      seed=3)
        for _t, _n, ms, _lab in batches:
            for m in ms:
                cat.submit(m)
            cat.flush()
        out = {tr.id: [repr(asdict(r.monitor)) for r in tr.estimator.session.history] for tr in cat.manager.live()}
        cat.close()
        return out

    fast = verdicts()
    n_glr = sum("'glr_statistic': None" not in v for vs in fast.values() for v in vs)
    reference_glr = monitor.impulse_glr
    monkeypatch.setattr(monitor, "impulse_glr", lambda inns, t_b, terms=None: reference_glr(inns, t_b))
    monkeypatch.setattr(monitor, "chi2_sf", lambda x, dof: float(chi2.sf(x, dof)))
    ref = verdicts()
    assert len(fast) == 3 and n_glr >= 10      # the GLR ran: the cached terms were used
    assert fast == ref
