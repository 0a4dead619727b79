"""Compare a ``track --json`` fit of the Chang'e 5-T1 arc with the published Find_Orb elements.

    python -m hpgm_ros track examples/change5t1/astrometry.txt --json > fit.json
    .venv/bin/python scripts/change5t1_elements.py fit.json [--force-model point-mass|j2|j2-srp]

Propagates the fit's ``final`` state and covariance (linear, with the state-transition matrix of the
same dynamics: point masses by default, ``--force-model`` as the fit used) to Find_Orb's epoch,
2022-01-21.0 TT (JD 2459600.5 TT), converts them to osculating geocentric elements (GCRS axes;
J2000's mean equator differs from them by the 23 mas frame bias) with linear 1-sigma, and prints,
per element, ours, Find_Orb's (examples/change5t1/reference.json) and the difference in units of
Find_Orb's sigma and of the combined sigma.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib

import numpy as np

from hpgm_ros.analysis.models import build_models
from hpgm_ros.analysis.orbit_fit import elements_with_sigmas
from hpgm_ros.astro.frames import Site
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.formats.utc import epoch_of

REF = pathlib.Path(__file__).resolve().parents[1] / "examples" / "change5t1" / "reference.json"
#: 2022-01-21.0 TT in UTC: TT - UTC = 32.184 s + 37 leap seconds = 69.184 s.
EPOCH_UTC = "2022-01-20T23:58:50.816Z"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit_json")
    ap.add_argument("--force-model", default="point-mass")
    ap.add_argument("--amr", type=float, default=None)
    args = ap.parse_args()
    doc = json.loads(pathlib.Path(args.fit_json).read_text().strip().splitlines()[-1])
    ref = json.loads(REF.read_text())["find_orb_elements_jan_arc"]
    fin = doc["final"]
    e_fit = epoch_of(fin["utc"])
    models = build_models(frames="iers", epoch_utc=e_fit.to_datetime(), site=Site(0.0, 0.0, 0.0), sigma_rad=1e-6,
                          angles="radec", dynamics="ephemeris", force_model=args.force_model,
                          amr_m2_per_kg=args.amr)
    t1 = epoch_of(EPOCH_UTC).seconds_since(epoch_of(models.epoch_utc))
    t0 = e_fit.seconds_since(epoch_of(models.epoch_utc))
    p = propagate_eci(np.array(fin["state_gcrs_km"])[None], t0, t1, models.dynamics, rtol=1e-10, atol=1e-12, stm=True)
    phi = p.stm_eci[0]
    P = phi @ np.array(fin["cov_gcrs"]) @ phi.T
    el, sig = elements_with_sigmas(p.states_eci[0], P)
    names = {"a_km": ("a_km", "a_sigma_km"), "e": ("e", "e_sigma"), "i_deg": ("i_deg", "i_sigma_deg"),
             "raan_deg": ("raan_deg", "raan_sigma_deg"), "argp_deg": ("argp_deg", "argp_sigma_deg"),
             "mean_anomaly_deg": ("mean_anomaly_deg", None)}
    print(f"fit {fin['utc']} -> 2022-01-21.0 TT ({EPOCH_UTC} UTC), force model {args.force_model}")
    print(f"{'element':<18} {'ours':>16} {'sigma':>10} {'Find_Orb':>16} {'sigma':>10} {'d/sFO':>7} {'d/s':>7}")
    for k, (rk, rs) in names.items():
        d = el[k] - ref[rk]
        if k.endswith("_deg"):
            d = (d + 180.0) % 360.0 - 180.0
        s_ref = ref.get(rs) if rs else None
        both = math.hypot(sig[k], s_ref) if s_ref else sig[k]
        print(f"{k:<18} {el[k]:16.9g} {sig[k]:10.3g} {ref[rk]:16.9g} {s_ref if s_ref else float('nan'):10.3g} "
              f"{d / s_ref if s_ref else float('nan'):7.2f} {d / both:7.2f}")


if __name__ == "__main__":
    main()
