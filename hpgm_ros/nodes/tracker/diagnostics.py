"""The tracker's ``/diagnostics``: one DiagnosticStatus per concern, rendered from a session status.

Names (``"<node>: <task>"``), keys and levels are the documented ones (docs/NODES.md): tasks
"observations", "filter", "characteristics" (with ``fuse`` only), "truth", "persistence",
"custody", "products" (with ``oem_file`` only), "model" (the model-adequacy monitor,
:mod:`hpgm_ros.tracking.monitor`). Input: a :class:`~hpgm_ros.tracking.session.SessionStatus` plus
what only the node knows (publisher count, truth epochs received, wall clock).
"""
from __future__ import annotations

import math

from hpgm_ros.filters.gating import gate_threshold
from hpgm_ros.nodes.common import TOPIC_CHARACTERISTICS, diagnostic_status
from hpgm_ros.tracking.session import SessionStatus

__all__ = ["rejection_values", "observations_status", "filter_status", "characteristics_status", "truth_status",
           "persistence_status", "custody_status", "model_status", "tracker_statuses"]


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


def truth_status(name: str, s: SessionStatus, n_truth: int, n_refused: int = 0):
    last = s.last
    level, msg = ("WARN", f"{n_refused} truth message(s) refused (size or contract)") if n_refused else \
        ("OK", f"{n_truth} truth epoch(s) received")
    return diagnostic_status(name, "truth", level, msg, {
        "received": n_truth, "refused": n_refused, "last_nees": last.nees if last else math.nan,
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
    elif s.jump_probation:
        level, text = "WARN", f"forward jump on probation: {s.jump_probation}"
    elif c.streak:
        level, text = "WARN", f"{c.streak} unusable observation(s) in a row (custody lost at {max_streak})"
    else:
        level, text = "OK", "tracking" if s.n_updates else "no estimate yet"
    p = gate_probability
    return diagnostic_status(name, "custody", level, text, {
        "custody_resets": c.resets, "unusable_streak": c.streak, "custody_loss_streak": max_streak,
        "gate_probability": p, "gate_threshold_d2": gate_threshold(p) if p > 0 else math.inf,
        "last_gate_d2": s.last_gate_d2, "last_loss": c.last_loss, "jump_pending": s.jump_pending,
        "jump_probation": s.jump_probation, "jump_rollbacks": s.n_rollbacks})


def model_status(name: str, s: SessionStatus):
    """The monitor's last verdict: WARN with its statistic when it is not ``ok`` (``model_mismatch``:
    the dynamics do not explain the innovations, process noise added; ``maneuver``: an abrupt
    innovation, the estimate re-acquired), else OK (saying so when the model has been widened)."""
    v = s.monitor
    if v is None:
        level, msg = "OK", "no update yet"
    elif v.status != "ok":
        level, msg = "WARN", (f"{v.status}: window statistic {v.statistic:.4g} over {v.window_n} update(s) "
                              f"(chi2 {v.dof} dof, p = {v.p_value:.3g}), innovation d2 "
                              + (f"{v.innovation_d2:.4g}" if v.innovation_d2 is not None else "n/a")
                              + (f", drift test p = {v.trend_p_value:.3g}" if v.trend_p_value is not None else "")
                              + (f"; {v.action}" if v.action else ""))
    elif v.q_km2_s3 > 0.0:
        level, msg = "OK", (f"consistent with the widened model (process noise q = {v.q_km2_s3:.3g} km^2/s^3): "
                            f"p = {v.p_value:.3g} over {v.window_n} update(s)")
    else:
        level, msg = "OK", f"consistent: p = {v.p_value:.3g} over {v.window_n} update(s)"
    return diagnostic_status(name, "model", level, msg, {
        "status": v.status if v is not None else "ok",
        "statistic": v.statistic if v is not None else math.nan,
        "p_value": v.p_value if v is not None else math.nan,
        "window_updates": v.window_n if v is not None else 0,
        "innovation_d2": v.innovation_d2 if v is not None and v.innovation_d2 is not None else math.nan,
        "process_noise_km2_s3": v.q_km2_s3 if v is not None else 0.0,
        "action": v.action if v is not None else ""})


def tracker_statuses(name: str, s: SessionStatus, *, n_publishers: int, topic: str, method: str, particles: int,
                     age_s: float, stale_after_s: float, fuse: tuple[str, ...], n_truth: int,
                     gate_probability: float, n_lost: int = 0, n_truth_refused: int = 0,
                     products: dict | None = None) -> list:
    """Every status of one ``/diagnostics`` message, in the published order."""
    out = [observations_status(name, s, n_publishers, topic, n_lost),
           filter_status(name, s, method, particles, age_s, stale_after_s)]
    if fuse:
        out.append(characteristics_status(name, s, fuse))
    out += [truth_status(name, s, n_truth, n_truth_refused), persistence_status(name, s),
            custody_status(name, s, gate_probability), model_status(name, s)]
    if products is not None:  # oem_file set: can it be written?
        out.append(diagnostic_status(name, "products", products["level"], products["message"], products["values"]))
    return out
