"""The instantaneous Earth-Moon rotating, pulsating frame of the real Moon.

This is how the paper's CR3BP trajectories are carried into the real sky: at an epoch the real
geocentric Moon state (r_M, v_M) (km, km/s, GCRS axes, e.g. from DE421) defines

* the length unit l = |r_M| (km) and its rate l_dot = r_M . v_M / l (km/s),
* the axes x = r_M / l, z = (r_M x v_M) / |r_M x v_M|, y = z x x,
* the rotation rate w = |r_M x v_M| / l**2 (rad/s), which is also the time unit (1 / w s).

A synodic nondimensional state s = [x, y, z, vx, vy, vz] (barycentric, Earth at (-mu, 0, 0), Moon at
(1 - mu, 0, 0), time in units of 1 / w) maps to the geocentric state

    rho = (x + mu, y, z)                                 (Earth-centred, nondimensional)
    r   = l C rho                                        C = [x y z] (columns), km
    v   = l_dot C rho + l w C (v_nd + e_z x rho)          km/s

(the frame's own angular acceleration and the slow turn of its plane are not part of the map:
they are dynamics, which the ephemeris propagation that follows supplies). The map is exact and
invertible at each epoch (:func:`gcrs_to_pulsating`); with a circular, equatorial Moon it reduces
to the paper's synodic -> ECI rotation.
"""
from __future__ import annotations

import numpy as np

from hpgm_ros.astro.constants import EARTH_MOON

__all__ = ["PulsatingFrame", "pulsating_frame", "pulsating_to_gcrs", "gcrs_to_pulsating"]


class PulsatingFrame:
    """Axes ``C (..., 3, 3)`` (columns x, y, z), ``l_km``, ``l_dot_km_s``, ``w_rad_s`` at each epoch."""

    __slots__ = ("C", "l_km", "l_dot_km_s", "w_rad_s")

    def __init__(self, C, l_km, l_dot_km_s, w_rad_s):
        self.C, self.l_km, self.l_dot_km_s, self.w_rad_s = C, l_km, l_dot_km_s, w_rad_s


def pulsating_frame(moon_state_gcrs_km) -> PulsatingFrame:
    """The frame of the Moon state(s) ``(..., 6)`` (km, km/s; geocentric, GCRS axes)."""
    m = np.asarray(moon_state_gcrs_km, dtype=float)
    if m.shape[-1] != 6:
        raise ValueError(f"moon state needs 6 components (km, km/s), got shape {m.shape}")
    r, v = m[..., :3], m[..., 3:]
    l_km = np.linalg.norm(r, axis=-1)
    h = np.cross(r, v)
    hn = np.linalg.norm(h, axis=-1)
    if np.any(l_km <= 0.0) or np.any(hn <= 0.0):
        raise ValueError("the Moon state defines no frame (zero position or angular momentum)")
    ex = r / l_km[..., None]
    ez = h / hn[..., None]
    ey = np.cross(ez, ex)
    C = np.stack([ex, ey, ez], axis=-1)
    return PulsatingFrame(C, l_km, np.sum(r * v, axis=-1) / l_km, hn / l_km**2)


def pulsating_to_gcrs(states_nd, moon_state_gcrs_km, mu: float = EARTH_MOON.mu) -> np.ndarray:
    """Synodic nondimensional states ``(..., 6)`` -> geocentric GCRS km, km/s (module docstring).

    ``moon_state_gcrs_km`` broadcasts against the states' leading axes (one Moon state per epoch).
    """
    s = np.asarray(states_nd, dtype=float)
    f = pulsating_frame(moon_state_gcrs_km)
    rho = s[..., :3] + np.array([mu, 0.0, 0.0])
    spin = np.stack([-rho[..., 1], rho[..., 0], np.zeros_like(rho[..., 0])], axis=-1)  # e_z x rho
    l, ld, w = f.l_km[..., None], f.l_dot_km_s[..., None], f.w_rad_s[..., None]
    r = l * np.einsum("...ij,...j->...i", f.C, rho)
    v = ld * np.einsum("...ij,...j->...i", f.C, rho) + l * w * np.einsum("...ij,...j->...i", f.C, s[..., 3:] + spin)
    return np.concatenate([r, v], axis=-1)


def gcrs_to_pulsating(states_gcrs_km, moon_state_gcrs_km, mu: float = EARTH_MOON.mu) -> np.ndarray:
    """Inverse of :func:`pulsating_to_gcrs`."""
    x = np.asarray(states_gcrs_km, dtype=float)
    f = pulsating_frame(moon_state_gcrs_km)
    l, ld, w = f.l_km[..., None], f.l_dot_km_s[..., None], f.w_rad_s[..., None]
    rho = np.einsum("...ji,...j->...i", f.C, x[..., :3]) / l
    spin = np.stack([-rho[..., 1], rho[..., 0], np.zeros_like(rho[..., 0])], axis=-1)
    vel = (np.einsum("...ji,...j->...i", f.C, x[..., 3:]) - ld * rho) / (l * w) - spin
    return np.concatenate([rho - np.array([mu, 0.0, 0.0]), vel], axis=-1)
