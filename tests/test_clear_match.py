"""CLEAR on known-answer graphs, noisy random problems, dtype/path agreement and bad input."""
import numpy as np
import pytest
import scipy.sparse as sp
import torch

import clear
import clear.steps_sparse
from clear.steps import greedy_assign


def same_partition(a: clear.Matching, b: clear.Matching) -> bool:
    return bool(torch.equal(a.pairwise().to(torch.float64), b.pairwise().to(torch.float64)))


def test_one_view_gives_every_item_its_own_object():
    r = clear.match(np.ones((4, 4)), [4])
    assert r.num_objects == 4
    assert sorted(r.labels.tolist()) == [0, 1, 2, 3]


def test_zero_edges_gives_m_equal_n():
    r = clear.match(np.zeros((7, 7)), [3, 2, 2])
    assert r.num_objects == 7
    assert len(set(r.labels.tolist())) == 7


def test_complete_consistent_graph_recovers_the_objects():
    a, sizes, truth = clear.permutation_problem(5, 6, obs_prob=1.0, flip=0.0, seed=0)
    r = clear.match(a, sizes)
    assert r.num_objects == 6
    assert clear.pairwise_scores(r.labels, truth) == {"precision": 1.0, "recall": 1.0, "f1": 1.0}


def test_all_ones_graph_gives_largest_view():
    r = clear.match(np.ones((8, 8)), [3, 3, 2])
    assert r.num_objects == 3
    for v in range(3):  # distinct within every view
        assert len(set(r.view_labels(v).tolist())) == [3, 3, 2][v]


def test_hand_checked_example():
    # views [a0 a1 | b0 b1 | c0]: a0~b1~c0 and a1~b0 → objects {a0,b1,c0}, {a1,b0}
    a = np.zeros((5, 5))
    for i, j in [(0, 3), (0, 4), (3, 4), (1, 2)]:
        a[i, j] = a[j, i] = 1
    r = clear.match(a, [2, 2, 1])
    assert r.num_objects == 2
    assert r.labels.tolist() == [0, 1, 1, 0, 0]
    expected = torch.tensor([[1, 0], [0, 1], [0, 1], [1, 0], [1, 0]], dtype=torch.float64)
    assert torch.equal(r.lifting, expected)
    assert torch.equal(r.pairwise(), expected @ expected.T)
    assert r.view_labels(1).tolist() == [1, 0]


@pytest.mark.parametrize("flip,seed", [(0.1, 0), (0.15, 1), (0.2, 2)])  # at 25 % flips it fails on 1 seed in 10
def test_clear_raises_precision_and_recall_over_noisy_input(flip, seed):
    a, sizes, truth = clear.permutation_problem(8, 10, obs_prob=0.8, flip=flip, seed=seed)
    before = clear.pairwise_scores(a, truth)
    for assignment in ("greedy", "hungarian"):
        after = clear.pairwise_scores(clear.match(a, sizes, assignment=assignment).labels, truth)
        assert after["precision"] > before["precision"] and after["recall"] > before["recall"], (after, before)


def test_weighted_input_and_given_num_objects():
    a, sizes, truth = clear.permutation_problem(4, 5, flip=0.0, seed=3)
    r = clear.match(0.6 * a, sizes, num_objects=5)
    assert r.num_objects == 5 and r.lifting.shape == (len(truth), 5)
    assert clear.pairwise_scores(r.labels, truth)["f1"] == 1.0


def test_float32_agrees_with_float64():
    a, sizes, _ = clear.permutation_problem(6, 8, obs_prob=0.8, flip=0.15, seed=4)
    r64 = clear.match(torch.tensor(a), sizes)
    r32 = clear.match(torch.tensor(a, dtype=torch.float32), sizes)
    assert r32.lifting.dtype == torch.float32 and r64.lifting.dtype == torch.float64
    assert r32.num_objects == r64.num_objects and same_partition(r32, r64)


def test_sparse_path_agrees_with_dense(monkeypatch):
    a, sizes, _ = clear.permutation_problem(12, 10, obs_prob=0.7, flip=0.15, seed=5)
    dense = clear.match(a, sizes, method="dense")
    monkeypatch.setattr(clear.steps_sparse, "DENSE_BLOCK_MAX", 20)  # force the iterative solver on this small graph
    for inp in (a, sp.csr_matrix(a), torch.tensor(a).to_sparse()):
        for assignment in ("greedy", "hungarian"):
            s = clear.match(inp, sizes, method="sparse", assignment=assignment)
            assert s.num_objects == dense.num_objects and same_partition(s, dense)
    assert same_partition(clear.match(a, sizes, method="sparse", num_objects=12),
                          clear.match(a, sizes, method="dense", num_objects=12))


def test_sparse_path_with_many_components_agrees_with_dense():
    a = np.zeros((9, 9))
    a[0, 3] = a[3, 0] = a[1, 5] = a[5, 1] = 1  # two pairs, the rest isolated
    sizes = [3, 3, 3]
    assert same_partition(clear.match(a, sizes, method="sparse"), clear.match(a, sizes, method="dense"))


def test_distinct_false_merges_duplicates_within_a_view():
    a = np.eye(4)
    a[0, 1] = a[1, 0] = 1  # one robot's topics 0 and 1 are the same terrain
    merged = clear.match(a, [4], distinct=False)
    assert merged.num_objects == 3
    assert merged.labels[0] == merged.labels[1] and len(set(merged.labels.tolist())) == 3
    kept = clear.match(a, [4])  # with distinctness the same graph keeps all four
    assert kept.num_objects == 4


def test_greedy_assign_rule():
    # view of 2 items both prefer column 0; item 1 is cheaper there, so item 0 falls back to column 1
    cost = torch.tensor([[0.2, 0.5, 0.9], [0.1, 0.8, 0.7]])
    assert greedy_assign(cost, [2]).tolist() == [1, 0]


def _greedy_by_the_rule(cost: np.ndarray, view_sizes) -> list[int]:
    """The reference's greedy rule, one view and one round at a time, as its text says."""
    labels, start = [], 0
    for k in view_sizes:
        f, out, free = cost[start:start + k], [-1] * k, set(range(cost.shape[1]))
        while -1 in out:
            bids = {r: min(sorted(free), key=lambda c: f[r, c]) for r in range(k) if out[r] == -1}
            for c in sorted(set(bids.values())):
                bidders = [r for r in sorted(bids) if bids[r] == c]
                out[min(bidders, key=lambda r: f[r, c])] = c   # cheapest bid, then the lowest row
                free.discard(c)
        labels += out
        start += k
    return labels


@pytest.mark.parametrize("seed", range(6))
def test_greedy_assign_is_the_rule_on_random_costs_with_ties(seed):
    rng = np.random.default_rng(seed)
    sizes = rng.integers(1, 9, size=7).tolist()
    cost = np.round(rng.random((sum(sizes), 10)), 1)  # one decimal: many equal costs in a row and a column
    assert greedy_assign(torch.from_numpy(cost), sizes).tolist() == _greedy_by_the_rule(cost, sizes)


def test_device_argument_keeps_outputs_there():
    r = clear.match(np.eye(3), [1, 1, 1], device="cpu")
    assert r.labels.device.type == "cpu" and r.labels.dtype == torch.long


@pytest.mark.parametrize("affinity,sizes,message", [
    (np.ones((3, 4)), [3], "square"),
    (np.ones(3), [3], "2-D"),
    (np.array([[1, np.nan], [np.nan, 1]]), [1, 1], "non-finite"),
    (np.array([[1, np.inf], [np.inf, 1]]), [1, 1], "non-finite"),
    (-np.ones((2, 2)), [1, 1], "negative"),
    (np.eye(3), [1, 1], "sum to 2"),
    (np.eye(3), [4, -1], "at least one item"),
    (np.eye(3), [3, 0], "at least one item"),
    (np.eye(2), [1.5, 0.5], "not an integer"),
    (np.zeros((0, 0)), [], "empty"),
    (np.zeros((0, 0)), [0], "empty"),
    ([[1, 0], [0, 1]], [1, 1, 1], "sum to 3"),
    (np.array([["a", "b"], ["c", "d"]]), [1, 1], "numeric"),
])
def test_bad_input_raises_value_error(affinity, sizes, message):
    for method in ("dense", "sparse"):
        with pytest.raises(ValueError, match=message):
            clear.match(affinity, sizes, method=method)


@pytest.mark.parametrize("kwargs,message", [
    ({"assignment": "optimal"}, "assignment"),
    ({"method": "fast"}, "method"),
    ({"eig_threshold": 0}, "eig_threshold"),
    ({"eig_threshold": float("nan")}, "eig_threshold"),
    ({"num_objects": 0}, "num_objects"),
    ({"num_objects": 1}, "largest view"),
    ({"num_objects": 99}, "num_objects"),
])
def test_bad_options_raise_value_error(kwargs, message):
    with pytest.raises(ValueError, match=message):
        clear.match(np.eye(4), [2, 2], **kwargs)


def test_golden_case_worked_by_hand_step_by_step():
    """Two views of two items with crossed links a0–b1, a1–b0 (weight w), every step checked against the numbers
    worked out by hand: degree w, (D+I)^-½ L (D+I)^-½ = [[w, −w], [−w, w]] / (1 + w) per pair, eigenvalues
    {0, 0, 2w/(1+w), 2w/(1+w)}, m = 2, embedding rows e1, e2, e2, e1, pivots a0 then a1, labels 0 1 1 0."""
    from clear.dense import spectral_embedding
    from clear.steps import (block_eigendecomposition, build_laplacian, normalise_laplacian, pick_pivots,
                             symmetrise_and_force_distinct)
    w = 0.5
    a = torch.zeros(4, 4, dtype=torch.float64)
    a[0, 3] = a[3, 0] = a[1, 2] = a[2, 1] = w
    a[0, 1] = 0.9   # inside view a: step 1 must drop it (and the diagonal becomes 1)
    p = symmetrise_and_force_distinct(a, [2, 2])
    assert torch.equal(p[:2, :2], torch.eye(2, dtype=torch.float64)) and p[0, 3] == w
    lap, adj, deg = build_laplacian(p)
    assert torch.equal(deg, torch.full((4,), w, dtype=torch.float64)) and torch.equal(adj.diagonal(), torch.zeros(4,
                                                                                                      dtype=torch.float64))
    nrm = normalise_laplacian(lap, deg)
    expected = torch.tensor([[w, 0, 0, -w], [0, w, -w, 0], [0, -w, w, 0], [-w, 0, 0, w]], dtype=torch.float64) / (1 + w)
    assert torch.allclose(nrm, expected, atol=1e-15)
    values = torch.cat([b.values.reshape(-1) for b in block_eigendecomposition(nrm, adj, 4, None)])
    assert torch.allclose(values.sort().values, torch.tensor([0, 0, 2 * w / (1 + w), 2 * w / (1 + w)],
                                                             dtype=torch.float64), atol=1e-12)
    u = spectral_embedding(a, [2, 2], None, 0.5, True)
    assert u.shape == (4, 2)
    assert torch.allclose((u @ u.T).abs(), torch.tensor([[1, 0, 0, 1], [0, 1, 1, 0], [0, 1, 1, 0], [1, 0, 0, 1]],
                                                        dtype=torch.float64), atol=1e-12)
    assert pick_pivots(u, 2).tolist() == [0, 1]
    r = clear.match(a, [2, 2])
    assert r.num_objects == 2 and r.labels.tolist() == [0, 1, 1, 0]


def test_partial_and_full_eigensolvers_give_the_same_subspace(monkeypatch):
    import clear.steps
    a, sizes, _ = clear.permutation_problem(30, 12, obs_prob=0.8, flip=0.2, seed=9)
    full = clear.match(a, sizes, method="dense")
    monkeypatch.setattr(clear.steps, "PARTIAL_EIGH_MIN", 10)   # force the partial solver on this small graph
    part = clear.match(a, sizes, method="dense")
    assert part.num_objects == full.num_objects and same_partition(part, full)
