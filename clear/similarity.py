"""Descriptor similarities and distances, batched: X (n×V) against Y (k×V) gives an n×k matrix.

Rows are topic–word count or probability vectors. Every metric except cosine first normalises rows to sum 1
(so raw counts and probabilities give the same answer). A row with no mass stays zero: its cos, TO and
Hellinger similarity to anything is 0.

Convention: `distance(X, Y, metric)` returns a distance (0 = identical, larger = less alike);
`similarity(X, Y, metric)` returns a similarity in [0, 1] for non-negative rows (1 = identical; corr: [−1, 1]):

| metric      | distance                         | similarity                               |
|-------------|----------------------------------|------------------------------------------|
| "cos"       | 1 − cos                          | cos = ⟨x, y⟩ / (‖x‖ ‖y‖) (raw rows)        |
| "cosdist"   | 1 − cos                          | cos                                      |
| "to"        | 1 − TO (= ½‖p − q‖₁, the TVD)    | topic overlap TO = Σ min(pᵢ, qᵢ)          |
| "l1"        | ‖p − q‖₁                         | 1 − ½‖p − q‖₁ (= TO)                      |
| "l2"        | ‖p − q‖₂                         | 1 − ‖p − q‖₂ / √2                         |
| "hellinger" | H = ‖√p − √q‖₂ / √2              | 1 − H                                    |
| "corr"      | 1 − r                            | Pearson r of the rows (raw rows; in [−1, 1]) |

"corr" is the cosine of the rows after each is centred on its own mean: unlike cos, words that are common in
every row do not make every pair look alike.
"""
from __future__ import annotations

import math

import numpy as np
import torch

METRICS = ("cos", "to", "l1", "l2", "cosdist", "hellinger", "corr")


def as_descriptors(x, name: str = "X") -> torch.Tensor:
    """n×V float tensor (float64 unless a float32/float64 tensor is given), checked for NaN/inf."""
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if t.ndim != 2:
        raise ValueError(f"descriptors {name} must be a 2-D n×V matrix, got shape {tuple(t.shape)}")
    if t.shape[0] == 0 or t.shape[1] == 0:
        raise ValueError(f"empty input: descriptors {name} have shape {tuple(t.shape)}")
    if t.dtype not in (torch.float32, torch.float64):
        t = t.to(torch.float64)
    if not torch.isfinite(t).all():
        rows = torch.nonzero(~torch.isfinite(t).all(dim=1)).reshape(-1)[:5].tolist()
        raise ValueError(f"descriptors {name} contain NaN or inf (rows {rows}...)")
    return t


def _normalise_rows(x: torch.Tensor) -> torch.Tensor:
    """Rows as probability vectors; needs non-negative entries."""
    if (x < 0).any():
        raise ValueError("descriptors must be non-negative for this metric (they are normalised to sum 1)")
    total = x.sum(dim=1, keepdim=True)
    return x / torch.where(total > 0, total, torch.ones_like(total))


def cosine(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    nx = torch.linalg.vector_norm(x, dim=1, keepdim=True)
    ny = torch.linalg.vector_norm(y, dim=1, keepdim=True)
    return (x / nx.clamp_min(1e-300)) @ (y / ny.clamp_min(1e-300)).T


def correlation(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Pearson correlation of every row of x with every row of y (a constant row correlates 0 with anything)."""
    return cosine(x - x.mean(dim=1, keepdim=True), y - y.mean(dim=1, keepdim=True))


def _pair(x, y):
    x = as_descriptors(x, "X")
    y = x if y is None else as_descriptors(y, "Y").to(device=x.device, dtype=x.dtype)
    if y.shape[1] != x.shape[1]:
        raise ValueError(f"X has {x.shape[1]} columns but Y has {y.shape[1]}")
    return x, y


def _check_metric(metric: str) -> None:
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")


def distance(x, y=None, metric: str = "l2") -> torch.Tensor:
    """n×k distances between the rows of X and of Y (Y = X when omitted); see the module table."""
    _check_metric(metric)
    x, y = _pair(x, y)
    if metric in ("cos", "cosdist"):
        return (1 - cosine(x, y)).clamp_min(0)
    if metric == "corr":
        return 1 - correlation(x, y)
    p, q = _normalise_rows(x), _normalise_rows(y)
    if metric == "to":  # Σ min(p, q) = (Σp + Σq − ‖p − q‖₁)/2 holds for any non-negative rows, empty ones too
        overlap = (p.sum(1)[:, None] + q.sum(1)[None, :] - torch.cdist(p, q, p=1)) / 2
        return (1 - overlap).clamp(0, 1)
    if metric == "l1":
        return torch.cdist(p, q, p=1)
    if metric == "l2":
        return torch.cdist(p, q, p=2)
    bhattacharyya = (p.sqrt() @ q.sqrt().T).clamp(0, 1)
    return (1 - bhattacharyya).sqrt()  # Hellinger: ‖√p − √q‖² / 2 = 1 − Σ √(pq)


def similarity(x, y=None, metric: str = "cos") -> torch.Tensor:
    """n×k similarities in [0, 1] (1 = identical) between the rows of X and of Y; see the module table."""
    _check_metric(metric)
    if metric in ("cos", "cosdist"):
        x, y = _pair(x, y)
        return cosine(x, y)
    if metric == "corr":
        return correlation(*_pair(x, y))
    if metric in ("to", "l1"):
        return 1 - distance(x, y, "to")
    if metric == "l2":
        return 1 - distance(x, y, "l2") / math.sqrt(2)
    return 1 - distance(x, y, "hellinger")
