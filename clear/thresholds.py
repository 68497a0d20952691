"""Two label-free rules for CLEAR's association threshold τ.

- histogram_threshold: the valley of the similarity histogram (a Kittler–Illingworth minimum-error split of the
  cross-view similarities): cheap, one look at the similarities.
- stable_threshold: the τ at which CLEAR's matching is most stable (shoal's clear-corr-auto).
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

import math
from dataclasses import dataclass

import numpy as np
import torch

from .graph import _as_square, association_graph
from .matching import check_view_sizes, view_index
from .multiway import match

_MAX_PAIR_SAMPLES = 1_000_000   # the histogram rule samples at most this many pairs (fixed seed: reproducible)


# --- the histogram rule -------------------------------------------------------------------------------------------
def _cross_view_values(s: torch.Tensor, view_sizes=None) -> np.ndarray:
    """Similarities of distinct pairs i < j (of different views when view_sizes is given), at most
    MAX_PAIR_SAMPLES of them (a fixed-seed sample: the choice of τ is reproducible)."""
    n = s.shape[0]
    if n * (n - 1) // 2 <= _MAX_PAIR_SAMPLES:
        i, j = torch.triu_indices(n, n, 1, device=s.device)
    else:  # too many pairs to list: a fixed-seed random sample of them
        g = torch.Generator().manual_seed(0)
        i, j = torch.randint(n, (2, _MAX_PAIR_SAMPLES), generator=g).to(s.device)
        i, j = i[i != j], j[i != j]
    if view_sizes is not None:
        vid = view_index(check_view_sizes(view_sizes, n), device=s.device)
        keep = vid[i] != vid[j]
        i, j = i[keep], j[keep]
    return s[i, j].detach().cpu().to(torch.float64).numpy()


def _freedman_diaconis_histogram(values: np.ndarray, max_bins: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Histogram with the Freedman–Diaconis bin width 2·IQR·N^(-1/3) (√N bins if the IQR is zero)."""
    lo, hi = float(values.min()), float(values.max())
    q75, q25 = np.percentile(values, [75, 25])
    width = 2 * (q75 - q25) * values.size ** (-1 / 3)
    bins = math.ceil((hi - lo) / width) if width > 0 else math.ceil(math.sqrt(values.size))
    return np.histogram(values, bins=int(min(max(bins, 8), max_bins)), range=(lo, hi))


def _minimum_error_split(counts: np.ndarray, edges: np.ndarray) -> float:
    """Kittler–Illingworth minimum-error threshold: model the histogram as two Gaussians (non-matches,
    matches) with their own weights and spreads, and cut where the fitted Bayes classification error is
    least. Unlike Otsu's method it does not drift toward the big class when matches are rare (≈1/m)."""
    centres = (edges[:-1] + edges[1:]) / 2
    h = counts / counts.sum()
    floor = ((edges[1] - edges[0]) ** 2) / 12  # a one-bin class still has the spread of a bin
    p1, m1, s1 = np.cumsum(h), np.cumsum(h * centres), np.cumsum(h * centres ** 2)
    p2, m2, s2 = p1[-1] - p1, m1[-1] - m1, s1[-1] - s1
    with np.errstate(divide="ignore", invalid="ignore"):
        var1 = np.maximum(s1 / p1 - (m1 / p1) ** 2, floor)
        var2 = np.maximum(s2 / p2 - (m2 / p2) ** 2, floor)
        cost = (p1 * np.log(var1) + p2 * np.log(var2)) - 2 * (p1 * np.log(p1) + p2 * np.log(p2))
    valid = (p1 > 0) & (p2 > 1e-12)
    if not valid.any():
        raise ValueError("cannot choose τ: the similarities do not split into two groups")
    t = int(np.argmin(np.where(valid, cost, np.inf)))
    return float(edges[t + 1])


def histogram_threshold(sim, view_sizes=None) -> float:
    """Label-free τ, the histogram rule: the minimum-error split (Kittler–Illingworth) of the Freedman–Diaconis histogram of
    the cross-view similarities — the valley between the bulk of non-matching pairs and the tail of matches."""
    values = _cross_view_values(_as_square(sim), view_sizes)
    if values.size < 2:
        raise ValueError("cannot choose τ: fewer than two cross-view pairs (one view?); pass tau explicitly")
    if values.max() - values.min() <= 1e-12:
        raise ValueError(f"cannot choose τ: every cross-view similarity equals {values[0]:.4g}")
    counts, edges = _freedman_diaconis_histogram(values)
    return _minimum_error_split(counts, edges)


# --- the stability rule ------------------------------------------------------------------------------------------
@dataclass
class ThresholdChoice:
    tau: float
    grid: np.ndarray         # candidate τ values
    stability: np.ndarray    # stability of each candidate
    unlike: np.ndarray       # weighted share of merged pairs below the unlike cut, per candidate
    num_objects: np.ndarray  # CLEAR's universe size at each candidate
    unlike_cut: float


def _pair_mask(view_sizes) -> np.ndarray:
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
                     max_unlike: float = 0.02, distinct: bool = False, device=None) -> ThresholdChoice:
    """The most stable admissible τ for CLEAR on this similarity matrix (see the module docstring).

    weights: per item (e.g. a topic's word mass), so the matching of heavy items counts more; default all 1.
    device: where CLEAR runs at each τ (default: the similarity's device; the CPU for arrays).
    """
    s_t = _as_square(sim)
    dev = s_t.device if device is None else torch.device(device)
    sizes = check_view_sizes(view_sizes, s_t.shape[0])
    if len(s_t) < 3:
        raise ValueError("a stable τ needs at least three items")
    s = ((s_t + s_t.T) / 2).detach().cpu().to(torch.float64).numpy()
    w = np.ones(len(s)) if weights is None else np.asarray(weights, np.float64)
    if w.shape != (len(s),) or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
        raise ValueError(f"weights must be {len(s)} finite non-negative numbers with a positive sum")
    pairs = _pair_mask(sizes)
    cut = otsu_threshold(s[pairs])
    grid = np.round(np.arange(cut, max(upper, cut + step) + 1e-9, step), 6)
    labels = [match(association_graph(s, float(t)), sizes, distinct=distinct, device=dev).labels.cpu().numpy()
              for t in grid]
    ww = w[:, None] * w[None, :] * pairs
    unlike = np.array([_share_unlike(l, s, ww, cut) for l in labels])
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


def _share_unlike(labels: np.ndarray, s: np.ndarray, pair_weights: np.ndarray, cut: float) -> float:
    """Weighted share of the judged pairs put in one cluster whose similarity is below the unlike cut."""
    together = (labels[:, None] == labels[None, :]) * pair_weights
    total = together.sum()
    return float((together * (s < cut)).sum() / total) if total > 0 else 0.0
