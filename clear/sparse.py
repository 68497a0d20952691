"""CLEAR's steps 1–6 for large inputs: a scipy sparse Laplacian, and only the eigenpairs that steps 5–6 can use.

Per connected component this keeps every eigenpair below the threshold plus at least as many of the smallest
as the universe-size rule might ask for, so the estimate of m and the embedding equal the dense path's.
Small components are solved densely (batched torch eigh); large ones by Chebyshev-filtered subspace
iteration, growing the block until it holds every eigenvalue below the threshold with a margin.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .matching import as_sparse_affinity
from .multiway import (EigenBlocks, batched_eigh, component_labels, embed, estimate_universe_size,
                       group_components, smallest_eigenvectors)

DENSE_BLOCK_MAX = 800  # components up to this size are solved densely


def symmetrise_and_force_distinct_sparse(a: sp.csr_matrix, view_sizes, distinct: bool = True) -> sp.csr_matrix:
    """P = (A + Aᵀ)/2; with `distinct`, each view's own block becomes the identity."""
    p = ((a + a.T) / 2).tocoo()
    if distinct:
        vid = np.repeat(np.arange(len(view_sizes)), view_sizes)
        keep = vid[p.row] != vid[p.col]
        n = p.shape[0]
        p = sp.coo_matrix((p.data[keep], (p.row[keep], p.col[keep])), shape=p.shape) + sp.identity(n, format="coo")
    return p.tocsr()


def build_laplacian_sparse(p: sp.csr_matrix) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """Adjacency A = P without its diagonal, degree D = row sums, L = D − A."""
    adjacency = (p - sp.diags(p.diagonal())).tocsr()
    adjacency.eliminate_zeros()
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    return (sp.diags(degree) - adjacency).tocsr(), adjacency, degree


def normalise_laplacian_sparse(laplacian: sp.csr_matrix, degree: np.ndarray) -> sp.csr_matrix:
    """L_nrm = (D+I)^-½ L (D+I)^-½."""
    scale = sp.diags(1 / np.sqrt(degree + 1))
    return (scale @ laplacian @ scale).tocsr()


def dense_blocks(lap_nrm: sp.csr_matrix, group: np.ndarray) -> torch.Tensor:
    """(B, s, s) dense stack of the L_nrm blocks of B equally sized components, scattered from the nonzeros."""
    bsz, s = group.shape
    block_of = np.full(lap_nrm.shape[0], -1)
    pos = np.zeros(lap_nrm.shape[0], dtype=np.int64)
    block_of[group] = np.arange(bsz)[:, None]
    pos[group] = np.arange(s)[None, :]
    coo = lap_nrm.tocoo()
    inside = block_of[coo.row] >= 0  # a component's nonzeros never leave it, so checking the row suffices
    out = np.zeros((bsz, s, s))
    out[block_of[coo.row[inside]], pos[coo.row[inside]], pos[coo.col[inside]]] = coo.data[inside]
    return torch.from_numpy(out)


def count_to_keep(values: np.ndarray, need: int, threshold: float | None) -> int:
    """Pairs a component must hand on: `need` smallest, and (if thresholded) all below the threshold."""
    below = int((values < threshold).sum()) if threshold is not None else 0
    return min(values.shape[-1], max(need, below))


def chebyshev_filter(m: sp.csr_matrix, x: np.ndarray, degree: int, cut: float, top: float) -> np.ndarray:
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


def rayleigh_ritz(m: sp.csr_matrix, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ritz values/vectors of M on span(X), ascending, and each pair's residual norm ‖Mv − θv‖."""
    q, _ = np.linalg.qr(x)
    mq = m @ q
    theta, w = np.linalg.eigh(q.T @ mq)
    v, mv = q @ w, mq @ w
    return theta, v, np.linalg.norm(mv - v * theta, axis=0)


def partial_eigh(block: sp.csr_matrix, need: int, threshold: float | None, tol: float = 1e-9,
                 degree: int = 12, max_rounds: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Smallest eigenpairs of one large component: at least `need`, and all below `threshold`.

    Chebyshev-filtered subspace iteration. Lanczos (eigsh) resolves every eigenvector of the tight cluster
    near 0 one by one and is slow there; this only needs the cluster's invariant subspace, which the filter
    separates from the rest of the spectrum (L_nrm's spectrum lies in [0, 2)) in a few rounds."""
    s = block.shape[0]
    rng = np.random.default_rng(0)  # fixed start: reproducible answers
    guard = 16
    k = min(s, max(need, 16) + guard)
    x = rng.standard_normal((s, k))
    theta, v, res = rayleigh_ritz(block, x)
    for _ in range(max_rounds):
        below = int((theta < threshold).sum()) if threshold is not None else 0
        want = min(s, max(need, below))
        if want + guard > k and k < s:  # the block must hold every wanted pair plus a margin
            extra = min(s, want + guard + k // 2) - k
            x, k = np.hstack([v, rng.standard_normal((s, extra))]), k + extra
            theta, v, res = rayleigh_ritz(block, x)
            continue
        check = min(want + 1, k)  # one past the wanted ones shows no other eigenvalue hides below τ
        if (res[:want] <= tol).all() and (check == want or res[want] <= 1e3 * tol or theta[want] - res[want] >= (
                threshold if threshold is not None else -np.inf)):
            return theta[:want], v[:, :want]
        cut = float(theta[-1])
        theta, v, res = rayleigh_ritz(block, chebyshev_filter(block, v, degree, cut, 2.0))
    raise RuntimeError(f"sparse eigensolver did not converge on a component of {s} items")


def block_eigendecomposition_sparse(lap_nrm: sp.csr_matrix, adjacency: sp.csr_matrix, need: int,
                                    threshold: float | None) -> list[EigenBlocks]:
    """Per connected component, the eigenpairs of L_nrm that steps 5–6 may use."""
    out = []
    for group in group_components(component_labels(adjacency)):
        s = group.shape[1]
        need_s = min(s, need)
        if s <= DENSE_BLOCK_MAX:
            blocks = batched_eigh(dense_blocks(lap_nrm, group), torch.from_numpy(group))
            keep = max(count_to_keep(v, need_s, threshold) for v in blocks.values.numpy())
            out.append(EigenBlocks(blocks.nodes, blocks.values[:, :keep], blocks.vectors[:, :, :keep]))
            continue
        for comp in group:
            vals, vecs = partial_eigh(lap_nrm[comp][:, comp], need_s, threshold)
            out.append(EigenBlocks(torch.from_numpy(comp[None, :]), torch.from_numpy(vals[None, :]),
                                   torch.from_numpy(np.ascontiguousarray(vecs)[None, :, :])))
    return out


def sparse_spectral_embedding(affinity, view_sizes, num_objects, eig_threshold, distinct) -> torch.Tensor:
    """Steps 1–6 on a sparse matrix: the row-normalised n×m embedding (float64, CPU)."""
    a = as_sparse_affinity(affinity)
    if a.shape[0] != sum(view_sizes):
        raise ValueError(f"view_sizes sum to {sum(view_sizes)} but the affinity has {a.shape[0]} rows")
    p = symmetrise_and_force_distinct_sparse(a, view_sizes, distinct)
    laplacian, adjacency, degree = build_laplacian_sparse(p)
    lap_nrm = normalise_laplacian_sparse(laplacian, degree)
    if num_objects is not None:
        blocks = block_eigendecomposition_sparse(lap_nrm, adjacency, num_objects, None)
    else:
        need = max(view_sizes) if distinct else 1
        blocks = block_eigendecomposition_sparse(lap_nrm, adjacency, need, eig_threshold)
        values = torch.cat([b.values.reshape(-1) for b in blocks])
        num_objects = estimate_universe_size(values, view_sizes, eig_threshold, distinct)
    return embed(smallest_eigenvectors(blocks, a.shape[0], num_objects))
