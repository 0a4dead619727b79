"""FilterConfig: nested per-stage settings (one name per knob), errors naming the parameter, and a
versioned persistence fingerprint of every setting that gives an estimate its meaning."""
from dataclasses import fields, replace

import pytest

from hpgm_ros.filters.hpgm import FINGERPRINT_VERSION, RUNTIME_ONLY_SETTINGS, Filter, FilterConfig, schedule_for
from hpgm_ros.filters.kfpgm import KFPGMConfig
from hpgm_ros.filters.pgm1 import EKF, PGM1Config
from hpgm_ros.filters.refine import RefineConfig
from hpgm_ros.filters.sigma_points import UnscentedParams
from hpgm_ros.filters.stages import KFBufferStage, KFIODStage, PGM1Stage, PGM2Stage, UKFStage
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.tracking.persistence import config_fingerprint

#: v2 fingerprints (nested layout) of three configurations: a change here means every state file
#: saved by such a configuration stops resuming, which has to be on purpose (docs/CHANGELOG.md)
FINGERPRINTS = {
    "default": "v2:532d49004924c274d911a5f54c6dbba5e90ae0ea41d89f81de4056c1e26d45a9",
    "custom": "v2:328bfb453c3debfd2a2f70002ce88798af1edfa109a2047f119da74f8e9d7dbd",
    "node-defaults": "v2:5b353a29141b0af2678940a57c7a2925d2f7ebd673c788cef97e36f3608ff7a5",
}
CUSTOM = dict(method="kfpgm", kf=KFPGMConfig(5, 3, (1e5, 4e5)), ukf=UnscentedParams(alpha=0.5),
              pgm1=PGM1Config("ekf", "resample"), fuse=("range", "jacobi"))


@pytest.fixture(scope="module")
def sensor():
    sc = build_scenario("nrho", seed=1)
    return AzElModel(sc.site, sc.model)


def test_fingerprints_are_versioned_and_pinned(sensor):
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from
    node = filter_config_from({**{p.name: p.default for p in PARAMETERS}, "filter.method": "hpgm"})
    got = {"default": FilterConfig(method="hpgm"), "custom": FilterConfig(**CUSTOM), "node-defaults": node}
    prints = {k: config_fingerprint(c, sensor) for k, c in got.items()}
    assert all(p.startswith(FINGERPRINT_VERSION + ":") and len(p) == 3 + 64 for p in prints.values())
    assert prints == FINGERPRINTS


def test_the_fingerprint_covers_every_setting_but_the_runtime_ones(sensor):
    base = config_fingerprint(FilterConfig(), sensor)
    for changed in (dict(pgm1=PGM1Config(variant="ekf")), dict(kf=KFPGMConfig(poly_degree=2)),
                    dict(refine=RefineConfig(max_history=100)), dict(ukf=UnscentedParams(kappa=1.0)),
                    dict(n_particles=20001), dict(gate_probability=0.5)):
        assert config_fingerprint(FilterConfig(**changed), sensor) != base, changed
    assert set(FilterConfig().fingerprint_dict()) == {f.name for f in fields(FilterConfig)} - set(RUNTIME_ONLY_SETTINGS)
    for changed in (dict(propagator="numba"), dict(large_n_threshold=10)):
        assert config_fingerprint(FilterConfig(**changed), sensor) == base, changed


def test_the_default_method_is_hpgm_refine_with_its_own_fingerprint(sensor):
    from hpgm_ros.filters.hpgm import DEFAULT_METHOD
    from hpgm_ros.nodes.tracker import PARAMETERS, filter_config_from
    node = filter_config_from({p.name: p.default for p in PARAMETERS})
    assert DEFAULT_METHOD == "hpgm-refine" == FilterConfig().method == node.method
    # a state saved by the paper's hpgm is not resumed by the default filter (nor the reverse)
    assert config_fingerprint(FilterConfig(), sensor) != FINGERPRINTS["default"]


def test_from_dict_takes_nested_mappings_and_names_unknown_keys():
    cfg = FilterConfig.from_dict({"method": "kfpgm", "kf": {"fit_observations": 5, "poly_degree": 3,
                                                            "range_km": [1e5, 4e5]},
                                  "ukf": {"alpha": 0.5}, "pgm1": {"variant": "ekf", "posterior": "resample"},
                                  "fuse": ["range", "jacobi"]})
    assert cfg == FilterConfig(**CUSTOM) and hash(cfg) == hash(FilterConfig(**CUSTOM))
    deep = FilterConfig.from_dict({"pgm2": {"mcmc": {"n_chains": 51}}}, base=cfg)
    assert deep.pgm2.mcmc.n_chains == 51 and deep.kf == cfg.kf and deep.pgm2.evidence == cfg.pgm2.evidence
    assert FilterConfig.from_dict({"pgm1": PGM1Config("ukf")}).pgm1.variant == "ukf"
    with pytest.raises(ValueError, match=r"pgm2\.mcmc\.n_chain.*choose from.*pgm2\.mcmc\.n_chains"):
        FilterConfig.from_dict({"pgm2": {"mcmc": {"n_chain": 5}}})
    with pytest.raises(ValueError, match="kf_poly_degree"):  # the flat names of before are gone
        FilterConfig.from_dict({"kf_poly_degree": 1})
    with pytest.raises(ValueError, match="kf.poly_degree"):  # the nested class validates
        FilterConfig.from_dict({"kf": {"poly_degree": 9}})


def test_replace_takes_the_nested_settings():
    cfg = FilterConfig(pgm1=PGM1Config(variant="ukf"))
    assert replace(cfg, kf=KFPGMConfig(poly_degree=2)).pgm1.variant == "ukf"
    with pytest.raises(TypeError):
        replace(cfg, kf_poly_degree=2)


@pytest.mark.parametrize("kw, name", [
    (dict(pgm1={"variant": "kalman"}), "pgm1.variant"),
    (dict(pgm1={"posterior": "gaussian"}), "pgm1.posterior"),
    (dict(kf={"fit_observations": 1, "poly_degree": 1}), "kf.fit_observations"),
    (dict(kf={"poly_degree": 8}), "kf.poly_degree"),
    (dict(kf={"range_km": (5e5, 1e5)}), "kf.range_km"),
    (dict(ukf={"alpha": 0.0}), "ukf.alpha"),
    (dict(ukf={"beta": float("nan")}), "ukf.beta"),
    (dict(n_pgm2=0), "n_pgm2"),
    (dict(min_points=1), "min_points"),
    (dict(prior_velocity_km_s=-1.0), "prior_velocity_km_s"),
    (dict(fuse_order="during"), "fuse_order"),
    (dict(fuse=("range", "mass")), "fuse"),
])
def test_errors_name_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        FilterConfig.from_dict(kw)


def test_unknown_and_mistyped_keywords_are_refused():
    with pytest.raises(TypeError, match="no_such_knob"):
        FilterConfig(no_such_knob=1)
    with pytest.raises(ValueError, match="no_such_knob"):
        FilterConfig.from_dict({"no_such_knob": 1})
    with pytest.raises(TypeError, match="PGM1Config"):
        FilterConfig(pgm1="ekf")


def test_each_method_is_a_schedule_of_stages(sensor):
    sched = schedule_for(FilterConfig(method="hpgm", n_pgm2=3, pgm1=PGM1Config(variant="ekf")))
    assert isinstance(sched.stage(3), PGM2Stage) and isinstance(sched.stage(4), PGM1Stage)
    assert isinstance(sched.stage(4).variant, EKF) and sched.stage(4).posterior == "transform"
    assert isinstance(schedule_for(FilterConfig(method="pgm2-ukf", ukf=UnscentedParams(kappa=1.0))).stage(3), UKFStage)
    assert schedule_for(FilterConfig(method="pgm2-ukf", ukf=UnscentedParams(kappa=1.0))).stage(3).params.kappa == 1.0
    enkf = schedule_for(FilterConfig(method="pgm2-enkf", pgm1=PGM1Config(variant="ukf"))).stage(3)
    assert (enkf.name, enkf.n_components, enkf.posterior, enkf.variant.name) == ("enkf", 1, "resample", "enkf")
    kf = schedule_for(FilterConfig(method="kfpgm", kf=KFPGMConfig(3, 2)))
    assert [type(kf.stage(k)) for k in (1, 2, 3, 4, 50)] == [KFBufferStage, KFBufferStage, KFIODStage,
                                                              PGM1Stage, PGM1Stage]
    assert kf.stage(4).posterior == "resample"  # the baselines resample (docs/ACCEPTANCE.md)
    assert Filter(FilterConfig(method="pgm1"), sensor).schedule.stage(1).name == "pgm1"
