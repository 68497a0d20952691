"""From a similarity matrix to the noisy binary association graph that CLEAR rectifies."""
from __future__ import annotations

import math

import numpy as np
import torch


DEFAULT_TAU = 0.75        # the ICRA 2021 setting (clear-cos-0.75)


def _as_square(sim) -> torch.Tensor:
    s = sim if isinstance(sim, torch.Tensor) else torch.as_tensor(np.asarray(sim, dtype=np.float64))
    if s.ndim != 2 or s.shape[0] != s.shape[1]:
        raise ValueError(f"similarity must be a square n×n matrix, got shape {tuple(s.shape)}")
    if s.shape[0] == 0:
        raise ValueError("empty input: similarity is 0×0")
    if not torch.isfinite(s).all():
        raise ValueError("similarity contains NaN or inf")
    return s if s.is_floating_point() else s.to(torch.float64)


def association_graph(sim, tau: float = DEFAULT_TAU) -> torch.Tensor:
    """Binary n×n graph: 1 where sim ≥ τ (made symmetric, unit diagonal). A label-free τ comes from
    clear/thresholds.py (histogram_threshold or stable_threshold)."""
    s = _as_square(sim)
    if isinstance(tau, bool) or not isinstance(tau, (int, float)) or not math.isfinite(tau):
        raise ValueError(f"tau must be a finite number, got {tau!r}")
    s = (s + s.T) / 2
    g = (s >= tau).to(s.dtype)
    g.fill_diagonal_(1)
    return g
