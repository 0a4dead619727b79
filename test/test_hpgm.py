"""H-PGM driver: configuration, stage sequence, determinism and a short NRHO slice."""
import numpy as np
import pytest

from hpgm_ros.filters.hpgm import METHODS, Filter, FilterConfig, kinematic_fit_iod
from hpgm_ros.filters.priors import UniformCharacteristics
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel

CHI2_6_999 = 22.46


@pytest.fixture(scope="module")
def nrho():
    sc = build_scenario("nrho", seed=1)
    return sc, AzElModel(sc.site, sc.model)


def test_config_validation():
    with pytest.raises(ValueError, match="method"):
        FilterConfig(method="nope")
    with pytest.raises(ValueError, match="n_particles"):
        FilterConfig(n_particles=10)
    with pytest.raises(ValueError, match="characteristics"):
        FilterConfig(fuse=("mass",))


def test_stage_sequences():
    assert [FilterConfig(method="hpgm").stage_for(k) for k in range(1, 5)] == ["pgm2", "pgm2", "pgm1", "pgm1"]
    assert [FilterConfig(method="pgm2-ukf").stage_for(k) for k in (2, 3)] == ["pgm2", "ukf"]
    assert [FilterConfig(method="pgm2-enkf").stage_for(k) for k in (2, 3)] == ["pgm2", "enkf"]
    assert FilterConfig(method="pgm1").stage_for(1) == "pgm1"
    assert FilterConfig(method="pgm2").stage_for(9) == "pgm2"
    kf = FilterConfig(method="kfpgm")
    assert [kf.stage_for(k) for k in (7, 8, 9)] == ["kf_buffer", "kf_iod", "pgm1"]


def _run(sc, sensor, cfg, n_obs, seed, bounds=None):
    f = Filter(cfg, sensor, bounds)
    st = f.initial_state()
    rng = np.random.default_rng(seed)
    infos = []
    for o in sc.observations[:n_obs]:
        st, info = f.update(st, o, rng)
        infos.append(info)
    return st, infos


def _nees(st, truth):
    m, P = st.mixture.moment_match()
    e = m - truth
    return float(e @ np.linalg.solve(P, e))


def test_short_hpgm_slice_is_consistent_and_deterministic(nrho):
    sc, sensor = nrho
    cfg = FilterConfig(method="hpgm", n_particles=3000)
    st, infos = _run(sc, sensor, cfg, 4, seed=3)
    assert [i.stage for i in infos] == ["pgm2", "pgm2", "pgm1", "pgm1"]
    assert all(i.accept_rate > 0.9 for i in infos[:2])
    t = sc.observations[3].t_s
    assert st.t_s == t
    assert _nees(st, sc.truth_eci(t)) < CHI2_6_999
    st2, _ = _run(sc, sensor, cfg, 4, seed=3)
    assert np.array_equal(st.particles, st2.particles)


def test_characteristics_fused_once_after_first_update(nrho):
    sc, sensor = nrho
    t1 = sc.observations[0].t_s
    from hpgm_ros.sensors.characteristics import characteristic

    rho = float(characteristic("range", sc.truth_eci(t1), t1, sc.site, sc.model))
    bounds = UniformCharacteristics({"range": (rho - 50000.0, rho + 50000.0)})
    cfg = FilterConfig(method="hpgm", n_particles=3000, fuse=("range",))
    st1, infos1 = _run(sc, sensor, cfg, 1, seed=4, bounds=bounds)
    # the bounds were applied: every particle at t1 is inside, and only a fraction of the pencil was
    assert np.all(bounds.indicator(st1.particles, t1, sc.site, sc.model))
    assert 0.05 < infos1[0].fused_fraction < 0.9
    st, infos = _run(sc, sensor, cfg, 2, seed=4, bounds=bounds)
    assert infos[0].fused == ("range",)
    assert infos[1].fused == ()
    assert st.characteristics_fused


def test_observation_older_than_estimate_is_refused(nrho):
    sc, sensor = nrho
    f = Filter(FilterConfig(method="hpgm", n_particles=1000), sensor)
    st, _ = f.update(f.initial_state(), sc.observations[1], np.random.default_rng(0))
    with pytest.raises(ValueError, match="older"):
        f.update(st, sc.observations[0], np.random.default_rng(0))


def test_kinematic_fit_iod_lies_on_the_last_line_of_sight(nrho):
    sc, sensor = nrho
    obs = sc.observations[:8]
    x = kinematic_fit_iod(obs, sensor, 2000, np.random.default_rng(5))
    assert x.shape == (2000, 6) and np.all(np.isfinite(x))
    # the degree-4 fit through 8 random ranges scatters, but the bulk points along the last LOS
    u = sensor.los_eci(np.array([obs[-1].az_rad, obs[-1].el_rad]), obs[-1].t_s)
    d = x[:, :3] - sensor.site_eci(obs[-1].t_s)
    cosang = (d @ u) / np.linalg.norm(d, axis=1)
    assert np.median(cosang) > 0.9


@pytest.mark.parametrize("method", ["pgm2-ukf", "pgm2-enkf", "pgm1"])
def test_baselines_run(nrho, method):
    sc, sensor = nrho
    st, infos = _run(sc, sensor, FilterConfig(method=method, n_particles=2000), 3, seed=6)
    assert st.mixture is not None and len(infos) == 3
    assert set(METHODS) >= {method}
