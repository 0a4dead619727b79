"""What the ``tracker`` node shows of its :class:`~hpgm_ros.tracking.session.TrackingSession`.

The node's tests, the demo and the tools read the session's counters and state through the node
(``tracker.history``, ``tracker.rejected``, ...); each is a read-only property here, delegating
to ``self.session`` (the session owns them and its lock guards them; :mod:`hpgm_ros.tracking.session`
documents each).
"""
from __future__ import annotations

from typing import Any

__all__ = ["SessionView", "SESSION_ATTRIBUTES"]


class SessionView:
    """Read-only views of ``self.session`` (a mixin of :class:`~hpgm_ros.nodes.tracker.TrackerNode`)."""

    session: Any

    @property
    def state(self):
        return self.session.state

    @property
    def history(self):
        return self.session.history

    @property
    def n_received(self):
        return self.session.n_received

    @property
    def n_rejected(self):
        return self.session.n_rejected

    @property
    def n_failed(self):
        return self.session.n_failed

    @property
    def n_duplicates(self):
        return self.session.n_duplicates

    @property
    def n_bounds_received(self):
        return self.session.n_bounds_received

    @property
    def fused_at(self):
        return self.session.fused_at

    @property
    def bounds(self):
        return self.session.bounds

    @property
    def last_reject(self):
        return self.session.last_reject

    @property
    def rejected(self):
        return self.session.rejected

    @property
    def bounds_rejected(self):
        return self.session.bounds_rejected

    @property
    def last_bounds_reject(self):
        return self.session.last_bounds_reject

    @property
    def custody(self):
        return self.session.custody

    @property
    def reacquiring(self):
        return self.session.reacquiring

    @property
    def last_custody_loss(self):
        return self.session.last_custody_loss

    @property
    def last_gate_d2(self):
        return self.session.last_gate_d2

    @property
    def journal(self):
        return self.session.journal

    @property
    def state_file(self):
        return self.session.state_file

    @property
    def resumed_from(self):
        return self.session.resumed_from

    @property
    def persist_error(self):
        return self.session.persist_error

    @property
    def last_save(self):
        return self.session.last_save

    @property
    def n_save_failed(self):
        return self.session.n_save_failed

    @property
    def n_journal_failed(self):
        return self.session.n_journal_failed

    @property
    def rng(self):
        return self.session.rng

    @property
    def fingerprint(self):
        return self.session.fingerprint

    @property
    def queue_depth(self):
        return self.session.queue_depth

    @property
    def idle(self):
        return self.session.idle


#: The session attributes :class:`SessionView` shows.
SESSION_ATTRIBUTES = tuple(name for name, v in vars(SessionView).items() if isinstance(v, property))
