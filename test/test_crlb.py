"""Cramer-Rao bound: single-observation closed form, linear-model Kalman agreement, information adds."""
import math

import numpy as np
import pytest

from hpgm_ros.analysis import crlb
from hpgm_ros.astro.propagation import propagate_eci
from hpgm_ros.filters.priors import PAPER_PRIOR, UniformBox
from hpgm_ros.scenarios.paper import build_scenario
from hpgm_ros.sensors.measurements import AzElModel


@pytest.fixture(scope="module")
def nrho():
    sc = build_scenario("nrho", seed=1)
    t = sc.observation_times_s[:5]
    return sc, t, sc.truth_eci(t), AzElModel(sc.site, sc.model)


def test_single_observation_closed_form(nrho):
    sc, t, x, sensor = nrho
    res = crlb.crlb_along_truth(x[:1], t[:1], sensor, PAPER_PRIOR)
    P = res["cov_inertial"][0]
    w = PAPER_PRIOR.hi - PAPER_PRIOR.lo
    # the measurement information is rank 2 and blind along the line of sight and in velocity
    I = crlb.measurement_information(x[:1], t[:1], sensor)[0]
    assert np.linalg.matrix_rank(I, tol=1e-12 * np.abs(I).max()) == 2
    rel = x[0, :3] - sensor.site_eci(t[0])
    rho = np.linalg.norm(rel)
    los = rel / rho
    np.testing.assert_allclose(I[:3, :3] @ los, 0.0, atol=1e-12 * np.abs(I).max() * rho)
    # so the bound is the prior's along the line of sight and in velocity ...
    assert los @ P[:3, :3] @ los == pytest.approx(w[0] ** 2 / 12.0, rel=1e-6)
    np.testing.assert_allclose(res["std_inertial"][0, 3:], w[3:] / math.sqrt(12.0), rtol=1e-9)
    # ... and 1 / (prior + (sigma rho)^-2) across it in the elevation direction (|d el / dr| = 1/rho),
    # 1 / (prior + (sigma rho cos el)^-2) in the azimuth direction (|d az / dr| = 1 / (rho cos el))
    el = sc.observations[0].el_rad
    C = sensor.jacobian(x[0], t[0])[:, :3]
    u_el = C[1] / np.linalg.norm(C[1])
    u_az = C[0] / np.linalg.norm(C[0])
    sig = sensor.sigma_rad
    # projecting a matrix with 1e11 km^2 entries onto a ~10 km^2 direction cancels: the floor of
    # the comparison is one rounding of the largest entry, eps * max|P| (~7e-5 km^2)
    floor = np.finfo(float).eps * np.abs(P).max()
    assert u_el @ P[:3, :3] @ u_el == pytest.approx(1.0 / (12.0 / w[0] ** 2 + 1.0 / (sig * rho) ** 2), abs=floor)
    assert u_az @ P[:3, :3] @ u_az == pytest.approx(
        1.0 / (12.0 / w[0] ** 2 + 1.0 / (sig * rho * math.cos(el)) ** 2), abs=floor)


def test_information_form_equals_linear_kalman_covariance(nrho):
    # constant-velocity STMs: the information form must match a covariance-form Kalman filter
    _, t, x, sensor = nrho
    box = UniformBox.symmetric(2000.0, 2.0)   # well-conditioned so the covariance form is accurate
    dt = t - t[0]
    phi = np.stack([np.block([[np.eye(3), d * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]]) for d in dt])
    P_inf = crlb.crlb_covariances(x, t, sensor, box, phi=phi)
    H = sensor.jacobian(x, t)
    R = sensor.R
    _, P = box.mean_cov()
    for k in range(t.size):
        if k:
            F = phi[k] @ np.linalg.inv(phi[k - 1])
            P = F @ P @ F.T
        S = H[k] @ P @ H[k].T + R
        K = P @ H[k].T @ np.linalg.inv(S)
        A = np.eye(6) - K @ H[k]
        P = A @ P @ A.T + K @ R @ K.T            # Joseph form
        np.testing.assert_allclose(np.sqrt(np.diag(P_inf[k])), np.sqrt(np.diag(P)), rtol=1e-5)


def test_composed_stms_match_one_propagation(nrho):
    sc, t, x, sensor = nrho
    phi = crlb.stms_along_truth(x, t, sc.model)
    direct = propagate_eci(x[0][None], float(t[0]), float(t[-1]), sc.model, stm=True).stm_eci[0]
    np.testing.assert_allclose(phi[-1], direct, rtol=1e-6, atol=1e-9 * np.abs(direct).max())
    np.testing.assert_array_equal(phi[0], np.eye(6))


def test_information_adds_so_the_bound_decreases(nrho):
    _, t, x, sensor = nrho
    M, phi = crlb.fisher_information(x, t, sensor, PAPER_PRIOR)
    P1 = np.stack([np.linalg.inv(m) for m in M])   # bound on x(t_1) from the first k observations
    for k in range(1, t.size):
        # P1[k-1] - P1[k] is positive semi-definite (relative to the scale of each axis)
        d = np.sqrt(np.diag(P1[k - 1]))
        D = (P1[k - 1] - P1[k]) / np.outer(d, d)
        assert np.linalg.eigvalsh(D).min() > -1e-6
        assert np.all(np.diag(P1[k]) <= np.diag(P1[k - 1]) * (1 + 1e-9))
    res = crlb.crlb_along_truth(x, t, sensor, PAPER_PRIOR)
    # at a common epoch, more observations never raise the bound: compare k and k-1 observations at t_k
    for k in range(1, t.size):
        fewer = phi[k] @ P1[k - 1] @ phi[k].T
        assert np.all(res["std_inertial"][k] <= np.sqrt(np.diag(fewer)) * (1 + 1e-6))
    # the ENU rotation preserves the position trace
    np.testing.assert_allclose(np.sum(res["std_enu"][:, :3] ** 2, axis=1),
                               np.sum(res["std_inertial"][:, :3] ** 2, axis=1), rtol=1e-9)


def test_validation(nrho):
    _, t, x, sensor = nrho
    with pytest.raises(ValueError):
        crlb.crlb_along_truth(x[:3], t[:2], sensor, PAPER_PRIOR)
    with pytest.raises(ValueError):
        crlb.crlb_along_truth(x[::-1], t[::-1], sensor, PAPER_PRIOR)
    with pytest.raises(ValueError):   # one observation without a prior: singular information
        crlb.crlb_covariances(x[:1], t[:1], sensor, None)


def test_earth_fixed_bound_at_the_end_of_the_nrho_pass_is_the_paper_table2_scale():
    """docs/REFERENCES.md: the CRLB at the last NRHO observation is 393.5/141.3/89.4 km (ENU) and, as
    Earth-fixed topocentric velocity, 11.7/14.1/24.1 m/s (inertial: 3.35/1.22/0.85 m/s); the paper's
    H-PGM end (Table 2) is 406/135/78 km, 10.6/14.7/25.0 m/s, within ~13 % of the Earth-fixed form."""
    sc = build_scenario("nrho", seed=1)
    t = sc.observation_times_s
    res = crlb.crlb_along_truth(sc.truth_eci(t), t, AzElModel(sc.site, sc.model), PAPER_PRIOR)
    fixed, enu = res["std_enu_fixed"][-1], res["std_enu"][-1]
    assert np.allclose(fixed[:3], enu[:3])
    assert fixed[:3] == pytest.approx([393.5, 141.3, 89.4], rel=0.01)
    assert fixed[3:] * 1e3 == pytest.approx([11.7, 14.1, 24.1], rel=0.01)
    assert enu[3:] * 1e3 == pytest.approx([3.35, 1.22, 0.85], rel=0.01)
    paper = np.array([406.47, 135.18, 77.709, 10.630, 14.715, 25.009])
    assert np.all(np.abs(np.concatenate([fixed[:3], fixed[3:] * 1e3]) / paper - 1) < 0.16)
