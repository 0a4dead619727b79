"""Each mixture component's particles gathered once per update and shared by the steps that use
them (the innovation gate, the EnKF, the linearity check and the posterior transform of PGM-I).

Each step used to gather component ``i``'s rows itself (``particles[labels == i]``, and the same
for the predicted angles): two to four gathers of every particle per update.  The arrays here
are the same rows in the same order (``np.take`` of ``np.flatnonzero(labels == i)``: fresh
C-contiguous arrays, like the masked gather), so every step computes the same numbers.
Read-only: the steps copy before they modify.
"""
from __future__ import annotations

from functools import cached_property

import numpy as np

__all__ = ["ComponentRows", "checked_z"]


class ComponentRows:
    """The particles (ECI km, km/s) and, optionally, predicted angles (rad) of every component.

    Parameters
    ----------
    labels : (N,) int array
        Component index of every particle, ``0 <= labels < n_components``.
    n_components : int
        K.
    particles : (N, d) array
    particle_z : optional (N, 2) array
        The particles' predicted angles ``h(x)`` (rad), row for row.

    Attributes
    ----------
    index : tuple of K int arrays, the rows of each component (increasing).
    particles : tuple of K (n_i, d) arrays.
    z : tuple of K (n_i, 2) arrays, or None without ``particle_z``.

    ``particles`` and ``z`` are gathered when first used (a step that needs neither pays nothing).
    """

    def __init__(self, labels: np.ndarray, n_components: int, particles: np.ndarray,
                 particle_z: np.ndarray | None = None):
        labels = np.asarray(labels)
        if labels.shape != (particles.shape[0],):
            raise ValueError(f"labels must have shape ({particles.shape[0]},), got {labels.shape}")
        checked_z(particle_z, particles)
        self.index = tuple(np.flatnonzero(labels == i) for i in range(int(n_components)))
        self._x, self._zall = particles, particle_z

    @cached_property
    def particles(self) -> tuple[np.ndarray, ...]:
        """Each component's particles (gathered on first use)."""
        return tuple(np.take(self._x, j, axis=0) for j in self.index)

    @cached_property
    def z(self) -> tuple[np.ndarray, ...] | None:
        """Each component's predicted angles (gathered on first use), None without ``particle_z``."""
        return None if self._zall is None else tuple(np.take(self._zall, j, axis=0) for j in self.index)

    def count(self, i: int) -> int:
        """Number of particles of component ``i``."""
        return int(self.index[i].size)


def checked_z(particle_z: np.ndarray | None, particles: np.ndarray | None) -> np.ndarray | None:
    """``particle_z`` after checking it is (N, 2) for the (N, d) ``particles`` (a prediction of
    another particle set, e.g. from before a resample, would be used silently otherwise)."""
    if particle_z is not None and particles is not None and np.shape(particle_z) != (np.shape(particles)[0], 2):
        raise ValueError(f"particle_z must have shape ({np.shape(particles)[0]}, 2), got {np.shape(particle_z)}")
    return particle_z
