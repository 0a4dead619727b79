"""Named force models of the ephemeris dynamics (analysis.models.build_models presets)."""
from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pytest

from hpgm_ros.analysis.models import DEFAULT_AMR_M2_PER_KG, FORCE_MODELS, build_models
from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.astro.frames import COLLEGE_STATION
from hpgm_ros.astro.propagation import EphemerisModel
from hpgm_ros.scenarios.realsky import FORCE_MODEL_NAMES, epoch_jd_tdb

EPOCH = datetime(2022, 1, 15, tzinfo=timezone.utc)


def _models(**kw):
    base = dict(frames="iers", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD, angles="radec",
                dynamics="ephemeris")
    base.update(kw)
    return build_models(**base)


def test_presets_are_named_alike_in_both_modules():
    assert FORCE_MODELS == FORCE_MODEL_NAMES
    assert FORCE_MODELS[:3] == ("point-mass", "j2", "j2-srp")


def test_point_mass_is_the_default_ephemeris_model():
    m = _models()
    d = m.describe()
    assert d["force_model"] == "point-mass" and d["amr_m2_per_kg"] is None
    rhs, ref = m.dynamics.rhs, EphemerisModel(epoch_jd_tdb(EPOCH)).rhs
    assert not rhs.j2 and rhs.area_to_mass_m2_kg == 0.0
    assert (rhs.gm_e, rhs.gm_m, rhs.gm_s, rhs.gm_s_direct) == (ref.gm_e, ref.gm_m, ref.gm_s, ref.gm_s_direct)
    x = np.array([[7000.0, 100.0, -300.0, 0.5, 7.2, 1.0], [300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    a = m.dynamics.propagate_eci(x, 0.0, 40000.0)
    b = EphemerisModel(epoch_jd_tdb(EPOCH)).propagate_eci(x, 0.0, 40000.0)
    np.testing.assert_array_equal(a.states_eci, b.states_eci)


def test_srp_presets_carry_the_area_to_mass_ratio_and_refuse_misuse():
    m = _models(force_model="j2-srp", amr_m2_per_kg=0.027, reflectivity_cr=1.3)
    d = m.describe()
    assert (d["force_model"], d["amr_m2_per_kg"], d["reflectivity_cr"]) == ("j2-srp", 0.027, 1.3)
    assert m.dynamics.rhs.j2 and m.dynamics.area_to_mass_m2_kg == 0.027
    assert _models(force_model="j2-srp").describe()["amr_m2_per_kg"] == DEFAULT_AMR_M2_PER_KG
    j2 = _models(force_model="j2")
    assert j2.dynamics.rhs.j2 and j2.dynamics.area_to_mass_m2_kg == 0.0
    assert j2.describe()["amr_m2_per_kg"] is None
    with pytest.raises(ValueError, match="SRP"):
        _models(force_model="j2", amr_m2_per_kg=0.02)
    with pytest.raises(ValueError, match="force_model must be one of"):
        _models(force_model="j2-moon")
    with pytest.raises(ValueError, match=">= 0"):
        _models(force_model="j2-srp", amr_m2_per_kg=-1.0)
    with pytest.raises(ValueError, match="point masses only"):
        build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD, force_model="j2")
    with pytest.raises(ValueError, match="point masses only"):
        _models(dynamics="cr3bp", force_model="j2-srp")
    paper = build_models(frames="paper", epoch_utc=EPOCH, site=COLLEGE_STATION, sigma_rad=ARCSEC_RAD)
    assert paper.describe()["force_model"] == "point-mass"


def test_with_area_to_mass_is_a_copy_sharing_the_ephemeris():
    m = _models(force_model="j2-srp", amr_m2_per_kg=0.01).dynamics
    m2 = m.with_area_to_mass(0.03)
    assert m.area_to_mass_m2_kg == 0.01 and m2.area_to_mass_m2_kg == 0.03
    assert m2.rhs.ephemeris is m.rhs.ephemeris and m2.rhs.j2
    x = np.array([[300000.0, 1e5, 2e4, -0.3, 0.6, 0.1]])
    d1 = m.propagate_eci(x, 0.0, 5 * 86400.0).states_eci - m.with_area_to_mass(0.0).propagate_eci(
        x, 0.0, 5 * 86400.0).states_eci
    d3 = m2.propagate_eci(x, 0.0, 5 * 86400.0).states_eci - m.with_area_to_mass(0.0).propagate_eci(
        x, 0.0, 5 * 86400.0).states_eci
    # SRP displacement grows linearly with the ratio (to first order): 0.03 gives ~3x 0.01's.
    assert 10.0 < np.linalg.norm(d1[0, :3]) and abs(np.linalg.norm(d3[0, :3]) / np.linalg.norm(d1[0, :3]) - 3) < 0.05
