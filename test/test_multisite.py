"""Observations from several sites: the measurement model, PGM-II, PGM-I, the gate and the CRLB
take the site each measurement carries, bit-identically when it is the sensor's own."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hpgm_ros.analysis.crlb import crlb_along_truth, measurement_information
from hpgm_ros.astro.frames import COLLEGE_STATION, Site
from hpgm_ros.filters.gating import innovation_test
from hpgm_ros.filters.hpgm import Filter, FilterConfig
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm2 import MCMCConfig, PGM2Config, angles_log_likelihood
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel
from hpgm_ros.sensors.telescope import simulate_observations

TEIDE = Site(28.30, -16.51, 2390.0)


@pytest.fixture(scope="module")
def nrho():
    return build_scenario("nrho", seed=3)


def _cfg(method="hpgm"):
    return FilterConfig(method=method, n_particles=400, n_components=3,
                        pgm2=PGM2Config(mcmc=MCMCConfig(n_chains=50, burn_in=2, thin=1), components_per_ensemble=3))


def _run(filt, observations, seed=5):
    rng = np.random.default_rng(seed)
    state = filt.initial_state()
    for o in observations:
        state, _ = filt.update(state, o, rng)
    return state


def test_for_site_returns_self_for_none_or_own_site():
    m = AzElModel()
    assert m.for_site(None) is m
    assert m.for_site(Site(*COLLEGE_STATION.as_dict().values())) is m
    t = m.for_site(TEIDE)
    assert t.site == TEIDE and t.model == m.model and t.sigma_rad == m.sigma_rad
    assert m.for_site(TEIDE) is t          # memoised
    with pytest.raises(ValueError):
        m.for_site("Teide")


def test_filter_bit_identical_when_site_is_none_or_the_sensors(nrho):
    obs = nrho.observations[:4]             # 2 PGM-II + 2 PGM-I updates
    assert all(o.site == COLLEGE_STATION for o in obs)
    sensor = AzElModel(COLLEGE_STATION, nrho.model)
    with_site = _run(Filter(_cfg(), sensor), obs)
    without = _run(Filter(_cfg(), sensor), [replace(o, site=None) for o in obs])
    assert np.array_equal(with_site.particles, without.particles)
    assert np.array_equal(with_site.mixture.means, without.mixture.means)
    # a filter whose own sensor sits elsewhere routes every observation to College Station
    routed = _run(Filter(_cfg(), AzElModel(TEIDE, nrho.model)), obs)
    assert np.array_equal(routed.particles, with_site.particles)


def test_filter_uses_the_observation_site(nrho):
    """Teide observations fused by a College-Station filter == a Teide filter; the truth fits."""
    t = np.arange(4.0 * 3600.0, 4.0 * 3600.0 + 4 * 2400.0, 2400.0)
    obs = simulate_observations(t, nrho.truth_eci(t), TEIDE, nrho.model, np.random.default_rng(1),
                                sigma_rad=AzElModel().sigma_rad)
    a = _run(Filter(_cfg(), AzElModel(COLLEGE_STATION, nrho.model)), obs)
    b = _run(Filter(_cfg(), AzElModel(TEIDE, nrho.model)), [replace(o, site=None) for o in obs])
    assert np.array_equal(a.particles, b.particles)
    # the likelihood of the truth under its own site is ~ the Gaussian peak, under the wrong one nil
    cs = AzElModel(COLLEGE_STATION, nrho.model)
    x = nrho.truth_eci(obs[0].t_s)[None]
    assert angles_log_likelihood(x, obs[0], cs)[0] > 20.0
    assert angles_log_likelihood(x, replace(obs[0], site=COLLEGE_STATION), cs)[0] < -1e6


def test_gate_takes_the_site(nrho):
    t0 = 4.0 * 3600.0
    x = nrho.truth_eci(t0)
    cov = np.diag([100.0**2] * 3 + [1e-3**2] * 3)
    mix = GaussianMixture.from_components([1.0], x[None], cov[None])
    cs, te = AzElModel(COLLEGE_STATION, nrho.model), AzElModel(TEIDE, nrho.model)
    z = te.predict(x, t0)
    sig = np.full(2, cs.sigma_rad)
    g_site = innovation_test(mix, t0, z, sig, cs, site=TEIDE)
    g_ref = innovation_test(mix, t0, z, sig, te)
    assert np.array_equal(g_site.d2, g_ref.d2) and g_site.d2_min < 1e-9
    assert innovation_test(mix, t0, z, sig, cs).d2_min > 1e6      # the wrong site refuses it


def test_crlb_per_epoch_sites(nrho):
    t = nrho.observation_times_s[:6]
    x = nrho.truth_eci(t)
    cs, te = AzElModel(COLLEGE_STATION, nrho.model), AzElModel(TEIDE, nrho.model)
    assert np.array_equal(measurement_information(x, t, cs, [None] * 6), measurement_information(x, t, cs))
    mixed = [TEIDE, None, TEIDE, COLLEGE_STATION, None, TEIDE]
    info = measurement_information(x, t, cs, mixed)
    for j, s in enumerate(mixed):
        ref = measurement_information(x[j:j + 1], t[j:j + 1], te if s == TEIDE else cs)[0]
        np.testing.assert_allclose(info[j], ref, rtol=1e-12, atol=0.0)
    box = _cfg().prior_box
    all_teide = crlb_along_truth(x, t, cs, box, sites=[TEIDE] * 6)
    ref = crlb_along_truth(x, t, te, box)
    np.testing.assert_allclose(all_teide["cov_inertial"], ref["cov_inertial"], rtol=1e-9)
    with pytest.raises(ValueError):
        measurement_information(x, t, cs, [TEIDE])
