"""The one angles measurement type: what the telescope emits, the filters consume and the journal stores.

:class:`AnglesMeasurement` is a frozen value: epoch ``t_s`` (s from the frame model's epoch; for the
paper's frames a UTC instant is ``epoch_utc + t_s``), the measured angle pair ``z`` (rad), the
one-sigma noise of each angle ``sigma_rad`` (rad), which pair it is (``kind``: ``"azel"`` topocentric
azimuth from North toward East and elevation; ``"radec"`` right ascension and declination) and the
observing ``site`` (None: the sensor model's own site).

The ROS carrier (:class:`hpgm_ros.msg.AnglesObservation`) is the wire form of the same thing; the
conversions live in :mod:`hpgm_ros.msg.convert`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from hpgm_ros.astro.frames import Site

__all__ = ["ANGLE_KINDS", "AnglesMeasurement", "measurements_to_arrays"]

#: Angle pairs a measurement may hold: z = [az, el] or z = [ra, dec], rad.
ANGLE_KINDS = ("azel", "radec")


@dataclass(frozen=True)
class AnglesMeasurement:
    """One angles-only measurement.

    Attributes
    ----------
    t_s : float
        Epoch, s from the frame model's epoch.
    z : ndarray (2,)
        Measured angles, rad: [az, el] (az from North toward East, wrapped into [0, 2 pi) by the
        simulator) for ``kind == "azel"``, [ra, dec] for ``"radec"``; the second angle in
        [-pi/2, pi/2].
    sigma_rad : ndarray (2,)
        One-sigma noise of each angle, rad (a scalar is repeated). 0 marks a noiseless
        (simulated) measurement, which the filters refuse.
    kind : str
        ``"azel"`` (default) or ``"radec"``.
    site : Site or None
        Where it was observed from; None means the sensor model's own site.
    """

    t_s: float
    z: np.ndarray
    sigma_rad: np.ndarray
    kind: str = "azel"
    site: Site | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        t = float(self.t_s)
        z = np.array(self.z, dtype=float).reshape(-1)
        s = np.array(self.sigma_rad, dtype=float).reshape(-1)
        if s.size == 1:
            s = np.repeat(s, 2)
        if z.size != 2:
            raise ValueError(f"AnglesMeasurement.z needs 2 angles, got {z.size}")
        if s.size != 2:
            raise ValueError(f"AnglesMeasurement.sigma_rad needs 1 or 2 values, got {s.size}")
        if not math.isfinite(t):
            raise ValueError(f"AnglesMeasurement.t_s must be finite, got {self.t_s!r}")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(s)) and np.all(s >= 0.0)):
            raise ValueError(f"AnglesMeasurement needs finite angles and sigmas >= 0, got z={z}, sigma={s}")
        if not -math.pi / 2 <= z[1] <= math.pi / 2:
            raise ValueError(f"AnglesMeasurement.z[1] = {z[1]} rad is outside [-pi/2, pi/2]")
        if self.kind not in ANGLE_KINDS:
            raise ValueError(f"AnglesMeasurement.kind must be one of {ANGLE_KINDS}, got {self.kind!r}")
        if self.site is not None and not isinstance(self.site, Site):
            raise ValueError(f"AnglesMeasurement.site must be a Site or None, got {type(self.site).__name__}")
        z.setflags(write=False)
        s.setflags(write=False)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "sigma_rad", s)

    # Named views of the azel pair (the paper's measurement), kept for readability.
    @property
    def az_rad(self) -> float:
        """Azimuth, rad (``kind == "azel"``)."""
        return float(self.z[0])

    @property
    def el_rad(self) -> float:
        """Elevation, rad (``kind == "azel"``)."""
        return float(self.z[1])

    @property
    def sigma_az_rad(self) -> float:
        return float(self.sigma_rad[0])

    @property
    def sigma_el_rad(self) -> float:
        return float(self.sigma_rad[1])

    @property
    def R(self) -> np.ndarray:
        """Noise covariance diag(sigma^2), rad^2, shape (2, 2)."""
        return np.diag(self.sigma_rad**2)

    def at(self, t_s: float) -> "AnglesMeasurement":
        """The same measurement with another epoch."""
        return replace(self, t_s=t_s)

    def as_dict(self) -> dict:
        """JSON-ready ``{t_s, kind, z_rad, sigma_rad}`` (+ ``site`` when set)."""
        out = {"t_s": self.t_s, "kind": self.kind, "z_rad": [float(v) for v in self.z],
               "sigma_rad": [float(v) for v in self.sigma_rad]}
        if self.site is not None:
            out["site"] = self.site.as_dict()
        return out

    def __eq__(self, other) -> bool:
        if not isinstance(other, AnglesMeasurement):
            return NotImplemented
        return (self.t_s == other.t_s and self.kind == other.kind and np.array_equal(self.z, other.z)
                and np.array_equal(self.sigma_rad, other.sigma_rad) and self.site == other.site)

    def __hash__(self) -> int:
        return hash((self.t_s, self.kind, self.z.tobytes(), self.sigma_rad.tobytes()))


def measurements_to_arrays(measurements) -> tuple[np.ndarray, np.ndarray]:
    """Stack measurements into ``t_s (M,)`` and ``z (M, 2)`` rad."""
    ms = tuple(measurements)
    t = np.array([m.t_s for m in ms], dtype=float)
    z = np.array([m.z for m in ms], dtype=float).reshape(len(ms), 2)
    return t, z
