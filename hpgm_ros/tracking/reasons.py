"""Reason codes of the tracking session's refusals (the tables; no message types, no rclpy).

Every refused observation is counted under exactly one of :data:`OBSERVATION_REASONS`, every
refused set of characteristic bounds under one of :data:`BOUNDS_REASONS`; what each means is
documented in :mod:`hpgm_ros.nodes.validation` (which classifies the message layer's errors into
these codes) and docs/NODES.md, "Validation, gating and custody". The session itself decides
``old``, ``gap``, ``gated``, ``numerical`` (observations), ``missing`` and ``inconsistent``
(bounds).
"""
from __future__ import annotations

__all__ = ["OBSERVATION_REASONS", "BOUNDS_REASONS"]

OBSERVATION_REASONS = ("nonfinite", "elevation", "azimuth", "sigma", "frame", "site", "epoch", "contract", "old",
                       "gap", "gated", "numerical")
BOUNDS_REASONS = ("order", "quantity", "units", "frame", "missing", "inconsistent", "contract")
