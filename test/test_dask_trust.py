"""Dask trust (docs/RELIABILITY.md, "Dask"): TLS for every cluster, plain TCP only when asked,
results checked before use.

Reproductions of the review: another local process connected to the study's local cluster
(plain TCP on 127.0.0.1) and could submit tasks; a worker returned an object of an unexpected
type and ``on_result`` crashed on it. Both failed on the code before the fix.
"""
from __future__ import annotations

import argparse
import json

import pytest

from hpgm_ros.analysis.study import StudyRun, validate_study_record
from hpgm_ros.commands import runner
from hpgm_ros.commands import study as cmd


def _study_args(out, *extra):
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    return p.parse_args(["--out", str(out), "--seeds", "1", "--particles", "300", "--max-observations", "2",
                         "--metric-samples", "300", *extra])


def test_a_plain_tcp_scheduler_is_refused_unless_insecure(tmp_path, capsys):
    assert cmd.run(_study_args(tmp_path / "o", "--scheduler", "tcp://127.0.0.1:1")) == 2
    err = capsys.readouterr().err
    assert "plain TCP" in err and "--insecure" in err and not (tmp_path / "o" / "runs").exists()
    assert cmd.run(_study_args(tmp_path / "o", "--scheduler", "tls://127.0.0.1:1")) == 2
    assert "--tls-ca" in capsys.readouterr().err
    with pytest.raises(runner.InsecureSchedulerError):
        runner.check_scheduler("127.0.0.1:8786", None, False)  # no scheme = tcp
    with pytest.raises(runner.InsecureSchedulerError):
        runner.check_scheduler("ws://127.0.0.1:8786", None, True)
    runner.check_scheduler("tcp://127.0.0.1:8786", None, True)  # explicit --insecure: allowed
    with pytest.raises(runner.InsecureSchedulerError, match="both needed"):
        runner.security_from_args(argparse.Namespace(tls_ca="ca.pem", tls_cert=None, tls_key=None))


def test_the_local_cluster_refuses_peers_without_its_credentials():
    pytest.importorskip("cryptography")
    from distributed import Client
    from distributed.security import Security

    cluster, security = runner.local_cluster(1)
    try:
        addr = cluster.scheduler_address
        assert addr.startswith("tls://127.0.0.1:"), addr
        with Client(cluster, security=security) as own:  # the study itself
            assert own.submit(int, "41").result(timeout=60) == 41
        # the scheduler's plain-HTTP server (distributed starts one even without a dashboard) serves nothing
        import urllib.error
        import urllib.request

        server = cluster.scheduler.http_server
        port = next(iter(server._sockets.values())).getsockname()[1]
        for path in ("/json/counts.json", "/info/main/workers.html", "/metrics", "/health"):
            with pytest.raises(urllib.error.HTTPError, match="404"):
                urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5)
        # another local user: plain TCP to the port, or TLS with a certificate of its own
        for who, kw in (("plain", {"address": addr.replace("tls://", "tcp://")}),
                        ("foreign cert", {"address": addr, "security": Security.temporary()})):
            with pytest.raises(Exception) as err:  # noqa: PT011 - distributed raises OSError/CommClosedError/TimeoutError
                c = Client(timeout=5, **kw)
                c.close()
            assert not isinstance(err.value, AssertionError), who
    finally:
        cluster.close()


def _run():
    return StudyRun("nrho", "hpgm", 300, 1, 2, 300)


def _record(run):
    return {"run": run.as_dict(), "scenario": run.scenario, "method": run.method, "particles": run.particles,
            "seed": run.seed, "final": {"nees": 3.0}, "n_observations": 2, "failed_at_step": None, "error": None,
            "total_runtime_s": 1.5}


def test_results_are_validated_before_use():
    run = _run()
    good = _record(run)
    assert validate_study_record(run, good) is None
    bad = [("a string", "not a dict"), ({**good, "run": {**good["run"], "seed": 9}}, "grid point"),
           ({**good, "seed": 9}, "seed"), ({**good, "total_runtime_s": float("nan")}, "total_runtime_s"),
           ({**good, "failed_at_step": "x"}, "failed_at_step"), ({k: v for k, v in good.items() if k != "final"}, "final"),
           ({**good, "final": {"x": object()}}, "JSON")]
    for rec, why in bad:
        assert why in validate_study_record(run, rec), (rec, why)


def test_a_malformed_worker_result_is_a_task_error_not_a_crash(tmp_path):
    runs = [_run(), StudyRun("nrho", "hpgm", 300, 2, 2, 300)]
    seen = []

    def on_result(i, item, res, err):
        seen.append((i, res, err))
        if err is None:
            res["run"]  # the study's on_result indexes the record: a str here crashed it

    def fake_worker(run):  # one worker answers a non-record, the other a good one
        return "not a record" if run.seed == 1 else _record(run)

    runner.run_tasks(fake_worker, runs, on_result, jobs=0, validate=validate_study_record)
    assert seen[0][1] is None and "invalid result: a str, not a dict" in seen[0][2]
    assert seen[1][2] is None and seen[1][1]["seed"] == 2
    # the run files of a study are checked the same way when resumed
    rd = tmp_path / "runs"
    rd.mkdir()
    (rd / (runs[0].run_id + ".json")).write_text(json.dumps({"run": runs[0].as_dict()}))  # right point, no record
    (rd / (runs[1].run_id + ".json")).write_text(json.dumps(_record(runs[1])))
    assert list(cmd.load_done(str(rd), runs)) == [runs[1].run_id]
