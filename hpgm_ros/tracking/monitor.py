"""Model-adequacy monitor: a windowed chi-square test of the normalised innovations of each update.

The statistic. At every update with a predicted mixture (PGM-I, UKF and EnKF stages) the filter
reports the innovation's squared Mahalanobis distance ``d2`` of the observation under the
propagated mixture *before* fusing it (:attr:`~hpgm_ros.filters.stages.StepInfo.gate_d2`:
``nu^T S^-1 nu`` with ``S = Pzz + R``, ``Pzz`` the spread of the propagated particles' predicted
angles, i.e. ``H P H^T`` without the linearisation; :mod:`hpgm_ros.filters.gating`).  Under a
correct model each ``d2`` is chi-square with 2 degrees of freedom and successive ones are
independent (the innovations of a consistent filter are a martingale-difference sequence), so
the sum over the last ``n <= W`` updates,

    ``statistic = sum_{j = k-n+1..k} d2_j  ~  chi2(2 n)``,

has the upper-tail probability ``p_value = chi2.sf(statistic, 2 n)``.  ``d2`` is the smallest
over the predicted components (the mixture gate's), so with several components it is at most
the d2 of the component that holds the truth: the test is conservative there (a lower false
alarm rate than nominal, measured in docs/RESULTS.md, "Model-adequacy monitor").

Verdicts (:data:`MONITOR_STATUSES`), with the defaults of :class:`MonitorConfig`:

* ``maneuver``: one innovation alone is improbable (``exp(-d2 / 2) < maneuver_p``, 1e-7: d2 > 32.2)
  after a window that was consistent: an abrupt change (an impulsive delta-v).  That is the
  generalized likelihood ratio (GLR) test of a burn since the previous update: with one
  observation the GLR maximised over an unknown delta-v is exactly d2 (two angles, three unknowns).
  Beside it, the GLR of a burn before each of the last ``m = 2..M`` updates (``glr_updates`` M, 3)
  from their innovations together (:func:`impulse_glr`: the free-motion signature of a delta-v,
  chi-square(rank) without a burn), Bonferroni-corrected over the ``M - 1`` candidates, is a
  ``maneuver`` too when its p-value is below ``maneuver_p`` and the ``window - 1`` updates before
  that candidate's burn were consistent: a burn too small for one innovation that grows into the
  next ones (the position offset of a delta-v grows as ``dv (t - t_burn)``).  Reported in every
  verdict (``maneuver_test``) with its delta-v estimate.
* ``model_mismatch``: the window's ``p_value < false_alarm`` (5e-4), or the smooth-drift test's
  ``trend_p_value < trend_false_alarm`` (5e-4, below), or one innovation with
  ``exp(-d2 / 2) < single_false_alarm`` (1e-3: d2 > 13.8) that is not a manoeuvre (the window
  before it already drifted, or it is not that large): the dynamics do not explain the data.
* ``ok`` otherwise (also at updates without a prediction: PGM-II, KF-PGM's buffer; there
  ``statistic``/``p_value`` are those of the window so far, 0 and 1 when it is empty).

The smooth-drift test (:func:`trend_test`).  A wrong force model leaves a smooth, systematic
signature in the innovations (the prediction of a trajectory that obeys other forces drifts
off the observations, and a filter that absorbs part of it at every update lags behind it: a
lasting bias with a slow trend), while an adequate model leaves white noise.  The chi-square sum
spreads such a signal over all ``2 n`` dof of its window; the drift test projects each angle's
whitened innovations ``S^-1/2 nu`` (:func:`whiten`) over the last ``trend_window`` (8) updates on
the polynomials of degree ``< trend_order`` (2: a bias and a linear trend) in time, and sums the
squares of the ``2 K`` coefficients: exactly chi-square(``2 K``) under the model, whatever the
epochs (the basis depends on them only), with almost all of a smooth signal's non-centrality.

Nominal false-alarm rate (Bonferroni): the three tests reject a consistent update with
probability at most ``false_alarm + trend_false_alarm + single_false_alarm`` = 2e-3 each (as
before the drift test: the window chi-square's 1e-3 is shared by the two windowed tests).

Reactions (``react``; the session applies them, :class:`~hpgm_ros.tracking.session.TrackingSession`):

* ``model_mismatch``: **state-noise compensation**.  A white-acceleration process noise of
  spectral density ``q`` (km^2/s^3) is added at every following prediction, as the equivalent
  perturbation at the start of the interval ``dt`` that, carried by free motion, gives the
  white-acceleration covariance at its end: ``Q0 = q [[dt^3/3 I, -dt^2/2 I], [-dt^2/2 I, dt I]]``
  (:func:`snc_start_covariance`; exact for the free-particle part of the dynamics).  Every
  component covariance gains ``Q0`` and every particle a draw of ``N(0, Q0)`` (the filter's
  generator).  ``q`` is sized from the evidence, adaptive noise estimation from the innovations
  (Mehra; Myers and Tapley): the smallest white-acceleration density whose added predicted
  variance explains the innovation's excess over its predicted ``S``.  The angular excess is
  ``dtheta = s sqrt(max(d2 - 2, 0))`` over both angles, ``s`` the innovation's own RMS sigma per
  axis (``sqrt`` of ``S = Pzz + R``, ``StepInfo.gate_sigma_rad``; d2 is measured in units of S, so
  the excess is: the measurement sigma alone understates it wherever the prediction is wider than
  the noise; d2 the larger of the last one and the window mean, :meth:`ModelMonitor.effective_d2`),
  times the range a position excess ``dr``, i.e. ``dr^2 / 2`` of missing predicted variance per
  axis; ``Q0`` adds ``q dt^3 / 3`` per axis over the interval ``dt``, so ``q = 3 dr^2 / (2 dt^3)``
  (:meth:`ModelMonitor.process_noise_for`; capped at ``max_q_km2_s3``).  The
  update that raised the alarm is run again from the previous posterior with that process noise.
  A later mismatch, predicted with the noise in force, adds its own excess on top (``q + dq``).
  **Withdrawal** (``withdraw_noise``): process noise kept after its evidence is gone costs the
  information of every later update (at a 60 s cadence ``Q0`` of a few km of position carries
  ~0.1 km/s of velocity per step: a correct-model dense pass ended 1,900x its bound after one
  false window alarm, docs/RESULTS.md).  Once the evidence has had its answer, an accepted
  full-history fit of the nominal model at the last update (the fit has no process noise, and it
  is accepted by its own chi-square test over the whole history, the alarm's observations
  included) or ``window`` consistent updates under the noise (:meth:`ModelMonitor.trial_due`),
  the next update is a *trial*: it is predicted at the nominal model.  When that verdict is
  ``ok`` and its full-history fit, where one was tried, is not refused, the noise is withdrawn
  (``q`` back to 0, the refinement no longer suspended; ``noise_withdrawn``, an action "process
  noise ... withdrawn") and the nominal update stands.  Otherwise the update is run again with
  the noise (a trial alarm is the whole need, measured without the noise: ``max(q, dq)``).  The full-history
  refinement (``hpgm-refine``) goes on over the whole history (its own chi-square test refuses a
  history the deterministic model cannot fit; where the alarm came from the filter rather than
  the dynamics it is what recovers, docs/RESULTS.md) unless the alarm is raised by the prediction
  of a *refined* posterior: then the deterministic fit of the whole history is what failed to
  predict, and its history is dropped while ``q > 0`` (``refinement_suspended``; always with
  ``suspend_refinement``).  Not after an *isolated* miss (:meth:`ModelMonitor.isolated`: the
  one-innovation test alone, the window and the drift test quiet; one update in
  ``1 / single_false_alarm`` of an adequate model raises it): there the fit over the whole
  history, the surprising observation included, goes on and its own chi-square test decides (a
  correct model's refit puts the estimate back on the bound at the next update).
  Where the innovation's sigma ``s`` exceeds ``inflate_above`` (3) measurement sigmas, the
  prediction's own spread dominates ``S``: a miss there says the filter's spread is too small (a
  non-Gaussian cloud early in a pass) more than that the dynamics are wrong, and lasting process
  noise sized from that wide miss would be carried, undiminished, into every later and narrower
  prediction.  There the reaction is a **wider mixture** instead: the previous posterior's
  component covariances are inflated once by ``d2 / 2`` (so the prediction's spread would explain
  the miss; particles moved away from their component means by the square root,
  :func:`inflate_state`, no draws), ``q`` is left as it is.
* ``maneuver``: **re-acquisition**.  The delta-v that explains the innovation is
  ``dv = 2 dr / dt`` (``dt`` since the previous update; a burn at an unknown, uniformly
  distributed time in the interval displaces the object by ``dv dt / 2`` on average; ``dr`` the
  larger of the d2-based miss above and the range times the angle between the observation and
  the prediction of the previous mean carried to its epoch: with a wide prediction, d2 alone
  understates the miss).  The
  *previous* posterior is widened by the covariance of such a burn, ``sigma_v = maneuver_sigma_factor
  dv`` per axis: for a burn time uniform in the interval the (position, velocity) change at its
  end has exactly the white-acceleration covariance with ``q = sigma_v^2 / dt``, so
  ``Q0(sigma_v^2 / dt, dt)`` is added (particles jittered likewise); its refinement history is
  dropped (the observations before the burn belong to another trajectory), and the update is
  run again from there; the new posterior replaces the first.  A manoeuvre needs ``window - 1``
  consistent updates since the last reaction (a run of consistent ones): otherwise a large
  innovation is a ``model_mismatch``.  A burn found by the GLR over ``m >= 2`` updates widens the
  previous posterior by the covariance of a delta-v of sigma ``maneuver_sigma_factor |dv_hat|``
  per axis at the candidate's burn epoch, carried freely to the posterior's epoch
  (:func:`burn_covariance`), history dropped likewise.
  **The refit after it** (``refit_after_maneuver``).  The full-history refinement counts every
  update since the prior box in its history or in the history's prior; a history dropped with
  nothing in its place would refuse every later fit.  ``posterior`` (default): the re-acquired
  estimate's moment-matched Gaussian at its epoch becomes the refinement's prior (square-root
  information ``R^T R = P^-1``, counting the updates it summarises), so each later fit, from the
  fourth post-burn observation, combines the pre-burn information widened by the burn with the
  post-burn observations; when no start of a fit passes its chi-square test with that prior (the
  estimate before the burn was already wrong, or the burn exceeded its widening) the prior gives
  way, from the next update, to ``observations``: a prior of no rows with the same count, the fit
  then over the post-burn observations alone.  ``off``: no prior (every later fit refused).  Not
  while the refinement is suspended under process noise (above): that suspension stands.  The
  verdicts report it (``reacquired_at``, ``refit_prior``); docs/RESULTS.md, "The refit after a
  re-acquisition".

Detectability (docs/RESULTS.md, "Model-adequacy monitor"): a delta-v ``dv`` across the line of
sight at range ``rho`` offsets the next observation, ``dt`` after the burn, by ``dv dt / rho``
rad; against an innovation sigma ``s`` per axis its d2 has the non-centrality ``(dv dt / (rho
s))^2``.  No test can flag a burn whose offset is below the noise at the first observation after
it; a delta-v along the line of sight is seen only through the dynamics, much later.

After any reaction every test restarts (the chi-square window, the drift test's window and the
GLR's look-back: no later verdict rests, even partly, on an innovation that was already reacted
to), so the following verdicts say whether the widened model explains the new observations.
Pure numpy/scipy.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from scipy.special import chdtrc

__all__ = ["MONITOR_STATUSES", "REFIT_AFTER_MANEUVER", "MonitorConfig", "MonitorVerdict", "ModelMonitor", "Innovation",
           "impulse_glr",
           "burn_covariance", "inflate_state", "snc_start_covariance", "velocity_covariance", "widen_state", "chi2_sf_even",
           "chi2_sf",
           "trend_test", "whiten"]

MONITOR_STATUSES = ("ok", "model_mismatch", "maneuver")
#: :attr:`MonitorConfig.refit_after_maneuver` values
REFIT_AFTER_MANEUVER = ("posterior", "observations", "off")
_ARCSEC_RAD = math.pi / (180.0 * 3600.0)
#: degrees of freedom of one angles innovation
DOF_PER_UPDATE = 2


@dataclass(frozen=True)
class MonitorConfig:
    """Settings of the :class:`ModelMonitor` (module docstring).

    ``window``: W, updates in the windowed test. ``false_alarm``: its per-update level.
    ``single_false_alarm``: level of the one-innovation test. ``maneuver_p``: one innovation this
    improbable after a consistent window is a manoeuvre. ``react``: apply the reactions (False:
    report only). ``maneuver_sigma_factor``: the re-acquisition's velocity sigma per axis in units
    of the delta-v that explains the innovation. ``max_q_km2_s3``: cap of the process noise.
    ``suspend_refinement``: drop the refinement history while the process noise is on.
    ``glr_updates``: M, the impulsive-manoeuvre GLR looks for a burn before each of the last M
    updates (1: the one-innovation test only). ``inflate_above``: a ``model_mismatch`` whose
    innovation sigma ``sqrt(S)`` exceeds this many measurement sigmas (the prediction's own spread
    dominates) inflates the previous posterior once instead of adding lasting process noise.
    ``withdraw_noise``: try the nominal (no process noise) model again once the evidence for the
    process noise is gone (after an accepted full-history fit, or a full window of consistent
    updates under it) and withdraw the noise when it predicts the observation (module docstring).
    ``withdraw_p``: the trial's own innovation must reach this p-value (a strict level: under a
    persisting mismatch a trial predicted from a posterior widened by the noise still passes the
    1e-3 alarm level); after a withdrawal that is followed by a new alarm within ``window`` updates
    (a relapse) the consistent updates a trial needs double, and the accepted-fit shortcut is off.
    ``trend_window``: updates in the smooth-drift test (0: off); ``trend_order``: its polynomials
    of degree ``< trend_order`` in time; ``trend_false_alarm``: its per-update level.
    ``refit_after_maneuver``: what the full-history refinement stands on after a re-acquisition
    (:data:`REFIT_AFTER_MANEUVER`; module docstring): ``posterior``, the re-acquired (burn-widened)
    estimate as its prior; ``observations``, the observations after the burn alone; ``off``, no
    prior (the refinement refuses every later fit: the behaviour before this setting).
    ``refit_prior_level``: with ``posterior``, every fit standing on the re-acquired estimate must
    also pass the chi-square test of that prior's own six rows at this level (its pooled test
    with the post-burn observations cannot see a prior it is dominated by); on failure the fit is
    refused and the refinement stands on the observations after the burn alone from the next
    update (0: no such test, the behaviour before this setting).
    """

    enabled: bool = True
    window: int = 4
    false_alarm: float = 5e-4
    single_false_alarm: float = 1e-3
    maneuver_p: float = 1e-7
    react: bool = True
    maneuver_sigma_factor: float = 2.0
    max_q_km2_s3: float = 1e-3
    suspend_refinement: bool = False
    glr_updates: int = 3
    inflate_above: float = 3.0
    withdraw_noise: bool = True
    withdraw_p: float = 0.05
    trend_window: int = 8
    trend_order: int = 2
    trend_false_alarm: float = 5e-4
    refit_after_maneuver: str = "posterior"
    refit_prior_level: float = 0.999

    def __post_init__(self) -> None:
        if self.refit_after_maneuver not in REFIT_AFTER_MANEUVER:
            raise ValueError(f"monitor refit_after_maneuver must be one of {REFIT_AFTER_MANEUVER}, "
                             f"got {self.refit_after_maneuver!r}")
        if not 0.0 <= self.refit_prior_level < 1.0:   # NaN refused too
            raise ValueError(f"monitor refit_prior_level must lie in [0, 1) (0: off), got {self.refit_prior_level}")
        if int(self.window) != self.window or self.window < 1:
            raise ValueError(f"monitor window must be an int >= 1, got {self.window}")
        for name in ("false_alarm", "single_false_alarm", "maneuver_p", "trend_false_alarm", "withdraw_p"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"monitor {name} must lie in (0, 1), got {v}")
        if int(self.trend_window) != self.trend_window or self.trend_window < 0:
            raise ValueError(f"monitor trend_window must be an int >= 0 (0: off), got {self.trend_window}")
        if int(self.trend_order) != self.trend_order or self.trend_order < 1:
            raise ValueError(f"monitor trend_order must be an int >= 1, got {self.trend_order}")
        if 0 < self.trend_window <= self.trend_order:
            raise ValueError(f"monitor trend_window ({self.trend_window}) must exceed trend_order "
                             f"({self.trend_order}), or be 0 (off): the drift test would never run")
        if int(self.glr_updates) != self.glr_updates or self.glr_updates < 1:
            raise ValueError(f"monitor glr_updates must be an int >= 1, got {self.glr_updates}")
        if not self.inflate_above >= 1.0:
            raise ValueError(f"monitor inflate_above must be >= 1, got {self.inflate_above}")
        if not self.maneuver_sigma_factor > 0.0 or not self.max_q_km2_s3 > 0.0:
            raise ValueError("maneuver_sigma_factor and max_q_km2_s3 must be > 0")


@dataclass(frozen=True)
class MonitorVerdict:
    """The monitor's verdict at one update.

    ``status``: one of :data:`MONITOR_STATUSES`; ``statistic``: the windowed sum of d2 over the
    last ``window_n`` updates (chi2(``dof``) under the model); ``p_value`` its upper tail;
    ``innovation_d2`` / ``innovation_p_value``: this update's own (None without a prediction);
    ``action``: what the session did about it ("" = nothing); ``q_km2_s3``: the process noise in
    force after this update (0 = the deterministic model).
    """

    status: str
    statistic: float
    p_value: float
    window_n: int
    innovation_d2: float | None = None
    innovation_p_value: float | None = None
    action: str = ""
    q_km2_s3: float = 0.0
    #: the innovation's RMS on-sky sigma per axis, rad (``sqrt(S)``; None: unknown)
    innovation_sigma_rad: float | None = None
    #: the impulsive-manoeuvre GLR (:func:`impulse_glr`) over the last ``glr_updates`` updates:
    #: its statistic, dof and Bonferroni p-value over the candidate burn intervals, and the
    #: delta-v estimate (km/s, inertial) and burn epoch (s) of the best candidate; None without it
    glr_statistic: float | None = None
    glr_dof: int | None = None
    glr_p_value: float | None = None
    glr_updates: int | None = None
    glr_dv_km_s: tuple | None = None
    glr_t_burn_s: float | None = None
    #: True when the verdict ``maneuver`` came from the GLR over several updates (the burn was
    #: before an earlier update), False when from this update's innovation alone
    glr_fired: bool = False
    #: this update's innovation whitened by its own covariance, ``S^-1/2 nu`` (2,) (dimensionless,
    #: the symmetric square root: its axes are the sensor's two angles); None without an innovation
    innovation_white: tuple | None = None
    #: the update's epoch (s; None without an innovation)
    innovation_t_s: float | None = None
    #: the smooth-drift test (:func:`trend_test`) over the last ``trend_n`` innovations: its
    #: statistic, dof (chi-square under the model), p-value and the fitted drift at this update
    #: (units of sqrt(S), per angle); None without it
    trend_statistic: float | None = None
    trend_dof: int | None = None
    trend_p_value: float | None = None
    trend_n: int | None = None
    trend_fitted: tuple | None = None
    #: this update was a trial of the nominal model (predicted without the process noise in force)
    nominal_trial: bool = False
    #: the process noise was withdrawn at this update (the nominal model predicted it)
    noise_withdrawn: bool = False
    #: the update whose re-acquisition the refinement's history prior stands on (the re-acquired
    #: estimate, or nothing but the observations after the burn: ``refit_after_maneuver``); None
    #: when the track has not been re-acquired (or ``refit_after_maneuver`` is ``off``)
    reacquired_at: int | None = None
    #: what this update's refinement stood on since that re-acquisition: ``posterior`` (the
    #: re-acquired estimate as its prior) or ``observations`` (the post-burn observations alone); None: none
    refit_prior: str | None = None

    @property
    def dof(self) -> int:
        return DOF_PER_UPDATE * self.window_n

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def as_json(self) -> dict:
        """``status, statistic, p_value`` (the contract) plus ``window_n, dof, innovation_d2,
        innovation_p_value, innovation_sigma_arcsec, action, q_km2_s3`` and ``maneuver_test``
        (the impulsive-manoeuvre GLR: ``statistic, dof, p_value, updates, dv_mps, t_burn_s``;
        None without it), ``innovation_white`` (this update's ``S^-1/2 nu``, 2), ``trend_test``
        (the smooth-drift test: ``statistic, dof, p_value, window_n, fitted``; None without it),
        ``nominal_trial`` (the update was predicted without the process noise in force, a trial of
        the nominal model), ``process_noise_withdrawn`` (it passed: the noise is off from here) and
        ``reacquired_at_update`` (the re-acquisition the refinement's prior stands on, null: none)
        with ``refit_prior`` (``posterior`` | ``observations``: what it stands on, null: none);
        None where a number is not finite."""
        def num(v):
            return None if v is None or not math.isfinite(float(v)) else float(v)

        glr = None
        if self.glr_statistic is not None:
            glr = {"statistic": num(self.glr_statistic), "dof": self.glr_dof, "p_value": num(self.glr_p_value),
                   "updates": self.glr_updates, "fired": bool(self.glr_fired), "t_burn_s": num(self.glr_t_burn_s),
                   "dv_mps": None if self.glr_dv_km_s is None else [num(1e3 * v) for v in self.glr_dv_km_s]}
        sig = None if self.innovation_sigma_rad is None else num(self.innovation_sigma_rad / _ARCSEC_RAD)
        trend = None
        if self.trend_statistic is not None:
            trend = {"statistic": num(self.trend_statistic), "dof": self.trend_dof, "p_value": num(self.trend_p_value),
                     "window_n": self.trend_n,
                     "fitted": None if self.trend_fitted is None else [num(v) for v in self.trend_fitted]}
        return {"status": self.status, "statistic": num(self.statistic), "p_value": num(self.p_value),
                "window_n": int(self.window_n), "dof": int(self.dof), "innovation_d2": num(self.innovation_d2),
                "innovation_p_value": num(self.innovation_p_value), "innovation_sigma_arcsec": sig,
                "action": self.action, "q_km2_s3": float(self.q_km2_s3), "maneuver_test": glr,
                "innovation_white": None if self.innovation_white is None else [num(v) for v in self.innovation_white],
                "trend_test": trend, "nominal_trial": bool(self.nominal_trial),
                "process_noise_withdrawn": bool(self.noise_withdrawn),
                "reacquired_at_update": self.reacquired_at, "refit_prior": self.refit_prior}


def chi2_sf(x: float, dof: float) -> float:
    """``scipy.stats.chi2.sf(x, dof)`` without the distribution object's per-call argument handling
    (its ``_sf`` is this ufunc, and 1 below the support: the same number, bit for bit,
    test_catalog_scale), ~50x cheaper a call."""
    return 1.0 if x < 0.0 else float(chdtrc(dof, x))


def chi2_sf_even(x: float, dof: int) -> float:
    """Upper tail of chi-square with an even ``dof = 2 n``: ``exp(-x/2) sum_{k<n} (x/2)^k / k!``
    (exact; scipy's ``chi2.sf`` agrees, test_monitor), 1 for ``x <= 0``, 0 for ``x = inf``."""
    if not x > 0.0:
        return 1.0
    if not math.isfinite(x):
        return 0.0
    n, h = dof // 2, 0.5 * x
    if h > 700.0:  # exp underflows; the tail is below 1e-300 anyway for the windows used here
        return chi2_sf(x, dof)
    term, total = 1.0, 1.0
    for k in range(1, n):
        term *= h / k
        total += term
    return min(1.0, math.exp(-h) * total)


@dataclass(frozen=True)
class Innovation:
    """One update's innovation for the impulsive-manoeuvre test: the update at ``t_s`` (s) after
    one at ``t_prev_s``; ``nu`` (2,) the wrapped ``z - z_hat`` (rad), ``S`` (2, 2) its covariance
    ``Pzz + R`` (rad^2), ``H`` (2, 6) d(angles)/d(state) at the estimate (rad/km, rad/(km/s))."""

    t_prev_s: float
    t_s: float
    nu: tuple
    S: tuple
    H: tuple

    def as_list(self) -> list:
        return [self.t_prev_s, self.t_s, list(self.nu), [list(r) for r in self.S], [list(r) for r in self.H]]

    @classmethod
    def from_list(cls, v) -> "Innovation":
        return cls(float(v[0]), float(v[1]), tuple(float(x) for x in v[2]),
                   tuple(tuple(float(x) for x in r) for r in v[3]), tuple(tuple(float(x) for x in r) for r in v[4]))


def whiten(innovation: Innovation) -> np.ndarray:
    """``S^-1/2 nu`` (2,): the innovation in units of its own covariance (the symmetric square root,
    so each component stays attached to one of the sensor's angles); N(0, I) under a correct model."""
    S = np.asarray(innovation.S, dtype=float)
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    return V @ ((V.T @ np.asarray(innovation.nu, dtype=float)) / np.sqrt(np.clip(w, 1e-300, None)))


def trend_test(t_s, white, order: int) -> tuple[float, int, np.ndarray]:
    """Projection of whitened innovations on low-order polynomials of time: the smooth-drift test.

    ``t_s`` (n,) the updates' epochs (s), ``white`` (n, 2) their whitened innovations
    (:func:`whiten`), ``order`` K: the polynomials of degree ``< K`` in time over the window (1: a
    bias, 2: + a linear trend, 3: + a quadratic).  ``B`` (n, r) an orthonormal basis of those
    columns (the left singular vectors of the Vandermonde matrix of the window's times, scaled to
    [-1, 1]; ``r = min(K, rank)``), the statistic is ``sum_axes |B^T y_axis|^2``.  Under a correct
    model the ``y`` are independent N(0, I2) (a consistent filter's innovations are a
    martingale-difference sequence, whitened by their own conditional covariance), and ``B``
    depends on the epochs only, so the statistic is exactly chi-square with ``2 r`` dof.  A force
    model that is wrong adds a smooth, systematic signal ``m(t)``; its non-centrality ``|P_B m|^2``
    is almost all of ``|m|^2`` when ``m`` is smooth, but is spread over ``2 K`` dof instead of
    the window chi-square's ``2 n``: the same signal, far more power.  Returns ``(statistic, dof,
    fitted)``, ``fitted`` (2,) the smooth part ``B B^T y`` at the last epoch (units of sqrt(S)).
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    Y = np.asarray(white, dtype=float).reshape(t.size, 2)
    if t.size == 0:
        return 0.0, 0, np.zeros(2)
    x = t - t.mean()
    half = 0.5 * float(np.ptp(x))
    x = x / half if half > 0.0 else np.zeros_like(x)
    V = np.vander(x, max(int(order), 1), increasing=True)
    U, sv, _ = np.linalg.svd(V, full_matrices=False)
    r = int(np.count_nonzero(sv > sv[0] * 1e-8))
    B = U[:, :r]
    C = B.T @ Y
    return float(np.sum(C * C)), 2 * r, B[-1] @ C


def _glr_terms(inn: Innovation) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`impulse_glr` needs of one innovation whatever the burn time: ``L`` (2, 2) with
    ``S = L L^T``, ``H`` (2, 6) and the whitened ``y = L^-1 nu`` (2,)."""
    S = np.asarray(inn.S, dtype=float)
    L = np.linalg.cholesky(0.5 * (S + S.T))
    return L, np.asarray(inn.H, dtype=float), np.linalg.solve(L, np.asarray(inn.nu, dtype=float))


def impulse_glr(innovations, t_burn_s: float, terms=None) -> tuple[float, int, np.ndarray]:
    """Generalized likelihood ratio of an impulsive delta-v at ``t_burn_s`` in ``innovations``
    (:class:`Innovation`, the updates after the burn, oldest first).

    Model: ``nu_i = H_i Phi_i dv + e_i``, ``e_i ~ N(0, S_i)`` independent, ``Phi_i = [(t_i - t_b) I;
    I]`` (6, 3) the free-motion effect at ``t_i`` of a velocity change at ``t_b``.  With the
    whitened ``y_i = L_i^-1 nu_i`` and ``G_i = L_i^-1 H_i Phi_i`` (``S_i = L_i L_i^T``) stacked,
    the GLR (twice the log-likelihood ratio maximised over ``dv``) is the squared norm of the
    projection of ``y`` onto the columns of ``G``: under no manoeuvre it is chi-square with
    ``rank G`` dof (2 for one update, where it equals that update's d2; 3 from two on) for *any*
    signature ``G`` fixed before the noise, so the free-motion approximation costs power, not the
    false-alarm rate.  The filter absorbs part of the burn's effect at every update it fuses, so
    the later innovations carry less of it than ``G`` says (power again).  Returns ``(statistic,
    dof, dv_hat)``: ``dof`` the rank of ``G`` (singular values above 1e-6 of the largest: 2 while
    the line of sight has not turned); ``dv_hat`` (3,) km/s the least-squares delta-v in the
    directions seen at least 0.1x as well as the best one (the others left at 0).  ``terms``: each
    innovation's :func:`_glr_terms`, if already computed (the same numbers)."""
    ys, Gs = [], []
    eye = np.eye(3)
    for i, inn in enumerate(innovations):
        L, H, y = _glr_terms(inn) if terms is None else terms[i]
        Phi = np.vstack(((float(inn.t_s) - float(t_burn_s)) * eye, eye))
        ys.append(y)
        Gs.append(np.linalg.solve(L, H @ Phi))
    y, G = np.concatenate(ys), np.vstack(Gs)
    U, sv, Vt = np.linalg.svd(G, full_matrices=False)
    r = int(np.count_nonzero(sv > sv[0] * 1e-6)) if sv.size and sv[0] > 0.0 else 0
    c = U[:, :r].T @ y
    # the delta-v from the well-observed directions only (a direction seen 10x weaker than the best,
    # e.g. along the line of sight, would turn noise into a large dv)
    k = int(np.count_nonzero(sv[:r] > 0.1 * sv[0])) if r else 0
    dv = Vt[:k].T @ (c[:k] / sv[:k])
    return float(c @ c), r, dv


def _window_test(values) -> tuple[float, float]:
    vals = [float(v) for v in values]
    if not vals:
        return 0.0, 1.0
    s = float(sum(vals))
    return s, chi2_sf_even(s, DOF_PER_UPDATE * len(vals)) if math.isfinite(s) else 0.0


class ModelMonitor:
    """The windowed innovation test (module docstring); one per tracking session.

    :meth:`assess` classifies an update's innovation d2 without changing anything;
    :meth:`record` commits a verdict (the window grows, or restarts after a reaction).
    """

    def __init__(self, config: MonitorConfig = MonitorConfig()):
        self.config = config
        self._window: deque[float] = deque(maxlen=int(config.window))
        #: (Innovation | None, d2) of the recent monitored updates, oldest first: the manoeuvre GLR
        #: looks at the last ``glr_updates`` and checks the ``window - 1`` before them
        self._recent: deque[tuple] = deque(maxlen=int(config.glr_updates) + int(config.window) - 1)
        #: (t_s, y_1, y_2) of the recent whitened innovations, oldest first: the smooth-drift test's window
        self._trend: deque[tuple] = deque(maxlen=max(int(config.trend_window), 1))
        self.q_km2_s3 = 0.0
        #: the refinement history is dropped while the process noise is on (see the module docstring)
        self.refinement_suspended = False
        self.last: MonitorVerdict | None = None
        self.n_mismatch = 0
        self.n_maneuver = 0
        #: times the process noise was withdrawn (the nominal model predicted again)
        self.n_withdrawn = 0
        #: consistent monitored updates under the process noise since it was last raised (or tried)
        self.n_quiet = 0
        #: the last committed update, under the process noise, was an accepted full-history fit of
        #: the nominal (deterministic) model: its prediction is a trial of that model
        self.nominal_fit = False
        #: withdrawals followed by a new alarm within ``window`` updates (each doubles the quiet
        #: updates a trial needs); updates since the last withdrawal (None: none yet or long ago)
        self.n_relapse = 0
        self.since_withdrawal: int | None = None
        #: the update whose re-acquisition the refinement's history prior stands on (None: none);
        #: set by the session, reported in every later verdict, with what the refinement stands on
        #: (``MonitorVerdict.refit_prior``) and the epoch (s) of the re-acquired estimate (the prior's)
        self.reacquired_at: int | None = None
        self.refit_prior: str | None = None
        self.reacquired_t_s: float | None = None

    def reset(self) -> None:
        """Forget the window and the process noise (a new estimate from the prior)."""
        self._window.clear()
        self._recent.clear()
        self._trend.clear()
        self.q_km2_s3 = 0.0
        self.refinement_suspended = False
        self.n_quiet = 0
        self.nominal_fit = False
        self.n_relapse = 0
        self.since_withdrawal = None
        self.reacquired_at = None
        self.refit_prior = None
        self.reacquired_t_s = None

    def quiet_needed(self) -> int:
        """Consistent updates under the noise a trial needs: ``window``, doubled per relapse."""
        return int(self.config.window) * 2 ** min(int(self.n_relapse), 16)

    def trial_due(self) -> bool:
        """True when the next update should first be predicted at the nominal model (no process
        noise): the noise is on, withdrawal is enabled, and the evidence that raised it has had
        its answer, an accepted full-history fit of the nominal model at the last update
        (:attr:`nominal_fit`, not after a relapse) or :meth:`quiet_needed` consistent updates
        under the noise since it was raised."""
        cfg = self.config
        return (self.q_km2_s3 > 0.0 and cfg.react and cfg.withdraw_noise and cfg.enabled
                and ((self.nominal_fit and self.n_relapse == 0) or self.n_quiet >= self.quiet_needed()))

    def trial_passes(self, verdict: MonitorVerdict) -> bool:
        """A trial withdraws the noise only when its verdict is ``ok`` and its own innovation's
        p-value reaches ``withdraw_p``."""
        p1 = verdict.innovation_p_value
        return bool(verdict.ok and p1 is not None and math.isfinite(float(p1))
                    and float(p1) >= self.config.withdraw_p)

    def withdraw(self) -> float:
        """Withdraw the process noise (the nominal model predicted the trial update): ``q`` back to
        0, the refinement no longer suspended; returns the ``q`` withdrawn."""
        q = self.q_km2_s3
        self.q_km2_s3 = 0.0
        self.refinement_suspended = False
        self.n_quiet = 0
        self.nominal_fit = False
        self.n_withdrawn += 1
        self.since_withdrawal = 0
        return q

    # ------------------------------------------------------------------ test
    def assess(self, d2: float | None, sigma_rad: float | None = None,
               innovation: Innovation | None = None) -> MonitorVerdict:
        """The verdict for an update whose innovation d2 is ``d2`` (None: no prediction);
        ``sigma_rad``: its RMS on-sky sigma per axis (``sqrt(S)``); ``innovation``: its full
        innovation, for the impulsive-manoeuvre GLR over several updates (None: the one-innovation
        test only)."""
        cfg = self.config
        prev = list(self._window)
        if d2 is None or not cfg.enabled:
            s, p = _window_test(prev)
            return MonitorVerdict("ok", s, p, len(prev), q_km2_s3=self.q_km2_s3)
        d2 = float(d2) if math.isfinite(float(d2)) else math.inf
        sig = None if sigma_rad is None or not math.isfinite(float(sigma_rad)) else float(sigma_rad)
        window = (prev + [d2])[-int(cfg.window):]
        s, p = _window_test(window)
        p1 = math.exp(-0.5 * d2) if math.isfinite(d2) else 0.0
        _, p_prev = _window_test(prev)
        glr = self._glr(innovation, d2)
        white = None if innovation is None else tuple(float(v) for v in whiten(innovation))
        trend = self._trend_of(innovation, white)
        p_trend = trend[2] if trend is not None else 1.0
        fired = False
        if p1 < cfg.maneuver_p and len(prev) >= cfg.window - 1 and p_prev >= cfg.false_alarm:
            status = "maneuver"
        elif glr is not None and glr["p"] < cfg.maneuver_p and glr["before_ok"]:
            status, fired = "maneuver", True
        elif p < cfg.false_alarm or p1 < cfg.single_false_alarm or p_trend < cfg.trend_false_alarm:
            status = "model_mismatch"
        else:
            status = "ok"
        extra = {} if glr is None else dict(glr_statistic=glr["stat"], glr_dof=glr["dof"], glr_p_value=glr["p"],
                                            glr_updates=glr["m"], glr_dv_km_s=tuple(float(v) for v in glr["dv"]),
                                            glr_t_burn_s=glr["t_burn"], glr_fired=fired)
        if trend is not None:
            extra.update(trend_statistic=trend[0], trend_dof=trend[1], trend_p_value=trend[2], trend_n=trend[3],
                         trend_fitted=trend[4])
        return MonitorVerdict(status, s, p, len(window), d2, p1, q_km2_s3=self.q_km2_s3, innovation_sigma_rad=sig,
                              innovation_white=white, innovation_t_s=None if innovation is None else float(innovation.t_s),
                              **extra)

    def isolated(self, verdict: MonitorVerdict) -> bool:
        """True when a ``model_mismatch`` comes from the one-innovation test alone: the window's
        chi-square (this innovation included) over a full ``window`` since the last reaction and the
        smooth-drift test (where on, it must have run) are both above their levels. Right after a
        reaction the window holds this innovation alone, and a miss there is never isolated."""
        cfg = self.config
        drift_quiet = (verdict.trend_p_value >= cfg.trend_false_alarm if verdict.trend_p_value is not None
                       else cfg.trend_window < 1)   # the drift test off, or it did not run: not quiet
        return (verdict.status == "model_mismatch" and verdict.window_n >= cfg.window
                and verdict.p_value >= cfg.false_alarm and drift_quiet)

    def _trend_of(self, innovation: Innovation | None, white: tuple | None) -> tuple | None:
        """The smooth-drift test (:func:`trend_test`) over the last ``trend_window`` whitened
        innovations, this one included: ``(statistic, dof, p_value, n, fitted)``; None when it is
        off, without this update's innovation, or with no more innovations than the basis has
        functions (then it would be the window chi-square again)."""
        cfg = self.config
        if cfg.trend_window < 1 or innovation is None or white is None or not all(map(math.isfinite, white)):
            return None
        pts = (list(self._trend) + [(float(innovation.t_s), white[0], white[1])])[-int(cfg.trend_window):]
        if len(pts) <= cfg.trend_order:
            return None
        arr = np.asarray(pts, dtype=float)
        stat, dof, fitted = trend_test(arr[:, 0], arr[:, 1:], int(cfg.trend_order))
        return stat, dof, chi2_sf_even(stat, dof), len(pts), (float(fitted[0]), float(fitted[1]))

    def _glr(self, innovation: Innovation | None, d2: float) -> dict | None:
        """The manoeuvre GLR over a burn before each of the last m = 2..M updates (the m = 1 case
        is the one-innovation test), the best candidate with its Bonferroni p-value
        ``(M - 1) min_m p_m``; ``before_ok``: the ``window - 1`` updates before that candidate's
        burn were consistent (a drift that grew over them is a model mismatch, not a burn)."""
        cfg = self.config
        M = int(cfg.glr_updates)
        if M < 2 or innovation is None:
            return None
        recent = list(self._recent) + [(innovation, d2)]
        # each innovation's burn-independent terms, computed once (it is in up to M - 1 candidates of
        # this update and of the next ones): by identity, the object kept with them
        old = getattr(self, "_glr_cache", {})
        cache: dict[int, tuple] = {}
        best, n = None, 0
        for m in range(2, min(M, len(recent)) + 1):
            cand = [e[0] for e in recent[-m:]]
            if any(c is None for c in cand):
                break
            t_b = 0.5 * (cand[0].t_prev_s + cand[0].t_s)  # a burn at an unknown time in that interval
            try:
                terms = []
                for c in cand:
                    hit = cache.get(id(c)) or old.get(id(c))
                    if hit is None or hit[0] is not c:
                        hit = (c, _glr_terms(c))
                    cache[id(c)] = hit
                    terms.append(hit[1])
                stat, dof, dv = impulse_glr(cand, t_b, terms)
            except np.linalg.LinAlgError:
                break
            n += 1
            p_m = chi2_sf(stat, dof) if dof else 1.0
            if best is None or p_m < best["p_m"]:
                before = [e[1] for e in recent[:-m]][-(int(cfg.window) - 1):] if cfg.window > 1 else []
                ok = len(before) >= cfg.window - 1 and _window_test(before)[1] >= cfg.false_alarm
                best = dict(stat=stat, dof=dof, dv=dv, m=m, t_burn=t_b, p_m=p_m, before_ok=ok)
        self._glr_cache = cache
        if best is None:
            return None
        best["p"] = min(1.0, max(M - 1, 1) * best["p_m"])
        return best

    def record(self, verdict: MonitorVerdict, *, reacted: bool = False,
               innovation: Innovation | None = None, refined: bool = False,
               tried: bool = False) -> MonitorVerdict:
        """Commit ``verdict`` (the one returned, with the process noise now in force);
        ``innovation``: the one it was assessed with (kept for the manoeuvre GLR); ``refined``: the
        committed update is an accepted full-history fit (of the nominal model); ``tried``: the
        update was a trial of the nominal model that did not withdraw the noise (the count of
        consistent updates under the noise restarts)."""
        if self.since_withdrawal is not None:
            self.since_withdrawal += 1
            if reacted and self.since_withdrawal <= self.config.window:
                self.n_relapse += 1   # the evidence came back soon after the noise was withdrawn
            if reacted or self.since_withdrawal > self.config.window:
                self.since_withdrawal = None
        if reacted or tried:
            self.n_quiet = 0
        elif self.q_km2_s3 > 0.0 and verdict.ok and verdict.innovation_d2 is not None:
            self.n_quiet += 1
        self.nominal_fit = bool(refined) and self.q_km2_s3 > 0.0
        if verdict.innovation_d2 is not None:
            if reacted:
                # The model was widened (or the trajectory re-acquired) on this innovation: every
                # test starts again, so that none fires later, partly, on an innovation that was
                # already reacted to (the GLR's look-back and the drift test's window included).
                self._window.clear()
                self._recent.clear()
                self._trend.clear()
            else:
                self._window.append(float(verdict.innovation_d2))
                self._recent.append((innovation, float(verdict.innovation_d2)))
                w = verdict.innovation_white
                if innovation is not None and w is not None and all(map(math.isfinite, w)):
                    self._trend.append((float(innovation.t_s), float(w[0]), float(w[1])))
        self.n_mismatch += verdict.status == "model_mismatch"
        self.n_maneuver += verdict.status == "maneuver"
        verdict = replace(verdict, q_km2_s3=self.q_km2_s3, reacquired_at=self.reacquired_at,
                          refit_prior=self.refit_prior)
        self.last = verdict
        return verdict

    # ------------------------------------------------------------------ reactions
    def glr_interval_s(self, verdict: MonitorVerdict) -> float:
        """Length (s) of the interval the GLR of ``verdict`` (assessed, not yet recorded) put its
        burn in: the one before the first of its ``glr_updates`` updates; 0 when unknown."""
        m = verdict.glr_updates
        if not m or m < 2:
            return 0.0
        i0 = len(self._recent) - m + 1   # the current update is not in the look-back yet
        first = self._recent[i0][0] if 0 <= i0 < len(self._recent) else None
        return 0.0 if first is None else float(first.t_s - first.t_prev_s)

    def effective_d2(self, verdict: MonitorVerdict) -> float:
        """The d2 a reaction is sized from: the larger of the update's d2 and the window mean, and,
        where the smooth-drift test raised the alarm, ``2 + |fitted|^2`` (the drift it fitted at
        this update, in units of sqrt(S): a drift found over many updates whose single d2 are
        unremarkable)."""
        d2 = verdict.innovation_d2 if verdict.innovation_d2 is not None else 0.0
        mean = verdict.statistic / verdict.window_n if verdict.window_n else 0.0
        out = max(d2, mean)
        if (verdict.trend_p_value is not None and verdict.trend_p_value < self.config.trend_false_alarm
                and verdict.trend_fitted is not None):
            out = max(out, DOF_PER_UPDATE + float(np.sum(np.square(verdict.trend_fitted))))
        return out

    def excess_miss_rad(self, verdict: MonitorVerdict, sigma_rad: float) -> float:
        """Angular miss beyond the expected spread, rad: ``s sqrt(max(d2 - 2, 0))`` (the larger of
        the update's d2 and the window mean), ``s`` the innovation's own RMS sigma per axis
        (``verdict.innovation_sigma_rad``, ``sqrt`` of ``S = Pzz + R``: d2 is measured in units
        of S, so the miss is too); ``sigma_rad`` (the measurement sigma, a lower bound of ``s``)
        only where that is unknown."""
        ex = self.effective_d2(verdict) - DOF_PER_UPDATE
        s = verdict.innovation_sigma_rad
        s = float(sigma_rad) if s is None or not math.isfinite(float(s)) or s <= 0.0 else max(float(s), 0.0)
        return s * math.sqrt(max(ex, 0.0)) if math.isfinite(ex) else math.inf

    @staticmethod
    def process_noise_for(miss_km: float, dt_s: float) -> float:
        """The smallest white-acceleration spectral density (km^2/s^3) whose added predicted
        variance explains an innovation excess of ``miss_km`` over ``dt_s`` (module docstring):
        ``miss = range s sqrt(d2 - 2)`` is the excess over both angles, so each axis needs
        ``miss^2 / 2`` of position variance more than predicted, and ``Q0(q, dt)`` adds ``q dt^3 / 3``
        per axis at the end of the interval: ``q = 3 miss^2 / (2 dt^3)``. Infinite for an infinite
        miss, 0 without an interval."""
        if not math.isfinite(miss_km):
            return math.inf
        if not dt_s > 0.0:
            return 0.0
        return 1.5 * miss_km * miss_km / dt_s**3

    def raise_process_noise(self, miss_km: float, dt_s: float, *, nominal: bool = False) -> float:
        """Raise ``q`` by the evidence of one alarm (:meth:`process_noise_for`), capped at
        ``max_q_km2_s3``. ``nominal=False``: the innovation was predicted with the process noise in
        force, so its excess is on top of it (``q + dq``); ``nominal=True``: predicted at the
        nominal model (a trial, :meth:`trial_due`), so the excess is the whole need (``max(q, dq)``)."""
        dq = self.process_noise_for(miss_km, dt_s)
        q = max(self.q_km2_s3, dq) if nominal else self.q_km2_s3 + dq
        self.q_km2_s3 = float(min(q, self.config.max_q_km2_s3))
        return self.q_km2_s3

    # ------------------------------------------------------------------ persistence
    def as_dict(self) -> dict:
        """The state a resumed session continues from, with the last verdict (what /diagnostics
        reports until the next update)."""
        last = None if self.last is None else asdict(self.last)
        recent = [[None if inn is None else inn.as_list(), d2] for inn, d2 in self._recent]
        return {"window": list(self._window), "recent": recent, "trend": [list(e) for e in self._trend],
                "q_km2_s3": self.q_km2_s3, "n_mismatch": self.n_mismatch,
                "n_maneuver": self.n_maneuver, "refinement_suspended": self.refinement_suspended,
                "n_withdrawn": self.n_withdrawn, "n_quiet": self.n_quiet, "nominal_fit": self.nominal_fit,
                "n_relapse": self.n_relapse, "since_withdrawal": self.since_withdrawal,
                "reacquired_at": self.reacquired_at, "refit_prior": self.refit_prior,
                "reacquired_t_s": self.reacquired_t_s, "last": last}

    def restore(self, d: dict | None) -> None:
        if not d:
            return
        self._window.extend(float(v) for v in d.get("window", []))
        for inn, d2 in d.get("recent", []) or []:
            try:
                self._recent.append((None if inn is None else Innovation.from_list(inn), float(d2)))
            except (TypeError, ValueError, IndexError):
                self._recent.append((None, float(d2)))
        for e in d.get("trend", []) or []:
            try:
                self._trend.append((float(e[0]), float(e[1]), float(e[2])))
            except (TypeError, ValueError, IndexError):
                continue
        self.q_km2_s3 = float(d.get("q_km2_s3", 0.0))
        self.n_mismatch = int(d.get("n_mismatch", 0))
        self.n_maneuver = int(d.get("n_maneuver", 0))
        self.refinement_suspended = bool(d.get("refinement_suspended", False))
        self.n_withdrawn = int(d.get("n_withdrawn", 0))
        self.n_quiet = int(d.get("n_quiet", 0))
        self.nominal_fit = bool(d.get("nominal_fit", False))
        self.n_relapse = int(d.get("n_relapse", 0))
        sw = d.get("since_withdrawal")
        self.since_withdrawal = None if sw is None else int(sw)
        ra = d.get("reacquired_at")
        self.reacquired_at = None if ra is None else int(ra)
        rp = d.get("refit_prior")
        self.refit_prior = rp if rp in REFIT_AFTER_MANEUVER[:2] else None
        rt = d.get("reacquired_t_s")
        self.reacquired_t_s = None if rt is None else float(rt)
        self.last = _verdict_from(d.get("last"))


def _verdict_from(d) -> MonitorVerdict | None:
    """A :class:`MonitorVerdict` from its :func:`dataclasses.asdict` (None if absent or malformed):
    every field a live verdict has (the drift test's and the GLR's included, lists back to
    tuples), so a restored monitor reports what it reported before; fields a snapshot written by
    an older version lacks keep their defaults, unknown keys are ignored."""
    if not isinstance(d, dict) or d.get("status") not in MONITOR_STATUSES:
        return None

    def opt(cast):
        return lambda v: None if v is None else cast(v)

    def vec(v):
        return None if v is None else tuple(float(x) for x in v)

    kinds = {"status": str, "statistic": float, "p_value": float, "window_n": int, "action": str,
             "q_km2_s3": float, "glr_fired": bool, "nominal_trial": bool, "noise_withdrawn": bool,
             "innovation_d2": opt(float), "innovation_p_value": opt(float), "innovation_sigma_rad": opt(float),
             "glr_statistic": opt(float), "glr_dof": opt(int), "glr_p_value": opt(float), "glr_updates": opt(int),
             "glr_dv_km_s": vec, "glr_t_burn_s": opt(float), "innovation_white": vec, "innovation_t_s": opt(float),
             "trend_statistic": opt(float), "trend_dof": opt(int), "trend_p_value": opt(float),
             "trend_n": opt(int), "trend_fitted": vec, "reacquired_at": opt(int),
             "refit_prior": opt(str)}
    names = {f.name for f in fields(MonitorVerdict)}
    assert set(kinds) == names, "every MonitorVerdict field needs its restore rule"  # kept in step by the tests
    try:
        kw = {k: kinds[k](d[k]) for k in names if k in d}
        return MonitorVerdict(**kw)
    except (KeyError, TypeError, ValueError):
        return None


# ---------------------------------------------------------------------------------- covariances
def snc_start_covariance(q_km2_s3: float, dt_s: float) -> np.ndarray:
    """``Q0 = q [[dt^3/3 I, -dt^2/2 I], [-dt^2/2 I, dt I]]`` (6, 6), ECI km, km/s: the perturbation
    at the start of an interval ``dt`` whose free propagation ``[[I, dt I], [0, I]]`` is the
    white-acceleration covariance ``q [[dt^3/3, dt^2/2], [dt^2/2, dt]]`` at its end."""
    dt = abs(float(dt_s))
    q = float(q_km2_s3)
    blk = q * np.array([[dt**3 / 3.0, -dt**2 / 2.0], [-dt**2 / 2.0, dt]])
    return np.kron(blk, np.eye(3))


def burn_covariance(sigma_v_km_s: float, lever_s: float, interval_s: float = 0.0) -> np.ndarray:
    """(6, 6) covariance of the (position, velocity) change, at an epoch ``lever_s`` s after an
    impulsive delta-v of sigma ``sigma_v`` km/s per axis (free motion: ``dr = lever dv``), the burn
    time uniform in an interval of ``interval_s`` s around it (its variance ``interval^2 / 12``
    adds to the lever's): ``sigma_v^2 [[(T^2 + D^2/12) I, T I], [T I, I]]``."""
    T, D = float(lever_s), float(interval_s)
    blk = float(sigma_v_km_s) ** 2 * np.array([[T * T + D * D / 12.0, T], [T, 1.0]])
    return np.kron(blk, np.eye(3))


def velocity_covariance(sigma_km_s: float) -> np.ndarray:
    """``diag(0, 0, 0, s^2, s^2, s^2)`` (6, 6): an unknown impulsive delta-v of sigma ``s`` per axis."""
    Q = np.zeros((6, 6))
    Q[3:, 3:] = float(sigma_km_s) ** 2 * np.eye(3)
    return Q


def inflate_state(state, factor: float):
    """``state`` with every component covariance times ``factor`` (>= 1) and every particle moved
    away from the mean of the particles that share its label by ``sqrt(factor)`` (deterministic:
    no draws; about the particles' mean where the labels do not index the mixture's components).

    The particles are scaled about their own group means, not the mixture's component means: a
    reported mixture may be a smoothed copy of the one fitted to the particles (the kernel
    shrinkage of a standing PGM-I mixture moves its means toward the mixture mean), and scaling
    the groups about those would push them apart instead of widening each."""
    from hpgm_ros.filters.mixture import GaussianMixture

    f = float(factor)
    mix = state.mixture
    new_mix = GaussianMixture.from_components(mix.weights, mix.means, mix.covs * f, regularize=True)
    particles, labels = state.particles, state.labels
    if particles is not None:
        r = math.sqrt(f)
        if labels is not None and labels.shape[0] == particles.shape[0] and labels.size and \
                int(labels.min()) >= 0 and int(labels.max()) < mix.n_components:
            lab = np.asarray(labels, dtype=np.intp)
            sums = np.zeros((mix.n_components, particles.shape[1]))
            np.add.at(sums, lab, particles)
            counts = np.bincount(lab, minlength=mix.n_components)
            centre = (sums[lab] / counts[lab][:, None])
        else:
            centre = particles.mean(axis=0)[None]
        particles = centre + r * (particles - centre)
    return replace(state, mixture=new_mix, particles=particles)


def widen_state(state, Q: np.ndarray, rng: np.random.Generator):
    """``state`` (a :class:`~hpgm_ros.filters.stages.FilterState`) with ``Q`` (6, 6, symmetric
    positive semi-definite) added to every component covariance and a draw of ``N(0, Q)`` to
    every particle (one ``(N, 6)`` standard-normal array from ``rng``)."""
    from hpgm_ros.filters.mixture import GaussianMixture

    Q = 0.5 * (np.asarray(Q, dtype=float) + np.asarray(Q, dtype=float).T)
    w, V = np.linalg.eigh(Q)
    L = V * np.sqrt(np.clip(w, 0.0, None))
    mix = state.mixture
    new_mix = GaussianMixture.from_components(mix.weights, mix.means, mix.covs + Q[None], regularize=True)
    particles = state.particles
    if particles is not None:
        particles = particles + rng.standard_normal(particles.shape) @ L.T
    return replace(state, mixture=new_mix, particles=particles)
