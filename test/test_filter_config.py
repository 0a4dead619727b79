"""FilterConfig: nested per-stage settings, the flat keywords of before, errors naming the parameter,
and a persistence fingerprint that the nesting did not change."""
from dataclasses import replace

import pytest

from hpgm_ros.filters.hpgm import FLAT_ALIASES, Filter, FilterConfig, schedule_for
from hpgm_ros.filters.kfpgm import KFPGMConfig
from hpgm_ros.filters.pgm1 import EKF, PGM1Config
from hpgm_ros.filters.sigma_points import UnscentedParams
from hpgm_ros.filters.stages import KFBufferStage, KFIODStage, PGM1Stage, PGM2Stage, UKFStage
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.persistence import config_fingerprint

#: fingerprints written by the flat FilterConfig of commit 41245b2 (before the nesting)
FINGERPRINTS = {
    "default": "d706d47ea34e31903f348df2422a7bd99323600d9fde422d975b7f1e34c40181",
    "custom": "58683a379a9f725506a7412b5bcc2266a58ad08b7ce477ba1e7d49f3815ab6c5",
    "node-defaults": "01c3372db7ca68ff48a19e48b28a880e12b2d2922106a52367fed74ea37fbff9",
}
CUSTOM = dict(method="kfpgm", kf_fit_observations=5, kf_poly_degree=3, kf_range_km=(1e5, 4e5), ukf_alpha=0.5,
              pgm1_variant="ekf", pgm1_posterior="resample", fuse=("range", "jacobi"))


@pytest.fixture(scope="module")
def sensor():
    sc = build_scenario("nrho", seed=1)
    return AzElModel(sc.site, sc.model)


def test_fingerprint_is_stable_across_the_nesting(sensor):
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from
    # the fingerprints of 41245b2 are of its default method, the paper's hpgm (the default is now hpgm-refine)
    node = filter_config_from({**{p.name: p.default for p in PARAMETERS}, "method": "hpgm"})
    got = {"default": FilterConfig(method="hpgm"), "custom": FilterConfig(**CUSTOM), "node-defaults": node}
    assert {k: config_fingerprint(c, sensor) for k, c in got.items()} == FINGERPRINTS


def test_the_default_method_is_hpgm_refine_with_its_own_fingerprint(sensor):
    from hpgm_ros.filters.hpgm import DEFAULT_METHOD
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from
    node = filter_config_from({p.name: p.default for p in PARAMETERS})
    assert DEFAULT_METHOD == "hpgm-refine" == FilterConfig().method == node.method
    assert "refine" in FilterConfig().as_flat_dict() and "refine" not in FilterConfig(method="hpgm").as_flat_dict()
    # a state saved by the paper's hpgm is not resumed by the default filter (nor the reverse)
    assert config_fingerprint(FilterConfig(), sensor) != FINGERPRINTS["default"]


def test_flat_and_nested_construction_agree():
    nested = FilterConfig(method="kfpgm", pgm1=PGM1Config("ekf", "resample"), kf=KFPGMConfig(5, 3, (1e5, 4e5)),
                          ukf=UnscentedParams(alpha=0.5), fuse=("range", "jacobi"))
    flat = FilterConfig(**CUSTOM)
    assert nested == flat and hash(nested) == hash(flat)
    for name, (outer, inner) in FLAT_ALIASES.items():  # the flat names stay readable
        assert getattr(flat, name) == getattr(getattr(flat, outer), inner)
    assert flat.as_flat_dict()["kf_poly_degree"] == 3 and len(flat.as_flat_dict()) == 21


def test_replace_takes_flat_and_nested_names():
    cfg = FilterConfig(pgm1_variant="ukf")
    assert replace(cfg, kf_poly_degree=2).kf == KFPGMConfig(poly_degree=2)
    assert replace(cfg, kf_poly_degree=2).pgm1.variant == "ukf"
    assert replace(cfg, pgm1=PGM1Config(posterior="resample")).pgm1_variant == "enkf"
    # a flat keyword overrides the same setting of a nested object given with it
    assert FilterConfig(pgm1=PGM1Config("ekf"), pgm1_variant="ukf").pgm1 == PGM1Config("ukf")


@pytest.mark.parametrize("kw, name", [
    (dict(pgm1_variant="kalman"), "pgm1_variant"),
    (dict(pgm1_posterior="gaussian"), "pgm1_posterior"),
    (dict(kf_fit_observations=1, kf_poly_degree=1), "kf_fit_observations"),
    (dict(kf_poly_degree=8), "kf_poly_degree"),
    (dict(kf_range_km=(5e5, 1e5)), "kf_range_km"),
    (dict(ukf_alpha=0.0), "ukf_alpha"),
    (dict(ukf_beta=float("nan")), "ukf_beta"),
    (dict(n_pgm2=0), "n_pgm2"),
    (dict(min_points=1), "min_points"),
    (dict(prior_velocity_km_s=-1.0), "prior_velocity_km_s"),
    (dict(fuse_order="during"), "fuse_order"),
    (dict(fuse=("range", "mass")), "fuse"),
])
def test_errors_name_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        FilterConfig(**kw)


def test_unknown_and_mistyped_keywords_are_refused():
    with pytest.raises(TypeError, match="no_such_knob"):
        FilterConfig(no_such_knob=1)
    with pytest.raises(TypeError, match="PGM1Config"):
        FilterConfig(pgm1="ekf")


def test_each_method_is_a_schedule_of_stages(sensor):
    sched = schedule_for(FilterConfig(method="hpgm", n_pgm2=3, pgm1_variant="ekf"))
    assert isinstance(sched.stage(3), PGM2Stage) and isinstance(sched.stage(4), PGM1Stage)
    assert isinstance(sched.stage(4).variant, EKF) and sched.stage(4).posterior == "transform"
    assert isinstance(schedule_for(FilterConfig(method="pgm2-ukf", ukf_kappa=1.0)).stage(3), UKFStage)
    assert schedule_for(FilterConfig(method="pgm2-ukf", ukf_kappa=1.0)).stage(3).params.kappa == 1.0
    enkf = schedule_for(FilterConfig(method="pgm2-enkf", pgm1_variant="ukf")).stage(3)
    assert (enkf.name, enkf.n_components, enkf.posterior, enkf.variant.name) == ("enkf", 1, "resample", "enkf")
    kf = schedule_for(FilterConfig(method="kfpgm", kf_fit_observations=3, kf_poly_degree=2))
    assert [type(kf.stage(k)) for k in (1, 2, 3, 4, 50)] == [KFBufferStage, KFBufferStage, KFIODStage,
                                                              PGM1Stage, PGM1Stage]
    assert kf.stage(4).posterior == "resample"  # the baselines resample (docs/ACCEPTANCE.md)
    assert Filter(FilterConfig(method="pgm1"), sensor).schedule.stage(1).name == "pgm1"
