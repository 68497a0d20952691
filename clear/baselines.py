"""Baselines with CLEAR's output type: ID-based, sequential Hungarian, spectral (Pachauri et al. 2013)."""
from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from .matching import Matching, as_dense_affinity, check_view_sizes, matching_from_labels, resolve_dtype
from .steps import hungarian_assign, symmetrise_and_force_distinct
from .similarity import as_descriptors, distance


def match_id(view_sizes) -> Matching:
    """Topic k of every view is global label k (no matching at all)."""
    sizes = check_view_sizes(view_sizes)
    labels = torch.cat([torch.arange(k) for k in sizes])
    return matching_from_labels(labels, max(sizes), sizes)


def match_hungarian(descriptors, view_sizes, metric: str = "l2", max_distance: float | None = None) -> Matching:
    """Sequential Hungarian: view 0 is the reference (its items are labels 0..k0-1); every other view is
    matched to it by linear_sum_assignment on `distance(metric)`. Items left unmatched (a view larger than
    the reference, or a pair farther than `max_distance`) get new labels of their own."""
    x = as_descriptors(descriptors, "descriptors")
    sizes = check_view_sizes(view_sizes, x.shape[0])
    if max_distance is not None and not (isinstance(max_distance, (int, float)) and max_distance >= 0):
        raise ValueError(f"max_distance must be a non-negative number or None, got {max_distance!r}")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    ref = x[: sizes[0]]
    labels = np.empty(x.shape[0], dtype=np.int64)
    labels[: sizes[0]] = np.arange(sizes[0])
    next_label = sizes[0]
    for v in range(1, len(sizes)):
        d = distance(x[starts[v]:starts[v + 1]], ref, metric).cpu().numpy()
        rows, cols = linear_sum_assignment(d)
        if max_distance is not None:
            ok = d[rows, cols] <= max_distance
            rows, cols = rows[ok], cols[ok]
        view_labels = np.full(sizes[v], -1, dtype=np.int64)
        view_labels[rows] = cols
        fresh = view_labels < 0
        view_labels[fresh] = next_label + np.arange(int(fresh.sum()))
        next_label += int(fresh.sum())
        labels[starts[v]:starts[v + 1]] = view_labels
    return matching_from_labels(torch.as_tensor(labels, device=x.device), next_label, sizes, dtype=x.dtype)


def _reference_rows(u: torch.Tensor, view_sizes, m: int) -> torch.Tensor:
    """Rows that stand for the m universe objects: the largest view's items, then (when m is larger) the
    rows least aligned with those already chosen."""
    big = int(np.argmax(view_sizes))
    start = sum(view_sizes[:big])
    chosen = list(range(start, start + view_sizes[big]))[:m]
    score = (u @ u[chosen].T).abs().sum(dim=1)
    taken = torch.zeros(u.shape[0], dtype=torch.bool, device=u.device)
    taken[chosen] = True
    while len(chosen) < m:
        nxt = int(torch.argmin(torch.where(taken, torch.inf, score)))
        chosen.append(nxt)
        taken[nxt] = True
        score += (u @ u[nxt]).abs()
    return torch.as_tensor(chosen, device=u.device)


def match_spectral(affinity, view_sizes, num_objects: int | None = None) -> Matching:
    """Permutation synchronisation (Pachauri, Kondor, Singh, NeurIPS 2013): the top-m eigenvectors of the
    aggregate association matrix (own-view blocks = identity) embed the items; each view is then rounded
    to distinct objects by a Hungarian assignment against reference rows (the largest view, extended when
    m exceeds it). m defaults to the largest view size — Pachauri's setting of full permutations."""
    dtype = resolve_dtype(affinity)
    a = as_dense_affinity(affinity, affinity.device if isinstance(affinity, torch.Tensor) else "cpu", dtype)
    sizes = check_view_sizes(view_sizes, a.shape[0])
    m = max(sizes) if num_objects is None else num_objects
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not max(sizes) <= m <= a.shape[0]:
        raise ValueError(f"num_objects must be an integer in {max(sizes)}..{a.shape[0]}, got {num_objects!r}")
    w = symmetrise_and_force_distinct(a, sizes, True)
    _, vectors = torch.linalg.eigh(w)
    u = vectors[:, -m:]
    u = u / torch.linalg.vector_norm(u, dim=1, keepdim=True).clamp_min(torch.finfo(u.dtype).tiny)
    cost = 1 - u @ u[_reference_rows(u, sizes, m)].T
    return matching_from_labels(hungarian_assign(cost, sizes), m, sizes, dtype=dtype)
