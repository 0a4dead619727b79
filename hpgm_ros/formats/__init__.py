"""Standard data formats in and out (issue 12): observations from CCSDS TDM and MPC ADES files,
orbit products to CCSDS OEM/OPM (and the full mixture to a documented JSON beside them).

A core layer: imports :mod:`hpgm_ros.astro`, :mod:`hpgm_ros.sensors` and :mod:`hpgm_ros.filters`
only; no rclpy. Readers return :class:`~hpgm_ros.formats.records.ReadResult` (observations with
exact UTC epochs, plus the refused ones counted by reason); :func:`to_measurements` makes the
project's :class:`~hpgm_ros.sensors.measurement.AnglesMeasurement` from them for a frame epoch.
"""
import pathlib
import re

from hpgm_ros.formats.records import (DEFAULT_MAX_BYTES, DEFAULT_MAX_OBSERVATIONS, FormatError, Observation, ReadResult,
                                      check_observation_count, merge, precheck_observation_count, read_source_text,
                                      split_lines, to_measurements)
from hpgm_ros.formats.sites import MPC_SITES, load_sites, site_table
from hpgm_ros.formats.utc import UtcEpoch, parse_epoch
from hpgm_ros.formats.tdm import read_tdm, read_tdm_text, write_tdm
from hpgm_ros.formats.ades import read_ades, read_ades_text
from hpgm_ros.formats.odm import OemAppender, read_mixture_json, read_oem, write_mixture_json, write_oem, write_opm

__all__ = ["FormatError", "Observation", "ReadResult", "merge", "to_measurements", "MPC_SITES", "load_sites",
           "site_table", "UtcEpoch", "parse_epoch", "read_observations", "read_tdm", "read_tdm_text", "write_tdm",
           "read_ades", "read_ades_text", "OemAppender", "read_mixture_json", "read_oem", "write_mixture_json",
           "write_oem", "write_opm"]


def read_observations(path, *, max_bytes: int = DEFAULT_MAX_BYTES, max_observations: int | None = DEFAULT_MAX_OBSERVATIONS,
                      **kw) -> ReadResult:
    """Read any supported observation file, chosen by content: TDM (KVN or XML) or ADES (PSV or XML).

    Keywords are those of :func:`hpgm_ros.formats.tdm.read_tdm_text` (``sites``, ``sigma_rad``,
    ``strict``, ``require``). The file is read by :func:`~hpgm_ros.formats.records.read_source_text`
    (a regular file of at most ``max_bytes`` bytes, else :class:`FormatError` ``not_regular_file`` /
    ``too_large``); more than ``max_observations`` observations (None: no cap) raise
    ``too_many_observations``.
    """
    p = pathlib.Path(path)
    text = read_source_text(p, max_bytes)
    precheck_observation_count(text, max_observations, str(p))
    return check_observation_count(_read_text(text, p, **kw), max_observations)


def _read_text(text: str, p: pathlib.Path, **kw) -> ReadResult:
    head = text.lstrip()[:4096]
    first = split_lines(head)[0] if head else ""
    if first.startswith("CCSDS_TDM_VERS") or (head.startswith("<") and re.search(r"<(\w+:)?tdm\b", head, re.ASCII)):
        return read_tdm_text(text, source=str(p), **kw)
    if first.startswith(("#", "!")) or "|" in first or (head.startswith("<") and re.search(r"<(\w+:)?ades\b", head, re.ASCII)):
        return read_ades_text(text, source=str(p), **kw)
    raise FormatError("unknown_format", "neither a TDM (CCSDS_TDM_VERS / <tdm>) nor an ADES file (PSV or <ades>)",
                      1, str(p))
