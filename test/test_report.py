"""The HTML track report (hpgm_ros/analysis/report.py, `python -m hpgm_ros report`): what each
input draws, that the page is self-contained, and the geometry it draws against independent values."""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

pytest.importorskip("plotly")

from report_fixtures import small_run, track_documents  # noqa: E402

from hpgm_ros.analysis import report as rp  # noqa: E402
from hpgm_ros.cli import main  # noqa: E402


def _traces(fig) -> list[str]:
    return [t.name for t in fig.data]


def test_classify_each_document():
    run = small_run()
    assert rp.classify(run) == "experiment"
    assert rp.classify({"tracks": [], "steps": [], "scenario": "multi"}) == "multi"
    assert rp.classify({"meta": {}, "runs": [], "summary": []}) == "study"
    assert rp.classify({"n_used": 3}) == "track"
    assert rp.classify({"schema": "hpgm_ros.mixture/1"}) == "mixture"
    assert rp.classify({"hello": 1}) == rp.classify([1]) == "unknown"


def test_experiment_section_draws_truth_mean_clouds_and_bounds():
    run = small_run()
    n = len(run["steps"])
    assert n == 3 and set(run["snapshots"]) == {"1", "2", "3"}
    # the run file now carries the mean and the truth per update, and the mixture per snapshot
    for st in run["steps"]:
        assert np.allclose(np.subtract(st["mean_inertial"], st["truth_inertial"]), st["error_inertial"], atol=1e-6)
    snap = run["snapshots"]["3"]
    assert np.asarray(snap["means"]).shape == (len(snap["weights"]), 6)
    assert np.asarray(snap["covs"]).shape == (len(snap["weights"]), 6, 6)
    (sec,) = rp.sections_of([("run.json", run)])
    figs = rp._figures(sec)
    scene = _traces(figs[0])
    assert "truth" in scene and "posterior mean per update" in scene
    assert {"update 1: particles", "update 2: particles", "update 3: particles"} <= set(scene)
    assert any(t.endswith("3-sigma ellipsoids (heaviest components)") for t in scene if t)
    sigma = next(f for f in figs if "Cramer-Rao" in f.layout.title.text)
    assert _traces(sigma).count("CRLB") == 6
    cons = next(f for f in figs if "Consistency" in f.layout.title.text)
    np.testing.assert_allclose(cons.data[0].y, [s["nees"] for s in run["steps"]])
    gates = sorted(s.y0 for s in cons.layout.shapes)
    assert gates == [rp.HPD_GATE, rp.NEES_GATE]


def test_moon_of_each_frame_model():
    """Paper frames: the CR3BP Moon at the Earth-Moon distance L; real sky: the DE421 Moon, checked
    against ERFA's independent lunar theory (erfa.moon98, ~10 arcsec / ~30 km)."""
    from datetime import datetime, timezone

    from hpgm_ros.astro.constants import EARTH_MOON
    from hpgm_ros.astro.iers_frames import IersFrameModel, erfa_moon_gcrs_km

    t = np.array([0.0, 3600.0, 86400.0])
    paper = rp.Section(title="p", kind="experiment", frames="paper", epoch_utc=None)
    d = np.linalg.norm(rp._moon_positions(paper, t), axis=1)
    np.testing.assert_allclose(d, EARTH_MOON.length_km, rtol=1e-9)
    epoch = datetime(2027, 1, 21, 22, tzinfo=timezone.utc)
    real = rp.Section(title="r", kind="track", frames="iers", epoch_utc=epoch)
    de = rp._moon_positions(real, t)
    jd1, jd2 = IersFrameModel(epoch_utc=epoch).epochs(t).tdb_jd()
    ref = np.asarray(erfa_moon_gcrs_km(jd1, jd2))[..., :3]
    assert np.all(np.linalg.norm(de - ref, axis=1) < 100.0)
    assert np.all((3.5e5 < np.linalg.norm(de, axis=1)) & (np.linalg.norm(de, axis=1) < 4.1e5))


def test_ellipsoid_is_the_three_sigma_surface():
    cov = np.array([[4.0, 1.0, 0.0], [1.0, 9.0, 2.0], [0.0, 2.0, 16.0]])
    x, y, z = rp._ellipsoid(np.array([10.0, -5.0, 2.0]), cov)
    p = np.stack([x.ravel() - 10.0, y.ravel() + 5.0, z.ravel() - 2.0], 1)
    d2 = np.einsum("ni,ij,nj->n", p, np.linalg.inv(cov), p)
    np.testing.assert_allclose(d2, 9.0, rtol=1e-9)


def test_track_section_with_residuals_predictions_and_mixture(tmp_path):
    track, mix = track_documents(tmp_path)
    secs = rp.sections_of(rp.load_documents([track, mix]))
    assert len(secs) == 1                                  # the mixture joins its track
    sec = secs[0]
    assert sec.kind == "track" and sec.t_s.size == 6 and sec.t_s[0] == 0.0 and sec.t_s[-1] == 10 * 3600.0
    assert [s.label for s in sec.snapshots] == ["update 1", "update 3", "update 6"]
    figs = rp._figures(sec)
    res = next(f for f in figs if "Residuals" in f.layout.title.text)
    names = set(_traces(res))
    assert "G96 (not used: outlier)" in names and "G96" in names and "F51" in names
    assert "F51 (not used: outlier)" not in names
    assert "1 not used" in res.layout.title.text
    pred = next(f for f in figs if "Predictions" in f.layout.title.text)
    assert list(pred.data[0].error_y.array) == [2.0, 2.0, 2.0]
    # the mixture's draws: moments of the report's cloud match the mixture's position marginal
    sn = sec.snapshots[-1]
    m, P = rp._moments(sn.weights, sn.means, sn.covs)
    assert np.all(np.abs(sn.particles.mean(0) - m[:3]) < 5 * np.sqrt(np.diag(P)[:3]) / np.sqrt(1000))


def test_track_without_residuals_degrades(tmp_path):
    track, mix = track_documents(tmp_path, residuals=False)
    (sec,) = rp.sections_of(rp.load_documents([track]))     # the mixture found through the `mixture` key
    titles = [f.layout.title.text for f in rp._figures(sec)]
    assert not any("Residuals" in t or "Predictions" in t for t in titles)
    assert any("Earth-Moon" in t for t in titles)
    doc = json.loads(open(track).read())
    doc["mixture"] = str(tmp_path / "missing.json")
    (sec,) = rp.sections_of([("t.json", doc)])
    assert any("no mixture JSON" in n for n in sec.notes)


def test_multi_and_study_sections():
    h = [{"t_s": 3600.0 * i, "mean_inertial": [3e5 + i, 1e5, 0, 0, 0, 0], "std_inertial": [10] * 6} for i in range(3)]
    multi = {"scenario": "multi", "steps": [], "seed": 1, "gospa": [{"update": 1, "distance": 5.0, "localisation": 4.0}],
             "truth_trajectories": {"nrho": {"t_s": [0.0, 3600.0], "states_inertial": [[3e5, 1e5, 0, 0, 0, 0]] * 2}},
             "tracks": [{"id": "a" * 36, "truth_label": "nrho", "history": h, "final": None},
                        {"id": "b" * 36, "truth_label": None, "history": h, "final": None}]}
    (sec,) = rp.sections_of([("m.json", multi)])
    scene = _traces(rp._figures(sec)[0])
    assert "truth nrho" in scene and sum(n.startswith("track ") for n in scene) == 2
    study = {"meta": {"n_runs": 2}, "summary": [{"scenario": "nrho", "method": "hpgm-refine", "particles": 100,
                                                "n_runs": 2, "n_consistent": 1, "median_ratio_std_enu_to_crlb": [1] * 6,
                                                "median_runtime_s": 3.0}],
             "runs": [{"scenario": "nrho", "method": "hpgm-refine", "particles": 100, "seed": s,
                       "final": {"std_enu": [2.0] * 6, "crlb_std_enu": [1.0] * 6, "nees": 3.0 * s, "truth_hpd": 0.5}}
                      for s in (1, 2)]}
    (sec,) = rp.sections_of([("s.json", study)])
    figs = rp._figures(sec)
    assert len(figs) == 2 and list(figs[0].data[0].y) == [2.0, 2.0]


def test_page_is_self_contained_and_cli(tmp_path, capsys):
    path = tmp_path / "run.json"
    path.write_text(json.dumps(small_run()))
    track, mix = track_documents(tmp_path)
    out = tmp_path / "report.html"
    assert main(["report", str(path), track, mix, "--out", str(out)]) == 0
    page = out.read_text()
    assert "report: wrote" in capsys.readouterr().out
    # plotly's JS inlined once, nothing fetched: no external script, stylesheet or font
    assert page.count("plotly.js v") >= 1 and len(page) > 3_000_000
    assert not re.search(r"<script[^>]+src=", page) and not re.search(r"<link[^>]+href=['\"]?https?:", page)
    assert page.count("class='fig'") == len(re.findall(r'id="fig\d+"', page)) >= 8
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"hello": 1}))
    assert main(["report", str(bad), "--out", str(tmp_path / "x.html")]) == 2
    assert "not an experiment, track, mixture or study" in capsys.readouterr().err


def test_report_option_of_experiment_track_and_study(tmp_path, capsys):
    """``--report`` on experiment (snapshots of the first, middle and last update), track and study."""
    run, page = tmp_path / "run.json", tmp_path / "e.html"
    assert main(["experiment", "--scenario", "nrho", "--particles", "300", "--max-observations", "3",
                 "--metric-samples", "500", "--quiet", "--json", str(run), "--report", str(page)]) == 0
    assert set(json.loads(run.read_text())["snapshots"]) == {"1", "2", "3"}
    # the snapshots draw from their own stream: the run's numbers are those of a run without --report
    plain = tmp_path / "plain.json"
    assert main(["experiment", "--scenario", "nrho", "--particles", "300", "--max-observations", "3",
                 "--metric-samples", "500", "--quiet", "--json", str(plain)]) == 0
    for a, b in zip(json.loads(plain.read_text())["steps"], json.loads(run.read_text())["steps"], strict=True):
        assert all(a[k] == b[k] for k in ("std_inertial", "nees", "truth_hpd", "mean_inertial", "entropy"))
    assert "update 2: particles" in page.read_text()
    tdm, oem = tmp_path / "o.tdm", tmp_path / "o.oem"
    assert main(["tdm", "write", "--scenario", "nrho", "--kind", "azel", "--out", str(tdm), "--seed", "2",
                 "--max-observations", "3"]) == 0
    assert main(["track", str(tdm), "--frames", "paper", "--dynamics", "cr3bp", "--particles", "300", "--oem",
                 str(oem), "--report", str(tmp_path / "t.html")]) == 0
    text = (tmp_path / "t.html").read_text()
    assert "posterior mean per update" in text and "update 3: particles" in text
    assert main(["study", "--out", str(tmp_path / "st"), "--particles", "200", "--seeds", "1", "--max-observations",
                 "2", "--metric-samples", "300", "--jobs", "0", "--report", str(tmp_path / "s.html")]) == 0
    assert "Final consistency per run with the gates" in (tmp_path / "s.html").read_text()
    assert capsys.readouterr().err.count("report: wrote") == 3


def test_residual_rms_per_site_shows_both_axes_of_the_used_observations(tmp_path):
    """The 'RMS per site' panel draws the RA cos Dec and the Dec RMS of each site's used
    observations (the outlier left out), each equal to the RMS computed here from the document."""
    track, mix = track_documents(tmp_path)
    (sec,) = rp.sections_of(rp.load_documents([track, mix]))
    res = next(f for f in rp._figures(sec) if "Residuals" in f.layout.title.text)
    bars = {t.name: float(t.y[0]) for t in res.data if t.type == "bar" and "RMS" in t.name}
    for stn in ("F51", "G96"):
        used = [r for r in sec.residuals if r["stn"] == stn and r["used"]]
        for key, axis in (("dra_cosdec_arcsec", "RA cos Dec"), ("ddec_arcsec", "Dec")):
            want = float(np.sqrt(np.mean([r[key] ** 2 for r in used])))
            assert bars[f"{stn} RMS {axis}"] == pytest.approx(want, rel=1e-12)
