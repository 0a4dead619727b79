"""Documents for the report tests: a short real experiment run and a track document with its
mixture JSON, residuals (one observation not used) and predictions, all made here (seeded)."""
from __future__ import annotations

import json
from datetime import datetime, timedelta, timezone

import numpy as np

from hpgm_ros.analysis.experiment import run_experiment
from hpgm_ros.formats.odm import write_mixture_json
from hpgm_ros.formats.utc import epoch_of

_RUN = {}


def small_run() -> dict:
    """``experiment`` on the NRHO pass, 3 observations, 400 particles, snapshots 1, 2, 3 (~2 s)."""
    if "run" not in _RUN:
        _RUN["run"] = json.loads(json.dumps(run_experiment(
            "nrho", "hpgm-refine", 400, 3, max_observations=3, metric_samples=1000, snapshot_steps=(1, 2, -1),
            snapshot_particles=300)))
    return _RUN["run"]


def track_documents(tmp_path, *, residuals: bool = True) -> tuple[str, str]:
    """A ``track --json`` document and its mixture JSON (real-sky frames, 2027 epoch), written to
    ``tmp_path``; returns their paths. The mixtures shrink along a lunar-distance arc."""
    rng = np.random.default_rng(5)
    t0 = datetime(2027, 1, 21, 22, 0, 0, tzinfo=timezone.utc)
    epochs, mixtures = [], []
    for i in range(6):
        epochs.append(epoch_of(t0 + timedelta(hours=2 * i)))
        k = 3 if i < 3 else 1
        base = np.array([3.0e5 + 500.0 * i, 1.5e5, 6.0e4, -0.3, 0.8, 0.2])
        scale = np.array([2e4, 2e4, 2e4, 0.1, 0.1, 0.1]) / (1 + 4 * i)
        means = base + rng.standard_normal((k, 6)) * scale
        covs = np.array([np.diag(scale ** 2) for _ in range(k)])
        w = np.full(k, 1.0 / k)
        mixtures.append((w, means, covs))
    mix_path = tmp_path / "run.mixture.json"
    write_mixture_json(epochs, mixtures, mix_path, object_name="TEST", object_id="TEST")
    doc = {"n_observations": 8, "n_used": 6, "n_rejected": {"gate": 1}, "final_epoch_utc": epochs[-1].iso(3),
           "final_mean_gcrs_km": None, "final_std_gcrs": None, "consistent_with": None,
           "models": {"frames": "iers", "angles": "radec", "dynamics": "ephemeris", "epoch_utc": t0.isoformat()},
           "files": [{"path": "obs.psv"}], "mixture": str(mix_path), "fit_ok": True,
           "rms_arcsec": {"ra_cosdec": 0.6, "dec": 0.5}}
    if residuals:
        doc["residuals"] = [{"utc": (t0 + timedelta(hours=i)).isoformat(), "stn": "G96" if i % 2 else "F51",
                             "dra_cosdec_arcsec": float(rng.normal(0, 0.6)) if i != 5 else 9.5,
                             "ddec_arcsec": float(rng.normal(0, 0.5)), "used": i != 5} for i in range(8)]
        doc["predictions"] = [{"utc": (t0 + timedelta(days=1, hours=i)).isoformat(), "stn": "G96", "ra_deg": 120.0,
                               "dec_deg": 20.0, "sigma_ra_cosdec_arcsec": 2.0, "sigma_dec_arcsec": 1.5,
                               "dra_cosdec_arcsec": 0.5 * i, "ddec_arcsec": -0.3 * i} for i in range(3)]
    track_path = tmp_path / "track.json"
    track_path.write_text(json.dumps(doc), encoding="utf-8")
    return str(track_path), str(mix_path)
