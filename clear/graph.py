"""From a similarity matrix to the noisy binary association graph that CLEAR rectifies."""
from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
import torch

from .similarity import as_descriptors, similarity


DEFAULT_TAU = 0.75        # the ICRA 2021 setting (clear-cos-0.75)
BLOCK_ENTRIES = 1 << 24   # sparse_association_graph's blocks hold at most this many similarities (128 MB in float64)
KEEP_RULES = ("sample", "top")


def _as_square(sim) -> torch.Tensor:
    s = sim if isinstance(sim, torch.Tensor) else torch.as_tensor(np.asarray(sim, dtype=np.float64))
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ValueError(f"similarity must be a square n×n matrix, got shape {tuple(s.shape)}")
    if s.shape[0] == 0:
        raise ValueError("empty input: similarity is 0×0")
    if not torch.isfinite(s).all():
        raise ValueError("similarity contains NaN or inf")
    return s if s.is_floating_point() else s.to(torch.float64)


def _check_tau(tau) -> float:
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau):
        raise ValueError(f"tau must be a finite number, got {tau!r}")
    return float(tau)


def association_graph(sim, tau: float = DEFAULT_TAU) -> torch.Tensor:
    """Binary n×n graph: 1 where sim ≥ τ (made symmetric, unit diagonal). A label-free τ comes from
    clear/thresholds.py (histogram_threshold or stable_threshold)."""
    s = _as_square(sim)
    tau = _check_tau(tau)
    s = (s + s.T) / 2
    g = (s >= tau).to(s.dtype)
    g.fill_diagonal_(1)
    return g


def sparse_association_graph(descriptors, metric: str = "cos", tau: float = DEFAULT_TAU, k: int = 32,
                             keep: str = "sample", block_rows: int | None = None) -> sp.csr_matrix:
    """The association graph of n descriptors (n×V) without the n×n similarity: scipy CSR, binary, symmetric,
    unit diagonal. A pair is a candidate when its similarity is ≥ τ (the rule of `association_graph`); each item
    keeps at most k of its candidates, and a pair is an edge when either of its items keeps it. An item with at
    most k candidates keeps them all, so where no item has more, this is `association_graph(similarity(X), τ)`
    (a pair within rounding of τ aside: here each pair's value is computed once, there it is averaged with its
    transpose). Above k, `keep` = "sample": k of them at random (a fixed seed: the same input, the same graph),
    so a dense cluster stays as well connected spectrally as its full graph; "top": the k most similar, which
    splits a large cluster into pieces CLEAR counts apart (docs/decisions/sparse-graph.md).
    The similarity is computed in blocks of rows against the rows after them (each pair once); memory: one
    block plus an n×k table."""
    x = as_descriptors(descriptors)
    tau = _check_tau(tau)
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if keep not in KEEP_RULES:
        raise ValueError(f"keep must be one of {KEEP_RULES}, got {keep!r}")
    n, k = x.shape[0], int(k)
    rows = block_rows or max(64, min(2048, BLOCK_ENTRIES // n))
    block = _candidate_blocks(x, metric, tau)
    if keep == "sample":   # a pair's rank: a random number from one fixed-seed tile of rows × n (block by block, so
        gen = torch.Generator().manual_seed(0)   # it depends on both items: a rank by partner alone would make
        tile = torch.rand((min(rows, n), n), generator=gen)   # every item keep the same few)
    score = torch.full((n, k), -math.inf)                  # each item's kept candidates: rank, partner
    partner = torch.zeros((n, k), dtype=torch.long)
    for a in range(0, n, rows):
        b = min(n, a + rows)
        s, refused = block(a, b)                           # rows a..b against rows a..n; refused: below τ
        refused[:, :b - a] |= ~torch.ones(b - a, b - a, dtype=torch.bool).triu(1)   # each pair once: j > i
        rank = (tile[:b - a, :n - a] if keep == "sample" else s.float()).masked_fill(refused, -math.inf)
        del s, refused
        top, col = rank.topk(min(k, rank.shape[1]), dim=1)   # each row's best among the rows after it
        _merge_kept(score, partner, slice(a, b), top, col + a)
        top, row = rank.topk(min(k, b - a), dim=0)            # each later row's best among this block's rows
        _merge_kept(score, partner, slice(a, n), top.T, row.T + a)
    kept = torch.isfinite(score)
    i = torch.arange(n)[:, None].expand(n, k)[kept].numpy()
    j = partner[kept].numpy()
    diag = np.arange(n)
    r, c = np.concatenate([i, j, diag]), np.concatenate([j, i, diag])
    g = sp.csr_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    g.data[:] = 1.0   # a pair kept at both ends was summed twice
    return g


def _candidate_blocks(x: torch.Tensor, metric: str, tau: float):
    """block(a, b) → (similarity(X[a:b], X[a:], metric), whether each pair is below τ). Cosine and correlation are
    one float32 product of rows normalised once in float64 (as `similarity` does); a pair whose float32 value lies
    within the product's rounding bound of τ is decided on its float64 value, so the rule is the float64 one.
    The other metrics go through `similarity` block by block."""
    if metric not in ("cos", "cosdist", "corr"):
        def exact(a, b):
            s = similarity(x[a:b], x[a:], metric)
            return s, s < tau
        return exact
    y = (x - x.mean(dim=1, keepdim=True) if metric == "corr" else x).to(torch.float64)
    y = y / torch.linalg.vector_norm(y, dim=1, keepdim=True).clamp_min(1e-300)
    y32 = y.to(torch.float32)
    slack = 2 * (y.shape[1] + 2) * 2.0 ** -24   # |float32 dot − dot| of unit rows, rounding of the inputs included

    def fast(a, b):
        s = y32[a:b] @ y32[a:].T
        refused = s < tau
        r, c = torch.nonzero((s >= tau - slack) & (s <= tau + slack), as_tuple=True)
        if r.numel():
            refused[r, c] = (y[a + r] * y[a + c]).sum(dim=1) < tau
        return s, refused
    return fast


def _merge_kept(score: torch.Tensor, partner: torch.Tensor, rows: slice, top: torch.Tensor, col: torch.Tensor):
    """Fold candidates (rank score, partner) into the running per-item table of the k best, in place."""
    v = torch.cat([score[rows], top], dim=1)
    c = torch.cat([partner[rows], col], dim=1)
    best, pos = v.topk(score.shape[1], dim=1)
    score[rows], partner[rows] = best, c.gather(1, pos)
