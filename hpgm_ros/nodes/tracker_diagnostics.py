"""The tracker's ``/diagnostics``: one DiagnosticStatus per concern, rendered from a session status.

Names (``"<node>: <task>"``), keys and levels are the documented ones (docs/NODES.md): tasks
"observations", "filter", "characteristics" (with ``fuse`` only), "truth", "persistence",
"custody", "products" (with ``oem_file`` only). Input: a :class:`~hpgm_ros.tracking.session.SessionStatus` plus what only the node
knows (publisher count, truth epochs received, wall clock).
"""
from __future__ import annotations

import math

from hpgm_ros.filters.gating import gate_threshold
from hpgm_ros.nodes.common import TOPIC_CHARACTERISTICS, diagnostic_status
from hpgm_ros.tracking.session import SessionStatus

__all__ = ["rejection_values", "observations_status", "filter_status", "characteristics_status", "truth_status",
           "persistence_status", "custody_status", "tracker_statuses"]


def rejection_values(s: SessionStatus) -> dict:
    """``rejected_<reason>``, ``bounds_rejected_<reason>``, ``bounds_rejected`` (total), ``duplicates``."""
    out = {f"rejected_{k}": v for k, v in s.rejected.items()}
    out.update({f"bounds_rejected_{k}": v for k, v in s.bounds_rejected.items()})
    out["bounds_rejected"] = sum(s.bounds_rejected.values())
    out["duplicates"] = s.n_duplicates
    return out


def observations_status(name: str, s: SessionStatus, n_publishers: int, topic: str, n_lost: int = 0):
    if s.n_received == 0:
        level, msg = "WARN", f"no observation received; {n_publishers} publisher(s) on {topic}"
    elif s.n_rejected or s.n_failed or n_lost:
        level, msg = "WARN", (f"{s.n_rejected} rejected, {s.n_failed} failed, {n_lost} lost in DDS; "
                              f"last: {s.last_reject}")
    else:
        level, msg = "OK", f"{s.n_received} received"
    return diagnostic_status(name, "observations", level, msg, {
        "queue_depth": s.queue_depth, "received": s.n_received, "updates": s.n_updates, "rejected": s.n_rejected,
        "failed": s.n_failed, "publishers": n_publishers, "lost": n_lost, **rejection_values(s)})


def filter_status(name: str, s: SessionStatus, method: str, particles: int, age_s: float, stale_after_s: float):
    last = s.last
    if last is None:
        level, msg = "OK", "waiting for the first observation"
    elif stale_after_s > 0 and age_s > stale_after_s:
        level, msg = "STALE", f"no update for {age_s:.1f} s"
    else:
        level, msg = "OK", f"update {last.info.index} ({last.info.stage}), K = {last.info.n_components}"
    return diagnostic_status(name, "filter", level, msg, {
        "method": method, "particles": particles, "updates": s.n_updates,
        "stage": last.info.stage if last else "prior", "components": last.info.n_components if last else 0,
        "last_update_age_s": age_s, "last_runtime_s": last.info.runtime_s if last else math.nan, "busy": s.busy})


def characteristics_status(name: str, s: SessionStatus, fuse: tuple[str, ...]):
    if s.fused_at is not None:
        level, msg = "OK", f"fused at update {s.fused_at}"
    elif s.have_bounds:
        level, msg = "OK", "received; fused at the next update"
    else:
        level, msg = ("WARN" if s.n_updates else "OK"), f"waiting for {TOPIC_CHARACTERISTICS}"
    return diagnostic_status(name, "characteristics", level, msg, {
        "fuse": ",".join(fuse), "received": s.n_bounds_received,
        "fused_at_update": -1 if s.fused_at is None else s.fused_at})


def truth_status(name: str, s: SessionStatus, n_truth: int):
    last = s.last
    return diagnostic_status(name, "truth", "OK", f"{n_truth} truth epoch(s) received", {
        "received": n_truth, "last_nees": last.nees if last else math.nan,
        "last_truth_hpd": last.truth_hpd if last else math.nan})


def persistence_status(name: str, s: SessionStatus):
    last = s.last_save or {}
    failed_s, failed_j, dup = s.n_save_failed, s.n_journal_failed, s.n_duplicates
    if s.state_file is None:
        level, msg = "OK", f"off (state_file empty); {dup} duplicate(s) ignored"
    elif failed_s or failed_j:
        level, msg = "ERROR", f"{failed_s} snapshot and {failed_j} journal write failure(s); last: {s.persist_error}"
    else:
        level, msg = "OK", (f"saved update {last.get('update', '-')} to {s.state_file}" if last
                            else f"nothing saved yet ({s.state_file})")
    return diagnostic_status(name, "persistence", level, msg, {
        "state_file": s.state_file or "", "resumed_at_update": (s.resumed_from or {}).get("update", -1),
        "saved_update": last.get("update", -1), "save_bytes": last.get("bytes", 0),
        "save_ms": last.get("seconds", math.nan) * 1e3, "save_failures": failed_s,
        "journal_failures": failed_j, "journal_pending": s.journal_pending, "duplicates": dup})


def custody_status(name: str, s: SessionStatus, gate_probability: float):
    c, max_streak = s.custody, s.custody_config.max_streak
    if s.reacquiring:
        level, text = "ERROR", f"custody lost, re-acquiring from the uniform prior: {s.last_custody_loss}"
    elif s.jump_pending:
        level, text = "WARN", f"forward jump pending: {s.jump_pending}"
    elif c.streak:
        level, text = "WARN", f"{c.streak} unusable observation(s) in a row (custody lost at {max_streak})"
    else:
        level, text = "OK", "tracking" if s.n_updates else "no estimate yet"
    p = gate_probability
    return diagnostic_status(name, "custody", level, text, {
        "custody_resets": c.resets, "unusable_streak": c.streak, "custody_loss_streak": max_streak,
        "gate_probability": p, "gate_threshold_d2": gate_threshold(p) if p > 0 else math.inf,
        "last_gate_d2": s.last_gate_d2, "last_loss": c.last_loss, "jump_pending": s.jump_pending})


def tracker_statuses(name: str, s: SessionStatus, *, n_publishers: int, topic: str, method: str, particles: int,
                     age_s: float, stale_after_s: float, fuse: tuple[str, ...], n_truth: int,
                     gate_probability: float, n_lost: int = 0, products: dict | None = None) -> list:
    """Every status of one ``/diagnostics`` message, in the published order."""
    out = [observations_status(name, s, n_publishers, topic, n_lost),
           filter_status(name, s, method, particles, age_s, stale_after_s)]
    if fuse:
        out.append(characteristics_status(name, s, fuse))
    out += [truth_status(name, s, n_truth), persistence_status(name, s), custody_status(name, s, gate_probability)]
    if products is not None:  # oem_file set: can it be written?
        out.append(diagnostic_status(name, "products", products["level"], products["message"], products["values"]))
    return out
