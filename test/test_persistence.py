"""Persistence of the filter (hpgm_ros.tracking.persistence) and of the tracker node across crashes.

Tiers:

* core, offline: bit-identical resume after a save/load at every point of a 5-update NRHO run
  (also with fused characteristics and the KF-PGM buffer), corrupt/truncated/foreign files,
  config fingerprints, atomic writes (monkeypatched failures and a writer process killed with
  SIGKILL mid-write), the observation journal;
* node, in-process: the start-up policy (corrupt -> quarantined + .prev or prior; other
  configuration -> refused, or fresh with ``state_on_mismatch``), duplicates;
* node, processes: ``python -m hpgm_ros tracker`` killed with SIGKILL between two updates and in
  the middle of one, restarted on the same ``state_file``, fed again; the final snapshot must be
  bit-identical to an uninterrupted run's (same seed), with every observation fused once.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.kfpgm import KFPGMConfig
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking import persistence as P

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N_OBS = 5


@pytest.fixture(scope="module")
def nrho():
    sc = build_scenario("nrho", seed=1)
    return sc, AzElModel(sc.site, sc.model), list(sc.observations)


def _config(**kw) -> FilterConfig:
    kw.setdefault("method", "hpgm")  # the paper's H-PGM unless a test names another
    return FilterConfig(n_particles=kw.pop("n_particles", 1000), pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=50)), **kw)


def _run(cfg, sensor, meas, seed=3, cut=None, tmp_path=None, bounds=None):
    """Run the filter over ``meas``; with ``cut`` save after that many updates and continue from the file."""
    filt, rng = Filter(cfg, sensor), np.random.default_rng(seed)
    st = filt.initial_state()
    fp = P.config_fingerprint(cfg, sensor)
    for i, m in enumerate(meas):
        if i == cut:
            path = str(tmp_path / f"cut{cut}.state")
            P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, fp, {"k": i}, time.time()))
            del st, rng, filt
            snap = P.load_snapshot(path, fp)
            assert snap.extra == {"k": i}
            st, rng, filt = snap.state, P.rng_from_state(snap.rng_state), Filter(cfg, sensor)
        st, _ = filt.update(st, m, rng, bounds=bounds)
    return st, rng


def _assert_same(a, b):
    assert (a.t_s, a.n_updates, a.characteristics_fused) == (b.t_s, b.n_updates, b.characteristics_fused)
    for name in ("particles", "labels"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None)
        if x is not None:
            assert np.array_equal(x, y), name
    assert (a.mixture is None) == (b.mixture is None)
    if a.mixture is not None:
        for name in ("weights", "means", "covs", "chol", "log_dets"):
            assert np.array_equal(getattr(a.mixture, name), getattr(b.mixture, name)), name
    assert len(a.pending) == len(b.pending)
    for p, q in zip(a.pending, b.pending, strict=True):
        assert p.t_s == q.t_s and np.array_equal(p.z, q.z) and np.array_equal(p.sigma_rad, q.sigma_rad)


# ------------------------------------------------------------------------------- core: resume
@pytest.fixture(scope="module")
def reference(nrho):
    _, sensor, meas = nrho
    return _run(_config(), sensor, meas[:N_OBS])


@pytest.mark.parametrize("cut", [0, 1, 2, 3, 4])
def test_resume_is_bit_identical(nrho, reference, cut, tmp_path):
    """Save after `cut` updates (0 = the prior; 2 = PGM-II -> PGM-I switch), load, continue: identical."""
    _, sensor, meas = nrho
    st, rng = _run(_config(), sensor, meas[:N_OBS], cut=cut, tmp_path=tmp_path)
    ref_st, ref_rng = reference
    assert st.n_updates == N_OBS
    _assert_same(st, ref_st)
    assert rng.bit_generator.state == ref_rng.bit_generator.state


def test_resume_keeps_fused_characteristics(nrho, tmp_path):
    from hpgm_ros.scenarios.bounds import bounds_from_orbit

    sc, sensor, meas = nrho
    bounds = bounds_from_orbit(sc, ("range",))
    cfg = _config(fuse=("range",))
    ref, _ = _run(cfg, sensor, meas[:3], bounds=bounds)
    got, _ = _run(cfg, sensor, meas[:3], cut=1, tmp_path=tmp_path, bounds=bounds)
    assert ref.characteristics_fused and got.characteristics_fused
    _assert_same(got, ref)


def test_resume_keeps_the_kfpgm_buffer(nrho, tmp_path):
    _, sensor, meas = nrho
    cfg = _config(method="kfpgm", kf=KFPGMConfig(3, 2))
    ref, _ = _run(cfg, sensor, meas[:4])
    got, _ = _run(cfg, sensor, meas[:4], cut=2, tmp_path=tmp_path)  # 2 observations buffered, no estimate
    _assert_same(got, ref)
    snap_state = P.decode_snapshot(P.encode_snapshot(P.Snapshot(
        _run(cfg, sensor, meas[:2])[0], {"bit_generator": "PCG64"}, "x"))).state
    assert len(snap_state.pending) == 2 and snap_state.mixture is None


# ------------------------------------------------------------------- core: corrupt and foreign
@pytest.fixture(scope="module")
def snapshot_bytes(reference, nrho):
    _, sensor, _ = nrho
    st, rng = reference
    return P.encode_snapshot(P.Snapshot(st, rng.bit_generator.state, P.config_fingerprint(_config(), sensor)))


@pytest.mark.parametrize("cut", [0, 5, 20, 1000, -33, -1])
def test_truncated_snapshot_is_refused(snapshot_bytes, cut, tmp_path):
    path = tmp_path / "s.state"
    path.write_bytes(snapshot_bytes[:cut])
    with pytest.raises(P.CorruptStateError, match="s.state") as exc:
        P.load_snapshot(str(path))
    assert "too short" in str(exc.value) or "SHA-256" in str(exc.value) or "magic" in str(exc.value)


@pytest.mark.parametrize("where", ["magic", "header", "arrays", "digest"])
def test_flipped_byte_is_refused(snapshot_bytes, where, tmp_path):
    data = bytearray(snapshot_bytes)
    i = {"magic": 2, "header": 40, "arrays": len(data) // 2, "digest": len(data) - 3}[where]
    data[i] ^= 0x10
    path = tmp_path / "s.state"
    path.write_bytes(bytes(data))
    with pytest.raises(P.CorruptStateError, match="magic" if where == "magic" else "SHA-256"):
        P.load_snapshot(str(path))


def _rehash(body: bytes) -> bytes:
    import hashlib

    return body + hashlib.sha256(body).digest()


def test_future_version_and_bad_content_are_refused(snapshot_bytes):
    body = bytearray(snapshot_bytes[:-32])
    body[len(P.MAGIC)] = P.FORMAT_VERSION + 1  # version field, little-endian u32
    with pytest.raises(P.CorruptStateError, match="format version 2"):
        P.decode_snapshot(_rehash(bytes(body)))
    # a consistent checksum over nonsense (a different writer's bug): still refused, clearly
    n0 = len(P.MAGIC) + 12
    hdr = b'{"arrays": [{"name": "particles", "dtype": "|O", "shape": [1], "offset": 0, "nbytes": 8}]}'
    bad = P.MAGIC + bytes(snapshot_bytes[len(P.MAGIC):len(P.MAGIC) + 4]) + len(hdr).to_bytes(8, "little") + hdr
    assert len(bad) == n0 + len(hdr)
    with pytest.raises(P.CorruptStateError, match="unreadable content.*dtype"):
        P.decode_snapshot(_rehash(bad))


def test_fingerprint_detects_configuration_changes(nrho, reference, tmp_path):
    from dataclasses import replace

    from hpgm_ros.astro.frames import FrameModel, Site

    sc, sensor, _ = nrho
    fp = P.config_fingerprint(_config(), sensor)
    assert fp == P.config_fingerprint(_config(), AzElModel(sc.site, sc.model))  # equal configs, equal prints
    others = [P.config_fingerprint(_config(n_particles=1001), sensor),
              P.config_fingerprint(replace(_config(), pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=51))), sensor),
              P.config_fingerprint(_config(fuse=("range",)), sensor),
              P.config_fingerprint(_config(), AzElModel(Site(30.0, -96.339214, 103.8), sc.model)),
              P.config_fingerprint(_config(), AzElModel(sc.site, FrameModel(moon_plane_tilt_rad=0.1)))]
    assert len({fp, *others}) == 6
    st, rng = reference
    path = str(tmp_path / "s.state")
    P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, fp))
    assert P.load_snapshot(path, fp).state.n_updates == N_OBS
    with pytest.raises(P.ConfigMismatchError, match="another configuration"):
        P.load_snapshot(path, others[0])


def test_a_file_of_the_unversioned_fingerprints_is_refused_as_older(reference, nrho, tmp_path):
    """Before the v2 layout the fingerprint was a bare SHA-256 of the flat settings: such a snapshot or
    journal never matches, and the refusal says it is from an older version (not "settings changed")."""
    _, sensor, _ = nrho
    fp = P.config_fingerprint(_config(), sensor)
    assert fp.startswith("v2:")
    old = "d706d47ea34e31903f348df2422a7bd99323600d9fde422d975b7f1e34c40181"  # the flat default's, 41245b2
    st, rng = reference
    path = str(tmp_path / "old.state")
    P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, old))
    with pytest.raises(P.ConfigMismatchError, match="older hpgm_ros .*unversioned.*cannot be resumed"):
        P.load_snapshot(path, fp)
    journal = P.ObservationJournal(str(tmp_path / "old.journal"), old)
    journal.open()
    journal.append(_entry(1))
    journal.close()
    with pytest.raises(P.ConfigMismatchError, match="older hpgm_ros"):
        P.ObservationJournal(str(tmp_path / "old.journal"), fp).load()


# ------------------------------------------------------------------------- core: atomic writes
def test_failed_write_leaves_the_old_file(reference, tmp_path, monkeypatch):
    st, rng = reference
    path = str(tmp_path / "s.state")
    old = P.Snapshot(st, rng.bit_generator.state, "fp", {"gen": 1})
    P.save_snapshot(path, old)
    before = open(path, "rb").read()

    real_fsync = os.fsync

    def failing_fsync(fd):  # the crash point: data written to the temporary file, not yet durable
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space"):
        P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, "fp", {"gen": 2}))
    monkeypatch.setattr(os, "fsync", real_fsync)
    assert open(path, "rb").read() == before
    assert P.load_snapshot(path).extra == {"gen": 1}
    assert [n for n in os.listdir(tmp_path) if P.TMP_MARK in n] == []

    # crash between "old -> .prev" and "temporary -> file": the file is missing, .prev is used
    real_replace, calls = os.replace, []

    def replace_then_die(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:
            raise KeyboardInterrupt("killed")
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace_then_die)
    with pytest.raises(KeyboardInterrupt):
        P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, "fp", {"gen": 3}))
    monkeypatch.setattr(os, "replace", real_replace)
    assert not os.path.exists(path)
    snap, source, problems = P.load_latest(path)
    assert source == path + ".prev" and snap.extra == {"gen": 1} and problems == []


_WRITER = r"""
import sys, numpy as np
from hpgm_ros.tracking import persistence as P
from hpgm_ros.filters.hpgm import FilterState
from hpgm_ros.filters.mixture import GaussianMixture
rng = np.random.default_rng(0)
mix = GaussianMixture(np.ones(6) / 6, rng.normal(size=(6, 6)), np.tile(np.eye(6), (6, 1, 1)))
k = 0
while True:
    k += 1
    st = FilterState(float(k), k, np.full((20000, 6), float(k)), np.zeros(20000, dtype=np.int64), mix)
    P.save_snapshot(sys.argv[1], P.Snapshot(st, rng.bit_generator.state, "fp", {"k": k}))
    print(k, flush=True)
"""


def test_writer_killed_mid_write_leaves_a_valid_snapshot(tmp_path):
    """SIGKILL a process that rewrites a 20000-particle snapshot in a loop, at 3 arbitrary moments."""
    path = str(tmp_path / "s.state")
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    seen = []
    for i in range(3):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, path], env=env, stdout=subprocess.PIPE, text=True)
        try:
            first = int(proc.stdout.readline())  # at least one complete write in this life
            time.sleep(0.013 * (i + 1))  # then kill at a moment unrelated to the write cycle
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=10)
        remaining = proc.stdout.read().split()
        last_done = int(remaining[-1]) if remaining else first
        snap, source, problems = P.load_latest(path)
        k = snap.extra["k"]
        assert problems == [] and k >= last_done - 1 and k <= last_done + 1, (k, last_done, source)
        assert np.all(snap.state.particles == float(k)) and snap.state.n_updates == k
        seen.append(k)
        P.remove_stale_temporaries(path)
    assert [n for n in os.listdir(tmp_path) if P.TMP_MARK in n] == []


# ------------------------------------------------------------------------------ core: journal
def _entry(k: int) -> P.JournalEntry:
    return P.JournalEntry.of(100.0 * k, 1.7e9 + 100.0 * k, AnglesMeasurement(100.0 * k, np.array([0.1 * k, 0.2]),
                                                                            np.array([1e-5, 1e-5])))


def test_journal_round_trip_and_damage(tmp_path):
    path = str(tmp_path / "j")
    j = P.ObservationJournal(path, "fp")
    assert j.load() == []
    j.open()
    assert j.append(_entry(1)) and j.append(_entry(2)) and j.append(_entry(3))
    assert not j.append(_entry(2))  # same content = same id: not appended twice
    j.close()
    back = P.ObservationJournal(path, "fp")
    got = back.load()
    assert [e.obs_id for e in got] == [_entry(k).obs_id for k in (1, 2, 3)]
    assert got[1] == _entry(2) and got[1].measurement().t_s == 200.0
    back.open()
    assert back.remove([_entry(1).obs_id, "nope"]) == 1
    back.close()
    assert [e.obs_id for e in P.ObservationJournal(path, "fp").load()] == [_entry(2).obs_id, _entry(3).obs_id]

    raw = open(path, "rb").read()
    lines = raw.split(b"\n")
    # torn last line (crash during an append): dropped, flagged
    open(path, "wb").write(raw[:-20])
    j2 = P.ObservationJournal(path, "fp")
    assert [e.obs_id for e in j2.load()] == [_entry(2).obs_id] and j2.torn_tail and j2.n_bad_lines == 0
    # an altered line in the middle: skipped, counted
    altered = lines[1].replace(b'"t_s":200.0', b'"t_s":201.0')
    open(path, "wb").write(b"\n".join([lines[0], altered, lines[2], b""]))
    j3 = P.ObservationJournal(path, "fp")
    assert [e.obs_id for e in j3.load()] == [_entry(3).obs_id] and j3.n_bad_lines == 1 and not j3.torn_tail
    # another configuration, or not a journal at all
    open(path, "wb").write(raw)
    with pytest.raises(P.ConfigMismatchError, match="another configuration"):
        P.ObservationJournal(path, "other").load()
    open(path, "wb").write(b"hello\n")
    with pytest.raises(P.CorruptStateError, match="not an hpgm_ros journal"):
        P.ObservationJournal(path, "fp").load()


def test_observation_id_is_content():
    a = P.observation_id(1.7e9, [0.1, 0.2], [1e-5, 1e-5])
    assert a == P.observation_id(1.7e9, np.array([0.1, 0.2]), (1e-5, 1e-5))
    assert a != P.observation_id(1.7e9 + 1e-6, [0.1, 0.2], [1e-5, 1e-5])
    assert a != P.observation_id(1.7e9, [0.1, 0.2 + 1e-15], [1e-5, 1e-5])


# ------------------------------------------------------------------------ node, in-process
def _tracker(ros_context, state_file, namespace="/persist_test", **params):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    base = {"filter.n_particles": 1000, "filter.pgm2.mcmc.n_chains": 50, "seed": 3, "state_file": str(state_file)}
    base.update(params)
    return TrackerNode(context=ros_context, namespace=namespace,
                       parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])


@pytest.fixture()
def saved_run(nrho, tmp_path):
    """A snapshot (+ .prev) of 2 updates written with the tracker's configuration, and that config."""
    pytest.importorskip("rclpy")
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from

    sc, sensor, meas = nrho
    p = {s.name: s.default for s in PARAMETERS}
    p.update({"filter.n_particles": 1000, "filter.pgm2.mcmc.n_chains": 50})
    cfg = filter_config_from(p)
    fp = P.config_fingerprint(cfg, sensor)
    filt, rng = Filter(cfg, sensor), np.random.default_rng(3)
    st = filt.initial_state()
    path = str(tmp_path / "run" / "s.state")
    os.makedirs(os.path.dirname(path))
    for k, m in enumerate(meas[:2], start=1):
        st, _ = filt.update(st, m, rng)
        P.save_snapshot(path, P.Snapshot(st, rng.bit_generator.state, fp, {"published_updates": k}))
    return path, st


def test_node_resumes_and_quarantines_a_corrupt_file(ros_context, saved_run):
    path, st = saved_run
    node = _tracker(ros_context, path)
    try:
        assert node.resumed_from == {"file": path, "update": 2, "t_s": st.t_s}
        _assert_same(node.state, st)
    finally:
        node.destroy_node()
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])  # truncated newest: quarantined, .prev (update 1) used
    node = _tracker(ros_context, path)
    try:
        assert node.resumed_from["file"] == path + ".prev" and node.state.n_updates == 1
        assert "SHA-256" in node.persist_error
        assert any(n.startswith("s.state.corrupt-") for n in os.listdir(os.path.dirname(path)))
        assert not os.path.exists(path)
    finally:
        node.destroy_node()
    open(path + ".prev", "wb").write(b"garbage")  # nothing usable: quarantined, prior
    node = _tracker(ros_context, path)
    try:
        assert node.resumed_from is None and node.state.n_updates == 0 and node.state.t_s is None
        assert "too short" in node.persist_error
        assert any(n.startswith("s.state.prev.corrupt-") for n in os.listdir(os.path.dirname(path)))
    finally:
        node.destroy_node()


def test_node_republishes_the_resumed_estimate_on_the_latched_posterior(ros_context, saved_run):
    """A subscriber that joins after a restart gets the saved estimate before any new observation."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from hpgm_ros.msg import carrier_type, decode_posterior_summary
    from hpgm_ros.nodes.common import LATCHED_QOS

    path, st = saved_run
    node = _tracker(ros_context, path, namespace="/republish_test")
    got = []
    listener = rclpy.create_node("late_listener", context=ros_context)
    listener.create_subscription(carrier_type("PosteriorSummary"), "/republish_test/hpgm/posterior",
                                 got.append, LATCHED_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(listener)
    try:
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.1)
        assert got, "no latched posterior after the resume"
        post = decode_posterior_summary(got[0])
        mean, _ = st.mixture.moment_match()
        assert post.update_index == 2 and post.stage == "pgm2"
        np.testing.assert_allclose(post.mean_position_km, mean[:3], rtol=0, atol=1e-6)
        assert node.history == []  # the republish is not an update of this process
    finally:
        ex.remove_node(listener)
        listener.destroy_node()
        ex.shutdown()
        node.destroy_node()


def test_node_refuses_another_configuration(ros_context, saved_run):
    from hpgm_ros.tracking.persistence import PersistenceError

    path, _ = saved_run
    with pytest.raises(PersistenceError, match="refusing to resume.*state_on_mismatch:=fresh"):
        _tracker(ros_context, path, **{"filter.n_particles": 1200})
    assert os.path.exists(path)  # untouched
    node = _tracker(ros_context, path, **{"filter.n_particles": 1200}, state_on_mismatch="fresh")
    try:
        assert node.resumed_from is None and node.state.n_updates == 0
        names = os.listdir(os.path.dirname(path))
        assert any(n.startswith("s.state.mismatch-") for n in names)
        assert any(n.startswith("s.state.prev.mismatch-") for n in names)
    finally:
        node.destroy_node()


def test_node_counts_duplicates_and_fuses_once(ros_context, nrho, tmp_path):
    from rclpy.executors import SingleThreadedExecutor

    from hpgm_ros.msg import carrier_type, encode_angles_observation
    from hpgm_ros.nodes.common import OBSERVATION_QOS

    sc, _, _ = nrho
    node = _tracker(ros_context, "", namespace="/dup_test")
    pub_node = __import__("rclpy").create_node("dup_pub", namespace="/dup_test", context=ros_context)
    pub = pub_node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(pub_node)
    try:
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        msgs = [encode_angles_observation(_obs_message(sc, o)) for o in sc.observations[:2]]
        for m in (msgs[0], msgs[0], msgs[1], msgs[0], msgs[1]):
            pub.publish(m)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (node.n_duplicates == 3 and node.idle and node.state.n_updates == 2):
            ex.spin_once(timeout_sec=0.05)
        assert node.state.n_updates == 2 and node.n_duplicates == 3 and node.n_rejected == 0
        # in memory only: no snapshot needs a processed entry, so it leaves at once
        assert node.state_file is None and node.journal.path is None and len(node.journal) == 0
        status = node._persistence_status("t")
        assert "3 duplicate(s)" in status.message
    finally:
        ex.shutdown()
        node.destroy_node()
        pub_node.destroy_node()


def _obs_message(sc, ob):
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import epoch_unix_s

    return observation_from_measurement(ob, epoch_unix_s(sc.model), frame_id="college_station_enu", sensor_id="test")


# ---------------------------------------------------------------- node, processes, SIGKILL
PROC_NS = "/persist_proc"
#: Small but slow enough to be killed inside update 2 (a PGM-II update, ~1-3 s with burn_in 150).
PROC_PARAMS = ["-p", "filter.n_particles:=1000", "-p", "filter.pgm2.mcmc.burn_in:=150", "-p", "seed:=3"]


class _Feeder:
    """In-process publisher of NRHO observations on ``PROC_NS/hpgm/observations``."""

    def __init__(self, ros_context):
        import rclpy

        from hpgm_ros.msg import carrier_type, encode_angles_observation
        from hpgm_ros.nodes.common import OBSERVATION_QOS

        self.sc = build_scenario("nrho", seed=1)
        self.node = rclpy.create_node("persist_feeder", namespace=PROC_NS, context=ros_context)
        self.pub = self.node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
        self.msgs = [encode_angles_observation(_obs_message(self.sc, o)) for o in self.sc.observations]
        self.ids = [P.observation_id(_obs_message(self.sc, o).stamp, [o.az_rad, o.el_rad], list(o.sigma_rad))
                    for o in self.sc.observations]

        self.seen_gids: set = set()

    def _gids(self) -> set:
        return {bytes(i.endpoint_gid) for i in self.node.get_subscriptions_info_by_topic(self.pub.topic_name)}

    def publish(self, indices, proc, new_subscriber=True, timeout=30.0):
        """Publish observations ``indices`` (0-based); first wait for the subscription of a *new* process.

        A SIGKILLed tracker's subscription stays in the graph until its DDS lease expires, so a
        subscription count >= 1 does not mean that the restarted tracker is listening.
        """
        deadline = time.monotonic() + timeout
        while new_subscriber and not (self._gids() - self.seen_gids):
            assert proc.poll() is None, "tracker exited"
            assert time.monotonic() < deadline, "tracker never subscribed"
            time.sleep(0.05)
        if new_subscriber:
            self.seen_gids |= self._gids()
            time.sleep(0.2)  # let the reliable writer match the new reader
        for i in indices:
            self.pub.publish(self.msgs[i])


@pytest.fixture(scope="module")
def feeder(ros_context):
    pytest.importorskip("rclpy")
    f = _Feeder(ros_context)
    yield f
    f.node.destroy_node()


def _proc_env(domain_id: int) -> dict:
    env = dict(os.environ)
    env.update(ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=str(domain_id), OMP_NUM_THREADS="1",
               PYTHONPATH=REPO + os.pathsep + env.get("PYTHONPATH", ""), PYTHONUNBUFFERED="1")
    return env


def _start_tracker(state_file, log_path, domain_id):
    log = open(log_path, "a")
    log.write(f"---- start {time.time():.3f}\n")
    log.flush()
    proc = subprocess.Popen([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-r", f"__ns:={PROC_NS}",
                             "-p", f"state_file:={state_file}", *PROC_PARAMS],
                            env=_proc_env(domain_id), cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    log.close()
    return proc


def _updates(state_file) -> int:
    snap, _, _ = P.load_latest(str(state_file))
    return -1 if snap is None else snap.state.n_updates


def _wait_updates(state_file, n, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while _updates(state_file) < n:
        assert proc.poll() is None, "tracker exited"
        assert time.monotonic() < deadline, f"update {n} not saved within {timeout} s"
        time.sleep(0.02)


def _journal_ids(state_file) -> list[str]:
    """Ids in the journal file as it is on disk now (read without taking it over)."""
    try:
        with open(str(state_file) + ".journal", "rb") as fh:
            lines = fh.read().split(b"\n")[1:]
    except FileNotFoundError:
        return []
    out = []
    for ln in lines:
        try:
            out.append(json.loads(ln.rsplit(b"\t", 1)[0])["id"])
        except (ValueError, IndexError):
            pass
    return out


def _kill(proc):
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL


def _terminate(proc):
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _final(state_file):
    return P.load_snapshot(str(state_file))


def _compare(got, ref) -> dict:
    """Exact comparison of two final snapshots, and the figures for the record."""
    a, b = got.state, ref.state
    diff = {"mean_km": float(np.max(np.abs(a.mixture.means - b.mixture.means))),
            "cov": float(np.max(np.abs(a.mixture.covs - b.mixture.covs))),
            "particles": float(np.max(np.abs(a.particles - b.particles)))}
    print(f"\nfinal estimate vs uninterrupted run: max |d mean| {diff['mean_km']:.3g} km, max |d cov| {diff['cov']:.3g}, "
          f"max |d particle| {diff['particles']:.3g}")
    _assert_same(a, b)
    assert got.rng_state == ref.rng_state
    return diff


@pytest.fixture(scope="module")
def uninterrupted(feeder, ros_domain_id, tmp_path_factory):
    """The reference: one tracker process, N_OBS observations, no interruption."""
    d = tmp_path_factory.mktemp("uninterrupted")
    state = d / "s.state"
    proc = _start_tracker(state, d / "tracker.log", ros_domain_id)
    try:
        feeder.publish(range(N_OBS), proc)
        _wait_updates(state, N_OBS, proc)
    finally:
        _terminate(proc)
    assert proc.returncode == 0, (d / "tracker.log").read_text()
    snap = _final(state)
    assert snap.extra["published_updates"] == N_OBS and snap.extra["n_duplicates"] == 0
    return snap


def test_sigkill_between_updates_then_replay_all(feeder, uninterrupted, ros_domain_id, tmp_path):
    """Kill right after update 3 is saved; restart; the publisher replays all 5 observations."""
    state, log = tmp_path / "s.state", tmp_path / "tracker.log"
    proc = _start_tracker(state, log, ros_domain_id)
    try:
        feeder.publish(range(3), proc)
        _wait_updates(state, 3, proc)
        _kill(proc)
        assert _updates(state) == 3
        proc = _start_tracker(state, log, ros_domain_id)
        feeder.publish(range(N_OBS), proc)  # all: 3 are duplicates of fused ones
        _wait_updates(state, N_OBS, proc)
    finally:
        _terminate(proc)
    text = log.read_text()
    assert "resumed from" in text and "at update 3" in text, text
    assert text.count("duplicate of one already processed") == 3, text
    got = _final(state)
    assert got.extra["published_updates"] == N_OBS and got.extra["n_duplicates"] == 3
    _compare(got, uninterrupted)


def test_sigkill_in_the_middle_of_an_update_then_replay_the_rest(feeder, uninterrupted, ros_domain_id, tmp_path):
    """Kill while update 2 runs (observation 2 journaled, not fused); restart; publish only 3..5.

    Observation 2 reaches the filter only through the journal: the final estimate equals the
    uninterrupted one only if it was neither lost nor fused twice.
    """
    state, log = tmp_path / "s.state", tmp_path / "tracker.log"
    proc = _start_tracker(state, log, ros_domain_id)
    try:
        feeder.publish([0], proc)
        _wait_updates(state, 1, proc)
        feeder.publish([1], proc, new_subscriber=False)
        deadline = time.monotonic() + 20
        while feeder.ids[1] not in _journal_ids(state):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.005)
        time.sleep(0.3)  # update 2 (PGM-II, burn_in 150) is running now
        _kill(proc)
        assert _updates(state) == 1, "update 2 finished before the kill: make it slower"
        assert feeder.ids[1] in _journal_ids(state)
        proc = _start_tracker(state, log, ros_domain_id)
        feeder.publish(range(2, N_OBS), proc)
        _wait_updates(state, N_OBS, proc)
    finally:
        _terminate(proc)
    text = log.read_text()
    assert "at update 1" in text and "1 journaled observation(s) to replay" in text, text
    got = _final(state)
    assert got.extra["published_updates"] == N_OBS and got.extra["n_duplicates"] == 0
    _compare(got, uninterrupted)


@pytest.mark.slow
def test_sigkill_at_random_moments_until_done(feeder, ros_domain_id, tmp_path):
    """16 observations (the NRHO pass); every life publishes all of them and is SIGKILLed, until
    the tracker has fused all 16; compare with an uninterrupted 16-observation run.

    Odd lives die a random 0.02-0.3 s after the feed starts (during the receipt/journaling of
    the burst, or inside the slow PGM-II update 2), even lives as soon as the snapshot reaches a
    target 1-3 updates ahead (so also inside the PGM-I phase, between or early in an update).
    """
    n_obs = 16
    ref_state = tmp_path / "ref" / "s.state"
    ref_state.parent.mkdir()
    proc = _start_tracker(ref_state, tmp_path / "ref.log", ros_domain_id)
    try:
        feeder.publish(range(n_obs), proc)
        _wait_updates(ref_state, n_obs, proc)
    finally:
        _terminate(proc)
    ref = _final(ref_state)
    state, log = tmp_path / "s.state", tmp_path / "tracker.log"
    rng = np.random.default_rng(11)
    lives, done_before = [], -1
    while _updates(state) < n_obs:
        assert len(lives) < 40, lives
        proc = _start_tracker(state, log, ros_domain_id)
        feeder.publish(range(n_obs), proc)
        if len(lives) % 2 == 0 or done_before >= n_obs - 1:
            how = round(float(rng.uniform(0.02, 0.3)), 3)
            time.sleep(how)
        else:
            how = f"at update {min(n_obs - 1, max(done_before, 0) + int(rng.integers(1, 4)))}"
            target = int(how.split()[-1])
            deadline = time.monotonic() + 60
            while _updates(state) < target and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.002)
        if proc.poll() is None:
            _kill(proc)
        snap, source, problems = P.load_latest(str(state))
        assert problems == [], problems
        k = -1 if snap is None else snap.state.n_updates
        assert k >= done_before  # never goes back
        done_before = k
        lives.append((how, k, len(_journal_ids(state))))
    print(f"\nlives (kill after s / at update, updates saved, journal entries): {lives}")
    proc = _start_tracker(state, log, ros_domain_id)  # a last life: nothing left to do, exits cleanly
    try:
        feeder.publish(range(n_obs), proc)

        def last_life_duplicates() -> int:
            return log.read_text().rsplit("---- start", 1)[1].count("duplicate of one already processed")

        deadline = time.monotonic() + 20.0  # a fixed 1 s was too short on a loaded machine (0 of 16 logged)
        while last_life_duplicates() < n_obs and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)  # a 17th line would show here
    finally:
        _terminate(proc)
    assert proc.returncode == 0
    assert last_life_duplicates() == n_obs
    assert len(lives) >= 3, lives
    got = _final(state)
    assert got.state.n_updates == n_obs and got.extra["published_updates"] == n_obs
    _compare(got, ref)


def test_bench_persist_runs(tmp_path):
    from hpgm_ros.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "persist", "--sizes", "300", "--repeats", "1", "--persist-dir", str(tmp_path),
                 "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    rows = {r["name"]: r for r in doc["results"]}
    assert set(rows) == {"persist_save", "persist_load", "journal_append"}
    assert rows["persist_save"]["bytes"] > 300 * 56 and rows["persist_save"]["wall_s"] > 0
    assert [n for n in os.listdir(tmp_path) if n.startswith("bench-persist-")] == []


def test_two_trackers_cannot_share_a_state_file(ros_context, tmp_path):
    from hpgm_ros.tracking.persistence import PersistenceError

    path = tmp_path / "s.state"
    first = _tracker(ros_context, path)
    try:
        with pytest.raises(PersistenceError, match=f"locked by another process \\(pid {os.getpid()}\\)"):
            _tracker(ros_context, path, namespace="/persist_test_2")
    finally:
        first.destroy_node()
    second = _tracker(ros_context, path)  # released by destroy_node (and by the kernel on SIGKILL)
    second.destroy_node()


def test_process_refuses_a_state_file_of_another_configuration(uninterrupted, ros_domain_id, tmp_path):
    state = tmp_path / "s.state"
    state.write_bytes(P.encode_snapshot(uninterrupted))
    out = subprocess.run([sys.executable, "-m", "hpgm_ros", "tracker", "--ros-args", "-r", f"__ns:={PROC_NS}",
                          "-p", f"state_file:={state}", *PROC_PARAMS, "-p", "filter.n_particles:=1200"],
                         env=_proc_env(ros_domain_id), cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 1, out.stdout + out.stderr
    assert "another configuration" in out.stderr and "state_on_mismatch:=fresh" in out.stderr, out.stderr
    assert state.read_bytes() == P.encode_snapshot(uninterrupted)  # left as it was


def test_node_replays_the_journal_skipping_fused_and_torn_entries(ros_context, nrho, saved_run):
    """Snapshot after update 2; journal: observation 2 (fused), 3 (pending), a torn copy of 4."""
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from

    sc, sensor, meas = nrho
    path, st2 = saved_run
    base = __import__("hpgm_ros.nodes.common", fromlist=["epoch_unix_s"]).epoch_unix_s(sc.model)
    p = {s.name: s.default for s in PARAMETERS}
    p.update({"filter.n_particles": 1000, "filter.pgm2.mcmc.n_chains": 50})
    fp = P.config_fingerprint(filter_config_from(p), sensor)
    entries = [P.JournalEntry.of(m.t_s, base + m.t_s, m) for m in meas[1:4]]
    # the snapshot's processed ids must contain observation 2 (as the tracker writes them)
    snap = P.load_snapshot(path)
    P.save_snapshot(path, P.Snapshot(snap.state, snap.rng_state, snap.fingerprint, snap.extra, time.time(),
                                     tuple(P.JournalEntry.of(m.t_s, base + m.t_s, m).obs_id for m in meas[:2])))
    j = P.ObservationJournal(path + ".journal", fp)
    j.open()
    j.append(entries[0])
    j.append(entries[1])
    j.close()
    with open(path + ".journal", "ab") as fh:  # a crash in the middle of appending observation 4
        fh.write(P.journal_line(entries[2].to_json())[:-30])
    node = _tracker(ros_context, path)
    try:
        deadline = time.monotonic() + 30
        while not (node.state.n_updates == 3 and node.idle) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert node.resumed_from["update"] == 2 and node.state.n_updates == 3 and node.journal.torn_tail
    finally:
        node.destroy_node()
    # the same as updating the saved state with observation 3 directly
    filt = Filter(filter_config_from(p), sensor)
    expect, _ = filt.update(snap.state, meas[2], P.rng_from_state(snap.rng_state))
    _assert_same(P.load_snapshot(path).state, expect)
    left = [e.obs_id for e in P.ObservationJournal(path + ".journal", fp).load()]
    assert entries[2].obs_id not in left  # the torn one was never accepted
    assert entries[1].obs_id in left  # kept until the next snapshot (the .prev one lacks it)


def test_node_keeps_the_journal_when_the_snapshot_cannot_be_written(ros_context, nrho, tmp_path, monkeypatch):
    """Disk full at update 1: ERROR + counted, observation stays journaled; update 2 saves both."""
    from rclpy.executors import SingleThreadedExecutor

    import hpgm_ros.tracking.store as tracker_mod  # the file store writes the snapshots
    from hpgm_ros.msg import carrier_type, encode_angles_observation
    from hpgm_ros.nodes.common import OBSERVATION_QOS

    sc, _, _ = nrho
    real_save, calls = tracker_mod.save_snapshot, []

    def flaky_save(path, snap, keep_previous=True):
        calls.append(snap.state.n_updates)
        if len(calls) == 1:
            raise OSError(28, "No space left on device")
        return real_save(path, snap, keep_previous)

    monkeypatch.setattr(tracker_mod, "save_snapshot", flaky_save)
    state = tmp_path / "s.state"
    node = _tracker(ros_context, state, namespace="/persist_full")
    pub_node = __import__("rclpy").create_node("full_pub", namespace="/persist_full", context=ros_context)
    pub = pub_node.create_publisher(carrier_type("AnglesObservation"), "hpgm/observations", OBSERVATION_QOS)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    ex.add_node(pub_node)
    msgs = [encode_angles_observation(_obs_message(sc, o)) for o in sc.observations[:2]]
    try:
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        pub.publish(msgs[0])
        deadline = time.monotonic() + 30
        while not (node.state.n_updates == 1 and node.idle) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert node.n_save_failed == 1 and not state.exists() and len(node.journal) == 1
        status = node._persistence_status("t")
        assert status.level == b"\x02" and "No space left" in status.message
        pub.publish(msgs[1])
        deadline = time.monotonic() + 30
        while not (node.state.n_updates == 2 and node.idle) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        assert calls == [1, 2] and P.load_snapshot(str(state)).state.n_updates == 2
    finally:
        ex.shutdown()
        node.destroy_node()
        pub_node.destroy_node()


def test_processed_ids_round_trip(reference):
    st, rng = reference
    ids = ("0000000000000001", "ffffffffffffffff", P.observation_id(1.7e9, [0.1, 0.2], [1e-5, 1e-5]))
    back = P.decode_snapshot(P.encode_snapshot(P.Snapshot(st, rng.bit_generator.state, "fp", {}, 0.0, ids)))
    assert back.processed_ids == ids
    assert P.decode_snapshot(P.encode_snapshot(P.Snapshot(st, rng.bit_generator.state, "fp"))).processed_ids == ()


def _bounds_msg(sc):
    from hpgm_ros.msg import CharacteristicBound, CharacteristicBounds, encode_characteristic_bounds
    from hpgm_ros.scenarios.bounds import bounds_from_orbit

    b = bounds_from_orbit(sc, ("range",))
    lo, hi = b.bounds["range"]
    return encode_characteristic_bounds(CharacteristicBounds(stamp=1.7e9, frame_id="college_station_enu", bounds=(
        CharacteristicBound(quantity="range", lower=list(lo), upper=list(hi), unit="km", frame="college_station_enu"),)))


def _wait_for(pred, timeout=60.0):
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.02)
    return pred()


def test_resume_replays_the_first_update_with_the_bounds_received_before_the_crash(ros_context, nrho, tmp_path):
    """fuse = [range] (the shipped configs): bounds, then observation 1 journaled; the tracker dies before
    update 1. The restarted tracker replays observation 1 from its constructor, before the latched
    bounds can be delivered again (the node is not spinning yet): it must fuse them at update 1 as the
    uninterrupted run does (bounds saved in ``state_file.bounds``), not at update 2. Also the resumed
    tracker keeps the bounds after fusing them (used again by a custody re-initialisation)."""
    sc, _, _ = nrho
    common = {"filter.fuse": ["range"], "filter.n_particles": 500, "truth_wait_s": 0.0, "metrics_samples": 100}
    obs = [encode_angles(sc, k) for k in range(2)]
    ref = _tracker(ros_context, tmp_path / "ref" / "s.state", namespace="/bounds_ref", **common)
    try:
        ref._on_bounds(_bounds_msg(sc))
        for m in obs:
            ref._on_observation(m)
        assert _wait_for(lambda: ref.idle and len(ref.history) == 2)
        assert ref.history[0].info.fused == ("range",)
        ref_state = ref.state
    finally:
        ref.destroy_node()
    state = tmp_path / "crash" / "s.state"
    life1 = _tracker(ros_context, state, namespace="/bounds_crash", reorder_delay_s=3600.0, **common)
    try:  # bounds, then observation 1 journaled and held in the queue: "killed" before update 1
        life1._on_bounds(_bounds_msg(sc))
        life1._on_observation(obs[0])
        assert life1.queue_depth == 1 and len(life1.journal) == 1
    finally:
        life1.destroy_node()
    assert not os.path.exists(state) and os.path.exists(str(state) + ".journal")
    life2 = _tracker(ros_context, state, namespace="/bounds_crash", **common)
    try:
        assert _wait_for(lambda: life2.idle and len(life2.history) == 1)
        assert life2.history[0].info.fused == ("range",) and life2.fused_at == 1
        life2._on_bounds(_bounds_msg(sc))  # the latched copy, after fusing: ignored
    finally:
        life2.destroy_node()
    life3 = _tracker(ros_context, state, namespace="/bounds_crash", **common)
    try:
        assert life3.resumed_from["update"] == 1 and life3.fused_at == 1 and life3.bounds is not None
        life3._on_observation(obs[1])
        assert _wait_for(lambda: life3.idle and len(life3.history) == 1)
        _assert_same(life3.state, ref_state)
    finally:
        life3.destroy_node()


def encode_angles(sc, k):
    from hpgm_ros.msg import encode_angles_observation

    return encode_angles_observation(_obs_message(sc, sc.observations[k]))


def test_a_gated_observation_is_replayed_after_a_restart_and_the_run_stays_bit_identical(ros_context, nrho, tmp_path):
    """A gated observation leaves the estimate but advances the filter's random stream (propagation and
    clustering ran) and the custody streak; no snapshot is written for it. A tracker stopped right after
    it resumes from update 3, replays it from the journal (gated again, same draws, streak 1), and after
    the next true observation is bit-identical to a run that never stopped."""
    import math as _math

    sc, _, _ = nrho
    common = {"filter.n_particles": 500, "truth_wait_s": 0.0, "metrics_samples": 100}
    other = encode_angles_other(sc, 3, _math.radians(1.0))
    obs = [encode_angles(sc, k) for k in range(4)]
    ref = _tracker(ros_context, tmp_path / "ref" / "s.state", namespace="/gated_ref", **common)
    try:
        for m in (*obs[:3], other, obs[3]):
            ref._on_observation(m)
            assert _wait_for(lambda: ref.idle)
        assert ref.rejected["gated"] == 1 and ref.state.n_updates == 4
        ref_state, ref_rng = ref.state, ref.rng.bit_generator.state
    finally:
        ref.destroy_node()
    state = tmp_path / "stop" / "s.state"
    life1 = _tracker(ros_context, state, namespace="/gated_stop", **common)
    try:
        for m in (*obs[:3], other):
            life1._on_observation(m)
            assert _wait_for(lambda: life1.idle)
        assert life1.rejected["gated"] == 1 and life1.custody.streak == 1 and life1.state.n_updates == 3
    finally:
        life1.destroy_node()
    life2 = _tracker(ros_context, state, namespace="/gated_stop", **common)
    try:
        assert life2.resumed_from["update"] == 3
        assert _wait_for(lambda: life2.idle)
        assert life2.rejected["gated"] == 1 and life2.custody.streak == 1 and life2.n_rejected == 1
        life2._on_observation(obs[3])
        assert _wait_for(lambda: life2.idle and life2.state.n_updates == 4)
        _assert_same(life2.state, ref_state)
        assert life2.rng.bit_generator.state == ref_rng and life2.custody.streak == 0
    finally:
        life2.destroy_node()


def encode_angles_other(sc, k, daz_rad):
    """Observation k with its azimuth turned by ``daz_rad``: another object, for the gate."""
    import dataclasses
    import math as _math

    from hpgm_ros.msg import encode_angles_observation

    m = _obs_message(sc, sc.observations[k])
    return encode_angles_observation(dataclasses.replace(m, az_rad=(m.az_rad + daz_rad) % (2 * _math.pi)))


def test_history_keeps_each_measurements_site_and_kind(reference):
    """A multi-site, RA/Dec history is refitted after a restart with the sites and the angle type
    it was taken with: both survive the snapshot (a site-less measurement stays site-less)."""
    from dataclasses import replace

    from hpgm_ros.astro.frames import Site

    st, rng = reference
    a, b = Site(30.618963, -96.339214, 103.8), Site(-24.6272, -70.4042, 2635.0)
    hist = (AnglesMeasurement(10.0, np.array([1.0, 0.2]), np.array([1e-5, 1e-5]), site=a),
            AnglesMeasurement(20.0, np.array([1.1, -0.3]), np.array([2e-5, 3e-5]), kind="radec", site=b),
            AnglesMeasurement(30.0, np.array([1.2, 0.1]), np.array([1e-5, 1e-5])))
    got = P.decode_snapshot(P.encode_snapshot(P.Snapshot(replace(st, history=hist, pending=hist[1:]),
                                                          rng.bit_generator.state, "fp"))).state
    for before, after in zip(hist + hist[1:], got.history + got.pending, strict=True):
        assert after.site == before.site and after.kind == before.kind and after.t_s == before.t_s
        np.testing.assert_array_equal(after.z, before.z)
        np.testing.assert_array_equal(after.sigma_rad, before.sigma_rad)
    assert got.history[0].site is a or got.history[0].site == a
    assert got.history[2].site is None and got.history[1].kind == "radec"
