"""The exact posterior of the first two observations under the uniform prior box.

Two two-angle observations fix four of the six states: their posterior under the prior box,

    p(x_2 | z_1, z_2) ~ 1_box(x(t_1)) exp(-|r(x_2)|^2 / 2) |det dx(t_1) / dx_2|,

(``r`` the four whitened angle residuals, :func:`~hpgm_ros.filters.refine.history_residuals`, the
filter's own dynamics and tolerances; ``x_2`` the state at the second epoch) is a thin curved sheet
over the two ranges the angles leave open.  It is the reference for the filter's update-2 posterior
(a PGM-II update of the clustered update-1 particles, which loses the first observation's angles
across the sheet): ``scripts/two_obs_exact.py`` and docs/RESULTS.md, "The update-2 posterior
against the exact two-observation sheet".  Its density is the same at every point of the sheet's
centre line (the box is flat and the flow preserves volume), so the exact HPD level of a state is
the chi-square(4) CDF of its residual chi2, up to the box's edges.

Change of variables: ``x_2 -> g(x_2) = (r(x_2), rho_1(x_2), rho_2(x_2))``, the four whitened
residuals and the two ranges along the measured lines of sight (``rho_k = (r_k - s_k) . u_k``, site
``s_k`` and unit vector ``u_k`` of observation k, :func:`~hpgm_ros.filters.pgm2.line_of_sight`;
``r_1`` the position at ``t_1``) is one-to-one away from the bodies and from multi-revolution
transfers (near the Earth, over a day, several states can share both ranges: a mass below 1e-4
here).  A draw is ``g* = (-n, rho_1*, rho_2*)`` with ``n ~ N(0, I_4)`` and the ranges from a
proposal ``q`` (below); ``x_2`` solves
``g(x_2) = g*`` (Gauss-Newton with the STM, from the straight line between the two points), so its
density is ``N(n) q(rho_1*) q(rho_2*) |det dg / dx_2|``, and the exact posterior's importance weight
is ``1_box |det dx(t_1)/dx_2| / (q(rho_1*) q(rho_2*) |det dg/dx_2|)`` (up to a constant).

The first range's proposal is the equal mixture of a log-uniform density and one proportional to
``rho^2`` (the volume a uniform prior puts along a line of sight) on ``[rho_min_km, rho_max]``
(``rho_max``: ``rho_max_km`` or where the first line of sight leaves the box's position range,
whichever is nearer). The second range's is the equal mixture of ``~rho^2`` on ``[rho_min_km,
rho_max_km]`` and of the range whose mean speed ``|r_2 - r_1| / (t_2 - t_1)`` is log-uniform on
``speed_km_s``: the ``rho^2`` halves draw where the box's mass is (fast, far states: measured on the
L2, a median speed of 22 km/s), the others every decade of range and of speed, the slow states a
cislunar object is in (the truth of the paper's L2 at the 1.4e-4 - 7.4e-4 quantile of the exact
posterior's speed), with small weights. A draw outside the ranges' limits gets no weight (the
proposal's mass there is lost, the weights stay those of the target where it is drawn). A draw whose
Gauss-Newton iteration hits a body or a singular step is dropped: on the L2 (seed 11, 3,000 draws)
21 % of the draws inside the limits, carrying 3 % of the pool's mass by the straight-line weight
``rho_1^2 rho_2^2 / q`` (half of them below 4,300 km of first range, slow draws whose straight-line
start falls into the Earth), so the pool is exact up to that share (``solved``). Each draw's
proposal is evaluated at the ranges it aimed at; solved draws meet them and ``-n`` to ``_SOLVED``
(whitened residual, relative range).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import nnls
from scipy.special import logsumexp

from hpgm_ros.filters.clustering import cluster_particles
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm2 import line_of_sight
from hpgm_ros.filters.refine import HistoryPrior, history_residuals
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["SheetPosterior", "two_observation_posterior", "range_limit_km", "density_matched_weights",
           "sheet_mixture", "mass_above_level"]

#: the pool mixture's clustering (:func:`sheet_mixture`): the starting k and the smallest cluster
#: (measured on the L2: k-means from 60 keeps 60 of ~1,600 pool draws in 0.8 s of CPU, from 300 53-90 in 20-25 s)
SHEET_COMPONENTS = 60
SHEET_MIN_POINTS = 7

#: Gauss-Newton iterations of a draw (the straight line between the two points is ~1 % off the
#: trajectory over a day in cislunar space; measured: 4-6 iterations)
_ITERATIONS = 12
#: a draw is solved when its whitened residuals meet ``-n`` and its ranges their targets (relative)
#: to this
_SOLVED = 1e-6


@dataclass(frozen=True)
class SheetPosterior:
    """:func:`two_observation_posterior`: the weighted ``pool`` (P, 6) of ECI states (km, km/s) at
    the second observation's epoch with normalised ``weights`` (P,) (None: no pool, ``reason`` says
    why), the share ``solved`` of the draws inside the ranges' limits that were solved, the pool's
    effective sample size ``ess`` and the share of those draws whose state at the first epoch lies
    inside the box (``inside``)."""

    pool: np.ndarray | None
    weights: np.ndarray | None
    solved: float
    ess: float
    inside: float
    reason: str = ""
    #: (P, 6, 6) ``dg / dx_2`` of each pool member (rows: the four whitened residuals' negated
    #: Jacobian, then the two ranges' gradients, km per state unit) and (P, 2) its two ranges, km
    jacobians: np.ndarray | None = None
    ranges: np.ndarray | None = None


def range_limit_km(site_km: np.ndarray, u: np.ndarray, lo_km: np.ndarray, hi_km: np.ndarray) -> float:
    """The largest range ``rho`` (km) with ``site + rho u`` inside the position box ``[lo, hi]``
    (ECI km, (3,) each; ``u`` a unit vector); 0 when the site is outside it."""
    if np.any(site_km < lo_km) or np.any(site_km > hi_km):
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(u > 0, (hi_km - site_km) / u, np.where(u < 0, (lo_km - site_km) / u, np.inf))
    return float(np.min(t))


def _range_draws(n: int, lo: float, hi: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` ranges (km) from the equal mixture of log-uniform and ``~rho^2`` on ``[lo, hi]``, and
    their log proposal density."""
    u = rng.random((2, n))
    log_uniform = lo * (hi / lo) ** u[0]
    cubic = (lo ** 3 + u[0] * (hi ** 3 - lo ** 3)) ** (1.0 / 3.0)
    rho = np.where(u[1] < 0.5, log_uniform, cubic)
    return rho, _range_logq(rho, lo, hi)


def _second_range_draws(r1: np.ndarray, s2: np.ndarray, u2: np.ndarray, dt: float, lo: float, hi: float,
                        speed: tuple[float, float], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The second range given the first position ``r1`` (D, 3): the equal mixture of ``~rho^2`` on
    ``[lo, hi]`` and of the range whose mean speed ``|r2 - r1| / dt`` is log-uniform on ``speed``
    (km/s; either of the two ranges of that speed, with probability 1/2 each), and its log proposal
    density (``-inf`` where a draw falls outside ``[lo, hi]``: zero weight, no bias)."""
    D = r1.shape[0]
    u = rng.random((4, D))
    rho_c = (lo ** 3 + u[0] * (hi ** 3 - lo ** 3)) ** (1.0 / 3.0)
    s = speed[0] * (speed[1] / speed[0]) ** u[1]
    rho_star = (r1 - s2) @ u2                               # the point of the line nearest r1
    perp2 = np.einsum("ij,ij->i", r1 - s2, r1 - s2) - rho_star ** 2
    half = np.sqrt(np.maximum((s * dt) ** 2 - perp2, 0.0))
    reach = (s * dt) ** 2 > perp2
    rho_s = np.where(u[2] < 0.5, rho_star - half, rho_star + half)
    rho_s = np.where(reach, rho_s, np.nan)
    rho = np.where(u[3] < 0.5, rho_c, rho_s)
    return rho, _second_range_logq(rho, r1, s2, u2, dt, lo, hi, speed)


def _second_range_logq(rho: np.ndarray, r1: np.ndarray, s2: np.ndarray, u2: np.ndarray, dt: float, lo: float,
                       hi: float, speed: tuple[float, float]) -> np.ndarray:
    inside = np.isfinite(rho) & (rho >= lo) & (rho <= hi)
    out = np.full(rho.shape, -np.inf)
    rh = rho[inside]
    log_c = np.log(3.0) + 2.0 * np.log(rh) - np.log(hi ** 3 - lo ** 3)
    d = s2 + rh[:, None] * u2 - r1[inside]
    s = np.sqrt(np.einsum("ij,ij->i", d, d)) / dt
    rho_star = (r1[inside] - s2) @ u2
    with np.errstate(divide="ignore"):
        # q(rho) = 1/2 q_log(s) |ds/drho|, ds/drho = (rho - rho*) / (s dt^2)
        log_s = (np.log(0.5) - np.log(s) - np.log(np.log(speed[1] / speed[0]))
                 + np.log(np.abs(rh - rho_star)) - np.log(s) - 2.0 * np.log(dt))
    log_s = np.where((s >= speed[0]) & (s <= speed[1]), log_s, -np.inf)
    out[inside] = np.logaddexp(log_c, log_s) - np.log(2.0)
    return out


def _range_logq(rho: np.ndarray, lo: float, hi: float) -> np.ndarray:
    log_a = -np.log(rho) - np.log(np.log(hi / lo))
    log_b = np.log(3.0) + 2.0 * np.log(rho) - np.log(hi ** 3 - lo ** 3)
    return np.logaddexp(log_a, log_b) - np.log(2.0)


def two_observation_posterior(history, sensor: AnglesModel, box, n_draws: int, rng: np.random.Generator, *,
                              rtol: float, atol: float, dynamics=None, model_for=None,
                              rho_min_km: float = 1.0e3, rho_max_km: float = 3.0e6,
                              speed_km_s: tuple[float, float] = (0.05, 200.0)) -> SheetPosterior:
    """Importance draws of the exact posterior of the two observations ``history`` (ascending epochs,
    distinct) under the uniform prior ``box`` (at the first epoch), at the second epoch (module
    docstring).  ``model_for(measurement)``: the measurement model of an observation (None:
    ``sensor.for_measurement``), as the filter's :meth:`~hpgm_ros.filters.hpgm.Filter.sensor_for`.
    Draws ``n`` (n_draws, 4) normals, then two uniforms per range, from ``rng``."""
    if len(history) != 2:
        raise ValueError(f"the two-observation posterior needs exactly two observations, got {len(history)}")
    o1, o2 = history
    t1, t2 = float(o1.t_s), float(o2.t_s)
    if not t2 > t1:
        raise ValueError("the two observations need distinct, ascending epochs")
    mf = sensor.for_measurement if model_for is None else model_for
    los1, los2 = line_of_sight(o1, mf(o1)), line_of_sight(o2, mf(o2))
    s1, u1 = los1.site_eci_km, los1.basis_eci[0]
    s2, u2 = los2.site_eci_km, los2.basis_eci[0]
    lo_b, hi_b = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
    hi1 = min(rho_max_km, range_limit_km(s1, u1, lo_b[:3], hi_b[:3]))
    if not hi1 > rho_min_km:
        return SheetPosterior(None, None, 0.0, 0.0, 0.0, "the first line of sight does not cross the box")
    hr = dict(rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for)
    probe = HistoryPrior(t1, np.zeros(6), np.eye(6), np.zeros(6), 0)   # r = -x(t_1), J = dx(t_1)/dx_2
    n = rng.standard_normal((n_draws, 4))
    dt = t2 - t1
    rho1, lq1 = _range_draws(n_draws, rho_min_km, hi1, rng)
    r1 = s1 + rho1[:, None] * u1
    rho2, lq2 = _second_range_draws(r1, s2, u2, dt, rho_min_km, rho_max_km, speed_km_s, rng)
    r2 = s2 + rho2[:, None] * u2
    valid = np.isfinite(lq2)
    n, rho1, lq1, r1, rho2, lq2, r2 = (a[valid] for a in (n, rho1, lq1, r1, rho2, lq2, r2))
    n_draws = int(valid.sum())
    if n_draws == 0:
        return SheetPosterior(None, None, 0.0, 0.0, 0.0, "no second range drawn inside its limits")
    x = np.concatenate([r2, (r2 - r1) / (t2 - t1)], axis=1)
    target = np.concatenate([-n, rho1[:, None], rho2[:, None]], axis=1)
    scale = np.concatenate([np.ones((n_draws, 4)), rho1[:, None], rho2[:, None]], axis=1)
    active = np.ones(n_draws, bool)
    solved = np.zeros(n_draws, bool)

    def g_of(xs):
        r, J, ok = history_residuals(xs, t2, history, sensor, prior=probe, **hr)
        x1 = -r[:, 4:]
        g = np.concatenate([r[:, :4], ((x1[:, :3] - s1) @ u1)[:, None], ((xs[:, :3] - s2) @ u2)[:, None]], axis=1)
        G = np.concatenate([-J[:, :4], (u1 @ J[:, 4:7])[:, None, :],
                            np.broadcast_to(np.concatenate([u2, np.zeros(3)]), (xs.shape[0], 1, 6))], axis=1)
        return g, G, J[:, 4:], x1, ok

    for _ in range(_ITERATIONS):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        g, G, _, _, ok = g_of(x[idx])
        F = g - target[idx]
        done = ok & np.all(np.abs(F) <= _SOLVED * scale[idx], axis=1)
        solved[idx[done]] = True
        active[idx[~ok | done]] = False
        move = ok & ~done
        if not move.any():
            break
        with np.errstate(invalid="ignore"):
            good = np.isfinite(G[move]).all(axis=(1, 2)) & (np.linalg.slogdet(np.nan_to_num(G[move]))[0] != 0.0)
        step = np.zeros((int(move.sum()), 6))
        step[good] = np.linalg.solve(G[move][good], F[move][good][..., None])[..., 0]
        x[idx[move]] -= step
        active[idx[move][~good]] = False
    share = float(solved.mean())
    if not solved.any():
        return SheetPosterior(None, None, 0.0, 0.0, 0.0, "no draw solved")
    xs = x[solved]
    g, G, Phi, x1, ok = g_of(xs)
    F = g - target[solved]
    ok &= np.all(np.abs(F) <= 10.0 * _SOLVED * scale[solved], axis=1)
    inside = ok & np.all((x1 >= lo_b) & (x1 <= hi_b), axis=1)
    lw = np.full(xs.shape[0], -np.inf)
    if inside.any():
        ldG = np.linalg.slogdet(G[inside])[1]
        ldPhi = np.linalg.slogdet(Phi[inside])[1]
        lw[inside] = ldPhi - ldG - lq1[solved][inside] - lq2[solved][inside]
    if not np.any(np.isfinite(lw)):
        return SheetPosterior(None, None, share, 0.0, 0.0, "no solved draw inside the box")
    w = np.exp(lw - logsumexp(lw))
    ess = float(1.0 / np.sum(w * w))
    keep = w > 0
    rho = np.stack([rho1[solved], rho2[solved]], axis=1)
    return SheetPosterior(xs[keep], w[keep] / w[keep].sum(), share, ess, float(inside.sum()) / n_draws,
                          jacobians=G[keep], ranges=rho[keep])



def density_matched_weights(mixture: GaussianMixture, x: np.ndarray, log_target: np.ndarray) -> np.ndarray:
    """Weights (K,) summing to 1 of ``mixture``'s components (means and covariances kept) such that
    ``sum_k w_k N(x_i; m_k, P_k)`` is proportional to ``exp(log_target_i)`` at the points ``x``
    (N, 6): the non-negative least-squares solution of the relative residuals
    ``sum_k w_k N_ik / target_i - 1`` (each point counts once).  A component fat across a thin
    target puts little density on it per unit weight and gets the weight the target's density needs
    there; the mass weights (each component its points' share) give it the mass of its points
    instead, and so too low a density where the components are fat."""
    la = mixture.component_logpdf(np.atleast_2d(x)) - np.asarray(log_target, dtype=float)[:, None]
    w, _ = nnls(np.exp(la - la.max()), np.ones(la.shape[0]))
    if not w.sum() > 0.0:
        raise ValueError("density matching left no component with weight")
    return w / w.sum()


def sheet_mixture(sp: SheetPosterior, history, sensor: AnglesModel, rng: np.random.Generator, *, rtol: float,
                  atol: float, dynamics=None, model_for=None) -> tuple[GaussianMixture, np.ndarray]:
    """The Gaussian mixture of a two-observation pool ``sp`` (:func:`two_observation_posterior`) and
    each pool member's component label: the draws clustered unweighted (:func:`cluster_particles`,
    :data:`SHEET_COMPONENTS`, :data:`SHEET_MIN_POINTS`; one integer drawn from ``rng``), each
    cluster's Gaussian its draws' moments, its weight the equal blend of the mass weight (the
    cluster's share of the pool's weight) and the :func:`density_matched_weights` against the exact
    density ``exp(-chi2 / 2)`` of the four residuals at the draws.  Why the blend: on the L2 (nine
    seeds, docs/RESULTS.md "The exact two-observation posterior at update 2") the mass weights leave
    0.0-0.7 % of the exact mass above the mixture's own 0.999 level and the truth at 0.96-1.00, the
    density-matched ones the truth lower but up to 4.8 % above; the blend's density is at least half
    of either's everywhere: 0.0-0.3 % above and the truth at 0.61-0.999."""
    if sp.pool is None or sp.weights is None:
        raise ValueError(f"no pool to represent ({sp.reason})")
    cr = cluster_particles(sp.pool, rng, n_components=SHEET_COMPONENTS, min_points=SHEET_MIN_POINTS)
    k = cr.mixture.n_components
    w_mass = np.bincount(cr.labels, weights=sp.weights, minlength=k)
    r, _, _ = history_residuals(sp.pool, float(history[-1].t_s), history, sensor, jacobian=False, rtol=rtol,
                                atol=atol, dynamics=dynamics, model_for=model_for)
    w_dens = density_matched_weights(cr.mixture, sp.pool, -0.5 * np.sum(r * r, axis=1))
    w = 0.5 * (w_mass / w_mass.sum() + w_dens)
    keep = w > 0.0
    index = np.cumsum(keep) - 1      # the kept components' new indices
    mix = GaussianMixture.from_components(w[keep] / w[keep].sum(), cr.mixture.means[keep], cr.mixture.covs[keep],
                                          regularize=True)
    return mix, np.where(keep[cr.labels], index[cr.labels], -1)


def mass_above_level(mixture: GaussianMixture, own_draws: np.ndarray, x: np.ndarray, weights: np.ndarray,
                     level: float = 0.999) -> float:
    """The share of the weighted points ``x`` (P, 6), ``weights`` (P,) summing to 1, that lie above
    ``mixture``'s own HPD ``level``, measured with ``own_draws`` (N, 6) of ``mixture`` (its
    particles): a point's level is the share of the draws whose density exceeds its own.  For
    points drawn from the mixture itself it is ``1 - level`` (0.1 % at 0.999)."""
    ls = np.sort(mixture.logpdf(np.atleast_2d(own_draws)))
    lvl = 1.0 - np.searchsorted(ls, mixture.logpdf(np.atleast_2d(x)), side="right") / ls.size
    return float(np.sum(np.asarray(weights)[lvl > level]))
