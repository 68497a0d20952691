"""CLEAR's steps 1–4 on a scipy sparse matrix, for inputs too large for a dense n×n (steps 5–8: `steps`)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .eigen import EigenBlocks, batched_eigh, subspace_eigh
from .steps import component_labels, group_components

DENSE_BLOCK_MAX = 400  # components up to this size are solved densely, larger ones by subspace iteration
                       # (crossover 300–500 items on one core: docs/decisions/sparse-crossover.md)


# --- step 1 -------------------------------------------------------------------------------------------
def symmetrise_and_force_distinct_sparse(a: sp.csr_matrix, view_sizes, distinct: bool = True) -> sp.csr_matrix:
    """P = (A + Aᵀ)/2; with `distinct`, each view's own block becomes the identity."""
    p = ((a + a.T) / 2).tocoo()
    if distinct:
        vid = np.repeat(np.arange(len(view_sizes)), view_sizes)
        keep = vid[p.row] != vid[p.col]
        n = p.shape[0]
        p = sp.coo_matrix((p.data[keep], (p.row[keep], p.col[keep])), shape=p.shape) + sp.identity(n, format="coo")
    return p.tocsr()


# --- step 2 -------------------------------------------------------------------------------------------
def build_laplacian_sparse(p: sp.csr_matrix) -> tuple[sp.csr_matrix, sp.csr_matrix, np.ndarray]:
    """Adjacency A = P without its diagonal, degree D = row sums, L = D − A."""
    adjacency = (p - sp.diags(p.diagonal())).tocsr()
    adjacency.eliminate_zeros()
    degree = np.asarray(adjacency.sum(axis=1)).reshape(-1)
    return (sp.diags(degree) - adjacency).tocsr(), adjacency, degree


# --- step 3 -------------------------------------------------------------------------------------------
def normalise_laplacian_sparse(laplacian: sp.csr_matrix, degree: np.ndarray) -> sp.csr_matrix:
    """L_nrm = (D+I)^-½ L (D+I)^-½."""
    scale = sp.diags(1 / np.sqrt(degree + 1))
    return (scale @ laplacian @ scale).tocsr()


# --- step 4 -------------------------------------------------------------------------------------------
def _dense_blocks(coo: sp.coo_matrix, groups: list[np.ndarray]):
    """For each group of B equally sized components of s items, the (B, s, s) dense stack of their L_nrm blocks
    (L_nrm in COO form), scattered from the nonzeros; one sort of the nonzeros serves every group."""
    n = coo.shape[0]
    group_of, block_of, pos = np.full(n, len(groups)), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    for g, group in enumerate(groups):
        group_of[group] = g
        block_of[group] = np.arange(group.shape[0])[:, None]
        pos[group] = np.arange(group.shape[1])[None, :]
    owner = group_of[coo.row]   # a component's nonzeros never leave it, so the row's group is the entry's
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(groups) + 1))
    for g, group in enumerate(groups):
        pick = order[bounds[g]:bounds[g + 1]]
        r, c = coo.row[pick], coo.col[pick]
        out = np.zeros((group.shape[0], group.shape[1], group.shape[1]))
        out[block_of[r], pos[r], pos[c]] = coo.data[pick]
        yield torch.from_numpy(out)


def block_eigendecomposition_sparse(lap_nrm: sp.csr_matrix, adjacency: sp.csr_matrix, need: int,
                                    threshold: float | None) -> list[EigenBlocks]:
    """Per connected component, the eigenpairs of L_nrm that steps 5–6 may use: small components densely
    (batched), large ones by subspace iteration."""
    out, groups = [], group_components(component_labels(adjacency))
    small = [g for g in groups if g.shape[1] <= DENSE_BLOCK_MAX]
    for group, stack in zip(small, _dense_blocks(lap_nrm.tocoo(), small)):
        out.append(batched_eigh(stack, torch.from_numpy(group), min(group.shape[1], need), threshold))
    for group in groups[len(small):]:   # group_components orders by size: the large ones come last
        s = group.shape[1]
        for comp in group:
            vals, vecs = subspace_eigh(lap_nrm[comp][:, comp], min(s, need), threshold)
            out.append(EigenBlocks(torch.from_numpy(comp[None, :]), torch.from_numpy(vals[None, :]),
                                   torch.from_numpy(np.ascontiguousarray(vecs)[None, :, :])))
    return out
