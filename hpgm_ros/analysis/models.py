"""A run's models and its filter: :func:`build_models` is the factory of
:mod:`hpgm_ros.scenarios.factory` (frame model x angles x dynamics x force model, with its enums
and the frame-model registry) plus :meth:`TrackingModels.make_filter`.

``track`` (offline, :mod:`hpgm_ros.commands.track`) and the tests build the filter of a run
here; ``experiment`` and the nodes call the same factory, so the models a choice gives are
made in one place (``experiment`` and the nodes still check their own arguments and parameters
first, in their own words).  The parameters and units are those of
:func:`hpgm_ros.scenarios.factory.build_models`.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, fields

from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.scenarios import factory
from hpgm_ros.scenarios.factory import DEFAULT_AMR_M2_PER_KG, FORCE_MODELS, AnglesName, DynamicsName, FramesName

__all__ = ["FRAMES", "ANGLES", "DYNAMICS_NAMES", "FORCE_MODELS", "DEFAULT_AMR_M2_PER_KG", "TrackingModels",
           "build_models"]

FRAMES = FramesName.values()
ANGLES = AnglesName.values()
DYNAMICS_NAMES = DynamicsName.values()


@dataclass(frozen=True)
class TrackingModels(factory.ModelSet):
    """The factory's :class:`~hpgm_ros.scenarios.factory.ModelSet` and the filter of those models."""

    def make_filter(self, config: FilterConfig) -> Filter:
        """The filter of these models (the same class the tracker node and ``experiment`` run)."""
        if self.dynamics is None:
            return Filter(config, self.sensor)
        return Filter(config, self.sensor, dynamics=self.dynamics)


@functools.wraps(factory.build_models, assigned=())  # its signature (inspect, help)
def build_models(**kwargs) -> TrackingModels:
    """:func:`hpgm_ros.scenarios.factory.build_models` (same keywords), as :class:`TrackingModels`."""
    chosen = factory.build_models(**kwargs)
    return TrackingModels(**{f.name: getattr(chosen, f.name) for f in fields(chosen)})
