"""The benchmark command runs end to end on tiny sizes and writes the JSON contract (no timing asserted)."""
import json

import pytest

from hpgm_ros.cli import main


def test_bench_filter_and_propagate_json(tmp_path):
    out = tmp_path / "bench.json"
    rc = main(["bench", "propagate", "filter", "--sizes", "300", "--repeats", "1", "--subsample", "3",
               "--json", str(out)])
    assert rc == 0
    doc = json.loads(out.read_text())
    names = {r["name"] for r in doc["results"]}
    assert {"propagate_40min", "propagate_24h", "cluster", "pgm1_update", "pgm2_first_update",
            "pgm2_second_update", "nrho_pass_hpgm", "propagate_40min_ephemeris",
            "propagate_24h_ephemeris"} <= names
    # the ephemeris-dynamics cases sit beside the CR3BP ones, measured in the same run
    assert set(doc["ephemeris_vs_cr3bp_wall_ratio"]) == {"propagate_40min@300", "propagate_24h@300"}
    assert set(doc["ephemeris_vs_cr3bp_cpu_ratio"]) == set(doc["ephemeris_vs_cr3bp_wall_ratio"])
    assert doc["ephemeris_rhs_kernel_evals_per_s"] > 0 and doc["rhs_kernel_evals_per_s"] > 0
    body = doc["ephemeris_body_evals_per_s"]
    assert body["interpolant"] > body["jplephem"] > 0 and body["interpolant_max_error_km"]["moon"] < 1e-3
    for r in doc["results"]:
        assert r["particles"] == 300
        assert r["wall_s"] > 0 and r["cpu_s"] >= 0 and r["peak_rss_mb"] > 0
    assert doc["propagation_speedup_vs_solve_ivp"] > 0
    # accuracy of the batch propagator against the tight reference, on the subsample
    assert all(r["max_pos_err_km_batch"] < 1.0 for r in doc["results"] if "max_pos_err_km_batch" in r)
    # every backend ran on the same clouds; the NRHO pass carries a per-stage profile
    from hpgm_ros.astro.dynamics import backend_available
    backends = doc["backends"]
    assert backends[0] == "numpy" and ("numba" in backends) == backend_available("numba")
    for b in backends[1:]:
        assert {f"propagate_40min_{b}", f"propagate_24h_prior_{b}", f"propagate_24h_ephemeris_{b}"} <= names
        assert doc["propagation_speedup_min_by_backend"][b] > 0
    assert doc["propagation_speedup_min_all_cases"] <= doc["propagation_speedup_vs_solve_ivp"]
    # the default backend is named, and is what the filter benchmark ran with
    from hpgm_ros.astro.dynamics import default_backend
    assert doc["default_backend"] == default_backend() in backends and doc["default_backend_reason"]
    assert doc["propagation_speedup_min_default_backend"] == \
        doc["propagation_speedup_min_by_backend"][doc["default_backend"]]
    prof = doc["filter_profile_s"]["nrho_pass_hpgm@300"]
    assert {"propagation", "clustering", "mcmc", "pgm2_update", "pgm1_update", "metrics", "other"} <= set(prof)
    assert prof["propagation"] > 0 and prof["mcmc"] > 0 and prof["metrics_per_update"] > 0
    passes = [r for r in doc["results"] if r["name"] == "nrho_pass_hpgm"]
    assert passes[0]["propagator"] == doc["default_backend"]
    assert sum(v for k, v in passes[0]["profile_s"].items() if k != "metrics_per_update") \
        == pytest.approx(passes[0]["wall_s"])
    assert passes[0]["repeats"] == 1 and passes[0]["wall_s_passes"] == [passes[0]["wall_s"]]
    assert passes[0]["cpu_s_passes"] == [passes[0]["cpu_s"]] and passes[0]["passes_identical"]


def test_bench_filter_pass_is_the_median_of_repeats(tmp_path):
    """The NRHO pass row is the median of ``--repeats`` passes, each from the same generator."""
    out = tmp_path / "bench.json"
    rc = main(["bench", "filter", "--sizes", "300", "--repeats", "3", "--json", str(out)])
    assert rc == 0
    row = next(r for r in json.loads(out.read_text())["results"] if r["name"] == "nrho_pass_hpgm")
    walls = row["wall_s_passes"]
    assert row["repeats"] == 3 and len(walls) == 3 and len(row["cpu_s_passes"]) == 3
    assert row["wall_s"] == sorted(walls)[1]
    assert row["cpu_s"] == row["cpu_s_passes"][walls.index(row["wall_s"])]
    assert row["passes_identical"]
