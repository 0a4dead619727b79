"""``python -m hpgm_ros track FILE... --oem OUT.oem [--opm OUT.opm] [--truth-oem TRUTH.oem] [--json]``.

Tracks one object offline over the observations of one or more files (CCSDS TDM, KVN or XML; MPC
ADES, PSV or XML; chosen by content, :func:`hpgm_ros.formats.read_observations`), merged in epoch
order (several sites allowed), through **one** :class:`~hpgm_ros.tracking.session.TrackingSession`,
the loop the ``tracker`` node runs (epoch order, duplicates, the gate and custody policy), with the
filter of :func:`hpgm_ros.analysis.models.build_models` (frames, angles and dynamics from one
factory). No rclpy.

Steps:

1. Read every file with the site table ``--sites`` (a JSON or YAML object mapping a station name as
   it appears in ``PARTICIPANT_1`` / ``stn`` to ``{lat_deg, lon_deg, h_m}``, WGS-84) and
   ``--sigma-arcsec`` where the file gives no uncertainty. A malformed file prints
   ``file:line: reason`` and exits 2; refused observations of a half-good file are counted by reason.
2. The frame epoch (``t_s = 0``, UTC): ``--epoch``, else for ``--frames iers`` the first observation's
   epoch floored to 1 us, for ``--frames paper`` the authors' epoch (the paper frames' geometry
   depends on it: a file simulated in them must be tracked with the epoch it was simulated with).
3. The measurements (``t_s`` = SI seconds from the frame epoch) go through the session; every
   update with a posterior is recorded: epoch (the observation's exact UTC epoch), the moment-matched
   mean (km, km/s) and covariance (km**2, km**2/s, km**2/s**2), the full mixture.
4. Products: ``--oem`` (a state and a ``COVARIANCE`` block at every update epoch; ``REF_FRAME``
   ``GCRF`` (``--ref-frame``), ``CENTER_NAME = EARTH``, ``TIME_SYSTEM = UTC``), the mixture JSON beside
   it (``--mixture``, default ``OUT.mixture.json``, schema ``hpgm_ros.mixture/1``) and with ``--opm``
   an OPM of the last update.

``--json`` prints one JSON line at the end (:data:`JSON_KEYS`): ``n_observations`` (in the files,
read + refused), ``n_used`` (observations fused into an estimate), ``n_rejected`` (by reason: the
files' reasons and the session's: gate, old, numerical, duplicate, ...), ``final_epoch_utc``,
``final_mean_gcrs_km`` (6), ``final_std_gcrs`` (6, square roots of the covariance diagonal),
``consistent_with`` (null unless ``--truth-oem``: then ``{"nees", "hpd_level", "consistent", ...}``
of that truth at the final epoch; ``consistent`` = NEES <= 22.46 and HPD level <= 0.999).

Randomness: ``--seed K`` is the one parent of the run's streams
(:func:`hpgm_ros.astro.random.run_streams`): the filter draws from ``filter``, the truth metrics
from ``metrics``; the same file, options and seed give the same products bit for bit.

Exit codes: 0 done; 1 no usable observation (nothing written, the JSON still printed); 2 bad input
(unreadable or malformed file, bad site table, unsupported options).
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
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC
from hpgm_ros.astro.random import run_streams
from hpgm_ros.filters.hpgm import DEFAULT_METHOD, METHODS, FilterConfig
from hpgm_ros.filters.metrics import is_consistent
from hpgm_ros.fileio import check_target
from hpgm_ros.formats import FormatError, load_sites, merge, read_observations, to_measurements
from hpgm_ros.formats.limits import add_input_limit_arguments, input_limits
from hpgm_ros.formats.odm import read_oem, write_mixture_json, write_oem, write_opm
from hpgm_ros.formats.utc import UtcEpoch, epoch_of
from hpgm_ros.analysis.models import DYNAMICS_NAMES, FRAMES, build_models
from hpgm_ros.tracking.session import SessionConfig, TrackingSession

__all__ = ["JSON_KEYS", "TrackRun", "track_observations", "truth_table", "parse_epoch_arg", "add_arguments", "run"]

#: Keys of the ``--json`` line (the contract; more may follow them).
JSON_KEYS = ("n_observations", "n_used", "n_rejected", "final_epoch_utc", "final_mean_gcrs_km", "final_std_gcrs",
             "consistent_with")
#: Largest distance between an update epoch and the truth OEM epoch used for it, s.
TRUTH_MATCH_S = 1e-3
_QUIET = logging.getLogger("hpgm_ros.track.session")


@dataclass
class TrackRun:
    """What :func:`track_observations` produced: per update with a posterior, its exact UTC
    ``epochs``, ``means`` (M, 6) km, km/s, ``covs`` (M, 6, 6), ``mixtures``, ``nees`` / ``hpd``
    (NaN without a truth); ``n_used``; the session's refusals by reason; the models' description."""

    epochs: list = field(default_factory=list)
    means: list = field(default_factory=list)
    covs: list = field(default_factory=list)
    mixtures: list = field(default_factory=list)
    nees: list = field(default_factory=list)
    hpd: list = field(default_factory=list)
    n_used: int = 0
    rejected: Counter = field(default_factory=Counter)
    models: dict = field(default_factory=dict)


def truth_table(path) -> tuple[list[UtcEpoch], np.ndarray, str]:
    """Epochs, states (M, 6) km, km/s and REF_FRAME of a truth OEM (all segments, epoch order)."""
    segs = read_oem(path)
    rows = sorted(((e, s) for seg in segs for e, s in zip(seg.epochs, seg.states_km)), key=lambda r: r[0])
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


def track_observations(observations, *, frames: str, epoch_utc, dynamics: str, particles: int, seed: int,
                       method: str = DEFAULT_METHOD, sigma_rad: float = 1.5 * ARCSEC_RAD, truth_at=None,
                       session_config: SessionConfig | None = None, log=None) -> TrackRun:
    """Run one :class:`TrackingSession` over ``observations`` (:class:`~hpgm_ros.formats.records.Observation`,
    epoch order) with the filter of :func:`build_models`; ``truth_at(UtcEpoch) -> (6,) | None`` adds
    NEES and HPD per update. ``epoch_utc``: aware datetime of ``t_s = 0``."""
    obs = list(observations)
    if not obs:
        return TrackRun()
    if frames == "paper" and any(o.kind != "azel" for o in obs):
        raise ValueError("RA/Dec observations need --frames iers (the paper frames track az/el)")
    models = build_models(frames=frames, epoch_utc=epoch_utc, site=obs[0].site, sigma_rad=sigma_rad,
                          angles=obs[0].kind, dynamics=dynamics)
    filt = models.make_filter(FilterConfig(method=method, n_particles=int(particles)))
    streams = run_streams(int(seed))
    cfg = session_config or SessionConfig()
    session = TrackingSession(filt, streams["filter"], config=cfg,
                              metrics_rng=streams["metrics"] if truth_at is not None else None,
                              log=log if log is not None else _QUIET, epoch_unix_s=models.epoch_utc.timestamp())
    frame_epoch = epoch_of(models.epoch_utc)
    ms = to_measurements(obs, frame_epoch)
    epoch_at = {}  # stamp (Unix s, as submitted) -> the observation's exact UTC epoch
    for o, m in zip(obs, ms):
        epoch_at.setdefault(session.epoch_unix_s + m.t_s, o.epoch_utc)
    out = TrackRun(models=models.describe())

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
            out.epochs.append(e)
            out.means.append(np.asarray(rec.mean, dtype=float))
            out.covs.append(np.asarray(rec.cov, dtype=float))
            out.mixtures.append(r.state.mixture)
            out.nees.append(float(rec.nees))
            out.hpd.append(float(rec.truth_hpd))
        status = session.status()
    finally:
        session.close()
    out.n_used = int(status.n_updates)
    out.rejected.update({k: v for k, v in status.rejected.items() if v})
    if status.n_duplicates:
        out.rejected["duplicate"] += status.n_duplicates
    return out


# ------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("files", nargs="+", metavar="FILE", help="observation files (TDM KVN/XML, ADES PSV/XML)")
    parser.add_argument("--sites", default=None, metavar="SITES",
                        help="site table: JSON or YAML object {station: {lat_deg, lon_deg, h_m}} (WGS-84); "
                             "overlays the built-in MPC codes")
    parser.add_argument("--sigma-arcsec", type=float, default=1.5, metavar="S",
                        help="one-sigma noise per angle where the file gives none, arcsec (default 1.5)")
    parser.add_argument("--dynamics", choices=DYNAMICS_NAMES, default=None,
                        help="filter dynamics (default: ephemeris with --frames iers, cr3bp with paper)")
    parser.add_argument("--frames", choices=FRAMES, default="iers",
                        help="frame model: iers (the real sky, default) or paper (the paper's simulation)")
    parser.add_argument("--epoch", default=None, metavar="ISO",
                        help="UTC of t = 0 (default: iers the first observation floored to 1 us; paper the "
                             "authors' 2024-05-03T02:41:15Z)")
    parser.add_argument("--particles", type=int, default=FilterConfig().n_particles, metavar="N",
                        help=f"filter particles (default {FilterConfig().n_particles})")
    parser.add_argument("--seed", type=int, default=0, metavar="K", help="the run's seed (default 0)")
    parser.add_argument("--method", choices=METHODS, default=DEFAULT_METHOD,
                        help=f"filter method (default {DEFAULT_METHOD}; the paper's H-PGM is hpgm)")
    parser.add_argument("--oem", required=True, metavar="OUT.oem", help="OEM to write (state + covariance per update)")
    parser.add_argument("--opm", default=None, metavar="OUT.opm", help="also write an OPM of the last update")
    parser.add_argument("--mixture", default=None, metavar="OUT.json",
                        help="mixture JSON to write (default: the OEM's name with .mixture.json)")
    parser.add_argument("--ref-frame", choices=("GCRF", "EME2000", "ICRF"), default="GCRF",
                        help="REF_FRAME written in the OEM/OPM (default GCRF)")
    parser.add_argument("--truth-oem", default=None, metavar="TRUTH.oem",
                        help="truth OEM (EARTH centre, same frame): NEES and HPD level at the final epoch")
    parser.add_argument("--json", action="store_true", help="print one JSON line at the end")
    add_input_limit_arguments(parser)
    parser.add_argument("--report", metavar="OUT.html", default=None,
                        help="also write the HTML report of the track (docs/REPORT.md)")


def _fail(text: str, code: int = 2) -> int:
    print(f"python -m hpgm_ros track: {text}", file=sys.stderr)
    return code


def _floats(a) -> list:
    return [float(v) if math.isfinite(float(v)) else None for v in np.asarray(a, dtype=float).reshape(-1)]


def _object_name(obs) -> str:
    name = next((o.object_id for o in obs if o.object_id), "UNKNOWN")
    name = re.sub(r"[^A-Za-z0-9_.\-+ ()/]", "_", name.strip())[:80]
    return name or "UNKNOWN"


def run(args: argparse.Namespace) -> int:
    """Read, track, write; returns the exit code (module docstring)."""
    if not (math.isfinite(args.sigma_arcsec) and args.sigma_arcsec > 0):
        return _fail(f"--sigma-arcsec must be > 0, got {args.sigma_arcsec}")
    if args.particles < 100:
        return _fail(f"--particles must be >= 100, got {args.particles}")
    if args.seed < 0:
        return _fail(f"--seed must be >= 0, got {args.seed}")
    mixture_out = args.mixture or str(pathlib.Path(args.oem).with_suffix(".mixture.json"))
    try:  # the products are written through hpgm_ros.fileio: refuse a link or FIFO there now, not after the run
        for out in (args.oem, mixture_out, args.opm):
            if out:
                check_target(out)
    except OSError as exc:
        return _fail(f"output: {exc}")
    dynamics = args.dynamics or ("ephemeris" if args.frames == "iers" else "cr3bp")
    try:
        sites = load_sites(args.sites) if args.sites else None
    except (OSError, ValueError) as exc:
        return _fail(f"--sites: {exc}")
    sigma_rad = args.sigma_arcsec * ARCSEC_RAD
    results = []
    for f in args.files:
        try:
            results.append(read_observations(f, sites=sites, sigma_rad=sigma_rad, require=False,
                                             **input_limits(args)))
        except FormatError as exc:
            print(str(exc), file=sys.stderr)
            return 2
        except OSError as exc:
            return _fail(f"{f}: {exc.strerror or exc}")
    obs = merge(*results)
    rejected: Counter = Counter()
    for r in results:
        rejected.update(r.rejected)
    n_obs = sum(r.summary()["n_observations"] for r in results)
    truth_at, truth_frame = None, None
    if args.truth_oem:
        try:
            t_epochs, t_states, truth_frame = truth_table(args.truth_oem)
        except (OSError, ValueError) as exc:  # FormatError is a ValueError
            return _fail(f"--truth-oem: {exc}")
        truth_at = _truth_lookup(t_epochs, t_states)
    try:
        epoch = _epoch(args, obs)
    except ValueError as exc:
        return _fail(str(exc))
    run_ = TrackRun()
    if obs:
        try:
            run_ = track_observations(obs, frames=args.frames, epoch_utc=epoch, dynamics=dynamics,
                                      particles=args.particles, seed=args.seed, method=args.method,
                                      sigma_rad=sigma_rad, truth_at=truth_at)
        except ValueError as exc:
            return _fail(str(exc))
    rejected.update(run_.rejected)
    doc = {"n_observations": int(n_obs), "n_used": int(run_.n_used), "n_rejected": dict(sorted(rejected.items())),
           "final_epoch_utc": None, "final_mean_gcrs_km": None, "final_std_gcrs": None, "consistent_with": None,
           "files": [r.summary() for r in results], "models": run_.models, "n_updates": len(run_.epochs),
           "oem": None, "mixture": None, "opm": None}
    if not run_.epochs:
        if args.json:
            print(json.dumps(doc))
        return _fail("no usable observation (nothing written)", 1) if not args.json else 1
    name = _object_name(obs)
    comments = [f"hpgm_ros track: {args.method}, {args.particles} particles, seed {args.seed}, frames "
                f"{args.frames}, dynamics {dynamics}", "state and covariance: moment-matched mixture posterior "
                "at each update epoch; full mixture in the hpgm_ros.mixture/1 JSON beside this file"]
    if args.frames == "paper":
        comments.append("frames paper: the paper's GMST-only ECI (no precession/nutation), not a realised GCRF")
    mixture_path = args.mixture or str(pathlib.Path(args.oem).with_suffix(".mixture.json"))
    try:
        write_oem(run_.epochs, np.array(run_.means), run_.covs, args.oem, object_name=name, object_id=name,
                  ref_frame=args.ref_frame, comments=comments)
        write_mixture_json(run_.epochs, run_.mixtures, mixture_path, object_name=name, object_id=name,
                           ref_frame=args.ref_frame)
        if args.opm:
            write_opm(run_.epochs[-1], run_.means[-1], run_.covs[-1], args.opm, object_name=name, object_id=name,
                      ref_frame=args.ref_frame, comments=comments)
    except OSError as exc:
        return _fail(f"writing the products: {exc}")
    final_cov = run_.covs[-1]
    doc.update(final_epoch_utc=str(run_.epochs[-1]), final_mean_gcrs_km=_floats(run_.means[-1]),
               final_std_gcrs=_floats(np.sqrt(np.clip(np.diag(final_cov), 0.0, None))),
               oem=args.oem, mixture=mixture_path, opm=args.opm)
    if truth_at is not None:
        nees, hpd = run_.nees[-1], run_.hpd[-1]
        have = math.isfinite(nees)
        doc["consistent_with"] = {"truth_oem": args.truth_oem, "truth_ref_frame": truth_frame,
                                  "epoch_utc": str(run_.epochs[-1]), "nees": nees if have else None,
                                  "hpd_level": hpd if math.isfinite(hpd) else None,
                                  "consistent": bool(is_consistent(nees, hpd)) if have else None,
                                  "n_epochs_with_truth": int(sum(math.isfinite(v) for v in run_.nees)),
                                  "n_epochs_nees_le_22.46": int(sum(v <= 22.46 for v in run_.nees if math.isfinite(v)))}
        if not have:
            doc["consistent_with"]["error"] = f"the truth OEM has no state within {TRUTH_MATCH_S} s of the final epoch"
    if args.json:
        print(json.dumps(doc))
    else:
        std = doc["final_std_gcrs"]
        print(f"track: {doc['n_used']} of {n_obs} observation(s) used, {len(run_.epochs)} update(s); final "
              f"{doc['final_epoch_utc']}: sigma pos [{', '.join(f'{v:.4g}' for v in std[:3])}] km, vel "
              f"[{', '.join(f'{v:.4g}' for v in std[3:])}] km/s; wrote {args.oem}, {mixture_path}"
              + (f", {args.opm}" if args.opm else ""))
        if doc["n_rejected"]:
            print(f"  rejected: {doc['n_rejected']}")
        if doc["consistent_with"] is not None:
            print(f"  truth: {doc['consistent_with']}")
    if args.report:
        from hpgm_ros.commands.report import report_to
        return report_to(args.report, [("track", doc)], what="track")
    return 0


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
