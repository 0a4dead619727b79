"""Does ``track``'s covariance at each update cover the information of the observations it has seen?

    .venv/bin/python scripts/track_update_coverage.py examples/change5t1/astrometry.txt --particles 5000

Runs ``track``'s filter (``commands.track.track_observations``, the command's defaults: frames iers,
DE421 point masses, gate 0.9999, seed 0) over an observation file, adds the consider parameters'
share to every update (``add_consider_shares``, as the command does), and at every update with at
least ``--min-obs`` observations fits the observations the filter had fused by batch least squares
(Levenberg-Marquardt from the filter's mean, the filter's own sigmas, no prior: the Laplace
posterior ``A^-1`` of the data so far). Printed per update: the number of observations, whether the
filter's history refit was accepted or refused (and why), the batch chi2, and the smallest
generalized eigenvalue of the filter's formal covariance and of the published one (formal +
consider) against ``A^-1`` (``analysis.experiment.cov_ratio_to_batch``: >= 1 covers the batch
posterior along every direction); ``--json OUT`` writes the rows. docs/TRACKING_REAL.md quotes it.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import pickle
import resource
import sys

import numpy as np


def main(argv=None) -> int:
    from hpgm_ros.analysis.experiment import cov_ratio_to_batch
    from hpgm_ros.analysis.models import build_models
    from hpgm_ros.analysis.orbit_fit import OrbitFitConfig, _fit_state
    from hpgm_ros.commands import track
    from hpgm_ros.filters.hpgm import FilterConfig
    from hpgm_ros.formats import merge, read_observations

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--particles", type=int, default=track.TRACK_PARTICLES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--force-model", default="point-mass", choices=track.FORCE_MODELS)
    ap.add_argument("--min-obs", type=int, default=4, help="fewest observations of a batch fit (default 4)")
    ap.add_argument("--json", default=None, metavar="OUT")
    ap.add_argument("--run-cache", default=None, metavar="FILE.pkl",
                    help="keep the filter's updates here (pickle) and reuse them when the file exists (same options)")
    a = ap.parse_args(argv)
    obs = merge(*[read_observations(f, require=False) for f in a.files])
    epoch = obs[0].epoch_utc.to_datetime(leap_second="floor")
    fields = ("epochs", "means", "covs", "histories", "history_folded", "refined", "models", "frame_epoch")
    if a.run_cache and pathlib.Path(a.run_cache).exists():
        with open(a.run_cache, "rb") as fh:
            saved = pickle.load(fh)
        run_ = track.TrackRun(**{k: saved[k] for k in fields})
        models = build_models(frames="iers", epoch_utc=epoch, site=obs[0].site, sigma_rad=track.FILTER_SIGMA_RAD,
                              angles=obs[0].kind, dynamics="ephemeris", force_model=a.force_model)
        run_.filter = models.make_filter(FilterConfig(n_particles=100))
    else:
        run_ = track.track_observations(obs, frames="iers", epoch_utc=epoch, dynamics="ephemeris",
                                        particles=a.particles, seed=a.seed, force_model=a.force_model)
        if a.run_cache:
            with open(a.run_cache, "wb") as fh:
                pickle.dump({k: getattr(run_, k) for k in fields}, fh)
    track.add_consider_shares(run_, amr_sigma=OrbitFitConfig().consider_amr_sigma)
    filt = run_.filter
    hr = dict(rtol=filt.config.rtol, atol=filt.config.atol, model_for=filt.sensor_for)
    published = run_.published_covs()
    rows = []
    for k, (e, mean, cov, pub, hist, (refined, why)) in enumerate(zip(
            run_.epochs, run_.means, run_.covs, published, run_.histories, run_.refined, strict=True)):
        if not hist or len(hist) < a.min_obs:
            continue
        t = e.seconds_since(run_.frame_epoch)
        x, P_b, chi2, converged, _ = _fit_state(np.asarray(mean, float)[None], t, list(hist), filt.sensor,
                                                filt.dynamics, OrbitFitConfig(), hr)
        row = {"update": k + 1, "utc": str(e), "n_obs": len(hist), "refined": refined, "refine_reason": why,
               "batch_chi2": float(chi2), "batch_converged": bool(converged),
               "ratio_formal": None, "ratio_published": None}
        if P_b is not None:
            row["ratio_formal"] = cov_ratio_to_batch(cov, P_b)
            row["ratio_published"] = cov_ratio_to_batch(pub, P_b)
            row["d2_filter_mean"] = float((x - mean) @ np.linalg.solve(P_b, x - mean))
        rows.append(row)
        print(f"{row['update']:4d} {row['utc'][:19]} n={row['n_obs']:3d} refit {str(refined):5s} "
              f"chi2 {chi2:8.1f} formal/batch {_g(row['ratio_formal'])} published/batch "
              f"{_g(row['ratio_published'])} {why[:60]}", flush=True)
    refused = [r for r in rows if r["refined"] is False and r["ratio_published"] is not None]
    usage = resource.getrusage(resource.RUSAGE_SELF)
    summary = {"n_rows": len(rows), "n_refused": len(refused),
               "min_ratio_formal_refused": min((r["ratio_formal"] for r in refused), default=None),
               "min_ratio_published_refused": min((r["ratio_published"] for r in refused), default=None),
               "min_ratio_formal": min((r["ratio_formal"] for r in rows if r["ratio_formal"] is not None), default=None),
               "min_ratio_published": min((r["ratio_published"] for r in rows if r["ratio_published"] is not None),
                                          default=None),
               "cpu_s": usage.ru_utime + usage.ru_stime, "particles": a.particles, "seed": a.seed,
               "force_model": a.force_model, "update_covariance": run_.basis()}
    print(json.dumps(summary))
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"rows": rows, "summary": summary}, fh, indent=1)
    return 0


def _g(v) -> str:
    return "  n/a" if v is None or not math.isfinite(v) else f"{v:5.2f}"


if __name__ == "__main__":
    sys.exit(main())
