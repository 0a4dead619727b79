"""Files: one safe writer for every product, readers that refuse what is not a regular file and
cap what they read, the tracker's ``oem_file`` handled like ``state_file`` (docs/RELIABILITY.md).

Each test is a reproduction of the adversarial review: a planted link, a FIFO, /dev/zero, a
YAML alias bomb; it failed on the code before the fix (the doc gives the before/after).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from hpgm_ros import fileio
from hpgm_ros.astro.frames import FrameModel
from hpgm_ros.formats import FormatError, load_sites, read_observations, read_oem, write_mixture_json, write_oem
from hpgm_ros.formats.odm import OemAppender, write_opm
from hpgm_ros.formats.utc import UtcEpoch

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(REPO, "examples", "nrho_azel.tdm")
E0 = UtcEpoch.from_datetime(FrameModel().epoch_utc)


def _victim(tmp_path):
    v = tmp_path / "victim"
    v.write_bytes(b"precious")
    return v


# ------------------------------------------------------------------------------------ writers
@pytest.mark.parametrize("writer", ["oem", "opm", "mixture", "tdm"])
def test_products_refuse_a_symlink_target_and_leave_its_target_alone(tmp_path, writer):
    from hpgm_ros.formats import read_observations as ro
    from hpgm_ros.formats import write_tdm

    victim = _victim(tmp_path)
    out = tmp_path / "out"
    out.symlink_to(victim)
    x, c = np.arange(6.0), np.eye(6)
    calls = {"oem": lambda: write_oem([E0], x[None], [c], str(out)),
             "opm": lambda: write_opm(E0, x, c, str(out)),
             "mixture": lambda: write_mixture_json([E0], [(np.ones(1), x[None], c[None])], str(out)),
             "tdm": lambda: write_tdm(ro(EXAMPLE).observations, str(out))}
    with pytest.raises(fileio.NotRegularFileError, match="symbolic link"):
        calls[writer]()
    assert victim.read_bytes() == b"precious" and out.is_symlink()


def test_safe_write_replaces_a_regular_file_atomically_and_keeps_its_mode(tmp_path):
    path = tmp_path / "p.oem"
    path.write_text("old")
    os.chmod(path, 0o640)
    planted = tmp_path / f"p.oem.{fileio.TMP_MARK}.{os.getpid()}"
    victim = _victim(tmp_path)
    planted.symlink_to(victim)  # a guessed temporary name: mkstemp never opens it
    fileio.safe_write_text(str(path), "new")
    assert path.read_text() == "new" and (path.stat().st_mode & 0o777) == 0o640 and victim.read_bytes() == b"precious"
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(fileio.NotRegularFileError, match="FIFO"):
        fileio.safe_write_text(str(fifo), "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["p.oem", planted.name, "victim", "fifo"])


def test_study_and_reproduce_json_writers_never_follow_a_planted_link(tmp_path):
    from hpgm_ros.commands.reproduce import _write_json as reproduce_write
    from hpgm_ros.commands.study import write_json_atomic

    victim = _victim(tmp_path)
    target = tmp_path / "run.json"
    for name in (f"run.json.tmp{os.getpid()}", "run.json.tmp"):  # the old fixed temporary names
        (tmp_path / name).symlink_to(victim)
    write_json_atomic(str(target), {"a": 1})
    reproduce_write(str(target), {"b": 2})
    assert json.loads(target.read_text()) == {"b": 2} and victim.read_bytes() == b"precious"
    os.unlink(target)
    target.symlink_to(victim)
    with pytest.raises(fileio.NotRegularFileError):
        write_json_atomic(str(target), {"a": 1})
    assert victim.read_bytes() == b"precious"


# ------------------------------------------------------------------------------------ readers
def test_readers_refuse_a_fifo_without_blocking_and_dev_zero_without_reading_it(tmp_path):
    fifo = tmp_path / "obs.tdm"
    os.mkfifo(fifo)
    out = {}

    def read():
        try:
            read_observations(str(fifo))
        except FormatError as exc:
            out["exc"] = exc

    th = threading.Thread(target=read, daemon=True)
    th.start()
    th.join(10.0)
    assert not th.is_alive(), "reading a FIFO blocked"
    assert out["exc"].reason == "not_regular_file"
    with pytest.raises(FormatError) as err:
        read_observations("/dev/zero")
    assert err.value.reason == "not_regular_file"
    with pytest.raises(FormatError) as err:
        read_observations(str(tmp_path))
    assert err.value.reason == "not_regular_file"
    with pytest.raises(OSError, match="not a regular file"):
        read_oem("/dev/zero")
    with pytest.raises(OSError, match="not a regular file"):
        load_sites("/dev/zero")


def test_readers_cap_bytes_and_observations_with_options_to_raise(tmp_path):
    text = open(EXAMPLE, encoding="utf-8").read()
    n = len(read_observations(EXAMPLE).observations)
    with pytest.raises(FormatError) as err:
        read_observations(EXAMPLE, max_bytes=len(text.encode()) - 1)
    assert err.value.reason == "too_large" and "max_bytes" in str(err.value)
    assert len(read_observations(EXAMPLE, max_bytes=len(text.encode())).observations) == n
    with pytest.raises(FormatError) as err:
        read_observations(EXAMPLE, max_observations=n - 1)
    assert err.value.reason == "too_many_observations"
    assert len(read_observations(EXAMPLE, max_observations=n).observations) == n
    big = tmp_path / "big.tdm"
    with open(big, "wb") as fh:
        fh.truncate(fileio.DEFAULT_MAX_BYTES + 1)  # sparse: no disk used
    with pytest.raises(FormatError) as err:
        read_observations(str(big))
    assert err.value.reason == "too_large"


def _yaml_bomb(depth: int = 9, width: int = 9) -> str:
    parts = ['a: &a [' + ",".join(['"x"'] * width) + ']']
    prev = "a"
    for name in "bcdefghijklmnop"[: depth - 1]:
        parts.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * width) + "]")
        prev = name
    return "STATION: {" + ", ".join(parts) + "}\n"


def test_a_yaml_alias_bomb_in_a_site_table_is_refused_before_expansion(tmp_path):
    from hpgm_ros.formats.sites import parse_site_table

    path = tmp_path / "sites.yaml"
    path.write_text(_yaml_bomb())  # 9**9 = 387 M items once expanded
    assert path.stat().st_size < 600
    code = ("import resource, sys\n"
            "resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))\n"  # 1 GiB: the expansion cannot fit
            "from hpgm_ros.formats import load_sites\n"
            "try:\n    load_sites(sys.argv[1])\n"
            "except ValueError as exc:\n    print('REFUSED', str(exc)[:300])\n")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert "REFUSED" in proc.stdout and "aliases" in proc.stdout, (proc.stdout, proc.stderr[-500:])
    with pytest.raises(ValueError, match="aliases"):
        parse_site_table(_yaml_bomb(3, 3))
    plain = tmp_path / "ok.yaml"
    plain.write_text("T1: {lat_deg: 30.0, lon_deg: -96.0, h_m: 100.0}\n")
    assert load_sites(str(plain))["T1"].lat_deg == 30.0


def test_error_messages_never_repr_untrusted_input_whole():
    from hpgm_ros.formats.sites import sites_from_mapping

    shared = ["x" * 1000] * 1000
    deep = {"S": {"junk": [shared] * 1000}}  # 1e9 characters if repr'd whole
    with pytest.raises(ValueError) as err:
        sites_from_mapping(deep)
    assert len(str(err.value)) < 400
    assert len(fileio.safe_text("y" * 10**6)) < 100 and len(fileio.safe_text([shared] * 1000)) < 100


# ------------------------------------------------------------------------------------ oem_file
class _Log:
    def __init__(self):
        self.lines = []

    def info(self, m):
        self.lines.append(m)

    warning = error = info


def _result(t_s: float, k: int):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(6, 6))
    rec = SimpleNamespace(mean=rng.normal(size=6) * 1e5, cov=a @ a.T + np.eye(6), info=SimpleNamespace(index=k))
    return SimpleNamespace(record=rec, state=SimpleNamespace(t_s=t_s))


def _products(path, log=None):
    from hpgm_ros.nodes.tracker.products import OemProducts

    return OemProducts({"oem_file": str(path), "oem_object_name": "OBJ"}, FrameModel(), log or _Log())


def test_oem_file_never_appends_through_a_symlink_or_a_hard_link(tmp_path):
    victim = _victim(tmp_path)
    link = tmp_path / "p.oem"
    link.symlink_to(victim)
    p = _products(link)
    p.write(_result(100.0, 1))
    assert victim.read_bytes() == b"precious" and link.is_symlink()
    st = p.status()
    assert st["level"] == "ERROR" and "symbolic link" in st["message"]
    hard = tmp_path / "h.oem"
    os.link(victim, hard)
    p = _products(hard)
    p.write(_result(100.0, 1))
    assert victim.read_bytes() == b"precious" and p.status()["level"] == "ERROR"
    # the appender itself refuses a link planted after start-up
    app = OemAppender(tmp_path / "late.oem")
    (tmp_path / "late.oem").symlink_to(victim)
    with pytest.raises(fileio.NotRegularFileError):
        app.append(E0, np.arange(6.0), np.eye(6))
    assert victim.read_bytes() == b"precious"


def test_oem_file_never_renames_an_unrelated_file_and_never_blocks_on_a_fifo(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes, not an OEM\n")
    p = _products(notes)
    p.write(_result(100.0, 1))
    assert notes.read_text() == "my notes, not an OEM\n" and not (tmp_path / "notes.txt.corrupt").exists()
    assert p.status()["level"] == "ERROR" and "not an OEM written by hpgm_ros" in p.status()["message"]
    fifo = tmp_path / "f.oem"
    os.mkfifo(fifo)
    done = {}

    def start():
        q = _products(fifo)
        q.write(_result(100.0, 1))
        done["status"] = q.status()

    th = threading.Thread(target=start, daemon=True)
    th.start()
    th.join(10.0)
    assert not th.is_alive(), "oem_file blocked on a FIFO"
    assert done["status"]["level"] == "ERROR" and "FIFO" in done["status"]["message"]
    # our own OEM cut by a crash is still moved aside and restarted
    own = tmp_path / "own.oem"
    q = _products(own)
    q.write(_result(100.0, 1))
    q.write(_result(200.0, 2))
    assert q.status()["level"] == "OK" and q.n_written == 2
    own.write_text(own.read_text()[:-200])
    _products(own).write(_result(300.0, 3))
    assert (tmp_path / "own.oem.corrupt").exists() and len(read_oem(own)) == 1


def test_oem_file_write_failure_is_reported_in_diagnostics_status(tmp_path):
    own = tmp_path / "own.oem"
    q = _products(own)
    q.write(_result(100.0, 1))
    os.unlink(own)
    own.symlink_to(_victim(tmp_path))  # swapped for a link while running
    q.write(_result(200.0, 2))
    st = q.status()
    assert st["level"] == "ERROR" and st["values"]["n_failed"] == 1 and q.n_written == 1


def test_a_huge_epoch_token_gives_a_bounded_message():
    from hpgm_ros.formats import parse_epoch

    with pytest.raises(ValueError) as err:
        parse_epoch("2027-" + "9" * 10**6, "UTC")
    assert len(str(err.value)) < 300


def test_bag_play_inputs_are_checked_before_reading(tmp_path):
    from hpgm_ros.nodes.bag import check_bag_path

    bag = tmp_path / "bag"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    (bag / "bag_0.db3").write_bytes(b"x" * 1000)
    check_bag_path(bag)
    with pytest.raises(ValueError, match="more than the cap"):
        check_bag_path(bag, max_bytes=500)
    os.mkfifo(bag / "bag_1.db3")
    with pytest.raises(ValueError, match="FIFO"):
        check_bag_path(bag)
    os.unlink(bag / "bag_1.db3")
    (bag / "metadata.yaml").write_text("a: &a [1, 2]\nb: [*a, *a]\n")
    with pytest.raises(ValueError, match="aliases"):
        check_bag_path(bag)


def test_bag_mcap_writer_never_writes_through_a_planted_link(tmp_path):
    # A dangling link passes Path.exists() (False) and open("wb") created its target; a link to a
    # file truncated nothing only because exists() followed it. The writer creates with O_EXCL.
    pytest.importorskip("mcap")
    from hpgm_ros.nodes.bag import McapFileWriter

    target = tmp_path / "elsewhere.mcap"
    link = tmp_path / "out.mcap"
    link.symlink_to(target)
    with pytest.raises(OSError):
        McapFileWriter(link)
    assert not target.exists()
    v = _victim(tmp_path)
    link2 = tmp_path / "out2.mcap"
    link2.symlink_to(v)
    with pytest.raises(OSError):
        McapFileWriter(link2)
    assert v.read_bytes() == b"precious"
    w = McapFileWriter(tmp_path / "fresh.mcap")     # a new regular file still works
    w.close()
    assert (tmp_path / "fresh.mcap").stat().st_size > 0


def test_study_and_reproduce_resume_skip_a_planted_fifo_without_blocking(tmp_path):
    # Resuming read each <run_id>.json with open(): a FIFO planted under a run's name blocked
    # the whole study for ever. A non-regular record is not a finished run (it is re-run, and the
    # safe writer then refuses the FIFO as a target).
    from hpgm_ros.commands.reproduce import _load_done as reproduce_done
    from hpgm_ros.commands.study import load_done as study_done

    os.mkfifo(tmp_path / "r1.json")
    plan = [SimpleNamespace(run_id="r1")]
    out = {}

    def resume():
        out["study"] = study_done(str(tmp_path), plan)
        out["reproduce"] = reproduce_done(str(tmp_path), plan)

    th = threading.Thread(target=resume, daemon=True)
    th.start()
    th.join(10.0)
    if th.is_alive():                 # unblock the reader so the thread ends, then fail
        for _ in range(2):
            try:
                os.close(os.open(tmp_path / "r1.json", os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        pytest.fail("resuming blocked on a FIFO")
    assert out == {"study": {}, "reproduce": {}}


def test_experiment_summarize_refuses_a_fifo_without_blocking(tmp_path, capsys):
    # --summarize opened its inputs with open(): a FIFO blocked for ever, /dev/zero was read
    # without end. Now a bounded refusal, exit status 2.
    from hpgm_ros.commands.experiment import _summarize

    fifo = tmp_path / "run.json"
    os.mkfifo(fifo)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault(
        "rc", _summarize(SimpleNamespace(summarize=[str(fifo)], json=None))), daemon=True)
    th.start()
    th.join(10.0)
    if th.is_alive():
        try:
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        except OSError:
            pass
        pytest.fail("experiment --summarize blocked on a FIFO")
    assert out["rc"] == 2
    assert "not a regular file" in capsys.readouterr().err
