"""``python -m hpgm_ros report IN... --out OUT.html [--updates K,..] [--title T]``.

Writes one self-contained HTML page (plotly, its JavaScript inlined: it opens with no network) of
the JSON documents given: ``experiment --json`` run files (single-target or ``--scenario multi``),
``track --json`` output with its mixture JSON, ``study --json`` documents, in any mix; each becomes
a section (:mod:`hpgm_ros.analysis.report`; what the page shows: docs/REPORT.md).

``--updates`` chooses the updates whose mixture ellipsoids and particle clouds a track report draws
(1-based, negative from the end; default first, middle, last); an experiment run draws the
snapshots it recorded (``experiment --report`` records the first, middle and last update).

Exit codes: 0 written; 2 bad input (unreadable file, not a known document, nothing to report).
"""
from __future__ import annotations

import argparse
import sys


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError("expected comma-separated integers, e.g. 1,8,-1") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the command's options on ``parser``."""
    parser.add_argument("inputs", nargs="+", metavar="IN", help="JSON documents: experiment, track (+ mixture), study")
    parser.add_argument("--out", required=True, metavar="OUT.html", help="the HTML page to write")
    parser.add_argument("--updates", type=_ints, default=None, metavar="K,..",
                        help="updates drawn as clouds and ellipsoids for a track (default: first, middle, last)")
    parser.add_argument("--title", default=None, help="page title")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the draws a track report takes from its mixtures (default 0)")


def report_to(out: str, inputs, *, what: str, command: str | None = None) -> int:
    """Write the report of ``inputs`` (paths or ``(name, document)`` pairs) to ``out`` for the
    ``--report`` option of ``what`` (a command name); prints one line; returns 0, or 2 on failure."""
    from hpgm_ros.analysis.report import write_report

    try:
        info = write_report(inputs, out, command=command)
    except (OSError, ValueError) as exc:
        print(f"python -m hpgm_ros {what}: --report: {exc}", file=sys.stderr)
        return 2
    print(f"report: wrote {info['path']} ({info['figures']} figures, {info['bytes'] / 1e6:.1f} MB)", file=sys.stderr)
    return 0


def run(args: argparse.Namespace) -> int:
    """Read the inputs, write the page; returns the exit code."""
    from hpgm_ros.analysis.report import write_report

    command = " ".join(["python -m hpgm_ros report", *sys.argv[2:]]) if len(sys.argv) > 2 else None
    try:
        info = write_report(args.inputs, args.out, title=args.title, updates=args.updates, seed=args.seed,
                            command=command)
    except (OSError, ValueError) as exc:
        print(f"python -m hpgm_ros report: {exc}", file=sys.stderr)
        return 2
    print(f"report: wrote {info['path']}: {len(info['sections'])} section(s) ({', '.join(info['sections'])}), "
          f"{info['figures']} figures, {info['bytes'] / 1e6:.1f} MB")
    return 0
