#!/usr/bin/env python3
"""The filter's posterior after two observations against the exact one (paper sky).

    python scripts/two_obs_exact.py l2 11,21 [--draws 3000] [--components 300] [--override JSON]

Two two-angle observations leave a two-dimensional sheet of states; their posterior under the prior
box, ``1_box(x(t_1)) exp(-|r(x)|^2 / 2)`` (``r`` the four whitened residuals; the flow's
``|det dx(t_1)/dx_2|`` is 1), is sampled by the change of variables of
``hpgm_ros.filters.two_obs.two_observation_posterior`` (the four residuals and the two ranges along
the lines of sight; Gauss-Newton with the filter's own propagator and STM).  Its density is the same
at every point of the sheet's centre line, so the truth's exact HPD level is the chi-square(4) CDF
of its residual chi2 (printed with the pool's own weighted share of draws below it, a check of the
weights).

Per seed it runs ``experiment`` to two observations (the filter's update 2 is that of the full run)
and prints the filter's NEES / HPD of the truth, the exact level, the draws solved and the pool's
ESS and CPU; where the truth sits in the exact posterior (weighted quantiles of its geocentric
distance and speed); the share of the exact posterior's mass above the filter's own 0.99 / 0.999
levels (measured with the filter's particles); the truth's HPD under a Gaussian mixture fitted to
the exact pool (the draws clustered unweighted by ``cluster_particles``, each cluster's Gaussian its
draws' moments, its weight their summed weight); and the sheet's curvature at the truth's end: the
whitened residual (in measurement sigmas, RMS over the four angles) of the tangent-plane
extrapolation from the pool draw nearest the truth by 1 %, 2 % and 5 % of either range, against the
Gauss-Newton solution there.

Where the update-2 representation loses the truth (docs/RESULTS.md, "The exact two-observation
posterior at update 2"), it also prints: the truth's HPD level under the PGM-II step's own target
``prior(x) p(z_2 | x)`` (the step's particles as its draws: the clustered prior mixture of the
propagated update-1 particles times the second observation's likelihood) and the median whitened
chi2 of the first observation's two angles over the step's particles (the prior mixture's width
across the first line of sight); and for the pool's mixture with weights refitted by density
matching (``filters/two_obs.density_matched_weights``: non-negative least squares so that the mixture's density
at every pool draw is proportional to the exact density there, ``exp(-chi2 / 2)``) and for the
equal blend of those weights with the mass weights: the truth's HPD and the exact mass above the
mixture's own 0.99 / 0.999 levels (measured with 4,000 draws of that mixture).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy.stats import chi2 as chi2_dist
from three_obs_exact import run_capturing  # this directory: scripts run as files

from hpgm_ros.analysis import experiment as E
from hpgm_ros.filters import stages as S
from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.metrics import truth_hpd
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm2 import angles_log_likelihood
from hpgm_ros.filters.refine import history_residuals
from hpgm_ros.filters.two_obs import density_matched_weights, two_observation_posterior


def _pool_mixture(pool, w, rng, k, min_points):
    cr = cluster_particles(pool, rng, n_components=k, min_points=min_points)
    wk = np.bincount(cr.labels, weights=w, minlength=cr.mixture.n_components)
    keep = wk > 0
    return GaussianMixture.from_components(wk[keep] / wk[keep].sum(), cr.mixture.means[keep], cr.mixture.covs[keep],
                                           regularize=True)


def _own_levels(mix: GaussianMixture, x: np.ndarray, rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """HPD level of every point of ``x`` under ``mix``, from ``n`` draws of ``mix``."""
    ls = np.sort(mix.logpdf(mix.sample(n, rng)))
    return 1.0 - np.searchsorted(ls, mix.logpdf(x)) / n


def _reweighted(mix: GaussianMixture, w: np.ndarray) -> GaussianMixture:
    keep = w > 0
    return GaussianMixture(w[keep] / w[keep].sum(), mix.means[keep], mix.covs[keep])


def _run_capturing_prior(scenario, particles, seed, overrides):
    """``run_capturing`` to two observations, also keeping the prior and measurement of every PGM-II
    update (the last one is update 2's)."""
    calls: list = []
    real = S.pgm2_update

    def wrapped(prior, meas, *args, **kw):
        calls.append((prior, meas))
        return real(prior, meas, *args, **kw)

    S.pgm2_update = wrapped
    try:
        return (*run_capturing(scenario, particles, seed, 2, overrides), calls)
    finally:
        S.pgm2_update = real


def _curvature(sp, truth, obs, sensor, hr, steps=(0.01, 0.02, 0.05)):
    """RMS whitened-angle error (sigmas) of the tangent-plane step from the pool draw nearest the
    truth (in log range) by a relative range step, against the solved state of that step."""
    r_t = np.log([np.linalg.norm(truth[:3]), np.linalg.norm(truth[:3])])
    i = int(np.argmin(np.sum((np.log(sp.ranges) - r_t) ** 2, axis=1)))
    x0, G0, rho = sp.pool[i], sp.jacobians[i], sp.ranges[i]
    r0, _, _ = history_residuals(x0[None], obs[1].t_s, obs, sensor, jacobian=False, **hr)
    out = []
    for h in steps:
        row = []
        for j in (4, 5):
            dg = np.zeros(6)
            dg[j] = h * rho[j - 4]
            x_lin = x0 + np.linalg.solve(G0, dg)
            r1, _, ok = history_residuals(x_lin[None], obs[1].t_s, obs, sensor, jacobian=False, **hr)
            row.append(float(np.sqrt(np.mean((r1[0] - r0[0]) ** 2))) if ok[0] else float("nan"))
        out.append(row)
    return rho, out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=("nrho", "l2", "butterfly"))
    ap.add_argument("seeds", help="comma-separated seeds")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--draws", type=int, default=3000, help="draws of the exact posterior")
    ap.add_argument("--components", type=int, default=300, help="starting k of the pool's clustering")
    ap.add_argument("--min-points", type=int, default=7, help="the pool clustering's min_points")
    ap.add_argument("--override", default="{}", help="config_overrides as JSON")
    a = ap.parse_args()
    for seed in map(int, a.seeds.split(",")):
        t0 = time.process_time()
        f, states, res, calls = _run_capturing_prior(a.scenario, a.particles, seed, json.loads(a.override))
        st, step = states[1], res["steps"][1]
        sc = E.ExperimentSpec(a.scenario, "hpgm-refine", a.particles, seed).build_scenario()
        obs = tuple(sc.observations)[:2]
        truth = sc.truth_eci(np.array([o.t_s for o in obs]))[-1]
        hr = dict(rtol=f.config.rtol, atol=f.config.atol, dynamics=f.dynamics, model_for=f.sensor_for)
        r_t, _, _ = history_residuals(truth[None], obs[1].t_s, obs, f.sensor, jacobian=False, **hr)
        c2_t = float(r_t[0] @ r_t[0])
        t1 = time.process_time()
        sp = two_observation_posterior(obs, f.sensor, f.config.prior_box, a.draws, np.random.default_rng(seed),
                                       rho_max_km=f.config.pgm2.rho_max_km, **hr)
        cpu_pool = time.process_time() - t1
        print(f"{a.scenario} seed {seed:3d} update 2: filter {step['stage']} K={st.mixture.n_components} NEES "
              f"{step['nees']:.2f} HPD {step['truth_hpd']:.4f}; truth residual chi2 {c2_t:.2f}, exact level "
              f"{chi2_dist.cdf(c2_t, 4):.3f}", flush=True)
        if sp.pool is None or sp.weights is None:
            print(f"  exact: no pool ({sp.reason})")
            continue
        P, w = sp.pool, sp.weights
        r_p, _, _ = history_residuals(P, obs[1].t_s, obs, f.sensor, jacobian=False, **hr)
        c2_p = np.sum(r_p * r_p, axis=1)
        d_p, v_p = np.linalg.norm(P[:, :3], axis=1), np.linalg.norm(P[:, 3:], axis=1)
        print(f"  exact: {a.draws} draws, solved {sp.solved:.3f}, ESS {sp.ess:.0f}, {cpu_pool:.1f} s CPU; pool "
              f"residual chi2 weighted mean {w @ c2_p:.2f} (chi-square(4): 4), weighted share below the "
              f"truth's {w[c2_p < c2_t].sum():.3f}")
        print(f"  truth in the exact posterior: geocentric distance {np.linalg.norm(truth[:3]):.0f} km at weighted "
              f"quantile {w[d_p < np.linalg.norm(truth[:3])].sum():.2e}, speed {np.linalg.norm(truth[3:]):.4f} "
              f"km/s at {w[v_p < np.linalg.norm(truth[3:])].sum():.2e}; exact median speed "
              f"{np.interp(0.5, np.cumsum(w[np.argsort(v_p)]), np.sort(v_p)):.2f} km/s")
        lp = st.mixture.logpdf(st.particles)
        lvl = np.mean(lp[None, :] > st.mixture.logpdf(P)[:, None], axis=1)
        print(f"  exact mass above the filter's own level 0.99: {w[lvl > 0.99].sum():.3f}, 0.999: "
              f"{w[lvl > 0.999].sum():.3f}")
        pm = _pool_mixture(P, w, np.random.default_rng(1), a.components, a.min_points)
        print(f"  mixture fitted to the exact pool: K={pm.n_components}, truth HPD "
              f"{truth_hpd(pm, truth, np.random.default_rng(2), n_samples=4000):.4f}")
        prior, meas2 = calls[-1]
        if not isinstance(prior, GaussianMixture):
            print("  update 2 was not a PGM-II update of a prior mixture")
        else:
            s2 = f.sensor_for(meas2)
            lq = prior.logpdf(st.particles) + angles_log_likelihood(st.particles, meas2, s2)
            lq_t = float(prior.logpdf(truth[None])[0] + angles_log_likelihood(truth[None], meas2, s2)[0])
            r_s, _, _ = history_residuals(st.particles, obs[1].t_s, obs, f.sensor, jacobian=False, **hr)
            print(f"  the step's own target prior x likelihood: truth level {np.mean(lq > lq_t):.4f} (its particles); "
                  f"first observation's chi2 over them: median {np.median(np.sum(r_s[:, :2] ** 2, axis=1)):.3g}, "
                  f"truth {float(r_t[0, :2] @ r_t[0, :2]):.2f}")
        w_dens = density_matched_weights(pm, P, -0.5 * c2_p)
        for name, wk in (("density-matched", w_dens), ("half mass, half density", 0.5 * (pm.weights + w_dens))):
            m2 = _reweighted(pm, wk)
            lv2 = _own_levels(m2, P, np.random.default_rng(3))
            print(f"  pool mixture, {name} weights: {np.count_nonzero(wk > 0)} of {pm.n_components} components kept, "
                  f"truth HPD {truth_hpd(m2, truth, np.random.default_rng(2), n_samples=4000):.4f}; exact mass above "
                  f"its own 0.99 / 0.999: {w[lv2 > 0.99].sum():.3f} / {w[lv2 > 0.999].sum():.3f}")
        lv_m = _own_levels(pm, P, np.random.default_rng(3))
        print(f"  pool mixture, mass weights: exact mass above its own 0.99 / 0.999: {w[lv_m > 0.99].sum():.3f} / "
              f"{w[lv_m > 0.999].sum():.3f}")
        rho, curv = _curvature(sp, truth, obs, f.sensor, hr)
        print(f"  sheet curvature at the draw nearest the truth (ranges {rho[0]:.0f}, {rho[1]:.0f} km): tangent-plane "
              "error (sigmas, first/second range) at steps 1/2/5 %: "
              + "; ".join(f"{c[0]:.2g}/{c[1]:.2g}" for c in curv))
        print(f"  cpu {time.process_time() - t0:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
