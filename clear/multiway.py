"""`clear.match`: CLEAR (Fathian et al., T-RO 2020), consistent multi-view matching from a noisy pairwise
association graph. Validates once, runs steps 1–6 on the dense or the sparse path (`dense`, `sparse`), then
steps 7–8 (`steps`) on the embedding either path made.
"""
from __future__ import annotations

import numpy as np
import torch

from . import dense, sparse
from .matching import (Matching, as_dense_affinity, as_sparse_affinity, check_positive, check_view_sizes,
                       is_sparse_input, matching_from_labels, resolve_device, resolve_dtype)
from .steps import assign_to_pivots, pick_pivots

SPARSE_MIN_ITEMS = 1200  # method="auto" takes the sparse path from here: the crossover measured by eval/bench/bench_clear.py
_ASSIGNMENTS = ("greedy", "hungarian")
_METHODS = ("auto", "dense", "sparse")


def _check_options(n, view_sizes, num_objects, eig_threshold, distinct, assignment, method):
    if assignment not in _ASSIGNMENTS:
        raise ValueError(f"assignment must be one of {_ASSIGNMENTS}, got {assignment!r}")
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    check_positive(eig_threshold, "eig_threshold")
    if num_objects is not None:
        if isinstance(num_objects, bool) or not isinstance(num_objects, (int, np.integer)) or not 1 <= num_objects <= n:
            raise ValueError(f"num_objects must be an integer in 1..{n}, got {num_objects!r}")
        if distinct and num_objects < max(view_sizes):
            raise ValueError(f"num_objects={num_objects} is smaller than the largest view ({max(view_sizes)} "
                             "items): distinct labels within a view are impossible")


def choose_path(n: int, method: str) -> str:
    """"dense" or "sparse": as asked, or for "auto" by size."""
    if method != "auto":
        return method
    return "sparse" if n >= SPARSE_MIN_ITEMS else "dense"


def _validated_affinity(affinity, path: str, device, dtype):
    """The affinity checked once (shape, finite, >= 0) and in the form its path takes: a dense tensor on
    `device` or a float64 scipy CSR matrix."""
    if not (isinstance(affinity, (torch.Tensor, np.ndarray)) or is_sparse_input(affinity)):
        try:
            affinity = np.asarray(affinity, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"affinity is not a numeric array: {err}") from None
    return as_sparse_affinity(affinity) if path == "sparse" else as_dense_affinity(affinity, device, dtype)


def match(affinity, view_sizes, *, num_objects: int | None = None, eig_threshold: float = 0.5,
          distinct: bool = True, assignment: str = "greedy", device=None, method: str = "auto") -> Matching:
    """Consistent multi-view matching of n items (rows ordered view by view) from an n×n affinity.

    affinity: numpy array, torch tensor (dense or sparse) or scipy sparse matrix, binary or weighted (>= 0).
    view_sizes: items per view. num_objects: universe size m (estimated from the spectrum when None).
    distinct: items of one view are distinct objects (per-view assignment); False lets them merge.
    assignment: "greedy" (the reference's) or "hungarian". method: "auto" (sparse from SPARSE_MIN_ITEMS
    items on), "dense" or "sparse". Result tensors live on `device`, else the input's device.
    """
    if method not in _METHODS:
        raise ValueError(f"method must be one of {_METHODS}, got {method!r}")
    dev, dtype = resolve_device(affinity, device), resolve_dtype(affinity)
    n = affinity.shape[0] if hasattr(affinity, "shape") and len(affinity.shape) == 2 else None
    path = choose_path(n or 0, method)
    a = _validated_affinity(affinity, path, dev, dtype)
    n = a.shape[0]
    view_sizes = check_view_sizes(view_sizes, n)
    _check_options(n, view_sizes, num_objects, eig_threshold, distinct, assignment, method)
    driver = sparse if path == "sparse" else dense
    u = driver.spectral_embedding(a, view_sizes, num_objects, eig_threshold, distinct).to(device=dev, dtype=dtype)
    m = u.shape[1]
    pivots = pick_pivots(u, m)
    labels = assign_to_pivots(u, pivots, view_sizes, assignment, distinct)
    return matching_from_labels(labels, m, view_sizes, dtype=dtype)
