"""Experiment runner and CLI: JSON contract, determinism, failure recording, orbit-derived bounds."""
import json
import math

import pytest

from hpgm_ros.analysis import experiment
from hpgm_ros.analysis.experiment import STEP_KEYS, bounds_from_orbit, run_experiment
from hpgm_ros.cli import main
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.characteristics import characteristic

SMALL = dict(max_observations=3, metric_samples=1000)
RUNTIME_KEYS = ("runtime_s", "metrics_runtime_s")


@pytest.fixture(scope="module")
def scenario():
    return build_scenario("nrho", seed=3)


@pytest.fixture(scope="module")
def tiny(scenario):
    return run_experiment("nrho", "hpgm", 1000, 3, scenario=scenario, **SMALL)


def _strip(obj):
    """Drop wall-clock fields so two runs can be compared number for number."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in RUNTIME_KEYS and k != "total_runtime_s"}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def test_json_contract_keys_and_types(tiny):
    r = json.loads(json.dumps(tiny, allow_nan=False))   # strict JSON: no NaN anywhere
    for key in ("scenario", "method", "particles", "seed", "steps", "final", "total_runtime_s",
                "failed_at_step", "error"):
        assert key in r
    assert (r["scenario"], r["method"], r["particles"], r["seed"]) == ("nrho", "hpgm", 1000, 3)
    assert [s["stage"] for s in r["steps"]] == ["pgm2", "pgm2", "pgm1"]
    assert r["failed_at_step"] is None and r["error"] is None
    from hpgm_ros.astro.dynamics import default_backend
    assert r["propagator"] == default_backend()          # the backend the run's numbers came from
    for s in r["steps"]:
        assert set(STEP_KEYS) <= set(s)
        for key in ("std_inertial", "std_enu", "crlb_std_inertial", "crlb_std_enu"):
            assert len(s[key]) == 6 and all(isinstance(v, float) and v > 0 for v in s[key])
        assert isinstance(s["t_s"], float) and isinstance(s["n_components"], int)
        assert isinstance(s["entropy"], float) and isinstance(s["nees"], float)
        assert 0.0 <= s["truth_hpd"] <= 1.0 and isinstance(s["consistent"], bool)
        assert s["runtime_s"] >= 0.0
    pgm2, pgm1 = r["steps"][0], r["steps"][2]
    assert 0.0 < pgm2["accept_rate"] <= 1.0 and pgm2["ess"] > 0
    assert pgm1["accept_rate"] is None and pgm1["ess"] is None
    assert r["final"] == r["steps"][-1]
    # the final inertial sigma is the RSS-consistent ENU sigma (a rotation keeps the trace)
    f = r["final"]
    assert sum(v * v for v in f["std_enu"][:3]) == pytest.approx(sum(v * v for v in f["std_inertial"][:3]))


def test_same_seed_same_numbers(tiny, scenario):
    again = run_experiment("nrho", "hpgm", 1000, 3, scenario=scenario, **SMALL)
    assert _strip(again) == _strip(tiny)


def test_metrics_do_not_touch_the_filter_stream(tiny, scenario):
    other = run_experiment("nrho", "hpgm", 1000, 3, scenario=scenario, max_observations=3, metric_samples=300)
    for a, b in zip(other["steps"], tiny["steps"], strict=False):
        assert a["std_inertial"] == b["std_inertial"] and a["nees"] == b["nees"]


def test_kf_buffer_steps_are_null(scenario):
    r = run_experiment("nrho", "kfpgm", 1000, 3, scenario=scenario, config_overrides={"kf": {"fit_observations": 2,
                                                                                            "poly_degree": 1}}, **SMALL)
    stages = [s["stage"] for s in r["steps"]]
    assert stages == ["kf_buffer", "kf_iod", "pgm1"]
    buf = r["steps"][0]
    for key in ("n_components", "entropy", "std_inertial", "std_enu", "nees", "truth_hpd", "accept_rate", "ess"):
        assert buf[key] is None
    assert len(buf["crlb_std_inertial"]) == 6      # the bound exists from the first observation
    json.dumps(r, allow_nan=False)


def test_failure_is_recorded_not_raised(scenario, monkeypatch):
    real = experiment.Filter.update

    def flaky(self, state, obs, rng, bounds=None):
        if state.n_updates == 1:
            raise RuntimeError("only 3 particles survived propagation")
        return real(self, state, obs, rng, bounds)

    monkeypatch.setattr(experiment.Filter, "update", flaky)
    r = run_experiment("nrho", "hpgm", 1000, 3, scenario=scenario, **SMALL)
    assert r["failed_at_step"] == 2 and "RuntimeError" in r["error"]
    assert len(r["steps"]) == 1 and r["final"] == r["steps"][0]


def test_bad_arguments():
    with pytest.raises(ValueError):
        run_experiment("moon", "hpgm", 1000, 1)
    with pytest.raises(ValueError):
        run_experiment("nrho", "ekf", 1000, 1)
    with pytest.raises(ValueError):
        run_experiment("nrho", "hpgm", 1000, 1, config_overrides={"no_such_field": 1}, max_observations=1)


def test_bounds_from_orbit_contain_the_truth(scenario):
    b = bounds_from_orbit(scenario, "range,rates,energy,jacobi", margin=0.1)
    assert b.names == ("range", "rates", "energy", "jacobi")
    t = scenario.observation_times_s
    x = scenario.truth_eci(t)
    for tk, xk in zip(t, x, strict=False):
        assert b.indicator(xk[None], tk, scenario.site, scenario.model)[0]
    lo, hi = b.bounds["range"]
    r = characteristic("range", x, t, scenario.site, scenario.model)
    assert lo[0] < r.min() and r.max() < hi[0] and 3e5 < lo[0] and hi[0] < 5e5   # km, NRHO from Earth
    jlo, jhi = b.bounds["jacobi"]
    c = characteristic("jacobi", x[0], t[0], scenario.site, scenario.model)
    assert jlo[0] < c < jhi[0] and jhi[0] - jlo[0] == pytest.approx(2e-3 * abs(c), rel=1e-3)
    wide = bounds_from_orbit(scenario, ["range"], margin=0.5)
    assert wide.bounds["range"][0][0] < lo[0] and wide.bounds["range"][1][0] > hi[0]
    with pytest.raises(ValueError):
        bounds_from_orbit(scenario, ["mass"])


def test_fused_run_records_the_fusion(scenario):
    r = run_experiment("nrho", "hpgm", 1000, 3, fuse=("range",), scenario=scenario, max_observations=1,
                       metric_samples=500)
    s = r["steps"][0]
    assert s["fused"] == ["range"]     # fused inside the PGM-II sampler (fused_fraction is not reported there)
    assert r["bounds"]["range"]["unit"] == "km"
    # knowing the range band shrinks the first posterior along the line of sight
    base = run_experiment("nrho", "hpgm", 1000, 3, scenario=scenario, max_observations=1, metric_samples=500)
    assert math.prod(s["std_inertial"][:3]) < math.prod(base["steps"][0]["std_inertial"][:3])


def test_cli_writes_json_and_prints_a_table(tmp_path, capsys):
    out = tmp_path / "run.json"
    rc = main(["experiment", "--scenario", "nrho", "--method", "pgm2-enkf", "--particles", "1000", "--seed", "2",
               "--json", str(out), "--max-observations", "3", "--metric-samples", "500", "--fuse", "range"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "pos sig km" in text and "final std ENU" in text and "enkf" in text
    d = json.loads(out.read_text())
    assert d["method"] == "pgm2-enkf" and d["fuse"] == ["range"] and len(d["steps"]) == 3
    assert d["steps"][-1]["n_components"] == 1 and d["steps"][-1]["entropy_method"] == "closed-form"
    with pytest.raises(SystemExit):
        main(["experiment", "--fuse", "mass"])


def test_summarize_runs_medians_and_custody(tmp_path, capsys):
    def run(method, seed, sds, flags, failed=None):
        steps = [{"index": i + 1, "stage": "pgm1", "consistent": c, "std_enu": sds, "crlb_std_enu": [1.0] * 6,
                  "std_inertial": sds} for i, c in enumerate(flags)]
        final = dict(steps[-1]) if steps else None
        return {"method": method, "seed": seed, "particles": 100, "steps": steps, "final": final,
                "failed_at_step": failed, "total_runtime_s": float(seed),
                "first_inconsistent_step": next((s["index"] for s in steps if s["consistent"] is False), None)}

    runs = [run("hpgm", 1, [100.0] * 3 + [0.01] * 3, [True, False, True]),
            run("hpgm", 2, [300.0] * 3 + [0.03] * 3, [True, True, True]),
            run("hpgm", 3, [2000.0] * 3 + [0.01] * 3, [True, True, True]),
            run("pgm1", 1, [1.0] * 6, [True, False, False]),
            run("pgm1", 2, [1.0] * 6, [True], failed=2)]
    s = experiment.summarize_runs(runs)
    h, p = s["hpgm"], s["pgm1"]
    assert h["median_final_std_enu"] == [300.0] * 3 + [0.01] * 3
    assert h["consistent"] == [True, True, True] and h["n_meeting_limits"] == 2   # seed 3 too wide
    assert h["first_inconsistent_step"] == [2, None, None] and h["lost_from_step"] == [None, None, None]
    assert p["lost_from_step"] == [2, None] and p["n_failed"] == 1 and p["consistent"] == [False, False]
    assert h["median_runtime_s"] == 2.0
    files = []
    for i, r in enumerate(runs):
        f = tmp_path / f"r{i}.json"
        f.write_text(json.dumps(r))
        files.append(str(f))
    assert main(["experiment", "--summarize", *files, "--json", str(tmp_path / "sum.json")]) == 0
    out = capsys.readouterr().out
    assert "| hpgm | 3 | 300, 300, 300 |" in out and "| pgm1 | 2 (1 raised) |" in out
    assert json.loads((tmp_path / "sum.json").read_text())["hpgm"]["n_runs"] == 3


def test_the_step_record_is_the_json_contract():
    """A typed record per update: its fields cover STEP_KEYS and its JSON keeps the field order."""
    from dataclasses import fields

    from hpgm_ros.analysis.experiment import ExperimentSpec, StepRecord

    names = [f.name for f in fields(StepRecord)]
    assert set(STEP_KEYS) <= set(names)
    rec = StepRecord(index=1, t_s=0.0, stage="pgm2")
    assert list(rec.as_json()) == [n for n in names if n != "metrics_error"]
    rec.metrics_error = "singular"
    assert rec.as_json()["metrics_error"] == "singular"
    spec = ExperimentSpec("nrho", "hpgm", 100, 1, fuse="range, rates,range")
    assert spec.fuse == ("range", "rates") and spec.truth_dynamics == "cr3bp" and spec.amr_of("j2-srp") > 0
    with pytest.raises(ValueError, match="needs dynamics 'ephemeris'"):
        ExperimentSpec("nrho", "hpgm", 100, 1, force_model="j2")
    with pytest.raises(ValueError, match="unknown scenario"):
        ExperimentSpec("mars", "hpgm", 100, 1)
