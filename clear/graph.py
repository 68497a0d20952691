"""From a similarity matrix to the noisy binary association graph that CLEAR rectifies."""
from __future__ import annotations

import math

import numpy as np
import torch

from .matching import check_view_sizes, view_index

DEFAULT_TAU = 0.75        # the ICRA 2021 setting (clear-cos-0.75)
AUTO_MAX_SAMPLES = 1_000_000


def _as_square(sim) -> torch.Tensor:
    s = sim if isinstance(sim, torch.Tensor) else torch.as_tensor(np.asarray(sim, dtype=np.float64))
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ValueError(f"similarity must be a square n×n matrix, got shape {tuple(s.shape)}")
    if s.shape[0] == 0:
        raise ValueError("empty input: similarity is 0×0")
    if not torch.isfinite(s).all():
        raise ValueError("similarity contains NaN or inf")
    return s if s.is_floating_point() else s.to(torch.float64)


def association_graph(sim, tau: float | str = DEFAULT_TAU, view_sizes=None) -> torch.Tensor:
    """Binary n×n graph: 1 where sim ≥ τ (made symmetric, unit diagonal). τ="auto" picks it with
    `auto_threshold` (using `view_sizes`, when given, to look only at cross-view pairs)."""
    s = _as_square(sim)
    if isinstance(tau, str):
        if tau != "auto":
            raise ValueError(f"tau must be a number or 'auto', got {tau!r}")
        tau = auto_threshold(s, view_sizes)
    elif not isinstance(tau, (int, float)) or not math.isfinite(tau):
        raise ValueError(f"tau must be a finite number, got {tau!r}")
    s = (s + s.T) / 2
    g = (s >= tau).to(s.dtype)
    g.fill_diagonal_(1)
    return g


def cross_view_values(s: torch.Tensor, view_sizes=None) -> np.ndarray:
    """Similarities of distinct pairs i < j (of different views when view_sizes is given), at most
    AUTO_MAX_SAMPLES of them (a fixed-seed sample: the choice of τ is reproducible)."""
    n = s.shape[0]
    if n * (n - 1) // 2 <= AUTO_MAX_SAMPLES:
        i, j = torch.triu_indices(n, n, 1, device=s.device)
    else:  # too many pairs to list: a fixed-seed random sample of them
        g = torch.Generator().manual_seed(0)
        i, j = torch.randint(n, (2, AUTO_MAX_SAMPLES), generator=g).to(s.device)
        i, j = i[i != j], j[i != j]
    if view_sizes is not None:
        vid = view_index(check_view_sizes(view_sizes, n), device=s.device)
        keep = vid[i] != vid[j]
        i, j = i[keep], j[keep]
    return s[i, j].detach().cpu().to(torch.float64).numpy()


def freedman_diaconis_histogram(values: np.ndarray, max_bins: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Histogram with the Freedman–Diaconis bin width 2·IQR·N^(-1/3) (√N bins if the IQR is zero)."""
    lo, hi = float(values.min()), float(values.max())
    q75, q25 = np.percentile(values, [75, 25])
    width = 2 * (q75 - q25) * values.size ** (-1 / 3)
    bins = math.ceil((hi - lo) / width) if width > 0 else math.ceil(math.sqrt(values.size))
    return np.histogram(values, bins=int(min(max(bins, 8), max_bins)), range=(lo, hi))


def minimum_error_split(counts: np.ndarray, edges: np.ndarray) -> float:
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


def auto_threshold(sim, view_sizes=None) -> float:
    """Label-free τ: the minimum-error split (Kittler–Illingworth) of the Freedman–Diaconis histogram of
    the cross-view similarities — the valley between the bulk of non-matching pairs and the tail of matches."""
    values = cross_view_values(_as_square(sim), view_sizes)
    if values.size < 2:
        raise ValueError("cannot choose τ: fewer than two cross-view pairs (one view?); pass tau explicitly")
    if values.max() - values.min() <= 1e-12:
        raise ValueError(f"cannot choose τ: every cross-view similarity equals {values[0]:.4g}")
    counts, edges = freedman_diaconis_histogram(values)
    return minimum_error_split(counts, edges)
