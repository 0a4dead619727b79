"""Uniform densities of the extended PGM-II (paper section 4): the prior box and characteristic bounds.

* :class:`UniformBox` is the paper's "new cislunar IOD" (section 4.2): positions uniform in
  +-550000 km and velocities in +-100 km/s per ECI axis.
* :class:`UniformCharacteristics` (defined in :mod:`hpgm_ros.sensors.characteristics`, beside
  the registry of the quantities, and re-exported here) is a multivariate uniform ``p(Theta | x)``
  on Table-1 characteristics (range, angular rates, orbit energy, Jacobi constant): its
  likelihood is the indicator I_F(x) of Eq. 24, and a component's likelihood is the fraction of
  its samples inside (Eq. 25).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpgm_ros.sensors.characteristics import UniformCharacteristics

__all__ = ["UniformBox", "UniformCharacteristics", "PAPER_PRIOR"]


@dataclass(frozen=True)
class UniformBox:
    """Uniform density on an axis-aligned box of ECI states.

    Parameters
    ----------
    lo, hi : (6,) lower/upper bounds: x, y, z in km and vx, vy, vz in km/s (ECI).
    """

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=float).reshape(-1)
        hi = np.asarray(self.hi, dtype=float).reshape(-1)
        if lo.shape != (6,) or hi.shape != (6,):
            raise ValueError("UniformBox bounds must have 6 entries (x, y, z km; vx, vy, vz km/s)")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
            raise ValueError(f"UniformBox needs finite bounds with hi > lo, got lo={lo}, hi={hi}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def symmetric(cls, position_km: float = 550000.0, velocity_km_s: float = 100.0) -> "UniformBox":
        """The paper's box: +-position_km on each ECI position axis, +-velocity_km_s on each velocity axis."""
        h = np.array([position_km] * 3 + [velocity_km_s] * 3, dtype=float)
        return cls(-h, h)

    @property
    def log_volume(self) -> float:
        """log of the box volume (km^3 (km/s)^3)."""
        return float(np.sum(np.log(self.hi - self.lo)))

    def contains(self, states_eci: np.ndarray) -> np.ndarray:
        """(N,) bool: states inside the box (closed)."""
        x = np.atleast_2d(states_eci)
        return np.all((x >= self.lo) & (x <= self.hi), axis=1)

    def logpdf(self, states_eci: np.ndarray) -> np.ndarray:
        """(N,) log density: -log volume inside, -inf outside."""
        return np.where(self.contains(states_eci), -self.log_volume, -np.inf)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 6) states drawn uniformly."""
        return self.lo + (self.hi - self.lo) * rng.random((n, 6))

    def mean_cov(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean (6,) and covariance (6, 6) of the box (width^2 / 12 on the diagonal)."""
        return 0.5 * (self.lo + self.hi), np.diag((self.hi - self.lo) ** 2 / 12.0)

    def entropy(self) -> float:
        """Differential entropy (nats) = log volume."""
        return self.log_volume


#: The uniform prior of the paper's section 5 (+-550000 km, +-100 km/s, ECI).
PAPER_PRIOR = UniformBox.symmetric(550000.0, 100.0)
