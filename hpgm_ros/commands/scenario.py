"""``python -m hpgm_ros scenario NAME [--json] [--seed K] [--noise-arcsec S] [--epoch ISO]
[--frames paper|iers] [--dynamics cr3bp|ephemeris] [--angles azel|radec] [--clutter-rate R]``.

Builds one of the paper's scenarios (:func:`hpgm_ros.scenarios.paper.build_scenario`) and prints
either its JSON summary (one object, the contract of :meth:`Scenario.summary`) or a short
human-readable report with the observation table (UTC, azimuth/elevation in degrees).  Without
the real-sky flags (``--frames paper --dynamics cr3bp``, the defaults) the output is the paper's,
unchanged; ``--frames iers`` carries the trajectory into the real sky at ``--epoch``
(:mod:`hpgm_ros.scenarios.realsky`) and adds per observation ``utc``, ``truth_gcrs_km``,
``ra_rad``, ``dec_rad`` and the noiseless ``*_true_rad``, and at the top ``moon_gcrs_km``,
``frames``, ``dynamics``, ``ephemeris``.
``multi`` is the multi-object, multi-site scenario (:func:`hpgm_ros.scenarios.multi.
build_multi_scenario`): its JSON is the labelled truth of :meth:`MultiScenario.summary`;
``--clutter-rate`` (false detections per true one) and ``--fov-deg`` apply to it only.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from hpgm_ros.scenarios.multi import build_multi_scenario
from hpgm_ros.scenarios.paper import SCENARIO_NAMES, build_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("name", choices=SCENARIO_NAMES + ("multi",),
                        help="paper scenario (section 5, Examples 1-3), or multi (3 objects, 2 sites)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--seed", type=int, default=0, help="seed of the schedule and noise streams (default 0)")
    parser.add_argument("--noise-arcsec", type=float, default=1.5,
                        help="one-sigma noise per angle, arcsec (default 1.5; 0 = noiseless)")
    parser.add_argument("--clutter-rate", type=float, default=0.0,
                        help="multi only: mean false detections per true detection (default 0)")
    parser.add_argument("--fov-deg", type=float, default=1.0,
                        help="multi only: half-width of the clutter field of view around each object, deg (default 1)")
    add_realsky_arguments(parser)


def add_realsky_arguments(parser: argparse.ArgumentParser, *, dynamics_help: str | None = None,
                          epoch_example: str = "2027-03-01T00:00:00Z") -> None:
    """``--epoch --frames --dynamics --angles`` (shared with the experiment command, whose
    ``--dynamics`` is the filter's: ``dynamics_help``)."""
    parser.add_argument("--epoch", default=None,
                        help=f"UTC of t = 0, ISO 8601 (e.g. {epoch_example}); default the authors' "
                             "2024-05-03T02:41:15Z")
    parser.add_argument("--frames", choices=("paper", "iers"), default="paper",
                        help="paper: the paper's simulated sky (default); iers: the real sky (IERS Earth "
                             "orientation, DE421 Sun and Moon, night-only visibility)")
    parser.add_argument("--dynamics", choices=("cr3bp", "ephemeris"), default="cr3bp",
                        help=dynamics_help or "truth dynamics: cr3bp (default) or ephemeris (Earth, Moon, Sun on "
                                              "DE421; needs --frames iers)")
    parser.add_argument("--angles", choices=("azel", "radec"), default="azel",
                        help="angle pair the observations hold: azel (default) or radec (astrometric; "
                             "needs --frames iers)")


def _text(sc, d: dict) -> str:
    period = "n/a" if d["period_days"] is None else f"{d['period_days']:.4f} d"
    closure = "n/a" if d["closure_error"] is None else f"{d['closure_error']:.2e}"
    lines = [
        f"scenario {d['name']}: epoch {d['epoch_utc']}, site {d['site']['lat_deg']:.6f} deg N, "
        f"{d['site']['lon_deg']:.6f} deg E, {d['site']['h_m']:.1f} m",
        f"  period {period}, Jacobi {d['jacobi_initial']:.9f} (max drift {d['jacobi_max_drift']:.1e}), "
        f"closure {closure}",
        f"  horizon {d['horizon_days']:.3f} d, first pass {d['first_pass_hours']:.2f} h, "
        f"{d['n_observations']} observations, max gap {d['max_gap_hours']:.2f} h, "
        f"noise {d['noise_arcsec']:g} arcsec, seed {d['seed']}",
    ]
    for a, b in d["blackouts_s"]:
        lines.append(f"  tasking blackout {a / 3600:.1f} h - {b / 3600:.1f} h")
    if "frames" in d:
        lines.append(f"  frames {d['frames']}, dynamics {d['dynamics']}, ephemeris {d['ephemeris']}, "
                     f"observations hold {d['angles']}")
        lines.append(f"  {'#':>3}  {'UTC':<23} {'t (h)':>9} {'az (deg)':>12} {'el (deg)':>11} "
                     f"{'ra (deg)':>12} {'dec (deg)':>11}")
        for k, o in enumerate(d["observations"], start=1):
            lines.append(f"  {k:>3}  {o['utc'][:19]:<23} {o['t_s'] / 3600:9.3f} {math.degrees(o['az_rad']):12.6f} "
                         f"{math.degrees(o['el_rad']):11.6f} {math.degrees(o['ra_rad']):12.6f} "
                         f"{math.degrees(o['dec_rad']):11.6f}")
        return "\n".join(lines)
    lines.append(f"  {'#':>3}  {'UTC':<23} {'t (h)':>9} {'az (deg)':>12} {'el (deg)':>11}")
    for k, o in enumerate(sc.observations, start=1):
        utc = sc.utc(o.t_s).strftime("%Y-%m-%d %H:%M:%S")
        lines.append(f"  {k:>3}  {utc:<23} {o.t_s / 3600:9.3f} {math.degrees(o.az_rad):12.6f} "
                     f"{math.degrees(o.el_rad):11.6f}")
    return "\n".join(lines)


def _multi_text(d: dict) -> str:
    lines = [f"scenario multi: epoch {d['epoch_utc']}, {len(d['objects'])} objects, sites "
             + ", ".join(f"{k} ({v['lat_deg']:.2f}, {v['lon_deg']:.2f}, {v['h_m']:.0f} m)" for k, v in d["sites"].items()),
             f"  horizon {d['horizon_s'] / 3600:.2f} h, cadence {d['cadence_s'] / 60:g} min, {d['n_batches']} batches, "
             f"{d['n_observations']} observations ({d['n_false']} false), clutter rate {d['clutter_rate']:g}, "
             f"seed {d['seed']}"]
    for k, v in d["objects"].items():
        first = "-" if v["first_detection_s"] is None else f"{v['first_detection_s'] / 3600:.2f} h"
        lines.append(f"  {k:<10} {v['n_detections']:>3} detections, first at {first}")
    lines.append(f"  {'#':>3} {'t (h)':>7} {'site':<16} labels")
    for b in d["batches"]:
        labs = " ".join("-" if o["label"] is None else o["label"] for o in b["observations"])
        lines.append(f"  {b['index']:>3} {b['t_s'] / 3600:7.3f} {b['site']:<16} {labs}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Build the scenario and print it; returns the exit code."""
    if args.name == "multi":
        try:
            d = build_multi_scenario(seed=args.seed, noise_arcsec=args.noise_arcsec, clutter_rate=args.clutter_rate,
                                     fov_half_width_deg=args.fov_deg).summary()
        except ValueError as exc:
            print(f"python -m hpgm_ros scenario: {exc}", file=sys.stderr)
            return 2
        print(json.dumps(d) if args.json else _multi_text(d))
        return 0
    try:
        sc = build_scenario(args.name, seed=args.seed, noise_arcsec=args.noise_arcsec,
                            epoch_utc=args.epoch, frames=args.frames, dynamics=args.dynamics,
                            angles=args.angles)
    except (ValueError, RuntimeError) as exc:
        print(f"python -m hpgm_ros scenario: {exc}", file=sys.stderr)
        return 2
    d = sc.summary()
    print(json.dumps(d) if args.json else _text(sc, d))
    return 0
