"""Physical constants and unit system of the Earth-Moon CR3BP.

One read-only object, :data:`EARTH_MOON`, is used by truth simulation and filter alike
(``docs/REFERENCES.md``, "Constants").  Nondimensional units: length = Earth-Moon
distance, time = 1 / (mean motion), so the primaries rotate at 1 rad per time unit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SystemConstants", "EARTH_MOON", "ARCSEC_RAD"]

#: One arcsecond in radians.
ARCSEC_RAD: float = math.pi / (180.0 * 3600.0)


@dataclass(frozen=True)
class SystemConstants:
    """Read-only constants of a CR3BP system plus the Earth/Moon body data the frames need.

    Attributes
    ----------
    mu : float
        Mass parameter m2 / (m1 + m2), nondimensional.
    length_km : float
        Length unit (primary separation), km.
    gm_total_km3_s2 : float
        G (m1 + m2), km^3/s^2; fixes the time unit through Kepler's third law.
    earth_rotation_rad_s : float
        Earth's sidereal rotation rate, rad/s (IERS).
    earth_radius_km, earth_flattening : float
        WGS-84 equatorial radius (km) and flattening.
    moon_radius_km : float
        IAU mean lunar radius, km.
    """

    mu: float = 1.215058560962404e-2
    length_km: float = 384400.0
    gm_total_km3_s2: float = 398600.435 + 4902.800
    earth_rotation_rad_s: float = 7.2921158553e-5
    earth_radius_km: float = 6378.137
    earth_flattening: float = 1.0 / 298.257223563
    moon_radius_km: float = 1737.4

    @property
    def time_s(self) -> float:
        """Time unit, s: sqrt(L^3 / GM_total) (= 375190.26 s, 4.3425 d)."""
        return math.sqrt(self.length_km**3 / self.gm_total_km3_s2)

    @property
    def velocity_km_s(self) -> float:
        """Velocity unit, km/s: length_km / time_s."""
        return self.length_km / self.time_s

    @property
    def mean_motion_rad_s(self) -> float:
        """Rotation rate of the synodic frame, rad/s (1 / time_s)."""
        return 1.0 / self.time_s


#: The Earth-Moon system used everywhere in hpgm_ros.
EARTH_MOON = SystemConstants()
