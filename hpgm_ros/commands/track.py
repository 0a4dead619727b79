"""``python -m hpgm_ros track FILE... [--oem OUT.oem] [--opm OUT.opm] [--predict FILE...] [--json]``.

Tracks one object offline over the observations of one or more files (CCSDS TDM, KVN or XML; MPC
ADES, PSV or XML; the MPC 80-column format where the readers have it; chosen by content,
:func:`hpgm_ros.formats.read_observations`), merged in epoch order (several sites allowed), through
**one** :class:`~hpgm_ros.tracking.session.TrackingSession`, the loop the ``tracker`` node runs
(epoch order, duplicates, the gate and custody policy, with the node's defaults: gate probability
0.9999, ``custody_loss_streak`` 3, ``max_gap_s`` 30 days), with the filter of
:func:`hpgm_ros.analysis.models.build_models` (frames, angles, dynamics and force model from one
factory); then a batch least-squares fit over the whole arc from the filter's final posterior
(:func:`hpgm_ros.analysis.orbit_fit.fit_orbit`: differential correction with outlier rejection and
re-admission, the fit's own residual and consistency checks). No rclpy. docs/TRACKING_REAL.md
shows it on real astrometry.

Steps:

1. Read every file with the site table ``--sites`` (a JSON or YAML object mapping a station name as
   it appears in ``PARTICIPANT_1`` / ``stn`` to ``{lat_deg, lon_deg, h_m}``, WGS-84; MPC codes of the
   built-in table need none) and ``--sigma-arcsec`` where the file gives no uncertainty. A
   malformed file prints ``file:line: reason`` and exits 2; refused observations of a half-good
   file are counted by reason.
2. The frame epoch (``t_s = 0``, UTC): ``--epoch``, else for ``--frames iers`` the first observation's
   epoch floored to 1 us, for ``--frames paper`` the authors' epoch (the paper frames' geometry
   depends on it: a file simulated in them must be tracked with the epoch it was simulated with).
3. The measurements (``t_s`` = SI seconds from the frame epoch) go through the session; every
   update with a posterior is recorded: epoch (the observation's exact UTC epoch), the moment-matched
   mean (km, km/s) and covariance (km**2, km**2/s, km**2/s**2), the full mixture.
4. The batch fit over the arc of the filter's last update (arcs split at gaps longer than
   ``--max-gap-s``; the observations of other arcs are refused as ``gap``, never integrated across),
   at the epoch of the arc's last observation, started from every component of the filter's final
   mixture; its residuals for every observation; ``--predict`` files: the predicted angles of each
   of their observations, with 1-sigma from the fit's covariance, and observed minus predicted.
5. Products (each optional): ``--oem`` (the filter's state and a ``COVARIANCE`` block at every update
   epoch: the filter's moment-matched posterior plus the consider parameters' share, the
   uncertainty of the forces the filter's dynamics omit, through its own sensitivity at that
   update (:func:`add_consider_shares`; a ``COMMENT`` says formal or formal+consider);
   ``REF_FRAME`` ``GCRF`` (``--ref-frame``), ``CENTER_NAME = EARTH``, ``TIME_SYSTEM = UTC``), the
   mixture JSON beside it (``--mixture``, default ``OUT.mixture.json``, schema ``hpgm_ros.mixture/1``;
   each component's covariance with the same share added, ``consider_cov`` per epoch),
   ``--opm`` an OPM of the last update (with the share). Each goes through the writers of
   :mod:`hpgm_ros.formats.odm`; without ``--oem`` nothing is written. The final estimate's
   residuals: ``--residuals-ades`` (ADES PSV: ``resRA``, ``resDec``, ``selAst``, ``sigRA``,
   ``sigDec``) and ``--residuals-mpc`` (an MPEC-style listing), :mod:`hpgm_ros.formats.residuals`.

``--json`` prints one JSON object on one line at the end (:data:`JSON_KEYS` and :data:`FIT_KEYS`):

* the filter's account: ``n_observations`` (in the files, read + refused), ``n_rejected`` (by reason:
  the files' reasons and the session's: gate, old, numerical, duplicate, ...), ``n_updates``,
  ``final_epoch_utc``, ``final_mean_gcrs_km`` (6), ``final_std_gcrs`` (6) of the last update (the
  OEM's last state and covariance: with the consider share), ``final_std_gcrs_formal`` (the filter's
  own), ``update_covariance`` (``{basis: "formal" | "formal+consider", consider: [{name, sigma,
  units}], n_updates, n_with_consider, note}``: what every per-update covariance of the products
  carries, :func:`add_consider_shares`), ``consistent_with`` (null unless ``--truth-oem``:
  ``{"nees", "hpd_level", "consistent", "nees_with_consider", ...}`` of that truth at the last update;
  ``nees`` and ``consistent`` (NEES <= 22.46 and HPD level <= 0.999) of the filter's own posterior,
  ``nees_with_consider`` under the published covariance);
* the batch fit's: ``n_used`` (observations used by the final fit; the filter's updates when no
  batch fit ran), ``n_refused`` (the observations it did not use, by reason: the files' reasons,
  ``duplicate``, ``gap``, ``outlier``), ``rms_arcsec`` ``{ra_cosdec, dec}`` of the used residuals,
  ``residuals`` (every observation read, epoch order: ``utc``, ``stn``, ``kind``,
  ``dra_cosdec_arcsec`` and ``ddec_arcsec`` (observed minus computed; for az/el observations the
  same keys hold ``daz cos(el)`` and ``del``), ``sigma_ra_cosdec_arcsec``, ``sigma_dec_arcsec`` (the
  weights used), ``d2`` (normalised, two angles), ``used``, ``reason``), ``final`` ``{utc,
  state_gcrs_km (6), cov_gcrs (6x6, km and km/s), std_gcrs}`` (``utc`` the fit epoch),
  ``amr`` ``{value_m2_per_kg, sigma}`` with ``--estimate-amr``, ``fit`` (chi2, dof, threshold,
  passes, ``consider``: the force-model parameters whose uncertainty ``cov_gcrs`` carries, each
  ``{name, sigma, units}``, ...), ``fit_ok`` and ``fit_problems`` (the failed checks, in words),
  ``residuals_ades`` / ``residuals_mpc`` (the paths written, or null),
  ``final_consistent_with`` (with ``--truth-oem``: the truth's NEES under the batch fit, when the
  truth OEM has the fit epoch), ``predictions`` (``--predict``: ``utc``, ``stn``, ``kind``,
  ``ra_deg``, ``dec_deg`` (predicted; az/el for az/el observations), ``sigma_ra_cosdec_arcsec``,
  ``sigma_dec_arcsec`` (1-sigma of the prediction, from the fit's covariance only),
  ``dra_cosdec_arcsec``, ``ddec_arcsec`` (observed minus predicted), ``d2`` (normalised with the
  prediction's and the observation's covariance));
* ``span_cache``: the Moon/Sun span-fit cache of the process (:func:`hpgm_ros.astro.ephemeris.span_cache_info`:
  ``hits``, ``misses``, ``evictions``, ``not_stored``, ``size``, ``max_size``, ``bytes``, ``max_bytes``);
* the filter's model-adequacy monitor (:mod:`hpgm_ros.tracking.monitor`): ``monitor`` ``{status``
  (``ok`` | ``model_mismatch`` | ``maneuver``, at the last monitored update), ``statistic``,
  ``p_value``, ``n_model_mismatch``, ``n_maneuver``, ``q_km2_s3``, ``n_noise_withdrawn``, ``events``
  (one per update whose verdict was not ``ok``: ``utc``, ``update``, ``status``, ``statistic``,
  ``p_value``, ``innovation_d2``, ``action``), ``withdrawals`` (the same fields, one per update where
  the process noise was withdrawn)``}``.

Randomness: ``--seed K`` is the one parent of the run's streams
(:func:`hpgm_ros.astro.random.run_streams`): the filter draws from ``filter``, the truth metrics
from ``metrics``; the same file, options and seed give the same products bit for bit.

Exit codes: 0 done; 1 no usable observation (nothing written, the JSON still printed); 2 bad input
(unreadable or malformed file, bad site table, unsupported options); 3 the fit failed its own
checks (``fit_ok`` false; the products are written, the JSON printed, the reasons on stderr).
"""
from __future__ import annotations

import argparse
import bisect
import json
import logging
import math
import pathlib
import re
import sys
import textwrap
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hpgm_ros.analysis import models as _models
from hpgm_ros.analysis.models import DYNAMICS_NAMES, FRAMES, build_models
from hpgm_ros.analysis.orbit_fit import OrbitFit, OrbitFitConfig, arc_of, fit_orbit, predict_angles, residuals_of
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.astro.random import run_streams
from hpgm_ros.fileio import check_target
from hpgm_ros.filters.hpgm import DEFAULT_METHOD, METHODS, FilterConfig
from hpgm_ros.filters.metrics import is_consistent
from hpgm_ros.formats import FormatError, load_sites, merge, read_observations, to_measurements
from hpgm_ros.formats.limits import add_input_limit_arguments, input_limits
from hpgm_ros.formats.odm import read_oem, write_mixture_json, write_oem, write_opm
from hpgm_ros.formats.residuals import write_residuals_ades, write_residuals_mpc
from hpgm_ros.formats.utc import UtcEpoch, epoch_of
from hpgm_ros.scenarios.factory import FRAMES_DEFINITIONS, FramesName
from hpgm_ros.tracking.custody import CustodyConfig
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

__all__ = ["JSON_KEYS", "FIT_KEYS", "TrackRun", "track_observations", "consider_covariance", "add_consider_shares",
           "truth_table", "parse_epoch_arg",
           "add_arguments", "run", "TRACK_PARTICLES", "GATE_PROBABILITY", "CUSTODY_LOSS_STREAK", "MAX_GAP_S", "FORCE_MODELS"]

#: Keys of the ``--json`` object (the filter's contract; more follow them).
JSON_KEYS = ("n_observations", "n_used", "n_rejected", "final_epoch_utc", "final_mean_gcrs_km", "final_std_gcrs",
             "consistent_with")
#: Keys of the batch fit in the ``--json`` object (``amr`` only with ``--estimate-amr``, ``predictions``
#: only with ``--predict``).
FIT_KEYS = ("n_refused", "rms_arcsec", "residuals", "final", "fit_ok", "fit_problems", "fit")
#: The ``tracker`` node's defaults (nodes/tracker/parameters.py: ``filter.gate_probability``,
#: ``custody_loss_streak``, ``max_gap_s``), so an offline run refuses what the node refuses;
#: test_track_fit.py checks they agree.
GATE_PROBABILITY = 0.9999
CUSTODY_LOSS_STREAK = 3
MAX_GAP_S = 2.592e6
#: Default particles of ``track`` (the node's default is FilterConfig's 20,000): the batch fit over
#: the arc decides the final estimate and starts from the filter's mixture, and most of the run's
#: time is the refinement of that mixture over the history, which does not depend on the particles
#: (docs/TRACKING_REAL.md, "Run time": the Chang'e 5-T1 fit is the same at 1000 and 5000 particles).
TRACK_PARTICLES = 5000
#: Force models (``build_models(force_model=...)``; point-mass = the DE421 Earth, Moon and Sun).
FORCE_MODELS = _models.FORCE_MODELS
#: The filter's own default sigma (its sensor's), rad, where no --sigma-arcsec is given.
FILTER_SIGMA_RAD = 1.5 * ARCSEC_RAD
#: Largest distance between an update epoch and the truth OEM epoch used for it, s.
TRUTH_MATCH_S = 1e-3
_QUIET = logging.getLogger("hpgm_ros.track.session")


@dataclass
class TrackRun:
    """What :func:`track_observations` produced: per update with a posterior, its exact UTC
    ``epochs``, ``means`` (M, 6) km, km/s, ``covs`` (M, 6, 6), ``mixtures``, ``nees`` / ``hpd``
    (NaN without a truth); ``n_used``; the session's refusals by reason; the models' description;
    ``filter`` (the filter that ran: its dynamics and measurement models serve the batch fit) and
    ``frame_epoch`` (UtcEpoch of ``t_s = 0``)."""

    epochs: list = field(default_factory=list)
    means: list = field(default_factory=list)
    covs: list = field(default_factory=list)
    mixtures: list = field(default_factory=list)
    nees: list = field(default_factory=list)
    hpd: list = field(default_factory=list)
    n_used: int = 0
    rejected: Counter = field(default_factory=Counter)
    models: dict = field(default_factory=dict)
    filter: object = None
    frame_epoch: object = None
    #: the session's model-adequacy monitor at the end (``TrackingSession.monitor_status``) and its
    #: alarms: one ``{utc, update, status, statistic, p_value, innovation_d2, action}`` per update not ``ok``
    monitor: dict | None = None
    monitor_events: list = field(default_factory=list)
    monitor_withdrawals: list = field(default_factory=list)
    #: per update, the observations the filter had fused (``FilterState.history``: None when the
    #: method keeps none) and whether older ones were folded into a prior (``history_prior``)
    histories: list = field(default_factory=list)
    history_folded: list = field(default_factory=list)
    #: per update, the consider parameters' share (6, 6) of its covariance (:func:`add_consider_shares`;
    #: None where it could not be computed) and the parameters (``{name, sigma, units}`` each)
    consider_covs: list = field(default_factory=list)
    consider: list = field(default_factory=list)
    #: per update, :attr:`StepInfo.refined` (the history refit accepted / refused / None: not a refit
    #: stage) and its ``refine_reason``
    refined: list = field(default_factory=list)

    def published_covs(self) -> list:
        """Per update the covariance ``track`` publishes (OEM, OPM, ``final_std_gcrs``): the filter's
        moment-matched posterior plus the consider share where there is one."""
        if not self.consider_covs:
            return list(self.covs)
        return [c if s is None else c + s for c, s in zip(self.covs, self.consider_covs, strict=True)]

    def basis(self) -> dict:
        """The ``update_covariance`` JSON object: which covariance the per-update products carry."""
        n = len(self.covs)
        with_share = sum(1 for s in self.consider_covs if s is not None) if self.consider else 0
        folded = sum(1 for f, s in zip(self.history_folded, self.consider_covs, strict=False) if f and s is not None)
        if not self.consider:
            basis, note = "formal", ("no consider parameter: the force model has J2 and the AMR is given (or the "
                                     "dynamics have neither force, the CR3BP)")
        elif with_share == n:
            basis, note = "formal+consider", "every update carries the consider parameters' share"
        else:
            basis = "formal+consider" if with_share else "formal"
            note = (f"{n - with_share} of {n} update(s) formal only (no observation history kept by the method, or "
                    "the propagation through it failed): their covariance lacks the omitted forces' uncertainty")
        if folded:
            note += (f"; at {folded} update(s) the share is over the observations still in the filter's history "
                     "(older ones were folded into its prior)")
        return {"basis": basis, "consider": list(self.consider), "n_updates": n, "n_with_consider": int(with_share),
                "note": note}


def truth_table(path) -> tuple[list[UtcEpoch], np.ndarray, str]:
    """Epochs, states (M, 6) km, km/s and REF_FRAME of a truth OEM (all segments, epoch order)."""
    segs = read_oem(path)
    rows = sorted(((e, s) for seg in segs for e, s in zip(seg.epochs, seg.states_km, strict=False)), key=lambda r: r[0])
    for seg in segs:
        if seg.metadata.get("CENTER_NAME", "").upper() != "EARTH":
            raise ValueError(f"{path}: truth CENTER_NAME {seg.metadata.get('CENTER_NAME')!r} is not EARTH")
    frames = {seg.metadata.get("REF_FRAME", "") for seg in segs}
    return [r[0] for r in rows], np.array([r[1] for r in rows], dtype=float).reshape(-1, 6), ",".join(sorted(frames))


def _truth_lookup(epochs: list[UtcEpoch], states: np.ndarray):
    keys = [e.tai_ns for e in epochs]

    def at(e: UtcEpoch) -> np.ndarray | None:
        i = bisect.bisect_left(keys, e.tai_ns)
        best = min((j for j in (i - 1, i) if 0 <= j < len(keys)), key=lambda j: abs(keys[j] - e.tai_ns), default=None)
        if best is None or abs(keys[best] - e.tai_ns) > TRUTH_MATCH_S * 1e9:
            return None
        return states[best]
    return at


def _build(frames, epoch_utc, site, sigma_rad, angles, dynamics, force_model, amr):
    """:func:`build_models` with the force model (an AMR only for a preset with SRP)."""
    return build_models(frames=frames, epoch_utc=epoch_utc, site=site, sigma_rad=sigma_rad, angles=angles,
                        dynamics=dynamics, force_model=force_model, amr_m2_per_kg=amr)


def track_observations(observations, *, frames: str, epoch_utc, dynamics: str, particles: int, seed: int,
                       method: str = DEFAULT_METHOD, sigma_rad: float = 1.5 * ARCSEC_RAD, truth_at=None,
                       session_config: SessionConfig | None = None, log=None,
                       gate_probability: float = GATE_PROBABILITY, force_model: str = "point-mass",
                       amr_m2_per_kg: float | None = None) -> TrackRun:
    """Run one :class:`TrackingSession` over ``observations`` (:class:`~hpgm_ros.formats.records.Observation`,
    epoch order) with the filter of :func:`build_models`; ``truth_at(UtcEpoch) -> (6,) | None`` adds
    NEES and HPD per update. ``epoch_utc``: aware datetime of ``t_s = 0``. The session's policies
    default to the tracker node's (:data:`GATE_PROBABILITY`, :data:`CUSTODY_LOSS_STREAK`,
    :data:`MAX_GAP_S`)."""
    obs = list(observations)
    if not obs:
        return TrackRun()
    if frames == "paper" and any(o.kind != "azel" for o in obs):
        raise ValueError("RA/Dec observations need --frames iers (the paper frames track az/el)")
    models = _build(frames, epoch_utc, obs[0].site, sigma_rad, obs[0].kind, dynamics, force_model, amr_m2_per_kg)
    filt = models.make_filter(FilterConfig(method=method, n_particles=int(particles),
                                           gate_probability=float(gate_probability)))
    streams = run_streams(int(seed))
    cfg = session_config or SessionConfig(custody=CustodyConfig(max_streak=CUSTODY_LOSS_STREAK, max_gap_s=MAX_GAP_S))
    session = TrackingSession(filt, streams["filter"], config=cfg,
                              metrics_rng=streams["metrics"] if truth_at is not None else None,
                              log=log if log is not None else _QUIET, epoch_unix_s=models.epoch_utc.timestamp())
    frame_epoch = epoch_of(models.epoch_utc)
    ms = to_measurements(obs, frame_epoch)
    epoch_at = {}  # stamp (Unix s, as submitted) -> the observation's exact UTC epoch
    for o, m in zip(obs, ms, strict=False):
        epoch_at.setdefault(session.epoch_unix_s + m.t_s, o.epoch_utc)
    out = TrackRun(models=models.describe(), filter=filt, frame_epoch=frame_epoch)

    def truth_of(stamp: float):
        return None if truth_at is None else truth_at(epoch_at[stamp])

    try:
        for r in session.run(ms, truth_at=truth_of if truth_at is not None else None):
            if r.outcome == "failed":
                out.rejected["failed"] += 1
            if r.record is None:
                continue
            e = epoch_at[r.stamp_unix_s]
            if out.epochs and e <= out.epochs[-1]:  # a restart from the prior at an earlier epoch
                out.rejected["not_increasing"] += 1
                continue
            rec = r.record
            if r.monitor is not None and (r.monitor.status != "ok" or r.monitor.noise_withdrawn):
                mj = r.monitor.as_json()
                entry = {"utc": str(e), "update": int(r.info.index) if r.info is not None else None,
                         **{k: mj[k] for k in ("status", "statistic", "p_value", "innovation_d2", "action")}}
                # alarms only in events (as before); a withdrawal is not an alarm
                (out.monitor_events if r.monitor.status != "ok" else out.monitor_withdrawals).append(entry)
            out.epochs.append(e)
            out.means.append(np.asarray(rec.mean, dtype=float))
            out.covs.append(np.asarray(rec.cov, dtype=float))
            out.mixtures.append(r.state.mixture)
            keeps = bool(getattr(getattr(filt, "schedule", None), "keeps_history", False))
            out.histories.append(tuple(r.state.history) if keeps else None)
            out.history_folded.append(getattr(r.state, "history_prior", None) is not None)
            out.refined.append((None, "") if r.info is None else (r.info.refined, r.info.refine_reason))
            out.nees.append(float(rec.nees))
            out.hpd.append(float(rec.truth_hpd))
        status = session.status()
        out.monitor = session.monitor_status()
    finally:
        session.close()
    out.n_used = int(status.n_updates)
    out.rejected.update({k: v for k, v in status.rejected.items() if v})
    if status.n_duplicates:
        out.rejected["duplicate"] += status.n_duplicates
    return out


# ------------------------------------------------------------------------------------ batch fit
def _duplicates(obs) -> np.ndarray:
    """bool (M,): an observation repeating an earlier one (same epoch, station, kind and angles)."""
    seen, out = set(), np.zeros(len(obs), bool)
    for i, o in enumerate(obs):
        key = (o.epoch_utc, o.station, o.kind, o.z_rad.tobytes())
        out[i] = key in seen
        seen.add(key)
    return out


def batch_fit(run_: TrackRun, obs, *, max_gap_s: float, estimate_amr: bool = False, amr: float | None = None,
              consider_amr_sigma: float | None = None):
    """The batch fit of the arc of the filter's last update (module docstring, step 4).

    Returns ``(fit, ms, reasons)``: the :class:`OrbitFit` (None when the filter has no posterior),
    the measurements of ``obs`` and per observation why it was not eligible ("" eligible,
    "duplicate", "gap")."""
    filt = run_.filter
    ms = to_measurements(obs, run_.frame_epoch)
    t = np.array([m.t_s for m in ms])
    t_last = run_.epochs[-1].seconds_since(run_.frame_epoch)
    dup = _duplicates(obs)
    in_arc = arc_of(t, t_last, max_gap_s)
    reasons = ["duplicate" if d else ("" if a else "gap") for d, a in zip(dup, in_arc, strict=False)]
    eligible = ~dup & in_arc
    t_fit = float(t[eligible].max())
    mix = run_.mixtures[-1]
    starts = np.asarray(mix.means, dtype=float).reshape(-1, 6)
    dyn = filt.dynamics
    rtol, atol = filt.config.rtol, filt.config.atol
    if t_fit != t_last:
        p = propagate_eci(starts, t_last, t_fit, dyn, rtol=rtol, atol=atol)
        starts = p.states_eci[p.ok] if p.ok.any() else starts
    # every observation up to the fit epoch (the eligible ones are fitted; the rest get residuals)
    upto = t <= t_fit
    sigma_time = np.array([float(getattr(o, "sigma_time_s", 0.0) or 0.0) for o in obs])
    order = np.flatnonzero(upto)
    fit = fit_orbit(starts, t_fit, [ms[i] for i in order], filt.sensor, dynamics=dyn, model_for=filt.sensor_for,
                    rtol=rtol, atol=atol, sigma_time_s=sigma_time[order], eligible=eligible[order],
                    amr=amr, estimate_amr=estimate_amr, consider_amr_sigma=consider_amr_sigma)
    return fit, ms, reasons, order


def _arcsec(v) -> float | None:
    v = float(v)
    return v / ARCSEC_RAD if math.isfinite(v) else None


def _later_residuals(fit: OrbitFit, filt, ms, later, res, sig, d2) -> None:
    """Residuals (into ``res``, ``d2``) of the observations after the fit epoch (other arcs), by prediction."""
    if not later.size:
        return
    z, _, ok = predict_angles(fit, [ms[i] for i in later], dynamics=fit.dynamics, model_for=filt.sensor_for,
                              rtol=filt.config.rtol, atol=filt.config.atol)
    for k, i in enumerate(later):
        if ok[k]:
            res[i] = filt.sensor.residual(ms[i].z, z[k])
            d2[i] = float(np.sum((res[i] / sig[i]) ** 2))


def add_consider_shares(run_: TrackRun, *, amr_sigma: float) -> None:
    """Fill ``run_.consider_covs`` and ``run_.consider``: the consider parameters' share of every
    update's covariance (module docstring, step 5; docs/TRACKING_REAL.md). The parameters are those
    of the filter's own dynamics (:func:`~hpgm_ros.analysis.orbit_fit.consider_models`: the AMR with
    1-sigma ``amr_sigma`` m^2/kg, 0 for a given ``--amr``; J2 when the force model omits it; the
    filter estimates neither, also with ``--estimate-amr``); each update's share is its own
    sensitivity ``S = P G^T c`` over the observations it had fused, at its epoch, never above the
    batch response of those observations where ``P`` is wider than their information
    (:func:`~hpgm_ros.analysis.orbit_fit.consider_share`)."""
    from hpgm_ros.analysis.orbit_fit import Consider, consider_models, consider_share

    filt = run_.filter
    run_.consider_covs, run_.consider = [], []
    if filt is None or not run_.covs:
        return
    models = consider_models(filt.dynamics, amr=run_.models.get("amr_m2_per_kg"), amr_sigma=amr_sigma)
    run_.consider = [Consider(name, sigma, np.zeros(6), moved, step).as_dict() for name, sigma, moved, step in models]
    if not models:
        run_.consider_covs = [None] * len(run_.covs)
        return
    cfg = filt.config
    for e, mean, cov, hist in zip(run_.epochs, run_.means, run_.covs, run_.histories, strict=True):
        share = None
        if hist:
            share = consider_share(mean, cov, e.seconds_since(run_.frame_epoch), hist, filt.sensor,
                                   dynamics=filt.dynamics, model_for=filt.sensor_for, rtol=cfg.rtol, atol=cfg.atol,
                                   models=models)
        run_.consider_covs.append(None if share is None else 0.5 * (share + share.T))


def consider_covariance(fit: OrbitFit, t_s: float, *, rtol: float, atol: float) -> np.ndarray | None:
    """The consider parameters' share of a state covariance at ``t_s`` (6, 6), km and km/s: the
    uncertainty of the forces the fit neither estimates nor was given (orbit_fit.py step 6) that
    ``A^-1`` and a filter posterior built on the same dynamics both lack. ``sum sigma^2 d d^T`` with
    ``d = Phi(t_s, t_fit) S - dx/dp`` (the estimate moved by ``S dp`` at the fit epoch, mapped by the
    STM, against the object moved directly by the dynamics; ``d = S`` at the fit epoch). Zeros
    without consider parameters; None when the mapping propagation fails."""
    out = np.zeros((6, 6))
    if not fit.consider:
        return out
    if abs(t_s - fit.t_s) < 1e-6:
        for c in fit.consider:
            out += c.sigma**2 * np.outer(c.sensitivity[:6], c.sensitivity[:6])
        return out
    base = propagate_eci(fit.state[None], fit.t_s, t_s, fit.dynamics, rtol=rtol, atol=atol, stm=True)
    if not base.ok[0]:
        return None
    for c in fit.consider:
        moved = propagate_eci(fit.state[None], fit.t_s, t_s, c.dynamics, rtol=rtol, atol=atol)
        if not moved.ok[0]:
            return None
        d = base.stm_eci[0] @ c.sensitivity[:6] - (moved.states_eci[0] - base.states_eci[0]) / c.step
        out += c.sigma**2 * np.outer(d, d)
    return out


def _final_estimate(run_: TrackRun, fit: OrbitFit):
    """Which estimate is final: the batch fit's, or the filter's last posterior where the batch fit has
    no degree of freedom or a chi2 not quadratic at its covariance's 3-sigma points (then with the
    consider parameters' share added, :func:`consider_covariance`: the filter ran the same dynamics
    and lacks it as ``A^-1`` does). Returns ``(UtcEpoch, state, cov, source, fit_ok, problems,
    warnings)``."""
    e_fit = run_.frame_epoch.plus_seconds(fit.t_s)
    warnings = list(fit.warnings)
    problems = list(fit.problems)
    fit_ok = fit.ok
    if fit.dof <= 0:
        # too few observations for a least-squares check (the initial-orbit regime): the filter's
        # particle posterior is the estimate; what the batch fit could not do is a warning
        warnings += [f"batch fit: {p}" for p in problems]
        problems, fit_ok = [], True
        e_fit, state, cov = run_.epochs[-1], np.asarray(run_.means[-1], float), np.asarray(run_.covs[-1], float)
        source = "filter posterior at the last update (moment-matched mixture): too few observations for a batch fit"
    elif fit.ok and not fit.linear:
        # the residuals fit, but N(x*, A^-1) does not describe the uncertainty (a short arc): the
        # filter's mixture posterior is the final estimate
        e_fit, state, cov = run_.epochs[-1], np.asarray(run_.means[-1], float), np.asarray(run_.covs[-1], float)
        source = ("filter posterior at the last update (moment-matched mixture): the batch fit's chi2 is not "
                  "quadratic at its covariance's 3-sigma points on this arc")
        warnings.append("nonlinear: the batch covariance does not describe this arc's uncertainty (final = the "
                        "filter's posterior; prediction sigmas are the batch fit's linear ones, indicative only)")
    else:
        state, cov = fit.state, fit.cov
        source = "batch least squares over the arc (formal covariance: inverse normal matrix, unscaled)"
        return e_fit, state, cov, source, fit_ok, problems, warnings
    if fit.consider:
        cfg = run_.filter.config
        extra = consider_covariance(fit, e_fit.seconds_since(run_.frame_epoch), rtol=cfg.rtol, atol=cfg.atol)
        if extra is None:
            warnings.append("consider parameters: the propagation from the fit epoch failed; the filter's "
                            "posterior lacks the omitted forces' uncertainty")
        else:
            cov = cov + extra
            source += "; plus the consider parameters' share (" + ", ".join(c.name for c in fit.consider) + ")"
    return e_fit, state, cov, source, fit_ok, problems, warnings


def _fit_document(run_: TrackRun, obs, fit: OrbitFit, ms, reasons, order, file_rejected: Counter,
                  max_gap_s: float):
    """The batch fit's keys of the JSON object (module docstring) and the final estimate
    ``(UtcEpoch, state (6,), cov (6, 6))``."""
    filt = run_.filter
    M = len(obs)
    res = np.full((M, 2), np.nan)
    sig = np.array([o.sigma_rad for o in obs], dtype=float).reshape(M, 2)
    d2 = np.full(M, np.nan)
    used = np.zeros(M, bool)
    why = list(reasons)
    res[order], sig[order], d2[order], used[order] = fit.residual_rad, fit.sigma_rad, fit.d2, fit.used
    for k, i in enumerate(order):
        if fit.reason[k] == "outlier":
            why[i] = "outlier"
    _later_residuals(fit, filt, ms, np.setdiff1d(np.arange(M), order), res, sig, d2)
    e_fit, state, cov, source, fit_ok, problems, warnings = _final_estimate(run_, fit)
    if state is not fit.state:   # the residuals of the final estimate (the fit's used / outlier flags kept)
        kw = dict(dynamics=filt.dynamics, model_for=filt.sensor_for, rtol=filt.config.rtol, atol=filt.config.atol)
        t_final = e_fit.seconds_since(run_.frame_epoch)
        res[order] = residuals_of(state, t_final, [ms[i] for i in order], filt.sensor, **kw)
        d2[order] = np.sum((res[order] / sig[order]) ** 2, axis=1)
    cos2 = np.cos(np.array([o.z_rad[1] for o in obs]))
    rows = []
    for i, o in enumerate(obs):
        rows.append({"utc": str(o.epoch_utc), "stn": o.station, "kind": o.kind,
                     "dra_cosdec_arcsec": _arcsec(res[i, 0] * cos2[i]), "ddec_arcsec": _arcsec(res[i, 1]),
                     "sigma_ra_cosdec_arcsec": _arcsec(sig[i, 0] * cos2[i]), "sigma_dec_arcsec": _arcsec(sig[i, 1]),
                     "d2": float(d2[i]) if math.isfinite(d2[i]) else None, "used": bool(used[i]),
                     "reason": "" if used[i] else (why[i] or "excluded")})
    refused = Counter(file_rejected)
    refused.update(r["reason"] for r in rows if not r["used"])
    u = used & np.all(np.isfinite(res), axis=1)
    rms = ({"ra_cosdec": _arcsec(math.sqrt(np.mean((res[u, 0] * cos2[u]) ** 2))),
            "dec": _arcsec(math.sqrt(np.mean(res[u, 1] ** 2)))} if u.any() else {"ra_cosdec": None, "dec": None})
    final = {"utc": str(e_fit), "state_gcrs_km": _floats(state), "cov_gcrs": [_floats(row) for row in cov],
             "std_gcrs": _floats(np.sqrt(np.clip(np.diag(cov), 0.0, None))), "ref_frame": "GCRS", "source": source}
    doc = {"n_used": fit.n_used, "n_refused": dict(sorted(refused.items())), "rms_arcsec": rms,
           "residuals": rows, "final": final, "fit_ok": fit_ok, "fit_problems": problems,
           "fit_warnings": warnings,
           "fit": {"chi2": fit.chi2, "dof": fit.dof, "chi2_per_dof": fit.chi2_per_dof if fit.dof > 0 else None,
                   "threshold": fit.threshold if math.isfinite(fit.threshold) else None,
                   "fit_probability": 0.999, "outlier_d2": 15.2, "readmit_d2": 9.21, "passes": fit.passes,
                   "iterations": fit.iterations, "converged": fit.converged, "n_outliers": fit.n_outliers,
                   "max_gap_s": max_gap_s, "n_arc": int(sum(1 for r in reasons if r == "")),
                   "linear": fit.linear, "fit_epoch_utc": str(run_.frame_epoch.plus_seconds(fit.t_s)),
                   "consider": [c.as_dict() for c in fit.consider]}}
    if fit.estimate_amr:
        doc["amr"] = {"value_m2_per_kg": fit.amr, "sigma": fit.amr_sigma}
    # the filter's last posterior against the fit, where they share the epoch (information only)
    if abs(run_.epochs[-1].seconds_since(run_.frame_epoch) - fit.t_s) < 1e-6:
        P = np.asarray(run_.covs[-1], dtype=float)
        e = fit.state - np.asarray(run_.means[-1], dtype=float)
        try:
            doc["fit"]["filter_d2"] = float(e @ np.linalg.solve(P, e))
        except np.linalg.LinAlgError:
            doc["fit"]["filter_d2"] = None
    return doc, (e_fit, state, cov)


def _predictions(fit: OrbitFit, run_: TrackRun, pobs) -> list:
    filt = run_.filter
    ms = to_measurements(pobs, run_.frame_epoch)
    z, P, ok = predict_angles(fit, ms, dynamics=fit.dynamics, model_for=filt.sensor_for, rtol=filt.config.rtol,
                              atol=filt.config.atol)
    out = []
    for k, (o, m) in enumerate(zip(pobs, ms, strict=False)):
        row = {"utc": str(o.epoch_utc), "stn": o.station, "kind": o.kind, "ra_deg": None, "dec_deg": None,
               "sigma_ra_cosdec_arcsec": None, "sigma_dec_arcsec": None, "dra_cosdec_arcsec": None,
               "ddec_arcsec": None, "d2": None}
        if ok[k]:
            c = math.cos(z[k, 1])
            r = filt.sensor.residual(m.z, z[k])
            S = P[k] + np.diag(np.asarray(m.sigma_rad, float) ** 2)
            row.update(ra_deg=math.degrees(z[k, 0]) % 360.0, dec_deg=math.degrees(z[k, 1]),
                       sigma_ra_cosdec_arcsec=_arcsec(math.sqrt(max(P[k, 0, 0], 0.0)) * c),
                       sigma_dec_arcsec=_arcsec(math.sqrt(max(P[k, 1, 1], 0.0))),
                       dra_cosdec_arcsec=_arcsec(r[0] * math.cos(m.z[1])), ddec_arcsec=_arcsec(r[1]),
                       d2=float(r @ np.linalg.solve(S, r)))
        out.append(row)
    return out


#: Most rows of a follow-up ephemeris.
MAX_EPHEMERIS_ROWS = 20000


def _ephemeris(fit: OrbitFit, run_: TrackRun, station: str, site, start, end, step_s: float) -> dict:
    """The follow-up ephemeris (``--ephemeris-for``): per epoch, the predicted astrometric RA/Dec, their
    rates (RA*cos(Dec), Dec; arcsec/s, a 1 s difference), 1-sigma (RA*cos(Dec), Dec) from the fit's
    covariance, the elevation and the Sun's, and ``visible`` (elevation > 0, Sun below -12 deg, not
    behind the Moon: :func:`hpgm_ros.sensors.telescope.visibility_masks`)."""
    from hpgm_ros.sensors.measurement import AnglesMeasurement
    from hpgm_ros.sensors.telescope import VisibilityConfig, visibility_masks

    filt = run_.filter
    t0, t1 = start.seconds_since(run_.frame_epoch), end.seconds_since(run_.frame_epoch)
    times = np.arange(t0, t1 + 1e-9, step_s)
    ms = [AnglesMeasurement(float(t), np.zeros(2), np.full(2, FILTER_SIGMA_RAD), kind="radec", site=site)
          for t in times]
    kw = dict(dynamics=fit.dynamics, model_for=filt.sensor_for, rtol=filt.config.rtol, atol=filt.config.atol)
    z, P, ok, states = predict_angles(fit, ms, return_states=True, **kw)
    z1, _, ok1 = predict_angles(fit, [AnglesMeasurement(m.t_s + 1.0, m.z, m.sigma_rad, kind="radec", site=site)
                                      for m in ms], **kw)
    good = ok & ok1
    vis = None
    if good.any():
        vis = visibility_masks(times[good], states[good], site, filt.sensor.model,
                               VisibilityConfig(elevation_mask_deg=0.0, night_only=True, sun_max_elevation_deg=-12.0))
    rows, g = [], 0
    for k, t in enumerate(times):
        row = {"utc": str(run_.frame_epoch.plus_seconds(float(t))), "ra_deg": None, "dec_deg": None,
               "rate_ra_cosdec_arcsec_s": None, "rate_dec_arcsec_s": None, "sigma_ra_cosdec_arcsec": None,
               "sigma_dec_arcsec": None, "elevation_deg": None, "sun_elevation_deg": None, "visible": False}
        if good[k]:
            c = math.cos(z[k, 1])
            d = np.angle(np.exp(1j * (z1[k] - z[k])))
            row.update(ra_deg=math.degrees(z[k, 0]) % 360.0, dec_deg=math.degrees(z[k, 1]),
                       rate_ra_cosdec_arcsec_s=_arcsec(d[0] * c), rate_dec_arcsec_s=_arcsec(d[1]),
                       sigma_ra_cosdec_arcsec=_arcsec(math.sqrt(max(P[k, 0, 0], 0.0)) * c),
                       sigma_dec_arcsec=_arcsec(math.sqrt(max(P[k, 1, 1], 0.0))),
                       elevation_deg=math.degrees(vis.el_rad[g]),
                       sun_elevation_deg=math.degrees(vis.sun_el_rad[g]) if vis.sun_el_rad is not None else None,
                       visible=bool(vis.visible[g]))
            g += 1
        rows.append(row)
    return {"station": station, "site": site.as_dict(), "step_s": step_s, "rows": rows,
            "visible_if": "elevation > 0 deg, Sun elevation < -12 deg, not occulted by the Moon"}


def _print_ephemeris(eph: dict) -> None:
    print(f"ephemeris for {eph['station']} (RA/Dec astrometric ICRF; rates and sigmas RA*cos(Dec), Dec):")
    head = ("UTC", "RA deg", "Dec deg", "RA rate\"/s", "Dec rate\"/s", "sRA\"", "sDec\"", "El deg", "Sun deg")
    print("{:<24} {:>11} {:>10} {:>11} {:>11} {:>9} {:>9} {:>7} {:>7} vis".format(*head))
    for r in eph["rows"]:
        if r["ra_deg"] is None:
            print(f"{r['utc'][:23]:<24} (propagation failed)")
            continue
        print(f"{r['utc'][:23]:<24} {r['ra_deg']:11.6f} {r['dec_deg']:10.6f} {r['rate_ra_cosdec_arcsec_s']:11.4f} "
              f"{r['rate_dec_arcsec_s']:11.4f} {r['sigma_ra_cosdec_arcsec']:9.2f} {r['sigma_dec_arcsec']:9.2f} "
              f"{r['elevation_deg']:7.2f} {r['sun_elevation_deg']:7.2f} {'yes' if r['visible'] else 'no'}")


# ------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="observation files (TDM KVN/XML, ADES PSV/XML, MPC 80-column where supported)")
    parser.add_argument("--sites", default=None, metavar="SITES",
                        help="site table: JSON or YAML object {station: {lat_deg, lon_deg, h_m}} (WGS-84); "
                             "overlays the built-in MPC codes")
    parser.add_argument("--obscodes", default=None, metavar="FILE",
                        help="MPC observatory-code list (ObsCodes.html or plain text) replacing the built-in one")
    parser.add_argument("--sigma-arcsec", type=float, default=None, metavar="S",
                        help="one-sigma noise per angle where the file gives none, arcsec (default: MPC lines the "
                             "veres2017 weighting scheme, other files 1.5)")
    parser.add_argument("--dynamics", choices=DYNAMICS_NAMES, default=None,
                        help="filter dynamics (default: ephemeris with --frames iers, cr3bp with paper)")
    parser.add_argument("--force-model", choices=FORCE_MODELS, default=None,
                        help="forces of the ephemeris dynamics (default point-mass: DE421 Earth, Moon, Sun; j2-srp "
                             "with --amr or --estimate-amr)")
    amr = parser.add_mutually_exclusive_group()
    amr.add_argument("--amr", type=float, default=None, metavar="X",
                     help="area-to-mass ratio for solar radiation pressure, m^2/kg")
    amr.add_argument("--estimate-amr", action="store_true",
                     help="estimate the area-to-mass ratio as a 7th parameter of the batch fit (SRP on)")
    parser.add_argument("--frames", choices=FRAMES, default="iers",
                        help="frame model: iers (the real sky, default) or paper (the paper's simulation)")
    parser.add_argument("--epoch", default=None, metavar="ISO",
                        help="UTC of t = 0 (default: iers the first observation floored to 1 us; paper the "
                             "authors' 2024-05-03T02:41:15Z)")
    parser.add_argument("--particles", type=int, default=TRACK_PARTICLES, metavar="N",
                        help=f"filter particles (default {TRACK_PARTICLES}: the batch fit decides the final estimate; "
                             f"the tracker node's {FilterConfig().n_particles} for the filter alone)")
    parser.add_argument("--seed", type=int, default=0, metavar="K", help="the run's seed (default 0)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"filter method (default {DEFAULT_METHOD}; the paper's H-PGM is hpgm)")
    parser.add_argument("--gate-probability", type=float, default=GATE_PROBABILITY, metavar="P",
                        help=f"innovation gate of the filter (default {GATE_PROBABILITY}, the tracker node's; 0 = off)")
    parser.add_argument("--max-gap-s", type=float, default=MAX_GAP_S, metavar="S",
                        help=f"largest gap crossed, s (default {MAX_GAP_S:g} = 30 days, the tracker node's): the filter "
                             "refuses / restarts after a longer one, the batch fit keeps to one arc")
    parser.add_argument("--oem", default=None, metavar="OUT.oem",
                        help="OEM to write (the filter's state + covariance per update)")
    parser.add_argument("--opm", default=None, metavar="OUT.opm", help="also write an OPM of the last update")
    parser.add_argument("--mixture", default=None, metavar="OUT.json",
                        help="mixture JSON to write (default with --oem: the OEM's name with .mixture.json)")
    parser.add_argument("--ref-frame", choices=("GCRF", "EME2000", "ICRF"), default="GCRF",
                        help="REF_FRAME written in the OEM/OPM (default GCRF)")
    parser.add_argument("--residuals-ades", default=None, metavar="OUT.psv",
                        help="write the final fit's residuals as ADES PSV (resRA, resDec, selAst, sigRA, sigDec)")
    parser.add_argument("--residuals-mpc", default=None, metavar="OUT.txt",
                        help="write the final fit's residuals as an MPC-style listing (date, code, residuals)")
    parser.add_argument("--truth-oem", default=None, metavar="TRUTH.oem",
                        help="truth OEM (EARTH centre, same frame): NEES and HPD level at the final epoch")
    parser.add_argument("--predict", nargs="+", default=None, metavar="FILE",
                        help="observation files to predict from the final fit (angles, 1-sigma, observed - predicted)")
    parser.add_argument("--ephemeris-for", default=None, metavar="STN",
                        help="follow-up ephemeris from the final fit for this station (MPC code or --sites name)")
    parser.add_argument("--from", dest="eph_from", default=None, metavar="ISO", help="ephemeris start, UTC")
    parser.add_argument("--to", dest="eph_to", default=None, metavar="ISO", help="ephemeris end, UTC")
    parser.add_argument("--step", dest="eph_step", type=float, default=600.0, metavar="S",
                        help="ephemeris step, s (default 600)")
    parser.add_argument("--json", action="store_true", help="print one JSON object (one line) at the end")
    add_input_limit_arguments(parser)
    parser.add_argument("--report", metavar="OUT.html", default=None,
                        help="also write the HTML report of the track (docs/REPORT.md)")


def _finite(v):
    """The JSON document with every non-finite float as null (strict JSON has no NaN/Infinity)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    return v


def _fail(text: str, code: int = 2) -> int:
    print(f"python -m hpgm_ros track: {text}", file=sys.stderr)
    return code


def _floats(a) -> list:
    return [float(v) if math.isfinite(float(v)) else None for v in np.asarray(a, dtype=float).reshape(-1)]


def _object_name(obs) -> str:
    name = next((o.object_id for o in obs if o.object_id), "UNKNOWN")
    name = re.sub(r"[^A-Za-z0-9_.\-+ ()/]", "_", name.strip())[:80]
    return name or "UNKNOWN"


def _read_all(files, sites, obscodes, sigma_rad, limits=None):
    """ReadResults of ``files`` (FormatError / OSError propagate); ``limits``: the readers' input caps."""
    kw = dict(limits or {})
    if obscodes is not None:
        kw["obscodes"] = obscodes
    return [read_observations(f, sites=sites, sigma_rad=sigma_rad, require=False, **kw) for f in files]


def _load_obscodes(path):
    try:
        from hpgm_ros.formats.obscodes import load_obscodes
    except ImportError:
        raise ValueError("--obscodes needs the MPC observatory-code reader (hpgm_ros.formats.obscodes), "
                         "not in this version") from None
    return load_obscodes(path)


class _Refused(Exception):
    """A run that cannot go on: ``text`` on stderr, exit ``code`` (2 bad input, 1 nothing usable)."""

    def __init__(self, text: str, code: int = 2):
        super().__init__(text)
        self.text, self.code = text, code


@dataclass
class _Plan:
    """The checked options of one run: outputs, dynamics and force model, ephemeris range, site tables."""

    mixture_out: str | None
    dynamics: str
    force_model: str
    eph_range: tuple | None
    sites: object
    obscodes: object
    sigma_rad: float | None


def _check_numbers(args) -> None:
    """The numeric options' ranges (_Refused with the option's name)."""
    if args.sigma_arcsec is not None and not (math.isfinite(args.sigma_arcsec) and args.sigma_arcsec > 0):
        raise _Refused(f"--sigma-arcsec must be > 0, got {args.sigma_arcsec}")
    if args.particles < 100:
        raise _Refused(f"--particles must be >= 100, got {args.particles}")
    if args.seed < 0:
        raise _Refused(f"--seed must be >= 0, got {args.seed}")
    if not 0.0 <= args.gate_probability < 1.0:
        raise _Refused(f"--gate-probability must lie in [0, 1), got {args.gate_probability}")
    if not (args.max_gap_s > 0):
        raise _Refused(f"--max-gap-s must be > 0, got {args.max_gap_s}")
    if args.amr is not None and not (math.isfinite(args.amr) and args.amr >= 0):
        raise _Refused(f"--amr must be >= 0 m^2/kg, got {args.amr}")


def _outputs(args) -> list:
    """Every product path of the run (None where not asked)."""
    mixture_out = args.mixture or (str(pathlib.Path(args.oem).with_suffix(".mixture.json")) if args.oem else None)
    return [args.oem, mixture_out, args.opm, args.residuals_ades, args.residuals_mpc]


def _check_outputs(args) -> None:
    """The products are written through hpgm_ros.fileio: refuse a link or FIFO there now, not after the run."""
    try:
        for out in _outputs(args):
            if out:
                check_target(out)
    except OSError as exc:
        raise _Refused(f"output: {exc}") from None


def _forces(args) -> tuple[str, str]:
    """(dynamics, force model) of the options: SRP options need the ephemeris dynamics and a -srp preset."""
    dynamics = args.dynamics or FRAMES_DEFINITIONS[FramesName.parse(args.frames, "frames")].default_dynamics.value
    wants_srp = args.estimate_amr or args.amr is not None
    force_model = args.force_model or ("j2-srp" if wants_srp else "point-mass")
    if (wants_srp or force_model != "point-mass") and dynamics != "ephemeris":
        raise _Refused("--force-model / --amr / --estimate-amr need the ephemeris dynamics (--frames iers)")
    if wants_srp and not force_model.endswith("-srp"):
        raise _Refused(f"--amr / --estimate-amr need a force model with solar radiation pressure (j2-srp), not "
                       f"{force_model!r}")
    return dynamics, force_model


def _ephemeris_range(args) -> tuple | None:
    """(start, end) UtcEpoch of ``--ephemeris-for``'s ``--from`` / ``--to`` (None without it)."""
    if args.ephemeris_for is None:
        return None
    if not (args.eph_from and args.eph_to):
        raise _Refused("--ephemeris-for needs --from ISO and --to ISO")
    if not (math.isfinite(args.eph_step) and args.eph_step > 0):
        raise _Refused(f"--step must be > 0 s, got {args.eph_step}")
    try:
        eph_range = (epoch_of(parse_epoch_arg(args.eph_from)), epoch_of(parse_epoch_arg(args.eph_to)))
    except ValueError as exc:
        raise _Refused(f"--from/--to: {exc}") from None
    span = eph_range[1].seconds_since(eph_range[0])
    if span < 0 or span / args.eph_step + 1 > MAX_EPHEMERIS_ROWS:
        raise _Refused(f"--from/--to/--step: need --to after --from and at most {MAX_EPHEMERIS_ROWS} rows")
    return eph_range


def _plan(args) -> _Plan:
    """Check every option before anything runs (module docstring, exit 2)."""
    _check_numbers(args)
    _check_outputs(args)
    dynamics, force_model = _forces(args)
    eph_range = _ephemeris_range(args)
    try:
        sites = load_sites(args.sites) if args.sites else None
    except (OSError, ValueError) as exc:
        raise _Refused(f"--sites: {exc}") from None
    try:
        obscodes = _load_obscodes(args.obscodes) if args.obscodes else None
    except (OSError, ValueError) as exc:
        raise _Refused(f"--obscodes: {exc}") from None
    # None: the files' own sigmas, else the MPC weighting scheme, else 1.5" (the readers' rule)
    sigma_rad = None if args.sigma_arcsec is None else args.sigma_arcsec * ARCSEC_RAD
    return _Plan(mixture_out=_outputs(args)[1], dynamics=dynamics, force_model=force_model, eph_range=eph_range,
                 sites=sites, obscodes=obscodes, sigma_rad=sigma_rad)


class _BadFile(Exception):
    """A malformed input file: its FormatError text goes to stderr as it is (exit 2)."""


def _read_inputs(args, plan: _Plan):
    """ReadResults of the files to track and of the ``--predict`` files."""
    results, predict_results = [], []
    for group, files in ((results, args.files), (predict_results, args.predict or [])):
        for f in files:
            try:
                group.extend(_read_all([f], plan.sites, plan.obscodes, plan.sigma_rad, input_limits(args)))
            except FormatError as exc:
                raise _BadFile(str(exc)) from None
            except OSError as exc:
                raise _Refused(f"{f}: {exc.strerror or exc}") from None
    return results, predict_results


def _truth(args):
    """(truth_at, REF_FRAME) of ``--truth-oem`` ((None, None) without it)."""
    if not args.truth_oem:
        return None, None
    try:
        t_epochs, t_states, truth_frame = truth_table(args.truth_oem)
    except (OSError, ValueError) as exc:  # FormatError is a ValueError
        raise _Refused(f"--truth-oem: {exc}") from None
    return _truth_lookup(t_epochs, t_states), truth_frame


def _filter_run(args, plan: _Plan, obs, epoch, truth_at) -> TrackRun:
    """The filter over ``obs`` (an empty TrackRun without observations). The filter runs with the force
    model (a *-srp preset with --amr, else its default AMR); --estimate-amr fits the AMR in the batch fit."""
    if not obs:
        return TrackRun()
    try:
        return track_observations(obs, frames=args.frames, epoch_utc=epoch, dynamics=plan.dynamics,
                                  particles=args.particles, seed=args.seed, method=args.method,
                                  sigma_rad=FILTER_SIGMA_RAD if plan.sigma_rad is None else plan.sigma_rad,
                                  truth_at=truth_at, gate_probability=args.gate_probability,
                                  session_config=SessionConfig(custody=CustodyConfig(
                                      max_streak=CUSTODY_LOSS_STREAK, max_gap_s=args.max_gap_s)),
                                  force_model=plan.force_model, amr_m2_per_kg=args.amr)
    except ValueError as exc:
        raise _Refused(str(exc)) from None


def _base_document(args, results, run_: TrackRun, rejected: Counter, file_rejected: Counter, n_obs: int) -> dict:
    """The JSON object before the batch fit (module docstring; the fit's keys at their empty values)."""
    doc = {"n_observations": int(n_obs), "n_used": int(run_.n_used), "n_rejected": dict(sorted(rejected.items())),
           "final_epoch_utc": None, "final_mean_gcrs_km": None, "final_std_gcrs": None, "consistent_with": None,
           "files": [r.summary() for r in results], "models": run_.models, "n_updates": len(run_.epochs),
           "oem": None, "mixture": None, "opm": None, "residuals_ades": None, "residuals_mpc": None,
           "n_refused": dict(sorted(file_rejected.items())), "rms_arcsec": {"ra_cosdec": None, "dec": None},
           "residuals": [], "final": None, "fit_ok": False, "fit_problems": [], "fit": None,
           "monitor": None if run_.monitor is None else {**run_.monitor, "events": run_.monitor_events,
                                                         "withdrawals": run_.monitor_withdrawals}}
    if args.predict:
        doc["predictions"] = []
    return doc


def _add_fit(doc: dict, args, plan: _Plan, run_: TrackRun, obs, predict_obs, file_rejected: Counter):
    """The batch fit over the arc, its residuals, predictions and ephemeris into ``doc``; returns the
    final estimate ``(UtcEpoch, state (6,), cov (6, 6))``."""
    try:
        # a given --amr is the user's knowledge: no consider uncertainty on it
        fit, ms, reasons, order = batch_fit(run_, obs, max_gap_s=args.max_gap_s, estimate_amr=args.estimate_amr,
                                            amr=run_.models.get("amr_m2_per_kg"),
                                            consider_amr_sigma=0.0 if args.amr is not None else None)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise _Refused(f"batch fit: {exc}") from None
    fit_doc, final = _fit_document(run_, obs, fit, ms, reasons, order, file_rejected, args.max_gap_s)
    doc.update(fit_doc)
    if args.predict:
        doc["predictions"] = _predictions(fit, run_, predict_obs)
    if plan.eph_range is not None:
        from hpgm_ros.formats.sites import site_lookup

        site, why = site_lookup(plan.sites, plan.obscodes)(args.ephemeris_for)
        if site is None:
            raise _Refused(f"--ephemeris-for: {why[1]}")
        doc["ephemeris"] = _ephemeris(fit, run_, args.ephemeris_for, site, *plan.eph_range, args.eph_step)
    return final


def _write_products(args, plan: _Plan, run_: TrackRun, obs) -> None:
    """``--oem``, the mixture JSON and ``--opm`` of the filter's updates (module docstring, step 5)."""
    name = _object_name(obs)
    comments = [f"hpgm_ros track: {args.method}, {args.particles} particles, seed {args.seed}, frames "
                f"{args.frames}, dynamics {plan.dynamics}, force model {plan.force_model}"
                + (f", AMR {run_.models['amr_m2_per_kg']:g} m^2/kg" if run_.models.get("amr_m2_per_kg") else ""),
                "state and covariance: moment-matched mixture posterior "
                "at each update epoch; full mixture in the hpgm_ros.mixture/1 JSON beside this file",
                *_basis_comments(run_.basis())]
    if args.frames == "paper":
        comments.append("frames paper: the paper's GMST-only ECI (no precession/nutation), not a realised GCRF")
    covs = run_.published_covs()
    try:
        if args.oem:
            write_oem(run_.epochs, np.array(run_.means), covs, args.oem, object_name=name, object_id=name,
                      ref_frame=args.ref_frame, comments=comments)
        if plan.mixture_out:
            write_mixture_json(run_.epochs, run_.mixtures, plan.mixture_out, object_name=name, object_id=name,
                               ref_frame=args.ref_frame, consider_covs=run_.consider_covs or None,
                               covariance_basis=run_.basis())
        if args.opm:
            write_opm(run_.epochs[-1], run_.means[-1], covs[-1], args.opm, object_name=name, object_id=name,
                      ref_frame=args.ref_frame, comments=comments)
    except OSError as exc:
        raise _Refused(f"writing the products: {exc}") from None


def _basis_comments(basis: dict) -> list[str]:
    """The OEM/OPM COMMENT lines saying which covariance the blocks carry (formal or formal+consider)."""
    if not basis["consider"]:
        return [f"covariance basis: formal (the filter's own posterior; {basis['note']})"]
    names = ", ".join(f"{c['name']} 1-sigma {c['sigma']:g} {c['units']}" for c in basis["consider"])
    out = [f"covariance basis: {basis['basis']}: the filter's posterior plus the consider parameters' share "
           f"({names}; Tapley, Schutz and Born 2004, 6.3), each update's own sensitivity over the observations "
           "it had fused"]
    if basis["n_with_consider"] != basis["n_updates"] or "folded" in basis["note"]:
        out.append(f"covariance basis: {basis['note']}")
    # KVN lines stay short (CCSDS 502.0-B-3 caps them at 254 characters): one COMMENT per 100
    return [part for line in out for part in textwrap.wrap(line, 100)]


def _write_residuals(doc: dict, args, plan: _Plan, obs) -> None:
    """``--residuals-ades`` / ``--residuals-mpc``: the final estimate's residuals (RA/Dec observations)."""
    label = f"{plan.force_model} fit at {doc['final']['utc']}" if doc.get("final") else plan.force_model
    try:
        if args.residuals_ades:
            write_residuals_ades(args.residuals_ades, obs, doc["residuals"], orb_id=label)
        if args.residuals_mpc:
            write_residuals_mpc(args.residuals_mpc, obs, doc["residuals"], title=f"{_object_name(obs)}, {label}")
    except OSError as exc:
        raise _Refused(f"writing the residuals: {exc}") from None
    doc.update(residuals_ades=args.residuals_ades, residuals_mpc=args.residuals_mpc)


def _add_filter_final(doc: dict, args, plan: _Plan, run_: TrackRun) -> None:
    """The filter's last update and the products written, into ``doc``."""
    final_cov = run_.published_covs()[-1]
    doc.update(final_epoch_utc=str(run_.epochs[-1]), final_mean_gcrs_km=_floats(run_.means[-1]),
               final_std_gcrs=_floats(np.sqrt(np.clip(np.diag(final_cov), 0.0, None))),
               final_std_gcrs_formal=_floats(np.sqrt(np.clip(np.diag(run_.covs[-1]), 0.0, None))),
               update_covariance=run_.basis(), oem=args.oem, mixture=plan.mixture_out, opm=args.opm)


def _add_truth(doc: dict, args, run_: TrackRun, truth_at, truth_frame, final) -> None:
    """``consistent_with`` (the filter's last update) and ``final_consistent_with`` (the batch fit)."""
    nees, hpd = run_.nees[-1], run_.hpd[-1]
    have = math.isfinite(nees)
    doc["consistent_with"] = {"truth_oem": args.truth_oem, "truth_ref_frame": truth_frame,
                              "epoch_utc": str(run_.epochs[-1]), "nees": nees if have else None,
                              "hpd_level": hpd if math.isfinite(hpd) else None,
                              "consistent": bool(is_consistent(nees, hpd)) if have else None,
                              "n_epochs_with_truth": int(sum(math.isfinite(v) for v in run_.nees)),
                              "n_epochs_nees_le_22.46": int(sum(v <= 22.46 for v in run_.nees if math.isfinite(v)))}
    t_last = truth_at(run_.epochs[-1])
    if have and t_last is not None:   # the same truth under the covariance published (formal + consider)
        e = np.asarray(t_last, float) - np.asarray(run_.means[-1], float)
        try:
            v = float(e @ np.linalg.solve(run_.published_covs()[-1], e))
        except np.linalg.LinAlgError:
            v = math.nan
        doc["consistent_with"]["nees_with_consider"] = v if math.isfinite(v) else None
    if not have:
        doc["consistent_with"]["error"] = f"the truth OEM has no state within {TRUTH_MATCH_S} s of the final epoch"
    f_epoch, f_state, f_cov = final
    truth = truth_at(f_epoch)
    if truth is None or not np.all(np.isfinite(f_cov)):
        return
    e = np.asarray(truth, float) - f_state
    try:
        nees_fit = float(e @ np.linalg.solve(f_cov, e))
    except np.linalg.LinAlgError:
        nees_fit = math.nan
    doc["final_consistent_with"] = {"epoch_utc": doc["final"]["utc"],
                                    "nees": nees_fit if math.isfinite(nees_fit) else None,
                                    "consistent": bool(nees_fit <= 22.46) if math.isfinite(nees_fit) else None}


def _emit(doc: dict, args, code: int, n_obs: int) -> int:
    """Print the JSON object or the text summary, write the report; the exit code."""
    if args.json:
        print(json.dumps(_finite(doc), allow_nan=False))
    else:
        _print_text(doc, n_obs, args, doc.get("mixture"))
        if "ephemeris" in doc:
            _print_ephemeris(doc["ephemeris"])
    if args.report:
        from hpgm_ros.commands.report import report_to

        rc = report_to(args.report, [("track", _finite(doc))], what="track")
        return rc if rc else code
    return code


def run(args: argparse.Namespace) -> int:
    """Read, track, fit, write; returns the exit code (module docstring)."""
    try:
        return _run(args)
    except _BadFile as exc:
        print(str(exc), file=sys.stderr)
        return 2
    except _Refused as exc:
        return _fail(exc.text, exc.code)


def _run(args: argparse.Namespace) -> int:
    plan = _plan(args)
    results, predict_results = _read_inputs(args, plan)
    obs = merge(*results)
    file_rejected: Counter = Counter()
    for r in results:
        file_rejected.update(r.rejected)
    n_obs = sum(r.summary()["n_observations"] for r in results)
    truth_at, truth_frame = _truth(args)
    try:
        epoch = _epoch(args, obs)
    except ValueError as exc:
        raise _Refused(str(exc)) from None
    run_ = _filter_run(args, plan, obs, epoch, truth_at)
    # a given --amr is the user's knowledge: no consider uncertainty on it
    add_consider_shares(run_, amr_sigma=0.0 if args.amr is not None else OrbitFitConfig().consider_amr_sigma)
    rejected = file_rejected + run_.rejected
    doc = _base_document(args, results, run_, rejected, file_rejected, n_obs)
    if not run_.epochs:
        doc["fit_problems"] = ["no usable observation"]
        if args.json:
            print(json.dumps(_finite(doc), allow_nan=False))
            return 1
        raise _Refused("no usable observation (nothing written)", 1)
    final = _add_fit(doc, args, plan, run_, obs, merge(*predict_results), file_rejected)
    _write_products(args, plan, run_, obs)
    _write_residuals(doc, args, plan, obs)
    _add_filter_final(doc, args, plan, run_)
    if truth_at is not None:
        _add_truth(doc, args, run_, truth_at, truth_frame, final)
    from hpgm_ros.astro.ephemeris import span_cache_info

    doc["span_cache"] = span_cache_info()   # the process's Moon/Sun span fits (astro/ephemeris.py)
    code = 0
    if not doc["fit_ok"]:
        code = 3
        print("python -m hpgm_ros track: THE FIT FAILED ITS OWN CHECKS (fit_ok false, exit 3): "
              + "; ".join(doc["fit_problems"]), file=sys.stderr)
    return _emit(doc, args, code, n_obs)


def _g(v, fmt: str = ".4g") -> str:
    return "null" if v is None else format(v, fmt)


def _print_text(doc: dict, n_obs: int, args, mixture_path) -> None:
    std = doc["final_std_gcrs"]
    wrote = [p for p in (args.oem, mixture_path, args.opm) if p]
    print(f"track: filter {doc['n_updates']} update(s) of {n_obs} observation(s); last update "
          f"{doc['final_epoch_utc']}: sigma pos [{', '.join(_g(v) for v in std[:3])}] km, vel "
          f"[{', '.join(_g(v) for v in std[3:])}] km/s" + (f"; wrote {', '.join(wrote)}" if wrote else ""))
    if doc["n_rejected"]:
        print(f"  filter rejected: {doc['n_rejected']}")
    f, rms = doc["final"], doc["rms_arcsec"]
    if f is not None:
        fs = f["std_gcrs"]
        label = f["source"].split(" (")[0]
        print(f"  final ({label}) at {f['utc']}: {doc['n_used']} used, refused {doc['n_refused']}, RMS RA*cos(Dec) "
              f"{rms['ra_cosdec'] if rms['ra_cosdec'] is None else round(rms['ra_cosdec'], 3)}\" Dec "
              f"{rms['dec'] if rms['dec'] is None else round(rms['dec'], 3)}\"; sigma pos "
              f"[{', '.join(_g(v) for v in fs[:3])}] km; fit_ok {doc['fit_ok']}")
        print(f"  state GCRS km, km/s: [{', '.join(_g(v, '.6f') for v in f['state_gcrs_km'])}]")
    if "amr" in doc:
        print(f"  AMR {doc['amr']['value_m2_per_kg']} +- {doc['amr']['sigma']} m^2/kg")
    for p in doc.get("predictions", []):
        print(f"  predict {p['utc']} {p['stn']}: O-C {p['dra_cosdec_arcsec']}\" {p['ddec_arcsec']}\" "
              f"sigma {p['sigma_ra_cosdec_arcsec']}\" {p['sigma_dec_arcsec']}\"")
    if doc["consistent_with"] is not None:
        print(f"  truth: {doc['consistent_with']}")


def parse_epoch_arg(text: str):
    """An ``--epoch`` value (ISO 8601 UTC: ``...Z``, ``...+00:00`` or no zone) -> aware UTC datetime
    (floored to 1 us)."""
    from datetime import datetime, timezone

    t = str(text).strip()
    try:
        return epoch_of(t).to_datetime(leap_second="floor")
    except ValueError:
        pass
    try:
        when = datetime.fromisoformat(t.replace("Z", "+00:00"))
    except ValueError:
        raise ValueError(f"--epoch {text!r} is not ISO 8601 UTC (e.g. 2027-03-01T00:00:00Z)") from None
    return (when if when.tzinfo else when.replace(tzinfo=timezone.utc)).astimezone(timezone.utc)


def _epoch(args, obs):
    """The frame epoch (aware UTC datetime) of ``t = 0`` (module docstring, step 2)."""
    if args.epoch:
        return parse_epoch_arg(args.epoch)
    if args.frames == "paper":
        return AUTHORS_EPOCH_UTC
    if not obs:
        return AUTHORS_EPOCH_UTC
    return obs[0].epoch_utc.to_datetime(leap_second="floor")  # floored to 1 us (23:59:60.x -> 23:59:59.999999)
