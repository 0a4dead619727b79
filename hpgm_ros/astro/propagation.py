"""Particle propagation in the filter frame (ECI km, km/s) through the CR3BP.

Particles are mapped to synodic nondimensional coordinates at ``t0_s``, carried by the batch
propagator of :mod:`hpgm_ros.astro.dynamics`, and mapped back to ECI at ``t1_s``.  The map
synodic -> ECI is affine at a fixed time, so state-transition matrices convert with its
Jacobian: ``Phi_eci = J(t1) Phi_nd J(t0)^-1``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpgm_ros.astro.dynamics import STATUS_OK, propagate
from hpgm_ros.astro.frames import FrameModel, eci_to_synodic, synodic_to_eci, synodic_to_eci_jacobian

__all__ = ["PropagatedParticles", "propagate_eci"]


@dataclass(frozen=True)
class PropagatedParticles:
    """Result of :func:`propagate_eci`.

    Attributes
    ----------
    states_eci : (N, 6) km, km/s at t1_s (stopped particles keep their last state).
    ok : (N,) bool, False for particles stopped by an Earth/Moon impact or the step guard.
    status : (N,) int8 status codes of :mod:`hpgm_ros.astro.dynamics`.
    stm_eci : (N, 6, 6) ECI state-transition matrices, or None.
    n_rhs_evals : particle right-hand-side evaluations spent.
    """

    states_eci: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    stm_eci: np.ndarray | None
    n_rhs_evals: int


def propagate_eci(states_eci: np.ndarray, t0_s: float, t1_s: float, model: FrameModel, *,
                  rtol: float = 1e-10, atol: float = 1e-12, stm: bool = False) -> PropagatedParticles:
    """Carry ECI states (N, 6) km, km/s from ``t0_s`` to ``t1_s`` (seconds from the epoch).

    ``rtol``/``atol`` are the propagator's tolerances on nondimensional states.
    """
    x = np.atleast_2d(np.asarray(states_eci, dtype=float))
    if t1_s == t0_s:
        return PropagatedParticles(x.copy(), np.ones(x.shape[0], bool), np.zeros(x.shape[0], np.int8),
                                   np.broadcast_to(np.eye(6), (x.shape[0], 6, 6)).copy() if stm else None, 0)
    tu = model.constants.time_s
    syn = eci_to_synodic(x, t0_s, model)
    res = propagate(syn, t0_s / tu, t1_s / tu, mu=model.constants.mu, rtol=rtol, atol=atol, stm=stm)
    out = synodic_to_eci(res.states, t1_s, model)
    phi = None
    if stm:
        J1 = synodic_to_eci_jacobian(t1_s, model)
        J0inv = np.linalg.inv(synodic_to_eci_jacobian(t0_s, model))
        phi = np.einsum("ij,njk,kl->nil", J1, res.stm, J0inv)
    status = np.asarray(res.status)
    return PropagatedParticles(out, status == STATUS_OK, status, phi, int(getattr(res, "n_rhs_evals", 0)))
