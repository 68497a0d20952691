"""The label-free τ rules (clear/thresholds.py) and the correlation similarity."""
import numpy as np
import pytest

import clear
from clear.thresholds import otsu_threshold, weighted_ari


def noisy_descriptors(num_views=6, num_objects=8, dim=60, noise=0.3, seed=0):
    """Each view sees a random subset of objects; an item's descriptor is its object's vector plus noise."""
    rng = np.random.default_rng(seed)
    objects = rng.dirichlet(np.full(dim, 0.2), size=num_objects)
    rows, labels, sizes = [], [], []
    for _ in range(num_views):
        seen = rng.choice(num_objects, size=rng.integers(4, num_objects + 1), replace=False)
        for o in seen:
            rows.append(objects[o] * (1 + noise * rng.standard_normal(dim)).clip(0.05))
            labels.append(o)
        sizes.append(len(seen))
    return np.array(rows), sizes, np.array(labels)


def test_correlation_ignores_a_level_every_row_shares():
    # lifted descriptors sit around 1 (a word as common as in the team's mean); only the deviations tell topics apart
    x = 1.0 + 0.2 * np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [1.0, 0, 0, 0.1]])
    cos = clear.similarity(x, metric="cos").numpy()
    corr = clear.similarity(x, metric="corr").numpy()
    assert cos[0, 1] > 0.95                    # the shared level makes unrelated rows look alike
    assert corr[0, 1] < 0 and corr[0, 2] > 0.9
    assert clear.distance(x, metric="corr").numpy()[0, 0] == pytest.approx(0.0, abs=1e-12)


def test_weighted_ari_is_one_for_equal_partitions_and_low_for_unrelated():
    w = np.ones(8)
    a = np.array([0, 0, 1, 1, 2, 2, 3, 3])
    assert weighted_ari(a, a[::-1] * 0 + np.array([5, 5, 7, 7, 1, 1, 9, 9]), w) == pytest.approx(1.0)
    assert weighted_ari(a, np.arange(8), w) < 0.2
    # heavy items decide: agreeing on the two heavy ones counts more than disagreeing on light ones
    b = np.array([0, 0, 1, 2, 3, 4, 5, 6])
    assert weighted_ari(a, b, np.array([10, 10, 1, 1, 1, 1, 1, 1.0])) > weighted_ari(a, b, w)


def test_otsu_splits_two_modes():
    low, high = np.random.default_rng(0).normal(-0.2, 0.05, 500), np.random.default_rng(1).normal(0.8, 0.05, 50)
    t = otsu_threshold(np.concatenate([low, high]))
    assert (low < t).mean() > 0.99 and (high > t).all()


def test_stable_threshold_recovers_the_objects_of_noisy_descriptors():
    x, sizes, truth = noisy_descriptors()
    sim = clear.similarity(x, metric="corr").numpy()
    choice = clear.stable_threshold(sim, sizes, weights=np.ones(len(x)))
    assert choice.unlike_cut <= choice.tau <= 0.85 and len(choice.grid) == len(choice.stability)
    m = clear.match(clear.association_graph(sim, choice.tau), sizes, distinct=False)
    scores = clear.pairwise_scores(m.labels, truth)
    assert scores["f1"] > 0.95, (choice.tau, scores)
    # far too low a τ merges distinct objects, and the rule does not pick it
    low = clear.match(clear.association_graph(sim, choice.unlike_cut - 0.3), sizes, distinct=False)
    assert clear.pairwise_scores(low.labels, truth)["precision"] < scores["precision"]


def test_stable_threshold_refuses_bad_input():
    with pytest.raises(ValueError, match="three items"):
        clear.stable_threshold(np.eye(2), [1, 1])
    with pytest.raises(ValueError, match="weights"):
        clear.stable_threshold(np.eye(4), [2, 2], weights=[1, 1, 1])
