"""``python -m hpgm_ros scenario NAME [--json] [--seed K] [--noise-arcsec S]``.

Builds one of the paper's scenarios (:func:`hpgm_ros.scenarios.paper.build_scenario`) and prints
either its JSON summary (one object, the contract of :meth:`Scenario.summary`) or a short
human-readable report with the observation table (UTC, azimuth/elevation in degrees).
"""
from __future__ import annotations

import argparse
import json
import math
import sys

from hpgm_ros.scenarios.paper import SCENARIO_NAMES, build_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("name", choices=SCENARIO_NAMES, help="paper scenario (section 5, Examples 1-3)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--seed", type=int, default=0, help="seed of the schedule and noise streams (default 0)")
    parser.add_argument("--noise-arcsec", type=float, default=1.5,
                        help="one-sigma noise per angle, arcsec (default 1.5; 0 = noiseless)")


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
    lines.append(f"  {'#':>3}  {'UTC':<23} {'t (h)':>9} {'az (deg)':>12} {'el (deg)':>11}")
    for k, o in enumerate(sc.observations, start=1):
        utc = sc.utc(o.t_s).strftime("%Y-%m-%d %H:%M:%S")
        lines.append(f"  {k:>3}  {utc:<23} {o.t_s / 3600:9.3f} {math.degrees(o.az_rad):12.6f} "
                     f"{math.degrees(o.el_rad):11.6f}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Build the scenario and print it; returns the exit code."""
    try:
        sc = build_scenario(args.name, seed=args.seed, noise_arcsec=args.noise_arcsec)
    except ValueError as exc:
        print(f"python -m hpgm_ros scenario: {exc}", file=sys.stderr)
        return 2
    d = sc.summary()
    print(json.dumps(d) if args.json else _text(sc, d))
    return 0
