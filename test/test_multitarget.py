"""GOSPA, swaps and purity (analysis.multitarget), against Stone Soup and an exhaustive enumeration."""
from __future__ import annotations

import datetime
import itertools
import math

import numpy as np
import pytest

from hpgm_ros.analysis.multitarget import count_swaps, gospa, track_purity


def _brute_gospa(X, Y, c, p):
    """Independent GOSPA (alpha = 2): enumerate every partial assignment explicitly."""
    n, m = len(X), len(Y)
    best = math.inf
    for k in range(min(n, m) + 1):
        for xs in itertools.combinations(range(n), k):
            for ys in itertools.permutations(range(m), k):
                d = [float(np.linalg.norm(np.subtract(X[i], Y[j]))) for i, j in zip(xs, ys, strict=True)]
                if any(v >= c for v in d):   # a pair at or beyond c is no better than two unassigned
                    continue
                best = min(best, sum(v**p for v in d) + c**p / 2.0 * (n + m - 2 * k))
    return best ** (1.0 / p)


@pytest.mark.parametrize("n,m", [(0, 0), (0, 3), (2, 0), (3, 3), (4, 2), (2, 5)])
def test_gospa_matches_exhaustive_enumeration(n, m):
    rng = np.random.default_rng(10 * n + m)
    for _ in range(5):
        X = rng.uniform(0.0, 20.0, (n, 3))
        Y = rng.uniform(0.0, 20.0, (m, 3))
        for c, p in ((8.0, 2.0), (15.0, 1.0), (5.0, 3.0)):
            g = gospa(X, Y, c=c, p=p)
            assert g.distance == pytest.approx(_brute_gospa(X, Y, c, p), rel=1e-12, abs=1e-12)
            assert g.distance**p == pytest.approx(g.localisation + g.missed + g.false, rel=1e-12, abs=1e-12)
            assert g.n_missed == m - np.count_nonzero(g.assignment >= 0)
            assert g.n_false == n - np.count_nonzero(g.assignment >= 0)


def test_gospa_closed_form_case():
    # one estimate 5 km off its truth, one far false estimate, one missed truth; c = 10, p = 2
    g = gospa([[0.0, 0, 0], [1e5, 0, 0]], [[3.0, 4.0, 0], [-500.0, 0, 0]], c=10.0, p=2.0)
    assert g.localisation == pytest.approx(25.0)
    assert g.missed == pytest.approx(50.0) and g.false == pytest.approx(50.0)
    assert g.distance == pytest.approx(math.sqrt(125.0))
    assert list(g.assignment) == [0, -1]
    with pytest.raises(ValueError):
        gospa([[0.0, 0, 0]], [[0.0, 0, 0]], c=0.0)


def test_gospa_matches_stone_soup():
    ss = pytest.importorskip("stonesoup")  # test-only dependency (requirements.txt)
    from stonesoup.measures import Euclidean
    from stonesoup.metricgenerator.ospametric import GOSPAMetric
    from stonesoup.types.state import State

    t = datetime.datetime(2024, 5, 3, 2, 41, 15)
    rng = np.random.default_rng(7)
    assert ss.__version__
    for n, m in ((3, 3), (4, 2), (1, 4), (5, 5)):
        X = rng.uniform(-1e4, 1e4, (n, 3))
        Y = X[:min(n, m)] + rng.normal(0.0, 3000.0, (min(n, m), 3))
        Y = np.concatenate([Y, rng.uniform(-1e4, 1e4, (m - min(n, m), 3))])
        for c, p in ((5000.0, 2.0), (10000.0, 1.0)):
            ref = GOSPAMetric(c=c, p=p, measure=Euclidean()).compute_gospa_metric(
                [State(x.reshape(3, 1), timestamp=t) for x in X], [State(y.reshape(3, 1), timestamp=t) for y in Y])[0].value
            g = gospa(X, Y, c=c, p=p)
            assert g.distance == pytest.approx(float(ref["distance"]), rel=1e-9)
            assert g.localisation == pytest.approx(float(ref["localisation"]), rel=1e-9, abs=1e-6)
            assert g.missed == pytest.approx(float(ref["missed"]), abs=1e-6)
            assert g.false == pytest.approx(float(ref["false"]), abs=1e-6)


def test_count_swaps_and_purity():
    epochs = [{"a": "nrho", "b": "l2"}, {"a": None, "b": "l2"}, {"a": "nrho"}, {"a": "butterfly", "b": "nrho"},
              {"a": "butterfly"}]
    total, per = count_swaps(epochs)
    assert total == 2 and per == {"a": 1, "b": 1}
    assert count_swaps([]) == (0, {})
    assert track_purity(["nrho", None, "nrho", "l2"]) == ("nrho", 0.5)
    assert track_purity([None, None, "l2"]) == (None, pytest.approx(2 / 3))
    assert track_purity([]) == (None, 0.0)
