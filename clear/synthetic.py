"""Random multi-view problems with known answers, and pairwise precision/recall, for tests and benchmarks."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch


def _random_views(num_views: int, num_objects: int, obs_prob: float, rng) -> tuple[np.ndarray, list[int]]:
    """Every view sees each object with probability obs_prob (at least one), in a random order."""
    labels, sizes = [], []
    for _ in range(num_views):
        seen = np.flatnonzero(rng.random(num_objects) < obs_prob)
        if seen.size == 0:
            seen = rng.integers(num_objects, size=1)
        labels.append(rng.permutation(seen))
        sizes.append(seen.size)
    return np.concatenate(labels), sizes


def _perturb_edges(rows, cols, n, vid, flip: float, rng):
    """Drop a fraction `flip` of the true cross-view pairs and add as many random wrong ones, so the noisy
    input has precision ≈ recall ≈ 1 − flip."""
    k = int(round(flip * rows.size))
    drop = rng.choice(rows.size, size=k, replace=False)
    keep = np.ones(rows.size, dtype=bool)
    keep[drop] = False
    fr, fc = rng.integers(n, size=2 * k + 16), rng.integers(n, size=2 * k + 16)
    cross = vid[fr] != vid[fc]
    fr, fc = fr[cross][:k], fc[cross][:k]
    return np.concatenate([rows[keep], fr]), np.concatenate([cols[keep], fc])


def permutation_problem(num_views: int, num_objects: int, obs_prob: float = 1.0, flip: float = 0.1,
                        seed: int = 0):
    """Dense noisy association graph (n×n, symmetric, 0/1, unit diagonal), view sizes and true labels."""
    rng = np.random.default_rng(seed)
    labels, sizes = _random_views(num_views, num_objects, obs_prob, rng)
    n, vid = labels.size, np.repeat(np.arange(num_views), sizes)
    same = (labels[:, None] == labels[None, :]) & (vid[:, None] != vid[None, :])
    r, c = np.nonzero(np.triu(same, 1))
    r, c = _perturb_edges(r, c, n, vid, flip, rng)
    a = np.zeros((n, n))
    a[r, c] = a[c, r] = 1
    np.fill_diagonal(a, 1)
    return a, sizes, labels


def sparse_permutation_problem(num_views: int, view_size: int, num_objects: int, degree: int = 10,
                               flip: float = 0.1, seed: int = 0):
    """Sparse noisy graph: every view sees `view_size` of `num_objects` objects; each item is linked to about
    `degree` random items of the same object in other views, then a fraction `flip` of links is rewired at
    random. Returns (scipy CSR n×n, view sizes, true labels)."""
    rng = np.random.default_rng(seed)
    labels = np.concatenate([rng.choice(num_objects, size=view_size, replace=False) for _ in range(num_views)])
    n, vid = labels.size, np.repeat(np.arange(num_views), view_size)
    rows, cols = [], []
    for obj in range(num_objects):
        members = np.flatnonzero(labels == obj)
        if members.size < 2:
            continue
        src = np.repeat(members, degree)
        dst = members[rng.integers(members.size, size=src.size)]
        ok = vid[src] != vid[dst]
        rows.append(src[ok]), cols.append(dst[ok])
    r, c = _perturb_edges(np.concatenate(rows), np.concatenate(cols), n, vid, flip, rng)
    a = sp.coo_matrix((np.ones(r.size), (r, c)), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(np.float64)
    return a, [view_size] * num_views, labels


def pairwise_scores(predicted, truth) -> dict[str, float]:
    """Precision, recall and F1 of the off-diagonal pairs (i < j) declared 'same object'.
    `predicted` and `truth` are each labels (n,) or an n×n 0/1 matrix (dense or scipy sparse)."""
    if _is_labels(predicted) and _is_labels(truth):
        tp, n_pred, n_true = _label_pair_counts(_np(predicted), _np(truth))
    else:
        p, t = _pairs(predicted), _pairs(truth)
        tp, n_pred, n_true = len(p & t), len(p), len(t)
    precision = tp / n_pred if n_pred else 1.0
    recall = tp / n_true if n_true else 1.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"precision": precision, "recall": recall, "f1": f1}


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _is_labels(x) -> bool:
    return not sp.issparse(x) and _np(x).ndim == 1


def _label_pair_counts(pred: np.ndarray, true: np.ndarray) -> tuple[int, int, int]:
    """Same-label pair counts from the contingency table, without listing pairs."""
    if pred.shape != true.shape:
        raise ValueError(f"predicted has {pred.size} items but truth has {true.size}")
    _, pi = np.unique(pred, return_inverse=True)
    _, ti = np.unique(true, return_inverse=True)
    pairs = lambda counts: int((counts * (counts - 1) // 2).sum())
    joint = np.unique(pi.astype(np.int64) * (ti.max() + 1) + ti, return_counts=True)[1]
    return pairs(joint), pairs(np.bincount(pi)), pairs(np.bincount(ti))


def _pairs(x) -> set[tuple[int, int]]:
    if sp.issparse(x):
        coo = sp.triu(x, 1).tocoo()
        return set(zip(coo.row[coo.data != 0].tolist(), coo.col[coo.data != 0].tolist()))
    x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if x.ndim == 1:
        order = np.argsort(x, kind="stable")
        pairs = set()
        sorted_labels = x[order]
        bounds = np.flatnonzero(np.diff(sorted_labels)) + 1
        for group in np.split(order, bounds):
            g = np.sort(group)
            ii, jj = np.triu_indices(g.size, 1)
            pairs.update(zip(g[ii].tolist(), g[jj].tolist()))
        return pairs
    r, c = np.nonzero(np.triu(x, 1))
    return set(zip(r.tolist(), c.tolist()))
