#!/usr/bin/env python3
"""The filter's posterior after three observations against the exact one (paper sky).

    python scripts/three_obs_exact.py l2 7,13 [--draws 2000] [--override JSON]

Six angles determine the six states, so the posterior of the first three observations under the
prior box is ``exp(-|r(x)|^2 / 2) 1_box(x(t_1))`` (``r`` the whitened residuals of
filters/refine.history_residuals, the filter's own dynamics and tolerances) with no prior shape
left to approximate.  It is sampled exactly by a change of variables: the root ``x*`` of
``r(x) = 0`` (Levenberg-Marquardt from the filter's component means and the particles of
smallest chi2), then ``x(n)`` solving ``r(x) = -n`` for ``n ~ N(0, I_6)`` by Gauss-Newton from
``x* + J^-1 n``, weighted by ``1 / |det J(x)|`` (the draws' density is ``N(r(x)) |det J|``).  The
truth's exact HPD level is the weighted share of draws with a residual chi2 below the truth's.
Where the filter's root search (refine.find_roots) finds several roots it prints them (their
linearised masses ``1 / |det J|``); the draws are then of the first root's branch only.

Per seed it runs ``experiment`` to three observations (the ``experiment`` runner; the filter's
update 3 is that of the full run) and prints the filter's NEES / HPD of the truth, the HPD level
of the data's root under the filter's posterior (measured on its own particles), the exact HPD
of the truth, the exact posterior's draws solved and ESS, the filter's mean offset from the exact
mean in exact sigmas, the generalized eigenvalues of the filter's covariance in the exact one's
metric, and the share of the exact posterior's mass the filter puts above its own 0.999 level.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hpgm_ros.analysis import experiment as E
from hpgm_ros.filters import hpgm as H
from hpgm_ros.filters.refine import RefineConfig, find_roots, fit_history, history_residuals


def _root(starts, tk, obs, sensor, hr):
    fit = fit_history(starts, tk, obs, sensor, RefineConfig(max_iterations=100), **hr)
    ok = np.isfinite(fit.chi2) & (fit.chi2 < 1e-2)
    return fit.means[np.flatnonzero(ok)[np.argmin(fit.chi2[ok])]] if ok.any() else None


def run_capturing(scenario: str, particles: int, seed: int, max_observations: int, overrides: dict):
    """``experiment``'s default run of ``scenario`` to ``max_observations``, keeping what it hides:
    ``(filter, the state after every update, the experiment's result)``."""
    states: list = []
    ref: dict = {}
    real = H.Filter.update

    def update(self, state, obs, rng, *args, **kw):
        ref["f"] = self
        new, info = real(self, state, obs, rng, *args, **kw)
        states.append(new)
        return new, info

    H.Filter.update = update
    try:
        res = E.run_experiment(scenario, method="hpgm-refine", particles=particles, seed=seed,
                               max_observations=max_observations, metric_samples=2000, config_overrides=overrides)
    finally:
        H.Filter.update = real
    return ref["f"], states, res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=("nrho", "l2", "butterfly"))
    ap.add_argument("seeds", help="comma-separated seeds")
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--draws", type=int, default=2000, help="change-of-variables draws of the exact posterior")
    ap.add_argument("--override", default="{}", help="config_overrides as JSON")
    a = ap.parse_args()
    for seed in map(int, a.seeds.split(",")):
        t0 = time.process_time()
        f, states, res = run_capturing(a.scenario, a.particles, seed, 3, json.loads(a.override))
        st, step = states[2], res["steps"][2]
        mix = st.mixture
        sc = E.ExperimentSpec(a.scenario, "hpgm-refine", a.particles, seed).build_scenario()
        obs = list(sc.observations)[:3]
        tk = obs[-1].t_s
        truth = sc.truth_eci(np.array([o.t_s for o in obs]))[-1]
        hr = dict(rtol=f.config.rtol, atol=f.config.atol, dynamics=f.dynamics, model_for=f.sensor_for)
        r_p, _, ok_p = history_residuals(st.particles, tk, obs, f.sensor, jacobian=False, **hr)
        best = np.argsort(np.where(ok_p, np.sum(r_p * r_p, axis=1), np.inf))[:8]
        xs = _root(st.particles[best], tk, obs, f.sensor, hr)
        if xs is None:
            xs = _root(mix.means, tk, obs, f.sensor, hr)
        head = (f"{a.scenario} seed {seed:3d} update 3: filter {step['stage']} K={mix.n_components} "
                f"NEES {step['nees']:.2f} HPD {step['truth_hpd']:.4f}")
        if xs is None:
            print(head, "| no root reached", flush=True)
            continue
        level = float(np.mean(mix.logpdf(st.particles) > mix.logpdf(xs[None])[0]))
        # more roots along the range (the filter's own search, refine.find_roots): the exact draws
        # below are of the first root's branch only, so with several roots they are not the whole
        # exact posterior (the filter's replacement weights every branch by its mass)
        chi2_p = np.where(ok_p, np.sum(r_p * r_p, axis=1), np.inf)
        roots = find_roots(xs, st.particles, chi2_p, best, tk, obs, f.sensor, RefineConfig(), **hr)
        if roots.shape[0] > 1:
            _, Jr, _ = history_residuals(roots, tk, obs, f.sensor, **hr)
            ldr = np.linalg.slogdet(Jr)[1]
            mr = np.exp(-(ldr - ldr.min()))
            mr /= mr.sum()
            lp_r = mix.logpdf(roots)
            rows = "; ".join(f"{np.linalg.norm(x[:3] - truth[:3]):.0f}, {np.mean(mix.logpdf(st.particles) > v):.4f}, {m:.3f}"
                             for x, v, m in zip(roots, lp_r, mr, strict=True))
            print(f"{head} | {roots.shape[0]} roots (off the truth km, level, linearised mass): {rows} | the exact "
                  "draws below: the first root's branch only", flush=True)
        rng = np.random.default_rng(seed)
        n = rng.standard_normal((a.draws, 6))
        _, J0, _ = history_residuals(xs[None], tk, obs, f.sensor, **hr)
        x = xs + np.linalg.solve(J0[0], n.T).T
        for _ in range(15):
            r, J, ok = history_residuals(x, tk, obs, f.sensor, **hr)
            x = x + np.linalg.solve(J, (r + n)[..., None])[..., 0]
        r, J, ok = history_residuals(x, tk, obs, f.sensor, **hr)
        solved = ok & (np.sqrt(np.sum((r + n) ** 2, axis=1)) < 1e-6)
        ld = np.linalg.slogdet(J)[1]
        w = np.where(solved, np.exp(-(ld - ld[solved].min())), 0.0)
        w /= w.sum()
        r_t, _, _ = history_residuals(truth[None], tk, obs, f.sensor, jacobian=False, **hr)
        c2t = float(r_t[0] @ r_t[0])
        exact_hpd = float(w[np.sum(n * n, axis=1) < c2t].sum())
        mu = w @ x
        C = (x - mu).T @ ((x - mu) * w[:, None])
        m_f, P_f = mix.moment_match()
        Li = np.linalg.inv(np.linalg.cholesky(C))
        g = np.linalg.eigvalsh(Li @ P_f @ Li.T)
        off = np.abs(m_f - mu) / np.sqrt(np.diag(C))
        lp = mix.logpdf(st.particles)
        sel = rng.choice(a.draws, size=400, p=w)
        above = float(np.mean([np.mean(lp > v) > 0.999 for v in mix.logpdf(x[sel])]))
        print(f"{head} | root at filter HPD {level:.4f} | exact: HPD of truth {exact_hpd:.4f} (residual chi2 at truth "
              f"{c2t:.2f}), solved {solved.mean():.3f}, ESS {1.0 / np.sum(w * w):.0f}, log|det J| spread "
              f"{np.ptp(ld[solved]):.2f} | filter mean off by max {off.max():.1f} exact sigmas | geneig(filter/exact) "
              f"{g.min():.2g}..{g.max():.2g} | exact mass above the filter's 0.999 level {above:.3f} "
              f"| cpu {time.process_time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
