"""The aggregation of scripts/dense_pass_study.py (no filter run: synthetic run files)."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

PATH = Path(__file__).resolve().parents[1] / "scripts" / "dense_pass_study.py"


@pytest.fixture(scope="module")
def mod():
    spec = importlib.util.spec_from_file_location("dense_pass_study", PATH)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def test_seed_lists(mod):
    assert mod.parse_seeds("1-4,9, 3") == [1, 2, 3, 4, 9]
    assert mod.parse_seeds("") == []


def test_clopper_pearson_exact_ends(mod):
    # k = 0: the upper end solves (1 - p)^n = alpha / 2; k = n mirrors it
    lo, hi = mod.clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** 0.1, rel=1e-9)
    lo, hi = mod.clopper_pearson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** 0.1, rel=1e-9)
    lo, hi = mod.clopper_pearson(12, 200)
    assert lo < 12 / 200 < hi


def _run(seed: int, hpd: list[float]) -> dict:
    steps = [{"index": i + 1, "truth_hpd": h} for i, h in enumerate(hpd)]
    keys = dict.fromkeys(("n_updates_with_hpd", "hpd_max_after_update_2", "updates_hpd_above_0999",
                          "min_cov_ratio_to_batch", "min_cov_ratio_to_batch_all_updates", "n_updates_one_gaussian",
                          "n_updates_nees_gaussian_above_gate", "n_monitor_alarms", "monitor_alarms", "final_index",
                          "final_ratio_enu", "final_nees", "final_truth_hpd", "n_refits_accepted", "failed_at_step",
                          "error"))
    return {**keys, "seed": seed, "n_observations": len(hpd), "cadence_s": 60.0, "method": "hpgm-refine",
            "particles": 2000, "metric_samples": 2000, "max_observations": len(hpd),
            "n_updates_hpd_above_0999": sum(h > 0.999 for h in hpd), "cpu_s": 1.0, "wall_s": 1.0, "steps": steps}


def test_summary_counts_a_seed_once_and_prefixes_only_runs_that_reach_them(mod, tmp_path):
    a, b = tmp_path / "short", tmp_path / "long"
    a.mkdir()
    b.mkdir()
    # seed 1 run twice: 4 updates (a prefix) and 6; seed 2 only 4 updates
    for d, run in ((a, _run(1, [0.1, 0.9995, 0.2, 0.3])), (b, _run(1, [0.1, 0.9995, 0.2, 0.3, 1.0, 1.0])),
                   (a, _run(2, [0.5, 0.5, 0.5, 0.99991]))):
        (d / f"seed_{run['seed']}.json").write_text(json.dumps(run))
    sm = mod.summarize([str(a), str(b)], prefixes=(4, 6))
    assert sm["seeds"] == [1, 2] and sm["n_pairs"] == 10
    assert sm["n_pairs_hpd_above_0999"] == 4 and sm["fraction_updates_hpd_above_0999"] == pytest.approx(0.4)
    lo, hi = sm["fraction_ci95"]
    assert lo < 0.4 < hi
    p4, p6 = sm["by_prefix"]
    assert (p4["updates_upto"], p4["n_pairs"], p4["n_above"], p4["n_runs_reaching"]) == (4, 8, 2, 2)
    assert (p6["updates_upto"], p6["n_pairs"], p6["n_above"], p6["n_runs_reaching"]) == (6, 6, 3, 1)
    assert sm["n_runs_with_any_hpd_above_0999"] == 2


def test_component_diagnostic_of_one_gaussian_is_its_nees(mod):
    rng = np.random.default_rng(3)
    A = rng.standard_normal((6, 6))
    C = A @ A.T + 6 * np.eye(6)
    m, x = rng.standard_normal(6), rng.standard_normal(6)
    d = mod.component_diagnostic({"t_s": 0.0, "weights": [1.0], "means": [m.tolist()], "covs": [C.tolist()],
                                  "truth": x.tolist()})
    nees = float((x - m) @ np.linalg.solve(C, x - m))
    assert d["truth_d2"][0] == pytest.approx(nees, rel=1e-12)
    assert d["nees_moment_matched"] == pytest.approx(nees, rel=1e-12)
    assert d["mean_offset_sigmas"][0] == pytest.approx(0.0, abs=1e-12)
    assert d["pos_sigma_max_km"][0] == pytest.approx(np.sqrt(np.linalg.eigvalsh(C[:3, :3])[-1]))
