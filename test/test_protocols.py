"""Every frame, angles and dynamics model implements the Protocol its layer owns (structural typing).

The filters, the gate, the CRLB and the scenarios name :class:`hpgm_ros.astro.protocols.Frames`,
:class:`hpgm_ros.astro.protocols.DynamicsModel` and :class:`hpgm_ros.sensors.protocols.AnglesModel`,
never a concrete class: these checks fail when a model loses a member the seams call.
"""
from __future__ import annotations

import numpy as np
import pytest

from hpgm_ros.astro.frames import COLLEGE_STATION, FrameModel, site_state_eci, synodic_to_eci
from hpgm_ros.astro.iers_frames import IersFrameModel, frame_model_name
from hpgm_ros.astro.propagation import CR3BPModel, EphemerisModel, MoonFrameCR3BPModel
from hpgm_ros.astro.protocols import DynamicsModel, Frames
from hpgm_ros.sensors.angles import AstrometricRaDecModel, TopocentricAzElModel, make_angles_model
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.protocols import AnglesModel

FRAMES = [FrameModel(), IersFrameModel()]


@pytest.mark.parametrize("model", FRAMES, ids=lambda m: type(m).__name__)
def test_frame_models_are_frames(model):
    assert isinstance(model, Frames)
    assert frame_model_name(model) == model.name
    # the module functions answer through the model's own methods (one code path per world)
    t = np.array([0.0, 3600.0])
    assert np.array_equal(site_state_eci(COLLEGE_STATION, t, model), model.site_state_eci(COLLEGE_STATION, t))
    x = np.array([0.9, 0.0, 0.1, 0.0, 0.2, 0.0])
    assert np.array_equal(synodic_to_eci(x, 10.0, model), model.synodic_to_eci(x, 10.0))
    back = model.eci_to_synodic(model.synodic_to_eci(x, 10.0), 10.0)
    assert np.allclose(back, x, rtol=0, atol=1e-12)


def test_paper_and_real_sky_differ_where_they_should():
    paper, iers = FRAMES
    assert (paper.circular_moon, paper.has_barycentric_motion) == (True, False)
    assert (iers.circular_moon, iers.has_barycentric_motion) == (False, True)
    assert (paper.inertial_frame, iers.inertial_frame) == ("ECI", "GCRS")
    t = np.array([0.0, 60.0])
    with pytest.raises(ValueError, match="barycentric"):  # the paper frames do not know it: refused, not guessed
        paper.earth_velocity_bcrs(t)
    assert iers.earth_velocity_bcrs(t).shape == (2, 3)


@pytest.mark.parametrize("sensor", [
    AzElModel(),
    TopocentricAzElModel(model=FrameModel()),
    TopocentricAzElModel(),
    AstrometricRaDecModel(),
    AstrometricRaDecModel(model=FrameModel(), astrometric=False),
], ids=lambda s: f"{type(s).__name__}-{s.model.name}")
def test_angles_models_are_angles_models(sensor):
    assert isinstance(sensor, AnglesModel)
    assert isinstance(sensor.model, Frames)
    assert sensor.kind in ("azel", "radec")
    # the line-of-sight arguments put the measured direction on the model's line
    x = np.array([3.0e5, 1.0e5, 5.0e4, 0.1, 0.5, 0.0])
    z = sensor.predict(x, 100.0)
    args = sensor.line_of_sight_args(z, np.array([1e-6, 1e-6]), 100.0)
    assert len(args) == 6 and np.shape(args[4]) == (3,) and np.shape(args[5]) == (3, 3)


def test_make_angles_model_keeps_the_paper_class_in_the_paper_frames():
    assert type(make_angles_model("azel", COLLEGE_STATION, FrameModel())) is AzElModel
    assert type(make_angles_model("azel", COLLEGE_STATION, IersFrameModel())) is TopocentricAzElModel
    assert make_angles_model("radec", COLLEGE_STATION, IersFrameModel()).astrometric
    assert not make_angles_model("radec", COLLEGE_STATION, FrameModel()).astrometric


def test_dynamics_models_are_dynamics_models():
    models = [CR3BPModel(FrameModel()), CR3BPModel(IersFrameModel()), MoonFrameCR3BPModel(IersFrameModel()),
              EphemerisModel(2460433.6)]
    for m in models:
        assert isinstance(m, DynamicsModel), type(m).__name__
    assert not isinstance(FrameModel(), DynamicsModel)  # propagate_eci tells the two apart by this
    assert CR3BPModel(FrameModel())._real is None and CR3BPModel(IersFrameModel())._real is not None


def test_propagate_eci_takes_a_dynamics_model_or_the_paper_frames():
    from hpgm_ros.astro.propagation import propagate_eci

    x = np.array([[3.0e5, 1.0e5, 5.0e4, 0.1, 0.5, 0.0]])
    a = propagate_eci(x, 0.0, 600.0, FrameModel())
    b = propagate_eci(x, 0.0, 600.0, CR3BPModel(FrameModel()))
    assert np.array_equal(a.states_eci, b.states_eci)
    with pytest.raises(ValueError, match="no CR3BP ECI"):
        propagate_eci(x, 0.0, 600.0, IersFrameModel())
