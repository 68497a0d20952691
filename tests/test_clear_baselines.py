"""ID, sequential Hungarian and spectral baselines on known cases."""
import numpy as np
import pytest
import torch

import clear


def test_match_id_with_different_view_sizes():
    r = clear.match_id([3, 2, 4])
    assert r.labels.tolist() == [0, 1, 2, 0, 1, 0, 1, 2, 3]
    assert r.num_objects == 4 and r.lifting.shape == (9, 4)
    with pytest.raises(ValueError, match="at least one item"):
        clear.match_id([2, 0])


def test_match_hungarian_follows_the_reference_and_adds_new_labels():
    ref = np.eye(4)[:3] + 0.01                     # objects 0, 1, 2
    other = np.eye(4)[[2, 0, 3, 1]] + 0.01         # 2, 0, a new object 3, 1
    x = np.concatenate([ref, other])
    r = clear.match_hungarian(x, [3, 4], metric="l1")
    assert r.view_labels(0).tolist() == [0, 1, 2]
    assert r.view_labels(1).tolist() == [2, 0, 3, 1]  # the 4th row has no partner left: new label 3
    assert r.num_objects == 4
    gated = clear.match_hungarian(np.concatenate([ref, np.eye(4)[[3]] + 0.01]), [3, 1], "l2", max_distance=0.5)
    assert gated.labels.tolist() == [0, 1, 2, 3]  # its assigned partner is too far: a new label


def test_match_hungarian_bad_input():
    with pytest.raises(ValueError, match="NaN"):
        clear.match_hungarian(np.array([[np.nan, 1.0], [1.0, 0.0]]), [1, 1])
    with pytest.raises(ValueError, match="sum to"):
        clear.match_hungarian(np.ones((3, 2)), [1, 1])
    with pytest.raises(ValueError, match="metric"):
        clear.match_hungarian(np.ones((2, 2)), [1, 1], metric="dot")


def test_match_spectral_recovers_full_permutations_with_noise():
    a, sizes, truth = clear.permutation_problem(6, 8, obs_prob=1.0, flip=0.1, seed=0)
    r = clear.match_spectral(a, sizes)
    assert r.num_objects == 8
    assert clear.pairwise_scores(r.labels, truth)["f1"] > clear.pairwise_scores(a, truth)["f1"]
    assert clear.pairwise_scores(r.labels, truth)["f1"] == pytest.approx(1.0)


def test_match_spectral_partial_views_with_given_universe():
    a, sizes, truth = clear.permutation_problem(6, 10, obs_prob=0.7, flip=0.0, seed=1)
    r = clear.match_spectral(torch.tensor(a), sizes, num_objects=10)
    assert clear.pairwise_scores(r.labels, truth)["f1"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="num_objects"):
        clear.match_spectral(a, sizes, num_objects=1)
