"""Custody of the target: one filter step that never raises on a bad observation or a fault.

:func:`guarded_update` wraps :meth:`hpgm_ros.filters.hpgm.Filter.update` with the policies of the
tracker (docs/NODES.md, "Validation, gating and custody"):

=============================  ================================================================
what happened                  outcome
=============================  ================================================================
epoch more than ``max_gap_s``  ``refused`` (reason ``gap``): a stamp years ahead (corrupted) would
after the estimate             otherwise drag the estimate there and make every true observation
                               "old"; streak + 1, so a real long gap re-initialises after
                               ``max_streak`` such observations (from the prior: no propagation)
update succeeded               ``updated``: the new estimate; the unusable streak restarts at 0
gate refused the observation   ``gated``: the estimate is unchanged (nothing propagated is
                               committed); streak + 1
numerical fault                ``refused``: degenerate ensemble, covariance not positive
(NumericalFault, ValueError,   definite, zero MCMC acceptance, ...: the estimate is unchanged;
LinAlgError, FloatingPoint)    streak + 1
bounds inconsistent            the bounds are refused (``bounds_refused`` says why) and the
                               same observation is fused without them
custody lost                   ``reinitialised``: the estimate restarts from the uniform prior
(CustodyLost, or the streak    box and the observation that triggered the loss is its first
reaches ``max_streak``)        PGM-II update (so the filter re-acquires through PGM-II);
                               ``custody.resets`` + 1.  If even that update fails the outcome is
                               ``reset``: the state is the prior, the next observation starts it
=============================  ================================================================

"Negligible likelihood" of every component is what the gate measures (d2 of the best component
above the chi-square threshold); an exactly zero likelihood (``CustodyLost`` from PGM-I/II) or
a propagation that loses the particles is custody loss at once.  The observations of the
unusable streak are not re-used for the re-initialisation (they may be what caused the loss);
only the one that completed the streak is.

Two rules act around :func:`guarded_update` (the session calls them; they live here so custody
has one home): :func:`old_observation` (an observation more than ``max_gap_s`` *before* the
estimate is unusable like one that far after it) and :func:`still_reacquiring` (after a custody
loss the target is "re-acquiring" until the filter has left PGM-II again).

Pure Python/numpy; the state objects are immutable, so the caller simply keeps the returned
``GuardedStep.state``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from hpgm_ros.filters.faults import BoundsInconsistent, CustodyLost, NumericalFault
from hpgm_ros.filters.hpgm import Filter, FilterState, StepInfo

__all__ = ["OUTCOMES", "CustodyConfig", "CustodyState", "GuardedStep", "guarded_update", "old_observation",
           "still_reacquiring", "CADENCE_GAPS", "JUMP_MIN_GAPS", "jump_threshold_s", "consistent_epochs"]

OUTCOMES = ("updated", "gated", "refused", "reinitialised", "reset")
#: Exceptions of an update treated as a numerical fault (the observation is refused).
NUMERICAL_ERRORS = (NumericalFault, ValueError, np.linalg.LinAlgError, FloatingPointError, ZeroDivisionError)


@dataclass(frozen=True)
class CustodyConfig:
    """``max_streak``: consecutive unusable observations (gated, refused by a numerical fault, too
    far ahead, an unconfirmed jump, or older than the estimate) after which custody is declared
    lost and the filter re-initialised; 0 = never. ``max_gap_s``: largest time from the estimate
    to an observation it is propagated to, s. ``jump_factor``, ``jump_min_s``: a forward jump of
    more than max(jump_factor x cadence, jump_min_s) s is held until the next observation
    confirms it (:func:`jump_threshold_s`; ``jump_factor`` 0 = never held)."""

    max_streak: int = 3
    max_gap_s: float = math.inf
    jump_factor: float = 20.0
    jump_min_s: float = 3600.0

    def __post_init__(self) -> None:
        if int(self.max_streak) != self.max_streak or self.max_streak < 0:
            raise ValueError(f"max_streak must be a non-negative integer, got {self.max_streak}")
        if not self.max_gap_s > 0:
            raise ValueError(f"max_gap_s must be positive (inf = no limit), got {self.max_gap_s}")
        if not (self.jump_factor >= 0 and self.jump_min_s >= 0):
            raise ValueError(f"jump_factor and jump_min_s must be >= 0, got {self.jump_factor}, {self.jump_min_s}")


@dataclass(frozen=True)
class CustodyState:
    """``streak``: consecutive unusable observations; ``resets``: custody losses so far;
    ``last_loss``: why custody was last lost ("" = never)."""

    streak: int = 0
    resets: int = 0
    last_loss: str = ""


@dataclass(frozen=True)
class GuardedStep:
    """Result of :func:`guarded_update`.

    Attributes
    ----------
    outcome : one of :data:`OUTCOMES`.
    state : the estimate to keep (the input state for ``gated`` / ``refused``).
    info : the StepInfo of the update (``gated``: the gate's; None for ``refused`` / ``reset``).
    custody : the new custody bookkeeping.
    reason : "" (updated), "gated", "numerical", "gap" or "custody".
    message : one line saying what happened and why ("" when updated).
    bounds_refused : why characteristic bounds were refused at this step ("" = not refused).
    """

    outcome: str
    state: FilterState
    info: StepInfo | None
    custody: CustodyState
    reason: str = ""
    message: str = ""
    bounds_refused: str = ""

    @property
    def committed(self) -> bool:
        """True when ``state`` is a new estimate (updated or re-initialised)."""
        return self.outcome in ("updated", "reinitialised")


def _update(filt: Filter, state: FilterState, meas, rng, bounds):
    """``Filter.update``; bounds that no particle satisfies are refused and the update repeated without them."""
    try:
        new, info = filt.update(state, meas, rng, bounds=bounds)
        return new, info, ""
    except BoundsInconsistent as exc:
        new, info = filt.update(state, meas, rng, bounds=bounds, use_bounds=False)
        return new, info, str(exc)


def _reinitialise(filt: Filter, meas, rng, custody: CustodyState, why: str, bounds, bounds_msg: str) -> GuardedStep:
    lost = CustodyState(streak=0, resets=custody.resets + 1, last_loss=why)
    fresh = filt.initial_state()
    try:
        new, info, msg = _update(filt, fresh, meas, rng, bounds)
    except (CustodyLost, *NUMERICAL_ERRORS) as exc:
        return GuardedStep("reset", fresh, None, lost, "custody",
                           f"custody lost ({why}); re-initialising with this observation failed too "
                           f"({type(exc).__name__}: {exc}): back to the uniform prior", bounds_msg)
    return GuardedStep("reinitialised", new, info, lost, "custody",
                       f"custody lost ({why}): re-initialised from the uniform prior with this observation "
                       f"({info.stage})", msg or bounds_msg)


def guarded_update(filt: Filter, state: FilterState, meas, rng: np.random.Generator,
                   custody: CustodyState = CustodyState(), config: CustodyConfig = CustodyConfig(), *,
                   bounds=None, reinit_bounds=None) -> GuardedStep:
    """One filter step under the custody policy (module docstring); never raises for a fault.

    Parameters
    ----------
    filt, state, meas, rng : as :meth:`Filter.update` (``meas`` an AnglesMeasurement).
    custody, config : bookkeeping so far and the policy.
    bounds : characteristic bounds to fuse at this update (None: the filter's own, if any).
    reinit_bounds : bounds to fuse when custody is lost and the filter restarts from the prior.

    Raises
    ------
    ValueError
        Only for an observation older than the estimate (the caller's ordering policy decides
        about those before calling).
    """
    if state.t_s is not None and meas.t_s < state.t_s:
        raise ValueError(f"observation epoch {meas.t_s} s is older than the estimate ({state.t_s} s)")
    if state.t_s is not None and meas.t_s - state.t_s > config.max_gap_s:
        streak = custody.streak + 1
        why = (f"epoch {meas.t_s - state.t_s:.4g} s after the estimate, more than max_gap_s = {config.max_gap_s:.4g} s "
               "(corrupted stamp, or a gap too long to propagate)")
        if config.max_streak and streak >= config.max_streak:
            return _reinitialise(filt, meas, rng, custody, f"{streak} consecutive unusable observations, last an {why}",
                                 reinit_bounds, "")
        return GuardedStep("refused", state, None, replace(custody, streak=streak), "gap", why)
    try:
        new, info, bounds_msg = _update(filt, state, meas, rng, bounds)
    except CustodyLost as exc:
        return _reinitialise(filt, meas, rng, custody, str(exc), reinit_bounds, "")
    except NUMERICAL_ERRORS as exc:
        streak = custody.streak + 1
        why = f"numerical fault: {type(exc).__name__}: {exc}"
        if config.max_streak and streak >= config.max_streak:
            return _reinitialise(filt, meas, rng, custody, f"{streak} consecutive unusable observations, last a {why}",
                                 reinit_bounds, "")
        return GuardedStep("refused", state, None, replace(custody, streak=streak), "numerical", why)
    if info.gated:
        streak = custody.streak + 1
        why = f"innovation d2 = {info.gate_d2:.4g} above the gate"
        if config.max_streak and streak >= config.max_streak:
            return _reinitialise(filt, meas, rng, custody, f"{streak} consecutive gated observations, last {why}",
                                 reinit_bounds, bounds_msg)
        return GuardedStep("gated", state, info, replace(custody, streak=streak), "gated", why, bounds_msg)
    return GuardedStep("updated", new, info, replace(custody, streak=0), "", "", bounds_msg)


def old_observation(custody: CustodyState, config: CustodyConfig, estimate_t_s: float,
                    t_s: float) -> tuple[CustodyState, str] | None:
    """The streak rule for an observation far *older* than the estimate.

    An observation more than ``max_gap_s`` before the estimate is unusable like one that far
    after it (streak + 1; the caller still refuses it as ``old``): after a re-initialisation at a
    corrupted epoch years ahead every true observation is that old, and without this rule the
    tracker refused them all, for ever.

    Returns None when the rule does not apply (``estimate_t_s - t_s <= max_gap_s``), else
    ``(new custody, message)``: ``message`` is "" while the streak is below ``max_streak``, else
    the custody-loss line (custody lost: the caller restarts from the prior with this
    observation; the streak is reset and ``resets`` + 1).
    """
    if not estimate_t_s - t_s > config.max_gap_s:
        return None
    why = (f"epoch t = {t_s:.3f} s is {estimate_t_s - t_s:.4g} s before the estimate, more than max_gap_s = "
           f"{config.max_gap_s:.4g} s")
    streak = custody.streak + 1
    if config.max_streak and streak >= config.max_streak:
        msg = (f"custody lost ({streak} consecutive unusable observations, last an {why}): "
               "re-initialising from the uniform prior with this observation")
        return CustodyState(0, custody.resets + 1, msg), msg
    return CustodyState(streak, custody.resets, custody.last_loss), ""


def still_reacquiring(reacquiring: bool, step: GuardedStep, n_pgm2: int) -> bool:
    """The ``reacquiring`` flag after ``step``: set by a custody loss (``step.reason == "custody"``),
    cleared once a committed update has left PGM-II again (``n_updates > n_pgm2``)."""
    if step.reason == "custody":
        reacquiring = True
    if reacquiring and step.committed and step.state.n_updates > n_pgm2:
        return False
    return reacquiring


#: Fused gaps whose median is the observation cadence.
CADENCE_GAPS = 8
#: Fewer fused gaps than this: the cadence is unknown and no jump is held.
JUMP_MIN_GAPS = 3


def jump_threshold_s(fused_gaps, jump_factor: float, jump_min_s: float) -> float | None:
    """The forward-jump threshold, s: max(jump_factor x cadence, jump_min_s), the cadence being the
    median of the last :data:`CADENCE_GAPS` gaps between fused epochs (s); None (no jump rule)
    with ``jump_factor`` 0 or fewer than :data:`JUMP_MIN_GAPS` gaps.

    A forged epoch days ahead, inside ``max_gap_s``, used to be fused: the long propagation
    inflates the predicted covariance so much that the gate passes arbitrary angles, and every
    true observation after it is "old". An observation beyond this threshold is therefore held
    until the next one confirms it. With the paper's schedules (NRHO every
    40 min, L2 and butterfly day-long gaps after 3 h or 1 day spacing) nothing is ever held.
    """
    gaps = list(fused_gaps)[-CADENCE_GAPS:]
    if not jump_factor > 0 or len(gaps) < JUMP_MIN_GAPS:
        return None
    return max(jump_factor * float(np.median(gaps)), jump_min_s)


def consistent_epochs(epochs, tolerance_s: float) -> bool:
    """True when the sorted epochs (s) follow each other within ``tolerance_s``: they look like one
    sensor's stream (a run of old observations that re-initialises at its epochs)."""
    t = np.sort(np.asarray(epochs, dtype=float))
    return bool(t.size) and bool(np.all(np.diff(t) <= tolerance_s))
