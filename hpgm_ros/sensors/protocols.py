"""What the filters, the gate, the CRLB and the scenarios call of an angles (measurement) model.

Three classes implement it: the paper's :class:`~hpgm_ros.sensors.measurements.AzElModel`
(``frames: paper``) and the real sky's :class:`~hpgm_ros.sensors.angles.TopocentricAzElModel`
and :class:`~hpgm_ros.sensors.angles.AstrometricRaDecModel`.  The filter (``Filter(config,
sensor: AnglesModel, dynamics: DynamicsModel)``), :meth:`~hpgm_ros.filters.hpgm.Filter.sensor_for`
and the stages name this Protocol, never a class: a new sensor (a space-based observer, range
rate...) is a new class that implements it (docs/EXTENDING.md).  ``runtime_checkable``:
test/test_protocols.py checks every model class structurally.

Units: states km and km/s in the frame model's inertial frame (GCRS for ``iers``), ``t_s``
seconds from the frame model's epoch, angles rad; ``z`` is the measured pair ``[a, b]`` (az/el or
RA/Dec), the first angle wrapping at 2 pi.
"""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from hpgm_ros.astro.frames import Site
from hpgm_ros.astro.protocols import Frames

__all__ = ["AnglesModel"]


@runtime_checkable
class AnglesModel(Protocol):
    """An angles-only measurement model of inertial states seen from one site.

    Attributes
    ----------
    kind : the angle pair (``azel`` | ``radec``, :data:`hpgm_ros.sensors.measurement.ANGLE_KINDS`).
    site : the observer.
    model : the frame model (:class:`hpgm_ros.astro.protocols.Frames`).
    sigma_rad : the default one-sigma noise per angle, rad.
    """

    # Read-only members (properties), so frozen dataclasses and class attributes implement them.
    @property
    def kind(self) -> str: ...

    @property
    def site(self) -> Site: ...

    @property
    def model(self) -> Frames: ...

    @property
    def sigma_rad(self) -> float: ...

    @property
    def R(self) -> np.ndarray:
        """Noise covariance ``diag(sigma^2, sigma^2)``, rad^2, (2, 2)."""
        ...

    def for_site(self, site: Site | None) -> "AnglesModel":
        """The same model seen from ``site`` (``self`` for None or the own site)."""
        ...

    def for_measurement(self, meas: Any) -> "AnglesModel":
        """:meth:`for_site` of ``meas.site``."""
        ...

    def predict(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Noise-free angles of (6,) / (N, 6) states: (2,) / (N, 2) rad."""
        ...

    def jacobian(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """d(angles)/d(state): (2, 6) / (N, 2, 6)."""
        ...

    def residual(self, z: Any, z_pred: Any) -> np.ndarray:
        """``z - z_pred``, the first angle wrapped to (-pi, pi]."""
        ...

    def site_eci(self, t_s: Any) -> np.ndarray:
        """Site position in the inertial frame, km: (3,) / (N, 3)."""
        ...

    def los_eci(self, z: Any, t_s: Any) -> np.ndarray:
        """Unit inertial line-of-sight vectors of measured angles: (3,) / (N, 3)."""
        ...

    def line_of_sight_args(self, z: Any, sigma_rad: Any, t_s: float) -> tuple:
        """``(a, b, sigma_a, sigma_b, site_eci (3,), rotation (3, 3))`` of the PGM-II line-of-sight proposal."""
        ...

    def eci_from_range_azel(self, range_km: Any, z: Any, t_s: Any) -> np.ndarray:
        """Inertial positions (km) at ``range_km`` along the lines of sight of ``z``."""
        ...
