"""eval/ami.py scores as scikit-learn does, on random labellings, skewed margins and the limit cases."""
import numpy as np
import pytest
from sklearn.metrics import adjusted_mutual_info_score, normalized_mutual_info_score

from eval.ami import ami_nmi, peak_windows, log_factorials


def sklearn_scores(t, p):
    return (adjusted_mutual_info_score(t, p, average_method="max"),
            normalized_mutual_info_score(t, p, average_method="geometric"))


def test_random_labellings_match_sklearn():
    rng = np.random.default_rng(0)
    for trial in range(120):
        n = int(rng.integers(2, 3000))
        t = rng.integers(0, int(rng.integers(1, 10)), n)
        c = int(rng.integers(1, 25))
        p = np.where(rng.random(n) < rng.random(), t * 3 % c, rng.integers(0, c, n))
        if trial % 3 == 0:
            p = p * 1000 - 7          # negative and sparse label values take the sorting path
        np.testing.assert_allclose(ami_nmi(t, p), sklearn_scores(t, p), rtol=0, atol=1e-12)


def test_large_skewed_map_matches_sklearn():
    rng = np.random.default_rng(1)
    t = np.r_[np.zeros(40000, int), np.ones(7, int), np.full(3000, 2), rng.integers(3, 9, 20000)]
    p = np.where(rng.random(len(t)) < 0.6, t, rng.integers(0, 16, len(t)))
    np.testing.assert_allclose(ami_nmi(t, p), sklearn_scores(t, p), rtol=0, atol=1e-12)


@pytest.mark.parametrize("t, p", [([0, 0, 1, 1], [0, 0, 1, 1]), ([0, 0, 0], [1, 2, 3]), ([1], [2]),
                                  ([3, 3], [4, 4]), (["a", "b", "a"], ["x", "x", "y"])])
def test_limit_cases_match_sklearn(t, p):
    np.testing.assert_allclose(ami_nmi(t, p), sklearn_scores(t, p), rtol=0, atol=1e-12)


def test_windows_leave_out_only_negligible_terms():
    n = 50000
    a, b = np.array([25000, 3, 49990]), np.array([20000, 40000, 7])
    lf = log_factorials(n)
    lo, hi = peak_windows(a, b, n, lf)
    assert (lo >= np.maximum(1, a + b - n)).all() and (hi <= np.minimum(a, b)).all()
    assert (hi - lo + 1).sum() < np.minimum(a, b).sum() / 5     # far fewer terms than every possible count


def test_length_mismatch_is_an_error():
    with pytest.raises(ValueError, match="true labels"):
        ami_nmi([0, 1], [0])
