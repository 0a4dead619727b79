"""``tdm write``: a scenario's observations as a CCSDS TDM (and its truth as an OEM), no rclpy.

:func:`scenario_observations` turns a scenario into :class:`~hpgm_ros.formats.records.Observation`
values (exact UTC epochs, rounded to 1 ns) plus the truth at those epochs, so that a user can see
what a valid file looks like and close the loop: ``tdm write ... --truth-oem T.oem`` then
``track F.tdm --truth-oem T.oem``.

* ``--frames paper`` (default): the paper's scenario (:func:`hpgm_ros.scenarios.paper.build_scenario`)
  in the paper frames, az/el only; its epoch is the paper's frame epoch (``--epoch``, default the
  authors' 2024-05-03T02:41:15Z): track the file with ``--frames paper`` and the same epoch.
* ``--frames iers``: the real-sky scenario at ``--epoch`` (DE421 Moon, ``--dynamics`` truth), with
  ``--kind azel`` (topocentric, refraction removed) or ``radec`` (astrometric, ICRF axes: the TDM's
  ``REFERENCE_FRAME = GCRF``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hpgm_ros.astro.frames import AUTHORS_EPOCH_UTC, FrameModel
from hpgm_ros.formats.records import Observation
from hpgm_ros.formats.utc import UtcEpoch

__all__ = ["ScenarioFile", "scenario_observations"]


@dataclass(frozen=True)
class ScenarioFile:
    """Observations (epoch order), the truth at their epochs (M, 6) km, km/s in ``ref_frame``, and a note."""

    observations: list
    truth_epochs: list
    truth_states_km: np.ndarray
    ref_frame: str
    note: str


def _paper(name: str, kind: str, seed: int, noise_arcsec: float, epoch_utc, station: str, object_id: str,
           max_observations: int | None) -> ScenarioFile:
    from hpgm_ros.scenarios.paper import build_scenario

    if kind != "azel":
        raise ValueError("the paper frames simulate az/el only; RA/Dec needs --frames iers")
    model = FrameModel(epoch_utc=epoch_utc or AUTHORS_EPOCH_UTC)
    sc = build_scenario(name, seed=seed, noise_arcsec=noise_arcsec, model=model)
    ms = list(sc.observations[:max_observations] if max_observations else sc.observations)
    e0 = UtcEpoch.from_datetime(sc.model.epoch_utc)
    obs = [Observation.from_measurement(m, e0, site=sc.site, station=station, object_id=object_id) for m in ms]
    truth = sc.truth_eci(np.array([m.t_s for m in ms])) if ms else np.empty((0, 6))
    note = (f"paper scenario {name} (seed {seed}, {noise_arcsec:g} arcsec), paper frames at epoch "
            f"{sc.model.epoch_utc.isoformat()}: track with --frames paper --epoch {sc.model.epoch_utc.isoformat()}")
    return ScenarioFile(obs, [o.epoch_utc for o in obs], np.asarray(truth).reshape(-1, 6), "GCRF", note)


def scenario_observations(name: str, *, kind: str = "azel", seed: int = 0, noise_arcsec: float = 1.5,
                          frames: str = "paper", epoch_utc=None, dynamics: str = "ephemeris",
                          station: str = "COLLEGE_STATION", object_id: str = "",
                          max_observations: int | None = None) -> ScenarioFile:
    """The observations and truth of scenario ``name`` (module docstring). ``epoch_utc``: aware datetime."""
    object_id = object_id or f"{name.upper()}-1"
    if frames == "paper":
        return _paper(name, kind, seed, noise_arcsec, epoch_utc, station, object_id, max_observations)
    if frames != "iers":
        raise ValueError(f"frames must be paper or iers, got {frames!r}")
    return _realsky(name, kind, seed, noise_arcsec, epoch_utc, dynamics, station, object_id, max_observations)


def _realsky(name: str, kind: str, seed: int, noise_arcsec: float, epoch_utc, dynamics: str, station: str,
             object_id: str, max_observations: int | None) -> ScenarioFile:
    try:
        from hpgm_ros.scenarios.realsky import build_realsky_scenario
    except ImportError:
        raise ValueError("frames 'iers' (the real-sky scenarios) is not available in this version") from None
    if epoch_utc is None:
        raise ValueError("--frames iers needs --epoch (UTC of the scenario's t = 0)")
    sc = build_realsky_scenario(name, epoch_utc=epoch_utc, seed=seed, noise_arcsec=noise_arcsec, dynamics=dynamics,
                                angles=kind)
    n = len(sc.observations) if not max_observations else min(max_observations, len(sc.observations))
    e0 = UtcEpoch.from_datetime(sc.model.epoch_utc)  # t_s: SI (TAI) seconds from it
    obs = [Observation.from_measurement(m, e0, site=sc.site, station=station, object_id=object_id,
                                        frame="GCRF" if kind == "radec" else None)
           for m in sc.observations[:n]]
    note = (f"real-sky scenario {name} (seed {seed}, {noise_arcsec:g} arcsec, {kind}, truth dynamics {dynamics}) at "
            f"epoch {sc.model.epoch_utc.isoformat()}; RA/Dec astrometric (ICRF axes, light time), az/el geometric "
            "topocentric (refraction removed)")
    return ScenarioFile(obs, [o.epoch_utc for o in obs], np.asarray(sc.truth_obs_gcrs[:n], dtype=float).reshape(-1, 6),
                        "GCRF", note)
