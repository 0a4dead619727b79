"""Typed failures of a filter update, so that a caller can tell *why* an update did not happen.

Every class derives from :class:`RuntimeError` (what :meth:`hpgm_ros.filters.hpgm.Filter.update`
raised before they existed), so ``except RuntimeError`` keeps working.  An update that raises
one of them has changed nothing: :class:`~hpgm_ros.filters.hpgm.FilterState` is immutable and the
caller still holds the previous estimate.

=========================  ====================================================================
class                      meaning, and what :func:`hpgm_ros.tracking.custody.guarded_update` does
=========================  ====================================================================
CustodyLost                the estimate no longer explains the target: every component has a
                           negligible likelihood, or (almost) every particle was lost in the
                           propagation; re-initialise from the uniform prior (PGM-II)
BoundsInconsistent         no particle satisfies the characteristic bounds (they describe
                           another orbit, or are wrong): refuse the bounds, update without them
NumericalFault             a degenerate ensemble (too few distinct particles for a 6-D
                           covariance, zero MCMC acceptance with too few chains), a covariance
                           that is not positive definite even after regularisation: refuse
                           the observation, keep the estimate
=========================  ====================================================================
"""
from __future__ import annotations

__all__ = ["FilterFault", "CustodyLost", "BoundsInconsistent", "NumericalFault"]


class FilterFault(RuntimeError):
    """Base class: an update refused for a stated reason (``reason``: a short code)."""

    reason = "fault"


class CustodyLost(FilterFault):
    """Every component's likelihood is negligible, or the particles did not survive propagation."""

    reason = "custody"


class BoundsInconsistent(FilterFault):
    """No (or too few) particles satisfy the characteristic bounds."""

    reason = "bounds"


class NumericalFault(FilterFault):
    """A degenerate ensemble or covariance made the update impossible."""

    reason = "numerical"
