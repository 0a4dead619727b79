#!/usr/bin/env python3
"""Size of each force on a real highly eccentric Earth orbit: the Chang'e 5-T1 stage (2014-065B).

The initial state is the published Find_Orb osculating solution of the 2022 January arc
(projectpluto.com/temp/dscovr.htm; epoch 2022-01-21.0 TT, geocentric J2000 equator, taken here
as GCRS axes: the frame bias is 0.02 arcsec), converted from Keplerian elements with the DE421
GM of the Earth.  From that state the script propagates ``--days`` days with each named force
model of ``analysis.models.FORCE_MODELS`` (SRP with ``--amr`` m^2/kg, Cr = 1) and prints

* the position difference from the point-mass run at the end (km) and the largest difference
  along the way, also as the angle seen from the geocentre (arcsec) -- what an angles-only fit
  would have to absorb;
* along the point-mass trajectory, the mean and largest size (km/s^2) of each perturbing
  acceleration: J2, J3 + J4, SRP (with its lit fraction), and for scale the Moon's and the
  Sun's tides (direct minus indirect term).

Usage (docs/REALSKY.md, "Force models"; ~10 s)::

    python scripts/force_model_sizes.py [--days 5] [--amr 0.027] [--elements reference.json] [--points 480] [--json]

(negative ``--days``: backward, over the observation arc of 2022 Jan 16-21.)

``--elements`` reads the ``find_orb_elements_jan_arc`` block of a JSON file shaped like
``/work/shared/data/real/change5t1/reference.json``; the default uses the same values, written
below with their source.  Times: TT = TDB to < 2 ms (JD 2459600.5).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from hpgm_ros.analysis.models import FORCE_MODELS
from hpgm_ros.astro import ephemeris_dynamics as ed
from hpgm_ros.astro.ephemeris import DE421_GM_KM3_S2
from hpgm_ros.astro.propagation import EphemerisModel
from hpgm_ros.scenarios.realsky import force_model_options

#: Find_Orb, 111 observations 2022 Jan 15-20 (projectpluto.com/temp/dscovr.htm), epoch JD 2459600.5 TT.
CHANGE5T1_ELEMENTS = {"epoch_jd_tt": 2459600.5, "a_km": 295911.94259, "e": 0.889824677, "i_deg": 27.0092517,
                      "raan_deg": 17.8212832, "argp_deg": 149.2278077, "mean_anomaly_deg": 0.1621535087}


def kepler_to_state(a, e, i, raan, argp, M, mu):
    """Cartesian state (km, km/s) of Keplerian elements (angles in rad), elliptic."""
    E = M
    for _ in range(50):
        E -= (E - e * math.sin(E) - M) / (1 - e * math.cos(E))
    nu = 2 * math.atan2(math.sqrt(1 + e) * math.sin(E / 2), math.sqrt(1 - e) * math.cos(E / 2))
    p = a * (1 - e * e)
    r = p / (1 + e * math.cos(nu))
    rp = np.array([r * math.cos(nu), r * math.sin(nu), 0.0])
    vp = math.sqrt(mu / p) * np.array([-math.sin(nu), e + math.cos(nu), 0.0])
    cO, sO, ci, si, cw, sw = math.cos(raan), math.sin(raan), math.cos(i), math.sin(i), math.cos(argp), math.sin(argp)
    Q = np.array([[cO * cw - sO * sw * ci, -cO * sw - sO * cw * ci, sO * si],
                  [sO * cw + cO * sw * ci, -sO * sw + cO * cw * ci, -cO * si],
                  [sw * si, cw * si, ci]])
    return np.concatenate([Q @ rp, Q @ vp])


def accelerations(x_km, t_s, epoch_jd, amr):
    """Perturbing accelerations (km/s^2) along a trajectory: differences of the model RHS."""
    L, T = ed.LENGTH_UNIT_KM, ed.TIME_UNIT_S
    unit = np.array([L, L, L, ed.VELOCITY_UNIT_KM_S] * 1 + [ed.VELOCITY_UNIT_KM_S] * 2)
    xs, ts = x_km / unit, t_s / T

    def acc(**kw):
        return ed.ephemeris_rhs(xs, ts, ed.EphemerisRHS(epoch_jd, **kw))[:, 3:] * L / T**2

    earth = acc(gm_km3_s2={"moon": 0.0, "sun": 0.0})
    pm = acc()
    j2 = acc(j2=True) - pm
    j34 = acc(j2=True, j3=True, j4=True) - pm - j2
    srp_m = ed.EphemerisRHS(epoch_jd, area_to_mass_m2_kg=amr)
    srp = acc(area_to_mass_m2_kg=amr) - pm
    moon = acc(gm_km3_s2={"sun": 0.0}) - earth
    sun = acc(gm_km3_s2={"moon": 0.0}) - earth
    nu = srp_m.lit_fraction(xs, ts)
    out = {}
    for name, a in (("J2", j2), ("J3+J4", j34), (f"SRP (A/m {amr} m^2/kg)", srp), ("Moon tide", moon),
                    ("Sun tide", sun)):
        n = np.linalg.norm(a, axis=1)
        out[name] = {"mean_km_s2": float(n.mean()), "max_km_s2": float(n.max())}
    out["lit_fraction_min"] = float(nu.min())
    out["central_km_s2_at_perigee"] = float(np.linalg.norm(earth, axis=1).max())
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--days", type=float, default=5.0, help="propagation span, days (default 5)")
    ap.add_argument("--amr", type=float, default=0.027, help="area-to-mass ratio of the SRP models, m^2/kg")
    ap.add_argument("--elements", help="JSON with a find_orb_elements_jan_arc block (default: built-in values)")
    ap.add_argument("--points", type=int, default=480, help="output times along the span (default 480)")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    el = dict(CHANGE5T1_ELEMENTS)
    if args.elements:
        with open(args.elements, encoding="utf-8") as f:
            ref = json.load(f)["find_orb_elements_jan_arc"]
        el.update({k: ref[k] for k in ("a_km", "e", "i_deg", "raan_deg", "argp_deg", "mean_anomaly_deg")})
    mu = DE421_GM_KM3_S2["earth"]
    x0 = kepler_to_state(el["a_km"], el["e"], *np.radians([el["i_deg"], el["raan_deg"], el["argp_deg"],
                                                             el["mean_anomaly_deg"]]), mu)
    jd = el["epoch_jd_tt"]
    ts = np.linspace(0.0, args.days * 86400.0, max(args.points, 1) + 1)[1:]
    runs = {}
    for fm in FORCE_MODELS:
        kw = force_model_options(fm, amr_m2_per_kg=args.amr if fm.endswith("-srp") else None)
        res = EphemerisModel(jd, **kw).propagate_eci(x0[None, :], 0.0, ts, rtol=1e-12, atol=1e-14)
        if not np.all(res.ok):
            print(f"{fm}: propagation stopped (status {res.status})", file=sys.stderr)
            return 1
        runs[fm] = res.states_eci[:, 0]
    base = runs["point-mass"]
    rng_km = np.linalg.norm(base[:, :3], axis=1)
    doc = {"object": "Chang'e 5-T1 stage (2014-065B)", "epoch_jd_tt": jd, "days": args.days,
           "amr_m2_per_kg": args.amr, "state0_gcrs_km": x0.tolist(),
           "perigee_km": float(rng_km.min()), "apogee_km": float(rng_km.max()), "vs_point_mass": {}}
    for fm, s in runs.items():
        if fm == "point-mass":
            continue
        d = np.linalg.norm(s[:, :3] - base[:, :3], axis=1)
        ang = d / rng_km / (math.pi / 180 / 3600)
        doc["vs_point_mass"][fm] = {"end_km": float(d[-1]), "max_km": float(d.max()),
                                    "end_arcsec": float(ang[-1]), "max_arcsec": float(ang.max())}
    d = np.linalg.norm(runs["j2-srp"][:, :3] - runs["j2"][:, :3], axis=1)
    doc["srp_alone"] = {"end_km": float(d[-1]), "max_km": float(d.max()),
                        "max_arcsec": float((d / rng_km).max() / (math.pi / 180 / 3600))}
    doc["accelerations"] = accelerations(base, ts, jd, args.amr)
    if args.json:
        print(json.dumps(doc, indent=1))
        return 0
    print(f"{doc['object']}: {args.days:g} days from JD {jd} TT, range {doc['perigee_km']:.0f} .. "
          f"{doc['apogee_km']:.0f} km, SRP A/m = {args.amr} m^2/kg, Cr = 1")
    print(f"{'model':<16}{'end km':>12}{'max km':>12}{'end arcsec':>12}{'max arcsec':>12}   (vs point-mass)")
    for fm, v in doc["vs_point_mass"].items():
        print(f"{fm:<16}{v['end_km']:>12.2f}{v['max_km']:>12.2f}{v['end_arcsec']:>12.1f}{v['max_arcsec']:>12.1f}")
    s = doc["srp_alone"]
    print(f"{'SRP alone':<16}{s['end_km']:>12.2f}{s['max_km']:>12.2f}{'':>12}{s['max_arcsec']:>12.1f}   (j2-srp vs j2)")
    print(f"{'acceleration':<28}{'mean km/s^2':>14}{'max km/s^2':>14}")
    for name, v in doc["accelerations"].items():
        if isinstance(v, dict):
            print(f"{name:<28}{v['mean_km_s2']:>14.3e}{v['max_km_s2']:>14.3e}")
    print(f"central gravity at perigee {doc['accelerations']['central_km_s2_at_perigee']:.3e} km/s^2; "
          f"smallest lit fraction on the way {doc['accelerations']['lit_fraction_min']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
