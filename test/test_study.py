"""`study`: a grid of experiments on Dask distributed, bit-identical to the serial run, resumable."""
from __future__ import annotations

import argparse
import json
import logging

import pytest

from hpgm_ros.analysis.study import RUNTIME_KEYS, build_study_plan, per_update_consistency, summarize_study
from hpgm_ros.commands import study as cmd

TINY = dict(seeds=2, particles="300", max_observations=3, metric_samples=300, method="hpgm")  # the paper's, named


def _args(out, **kw):
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    argv = ["--out", str(out)]
    for k, v in {**TINY, **kw}.items():
        argv += ["--" + k.replace("_", "-"), str(v)]
    return p.parse_args(argv)


def _strip(o):
    """The record without wall-clock times (the only values allowed to differ)."""
    if isinstance(o, dict):
        return {k: _strip(v) for k, v in o.items() if k not in RUNTIME_KEYS + ("median_runtime_s",)}
    if isinstance(o, list):
        return [_strip(v) for v in o]
    return o


def _runs(out) -> dict:
    return {p.name: json.loads(p.read_text()) for p in sorted((out / "runs").glob("*.json"))}


def test_tiny_study_on_a_two_worker_local_cluster_is_bit_identical_to_the_serial_run(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    serial = tmp_path / "serial"
    assert cmd.run(_args(serial, jobs=0, json=tmp_path / "serial.json")) == 0
    pytest.importorskip("cryptography")
    from distributed.security import Security

    # a running TLS scheduler, reached with CA, certificate and key files (the --tls-* options)
    sec = Security.temporary()
    pems = {}
    for name, text in (("ca", sec.tls_ca_file), ("cert", sec.tls_client_cert), ("key", sec.tls_client_key)):
        pems[name] = tmp_path / f"{name}.pem"
        pems[name].write_text(text)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=logging.ERROR, security=sec,
                                  protocol="tls://") as cluster:
        dask_out = tmp_path / "dask"
        assert cluster.scheduler_address.startswith("tls://")
        assert cmd.run(_args(dask_out, scheduler=cluster.scheduler_address, json=tmp_path / "dask.json",
                             tls_ca=pems["ca"], tls_cert=pems["cert"], tls_key=pems["key"])) == 0
    a, b = _runs(serial), _runs(dask_out)
    assert sorted(a) == ["nrho__hpgm__N300__s1__M3.json", "nrho__hpgm__N300__s2__M3.json"]
    assert sorted(b) == sorted(a)
    for name in a:
        assert a[name]["n_observations"] == 3 and len(a[name]["steps"]) == 3
        assert _strip(a[name]) == _strip(b[name]), name          # every number, to the last bit
    assert _strip(a["nrho__hpgm__N300__s1__M3.json"]["steps"]) != _strip(a["nrho__hpgm__N300__s2__M3.json"]["steps"])
    ja, jb = json.loads((tmp_path / "serial.json").read_text()), json.loads((tmp_path / "dask.json").read_text())
    assert _strip(ja["runs"]) == _strip(jb["runs"]) and _strip(ja["summary"]) == _strip(jb["summary"])
    # the --json contract: per run the experiment --json final block plus the grid point
    run = ja["runs"][0]
    assert {"scenario", "method", "particles", "seed", "final"} <= set(run)
    assert (run["scenario"], run["method"], run["particles"], run["seed"]) == ("nrho", "hpgm", 300, 1)
    assert run["final"] == a["nrho__hpgm__N300__s1__M3.json"]["final"]
    assert {"std_enu", "crlb_std_enu", "std_enu_fixed", "crlb_std_enu_fixed", "nees", "truth_hpd"} <= set(run["final"])
    (g,) = ja["summary"]
    assert g["n_runs"] == 2 and 0 <= g["n_consistent"] <= 2 and len(g["median_ratio_std_enu_to_crlb"]) == 6
    # the per-update consistency: per run and, over the (run, update) pairs, in the summary
    steps = a["nrho__hpgm__N300__s1__M3.json"]["steps"]
    assert run["hpd_max_after_update_2"] == steps[2]["truth_hpd"]
    assert run["n_updates_hpd_above_0999"] == sum(s["truth_hpd"] > 0.999 for s in steps)
    assert run["min_cov_ratio_to_batch"] == min((s["cov_ratio_to_batch_min"] for s in steps if s["n_components"] == 1),
                                                default=None)
    assert run["min_cov_ratio_to_batch_all_updates"] == min(s["cov_ratio_to_batch_min"] for s in steps) > 0.0
    n_bad = sum(r["n_updates_hpd_above_0999"] for r in ja["runs"])
    assert g["fraction_updates_hpd_above_0999"] == pytest.approx(n_bad / 6) and g["n_run_updates_with_hpd"] == 6
    capsys.readouterr()
    # resumable: a second invocation (here on the default local cluster) finds both runs and runs nothing
    assert cmd.run(_args(dask_out, jobs=2)) == 0
    assert "2 runs (2 already in" in capsys.readouterr().err
    assert _runs(dask_out) == b


def test_local_cluster_of_the_command_matches_serial(tmp_path):
    pytest.importorskip("distributed")
    assert cmd.run(_args(tmp_path / "a", jobs=0, seeds=1)) == 0
    assert cmd.run(_args(tmp_path / "b", jobs=2, seeds=1)) == 0
    a, b = _runs(tmp_path / "a"), _runs(tmp_path / "b")
    assert list(a) == list(b) and all(_strip(a[k]) == _strip(b[k]) for k in a)


def _entry(seed, ratio, consistent=True, failed=None):
    crlb = [10.0, 5.0, 2.0, 1e-3, 2e-3, 4e-3]
    return {"scenario": "nrho", "method": "hpgm", "particles": 1000, "seed": seed, "failed_at_step": failed,
            "total_runtime_s": 1.0,
            "final": {"std_enu": [ratio * c for c in crlb], "crlb_std_enu": crlb,
                      "std_enu_fixed": [2 * ratio * c for c in crlb], "crlb_std_enu_fixed": crlb,
                      "consistent": consistent}}


def test_summary_median_ratio_and_consistency_count():
    s = summarize_study([_entry(1, 1.0), _entry(2, 3.0, consistent=False), _entry(3, 1.2),
                         _entry(4, 1.1, failed=5)])
    (g,) = s
    assert g["n_runs"] == 4 and g["n_failed"] == 1
    assert g["n_consistent"] == 2 and g["seeds_inconsistent"] == [2, 4]
    assert g["median_ratio_std_enu_to_crlb"] == pytest.approx([1.15] * 6)
    assert g["median_ratio_std_enu_fixed_to_crlb"] == pytest.approx([2.3] * 6)


def test_per_update_consistency_counts_hpd_and_the_smallest_covariance_ratio():
    def step(i, hpd, ratio, status="ok", k=1):
        return {"index": i, "truth_hpd": hpd, "cov_ratio_to_batch_min": ratio, "monitor": {"status": status},
                "n_components": k}

    steps = [step(1, 0.9999, 0.1, k=6), step(2, 0.5, 3.0), step(3, 0.99995, 0.4, "model_mismatch"),
             step(4, 0.2, None), step(5, 0.9, 0.9)]
    p = per_update_consistency(steps)
    assert p == {"n_updates_with_hpd": 5, "hpd_max_after_update_2": 0.99995, "n_updates_hpd_above_0999": 2,
                 "updates_hpd_above_0999": [1, 3],
                 "min_cov_ratio_to_batch": 0.4, "min_cov_ratio_to_batch_all_updates": 0.1, "n_monitor_alarms": 1}
    e = [dict(_entry(1, 1.0), **p), dict(_entry(2, 1.0), **per_update_consistency(steps[1:2]))]
    (g,) = summarize_study(e)
    assert g["fraction_updates_hpd_above_0999"] == pytest.approx(2 / 6) and g["n_run_updates_with_hpd"] == 6
    assert g["min_cov_ratio_to_batch"] == 0.4 and g["n_runs_with_monitor_alarm"] == 1
    assert g["runs_hpd_above_0999"] == {"1": [1, 3]}
    assert per_update_consistency([])["hpd_max_after_update_2"] is None


def test_plan_is_the_full_grid_and_refuses_nonsense():
    plan = build_study_plan(["nrho", "l2"], ["hpgm", "pgm2"], [1000, 2000], range(1, 4))
    assert len(plan) == 2 * 2 * 2 * 3 and len({r.run_id for r in plan}) == len(plan)
    with pytest.raises(ValueError, match="unknown"):
        build_study_plan(["moon"], ["hpgm"], [1000], [1])
    with pytest.raises(ValueError, match="particles"):
        build_study_plan(["nrho"], ["hpgm"], [10], [1])
    assert cmd.run(_args("unused", jobs=-1)) == 2


def test_real_sky_study_passes_its_sky_through_and_keeps_paper_ids(tmp_path):
    """``--epoch --frames iers --dynamics ephemeris --angles radec`` reach the experiment: the run
    id names the sky (never the paper run's file), the records carry it, and the per-run and
    summary contract keys are there; a paper plan keeps its ids and ``run`` records."""
    from hpgm_ros.analysis.study import StudyRun

    out = tmp_path / "sky"
    args = _args(out, jobs=0, seeds=1, json=tmp_path / "sky.json", epoch="2027-01-21T22:00:00Z", frames="iers",
                 dynamics="ephemeris", angles="radec")
    assert cmd.run(args) == 0
    (name, rec), = _runs(out).items()
    assert name == "nrho__hpgm__N300__s1__iers_radec_ephemeris_E20270121T220000Z__M3.json"
    assert rec["frames"] == "iers" and rec["angles"] == "radec" and rec["dynamics"] == rec["truth_dynamics"] == "ephemeris"
    assert rec["epoch_utc"].startswith("2027-01-21T22:00:00") and rec["n_observations"] == 3
    assert rec["run"]["epoch_utc"] == "2027-01-21T22:00:00Z" and rec["run"]["frames"] == "iers"
    doc = json.loads((tmp_path / "sky.json").read_text())
    (run,) = doc["runs"]
    assert {k: run[k] for k in ("epoch_utc", "frames", "dynamics", "truth_dynamics", "angles")} == {
        "epoch_utc": "2027-01-21T22:00:00Z", "frames": "iers", "dynamics": "ephemeris",
        "truth_dynamics": "ephemeris", "angles": "radec"}
    steps = rec["steps"]
    assert run["hpd_max_after_update_2"] == steps[2]["truth_hpd"]
    assert run["n_updates_hpd_above_0999"] == sum(s["truth_hpd"] > 0.999 for s in steps)
    assert "min_cov_ratio_to_batch" in run
    (g,) = doc["summary"]
    assert g["frames"] == "iers" and g["angles"] == "radec" and g["epoch_utc"] == "2027-01-21T22:00:00Z"
    assert g["n_run_updates_with_hpd"] == 3
    assert g["fraction_updates_hpd_above_0999"] == pytest.approx(run["n_updates_hpd_above_0999"] / 3)
    # another spelling of the same instant is the same run (resumed, nothing re-run)
    assert cmd.run(_args(out, jobs=0, seeds=1, epoch="2027-01-21T22:00:00+00:00", frames="iers",
                         dynamics="ephemeris", angles="radec")) == 0
    assert list(_runs(out)) == [name]
    # paper runs: the ids and records of before (no sky keys)
    (paper,) = build_study_plan(["nrho"], ["hpgm"], [300], [1], max_observations=3, metric_samples=300)
    assert paper.run_id == "nrho__hpgm__N300__s1__M3" and paper == StudyRun("nrho", "hpgm", 300, 1, 3, 300)
    assert paper.as_dict() == {"scenario": "nrho", "method": "hpgm", "particles": 300, "seed": 1,
                               "max_observations": 3, "metric_samples": 300}
    with pytest.raises(ValueError, match="real sky"):
        build_study_plan(["nrho"], ["hpgm"], [300], [1], dynamics="ephemeris")
