"""The one factory of frame model x angles x dynamics x force model (hpgm_ros.scenarios.factory).

``track``/tests (analysis.models.build_models), ``experiment`` and the nodes build their models
here: the same choices give the same classes and parameters, the enums are the CLI/JSON strings,
and a combination one frame model cannot do is refused with its reason.
"""
from __future__ import annotations

import json
import math
from datetime import datetime, timezone

import pytest

from hpgm_ros.analysis.models import ANGLES, DYNAMICS_NAMES, FRAMES, TrackingModels, build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel
from hpgm_ros.astro.propagation import EphemerisModel, MoonFrameCR3BPModel
from hpgm_ros.nodes.common import frame_model_from, sensor_and_dynamics_from
from hpgm_ros.scenarios import factory
from hpgm_ros.scenarios.factory import AnglesName, DynamicsName, FramesName
from hpgm_ros.sensors.angles import AstrometricRaDecModel, TopocentricAzElModel
from hpgm_ros.sensors.measurements import AzElModel

EPOCH = datetime(2024, 5, 3, 2, 41, 15, tzinfo=timezone.utc)


def test_the_enums_are_the_parameter_strings():
    assert FRAMES == ("paper", "iers") and ANGLES == ("azel", "radec") and DYNAMICS_NAMES == ("cr3bp", "ephemeris")
    assert FramesName.IERS == "iers" and f"{FramesName.IERS}" == "iers" and str(DynamicsName.CR3BP) == "cr3bp"
    assert json.dumps({"angles": AnglesName.RADEC}) == '{"angles": "radec"}'
    with pytest.raises(ValueError, match=r"frames must be one of \('paper', 'iers'\), got 'moon'"):
        factory.build_models(frames="moon", epoch_utc=EPOCH, site=COLLEGE_STATION)


def test_each_frame_model_builds_its_own_models():
    paper = build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD)
    assert isinstance(paper, TrackingModels) and type(paper.sensor) is AzElModel and paper.dynamics is None
    assert paper.frame_model == FrameModel(epoch_utc=EPOCH) and paper.sensor.sigma_rad == ARCSEC_RAD
    iers = build_models(frames="iers", epoch_utc=EPOCH, site=COLLEGE_STATION, angles="radec", dynamics="ephemeris")
    assert type(iers.sensor) is AstrometricRaDecModel and iers.sensor.astrometric
    assert isinstance(iers.dynamics, EphemerisModel) and iers.describe()["frames"] == "iers"
    cr = build_models(frame_model=iers.frame_model, site=COLLEGE_STATION)  # frames from the model
    assert cr.frames == "iers" and type(cr.sensor) is TopocentricAzElModel
    assert isinstance(cr.dynamics, MoonFrameCR3BPModel)


def test_the_paper_frames_refuse_what_they_cannot_model():
    for kw, why in (({"dynamics": "ephemeris"}, "needs frames 'iers'"), ({"angles": "radec"}, "real-sky filter"),
                    ({"force_model": "j2"}, "point masses only")):
        with pytest.raises(ValueError, match=why):
            build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, **kw)
    with pytest.raises(ValueError, match="not 'paper'"):
        build_models(frames="paper", frame_model=factory.frame_model_for("iers", EPOCH), site=COLLEGE_STATION)


def test_the_nodes_use_the_same_factory():
    params = {"epoch_utc": EPOCH.isoformat(), "moon_plane_tilt_deg": 5.0, "frames": "paper"}
    model = frame_model_from(params)
    assert model == FrameModel(epoch_utc=EPOCH, moon_plane_tilt_rad=math.radians(5.0))
    sensor, dyn = sensor_and_dynamics_from(params, COLLEGE_STATION, model)
    assert sensor == AzElModel(COLLEGE_STATION, model) and dyn is None
    real = dict(params, frames="iers", angles="radec", dynamics="ephemeris")
    rmodel = frame_model_from(real)
    sensor, dyn = sensor_and_dynamics_from(real, COLLEGE_STATION, rmodel, sigma_rad=2 * ARCSEC_RAD)
    built = build_models(frame_model=rmodel, site=COLLEGE_STATION, angles="radec", dynamics="ephemeris",
                         sigma_rad=2 * ARCSEC_RAD)
    assert sensor == built.sensor and type(dyn) is type(built.dynamics)
    assert dyn.epoch_jd_tdb == built.dynamics.epoch_jd_tdb


def test_scenario_args_put_a_scenario_in_the_frame_model():
    paper = FrameModel(epoch_utc=EPOCH)
    assert factory.scenario_args(paper, "ephemeris") == {"model": paper}
    iers = factory.frame_model_for("iers", EPOCH)
    assert factory.scenario_args(iers, "cr3bp") == {"epoch_utc": iers.epoch_utc, "frames": "iers", "dynamics": "cr3bp"}


def test_known_stages_are_the_stages_the_methods_run():
    from hpgm_ros.filters.hpgm import METHODS, FilterConfig, schedule_for
    from hpgm_ros.msg.convert import message_stage
    from hpgm_ros.msg.types import KNOWN_STAGES

    emitted = {"prior"}
    for method in METHODS:
        cfg = FilterConfig(method=method, n_particles=100)
        emitted |= {schedule_for(cfg).stage(k).name for k in range(1, 40)}
    assert emitted == set(KNOWN_STAGES)
    assert all(message_stage(s) == s for s in KNOWN_STAGES)  # one spelling: no conversion needed


def test_the_method_registry_keeps_each_schedule():
    from hpgm_ros.filters.hpgm import METHOD_DEFINITIONS, METHODS, FilterConfig

    assert METHODS == ("hpgm", "hpgm-refine", "pgm1", "pgm2", "pgm2-ukf", "pgm2-enkf", "kfpgm") == tuple(METHOD_DEFINITIONS)
    want = {"hpgm": ["pgm2", "pgm2", "pgm1"], "hpgm-refine": ["pgm2", "pgm2", "pgm1"], "pgm1": ["pgm1"] * 3,
            "pgm2": ["pgm2"] * 3, "pgm2-ukf": ["pgm2", "pgm2", "ukf"], "pgm2-enkf": ["pgm2", "pgm2", "enkf"]}
    for method, stages in want.items():
        cfg = FilterConfig(method=method, n_particles=100)
        assert [cfg.stage_for(k) for k in (1, 2, 3)] == stages, method
    kf = FilterConfig(method="kfpgm", n_particles=100)
    n = kf.kf.fit_observations
    assert [kf.stage_for(k) for k in (n - 1, n, n + 1)] == ["kf_buffer", "kf_iod", "pgm1"]
