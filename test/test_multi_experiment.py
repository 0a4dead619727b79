"""End-to-end offline multi-target run (analysis.multi_experiment) and its experiment --json contract."""
from __future__ import annotations

import argparse
import json
import uuid
from dataclasses import replace

import numpy as np
import pytest

from hpgm_ros.analysis.multi_experiment import MULTI_STEP_KEYS, run_multi_experiment
from hpgm_ros.commands import experiment as experiment_cmd
from hpgm_ros.filters.pgm2 import MCMCConfig
from hpgm_ros.scenarios.multi import build_multi_scenario

#: small and quick: few chains, 6 batches (the first ~3.7 h)
KW = dict(metric_samples=300, predict_particles=200, max_batches=6,
          config_overrides={"pgm2": {"mcmc": MCMCConfig(n_chains=40, burn_in=2, thin=1)}})


@pytest.fixture(scope="module")
def scenario():
    return build_multi_scenario(seed=2, clutter_rate=0.3)


@pytest.fixture(scope="module")
def result(scenario):
    return run_multi_experiment(200, 2, scenario=scenario, **KW)


def test_contract_keys(result):
    for k in ("scenario", "method", "particles", "seed", "fuse", "n_observations", "config", "bounds", "steps",
              "final", "failed_at_step", "error", "first_inconsistent_step", "total_runtime_s",
              "tracks", "false_tracks", "swaps", "missed_objects", "gospa"):
        assert k in result, k
    assert result["scenario"] == "multi" and result["error"] is None
    assert len(result["steps"]) == len(result["gospa"]) == 6
    assert all(set(MULTI_STEP_KEYS) <= set(s) for s in result["steps"])
    for g in result["gospa"]:
        assert g["c"] == result["gospa_params"]["c_km"] == 10000.0 and g["p"] == 2.0 and g["alpha"] == 2.0
        assert g["distance"] ** 2 == pytest.approx(g["localisation"] + g["missed"] + g["false"])
    assert [g["update"] for g in result["gospa"]] == list(range(1, 7))
    assert isinstance(result["false_tracks"], int) and isinstance(result["swaps"], int)
    assert set(result["missed_objects"]) <= {"nrho", "butterfly", "l2"}
    assert result["config"]["prior_velocity_km_s"] == 3.0 and result["config"]["gate_probability"] == 0.0
    assert result["tracks"]                       # something is confirmed within the first 6 batches
    for t in result["tracks"]:
        assert uuid.UUID(t["id"]).version == 4
        assert t["confirmed_at_update"] is not None and 1 <= t["confirmed_at_update"] <= 6
        assert t["truth_label"] in (None, "nrho", "butterfly", "l2")
        if t["truth_label"] is not None:
            assert {"std_enu", "nees", "truth_hpd"} <= set(t["final"]) and len(t["final"]["std_enu"]) == 6
    json.dumps(result, allow_nan=False)


def test_tracker_never_sees_the_labels(scenario, result):
    """Renaming every hidden label changes the scoring, never what the tracker did."""
    blind = replace(scenario, batches=tuple(replace(b, labels=tuple("nrho" for _ in b.labels))
                                            for b in scenario.batches))
    other = run_multi_experiment(200, 2, scenario=blind, **KW)
    assert [s["started"] for s in other["steps"]] == [s["started"] for s in result["steps"]]
    assert [s["confirmed"] for s in other["steps"]] == [s["confirmed"] for s in result["steps"]]
    assert [s["deleted"] for s in other["steps"]] == [s["deleted"] for s in result["steps"]]


def test_experiment_command_multi(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    experiment_cmd.add_arguments(parser)
    out = tmp_path / "multi.json"
    args = parser.parse_args(["--scenario", "multi", "--method", "hpgm", "--particles", "200", "--seed", "3",
                              "--json", str(out), "--max-observations", "3", "--metric-samples", "300",
                              "--clutter-rate", "0.5"])
    assert experiment_cmd.run(args) == 0
    d = json.loads(out.read_text())
    assert d["particles"] == 200 and d["seed"] == 3 and d["clutter_rate"] == 0.5 and len(d["gospa"]) == 3
    text = capsys.readouterr().out
    assert "multi-target" in text and "false tracks" in text


@pytest.mark.slow
def test_paired_reference_equals_a_track_that_took_every_detection():
    """One tracking session per track: a track that took every detection of its object from the
    first one is the single-target session on those detections, bit for bit, with its streams."""
    sc = build_multi_scenario(seed=2)
    r = run_multi_experiment(300, 2, scenario=sc, single_target_reference=True, metric_samples=300, max_batches=12)
    n_det = {lab: sum(l == lab for b in sc.batches[:12] for l in b.labels) for lab in sc.labels}
    checked = 0
    for t in r["tracks"]:
        lab = t["truth_label"]
        if lab is None or t["purity"] != 1.0 or t["n_associated"] != n_det[lab]:
            continue
        paired = r["single_target"][lab]["paired"]
        assert paired["identical_to_track"] is True, lab
        assert paired["std_enu"] == pytest.approx(t["final"]["std_enu"], rel=1e-6)
        checked += 1
    assert checked >= 1


def test_track_history_and_truth_trajectories(result, scenario):
    """Each confirmed track's history (the report's trajectories): batch epochs in order, the mean
    and sigma of its posterior; the truth trajectories are the scenario's truth at the batch epochs."""
    batch_t = [s["t_s"] for s in result["steps"]]
    for tr in result["tracks"]:
        h = tr["history"]
        assert h, tr["id"]
        ts = [r["t_s"] for r in h]
        assert ts == sorted(set(ts)) and set(ts) <= set(batch_t)
        assert all(len(r["mean_inertial"]) == 6 and min(r["std_inertial"]) > 0 for r in h)
        if tr["final"] and tr["final"].get("std_inertial") and ts[-1] == tr["final"]["t_s"]:
            np.testing.assert_allclose(h[-1]["std_inertial"], tr["final"]["std_inertial"], rtol=1e-9)
    for lab, tt in result["truth_trajectories"].items():
        np.testing.assert_allclose(tt["states_inertial"], scenario.truth_eci(lab, np.array(tt["t_s"])), rtol=1e-12)
