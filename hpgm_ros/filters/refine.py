"""Batch refinement over the whole observation history (multi-start Levenberg-Marquardt).

A recursive mixture filter forgets: every update replaces the observations so far by a handful
of Gaussian components fitted to particles, and where the measurement is nonlinear across a
component (long arcs, the 4.9-day gap of the L2 scenario) the mixture ends far wider than the
information the observations hold (docs/RESULTS.md, "Where the information goes").  This module
recovers it: the state at the current epoch ``t_k`` is fitted to *all* observations so far,

    chi2(x_k) = sum_j | (z_j - h_j(f(x_k; t_j, t_k))) / sigma_j |^2,

by Levenberg-Marquardt (Marquardt's diagonal scaling), the Jacobian of each residual being
``H_j Phi(t_j, t_k)`` with ``Phi`` the ECI state-transition matrix of the filter's own
propagator (:func:`hpgm_ros.astro.propagation.propagate_eci`, ``stm=True``), so the fit uses the
same dynamics and tolerances as the particles.  It starts from every component mean at once
(one vectorised propagation per observation interval for all starts).  The fitted Gaussian of
a start is ``N(x*, A^-1)`` with ``A = J^T J`` at ``x*`` (the Laplace approximation of the
likelihood; the uniform prior box is flat), and it is *accepted* only if

1. the fit converged and lowered chi2 below that of its start;
2. ``chi2(x*)`` passes the chi-square test of the residuals, ``chi2 <= Q(accept_probability,
   2M - 6)`` for M two-angle observations (a consistency check of the fit itself);
3. the Gaussian is adequate, checked at its own sigma points: at ``x* +- c L e_i``
   (``A^-1 = L L^T``) the *exact* chi2 must rise by ``c^2`` within ``linearity_tol`` relative
   (a quadratic chi2 surface there means a Gaussian posterior; early in a pass, when the range
   along the line of sight is still nonlinear, the check fails and the filter's particle
   posterior is kept).

Accepted solutions that coincide (Mahalanobis d2 below ``merge_d2``) are merged, and the rest
weighted by their Laplace evidence ``exp(-chi2 / 2) sqrt(det A^-1)``.  Each kept Gaussian is then
widened where the information ``J^T J`` at its own one-sigma points is smaller than at ``x*``
(:func:`cover_information`; measured on the paper's NRHO, seed 3, the first accepted fit: the
Laplace covariance was 0.67x the bound at the truth along one direction, 0.84x after), and out
to two sigmas when that covering fired.  Where it fired (the information varies across the fit,
so its chi2 may not be quadratic beyond the sigma points) the fit is also checked against
the filter's own posterior particles weighted by the batch likelihood over their density
(:func:`particle_spread`, an importance-sampled batch posterior that assumes no Gaussian shape
for the likelihood, only that the particles' density is the mixture fitted to them),
and refused when that spreads far beyond the fit's covariance, or, for a fit of few observations,
when that sample holds many times the Gaussian's mass beyond the fit's 0.999 ellipsoid
(:func:`particle_tail`: a valley that curves away beyond the sigma points, which a chi2 test of
``2M - 6`` degrees of freedom cannot see), or when the batch likelihood has another minimum beyond
the fit among those particles that holds more than that share of its Laplace mass
(:func:`particle_modes`: for where the particles lie too far from the fit to weigh it).  A fit refused because its chi2
is not quadratic (at the sigma points or across the particles) reports its batch posterior
(``RefinedMixture.floor``), which the caller's posterior must cover (:func:`spread_to_cover`).
Pure numpy/scipy.

A history of bounded length (``max_history``) drops its oldest observations; their information is
kept as a :class:`HistoryPrior` (square-root information form, the fixed-lag smoother's prior): the
dropped observations linearised at the estimate of the time they were dropped and compressed by a
QR factorisation into at most six whitened pseudo-residuals ``d - R (x(t_p) - x_ref)`` at the
epoch ``t_p`` of the last one dropped (:func:`fold_into_prior`).  The fit then minimises
``chi2 + |d - R (f(x_k; t_p, t_k) - x_ref)|^2``, and its Laplace covariance holds the information of
every observation so far, not only of those still in the window.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.linalg import solve_triangular
from scipy.stats import chi2 as chi2_dist

from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.protocols import AnglesModel

__all__ = ["RefineConfig", "HistoryFit", "HistoryPrior", "history_residuals", "fit_history", "RefinedMixture",
           "refine_mixture", "fold_into_prior", "cover_information", "box_prior", "spread_to_cover",
           "particle_spread", "particle_tail", "particle_modes", "PARTICLE_CHECK_MIN_ESS", "PARTICLE_TAIL_MIN_ESS",
           "MAX_RADIUS_KM", "MAX_SPEED_KM_S", "ROOT_CHI2", "RootPosterior", "find_root", "root_posterior",
           "NO_START_PASSED", "PRIOR_REJECTED", "floor_resample_pool"]

#: :attr:`RefinedMixture.reason` when no start of the fit passed its chi-square test (every start
#: converged to a chi2 above it, ``RefinedMixture.all_rejected``, or none converged at all)
NO_START_PASSED = "no start passed the chi-square test"
#: The start of :attr:`RefinedMixture.reason` when every accepted fit fails the chi-square test of a
#: checked prior's own rows (:attr:`HistoryPrior.check_level`; ``RefinedMixture.prior_chi2``)
PRIOR_REJECTED = "the prior's own rows fail their chi-square test"

#: A trial state farther than this from the Earth's centre, km, is unphysical for an orbit fit here
#: (26 lunar distances, ~7x the radius of the Earth's Hill sphere, 1.5e6 km): it is not propagated
#: or modelled, and its residuals count as not finite (a Levenberg-Marquardt step to it is rejected).
MAX_RADIUS_KM = 1e7
#: Likewise a trial speed above this, km/s (0.1 c; the light-time solution needs |v + V_E| < c).
MAX_SPEED_KM_S = 0.1 * 299792.458
#: Where an unphysical row is parked while the rows beside it are evaluated (any valid state).
_PARKED_STATE = np.array([4.0e5, 0.0, 0.0, 0.0, 1.0, 0.0])


def _park_unphysical(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(x', bad)``: ``bad`` (S,) True for the rows of ``x`` (S, 6) that are not finite, beyond
    :data:`MAX_RADIUS_KM` or faster than :data:`MAX_SPEED_KM_S`; ``x'`` is ``x`` itself when none
    is, else a copy with those rows parked at a valid state (so the vectorised propagation and
    light-time model of the other rows run; their results are those of a valid row there)."""
    with np.errstate(invalid="ignore", over="ignore"):
        bad = ~np.all(np.isfinite(x), axis=1)
        bad |= np.einsum("si,si->s", x[:, :3], x[:, :3]) > MAX_RADIUS_KM**2
        bad |= np.einsum("si,si->s", x[:, 3:], x[:, 3:]) > MAX_SPEED_KM_S**2
    if bad.any():
        x = x.copy()
        x[bad] = _PARKED_STATE
    return x, bad


@dataclass(frozen=True)
class RefineConfig:
    """Settings of the full-history refinement (module docstring).

    Attributes
    ----------
    min_observations : refine only with at least this many observations in the history (>= 4:
        the chi-square test needs 2M - 6 > 0 degrees of freedom).
    max_iterations : Levenberg-Marquardt iterations per update.
    accept_probability : chi-square quantile of the residual test (dof 2M - 6).
    linearity_tol : largest relative error of the quadratic chi2 prediction at the sigma points.
    sigma_scale : c, the sigma points' distance in standard deviations (predicted rise c^2).
    min_coverage : the decided starts (accepted, or converged to a chi2 the residual test rejects)
        must carry at least this share of the filter's posterior weight, else the particle
        posterior is kept (a start that has not converged may be the one that holds the truth).
    merge_d2 : solutions closer than this Mahalanobis d2 are one.
    lambda0 : initial Levenberg-Marquardt damping.
    max_history : observations kept (the most recent ones) in the filter state.
    max_iterations_undecided : when the undecided starts would veto an otherwise accepted fit
        (coverage below ``min_coverage``), they are iterated on to this many iterations in all
        before the veto stands (only that case: a fit that was not vetoed is unchanged; and not
        after an update the PGM-I stage handed to its PGM-II fallback, see
        :class:`~hpgm_ros.filters.stages.RefineStage`).
    fallback_starts : in that case, a start whose component mean hits a body on the way through
        the history is replaced by the best (lowest chi2) of this many of the component's
        particles nearest its mean (Mahalanobis), when the caller provides particles.
    cover_sigma : the accepted Gaussian ``N(x*, A^-1)`` is widened until it covers the inverse
        Gauss-Newton information ``(J^T J)^-1`` at each of its own ``x* +- cover_sigma L e_i``
        (:func:`cover_information`): where the information varies across the posterior (early
        in a pass, the angles' sensitivity changes with the range) the Laplace covariance at the
        fit is narrower than the bound at a state a sigma away, where the truth may be.  0 = off.
    cover_min_inflation : the widening is applied only when it grows the variance along some
        direction by more than this factor (nearly linear fits stay the plain Laplace fit).
    cover_max_inflation : the largest variance factor the widening may apply; a fit that would
        need more is refused ("information varies across the fit") and the filter's PGM-I/PGM-II
        posterior is kept.  Default 9 = ``sigma_scale``^2: the widened Gaussian's one-sigma
        ellipsoid then stays inside the +- ``sigma_scale`` Laplace sigmas where the chi2 surface
        was checked to be quadratic; a larger factor means the information changes by more than
        that within one sigma of the fit (nearly singular information at a sigma point: a range
        still unresolved along the line of sight), so no Gaussian at ``x*`` describes the
        posterior and the widened covariance would be a guess larger than any the data were
        checked against.  (Measured factors on the paper's scenarios: 1.1-1.45.)
    cover_extend_sigma : when the covering at ``cover_sigma`` fires (a factor above
        ``cover_min_inflation``: the information is not constant within that many sigmas), it
        continues at the points ``x* +- cover_extend_sigma L e_i`` (in standard deviations of the
        Laplace covariance): a draw of the posterior lies within +-1 sigma along a direction 68 %
        of the time and within +-2 sigma 95 %, so information that falls across the first sigma
        is covered where the truth can be (measured on the paper's NRHO seed 10, the first
        accepted fit: 0.76x the bound at the truth at 1 sigma, 0.94x at 2; docs/RESULTS.md,
        "Honest mid-pass", Fix 6).  If that would pass ``cover_max_inflation`` (or a point hits a
        body) the ``cover_sigma`` covering stands.  Values <= ``cover_sigma`` turn it off.
    floor_refused : when the fit is refused because its chi2 is not quadratic (a start passed the
        chi-square test of the residuals but not the sigma-point check), the filter's posterior
        that stands is convolved with the Gaussian of the spread it lacks (:func:`spread_to_cover`:
        each component's covariance grows by the same ``Q``, each particle by a draw of it) until
        its covariance covers the batch posterior of that best accepted fit: the inverse of ``J^T J``
        at the fit, the prior box's information (``diag(12 / width^2)`` at the first epoch)
        included, widened as an accepted fit is (:func:`cover_information`).  A
        recursive posterior narrower than the information the data hold along some direction
        is a claim the data do not make (docs/RESULTS.md, "Honest mid-pass", Fix 6).  Widenings
        below ``cover_min_inflation`` or above ``cover_max_inflation`` in variance are not applied
        (beyond the covering's bound the Laplace posterior of a fit that is not quadratic does not
        describe the data: factors of 22-84 after 4-5 observations, which misplaced the next
        PGM-I posteriors).  False: the posterior stands as the inner stage left it.
    floor_beyond_cap_level : a floor whose factor exceeds ``cover_max_inflation`` is applied all the
        same (no upper bound) when the standing posterior *excludes* the fit's mean at this level
        while the fit *is the same solution* at it: with the posterior's moment-matched ``(m, P)``
        and the floor ``(x*, F)``, ``(x* - m)^T P^-1 (x* - m)`` above the chi-square(6) quantile of
        this level and ``(x* - m)^T (P + F)^-1 (x* - m)`` at or below it (the two-estimate
        association test of track fusion).  The fit passed the residual chi-square test, so its
        mean is a state the data accept; a posterior that rules it out while the two agree once
        the fit's own covariance is counted is narrower than the data along the offset, not on
        another branch of the range (a fit on another branch fails the association test: d2
        200-800 on the 60 s NRHO pass before a good fit's 0.2-20).  Measured at a 60 s cadence, 50-64
        observations: the recursive cloud 20-280x too narrow in variance along one direction,
        the truth's NEES under the floor 8.4-62 (median 9.2) against 44-76 under the cloud
        (docs/RESULTS.md, "A refused fit's floor beyond the covering's cap").  The widening is the
        same :func:`spread_to_cover` convolution (only the directions where ``F`` exceeds ``P``
        grow), applied only when the widened posterior no longer excludes the fit's mean (the
        offset lies along the directions it widens).  >= 1 = off (the cap always holds).
    floor_beyond_cap_min_observations : ... and only when the fit holds at least this many
        observations (the history and those folded into its prior): over a short arc the widened
        posterior misplaced the next PGM-I updates (60 s cadence, factors 14-15 after 4-5
        observations on two seeds: the truth at HPD 0.998-0.9995 and NEES 20-24 by update 40-64,
        where it had been at 0.07-0.6 without; Fix 6 saw the same after 4-5 observations at the
        paper's cadence), where a widening after 47 did not.  Default 32, the span this filter
        treats as a long history (``RefineStage.refit_span``: the refit is thinned beyond two of
        them); the paper's passes (<= 18 observations) never reach it.  0 = any length.
    floor_beyond_cap_always : over such a long arc (``floor_beyond_cap_min_observations``) the
        refused fit's floor is applied beyond the cap without the exclusion half of the test of
        ``floor_beyond_cap_level`` (its association half and the widened posterior holding the
        fit's mean still decide: a fit on another branch of the range is not widened toward): a fit
        of 32+ observations that passed the residual test is the data's posterior to within its
        non-quadratic shape, and a recursive posterior narrower than it along a direction claims
        what the data do not.  The arc counts the history and the observations folded into its
        prior, not the updates a re-acquisition prior summarises.  Off by default: on the 60 s
        pass it removes the misses of updates 32-64 the tested gate leaves (fourteen seeds, 29 -> 3
        of 896 pairs above HPD 0.999; the cost 11-16x the CRLB at update 64 where the standing
        mixture claimed 1.7-15x), but over the whole pass (seed 2, 637 observations) it left the
        truth above HPD 0.999 at 30 updates (109-139) where the tested gate, widening at 96, had
        none, and ended at 1.06x the CRLB instead of 1.04x (docs/RESULTS.md "The 60 s pass beyond
        ten seeds, and the floor beyond the cap over every long arc").  True: the floor over every
        long arc.
    floor_resample_draws : over such a long arc (``floor_beyond_cap_min_observations``), where a
        refused fit's floor ``(x*, F)`` needs a factor above ``cover_max_inflation`` and the two are
        one solution (the association half of the test of ``floor_beyond_cap_level``, at 0.999
        whatever that level), the standing
        posterior is replaced by the batch posterior of the history itself (likelihood times the
        prior box, or the history prior), importance-sampled on the filter's particles together with
        this many draws of ``N(x*, F)`` (the defensive mixture of the two as the proposal,
        :func:`floor_resample_pool`), resampled and clustered, instead of being widened about its
        own mean: a widening beyond the cap covers the data's spread but leaves the posterior's mean
        where the recursive updates drifted it (the 60 s NRHO pass, seed 2: the truth above HPD 0.999
        at updates 109-139 with ``floor_beyond_cap_always``), where the batch posterior puts the
        estimate where the data do.  Not applied (nothing drawn from the filter's stream: the draws
        come from a generator jumped ahead of it) when the weights' effective sample size is below
        :data:`PARTICLE_CHECK_MIN_ESS`.  Measured with 2000 on the 60 s pass to 64 observations
        (eight seeds, 2,000 particles): 29 -> 6 of 512 (seed, update) pairs above HPD 0.999, the
        worst axis at update 64 2.3-12.8x the CRLB where the standing mixture claimed 1.7-12.2x.
        0 = off, the default (docs/RESULTS.md, "The batch posterior in place of a standing mixture
        the data's floor exceeds beyond the cap").
    particle_check : an accepted fit whose covering fired (a factor above ``cover_min_inflation``:
        the information varies across it, so its chi2 may not be quadratic beyond the sigma points)
        is checked against the filter's own posterior particles (at most this many, a fixed stride
        of them: no random draw), weighted by the same batch likelihood over the filter's
        posterior density as proposal (self-normalised importance sampling of the batch posterior,
        :func:`particle_spread`).  0 = off.
    particle_max_spread : the fit is refused ("the batch likelihood spreads beyond the fit") when
        that importance-sampled batch posterior's second moment about the fit's mean exceeds the
        fit's covariance by more than this variance factor along some direction (times the
        check's own control factor when that is above 1: the same weighting with the fit's Gaussian
        as the target, which measures how far the mixture fitted to the particles is from their
        density), with an effective sample size of at least :data:`PARTICLE_CHECK_MIN_ESS` (a fit that is the data's Gaussian
        posterior has factors near 1: 0.98-3.1 at the 166 checked refits of 72 ordinary runs; the
        chi2 of a range still unresolved along the line of sight is a curved valley whose mass
        lies many Laplace sigmas from the fit where the sigma points do not look: 14.7 on the
        real-sky az/el NRHO after four observations, docs/RESULTS.md "An accepted refit narrower
        than its own likelihood").  The refusal is handled as one of a chi2 that is not quadratic
        (the ``floor`` of ``floor_refused``).
    tail_check_level : a fit of few observations (``tail_check_max_observations``) that the
        particle check let through is also refused ("the batch posterior's tail lies beyond the
        fit") when that importance-sampled batch posterior holds more than ``tail_max_ratio`` times
        the Gaussian's own ``1 - tail_check_level`` of its mass beyond the fit's ``tail_check_level``
        ellipsoid (times the check's control mass when that is larger: the same mass with the fit's
        Gaussian as the target), with an effective sample size of at least
        :data:`PARTICLE_CHECK_MIN_ESS`, and of at least :data:`PARTICLE_TAIL_MIN_ESS` among the
        particles beyond the ellipsoid (:func:`particle_tail`).  Why: over four observations the
        chi2 test has 2 degrees of freedom and the sigma points look one to two sigmas out, so a
        valley of the chi2 that curves away beyond them is invisible to both, and a second moment
        can still match the fit's while the mass beyond its 0.999 ellipsoid is 15x the Gaussian's
        (the real-sky RA/Dec NRHO after four observations, where the truth lay; accepted, the one
        Gaussian's particles lost that tail and the truth stayed above HPD 0.999 for four more
        updates: docs/RESULTS.md "Few observations: the tail check").  Handled as the particle
        check's refusal (the ``floor``).  0 or 1 = off.
    tail_max_ratio : that bound (>= 1).
    tail_check_max_observations : the tail check runs only for a fit of at most this many
        observations (the history and those folded into its prior): where the chi2 test has
        ``2M - 6 <= 10`` degrees of freedom at the default 8.  0 = never.
    tail_mode_starts : the tail check's second measure of the same mass, for where the filter's
        particles are too far from the fit to weigh it (the ESS bounds above unmet): the
        Levenberg-Marquardt fit from this many of the filter's particles of lowest batch chi2
        (``max_iterations_undecided`` iterations) finds the batch likelihood's other minima; the
        Laplace mass (``exp(-chi2 / 2) sqrt(det A^-1)``, as the fit's own components are weighed)
        of those that pass the residual test, lie beyond the fit's ``tail_check_level`` ellipsoid
        (and inside the prior box) is compared with the same bound, ``tail_max_ratio`` times
        ``1 - tail_check_level`` (:func:`particle_modes`).  Why: the real-sky az/el NRHO after four
        observations, a fit at chi2 2.97 and a second minimum at chi2 10.8 where the truth lay
        (its smallest generalized eigenvalue against the CRLB 0.07, the fit's 1e-4: half the
        Laplace mass), with the filter's particles at an ESS of 3 for the fit (docs/RESULTS.md
        "The tail check's mode search").  0 = off.
    root_hpd : with exactly three observations since the prior box (six angles, six unknowns: too
        few for the fit's residual test) the data's own solution, the root ``x*`` of the angles
        equations (:func:`find_root`), is found from the posterior's components; when it lies
        above this highest-posterior-density level of the filter's posterior (measured with the
        posterior's own particles), that posterior is replaced by the exact posterior of the
        three observations under the box (:func:`root_posterior`).  >= 1 = off.
    root_search_bins : when that replacement fires, the filter's particles are binned by geocentric
        distance into this many equally populated bins (the angles leave the range open, and three
        observations can have several roots along it) and the particle of smallest chi2 of each bin
        is one more root start (:func:`find_roots`); every distinct root inside the box (these and
        the other roots the first starts reached) gets a branch of the exact posterior, weighted by
        its mass.  0 = off: only the first root's branch.
    refit_after_gap_s : a thinned history (:class:`~hpgm_ros.filters.stages.RefineStage`: with 64+
        observations the fit is tried at every k-th) still tries the fit at the first observation
        after a gap longer than this (s): the first observation of a new night or pass is the one
        that adds the most information about the dynamics, and the PGM-I update that stands
        instead propagated its components across the whole gap (measured on the real Chang'e 5-T1
        arc: 0.73x the batch posterior after the 24 h gap before its 73rd observation, skipped by
        the thinning).  One more fit per pass at most.  0 = off (the thinning alone).
    """

    min_observations: int = 4
    max_iterations: int = 20
    accept_probability: float = 0.9999
    linearity_tol: float = 0.3
    sigma_scale: float = 3.0
    min_coverage: float = 0.99
    merge_d2: float = 1.0
    lambda0: float = 1e-3
    max_history: int = 256
    max_iterations_undecided: int = 100
    fallback_starts: int = 16
    cover_sigma: float = 1.0
    cover_min_inflation: float = 1.1
    cover_max_inflation: float = 9.0
    cover_extend_sigma: float = 2.0
    floor_refused: bool = True
    floor_beyond_cap_level: float = 0.999
    floor_beyond_cap_min_observations: int = 32
    floor_beyond_cap_always: bool = False
    floor_resample_draws: int = 0
    root_hpd: float = 0.99
    particle_check: int = 2000
    particle_max_spread: float = 9.0
    tail_check_level: float = 0.999
    tail_max_ratio: float = 5.0
    tail_check_max_observations: int = 8
    tail_mode_starts: int = 32
    root_search_bins: int = 8
    refit_after_gap_s: float = 10800.0

    def __post_init__(self) -> None:
        if not (self.cover_sigma >= 0.0 and self.cover_min_inflation >= 1.0):
            raise ValueError("refine cover_sigma must be >= 0 and cover_min_inflation >= 1")
        if not self.cover_max_inflation >= self.cover_min_inflation:   # NaN refused too
            raise ValueError("refine cover_max_inflation must be >= cover_min_inflation")
        if self.floor_beyond_cap_min_observations < 0:
            raise ValueError("refine floor_beyond_cap_min_observations must be >= 0, got "
                             f"{self.floor_beyond_cap_min_observations}")
        if self.floor_resample_draws < 0:
            raise ValueError(f"refine floor_resample_draws must be >= 0 (0: off), got {self.floor_resample_draws}")
        if not 0.0 < self.floor_beyond_cap_level:   # NaN refused too
            raise ValueError(f"refine floor_beyond_cap_level must be > 0 (>= 1: off), got {self.floor_beyond_cap_level}")
        if not self.cover_extend_sigma >= 0.0:
            raise ValueError(f"refine cover_extend_sigma must be >= 0, got {self.cover_extend_sigma}")
        if self.min_observations < 4:
            raise ValueError(f"refine min_observations must be >= 4, got {self.min_observations}")
        if self.max_iterations < 1 or self.max_history < self.min_observations:
            raise ValueError("refine max_iterations must be >= 1 and max_history >= min_observations")
        if self.max_iterations_undecided < self.max_iterations or self.fallback_starts < 0:
            raise ValueError("refine max_iterations_undecided must be >= max_iterations, fallback_starts >= 0")
        if not 0.0 < self.accept_probability < 1.0 or not 0.0 < self.min_coverage <= 1.0:
            raise ValueError("refine accept_probability must lie in (0, 1) and min_coverage in (0, 1]")
        if self.particle_check < 0 or not self.particle_max_spread >= 1.0:   # NaN refused too
            raise ValueError("refine particle_check must be >= 0 and particle_max_spread >= 1")
        if not (0.0 <= self.tail_check_level <= 1.0 and self.tail_max_ratio >= 1.0):   # NaN refused too
            raise ValueError("refine tail_check_level must lie in [0, 1] (0 or 1: off) and tail_max_ratio be >= 1")
        if self.tail_check_max_observations < 0 or self.tail_mode_starts < 0:
            raise ValueError("refine tail_check_max_observations and tail_mode_starts must be >= 0, got "
                             f"{self.tail_check_max_observations}, {self.tail_mode_starts}")
        if not 0.0 < self.root_hpd:   # NaN refused too
            raise ValueError(f"refine root_hpd must be > 0 (>= 1: off), got {self.root_hpd}")
        if not self.refit_after_gap_s >= 0.0:   # NaN refused too
            raise ValueError(f"refine refit_after_gap_s must be >= 0 (0: off), got {self.refit_after_gap_s}")
        if self.root_search_bins < 0:
            raise ValueError(f"refine root_search_bins must be >= 0 (0: off), got {self.root_search_bins}")
        if not (self.linearity_tol > 0.0 and self.sigma_scale > 0.0 and self.merge_d2 >= 0.0 and self.lambda0 > 0.0):
            raise ValueError("refine linearity_tol, sigma_scale, lambda0 must be positive, merge_d2 >= 0")


@dataclass(frozen=True)
class HistoryPrior:
    """The information of observations dropped from the history, as whitened pseudo-residuals.

    ``r(x) = d - R (x(t_s) - x_ref)`` with ``x(t_s)`` the state at the prior's epoch ``t_s`` (s, the
    epoch of the last observation dropped), ``x_ref`` (6,) ECI km, km/s the linearisation point
    there, ``R`` (q, 6) (q <= 6) its square-root information (per km, per km/s) and ``d`` (q,) the
    whitened residual at ``x_ref``.  ``n_observations`` counts the observations folded in.
    ``check_level`` (0: none): a fit standing on this prior must also pass the chi-square test of
    the prior's own rows, ``||R (x(t_s) - x_ref) - d||^2 <= chi2_q^-1(check_level)``, which the
    pooled test of every row cannot see when the prior dominates it (a re-acquired estimate as the
    prior: :class:`~hpgm_ros.tracking.monitor.MonitorConfig` ``refit_prior_level``).  A fold
    (:func:`fold_into_prior`) returns an unchecked prior.
    """

    t_s: float
    x_ref: np.ndarray
    R: np.ndarray
    d: np.ndarray
    n_observations: int
    check_level: float = 0.0

    @property
    def rows(self) -> int:
        return int(self.d.size)


def history_residuals(states_eci: np.ndarray, t_s: float, history, sensor: AnglesModel, *, rtol: float,
                      atol: float, jacobian: bool = True, dynamics=None, model_for=None,
                      prior: HistoryPrior | None = None):
    """Whitened residuals of every observation in ``history`` for ECI states (S, 6) at ``t_s``.

    Returns ``(r, J, ok)``: ``r`` (S, 2M) = (z_j - h_j(x_j)) / sigma_j, ``J`` (S, 2M, 6) =
    d h_j / d x(t_s) / sigma_j (None unless ``jacobian``), ``ok`` (S,) False where a propagation
    hit a body.  One propagation call per observation interval for all S states, backwards from
    ``t_s`` through the history (ascending epochs, the last <= ``t_s``).  ``dynamics``: the
    filter's dynamics model (None: the CR3BP of ``sensor.model``); ``model_for(measurement)``: the
    measurement model of an observation (None: ``sensor.for_measurement``), as the filter's
    :meth:`~hpgm_ros.filters.hpgm.Filter.sensor_for`.  ``prior`` (a :class:`HistoryPrior` at or
    before the first epoch): its ``q`` pseudo-residuals are appended (``r`` (S, 2M + q)).
    """
    dyn = sensor.model if dynamics is None else dynamics
    model_for = sensor.for_measurement if model_for is None else model_for
    x = np.atleast_2d(np.asarray(states_eci, dtype=float)).copy()
    S, M = x.shape[0], len(history)
    r: np.ndarray = np.empty((S, M, 2))
    J: Any = np.empty((S, M, 2, 6)) if jacobian else None  # (None without the Jacobian)
    phi: Any = np.broadcast_to(np.eye(6), (S, 6, 6)).copy() if jacobian else None
    # an unphysical trial state (non-finite, escaped, faster than light allows) is not evaluated: its
    # row is parked at a valid state and reported not ok, so a Levenberg-Marquardt step to it is a
    # rejected step, not an exception that loses the whole fit (and the observation with it)
    x, bad = _park_unphysical(x)
    ok = ~bad
    t = float(t_s)
    for j in range(M - 1, -1, -1):   # loop over observation epochs (tens), vectorised over starts
        obs: AnglesMeasurement = history[j]
        if obs.t_s != t:
            p = propagate_eci(x, t, obs.t_s, dyn, rtol=rtol, atol=atol, stm=jacobian)
            ok &= p.ok
            x = p.states_eci
            if jacobian:
                phi = p.stm_eci @ phi
            t = obs.t_s
            x, bad = _park_unphysical(x)
            ok &= ~bad
        m = model_for(obs)
        r[:, j] = m.residual(obs.z, m.predict(x, t)) / obs.sigma_rad
        if jacobian:
            J[:, j] = (m.jacobian(x, t) @ phi) / obs.sigma_rad[:, None]
    r, J = r.reshape(S, 2 * M), (J.reshape(S, 2 * M, 6) if jacobian else None)
    if prior is not None:
        if prior.t_s != t:
            p = propagate_eci(x, t, prior.t_s, dyn, rtol=rtol, atol=atol, stm=jacobian)
            ok &= p.ok
            x = p.states_eci
            if jacobian:
                phi = p.stm_eci @ phi
        r = np.concatenate([r, prior.d - (x - prior.x_ref) @ prior.R.T], axis=1)
        if jacobian:
            J = np.concatenate([J, prior.R @ phi], axis=1)
    ok &= np.all(np.isfinite(r), axis=1)
    return r, J, ok


def _scaled_solve(A: np.ndarray, b: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Solve (A + lam diag(A)) x = b per start, through the correlation scaling of A."""
    d = np.sqrt(np.clip(np.diagonal(A, axis1=1, axis2=2), 1e-300, None))
    As = A / (d[:, :, None] * d[:, None, :]) + lam[:, None, None] * np.eye(6)
    return np.linalg.solve(As, (b / d)[..., None])[..., 0] / d


def _scaled_inv(A: np.ndarray) -> np.ndarray:
    d = np.sqrt(np.clip(np.diagonal(A, axis1=1, axis2=2), 1e-300, None))
    inv = np.linalg.inv(A / (d[:, :, None] * d[:, None, :])) / (d[:, :, None] * d[:, None, :])
    return 0.5 * (inv + np.swapaxes(inv, 1, 2))


@dataclass(frozen=True)
class HistoryFit:
    """Per start: ``means`` (S, 6), ``covs`` (S, 6, 6) = A^-1, ``chi2`` (S,), ``chi2_start`` (S,),
    ``converged`` / ``accepted`` (S,) and the chi-square ``threshold`` of the residual test."""

    means: np.ndarray
    covs: np.ndarray
    chi2: np.ndarray
    chi2_start: np.ndarray
    converged: np.ndarray
    accepted: np.ndarray
    threshold: float
    iterations: int


def fit_history(starts: np.ndarray, t_s: float, history, sensor: AnglesModel, config: RefineConfig, *,
                rtol: float, atol: float, dynamics=None, model_for=None,
                prior: HistoryPrior | None = None) -> HistoryFit:
    """Levenberg-Marquardt from every start (S, 6) (ECI km, km/s at ``t_s``); module docstring.
    With a ``prior`` its rows are part of chi2 and of the residual test's degrees of freedom."""
    x = np.array(starts, dtype=float, ndmin=2)
    S, M = x.shape[0], len(history)
    dof = 2 * M + (prior.rows if prior is not None else 0) - 6
    threshold = float(chi2_dist.ppf(config.accept_probability, dof)) if dof > 0 else -np.inf
    hr = dict(rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for, prior=prior)
    r, J, ok = history_residuals(x, t_s, history, sensor, **hr)
    chi2 = np.where(ok, np.einsum("si,si->s", r, r), np.inf)
    chi2_start = chi2.copy()
    lam = np.full(S, config.lambda0)
    converged = np.zeros(S, bool)
    active = ok.copy()
    it = 0
    for _ in range(config.max_iterations):   # LM iterations, vectorised over the starts
        it += 1
        if not active.any():
            break
        idx = np.flatnonzero(active)
        A = np.einsum("sia,sib->sab", J[idx], J[idx])
        g = np.einsum("sia,si->sa", J[idx], r[idx])
        step = _scaled_solve(A, g, lam[idx])
        r_n, J_n, ok_n = history_residuals(x[idx] + step, t_s, history, sensor, **hr)
        chi2_n = np.where(ok_n, np.einsum("si,si->s", r_n, r_n), np.inf)
        better = chi2_n < chi2[idx]
        gain = np.einsum("sa,sa->s", g, step)          # predicted chi2 decrease / 2 (GN)
        b = idx[better]
        x[b] += step[better]
        r[b], J[b], chi2_old = r_n[better], J_n[better], chi2[b].copy()
        chi2[b] = chi2_n[better]
        lam[b] = np.maximum(lam[b] / 10.0, 1e-12)
        lam[idx[~better]] *= 10.0
        done = np.zeros(S, bool)
        done[b] = (chi2_old - chi2[b] < 1e-3) | (np.abs(gain[better]) < 1e-4)
        done[idx[~better]] = lam[idx[~better]] > 1e8       # no descent left: stuck at a minimum
        converged |= done & (chi2 < np.inf)
        active &= ~done
    A = np.einsum("sia,sib->sab", J, J)
    covs = np.full((S, 6, 6), np.nan)                 # NaN for starts lost on a body at once
    fin = np.all(np.isfinite(A.reshape(S, -1)), axis=1)
    if fin.any():
        try:
            covs[fin] = _scaled_inv(A[fin])
        except np.linalg.LinAlgError:                 # a degenerate start (e.g. residuals that do not move)
            covs[fin] = np.linalg.pinv(A[fin], hermitian=True)
    accepted = converged & (chi2 <= threshold) & (chi2 <= chi2_start) & np.isfinite(chi2)
    return HistoryFit(x, covs, chi2, chi2_start, converged, accepted, threshold, it)


def fold_into_prior(prior: HistoryPrior | None, dropped, x_ref: np.ndarray, t_ref: float, sensor: AnglesModel, *,
                    rtol: float, atol: float, dynamics=None, model_for=None) -> HistoryPrior:
    """The prior with the observations ``dropped`` (ascending epochs, after ``prior.t_s``) folded in.

    Each is linearised at the estimate ``x_ref`` (6,) ECI at ``t_ref`` propagated to its epoch (the
    estimate of the time it is dropped); the stacked whitened system of the old prior (mapped to
    the new epoch by the STM) and the new observations' rows is compressed by a QR factorisation
    (square-root information filter), so the result has at most six rows at the epoch of the last
    dropped observation.  The constant residual the QR leaves out does not depend on the state.
    """
    dyn = sensor.model if dynamics is None else dynamics
    model_for = sensor.for_measurement if model_for is None else model_for
    dropped = list(dropped)
    t_new = float(dropped[-1].t_s)
    x_new = np.atleast_2d(np.asarray(x_ref, dtype=float))
    if float(t_ref) != t_new:
        x_new = propagate_eci(x_new, float(t_ref), t_new, dyn, rtol=rtol, atol=atol).states_eci
    rows_r, rows_j = [], []
    # residual rows of the dropped observations (and the old prior) about x_new at t_new
    r, J, ok = history_residuals(x_new, t_new, dropped, sensor, rtol=rtol, atol=atol, dynamics=dyn,
                                 model_for=model_for, prior=prior)
    if not ok[0]:
        raise np.linalg.LinAlgError("the estimate hits a body on the way back to the dropped observations")
    rows_r.append(r[0])
    rows_j.append(J[0])
    Q, R = np.linalg.qr(np.concatenate(rows_j), mode="reduced")
    d = Q.T @ np.concatenate(rows_r)
    n_prev = prior.n_observations if prior is not None else 0
    return HistoryPrior(t_new, x_new[0].copy(), R, d, n_prev + len(dropped))


def _gaussian_fits(fit: HistoryFit, t_s: float, history, sensor: AnglesModel, config: RefineConfig,
                   hr: dict) -> np.ndarray:
    """The starts whose fit is accepted *and* whose chi2 surface is quadratic at its sigma points
    (a bool mask over all starts; ``hr``: the keywords of :func:`history_residuals`)."""
    out = np.zeros(fit.accepted.shape, bool)
    # a Laplace covariance that is not numerically positive definite (a short, ill-conditioned arc)
    # cannot be a Gaussian posterior: not linear enough
    idx = np.flatnonzero(fit.accepted & np.all(np.isfinite(fit.covs.reshape(fit.covs.shape[0], -1)), axis=1))
    if idx.size:
        idx = idx[np.linalg.eigvalsh(fit.covs[idx])[:, 0] > 0.0]
    if idx.size == 0:
        return out
    try:
        L = np.linalg.cholesky(fit.covs[idx])                           # (K, 6, 6)
    except np.linalg.LinAlgError:
        return out
    c = config.sigma_scale
    offsets = c * np.concatenate([np.swapaxes(L, 1, 2), -np.swapaxes(L, 1, 2)], axis=1)   # (K, 12, 6)
    pts = (fit.means[idx][:, None, :] + offsets).reshape(-1, 6)
    r, _, ok = history_residuals(pts, t_s, history, sensor, jacobian=False, **hr)
    rise = (np.einsum("si,si->s", r, r) - np.repeat(fit.chi2[idx], 12)).reshape(-1, 12)
    err = np.abs(rise - c * c) / (c * c)
    out[idx] = np.all(ok.reshape(-1, 12), axis=1) & np.all(err <= config.linearity_tol, axis=1)
    return out


@dataclass(frozen=True)
class RefinedMixture:
    """Outcome of :func:`refine_mixture`: ``weights`` / ``means`` / ``covs`` of the refined
    components (None when refused), ``reason`` (why refused, "" when accepted), ``coverage`` (the
    share of the filter's weight whose starts were decided), the best chi2 and its threshold;
    ``covs`` are the Laplace covariances widened by :func:`cover_information` (``inflation``)."""

    weights: np.ndarray | None
    means: np.ndarray | None
    covs: np.ndarray | None
    reason: str
    coverage: float
    chi2: float
    threshold: float
    iterations: int
    #: the largest variance factor :func:`cover_information` applied to a returned component (1 = none)
    inflation: float = 1.0
    #: refused as not quadratic with ``RefineConfig.floor_refused``: the batch posterior the kept
    #: posterior must cover, ``(mean (6,), cov (6, 6))`` ECI km, km/s at ``t_s`` (None otherwise)
    floor: tuple[np.ndarray, np.ndarray] | None = None
    #: :func:`particle_spread`'s factor where the particle check ran (NaN where it did not)
    spread: float = float("nan")
    #: where the tail check refused the fit (``RefineConfig.tail_check_level``): the batch posterior's
    #: mass beyond the fit's ellipsoid (:func:`particle_tail`; NaN elsewhere)
    tail: float = float("nan")
    #: where the tail check's mode search refused the fit (``RefineConfig.tail_mode_starts``): the
    #: Laplace mass of the batch likelihood's other minima beyond the fit's ellipsoid
    #: (:func:`particle_modes`; NaN elsewhere)
    modes: float = float("nan")
    #: refused with :data:`NO_START_PASSED` and some start converged: the data reject every
    #: converged fit (False where starts merely did not converge, and elsewhere)
    all_rejected: bool = False
    #: refused with :data:`PRIOR_REJECTED`: the smallest chi2 of the checked prior's own rows over
    #: the accepted fits (NaN elsewhere)
    prior_chi2: float = float("nan")


def prior_rows_chi2(means: np.ndarray, t_s: float, history, sensor: AnglesModel, hr: dict) -> np.ndarray:
    """chi2 (S,) of the prior's own rows ``||d - R (x(t_prior) - x_ref)||^2`` at fits ``means`` (S, 6)
    (ECI km, km/s at ``t_s``; ``hr``: the keywords of :func:`history_residuals`, its prior included);
    inf where a propagation hit a body."""
    q = hr["prior"].rows
    r, _, ok = history_residuals(means, t_s, history, sensor, jacobian=False, **hr)
    tail = r[:, r.shape[1] - q:]
    return np.where(ok, np.einsum("si,si->s", tail, tail), np.inf)


def refine_mixture(weights: np.ndarray, means: np.ndarray, t_s: float, history, sensor: AnglesModel,
                   config: RefineConfig, *, rtol: float, atol: float, dynamics=None,
                   model_for=None, particles: np.ndarray | None = None, labels: np.ndarray | None = None,
                   covs: np.ndarray | None = None, prior: HistoryPrior | None = None,
                   box: HistoryPrior | None = None, proposal=None) -> RefinedMixture:
    """Refine a mixture (weights (K,), means (K, 6), ECI at ``t_s``) over ``history``
    (``dynamics``, ``model_for``: as :func:`history_residuals`).

    ``particles`` (N, 6, ECI at ``t_s``) with their component ``labels`` (N,) and the component
    ``covs`` (K, 6, 6), when given, supply the fallback starts of components whose mean hits a
    body (:class:`RefineConfig` ``fallback_starts``).  ``prior``: the information of observations
    dropped from ``history`` (:class:`HistoryPrior`), part of every fit.  ``box``: the prior box
    as a pseudo-prior at the first epoch (:func:`box_prior`), used only for the ``floor`` of a fit
    refused as not quadratic when there is no ``prior`` (never in the fit itself), and for the box
    of :func:`particle_spread`.  ``proposal``: the filter's posterior (``logpdf``) the ``particles``
    were drawn from; with both, an accepted fit whose covering fired is checked against them
    (:class:`RefineConfig` ``particle_check``)."""
    if len(history) < config.min_observations:
        return RefinedMixture(None, None, None, "too few observations", 0.0, np.nan, np.nan, 0)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    hr = dict(rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for, prior=prior)
    fit = fit_history(means, t_s, history, sensor, config, **hr)
    acc = _gaussian_fits(fit, t_s, history, sensor, config, hr)
    # starts the data reject (converged to a chi2 above the test) are decided: only the weight of the
    # undecided ones (not converged in max_iterations, or lost on a body) can veto the refinement
    rejected = fit.converged & ~fit.accepted
    coverage = float(w[acc | rejected].sum())
    if acc.any() and coverage < config.min_coverage and config.max_iterations_undecided > config.max_iterations:
        fit, acc = _resolve_undecided(fit, acc, t_s, history, sensor, config, hr, particles, labels, covs)
        rejected = fit.converged & ~fit.accepted
        coverage = float(w[acc | rejected].sum())
    best = float(np.min(fit.chi2))
    if prior is not None and prior.rows and 0.0 < prior.check_level < 1.0 and fit.accepted.any():
        # the prior's own rows, which the pooled test cannot see when the prior dominates it
        cand = np.flatnonzero(fit.accepted)
        chi2_p = prior_rows_chi2(fit.means[cand], t_s, history, sensor, hr)
        limit = float(chi2_dist.ppf(prior.check_level, prior.rows))
        fails = cand[~(chi2_p <= limit)]
        if fails.size == cand.size:
            return RefinedMixture(None, None, None, f"{PRIOR_REJECTED} (chi2 {float(np.min(chi2_p)):.3g} over "
                                  f"{prior.rows} rows > {limit:.3g}, level {prior.check_level:g})", coverage, best,
                                  fit.threshold, fit.iterations, prior_chi2=float(np.min(chi2_p)))
        acc[fails] = False   # those fits contradict the prior: the others decide (the floor's too)
        ok_prior = fit.accepted.copy()
        ok_prior[fails] = False
        fit = replace(fit, accepted=ok_prior)
    if not acc.any():
        if not fit.accepted.any():
            return RefinedMixture(None, None, None, NO_START_PASSED, coverage, best, fit.threshold, fit.iterations,
                                  all_rejected=bool(fit.converged.any()))
        floor = (_refused_floor(fit, t_s, history, sensor, config, hr if prior is not None or box is None
                                else {**hr, "prior": box}) if config.floor_refused else None)
        return RefinedMixture(None, None, None, "chi2 not quadratic (nonlinear)", coverage, best, fit.threshold,
                              fit.iterations, floor=floor)
    if coverage < config.min_coverage:
        return RefinedMixture(None, None, None, f"undecided starts carry {1.0 - coverage:.3f} of the weight "
                              f"({int(acc.sum())} accepted, {int(rejected.sum())} rejected of {acc.size})",
                              coverage, best, fit.threshold, fit.iterations)
    order = np.flatnonzero(acc)[np.argsort(fit.chi2[acc])]
    kept: list[int] = []
    for i in order:   # merge coincident solutions (a handful of starts)
        if all(_d2(fit.means[i] - fit.means[k], fit.covs[k]) > config.merge_d2 for k in kept):
            kept.append(int(i))
    k = np.array(kept)
    logdet = np.linalg.slogdet(fit.covs[k])[1]
    logw = -0.5 * fit.chi2[k] + 0.5 * logdet          # the Laplace evidence of each fit
    wk = np.exp(logw - logw.max())
    covs_k = fit.covs[k].copy()
    inflation = np.ones(k.size)
    for j, i in enumerate(k):   # the few kept solutions (usually one)
        cov_j, inflation[j] = cover_information(fit.means[i], fit.covs[i], t_s, history, sensor, config, hr)
        if cov_j is None:   # the information varies too much across this fit for any Gaussian at x*
            return RefinedMixture(None, None, None, f"information varies across the fit (widening "
                                  f"{inflation[j]:.3g} > {config.cover_max_inflation:g} in variance)",
                                  coverage, best, fit.threshold, fit.iterations, float(inflation[j]))
        covs_k[j] = cov_j
    wk = wk / wk.sum()
    spread = tail = modes = float("nan")
    if (config.particle_check > 0 and particles is not None and proposal is not None
            and inflation.max() > config.cover_min_inflation):
        # the information varies across the fit: is its Gaussian the batch posterior beyond the sigma points?
        m_r = wk @ fit.means[k]
        d_r = fit.means[k] - m_r
        P_r = np.einsum("k,kab->ab", wk, covs_k) + d_r.T @ (d_r * wk[:, None])
        spread, ess, control = particle_spread(m_r, P_r, particles, proposal, t_s, history, sensor, hr, box,
                                               config.particle_check)
        why = ""
        if spread > config.particle_max_spread * max(1.0, control) and ess >= PARTICLE_CHECK_MIN_ESS:
            why = (f"the batch likelihood spreads beyond the fit ({spread:.3g}x its covariance in variance over "
                   f"the filter's particles, ESS {ess:.0f})")
        elif (0.0 < config.tail_check_level < 1.0
              and len(history) + (prior.n_observations if prior is not None and prior.rows else 0)
              <= config.tail_check_max_observations):
            # few observations: the chi2 test (2M - 6 degrees of freedom) cannot see a valley that curves
            # away beyond the sigma points; does the batch posterior hold its tail outside the fit?
            mass, ess, c_mass, tail_ess = particle_tail(m_r, P_r, particles, proposal, t_s, history, sensor, hr, box,
                                                        config.particle_check, config.tail_check_level)
            if (mass > config.tail_max_ratio * max(1.0 - config.tail_check_level, c_mass)
                    and ess >= PARTICLE_CHECK_MIN_ESS and tail_ess >= PARTICLE_TAIL_MIN_ESS):
                tail = mass
                why = (f"the batch posterior's tail lies beyond the fit ({mass:.3g} of its mass outside the fit's "
                       f"{config.tail_check_level:g} ellipsoid over the filter's particles, ESS {ess:.0f})")
            elif config.tail_mode_starts > 0:
                # the same mass, counted at the batch likelihood's other minima (found from the particles
                # of lowest chi2) where the particles are too far from the fit to weigh it
                mass, n_modes, chi2_mode = particle_modes(m_r, P_r, fit.means[k], fit.covs[k], fit.chi2[k], particles,
                                                          t_s, history, sensor, config, hr, box)
                if mass > config.tail_max_ratio * (1.0 - config.tail_check_level):
                    modes = mass
                    why = (f"the batch likelihood has another minimum beyond the fit ({mass:.3g} of its Laplace "
                           f"mass at {n_modes} minima outside the fit's {config.tail_check_level:g} ellipsoid, "
                           f"the best at chi2 {chi2_mode:.3g})")
        if why:
            floor = (_refused_floor(fit, t_s, history, sensor, config, hr if prior is not None or box is None
                                    else {**hr, "prior": box}) if config.floor_refused else None)
            return RefinedMixture(None, None, None, why, coverage, best, fit.threshold, fit.iterations,
                                  float(inflation.max()), floor=floor, spread=spread, tail=tail, modes=modes)
    return RefinedMixture(wk, fit.means[k], covs_k, "", coverage, best, fit.threshold,
                          fit.iterations, float(inflation.max()), spread=spread)


def cover_information(mean: np.ndarray, cov: np.ndarray, t_s: float, history, sensor: AnglesModel,
                      config: RefineConfig, hr: dict) -> tuple[np.ndarray | None, float]:
    """``(cov', inflation)``: ``cov`` (6, 6) of a fitted Gaussian at ``mean`` (ECI km, km/s at
    ``t_s``) widened to cover the inverse Gauss-Newton information of the history (``hr``: the
    keywords of :func:`history_residuals`, the prior included) at each of its points
    ``mean +- c L e_i`` (``cov = L L^T``, ``c = config.cover_sigma``), and the largest factor by
    which a direction's variance grew.

    In the coordinates whitened by ``L`` the covariance ``W`` starts at the identity; for each
    point the information ``G = L^T J^T J L`` there is compared with ``W^-1`` (``W = K K^T``,
    eigen-decomposition ``K^T G K = U diag(mu) U^T``) and every direction with ``mu < 1`` (less
    information than the covariance claims) is widened to ``1 / mu``: ``W <- K U diag(max(1,
    1 / mu)) U^T K^T``, which only grows ``W``, so the result covers every point's ``(J^T J)^-1``
    and ``cov``.  ``cov`` itself is returned (factor 1) when the largest factor does not exceed
    ``config.cover_min_inflation``, when ``c`` is 0, or when a point hits a body (no information
    there to compare).  ``(None, factor)`` when the widening would exceed
    ``config.cover_max_inflation`` (``factor`` a lower bound of it, inf when a point's information
    is singular along a direction): the caller refuses the fit rather than accept an unbounded
    covariance.  When that first covering widened (a factor above ``config.cover_min_inflation``),
    a second pass from its ``W`` covers the points ``mean +- config.cover_extend_sigma L e_i``
    as well (kept only within the cap; the first covering stands otherwise)."""
    c = config.cover_sigma
    if c <= 0.0:
        return cov, 1.0
    L = np.linalg.cholesky(cov)
    cap = config.cover_max_inflation
    W, past = _cover_pass(np.eye(6), L, mean, c, t_s, history, sensor, hr, cap)
    if past is not None:
        return None, past
    if W is None:
        return cov, 1.0
    inflation = float(np.linalg.eigvalsh(W)[-1])
    if not inflation <= cap:
        return None, inflation
    if not inflation > config.cover_min_inflation:
        return cov, 1.0
    if config.cover_extend_sigma > c:
        # the information is not constant within c sigma (the covering fired): cover it out to
        # cover_extend_sigma too, where a draw of the posterior lies along a direction 95 % of the time
        W2, past = _cover_pass(W, L, mean, config.cover_extend_sigma, t_s, history, sensor, hr, cap)
        inflation2 = float(np.linalg.eigvalsh(W2)[-1]) if W2 is not None and past is None else np.inf
        if inflation2 <= cap:   # else the c-sigma covering stands
            W, inflation = W2, inflation2
    out = L @ W @ L.T
    return 0.5 * (out + out.T), inflation


def _cover_pass(W: np.ndarray, L: np.ndarray, mean: np.ndarray, c: float, t_s: float, history, sensor: AnglesModel,
                hr: dict, cap: float) -> tuple[np.ndarray | None, float | None]:
    """One covering pass of :func:`cover_information`: ``(W', None)`` with ``W`` (6, 6, in the
    coordinates whitened by ``L``) widened in turn to cover the inverse information at each of
    ``mean +- c L e_i``; ``(None, None)`` when a point hits a body; ``(None, factor)`` as soon as
    one step's factor passes ``cap`` (a lower bound of the whole widening; inf where a point has
    no information along a direction)."""
    pts = mean[None, :] + c * np.concatenate([L.T, -L.T])          # (12, 6): rows are +- c L e_i
    _, J, ok = history_residuals(pts, t_s, history, sensor, **hr)
    if not ok.all():
        return None, None
    for Jp in J:   # 12 points, sequential covering (each step only widens W)
        K = np.linalg.cholesky(W)
        mu, U = np.linalg.eigh(K.T @ (L.T @ (Jp.T @ Jp) @ L) @ K)
        with np.errstate(divide="ignore"):
            grow = np.maximum(1.0, 1.0 / np.clip(mu, 0.0, None))     # inf where a direction has no information
        # W >= I throughout, so its largest eigenvalue after this step is >= max(grow): past the cap already
        if not grow.max() <= cap:
            return None, float(grow.max())
        W = (K @ U) @ np.diag(grow) @ (K @ U).T
        W = 0.5 * (W + W.T)
    return W, None


def box_prior(box, t_s: float) -> HistoryPrior:
    """The uniform prior box (``lo``, ``hi`` (6,) ECI km, km/s) at epoch ``t_s`` (s) as a Gaussian
    pseudo-prior of its mean and covariance ``diag(width^2 / 12)`` (the information the CRLB of
    :mod:`hpgm_ros.analysis.crlb` gives it)."""
    lo, hi = np.asarray(box.lo, dtype=float), np.asarray(box.hi, dtype=float)
    return HistoryPrior(float(t_s), 0.5 * (lo + hi), np.diag(np.sqrt(12.0) / (hi - lo)), np.zeros(6), 0)


def _refused_floor(fit: HistoryFit, t_s: float, history, sensor: AnglesModel, config: RefineConfig,
                   hr: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """The batch posterior of the best (lowest chi2) start that passed the chi-square test, for a
    fit refused as not quadratic: ``(x*, cov)`` with ``cov`` the inverse of ``J^T J`` at ``x*``
    (``hr``'s prior rows included) widened by :func:`cover_information` (the plain inverse when
    the widening would pass its cap).  None when it is not a finite positive definite matrix."""
    cand = np.flatnonzero(fit.accepted & np.isfinite(fit.chi2))
    if cand.size == 0:
        return None
    i = int(cand[np.argmin(fit.chi2[cand])])
    x = fit.means[i]
    _, J, ok = history_residuals(x[None, :], t_s, history, sensor, **hr)
    if not ok[0]:
        return None
    try:
        cov = _scaled_inv((J[0].T @ J[0])[None])[0]
        if not (np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov)[0] > 0.0):
            return None
        covered, _ = cover_information(x, cov, t_s, history, sensor, config, hr)
    except np.linalg.LinAlgError:
        return None
    return x.copy(), (cov if covered is None else covered)


#: the smallest effective sample size of the importance weights with which :func:`particle_spread`
#: may refuse a fit (fewer: the filter's particles say too little about the batch posterior)
PARTICLE_CHECK_MIN_ESS = 50.0
#: the smallest effective sample size of the weights beyond the fit's ellipsoid with which the tail
#: check (:func:`particle_tail`) may refuse a fit: a tail one or two heavy particles carry is the
#: sampler's noise, not the likelihood's (NRHO seed 34: 1.05, a false tail; the real sky's seed 23: 63)
PARTICLE_TAIL_MIN_ESS = 10.0


def _batch_loglik(x: np.ndarray, t_s: float, history, sensor: AnglesModel, hr: dict,
                  box: HistoryPrior | None) -> np.ndarray:
    """The batch log-likelihood ``-chi2 / 2`` (n,) of the states ``x`` (n, 6) over ``history`` with
    ``hr``'s prior rows (:func:`history_residuals`); ``-inf`` where a state cannot be evaluated and,
    when ``hr`` has no prior, outside the prior ``box`` (a :func:`box_prior` pseudo-prior whose rows
    decide inside / outside and do not enter the chi2)."""
    use_box = hr.get("prior") is None and box is not None
    r, _, ok = history_residuals(x, t_s, history, sensor, jacobian=False, **({**hr, "prior": box} if use_box else hr))
    if use_box:
        assert box is not None
        # the box's rows are -sqrt(12) (x(t_1) - centre) / width: inside where each is within sqrt(3)
        ok &= np.all(np.abs(r[:, -box.rows:]) <= np.sqrt(3.0) * (1.0 + 1e-12), axis=1)
        r = r[:, :-box.rows]
    with np.errstate(invalid="ignore", over="ignore"):
        return np.where(ok, -0.5 * np.einsum("si,si->s", r, r), -np.inf)


def _batch_weights(mean: np.ndarray, cov: np.ndarray, particles: np.ndarray, proposal, t_s: float, history,
                   sensor: AnglesModel, hr: dict, box: HistoryPrior | None, max_particles: int):
    """The particles of :func:`particle_spread` whitened by ``N(mean, cov)`` and their two sets of
    log importance weights: ``(y (n, 6), lw (n,), lc (n,))`` with ``lw`` the batch likelihood over
    the proposal and ``lc`` the control (the fit's Gaussian over the proposal), over the particles
    with a finite ``lw``; None when there are none or ``cov`` is not positive definite."""
    x = np.asarray(particles, dtype=float)
    x = x[::-(-x.shape[0] // max(1, int(max_particles)))]
    with np.errstate(invalid="ignore", over="ignore"):
        lw = _batch_loglik(x, t_s, history, sensor, hr, box) - proposal.logpdf(x)
    fin = np.isfinite(lw)
    if not fin.any():
        return None
    sd = np.sqrt(np.diag(cov))
    try:
        Li = np.linalg.inv(np.linalg.cholesky(cov / np.outer(sd, sd)))
    except np.linalg.LinAlgError:   # not a covariance: no verdict (the fit stands or falls on its own tests)
        return None
    d = x[fin] - mean
    y = (d / sd) @ Li.T                       # whitened by the fit's Gaussian
    with np.errstate(invalid="ignore", over="ignore"):
        lq = proposal.logpdf(x[fin])
    # the same particles and proposal with the fit's own Gaussian as the target: the control
    return y, lw[fin], -0.5 * np.einsum("si,si->s", y, y) - lq


def floor_resample_pool(mixture, particles: np.ndarray, floor_mean: np.ndarray, floor_cov: np.ndarray, t_s: float,
                        history, sensor: AnglesModel, hr: dict, box: HistoryPrior | None, n_draws: int,
                        rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """The batch posterior of ``history`` as a weighted sample: ``(pool (N + M, 6), weights (N + M,),
    ess)`` (ECI km, km/s at ``t_s``; weights summing to 1, ``ess = 1 / sum w^2``).

    The pool is the filter's ``particles`` (N, draws of ``mixture``) and ``M = n_draws`` draws of a
    refused fit's floor ``N(floor_mean, floor_cov)`` from ``rng``; as one sample it is a draw of the
    defensive mixture ``q = (N p + M g) / (N + M)`` (``p`` the mixture's density, ``g`` the floor's;
    T. Hesterberg, "Weighted average importance sampling and defensive mixture distributions",
    Technometrics 37(2), 1995), weighted by ``exp(-chi2(x) / 2) / q(x)``: ``chi2`` over ``history``
    with ``hr``'s prior rows (:func:`history_residuals`), zero outside the prior ``box`` (a
    :func:`box_prior` pseudo-prior, when ``hr`` has no prior) as in :func:`particle_spread`.  The
    floor's draws reach the mass the drifted particles do not; the particles keep whatever the
    floor's Gaussian misses.  Raises ``LinAlgError`` when ``floor_cov`` is not positive definite;
    ``ess`` 0 (weights all zero) when no state of the pool has a finite weight."""
    x0 = np.asarray(particles, dtype=float)
    n, m_draws = x0.shape[0], int(n_draws)
    mu = np.asarray(floor_mean, dtype=float)
    sd = np.sqrt(np.diag(floor_cov))
    L = np.linalg.cholesky(floor_cov / np.outer(sd, sd))
    pool = np.vstack([x0, mu + (rng.standard_normal((m_draws, mu.shape[0])) @ L.T) * sd])
    y = solve_triangular(L, ((pool - mu) / sd).T, lower=True).T
    lg = (-0.5 * np.einsum("si,si->s", y, y) - np.sum(np.log(np.diag(L))) - np.sum(np.log(sd))
          - 0.5 * mu.shape[0] * np.log(2.0 * np.pi))
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        lq = np.logaddexp(np.log(n / (n + m_draws)) + mixture.logpdf(pool), np.log(m_draws / (n + m_draws)) + lg)
    with np.errstate(invalid="ignore", over="ignore"):
        lw = _batch_loglik(pool, t_s, history, sensor, hr, box) - lq
    fin = np.isfinite(lw)
    if not fin.any():
        return pool, np.zeros(pool.shape[0]), 0.0
    w = np.zeros(pool.shape[0])
    w[fin] = _normalised(lw[fin])
    return pool, w, float(1.0 / np.sum(w * w))


def _normalised(lwi: np.ndarray) -> np.ndarray:
    wi = np.exp(lwi - lwi.max())
    wi /= wi.sum()
    return wi


def _largest_moment(y: np.ndarray, lwi: np.ndarray) -> tuple[float, float]:
    wi = _normalised(lwi)
    return float(np.linalg.eigvalsh(y.T @ (y * wi[:, None]))[-1]), float(1.0 / np.sum(wi * wi))


def particle_spread(mean: np.ndarray, cov: np.ndarray, particles: np.ndarray, proposal, t_s: float, history,
                    sensor: AnglesModel, hr: dict, box: HistoryPrior | None = None,
                    max_particles: int = 2000) -> tuple[float, float, float]:
    """``(factor, ess, control)``: how far the batch posterior, importance-sampled on the filter's own
    particles, spreads beyond a fitted Gaussian ``N(mean, cov)`` (ECI km, km/s at ``t_s``).

    The particles (N, 6) are draws of the filter's posterior, whose density ``proposal.logpdf``
    is the proposal ``q``; weighted by ``w ~ exp(-chi2(x) / 2) / q(x)`` (``chi2`` over ``history``
    with ``hr``'s prior rows, :func:`history_residuals`; zero outside the prior ``box``, a
    :func:`box_prior` pseudo-prior, when there is no history prior) they are a sample of the batch
    posterior, likelihood times prior box, that does not assume it is Gaussian.  ``factor`` is the
    largest generalised eigenvalue of their second moment about ``mean``, ``sum w (x - mean) (x -
    mean)^T``, against ``cov``: ~1 when the fit is the batch posterior, >> 1 along a direction
    where the likelihood's mass lies beyond the fit's sigmas (a curved chi2 valley the sigma
    points do not see).  ``ess = 1 / sum w^2``.  ``control`` is the same factor with the fit's own
    Gaussian as the target (same particles, same ``q``): 1 when ``q`` is the particles' density,
    above 1 by as much as the mixture fitted to a non-Gaussian cloud (and the sampling noise of a
    small effective sample) can make the factor itself; the caller compares ``factor`` with its
    bound times ``max(1, control)``.  The weights assume the particles' density is ``q`` (the
    mixture fitted to them): a curved arm of the cloud is over-weighted (toward refusing), mass
    the particles do not reach is invisible (toward accepting).  At most ``max_particles``
    particles are used, a fixed stride of them (no random draw).  ``(nan, 0, nan)`` when no
    particle has a finite weight or ``cov`` is not positive definite.
    """
    b = _batch_weights(mean, cov, particles, proposal, t_s, history, sensor, hr, box, max_particles)
    if b is None:
        return float("nan"), 0.0, float("nan")
    y, lw, lc = b
    factor, ess = _largest_moment(y, lw)
    control, _ = _largest_moment(y, lc)
    return factor, ess, control


def particle_tail(mean: np.ndarray, cov: np.ndarray, particles: np.ndarray, proposal, t_s: float, history,
                  sensor: AnglesModel, hr: dict, box: HistoryPrior | None = None, max_particles: int = 2000,
                  level: float = 0.999) -> tuple[float, float, float, float]:
    """``(tail, ess, control, tail_ess)``: the mass of the batch posterior, importance-sampled on the
    filter's own particles as in :func:`particle_spread` (same arguments), beyond the ``level``
    ellipsoid of the fitted Gaussian ``N(mean, cov)`` (squared Mahalanobis distance above the
    chi-square(6) quantile of ``level``).  A Gaussian posterior puts ``1 - level`` there; a chi2
    valley that curves away from the fit beyond its sigma points puts more, even where the second
    moment matches the fit (measured on the real-sky RA/Dec NRHO after four observations: 1.7 %
    beyond the 0.999 ellipsoid, the truth among it; docs/RESULTS.md "Few observations: the tail
    check").  ``control``: the same mass with the fit's own Gaussian as the target (``1 - level``
    up to the mismatch between ``proposal`` and the particles' density and the sampling noise).
    ``tail_ess``: the effective sample size of the weights beyond the ellipsoid, ``(sum w)^2 / sum
    w^2`` over them (about 1 when one particle of large weight carries the whole tail: measured on
    the paper's NRHO seed 34 after 8 observations, a 3.6 % tail of one particle where the batch
    posterior sampled by 100,000 draws of a wide proposal was the fit's Gaussian).
    ``(nan, 0, nan, 0)`` as :func:`particle_spread`."""
    b = _batch_weights(mean, cov, particles, proposal, t_s, history, sensor, hr, box, max_particles)
    if b is None:
        return float("nan"), 0.0, float("nan"), 0.0
    y, lw, lc = b
    return _tail_masses(y, lw, lc, level)


def particle_modes(mean: np.ndarray, cov: np.ndarray, fit_means: np.ndarray, fit_covs: np.ndarray,
                   fit_chi2: np.ndarray, particles: np.ndarray, t_s: float, history, sensor: AnglesModel,
                   config: RefineConfig, hr: dict, box: HistoryPrior | None = None) -> tuple[float, int, float]:
    """``(mass, n_modes, best_chi2)``: the batch likelihood's minima beyond an accepted fit, found
    from the filter's own ``particles`` (N, 6, ECI km, km/s at ``t_s``) and weighed by Laplace.

    The ``config.tail_mode_starts`` particles of lowest batch chi2 over ``history`` (``hr``: as
    :func:`history_residuals`, with the fit's ``prior``), among at most ``config.particle_check``
    of them (a fixed stride, as :func:`particle_spread`: no random draw), start a
    Levenberg-Marquardt fit of ``config.max_iterations_undecided`` iterations.  A minimum counts
    where it converged and passed the residual test, lies beyond the ``config.tail_check_level``
    ellipsoid of the reported fit ``N(mean, cov)`` and farther than ``merge_d2`` from each of the
    fit's solutions (``fit_means`` (K, 6), their ``A^-1`` ``fit_covs`` (K, 6, 6), ``fit_chi2``
    (K,)), and, with no prior, inside the prior ``box`` (:func:`box_prior`: the batch posterior is
    the likelihood times the box); coincident minima are one.  ``mass``: their Laplace evidence
    ``exp(-chi2 / 2) sqrt(det A^-1)`` over that of all (the fit's solutions and them), the share of
    the batch posterior a Gaussian at the fit leaves out (0 with none; ``best_chi2`` NaN then).
    Over few observations the chi2 test cannot tell two such minima apart (measured: the real-sky
    az/el NRHO after four observations, the fit at chi2 2.97 and another at 10.8 holding half the
    Laplace mass, the truth beside it; docs/RESULTS.md "The tail check's mode search")."""
    x = np.asarray(particles, dtype=float)
    x = x[::-(-x.shape[0] // max(1, int(config.particle_check)))]   # the particle check's stride
    r, _, ok = history_residuals(x, t_s, history, sensor, jacobian=False, **hr)
    with np.errstate(invalid="ignore", over="ignore"):
        chi = np.where(ok, np.einsum("si,si->s", r, r), np.inf)
    idx = np.argsort(chi, kind="stable")[:max(0, int(config.tail_mode_starts))]
    idx = idx[np.isfinite(chi[idx])]
    if idx.size == 0:
        return 0.0, 0, float("nan")
    sub = fit_history(x[idx], t_s, history, sensor, replace(config, max_iterations=config.max_iterations_undecided),
                      **hr)
    q = float(chi2_dist.ppf(config.tail_check_level, 6))
    cand: list[int] = [int(i) for i in np.flatnonzero(sub.converged & sub.accepted & np.isfinite(sub.chi2))
                       if _d2(sub.means[i] - mean, cov) > q
                       and all(_d2(sub.means[i] - fm, fc) > config.merge_d2
                               for fm, fc in zip(fit_means, fit_covs, strict=True))]
    if cand and box is not None and hr.get("prior") is None:
        rb, _, okb = history_residuals(sub.means[cand], t_s, history, sensor, jacobian=False, **{**hr, "prior": box})
        # the box's rows are -sqrt(12) (x(t_1) - centre) / width: inside where each is within sqrt(3)
        inside = okb & np.all(np.abs(rb[:, -box.rows:]) <= np.sqrt(3.0) * (1.0 + 1e-12), axis=1)
        cand = [i for i, keep in zip(cand, inside, strict=True) if keep]
    others: list[int] = []
    for i in sorted(cand, key=lambda i: sub.chi2[i]):
        if all(_d2(sub.means[i] - sub.means[j], sub.covs[j]) > config.merge_d2 for j in others):
            others.append(i)
    if not others:
        return 0.0, 0, float("nan")
    o = np.array(others)
    logw = np.concatenate([-0.5 * np.asarray(fit_chi2, dtype=float) + 0.5 * np.linalg.slogdet(fit_covs)[1],
                           -0.5 * sub.chi2[o] + 0.5 * np.linalg.slogdet(sub.covs[o])[1]])
    w = np.exp(logw - logw.max())
    return float(w[len(fit_chi2):].sum() / w.sum()), int(o.size), float(sub.chi2[o].min())


def _tail_masses(y: np.ndarray, lw: np.ndarray, lc: np.ndarray, level: float) -> tuple[float, float, float, float]:
    out = np.einsum("si,si->s", y, y) > chi2_dist.ppf(level, 6)
    w, wc = _normalised(lw), _normalised(lc)
    wt = w[out]
    mass = float(wt.sum())
    tail_ess = mass * mass / float(np.sum(wt * wt)) if mass > 0.0 else 0.0
    return mass, float(1.0 / np.sum(w * w)), float(wc[out].sum()), tail_ess


def spread_to_cover(P: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, float]:
    """``(S, factor)``: the smallest added covariance ``Q = S S^T`` (positive semi-definite) with
    ``P + Q >= F`` (covariances (6, 6), ECI km, km/s): in the coordinates whitened by ``P``
    (``P = L L^T``, both first scaled by ``sqrt(diag(P))``) the eigen-directions of ``L^-1 F L^-T``
    with eigenvalue ``g > 1`` get ``g - 1``, the others nothing, so ``P + Q = L U diag(max(1, g))
    U^T L^T``.  ``factor`` is the largest ``g`` (the variance factor along the widened direction;
    <= 1: ``F`` already covered, ``S`` zero)."""
    d = np.sqrt(np.diag(P))
    Ps, Fs = P / np.outer(d, d), F / np.outer(d, d)
    L = np.linalg.cholesky(0.5 * (Ps + Ps.T))
    Li = np.linalg.inv(L)
    g, U = np.linalg.eigh(Li @ (0.5 * (Fs + Fs.T)) @ Li.T)
    Ss = L @ U @ np.diag(np.sqrt(np.maximum(g, 1.0) - 1.0))
    return d[:, None] * Ss, float(g[-1])


def _fallback_starts(bad: np.ndarray, fit: HistoryFit, t_s: float, history, sensor: AnglesModel,
                     config: RefineConfig, hr: dict, particles, labels, covs) -> dict[int, np.ndarray]:
    """For the starts ``bad`` (component indices) whose mean hits a body: the lowest-chi2 feasible
    particle among the component's ``config.fallback_starts`` nearest its mean (Mahalanobis in the
    component covariance).  Returns {component: start (6,)}; components with none feasible are absent."""
    if particles is None or labels is None or covs is None or config.fallback_starts == 0 or bad.size == 0:
        return {}
    cands: list[np.ndarray] = []
    owner_parts: list[np.ndarray] = []
    for i in bad:   # a handful of components; each selection is one vectorised expression over its particles
        sel = np.flatnonzero(labels == i)
        if sel.size == 0:
            continue
        d = particles[sel] - fit.means[i]   # a start lost on a body never moved: this is the component mean
        d2 = np.einsum("na,na->n", d, np.linalg.solve(covs[i], d.T).T)
        n = min(config.fallback_starts, sel.size)
        near = sel[np.argpartition(d2, n - 1)[:n]] if n < sel.size else sel
        cands.append(particles[near])
        owner_parts.append(np.full(near.size, i))
    if not cands:
        return {}
    cand, owner = np.concatenate(cands), np.concatenate(owner_parts)
    r, _, ok = history_residuals(cand, t_s, history, sensor, jacobian=False, **hr)
    chi2 = np.where(ok, np.einsum("si,si->s", r, r), np.inf)
    out = {}
    for i in np.unique(owner):
        m = owner == i
        j = int(np.argmin(np.where(m, chi2, np.inf)))
        if np.isfinite(chi2[j]):
            out[int(i)] = cand[j]
    return out


def _resolve_undecided(fit: HistoryFit, acc: np.ndarray, t_s: float, history, sensor: AnglesModel,
                       config: RefineConfig, hr: dict, particles, labels, covs) -> tuple[HistoryFit, np.ndarray]:
    """Iterate the undecided starts (not converged, or lost on a body: those restart from a
    fallback particle) on to ``max_iterations_undecided`` iterations in all; merge them back."""
    undecided = ~fit.converged
    lost = undecided & ~np.isfinite(fit.chi2)
    starts = {int(i): fit.means[i] for i in np.flatnonzero(undecided & ~lost)}
    starts.update(_fallback_starts(np.flatnonzero(lost), fit, t_s, history, sensor, config, hr,
                                   particles, labels, covs))
    if not starts:
        return fit, acc
    idx = np.array(sorted(starts))
    more = replace(config, max_iterations=config.max_iterations_undecided - config.max_iterations)
    sub = fit_history(np.array([starts[i] for i in idx]), t_s, history, sensor, more, **hr)
    sub_acc = _gaussian_fits(sub, t_s, history, sensor, config, hr)
    arrays = {name: getattr(fit, name).copy() for name in ("means", "covs", "chi2", "converged", "accepted")}
    for name in arrays:
        arrays[name][idx] = getattr(sub, name)
    acc = acc.copy()
    acc[idx] = sub_acc
    merged = replace(fit, **arrays, iterations=fit.iterations + sub.iterations)
    return merged, acc


def _d2(e: np.ndarray, P: np.ndarray) -> float:
    return float(e @ np.linalg.solve(P, e))


#: chi2 below which a fit of six angles for six unknowns (three observations) is at a root of the
#: angles equations (within 0.1 sigma of it: the fit stops once chi2 falls by less than 1e-3 per
#: iteration, and the change-of-variables draws start from it with Gauss-Newton); a converged fit
#: above it is a local minimum of chi2, not a solution
ROOT_CHI2 = 1e-2
#: Gauss-Newton iterations of each change-of-variables draw (:func:`root_posterior`); a draw not
#: solved to ``_ROOT_SOLVED`` in whitened residual by then is dropped
_ROOT_ITERATIONS = 15
_ROOT_SOLVED = 1e-6
#: the kept particles with the smallest chi2 that join the component means as root starts
_ROOT_PARTICLE_STARTS = 8
#: the exact posterior replaces the kept one only when at least this share of the draws was solved
#: (the unsolved draws are the large-|n| ones: dropping many would truncate the proposal's tails and
#: narrow the posterior, so nearly all must be solved; every firing measured on the L2 solved all)
_ROOT_MIN_SOLVED = 0.95
#: ... and the pool's importance weights keep an effective sample size of at least this share of them
_ROOT_MIN_SHARE = 0.5


@dataclass(frozen=True)
class RootPosterior:
    """:func:`root_posterior`: the data's root ``x*`` (None: no start reached one), its HPD level
    under the kept mixture (measured on the kept particles; NaN without a root), and, when that
    level exceeded ``RefineConfig.root_hpd`` and the draws were good, the weighted ``pool`` (P, 6)
    ECI states at ``t_s`` with normalised ``weights`` (P,) of the exact posterior.  ``solved`` is
    the share of the change-of-variables draws solved, ``ess`` the pool's effective sample size,
    ``reason`` why no pool was formed ("" when formed or not asked for).  ``roots`` (K, 6): the
    roots whose branches the draws came from (the first is ``root``), ``shares`` (K,) the share of
    the draws each got (None when no pool was attempted), ``branch_mass`` (K,) the pool's weight on
    each branch (its draws and the kept particles nearest its root)."""

    root: np.ndarray | None
    root_hpd: float
    pool: np.ndarray | None = None
    weights: np.ndarray | None = None
    solved: float = float("nan")
    ess: float = float("nan")
    reason: str = ""
    roots: np.ndarray | None = None
    shares: np.ndarray | None = None
    branch_mass: np.ndarray | None = None


def find_root(starts: np.ndarray, t_s: float, history, sensor: AnglesModel, config: RefineConfig, *,
              rtol: float, atol: float, dynamics=None, model_for=None) -> np.ndarray | None:
    """The root of the angles equations of exactly three observations (``history``; ECI km, km/s at
    ``t_s``): Levenberg-Marquardt from every start (S, 6) as :func:`fit_history`, for
    ``config.max_iterations_undecided`` iterations (over a long arc a start far along the line of
    sight needs more than ``max_iterations``: measured on the L2, 1 of 26 component means reached the
    root in 60), the converged state of lowest chi2 below :data:`ROOT_CHI2`; None when none
    reached one."""
    return _root_fit(starts, t_s, history, sensor, config, rtol=rtol, atol=atol, dynamics=dynamics,
                     model_for=model_for)[0]


def root_posterior(mixture, particles: np.ndarray, t_s: float, history, sensor: AnglesModel, config: RefineConfig,
                   box, rng: np.random.Generator, *, rtol: float, atol: float, dynamics=None,
                   model_for=None) -> RootPosterior:
    """The exact posterior of three observations under the uniform prior ``box`` (``lo``, ``hi`` at
    the first observation's epoch), when the filter's posterior (``mixture`` and its ``particles``
    (N, 6), ECI at ``t_s``) puts the data's own solution in its tail.

    Six angles determine the six states: the posterior ``p(x | z_1..3) ~ exp(-|r(x)|^2 / 2)
    1_box(x(t_1))`` (``r`` the whitened residuals, :func:`history_residuals`) has no prior shape left
    to approximate.  A recursive filter's 2-observation posterior is a thin curved sheet in the
    state space (four constraints on six states); its Gaussian components, fitted to the sheet's
    particles, are fat across it, and the third observation's PGM-II update cut that fat prior
    instead of the sheet: measured on the L2 (docs/RESULTS.md, "The L2's early PGM-II misses"), a
    posterior 60x wider than the exact one in position and offset from it by up to 38 of its
    sigmas, which the exact posterior's mass sat in the tail of.

    1. The root ``x*`` (:func:`find_root`) from the particles of smallest chi2, else from the
       component means.  Its HPD level under ``mixture`` is the share of ``particles`` of higher mixture
       density; at or below ``config.root_hpd`` nothing else is done (no draw from ``rng``).
    2. Change of variables: the map ``x -> r(x)`` is one-to-one near ``x*``, so ``x(n)`` solving
       ``r(x) = -n`` for ``n ~ N(0, I_6)`` (Gauss-Newton from ``x* + J^-1 n``) has density
       ``N(r(x); 0, I) |det J(x)|``, and ``1 / |det J|`` weights make it the exact posterior.
    3. Those draws and the kept particles form one pool, weighted by the exact posterior over the
       equal mixture of both proposals (the kept mixture's density for its particles: defensive
       importance sampling, so a region of the posterior the filter found and the root's branch
       misses keeps its mass, and no weight exceeds twice a draw's); outside the box: weight 0.

    With ``config.root_search_bins`` > 0 the roots are first searched along the range
    (:func:`find_roots`): three observations can have several, and the filter's particles of
    smallest chi2 may all lead to one far from the mass (measured on the L2: a root 78,000 km from
    the truth at level 1.0000 found, the one 1,900 km from it at level 0.22 not).  Each root ``x_k``
    inside the box gets a branch: its share of the draws is its mass in the linearised posterior,
    ``(2 pi)^3 / |det J(x_k)|`` (normalised), its draws start from ``x_k + J_k^-1 n``, and a
    pool member's change-of-variables density carries the share of its branch (a kept particle:
    the branch of the root nearest in ``|J_k (x - x_k)|``), so the weights stay those of the exact
    posterior across branches.

    No pool is formed (``reason`` says why) when fewer than ``_ROOT_MIN_SOLVED`` of the draws were
    solved or the pool's effective sample size is below ``_ROOT_MIN_SHARE`` of the particle count; ``rng`` is
    then restored to its state before the draws.
    """
    hr = dict(rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for)
    particles = np.asarray(particles, dtype=float)
    # r = -x(t_1): the states at the box's epoch, read through a prior row (no extra propagation)
    probe = HistoryPrior(float(history[0].t_s), np.zeros(6), np.eye(6), np.zeros(6), 0)
    r_p, _, ok_p = history_residuals(particles, t_s, history, sensor, jacobian=False, prior=probe, **hr)
    chi2_p = np.where(ok_p, np.einsum("si,si->s", r_p[:, :6], r_p[:, :6]), np.inf)
    best = np.argsort(chi2_p)[:_ROOT_PARTICLE_STARTS]
    # the particles closest to fitting all three observations first (a few starts, cheap); the means
    # only when none of them reaches a root
    root, others = _root_fit(particles[best], t_s, history, sensor, config, **hr)
    if root is None:
        root, others = _root_fit(mixture.means, t_s, history, sensor, config, **hr)
    if root is None:
        return RootPosterior(None, float("nan"))
    level = float(np.mean(mixture.logpdf(particles) > mixture.logpdf(root[None, :])[0]))
    if level <= config.root_hpd:
        return RootPosterior(root, level)
    roots = root[None, :]
    if config.root_search_bins > 0:   # the range the angles leave open: more roots along it
        roots = find_roots(np.concatenate([root[None, :], others]), particles, chi2_p, best, t_s, history, sensor,
                           config, **hr)
    # the generator is put back where it was when no pool is formed: a posterior that stands is the
    # run without this check, bit for bit
    rng_state = rng.bit_generator.state
    try:
        out = _root_pool(mixture, particles, roots, level, t_s, history, sensor, box, rng, probe, hr)
    except np.linalg.LinAlgError:
        rng.bit_generator.state = rng_state
        raise
    if out.pool is None:
        rng.bit_generator.state = rng_state
    return out


def _root_pool(mixture, particles: np.ndarray, roots: np.ndarray, level: float, t_s: float, history,
               sensor: AnglesModel, box, rng: np.random.Generator, probe: HistoryPrior, hr: dict) -> RootPosterior:
    """Steps 2-3 of :func:`root_posterior`: the change-of-variables draws and the weighted pool."""
    n = particles.shape[0]
    noise = rng.standard_normal((n, 6))
    roots, Jr, counts = _root_branches(roots, n, t_s, history, sensor, box, probe, hr)
    root = roots[0]
    shares = counts / n
    branch_log = None   # log share of each pool member's branch (one branch: none)
    member = np.zeros(2 * n, int)
    if roots.shape[0] == 1:
        _, J0, _ = history_residuals(root[None, :], t_s, history, sensor, **hr)
        try:
            x = root + np.linalg.solve(J0[0], noise.T).T
        except np.linalg.LinAlgError:
            return RootPosterior(root, level, reason="the root's Jacobian is singular")
    else:
        assert Jr is not None   # several branches: their Jacobians
        br = np.repeat(np.arange(roots.shape[0]), counts)
        try:
            x = roots[br] + np.linalg.solve(Jr[br], noise[..., None])[..., 0]
        except np.linalg.LinAlgError:
            return RootPosterior(root, level, reason="a root's Jacobian is singular")
        # a kept particle's branch: the root nearest in the whitened linearised residual
        e = np.einsum("kij,knj->kni", Jr, particles[None, :, :] - roots[:, None, :])
        near = np.argmin(np.einsum("kni,kni->kn", e, e), axis=0)
        member = np.concatenate([br, near])
        branch_log = np.log(shares)[member]
    active = np.ones(n, bool)
    for _ in range(_ROOT_ITERATIONS):   # Gauss-Newton, vectorised over the draws still unsolved
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        r, J, ok = history_residuals(x[idx], t_s, history, sensor, **hr)
        res = r + noise[idx]
        solved = ok & (np.sqrt(np.einsum("si,si->s", res, res)) < _ROOT_SOLVED)
        active[idx[~ok | solved]] = False
        move = ok & ~solved
        if not move.any():
            break
        good = np.linalg.slogdet(J[move])[0] != 0.0
        step = np.zeros((int(move.sum()), 6))
        step[good] = np.linalg.solve(J[move][good], res[move][good][..., None])[..., 0]
        x[idx[move]] += step
        active[idx[move][~good]] = False
    pool = np.concatenate([x, particles])
    r, J, ok = history_residuals(pool, t_s, history, sensor, prior=probe, **hr)
    rz, x1 = r[:, :6], -r[:, 6:]
    chi2 = np.einsum("si,si->s", rz, rz)
    res = rz[:n] + noise
    solved = ok[:n] & (np.sqrt(np.einsum("si,si->s", res, res)) < _ROOT_SOLVED)
    share = float(solved.mean())
    inside = ok & np.all((x1 >= np.asarray(box.lo)) & (x1 <= np.asarray(box.hi)), axis=1)
    logdet = np.full(pool.shape[0], -np.inf)
    fin = ok & np.all(np.isfinite(J.reshape(J.shape[0], -1)), axis=1)
    logdet[fin] = np.linalg.slogdet(J[fin, :6, :])[1]
    log_t = np.where(inside, -0.5 * chi2, -np.inf)
    log_qc = -0.5 * chi2 - 3.0 * np.log(2.0 * np.pi) + logdet
    if branch_log is not None:
        log_qc = log_qc + branch_log
    log_q = np.logaddexp(log_qc, mixture.logpdf(pool)) - np.log(2.0)
    keep = np.concatenate([solved, np.ones(n, bool)]) & np.isfinite(log_t) & np.isfinite(log_q)
    lw = np.where(keep, log_t - np.where(keep, log_q, 0.0), -np.inf)
    if share < _ROOT_MIN_SOLVED or not np.any(np.isfinite(lw)):
        return RootPosterior(root, level, solved=share, reason=f"only {share:.2f} of the root's draws solved",
                             roots=roots, shares=shares)
    w = np.exp(lw - lw.max())
    w /= w.sum()
    ess = float(1.0 / np.sum(w * w))
    if ess < _ROOT_MIN_SHARE * n:
        return RootPosterior(root, level, solved=share, ess=ess, reason=f"the root posterior's ESS is {ess:.0f}",
                             roots=roots, shares=shares)
    mass = np.bincount(member, weights=w, minlength=roots.shape[0])
    return RootPosterior(root, level, pool, w, share, ess, roots=roots, shares=shares, branch_mass=mass)


#: two root estimates closer than this in ``|J (x - x')|^2`` (whitened residual units; a root is
#: solved to chi2 < :data:`ROOT_CHI2`, so the same root's estimates differ by ~0.1) are one root
_ROOT_SAME_D2 = 1.0


def find_roots(first: np.ndarray, particles: np.ndarray, chi2: np.ndarray, tried: np.ndarray, t_s: float, history,
               sensor: AnglesModel, config: RefineConfig, *, rtol: float, atol: float, dynamics=None,
               model_for=None) -> np.ndarray:
    """Every distinct root of the three observations' angles equations that the filter's particles
    (N, 6; ECI km, km/s at ``t_s``) lead to along the range: ``first`` (roots already found, (6,) or
    (R0, 6), the first of them :func:`find_root`'s) and the roots Levenberg-Marquardt reaches from one more start per bin of
    geocentric distance (``config.root_search_bins`` equally populated bins of the particles not in
    ``tried``; in each the particle of smallest ``chi2``, the residual chi2 of the three
    observations (N,)).  The angles fix the lines of sight and leave the range to the dynamics, so
    several roots sit at different distances, and the particles of smallest chi2 may all lie near one
    of them.  Returns (R, 6), ``first``'s first row as row 0, then the others (``first``'s, then the
    search's by increasing chi2); estimates within ``|J (x - x')|^2 <`` :data:`_ROOT_SAME_D2` of a
    kept root are that root."""
    hr = dict(rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for)
    cand = np.array(first, dtype=float, ndmin=2)
    bins = int(config.root_search_bins)
    fin = np.isfinite(chi2)
    fin[np.asarray(tried, dtype=int)] = False
    idx = np.flatnonzero(fin)
    if bins >= 1 and idx.size:
        d = np.linalg.norm(particles[idx, :3], axis=1)
        edges = np.quantile(d, np.linspace(0.0, 1.0, bins + 1))
        b = np.clip(np.searchsorted(edges, d, side="right") - 1, 0, bins - 1)
        starts = [idx[b == k][np.argmin(chi2[idx[b == k]])] for k in range(bins) if np.any(b == k)]
        fit = fit_history(particles[np.asarray(starts)], t_s, history, sensor,
                          replace(config, max_iterations=config.max_iterations_undecided), **hr)
        ok = np.isfinite(fit.chi2) & (fit.chi2 < ROOT_CHI2)
        cand = np.concatenate([cand, fit.means[np.flatnonzero(ok)[np.argsort(fit.chi2[ok])]]])
    if cand.shape[0] == 1:
        return cand
    _, J, okJ = history_residuals(cand, t_s, history, sensor, **hr)
    keep = [0]
    for i in range(1, cand.shape[0]):
        if not okJ[i]:
            continue
        e = np.einsum("kij,kj->ki", J[keep], cand[i][None, :] - cand[keep])
        if np.all(np.einsum("ki,ki->k", e, e) >= _ROOT_SAME_D2):
            keep.append(i)
    return cand[keep]


def _root_fit(starts: np.ndarray, t_s: float, history, sensor: AnglesModel, config: RefineConfig, *, rtol: float,
              atol: float, dynamics=None, model_for=None) -> tuple[np.ndarray | None, np.ndarray]:
    """:func:`find_root`'s root (None: none reached) and the other starts' roots (R, 6), by chi2."""
    if 2 * len(history) != 6:
        raise ValueError(f"a root needs exactly three two-angle observations, got {len(history)}")
    fit = fit_history(starts, t_s, history, sensor, replace(config, max_iterations=config.max_iterations_undecided),
                      rtol=rtol, atol=atol, dynamics=dynamics, model_for=model_for)
    ok = np.isfinite(fit.chi2) & (fit.chi2 < ROOT_CHI2)
    if not ok.any():
        return None, np.empty((0, 6))
    i = np.flatnonzero(ok)[np.argsort(fit.chi2[ok], kind="stable")]
    return fit.means[i[0]].copy(), fit.means[i[1:]].copy()


def _root_branches(roots: np.ndarray, n: int, t_s: float, history, sensor: AnglesModel, box, probe: HistoryPrior,
                   hr: dict) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The branches of :func:`root_posterior`'s draws: the roots (K, 6) inside the box, their
    whitened Jacobians (K, 6, 6) (None for one root) and draw counts (K,) summing to ``n``,
    proportional to each root's linearised mass ``1 / |det J|`` (largest remainders; a root with no
    draw is dropped).  One root (or none inside the box): the first, all ``n`` draws."""
    if roots.shape[0] == 1:
        return roots, None, np.array([n])
    r, J, ok = history_residuals(roots, t_s, history, sensor, prior=probe, **hr)
    x1 = -r[:, 6:]
    with np.errstate(invalid="ignore"):
        sign, logdet_all = np.linalg.slogdet(np.where(np.isfinite(J[:, :6, :]), J[:, :6, :], 0.0))
    # a root whose Jacobian is singular (or not finite) has no linearised mass: treated as outside
    inside = (ok & np.all((x1 >= np.asarray(box.lo)) & (x1 <= np.asarray(box.hi)), axis=1)
              & (sign != 0) & np.isfinite(logdet_all))
    if not inside.any():
        return roots[:1], None, np.array([n])
    J6 = J[inside, :6, :]
    logdet = logdet_all[inside]
    mass = np.exp(-(logdet - logdet.min()))
    quota = n * mass / mass.sum()
    counts = np.floor(quota).astype(int)
    counts[np.argsort(counts - quota)[: n - int(counts.sum())]] += 1
    sel = counts > 0
    kept, J6, counts = roots[inside][sel], J6[sel], counts[sel]
    if kept.shape[0] == 1:
        return kept, None, np.array([n])
    return kept, J6, counts
