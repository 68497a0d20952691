"""CLEAR's steps 1–4 on a scipy sparse matrix, for inputs too large for a dense n×n (steps 5–8: `steps`)."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from .eigen import EigenBlocks, batched_eigh, subspace_eigh
from .steps import component_labels, group_components

DENSE_BLOCK_MAX = 800  # components up to this size are solved densely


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
def _dense_blocks(coo: sp.coo_matrix, group: np.ndarray) -> torch.Tensor:
    """(B, s, s) dense stack of the L_nrm blocks (L_nrm in COO form) of B equally sized components, scattered
    from the nonzeros."""
    bsz, s = group.shape
    block_of = np.full(coo.shape[0], -1)
    pos = np.zeros(coo.shape[0], dtype=np.int64)
    block_of[group] = np.arange(bsz)[:, None]
    pos[group] = np.arange(s)[None, :]
    inside = block_of[coo.row] >= 0  # a component's nonzeros never leave it, so checking the row suffices
    out = np.zeros((bsz, s, s))
    out[block_of[coo.row[inside]], pos[coo.row[inside]], pos[coo.col[inside]]] = coo.data[inside]
    return torch.from_numpy(out)


def block_eigendecomposition_sparse(lap_nrm: sp.csr_matrix, adjacency: sp.csr_matrix, need: int,
                                    threshold: float | None) -> list[EigenBlocks]:
    """Per connected component, the eigenpairs of L_nrm that steps 5–6 may use: small components densely
    (batched), large ones by subspace iteration."""
    out, coo = [], lap_nrm.tocoo()
    for group in group_components(component_labels(adjacency)):
        s = group.shape[1]
        if s <= DENSE_BLOCK_MAX:
            out.append(batched_eigh(_dense_blocks(coo, group), torch.from_numpy(group), min(s, need), threshold))
            continue
        for comp in group:
            vals, vecs = subspace_eigh(lap_nrm[comp][:, comp], min(s, need), threshold)
            out.append(EigenBlocks(torch.from_numpy(comp[None, :]), torch.from_numpy(vals[None, :]),
                                   torch.from_numpy(np.ascontiguousarray(vecs)[None, :, :])))
    return out
