"""Kernel shrinkage of a standing PGM-I mixture (:func:`hpgm_ros.filters.mixture.kernel_shrink`)."""
import math

import numpy as np
import pytest

from hpgm_ros.filters.mixture import GaussianMixture, kernel_shrink, silverman_h2
from hpgm_ros.filters.pgm1 import PGM1Config
from hpgm_ros.filters.stages import PGM1Stage, RefineStage, StepInfo


def _slabs(rng, gap_sigmas=16.0):
    """Six components spread along one axis by ``gap_sigmas`` of their own width there (the
    mid-pass 60 s mixture: k-means slabs drifted apart along the range)."""
    K, d = 6, 6
    means = np.zeros((K, d))
    means[:, 0] = gap_sigmas * np.arange(K)
    A = rng.standard_normal((K, d, d)) * 0.1
    covs = np.eye(d)[None] + A @ np.swapaxes(A, 1, 2)
    w = rng.uniform(0.5, 1.5, K)
    return GaussianMixture.from_components(w, means, covs)


def test_kernel_shrink_keeps_the_first_two_moments_and_fills_the_gaps():
    mix = _slabs(np.random.default_rng(3))
    m0, P0 = mix.moment_match()
    h2 = silverman_h2(1.0 / float(mix.weights @ mix.weights), 6)
    assert 0.55 < h2 < 0.75                      # Silverman in 6-D for ~6 kernels
    out = kernel_shrink(mix, h2)
    m1, P1 = out.moment_match()
    np.testing.assert_allclose(m1, m0, rtol=0, atol=1e-12 * (1 + np.abs(m0).max()))
    np.testing.assert_allclose(P1, P0, rtol=1e-10, atol=1e-10 * np.abs(P0).max())
    np.testing.assert_allclose(out.weights, mix.weights, rtol=1e-12)
    # a point midway between two slabs, near the mixture mean: ~64 in d2 from both slabs
    # (density ~e^-32) before, ordinary after
    x = mix.means[2] + 0.5 * (mix.means[3] - mix.means[2])
    d2_before = min(float((x - mix.means[k]) @ np.linalg.solve(mix.covs[k], x - mix.means[k])) for k in range(6))
    d2_after = min(float((x - out.means[k]) @ np.linalg.solve(out.covs[k], x - out.means[k])) for k in range(6))
    assert d2_before > 50.0 and d2_after < 3.0
    assert out.logpdf(x[None])[0] > mix.logpdf(x[None])[0] + 20.0


def test_kernel_shrink_limits():
    mix = _slabs(np.random.default_rng(4))
    assert kernel_shrink(mix, 0.0) is mix
    one = kernel_shrink(mix, 1.0)
    np.testing.assert_allclose(one.means - one.means[0], 0.0, atol=1e-9)
    single = GaussianMixture.from_components([1.0], mix.means[:1], mix.covs[:1])
    assert kernel_shrink(single, 0.5) is single
    with pytest.raises(ValueError):
        kernel_shrink(mix, 1.5)
    assert silverman_h2(1.0, 6) == 0.0 and silverman_h2(5.0, 6, 0.0) == 0.0
    assert silverman_h2(5.0, 6) == pytest.approx((4.0 / 40.0) ** 0.2)
    assert silverman_h2(1e-9 + 2.0, 6, 100.0) == 1.0


def test_standing_applies_to_a_pgm1_posterior_only_and_is_off_at_zero():
    from hpgm_ros.filters.stages import FilterState

    mix = _slabs(np.random.default_rng(5))
    state = FilterState(t_s=0.0, n_updates=5, particles=np.zeros((10, 6)), labels=np.zeros(10, dtype=np.intp),
                        mixture=mix)
    info = StepInfo(0.0, 5, "pgm1", 6, 0.0)
    on = RefineStage(PGM1Stage(posterior="transform"), kernel_bandwidth=1.0)
    new, inf = on._standing(state, info)
    assert inf.kernel_h2 is not None and 0.5 < inf.kernel_h2 < 0.8
    assert new.particles is state.particles and new.mixture is not mix
    off = RefineStage(PGM1Stage(posterior="transform"), kernel_bandwidth=0.0)
    s_off, i_off = off._standing(state, info)
    assert s_off is state and i_off is info
    fell_back = replace_stage(info, "pgm2")
    s_fb, i_fb = on._standing(state, fell_back)
    assert s_fb is state and i_fb is fell_back
    with pytest.raises(ValueError):
        PGM1Config(kernel_bandwidth=-1.0)
    with pytest.raises(ValueError):
        PGM1Config(kernel_bandwidth=math.inf)


def replace_stage(info, stage):
    from dataclasses import replace

    return replace(info, stage=stage)
