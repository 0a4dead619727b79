"""PGM-II update (paper Algorithm 2, Eqs. 12-21) and its extensions (section 4).

For each prior component i (a Gaussian N(mu_i, P_i), or the uniform prior box of section 4.2)
the update

1. samples the component posterior ``P_i(x) = N(x; mu_i, P_i) p(z | x)`` (Eq. 14) with
   vectorised Metropolis-Hastings chains (:mod:`hpgm_ros.filters.mcmc`); the proposal is the
   line-of-sight construction of :mod:`hpgm_ros.filters.los`, which is nearly the exact component
   posterior, so the chains accept almost every move (reported as ``acceptance_rate``) and the
   samples are nearly independent (``ess``);
2. estimates the component likelihood ``l_i(z)`` (Eq. 8) either by the paper's Eq. 20 with
   ``pi = N(x; mu_i, P_i)`` (a harmonic-mean estimator: ``1 / l_i = mean 1 / p(z | x_s)`` over
   posterior samples; kept as an option because its variance can be huge, Neal 1994) or, by
   default, by importance sampling with the MCMC proposal,
   ``l_i = mean_s N(x_s; mu_i, P_i) p(z | x_s) / q(x_s)`` over every proposal drawn, which is
   unbiased and, with a near-exact ``q``, has tiny variance;
3. clusters each ensemble A_i into N_i components (Eq. 15) and forms the posterior mixture of
   Eq. 21 with weights ``w_i^+ w_{i,m}^+``, ``w_i^+ = w_i^- l_i / sum_j w_j^- l_j`` (Eq. 10a);
4. resamples the particles for the next propagation from the weighted ensembles (Algorithm 2,
   step 5).

Uniform characteristic bounds (section 4.3) enter as an indicator likelihood I_F(x): the
component likelihood is the fraction of A_i inside (Eq. 25).  ``order="after"`` fuses the
angles first and then the bounds; ``order="before"`` fuses the bounds with the prior first
(fraction of prior samples inside) and then runs the chains on ``N I_F p(z|x)``.  Both give
the same weights up to Monte Carlo error (a test checks it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy.special import logsumexp

from hpgm_ros.filters.clustering import cluster_particles, unique_rows
from hpgm_ros.filters.faults import BoundsInconsistent, CustodyLost, NumericalFault
from hpgm_ros.filters.los import LineOfSight, box_los_proposal, gaussian_los_proposal
from hpgm_ros.filters.mcmc import run_chains
from hpgm_ros.filters.mixture import GaussianMixture, gaussian_logpdf
from hpgm_ros.filters.priors import UniformBox
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = [
    "MCMCConfig",
    "PGM2Config",
    "AnglesMeasurement",
    "ComponentPosterior",
    "PGM2Result",
    "angles_log_likelihood",
    "line_of_sight",
    "sample_component_posterior",
    "pgm2_update",
]

Indicator = Callable[[np.ndarray], np.ndarray]
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class MCMCConfig:
    """Chains per component, burn-in, thinning and the optional random-walk kernel.

    Attributes
    ----------
    n_chains : MCMC chains per PGM-II component.
    burn_in : burn-in steps per chain.
    thin : keep every ``thin``-th sample of a chain after the burn-in.
    rw_fraction : share (0-1) of adaptive random-walk moves mixed into the proposal (0 = none).
    target_acceptance : acceptance rate the random-walk scale is adapted to during the burn-in.
    """

    n_chains: int = 200
    burn_in: int = 5
    thin: int = 2
    rw_fraction: float = 0.0
    target_acceptance: float = 0.25

    def __post_init__(self) -> None:
        if self.n_chains < 1 or self.burn_in < 0 or self.thin < 1:
            raise ValueError("MCMCConfig: n_chains >= 1, burn_in >= 0, thin >= 1 required")
        if not 0.0 <= self.rw_fraction <= 1.0 or not 0.0 < self.target_acceptance < 1.0:
            raise ValueError("MCMCConfig: rw_fraction in [0, 1] and target_acceptance in (0, 1) required")


@dataclass(frozen=True)
class PGM2Config:
    """Knobs of the PGM-II update.

    Attributes
    ----------
    mcmc : chain settings.
    evidence : ``"is"`` (importance sampling with the MCMC proposal; default) or ``"harmonic"``
        (the paper's Eq. 20 with pi = the prior component).  The harmonic-mean form is kept for
        comparison only: with a 1.5-arcsec likelihood its estimates are off by nats and can put
        the weight on the wrong component (test_pgm2 shows it); do not use it for tracking.
    components_per_ensemble : upper bound on N_i, the clusters per ensemble A_i (Eq. 15).
    min_points : minimum cluster size for the clustering rule.
    min_samples_per_component : floor of the ensemble size for low-weight prior components.
    rho_max_km : largest site-target range considered by the LOS proposal, km.
    resample_from : ``"ensembles"`` (Algorithm 2, step 5) or ``"mixture"`` (draw from Eq. 21).
    prior_components : components of the prior mixture clustered from the propagated particles
        before a PGM-II update (None = ``FilterConfig.n_components``, as the PGM-I stage).
    sheet_check_mass : the second update since the prior box (hpgm-refine, which keeps the
        observations: :class:`~hpgm_ros.filters.stages.PGM2Stage`): the exact posterior of the two
        observations (:func:`~hpgm_ros.filters.two_obs.two_observation_posterior`, ``sheet_draws``
        draws) is drawn and, when more than this share of its mass lies above the PGM-II mixture's
        own 0.999 HPD level (measured with its particles; 0.001 for a calibrated mixture, skipped below
        1,000 particles, which cannot resolve that level: ``stages.SHEET_MIN_PARTICLES``), the
        update's mixture and particles are replaced by the exact posterior's
        (:func:`~hpgm_ros.filters.two_obs.sheet_mixture`).  Default 0.005 (five times a calibrated
        mixture's share), measured on the paper's L2 (docs/RESULTS.md, "The exact two-observation
        posterior at update 2"; ~9 s of CPU more at update 2 there, ~1 s where it does not fire:
        "The update-2 sheet check as the default"); >= 1 = off (no draw, no check: the filter
        before it, bit for bit).
    sheet_draws : draws of that exact posterior (~80 % solved, ESS ~30 % of them on the L2).
    sheet_keep_share : where the check replaces, the share of the replacement's weight (and of its
        particles) that stays with the PGM-II mixture (a defensive mixture: the replacement's
        density is at least this share of the PGM-II one's and ``1 -`` it of the exact pool's
        everywhere).  0 = the pool's mixture alone.  0.5 (the default) keeps the truth inside
        where the pool's mixture alone put it above 0.999 (L2 seeds 7 and 20, docs/RESULTS.md, "The
        update-2 replacement as a defensive mixture").
    """

    mcmc: MCMCConfig = field(default_factory=MCMCConfig)
    evidence: str = "is"
    components_per_ensemble: int = 6
    min_points: int = 20
    min_samples_per_component: int = 200
    rho_max_km: float = 3.0e6
    resample_from: str = "ensembles"
    prior_components: int | None = None
    sheet_check_mass: float = 0.005
    sheet_draws: int = 3000
    sheet_keep_share: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 < self.sheet_check_mass or self.sheet_draws < 100:   # NaN refused too
            raise ValueError(f"PGM2Config: sheet_check_mass > 0 (>= 1: off) and sheet_draws >= 100 required, got "
                             f"{self.sheet_check_mass}, {self.sheet_draws}")
        if not 0.0 <= self.sheet_keep_share < 1.0:
            raise ValueError(f"PGM2Config.sheet_keep_share must be in [0, 1), got {self.sheet_keep_share}")
        if self.prior_components is not None and self.prior_components < 1:
            raise ValueError(f"PGM2Config.prior_components must be >= 1 or None, got {self.prior_components}")
        if self.evidence not in ("is", "harmonic"):
            raise ValueError(f"PGM2Config.evidence must be 'is' or 'harmonic', got {self.evidence!r}")
        if self.resample_from not in ("ensembles", "mixture"):
            raise ValueError("PGM2Config.resample_from must be 'ensembles' or 'mixture'")
        if self.components_per_ensemble < 1 or self.min_points < 2 or self.min_samples_per_component < 1:
            raise ValueError("PGM2Config: components_per_ensemble >= 1, min_points >= 2 required")


def angles_log_likelihood(x_eci: np.ndarray, meas: AnglesMeasurement, sensor: AnglesModel) -> np.ndarray:
    """log N(z; h(x), diag(sigma^2)) with the azimuth residual wrapped; (N,) for (N, 6) ECI states.

    ``h`` is ``sensor`` seen from ``meas.site`` when that is set (:meth:`AzElModel.for_site`).
    """
    sensor = sensor.for_site(meas.site)
    zp = sensor.predict(np.atleast_2d(x_eci), meas.t_s)
    r = sensor.residual(meas.z, zp) / meas.sigma_rad
    return -0.5 * np.sum(r * r, axis=-1) - _LOG_2PI - float(np.sum(np.log(meas.sigma_rad)))


def line_of_sight(meas: AnglesMeasurement, sensor: AnglesModel) -> LineOfSight:
    """The measured line of sight of ``meas`` from its site (``meas.site``, else ``sensor``'s), in ECI
    (GCRS for ``iers``).

    The sensor supplies the proposal's arguments (``AnglesModel.line_of_sight_args``): the az/el
    line in its ENU axes, or for RA/Dec the line on GCRS axes with the known retardation
    (docs/REALSKY.md).
    """
    sensor = sensor.for_site(meas.site)
    if math.cos(meas.z[1]) < 100.0 * float(meas.sigma_rad[0]):
        raise ValueError(f"elevation/declination {math.degrees(meas.z[1]):.5f} deg is too close to the zenith "
                         "(pole) for the line-of-sight proposal (the first angle is undefined there); its cosine "
                         "must exceed 100 sigma")
    return LineOfSight.from_measurement(*sensor.line_of_sight_args(meas.z, meas.sigma_rad, meas.t_s))


@dataclass(frozen=True)
class ComponentPosterior:
    """The MCMC ensemble A_i of one prior component and its likelihood estimates.

    ``log_l_is`` / ``log_l_harmonic``: log l_i by importance sampling and by Eq. 20;
    ``log_l_grid``: the LOS proposal's own quadrature (small-angle model);
    ``log_l_indicator``: log of the fraction inside the characteristic bounds (Eq. 25; 0 if none).
    """

    samples: np.ndarray
    log_l_is: float
    log_l_harmonic: float
    log_l_grid: float
    log_l_indicator: float
    acceptance_rate: float
    ess: float
    n_proposals: int

    def log_l(self, method: str) -> float:
        base = self.log_l_is if method == "is" else self.log_l_harmonic
        return base + self.log_l_indicator


def _harmonic_log_evidence(log_lik: np.ndarray) -> float:
    """Eq. 20 with pi = the prior component: 1/l = mean(1 / p(z | x_s))."""
    return float(-(logsumexp(-log_lik) - math.log(log_lik.size)))


def sample_component_posterior(
    prior,
    meas: AnglesMeasurement,
    sensor: AnglesModel,
    n_samples: int,
    rng: np.random.Generator,
    cfg: PGM2Config = PGM2Config(),
    indicator: Indicator | None = None,
    order: str = "after",
    max_samples_per_chain: int | None = None,
    thin: int | None = None,
) -> ComponentPosterior:
    """Sample one component's posterior (Eq. 14) and estimate its likelihood l_i (Eqs. 8, 20, 25).

    Parameters
    ----------
    prior : ``(mean (6,), cov (6, 6))`` ECI Gaussian, or a :class:`UniformBox`.
    meas, sensor : the measurement and its model.
    n_samples : size of the returned ensemble A_i (before indicator rejection with order "after").
    indicator : optional I_F(x) -> bool (N,) of characteristic bounds (section 4.3).
    order : ``"after"`` (angles, then bounds) or ``"before"`` (bounds, then angles).
    max_samples_per_chain : None (default) = ``cfg.mcmc.n_chains`` chains; else at least
        ``ceil(n_samples / max_samples_per_chain)`` chains, so that no chain keeps more samples
        (the large-ensemble shortcut: fewer lock-step moves of more chains, the same number of
        target evaluations; the proposal is nearly the exact posterior, so the chains start
        near stationarity and the burn-in stays ``cfg.mcmc.burn_in`` moves).
    thin : None (default) = ``cfg.mcmc.thin``; else the thinning of the chains (the large-ensemble
        shortcut keeps every state: see ``pgm2_update``).
    """
    if order not in ("after", "before"):
        raise ValueError("order must be 'after' or 'before'")
    los = line_of_sight(meas, sensor)
    if isinstance(prior, UniformBox):
        propose, log_q, log_l_grid = box_los_proposal(prior.lo, prior.hi, los)
        log_prior = prior.logpdf
    else:
        mean, cov = (np.asarray(prior[0], dtype=float), np.asarray(prior[1], dtype=float))
        propose, log_q, log_l_grid = gaussian_los_proposal(mean, cov, los, cfg.rho_max_km)
        chol = np.linalg.cholesky(cov)

        def log_prior(x):
            return gaussian_logpdf(x, mean, chol)

    def log_target(x):
        lp = log_prior(x)
        out = np.full(x.shape[0], -np.inf)
        ok = np.isfinite(lp)
        if indicator is not None and order == "before":
            ok &= indicator(x)
        if np.any(ok):
            out[ok] = lp[ok] + angles_log_likelihood(x[ok], meas, sensor)
        return out

    log_l_ind_before = 0.0
    if indicator is not None and order == "before":
        # fuse the bounds with the prior first: l_Theta = fraction of prior samples inside (Eq. 25)
        n_pilot = max(4 * n_samples, 2000)
        if isinstance(prior, UniformBox):
            xs = prior.sample(n_pilot, rng)
        else:
            xs = mean + rng.standard_normal((n_pilot, 6)) @ chol.T
        frac = float(np.mean(indicator(xs)))
        log_l_ind_before = math.log(frac) if frac > 0 else -math.inf

    m = cfg.mcmc
    n_chains = min(m.n_chains, max(n_samples, 1))
    if max_samples_per_chain is not None:
        n_chains = max(n_chains, -(-n_samples // int(max_samples_per_chain)))
    res = run_chains(log_target, propose, log_q, n_chains=n_chains, n_keep=n_samples,
                     rng=rng, burn_in=m.burn_in, thin=m.thin if thin is None else int(thin), rw_fraction=m.rw_fraction,
                     target_acceptance=m.target_acceptance)
    samples = res.samples[:n_samples]
    lw = res.is_log_weights
    log_l_is = float(logsumexp(lw) - math.log(lw.size)) if np.any(np.isfinite(lw)) else -math.inf
    finite = np.isfinite(res.log_target[:n_samples])
    samples = samples[finite]
    loglik = angles_log_likelihood(samples, meas, sensor) if samples.size else np.array([-np.inf])
    log_l_harm = _harmonic_log_evidence(loglik)

    if indicator is not None and order == "after":
        inside = indicator(samples) if samples.size else np.zeros(0, bool)
        frac = float(inside.mean()) if inside.size else 0.0
        log_l_ind = math.log(frac) if frac > 0 else -math.inf
        samples = samples[inside]
    elif indicator is not None:
        # order "before": the IS weights were computed against N I_F p; divide by l_Theta so that
        # log_l_is holds l_z|Theta and the product keeps l_Theta l_z|Theta.
        log_l_ind = log_l_ind_before
        log_l_is -= log_l_ind_before
        log_l_harm = log_l_harm  # harmonic form on the truncated prior: 1/l = mean 1/p(z|x)
    else:
        log_l_ind = 0.0
    return ComponentPosterior(samples, log_l_is, log_l_harm, float(log_l_grid), float(log_l_ind),
                              res.acceptance_rate, res.ess, int(lw.size))


@dataclass(frozen=True)
class PGM2Result:
    """Result of :func:`pgm2_update`.

    Attributes
    ----------
    posterior : the posterior mixture of Eq. 21 (ECI km, km/s).
    particles : (N, 6) resampled particles for the next propagation.
    labels : (N,) index of the posterior component each particle's ensemble sample belongs to.
    ensemble_log_weights : (K,) normalised log w_i^+ of the prior components (Eq. 10a).
    log_likelihoods : (K,) log l_i used for the weights.
    log_likelihoods_is, log_likelihoods_harmonic : (K,) both estimators, for comparison.
    acceptance_rate : sample-weighted mean MCMC acceptance over components.
    ess : total effective sample size over ensembles.
    """

    posterior: GaussianMixture
    particles: np.ndarray
    labels: np.ndarray
    ensemble_log_weights: np.ndarray
    log_likelihoods: np.ndarray
    log_likelihoods_is: np.ndarray
    log_likelihoods_harmonic: np.ndarray
    acceptance_rate: float
    ess: float
    log_evidence: float
    indicator_fraction: float | None = None


def _allocate(n_total: int, log_w: np.ndarray, floor: int) -> np.ndarray:
    """Ensemble sizes proportional to the expected posterior weights, with a floor."""
    w = np.exp(log_w - logsumexp(log_w)) if np.any(np.isfinite(log_w)) else np.full(log_w.size, 1.0 / log_w.size)
    sizes = np.maximum(floor, np.ceil(w * n_total)).astype(int)
    return sizes


def pgm2_update(
    prior,
    meas: AnglesMeasurement,
    sensor: AnglesModel,
    n_particles: int,
    rng: np.random.Generator,
    cfg: PGM2Config = PGM2Config(),
    indicator: Indicator | None = None,
    order: str = "after",
    *,
    cluster_fit_points: int | None = None,
    max_samples_per_chain: int | None = None,
    thin: int | None = None,
) -> PGM2Result:
    """One extended PGM-II update of a prior mixture (or the uniform box) with an angles measurement.

    Parameters
    ----------
    prior : :class:`GaussianMixture` (ECI, km, km/s) or :class:`UniformBox`.
    meas, sensor : measurement and model.
    n_particles : particles returned for the next propagation.
    indicator : optional characteristic-bounds indicator fused at this step (section 4.3).
    cluster_fit_points, max_samples_per_chain : large-ensemble shortcuts (None = off, the
        default): ``fit_points`` of the clustering of each ensemble
        (:func:`~hpgm_ros.filters.clustering.cluster_particles`) and the cap on samples per MCMC
        chain (:func:`sample_component_posterior`).
    thin : None (default) = ``cfg.mcmc.thin``; else the chains' thinning (the large-ensemble
        shortcut: 1).  The moves are independence Metropolis-Hastings moves from the
        line-of-sight proposal, which is nearly the exact component posterior (acceptance
        0.99-1.00 measured at 10^5 particles), so a kept state repeats the previous one with
        probability 1 - acceptance and consecutive states are as good as independent: thinning
        by 2 doubles the target evaluations for no gain in effective samples
        (docs/RESULTS.md, "Speed at 10^5 particles").
    """
    if isinstance(prior, UniformBox):
        components: Sequence = [prior]
        log_w_prior = np.zeros(1)
    elif isinstance(prior, GaussianMixture):
        # zero-weight components carry no prior mass: skip them (never let them win the weights)
        keep = np.flatnonzero(prior.weights > 0)
        components = [(prior.means[i], prior.covs[i]) for i in keep]
        log_w_prior = np.log(prior.weights[keep])
    else:
        raise ValueError("prior must be a GaussianMixture or a UniformBox")

    # Pilot: the LOS proposals' quadrature evidences allocate ensemble sizes (cheap, no sampling).
    if len(components) > 1:
        los = line_of_sight(meas, sensor)
        grid_l = np.array([gaussian_los_proposal(m, P, los, cfg.rho_max_km)[2] for m, P in components])
        sizes = _allocate(n_particles, log_w_prior + grid_l, cfg.min_samples_per_component)
    else:
        sizes = np.array([n_particles])
    if indicator is not None and order == "after":
        # oversample so that about n_particles survive the indicator
        frac = _pilot_fraction(components, meas, sensor, rng, cfg, indicator)
        sizes = np.ceil(sizes / max(frac, 0.05)).astype(int)

    posts = [sample_component_posterior(c, meas, sensor, int(s), rng, cfg, indicator, order,
                                        max_samples_per_chain=max_samples_per_chain, thin=thin)
             for c, s in zip(components, sizes, strict=True)]
    log_l_is = np.array([p.log_l("is") for p in posts])
    log_l_h = np.array([p.log_l("harmonic") for p in posts])
    log_l = log_l_is if cfg.evidence == "is" else log_l_h
    log_post = log_w_prior + log_l
    # a usable ensemble has enough distinct samples for the clustering's full covariances
    min_distinct = max(cfg.min_points, 7)
    usable = np.isfinite(log_post) & np.array(
        [p.samples.shape[0] >= min_distinct and unique_rows(p.samples)[0].shape[0] >= min_distinct for p in posts])
    if not np.any(usable):
        inside = np.array([p.log_l_indicator for p in posts]) > -np.inf
        if indicator is not None and not np.any(inside):
            raise BoundsInconsistent("PGM-II: no sample consistent with the measurement satisfies the "
                                     "characteristic bounds (fraction inside 0 for every component)")
        if np.any(np.isfinite(log_post)):
            raise NumericalFault(f"PGM-II: every ensemble with a finite likelihood has fewer than {min_distinct} "
                                 "distinct samples (zero MCMC acceptance with too few chains?); cannot fit "
                                 "6-D covariances")
        raise CustodyLost("PGM-II: every component has zero likelihood (no sample consistent with the "
                          "measurement and bounds); the estimate has lost the target")
    log_post = np.where(usable, log_post, -np.inf)
    log_evidence = float(logsumexp(log_post))
    log_post = log_post - log_evidence

    # Eq. 15 + 21: cluster each ensemble, posterior weights w_i^+ w_{i,m}^+
    weights, means, covs, ens_of = [], [], [], []
    for i, p in enumerate(posts):
        if not usable[i]:
            continue
        cr = cluster_particles(p.samples, rng, n_components=cfg.components_per_ensemble, min_points=cfg.min_points,
                               fit_points=cluster_fit_points)
        mix = cr.mixture
        weights.append(np.exp(log_post[i]) * mix.weights)
        means.append(mix.means)
        covs.append(mix.covs)
        ens_of.append((i, cr.labels))
    posterior = GaussianMixture.from_components(np.concatenate(weights), np.concatenate(means),
                                                np.concatenate(covs), regularize=True)

    # Algorithm 2 step 5: resample N particles from the weighted ensembles
    if cfg.resample_from == "mixture":
        particles, labels = posterior.sample(n_particles, rng, return_labels=True)
    else:
        w_ens = np.exp(log_post[usable])
        counts = rng.multinomial(n_particles, w_ens / w_ens.sum())
        parts, labs = [], []
        offset = 0
        for (i, lab), c in zip(ens_of, counts, strict=True):
            A = posts[i].samples
            if c > 0:
                idx = rng.choice(A.shape[0], size=c, replace=c > A.shape[0])
                parts.append(A[idx])
                labs.append(lab[idx] + offset)
            offset += int(lab.max()) + 1
        particles = np.concatenate(parts)
        labels = np.concatenate(labs)
    acc = np.array([p.acceptance_rate for p in posts])
    n_s = np.array([p.n_proposals for p in posts], dtype=float)
    return PGM2Result(
        posterior=posterior,
        particles=particles,
        labels=labels,
        ensemble_log_weights=log_post,
        log_likelihoods=log_l,
        log_likelihoods_is=log_l_is,
        log_likelihoods_harmonic=log_l_h,
        acceptance_rate=float(np.sum(acc * n_s) / np.sum(n_s)),
        ess=float(sum(p.ess for p in posts)),
        log_evidence=log_evidence,
        # fraction of the angles-only posterior inside the bounds: sum_i w_i^z l_i^Theta / sum_i w_i^z
        indicator_fraction=(float(np.exp(logsumexp(log_w_prior + log_l_is)
                                         - logsumexp(log_w_prior + log_l_is - np.array([p.log_l_indicator for p in posts]))))
                            if indicator is not None else None),
    )


def _pilot_fraction(components, meas, sensor, rng, cfg, indicator) -> float:
    """Fraction of posterior samples inside the bounds, from a small pilot (for oversampling)."""
    fr = []
    for c in components[:6]:
        p = sample_component_posterior(c, meas, sensor, 400, rng, PGM2Config(mcmc=MCMCConfig(n_chains=100, burn_in=1, thin=1)))
        fr.append(float(np.mean(indicator(p.samples))) if p.samples.size else 0.0)
    return float(np.mean(fr)) if fr else 1.0
