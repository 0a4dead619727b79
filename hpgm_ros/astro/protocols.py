"""What the filters, sensors and scenarios call of a frame model and of a dynamics model.

Two worlds implement these seams: the paper's (:class:`~hpgm_ros.astro.frames.FrameModel`, the
CR3BP in its ECI: :class:`~hpgm_ros.astro.propagation.CR3BPModel`) and the real sky's
(:class:`~hpgm_ros.astro.iers_frames.IersFrameModel`; :class:`~hpgm_ros.astro.propagation.MoonFrameCR3BPModel`,
:class:`~hpgm_ros.astro.propagation.EphemerisModel`).  Code above ``astro`` names the Protocols,
never the classes, so a third frame model or dynamics model (a space-based observer's frames,
another force model) is a new class that implements them (docs/EXTENDING.md).  Both are
``runtime_checkable``: ``isinstance(model, Frames)`` checks that the members exist (structural
typing, not inheritance); test/test_protocols.py checks every model class.

Units: states km and km/s in the model's inertial frame ("ECI": GMST-only ECI for ``paper``,
GCRS for ``iers``), nondimensional synodic states (``_nd``), ``t_s`` seconds from the model's
epoch (UTC seconds for ``paper``, SI seconds for ``iers``; TDB seconds for the ephemeris
dynamics), rad.
"""
from __future__ import annotations

from datetime import datetime
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # annotations only (propagation imports frames, which must not import it back)
    from hpgm_ros.astro.constants import SystemConstants
    from hpgm_ros.astro.frames import Site
    from hpgm_ros.astro.propagation import PropagatedParticles

__all__ = ["Frames", "DynamicsModel"]


@runtime_checkable
class Frames(Protocol):
    """A frame model: epoch, inertial frame, Earth orientation, Sun and Moon.

    Attributes
    ----------
    name : the ``frames`` parameter value (``paper`` | ``iers``).
    epoch_utc : timezone-aware UTC instant of ``t_s = 0``.
    constants : the unit system and Earth data (mu, L, T, radii).
    circular_moon : True when the Moon is the CR3BP primary on a circular orbit in this model
        (the synodic frame is rigid, so the CR3BP is exact in it); False for a real Moon.
    has_barycentric_motion : True when the model knows the Earth's barycentric velocity
        (``earth_velocity_bcrs(t_s)``, needed for astrometric RA/Dec).
    inertial_frame : the name of the inertial frame of its states (``ECI``: the paper's GMST-only
        ECI; ``GCRS``).
    """

    # Read-only members (properties), so frozen dataclasses and class attributes implement them.
    @property
    def name(self) -> str: ...

    @property
    def epoch_utc(self) -> datetime: ...

    @property
    def constants(self) -> "SystemConstants": ...

    @property
    def circular_moon(self) -> bool: ...

    @property
    def has_barycentric_motion(self) -> bool: ...

    @property
    def inertial_frame(self) -> str: ...

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready parameters of the model."""
        ...

    def synodic_to_eci(self, states_nd: Any, t_s: Any) -> np.ndarray:
        """Synodic nondimensional states (6,) / (N, 6) -> inertial km, km/s."""
        ...

    def eci_to_synodic(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Inertial km, km/s -> synodic nondimensional states."""
        ...

    def site_state_eci(self, site: "Site", t_s: Any) -> np.ndarray:
        """Inertial state of an Earth-fixed site, km and km/s: (6,) or (N, 6)."""
        ...

    def eci_to_enu_matrix(self, site: "Site", t_s: Any) -> np.ndarray:
        """Rotation from the inertial axes to the site's East-North-Up axes, (3, 3) or (N, 3, 3)."""
        ...

    def eci_to_earth_fixed(self, states_eci: Any, t_s: Any) -> np.ndarray:
        """Inertial states -> Earth-fixed states (Earth-fixed velocity), km and km/s."""
        ...

    def site_fixed_km(self, site: "Site") -> np.ndarray:
        """Earth-fixed position of a site, km, (3,)."""
        ...

    def moon_position_eci(self, t_s: Any) -> np.ndarray:
        """Geocentric Moon position, inertial axes, km: (3,) or (N, 3)."""
        ...

    def sun_direction_eci(self, t_s: Any) -> np.ndarray:
        """Unit vector Earth -> Sun, inertial axes: (3,) or (N, 3)."""
        ...

    def earth_velocity_bcrs(self, t_s: Any) -> np.ndarray:
        """Barycentric velocity of the geocentre, km/s, inertial axes: (3,) or (N, 3); raises
        ValueError when ``has_barycentric_motion`` is False."""
        ...


@runtime_checkable
class DynamicsModel(Protocol):
    """The dynamics the filter propagates particles, sigma points and STMs with.

    ``name`` is the ``dynamics`` parameter value (``cr3bp`` | ``ephemeris``).
    ``propagate_eci(states_km (N, 6), t0_s, t_out_s, *, stm=False, rtol, atol, ...)`` carries
    inertial states from ``t0_s`` to ``t_out_s`` (scalar -> (N, 6); (M,) -> (M, N, 6)) and
    returns a :class:`~hpgm_ros.astro.propagation.PropagatedParticles`; ``rtol``/``atol`` apply
    to nondimensional states; ``backend`` chooses the integrator (a model may take more keywords).
    """

    @property
    def name(self) -> str: ...

    def propagate_eci(self, states_km: Any, t0_s: float, t_out_s: Any, *, stm: bool = False,
                      rtol: float = 1e-10, atol: float = 1e-12, backend: str = "numpy") -> "PropagatedParticles":
        ...
