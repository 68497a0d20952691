"""The block-by-block sparse association graph against the dense one, the large fusion path on a planted problem,
and the sparse CLEAR path's shortcuts (pivots by component, dense → CSR) against the plain steps."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

import clear
import clear.steps_sparse
from clear.matching import csr_from_dense
from clear.steps import _pivot_costs, embed, pick_pivots, pick_pivots_by_component
from eval.matching import FusionConfig, match_topics


def descriptors(n: int, v: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).dirichlet(np.full(v, 0.3), n) * 100


def planted(views: int, per_view: int, objects: int, v: int = 60, noise: float = 0.3, seed: int = 0):
    """Topic-word rows of `views` robots, each topic a noisy copy of one of `objects` word distributions."""
    rng = np.random.default_rng(seed)
    protos = rng.dirichlet(np.full(v, 0.1), objects)
    truth = rng.integers(0, objects, views * per_view)
    return (protos[truth] * 500 + rng.gamma(noise, 1.0, (len(truth), v))), truth


@pytest.mark.parametrize("metric", clear.METRICS)
def test_blocked_graph_has_the_dense_graphs_edges(metric):
    x = descriptors(120, seed=1)
    sim = clear.similarity(x, metric=metric)
    tau = float(np.quantile(sim.numpy(), 0.8))
    dense = clear.association_graph(sim, tau).numpy()
    for rows in (16, None):   # the block layout does not matter
        g = clear.sparse_association_graph(x, metric, tau, k=120, block_rows=rows)
        assert sp.issparse(g) and (g != g.T).nnz == 0
        assert np.array_equal(g.toarray(), dense)


def test_pairs_within_float32_rounding_of_tau_are_decided_in_float64():
    """τ a hair (1e-9, far below float32's resolution) above or below a pair's similarity: the float32 product
    cannot tell, the float64 recheck does; on the value itself only float64 rounding may differ."""
    x = descriptors(80, seed=2)
    sim = clear.similarity(x, metric="corr")
    sym = ((sim + sim.T) / 2).numpy()
    for value in sym[np.triu_indices(80, 1)][[5, 500, 2000]]:
        for tau in (value - 1e-9, value + 1e-9):
            assert np.array_equal(clear.sparse_association_graph(x, "corr", float(tau), k=80).toarray(),
                                  clear.association_graph(sim, float(tau)).numpy())
        differ = clear.sparse_association_graph(x, "corr", float(value), k=80).toarray() != (sym >= value)
        assert (np.abs(sym[differ] - value) < 1e-12).all()


@pytest.mark.parametrize("keep", clear.KEEP_RULES)
def test_at_most_k_kept_per_item_and_all_of_them_below_k(keep):
    x = descriptors(200, seed=3)
    sim = clear.similarity(x, metric="cos")
    tau = float(np.quantile(sim.numpy(), 0.7))
    dense = clear.association_graph(sim, tau).numpy()
    g = clear.sparse_association_graph(x, "cos", tau, k=6, keep=keep).toarray()
    assert (g <= dense).all() and (np.diag(g) == 1).all()        # only pairs above τ
    candidates = dense.sum(1) - 1
    kept = g.sum(1) - 1
    few = candidates <= 6
    assert np.array_equal(g[few], dense[few])                   # an item with ≤ k candidates keeps all
    assert (kept >= np.minimum(candidates, 6)).all()
    assert np.array_equal(g, clear.sparse_association_graph(x, "cos", tau, k=6, keep=keep).toarray())  # seeded


def test_sampled_graph_keeps_dense_clusters_whole():
    """Every topic of a cluster is alike (1,200 topics, 4 objects, ~300 candidates each, 32 kept): the kept pairs
    still join each cluster into one object, as the full graph does."""
    x, truth = planted(150, 8, 4, noise=0.5, seed=4)
    sizes = [8] * 150
    sampled = clear.match(clear.sparse_association_graph(x, "cos", 0.8, k=32), sizes, distinct=False)
    assert sampled.num_objects == 4 and clear.pairwise_scores(sampled.labels, truth)["f1"] == 1.0


def test_large_fusion_path_recovers_the_planted_matching():
    x, truth = planted(100, 8, 12, seed=5)
    descs = np.split(x, 100)
    cfg = FusionConfig(sparse_graph_from=500, sparse_graph_k=16)
    labels = match_topics(descs, "clear-corr-0.65", cfg)
    assert clear.pairwise_scores(labels, truth)["f1"] == 1.0


@pytest.mark.parametrize("views,per_view,objects,seed", [(4, 5, 6, 0), (12, 8, 10, 1), (30, 10, 25, 2)])
def test_sparse_graph_path_gives_todays_labels_at_todays_scales(views, per_view, objects, seed):
    """n of tens to a few hundred: the fusion through the block-by-block graph (forced) labels every topic as
    the dense path does, for the recommended matching and the paper's."""
    x, _ = planted(views, per_view, objects, noise=2.0, seed=seed)
    descs = np.split(x, views)
    for name in ("clear-corr-0.65", "clear-cos-0.75"):
        today = match_topics(descs, name)
        blocked = match_topics(descs, name, FusionConfig(sparse_graph_from=1, sparse_graph_k=len(x)))
        assert np.array_equal(today, blocked)


def test_label_free_tau_above_the_threshold_is_refused():
    x, _ = planted(20, 5, 4, seed=6)
    with pytest.raises(ValueError, match="use a fixed τ"):
        match_topics(np.split(x, 20), "clear-corr-auto", FusionConfig(sparse_graph_from=50))
    with pytest.raises(ValueError, match="keep must be one of"):
        clear.sparse_association_graph(x, keep="best")
    with pytest.raises(ValueError, match="k must be a positive integer"):
        clear.sparse_association_graph(x, k=0)
    with pytest.raises(ValueError, match="sparse_graph_keep"):
        FusionConfig(sparse_graph_keep="best")


@pytest.mark.parametrize("seed", range(4))
def test_sparse_shortcuts_give_the_dense_paths_labels(seed, monkeypatch):
    """Low-noise problems fall into many components of many sizes: pivots picked component by component (forced
    from 10 items on) give the dense path's matching."""
    a, sizes, truth = clear.permutation_problem(20, 30, obs_prob=0.3, flip=0.01, seed=seed)
    dense = clear.match(a, sizes, method="dense")
    monkeypatch.setattr(clear.steps, "PIVOT_GRAM_MAX_ITEMS", 10)
    s = clear.match(a, sizes, method="sparse")
    assert s.num_objects == dense.num_objects and torch.equal(s.pairwise(), dense.pairwise())


def test_pivots_by_component_are_the_plain_rules_pivots():
    blocks = [torch.randn(s, k, dtype=torch.float64, generator=torch.Generator().manual_seed(s)) for s, k in
              [(5, 2), (9, 4), (1, 1), (7, 3)]]
    u = embed(torch.block_diag(*blocks)[torch.randperm(22, generator=torch.Generator().manual_seed(0))])
    assert torch.equal(pick_pivots_by_component(u, 10), pick_pivots(u, 10))


def test_pivot_costs_from_a_sparse_embedding_are_the_dense_products(monkeypatch):
    blocks = [torch.randn(s, k, dtype=torch.float64, generator=torch.Generator().manual_seed(s)) for s, k in
              [(5, 2), (9, 4), (1, 1), (7, 3), (12, 5), (6, 2), (8, 3)]]
    u = embed(torch.block_diag(*blocks)[torch.randperm(48, generator=torch.Generator().manual_seed(1))])
    assert np.count_nonzero(u.numpy()) < clear.steps.SPARSE_EMBEDDING_SHARE * u.numel()
    pivots = pick_pivots(u, 20)
    dense = _pivot_costs(u, pivots)
    monkeypatch.setattr(clear.steps, "PIVOT_GRAM_MAX_ITEMS", 10)   # 48 items: the sparse product
    assert torch.allclose(_pivot_costs(u, pivots), dense, atol=1e-12, rtol=0)


def test_csr_from_dense_is_scipys_conversion():
    a = np.random.default_rng(7).random((40, 30)) * (np.random.default_rng(8).random((40, 30)) < 0.2)
    a[3] = 0
    assert (csr_from_dense(a) != sp.csr_matrix(a)).nnz == 0
