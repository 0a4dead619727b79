"""Each component's particles gathered once per PGM-I update (:class:`ComponentRows`) and shared by
the gate, the EnKF, the linearity check and the posterior transform: the same rows as each step's
own gather, so the same results, and the shared rows are really the ones used."""
import numpy as np
import pytest

from hpgm_ros.astro.constants import ARCSEC_RAD
from hpgm_ros.filters.component_rows import ComponentRows
from hpgm_ros.filters.gating import innovation_test
from hpgm_ros.filters.mixture import GaussianMixture
from hpgm_ros.filters.pgm1 import linearization_error, pgm1_update, transform_particles
from hpgm_ros.sensors.measurement import AnglesMeasurement
from hpgm_ros.sensors.measurements import AzElModel

SENSOR = AzElModel()
T_S = 7200.0
TRUTH = np.array([-250000.0, 200000.0, 90000.0, -0.4, 0.6, 0.1])
SIG = np.array([1.5, 1.5]) * ARCSEC_RAD


def _case():
    rng = np.random.default_rng(11)
    A = rng.standard_normal((6, 6)) * np.array([30.0, 30.0, 30.0, 1e-3, 1e-3, 1e-3])[:, None]
    P = A @ A.T + np.diag([100.0] * 3 + [1e-6] * 3)
    means = TRUTH + np.array([[0.0] * 6, [90.0, 0, -40.0, 0, 0, 0], [-60.0, 50.0, 0, 0, 0, 0]])
    prior = GaussianMixture.from_components([0.5, 0.3, 0.2], means, np.stack([P, 1.5 * P, 0.7 * P]))
    parts, labels = prior.sample(3000, rng, return_labels=True)
    meas = AnglesMeasurement(T_S, SENSOR.predict(TRUTH, T_S), SIG)
    return prior, parts, labels, meas


def test_rows_are_each_components_rows_in_order():
    prior, parts, labels, meas = _case()
    z = SENSOR.predict(parts, T_S)
    rows = ComponentRows(labels, prior.n_components, parts, z)
    for i in range(prior.n_components):
        assert np.array_equal(rows.particles[i], parts[labels == i])
        assert np.array_equal(rows.z[i], z[labels == i]) and rows.count(i) == np.count_nonzero(labels == i)
        assert rows.particles[i].flags.c_contiguous and rows.particles[i].base is None
    assert ComponentRows(labels, prior.n_components, parts).z is None
    with pytest.raises(ValueError):
        ComponentRows(labels[:-1], prior.n_components, parts)


def test_shared_rows_give_the_same_update_and_are_used():
    prior, parts, labels, meas = _case()
    z = SENSOR.predict(parts, T_S)
    rows = ComponentRows(labels, prior.n_components, parts, z)
    g = innovation_test(prior, T_S, meas.z, meas.sigma_rad, SENSOR, parts, labels, particle_z=z)
    g_r = innovation_test(prior, T_S, meas.z, meas.sigma_rad, SENSOR, parts, labels, particle_z=z, rows=rows)
    assert np.allclose(g_r.d2, g.d2, rtol=1e-12, atol=0) and np.allclose(g_r.S, g.S, rtol=1e-12, atol=0)
    kw = dict(variant="enkf", particles=parts, labels=labels, particle_z=z)
    post, log_l = pgm1_update(prior, meas, SENSOR, **kw)
    post_r, log_l_r = pgm1_update(prior, meas, SENSOR, **kw, rows=rows)
    assert np.allclose(post_r.means, post.means, rtol=1e-12, atol=0)
    assert np.allclose(post_r.covs, post.covs, rtol=1e-10, atol=0) and np.allclose(log_l_r, log_l, rtol=1e-12)
    lin = linearization_error(prior, parts, labels, meas, SENSOR, particle_z=z)
    assert np.allclose(linearization_error(prior, parts, labels, meas, SENSOR, particle_z=z, rows=rows), lin,
                       rtol=1e-12)
    x, lab = transform_particles(prior, post, parts, labels, 3000, np.random.default_rng(3))
    x_r, lab_r = transform_particles(prior, post, parts, labels, 3000, np.random.default_rng(3), rows=rows)
    assert np.array_equal(lab_r, lab) and np.allclose(x_r, x, rtol=1e-12, atol=0)
    # the rows handed over are what the steps use: other angles move the gate and the EnKF,
    # other particles move the transform
    shifted = ComponentRows(labels, prior.n_components, parts, z + np.array([0.0, 5.0 * SIG[1]]))
    assert not np.allclose(innovation_test(prior, T_S, meas.z, meas.sigma_rad, SENSOR, parts, labels,
                                           particle_z=z, rows=shifted).d2, g.d2, rtol=0.1)
    assert not np.allclose(pgm1_update(prior, meas, SENSOR, **kw, rows=shifted)[0].means, post.means,
                           rtol=0, atol=1.0)
    moved = ComponentRows(labels, prior.n_components, parts + np.array([10.0, 0, 0, 0, 0, 0]), z)
    x_m, _ = transform_particles(prior, post, parts, labels, 3000, np.random.default_rng(3), rows=moved)
    assert not np.allclose(x_m, x, rtol=0, atol=1.0)


def test_a_prediction_of_another_particle_set_is_refused():
    from hpgm_ros.filters.component_rows import checked_z

    x = np.zeros((5, 6))
    assert checked_z(None, x) is None and checked_z(np.zeros((5, 2)), x).shape == (5, 2)
    for bad in (np.zeros((4, 2)), np.zeros((5, 3)), np.zeros(10)):
        with pytest.raises(ValueError, match="particle_z"):
            checked_z(bad, x)
        with pytest.raises(ValueError, match="particle_z"):
            ComponentRows(np.zeros(5, dtype=int), 1, x, bad)
