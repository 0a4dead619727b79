"""Check the measurement modelling of a ``track --json`` fit of the Chang'e 5-T1 arc, near perigee too.

    python -m hpgm_ros track examples/change5t1/astrometry.txt --json > fit.json
    .venv/bin/python scripts/change5t1_checks.py fit.json

The fitted trajectory (``final``, propagated with the same point-mass DE421 dynamics) is observed
twice: by the model ``track`` uses (``AstrometricRaDecModel``: the MPC parallax constants turned
into a WGS-84 site, UTC -> TT/UT1 and the Earth's orientation of
:mod:`hpgm_ros.astro.earth_orientation`, the linear closed-form light time with the Earth's
barycentric velocity), and by an independent chain: astropy's ``Time`` (UTC -> TDB, its own leap
second and IERS tables) and ``EarthLocation.get_gcrs_posvel`` (its own IAU 2006/2000A, UT1 and polar
motion) of the site placed at the parallax constants themselves (a = 6378.137 km), the Earth's
barycentric position from the DE421 file at t and t - tau (no linearisation), the object propagated
to t - tau exactly, iterated to |p| = c tau. Printed: the largest difference of the two over the arc
(mas), and for the fast last night (Jan 20) the size of each effect that could be missing or wrong
(UT1 - UTC, polar motion, the diurnal and annual aberration that astrometric positions must NOT
carry, the site's velocity in the light time, the equatorial radius of the parallax constants), the
timing offset each station's residuals imply (their projection on the predicted motion) and the
residuals split along and across the motion. docs/TRACKING_REAL.md quotes the output.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
from collections import defaultdict

import numpy as np

from hpgm_ros.analysis.models import build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.ephemeris import de421
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.hpgm import FilterConfig
from hpgm_ros.formats import read_observations, to_measurements
from hpgm_ros.formats.obscodes import BUILTIN_PATH
from hpgm_ros.formats.utc import epoch_of

DATA = pathlib.Path(__file__).resolve().parents[1] / "examples" / "change5t1" / "astrometry.txt"
C_KM_S = 299792.458
MAS = ARCSEC_RAD / 1000.0


def _parallax_constants(codes) -> dict:
    """code -> (east longitude deg, rho cos phi', rho sin phi') from the packaged MPC list (by column)."""
    out = {}
    for ln in BUILTIN_PATH.read_text(errors="replace").splitlines():
        if len(ln) >= 30 and ln[:3] in codes:
            try:
                out[ln[:3]] = (float(ln[4:13]), float(ln[13:21]), float(ln[21:30]))
            except ValueError:
                pass
    return out


def _radec(p):
    p = np.asarray(p, float)
    return np.array([math.atan2(p[1], p[0]) % (2 * math.pi), math.asin(p[2] / np.linalg.norm(p))])


def _diff(a, b):
    """(RA cos Dec, Dec) difference a - b, rad."""
    d = a - b
    d[0] = (d[0] + math.pi) % (2 * math.pi) - math.pi
    return np.array([d[0] * math.cos(b[1]), d[1]])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fit_json")
    ap.add_argument("--whole-arc", action="store_true",
                    help="fit every observation of the file from the JSON's final state first (a JSON of part of the arc)")
    ap.add_argument("--refit", action="store_true",
                    help="also refit the arc from the fit's state with point masses and with Earth J2")
    args = ap.parse_args()
    from astropy import units as u
    from astropy.coordinates import EarthLocation
    from astropy.time import Time
    from astropy.utils import iers
    iers.conf.auto_download = False            # astropy-iers-data's bundled tables only

    doc = json.loads(pathlib.Path(args.fit_json).read_text().strip().splitlines()[-1])
    keys = {(r["utc"], r["stn"]) for r in doc["residuals"]}
    obs = sorted((o for o in read_observations(DATA).observations
                  if args.whole_arc or (str(o.epoch_utc), o.station) in keys), key=lambda o: o.epoch_utc)
    epoch = obs[0].epoch_utc.to_datetime(leap_second="floor")
    models = build_models(frames="iers", epoch_utc=epoch, site=obs[0].site, sigma_rad=ARCSEC_RAD, angles="radec",
                          dynamics="ephemeris", force_model="point-mass")
    filt = models.make_filter(FilterConfig(n_particles=100))
    fe = epoch_of(models.epoch_utc)
    ms = to_measurements(obs, fe)
    fin = doc["final"]
    x_fit, t_fit = np.array(fin["state_gcrs_km"], float), epoch_of(fin["utc"]).seconds_since(fe)
    dyn = filt.dynamics
    if args.whole_arc:
        # the batch fit of every observation of the file, from the JSON's final state
        from hpgm_ros.analysis.orbit_fit import fit_orbit
        t_last = ms[-1].t_s
        x0 = propagate_eci(x_fit[None], t_fit, t_last, dyn, rtol=1e-12, atol=1e-14).states_eci
        fit = fit_orbit(x0, t_last, ms, filt.sensor, dynamics=dyn, model_for=filt.sensor_for, rtol=filt.config.rtol,
                        atol=filt.config.atol, sigma_time_s=np.array([o.sigma_time_s for o in obs]))
        x_fit, t_fit = fit.state, fit.t_s
        rr = fit.residual_rad / ARCSEC_RAD
        doc["residuals"] = [{"utc": str(o.epoch_utc), "stn": o.station, "dra_cosdec_arcsec": rr[i, 0] * math.cos(o.z_rad[1]),
                             "ddec_arcsec": rr[i, 1]} for i, o in enumerate(obs)]
        print(f"whole-arc refit (point masses): used {fit.n_used}/{len(obs)}, chi2 {fit.chi2:.1f} / {fit.dof}, "
              f"ok {fit.ok}, problems {fit.problems}, state {np.array2string(x_fit, precision=4)}")
    print(f"frame epoch {models.epoch_utc.isoformat()} UTC = JD {dyn.epoch_jd_tdb:.9f} TDB here, "
          f"{Time(models.epoch_utc, scale='utc').tdb.jd:.9f} by astropy")

    def state_at(t):
        return propagate_eci(x_fit[None], t_fit, t, dyn, rtol=1e-12, atol=1e-14).states_eci[0]

    par = _parallax_constants({o.station for o in obs})
    eph = de421()
    k = eph._kernel

    def earth_bcrs(jd1, jd2):
        return k[0, 3].compute(jd1, jd2) + k[3, 399].compute(jd1, jd2)

    worst, rows = np.zeros(2), []
    for o, m in zip(obs, ms, strict=True):
        t = m.t_s
        sensor = filt.sensor_for(m)
        x = state_at(t)
        ours = sensor.predict(x, t)
        tt = Time(o.epoch_utc.to_datetime(leap_second="floor"), scale="utc")   # (no leap second in the arc)
        lon, rc, rs = par[o.station]
        a = 6378.137
        loc = EarthLocation.from_geocentric(a * rc * math.cos(math.radians(lon)), a * rc * math.sin(math.radians(lon)),
                                            a * rs, unit=u.km)
        pos, vel = loc.get_gcrs_posvel(tt)
        s = pos.xyz.to_value(u.km)
        vs = vel.xyz.to_value(u.km / u.s)
        tdb = tt.tdb
        e_t = earth_bcrs(tdb.jd1, tdb.jd2)
        tau = np.linalg.norm(x[:3] - s) / C_KM_S
        for _ in range(4):
            xr = state_at(t - tau)
            p = earth_bcrs(tdb.jd1, tdb.jd2 - tau / 86400.0) - e_t + xr[:3] - s
            tau = np.linalg.norm(p) / C_KM_S
        indep = _radec(p)
        d = _diff(ours, indep)
        worst = np.maximum(worst, np.abs(d))
        ve = (earth_bcrs(tdb.jd1, tdb.jd2 + 0.5 / 86400) - earth_bcrs(tdb.jd1, tdb.jd2 - 0.5 / 86400))
        rows.append(dict(o=o, t=t, x=x, s=s, vs=vs, ve=ve, p=p, tau=tau, z=indep, tt=tt, sensor=sensor,
                         lon=lon, rc=rc, rs=rs, loc=loc))
    print(f"ours - independent (astropy sites/time, DE421 Earth, exact light time), largest over "
          f"{len(rows)} observations:"
          f" RA cos Dec {worst[0] / MAS * 1e3:.1f} uas, Dec {worst[1] / MAS * 1e3:.1f} uas")

    res = {(r["utc"], r["stn"]): r for r in doc["residuals"]}
    by = defaultdict(list)
    for r in rows:
        by[(str(r["o"].epoch_utc)[:10], r["o"].station)].append(r)
    print("\nper night and station: n, range km, light time s, rate \"/s, sizes of effects (arcsec), "
          "timing offset implied (s), residual RMS along / across the motion (arcsec)")
    sums = {"n": 0, "res2": np.zeros(2), "time2": np.zeros(2)}
    for (day, stn), rs_ in sorted(by.items()):
        eff = defaultdict(float)
        along, across, num, den, vs_, tvar = [], [], 0.0, 0.0, [], []
        for r in rs_:
            o, p = r["o"], r["p"]
            rng = np.linalg.norm(p)
            # UT1 - UTC: the site rotated by that time (its velocity x dUT1)
            dut1 = float(r["tt"].delta_ut1_utc)
            eff["UT1-UTC"] = max(eff["UT1-UTC"], np.linalg.norm(np.cross(r["vs"] * dut1, p / rng)) / rng / ARCSEC_RAD)
            # polar motion: the site displaced by W - I (xp, yp)
            xp, yp = iers.earth_orientation_table.get().pm_xy(r["tt"])
            dpm = math.hypot(xp.to_value(u.rad), yp.to_value(u.rad)) * 6371.0
            eff["polar motion"] = max(eff["polar motion"], dpm / rng / ARCSEC_RAD)
            # aberration an apparent position would carry (must not be applied to astrometric ones)
            eff["diurnal aberration"] = max(eff["diurnal aberration"],
                                            np.linalg.norm(np.cross(r["vs"], p / rng)) / C_KM_S / ARCSEC_RAD)
            eff["annual aberration"] = max(eff["annual aberration"],
                                           np.linalg.norm(np.cross(r["ve"], p / rng)) / C_KM_S / ARCSEC_RAD)
            # the site's velocity wrongly in the light time: p - tau v_site
            eff["site velocity in light time"] = max(eff["site velocity in light time"],
                                                     np.linalg.norm(np.cross(r["tau"] * r["vs"], p / rng)) / rng / ARCSEC_RAD)
            # parallax constants in units of 6378.140 km (IAU 1976) instead of 6378.137 km
            eff["a = 6378.140 km"] = max(eff["a = 6378.140 km"], 0.003 / rng / ARCSEC_RAD)
            eff["range"] = rng
            eff["tau"] = r["tau"]
            # motion on the sky: a 1 s difference of the predicted angles
            z1 = r["sensor"].predict(state_at(r["t"] + 0.5), r["t"] + 0.5)
            z0 = r["sensor"].predict(state_at(r["t"] - 0.5), r["t"] - 0.5)
            rate = _diff(z1, z0) / ARCSEC_RAD                      # arcsec/s, RA cos Dec and Dec
            eff["rate"] = max(eff["rate"], float(np.linalg.norm(rate)))
            q = res[(str(o.epoch_utc), o.station)]
            v = np.array([q["dra_cosdec_arcsec"], q["ddec_arcsec"]])
            uhat = rate / np.linalg.norm(rate)
            along.append(float(v @ uhat))
            across.append(float(v[0] * -uhat[1] + v[1] * uhat[0]))
            vs_.append(v)
            tvar.append((rate * o.sigma_time_s) ** 2)
            num += float(v @ rate)
            den += float(rate @ rate)
        dt, sdt = num / den, 1.0 / math.sqrt(den)              # per 1" of noise per axis
        print(f"{day} {stn} n={len(rs_):2d} {eff['range']:9.0f} km tau {eff['tau']:.3f} s rate {eff['rate']:6.2f}\"/s | "
              + ", ".join(f"{k_} {v_:.3f}" for k_, v_ in eff.items() if k_ not in ("range", "tau", "rate"))
              + f" | dt {dt:+.3f} s (+-{sdt:.3f} per 1\") | along {np.sqrt(np.mean(np.square(along))):.2f}"
              f" across {np.sqrt(np.mean(np.square(across))):.2f} | RMS RA cos Dec, Dec "
              f"{np.sqrt(np.mean(np.square(vs_), axis=0))[0]:.2f}, {np.sqrt(np.mean(np.square(vs_), axis=0))[1]:.2f}"
              f" (timing sigma {o.sigma_time_s:.3f} s: {np.sqrt(np.mean(tvar, axis=0))[0]:.2f},"
              f" {np.sqrt(np.mean(tvar, axis=0))[1]:.2f})")
        sums["n"] += len(rs_)
        sums["res2"] += np.sum(np.square(vs_), axis=0)
        sums["time2"] += np.sum(tvar, axis=0)
    print(f"all: RMS RA cos Dec, Dec {np.sqrt(sums['res2'] / sums['n'])[0]:.3f}, {np.sqrt(sums['res2'] / sums['n'])[1]:.3f};"
          f" the timing rounding alone would give {np.sqrt(sums['time2'] / sums['n'])[0]:.3f},"
          f" {np.sqrt(sums['time2'] / sums['n'])[1]:.3f} (RMS of rate x sigma_time)")
    if args.refit:
        _refit(obs, ms, filt, x_fit, t_fit, epoch)


def _refit(obs, ms, filt, x_fit, t_fit, epoch) -> None:
    """The batch fit of the whole arc again from the fit's state, point masses and J2: RMS per axis, of Jan 20."""
    from hpgm_ros.analysis.orbit_fit import fit_orbit
    sig_t = np.array([o.sigma_time_s for o in obs])
    jan20 = np.array([str(o.epoch_utc).startswith("2022-01-20") for o in obs])
    cos_d = np.cos([o.z_rad[1] for o in obs])
    for fm in ("point-mass", "j2"):
        mdl = build_models(frames="iers", epoch_utc=epoch, site=obs[0].site, sigma_rad=ARCSEC_RAD, angles="radec",
                           dynamics="ephemeris", force_model=fm)
        f = mdl.make_filter(FilterConfig(n_particles=100))
        fit = fit_orbit(x_fit[None], t_fit, ms, f.sensor, dynamics=f.dynamics, model_for=f.sensor_for,
                        rtol=f.config.rtol, atol=f.config.atol, sigma_time_s=sig_t)
        r = fit.residual_rad / ARCSEC_RAD
        r[:, 0] *= cos_d
        u = fit.used

        def rms(sel, r=r):
            return np.sqrt(np.mean(r[sel] ** 2, axis=0))
        a, b = rms(u), rms(u & jan20)
        print(f"refit {fm}: used {int(u.sum())}, chi2 {fit.chi2:.1f} / {fit.dof}, RMS RA cos Dec {a[0]:.3f}\" "
              f"Dec {a[1]:.3f}\" (Jan 20: {b[0]:.3f}\", {b[1]:.3f}\"; without Jan 20: "
              f"{rms(u & ~jan20)[0]:.3f}\", {rms(u & ~jan20)[1]:.3f}\"), combined {np.sqrt(np.mean(a ** 2)):.3f}\"")


if __name__ == "__main__":
    main()
