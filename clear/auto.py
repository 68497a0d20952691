"""Label-free choice of the association threshold τ: the τ at which CLEAR's matching is most stable.

A threshold is right when moving it a little does not change the answer: far below the right τ, distinct objects
chain together and the matching lurches as edges appear; far above it, true links break off one by one. So:
  1. the "unlike" cut: Otsu's split of the cross-view similarities (all pairs when there is one view) — pairs
     below it are clearly different objects; the τ grid starts there;
  2. CLEAR at every τ of the grid;
  3. a τ is admissible when its clusters are not over-merged: at most `max_unlike` of the (weighted) pairs that
     it puts together lie below the unlike cut (low τ merges everything, which is stable but wrong);
  4. stability of τ = weighted adjusted Rand agreement of its matching with those at the neighbouring grid points;
     τ = the most stable admissible grid point (ties: the middle of the longest run of them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .graph import _as_square, association_graph
from .matching import check_view_sizes, view_index
from .multiway import match


@dataclass
class ThresholdChoice:
    tau: float
    grid: np.ndarray         # candidate τ values
    stability: np.ndarray    # stability of each candidate
    unlike: np.ndarray       # weighted share of merged pairs below the unlike cut, per candidate
    num_objects: np.ndarray  # CLEAR's universe size at each candidate
    unlike_cut: float


def pair_mask(view_sizes) -> np.ndarray:
    """Pairs that may be judged: items of different views (every distinct pair when there is one view)."""
    vid = view_index(view_sizes).numpy()
    mask = vid[:, None] != vid[None, :]
    return ~np.eye(len(vid), dtype=bool) if len(view_sizes) == 1 else mask


def otsu_threshold(values: np.ndarray, bins: int = 256) -> float:
    """Otsu's split of a 1-D sample: the cut maximising the between-class variance of a histogram."""
    counts, edges = np.histogram(values, bins=bins)
    centres = (edges[:-1] + edges[1:]) / 2
    w = np.cumsum(counts)[:-1].astype(np.float64)
    total = counts.sum()
    m = np.cumsum(counts * centres)[:-1]
    mu_t = (counts * centres).sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mu_t * w / total - m) ** 2 / (w * (total - w))
    between[~np.isfinite(between)] = -1
    return float(edges[1 + int(np.argmax(between))])


def weighted_ari(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """Adjusted Rand agreement of two labelings of the same items, a pair of distinct items i, j counting with
    weight w_i·w_j (all weights 1: the usual ARI)."""
    _, ia = np.unique(a, return_inverse=True)
    _, ib = np.unique(b, return_inverse=True)
    table = np.zeros((ia.max() + 1, ib.max() + 1))
    np.add.at(table, (ia, ib), w)
    self_pairs = (w ** 2).sum()
    both = (table ** 2).sum() - self_pairs
    in_a, in_b = (table.sum(1) ** 2).sum() - self_pairs, (table.sum(0) ** 2).sum() - self_pairs
    pairs = w.sum() ** 2 - self_pairs
    expected = in_a * in_b / pairs if pairs > 0 else 0.0
    top = (in_a + in_b) / 2
    return 1.0 if np.isclose(top, expected) else float((both - expected) / (top - expected))


def stable_threshold(sim, view_sizes, weights=None, step: float = 0.02, upper: float = 0.85, reach: int = 2,
                     max_unlike: float = 0.02, distinct: bool = False) -> ThresholdChoice:
    """The most stable admissible τ for CLEAR on this similarity matrix (see the module docstring).

    weights: per item (e.g. a topic's word mass), so the matching of heavy items counts more; default all 1.
    """
    s_t = _as_square(sim)
    sizes = check_view_sizes(view_sizes, s_t.shape[0])
    if len(s_t) < 3:
        raise ValueError("a stable τ needs at least three items")
    s = ((s_t + s_t.T) / 2).detach().cpu().to(torch.float64).numpy()
    w = np.ones(len(s)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(s),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"weights must be {len(s)} finite non-negative numbers with a positive sum")
    pairs = pair_mask(sizes)
    cut = otsu_threshold(s[pairs])
    grid = np.round(np.arange(cut, max(upper, cut + step) + 1e-9, step), 6)
    labels = [match(association_graph(s, float(t)), sizes, distinct=distinct).labels.cpu().numpy() for t in grid]
    ww = w[:, None] * w[None, :] * pairs
    unlike = np.array([share_unlike(l, s, ww, cut) for l in labels])
    n = len(grid)
    stability = np.array([np.mean([weighted_ari(labels[i], labels[j], w)
                                   for j in range(max(0, i - reach), min(n, i + reach + 1)) if j != i] or [1.0])
                          for i in range(n)])
    score = np.where(unlike <= max_unlike, stability, -np.inf)
    if not np.isfinite(score).any():   # every τ over-merges: keep the pairs apart as much as the grid allows
        score[-1] = 0.0
    best = np.flatnonzero(score >= score.max() - 1e-9)
    run = max(np.split(best, np.flatnonzero(np.diff(best) > 1) + 1), key=len)
    pick = int(run[len(run) // 2])
    return ThresholdChoice(float(grid[pick]), grid, stability, unlike,
                           np.array([len(np.unique(x)) for x in labels]), cut)


def share_unlike(labels: np.ndarray, s: np.ndarray, pair_weights: np.ndarray, cut: float) -> float:
    """Weighted share of the judged pairs put in one cluster whose similarity is below the unlike cut."""
    together = (labels[:, None] == labels[None, :]) * pair_weights
    total = together.sum()
    return float((together * (s < cut)).sum() / total) if total > 0 else 0.0
