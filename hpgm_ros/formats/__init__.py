"""Standard data formats in and out (issue 12): observations from CCSDS TDM and MPC ADES files,
orbit products to CCSDS OEM/OPM (and the full mixture to a documented JSON beside them).

A core layer: imports :mod:`hpgm_ros.astro`, :mod:`hpgm_ros.sensors` and :mod:`hpgm_ros.filters`
only; no rclpy. Readers return :class:`~hpgm_ros.formats.records.ReadResult` (observations with
exact UTC epochs, plus the refused ones counted by reason); :func:`to_measurements` makes the
project's :class:`~hpgm_ros.sensors.measurement.AnglesMeasurement` from them for a frame epoch.
"""
import pathlib
import re

from hpgm_ros.formats.records import FormatError, Observation, ReadResult, merge, to_measurements
from hpgm_ros.formats.sites import MPC_SITES, load_sites, site_table
from hpgm_ros.formats.utc import UtcEpoch, parse_epoch
from hpgm_ros.formats.tdm import read_tdm, read_tdm_text, write_tdm
from hpgm_ros.formats.ades import read_ades, read_ades_text
from hpgm_ros.formats.odm import OemAppender, read_mixture_json, read_oem, write_mixture_json, write_oem, write_opm

__all__ = ["FormatError", "Observation", "ReadResult", "merge", "to_measurements", "MPC_SITES", "load_sites",
           "site_table", "UtcEpoch", "parse_epoch", "read_observations", "read_tdm", "read_tdm_text", "write_tdm",
           "read_ades", "read_ades_text", "OemAppender", "read_mixture_json", "read_oem", "write_mixture_json",
           "write_oem", "write_opm"]


def read_observations(path, **kw) -> ReadResult:
    """Read any supported observation file, chosen by content: TDM (KVN or XML) or ADES (PSV or XML).

    Keywords are those of :func:`hpgm_ros.formats.tdm.read_tdm_text` (``sites``, ``sigma_rad``,
    ``strict``, ``require``).
    """
    p = pathlib.Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError("not_text", f"not UTF-8 text: {exc}", None, str(p)) from None
    head = text.lstrip()[:4096]
    first = head.splitlines()[0] if head else ""
    if first.startswith("CCSDS_TDM_VERS") or (head.startswith("<") and re.search(r"<(\w+:)?tdm\b", head)):
        return read_tdm_text(text, source=str(p), **kw)
    if first.startswith(("#", "!")) or "|" in first or (head.startswith("<") and re.search(r"<(\w+:)?ades\b", head)):
        return read_ades_text(text, source=str(p), **kw)
    raise FormatError("unknown_format", "neither a TDM (CCSDS_TDM_VERS / <tdm>) nor an ADES file (PSV or <ades>)",
                      1, str(p))
