"""The readers' caps as command-line options (``track``, ``tdm play``): bytes and observations per file.

Defaults: :data:`hpgm_ros.fileio.DEFAULT_MAX_BYTES` (64 MiB) and
:data:`hpgm_ros.formats.records.DEFAULT_MAX_OBSERVATIONS` (100,000); a file over either is refused
(``too_large`` / ``too_many_observations``, exit 2) rather than read into memory and tracked for
hours. docs/RELIABILITY.md, "Files".
"""
from __future__ import annotations

import argparse

from hpgm_ros.fileio import DEFAULT_MAX_BYTES
from hpgm_ros.formats.records import DEFAULT_MAX_OBSERVATIONS

__all__ = ["add_input_limit_arguments", "input_limits"]


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {text[:40]!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected an integer > 0, got {v}")
    return v


def add_input_limit_arguments(parser: argparse.ArgumentParser) -> None:
    """``--max-input-bytes B`` and ``--max-input-observations N`` (per input file)."""
    parser.add_argument("--max-input-bytes", type=_positive_int, default=DEFAULT_MAX_BYTES, metavar="B",
                        help=f"refuse an input file larger than B bytes (default {DEFAULT_MAX_BYTES}, 64 MiB)")
    parser.add_argument("--max-input-observations", type=_positive_int, default=DEFAULT_MAX_OBSERVATIONS, metavar="N",
                        help=f"refuse an input file with more than N observations (default {DEFAULT_MAX_OBSERVATIONS})")


def input_limits(args: argparse.Namespace) -> dict:
    """The ``max_bytes`` / ``max_observations`` keywords of ``read_observations`` from parsed options."""
    return {"max_bytes": int(getattr(args, "max_input_bytes", DEFAULT_MAX_BYTES)),
            "max_observations": int(getattr(args, "max_input_observations", DEFAULT_MAX_OBSERVATIONS))}
