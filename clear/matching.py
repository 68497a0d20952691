"""The `Matching` result type and input checks shared by CLEAR and the baselines."""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral
from typing import Sequence

import numpy as np
import scipy.sparse as sp
import torch


@dataclass
class Matching:
    """A consistent multi-view association.

    labels: (n,) int64 universe id of every item, rows ordered view by view.
    num_objects: m, the universe size (ids are 0..m-1; an id can be unused in rare degenerate cases).
    lifting: (n, m) 0/1 tensor, one 1 per row (lifting[i, labels[i]] = 1).
    view_sizes: item count of every view, as given.
    """

    labels: torch.Tensor
    num_objects: int
    lifting: torch.Tensor
    view_sizes: tuple[int, ...]

    def pairwise(self) -> torch.Tensor:
        """n×n cycle-consistent pairwise matches, lifting · liftingᵀ (1 where two items share an id)."""
        return self.lifting @ self.lifting.T

    def view_slice(self, view: int) -> slice:
        if not 0 <= view < len(self.view_sizes):
            raise ValueError(f"view {view} out of range: there are {len(self.view_sizes)} views")
        start = sum(self.view_sizes[:view])
        return slice(start, start + self.view_sizes[view])

    def view_labels(self, view: int) -> torch.Tensor:
        """Universe ids of the items of one view (e.g. one robot's topic k → global label)."""
        return self.labels[self.view_slice(view)]


def matching_from_labels(labels: torch.Tensor, num_objects: int, view_sizes: Sequence[int],
                         dtype: torch.dtype = torch.float64) -> Matching:
    labels = labels.to(torch.long)
    lifting = torch.zeros(labels.numel(), num_objects, dtype=dtype, device=labels.device)
    if labels.numel():
        lifting[torch.arange(labels.numel(), device=labels.device), labels] = 1
    return Matching(labels=labels, num_objects=int(num_objects), lifting=lifting,
                    view_sizes=tuple(int(k) for k in view_sizes))


def check_view_sizes(view_sizes, n: int | None = None) -> tuple[int, ...]:
    """View sizes must be positive integers that sum to n."""
    if isinstance(view_sizes, torch.Tensor):
        view_sizes = view_sizes.tolist()
    elif isinstance(view_sizes, np.ndarray):
        view_sizes = view_sizes.tolist()
    try:
        sizes = list(view_sizes)
    except TypeError:
        raise ValueError(f"view_sizes must be a sequence of item counts, got {type(view_sizes).__name__}") from None
    if not sizes:
        raise ValueError("empty input: view_sizes has no views")
    for i, k in enumerate(sizes):
        if isinstance(k, bool) or not isinstance(k, Integral):
            raise ValueError(f"view_sizes[{i}] = {k!r} is not an integer")
        if k <= 0:
            raise ValueError(f"view_sizes[{i}] = {k}: every view needs at least one item")
    if n is not None and sum(sizes) != n:
        raise ValueError(f"view_sizes sum to {sum(sizes)} but the affinity has {n} rows")
    return tuple(int(k) for k in sizes)


def view_index(view_sizes: Sequence[int], device=None) -> torch.Tensor:
    """(n,) view id of every item."""
    sizes = torch.as_tensor(view_sizes, dtype=torch.long, device=device)
    return torch.repeat_interleave(torch.arange(len(view_sizes), device=device), sizes)


def resolve_device(x, device) -> torch.device:
    if device is not None:
        return torch.device(device)
    if isinstance(x, torch.Tensor):
        return x.device
    return torch.device("cpu")


def resolve_dtype(x) -> torch.dtype:
    """float32 tensors stay float32 (so a GPU run can be cheap); everything else becomes float64."""
    if isinstance(x, torch.Tensor) and x.dtype in (torch.float32, torch.float64):
        return x.dtype
    if isinstance(x, np.ndarray) and x.dtype == np.float32:
        return torch.float32
    return torch.float64


def _check_values(values: torch.Tensor | np.ndarray, what: str) -> None:
    values = torch.as_tensor(values)
    if values.numel() == 0:
        return
    if not torch.isfinite(values).all():
        bad = int((~torch.isfinite(values)).sum())
        raise ValueError(f"{what} has {bad} non-finite entries (NaN or inf)")
    if (values < 0).any():
        raise ValueError(f"{what} has negative entries (min {float(values.min()):.4g}); "
                         "association weights must be >= 0")


def as_dense_affinity(affinity, device, dtype) -> torch.Tensor:
    """Validate a dense n×n affinity and return it as a tensor on `device`."""
    if sp.issparse(affinity):
        affinity = affinity.toarray()
    if isinstance(affinity, torch.Tensor):
        if affinity.is_sparse or affinity.layout != torch.strided:
            affinity = affinity.to_dense()
        a = affinity
    else:
        try:
            a = torch.as_tensor(np.asarray(affinity))
        except (TypeError, ValueError) as err:
            raise ValueError(f"affinity is not a numeric array: {err}") from None
    if a.dtype == torch.bool:
        a = a.to(torch.float64)
    if a.is_complex() or not (a.is_floating_point() or a.dtype in
                              (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)):
        raise ValueError(f"affinity must be real-valued, got dtype {a.dtype}")
    _check_shape(tuple(a.shape))
    a = a.to(device=device, dtype=dtype)
    _check_values(a, "affinity")
    return a


def as_sparse_affinity(affinity) -> sp.csr_matrix:
    """Validate an n×n affinity and return it as a float64 scipy CSR matrix (CPU)."""
    if sp.issparse(affinity):
        a = sp.csr_matrix(affinity, dtype=np.float64)
    elif isinstance(affinity, torch.Tensor):
        if affinity.layout != torch.strided:
            coo = affinity.coalesce() if affinity.layout == torch.sparse_coo else affinity.to_sparse_coo().coalesce()
            i, v = coo.indices().cpu().numpy(), coo.values().detach().cpu().to(torch.float64).numpy()
            a = sp.csr_matrix((v, (i[0], i[1])), shape=tuple(coo.shape))
        else:
            a = csr_from_dense(affinity.detach().cpu().to(torch.float64).numpy())
    else:
        try:
            dense = np.asarray(affinity, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"affinity is not a numeric array: {err}") from None
        _check_shape(dense.shape)
        a = csr_from_dense(dense)
    _check_shape(a.shape)
    _check_values(a.data, "affinity")
    return a


def csr_from_dense(dense: np.ndarray) -> sp.csr_matrix:
    """scipy CSR of a dense matrix from one pass over its flat nonzeros (scipy's own conversion takes several)."""
    mask = dense != 0   # NaN stays in (validation refuses it); a boolean mask scans 4× faster than the floats
    flat = np.flatnonzero(mask)
    indptr = np.zeros(dense.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.count_nonzero(mask, axis=1), out=indptr[1:])
    return sp.csr_matrix((dense.ravel()[flat], flat % dense.shape[1], indptr), shape=dense.shape)


def _check_shape(shape: tuple) -> None:
    if len(shape) != 2:
        raise ValueError(f"affinity must be a 2-D n×n matrix, got shape {shape}")
    if shape[0] != shape[1]:
        raise ValueError(f"affinity must be square, got shape {shape[0]}×{shape[1]}")
    if shape[0] == 0:
        raise ValueError("empty input: affinity is 0×0")


def is_sparse_input(affinity) -> bool:
    return sp.issparse(affinity) or (isinstance(affinity, torch.Tensor) and affinity.layout != torch.strided)


def check_positive(value, name: str) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)
