"""Descriptor metrics on hand examples, association graphs and the automatic threshold."""
import math

import numpy as np
import pytest
import torch

import clear

P = np.array([[2.0, 2.0, 0.0], [1.0, 0.0, 1.0]])  # rows normalise to [.5 .5 0] and [.5 0 .5]


def test_metric_values_on_hand_example():
    q = P[[1]]
    assert clear.similarity(P[[0]], q, "cos").item() == pytest.approx(0.5)  # ⟨(2,2,0),(1,0,1)⟩ / (√8·√2)
    assert clear.similarity(P[[0]], q, "to").item() == pytest.approx(0.5)   # Σ min = .5
    assert clear.distance(P[[0]], q, "l1").item() == pytest.approx(1.0)
    assert clear.distance(P[[0]], q, "l2").item() == pytest.approx(math.sqrt(0.5))
    assert clear.distance(P[[0]], q, "cosdist").item() == pytest.approx(0.5)
    assert clear.distance(P[[0]], q, "hellinger").item() == pytest.approx(math.sqrt(0.5))  # 1 − BC, BC = .5
    assert clear.similarity(P[[0]], q, "l2").item() == pytest.approx(0.5)
    assert clear.similarity(P[[0]], q, "hellinger").item() == pytest.approx(1 - math.sqrt(0.5))


def test_topic_overlap_is_sum_of_minima_on_normalised_rows():
    rng = np.random.default_rng(0)
    x, y = rng.random((5, 7)), rng.random((4, 7))
    p, q = x / x.sum(1, keepdims=True), y / y.sum(1, keepdims=True)
    expected = np.minimum(p[:, None, :], q[None, :, :]).sum(-1)
    assert np.allclose(clear.similarity(x, y, "to").numpy(), expected)
    assert np.allclose(clear.similarity(x, y, "l1").numpy(), expected)


@pytest.mark.parametrize("metric", clear.METRICS)
def test_batched_shapes_self_similarity_and_symmetry(metric):
    x = np.random.default_rng(1).random((6, 9))
    s = clear.similarity(x, metric=metric)
    d = clear.distance(x, metric=metric)
    assert s.shape == (6, 6) and d.shape == (6, 6)
    assert torch.allclose(torch.diagonal(s), torch.ones(6, dtype=s.dtype))
    assert torch.allclose(torch.diagonal(d), torch.zeros(6, dtype=d.dtype), atol=1e-6)
    assert torch.allclose(s, s.T) and torch.allclose(d, d.T)
    assert clear.similarity(torch.tensor(x, dtype=torch.float32), metric=metric).dtype == torch.float32


def test_empty_row_is_similar_to_nothing():
    x = np.array([[0.0, 0.0], [1.0, 1.0]])
    for metric in ("cos", "to", "hellinger"):
        assert clear.similarity(x, metric=metric)[0, 1].item() == pytest.approx(0.0)


@pytest.mark.parametrize("x,message", [
    (np.array([[1.0, np.nan]]), "NaN"),
    (np.array([[1.0, np.inf]]), "NaN or inf"),
    (np.ones(3), "2-D"),
    (np.ones((0, 3)), "empty"),
])
def test_bad_descriptors_raise(x, message):
    with pytest.raises(ValueError, match=message):
        clear.similarity(x)


def test_bad_metric_negative_rows_and_width_mismatch_raise():
    with pytest.raises(ValueError, match="metric"):
        clear.similarity(P, metric="jaccard")
    with pytest.raises(ValueError, match="non-negative"):
        clear.similarity(-P, metric="to")
    with pytest.raises(ValueError, match="columns"):
        clear.distance(P, np.ones((2, 4)))


def test_association_graph_thresholds_symmetrically():
    sim = np.array([[1.0, 0.8, 0.1], [0.7, 1.0, 0.76], [0.1, 0.76, 1.0]])
    g = clear.association_graph(sim, tau=0.75)
    assert g.tolist() == [[1, 1, 0], [1, 1, 1], [0, 1, 1]]  # (0,1) averages to .75 ≥ τ
    with pytest.raises(ValueError, match="square"):
        clear.association_graph(np.ones((2, 3)))
    with pytest.raises(ValueError, match="tau"):
        clear.association_graph(sim, tau="high")


def test_histogram_threshold_splits_a_bimodal_distribution():
    rng = np.random.default_rng(0)
    n = 300  # 3 % of pairs are matches near 0.87, the rest spread around 0.17
    values = np.where(rng.random((n, n)) < 0.03, rng.beta(20, 3, (n, n)), rng.beta(2, 10, (n, n)))
    sim = np.triu(values, 1) + np.triu(values, 1).T + np.eye(n)
    tau = clear.histogram_threshold(sim)
    assert 0.45 < tau < 0.7  # both densities are ~0 in this band; the Bayes boundary is near .58
    upper = sim[np.triu_indices(n, 1)]
    assert (upper >= tau).mean() == pytest.approx(0.03, abs=0.005)


def test_auto_graph_on_descriptors_recovers_matches():
    rng = np.random.default_rng(2)
    topics = rng.dirichlet(np.full(60, 0.3), size=12)
    views = [rng.permutation(12)[:10] for _ in range(5)]
    x = np.concatenate([topics[v] + 0.05 * rng.dirichlet(np.ones(60), size=v.size) for v in views])
    truth, sizes = np.concatenate(views), [v.size for v in views]
    sim = clear.similarity(x, metric="to")
    g = clear.association_graph(sim, clear.histogram_threshold(sim, sizes))
    assert clear.pairwise_scores(clear.match(g, sizes).labels, truth)["f1"] == 1.0


def test_histogram_threshold_refuses_degenerate_input():
    with pytest.raises(ValueError, match="cross-view"):
        clear.histogram_threshold(np.eye(4), [4])
    with pytest.raises(ValueError, match="every cross-view similarity"):
        clear.histogram_threshold(np.ones((4, 4)))
