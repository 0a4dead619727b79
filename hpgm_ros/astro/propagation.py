"""Particle propagation in the filter frame (ECI km, km/s): CR3BP or ephemeris dynamics.

CR3BP: particles are mapped to synodic nondimensional coordinates at ``t0_s``, carried by the
batch propagator of :mod:`hpgm_ros.astro.dynamics`, and mapped back to ECI at ``t1_s``.  The
map synodic -> ECI is affine at a fixed time, so state-transition matrices convert with its
Jacobian: ``Phi_eci = J(t1) Phi_nd J(t0)^-1``.

The dynamics are a small model object the filter side can hold (``dynamics: cr3bp |
ephemeris``): :class:`CR3BPModel` (the paper's model in the frame model's ECI) and
:class:`EphemerisModel` (Earth, Moon and Sun point masses from DE421, optional J2 and SRP;
ECI = GCRS, times = TDB seconds from the model's epoch; :mod:`hpgm_ros.astro.ephemeris_dynamics`).
Both expose ``propagate_eci(states_km, t0_s, t_out_s, stm=...)``; :func:`propagate_eci` accepts
either model object in place of a :class:`FrameModel`.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from hpgm_ros.astro import ephemeris_dynamics as _eph
from hpgm_ros.astro.dynamics import STATUS_OK, propagate
from hpgm_ros.astro.frames import eci_to_synodic, synodic_to_eci, synodic_to_eci_jacobian
from hpgm_ros.astro.protocols import DynamicsModel, Frames

__all__ = ["PropagatedParticles", "propagate_eci", "CR3BPModel", "MoonFrameCR3BPModel", "EphemerisModel", "DYNAMICS",
           "dynamics_model", "moon_frame_matrices"]

#: Names of the dynamics models (``dynamics:`` parameter values).
DYNAMICS = ("cr3bp", "ephemeris")


@dataclass(frozen=True)
class PropagatedParticles:
    """Result of :func:`propagate_eci`.

    Attributes
    ----------
    states_eci : (N, 6) km, km/s at t1_s (stopped particles keep their last state); (M, N, 6)
        when the model objects' ``propagate_eci`` is given M output times.
    ok : (N,) bool, False for particles stopped by an Earth/Moon impact or the step guard.
    status : (N,) int8 status codes of :mod:`hpgm_ros.astro.dynamics`.
    stm_eci : (N, 6, 6) (or (M, N, 6, 6)) ECI state-transition matrices, or None.
    n_rhs_evals : particle right-hand-side evaluations spent.
    amr_partial : (N, 6) (or (M, N, 6)) d state (km, km/s) / d area-to-mass ratio (m^2/kg), or
        None (``EphemerisModel.propagate_eci(..., amr_partial=True)``).
    """

    states_eci: np.ndarray
    ok: np.ndarray
    status: np.ndarray
    stm_eci: np.ndarray | None
    n_rhs_evals: int
    amr_partial: np.ndarray | None = None


def propagate_eci(states_eci: np.ndarray, t0_s: float, t1_s: float, model: Frames | DynamicsModel, *,
                  rtol: float = 1e-10, atol: float = 1e-12, stm: bool = False,
                  backend: str = "numpy") -> PropagatedParticles:
    """Carry ECI states (N, 6) km, km/s from ``t0_s`` to ``t1_s`` (seconds from the epoch).

    ``model`` is a :class:`FrameModel` (CR3BP dynamics in its ECI frame, as always) or a
    dynamics model object (:class:`CR3BPModel`, :class:`EphemerisModel`).
    ``rtol``/``atol`` are the propagator's tolerances on nondimensional states; ``backend``
    the integrator (``numpy`` default, ``numba``: :data:`hpgm_ros.astro.dynamics.BACKENDS`).

    The synodic <-> ECI maps are affine at a fixed epoch: ``x_eci = J(t) (x_nd + mu e_x)`` with
    ``J`` = :func:`~hpgm_ros.astro.frames.synodic_to_eci_jacobian`.  With ``numpy`` they go
    through :func:`~hpgm_ros.astro.frames.eci_to_synodic` / :func:`~hpgm_ros.astro.frames.synodic_to_eci`
    as they always did (one rotation per particle, so the default runs stay bit-identical);
    the ``numba`` backend, whose results differ from numpy's at the integration tolerance anyway,
    applies ``J`` as one (N, 6) x (6, 6) product (~1e-16 relative difference, 20-50x cheaper
    than the per-particle rotations at 10^5 particles).
    """
    if isinstance(model, DynamicsModel):  # a dynamics model object, else a frame model (the paper's CR3BP)
        return model.propagate_eci(states_eci, t0_s, t1_s, rtol=rtol, atol=atol, stm=stm, backend=backend)
    if not model.circular_moon:
        raise ValueError(f"the {model.name!r} frame model has no CR3BP ECI of its own: pass a dynamics model "
                         "(CR3BPModel(frame_model), EphemerisModel)")
    x = np.atleast_2d(np.asarray(states_eci, dtype=float))
    if t1_s == t0_s:
        return PropagatedParticles(x.copy(), np.ones(x.shape[0], bool), np.zeros(x.shape[0], np.int8),
                                   np.broadcast_to(np.eye(6), (x.shape[0], 6, 6)).copy() if stm else None, 0)
    tu = model.constants.time_s
    if backend == "numpy":   # the default: the frame functions as always (bit-identical runs)
        syn = eci_to_synodic(x, t0_s, model)
    else:                    # the compiled backend: one 6x6 product per frame map (see docstring)
        shift = np.array([model.constants.mu, 0.0, 0.0, 0.0, 0.0, 0.0])
        syn = x @ np.linalg.inv(synodic_to_eci_jacobian(t0_s, model)).T - shift
    res = propagate(syn, t0_s / tu, t1_s / tu, mu=model.constants.mu, rtol=rtol, atol=atol, stm=stm,
                    backend=backend)
    if backend == "numpy":
        out = synodic_to_eci(res.states, t1_s, model)
    else:
        out = (res.states + shift) @ synodic_to_eci_jacobian(t1_s, model).T
    phi = None
    if stm:
        J1 = synodic_to_eci_jacobian(t1_s, model)
        J0inv = np.linalg.inv(synodic_to_eci_jacobian(t0_s, model))
        phi = np.einsum("ij,njk,kl->nil", J1, res.stm, J0inv)
    status = np.asarray(res.status)
    return PropagatedParticles(out, status == STATUS_OK, status, phi, int(getattr(res, "n_rhs_evals", 0)))


def moon_frame_matrices(moon_state_gcrs_km, dt_s: np.ndarray):
    """``(J (M, 6, 6), l_km, w_rad_s)``: synodic nondimensional -> GCRS Jacobians of the frame that
    rotates rigidly at the Moon's instantaneous rate about its orbit pole, ``dt_s`` after the
    Moon state (whose direction is the x axis at dt = 0; length unit ``l = |r_M|``, time unit
    ``1 / w``, Earth-centred)."""
    m = np.asarray(moon_state_gcrs_km, dtype=float)
    r, v = m[:3], m[3:]
    l_km = float(np.linalg.norm(r))
    h = np.cross(r, v)
    w = float(np.linalg.norm(h)) / l_km**2
    ex, ez = r / l_km, h / np.linalg.norm(h)
    C0 = np.stack([ex, np.cross(ez, ex), ez], axis=-1)
    th = w * np.asarray(dt_s, dtype=float).reshape(-1)
    c, s = np.cos(th), np.sin(th)
    Rz = np.zeros((th.size, 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    C = C0 @ Rz
    spin = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # rho -> e_z x rho
    J = np.zeros((th.size, 6, 6))
    J[:, :3, :3] = l_km * C
    J[:, 3:, :3] = l_km * w * C @ spin
    J[:, 3:, 3:] = l_km * w * C
    return J, l_km, w


class MoonFrameCR3BPModel:
    """The CR3BP in the Earth-Moon frame of a real Moon (the ``cr3bp`` choice with ``frames: iers``).

    At the start ``t0_s`` of every propagation, the geocentric Moon state of the frame model's
    hook (``frame_model.moon_state_gcrs(t0_s)``, GCRS km, km/s; the DE421 Moon in the real-sky
    scenarios) fixes a CR3BP: x axis toward the Moon, z along its orbital angular momentum,
    length unit ``|r_M|``, time unit ``1 / w`` (``w`` the Moon's instantaneous angular rate), mass
    parameter ``mu`` of the paper; the frame then rotates rigidly at ``w``.  States are mapped in at
    ``t0_s``, carried by the paper's batch CR3BP propagator and mapped out at the output times
    (the map is affine, so STMs convert with its Jacobians).  This is the model error a
    CR3BP-based tracker makes in the real sky: the Moon's eccentric, inclined, perturbed orbit and
    the Sun are absent.  ``t_s`` is the frame model's time (TAI seconds from its epoch for ``iers``).
    """

    name = "cr3bp"

    def __init__(self, frame_model: Frames, mu: float | None = None):
        self.frame_model = frame_model
        self.mu = float(frame_model.constants.mu if mu is None else mu)

    def propagate_eci(self, states_km, t0_s: float, t_out_s, *, stm: bool = False,
                      rtol: float = 1e-10, atol: float = 1e-12, backend: str = "numpy") -> PropagatedParticles:
        """GCRS (N, 6) km, km/s at ``t0_s`` -> ``t_out_s`` (scalar -> (N, 6), (M,) -> (M, N, 6)).
        ``backend``: the integrator (``numpy`` | ``numba``, :func:`hpgm_ros.astro.dynamics.propagate`)."""
        x = np.atleast_2d(np.asarray(states_km, dtype=float))
        scalar = np.ndim(t_out_s) == 0
        t_out = np.atleast_1d(np.asarray(t_out_s, dtype=float))
        moon = np.asarray(self.frame_model.moon_state_gcrs(float(t0_s)), dtype=float).reshape(6)
        J0 = moon_frame_matrices(moon, np.zeros(1))[0][0]
        J, _, w = moon_frame_matrices(moon, t_out - float(t0_s))
        J0inv = np.linalg.inv(J0)
        syn = x @ J0inv.T - np.array([self.mu, 0.0, 0.0, 0.0, 0.0, 0.0])
        states, phis, status, n_rhs = [], [], None, 0
        far = int(np.argmax(np.abs(t_out - t0_s)))
        for k, t1 in enumerate(t_out):     # loop over output times (one or a few), not particles
            if t1 == t0_s:
                out_nd, phi_nd, st = syn, np.broadcast_to(np.eye(6), (x.shape[0], 6, 6)), np.zeros(x.shape[0], np.int8)
            else:
                res = propagate(syn, 0.0, (t1 - t0_s) * w, mu=self.mu, rtol=rtol, atol=atol, stm=stm, backend=backend)
                out_nd, phi_nd, st = res.states, res.stm, np.asarray(res.status)
                n_rhs += int(getattr(res, "n_rhs_evals", 0))
            rho = out_nd + np.array([self.mu, 0.0, 0.0, 0.0, 0.0, 0.0])
            states.append(rho @ J[k].T)
            if stm:
                phis.append(np.einsum("ij,njk,kl->nil", J[k], phi_nd, J0inv))
            if k == far:
                status = st
        sx = states[0] if scalar else np.stack(states)
        phi = None if not stm else (phis[0] if scalar else np.stack(phis))
        return PropagatedParticles(sx, status == STATUS_OK, status, phi, n_rhs)


class CR3BPModel:
    """The paper's dynamics (CR3BP) seen from the ECI frame of a :class:`FrameModel`.

    With another frame model (``iers``) it delegates to :class:`MoonFrameCR3BPModel`.
    """

    name = "cr3bp"

    def __init__(self, frame_model: Frames):
        self.frame_model = frame_model
        self._real = None if frame_model.circular_moon else MoonFrameCR3BPModel(frame_model)

    def propagate_eci(self, states_km, t0_s: float, t_out_s, *, stm: bool = False,
                      rtol: float = 1e-10, atol: float = 1e-12,
                      backend: str = "numpy") -> PropagatedParticles:
        """ECI (N, 6) km, km/s at ``t0_s`` -> ``t_out_s`` (scalar, or (M,) -> (M, N, 6))."""
        if self._real is not None:
            return self._real.propagate_eci(states_km, t0_s, t_out_s, stm=stm, rtol=rtol, atol=atol, backend=backend)
        if np.ndim(t_out_s) == 0:
            return propagate_eci(states_km, t0_s, float(t_out_s), self.frame_model, rtol=rtol,
                                 atol=atol, stm=stm, backend=backend)
        t_out = np.asarray(t_out_s, dtype=float)
        parts = [propagate_eci(states_km, t0_s, float(t1), self.frame_model, rtol=rtol, atol=atol,
                               stm=stm, backend=backend) for t1 in t_out]
        return _stack(parts, stm, int(np.argmax(np.abs(t_out - t0_s))))


def _stack(parts, stm, last):
    status = parts[last].status                 # the run to the farthest time has the final status
    return PropagatedParticles(np.stack([p.states_eci for p in parts]), status == STATUS_OK, status,
                               np.stack([p.stm_eci for p in parts]) if stm else None,
                               int(sum(p.n_rhs_evals for p in parts)))


class EphemerisModel:
    """Ephemeris dynamics (Earth, Moon, Sun point masses on DE421; optional J2-J4, SRP with shadow).

    ECI here is the GCRS (Earth centre, ICRF axes); times ``t_s`` are TDB seconds from
    ``epoch_jd_tdb`` (the caller converts UTC -> TDB).  Keywords as
    :class:`hpgm_ros.astro.ephemeris_dynamics.EphemerisRHS` (``j3``, ``j4``, ``pole``,
    ``shadow``, ...); ``area_to_mass_m2_kg`` is a float or an (N,) array, one per particle (then
    every call carries exactly those N particles, in that order).
    """

    name = "ephemeris"

    def __init__(self, epoch_jd_tdb: float, *, j2: bool = False, area_to_mass_m2_kg=0.0,
                 reflectivity_cr: float = 1.0, ephemeris=None, **kw):
        self.rhs = _eph.EphemerisRHS(epoch_jd_tdb, ephemeris=ephemeris, j2=j2,
                                     area_to_mass_m2_kg=area_to_mass_m2_kg,
                                     reflectivity_cr=reflectivity_cr, **kw)
        self.epoch_jd_tdb = self.rhs.epoch_jd_tdb

    @property
    def area_to_mass_m2_kg(self):
        """The SRP area-to-mass ratio, m^2/kg (a float, or the (N,) array of one per particle)."""
        return self.rhs.area_to_mass_m2_kg

    def with_area_to_mass(self, area_to_mass_m2_kg) -> "EphemerisModel":
        """A copy with another SRP area-to-mass ratio (m^2/kg; float or (N,) per particle); the
        ephemeris and the Moon/Sun fits are shared, so this is cheap."""
        new = copy.copy(self)
        new.rhs = self.rhs.with_area_to_mass(area_to_mass_m2_kg)
        return new

    def with_zonal_degrees(self, degrees) -> "EphemerisModel":
        """A copy with other Earth zonal harmonics (degrees among 2, 3, 4); cheap, as
        :meth:`with_area_to_mass`."""
        new = copy.copy(self)
        new.rhs = self.rhs.with_zonal_degrees(degrees)
        return new

    @property
    def ephemeris_name(self) -> str:
        """File name of the ephemeris (``de421.bsp``)."""
        return self.rhs.ephemeris.name

    def moon_gcrs(self, t_s):
        """Geocentric Moon (position km, velocity km/s), GCRS, at TDB seconds ``t_s``."""
        return self.rhs.ephemeris.moon_gcrs(self.epoch_jd_tdb, np.asarray(t_s, float) / 86400.0)

    def sun_gcrs(self, t_s):
        """Geocentric Sun (position km, velocity km/s), GCRS, at TDB seconds ``t_s``."""
        return self.rhs.ephemeris.sun_gcrs(self.epoch_jd_tdb, np.asarray(t_s, float) / 86400.0)

    def propagate_eci(self, states_km, t0_s: float, t_out_s, *, stm: bool = False,
                      rtol: float = 1e-10, atol: float = 1e-12, amr_partial: bool = False,
                      **kw) -> PropagatedParticles:
        """GCRS (N, 6) km, km/s at ``t0_s`` -> ``t_out_s`` (scalar -> (N, 6), (M,) -> (M, N, 6)).

        ``rtol``/``atol`` apply to the nondimensional states (L = 384400 km, V = L / T), as
        for the CR3BP; other keywords go to :func:`hpgm_ros.astro.ephemeris_dynamics.propagate`.
        ``amr_partial=True`` (implies ``stm``): also ``amr_partial``, d state / d area-to-mass
        ratio (km and km/s per m^2/kg) from the variational equations forced by the SRP term.
        """
        L, T, V = _eph.LENGTH_UNIT_KM, _eph.TIME_UNIT_S, _eph.VELOCITY_UNIT_KM_S
        x = np.atleast_2d(np.asarray(states_km, dtype=float))
        unit = np.array([L, L, L, V, V, V])
        stm = bool(stm or amr_partial)
        res = _eph.propagate(x / unit, float(t0_s) / T, np.asarray(t_out_s, dtype=float) / T,
                             model=self.rhs, rtol=rtol, atol=atol, stm=stm, amr_partial=amr_partial, **kw)
        phi = res.stm * (unit[:, None] / unit[None, :]) if stm else None
        dx_da = res.sensitivity[..., 0] * unit if amr_partial else None
        status = np.asarray(res.status)
        return PropagatedParticles(res.states * unit, status == STATUS_OK, status, phi, int(res.n_rhs_evals),
                                   dx_da)

    def describe(self) -> dict:
        """The forces of this model (zonal degrees, pole, SRP area-to-mass ratio, Cr, shadow)."""
        return {"model": "ephemeris", "ephemeris": self.ephemeris_name, **self.rhs.describe()}


def dynamics_model(name: str, *, frame_model: Frames | None = None,
                   epoch_jd_tdb: float | None = None, **kw):
    """Build the dynamics model ``name`` (one of :data:`DYNAMICS`).

    ``cr3bp`` needs ``frame_model``; ``ephemeris`` needs ``epoch_jd_tdb`` (JD TDB of t = 0) and
    takes the :class:`EphemerisModel` keywords.
    """
    if name == "cr3bp":
        if frame_model is None:
            raise ValueError("dynamics 'cr3bp' needs frame_model")
        return CR3BPModel(frame_model)
    if name == "ephemeris":
        if epoch_jd_tdb is None:
            raise ValueError("dynamics 'ephemeris' needs epoch_jd_tdb (Julian date, TDB)")
        return EphemerisModel(epoch_jd_tdb, **kw)
    raise ValueError(f"unknown dynamics {name!r}; choose from {', '.join(DYNAMICS)}")


_moon_frame_matrices = moon_frame_matrices  # the former private name
