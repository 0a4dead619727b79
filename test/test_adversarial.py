"""Adversarial reproductions of the reliability and security review, in-process.

Each test reproduces what the review did (to a tracker node, the journal, the decoders, ``bag
play``) and asserts the behaviour after the fix; each failed on the commit before it (41245b2).
The cases that need separate processes (SIGTERM at any moment, a FIFO as ``state_file``) are in
``test_adversarial_processes.py``. Items are the rows "#" of the table in docs/RELIABILITY.md,
"Adversarial cases".

* Item 3: a journal that cannot be written is loud (refused as ``journal``, ERROR), never
  "accepted but not stored".
* Item 4: oversized carriers refused before decoding (``size``), echoed text clipped, warnings
  throttled per reason.
* Item 6: state paths that are not ours (unrelated file, directory, symbolic and hard links,
  planted temporaries, a FIFO) refused or, with ``state_replace_foreign``, moved aside.
* Item 7: ``bag play`` decodes only an allow-list of types and imports nothing a bag names.
* Item 9: safety parameters read-only at run time; the graph-exposure warning.
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")

from hpgm_ros.tracking import persistence as P  # noqa: E402


# ------------------------------------------------------------------- item 3: loud journal failures
def _entry(k: int) -> P.JournalEntry:
    from hpgm_ros.sensors.measurement import AnglesMeasurement

    return P.JournalEntry.of(100.0 * k, 1.7e9 + 100.0 * k,
                             AnglesMeasurement(100.0 * k, np.array([0.1 * k, 0.2]), np.array([1e-5, 1e-5])))


def _enospc(*_a, **_k):
    raise OSError(28, "No space left on device")


def _on_disk(path) -> list[str]:
    return [e.obs_id for e in P.ObservationJournal(path, "fp").load()]


def test_a_failed_journal_rewrite_does_not_end_journaling(tmp_path, monkeypatch):
    """The review's case: one ENOSPC in the rewrite, then appends that returned True and stored nothing."""
    path = str(tmp_path / "j")
    j = P.ObservationJournal(path, "fp")
    j.load()
    j.open()
    assert j.append(_entry(1)) and j.append(_entry(2))
    with monkeypatch.context() as m:
        m.setattr(P.journal, "atomic_write", _enospc)
        with pytest.raises(OSError):
            j.remove([_entry(1).obs_id])
    stored = []
    for k in (3, 4, 5):
        if j.append(_entry(k)):  # True must mean "on disk"
            stored.append(_entry(k).obs_id)
    assert stored and set(stored) <= set(_on_disk(path)), (stored, _on_disk(path))
    assert j.n_write_failures == 1
    # the next removal rewrites the stale file (entry 1 leaves it)
    assert j.remove([_entry(2).obs_id]) == 1
    assert _on_disk(path) == stored
    j.close()


def test_a_failed_append_raises_and_leaves_no_partial_line(tmp_path, monkeypatch):
    path = str(tmp_path / "j")
    j = P.ObservationJournal(path, "fp")
    j.load()
    j.open()
    assert j.append(_entry(1))
    with monkeypatch.context() as m:  # written, but the fsync fails (EIO/ENOSPC on a full disk)
        m.setattr(os, "fsync", _enospc)
        with pytest.raises(P.JournalWriteError):
            j.append(_entry(2))
    assert _entry(2).obs_id not in j and len(j) == 1
    assert j.append(_entry(3))
    back = P.ObservationJournal(path, "fp")
    assert [e.obs_id for e in back.load()] == [_entry(1).obs_id, _entry(3).obs_id]
    assert not back.torn_tail and back.n_bad_lines == 0
    j.close()
    with pytest.raises(P.JournalWriteError):  # a closed journal whose file cannot be rewritten: loud too
        with monkeypatch.context() as m:
            m.setattr(P.journal, "atomic_write", _enospc)
            j.append(_entry(4))


def _tracker(ros_context, namespace, **params):
    from rclpy.parameter import Parameter

    from hpgm_ros.nodes.tracker import TrackerNode

    base = {"filter.n_particles": 1000, "filter.pgm2.mcmc.n_chains": 50, "seed": 3}
    base.update(params)
    return TrackerNode(context=ros_context, namespace=namespace,
                       parameter_overrides=[Parameter(k, value=v) for k, v in base.items()])


def _observation_msgs(n: int = 3):
    from hpgm_ros.msg import encode_angles_observation
    from hpgm_ros.msg.convert import observation_from_measurement
    from hpgm_ros.nodes.common import epoch_unix_s
    from hpgm_ros.scenarios.paper import build_scenario

    sc = build_scenario("nrho", seed=1)
    e = epoch_unix_s(sc.model)
    return [encode_angles_observation(observation_from_measurement(o, e, frame_id="college_station_enu",
                                                                   sensor_id="adv")) for o in sc.observations[:n]]


class _FullDisk:
    """A journal file handle whose writes fail with ENOSPC (what a full disk does)."""

    def __init__(self, fh):
        self.fh = fh

    def write(self, _data):
        raise OSError(28, "No space left on device")

    def __getattr__(self, name):
        return getattr(self.fh, name)


def test_tracker_refuses_an_observation_it_cannot_journal(ros_context, tmp_path, monkeypatch):
    from hpgm_ros.nodes.common import level_name

    state = tmp_path / "t.state"
    node = _tracker(ros_context, "/adv_journal", state_file=str(state), reorder_delay_s=3600.0)
    try:
        msgs = _observation_msgs(3)
        real = node.journal._fh
        node.journal._fh = _FullDisk(real)
        monkeypatch.setattr(P.journal, "atomic_write", _enospc)  # nor can it be rewritten
        node._on_observation(msgs[0])
        name = node.get_fully_qualified_name()
        assert node.rejected["journal"] == 1 and node.n_rejected == 1
        assert node.queue_depth == 0  # not accepted: never "accepted but not stored"
        assert level_name(node._persistence_status(name).level) == "ERROR"
        values = {kv.key: kv.value for kv in node._persistence_status(name).values}
        assert values["journal_failures"] == "1"
        # the disk has room again: the next observation is journaled and accepted
        node.journal._fh = real
        monkeypatch.undo()
        node._on_observation(msgs[1])
        assert node.queue_depth == 1 and node.rejected["journal"] == 1
        assert [e.t_s for e in P.ObservationJournal(str(state) + ".journal", node.fingerprint).load()] == \
            [node.journal.entries()[0].t_s]
    finally:
        node.destroy_node()


# --------------------------------------------------------------------- item 6: state-file paths
def test_an_unrelated_file_given_as_state_file_is_refused_not_renamed(ros_context, tmp_path):
    state = tmp_path / "thesis.tex"
    state.write_bytes(b"\\documentclass{article} % years of work\n")
    with pytest.raises(P.ForeignFileError, match="snapshot magic"):
        _tracker(ros_context, "/adv_foreign", state_file=str(state))
    assert state.read_bytes().startswith(b"\\documentclass") and sorted(os.listdir(tmp_path)) == ["thesis.tex"]
    # with the flag it is moved aside (kept), and the tracker starts fresh
    node = _tracker(ros_context, "/adv_foreign", state_file=str(state), state_replace_foreign=True)
    try:
        assert node.resumed_from is None
        kept = [n for n in os.listdir(tmp_path) if n.startswith("thesis.tex.foreign-")]
        assert len(kept) == 1 and (tmp_path / kept[0]).read_bytes().startswith(b"\\documentclass")
    finally:
        node.destroy_node()


@pytest.mark.parametrize("kind", ["directory", "symlink_state", "symlink_lock", "hardlink_lock"])
def test_a_state_path_that_is_not_a_regular_file_of_ours_is_refused(ros_context, tmp_path, kind):
    state = tmp_path / "run" / "s.state"
    state.parent.mkdir()
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    if kind == "directory":
        state.mkdir()
    elif kind == "symlink_state":
        state.symlink_to(victim)
    elif kind == "symlink_lock":  # the review: a symlinked lock truncated its target
        (state.parent / "s.state.lock").symlink_to(victim)
    else:
        os.link(victim, state.parent / "s.state.lock")
    with pytest.raises(P.ForeignFileError, match="symbolic link|directory|hard link"):
        _tracker(ros_context, "/adv_paths", state_file=str(state))
    assert victim.read_bytes() == b"precious"


def test_a_planted_temporary_symlink_is_never_written_through(tmp_path):
    """The review: a symlink at ``<state>.tmp-hpgm.<pid>`` let the snapshot overwrite its target."""
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    path = tmp_path / "s.state"
    planted = tmp_path / f"s.state.{P.TMP_MARK}.{os.getpid()}"
    planted.symlink_to(victim)
    P.atomic_write(str(path), b"new content")
    assert path.read_bytes() == b"new content" and victim.read_bytes() == b"precious"
    assert not path.is_symlink()
    # a symlink at the target itself is refused (the one safe writer, hpgm_ros.fileio): neither
    # followed nor replaced, its target untouched
    os.unlink(path)
    path.symlink_to(victim)
    with pytest.raises(P.ForeignFileError, match="symbolic link"):
        P.atomic_write(str(path), b"newer")
    assert path.is_symlink() and victim.read_bytes() == b"precious"
    assert P.remove_stale_temporaries(str(path)) == [planted.name] and victim.read_bytes() == b"precious"
    with pytest.raises(P.ForeignFileError, match="symbolic link"):
        lock = tmp_path / "l.lock"
        lock.symlink_to(victim)
        P.acquire_lock(str(lock))
    assert victim.read_bytes() == b"precious"


def test_a_fifo_is_moved_aside_with_the_flag(ros_context, tmp_path):
    import threading

    fifo = tmp_path / "s.state"
    os.mkfifo(fifo)
    done = threading.Event()

    def unblock():  # should a regression open the FIFO for reading, give it a writer: fail, never hang
        while not done.wait(0.05):
            try:
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # ENXIO: no reader (as it should be); ENOENT: moved aside
                continue

    guard = threading.Thread(target=unblock, daemon=True)
    guard.start()
    try:
        node = _tracker(ros_context, "/adv_fifo2", state_file=str(fifo), state_replace_foreign=True)
    finally:
        done.set()
    try:
        assert node.resumed_from is None
        kept = [n for n in os.listdir(tmp_path) if n.startswith("s.state.foreign-")]
        assert len(kept) == 1 and (tmp_path / kept[0]).is_fifo()
    finally:
        node.destroy_node()


# ------------------------------------------------------------- item 4: echoes, sizes, floods
def test_huge_fields_are_refused_before_decoding_and_never_echoed(ros_context, capfd):
    """The review: a 4 MiB frame_id gave a 4 MiB WARN line and a 4 MiB /diagnostics message every
    second (40 of them: 160 MB of log); 200,000 unknown keys gave a 2 MB message."""
    from diagnostic_msgs.msg import KeyValue

    from hpgm_ros.msg import MessageError, decode_angles_observation
    from hpgm_ros.msg.codecs import MAX_ID_CHARS

    good = _observation_msgs(1)[0]

    def forged(**kw):
        import copy

        m = copy.deepcopy(good)
        if "frame_id" in kw:
            m.header.frame_id = kw["frame_id"]
        if "sensor_id" in kw:
            m.status[0].hardware_id = kw["sensor_id"]
        if "keys" in kw:
            m.status[0].values = list(m.status[0].values) + [KeyValue(key=f"k{i}", value="x") for i in range(kw["keys"])]
        return m

    big = "A" * (4 << 20)
    for kw in ({"frame_id": big}, {"sensor_id": big}, {"keys": 200_000}):
        with pytest.raises(MessageError) as info:
            decode_angles_observation(forged(**kw))
        assert info.value.kind == "size" and len(str(info.value)) < 300
    # a frame_id inside the size bound but not the site's: refused as "frame", echoed clipped
    node = _tracker(ros_context, "/adv_echo")
    try:
        captured = []
        node.pub_diag.publish = captured.append
        capfd.readouterr()
        for _ in range(40):
            node._on_observation(forged(frame_id=big))
        node._on_observation(forged(frame_id="\x1b[2J" + "B" * (MAX_ID_CHARS - 4)))  # a terminal escape too
        node._on_observation(forged(keys=200_000))
        node.publish_diagnostics()
        assert node.rejected["size"] == 41 and node.rejected["frame"] == 1 and node.n_rejected == 42
        assert len(node.last_reject) < 400 and "\x1b" not in node.last_reject
        texts = [s.message for s in captured[0].status] + [kv.value for s in captured[0].status for kv in s.values]
        assert sum(map(len, texts)) < 20_000, sum(map(len, texts))
        err = capfd.readouterr().err
        lines = [ln for ln in err.splitlines() if "observation rejected" in ln]
        print(f"\n42 forged observations: {len(lines)} warning line(s), {len(err)} bytes of log, longest "
              f"{max(map(len, lines))} characters; /diagnostics {sum(map(len, texts))} characters")
        assert 1 <= len([ln for ln in lines if "(size)" in ln]) <= 5  # throttled per reason
        assert len([ln for ln in lines if "(frame)" in ln]) == 1  # another reason keeps its own allowance
        assert len(err) < 10_000 and max(map(len, lines)) < 600
    finally:
        node.destroy_node()


def test_warning_limiter_throttles_per_reason():
    from hpgm_ros.nodes.validation import WarningLimiter

    now = [0.0]
    lim = WarningLimiter(burst=3, interval_s=10.0, clock=lambda: now[0])
    got = [lim.allow("size") for _ in range(10)]
    assert [g[0] for g in got] == [True] * 3 + [False] * 7
    assert lim.allow("frame") == (True, 0)
    now[0] = 10.0
    assert lim.allow("size") == (True, 7)  # the next logged line says how many were not


def test_clip_cuts_and_escapes():
    from hpgm_ros.msg.errors import clip

    assert clip("abc") == "abc"
    assert clip("x" * 1000) == "x" * 200 + "...(+800 characters)"
    assert clip("a\nb\x1b[2J") == "a\\nb\\x1b[2J"


# -------------------------------------------------------------------- item 7: bag type allow-list
def test_bag_play_never_imports_a_type_named_by_the_bag(ros_context, tmp_path, monkeypatch):
    """The review: type ``this/msg/X`` ran ``import this``; a module placed beside the bag executed."""
    import rclpy
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import get_types_from_msg

    from hpgm_ros.nodes import bag

    evil = tmp_path / "h4evilpkg"
    (evil / "msg").mkdir(parents=True)
    marker = tmp_path / "executed"
    (evil / "__init__.py").write_text(f"open({str(marker)!r}, 'w').write('pwned')\n")
    (evil / "msg" / "__init__.py").write_text("class X:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))  # as `python -m` puts the working directory first

    store = bag._typestore()
    store.register(get_types_from_msg("int32 a", "h4evilpkg/msg/X"))
    path = tmp_path / "bag"
    good = _observation_msgs(1)[0]
    from rclpy.serialization import serialize_message

    with Writer(path, version=9) as w:
        c_evil = w.add_connection("/adv_bag/evil", "h4evilpkg/msg/X", typestore=store)
        c_ok = w.add_connection("/adv_bag/hpgm/observations", "diagnostic_msgs/msg/DiagnosticArray", typestore=store)
        w.write(c_evil, 1, store.serialize_cdr(store.types["h4evilpkg/msg/X"](a=1), "h4evilpkg/msg/X"))
        w.write(c_ok, 2, serialize_message(good))
    node = rclpy.create_node("adv_bag_player", context=ros_context, start_parameter_services=False)
    try:
        player = bag.Player(node, path, rate=0.0)
        assert player.skipped == {"h4evilpkg/msg/X": 1}
        assert [m.topic for m in player.messages] == ["/adv_bag/hpgm/observations"]
        assert player.topics == ["/adv_bag/hpgm/observations"]
    finally:
        node.destroy_node()
    assert not marker.exists() and "h4evilpkg" not in sys.modules
    with pytest.raises(bag.UnknownTypeError, match="not imported"):
        bag.message_class("this/msg/X")
    assert "this" not in sys.modules
    assert bag.message_class("nav_msgs/Odometry").__name__ == "Odometry"


# ----------------------------------------------------------------- item 9: a closed graph
SAFETY = {"site_tolerance_deg": 360.0, "sigma_max_arcsec": 648000.0, "duplicate_tolerance_s": 3600.0,
          "metrics_samples": 10_000_000, "sigma_min_arcsec": 0.0, "epoch_window_s": 1e10}


def test_safety_parameters_are_read_only_at_run_time(ros_context):
    """The review: the parameter service accepted site_tolerance_deg=360 (and the others) at run
    time, after which the tracker fused an observation claiming site (0, 0)."""
    from dataclasses import replace

    from rclpy.parameter import Parameter

    from hpgm_ros.msg import decode_angles_observation, encode_angles_observation

    node = _tracker(ros_context, "/adv_params")
    try:
        for name, value in SAFETY.items():
            res = node.set_parameters([Parameter(name, value=value)])[0]
            assert not res.successful, name
            assert node.get_parameter(name).value != value
        assert node.set_parameters([Parameter("marker_sigma", value=2.0)])[0].successful  # not safety (display)
        assert not node.set_parameters([Parameter("allow_runtime_reconfigure", value=True)])[0].successful
        ob = decode_angles_observation(_observation_msgs(1)[0])
        node._on_observation(encode_angles_observation(replace(ob, site_lat_deg=0.0, site_lon_deg=0.0)))
        assert node.rejected["site"] == 1 and node.queue_depth == 0
    finally:
        node.destroy_node()
    node = _tracker(ros_context, "/adv_params2", allow_runtime_reconfigure=True)
    try:
        for name, value in SAFETY.items():
            assert node.set_parameters([Parameter(name, value=value)])[0].successful, name
    finally:
        node.destroy_node()


@pytest.mark.parametrize("env, warns", [
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}, False),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "OFF"}, False),
    ({"ROS_LOCALHOST_ONLY": "1"}, False),
    ({}, True),  # Kilted's default: SUBNET
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"}, True),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SYSTEM_DEFAULT"}, True),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_STATIC_PEERS": "192.168.1.7"}, True),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_SECURITY_ENABLE": "true",
      "ROS_SECURITY_STRATEGY": "Enforce"}, False),
    ({"ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_SECURITY_ENABLE": "true"}, True),  # Permissive by default
])
def test_graph_exposure_warns_when_reachable_beyond_this_host_without_security(env, warns):
    from hpgm_ros.nodes.common import graph_exposure

    info, warn = graph_exposure(env, domain_id=45)
    assert info.startswith("ROS graph: domain 45, discovery range ")
    assert (warn is not None) == warns, (env, warn)
    if warns:
        assert "reachable from other hosts without DDS security enforced" in warn
