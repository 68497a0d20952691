"""Symmetric eigensolvers for CLEAR's block eigendecomposition (step 4): only the smallest pairs are ever used.

- `batched_eigh`: torch.linalg.eigh of a stack of equally sized blocks (any device), every pair;
- `partial_dense_eigh`: LAPACK's MRRR driver (syevr) on one dense CPU block, only the pairs below a value or
  up to an index — the tridiagonal reduction is shared, the O(s²k) back-transform replaces O(s³);
- `subspace_eigh`: Chebyshev-filtered subspace iteration on one sparse block.
Every solver returns, ascending, the pairs a component must hand on: the `need` smallest and all below `threshold`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse as sp
import torch


@dataclass
class EigenBlocks:
    """Eigenpairs of equally sized connected components, batched: B components of s nodes, k pairs each."""
    nodes: torch.Tensor    # (B, s) item indices
    values: torch.Tensor   # (B, k) eigenvalues, ascending
    vectors: torch.Tensor  # (B, s, k)


def batched_eigh(blocks: torch.Tensor, nodes: torch.Tensor, need: int | None = None,
                 threshold: float | None = None) -> EigenBlocks:
    """torch.linalg.eigh of a (B, s, s) stack of symmetric blocks; with `need`, keep only the pairs any
    block of the stack must hand on."""
    values, vectors = torch.linalg.eigh(blocks)
    if need is not None:
        below = int((values < threshold).sum(dim=1).max()) if threshold is not None else 0
        keep = min(values.shape[1], max(need, below))   # what the block that needs the most must hand on
        if keep < values.shape[1]:
            values, vectors = values[:, :keep], vectors[:, :, :keep]
    return EigenBlocks(nodes=nodes, values=values, vectors=vectors)


def partial_dense_eigh(block: np.ndarray, need: int, threshold: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenpairs of one dense symmetric block: every pair below `threshold`, at least `need`."""
    s = block.shape[0]
    need = min(need, s)
    if threshold is not None:
        values, vectors = scipy.linalg.eigh(block, subset_by_value=(-np.inf, threshold), driver="evr",
                                            check_finite=False)
        if values.size >= need:
            return values, vectors
    return scipy.linalg.eigh(block, subset_by_index=(0, need - 1), driver="evr", check_finite=False)


def _chebyshev_filter(m: sp.csr_matrix, x: np.ndarray, degree: int, cut: float, top: float) -> np.ndarray:
    """p(M)·X with p the degree-d Chebyshev polynomial that stays within ±1 on [cut, top] and grows fast
    below `cut` (scaled three-term recurrence of Zhou & Saad, so nothing overflows; M's spectrum starts at 0)."""
    half, centre = (top - cut) / 2, (top + cut) / 2
    sigma = sigma1 = half / (0.0 - centre)
    prev, cur = x, (m @ x - centre * x) * (sigma1 / half)
    for _ in range(degree - 1):
        sigma2 = 1 / (2 / sigma1 - sigma)
        prev, cur = cur, (m @ cur - centre * cur) * (2 * sigma2 / half) - (sigma * sigma2) * prev
        sigma = sigma2
    return cur


def _rayleigh_ritz(m: sp.csr_matrix, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ritz values/vectors of M on span(X), ascending, and each pair's residual norm ‖Mv − θv‖."""
    # torch's LAPACK, not numpy's: OpenBLAS's threads stall on a busy machine (0.4 s for a QR that takes 2 ms)
    q = torch.linalg.qr(torch.from_numpy(np.ascontiguousarray(x))).Q.numpy()
    mq = m @ q
    theta, w = (t.numpy() for t in torch.linalg.eigh(torch.from_numpy(q.T @ mq)))
    v, mv = q @ w, mq @ w
    return theta, v, np.linalg.norm(mv - v * theta, axis=0)


def _count_below(m: sp.csr_matrix, threshold: float, rng, probes: int = 4, degree: int = 80) -> float:
    """Estimated number of eigenvalues of M (spectrum in [0, 2]) below `threshold`: Hutchinson's trace of a
    Jackson-damped Chebyshev expansion of the step function (kernel polynomial method). It sizes the first
    subspace, so the iteration does not grow its block round by round."""
    s = m.shape[0]
    a = np.arccos(np.clip(threshold - 1.0, -1.0, 1.0))
    k = np.arange(degree + 1)
    coef = np.empty(degree + 1)
    coef[0], coef[1:] = (np.pi - a) / np.pi, -2 * np.sin(k[1:] * a) / (k[1:] * np.pi)
    alpha = np.pi / (degree + 2)  # Jackson damping: no Gibbs ringing at the step
    coef *= ((degree + 2 - k) * np.cos(k * alpha) + np.sin(k * alpha) / np.tan(alpha)) / (degree + 2)
    z = rng.choice((-1.0, 1.0), size=(s, probes))
    shifted = lambda x: m @ x - x  # spectrum mapped to [-1, 1]
    prev, cur = z, shifted(z)
    total = coef[0] * np.einsum("ij,ij->", z, prev) + coef[1] * np.einsum("ij,ij->", z, cur)
    for j in range(2, degree + 1):
        prev, cur = cur, 2 * shifted(cur) - prev
        total += coef[j] * np.einsum("ij,ij->", z, cur)
    return float(total / probes)


def subspace_eigh(block: sp.csr_matrix, need: int, threshold: float | None, tol: float = 1e-9,
                  degree: int = 12, max_rounds: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenpairs of one large sparse component: at least `need`, and all below `threshold`.

    Chebyshev-filtered subspace iteration. Lanczos (eigsh) resolves every eigenvector of the tight cluster
    near 0 one by one and is slow there; this only needs the cluster's invariant subspace, which the filter
    separates from the rest of the spectrum (L_nrm's spectrum lies in [0, 2)) in a few rounds."""
    s = block.shape[0]
    rng = np.random.default_rng(0)  # fixed start: reproducible answers
    guard, growths = 16, 0
    k = min(s, max(need, 16) + guard)
    x = rng.standard_normal((s, k))
    theta, v, res = _rayleigh_ritz(block, x)
    for _ in range(max_rounds):
        below = int((theta < threshold).sum()) if threshold is not None else 0
        want = min(s, max(need, below))
        if want + guard > k and k < s:  # the block must hold every wanted pair plus a margin
            growths += 1
            target = want + guard + min(k // 2, 2 * guard)
            if growths == 2 and threshold is not None:  # too small twice: ask the spectrum how big it must be
                # (counted a little below τ: the damped step leaks the bulk above τ in) and jump there; one
                # growth, the common case, costs no estimate
                est = int(np.ceil(1.1 * _count_below(block, threshold - 0.05, rng))) + guard
                target = max(target, est)
            extra = min(s, target) - k
            x, k = np.hstack([v, rng.standard_normal((s, extra))]), k + extra
            theta, v, res = _rayleigh_ritz(block, x)
            continue
        check = min(want + 1, k)  # one past the wanted ones shows no other eigenvalue hides below τ
        if (res[:want] <= tol).all() and (check == want or res[want] <= 1e3 * tol or theta[want] - res[want] >= (
                threshold if threshold is not None else -np.inf)):
            return theta[:want], v[:, :want]
        cut = float(theta[-1])
        theta, v, res = _rayleigh_ritz(block, _chebyshev_filter(block, v, degree, cut, 2.0))
    raise RuntimeError(f"sparse eigensolver did not converge on a component of {s} items")
