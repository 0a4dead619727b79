"""The section-5 reproduction: plan, statistics, snapshots and a tiny end-to-end run."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from hpgm_ros.analysis.experiment import run_experiment
from hpgm_ros.analysis.reproduce import GROUPS, PROFILES, STUDIES, STUDY_GROUPS, _stat, analyze, build_plan, render_markdown
from hpgm_ros.commands import reproduce as cmd


def _args(out, **kw):
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    argv = ["--out", str(out)]
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def test_plan_covers_every_study_once_per_group_and_seed():
    plan = build_plan(STUDIES, "full")
    labels = {g for s in STUDIES for g in STUDY_GROUPS[s]}
    assert len(plan) == len(labels) * PROFILES["full"].seeds
    assert len({s.run_id for s in plan}) == len(plan)
    # the shared groups (H-PGM and KF-PGM on the NRHO) are run once, not once per study
    assert sum(s.group == "nrho:hpgm" for s in plan) == PROFILES["full"].seeds
    # particle snapshots only for the first seed
    assert {s.seed for s in plan if s.keep_particles} == {1}
    # the limitation case is the linear two-observation fit
    lin = next(s for s in plan if s.group == "nrho:kfpgm-linear")
    assert lin.overrides == {"kf": {"fit_observations": 2, "poly_degree": 1}}
    sub = build_plan(["example2"], "quick", seeds=2)
    assert {s.group for s in sub} == set(STUDY_GROUPS["example2"]) and {s.seed for s in sub} == {1, 2}
    with pytest.raises(ValueError, match="unknown studies"):
        build_plan(["example9"])
    with pytest.raises(ValueError, match="seeds"):
        build_plan(["example1"], seeds=0)


def test_stat_is_median_and_interquartile_range_of_finite_values():
    s = _stat([1.0, 2.0, 3.0, 4.0, None, float("nan"), 100.0])
    assert s["n"] == 5 and s["median"] == 3.0 and s["p25"] == 2.0 and s["p75"] == 4.0
    assert s["min"] == 1.0 and s["max"] == 100.0
    assert _stat([None]) is None


def test_snapshots_do_not_change_the_filter_or_metrics_streams():
    kw = dict(max_observations=3, metric_samples=300)
    a = run_experiment("nrho", "hpgm", 400, 3, **kw)
    b = run_experiment("nrho", "hpgm", 400, 3, snapshot_steps=(2, -1), snapshot_particles=50, **kw)
    assert [s["entropy"] for s in a["steps"]] == [s["entropy"] for s in b["steps"]]
    assert [s["std_enu"] for s in a["steps"]] == [s["std_enu"] for s in b["steps"]]
    assert set(b["snapshots"]) == {"2", "3"}
    snap = b["snapshots"]["3"]
    assert np.asarray(snap["posterior"]).shape == (50, 6) and np.asarray(snap["prior"]).shape[1] == 6
    assert all(v > 0 for v in snap["prior_std_enu"]) and len(snap["truth"]) == 6
    assert a["snapshots"] == {}


def _finite_numbers(obj, path=""):
    """Yield (path, value) of every non-finite float in a JSON tree."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _finite_numbers(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _finite_numbers(v, f"{path}[{i}]")
    elif isinstance(obj, float) and not math.isfinite(obj):
        yield path, obj


def test_tiny_reproduce_end_to_end(tmp_path, capsys):
    out = tmp_path / "out"
    doc = tmp_path / "RESULTS.md"
    doc.write_text("# Results\n\nhand-written intro\n\n<!-- BEGIN GENERATED -->\nold\n<!-- END GENERATED -->\n\n"
                   "## Discussion\nkept\n")
    n = len(build_plan(STUDIES, "tiny"))
    rc = cmd.run(_args(out, profile="tiny", jobs=2, doc=doc))
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"{n}/{n} runs" in err
    res = json.loads((out / "results.json").read_text())
    assert set(res) == {"meta", "plan", "analysis", "runs"}
    assert res["meta"]["n_runs"] == len(res["runs"]) == n and res["meta"]["n_missing"] == 0
    assert set(res["analysis"]["studies"]) == set(STUDIES)
    assert set(res["analysis"]["groups"]) == {g for s in STUDIES for g in STUDY_GROUPS[s]}
    assert list(_finite_numbers(res)) == []
    # Table 2 numbers exist for both methods and are positive
    t2 = res["analysis"]["studies"]["example1"]["table2"]
    for key in ("hpgm_start", "hpgm_end", "kfpgm_start", "kfpgm_end"):
        assert all(s["median"] > 0 for s in t2[key]), key
    # H-PGM narrows the estimate over the pass (tiny: 9 updates, 600 particles)
    assert t2["hpgm_end"][0]["median"] < t2["hpgm_start"][0]["median"]
    # Fig. 14 differences are the per-seed entropy differences to the baseline run
    runs = res["runs"]
    base = next(r for r in runs.values() if r["spec"]["group"] == "nrho:hpgm")
    rng = next(r for r in runs.values() if r["spec"]["group"] == "nrho:hpgm+range")
    d = res["analysis"]["studies"]["fig14"]["range"]["entropy_diff"]
    assert d[2]["median"] == pytest.approx(rng["steps"][2]["entropy"] - base["steps"][2]["entropy"])
    assert rng["steps"][0]["fused"] == ["range"]
    # the late Jacobi variant fuses at its update, not at update 1
    late = next(r for r in runs.values() if r["spec"]["group"].startswith("nrho:hpgm+jacobi@"))
    at = late["spec"]["fuse_at_update"]
    assert at > 1 and all(s["fused"] == [] for s in late["steps"][:at - 1])
    # the Example 2 gap is found between the 3rd and 4th observations (the ~5-day blackout)
    l2 = res["analysis"]["studies"]["example2"]["l2:hpgm"]
    assert l2["before_gap"]["update"]["median"] == 3 and l2["after_gap"]["update"]["median"] == 4
    # plots produced: matplotlib is a default requirement, so a fresh clone writes the figures
    plots = res["meta"]["plots"]
    assert isinstance(plots, list), f"plots not made: {plots} ({err[-300:]})"
    assert plots and all((out / "figures" / p).stat().st_size < 400_000 for p in plots)
    assert (tmp_path / "figures" / plots[0]).exists()
    md = (out / "RESULTS.md").read_text()
    assert "Table 2" in md and "Fig. 14" in md and "| x (km) | 15370 |" in md
    text = doc.read_text()
    assert "hand-written intro" in text and "## Discussion\nkept" in text and "\nold\n" not in text
    assert "Table 2" in text
    # a second invocation reuses every run
    rc = cmd.run(_args(out, profile="tiny", jobs=1))
    err = capsys.readouterr().err
    assert rc == 0 and f"{n} already in" in err
    res2 = json.loads((out / "results.json").read_text())
    assert res2["meta"]["n_skipped"] == n
    assert res2["analysis"]["studies"]["example1"] == res["analysis"]["studies"]["example1"]


def test_analyze_and_render_handle_a_subset_and_missing_estimates():
    assert analyze([], ["example1"]) == {"groups": {}, "studies": {}}
    md = render_markdown({"meta": {}, "analysis": {"groups": {}, "studies": {}}})
    assert "Command" in md
    assert all(GROUPS[g]["scenario"] in ("nrho", "l2", "butterfly") for g in GROUPS)


def test_cli_refuses_bad_arguments(tmp_path, capsys):
    assert cmd.run(_args(tmp_path / "o", only="nonsense")) == 2
    assert "unknown studies" in capsys.readouterr().err
    assert cmd.run(_args(tmp_path / "o", jobs=0)) == 2


def test_without_matplotlib_the_plots_are_skipped_and_said_so(tmp_path, capsys, monkeypatch):
    from hpgm_ros.analysis import plots

    def no_mpl():
        raise plots.PlotsUnavailable("matplotlib is not installed (simulated)")
    monkeypatch.setattr(plots, "_plt", no_mpl)
    out = tmp_path / "o"
    assert cmd.run(_args(out, profile="tiny", only="limitations", jobs=1)) == 0
    err = capsys.readouterr().err
    assert "plots skipped (matplotlib is not installed" in err
    res = json.loads((out / "results.json").read_text())
    assert res["meta"]["plots"].startswith("skipped") and not (out / "figures").exists()
    assert set(res["analysis"]["studies"]) == {"limitations"}
    lim = res["analysis"]["studies"]["limitations"]
    assert set(lim) == {"nrho:kfpgm-linear", "nrho:pgm1"} and all(d["n_runs"] == 1 for d in lim.values())
    md = (out / "RESULTS.md").read_text()
    assert "Limitations" in md and "![" not in md and "Example 2" not in md
